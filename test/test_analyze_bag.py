"""tools/analyze_bag on synthetic MCAP bags whose errors, latencies and rates are known.

The bags are written with rosbags' Writer (metadata version 9, MCAP) and its Jazzy typestore
serializer, like the recorder node's output. Every injected quantity is chosen so that the
expected statistic is exact (constant offsets, a cosine sampled over whole periods, latencies
cycling through five values, samples of one signal at sample times of the other), so the
tolerances only absorb floating-point rounding of nanosecond stamps.
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from tethered_uav_ros.tools import analyze_bag

TS = get_typestore(Stores.ROS2_JAZZY)
T0_NS = 1_700_000_000 * 1_000_000_000
DURATION_S = 10.0
NS = '/tether/'

# Injected errors (actual - reference, estimate - truth) and latencies.
LINK_LENGTH_TRACKING_M = 0.02
ELEVATION_TRACKING_AMPLITUDE_RAD = 0.01
LINK_FORCE_TRACKING_N = 0.5
LINK_LENGTH_ESTIMATE_M = 0.03
ELEVATION_RATE_ESTIMATE_RAD_S = 0.2
LINK_FORCE_ESTIMATE_N = 1.0
ATTITUDE_ERROR_RAD = 0.05
CMD_LATENCIES_MS = (2, 4, 6, 8, 10)
#: The bridge's IMU-to-setpoint latencies, one per command, cycling (100 of each).
IMU_LATENCIES_MS = (1, 2, 3, 4, 10)
#: CPU seconds per second of the processes: estimator and controller composed (one pid).
CPU_SHARES = {'estimator': (11, 0.3), 'controller': (11, 0.3), 'mavlink_bridge': (12, 0.1)}
SETPOINT_RATE_HZ = 100.0
STATE_RECEIVE_DELAY_MS = 2
IMU_GAP_S = (3.0, 3.5)
# Stamps are integer nanoseconds (rounding <= 0.5 ns on ~1.7e9 s); signals are O(1), so a
# relative 1e-9 / absolute 1e-9 tolerance is far above rounding and far below any real bug.
TOL = 1e-9


def _header(stamp_ns: int):
    Time = TS.types['builtin_interfaces/msg/Time']
    Header = TS.types['std_msgs/msg/Header']
    return Header(stamp=Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000),
                  frame_id='')


def _joint_state(stamp_ns: int, names, position, velocity=(), effort=()):
    JointState = TS.types['sensor_msgs/msg/JointState']
    return JointState(header=_header(stamp_ns), name=list(names),
                      position=np.array(position, dtype=float),
                      velocity=np.array(velocity, dtype=float),
                      effort=np.array(effort, dtype=float))


def _odom(stamp_ns: int, q_wxyz):
    t = TS.types
    pose = t['geometry_msgs/msg/PoseWithCovariance'](
        pose=t['geometry_msgs/msg/Pose'](
            position=t['geometry_msgs/msg/Point'](x=0.0, y=0.0, z=2.0),
            orientation=t['geometry_msgs/msg/Quaternion'](
                x=q_wxyz[1], y=q_wxyz[2], z=q_wxyz[3], w=q_wxyz[0])),
        covariance=np.zeros(36))
    zero = t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0)
    twist = t['geometry_msgs/msg/TwistWithCovariance'](
        twist=t['geometry_msgs/msg/Twist'](linear=zero, angular=zero), covariance=np.zeros(36))
    return t['nav_msgs/msg/Odometry'](header=_header(stamp_ns), child_frame_id='base_link',
                                      pose=pose, twist=twist)


def _twist_stamped(stamp_ns: int):
    t = TS.types
    v = t['geometry_msgs/msg/Vector3']
    return t['geometry_msgs/msg/TwistStamped'](
        header=_header(stamp_ns),
        twist=t['geometry_msgs/msg/Twist'](linear=v(x=0.0, y=0.0, z=14.7),
                                           angular=v(x=0.0, y=0.0, z=0.0)))


def _imu(stamp_ns: int):
    t = TS.types
    v = t['geometry_msgs/msg/Vector3']
    return t['sensor_msgs/msg/Imu'](
        header=_header(stamp_ns),
        orientation=t['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.zeros(9), angular_velocity=v(x=0.0, y=0.0, z=0.0),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=v(x=0.0, y=0.0, z=9.8), linear_acceleration_covariance=np.zeros(9))


def _latency_rows(rows):
    t = TS.types
    dims = [t['std_msgs/msg/MultiArrayDimension'](label='setpoint', size=len(rows),
                                                  stride=2 * len(rows)),
            t['std_msgs/msg/MultiArrayDimension'](label='imu_stamp_s,latency_s', size=2,
                                                  stride=2)]
    return t['std_msgs/msg/Float64MultiArray'](
        layout=t['std_msgs/msg/MultiArrayLayout'](dim=dims, data_offset=0),
        data=np.array([v for row in rows for v in row], dtype=float))


def _diagnostics(stamp_ns: int, t_s: float):
    t = TS.types

    def status(name, values):
        return t['diagnostic_msgs/msg/DiagnosticStatus'](
            level=0, name=name, message='', hardware_id='',
            values=[t['diagnostic_msgs/msg/KeyValue'](key=k, value=str(v))
                    for k, v in values.items()])

    statuses = [status(f'{node}: process', {'pid': pid, 'cpu_s': share * t_s})
                for node, (pid, share) in CPU_SHARES.items()]
    statuses.append(status('mavlink_bridge: command',
                           {'setpoints_sent': int(round(SETPOINT_RATE_HZ * t_s)),
                            'stale_events': 1 if t_s > 5.0 else 0}))
    statuses.append(status('mavlink_bridge: latency', {'matched_exact': 500,
                                                       'matched_preceding': 0,
                                                       'repeated': 0, 'unmatched': 0}))
    return t['diagnostic_msgs/msg/DiagnosticArray'](header=_header(stamp_ns), status=statuses)


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _roll_after(q_wxyz: np.ndarray, roll: float) -> np.ndarray:
    """q * q_x(roll): the quaternion rotated by a further ``roll`` about its body x axis."""
    w1, x1, y1, z1 = q_wxyz
    w2, x2 = math.cos(roll / 2), math.sin(roll / 2)
    return np.array([w1 * w2 - x1 * x2, w1 * x2 + x1 * w2, y1 * w2 + z1 * x2, z1 * w2 - y1 * x2])


def _truth(t_s: float):
    """True tether state at ``t_s`` seconds after the start: (positions, velocities, f_L)."""
    position = (2.0 + 0.1 * math.sin(0.5 * t_s), 0.8 + 0.05 * math.sin(t_s), 0.1 * t_s)
    velocity = (0.05 * math.cos(0.5 * t_s), 0.05 * math.cos(t_s), 0.1)
    return position, velocity, 5.0 + math.sin(0.3 * t_s)


NAMES = ('link_length', 'elevation', 'azimuth')


def write_full_bag(path: Path) -> dict[str, int]:
    """Every analysed topic with the injected errors; returns the message count per topic."""
    counts: dict[str, int] = {}
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        def connection(topic: str, msgtype: str):
            counts[NS + topic] = 0
            return writer.add_connection(NS + topic, msgtype, typestore=TS)

        truth = connection('sim/truth/tether_state', 'sensor_msgs/msg/JointState')
        estimate = connection('tether/state', 'sensor_msgs/msg/JointState')
        reference = connection('controller/reference', 'sensor_msgs/msg/JointState')
        truth_odom = connection('sim/truth/vehicle_odom', 'nav_msgs/msg/Odometry')
        odom = connection('vehicle/odom', 'nav_msgs/msg/Odometry')
        cmd = connection('cmd/body_rate_thrust', 'geometry_msgs/msg/TwistStamped')
        imu = connection('mavlink/imu/raw', 'sensor_msgs/msg/Imu')
        latency = connection('mavlink/latency', 'std_msgs/msg/Float64MultiArray')
        counts['/diagnostics'] = 0
        diagnostics = writer.add_connection('/diagnostics',
                                            'diagnostic_msgs/msg/DiagnosticArray', typestore=TS)
        latency_rows = []

        def write(conn, topic: str, bag_ns: int, msg) -> None:
            writer.write(conn, bag_ns, TS.serialize_cdr(msg, msg.__msgtype__))
            counts[NS + topic] += 1

        n_state = int(DURATION_S * 100)
        for i in range(n_state):
            t_s = i * 0.01
            stamp = T0_NS + i * 10_000_000
            position, velocity, force = _truth(t_s)
            write(truth, 'sim/truth/tether_state', stamp + 500_000,
                  _joint_state(stamp, NAMES, position, velocity, (force, 0.0, 0.0)))
            est_position = (position[0] + LINK_LENGTH_ESTIMATE_M, *position[1:])
            # Alternating sign: RMS and max are both the amplitude.
            sign = 1.0 if i % 2 == 0 else -1.0
            est_velocity = (velocity[0], velocity[1] + sign * ELEVATION_RATE_ESTIMATE_RAD_S,
                            velocity[2])
            state_bag = stamp + STATE_RECEIVE_DELAY_MS * 1_000_000
            write(estimate, 'tether/state', state_bag,
                  _joint_state(stamp, NAMES, est_position, est_velocity,
                               (force + LINK_FORCE_ESTIMATE_N, 0.0, 0.0)))
            q_true = _yaw_quat(0.5 * math.sin(t_s))
            write(truth_odom, 'sim/truth/vehicle_odom', stamp + 500_000, _odom(stamp, q_true))
            if i % 2 == 0:
                j = i // 2
                # The reference is what the actual should have been: actual - reference.
                ref_position = (position[0] - LINK_LENGTH_TRACKING_M,
                                position[1] - ELEVATION_TRACKING_AMPLITUDE_RAD
                                * math.cos(2 * math.pi * t_s),
                                position[2])
                write(reference, 'controller/reference', stamp + 1_000_000,
                      _joint_state(stamp, (*NAMES, 'link_force', 'yaw'),
                                   (*ref_position, force - LINK_FORCE_TRACKING_N, 0.0)))
                write(odom, 'vehicle/odom', state_bag,
                      _odom(stamp, _roll_after(q_true, ATTITUDE_ERROR_RAD)))
                latency_ns = CMD_LATENCIES_MS[j % len(CMD_LATENCIES_MS)] * 1_000_000
                write(cmd, 'cmd/body_rate_thrust', stamp + latency_ns, _twist_stamped(stamp))
                latency_rows.append((stamp * 1e-9,
                                     IMU_LATENCIES_MS[j % len(IMU_LATENCIES_MS)] * 1e-3))
            if i % 100 == 0:
                writer.write(diagnostics, stamp, TS.serialize_cdr(
                    _diagnostics(stamp, t_s), 'diagnostic_msgs/msg/DiagnosticArray'))
                counts['/diagnostics'] += 1
            if i % 100 == 99:
                write(latency, 'mavlink/latency', stamp, _latency_rows(latency_rows))
                latency_rows = []
        for k in range(int(DURATION_S * 200)):
            t_s = k * 0.005
            if IMU_GAP_S[0] <= t_s < IMU_GAP_S[1]:
                continue
            stamp = T0_NS + k * 5_000_000
            write(imu, 'mavlink/imu/raw', stamp, _imu(stamp))
    return counts


@pytest.fixture(scope='module')
def full_report(tmp_path_factory):
    root = tmp_path_factory.mktemp('analysis')
    bag = root / 'bag'
    counts = write_full_bag(bag)
    config = root / 'bounds.yaml'
    config.write_text('/**:\n  ros__parameters:\n    link:\n      force_min: 1.0\n'
                      '      force_max: 30.0\n')
    out = root / 'report'
    # The replay is test_replay.py's; --no-replay keeps this module about the numbers.
    assert analyze_bag.main([str(bag), '--out', str(out), '--config', str(config),
                             '--no-replay']) == 0
    return counts, out, json.loads((out / 'summary.json').read_text())


def test_tracking_errors_against_truth(full_report):
    _, _, summary = full_report
    tracking = summary['tracking']
    assert tracking['actual_topic'] == NS + 'sim/truth/tether_state'
    assert tracking['link_length']['rms'] == pytest.approx(LINK_LENGTH_TRACKING_M, abs=TOL)
    assert tracking['link_length']['max_abs'] == pytest.approx(LINK_LENGTH_TRACKING_M, abs=TOL)
    # A cosine sampled 50 times per period over whole periods: RMS = A / sqrt(2) exactly, and
    # t = 0 is a sample, so the max is A.
    assert tracking['elevation']['rms'] == pytest.approx(
        ELEVATION_TRACKING_AMPLITUDE_RAD / math.sqrt(2), rel=1e-6)
    assert tracking['elevation']['max_abs'] == pytest.approx(ELEVATION_TRACKING_AMPLITUDE_RAD,
                                                             abs=TOL)
    assert tracking['azimuth']['max_abs'] == pytest.approx(0.0, abs=TOL)
    assert tracking['link_force']['rms'] == pytest.approx(LINK_FORCE_TRACKING_N, abs=TOL)
    # One comparison per reference sample (50 Hz for 10 s).
    assert tracking['link_length']['n'] == 500


def test_estimator_errors_including_attitude(full_report):
    _, _, summary = full_report
    est = summary['estimation']
    assert est['position.link_length']['rms'] == pytest.approx(LINK_LENGTH_ESTIMATE_M, abs=TOL)
    assert est['position.elevation']['max_abs'] == pytest.approx(0.0, abs=TOL)
    assert est['velocity.elevation']['rms'] == pytest.approx(ELEVATION_RATE_ESTIMATE_RAD_S,
                                                             abs=TOL)
    # The flight window ends at the last reference (an even sample): 999 samples, one
    # alternating sign unpaired, so the mean is 0.2 / 999.
    assert est['velocity.elevation']['mean'] == pytest.approx(
        ELEVATION_RATE_ESTIMATE_RAD_S / (int(DURATION_S * 100) - 1), abs=TOL)
    assert est['link_force']['max_abs'] == pytest.approx(LINK_FORCE_ESTIMATE_N, abs=TOL)
    # The estimate samples coincide with truth samples, so nlerp is exact; the rest is the
    # float64 error of arccos near 1 (~1e-8 rad on a 0.05 rad angle).
    assert est['attitude_angle']['rms'] == pytest.approx(ATTITUDE_ERROR_RAD, abs=1e-7)
    assert est['attitude_angle']['max_abs'] == pytest.approx(ATTITUDE_ERROR_RAD, abs=1e-7)


def test_command_latency_percentiles(full_report):
    _, _, summary = full_report
    receive = summary['latency']['receive_minus_stamp']
    # 500 commands, 100 at each of 2, 4, 6, 8, 10 ms: the median and the mean are 6 ms.
    assert receive['n'] == 500
    assert receive['p50_ms'] == pytest.approx(6.0, abs=1e-6)
    assert receive['mean_ms'] == pytest.approx(6.0, abs=1e-6)
    assert receive['p90_ms'] == pytest.approx(10.0, abs=1e-6)
    assert receive['max_ms'] == pytest.approx(10.0, abs=1e-6)
    end_to_end = summary['latency']['end_to_end']
    # The matching tether/state arrived STATE_RECEIVE_DELAY_MS after its stamp.
    assert end_to_end['unmatched_commands'] == 0
    assert end_to_end['p50_ms'] == pytest.approx(6.0 - STATE_RECEIVE_DELAY_MS, abs=1e-6)
    assert end_to_end['min_ms'] == pytest.approx(2.0 - STATE_RECEIVE_DELAY_MS, abs=1e-6)


def test_realtime_path_latency_rates_and_cpu_first(full_report):
    _, out, summary = full_report
    realtime = summary['realtime']
    stats = realtime['latency_imu_to_setpoint']
    # 500 setpoints, 100 at each of 1, 2, 3, 4, 10 ms (all in the flight window).
    assert stats['n'] == 500 and realtime['latency_imu_to_setpoint_whole_bag']['n'] == 500
    assert stats['p50_ms'] == pytest.approx(3.0, abs=1e-9)
    assert stats['p90_ms'] == pytest.approx(10.0, abs=1e-9)
    assert stats['max_ms'] == pytest.approx(10.0, abs=1e-9)
    assert realtime['latency_matches'] == {'matched_exact': 500, 'matched_preceding': 0,
                                           'repeated': 0, 'unmatched': 0}
    rates = realtime['rates_hz']
    assert rates['estimate'] == pytest.approx(100.0, rel=1e-9)
    # Commands arrive 2-10 ms after their stamps, so the first and last of the window span
    # up to 8 ms more or less than 9.98 s: 1e-3 relative.
    assert rates['command'] == pytest.approx(50.0, rel=1e-3)
    assert rates['setpoint'] == pytest.approx(SETPOINT_RATE_HZ, rel=1e-9)
    assert realtime['stale_command_events'] == 1  # the bridge's count at the end
    assert 'imu' not in rates  # the bag has mavlink/imu/raw, not imu/data
    # The composed pair counts once (one pid): 30 %, the bridge 10 %.
    assert realtime['cpu_percent'] == pytest.approx({'controller+estimator': 30.0,
                                                     'mavlink_bridge': 10.0}, rel=1e-9)
    assert realtime['cpu_percent_total'] == pytest.approx(40.0, rel=1e-9)
    markdown = (out / 'summary.md').read_text()
    # Shown first, before tracking.
    assert markdown.index('## Real-time path') < markdown.index('## Tracking')
    assert '| controller+estimator | 30 |' in markdown


def test_rates_mean_and_minimum_window(full_report):
    counts, _, summary = full_report
    rates = summary['rates']
    assert {topic: r['count'] for topic, r in rates.items()} == counts
    state = rates[NS + 'tether/state']
    assert state['mean_hz'] == pytest.approx(100.0, rel=1e-9)
    assert state['min_window_hz'] == pytest.approx(100.0)
    imu = rates[NS + 'mavlink/imu/raw']
    # 200 Hz with a 0.5 s gap: the window [3 s, 4 s) holds 100 messages.
    assert imu['min_window_hz'] == pytest.approx(100.0)
    span_s = (int(DURATION_S * 200) - 1) * 0.005
    assert imu['mean_hz'] == pytest.approx((counts[NS + 'mavlink/imu/raw'] - 1) / span_s,
                                           rel=1e-9)


def test_report_files_and_plots_are_written(full_report):
    _, out, summary = full_report
    expected = {'outputs_vs_reference.png', 'tracking_errors.png', 'link_force.png',
                'estimator_errors.png', 'latency.png', 'rates.png',
                'imu_to_setpoint_latency.png'}
    assert set(summary['plots']) == expected
    for name in expected | {'summary.md', 'summary.json'}:
        path = out / name
        assert path.is_file() and path.stat().st_size > 0, name
    for name in expected:
        assert (out / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n', name
    markdown = (out / 'summary.md').read_text()
    assert '| link_length |' in markdown and 'Command latency' in markdown
    assert summary['notes'] == []
    # --no-replay: no video, no key frames, no replay section.
    assert 'replay' not in summary and '3D replay' not in markdown
    assert not list(out.glob('replay*')) and not list(out.glob('keyframe_*'))


def test_a_bag_with_a_subset_of_topics_skips_and_says_so(tmp_path, capsys):
    bag = tmp_path / 'imu_only'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/tether/tether/state', 'sensor_msgs/msg/JointState',
                                     typestore=TS)
        for i in range(300):
            stamp = T0_NS + i * 10_000_000
            msg = _joint_state(stamp, NAMES, (2.0, 0.8, 0.0), (0.0, 0.0, 0.0))
            writer.write(conn, stamp, TS.serialize_cdr(msg, msg.__msgtype__))
    assert analyze_bag.main([str(bag)]) == 0
    summary = json.loads((bag / 'report' / 'summary.json').read_text())
    notes = ' '.join(summary['notes'])
    assert 'tracking: skipped' in notes and 'controller/reference' in notes
    assert 'command latency: skipped' in notes
    assert 'tracking' not in summary and 'latency' not in summary
    assert summary['rates']['/tether/tether/state']['mean_hz'] == pytest.approx(100.0)
    assert summary['plots'] == ['rates.png']
    assert 'skipped: tracking' in capsys.readouterr().out


def test_a_failed_flight_is_marked_failed_first(tmp_path, capsys):
    """run_sim.sh passes the reason of a failed flight: the partial bag is still analysed,
    and the report says FLIGHT FAILED before any figure."""
    bag = tmp_path / 'partial'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection('/tether/tether/state', 'sensor_msgs/msg/JointState',
                                     typestore=TS)
        for i in range(50):
            stamp = T0_NS + i * 10_000_000
            msg = _joint_state(stamp, NAMES, (2.0, 0.8, 0.0), (0.0, 0.0, 0.0))
            writer.write(conn, stamp, TS.serialize_cdr(msg, msg.__msgtype__))
    reason = 'node controller (pid 4242) of the stack died'
    assert analyze_bag.main([str(bag), '--no-replay', '--failure', reason]) == 0
    summary = json.loads((bag / 'report' / 'summary.json').read_text())
    assert summary['failure'] == reason
    markdown = (bag / 'report' / 'summary.md').read_text().splitlines()
    assert markdown[2].startswith(f'**FLIGHT FAILED: {reason}**'), markdown[:4]
    assert capsys.readouterr().out.startswith(f'FLIGHT FAILED: {reason}\n')
    # Without --failure nothing says failed.
    assert analyze_bag.main([str(bag), '--no-replay']) == 0
    assert 'failure' not in json.loads((bag / 'report' / 'summary.json').read_text())
    assert 'FAILED' not in (bag / 'report' / 'summary.md').read_text()


def test_not_a_bag_exits_2(tmp_path):
    assert analyze_bag.main([str(tmp_path)]) == 2


def test_estimation_statistics_cover_the_flight_window_only():
    """Estimator errors count only while controller/reference flows (the flight): a held or
    falling vehicle before and after it (here: 1 m of error) must not enter them."""
    def topic(name, stamps_s, key, values):
        data = analyze_bag.TopicData(name=NS + name, msgtype='sensor_msgs/msg/JointState')
        for t_s, value in zip(stamps_s, values):
            data.bag_ns.append(int(round(t_s * 1e9)))
            data.stamp_ns.append(int(round(t_s * 1e9)))
            data.rows.append({key: float(value)})
        return data

    t = np.arange(0.0, 10.0, 0.01)
    in_flight = (t >= 3.0) & (t <= 7.0)
    error_m = np.where(in_flight, 0.01, 1.0)
    truth = topic('sim/truth/tether_state', t, 'position.link_length', np.full(t.size, 2.0))
    estimate = topic('tether/state', t, 'position.link_length', 2.0 + error_m)
    flight = t[in_flight]
    reference = topic('controller/reference', flight, 'position.link_length',
                      np.full(flight.size, 2.0))
    topics = {d.name: d for d in (truth, estimate, reference)}
    assert analyze_bag.flight_window(topics) == pytest.approx((3.0, 7.0))
    # With the autopilot's armed state: the window starts at the arming (a controller that
    # published references while it was still held before, then paused, is left out), and
    # the in-flight rates count only what came after.
    armed = topic('mavlink/armed', [0.0, 4.0], 'data', [0.0, 1.0])
    with_armed = {**topics, armed.name: armed}
    assert analyze_bag.flight_window(with_armed) == pytest.approx((4.0, 7.0))
    flight_rates = analyze_bag.analyze(with_armed).summary['flight_rates']
    assert flight_rates[NS + 'tether/state']['count'] == 301
    assert flight_rates[NS + 'tether/state']['mean_hz'] == pytest.approx(100.0)
    stats = analyze_bag.analyze(topics).summary['estimation']['position.link_length']
    assert stats['n'] == flight.size
    assert stats['max_abs'] == pytest.approx(0.01, abs=1e-12)
    # Without a reference the whole bag counts (and a note says so).
    result = analyze_bag.analyze({d.name: d for d in (truth, estimate)})
    assert result.summary['estimation']['position.link_length']['max_abs'] == pytest.approx(1.0)
    assert any('whole bag' in note for note in result.notes)


def test_armed_state_is_read_from_the_bag(tmp_path):
    """mavlink/armed (std_msgs/Bool, no header: bag time) read back from a real bag."""
    bag = tmp_path / 'armed'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection(NS + 'mavlink/armed', 'std_msgs/msg/Bool', typestore=TS)
        for t_ns, value in ((T0_NS, False), (T0_NS + 2_000_000_000, True)):
            msg = TS.types['std_msgs/msg/Bool'](data=value)
            writer.write(conn, t_ns, TS.serialize_cdr(msg, msg.__msgtype__))
    armed = analyze_bag.read_bag(bag)[NS + 'mavlink/armed']
    assert armed.values('data').tolist() == [0.0, 1.0]
    assert armed.times_s().tolist() == pytest.approx([T0_NS * 1e-9, T0_NS * 1e-9 + 2.0])
