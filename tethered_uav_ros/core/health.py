"""Health of input streams without ROS: rates, staleness and plausible timestamps.

- :class:`RateMeter`: messages per second over a sliding window.
- :class:`Staleness`: the age of the last message against a timeout.
- :class:`StampGate`: a message stamp implausibly far from its receive time (in the future
  or in the past, :class:`StampLimits`) is rejected and counted. The gate keeps no state of
  the stamps it accepts, so one bad stamp never affects the next sample: a sensor stamped
  one hour ahead once is rejected, and the next normal sample passes.
- :class:`LogThrottle`: whether a repeated log line is due (at most once per period), checked
  before the logger is called: a throttled rclpy log call costs ~0.5 ms of CPU even when it
  prints nothing (it looks up its call site first), which a per-message path cannot afford.

Every node that receives stamped data checks it with a :class:`StampGate` (through
``tethered_uav_ros.ros.messages.StampCheck``) before it reaches a core that orders samples by
their stamps.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

from tethered_uav_ros.core.specs import check_fields, param

#: Diagnostic levels (``diagnostic_msgs/DiagnosticStatus``): OK, WARN, ERROR, STALE.
OK, WARN, ERROR, STALE = 0, 1, 2, 3


class RateMeter:
    """Messages per second over a sliding window of ``window_s`` (monotonic time)."""

    def __init__(self, window_s: float = 2.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(window_s) and window_s > 0.0):
            raise ValueError(f'window_s={window_s!r}: must be finite and > 0')
        self._window_s = window_s
        self._clock = clock
        self._times: deque[float] = deque()
        self.count = 0

    def tick(self, now_s: float | None = None) -> None:
        """Record one message."""
        self._times.append(self._clock() if now_s is None else now_s)
        self.count += 1

    def rate_hz(self, now_s: float | None = None) -> float:
        """Messages in the last window divided by the window [Hz]."""
        now = self._clock() if now_s is None else now_s
        while self._times and self._times[0] <= now - self._window_s:
            self._times.popleft()
        return len(self._times) / self._window_s


class LogThrottle:
    """At most one log line per ``period_s`` (monotonic time): ``if throttle.due(): log(...)``.

    rclpy's ``throttle_duration_sec`` decides after the logger has found its caller (the
    ``inspect`` module, ~0.5 ms of CPU per call measured on the 2-core machine), so a
    rejected sample at the IMU rate spent more on its suppressed warning than the sample's
    whole processing; this check costs a clock read. The first call is due.
    """

    def __init__(self, period_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f'period_s={period_s!r}: must be finite and > 0')
        self.period_s = period_s
        self._clock = clock
        self._last = -math.inf
        #: Calls that were not due since the last due one (the lines not printed).
        self.suppressed = 0

    def due(self) -> bool:
        """Whether a line is due now (then the period starts again)."""
        now = self._clock()
        if now - self._last < self.period_s:
            self.suppressed += 1
            return False
        self._last = now
        self.suppressed = 0
        return True


class Staleness:
    """Age of the last message against ``timeout_s``: STALE when older or never received.

    ``timeout_s`` may be changed at run time (a tuned stale timeout).
    """

    def __init__(self, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not (math.isfinite(timeout_s) and timeout_s > 0.0):
            raise ValueError(f'timeout_s={timeout_s!r}: must be finite and > 0')
        self.timeout_s = timeout_s
        self._clock = clock
        self._last_s: float | None = None

    def mark(self, now_s: float | None = None) -> None:
        """Record the arrival of a message."""
        self._last_s = self._clock() if now_s is None else now_s

    def age_s(self, now_s: float | None = None) -> float:
        """Seconds since the last message (``inf`` if none yet)."""
        if self._last_s is None:
            return math.inf
        return (self._clock() if now_s is None else now_s) - self._last_s

    def level(self, now_s: float | None = None) -> int:
        """``STALE`` when the age exceeds the timeout, else ``OK``."""
        return STALE if self.age_s(now_s) > self.timeout_s else OK


@dataclass(frozen=True)
class StampLimits:
    """How far a message stamp may lie from the time the node received it.

    Attributes:
        max_future_s: a stamp later than the receive time by more than this is rejected
            [s] (a sample cannot be taken after it arrived; the slack covers clock offsets
            between machines).
        max_age_s: a stamp earlier than the receive time by more than this is rejected [s]
            (transport and queueing latency are milliseconds; a stamp seconds old is from
            another clock or a stuck source).
    """

    max_future_s: float = param(0.5, description='a message stamped later than its receive '
                                'time by more than this is rejected and counted', unit='s',
                                above=0.0, max=1e9, tunable=True,
                                name='stamp_limits.max_future_s')
    max_age_s: float = param(2.0, description='a message stamped earlier than its receive '
                             'time by more than this is rejected and counted', unit='s',
                             above=0.0, max=1e9, tunable=True, name='stamp_limits.max_age_s')

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class DiagnosticsSettings:
    """How often a node reports on ``/diagnostics``."""

    diagnostics_period_s: float = param(1.0, description='period of the /diagnostics status',
                                        unit='s', min=0.01, max=60.0)

    def __post_init__(self) -> None:
        check_fields(self)


class StampGate:
    """Rejects stamps implausibly far from the receive time (see :class:`StampLimits`).

    Stateless between samples (only counters), so a bad stamp is never remembered.
    ``allow_unstamped``: a zero stamp means "not stamped" and passes (counted apart): for
    commands, whose age the receiver measures from their arrival anyway.
    """

    def __init__(self, limits: StampLimits, allow_unstamped: bool = False) -> None:
        self.limits = limits
        self.allow_unstamped = allow_unstamped
        self.future = 0
        self.past = 0
        self.unstamped = 0

    def check(self, stamp_s: float, receive_s: float) -> str | None:
        """None when ``stamp_s`` is plausible at ``receive_s`` [s, one clock], else the reason.

        The reason names the offset and the limit; the matching counter is incremented.
        """
        if stamp_s == 0.0 and self.allow_unstamped:
            self.unstamped += 1
            return None
        offset_s = stamp_s - receive_s
        if not math.isfinite(offset_s):
            self.past += 1
            return f'stamp {stamp_s!r} s is not a time'
        if offset_s > self.limits.max_future_s:
            self.future += 1
            return (f'stamp {offset_s:.6g} s after its receive time (limit '
                    f'stamp_limits.max_future_s = {self.limits.max_future_s:g} s)')
        if -offset_s > self.limits.max_age_s:
            self.past += 1
            return (f'stamp {-offset_s:.6g} s before its receive time (limit '
                    f'stamp_limits.max_age_s = {self.limits.max_age_s:g} s)')
        return None

    @property
    def rejected(self) -> int:
        """Stamps rejected so far (future and past)."""
        return self.future + self.past

    def counts(self) -> dict[str, int]:
        """The counters for ``/diagnostics``."""
        values = {'stamps_in_future': self.future, 'stamps_too_old': self.past}
        if self.allow_unstamped:
            values['unstamped'] = self.unstamped
        return values
