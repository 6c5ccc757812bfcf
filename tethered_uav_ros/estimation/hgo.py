"""High-gain observers (Sect. 4.7, (4.84)-(4.85)) and the general observer of Table 4.6.

Chain form, per channel (order ``r``)::

    z' = A z + B sigma + lambda + H (w - C z),   H = [alpha_1/eps, ..., alpha_r/eps^r]^T

with ``A`` the shift matrix, ``B = e_r``, ``C = e_1^T`` and ``s^r + alpha_1 s^(r-1) + ... +
alpha_r`` Hurwitz, so the linear error dynamics ``F = A - H C`` have the eigenvalues
``p_i/eps`` (``p_i`` the roots): errors decay at the rate ``1/eps``.

Discrete time (the correction is stiff for small ``eps``): exact discretisation of the linear
part over each sample interval ``dt``, with ``sigma + lambda`` held over the interval
(evaluated at the estimate at its start) and the measurement interpolated linearly between the
previous and the new sample (first-order hold)::

    z_k+1 = Phi z_k + G0 (u + H w_k) + G1 H (w_k+1 - w_k)/dt,
    Phi = exp(F dt), G0 = int_0^dt exp(F s) ds, G1 = int_0^dt exp(F (dt - s)) s ds

from one matrix exponential of a ``3r x 3r`` block matrix (cached per ``dt`` and ``eps``). The
eigenvalues of ``Phi`` are ``exp(p_i dt/eps)``, inside the unit circle for every ``eps > 0``
and ``dt > 0``: unlike forward Euler (stable only for ``dt`` of the order of ``eps``) the
discrete observer cannot go unstable through the discretisation. What ``dt`` still limits
is how well the discrete observer reproduces the continuous one the closed-loop analysis of
Sect. 4.7.1 is about, so the configurations require ``dt <= eps`` (``MAX_PERIOD_OVER_EPS``).
Without a measurement (4.106) the same formula with ``H = 0`` (an exact Taylor step) predicts.

Estimates are saturated to the operating region after every step (against peaking, Sect.
4.9.2), and ``sigma`` is evaluated at the saturated estimate.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
from scipy.linalg import expm

from tethered_uav_ros.core.errors import SingularityError
from tethered_uav_ros.core.frames import link_direction, wrap_angle
from tethered_uav_ros.core.measurements import GimbalMeasurement as GimbalSample
from tethered_uav_ros.core.measurements import ImuMeasurement as ImuSample
from tethered_uav_ros.core.measurements import LinkLengthMeasurement as LinkLengthSample
from tethered_uav_ros.core.model import Inputs, TetherState, forward_dynamics
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.estimation.attitude import (
    AttitudeFilterConfig, ComplementaryAttitudeFilter, link_force_vector_flu, rotation_angle,
    triad)
from tethered_uav_ros.estimation.base import Estimate, EstimatorHealth, SensorTimes

#: Largest sample period relative to ``eps`` accepted by the configurations (module doc).
MAX_PERIOD_OVER_EPS = 1.0
#: Earth's field in ENU [T], mid-latitude northern hemisphere (the simulator's default).
DEFAULT_MAGNETIC_FIELD_ENU_T = (0.0, 2.2e-5, -4.2e-5)
#: Time stamps closer than this [s] are the same instant.
_TIME_TOLERANCE_S = 1e-9


#: Largest ``GeneralObserverConfig.input_delay_s`` [s].
MAX_INPUT_DELAY_S = 0.5
#: Inputs remembered for ``input_delay_s`` (0.64 s of 100 Hz commands).
_INPUT_HISTORY_LENGTH = 64


def check_hurwitz(owner: str, alphas: Sequence[float]) -> tuple:
    """Validate ``alpha_i > 0`` and ``s^r + alpha_1 s^(r-1) + ... + alpha_r`` Hurwitz."""
    values = tuple(float(a) for a in alphas)
    if not values or not all(math.isfinite(a) and a > 0.0 for a in values):
        raise ValueError(f'{owner}={alphas!r}: must be finite values > 0')
    roots = np.roots((1.0,) + values)
    if not np.all(roots.real < 0.0):
        raise ValueError(f'{owner}={alphas!r}: s^r + alpha_1 s^(r-1) + ... must be Hurwitz '
                         f'(roots {roots.tolist()})')
    return values


def _taylor_step(order: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``exp(A dt)`` and ``int_0^dt exp(A s) ds`` of the ``order`` chain of integrators."""
    phi = np.zeros((order, order))
    gamma = np.zeros((order, order))
    for i in range(order):
        for k in range(order - i):
            phi[i, i + k] = dt ** k / math.factorial(k)
            gamma[i, i + k] = dt ** (k + 1) / math.factorial(k + 1)
    return phi, gamma


