"""The estimator and controller nodes as real processes on an isolated ROS domain.

Each node is started as ``python -m tethered_uav_ros.nodes.<name>`` with a params file built
from ``config/cable.yaml`` plus its node block, and driven from an in-process rclpy node with
synthetic, consistent inputs: a static hover of the tethered vehicle (link ``q = (2.0, 0.8,
0.1)``, tension 5 N, yaw 0.3 rad) above a platform that is displaced and yawed (so a frame
mix-up changes the numbers). Every wait polls with a deadline (the bound turns a hang into a
failure); nothing asserts on timing.
"""

from collections import Counter
import math
from pathlib import Path
import subprocess
import sys
import time

from builtin_interfaces.msg import Time
from geometry_msgs.msg import AccelStamped, TwistStamped
from nav_msgs.msg import Odometry
import numpy as np
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
import yaml
from sensor_msgs.msg import Imu, JointState, MagneticField
from std_msgs.msg import Bool
from std_srvs.srv import SetBool

from ros_testing import NodeProcess, RosProbe
from tethered_uav_ros.core.frames import (E3, link_direction, rot_z,
                                          rotation_from_quaternion_xyzw,
                                          rotation_from_thrust_axis_and_yaw)
from tethered_uav_ros.core.model import TetherState, vehicle_position_w
from tethered_uav_ros.core.params import config_path, load_params_document
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.estimation.hgo import DEFAULT_MAGNETIC_FIELD_ENU_T
from tethered_uav_ros.control.supervisor import StateEstimate
from tethered_uav_ros.ros.diagnostics import ERROR
from tethered_uav_ros.ros.messages import joint_state, stamp_to_seconds
from tethered_uav_ros.ros.qos import COMMAND, LATCHED, SENSOR
from tethered_uav_ros.nodes.conversions import (compensator_joint_state, platform_accel,
                                                platform_odometry, platform_state_from_msgs,
                                                tether_joint_state, tether_state_from_msg,
                                                vehicle_odometry)

REPO_ROOT = Path(__file__).resolve().parents[1]
# Bounds for discovery, start-up (the DFL builds its CasADi model, ~1-3 s) and exit on a
# loaded 2-core machine; the waits end as soon as their condition holds.
START_TIMEOUT_S = 30.0
WAIT_S = 15.0
EXIT_TIMEOUT_S = 15.0
POLL_S = 0.02

# The hover: static equilibrium of (4.10) with the thrust F = m g e3 + f_L d_W (4.21).
G, MASS = 9.80665, 1.5
Q = np.array([2.0, 0.8, 0.1])
LINK_FORCE_N = 5.0
YAW = 0.3
PLATFORM = PlatformState.static(position_w=[0.3, -0.2, 0.1], rotation_wc=rot_z(0.2))
D_W = PLATFORM.rotation_wc @ link_direction(Q[1], Q[2])
THRUST_VECTOR = MASS * G * E3 + LINK_FORCE_N * D_W
THRUST_N = float(np.linalg.norm(THRUST_VECTOR))
R_R = rotation_from_thrust_axis_and_yaw(THRUST_VECTOR / THRUST_N, YAW)
STATE = TetherState(q=Q, q_dot=np.zeros(3), rotation_wr=R_R, omega_r=np.zeros(3))
SPECIFIC_FORCE_FLU = R_R.T @ (G * E3)
MAG_FLU = R_R.T @ np.array(DEFAULT_MAGNETIC_FIELD_ENU_T)
# At the exact equilibrium the observers and the controller only see rounding errors; 1e-6
# (rad, m, N) is far above float64 rounding and far below any modelling error.
EXACT_TOL = 1e-6

ESTIMATOR_BLOCK = """
estimator:
  ros__parameters:
    publish_rate_hz: 50.0
    diagnostics_period_s: 0.2
    stamp_limits:                # the sensors' clock of these tests advances with the pacing,
      max_age_s: 1.0e6           # not with the wall clock: plausible stamps are not the
      max_future_s: 1.0e6        # subject here
    stale_timeout:
      imu_s: 0.5
      winch_s: 0.5
      gimbal_s: 0.5
      platform_s: 1.0
"""
CONTROLLER_BLOCK = """
controller:
  ros__parameters:
    controller: dfl
    output: a
    rate_hz: 50.0
    transition_duration_s: 1.0
    stale_hold_s: 0.5
    diagnostics_period_s: 0.2
    stamp_limits:                # the sensors' clock of these tests advances with the pacing,
      max_age_s: 1.0e6           # not with the wall clock: plausible stamps are not the
      max_future_s: 1.0e6        # subject here
    stale_timeout:
      estimate_s: 0.5
      platform_s: 1.0
"""


def params_text(block: str) -> str:
    return yaml.safe_dump(load_params_document(config_path('cable'))) + block


class Probe(RosProbe):
    """An in-process observer; keeps what it receives by topic, and every diagnostics status."""

    def __init__(self) -> None:
        super().__init__('test_probe', WAIT_S, POLL_S, ready_s=START_TIMEOUT_S)
        self.received: dict[str, list] = {}
        self.record_diagnostics()

    def listen(self, msg_type, topic: str, qos) -> list:
        store = self.received.setdefault(topic, [])
        self.node.create_subscription(msg_type, topic, store.append, qos)
        return store


@pytest.fixture
def probe(isolated_ros_env):
    p = Probe()
    yield p
    p.close()


