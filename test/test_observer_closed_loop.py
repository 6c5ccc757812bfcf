"""Closed loops on estimates (Sect. 4.7.1, 4.8.3): the controllers fly on the observers' output.

The plant is the Cartesian rigid-link plant of ``sim.plant``, the sensors those of
``sim.sensors`` (seeded), the references the scenario's missions (``tools.scenario``). Errors
are measured on the TRUE state. The observer starts from the planned (nominal) state while
the vehicle starts off it, so the estimate carries the real initial error.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from tethered_uav_ros.control.dfl import DflController
from tethered_uav_ros.control.planar_sfl import PlanarDflController, PlanarSflController
from tethered_uav_ros.core.flatness import FlatnessMap, flat_outputs_from_trajectory
from tethered_uav_ros.core.frames import rot_y
from tethered_uav_ros.core.measurements import GimbalMeasurement, ImuMeasurement
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.estimation.attitude import so3_exp
from tethered_uav_ros.estimation.hgo import GeneralObserver, GeneralObserverConfig
from tethered_uav_ros.estimation.planar import PlanarObserver, PlanarObserverConfig
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig
from tethered_uav_ros.sim.platform_motion import ShipPlatform, StaticPlatform
from tethered_uav_ros.sim.sensors import (GimbalEncoderModel, ImuModel, SensorSuite,
                                          WinchEncoderModel)
from tethered_uav_ros.tools.closed_loop import ClosedLoopConfig, run_closed_loop
from tethered_uav_ros.tools.scenario import (PLANAR_OBSERVER_EPS_S, SHIP_MOTION,
                                             build_controller, plan_reference)

NOISE_FREE_IMU = dict(accel_noise_density_m_s2_rt_hz=0.0, gyro_noise_density_rad_s_rt_hz=0.0,
                      accel_bias_random_walk_m_s3_rt_hz=0.0,
                      gyro_bias_random_walk_rad_s2_rt_hz=0.0, mag_noise_density_t_rt_hz=0.0)


class RecordingEstimator:
    """Passes everything to ``inner`` and keeps every estimate the controller was given."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.estimates = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def estimate(self, t_s):
        estimate = self.inner.estimate(t_s)
        self.estimates.append(estimate)
        return estimate


def _nominal(params, output, reference, platform, fixed_length=None):
    flatness = FlatnessMap(params, output)
    return flatness.evaluate(flat_outputs_from_trajectory(reference, 0.0, fixed_length),
                             platform.state(0.0))


# --- 3D: DFL^a on the general observer, ship deck ------------------------------------------

DURATION_3D_S = 6.0
SETTLE_3D_S = 4.0


@functools.lru_cache(maxsize=None)
def _fly_dfl_on_observer(noise_free: bool):
    """One run per noise setting, shared by the tests below (each costs ~10 s)."""
    params = load_system_params(config_path('cable'))
    platform = ShipPlatform(**SHIP_MOTION)
    reference = plan_reference(params, 'a', DURATION_3D_S)
    nominal = _nominal(params, 'a', reference, platform)
    # The vehicle is 5 cm / 0.05 rad off the reference; the observer starts at the reference
    # with, on top, 10 deg of attitude error and 0.2 (m/s, rad/s) of rate error.
    truth = TetherState(q=nominal.state.q + np.array([0.05, 0.05, -0.05]),
                        q_dot=nominal.state.q_dot, rotation_wr=nominal.state.rotation_wr,
                        omega_r=nominal.state.omega_r)
    tilt = so3_exp(np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0) * math.radians(10.0))
    prior = TetherState(q=nominal.state.q, q_dot=nominal.state.q_dot + 0.2,
                        rotation_wr=nominal.state.rotation_wr @ tilt,
                        omega_r=nominal.state.omega_r)
    observer = GeneralObserver(params, GeneralObserverConfig(eps_transient_s=0.02))
    observer.initialize(0.0, prior)
    recorder = RecordingEstimator(observer)
    imu = ImuModel(**NOISE_FREE_IMU) if noise_free else ImuModel()
    config = ClosedLoopConfig(duration_s=DURATION_3D_S, settle_time_s=SETTLE_3D_S,
                              control_period_s=2e-3)
    log = run_closed_loop(params, DflController(params, 'a'), reference, platform, truth,
                          config, rng=np.random.default_rng(3), estimator=recorder,
                          sensor_models=(imu, WinchEncoderModel(), GimbalEncoderModel()),
                          link_force_estimate=nominal.link_force,
                          initial_thrust_n=nominal.inputs.thrust_n)
    return log, recorder


