"""The MAVLink bridge to PX4 without ROS: heartbeat, commands, setpoint stream, telemetry.

The application on top of the message-level protocol modules (``docs/mavlink.md``):
:mod:`~tethered_uav_ros.protocols.mavlink_px4` (ids, codec, thrust model, HIGHRES_IMU),
:mod:`~tethered_uav_ros.protocols.mavlink_setpoints` (the rates + thrust setpoint),
:mod:`~tethered_uav_ros.protocols.mavlink_commands` (COMMAND_LONG kinds and their protocol),
:mod:`~tethered_uav_ros.protocols.mavlink_telemetry` (attitude, STATUSTEXT, TIMESYNC) and
:mod:`~tethered_uav_ros.protocols.mavlink_transport` (the byte link).

:class:`MavlinkBridgeCore` is driven by its owner's clock and is not thread-safe (an owner
with several threads serialises every call with one lock):

- :meth:`MavlinkBridgeCore.poll` reads every pending packet (non-blocking) and dispatches it
  through a ``message type -> handler`` table after a source-id filter; malformed, unexpected
  or unusable packets (non-finite HIGHRES_IMU values, a handler that cannot read a field)
  are counted and dropped, never raised and never passed on;
- :meth:`MavlinkBridgeCore.tick` sends what is due: HEARTBEAT (1 Hz), TIMESYNC requests,
  COMMAND_LONG (re)transmissions and the SET_ATTITUDE_TARGET stream while the controller's
  command is fresh. A stale command stops the stream (PX4's offboard-loss failsafe then acts)
  or is replaced by a configured safe command, with a status flag, a counter and an event;
- :meth:`MavlinkBridgeCore.set_command` bounds a new command (rates to
  ``max_body_rate_rad_s``, thrust to the thrust model's range, non-finite values refused),
  sends it at once (new commands at most one per ``setpoint_min_interval_s``) and restarts the
  stream's period from it, so the stream never falls below ``setpoint_rate_hz``; a packing
  error is counted, never raised;
- :meth:`MavlinkBridgeCore.next_due_s` and :meth:`MavlinkBridgeCore.fileno` /
  :meth:`MavlinkBridgeCore.wait_readable` let the owner block until the link is readable or
  the next transmission is due, instead of polling on a fixed period;
- :meth:`MavlinkBridgeCore.reconfigure` takes the run-time tunable settings.

Commands (:meth:`request_offboard`, :meth:`request_arm`, :meth:`request_message_interval`)
return a :class:`~tethered_uav_ros.protocols.mavlink_commands.CommandHandle`;
:meth:`wait_for` is a blocking helper that keeps polling.
"""

from __future__ import annotations

import math
import select
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from tethered_uav_ros.core.params import VehicleParams
from tethered_uav_ros.core.specs import NON_EMPTY, check_fields, param, require, shared, vector
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.protocols.mavlink_commands import (ArmDisarmCommand, CommandHandle,
                                                         CommandService, CommandState,
                                                         MavCommand, MessageIntervalCommand,
                                                         SetModeCommand)
from tethered_uav_ros.protocols.mavlink_setpoints import RatesThrustSetpoint
from tethered_uav_ros.protocols.mavlink_telemetry import (AttitudeSample, StatustextAssembler,
                                                          TimesyncEstimator, attitude_sample)
from tethered_uav_ros.protocols.mavlink_transport import ByteTransport, MavutilTransport

__all__ = ['STALE_ACTIONS', 'BridgeConfig', 'BridgeCallbacks', 'BridgeStatus',
           'MavlinkBridgeCore', 'CommandHandle', 'CommandState']

STALE_ACTIONS = ('stop', 'safe_command')
#: Upper bound of datagrams / chunks read per poll, so one poll stays bounded in time.
_MAX_READS_PER_POLL = 2000
#: Longest sleep of :meth:`MavlinkBridgeCore.wait_readable` on a transport without a file
#: descriptor: such a link is polled, so this is its worst-case extra read latency.
_NO_FD_POLL_S = 0.002
#: What a message handler may raise on a decoded message with unusable content.
_CONTENT_ERRORS = (ValueError, TypeError, ArithmeticError, AttributeError, IndexError,
                   KeyError, struct.error)


