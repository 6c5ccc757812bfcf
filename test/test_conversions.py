"""Message <-> core conversions of nodes/conversions.py: round trips with asymmetric values.

Every value differs per axis (and from its neighbours) so a swapped axis, a transposed
rotation or a frame mix-up (world vs child twist) fails. Tolerances: the messages carry
float64, so round trips are exact up to the quaternion conversion (rotation -> quaternion ->
rotation, ~1e-15); 1e-12 leaves a margin of three orders of magnitude.
"""

import math

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Duration
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu, JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from tethered_uav_ros.core.frames import rotation_from_euler_zyx
from tethered_uav_ros.core.model import TetherState, vehicle_position_w, vehicle_velocity_w
from tethered_uav_ros.core.params import config_path, load_parameter_file
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.nodes.conversions import (
    body_rate_thrust, compensator_from_msg, compensator_joint_state, estimate_health,
    gimbal_from_msg, health_from_msg, imu_from_msg, link_length_from_msg, platform_accel,
    platform_odometry,
    platform_state_from_msgs, setpoint_from_msg, tether_joint_state, tether_state_from_msg,
    vehicle_odometry, waypoints_from_msg, winch_command, wrench)
from tethered_uav_ros.ros.messages import MalformedMessage, joint_state
from tethered_uav_ros.ros.parameters import ParameterError, declare_system_parameters

TOL = 1e-12
STAMP_S = 1234.5678


@pytest.fixture
def rng():
    return np.random.default_rng(20240605)


def random_rotation(rng) -> np.ndarray:
    return rotation_from_euler_zyx(*rng.uniform(-1.2, 1.2, size=3))


def moving_platform(rng) -> PlatformState:
    return PlatformState(position_w=[1.1, -2.3, 0.45], rotation_wc=random_rotation(rng),
                         velocity_c=[0.3, -0.7, 0.11], angular_velocity_c=[0.05, -0.02, 0.3],
                         velocity_c_dot=[-0.4, 0.25, 0.9], angular_velocity_c_dot=[0.6, -0.1, 0.2])


def test_platform_round_trip_keeps_child_frame_twist_and_derivatives(rng):
    platform = moving_platform(rng)
    odom = platform_odometry(STAMP_S, platform, 'odom', 'platform')
    accel = platform_accel(STAMP_S, platform, 'platform')
    assert (odom.header.frame_id, odom.child_frame_id) == ('odom', 'platform')
    back = platform_state_from_msgs(odom, accel)
    for name in ('position_w', 'rotation_wc', 'velocity_c', 'angular_velocity_c',
                 'velocity_c_dot', 'angular_velocity_c_dot'):
        np.testing.assert_allclose(getattr(back, name), getattr(platform, name), atol=TOL,
                                   err_msg=name)
    # The twist is v_C in F_C, not the world velocity: they differ for a rotated platform.
    assert not np.allclose(odom.twist.twist.linear.x, platform.velocity_w[0])
    without_accel = platform_state_from_msgs(odom, None)
    np.testing.assert_array_equal(without_accel.velocity_c_dot, np.zeros(3))
    np.testing.assert_array_equal(without_accel.angular_velocity_c_dddot, np.zeros(3))


def test_tether_state_and_vehicle_odometry_round_trip(rng):
    platform = moving_platform(rng)
    state = TetherState(q=[2.3, 0.7, -0.15], q_dot=[0.2, -0.05, 0.08],
                        rotation_wr=random_rotation(rng), omega_r=[0.1, -0.3, 0.25])
    tether = tether_joint_state(STAMP_S, state, 7.25)
    odom = vehicle_odometry(STAMP_S, state, platform, 'odom', 'base_link')
    assert list(tether.name) == ['link_length', 'elevation', 'azimuth', 'attitude_x',
                                 'attitude_y', 'attitude_z', 'attitude_w', 'body_rate_x',
                                 'body_rate_y', 'body_rate_z']
    assert tether.effort[0] == 7.25 and math.isnan(tether.effort[1])
    # The quaternion is the odometry's (one convention for both).
    o = odom.pose.pose.orientation
    assert list(tether.position[3:7]) == [o.x, o.y, o.z, o.w]
    assert (odom.header.frame_id, odom.child_frame_id) == ('odom', 'base_link')
    back, link_force = tether_state_from_msg(tether)
    assert link_force == 7.25
    np.testing.assert_allclose(back.q, state.q, atol=TOL)
    np.testing.assert_allclose(back.q_dot, state.q_dot, atol=TOL)
    np.testing.assert_allclose(back.rotation_wr, state.rotation_wr, atol=TOL)
    np.testing.assert_allclose(back.omega_r, state.omega_r, atol=TOL)
    # Pose in the world frame, twist in base_link (FLU): R_R^T p_R'.
    p = odom.pose.pose.position
    np.testing.assert_allclose([p.x, p.y, p.z], vehicle_position_w(state.q, platform), atol=TOL)
    v = odom.twist.twist.linear
    np.testing.assert_allclose([v.x, v.y, v.z], state.rotation_wr.T @ vehicle_velocity_w(
        state.q, state.q_dot, platform), atol=TOL)


