"""Shared rclpy infrastructure of the nodes: QoS, validated parameters, start-up, diagnostics.

Every node of the package is built on this module:

- QoS profiles by role (``SENSOR``, ``COMMAND``, ``LATCHED``; ARCHITECTURE_BRIEF "QoS").
- :func:`declare_validated`: a parameter with a descriptor (description, unit, range) and a
  rule checked both for the params-file value at declaration and for every later change.
- :func:`run_node`: the Jazzy start / spin / shutdown pattern; an invalid parameter makes the
  process log one FATAL line naming the parameter, the value and the rule and exit with
  :data:`EXIT_INVALID_PARAMETER`.
- :class:`DeviceThread`: device I/O in its own thread (blocking reads, no polling timer).
- :class:`DiagnosticsPublisher` with :class:`RateMeter` and :class:`Staleness`.
- ``sensor_msgs/JointState`` and stamp helpers with a typed :class:`MalformedMessage`.
"""

from __future__ import annotations

import math
import sys
import threading
import time
import weakref
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, NamedTuple, Sequence

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from sensor_msgs.msg import JointState

from tethered_uav_ros.core.errors import InvalidParameterError
from tethered_uav_ros.core.params import (ACTUATOR_MODES, LINK_TYPES, STANDARD_GRAVITY_M_S2,
                                          ActuatorParams, LinkParams, SystemParams,
                                          VehicleParams, system_params_from_dict)

#: Sensor streams: keep-last 5, best effort, volatile (a late or lost sample is not resent).
SENSOR: QoSProfile = qos_profile_sensor_data
#: Sensor streams a node must not lose when it is briefly late and that it does not act on in
#: real time (the recorder): best effort and volatile like :data:`SENSOR`, with a deeper queue
#: (depth 50: 0.5 s of a 100 Hz stream). Depth does not enter QoS compatibility, so these
#: subscribers match every :data:`SENSOR` publisher. Not for a real-time consumer: the
#: estimator with it worked through stale backlogs and a SITL flight diverged.
SENSOR_BUFFERED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                             reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)
#: Commands: reliable, depth 1 (only the newest command matters).
COMMAND = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.VOLATILE)
#: Latched data a late joiner needs (active configuration): reliable, transient local, depth 1.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: Diagnostics: reliable so a monitor sees every status array; a few in flight at most.
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)

#: Exit code of a node whose parameters are invalid (argparse's "usage error" code).
EXIT_INVALID_PARAMETER = 2

#: diagnostic_msgs/DiagnosticStatus levels as ints (the message constants are 1-byte ``bytes``).
OK = int.from_bytes(DiagnosticStatus.OK, 'little')
WARN = int.from_bytes(DiagnosticStatus.WARN, 'little')
ERROR = int.from_bytes(DiagnosticStatus.ERROR, 'little')
STALE = int.from_bytes(DiagnosticStatus.STALE, 'little')

_INT64_MIN = -(2 ** 63)
_INT64_MAX = 2 ** 63 - 1


# --------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------

class ParameterError(Exception):
    """A parameter value that violates its rule (``name``, ``value``, ``rule``)."""

    def __init__(self, name: str, value: Any, rule: str) -> None:
        super().__init__(f'{name}={value!r}: {rule}')
        self.name = name
        self.value = value
        self.rule = rule


@dataclass(frozen=True)
class _Check:
    """The rules of one validated parameter, checked by the node's on-set callback."""

    choices: tuple[Any, ...] | None
    rule: Callable[[Any], bool] | None
    rule_text: str

    def violation(self, value: Any) -> str | None:
        """The violated rule's text, or None when ``value`` is valid."""
        if self.choices is not None and value not in self.choices:
            return _choices_text(self.choices)
        if self.rule is not None:
            try:
                valid = bool(self.rule(value))
            except (TypeError, ValueError, ArithmeticError):
                # A rule that cannot even evaluate the value (wrong shape, overflow) rejects it.
                valid = False
            if not valid:
                return self.rule_text
        return None


