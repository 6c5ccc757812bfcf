"""scripts/launch_stack.sh, scripts/record_bag.sh and tools/mission.py.

The launcher is generic in its nodes, so it is tested with stand-in node modules written to
tmp (``--module-prefix``): plain Python processes that record their arguments, exit 0 on
SIGINT, ignore SIGINT and SIGTERM, or crash. record_bag.sh runs the real recorder node, and
the mission tool flies against a fake stack (services and topics of an in-process rclpy
node). Waits poll with deadlines; none of them is a timing assertion.
"""

import json
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from tethered_uav_ros.tools import mission

REPO_ROOT = Path(__file__).resolve().parents[1]
LAUNCH = REPO_ROOT / 'scripts' / 'launch_stack.sh'
RECORD = REPO_ROOT / 'scripts' / 'record_bag.sh'
# Bounds that only turn a hang into a failure on a loaded 2-core machine.
START_TIMEOUT_S = 20.0
EXIT_TIMEOUT_S = 30.0
POLL_S = 0.05

STAND_INS = {
    # Records its argv and ROS environment, then runs until SIGINT (exit 0).
    'well': '''
        import json, os, signal, sys, time
        out = os.environ['STAND_IN_DIR']
        me = sys.modules['__main__'].__spec__.name.split('.')[-1]
        try:
            print('stand-in up', flush=True)
            info = {'argv': sys.argv[1:], 'domain': os.environ.get('ROS_DOMAIN_ID'),
                    'range': os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE'),
                    'sigint': str(signal.getsignal(signal.SIGINT))}
            # Written last and renamed: the test sees a complete file once SIGINT is handled.
            with open(os.path.join(out, me + '.tmp'), 'w') as f:
                json.dump(info, f)
            os.rename(os.path.join(out, me + '.tmp'), os.path.join(out, me + '.json'))
            while True:
                time.sleep(0.02)
        except KeyboardInterrupt:
            print('stand-in got SIGINT', flush=True)
            open(os.path.join(out, me + '.sigint'), 'w').close()
    ''',
    # Imports without running anything, and defines no Node class.
    'plain': '''
        VALUE = 1
    ''',
    # Ignores SIGINT and SIGTERM: only SIGKILL ends it.
    'stubborn': '''
        import os, signal, time
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        open(os.path.join(os.environ['STAND_IN_DIR'], 'stubborn.json'), 'w').close()
        while True:
            time.sleep(0.02)
    ''',
    # Dies on its own once the others are up.
    'crasher': '''
        import os, sys, time
        out = os.environ['STAND_IN_DIR']
        deadline = time.monotonic() + 20.0
        while not os.path.exists(os.path.join(out, 'well.json')) and time.monotonic() < deadline:
            time.sleep(0.02)
        print('crasher: the last words', flush=True)
        sys.exit(7)
    ''',
    # Crashes at its first start only (a marker file remembers), then runs until SIGINT.
    'crash_once': '''
        import os, sys, time
        marker = os.path.join(os.environ['STAND_IN_DIR'], 'crash_once.crashed')
        if not os.path.exists(marker):
            open(marker, 'w').close()
            print('crash_once: crashing', flush=True)
            os._exit(9)
        open(os.path.join(os.environ['STAND_IN_DIR'], 'crash_once.json'), 'w').close()
        try:
            while True:
                time.sleep(0.02)
        except KeyboardInterrupt:
            pass
    ''',
}


@pytest.fixture
def stand_ins(tmp_path):
    """A package ``standins`` of stand-in nodes: well, well2, plain, stubborn, crasher."""
    package = tmp_path / 'pkg' / 'standins'
    package.mkdir(parents=True)
    (package / '__init__.py').write_text('')
    for name, body in STAND_INS.items():
        (package / f'{name}.py').write_text(textwrap.dedent(body))
    (package / 'well2.py').write_text(textwrap.dedent(STAND_INS['well']))
    out = tmp_path / 'out'
    out.mkdir()
    return tmp_path / 'pkg', out


def _launch_env(base_env: dict, stand_ins) -> dict:
    pkg, out = stand_ins
    env = dict(base_env)
    env['PYTHONPATH'] = os.pathsep.join([str(pkg), env.get('PYTHONPATH', '')])
    env['STAND_IN_DIR'] = str(out)
    return env