#: Resolution of the sample periods the discretisations are cached for [s].
DT_QUANTUM_S = 1e-4


class ChainHighGainObserver:
    """``n`` independent chains of order ``r`` with common gains (module docstring).

    Channels are updated separately at their own sample times (asynchronous sensors); each
    keeps its time, its last measurement (for the first-order hold) and its last forcing
    ``u = B sigma + lambda`` (for :meth:`predict`).

    Args:
        order: ``r`` >= 1.
        n_channels: number of chains.
        alphas: ``(alpha_1, ..., alpha_r)``, Hurwitz.
        eps_s: ``eps`` [s], > 0.
        angular: per channel, whether its first state is an angle (innovations and the
            first-order hold are taken modulo ``2 pi`` and the state wrapped to
            ``(-pi, pi]``).
        lower, upper: ``(n, r)`` saturation bounds of the estimate (``+-inf``: none).
    """

    def __init__(self, order: int, n_channels: int, alphas: Sequence[float], eps_s: float,
                 angular: Sequence[bool], lower: np.ndarray, upper: np.ndarray) -> None:
        if order < 1 or n_channels < 1:
            raise ValueError(f'ChainHighGainObserver: order={order}, n_channels={n_channels} '
                             'must be >= 1')
        self.order, self.n_channels = order, n_channels
        self.alphas = check_hurwitz('ChainHighGainObserver.alphas', alphas)
        if len(self.alphas) != order:
            raise ValueError(f'ChainHighGainObserver.alphas={alphas!r}: needs {order} values')
        self.angular = tuple(bool(a) for a in angular)
        self.lower = np.broadcast_to(np.asarray(lower, dtype=float), (n_channels, order))
        self.upper = np.broadcast_to(np.asarray(upper, dtype=float), (n_channels, order))
        if np.any(self.lower >= self.upper):
            raise ValueError('ChainHighGainObserver: every lower bound must be < its upper')
        self.z = np.zeros((n_channels, order))
        self.t_s = np.full(n_channels, math.nan)
        self._y_prev: list = [None] * n_channels
        self._forcing = np.zeros((n_channels, order))
        self._cache: dict = {}
        self._quantum_exponential: np.ndarray | None = None
        self._block: np.ndarray | None = None
        self.eps_s = math.nan
        self.set_eps(eps_s)

    def set_eps(self, eps_s: float) -> None:
        """Change ``eps`` (the switched-gain option of Sect. 4.9.2); the state is kept."""
        if not (math.isfinite(eps_s) and eps_s > 0.0):
            raise ValueError(f'ChainHighGainObserver.eps_s={eps_s!r}: must be > 0 s')
        if eps_s != self.eps_s:
            self.eps_s = float(eps_s)
            self.gain = np.array([a / self.eps_s ** (i + 1) for i, a in enumerate(self.alphas)])
            self._cache.clear()
            self._quantum_exponential = None

    def initialized(self, channel: int) -> bool:
        """Whether ``channel`` has a state (by :meth:`initialize`)."""
        return not math.isnan(self.t_s[channel])

    def initialize(self, channel: int, t_s: float, values: Sequence[float],
                   measurement: Optional[float] = None) -> None:
        """Set ``channel``'s state at ``t_s``; ``measurement`` starts the first-order hold."""
        self.z[channel] = self._saturate(channel, np.asarray(values, dtype=float))
        self.t_s[channel] = float(t_s)
        self._y_prev[channel] = measurement
        self._forcing[channel] = 0.0

    def _matrices(self, dt: float) -> tuple:
        # Exact for any dt, without a matrix exponential per sample (which took half a core
        # in the node: real stamps jitter, so the periods differ at every sample):
        # exp(M dt) = exp(M k h) exp(M d) with h = DT_QUANTUM_S, k = round(dt / h) and
        # |d| <= h / 2. exp(M k h) is the k-th power of the one-quantum exponential (computed
        # once per gain, cached per k); exp(M d) is its third-order Taylor series: with
        # |M| ~ alpha_2 / eps^2 <= 1e4 1/s^2 the neglected term is below 1e-8.
        r = self.order
        if self._quantum_exponential is None:
            f = np.diag(np.ones(r - 1), 1)
            f[:, 0] -= self.gain
            self._block = np.zeros((3 * r, 3 * r))
            self._block[:r, :r] = f
            self._block[:r, r:2 * r] = np.eye(r)
            self._block[r:2 * r, 2 * r:] = np.eye(r)
            self._quantum_exponential = expm(self._block * DT_QUANTUM_S)
        key = max(1, round(dt / DT_QUANTUM_S))
        e = self._cache.get(key)
        if e is None:
            e = np.linalg.matrix_power(self._quantum_exponential, key)
            if len(self._cache) > 1024:
                self._cache.clear()
            self._cache[key] = e
        residual = self._block * (dt - key * DT_QUANTUM_S)
        if residual.any():
            e = e @ (np.eye(3 * r) + residual @ (np.eye(3 * r) + residual @ (
                np.eye(3 * r) + residual / 3.0) / 2.0))
        phi, g0, g1 = e[:r, :r], e[:r, r:2 * r], e[:r, 2 * r:]
        return phi, g0, g0 @ self.gain, g1 @ self.gain / dt

    def _saturate(self, channel: int, z: np.ndarray) -> np.ndarray:
        z = np.clip(z, self.lower[channel], self.upper[channel])
        if self.angular[channel]:
            z[0] = wrap_angle(z[0])
        return z

    def predict(self, t_s: float) -> np.ndarray:
        """``(n, r)`` estimates at ``t_s`` by the exact open-loop step with the last forcing."""
        out = self.z.copy()
        for ch in range(self.n_channels):
            dt = t_s - self.t_s[ch]
            if dt > 0.0:
                phi, gamma = _taylor_step(self.order, dt)
                out[ch] = self._saturate(ch, phi @ self.z[ch] + gamma @ self._forcing[ch])
        return out

    def step(self, channel: int, t_s: float, forcing: np.ndarray,
             measurement: Optional[float]) -> Optional[float]:
        """Advance ``channel`` to ``t_s`` with forcing ``u = B sigma + lambda`` held.

        With a ``measurement`` the corrected update (4.85) is used, without one the
        prediction (4.106). Returns the innovation ``w - C zhat`` of the predicted estimate
        (``None`` without a measurement, or if ``t_s`` is not after the channel's time, in
        which case nothing changes).
        """
        dt = float(t_s) - self.t_s[channel]
        if not dt > _TIME_TOLERANCE_S:
            return None
        forcing = np.asarray(forcing, dtype=float)
        z = self.z[channel]
        innovation = None
        if measurement is None:
            phi, gamma = _taylor_step(self.order, dt)
            z_new = phi @ z + gamma @ forcing
        else:
            y1 = float(measurement)
            y0 = self._y_prev[channel]
            predicted = self.predict(t_s)[channel, 0]
            innovation = y1 - predicted
            if self.angular[channel]:
                innovation = wrap_angle(innovation)
                y1 = z[0] + wrap_angle(y1 - z[0])
                y0 = y1 if y0 is None else y1 - wrap_angle(measurement - y0)
            elif y0 is None:
                y0 = y1
            phi, g0, g0h, g1h = self._matrices(dt)
            z_new = phi @ z + g0 @ forcing + g0h * y0 + g1h * (y1 - y0)
        self._y_prev[channel] = None if measurement is None else float(measurement)
        self.z[channel] = self._saturate(channel, z_new)
        self.t_s[channel] = float(t_s)
        self._forcing[channel] = forcing
        return innovation


