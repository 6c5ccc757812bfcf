"""Node ``mavlink_bridge``: the PX4 offboard link (``docs/mavlink.md``) as a ROS node.

A thin adapter around the ROS-free core :class:`tethered_uav_ros.drivers.mavlink_bridge.
MavlinkBridgeCore` on ``time.monotonic``. The link is served by a
:class:`~tethered_uav_ros.ros.device_thread.DeviceThread`, not by an executor timer: it blocks in
``select()`` until the link is readable, the core's next transmission is due
(``next_due_s``) or an executor callback wakes it, at most 20 ms, then runs ``poll`` and
``tick`` under the thread's lock. Every core call of the executor callbacks holds the same
lock (the core is not thread-safe).

- Subscribes ``cmd/body_rate_thrust`` (``geometry_msgs/TwistStamped``, reliable, depth 1):
  ``twist.angular`` = body rates FLU [rad/s], ``twist.linear.z`` = thrust [N]
  (``linear.x``/``y`` are ignored). A message with a non-finite value, or stamped implausibly
  far from its receive time (``stamp_limits.*``; a zero stamp counts as unstamped), is
  rejected and counted; body rates above ``vehicle.max_body_rate`` (norm) are scaled down to
  it and the thrust is clamped to the thrust model's ``[0, f_max]``, both counted. A valid
  one is sent as SET_ATTITUDE_TARGET from the subscription callback at once
  (unless the previous new command left less than ``setpoint_min_interval_s`` ago: then as
  soon as that spacing has elapsed), and the device thread repeats it every
  ``1 / setpoint_rate_hz`` after the last send while it is fresh. Staleness is measured from
  its receive time (``command_timeout_s``, ``stale_action``).
- Publishes, from the device thread as soon as a HIGHRES_IMU is read, ``mavlink/imu/raw``
  (``sensor_msgs/Imu``, FRD as received, ``frame_id`` from ``imu_frame_id``, default
  ``base_link_frd``; orientation not provided, ``orientation_covariance[0] = -1``; other
  covariances 0 = unknown) for every HIGHRES_IMU with finite values (a non-finite one is
  counted, ``rx_nonfinite``, and dropped), and ``mavlink/imu/mag``
  (``sensor_msgs/MagneticField``, tesla, FRD) only for a HIGHRES_IMU whose
  ``fields_updated`` has the three magnetometer bits set (PX4 sets them when the
  magnetometer, slower than the IMU, has a new sample), sensor QoS;
  ``mavlink/armed`` (``std_msgs/Bool``) and ``mavlink/mode`` (``std_msgs/String``, e.g.
  ``OFFBOARD``, ``POSCTL``, ``AUTO.LOITER``), latched, on every change.
- IMU stamps: the autopilot's ``time_usec`` mapped to the ROS clock through the TIMESYNC
  offset once one is available (sample time, free of the link latency), else the receive
  time; a mapped time 1 s or more from the receive time is implausible, counted
  (``imu_stamps_implausible``) and replaced by the receive time. Stamps are kept strictly
  increasing, so the switch from receive time to sample time never steps back (a few
  samples may then carry the previous stamp + 1 us).
- Services ``mavlink/arm`` (``std_srvs/SetBool``) and ``mavlink/set_offboard``
  (``std_srvs/Trigger``) answer after the COMMAND_ACK (bounded retries, at most
  ``service_timeout_s``). They are coroutines; the request wakes the device thread, which
  sends it at once. When it reads the final COMMAND_ACK it triggers a guard condition whose
  callback resolves the coroutines from the executor thread (a few ms after the ACK); a
  20 Hz timer, running only while a request waits, enforces ``service_timeout_s``. Both are
  in their own callback group (a waiting coroutine holds the services' group).
- IMU-to-setpoint latency (:class:`~tethered_uav_ros.core.latency.SampleLatency`): each
  HIGHRES_IMU's receive time is kept with the stamp the bridge gives it; a command's
  ``header.stamp`` names the IMU sample it was computed from (``imu_ingest`` copies the
  stamp, the estimate and the command carry it), and when that command first goes out as
  SET_ATTITUDE_TARGET the latency is send time minus receive time, both on this process'
  monotonic clock. ``/diagnostics`` (``mavlink_bridge: latency``) reports p50/p90/p99/max
  of the latest 1000 and the match counts; ``mavlink/latency``
  (``std_msgs/Float64MultiArray``, reliable) carries every measurement, once per
  diagnostics period, as rows ``(IMU stamp [s], latency [s])`` for the bag analysis.
- STATUSTEXT goes to the log with its severity; the bridge's own events too.
- ``/diagnostics``: link, stale flag, counters, IMU and mag rates, ACK results, TIMESYNC
  offset.
- Parameters (each with description, unit and range; ``--help`` lists them): the shared
  ``/**`` block, the link (``connection_url``, ``baud``, ids, ``heartbeat_type``), the stream
  (``setpoint_rate_hz``, ``setpoint_min_interval_s``, ``command_timeout_s``,
  ``stale_action``, ``safe_thrust_n``, ``safe_omega_flu_radps``), the thrust model,
  ``highres_imu_rate_hz``, ``attitude_rate_hz``, ``ack_timeout_s``, ``command_retries``,
  ``link_timeout_s``, ``timesync_rate_hz``, ``service_timeout_s``, ``imu_frame_id``,
  ``stamp_limits.*``, ``diagnostics_period_s``. Tunable at run time: ``command_timeout_s``,
  ``stale_action``, the safe command, ``ack_timeout_s``, ``command_retries``,
  ``link_timeout_s``, ``service_timeout_s`` and the stamp limits; the others are read-only.
  There is no poll period: the device thread waits on the link.
"""

