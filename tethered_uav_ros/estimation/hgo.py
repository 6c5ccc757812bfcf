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

import functools
import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Optional, Sequence

import casadi as ca
import numpy as np
from scipy.linalg import expm

from tethered_uav_ros.core.codegen import CodegenSettings, Kernel, KernelBacked, VectorLayout
from tethered_uav_ros.core.frames import is_rotation
from tethered_uav_ros.core.measurements import (GimbalMeasurement, ImuMeasurement,
                                                LinkLengthMeasurement)
from tethered_uav_ros.core.model import MIN_COS_AZIMUTH, MIN_LINK_LENGTH_M, TetherState
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PLATFORM_VECTOR_SIZE, PlatformState
from tethered_uav_ros.core.specs import check_fields, check_positive, param, require, vector
from tethered_uav_ros.core.symbolic import (MODEL_CONSTANT_SIZE, ModelConstants, hat,
                                            link_dynamics, model_constant_vector,
                                            pack_platform_vector)
from tethered_uav_ros.estimation.attitude import (
    AttitudeFilterConfig, ComplementaryAttitudeFilter, angle_between9, matvec9, triad9)
from tethered_uav_ros.estimation.base import (
    Estimate, EstimatorFailure, EstimatorHealth, SensorTimes)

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


#: Why eps has a lower bound beyond its range (the discretisation).
EPS_NOTE = 'with max_sample_period_s <= eps_s (the discretisation matches (4.85))'


def check_sampling(name: str, eps_s: float, max_sample_period_s: float) -> None:
    """``max_sample_period_s <= MAX_PERIOD_OVER_EPS * eps`` (module docstring), else raise.

    :raises InvalidParameterError: naming ``name`` (the ``eps`` that is too small).
    """
    require(max_sample_period_s <= MAX_PERIOD_OVER_EPS * eps_s, name, eps_s,
            f'must be >= max_sample_period_s ({max_sample_period_s:g} s) / '
            f'{MAX_PERIOD_OVER_EPS:g}')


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


def _taylor(z: list, forcing: list, dt: float) -> list:
    """Exact step of the chain of integrators with the forcing held.

    ``exp(A dt) z + int_0^dt exp(A s) ds forcing``, i.e. ``sum_k dt^k/k! z_{i+k} +
    dt^(k+1)/(k+1)! f_{i+k}``.
    """
    order = len(z)
    if order == 2:
        # The general observer's chains, written out (they run several times per sample).
        half = 0.5 * dt * dt
        return [z[0] + dt * z[1] + dt * forcing[0] + half * forcing[1],
                z[1] + dt * forcing[1]]
    powers = [1.0]
    for k in range(1, order + 1):
        powers.append(powers[-1] * dt / k)
    return [sum(powers[k] * z[i + k] + powers[k + 1] * forcing[i + k]
                for k in range(order - i)) for i in range(order)]


