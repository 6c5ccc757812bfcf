"""Helpers for tests that run nodes as real processes: start, observe, stop with SIGINT."""

from __future__ import annotations

from collections.abc import Sequence
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
#: A node must exit within this after SIGINT (rclpy shuts down in well under a second).
EXIT_TIMEOUT_S = 10.0
#: Node start-up (imports, CasADi model builds) takes 1-4 s each on 2 busy cores; a whole
#: node set started at once needs the sum.
STARTUP_TIMEOUT_S = 40.0


class NodeProcess:
    """``python -m tethered_uav_ros.nodes.<module> --ros-args ...``, output kept in files.

    ``params_text``, when given, is written to ``<tag>.yaml`` in ``log_dir`` and passed as
    ``--params-file`` after ``ros_args``. ``tag`` (default: the module) names the log and
    params files, so one test can start the same module more than once.
    """

    def __init__(self, module: str, env: dict, log_dir: Path, ros_args: Sequence[str] = (),
                 *, params_text: str | None = None, tag: str | None = None) -> None:
        self.module = module
        tag = tag or module
        self.stdout_path = log_dir / f'{tag}.out'
        self.stderr_path = log_dir / f'{tag}.err'
        command = [sys.executable, '-m', f'tethered_uav_ros.nodes.{module}', '--ros-args',
                   *ros_args]
        if params_text is not None:
            params_path = log_dir / f'{tag}.yaml'
            params_path.write_text(params_text)
            command += ['--params-file', str(params_path)]
        with open(self.stdout_path, 'w') as out, open(self.stderr_path, 'w') as err:
            self.process = subprocess.Popen(command, cwd=REPO_ROOT, env=env, stdout=out,
                                            stderr=err)

    def output(self) -> str:
        """What the node wrote to stderr (rclpy's log) so far."""
        return self.stderr_path.read_text()

    def stderr(self) -> str:
        """Same as :meth:`output`, for tests that name the stream."""
        return self.output()

    def stdout(self) -> str:
        """What the node printed to stdout so far (argparse usage, plain prints)."""
        return self.stdout_path.read_text()

    def all_output(self) -> str:
        """stdout then stderr, for messages that may go to either stream."""
        return self.stdout() + self.stderr()

    def alive(self) -> bool:
        return self.process.poll() is None

    def wait(self, timeout_s: float) -> int | None:
        """The exit code, or ``None`` if still running after ``timeout_s``."""
        try:
            return self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = EXIT_TIMEOUT_S) -> int:
        """Send ``sig``, then the exit code; SIGKILL and ``-9`` if it did not end in time."""
        if self.process.poll() is None:
            self.process.send_signal(sig)
        try:
            return self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            return -9

    def kill_if_running(self) -> None:
        """Clean-up for a test that failed early."""
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def wait_until(predicate, timeout_s: float, period_s: float = 0.05) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` passed; return the last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


class CommandProcess(NodeProcess):
    """Any command (an installed executable, a shell line) observed like a node.

    The node helpers above start ``python -m <module>`` from the repository; this starts
    ``command`` as given, with stdout and stderr in one log file so that the tail shows shell
    errors and the node's prints next to rclpy's log. :meth:`stop` sends SIGINT to the process
    itself, so a shell wrapper must ``exec`` the node for the node to receive it.
    """

    def __init__(self, name: str, command: list[str], env: dict, log_dir: Path,
                 cwd: Path) -> None:
        # NodeProcess.__init__ builds a ``python -m`` command; only its attributes are shared.
        self.module = name
        self.stderr_path = log_dir / f'{name}.log'
        # One log holds both streams, so stdout() and output() read the same file.
        self.stdout_path = self.stderr_path
        with open(self.stderr_path, 'w') as log:
            self.process = subprocess.Popen(command, cwd=cwd, env=env, stdout=log,
                                            stderr=subprocess.STDOUT)


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def port_overrides() -> dict:
    winch, gimbal = free_port(), free_port()
    px4_listen, px4_remote = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    return {
        'sim': [f'winch.port:={winch}', f'gimbal.port:={gimbal}',
                f'px4.listen_port:={px4_listen}', f'px4.remote_port:={px4_remote}'],
        'mavlink_bridge': [f'connection_url:=udpin:127.0.0.1:{px4_remote}'],
        'winch_driver': [f'port_url:=socket://127.0.0.1:{winch}'],
        'gimbal_driver': [f'port_url:=socket://127.0.0.1:{gimbal}'],
    }


class DiagnosticsProbe:
    """Collects the names of the statuses seen on /diagnostics."""

    def __init__(self) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        self.names: set[str] = set()
        self._lock = threading.Lock()
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('config_stack_probe', context=self.context)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 50)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except ExternalShutdownException:
            pass  # close() shut the context down while the executor waited

    def _on_diagnostics(self, msg) -> None:
        with self._lock:
            self.names.update(status.name for status in msg.status)

    def seen(self, node: str) -> bool:
        with self._lock:
            return any(name.startswith(node) for name in self.names)

    def close(self) -> None:
        import rclpy
        rclpy.try_shutdown(context=self.context)
        self.thread.join(timeout=2.0)


class RosProbe:
    """An in-process rclpy node with its own context and executor, observing a test's nodes.

    Subclasses add the subscriptions, publishers and clients a test needs. ``spin_until``
    is the only way a test waits: a condition polled with a deadline, never a bare sleep.
    """

    def __init__(self, name: str, wait_s: float, poll_s: float,
                 ready_s: float | None = None) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.wait_s, self.poll_s = wait_s, poll_s
        self.ready_s = wait_s if ready_s is None else ready_s
        self.diagnostics: dict[str, dict[str, str]] = {}

    def record_diagnostics(self) -> None:
        """Keep the newest key values of every /diagnostics status, plus ``_level`` and
        ``_message``, in :attr:`diagnostics` (and hand each status to :meth:`on_status`)."""
        from diagnostic_msgs.msg import DiagnosticArray
        from tethered_uav_ros.ros.qos import DIAGNOSTICS_QOS
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      DIAGNOSTICS_QOS)

    def _on_diagnostics(self, msg) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            values['_level'] = str(status.level[0])
            values['_message'] = status.message
            self.diagnostics[status.name] = values
            self.on_status(status.name, values)

    def on_status(self, name: str, values: dict[str, str]) -> None:
        """Called for every status received (a hook for subclasses)."""

    def spin_until(self, condition, timeout_s: float | None = None, action=None) -> bool:
        """Spin (calling ``action`` each round) until ``condition()`` or the deadline."""
        deadline = time.monotonic() + (self.wait_s if timeout_s is None else timeout_s)
        while time.monotonic() < deadline:
            if action is not None:
                action()
            self.executor.spin_once(timeout_sec=self.poll_s)
            if condition():
                return True
        return False

    def call(self, client, request, action=None, timeout_s: float | None = None):
        """Call a service once it is ready; the response (asserts that both happen)."""
        assert self.spin_until(client.service_is_ready, self.ready_s, action), \
            f'{client.srv_name} not available'
        future = client.call_async(request)
        assert self.spin_until(future.done, timeout_s, action), \
            f'{client.srv_name} did not answer'
        return future.result()

    def close(self) -> None:
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
