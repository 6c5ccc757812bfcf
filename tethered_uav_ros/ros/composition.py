"""Several node executables in one process, on the cheapest executor that serves each node.

usage: ``python -m tethered_uav_ros.ros.composition NODE [NODE ...] [--spin-timeout S]
[--handoff TOPIC,TOPIC | --handoff none] --ros-args --params-file FILE ... -r __ns:=/NS``

``NODE`` is the module name of a node of ``tethered_uav_ros.nodes`` (``imu_ingest``,
``estimator``, ``controller``, ``mavlink_bridge``, ...) or a dotted module path. The runner is
generic over the node classes: it imports each module, takes the :class:`rclpy.node.Node`
subclass whose ``NODE_NAME`` is the node's name (the class the module's ``main`` hands to
:func:`~tethered_uav_ros.ros.process.run_node`) and builds it with its own constructor, so
every node keeps its parameters (its block of the params file), topics, services,
diagnostics and exit codes, and stays startable alone. The nodes still talk over topics.

``--handoff imu/data,tether/state`` (default ``none``) also hands those topics from their
publisher to their subscribers in this process directly, in the publishing call, with the same
message object (:mod:`tethered_uav_ros.ros.handoff`; every topic is still published). The
launchers pass the ``handoff`` entry of the config's ``/**/launch`` block.

Executors (measured in this build of rclpy, ``docs/launching.md`` "Composed fast path"):

- ``rclpy.experimental.EventsExecutor`` costs about a third of a ``SingleThreadedExecutor``
  per callback. Its ``spin()`` busy-loops at 100 % CPU and dispatches nothing here, so the
  runner drives it with a loop of ``spin_once(timeout_sec=...)``. It dispatches timers,
  subscriptions, services, clients and the parameter services; it refuses guard conditions
  (``RuntimeError: Guard conditions not supported``) and does not run coroutine callbacks
  (an ``async def`` service callback is never awaited).
- A node that has a guard condition or a coroutine callback (the MAVLink bridge: its
  ``mavlink/arm`` and ``mavlink/set_offboard`` services wait for the ACK as coroutines woken by
  a guard condition) is spun by a ``SingleThreadedExecutor`` on a thread of its own in the same
  process; :func:`~tethered_uav_ros.ros.process.needs_wait_set_executor` decides, from the
  node's entities (:class:`~tethered_uav_ros.ros.process.ComposedProcess`).

Start-up and ending as :func:`~tethered_uav_ros.ros.process.run_node`: ``--help`` without
ROS; a bad params file, an invalid or undeclared parameter of any node end the process with
one FATAL line and exit code 2; SIGINT and SIGTERM end it with exit code 0 after every node
was destroyed (last built first).
"""

from __future__ import annotations

import importlib
import inspect
import sys
from typing import Sequence

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node

from tethered_uav_ros.ros.handoff import link_in_process
from tethered_uav_ros.ros.parameters import (ParameterError, undeclared_parameters,
                                             use_command_line)
from tethered_uav_ros.ros.process import (DEFAULT_SPIN_TIMEOUT_S, EXIT_INVALID_PARAMETER,
                                          ComposedProcess, needs_wait_set_executor,
                                          params_file_problem, params_files, requested_stop,
                                          spin_until_stopped, tear_down, watch_stop)

NODES_PACKAGE = 'tethered_uav_ros.nodes'
PROG = 'composition'


def node_class(name: str) -> type[Node]:
    """The node class of the node module ``name`` (``NODE_NAME`` equal to its last part).

    :raises ValueError: no such module, or it defines no such class.
    """
    module_name = name if '.' in name else f'{NODES_PACKAGE}.{name}'
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f'node {name!r}: no module {module_name} ({exc})') from exc
    wanted = module_name.rsplit('.', 1)[-1]
    for value in vars(module).values():
        if (inspect.isclass(value) and issubclass(value, Node) and value is not Node
                and value.__module__ == module.__name__
                and getattr(value, 'NODE_NAME', None) == wanted):
            return value
    raise ValueError(f'node {name!r}: {module_name} defines no Node subclass with '
                     f'NODE_NAME = {wanted!r}')


