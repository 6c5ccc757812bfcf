"""What the serial device drivers share: the port, and reconnection with a bounded backoff."""

from __future__ import annotations

import math
from dataclasses import dataclass

from tethered_uav_ros.core.specs import NON_EMPTY, check_fields, param, require


@dataclass(frozen=True)
class DeviceLinkConfig:
    """The device port of a driver and its reconnection backoff (:class:`ReconnectBackoff`).

    Attributes:
        port_url: serial device or pyserial URL (``socket://127.0.0.1:PORT`` for the
            emulators).
        reconnect_min_s, reconnect_max_s: first and longest delay between attempts [s].
    """

    port_url: str = param('/dev/ttyACM0', description="serial device or pyserial URL, e.g. "
                          "'/dev/ttyACM0' or 'socket://127.0.0.1:PORT'", unit='url',
                          rules=(NON_EMPTY,))
    reconnect_min_s: float = param(0.2, description='first delay before reopening a failed '
                                   'port', unit='s', min=0.01, max=60.0)
    reconnect_max_s: float = param(5.0, description='longest delay between reconnection '
                                   'attempts', unit='s', min=0.01, max=600.0)

    def __post_init__(self) -> None:
        check_fields(self)
        require(self.reconnect_max_s >= self.reconnect_min_s, 'reconnect_max_s',
                self.reconnect_max_s, f'must be >= reconnect_min_s ({self.reconnect_min_s!r})')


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