from __future__ import annotations

import math
import select
import socket
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np
from geometry_msgs.msg import TwistStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.task import Future
from sensor_msgs.msg import Imu, MagneticField
from std_msgs.msg import Bool, Float64MultiArray, MultiArrayDimension, String
from std_srvs.srv import SetBool, Trigger

from tethered_uav_ros.core.health import DiagnosticsSettings, LogThrottle, StampLimits
from tethered_uav_ros.core.latency import EXACT, PRECEDING, REPEATED, UNMATCHED, SampleLatency
from tethered_uav_ros.core.specs import FRAME_NAME, check_fields, param
from tethered_uav_ros.drivers.mavlink_bridge import (TUNABLE_FIELDS, BridgeCallbacks,
                                                     BridgeConfig, CommandHandle,
                                                     MavlinkBridgeCore)
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.protocols.mavlink_px4 import px4_mode_name
from tethered_uav_ros.ros.device_thread import DeviceThread
from tethered_uav_ros.ros.diagnostics import (ERROR, OK, WARN, DiagnosticsPublisher,
                                              RateMeter, StartupReport)
from tethered_uav_ros.ros.messages import StampCheck
from tethered_uav_ros.ros.parameters import (config_entries, declare_config,
                                             declare_system_parameters, system_entries)
from tethered_uav_ros.ros.process import run_node
from tethered_uav_ros.ros.qos import COMMAND, LATCHED, SENSOR

COMMAND_TOPIC = 'cmd/body_rate_thrust'
LATENCY_TOPIC = 'mavlink/latency'
HEARTBEAT = 'the autopilot HEARTBEAT'


@dataclass(frozen=True)
class ThrustModelSettings:
    """The thrust model's parameters as the node takes them (0 = ``vehicle.thrust_max``)."""

    max_thrust_n: float = param(0.0, description='collective thrust at normalized thrust 1 '
                                '(0 = vehicle.thrust_max)', unit='N', min=0.0, max=1e5,
                                name='thrust_model.max_thrust_n')
    fac: float = param(0.0, description='THR_MDL_FAC of the thrust curve', unit='1', min=0.0,
                       max=1.0, name='thrust_model.fac')

    def __post_init__(self) -> None:
        check_fields(self)

    def model(self, thrust_max_n: float) -> px4.ThrustModel:
        """The thrust model, full throttle at ``max_thrust_n`` or else ``thrust_max_n``."""
        return px4.ThrustModel(self.max_thrust_n if self.max_thrust_n > 0.0 else thrust_max_n,
                               self.fac)