class _Registry:
    """The validated parameters of one node and its single on-set callback."""

    def __init__(self, node: Node) -> None:
        self.checks: dict[str, _Check] = {}
        node.add_on_set_parameters_callback(self.on_set)

    def on_set(self, parameters: list[Parameter]) -> SetParametersResult:
        for parameter in parameters:
            check = self.checks.get(parameter.name)
            if check is None:
                continue
            violated = check.violation(parameter.value)
            if violated is not None:
                return SetParametersResult(
                    successful=False,
                    reason=f'{parameter.name}={parameter.value!r} violates {violated}')
        return SetParametersResult(successful=True)


_REGISTRIES: weakref.WeakKeyDictionary[Node, _Registry] = weakref.WeakKeyDictionary()


def _choices_text(choices: tuple[Any, ...]) -> str:
    return f'must be one of {list(choices)}'


def _range_text(min: float | int | None, max: float | int | None) -> str:
    low = '-inf' if min is None else repr(min)
    high = 'inf' if max is None else repr(max)
    return f'must lie in [{low}, {high}]'


def _type_rule(default: Any, param_type: Parameter.Type | None) -> str:
    declared = param_type or Parameter.Type.from_parameter_value(default)
    type_name = declared.name.lower()
    if isinstance(default, float):
        return f'must be a {type_name} (write 100.0, not 100)'
    return f'must be of type {type_name}'


def declare_validated(node: Node, name: str, default: Any, description: str, unit: str, *,
                      min: float | int | None = None, max: float | int | None = None,
                      choices: Iterable[Any] | None = None,
                      rule: Callable[[Any], bool] | None = None,
                      rule_text: str | None = None,
                      read_only: bool = False,
                      param_type: Parameter.Type | None = None) -> Any:
    """Declare ``name`` with a descriptor and a validation rule; return its (valid) value.

    - ``description`` and ``unit`` form the descriptor's description (``'... [unit]'``).
    - ``min`` / ``max`` become a ``FloatingPointRange`` (float default) or ``IntegerRange``
      (int default), inclusive; rclpy enforces them at declaration and on change.
    - ``choices`` and ``rule`` (a predicate, described by ``rule_text``, else by its name) are
      checked by the node's single on-set callback, registered before the first declaration
      so the params-file value is checked as well.
    - ``param_type`` is needed only for an empty-array default (its type cannot be inferred).

    :raises ParameterError: the params-file value violates the type, range or rule.
    """
    registry = _REGISTRIES.get(node)
    if registry is None:
        registry = _Registry(node)
        _REGISTRIES[node] = registry
    choice_tuple = None if choices is None else tuple(choices)
    own_rule_text = '' if rule is None else (rule_text or rule.__name__)
    registry.checks[name] = _Check(choice_tuple, rule, own_rule_text)
    parts = []
    if min is not None or max is not None:
        parts.append(_range_text(min, max))
    if choice_tuple is not None:
        parts.append(_choices_text(choice_tuple))
    if own_rule_text:
        parts.append(own_rule_text)
    text = '; '.join(parts) if parts else 'must have the declared type'

    descriptor = ParameterDescriptor(description=f'{description} [{unit}]; {text}',
                                     read_only=read_only)
    if min is not None or max is not None:
        if isinstance(default, float):
            descriptor.floating_point_range = [FloatingPointRange(
                from_value=-math.inf if min is None else float(min),
                to_value=math.inf if max is None else float(max), step=0.0)]
        elif isinstance(default, int) and not isinstance(default, bool):
            descriptor.integer_range = [IntegerRange(
                from_value=_INT64_MIN if min is None else int(min),
                to_value=_INT64_MAX if max is None else int(max), step=0)]
        else:
            raise TypeError(f'declare_validated({name!r}): min/max need a float or int default, '
                            f'got {default!r}')
    # The raw params-file value is only reachable through this attribute; it lets the error
    # name the value the user wrote rather than the default.
    overrides = getattr(node, '_parameter_overrides', {})
    given = overrides[name].value if name in overrides else default
    try:
        if param_type is not None and len(default) == 0:
            _declare_typed_empty(node, name, param_type, descriptor, name in overrides)
        else:
            node.declare_parameter(name, default, descriptor)
    except InvalidParameterTypeException as exc:
        raise ParameterError(name, given, _type_rule(default, param_type)) from exc
    except InvalidParameterValueException as exc:
        # Name the rule that failed when it is ours; otherwise it was the descriptor's range.
        raise ParameterError(name, given,
                             registry.checks[name].violation(given) or text) from exc
    return node.get_parameter(name).value


