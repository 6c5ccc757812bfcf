"""Offline analysis of a flight bag: tracking, estimation, latency and rate statistics + plots.

usage: ``python -m tethered_uav_ros.tools.analyze_bag BAG_DIR [--out DIR] [--config YAML]``

Reads a rosbag2 bag (MCAP or SQLite, as written by the ``recorder`` node) with ``rosbags``
(``Reader`` + the ``Stores.ROS2_JAZZY`` typestore) and computes, for whatever subset of the
project's topics the bag holds (a missing topic skips its metrics and says so):

- the real-time path, first: the IMU-to-setpoint latency the MAVLink bridge measured
  (``mavlink/latency``: HIGHRES_IMU received -> the SET_ATTITUDE_TARGET computed from that
  sample sent, p50 / p90 / p99 / max, in flight and over the whole bag, with the bridge's
  match counts), the in-flight rates of the IMU (``imu/data``), the estimate
  (``tether/state``), the command (``cmd/body_rate_thrust``) and the setpoints sent (the
  bridge's ``setpoints_sent`` on ``/diagnostics``), and the CPU share of every process in
  flight (the ``<node>: process`` statuses on ``/diagnostics``: CPU seconds per process id,
  so composed nodes count once);
- tracking: RMS and max of ``actual - reference`` for each tether output (``link_length``
  [m], ``elevation``, ``azimuth`` [rad]) and for the link force ``f_L`` [N], with the reference
  from ``controller/reference`` and the actual from ``sim/truth/tether_state`` when present,
  else from ``tether/state`` (the estimate); the link force is the ``effort`` of
  ``link_length`` (docs/interfaces.md);
- estimation: ``tether/state - sim/truth/tether_state`` (position, velocity, ``f_L``) and the
  attitude error angle ``2 acos |<q_est, q_true>|`` [rad] of ``vehicle/odom`` against
  ``sim/truth/vehicle_odom``;
- command latency: the recorder's receive time of ``cmd/body_rate_thrust`` minus its
  ``header.stamp`` (the time of the estimate it was computed from), and end to end: the bag
  time of a command minus the bag time of the ``tether/state`` with the same stamp;
- message rates per topic: mean over the recording and the minimum over consecutive 1 s
  windows (a drop-out shows in the minimum, not in the mean).

Signals are aligned on their ``header.stamp`` (every node and the simulator stamp with the
same clock); the quantity compared against another is linearly interpolated onto the other's
sample times inside the common time span. Latencies and rates use the bag (receive) times.

Writes ``summary.json``, ``summary.md`` and PNG plots (Matplotlib, Agg back end) into
``--out`` (default ``BAG_DIR/report``) and prints a short summary. ``--config`` (a params
file of ``config/``) adds the link force bounds ``link.force_min`` / ``link.force_max`` of its
``/**`` block to the link force plot, its link type and bounds colour the replay's link, and
the ``markers.*`` of its ``sim`` block size the replay's scene and set its colour thresholds
as they do for ``sim/truth/markers``.

The 3D replay (:mod:`tethered_uav_ros.viz.replay`, ``docs/visualization.md``; ``--no-replay``
skips it): ``replay.mp4`` (else a GIF or a PNG strip) of truth and estimate side by side and
key-frame PNGs (take-off or release, peak link load, touchdown or the end of the flight),
linked first in ``summary.md``. ``--progress`` (default ``auto``: a bar on a terminal) shows
the reading and the rendering (``tools/progress.py``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from tethered_uav_ros.core.params import LinkParams
from tethered_uav_ros.tools.progress import STYLES, Progress

#: Tether outputs of ``tether/state`` / ``controller/reference`` (names of the brief).
OUTPUT_NAMES = ('link_length', 'elevation', 'azimuth')
OUTPUT_UNITS = {'link_length': 'm', 'elevation': 'rad', 'azimuth': 'rad', 'link_force': 'N'}
LATENCY_PERCENTILES = (50.0, 90.0, 99.0)
RATE_WINDOW_S = 1.0
#: Relative topic names the analysis uses; the bag stores them resolved (``/ns/...``).
TOPICS = {
    'reference': 'controller/reference',
    'error': 'controller/error',
    'estimate': 'tether/state',
    'truth': 'sim/truth/tether_state',
    'odom': 'vehicle/odom',
    'truth_odom': 'sim/truth/vehicle_odom',
    'cmd': 'cmd/body_rate_thrust',
    'armed': 'mavlink/armed',
    'latency': 'mavlink/latency',
    'imu': 'imu/data',
    'diagnostics': '/diagnostics',
}


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

@dataclass
class TopicData:
    """One topic's samples: bag (receive) times [ns], header stamps [ns] and extracted fields.

    ``fields`` maps a field key (``'position.link_length'``, ``'quat_wxyz'``, ...) to an array
    with one row per sample; samples lacking a field (a JointState without that name) hold
    NaN there.
    """

    name: str
    msgtype: str
    bag_ns: list[int] = field(default_factory=list)
    stamp_ns: list[int] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)

    def times_s(self) -> np.ndarray:
        """Header stamps [s] (bag times for samples without a stamp)."""
        return np.array([(s if s > 0 else b) * 1e-9 for s, b in zip(self.stamp_ns, self.bag_ns)])

    def values(self, key: str) -> np.ndarray:
        """The column ``key`` (NaN where a sample lacks it)."""
        first = next((row[key] for row in self.rows if key in row), None)
        if first is None:
            return np.full(len(self.rows), np.nan)
        fill = np.full(np.shape(first), np.nan)
        return np.array([row.get(key, fill) for row in self.rows], dtype=float)

    def has(self, key: str) -> bool:
        """Whether any sample carries ``key``."""
        return any(key in row for row in self.rows)


def _stamp_ns(msg: Any) -> int:
    header = getattr(msg, 'header', None)
    if header is None:
        return 0
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _extract(msgtype: str, msg: Any) -> dict[str, Any]:
    """The fields the analysis uses, by message type (nothing for other types)."""
    row: dict[str, Any] = {}
    if msgtype == 'sensor_msgs/msg/JointState':
        for array_name in ('position', 'velocity', 'effort'):
            values = getattr(msg, array_name)
            if len(values) == len(msg.name):
                for name, value in zip(msg.name, values):
                    row[f'{array_name}.{name}'] = float(value)
    elif msgtype == 'nav_msgs/msg/Odometry':
        q = msg.pose.pose.orientation
        p = msg.pose.pose.position
        row['quat_wxyz'] = np.array([q.w, q.x, q.y, q.z], dtype=float)
        row['position'] = np.array([p.x, p.y, p.z], dtype=float)
    elif msgtype == 'std_msgs/msg/Bool':
        row['data'] = float(msg.data)
    elif msgtype == 'std_msgs/msg/String':
        row['text'] = str(msg.data)
    elif msgtype == 'geometry_msgs/msg/WrenchStamped':
        f, tau = msg.wrench.force, msg.wrench.torque
        row['force'] = np.array([f.x, f.y, f.z], dtype=float)
        row['torque'] = np.array([tau.x, tau.y, tau.z], dtype=float)
    elif msgtype == 'std_msgs/msg/Float64MultiArray':
        row['array'] = np.asarray(msg.data, dtype=float)
    elif msgtype == 'diagnostic_msgs/msg/DiagnosticArray':
        row['status'] = {status.name: {kv.key: kv.value for kv in status.values}
                         for status in msg.status}
    return row


#: Message types whose fields the analysis reads; others are only counted (rates), which
#: keeps large bags fast (the IMU, the diagnostics and the markers are not deserialized).
DESERIALIZED_TYPES = ('sensor_msgs/msg/JointState', 'nav_msgs/msg/Odometry',
                      'geometry_msgs/msg/TwistStamped', 'geometry_msgs/msg/WrenchStamped',
                      'std_msgs/msg/Bool', 'std_msgs/msg/String',
                      'std_msgs/msg/Float64MultiArray', 'diagnostic_msgs/msg/DiagnosticArray')


def read_bag(bag_dir: Path, progress_style: str = 'auto') -> dict[str, TopicData]:
    """Every topic of the bag, keyed by its stored (resolved) name.

    ``progress_style``: :class:`~tethered_uav_ros.tools.progress.Progress` style of the
    message count while reading.
    """
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    topics: dict[str, TopicData] = {}
    with Reader(bag_dir) as reader, Progress(reader.message_count, 'analyze_bag: reading',
                                             unit='messages', style=progress_style) as progress:
        for connection in reader.connections:
            topics.setdefault(connection.topic, TopicData(connection.topic, connection.msgtype))
        for count, (connection, bag_ns, raw) in enumerate(reader.messages(), start=1):
            data = topics[connection.topic]
            data.bag_ns.append(int(bag_ns))
            if connection.msgtype in DESERIALIZED_TYPES:
                msg = typestore.deserialize_cdr(raw, connection.msgtype)
                data.stamp_ns.append(_stamp_ns(msg))
                data.rows.append(_extract(connection.msgtype, msg))
            else:
                data.stamp_ns.append(0)
                data.rows.append({})
            if count % 1000 == 0:
                progress.update(count)
        progress.update(reader.message_count)
    return topics


def find_topic(topics: Mapping[str, TopicData], relative: str) -> TopicData | None:
    """The bag topic whose resolved name is ``relative`` in some namespace (shortest wins)."""
    matches = [name for name in topics
               if name == relative or name == '/' + relative or name.endswith('/' + relative)]
    if not matches:
        return None
    return topics[min(matches, key=len)]


# --------------------------------------------------------------------------------------------
# Statistics (pure numpy; the test checks them against known values)
# --------------------------------------------------------------------------------------------

def error_stats(error: np.ndarray) -> dict[str, float]:
    """RMS, max |.| and mean of the finite entries of ``error`` (``n`` = their count)."""
    finite = error[np.isfinite(error)]
    if finite.size == 0:
        return {'n': 0, 'rms': math.nan, 'max_abs': math.nan, 'mean': math.nan}
    return {'n': int(finite.size), 'rms': float(np.sqrt(np.mean(finite ** 2))),
            'max_abs': float(np.max(np.abs(finite))), 'mean': float(np.mean(finite))}


def interpolate_onto(t_target: np.ndarray, t_source: np.ndarray,
                     values: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values(t_source)`` at ``t_target``; NaN outside its span."""
    out = np.full(t_target.shape, np.nan)
    ok = np.isfinite(values)
    if np.count_nonzero(ok) < 2:
        return out
    ts, vs = t_source[ok], values[ok]
    order = np.argsort(ts, kind='stable')
    ts, vs = ts[order], vs[order]
    inside = (t_target >= ts[0]) & (t_target <= ts[-1])
    out[inside] = np.interp(t_target[inside], ts, vs)
    return out


