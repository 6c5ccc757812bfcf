"""MAVLink commands to PX4 (COMMAND_LONG / COMMAND_ACK), one small class per command kind.

- :class:`SetModeCommand` (``MAV_CMD_DO_SET_MODE``, e.g. :meth:`SetModeCommand.offboard`),
  :class:`ArmDisarmCommand` (``MAV_CMD_COMPONENT_ARM_DISARM``) and
  :class:`MessageIntervalCommand` (``MAV_CMD_SET_MESSAGE_INTERVAL``) turn what the caller
  means into the seven COMMAND_LONG parameters;
- :class:`CommandHandle` is one request and its outcome (:class:`CommandState`);
- :class:`CommandService` is the command protocol of one link: a request is sent when the
  link is up, retransmitted after ``ack_timeout_s`` without a COMMAND_ACK, retried later on
  TEMPORARILY_REJECTED, and finished on ACCEPTED, a refusal or when the retries are used up.
  COMMAND_ACK names only the command id, so one command per id is in flight.

No I/O and no clock of its own: the owner passes its time and sends what :meth:`due` yields.
The protocol facts are in :mod:`tethered_uav_ros.protocols.mavlink_px4` (``docs/mavlink.md``).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass
from typing import Iterator

from tethered_uav_ros.protocols import mavlink_px4 as px4


@dataclass(frozen=True)
class MavCommand:
    """A COMMAND_LONG request: the MAV_CMD id and its parameters (padded to seven)."""

    command: int
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        if not 0 <= self.command <= 0xFFFF:
            raise ValueError(f'command={self.command}: a MAV_CMD id is in 0..65535')
        if len(self.params) > 7 or not all(math.isfinite(p) for p in self.params):
            raise ValueError(f'params={self.params}: at most 7 finite values')
        object.__setattr__(self, 'params',
                           tuple(float(p) for p in self.params) + (0.0,) * (7 - len(self.params)))


class SetModeCommand(MavCommand):
    """``MAV_CMD_DO_SET_MODE(custom, main_mode, sub_mode)``: any PX4 mode."""

    def __init__(self, main_mode: int, sub_mode: int = 0) -> None:
        super().__init__(px4.MAV_CMD_DO_SET_MODE,
                         (px4.DO_SET_MODE_PARAM1_CUSTOM, float(main_mode), float(sub_mode)))

    @classmethod
    def offboard(cls) -> SetModeCommand:
        """OFFBOARD; PX4 accepts it only after the setpoint stream has run for a while."""
        return cls(px4.Px4MainMode.OFFBOARD)


class ArmDisarmCommand(MavCommand):
    """``MAV_CMD_COMPONENT_ARM_DISARM``: param1 1 arms, 0 disarms (never the force value)."""

    def __init__(self, arm: bool) -> None:
        super().__init__(px4.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0,))


class MessageIntervalCommand(MavCommand):
    """``MAV_CMD_SET_MESSAGE_INTERVAL(msg_id, 1e6 / rate_hz)``; ``rate_hz <= 0`` disables."""

    def __init__(self, msg_id: int, rate_hz: float) -> None:
        if not 0 <= msg_id <= 0xFFFFFF:
            raise ValueError(f'msg_id={msg_id} is not a message id')
        super().__init__(px4.MAV_CMD_SET_MESSAGE_INTERVAL,
                         (float(msg_id), px4.message_interval_us(rate_hz)))


class CommandState(enum.Enum):
    """Where a COMMAND_LONG request stands."""

    QUEUED = 'queued'  # not sent yet (link down, or a same-id command is in flight)
    WAITING = 'waiting'  # sent, waiting for COMMAND_ACK
    ACCEPTED = 'accepted'
    FAILED = 'failed'  # refused (DENIED, UNSUPPORTED, ...) or retries used up
    TIMED_OUT = 'timed_out'  # no ACK after every retry


class CommandHandle:
    """A COMMAND_LONG request and its outcome (advanced by the service, read by the caller).

    Attributes:
        command: MAV_CMD id; params: param1..param7.
        state: :class:`CommandState`; result: last MAV_RESULT received (None before).
        attempts: transmissions so far.
    """

    def __init__(self, request: MavCommand) -> None:
        self.request = request
        self.command = request.command
        self.params = request.params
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


class CommandService:
    """The COMMAND_LONG / COMMAND_ACK protocol of one link (see the module docstring).

    ``finished(handle)`` of :meth:`service` and :meth:`on_ack` returns the handles that ended
    unsuccessfully so the owner can report them.
    """

    def __init__(self, ack_timeout_s: float, retries: int) -> None:
        self.ack_timeout_s = ack_timeout_s
        self.retries = retries
        self._inflight: dict[int, CommandHandle] = {}
        self._queued: deque[CommandHandle] = deque()

    def submit(self, request: MavCommand) -> CommandHandle:
        """Queue ``request``; it goes out at the next :meth:`due` while the link is up."""
        handle = CommandHandle(request)
        self._queued.append(handle)
        return handle

    def pending(self) -> list[CommandHandle]:
        """Queued and in-flight requests."""
        return [*self._queued, *self._inflight.values()]

    def next_due_s(self) -> float:
        """When :meth:`due` next has something to send or to time out (-inf: now)."""
        if any(h.command not in self._inflight for h in self._queued):
            return -math.inf
        due_s = math.inf
        for handle in self._inflight.values():
            due_s = min(due_s, handle.next_send_s, handle.deadline_s)
        return due_s

    def _retries_left(self, handle: CommandHandle) -> bool:
        return handle.attempts <= self.retries

    def _finish(self, handle: CommandHandle, state: CommandState) -> CommandHandle:
        handle.state = state
        self._inflight.pop(handle.command, None)
        return handle

    def expire(self, now_s: float) -> list[CommandHandle]:
        """Retransmit or time out the requests whose ACK is overdue; return the timed out."""
        ended = []
        for handle in list(self._inflight.values()):
            if now_s >= handle.deadline_s:
                if self._retries_left(handle):
                    handle.next_send_s = now_s
                else:
                    ended.append(self._finish(handle, CommandState.TIMED_OUT))
        return ended

    def due(self, now_s: float) -> Iterator[CommandHandle]:
        """The requests to send now (the link is up); each is marked sent as it is yielded.

        A request whose same-id predecessor just timed out goes out in the same call.
        """
        for handle in list(self._queued):
            if handle.command not in self._inflight:
                self._queued.remove(handle)
                self._inflight[handle.command] = handle
        for handle in self._inflight.values():
            if now_s >= handle.next_send_s:
                yield handle
                handle.attempts += 1
                handle.state = CommandState.WAITING
                handle.next_send_s = math.inf
                handle.deadline_s = now_s + self.ack_timeout_s

    def on_ack(self, command: int, result: int, now_s: float) -> CommandHandle | None:
        """Advance the request of ``command`` by a COMMAND_ACK; None when none is in flight.

        Returns the handle (its ``state`` says whether it ended).
        """
        handle = self._inflight.get(int(command))
        if handle is None:
            return None
        handle.result = int(result)
        if result == px4.MavResult.ACCEPTED:
            self._finish(handle, CommandState.ACCEPTED)
        elif result == px4.MavResult.IN_PROGRESS:
            handle.deadline_s = now_s + self.ack_timeout_s
        elif result == px4.MavResult.TEMPORARILY_REJECTED and self._retries_left(handle):
            # Try again later: PX4 rejects temporarily, e.g. OFFBOARD before the stream.
            handle.deadline_s = math.inf
            handle.next_send_s = now_s + self.ack_timeout_s
        else:
            self._finish(handle, CommandState.FAILED)
        return handle
