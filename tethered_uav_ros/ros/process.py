"""Running a node executable: ``--help``, argument checks, start, spin, shutdown, exit codes.

:func:`run_node` is the Jazzy start / spin / shutdown pattern of every node of the package:

- ``-h`` / ``--help`` prints the usage and the parameter list (name, default, unit, rules,
  tunable or read-only) and exits 0 without starting ROS;
- a missing or unreadable params file, or one that is not valid YAML, ends with one line
  naming the file and the problem and exit code :data:`EXIT_INVALID_PARAMETER` (rcl would
  raise a traceback and exit 1);
- the ``-p name:=value`` arguments win over the params files (see
  :func:`tethered_uav_ros.ros.parameters.use_command_line`);
- an invalid parameter makes the process log one FATAL line naming the parameter, the value
  and the rule and exit with :data:`EXIT_INVALID_PARAMETER`; so does a parameter the node
  does not declare;
- SIGINT and SIGTERM end the spin cleanly with exit code 0; with ``stop_deadline_s`` the
  process ends at most that long after the stop request even when a callback or the
  clean-up hangs (:func:`watch_stop`: the stacks of its threads on stderr, exit code
  :data:`EXIT_STOP_DEADLINE`), before the launcher's escalation to SIGTERM and SIGKILL.
"""

from __future__ import annotations

import cProfile
import faulthandler
import functools
import inspect
import os
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

import rclpy
import yaml
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node

from tethered_uav_ros.ros.parameters import (ParameterEntry, ParameterError, parameters_help,
                                             undeclared_parameters, use_command_line)

#: Exit code of a node whose parameters are invalid (argparse's "usage error" code).
EXIT_INVALID_PARAMETER = 2

#: Longest wait [s] for rclpy's shutdown to complete after an error raised during it.
SHUTDOWN_RACE_WAIT_S = 0.5
#: ``spin_once`` timeout of the events loop [s]: how often the loop looks at the context
#: when nothing happens (an idle wake-up costs nothing measurable at 10 Hz).
DEFAULT_SPIN_TIMEOUT_S = 0.1
#: Environment variable: a directory to write each node's cProfile of its spin to.
PROFILE_DIR_ENV = 'TETHERED_UAV_PROFILE_DIR'
#: The executors :func:`run_node` offers.
EXECUTORS = ('single', 'events')
#: Exit code of a process that did not end within its stop deadline (:func:`watch_stop`).
EXIT_STOP_DEADLINE = 124
#: How often :func:`watch_stop` looks at the context [s].
STOP_POLL_S = 0.1


def _help_requested(argv: Sequence[str]) -> bool:
    """Whether ``-h`` / ``--help`` stands before the ROS arguments (``--ros-args``)."""
    user_args = list(argv)[:list(argv).index('--ros-args')] if '--ros-args' in argv else argv
    return '-h' in user_args or '--help' in user_args


def node_usage(name: str, node_factory: Callable, description: str | None = None,
               parameters: Iterable[ParameterEntry] = ()) -> str:
    """Usage text of a node executable: how to run it, what it does, its parameters."""
    doc = (description or node_factory.__doc__ or '').strip()
    text = (f'usage: {name} [-h] [--ros-args --params-file FILE | -p NAME:=VALUE ...]\n\n'
            f'{doc}\n\n')
    entries = tuple(parameters)
    if entries:
        return text + parameters_help(entries)
    return text + ('Parameters are declared with descriptions, units and ranges; an invalid '
                   'value makes the node exit with code 2 naming the parameter, the value and '
                   'the rule.')


def params_files(argv: Sequence[str]) -> list[str]:
    """The ``--params-file FILE`` arguments inside the ``--ros-args`` segments of ``argv``."""
    files, ros = [], False
    for index, arg in enumerate(argv):
        if arg == '--ros-args':
            ros = True
        elif arg == '--':
            ros = False
        elif ros and arg == '--params-file' and index + 1 < len(argv):
            files.append(argv[index + 1])
    return files