def _wait_for(condition, timeout_s: float = START_TIMEOUT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(POLL_S)
    return False


def ignoring_int_and_term() -> None:
    """``preexec_fn``: start the child with SIGINT and SIGTERM ignored, as a background job of
    a script, ``nohup`` or a service manager would (docs/launching.md: signals ignored at
    entry stay ignored, and bash cannot trap them)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


class Launcher:
    """scripts/launch_stack.sh as a subprocess; stderr in a file.

    ``ignore_signals`` starts it with SIGINT and SIGTERM ignored; ``own_group`` in a process
    group of its own (to signal the group).
    """

    def __init__(self, args, env, tmp_path: Path, ignore_signals: bool = False,
                 own_group: bool = False) -> None:
        self.stderr_path = tmp_path / 'launcher.err'
        with open(self.stderr_path, 'w') as err:
            self.process = subprocess.Popen(
                ['bash', str(LAUNCH), *args], cwd=REPO_ROOT, env=env, stdout=err, stderr=err,
                stdin=subprocess.DEVNULL, start_new_session=own_group,
                preexec_fn=ignoring_int_and_term if ignore_signals else None)

    def stderr(self) -> str:
        return self.stderr_path.read_text()

    def wait(self) -> int:
        try:
            return self.process.wait(timeout=EXIT_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            pytest.fail(f'launcher did not end:\n{self.stderr()}')


def _pids(run_dir: Path) -> dict[str, int]:
    """``name -> pid``; a line is ``NAME PID``, or ``NAME PID NODE...`` (the composed one)."""
    lines = (run_dir / 'pids').read_text().split('\n')
    return {parts[0]: int(parts[1]) for parts in (line.split() for line in lines if line)}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f'/proc/{pid}').exists() and 'zombie' not in Path(
        f'/proc/{pid}/status').read_text().lower()


@pytest.fixture
def cleanup_pids():
    """PIDs a failed test may leave behind; killed (only these) at the end."""
    pids: list[int] = []
    yield pids
    for pid in pids:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


def test_sigint_is_forwarded_and_nodes_get_args_logs_and_pid_file(
        isolated_ros_env, stand_ins, tmp_path, cleanup_pids):
    env = _launch_env(isolated_ros_env, stand_ins)
    env.pop('ROS_AUTOMATIC_DISCOVERY_RANGE')
    _, out = stand_ins
    run_dir = tmp_path / 'run'
    extra = tmp_path / 'extra.yaml'
    extra.write_text('/**:\n  ros__parameters:\n    x: 1\n')
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes',
                         'well well2', '--ns', 'flightA', '--run-dir', str(run_dir),
                         '--params', str(extra), '--timeout', '5'], env, tmp_path)
    assert _wait_for(lambda: (out / 'well.json').exists() and (out / 'well2.json').exists()), \
        launcher.stderr()
    pids = _pids(run_dir)
    cleanup_pids.extend(pids.values())
    assert set(pids) == {'well', 'well2'} and all(_alive(p) for p in pids.values())

    launcher.process.send_signal(signal.SIGINT)
    assert launcher.wait() == 0, launcher.stderr()
    assert not any(_alive(p) for p in pids.values())
    for name in ('well', 'well2'):
        assert (out / f'{name}.sigint').exists(), launcher.stderr()
        log = (run_dir / 'logs' / f'{name}.log').read_text()
        assert 'stand-in up' in log and 'stand-in got SIGINT' in log
        seen = json.loads((out / f'{name}.json').read_text())
        config = str(REPO_ROOT / 'config' / 'cable.yaml')
        base = str(REPO_ROOT / 'config' / 'base.yaml')
        assert seen['argv'] == ['--ros-args', '--params-file', base, '--params-file', config,
                                '--params-file', str(extra), '-r', '__ns:=/flightA']
        # Python's own SIGINT handler: the node did not inherit SIGINT ignored.
        assert 'default_int_handler' in seen['sigint']
        # The environment's domain is passed on; the range defaults to LOCALHOST.
        assert seen['domain'] == isolated_ros_env['ROS_DOMAIN_ID']
        assert seen['range'] == 'LOCALHOST'
    statuses = (run_dir / 'status').read_text().split()
    assert statuses == ['well', str(pids['well']), '0', 'well2', str(pids['well2']), '0'] or \
        statuses == ['well2', str(pids['well2']), '0', 'well', str(pids['well']), '0']


@pytest.mark.parametrize('sig, target', [(signal.SIGINT, 'pid'), (signal.SIGTERM, 'pid'),
                                         (signal.SIGINT, 'group')])
def test_launcher_stops_on_sigint_and_sigterm_even_when_its_parent_ignored_them(
        isolated_ros_env, stand_ins, tmp_path, cleanup_pids, sig, target):
    """Started with SIGINT and SIGTERM ignored (failed before the launcher restored them:
    it could not trap SIGINT and ran on), to its PID or to its process group."""
    env = _launch_env(isolated_ros_env, stand_ins)
    _, out = stand_ins
    run_dir = tmp_path / 'run'
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes',
                         'well well2', '--run-dir', str(run_dir), '--timeout', '5'], env,
                        tmp_path, ignore_signals=True, own_group=target == 'group')
    assert _wait_for(lambda: (out / 'well.json').exists() and (out / 'well2.json').exists()), \
        launcher.stderr()
    pids = _pids(run_dir)
    cleanup_pids.extend(pids.values())
    if target == 'group':
        os.killpg(launcher.process.pid, sig)
    else:
        launcher.process.send_signal(sig)
    assert launcher.wait() == 0, launcher.stderr()
    assert not any(_alive(p) for p in pids.values())
    for name in ('well', 'well2'):
        # Exactly one SIGINT each (a group signal reaches the launcher only), and the nodes
        # did not inherit SIGINT ignored.
        assert (out / f'{name}.sigint').exists(), launcher.stderr()
        assert 'default_int_handler' in json.loads((out / f'{name}.json').read_text())['sigint']


def test_a_node_ignoring_sigint_and_sigterm_is_killed_after_the_timeout(
        isolated_ros_env, stand_ins, tmp_path, cleanup_pids):
    env = _launch_env(isolated_ros_env, stand_ins)
    _, out = stand_ins
    run_dir = tmp_path / 'run'
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes',
                         'well stubborn', '--run-dir', str(run_dir), '--timeout', '1'],
                        env, tmp_path)
    assert _wait_for(lambda: (out / 'well.json').exists() and (out / 'stubborn.json').exists())
    pids = _pids(run_dir)
    cleanup_pids.extend(pids.values())
    # SIGTERM to the launcher is handled like SIGINT.
    launcher.process.send_signal(signal.SIGTERM)
    assert launcher.wait() == 1, launcher.stderr()
    stderr = launcher.stderr()
    assert 'escalating to SIGTERM' in stderr and 'escalating to SIGKILL' in stderr
    assert 'did not exit cleanly after the stop: stubborn (status 137)' in stderr
    assert not _alive(pids['stubborn'])
    assert (out / 'well.sigint').exists()
    assert f'well {pids["well"]} 0' in (run_dir / 'status').read_text()


def test_a_node_that_dies_stops_the_others_and_is_named_with_its_log_tail(
        isolated_ros_env, stand_ins, tmp_path, cleanup_pids):
    env = _launch_env(isolated_ros_env, stand_ins)
    _, out = stand_ins
    run_dir = tmp_path / 'run'
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes',
                         'well crasher well2', '--run-dir', str(run_dir), '--timeout', '5'],
                        env, tmp_path)
    assert launcher.wait() == 3, launcher.stderr()
    cleanup_pids.extend(_pids(run_dir).values())
    stderr = launcher.stderr()
    assert 'FAILED: node crasher died first (status 7)' in stderr
    assert 'crasher: the last words' in stderr
    assert (out / 'well.sigint').exists()
    assert not any(_alive(p) for p in _pids(run_dir).values())


def test_restart_n_restarts_a_crashed_node_a_bounded_number_of_times(
        isolated_ros_env, stand_ins, tmp_path, cleanup_pids):
    """On a vehicle (--restart 2): a node that keeps crashing is restarted twice, then the
    stack stops as without restarts, naming it and its restarts."""
    env = _launch_env(isolated_ros_env, stand_ins)
    run_dir = tmp_path / 'run'
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes',
                         'well crasher', '--run-dir', str(run_dir), '--timeout', '5',
                         '--restart', '2', '--restart-delay', '0'], env, tmp_path)
    assert launcher.wait() == 3, launcher.stderr()
    lines = (run_dir / 'pids').read_text().split()
    cleanup_pids.extend(int(pid) for pid in lines[1::2])
    stderr = launcher.stderr()
    assert 'restarting it in 0 s (1/2)' in stderr and 'restarting it in 0 s (2/2)' in stderr
    assert 'FAILED: node crasher died first (status 7 after 2 restart(s))' in stderr
    # One line per start of crasher (the last one is the current PID), each crash in the log.
    assert lines[0::2] == ['well', 'crasher', 'crasher', 'crasher'], lines
    assert (run_dir / 'logs' / 'crasher.log').read_text().count('the last words') == 3
    assert not any(_alive(int(p)) for p in lines[1::2])


def test_a_restarted_node_that_recovers_lets_the_stack_stop_cleanly(
        isolated_ros_env, stand_ins, tmp_path, cleanup_pids):
    env = _launch_env(isolated_ros_env, stand_ins)
    _, out = stand_ins
    run_dir = tmp_path / 'run'
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes',
                         'well crash_once', '--run-dir', str(run_dir), '--timeout', '5',
                         '--restart', '1', '--restart-delay', '0'], env, tmp_path)
    try:
        assert _wait_for(lambda: (out / 'crash_once.json').exists()
                         and (out / 'well.json').exists()), launcher.stderr()
    finally:
        launcher.process.send_signal(signal.SIGINT)
    assert launcher.wait() == 0, launcher.stderr()
    lines = (run_dir / 'pids').read_text().split()
    cleanup_pids.extend(int(pid) for pid in lines[1::2])
    assert 'restarted during the run: crash_once x1' in launcher.stderr()


def test_without_restart_the_default_stays_fail_stop(isolated_ros_env, stand_ins, tmp_path,
                                                     cleanup_pids):
    env = _launch_env(isolated_ros_env, stand_ins)
    run_dir = tmp_path / 'run'
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes',
                         'well crash_once', '--run-dir', str(run_dir), '--timeout', '5'],
                        env, tmp_path)
    assert launcher.wait() == 3, launcher.stderr()
    cleanup_pids.extend(_pids(run_dir).values())
    assert 'FAILED: node crash_once died first (status 9)' in launcher.stderr()


def test_composed_nodes_run_as_one_process_with_the_composition_command(
        isolated_ros_env, stand_ins, tmp_path, cleanup_pids):
    """--compose puts the named nodes of the set into one process ``composed`` (started where
    the first of them would be) running ``tethered_uav_ros.ros.composition`` on their modules
    with the shared arguments; the others stay apart. The stand-ins are no Node classes, so
    the composition exits 2 naming the first: the launcher names the process that died."""
    env = _launch_env(isolated_ros_env, stand_ins)
    _, out = stand_ins
    run_dir = tmp_path / 'run'
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes',
                         'well plain well2', '--compose', 'plain well2', '--run-dir',
                         str(run_dir), '--timeout', '5'], env, tmp_path)
    assert launcher.wait() == 3, launcher.stderr()
    pids = _pids(run_dir)
    cleanup_pids.extend(pids.values())
    assert list(pids) == ['well', 'composed'], pids
    # The composed process's line names the nodes it runs.
    assert f'composed {pids["composed"]} plain well2\n' in (run_dir / 'pids').read_text()
    log = (run_dir / 'logs' / 'composed.log').read_text()
    assert "node 'standins.plain'" in log and 'NODE_NAME' in log, log
    stderr = launcher.stderr()
    assert "composed='plain well2'" in stderr
    assert 'FAILED: node composed died first (status 2)' in stderr
    assert (out / 'well.sigint').exists()
    assert not any(_alive(p) for p in pids.values())


def test_the_launch_block_of_the_params_files_composes_and_separate_undoes_it(
        isolated_ros_env, stand_ins, tmp_path, cleanup_pids):
    """``compose`` and ``handoff`` of the ``/**/launch`` block, read from the stacked files
    (the last ``--params`` that has them wins over config/base.yaml's chain), start the
    composition with the handoff; ``--compose separate`` starts every node apart although
    the files compose. Two ``--params`` files both reach every node, in order."""
    env = _launch_env(isolated_ros_env, stand_ins)
    _, out = stand_ins
    compose = tmp_path / 'compose.yaml'
    compose.write_text('/**/launch:\n  ros__parameters:\n    compose: [plain, well2]\n'
                       '    handoff: [a/b, c]\n')
    other = tmp_path / 'other.yaml'
    other.write_text('/**:\n  ros__parameters:\n    x: 1\n')
    run_dir = tmp_path / 'composed'
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes',
                         'well plain well2', '--params', str(compose), '--params', str(other),
                         '--run-dir', str(run_dir), '--timeout', '5'], env, tmp_path)
    assert launcher.wait() == 3, launcher.stderr()
    cleanup_pids.extend(_pids(run_dir).values())
    assert list(_pids(run_dir)) == ['well', 'composed']
    assert "composed='plain well2' handoff='a/b c'" in launcher.stderr()
    command = (run_dir / 'logs' / 'composed.log').read_text()
    assert "node 'standins.plain'" in command, command

    # What the first launch's stand-in left must not answer for the second one.
    for left in out.glob('well*'):
        left.unlink()
    run_dir = tmp_path / 'separate'
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes',
                         'well well2', '--params', str(compose), '--params', str(other),
                         '--compose', 'separate', '--run-dir', str(run_dir), '--timeout', '5'],
                        env, tmp_path)
    # Both stand-ins up (their SIGINT handler installed) before the stop.
    assert _wait_for(lambda: (out / 'well.json').exists() and (out / 'well2.json').exists()
                     and len(_pids(run_dir)) == 2), launcher.stderr()
    pids = _pids(run_dir)
    cleanup_pids.extend(pids.values())
    assert list(pids) == ['well', 'well2'], pids
    assert "composed='none'" in launcher.stderr()
    seen = json.loads((out / 'well2.json').read_text())
    assert seen['argv'] == ['--ros-args', '--params-file', str(REPO_ROOT / 'config' / 'base.yaml'),
                            '--params-file', str(REPO_ROOT / 'config' / 'cable.yaml'),
                            '--params-file', str(compose), '--params-file', str(other), '-r',
                            '__ns:=/tether'], seen['argv']
    launcher.process.send_signal(signal.SIGINT)
    assert launcher.wait() == 0, launcher.stderr()


def test_usage_errors_exit_2(isolated_ros_env, tmp_path):
    for args, message in ((['no_such_config', '--no-setup'], "config 'no_such_config'"),
                          (['cable', '--no-setup', '--timeout', 'x'], '--timeout x'),
                          (['cable', '--no-setup', '--bogus'], "unknown argument '--bogus'"),
                          (['cable', '--no-setup', '--restart', '-1'], '--restart -1')):
        result = subprocess.run(['bash', str(LAUNCH), *args], env=isolated_ros_env,
                                capture_output=True, text=True, timeout=EXIT_TIMEOUT_S)
        assert result.returncode == 2 and message in result.stderr, (args, result.stderr)
    env = dict(isolated_ros_env, ROS_DOMAIN_ID='500')
    result = subprocess.run(['bash', str(LAUNCH), 'cable', '--no-setup', '--run-dir',
                             str(tmp_path / 'r')], env=env, capture_output=True, text=True,
                            timeout=EXIT_TIMEOUT_S)
    assert result.returncode == 2 and 'ROS_DOMAIN_ID=500' in result.stderr


def test_record_option_writes_recorder_params_for_the_namespace(
        isolated_ros_env, stand_ins, tmp_path, cleanup_pids):
    # A stand-in takes the recorder's place, so only the generated params file is checked.
    pkg, out = stand_ins
    (pkg / 'standins' / 'recorder.py').write_text(textwrap.dedent(STAND_INS['well']))
    env = _launch_env(isolated_ros_env, stand_ins)
    run_dir = tmp_path / 'run'
    launcher = Launcher(['cable', '--no-setup', '--module-prefix', 'standins', '--nodes', 'well',
                         '--run-dir', str(run_dir), '--record', 'tether/state', 'mavlink/armed',
                         'extra/topic:std_msgs/msg/String'], env, tmp_path)
    assert _wait_for(lambda: (out / 'recorder.json').exists() and (out / 'well.json').exists()), \
        launcher.stderr()
    cleanup_pids.extend(_pids(run_dir).values())
    launcher.process.send_signal(signal.SIGINT)
    assert launcher.wait() == 0, launcher.stderr()
    import yaml
    params = yaml.safe_load((run_dir / 'recorder.yaml').read_text())
    block = params['/tether/recorder']['ros__parameters']
    assert block == {'bag_path': str(run_dir / 'bag'),
                     'topics': ['tether/state', 'mavlink/armed', 'extra/topic'],
                     'types': ['sensor_msgs/msg/JointState', 'std_msgs/msg/Bool',
                               'std_msgs/msg/String'],
                     'qos_overrides': ['mavlink/armed=latched']}
    argv = json.loads((out / 'recorder.json').read_text())['argv']
    assert argv[-4:] == ['--params-file', str(run_dir / 'recorder.yaml'), '-r', '__ns:=/tether']


def test_a_refused_record_topic_exits_2_before_any_node_starts(
        isolated_ros_env, stand_ins, tmp_path):
    """A topic without a known type is refused before a node is started: none is left running
    (the recorder's params were written inside the start loop, after the nodes before it)."""
    pkg, out = stand_ins
    env = _launch_env(isolated_ros_env, stand_ins)
    run_dir = tmp_path / 'run'
    result = subprocess.run(['bash', str(LAUNCH), 'cable', '--no-setup', '--module-prefix',
                             'standins', '--nodes', 'well', '--run-dir', str(run_dir),
                             '--record', 'no/such_topic'], env=env, capture_output=True,
                            text=True, timeout=EXIT_TIMEOUT_S)
    assert result.returncode == 2, result.stderr
    assert "topic 'no/such_topic' has no default type" in result.stderr, result.stderr
    assert not (out / 'well.json').exists(), 'a node was started before the refusal'
    pids = run_dir / 'pids'
    assert not pids.exists() or not pids.read_text().strip(), pids.read_text()


# --------------------------------------------------------------------------------------------
# record_bag.sh with the real recorder node, and the mission against a fake stack
# --------------------------------------------------------------------------------------------

class FakeStack:
    """An in-process rclpy node in /tether with the stack's topics and services."""

    def __init__(self, refuse_arm: bool = False, landed: bool = False,
                 stall_after_s: float | None = None, operation: str | None = None) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from geometry_msgs.msg import TwistStamped
        from sensor_msgs.msg import Imu, JointState
        from std_msgs.msg import Bool, String
        from std_srvs.srv import SetBool, Trigger
        from trajectory_msgs.msg import JointTrajectory

        from tethered_uav_ros.ros.messages import joint_state
        from tethered_uav_ros.ros.qos import LATCHED, LATCHED_EVENTS, SENSOR

        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node('fake_stack', namespace='/tether', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.calls: list[str] = []
        self.engaged = False
        self.refuse_arm = refuse_arm
        # Landed: on the deck beside the anchor (height 0), the controller commanding no
        # thrust; else in the air at 2 m, 0.8 rad of elevation (1.43 m above the anchor).
        self.q = [0.3, 0.0, 0.0] if landed else [2.0, 0.8, 0.0]
        self.thrust_n = 0.0 if landed else 16.0
        self.stall_after_s = stall_after_s
        #: What the fake controller publishes on controller/error (link_length, elevation).
        self.tracking_error = [0.01, -0.02]
        self.refuse_offboard = False
        self.armed_at: float | None = None
        self.ticks = 0
        self.setpoints: list[JointState] = []
        self.trajectories: list[JointTrajectory] = []
        self._joint_state = joint_state
        self.state_pub = self.node.create_publisher(JointState, 'tether/state', SENSOR)
        self.imu_pub = self.node.create_publisher(Imu, 'mavlink/imu/raw', SENSOR)
        self.cmd_pub = self.node.create_publisher(TwistStamped, 'cmd/body_rate_thrust', SENSOR)
        self.error_pub = self.node.create_publisher(JointState, 'controller/error', SENSOR)
        self.armed_pub = self.node.create_publisher(Bool, 'mavlink/armed', LATCHED)
        self.mode_pub = self.node.create_publisher(String, 'mavlink/mode', LATCHED)
        self.diag_pub = self.node.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.Bool, self.String, self.Imu, self.TwistStamped = Bool, String, Imu, TwistStamped
        self.DiagnosticArray, self.DiagnosticStatus = DiagnosticArray, DiagnosticStatus
        self.KeyValue = KeyValue
        self.armed_pub.publish(Bool(data=False))
        self.mode_pub.publish(String(data='POSCTL'))
        self.node.create_service(SetBool, 'controller/engage', self._engage)
        self.node.create_service(Trigger, 'mavlink/set_offboard', self._offboard)
        self.node.create_service(SetBool, 'mavlink/arm', self._arm)
        self.node.create_subscription(JointState, 'reference/setpoint', self.setpoints.append,
                                      LATCHED)
        self.node.create_subscription(JointTrajectory, 'reference/trajectory',
                                      self.trajectories.append, LATCHED)
        self.node.create_timer(0.02, self._tick)
        self.node.create_timer(0.25, self._diagnostics)
        # The controller's operation phases (operation.enabled): 'nominal' walks them on the
        # requests, 'abort' aborts in the climb.
        self.operation = operation
        self._script: list[tuple[float, str]] = []
        if operation is not None:
            self.phase_pub = self.node.create_publisher(String, 'operation/phase',
                                                        LATCHED_EVENTS)
            self.landed_pub = self.node.create_publisher(Bool, 'operation/landed', LATCHED)
            self.phase_pub.publish(String(data='grounded'))
            self.landed_pub.publish(Bool(data=False))
            self.node.create_service(Trigger, 'operation/take_off', self._take_off)
            self.node.create_service(Trigger, 'operation/land', self._land)
            self.node.create_timer(0.05, self._play)

    def _take_off(self, _request, response):
        self.calls.append('take_off')
        phases = ['tension_up', 'thrust_ramp', 'climb']
        phases += ['abort_hold'] if self.operation == 'abort' else ['flight']
        self._schedule(phases)
        response.success, response.message = True, 'take-off requested'
        return response

    def _land(self, _request, response):
        self.calls.append('land')
        self._schedule(['approach', 'wait_window', 'descent', 'ramp_down', 'landed'])
        response.success, response.message = True, 'landing requested'
        return response

    def _schedule(self, phases):
        start = time.monotonic()
        self._script = [(start + 0.2 * (i + 1), phase) for i, phase in enumerate(phases)]

    def _play(self):
        while self._script and time.monotonic() >= self._script[0][0]:
            phase = self._script.pop(0)[1]
            self.phase_pub.publish(self.String(data=phase))
            if phase == 'landed':
                self.landed_pub.publish(self.Bool(data=True))

    def _diagnostics(self):
        """The counters the mission judges liveness by; frozen after ``stall_after_s``."""
        stalled = (self.stall_after_s is not None and self.armed_at is not None
                   and time.monotonic() - self.armed_at > self.stall_after_s)
        count = str(self.ticks if not stalled else 0)

        def status(name, **values):
            return self.DiagnosticStatus(name=name, values=[
                self.KeyValue(key=k, value=str(v)) for k, v in values.items()])
        self.diag_pub.publish(self.DiagnosticArray(status=[
            status('mavlink_bridge: command', commands_received=count, setpoints_sent=count,
                   command_state='fresh'),
            status('mavlink_bridge: link', rx_messages=count),
            status('estimator: estimate', published=count)]))

    def _engage(self, request, response):
        self.calls.append(f'engage({request.data})')
        self.engaged = request.data
        response.success, response.message = True, 'engaged' if request.data else 'stopped'
        return response

    def _offboard(self, _request, response):
        self.calls.append('set_offboard')
        if self.refuse_offboard:
            response.success, response.message = False, 'COMMAND_ACK denied'
            return response
        self.mode_pub.publish(self.String(data='OFFBOARD'))
        response.success, response.message = True, 'OFFBOARD'
        return response

    def _arm(self, request, response):
        self.calls.append(f'arm({request.data})')
        if request.data and self.refuse_arm:
            response.success, response.message = False, 'COMMAND_ACK denied'
            return response
        self.armed_pub.publish(self.Bool(data=request.data))
        if request.data:
            self.armed_at = time.monotonic()
        response.success, response.message = True, 'ack'
        return response

    def _tick(self):
        self.ticks += 1
        now = self.node.get_clock().now().to_msg()
        self.state_pub.publish(self._joint_state(now, ['link_length', 'elevation', 'azimuth'],
                                                 self.q, [0.0, 0.0, 0.0]))
        self.imu_pub.publish(self.Imu())
        if self.engaged:
            command = self.TwistStamped()
            command.twist.linear.z = self.thrust_n
            self.cmd_pub.publish(command)
            self.error_pub.publish(self._joint_state(now, ['link_length', 'elevation'],
                                                     self.tracking_error))

    def spin_while(self, process: subprocess.Popen, timeout_s: float, every=None) -> None:
        deadline = time.monotonic() + timeout_s
        while process.poll() is None and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=POLL_S)
            if every is not None:
                every(process)
        # Deliver what the process published last (the latched references).
        for _ in range(10):
            self.executor.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def _mission_config(tmp_path: Path) -> Path:
    config = tmp_path / 'mission.yaml'
    config.write_text(textwrap.dedent('''\
        /**:
          ros__parameters:
            link: {force_min: 1.0, force_max: 30.0}
        /**/mission:
          ros__parameters:
            engage_settle_s: 1.1
            setpoint_hold_s: 0.5
            period_s: 2.0
            waypoint_dt_s: 0.25
            progress_period_s: 0.5
            retry_delay_s: 0.1
            attempts: 2
            setpoint: {link_length: 2.5, elevation: 0.7, azimuth: 0.1, link_force: 6.0, yaw: 0.0}
        '''))
    return config


def _run_mission(stack: FakeStack, env: dict, tmp_path: Path, *args: str, every=None,
                 preexec_fn=None):
    command = [sys.executable, '-m', 'tethered_uav_ros.tools.mission', *args]
    with open(tmp_path / 'mission.out', 'w') as out:
        process = subprocess.Popen(command, cwd=REPO_ROOT, env=env, stdout=out,
                                   stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   preexec_fn=preexec_fn)
        stack.spin_while(process, EXIT_TIMEOUT_S, every)
    if process.poll() is None:
        process.kill()
        process.wait()
        pytest.fail('mission did not end:\n' + (tmp_path / 'mission.out').read_text())
    return process.returncode, (tmp_path / 'mission.out').read_text()


def test_mission_sequence_against_a_fake_stack(fake_stack, isolated_ros_env, tmp_path):
    """In the air at the end (1.43 m above the anchor): the mission holds and never disarms."""
    stack = fake_stack()
    result = tmp_path / 'result.json'
    status, output = _run_mission(stack, isolated_ros_env, tmp_path, '--config',
                                  str(_mission_config(tmp_path)), '--duration', '2.5',
                                  '--result', str(result))
    assert status == 0, output
    assert stack.calls == ['engage(True)', 'set_offboard', 'arm(True)'], output
    assert [list(s.name) for s in stack.setpoints] == 2 * [
        ['link_length', 'elevation', 'azimuth', 'link_force', 'yaw']]
    assert list(stack.setpoints[0].position) == [2.5, 0.7, 0.1, 6.0, 0.0]
    # The hold: where the reference is at the end, the trajectory's last point (the setpoint).
    assert list(stack.setpoints[1].position) == pytest.approx([2.5, 0.7, 0.1, 6.0, 0.0])
    (trajectory,) = stack.trajectories
    # (2.5 s - 0.5 s hold) / 0.25 s + 1 waypoints, starting at the setpoint.
    assert len(trajectory.points) == 9
    assert list(trajectory.points[0].positions) == pytest.approx([2.5, 0.7, 0.1, 6.0, 0.0])
    assert 'armed=True mode=OFFBOARD' in output and 'elevation=0.02' in output
    # The in-flight lines count the flight time against the duration (2.5 s, shown rounded).
    assert re.search(r'flight \d/2 s \(~\d s left\)', output), output
    assert 'ENDED AIRBORNE, NOT DISARMED (height 1.43 m > 0.15 m' in output, output
    assert 'success' in output
    assert json.loads(result.read_text()) == {
        'status': 0, 'reason': 'success', 'vehicle': mission.LEFT_HOLDING,
        'offboard_reentries': 0, 'operation_phases': []}


def test_mission_disarms_only_once_landed(fake_stack, isolated_ros_env, tmp_path):
    """On the deck with no thrust for landed.confirm_s: disarm, then disengage."""
    stack = fake_stack(landed=True)
    status, output = _run_mission(stack, isolated_ros_env, tmp_path, '--config',
                                  str(_mission_config(tmp_path)), '--duration', '2.5')
    assert status == 0, output
    assert stack.calls == ['engage(True)', 'set_offboard', 'arm(True)', 'arm(False)',
                           'engage(False)'], output
    assert 'landed (condition held' in output, output


def test_mission_fails_with_a_reason_when_arming_is_refused(fake_stack, isolated_ros_env,
                                                            tmp_path):
    stack = fake_stack(refuse_arm=True)
    status, output = _run_mission(stack, isolated_ros_env, tmp_path, '--config',
                                  str(_mission_config(tmp_path)), '--duration', '2.5')
    assert status == mission.EXIT_REFUSED, output
    assert "mavlink/arm(true) failed after 2 attempts: refused: 'COMMAND_ACK denied'" in output
    # Never armed: disengaged, and no disarm sent (the mission disarms a landed vehicle only).
    assert stack.calls == ['engage(True)', 'set_offboard', 'arm(True)', 'arm(True)',
                           'engage(False)']


def test_mission_fails_when_the_stack_stops_commanding(fake_stack, isolated_ros_env,
                                                       tmp_path):
    """Latched armed=True and mode=OFFBOARD stay, but the counters of /diagnostics stop: the
    flight fails (EXIT_STALLED) naming what stopped, and the vehicle is not disarmed."""
    stack = fake_stack(stall_after_s=1.0)
    status, output = _run_mission(stack, isolated_ros_env, tmp_path, '--config',
                                  str(_mission_config(tmp_path)), '--duration', '20')
    assert status == mission.EXIT_STALLED, output
    assert 'the flight stalled: no controller command reached the bridge for' in output
    assert 'arm(False)' not in stack.calls and 'ENDED AIRBORNE' in output, output


def test_mission_fails_naming_a_node_that_died(fake_stack, isolated_ros_env, tmp_path):
    """A node of the pids file dies in flight: exit EXIT_NODE_DIED naming it, no disarm."""
    stack = fake_stack()
    node = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)',
                             'tethered_uav_ros.nodes.controller'])
    pids = tmp_path / 'pids'
    pids.write_text(f'controller {node.pid}\n')

    def kill_in_flight(_process):
        if stack.armed_at is not None and node.poll() is None \
                and time.monotonic() - stack.armed_at > 0.5:
            node.kill()
            node.wait()
    try:
        status, output = _run_mission(stack, isolated_ros_env, tmp_path, '--config',
                                      str(_mission_config(tmp_path)), '--duration', '20',
                                      '--pids', str(pids), every=kill_in_flight)
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
    assert status == mission.EXIT_NODE_DIED, output
    assert f'node controller (pid {node.pid}) of the stack died' in output
    assert 'arm(False)' not in stack.calls, output
    # The controller is dead: the hold is the autopilot's failsafe, said so.
    assert 'the controller is dead or commands nothing' in output


