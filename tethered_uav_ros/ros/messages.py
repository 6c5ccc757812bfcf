"""Message helpers of the nodes: stamps, ``sensor_msgs/JointState``, plausible stamps.

- :func:`stamp_to_seconds` / :func:`seconds_to_stamp`;
- :func:`joint_state` builds a ``JointState``; :func:`joint_values` reads one by name and
  raises :class:`MalformedMessage` naming what is wrong (missing names, bad lengths,
  non-finite values);
- :class:`StampCheck`: a received stamp implausibly far from the node clock's receive time
  is rejected, counted and logged (:class:`tethered_uav_ros.core.health.StampGate`).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

from builtin_interfaces.msg import Time
from rclpy.node import Node
from sensor_msgs.msg import JointState

from tethered_uav_ros.core.health import LogThrottle, StampGate, StampLimits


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


class StampCheck:
    """Plausibility of received stamps against the node clock (:class:`StampGate`).

    ``limits`` may be replaced at run time (tuned ``stamp_limits.*``). A rejected stamp is
    logged (throttled) naming the topic, the offset and the limit.
    """

    def __init__(self, node: Node, limits: StampLimits, allow_unstamped: bool = False) -> None:
        self._node = node
        self.gate = StampGate(limits, allow_unstamped)
        self._log = LogThrottle()

    @property
    def limits(self) -> StampLimits:
        """The limits in force."""
        return self.gate.limits

    @limits.setter
    def limits(self, limits: StampLimits) -> None:
        self.gate.limits = limits

    def plausible(self, stamp: Time, topic: str) -> bool:
        """Whether ``stamp`` of a message of ``topic`` just received is plausible."""
        receive_s = self._node.get_clock().now().nanoseconds * 1e-9
        reason = self.gate.check(stamp_to_seconds(stamp), receive_s)
        if reason is None:
            return True
        if self._log.due():
            self._node.get_logger().warn(
                f'{self._node.get_name()}: dropped a {topic} message: {reason}. Check the '
                "publisher's clock (all nodes must stamp with one clock).")
        return False
