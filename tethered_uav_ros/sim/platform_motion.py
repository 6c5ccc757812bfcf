"""Motions of the platform that carries the link's ground attachment ``O_C`` (simulator side).

Every motion gives, at any time, the :class:`~tethered_uav_ros.core.platform.PlatformState`
the model and the controllers use, ``X_C^4`` of (4.13)-(4.14): pose ``(p_C, R_C)``,
``v_C = R_C^T p_C'`` and ``omega_C`` (both in ``F_C``), and their first to third time
derivatives, all analytic (exact, no finite differences). The plant itself only needs the
world kinematics ``(p_C, p_C', p_C'')`` of ``O_C``, which each motion also gives directly.

The time-varying motions are written once as CasADi ``SX`` expressions of ``t``
(``p_C(t)``, ``R_C(t)``); automatic differentiation gives
``omega_C = vee(R_C^T R_C')`` and every derivative exactly, compiled into one
``casadi.Function`` per motion, built in ``__init__`` and returning one packed vector.
For the plant, a second small function gives the world kinematics, also mapped over many
times in one call (:meth:`_SymbolicMotion.world_kinematics_many`, bit-identical to single
calls): a CasADi call from Python costs ~15 us whatever it computes, so the plant evaluates
the stage times of 64 steps at once.
"""

from __future__ import annotations

import math
from typing import Protocol, Sequence, runtime_checkable

import casadi as ca
import numpy as np

from tethered_uav_ros.core.platform import PLATFORM_VECTOR_SIZE, PlatformState

HEADING_MODES = ('tangent', 'fixed')
#: ``(p_C, p_C', p_C'')`` in ``F_W`` [m, m/s, m/s^2].
WorldKinematics = tuple[np.ndarray, np.ndarray, np.ndarray]


@runtime_checkable
class PlatformMotion(Protocol):
    """A platform motion known at any time ``t_s`` [s] (one role, one interface)."""

    def state(self, t_s: float) -> PlatformState:
        """``X_C^4`` at ``t_s``: pose, ``v_C``, ``omega_C`` (``F_C``) and three derivatives."""

    def world_kinematics(self, t_s: float) -> WorldKinematics:
        """``(p_C, p_C', p_C'')`` of ``O_C`` in ``F_W`` [m, m/s, m/s^2] at ``t_s``.

        Must agree with :meth:`state` (``p_C' = R_C v_C``,
        ``p_C'' = R_C (omega_C x v_C + v_C')``); it is the plant's fast path.
        """


def world_kinematics_from_state(state: PlatformState) -> WorldKinematics:
    """``(p_C, p_C', p_C'')`` in ``F_W`` from a :class:`PlatformState` (for other motions)."""
    return state.position_w, state.velocity_w, state.acceleration_w