def test_tether_state_rejects_malformed_messages(rng):
    state = TetherState(q=[2.0, 0.5, 0.1], q_dot=[0.0, 0.1, 0.0], rotation_wr=np.eye(3),
                        omega_r=[0.0, 0.0, 0.0])
    missing = joint_state(STAMP_S, ['link_length', 'elevation'], [1.0, 0.2], [0.0, 0.0])
    with pytest.raises(MalformedMessage, match='azimuth'):
        tether_state_from_msg(missing)
    nan = tether_joint_state(STAMP_S, state, 3.0)
    nan.velocity[1] = math.nan
    with pytest.raises(MalformedMessage, match='velocity'):
        tether_state_from_msg(nan)
    rates = tether_joint_state(STAMP_S, state, 3.0)
    rates.velocity[8] = math.inf
    with pytest.raises(MalformedMessage, match='body rates'):
        tether_state_from_msg(rates)
    unnormalised = tether_joint_state(STAMP_S, state, 3.0)
    unnormalised.position[6] = 2.0
    with pytest.raises(MalformedMessage, match='norm'):
        tether_state_from_msg(unnormalised)
    short = tether_joint_state(STAMP_S, state, 3.0)
    short.velocity = short.velocity[:3]
    with pytest.raises(MalformedMessage, match='velocities'):
        tether_state_from_msg(short)


def test_measurements_from_messages():
    imu = Imu()
    imu.header.stamp.sec, imu.header.stamp.nanosec = 12, 500_000_000
    a = imu.linear_acceleration
    a.x, a.y, a.z = 0.1, -0.2, 9.7
    imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z = 0.01, 0.02, -0.03
    sample = imu_from_msg(imu, np.array([2e-5, -1e-6, -4e-5]))
    assert sample.t_s == 12.5
    np.testing.assert_array_equal(sample.specific_force_flu, [0.1, -0.2, 9.7])
    np.testing.assert_array_equal(sample.gyro_flu, [0.01, 0.02, -0.03])
    assert link_length_from_msg(joint_state(3.0, ['link_length'], [2.5], [0.1])).length_m == 2.5
    gimbal = gimbal_from_msg(joint_state(3.0, ['azimuth', 'elevation'], [-0.2, 0.9]))
    assert (gimbal.elevation_rad, gimbal.azimuth_rad) == (0.9, -0.2)
    with pytest.raises(MalformedMessage, match='unstamped'):
        link_length_from_msg(joint_state(0.0, ['link_length'], [2.5]))
    imu.angular_velocity.y = math.inf
    with pytest.raises(MalformedMessage, match='angular_velocity'):
        imu_from_msg(imu, np.ones(3))


def test_commands_and_compensator():
    rates, torque = np.array([0.1, -0.2, 0.3]), np.array([0.01, 0.02, -0.04])
    twist = body_rate_thrust(STAMP_S, rates, 17.5, 'base_link')
    angular = twist.twist.angular
    assert [angular.x, angular.y, angular.z] == [0.1, -0.2, 0.3]
    assert (twist.twist.linear.x, twist.twist.linear.y, twist.twist.linear.z) == (0.0, 0.0, 17.5)
    w = wrench(STAMP_S, 17.5, torque, 'base_link')
    assert w.wrench.force.z == 17.5 and w.wrench.torque.z == -0.04
    winch = winch_command(STAMP_S, -4.5)
    assert list(winch.name) == ['link_length'] and list(winch.effort) == [-4.5]
    msg = compensator_joint_state(STAMP_S, 17.5, 0.3, -4.5, 0.02)
    data = compensator_from_msg(msg)
    assert (data.thrust_n, data.thrust_rate_n_s, data.winch_force_n,
            data.winch_force_rate_n_s) == (17.5, 0.3, -4.5, 0.02)
    assert data.t_s == pytest.approx(STAMP_S, abs=1e-9)


