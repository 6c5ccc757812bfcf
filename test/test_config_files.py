"""The configuration files: shared values written once in ``config/base.yaml``.

Each ``config/<setup>.yaml`` is stacked on ``config/base.yaml`` (``core.params.params_files``):
the launchers pass both files, the later wins per parameter. What must hold:

- no setup file repeats a value of the base file (a copy would drift from it unseen);
- the project's own reading of the stack (:func:`load_parameter_file`) gives every node the
  values rcl gives it from the two ``--params-file`` arguments (checked against rclpy);
- every setup, stacked, still validates into its system parameters.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from tethered_uav_ros.core.params import (config_dir, flatten_parameters, load_parameter_file,
                                          load_system_params, params_file_args, params_files)

SETUPS = tuple(sorted(p.stem for p in config_dir().glob('*.yaml') if p.stem != 'base'))
NODES = ('sim', 'mavlink_bridge', 'winch_driver', 'gimbal_driver', 'imu_ingest', 'estimator',
         'controller')


def _blocks(name: str) -> dict:
    with open(config_dir() / f'{name}.yaml', encoding='utf-8') as stream:
        document = yaml.safe_load(stream) or {}
    return {key: flatten_parameters(block.get('ros__parameters', {}))
            for key, block in document.items()}


def test_every_setup_of_the_folder_is_listed():
    # The nine setups of the README; a new file must be added to the README's list too.
    assert SETUPS == ('bar', 'cable', 'deck', 'fixed_cable', 'passive_leash',
                      'planar_imu_only', 'slope30', 'slope50', 'strut')


@pytest.mark.parametrize('setup', SETUPS)
def test_no_setup_repeats_a_value_of_the_base_file(setup):
    base = _blocks('base')
    repeated = [f'{key}: {name} = {value!r}'
                for key, values in _blocks(setup).items()
                for name, value in values.items()
                if name in base.get(key, {}) and base[key][name] == value]
    assert not repeated, (f'config/{setup}.yaml repeats values of config/base.yaml (write '
                          f'them once, in base.yaml): {repeated}')


def test_the_base_file_stands_alone_and_a_setup_stands_on_it():
    base = config_dir() / 'base.yaml'
    assert params_files(base) == (base,)
    assert params_files(config_dir() / 'cable.yaml') == (base, config_dir() / 'cable.yaml')


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple, np.ndarray)) or isinstance(b, (list, tuple, np.ndarray)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return math.isclose(float(a), float(b), rel_tol=0.0, abs_tol=0.0)
    return a == b


@pytest.mark.parametrize('setup', SETUPS)
def test_the_projects_reading_of_the_stack_is_rcls(setup, isolated_ros_env):
    import rclpy
    from rclpy.node import Node

    context = rclpy.Context()
    rclpy.init(args=['--ros-args', *params_file_args(setup)], context=context)
    try:
        for node_name in NODES:
            node = Node(node_name, namespace='/tether', context=context,
                        automatically_declare_parameters_from_overrides=True)
            try:
                from_rcl = {name: parameter.value
                            for name, parameter in node.get_parameters_by_prefix('').items()
                            if name not in ('use_sim_time', 'start_type_description_service')}
            finally:
                node.destroy_node()
            ours = load_parameter_file(config_dir() / f'{setup}.yaml', node_name)
            assert set(from_rcl) == set(ours), (node_name, set(from_rcl) ^ set(ours))
            different = {name: (from_rcl[name], ours[name]) for name in ours
                         if not _same(from_rcl[name], ours[name])}
            assert not different, (setup, node_name, different)
    finally:
        rclpy.shutdown(context=context)


@pytest.mark.parametrize('setup', SETUPS)
def test_every_stacked_setup_validates(setup):
    params = load_system_params(config_dir() / f'{setup}.yaml')
    assert params.vehicle.mass_kg == 1.5
