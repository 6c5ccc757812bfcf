"""Flatness maps (Sect. 4.4, (4.19)-(4.33)) and the feasibility report of a reference.

Given a flat-output sample (``q = (l, phi, delta)`` up to its 4th derivative, ``f_L`` /
``theta_A`` / ``psi`` up to the 2nd) and the platform motion ``X_C``, a :class:`FlatnessMap`
returns the nominal state ``x = (q, q', R_R, omega_R)``, the inputs ``u = (f_R, tau_R,
taubar_W)`` and the compensator states ``(f_R', f_R'', taubar_W', taubar_W'')`` of the dynamic
feedback linearization (docs/conventions_and_model.md, section 4). FLU body, ENU world
(docs/conventions_and_model.md, section 1).

The chain (docs/conventions_and_model.md, section 3), built once in CasADi ``SX``:

1. ``p_R = p_C + l R_C d`` and its derivatives up to the 4th, each one the directional
   derivative (``casadi.jtimes``) of the previous along the known jet: ``q^(k)' = q^(k+1)``,
   ``f_L^(k)' = f_L^(k+1)``, ... and the platform vector's derivative
   :func:`~tethered_uav_ros.core.symbolic.platform_vector_derivative`. This is exact: the
   derivatives the jet does not contain (``q^(5)``, ``f_L'''``, ``theta_A'''``, ``psi'''``)
   enter the chain as symbols of their own, and :attr:`FlatnessMap.truncated_derivatives_used`
   lists those the outputs depend on; it is empty for every output (tested), i.e. nothing is
   silently set to zero. (``f_R''`` needs ``F''`` and so ``f_L''`` and ``q''''``;
   ``taubar_W''`` needs ``l''''`` and ``f_L''``; ``omega_R'`` needs ``psi''``.) The
   platform's ``v_C'''`` and ``omega_C'''`` are the last ones ``p_R''''`` needs.
2. Thrust vector from (4.5) in FLU, ``m p_R'' = f_R R_R e3 - f_L d_W - m g e3``:
   ``F = m (p_R'' + g e3) + f_L d_W`` (4.21), ``f_R = |F|``, ``z_R = F / f_R``.
3. ``R_R`` from ``z_R`` and the ZYX yaw ``psi``
   (:func:`~tethered_uav_ros.core.frames.rotation_from_thrust_axis_and_yaw`, same
   construction in ``SX``), ``omega_R = vee(R_R^T R_R')``, ``omega_R'`` its derivative,
   ``tau_R = J omega_R' + omega_R x J omega_R`` (4.3).
4. ``taubar_W = Jbar_W l'' - f_L`` (4.20) and the compensator states by differentiation.

Outputs (the ``output`` argument):

- ``'a'``: ``y^a = (l, phi, delta, f_L, psi)``, active actuator (4.19)-(4.23).
- ``'b'``: ``y^b = (l, phi, delta, theta_A, psi)``, active actuator: ``f_L`` from (4.28) in
  its FLU form ``[sin th, -x_L.d_W; cos th, -z_L.d_W] [f_R |P_L t|; f_L] =
  m [x_L; z_L].(p_R'' + g e3)``, then as ``'a'``. The map is stateless, so where the link is
  vertical (``|z_L x d_W| < eps``, (4.24) undefined) it cannot "keep the previous ``y_L``":
  it raises ``SingularityError('link_vertical')`` and a caller that tracks ``y_L`` over time
  must avoid or handle that instant. The in-plane thrust ``f_R |P_L t|`` must be positive:
  where it is not, the requested ``theta_A`` is only reached as ``theta_A + pi``; a
  continuous reference can only get there through ``f_R |P_L t| = 0``, so it is reported as
  ``'thrust_normal_to_link_plane'``.
- ``'c'``: ``y^c = (l, phi, delta, psi)``, passive actuator: ``f_L = Jbar_W l'' -
  taubar_W'`` (4.31) with the constant passive force ``taubar_W'``.
- ``'fixed'``: constant ``l = params.actuator.fixed_length_m``, flat output ``(phi, delta,
  f_L, psi)``; the winch force reported is the anchor reaction ``-f_L`` (4th row of (4.10)
  with ``l'' = 0``).
- ``'planar'``: the reduced model (4.87), ``y_r^b = (phi, theta)``, fixed length, static
  platform with ``R_C = I``, ``delta = 0``, ``R_R = R_y(theta)``:
  ``f_R = (phi'' - a1 cos phi) / (a2 cos(phi + theta))``, ``tau = J omega' + omega x J omega``
  with ``omega = theta' e2`` (``= J_yy theta'' e2 = theta''/a3 e2`` for a diagonal inertia),
  ``f_L = m l phi'^2 - m g sin phi + sin(phi + theta) f_R`` (4.97). In FLU ``R_y(theta)`` puts
  the thrust along ``(sin theta, 0, cos theta)``, which is what (4.87) assumes (checked
  against the 3D model (4.10) in the tests); the 3D thrust angle ``theta_A`` of (4.26) equals
  ``theta`` while the link points to ``+x_W`` (``cos phi > 0``) and ``-theta`` when it points to
  ``-x_W`` (the plane ``P_L`` is then seen from behind).

Singularities raise :class:`~tethered_uav_ros.core.errors.SingularityError` (its ``cause``
names which) before any non-finite value reaches the caller: the packed function computes
the distance to every singularity alongside the results, and those are checked in the order
the chain depends on them before anything else is read.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

from tethered_uav_ros.core.errors import InfeasibleReferenceError, SingularityError
from tethered_uav_ros.core.model import (
    MIN_COS_AZIMUTH, MIN_LINK_LENGTH_M, Inputs, TetherState)
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PLATFORM_VECTOR_SIZE, PlatformState
from tethered_uav_ros.core.symbolic import (
    link_basis, platform_vector_derivative, unpack_platform)

OUTPUTS = ('a', 'b', 'c', 'fixed', 'planar')
#: The link-actuator mode each flat output belongs to (Table 4.3).
ACTUATOR_MODE_OF_OUTPUT = {'a': 'active', 'b': 'active', 'c': 'passive', 'fixed': 'fixed',
                           'planar': 'fixed'}

#: Distance below which a singularity is declared, per cause (value is the margin's unit).
#: Thrust and in-plane thrust [N]; the others are dimensionless (cosines, sines, norms of
#: cross products of unit vectors), except the link length [m] shared with the model.
#: 1e-6 keeps the divisions of the chain (by ``f_R``, ``|y_c x z_R|``, the 2x2 determinant of
#: (4.28), ``|z_L x d_W|``, ``cos(phi + theta)``) below a gain of 1e6 on O(1) quantities.
SINGULARITY_THRESHOLDS = {
    'link_length_zero': MIN_LINK_LENGTH_M,
    'azimuth_pole': MIN_COS_AZIMUTH,
    'link_vertical': 1e-6,
    'thrust_parallel_to_link': 1e-6,
    'thrust_normal_to_link_plane': 1e-6,
    'zero_thrust': 1e-6,
    'yaw_undefined': 1e-6,
    'planar_thrust_along_link': 1e-6,
}

_N_Q = 15                      # q, q', q'', q''', q'''' (row-major (5, 3))
_FORCE, _ANGLE, _YAW = 15, 18, 21
_PLATFORM = 24
INPUT_VECTOR_SIZE = _PLATFORM + PLATFORM_VECTOR_SIZE
_TRUNCATED_NAMES = ("l^(5)", "phi^(5)", "delta^(5)", "f_L'''", "theta_A'''", "psi'''")
_E3 = ca.DM([0.0, 0.0, 1.0])


def _jet3(name: str, value) -> np.ndarray | None:
    if value is None:
        return None
    array = np.asarray(value, dtype=float)
    if array.shape != (3,) or not np.isfinite(array).all():
        raise ValueError(f'FlatOutputs.{name}={array.tolist()}: must be 3 finite values '
                         '(value, 1st and 2nd time derivative)')
    return array


@dataclass(frozen=True, eq=False)
class FlatOutputs:
    """One sample of a flat-output trajectory and its time derivatives.

    Attributes:
        q: shape (5, 3), rows ``q, q', q'', q''', q''''`` of ``q = (l [m], phi [rad],
            delta [rad])`` (``phi``, ``delta`` in ``F_C``); SI units per second^k.
        force: ``(f_L, f_L', f_L'')`` [N, N/s, N/s^2] (``y^a``, fixed length) or ``None``.
        thrust_angle: ``(theta_A, theta_A', theta_A'')`` [rad, ...] (``y^b``, (4.26); the
            planar ``theta``) or ``None``.
        yaw: ``(psi, psi', psi'')`` ZYX yaw of ``R_R`` [rad, ...]; ``None`` only for the
            planar output.
    """

    q: np.ndarray
    force: np.ndarray | None = None
    thrust_angle: np.ndarray | None = None
    yaw: np.ndarray | None = None

    def __post_init__(self) -> None:
        q = np.asarray(self.q, dtype=float)
        if q.shape != (5, 3) or not np.all(np.isfinite(q)):
            raise ValueError(f'FlatOutputs.q={q.tolist()}: must be a finite (5, 3) array '
                             '(rows q, ..., q^(4); columns l, phi, delta)')
        object.__setattr__(self, 'q', q)
        for name in ('force', 'thrust_angle', 'yaw'):
            object.__setattr__(self, name, _jet3(name, getattr(self, name)))


@dataclass(frozen=True, eq=False)
class NominalTrajectoryPoint:
    """Nominal state, inputs and compensator states of one flat-output sample (4.22)-(4.23).

    Attributes:
        state: ``x = (q, q', R_R, omega_R)``; ``omega_R`` in ``F_R`` (FLU) [rad/s].
        inputs: ``f_R`` [N], ``tau_R`` in ``F_R`` (FLU) [N m], ``taubar_W`` [N] (passive: the
            constant passive force; fixed length: the anchor reaction ``-f_L``).
        thrust_dot, thrust_ddot: ``f_R'`` [N/s], ``f_R''`` [N/s^2].
        winch_force_dot, winch_force_ddot: ``taubar_W'`` [N/s], ``taubar_W''`` [N/s^2].
        link_force: ``f_L`` [N] (positive = tension).
        link_force_derivs: ``(f_L', f_L'')`` [N/s, N/s^2].
        thrust_angle: ``theta_A`` of (4.26) [rad], ``None`` where it is undefined (link
            vertical or thrust normal to ``P_L``).
        thrust_angle_derivs: ``(theta_A', theta_A'')`` [rad/s, rad/s^2] or ``None``.
        omega_dot: ``omega_R'`` in ``F_R`` (FLU) [rad/s^2].
        position_w: ``p_R`` in ``F_W`` (ENU) [m].
        position_w_derivs: shape (4, 3), ``p_R', p_R'', p_R''', p_R''''`` in ``F_W``.
        singularity_margins: distance to each singularity of this map (cause -> value, in
            the units of :data:`SINGULARITY_THRESHOLDS`).
    """

    state: TetherState
    inputs: Inputs
    thrust_dot: float
    thrust_ddot: float
    winch_force_dot: float
    winch_force_ddot: float
    link_force: float
    link_force_derivs: np.ndarray
    thrust_angle: float | None
    thrust_angle_derivs: np.ndarray | None
    omega_dot: np.ndarray
    position_w: np.ndarray
    position_w_derivs: np.ndarray
    singularity_margins: Mapping[str, float]

    def __post_init__(self) -> None:
        for name in ('thrust_dot', 'thrust_ddot', 'winch_force_dot', 'winch_force_ddot',
                     'link_force'):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f'NominalTrajectoryPoint.{name}={value}: must be finite')
            object.__setattr__(self, name, value)
        shapes = {'link_force_derivs': (2,), 'omega_dot': (3,), 'position_w': (3,),
                  'position_w_derivs': (4, 3)}
        if self.thrust_angle is not None:
            shapes['thrust_angle_derivs'] = (2,)
            object.__setattr__(self, 'thrust_angle', float(self.thrust_angle))
        elif self.thrust_angle_derivs is not None:
            raise ValueError('NominalTrajectoryPoint.thrust_angle_derivs: must be None when '
                             'thrust_angle is None')
        for name, shape in shapes.items():
            array = np.asarray(getattr(self, name), dtype=float)
            if array.shape != shape or not np.isfinite(array).all():
                raise ValueError(f'NominalTrajectoryPoint.{name}={array.tolist()}: must be '
                                 f'finite with shape {shape}')
            object.__setattr__(self, name, array)

    @property
    def tilt_rad(self) -> float:
        """Angle between ``z_R`` and ``z_W`` [rad]."""
        return float(np.arccos(np.clip(self.state.rotation_wr[2, 2], -1.0, 1.0)))


class _Jet:
    """The symbols of one sample and the time-derivative operator along its jet."""

    def __init__(self) -> None:
        self.z = ca.SX.sym('z', INPUT_VECTOR_SIZE)
        self.truncated = ca.SX.sym('truncated', len(_TRUNCATED_NAMES))
        z, nxt = self.z, self.truncated
        dz = ca.vertcat(z[3:_N_Q], nxt[0:3],
                        z[_FORCE + 1:_FORCE + 3], nxt[3],
                        z[_ANGLE + 1:_ANGLE + 3], nxt[4],
                        z[_YAW + 1:_YAW + 3], nxt[5],
                        platform_vector_derivative(z[_PLATFORM:]))
        # The truncated derivatives are symbols with zero rate: if any output depended on
        # them, FlatnessMap.truncated_derivatives_used would say so.
        self._arg = ca.vertcat(z, nxt)
        self._rate = ca.vertcat(dz, ca.SX.zeros(nxt.numel()))

    def d(self, expression):
        """Time derivative of ``expression`` along the jet (forward-mode AD)."""
        return ca.jtimes(expression, self._arg, self._rate)

    def q(self, k: int):
        """``q^(k)`` as a 3-vector of symbols."""
        return self.z[3 * k:3 * k + 3]

    @property
    def platform(self) -> dict:
        """Named pieces of the platform vector."""
        return unpack_platform(self.z[_PLATFORM:])


def _vee(m):
    return ca.vertcat(m[2, 1], m[0, 2], m[1, 0])


def _rotation_from_thrust_axis_and_yaw(z_axis, yaw):
    """Return ``(R_R, |y_c x z|)``: ``frames.rotation_from_thrust_axis_and_yaw`` in ``SX``.

    ``x_R = y_c x z / |y_c x z|``, ``y_R = z x x_R``.
    """
    y_c = ca.vertcat(-ca.sin(yaw), ca.cos(yaw), 0)
    x_axis = ca.cross(y_c, z_axis)
    norm = ca.norm_2(x_axis)
    x_axis = x_axis / norm
    return ca.horzcat(x_axis, ca.cross(z_axis, x_axis), z_axis), norm


def _link_plane(d_w):
    """``(x_L, z_L, |z_L x d_W|)`` of (4.24)."""
    cross = ca.cross(_E3, d_w)
    norm = ca.norm_2(cross)
    y_l = cross / norm
    return ca.cross(y_l, _E3), _E3, norm


def _rot_y(angle):
    c, s = ca.cos(angle), ca.sin(angle)
    return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))


class FlatnessMap:
    """Nominal state and inputs from a flat-output sample (module docstring), compiled once.

    Args:
        params: the system; ``params.actuator.mode`` must match the output
            (:data:`ACTUATOR_MODE_OF_OUTPUT`).
        output: one of :data:`OUTPUTS`.
    """

    def __init__(self, params: SystemParams, output: str) -> None:
        if output not in OUTPUTS:
            raise ValueError(f'FlatnessMap.output={output!r}: must be one of {OUTPUTS}')
        mode = ACTUATOR_MODE_OF_OUTPUT[output]
        if params.actuator.mode != mode:
            raise ValueError(f'FlatnessMap.output={output!r}: needs actuator.mode={mode!r}, '
                             f'got {params.actuator.mode!r}')
        self.params = params
        self.output = output
        jet = _Jet()
        if output == 'planar':
            pieces = self._planar_chain(jet)
        else:
            pieces = self._spatial_chain(jet)
        margins = pieces.pop('margins')
        self.margin_causes: tuple[str, ...] = tuple(cause for cause, _ in margins)
        layout = [('margins', len(margins))] + [(name, int(expr.numel()))
                                                for name, expr in pieces.items()]
        packed = ca.vertcat(*[expr for _, expr in margins], *pieces.values())
        used = [name for index, name in enumerate(_TRUNCATED_NAMES)
                if ca.depends_on(packed, jet.truncated[index])]
        self.truncated_derivatives_used: tuple[str, ...] = tuple(used)
        packed = ca.substitute(packed, jet.truncated, ca.SX.zeros(jet.truncated.numel()))
        # The nested jtimes repeat subexpressions; common-subexpression elimination cuts the
        # virtual machine's instructions about tenfold (22k -> 2.3k for 'b').
        packed = ca.cse(packed)
        self._function = ca.Function(f'flatness_{output}', [jet.z], [packed])
        self._slices, offset = {}, 0
        for name, size in layout:
            self._slices[name] = slice(offset, offset + size)
            offset += size
        self._thresholds = np.array([SINGULARITY_THRESHOLDS[c] for c in self.margin_causes])
        # theta_A may be undefined (and non-finite) where the map itself is regular.
        self._checked = np.ones(offset, dtype=bool)
        for name in ('thrust_angle', 'angle_margins'):
            self._checked[self._slices[name]] = False

    # --- symbolic chains -------------------------------------------------------------------

    def _spatial_chain(self, jet: _Jet) -> dict:
        params, output = self.params, self.output
        m, g = params.vehicle.mass_kg, params.gravity_m_s2
        jbar = params.actuator.jbar_kg
        q = jet.q(0)
        length = params.actuator.fixed_length_m if output == 'fixed' else q[0]
        d, _, _ = link_basis(q)
        platform = jet.platform
        d_w = platform['rotation_wc'] @ d
        position = platform['position_w'] + length * d_w
        derivs = [position]
        for _ in range(4):
            derivs.append(jet.d(derivs[-1]))
        length_ddot = 0 if output == 'fixed' else jet.d(jet.d(length))
        specific = derivs[2] + g * _E3
        x_l, z_l, horizontal = _link_plane(d_w)
        margins = [('link_length_zero', ca.fabs(length)), ('azimuth_pole', ca.fabs(ca.cos(q[2])))]
        if output in ('a', 'fixed'):
            link_force = jet.z[_FORCE]
        elif output == 'c':
            link_force = jbar * length_ddot - params.actuator.passive_force_n
        else:
            theta = jet.z[_ANGLE]
            a11, a12 = ca.sin(theta), -ca.dot(x_l, d_w)
            a21, a22 = ca.cos(theta), -ca.dot(z_l, d_w)
            b1, b2 = m * ca.dot(x_l, specific), m * ca.dot(z_l, specific)
            det = a11 * a22 - a12 * a21
            in_plane_thrust = (b1 * a22 - a12 * b2) / det
            link_force = (a11 * b2 - a21 * b1) / det
            margins += [('link_vertical', horizontal), ('thrust_parallel_to_link', ca.fabs(det)),
                        ('thrust_normal_to_link_plane', in_plane_thrust)]
        thrust_vector = m * specific + link_force * d_w
        thrust = ca.norm_2(thrust_vector)
        z_axis = thrust_vector / thrust
        rotation, yaw_margin = _rotation_from_thrust_axis_and_yaw(z_axis, jet.z[_YAW])
        margins += [('zero_thrust', thrust), ('yaw_undefined', yaw_margin)]
        if output in ('a', 'b'):
            winch_force = jbar * length_ddot - link_force
        elif output == 'c':
            winch_force = ca.SX(params.actuator.passive_force_n)
        else:
            winch_force = -link_force
        configuration = ca.vertcat(length, q[1], q[2])
        pieces = self._attitude_pieces(jet, rotation)
        pieces.update(self._common_pieces(jet, configuration, thrust, winch_force, link_force,
                                          z_axis, x_l, z_l, horizontal, derivs))
        pieces['margins'] = margins
        return pieces

    def _planar_chain(self, jet: _Jet) -> dict:
        params = self.params
        m, g = params.vehicle.mass_kg, params.gravity_m_s2
        length = params.actuator.fixed_length_m
        a1, a2 = -g / length, 1.0 / (m * length)
        phi, theta = jet.z[1], jet.z[_ANGLE]
        phi_dot, phi_ddot = jet.d(phi), jet.d(jet.d(phi))
        d_w = ca.vertcat(ca.cos(phi), 0, ca.sin(phi))
        position = jet.platform['position_w'] + length * d_w
        derivs = [position]
        for _ in range(4):
            derivs.append(jet.d(derivs[-1]))
        cos_sum = ca.cos(phi + theta)
        thrust = (phi_ddot - a1 * ca.cos(phi)) / (a2 * cos_sum)
        link_force = (m * length * phi_dot ** 2 - m * g * ca.sin(phi)
                      + ca.sin(phi + theta) * thrust)
        rotation = _rot_y(theta)
        x_l, z_l, horizontal = _link_plane(d_w)
        configuration = ca.vertcat(length, phi, 0)
        pieces = self._attitude_pieces(jet, rotation)
        pieces.update(self._common_pieces(jet, configuration, thrust, -link_force, link_force,
                                          rotation[:, 2], x_l, z_l, horizontal, derivs))
        pieces['margins'] = [('planar_thrust_along_link', ca.fabs(cos_sum))]
        return pieces

    def _attitude_pieces(self, jet: _Jet, rotation) -> dict:
        inertia = ca.DM(self.params.vehicle.inertia)
        rotation_dot = ca.reshape(jet.d(ca.reshape(rotation, 9, 1)), 3, 3)
        omega = _vee(rotation.T @ rotation_dot)
        omega_dot = jet.d(omega)
        torque = inertia @ omega_dot + ca.cross(omega, inertia @ omega)
        return {'rotation': ca.reshape(rotation, 9, 1), 'omega': omega,
                'omega_dot': omega_dot, 'torque': torque}

    def _common_pieces(self, jet: _Jet, configuration, thrust, winch_force, link_force,
                       thrust_axis, x_l, z_l, horizontal, derivs) -> dict:
        thrust_dot = jet.d(thrust)
        winch_dot = jet.d(winch_force)
        force_dot = jet.d(link_force)
        along_x, along_z = ca.dot(x_l, thrust_axis), ca.dot(z_l, thrust_axis)
        angle = ca.atan2(along_x, along_z)
        angle_dot = jet.d(angle)
        return {
            'configuration': ca.vertcat(configuration, jet.d(configuration)),
            'thrust': ca.vertcat(thrust, thrust_dot, jet.d(thrust_dot)),
            'winch': ca.vertcat(winch_force, winch_dot, jet.d(winch_dot)),
            'link_force': ca.vertcat(link_force, force_dot, jet.d(force_dot)),
            'thrust_angle': ca.vertcat(angle, angle_dot, jet.d(angle_dot)),
            # Where theta_A is defined: |z_L x d_W| (4.24) and |P_L t| (4.25).
            'angle_margins': ca.vertcat(horizontal, ca.sqrt(along_x ** 2 + along_z ** 2)),
            'position': ca.vertcat(*derivs),
        }

    # --- numeric evaluation ----------------------------------------------------------------

    def pack(self, flat: FlatOutputs, platform: PlatformState) -> np.ndarray:
        """Return the input vector (:data:`INPUT_VECTOR_SIZE`) of one sample, validated."""
        output = self.output
        required = {'a': ('force', 'yaw'), 'b': ('thrust_angle', 'yaw'), 'c': ('yaw',),
                    'fixed': ('force', 'yaw'), 'planar': ('thrust_angle',)}[output]
        for name in required:
            if getattr(flat, name) is None:
                raise ValueError(f'FlatOutputs.{name}=None: output {output!r} needs it')
        if output in ('fixed', 'planar'):
            expected = np.zeros(5)
            expected[0] = self.params.actuator.fixed_length_m
            # 1e-9 m: the fixed length is a configured constant, a reference must carry it.
            if not np.allclose(flat.q[:, 0], expected, rtol=0.0, atol=1e-9):
                raise ValueError(f'FlatOutputs.q[:, 0]={flat.q[:, 0].tolist()}: output '
                                 f'{output!r} needs the fixed length jet {expected.tolist()}')
        if output == 'planar':
            if not np.allclose(flat.q[:, 2], 0.0, rtol=0.0, atol=1e-12):
                raise ValueError(f'FlatOutputs.q[:, 2]={flat.q[:, 2].tolist()}: the planar '
                                 'output needs azimuth delta = 0 with zero derivatives')
            vector = platform.as_vector()
            if (not np.allclose(platform.rotation_wc, np.eye(3), rtol=0.0, atol=1e-12)
                    or np.any(vector[12:] != 0.0)):
                raise ValueError('platform: the planar output (4.87) needs a static platform '
                                 'with R_C = I')
        zero = np.zeros(3)
        return np.concatenate((
            flat.q.reshape(-1),
            zero if flat.force is None else flat.force,
            zero if flat.thrust_angle is None else flat.thrust_angle,
            zero if flat.yaw is None else flat.yaw,
            platform.as_vector()))

    def evaluate_packed(self, inputs: np.ndarray) -> np.ndarray:
        """Raw packed results of ``(INPUT_VECTOR_SIZE, N)`` input columns, shape ``(N, n_out)``.

        One call of the compiled function for all columns; nothing is checked, so singular
        columns may hold non-finite values (see :meth:`first_singularity`).
        """
        values = np.asarray(self._function(np.asarray(inputs, dtype=float).reshape(
            INPUT_VECTOR_SIZE, -1)))
        return values.T

    def packed_part(self, packed: np.ndarray, name: str) -> np.ndarray:
        """Return the entries ``name`` of packed results (along the last axis).

        Names: ``margins``, ``configuration`` (``q, q'``), ``rotation`` (``R_R``
        column-major), ``omega``, ``omega_dot``, ``torque``, ``thrust``, ``winch``,
        ``link_force``, ``thrust_angle`` (each value, 1st and 2nd derivative),
        ``angle_margins``, ``position`` (``p_R`` and 4 derivatives).
        """
        return packed[..., self._slices[name]]

    def first_singularity(self, packed: np.ndarray) -> tuple[str, float] | None:
        """``(cause, margin)`` of the first singularity (chain order) of one packed result."""
        margins = packed[self._slices['margins']]
        for cause, value, threshold in zip(self.margin_causes, margins, self._thresholds):
            if not value >= threshold:
                return cause, float(value)
        return None

    def evaluate(self, flat: FlatOutputs, platform: PlatformState) -> NominalTrajectoryPoint:
        """Nominal state, inputs and compensator states of one sample.

        Raises:
            SingularityError: at a singularity of this map (module docstring).
            ValueError: when ``flat`` lacks a field this output needs or is inconsistent
                with it (fixed length, planar plane).
        """
        return self.point_from_packed(self.evaluate_packed(self.pack(flat, platform))[0])

    def evaluate_many(self, flats: Sequence[FlatOutputs],
                      platforms: Sequence[PlatformState]) -> list[NominalTrajectoryPoint]:
        """:meth:`evaluate` of many samples with one call of the compiled function."""
        if len(flats) != len(platforms):
            raise ValueError(f'evaluate_many: {len(flats)} flat samples but {len(platforms)} '
                             'platform states')
        inputs = np.column_stack([self.pack(f, p) for f, p in zip(flats, platforms)])
        return [self.point_from_packed(row) for row in self.evaluate_packed(inputs)]

    def point_from_packed(self, packed: np.ndarray) -> NominalTrajectoryPoint:
        """Check the singularities, then build the point from one packed result."""
        singular = self.first_singularity(packed)
        if singular is not None:
            raise SingularityError(singular[0], singular[1],
                                   f'flatness map {self.output!r}, threshold '
                                   f'{SINGULARITY_THRESHOLDS[singular[0]]:g}')
        if not np.isfinite(packed[self._checked]).all():
            raise FloatingPointError(f'flatness map {self.output!r}: non-finite result away '
                                     'from every known singularity')
        part = {name: packed[index] for name, index in self._slices.items()}
        horizontal, in_plane = part['angle_margins']
        angle_defined = (horizontal >= SINGULARITY_THRESHOLDS['link_vertical']
                         and in_plane >= SINGULARITY_THRESHOLDS['thrust_normal_to_link_plane']
                         and np.isfinite(part['thrust_angle']).all())
        position = part['position'].reshape(5, 3)
        return NominalTrajectoryPoint(
            state=TetherState(q=part['configuration'][0:3], q_dot=part['configuration'][3:6],
                              rotation_wr=part['rotation'].reshape(3, 3, order='F'),
                              omega_r=part['omega']),
            inputs=Inputs(thrust_n=part['thrust'][0], torque_flu_nm=part['torque'],
                          winch_force_n=part['winch'][0]),
            thrust_dot=part['thrust'][1], thrust_ddot=part['thrust'][2],
            winch_force_dot=part['winch'][1], winch_force_ddot=part['winch'][2],
            link_force=part['link_force'][0], link_force_derivs=part['link_force'][1:],
            thrust_angle=part['thrust_angle'][0] if angle_defined else None,
            thrust_angle_derivs=part['thrust_angle'][1:] if angle_defined else None,
            omega_dot=part['omega_dot'], position_w=position[0],
            position_w_derivs=position[1:],
            singularity_margins=dict(zip(self.margin_causes, part['margins'].tolist())))


# --- the y^a <-> y^b map (4.27) ----------------------------------------------------------


def yb_from_ya(map_a: FlatnessMap, flat: FlatOutputs,
               platform: PlatformState) -> FlatOutputs:
    """``y^b`` (with ``theta_A, theta_A', theta_A''``) of a ``y^a`` sample, map ``g_b`` of 4.4.2.

    ``theta_A = atan2(x_L.t, z_L.t)`` of the nominal thrust axis ``t = R_R e3`` (4.26),
    differentiated along the jet.

    Raises:
        SingularityError: ``'link_vertical'`` or ``'thrust_normal_to_link_plane'`` where
            ``theta_A`` is undefined, or a singularity of ``map_a``.
    """
    if map_a.output != 'a':
        raise ValueError(f'yb_from_ya: map_a.output={map_a.output!r}: must be \'a\'')
    packed = map_a.evaluate_packed(map_a.pack(flat, platform))[0]
    point = map_a.point_from_packed(packed)
    if point.thrust_angle is None:
        horizontal, in_plane = map_a.packed_part(packed, 'angle_margins')
        if not horizontal >= SINGULARITY_THRESHOLDS['link_vertical']:
            raise SingularityError('link_vertical', float(horizontal), 'theta_A undefined')
        raise SingularityError('thrust_normal_to_link_plane', float(in_plane),
                               'theta_A undefined')
    return FlatOutputs(q=flat.q, thrust_angle=np.append(point.thrust_angle,
                                                        point.thrust_angle_derivs),
                       yaw=flat.yaw)


def ya_from_yb(map_b: FlatnessMap, flat: FlatOutputs,
               platform: PlatformState) -> FlatOutputs:
    """``y^a`` (with ``f_L, f_L', f_L''``) of a ``y^b`` sample, map ``g_a`` (4.27)-(4.28)."""
    if map_b.output != 'b':
        raise ValueError(f'ya_from_yb: map_b.output={map_b.output!r}: must be \'b\'')
    point = map_b.evaluate(flat, platform)
    return FlatOutputs(q=flat.q, force=np.append(point.link_force, point.link_force_derivs),
                       yaw=flat.yaw)


# --- references from trajectories --------------------------------------------------------

_CHANNELS = ('link_length', 'elevation', 'azimuth')


def _jets_to_flat(jets: np.ndarray, names: Sequence[str],
                  fixed_length: float | None) -> FlatOutputs:
    if jets.shape[0] < 5:
        raise ValueError(f'trajectory jet has {jets.shape[0]} rows: the flatness maps need '
                         'derivatives up to the 4th (5 rows)')
    q_columns, consecutive, optional = _flat_plan(tuple(names), fixed_length)
    if consecutive is not None:
        q = jets[:5, consecutive].copy()
    else:
        q = np.zeros((5, 3))
        if fixed_length is not None:
            q[0, 0] = fixed_length
        for column, source in q_columns:
            q[:, column] = jets[:5, source]
    fields = {key: None if column is None else jets[:3, column] for key, column in optional}
    if not np.isfinite(jets[:5]).all():
        # FlatOutputs names the non-finite field (a channel it ignores may be the bad one).
        return FlatOutputs(q=q, **fields)
    # Finite and of the right shapes by construction: FlatOutputs' own checks are skipped
    # (they cost more than the trajectory's evaluation at every control step); the instance
    # dictionary is filled directly because the dataclass is frozen.
    flat = object.__new__(FlatOutputs)
    flat.__dict__.update(q=q, **fields)
    return flat


@functools.lru_cache(maxsize=256)
def _flat_plan(names: tuple, fixed_length: float | None) -> tuple:
    """Which trajectory columns fill ``q`` and the optional jets of :class:`FlatOutputs`."""
    index = {name: i for i, name in enumerate(names)}
    if fixed_length is not None:
        if 'link_length' in index:
            raise ValueError(f'fixed_length={fixed_length}: the trajectory also has a '
                             '\'link_length\' channel; give one or the other')
    elif 'link_length' not in index:
        raise ValueError(f'trajectory names {tuple(names)}: need \'link_length\' or '
                         'fixed_length')
    if 'elevation' not in index:
        raise ValueError(f'trajectory names {tuple(names)}: need \'elevation\'')
    q_columns = tuple((column, index[name]) for column, name in enumerate(_CHANNELS)
                      if name in index)
    sources = [source for _, source in q_columns]
    # (l, phi, delta) as consecutive trajectory columns (the usual order): one slice.
    consecutive = (slice(sources[0], sources[0] + 3) if len(sources) == 3
                   and sources == list(range(sources[0], sources[0] + 3)) else None)
    optional = tuple((key, index.get(name)) for key, name in (
        ('force', 'link_force'), ('thrust_angle', 'thrust_angle'), ('yaw', 'yaw')))
    return q_columns, consecutive, optional


def flat_outputs_from_trajectory(traj, t: float,
                                 fixed_length: float | None = None) -> FlatOutputs:
    """:class:`FlatOutputs` at time ``t`` [s] from a trajectory with named channels.

    ``traj`` has ``names`` and ``evaluate(t, order) -> (order + 1, n)`` (the interface of
    :mod:`tethered_uav_ros.core.trajectories`). Channels: ``link_length`` (or the constant
    ``fixed_length`` [m]), ``elevation``, ``azimuth`` (absent: ``delta = 0``, the planar
    case), and, when present, ``link_force``, ``thrust_angle`` and ``yaw`` (first three rows).
    Other channels are ignored.
    """
    return _jets_to_flat(np.asarray(traj.evaluate(t, 4), dtype=float), tuple(traj.names),
                         fixed_length)


def flat_outputs_from_jet(jet: np.ndarray, names: Sequence[str],
                          fixed_length: float | None = None) -> FlatOutputs:
    """:class:`FlatOutputs` of a trajectory's jet (rows 0..4, one column per name).

    As :func:`flat_outputs_from_trajectory` for a jet already evaluated (a caller that also
    needs the jet's values evaluates the trajectory once).
    """
    return _jets_to_flat(np.asarray(jet), tuple(names), fixed_length)


# --- feasibility (4.4.3.1, docs/conventions_and_model.md, section 3) -----------------------


@dataclass(frozen=True)
class Violation:
    """The first sample at which a bound is violated.

    Attributes:
        t_s: time [s].
        bound: ``thrust_min``, ``thrust_max``, ``link_force_min``, ``link_force_max``,
            ``link_length_min``, ``link_length_max``, ``tilt_max``, ``body_rate_max``,
            ``winch_force_max`` or ``singularity:<cause>``.
        value: the offending value (N, m, rad, rad/s; for a singularity its margin).
        limit: the bound (for a singularity its threshold).
    """

    t_s: float
    bound: str
    value: float
    limit: float

    def __post_init__(self) -> None:
        if not math.isfinite(self.t_s):
            raise ValueError(f'Violation.t_s={self.t_s}: must be finite')
        if not isinstance(self.bound, str) or not self.bound:
            raise ValueError(f'Violation.bound={self.bound!r}: must be a non-empty string')


@dataclass(frozen=True, eq=False)
class FeasibilityReport:
    """Result of :func:`check_feasibility`.

    Attributes:
        feasible: no violation.
        violations: the first violation of each bound, in time order.
        min_margins: smallest distance to each singularity of the map over the horizon
            (cause -> value, units of :data:`SINGULARITY_THRESHOLDS`).
        min_margin_times_s: when each of those minima occurs [s].
        samples: number of sampled instants.
    """

    feasible: bool
    violations: tuple[Violation, ...]
    min_margins: Mapping[str, float]
    min_margin_times_s: Mapping[str, float]
    samples: int

    def __post_init__(self) -> None:
        object.__setattr__(self, 'violations', tuple(self.violations))
        if self.feasible != (not self.violations):
            raise ValueError(f'FeasibilityReport.feasible={self.feasible}: must be True '
                             f'exactly when there are no violations ({len(self.violations)})')
        if self.samples < 1:
            raise ValueError(f'FeasibilityReport.samples={self.samples}: must be >= 1')


def _sample_times(t_start: float, t_end: float, dt: float) -> np.ndarray:
    for name, value in (('t_start', t_start), ('t_end', t_end), ('dt', dt)):
        if not math.isfinite(value):
            raise ValueError(f'check_feasibility: {name}={value}: must be finite')
    if not dt > 0.0:
        raise ValueError(f'check_feasibility: dt={dt}: must be > 0 s')
    if not t_end >= t_start:
        raise ValueError(f'check_feasibility: t_end={t_end}: must be >= t_start={t_start}')
    # The 1e-9 slack keeps t_end itself when (t_end - t_start)/dt is an integer up to rounding.
    count = int(math.floor((t_end - t_start) / dt + 1e-9)) + 1
    return t_start + dt * np.arange(count)


def _references(reference, ts: np.ndarray, fixed_length: float | None) -> list[FlatOutputs]:
    if hasattr(reference, 'names') and hasattr(reference, 'evaluate'):
        names = tuple(reference.names)
        length = fixed_length if 'link_length' not in names else None
        if hasattr(reference, 'evaluate_many'):
            jets = np.asarray(reference.evaluate_many(ts, 4))
            return [_jets_to_flat(jet, names, length) for jet in jets]
        return [flat_outputs_from_trajectory(reference, float(t), length) for t in ts]
    return [reference(float(t)) for t in ts]


def check_feasibility(flatness_map: FlatnessMap, reference,
                      platform_motion: Callable[[float], PlatformState] | None,
                      t_start: float, t_end: float, dt: float) -> FeasibilityReport:
    """Sample a reference every ``dt`` [s] on ``[t_start, t_end]`` and check its bounds.

    Args:
        flatness_map: the map of the reference's flat output.
        reference: a callable ``t -> FlatOutputs`` or a trajectory object (``names``,
            ``evaluate``; see :func:`flat_outputs_from_trajectory`; the fixed length is
            taken from the parameters when it has no ``link_length`` channel).
        platform_motion: ``t -> PlatformState``; ``None`` for a platform at rest at the
            origin.
        t_start: first sampled instant [s].
        t_end: end of the sampled interval [s], included when it lies on the grid
            ``t_start + k dt``.
        dt: sampling period [s], > 0.

    Bounds (``params``): thrust ``[vehicle.thrust_min, vehicle.thrust_max]``, link force
    ``[link.force_min, link.force_max]`` (which encode the link type: a cable's minimum
    tension > 0, a strut's maximum <= 0), link length, tilt of ``z_R`` from ``z_W``, body-rate
    norm, and for the active actuator ``|taubar_W| <= actuator.max_force_n``. A singularity at
    a sample is a violation ``singularity:<cause>``, never an exception.
    """
    params = flatness_map.params
    ts = _sample_times(t_start, t_end, dt)
    fixed = params.actuator.fixed_length_m if params.actuator.mode == 'fixed' else None
    flats = _references(reference, ts, fixed)
    platforms = [PlatformState.static() if platform_motion is None else platform_motion(float(t))
                 for t in ts]
    inputs = np.column_stack([flatness_map.pack(f, p) for f, p in zip(flats, platforms)])
    packed = flatness_map.evaluate_packed(inputs)
    part = flatness_map.packed_part
    first: dict = {}

    def record(index: int, bound: str, value: float, limit: float) -> None:
        if bound not in first or index < first[bound][0]:
            first[bound] = (index, Violation(float(ts[index]), bound, float(value),
                                             float(limit)))

    regular = np.ones(len(ts), dtype=bool)
    for index, row in enumerate(packed):
        singular = flatness_map.first_singularity(row)
        if singular is not None:
            regular[index] = False
            record(index, f'singularity:{singular[0]}', singular[1],
                   SINGULARITY_THRESHOLDS[singular[0]])
    vehicle, link = params.vehicle, params.link
    thrust = part(packed, 'thrust')[:, 0]
    link_force = part(packed, 'link_force')[:, 0]
    length = part(packed, 'configuration')[:, 0]
    # R_R[2, 2] = z_R . z_W (last entry of the column-major R_R).
    tilt = np.arccos(np.clip(part(packed, 'rotation')[:, 8], -1.0, 1.0))
    rate = np.linalg.norm(part(packed, 'omega'), axis=1)
    checks = [
        ('thrust_min', thrust, thrust < vehicle.thrust_min_n, vehicle.thrust_min_n),
        ('thrust_max', thrust, thrust > vehicle.thrust_max_n, vehicle.thrust_max_n),
        ('link_force_min', link_force, link_force < link.force_min_n, link.force_min_n),
        ('link_force_max', link_force, link_force > link.force_max_n, link.force_max_n),
        ('link_length_min', length, length < link.length_min_m, link.length_min_m),
        ('link_length_max', length, length > link.length_max_m, link.length_max_m),
        ('tilt_max', tilt, tilt > vehicle.max_tilt_rad, vehicle.max_tilt_rad),
        ('body_rate_max', rate, rate > vehicle.max_body_rate_rad_s,
         vehicle.max_body_rate_rad_s),
    ]
    if params.actuator.mode == 'active':
        winch = np.abs(part(packed, 'winch')[:, 0])
        checks.append(('winch_force_max', winch, winch > params.actuator.max_force_n,
                       params.actuator.max_force_n))
    for bound, values, violated, limit in checks:
        hits = np.flatnonzero(violated & regular)
        if hits.size:
            record(int(hits[0]), bound, values[hits[0]], limit)
    margins = part(packed, 'margins')
    min_margins, min_times = {}, {}
    for column, cause in enumerate(flatness_map.margin_causes):
        values = margins[:, column]
        if np.any(np.isfinite(values)):
            index = int(np.nanargmin(values))
            min_margins[cause] = float(values[index])
            min_times[cause] = float(ts[index])
    violations = tuple(v for _, v in sorted(first.values(), key=lambda item: item[0]))
    return FeasibilityReport(feasible=not violations, violations=violations,
                             min_margins=min_margins, min_margin_times_s=min_times,
                             samples=len(ts))


def raise_if_infeasible(report: FeasibilityReport) -> None:
    """Raise :class:`~tethered_uav_ros.core.errors.InfeasibleReferenceError` if infeasible."""
    if not report.feasible:
        raise InfeasibleReferenceError(list(report.violations))
