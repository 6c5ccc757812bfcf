"""The planar IMU-only observer (Sect. 4.8) in FLU.

The errata it follows are those of docs/conventions_and_model.md, sections 5 and 6.

Reduced model (4.87): fixed length ``l``, static platform, motion in the ``x-z`` plane of
``F_C`` with ``R_R = R_y(theta)``; ``x = (phi, phi', theta, theta')``, ``u1 = f_R``,
``u3 = theta'`` (the gyro's ``y`` axis), ``a1 = -g/l``, ``a2 = 1/(m l)``.

Accelerometer in FLU (``z1 = phi + theta``): ``a_x = -(f_L/m) cos z1``,
``a_z = f_R/m - (f_L/m) sin z1``. So ``eta = +-sqrt(a_x^2 + (f_R/m - a_z)^2) = f_L/m`` and
``w = atan2((f_R/m - a_z)/eta, -a_x/eta)`` equals ``z1`` for the right sign of ``eta`` and
``z1 + pi`` for the wrong one (the printed (4.91), (4.95)-(4.96) have the opposite sign and
``a2 u1`` for ``f_R/m``).

State ``z = (phi + theta, phi', phi'')`` (4.92): ``z1' = z2 + u3``, ``z2' = z3``, ``z3' = sigma``
with, differentiating ``z3 = a1 cos(x1) + a2 cos(z1) u1`` (the printed first term of (4.93)
has the wrong sign)::

    sigma = -a1 z2 sin(x1) - a2 u1 sin(z1) (z2 + u3) + a2 u1' cos(z1)

and, replacing ``sin(x1)`` by the accelerometer relation (4.99)
``sin(x1) = (eta/l - z2^2 - a2 sin(z1) u1)/a1``, the terms in ``a2 u1 z2 sin(z1)`` cancel::

    sigma(z, mu) = z2^3 - z2 eta/l - a2 u1 u3 sin(z1) + a2 u1' cos(z1),  mu = (u1, u1', u3, eta)

Two third-order HGOs (4.103)-(4.104), for ``eta_+`` and ``eta_-``, run on the IMU samples
(the chain discretisation of :class:`~tethered_uav_ros.estimation.hgo.ChainHighGainObserver`);
``z2``, ``z3`` are saturated where they enter ``sigma`` (the cubic term is what peaks) and
after every step. The state is recovered by (4.101)-(4.102): ``x1 = angle of h`` with
``h = ((z3 - a2 cos(z1) u1)/a1, (eta/l - z2^2 - a2 sin(z1) u1)/a1)``, ``x2 = z2``,
``x3 = z1 - x1``, ``x4 = u3``. Each candidate predicts the accelerometer (4.105) from its
``x`` (with ``f_L`` of (4.97)); the smoothed prediction errors
``e' = lambda (|a - a_hat| - e)`` select the observer (4.8.4). Once the selected error has
stayed below ``lock_error_m_s2`` and the other one above ``lock_ratio`` times it for
``lock_time_s``, the other observer is switched off. While ``|eta| m`` is below
``min_link_force_n`` the observers only predict (4.106).

Constant elevation (Sect. 4.8.4): with ``phi' = 0`` both observers converge to consistent
estimates (the wrong one to ``phi + pi`` with the right ``theta``), both prediction errors go
to zero, no sign is confirmed and the selection is arbitrary; it becomes decisive as soon as the
elevation moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from tethered_uav_ros.core.frames import rot_y, wrap_angle
from tethered_uav_ros.core.measurements import (GimbalMeasurement, ImuMeasurement,
                                                LinkLengthMeasurement)
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import check_fields, check_positive, param, vector
from tethered_uav_ros.estimation.base import (
    Estimate, EstimatorFailure, EstimatorHealth, SensorTimes)
from tethered_uav_ros.estimation.hgo import (
    EPS_NOTE, ChainHighGainObserver, check_hurwitz, check_sampling)

SIGNS = (1, -1)


@dataclass(frozen=True)
class PlanarObserverConfig:
    """Settings of :class:`PlanarObserver`.

    Attributes:
        eps_s: ``eps`` of the HGOs (4.100) [s].
        alphas: ``(alpha_1, alpha_2, alpha_3)``, ``p^3 + alpha_1 p^2 + alpha_2 p + alpha_3``
            Hurwitz; ``(3, 3, 1)`` puts the three error eigenvalues at ``-1/eps``.
        max_sample_period_s: largest IMU period [s]; ``<= MAX_PERIOD_OVER_EPS * eps``.
        discount_rate_1_s: ``lambda`` of the smoothed prediction errors [1/s] (4.8.4).
        min_link_force_n: below this ``|f_L|`` [N] the observers only predict (4.106).
        max_elevation_rate_rad_s: saturation of ``z2 = phi'`` [rad/s] (operating region).
        max_elevation_accel_rad_s2: saturation of ``z3 = phi''`` [rad/s^2].
        lock_error_m_s2: the selected smoothed error must be below this [m/s^2] to lock.
        lock_ratio: ... and the other one above this multiple of it, > 1.
        lock_time_s: ... for this long [s] before the other observer is switched off.
        lock_min_time_s: no lock before this long [s] after the first sample: a candidate
            that starts consistent with its measurement (the wrong one started near
            ``z1 + pi``) looks better than the right one until the right one's transient
            and its trace in the smoothed error (``~3/lambda``) are over.
        sign_from_link_type: use the link type's known sign (cable ``+``, strut ``-``) and
            run one observer; a bar always runs both.
    """

    eps_s: float = param(0.05, description='planar HGO eps (4.100)', unit='s', min=1e-4,
                         max=10.0, note=EPS_NOTE, tunable=True)
    alphas: tuple = param((3.0, 3.0, 1.0), description='planar HGO (alpha_1..alpha_3), Hurwitz',
                          unit='1', rules=(vector(3, above=0.0),), note='Hurwitz')
    max_sample_period_s: float = param(0.01, description='largest IMU period (<= eps)',
                                       unit='s', min=1e-5, max=1.0)
    discount_rate_1_s: float = param(2.0, description='lambda of the prediction errors',
                                     unit='1/s', min=1e-3, max=1e3)
    min_link_force_n: float = param(0.5, description='below this |f_L| predict only (4.106)',
                                    unit='N', min=1e-3, max=1e3)
    max_elevation_rate_rad_s: float = param(3.0, description="saturation of phi'",
                                            unit='rad/s', min=1e-3, max=100.0)
    max_elevation_accel_rad_s2: float = param(30.0, description="saturation of phi''",
                                              unit='rad/s^2', min=1e-3, max=1e4)
    lock_error_m_s2: float = 0.1
    lock_ratio: float = 5.0
    lock_time_s: float = 1.0
    lock_min_time_s: float = 3.0
    sign_from_link_type: bool = param(False, description="use the link type's sign of eta "
                                      '(cable +, strut -) and run one observer', unit='bool')

    def __post_init__(self) -> None:
        owner = 'PlanarObserverConfig'
        check_fields(self)
        check_positive(self, ('lock_error_m_s2', 'lock_ratio', 'lock_time_s', 'lock_min_time_s'))
        object.__setattr__(self, 'alphas', check_hurwitz(f'{owner}.alphas', self.alphas))
        check_sampling('eps_s', self.eps_s, self.max_sample_period_s)
        if self.lock_ratio <= 1.0:
            raise ValueError(f'{owner}.lock_ratio={self.lock_ratio!r}: must be > 1')


class PlanarObserver:
    """IMU-only observer of the reduced model (Sect. 4.8), :class:`StateEstimator`.

    The encoder updates only record their time (the observer does not use them) and the
    platform is the static one of the reduced model. ``set_inputs`` must give ``f_R'``
    (the DFL controller's compensator state).
    """

    def __init__(self, params: SystemParams, config: PlanarObserverConfig,
                 initial_z: Optional[tuple] = None) -> None:
        if params.actuator.mode != 'fixed':
            raise ValueError(f'PlanarObserver: actuator.mode={params.actuator.mode!r}: the '
                             'reduced model (4.87) needs a fixed-length link')
        self.params, self.config = params, config
        self.length_m = params.actuator.fixed_length_m
        m = params.vehicle.mass_kg
        self._mass = m
        self._a1 = -params.gravity_m_s2 / self.length_m
        self._a2 = 1.0 / (m * self.length_m)
        cfg = config
        lower = (-math.inf, -cfg.max_elevation_rate_rad_s, -cfg.max_elevation_accel_rad_s2)
        upper = (math.inf, cfg.max_elevation_rate_rad_s, cfg.max_elevation_accel_rad_s2)
        self.observers = {s: ChainHighGainObserver(3, 1, cfg.alphas, cfg.eps_s, (True,),
                                                   lower, upper) for s in SIGNS}
        self._initial_z = initial_z
        known = {'cable': 1, 'strut': -1}.get(params.link.link_type)
        self.active = (known,) if cfg.sign_from_link_type and known else SIGNS
        self.prediction_errors = {s: math.inf for s in SIGNS}
        self._eta = {s: 0.0 for s in SIGNS}
        self.selected = self.active[0]
        self.locked = len(self.active) == 1
        self._lock_since: Optional[float] = None
        self._u1 = self._u1_dot = self._u3 = 0.0
        self._t_imu: Optional[float] = None
        self._t_first: Optional[float] = None
        self._prediction_only = True
        self._times = dict.fromkeys(('imu_s', 'link_length_s', 'gimbal_s', 'inputs_s',
                                     'platform_s'))
        #: IMU samples rejected for a missing or non-finite field.
        self.rejected_samples = 0
        #: Restarts after an observer's state stopped being finite.
        self.restarts = 0

    # --- inputs ------------------------------------------------------------------------

    def initialize(self, t_s: float, state: TetherState, thrust_n: float) -> None:
        """Start both observers from a prior ``state`` (e.g. the planned one) at ``t_s``.

        The initialisation phase of Sect. 4.8.3: ``z = (phi + theta, phi', phi'')`` of the
        prior, with ``phi''`` of (4.87) and ``eta = f_L/m`` of (4.97) at the prior and
        ``thrust_n``; both sign hypotheses start there and the selection starts on the
        prior's sign of ``f_L``. Until the first IMU sample :meth:`estimate` returns the
        prior (a controller engaged at ``t_s`` needs an estimate before any sample); later
        samples are ordinary corrections, so an error of the prior decays through the HGOs.
        """
        values = (float(t_s), float(thrust_n))
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f'PlanarObserver.initialize(t_s, thrust_n)={values!r}: must be '
                             'finite')
        t_s, thrust_n = values
        phi, phi_dot = float(state.q[1]), float(state.q_dot[1])
        theta = math.atan2(state.rotation_wr[0, 2], state.rotation_wr[2, 2])
        z1 = phi + theta
        phi_ddot = self._a1 * math.cos(phi) + self._a2 * math.cos(z1) * thrust_n
        eta = self.length_m * (phi_dot ** 2 + self._a1 * math.sin(phi)
                               + self._a2 * math.sin(z1) * thrust_n)
        for sign in self.active:
            self.observers[sign].initialize(0, t_s, (z1, phi_dot, phi_ddot))
            self._eta[sign] = sign * abs(eta)
        if not self.locked:
            self.selected = 1 if eta >= 0.0 else -1
        self._u1, self._u3 = thrust_n, float(state.omega_r[1])
        self._t_imu = self._t_first = t_s

    def set_inputs(self, t_s: float, thrust_n: float, thrust_rate_n_s: float,
                   winch_force_n: float) -> None:
        """``u1 = f_R`` [N] and ``u1' = f_R'`` [N/s]; the winch force is not used (fixed)."""
        values = (float(thrust_n), float(thrust_rate_n_s), float(t_s))
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f'PlanarObserver.set_inputs{values!r}: must be finite')
        self._u1, self._u1_dot, self._times['inputs_s'] = values

    def set_eps(self, eps_s: float) -> None:
        """A new ``eps`` [s] of both HGOs (live tuning): their states are kept.

        Checked as :class:`PlanarObserverConfig` checks it (``ValueError``).
        """
        self.config = replace(self.config, eps_s=float(eps_s))
        for observer in self.observers.values():
            observer.set_eps(self.config.eps_s)

    def set_platform(self, platform_state: PlatformState, t_s: float | None = None) -> None:
        """Recorded only: the reduced model's platform is static (Sect. 4.3)."""
        if t_s is not None:
            self._times['platform_s'] = float(t_s)

    def update_link_length(self, meas: LinkLengthMeasurement) -> None:
        """Not used by the IMU-only observer; the time is recorded for the health."""
        self._times['link_length_s'] = float(meas.t_s)

    def update_gimbal(self, meas: GimbalMeasurement) -> None:
        """Not used by the IMU-only observer; the time is recorded for the health."""
        self._times['gimbal_s'] = float(meas.t_s)

    # --- the model ---------------------------------------------------------------------

    def sigma(self, z: np.ndarray, eta: float) -> float:
        """The third-row nonlinearity of the module docstring at the saturated ``z``."""
        cfg = self.config
        z1 = z[0]
        z2 = min(max(z[1], -cfg.max_elevation_rate_rad_s), cfg.max_elevation_rate_rad_s)
        a2 = self._a2
        return (z2 ** 3 - z2 * eta / self.length_m - a2 * self._u1 * self._u3 * math.sin(z1)
                + a2 * self._u1_dot * math.cos(z1))

    def recover(self, z: np.ndarray, eta: float) -> tuple[float, float, float]:
        """``(phi, phi', theta)`` from ``z`` by (4.101)-(4.102)."""
        a1, a2, u1 = self._a1, self._a2, self._u1
        c = (z[2] - a2 * math.cos(z[0]) * u1) / a1
        s = (eta / self.length_m - z[1] ** 2 - a2 * math.sin(z[0]) * u1) / a1
        phi = math.atan2(s, c)
        return phi, float(z[1]), wrap_angle(z[0] - phi)

    def predicted_specific_force(self, phi: float, phi_dot: float,
                                 theta: float) -> tuple[float, float]:
        """``(a_x, a_z)`` [m/s^2] predicted from ``x`` (4.105, FLU) with ``f_L`` of (4.97)."""
        z1 = phi + theta
        f_l_over_m = self.length_m * (phi_dot ** 2 + self._a1 * math.sin(phi)
                                      + self._a2 * math.sin(z1) * self._u1)
        return -f_l_over_m * math.cos(z1), self._u1 / self._mass - f_l_over_m * math.sin(z1)

    # --- measurements ------------------------------------------------------------------

    def update_imu(self, meas: ImuMeasurement) -> None:
        """One step of the active observers, the prediction errors and the selection.

        A sample with a missing or non-finite field is rejected and counted in
        :attr:`rejected_samples`; an observer whose state is not finite afterwards (an
        absurd sample) restarts from the next sample, counted in :attr:`restarts`.
        """
        try:
            t_s = float(meas.t_s)
            accel = np.asarray(meas.specific_force_flu, dtype=float).reshape(3)
            gyro_y = float(np.asarray(meas.gyro_flu, dtype=float).reshape(3)[1])
        except (TypeError, ValueError, AttributeError):
            self.rejected_samples += 1
            return
        a_x, a_z = float(accel[0]), float(accel[2])
        if not all(math.isfinite(v) for v in (t_s, a_x, a_z, gyro_y)):
            self.rejected_samples += 1
            return
        self._u3 = gyro_y
        vertical = self._u1 / self._mass - a_z
        magnitude = math.hypot(a_x, vertical)
        self._prediction_only = magnitude * self._mass < self.config.min_link_force_n
        if self._t_imu is None:
            self._start(t_s, a_x, vertical, magnitude)
            return
        if not t_s > self._t_imu:
            return
        dt = t_s - self._t_imu
        weight = 1.0 - math.exp(-self.config.discount_rate_1_s * dt)
        for sign in self.active:
            observer = self.observers[sign]
            eta = sign * magnitude
            w = None if self._prediction_only else math.atan2(vertical / eta, -a_x / eta)
            # sigma and lambda = (u3, 0, 0) are held over the interval (4.103)-(4.104); the
            # eta of the previous sample keeps the prediction-only steps meaningful.
            eta_used = self._eta[sign] if self._prediction_only else eta
            forcing = np.array([self._u3, 0.0, self.sigma(observer.z[0], eta_used)])
            observer.step(0, t_s, forcing, w)
            self._eta[sign] = eta_used
            phi, phi_dot, theta = self.recover(observer.z[0], eta_used)
            ax_hat, az_hat = self.predicted_specific_force(phi, phi_dot, theta)
            error = math.hypot(a_x - ax_hat, a_z - az_hat)
            previous = self.prediction_errors[sign]
            self.prediction_errors[sign] = (error if not math.isfinite(previous)
                                            else previous + weight * (error - previous))
        self._t_imu = t_s
        self._times['imu_s'] = t_s
        if not all(math.isfinite(v) for sign in self.active
                   for v in (*self.observers[sign].z[0].tolist(), self._eta[sign],
                             self.prediction_errors[sign])):
            # A finite but absurd sample overflowed an observer: restart both from the next.
            self._t_imu = None
            self.prediction_errors = {s: math.inf for s in SIGNS}
            self.restarts += 1
            return
        self._select(t_s)

    def _start(self, t_s: float, a_x: float, vertical: float, magnitude: float) -> None:
        for sign in self.active:
            eta = sign * magnitude
            if self._initial_z is not None:
                z0 = self._initial_z
            elif self._prediction_only:
                z0 = (0.0, 0.0, 0.0)
            else:
                z0 = (math.atan2(vertical / eta, -a_x / eta), 0.0, 0.0)
            self.observers[sign].initialize(0, t_s, z0)
            self._eta[sign] = eta
        self._t_imu = self._t_first = t_s
        self._times['imu_s'] = t_s

    def _select(self, t_s: float) -> None:
        if self.locked:
            return
        errors = self.prediction_errors
        self.selected = 1 if errors[1] <= errors[-1] else -1
        right, other = errors[self.selected], errors[-self.selected]
        confident = (t_s - self._t_first >= self.config.lock_min_time_s
                     and right < self.config.lock_error_m_s2
                     and other > self.config.lock_ratio * right)
        if not confident:
            self._lock_since = None
        elif self._lock_since is None:
            self._lock_since = t_s
        elif t_s - self._lock_since >= self.config.lock_time_s:
            self.locked = True
            self.active = (self.selected,)

    # --- output ------------------------------------------------------------------------

    def estimate(self, t_s: float) -> Estimate:
        """The selected observer's estimate predicted to ``t_s``; ``f_L = m eta``.

        Raises:
            EstimatorFailure: the state is not finite (a poisoned state).
        """
        sign = self.selected
        z = self.observers[sign].predict(t_s)[0] if self._t_imu is not None else np.zeros(3)
        eta = self._eta[sign]
        try:
            phi, phi_dot, theta = self.recover(z, eta)
        except (ArithmeticError, ValueError) as exc:
            raise EstimatorFailure('state_not_finite', f'planar recovery (4.101): {exc}') \
                from exc
        if not all(math.isfinite(v) for v in (t_s, phi, phi_dot, theta, eta, self._u3)):
            raise EstimatorFailure('state_not_finite', 'the planar observer\'s state is not '
                                   'finite')
        state = TetherState(q=(self.length_m, phi, 0.0), q_dot=(0.0, phi_dot, 0.0),
                            rotation_wr=rot_y(theta), omega_r=(0.0, self._u3, 0.0))
        errors = self.prediction_errors
        converged = (self._t_imu is not None and not self._prediction_only
                     and errors[sign] < self.config.lock_error_m_s2)
        health = EstimatorHealth(converged=converged, prediction_only=self._prediction_only,
                                 eta_sign=sign, sign_confirmed=self.locked,
                                 last_update=SensorTimes(**self._times))
        return Estimate(t_s=float(t_s), state=state, link_force_n=self._mass * eta,
                        gyro_bias_flu_rad_s=np.zeros(3), health=health)
