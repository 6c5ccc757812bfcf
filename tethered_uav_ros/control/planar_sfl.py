"""Static feedback linearization ``SFL^b_r`` of the planar reduced model (Sect. 4.6.4).

Reduced model (4.87): fixed length ``l``, static platform with ``R_C = I``, motion in the
``x-z`` plane (``delta = 0``), ``R_R = R_y(theta)`` (FLU: thrust along
``(sin theta, 0, cos theta)``)::

    phi''   = a1 cos(phi) + a2 cos(phi + theta) f_R,   a1 = -g / l,  a2 = 1 / (m l)
    theta'' = a3 tau_y,                                a3 = 1 / J_yy

Outputs ``y_r^b = (phi, theta_A)`` with ``theta_A = theta`` in the plane (while the link
points to ``+x_W``, ``cos phi > 0``; see :mod:`tethered_uav_ros.core.flatness`). Both have
relative degree 2 and the decoupling matrix is ``diag(a2 cos(phi + theta), a3)``
(:func:`decoupling_matrix`), so the static law is::

    v       = y_d'' + K_D (y_d' - y') + K_P (y_d - y)
    f_R     = (v1 - a1 cos phi) / (a2 cos(phi + theta)),   tau_y = v2 / a3

Singularity (erratum of Table 4.4, docs/conventions_and_model.md, section 6): the matrix
loses rank where ``cos(phi + theta) = 0``, i.e. where the thrust is parallel to the link
and cannot move ``phi``; it is regular at ``theta_A = 0`` (there it is
``diag(a2 cos phi, a3)``, singular only for a vertical link). Checked numerically against
the 3D model in the tests.

Sampled-data realisation (the command is held over the period ``T``): the thrust carries
its rate along the closed-loop flow, ``f_R' = df_R/dt`` with ``phi'' = v1`` and
``v1' = phi_d''' + K_D (phi_d'' - v1) + K_P (phi_d' - phi')`` (``phi_d'''`` is row 3 of
the reference's ``q`` jet), so the thrust profile is exact to first order; the torque is
held at its mid-period value, extrapolated from the last two samples
(``tau = (1.5 v2_k - 0.5 v2_{k-1}) / a3``; the reference has no ``theta_d'''``). Both make
the sampling error O(T^2).

Body-rate command (for a rate-controlled vehicle): ``(0, omega_y, 0)`` with
``omega_y = theta' + v2 T``, the pitch rate the commanded angular acceleration reaches at the
end of the period (the DFL's convention); the torque is ``(0, tau_y, 0)``.

Singularity guard: while ``|cos(phi + theta)| < min_cos_thrust_link`` the controller is in
``'singularity_hold'``: the thrust is held at the last regular value (rate zero), while the
``theta`` channel, whose row of the decoupling matrix stays regular, keeps tracking its
reference, which moves the vehicle out of the singular set whenever the reference itself is
regular. The hold is not latched (the law is static). ``singularity_margin`` is
``|cos(phi + theta)| / min_cos_thrust_link``. Every returned number is finite: where the
arithmetic itself fails (an overflowing state), the command is ``'singularity_hold'`` with
the last thrust, zero body rates and zero torque, and the controllers' own states stay as
they were.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from tethered_uav_ros.control.base import ActuatorLimits, Command, check_update
from tethered_uav_ros.control.dfl import _clamped_polynomial
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.outputs import pitch_rad
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState

if TYPE_CHECKING:
    from tethered_uav_ros.core.flatness import FlatOutputs


@dataclass(frozen=True)
class PlanarSflGains:
    """PD gains of the two decoupled error dynamics ``e'' + K_D e' + K_P e = 0``.

    Attributes:
        kp_elevation [1/s^2], kd_elevation [1/s]: ``phi``; defaults: poles -4, -6.
        kp_thrust_angle [1/s^2], kd_thrust_angle [1/s]: ``theta``; defaults: poles -8, -12.
    """

    kp_elevation: float = 24.0
    kd_elevation: float = 10.0
    kp_thrust_angle: float = 96.0
    kd_thrust_angle: float = 20.0

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value <= 0.0:
                raise ValueError(f'PlanarSflGains.{item.name}={value!r}: must be finite > 0')
            object.__setattr__(self, item.name, float(value))


@dataclass(frozen=True)
class PlanarSflLimits(ActuatorLimits):
    """Bounds and the singularity guard of :class:`PlanarSflController`.

    Attributes:
        thrust_min_n, thrust_max_n, torque_max_nm, body_rate_max_rad_s: the bounds of
            :class:`~tethered_uav_ros.control.base.ActuatorLimits` (``|tau_y|``,
            ``|omega_y|``).
        min_cos_thrust_link: guard on ``|cos(phi + theta)|`` (thrust along the link), in
            ``(0, 1)``; at the default 0.05 the law's thrust gain ``1/(a2 cos)`` is at most
            20 m l.
    """

    min_cos_thrust_link: float = 0.05

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.min_cos_thrust_link < 1.0:
            raise ValueError(f'PlanarSflLimits.min_cos_thrust_link={self.min_cos_thrust_link}'
                             ': must be in (0, 1)')


def planar_coefficients(params: SystemParams) -> tuple[float, float, float]:
    """``(a1 [1/s^2], a2 [1/(kg m)], a3 [1/(kg m^2)])`` of (4.87)."""
    length = params.actuator.fixed_length_m
    return (-params.gravity_m_s2 / length, 1.0 / (params.vehicle.mass_kg * length),
            1.0 / params.vehicle.inertia[1, 1])


def decoupling_matrix(params: SystemParams, phi_rad: float, theta_rad: float) -> np.ndarray:
    """``d(phi'', theta'')/d(f_R, tau_y) = diag(a2 cos(phi + theta), a3)`` of (4.87)."""
    _, a2, a3 = planar_coefficients(params)
    return np.diag([a2 * math.cos(phi_rad + theta_rad), a3])


def _engage_thrust(params: SystemParams, limits, thrust_n: float | None) -> float:
    """The thrust a planar controller engages with: ``thrust_n`` (or the weight), clamped."""
    thrust = (params.vehicle.mass_kg * params.gravity_m_s2 if thrust_n is None
              else float(thrust_n))
    if not math.isfinite(thrust):
        raise ValueError(f'thrust_n={thrust_n}: must be finite')
    return min(max(thrust, limits.thrust_min_n), limits.thrust_max_n)


#: What an absurd (overflowing) state raises in the float arithmetic of the laws: overflow
#: of ``**``, a math domain error (``sin(inf)``), or the Command refusing a non-finite value.
_NUMERIC_FAILURES = (ArithmeticError, ValueError)


def _numeric_hold(limits: PlanarSflLimits, thrust_n: float) -> Command:
    """The command when the law has no finite value: the last thrust, no rates, no torque."""
    return Command(thrust_n=thrust_n, thrust_rate_n_s=0.0, body_rates_flu=np.zeros(3),
                   torque_flu_nm=np.zeros(3), winch_force_n=None, winch_force_rate_n_s=None,
                   status='singularity_hold', singularity_margin=0.0,
                   thrust_bounds_n=(limits.thrust_min_n, limits.thrust_max_n))


def _check_update(owner: str, engaged: bool, dt: float, reference: FlatOutputs) -> float:
    """Validate the arguments of a planar controller's ``update``; return ``dt`` [s]."""
    dt = check_update(owner, engaged, dt)
    if reference.thrust_angle is None:
        raise ValueError(f'reference.thrust_angle=None: {owner} tracks (phi, theta_A)')
    return dt