def params_file_problem(path: str) -> str | None:
    """Why rcl could not read params file ``path`` (one line), or None when it looks valid."""
    file = Path(path)
    if not file.is_file():
        return f'params file {path} does not exist (check the path)'
    try:
        document = yaml.safe_load(file.read_text(encoding='utf-8'))
    except OSError as exc:
        return f'params file {path} cannot be read: {exc.strerror}'
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        problem = getattr(exc, 'problem', None) or type(exc).__name__
        return f'params file {path} is not valid YAML: {problem}{where}'
    if document is not None and not isinstance(document, dict):
        return (f'params file {path} must map node names to blocks '
                "('/**:', '/**/node:', each with 'ros__parameters:')")
    return None


def _exit_invalid(name: str, text: str) -> None:
    print(f'{name}: {text}', file=sys.stderr)
    sys.exit(EXIT_INVALID_PARAMETER)


def shutting_down(wait_s: float) -> bool:
    """Whether the default context shuts down within ``wait_s`` [s]."""
    deadline = time.monotonic() + wait_s
    while rclpy.ok():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def tolerate_shutdown(callback: Callable[[Node], None]) -> Callable[[Node], None]:
    """Wrap a timer callback so a publish racing the SIGINT shutdown does not crash the node.

    rclpy's signal handler invalidates the context while a callback may be running; its next
    ``publish`` then raises ``RCLError`` ("publisher's context is invalid"), which would end
    the process with a traceback and exit code 1 instead of 0. Errors while the context is
    still valid propagate unchanged.
    """
    def wrapper(node: Node) -> None:
        try:
            callback(node)
        except Exception:
            if node.context.ok():
                raise

    wrapper.__name__, wrapper.__doc__ = callback.__name__, callback.__doc__
    return wrapper


def _callbacks(node: Node) -> list[Callable]:
    entities = list(node.subscriptions) + list(node.services) + list(node.timers)
    return [getattr(entity, 'callback', None) for entity in entities]


def needs_wait_set_executor(node: Node) -> bool:
    """Whether ``node`` needs a wait-set executor: a guard condition or a coroutine callback.

    The EventsExecutor refuses the first and never awaits the second (module docstring).
    """
    if list(node.guards):
        return True
    return any(inspect.iscoroutinefunction(cb) for cb in _callbacks(node) if cb is not None)


class ComposedProcess:
    """The nodes of one process and their executors (built by :meth:`build`)."""

    def __init__(self, nodes: Sequence[Node], spin_timeout_s: float = DEFAULT_SPIN_TIMEOUT_S
                 ) -> None:
        from rclpy.experimental import EventsExecutor
        self.nodes = list(nodes)
        self.spin_timeout_s = spin_timeout_s
        self.events = EventsExecutor()
        self.wait_set = SingleThreadedExecutor()
        self.on_events = [n for n in self.nodes if not needs_wait_set_executor(n)]
        self.on_wait_set = [n for n in self.nodes if needs_wait_set_executor(n)]
        for node in self.on_events:
            self.events.add_node(node)
        for node in self.on_wait_set:
            self.wait_set.add_node(node)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def describe(self) -> str:
        """One line: which node runs on which executor."""
        text = 'EventsExecutor (spin_once loop): ' + ', '.join(
            n.get_name() for n in self.on_events)
        if self.on_wait_set:
            text += '; SingleThreadedExecutor (own thread: guard conditions / coroutines): '
            text += ', '.join(n.get_name() for n in self.on_wait_set)
        return text

    def _spin_wait_set(self) -> None:
        try:
            while not self._stop.is_set() and rclpy.ok():
                self.wait_set.spin_once(timeout_sec=self.spin_timeout_s)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass

    def spin_once(self) -> None:
        """One round of the events loop (the wait-set thread runs by itself)."""
        if self.on_wait_set and self._thread is None:
            self._thread = threading.Thread(target=self._spin_wait_set,
                                            name='wait_set_executor', daemon=True)
            self._thread.start()
        self.events.spin_once(timeout_sec=self.spin_timeout_s)

    def spin(self) -> None:
        """Until the context shuts down (SIGINT / SIGTERM)."""
        while rclpy.ok():
            self.spin_once()

    def shutdown(self) -> None:
        """Stop the wait-set thread and the executors (the nodes stay)."""
        self._stop.set()
        if self._thread is not None:
            self.wait_set.wake()
            self._thread.join(timeout=2.0)
        self.wait_set.shutdown()
        self.events.shutdown()


