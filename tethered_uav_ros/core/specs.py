"""Parameter specs: every bound written once, on the field of the core dataclass it bounds.

A :class:`Spec` (description, unit, range, choices, rules, whether it may be tuned at run
time) is attached to a dataclass field as plain metadata with :func:`param`. The same spec

- validates the dataclass on creation (:func:`check_fields`, called from ``__post_init__``),
  raising :class:`~tethered_uav_ros.core.errors.InvalidParameterError` with the parameter's
  name, the value and the rule;
- becomes the ROS parameter's declaration and descriptor (``tethered_uav_ros.ros.parameters``
  reads it; this module never imports rclpy);
- is listed by ``--help`` with its unit and range.

Rules shared by many parameters (finite, non-empty, vectors of a length and sign) are the
:class:`Rule` constants and factories below, so no module writes its own predicate.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator, Mapping, NamedTuple

from tethered_uav_ros.core.errors import InvalidParameterError

#: Key of a :class:`Spec` in a dataclass field's metadata.
SPEC_KEY = 'tethered_uav_ros.spec'
#: Key of ``(cls, field name)`` in the metadata of a field made by :func:`shared`.
SOURCE_KEY = 'tethered_uav_ros.spec_source'


@dataclass(frozen=True)
class Rule:
    """A named predicate on a parameter value; ``text`` is the rule as the user reads it."""

    text: str
    predicate: Callable[[Any], bool]

    def holds(self, value: Any) -> bool:
        """Whether ``value`` satisfies the rule (a value it cannot evaluate does not)."""
        try:
            return bool(self.predicate(value))
        except (TypeError, ValueError, ArithmeticError):
            return False


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_finite_number(value: Any) -> bool:
    return _is_number(value) and math.isfinite(value)


#: A finite number (no bound beyond that).
FINITE = Rule('must be finite', _is_finite_number)
#: A string with at least one character.
NON_EMPTY = Rule('must be a non-empty string', lambda value: isinstance(value, str)
                 and bool(value))
#: A ROS frame name: non-empty, no spaces.
FRAME_NAME = Rule('must be a non-empty frame name without spaces',
                  lambda value: isinstance(value, str) and bool(value) and ' ' not in value)


def vector(length: int, *, above: float | None = None, below: float | None = None,
           not_all_zero: bool = False) -> Rule:
    """``length`` finite numbers, each ``> above`` / ``< below`` when given."""
    parts = [f'{length} finite values']
    if above is not None:
        parts.append(f'> {above:g}')
    if below is not None:
        parts.append(f'< {below:g}')
    text = 'must be ' + ' '.join(parts)
    if not_all_zero:
        text += ', not all zero'

    def predicate(value: Any) -> bool:
        values = list(value)
        return (len(values) == length and all(_is_finite_number(v) for v in values)
                and (above is None or all(v > above for v in values))
                and (below is None or all(v < below for v in values))
                and (not not_all_zero or any(v != 0.0 for v in values)))

    return Rule(text, predicate)


@dataclass(frozen=True)
class Spec:
    """What a parameter is and which values it takes.

    Attributes:
        description: what it does (one line).
        unit: its unit (``'s'``, ``'N m'``, ``'1'``), or a kind such as ``'url'``.
        min, max: inclusive bounds (a ROS ``FloatingPointRange`` / ``IntegerRange``).
        above, below: exclusive bounds (``> above``, ``< below``).
        choices: the only values allowed.
        rules: further rules (:class:`Rule`), e.g. :func:`vector`.
        note: why the bound is what it is, appended to the rule text.
        tunable: the value may change at run time (a node that applies it declares it
            writable); else read-only (it needs a restart).
        name: the parameter's name if it differs from the field's (dotted names such as
            ``vehicle.mass``, or a prefix added by the owner).
        ros_type: the ROS type when the default does not tell it (a required value, an
            empty array): ``'double'``, ``'integer'``, ``'bool'``, ``'string'`` or one of
            them with ``'_array'``.
    """

    description: str
    unit: str
    min: float | int | None = None
    max: float | int | None = None
    above: float | None = None
    below: float | None = None
    choices: tuple[Any, ...] | None = None
    rules: tuple[Rule, ...] = ()
    note: str = ''
    tunable: bool = False
    name: str | None = None
    ros_type: str | None = None

    def __post_init__(self) -> None:
        if not self.description or not self.unit:
            raise ValueError(f'Spec {self.name!r}: needs a description and a unit')
        if isinstance(self.rules, Rule):
            object.__setattr__(self, 'rules', (self.rules,))
        if self.choices is not None:
            object.__setattr__(self, 'choices', tuple(self.choices))

    @property
    def bounded(self) -> bool:
        """Whether the value is a number checked against a bound."""
        return any(b is not None for b in (self.min, self.max, self.above, self.below))

    def _bounds_text(self) -> str:
        parts = []
        if self.min is not None and self.max is not None:
            parts.append(f'must lie in [{self.min!r}, {self.max!r}]')
        elif self.min is not None:
            parts.append(f'must be >= {self.min!r}')
        elif self.max is not None:
            parts.append(f'must be <= {self.max!r}')
        if self.above is not None:
            parts.append(f'must be > {self.above!r}')
        if self.below is not None:
            parts.append(f'must be < {self.below!r}')
        return '; '.join(parts)

    def _choices_text(self) -> str:
        return f'must be one of {list(self.choices)}'

    def _with_note(self, text: str) -> str:
        return f'{text} ({self.note})' if self.note and text else text

    def rule_text(self) -> str:
        """Every rule of the parameter as one text (``'must lie in [0, 1]; ...'``; '' if none)."""
        parts = [self._bounds_text()] if self.bounded else []
        if self.choices is not None:
            parts.append(self._choices_text())
        parts.extend(rule.text for rule in self.rules)
        return self._with_note('; '.join(parts))

    def violation(self, value: Any) -> str | None:
        """The text of the rule ``value`` breaks, or None when it keeps every rule.

        Bounds need a finite number (NaN and infinities never pass a bounded parameter).
        """
        if self.bounded:
            if not _is_finite_number(value):
                return self._with_note('must be a finite number; ' + self._bounds_text())
            if ((self.min is not None and value < self.min)
                    or (self.max is not None and value > self.max)
                    or (self.above is not None and not value > self.above)
                    or (self.below is not None and not value < self.below)):
                return self._with_note(self._bounds_text())
        if self.choices is not None and value not in self.choices:
            return self._with_note(self._choices_text())
        for rule in self.rules:
            if not rule.holds(value):
                return self._with_note(rule.text)
        return None


def param(default: Any = dataclasses.MISSING, *, description: str, unit: str,
          **spec: Any) -> Any:
    """A dataclass field carrying its :class:`Spec` (``spec`` are the Spec's attributes).

    A list default becomes a tuple (frozen dataclasses hold immutable values); no default
    makes the parameter required.
    """
    if isinstance(default, list):
        default = tuple(default)
    metadata = {SPEC_KEY: Spec(description, unit, **spec)}
    return dataclasses.field(default=default, metadata=metadata)


class FieldSpec(NamedTuple):
    """One spec'd field of a dataclass: field name, parameter name, default, spec."""

    field: str
    name: str
    default: Any
    spec: Spec

    @property
    def required(self) -> bool:
        """No default: the value must be given."""
        return self.default is dataclasses.MISSING


def field_specs(cls: Any, prefix: str = '') -> Iterator[FieldSpec]:
    """The fields of dataclass ``cls`` that carry a :class:`Spec`, in declaration order."""
    for f in dataclasses.fields(cls):
        spec = f.metadata.get(SPEC_KEY)
        if spec is None:
            continue
        default = f.default
        if default is dataclasses.MISSING and f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        yield FieldSpec(f.name, prefix + (spec.name or f.name), default, spec)


def check_fields(instance: Any, prefix: str = '') -> None:
    """Check every spec'd field of a dataclass instance (call it from ``__post_init__``).

    :raises InvalidParameterError: the first field that breaks its spec (name with
        ``prefix``, value, rule).
    """
    for entry in field_specs(type(instance), prefix):
        value = getattr(instance, entry.field)
        violated = entry.spec.violation(value)
        if violated is not None:
            raise InvalidParameterError(entry.name, value, violated)


def check_positive(instance: Any, names: Iterable[str]) -> None:
    """Each field ``names`` of ``instance`` a finite number > 0 (fields without a spec).

    :raises InvalidParameterError: the first that is not, named ``<class>.<field>``.
    """
    for name in names:
        value = getattr(instance, name)
        if not (_is_finite_number(value) and value > 0.0):
            raise InvalidParameterError(f'{type(instance).__name__}.{name}', value,
                                        'must be finite and > 0')


def require(ok: bool, name: str, value: Any, rule: str) -> None:
    """Raise :class:`InvalidParameterError` naming ``name``, ``value``, ``rule`` unless ok."""
    if not ok:
        raise InvalidParameterError(name, value, rule)


def shared(cls: Any, field_name: str, prefix: str = '') -> Any:
    """A dataclass field with the default and :class:`Spec` of ``cls.field_name``.

    For a node config that uses one of another dataclass' parameters (the winch driver uses
    ``actuator.radius``, the controller node the supervisor's timeouts): the bound stays
    written once, on ``cls``. ``prefix`` goes before the parameter name (``'actuator.'``).
    The field remembers its source (:func:`spec_source`), so a test can tell a shared spec
    from one written again.
    """
    source = {f.name: f for f in dataclasses.fields(cls)}[field_name]
    spec = source.metadata[SPEC_KEY]
    spec = dataclasses.replace(spec, name=prefix + (spec.name or field_name))
    return dataclasses.field(default=source.default,
                             metadata={SPEC_KEY: spec, SOURCE_KEY: (cls, field_name)})


def spec_source(cls: Any, field_name: str) -> tuple[Any, str] | None:
    """``(cls, field name)`` whose spec :func:`shared` gave ``cls.field_name``, else None."""
    return {f.name: f for f in dataclasses.fields(cls)}[field_name].metadata.get(SOURCE_KEY)


def build(cls: Any, values: Mapping[str, Any], prefix: str = '',
          given: Mapping[str, Any] | None = None) -> Any:
    """An instance of dataclass ``cls`` from parameter values by dotted name, without ROS.

    Each spec'd field takes ``values[prefix + name]`` or its default (a required one missing
    raises); ``given`` supplies the other fields. Lists become tuples where the default is
    a tuple. The ROS counterpart is ``tethered_uav_ros.ros.parameters.declare_config``.

    :raises InvalidParameterError: a value breaks its spec, or a required one is missing.
    """
    fixed = dict(given or {})
    kwargs: dict[str, Any] = {}
    for entry in field_specs(cls, prefix):
        if entry.field in fixed:
            continue
        if entry.name in values:
            value = values[entry.name]
            kwargs[entry.field] = tuple(value) if isinstance(value, list) else value
        elif entry.required:
            raise InvalidParameterError(entry.name, None, 'is required')
    return cls(**kwargs, **fixed)