class Feeder:
    """Publishes the hover's inputs, paced to at most 50 Hz, stamped with the probe's clock."""

    def __init__(self, probe: Probe, sensors: bool, estimate: bool) -> None:
        node = probe.node
        self.node = node
        self.sensors, self.estimate = sensors, estimate
        self.imu_enabled = True
        self.pubs = {
            'imu': node.create_publisher(Imu, 'imu/data', SENSOR),
            'mag': node.create_publisher(MagneticField, 'imu/mag', SENSOR),
            'winch': node.create_publisher(JointState, 'winch/joint_state', SENSOR),
            'gimbal': node.create_publisher(JointState, 'gimbal/joint_state', SENSOR),
            'platform': node.create_publisher(Odometry, 'platform/odom', SENSOR),
            'accel': node.create_publisher(AccelStamped, 'platform/accel', SENSOR),
            'inputs': node.create_publisher(JointState, 'controller/compensator', COMMAND),
            'tether': node.create_publisher(JointState, 'tether/state', SENSOR),
            'vehicle': node.create_publisher(Odometry, 'vehicle/odom', SENSOR)}
        self.sent_stamps: set[float] = set()
        self._last = -math.inf

    def paced(self) -> None:
        now = time.monotonic()
        if now - self._last >= 0.02:
            self._last = now
            self.publish()

    def publish(self, stamp=None) -> None:
        """One sample of every enabled input, stamped ``stamp`` (default: the clock now)."""
        if stamp is None:
            stamp = self.node.get_clock().now().to_msg()
        pubs = self.pubs
        pubs['platform'].publish(platform_odometry(stamp, PLATFORM, 'odom', 'platform'))
        pubs['accel'].publish(platform_accel(stamp, PLATFORM, 'platform'))
        if self.sensors:
            if self.imu_enabled:
                imu = Imu()
                imu.header.stamp = stamp
                a, w = imu.linear_acceleration, imu.angular_velocity
                a.x, a.y, a.z = SPECIFIC_FORCE_FLU
                w.x, w.y, w.z = 0.0, 0.0, 0.0
                pubs['imu'].publish(imu)
            mag = MagneticField()
            mag.header.stamp = stamp
            mag.magnetic_field.x, mag.magnetic_field.y, mag.magnetic_field.z = MAG_FLU
            pubs['mag'].publish(mag)
            pubs['winch'].publish(joint_state(stamp, ['link_length'], [Q[0]], [0.0]))
            pubs['gimbal'].publish(joint_state(stamp, ['elevation', 'azimuth'], Q[1:]))
            pubs['inputs'].publish(compensator_joint_state(stamp, THRUST_N, 0.0,
                                                           -LINK_FORCE_N, 0.0))
        if self.estimate:
            pubs['tether'].publish(tether_joint_state(stamp, STATE, LINK_FORCE_N))
            pubs['vehicle'].publish(vehicle_odometry(stamp, STATE, PLATFORM, 'odom',
                                                     'base_link'))
            self.sent_stamps.add(stamp_to_seconds(stamp))