class PlanarSflController:
    """``SFL^b_r`` (module docstring); the ``Controller`` protocol of control/base.py.

    Needs ``params.actuator.mode == 'fixed'`` (the fixed length of (4.87)) and a diagonal
    ``J_R`` entry ``J_yy``. The state is read as ``phi = q[1]``, ``phi' = q'[1]``,
    ``theta`` = :func:`~tethered_uav_ros.core.outputs.pitch_rad` of ``R_R``,
    ``theta' = omega_y``; the reference as ``phi_d`` = ``reference.q[:, 1]`` and ``theta_d``
    = ``reference.thrust_angle``.
    """

    output_names = ('elevation', 'thrust_angle')

    def __init__(self, params: SystemParams, gains: PlanarSflGains | None = None,
                 limits: PlanarSflLimits | None = None) -> None:
        if params.actuator.mode != 'fixed':
            raise ValueError(f'params.actuator.mode={params.actuator.mode!r}: SFL^b_r needs '
                             "the fixed-length link ('fixed') of the reduced model (4.87)")
        self.params = params
        self.gains = gains if gains is not None else PlanarSflGains()
        self.limits = limits if limits is not None else PlanarSflLimits.from_params(params)
        self._a1, self._a2, self._a3 = planar_coefficients(params)
        self._last_v2: float | None = None
        self._last_thrust = self.limits.thrust_min_n
        self._engaged = False

    def engage(self, t: float, state: TetherState, platform: PlatformState,
               link_force_estimate: float | None = None,
               thrust_n: float | None = None) -> None:
        """Reset the torque extrapolation; the held thrust starts at ``thrust_n`` (or hover)."""
        self._last_thrust = _engage_thrust(self.params, self.limits, thrust_n)
        self._last_v2 = None
        self._engaged = True

    def update(self, t: float, state: TetherState, platform: PlatformState,
               reference: FlatOutputs, dt: float) -> Command:
        """The command for ``[t, t + dt]`` (module docstring)."""
        dt = _check_update('PlanarSflController', self._engaged, dt, reference)
        saved = (self._last_v2, self._last_thrust)
        try:
            with np.errstate(over='ignore', invalid='ignore'):
                return self._law(state, reference, dt)
        except _NUMERIC_FAILURES:
            self._last_v2, self._last_thrust = None, saved[1]
            return _numeric_hold(self.limits, saved[1])

    def _law(self, state: TetherState, reference: FlatOutputs, dt: float) -> Command:
        gains, limits = self.gains, self.limits
        a1, a2, a3 = self._a1, self._a2, self._a3
        phi, phi_dot = float(state.q[1]), float(state.q_dot[1])
        theta, theta_dot = pitch_rad(state.rotation_wr), float(state.omega_r[1])
        phi_jet, theta_jet = reference.q[:, 1], reference.thrust_angle
        v1 = (phi_jet[2] + gains.kd_elevation * (phi_jet[1] - phi_dot)
              + gains.kp_elevation * (phi_jet[0] - phi))
        v2 = (theta_jet[2] + gains.kd_thrust_angle * (theta_jet[1] - theta_dot)
              + gains.kp_thrust_angle * math.remainder(theta_jet[0] - theta, 2.0 * math.pi))
        applied_v2 = v2 if self._last_v2 is None else 1.5 * v2 - 0.5 * self._last_v2
        self._last_v2 = v2
        raw_torque = applied_v2 / a3
        tau_y = min(max(raw_torque, -limits.torque_max_nm), limits.torque_max_nm)
        rate = theta_dot + v2 * dt
        omega_y = min(max(rate, -limits.body_rate_max_rad_s), limits.body_rate_max_rad_s)
        saturated = tau_y != raw_torque or omega_y != rate
        cos_sum = math.cos(phi + theta)
        margin = abs(cos_sum) / limits.min_cos_thrust_link
        bounds = (limits.thrust_min_n, limits.thrust_max_n)
        if not margin >= 1.0:
            return Command(thrust_n=self._last_thrust, thrust_rate_n_s=0.0,
                           body_rates_flu=np.array([0.0, omega_y, 0.0]),
                           torque_flu_nm=np.array([0.0, tau_y, 0.0]), winch_force_n=None,
                           winch_force_rate_n_s=None, status='singularity_hold',
                           singularity_margin=margin, thrust_bounds_n=bounds)
        gain = a2 * cos_sum
        numerator = v1 - a1 * math.cos(phi)
        raw_thrust = numerator / gain
        v1_dot = (phi_jet[3] + gains.kd_elevation * (phi_jet[2] - v1)
                  + gains.kp_elevation * (phi_jet[1] - phi_dot))
        # d/dt [(v1 - a1 cos phi) / (a2 cos(phi + theta))] along the closed loop.
        thrust_rate = ((v1_dot + a1 * math.sin(phi) * phi_dot) / gain
                       + numerator * a2 * math.sin(phi + theta) * (phi_dot + theta_dot)
                       / gain ** 2)
        thrust = min(max(raw_thrust, bounds[0]), bounds[1])
        if thrust != raw_thrust:
            saturated, thrust_rate = True, 0.0
        self._last_thrust = thrust
        return Command(thrust_n=thrust, thrust_rate_n_s=thrust_rate,
                       body_rates_flu=np.array([0.0, omega_y, 0.0]),
                       torque_flu_nm=np.array([0.0, tau_y, 0.0]), winch_force_n=None,
                       winch_force_rate_n_s=None,
                       status='saturated' if saturated else 'tracking',
                       singularity_margin=margin, thrust_bounds_n=bounds)


