"""Contact between the vehicle's landing gear and the platform's surface (simulator side).

The surface is the plane through the link attachment ``O_C`` with normal ``n = z_C``
(``R_C e3`` in ``F_W``): a static platform tilted by a slope angle is a slope, the ship's
rolling, pitching and heaving deck is a moving one. The landing gear is a set of feet,
points ``b_i`` fixed in the body frame ``F_R`` (FLU). Foot ``i`` at ``x_i = p_R + R_R b_i``
with velocity ``v_i = p_R' + R_R (omega_R x b_i)``, relative to the surface point under it
(``v_s = p_C' + omega_W x (x_i - p_C)``, ``omega_W = R_C omega_C``)::

    u_i      = v_i - v_s                              (velocity relative to the deck)
    delta_i  = -n . (x_i - p_C)                       (penetration, > 0 in contact)
    F_n,i    = max(0, k_n delta_i - c_n n . u_i)      (Kelvin-Voigt, never pulls)
    F_t,i    = -k_t s_i - c_t (u_i - (n . u_i) n),    |F_t,i| <= mu F_n,i  (Coulomb cap)
    F_i      = F_n,i n + F_t,i

``s_i`` is the tangential displacement of the foot from its stick point ``a_i`` (a point
fixed on the deck, stored in ``F_C``): while ``|k_t s_i| <= mu F_n,i`` the foot sticks, with
an elastic displacement of at most ``mu F_n / k_t`` (0.1 mm for the defaults) and no drift;
beyond it the stick point is dragged along after each step so that ``|k_t s_i| = mu F_n,i``
(Coulomb sliding, the force opposing the slip). The stick points are set where a foot
touches down and cleared when it lifts off. The vehicle receives ``sum F_i`` at the feet:
the force in ``F_W`` and the torque ``sum b_i x R_R^T F_i`` in ``F_R``.

Why this formulation: a penalty (compliant) contact keeps the plant an ODE that the
simulator's RK4 integrates at its fixed step without event detection or a complementarity
solve, at a cost of a few dozen float operations per foot, paid only when the vehicle's
centre of mass is within reach of the surface (:attr:`ContactModel.reach_m`; in flight the
contact costs one dot product per RK4 stage). The default stiffness puts the stiffest contact
mode (rocking on four feet, ``sqrt(4 k_n |b_xy|^2 / J_xx)`` = 250 rad/s for the default
vehicle) at ``omega dt = 0.5`` for the 2 ms real-time step, inside RK4's stability region
(``|lambda dt| < 2.8``) with margin, and the damping at about 0.35 of critical. The stick
points make resting exact (a regularised Coulomb law ``F_t ~ -mu F_n u / eps`` would let a
loaded foot creep at ``eps F_t / (mu F_n)`` for ever). The contact is passive: the normal
force never pulls, its damper only dissipates, the Coulomb cap only removes energy, so a
bounce cannot gain energy (tested).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import Rule, check_fields, param

#: Feet of a 450 mm quadrotor's landing gear [m] in ``F_R`` (FLU): 0.3 m apart, 8 cm below
#: the centre of mass, so it tips over on its own only beyond atan(0.15 / 0.08) = 62 deg.
DEFAULT_FEET_FLU_M = ((0.15, 0.15, -0.08), (0.15, -0.15, -0.08), (-0.15, 0.15, -0.08),
                      (-0.15, -0.15, -0.08))
#: Surface kinematics of one instant, 21 floats: ``p_C`` (3), ``p_C'`` (3), ``p_C''`` (3),
#: ``R_C`` row-major (9), ``omega_W = R_C omega_C`` (3), all in ``F_W``.
SURFACE_KINEMATICS_SIZE = 21
#: A foot whose slip speed relative to the deck exceeds this [m/s] while the Coulomb cap is
#: active counts as sliding (below it the cap acts on the elastic displacement alone).
SLIDING_SPEED_M_S = 1e-3


def _feet_ok(value) -> bool:
    """At least 3 feet of 3 finite values each, every one below the centre of mass."""
    values = [float(v) for v in value]
    return (len(values) >= 9 and len(values) % 3 == 0
            and all(math.isfinite(v) for v in values)
            and all(z < 0.0 for z in values[2::3]))


#: The rule of :attr:`ContactParams.feet_flu_m`.
FEET_RULE = Rule('must be 3 n finite values (x, y, z per foot, n >= 3), each foot below the '
                 'centre of mass (z < 0 in FLU)', _feet_ok)


@dataclass(frozen=True)
class ContactParams:
    """The landing gear and the contact law (module docstring), validated on creation.

    Attributes:
        feet_flu_m: the feet ``b_i`` [m] in ``F_R`` (FLU), flat ``(x0, y0, z0, x1, ...)``
            (a ROS double array; nested ``((x, y, z), ...)`` is accepted and flattened), at
            least 3, each below the centre of mass (``z < 0``: the gear the vehicle stands
            on).
        normal_stiffness_n_m: ``k_n`` per foot [N/m].
        normal_damping_n_s_m: ``c_n`` per foot [N s/m].
        tangential_stiffness_n_m: ``k_t`` per foot [N/m] of the stick-point spring.
        tangential_damping_n_s_m: ``c_t`` per foot [N s/m].
        friction_coefficient: Coulomb ``mu`` (static = kinetic), >= 0.
    """

    feet_flu_m: tuple = param(tuple(v for foot in DEFAULT_FEET_FLU_M for v in foot),
                              description='landing gear feet b_i in F_R (FLU), x y z per foot',
                              unit='m', rules=(FEET_RULE,), name='feet')
    normal_stiffness_n_m: float = param(2.0e4, description='normal stiffness k_n per foot',
                                        unit='N/m', above=0.0, max=1e8,
                                        name='normal_stiffness')
    normal_damping_n_s_m: float = param(60.0, description='normal damping c_n per foot',
                                        unit='N s/m', min=0.0, max=1e6, name='normal_damping')
    tangential_stiffness_n_m: float = param(2.0e4, description='stick-point spring k_t per '
                                            'foot', unit='N/m', above=0.0, max=1e8,
                                            name='tangential_stiffness')
    tangential_damping_n_s_m: float = param(60.0, description='tangential damping c_t per '
                                            'foot', unit='N s/m', min=0.0, max=1e6,
                                            name='tangential_damping')
    friction_coefficient: float = param(0.6, description='Coulomb friction coefficient mu '
                                        '(static = kinetic)', unit='1', min=0.0, max=10.0,
                                        name='friction')

    def __post_init__(self) -> None:
        feet = self.feet_flu_m
        if feet and all(isinstance(foot, (tuple, list, np.ndarray)) for foot in feet):
            feet = tuple(v for foot in feet for v in foot)
        object.__setattr__(self, 'feet_flu_m', tuple(feet))
        check_fields(self, 'contact.')
        object.__setattr__(self, 'feet_flu_m', tuple(float(v) for v in self.feet_flu_m))

    @property
    def feet(self) -> np.ndarray:
        """The feet as an ``(n, 3)`` array [m] in ``F_R``."""
        return np.array(self.feet_flu_m).reshape(-1, 3)

    @property
    def feet_points(self) -> tuple:
        """The feet as ``((x, y, z), ...)`` [m] in ``F_R``."""
        flat = self.feet_flu_m
        return tuple(tuple(flat[i:i + 3]) for i in range(0, len(flat), 3))

    @property
    def standing_height_m(self) -> float:
        """Height of the centre of mass above a surface the feet touch, level stance [m]."""
        return -max(self.feet_flu_m[2::3])


class ContactPhase(str, Enum):
    """What the landing gear is doing (from the true contact forces)."""

    AIRBORNE = 'airborne'     # no foot touches the surface
    TOUCHING = 'touching'     # some, not all, feet touch (touchdown, tipping, bouncing)
    RESTING = 'resting'       # every foot touches and sticks
    SLIDING = 'sliding'       # a touching foot slips along the surface


@dataclass(frozen=True, eq=False)
class FootContact:
    """One foot at one instant (true values).

    Attributes:
        position_w: ``x_i`` [m] in ``F_W``.
        penetration_m: ``delta_i`` [m] (> 0 in contact; the height above the surface is
            ``-delta_i``).
        normal_force_n: ``F_n,i`` [N] along ``z_C``.
        friction_force_w: ``F_t,i`` [N] in ``F_W`` (in the surface plane).
        slip_velocity_w: tangential velocity relative to the deck [m/s] in ``F_W``.
        in_contact: ``delta_i > 0``.
        sliding: in contact, on the Coulomb cap and slipping faster than
            :data:`SLIDING_SPEED_M_S`.
    """

    position_w: np.ndarray
    penetration_m: float
    normal_force_n: float
    friction_force_w: np.ndarray
    slip_velocity_w: np.ndarray
    in_contact: bool
    sliding: bool


@dataclass(frozen=True, eq=False)
class ContactState:
    """The true contact of the landing gear at one instant (for ``sim/truth/...``).

    Attributes:
        t_s: time [s].
        phase: :class:`ContactPhase`.
        feet: one :class:`FootContact` per foot, in :attr:`ContactParams.feet_points` order.
        force_w: total contact force on the vehicle [N] in ``F_W``.
        torque_flu_nm: total contact torque about the centre of mass [N m] in ``F_R``.
        normal_force_n: sum of the feet's normal forces [N].
        surface_normal_w: ``z_C`` in ``F_W``.
        touchdowns: feet that went from airborne to touching since the plant was reset.
    """

    t_s: float
    phase: ContactPhase
    feet: tuple
    force_w: np.ndarray
    torque_flu_nm: np.ndarray
    normal_force_n: float
    surface_normal_w: np.ndarray
    touchdowns: int


def surface_kinematics_from_state(state: PlatformState) -> list:
    """The 21 floats of :data:`SURFACE_KINEMATICS_SIZE` from a :class:`PlatformState`."""
    rotation = state.rotation_wc
    return (state.position_w.tolist() + state.velocity_w.tolist()
            + state.acceleration_w.tolist() + rotation.reshape(-1).tolist()
            + (rotation @ state.angular_velocity_c).tolist())


class ContactModel:
    """The contact law of the module docstring for one vehicle, with its stick points.

    :meth:`wrench` is the plant's per-stage force (pure function of the state and the
    surface kinematics, the stick points held); :meth:`end_step` updates the stick points
    once per integration step; :meth:`state` reports the forces for the truth topics.
    """

    def __init__(self, params: ContactParams) -> None:
        self.params = params
        self._feet = list(params.feet_points)
        self._kn, self._cn = params.normal_stiffness_n_m, params.normal_damping_n_s_m
        self._kt, self._ct = params.tangential_stiffness_n_m, params.tangential_damping_n_s_m
        self._mu = params.friction_coefficient
        #: The largest distance of a foot from the centre of mass [m]: beyond it no foot can
        #: touch, and the contact is skipped.
        self.reach_m = max(math.sqrt(x * x + y * y + z * z) for x, y, z in self._feet)
        self.reset()

    def reset(self) -> None:
        """Forget the stick points and the touchdown count (the plant was reset)."""
        self._anchors_c: list = [None] * len(self._feet)
        self._touching = [False] * len(self._feet)
        self.touchdowns = 0

    # --- the per-stage force ----------------------------------------------------------------

    def _foot_forces(self, surface: list, x: list, index: int, foot: tuple):
        """``(F_n, F_t, delta, x_i, slip, capped)`` of one foot (3-tuples), None if airborne."""
        pcx, pcy, pcz, vcx, vcy, vcz = surface[0:6]
        c00, c01, c02, c10, c11, c12, c20, c21, c22 = surface[9:18]
        owx, owy, owz = surface[18:21]
        px, py, pz, vx, vy, vz, r00, r01, r02, r10, r11, r12, r20, r21, r22, wx, wy, wz = x[:18]
        nx, ny, nz = c02, c12, c22
        bx, by, bz = foot
        fx = px + r00 * bx + r01 * by + r02 * bz
        fy = py + r10 * bx + r11 * by + r12 * bz
        fz = pz + r20 * bx + r21 * by + r22 * bz
        rx, ry, rz = fx - pcx, fy - pcy, fz - pcz
        delta = -(nx * rx + ny * ry + nz * rz)
        if delta <= 0.0:
            return None
        # omega_R x b in F_R, rotated to F_W; the surface point's velocity p_C' + omega_W x r.
        ox, oy, oz = wy * bz - wz * by, wz * bx - wx * bz, wx * by - wy * bx
        ux = vx + r00 * ox + r01 * oy + r02 * oz - (vcx + owy * rz - owz * ry)
        uy = vy + r10 * ox + r11 * oy + r12 * oz - (vcy + owz * rx - owx * rz)
        uz = vz + r20 * ox + r21 * oy + r22 * oz - (vcz + owx * ry - owy * rx)
        un = nx * ux + ny * uy + nz * uz
        normal = self._kn * delta - self._cn * un
        if normal <= 0.0:
            normal = 0.0
        tx, ty, tz = ux - un * nx, uy - un * ny, uz - un * nz
        gx, gy, gz = -self._ct * tx, -self._ct * ty, -self._ct * tz
        anchor = self._anchors_c[index]
        if anchor is not None:
            ax, ay = anchor
            # the stick point on the deck, in F_W; its offset from the foot, in the plane
            sx = rx - (c00 * ax + c01 * ay)
            sy = ry - (c10 * ax + c11 * ay)
            sz = rz - (c20 * ax + c21 * ay)
            sn = nx * sx + ny * sy + nz * sz
            gx -= self._kt * (sx - sn * nx)
            gy -= self._kt * (sy - sn * ny)
            gz -= self._kt * (sz - sn * nz)
        cap = self._mu * normal
        size = math.sqrt(gx * gx + gy * gy + gz * gz)
        capped = size > cap
        if capped:
            scale = cap / size if size > 0.0 else 0.0
            gx, gy, gz = gx * scale, gy * scale, gz * scale
        return normal, (gx, gy, gz), delta, (fx, fy, fz), (tx, ty, tz), capped

    def wrench(self, surface: list, x: list) -> tuple | None:
        """``(F_W (3), tau_R (3))`` of the feet at the plant state ``x``, or None far away.

        ``surface``: the 21 floats of :data:`SURFACE_KINEMATICS_SIZE`; ``x``: the plant's
        state vector as floats (``p_R``, ``p_R'``, ``R_R`` row-major, ``omega_R``, ...).
        """
        nx, ny, nz = surface[11], surface[14], surface[17]
        height = nx * (x[0] - surface[0]) + ny * (x[1] - surface[1]) + nz * (x[2] - surface[2])
        if height > self.reach_m:
            return None
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = x[6:15]
        total = [0.0, 0.0, 0.0]
        torque = [0.0, 0.0, 0.0]
        touched = False
        for index, foot in enumerate(self._feet):
            forces = self._foot_forces(surface, x, index, foot)
            if forces is None:
                continue
            touched = True
            normal, (gx, gy, gz) = forces[0], forces[1]
            wx_, wy_, wz_ = normal * nx + gx, normal * ny + gy, normal * nz + gz
            total[0] += wx_
            total[1] += wy_
            total[2] += wz_
            # R_R^T F_i, then b_i x (R_R^T F_i)
            bx_, by_, bz_ = (r00 * wx_ + r10 * wy_ + r20 * wz_, r01 * wx_ + r11 * wy_ + r21 * wz_,
                             r02 * wx_ + r12 * wy_ + r22 * wz_)
            x0, y0, z0 = foot
            torque[0] += y0 * bz_ - z0 * by_
            torque[1] += z0 * bx_ - x0 * bz_
            torque[2] += x0 * by_ - y0 * bx_
        if not touched:
            return None
        return total, torque

    # --- the stick points, once per step ------------------------------------------------------

    def end_step(self, surface: list, x: list) -> None:
        """Update the stick points at the end of an integration step (module docstring).

        A foot that touches gets a stick point under it; a foot on the Coulomb cap has its
        stick point dragged so that the spring force equals ``mu F_n``; a foot in the air
        loses it.
        """
        nx, ny, nz = surface[11], surface[14], surface[17]
        height = nx * (x[0] - surface[0]) + ny * (x[1] - surface[1]) + nz * (x[2] - surface[2])
        if height > self.reach_m:
            self._anchors_c = [None] * len(self._feet)
            self._touching = [False] * len(self._feet)
            return
        c00, c01, c10, c11, c20, c21 = (surface[9], surface[10], surface[12], surface[13],
                                        surface[15], surface[16])
        for index, foot in enumerate(self._feet):
            forces = self._foot_forces(surface, x, index, foot)
            if forces is None:
                self._anchors_c[index] = None
                self._touching[index] = False
                continue
            if not self._touching[index]:
                self._touching[index] = True
                self.touchdowns += 1
            normal = forces[0]
            fx, fy, fz = forces[3]
            rx, ry, rz = fx - surface[0], fy - surface[1], fz - surface[2]
            # the foot's projection on the surface, in F_C (x_C, y_C span the plane)
            foot_c = (c00 * rx + c10 * ry + c20 * rz, c01 * rx + c11 * ry + c21 * rz)
            anchor = self._anchors_c[index]
            if anchor is None:
                self._anchors_c[index] = foot_c
                continue
            dx, dy = foot_c[0] - anchor[0], foot_c[1] - anchor[1]
            stretch = math.hypot(dx, dy)
            allowed = self._mu * normal / self._kt
            if stretch > allowed:
                keep = allowed / stretch
                self._anchors_c[index] = (foot_c[0] - dx * keep, foot_c[1] - dy * keep)

    # --- reporting ----------------------------------------------------------------------------

    def state(self, t_s: float, surface: list, x: list) -> ContactState:
        """The :class:`ContactState` at the plant state ``x`` (stick points as they are)."""
        r = np.array(x[6:15]).reshape(3, 3)
        normal_w = np.array([surface[11], surface[14], surface[17]])
        feet, total, torque = [], np.zeros(3), np.zeros(3)
        any_sliding, touching = False, 0
        for index, foot in enumerate(self._feet):
            forces = self._foot_forces(surface, x, index, foot)
            b = np.array(foot)
            if forces is None:
                position = np.array(x[0:3]) + r @ b
                height = float(normal_w @ (position - np.array(surface[0:3])))
                feet.append(FootContact(position, -height, 0.0, np.zeros(3), np.zeros(3),
                                        False, False))
                continue
            normal, friction, delta, position, slip, capped = forces
            friction = np.array(friction)
            slip = np.array(slip)
            sliding = bool(capped and float(np.linalg.norm(slip)) > SLIDING_SPEED_M_S)
            force = normal * normal_w + friction
            total += force
            torque += np.cross(b, r.T @ force)
            feet.append(FootContact(np.array(position), float(delta), float(normal), friction,
                                    slip, True, sliding))
            any_sliding = any_sliding or sliding
            touching += 1
        if touching == 0:
            phase = ContactPhase.AIRBORNE
        elif any_sliding:
            phase = ContactPhase.SLIDING
        elif touching < len(self._feet):
            phase = ContactPhase.TOUCHING
        else:
            phase = ContactPhase.RESTING
        return ContactState(t_s=float(t_s), phase=phase, feet=tuple(feet), force_w=total,
                            torque_flu_nm=torque,
                            normal_force_n=float(sum(f.normal_force_n for f in feet)),
                            surface_normal_w=normal_w, touchdowns=self.touchdowns)


def resting_pose(params: SystemParams, contact: ContactParams, platform: PlatformState,
                 position_c_m, yaw_c_rad: float = 0.0) -> tuple:
    """``(p_R, p_R', R_R, omega_R)`` of the vehicle standing still on the surface.

    The body is aligned with the surface (``R_R = R_C R_z(yaw_c)``), its feet at the
    position ``position_c_m = (x, y)`` [m] of the plane (``F_C``), pressed in by the static
    deflection of an even share of the weight's normal component, and it moves with the
    deck (velocity of the deck's material point, angular velocity ``omega_C``). All in
    ``F_W`` except ``omega_R`` (FLU).
    """
    x_c, y_c = (float(v) for v in position_c_m)
    if not (math.isfinite(x_c) and math.isfinite(y_c) and math.isfinite(yaw_c_rad)):
        raise ValueError(f'resting_pose: position_c_m={position_c_m!r}, yaw_c_rad='
                         f'{yaw_c_rad!r}: must be finite')
    rotation_c = platform.rotation_wc
    normal_share = (params.vehicle.mass_kg * params.gravity_m_s2 * max(rotation_c[2, 2], 0.0)
                    / len(contact.feet_points))
    sink = normal_share / contact.normal_stiffness_n_m
    c, s = math.cos(yaw_c_rad), math.sin(yaw_c_rad)
    rotation_r = rotation_c @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    r_c = np.array([x_c, y_c, contact.standing_height_m - sink])
    position = platform.position_w + rotation_c @ r_c
    velocity = rotation_c @ (platform.velocity_c + np.cross(platform.angular_velocity_c, r_c))
    omega_r = rotation_r.T @ (rotation_c @ platform.angular_velocity_c)
    return position, velocity, rotation_r, omega_r