class StampClock:
    """Synthetic stamps ``k * period_ms`` after a whole second of the probe's clock.

    Whole milliseconds survive the nodes' float-seconds round trip (the error is ~0.1 us),
    so :meth:`index` maps a received stamp back to its ``k`` exactly.
    """

    def __init__(self, probe: Probe, period_ms: int) -> None:
        self.base_sec = probe.node.get_clock().now().to_msg().sec
        self.period_ms = period_ms
        self.k = 0

    def next(self) -> Time:
        ms = self.k * self.period_ms
        self.k += 1
        return Time(sec=self.base_sec + ms // 1000, nanosec=(ms % 1000) * 1_000_000)

    def index(self, stamp: Time) -> float:
        """``k`` of ``stamp`` (fractional for a stamp off this clock's grid)."""
        ms = round((stamp.sec - self.base_sec) * 1000 + stamp.nanosec / 1e6, 3)
        return ms / self.period_ms


class Pacer:
    """Calls ``action`` at most once per ``period_s`` of wall time (from spin_until)."""

    def __init__(self, period_s: float, action) -> None:
        self.period_s, self.action = period_s, action
        self._last = -math.inf

    def __call__(self) -> None:
        now = time.monotonic()
        if now - self._last >= self.period_s:
            self._last = now
            self.action()


def status(probe: Probe, name: str) -> dict:
    return probe.diagnostics.get(name, {})


def test_estimator_hover_malformed_stale_and_sigint(probe, processes, isolated_ros_env,
                                                    tmp_path):
    node = NodeProcess('estimator', isolated_ros_env, tmp_path,
                       params_text=params_text(ESTIMATOR_BLOCK))
    processes.append(node)
    tether = probe.listen(JointState, 'tether/state', SENSOR)
    odom = probe.listen(Odometry, 'vehicle/odom', SENSOR)
    feeder = Feeder(probe, sensors=True, estimate=False)
    assert probe.spin_until(lambda: len(tether) > 20 and len(odom) > 20, START_TIMEOUT_S,
                            feeder.paced), node.stderr()

    last = tether[-1]
    assert list(last.name[:3]) == ['link_length', 'elevation', 'azimuth']
    np.testing.assert_allclose(last.position[:3], Q, atol=EXACT_TOL)
    np.testing.assert_allclose(last.velocity[:3], np.zeros(3), atol=EXACT_TOL)
    assert last.effort[0] == pytest.approx(LINK_FORCE_N, abs=EXACT_TOL)
    # The one estimate message carries the whole state (the controller reads only it).
    state, link_force = tether_state_from_msg(last)
    np.testing.assert_allclose(state.rotation_wr, R_R, atol=EXACT_TOL)
    np.testing.assert_allclose(state.omega_r, np.zeros(3), atol=EXACT_TOL)
    vehicle = odom[-1]
    assert (vehicle.header.frame_id, vehicle.child_frame_id) == ('odom', 'base_link')
    p, q = vehicle.pose.pose.position, vehicle.pose.pose.orientation
    np.testing.assert_allclose([p.x, p.y, p.z], vehicle_position_w(Q, PLATFORM), atol=EXACT_TOL)
    np.testing.assert_allclose(rotation_from_quaternion_xyzw([q.x, q.y, q.z, q.w]), R_R,
                               atol=EXACT_TOL)
    # Published as a pair with one stamp (the probe may already hold the next tether/state).
    assert any(t.header.stamp == vehicle.header.stamp for t in tether[-5:])

    # Malformed inputs are counted and dropped; the node keeps publishing.
    bad_gimbal = joint_state(probe.node.get_clock().now().to_msg(), ['elevation'], [0.8])
    feeder.pubs['gimbal'].publish(bad_gimbal)
    bad_imu = Imu()
    bad_imu.header.stamp = probe.node.get_clock().now().to_msg()
    bad_imu.linear_acceleration.x = math.nan
    feeder.pubs['imu'].publish(bad_imu)

    def malformed_counted() -> bool:
        values = status(probe, 'estimator: inputs')
        return (int(values.get('gimbal_malformed', 0)) >= 1
                and int(values.get('imu_malformed', 0)) >= 1)

    assert probe.spin_until(malformed_counted, WAIT_S, feeder.paced), probe.diagnostics
    count = len(tether)
    assert probe.spin_until(lambda: len(tether) > count + 5, WAIT_S, feeder.paced)
    assert node.process.poll() is None
    assert status(probe, 'estimator: estimate')['converged'] == 'True'

    # Stale IMU: tether/state stops and diagnostics report it.
    feeder.imu_enabled = False

    def reported_stale() -> bool:
        estimate = status(probe, 'estimator: estimate')
        return (estimate.get('_level') == str(ERROR) and 'imu' in estimate['_message']
                and status(probe, 'estimator: inputs').get('_level') == '3')

    assert probe.spin_until(reported_stale, WAIT_S, feeder.paced), probe.diagnostics
    probe.spin_until(lambda: False, 0.1, feeder.paced)  # drain messages already in flight
    count = len(tether)
    assert not probe.spin_until(lambda: len(tether) > count, 0.5, feeder.paced)
    feeder.imu_enabled = True
    assert probe.spin_until(lambda: len(tether) > count, WAIT_S, feeder.paced)

    assert node.stop(timeout_s=EXIT_TIMEOUT_S) == 0, node.stderr()[-3000:]


def test_controller_engage_commands_references_safe_hold_and_resume(
        probe, processes, isolated_ros_env, tmp_path):
    node = NodeProcess('controller', isolated_ros_env, tmp_path,
                       params_text=params_text(CONTROLLER_BLOCK))
    processes.append(node)
    commands = probe.listen(TwistStamped, 'cmd/body_rate_thrust', COMMAND)
    winch = probe.listen(JointState, 'winch/command', COMMAND)
    compensator = probe.listen(JointState, 'controller/compensator', SENSOR)
    reference = probe.listen(JointState, 'controller/reference', SENSOR)
    engage = probe.node.create_client(SetBool, 'controller/engage')
    setpoint = probe.node.create_publisher(JointState, 'reference/setpoint', COMMAND)
    feeder = Feeder(probe, sensors=False, estimate=True)

    # Without an estimate the engage request is refused and nothing is commanded.
    result = probe.call(engage, SetBool.Request(data=True))
    assert not result.success and 'estimate' in result.message
    assert commands == []

    assert probe.spin_until(lambda: len(feeder.sent_stamps) > 10, WAIT_S, feeder.paced)
    result = probe.call(engage, SetBool.Request(data=True), feeder.paced)
    assert result.success, result.message
    assert probe.spin_until(lambda: len(commands) > 10 and winch and compensator, WAIT_S,
                            feeder.paced), node.stderr()
    command = commands[-1]
    # Exact equilibrium and exact state: the DFL keeps the hover thrust with zero rates.
    assert command.twist.linear.z == pytest.approx(THRUST_N, abs=1e-3)
    np.testing.assert_allclose([command.twist.angular.x, command.twist.angular.y,
                                command.twist.angular.z], np.zeros(3), atol=1e-3)
    assert stamp_to_seconds(command.header.stamp) in feeder.sent_stamps
    assert list(winch[-1].name) == ['link_length']
    assert winch[-1].effort[0] == pytest.approx(-LINK_FORCE_N, abs=1e-3)
    assert list(compensator[-1].name) == ['thrust', 'winch_force']

    # An infeasible setpoint (tension above link.force_max = 30 N) is rejected with its reason.
    setpoint.publish(JointState(name=['link_force'], position=[40.0]))
    assert probe.spin_until(lambda: 'link_force_max' in status(
        probe, 'controller: control').get('last_rejection', ''), WAIT_S, feeder.paced), \
        probe.diagnostics
    assert 'link_force_max' in node.stderr()
    # A malformed one is counted; a feasible one moves the reference.
    setpoint.publish(JointState(name=['bogus'], position=[1.0]))
    assert probe.spin_until(lambda: status(probe, 'controller: inputs').get(
        'malformed_reference/setpoint') == '1', WAIT_S, feeder.paced)
    setpoint.publish(JointState(name=['link_length', 'yaw'], position=[2.3, math.nan]))
    assert probe.spin_until(lambda: reference and reference[-1].position[0] > Q[0] + 1e-3,
                            WAIT_S, feeder.paced), node.stderr()
    assert reference[-1].position[4] == pytest.approx(YAW, abs=EXACT_TOL)
    rejected = status(probe, 'controller: control')['rejected_references']

    # Stale estimate (armed: no mavlink/armed publisher): the safe hold, streamed by the
    # watchdog for as long as the estimate stays away, with zero rates; it blends from the
    # last thrust to the quasi-static thrust of the last estimate with the last link-force
    # feed-forward (5 N): at this exact equilibrium THRUST_N, the winch holding -5 N.
    watchdog_steps = int(status(probe, 'controller: control')['watchdog_steps'])
    feeder.estimate = False
    start = len(commands)

    def holding() -> int | None:
        for k in range(max(start, 1), len(commands)):
            w = commands[k].twist.angular
            if (w.x, w.y, w.z) == (0.0, 0.0, 0.0):
                return k
        return None

    assert probe.spin_until(lambda: holding() is not None, WAIT_S, feeder.paced)
    k = holding()
    # The hold starts at the last tracking thrust; 0.05 N allows for one lost command (the
    # thrust moves by less than that per 20 ms period in the 1 s transition).
    assert commands[k].twist.linear.z == pytest.approx(commands[k - 1].twist.linear.z, abs=0.05)
    assert probe.spin_until(lambda: status(probe, 'controller: control').get('mode')
                            == 'safe_hold', WAIT_S, feeder.paced), probe.diagnostics
    control = status(probe, 'controller: control')
    assert control['_level'] == str(ERROR) and 'no fresh estimate' in control['_message']
    assert control['rejected_references'] == rejected
    assert int(control['watchdog_steps']) > watchdog_steps
    # Unlike the old stop after stale_hold_s, the hold keeps streaming (PX4 stays in OFFBOARD)
    # and reaches the hold values after safe_hold.blend_s (0.5 s).
    count = len(commands)
    assert probe.spin_until(lambda: len(commands) > count + 10, WAIT_S, feeder.paced)
    probe.spin_until(lambda: False, 0.6, feeder.paced)
    held = commands[-1]
    assert held.twist.linear.z == pytest.approx(THRUST_N, abs=1e-6)
    assert (held.twist.angular.x, held.twist.angular.y, held.twist.angular.z) == (0.0, 0.0, 0.0)
    assert winch[-1].effort[0] == pytest.approx(-LINK_FORCE_N, abs=1e-6)

    # Estimates again: tracking resumes without a new engage, the thrust continues from the
    # hold, and the reference restarts at the outputs as estimated (link_length 2.0) on its way
    # back to the setpoint (2.3).
    hold_count, reference_count = len(commands), len(reference)
    feeder.estimate = True
    assert probe.spin_until(lambda: status(probe, 'controller: control').get('mode')
                            == 'tracking', WAIT_S, feeder.paced), probe.diagnostics
    assert probe.spin_until(lambda: len(reference) > reference_count + 5, WAIT_S, feeder.paced)
    resumed = reference[reference_count]
    assert resumed.position[0] == pytest.approx(Q[0], abs=1e-3)
    assert reference[-1].position[0] > resumed.position[0]
    # The hold is stamped with the last estimate; the first newer stamp is the first step.
    first_tracking = next(c for c in commands[hold_count:] if stamp_to_seconds(c.header.stamp)
                          > stamp_to_seconds(held.header.stamp))
    assert first_tracking.twist.linear.z == pytest.approx(THRUST_N, abs=1e-3)
    assert 'tracking resumed without a new engage' in node.stderr()
    result = probe.call(engage, SetBool.Request(data=False), feeder.paced)
    assert result.success
    probe.spin_until(lambda: False, 0.2, feeder.paced)  # commands already in flight
    count = len(commands)
    assert not probe.spin_until(lambda: len(commands) > count, 0.5, feeder.paced)

    assert node.stop(timeout_s=EXIT_TIMEOUT_S) == 0, node.stderr()[-3000:]


def test_estimator_publishes_on_imu_samples_at_publish_rate(probe, processes,
                                                            isolated_ros_env, tmp_path):
    """IMU at 100 Hz (stamps 10 ms apart) -> tether/state at 50 Hz on IMU stamps, no timer.

    Each round publishes every input for stamp ``k`` (the IMU first, so the IMU sample is the
    newest one when it arrives). A warm-up feeds only even ``k``, so publishing (at least 15 ms
    after the last published stamp) starts on an even stamp; then both ``k`` are fed, odd
    before even. Every estimate must carry an IMU stamp, two apart (odd after a lost sample).
    """
    node = NodeProcess('estimator', isolated_ros_env, tmp_path,
                       params_text=params_text(ESTIMATOR_BLOCK))
    processes.append(node)
    tether = probe.listen(JointState, 'tether/state', SENSOR)
    feeder = Feeder(probe, sensors=True, estimate=False)
    clock = StampClock(probe, period_ms=10)

    def even_only() -> None:
        clock.k += clock.k % 2
        feeder.publish(clock.next())
        clock.k += 1

    assert probe.spin_until(lambda: int(status(probe, 'estimator: estimate').get(
        'published', 0)) > 5, START_TIMEOUT_S, Pacer(0.02, even_only)), node.stderr()
    # Start-up may need the watchdog (a due IMU sample withheld until every input arrived).
    by_watchdog = status(probe, 'estimator: estimate')['published_by_watchdog']

    def both() -> None:
        clock.k += clock.k % 2 == 0
        feeder.publish(clock.next())
        feeder.publish(clock.next())

    start = len(tether)
    assert probe.spin_until(lambda: len(tether) > start + 40, WAIT_S, Pacer(0.02, both))
    indices = [clock.index(msg.header.stamp) for msg in tether[start:]]
    assert all(k == int(k) for k in indices), indices
    # One estimate per two IMU samples: 50 Hz. Never one apart (100 Hz); a lost sample makes
    # one step 3 or 4, the median stays 2 (a 25 Hz output would give 4).
    steps = np.diff(indices)
    assert np.all(steps >= 2) and np.median(steps) == 2.0, indices
    assert probe.spin_until(lambda: int(status(probe, 'estimator: estimate').get(
        'published', 0)) > start + 40, WAIT_S, Pacer(0.02, both))
    assert status(probe, 'estimator: estimate')['published_by_watchdog'] == by_watchdog

    # Without the IMU (fresh until its 0.5 s timeout) the watchdog publishes the estimate
    # predicted to the newest encoder sample.
    feeder.imu_enabled = False
    assert probe.spin_until(lambda: int(status(probe, 'estimator: estimate').get(
        'published_by_watchdog', 0)) >= 1, WAIT_S, Pacer(0.02, both)), probe.diagnostics
    # SIGINT while messages are still being taken can end rclpy with an error (exit 1, a
    # shutdown race outside the node's code): let the last ones drain first.
    probe.spin_until(lambda: False, 0.3)
    assert node.stop(timeout_s=EXIT_TIMEOUT_S) == 0, node.stderr()[-3000:]


BRIDGING_BLOCK = """
estimator:
  ros__parameters:
    publish_rate_hz: 50.0
    diagnostics_period_s: 0.2
    stamp_limits:                # the sensors' clock of these tests advances with the pacing,
      max_age_s: 1.0e6           # not with the wall clock: plausible stamps are not the
      max_future_s: 1.0e6        # subject here
    gap_horizon_s: 1.5
    stale_timeout:
      imu_s: 0.1
      winch_s: 0.5
      gimbal_s: 0.5
      platform_s: 1.0
"""


def test_estimator_bridges_an_imu_gap_then_withholds_and_reports_it_on_health(
        probe, processes, isolated_ros_env, tmp_path):
    """The estimator's rungs of the ladder as a process: bridged, nominal again, withheld.

    The IMU stops while the encoders go on: after stale_timeout.imu_s (0.1 s) the estimate
    is still published (by the watchdog, at the encoders' stamps) and estimator/health says
    degraded by the imu; the IMU back: nominal; the IMU away longer than gap_horizon_s
    (1.5 s): nothing is published and health says withheld.
    """
    from diagnostic_msgs.msg import DiagnosticArray

    from tethered_uav_ros.nodes.conversions import health_from_msg

    node = NodeProcess('estimator', isolated_ros_env, tmp_path,
                       params_text=params_text(BRIDGING_BLOCK))
    processes.append(node)
    tether = probe.listen(JointState, 'tether/state', SENSOR)
    health = probe.listen(DiagnosticArray, 'estimator/health', LATCHED)
    feeder = Feeder(probe, sensors=True, estimate=False)

    def quality() -> tuple:
        return health_from_msg(health[-1])[1:] if health else ()

    assert probe.spin_until(lambda: len(tether) > 10 and quality() == ('nominal', ()),
                            START_TIMEOUT_S, feeder.paced), node.stderr()
    by_watchdog = int(status(probe, 'estimator: estimate').get('published_by_watchdog', 0))
    feeder.imu_enabled = False
    assert probe.spin_until(lambda: quality() == ('degraded', ('imu',)), WAIT_S,
                            feeder.paced), (health[-3:], node.stderr()[-2000:])
    count = len(tether)
    # Bridged: the watchdog goes on publishing (the encoders' stamps carry it).
    assert probe.spin_until(lambda: len(tether) > count + 10, WAIT_S, feeder.paced)
    assert int(status(probe, 'estimator: estimate').get('published_by_watchdog', 0)) \
        > by_watchdog
    assert status(probe, 'estimator: estimate').get('quality') in ('degraded', None)
    feeder.imu_enabled = True
    assert probe.spin_until(lambda: quality() == ('nominal', ()), WAIT_S, feeder.paced)
    feeder.imu_enabled = False
    assert probe.spin_until(lambda: quality()[:1] == ('withheld',), WAIT_S, feeder.paced), \
        health[-3:]
    probe.spin_until(lambda: False, 0.2, feeder.paced)  # drain messages already in flight
    count = len(tether)
    assert not probe.spin_until(lambda: len(tether) > count, 0.5, feeder.paced)
    feeder.imu_enabled = True
    assert probe.spin_until(lambda: len(tether) > count + 5, WAIT_S, feeder.paced)
    assert 'estimate degraded' in node.stderr() and 'estimate withheld' in node.stderr()
    probe.spin_until(lambda: False, 0.3)
    assert node.stop(timeout_s=EXIT_TIMEOUT_S) == 0, node.stderr()[-3000:]


def test_controller_steps_on_estimates_at_most_at_rate_hz(probe, processes,
                                                          isolated_ros_env, tmp_path):
    """Commands follow the estimates (their stamps); no watchdog step while they are fresh.

    Estimate stamps are 10 ms apart (``k``); ``rate_hz`` is 50 Hz, so the controller steps
    on every other estimate and its ``dt`` is 20 ms; at 40 ms between estimates ``dt``
    follows the estimator to 40 ms.
    """
    node = NodeProcess('controller', isolated_ros_env, tmp_path,
                       params_text=params_text(CONTROLLER_BLOCK))
    processes.append(node)
    commands = probe.listen(TwistStamped, 'cmd/body_rate_thrust', COMMAND)
    engage = probe.node.create_client(SetBool, 'controller/engage')
    armed = probe.node.create_publisher(Bool, 'mavlink/armed', LATCHED)
    armed.publish(Bool(data=False))
    feeder = Feeder(probe, sensors=False, estimate=True)
    clock = StampClock(probe, period_ms=10)

    def every(step: int):
        def action() -> None:
            clock.k += -clock.k % step
            feeder.publish(clock.next())
        return action

    # Pre-arm hold with an estimate every 100 ms of wall time (fresh: stale_timeout 0.5 s):
    # one hold command per estimate, stamped with it; the watchdog never steps in between
    # (extra steps on an old estimate would feed an overload, issue 10).
    slow = Pacer(0.1, every(2))
    assert probe.spin_until(lambda: status(probe, 'controller: inputs').get('_level') == '0',
                            START_TIMEOUT_S, slow), node.stderr()
    result = probe.call(engage, SetBool.Request(data=True), slow)
    assert result.success, result.message
    assert probe.spin_until(lambda: len(commands) > 12, WAIT_S, slow), node.stderr()
    hold = list(commands)
    for command in hold:
        assert command.twist.linear.z == pytest.approx(MASS * G, abs=EXACT_TOL)
        w = command.twist.angular
        assert (w.x, w.y, w.z) == (0.0, 0.0, 0.0)
    stamps = [clock.index(command.header.stamp) for command in hold]
    assert set(stamps) <= set(range(clock.k)) and len(set(stamps)) == len(stamps), stamps
    assert probe.spin_until(lambda: 'watchdog_steps' in status(probe, 'controller: control'),
                            WAIT_S, slow)
    assert status(probe, 'controller: control')['watchdog_steps'] == '0'

    # Armed, estimates at 100 Hz (odd then even k every 20 ms): tracking steps on every other
    # one (one 10 ms after the last step is < 0.75 / rate_hz: skipped).
    armed.publish(Bool(data=True))
    both = Pacer(0.02, lambda: (feeder.publish(clock.next()), feeder.publish(clock.next())))
    clock.k += clock.k % 2 == 0
    first = clock.k
    count = len(commands)
    assert probe.spin_until(lambda: len(commands) > count + 40, WAIT_S, both), node.stderr()
    tracked = sorted({clock.index(c.header.stamp) for c in commands
                      if clock.index(c.header.stamp) >= first})
    assert len(tracked) > 10 and all(k == int(k) for k in tracked), tracked
    # Two apart, or three after a lost estimate (then the odd one is used).
    steps = np.diff(tracked)
    assert np.all(steps >= 2) and np.median(steps) == 2.0, tracked
    # dt = 20 ms; a lost estimate adds 0.1 x 10 ms, decaying: 2 ms allows two in a row.
    assert float(status(probe, 'controller: control')['dt_s']) == pytest.approx(0.02, abs=2e-3)

    # An estimate every 40 ms of stamp time: dt, the mean interval, goes to 40 ms.
    assert probe.spin_until(lambda: float(status(probe, 'controller: control').get(
        'dt_s', 0.0)) > 0.035, WAIT_S, Pacer(0.04, every(4))), probe.diagnostics
    assert float(status(probe, 'controller: control')['dt_s']) <= 0.04 + 1e-6
    # SIGINT while messages are still being taken can end rclpy with an error (exit 1, a
    # shutdown race outside the node's code): let the last ones drain first.
    probe.spin_until(lambda: False, 0.3)
    assert node.stop(timeout_s=EXIT_TIMEOUT_S) == 0, node.stderr()[-3000:]


def test_broken_params_exit_2_naming_parameter_value_and_rule(isolated_ros_env, processes,
                                                              tmp_path):
    controller = NodeProcess('controller', isolated_ros_env, tmp_path, params_text=params_text(
        CONTROLLER_BLOCK + '    poles:\n      link_length: [-4.0, 5.0, -6.0, -7.0]\n'))
    estimator_dir = tmp_path / 'estimator'
    estimator_dir.mkdir()
    estimator = NodeProcess('estimator', isolated_ros_env, estimator_dir, params_text=params_text(
        ESTIMATOR_BLOCK + '    mode: bogus\n'))
    processes += [controller, estimator]
    for proc, expected in ((controller, ('poles.link_length', '5.0', 'left half-plane')),
                           (estimator, ('mode', 'bogus', "['general', 'planar']"))):
        assert proc.process.wait(timeout=START_TIMEOUT_S) == 2
        text = proc.stderr()
        for fragment in expected:
            assert fragment in text, text


@pytest.mark.parametrize('module', ['estimator', 'controller'])
def test_help_exits_0_without_ros(module):
    result = subprocess.run([sys.executable, '-m', f'tethered_uav_ros.nodes.{module}', '--help'],
                            cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and 'usage' in result.stdout


# --- the node and the in-process path: one supervisor, identical commands ----------------------

PARITY_BLOCK = """
controller:
  ros__parameters:
    controller: dfl
    output: a
    rotation_model: rate
    rate_loop_bandwidth_rad_s: [20.0, 20.0, 10.0]
    limits:
      torque_max_nm: 2.0
    poles:
      link_length: [-4.0, -5.0, -6.0, -7.0]
      elevation: [-4.0, -5.0, -6.0, -7.0]
      azimuth: [-4.0, -5.0, -6.0, -7.0]
      link_force: [-4.0, -6.0]
      thrust_angle: [-4.0, -6.0]
      yaw: [-4.0, -6.0]
    rate_hz: 50.0
    transition_duration_s: 1.0
    hold_until_armed: false
    diagnostics_period_s: 0.2
    stamp_limits:                # the sensors' clock of these tests advances with the pacing,
      max_age_s: 1.0e6           # not with the wall clock: plausible stamps are not the
      max_future_s: 1.0e6        # subject here
    stale_timeout:
      estimate_s: 30.0
      platform_s: 30.0
"""
PARITY_PERIOD_S = 0.02
PARITY_STEPS = 60
PARITY_SETPOINT_AT = 20


def _recorded_flight():
    """Estimates of an in-process flight: the hover perturbed, then a setpoint, 1.2 s.

    run_closed_loop (true state, the PX4-like rate loop) on the displaced, yawed platform of
    this module; its trace gives the states and the log the link force of every period.
    """
    from tethered_uav_ros.control.base import PoleGains
    from tethered_uav_ros.control.dfl import DflController
    from tethered_uav_ros.core.params import load_system_params
    from tethered_uav_ros.core.trajectories import SetpointSchedule
    from tethered_uav_ros.sim.platform_motion import StaticPlatform
    from tethered_uav_ros.tools.closed_loop import ClosedLoopConfig, run_closed_loop

    params = load_system_params(config_path('cable'))
    plan = SetpointSchedule(('link_length', 'elevation', 'azimuth', 'link_force', 'yaw'),
                            [*Q, LINK_FORCE_N, YAW],
                            [(0.2, [2.2, 0.85, 0.15, 6.0, YAW + 0.1], 1.0)])
    start = TetherState(q=Q + [0.01, -0.01, 0.01], q_dot=np.zeros(3), rotation_wr=R_R,
                        omega_r=np.zeros(3))
    trace = []
    log = run_closed_loop(
        params, DflController(params, 'a', PoleGains.uniform(plan.names), rotation_model='rate',
                              rate_loop_bandwidth_rad_s=(25.0, 25.0, 15.0)),
        plan, StaticPlatform(PLATFORM.position_w, PLATFORM.rotation_wc), start,
        ClosedLoopConfig(control_period_s=PARITY_PERIOD_S, plant_dt_s=0.002,
                         duration_s=PARITY_PERIOD_S * (PARITY_STEPS + 1), settle_time_s=0.5,
                         actuators='px4_rate_loop'),
        link_force_estimate=LINK_FORCE_N, initial_thrust_n=THRUST_N, trace=trace)
    assert log.completed, log.failure
    return [(step.estimate.state, float(f)) for step, f in zip(trace, log.link_force_n)]


def _in_process_supervisor():
    """The supervisor as the node builds it from PARITY_BLOCK (the node's own construction)."""
    from tethered_uav_ros.control.base import PoleGains
    from tethered_uav_ros.control.dfl import DflController, DflLimits
    from tethered_uav_ros.control.reference_manager import ReferenceConfig
    from tethered_uav_ros.control.supervisor import ControlSupervisor, SupervisorConfig
    from tethered_uav_ros.core.params import load_system_params

    params = load_system_params(config_path('cable'))
    poles = {name: (-4.0, -5.0, -6.0, -7.0) for name in ('link_length', 'elevation', 'azimuth')}
    poles.update({'link_force': (-4.0, -6.0), 'yaw': (-4.0, -6.0)})
    controller = DflController(params, 'a', PoleGains(poles), rotation_model='rate',
                               rate_loop_bandwidth_rad_s=[20.0, 20.0, 10.0],
                               limits=DflLimits.from_params(params, torque_max_nm=2.0))
    config = SupervisorConfig(rate_hz=50.0, estimate_timeout_s=30.0, platform_timeout_s=30.0,
                              hold_until_armed=False,
                              reference=ReferenceConfig(transition_duration_s=1.0))
    return ControlSupervisor(params, controller, config)


class Lockstep:
    """The estimates of ``flight`` through the controller node one at a time, and replayed.

    Each estimate is published as soon as the node's command for the previous one has
    arrived; the node is engaged after the first. ``node_actions[k]()`` runs once the command
    for estimate ``k`` has arrived (before ``k + 1`` is published). :meth:`replay` feeds an
    in-process ControlSupervisor the same messages, parsed by the same conversions, in the
    order the node's commands show: a command with a new stamp is the step on that estimate,
    a repeated stamp a watchdog step (the node's watchdog steps when no estimate came for 30
    ms of wall time, which a loaded machine causes now and then); ``actions[k](supervisor)``
    runs after the first step on estimate ``k``.
    """

    def __init__(self, probe, processes, isolated_ros_env, tmp_path, flight) -> None:
        self.probe, self.flight = probe, flight
        self.node = NodeProcess('controller', isolated_ros_env, tmp_path,
                                params_text=params_text(PARITY_BLOCK))
        processes.append(self.node)
        # Reliable with a deep queue: every command must be seen (the node's is reliable,
        # depth 1; a depth-1 reader would drop one when two arrive between two spins).
        self.commands = probe.listen(TwistStamped, 'cmd/body_rate_thrust',
                                     QoSProfile(depth=1000,
                                                reliability=ReliabilityPolicy.RELIABLE))
        self.references = probe.listen(JointState, 'controller/reference', SENSOR)
        self.engage = probe.node.create_client(SetBool, 'controller/engage')
        self.feeder = Feeder(probe, sensors=False, estimate=False)
        self.base_sec = probe.node.get_clock().now().to_msg().sec
        self.platform_msg = platform_odometry(self.stamp(0), PLATFORM, 'odom', 'platform')

    def stamp(self, k: int) -> Time:
        ms = round(k * PARITY_PERIOD_S * 1000)
        return Time(sec=self.base_sec + ms // 1000, nanosec=(ms % 1000) * 1_000_000)

    def messages(self, k: int):
        state, link_force = self.flight[k]
        return (tether_joint_state(self.stamp(k), state, link_force),
                vehicle_odometry(self.stamp(k), state, PLATFORM, 'odom', 'base_link'))

    def publish(self, k: int) -> None:
        tether, odom = self.messages(k)
        pubs = self.feeder.pubs
        pubs['platform'].publish(self.platform_msg)
        pubs['tether'].publish(tether)
        pubs['vehicle'].publish(odom)

    def index_of(self, command) -> int:
        """``k`` of a command's stamp (back from float seconds: ~0.24 us resolution now)."""
        ms = ((command.header.stamp.sec - self.base_sec) * 1000
              + command.header.stamp.nanosec / 1e6)
        k = round(ms / (PARITY_PERIOD_S * 1000))
        assert abs(ms - k * PARITY_PERIOD_S * 1000) < 1e-3, ms
        return k

    def fly(self, node_actions) -> list:
        """The node's commands for estimates 0..PARITY_STEPS-1 (it is stopped afterwards)."""
        probe, node, commands = self.probe, self.node, self.commands

        def inputs_fresh() -> bool:
            return status(probe, 'controller: inputs').get('_level') == '0'

        assert probe.spin_until(inputs_fresh, START_TIMEOUT_S,
                                Pacer(0.1, lambda: self.publish(0))), node.stderr()
        result = probe.call(self.engage, SetBool.Request(data=True))
        assert result.success, result.message
        for k in range(1, PARITY_STEPS):

            def arrived() -> bool:
                return any(self.index_of(c) == k for c in commands[-5:])
            assert probe.spin_until(arrived, WAIT_S, Pacer(0.2, lambda: self.publish(k))), \
                node.stderr()[-3000:]
            if k in node_actions:
                node_actions[k]()
        probe.spin_until(lambda: False, 0.2)  # commands still in flight
        assert probe.call(self.engage, SetBool.Request(data=False)).success
        probe.spin_until(lambda: False, 0.5)  # the last commands and a diagnostics report
        received = list(commands)
        # Every step of the node was seen: its watchdog steps are the commands on estimate 0
        # (never stepped on arrival: it came before the engage) and the repeated stamps.
        counts = Counter(self.index_of(c) for c in received)
        expected_watchdog = counts[0] + sum(n - 1 for k, n in counts.items() if k > 0)
        assert int(status(probe, 'controller: control')['watchdog_steps']) == expected_watchdog
        assert node.stop(timeout_s=EXIT_TIMEOUT_S) == 0, node.stderr()[-3000:]
        return received

    def replay(self, received, actions) -> tuple[list, object]:
        """The in-process commands for the node's ``received`` ones, and the supervisor."""
        supervisor = _in_process_supervisor()
        clock = iter(np.arange(100.0, 1000.0, PARITY_PERIOD_S))

        def estimate(k: int) -> StateEstimate:
            state, link_force = tether_state_from_msg(self.messages(k)[0])
            return StateEstimate(stamp_to_seconds(self.stamp(k)), state, link_force)

        supervisor.on_platform(next(clock), platform_state_from_msgs(self.platform_msg, None))
        supervisor.on_estimate(next(clock), estimate(0))
        assert supervisor.engage(next(clock))[0]
        fed, done, outputs = 0, set(), []
        for command in received:
            k = self.index_of(command)
            if k == fed:
                output = supervisor.step_again(next(clock))
            else:
                assert k == fed + 1, f'estimate {fed + 1} was never stepped by the node'
                output = supervisor.on_estimate(next(clock), estimate(k))
                fed = k
            if k in actions and k not in done:
                actions[k](supervisor)
                done.add(k)
            outputs.append(output.command)
        assert fed == PARITY_STEPS - 1
        return outputs, supervisor


def assert_same_commands(lockstep, received, expected) -> None:
    for command, output in zip(received, expected, strict=True):
        got = command.twist
        np.testing.assert_allclose(
            [got.linear.z, got.angular.x, got.angular.y, got.angular.z],
            [output.thrust_n, *output.body_rates_flu], rtol=1e-9, atol=1e-9,
            err_msg=f'command for estimate {lockstep.index_of(command)}')


def test_the_node_and_the_in_process_supervisor_give_identical_commands(
        probe, processes, isolated_ros_env, tmp_path):
    """One recorded input sequence through real topics and in-process: the same commands.

    The estimates of an in-process flight (moving: a perturbed hover and a setpoint) go to the
    controller node in lockstep (:class:`Lockstep`), with a setpoint after PARITY_SETPOINT_AT;
    the in-process ControlSupervisor (what tools/closed_loop.py runs) gets the same messages.

    Tolerance 1e-9 (N, rad/s, relative and absolute): both sides compute from bit-identical
    inputs (the replay converts the same stamps to the same float seconds, float64 fields
    travel unchanged and the replay parses the same messages with the same conversions), so
    only the evaluation order of floating point operations could differ, ~1e-16 relative,
    amplified at most by the guarded
    condition number of the decoupling matrix (< 1e7). A drift of the paths (another
    reference time, dt, a lost or extra step, another hold) changes the commands by far more:
    one period of dt or of reference time moves the thrust by ~1e-2 N here.
    """
    from tethered_uav_ros.nodes.conversions import setpoint_from_msg

    lockstep = Lockstep(probe, processes, isolated_ros_env, tmp_path, _recorded_flight())
    setpoint_pub = probe.node.create_publisher(JointState, 'reference/setpoint', COMMAND)
    setpoint = JointState(name=['link_length', 'yaw'], position=[2.3, YAW - 0.2])

    def send_setpoint() -> None:
        setpoint_pub.publish(setpoint)
        assert probe.spin_until(lambda: status(probe, 'controller: control').get(
            'accepted_references') == '1', WAIT_S), probe.diagnostics

    def accept_setpoint(supervisor) -> None:
        decision = supervisor.setpoint(setpoint_from_msg(setpoint, supervisor.names))
        assert decision.accepted, decision.reason

    received = lockstep.fly({PARITY_SETPOINT_AT: send_setpoint})
    expected, supervisor = lockstep.replay(received, {PARITY_SETPOINT_AT: accept_setpoint})
    assert_same_commands(lockstep, received, expected)
    assert supervisor.reference.accepted == 1
    # The setpoint made a difference (else the test would not see a reference drift).
    thrusts = [c.twist.linear.z for c in received]
    assert max(thrusts) - min(thrusts) > 0.5
    # controller/reference decimated to monitor_rate_hz (10 Hz) on the stamps: estimates 20 ms
    # apart, each published one at least 75 ms after the last: every 4th step (best effort:
    # one may be lost in transport, never one in between).
    published = [lockstep.index_of(msg) for msg in lockstep.references]
    assert len(published) >= PARITY_STEPS // 8, published
    assert all(b - a > 0 and (b - a) % 4 == 0 for a, b in zip(published, published[1:])), \
        published


#: Estimate after whose command the poles of the link length are changed (mid-flight).
TUNE_AT = 25
TUNED_POLES = (-2.0, -3.0, -4.0, -5.0)


def test_a_pole_set_by_a_parameter_client_changes_the_commands_bumplessly(
        probe, processes, isolated_ros_env, tmp_path):
    """``ros2 param set``-equivalent from another process: the node's commands follow it.

    An rclpy AsyncParameterClient in this (the test's) process sets ``poles.link_length`` on
    the controller node after the command for estimate TUNE_AT; invalid values are refused
    with their rule and change nothing. The node's commands equal those of the in-process
    supervisor whose law gets the same poles at the same estimate (1e-9, as the parity test:
    the node applies the change at the next step, with no reset and no extra step), and
    differ from the commands of the same flight without the change (the poles took effect).
    Bumpless: the compensator is kept, so the thrust of the first step after the change is
    the one the old step integrated (equal to the untuned flight's), and every later command
    moves only by what the new gains make of the same errors.
    """
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from tethered_uav_ros.control.base import PoleGains

    lockstep = Lockstep(probe, processes, isolated_ros_env, tmp_path, _recorded_flight())
    client = AsyncParameterClient(probe.node, 'controller')
    refusals = {}

    def wait(future):
        assert probe.spin_until(future.done, WAIT_S), 'the parameter service did not answer'
        return future.result()

    def set_one(name: str, value) -> tuple[bool, str]:
        (result,) = wait(client.set_parameters([Parameter(name, value=value)])).results
        return result.successful, result.reason

    def tune() -> None:
        assert probe.spin_until(client.services_are_ready, WAIT_S)
        refusals['pole'] = set_one('poles.link_length', [-4.0, 5.0, -6.0, -7.0])
        refusals['length'] = set_one('poles.link_length', [-4.0, -5.0])
        refusals['cable'] = set_one('link.force_min', -1.0)
        refusals['read_only'] = set_one('rate_hz', 20.0)
        assert set_one('poles.link_length', list(TUNED_POLES)) == (True, '')
        (value,) = wait(client.get_parameters(['poles.link_length'])).values
        assert tuple(value.double_array_value) == TUNED_POLES

    def retune(supervisor) -> None:
        gains = dict(supervisor.controller.gains.poles)
        gains['link_length'] = TUNED_POLES
        supervisor.controller.gains = PoleGains(gains)

    received = lockstep.fly({TUNE_AT: tune})
    ok, reason = refusals['pole']
    assert not ok and 'poles.link_length' in reason and 'left half-plane' in reason, reason
    ok, reason = refusals['length']
    assert not ok and 'must be 4 finite values < 0' in reason, reason
    ok, reason = refusals['cable']
    assert not ok and 'link.force_min' in reason and 'taut' in reason, reason
    ok, reason = refusals['read_only']
    assert not ok and 'read-only' in reason.lower(), reason
    assert 'poles.* changed at run time' in lockstep.node.stderr()

    expected, _ = lockstep.replay(received, {TUNE_AT: retune})
    assert_same_commands(lockstep, received, expected)
    untuned, _ = lockstep.replay(received, {})
    index = [lockstep.index_of(c) for c in received]
    # The first command after the change: the next after the first step on TUNE_AT (a
    # watchdog step on that estimate, while the client talked to the node, or the step on the
    # next estimate).
    first = index.index(TUNE_AT) + 1
    before = slice(0, first)
    # Up to the change the two flights are one.
    for a, b in zip(expected[before], untuned[before]):
        assert (a.thrust_n, *a.body_rates_flu) == (b.thrust_n, *b.body_rates_flu)
    # No thrust jump: the first tuned step's thrust is the untuned one (integrated before).
    assert expected[first].thrust_n == pytest.approx(untuned[first].thrust_n, abs=1e-12)
    # The poles took effect: the rate commands differ from the untuned ones from then on.
    rate_change = max(np.abs(a.body_rates_flu - b.body_rates_flu).max()
                      for a, b in zip(expected[first:], untuned[first:]))
    assert rate_change > 1e-4, rate_change
