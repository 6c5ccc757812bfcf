"""Dynamic-feedback-linearizing tracking controllers DFL^a, DFL^b, DFL^c and fixed length.

Sect. 4.6: with the dynamic compensator of :mod:`tethered_uav_ros.control.extended_model`
the outputs obey ``[y_1^(r_1); ...] = b + E ubar`` (4.53), (4.67), (4.75); the control law

    ubar = E^{-1} (-b + v)                                                  (4.54), (4.70), (4.76)
    v_i  = y_i^d(r_i) + sum_k a_{i,k} (y_i^d(k) - y_i^(k)),  k = 0..r_i-1   (4.56)

turns each output into a chain of integrators with the error poles of :class:`PoleGains`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from tethered_uav_ros.control.base import (ActuatorLimits, Command, PoleGains, check_update,
                                           clamp_rate_norm, level_hold,
                                           singularity_hold_thrust_n)
from tethered_uav_ros.control.extended_model import (MARGIN_NAMES, OUTPUT_SETS,
                                                     REQUIRED_ACTUATOR_MODE, ROTATION_MODELS,
                                                     ExtendedModel, parametric_model)
from tethered_uav_ros.core.codegen import CodegenSettings, Kernel, KernelBacked, VectorLayout
from tethered_uav_ros.core.frames import E3, link_direction
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PLATFORM_VECTOR_SIZE, PlatformState
from tethered_uav_ros.core.symbolic import (EXTERNAL_FORCE_SLICE, MODEL_CONSTANT_LAYOUT,
                                            MODEL_CONSTANT_SIZE,
                                            STATE_SIZE, THRUST_SCALE_INDEX, ModelConstants,
                                            pack_platform_vector)

if TYPE_CHECKING:
    from tethered_uav_ros.core.flatness import FlatOutputs

_Q_INDEX = {'link_length': 0, 'elevation': 1, 'azimuth': 2}
#: Bounds of a fed-forward thrust scale (produced / modelled thrust).
MIN_THRUST_SCALE, MAX_THRUST_SCALE = 0.5, 2.0
#: Largest thrust lag [s] the command may lead (:attr:`DflController.thrust_lag_s`).
MAX_THRUST_LAG_S = 0.2
_UNBOUNDED = (-math.inf, math.inf)
#: Indices of ``mass_kg`` and ``jbar_kg`` in :data:`~tethered_uav_ros.core.symbolic.
#: MODEL_CONSTANT_LAYOUT`.
_CONSTANT_NAMES = [name for name, _ in MODEL_CONSTANT_LAYOUT]
_MASS_INDEX, _JBAR_INDEX = (sum(size for _, size in MODEL_CONSTANT_LAYOUT[
    :_CONSTANT_NAMES.index(name)]) for name in ('mass_kg', 'jbar_kg'))
_JET_FIELDS = {'link_force': 'force', 'thrust_angle': 'thrust_angle', 'yaw': 'yaw'}


@dataclass(frozen=True)
class DflLimits(ActuatorLimits):
    """Actuator bounds and singularity guards of :class:`DflController`.

    Attributes:
        thrust_min_n, thrust_max_n, torque_max_nm, body_rate_max_rad_s: the bounds of
            :class:`~tethered_uav_ros.control.base.ActuatorLimits` (the thrust clamp of the
            compensator, the torque model's bound, the body-rate command's norm).
        winch_force_max_n: bound of ``|taubar_W|`` [N] (active actuator).
        min_link_length_m: guard on ``l`` [m] (``l = 0`` singular).
        min_cos_azimuth: guard on ``|cos(delta)|`` (``delta = +-pi/2`` singular).
        min_thrust_n: guard on ``f_R`` [N] (``f_R = 0`` singular).
        min_yaw_margin: guard on ``cos(pitch)`` (ZYX yaw singular at pitch ``+-pi/2``).
        min_link_horizontal: guard on ``|d_h|`` (y^b: vertical link, ``P_L`` undefined).
        min_thrust_in_link_plane: guard on ``|P_L t|`` (y^b: ``z_R`` normal to ``P_L``).
        min_thrust_link_angle: guard on ``|sin angle(P_L t, P_L d_W)|`` (y^b, (4.68)).
        max_condition_number: guard on ``cond(E)`` (nominally 1e3..1e4 in SI units).
        hold_attitude_gain_1_s: levelling rate per rad of attitude error in the hold [1/s].
        hold_rate_gain_1_s: rate-tracking gain of the hold's torque [1/s].
        max_integral_q: bound of the integral of the ``l``, ``phi``, ``delta`` errors
            [m s, rad s] (integral action, :class:`~tethered_uav_ros.control.base.PoleGains`).
        max_integral_force_n_s: bound of the integral of the ``f_L`` error [N s].
        max_integral_angle_rad_s: bound of the integral of the ``theta_A`` and yaw errors
            [rad s].
    """

    winch_force_max_n: float = 100.0
    min_link_length_m: float = 0.1
    min_cos_azimuth: float = 0.1
    min_thrust_n: float = 0.5
    min_yaw_margin: float = 0.1
    min_link_horizontal: float = 0.05
    min_thrust_in_link_plane: float = 0.05
    min_thrust_link_angle: float = 0.02
    max_condition_number: float = 1.0e7
    hold_attitude_gain_1_s: float = 2.0
    hold_rate_gain_1_s: float = 20.0
    max_integral_q: float = 1.0
    max_integral_force_n_s: float = 10.0
    max_integral_angle_rad_s: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.max_condition_number <= 1.0:
            raise ValueError(f'DflLimits.max_condition_number={self.max_condition_number}: '
                             'must be > 1')

    def integral_bound(self, output_name: str) -> float:
        """The bound of the integral of ``output_name``'s error (its unit times s)."""
        if output_name == 'link_force':
            return self.max_integral_force_n_s
        if output_name in ('thrust_angle', 'yaw'):
            return self.max_integral_angle_rad_s
        return self.max_integral_q

    def guard(self, margin_name: str) -> float:
        """The threshold of an :data:`~.extended_model.MARGIN_NAMES` entry."""
        return {'link_length': self.min_link_length_m, 'cos_azimuth': self.min_cos_azimuth,
                'thrust': self.min_thrust_n, 'yaw_margin': self.min_yaw_margin,
                'link_horizontal': self.min_link_horizontal,
                'thrust_in_link_plane': self.min_thrust_in_link_plane,
                'thrust_link_angle': self.min_thrust_link_angle}[margin_name]


