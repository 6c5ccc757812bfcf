"""The shared node helpers in-process, and imu_ingest / recorder as real processes.

The node tests start ``python -m tethered_uav_ros.nodes.<name>`` with ``subprocess.Popen`` in
the isolated environment of ``conftest.isolated_ros_env`` (LOCALHOST discovery, a reserved
ROS_DOMAIN_ID) and observe them from an rclpy node inside the test process, which joins the
same domain. Every wait polls with a deadline; none of them is a timing assertion.
"""

from dataclasses import dataclass
import math
import os
from pathlib import Path
import signal
import subprocess
import time

import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import Reader
from sensor_msgs.msg import Imu, JointState, MagneticField
from std_msgs.msg import String

from ros_testing import NodeProcess, RosProbe, wait_until
from tethered_uav_ros.core.specs import NON_EMPTY, Rule, check_fields, param
from tethered_uav_ros.ros.device_thread import DeviceThread
from tethered_uav_ros.ros.diagnostics import OK, STALE, RateMeter, Staleness
from tethered_uav_ros.ros.messages import (MalformedMessage, joint_state, joint_values,
                                           seconds_to_stamp, stamp_to_seconds)
from tethered_uav_ros.ros.parameters import ParameterError, declare_config
from tethered_uav_ros.ros.qos import COMMAND, LATCHED, SENSOR

# Generous bounds for discovery and start-up on a loaded 2-core machine; the waits end as
# soon as their condition holds (typically 1-3 s), the bound only turns a hang into a failure.
START_TIMEOUT_S = 20.0
EXIT_TIMEOUT_S = 15.0
POLL_S = 0.05


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------

class Probe(RosProbe):
    """An in-process observer recording every diagnostics status."""

    def __init__(self) -> None:
        super().__init__('test_probe', START_TIMEOUT_S, POLL_S)
        self.record_diagnostics()


@pytest.fixture
def probe(isolated_ros_env):
    # isolated_ros_env has exported the domain id and LOCALHOST discovery to os.environ,
    # which rclpy.init reads, so the probe joins the nodes' domain.
    p = Probe()
    yield p
    p.close()


def imu_msg(stamp_s: float, accel, gyro, frame_id: str = 'imu_frd') -> Imu:
    msg = Imu()
    msg.header.stamp = seconds_to_stamp(stamp_s)
    msg.header.frame_id = frame_id
    msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = accel
    msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = gyro
    return msg


class ImuFeeder:
    """Publishes raw IMU messages with strictly increasing stamps (>= 10 ms apart) at the
    wall clock's time, which is the nodes' clock (they reject implausible stamps)."""

    def __init__(self, probe: Probe, accel=(1.0, 2.0, 3.0), gyro=(0.1, 0.2, 0.3)) -> None:
        self.pub = probe.node.create_publisher(Imu, 'mavlink/imu/raw', SENSOR)
        self.stamp_s = time.time()
        self.accel, self.gyro = accel, gyro
        self.frame_id = 'imu_frd'
        self.sent_stamps: set[tuple[int, int]] = set()
        self.sent = 0
        self._last_paced_s = -math.inf

    def paced(self) -> None:
        """Publish unless the last paced message is under 20 ms old (at most 50 Hz).

        Spin loops return early on every callback; unpaced, the feeder would flood the
        best-effort subscribers faster than a Python node drains them.
        """
        now = time.monotonic()
        if now - self._last_paced_s >= 0.02:
            self._last_paced_s = now
            self.publish()

    def publish(self, accel=None, gyro=None, stamp_s=None) -> None:
        if stamp_s is None:
            self.stamp_s = max(time.time(), self.stamp_s + 0.01)
            stamp_s = self.stamp_s
        msg = imu_msg(stamp_s, accel or self.accel, gyro or self.gyro, self.frame_id)
        self.sent_stamps.add((msg.header.stamp.sec, msg.header.stamp.nanosec))
        self.pub.publish(msg)
        self.sent += 1


