"""Node ``winch_driver``: the winch motor controller (ODrive ASCII) <-> ``winch/*`` topics.

A thin adapter on :mod:`tethered_uav_ros.protocols.odrive_ascii` (see ``docs/winch_odrive.md``
and ``docs/nodes_drivers.md``):

- requests the motor feedback (``f``) at ``feedback_rate_hz`` and publishes
  ``winch/joint_state`` (name ``link_length``: position ``l`` [m], velocity ``l'`` [m/s],
  sensor-data QoS, stamped with the node clock when the reply arrived) through
  :class:`WinchGeometry`;
- in active mode, arms the axis in closed-loop torque control with the firmware watchdog and
  turns ``winch/command`` (name ``link_length``, effort = ``taubar_W`` [N], (4.6)) into the
  motor torque ``direction * taubar_W * r_W / gear_ratio``, clamped to ``torque_limit_nm``. The
  torque is re-sent every cycle, which also feeds the watchdog. A command older than
  ``command_timeout_s`` is held for ``hold_time_s``, then ramped to ``safe_torque_nm`` at
  ``ramp_rate_nm_s`` (:class:`CommandSupervisor`);
- in read-only mode (the passive and fixed setups) it never writes to the device;
- reports rates, command staleness, clamps, rejected commands, the device error code, missing
  replies and link state on ``/diagnostics``, and reconnects with a bounded exponential backoff
  when the port fails.

Threading: all device I/O runs in a :class:`DeviceThread`, never on the executor. Its cycle
(torque, feedback request and reply, publish, the status read every ``status_period_s``,
arming) starts on absolute deadlines every ``1 / feedback_rate_hz``; a late cycle skips the
deadlines it missed (:func:`next_deadline_s`) instead of running them back to back. A
request blocks only that thread (at most about ``2 * timeout_s``). The ``winch/command``
callback only validates the message and stores it in the :class:`CommandSupervisor`; the
supervisor, the counters and the link state are shared under the thread's lock, which is
never held during a request, so neither the command callback nor the diagnostics timer
waits for the device. A port error in the thread is a link error (reconnect), never a
crash. Stopping the node (SIGINT / SIGTERM, ``destroy_node``) wakes the thread's wait, waits
for the cycle in progress, then idles the axis (active mode) and closes the port.

A ``socket://`` port (the emulator) gets ``TCP_NODELAY`` (:func:`disable_nagle`), without
which every cycle waited up to 40 ms for a delayed TCP acknowledgement.
"""

from __future__ import annotations

import math
import socket
import time
from typing import Any, Mapping

from rclpy.node import Node
from sensor_msgs.msg import JointState

from tethered_uav_ros.nodes.common import (COMMAND, ERROR, OK, SENSOR, WARN, DeviceThread,
                                           DiagnosticsPublisher, MalformedMessage,
                                           ParameterError, ParameterSpec, RateMeter,
                                           ReconnectBackoff, Staleness, declare_parameters,
                                           joint_state, joint_values,
                                           run_node)
from tethered_uav_ros.protocols.odrive_ascii import (AXIS_ERROR_WATCHDOG_TIMER_EXPIRED,
                                                     AXIS_STATE_CLOSED_LOOP_CONTROL,
                                                     CommandRejectedError, LinkError,
                                                     NoReplyError, ODriveAsciiClient,
                                                     ProtocolError, SerialLike, WinchGeometry,
                                                     open_serial_port)

LINK_LENGTH = 'link_length'
"""Joint name of the link length on ``winch/command`` and ``winch/joint_state``."""

MODES = ('auto', 'active', 'read_only')
"""``mode`` values; ``auto`` follows the shared ``actuator.mode``."""

ACTUATOR_MODES = ('active', 'passive', 'fixed')
"""Values of the shared ``actuator.mode`` (``config/*.yaml``)."""

#: Feeds of the watchdog required per watchdog period: one late cycle must not trip it.
MIN_FEEDS_PER_WATCHDOG_PERIOD = 2.0