def _ignoring_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM])
def test_mission_stops_on_a_signal_its_parent_ignored(fake_stack, isolated_ros_env, tmp_path,
                                                      signum):
    """Started with SIGINT and SIGTERM ignored and no stdin: the signal still ends it (130)
    through the safe ending (a hold, no disarm in the air)."""
    stack = fake_stack()
    sent = []

    def interrupt_in_flight(process):
        if not sent and stack.armed_at is not None and time.monotonic() - stack.armed_at > 0.5:
            process.send_signal(signum)
            sent.append(time.monotonic())
    status, output = _run_mission(stack, isolated_ros_env, tmp_path, '--config',
                                  str(_mission_config(tmp_path)), '--duration', '30',
                                  every=interrupt_in_flight, preexec_fn=_ignoring_sigint)
    assert sent, output
    assert status == mission.EXIT_INTERRUPTED, output
    assert 'interrupted: the safe ending runs' in output and 'ENDED AIRBORNE' in output
    assert 'arm(False)' not in stack.calls, output


def test_mission_times_out_without_a_stack(isolated_ros_env, tmp_path):
    # Status lines asked for (stderr is not a terminal here): the wait names what is missing.
    env = dict(isolated_ros_env, TETHERED_UAV_PROGRESS='lines')
    result = subprocess.run([sys.executable, '-m', 'tethered_uav_ros.tools.mission',
                             '--config', str(_mission_config(tmp_path)), '--stack-timeout',
                             '1'], cwd=REPO_ROOT, env=env, capture_output=True,
                            text=True, timeout=EXIT_TIMEOUT_S)
    assert result.returncode == mission.EXIT_TIMEOUT, result.stdout + result.stderr
    assert 'stack not ready after 1.0 s' in result.stdout
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith('mission: waiting for the stack: '), result.stderr
    assert 'still waiting for tether/state, mavlink/imu/raw, mavlink/armed' in last