IMU_PARAMS = """imu_ingest:
  ros__parameters:
    source_frame: flu
    frame_id: test_base_link
    calibration_duration_s: 0.0
    min_rate_hz: 1.0
    diagnostics_period_s: 0.1
"""


# --------------------------------------------------------------------------------------------
# common.py in-process
# --------------------------------------------------------------------------------------------

def test_qos_profiles_match_the_conventions():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    assert SENSOR.reliability is ReliabilityPolicy.BEST_EFFORT and SENSOR.depth == 5
    assert COMMAND.reliability is ReliabilityPolicy.RELIABLE and COMMAND.depth == 1
    assert COMMAND.durability is DurabilityPolicy.VOLATILE
    assert LATCHED.reliability is ReliabilityPolicy.RELIABLE and LATCHED.depth == 1
    assert LATCHED.durability is DurabilityPolicy.TRANSIENT_LOCAL


@dataclass(frozen=True)
class _Tunable:
    """Three parameters of a node, with their specs (declare_config's own test)."""

    gain: float = param(2.0, description='a gain', unit='1/s', min=0.5, max=10.0, tunable=True)
    mode: str = param('a', description='a mode', unit='name', choices=('a', 'b'), tunable=True)
    count: int = param(4, description='a count', unit='samples', min=0, max=100,
                       rules=(Rule('must be even', lambda v: v % 2 == 0),), tunable=True)

    def __post_init__(self) -> None:
        check_fields(self)


def test_declare_config_descriptor_and_runtime_rejection(probe):
    node = probe.node
    applied = []
    config = declare_config(node, _Tunable, apply=applied.append)
    assert (config.gain, config.mode, config.count) == (2.0, 'a', 4)
    descriptor = node.describe_parameter('gain')
    assert '[1/s]' in descriptor.description and not descriptor.read_only
    assert (descriptor.floating_point_range[0].from_value,
            descriptor.floating_point_range[0].to_value) == (0.5, 10.0)
    assert node.describe_parameter('count').integer_range[0].to_value == 100

    result = node.set_parameters([Parameter('mode', value='c')])[0]
    assert not result.successful
    assert result.reason == "mode='c': must be one of ['a', 'b']"
    result = node.set_parameters([Parameter('count', value=5)])[0]
    assert not result.successful and result.reason == 'count=5: must be even'
    assert not node.set_parameters([Parameter('gain', value=11.0)])[0].successful
    assert applied == []
    assert node.set_parameters([Parameter('count', value=6)])[0].successful
    assert node.get_parameter('count').value == 6 and applied[-1].count == 6


def test_device_thread_steps_survives_errors_and_stops(probe):
    steps, calls = [], {'n': 0}

    def step() -> None:
        calls['n'] += 1
        if calls['n'] == 3:
            raise OSError('emulated device fault')
        with loop.lock:
            steps.append(calls['n'])
        time.sleep(0.002)

    loop = DeviceThread(probe.node, 'device', step, error_pause_s=0.0)
    assert not loop.running
    loop.start()
    assert wait_until(lambda: len(steps) >= 10, 5.0)
    # The fault of step 3 is counted and the loop went on past it.
    assert loop.errors == 1 and 4 in steps and 3 not in steps
    loop.stop()
    assert not loop.running and loop.stopping
    ended_at = calls['n']
    time.sleep(0.05)
    assert calls['n'] == ended_at


def test_device_thread_wait_ends_at_stop(probe):
    waits = []

    def step() -> None:
        started = time.monotonic()
        stopped = loop.wait(30.0)
        waits.append((stopped, time.monotonic() - started))

    loop = DeviceThread(probe.node, 'device', step)
    assert not loop.wait(0.0)
    loop.start()
    time.sleep(0.1)
    loop.stop()
    assert not loop.running
    # The 30 s wait ended with the stop (bound: a loaded machine's scheduling, not 30 s).
    assert waits and waits[-1][0] and waits[-1][1] < 5.0


