"""Health reporting of the nodes: ``/diagnostics`` and the start-up line.

- :class:`DiagnosticsPublisher`: ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics``
  every period, one ``DiagnosticStatus`` per registered provider; rate meters and staleness
  come from :mod:`tethered_uav_ros.core.health`.
- :class:`StartupReport`: the one line a node logs when it is up, naming what it waits for,
  a line when each awaited input first arrives, and a reminder while one is still missing.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any, Callable, Iterable, Mapping, NamedTuple

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

from tethered_uav_ros.core.health import ERROR, OK, STALE, WARN, RateMeter, Staleness
from tethered_uav_ros.ros.qos import DIAGNOSTICS_QOS

__all__ = ['OK', 'WARN', 'ERROR', 'STALE', 'RateMeter', 'Staleness', 'StatusReport',
           'StatusProvider', 'DiagnosticsPublisher', 'StartupReport']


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


def _process_status() -> tuple[int, str, dict[str, Any]]:
    pid = os.getpid()
    return OK, f'pid {pid}', {'pid': pid, 'cpu_s': time.process_time()}


class DiagnosticsPublisher:
    """Publishes ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics`` every ``period_s``.

    Each registered provider becomes one ``DiagnosticStatus`` named ``'<name>: <task>'``.
    Every node also reports ``'<name>: process'``: its process id and the CPU time [s] the
    process has used so far (``time.process_time``: user + system, all threads), from which
    the bag analysis computes the CPU share of each process over the flight (nodes composed
    into one process report the same ``pid``).
    """

    def __init__(self, node: Node, name: str, hardware_id: str, period_s: float = 1.0) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f'period_s={period_s!r}: must be finite and > 0')
        self._node = node
        self.name = name
        self.hardware_id = hardware_id
        self._providers: list[tuple[str, StatusProvider]] = []
        self._hooks: list[Callable[[], None]] = []
        self._publisher = node.create_publisher(DiagnosticArray, '/diagnostics', DIAGNOSTICS_QOS)
        self._timer = node.create_timer(period_s, self.publish)
        self.add('process', _process_status)

    def add(self, task: str, provider: StatusProvider) -> None:
        """Register ``provider`` (``() -> (level, message, {key: value})``) as ``task``."""
        self._providers.append((task, provider))

    def add_hook(self, hook: Callable[[], None]) -> None:
        """Call ``hook()`` at every publication (periodic work without a timer of its own)."""
        self._hooks.append(hook)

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
        for hook in self._hooks:
            hook()
        msg = DiagnosticArray()
        msg.header.stamp = self._node.get_clock().now().to_msg()
        msg.status = self.collect()
        self._publisher.publish(msg)


#: Period of the "still waiting for ..." reminder [s].
STARTUP_REMINDER_PERIOD_S = 10.0


class StartupReport:
    """The start-up line of a node and what it is waiting for.

    At creation it logs ``"<node>: <summary>; waiting for <a>, <b>"`` (or ``"...; running"``
    when it waits for nothing). :meth:`arrived` logs the first arrival of each awaited input
    once (from any thread: a repeated line is the worst case of a race). Until everything
    arrived, ``"still waiting for ..."`` is logged every :data:`STARTUP_REMINDER_PERIOD_S`,
    from the node's :class:`DiagnosticsPublisher` (no timer of its own).
    """

    def __init__(self, node: Node, summary: str, waiting_for: Iterable[str],
                 diagnostics: DiagnosticsPublisher,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._node = node
        self._clock = clock
        self._waiting = list(dict.fromkeys(waiting_for))
        waits = ('waiting for ' + ', '.join(self._waiting)) if self._waiting else 'running'
        node.get_logger().info(f'{node.get_name()}: {summary}; {waits}')
        self._next_reminder_s = clock() + STARTUP_REMINDER_PERIOD_S
        diagnostics.add_hook(self._remind)

    @property
    def waiting_for(self) -> list[str]:
        """The inputs that have not arrived yet."""
        return list(self._waiting)

    def arrived(self, what: str) -> None:
        """Record the arrival of ``what`` (logged the first time only)."""
        if what not in self._waiting:
            return
        self._waiting.remove(what)
        rest = f'; still waiting for {", ".join(self._waiting)}' if self._waiting else \
            '; all inputs present'
        self._node.get_logger().info(f'{self._node.get_name()}: first {what}{rest}')

    def _remind(self) -> None:
        if not self._waiting or self._clock() < self._next_reminder_s:
            return
        self._next_reminder_s = self._clock() + STARTUP_REMINDER_PERIOD_S
        self._node.get_logger().warn(
            f'{self._node.get_name()}: still waiting for {", ".join(self._waiting)}')