def _vector3(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ValueError(f'{name}={value!r}: must be a finite 3-vector')
    return array


def _rotation(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if (array.shape != (3, 3) or not np.all(np.isfinite(array))
            or not np.allclose(array.T @ array, np.eye(3), atol=1e-9)
            or np.linalg.det(array) <= 0.0):
        raise ValueError(f'{name}={value!r}: must be a proper rotation matrix '
                         '(R^T R = I within 1e-9, det R = +1)')
    return array


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f'{name}={value!r}: must be finite')
    return value


class StaticPlatform:
    """A platform at rest: ``p_C``, ``R_C`` constant, every velocity zero."""

    def __init__(self, position_w=(0.0, 0.0, 0.0), rotation_wc=None) -> None:
        self.position_w = _vector3('StaticPlatform.position_w', position_w)
        self.rotation_wc = _rotation('StaticPlatform.rotation_wc',
                                     np.eye(3) if rotation_wc is None else rotation_wc)
        self._state = PlatformState.static(self.position_w, self.rotation_wc)
        self._zero = np.zeros(3)

    def state(self, t_s: float) -> PlatformState:
        """Return the constant platform pose and zero rates, whatever ``t_s``."""
        return self._state

    def world_kinematics(self, t_s: float) -> WorldKinematics:
        """``(p_C, 0, 0)``."""
        return self.position_w, self._zero, self._zero

    def surface_kinematics(self, t_s: float) -> list[float]:
        """``(p_C, 0, 0, R_C row-major, 0)``: the contact's surface (21 floats)."""
        return (self.position_w.tolist() + [0.0] * 6 + self.rotation_wc.reshape(-1).tolist()
                + [0.0] * 3)


class ConstantVelocityPlatform:
    """A platform translating at constant world velocity without rotating.

    ``p_C(t) = p_C0 + v_W t``, ``R_C`` constant, so ``v_C = R_C^T v_W`` is constant and
    ``omega_C = 0``.
    """

    def __init__(self, position0_w, velocity_w, rotation_wc=None) -> None:
        self.position0_w = _vector3('ConstantVelocityPlatform.position0_w', position0_w)
        self.velocity_w = _vector3('ConstantVelocityPlatform.velocity_w', velocity_w)
        self.rotation_wc = _rotation('ConstantVelocityPlatform.rotation_wc',
                                     np.eye(3) if rotation_wc is None else rotation_wc)
        self._velocity_c = self.rotation_wc.T @ self.velocity_w
        self._zero = np.zeros(3)

    def state(self, t_s: float) -> PlatformState:
        """Pose at ``t_s``; ``v_C = R_C^T v_W``, all derivatives zero."""
        return PlatformState(position_w=self.position0_w + self.velocity_w * t_s,
                             rotation_wc=self.rotation_wc, velocity_c=self._velocity_c)

    def world_kinematics(self, t_s: float) -> WorldKinematics:
        """``(p_C0 + v_W t, v_W, 0)``."""
        return self.position0_w + self.velocity_w * t_s, self.velocity_w, self._zero

    def surface_kinematics(self, t_s: float) -> list[float]:
        """``(p_C, v_W, 0, R_C row-major, 0)``: the contact's surface (21 floats)."""
        return ((self.position0_w + self.velocity_w * t_s).tolist() + self.velocity_w.tolist()
                + [0.0] * 3 + self.rotation_wc.reshape(-1).tolist() + [0.0] * 3)


def _vee(m):
    return ca.vertcat(m[2, 1], m[0, 2], m[1, 0])


class _SymbolicMotion:
    """A motion given by ``SX`` expressions ``p_C(t)``, ``R_C(t)``, differentiated exactly.

    Subclasses call :meth:`_compile` once with the expressions. ``omega_C`` is
    ``vee(R_C^T R_C')`` (so ``R_C' = R_C [omega_C]x``, (4.13)), ``v_C = R_C^T p_C'``, and
    the derivatives are ``d/dt`` of those ``F_C`` vectors (not accelerations in ``F_C``).
    """

    def _compile(self, t, position_w, rotation_wc) -> None:
        velocity_w = ca.jacobian(position_w, t)
        acceleration_w = ca.jacobian(velocity_w, t)
        rotation_dot = ca.reshape(ca.jacobian(ca.reshape(rotation_wc, 9, 1), t), 3, 3)
        velocity_c = [rotation_wc.T @ velocity_w]
        omega_c = [_vee(rotation_wc.T @ rotation_dot)]
        for _ in range(3):
            velocity_c.append(ca.jacobian(velocity_c[-1], t))
            omega_c.append(ca.jacobian(omega_c[-1], t))
        packed = ca.vertcat(position_w, ca.reshape(rotation_wc, 9, 1),
                            *[x for pair in zip(velocity_c, omega_c) for x in pair])
        # Dense outputs, so that DM.nonzeros() (the cheapest conversion to Python) has every
        # entry, structural zeros included.
        self._function = ca.Function(type(self).__name__, [t], [ca.densify(packed)])
        # A separate small function for the plant's per-stage call (about 3x cheaper).
        self._kinematics = ca.Function(
            type(self).__name__ + '_kinematics', [t],
            [ca.densify(ca.vertcat(position_w, velocity_w, acceleration_w))])
        # The pose, the twist and its first derivatives alone (the simulator's held vehicle
        # at every step): an eighth of the full function's instructions.
        self._pose_rates = ca.Function(
            type(self).__name__ + '_pose_rates', [t],
            [ca.densify(ca.vertcat(position_w, ca.reshape(rotation_wc, 9, 1), velocity_c[0],
                                   omega_c[0], velocity_c[1], omega_c[1]))])
        # The contact's surface: p_C, p_C', p_C'', R_C row-major and omega_W = vee(R_C' R_C^T)
        # (sim/contact.py, SURFACE_KINEMATICS_SIZE).
        self._surface = ca.Function(
            type(self).__name__ + '_surface', [t],
            [ca.densify(ca.vertcat(position_w, velocity_w, acceleration_w,
                                   ca.reshape(rotation_wc.T, 9, 1),
                                   _vee(rotation_dot @ rotation_wc.T)))])
        # Mapped over many times in one call (built on first use per batch size): a CasADi
        # call costs ~15 us of Python overhead whatever it computes, 9 values ~0.1 us.
        self._batches: dict[tuple[str, int], ca.Function] = {}
        # The last state() by time: the simulator asks for the same instant several times
        # per step (truth topics, the tether state, the held vehicle and its IMU).
        self._last_state: tuple[float, PlatformState] | None = None

    def state(self, t_s: float) -> PlatformState:
        """``X_C^4`` at ``t_s`` (exact derivatives by automatic differentiation).

        The returned state is shared with later calls at the same ``t_s``: do not modify
        its arrays (as for :class:`StaticPlatform`).
        """
        t_s = float(t_s)
        last = self._last_state
        if last is not None and last[0] == t_s:
            return last[1]
        packed = np.array(self._function.call([t_s])[0].nonzeros())
        state = PlatformState.from_trusted_vector(packed[:PLATFORM_VECTOR_SIZE])
        self._last_state = (t_s, state)
        return state

    def world_kinematics(self, t_s: float) -> WorldKinematics:
        """``(p_C, p_C', p_C'')`` in ``F_W``."""
        packed = np.array(self._kinematics.call([float(t_s)])[0].nonzeros())
        return packed[0:3], packed[3:6], packed[6:9]

    def world_kinematics_many(self, times_s: Sequence[float]) -> list[list[float]]:
        """``(p_C, p_C', p_C'')`` flattened to 9 floats, at each of ``times_s`` [s].

        Bit-identical to :meth:`world_kinematics` at each time (the same expression graph,
        evaluated once per time by a mapped function, one per batch size), at a fraction of
        the cost per time: the plant evaluates the stage times of many future steps at once.
        """
        return self._many(self._kinematics, times_s)

    def surface_kinematics(self, t_s: float) -> list[float]:
        """``(p_C, p_C', p_C'', R_C row-major, omega_W)`` [m, m/s, m/s^2, -, rad/s] in ``F_W``.

        The 21 floats of :data:`~tethered_uav_ros.sim.contact.SURFACE_KINEMATICS_SIZE`.
        """
        return list(self._surface.call([float(t_s)])[0].nonzeros())

    def surface_kinematics_many(self, times_s: Sequence[float]) -> list[list[float]]:
        """:meth:`surface_kinematics` at each of ``times_s`` [s], in one call."""
        return self._many(self._surface, times_s)

    def pose_rates_many(self, times_s: Sequence[float]) -> list[list[float]]:
        """Return ``(p_C, R_C, v_C, omega_C, v_C', omega_C')`` at each of ``times_s`` [s].

        24 floats each: the first 24 of
        :data:`~tethered_uav_ros.core.platform.PLATFORM_VECTOR_LAYOUT`, ``R_C`` column-major.

        Bit-identical to those entries of :meth:`state` (the same expression graph); for the
        simulator's held vehicle, which needs only these at every step.
        """
        return self._many(self._pose_rates, times_s)

    def _many(self, function: ca.Function, times_s: Sequence[float]) -> list[list[float]]:
        count = len(times_s)
        key = (function.name(), count)
        batch = self._batches.get(key)
        if batch is None:
            batch = self._batches[key] = function.map(count)
        width = function.size1_out(0)
        # Dense width x count output, column-major: the values of each time are consecutive.
        values = batch.call([np.array(times_s, dtype=float).reshape(1, count)])[0].nonzeros()
        return [values[start:start + width] for start in range(0, width * count, width)]


def _rz(angle):
    c, s = ca.cos(angle), ca.sin(angle)
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


def _ry(angle):
    c, s = ca.cos(angle), ca.sin(angle)
    return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))


