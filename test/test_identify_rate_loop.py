"""Tests of the rate-loop identification (tools/identify_rate_loop.py).

The "recording" is the simulator's PX4-like loop (rate PID and the rotors' first-order lag
on the rigid body, :func:`record_simulated_response`) with 5 mrad/s gyro noise. The fitted
first-order-plus-dead-time model cannot represent the PID's integral and derivative terms
exactly: measured on the doublet manoeuvre its error is 5-10 % of the rates' RMS for motor
lags of 20-30 ms; on a step response it did not fit to, the test allows 15 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from tethered_uav_ros.sim.actuators import RateLoopGains
from tethered_uav_ros.tools.identify_rate_loop import (fit_rate_loop, identification_manoeuvre,
                                                       record_simulated_response,
                                                       simulate_first_order)

GAINS = RateLoopGains(kp=(25.0, 25.0, 15.0), ki=(10.0, 10.0, 5.0), kd=(0.05, 0.05, 0.0),
                      integrator_limit=(5.0, 5.0, 5.0))
INERTIA = np.diag([0.029, 0.029, 0.055])


def test_exact_first_order_loop_is_recovered():
    t = np.arange(0.0, 4.8, 1e-3)
    command = identification_manoeuvre(t)
    truth = ((30.0, 0.01), (20.0, 0.0), (12.0, 0.03))
    measured = np.column_stack([simulate_first_order(t, command[:, i], k, delay, 0.0)
                                for i, (k, delay) in enumerate(truth)])
    fit = fit_rate_loop(t, command, measured, dead_time_step_s=0.001)
    for i, (k, delay) in enumerate(truth):
        # Bounded scalar search to xatol 1e-4 in log K: 0.1 % of K; the delay on its grid.
        assert fit.bandwidth_rad_s[i] == pytest.approx(k, rel=1e-3)
        assert fit.dead_time_s[i] == pytest.approx(delay, abs=1e-9)
    assert max(fit.relative_error) < 1e-3


@pytest.mark.parametrize('motor_lag_s', [0.02, 0.03])
def test_fitted_model_reproduces_a_recorded_step_response(motor_lag_s):
    rng = np.random.default_rng(42)
    t = np.arange(0.0, 4.8, 1e-3)
    command = identification_manoeuvre(t)
    measured = record_simulated_response(t, command, GAINS, INERTIA, motor_lag_s,
                                         noise_rad_s=0.005, rng=rng)
    fit = fit_rate_loop(t, command, measured)
    assert max(fit.relative_error) < 0.1, fit
    # A step it was not fitted to: 0.8 rad/s on all axes at once for 1 s.
    t_step = np.arange(0.0, 1.0, 1e-3)
    step = np.where(t_step[:, None] >= 0.1, 0.8, 0.0) * np.ones((1, 3))
    recorded = record_simulated_response(t_step, step, GAINS, INERTIA, motor_lag_s,
                                         noise_rad_s=0.005, rng=rng)
    for axis in range(3):
        model = simulate_first_order(t_step, step[:, axis], fit.bandwidth_rad_s[axis],
                                     fit.dead_time_s[axis], 0.0)
        rms = np.sqrt(np.mean((recorded[:, axis] - model) ** 2))
        assert rms < 0.15 * np.sqrt(np.mean(recorded[:, axis] ** 2)), (axis, rms)
    # The PX4 loop with a lag is slower than its kp: the fitted bandwidth is not kp.
    assert all(k < 2.0 * kp for k, kp in zip(fit.bandwidth_rad_s, GAINS.kp))


def test_unexcited_axis_and_bad_samples_are_rejected():
    t = np.arange(0.0, 1.0, 1e-3)
    command = np.zeros((len(t), 3))
    with pytest.raises(ValueError, match='roll rate does not move'):
        fit_rate_loop(t, command, np.zeros((len(t), 3)))
    with pytest.raises(ValueError, match='increasing'):
        fit_rate_loop(t[::-1], command, command + 1.0)
    with pytest.raises(ValueError, match='equal length'):
        fit_rate_loop(t, command[:-1], command)


def _write_bag(path, t, command, measured) -> None:
    """``cmd/body_rate_thrust`` at 100 Hz and ``imu/data`` at 1 kHz, stamped, MCAP."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = store.types
    t0_ns = 1_700_000_000 * 1_000_000_000

    def header(t_s: float):
        ns = t0_ns + int(round(t_s * 1e9))
        return types['std_msgs/msg/Header'](stamp=types['builtin_interfaces/msg/Time'](
            sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id='')

    def vector(values):
        return types['geometry_msgs/msg/Vector3'](x=float(values[0]), y=float(values[1]),
                                                  z=float(values[2]))

    zero = vector((0.0, 0.0, 0.0))
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        cmd = writer.add_connection('/tether/cmd/body_rate_thrust',
                                    'geometry_msgs/msg/TwistStamped', typestore=store)
        imu = writer.add_connection('/tether/imu/data', 'sensor_msgs/msg/Imu', typestore=store)
        quaternion = types['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)
        covariance = np.zeros(9)
        for i, t_s in enumerate(t):
            stamp_ns = t0_ns + int(round(t_s * 1e9))
            if i % 10 == 0:
                msg = types['geometry_msgs/msg/TwistStamped'](
                    header=header(t_s), twist=types['geometry_msgs/msg/Twist'](
                        linear=vector((0.0, 0.0, 15.0)), angular=vector(command[i])))
                writer.write(cmd, stamp_ns, store.serialize_cdr(msg, msg.__msgtype__))
            msg = types['sensor_msgs/msg/Imu'](
                header=header(t_s), orientation=quaternion, orientation_covariance=covariance,
                angular_velocity=vector(measured[i]), angular_velocity_covariance=covariance,
                linear_acceleration=zero, linear_acceleration_covariance=covariance)
            writer.write(imu, stamp_ns + 200_000, store.serialize_cdr(msg, msg.__msgtype__))


def test_fit_from_a_recorded_bag(tmp_path):
    """The command tool on a bag: the same fit as from the arrays (the command at 100 Hz,
    held, as the controller publishes it; the manoeuvre's steps fall on its samples)."""
    from tethered_uav_ros.tools.identify_rate_loop import main, rates_from_bag

    t = np.arange(0.0, 4.8, 1e-3)
    command = identification_manoeuvre(t)
    measured = record_simulated_response(t, command, GAINS, INERTIA, 0.025,
                                         noise_rad_s=0.005, rng=np.random.default_rng(3))
    bag = tmp_path / 'bag'
    _write_bag(bag, t, command, measured)
    t_bag, command_bag, measured_bag = rates_from_bag(bag)
    np.testing.assert_allclose(t_bag, t - t[0], atol=1e-9)
    np.testing.assert_allclose(command_bag, command, atol=1e-12)
    np.testing.assert_allclose(measured_bag, measured, atol=1e-12)
    assert main([str(bag), '--out', str(tmp_path / 'out')]) == 0
    assert (tmp_path / 'out' / 'rate_loop_fit.png').stat().st_size > 1000
    assert main([str(tmp_path / 'missing')]) == 2
