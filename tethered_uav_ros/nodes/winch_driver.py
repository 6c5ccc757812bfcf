"""Node ``winch_driver``: the winch motor controller (ODrive ASCII) <-> ``winch/*`` topics.

A thin adapter of the ROS-free core :mod:`tethered_uav_ros.drivers.winch` (configuration,
:class:`~tethered_uav_ros.drivers.winch.CommandSupervisor`) on
:mod:`tethered_uav_ros.protocols.odrive_ascii` (see ``docs/winch_odrive.md`` and
``docs/nodes_drivers.md``):

- requests the motor feedback (``f``) at ``feedback_rate_hz`` and publishes
  ``winch/joint_state`` (name ``link_length``: position ``l`` [m], velocity ``l'`` [m/s],
  sensor-data QoS, stamped with the node clock when the reply arrived) through
  :class:`WinchGeometry`;
- in active mode, arms the axis in closed-loop torque control with the firmware watchdog and
  turns ``winch/command`` (name ``link_length``, effort = ``taubar_W`` [N], (4.6)) into the
  motor torque ``direction * taubar_W * r_W / gear_ratio``, clamped to ``torque_limit_nm``. The
  torque is re-sent every cycle, which also feeds the watchdog. A command older than
  ``command_timeout_s`` is held for ``hold_time_s``, then ramped at ``ramp_rate_nm_s`` to the
  torque of the failsafe link force (the bound of ``link.force_min`` / ``link.force_max``
  nearest to zero: a cable stays taut at ``force_min``), and the first command after that is
  ramped in from the torque applied then (:class:`CommandSupervisor`). These limits are
  tunable at run time (``ros2 param set``); a command whose stamp is implausibly far from its
  receive time (``stamp_limits.*``; a zero stamp counts as unstamped) is dropped and counted;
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
from typing import Any, Callable, Mapping

from rclpy.node import Node
from sensor_msgs.msg import JointState

from tethered_uav_ros.core.health import DiagnosticsSettings, LogThrottle, StampLimits
from tethered_uav_ros.core.params import failsafe_link_force_n
from tethered_uav_ros.drivers.device_link import DeviceLinkConfig, ReconnectBackoff
from tethered_uav_ros.drivers.winch import (CommandLimits, CommandSupervisor, WinchDriverConfig,
                                            next_deadline_s)
from tethered_uav_ros.protocols.odrive_ascii import (AXIS_ERROR_WATCHDOG_TIMER_EXPIRED,
                                                     AXIS_STATE_CLOSED_LOOP_CONTROL,
                                                     CommandRejectedError, LinkError,
                                                     NoReplyError, ODriveAsciiClient,
                                                     ProtocolError, SerialLike,
                                                     open_serial_port)
from tethered_uav_ros.ros.device_thread import DeviceThread
from tethered_uav_ros.ros.diagnostics import (ERROR, OK, WARN, DiagnosticsPublisher,
                                              RateMeter, Staleness, StartupReport)
from tethered_uav_ros.ros.messages import (MalformedMessage, StampCheck, joint_state,
                                           joint_values)
from tethered_uav_ros.ros.parameters import config_entries, declare_config
from tethered_uav_ros.ros.process import run_node
from tethered_uav_ros.ros.qos import COMMAND, SENSOR

LINK_LENGTH = 'link_length'
"""Joint name of the link length on ``winch/command`` and ``winch/joint_state``."""

#: Requests of one cycle in the worst case (feedback, error and state reads, and the three
#: read-backs of arming); a stop waits this many replies for the cycle in progress.
MAX_REQUESTS_PER_CYCLE = 6

#: Added to the stop wait [s]: the thread may not get the CPU at once on a loaded machine.
STOP_MARGIN_S = 1.0
#: What :meth:`WinchDriverNode._request` returns for a request that failed (counted).
_FAILED = object()

#: Everything ``--help`` lists, in the order of ``docs/nodes_drivers.md``.
WINCH_PARAMETERS = (config_entries(DeviceLinkConfig) + config_entries(WinchDriverConfig)
                    + config_entries(CommandLimits) + config_entries(StampLimits)
                    + config_entries(DiagnosticsSettings))


def disable_nagle(port: SerialLike) -> None:
    """Send each request of a ``socket://`` port at once (``TCP_NODELAY``).

    Without it the kernel holds a request written right after one that has no reply (``c``
    then ``f``) until the peer acknowledges the first, and a peer delays that by up to 40 ms:
    measured against the emulator, a torque + feedback cycle took 43 ms instead of 0.2 ms.
    The option is set through a duplicate of pyserial's socket descriptor.
    """
    with socket.fromfd(port.fileno(), socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class WinchDriverNode(Node):
    """Adapts ``winch/command`` and ``winch/joint_state`` to an :class:`ODriveAsciiClient`.

    :attr:`device` is the :class:`DeviceThread` running the device cycle; it starts with the
    node.
    """

    NODE_NAME = 'winch_driver'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.link = declare_config(self, DeviceLinkConfig)
        self.config = declare_config(self, WinchDriverConfig)
        self.active = self.config.active
        self.geometry = self.config.geometry()
        self.supervisor = CommandSupervisor(
            self.geometry, declare_config(self, CommandLimits, apply=self._apply_limits),
            start_s=time.monotonic(), stale_force_n=-failsafe_link_force_n(
                self.config.link_force_min_n, self.config.link_force_max_n))
        self._stamps = StampCheck(self, declare_config(self, StampLimits,
                                                       apply=self._apply_stamp_limits),
                                  allow_unstamped=True)
        # Per-command warnings: one line per 5 s, decided before the logger is called.
        self._rejected_log, self._clamped_log = LogThrottle(), LogThrottle()
        diagnostics = declare_config(self, DiagnosticsSettings)
        self._backoff = ReconnectBackoff(self.link.reconnect_min_s, self.link.reconnect_max_s)
        self._period_s = 1.0 / self.config.feedback_rate_hz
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
            'rejected_commands', 'ignored_commands', 'nonfinite_feedback')}
        self._feedback_rate = RateMeter()
        self._command_rate = RateMeter()
        self._feedback_stale = Staleness(max(5.0 / self.config.feedback_rate_hz,
                                             self.config.timeout_s * 4.0))

        self._joint_pub = self.create_publisher(JointState, 'winch/joint_state', SENSOR)
        self.device = DeviceThread(self, 'cycle', self._step)
        self._lock = self.device.lock
        self.create_subscription(JointState, 'winch/command', self._on_command, COMMAND)
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(),
                                                 hardware_id=self.link.port_url,
                                                 period_s=diagnostics.diagnostics_period_s)
        self._diagnostics.add('winch', self.status)
        mode = 'active (torque control)' if self.active else 'read-only (feedback only)'
        waits = [f'the motor controller on {self.link.port_url}']
        if self.active:
            waits.append('winch/command')
        self.startup = StartupReport(
            self, f'{mode}, axis {self.config.axis}, torque limit '
            f'{self.supervisor.limits.torque_limit_nm:g} N m', waits, self._diagnostics)
        self.device.start()

    def _apply_limits(self, limits: CommandLimits) -> None:
        with self._lock:
            self.supervisor.reconfigure(limits)
        self.get_logger().info(f'{self.NODE_NAME}: command limits now {limits}')

    def _apply_stamp_limits(self, limits: StampLimits) -> None:
        with self._lock:
            self._stamps.limits = limits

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
                f"(mode={self.config.mode!r}, actuator.mode={self.config.actuator_mode!r})."
                " Set actuator.mode: active for a torque-controlled winch.",
                throttle_duration_sec=10.0)
            return
        with self._lock:
            plausible = self._stamps.plausible(msg.header.stamp, 'winch/command')
        if not plausible:
            return
        try:
            force_n = joint_values(msg, [LINK_LENGTH], required=('effort',))[LINK_LENGTH].effort
        except MalformedMessage as exc:
            self._count('rejected_commands')
            if self._rejected_log.due():
                self.get_logger().warn(
                    f'{self.NODE_NAME}: rejected winch/command ({exc}); it needs name '
                    f"'{LINK_LENGTH}' with a finite effort = taubar_W [N]. Check the publisher.")
            return
        self.startup.arrived('winch/command')
        # Only stored: the device thread applies it on its next cycle.
        with self._lock:
            clamps = self.supervisor.clamps
            torque_nm = self.supervisor.command(force_n, now_s)
            clamped = self.supervisor.clamps > clamps
        if clamped and self._clamped_log.due():
            self.get_logger().warn(
                f'{self.NODE_NAME}: winch force {force_n:.4g} N needs '
                f'{self.geometry.motor_torque_nm(force_n):.4g} N m, clamped to {torque_nm:.4g} '
                'N m (torque_limit_nm). Reduce the commanded force or raise the limit.')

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
        url = self.link.port_url
        try:
            port = open_serial_port(url, self.config.timeout_s)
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
        client = ODriveAsciiClient(port, self.config.axis, self.config.timeout_s,
                                   self.config.use_checksum, self.config.error_property)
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
            f"{self.NODE_NAME}: link to {self.link.port_url} failed ({exc}); the ODrive "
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
        feedback = self._request(client.read_feedback)
        if feedback is not _FAILED:
            self._publish_feedback(feedback.pos_turns, feedback.vel_turns_s)
        # A stop requested during the feedback request does not wait for a status read too.
        if now_s >= self._next_status_s and not self.device.stopping:
            self._check_status(now_s)

    def _publish_feedback(self, pos_turns: float, vel_turns_s: float) -> None:
        length_m = self.geometry.length_m(pos_turns)
        rate_m_s = self.geometry.rate_m_s(vel_turns_s)
        if not (math.isfinite(length_m) and math.isfinite(rate_m_s)):
            # A reply like 'inf 0' parses as numbers; nothing non-finite is published.
            with self._lock:
                self.counts['nonfinite_feedback'] += 1
                self._reply_failed = True
            return
        self.startup.arrived(f'the motor controller on {self.link.port_url}')
        self._joint_pub.publish(joint_state(self.get_clock().now().to_msg(), [LINK_LENGTH],
                                            position=[length_m], velocity=[rate_m_s]))
        with self._lock:
            self._reply_failed = False
            self._last_length_m = length_m
            self._last_rate_m_s = rate_m_s
            self._feedback_rate.tick()
            self._feedback_stale.mark()

    def _request(self, call: Callable[[], Any]) -> Any:
        """``call()`` on the device, or :data:`_FAILED` after a protocol error (counted).

        A :class:`LinkError` propagates: the link itself failed, the device thread reconnects.
        """
        try:
            return call()
        except LinkError:
            raise
        except ProtocolError as exc:
            self._on_reply_failure(exc)
            return _FAILED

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
        self._next_status_s = now_s + self.config.status_period_s
        client = self._client

        def read_and_rearm() -> int:
            code = client.read_errors()
            if code == 0 and self.active and not (
                    self._armed and client.read_state() == AXIS_STATE_CLOSED_LOOP_CONTROL):
                self._arm()
            return code

        code = self._request(read_and_rearm)
        if code is _FAILED:
            return
        if (code == AXIS_ERROR_WATCHDOG_TIMER_EXPIRED and self.active
                and self.config.auto_clear_watchdog):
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
            self._request(lambda: (client.clear_errors(), self._arm()))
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
            self._client.configure_torque_control(self.config.watchdog_timeout_s)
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
                 'stale_ramp': WARN, 'resume_ramp': WARN}.get(state, ERROR)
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
        values.update(self._stamps.gate.counts())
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
        return MAX_REQUESTS_PER_CYCLE * 2.0 * self.config.timeout_s + STOP_MARGIN_S


DESCRIPTION = ('Winch driver: ODrive ASCII motor controller <-> winch/command (effort = '
               'taubar_W [N]) and winch/joint_state (link_length [m], [m/s]).')


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``winch_driver``."""
    run_node(WinchDriverNode, args, description=DESCRIPTION, parameters=WINCH_PARAMETERS)


if __name__ == '__main__':
    main()
