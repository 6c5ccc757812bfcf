"""Every config file runs the whole node set; a broken shared value stops every node.

Each node is a real process on an isolated domain, started with the config file exactly as a
user would (``--ros-args --params-file config/<name>.yaml``); only the TCP/UDP ports are
overridden with free ones so the test cannot collide with anything else on the machine.
"""

from __future__ import annotations

import math

import pytest
import yaml

from ros_testing import (STARTUP_TIMEOUT_S, DiagnosticsProbe, NodeProcess, port_overrides,
                         wait_until)
from tethered_uav_ros.core.params import config_path, load_params_document, params_file_args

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
        return [*params_file_args(config), '-r', f'__ns:={namespace}',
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
    document = load_params_document(config_path('cable'))
    set_dotted(document.setdefault(block, {}).setdefault('ros__parameters', {}), name, value)
    edited = tmp_path / 'edited_cable.yaml'
    edited.write_text(yaml.safe_dump(document))
    return _exit_2_output(node, ['--params-file', str(edited)], env, tmp_path)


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


def _exit_2_output(node: str, ros_args: list[str], env, tmp_path) -> str:
    """Start ``node`` with ``ros_args``; it must exit 2; return stdout + stderr."""
    process = NodeProcess(node, env, tmp_path, ros_args)
    code = process.wait(STARTUP_TIMEOUT_S)
    if code is None:
        process.stop()
        pytest.fail(f'{node} kept running with {ros_args}')
    output = process.all_output()
    assert code == 2, f'{node}: exit code {code}: {output[-1500:]}'
    return output


@pytest.mark.parametrize('order', ['before', 'after'])
def test_command_line_value_wins_over_the_params_file_node_block(order, isolated_ros_env,
                                                                 tmp_path):
    """config/cable.yaml sets expected_rate_hz in the /**/gimbal_driver block; rcl let that
    win over -p whatever the order (the invalid -5.0 ran with the file's 100.0)."""
    config = [*params_file_args('cable')]
    override = ['-p', 'expected_rate_hz:=-5.0']
    args = override + config if order == 'before' else config + override
    output = _exit_2_output('gimbal_driver', args, isolated_ros_env, tmp_path)
    assert 'expected_rate_hz=-5.0: must lie in [1.0, 1000.0]' in output, output


def test_a_valid_command_line_value_is_used_and_the_replacement_logged(isolated_ros_env,
                                                                       tmp_path):
    process = NodeProcess('gimbal_driver', isolated_ros_env, tmp_path,
                          [*params_file_args('cable'), '-p',
                           'expected_rate_hz:=50.0', '-p', 'port_url:=socket://127.0.0.1:9'])
    try:
        assert wait_until(lambda: 'waiting for' in process.output()
                          or process.process.poll() is not None, STARTUP_TIMEOUT_S)
    finally:
        code = process.stop()
    output = process.output()
    assert code == 0, output
    assert ('expected_rate_hz=50.0 from the command line (-p) replaces expected_rate_hz=100.0 '
            'of the params file') in output, output
    assert 'encoder board at 50 Hz' in output, output


def test_a_command_line_type_mismatch_exits_2_naming_the_rule(isolated_ros_env, tmp_path):
    output = _exit_2_output('controller', [*params_file_args('cable'), '-p',
                                           'rate_hz:=fast'], isolated_ros_env, tmp_path)
    assert "rate_hz='fast': must be a double" in output, output


@pytest.mark.parametrize('text, words', [
    ('/**:\n  ros__parameters:\n    link: [\n', 'is not valid YAML'),
    ('- a\n- b\n', 'must map node names to blocks')])
def test_a_broken_params_file_exits_2_with_one_line(text, words, isolated_ros_env, tmp_path):
    broken = tmp_path / 'broken.yaml'
    broken.write_text(text)
    output = _exit_2_output('winch_driver', ['--params-file', str(broken)], isolated_ros_env,
                            tmp_path)
    assert 'Traceback' not in output and f'{broken} {words}' in output, output
    assert len(output.strip().splitlines()) == 1, output


def test_a_missing_params_file_exits_2_with_one_line(isolated_ros_env, tmp_path):
    missing = tmp_path / 'no_such.yaml'
    output = _exit_2_output('sim', ['--params-file', str(missing)], isolated_ros_env, tmp_path)
    assert 'Traceback' not in output and f'{missing} does not exist' in output, output
    assert len(output.strip().splitlines()) == 1, output


def test_a_nan_mass_is_reported_with_its_name(isolated_ros_env, tmp_path):
    """``vehicle.mass: .nan`` was reported as 'vehicle.mass=None: is required'."""
    output = exit_output_of('mavlink_bridge', '/**', 'vehicle.mass', math.nan,
                            isolated_ros_env, tmp_path)
    assert 'vehicle.mass=nan: must be a finite number' in output, output
