"""The tethered-system model (4.10)-(4.15) in the FLU convention, numeric form.

State ``x = (q, q', R_R, omega_R)`` with ``q = (l, phi, delta)``, input
``u = (f_R, tau_R, taubar_W)``, platform motion ``X_C^2`` (:class:`PlatformState`).

Translation (4.5) in FLU (thrust along ``+z_R``, docs/conventions_and_model.md, section 2)::

    m p_R'' = f_R R_R e3 - f_L R_C d - m g e3

Relative kinematics (4.4), (4.7) with ``r = l d``, ``J_q = dr/dq`` (4.8)::

    p_R'  = R_C (v_C + Omega_C r + J_q q')
    p_R'' = R_C (abar_x + J_q q''),
    abar_x = Omega_C (v_C + Omega_C r + 2 J_q q') + v_C' + Omega_C' r + J_q' q'

The square system (4.10) solved here literally (``numpy.linalg.solve``) is the chapter's
formulation; :mod:`tethered_uav_ros.core.symbolic` holds the same model in CasADi for the
controllers, and :mod:`tethered_uav_ros.sim.plant` an independent Cartesian formulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tethered_uav_ros.core.errors import SingularityError
from tethered_uav_ros.core.frames import E3, hat, is_rotation, link_direction
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState

#: Below these the pseudo-spherical coordinates are treated as singular (W nearly rank
#: deficient): l [m] and cos(delta) [-]. Relative to O(1) values, 1e-6 keeps cond(W) < 1e7.
MIN_LINK_LENGTH_M = 1e-6
MIN_COS_AZIMUTH = 1e-6


def finite_array(name: str, value, shape: tuple) -> np.ndarray:
    """``value`` as a float array of ``shape``; ``ValueError`` naming ``name`` if not finite."""
    array = np.asarray(value, dtype=float).reshape(shape)
    if not np.all(np.isfinite(array)):
        raise ValueError(f'{name}={array.tolist()}: must be finite')
    return array


@dataclass(frozen=True, eq=False)
class TetherState:
    """The state ``x`` of (4.15).

    Attributes:
        q: ``(l [m], phi [rad], delta [rad])``; ``phi``, ``delta`` in ``F_C``.
        q_dot: ``q'`` [m/s, rad/s, rad/s].
        rotation_wr: ``R_R`` (FLU body -> ENU world).
        omega_r: ``omega_R`` body rates [rad/s] in ``F_R`` (FLU).
    """

    q: np.ndarray
    q_dot: np.ndarray
    rotation_wr: np.ndarray
    omega_r: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, 'q', finite_array('TetherState.q', self.q, (3,)))
        object.__setattr__(self, 'q_dot', finite_array('TetherState.q_dot', self.q_dot, (3,)))
        rotation = finite_array('TetherState.rotation_wr', self.rotation_wr, (3, 3))
        if not is_rotation(rotation):
            raise ValueError(f'TetherState.rotation_wr={rotation.tolist()}: must be a rotation')
        object.__setattr__(self, 'rotation_wr', rotation)
        object.__setattr__(self, 'omega_r',
                           finite_array('TetherState.omega_r', self.omega_r, (3,)))


@dataclass(frozen=True, eq=False)
class Inputs:
    """The input ``u`` of (4.15).

    Attributes:
        thrust_n: collective thrust ``f_R`` [N] along ``+z_R``.
        torque_flu_nm: ``tau_R`` [N m] in ``F_R``.
        winch_force_n: ``taubar_W = tau_W / r_W`` [N] (ignored for passive / fixed links,
            where the passive force or the anchor reaction takes its place).
    """

    thrust_n: float
    torque_flu_nm: np.ndarray
    winch_force_n: float = 0.0

    def __post_init__(self) -> None:
        for name in ('thrust_n', 'winch_force_n'):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise ValueError(f'Inputs.{name}={value}: must be finite')
            object.__setattr__(self, name, value)
        object.__setattr__(self, 'torque_flu_nm',
                           finite_array('Inputs.torque_flu_nm', self.torque_flu_nm, (3,)))


def check_regular(q: np.ndarray) -> None:
    """Raise :class:`SingularityError` at ``l = 0`` or ``delta = +-pi/2`` ((4.10) rank loss)."""
    if abs(q[0]) < MIN_LINK_LENGTH_M:
        raise SingularityError('link_length_zero', float(q[0]))
    if abs(np.cos(q[2])) < MIN_COS_AZIMUTH:
        raise SingularityError('azimuth_pole', float(q[2]))


def link_jacobian(q: np.ndarray) -> np.ndarray:
    """``J_q = d(l d)/dq`` (4.8), columns ``d``, ``l dd/dphi``, ``l dd/ddelta``."""
    length, phi, delta = q
    cphi, sphi, cdel, sdel = np.cos(phi), np.sin(phi), np.cos(delta), np.sin(delta)
    return np.array([
        [cdel * cphi, -length * cdel * sphi, -length * sdel * cphi],
        [-sdel, 0.0, -length * cdel],
        [cdel * sphi, length * cdel * cphi, -length * sdel * sphi],
    ])


def link_jacobian_dot(q: np.ndarray, q_dot: np.ndarray) -> np.ndarray:
    """Time derivative ``J_q'`` of (4.8) along ``q'``."""
    length, phi, delta = q
    length_dot, phi_dot, delta_dot = q_dot
    cphi, sphi, cdel, sdel = np.cos(phi), np.sin(phi), np.cos(delta), np.sin(delta)
    d_phi = np.array([-cdel * sphi, 0.0, cdel * cphi])
    d_del = np.array([-sdel * cphi, -cdel, -sdel * sphi])
    d_phiphi = np.array([-cdel * cphi, 0.0, -cdel * sphi])
    d_phidel = np.array([sdel * sphi, 0.0, -sdel * cphi])
    d_deldel = -link_direction(phi, delta)
    col0 = d_phi * phi_dot + d_del * delta_dot
    col1 = length_dot * d_phi + length * (d_phiphi * phi_dot + d_phidel * delta_dot)
    col2 = length_dot * d_del + length * (d_phidel * phi_dot + d_deldel * delta_dot)
    return np.column_stack((col0, col1, col2))


def acceleration_bias(q: np.ndarray, q_dot: np.ndarray, platform: PlatformState) -> np.ndarray:
    """``abar_x`` of (4.7): the part of ``R_C^T p_R''`` not multiplied by ``q''`` [m/s^2]."""
    r = q[0] * link_direction(q[1], q[2])
    omega = hat(platform.angular_velocity_c)
    jq_qdot = link_jacobian(q) @ q_dot
    return (omega @ (platform.velocity_c + omega @ r + 2.0 * jq_qdot)
            + platform.velocity_c_dot + hat(platform.angular_velocity_c_dot) @ r
            + link_jacobian_dot(q, q_dot) @ q_dot)


def w_matrix(q: np.ndarray, params: SystemParams) -> np.ndarray:
    """``W`` of (4.10): ``[[m J_q, d], [Jbar_W e1^T, -1]]``."""
    w = np.zeros((4, 4))
    w[:3, :3] = params.vehicle.mass_kg * link_jacobian(q)
    w[:3, 3] = link_direction(q[1], q[2])
    w[3, 0] = params.actuator.jbar_kg
    w[3, 3] = -1.0
    return w


def thrust_term_c(state: TetherState, thrust_n: float, platform: PlatformState) -> np.ndarray:
    """``f_R R_C^T R_R e3``: the thrust in ``F_C`` (FLU sign of ``a_fR`` in (4.9))."""
    return thrust_n * platform.rotation_wc.T @ state.rotation_wr @ E3


def forward_dynamics(state: TetherState, inputs: Inputs, platform: PlatformState,
                     params: SystemParams) -> tuple[np.ndarray, float]:
    """``(q'', f_L)`` from (4.11)-(4.12), by solving the square system (4.10).

    Active actuator: ``taubar_W`` is the input. Passive: ``taubar_W = taubar_W'`` (Table 4.3).
    Fixed length: ``l' = l'' = 0``; the first three rows of (4.10) are solved for
    ``(phi'', delta'', f_L)`` and the fourth row is the anchor reaction (Table 4.3).
    """
    q, q_dot = state.q, state.q_dot
    check_regular(q)
    m = params.vehicle.mass_kg
    rhs = (-m * acceleration_bias(q, q_dot, platform)
           - m * params.gravity_m_s2 * platform.rotation_wc.T @ E3
           + thrust_term_c(state, inputs.thrust_n, platform))
    mode = params.actuator.mode
    if mode == 'fixed':
        a = np.column_stack((m * link_jacobian(q)[:, 1:], link_direction(q[1], q[2])))
        phi_ddot, delta_ddot, f_l = np.linalg.solve(a, rhs)
        return np.array([0.0, phi_ddot, delta_ddot]), float(f_l)
    winch = inputs.winch_force_n if mode == 'active' else params.actuator.passive_force_n
    solution = np.linalg.solve(w_matrix(q, params), np.append(rhs, winch))
    return solution[:3], float(solution[3])


def angular_acceleration(omega_r: np.ndarray, torque_flu_nm: np.ndarray,
                         params: SystemParams) -> np.ndarray:
    """``omega_R'`` from (4.3): ``J_R^{-1} (-omega_R x J_R omega_R + tau_R)``."""
    inertia = params.vehicle.inertia
    return np.linalg.solve(inertia, torque_flu_nm - np.cross(omega_r, inertia @ omega_r))