def difference_at(t_eval: np.ndarray, t_x: np.ndarray, x: np.ndarray, t_y: np.ndarray,
                  y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x - y`` at ``t_eval``, both interpolated there: ``(t_eval, difference)``.

    Evaluated at the sparser signal's own samples (where its interpolation is exact), the
    only interpolation error is that of the denser signal.
    """
    return t_eval, interpolate_onto(t_eval, t_x, x) - interpolate_onto(t_eval, t_y, y)


def quaternion_error_angle(q_wxyz: np.ndarray, q_ref_wxyz: np.ndarray) -> np.ndarray:
    """Rotation angle [rad] between unit quaternions row by row: ``2 acos |<q, q_ref>|``."""
    q = q_wxyz / np.linalg.norm(q_wxyz, axis=1, keepdims=True)
    r = q_ref_wxyz / np.linalg.norm(q_ref_wxyz, axis=1, keepdims=True)
    dot = np.clip(np.abs(np.sum(q * r, axis=1)), 0.0, 1.0)
    return 2.0 * np.arccos(dot)


def interpolate_quaternions(t_target: np.ndarray, t_source: np.ndarray,
                            q_wxyz: np.ndarray) -> np.ndarray:
    """Normalised linear interpolation (nlerp) of quaternions, sign-aligned to be continuous.

    Accurate to second order in the rotation between samples, far below the estimation
    errors of interest for 100 Hz odometry.
    """
    q = np.array(q_wxyz, dtype=float)
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0.0:
            q[i] = -q[i]
    out = np.column_stack([interpolate_onto(t_target, t_source, q[:, k]) for k in range(4)])
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def latency_stats(latency_s: np.ndarray) -> dict[str, float]:
    """Percentiles, mean and max of latencies, reported in milliseconds."""
    if latency_s.size == 0:
        return {'n': 0}
    ms = latency_s * 1e3
    stats: dict[str, float] = {'n': int(ms.size), 'mean_ms': float(np.mean(ms)),
                               'max_ms': float(np.max(ms)), 'min_ms': float(np.min(ms))}
    for p in LATENCY_PERCENTILES:
        stats[f'p{p:g}_ms'] = float(np.percentile(ms, p))
    return stats


def rate_stats(bag_ns: Sequence[int], window_s: float = RATE_WINDOW_S) -> dict[str, float]:
    """Mean rate ``(n - 1) / span`` [Hz] and the minimum count over whole windows [Hz].

    Windows are half-open ``[t0 + k w, t0 + (k + 1) w)`` from the first message; only
    windows that end before the last message count (a partial window would read low).
    """
    t = np.sort(np.asarray(bag_ns, dtype=np.int64))
    stats: dict[str, float] = {'count': int(t.size)}
    if t.size < 2 or t[-1] == t[0]:
        return stats
    span_s = (t[-1] - t[0]) * 1e-9
    stats['mean_hz'] = float((t.size - 1) / span_s)
    window_ns = int(round(window_s * 1e9))
    n_windows = int((t[-1] - t[0]) // window_ns)
    if n_windows >= 1:
        edges = t[0] + window_ns * np.arange(n_windows + 1, dtype=np.int64)
        counts = np.diff(np.searchsorted(t, edges, side='left'))
        stats['min_window_hz'] = float(np.min(counts) / window_s)
    return stats


# --------------------------------------------------------------------------------------------
# Analysis
# --------------------------------------------------------------------------------------------

@dataclass
class Analysis:
    """The results: ``summary`` (JSON-ready), time series for the plots, and notes."""

    summary: dict[str, Any] = field(default_factory=dict)
    series: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def skip(self, what: str, missing: Iterable[str]) -> None:
        self.notes.append(f'{what}: skipped, bag lacks {", ".join(missing)}')


def _joint(data: TopicData, array_name: str, name: str) -> tuple[np.ndarray, np.ndarray] | None:
    key = f'{array_name}.{name}'
    if not data.has(key):
        return None
    return data.times_s(), data.values(key)


def _tracking(topics: Mapping[str, TopicData], result: Analysis) -> None:
    reference = find_topic(topics, TOPICS['reference'])
    truth = find_topic(topics, TOPICS['truth'])
    actual = truth or find_topic(topics, TOPICS['estimate'])
    if reference is None or actual is None:
        result.skip('tracking', [t for t, d in ((TOPICS['reference'], reference),
                                                (f"{TOPICS['truth']} or {TOPICS['estimate']}",
                                                 actual)) if d is None])
        return
    section: dict[str, Any] = {'actual_topic': actual.name, 'reference_topic': reference.name}
    series = result.series.setdefault('tracking', {})
    pairs = [(name, ('position', name)) for name in OUTPUT_NAMES]
    pairs.append(('link_force', ('effort', 'link_length')))
    for name, (array_name, actual_name) in pairs:
        ref = _joint(reference, 'position', name)
        act = _joint(actual, array_name, actual_name)
        if ref is None or act is None:
            result.notes.append(f'tracking of {name}: skipped, not in both {reference.name} and '
                                f'{actual.name}')
            continue
        # At the reference's samples: the controller publishes it at its own (lower) rate.
        t, err = difference_at(ref[0], *act, *ref)
        section[name] = error_stats(err)
        series[f'{name} reference'] = ref
        series[f'{name} actual'] = act
        series[f'{name} error'] = (t, err)
    result.summary['tracking'] = section


def flight_window(topics: Mapping[str, TopicData]) -> tuple[float, float] | None:
    """Times [s] while the controller flew: ``controller/reference`` after the arming.

    From the first reference at or after the first ``mavlink/armed`` true (any reference
    when the bag has no armed state) to the last reference. Outside it the estimator still
    runs (on a held vehicle before arming, on a falling one after the disarm at the end of a
    mission) and the controller may pause (a pre-arm hold), so errors and rates there say
    nothing about the flight.
    """
    reference = find_topic(topics, TOPICS['reference'])
    if reference is None or len(reference.rows) < 2:
        return None
    t = reference.times_s()
    armed = find_topic(topics, TOPICS['armed'])
    if armed is not None and armed.has('data'):
        armed_at = armed.times_s()[armed.values('data') > 0.5]
        if armed_at.size:
            t = t[t >= armed_at.min()]
            if t.size < 2:
                return None
    return float(t.min()), float(t.max())


def _windowed_stats(t: np.ndarray, err: np.ndarray,
                    window: tuple[float, float] | None) -> dict[str, float]:
    if window is not None:
        inside = (t >= window[0]) & (t <= window[1])
        t, err = t[inside], err[inside]
    return error_stats(err)


def _estimation(topics: Mapping[str, TopicData], result: Analysis) -> None:
    estimate = find_topic(topics, TOPICS['estimate'])
    truth = find_topic(topics, TOPICS['truth'])
    section: dict[str, Any] = {}
    window = flight_window(topics)
    if window is None:
        result.notes.append('estimation: no controller/reference, statistics over the whole bag')
    else:
        section['window_s'] = [window[0], window[1]]
    series = result.series.setdefault('estimation', {})
    if estimate is None or truth is None:
        result.skip('tether state estimation', [t for t, d in ((TOPICS['estimate'], estimate),
                                                               (TOPICS['truth'], truth))
                                                if d is None])
    else:
        for array_name in ('position', 'velocity'):
            for name in OUTPUT_NAMES:
                est = _joint(estimate, array_name, name)
                tru = _joint(truth, array_name, name)
                if est is None or tru is None:
                    continue
                t, err = difference_at(est[0], *est, *tru)
                section[f'{array_name}.{name}'] = _windowed_stats(t, err, window)
                series[f'{array_name}.{name}'] = (t, err)
        est = _joint(estimate, 'effort', 'link_length')
        tru = _joint(truth, 'effort', 'link_length')
        if est is not None and tru is not None:
            t, err = difference_at(est[0], *est, *tru)
            section['link_force'] = _windowed_stats(t, err, window)
            series['link_force'] = (t, err)
    odom = find_topic(topics, TOPICS['odom'])
    truth_odom = find_topic(topics, TOPICS['truth_odom'])
    if odom is None or truth_odom is None or not odom.rows or len(truth_odom.rows) < 2:
        result.skip('attitude estimation', [t for t, d in ((TOPICS['odom'], odom),
                                                           (TOPICS['truth_odom'], truth_odom))
                                            if d is None or not d.rows] or ['enough samples'])
    else:
        t = odom.times_s()
        q_true = interpolate_quaternions(t, truth_odom.times_s(), truth_odom.values('quat_wxyz'))
        angle = quaternion_error_angle(odom.values('quat_wxyz'), q_true)
        section['attitude_angle'] = _windowed_stats(t, angle, window)
        series['attitude_angle'] = (t, angle)
    if section:
        result.summary['estimation'] = section


def _latency(topics: Mapping[str, TopicData], result: Analysis) -> None:
    cmd = find_topic(topics, TOPICS['cmd'])
    if cmd is None or not cmd.rows:
        result.skip('command latency', [TOPICS['cmd']])
        return
    bag = np.array(cmd.bag_ns, dtype=np.int64)
    stamp = np.array(cmd.stamp_ns, dtype=np.int64)
    section: dict[str, Any] = {'receive_minus_stamp': latency_stats((bag - stamp) * 1e-9)}
    estimate = find_topic(topics, TOPICS['estimate'])
    if estimate is None:
        result.skip('end-to-end latency', [TOPICS['estimate']])
    else:
        # First receipt of each estimate stamp; a command carries the stamp it was computed from.
        state_bag: dict[int, int] = {}
        for s, b in zip(estimate.stamp_ns, estimate.bag_ns):
            state_bag.setdefault(s, b)
        matched = [(b - state_bag[s]) * 1e-9 for s, b in zip(cmd.stamp_ns, cmd.bag_ns)
                   if s in state_bag]
        section['end_to_end'] = latency_stats(np.array(matched))
        section['end_to_end']['unmatched_commands'] = len(cmd.stamp_ns) - len(matched)
    result.summary['latency'] = section
    result.series['latency'] = {'receive_minus_stamp': (bag * 1e-9, (bag - stamp) * 1e-9)}


def _rates(topics: Mapping[str, TopicData], result: Analysis) -> None:
    result.summary['rates'] = {name: rate_stats(data.bag_ns)
                               for name, data in sorted(topics.items())}
    window = flight_window(topics)
    if window is None:
        return
    # The same statistics over the flight window (receive times; the window's bounds are
    # stamps, which lead them by the latency, negligible against 1 s rate windows).
    lo, hi = int(window[0] * 1e9), int(window[1] * 1e9)
    result.summary['flight_rates'] = {
        name: rate_stats([ns for ns in data.bag_ns if lo <= ns <= hi])
        for name, data in sorted(topics.items())}


def _diagnostic_values(topics: Mapping[str, TopicData], suffix: str
                       ) -> dict[str, list[tuple[float, dict[str, str]]]]:
    """Status name -> ``(stamp [s], key values)`` of every status named ``*suffix``."""
    diagnostics = find_topic(topics, TOPICS['diagnostics'])
    found: dict[str, list[tuple[float, dict[str, str]]]] = {}
    if diagnostics is None:
        return found
    for t_s, row in zip(diagnostics.times_s(), diagnostics.rows):
        for name, values in row.get('status', {}).items():
            if name.endswith(suffix):
                found.setdefault(name, []).append((float(t_s), values))
    return found


def _in_window(t_s: float, window: tuple[float, float] | None) -> bool:
    return window is None or window[0] <= t_s <= window[1]


def _counter_rate(samples: Sequence[tuple[float, float]]) -> float:
    """Rate [1/s] of a counter sampled as ``(time [s], value)`` (NaN with < 2 samples)."""
    if len(samples) < 2 or samples[-1][0] <= samples[0][0]:
        return math.nan
    return (samples[-1][1] - samples[0][1]) / (samples[-1][0] - samples[0][0])


def process_cpu(topics: Mapping[str, TopicData], window: tuple[float, float] | None
                ) -> dict[str, dict[str, Any]]:
    """CPU share [% of one core] of each process in ``window``, from the process statuses.

    Keyed by the names of the nodes in the process (``a+b+c`` for composed nodes).
    """
    by_pid: dict[str, dict[str, Any]] = {}
    for name, samples in _diagnostic_values(topics, ': process').items():
        node = name[:-len(': process')]
        for t_s, values in samples:
            if 'pid' not in values or 'cpu_s' not in values or not _in_window(t_s, window):
                continue
            entry = by_pid.setdefault(values['pid'], {'nodes': set(), 'samples': {}})
            entry['nodes'].add(node)
            # Composed nodes report the same process: one sample per report time suffices.
            entry['samples'][round(t_s, 3)] = float(values['cpu_s'])
    result = {}
    for pid, entry in by_pid.items():
        samples = sorted(entry['samples'].items())
        percent = 100.0 * _counter_rate(samples)
        result['+'.join(sorted(entry['nodes']))] = {'pid': int(pid), 'cpu_percent': percent,
                                                    'samples': len(samples)}
    return dict(sorted(result.items()))


def _realtime(topics: Mapping[str, TopicData], result: Analysis) -> None:
    """IMU-to-setpoint latency, in-flight rates of the fast path, CPU per process."""
    window = flight_window(topics)
    section: dict[str, Any] = {'in_flight': window is not None}
    latency = find_topic(topics, TOPICS['latency'])
    if latency is None or not latency.rows:
        result.skip('IMU-to-setpoint latency', [TOPICS['latency']])
    else:
        rows = np.concatenate([row['array'] for row in latency.rows if 'array' in row])
        stamps_s, lat_s = rows[0::2], rows[1::2]
        inside = np.ones(stamps_s.size, dtype=bool) if window is None else (
            (stamps_s >= window[0]) & (stamps_s <= window[1]))
        section['latency_imu_to_setpoint'] = latency_stats(lat_s[inside])
        section['latency_imu_to_setpoint_whole_bag'] = latency_stats(lat_s)
        result.series['realtime'] = {'latency': (stamps_s, lat_s)}
    bridge = _diagnostic_values(topics, 'mavlink_bridge: latency')
    if bridge:
        last = next(iter(bridge.values()))[-1][1]
        section['latency_matches'] = {key: int(last[key]) for key in (
            'matched_exact', 'matched_preceding', 'repeated', 'unmatched') if key in last}
    rates: dict[str, float] = {}
    lo, hi = (int(window[0] * 1e9), int(window[1] * 1e9)) if window else (0, 2**63 - 1)
    for label, key in (('imu', 'imu'), ('estimate', 'estimate'), ('command', 'cmd')):
        data = find_topic(topics, TOPICS[key])
        if data is not None:
            rates[label] = rate_stats([ns for ns in data.bag_ns if lo <= ns <= hi]).get(
                'mean_hz', math.nan)
    command = _diagnostic_values(topics, 'mavlink_bridge: command')
    if command:
        sent = [(t_s, float(v['setpoints_sent'])) for t_s, v in next(iter(command.values()))
                if 'setpoints_sent' in v and _in_window(t_s, window)]
        rates['setpoint'] = _counter_rate(sent)
        last = next(iter(command.values()))[-1][1]
        if 'stale_events' in last:
            section['stale_command_events'] = int(last['stale_events'])
    section['rates_hz'] = rates
    cpu = process_cpu(topics, window)
    if cpu:
        section['cpu_percent'] = {name: entry['cpu_percent'] for name, entry in cpu.items()}
        section['cpu_percent_total'] = float(sum(
            v for v in section['cpu_percent'].values() if math.isfinite(v)))
    else:
        result.skip('CPU per process', [f"{TOPICS['diagnostics']} (process statuses)"])
    result.summary['realtime'] = section


def analyze(topics: Mapping[str, TopicData]) -> Analysis:
    """All metrics of the bag's topics (those that cannot be computed are noted)."""
    result = Analysis()
    starts = [min(d.bag_ns) for d in topics.values() if d.bag_ns]
    ends = [max(d.bag_ns) for d in topics.values() if d.bag_ns]
    result.summary['bag'] = {'topics': len(topics),
                             'messages': sum(len(d.bag_ns) for d in topics.values()),
                             'duration_s': (max(ends) - min(starts)) * 1e-9 if starts else 0.0}
    _realtime(topics, result)
    _tracking(topics, result)
    _estimation(topics, result)
    _latency(topics, result)
    _rates(topics, result)
    result.summary['notes'] = result.notes
    return result


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------

def force_bounds(config_path: Path | None) -> tuple[float, float] | None:
    """``(link.force_min, link.force_max)`` [N] from a params file's ``/**`` block."""
    if config_path is None:
        return None
    from tethered_uav_ros.core.params import load_params_document

    document = load_params_document(config_path)
    link = document.get('/**', {}).get('ros__parameters', {}).get('link', {})
    if 'force_min' not in link or 'force_max' not in link:
        return None
    return float(link['force_min']), float(link['force_max'])


def _plot_group(path: Path, title: str, panels: Sequence[tuple[str, Sequence[tuple]]],
                hlines: Mapping[str, Sequence[float]] | None = None) -> None:
    """One PNG with a panel per ``(ylabel, [(label, t, y), ...])``; times start at zero."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    t0 = min((float(np.nanmin(t)) for _, curves in panels for _, t, _ in curves if len(t)),
             default=0.0)
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.4 * len(panels) + 0.6),
                             sharex=True, squeeze=False)
    for ax, (ylabel, curves) in zip(axes[:, 0], panels):
        for label, t, y in curves:
            ax.plot(np.asarray(t) - t0, y, label=label, linewidth=1.0)
        xlim = ax.get_xlim()
        for value in (hlines or {}).get(ylabel, ()):
            # Drawn as data (not axhline) so that autoscaling keeps the bound in view.
            ax.plot(xlim, [value, value], color='red', linestyle='--', linewidth=0.8,
                    label=f'bound {value:g}')
        ax.set_xlim(xlim)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc='best', fontsize='small')
    axes[-1, 0].set_xlabel('time [s]')
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_plots(result: Analysis, topics: Mapping[str, TopicData], out_dir: Path,
                bounds: tuple[float, float] | None) -> list[str]:
    """The PNGs that the available data allows; returns their file names."""
    written = []
    tracking = result.series.get('tracking', {})
    outputs = [(f'{n} [{OUTPUT_UNITS[n]}]',
                [(kind, *tracking[f'{n} {kind}']) for kind in ('reference', 'actual')])
               for n in OUTPUT_NAMES if f'{n} reference' in tracking]
    if outputs:
        _plot_group(out_dir / 'outputs_vs_reference.png', 'tether outputs vs reference', outputs)
        written.append('outputs_vs_reference.png')
    errors = [(f'{n} error [{OUTPUT_UNITS[n]}]', [('actual - reference', *tracking[f'{n} error'])])
              for n in (*OUTPUT_NAMES, 'link_force') if f'{n} error' in tracking]
    if errors:
        _plot_group(out_dir / 'tracking_errors.png', 'tracking errors', errors)
        written.append('tracking_errors.png')
    if 'link_force reference' in tracking:
        label = 'link force f_L [N]'
        _plot_group(out_dir / 'link_force.png', 'link force with bounds',
                    [(label, [(kind, *tracking[f'link_force {kind}'])
                              for kind in ('reference', 'actual')])],
                    hlines={label: bounds} if bounds else None)
        written.append('link_force.png')
    estimation = result.series.get('estimation', {})
    if estimation:
        panels = [(f'{key} error', [('estimate - truth', t, e)])
                  for key, (t, e) in estimation.items()]
        _plot_group(out_dir / 'estimator_errors.png', 'estimator errors', panels)
        written.append('estimator_errors.png')
    if 'realtime' in result.series:
        t, lat = result.series['realtime']['latency']
        _plot_group(out_dir / 'imu_to_setpoint_latency.png',
                    'IMU received -> setpoint sent (MAVLink bridge)',
                    [('latency [ms]', [('latency', t, lat * 1e3)])])
        written.append('imu_to_setpoint_latency.png')
    if 'latency' in result.series:
        t, lat = result.series['latency']['receive_minus_stamp']
        _plot_group(out_dir / 'latency.png', 'cmd/body_rate_thrust receive time - stamp',
                    [('latency [ms]', [('latency', t, lat * 1e3)])])
        written.append('latency.png')
    rate_curves = []
    for name, data in sorted(topics.items()):
        if len(data.bag_ns) >= 2:
            t = np.sort(np.array(data.bag_ns, dtype=np.int64)) * 1e-9
            edges = np.arange(t[0], t[-1] + RATE_WINDOW_S, RATE_WINDOW_S)
            counts, _ = np.histogram(t, bins=edges)
            rate_curves.append((name, edges[:-1], counts / RATE_WINDOW_S))
    if rate_curves:
        _plot_group(out_dir / 'rates.png', 'message rates (1 s windows)',
                    [('rate [Hz]', rate_curves)])
        written.append('rates.png')
    return written


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return 'n/a' if math.isnan(value) else f'{value:.4g}'
    return str(value)


def replay_markdown(replay: Mapping[str, Any]) -> list[str]:
    """The report's replay section: the video's link and the key frames (PNG, inline)."""
    lines = ['## 3D replay', '']
    if replay.get('video'):
        kind = {'mp4': 'MP4 video', 'gif': 'animated GIF',
                'strip': 'PNG strip (no video writer)'}[replay['format']]
        speed = f", x{replay['speed']:.2g} speed" if replay['speed'] > 1.0 + 1e-9 else ''
        lines += [f"[{replay['video']}]({replay['video']}) ({kind}: truth and estimate side by "
                  f"side, {replay['frames']} frames at {replay['fps']:g} fps{speed}; rendered "
                  f"in {replay['render_s']:.1f} s).", '']
    for key in replay.get('key_frames', []):
        lines += [f"**{key['title']}** (t = {key['t_s']:.2f} s, from the "
                  f"{key['source']}):", '', f"![{key['title']}]({key['file']})", '']
    if not replay.get('video') and not replay.get('key_frames'):
        lines += ['No replay (see Skipped).', '']
    return lines


def _latency_cells(stats: Mapping[str, Any]) -> str:
    keys = ('p50_ms', 'p90_ms', 'p99_ms', 'max_ms')
    return ' | '.join(_fmt(stats.get(k, math.nan)) for k in keys)


def _realtime_markdown(realtime: Mapping[str, Any]) -> list[str]:
    if not realtime:
        return []
    where = 'in flight' if realtime.get('in_flight') else 'whole bag'
    lines = ['## Real-time path', '']
    if 'latency_imu_to_setpoint' in realtime:
        lines += ['IMU-to-setpoint latency (HIGHRES_IMU received by the bridge -> the '
                  'SET_ATTITUDE_TARGET computed from it sent) [ms]:', '',
                  '| window | n | p50 | p90 | p99 | max |', '|---|---|---|---|---|---|']
        for label, key in ((where, 'latency_imu_to_setpoint'),
                           ('whole bag', 'latency_imu_to_setpoint_whole_bag')):
            stats = realtime[key]
            lines.append(f"| {label} | {stats['n']} | {_latency_cells(stats)} |")
        lines.append('')
    if 'latency_matches' in realtime:
        lines += ['Commands matched to their IMU sample by stamp: ' + ', '.join(
            f'{k} {v}' for k, v in realtime['latency_matches'].items()), '']
    if realtime.get('rates_hz'):
        lines += [f'Rates {where} [Hz]: ' + ', '.join(
            f'{k} {_fmt(v)}' for k, v in realtime['rates_hz'].items()), '']
    if 'cpu_percent' in realtime:
        lines += [f'CPU {where} [% of one core]:', '', '| process | CPU |', '|---|---|']
        lines += [f'| {name} | {_fmt(value)} |' for name, value in
                  realtime['cpu_percent'].items()]
        lines += [f"| total | {_fmt(realtime['cpu_percent_total'])} |", '']
    return lines


def summary_markdown(summary: Mapping[str, Any], plots: Sequence[str]) -> str:
    """The human-readable report (a failed flight says so first)."""
    lines = ['# Bag analysis', '']
    if summary.get('failure'):
        lines += [f"**FLIGHT FAILED: {summary['failure']}** (the figures below are of the "
                  'partial bag)', '']
    lines += [f"{summary['bag']['messages']} messages on {summary['bag']['topics']} topics over "
              f"{summary['bag']['duration_s']:.2f} s.", '']
    lines += _realtime_markdown(summary.get('realtime', {}))
    if 'replay' in summary:
        lines += replay_markdown(summary['replay'])
    for section, title in (('tracking', 'Tracking (actual - reference)'),
                           ('estimation', 'Estimation (estimate - truth)')):
        if section not in summary:
            continue
        info = [f'{key}: `{value}`' for key, value in summary[section].items()
                if not isinstance(value, dict)]
        lines += [f'## {title}', ''] + ([', '.join(info), ''] if info else [])
        lines += ['| quantity | n | RMS | max abs | mean |', '|---|---|---|---|---|']
        for key, stats in summary[section].items():
            if isinstance(stats, dict):
                lines.append(f"| {key} | {stats['n']} | {_fmt(stats['rms'])} | "
                             f"{_fmt(stats['max_abs'])} | {_fmt(stats['mean'])} |")
        lines.append('')
    if 'latency' in summary:
        lines += ['## Command latency [ms]', '', '| measure | n | p50 | p90 | p99 | max |',
                  '|---|---|---|---|---|---|']
        for key, stats in summary['latency'].items():
            lines.append(f"| {key} | {stats['n']} | " + ' | '.join(
                _fmt(stats.get(k, math.nan)) for k in ('p50_ms', 'p90_ms', 'p99_ms', 'max_ms'))
                + ' |')
        lines.append('')
    flight = summary.get('flight_rates', {})
    lines += ['## Message rates', '', 'Whole bag, and in flight (from the arming to the last '
              'controller/reference).', '',
              '| topic | count | mean [Hz] | min over 1 s [Hz] | in flight: mean [Hz] | '
              'min over 1 s [Hz] |', '|---|---|---|---|---|---|']
    for topic, stats in summary['rates'].items():
        during = flight.get(topic, {})
        lines.append(f"| {topic} | {stats['count']} | {_fmt(stats.get('mean_hz', math.nan))} | "
                     f"{_fmt(stats.get('min_window_hz', math.nan))} | "
                     f"{_fmt(during.get('mean_hz', math.nan))} | "
                     f"{_fmt(during.get('min_window_hz', math.nan))} |")
    lines.append('')
    if summary['notes']:
        lines += ['## Skipped', ''] + [f'- {note}' for note in summary['notes']] + ['']
    if plots:
        lines += ['## Plots', ''] + [f'![{p}]({p})' for p in plots] + ['']
    return '\n'.join(lines)


def _json_ready(value: Any) -> Any:
    """NaN/inf become null (strict JSON)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    return value


def link_params(config_path: Path | None) -> LinkParams | None:
    """The link (type and force bounds) of a params file's ``/**`` block, or None."""
    if config_path is None:
        return None
    from tethered_uav_ros.core.params import load_params_document

    document = load_params_document(config_path)
    link = document.get('/**', {}).get('ros__parameters', {}).get('link', {})
    defaults = LinkParams()
    return LinkParams(link_type=link.get('type', defaults.link_type),
                      force_min_n=float(link.get('force_min', defaults.force_min_n)),
                      force_max_n=float(link.get('force_max', defaults.force_max_n)))


def viz_settings(config_path: Path | None) -> tuple[Any, str | None]:
    """The replay's sizes and colour thresholds: the ``markers.*`` of the ``sim`` block.

    Returns the :class:`~tethered_uav_ros.viz.scene.VizSettings` that draw the truth markers
    of that params file (the defaults without one) and a note when its values are invalid
    (then the defaults are used).
    """
    from tethered_uav_ros.core.errors import InvalidParameterError
    from tethered_uav_ros.core.params import load_parameter_file
    from tethered_uav_ros.core.specs import build
    from tethered_uav_ros.viz.scene import VizSettings

    if config_path is None:
        return VizSettings(), None
    try:
        return build(VizSettings, load_parameter_file(config_path, 'sim'), 'markers.'), None
    except InvalidParameterError as exc:
        return VizSettings(), (f'replay: {config_path} has markers.{exc.name}={exc.value!r} '
                               f'({exc.rule}); the default sizes and thresholds are used')


def _replay(topics: Mapping[str, TopicData], out_dir: Path, config: Path | None,
            options: Any, progress_style: str, title: str, result: Analysis) -> None:
    from tethered_uav_ros.viz.replay import render_replay

    link = link_params(config)
    settings, note = viz_settings(config)
    if note is not None:
        result.notes.append(note)
    replay = render_replay(topics, out_dir, link or LinkParams(), options, title=title,
                           progress_style=progress_style, settings=settings)
    result.notes.extend(replay.notes)
    if link is None and replay.key_frames:
        default = LinkParams()
        result.notes.append(f'replay: no --config, link colours for a {default.link_type} '
                            f'with force_min {default.force_min_n:g} N')
    result.summary['replay'] = replay.summary()


def run(bag_dir: Path, out_dir: Path, config: Path | None = None, replay: Any = None,
        progress_style: str = 'auto', failure: str = '') -> dict[str, Any]:
    """Analyse ``bag_dir``, write the report into ``out_dir`` and return the summary.

    ``replay``: :class:`~tethered_uav_ros.viz.replay.ReplayOptions` of the 3D replay (None:
    the defaults, replay on); ``progress_style``: that of every progress display;
    ``failure``: why the flight failed (``summary['failure']``, first in ``summary.md``).
    """
    from tethered_uav_ros.viz.replay import ReplayOptions

    replay = ReplayOptions() if replay is None else replay
    topics = read_bag(bag_dir, progress_style)
    result = analyze(topics)
    if failure:
        result.summary['failure'] = failure
    out_dir.mkdir(parents=True, exist_ok=True)
    plots = write_plots(result, topics, out_dir, force_bounds(config))
    result.summary['plots'] = plots
    if replay.enabled:
        # The run folder names a bag recorded by run_sim.sh (its bag folder is 'bag').
        name = bag_dir.resolve()
        title = f'{name.parent.name}/{name.name}' if name.name == 'bag' else name.name
        _replay(topics, out_dir, config, replay, progress_style, title, result)
    (out_dir / 'summary.json').write_text(json.dumps(_json_ready(result.summary), indent=2))
    (out_dir / 'summary.md').write_text(summary_markdown(result.summary, plots))
    return result.summary


def short_summary(summary: Mapping[str, Any]) -> str:
    """A few lines for the terminal."""
    lines = [f"FLIGHT FAILED: {summary['failure']}"] if summary.get('failure') else []
    lines += [f"bag: {summary['bag']['messages']} messages, {summary['bag']['topics']} topics, "
              f"{summary['bag']['duration_s']:.1f} s"]
    realtime = summary.get('realtime', {})
    stats = realtime.get('latency_imu_to_setpoint', {})
    if stats.get('n'):
        lines.append(f"IMU-to-setpoint latency: p50 {_fmt(stats['p50_ms'])} ms, p90 "
                     f"{_fmt(stats['p90_ms'])} ms, p99 {_fmt(stats['p99_ms'])} ms, max "
                     f"{_fmt(stats['max_ms'])} ms (n {stats['n']})")
    if realtime.get('rates_hz'):
        lines.append('fast-path rates [Hz]: ' + ', '.join(
            f'{k} {_fmt(v)}' for k, v in realtime['rates_hz'].items()))
    if 'cpu_percent' in realtime:
        lines.append(f"CPU [%]: total {_fmt(realtime['cpu_percent_total'])}: " + ', '.join(
            f'{k} {_fmt(v)}' for k, v in realtime['cpu_percent'].items()))
    for section in ('tracking', 'estimation'):
        for key, stats in summary.get(section, {}).items():
            if isinstance(stats, dict):
                lines.append(f"{section} {key}: RMS {_fmt(stats['rms'])}, "
                             f"max {_fmt(stats['max_abs'])}")
    for key, stats in summary.get('latency', {}).items():
        if stats.get('n'):
            lines.append(f"latency {key}: p50 {_fmt(stats['p50_ms'])} ms, "
                         f"p99 {_fmt(stats['p99_ms'])} ms, max {_fmt(stats['max_ms'])} ms")
    rates = summary.get('flight_rates') or summary.get('rates', {})
    if rates:
        where = 'in flight' if 'flight_rates' in summary else 'whole bag'
        # One line, names without the namespace (the report has the table).
        lines.append(f'rates [Hz] {where}: ' + ', '.join(
            f"{name.split('/', 2)[-1] if name.count('/') >= 2 else name.lstrip('/')} "
            f"{stats['mean_hz']:.3g}" for name, stats in rates.items() if 'mean_hz' in stats))
    lines += [f'skipped: {note}' for note in summary['notes']]
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (2 = unreadable bag)."""
    parser = argparse.ArgumentParser(
        prog='analyze_bag', description=__doc__.split('\n\n')[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('bag_dir', type=Path, help='rosbag2 bag folder (metadata.yaml + data)')
    parser.add_argument('--out', type=Path, default=None,
                        help='report folder (default: BAG_DIR/report)')
    parser.add_argument('--config', type=Path, default=None,
                        help='params file whose link.force_min/max bound the link force plot '
                        '(and whose link type and bounds colour the replay\'s link)')
    from tethered_uav_ros.viz.replay import VIDEO_FORMATS, ReplayOptions

    defaults = ReplayOptions()
    parser.add_argument('--no-replay', action='store_true',
                        help='skip the 3D replay (video and key frames)')
    parser.add_argument('--replay-format', choices=VIDEO_FORMATS, default=defaults.video_format,
                        help='video format (auto: MP4, else GIF, else a PNG strip)')
    parser.add_argument('--replay-fps', type=float, default=defaults.fps,
                        help=f'replay frames per second of bag time (default {defaults.fps:g})')
    parser.add_argument('--replay-max-frames', type=int, default=defaults.max_frames,
                        help='at most this many frames; a longer bag plays faster (default '
                        f'{defaults.max_frames})')
    parser.add_argument('--phase-topic', default=defaults.phase_topic,
                        help='std_msgs/String phase topic for the corner and the key frames '
                        f'(default {defaults.phase_topic})')
    parser.add_argument('--contact-topic', default=defaults.contact_topic,
                        help='std_msgs/Bool contact topic, true in contact (take-off and '
                        f'touchdown key frames; default {defaults.contact_topic})')
    parser.add_argument('--progress', choices=STYLES, default='auto',
                        help='progress display (auto: a bar on a terminal, else none)')
    parser.add_argument('--failure', default='',
                        help='the flight failed for this reason: said first in the report')
    args = parser.parse_args(argv)
    os.environ.setdefault('MPLBACKEND', 'Agg')
    if not (args.bag_dir / 'metadata.yaml').is_file():
        print(f'analyze_bag: {args.bag_dir} is not a rosbag2 bag (no metadata.yaml)',
              file=sys.stderr)
        return 2
    out_dir = args.out or args.bag_dir / 'report'
    try:
        replay = ReplayOptions(enabled=not args.no_replay, video_format=args.replay_format,
                               fps=args.replay_fps, max_frames=args.replay_max_frames,
                               phase_topic=args.phase_topic, contact_topic=args.contact_topic)
    except ValueError as exc:
        print(f'analyze_bag: {exc}', file=sys.stderr)
        return 2
    summary = run(args.bag_dir, out_dir, args.config, replay, args.progress, args.failure)
    print(short_summary(summary))
    print(f'report: {out_dir / "summary.md"}')
    return 0


def console_main() -> None:
    """Console-script entry point: exit with the status of :func:`main`."""
    sys.exit(main())


if __name__ == '__main__':
    sys.exit(main())
