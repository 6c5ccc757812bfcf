"""The MAVLink bridge to PX4 without ROS: heartbeat, commands, setpoint stream, telemetry.

:class:`MavlinkBridgeCore` is driven by its owner's clock and is not thread-safe (an owner
with several threads serialises every call with one lock):

- :meth:`MavlinkBridgeCore.poll` reads every pending packet (non-blocking) and dispatches it
  through a ``message type -> handler`` table after a source-id filter; malformed or
  unexpected packets are counted, never raised;
- :meth:`MavlinkBridgeCore.tick` sends what is due: HEARTBEAT (1 Hz), TIMESYNC requests,
  COMMAND_LONG (re)transmissions and the SET_ATTITUDE_TARGET stream while the controller's
  command is fresh. A stale command stops the stream (PX4's offboard-loss failsafe then acts)
  or is replaced by a configured safe command, with a status flag, a counter and an event;
- :meth:`MavlinkBridgeCore.set_command` sends a new command at once (no wait for the next
  stream slot; new commands at most one per ``setpoint_min_interval_s``) and restarts the
  stream's period from it, so the stream never falls below ``setpoint_rate_hz``;
- :meth:`MavlinkBridgeCore.next_due_s` and :meth:`MavlinkBridgeCore.fileno` /
  :meth:`MavlinkBridgeCore.wait_readable` let the owner block until the link is readable or
  the next transmission is due, instead of polling on a fixed period.

Commands (:meth:`request_offboard`, :meth:`request_arm`, :meth:`request_message_interval`)
return a :class:`CommandHandle` whose state a small machine advances on COMMAND_ACK or ack
timeout with bounded retries; :meth:`wait_for` is a blocking helper that keeps polling.

The protocol facts (ids, type-mask semantics, thrust model, frames) live in
:mod:`tethered_uav_ros.protocols.mavlink_px4`; see ``docs/mavlink.md``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
import enum
import math
import select
import time
from typing import Any, Protocol

import numpy as np

from tethered_uav_ros.core import frames
from tethered_uav_ros.protocols import mavlink_px4 as px4

STALE_ACTIONS = ('stop', 'safe_command')
#: How many outstanding TIMESYNC requests are remembered to match answers.
_TIMESYNC_OUTSTANDING = 8
#: Weight of a new TIMESYNC sample in the offset filter (first sample taken as is).
_TIMESYNC_FILTER_GAIN = 0.2
#: Multi-chunk STATUSTEXTs being assembled at once (oldest dropped beyond this).
_STATUSTEXT_PENDING = 8
#: Upper bound of datagrams / chunks read per poll, so one poll stays bounded in time.
_MAX_READS_PER_POLL = 2000
#: Longest sleep of :meth:`MavlinkBridgeCore.wait_readable` on a transport without a file
#: descriptor: such a link is polled, so this is its worst-case extra read latency.
_NO_FD_POLL_S = 0.002


class ByteTransport(Protocol):
    """Byte link under the bridge (UDP, serial, ...); non-blocking."""

    datagram: bool

    def recv(self) -> bytes:
        """Return pending bytes (one datagram for UDP), or ``b''`` when nothing is pending."""

    def fileno(self) -> int | None:
        """A descriptor ``select()`` reports readable when data is pending, or None."""

    def write(self, data: bytes) -> None:
        """Send ``data`` (best effort)."""

    def close(self) -> None:
        """Release the link."""


class MavutilTransport:
    """:class:`ByteTransport` over a pymavlink ``mavutil`` connection (udpin/udpout/serial/tcp).

    Only the byte I/O of ``mavutil`` is used; packing and parsing are done by
    :class:`~tethered_uav_ros.protocols.mavlink_px4.MavlinkCodec` (MAVLink 2, common dialect)
    so the process-wide mavutil dialect and protocol version are irrelevant.
    """

    def __init__(self, url: str, baud: int) -> None:
        from pymavlink import mavutil

        self._conn = mavutil.mavlink_connection(url, baud=baud, autoreconnect=True)
        self.datagram = isinstance(self._conn, mavutil.mavudp)

    def recv(self) -> bytes:
        """Non-blocking read (``mavudp`` is non-blocking; serial reads what is waiting)."""
        data = self._conn.recv(4096)
        if not data:
            return b''
        return bytes(data) if not isinstance(data, str) else data.encode('latin-1')

    def fileno(self) -> int | None:
        """The connection's current descriptor (UDP socket, serial device, TCP socket).

        Read on every call: a reconnecting serial or TCP link gets a new one. None when
        mavutil has none (then the bridge's owner polls).
        """
        fd = getattr(self._conn, 'fd', None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    def write(self, data: bytes) -> None:
        """Send through the mavutil connection."""
        self._conn.write(data)

    def close(self) -> None:
        """Close the mavutil connection."""
        self._conn.close()


def _validate_id(owner: str, name: str, value: int) -> None:
    if not 0 <= value <= 255:
        raise ValueError(f'{owner}.{name}={value} must be in 0..255')


def _validate_positive(owner: str, name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f'{owner}.{name}={value} must be finite and > 0')


@dataclass(frozen=True)
class BridgeConfig:
    """Configuration of :class:`MavlinkBridgeCore`.

    Attributes:
        thrust_model: newtons <-> PX4 normalized thrust of the vehicle flown.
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
    connection_url: str = 'udpin:127.0.0.1:14540'
    baud: int = 921600
    source_system: int = 255
    source_component: int = 0
    target_system: int = 1
    target_component: int = 1
    heartbeat_type: int = px4.MAV_TYPE_GCS
    heartbeat_rate_hz: float = 1.0
    setpoint_rate_hz: float = 100.0
    setpoint_min_interval_s: float = 0.002
    command_timeout_s: float = 0.1
    stale_action: str = 'stop'
    safe_thrust_n: float = 0.0
    safe_omega_flu_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    highres_imu_rate_hz: float = 200.0
    attitude_rate_hz: float = -1.0
    ack_timeout_s: float = 0.5
    command_retries: int = 3
    link_timeout_s: float = 3.0
    timesync_rate_hz: float = 1.0
    timesync_max_rtt_s: float = 0.05

    def __post_init__(self) -> None:
        owner = 'BridgeConfig'
        if not isinstance(self.thrust_model, px4.ThrustModel):
            raise ValueError(f'{owner}.thrust_model={self.thrust_model!r} must be a ThrustModel')
        if not self.connection_url:
            raise ValueError(f'{owner}.connection_url={self.connection_url!r} must not be empty')
        if self.baud <= 0:
            raise ValueError(f'{owner}.baud={self.baud} must be > 0')
        for name in ('source_system', 'source_component', 'target_system',
                     'target_component', 'heartbeat_type'):
            _validate_id(owner, name, getattr(self, name))
        if self.source_system == self.target_system:
            raise ValueError(
                f'{owner}.source_system={self.source_system} must differ from target_system '
                '(PX4 drops commands that claim its own ids)')
        for name in ('heartbeat_rate_hz', 'command_timeout_s', 'ack_timeout_s',
                     'link_timeout_s', 'timesync_max_rtt_s'):
            _validate_positive(owner, name, getattr(self, name))
        if not (math.isfinite(self.setpoint_rate_hz) and 2.0 <= self.setpoint_rate_hz <= 500.0):
            raise ValueError(
                f'{owner}.setpoint_rate_hz={self.setpoint_rate_hz} must be in [2, 500] '
                '(PX4 wants 50..250 Hz and at least 1/COM_OF_LOSS_T)')
        if not (math.isfinite(self.setpoint_min_interval_s)
                and 0.0 <= self.setpoint_min_interval_s <= 1.0 / self.setpoint_rate_hz):
            raise ValueError(
                f'{owner}.setpoint_min_interval_s={self.setpoint_min_interval_s} must be in '
                f'[0, 1/setpoint_rate_hz = {1.0 / self.setpoint_rate_hz:.6g}] s')
        if self.stale_action not in STALE_ACTIONS:
            raise ValueError(f'{owner}.stale_action={self.stale_action!r} must be one of '
                             f'{STALE_ACTIONS}')
        if not math.isfinite(self.safe_thrust_n) or self.safe_thrust_n < 0.0:
            raise ValueError(f'{owner}.safe_thrust_n={self.safe_thrust_n} must be finite, >= 0')
        if (len(self.safe_omega_flu_radps) != 3
                or not all(math.isfinite(v) for v in self.safe_omega_flu_radps)):
            raise ValueError(f'{owner}.safe_omega_flu_radps={self.safe_omega_flu_radps} must '
                             'be 3 finite values')
        for name in ('highres_imu_rate_hz', 'timesync_rate_hz'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'{owner}.{name}={value} must be finite and >= 0')
        if not math.isfinite(self.attitude_rate_hz):
            raise ValueError(f'{owner}.attitude_rate_hz={self.attitude_rate_hz} must be finite')
        if not 0 <= self.command_retries <= 20:
            raise ValueError(f'{owner}.command_retries={self.command_retries} must be in 0..20')


class CommandState(enum.Enum):
    """Where a COMMAND_LONG request stands."""

    QUEUED = 'queued'  # not sent yet (link down, or a same-id command is in flight)
    WAITING = 'waiting'  # sent, waiting for COMMAND_ACK
    ACCEPTED = 'accepted'
    FAILED = 'failed'  # refused (DENIED, UNSUPPORTED, ...) or retries used up
    TIMED_OUT = 'timed_out'  # no ACK after every retry


class CommandHandle:
    """A COMMAND_LONG request and its outcome (advanced by the bridge, read by the caller).

    Attributes:
        command: MAV_CMD id; params: param1..param7.
        state: :class:`CommandState`; result: last MAV_RESULT received (None before).
        attempts: transmissions so far.
    """

    def __init__(self, command: int, params: tuple[float, ...]) -> None:
        self.command = command
        self.params = params
        self.state = CommandState.QUEUED
        self.result: int | None = None
        self.attempts = 0
        self.next_send_s = -math.inf
        self.deadline_s = math.inf

    @property
    def done(self) -> bool:
        """True once accepted, failed or timed out."""
        return self.state in (CommandState.ACCEPTED, CommandState.FAILED,
                              CommandState.TIMED_OUT)

    @property
    def ok(self) -> bool:
        """True when the autopilot accepted the command."""
        return self.state is CommandState.ACCEPTED

    def __repr__(self) -> str:
        return (f'CommandHandle(command={self.command}, params={self.params}, '
                f'state={self.state.value}, result={self.result}, attempts={self.attempts})')


@dataclass(frozen=True)
class AttitudeSample:
    """ATTITUDE_QUATERNION converted to the project frames.

    Attributes:
        time_boot_ms: autopilot time since boot [ms].
        rotation_enu_flu: attitude, FLU body -> ENU world.
        omega_flu_radps: body rates FLU [rad/s].
    """

    time_boot_ms: int
    rotation_enu_flu: np.ndarray
    omega_flu_radps: np.ndarray


@dataclass(frozen=True)
class BridgeCallbacks:
    """Optional receivers of what the bridge learns (called from :meth:`poll` / :meth:`tick`).

    Attributes:
        on_imu: ``(sample FRD SI, local receive time [s])`` per HIGHRES_IMU.
        on_attitude: ``(sample ENU/FLU, local receive time [s])`` per ATTITUDE_QUATERNION.
        on_heartbeat: ``(state, local receive time [s])`` per autopilot HEARTBEAT.
        on_statustext: ``(severity, text, local receive time [s])`` per STATUSTEXT.
        on_timesync: ``(offset local - autopilot [ns], round trip [ns])`` per accepted sample.
        on_event: ``(severity, text)`` for the bridge's own notices (link lost/back, stale
            command, command results); the node logs these loudly.
    """

    on_imu: Callable[[px4.ImuSampleFrd, float], None] | None = None
    on_attitude: Callable[[AttitudeSample, float], None] | None = None
    on_heartbeat: Callable[[px4.HeartbeatState, float], None] | None = None
    on_statustext: Callable[[int, str, float], None] | None = None
    on_timesync: Callable[[int, int], None] | None = None
    on_event: Callable[[int, str], None] | None = None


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
        rx_messages: decoded messages; rx_bad_packets: malformed packets or fragments;
        rx_foreign: messages from other system/component ids; rx_unhandled: message types
        without a handler; rx_invalid: decoded messages with unusable content.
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
    rx_messages: int
    rx_bad_packets: int
    rx_foreign: int
    rx_unhandled: int
    rx_invalid: int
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
    rx_messages: int = 0
    rx_bad_packets: int = 0
    rx_foreign: int = 0
    rx_unhandled: int = 0
    rx_invalid: int = 0
    transport_errors: int = 0


@dataclass
class _Command:
    time_s: float
    omega_flu_radps: np.ndarray
    thrust_n: float
    sent: bool = False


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


@dataclass
class _Timesync:
    outstanding: deque = field(default_factory=lambda: deque(maxlen=_TIMESYNC_OUTSTANDING))
    offset_ns: int | None = None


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
        self._timesync = _Timesync()
        self._statustext_chunks: dict[int, dict[int, str]] = {}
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
        self._inflight: dict[int, CommandHandle] = {}
        self._queued: deque[CommandHandle] = deque()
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

    def set_command(self, now_s: float, omega_flu_radps: np.ndarray, thrust_n: float) -> None:
        """Take the controller's latest command (body rates FLU [rad/s], thrust [N]).

        It is sent at once as SET_ATTITUDE_TARGET, unless the previous new command went out
        less than ``setpoint_min_interval_s`` ago (then :meth:`tick` sends the newest command
        when that spacing has elapsed); :meth:`tick` repeats it ``1 / setpoint_rate_hz``
        after the last send while it is fresh.
        """
        omega = np.asarray(omega_flu_radps, dtype=float)
        if omega.shape != (3,) or not np.all(np.isfinite(omega)):
            raise ValueError(f'set_command: omega_flu_radps={omega_flu_radps} must be 3 finite '
                             'values')
        if not math.isfinite(thrust_n):
            raise ValueError(f'set_command: thrust_n={thrust_n} must be finite')
        if not math.isfinite(now_s):
            raise ValueError(f'set_command: now_s={now_s} must be finite')
        self._command = _Command(time_s=now_s, omega_flu_radps=omega.copy(),
                                 thrust_n=float(thrust_n))
        self._stream_setpoint(now_s)

    def clear_command(self) -> None:
        """Forget the command (no stream, no safe command, not counted as stale)."""
        self._command = None
        self._stale = False

    def request_offboard(self) -> CommandHandle:
        """MAV_CMD_DO_SET_MODE(custom, OFFBOARD); stream setpoints >= 1 s before asking."""
        return self._enqueue(px4.MAV_CMD_DO_SET_MODE,
                             (px4.DO_SET_MODE_PARAM1_CUSTOM, float(px4.Px4MainMode.OFFBOARD)))

    def request_mode(self, main_mode: int, sub_mode: int = 0) -> CommandHandle:
        """MAV_CMD_DO_SET_MODE for any PX4 main/sub mode (e.g. AUTO.LOITER to hand back)."""
        return self._enqueue(px4.MAV_CMD_DO_SET_MODE,
                             (px4.DO_SET_MODE_PARAM1_CUSTOM, float(main_mode), float(sub_mode)))

    def request_arm(self, arm: bool) -> CommandHandle:
        """MAV_CMD_COMPONENT_ARM_DISARM (param1 1 arm / 0 disarm, no force value)."""
        return self._enqueue(px4.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,))

    def request_message_interval(self, msg_id: int, rate_hz: float) -> CommandHandle:
        """MAV_CMD_SET_MESSAGE_INTERVAL; remembered and re-requested after a link loss."""
        if not 0 <= msg_id <= 0xFFFFFF:
            raise ValueError(f'request_message_interval: msg_id={msg_id} is not a message id')
        interval_us = px4.message_interval_us(rate_hz)
        self._intervals_hz[msg_id] = rate_hz
        return self._enqueue(px4.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us))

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
                                              math.inf))
            if any(h.command not in self._inflight for h in self._queued):
                return -math.inf
            for handle in self._inflight.values():
                due_s = min(due_s, handle.next_send_s, handle.deadline_s)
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
            rx_messages=c.rx_messages, rx_bad_packets=c.rx_bad_packets,
            rx_foreign=c.rx_foreign, rx_unhandled=c.rx_unhandled, rx_invalid=c.rx_invalid,
            transport_errors=c.transport_errors, timesync_offset_ns=self._timesync.offset_ns)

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
        handler(msg, now_s)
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
        handle = self._inflight.get(int(msg.command))
        if handle is None:
            self._counters.rx_invalid += 1
            return
        result = int(msg.result)
        handle.result = result
        if result == px4.MavResult.ACCEPTED:
            self._finish(handle, CommandState.ACCEPTED)
        elif result == px4.MavResult.IN_PROGRESS:
            handle.deadline_s = now_s + self.config.ack_timeout_s
        elif result == px4.MavResult.TEMPORARILY_REJECTED and self._retries_left(handle):
            # Try again later: PX4 rejects temporarily, e.g. OFFBOARD before the stream.
            handle.deadline_s = math.inf
            handle.next_send_s = now_s + self.config.ack_timeout_s
        else:
            self._finish(handle, CommandState.FAILED)

    def _on_highres_imu(self, msg: Any, now_s: float) -> None:
        sample = px4.imu_sample_from_highres_imu(msg)
        if self.callbacks.on_imu:
            self.callbacks.on_imu(sample, now_s)

    def _on_attitude_quaternion(self, msg: Any, now_s: float) -> None:
        if self.callbacks.on_attitude is None:
            # Nobody listens: skip the conversion (PX4 streams this at 50-100 Hz).
            return
        q_wxyz = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
        try:
            r_ned_frd = frames.rotation_from_quaternion_xyzw(
                frames.quaternion_xyzw_from_wxyz(q_wxyz))
        except ValueError:
            self._counters.rx_invalid += 1
            return
        omega_frd = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
        sample = AttitudeSample(
            time_boot_ms=int(msg.time_boot_ms),
            rotation_enu_flu=frames.rotation_ned_frd_to_enu_flu(r_ned_frd),
            omega_flu_radps=frames.vector_frd_to_flu(omega_frd))
        self.callbacks.on_attitude(sample, now_s)

    def _on_statustext(self, msg: Any, now_s: float) -> None:
        text = msg.text
        if isinstance(text, (bytes, bytearray)):
            text = bytes(text).split(b'\0', 1)[0].decode('utf-8', 'replace')
        text = str(text)
        text_id = int(getattr(msg, 'id', 0))
        if text_id != 0:
            # Multi-chunk text: collect until the chunk shorter than 50 characters.
            chunks = self._statustext_chunks.pop(text_id, {})
            chunks[int(getattr(msg, 'chunk_seq', 0))] = text
            if len(text) == px4.STATUSTEXT_MAX_CHARS:
                self._statustext_chunks[text_id] = chunks
                while len(self._statustext_chunks) > _STATUSTEXT_PENDING:
                    self._statustext_chunks.pop(next(iter(self._statustext_chunks)))
                return
            text = ''.join(chunks[seq] for seq in sorted(chunks))
        if self.callbacks.on_statustext:
            self.callbacks.on_statustext(int(msg.severity), text, now_s)

    def _on_timesync(self, msg: Any, now_s: float) -> None:
        now_ns = int(now_s * 1e9)
        tc1, ts1 = int(msg.tc1), int(msg.ts1)
        if tc1 == 0:
            # The autopilot asks: answer with our clock, echoing its ts1.
            self._send(self._codec.mav.timesync_encode(now_ns, ts1))
            return
        if ts1 not in self._timesync.outstanding:
            self._counters.rx_invalid += 1
            return
        self._timesync.outstanding.remove(ts1)
        rtt_ns = now_ns - ts1
        if rtt_ns < 0 or rtt_ns > self.config.timesync_max_rtt_s * 1e9:
            return
        sample = px4.timesync_offset_ns(ts1, tc1, now_ns)
        previous = self._timesync.offset_ns
        self._timesync.offset_ns = (sample if previous is None else
                                    int(round(previous + _TIMESYNC_FILTER_GAIN
                                              * (sample - previous))))
        if self.callbacks.on_timesync:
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
            ts1 = int(now_s * 1e9)
            self._timesync.outstanding.append(ts1)
            self._send(self._codec.mav.timesync_encode(0, ts1))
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
        if stale:
            omega = np.asarray(self.config.safe_omega_flu_radps, dtype=float)
            thrust_n = self.config.safe_thrust_n
        else:
            omega, thrust_n = cmd.omega_flu_radps, cmd.thrust_n
        fields, clamped = px4.attitude_target_from_rates_thrust(
            omega, thrust_n, self.config.thrust_model, self.config.target_system,
            self.config.target_component, self._time_boot_ms(now_s))
        self._send(self._codec.mav.set_attitude_target_encode(
            fields.time_boot_ms, fields.target_system, fields.target_component,
            fields.type_mask, list(fields.q_wxyz), fields.body_roll_rate,
            fields.body_pitch_rate, fields.body_yaw_rate, fields.thrust))
        self._counters.thrust_clamped += int(clamped)
        if stale:
            self._counters.safe_setpoints_sent += 1
        else:
            cmd.sent = True
            self._counters.setpoints_sent += 1

    def _time_boot_ms(self, now_s: float) -> int:
        start = self._start_s if self._start_s is not None else now_s
        return int((now_s - start) * 1000.0) & 0xFFFFFFFF

    def _enqueue(self, command: int, params: tuple[float, ...]) -> CommandHandle:
        padded = tuple(params) + (0.0,) * (7 - len(params))
        handle = CommandHandle(command, padded)
        self._queued.append(handle)
        return handle

    def _request_all_intervals(self) -> None:
        pending = {int(h.params[0]) for h in [*self._queued, *self._inflight.values()]
                   if h.command == px4.MAV_CMD_SET_MESSAGE_INTERVAL}
        for msg_id, rate_hz in self._intervals_hz.items():
            if msg_id in pending:
                continue
            self._enqueue(px4.MAV_CMD_SET_MESSAGE_INTERVAL,
                          (float(msg_id), px4.message_interval_us(rate_hz)))

    def _retries_left(self, handle: CommandHandle) -> bool:
        return handle.attempts <= self.config.command_retries

    def _finish(self, handle: CommandHandle, state: CommandState) -> None:
        handle.state = state
        self._inflight.pop(handle.command, None)
        if state is not CommandState.ACCEPTED:
            self._event(px4.MavSeverity.WARNING, f'command {handle.command} '
                        f'{state.value} (result {handle.result}, {handle.attempts} attempts)')

    def _service_commands(self, now_s: float) -> None:
        for handle in list(self._inflight.values()):
            if now_s >= handle.deadline_s:
                if self._retries_left(handle):
                    handle.next_send_s = now_s
                else:
                    self._finish(handle, CommandState.TIMED_OUT)
        if not self._link_ok:
            return
        # COMMAND_ACK names only the command id, so one command per id is in flight; one
        # whose predecessor just timed out goes out in this same tick.
        for handle in list(self._queued):
            if handle.command not in self._inflight:
                self._queued.remove(handle)
                self._inflight[handle.command] = handle
        for handle in self._inflight.values():
            if now_s >= handle.next_send_s:
                self._send(self._codec.mav.command_long_encode(
                    self.config.target_system, self.config.target_component, handle.command,
                    min(handle.attempts, 255), *handle.params))
                handle.attempts += 1
                handle.state = CommandState.WAITING
                handle.next_send_s = math.inf
                handle.deadline_s = now_s + self.config.ack_timeout_s

    def _send(self, msg: Any) -> None:
        try:
            self._transport.write(self._codec.pack(msg))
        except OSError:
            self._counters.transport_errors += 1

    def _event(self, severity: int, text: str) -> None:
        if self.callbacks.on_event:
            self.callbacks.on_event(int(severity), text)