def vehicle_position_w(q: np.ndarray, platform: PlatformState) -> np.ndarray:
    """``p_R = p_C + l R_C d`` [m] in ``F_W``."""
    return platform.position_w + q[0] * platform.rotation_wc @ link_direction(q[1], q[2])


def vehicle_velocity_w(q: np.ndarray, q_dot: np.ndarray,
                       platform: PlatformState) -> np.ndarray:
    """``p_R'`` from (4.4) [m/s] in ``F_W``."""
    r = q[0] * link_direction(q[1], q[2])
    return platform.rotation_wc @ (platform.velocity_c + np.cross(platform.angular_velocity_c, r)
                                   + link_jacobian(q) @ q_dot)


def link_coordinates(position_w: np.ndarray, platform: PlatformState) -> np.ndarray:
    """Inverse kinematics ``q = (l, phi, delta)`` of a vehicle position [m] in ``F_W``."""
    r_c = platform.rotation_wc.T @ (np.asarray(position_w, dtype=float) - platform.position_w)
    length = float(np.linalg.norm(r_c))
    if length < MIN_LINK_LENGTH_M:
        raise SingularityError('link_length_zero', length)
    return np.array([length, np.arctan2(r_c[2], r_c[0]),
                     -np.arcsin(np.clip(r_c[1] / length, -1.0, 1.0))])


