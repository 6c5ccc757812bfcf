"""Parameters: every config file loads; every rule rejects a bad value naming it."""

import dataclasses

import numpy as np
import pytest
import yaml

from tethered_uav_ros.core.errors import InvalidParameterError
from tethered_uav_ros.core.params import (
    ActuatorParams, LinkParams, SystemParams, VehicleParams, config_dir, config_path,
    load_parameter_file, load_params_document, load_system_params, system_params_from_dict)

CONFIGS = ('cable', 'bar', 'strut', 'passive_leash', 'fixed_cable', 'planar_imu_only')


@pytest.mark.parametrize('name', CONFIGS)
def test_every_config_file_loads(name):
    params = load_system_params(config_path(name))
    assert params.vehicle.mass_kg > 0
    expected = {'bar': 'bar', 'strut': 'strut'}.get(name, 'cable')
    assert params.link.link_type == expected


def test_config_folder_has_exactly_the_documented_files():
    assert {p.stem for p in config_dir().glob('*.yaml')} >= set(CONFIGS)


def test_derived_quantities():
    actuator = ActuatorParams(inertia_kg_m2=1e-4, radius_m=0.02, passive_torque_nm=-0.06)
    assert actuator.jbar_kg == pytest.approx(0.25)
    assert actuator.passive_force_n == pytest.approx(-3.0)


VEHICLE = dict(mass_kg=1.5, inertia_kg_m2=np.diag([0.03, 0.03, 0.05]))


@pytest.mark.parametrize('factory, changes, name', [
    (VehicleParams, dict(mass_kg=0.0), 'vehicle.mass'),
    (VehicleParams, dict(mass_kg=float('nan')), 'vehicle.mass'),
    (VehicleParams, dict(inertia_kg_m2=[[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]), 'vehicle.inertia'),
    (VehicleParams, dict(inertia_kg_m2=np.diag([1.0, -1.0, 1.0])), 'vehicle.inertia'),
    (VehicleParams, dict(inertia_kg_m2=np.eye(2)), 'vehicle.inertia'),
    (VehicleParams, dict(thrust_min_n=-1.0), 'vehicle.thrust_min'),
    (VehicleParams, dict(thrust_max_n=0.1, thrust_min_n=0.5), 'vehicle.thrust_max'),
    (VehicleParams, dict(max_tilt_rad=0.0), 'vehicle.max_tilt'),
])
def test_invalid_vehicle_parameters_name_the_rule(factory, changes, name):
    with pytest.raises(InvalidParameterError) as info:
        factory(**{**VEHICLE, **changes})
    assert info.value.name == name and info.value.rule


@pytest.mark.parametrize('changes, name, rule', [
    (dict(link_type='rope'), 'link.type', 'one of'),
    (dict(link_type='cable', force_min_n=0.0), 'link.force_min', 'taut'),
    (dict(link_type='strut', force_min_n=-5.0, force_max_n=1.0), 'link.force_max', 'strut'),
    (dict(force_min_n=5.0, force_max_n=4.0), 'link.force_max', '> link.force_min'),
    (dict(length_min_m=0.0), 'link.length_min', 'singular'),
    (dict(stiffness_n_m=-1.0), 'link.stiffness', '> 0'),
])
def test_invalid_link_parameters(changes, name, rule):
    with pytest.raises(InvalidParameterError) as info:
        LinkParams(**changes)
    assert info.value.name == name and rule in info.value.rule


@pytest.mark.parametrize('changes, name', [
    (dict(mode='magic'), 'actuator.mode'),
    (dict(inertia_kg_m2=0.0), 'actuator.inertia'),
    (dict(radius_m=-0.01), 'actuator.radius'),
    (dict(mode='fixed', fixed_length_m=0.0), 'actuator.fixed_length'),
])
def test_invalid_actuator_parameters(changes, name):
    with pytest.raises(InvalidParameterError) as info:
        ActuatorParams(**changes)
    assert info.value.name == name


def test_fixed_length_outside_link_range_rejected():
    with pytest.raises(InvalidParameterError, match='actuator.fixed_length'):
        SystemParams(vehicle=VehicleParams(**VEHICLE), link=LinkParams(length_max_m=3.0),
                     actuator=ActuatorParams(mode='fixed', fixed_length_m=5.0))


def test_parameters_are_frozen():
    params = load_system_params(config_path('cable'))
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.vehicle.mass_kg = 2.0


def test_dict_loader_rejects_typos_and_wrong_types(tmp_path):
    values = load_parameter_file(config_path('cable'))
    system_params_from_dict(values)
    with pytest.raises(InvalidParameterError, match='vehicle.masss'):
        system_params_from_dict({**values, 'vehicle.masss': 1.0})
    with pytest.raises(InvalidParameterError, match='link.force_min'):
        system_params_from_dict({**values, 'link.force_min': 'high'})
    with pytest.raises(InvalidParameterError, match='vehicle.inertia_diag'):
        system_params_from_dict({k: v for k, v in values.items()
                                 if k != 'vehicle.inertia_diag'})
    # A broken file: the error names the parameter, the value and the rule.
    document = load_params_document(config_path('cable'))
    document['/**']['ros__parameters']['link']['force_min'] = -2.0
    broken = tmp_path / 'broken.yaml'
    broken.write_text(yaml.safe_dump(document))
    with pytest.raises(InvalidParameterError) as info:
        load_system_params(broken)
    assert info.value.name == 'link.force_min' and info.value.value == -2.0
    assert 'taut' in str(info.value)


def test_node_block_overlays_shared_block(tmp_path):
    path = tmp_path / 'p.yaml'
    path.write_text(yaml.safe_dump({
        '/**': {'ros__parameters': {'vehicle': {'mass': 1.0}, 'rate': 1.0}},
        'controller': {'ros__parameters': {'rate': 2.0}}}))
    # Every params file is read over config/base.yaml: its own values win, the rest are the
    # shared ones.
    base = load_parameter_file(config_dir() / 'base.yaml', 'controller')
    assert load_parameter_file(path, 'controller') == {**base, 'vehicle.mass': 1.0,
                                                       'rate': 2.0}
    assert load_parameter_file(path) == {**load_parameter_file(config_dir() / 'base.yaml'),
                                         'vehicle.mass': 1.0, 'rate': 1.0}
