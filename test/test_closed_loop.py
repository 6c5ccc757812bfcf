"""Tests of the closed-loop runner (tools/closed_loop.py): log consistency, determinism,
saturation reporting, the actuator models and the plot."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from tethered_uav_ros.control.base import Command
from tethered_uav_ros.control.hierarchical import HierarchicalController
from tethered_uav_ros.core.flatness import FlatnessMap, flat_outputs_from_trajectory
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import ActuatorParams, LinkParams, SystemParams, VehicleParams
from tethered_uav_ros.core.trajectories import Sinusoid
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig
from tethered_uav_ros.sim.platform_motion import ConstantVelocityPlatform
from tethered_uav_ros.tools.closed_loop import (ClosedLoopConfig, run_closed_loop,
                                                plot_closed_loop)

NAMES = ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw')
REFERENCE = Sinusoid(names=NAMES, offset=[2.0, 0.7, 0.1, 3.0, 0.1],
                     amplitude=[0.2, 0.15, 0.1, 1.0, 0.2],
                     frequency_hz=[0.1, 0.12, 0.08, 0.15, 0.07], phase_rad=np.zeros(5))
PLATFORM = ConstantVelocityPlatform([0.0, 0.0, 0.0], [0.5, 0.2, 0.0])


def make_params(thrust_max_n: float = 35.0) -> SystemParams:
    vehicle = VehicleParams(mass_kg=1.5, inertia_kg_m2=((0.02, 0, 0), (0, 0.02, 0),
                                                        (0, 0, 0.035)),
                            thrust_min_n=0.5, thrust_max_n=thrust_max_n)
    return SystemParams(vehicle=vehicle, link=LinkParams('cable', force_min_n=0.5),
                        actuator=ActuatorParams(mode='active'))


def initial_state(params: SystemParams):
    nominal = FlatnessMap(params, 'a').evaluate(flat_outputs_from_trajectory(REFERENCE, 0.0),
                                                PLATFORM.state(0.0))
    state = TetherState(q=nominal.state.q + np.array([0.03, -0.03, 0.03]),
                        q_dot=nominal.state.q_dot, rotation_wr=nominal.state.rotation_wr,
                        omega_r=nominal.state.omega_r)
    return state, nominal


def fly(config: ClosedLoopConfig, params: SystemParams | None = None, rng=None, progress=None):
    params = params or make_params()
    state, nominal = initial_state(params)
    return run_closed_loop(params, HierarchicalController(params, 'a'), REFERENCE, PLATFORM,
                           state, config, rng=rng, progress=progress,
                           link_force_estimate=nominal.link_force,
                           initial_thrust_n=nominal.inputs.thrust_n)


def test_log_is_consistent():
    calls = []
    config = ClosedLoopConfig(control_period_s=4e-3, plant_dt_s=2e-3, duration_s=1.0,
                              settle_time_s=0.5, progress_every_s=0.2)
    log = fly(config, progress=lambda t, total: calls.append((t, total)))
    n = config.steps
    assert log.completed and n == 250
    assert log.t.shape == (n,) and log.q.shape == (n, 3) and log.error.shape == (n, 5)
    np.testing.assert_allclose(np.diff(log.t), 4e-3, rtol=0, atol=1e-12)
    assert log.output_names == NAMES
    np.testing.assert_array_equal(log.error[:, :4], log.reference[:, :4] - log.measured[:, :4])
    np.testing.assert_array_equal(log.measured[:, :3], log.q)
    np.testing.assert_array_equal(log.measured[:, 3], log.link_force_n)
    window = log.t >= 0.5
    for i, name in enumerate(NAMES):
        rms = np.sqrt(np.mean(log.error[window, i] ** 2))
        assert log.metrics.rms_error[name] == pytest.approx(rms, rel=1e-12)
        assert log.metrics.max_error[name] == pytest.approx(np.abs(log.error[window, i]).max())
    assert log.metrics.link_force_min_n == log.link_force_n.min()
    assert log.step_time_s.shape == (n,) and log.metrics.step_time_p99_s > 0.0
    assert [round(t, 9) for t, _ in calls] == [0.2, 0.4, 0.6, 0.8, 1.0]
    # The reference starts 0.03 off and the controller closes the gap (a real loop).
    assert abs(log.error[0, 0]) > 0.02 and abs(log.error[-1, 0]) < 0.01


def test_noisy_run_is_deterministic_for_a_seed():
    config = ClosedLoopConfig(control_period_s=2e-3, plant_dt_s=2e-3, duration_s=0.4,
                              settle_time_s=0.1, sensors='noisy')
    first = fly(config, rng=np.random.default_rng(11))
    second = fly(config, rng=np.random.default_rng(11))
    other = fly(config, rng=np.random.default_rng(12))
    for name in ('q', 'q_dot', 'link_force_n', 'error', 'thrust_n', 'body_rates_flu',
                 'torque_flu_nm', 'winch_force_n'):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    assert not np.array_equal(first.thrust_n, other.thrust_n)
    with pytest.raises(ValueError, match='rng'):
        fly(config)


def test_thrust_saturation_is_reported_without_nan():
    # 17 N < the ~19 N the reference needs (weight 14.7 N plus the pull of 2..4 N of tension
    # and the tilt): the thrust sits on its bound part of the time.
    params = make_params(thrust_max_n=17.0)
    config = ClosedLoopConfig(control_period_s=2e-3, plant_dt_s=2e-3, duration_s=1.5,
                              settle_time_s=0.5)
    log = fly(config, params)
    assert log.metrics.thrust_saturation_fraction > 0.1
    assert 'saturated' in set(log.status)
    assert np.all(log.thrust_n <= 17.0)
    for name in ('q', 'q_dot', 'link_force_n', 'error', 'thrust_n', 'body_rates_flu',
                 'torque_flu_nm', 'winch_force_n'):
        assert np.all(np.isfinite(getattr(log, name))), name


@pytest.mark.parametrize('actuators', ['lag', 'px4_rate_loop'])
def test_actuator_models_fly_and_plot(actuators, tmp_path):
    config = ClosedLoopConfig(control_period_s=2e-3, plant_dt_s=1e-3, duration_s=1.0,
                              settle_time_s=0.5, actuators=actuators, link_model='compliant')
    log = fly(config)
    assert log.completed, log.failure
    # Motor lag (20 ms) and, for the rate loop, PID rate tracking: worse than ideal but the
    # vehicle stays within a few cm of the reference that started 3 cm off.
    assert max(log.metrics.max_error[n] for n in NAMES[:3]) < 0.05
    path = tmp_path / f'{actuators}.png'
    plot_closed_loop(log, str(path))
    assert path.stat().st_size > 10_000


def test_config_validation():
    with pytest.raises(ValueError, match='control_period_s'):
        ClosedLoopConfig(control_period_s=1.5e-3, plant_dt_s=1e-3)
    with pytest.raises(ValueError, match='actuators'):
        ClosedLoopConfig(actuators='perfect')
    with pytest.raises(ValueError, match='settle_time_s'):
        ClosedLoopConfig(duration_s=1.0, settle_time_s=2.0)


class CompensatorLikeController:
    """Open loop: each period a thrust / winch polynomial with rate and acceleration, as a
    DFL compensator reports them (the runner must hand the whole profile to RK4)."""

    output_names = NAMES

    def engage(self, t, state, platform, link_force_estimate=None, thrust_n=None):
        self.thrust = 18.0

    def update(self, t, state, platform, reference, dt):
        rate, accel = 40.0 * np.cos(8.0 * t), -300.0 * np.sin(8.0 * t)
        command = Command(thrust_n=self.thrust, thrust_rate_n_s=rate, body_rates_flu=np.zeros(3),
                          torque_flu_nm=[0.01, -0.02, 0.0], winch_force_n=-3.0,
                          winch_force_rate_n_s=2.0, status='tracking', singularity_margin=1.0,
                          thrust_accel_n_s2=accel, winch_force_accel_n_s2=-5.0)
        self.thrust = command.thrust_at(dt)
        return command


def test_ideal_actuators_integrate_the_commands_profile():
    params = make_params()
    state, _ = initial_state(params)
    config = ClosedLoopConfig(control_period_s=4e-3, plant_dt_s=1e-3, duration_s=0.2,
                              settle_time_s=0.1)
    log = run_closed_loop(params, CompensatorLikeController(), REFERENCE, PLATFORM, state, config)
    controller = CompensatorLikeController()
    controller.engage(0.0, state, PLATFORM.state(0.0))
    plant = CartesianPlant.from_tether_state(params, PLATFORM, PlantConfig(dt_s=1e-3), 0.0, state)
    held = CartesianPlant.from_tether_state(params, PLATFORM, PlantConfig(dt_s=1e-3), 0.0, state)
    for k in range(config.steps):
        t = k * 4e-3
        np.testing.assert_array_equal(log.q[k], plant.tether_state().q)
        command = controller.update(t, None, None, None, 4e-3)
        profile = command.inputs_profile(t)
        for _ in range(4):
            plant.step(profile)
            held.step(profile(t))
    # Holding the period's first value instead moves the vehicle by far more than rounding
    # (the thrust changes by up to 0.16 N within a period): the check above can fail.
    assert np.max(np.abs(held.tether_state().q - plant.tether_state().q)) > 1e-7


class RecordingEstimator:
    """Counts what the runner feeds; estimates the fixed state it was given."""

    def __init__(self, state: TetherState) -> None:
        self.state, self.calls = state, {'imu': 0, 'length': 0, 'gimbal': 0, 'inputs': 0,
                                         'platform': 0}

    def update_imu(self, meas):
        assert np.all(np.isfinite(meas.specific_force_flu))
        self.calls['imu'] += 1

    def update_link_length(self, meas):
        self.calls['length'] += 1

    def update_gimbal(self, meas):
        self.calls['gimbal'] += 1

    def set_inputs(self, t_s, thrust_n, thrust_rate_n_s, winch_force_n):
        self.calls['inputs'] += 1

    def set_platform(self, platform_state, t_s=None):
        self.calls['platform'] += 1

    def estimate(self, t_s):
        return SimpleNamespace(state=self.state, link_force_n=None)


def test_estimator_is_fed_by_the_simulated_sensors():
    params = make_params()
    state, nominal = initial_state(params)
    estimator = RecordingEstimator(state)
    config = ClosedLoopConfig(control_period_s=2e-3, plant_dt_s=1e-3, duration_s=0.2,
                              settle_time_s=0.1)
    log = run_closed_loop(params, HierarchicalController(params, 'a'), REFERENCE, PLATFORM,
                          state, config, rng=np.random.default_rng(1), estimator=estimator,
                          link_force_estimate=nominal.link_force)
    assert log.completed
    # 200 plant steps over 0.2 s: IMU at 200 Hz, encoders at 100 Hz (sim/sensors defaults),
    # inputs and platform at every plant step (+1 platform at the start).
    assert estimator.calls == {'imu': 40, 'length': 20, 'gimbal': 20, 'inputs': 200,
                               'platform': 201}
