"""The model (4.10)-(4.15) in CasADi ``SX``: one definition for symbolic and fast numeric use.

The controllers build their extended models and Lie derivatives from the expressions here
(docs/conventions_and_model.md, section 4); :class:`SymbolicModel` also compiles them into
``casadi.Function`` objects for numeric evaluation.

The model's constants (mass, gravity, winch inertia, passive force, inertia matrix, and the
disturbance terms: an external force on the vehicle and a thrust scale) enter either as
numbers (a :class:`~tethered_uav_ros.core.params.SystemParams`) or as symbols
(:meth:`ModelConstants.symbolic`): generated C code keeps them as inputs
(:data:`MODEL_CONSTANT_LAYOUT`, filled by :func:`model_constant_vector`), so one compiled
library serves every vehicle and a changed parameter never needs a new one.

Solving (4.10) in closed form: the columns of ``J_q`` are ``d``, ``l cos(delta) u_phi`` and
``l u_delta`` with ``(d, u_phi, u_delta)`` orthonormal, so projecting the first three rows on
that basis and adding the fourth gives, with::

    a       = -m abar_x - m g R_C^T e3 + k_T f_R R_C^T R_R e3 + R_C^T F_ext

(``k_T`` the thrust scale and ``F_ext`` an external force on the vehicle in ``F_W``, 1 and 0
in (4.10); the disturbance terms of the robust DFL, ``docs/robust_control.md``)::

    l''     = (d.a + taubar_W) / (m + Jbar_W)
    f_L     = d.a - m l''
    phi''   = u_phi.a   / (m l cos(delta))
    delta'' = u_delta.a / (m l)

the same solution as ``W^{-1}`` (4.11)-(4.12) (tested against it), with the singularities
``l = 0`` and ``cos(delta) = 0`` explicit. Fixed length: ``l'' = 0`` and ``f_L = d.a``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PLATFORM_VECTOR_LAYOUT, PLATFORM_VECTOR_SIZE

STATE_SIZE = 18   # q(3), q'(3), vec(R_R) column-major (9), omega_R (3)
INPUT_SIZE = 5    # f_R, tau_R (3), taubar_W
#: The model constants as a vector: ``m`` [kg], ``g`` [m/s^2], ``Jbar_W`` [kg], the passive
#: force ``taubar_W'`` [N], ``J_R`` [kg m^2] column-major (FLU), then the disturbance terms:
#: the external force on the vehicle ``F_ext`` [N] in ``F_W`` and the thrust scale ``k_T``
#: (produced thrust / modelled thrust) [-]; nominally zero and one.
MODEL_CONSTANT_LAYOUT = (('mass_kg', 1), ('gravity_m_s2', 1), ('jbar_kg', 1),
                         ('passive_force_n', 1), ('inertia_kg_m2', 9),
                         ('external_force_w_n', 3), ('thrust_scale', 1))
MODEL_CONSTANT_SIZE = sum(size for _, size in MODEL_CONSTANT_LAYOUT)


@dataclass(frozen=True, eq=False)
class ModelConstants:
    """The constants of (4.10)-(4.15) the expressions use: numbers or CasADi symbols.

    ``mode`` is the link actuator (``active``, ``passive``, ``fixed``): it selects the
    structure of the equations, so it is never a symbol. ``external_force_w`` (a 3-vector
    [N], ``F_W``) and ``thrust_scale`` are the disturbance terms of the module docstring.
    """

    mass_kg: object
    gravity_m_s2: object
    jbar_kg: object
    passive_force_n: object
    inertia: object
    mode: str
    external_force_w: object = None
    thrust_scale: object = 1.0

    @classmethod
    def of(cls, params: SystemParams) -> 'ModelConstants':
        """The numbers of ``params``."""
        return cls(params.vehicle.mass_kg, params.gravity_m_s2, params.actuator.jbar_kg,
                   params.actuator.passive_force_n, ca.DM(params.vehicle.inertia),
                   params.actuator.mode)

    @classmethod
    def from_vector(cls, vector, mode: str) -> 'ModelConstants':
        """The constants in a CasADi vector laid out as :data:`MODEL_CONSTANT_LAYOUT`."""
        return cls(vector[0], vector[1], vector[2], vector[3],
                   ca.reshape(vector[4:13], 3, 3), mode, vector[13:16], vector[16])

    @classmethod
    def symbolic(cls, mode: str) -> tuple['ModelConstants', ca.SX]:
        """Constants as symbols, and the vector of them (:data:`MODEL_CONSTANT_LAYOUT`)."""
        theta = ca.SX.sym('theta', MODEL_CONSTANT_SIZE)
        return cls.from_vector(theta, mode), theta


def model_constant_vector(params: SystemParams, external_force_w_n=(0.0, 0.0, 0.0),
                          thrust_scale: float = 1.0) -> np.ndarray:
    """The values of :meth:`ModelConstants.symbolic`'s vector for ``params``.

    The disturbance terms default to none (``F_ext = 0``, ``k_T = 1``).
    """
    return np.concatenate(([params.vehicle.mass_kg, params.gravity_m_s2,
                            params.actuator.jbar_kg, params.actuator.passive_force_n],
                           params.vehicle.inertia.reshape(-1, order='F'),
                           np.asarray(external_force_w_n, dtype=float).reshape(3),
                           [float(thrust_scale)]))


#: Slices of the disturbance terms in :data:`MODEL_CONSTANT_LAYOUT`.
EXTERNAL_FORCE_SLICE = slice(13, 16)
THRUST_SCALE_INDEX = 16


def _constants(params) -> ModelConstants:
    return params if isinstance(params, ModelConstants) else ModelConstants.of(params)


def hat(v):
    """``[v]x`` for a CasADi 3-vector."""
    return ca.vertcat(ca.horzcat(0, -v[2], v[1]), ca.horzcat(v[2], 0, -v[0]),
                      ca.horzcat(-v[1], v[0], 0))


def unpack_platform(platform):
    """Split the platform vector (:data:`PLATFORM_VECTOR_LAYOUT`) into named pieces."""
    pieces, offset = {}, 0
    for name, size in PLATFORM_VECTOR_LAYOUT:
        chunk = platform[offset:offset + size]
        pieces[name] = ca.reshape(chunk, 3, 3) if size == 9 else chunk
        offset += size
    return pieces


def pack_platform_vector(platform, out: np.ndarray) -> None:
    """Write ``platform.as_vector()`` (:data:`PLATFORM_VECTOR_LAYOUT`) into ``out``.

    The numeric counterpart of :func:`unpack_platform` for the inputs of generated kernels:
    one concatenation into the kernel's buffer, no temporary vector.
    """
    np.concatenate([platform.rotation_wc.T.reshape(-1) if size == 9 else getattr(platform, name)
                    for name, size in PLATFORM_VECTOR_LAYOUT], out=out)


def platform_vector_derivative(platform):
    """Time derivative of the platform vector (the known input chain ``X_C``).

    ``p_C' = R_C v_C``, ``R_C' = R_C Omega_C`` and each derivative chain shifted by one; the
    highest derivatives' rates are zero (Sect. 4.7.2: derivatives a source does not provide
    are taken as zero).
    """
    p = unpack_platform(platform)
    rotation_dot = p['rotation_wc'] @ hat(p['angular_velocity_c'])
    zero = ca.SX.zeros(3)
    return ca.vertcat(
        p['rotation_wc'] @ p['velocity_c'], ca.reshape(rotation_dot, 9, 1),
        p['velocity_c_dot'], p['angular_velocity_c_dot'],
        p['velocity_c_ddot'], p['angular_velocity_c_ddot'],
        p['velocity_c_dddot'], p['angular_velocity_c_dddot'],
        zero, zero)


def link_basis(q):
    """``(d, u_phi, u_delta)``: the orthonormal basis of the columns of ``J_q`` (4.8)."""
    phi, delta = q[1], q[2]
    d = ca.vertcat(ca.cos(delta) * ca.cos(phi), -ca.sin(delta), ca.cos(delta) * ca.sin(phi))
    u_phi = ca.vertcat(-ca.sin(phi), 0, ca.cos(phi))
    u_delta = ca.vertcat(-ca.sin(delta) * ca.cos(phi), -ca.cos(delta),
                         -ca.sin(delta) * ca.sin(phi))
    return d, u_phi, u_delta


def link_jacobian(q):
    """``J_q`` (4.8)."""
    d, u_phi, u_delta = link_basis(q)
    return ca.horzcat(d, q[0] * ca.cos(q[2]) * u_phi, q[0] * u_delta)


def acceleration_bias(q, q_dot, platform):
    """``abar_x`` of (4.7)."""
    p = unpack_platform(platform)
    d, _, _ = link_basis(q)
    r = q[0] * d
    omega = hat(p['angular_velocity_c'])
    jq_qdot = link_jacobian(q) @ q_dot
    jq_dot_qdot = ca.jtimes(jq_qdot, q, q_dot)
    return (omega @ (p['velocity_c'] + omega @ r + 2 * jq_qdot) + p['velocity_c_dot']
            + hat(p['angular_velocity_c_dot']) @ r + jq_dot_qdot)


def link_dynamics(q, q_dot, rotation_wr, thrust, winch_force, platform,
                  params: SystemParams | ModelConstants):
    """``(q'', f_L)`` of (4.11)-(4.12) in closed form (module docstring).

    ``winch_force`` is ``taubar_W`` (active); passive actuators use ``taubar_W'`` and the
    fixed-length case ignores it. ``params``: numbers or :class:`ModelConstants`.
    """
    constants = _constants(params)
    p = unpack_platform(platform)
    m = constants.mass_kg
    e3 = ca.DM([0, 0, 1])
    a = (-m * acceleration_bias(q, q_dot, platform)
         - m * constants.gravity_m_s2 * p['rotation_wc'].T @ e3
         + constants.thrust_scale * thrust * p['rotation_wc'].T @ rotation_wr @ e3)
    if constants.external_force_w is not None:
        a = a + p['rotation_wc'].T @ constants.external_force_w
    d, u_phi, u_delta = link_basis(q)
    d_a = ca.dot(d, a)
    phi_ddot = ca.dot(u_phi, a) / (m * q[0] * ca.cos(q[2]))
    delta_ddot = ca.dot(u_delta, a) / (m * q[0])
    mode = constants.mode
    if mode == 'fixed':
        return ca.vertcat(0, phi_ddot, delta_ddot), d_a
    if mode == 'passive':
        winch_force = constants.passive_force_n
    length_ddot = (d_a + winch_force) / (m + constants.jbar_kg)
    return ca.vertcat(length_ddot, phi_ddot, delta_ddot), d_a - m * length_ddot


def rigid_body_angular_acceleration(omega, torque, params: SystemParams | ModelConstants):
    """``omega_R'`` of (4.3) in FLU: ``J^{-1}(tau - omega x J omega)``."""
    inertia = _constants(params).inertia
    return ca.solve(inertia, torque - ca.cross(omega, inertia @ omega))