def _declare_typed_empty(node: Node, name: str, param_type: Parameter.Type,
                         descriptor: ParameterDescriptor, overridden: bool) -> None:
    """Declare an array parameter whose default is empty (rclpy infers no type from ``[]``).

    Declared by type, rclpy leaves it uninitialised unless the params file sets it, so the
    empty default is set explicitly (which also runs the on-set validation on it) before the
    descriptor is made read-only.
    """
    if overridden:
        node.declare_parameter(name, param_type, descriptor)
        return
    writable = ParameterDescriptor(description=descriptor.description, read_only=False)
    node.declare_parameter(name, param_type, writable)
    result = node.set_parameters([Parameter(name, param_type, [])])[0]
    if not result.successful:
        raise InvalidParameterValueException(name, [], result.reason)
    descriptor.type = param_type.value
    node.set_descriptor(name, descriptor)


@dataclass(frozen=True)
class ParameterSpec:
    """One node parameter: default, descriptor text, unit and rule (see ``declare_validated``).

    All driver parameters are read-only: they define the device link, and changing one at
    runtime would need a reconnect.
    """

    name: str
    default: Any
    description: str
    unit: str
    min: float | int | None = None
    max: float | int | None = None
    choices: tuple[Any, ...] | None = None
    rule: Callable[[Any], bool] | None = None
    rule_text: str | None = None

    def __post_init__(self) -> None:
        if not self.name or not self.description:
            raise ValueError(f'ParameterSpec name={self.name!r}: needs a name and a description')
        if self.choices is not None and self.default not in self.choices:
            raise ValueError(f'ParameterSpec {self.name}: default={self.default!r} must be one '
                             f'of {list(self.choices)}')


def declare_parameters(node: Node, specs: Iterable[ParameterSpec]) -> dict[str, Any]:
    """Declare every spec with :func:`declare_validated`; return ``{name: value}``.

    :raises ParameterError: a params-file value violates its type, range or rule.
    """
    return {spec.name: declare_validated(
        node, spec.name, spec.default, spec.description, spec.unit, min=spec.min, max=spec.max,
        choices=spec.choices, rule=spec.rule, rule_text=spec.rule_text, read_only=True)
        for spec in specs}


def parameters_help(specs: Iterable[ParameterSpec]) -> str:
    """The parameter list of ``--help``: name, default, unit, range or choices, description."""
    lines = ['parameters (set with --ros-args --params-file FILE or -p name:=value):']
    for spec in specs:
        bounds = ''
        if spec.choices is not None:
            bounds = f', one of {list(spec.choices)}'
        elif spec.min is not None or spec.max is not None:
            low = '-inf' if spec.min is None else spec.min
            high = 'inf' if spec.max is None else spec.max
            bounds = f', in [{low}, {high}]'
        lines.append(f'  {spec.name} (default {spec.default!r} [{spec.unit}]{bounds})')
        lines.append(f'      {spec.description}')
    return '\n'.join(lines)