def test_device_thread_rejects_a_negative_error_pause(probe):
    with pytest.raises(ValueError, match='error_pause_s'):
        DeviceThread(probe.node, 'device', lambda: None, error_pause_s=-1.0)


@dataclass(frozen=True)
class _Names:
    names: tuple = param((), description='names', unit='text', ros_type='string_array')


@dataclass(frozen=True)
class _Required:
    topics: tuple = param((), description='topics', unit='names', ros_type='string_array',
                          rules=(Rule('must not be empty', len),))


@dataclass(frozen=True)
class _Named:
    name: str = param('', description='a name', unit='text', rules=(NON_EMPTY,))


def test_declare_config_rejects_an_invalid_default_with_parameter_error(probe):
    with pytest.raises(ParameterError) as info:
        declare_config(probe.node, _Named)
    error = info.value
    assert (error.name, error.value, error.rule) == ('name', '', 'must be a non-empty string')
    empty = declare_config(probe.node, _Names)
    assert empty.names == () and probe.node.get_parameter('names').value == []
    assert probe.node.describe_parameter('names').read_only
    with pytest.raises(ParameterError) as info:
        declare_config(probe.node, _Required)
    assert (list(info.value.value), info.value.rule) == ([], 'must not be empty')


def test_rate_meter_and_staleness_with_an_injected_clock():
    meter = RateMeter(window_s=2.0, clock=lambda: 0.0)
    for k in range(50):
        meter.tick(now_s=k * 0.1)                   # 10 Hz for 5 s
    # The window (2.9, 4.9] holds the ticks at 3.0 ... 4.9: 20 ticks / 2 s.
    assert meter.rate_hz(now_s=4.9) == pytest.approx(10.0)
    assert meter.rate_hz(now_s=100.0) == 0.0 and meter.count == 50
    stale = Staleness(timeout_s=0.5, clock=lambda: 0.0)
    assert stale.level(now_s=0.0) == STALE and stale.age_s(now_s=0.0) == math.inf
    stale.mark(now_s=1.0)
    assert stale.level(now_s=1.4) == OK and stale.level(now_s=1.6) == STALE


def test_joint_state_round_trip_and_malformed_messages():
    msg = joint_state(12.25, ['link_length', 'elevation'], position=[3.0, 0.5],
                      velocity=[0.1, -0.2])
    assert stamp_to_seconds(msg.header.stamp) == 12.25 and msg.effort.tolist() == []
    values = joint_values(msg, ['elevation'])
    assert values == {'elevation': (0.5, -0.2, None)}
    with pytest.raises(MalformedMessage, match='lacks names'):
        joint_values(msg, ['azimuth'])
    with pytest.raises(MalformedMessage, match='effort is empty'):
        joint_values(msg, ['elevation'], required=('effort',))
    bad = JointState(name=['a', 'b'], position=[1.0])
    with pytest.raises(MalformedMessage, match='1 values for 2 names'):
        joint_values(bad, ['a'])
    nan = joint_state(0.0, ['a'], position=[math.nan])
    with pytest.raises(MalformedMessage, match='not finite|nan'):
        joint_values(nan, ['a'])
    with pytest.raises(ValueError):
        joint_state(0.0, ['a', 'b'], position=[1.0])
    stamp = seconds_to_stamp(1.9999999999)
    assert (stamp.sec, stamp.nanosec) == (2, 0)


# --------------------------------------------------------------------------------------------
# imu_ingest as a process
# --------------------------------------------------------------------------------------------

def _imu_status(probe: Probe) -> dict[str, str]:
    return probe.diagnostics.get('imu_ingest: imu', {})