def test_estimate_health_round_trip_and_malformed():
    msg = estimate_health(STAMP_S, 'degraded', ('imu', 'gimbal'), 'bridging a gap')
    assert msg.status[0].level == bytes([1]) and msg.status[0].message == 'bridging a gap'
    stamp_s, quality, degraded_by = health_from_msg(msg)
    assert stamp_s == pytest.approx(STAMP_S, abs=1e-9)
    assert (quality, degraded_by) == ('degraded', ('imu', 'gimbal'))
    assert health_from_msg(estimate_health(STAMP_S, 'nominal', (), 'nominal'))[1:] == (
        'nominal', ())
    with pytest.raises(ValueError, match='quality'):
        estimate_health(STAMP_S, 'fine', (), '')
    bad = estimate_health(STAMP_S, 'withheld', (), 'stale: imu')
    bad.status[0].values[0].value = 'fine'
    with pytest.raises(MalformedMessage, match='quality'):
        health_from_msg(bad)
    bad.status = []
    with pytest.raises(MalformedMessage, match='statuses'):
        health_from_msg(bad)


def test_setpoint_keeps_missing_and_nan_channels():
    names = ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw')
    msg = JointState(name=['yaw', 'link_length', 'azimuth'], position=[0.4, 2.5, math.nan])
    values = setpoint_from_msg(msg, names)
    assert values[0] == 2.5 and values[4] == 0.4
    assert np.isnan(values[[1, 2, 3]]).all()
    with pytest.raises(MalformedMessage, match='thrust_angle'):
        setpoint_from_msg(JointState(name=['thrust_angle'], position=[0.1]), names)
    with pytest.raises(MalformedMessage, match='no channel'):
        setpoint_from_msg(JointState(name=['yaw'], position=[math.nan]), names)


def test_waypoints_from_trajectory():
    names = ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw')
    msg = JointTrajectory(joint_names=['elevation', 'link_length'])
    for t, values in ((1.0, [0.5, 2.0]), (2.5, [0.6, 2.2])):
        msg.points.append(JointTrajectoryPoint(
            positions=values, time_from_start=Duration(sec=int(t), nanosec=int(t % 1 * 1e9))))
    joints, times, values = waypoints_from_msg(msg, names)
    assert joints == ('elevation', 'link_length')
    np.testing.assert_allclose(times, [1.0, 2.5])
    np.testing.assert_allclose(values, [[0.5, 2.0], [0.6, 2.2]])
    msg.points[1].time_from_start = Duration(sec=0, nanosec=5)
    with pytest.raises(MalformedMessage, match='increasing'):
        waypoints_from_msg(msg, names)


def test_declare_system_parameters_builds_and_names_the_violated_rule(ros_domain_id):
    # ros_domain_id: the in-process node joins the session's isolated domain.
    cable = load_parameter_file(config_path('cable'))
    context = Context()
    rclpy.init(context=context)
    try:
        node = Node('conversions_test', context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in cable.items()])
        params = declare_system_parameters(node)
        assert params.vehicle.mass_kg == cable['vehicle.mass']
        assert params.link.link_type == 'cable' and params.actuator.mode == 'active'
        node.destroy_node()
        broken = dict(cable, **{'link.force_min': 0.0})
        node = Node('conversions_test_broken', context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in broken.items()])
        with pytest.raises(ParameterError) as info:
            declare_system_parameters(node)
        assert info.value.name == 'link.force_min' and 'taut' in info.value.rule
        node.destroy_node()
        node = Node('conversions_test_missing', context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in cable.items()
            if name != 'vehicle.mass'])
        with pytest.raises(ParameterError, match='vehicle.mass'):
            declare_system_parameters(node)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
