"""Physical parameters of the tethered system, validated on creation.

Symbols of the chapter (Sect. 4.3): vehicle mass ``m_R`` and inertia ``J_R`` (in ``F_R``,
FLU), link-actuator (winch or telescopic actuator) inertia ``J_W`` and radius ``r_W`` with
``Jbar_W = J_W / r_W^2`` and ``taubar_W = tau_W / r_W`` (4.6), link internal force ``f_L``
(positive = tension, docs/conventions_and_model.md, section 1).

The same dotted names are used by the YAML files in ``config/`` (under ``/**:
ros__parameters:``) and by the ROS nodes' parameters, so one validation serves both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import yaml

from tethered_uav_ros.core.errors import InvalidParameterError
from tethered_uav_ros.core.specs import (FINITE, Spec, check_fields, field_specs, param, require,
                                         vector)

LINK_TYPES = ('cable', 'strut', 'bar')
ACTUATOR_MODES = ('active', 'passive', 'fixed')
STANDARD_GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True)
class VehicleParams:
    """Rigid-body and actuator limits of the aerial vehicle (body frame FLU).

    Attributes:
        mass_kg: ``m_R`` [kg], > 0.
        inertia_kg_m2: ``J_R`` [kg m^2] in ``F_R`` as a row-major 3x3 tuple; symmetric
            positive definite (parameters ``vehicle.inertia_diag`` and
            ``vehicle.inertia_offdiag``, :data:`INERTIA_SPECS`).
        thrust_min_n, thrust_max_n: collective thrust bounds [N], ``0 <= min < max``.
        max_tilt_rad: largest angle between ``z_R`` and ``z_W`` allowed in planning [rad].
        max_body_rate_rad_s: largest body-rate norm allowed in planning [rad/s]; the MAVLink
            bridge also clamps commanded rates to it.
    """

    mass_kg: float = param(description='vehicle mass m_R', unit='kg', above=0.0, name='mass',
                           ros_type='double')
    inertia_kg_m2: tuple
    thrust_min_n: float = param(0.0, description='minimum collective thrust', unit='N',
                                min=0.0, note='unidirectional thrust', name='thrust_min')
    thrust_max_n: float = param(40.0, description='maximum collective thrust', unit='N',
                                above=0.0, name='thrust_max')
    max_tilt_rad: float = param(1.2, description='planning limit of the tilt of z_R',
                                unit='rad', above=0.0, max=math.pi, name='max_tilt')
    max_body_rate_rad_s: float = param(6.0, description='limit of |omega_R| (planning; the '
                                       'bridge clamps commanded rates to it)', unit='rad/s',
                                       above=0.0, name='max_body_rate')

    def __post_init__(self) -> None:
        check_fields(self, 'vehicle.')
        inertia = np.asarray(self.inertia_kg_m2, dtype=float)
        require(inertia.shape == (3, 3), 'vehicle.inertia', self.inertia_kg_m2,
                'must be a 3x3 matrix [kg m^2]')
        require(bool(np.all(np.isfinite(inertia))), 'vehicle.inertia', self.inertia_kg_m2,
                'must be finite')
        require(bool(np.allclose(inertia, inertia.T, rtol=0.0, atol=1e-12)), 'vehicle.inertia',
                self.inertia_kg_m2, 'must be symmetric')
        require(bool(np.all(np.linalg.eigvalsh(inertia) > 0.0)), 'vehicle.inertia',
                self.inertia_kg_m2, 'must be positive definite')
        object.__setattr__(self, 'inertia_kg_m2', tuple(map(tuple, inertia.tolist())))
        require(self.thrust_max_n > self.thrust_min_n, 'vehicle.thrust_max', self.thrust_max_n,
                'must be > vehicle.thrust_min')

    @property
    def inertia(self) -> np.ndarray:
        """``J_R`` as a 3x3 array [kg m^2]."""
        return np.array(self.inertia_kg_m2)


#: The two parameters that give ``VehicleParams.inertia_kg_m2``: the diagonal (required) and
#: the off-diagonal ``(xy, xz, yz)`` of ``J_R`` in ``F_R`` (FLU).
INERTIA_SPECS = {
    'vehicle.inertia_diag': (None, Spec('J_R diagonal (xx, yy, zz) in F_R (FLU)', 'kg m^2',
                                        rules=(vector(3, above=0.0),),
                                        ros_type='double_array')),
    'vehicle.inertia_offdiag': ((0.0, 0.0, 0.0), Spec('J_R off-diagonal (xy, xz, yz)',
                                                      'kg m^2', rules=(vector(3),))),
}


@dataclass(frozen=True)
class LinkParams:
    """The link (cable, strut or bar) and the bounds of its internal force ``f_L``.

    Attributes:
        link_type: ``cable`` (tension only: ``0 < force_min``), ``strut`` (compression only:
            ``force_max <= 0``) or ``bar`` (both signs).
        force_min_n, force_max_n: bounds of ``f_L`` [N] (positive = tension).
        length_min_m, length_max_m: usable link lengths [m], ``0 < min < max``.
        stiffness_n_m, damping_n_s_m: of the compliant link model of the simulator.
    """

    link_type: str = param('cable', description='link type', unit='choice',
                           choices=LINK_TYPES, name='type')
    force_min_n: float = param(0.5, description='lower bound of f_L (positive = tension)',
                               unit='N', rules=(FINITE,), name='force_min')
    force_max_n: float = param(50.0, description='upper bound of f_L', unit='N',
                               rules=(FINITE,), name='force_max')
    length_min_m: float = param(0.2, description='shortest usable link', unit='m', above=0.0,
                                note='l = 0 is singular', name='length_min')
    length_max_m: float = param(10.0, description='longest usable link', unit='m', above=0.0,
                                name='length_max')
    stiffness_n_m: float = param(2.0e4, description='link stiffness (simulator)', unit='N/m',
                                 above=0.0, name='stiffness')
    damping_n_s_m: float = param(50.0, description='link damping (simulator)', unit='N s/m',
                                 min=0.0, name='damping')

    def __post_init__(self) -> None:
        check_fields(self, 'link.')
        require(self.force_max_n > self.force_min_n, 'link.force_max', self.force_max_n,
                'must be > link.force_min')
        if self.link_type == 'cable':
            require(self.force_min_n > 0.0, 'link.force_min', self.force_min_n,
                    'a cable must stay taut: the minimum tension must be > 0 N')
        elif self.link_type == 'strut':
            require(self.force_max_n <= 0.0, 'link.force_max', self.force_max_n,
                    'a strut only pushes: the force bound must be <= 0 N (compression)')
        require(self.length_max_m > self.length_min_m, 'link.length_max', self.length_max_m,
                'must be > link.length_min')

    @property
    def can_pull(self) -> bool:
        """Whether the link transmits tension (cable, bar)."""
        return self.link_type in ('cable', 'bar')

    @property
    def can_push(self) -> bool:
        """Whether the link transmits compression (strut, bar)."""
        return self.link_type in ('strut', 'bar')


def failsafe_link_force_n(force_min_n: float, force_max_n: float) -> float:
    """The link force [N] the winch holds when nobody commands it the link force to track.

    The bound of ``[link.force_min, link.force_max]`` nearest to zero (0 when the range holds
    it): the least pull or push the link may have. A cable keeps ``force_min`` (taut, but too
    little to drag the vehicle against the autopilot's position hold), a bar is left without
    force, a strut keeps its smallest push. The controller's ``FAILSAFE_HOLD`` commands it
    while the autopilot flies its own failsafe; the winch driver ramps to it when its command
    is stale (``drivers/winch.py``), so the drum follows the vehicle on a taut link instead of
    spinning free.
    """
    return min(max(0.0, force_min_n), force_max_n)


@dataclass(frozen=True)
class ActuatorParams:
    """The link actuator (winch or telescopic actuator), (4.6) and Table 4.3.

    Attributes:
        mode: ``active`` (torque ``tau_W`` commanded), ``passive`` (constant torque
            ``tau_W'``, e.g. a constant-torque spring) or ``fixed`` (constant length).
        inertia_kg_m2: ``J_W`` [kg m^2], > 0 (active, passive).
        radius_m: ``r_W`` [m].
        passive_torque_nm: ``tau_W'`` [N m] of the passive actuator.
        fixed_length_m: the constant link length of the fixed case [m].
        max_torque_nm: torque bound of the active actuator [N m].
    """

    mode: str = param('active', description='link actuator', unit='choice',
                      choices=ACTUATOR_MODES)
    inertia_kg_m2: float = param(1.0e-3, description='winch inertia J_W', unit='kg m^2',
                                 above=0.0, name='inertia')
    radius_m: float = param(0.02, description='winch drum radius r_W', unit='m', min=1.0e-4,
                            max=10.0, name='radius')
    passive_torque_nm: float = param(0.0, description="passive torque tau_W'", unit='N m',
                                     rules=(FINITE,), name='passive_torque')
    fixed_length_m: float = param(0.0, description='length of a fixed link', unit='m',
                                  min=0.0, name='fixed_length')
    max_torque_nm: float = param(2.0, description='winch torque bound', unit='N m', above=0.0,
                                 name='max_torque')

    def __post_init__(self) -> None:
        check_fields(self, 'actuator.')
        if self.mode == 'fixed':
            require(self.fixed_length_m > 0.0, 'actuator.fixed_length', self.fixed_length_m,
                    'a fixed-length link needs its length > 0 m')

    @property
    def jbar_kg(self) -> float:
        """``Jbar_W = J_W / r_W^2`` [kg], (4.6)."""
        return self.inertia_kg_m2 / self.radius_m ** 2

    @property
    def passive_force_n(self) -> float:
        """``taubar_W' = tau_W' / r_W`` [N] of the passive actuator, (4.31)."""
        return self.passive_torque_nm / self.radius_m

    @property
    def max_force_n(self) -> float:
        """Largest linear actuator force ``|taubar_W|`` [N]."""
        return self.max_torque_nm / self.radius_m


@dataclass(frozen=True)
class SystemParams:
    """Vehicle, link and link actuator, plus gravity [m/s^2] (``-g e3`` in ENU)."""

    vehicle: VehicleParams
    link: LinkParams = field(default_factory=LinkParams)
    actuator: ActuatorParams = field(default_factory=ActuatorParams)
    gravity_m_s2: float = param(STANDARD_GRAVITY_M_S2, description='gravity magnitude g '
                                '(world -g e3)', unit='m/s^2', above=0.0, name='gravity')

    def __post_init__(self) -> None:
        check_fields(self)
        if self.actuator.mode == 'fixed':
            length = self.actuator.fixed_length_m
            require(self.link.length_min_m <= length <= self.link.length_max_m,
                    'actuator.fixed_length', length,
                    'must lie in [link.length_min, link.length_max]')


#: Group of the shared system parameters -> (dataclass, prefix of its parameter names).
SYSTEM_GROUPS = {'vehicle': (VehicleParams, 'vehicle.'), 'link': (LinkParams, 'link.'),
                 'actuator': (ActuatorParams, 'actuator.'), 'system': (SystemParams, '')}


def system_parameter_specs() -> dict[str, tuple[object, Spec]]:
    """Every shared system parameter: dotted name -> (default or None if required, spec).

    In the order of the ``/**`` block of ``config/*.yaml``: gravity, vehicle, link, actuator.
    """
    table: dict[str, tuple[object, Spec]] = {}
    for group in ('system', 'vehicle', 'link', 'actuator'):
        cls, prefix = SYSTEM_GROUPS[group]
        for entry in field_specs(cls, prefix):
            table[entry.name] = (None if entry.required else entry.default, entry.spec)
        if group == 'vehicle':
            table.update(INERTIA_SPECS)
    return table


#: Dotted parameter name -> (group, field name); the YAML files and nodes use these names.
_NAMES = {entry.name: (group, entry.field) for group, (cls, prefix) in SYSTEM_GROUPS.items()
          for entry in field_specs(cls, prefix)}
_NAMES.update({name: ('vehicle', None) for name in INERTIA_SPECS})
SYSTEM_PARAMETER_NAMES = tuple(_NAMES)
_DOTTED = {entry: name for name, entry in _NAMES.items() if entry[1] is not None}


def system_params_from_dict(values: dict) -> SystemParams:
    """Build :class:`SystemParams` from dotted names (``vehicle.mass``, ``link.type``, ...).

    Unknown names under ``vehicle.``/``link.``/``actuator.`` are rejected (a typo must not
    silently fall back to a default); other names are ignored (they belong to nodes).
    """
    groups: dict = {'vehicle': {}, 'link': {}, 'actuator': {}, 'system': {}}
    for name, value in values.items():
        if name not in _NAMES:
            if name.split('.')[0] in ('vehicle', 'link', 'actuator'):
                raise InvalidParameterError(name, value, 'unknown parameter name; known: '
                                            + ', '.join(SYSTEM_PARAMETER_NAMES))
            continue
        group, attr = _NAMES[name]
        if attr is not None:
            groups[group][attr] = value
    diag = values.get('vehicle.inertia_diag')
    if diag is None:
        raise InvalidParameterError('vehicle.inertia_diag', None, 'is required [kg m^2]')
    offdiag = values.get('vehicle.inertia_offdiag', (0.0, 0.0, 0.0))
    require(len(diag) == 3, 'vehicle.inertia_diag', diag, 'must have 3 values [kg m^2]')
    require(len(offdiag) == 3, 'vehicle.inertia_offdiag', offdiag,
            'must have 3 values (xy, xz, yz) [kg m^2]')
    jxy, jxz, jyz = (float(v) for v in offdiag)
    groups['vehicle']['inertia_kg_m2'] = (
        (float(diag[0]), jxy, jxz), (jxy, float(diag[1]), jyz), (jxz, jyz, float(diag[2])))
    if 'mass_kg' not in groups['vehicle']:
        raise InvalidParameterError('vehicle.mass', None, 'is required [kg]')
    for group in ('vehicle', 'link', 'actuator', 'system'):
        allowed = {'vehicle': VehicleParams, 'link': LinkParams, 'actuator': ActuatorParams,
                   'system': SystemParams}[group]
        names = {f.name for f in fields(allowed)}
        for attr, value in groups[group].items():
            if attr in names and attr not in ('link_type', 'mode'):
                groups[group][attr] = _as_float(_DOTTED.get((group, attr), attr), value)
    return SystemParams(vehicle=VehicleParams(**groups['vehicle']),
                        link=LinkParams(**groups['link']),
                        actuator=ActuatorParams(**groups['actuator']),
                        **groups['system'])


def _as_float(name: str, value: object) -> object:
    if isinstance(value, (list, tuple)):
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InvalidParameterError(name, value, 'must be a number')
    return float(value)


def flatten_parameters(tree: dict, prefix: str = '') -> dict:
    """Flatten a nested ``ros__parameters`` mapping into dotted names (as rclpy does)."""
    flat = {}
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            flat.update(flatten_parameters(value, name + '.'))
        else:
            flat[name] = value
    return flat


#: The params file under every other one (``config/base.yaml``): the values all setups share.
BASE_CONFIG = 'base'


def params_files(path: str | Path) -> tuple[Path, ...]:
    """The files a params file stands for: ``config/base.yaml``, then the file itself.

    Every params file is read over the shared values of ``config/base.yaml`` (per parameter,
    the later file wins, as rcl merges several ``--params-file`` arguments); the base file
    alone stands for itself. The launchers pass the same two files to every node.
    """
    path = Path(path)
    base = config_dir() / f'{BASE_CONFIG}.yaml'
    if path.resolve() == base.resolve():
        return (path,)
    return (base, path)


def params_file_args(name: str | Path) -> list[str]:
    """``--params-file`` arguments of a configuration (a name in ``config/`` or a path)."""
    args: list[str] = []
    for path in params_files(config_path(str(name))):
        args += ['--params-file', str(path)]
    return args


def _merge(into: dict, update: dict) -> dict:
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value
    return into


def load_params_document(path: str | Path) -> dict:
    """The params file stacked on ``config/base.yaml`` (:func:`params_files`) as one mapping.

    Raises:
        InvalidParameterError: a file that is not a mapping of node blocks.
    """
    document: dict = {}
    for part in params_files(path):
        with open(part, encoding='utf-8') as stream:
            loaded = yaml.safe_load(stream) or {}
        if not isinstance(loaded, dict):
            raise InvalidParameterError('params file', str(part),
                                        'must map node names to ros__parameters blocks')
        _merge(document, loaded)
    return document


def load_parameter_file(path: str | Path, node_name: str | None = None) -> dict:
    """Dotted parameters of a params file stacked on ``config/base.yaml``.

    The ``/**`` block overlaid by ``node_name``'s, each read over the base file's.
    """
    document = load_params_document(path)
    flat: dict = {}
    for key in ('/**', node_name, f'/**/{node_name}' if node_name else None):
        if key and key in document:
            flat.update(flatten_parameters(document[key].get('ros__parameters', {})))
    return flat


def load_system_params(path: str | Path) -> SystemParams:
    """Load and validate the system parameters of a ``config/*.yaml`` file."""
    return system_params_from_dict(load_parameter_file(path))


def config_dir() -> Path:
    """The package's ``config/`` folder (source tree or installed share directory)."""
    source = Path(__file__).resolve().parents[2] / 'config'
    if source.is_dir():
        return source
    from ament_index_python.packages import get_package_share_directory
    return Path(get_package_share_directory('tethered_uav_ros')) / 'config'


def config_path(name: str) -> Path:
    """Path of ``config/<name>.yaml`` (``name`` may also be a path to a file)."""
    candidate = Path(name)
    if candidate.suffix in ('.yaml', '.yml') and candidate.is_file():
        return candidate
    path = config_dir() / f'{name}.yaml'
    if not path.is_file():
        available = sorted(p.stem for p in config_dir().glob('*.yaml'))
        raise FileNotFoundError(f'no configuration {name!r}; available: {available}')
    return path