#: Requests of one cycle in the worst case (feedback, error and state reads, and the three
#: read-backs of arming); a stop waits this many replies for the cycle in progress.
MAX_REQUESTS_PER_CYCLE = 6

#: Added to the stop wait [s]: the thread may not get the CPU at once on a loaded machine.
STOP_MARGIN_S = 1.0


# --------------------------------------------------------------------------------------------
# Parameters and command line (shared with gimbal_driver)
# --------------------------------------------------------------------------------------------

def _is_finite(value: float) -> bool:
    """Return whether ``value`` is a finite number."""
    return math.isfinite(value)


def _non_empty(value: str) -> bool:
    """Return whether ``value`` is a non-empty string."""
    return bool(value)


PORT_URL_SPEC = ParameterSpec(
    'port_url', '/dev/ttyACM0',
    "serial device or pyserial URL, e.g. '/dev/ttyACM0' or 'socket://127.0.0.1:PORT'", 'url',
    rule=_non_empty, rule_text='must be a non-empty string')
DIAGNOSTICS_PERIOD_SPEC = ParameterSpec(
    'diagnostics_period_s', 1.0, 'period of the /diagnostics status', 's', min=0.01, max=60.0)
RECONNECT_SPECS = (
    ParameterSpec('reconnect_min_s', 0.2, 'first delay before reopening a failed port', 's',
                  min=0.01, max=60.0),
    ParameterSpec('reconnect_max_s', 5.0, 'longest delay between reconnection attempts', 's',
                  min=0.01, max=600.0),
)


def check_reconnect(values: Mapping[str, Any]) -> None:
    """Cross-check of the backoff bounds; :class:`ParameterError` if max < min."""
    if values['reconnect_max_s'] < values['reconnect_min_s']:
        raise ParameterError('reconnect_max_s', values['reconnect_max_s'],
                             f"must be >= reconnect_min_s ({values['reconnect_min_s']!r})")


WINCH_PARAMETERS: tuple[ParameterSpec, ...] = (
    PORT_URL_SPEC,
    ParameterSpec('axis', 0, 'ODrive axis driving the winch', 'axis number', choices=(0, 1)),
    ParameterSpec('timeout_s', 0.05, 'reply timeout of one request (a request blocks at most '
                  'about twice this)', 's', min=0.001, max=2.0),
    ParameterSpec('use_checksum', True, 'append checksums so the device drops corrupted '
                  'commands and corrupted replies are detected', 'bool'),
    ParameterSpec('error_property', 'error', "axis error property: 'error' (firmware 0.5) or "
                  "'active_errors' (0.6)", 'name', choices=('error', 'active_errors')),
    ParameterSpec('mode', 'auto', "'active' commands torque; 'read_only' only reads feedback "
                  "(passive and fixed setups); 'auto' follows actuator.mode", 'choice',
                  choices=MODES),
    ParameterSpec('actuator.mode', 'active', 'link actuator of the setup (shared with the '
                  'other nodes)', 'choice', choices=ACTUATOR_MODES),
    ParameterSpec('actuator.radius', 0.02, 'drum radius r_W (shared with the other nodes)', 'm',
                  min=1.0e-4, max=10.0),
    ParameterSpec('direction', 1, '+1 if positive motor turns unwind the drum (l grows), '
                  'else -1', 'sign', choices=(1, -1)),
    ParameterSpec('zero_turns', 0.0, 'motor position at which the link length is '
                  'length_at_zero_m', 'turns', rule=_is_finite, rule_text='must be finite'),
    ParameterSpec('length_at_zero_m', 0.0, 'link length l at zero_turns', 'm', min=0.0,
                  max=1000.0),
    ParameterSpec('gear_ratio', 1.0, 'motor turns per drum turn', '1', min=1.0e-3, max=1000.0),
    ParameterSpec('torque_limit_nm', 0.5, 'bound of |motor torque|; larger commands are '
                  'clamped and counted', 'N m', min=1.0e-6, max=100.0),
    ParameterSpec('feedback_rate_hz', 50.0, 'rate of the device cycle (feedback request, torque '
                  're-send, watchdog feed)', 'Hz', min=1.0, max=1000.0),
    ParameterSpec('watchdog_timeout_s', 0.5, 'ODrive watchdog: the axis disarms when not fed '
                  'for this long', 's', min=0.01, max=10.0),
    ParameterSpec('command_timeout_s', 0.2, 'a command older than this is stale', 's',
                  min=0.001, max=10.0),
    ParameterSpec('hold_time_s', 0.5, 'a stale command is held this long before the ramp',
                  's', min=0.0, max=60.0),
    ParameterSpec('safe_torque_nm', 0.0, 'motor torque reached after a stale command (and '
                  'before the first one)', 'N m', min=-100.0, max=100.0),
    ParameterSpec('ramp_rate_nm_s', 0.5, 'rate of the ramp to safe_torque_nm', 'N m/s',
                  min=1.0e-6, max=1000.0),
    ParameterSpec('status_period_s', 0.2, 'period of the axis error and state reads', 's',
                  min=0.01, max=10.0),
    ParameterSpec('auto_clear_watchdog', True, 'clear a watchdog-only error (the driver or '
                  'link stalled) and re-arm; other errors need the operator', 'bool'),
    *RECONNECT_SPECS,
    DIAGNOSTICS_PERIOD_SPEC,
)