@pytest.mark.timeout(90)
def test_imu_ingest_converts_to_flu_rejects_bad_samples_and_stops_on_sigint(
        probe, isolated_ros_env, tmp_path, processes):
    node = NodeProcess('imu_ingest', isolated_ros_env, tmp_path, params_text=IMU_PARAMS)
    processes.append(node)
    feeder = ImuFeeder(probe)
    outputs: list[Imu] = []
    mags: list[MagneticField] = []
    probe.node.create_subscription(Imu, 'imu/data', outputs.append, SENSOR)
    probe.node.create_subscription(MagneticField, 'imu/mag', mags.append, SENSOR)
    mag_pub = probe.node.create_publisher(MagneticField, 'mavlink/imu/mag', SENSOR)

    # frame_id 'imu_frd' overrides source_frame=flu: the sample must be flipped to FLU.
    assert probe.spin_until(lambda: outputs, action=feeder.paced), node.stderr()
    out = outputs[-1]
    a, w = out.linear_acceleration, out.angular_velocity
    # The transport carries float64 unchanged and the flip is exact.
    np.testing.assert_allclose([a.x, a.y, a.z], [1.0, -2.0, -3.0], atol=1e-12)
    np.testing.assert_allclose([w.x, w.y, w.z], [0.1, -0.2, -0.3], atol=1e-12)
    assert out.header.frame_id == 'test_base_link'
    assert (out.header.stamp.sec, out.header.stamp.nanosec) in feeder.sent_stamps
    assert out.orientation_covariance[0] == -1.0
    assert out.linear_acceleration_covariance[0] > 0.0
    assert out.linear_acceleration_covariance[1] == 0.0

    # A frame_id without the '_frd' suffix follows source_frame (flu here): unchanged.
    feeder.frame_id = 'imu_link'
    outputs.clear()
    assert probe.spin_until(lambda: outputs and outputs[-1].linear_acceleration.y > 0.0,
                            action=feeder.paced)
    assert outputs[-1].linear_acceleration.y == 2.0

    def publish_mag():
        msg = MagneticField()
        msg.header.stamp = seconds_to_stamp(feeder.stamp_s)
        msg.header.frame_id = 'mag_frd'
        msg.magnetic_field.x, msg.magnetic_field.y, msg.magnetic_field.z = 2e-5, 1e-5, 4e-5
        mag_pub.publish(msg)
        feeder.paced()
    assert probe.spin_until(lambda: mags, action=publish_mag)
    field = mags[-1].magnetic_field
    np.testing.assert_allclose([field.x, field.y, field.z], [2e-5, -1e-5, -4e-5], atol=1e-18)

    # NaN samples (fresh stamps) and out-of-order samples (0.5 s before the last one, a
    # plausible age) until the node reports both causes; best effort may drop a sample, so
    # they are repeated.
    def publish_bad():
        feeder.publish(accel=(math.nan, 0.0, 9.8))
        feeder.publish(stamp_s=feeder.stamp_s - 0.5)

    def both_counted():
        status = _imu_status(probe)
        return (int(status.get('rejected_non_finite', 0)) >= 1
                and int(status.get('rejected_timestamp_order', 0)) >= 1)
    outputs.clear()
    assert probe.spin_until(both_counted, action=publish_bad), probe.diagnostics
    assert all(math.isfinite(m.linear_acceleration.x) for m in outputs)
    assert node.process.poll() is None

    # Still running and converting after the rejections.
    outputs.clear()
    assert probe.spin_until(lambda: outputs, action=feeder.paced)
    assert _imu_status(probe)['calibration'] == 'disabled'
    assert node.stop(signal.SIGINT, EXIT_TIMEOUT_S) == 0, node.stderr()