#: Scalars of :class:`DflLimits` the generated law reads (in this order of the ``limits``
#: input); the guards of the margins follow in :data:`~.extended_model.MARGIN_NAMES` order.
_LIMIT_NAMES = ('thrust_min_n', 'thrust_max_n', 'torque_max_nm', 'body_rate_max_rad_s',
                'winch_force_max_n', 'max_condition_number')
#: Sweeps of the one-sided Jacobi iteration for the singular values of ``E`` (4x4 or 5x5):
#: cyclic Jacobi converges quadratically, and 5 sweeps already reach the accuracy of LAPACK's
#: SVD for ``cond(E) < 1e8`` on random matrices; 6 leave a margin (tested).
JACOBI_SWEEPS = 6


_NUMERIC = SimpleNamespace(both=lambda a, b: a and b, either=lambda a, b: a or b,
                           negate=lambda a: not a, select=lambda c, a, b: a if c else b,
                           lower=min, upper=max)
_SYMBOLIC = SimpleNamespace(both=ca.logic_and, either=ca.logic_or, negate=ca.logic_not,
                            select=ca.if_else, lower=ca.fmin, upper=ca.fmax)


def _clamped_polynomial(value, rate, accel, dt, low, high):
    """One period of the double integrator ``value'' = accel`` with a clamp and anti-windup.

    At a bound with the rate pointing outwards, the rate is zeroed and the acceleration is
    kept only if it points inwards (integration stops in the saturating direction); a
    polynomial leaving the bound during the period ends on the bound with zero rate.
    Returns ``(rate_used, accel_used, value_end, rate_end, saturated)``. One definition for
    plain floats (``saturated`` a bool) and CasADi expressions (the generated law of
    :func:`dfl_law`, ``saturated`` 0 or 1).
    """
    op = _SYMBOLIC if any(isinstance(v, ca.SX) for v in (value, rate, accel, dt, low, high)) \
        else _NUMERIC
    at_high = op.both(value >= high, rate >= 0.0)
    at_low = op.both(op.negate(at_high), op.both(value <= low, rate <= 0.0))
    saturated = op.select(at_high, op.either(rate > 0.0, accel > 0.0),
                          op.select(at_low, op.either(rate < 0.0, accel < 0.0), False))
    rate = op.select(op.either(at_high, at_low), 0.0, rate)
    accel = op.select(at_high, op.lower(accel, 0.0),
                      op.select(at_low, op.upper(accel, 0.0), accel))
    end = value + rate * dt + 0.5 * accel * dt * dt
    end_rate = rate + accel * dt
    above = end > high
    below = op.both(op.negate(above), end < low)
    outside = op.either(above, below)
    end = op.select(above, high, op.select(below, low, end))
    end_rate = op.select(outside, 0.0, end_rate)
    return rate, accel, end, end_rate, op.either(saturated, outside)


def _wrap_angle(angle):
    """:func:`~tethered_uav_ros.core.frames.wrap_angle` in CasADi: ``(-pi, pi]``.

    numpy's floor modulo: C ``fmod`` plus the divisor for negative remainders.
    """
    remainder = ca.fmod(angle + np.pi, 2.0 * np.pi)
    wrapped = ca.if_else(remainder < 0.0, remainder + 2.0 * np.pi, remainder) - np.pi
    return ca.if_else(wrapped == -np.pi, np.pi, wrapped)


def singular_values(matrix, sweeps: int = JACOBI_SWEEPS) -> list:
    """Singular values of a square CasADi matrix by the one-sided (Hestenes) Jacobi method.

    Each rotation of the column pair ``(a_i, a_j)`` with ``alpha = |a_i|^2``,
    ``beta = |a_j|^2``, ``gamma = a_i . a_j`` makes them orthogonal
    (``zeta = (beta - alpha) / (2 gamma)``, ``t = sign(zeta) / (|zeta| + sqrt(1 + zeta^2))``);
    after the sweeps the column norms are the singular values. A fixed sweep count keeps it
    a plain expression graph for the generated code.
    """
    columns = [matrix[:, j] for j in range(matrix.size2())]
    for _ in range(sweeps):
        for i in range(len(columns) - 1):
            for j in range(i + 1, len(columns)):
                a, b = columns[i], columns[j]
                alpha, beta, gamma = ca.dot(a, a), ca.dot(b, b), ca.dot(a, b)
                zeta = (beta - alpha) / (2.0 * gamma)
                t = ca.if_else(zeta >= 0.0, 1.0, -1.0) / (ca.fabs(zeta)
                                                          + ca.sqrt(1.0 + zeta * zeta))
                t = ca.if_else(gamma == 0.0, 0.0, t)
                c = 1.0 / ca.sqrt(1.0 + t * t)
                s = c * t
                columns[i], columns[j] = c * a - s * b, s * a + c * b
    return [ca.norm_2(column) for column in columns]


def _all_finite(vector):
    """1 when every entry of a CasADi vector is finite, else 0.

    ``|x| <= DBL_MAX`` is false for infinities and NaN.
    """
    return ca.mmin(ca.fabs(vector) <= np.finfo(float).max)


def _clamp_norm(vector, bound):
    norm = ca.norm_2(vector)
    clamped = norm > bound
    return vector * ca.if_else(clamped, bound / norm, 1.0), clamped