@dataclass(frozen=True)
class PlanarDflGains:
    """Error poles of the dynamically extended planar law (:class:`PlanarDflController`).

    Attributes:
        elevation_poles: four real poles [1/s] of ``e_phi'''' + ... = 0`` (relative degree 4
            w.r.t. ``f_R''``); default ``(-2, -3, -4, -5)``, slower than the planar observer
            (``-1/eps = -20`` at ``eps = 0.05 s``) so the estimate settles first (Sect. 4.8.3).
        thrust_angle_poles: two real poles [1/s] of ``e_theta'' + ... = 0``; default
            ``(-6, -8)``.
    """

    elevation_poles: tuple = (-2.0, -3.0, -4.0, -5.0)
    thrust_angle_poles: tuple = (-6.0, -8.0)

    def __post_init__(self) -> None:
        for name, count in (('elevation_poles', 4), ('thrust_angle_poles', 2)):
            values = tuple(getattr(self, name))
            if len(values) != count or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool)
                    and math.isfinite(v) and v < 0.0 for v in values):
                raise ValueError(f'PlanarDflGains.{name}={values!r}: needs {count} finite '
                                 'real poles < 0')
            object.__setattr__(self, name, tuple(float(v) for v in values))

    def coefficients(self, name: str) -> np.ndarray:
        """``(a_0, ..., a_{r-1})`` of ``prod (s - p_i)`` for ``name`` (``*_poles``)."""
        return np.real(np.poly(getattr(self, name))[::-1][:-1]).copy()


