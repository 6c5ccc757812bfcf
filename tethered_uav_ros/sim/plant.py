"""The simulator's reference plant: the tethered vehicle in world Cartesian coordinates.

This formulation is independent of the pseudo-spherical model (4.10): the vehicle is a free
rigid body in ``F_W`` (ENU, body FLU) and the link is either a holonomic constraint or a stiff
unilateral spring. State: ``p_R``, ``p_R'`` (``F_W``), ``R_R``, ``omega_R`` (FLU), and the
winch (link actuator) coordinate ``l``, ``l'``.

Dynamics, with ``r = p_R - p_C``, ``rho = |r|``, ``d_W = r / rho`` (tension ``f_L > 0`` pulls
the vehicle towards ``O_C``, docs/conventions_and_model.md, section 1)::

    m p_R''     = f_R R_R e3 - m g e3 - f_L d_W                      (4.5)
    J omega_R'  = tau_R - omega_R x J omega_R,  R_R' = R_R [omega_R]x  (4.2)-(4.3)
    Jbar_W l''  = taubar_W + f_L   (active; passive: taubar_W'; fixed: l'' = 0)   (4.6)

Rigid link: ``f_L`` is the Lagrange multiplier of ``g = rho^2 - l^2 = 0``. With
``u = p_R' - p_C'`` and ``a_free = f_R R_R e3 / m - g e3``,
``g' = 2 (r.u - l l')`` and ``g'' = 2 |u|^2 + 2 r.(p_R'' - p_C'') - 2 l'^2 - 2 l l''``.
Imposing the Baumgarte-stabilised ``g'' + 2 alpha g' + beta^2 g = 0`` and substituting the
dynamics (``r.d_W = rho``) gives one scalar equation in ``f_L``::

    f_L (rho/m + l/Jbar_W) = |u|^2 + r.(a_free - p_C'') - l'^2 - l taubar_W/Jbar_W
                             + alpha g' + beta^2 g / 2

(fixed length: drop the ``l/Jbar_W``, ``l'^2`` and ``taubar_W`` terms; ``l' = 0``). The rigid
link is bilateral (an ideal bar): it is the reference the model (4.10) is checked against;
unilateral behaviour (a cable going slack, a strut that cannot pull) is the compliant model's.

An optional external force on the vehicle (wind, gusts; :meth:`CartesianPlant.
set_external_force`) joins ``a_free`` (``a_free += F_ext / m``), so it enters the link force
like the thrust does.

Compliant link: stretch ``s = rho - l``, ``s' = d_W.u - l'``, ``f = k s + c s'``; a cable
pulls only while stretched (``f_L = max(0, f)`` if ``s > 0``, else exactly 0), a strut pushes
only while compressed (``f_L = min(0, f)`` if ``s < 0``, else exactly 0), a bar does both.

Contact (optional, :mod:`tethered_uav_ros.sim.contact`): the landing gear's force ``F_c`` and
torque ``tau_c`` on the platform's surface join the thrust and the body torque,
``m p_R'' = f_R R_R e3 - m g e3 - f_L d_W + F_c`` and ``J omega_R' = tau_R + tau_c - ...``
(for the rigid link ``F_c / m`` is part of ``a_free``). Without a contact model, or with the
vehicle out of the feet's reach of the surface, ``F_c = tau_c = 0`` exactly and the plant is
the one above. An optional external force (wind, gusts; :meth:`CartesianPlant.
set_external_force`) joins ``a_free`` the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Union

import numpy as np

from tethered_uav_ros.core.errors import SingularityError
from tethered_uav_ros.core.frames import is_rotation
from tethered_uav_ros.core.model import MIN_LINK_LENGTH_M, Inputs, TetherState, finite_array
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.sim.contact import (ContactModel, ContactParams, ContactState,
                                          surface_kinematics_from_state)
from tethered_uav_ros.sim.platform_motion import PlatformMotion

LINK_MODELS = ('rigid', 'compliant')
#: Either inputs held over the step, or inputs as a function of time [s] (evaluated at every
#: RK4 stage, so a smooth open-loop feed-forward keeps RK4's fourth order).
InputSource = Union[Inputs, Callable[[float], Inputs]]

# Layout of the internal state vector (R_R row-major).
_P, _V, _R, _W, _L, _LD = slice(0, 3), slice(3, 6), slice(6, 15), slice(15, 18), 18, 19
_STATE_SIZE = 20
_THREE_HALVES_I = 1.5 * np.eye(3)
#: Steps whose RK4 stage times the plant evaluates the platform at in one batch.
_PREFETCH_STEPS = 64


@dataclass(frozen=True, eq=False)
class PlantState:
    """The plant's state at one instant.

    Attributes:
        t_s: time [s].
        position_w: ``p_R`` [m] in ``F_W`` (ENU).
        velocity_w: ``p_R'`` [m/s] in ``F_W``.
        rotation_wr: ``R_R`` (FLU body -> ENU world).
        omega_r: body rates ``omega_R`` [rad/s] in ``F_R`` (FLU).
        link_length_m: the link actuator's length ``l`` [m] (winch pay-out; for the rigid
            link also ``|p_R - p_C|``).
        link_rate_m_s: ``l'`` [m/s].
    """

    t_s: float
    position_w: np.ndarray
    velocity_w: np.ndarray
    rotation_wr: np.ndarray
    omega_r: np.ndarray
    link_length_m: float
    link_rate_m_s: float

    def __post_init__(self) -> None:
        for name in ('t_s', 'link_length_m', 'link_rate_m_s'):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f'PlantState.{name}={value!r}: must be finite')
            object.__setattr__(self, name, value)
        for name in ('position_w', 'velocity_w', 'omega_r'):
            value = finite_array(f'PlantState.{name}', getattr(self, name), (3,))
            object.__setattr__(self, name, value)
        rotation = finite_array('PlantState.rotation_wr', self.rotation_wr, (3, 3))
        if not is_rotation(rotation):
            raise ValueError(f'PlantState.rotation_wr={rotation.tolist()}: must be a rotation '
                             'matrix (R^T R = I within 1e-6)')
        object.__setattr__(self, 'rotation_wr', rotation)
        if self.link_length_m <= 0.0:
            raise ValueError(f'PlantState.link_length_m={self.link_length_m!r}: must be > 0 m')


def trusted_plant_state(t_s: float, position_w: np.ndarray, velocity_w: np.ndarray,
                        rotation_wr: np.ndarray, omega_r: np.ndarray, link_length_m: float,
                        link_rate_m_s: float) -> PlantState:
    """:class:`PlantState` without ``__post_init__``, for the simulator's own states.

    Only for values that are valid by construction: float ``t_s`` and lengths, finite float
    arrays of the field shapes, an orthonormal ``rotation_wr``, ``link_length_m > 0`` (the
    integrator's state, checked in :meth:`CartesianPlant.step`, or a held state built from
    a validated platform state and validated initial values). Anything from outside goes
    through ``PlantState(...)``.
    """
    state = object.__new__(PlantState)
    state.__dict__.update(t_s=t_s, position_w=position_w, velocity_w=velocity_w,
                          rotation_wr=rotation_wr, omega_r=omega_r, link_length_m=link_length_m,
                          link_rate_m_s=link_rate_m_s)
    return state


@dataclass(frozen=True)
class PlantConfig:
    """Integration and link-model settings.

    Attributes:
        dt_s: RK4 step [s], > 0.
        link_model: ``rigid`` (constraint, Lagrange multiplier) or ``compliant`` (stiff
            unilateral spring-damper with ``link.stiffness`` / ``link.damping``).
        baumgarte_alpha_1_s, baumgarte_beta_1_s: gains of the rigid constraint's
            stabilisation ``g'' + 2 alpha g' + beta^2 g = 0`` [1/s], >= 0. They only act on
            the integration drift (``g = g' = 0`` on consistent states).
        orthonormalize: re-orthonormalise ``R_R`` after every step (one Newton step of the
            polar decomposition, ``R <- R (3 I - R^T R) / 2``).
    """

    dt_s: float = 1e-3
    link_model: str = 'rigid'
    baumgarte_alpha_1_s: float = 10.0
    baumgarte_beta_1_s: float = 10.0
    orthonormalize: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and self.dt_s > 0.0):
            raise ValueError(f'PlantConfig.dt_s={self.dt_s!r}: must be finite and > 0 s')
        if self.link_model not in LINK_MODELS:
            raise ValueError(f'PlantConfig.link_model={self.link_model!r}: must be one of '
                             f'{LINK_MODELS}')
        for name in ('baumgarte_alpha_1_s', 'baumgarte_beta_1_s'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'PlantConfig.{name}={value!r}: must be finite and >= 0 1/s')


def _input_values(inputs: Inputs) -> tuple:
    torque = inputs.torque_flu_nm
    return (inputs.thrust_n, float(torque[0]), float(torque[1]), float(torque[2]),
            inputs.winch_force_n)


class CartesianPlant:
    """The reference plant (module docstring), integrated with classic RK4.

    Deterministic: the same initial state, platform and inputs give bit-identical results.
    The platform is evaluated at each RK4 stage time; a platform with
    ``world_kinematics_many`` (the symbolic motions) is evaluated for the stage times of the
    next ``_PREFETCH_STEPS`` steps in one call, with the same values.
    ``step`` raises :class:`SingularityError` when the vehicle reaches ``O_C``
    (``|p_R - p_C| -> 0``) and ``FloatingPointError`` if the state ever becomes non-finite.
    ``contact`` (:class:`~tethered_uav_ros.sim.contact.ContactParams`) adds the landing gear
    on the platform's surface; the platform then also gives ``R_C`` and ``omega_C`` at each
    stage (``surface_kinematics``, batched like the world kinematics).
    """

    def __init__(self, params: SystemParams, platform: PlatformMotion, config: PlantConfig,
                 initial: PlantState, contact: ContactParams | None = None) -> None:
        self.params = params
        self.platform = platform
        self.config = config
        vehicle = params.vehicle
        self._mass = vehicle.mass_kg
        self._gravity = params.gravity_m_s2
        self._inertia = tuple(vehicle.inertia.ravel().tolist())
        self._inertia_inv = tuple(np.linalg.inv(vehicle.inertia).ravel().tolist())
        self._jbar = params.actuator.jbar_kg
        self._mode = params.actuator.mode
        self._passive_force = params.actuator.passive_force_n
        self._rigid = config.link_model == 'rigid'
        self._stiffness = params.link.stiffness_n_m
        self._damping = params.link.damping_n_s_m
        self._can_pull = params.link.can_pull
        self._can_push = params.link.can_push
        self._platform_cache: dict = {}
        self._stage_cache: dict = {}
        self._last_inputs: InputSource | None = None
        self.contact = None if contact is None else ContactModel(contact)
        #: An external force on the vehicle [N] in ``F_W`` (wind, gusts), held until changed;
        #: ``None``: none (:meth:`set_external_force`).
        self._external: tuple | None = None
        if self.contact is None:
            self._kinematics_many = getattr(platform, 'world_kinematics_many', None)
        else:
            self._kinematics_many = getattr(platform, 'surface_kinematics_many', None)
        self.reset(initial)

    # --- state -------------------------------------------------------------------------

    def reset(self, state: PlantState) -> None:
        """Restart from ``state`` (fixed-length links need ``link_rate_m_s = 0``)."""
        if self._mode == 'fixed' and state.link_rate_m_s != 0.0:
            raise ValueError(f'PlantState.link_rate_m_s={state.link_rate_m_s!r}: must be 0 '
                             'for a fixed-length link (actuator.mode = fixed)')
        self._x = self._pack(state)
        self._t0 = state.t_s
        self._steps = 0
        self._t = state.t_s
        self._state_cache: PlantState | None = state
        if self.contact is not None:
            self.contact.reset()
            self.contact.end_step(self._platform_kinematics(self._t), self._x.tolist())

    @staticmethod
    def _pack(state: PlantState) -> np.ndarray:
        x = np.empty(_STATE_SIZE)
        x[_P], x[_V], x[_W] = state.position_w, state.velocity_w, state.omega_r
        x[_R] = state.rotation_wr.ravel()
        x[_L], x[_LD] = state.link_length_m, state.link_rate_m_s
        return x

    @staticmethod
    def _unpack(t_s: float, x: np.ndarray) -> PlantState:
        # The integrator keeps x finite and R_R orthonormal (checked in step), so the
        # validation of PlantState (~50 us, most of a step) is skipped here on purpose. The
        # fields are views of one private copy of x.
        y = x.copy()
        return trusted_plant_state(t_s, y[_P], y[_V], y[_R].reshape(3, 3), y[_W],
                                   float(y[_L]), float(y[_LD]))

    @property
    def state(self) -> PlantState:
        """The current :class:`PlantState`."""
        if self._state_cache is None:
            self._state_cache = self._unpack(self._t, self._x)
        return self._state_cache

    @property
    def t_s(self) -> float:
        """The current time [s]."""
        return self._t

    # --- dynamics ----------------------------------------------------------------------

    def _platform_kinematics(self, t_s: float) -> list:
        """``(p_C, p_C', p_C'')`` at ``t_s`` as 9 floats (cached by time).

        With a contact model, the 21 floats of the surface kinematics (the same 9 first).
        """
        cached = self._stage_cache.get(t_s)
        if cached is not None:
            return cached
        cached = self._platform_cache.get(t_s)
        if cached is None:
            if len(self._platform_cache) > 8:
                self._platform_cache.clear()
            if self.contact is None:
                cached = np.concatenate(self.platform.world_kinematics(t_s)).tolist()
            else:
                surface = getattr(self.platform, 'surface_kinematics', None)
                cached = (list(surface(t_s)) if surface is not None else
                          surface_kinematics_from_state(self.platform.state(t_s)))
            self._platform_cache[t_s] = cached
        return cached

    def _stage_kinematics(self, t_s: float) -> list:
        """The platform at an RK4 stage time ``t_s`` of the current step.

        With a platform that evaluates many times per call (``world_kinematics_many``), a
        miss fills :attr:`_stage_cache` with the stage times of the next
        ``_PREFETCH_STEPS`` steps, computed exactly as :meth:`step` computes them (so the
        keys match bit for bit and the values equal single evaluations).
        """
        cached = self._stage_cache.get(t_s)
        if cached is not None:
            return cached
        many = self._kinematics_many
        if many is None:
            return self._platform_kinematics(t_s)
        h, times = self.config.dt_s, []
        for index in range(self._steps, self._steps + _PREFETCH_STEPS):
            # The step's t, t + h/2 (its t_next is the next step's t).
            t = self._t0 + index * h
            times.extend((t, t + 0.5 * h))
        times.append(self._t0 + (self._steps + _PREFETCH_STEPS) * h)
        self._stage_cache = dict(zip(times, many(times)))
        cached = self._stage_cache.get(t_s)
        return cached if cached is not None else self._platform_kinematics(t_s)

    def _derivative(self, platform: list, x: list, u: tuple) -> tuple[list, float, list]:
        """Return ``(x', f_L, p_R'')`` at ``x``.

        ``platform`` holds ``(p_C, p_C', p_C'')`` (9 floats), ``u = (f_R, tau(3), taubar_W)``.

        Scalar Python on purpose: for 3-vectors it is several times faster than numpy.
        """
        pcx, pcy, pcz, vcx, vcy, vcz, acx, acy, acz = platform[:9]
        px, py, pz, vx, vy, vz, r00, r01, r02, r10, r11, r12, r20, r21, r22, \
            wx, wy, wz, length, length_dot = x
        thrust, tx, ty, tz, winch = u
        m = self._mass
        rx, ry, rz = px - pcx, py - pcy, pz - pcz
        rho = math.sqrt(rx * rx + ry * ry + rz * rz)
        if rho < MIN_LINK_LENGTH_M:
            raise SingularityError('link_length_zero', rho,
                                   'the vehicle reached the link attachment O_C')
        ux, uy, uz = vx - vcx, vy - vcy, vz - vcz
        # a_free: the vehicle's acceleration without the link, thrust along +z_R (FLU).
        fm = thrust / m
        afx, afy, afz = fm * r02, fm * r12, fm * r22 - self._gravity
        if self._external is not None:
            ex, ey, ez = self._external
            afx, afy, afz = afx + ex / m, afy + ey / m, afz + ez / m
        if self.contact is not None:
            wrench = self.contact.wrench(platform, x)
            if wrench is not None:
                (cx, cy, cz), (qx, qy, qz) = wrench
                afx, afy, afz = afx + cx / m, afy + cy / m, afz + cz / m
                tx, ty, tz = tx + qx, ty + qy, tz + qz
        mode = self._mode
        if mode == 'passive':
            winch = self._passive_force
        if self._rigid:
            r_u = rx * ux + ry * uy + rz * uz
            rhs = (ux * ux + uy * uy + uz * uz
                   + rx * (afx - acx) + ry * (afy - acy) + rz * (afz - acz))
            alpha, beta = self.config.baumgarte_alpha_1_s, self.config.baumgarte_beta_1_s
            if mode == 'fixed':
                g_dot = 2.0 * r_u
                coefficient = rho / m
            else:
                g_dot = 2.0 * (r_u - length * length_dot)
                rhs -= length_dot * length_dot + length * winch / self._jbar
                coefficient = rho / m + length / self._jbar
            rhs += alpha * g_dot + 0.5 * beta * beta * (rho * rho - length * length)
            f_link = rhs / coefficient
        else:
            stretch = rho - length
            stretch_rate = (rx * ux + ry * uy + rz * uz) / rho - length_dot
            spring = self._stiffness * stretch + self._damping * stretch_rate
            if self._can_pull and self._can_push:
                f_link = spring
            elif self._can_pull:
                f_link = max(0.0, spring) if stretch > 0.0 else 0.0
            else:
                f_link = min(0.0, spring) if stretch < 0.0 else 0.0
        k = f_link / (m * rho)
        ax, ay, az = afx - k * rx, afy - k * ry, afz - k * rz
        length_ddot = 0.0 if mode == 'fixed' else (winch + f_link) / self._jbar
        # R_R' = R_R [omega]x: row i of R_R crossed with omega.
        dr = [r01 * wz - r02 * wy, r02 * wx - r00 * wz, r00 * wy - r01 * wx,
              r11 * wz - r12 * wy, r12 * wx - r10 * wz, r10 * wy - r11 * wx,
              r21 * wz - r22 * wy, r22 * wx - r20 * wz, r20 * wy - r21 * wx]
        j, ji = self._inertia, self._inertia_inv
        hx = j[0] * wx + j[1] * wy + j[2] * wz
        hy = j[3] * wx + j[4] * wy + j[5] * wz
        hz = j[6] * wx + j[7] * wy + j[8] * wz
        # J omega' = tau - omega x (J omega), (4.3)
        mx, my, mz = tx - (wy * hz - wz * hy), ty - (wz * hx - wx * hz), tz - (wx * hy - wy * hx)
        dw = [ji[0] * mx + ji[1] * my + ji[2] * mz, ji[3] * mx + ji[4] * my + ji[5] * mz,
              ji[6] * mx + ji[7] * my + ji[8] * mz]
        derivative = [vx, vy, vz, ax, ay, az, *dr, *dw,
                      0.0 if mode == 'fixed' else length_dot, length_ddot]
        return derivative, f_link, [ax, ay, az]

    def accelerations(self, state: PlantState, inputs: Inputs
                      ) -> tuple[np.ndarray, np.ndarray, float, float]:
        """``(p_R'' [m/s^2, F_W], omega_R' [rad/s^2, FLU], l'' [m/s^2], f_L [N])`` at ``state``.

        ``l''`` is the link actuator's (winch) acceleration; ``f_L`` is the rigid link's
        multiplier or the compliant link's spring force (module docstring).
        """
        derivative, f_link, acceleration = self._derivative(
            self._platform_kinematics(state.t_s), self._pack(state).tolist(),
            _input_values(inputs))
        return (np.array(acceleration), np.array(derivative[15:18]), float(derivative[19]),
                float(f_link))

    # --- integration -------------------------------------------------------------------

    def step(self, inputs: InputSource) -> PlantState:
        """Advance one RK4 step of ``config.dt_s`` and return the new state.

        ``inputs`` is held constant over the step, or, if callable, evaluated at each RK4
        stage time (``t``, ``t + dt/2``, ``t + dt``).
        """
        h = self.config.dt_s
        t = self._t
        t_next = self._t0 + (self._steps + 1) * h
        t_half = t + 0.5 * h
        if callable(inputs):
            u0, u_half, u1 = (_input_values(inputs(s)) for s in (t, t_half, t_next))
        else:
            u0 = u_half = u1 = _input_values(inputs)
        # On lists of floats: the same operations in the same order as on arrays (so the
        # same bits), without numpy's per-call overhead on 20 values.
        x = self._x.tolist()
        derivative, stage = self._derivative, self._stage_kinematics
        half = 0.5 * h
        k1 = derivative(stage(t), x, u0)[0]
        k2 = derivative(stage(t_half), [a + half * b for a, b in zip(x, k1)], u_half)[0]
        k3 = derivative(stage(t_half), [a + half * b for a, b in zip(x, k2)], u_half)[0]
        k4 = derivative(stage(t_next), [a + h * b for a, b in zip(x, k3)], u1)[0]
        sixth = h / 6.0
        x = np.array([a + sixth * (b1 + 2.0 * (b2 + b3) + b4)
                      for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4)])
        if self.config.orthonormalize:
            rotation = x[_R].reshape(3, 3)
            x[_R] = (rotation @ (_THREE_HALVES_I - 0.5 * rotation.T @ rotation)).ravel()
        if not np.isfinite(x).all():
            raise FloatingPointError(f'CartesianPlant.step: state became non-finite at '
                                     f't={t_next} s: {x.tolist()}')
        if self.contact is not None:
            self.contact.end_step(stage(t_next), x.tolist())
        self._x = x
        self._steps += 1
        self._t = t_next
        self._state_cache = None
        self._last_inputs = inputs
        return self.state

    # --- views in the model's coordinates ----------------------------------------------

    def link_force(self, inputs: Inputs | None = None) -> float:
        """``f_L`` [N] (positive = tension) at the current state.

        The rigid link's force depends on the inputs: ``inputs`` (or, if ``None``, those of
        the last :meth:`step`, evaluated now if callable) are used.
        """
        if inputs is None:
            if self._last_inputs is None:
                if self._rigid:
                    raise ValueError('CartesianPlant.link_force: the rigid link force depends '
                                     'on the inputs; pass inputs (no step has been taken)')
                inputs = Inputs(0.0, np.zeros(3))
            else:
                source = self._last_inputs
                inputs = source(self._t) if callable(source) else source
        return self.accelerations(self.state, inputs)[3]

    def tether_state(self) -> TetherState:
        """``(q, q', R_R, omega_R)`` of (4.15) from the Cartesian state.

        ``phi``, ``delta`` (and for the compliant link ``l = |p_R - p_C|``) by inverse
        kinematics in ``F_C``, their rates from the Cartesian velocities; the rigid link
        reports the winch's ``l``, ``l'`` (equal to the geometric ones up to the drift).
        """
        state = self.state
        q, q_dot = inverse_kinematics(state.position_w, state.velocity_w,
                                      self.platform.state(state.t_s))
        if self._rigid:
            q[0], q_dot[0] = state.link_length_m, state.link_rate_m_s
        return TetherState(q=q, q_dot=q_dot, rotation_wr=state.rotation_wr,
                           omega_r=state.omega_r)

    def set_external_force(self, force_w) -> None:
        """Apply ``force_w`` [N] in ``F_W`` at the centre of mass from now on (``None``: off)."""
        if force_w is None:
            self._external = None
            return
        values = tuple(float(v) for v in force_w)
        if len(values) != 3 or not all(math.isfinite(v) for v in values):
            raise ValueError(f'CartesianPlant.set_external_force: force_w={force_w!r} must be '
                             '3 finite values [N]')
        self._external = values

    def contact_state(self) -> ContactState | None:
        """The true contact of the landing gear now (``None`` without a contact model)."""
        if self.contact is None:
            return None
        return self.contact.state(self._t, self._platform_kinematics(self._t),
                                  self._x.tolist())

    def constraint_error_m(self) -> float:
        """``|p_R - p_C| - l`` [m]: the rigid link's drift, the compliant link's stretch."""
        position_c = self._platform_kinematics(self._t)[0:3]
        return float(np.linalg.norm(self._x[_P] - position_c) - self._x[_L])

    @classmethod
    def from_tether_state(cls, params: SystemParams, platform: PlatformMotion,
                          config: PlantConfig, t_s: float, tether_state: TetherState,
                          contact: ContactParams | None = None) -> 'CartesianPlant':
        """Build a plant whose state at ``t_s`` has the model coordinates ``tether_state``.

        Inverse of :meth:`tether_state`: ``p_R = p_C + l R_C d`` and
        ``p_R' = p_C' + R_C (omega_C x r + d(l d)/dt)`` (4.4); the winch starts at ``l``, ``l'``
        (so a compliant link starts unstretched).
        """
        return cls(params, platform, config,
                   plant_state_from_tether_state(platform.state(t_s), t_s, tether_state),
                   contact)


def plant_state_from_tether_state(platform: PlatformState, t_s: float,
                                  tether_state: TetherState) -> PlantState:
    """Cartesian :class:`PlantState` of ``tether_state`` on ``platform``.

    See :meth:`CartesianPlant.from_tether_state`.
    """
    length, phi, delta = (float(v) for v in tether_state.q)
    length_dot, phi_dot, delta_dot = (float(v) for v in tether_state.q_dot)
    cphi, sphi, cdel, sdel = math.cos(phi), math.sin(phi), math.cos(delta), math.sin(delta)
    direction = np.array([cdel * cphi, -sdel, cdel * sphi])
    d_phi = np.array([-cdel * sphi, 0.0, cdel * cphi])
    d_delta = np.array([-sdel * cphi, -cdel, -sdel * sphi])
    r_c = length * direction
    r_c_dot = length_dot * direction + length * (phi_dot * d_phi + delta_dot * d_delta)
    rotation = platform.rotation_wc
    position = platform.position_w + rotation @ r_c
    velocity = rotation @ (platform.velocity_c + np.cross(platform.angular_velocity_c, r_c)
                           + r_c_dot)
    return PlantState(t_s=t_s, position_w=position, velocity_w=velocity,
                      rotation_wr=tether_state.rotation_wr, omega_r=tether_state.omega_r,
                      link_length_m=length, link_rate_m_s=length_dot)


def inverse_kinematics(position_w: np.ndarray, velocity_w: np.ndarray,
                       platform: PlatformState) -> tuple[np.ndarray, np.ndarray]:
    """``(q, q')`` of a vehicle position / velocity in ``F_W`` relative to the platform.

    ``r_c = R_C^T (p_R - p_C)``: ``l = |r_c|``, ``phi = atan2(z, x)``,
    ``delta = -asin(y / l)`` (inverse of (4.1)); with
    ``r_c' = R_C^T (p_R' - p_C') - omega_C x r_c`` (the rate of the ``F_C`` vector):
    ``l' = r_c.r_c'/l``, ``phi' = (x z' - z x')/(x^2 + z^2)``,
    ``delta' = -(y' l - y l')/(l sqrt(x^2 + z^2))``. Raises :class:`SingularityError` at
    ``l = 0`` and at ``delta = +-pi/2`` (where ``phi`` is undefined).
    """
    rotation_t = platform.rotation_wc.T
    r_c = rotation_t @ (np.asarray(position_w, dtype=float) - platform.position_w)
    relative_c = (rotation_t @ (np.asarray(velocity_w, dtype=float)
                                - platform.velocity_w)).tolist()
    x, y, z = r_c.tolist()
    wx, wy, wz = platform.angular_velocity_c.tolist()
    # minus omega_C x r_c, on floats (np.cross costs ~10 us on 3-vectors)
    xd = relative_c[0] - (wy * z - wz * y)
    yd = relative_c[1] - (wz * x - wx * z)
    zd = relative_c[2] - (wx * y - wy * x)
    length = math.sqrt(x * x + y * y + z * z)
    if length < MIN_LINK_LENGTH_M:
        raise SingularityError('link_length_zero', length)
    horizontal_sq = x * x + z * z
    if horizontal_sq < (MIN_LINK_LENGTH_M * length) ** 2:
        raise SingularityError('azimuth_pole', math.sqrt(horizontal_sq) / length)
    length_dot = (x * xd + y * yd + z * zd) / length
    q = np.array([length, math.atan2(z, x), -math.asin(max(-1.0, min(1.0, y / length)))])
    q_dot = np.array([length_dot, (x * zd - z * xd) / horizontal_sq,
                      -(yd * length - y * length_dot) / (length * math.sqrt(horizontal_sq))])
    return q, q_dot