@dataclass(frozen=True)
class BridgeConfig:
    """Configuration of :class:`MavlinkBridgeCore` (the ``mavlink_bridge`` node parameters).

    Attributes:
        thrust_model: newtons <-> PX4 normalized thrust of the vehicle flown.
        max_body_rate_rad_s: commanded body rates are scaled down to this norm
            (``vehicle.max_body_rate``) [rad/s].
        connection_url: pymavlink connection string: ``udpin:127.0.0.1:14540`` (listen where
            PX4 SITL sends, reply to the learned address), ``udpout:127.0.0.1:14580`` or a
            serial device such as ``/dev/ttyACM0`` (with ``baud``).
        baud: serial baud rate (ignored for UDP).
        source_system, source_component: the bridge's own MAVLink ids (never PX4's).
        target_system, target_component: PX4's ids (``MAV_SYS_ID`` / 1); component 0
            accepts telemetry from any component of the target system.
        heartbeat_type: MAV_TYPE of the bridge's HEARTBEAT; PX4 only counts MAV_TYPE_GCS (6)
            as a ground station (needed to arm), use another type when a real GCS is present.
        heartbeat_rate_hz: HEARTBEAT rate [Hz] (MAVLink expects 1 Hz).
        setpoint_rate_hz: lowest SET_ATTITUDE_TARGET rate while the command is fresh [Hz]
            (PX4 wants 50..250): the last command is repeated at this rate between new ones.
        setpoint_min_interval_s: shortest spacing of two new commands on the link [s]: a
            command that arrives sooner after the previous new one is sent when the spacing
            has elapsed (the newest command then), so a controller publishing in bursts
            cannot flood the link; 0 sends every command at once. Repetitions are not
            spaced by it (they come ``1 / setpoint_rate_hz`` after the last send, and a new
            command right after a repetition goes out at once). At most
            ``1 / setpoint_rate_hz``.
        command_timeout_s: age [s] after which the controller's command is stale.
        stale_action: ``'stop'`` (stop streaming, PX4's failsafe acts) or ``'safe_command'``.
        safe_thrust_n, safe_omega_flu_radps: the safe command [N], FLU [rad/s].
        highres_imu_rate_hz: HIGHRES_IMU rate requested when the link comes up [Hz];
            0 leaves the autopilot's default.
        attitude_rate_hz: ATTITUDE and ATTITUDE_QUATERNION rate requested when the link comes
            up [Hz]; 0 switches them off on this link (the bridge does not use them, and
            decoding ~100 messages/s costs CPU and serial bandwidth), < 0 leaves the
            autopilot's default.
        ack_timeout_s: wait for a COMMAND_ACK before retransmitting [s].
        command_retries: retransmissions after the first try (timeouts and
            TEMPORARILY_REJECTED answers both use one).
        link_timeout_s: no autopilot HEARTBEAT for this long [s] means the link is lost.
        timesync_rate_hz: TIMESYNC request rate [Hz]; 0 disables the requests.
        timesync_max_rtt_s: TIMESYNC answers with a longer round trip are discarded [s].
    """

    thrust_model: px4.ThrustModel
    max_body_rate_rad_s: float = shared(VehicleParams, 'max_body_rate_rad_s', 'vehicle.')
    connection_url: str = param('udpin:127.0.0.1:14540', description="pymavlink URL: "
                                "'udpin:127.0.0.1:14540' (PX4 SITL), 'udpout:HOST:PORT' or a "
                                'serial device', unit='url', rules=(NON_EMPTY,))
    baud: int = param(921600, description='serial baud rate (ignored for UDP)', unit='baud',
                      min=1, max=20000000)
    source_system: int = param(255, description="our MAVLink system id (not PX4's)",
                               unit='id', min=1, max=255)
    source_component: int = param(0, description='our MAVLink component id', unit='id',
                                  min=0, max=255)
    target_system: int = param(1, description='PX4 MAV_SYS_ID', unit='id', min=1, max=255)
    target_component: int = param(1, description='PX4 component (1 = autopilot; 0 = any)',
                                  unit='id', min=0, max=255)
    heartbeat_type: int = param(px4.MAV_TYPE_GCS, description='MAV_TYPE of our HEARTBEAT (6 '
                                'GCS: PX4 arms only with a GCS; 18 with a real GCS present)',
                                unit='enum', min=0, max=255)
    heartbeat_rate_hz: float = 1.0
    setpoint_rate_hz: float = param(100.0, description='lowest SET_ATTITUDE_TARGET rate while '
                                    'the command is fresh (repeats between commands)',
                                    unit='Hz', min=2.0, max=500.0,
                                    note='PX4 wants 50..250 Hz and at least 1/COM_OF_LOSS_T')
    setpoint_min_interval_s: float = param(0.002, description='shortest spacing of two new '
                                           'commands on the link; a sooner one waits for it '
                                           '(0 = none; at most 1/setpoint_rate_hz)', unit='s',
                                           min=0.0, max=0.5)
    command_timeout_s: float = param(0.1, description='age after which the controller '
                                     'command is stale', unit='s', min=1e-3, max=10.0,
                                     tunable=True)
    stale_action: str = param('stop', description='stop streaming (PX4 failsafe acts) or send '
                              'the safe command', unit='choice', choices=STALE_ACTIONS,
                              tunable=True)
    safe_thrust_n: float = param(0.0, description='thrust of the safe command', unit='N',
                                 min=0.0, max=1e5, tunable=True)
    safe_omega_flu_radps: tuple[float, float, float] = param(
        (0.0, 0.0, 0.0), description='body rates FLU of the safe command', unit='rad/s',
        rules=(vector(3),), tunable=True)
    highres_imu_rate_hz: float = param(200.0, description='HIGHRES_IMU rate requested (0 = '
                                       'autopilot default)', unit='Hz', min=0.0, max=1000.0)
    attitude_rate_hz: float = param(0.0, description='ATTITUDE + ATTITUDE_QUATERNION rate '
                                    'requested on this link (0 = off: unused by the bridge; '
                                    '< 0 = autopilot default)', unit='Hz', min=-1.0,
                                    max=1000.0)
    ack_timeout_s: float = param(0.5, description='wait for COMMAND_ACK before a retry',
                                 unit='s', min=0.01, max=10.0, tunable=True)
    command_retries: int = param(3, description='retransmissions of a command', unit='count',
                                 min=0, max=20, tunable=True)
    link_timeout_s: float = param(3.0, description='no autopilot HEARTBEAT this long = link '
                                  'lost', unit='s', min=0.1, max=60.0, tunable=True)
    timesync_rate_hz: float = param(1.0, description='TIMESYNC request rate (0 = off)',
                                    unit='Hz', min=0.0, max=100.0)
    timesync_max_rtt_s: float = 0.05

    def __post_init__(self) -> None:
        check_fields(self)
        require(isinstance(self.thrust_model, px4.ThrustModel), 'thrust_model',
                self.thrust_model, 'must be a ThrustModel')
        require(self.source_system != self.target_system, 'source_system', self.source_system,
                'must differ from target_system (PX4 drops commands that claim its own ids)')
        for name in ('heartbeat_rate_hz', 'timesync_max_rtt_s'):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0.0, name, value, 'must be finite, > 0')
        require(self.setpoint_min_interval_s <= 1.0 / self.setpoint_rate_hz,
                'setpoint_min_interval_s', self.setpoint_min_interval_s,
                f'must be <= 1/setpoint_rate_hz = {1.0 / self.setpoint_rate_hz:.6g} s')
        object.__setattr__(self, 'safe_omega_flu_radps',
                           tuple(float(v) for v in self.safe_omega_flu_radps))