class ReconnectBackoff:
    """Exponential backoff of reconnection attempts between ``min_s`` and ``max_s`` [s].

    Each failure doubles the delay up to ``max_s``; a success resets it, so a device that
    comes back is picked up within ``max_s`` and a missing one costs one attempt per ``max_s``.
    """

    def __init__(self, min_s: float, max_s: float) -> None:
        if not (math.isfinite(min_s) and math.isfinite(max_s) and 0.0 < min_s <= max_s):
            raise ValueError(f'min_s={min_s!r}, max_s={max_s!r}: need 0 < min_s <= max_s, '
                             'both finite')
        self._min_s = float(min_s)
        self._max_s = float(max_s)
        self._delay_s = self._min_s
        self.next_attempt_s = -math.inf
        self.failures = 0

    def ready(self, now_s: float) -> bool:
        """True when an attempt is due."""
        return now_s >= self.next_attempt_s

    def failure(self, now_s: float) -> float:
        """Record a failed attempt (or a lost link) at ``now_s``; return the delay [s]."""
        delay_s = self._delay_s
        self.next_attempt_s = now_s + delay_s
        self._delay_s = min(2.0 * self._delay_s, self._max_s)
        self.failures += 1
        return delay_s

    def success(self) -> None:
        """Record a successful connection: the next failure retries after ``min_s``."""
        self._delay_s = self._min_s
        self.next_attempt_s = -math.inf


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


class DeviceThread:
    """Run a node's device I/O in its own daemon thread instead of an executor timer.

    rclpy's executor costs about 0.5-1 ms of CPU per timer callback on the 2-core reference
    machine (measured: an empty 100 Hz timer is 8-11 % of a core, a sleeping Python thread
    at 500 Hz 2-3 %), so a driver that polled its port every few milliseconds spent most of
    its CPU in the executor. A ``DeviceThread`` calls ``step()`` back to back; ``step`` is
    expected to block on the device (a read with a timeout, a ``select``) or to sleep until its
    next deadline, and may publish (rclpy publishers are thread-safe). Everything ``step``
    shares with executor callbacks must be guarded by :attr:`lock`.

    An exception from ``step`` is logged (throttled, naming the node and the cause) and
    counted in :attr:`errors`; the loop goes on after ``error_pause_s``, so a driver bug never
    silently stops the device stream. The loop ends when :meth:`stop` is called or the
    node's context shuts down.
    """

    def __init__(self, node: Node, name: str, step: Callable[[], None], *,
                 error_pause_s: float = 0.05) -> None:
        if not (math.isfinite(error_pause_s) and error_pause_s >= 0.0):
            raise ValueError(f'error_pause_s={error_pause_s!r}: must be finite and >= 0')
        self.lock = threading.RLock()
        self.errors = 0
        self._node = node
        self._step = step
        self._error_pause_s = error_pause_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f'{node.get_name()}.{name}',
                                        daemon=True)

    @property
    def running(self) -> bool:
        """The thread was started and has not ended."""
        return self._thread.is_alive()

    def start(self) -> None:
        """Start the loop (once)."""
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ask the loop to end and wait up to ``timeout_s`` for the current ``step``."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    @property
    def stopping(self) -> bool:
        """:meth:`stop` was called (a blocking ``step`` may check this to return early)."""
        return self._stop.is_set()

    def wait(self, timeout_s: float) -> bool:
        """Sleep up to ``timeout_s`` [s] inside ``step``; :meth:`stop` ends it at once.

        Returns :attr:`stopping` (True: return from ``step`` without new device work).
        """
        return self._stop.wait(max(0.0, timeout_s))

    def _run(self) -> None:
        while not self._stop.is_set() and self._node.context.ok():
            try:
                self._step()
            except Exception as exc:  # noqa: BLE001 - reported, counted, and the loop goes on
                if self._stop.is_set() or not self._node.context.ok():
                    return
                self.errors += 1
                self._node.get_logger().error(
                    f'{self._node.get_name()}: device loop error {type(exc).__name__}: {exc} '
                    f'({self.errors} so far); continuing. This is a bug: please report it '
                    'with the node log.', throttle_duration_sec=5.0)
                self._stop.wait(self._error_pause_s)