@dataclass(frozen=True)
class GeneralObserverConfig:
    """Settings of :class:`GeneralObserver` (IMU + three encoders + platform, Sect. 4.7).

    Attributes:
        eps_s: ``eps`` of the HGO (4.85) [s] (the steady-state value with switched gains).
        alphas: ``(alpha_1, alpha_2)`` with ``s^2 + alpha_1 s + alpha_2`` Hurwitz; ``(2, 1)``
            puts both error eigenvalues at ``-1/eps`` (critically damped).
        eps_transient_s: switched gain (Sect. 4.9.2): ``eps`` during the first
            ``gain_switch_time_s`` after the first encoder sample (faster convergence), then
            ``eps_s`` (less noise). ``None``: one gain.
        gain_switch_time_s: duration of the transient gain [s].
        max_sample_period_s: largest encoder period [s] the gains are used with; must be
            ``<= MAX_PERIOD_OVER_EPS * eps`` for every ``eps`` (module docstring).
        magnetic_field_enu_t: ``h_W`` [T] in ENU (only its direction is used).
        min_link_force_n: below this ``|f_L|`` [N] the attitude correction is skipped and
            the attitude is predicted with the gyro only (4.106).
        min_sin_link_field: smallest ``sin`` of the angle between the link and ``h_W`` (and
            between their body images) for the TRIAD construction (4.81).
        max_link_rate_m_s, max_angle_rate_rad_s: saturation of ``l'`` and of ``phi'``,
            ``delta'`` estimates (the operating region, against peaking).
        azimuth_margin_rad: the azimuth estimate is kept this far from ``+-pi/2``.
        converged_attitude_rad: the filtered TRIAD residual angle below which the attitude
            counts as converged.
        max_correction_rad: once the attitude has converged, a TRIAD attitude further than
            this from the gyro-propagated one is an outlier and is skipped (counted in
            ``rejected_attitude_measurements``): (4.80) reads the link direction from
            ``f_R e3 - m w5`` with the *applied* thrust, and a thrust that is commanded but
            not yet produced (rotor lag, command latency), or a slack cable, makes that
            vector point anywhere. Before convergence every measurement is used, so large
            initial errors still converge. An :meth:`GeneralObserver.initialize` prior counts
            as converged; after ``reacquire_after_s`` of consecutive rejections the gate
            opens again (the estimate, not the measurements, is then taken to be wrong).
        reacquire_after_s: see ``max_correction_rad`` [s].
        input_delay_s: the inputs ``f_R``, ``taubar_W`` acting at a sample time ``t`` are
            taken as those set with a stamp ``<= t - input_delay_s`` [s] (the newest such,
            from a short history). 0: the newest inputs set at or before ``t`` (the theory's
            known inputs, exact when ``set_inputs`` receives the applied values). On a real
            vehicle the inputs are the controller's commands, stamped when computed and
            produced later (command link + rotor lag); pairing an IMU sample with a command
            that is not yet produced, or with whatever command arrived last, puts the thrust
            error into the link direction of (4.80) and hence into the attitude.
        converged_innovation: the filtered ``|w - C zhat|`` [m or rad] below which a channel
            counts as converged.
        health_time_constant_s: time constant of those health filters [s].
        attitude: the complementary filter's gains.
    """

    eps_s: float = 0.05
    alphas: tuple = (2.0, 1.0)
    eps_transient_s: Optional[float] = None
    gain_switch_time_s: float = 1.0
    max_sample_period_s: float = 0.02
    magnetic_field_enu_t: tuple = DEFAULT_MAGNETIC_FIELD_ENU_T
    min_link_force_n: float = 0.5
    min_sin_link_field: float = 0.1
    max_link_rate_m_s: float = 5.0
    max_angle_rate_rad_s: float = 5.0
    azimuth_margin_rad: float = 0.05
    converged_attitude_rad: float = 0.02
    max_correction_rad: float = 0.3
    reacquire_after_s: float = 1.0
    input_delay_s: float = 0.0
    converged_innovation: float = 0.01
    health_time_constant_s: float = 0.2
    attitude: AttitudeFilterConfig = field(default_factory=AttitudeFilterConfig)

    def __post_init__(self) -> None:
        owner = 'GeneralObserverConfig'
        positive = ('eps_s', 'gain_switch_time_s', 'max_sample_period_s', 'min_link_force_n',
                    'min_sin_link_field', 'max_link_rate_m_s', 'max_angle_rate_rad_s',
                    'azimuth_margin_rad', 'converged_attitude_rad', 'converged_innovation',
                    'health_time_constant_s', 'max_correction_rad', 'reacquire_after_s')
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f'{owner}.{name}={value!r}: must be finite and > 0')
        if not (isinstance(self.input_delay_s, (int, float)) and math.isfinite(self.input_delay_s)
                and 0.0 <= self.input_delay_s <= MAX_INPUT_DELAY_S):
            raise ValueError(f'{owner}.input_delay_s={self.input_delay_s!r}: must be in '
                             f'[0, {MAX_INPUT_DELAY_S}] s')
        object.__setattr__(self, 'alphas', check_hurwitz(f'{owner}.alphas', self.alphas))
        if len(self.alphas) != 2:
            raise ValueError(f'{owner}.alphas={self.alphas!r}: needs 2 values (second order)')
        gains = [self.eps_s]
        if self.eps_transient_s is not None:
            eps_t = self.eps_transient_s
            if not (isinstance(eps_t, (int, float)) and math.isfinite(eps_t)
                    and 0.0 < eps_t <= self.eps_s):
                raise ValueError(f'{owner}.eps_transient_s={eps_t!r}: must be in (0, eps_s]')
            gains.append(eps_t)
        if self.max_sample_period_s > MAX_PERIOD_OVER_EPS * min(gains):
            raise ValueError(f'{owner}.max_sample_period_s={self.max_sample_period_s!r}: must '
                             f'be <= {MAX_PERIOD_OVER_EPS} * eps = '
                             f'{MAX_PERIOD_OVER_EPS * min(gains):.3g} s')
        if self.min_sin_link_field >= 1.0:
            raise ValueError(f'{owner}.min_sin_link_field={self.min_sin_link_field!r}: must '
                             'be < 1')
        if self.azimuth_margin_rad >= 0.5 * math.pi:
            raise ValueError(f'{owner}.azimuth_margin_rad={self.azimuth_margin_rad!r}: must '
                             'be < pi/2')
        h = np.asarray(self.magnetic_field_enu_t, dtype=float)
        if h.shape != (3,) or not np.all(np.isfinite(h)) or np.linalg.norm(h) <= 0.0:
            raise ValueError(f'{owner}.magnetic_field_enu_t={self.magnetic_field_enu_t!r}: '
                             'must be a finite non-zero 3-vector [T]')
        object.__setattr__(self, 'magnetic_field_enu_t', tuple(h.tolist()))