#: The fields :meth:`MavlinkBridgeCore.reconfigure` may change (the tunable parameters).
TUNABLE_FIELDS = tuple(f.name for f in fields(BridgeConfig)
                       if getattr(f.metadata.get('tethered_uav_ros.spec'), 'tunable', False))


@dataclass(frozen=True)
class BridgeCallbacks:
    """Optional receivers of what the bridge learns (called from :meth:`poll` / :meth:`tick`).

    Attributes:
        on_imu: ``(sample FRD SI, local receive time [s])`` per HIGHRES_IMU with finite
            values.
        on_attitude: ``(sample ENU/FLU, local receive time [s])`` per ATTITUDE_QUATERNION.
        on_heartbeat: ``(state, local receive time [s])`` per autopilot HEARTBEAT.
        on_statustext: ``(severity, text, local receive time [s])`` per STATUSTEXT.
        on_timesync: ``(offset local - autopilot [ns], round trip [ns])`` per accepted sample.
        on_event: ``(severity, text)`` for the bridge's own notices (link lost/back, stale
            command, command results); the node logs these loudly.
        on_setpoint_sent: ``(tag of the command, local send time [s])`` when a new command
            goes out for the first time (not for its repetitions or the safe command): the
            moment the latency of the sample it answers ends.
    """

    on_imu: Callable[[px4.ImuSampleFrd, float], None] | None = None
    on_attitude: Callable[[AttitudeSample, float], None] | None = None
    on_heartbeat: Callable[[px4.HeartbeatState, float], None] | None = None
    on_statustext: Callable[[int, str, float], None] | None = None
    on_timesync: Callable[[int, int], None] | None = None
    on_event: Callable[[int, str], None] | None = None
    on_setpoint_sent: Callable[[Any, float], None] | None = None