class PlanarDflController:
    """``SFL^b_r`` with the thrust as a compensator state: a planar DFL (Sect. 4.6.4, 4.8.3).

    Why: the IMU-only observer (Sect. 4.8) needs ``u1' = f_R'``, which a static law does not
    have (Sect. 4.8.3: "apply a dynamic compensator"), and a static law fed with an estimate
    passes the estimate's noise straight into ``f_R``. Extending the reduced model (4.87) with
    ``(f_R, f_R')`` and taking ``ubar = (f_R'', tau_y)``, ``phi`` has relative degree 4 and
    ``theta`` relative degree 2 (total 6 = the extended state's dimension, so the
    linearization is exact, like (4.53)). With ``s = phi + theta``, ``A2 = phi''``,
    ``A3 = phi'''``::

        A2      = a1 cos phi + a2 cos(s) f_R
        A3      = -a1 sin(phi) phi' - a2 sin(s) s' f_R + a2 cos(s) f_R'
        phi'''' = b1 + a2 cos(s) f_R'' - a2 a3 sin(s) f_R tau_y,   theta'' = a3 tau_y
        b1      = -a1 cos(phi) phi'^2 - a1 sin(phi) A2 - a2 cos(s) s'^2 f_R
                  - a2 sin(s) A2 f_R - 2 a2 sin(s) s' f_R'

    The decoupling matrix ``[[a2 cos s, -a2 a3 f_R sin s], [0, a3]]`` is triangular with
    determinant ``a2 a3 cos s``: the same singularity as ``SFL^b_r`` (thrust along the link).
    The law is ``tau_y = v2/a3``, ``f_R'' = (v1 - b1 + a2 f_R sin(s) v2)/(a2 cos s)`` with
    ``v1 = phi_d'''' + sum_k a_k (phi_d^(k) - phi^(k))`` (``phi^(k)`` for ``k = 2, 3`` from
    ``A2``, ``A3``) and ``v2`` the PD of ``theta``. ``f_R`` and ``f_R'`` are the controller's
    own states, known exactly; :class:`Command` reports them with ``thrust_accel_n_s2``, so the
    thrust is C1 and the observer is fed the true ``f_R'``.

    Sampling (like :class:`~tethered_uav_ros.control.dfl.DflController`): ``ubar`` is applied
    at its mid-period extrapolation ``1.5 ubar_k - 0.5 ubar_{k-1}`` and the compensator is
    integrated exactly over the period, clamped to the thrust bounds with anti-windup.
    Body-rate command ``omega_y = theta' + v2 T`` as in :class:`PlanarSflController`.

    Singularity guard: while ``|cos(phi + theta)| < min_cos_thrust_link`` the status is
    ``'singularity_hold'``: ``f_R''`` is zero and ``f_R'`` is zeroed (the thrust is held),
    ``theta`` keeps tracking; not latched. Every returned number is finite.
    """

    output_names = ('elevation', 'thrust_angle')

    def __init__(self, params: SystemParams, gains: PlanarDflGains | None = None,
                 limits: PlanarSflLimits | None = None) -> None:
        if params.actuator.mode != 'fixed':
            raise ValueError(f'params.actuator.mode={params.actuator.mode!r}: the planar DFL '
                             "needs the fixed-length link ('fixed') of the reduced model (4.87)")
        self.params = params
        self.gains = gains if gains is not None else PlanarDflGains()
        self.limits = limits if limits is not None else PlanarSflLimits.from_params(params)
        self._a1, self._a2, self._a3 = planar_coefficients(params)
        self._k_phi = self.gains.coefficients('elevation_poles')
        self._k_theta = self.gains.coefficients('thrust_angle_poles')
        self._thrust = self._thrust_rate = 0.0
        self._last_ubar: np.ndarray | None = None
        self._engaged = False

    @property
    def compensator(self) -> tuple[float, float]:
        """``(f_R [N], f_R' [N/s])`` at the start of the next period."""
        return self._thrust, self._thrust_rate

    def engage(self, t: float, state: TetherState, platform: PlatformState,
               link_force_estimate: float | None = None,
               thrust_n: float | None = None) -> None:
        """``f_R`` = ``thrust_n`` (or the weight), ``f_R' = 0``; the extrapolation resets."""
        self._thrust = _engage_thrust(self.params, self.limits, thrust_n)
        self._thrust_rate = 0.0
        self._last_ubar = None
        self._engaged = True

    def update(self, t: float, state: TetherState, platform: PlatformState,
               reference: FlatOutputs, dt: float) -> Command:
        """The command for ``[t, t + dt]``; advances ``(f_R, f_R')`` by ``dt``."""
        dt = _check_update('PlanarDflController', self._engaged, dt, reference)
        saved = (self._thrust, self._thrust_rate)
        try:
            with np.errstate(over='ignore', invalid='ignore'):
                return self._law(state, reference, dt)
        except _NUMERIC_FAILURES:
            self._thrust, self._thrust_rate, self._last_ubar = saved[0], 0.0, None
            return _numeric_hold(self.limits, saved[0])

    def _law(self, state: TetherState, reference: FlatOutputs, dt: float) -> Command:
        limits = self.limits
        a1, a2, a3 = self._a1, self._a2, self._a3
        f, fd = self._thrust, self._thrust_rate
        phi, phi_dot = float(state.q[1]), float(state.q_dot[1])
        theta, theta_dot = pitch_rad(state.rotation_wr), float(state.omega_r[1])
        s, s_dot = phi + theta, phi_dot + theta_dot
        sin_s, cos_s = math.sin(s), math.cos(s)
        phi_ddot = a1 * math.cos(phi) + a2 * cos_s * f
        phi_dddot = -a1 * math.sin(phi) * phi_dot - a2 * sin_s * s_dot * f + a2 * cos_s * fd
        b1 = (-a1 * math.cos(phi) * phi_dot ** 2 - a1 * math.sin(phi) * phi_ddot
              - a2 * cos_s * s_dot ** 2 * f - a2 * sin_s * phi_ddot * f
              - 2.0 * a2 * sin_s * s_dot * fd)
        phi_jet, theta_jet = reference.q[:, 1], reference.thrust_angle
        phi_error = phi_jet[:4] - np.array([phi, phi_dot, phi_ddot, phi_dddot])
        v1 = phi_jet[4] + float(self._k_phi @ phi_error)
        theta_error = np.array([math.remainder(theta_jet[0] - theta, 2.0 * math.pi),
                                theta_jet[1] - theta_dot])
        v2 = theta_jet[2] + float(self._k_theta @ theta_error)
        margin = abs(cos_s) / limits.min_cos_thrust_link
        regular = margin >= 1.0
        thrust_accel = (v1 - b1 + a2 * f * sin_s * v2) / (a2 * cos_s) if regular else 0.0
        ubar = np.array([thrust_accel, v2 / a3])
        if not np.all(np.isfinite(ubar)):
            regular, ubar = False, np.array([0.0, 0.0])
        applied = ubar if self._last_ubar is None or not regular else (
            1.5 * ubar - 0.5 * self._last_ubar)
        self._last_ubar = ubar if regular else None
        raw_torque = float(applied[1])
        tau_y = min(max(raw_torque, -limits.torque_max_nm), limits.torque_max_nm)
        rate = theta_dot + v2 * dt
        omega_y = min(max(rate, -limits.body_rate_max_rad_s), limits.body_rate_max_rad_s)
        bounds = (limits.thrust_min_n, limits.thrust_max_n)
        if not regular:
            fd = 0.0
        rate_used, accel_used, end, end_rate, thrust_saturated = _clamped_polynomial(
            f, fd, float(applied[0]), dt, *bounds)
        self._thrust, self._thrust_rate = end, end_rate
        saturated = thrust_saturated or tau_y != raw_torque or omega_y != rate
        status = 'singularity_hold' if not regular else (
            'saturated' if saturated else 'tracking')
        return Command(thrust_n=f, thrust_rate_n_s=rate_used,
                       body_rates_flu=np.array([0.0, omega_y, 0.0]),
                       torque_flu_nm=np.array([0.0, tau_y, 0.0]), winch_force_n=None,
                       winch_force_rate_n_s=None, status=status,
                       singularity_margin=margin if math.isfinite(margin) else 0.0,
                       thrust_accel_n_s2=accel_used, thrust_bounds_n=bounds)