class SymbolicModel:
    """Symbols, expressions and compiled functions of the model (4.15).

    Vectors: state ``x`` (:data:`STATE_SIZE`), input ``u = (f_R, tau_R, taubar_W)``, platform
    ``p`` (:data:`PLATFORM_VECTOR_SIZE`). ``dynamics(x, u, p) -> (x', f_L)`` and
    ``link(x, u, p) -> (q'', f_L)`` are ``casadi.Function`` objects built once.
    """

    def __init__(self, params: SystemParams) -> None:
        self.params = params
        self.x = ca.SX.sym('x', STATE_SIZE)
        self.u = ca.SX.sym('u', INPUT_SIZE)
        self.p = ca.SX.sym('p', PLATFORM_VECTOR_SIZE)
        q, q_dot = self.x[0:3], self.x[3:6]
        rotation = ca.reshape(self.x[6:15], 3, 3)
        omega = self.x[15:18]
        self.q_ddot, self.f_l = link_dynamics(q, q_dot, rotation, self.u[0], self.u[4],
                                              self.p, params)
        omega_dot = rigid_body_angular_acceleration(omega, self.u[1:4], params)
        self.x_dot = ca.vertcat(q_dot, self.q_ddot, ca.reshape(rotation @ hat(omega), 9, 1),
                                omega_dot)
        self.dynamics = ca.Function('dynamics', [self.x, self.u, self.p],
                                    [self.x_dot, self.f_l], ['x', 'u', 'p'], ['x_dot', 'f_L'])
        self.link = ca.Function('link', [self.x, self.u, self.p], [self.q_ddot, self.f_l],
                                ['x', 'u', 'p'], ['q_ddot', 'f_L'])
