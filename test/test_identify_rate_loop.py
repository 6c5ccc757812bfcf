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