@pytest.mark.parametrize('noise_free, bound', [
    # Default ImuModel (accelerometer 2e-3 m/s^2/sqrt(Hz), gyro 1e-4 rad/s/sqrt(Hz), bias
    # walks), 14-bit gimbal, 0.1 mm winch counts: measured max 3.3e-3 (l), 4.5e-3 N (f_L)
    # over [4, 6] s; 1e-2 leaves a factor 2-3 for the seed.
    (False, 1.0e-2),
    # Noise-free IMU: measured max 1.7e-3 (l), 2.6e-3 N. Not the numerical floor of the
    # true-state loop (1e-7): the attitude filter compares the previous-sample attitude with
    # the new sample's TRIAD measurement, a one-sample lag worth ~1e-3 rad during the
    # figure-eight (docs/observers.md), which the HGO's sigma and the controller see.
    (True, 4.0e-3),
])
def test_dfl_a_on_the_general_observer_converges_on_a_ship_deck(noise_free, bound):
    log, recorder = _fly_dfl_on_observer(noise_free)
    assert log.completed, log.failure
    assert log.metrics.thrust_saturation_fraction == 0.0
    assert np.all(log.link_force_n > 1.0)  # the cable stays taut (force_min = 1 N)
    initial = np.abs(log.error[0, :3]).max()
    assert initial == pytest.approx(0.05, rel=0.1)
    late = log.t >= SETTLE_3D_S
    worst = np.abs(log.error[late]).max(axis=0)
    assert np.all(worst < bound), dict(zip(log.output_names, worst))
    # The observer reports its convergence over the whole evaluated window.
    assert all(e.health.converged for e, keep in zip(recorder.estimates, late) if keep)


def test_noise_free_loop_tracks_more_tightly_than_the_noisy_one():
    noisy, _ = _fly_dfl_on_observer(False)
    clean, _ = _fly_dfl_on_observer(True)
    # Measured rms over [4, 6] s: l 2.4e-3 (noisy) vs 1.1e-3 (noise-free); the margin is the
    # seed's spread.
    assert clean.metrics.rms_error['link_length'] < 0.8 * noisy.metrics.rms_error['link_length']


# --- planar: the IMU-only observer ---------------------------------------------------------

DURATION_PLANAR_S = 7.0
SETTLE_PLANAR_S = 5.0


def _fly_planar_on_observer(controller_kind: str, noise_free: bool, duration_s: float):
    params = load_system_params(config_path('planar_imu_only'))
    platform = StaticPlatform()
    length = params.actuator.fixed_length_m
    reference = plan_reference(params, 'planar', duration_s)
    nominal = _nominal(params, 'planar', reference, platform, length)
    truth = TetherState(q=nominal.state.q + np.array([0.0, 0.05, 0.0]),
                        q_dot=nominal.state.q_dot, rotation_wr=nominal.state.rotation_wr,
                        omega_r=nominal.state.omega_r)
    # A wrong prior: elevation 0.3 rad off the truth's 0.05, pitch 0.15 rad off.
    prior = TetherState(q=nominal.state.q + np.array([0.0, 0.35, 0.0]),
                        q_dot=nominal.state.q_dot,
                        rotation_wr=rot_y(-0.15) @ nominal.state.rotation_wr,
                        omega_r=nominal.state.omega_r)
    observer = PlanarObserver(params, PlanarObserverConfig(eps_s=PLANAR_OBSERVER_EPS_S))
    observer.initialize(0.0, prior, nominal.inputs.thrust_n)
    recorder = RecordingEstimator(observer)
    controller = (PlanarDflController(params) if controller_kind == 'dfl'
                  else PlanarSflController(params))
    imu = ImuModel(**NOISE_FREE_IMU) if noise_free else ImuModel()
    settle = min(SETTLE_PLANAR_S, duration_s / 2)
    config = ClosedLoopConfig(duration_s=duration_s, settle_time_s=settle)
    log = run_closed_loop(params, controller, reference, platform, truth, config,
                          rng=np.random.default_rng(5), estimator=recorder,
                          sensor_models=(imu,), link_force_estimate=nominal.link_force,
                          initial_thrust_n=nominal.inputs.thrust_n)
    return log, recorder, observer


@pytest.mark.parametrize('noise_free, bound', [
    # Default noisy IMU, eps = 0.1 s: measured max 1.3e-3 rad (phi), 1.8e-3 rad (theta) over
    # [5, 7] s; the estimate itself is noisier (~6e-3 rad rms in phi), the double
    # integration of f_R'' in the controller filters it. 6e-3 leaves a factor 3 for the seed.
    (False, 6.0e-3),
    # Noise-free: measured max 8.9e-4 rad (phi), 4.8e-4 rad (theta): the HGO's lag at
    # eps = 0.1 s with sigma held over the 5 ms IMU period.
    (True, 2.0e-3),
])
def test_planar_dfl_on_the_imu_only_observer_converges_from_a_wrong_prior(noise_free, bound):
    log, recorder, observer = _fly_planar_on_observer('dfl', noise_free, DURATION_PLANAR_S)
    assert log.completed, log.failure
    assert log.metrics.thrust_saturation_fraction == 0.0
    assert np.all(log.link_force_n > 1.0)  # taut: eta > 0 is the right sign throughout
    # The controller acts on the wrong prior during the observer's transient: measured peak
    # 0.125 rad of elevation error at 1-2 s, then the decay of the slowest pole (-2 1/s).
    assert np.abs(log.error).max() < 0.2
    late = log.t >= SETTLE_PLANAR_S
    worst = np.abs(log.error[late]).max(axis=0)
    assert np.all(worst < bound), dict(zip(log.output_names, worst))
    # The right sign (tension, eta_+) is the one the controller was given after the
    # observer's transient (~5 eps).
    signs = {e.health.eta_sign for e in recorder.estimates if e.t_s >= 0.5}
    assert signs == {1}
    if noise_free:
        # Noise-free the prediction errors separate (measured 1e-4 vs 0.2 m/s^2) and the
        # eta_- observer is switched off; with the default noise the ratio stays near 2 (both
        # above the noise floor), below the lock ratio 5, and both keep running.
        assert observer.locked and observer.selected == 1


