"""A node's stop is bounded: ``run_node(..., stop_deadline_s=...)`` / ``watch_stop``.

rclpy's SIGTERM only shuts the context down (a running callback runs on) and its SIGINT's
KeyboardInterrupt ends neither C code nor a callback that catches it; a controller that did
not end ran through the launcher's SIGINT and SIGTERM stages until its SIGKILL (status 137)
in a fault flight. With a stop deadline the
process ends that long after the stop request, with :data:`EXIT_STOP_DEADLINE` and the stacks
of its threads on stderr. A real process: a node whose timer callback never returns gets
SIGINT while it runs.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

from tethered_uav_ros.ros.process import EXIT_STOP_DEADLINE, watch_stop

#: Generous bound for the child's start-up and exit on a loaded machine [s] (not a timing
#: claim: only how long the test waits before it reports a hang).
WAIT_S = 60.0

NODE = '''
import sys
import time

from rclpy.node import Node

from tethered_uav_ros.ros.process import run_node


class Stuck(Node):
    def __init__(self):
        super().__init__('stuck')
        self.create_timer(0.05, self.never_returns)

    def never_returns(self):
        print('in the callback', flush=True)
        while True:
            try:
                time.sleep(0.01)
            except KeyboardInterrupt:
                # As a callback stuck in C code: rclpy's SIGINT does not end it.
                pass


run_node(Stuck, ['--ros-args'], stop_deadline_s=float(sys.argv[1]))
print('run_node returned', flush=True)
'''


class FakeContext:
    """A context that shuts down when ``stop`` is set."""

    def __init__(self) -> None:
        self.stop = threading.Event()

    def ok(self) -> bool:
        return not self.stop.is_set()


def test_watch_stop_exits_only_after_the_deadline_from_the_stop_request(capfd):
    context, codes = FakeContext(), []
    exited = threading.Event()

    def exit_process(code: int) -> None:
        codes.append(code)
        exited.set()

    thread = watch_stop('node_x', 0.2, context, exit_process)
    # Running: no exit however long it runs (0.5 s here, more than the deadline).
    assert not exited.wait(0.5) and codes == []
    context.stop.set()
    assert exited.wait(WAIT_S) and codes == [EXIT_STOP_DEADLINE]
    thread.join(WAIT_S)
    err = capfd.readouterr().err
    assert 'node_x: still running 0.2 s after the stop request' in err
    # The stacks of the threads name where each was (here this test, waiting).
    assert 'test_watch_stop_exits_only_after_the_deadline' in err


def test_sigint_during_a_callback_that_never_returns_ends_the_node_at_its_deadline(
        tmp_path, isolated_ros_env):
    out, err = tmp_path / 'stuck.out', tmp_path / 'stuck.err'
    with open(out, 'w') as stdout, open(err, 'w') as stderr:
        proc = subprocess.Popen([sys.executable, '-c', NODE, '1.0'], env=isolated_ros_env,
                                stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + WAIT_S
        while 'in the callback' not in out.read_text() and time.monotonic() < deadline \
                and proc.poll() is None:
            time.sleep(0.05)
        assert 'in the callback' in out.read_text(), err.read_text()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = err.read_text()
    assert code == EXIT_STOP_DEADLINE, text
    assert 'Stuck: still running 1 s after the stop request' in text
    assert 'in never_returns' in text, text
    assert 'run_node returned' not in out.read_text()
