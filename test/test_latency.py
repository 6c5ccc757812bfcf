"""IMU-to-setpoint latency: the matching by stamp, the bridge core on a simulated clock (the
latency equals the injected delay exactly), and the bridge node with a relay that answers
every IMU sample after a known delay over real DDS (the latency reported is the delay plus
the transport, within a stated tolerance).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from tethered_uav_ros.core.latency import (EXACT, PRECEDING, REPEATED, UNMATCHED,
                                           SampleLatency, percentile_stats)
from tethered_uav_ros.drivers.mavlink_bridge import (BridgeCallbacks, BridgeConfig,
                                                     MavlinkBridgeCore)
from tethered_uav_ros.protocols import mavlink_px4 as px4

from test_mavlink_bridge import MemoryTransport, NodeRig, THRUST_MODEL, wait_until

#: A system-clock stamp of today's order (1.8e9 s): float64 seconds lose ~1e-7 s here.
T0_NS = 1_800_000_000_123_456_789
PERIOD_NS = 4_000_000  # 250 Hz


def test_percentiles_are_nearest_rank_values_that_occurred():
    values = [float(v) for v in range(1, 101)]  # 1 .. 100
    rng = np.random.default_rng(7)
    stats = percentile_stats(list(rng.permutation(values)))
    assert (stats.n, stats.p50_s, stats.p90_s, stats.p99_s, stats.max_s) == (
        100, 50.0, 90.0, 99.0, 100.0)
    one = percentile_stats([0.25])
    assert one.p50_s == one.p99_s == one.max_s == 0.25
    assert math.isnan(percentile_stats([]).p50_s)


def test_exact_match_survives_a_float_seconds_round_trip():
    lat = SampleLatency()
    for k in range(10):
        lat.received(T0_NS + k * PERIOD_NS, 100.0 + k * 0.004)
    stamp_ns = T0_NS + 3 * PERIOD_NS
    # What a node that rebuilds the stamp from float seconds sends back.
    as_float = (stamp_ns // 10**9) + (stamp_ns % 10**9) * 1e-9
    rebuilt_ns = round(as_float * 1e9)
    assert rebuilt_ns != stamp_ns  # the round trip does lose nanoseconds here
    kind, latency_s = lat.sent(rebuilt_ns, 100.012 + 0.0025)
    assert kind == EXACT and latency_s == pytest.approx(0.0025, abs=1e-12)


def test_preceding_repeated_and_unmatched_are_counted_apart():
    lat = SampleLatency(preceding_s=0.05)
    lat.received(T0_NS, 10.0)
    lat.received(T0_NS + PERIOD_NS, 10.004)
    # An estimate stamped by an encoder sample 1.5 ms after the second IMU sample.
    assert lat.sent(T0_NS + PERIOD_NS + 1_500_000, 10.006) == (PRECEDING, pytest.approx(0.002))
    # The hold re-sends the stamp: the sample was answered, nothing is measured twice.
    assert lat.sent(T0_NS + PERIOD_NS, 10.010) == (REPEATED, None)
    # Unstamped, and a stamp far after every sample.
    assert lat.sent(0, 10.011) == (UNMATCHED, None)
    assert lat.sent(T0_NS + PERIOD_NS + 10**9, 10.012) == (UNMATCHED, None)
    # The first sample is still unanswered: an exact match.
    assert lat.sent(T0_NS, 10.02)[0] == EXACT
    assert lat.counts == {EXACT: 1, PRECEDING: 1, REPEATED: 1, UNMATCHED: 2}
    assert [stamp for stamp, _ in lat.drain()] == [T0_NS + PERIOD_NS, T0_NS]
    assert lat.drain() == []


def test_samples_beyond_the_horizon_are_forgotten_and_disorder_is_counted():
    lat = SampleLatency(horizon_s=0.1)
    for k in range(100):
        lat.received(T0_NS + k * PERIOD_NS, k * 0.004)
    lat.received(T0_NS, 1.0)  # out of order
    assert lat.out_of_order == 1
    assert lat.sent(T0_NS, 1.0) == (UNMATCHED, None)  # 0.396 s old: forgotten
    assert lat.sent(T0_NS + 99 * PERIOD_NS, 0.5)[0] == EXACT


def highres_imu(codec: px4.MavlinkCodec, time_usec: int) -> bytes:
    return codec.pack(codec.mav.highres_imu_encode(
        time_usec, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0, 0.2, 0.0, -0.4, 1013.0, 0.0, 0.0, 20.0,
        0x3F))


def test_bridge_core_latency_equals_the_injected_delay_on_a_simulated_clock():
    """IMU every 4 ms, each answered after a known delay; the spacing holds some back."""
    lat = SampleLatency()

    def on_imu(sample, receive_s):
        # The node stamps on the ROS clock; any strictly increasing integer serves here.
        lat.received(sample.time_usec, receive_s)

    link = MemoryTransport()
    core = MavlinkBridgeCore(
        BridgeConfig(thrust_model=THRUST_MODEL, timesync_rate_hz=0.0, highres_imu_rate_hz=0.0,
                     command_timeout_s=0.5, setpoint_min_interval_s=0.002),
        BridgeCallbacks(on_imu=on_imu, on_setpoint_sent=lambda tag, t: lat.sent(tag, t)),
        transport=link)
    autopilot = px4.MavlinkCodec(1, 1)
    # In simulated ticks of 0.5 ms: sample k at 8 k ticks, its command 3, 7 or 14 ticks later.
    delays = (3, 7, 14)
    tick_s, samples = 0.0005, 300
    commands = {8 * k + delays[k % 3]: 1000 + k for k in range(samples)}
    for i in range(8 * samples + 20):
        t_s = 100.0 + i * tick_s
        link.now_s = t_s
        if i % 8 == 0 and i // 8 < samples:
            link.inbox.append(highres_imu(autopilot, 1000 + i // 8))
        core.poll(t_s)
        if i in commands:
            core.set_command(t_s, np.zeros(3), 10.0, tag=commands[i])
        core.tick(t_s)
    rows = dict(lat.drain())
    assert lat.counts[UNMATCHED] == 0 and lat.counts[REPEATED] == 0
    assert len(rows) == samples  # none overwritten: no two commands within one spacing
    held_back = 0
    for k in range(samples):
        injected_s = delays[k % 3] * tick_s
        excess_s = rows[1000 + k] - injected_s
        # Exactly the injected delay (1e-9: float sums of 100 s), or held back by the
        # 2 ms spacing after a command 1.5 ms earlier: then 0.5 ms more, the next tick.
        assert abs(excess_s) < 1e-9 or abs(excess_s - tick_s) < 1e-9, (k, excess_s)
        held_back += abs(excess_s) >= 1e-9
    # Sample 3 j + 2 (14 ticks) lands 3 ticks after sample 3 j + 3 (3 ticks): held back.
    assert held_back == samples // 3 - 1


#: Injected hold of the relay [s]: well above the transport, so the figure is dominated by
#: what the test controls.
RELAY_DELAY_S = 0.100
#: Allowed excess of the median over the injected hold [s]: two DDS hops between nodes on
#: one executor thread, a test thread polling every 1-6 ms and the emulator's thread in the
#: same process. Up to 32 ms measured with the machine's load at 6-13 (other work running);
#: half the hold, so a latency that missed the hold (0) or counted it twice fails.
TRANSPORT_TOLERANCE_S = 0.050


def test_node_reports_the_relay_delay_within_tolerance(ros_domain_id, tmp_path):
    from geometry_msgs.msg import TwistStamped
    from sensor_msgs.msg import Imu
    from std_msgs.msg import Float64MultiArray

    from tethered_uav_ros.ros.qos import COMMAND, SENSOR

    r = NodeRig(tmp_path, mag_hz=20.0)
    try:
        arrivals: dict[int, float] = {}
        held: dict[int, float] = {}
        rows: list[tuple[float, float]] = []

        def on_imu(msg):
            arrivals[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = time.monotonic()

        def on_latency(msg):
            rows.extend(zip(msg.data[0::2], msg.data[1::2]))

        r.probe.create_subscription(Imu, 'mavlink/imu/raw', on_imu, SENSOR)
        r.probe.create_subscription(Float64MultiArray, 'mavlink/latency', on_latency, COMMAND)
        pub = r.probe.create_publisher(TwistStamped, 'cmd/body_rate_thrust', COMMAND)

        def relay():
            now = time.monotonic()
            for stamp_ns, t_s in list(arrivals.items()):
                if now >= t_s + RELAY_DELAY_S:
                    del arrivals[stamp_ns]
                    msg = TwistStamped()
                    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
                    msg.twist.linear.z = 10.0
                    pub.publish(msg)
                    held[stamp_ns] = time.monotonic() - t_s
            time.sleep(0.001)

        assert wait_until(lambda: len(rows) >= 100, 20.0, action=relay), (
            len(rows), r.node.latency.counts)
        counts = r.node.latency.counts
        assert counts[UNMATCHED] == 0 and counts[PRECEDING] == 0, counts
        latencies = np.array([lat for _, lat in rows])
        # Causality: a setpoint cannot leave before its sample arrived plus the hold.
        assert latencies.min() >= RELAY_DELAY_S
        median = float(np.median(latencies))
        assert RELAY_DELAY_S <= median <= RELAY_DELAY_S + TRANSPORT_TOLERANCE_S, median
        # Per sample: at least the relay's own measured hold (the relay receives the sample
        # after the bridge and publishes before the bridge sends; one monotonic clock).
        stamps = np.array(sorted(held))
        for stamp_s, latency_s in rows:
            i = int(np.argmin(np.abs(stamps - stamp_s * 1e9)))
            assert abs(stamps[i] - stamp_s * 1e9) < 1000  # float seconds of the topic
            assert latency_s >= held[int(stamps[i])]
    finally:
        r.close()
