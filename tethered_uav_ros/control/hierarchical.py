"""Hierarchical controllers HC^a, HC^b and HC^c (Sect. 4.5), FLU body, ENU world.

Outer loop (translation and link actuator), docs/conventions_and_model.md, section 4, with
the errata of its section 6 (the chapter prints ``q'`` twice in (4.34), ``j''*`` in (4.35)
and the thrust with the body z axis down in (4.36))::

    q''*      = q''_d + K_D (q'_d - q') + K_P (q_d - q) [+ K_I int (q_d - q)]  (4.34)
    taubar_W  = Jbar_W l''* - f_L_d                                            (4.35)
    F*        = R_C (m abar_x + m J_q q''* + m g R_C^T e3 + f_L_d d)           (4.36)
    f_R       = |F*| (clamped to the thrust bounds),  z* = F* / |F*|           (4.37)
    R*        = rotation_from_thrust_axis_and_yaw(z*, psi_d)                   (4.38)

``abar_x``, ``J_q`` and ``d`` are evaluated at the measured ``(q, q')`` and the platform
motion. Substituting ``F*``, ``taubar_W`` into (4.10) shows that ``(q''*, f_L_d)`` solves it
exactly when the thrust acts along ``z*``: the outer loop linearises the translation, and the
residual comes only from the attitude lag of the inner loop.

``R*`` uses the ZYX yaw of :func:`~tethered_uav_ros.core.frames.
rotation_from_thrust_axis_and_yaw` (the flatness map's construction), so on the reference
``R* = R_d``. The chapter's (4.38) fixes the heading ``x'_R = R_z(psi) e1`` with ``y = z x x'``
(the ZXY yaw of Mellinger-Kumar), which differs from the ZYX yaw once the vehicle tilts.

Inner loop (attitude), with the erratum that the nominal rates are expressed in the current
body frame (``R^T R* omega_d``)::

    e_R     = -(1/2) vee(R*^T R - R^T R*)                                      (4.39)
    omega*  = R^T R* omega_d + K_w e_R                                         (4.40)
    omega'* = R^T R* omega'_d + K_wD (R^T R* omega_d - omega) + K_wP e_R       (4.41)
    tau_R   = J omega'* + omega x J omega                                      (4.42)

``omega_d``, ``omega'_d`` (in the nominal body frame) and, for ``y^b``, ``f_L_d`` come from
the flatness map of the reference (:class:`~tethered_uav_ros.core.flatness.FlatnessMap`).
The :class:`~tethered_uav_ros.control.base.Command` carries both the rate command (4.40),
what PX4 takes, and the torque (4.42) for a torque-level plant.

Outputs (``output``):

- ``'a'``: ``y^a = (l, phi, delta, f_L, psi)``, active actuator; ``f_L_d`` is the reference.
- ``'b'``: ``y^b = (l, phi, delta, theta_A, psi)``, active actuator: the reference is mapped
  to ``y^a`` by the flatness map ``g_a`` (4.27)-(4.28) (one evaluation of the ``'b'`` map gives
  ``f_L_d`` together with ``omega_d``, ``omega'_d``) and the ``'a'`` law is applied (4.43).
- ``'c'``: ``y^c = (l, phi, delta, psi)``, passive actuator: ``f_L_d = Jbar_W l''* -
  taubar_W'`` ((4.31) evaluated at the commanded acceleration, which keeps the outer loop
  exact; on the reference it is the nominal force); no winch force is commanded.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from tethered_uav_ros.control.base import (ActuatorLimits, Command, check_update, clamp_rate_norm,
                                           level_hold, singularity_hold_thrust_n)
from tethered_uav_ros.control.extended_model import OUTPUT_SETS
from tethered_uav_ros.core.errors import SingularityError
from tethered_uav_ros.core.flatness import FlatnessMap
from tethered_uav_ros.core.frames import (E3, link_direction, rotation_from_thrust_axis_and_yaw,
                                          vee, wrap_angle)
from tethered_uav_ros.core.model import (TetherState, acceleration_bias, check_regular,
                                         link_jacobian)
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import Rule, check_fields, param

if TYPE_CHECKING:
    from tethered_uav_ros.core.flatness import FlatOutputs

HC_OUTPUTS = ('a', 'b', 'c')
_REQUIRED_MODE = {'a': 'active', 'b': 'active', 'c': 'passive'}


def _triple(value) -> np.ndarray:
    """``value`` as 3 floats (a scalar broadcast; another shape raises ValueError)."""
    return np.broadcast_to(np.asarray(value, dtype=float), (3,))


#: A diagonal gain: 3 finite values > 0 (a scalar is broadcast).
_GAIN = Rule('must be 3 finite values > 0 (a diagonal gain; a scalar is broadcast)',
             lambda value: bool(np.all(np.isfinite(_triple(value)))
                                and np.all(_triple(value) > 0.0)))
#: The integral gain: 3 finite values >= 0 (0: no integral action).
_GAIN_OR_0 = Rule('must be 3 finite values >= 0 (0 = no integral action; a scalar is '
                  'broadcast)', lambda value: bool(np.all(np.isfinite(_triple(value)))
                                                   and np.all(_triple(value) >= 0.0)))
#: Why the node cannot change them at run time.
_CACHED = 'the law caches its gains: read-only in a node, restart it to change them'


def _gain(default: tuple, equation: str, unit: str) -> tuple:
    return param(default, description=f'HC gain {equation}', unit=unit, rules=(_GAIN,),
                 note=_CACHED)


@dataclass(frozen=True)
class HierarchicalGains:
    """Diagonal gains of (4.34), (4.40) and (4.41); every entry > 0.

    Attributes:
        kp_q: ``K_q^P`` for ``(l, phi, delta)`` [1/s^2].
        kd_q: ``K_q^D`` [1/s]. The outer error obeys ``e'' + K_D e' + K_P e = 0`` when the
            attitude is exact; the defaults put both poles at -3 1/s.
        kp_attitude: ``K_w^P`` of (4.41) [1/s^2] about the FLU axes.
        kd_attitude: ``K_w^D`` of (4.41) [1/s]; defaults: poles at -20 1/s (roll, pitch),
            -10 1/s (yaw), several times faster than the outer loop.
        k_rate: ``K_w^P`` of the rate command (4.40) [1/s] (its attitude error time constant).
        ki_q: optional integral gain ``K_q^I`` [1/s^3] on ``q_d - q`` (Sect. 4.5.1: "in case
            of model uncertainties or disturbances one can add an integral term"), >= 0;
            default 0 (the chapter's PD law).
        integral_limit: bound of each component of the integrated error [m s, rad s], > 0.
    """

    kp_q: tuple = _gain((9.0, 9.0, 9.0), 'kp_q ((4.34))', '1/s^2')
    kd_q: tuple = _gain((6.0, 6.0, 6.0), 'kd_q ((4.34))', '1/s')
    kp_attitude: tuple = _gain((400.0, 400.0, 100.0), 'kp_attitude ((4.41))', '1/s^2')
    kd_attitude: tuple = _gain((40.0, 40.0, 20.0), 'kd_attitude ((4.41))', '1/s')
    k_rate: tuple = _gain((20.0, 20.0, 10.0), 'k_rate ((4.40))', '1/s')
    ki_q: tuple = param((0.0, 0.0, 0.0), description='HC integral gain ki_q on q_d - q',
                        unit='1/s^3', rules=(_GAIN_OR_0,))
    integral_limit: tuple = param((0.5, 0.5, 0.5), description='bound of each component of '
                                  'the integrated error', unit='m s or rad s', rules=(_GAIN,))

    def __post_init__(self) -> None:
        check_fields(self)
        for item in fields(self):
            object.__setattr__(self, item.name,
                               tuple(float(v) for v in _triple(getattr(self, item.name))))


@dataclass(frozen=True)
class HierarchicalLimits(ActuatorLimits):
    """Actuator bounds and singularity guards of :class:`HierarchicalController`.

    Attributes:
        thrust_min_n, thrust_max_n, torque_max_nm, body_rate_max_rad_s: the bounds of
            :class:`~tethered_uav_ros.control.base.ActuatorLimits`.
        winch_force_max_n: bound of ``|taubar_W|`` [N].
        min_thrust_vector_n: guard on ``|F*|`` [N] (``f_R = 0``: ``z*`` undefined, Table 4.4).
        min_yaw_margin: guard on ``|y_c x z*|`` (``z*`` along the lateral heading axis:
            the attitude of the desired ZYX yaw is not unique).
        hold_attitude_gain_1_s: levelling rate per rad of attitude error in the hold [1/s].
        hold_rate_gain_1_s: rate-tracking gain of the hold's torque [1/s].
    """

    winch_force_max_n: float = 100.0
    min_thrust_vector_n: float = 0.5
    min_yaw_margin: float = 0.05
    hold_attitude_gain_1_s: float = 2.0
    hold_rate_gain_1_s: float = 20.0


class HierarchicalController:
    """``HC^a``, ``HC^b`` or ``HC^c`` (module docstring); the ``Controller`` protocol.

    Static (with the default ``ki_q = 0``): :meth:`engage` records the thrust to hold if the
    first step is singular and resets the optional integral of ``q_d - q``, which is
    integrated only while no bound is active (anti-windup) and frozen in the hold.

    Saturation: ``f_R`` is clamped to ``[thrust_min, thrust_max]``, ``taubar_W`` to
    ``+-winch_force_max``, each torque component to ``+-torque_max`` and the rate command's
    norm to ``body_rate_max``; any clamp gives status ``'saturated'``.

    Singularity guard (Table 4.4: ``f_R = 0``; for ``y^b`` also the map's own ones): when the
    reference's flatness map is singular, ``(q)`` is at ``l = 0`` / ``delta = +-pi/2``,
    ``|F*| < min_thrust_vector_n`` or ``|y_c x z*| < min_yaw_margin``, the command is
    ``'singularity_hold'``: the last good thrust and winch force, and a levelling attitude
    loop at the current yaw (``omega_cmd = k_att e_R`` towards level, torque
    ``J k_rate (omega_cmd - omega) + omega x J omega``, both clamped). The hold is not
    latched: the law is static, so it resumes as soon as the margin is back above 1.
    ``singularity_margin`` is ``min(|F*| / min_thrust_vector_n, |y_c x z*| / min_yaw_margin)``.
    Every returned number is finite.
    """

    def __init__(self, params: SystemParams, output: str = 'a',
                 gains: HierarchicalGains | None = None,
                 limits: HierarchicalLimits | None = None) -> None:
        if output not in HC_OUTPUTS:
            raise ValueError(f'HierarchicalController.output={output!r}: must be one of '
                             f'{HC_OUTPUTS}')
        if params.actuator.mode != _REQUIRED_MODE[output]:
            raise ValueError(f'params.actuator.mode={params.actuator.mode!r}: HC^{output} '
                             f'needs the {_REQUIRED_MODE[output]!r} link actuator')
        self.params = params
        self.output = output
        self.output_names = OUTPUT_SETS[output]
        self.gains = gains if gains is not None else HierarchicalGains()
        self.limits = limits if limits is not None else HierarchicalLimits.from_params(params)
        self.flatness_map = FlatnessMap(params, output)
        self._kp_q, self._kd_q = np.array(self.gains.kp_q), np.array(self.gains.kd_q)
        self._kp_att = np.array(self.gains.kp_attitude)
        self._kd_att = np.array(self.gains.kd_attitude)
        self._k_rate = np.array(self.gains.k_rate)
        self._ki_q = np.array(self.gains.ki_q)
        self._integral_limit = np.array(self.gains.integral_limit)
        self._integral = np.zeros(3)
        self._inertia = params.vehicle.inertia
        self._mass = params.vehicle.mass_kg
        self._jbar = params.actuator.jbar_kg
        self._active = output in ('a', 'b')
        self._last_thrust = self.limits.thrust_min_n
        self._last_winch = 0.0
        #: The platform of the last update (the singularity hold's thrust balances its motion).
        self._platform: PlatformState | None = None
        self._engaged = False

    def engage(self, t: float, state: TetherState, platform: PlatformState,
               link_force_estimate: float | None = None,
               thrust_n: float | None = None) -> None:
        """Record the thrust (and winch force ``-f_L_hat``) a singular first step would hold.

        Without ``thrust_n`` the quasi-static thrust along the current ``z_R``,
        ``z_R . (m (g e3 + p_C'') + f_L_hat d_W)``, is used (``f_L_hat = 0`` if unknown).
        """
        f_l = 0.0 if link_force_estimate is None else float(link_force_estimate)
        if not np.isfinite(f_l):
            raise ValueError(f'link_force_estimate={link_force_estimate}: must be finite')
        if thrust_n is None:
            d_w = platform.rotation_wc @ link_direction(state.q[1], state.q[2])
            force = self._mass * (self.params.gravity_m_s2 * E3 + platform.acceleration_w) \
                + f_l * d_w
            thrust = float(state.rotation_wr[:, 2] @ force)
            if not math.isfinite(thrust):
                # An overflowing platform state: the hover thrust is the defined fallback.
                thrust = self._mass * self.params.gravity_m_s2
        else:
            thrust = float(thrust_n)
            if not np.isfinite(thrust):
                raise ValueError(f'thrust_n={thrust_n}: must be finite')
        limits = self.limits
        self._last_thrust = float(np.clip(thrust, limits.thrust_min_n, limits.thrust_max_n))
        self._last_winch = float(np.clip(-f_l, -limits.winch_force_max_n,
                                         limits.winch_force_max_n))
        self._integral = np.zeros(3)
        self._engaged = True

    def update(self, t: float, state: TetherState, platform: PlatformState,
               reference: FlatOutputs, dt: float) -> Command:
        """The command for ``[t, t + dt]``: (4.34)-(4.42) (module docstring)."""
        dt = check_update('HierarchicalController', self._engaged, dt)
        self._platform = platform
        try:
            nominal = self.flatness_map.evaluate(reference, platform)
            check_regular(state.q)
        except (SingularityError, FloatingPointError):
            # FloatingPointError: the map overflowed away from its singularities (an absurd
            # reference or platform state); the hold is the defined outcome.
            return self._hold(state, 0.0)
        with np.errstate(over='ignore', invalid='ignore'):
            return self._track(state, platform, reference, nominal, dt)

    def _track(self, state: TetherState, platform: PlatformState, reference: FlatOutputs,
               nominal, dt: float) -> Command:
        """(4.34)-(4.42) at a regular point; the hold when a value is not finite."""
        limits, gains_kp, gains_kd = self.limits, self._kp_q, self._kd_q
        q, q_dot = state.q, state.q_dot
        error = reference.q[0] - q
        error[1] = wrap_angle(error[1])
        q_ddot_star = (reference.q[2] + gains_kd * (reference.q[1] - q_dot) + gains_kp * error
                       + self._ki_q * self._integral)
        if self.output == 'a':
            f_l_d = float(reference.force[0])
        elif self.output == 'b':
            f_l_d = nominal.link_force
        else:
            f_l_d = self._jbar * q_ddot_star[0] - self.params.actuator.passive_force_n
        m, rotation_c = self._mass, platform.rotation_wc
        force_c = (m * acceleration_bias(q, q_dot, platform) + m * link_jacobian(q) @ q_ddot_star
                   + m * self.params.gravity_m_s2 * rotation_c.T @ E3
                   + f_l_d * link_direction(q[1], q[2]))
        thrust_vector = rotation_c @ force_c
        norm = float(np.linalg.norm(thrust_vector))
        margin = norm / limits.min_thrust_vector_n
        if not margin >= 1.0:
            return self._hold(state, margin)
        z_star = thrust_vector / norm
        yaw_d = float(reference.yaw[0])
        lateral = np.array([-np.sin(yaw_d), np.cos(yaw_d), 0.0])
        margin = min(margin, float(np.linalg.norm(np.cross(lateral, z_star)))
                     / limits.min_yaw_margin)
        if not margin >= 1.0:
            return self._hold(state, margin)
        rotation_star = rotation_from_thrust_axis_and_yaw(z_star, yaw_d)
        thrust = float(np.clip(norm, limits.thrust_min_n, limits.thrust_max_n))
        saturated = thrust != norm
        winch, winch_force = dict(winch_force_n=None, winch_force_rate_n_s=None), 0.0
        if self._active:
            raw = self._jbar * q_ddot_star[0] - f_l_d
            winch_force = float(np.clip(raw, -limits.winch_force_max_n,
                                        limits.winch_force_max_n))
            saturated = saturated or winch_force != raw
        rates, torque, rotation_saturated = self._attitude(state, rotation_star,
                                                           nominal.state.omega_r,
                                                           nominal.omega_dot)
        if not (np.isfinite(rates).all() and np.isfinite(torque).all()
                and math.isfinite(thrust) and math.isfinite(winch_force)):
            # An overflowing state (e.g. absurd body rates): no defined command but the hold.
            return self._hold(state, margin)
        if self._active:
            winch = self._winch(winch_force)
            self._last_winch = winch_force
        self._last_thrust = thrust
        if not (saturated or rotation_saturated):
            # Anti-windup: integrate only while no actuator bound is active.
            self._integral = np.clip(self._integral + error * dt, -self._integral_limit,
                                     self._integral_limit)
        return Command(thrust_n=thrust, thrust_rate_n_s=0.0, body_rates_flu=rates,
                       torque_flu_nm=torque,
                       status='saturated' if saturated or rotation_saturated else 'tracking',
                       singularity_margin=margin,
                       thrust_bounds_n=(limits.thrust_min_n, limits.thrust_max_n), **winch)

    def _attitude(self, state: TetherState, rotation_star: np.ndarray, omega_d: np.ndarray,
                  omega_dot_d: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Rates (4.40) and torque (4.41)-(4.42) towards ``R*``; ``(rates, torque, clamped)``."""
        rotation, omega, inertia = state.rotation_wr, state.omega_r, self._inertia
        attitude_error = -0.5 * vee(rotation_star.T @ rotation - rotation.T @ rotation_star)
        relative = rotation.T @ rotation_star
        omega_nominal = relative @ omega_d
        rates, rate_clamped = self._clamp_rates(omega_nominal + self._k_rate * attitude_error)
        omega_dot_star = (relative @ omega_dot_d + self._kd_att * (omega_nominal - omega)
                          + self._kp_att * attitude_error)
        raw = inertia @ omega_dot_star + np.cross(omega, inertia @ omega)
        torque = np.clip(raw, -self.limits.torque_max_nm, self.limits.torque_max_nm)
        return rates, torque, rate_clamped or bool(np.any(torque != raw))

    def _clamp_rates(self, rates: np.ndarray) -> tuple[np.ndarray, bool]:
        return clamp_rate_norm(rates, self.limits.body_rate_max_rad_s)

    def _winch(self, force_n: float) -> dict:
        bound = self.limits.winch_force_max_n
        return dict(winch_force_n=force_n, winch_force_rate_n_s=0.0,
                    winch_force_accel_n_s2=0.0, winch_force_bounds_n=(-bound, bound))

    def _hold(self, state: TetherState, margin: float) -> Command:
        limits = self.limits
        rates, torque = level_hold(state, self._inertia, limits.hold_attitude_gain_1_s,
                                   limits.hold_rate_gain_1_s, limits.body_rate_max_rad_s,
                                   limits.torque_max_nm)
        winch = self._winch(self._last_winch) if self._active else dict(
            winch_force_n=None, winch_force_rate_n_s=None)
        # The height is kept while levelling (the last thrust could be below the weight).
        held = self._last_winch if self._active else self.params.actuator.passive_force_n
        thrust = min(max(singularity_hold_thrust_n(state, self._platform, held, self.params),
                         limits.thrust_min_n), limits.thrust_max_n)
        return Command(thrust_n=thrust, thrust_rate_n_s=0.0, body_rates_flu=rates,
                       torque_flu_nm=torque, status='singularity_hold',
                       singularity_margin=margin if np.isfinite(margin) else 0.0,
                       thrust_bounds_n=(limits.thrust_min_n, limits.thrust_max_n), **winch)
