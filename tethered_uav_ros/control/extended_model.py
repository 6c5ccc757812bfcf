"""The dynamically extended model of the DFL controllers (Sect. 4.6), built once in CasADi.

Extended state ``s = (x, c)`` with the model state ``x = (q, q', vec(R_R), omega_R)`` of
:mod:`tethered_uav_ros.core.symbolic` (18 entries, ``R_R`` column-major) and the dynamic
compensator ``c``:

- outputs ``a`` / ``b`` (active link actuator): ``c = (f_R, f_R', taubar_W, taubar_W')``,
  input ``ubar = (f_R'', w, taubar_W'')`` (the 16-state extension of (4.53), (4.67));
- outputs ``c`` (passive actuator, (4.76)) and ``fixed`` (fixed length):
  ``c = (f_R, f_R')``, ``ubar = (f_R'', w)``; ``taubar_W`` is the constant passive force or
  absent.

``w`` is the rotational input: ``tau_R`` with the rigid-body model (4.3),
``J_R omega_R' = -omega_R x J_R omega_R + tau_R``, or the rate command ``omega_cmd`` with the
rate-loop model ``omega_R' = K_w (omega_cmd - omega_R)`` (THEORY_NOTES "Rate-level vehicles").
Either enters ``omega_R'`` affinely, so the construction below is the same.

The platform vector ``X_C`` (:data:`~tethered_uav_ros.core.platform.PLATFORM_VECTOR_LAYOUT`,
derivatives of ``v_C`` and ``omega_C`` up to the third) is a known input chain whose rate is
:func:`~tethered_uav_ros.core.symbolic.platform_vector_derivative`. With the vector field
``F(s, X_C, ubar) = f0(s, X_C) + G(s) ubar``, the output derivatives are Lie derivatives
(THEORY_NOTES section 4)::

    y^(k+1) = (d y^(k) / d s) f0 + (d y^(k) / d X_C) X_C'      (k < r - 1)
    b = y^(r)|ubar=0,   E = (d y^(r-1) / d s) G                  (4.53), (4.67), (4.75)

so ``[y_1^(r_1); ...] = b + E ubar``. Outputs and relative degrees: ``l``, ``phi``, ``delta``
4; ``f_L``, ``theta_A``, ``psi`` 2.

``theta_A`` (4.24)-(4.26) with ``z_L = e3``: ``x_L`` is the horizontal projection
``d_h = d_W - (d_W . e3) e3`` normalised, so ``theta_A = atan2(d_h . t, |d_h| t_z)`` with the
thrust axis ``t = R_R e3`` (FLU); this is defined wherever the link is not vertical.
``psi`` is the ZYX yaw ``atan2(R_10, R_00)``, the chapter's ``eta_i`` (4.45)-(4.46).

Each model compiles ONE ``casadi.Function`` ``(s, X_C) -> packed`` whose single output is
``[b; vec(E) (column-major); xi; margins]`` where ``xi`` lists, output by output,
``y, y', ..., y^(r-1)`` (the state of the linear error dynamics (4.56)) and ``margins`` the
distances to the singularities of Table 4.4 (:data:`MARGIN_NAMES`).

The expressions are built once per output set and rotation model with the model constants
(:data:`~tethered_uav_ros.core.symbolic.MODEL_CONSTANT_LAYOUT`) and ``K_w`` as symbols
(:func:`parametric_model`); a model binds its parameters' values to them. The generated code
of the controllers keeps those symbols as inputs (one library for every vehicle).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PLATFORM_VECTOR_SIZE
from tethered_uav_ros.core.symbolic import (STATE_SIZE, ModelConstants, hat, link_basis,
                                            link_dynamics, model_constant_vector,
                                            platform_vector_derivative,
                                            rigid_body_angular_acceleration, unpack_platform)

#: Relative degree of each output channel (names as in core.trajectories).
RELATIVE_DEGREES = {'link_length': 4, 'elevation': 4, 'azimuth': 4, 'link_force': 2,
                    'thrust_angle': 2, 'yaw': 2}

#: Output channels of each controller, in the order of the rows of ``b`` and ``E``.
OUTPUT_SETS = {
    'a': ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw'),
    'b': ('link_length', 'elevation', 'azimuth', 'thrust_angle', 'yaw'),
    'c': ('link_length', 'elevation', 'azimuth', 'yaw'),
    'fixed': ('elevation', 'azimuth', 'link_force', 'yaw'),
}

#: The link-actuator mode each output set is defined for.
REQUIRED_ACTUATOR_MODE = {'a': 'active', 'b': 'active', 'c': 'passive', 'fixed': 'fixed'}

ROTATION_MODELS = ('torque', 'rate')

#: Distances to the singularities, in the order they are packed:
#: ``link_length`` ``l`` [m]; ``cos_azimuth`` ``|cos(delta)|``; ``thrust`` ``f_R`` [N];
#: ``yaw_margin`` ``|(x_R)_xy| = cos(pitch)`` (ZYX yaw defined); for ``b`` also
#: ``link_horizontal`` ``|d_h|`` (``P_L`` defined), ``thrust_in_link_plane`` ``|P_L t|`` and
#: ``thrust_link_angle`` ``|sin|`` of the angle between ``P_L t`` and ``P_L d_W`` (4.68).
MARGIN_NAMES = {
    'a': ('link_length', 'cos_azimuth', 'thrust', 'yaw_margin'),
    'b': ('link_length', 'cos_azimuth', 'thrust', 'yaw_margin', 'link_horizontal',
          'thrust_in_link_plane', 'thrust_link_angle'),
    'c': ('link_length', 'cos_azimuth', 'thrust', 'yaw_margin'),
    'fixed': ('link_length', 'cos_azimuth', 'thrust', 'yaw_margin'),
}


@dataclass(frozen=True)
class PackedLayout:
    """Slices of the packed output vector of :attr:`ExtendedModel.function`."""

    b: slice
    e: slice
    xi: tuple[slice, ...]
    margins: slice
    size: int


@dataclass(frozen=True, eq=False)
class ParametricModel:
    """The extended model of one output set and rotation model, constants as symbols.

    Attributes:
        output, rotation_model: as :class:`ExtendedModel`.
        symbols: ``s`` (extended state), ``p`` (platform vector), ``theta`` (model constants),
            ``k_w`` (diagonal of ``K_w``; unused by the torque model), ``ubar``.
        expressions: ``field``, ``b``, ``E``, ``packed``, ``margins`` and ``outputs`` (name ->
            ``y``), in those symbols.
        packed_function: ``casadi.Function('dfl_<output>_<rotation>_packed',
            [s, p, theta, k_w], [packed])`` (common subexpressions eliminated).
        layout: :class:`PackedLayout` of ``packed``.
    """

    output: str
    rotation_model: str
    symbols: dict
    expressions: dict
    packed_function: ca.Function
    layout: PackedLayout

    @property
    def output_names(self) -> tuple:
        """The output channels, in the order of the rows of ``b`` and ``E``."""
        return OUTPUT_SETS[self.output]

    @property
    def relative_degrees(self) -> tuple:
        """The relative degree of each output."""
        return tuple(RELATIVE_DEGREES[name] for name in self.output_names)

    @property
    def compensator_size(self) -> int:
        """4 (``a``, ``b``) or 2 (``c``, ``fixed``)."""
        return 4 if self.output in ('a', 'b') else 2


@functools.lru_cache(maxsize=None)
def parametric_model(output: str, rotation_model: str) -> ParametricModel:
    """Build (once per process) the Lie derivatives of the module docstring symbolically."""
    if output not in OUTPUT_SETS:
        raise ValueError(f'output={output!r}: must be one of {tuple(OUTPUT_SETS)}')
    if rotation_model not in ROTATION_MODELS:
        raise ValueError(f'rotation_model={rotation_model!r}: must be one of '
                         f'{ROTATION_MODELS}')
    names = OUTPUT_SETS[output]
    degrees = tuple(RELATIVE_DEGREES[name] for name in names)
    active = output in ('a', 'b')
    compensator_size = 4 if active else 2
    input_size = len(names)
    constants, theta = ModelConstants.symbolic(REQUIRED_ACTUATOR_MODE[output])
    k_w = ca.SX.sym('k_w', 3)
    s = ca.SX.sym('s', STATE_SIZE + compensator_size)
    p = ca.SX.sym('p', PLATFORM_VECTOR_SIZE)
    ubar = ca.SX.sym('ubar', input_size)
    q, q_dot = s[0:3], s[3:6]
    rotation = ca.reshape(s[6:15], 3, 3)
    omega = s[15:18]
    comp = s[STATE_SIZE:]
    thrust, thrust_dot = comp[0], comp[1]
    winch = comp[2] if active else ca.SX(0)
    q_ddot, f_l = link_dynamics(q, q_dot, rotation, thrust, winch, p, constants)
    w = ubar[1:4]
    if rotation_model == 'torque':
        omega_dot = rigid_body_angular_acceleration(omega, w, constants)
    else:
        omega_dot = ca.diag(k_w) @ (w - omega)
    comp_dot = [thrust_dot, ubar[0]]
    if active:
        comp_dot += [comp[3], ubar[4]]
    field = ca.vertcat(q_dot, q_ddot, ca.reshape(rotation @ hat(omega), 9, 1), omega_dot,
                       *comp_dot)
    f0 = ca.substitute(field, ubar, ca.SX.zeros(input_size))
    g = ca.jacobian(field, ubar)
    p_dot = platform_vector_derivative(p)

    e3 = ca.DM([0, 0, 1])
    d_c, _, _ = link_basis(q)
    d_w = unpack_platform(p)['rotation_wc'] @ d_c
    thrust_axis = rotation @ e3
    d_h = ca.vertcat(d_w[0], d_w[1], 0)
    d_h_norm = ca.norm_2(d_h)
    outputs = {
        'link_length': q[0], 'elevation': q[1], 'azimuth': q[2], 'link_force': f_l,
        'yaw': ca.atan2(rotation[1, 0], rotation[0, 0]),
        'thrust_angle': ca.atan2(ca.dot(d_h, thrust_axis), d_h_norm * thrust_axis[2]),
    }

    b_rows, e_rows, xi = [], [], []
    for name, degree in zip(names, degrees):
        derivative = outputs[name]
        for _ in range(degree - 1):
            xi.append(derivative)
            derivative = (ca.jtimes(derivative, s, f0) + ca.jtimes(derivative, p, p_dot))
        xi.append(derivative)
        b_rows.append(ca.jtimes(derivative, s, f0) + ca.jtimes(derivative, p, p_dot))
        e_rows.append(ca.jacobian(derivative, s) @ g)
    b = ca.vertcat(*b_rows)
    e = ca.vertcat(*e_rows)

    margins = [q[0], ca.fabs(ca.cos(q[2])), thrust,
               ca.sqrt(rotation[0, 0] ** 2 + rotation[1, 0] ** 2)]
    if output == 'b':
        # P_L coordinates (x_L, z_L): P_L t = (x_L.t, t_z), P_L d_W = (|d_h|, d_z).
        t_x = ca.dot(d_h, thrust_axis) / d_h_norm
        t_plane = ca.sqrt(t_x ** 2 + thrust_axis[2] ** 2)
        d_plane = ca.sqrt(d_h_norm ** 2 + d_w[2] ** 2)
        sine = ca.fabs(t_x * d_w[2] - thrust_axis[2] * d_h_norm) / (t_plane * d_plane)
        margins += [d_h_norm, t_plane, sine]

    n = input_size
    sizes = [n, n * n, len(xi), len(margins)]
    offsets = np.cumsum([0] + sizes)
    xi_slices, start = [], offsets[2]
    for degree in degrees:
        xi_slices.append(slice(int(start), int(start + degree)))
        start += degree
    layout = PackedLayout(b=slice(0, n), e=slice(int(offsets[1]), int(offsets[2])),
                          xi=tuple(xi_slices), margins=slice(int(offsets[3]), int(offsets[4])),
                          size=int(offsets[4]))
    packed = ca.densify(ca.vertcat(b, ca.reshape(e, n * n, 1), *xi, *margins))
    # The nested jtimes repeat subexpressions: eliminating them cuts the virtual machine's
    # instructions about fivefold (9.6k -> 2.0k for y^a).
    function = ca.Function(f'dfl_{output}_{rotation_model}_packed', [s, p, theta, k_w],
                           [ca.cse(packed)], ['s', 'p', 'theta', 'k_w'], ['packed'])
    return ParametricModel(
        output=output, rotation_model=rotation_model,
        symbols={'s': s, 'p': p, 'theta': theta, 'k_w': k_w, 'ubar': ubar},
        expressions={'field': field, 'b': b, 'E': e, 'packed': packed,
                     'margins': ca.vertcat(*margins), 'outputs': outputs},
        packed_function=function, layout=layout)


class ExtendedModel:
    """The extended model, its Lie derivatives and the compiled ``casadi.Function``.

    Args:
        params: system parameters; ``params.actuator.mode`` must match the output set
            (:data:`REQUIRED_ACTUATOR_MODE`).
        output: ``'a'``, ``'b'``, ``'c'`` or ``'fixed'`` (:data:`OUTPUT_SETS`).
        rotation_model: ``'torque'`` (rigid body, ``w = tau_R`` [N m]) or ``'rate'``
            (``w = omega_cmd`` [rad/s], first-order rate loop).
        rate_loop_bandwidth_rad_s: diagonal of ``K_w`` [rad/s] (3 positive values), required
            by the rate model.

    Attributes:
        output_names, relative_degrees: the outputs and their relative degrees.
        compensator_size: 4 (``a``, ``b``) or 2 (``c``, ``fixed``).
        extended_state_size: ``18 + compensator_size``.
        input_size: size of ``ubar`` (= number of outputs).
        function: ``casadi.Function('dfl_<output>', [s, X_C], [packed])``.
        layout: :class:`PackedLayout` of ``packed``.
        parametric: the :class:`ParametricModel` (constants as symbols).
        model_constants: the values of ``parametric.symbols['theta']`` for ``params``.
    """

    def __init__(self, params: SystemParams, output: str, rotation_model: str = 'torque',
                 rate_loop_bandwidth_rad_s=None) -> None:
        if output not in OUTPUT_SETS:
            raise ValueError(f'output={output!r}: must be one of {tuple(OUTPUT_SETS)}')
        if params.actuator.mode != REQUIRED_ACTUATOR_MODE[output]:
            raise ValueError(
                f'params.actuator.mode={params.actuator.mode!r}: output {output!r} needs the '
                f'{REQUIRED_ACTUATOR_MODE[output]!r} link actuator')
        if rotation_model not in ROTATION_MODELS:
            raise ValueError(f'rotation_model={rotation_model!r}: must be one of '
                             f'{ROTATION_MODELS}')
        self.params = params
        self.output = output
        self.rotation_model = rotation_model
        self.rate_loop_bandwidth_rad_s = None
        if rotation_model == 'rate':
            bandwidth = np.asarray(rate_loop_bandwidth_rad_s if rate_loop_bandwidth_rad_s
                                   is not None else np.nan, dtype=float).reshape(-1)
            if bandwidth.size == 1:
                bandwidth = np.repeat(bandwidth, 3)
            if bandwidth.shape != (3,) or not np.all(np.isfinite(bandwidth)) \
                    or not np.all(bandwidth > 0.0):
                raise ValueError(f'rate_loop_bandwidth_rad_s={rate_loop_bandwidth_rad_s!r}: '
                                 'the rate model needs 3 finite values > 0 rad/s (diag K_w)')
            self.rate_loop_bandwidth_rad_s = bandwidth
        self.output_names = OUTPUT_SETS[output]
        self.relative_degrees = tuple(RELATIVE_DEGREES[name] for name in self.output_names)
        self.margin_names = MARGIN_NAMES[output]
        self.compensator_size = 4 if output in ('a', 'b') else 2
        self.extended_state_size = STATE_SIZE + self.compensator_size
        self.input_size = len(self.output_names)
        self.parametric = parametric_model(output, rotation_model)
        self.layout = self.parametric.layout
        self.model_constants = model_constant_vector(params)
        self._bind()

    @property
    def bandwidth_vector(self) -> np.ndarray:
        """The value of ``k_w`` (ones for the torque model, which does not use it)."""
        if self.rate_loop_bandwidth_rad_s is None:
            return np.ones(3)
        return self.rate_loop_bandwidth_rad_s

    def _bind(self) -> None:
        parametric = self.parametric
        symbols, expressions = parametric.symbols, parametric.expressions
        s, p = symbols['s'], symbols['p']
        constants = ca.vertcat(symbols['theta'], symbols['k_w'])
        values = ca.DM(np.concatenate((self.model_constants, self.bandwidth_vector)))
        names = ('field', 'b', 'E', 'packed')
        bound = ca.substitute([expressions[name] for name in names], [constants], [values])
        outputs = dict(expressions['outputs'])
        outputs = dict(zip(outputs, ca.substitute(list(outputs.values()), [constants],
                                                  [values])))
        self.function = ca.Function(f'dfl_{self.output}', [s, p], [ca.cse(bound[3])],
                                    ['s', 'p'], ['packed'])
        self.symbols = {'s': s, 'p': p, 'ubar': symbols['ubar'], 'field': bound[0],
                        'b': bound[1], 'E': bound[2], 'outputs': outputs}

    def evaluate(self, extended_state: np.ndarray, platform_vector: np.ndarray):
        """``(b, E, xi, margins)`` at one point.

        ``xi`` is a list of per-output arrays ``[y, y', ..., y^(r-1)]``.
        """
        packed = np.asarray(self.function(extended_state, platform_vector)).reshape(-1)
        n = self.input_size
        return (packed[self.layout.b], packed[self.layout.e].reshape(n, n, order='F'),
                [packed[sl] for sl in self.layout.xi], packed[self.layout.margins])