@dataclass(frozen=True)
class BridgeStatus:
    """Snapshot of the bridge's health for ``/diagnostics``.

    Attributes:
        link_ok: an autopilot HEARTBEAT arrived within ``link_timeout_s``.
        link_losses, link_recoveries: link transitions so far.
        heartbeat_age_s: time since the last autopilot HEARTBEAT [s] (inf before any).
        armed, main_mode: from the last autopilot HEARTBEAT (False / 0 before any).
        command_state: ``'none'`` (no command yet), ``'fresh'`` or ``'stale'``.
        stale: the controller's command is stale (stream stopped or safe command sent).
        stale_events: fresh -> stale transitions.
        setpoints_sent, safe_setpoints_sent: SET_ATTITUDE_TARGET messages sent.
        thrust_clamped: setpoints whose thrust was clamped to ``[0, f_max]``.
        rate_clamped: commands whose body rates were scaled down to the limit.
        pack_errors: messages that could not be packed (counted, not sent).
        rx_messages: decoded messages; rx_bad_packets: malformed packets or fragments;
        rx_foreign: messages from other system/component ids; rx_unhandled: message types
        without a handler; rx_invalid: decoded messages with unusable content;
        rx_nonfinite: HIGHRES_IMU messages with a non-finite value (dropped).
        transport_errors: OSErrors of the byte link.
        timesync_offset_ns: local - autopilot time offset estimate [ns] (None before any).
    """

    link_ok: bool
    link_losses: int
    link_recoveries: int
    heartbeat_age_s: float
    armed: bool
    main_mode: int
    command_state: str
    stale: bool
    stale_events: int
    setpoints_sent: int
    safe_setpoints_sent: int
    thrust_clamped: int
    rate_clamped: int
    pack_errors: int
    rx_messages: int
    rx_bad_packets: int
    rx_foreign: int
    rx_unhandled: int
    rx_invalid: int
    rx_nonfinite: int
    transport_errors: int
    timesync_offset_ns: int | None


@dataclass
class _Counters:
    link_losses: int = 0
    link_recoveries: int = 0
    stale_events: int = 0
    setpoints_sent: int = 0
    safe_setpoints_sent: int = 0
    thrust_clamped: int = 0
    rate_clamped: int = 0
    pack_errors: int = 0
    rx_messages: int = 0
    rx_bad_packets: int = 0
    rx_foreign: int = 0
    rx_unhandled: int = 0
    rx_invalid: int = 0
    rx_nonfinite: int = 0
    transport_errors: int = 0


@dataclass
class _Command:
    time_s: float
    setpoint: RatesThrustSetpoint
    sent: bool = False
    tag: Any = None


@dataclass
class _Schedule:
    """Next due time of a periodic transmission."""

    period_s: float
    next_s: float = -math.inf

    def due(self, now_s: float) -> bool:
        """True when due at ``now_s``; advances by whole periods without bursting."""
        if now_s < self.next_s:
            return False
        self.next_s = (now_s + self.period_s if now_s - self.next_s > self.period_s
                       else self.next_s + self.period_s)
        return True