# --------------------------------------------------------------------------------------------
# Stale-command protection (pure, no ROS)
# --------------------------------------------------------------------------------------------

def _approach(start: float, target: float, max_step: float) -> float:
    """``start`` moved towards ``target`` by at most ``max_step`` (>= 0)."""
    if abs(target - start) <= max_step:
        return target
    return start + math.copysign(max_step, target - start)


class CommandSupervisor:
    """Winch force commands -> motor torque [N m], with clamping and stale-command protection.

    A command ``taubar_W`` [N] becomes ``geometry.motor_torque_nm(taubar_W)`` (4.6), clamped to
    ``+-torque_limit_nm`` (each clamped command is counted). :meth:`output` gives the torque to
    apply at a time ``now_s`` (monotonic seconds), by the age of the last command:

    - ``ok``: age <= ``command_timeout_s``: the commanded torque;
    - ``stale_hold``: up to ``hold_time_s`` longer: still the commanded torque, so a late
      command does not make the winch jerk;
    - ``stale_ramp``: then a ramp at ``ramp_rate_nm_s`` to ``safe_torque_nm``, kept after;
    - ``waiting_command``: before the first command, a ramp from 0 (the torque the axis is
      armed with) to ``safe_torque_nm``, counted from ``start_s``.

    The ramp is a function of time, not of the number of calls, so the cycle rate does not
    change it.
    """

    def __init__(self, geometry: WinchGeometry, torque_limit_nm: float,
                 command_timeout_s: float, hold_time_s: float, safe_torque_nm: float,
                 ramp_rate_nm_s: float, start_s: float) -> None:
        checks = (('torque_limit_nm', torque_limit_nm, torque_limit_nm > 0.0, 'must be > 0'),
                  ('command_timeout_s', command_timeout_s, command_timeout_s > 0.0,
                   'must be > 0'),
                  ('hold_time_s', hold_time_s, hold_time_s >= 0.0, 'must be >= 0'),
                  ('ramp_rate_nm_s', ramp_rate_nm_s, ramp_rate_nm_s > 0.0, 'must be > 0'),
                  ('safe_torque_nm', safe_torque_nm, abs(safe_torque_nm) <= torque_limit_nm,
                   f'|safe_torque_nm| must be <= torque_limit_nm ({torque_limit_nm!r})'))
        for name, value, ok, rule in checks:
            if not (math.isfinite(value) and ok):
                raise ValueError(f'{name}={value!r}: {rule}')
        self.geometry = geometry
        self.torque_limit_nm = float(torque_limit_nm)
        self.command_timeout_s = float(command_timeout_s)
        self.hold_time_s = float(hold_time_s)
        self.safe_torque_nm = float(safe_torque_nm)
        self.ramp_rate_nm_s = float(ramp_rate_nm_s)
        self._start_s = float(start_s)
        self._command_s: float | None = None
        self.commanded_force_n = math.nan
        self.commanded_torque_nm = 0.0
        self.clamps = 0

    def command(self, winch_force_n: float, now_s: float) -> float:
        """Accept a command ``taubar_W`` [N] received at ``now_s``; return the motor torque."""
        if not math.isfinite(winch_force_n):
            raise ValueError(f'winch_force_n={winch_force_n!r}: must be finite')
        torque_nm = self.geometry.motor_torque_nm(winch_force_n)
        if abs(torque_nm) > self.torque_limit_nm:
            torque_nm = math.copysign(self.torque_limit_nm, torque_nm)
            self.clamps += 1
        self.commanded_force_n = float(winch_force_n)
        self.commanded_torque_nm = torque_nm
        self._command_s = float(now_s)
        return torque_nm

    def command_age_s(self, now_s: float) -> float:
        """Seconds since the last command (``inf`` before the first)."""
        return math.inf if self._command_s is None else now_s - self._command_s

    def output(self, now_s: float) -> tuple[float, str]:
        """Motor torque to apply at ``now_s`` [N m] and the phase name (see the class)."""
        if self._command_s is None:
            ramp_s = max(0.0, now_s - self._start_s)
            return (_approach(0.0, self.safe_torque_nm, self.ramp_rate_nm_s * ramp_s),
                    'waiting_command')
        age_s = now_s - self._command_s
        if age_s <= self.command_timeout_s:
            return self.commanded_torque_nm, 'ok'
        ramp_s = age_s - self.command_timeout_s - self.hold_time_s
        if ramp_s <= 0.0:
            return self.commanded_torque_nm, 'stale_hold'
        return (_approach(self.commanded_torque_nm, self.safe_torque_nm,
                          self.ramp_rate_nm_s * ramp_s), 'stale_ramp')