def test_static_sfl_on_the_imu_only_observer_is_not_a_valid_loop():
    # SFL^b_r's f_R is a static function of the estimate, and the estimate's phi (4.101)
    # depends on f_R: d phi_hat/d f_R = sin(theta)/(m g) ~ 0.017 rad/N against the law's
    # |d f_R/d phi| ~ 200 N/rad, a loop gain > 1 closed every sample. The thrust hits its
    # bounds within a second (it is why the observer loop uses the planar DFL).
    log, _, _ = _fly_planar_on_observer('sfl', True, 1.0)
    assert log.metrics.thrust_saturation_fraction > 0.2


def test_scenario_uses_the_dynamic_planar_law_only_on_the_estimate():
    params = load_system_params(config_path('planar_imu_only'))
    assert isinstance(build_controller(params, 'planar', 'dfl'), PlanarSflController)
    assert isinstance(build_controller(params, 'planar', 'dfl', on_estimate=True),
                      PlanarDflController)


def test_planar_dfl_reports_the_exact_thrust_polynomial():
    params = load_system_params(config_path('planar_imu_only'))
    platform = StaticPlatform()
    length = params.actuator.fixed_length_m
    reference = plan_reference(params, 'planar', 2.0)
    nominal = _nominal(params, 'planar', reference, platform, length)
    controller = PlanarDflController(params)
    controller.engage(0.0, nominal.state, platform.state(0.0),
                      thrust_n=nominal.inputs.thrust_n)
    dt = 1e-3
    first = controller.update(0.0, nominal.state, platform.state(0.0),
                              flat_outputs_from_trajectory(reference, 0.0, length), dt)
    thrust, rate = controller.compensator
    # The next period starts where the reported polynomial ends (C1 thrust), to rounding.
    assert thrust == pytest.approx(first.thrust_at(dt), abs=1e-12)
    assert rate == pytest.approx(first.thrust_rate_n_s + first.thrust_accel_n_s2 * dt,
                                 abs=1e-12)


# --- fixed length: the general observer without a winch encoder ----------------------------

def test_fixed_length_general_observer_reports_converged_without_a_winch_encoder():
    params = load_system_params(config_path('fixed_cable'))
    platform = ShipPlatform(**SHIP_MOTION)
    length = params.actuator.fixed_length_m
    reference = plan_reference(params, 'fixed', 3.0)
    flatness = FlatnessMap(params, 'fixed')

    def nominal(t):
        return flatness.evaluate(flat_outputs_from_trajectory(reference, t, length),
                                 platform.state(t))

    plant = CartesianPlant.from_tether_state(params, platform, PlantConfig(dt_s=1e-3), 0.0,
                                             nominal(0.0).state)
    # No initialize(): every channel starts at its first sample, the attitude at identity.
    observer = GeneralObserver(params, GeneralObserverConfig())
    suite = SensorSuite([ImuModel(**NOISE_FREE_IMU), GimbalEncoderModel()],
                        np.random.default_rng(2))

    def source(t):
        return nominal(t).inputs

    for _ in range(2000):
        plant.step(source)
        t_s = plant.t_s
        applied = source(t_s)
        observer.set_platform(platform.state(t_s), t_s)
        observer.set_inputs(t_s, applied.thrust_n, nominal(t_s).thrust_dot, 0.0)
        for measurement in suite.poll(t_s, plant, source):
            if isinstance(measurement, ImuMeasurement):
                observer.update_imu(measurement)
            elif isinstance(measurement, GimbalMeasurement):
                observer.update_gimbal(measurement)
    estimate = observer.estimate(plant.t_s)
    truth = plant.tether_state()
    assert estimate.health.converged
    assert estimate.state.q[0] == length
    # 14-bit gimbal quantisation (3.8e-4 rad) bounds the angle error; measured ~1e-4.
    np.testing.assert_allclose(estimate.state.q[1:], truth.q[1:], atol=1e-3)