@dataclass(frozen=True)
class BridgeNodeSettings:
    """What the node adds to the bridge: its services and the frame of the raw IMU."""

    service_timeout_s: float = param(5.0, description='longest wait of mavlink/arm and '
                                     'mavlink/set_offboard for the ACK', unit='s', min=0.1,
                                     max=60.0, tunable=True)
    imu_frame_id: str = param('base_link_frd', description='frame_id of the raw IMU messages '
                              '(FRD as received)', unit='frame name', rules=(FRAME_NAME,))

    def __post_init__(self) -> None:
        check_fields(self)


#: Everything ``--help`` lists.
BRIDGE_PARAMETERS = (system_entries() + config_entries(ThrustModelSettings)
                     + config_entries(BridgeConfig, skip=('max_body_rate_rad_s',))
                     + config_entries(BridgeNodeSettings)
                     + config_entries(StampLimits) + config_entries(DiagnosticsSettings))

#: Longest wait of the device thread [s]: everything the core schedules wakes it on time
#: (``next_due_s``), so this only bounds the latency of what it cannot foresee.
MAX_WAIT_S = 0.02
#: Period of the timer that answers waiting services [s] (20 Hz, only while one waits).
SERVICE_POLL_PERIOD_S = 0.05
#: Pause of the device thread after a transport error [s]: a broken descriptor that stays
#: readable must not turn the loop into a busy spin.
TRANSPORT_ERROR_PAUSE_S = 0.01


def log_with_severity(logger: Any, severity: int, text: str) -> None:
    """Log ``text`` at the level of a MAV_SEVERITY: error (<= ERROR), warn, info, debug.

    One call site per level: rclpy's logger refuses a call site whose severity changes.
    """
    if severity <= px4.MavSeverity.ERROR:
        logger.error(text)
    elif severity == px4.MavSeverity.WARNING:
        logger.warn(text)
    elif severity <= px4.MavSeverity.INFO:
        logger.info(text)
    else:
        logger.debug(text)


def _severity_name(severity: int) -> str:
    try:
        return px4.MavSeverity(severity).name
    except ValueError:
        return f'SEVERITY_{severity}'