def _rx(angle):
    c, s = ca.cos(angle), ca.sin(angle)
    return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))


class CirclePlatform(_SymbolicMotion):
    """``O_C`` on a horizontal circle at constant angular rate.

    ``p_C(t) = center_w + radius [cos(theta), sin(theta), 0]``, ``theta = phase + w t``; the
    circle lies at the height ``center_w[2]``. Heading ``tangent``: ``R_C = R_z(theta +
    sign(w) pi/2)`` so ``x_C`` points along the velocity (``v_C = [radius |w|, 0, 0]``,
    ``omega_C = [0, 0, w]``); heading ``fixed``: ``R_C = R_z(yaw_rad)`` constant.
    """

    def __init__(self, center_w, radius_m: float, angular_rate_rad_s: float,
                 heading: str = 'tangent', yaw_rad: float = 0.0,
                 phase_rad: float = 0.0) -> None:
        self.center_w = _vector3('CirclePlatform.center_w', center_w)
        self.radius_m = _finite('CirclePlatform.radius_m', radius_m)
        if self.radius_m <= 0.0:
            raise ValueError(f'CirclePlatform.radius_m={radius_m!r}: must be > 0 m')
        self.angular_rate_rad_s = _finite('CirclePlatform.angular_rate_rad_s',
                                          angular_rate_rad_s)
        if heading not in HEADING_MODES:
            raise ValueError(f'CirclePlatform.heading={heading!r}: must be one of '
                             f'{HEADING_MODES}')
        self.heading = heading
        self.yaw_rad = _finite('CirclePlatform.yaw_rad', yaw_rad)
        self.phase_rad = _finite('CirclePlatform.phase_rad', phase_rad)
        t = ca.SX.sym('t')
        theta = self.phase_rad + self.angular_rate_rad_s * t
        position = ca.DM(self.center_w) + self.radius_m * ca.vertcat(ca.cos(theta),
                                                                     ca.sin(theta), 0)
        if heading == 'tangent':
            rotation = _rz(theta + math.copysign(0.5 * math.pi, self.angular_rate_rad_s))
        else:
            rotation = _rz(self.yaw_rad + 0.0 * t)
        self._compile(t, position, rotation)