def quasi_static_force_w(state: TetherState, platform: PlatformState, link_force_n: float,
                         params: SystemParams) -> np.ndarray:
    """``m (g e3 + p_C'') + f_L d_W`` [N] (world): the thrust vector of (4.5) at rest on the link.

    The force the rotors must give to balance the weight, the platform's acceleration and
    the link force ``f_L`` (along ``d_W = R_C d``) with ``q' = q'' = 0``.
    """
    d_w = platform.rotation_wc @ link_direction(state.q[1], state.q[2])
    return (params.vehicle.mass_kg * (params.gravity_m_s2 * E3 + platform.acceleration_w)
            + float(link_force_n) * d_w)


def quasi_static_thrust_n(state: TetherState, platform: PlatformState, link_force_n: float,
                          params: SystemParams) -> float:
    """``z_R . (m (g e3 + p_C'') + f_L d_W)`` [N]: the translation (4.5) at rest on the link.

    The thrust along the current ``z_R`` that balances the weight, the platform's acceleration
    and the link force ``f_L`` (along ``d_W = R_C d``) with ``q' = q'' = 0``; the
    compensators of the controllers start from it (docs/controllers.md, Engage). A hold
    uses :func:`hold_thrust_n` instead: this projection shrinks with the tilt of ``z_R``
    off the force and lets a tilted vehicle sink.
    """
    return float(state.rotation_wr[:, 2] @ quasi_static_force_w(state, platform, link_force_n,
                                                                params))


def hold_thrust_n(rotation_wr: np.ndarray, force_w: np.ndarray, vehicle) -> float:
    """Thrust [N] along ``z_R`` whose vertical component balances that of ``force_w``.

    ``f_R = F_z / max(z_R . e3, cos(max_tilt))``, clamped to ``[thrust_min, thrust_max]`` of
    ``vehicle`` (:class:`~tethered_uav_ros.core.params.VehicleParams`); ``force_w`` is what
    the thrust must give at rest, :func:`quasi_static_force_w` (4.5): the weight plus the
    platform's acceleration plus the link force's pull. The holds (the supervisor's safe and
    failsafe holds, the controllers' singularity holds) command it with zero body rates or
    while levelling: the height is kept whatever the attitude, where the projection
    ``z_R . F`` (:func:`quasi_static_thrust_n`) falls with the cosine of the tilt off ``F``
    (a hold from a tilted attitude sank). Beyond ``max_tilt`` the thrust is that of
    ``max_tilt`` (the vertical balance would ask for ever more thrust, and most of it would
    push sideways); a ``z_R`` at or below the horizontal with ``max_tilt >= pi / 2`` gets the
    thrust bound. ``F_z <= 0`` (the link pushes the vehicle up harder than its weight) or
    not a number gets the lower bound: the result is always finite.
    """
    lower, upper = vehicle.thrust_min_n, vehicle.thrust_max_n
    vertical_n = float(force_w[2])
    if not vertical_n > 0.0:
        return lower
    cosine = float(rotation_wr[2, 2])
    if not cosine >= math.cos(vehicle.max_tilt_rad):
        # Tilted beyond max_tilt (or an attitude that is not a number).
        cosine = math.cos(vehicle.max_tilt_rad)
    if not cosine > 0.0:
        return upper
    return min(max(vertical_n / cosine, lower), upper)