class GeneralObserver:
    """Attitude filter + HGO of the general model (Sect. 4.7), :class:`StateEstimator`.

    - IMU sample: the measured attitude (4.80)-(4.83) from the accelerometer, the magnetometer
      and the estimated link direction at the sample time, fused with the gyro
      (:mod:`~tethered_uav_ros.estimation.attitude`); the sign of ``f_L`` in (4.80) is ``+``
      for a cable, ``-`` for a strut and, for a bar, the sign of the accelerometer's link
      force ``d_W^T Rhat (f_R e3 - m w5)`` with the current attitude estimate (the sign that
      keeps the measured attitude near the estimate; both candidates are 180 deg apart).
    - Encoder sample: one HGO step (4.85) of its channel(s) with ``sigma`` = the model's
      ``q''`` (4.11) at the estimate, with the estimated attitude, the applied inputs and the
      platform; ``f_L`` of the estimate comes from the same model (4.12).
    """

    def __init__(self, params: SystemParams, config: GeneralObserverConfig) -> None:
        self.params, self.config = params, config
        cfg = config
        inf = math.inf
        lower = np.array([[params.link.length_min_m, -cfg.max_link_rate_m_s],
                          [-inf, -cfg.max_angle_rate_rad_s],
                          [-0.5 * math.pi + cfg.azimuth_margin_rad, -cfg.max_angle_rate_rad_s]])
        upper = np.array([[params.link.length_max_m, cfg.max_link_rate_m_s],
                          [inf, cfg.max_angle_rate_rad_s],
                          [0.5 * math.pi - cfg.azimuth_margin_rad, cfg.max_angle_rate_rad_s]])
        self._fixed = params.actuator.mode == 'fixed'
        first_eps = cfg.eps_s if cfg.eps_transient_s is None else cfg.eps_transient_s
        self.hgo = ChainHighGainObserver(2, 3, cfg.alphas, first_eps, (False, True, False),
                                         lower, upper)
        self.attitude = ComplementaryAttitudeFilter(cfg.attitude)
        self._field_w = np.array(cfg.magnetic_field_enu_t)
        self._platform = PlatformState.static()
        #: ``(t_s, f_R, taubar_W)`` of the recent ``set_inputs`` calls, oldest first: the one
        #: record of the inputs (``f_R'`` is not used by this observer's model).
        self._input_history: deque[tuple[float, float, float]] = deque(
            maxlen=_INPUT_HISTORY_LENGTH)
        self._times = dict.fromkeys(('imu_s', 'link_length_s', 'gimbal_s', 'inputs_s',
                                     'platform_s'))
        self._t_first_encoder: Optional[float] = None
        self._prediction_only = True
        self._sign = {'cable': 1, 'strut': -1}.get(params.link.link_type, 0)
        self._attitude_residual = math.inf
        self._attitude_converged_once = False
        self._first_rejection_s: Optional[float] = None
        self.rejected_attitude_measurements = 0
        self._innovation = np.full(3, math.inf)

    # --- inputs ------------------------------------------------------------------------

    def initialize(self, t_s: float, state: TetherState, attitude_trusted: bool = False) -> None:
        """Start from a given estimate (e.g. a quasi-static initialisation, Sect. 4.8.3).

        ``attitude_trusted``: the prior's attitude is good (e.g. from the accelerometer and the
        magnetometer at rest), so the outlier gate of ``max_correction_rad`` acts at once;
        otherwise it acts once the filter has converged.

        Without it each channel starts at its first encoder sample with zero rate and the
        attitude at the identity; with it the first samples are ordinary corrections (so an
        initial error in ``q`` is corrected through the HGO, saturation included).
        """
        self.attitude.reset(state.rotation_wr)
        self._attitude_converged_once = bool(attitude_trusted)
        self._first_rejection_s = None
        for ch in range(3):
            self.hgo.initialize(ch, t_s, (state.q[ch], state.q_dot[ch]))

    def set_inputs(self, t_s: float, thrust_n: float, thrust_rate_n_s: float,
                   winch_force_n: float) -> None:
        """The applied ``f_R`` [N], ``f_R'`` [N/s] and ``taubar_W`` [N] (held until changed)."""
        values = (float(thrust_n), float(thrust_rate_n_s), float(winch_force_n), float(t_s))
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f'GeneralObserver.set_inputs{values!r}: must be finite')
        self._times['inputs_s'] = values[3]
        if self._input_history and values[3] < self._input_history[-1][0]:
            # Out of order (an older command arriving late): the history stays sorted.
            return
        self._input_history.append((values[3], values[0], values[2]))

    def set_platform(self, platform_state: PlatformState, t_s: float | None = None) -> None:
        """The platform motion ``X_C`` used by the model and by ``d_W = R_C d``."""
        self._platform = platform_state
        if t_s is not None:
            self._times['platform_s'] = float(t_s)

    # --- measurements ------------------------------------------------------------------

    def update_imu(self, meas: ImuSample) -> None:
        """Attitude step: gyro prediction, corrected by (4.80)-(4.83) when ``|f_L|`` allows."""
        t_s = float(meas.t_s)
        measured = None
        if self._times['inputs_s'] is not None and self.hgo.initialized(1):
            measured = self._measured_attitude(t_s, meas)
        if measured is not None and self._attitude_converged_once:
            if rotation_angle(self.attitude.predict(t_s).T @ measured) \
                    > self.config.max_correction_rad:
                if self._first_rejection_s is None:
                    self._first_rejection_s = t_s
                if t_s - self._first_rejection_s < self.config.reacquire_after_s:
                    measured = None
                    self.rejected_attitude_measurements += 1
                else:
                    self._attitude_converged_once = False
            else:
                self._first_rejection_s = None
        self._prediction_only = measured is None
        if self.attitude.update(t_s, meas.gyro_flu, measured):
            self._times['imu_s'] = t_s
            if measured is not None:
                self._attitude_residual = self._filtered(self._attitude_residual,
                                                         self.attitude.last_correction_rad)
                if self._attitude_residual < self.config.converged_attitude_rad:
                    self._attitude_converged_once = True

    def _measured_attitude(self, t_s: float, meas: ImuSample) -> Optional[np.ndarray]:
        m = self.params.vehicle.mass_kg
        force_flu = link_force_vector_flu(meas.specific_force_flu, self._inputs_at(t_s)[0], m)
        if float(np.linalg.norm(force_flu)) < self.config.min_link_force_n:
            return None
        z = self.hgo.predict(t_s)
        d_w = self._platform.rotation_wc @ link_direction(z[1, 0], z[2, 0])
        sign = self._sign
        if self.params.link.link_type == 'bar':
            projected = float(d_w @ self.attitude.predict(t_s) @ force_flu)
            sign = int(np.sign(projected)) or (self._sign or 1)
            self._sign = sign
        return triad(sign * force_flu, d_w, np.asarray(meas.mag_flu_tesla, dtype=float),
                     self._field_w, self.config.min_sin_link_field)

    def update_link_length(self, meas: LinkLengthSample) -> None:
        """HGO step of the ``l`` channel (4.85)."""
        if self._channel_step(0, float(meas.t_s), float(meas.length_m)):
            self._times['link_length_s'] = float(meas.t_s)

    def update_gimbal(self, meas: GimbalSample) -> None:
        """HGO step of the ``phi`` and ``delta`` channels (4.85)."""
        t_s = float(meas.t_s)
        # Both channels normally share their start time: one model evaluation serves both.
        cache: dict = {}
        done = [self._channel_step(ch, t_s, float(y), cache)
                for ch, y in ((1, meas.elevation_rad), (2, meas.azimuth_rad))]
        if any(done):
            self._times['gimbal_s'] = t_s

    def _channel_step(self, channel: int, t_s: float, y: float,
                      cache: Optional[dict] = None) -> bool:
        if not math.isfinite(y):
            return False
        if self._t_first_encoder is None:
            self._t_first_encoder = t_s
        self._switch_gain(t_s)
        if not self.hgo.initialized(channel):
            self.hgo.initialize(channel, t_s, (y, 0.0), y)
            return True
        t_start = self.hgo.t_s[channel]
        if not t_s > t_start:
            return False
        cache = {} if cache is None else cache
        if t_start not in cache:
            cache[t_start] = self._sigma(t_start)
        sigma = cache[t_start]
        innovation = self.hgo.step(channel, t_s, np.array([0.0, sigma[channel]]), y)
        if innovation is None:
            return False
        self._innovation[channel] = self._filtered(self._innovation[channel], abs(innovation))
        return True

    def _switch_gain(self, t_s: float) -> None:
        if (self.config.eps_transient_s is not None
                and t_s - self._t_first_encoder >= self.config.gain_switch_time_s):
            self.hgo.set_eps(self.config.eps_s)

    def _filtered(self, previous: float, value: float) -> float:
        if not math.isfinite(previous):
            return value
        # One sample's weight of a first-order filter at the nominal encoder period.
        weight = min(1.0, self.config.max_sample_period_s / self.config.health_time_constant_s)
        return previous + weight * (value - previous)

    # --- the model ---------------------------------------------------------------------

    def _model(self, t_s: float, z: np.ndarray) -> tuple[np.ndarray, float]:
        """``(q'', f_L)`` of (4.11)-(4.12) at the estimate (zeros at a singularity)."""
        state = TetherState(q=z[:, 0], q_dot=z[:, 1], rotation_wr=self.attitude.predict(t_s),
                            omega_r=self.attitude.omega_flu_rad_s)
        thrust_n, winch_force_n = self._inputs_at(t_s)
        inputs = Inputs(thrust_n, np.zeros(3), winch_force_n)
        try:
            return forward_dynamics(state, inputs, self._platform, self.params)
        except SingularityError:
            return np.zeros(3), 0.0

    def _inputs_at(self, t_s: float) -> tuple[float, float]:
        """``(f_R, taubar_W)`` acting at ``t_s`` (``input_delay_s``); the oldest if none.

        Zero before the first ``set_inputs`` (``update_imu`` corrects nothing until then).
        """
        history = self._input_history
        if not history:
            return 0.0, 0.0
        t_acting = t_s - self.config.input_delay_s
        # Newest first: the wanted entry is normally among the last few.
        for t_set, thrust_n, winch_force_n in reversed(history):
            if t_set <= t_acting:
                return thrust_n, winch_force_n
        return history[0][1], history[0][2]

    def _sigma(self, t_s: float) -> np.ndarray:
        z = self.hgo.predict(t_s)
        for ch in range(3):
            if not self.hgo.initialized(ch):
                z[ch] = (self._default_length(), 0.0) if ch == 0 else (0.0, 0.0)
        return self._model(t_s, z)[0]

    def _default_length(self) -> float:
        if self._fixed:
            return self.params.actuator.fixed_length_m
        return self.params.link.length_min_m

    # --- output ------------------------------------------------------------------------

    def estimate(self, t_s: float) -> Estimate:
        """Predicted estimate at ``t_s``; ``f_L`` from the model at that estimate."""
        z = self.hgo.predict(t_s)
        for ch in range(3):
            if not self.hgo.initialized(ch):
                z[ch] = (self._default_length(), 0.0) if ch == 0 else (0.0, 0.0)
        state = TetherState(q=z[:, 0], q_dot=z[:, 1], rotation_wr=self.attitude.predict(t_s),
                            omega_r=self.attitude.omega_flu_rad_s)
        link_force = self._model(t_s, z)[1]
        cfg = self.config
        # A fixed-length link has no winch encoder: its l channel may never be initialised
        # and is not part of the test (l is the known constant).
        measured = (1, 2) if self._fixed else (0, 1, 2)
        converged = (all(self.hgo.initialized(ch) for ch in measured)
                     and not self._prediction_only
                     and self._attitude_residual < cfg.converged_attitude_rad
                     and bool(np.all(self._innovation[1:] < cfg.converged_innovation))
                     and (self._fixed or self._innovation[0] < cfg.converged_innovation))
        health = EstimatorHealth(converged=converged, prediction_only=self._prediction_only,
                                 eta_sign=self._sign,
                                 sign_confirmed=self.params.link.link_type != 'bar',
                                 last_update=SensorTimes(**self._times))
        return Estimate(t_s=float(t_s), state=state, link_force_n=link_force,
                        gyro_bias_flu_rad_s=self.attitude.gyro_bias_flu_rad_s, health=health)
