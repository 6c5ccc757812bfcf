"""Every config file runs the whole node set; a broken shared value stops every node.

Each node is a real process on an isolated domain, started with the config file exactly as a
user would (``--ros-args --params-file config/<name>.yaml``); only the TCP/UDP ports are
overridden with free ones so the test cannot collide with anything else on the machine.
"""

from __future__ import annotations

import pytest
import yaml

from ros_testing import (STARTUP_TIMEOUT_S, DiagnosticsProbe, NodeProcess, port_overrides,
                         wait_until)
from tethered_uav_ros.core.params import config_path

CONFIGS = ('cable', 'bar', 'strut', 'passive_leash', 'fixed_cable', 'planar_imu_only')
NODES = ('sim', 'mavlink_bridge', 'winch_driver', 'gimbal_driver', 'imu_ingest', 'estimator',
         'controller')


@pytest.fixture
def probe(ros_domain_id):
    probe = DiagnosticsProbe()
    yield probe
    probe.close()


@pytest.mark.parametrize('config', CONFIGS)
def test_config_starts_every_node(config, isolated_ros_env, tmp_path, probe):
    ports = port_overrides()
    namespace = f'/stack_{config}'

    def ros_args(node):
        overrides = [arg for value in ports.get(node, []) for arg in ('-p', value)]
        return ['--params-file', str(config_path(config)), '-r', f'__ns:={namespace}',
                *overrides]

    started = [NodeProcess(node, isolated_ros_env, tmp_path, ros_args(node)) for node in NODES]
    try:
        all_seen = wait_until(lambda: all(probe.seen(node) for node in NODES)
                              or any(p.process.poll() is not None for p in started),
                              STARTUP_TIMEOUT_S)
        died = {p.module: p.output()[-2000:] for p in started if p.process.poll() is not None}
        assert not died, f'{config}: nodes died at start: {died}'
        missing = [node for node in NODES if not probe.seen(node)]
        assert all_seen and not missing, f'{config}: no /diagnostics from {missing}'
    finally:
        codes = {p.module: p.stop() for p in started}
    assert all(code == 0 for code in codes.values()), \
        f'{config}: exit codes after SIGINT {codes}: ' + str(
            {p.module: p.output()[-1500:] for p in started if codes[p.module] != 0})


#: A broken value per node, in config/cable.yaml: the nodes that model the system validate
#: the whole shared block (a cable with a negative minimum tension); the drivers and the IMU
#: ingest validate the entries they use. (node, block, dotted path, value, words of the rule)
BROKEN = [(node, '/**', 'link.force_min', -2.0, 'taut')
          for node in ('sim', 'mavlink_bridge', 'estimator', 'controller')] + [
    ('winch_driver', '/**', 'actuator.radius', -0.02, 'must lie in'),
    ('gimbal_driver', '/**/gimbal_driver', 'expected_rate_hz', -5.0, 'must lie in'),
    ('imu_ingest', '/**/imu_ingest', 'source_frame', 'ned', 'one of'),
]


def set_dotted(tree: dict, dotted: str, value) -> None:
    *parents, leaf = dotted.split('.')
    for key in parents:
        tree = tree.setdefault(key, {})
    tree[leaf] = value


def exit_output_of(node: str, block: str, name: str, value, env, tmp_path) -> str:
    """config/cable.yaml with ``name: value`` set in ``block``: the node must exit 2 at start;
    returns its output (the FATAL line)."""
    document = yaml.safe_load(config_path('cable').read_text())
    set_dotted(document.setdefault(block, {}).setdefault('ros__parameters', {}), name, value)
    edited = tmp_path / 'edited_cable.yaml'
    edited.write_text(yaml.safe_dump(document))
    process = NodeProcess(node, env, tmp_path, ['--params-file', str(edited)])
    code = process.wait(STARTUP_TIMEOUT_S)
    if code is None:
        process.stop()
        pytest.fail(f'{node} kept running with {name} = {value!r}')
    output = process.output()
    assert code == 2, f'{node}: exit code {code}: {output[-1500:]}'
    return output


@pytest.mark.parametrize('node, block, name, value, rule', BROKEN, ids=[b[0] for b in BROKEN])
def test_broken_file_makes_each_node_exit_2(node, block, name, value, rule, isolated_ros_env,
                                            tmp_path):
    output = exit_output_of(node, block, name, value, isolated_ros_env, tmp_path)
    assert name in output and str(value) in output and rule in output, output


@pytest.mark.parametrize('node', ['sim', 'gimbal_driver'])
def test_misspelled_parameter_makes_the_node_exit_2_naming_it(node, isolated_ros_env,
                                                              tmp_path):
    """ROS ignores a parameter no node declares; ours refuse it (a typo would otherwise leave
    the default in force silently, as ``autopilot_divider`` once was). The shared ``/**``
    system block stays allowed for every node (the first test starts them all with it)."""
    output = exit_output_of(node, f'/**/{node}', 'expected_rate_hzz', 100.0, isolated_ros_env,
                            tmp_path)
    assert 'unknown parameter' in output and 'expected_rate_hzz' in output, output