def split_arguments(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """``argv`` -> (the runner's own arguments, the ROS arguments from ``--ros-args`` on)."""
    argv = list(argv)
    if '--ros-args' in argv:
        index = argv.index('--ros-args')
        return argv[:index], argv[index:]
    return argv, []


def usage() -> str:
    """The ``--help`` text."""
    return (f'usage: python -m tethered_uav_ros.ros.composition NODE [NODE ...] '
            f'[--spin-timeout S] [--handoff TOPIC,TOPIC | none] [--ros-args ...]\n\n{__doc__}')


def _fatal(text: str) -> None:
    rclpy.logging.get_logger(PROG).fatal(text)


def main(argv: Sequence[str] | None = None) -> None:
    """Build the named nodes in one process and spin them (module docstring)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    own, ros_args = split_arguments(argv)
    if '-h' in own or '--help' in own:
        print(usage())
        sys.exit(0)
    spin_timeout_s = DEFAULT_SPIN_TIMEOUT_S
    if '--spin-timeout' in own:
        index = own.index('--spin-timeout')
        try:
            spin_timeout_s = float(own[index + 1])
            if not 0.0 < spin_timeout_s <= 1.0:
                raise ValueError
        except (IndexError, ValueError):
            print(f'{PROG}: --spin-timeout needs a number of seconds in (0, 1]',
                  file=sys.stderr)
            sys.exit(EXIT_INVALID_PARAMETER)
        del own[index:index + 2]
    handoff: list[str] = []
    if '--handoff' in own:
        index = own.index('--handoff')
        if index + 1 >= len(own) or own[index + 1].startswith('-'):
            print(f'{PROG}: --handoff needs topic names (comma-separated) or none',
                  file=sys.stderr)
            sys.exit(EXIT_INVALID_PARAMETER)
        value = own[index + 1]
        handoff = [] if value == 'none' else [t for t in value.split(',') if t]
        del own[index:index + 2]
    try:
        classes = [node_class(name) for name in own]
    except ValueError as exc:
        print(f'{PROG}: {exc}', file=sys.stderr)
        sys.exit(EXIT_INVALID_PARAMETER)
    if not classes:
        print(f'{PROG}: name at least one node (see --help)', file=sys.stderr)
        sys.exit(EXIT_INVALID_PARAMETER)
    for path in params_files(ros_args):
        problem = params_file_problem(path)
        if problem is not None:
            print(f'{PROG}: {problem}', file=sys.stderr)
            sys.exit(EXIT_INVALID_PARAMETER)
    use_command_line(ros_args)
    try:
        rclpy.init(args=['composition', *ros_args])
    except rclpy_implementation.RCLError as exc:
        print(f'{PROG}: cannot start: {str(exc).splitlines()[0]}', file=sys.stderr)
        sys.exit(EXIT_INVALID_PARAMETER)
    nodes: list[Node] = []
    status = 0
    composed = None
    try:
        for cls in classes:
            name = cls.NODE_NAME
            try:
                nodes.append(cls())
            except (ParameterError, InvalidParameterValueException,
                    InvalidParameterTypeException, ValueError) as exc:
                _fatal(f'{name}: invalid parameter {exc}. Fix it in the params file (or the -p '
                       'value).')
                status = EXIT_INVALID_PARAMETER
                return
            unknown = undeclared_parameters(nodes[-1])
            if unknown:
                _fatal(f'{name}: unknown parameter(s) {", ".join(unknown)} in the params file: '
                       f'this node does not declare them (a typo, or a block meant for another '
                       f'node?). Run `{name} --help` for its parameters and fix the file.')
                status = EXIT_INVALID_PARAMETER
                return
        logger = rclpy.logging.get_logger(PROG)
        try:
            links = link_in_process([n for n in nodes if not needs_wait_set_executor(n)],
                                    handoff)
        except ValueError as exc:
            _fatal(f'--handoff {",".join(handoff)}: {exc}. Hand off only the forward chain '
                   '(imu/data,tether/state).')
            status = EXIT_INVALID_PARAMETER
            return
        deadlines = [cls.STOP_DEADLINE_S for cls in classes if hasattr(cls, 'STOP_DEADLINE_S')]
        if deadlines:
            # The stop of the process is bounded by its slowest node's (run_node's for one).
            watch_stop(PROG, max(deadlines))
        composed = ComposedProcess(nodes, spin_timeout_s)
        logger.info(f'{PROG}: {len(nodes)} nodes in one process; {composed.describe()}; '
                    'handed off in the process: '
                    + ('; '.join(link.describe() for link in links) or 'none'))
        spin_until_stopped(composed.spin)
    except BaseException as exc:
        if not requested_stop(exc):
            raise
    finally:
        tear_down(composed, nodes)
        if status:
            sys.exit(status)


if __name__ == '__main__':
    main()