# --------------------------------------------------------------------------------------------
# Node
# --------------------------------------------------------------------------------------------

def _check_parameters(values: Mapping[str, Any]) -> None:
    """Rules between parameters; :class:`ParameterError` names the one to fix."""
    check_reconnect(values)
    if abs(values['safe_torque_nm']) > values['torque_limit_nm']:
        raise ParameterError('safe_torque_nm', values['safe_torque_nm'],
                             f"|safe_torque_nm| must be <= torque_limit_nm "
                             f"({values['torque_limit_nm']!r})")
    feeds = values['feedback_rate_hz'] * values['watchdog_timeout_s']
    if feeds < MIN_FEEDS_PER_WATCHDOG_PERIOD:
        raise ParameterError('watchdog_timeout_s', values['watchdog_timeout_s'],
                             f'must be >= {MIN_FEEDS_PER_WATCHDOG_PERIOD:g} / feedback_rate_hz '
                             f"({values['feedback_rate_hz']!r} Hz): each cycle feeds the watchdog")
    if values['mode'] == 'active' and values['actuator.mode'] != 'active':
        raise ParameterError('mode', 'active', f"must not be 'active' when actuator.mode is "
                             f"{values['actuator.mode']!r} (use 'auto' or 'read_only')")


def disable_nagle(port: SerialLike) -> None:
    """Send each request of a ``socket://`` port at once (``TCP_NODELAY``).

    Without it the kernel holds a request written right after one that has no reply (``c``
    then ``f``) until the peer acknowledges the first, and a peer delays that by up to 40 ms:
    measured against the emulator, a torque + feedback cycle took 43 ms instead of 0.2 ms.
    The option is set through a duplicate of pyserial's socket descriptor.
    """
    with socket.fromfd(port.fileno(), socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def next_deadline_s(deadline_s: float, period_s: float, now_s: float) -> float:
    """The first deadline of the grid ``deadline_s + k * period_s`` (k >= 1) after ``now_s`` [s].

    A cycle that ran late skips the deadlines it missed instead of running them back to back,
    so lateness never turns into a burst of requests, and the grid keeps its phase.
    """
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ValueError(f'period_s={period_s!r}: must be finite and > 0')
    if not (math.isfinite(deadline_s) and math.isfinite(now_s)):
        raise ValueError(f'deadline_s={deadline_s!r}, now_s={now_s!r}: must be finite')
    missed = max(0, math.floor((now_s - deadline_s) / period_s))
    return deadline_s + (missed + 1) * period_s


class WinchDriverNode(Node):
    """Adapts ``winch/command`` and ``winch/joint_state`` to an :class:`ODriveAsciiClient`.

    :attr:`device` is the :class:`DeviceThread` running the device cycle; it starts with the
    node.
    """

    NODE_NAME = 'winch_driver'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        p = declare_parameters(self, WINCH_PARAMETERS)
        _check_parameters(p)
        self.params = p
        self.active = (p['mode'] == 'active'
                       or (p['mode'] == 'auto' and p['actuator.mode'] == 'active'))
        self.geometry = WinchGeometry(
            radius_m=p['actuator.radius'], direction=p['direction'],
            zero_turns=p['zero_turns'], length_at_zero_m=p['length_at_zero_m'],
            gear_ratio=p['gear_ratio'])
        self.supervisor = CommandSupervisor(
            self.geometry, p['torque_limit_nm'], p['command_timeout_s'], p['hold_time_s'],
            p['safe_torque_nm'], p['ramp_rate_nm_s'], start_s=time.monotonic())
        self._backoff = ReconnectBackoff(p['reconnect_min_s'], p['reconnect_max_s'])
        self._period_s = 1.0 / p['feedback_rate_hz']
        # Set again when a connection is made: its first cycle runs at once.
        self._deadline_s = time.monotonic()

        self._port: SerialLike | None = None
        self._client: ODriveAsciiClient | None = None
        self._armed = False
        self._reply_failed = False
        self._device_error_code = 0
        self._next_status_s = -math.inf
        self._phase = 'waiting_command'
        self._applied_torque_nm = 0.0
        self._last_length_m = math.nan
        self._last_rate_m_s = math.nan
        self.counts: dict[str, int] = {name: 0 for name in (
            'connects', 'link_errors', 'arms', 'arm_failures', 'watchdog_trips',
            'device_errors', 'no_reply', 'bad_replies', 'rejected_by_device',
            'rejected_commands', 'ignored_commands')}
        self._feedback_rate = RateMeter()
        self._command_rate = RateMeter()
        self._feedback_stale = Staleness(max(5.0 / p['feedback_rate_hz'], p['timeout_s'] * 4.0))

        self._joint_pub = self.create_publisher(JointState, 'winch/joint_state', SENSOR)
        self.device = DeviceThread(self, 'cycle', self._step)
        self._lock = self.device.lock
        self.create_subscription(JointState, 'winch/command', self._on_command, COMMAND)
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(),
                                                 hardware_id=p['port_url'],
                                                 period_s=p['diagnostics_period_s'])
        self._diagnostics.add('winch', self.status)
        mode = 'active (torque control)' if self.active else 'read-only (feedback only)'
        self.get_logger().info(f"{self.NODE_NAME}: {mode} on {p['port_url']} axis {p['axis']}")
        self.device.start()

    def _count(self, name: str) -> None:
        with self._lock:
            self.counts[name] += 1

    # --- commands (executor) -------------------------------------------------------------

    def _on_command(self, msg: JointState) -> None:
        now_s = time.monotonic()
        with self._lock:
            self._command_rate.tick(now_s)
        if not self.active:
            self._count('ignored_commands')
            self.get_logger().warn(
                f"{self.NODE_NAME}: ignoring winch/command: the driver is read-only "
                f"(mode={self.params['mode']!r}, actuator.mode={self.params['actuator.mode']!r})."
                " Set actuator.mode: active for a torque-controlled winch.",
                throttle_duration_sec=10.0)
            return
        try:
            force_n = joint_values(msg, [LINK_LENGTH], required=('effort',))[LINK_LENGTH].effort
        except MalformedMessage as exc:
            self._count('rejected_commands')
            self.get_logger().warn(
                f'{self.NODE_NAME}: rejected winch/command ({exc}); it needs name '
                f"'{LINK_LENGTH}' with a finite effort = taubar_W [N]. Check the publisher.",
                throttle_duration_sec=5.0)
            return
        # Only stored: the device thread applies it on its next cycle.
        with self._lock:
            clamps = self.supervisor.clamps
            torque_nm = self.supervisor.command(force_n, now_s)
            clamped = self.supervisor.clamps > clamps
        if clamped:
            self.get_logger().warn(
                f'{self.NODE_NAME}: winch force {force_n:.4g} N needs '
                f'{self.geometry.motor_torque_nm(force_n):.4g} N m, clamped to {torque_nm:.4g} '
                'N m (torque_limit_nm). Reduce the commanded force or raise the limit.',
                throttle_duration_sec=5.0)

    # --- device cycle (device thread) ----------------------------------------------------

    def _step(self) -> None:
        """Sleep until the next deadline and run one cycle; or one reconnection attempt."""
        if self.device.stopping:
            # destroy_node is stopping the thread: no new connection or request.
            return
        if self._client is None:
            self._reconnect()
            return
        wait_s = self._deadline_s - time.monotonic()
        if wait_s > 0.0 and self.device.wait(wait_s):
            return
        now_s = time.monotonic()
        self._deadline_s = next_deadline_s(self._deadline_s, self._period_s, now_s)
        try:
            self._cycle(now_s)
        except (LinkError, OSError) as exc:
            # LinkError wraps the port's OSError; a bare one is treated the same way.
            self._on_link_error(exc)

    def _reconnect(self) -> None:
        now_s = time.monotonic()
        with self._lock:
            wait_s = self._backoff.next_attempt_s - now_s
        if wait_s > 0.0:
            self.device.wait(wait_s)
            return
        self._connect(now_s)
        self._deadline_s = time.monotonic()

    def _connect(self, now_s: float) -> None:
        url = self.params['port_url']
        try:
            port = open_serial_port(url, self.params['timeout_s'])
        except (OSError, ValueError) as exc:
            # pyserial's SerialException is an OSError; a malformed URL is a ValueError.
            self._open_failed(url, exc, now_s)
            return
        if url.startswith('socket://'):
            try:
                disable_nagle(port)
            except OSError as exc:
                port.close()
                self._open_failed(url, exc, now_s)
                return
        client = ODriveAsciiClient(port, self.params['axis'], self.params['timeout_s'],
                                   self.params['use_checksum'], self.params['error_property'])
        with self._lock:
            self._port = port
            self._client = client
            self._backoff.success()
            self.counts['connects'] += 1
        self.get_logger().info(f'{self.NODE_NAME}: connected to {url}')
        try:
            self._check_status(now_s)
        except (LinkError, OSError) as exc:
            self._on_link_error(exc)

    def _open_failed(self, url: str, exc: Exception, now_s: float) -> None:
        with self._lock:
            delay_s = self._backoff.failure(now_s)
        self.get_logger().warn(
            f'{self.NODE_NAME}: cannot open {url} ({exc}). Check that the motor '
            f'controller is powered and connected and port_url; retrying in {delay_s:.2f} s.',
            throttle_duration_sec=10.0)

    def _on_link_error(self, exc: Exception) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except OSError:
                # The port is already broken; closing is only housekeeping.
                pass
        with self._lock:
            self.counts['link_errors'] += 1
            self._port = None
            self._client = None
            self._armed = False
            delay_s = self._backoff.failure(time.monotonic())
        self.get_logger().error(
            f"{self.NODE_NAME}: link to {self.params['port_url']} failed ({exc}); the ODrive "
            f'watchdog disarms the winch. Check the cable and power; reconnecting in '
            f'{delay_s:.2f} s.', throttle_duration_sec=5.0)

    def _cycle(self, now_s: float) -> None:
        """One cycle: torque (active and armed), feedback, and the periodic status read."""
        client = self._client
        if self.active and self._armed:
            with self._lock:
                torque_nm, phase = self.supervisor.output(now_s)
            client.set_torque(torque_nm)
            with self._lock:
                self._phase = phase
                self._applied_torque_nm = torque_nm
        try:
            feedback = client.read_feedback()
        except LinkError:
            raise
        except ProtocolError as exc:
            self._on_reply_failure(exc)
        else:
            self._publish_feedback(feedback.pos_turns, feedback.vel_turns_s)
        # A stop requested during the feedback request does not wait for a status read too.
        if now_s >= self._next_status_s and not self.device.stopping:
            self._check_status(now_s)

    def _publish_feedback(self, pos_turns: float, vel_turns_s: float) -> None:
        length_m = self.geometry.length_m(pos_turns)
        rate_m_s = self.geometry.rate_m_s(vel_turns_s)
        self._joint_pub.publish(joint_state(self.get_clock().now().to_msg(), [LINK_LENGTH],
                                            position=[length_m], velocity=[rate_m_s]))
        with self._lock:
            self._reply_failed = False
            self._last_length_m = length_m
            self._last_rate_m_s = rate_m_s
            self._feedback_rate.tick()
            self._feedback_stale.mark()

    def _on_reply_failure(self, exc: ProtocolError) -> None:
        if isinstance(exc, CommandRejectedError):
            name = 'rejected_by_device'
        elif isinstance(exc, NoReplyError):
            name = 'no_reply'
        else:
            name = 'bad_replies'
        with self._lock:
            self.counts[name] += 1
            self._reply_failed = True
        self.get_logger().warn(
            f'{self.NODE_NAME}: no valid reply from the motor controller ({exc}). Check the '
            'baud rate, use_checksum and the cable; the node keeps requesting.',
            throttle_duration_sec=5.0)

    def _check_status(self, now_s: float) -> None:
        """Read the error bitfield (and in active mode the state); re-arm when allowed."""
        self._next_status_s = now_s + self.params['status_period_s']
        client = self._client
        try:
            code = client.read_errors()
            if code == 0 and self.active and not (
                    self._armed and client.read_state() == AXIS_STATE_CLOSED_LOOP_CONTROL):
                self._arm()
        except LinkError:
            raise
        except ProtocolError as exc:
            self._on_reply_failure(exc)
            return
        if (code == AXIS_ERROR_WATCHDOG_TIMER_EXPIRED and self.active
                and self.params['auto_clear_watchdog']):
            # Only the driver's own absence (a stall, a broken link) trips the watchdog; it
            # disarmed the axis safely, and re-arming starts from a zero torque.
            with self._lock:
                self.counts['watchdog_trips'] += 1
                self._device_error_code = 0
                self._armed = False
            self.get_logger().warn(
                f'{self.NODE_NAME}: the ODrive watchdog expired (error 0x{code:X}): the driver '
                'or the link stalled. Clearing it and re-arming; if it repeats, raise '
                'watchdog_timeout_s or reduce the load.', throttle_duration_sec=5.0)
            try:
                client.clear_errors()
                self._arm()
            except LinkError:
                raise
            except ProtocolError as exc:
                self._on_reply_failure(exc)
            return
        with self._lock:
            previous = self._device_error_code
            if code and code != previous:
                self.counts['device_errors'] += 1
            self._device_error_code = code
            if code:
                self._armed = False
        if code and code != previous:
            self.get_logger().error(
                f'{self.NODE_NAME}: motor controller reports axis error 0x{code:X}; the axis is '
                'disarmed. Find the cause (odrivetool dump_errors), fix it and clear the error '
                "(sc) or power-cycle; the driver re-arms once the error reads 0.")
        elif not code and previous:
            self.get_logger().info(f'{self.NODE_NAME}: axis error cleared')

    def _arm(self) -> None:
        """Closed-loop torque control with the watchdog; counts and logs a refusal."""
        try:
            self._client.configure_torque_control(self.params['watchdog_timeout_s'])
        except LinkError:
            raise
        except ProtocolError as exc:
            with self._lock:
                self._armed = False
                self.counts['arm_failures'] += 1
            self.get_logger().error(
                f'{self.NODE_NAME}: could not arm the winch in torque control ({exc}). Check '
                'the axis calibration and errors; retrying every status_period_s.',
                throttle_duration_sec=5.0)
            return
        with self._lock:
            self._armed = True
            self._applied_torque_nm = 0.0
            self.counts['arms'] += 1
        self.get_logger().info(f'{self.NODE_NAME}: winch armed in torque control')

    # --- diagnostics (executor) ----------------------------------------------------------

    def state(self) -> str:
        """``disconnected``, ``device_error``, ``no_reply``, ``ok`` or the command phase."""
        with self._lock:
            if self._client is None:
                return 'disconnected'
            if self._device_error_code or (self.active and not self._armed):
                return 'device_error'
            if self._reply_failed:
                return 'no_reply'
            if not self.active:
                return 'ok'
            return self._phase

    def status(self) -> tuple[int, str, Mapping[str, Any]]:
        """Return the ``/diagnostics`` status: level, message and key values (any thread)."""
        with self._lock:
            return self._status_locked()

    def _status_locked(self) -> tuple[int, str, Mapping[str, Any]]:
        now_s = time.monotonic()
        state = self.state()
        level = {'ok': OK, 'waiting_command': WARN, 'stale_hold': WARN,
                 'stale_ramp': WARN}.get(state, ERROR)
        if level == OK and self._feedback_stale.level(now_s) > OK:
            level = WARN
        stats = self._client.stats if self._client is not None else None
        values: dict[str, Any] = {
            'state': state, 'mode': 'active' if self.active else 'read_only',
            'armed': self._armed, 'feedback_rate_hz': self._feedback_rate.rate_hz(now_s),
            'feedback_age_s': self._feedback_stale.age_s(now_s),
            'command_rate_hz': self._command_rate.rate_hz(now_s),
            'command_age_s': self.supervisor.command_age_s(now_s),
            'commanded_force_n': self.supervisor.commanded_force_n,
            'commanded_torque_nm': self.supervisor.commanded_torque_nm,
            'applied_torque_nm': self._applied_torque_nm,
            'clamps': self.supervisor.clamps,
            'device_error_code': f'0x{self._device_error_code:X}',
            'length_m': self._last_length_m, 'rate_m_s': self._last_rate_m_s,
            'reconnect_failures': self._backoff.failures}
        values.update(self.counts)
        if stats is not None:
            values.update({'malformed_lines': stats.malformed_lines,
                           'checksum_errors': stats.checksum_errors,
                           'stale_bytes_discarded': stats.stale_bytes_discarded})
        return level, state, values

    def destroy_node(self) -> None:
        """Stop the device thread, make the axis safe, close the port, destroy the node.

        The torque is zeroed and the axis idled (active mode) only if the thread has ended.
        """
        self.device.stop(self._stop_wait_s())
        with self._lock:
            client, port = self._client, self._port
            self._client = None
            self._port = None
        if client is not None:
            if self.device.running:
                # Requests from two threads would interleave on the port.
                self.get_logger().warn(
                    f'{self.NODE_NAME}: the device thread is still in a request; closing the '
                    'port without idling the axis (the ODrive watchdog disarms it).')
            elif self.active:
                try:
                    client.idle()
                except ProtocolError:
                    # Shutting down anyway; the watchdog disarms the axis if this was lost.
                    pass
            try:
                port.close()
            except OSError:
                pass
        super().destroy_node()

    def _stop_wait_s(self) -> float:
        """Return how long a stop waits for the cycle in progress [s].

        Its requests, each at most about ``2 * timeout_s``, plus a margin for the scheduler
        of a loaded machine.
        """
        return MAX_REQUESTS_PER_CYCLE * 2.0 * self.params['timeout_s'] + STOP_MARGIN_S


DESCRIPTION = ('Winch driver: ODrive ASCII motor controller <-> winch/command (effort = '
               'taubar_W [N]) and winch/joint_state (link_length [m], [m/s]).')


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``winch_driver``."""
    run_node(WinchDriverNode, args, description=DESCRIPTION, parameters=WINCH_PARAMETERS)


if __name__ == '__main__':
    main()