@pytest.mark.timeout(90)
def test_imu_ingest_drops_one_far_future_stamp_and_keeps_the_next_samples(
        probe, isolated_ros_env, tmp_path, processes):
    """One sample stamped 1 h ahead used to be accepted, and every later sample rejected as
    out of order until the clock caught up: the sensor was gone for an hour."""
    node = NodeProcess('imu_ingest', isolated_ros_env, tmp_path, params_text=IMU_PARAMS)
    processes.append(node)
    feeder = ImuFeeder(probe)
    outputs: list[Imu] = []
    probe.node.create_subscription(Imu, 'imu/data', outputs.append, SENSOR)
    assert probe.spin_until(lambda: outputs, action=feeder.paced), node.stderr()

    def future_counted() -> bool:
        return int(_imu_status(probe).get('stamps_in_future', 0)) >= 1

    # Repeated until counted (best effort may drop one); the feeder's stamps stay at now.
    assert probe.spin_until(future_counted, action=lambda: (
        feeder.publish(stamp_s=time.time() + 3600.0), feeder.paced())), probe.diagnostics
    outputs.clear()
    assert probe.spin_until(lambda: len(outputs) >= 5, action=feeder.paced), probe.diagnostics
    assert all(stamp_to_seconds(m.header.stamp) < time.time() + 1.0 for m in outputs)
    status = _imu_status(probe)
    assert int(status['rejected_timestamp_order']) == 0, status
    assert node.stop(signal.SIGINT, EXIT_TIMEOUT_S) == 0, node.stderr()


# --------------------------------------------------------------------------------------------
# recorder as a process
# --------------------------------------------------------------------------------------------

def _recorder_params(name: str, bag_path: Path) -> str:
    return f"""{name}:
  ros__parameters:
    bag_path: {bag_path}
    topics: [imu/data, mavlink/imu/raw, config/active]
    types: [sensor_msgs/msg/Imu, sensor_msgs/msg/Imu, std_msgs/msg/String]
    qos_overrides: ['config/active=latched']
    diagnostics_period_s: 0.1
"""


def _read_bag(path: Path) -> dict[str, list]:
    types = {'/imu/data': Imu, '/mavlink/imu/raw': Imu, '/config/active': String}
    messages: dict[str, list] = {topic: [] for topic in types}
    with Reader(path) as reader:
        for connection, t_ns, raw in reader.messages():
            messages[connection.topic].append(
                (t_ns, deserialize_message(raw, types[connection.topic])))
        counts = {c.topic: c.msgcount for c in reader.connections}
        durability = {c.topic: c.ext.offered_qos_profiles[0].durability.name
                      for c in reader.connections}
    assert counts == {topic: len(items) for topic, items in messages.items()}
    return messages, durability


