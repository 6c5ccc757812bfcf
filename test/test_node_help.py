"""``--help`` of every node lists exactly the parameters the node declares, with unit and rules.

Each node is built in-process from ``config/cable.yaml`` (free ports) and the names it
declared are compared with its ``--help`` list, so the help cannot drift from the node; the
executable's ``--help`` is then run without ROS and must show each of them with its unit and
its range (every rule of its spec). The same in-process start must log the node's one
start-up line, ``"<node>: <what it runs>; waiting for <inputs>"`` (or ``"; running"``), and
name in it everything the node waits for.
"""

from __future__ import annotations

import importlib
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tethered_uav_ros.core.params import params_file_args

REPO_ROOT = Path(__file__).resolve().parents[1]

#: Node module -> (node class, its --help entries, extra -p arguments for free ports).
NODES = {
    'winch_driver': ('WinchDriverNode', 'WINCH_PARAMETERS', ()),
    'gimbal_driver': ('GimbalDriverNode', 'GIMBAL_PARAMETERS', ()),
    'imu_ingest': ('ImuIngestNode', 'IMU_INGEST_PARAMETERS', ()),
    'mavlink_bridge': ('MavlinkBridgeNode', 'BRIDGE_PARAMETERS', ('connection_url',)),
    'sim': ('SimNode', 'SIM_PARAMETERS', ('winch.port', 'gimbal.port', 'px4.listen_port',
                                          'px4.remote_port')),
    'recorder': ('RecorderNode', 'RECORDER_PARAMETERS', ()),
    'controller': ('ControllerNode', 'CONTROLLER_PARAMETERS', ()),
    'estimator': ('EstimatorNode', 'ESTIMATOR_PARAMETERS', ()),
}


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def _port_args(names) -> list[str]:
    args = []
    for name in names:
        if name == 'connection_url':
            args += ['-p', f'connection_url:=udpin:127.0.0.1:{_free_port(socket.SOCK_DGRAM)}']
        elif name.startswith('px4.'):
            args += ['-p', f'{name}:={_free_port(socket.SOCK_DGRAM)}']
        else:
            args += ['-p', f'{name}:={_free_port(socket.SOCK_STREAM)}']
    return args


@pytest.mark.parametrize('module', sorted(NODES))
def test_help_lists_what_the_node_declares(module, isolated_ros_env, tmp_path, capfd):
    import rclpy
    from tethered_uav_ros.ros.parameters import use_command_line
    class_name, entries_name, ports = NODES[module]
    node_module = importlib.import_module(f'tethered_uav_ros.nodes.{module}')
    args = ['--ros-args', *params_file_args('cable'), *_port_args(ports)]
    if module == 'recorder':
        args += ['-p', f'bag_path:={tmp_path / "bag"}', '-p', 'topics:=[a]', '-p',
                 'types:=[std_msgs/msg/String]']
    use_command_line(args)
    rclpy.init(args=args)
    node = None
    try:
        node = getattr(node_module, class_name)()
        # rclpy's own parameters are not the node's.
        declared = set(node._parameters) - {'use_sim_time', 'start_type_description_service'}
        waiting_for = node.startup.waiting_for
        name = node.get_name()
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        use_command_line([])
    # rcutils logs to the process' stderr: the start-up line, once, with what it waits for.
    lines = [line for line in capfd.readouterr().err.splitlines() if f'{name}: ' in line
             and ('; waiting for ' in line or line.endswith('; running'))]
    assert len(lines) == 1, f'{module}: start-up lines {lines}'
    assert all(what in lines[0] for what in waiting_for), (lines[0], waiting_for)
    listed = [entry.name for entry in getattr(node_module, entries_name)]
    assert len(listed) == len(set(listed)), f'{module}: --help lists a name twice'
    assert set(listed) == declared, (f'{module}: declared but not listed '
                                     f'{sorted(declared - set(listed))}; listed but not '
                                     f'declared {sorted(set(listed) - declared)}')


@pytest.mark.parametrize('module', sorted(NODES))
def test_help_shows_each_parameter_with_its_unit_without_starting_ros(module,
                                                                      isolated_ros_env):
    env = dict(isolated_ros_env)
    # rclpy.init fails on a non-numeric domain id, so exit code 0 proves ROS was not started.
    env['ROS_DOMAIN_ID'] = 'not-a-number'
    result = subprocess.run([sys.executable, '-m', f'tethered_uav_ros.nodes.{module}', '--help'],
                            cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    node_module = importlib.import_module(f'tethered_uav_ros.nodes.{module}')
    entries = next(value for name, value in vars(node_module).items()
                   if name.endswith('_PARAMETERS'))
    for entry in entries:
        line = next((line for line in result.stdout.splitlines()
                     if line.startswith(f'  {entry.name} (')), None)
        assert line is not None, f'{module} --help lacks {entry.name}:\n{result.stdout}'
        assert f'[{entry.spec.unit}]' in line and ('tunable' in line or 'read-only' in line)
        assert entry.spec.rule_text() in line, f'{module} --help: {line} lacks its range'