def spin_until_stopped(spin: Callable[[], None]) -> None:
    """Run ``spin`` until SIGINT / SIGTERM shut the context down (a normal exit).

    A SIGINT that lands while the executor takes a message makes rclpy raise a plain
    RuntimeError ("Unable to convert call argument") from the context being shut down (seen
    with several sensor streams); that is still the requested shutdown. The signal handler
    may not have finished shutting the context down when the error surfaces (seen on a
    loaded machine), hence the wait before it counts as a real error.
    """
    try:
        spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:
        if not shutting_down(SHUTDOWN_RACE_WAIT_S):
            raise


def requested_stop(exc: BaseException) -> bool:
    """Whether ``exc``, raised between ``rclpy.init`` and the end of the spin, is a signal's stop.

    rclpy's handler is installed by ``rclpy.init``; a SIGINT / SIGTERM that lands while the
    nodes or their executor are still being built raises ``KeyboardInterrupt`` there, or
    shuts the context down under a half-built node so that its next publisher or timer
    raises. Both are the same stop as one during the spin (exit 0); any other error (and
    ``SystemExit``) is not.
    """
    if isinstance(exc, KeyboardInterrupt):
        return True
    return isinstance(exc, Exception) and shutting_down(SHUTDOWN_RACE_WAIT_S)


def watch_stop(name: str, deadline_s: float, context=None,
               exit_process: Callable[[int], None] = os._exit) -> threading.Thread:
    """End the process ``deadline_s`` [s] after its stop request if it is still running then.

    A daemon thread looks at ``context`` (default: rclpy's) every :data:`STOP_POLL_S`; once it
    is shut down (SIGINT / SIGTERM) the process has ``deadline_s`` to end: rclpy's SIGTERM
    lets a running callback run to its end, and its SIGINT (a KeyboardInterrupt) ends neither
    C code nor a callback that catches it. Still running then (a callback that does not
    return, a clean-up that hangs), the thread writes one line naming the node and the stacks
    of every thread to stderr, and calls ``exit_process`` with :data:`EXIT_STOP_DEADLINE`: the
    stop stays bounded, and the log shows where it hung.
    """
    context = rclpy.get_default_context() if context is None else context

    def watch() -> None:
        while context.ok():
            time.sleep(STOP_POLL_S)
        time.sleep(deadline_s)
        print(f'{name}: still running {deadline_s:g} s after the stop request; exiting with '
              f'code {EXIT_STOP_DEADLINE} without a clean shutdown. Where each thread was:',
              file=sys.stderr, flush=True)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        exit_process(EXIT_STOP_DEADLINE)

    thread = threading.Thread(target=watch, name='stop_deadline', daemon=True)
    thread.start()
    return thread


def _profiled(name: str, spin: Callable[[], None]) -> Callable[[], None]:
    """``spin`` under cProfile when :data:`PROFILE_DIR_ENV` names a directory.

    The profile of the spinning thread (every callback of the node) is written to
    ``<dir>/<name>.prof`` when the spin ends (``python -m pstats`` reads it). The times are
    the thread's CPU time (``time.thread_time``), so a node that waits for a core on a busy
    machine is not charged for the wait; cProfile times every Python call and slows the
    node: read the shares of its time, not its rates.
    """
    directory = os.environ.get(PROFILE_DIR_ENV, '')
    if not directory:
        return spin

    def profiled() -> None:
        profile = cProfile.Profile(time.thread_time)
        try:
            profile.runcall(spin)
        finally:
            Path(directory).mkdir(parents=True, exist_ok=True)
            profile.dump_stats(str(Path(directory) / f'{name}.prof'))

    return profiled