@dataclass(frozen=True, eq=False)
class DflLaw:
    """The whole control step of :class:`DflController` as one ``casadi.Function``.

    ``function(x) -> y`` with ``x`` and ``y`` laid out by :attr:`inputs` and :attr:`outputs`
    (:class:`~tethered_uav_ros.core.codegen.VectorLayout`). Inputs: the extended state
    ``s``, the platform vector, the model constants and ``K_w`` (so one library serves every
    vehicle), the reference jets (output by output, ``y_d .. y_d^(r)``), the gain
    coefficients ``a_{i,k}`` (output by output, ``k = 0..r-1``), ``virtual_input_offset``
    (added to ``v`` of (4.56): integral action or a disturbance estimate enter there),
    ``angular_acceleration_offset`` (an estimated residual ``rho_w`` of ``omega_R'``, cancelled
    in the rotational input: ``tau_R - J rho_w`` or ``omega_cmd - K_w^-1 rho_w``), the
    limits (:data:`_LIMIT_NAMES`) and guards, ``dt``, the previous ``ubar`` and whether there
    is one. Gains, limits and offsets are inputs, so changing them never regenerates code.
    Outputs: whether the extended model's values and all values are finite (1 / 0), the
    singularity margin, ``cond(E)``, the extended model's packed ``[b; vec E; xi; margins]``,
    ``ubar``, the thrust's rate, acceleration and saturation, the body rates, the torque,
    the rotational saturation, the winch force's rate, acceleration and saturation (zeros
    without an active winch) and the compensator at the period's end.
    """

    output: str
    rotation_model: str
    function: ca.Function
    inputs: VectorLayout
    outputs: VectorLayout


@functools.lru_cache(maxsize=None)
def dfl_law(output: str, rotation_model: str) -> DflLaw:
    """Build the law (4.54)-(4.56) with its guards and clamps, once per process.

    One output set and rotation model; the guards and clamps are those of the class
    docstring of :class:`DflController`.
    """
    model = parametric_model(output, rotation_model)
    names, degrees = model.output_names, model.relative_degrees
    n, nc = len(names), model.compensator_size
    active = nc == 4
    margin_names = MARGIN_NAMES[output]
    inputs = VectorLayout((
        ('state', STATE_SIZE + nc), ('platform', PLATFORM_VECTOR_SIZE),
        ('model', MODEL_CONSTANT_SIZE), ('rate_loop_bandwidth', 3), ('rate_loop_inverse', 1),
        ('reference', sum(r + 1 for r in degrees)), ('gains', sum(degrees)),
        ('base_gains', sum(degrees)), ('integral_gains', n), ('integral_limit', n),
        ('virtual_input_offset', n), ('angular_acceleration_offset', 3),
        ('limits', len(_LIMIT_NAMES)),
        ('guards', len(margin_names)), ('integral', n), ('integral_reset', 1),
        ('dt', 1), ('previous_ubar', n), ('has_previous', 1)))
    x = ca.SX.sym('x', inputs.size)
    part = inputs.split(x)
    s, theta, k_w = part['state'], part['model'], part['rate_loop_bandwidth']
    limits = dict(zip(_LIMIT_NAMES, ca.vertsplit(part['limits'])))
    dt = part['dt']
    packed = model.packed_function(s, part['platform'], theta, k_w)
    layout = model.layout
    b = packed[layout.b]
    e_matrix = ca.reshape(packed[layout.e], n, n)
    margin = ca.mmin(packed[layout.margins] / part['guards'])
    values = singular_values(e_matrix)
    smallest, largest = ca.mmin(ca.vertcat(*values)), ca.mmax(ca.vertcat(*values))
    # A singular E (smallest singular value 0, or not a number) has cond(E) = inf.
    condition = ca.if_else(smallest > 0.0, largest / smallest, np.inf)
    margin = ca.fmin(margin, limits['max_condition_number'] / condition)

    v, reference, gains, base_gains = [], part['reference'], part['gains'], part['base_gains']
    integral_gains, integral_limit = part['integral_gains'], part['integral_limit']
    integral_used, output_errors = [], []
    ref_at = gain_at = 0
    for i, (name, degree) in enumerate(zip(names, degrees)):
        jet = reference[ref_at:ref_at + degree + 1]
        error = jet[0:degree] - packed[layout.xi[i]]
        if name == 'yaw':
            error = ca.vertcat(_wrap_angle(error[0]), error[1:])
        feedback = ca.dot(gains[gain_at:gain_at + degree], error)
        # Bumpless engage: the integrator starts where the first v equals that of the law
        # without integral action (the base gains); clamped like the integrator itself.
        c0 = integral_gains[i]
        start = ca.if_else(c0 > 0.0, (ca.dot(base_gains[gain_at:gain_at + degree], error)
                                      - feedback) / c0, 0.0)
        used = ca.if_else(part['integral_reset'] > 0.5, start, part['integral'][i])
        used = ca.fmin(ca.fmax(used, -integral_limit[i]), integral_limit[i])
        integral_used.append(used)
        # The error at mid-period (trapezoidal integration over the period).
        output_errors.append(error[0] + 0.5 * part['dt'] * error[1])
        v.append(jet[degree] + feedback + c0 * used)
        ref_at, gain_at = ref_at + degree + 1, gain_at + degree
    ubar = ca.solve(e_matrix, ca.vertcat(*v) + part['virtual_input_offset'] - b)
    applied = ca.if_else(part['has_previous'] > 0.5, 1.5 * ubar - 0.5 * part['previous_ubar'],
                         ubar)

    omega, comp = s[15:18], s[STATE_SIZE:]
    inertia = ModelConstants.from_vector(theta, REQUIRED_ACTUATOR_MODE[output]).inertia
    gyroscopic = ca.cross(omega, inertia @ omega)
    w = applied[1:4]
    # An estimated angular-acceleration residual rho_w (omega_R' = model + rho_w, robust DFL)
    # is cancelled in the rotational input: tau - J rho_w, or omega_cmd - K_w^-1 rho_w.
    rho_w = part['angular_acceleration_offset']
    if rotation_model == 'torque':
        w = w - inertia @ rho_w
        torque = ca.fmin(ca.fmax(w, -limits['torque_max_nm']), limits['torque_max_nm'])
        torque_clamped = ca.logic_or(ca.logic_or(torque[0] != w[0], torque[1] != w[1]),
                                     torque[2] != w[2])
        # The rate the angular acceleration reaches: by the period's end, or, through a
        # first-order rate loop of bandwidth K_w, omega + K_w^-1 omega'* (its inverse).
        horizon = ca.if_else(part['rate_loop_inverse'] > 0.5, 1.0 / k_w, dt * ca.DM.ones(3))
        rates, rate_clamped = _clamp_norm(
            omega + ca.solve(inertia, torque - gyroscopic) * horizon,
            limits['body_rate_max_rad_s'])
        rotation_saturated = ca.logic_or(torque_clamped, rate_clamped)
    else:
        rates, rotation_saturated = _clamp_norm(w - rho_w / k_w, limits['body_rate_max_rad_s'])
        torque = inertia @ (k_w * (rates - omega)) + gyroscopic
    thrust_rate, thrust_accel, thrust_end, thrust_end_rate, thrust_saturated = \
        _clamped_polynomial(comp[0], comp[1], applied[0], dt, limits['thrust_min_n'],
                            limits['thrust_max_n'])
    compensator = [thrust_end, thrust_end_rate]
    winch = [ca.SX(0.0)] * 3
    if active:
        bound = limits['winch_force_max_n']
        winch_rate, winch_accel, winch_end, winch_end_rate, winch_saturated = \
            _clamped_polynomial(comp[2], comp[3], applied[4], dt, -bound, bound)
        winch = [winch_rate, winch_accel, winch_saturated]
        compensator += [winch_end, winch_end_rate]
    # Anti-windup: the integrators stop while any bound (thrust, winch force, torque or rate)
    # acts, and stay within their limits.
    any_saturated = ca.logic_or(ca.logic_or(thrust_saturated, rotation_saturated), winch[2])
    integral_end = [ca.if_else(any_saturated, used, ca.fmin(ca.fmax(
        used + error * dt, -limit), limit)) for used, error, limit in
        zip(integral_used, output_errors, ca.vertsplit(integral_limit))]
    results = ca.vertcat(ubar, thrust_rate, thrust_accel, thrust_saturated, rates, torque,
                         rotation_saturated, *winch, *compensator, *integral_end)
    outputs = VectorLayout((
        ('model_finite', 1), ('finite', 1), ('margin', 1), ('condition_number', 1),
        ('packed', layout.size), ('ubar', n), ('thrust_rate', 1), ('thrust_accel', 1),
        ('thrust_saturated', 1), ('body_rates', 3), ('torque', 3), ('rotation_saturated', 1),
        ('winch_rate', 1), ('winch_accel', 1), ('winch_saturated', 1), ('compensator', nc),
        ('integral', n)))
    y = ca.vertcat(_all_finite(packed), _all_finite(ca.vertcat(packed, margin, results)),
                   margin, condition, packed, results)
    function = ca.Function(f'dfl_law_{output}_{rotation_model}', [x],
                           [ca.densify(ca.cse(y))], ['x'], ['y'])
    return DflLaw(output, rotation_model, function, inputs, outputs)