class ShipPlatform(_SymbolicMotion):
    """A ship deck: heave, roll and pitch oscillations, forward speed and a constant turn.

    Attitude ``R_C = R_z(yaw(t)) R_y(pitch(t)) R_x(roll(t))`` with
    ``yaw = yaw0 + yaw_rate t``, ``pitch = A_p sin(w_p t + phase_p)``,
    ``roll = A_r sin(w_r t + phase_r)``. Position: the deck point advances at
    ``forward_speed`` along the heading ``[cos(yaw), sin(yaw), 0]`` (integrated in closed
    form, a circle when turning) and heaves ``z = z0 + A_h sin(w_h t + phase_h)``.
    Amplitudes in m / rad, frequencies in rad/s. ``mount_yaw_rad`` turns ``F_C`` about the
    deck normal relative to the hull (``R_C = R_z(yaw) R_y(pitch) R_x(roll) R_z(mount)``): a
    winch and gimbal mounted with ``x_C`` athwartships (``mount = pi/2``) put the roll in
    the link's vertical plane for a link along ``x_C``.
    """

    def __init__(self, position0_w=(0.0, 0.0, 0.0), *, heave_amplitude_m: float = 0.0,
                 heave_frequency_rad_s: float = 0.0, heave_phase_rad: float = 0.0,
                 roll_amplitude_rad: float = 0.0, roll_frequency_rad_s: float = 0.0,
                 roll_phase_rad: float = 0.0, pitch_amplitude_rad: float = 0.0,
                 pitch_frequency_rad_s: float = 0.0, pitch_phase_rad: float = 0.0,
                 forward_speed_m_s: float = 0.0, yaw0_rad: float = 0.0,
                 yaw_rate_rad_s: float = 0.0, mount_yaw_rad: float = 0.0) -> None:
        self.position0_w = _vector3('ShipPlatform.position0_w', position0_w)
        values = {name: _finite(f'ShipPlatform.{name}', value) for name, value in (
            ('heave_amplitude_m', heave_amplitude_m),
            ('heave_frequency_rad_s', heave_frequency_rad_s),
            ('heave_phase_rad', heave_phase_rad), ('roll_amplitude_rad', roll_amplitude_rad),
            ('roll_frequency_rad_s', roll_frequency_rad_s), ('roll_phase_rad', roll_phase_rad),
            ('pitch_amplitude_rad', pitch_amplitude_rad),
            ('pitch_frequency_rad_s', pitch_frequency_rad_s),
            ('pitch_phase_rad', pitch_phase_rad), ('forward_speed_m_s', forward_speed_m_s),
            ('yaw0_rad', yaw0_rad), ('yaw_rate_rad_s', yaw_rate_rad_s),
            ('mount_yaw_rad', mount_yaw_rad))}
        # |pitch| must stay below pi/2 or the ZYX parametrisation (and the deck) flips over.
        if abs(values['pitch_amplitude_rad']) >= 0.5 * math.pi:
            raise ValueError(f'ShipPlatform.pitch_amplitude_rad={pitch_amplitude_rad!r}: '
                             'must be < pi/2 rad in magnitude')
        self.__dict__.update(values)
        t = ca.SX.sym('t')
        yaw = self.yaw0_rad + self.yaw_rate_rad_s * t
        pitch = self.pitch_amplitude_rad * ca.sin(self.pitch_frequency_rad_s * t
                                                  + self.pitch_phase_rad)
        roll = self.roll_amplitude_rad * ca.sin(self.roll_frequency_rad_s * t
                                                + self.roll_phase_rad)
        heave = self.heave_amplitude_m * ca.sin(self.heave_frequency_rad_s * t
                                                + self.heave_phase_rad)
        speed, rate = self.forward_speed_m_s, self.yaw_rate_rad_s
        if rate == 0.0:
            track = ca.vertcat(speed * t * math.cos(self.yaw0_rad),
                               speed * t * math.sin(self.yaw0_rad))
        else:
            # integral of speed [cos(yaw), sin(yaw)] dt with yaw' = rate (a circle)
            track = (speed / rate) * ca.vertcat(ca.sin(yaw) - math.sin(self.yaw0_rad),
                                                math.cos(self.yaw0_rad) - ca.cos(yaw))
        position = ca.DM(self.position0_w) + ca.vertcat(track, heave)
        rotation = _rz(yaw) @ _ry(pitch) @ _rx(roll)
        if self.mount_yaw_rad != 0.0:
            rotation = rotation @ _rz(self.mount_yaw_rad + 0.0 * t)
        self._compile(t, position, rotation)
