"""Node parameters declared from the specs of the core dataclasses, validated and live-tunable.

One style: a node's parameters are the fields of ROS-free core dataclasses that carry a
:class:`~tethered_uav_ros.core.specs.Spec` (``core.specs.param``). :func:`declare_config`
declares every field as a ROS parameter with a descriptor built from the spec (description,
unit, ``FloatingPointRange`` / ``IntegerRange``, the rule text in ``additional_constraints``),
builds the dataclass from the values (its ``__post_init__`` checks the same specs and the rules
between fields) and returns it. :func:`declare_system_parameters` does this for the shared
``/**`` block.

- Start-up: a value that breaks its type, range, choices or rules raises
  :class:`ParameterError` (name, value, rule); ``run_node`` turns it into exit code 2.
- Run time: a spec marked ``tunable`` is declared writable when the node passes ``apply``.
  A ``set_parameters`` request (``ros2 param set``) is validated by the same spec and by
  building a new dataclass with the changed values (so the rules between fields hold too);
  an invalid value is refused with the rule as the reason, a valid one is handed to
  ``apply(new_config)`` after it is set. Every other parameter is read-only and its
  descriptor says that it needs a restart.
- Command line: ``-p name:=value`` after ``--ros-args`` wins over every params file (rcl
  itself lets a node block of a params file win, whatever the order); a value that replaces
  one of a params file is logged with both values.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, replace
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Sequence

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rcl_interfaces.msg import Parameter as ParameterMsg
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter, get_parameter_value

from tethered_uav_ros.core.errors import InvalidParameterError
from tethered_uav_ros.core.params import (SystemParams, system_parameter_specs,
                                          system_params_from_dict)
from tethered_uav_ros.core.specs import Spec, field_specs

_INT64_MIN = -(2 ** 63)
_INT64_MAX = 2 ** 63 - 1
_NOT_SET = object()


class ParameterError(Exception):
    """A parameter value that violates its rule (``name``, ``value``, ``rule``)."""

    def __init__(self, name: str, value: Any, rule: str) -> None:
        if value is _NOT_SET:
            super().__init__(f'{name} is not set: {rule}')
        else:
            super().__init__(f'{name}={value!r}: {rule}')
        self.name = name
        self.value = None if value is _NOT_SET else value
        self.rule = rule


class ParameterEntry(NamedTuple):
    """One parameter as ``--help`` lists it: name, default (None: required), spec."""

    name: str
    default: Any
    spec: Spec


def config_entries(cls: Any, prefix: str = '', skip: Iterable[str] = ()) -> list[ParameterEntry]:
    """The parameters of config dataclass ``cls`` (fields named in ``skip`` left out)."""
    skipped = set(skip)
    return [ParameterEntry(e.name, None if e.required else e.default, e.spec)
            for e in field_specs(cls, prefix) if e.field not in skipped]


def system_entries(tunable: Iterable[str] = ()) -> list[ParameterEntry]:
    """The shared system parameters (the ``/**`` block of ``config/*.yaml``).

    ``tunable``: the names a node declares tunable (:func:`declare_system_parameters`).
    """
    live = set(tunable)
    return [ParameterEntry(name, default, replace(spec, tunable=True) if name in live else spec)
            for name, (default, spec) in system_parameter_specs().items()]


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------

#: ``-p name:=value`` arguments of this process (set by ``run_node`` before the node exists).
_COMMAND_LINE: dict[str, Parameter] = {}


def command_line_parameters(argv: Sequence[str]) -> dict[str, Parameter]:
    """The ``-p`` / ``--param`` ``name:=value`` arguments inside ``--ros-args`` segments.

    Values are typed as ``ros2 param set`` types them (YAML: ``1`` integer, ``1.0`` double,
    ``true`` bool, ``[1.0, 2.0]`` double array, anything else a string).
    """
    found: dict[str, Parameter] = {}
    ros = False
    index = 0
    while index < len(argv):
        arg = argv[index]
        if arg == '--ros-args':
            ros = True
        elif arg == '--':
            ros = False
        elif ros and arg in ('-p', '--param') and index + 1 < len(argv):
            name, sep, text = argv[index + 1].partition(':=')
            if sep and name and ':' not in name:
                found[name] = Parameter.from_parameter_msg(
                    ParameterMsg(name=name, value=get_parameter_value(text)))
            index += 1
        index += 1
    return found


def use_command_line(argv: Sequence[str]) -> None:
    """Make the ``-p`` values of ``argv`` win over the params files for nodes made later."""
    _COMMAND_LINE.clear()
    _COMMAND_LINE.update(command_line_parameters(argv))


# --------------------------------------------------------------------------------------------
# Declaration
# --------------------------------------------------------------------------------------------

_TYPES = {'double': Parameter.Type.DOUBLE, 'integer': Parameter.Type.INTEGER,
          'bool': Parameter.Type.BOOL, 'string': Parameter.Type.STRING,
          'double_array': Parameter.Type.DOUBLE_ARRAY,
          'integer_array': Parameter.Type.INTEGER_ARRAY,
          'bool_array': Parameter.Type.BOOL_ARRAY, 'string_array': Parameter.Type.STRING_ARRAY}


def _is_array(value: Any) -> bool:
    return isinstance(value, (list, tuple))


def _ros_type(name: str, default: Any, spec: Spec) -> Parameter.Type:
    if default is None or (_is_array(default) and len(default) == 0):
        if spec.ros_type not in _TYPES:
            raise TypeError(f'parameter {name}: a required or empty-array parameter needs '
                            f'Spec.ros_type, one of {sorted(_TYPES)}')
        return _TYPES[spec.ros_type]
    return Parameter.Type.from_parameter_value(list(default) if _is_array(default) else default)


def _type_rule(ros_type: Parameter.Type) -> str:
    name = ros_type.name.lower().replace('_', ' ')
    if ros_type is Parameter.Type.DOUBLE:
        return f'must be a {name} (write 100.0, not 100)'
    if ros_type is Parameter.Type.DOUBLE_ARRAY:
        return f'must be a {name} (write [1.0, 2.0], not [1, 2])'
    return f'must be of type {name}'


def _python(value: Any, default: Any) -> Any:
    """A ROS parameter value as the core expects it (arrays as tuples or lists)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    values = list(value)
    return tuple(values) if isinstance(default, tuple) or default is None else values


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (bool, int, float, str)) or isinstance(b, (bool, int, float, str)):
        return type(a) is type(b) and a == b
    return list(a) == list(b)


def _descriptor(name: str, spec: Spec, ros_type: Parameter.Type,
                read_only: bool) -> ParameterDescriptor:
    rules = spec.rule_text()
    mode = ('read-only: restart the node to change it' if read_only
            else 'tunable at run time (ros2 param set)')
    text = '; '.join(part for part in (rules, mode) if part)
    descriptor = ParameterDescriptor(
        name=name, type=ros_type.value, read_only=read_only, additional_constraints=rules,
        description=f'{spec.description} [{spec.unit}]; {text}')
    low = spec.min if spec.min is not None else spec.above
    high = spec.max if spec.max is not None else spec.below
    if low is None and high is None:
        return descriptor
    if ros_type is Parameter.Type.DOUBLE:
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=-math.inf if low is None else float(low),
            to_value=math.inf if high is None else float(high), step=0.0)]
    elif ros_type is Parameter.Type.INTEGER:
        descriptor.integer_range = [IntegerRange(
            from_value=_INT64_MIN if low is None else math.ceil(low),
            to_value=_INT64_MAX if high is None else math.floor(high), step=0)]
    else:
        raise TypeError(f'parameter {name}: bounds need a double or integer parameter')
    return descriptor


@dataclass
class _LiveGroup:
    """The parameters of one config dataclass that a node applies at run time."""

    fields: dict[str, str]
    values: dict[str, Any]
    build: Callable[[dict[str, Any]], Any]
    apply: Callable[[Any], None]
    prefix: str = ''


class NodeParameters:
    """The parameters of one node: specs, live groups, and its on-set / post-set callbacks.

    Made by :func:`parameters_of` before the node's first declaration, so the params-file
    value of every parameter goes through the same checks as a later change.
    """

    def __init__(self, node: Node) -> None:
        self._node = node
        self.specs: dict[str, Spec] = {}
        self.defaults: dict[str, Any] = {}
        self._groups: list[_LiveGroup] = []
        self._pending: list[tuple[_LiveGroup, dict[str, Any], Any]] = []
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)
        self._merge_command_line()

    @property
    def _overrides(self) -> dict[str, Parameter]:
        # The values of the params files and -p, before declaration; rclpy keeps them here.
        return self._node._parameter_overrides

    def _merge_command_line(self) -> None:
        overrides = self._overrides
        for name, parameter in _COMMAND_LINE.items():
            previous = overrides.get(name)
            if previous is not None and not _same(previous.value, parameter.value):
                self._node.get_logger().info(
                    f'{self._node.get_name()}: {name}={parameter.value!r} from the command line '
                    f'(-p) replaces {name}={_python(previous.value, None)!r} of the params file')
            overrides[name] = parameter

    def given(self, name: str) -> bool:
        """Whether a params file or the command line sets ``name``."""
        return name in self._overrides

    def declare(self, name: str, default: Any, spec: Spec, read_only: bool = True) -> Any:
        """Declare ``name`` (default None: required) from ``spec``; return its valid value.

        :raises ParameterError: missing, wrong type, or a broken rule.
        """
        ros_type = _ros_type(name, default, spec)
        self.specs[name] = spec
        self.defaults[name] = default
        descriptor = _descriptor(name, spec, ros_type, read_only)
        given = self.given(name)
        shown = _python(self._overrides[name].value, default) if given else default
        if default is None and not given:
            raise ParameterError(name, _NOT_SET, f'is required [{spec.unit}]: set it in the '
                                 'params file')
        try:
            if default is None:
                self._node.declare_parameter(name, ros_type, descriptor)
            elif _is_array(default) and len(default) == 0:
                self._declare_empty_array(name, ros_type, descriptor, given)
            else:
                self._node.declare_parameter(
                    name, list(default) if _is_array(default) else default, descriptor)
        except InvalidParameterTypeException as exc:
            raise ParameterError(name, shown, _type_rule(ros_type)) from exc
        except InvalidParameterValueException as exc:
            raise ParameterError(name, shown, spec.violation(shown) or spec.rule_text()
                                 or 'was refused by rclpy') from exc
        return _python(self._node.get_parameter(name).value, default)

    def _declare_empty_array(self, name: str, ros_type: Parameter.Type,
                             descriptor: ParameterDescriptor, given: bool) -> None:
        """An array parameter with an empty default (rclpy infers no type from ``[]``).

        Declared by type, rclpy leaves it unset unless the params file sets it, so the empty
        default is set explicitly (through the same checks) before it is made read-only.
        """
        if given:
            self._node.declare_parameter(name, ros_type, descriptor)
            return
        writable = ParameterDescriptor(name=name, type=descriptor.type, read_only=False,
                                       description=descriptor.description)
        self._node.declare_parameter(name, ros_type, writable)
        result = self._node.set_parameters([Parameter(name, ros_type, [])])[0]
        if not result.successful:
            raise InvalidParameterValueException(name, [], result.reason)
        self._node.set_descriptor(name, descriptor)

    def add_live_group(self, fields: Mapping[str, str], values: Mapping[str, Any],
                       build: Callable[[dict[str, Any]], Any],
                       apply: Callable[[Any], None], prefix: str = '') -> None:
        """Apply changes of the parameters ``fields`` (name -> field) with ``apply``.

        ``build({field: value})`` makes the new config from the current values with the
        changed ones; its validation error refuses the change.
        """
        self._groups.append(_LiveGroup(dict(fields), dict(values), build, apply, prefix))

    def _on_set(self, parameters: list[Parameter]) -> SetParametersResult:
        self._pending = []
        changed: dict[str, Any] = {}
        for parameter in parameters:
            spec = self.specs.get(parameter.name)
            if spec is None or parameter.type_ is Parameter.Type.NOT_SET:
                continue
            value = _python(parameter.value, self.defaults.get(parameter.name))
            violated = spec.violation(value)
            if violated is not None:
                return SetParametersResult(successful=False,
                                           reason=f'{parameter.name}={value!r}: {violated}')
            changed[parameter.name] = value
        for group in self._groups:
            touched = {name: value for name, value in changed.items() if name in group.fields}
            if not touched:
                continue
            values = {**group.values, **touched}
            try:
                config = group.build({group.fields[name]: value for name, value in values.items()})
            except InvalidParameterError as exc:
                name = _prefixed(group.prefix, exc.name)
                return SetParametersResult(successful=False,
                                           reason=f'{name}={exc.value!r}: {exc.rule}')
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            self._pending.append((group, values, config))
        return SetParametersResult(successful=True)

    def _post_set(self, _parameters: list[Parameter]) -> None:
        pending, self._pending = self._pending, []
        for group, values, config in pending:
            group.values = values
            try:
                group.apply(config)
            except Exception as exc:  # noqa: BLE001 - the node's apply must not kill the node
                self._node.get_logger().error(
                    f'{self._node.get_name()}: applying {sorted(group.fields)} failed: '
                    f'{type(exc).__name__}: {exc}. This is a bug: please report it.')


_REGISTRIES: weakref.WeakKeyDictionary[Node, NodeParameters] = weakref.WeakKeyDictionary()


def parameters_of(node: Node) -> NodeParameters:
    """The :class:`NodeParameters` of ``node`` (created at the first call)."""
    registry = _REGISTRIES.get(node)
    if registry is None:
        registry = NodeParameters(node)
        _REGISTRIES[node] = registry
    return registry


def declare_config(node: Node, cls: Any, *, prefix: str = '',
                   given: Mapping[str, Any] | None = None,
                   apply: Callable[[Any], None] | None = None,
                   check: Callable[[Any], None] | None = None) -> Any:
    """Declare the spec'd fields of dataclass ``cls`` on ``node`` and build an instance.

    ``given`` supplies fields that are not parameters of this node (values from elsewhere);
    ``apply``, when given, receives a new instance after every valid run-time change of a
    ``tunable`` field (those are declared writable; all others read-only). ``check``, when
    given, sees that instance first and refuses the change by raising ``ValueError`` (an
    :class:`~tethered_uav_ros.core.errors.InvalidParameterError` names the parameter): a
    rule that needs the node's state (the controller's offset reference must be feasible).

    :raises ParameterError: a value breaks its spec or a rule between fields.
    """
    registry = parameters_of(node)
    fixed = dict(given or {})
    entries = [e for e in field_specs(cls, prefix) if e.field not in fixed]
    live = apply is not None and any(e.spec.tunable for e in entries)
    values = {e.name: registry.declare(e.name, None if e.required else e.default, e.spec,
                                       read_only=not (live and e.spec.tunable))
              for e in entries}
    fields = {e.name: e.field for e in entries}

    def build(field_values: dict[str, Any]) -> Any:
        return cls(**field_values, **fixed)

    try:
        config = build({fields[name]: value for name, value in values.items()})
    except InvalidParameterError as exc:
        raise ParameterError(_prefixed(prefix, exc.name), exc.value, exc.rule) from exc
    if live:
        def build_checked(field_values: dict[str, Any]) -> Any:
            candidate = build(field_values)
            if check is not None:
                check(candidate)
            return candidate

        registry.add_live_group(fields, values, build_checked, apply, prefix)
    return config


def _prefixed(prefix: str, name: str) -> str:
    """A core error's parameter name as the node declares it (with the owner's prefix)."""
    return name if name.startswith(prefix) else prefix + name


def declare_system_parameters(node: Node, tunable: Iterable[str] = (),
                              apply: Callable[[SystemParams], None] | None = None
                              ) -> SystemParams:
    """Declare the shared system parameters and build :class:`SystemParams`.

    Names as in :data:`tethered_uav_ros.core.params.SYSTEM_PARAMETER_NAMES`;
    ``vehicle.mass`` and ``vehicle.inertia_diag`` have no default and must be in the file.
    All are read-only except the names in ``tunable`` when ``apply`` is given (the controller's
    link-force bounds): a change of those is checked by the same specs and by building new
    :class:`SystemParams` (the rules between fields, e.g. a cable's ``link.force_min > 0``),
    then ``apply(new_params)`` runs.

    :raises ParameterError: a missing required value, a wrong type, or a violated rule of
        the core dataclasses (the message names the parameter, the value and the rule).
    """
    registry = parameters_of(node)
    specs = system_parameter_specs()
    live = set(tunable) if apply is not None else set()
    unknown = live - set(specs)
    if unknown:
        raise TypeError(f'declare_system_parameters: no system parameters {sorted(unknown)}')
    values = {name: registry.declare(name, default, spec, read_only=name not in live)
              for name, (default, spec) in specs.items()}
    try:
        params = system_params_from_dict(values)
    except InvalidParameterError as exc:
        raise ParameterError(exc.name, exc.value, exc.rule) from exc
    if live:
        registry.add_live_group({name: name for name in live},
                                {name: values[name] for name in live},
                                lambda changed: system_params_from_dict({**values, **changed}),
                                apply)
    return params


# --------------------------------------------------------------------------------------------
# --help and unknown names
# --------------------------------------------------------------------------------------------

def parameters_help(entries: Iterable[ParameterEntry]) -> str:
    """The parameter list of ``--help``: name, default, unit, rules, tunable, description."""
    lines = ['parameters (--ros-args --params-file FILE, or -p NAME:=VALUE, which wins over '
             'the file):']
    for entry in entries:
        default = 'required' if entry.default is None else f'default {entry.default!r}'
        mode = 'tunable' if entry.spec.tunable else 'read-only'
        details = '; '.join(part for part in (f'{default} [{entry.spec.unit}]',
                                              entry.spec.rule_text(), mode) if part)
        lines.append(f'  {entry.name} ({details})')
        lines.append(f'      {entry.spec.description}')
    return '\n'.join(lines)


#: Parameter prefixes a node may receive without declaring them: rclpy's own QoS overrides.
_FOREIGN_PARAMETER_PREFIXES = ('qos_overrides.',)


def undeclared_parameters(node: Node) -> list[str]:
    """Names given to ``node`` (params file, ``-p``) that it did not declare, sorted.

    ROS ignores them silently, so a misspelled name leaves the default in force without a
    word. The shared system parameters (``/**`` block: gravity, vehicle, link, actuator) are
    exempt: every node receives them, and only the nodes that model the system declare them.
    """
    given = getattr(node, '_parameter_overrides', {})
    system = system_parameter_specs()
    return sorted(name for name in given
                  if not node.has_parameter(name) and name not in system
                  and not name.startswith(_FOREIGN_PARAMETER_PREFIXES))