def prebuild_kernels(settings: CodegenSettings | None = None) -> list:
    """The kernels of every output set and rotation model.

    ``python -m tethered_uav_ros.core.codegen`` builds them into the cache.
    """
    return [Kernel(dfl_law(output, rotation).function, settings)
            for output in OUTPUT_SETS for rotation in ROTATION_MODELS]


class DflController(KernelBacked):
    """DFL tracking controller for ``y^a``, ``y^b``, ``y^c`` or the fixed-length output.

    Outputs (``output``): ``'a'`` ``(l, phi, delta, f_L, psi)`` (active actuator, (4.54)),
    ``'b'`` ``(l, phi, delta, theta_A, psi)`` (active, (4.70)), ``'c'`` ``(l, phi, delta, psi)``
    (passive, (4.76)), ``'fixed'`` ``(phi, delta, f_L, psi)`` (fixed length).

    Compensator: ``(f_R, f_R', taubar_W, taubar_W')`` (``a``, ``b``) or ``(f_R, f_R')``; each
    period it is integrated exactly over ``dt`` (``f_R(t + s) = f_R + f_R' s + f_R'' s^2/2``),
    which is what :meth:`Command.inputs_profile` reproduces. The thrust is clamped to
    ``[thrust_min, thrust_max]`` and the winch force to ``+-winch_force_max`` with
    anti-windup (:func:`_clamped_polynomial`); status ``'saturated'``.

    :meth:`engage` (thrust continuity): ``f_R`` is the thrust commanded until now when
    ``thrust_n`` is given, else the quasi-static thrust along the current ``z_R``,
    ``f_R = z_R . (m (g e3 + p_C'') + f_L_hat d_W)`` with ``f_L_hat`` the link-force
    estimate (0 if unknown), clamped to the thrust bounds; ``f_R' = 0``. An active winch starts
    at ``taubar_W = -f_L_hat`` (no link acceleration, (4.6)) with ``taubar_W' = 0``.

    Sampling: ``ubar`` is held over each period, but the law (4.54) is continuous-time; a
    plain hold leaves a steady error of order ``dt/2`` times the rate of ``ubar`` on the
    relative-degree-2 outputs (measured at 1 kHz: 1.7e-5 N on ``f_L``, a yaw drift of 3e-7
    rad). The applied input is therefore the value extrapolated to mid-period,
    ``1.5 ubar_k - 0.5 ubar_{k-1}`` (``ubar_k`` alone on the first step after
    :meth:`engage`), which makes the sampling error O(dt^2) (floor about 1e-8).

    Rotational input (``rotation_model``): ``'torque'`` (rigid body (4.3), ``w = tau_R``,
    clamped per axis to ``torque_max``); the body-rate command is the rate the DFL's angular
    acceleration reaches by the end of the period, ``omega_cmd = omega_R + omega_R'* dt``
    with ``omega_R'* = J^{-1}(tau_R - omega_R x J omega_R)``. ``'rate'`` (first-order rate
    loop ``omega_R' = K_w (omega_cmd - omega_R)``): ``w`` IS ``omega_cmd``, what PX4 takes;
    the reported torque is the one that loop would apply at the period start,
    ``J K_w (omega_cmd - omega_R) + omega_R x J omega_R``. The rate command's norm is clamped
    to ``body_rate_max``.

    Singularity guard (Table 4.4): before every step the monitored quantities ``l``,
    ``|cos delta|``, ``f_R``, ``cos(pitch)`` and, for ``y^b``, ``|d_h|``, ``|P_L t|`` and
    ``|sin angle(P_L t, P_L d_W)|`` are compared with their guards in :class:`DflLimits`,
    and ``cond(E)`` with ``max_condition_number``; ``singularity_margin`` is the smallest
    ratio quantity / guard (``max_condition_number / cond(E)`` for the matrix). When it drops
    below 1, or any value of the step (extended model, reference, ``ubar``) is not finite,
    the controller enters ``'singularity_hold'`` and stays there until :meth:`engage` is
    called again: it holds the last good thrust and winch force (their rates and
    accelerations zero) and levels the vehicle at its current yaw, with body rates
    ``omega_cmd = k_att e_R`` (``e_R`` of (4.39) towards the level attitude, clamped) and
    torque ``J k_rate (omega_cmd - omega_R) + omega_R x J omega_R`` (clamped; a component
    that overflows, e.g. from body rates of 1e200 rad/s, is 0). Every returned number is
    finite and no state makes :meth:`update` raise. ``cond(E)`` is the ratio of the extreme
    singular values (one-sided Jacobi, :func:`singular_values`); :attr:`condition_number`
    keeps the last one.

    Evaluation: the whole step above is one generated function (:func:`dfl_law`) run by a
    :class:`~tethered_uav_ros.core.codegen.Kernel` on preallocated buffers; :attr:`backend`
    is ``'compiled'`` (C code built once into the cache) or ``'interpreted'`` (CasADi's
    virtual machine, when no compiler is available, ``codegen`` disables it, or the build
    fails), :attr:`backend_reason` says why. The numbers a user may tune are inputs of that
    function, not constants of the code: assigning :attr:`gains`, :attr:`limits` or
    :attr:`virtual_input_offset` (a term added to ``v`` of (4.56), zero by default) takes
    effect at the next step without new code; the model parameters are inputs too (one
    library per output set and rotation model serves every vehicle). :meth:`update` takes
    the reference as :class:`~tethered_uav_ros.core.flatness.FlatOutputs`,
    :meth:`update_from_trajectory` reads the jets of a trajectory object directly.
    """

    def __init__(self, params: SystemParams, output: str = 'a', gains: PoleGains | None = None,
                 rotation_model: str = 'torque', rate_loop_bandwidth_rad_s=None,
                 limits: DflLimits | None = None, *,
                 codegen: CodegenSettings | None = None) -> None:
        self.params = params
        self.model = ExtendedModel(params, output, rotation_model, rate_loop_bandwidth_rad_s)
        self.output = output
        self.rotation_model = rotation_model
        self.output_names = self.model.output_names
        self._degrees = self.model.relative_degrees
        self._inertia = params.vehicle.inertia
        self._active = self.model.compensator_size == 4
        law = dfl_law(output, rotation_model)
        self._kernel = Kernel(law.function, codegen)
        self._x = law.inputs.split(self._kernel.input)
        self._out = law.outputs.slices()
        self._index = {name: piece.start for name, piece in self._out.items()}
        state = self._x['state']
        # A column-major 3x3 view of the state's vec(R_R): one copy per step fills it.
        self._x_rotation = state[6:15].reshape(3, 3, order='F')
        self._x['model'][:] = self.model.model_constants
        self._x['rate_loop_bandwidth'][:] = self.model.bandwidth_vector
        if rotation_model == 'torque' and rate_loop_bandwidth_rad_s is not None:
            # Rates through a first-order rate loop: the inverse of that loop (dfl_law).
            self._x['rate_loop_bandwidth'][:] = ExtendedModel(
                params, output, 'rate', rate_loop_bandwidth_rad_s).bandwidth_vector
            self._x['rate_loop_inverse'][:] = 1.0
        self._integral = [0.0] * len(self.output_names)
        self._integral_reset = 1.0
        self.gains = gains if gains is not None else PoleGains.uniform(self.output_names)
        self.limits = limits if limits is not None else DflLimits.from_params(params)
        self.virtual_input_offset = np.zeros(len(self.output_names))
        self._thrust_lag_s = 0.0
        self._reference_plan, start = [], 0
        for name, degree in zip(self.output_names, self._degrees):
            self._reference_plan.append((name, degree, slice(start, start + degree + 1)))
            start += degree + 1
        # The q outputs of every output set come first, consecutive columns of FlatOutputs.q
        # with all 5 rows: one strided copy fills them.
        q_names = [name for name in self.output_names if name in _Q_INDEX]
        first = _Q_INDEX[q_names[0]]
        self._q_columns = slice(first, first + len(q_names))
        self._q_view = self._x['reference'][:5 * len(q_names)].reshape(len(q_names), 5)
        self._jet_plan = [(name, degree, piece) for name, degree, piece in self._reference_plan
                          if name not in _Q_INDEX]
        # The integrator, its reset flag, dt, the previous ubar and its flag are consecutive
        # inputs: one copy per step.
        self._x_tail = self._kernel.input[law.inputs.slices()['integral'].start:]
        self._previous_ubar = [0.0] * len(self.output_names)
        self._has_previous = 0.0
        self._trajectory_plans: dict = {}
        self._platform: PlatformState | None = None
        self._compensator = [0.0] * self.model.compensator_size
        self._engaged = False
        self._hold = False
        self._margin = 0.0
        #: ``cond(E)`` of the last tracking step (``nan`` before the first).
        self.condition_number = math.nan

    @property
    def gains(self) -> PoleGains:
        """The error poles; assigning new ones takes effect at the next step."""
        return self._gains

    @gains.setter
    def gains(self, gains: PoleGains) -> None:
        if not isinstance(gains, PoleGains):
            raise ValueError(f'gains={gains!r}: must be a PoleGains')
        missing = [name for name in self.output_names if name not in gains.poles]
        if missing:
            raise ValueError(f'gains={gains.poles!r}: no poles for outputs {missing}')
        base = [gains.coefficients(name) for name in self.output_names]
        integral = [gains.integral_coefficients(name) for name in self.output_names]
        self._x['base_gains'][:] = np.concatenate(base)
        self._x['gains'][:] = np.concatenate([a if c is None else c[1:]
                                              for a, c in zip(base, integral)])
        self._x['integral_gains'][:] = [0.0 if c is None else c[0] for c in integral]
        self._gains = gains

    @property
    def limits(self) -> DflLimits:
        """The bounds and guards; assigning new ones takes effect at the next step."""
        return self._limits

    @limits.setter
    def limits(self, limits: DflLimits) -> None:
        if not isinstance(limits, DflLimits):
            raise ValueError(f'limits={limits!r}: must be a DflLimits')
        self._x['limits'][:] = [getattr(limits, name) for name in _LIMIT_NAMES]
        self._x['guards'][:] = [limits.guard(name) for name in self.model.margin_names]
        self._x['integral_limit'][:] = [limits.integral_bound(name)
                                        for name in self.output_names]
        self._thrust_bounds = (limits.thrust_min_n, limits.thrust_max_n)
        self._winch_bounds = (-limits.winch_force_max_n, limits.winch_force_max_n)
        self._limits = limits

    @property
    def virtual_input_offset(self) -> np.ndarray:
        """Term added to ``v`` of (4.56), one per output (zero unless set)."""
        return self._x['virtual_input_offset'].copy()

    @virtual_input_offset.setter
    def virtual_input_offset(self, offset) -> None:
        values = np.asarray(offset, dtype=float).reshape(-1)
        if values.shape != (len(self.output_names),) or not np.all(np.isfinite(values)):
            raise ValueError(f'virtual_input_offset={offset!r}: must be '
                             f'{len(self.output_names)} finite values (one per output '
                             f'{self.output_names})')
        self._x['virtual_input_offset'][:] = values

    @property
    def angular_acceleration_offset(self) -> np.ndarray:
        """``rho_w`` [rad/s^2, FLU] cancelled in the rotational input (zero unless set).

        The residual of ``omega_R'`` against the model, ``omega_R' = omega_R'_model + rho_w``
        (an inertia error, a torque disturbance): the torque model commands ``tau_R - J rho_w``
        (and the rates from it), the rate model ``omega_cmd - K_w^-1 rho_w``.
        """
        return self._x['angular_acceleration_offset'].copy()

    @angular_acceleration_offset.setter
    def angular_acceleration_offset(self, offset) -> None:
        values = np.asarray(offset, dtype=float).reshape(-1)
        if values.shape != (3,) or not np.all(np.isfinite(values)):
            raise ValueError(f'angular_acceleration_offset={offset!r}: must be 3 finite '
                             'values [rad/s^2] (FLU)')
        self._x['angular_acceleration_offset'][:] = values

    @property
    def integral(self) -> np.ndarray:
        """The integrals of the output errors, one per output (zero without integral action).

        Bumpless engage: the first step after :meth:`engage` sets them so that its ``v``
        equals that of the law without integral action (``PoleGains.coefficients``).
        """
        return np.array(self._integral)

    def set_disturbance_estimate(self, external_force_w_n=(0.0, 0.0, 0.0),
                                 thrust_scale: float = 1.0) -> None:
        """Feed forward an estimated disturbance from the next step on (robust DFL).

        ``external_force_w_n``: the force on the vehicle [N] in ``F_W`` besides thrust,
        gravity and the link; ``thrust_scale``: produced / modelled thrust. Both enter the
        model of the generated law (:data:`~tethered_uav_ros.core.symbolic.
        MODEL_CONSTANT_LAYOUT`), so ``b``, ``E`` and the output derivatives are those of
        the disturbed model: a constant disturbance estimated exactly is cancelled exactly.
        """
        force = np.asarray(external_force_w_n, dtype=float).reshape(-1)
        scale = float(thrust_scale)
        if force.shape != (3,) or not np.all(np.isfinite(force)):
            raise ValueError(f'external_force_w_n={external_force_w_n!r}: must be 3 finite '
                             'values [N] (F_W)')
        if not (math.isfinite(scale) and MIN_THRUST_SCALE <= scale <= MAX_THRUST_SCALE):
            raise ValueError(f'thrust_scale={thrust_scale!r}: must be in '
                             f'[{MIN_THRUST_SCALE}, {MAX_THRUST_SCALE}]')
        model = self._x['model']
        model[EXTERNAL_FORCE_SLICE] = force
        model[THRUST_SCALE_INDEX] = scale

    @property
    def disturbance_estimate(self) -> tuple[np.ndarray, float]:
        """``(external_force_w_n, thrust_scale)`` fed forward now."""
        model = self._x['model']
        return model[EXTERNAL_FORCE_SLICE].copy(), float(model[THRUST_SCALE_INDEX])

    @property
    def inertias(self) -> tuple[float, float]:
        """``(m [kg], Jbar_W [kg])`` of the law's model (the parameters' values unless set)."""
        model = self._x['model']
        return float(model[_MASS_INDEX]), float(model[_JBAR_INDEX])

    def set_inertias(self, mass_kg: float, jbar_kg: float) -> None:
        """Fly with the mass and ``Jbar_W`` (4.6) given from the next step on (robust DFL).

        Estimates of them enter ``b``, ``E`` and the output derivatives like the disturbance
        estimate (:meth:`set_disturbance_estimate`).
        """
        mass, jbar = float(mass_kg), float(jbar_kg)
        if not (math.isfinite(mass) and mass > 0.0):
            raise ValueError(f'mass_kg={mass_kg!r}: must be finite and > 0')
        if not (math.isfinite(jbar) and jbar >= 0.0):
            raise ValueError(f'jbar_kg={jbar_kg!r}: must be finite and >= 0')
        model = self._x['model']
        model[_MASS_INDEX], model[_JBAR_INDEX] = mass, jbar

    def reference_derivative(self, name: str, order: int) -> float:
        """Derivative ``order`` of output ``name``'s reference at the last step (0 before)."""
        for channel, degree, piece in self._reference_plan:
            if channel == name:
                if not 0 <= order <= degree:
                    raise ValueError(f'reference_derivative({name!r}, {order}): order must '
                                     f'be in [0, {degree}]')
                return float(self._x['reference'][piece.start + order])
        raise ValueError(f'reference_derivative: no output {name!r} (outputs '
                         f'{self.output_names})')

    @property
    def thrust_lag_s(self) -> float:
        """Time constant [s] of the rotors' first-order thrust lag the command leads.

        With ``T > 0`` the commanded thrust is ``f_R + T f_R'`` (rate ``f_R' + T f_R''``):
        through ``T f' + f = f_cmd`` the rotors then produce the compensator's ``f_R``
        exactly (the compensator's polynomial is the lag's output). 0: no lead.
        """
        return self._thrust_lag_s

    @thrust_lag_s.setter
    def thrust_lag_s(self, value: float) -> None:
        value = float(value)
        if not (math.isfinite(value) and 0.0 <= value <= MAX_THRUST_LAG_S):
            raise ValueError(f'thrust_lag_s={value!r}: must be in [0, {MAX_THRUST_LAG_S}] s')
        self._thrust_lag_s = value

    @property
    def compensator(self) -> np.ndarray:
        """``(f_R [N], f_R' [N/s], taubar_W [N], taubar_W' [N/s])`` or ``(f_R, f_R')``."""
        return np.array(self._compensator)

    @property
    def holding(self) -> bool:
        """Whether the controller is latched in ``'singularity_hold'``."""
        return self._hold

    def engage(self, t: float, state: TetherState, platform: PlatformState,
               link_force_estimate: float | None = None,
               thrust_n: float | None = None) -> None:
        """Initialise the compensator from the current state (class docstring)."""
        self._compensator = self._engaged_compensator(state, platform, link_force_estimate,
                                                      thrust_n)
        self._engaged = True
        self._hold = False
        self._has_previous = 0.0
        self._integral = [0.0] * len(self.output_names)
        self._integral_reset = 1.0

    def output_derivatives(self, state: TetherState, platform: PlatformState,
                           link_force_estimate: float | None = None,
                           thrust_n: float | None = None) -> np.ndarray:
        """The outputs' 1st..3rd derivatives the law sees after :meth:`engage` with these.

        Rows 1st, 2nd, 3rd derivative (columns ``output_names``) of the model's ``xi`` on the
        state and the compensator :meth:`engage` would start (thrust and winch force, zero
        rates); NaN from each output's relative degree on (``f_L`` and ``psi`` have 2). A
        reference that starts with these has the law's error (4.10) zero in every component:
        the resume's replan. Nothing changes.
        """
        compensator = self._engaged_compensator(state, platform, link_force_estimate,
                                                thrust_n)
        extended = np.concatenate([state.q, state.q_dot,
                                   state.rotation_wr.reshape(-1, order='F'), state.omega_r,
                                   compensator])
        vector = np.zeros_like(self._x['platform'])
        pack_platform_vector(platform, vector)
        _, _, xi, _ = self.model.evaluate(extended, vector)
        rows = np.full((3, len(self.output_names)), math.nan)
        for j, (jet, degree) in enumerate(zip(xi, self._degrees)):
            rows[:degree - 1, j] = np.asarray(jet, dtype=float)[1:4]
        return rows

    def _engaged_compensator(self, state: TetherState, platform: PlatformState,
                             link_force_estimate: float | None,
                             thrust_n: float | None) -> list:
        """The compensator :meth:`engage` starts (thrust, its rate 0, winch force, rate 0)."""
        limits = self.limits
        f_l = 0.0 if link_force_estimate is None else float(link_force_estimate)
        if not np.isfinite(f_l):
            raise ValueError(f'link_force_estimate={link_force_estimate}: must be finite')
        mass, gravity = self.params.vehicle.mass_kg, self.params.gravity_m_s2
        if thrust_n is None:
            d_w = platform.rotation_wc @ link_direction(state.q[1], state.q[2])
            external, scale = self.disturbance_estimate
            with np.errstate(over='ignore', invalid='ignore'):
                force = (mass * (gravity * E3 + platform.acceleration_w) + f_l * d_w
                         - external)
                thrust = float(state.rotation_wr[:, 2] @ force) / scale
            if not math.isfinite(thrust):
                # An overflowing platform state: the hover thrust is the defined fallback.
                thrust = mass * gravity
        else:
            thrust = float(thrust_n)
            if not np.isfinite(thrust):
                raise ValueError(f'thrust_n={thrust_n}: must be finite')
        compensator = [float(np.clip(thrust, limits.thrust_min_n, limits.thrust_max_n)), 0.0]
        if self._active:
            compensator += [float(np.clip(-f_l, -limits.winch_force_max_n,
                                          limits.winch_force_max_n)), 0.0]
        return compensator

    def update(self, t: float, state: TetherState, platform: PlatformState,
               reference: FlatOutputs, dt: float) -> Command:
        """The command for ``[t, t + dt]`` (4.54)-(4.56); advances the compensator by ``dt``."""
        dt = check_update('DflController', self._engaged, dt)
        if self._hold:
            return self._hold_command(state, platform)
        packed = self._x['reference']
        q = np.asarray(reference.q, dtype=float)
        if q.ndim != 2 or q.shape[0] < 5:
            # Names the first channel that lacks a derivative (the generic check below).
            for name, degree, _ in self._reference_plan:
                if name in _Q_INDEX:
                    self._reference_jet(reference, name, degree)
        self._q_view[...] = q[:5, self._q_columns].T
        for name, degree, piece in self._jet_plan:
            packed[piece] = self._reference_jet(reference, name, degree)[:degree + 1]
        return self._step(state, platform, dt)

    def update_from_trajectory(self, t: float, state: TetherState, platform: PlatformState,
                               trajectory, dt: float) -> Command:
        """:meth:`update` with the reference jets of ``trajectory`` at ``t`` [s].

        ``trajectory`` has ``names`` and ``evaluate(t, order)`` (the interface of
        :mod:`~tethered_uav_ros.core.trajectories`); the command equals that of ``update`` on
        ``flat_outputs_from_trajectory(trajectory, t)`` (a missing ``azimuth`` is 0), without
        building the :class:`~tethered_uav_ros.core.flatness.FlatOutputs`.
        """
        dt = check_update('DflController', self._engaged, dt)
        if self._hold:
            return self._hold_command(state, platform)
        names = tuple(trajectory.names)
        plan = self._trajectory_plans.get(names)
        if plan is None:
            plan = self._trajectory_plans[names] = self._trajectory_plan(names)
        positions, rows, columns = plan
        jets = trajectory.evaluate(t, 4)
        self._x['reference'][positions] = jets[rows, columns]
        return self._step(state, platform, dt)

    def _trajectory_plan(self, names: tuple) -> tuple:
        """Where each reference entry comes from in a trajectory's jets (rows = orders)."""
        positions, rows, columns = [], [], []
        self._x['reference'][:] = 0.0
        for name, degree, piece in self._reference_plan:
            if name not in names:
                if name == 'azimuth':
                    continue
                raise ValueError(f'reference {name}: the trajectory has no channel {name!r} '
                                 f'(channels {names})')
            positions.extend(range(piece.start, piece.stop))
            rows.extend(range(degree + 1))
            columns.extend([names.index(name)] * (degree + 1))
        return np.array(positions), np.array(rows), np.array(columns)

    def _step(self, state: TetherState, platform: PlatformState, dt: float) -> Command:
        """Pack the state, run the law's kernel, check it and build the command."""
        x = self._x
        packed_state = x['state']
        packed_state[0:3] = state.q
        packed_state[3:6] = state.q_dot
        self._x_rotation[...] = state.rotation_wr
        packed_state[15:] = (*state.omega_r.tolist(), *self._compensator)
        if platform is not self._platform:
            # PlatformState is immutable: its vector is packed once per new state.
            pack_platform_vector(platform, x['platform'])
            self._platform = platform
        self._x_tail[:] = (*self._integral, self._integral_reset, dt, *self._previous_ubar,
                           self._has_previous)
        values = self._kernel().tolist()
        index = self._index
        margin = values[index['margin']]
        if not values[index['finite']]:
            return self._enter_hold(state, margin if values[index['model_finite']] else 0.0)
        if not margin >= 1.0:
            return self._enter_hold(state, margin)
        self._margin = margin
        self.condition_number = values[index['condition_number']]
        ubar = self._out['ubar']
        self._previous_ubar = values[ubar.start:ubar.stop]
        self._has_previous = 1.0
        comp = self._compensator
        saturated = (values[index['thrust_saturated']] or values[index['rotation_saturated']]
                     or values[index['winch_saturated']])
        rates, torque = index['body_rates'], index['torque']
        # Every value is finite (the kernel's flag), the limits validated: no re-checking.
        if self._active:
            winch = (comp[2], values[index['winch_rate']], values[index['winch_accel']],
                     self._winch_bounds)
        else:
            winch = (None, None, None, _UNBOUNDED)
        thrust, thrust_rate = comp[0], values[index['thrust_rate']]
        thrust_accel, lag = values[index['thrust_accel']], self._thrust_lag_s
        if lag:
            thrust, thrust_rate = thrust + lag * thrust_rate, thrust_rate + lag * thrust_accel
        command = Command._from_checked(
            thrust, thrust_rate, np.array(values[rates:rates + 3]),
            np.array(values[torque:torque + 3]), winch[0], winch[1],
            'saturated' if saturated else 'tracking', margin, thrust_accel,
            winch[2], self._thrust_bounds, winch[3])
        compensator, integral = self._out['compensator'], self._out['integral']
        self._compensator = values[compensator.start:compensator.stop]
        self._integral = values[integral.start:integral.stop]
        self._integral_reset = 0.0
        return command

    def _clamp_rates(self, rates: np.ndarray) -> tuple[np.ndarray, bool]:
        return clamp_rate_norm(rates, self.limits.body_rate_max_rad_s)

    @staticmethod
    def _reference_jet(reference, name: str, degree: int) -> np.ndarray:
        if name in _Q_INDEX:
            jet = np.asarray(reference.q, dtype=float)[:, _Q_INDEX[name]]
        else:
            jet = np.asarray(getattr(reference, _JET_FIELDS[name]), dtype=float).reshape(-1)
        if jet.size < degree + 1:
            raise ValueError(f'reference {name}: needs derivatives up to order {degree}, '
                             f'got {jet.size - 1}')
        return jet

    def _enter_hold(self, state: TetherState, margin: float) -> Command:
        self._hold = True
        self._margin = margin if np.isfinite(margin) else 0.0
        self._compensator[1] = 0.0
        if self._active:
            self._compensator[3] = 0.0
        return self._hold_command(state, self._platform)

    def _hold_command(self, state: TetherState, platform: PlatformState | None) -> Command:
        limits = self.limits
        rates, torque = level_hold(state, self._inertia, limits.hold_attitude_gain_1_s,
                                   limits.hold_rate_gain_1_s, limits.body_rate_max_rad_s,
                                   limits.torque_max_nm)
        comp = self._compensator
        winch = dict(winch_force_n=None, winch_force_rate_n_s=None)
        actuator = self.params.actuator
        held = actuator.passive_force_n if actuator.mode == 'passive' else None
        if self._active:
            held = comp[2]
            winch = dict(winch_force_n=comp[2], winch_force_rate_n_s=0.0,
                         winch_force_accel_n_s2=0.0,
                         winch_force_bounds_n=(-limits.winch_force_max_n,
                                               limits.winch_force_max_n))
        # The height is kept while levelling, with the link force the winch holds; the
        # compensator's thrust at the entry could be below the weight.
        thrust = min(max(singularity_hold_thrust_n(state, platform, held, self.params),
                         limits.thrust_min_n), limits.thrust_max_n)
        return Command(thrust_n=thrust, thrust_rate_n_s=0.0, body_rates_flu=rates,
                       torque_flu_nm=torque, status='singularity_hold',
                       singularity_margin=self._margin,
                       thrust_bounds_n=(limits.thrust_min_n, limits.thrust_max_n), **winch)