class MavlinkBridgeNode(Node):
    """PX4 offboard link over MAVLink (thrust + body rates).

    Streams cmd/body_rate_thrust as SET_ATTITUDE_TARGET; publishes mavlink/imu/raw,
    mavlink/imu/mag, mavlink/armed, mavlink/mode; services mavlink/arm and
    mavlink/set_offboard (answered after COMMAND_ACK). :attr:`device` is the
    :class:`DeviceThread` serving the link; it starts with the node.
    """

    NODE_NAME = 'mavlink_bridge'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        config = self._declare_config()
        self.settings = declare_config(self, BridgeNodeSettings, apply=self._apply_settings)
        self.imu_frame_id = self.settings.imu_frame_id
        self.service_timeout_s = self.settings.service_timeout_s
        self._stamps = StampCheck(self, declare_config(self, StampLimits,
                                                       apply=self._apply_stamp_limits),
                                  allow_unstamped=True)
        diagnostics = declare_config(self, DiagnosticsSettings)
        self._imu_pub = self.create_publisher(Imu, 'mavlink/imu/raw', SENSOR)
        self._mag_pub = self.create_publisher(MagneticField, 'mavlink/imu/mag', SENSOR)
        self._armed_pub = self.create_publisher(Bool, 'mavlink/armed', LATCHED)
        self._mode_pub = self.create_publisher(String, 'mavlink/mode', LATCHED)
        self._latency_pub = self.create_publisher(Float64MultiArray, LATENCY_TOPIC, COMMAND)
        self.latency = SampleLatency()
        self._imu_rate = RateMeter()
        self._mag_rate = RateMeter()
        self._cmd_rate = RateMeter()
        self._last_stamp_ns = 0
        self._stamps_from_timesync = 0
        self._implausible_imu_stamps = 0
        self._cmd_rejected = 0
        # Per-command warnings: one line per 2 s, decided before the logger is called.
        self._nonfinite_log, self._clamped_log = LogThrottle(2.0), LogThrottle(2.0)
        self._armed: bool | None = None
        self._mode: str | None = None
        self._acks: dict[str, str] = {}
        self._pending: list[tuple[CommandHandle, Future, float]] = []
        callbacks = BridgeCallbacks(on_imu=self._on_imu, on_heartbeat=self._on_heartbeat,
                                    on_statustext=self._on_statustext, on_event=self._on_event,
                                    on_setpoint_sent=self._on_setpoint_sent)
        try:
            self.core = MavlinkBridgeCore(config, callbacks)
        except OSError as exc:
            raise ValueError(f'connection_url={config.connection_url!r}: cannot open the '
                             f'link ({exc})') from exc
        # The device thread sleeps in select() on the link and on this socket pair; an
        # executor callback that makes a transmission due earlier writes a byte to wake it.
        self._wake_rx, self._wake_tx = socket.socketpair()
        self._wake_rx.setblocking(False)
        self._wake_tx.setblocking(False)
        # When the device thread will wake by itself [s, monotonic]; -inf while it runs.
        self._wake_at_s = -math.inf
        self.device = DeviceThread(self, 'link', self._step)
        # Three groups: a service coroutine holds its group while it waits for the ACK, so
        # neither the commands nor the timer that resolves its wait may share that group.
        link_group = MutuallyExclusiveCallbackGroup()
        service_group = MutuallyExclusiveCallbackGroup()
        ack_group = MutuallyExclusiveCallbackGroup()
        self.create_subscription(TwistStamped, COMMAND_TOPIC, self._on_command,
                                 COMMAND, callback_group=link_group)
        self.create_service(SetBool, 'mavlink/arm', self._on_arm, callback_group=service_group)
        self.create_service(Trigger, 'mavlink/set_offboard', self._on_set_offboard,
                            callback_group=service_group)
        self._service_timer = self.create_timer(SERVICE_POLL_PERIOD_S, self._resolve_pending,
                                                callback_group=ack_group, autostart=False)
        # Triggered by the device thread when a waited-for command is done, so the answer
        # does not wait for the timer (which remains for service_timeout_s). rclpy itself
        # triggers guard conditions from other threads (Executor.wake / create_task).
        self._ack_guard = self.create_guard_condition(self._resolve_pending,
                                                      callback_group=ack_group)
        self._ack_signalled = False
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(),
                                                 hardware_id=config.connection_url,
                                                 period_s=diagnostics.diagnostics_period_s)
        self._diagnostics.add('link', self._link_status)
        self._diagnostics.add('command', self._command_status)
        self._diagnostics.add('latency', self._latency_status)
        self._diagnostics.add_hook(self._publish_latency)
        self.startup = StartupReport(
            self, f'{config.connection_url}, target {config.target_system}/'
            f'{config.target_component}, thrust model f_max {config.thrust_model.max_thrust_n} N '
            f'fac {config.thrust_model.fac}, rates limited to {config.max_body_rate_rad_s} rad/s,'
            f' setpoints at once and >= {config.setpoint_rate_hz} Hz, stale after '
            f'{config.command_timeout_s} s -> {config.stale_action}', [HEARTBEAT, COMMAND_TOPIC],
            self._diagnostics)
        self.device.start()

    # --- parameters ---------------------------------------------------------------------------

    def _declare_config(self) -> BridgeConfig:
        # The whole shared block is validated (a broken config file stops every node that
        # models the system); the bridge uses the vehicle's full-throttle thrust and rate limit.
        vehicle = declare_system_parameters(self).vehicle
        thrust = declare_config(self, ThrustModelSettings)
        return declare_config(self, BridgeConfig, apply=self._apply_config, given={
            'thrust_model': thrust.model(vehicle.thrust_max_n),
            'max_body_rate_rad_s': vehicle.max_body_rate_rad_s})

    def _apply_config(self, config: BridgeConfig) -> None:
        with self.device.lock:
            self.core.reconfigure(config)
            self._wake_if_due_earlier(time.monotonic())
        self.get_logger().info(f'{self.NODE_NAME}: settings changed: ' + ', '.join(
            f'{name}={getattr(config, name)!r}' for name in TUNABLE_FIELDS))

    def _apply_settings(self, settings: BridgeNodeSettings) -> None:
        with self.device.lock:
            self.settings = settings
            self.service_timeout_s = settings.service_timeout_s

    def _apply_stamp_limits(self, limits: StampLimits) -> None:
        with self.device.lock:
            self._stamps.limits = limits

    def destroy_node(self) -> None:
        """Stop the device thread, then close the MAVLink link."""
        self.device.stop(MAX_WAIT_S + 1.0)
        self.core.close()
        self._wake_rx.close()
        self._wake_tx.close()
        super().destroy_node()

    # --- link ---------------------------------------------------------------------------------

    def _step(self) -> None:
        """One round of the device thread: wait for the link or the next due time, serve it."""
        lock = self.device.lock
        with lock:
            now = time.monotonic()
            wake_at_s = min(self.core.next_due_s(now), now + MAX_WAIT_S)
            self._wake_at_s = wake_at_s
            errors = self.core.transport_errors
            fd = self.core.fileno()
        timeout_s = max(0.0, wake_at_s - now)
        if fd is None:
            # No descriptor to wait on: the core's wait polls the link.
            self.core.wait_readable(timeout_s)
        else:
            readable, _, _ = select.select([fd, self._wake_rx], [], [], timeout_s)
            if self._wake_rx in readable:
                self._drain_wake()
        with lock:
            self._wake_at_s = -math.inf
            now = time.monotonic()
            self.core.poll(now)
            self.core.tick(now)
            failed = self.core.transport_errors != errors
            if (self._pending and not self._ack_signalled
                    and any(handle.done for handle, _, _ in self._pending)):
                self._ack_signalled = True
                self._ack_guard.trigger()
        if failed and not self.device.stopping:
            time.sleep(TRANSPORT_ERROR_PAUSE_S)

    def _drain_wake(self) -> None:
        try:
            while self._wake_rx.recv(64):
                pass
        except BlockingIOError:
            pass

    def _wake_if_due_earlier(self, now_s: float) -> None:
        """Wake the device thread when the core now has something due before its wake-up.

        Called under the lock after an executor callback changed the core.
        """
        if self.core.next_due_s(now_s) < self._wake_at_s:
            try:
                self._wake_tx.send(b'\0')
            except BlockingIOError:
                # The socket buffer is full of wake-ups the thread has not read: it is awake.
                pass

    def _on_command(self, msg: TwistStamped) -> None:
        w, f = msg.twist.angular, msg.twist.linear.z
        values = (w.x, w.y, w.z, f)
        with self.device.lock:
            plausible = self._stamps.plausible(msg.header.stamp, COMMAND_TOPIC)
            finite = all(math.isfinite(v) for v in values)
            if not (plausible and finite):
                self._cmd_rejected += 1
        if not plausible:
            return
        if not finite:
            if self._nonfinite_log.due():
                self.get_logger().error(f'{self.NODE_NAME}: rejected non-finite command '
                                        f'{values}')
            return
        self.startup.arrived(COMMAND_TOPIC)
        with self.device.lock:
            now = time.monotonic()
            self._cmd_rate.tick(now)
            # Sends SET_ATTITUDE_TARGET now (see the module docstring); the device thread
            # repeats it, and is woken if its next repetition is due before it would wake.
            # The tag is the stamp of the IMU sample the command answers [ns].
            clamped = self.core.set_command(
                now, np.array([w.x, w.y, w.z]), f,
                tag=msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
            self._wake_if_due_earlier(now)
        if clamped and self._clamped_log.due():
            self.get_logger().warn(
                f'{self.NODE_NAME}: body rates {values[:3]} rad/s exceed vehicle.max_body_rate '
                f'= {self.core.config.max_body_rate_rad_s} rad/s: scaled down to it. Check the '
                'controller (gains, estimate).')

    def _ros_stamp_ns(self, time_usec: int, receive_s: float) -> int:
        """ROS time [ns] of an autopilot sample: TIMESYNC-mapped, else the receive time."""
        now_ns = self.get_clock().now().nanoseconds
        local_s = self.core.autopilot_usec_to_local_s(time_usec)
        stamp_ns = now_ns
        if local_s is not None and abs(local_s - receive_s) < 1.0:
            # A sample is never taken after it was received: a TIMESYNC offset that is off by
            # more than the link latency (a noisy first sample, a drifting autopilot clock)
            # must not stamp it in the future. monotonic -> ROS clock through the current
            # difference of the two clocks.
            local_s = min(local_s, receive_s)
            stamp_ns = now_ns + int(round((local_s - time.monotonic()) * 1e9))
            self._stamps_from_timesync += 1
        elif local_s is not None:
            # A mapped sample time a second or more from its receipt is not plausible (a
            # stale offset, an autopilot reboot): the receive time stands in, counted.
            self._implausible_imu_stamps += 1
        stamp_ns = max(stamp_ns, self._last_stamp_ns + 1000)
        self._last_stamp_ns = stamp_ns
        return stamp_ns

    def _on_imu(self, sample: px4.ImuSampleFrd, receive_s: float) -> None:
        """Publish one HIGHRES_IMU (device thread, under the lock, right after the read)."""
        self._imu_rate.tick(receive_s)
        stamp_ns = self._ros_stamp_ns(sample.time_usec, receive_s)
        self.latency.received(stamp_ns, receive_s)
        imu = Imu()
        imu.header.stamp.sec, imu.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        imu.header.frame_id = self.imu_frame_id
        imu.orientation_covariance[0] = -1.0
        a, g = sample.specific_force_frd_mps2, sample.gyro_frd_radps
        imu.linear_acceleration.x, imu.linear_acceleration.y, imu.linear_acceleration.z = (
            float(v) for v in a)
        imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z = (
            float(v) for v in g)
        self._imu_pub.publish(imu)
        if not sample.mag_updated:
            # PX4 semantics: without the mag bits the mag fields repeat an old sample.
            return
        self._mag_rate.tick(receive_s)
        mag = MagneticField()
        mag.header = imu.header
        b = sample.mag_frd_tesla
        mag.magnetic_field.x, mag.magnetic_field.y, mag.magnetic_field.z = (float(v) for v in b)
        self._mag_pub.publish(mag)

    def _on_setpoint_sent(self, tag: int | None, send_s: float) -> None:
        """A new command went out (under the lock): the latency of its IMU sample ends."""
        if tag is not None:
            self.latency.sent(tag, send_s)

    def _publish_latency(self) -> None:
        """Publish the latencies measured since the last call (diagnostics hook)."""
        with self.device.lock:
            rows = self.latency.drain()
        if not rows:
            return
        msg = Float64MultiArray()
        msg.layout.dim = [
            MultiArrayDimension(label='setpoint', size=len(rows), stride=2 * len(rows)),
            MultiArrayDimension(label='imu_stamp_s,latency_s', size=2, stride=2)]
        msg.data = [value for stamp_ns, latency_s in rows
                    for value in (stamp_ns * 1e-9, latency_s)]
        self._latency_pub.publish(msg)

    def _on_heartbeat(self, state: px4.HeartbeatState, _receive_s: float) -> None:
        self.startup.arrived(HEARTBEAT)
        if state.armed != self._armed:
            self._armed = state.armed
            self._armed_pub.publish(Bool(data=state.armed))
            self.get_logger().info(f"{self.NODE_NAME}: autopilot "
                                   f"{'ARMED' if state.armed else 'disarmed'}")
        mode = px4_mode_name(state.main_mode, state.sub_mode)
        if mode != self._mode:
            self._mode = mode
            self._mode_pub.publish(String(data=mode))
            self.get_logger().info(f'{self.NODE_NAME}: autopilot mode {mode}')

    def _on_statustext(self, severity: int, text: str, _receive_s: float) -> None:
        log_with_severity(self.get_logger(), severity,
                          f'{self.NODE_NAME}: PX4 [{_severity_name(severity)}] {text}')

    def _on_event(self, severity: int, text: str) -> None:
        log_with_severity(self.get_logger(), severity, f'{self.NODE_NAME}: {text}')

    # --- services -----------------------------------------------------------------------------

    def _resolve_pending(self) -> None:
        """Answer the waiting services whose command is done or timed out (executor thread).

        Run by the ACK guard condition (the device thread saw a waited-for command finish)
        and by the 20 Hz timer (``service_timeout_s``). The futures are resolved here, never
        from the device thread: rclpy futures and tasks are not documented as thread-safe.
        The timer stops while nothing waits.
        """
        now = time.monotonic()
        with self.device.lock:
            self._ack_signalled = False
            finished = [(h, fut) for h, fut, deadline in self._pending
                        if h.done or now >= deadline]
            self._pending = [entry for entry in self._pending if not entry[0].done
                             and now < entry[2]]
            if not self._pending:
                self._service_timer.cancel()
            # A snapshot taken under the lock: the device thread keeps advancing the handle.
            results = [(fut, h.done) for h, fut in finished]
        for future, done in results:
            future.set_result(done)

    async def _await_ack(self, name: str, request: Callable[[], CommandHandle]
                         ) -> tuple[bool, str]:
        future = Future()
        with self.device.lock:
            handle = request()
            self._pending.append((handle, future, time.monotonic() + self.service_timeout_s))
            self._wake_if_due_earlier(time.monotonic())
        if self._service_timer.is_canceled():
            self._service_timer.reset()
        await future
        with self.device.lock:
            ok, done, state, result, attempts = (handle.ok, handle.done, handle.state.value,
                                                 handle.result, handle.attempts)
            self._acks[name] = state if done else 'waiting'
        detail = f'{name}: {state} (MAV_RESULT {result}, {attempts} attempts)'
        if not done:
            detail += f'; no final ACK within service_timeout_s={self.service_timeout_s} s'
        if ok:
            self.get_logger().info(f'{self.NODE_NAME}: {detail}')
        else:
            self.get_logger().warn(f'{self.NODE_NAME}: {detail}')
        return ok, detail

    async def _on_arm(self, request: SetBool.Request,
                      response: SetBool.Response) -> SetBool.Response:
        name = 'arm' if request.data else 'disarm'
        response.success, response.message = await self._await_ack(
            name, lambda: self.core.request_arm(bool(request.data)))
        return response

    async def _on_set_offboard(self, _request: Trigger.Request,
                               response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = await self._await_ack(
            'set_offboard', self.core.request_offboard)
        return response

    # --- diagnostics --------------------------------------------------------------------------

    def _link_status(self) -> tuple[int, str, Mapping[str, Any]]:
        with self.device.lock:
            return self._link_status_locked()

    def _link_status_locked(self) -> tuple[int, str, Mapping[str, Any]]:
        now = time.monotonic()
        status = self.core.status(now)
        level, message = OK, 'link ok'
        if not status.link_ok:
            level, message = ERROR, 'no autopilot HEARTBEAT'
        values: dict[str, Any] = {
            'link_ok': status.link_ok, 'heartbeat_age_s': status.heartbeat_age_s,
            'link_losses': status.link_losses, 'link_recoveries': status.link_recoveries,
            'armed': status.armed,
            'mode': px4_mode_name(status.main_mode,
                                  self.core.heartbeat.sub_mode if self.core.heartbeat else 0),
            'imu_rate_hz': self._imu_rate.rate_hz(now), 'imu_received': self._imu_rate.count,
            'mag_rate_hz': self._mag_rate.rate_hz(now), 'mag_received': self._mag_rate.count,
            'imu_stamps_from_timesync': self._stamps_from_timesync,
            'imu_stamps_implausible': self._implausible_imu_stamps,
            'timesync_offset_ns': ('none' if status.timesync_offset_ns is None
                                   else status.timesync_offset_ns),
            'rx_messages': status.rx_messages, 'rx_bad_packets': status.rx_bad_packets,
            'rx_foreign': status.rx_foreign, 'rx_unhandled': status.rx_unhandled,
            'rx_invalid': status.rx_invalid, 'rx_nonfinite': status.rx_nonfinite,
            'transport_errors': status.transport_errors, 'pack_errors': status.pack_errors}
        values.update({f'ack_{name}': state for name, state in self._acks.items()})
        return level, message, values

    def _command_status(self) -> tuple[int, str, Mapping[str, Any]]:
        with self.device.lock:
            return self._command_status_locked()

    def _command_status_locked(self) -> tuple[int, str, Mapping[str, Any]]:
        now = time.monotonic()
        status = self.core.status(now)
        level, message = OK, f'command {status.command_state}'
        if status.stale:
            action = self.core.config.stale_action
            level, message = ERROR, (f'command stale (older than '
                                     f'{self.core.config.command_timeout_s} s): '
                                     + ('setpoint stream stopped' if action == 'stop'
                                        else 'sending the safe command'))
        elif self._cmd_rejected:
            level = WARN
            message += f'; {self._cmd_rejected} malformed commands rejected'
        return level, message, {
            'command_state': status.command_state, 'stale': status.stale,
            'stale_events': status.stale_events, 'command_rate_hz': self._cmd_rate.rate_hz(now),
            'commands_received': self._cmd_rate.count, 'commands_rejected': self._cmd_rejected,
            'setpoints_sent': status.setpoints_sent,
            'safe_setpoints_sent': status.safe_setpoints_sent,
            'thrust_clamped': status.thrust_clamped, 'rate_clamped': status.rate_clamped,
            **self._stamps.gate.counts()}

    def _latency_status(self) -> tuple[int, str, Mapping[str, Any]]:
        with self.device.lock:
            stats = self.latency.stats()
            counts = dict(self.latency.counts)
            out_of_order = self.latency.out_of_order
        values: dict[str, Any] = {
            'n': stats.n, 'p50_ms': stats.p50_s * 1e3, 'p90_ms': stats.p90_s * 1e3,
            'p99_ms': stats.p99_s * 1e3, 'max_ms': stats.max_s * 1e3,
            'matched_exact': counts[EXACT], 'matched_preceding': counts[PRECEDING],
            'repeated': counts[REPEATED], 'unmatched': counts[UNMATCHED],
            'imu_stamps_out_of_order': out_of_order}
        if not stats.n:
            return OK, 'no setpoint matched to an IMU sample yet', values
        message = (f'IMU -> setpoint p50 {stats.p50_s * 1e3:.2f} ms, p99 '
                   f'{stats.p99_s * 1e3:.2f} ms (last {stats.n})')
        return OK, message, values


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``mavlink_bridge``."""
    run_node(MavlinkBridgeNode, args, parameters=BRIDGE_PARAMETERS)


if __name__ == '__main__':
    main()