def run_node(node_factory: Callable[[], Node], args: Sequence[str] | None = None, *,
             node_name: str | None = None, description: str | None = None,
             parameters: Iterable[ParameterEntry] = (), executor: str = 'events',
             stop_deadline_s: float | None = None) -> None:
    """Start rclpy, build the node and spin it until SIGINT / SIGTERM (exit code 0).

    ``executor``: ``'events'`` (the default) spins a :class:`ComposedProcess` of the one
    node: the EventsExecutor loop, about a third of the SingleThreadedExecutor's cost per
    callback (``docs/launching.md``); a node with a guard condition or a coroutine callback
    (the MAVLink bridge) gets a SingleThreadedExecutor on a thread instead. ``'single'``
    spins with ``rclpy.spin`` (a SingleThreadedExecutor).

    Building the node validates its parameters; an invalid one (type, range, rule, or the
    core dataclass' ``ValueError``) is reported as a FATAL line
    ``"<node>: invalid parameter <name>=<value>: <rule>. Fix it in the params file ..."`` and the
    process exits with :data:`EXIT_INVALID_PARAMETER`.

    ``stop_deadline_s``: once the node is built, :func:`watch_stop` bounds the time from the
    stop request to the exit (None: unbounded, for a node whose clean-up must finish, such as
    the recorder closing its bag).
    """
    if executor not in EXECUTORS:
        raise ValueError(f'executor={executor!r}: must be one of {EXECUTORS}')
    name = node_name or getattr(node_factory, 'NODE_NAME', None) or node_factory.__name__
    argv = list(sys.argv[1:] if args is None else args)
    if _help_requested(argv):
        # Before rclpy.init: --help never starts ROS (the package-build test relies on it).
        print(node_usage(name, node_factory, description, parameters))
        sys.exit(0)
    for path in params_files(argv):
        problem = params_file_problem(path)
        if problem is not None:
            _exit_invalid(name, problem)
    use_command_line(argv)
    try:
        rclpy.init(args=args)
    except rclpy_implementation.RCLError as exc:
        # rcl's own argument and params-file errors: its first line names the cause.
        _exit_invalid(name, f'cannot start: {str(exc).splitlines()[0]}')
    node = composed = None
    try:
        node = _build_node(name, node_factory)
        if stop_deadline_s is not None:
            watch_stop(name, stop_deadline_s)
        composed = ComposedProcess([node]) if executor == 'events' else None
        spin_until_stopped(_profiled(name, functools.partial(rclpy.spin, node)
                                     if composed is None else composed.spin))
    except BaseException as exc:
        if not requested_stop(exc):
            raise
    finally:
        tear_down(composed, [] if node is None else [node])


def tear_down(composed: ComposedProcess | None, nodes: Sequence[Node]) -> None:
    """Stop the executors, destroy the nodes (the last built first) and shut rclpy down."""
    if composed is not None:
        composed.shutdown()
    for node in reversed(nodes):
        node.destroy_node()
    rclpy.try_shutdown()


def _build_node(name: str, node_factory: Callable[[], Node]) -> Node:
    """Build the node; exit :data:`EXIT_INVALID_PARAMETER` on an invalid or unknown parameter."""
    try:
        node = node_factory()
    except (ParameterError, InvalidParameterValueException, InvalidParameterTypeException,
            ValueError) as exc:
        rclpy.logging.get_logger(name).fatal(
            f'{name}: invalid parameter {exc}. Fix it in the params file (or the -p value).')
        rclpy.try_shutdown()
        sys.exit(EXIT_INVALID_PARAMETER)
    unknown = undeclared_parameters(node)
    if unknown:
        rclpy.logging.get_logger(name).fatal(
            f'{name}: unknown parameter(s) {", ".join(unknown)} in the params file: this node '
            f'does not declare them (a typo, or a block meant for another node?). Run '
            f'`{name} --help` for its parameters and fix the file.')
        node.destroy_node()
        rclpy.try_shutdown()
        sys.exit(EXIT_INVALID_PARAMETER)
    return node