class MavlinkBridgeCore:
    """ROS-free MAVLink link to PX4 (see the module docstring)."""

    def __init__(self, config: BridgeConfig, callbacks: BridgeCallbacks | None = None,
                 transport: ByteTransport | None = None) -> None:
        self.config = config
        self.callbacks = callbacks or BridgeCallbacks()
        self._transport = transport or MavutilTransport(config.connection_url, config.baud)
        self._codec = px4.MavlinkCodec(config.source_system, config.source_component)
        self._counters = _Counters()
        self._dispatch: dict[str, Callable[[Any, float], None]] = {
            'HEARTBEAT': self._on_heartbeat,
            'COMMAND_ACK': self._on_command_ack,
            'HIGHRES_IMU': self._on_highres_imu,
            'ATTITUDE_QUATERNION': self._on_attitude_quaternion,
            'STATUSTEXT': self._on_statustext,
            'TIMESYNC': self._on_timesync,
        }
        # Telemetry the bridge does not use but a PX4 link always carries.
        self._ignored_types = frozenset({'ATTITUDE', 'ATTITUDE_TARGET'})
        self._heartbeat_schedule = _Schedule(1.0 / config.heartbeat_rate_hz)
        self._setpoint_schedule = _Schedule(1.0 / config.setpoint_rate_hz)
        # When the last new command went out [s] (the spacing of setpoint_min_interval_s).
        self._last_new_command_s = -math.inf
        self._timesync_schedule = (_Schedule(1.0 / config.timesync_rate_hz)
                                   if config.timesync_rate_hz > 0.0 else None)
        self._timesync = TimesyncEstimator(config.timesync_max_rtt_s)
        self._statustext = StatustextAssembler()
        self._command: _Command | None = None
        self._stale = False
        self._link_ok = False
        self._ever_linked = False
        self._last_heartbeat_s = -math.inf
        self._last_heartbeat_state: px4.HeartbeatState | None = None
        self._intervals_hz: dict[int, float] = {}
        if config.highres_imu_rate_hz > 0.0:
            self._intervals_hz[px4.MSG_ID_HIGHRES_IMU] = config.highres_imu_rate_hz
        if config.attitude_rate_hz >= 0.0:
            for msg_id in (px4.MSG_ID_ATTITUDE, px4.MSG_ID_ATTITUDE_QUATERNION):
                self._intervals_hz[msg_id] = config.attitude_rate_hz
        self._commands = CommandService(config.ack_timeout_s, config.command_retries)
        self._start_s: float | None = None

    # --- public API -------------------------------------------------------------------------

    @property
    def link_ok(self) -> bool:
        """True while autopilot HEARTBEATs arrive within ``link_timeout_s``."""
        return self._link_ok

    @property
    def heartbeat(self) -> px4.HeartbeatState | None:
        """The last autopilot HEARTBEAT (None before any)."""
        return self._last_heartbeat_state

    @property
    def timesync_offset_ns(self) -> int | None:
        """Filtered local - autopilot time offset [ns] (None before the first answer)."""
        return self._timesync.offset_ns

    def autopilot_usec_to_local_s(self, time_usec: int) -> float | None:
        """Autopilot time [us since boot] on the bridge's clock [s] (None before TIMESYNC)."""
        if self._timesync.offset_ns is None:
            return None
        return (int(time_usec) * 1000 + self._timesync.offset_ns) * 1e-9

    @property
    def transport_errors(self) -> int:
        """Number of OSErrors of the byte link so far (reads and writes)."""
        return self._counters.transport_errors

    def reconfigure(self, config: BridgeConfig) -> None:
        """Take new values of the tunable settings (:data:`TUNABLE_FIELDS`).

        :raises ValueError: ``config`` differs in a setting that needs a restart.
        """
        fixed = [f.name for f in fields(BridgeConfig) if f.name not in TUNABLE_FIELDS
                 and getattr(config, f.name) != getattr(self.config, f.name)]
        if fixed:
            raise ValueError(f'reconfigure: {fixed} need a restart of the bridge')
        self.config = config
        self._commands.ack_timeout_s = config.ack_timeout_s
        self._commands.retries = config.command_retries

    def set_command(self, now_s: float, omega_flu_radps: np.ndarray, thrust_n: float,
                    tag: Any = None) -> bool:
        """Take the controller's latest command (body rates FLU [rad/s], thrust [N]).

        The rates are scaled down to ``max_body_rate_rad_s`` (counted in ``rate_clamped``);
        the thrust is clamped to the thrust model's range when sent. It is sent at once as
        SET_ATTITUDE_TARGET, unless the previous new command went out less than
        ``setpoint_min_interval_s`` ago (then :meth:`tick` sends the newest command when that
        spacing has elapsed); :meth:`tick` repeats it ``1 / setpoint_rate_hz`` after the last
        send while it is fresh. ``tag`` (e.g. the stamp of the sample the command was computed
        from) is handed to ``callbacks.on_setpoint_sent`` at its first send. Returns whether
        the rates were clamped.

        :raises ValueError: a non-finite rate, thrust or time (the command is not taken).
        """
        if not math.isfinite(now_s):
            raise ValueError(f'set_command: now_s={now_s} must be finite')
        setpoint = RatesThrustSetpoint.bounded(omega_flu_radps, thrust_n,
                                               self.config.max_body_rate_rad_s)
        self._counters.rate_clamped += int(setpoint.rate_clamped)
        self._command = _Command(time_s=now_s, setpoint=setpoint, tag=tag)
        self._stream_setpoint(now_s)
        return setpoint.rate_clamped

    def clear_command(self) -> None:
        """Forget the command (no stream, no safe command, not counted as stale)."""
        self._command = None
        self._stale = False

    def request(self, command: MavCommand) -> CommandHandle:
        """Queue any COMMAND_LONG kind; sent while the link is up, with retries."""
        return self._commands.submit(command)

    def request_offboard(self) -> CommandHandle:
        """MAV_CMD_DO_SET_MODE(custom, OFFBOARD); stream setpoints >= 1 s before asking."""
        return self.request(SetModeCommand.offboard())

    def request_mode(self, main_mode: int, sub_mode: int = 0) -> CommandHandle:
        """MAV_CMD_DO_SET_MODE for any PX4 main/sub mode (e.g. AUTO.LOITER to hand back)."""
        return self.request(SetModeCommand(main_mode, sub_mode))

    def request_arm(self, arm: bool) -> CommandHandle:
        """MAV_CMD_COMPONENT_ARM_DISARM (param1 1 arm / 0 disarm, no force value)."""
        return self.request(ArmDisarmCommand(arm))

    def request_message_interval(self, msg_id: int, rate_hz: float) -> CommandHandle:
        """MAV_CMD_SET_MESSAGE_INTERVAL; remembered and re-requested after a link loss."""
        command = MessageIntervalCommand(msg_id, rate_hz)
        self._intervals_hz[msg_id] = rate_hz
        return self.request(command)

    def wait_for(self, handle: CommandHandle, timeout_s: float,
                 clock: Callable[[], float] = time.monotonic,
                 idle_s: float = 0.002) -> CommandHandle:
        """Keep polling and ticking (on ``clock``) until ``handle`` is done or time is up."""
        self.wait_until(lambda: handle.done, timeout_s, clock, idle_s)
        return handle

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float,
                   clock: Callable[[], float] = time.monotonic,
                   idle_s: float = 0.002) -> bool:
        """Keep polling and ticking until ``predicate()`` holds; False on timeout.

        Between rounds it waits until the link is readable or the next transmission is due,
        at most ``idle_s`` (so ``predicate`` is re-evaluated at least that often).
        """
        end_s = clock() + timeout_s
        while True:
            now_s = clock()
            self.poll(now_s)
            self.tick(now_s)
            if predicate():
                return True
            if now_s >= end_s:
                return False
            self.wait_readable(min(max(self.next_due_s(now_s) - now_s, 0.0), idle_s))

    def fileno(self) -> int | None:
        """The link's descriptor for ``select()`` (None: the link must be polled)."""
        return self._transport.fileno()

    def wait_readable(self, timeout_s: float) -> bool:
        """Block until the link is readable or ``timeout_s`` [s] passed; True if readable.

        Without a descriptor the link cannot be waited on: this sleeps at most 2 ms and
        returns True, so the caller polls.
        """
        timeout_s = max(0.0, timeout_s)
        fd = self._transport.fileno()
        if fd is None:
            time.sleep(min(timeout_s, _NO_FD_POLL_S))
            return True
        readable, _, _ = select.select([fd], [], [], timeout_s)
        return bool(readable)

    def next_due_s(self, now_s: float) -> float:
        """When :meth:`tick` next has something to do [s, the caller's clock].

        The earliest of: HEARTBEAT and TIMESYNC, the next setpoint (a new command, the
        repetition, the safe command), the moment the command turns stale, the link
        timeout, COMMAND_LONG (re)transmissions and ack deadlines (while the link is up:
        a command cannot go out before). May lie in the past (then a tick is due now); after
        :meth:`tick` at ``now_s`` it is later than ``now_s``, so an owner that waits for it
        never spins. Incoming packets are not foreseen: wait for them with
        :meth:`wait_readable` or :meth:`fileno`.
        """
        cfg = self.config
        due_s = self._heartbeat_schedule.next_s
        if self._timesync_schedule is not None:
            due_s = min(due_s, self._timesync_schedule.next_s)
        cmd = self._command
        if cmd is not None:
            if not self._stale:
                # Stale once strictly older than the timeout: the next float after it.
                due_s = min(due_s, math.nextafter(cmd.time_s + cfg.command_timeout_s,
                                                  math.inf))
            if not self._stale and not cmd.sent:
                due_s = min(due_s, self._last_new_command_s + cfg.setpoint_min_interval_s)
            elif not self._stale or cfg.stale_action == 'safe_command':
                due_s = min(due_s, self._setpoint_schedule.next_s)
        if self._link_ok:
            due_s = min(due_s, math.nextafter(self._last_heartbeat_s + cfg.link_timeout_s,
                                              math.inf), self._commands.next_due_s())
        return due_s

    def status(self, now_s: float) -> BridgeStatus:
        """Health snapshot (see :class:`BridgeStatus`)."""
        c = self._counters
        hb = self._last_heartbeat_state
        return BridgeStatus(
            link_ok=self._link_ok, link_losses=c.link_losses, link_recoveries=c.link_recoveries,
            heartbeat_age_s=now_s - self._last_heartbeat_s,
            armed=hb.armed if hb else False, main_mode=hb.main_mode if hb else 0,
            command_state=self._command_state(), stale=self._stale,
            stale_events=c.stale_events, setpoints_sent=c.setpoints_sent,
            safe_setpoints_sent=c.safe_setpoints_sent, thrust_clamped=c.thrust_clamped,
            rate_clamped=c.rate_clamped, pack_errors=c.pack_errors,
            rx_messages=c.rx_messages, rx_bad_packets=c.rx_bad_packets,
            rx_foreign=c.rx_foreign, rx_unhandled=c.rx_unhandled, rx_invalid=c.rx_invalid,
            rx_nonfinite=c.rx_nonfinite, transport_errors=c.transport_errors,
            timesync_offset_ns=self._timesync.offset_ns)

    def close(self) -> None:
        """Close the byte link."""
        self._transport.close()

    # --- receiving ----------------------------------------------------------------------------

    def poll(self, now_s: float) -> int:
        """Read and dispatch every pending packet; returns the number of messages handled."""
        handled = 0
        for _ in range(_MAX_READS_PER_POLL):
            try:
                data = self._transport.recv()
            except OSError:
                self._counters.transport_errors += 1
                break
            if not data:
                break
            result = self._codec.decode(data, self._transport.datagram)
            self._counters.rx_bad_packets += result.bad_packets
            for msg in result.messages:
                handled += self._dispatch_message(msg, now_s)
        return handled

    def _dispatch_message(self, msg: Any, now_s: float) -> int:
        self._counters.rx_messages += 1
        cfg = self.config
        if msg.get_srcSystem() != cfg.target_system or (
                cfg.target_component != 0 and msg.get_srcComponent() != cfg.target_component):
            self._counters.rx_foreign += 1
            return 0
        handler = self._dispatch.get(msg.get_type())
        if handler is None:
            if msg.get_type() not in self._ignored_types:
                self._counters.rx_unhandled += 1
            return 0
        try:
            handler(msg, now_s)
        except _CONTENT_ERRORS:
            # A field the handler cannot use (a value out of any range it converts): the
            # message is dropped and counted; the link goes on.
            self._counters.rx_invalid += 1
            return 0
        return 1

    def _on_heartbeat(self, msg: Any, now_s: float) -> None:
        state = px4.HeartbeatState.from_message(msg)
        self._last_heartbeat_s = now_s
        self._last_heartbeat_state = state
        if not self._link_ok:
            self._link_ok = True
            # Announce ourselves at once: on udpin nothing could be sent before the first
            # packet taught us the address, and PX4 must see a GCS before any arm request.
            self._heartbeat_schedule.next_s = -math.inf
            if self._ever_linked:
                self._counters.link_recoveries += 1
                self._event(px4.MavSeverity.NOTICE, 'autopilot link back; re-requesting '
                            f'message intervals {sorted(self._intervals_hz)}')
            self._ever_linked = True
            self._request_all_intervals()
        if self.callbacks.on_heartbeat:
            self.callbacks.on_heartbeat(state, now_s)

    def _on_command_ack(self, msg: Any, now_s: float) -> None:
        if int(msg.target_system) not in (0, self.config.source_system):
            self._counters.rx_foreign += 1
            return
        handle = self._commands.on_ack(int(msg.command), int(msg.result), now_s)
        if handle is None:
            self._counters.rx_invalid += 1
        elif handle.done and not handle.ok:
            self._report_failure(handle)

    def _on_highres_imu(self, msg: Any, now_s: float) -> None:
        sample = px4.imu_sample_from_highres_imu(msg)
        values = (sample.specific_force_frd_mps2, sample.gyro_frd_radps)
        mag_bad = sample.mag_updated and not np.all(np.isfinite(sample.mag_frd_tesla))
        if mag_bad or not all(np.all(np.isfinite(v)) for v in values):
            # PX4 marks missing sensor data with NaN; nothing non-finite is passed on.
            self._counters.rx_nonfinite += 1
            return
        if self.callbacks.on_imu:
            self.callbacks.on_imu(sample, now_s)

    def _on_attitude_quaternion(self, msg: Any, now_s: float) -> None:
        if self.callbacks.on_attitude is None:
            # Nobody listens: skip the conversion (PX4 streams this at 50-100 Hz).
            return
        self.callbacks.on_attitude(attitude_sample(msg), now_s)

    def _on_statustext(self, msg: Any, now_s: float) -> None:
        text = self._statustext.add(msg)
        if text is not None and self.callbacks.on_statustext:
            self.callbacks.on_statustext(int(msg.severity), text, now_s)

    def _on_timesync(self, msg: Any, now_s: float) -> None:
        tc1, ts1 = int(msg.tc1), int(msg.ts1)
        if tc1 == 0:
            # The autopilot asks: answer with our clock, echoing its ts1.
            self._send(self._codec.mav.timesync_encode(int(now_s * 1e9), ts1))
            return
        if not self._timesync.is_ours(ts1):
            self._counters.rx_invalid += 1
            return
        rtt_ns = self._timesync.answer(tc1, ts1, now_s)
        if rtt_ns is not None and self.callbacks.on_timesync:
            self.callbacks.on_timesync(self._timesync.offset_ns, rtt_ns)

    # --- sending ------------------------------------------------------------------------------

    def tick(self, now_s: float) -> None:
        """Send what is due at ``now_s``: heartbeat, timesync, commands, setpoint stream."""
        if self._start_s is None:
            self._start_s = now_s
        self._check_link(now_s)
        if self._heartbeat_schedule.due(now_s):
            self._send(self._codec.mav.heartbeat_encode(
                self.config.heartbeat_type, px4.MAV_AUTOPILOT_INVALID, 0, 0,
                px4.MAV_STATE_ACTIVE, 3))
        if self._timesync_schedule is not None and self._timesync_schedule.due(now_s):
            self._send(self._codec.mav.timesync_encode(0, self._timesync.request(now_s)))
        self._service_commands(now_s)
        self._stream_setpoint(now_s)

    def _check_link(self, now_s: float) -> None:
        if self._link_ok and now_s > self._last_heartbeat_s + self.config.link_timeout_s:
            self._link_ok = False
            self._counters.link_losses += 1
            self._event(px4.MavSeverity.CRITICAL,
                        f'autopilot link lost: no HEARTBEAT for {self.config.link_timeout_s} s')

    def _command_state(self) -> str:
        if self._command is None:
            return 'none'
        return 'stale' if self._stale else 'fresh'

    def _safe_setpoint(self) -> RatesThrustSetpoint:
        return RatesThrustSetpoint.bounded(self.config.safe_omega_flu_radps,
                                           self.config.safe_thrust_n,
                                           self.config.max_body_rate_rad_s)

    def _stream_setpoint(self, now_s: float) -> None:
        cmd = self._command
        if cmd is None:
            return
        # The same expression as in next_due_s, so the wake-up it predicts finds it stale.
        stale = now_s > cmd.time_s + self.config.command_timeout_s
        if stale and not self._stale:
            self._counters.stale_events += 1
            action = ('stopping the setpoint stream (PX4 offboard-loss failsafe will act)'
                      if self.config.stale_action == 'stop' else
                      f'sending the safe command (thrust {self.config.safe_thrust_n} N, '
                      f'rates FLU {self.config.safe_omega_flu_radps} rad/s)')
            self._event(px4.MavSeverity.ERROR,
                        f'controller command stale (older than {self.config.command_timeout_s}'
                        f' s): {action}')
        elif not stale and self._stale:
            self._event(px4.MavSeverity.NOTICE, 'controller command fresh again; streaming')
        self._stale = stale
        if stale and self.config.stale_action == 'stop':
            return
        if not stale and not cmd.sent:
            # A new command goes out now (a repetition just before does not hold it back:
            # only new commands are spaced); its repetitions follow one period later.
            if now_s < self._last_new_command_s + self.config.setpoint_min_interval_s:
                return
            self._last_new_command_s = now_s
            self._setpoint_schedule.next_s = now_s + self._setpoint_schedule.period_s
        elif not self._setpoint_schedule.due(now_s):
            return
        first = not stale and not cmd.sent
        setpoint = self._safe_setpoint() if stale else cmd.setpoint
        msg, thrust_clamped = setpoint.encode(
            self._codec.mav, self.config.thrust_model, self.config.target_system,
            self.config.target_component, self._time_boot_ms(now_s))
        sent = self._send(msg)
        if not stale:
            # Marked sent even when it could not be packed: retried at the next repetition,
            # not in a busy loop.
            cmd.sent = True
        if not sent:
            return
        self._counters.thrust_clamped += int(thrust_clamped)
        if stale:
            self._counters.safe_setpoints_sent += 1
        else:
            self._counters.setpoints_sent += 1
        if first and self.callbacks.on_setpoint_sent:
            self.callbacks.on_setpoint_sent(cmd.tag, now_s)

    def _time_boot_ms(self, now_s: float) -> int:
        start = self._start_s if self._start_s is not None else now_s
        return int((now_s - start) * 1000.0) & 0xFFFFFFFF

    def _request_all_intervals(self) -> None:
        pending = {int(h.params[0]) for h in self._commands.pending()
                   if h.command == px4.MAV_CMD_SET_MESSAGE_INTERVAL}
        for msg_id, rate_hz in self._intervals_hz.items():
            if msg_id not in pending:
                self.request(MessageIntervalCommand(msg_id, rate_hz))

    def _report_failure(self, handle: CommandHandle) -> None:
        self._event(px4.MavSeverity.WARNING, f'command {handle.command} {handle.state.value} '
                    f'(result {handle.result}, {handle.attempts} attempts)')

    def _service_commands(self, now_s: float) -> None:
        for handle in self._commands.expire(now_s):
            self._report_failure(handle)
        if not self._link_ok:
            return
        for handle in self._commands.due(now_s):
            self._send(self._codec.mav.command_long_encode(
                self.config.target_system, self.config.target_component, handle.command,
                min(handle.attempts, 255), *handle.params))

    def _send(self, msg: Any) -> bool:
        """Pack and write ``msg``; False (counted) when it cannot be packed.

        A write error is counted in ``transport_errors`` (the message counts as sent: UDP is
        best effort anyway).
        """
        try:
            data = self._codec.pack(msg)
        except (struct.error, OverflowError, ValueError, TypeError) as exc:
            self._counters.pack_errors += 1
            count = self._counters.pack_errors
            if count & (count - 1) == 0:
                # Logged at the 1st, 2nd, 4th, 8th ... error: visible, never a flood.
                self._event(px4.MavSeverity.ERROR, f'cannot pack {msg.get_type()} ({exc}); '
                            f'not sent ({count} so far). This is a bug: please report it.')
            return False
        try:
            self._transport.write(data)
        except OSError:
            self._counters.transport_errors += 1
        return True

    def _event(self, severity: int, text: str) -> None:
        if self.callbacks.on_event:
            self.callbacks.on_event(int(severity), text)