def test_mission_parameters_and_trajectory_shape(tmp_path):
    params = mission.load_params(_mission_config(tmp_path), overrides={'duration_s': 4.5})
    assert params.setpoint['link_length'] == 2.5 and params.attempts == 2
    names, t, positions = mission.trajectory_waypoints(params)
    assert t[0] == 0.0 and t[-1] == pytest.approx(4.0) and np.all(np.diff(t) > 0)
    force = positions[:, names.index('link_force')]
    # Raised cosine of amplitude 2 N under the sin^4 envelope: 6 N at both ends, 6 N at the
    # full period (t = 2 s), at most 8 N, and above 6 N in between.
    assert force[0] == pytest.approx(6.0) and force[-1] == pytest.approx(6.0)
    assert force[list(t).index(2.0)] == pytest.approx(6.0)
    assert 6.0 < force.max() <= 8.0 + 1e-12
    azimuth = positions[:, names.index('azimuth')]
    # Figure-eight about the setpoint, within its amplitude, from and back to the setpoint
    # at rest: the envelope's sin^4 makes the first samples (and the last) ~(t/D)^4 small.
    assert 0.0 < azimuth.max() - 0.1 <= params.azimuth_amplitude_rad
    for name in ('link_force', 'elevation', 'azimuth'):
        values = positions[:, names.index(name)]
        assert values[0] == values[-1] == pytest.approx(params.setpoint[name])
        assert abs(values[1] - values[0]) < 1e-3 and abs(values[-2] - values[-1]) < 1e-3
    assert np.all(positions[:, names.index('link_length')] == 2.5)
    with pytest.raises(ValueError, match=r'engage_settle_s=0\.5: must be > 1 s'):
        mission.MissionParams(engage_settle_s=0.5)
    with pytest.raises(ValueError, match=r"unknown"):
        mission.load_params(None, overrides={'durration_s': 3.0})
    bounds = tmp_path / 'tight.yaml'
    bounds.write_text('/**:\n  ros__parameters:\n    link: {force_min: 1.0, force_max: 6.5}\n')
    with pytest.raises(ValueError, match=r'must lie in link.force_min..force_max'):
        mission.load_params(bounds)


