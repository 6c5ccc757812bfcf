"""Telemetry from PX4 at the message level: attitude, multi-chunk STATUSTEXT, TIMESYNC.

- :func:`attitude_sample` converts ATTITUDE_QUATERNION to the project frames;
- :class:`StatustextAssembler` joins the chunks of a long STATUSTEXT (MAVLink 2 ``id`` /
  ``chunk_seq``);
- :class:`TimesyncEstimator` sends TIMESYNC requests' stamps, matches the answers and filters
  the clock offset local - autopilot.

HIGHRES_IMU and HEARTBEAT decoding are in :mod:`tethered_uav_ros.protocols.mavlink_px4`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from tethered_uav_ros.core import frames
from tethered_uav_ros.protocols import mavlink_px4 as px4

#: How many outstanding TIMESYNC requests are remembered to match answers.
TIMESYNC_OUTSTANDING = 8
#: Weight of a new TIMESYNC sample in the offset filter (first sample taken as is).
TIMESYNC_FILTER_GAIN = 0.2
#: Multi-chunk STATUSTEXTs being assembled at once (oldest dropped beyond this).
STATUSTEXT_PENDING = 8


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


def attitude_sample(msg: Any) -> AttitudeSample:
    """ATTITUDE_QUATERNION (NED/FRD) -> :class:`AttitudeSample` (ENU/FLU).

    :raises ValueError: a quaternion that is not a rotation, or non-finite rates.
    """
    q_wxyz = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float)
    r_ned_frd = frames.rotation_from_quaternion_xyzw(frames.quaternion_xyzw_from_wxyz(q_wxyz))
    omega_frd = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float)
    if not np.all(np.isfinite(omega_frd)):
        raise ValueError(f'ATTITUDE_QUATERNION rates {omega_frd.tolist()} are not finite')
    return AttitudeSample(time_boot_ms=int(msg.time_boot_ms),
                          rotation_enu_flu=frames.rotation_ned_frd_to_enu_flu(r_ned_frd),
                          omega_flu_radps=frames.vector_frd_to_flu(omega_frd))


class StatustextAssembler:
    """Joins STATUSTEXT chunks: a text with a non-zero ``id`` ends at a chunk shorter than 50."""

    def __init__(self) -> None:
        self._chunks: dict[int, dict[int, str]] = {}

    def add(self, msg: Any) -> str | None:
        """The complete text when ``msg`` completes one, else None (a chunk was stored)."""
        text = msg.text
        if isinstance(text, (bytes, bytearray)):
            text = bytes(text).split(b'\0', 1)[0].decode('utf-8', 'replace')
        text = str(text)
        text_id = int(getattr(msg, 'id', 0))
        if text_id == 0:
            return text
        chunks = self._chunks.pop(text_id, {})
        chunks[int(getattr(msg, 'chunk_seq', 0))] = text
        if len(text) == px4.STATUSTEXT_MAX_CHARS:
            self._chunks[text_id] = chunks
            while len(self._chunks) > STATUSTEXT_PENDING:
                self._chunks.pop(next(iter(self._chunks)))
            return None
        return ''.join(chunks[seq] for seq in sorted(chunks))


class TimesyncEstimator:
    """Offset local - autopilot [ns] from TIMESYNC exchanges (symmetric path delay).

    :meth:`request` gives the ``ts1`` of a new request; :meth:`answer` takes an answer's
    ``(tc1, ts1)`` and returns the round trip [ns] of an accepted sample, else None (not one
    of ours, or a round trip longer than ``max_rtt_s``).
    """

    def __init__(self, max_rtt_s: float) -> None:
        self.max_rtt_s = max_rtt_s
        self._outstanding: deque[int] = deque(maxlen=TIMESYNC_OUTSTANDING)
        self.offset_ns: int | None = None

    def request(self, now_s: float) -> int:
        """The ``ts1`` [ns] of a request sent at ``now_s``, remembered for its answer."""
        ts1 = int(now_s * 1e9)
        self._outstanding.append(ts1)
        return ts1

    def is_ours(self, ts1: int) -> bool:
        """Whether ``ts1`` echoes one of the outstanding requests."""
        return ts1 in self._outstanding

    def answer(self, tc1: int, ts1: int, now_s: float) -> int | None:
        """Fold an answer to request ``ts1`` into the offset; its round trip [ns] or None."""
        if ts1 not in self._outstanding:
            return None
        self._outstanding.remove(ts1)
        now_ns = int(now_s * 1e9)
        rtt_ns = now_ns - ts1
        if rtt_ns < 0 or rtt_ns > self.max_rtt_s * 1e9:
            return None
        sample = px4.timesync_offset_ns(ts1, tc1, now_ns)
        previous = self.offset_ns
        self.offset_ns = (sample if previous is None else
                          int(round(previous + TIMESYNC_FILTER_GAIN * (sample - previous))))
        return rtt_ns