def _wrap(angle: float) -> float:
    """:func:`~tethered_uav_ros.core.frames.wrap_angle` on a float: ``(-pi, pi]``.

    Python's float modulo is numpy's floor modulo.
    """
    wrapped = (angle + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if wrapped == -math.pi else wrapped


#: Resolution of the sample periods the discretisations are cached for [s].
DT_QUANTUM_S = 1e-4
#: A channel gap longer than this many ``eps`` restarts the channel (``ChainHighGainObserver.
#: step``): the error of the exact discretisation has decayed by ``~100 exp(-100) < 1e-40``.
FORGET_AFTER_EPS = 100.0


class ChainHighGainObserver:
    """``n`` independent chains of order ``r`` with common gains (module docstring).

    Channels are updated separately at their own sample times (asynchronous sensors); each
    keeps its time, its last measurement (for the first-order hold) and its last forcing
    ``u = B sigma + lambda`` (for :meth:`predict`). The per-sample arithmetic runs on floats
    (the chains are 2 or 3 long); :attr:`z` and :attr:`t_s` are array copies of the state.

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
        self._bounds = [list(zip(low, high)) for low, high in
                        zip(self.lower.tolist(), self.upper.tolist())]
        self._z = [[0.0] * order for _ in range(n_channels)]
        self._t = [math.nan] * n_channels
        #: Incremented by every change of a channel's state (a key for cached predictions).
        self.version = 0
        self._y_prev: list = [None] * n_channels
        self._forcing = [[0.0] * order for _ in range(n_channels)]
        self._cache: dict = {}
        self._quantum_exponential: np.ndarray | None = None
        self._block: np.ndarray | None = None
        self._powers: list | None = None
        self._last_period, self._last_coefficients = math.nan, []
        self.eps_s = math.nan
        self.set_eps(eps_s)

    def set_eps(self, eps_s: float) -> None:
        """Change ``eps`` (the switched-gain option of Sect. 4.9.2); the state is kept."""
        if not (math.isfinite(eps_s) and eps_s > 0.0):
            raise ValueError(f'ChainHighGainObserver.eps_s={eps_s!r}: must be > 0 s')
        if eps_s != self.eps_s:
            self.eps_s = float(eps_s)
            self.gain = np.array([a / self.eps_s ** (i + 1) for i, a in enumerate(self.alphas)])
            self._gain_list = self.gain.tolist()
            self._cache.clear()
            self._quantum_exponential = None
            self._last_period = math.nan

    @property
    def z(self) -> np.ndarray:
        """The ``(n, r)`` estimates (a copy)."""
        return np.array(self._z)

    @property
    def t_s(self) -> np.ndarray:
        """Each channel's time [s] (``nan`` before :meth:`initialize`; a copy)."""
        return np.array(self._t)

    def time(self, channel: int) -> float:
        """``channel``'s time [s] (``nan`` before :meth:`initialize`)."""
        return self._t[channel]

    def initialized(self, channel: int) -> bool:
        """Whether ``channel`` has a state (by :meth:`initialize`)."""
        return not math.isnan(self._t[channel])

    def initialize(self, channel: int, t_s: float, values: Sequence[float],
                   measurement: Optional[float] = None) -> None:
        """Set ``channel``'s state at ``t_s``; ``measurement`` starts the first-order hold."""
        self._z[channel] = self._saturate(channel, [float(v) for v in values])
        self._t[channel] = float(t_s)
        self._y_prev[channel] = measurement
        self._forcing[channel] = [0.0] * self.order
        self.version += 1

    def _coefficients(self, dt: float) -> list:
        """``[Phi, G0 (r*r each, row-major), G0 H, G1 H / dt (r each)]`` as one float list."""
        # Exact for any dt, without a matrix exponential per sample (which took half a core
        # in the node: real stamps jitter, so the periods differ at every sample):
        # exp(M dt) = exp(M k h) exp(M d) with h = DT_QUANTUM_S, k = round(dt / h) and
        # |d| <= h / 2. exp(M k h) is the k-th power of the one-quantum exponential (computed
        # once per gain, cached per k); exp(M d) is its third-order Taylor series: with
        # |M| ~ alpha_2 / eps^2 <= 1e4 1/s^2 the neglected term is below 1e-8. Every wanted
        # entry is then a cubic in d, whose coefficients are cached per k.
        if dt == self._last_period:
            # Channels sampled together (the gimbal's two) share the period.
            return self._last_coefficients
        r = self.order
        if self._quantum_exponential is None:
            f = np.diag(np.ones(r - 1), 1)
            f[:, 0] -= self.gain
            self._block = np.zeros((3 * r, 3 * r))
            self._block[:r, :r] = f
            self._block[:r, r:2 * r] = np.eye(r)
            self._block[r:2 * r, 2 * r:] = np.eye(r)
            self._quantum_exponential = expm(self._block * DT_QUANTUM_S)
            block = self._block
            self._powers = [np.eye(3 * r), block, block @ block / 2.0,
                            block @ block @ block / 6.0]
        key = max(1, round(dt / DT_QUANTUM_S))
        cubic = self._cache.get(key)
        if cubic is None:
            top = np.linalg.matrix_power(self._quantum_exponential, key)[:r]
            cubic = []
            for power in self._powers:
                e = top @ power
                g0, g1 = e[:, r:2 * r], e[:, 2 * r:]
                cubic.append(np.concatenate((e[:, :r].reshape(-1), g0.reshape(-1),
                                             g0 @ self.gain, g1 @ self.gain)).tolist())
            if len(self._cache) > 1024:
                self._cache.clear()
            self._cache[key] = cubic
        d = dt - key * DT_QUANTUM_S
        values = [a0 + d * (a1 + d * (a2 + d * a3)) for a0, a1, a2, a3 in zip(*cubic)]
        for i in range(2 * r * r + r, 2 * r * r + 2 * r):
            values[i] /= dt
        self._last_period, self._last_coefficients = dt, values
        return values

    def discretisation(self, dt: float) -> list:
        """``[Phi, G0 (row-major), G0 H, G1 H / dt]`` for the period ``dt`` (one float list).

        What :meth:`step` applies; for a caller that runs the step elsewhere (the disturbance
        observer's generated step).
        """
        return self._coefficients(dt)

    def channel_state(self, channel: int) -> tuple:
        """``(z, forcing, last measurement)`` of ``channel`` (lists, the measurement or None)."""
        return self._z[channel], self._forcing[channel], self._y_prev[channel]

    def set_channel_state(self, channel: int, t_s: float, z: Sequence[float],
                          forcing: Sequence[float], measurement: float) -> None:
        """The result of a corrected step computed elsewhere (as :meth:`step` stores it)."""
        self._z[channel] = [float(v) for v in z]
        self._t[channel] = float(t_s)
        self._forcing[channel] = [float(v) for v in forcing]
        self._y_prev[channel] = float(measurement)
        self.version += 1

    def _matrices(self, dt: float) -> tuple:
        """``(Phi, G0, G0 H, G1 H / dt)`` of the module docstring as numpy arrays."""
        r = self.order
        values = np.array(self._coefficients(dt))
        return (values[:r * r].reshape(r, r), values[r * r:2 * r * r].reshape(r, r),
                values[2 * r * r:2 * r * r + r], values[2 * r * r + r:])

    def _saturate(self, channel: int, z: list) -> list:
        bounds = self._bounds[channel]
        if self.order == 2:
            (low0, high0), (low1, high1) = bounds
            z = [min(max(z[0], low0), high0), min(max(z[1], low1), high1)]
        else:
            z = [min(max(value, low), high) for value, (low, high) in zip(z, bounds)]
        if self.angular[channel]:
            z[0] = _wrap(z[0])
        return z

    def predict_channel(self, channel: int, t_s: float, back_s: float = 0.0) -> list:
        """``channel``'s estimate at ``t_s`` (floats) by the exact open-loop step.

        A ``t_s`` before the channel's time by at most ``back_s`` is predicted back by the
        same step (an encoder sample newer than the IMU sample an estimate is published
        for); further back, or with ``back_s = 0``, the channel's estimate is returned.
        """
        z = self._z[channel]
        dt = t_s - self._t[channel]
        if not (dt > 0.0 or 0.0 > dt >= -back_s):
            return list(z)
        return self._saturate(channel, _taylor(z, self._forcing[channel], dt))

    def predict(self, t_s: float) -> np.ndarray:
        """``(n, r)`` estimates at ``t_s`` by the exact open-loop step with the last forcing."""
        return np.array([self.predict_channel(ch, t_s) for ch in range(self.n_channels)])

    def step(self, channel: int, t_s: float, forcing: Sequence[float],
             measurement: Optional[float]) -> Optional[float]:
        """Advance ``channel`` to ``t_s`` with forcing ``u = B sigma + lambda`` held.

        With a ``measurement`` the corrected update (4.85) is used, without one the
        prediction (4.106). Returns the innovation ``w - C zhat`` of the predicted estimate
        (``None`` without a measurement, or if ``t_s`` is not after the channel's time, in
        which case nothing changes). Returns ``nan`` (and changes nothing) when the result
        would not be finite. After a gap longer than :data:`FORGET_AFTER_EPS` ``eps`` the
        channel restarts from the measurement at zero rate (what the exact discretisation
        tends to; computing it would overflow for a large stamp jump), also returning
        ``nan``.
        """
        dt = float(t_s) - self._t[channel]
        if not dt > _TIME_TOLERANCE_S:
            return None
        if dt > FORGET_AFTER_EPS * self.eps_s and measurement is not None:
            self.initialize(channel, t_s, [float(measurement)] + [0.0] * (self.order - 1),
                            measurement)
            return math.nan
        forcing = [float(f) for f in forcing]
        z = self._z[channel]
        innovation = None
        if measurement is None:
            z_new = _taylor(z, forcing, dt)
        else:
            y1 = float(measurement)
            y0 = self._y_prev[channel]
            if self.order == 2:
                # The first entry of predict_channel(channel, t_s), without the rest.
                last = self._forcing[channel]
                low, high = self._bounds[channel][0]
                predicted = min(max(z[0] + dt * z[1] + dt * last[0]
                                    + 0.5 * dt * dt * last[1], low), high)
                innovation = y1 - (_wrap(predicted) if self.angular[channel] else predicted)
            else:
                innovation = y1 - self.predict_channel(channel, t_s)[0]
            if self.angular[channel]:
                innovation = _wrap(innovation)
                y1 = z[0] + _wrap(y1 - z[0])
                y0 = y1 if y0 is None else y1 - _wrap(measurement - y0)
            elif y0 is None:
                y0 = y1
            c = self._coefficients(dt)
            slope = y1 - y0
            r = self.order
            if r == 2:
                # Phi z + G0 u + G0 H y0 + G1 H (y1 - y0) of the module docstring, written out.
                z0, z1, f0, f1 = z[0], z[1], forcing[0], forcing[1]
                z_new = [c[0] * z0 + c[1] * z1 + c[4] * f0 + c[5] * f1 + c[8] * y0
                         + c[10] * slope,
                         c[2] * z0 + c[3] * z1 + c[6] * f0 + c[7] * f1 + c[9] * y0
                         + c[11] * slope]
            else:
                g0, g0h, g1h = r * r, 2 * r * r, 2 * r * r + r
                z_new = [sum(c[i * r + j] * z[j] + c[g0 + i * r + j] * forcing[j]
                             for j in range(r)) + c[g0h + i] * y0 + c[g1h + i] * slope
                         for i in range(r)]
        z_new = self._saturate(channel, z_new)
        if not all(map(math.isfinite, z_new)) or (innovation is not None
                                                  and not math.isfinite(innovation)):
            return math.nan
        self._y_prev[channel] = None if measurement is None else float(measurement)
        self._z[channel] = z_new
        self._t[channel] = float(t_s)
        self._forcing[channel] = forcing
        self.version += 1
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

    eps_s: float = param(0.05, description='HGO eps (4.85)', unit='s', min=1e-4, max=10.0,
                         note=EPS_NOTE, tunable=True)
    alphas: tuple = param((2.0, 1.0), description='HGO (alpha_1, alpha_2), s^2 + alpha_1 s + '
                          'alpha_2 Hurwitz', unit='1', rules=(vector(2, above=0.0),),
                          note='Hurwitz')
    eps_transient_s: Optional[float] = None
    gain_switch_time_s: float = param(1.0, description='duration of the transient gain',
                                      unit='s', min=1e-3, max=600.0)
    max_sample_period_s: float = param(0.02, description='largest encoder period (<= eps)',
                                       unit='s', min=1e-5, max=1.0)
    magnetic_field_enu_t: tuple = param(DEFAULT_MAGNETIC_FIELD_ENU_T, description='Earth field '
                                        'h_W in ENU (direction used)', unit='T',
                                        rules=(vector(3, not_all_zero=True),))
    min_link_force_n: float = param(0.5, description='below this |f_L| the attitude is '
                                    'predicted only (4.106)', unit='N', min=1e-3, max=1e3)
    min_sin_link_field: float = 0.1
    max_link_rate_m_s: float = param(5.0, description="saturation of l' (peaking)",
                                     unit='m/s', min=1e-3, max=100.0)
    max_angle_rate_rad_s: float = param(5.0, description="saturation of phi', delta'",
                                        unit='rad/s', min=1e-3, max=100.0)
    azimuth_margin_rad: float = 0.05
    converged_attitude_rad: float = 0.02
    max_correction_rad: float = 0.3
    reacquire_after_s: float = 1.0
    input_delay_s: float = param(0.0, description='f_R acting at a sample is the '
                                 'controller/compensator value stamped this much earlier '
                                 '(command link + rotor lag)', unit='s', min=0.0,
                                 max=MAX_INPUT_DELAY_S)
    converged_innovation: float = 0.01
    health_time_constant_s: float = 0.2
    attitude: AttitudeFilterConfig = field(default_factory=AttitudeFilterConfig)

    def __post_init__(self) -> None:
        owner = 'GeneralObserverConfig'
        check_fields(self)
        check_positive(self, ('min_sin_link_field', 'azimuth_margin_rad', 'converged_attitude_rad',
                              'converged_innovation', 'health_time_constant_s',
                              'max_correction_rad', 'reacquire_after_s'))
        object.__setattr__(self, 'alphas', check_hurwitz(f'{owner}.alphas', self.alphas))
        check_sampling('eps_s', self.eps_s, self.max_sample_period_s)
        if self.eps_transient_s is not None:
            eps_t = self.eps_transient_s
            require(isinstance(eps_t, (int, float)) and math.isfinite(eps_t)
                    and 0.0 < eps_t <= self.eps_s, 'eps_transient_s', eps_t,
                    'must be in (0, eps_s]')
            check_sampling('eps_transient_s', eps_t, self.max_sample_period_s)
        if self.min_sin_link_field >= 1.0:
            raise ValueError(f'{owner}.min_sin_link_field={self.min_sin_link_field!r}: must '
                             'be < 1')
        if self.azimuth_margin_rad >= 0.5 * math.pi:
            raise ValueError(f'{owner}.azimuth_margin_rad={self.azimuth_margin_rad!r}: must '
                             'be < pi/2')
        object.__setattr__(self, 'magnetic_field_enu_t',
                           tuple(float(v) for v in self.magnetic_field_enu_t))


#: The general observer's model kernel: ``(q'', f_L)`` of (4.11)-(4.12) at the estimate with
#: the attitude predicted by the filter's last rate (``R exp(dt [omega]x)``, Rodrigues with
#: the second-order series below 1e-8 rad like
#: :func:`~tethered_uav_ros.estimation.attitude.so3_exp`).
OBSERVER_MODEL_INPUTS = VectorLayout((
    ('q', 3), ('q_dot', 3), ('rotation', 9), ('rate', 3), ('dt', 1), ('thrust', 1),
    ('winch', 1), ('platform', PLATFORM_VECTOR_SIZE), ('model', MODEL_CONSTANT_SIZE)))
OBSERVER_MODEL_OUTPUTS = VectorLayout((('q_ddot', 3), ('link_force', 1), ('rotation', 9)))
_STATE_INPUTS = OBSERVER_MODEL_INPUTS.slices()['winch'].stop


@functools.lru_cache(maxsize=None)
def observer_model_function(mode: str) -> ca.Function:
    """The model kernel of :data:`OBSERVER_MODEL_INPUTS` for a link-actuator ``mode``.

    Rotations are row-major, the model constants inputs.
    """
    x = ca.SX.sym('x', OBSERVER_MODEL_INPUTS.size)
    part = OBSERVER_MODEL_INPUTS.split(x)
    rotation = ca.reshape(part['rotation'], 3, 3).T
    v = part['dt'] * part['rate']
    angle = ca.norm_2(v)
    small = angle < 1e-8
    sine = ca.if_else(small, 1.0, ca.sin(angle) / angle)
    versine = ca.if_else(small, 0.5, (1.0 - ca.cos(angle)) / (angle * angle))
    skew = hat(v)
    predicted = rotation @ (ca.DM.eye(3) + sine * skew + versine * (skew @ skew))
    q_ddot, f_l = link_dynamics(part['q'], part['q_dot'], predicted, part['thrust'],
                                part['winch'], part['platform'],
                                ModelConstants.from_vector(part['model'], mode))
    y = ca.vertcat(q_ddot, f_l, ca.reshape(predicted.T, 9, 1))
    return ca.Function(f'observer_model_{mode}', [x], [ca.densify(ca.cse(y))], ['x'], ['y'])


def prebuild_kernels(settings: CodegenSettings | None = None) -> list:
    """The model kernels of the three link-actuator modes."""
    return [Kernel(observer_model_function(mode), settings)
            for mode in ('active', 'passive', 'fixed')]


def _vector3(value) -> tuple:
    """Three floats of a sample field, or ``ValueError`` / ``TypeError``."""
    if not (isinstance(value, np.ndarray) and value.shape == (3,)):
        value = np.asarray(value, dtype=float).reshape(3)
    x, y, z = value.tolist()
    return float(x), float(y), float(z)


_SAMPLE_ERRORS = (TypeError, ValueError, AttributeError)


class GeneralObserver(KernelBacked):
    """Attitude filter + HGO of the general model (Sect. 4.7), :class:`StateEstimator`.

    - IMU sample: the measured attitude (4.80)-(4.83) from the accelerometer, the magnetometer
      and the estimated link direction at the sample time, fused with the gyro
      (:mod:`~tethered_uav_ros.estimation.attitude`); the sign of ``f_L`` in (4.80) is ``+``
      for a cable, ``-`` for a strut and, for a bar, the sign of the accelerometer's link
      force ``d_W^T Rhat (f_R e3 - m w5)`` with the current attitude estimate (the sign that
      keeps the measured attitude near the estimate; both candidates are 180 deg apart).
      After a stamp gap longer than ``attitude.max_gap_s`` the attitude restarts from the
      accelerometer (taken as gravity) and the magnetometer (TRIAD with ``e3`` and ``h_W``),
      unconverged, so the outlier gate does not reject the measurements that follow.
    - Encoder sample: one HGO step (4.85) of its channel(s) with ``sigma`` = the model's
      ``q''`` (4.11) at the estimate, with the estimated attitude, the applied inputs and the
      platform; ``f_L`` of the estimate comes from the same model (4.12).

    The model is a generated kernel (:mod:`~tethered_uav_ros.core.codegen`; :attr:`backend`
    and :attr:`backend_reason` say which backend runs it).

    Robustness: a sample with a missing or non-finite field is rejected and counted in
    :attr:`rejected_samples` (nothing else changes); a step whose result would not be finite
    (absurd rates, an overflowing platform state) is not applied; a channel or attitude whose
    stored state is not finite (a poisoned state) restarts from its next sample, counted in
    :attr:`restarts`. :meth:`estimate` raises :class:`~.base.EstimatorFailure` when no finite
    estimate exists; the update methods never raise for any sample.
    """

    def __init__(self, params: SystemParams, config: GeneralObserverConfig, *,
                 codegen: CodegenSettings | None = None) -> None:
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
        self._field_w = tuple(float(v) for v in cfg.magnetic_field_enu_t)
        self._mass = params.vehicle.mass_kg
        self._kernel = Kernel(observer_model_function(params.actuator.mode), codegen)
        self._x = OBSERVER_MODEL_INPUTS.split(self._kernel.input)
        self._x['model'][:] = model_constant_vector(params)
        self._out = OBSERVER_MODEL_OUTPUTS.slices()
        self._times = dict.fromkeys(('imu_s', 'link_length_s', 'gimbal_s', 'inputs_s',
                                     'platform_s'))
        self.set_platform(PlatformState.static())
        #: ``(t_s, f_R, taubar_W)`` of the recent ``set_inputs`` calls, oldest first: the one
        #: record of the inputs (``f_R'`` is not used by this observer's model).
        self._input_history: deque[tuple[float, float, float]] = deque(
            maxlen=_INPUT_HISTORY_LENGTH)
        self._t_first_encoder: Optional[float] = None
        self._prediction_only = True
        self._sign = {'cable': 1, 'strut': -1}.get(params.link.link_type, 0)
        self._attitude_residual = math.inf
        self._attitude_converged_once = False
        self._first_rejection_s: Optional[float] = None
        self.rejected_attitude_measurements = 0
        #: Samples rejected for a missing or non-finite field, per sensor.
        self.rejected_samples = {'imu': 0, 'link_length': 0, 'gimbal': 0}
        #: Restarts of a poisoned channel or attitude, and steps not applied because their
        #: result would not have been finite.
        self.restarts = 0
        self._innovation = [math.inf] * 3
        #: ``(t_s, hgo.version, z)`` of the last IMU sample's channel prediction.
        self._sample_prediction: Optional[tuple] = None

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

    def set_eps(self, eps_s: float) -> None:
        """A new steady-state ``eps`` [s] (live tuning): the state is kept, the gain changes.

        Checked as :class:`GeneralObserverConfig` checks it (``ValueError``). With switched
        gains the transient one stays in force until its switch time, then this one.
        """
        config = replace(self.config, eps_s=float(eps_s))
        transient_running = (self.config.eps_transient_s is not None
                             and self.hgo.eps_s != self.config.eps_s)
        self.config = config
        if not transient_running:
            self.hgo.set_eps(config.eps_s)

    def set_platform(self, platform_state: PlatformState, t_s: float | None = None) -> None:
        """The platform motion ``X_C`` used by the model and by ``d_W = R_C d``."""
        self._platform = platform_state
        pack_platform_vector(platform_state, self._x['platform'])
        self._rotation_wc = tuple(platform_state.rotation_wc.reshape(-1).tolist())
        if t_s is not None:
            self._times['platform_s'] = float(t_s)

    # --- measurements ------------------------------------------------------------------

    def update_imu(self, meas: ImuMeasurement) -> None:
        """Attitude step: gyro prediction, corrected by (4.80)-(4.83) when ``|f_L|`` allows."""
        try:
            t_s = float(meas.t_s)
            accel, gyro = _vector3(meas.specific_force_flu), _vector3(meas.gyro_flu)
            mag = _vector3(meas.mag_flu_tesla)
        except _SAMPLE_ERRORS:
            self.rejected_samples['imu'] += 1
            return
        if not all(map(math.isfinite, (t_s, *accel, *gyro, *mag))):
            self.rejected_samples['imu'] += 1
            return
        if not self.attitude.finite():
            self._restart_attitude(accel, mag)
        attitude = self.attitude
        gap = attitude.t_s is not None and t_s - attitude.t_s > self.config.attitude.max_gap_s
        measured = None
        if gap:
            measured = triad9(accel, (0.0, 0.0, 1.0), mag, self._field_w,
                              self.config.min_sin_link_field)
        elif self._times['inputs_s'] is not None and self.hgo.initialized(1):
            measured = self._measured_attitude(t_s, accel, mag)
        if measured is not None and self._attitude_converged_once and not gap:
            if angle_between9(attitude.predict_row_major(t_s), measured) \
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
        if attitude.update(t_s, gyro, measured):
            self._times['imu_s'] = t_s
            if gap:
                self._attitude_converged_once = False
                self._attitude_residual = math.inf
                self._first_rejection_s = None
            elif measured is not None:
                self._attitude_residual = self._filtered(self._attitude_residual,
                                                         attitude.last_correction_rad)
                if self._attitude_residual < self.config.converged_attitude_rad:
                    self._attitude_converged_once = True
        elif attitude.t_s is not None and t_s > attitude.t_s:
            # Later, finite, yet its step would not be finite: an absurd rate.
            self.restarts += 1

    def _restart_attitude(self, accel: tuple, mag: tuple) -> None:
        """Replace a non-finite attitude state (module docstring of the class)."""
        measured = triad9(accel, (0.0, 0.0, 1.0), mag, self._field_w,
                          self.config.min_sin_link_field)
        filter_config = self.config.attitude
        self.attitude = ComplementaryAttitudeFilter(
            filter_config, None if measured is None else np.array(measured).reshape(3, 3))
        self._attitude_converged_once = False
        self._attitude_residual = math.inf
        self._first_rejection_s = None
        self.restarts += 1

    def _measured_attitude(self, t_s: float, accel: tuple, mag: tuple) -> Optional[tuple]:
        m = self._mass
        thrust = self._inputs_at(t_s)[0]
        # f_R e3 - m w5 = f_L R_R^T d_W (4.80) in FLU.
        force = (0.0 - m * accel[0], 0.0 - m * accel[1], thrust - m * accel[2])
        if math.sqrt(force[0] ** 2 + force[1] ** 2 + force[2] ** 2) \
                < self.config.min_link_force_n:
            return None
        # The estimate published for this sample predicts the same channels to the same time.
        z = self._predicted(t_s)
        self._sample_prediction = (t_s, self.hgo.version, z)
        phi, delta = z[1][0], z[2][0]
        cos_delta = math.cos(delta)
        d_w = matvec9(self._rotation_wc, (cos_delta * math.cos(phi), -math.sin(delta),
                                          cos_delta * math.sin(phi)))
        sign = self._sign
        if self.params.link.link_type == 'bar':
            body = matvec9(self.attitude.predict_row_major(t_s), force)
            projected = d_w[0] * body[0] + d_w[1] * body[1] + d_w[2] * body[2]
            sign = (1 if projected > 0.0 else -1 if projected < 0.0 else 0) or (self._sign or 1)
            self._sign = sign
        return triad9((sign * force[0], sign * force[1], sign * force[2]), d_w, mag,
                      self._field_w, self.config.min_sin_link_field)

    def update_link_length(self, meas: LinkLengthMeasurement) -> None:
        """HGO step of the ``l`` channel (4.85)."""
        try:
            t_s, length = float(meas.t_s), float(meas.length_m)
        except _SAMPLE_ERRORS:
            self.rejected_samples['link_length'] += 1
            return
        if not (math.isfinite(t_s) and math.isfinite(length)):
            self.rejected_samples['link_length'] += 1
            return
        if self._channel_step(0, t_s, length):
            self._times['link_length_s'] = t_s

    def update_gimbal(self, meas: GimbalMeasurement) -> None:
        """HGO step of the ``phi`` and ``delta`` channels (4.85)."""
        try:
            t_s = float(meas.t_s)
            angles = (float(meas.elevation_rad), float(meas.azimuth_rad))
        except _SAMPLE_ERRORS:
            self.rejected_samples['gimbal'] += 1
            return
        if not all(map(math.isfinite, (t_s, *angles))):
            self.rejected_samples['gimbal'] += 1
            return
        # Both channels normally share their start time: one model evaluation serves both.
        cache: dict = {}
        done = [self._channel_step(ch, t_s, y, cache) for ch, y in zip((1, 2), angles)]
        if any(done):
            self._times['gimbal_s'] = t_s

    def _channel_step(self, channel: int, t_s: float, y: float,
                      cache: Optional[dict] = None) -> bool:
        if self._t_first_encoder is None:
            self._t_first_encoder = t_s
        self._switch_gain(t_s)
        hgo = self.hgo
        if not hgo.initialized(channel):
            hgo.initialize(channel, t_s, (y, 0.0), y)
            return True
        t_start = hgo.time(channel)
        if t_start == math.inf:
            # A poisoned time would make every later sample look old.
            hgo.initialize(channel, t_s, (y, 0.0), y)
            self.restarts += 1
            return True
        if not t_s > t_start:
            return False
        cache = {} if cache is None else cache
        if t_start not in cache:
            cache[t_start] = self._sigma(t_start)
        sigma = cache[t_start]
        innovation = hgo.step(channel, t_s, (0.0, sigma[channel]), y)
        if innovation is None:
            return False
        if not math.isfinite(innovation):
            # A poisoned state, the model at an absurd platform or attitude state, or a long
            # gap: restart from the sample.
            hgo.initialize(channel, t_s, (y, 0.0), y)
            self.restarts += 1
            return True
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

    def _model(self, t_s: float, z: list) -> tuple[list, float, list]:
        """``(q'', f_L, R_R)`` of (4.11)-(4.12) at the estimate, attitude predicted to ``t_s``.

        ``z`` holds each channel's ``[y, y']``; ``q'' = 0``, ``f_L = 0`` at a singularity of
        (4.10).
        """
        attitude = self.attitude
        t_attitude = attitude.t_s
        dt = t_s - t_attitude if t_attitude is not None and t_s > t_attitude else 0.0
        # q, q', R_R, omega, dt, f_R, taubar_W are the first entries of the layout: one copy.
        self._kernel.input[:_STATE_INPUTS] = (
            z[0][0], z[1][0], z[2][0], z[0][1], z[1][1], z[2][1], *attitude.rotation_row_major,
            *attitude.omega_tuple, dt, *self._inputs_at(t_s))
        values = self._kernel().tolist()
        out = self._out
        rotation = values[out['rotation']]
        if abs(z[0][0]) < MIN_LINK_LENGTH_M or abs(math.cos(z[2][0])) < MIN_COS_AZIMUTH:
            return [0.0, 0.0, 0.0], 0.0, rotation
        return values[out['q_ddot']], values[out['link_force'].start], rotation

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

    def _predicted(self, t_s: float) -> list:
        """Each channel's ``[y, y']`` at ``t_s`` (a default for the uninitialised ones).

        A channel whose encoder sample is newer than ``t_s`` by up to one encoder period
        (``max_sample_period_s``) is predicted back to ``t_s``: the estimate published for
        an IMU sample is the state at that sample's time, whichever encoder came last.
        """
        hgo = self.hgo
        back_s = self.config.max_sample_period_s
        return [hgo.predict_channel(ch, t_s, back_s) if hgo.initialized(ch) else
                [self._default_length() if ch == 0 else 0.0, 0.0] for ch in range(3)]

    def _sigma(self, t_s: float) -> list:
        return self._model(t_s, self._predicted(t_s))[0]

    def _default_length(self) -> float:
        if self._fixed:
            return self.params.actuator.fixed_length_m
        return self.params.link.length_min_m

    # --- output ------------------------------------------------------------------------

    def estimate(self, t_s: float) -> Estimate:
        """Predicted estimate at ``t_s``; ``f_L`` from the model at that estimate.

        Raises:
            EstimatorFailure: no finite estimate exists (class docstring).
        """
        t_s = float(t_s)
        memo = self._sample_prediction
        if memo is not None and memo[0] == t_s and memo[1] == self.hgo.version:
            z = memo[2]
        else:
            z = self._predicted(t_s)
        _, link_force, rotation = self._model(t_s, z)
        omega = self.attitude.omega_tuple
        numbers = (t_s, link_force, *z[0], *z[1], *z[2], *rotation, *omega)
        if not all(map(math.isfinite, numbers)):
            raise EstimatorFailure('state_not_finite', 'the predicted state or the model\'s '
                                   'link force is not finite')
        cfg = self.config
        # A fixed-length link has no winch encoder: its l channel may never be initialised
        # and is not part of the test (l is the known constant).
        measured = (1, 2) if self._fixed else (0, 1, 2)
        converged = (all(self.hgo.initialized(ch) for ch in measured)
                     and not self._prediction_only
                     and self._attitude_residual < cfg.converged_attitude_rad
                     and all(v < cfg.converged_innovation for v in self._innovation[1:])
                     and (self._fixed or self._innovation[0] < cfg.converged_innovation))
        rotation_wr = np.array(rotation).reshape(3, 3)
        if not is_rotation(rotation_wr):
            raise EstimatorFailure('state_invalid', f'the attitude {rotation_wr.tolist()} is '
                                   'not a rotation')
        # Checked as TetherState's constructor would (finite numbers, a rotation within
        # is_rotation's tolerance): built without its per-field numpy checks, which cost more
        # than the rest of the estimate.
        state = object.__new__(TetherState)
        for name, value in (('q', np.array((z[0][0], z[1][0], z[2][0]))),
                            ('q_dot', np.array((z[0][1], z[1][1], z[2][1]))),
                            ('rotation_wr', rotation_wr), ('omega_r', np.array(omega))):
            object.__setattr__(state, name, value)
        health = EstimatorHealth(converged=converged, prediction_only=self._prediction_only,
                                 eta_sign=self._sign,
                                 sign_confirmed=self.params.link.link_type != 'bar',
                                 last_update=SensorTimes(**self._times))
        return Estimate(t_s=t_s, state=state, link_force_n=link_force,
                        gyro_bias_flu_rad_s=self.attitude.gyro_bias_flu_rad_s, health=health)