def _help_requested(argv: Sequence[str]) -> bool:
    """Whether ``-h`` / ``--help`` stands before the ROS arguments (``--ros-args``)."""
    user_args = list(argv)[:list(argv).index('--ros-args')] if '--ros-args' in argv else argv
    return '-h' in user_args or '--help' in user_args


def node_usage(name: str, node_factory: Callable, description: str | None = None,
               parameters: Iterable['ParameterSpec'] = ()) -> str:
    """Usage text of a node executable: how to run it, what it does, its parameters."""
    doc = (description or node_factory.__doc__ or '').strip()
    text = (f'usage: {name} [-h] [--ros-args --params-file FILE | -p NAME:=VALUE ...]\n\n'
            f'{doc}\n\n')
    specs = tuple(parameters)
    if specs:
        return text + parameters_help(specs)
    return text + ('Parameters are declared with descriptions, units and ranges; an invalid '
                   'value makes the node exit with code 2 naming the parameter, the value and '
                   'the rule.')


#: Longest wait [s] for rclpy's shutdown to complete after an error raised during it.
SHUTDOWN_RACE_WAIT_S = 0.5


def _shutting_down(wait_s: float) -> bool:
    """Whether the default context shuts down within ``wait_s`` [s]."""
    deadline = time.monotonic() + wait_s
    while rclpy.ok():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


#: Parameter prefixes a node may receive without declaring them: rclpy's own QoS overrides.
_FOREIGN_PARAMETER_PREFIXES = ('qos_overrides.',)


def undeclared_parameters(node: Node) -> list[str]:
    """Names given to ``node`` (params file, ``-p``) that it did not declare, sorted.

    ROS ignores them silently, so a misspelled name leaves the default in force without a
    word. The shared system parameters (``/**`` block: gravity, vehicle, link, actuator) are
    exempt: every node receives them, and only the nodes that model the system declare them.
    """
    given = getattr(node, '_parameter_overrides', {})
    return sorted(name for name in given
                  if not node.has_parameter(name) and name not in SYSTEM_PARAMETERS
                  and not name.startswith(_FOREIGN_PARAMETER_PREFIXES))


def run_node(node_factory: Callable[[], Node], args: Sequence[str] | None = None, *,
             node_name: str | None = None, description: str | None = None,
             parameters: Iterable['ParameterSpec'] = ()) -> None:
    """Start rclpy, build the node and spin it until SIGINT / SIGTERM (exit code 0).

    Building the node validates its parameters; an invalid one (type, range, rule, or the
    core dataclass' ``ValueError``) is reported as a FATAL line
    ``"<node>: invalid parameter <name>=<value>: <rule>. Fix it in the params file."`` and the
    process exits with :data:`EXIT_INVALID_PARAMETER`.
    """
    name = node_name or getattr(node_factory, 'NODE_NAME', None) or node_factory.__name__
    argv = list(sys.argv[1:] if args is None else args)
    if _help_requested(argv):
        # Before rclpy.init: --help never starts ROS (the package-build test relies on it).
        print(node_usage(name, node_factory, description, parameters))
        sys.exit(0)
    rclpy.init(args=args)
    try:
        node = node_factory()
    except (ParameterError, InvalidParameterValueException, InvalidParameterTypeException,
            ValueError) as exc:
        rclpy.logging.get_logger(name).fatal(
            f'{name}: invalid parameter {exc}. Fix it in the params file.')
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
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        # SIGINT / SIGTERM: rclpy's signal handler shut the context down; a normal exit.
        pass
    except RuntimeError:
        # A SIGINT that lands while the executor takes a message makes rclpy raise a plain
        # RuntimeError ("Unable to convert call argument") from the context being shut down
        # (seen with several sensor streams); that is still the requested shutdown, so it
        # ends with exit code 0. The signal handler may not have finished shutting the
        # context down when the error surfaces (seen on a loaded machine), hence the wait.
        if not _shutting_down(SHUTDOWN_RACE_WAIT_S):
            raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


