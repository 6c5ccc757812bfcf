"""Sample-to-command latency without ROS: which sensor sample a command answers, and when.

:class:`SampleLatency` is the bookkeeping of the MAVLink bridge's IMU-to-setpoint latency
(``docs/mavlink.md``, "IMU-to-setpoint latency"): the bridge records the stamp it gives each
HIGHRES_IMU together with the time it received the packet (:meth:`SampleLatency.received`);
the stamp travels through ``imu/data``, the estimate and the command headers; when the command that
carries it is sent as SET_ATTITUDE_TARGET, :meth:`SampleLatency.sent` finds the sample by
that stamp and measures send time minus receive time, both on the bridge's own clock.

Matching (the kinds are counted apart, so a broken stamp chain shows at once):

- ``exact``: a sample with the command's stamp, to within ``tolerance_ns``. The estimator and
  the controller copy the stamp unchanged; the tolerance absorbs what a stamp loses when a
  node rebuilds it from float seconds (float64 seconds of
  the system clock, ~1.8e9 s, have a resolution of 2.4e-7 s: two round trips lose at most
  ~0.3 us); it is half the shortest spacing of two samples (the bridge keeps stamps at least
  1 us apart), and the nearest sample wins.
- ``preceding``: no sample has the stamp, and the newest sample stamped before it (at most
  ``preceding_s`` before) was received before the command was sent. A producer that stamps
  a command later than its IMU sample (an estimate predicted to a newer encoder time) still
  computed it from the newest IMU sample it had, which is this one, unless a later IMU
  sample was received by the bridge but not yet by the estimator (then the latency is
  under-estimated by at most one IMU period). Counted apart so a broken chain shows: the
  nodes copy the IMU stamp, and a flight gives ``exact`` matches only.
- ``repeated``: the sample was already answered (a controller hold re-sends the last
  estimate's stamp); not measured again.
- ``unmatched``: none of these (an unstamped command, a stamp from another clock, a sample
  older than the horizon).
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

__all__ = ['LatencyStats', 'SampleLatency', 'percentile_stats']

#: Match kinds of :meth:`SampleLatency.sent`.
EXACT, PRECEDING, REPEATED, UNMATCHED = 'exact', 'preceding', 'repeated', 'unmatched'


@dataclass(frozen=True)
class LatencyStats:
    """Percentiles of latencies [s] (NaN when there are none)."""

    n: int
    p50_s: float
    p90_s: float
    p99_s: float
    max_s: float


def percentile_stats(latencies_s: list[float] | tuple[float, ...]) -> LatencyStats:
    """p50 / p90 / p99 / max of ``latencies_s`` (nearest-rank percentiles, no interpolation).

    Nearest rank: ``p`` is the smallest value with at least ``p`` % of the values at or below
    it, so every reported figure is a latency that occurred.
    """
    values = sorted(latencies_s)
    n = len(values)
    if n == 0:
        return LatencyStats(0, math.nan, math.nan, math.nan, math.nan)

    def rank(p: float) -> float:
        return values[max(0, math.ceil(p / 100.0 * n) - 1)]

    return LatencyStats(n, rank(50.0), rank(90.0), rank(99.0), values[-1])


class SampleLatency:
    """Receipt of stamped samples, sending of the commands computed from them (module doc).

    Args:
        horizon_s: samples stamped more than this before the newest one are forgotten [s].
        tolerance_ns: largest stamp difference of an ``exact`` match [ns].
        preceding_s: longest time from a sample's stamp to a later command stamp that still
            makes a ``preceding`` match [s] (an encoder sample newer than the IMU sample is
            a few milliseconds newer).
        window: number of latest latencies :meth:`stats` summarises.
    """

    def __init__(self, horizon_s: float = 2.0, tolerance_ns: int = 500,
                 preceding_s: float = 0.05, window: int = 1000) -> None:
        if not (math.isfinite(horizon_s) and horizon_s > 0.0):
            raise ValueError(f'horizon_s={horizon_s!r}: must be finite and > 0')
        if tolerance_ns < 0:
            raise ValueError(f'tolerance_ns={tolerance_ns!r}: must be >= 0')
        if not (math.isfinite(preceding_s) and 0.0 <= preceding_s <= horizon_s):
            raise ValueError(f'preceding_s={preceding_s!r}: must be in [0, horizon_s]')
        if window < 1:
            raise ValueError(f'window={window!r}: must be >= 1')
        self._horizon_ns = int(horizon_s * 1e9)
        self._tolerance_ns = int(tolerance_ns)
        self._preceding_ns = int(preceding_s * 1e9)
        # Strictly increasing stamps [ns], their receive times [s] (None once answered).
        self._stamps: list[int] = []
        self._received: list[float | None] = []
        self._recent: deque[float] = deque(maxlen=window)
        # (sample stamp [ns], latency [s]) since the last drain().
        self._pending: list[tuple[int, float]] = []
        self.counts = {EXACT: 0, PRECEDING: 0, REPEATED: 0, UNMATCHED: 0}
        self.out_of_order = 0

    @property
    def measured(self) -> int:
        """Latencies measured so far (exact and preceding matches)."""
        return self.counts[EXACT] + self.counts[PRECEDING]

    def received(self, stamp_ns: int, receive_s: float) -> None:
        """Record a sample stamped ``stamp_ns`` [ns] received at ``receive_s`` [s].

        A stamp not after the newest one is counted (``out_of_order``) and ignored.
        """
        if self._stamps and stamp_ns <= self._stamps[-1]:
            self.out_of_order += 1
            return
        self._stamps.append(int(stamp_ns))
        self._received.append(float(receive_s))
        cutoff = self._stamps[-1] - self._horizon_ns
        if self._stamps[0] < cutoff:
            keep = bisect.bisect_left(self._stamps, cutoff)
            del self._stamps[:keep]
            del self._received[:keep]

    def sent(self, stamp_ns: int, send_s: float) -> tuple[str, float | None]:
        """A command stamped ``stamp_ns`` [ns] was sent at ``send_s`` [s].

        Returns the match kind and the latency [s] (None unless exact or preceding).
        """
        index, kind = self._find(int(stamp_ns))
        if kind == UNMATCHED:
            self.counts[UNMATCHED] += 1
            return UNMATCHED, None
        receive_s = self._received[index]
        if receive_s is None:
            self.counts[REPEATED] += 1
            return REPEATED, None
        if kind == PRECEDING and receive_s > send_s:
            self.counts[UNMATCHED] += 1
            return UNMATCHED, None
        self._received[index] = None
        latency_s = send_s - receive_s
        self.counts[kind] += 1
        self._recent.append(latency_s)
        self._pending.append((self._stamps[index], latency_s))
        return kind, latency_s

    def _find(self, stamp_ns: int) -> tuple[int, str]:
        stamps = self._stamps
        i = bisect.bisect_left(stamps, stamp_ns)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(stamps) and abs(stamps[j] - stamp_ns) <= self._tolerance_ns:
                if best is None or abs(stamps[j] - stamp_ns) < abs(stamps[best] - stamp_ns):
                    best = j
        if best is not None:
            return best, EXACT
        if i > 0 and stamp_ns - stamps[i - 1] <= self._preceding_ns:
            return i - 1, PRECEDING
        return -1, UNMATCHED

    def stats(self) -> LatencyStats:
        """Percentiles of the latest ``window`` latencies."""
        return percentile_stats(tuple(self._recent))

    def drain(self) -> list[tuple[int, float]]:
        """The ``(sample stamp [ns], latency [s])`` measured since the last call."""
        pending, self._pending = self._pending, []
        return pending