@pytest.mark.timeout(120)
def test_recorder_writes_a_readable_bag_on_sigint_and_sigterm(
        probe, isolated_ros_env, tmp_path, processes):
    # A latched configuration published before the recorders start: only a transient-local
    # subscription (qos_overrides) receives it.
    config_pub = probe.node.create_publisher(String, 'config/active', LATCHED)
    config_pub.publish(String(data='cable.yaml'))
    imu_ingest = NodeProcess('imu_ingest', isolated_ros_env, tmp_path, params_text=IMU_PARAMS)
    processes.append(imu_ingest)
    bags = {'recorder_int': tmp_path / 'bag_int', 'recorder_term': tmp_path / 'bag_term'}
    recorders = {}
    for name, path in bags.items():
        recorders[name] = NodeProcess('recorder', isolated_ros_env, tmp_path,
                                      ('-r', f'__node:={name}'),
                                      params_text=_recorder_params(name, path), tag=name)
        processes.append(recorders[name])
    feeder = ImuFeeder(probe)
    wall_start_ns = time.time_ns()

    def counts(name):
        status = probe.diagnostics.get(f'{name}: bag', {})
        return [int(status.get(f'{topic} count', 0))
                for topic in ('/imu/data', '/mavlink/imu/raw', '/config/active')]

    def enough():
        # Five IMU messages each way and the latched configuration in each recorder.
        return all(min(counts(name)[:2]) >= 5 and counts(name)[2] >= 1 for name in recorders)
    assert probe.spin_until(enough, action=feeder.paced), {
        name: r.stderr() for name, r in recorders.items()}

    # Stop mid-stream: keep publishing while the signal is handled.
    reported = {name: counts(name) for name in recorders}
    for name, sig in (('recorder_int', signal.SIGINT), ('recorder_term', signal.SIGTERM)):
        recorders[name].process.send_signal(sig)
    assert probe.spin_until(lambda: all(r.process.poll() is not None
                                        for r in recorders.values()),
                            timeout_s=EXIT_TIMEOUT_S, action=feeder.paced)
    wall_end_ns = time.time_ns()
    assert imu_ingest.stop(signal.SIGINT, EXIT_TIMEOUT_S) == 0, imu_ingest.stderr()
    for name, recorder in recorders.items():
        assert recorder.process.returncode == 0, recorder.stderr()

        messages, durability = _read_bag(bags[name])
        # Nothing lost: the bag holds at least what the node had counted before the signal.
        bag_counts = [len(messages[t]) for t in ('/imu/data', '/mavlink/imu/raw',
                                                 '/config/active')]
        assert all(b >= r for b, r in zip(bag_counts, reported[name])), (bag_counts, reported)
        assert [m.data for _, m in messages['/config/active']] == ['cable.yaml']
        assert durability['/config/active'] == 'TRANSIENT_LOCAL'
        assert durability['/imu/data'] == 'VOLATILE'
        raw = messages['/mavlink/imu/raw'][-1][1]
        assert raw.header.frame_id == 'imu_frd' and raw.linear_acceleration.y == 2.0
        flu = messages['/imu/data'][-1][1]
        assert flu.header.frame_id == 'test_base_link' and flu.linear_acceleration.y == -2.0
        stamps = [t for _, items in messages.items() for t, _ in items]
        # Receive times come from the recorder's (system) clock during this test.
        assert all(wall_start_ns - 5e9 <= t <= wall_end_ns for t in stamps)
        assert (bags[name] / 'metadata.yaml').exists()
        print(f'{name}: bag counts {bag_counts}, reported before the signal '
              f'{reported[name]}, raw messages sent {feeder.sent}')
        assert list(bags[name].glob('*.mcap'))


# --------------------------------------------------------------------------------------------
# invalid parameters
# --------------------------------------------------------------------------------------------

@pytest.mark.timeout(60)
@pytest.mark.parametrize('module, params, expected', [
    ('imu_ingest', 'imu_ingest:\n  ros__parameters:\n    accel_range_m_s2: -5.0\n',
     'invalid parameter accel_range_m_s2=-5.0: must lie in [1.0, 2000.0]'),
    ('imu_ingest', 'imu_ingest:\n  ros__parameters:\n    gyro_range_rad_s: 30\n',
     'invalid parameter gyro_range_rad_s=30: must be a double'),
    ('imu_ingest', 'imu_ingest:\n  ros__parameters:\n    min_rate_hz: 500.0\n'
     '    max_rate_hz: 400.0\n',
     'invalid parameter min_rate_hz=500.0: must be < max_rate_hz=400.0'),
    ('recorder', 'recorder:\n  ros__parameters:\n    bag_path: BAG\n    topics: [a, b]\n'
     '    types: [std_msgs/msg/String]\n',
     "invalid parameter types=['std_msgs/msg/String']: must have one type per topic"),
])
def test_invalid_params_file_exits_with_code_2_naming_parameter_value_and_rule(
        isolated_ros_env, tmp_path, processes, module, params, expected):
    params = params.replace('BAG', str(tmp_path / 'bag'))
    node = NodeProcess(module, isolated_ros_env, tmp_path, params_text=params)
    processes.append(node)
    try:
        code = node.process.wait(timeout=START_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f'{module} kept running with an invalid params file')
    assert code == 2
    stderr = node.stderr()
    assert 'FATAL' in stderr and expected in stderr and 'Fix it in the params file' in stderr
    assert not os.path.exists(tmp_path / 'bag')