# --------------------------------------------------------------------------------------------
# Diagnostics
# --------------------------------------------------------------------------------------------

class StatusReport(NamedTuple):
    """What a status provider returns: level, one-line message, key values."""

    level: int
    message: str
    values: Mapping[str, Any]


StatusProvider = Callable[[], tuple[int, str, Mapping[str, Any]]]


def _format_value(value: Any) -> str:
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)


class DiagnosticsPublisher:
    """Publishes ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics`` every ``period_s``.

    Each registered provider becomes one ``DiagnosticStatus`` named ``'<name>: <task>'``.
    """

    def __init__(self, node: Node, name: str, hardware_id: str, period_s: float = 1.0) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f'period_s={period_s!r}: must be finite and > 0')
        self._node = node
        self.name = name
        self.hardware_id = hardware_id
        self._providers: list[tuple[str, StatusProvider]] = []
        self._publisher = node.create_publisher(DiagnosticArray, '/diagnostics', DIAGNOSTICS_QOS)
        self._timer = node.create_timer(period_s, self.publish)

    def add(self, task: str, provider: StatusProvider) -> None:
        """Register ``provider`` (``() -> (level, message, {key: value})``) as ``task``."""
        self._providers.append((task, provider))

    def collect(self) -> list[DiagnosticStatus]:
        """Evaluate every provider (a failing provider reports ERROR instead of raising)."""
        statuses = []
        for task, provider in self._providers:
            try:
                level, message, values = provider()
            except Exception as exc:  # noqa: BLE001 - a diagnostics bug must not stop the node
                level, message, values = ERROR, f'status provider failed: {exc!r}', {}
            statuses.append(DiagnosticStatus(
                level=bytes([int(level)]), name=f'{self.name}: {task}', message=message,
                hardware_id=self.hardware_id,
                values=[KeyValue(key=str(k), value=_format_value(v)) for k, v in values.items()]))
        return statuses

    def publish(self) -> None:
        """Publish one array now (the timer calls this every period)."""
        msg = DiagnosticArray()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        msg.status = self.collect()
        self._publisher.publish(msg)


class RateMeter:
    """Messages per second over a sliding window of ``window_s`` (monotonic time)."""

    def __init__(self, window_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f'window_s={window_s!r}: must be finite and > 0')
        self._window_s = window_s
        self._clock = clock
        self._times: deque[float] = deque()
        self.count = 0

    def tick(self, now_s: float | None = None) -> None:
        """Record one message."""
        self._times.append(self._clock() if now_s is None else now_s)
        self.count += 1

    def rate_hz(self, now_s: float | None = None) -> float:
        """Messages in the last window divided by the window [Hz]."""
        now = self._clock() if now_s is None else now_s
        while self._times and self._times[0] <= now - self._window_s:
            self._times.popleft()
        return len(self._times) / self._window_s


class Staleness:
    """Age of the last message against ``timeout_s``: STALE when older or never received."""

    def __init__(self, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0.0):
            raise ValueError(f'timeout_s={timeout_s!r}: must be finite and > 0')
        self.timeout_s = timeout_s
        self._clock = clock
        self._last_s: float | None = None

    def mark(self, now_s: float | None = None) -> None:
        """Record the arrival of a message."""
        self._last_s = self._clock() if now_s is None else now_s

    def age_s(self, now_s: float | None = None) -> float:
        """Seconds since the last message (``inf`` if none yet)."""
        if self._last_s is None:
            return math.inf
        return (self._clock() if now_s is None else now_s) - self._last_s

    def level(self, now_s: float | None = None) -> int:
        """``STALE`` when the age exceeds the timeout, else ``OK``."""
        return STALE if self.age_s(now_s) > self.timeout_s else OK


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------