def test_record_bag_sh_records_with_the_real_recorder_and_stops_cleanly(
        fake_stack, isolated_ros_env, tmp_path):
    from rosbags.rosbag2 import Reader

    stack = fake_stack()
    bag = tmp_path / 'bags' / 'flight'
    err_path = tmp_path / 'record.err'
    with open(err_path, 'w') as err:
        # Started with SIGINT and SIGTERM ignored (as by a script's background job): the
        # script must still stop on SIGINT (it did not before it restored them).
        process = subprocess.Popen(['bash', str(RECORD), str(bag), '--no-setup', 'tether/state',
                                    'mavlink/armed', 'mavlink/imu/raw'], cwd=REPO_ROOT,
                                   env=isolated_ros_env, stdout=err, stderr=err,
                                   stdin=subprocess.DEVNULL, preexec_fn=ignoring_int_and_term)
    deadline = time.monotonic() + START_TIMEOUT_S
    # The recorder reports itself in its log once its subscriptions exist; then let it get
    # a few messages of each stream.
    log = tmp_path / 'bags' / 'flight.log'
    while time.monotonic() < deadline and process.poll() is None and not (
            log.exists() and 'recording' in log.read_text()):
        stack.executor.spin_once(timeout_sec=POLL_S)
    # Then until the recorder's own counts (on /diagnostics) show every stream arrived: DDS
    # discovery of the recorder's subscriptions can take seconds on a loaded machine, so a
    # fixed wait is not a synchronisation.
    from diagnostic_msgs.msg import DiagnosticArray
    counts: dict[str, float] = {}

    def on_diagnostics(msg) -> None:
        for status in msg.status:
            for kv in status.values:
                if kv.key.endswith(' count'):
                    counts[kv.key[:-len(' count')]] = float(kv.value)

    stack.node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    streams = ('/tether/tether/state', '/tether/mavlink/imu/raw', '/tether/mavlink/armed')
    while time.monotonic() < deadline and process.poll() is None and not all(
            counts.get(topic, 0.0) > 0.0 for topic in streams):
        stack.executor.spin_once(timeout_sec=POLL_S)
    process.send_signal(signal.SIGINT)
    stack.spin_while(process, EXIT_TIMEOUT_S)
    code = process.poll()
    if code is None:
        # It did not stop: end the script and the recorder it started, then fail.
        pids = Path(f'{bag}.pids')
        recorders = [int(line.split()[1]) for line in pids.read_text().splitlines()
                     if line] if pids.exists() else []
        for pid in [process.pid, *recorders]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        process.wait()
    assert code == 0, err_path.read_text() + (log.read_text() if log.exists() else '')
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts['/tether/mavlink/armed'] == 1  # latched, published before the recorder
    assert counts['/tether/tether/state'] > 0 and counts['/tether/mavlink/imu/raw'] > 0
    assert 'closed' in log.read_text()
