"""Each parameter's bound is written once: a node's spec of a core value is the core's own spec.

The nodes declare their parameters from dataclasses with specs (``core.specs.param``). Where
a node parameter sets a field of a ROS-free core dataclass (the supervisors' timeouts, the
observers' gains, the torque limit), the node's field must take the core field's spec with
``core.specs.shared`` instead of writing the bound again. What must hold, for every node
module and every core dataclass with specs that it imports:

- a node field whose parameter name is also a spec'd field of such a core dataclass is shared
  from one (not written again with ``param``);
- its spec equals the source's (description, unit, bounds, rules, tunable), and so does its
  default;
- no parameter name is declared twice in a node's ``--help`` list.
"""

from __future__ import annotations

import dataclasses
import importlib
import pkgutil

import pytest

import tethered_uav_ros.nodes
from tethered_uav_ros.core.specs import SPEC_KEY, Spec, field_specs, param, shared, spec_source

NODE_MODULES = sorted(f'tethered_uav_ros.nodes.{m.name}'
                      for m in pkgutil.iter_modules(tethered_uav_ros.nodes.__path__))
#: The lists ``--help`` prints, per node module that has one.
HELP_LISTS = {'tethered_uav_ros.nodes.controller': 'CONTROLLER_PARAMETERS',
              'tethered_uav_ros.nodes.estimator': 'ESTIMATOR_PARAMETERS'}


def _has_specs(cls) -> bool:
    return dataclasses.is_dataclass(cls) and isinstance(cls, type) and any(
        SPEC_KEY in f.metadata for f in dataclasses.fields(cls))


def _core_classes(module) -> list[type]:
    """The spec'd dataclasses ``module`` uses from outside ``nodes/`` and ``ros/``."""
    return [value for value in vars(module).values()
            if _has_specs(value) and value.__module__.startswith('tethered_uav_ros.')
            and not value.__module__.startswith(('tethered_uav_ros.nodes.',
                                                 'tethered_uav_ros.ros.'))]


def _node_classes(module) -> list[type]:
    return [value for value in vars(module).values()
            if _has_specs(value) and value.__module__ == module.__name__]


def _names(cls) -> dict[str, tuple[type, str]]:
    """Parameter name (without an owner's prefix) -> (class, field) of its spec'd fields."""
    return {entry.name: (cls, entry.field) for entry in field_specs(cls)}


def _without_name(spec: Spec) -> Spec:
    return dataclasses.replace(spec, name=None)


def violations(module) -> list[str]:
    """What breaks the rules of the module docstring in one node module."""
    core: dict[str, list[tuple[type, str]]] = {}
    for cls in _core_classes(module):
        for name, where in _names(cls).items():
            core.setdefault(name, []).append(where)
    found = []
    for cls in _node_classes(module):
        for entry in field_specs(cls):
            source = spec_source(cls, entry.field)
            label = f'{cls.__name__}.{entry.field} ({entry.name})'
            if source is None:
                if entry.name in core:
                    owners = [f'{c.__name__}.{f}' for c, f in core[entry.name]]
                    found.append(f'{label}: writes the spec of {owners} again (use shared)')
                continue
            owner, field_name = source
            origin = {f.name: f for f in dataclasses.fields(owner)}[field_name]
            if _without_name(entry.spec) != _without_name(origin.metadata[SPEC_KEY]):
                found.append(f'{label}: spec differs from {owner.__name__}.{field_name}')
            if entry.default != origin.default:
                found.append(f'{label}: default {entry.default!r} differs from '
                             f'{owner.__name__}.{field_name} ({origin.default!r})')
    return found


@pytest.mark.parametrize('module_name', NODE_MODULES)
def test_node_specs_of_core_values_are_the_core_specs(module_name):
    assert violations(importlib.import_module(module_name)) == []


@pytest.mark.parametrize('module_name', sorted(HELP_LISTS))
def test_no_parameter_is_declared_twice(module_name):
    entries = getattr(importlib.import_module(module_name), HELP_LISTS[module_name])
    names = [entry.name for entry in entries]
    assert sorted({n for n in names if names.count(n) > 1}) == []


def test_the_controller_and_estimator_share_the_bounds_of_their_cores():
    """The values that issue 13 found written twice now have one source each."""
    from tethered_uav_ros.nodes import controller, estimator
    expected = {
        (controller.ControllerSettings, 'rate_hz'): 'SupervisorConfig',
        (controller.ControllerTuning, 'estimate_timeout_s'): 'SupervisorConfig',
        (controller.ControllerTuning, 'transition_duration_s'): 'ReferenceConfig',
        (controller.ControllerTuning, 'torque_max_nm'): 'ActuatorLimits',
        (estimator.EstimatorTuning, 'imu'): 'StaleTimeouts',
        (estimator.EstimatorTuning, 'gap_horizon_s'): 'EstimatorSupervisorConfig',
        (estimator.GeneralObserverSettings, 'eps_s'): 'GeneralObserverConfig',
        (estimator.GeneralObserverSettings, 'attitude_kp_1_s'): 'AttitudeFilterConfig',
        (estimator.PlanarObserverSettings, 'eps_s'): 'PlanarObserverConfig',
    }
    for (cls, field_name), owner in expected.items():
        source = spec_source(cls, field_name)
        assert source is not None and source[0].__name__ == owner, (cls, field_name, source)


def test_the_check_finds_a_copied_and_a_disagreeing_spec():
    """The rules can fail: a node class that copies a core spec, and one that drifts."""
    import types

    from tethered_uav_ros.control.supervisor import SupervisorConfig

    @dataclasses.dataclass(frozen=True)
    class Copied:
        rate_hz: float = param(100.0, description='largest control rate', unit='Hz', min=1.0,
                               max=1000.0)

    @dataclasses.dataclass(frozen=True)
    class Drifted:
        rate_hz: float = shared(SupervisorConfig, 'rate_hz')

    # A shared field whose bound someone changed afterwards (dataclasses keep the metadata
    # read-only, so a new mapping replaces it).
    drifted = Drifted.__dataclass_fields__['rate_hz']
    drifted.metadata = types.MappingProxyType(
        {**drifted.metadata, SPEC_KEY: dataclasses.replace(drifted.metadata[SPEC_KEY],
                                                           max=500.0)})
    module = types.ModuleType('tethered_uav_ros.nodes.fake')
    for cls in (Copied, Drifted):
        cls.__module__ = module.__name__
        setattr(module, cls.__name__, cls)
    module.SupervisorConfig = SupervisorConfig
    found = violations(module)
    assert any('Copied.rate_hz' in text and 'again' in text for text in found), found
    assert any('Drifted.rate_hz' in text and 'differs' in text for text in found), found