class MalformedMessage(Exception):
    """A received message that cannot be used (missing names, bad lengths, non-finite)."""


def stamp_to_seconds(stamp: Time) -> float:
    """``builtin_interfaces/Time`` -> float seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(t_s: float) -> Time:
    """Float seconds -> ``builtin_interfaces/Time`` (nanoseconds rounded, carried into sec)."""
    if not math.isfinite(t_s):
        raise ValueError(f't_s={t_s!r}: must be finite')
    sec = math.floor(t_s)
    nanosec = int(round((t_s - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec += 1
        nanosec -= 1_000_000_000
    return Time(sec=int(sec), nanosec=nanosec)


def _as_stamp(stamp: Time | float) -> Time:
    return stamp if isinstance(stamp, Time) else seconds_to_stamp(float(stamp))


def joint_state(stamp: Time | float, names: Sequence[str], position: Sequence[float] = (),
                velocity: Sequence[float] = (), effort: Sequence[float] = (),
                frame_id: str = '') -> JointState:
    """Build a ``sensor_msgs/JointState``; each value array is empty or one value per name."""
    for field, values in (('position', position), ('velocity', velocity), ('effort', effort)):
        if len(values) not in (0, len(names)):
            raise ValueError(f'{field} has {len(values)} values for {len(names)} names '
                             f'{list(names)}: must be empty or one per name')
    msg = JointState()
    msg.header.stamp = _as_stamp(stamp)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = [float(v) for v in position]
    msg.velocity = [float(v) for v in velocity]
    msg.effort = [float(v) for v in effort]
    return msg


class JointValue(NamedTuple):
    """One joint's entries; None where the message's array is empty."""

    position: float | None
    velocity: float | None
    effort: float | None


_JOINT_FIELDS = ('position', 'velocity', 'effort')


def joint_values(msg: JointState, names: Sequence[str],
                 required: Sequence[str] = ('position',)) -> dict[str, JointValue]:
    """The entries of ``names`` in ``msg`` (other names are ignored).

    :param required: fields (``position`` / ``velocity`` / ``effort``) that must be present.
    :raises MalformedMessage: a name is missing, an array is neither empty nor one per name,
        a required field is empty, or a requested value is not finite.
    """
    n = len(msg.name)
    arrays = {}
    for field in _JOINT_FIELDS:
        values = getattr(msg, field)
        if len(values) not in (0, n):
            raise MalformedMessage(f'JointState {field} has {len(values)} values for {n} names')
        if field in required and len(values) == 0:
            raise MalformedMessage(f'JointState {field} is empty but required')
        arrays[field] = values
    index = {name: i for i, name in enumerate(msg.name)}
    missing = [name for name in names if name not in index]
    if missing:
        raise MalformedMessage(f'JointState lacks names {missing} (has {list(msg.name)})')
    result = {}
    for name in names:
        entries = []
        for field in _JOINT_FIELDS:
            values = arrays[field]
            if len(values) == 0:
                entries.append(None)
                continue
            value = float(values[index[name]])
            if not math.isfinite(value):
                raise MalformedMessage(f'JointState {field} of {name!r} is {value!r}')
            entries.append(value)
        result[name] = JointValue(*entries)
    return result


# --------------------------------------------------------------------------------------------
# The shared system parameters (the '/**' block of config/*.yaml)
# --------------------------------------------------------------------------------------------

# Defaults of the optional parameters are the dataclasses' own (mass and inertia are required,
# so the vehicle instance here only supplies the limits' defaults).
_VEHICLE = VehicleParams(1.0, ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
_LINK = LinkParams()
_ACTUATOR = ActuatorParams()
_CHOICES = {'link.type': LINK_TYPES, 'actuator.mode': ACTUATOR_MODES}
#: Dotted name -> (default, description, unit). ``None`` defaults are required in the file.
SYSTEM_PARAMETERS = {
    'gravity': (STANDARD_GRAVITY_M_S2, 'gravity magnitude g (world -g e3)', 'm/s^2'),
    'vehicle.mass': (None, 'vehicle mass m_R', 'kg'),
    'vehicle.inertia_diag': (None, 'J_R diagonal (xx, yy, zz) in F_R (FLU)', 'kg m^2'),
    'vehicle.inertia_offdiag': ([0.0, 0.0, 0.0], 'J_R off-diagonal (xy, xz, yz)', 'kg m^2'),
    'vehicle.thrust_min': (_VEHICLE.thrust_min_n, 'minimum collective thrust', 'N'),
    'vehicle.thrust_max': (_VEHICLE.thrust_max_n, 'maximum collective thrust', 'N'),
    'vehicle.max_tilt': (_VEHICLE.max_tilt_rad, 'planning limit of the tilt of z_R', 'rad'),
    'vehicle.max_body_rate': (_VEHICLE.max_body_rate_rad_s, 'planning limit of |omega_R|',
                              'rad/s'),
    'link.type': (_LINK.link_type, 'link type', f'one of {LINK_TYPES}'),
    'link.force_min': (_LINK.force_min_n, 'lower bound of f_L (positive = tension)', 'N'),
    'link.force_max': (_LINK.force_max_n, 'upper bound of f_L', 'N'),
    'link.length_min': (_LINK.length_min_m, 'shortest usable link', 'm'),
    'link.length_max': (_LINK.length_max_m, 'longest usable link', 'm'),
    'link.stiffness': (_LINK.stiffness_n_m, 'link stiffness (simulator)', 'N/m'),
    'link.damping': (_LINK.damping_n_s_m, 'link damping (simulator)', 'N s/m'),
    'actuator.mode': (_ACTUATOR.mode, 'link actuator', f'one of {ACTUATOR_MODES}'),
    'actuator.inertia': (_ACTUATOR.inertia_kg_m2, 'winch inertia J_W', 'kg m^2'),
    'actuator.radius': (_ACTUATOR.radius_m, 'winch drum radius r_W', 'm'),
    'actuator.passive_torque': (_ACTUATOR.passive_torque_nm, 'passive torque tau_W\'', 'N m'),
    'actuator.fixed_length': (_ACTUATOR.fixed_length_m, 'length of a fixed link', 'm'),
    'actuator.max_torque': (_ACTUATOR.max_torque_nm, 'winch torque bound', 'N m'),
}


def declare_system_parameters(node: Node) -> SystemParams:
    """Declare the shared system parameters on ``node`` and build :class:`SystemParams`.

    Names as in :data:`tethered_uav_ros.core.params.SYSTEM_PARAMETER_NAMES` (read-only: the
    physical system does not change in flight). ``vehicle.mass`` and ``vehicle.inertia_diag``
    have no default and must be in the params file.

    :raises ParameterError: a missing required value, a wrong type, or a violated rule of
        the core dataclasses (the message names the parameter, the value and the rule).
    """
    values = {}
    for name, (default, description, unit) in SYSTEM_PARAMETERS.items():
        if name == 'vehicle.mass':
            value = declare_validated(node, name, math.nan, description, unit, read_only=True)
            if math.isnan(value):
                raise ParameterError(name, None, 'is required [kg] (set it in the /** block)')
        elif name == 'vehicle.inertia_diag':
            value = list(declare_validated(node, name, [], description, unit, read_only=True,
                                           param_type=Parameter.Type.DOUBLE_ARRAY))
            if not value:
                raise ParameterError(name, None, 'is required: 3 values [kg m^2]')
        else:
            value = declare_validated(node, name, default, description, unit, read_only=True,
                                      choices=_CHOICES.get(name))
            if isinstance(value, (list, tuple)) or hasattr(value, 'tolist'):
                value = list(value)
        values[name] = value
    try:
        return system_params_from_dict(values)
    except InvalidParameterError as exc:
        raise ParameterError(exc.name, exc.value, exc.rule) from exc
