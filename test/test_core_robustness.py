"""No input makes an observer or controller step take unbounded time or raise out of it.

- The attitude filter bounds its integration of a stamp gap: after ``max_gap_s`` it restarts
  from the measurement (the general observer passes the accelerometer's and the
  magnetometer's TRIAD) instead of sub-stepping. Bounded work is counted, not timed: the
  rotation exponential is wrapped by a counter that fails the test after 10^5 calls (a 1e6 s
  gap in 0.02 s sub-steps takes 5e7).
- A poisoned state (non-finite numbers inside an observer) makes ``estimate()`` raise the
  defined :class:`~tethered_uav_ros.estimation.base.EstimatorFailure`; the update methods
  never raise and restart the poisoned part from the next sample. Non-finite samples are
  rejected and counted.
- An overflowing state (body rates of 1e200 rad/s) makes every controller return its hold,
  with finite numbers, instead of raising.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from tethered_uav_ros.control.dfl import DflController
from tethered_uav_ros.control.hierarchical import HierarchicalController
from tethered_uav_ros.control.planar_sfl import PlanarDflController, PlanarSflController
from tethered_uav_ros.core.flatness import FlatnessMap, flat_outputs_from_trajectory
from tethered_uav_ros.core.frames import E3, rotation_from_thrust_axis_and_yaw
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.trajectories import Constant
from tethered_uav_ros.estimation import attitude as attitude_module
from tethered_uav_ros.estimation.attitude import (AttitudeFilterConfig,
                                                  ComplementaryAttitudeFilter, so3_exp)
from tethered_uav_ros.estimation.base import EstimatorFailure
from tethered_uav_ros.estimation.hgo import GeneralObserver, GeneralObserverConfig
from tethered_uav_ros.estimation.planar import PlanarObserver, PlanarObserverConfig

MAX_EXPONENTIALS = 100_000
FIELD_W = np.array([0.0, 2.2e-5, -4.2e-5])
GRAVITY = 9.80665


@pytest.fixture
def counted_exponentials(monkeypatch):
    """Count the attitude filter's rotation exponentials; fail beyond MAX_EXPONENTIALS."""
    calls = [0]
    for name in ('exp9', 'so3_exp'):
        if hasattr(attitude_module, name):
            original = getattr(attitude_module, name)

            def counted(*args, _original=original):
                calls[0] += 1
                if calls[0] > MAX_EXPONENTIALS:
                    raise AssertionError(f'more than {MAX_EXPONENTIALS} rotation exponentials '
                                         'in one test: the gap is integrated without bound')
                return _original(*args)

            monkeypatch.setattr(attitude_module, name, counted)
    return calls


def test_attitude_filter_restarts_after_a_long_gap_in_bounded_work(counted_exponentials):
    config = AttitudeFilterConfig(kp_1_s=4.0, ki_1_s2=4.0, max_period_s=0.02, max_gap_s=0.5)
    attitude = ComplementaryAttitudeFilter(config)
    rate = np.array([0.1, -0.2, 0.3])
    for k in range(5):
        assert attitude.update(0.004 * k, rate, None)
    measured = so3_exp(np.array([0.2, -0.4, 1.0]))
    assert attitude.update(0.016 + 1e6, rate, measured)
    assert counted_exponentials[0] < 100
    np.testing.assert_allclose(attitude.rotation_wr, measured, atol=1e-12)
    assert attitude.t_s == 0.016 + 1e6 and attitude.gaps == 1
    # A gap shorter than max_gap_s is integrated (in sub-steps): with a constant rate and no
    # correction the result is R exp(dt w) to rounding.
    before = attitude.rotation_wr
    assert attitude.update(0.016 + 1e6 + 0.3, rate, None)
    np.testing.assert_allclose(attitude.rotation_wr, before @ so3_exp(0.3 * rate), atol=1e-12)
    with pytest.raises(ValueError, match='max_gap_s'):
        AttitudeFilterConfig(max_period_s=0.02, max_gap_s=0.01)


def _observer(config_name='cable', **config):
    params = load_system_params(config_path(config_name))
    observer = GeneralObserver(params, GeneralObserverConfig(min_link_force_n=2.0, **config))
    observer.set_platform(PlatformState.static(), 0.0)
    observer.initialize(0.0, TetherState(q=[2.0, 0.9, 0.0], q_dot=np.zeros(3),
                                         rotation_wr=np.eye(3), omega_r=np.zeros(3)),
                        attitude_trusted=True)
    return params, observer


def _imu(t, rotation=np.eye(3), gyro=np.zeros(3)):
    """A sample of a vehicle at rest with attitude ``rotation`` (the accelerometer reads g)."""
    return SimpleNamespace(t_s=t, specific_force_flu=rotation.T @ (GRAVITY * E3),
                           gyro_flu=np.asarray(gyro, dtype=float), mag_flu_tesla=rotation.T
                           @ FIELD_W)


def _hover(params, observer, start, count):
    hover = params.vehicle.mass_kg * GRAVITY
    for k in range(count):
        t = start + 0.004 * k
        observer.set_inputs(t, hover, 0.0, 0.0)
        observer.update_imu(_imu(t))
        observer.update_gimbal(SimpleNamespace(t_s=t, elevation_rad=0.9, azimuth_rad=0.0))
        observer.update_link_length(SimpleNamespace(t_s=t, length_m=2.0))
    return start + 0.004 * count


def test_general_observer_restarts_the_attitude_from_accel_and_mag_after_a_jump(
        counted_exponentials):
    params, observer = _observer()
    t = _hover(params, observer, 0.004, 20)
    tilted = rotation_from_thrust_axis_and_yaw(
        np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0]), 0.7)
    jump = t + 1e6
    observer.update_imu(_imu(jump, tilted))
    assert counted_exponentials[0] < 1000
    # At rest the accelerometer reads gravity: its TRIAD with the magnetometer is exact here.
    np.testing.assert_allclose(observer.estimate(jump).state.rotation_wr, tilted, atol=1e-9)
    assert observer.attitude.gaps == 1
    # The restarted attitude is not converged, so the gate accepts the next measurements.
    rejected = observer.rejected_attitude_measurements
    for k in range(1, 5):
        observer.update_imu(_imu(jump + 0.004 * k, tilted))
    assert observer.rejected_attitude_measurements == rejected


def test_poisoned_observer_reports_a_defined_failure_and_recovers():
    params, observer = _observer()
    t = _hover(params, observer, 0.004, 20)
    observer.estimate(t)
    observer.hgo._z[1][0] = math.nan
    with pytest.raises(EstimatorFailure) as failure:
        observer.estimate(t)
    assert failure.value.cause == 'state_not_finite' and isinstance(failure.value, ValueError)
    # The next gimbal sample restarts the poisoned channel; nothing raises on the way.
    t = _hover(params, observer, t, 5)
    assert observer.restarts >= 1
    assert np.isfinite(observer.estimate(t).state.q).all()
    # A poisoned attitude: the next IMU sample restarts it from the accelerometer and the
    # magnetometer.
    observer.attitude._rotation = (math.nan,) * 9
    with pytest.raises(EstimatorFailure):
        observer.estimate(t)
    t = _hover(params, observer, t, 5)
    np.testing.assert_allclose(observer.estimate(t).state.rotation_wr, np.eye(3), atol=1e-6)


def test_non_finite_samples_are_rejected_and_counted():
    params, observer = _observer()
    t = _hover(params, observer, 0.004, 10)
    before = observer.estimate(t)
    observer.update_imu(SimpleNamespace(t_s=t + 0.004, specific_force_flu=[0.0, 0.0, math.nan],
                                        gyro_flu=np.zeros(3), mag_flu_tesla=FIELD_W))
    observer.update_imu(SimpleNamespace(t_s=math.inf, specific_force_flu=[0.0, 0.0, GRAVITY],
                                        gyro_flu=np.zeros(3), mag_flu_tesla=FIELD_W))
    observer.update_imu(SimpleNamespace(t_s=t + 0.004, specific_force_flu=None,
                                        gyro_flu=np.zeros(3), mag_flu_tesla=FIELD_W))
    observer.update_gimbal(SimpleNamespace(t_s=t + 0.004, elevation_rad=math.nan,
                                           azimuth_rad=0.0))
    observer.update_gimbal(SimpleNamespace(t_s=math.nan, elevation_rad=0.9, azimuth_rad=0.0))
    observer.update_link_length(SimpleNamespace(t_s=t + 0.004, length_m=math.inf))
    assert observer.rejected_samples == {'imu': 3, 'link_length': 1, 'gimbal': 2}
    after = observer.estimate(t)
    np.testing.assert_array_equal(after.state.q, before.state.q)
    np.testing.assert_array_equal(after.state.rotation_wr, before.state.rotation_wr)


def test_overflowing_platform_state_fails_the_estimate_not_the_updates():
    params, observer = _observer()
    t = _hover(params, observer, 0.004, 10)
    observer.set_platform(PlatformState(rotation_wc=np.eye(3),
                                        angular_velocity_c=[1e300, 1e300, 0.0]), t)
    with pytest.raises(EstimatorFailure):
        observer.estimate(t)
    t = _hover(params, observer, t, 3)
    observer.set_platform(PlatformState.static(), t)
    t = _hover(params, observer, t, 3)
    assert np.isfinite(observer.estimate(t).link_force_n)


def test_planar_observer_rejects_non_finite_samples():
    params = load_system_params(config_path('planar_imu_only'))
    observer = PlanarObserver(params, PlanarObserverConfig())
    observer.set_inputs(0.0, params.vehicle.mass_kg * GRAVITY, 0.0, 0.0)
    for k in range(20):
        observer.update_imu(_imu(0.004 * k))
    observer.update_imu(SimpleNamespace(t_s=0.08, specific_force_flu=[math.nan, 0.0, GRAVITY],
                                        gyro_flu=np.zeros(3), mag_flu_tesla=FIELD_W))
    assert observer.rejected_samples == 1
    assert np.isfinite(observer.estimate(0.08).state.q).all()
    observer.observers[observer.selected]._z[0][1] = math.nan
    with pytest.raises(EstimatorFailure):
        observer.estimate(0.08)


def _absurd(state: TetherState) -> TetherState:
    return TetherState(q=state.q, q_dot=state.q_dot, rotation_wr=state.rotation_wr,
                       omega_r=np.array([1e200, -1e200, 1e200]))


def _assert_finite_hold(command):
    assert command.status == 'singularity_hold'
    numbers = [command.thrust_n, command.thrust_rate_n_s, *command.body_rates_flu,
               *command.torque_flu_nm]
    assert all(math.isfinite(v) for v in numbers)


@pytest.mark.parametrize('rotation_model', ['torque', 'rate'])
def test_dfl_overflowing_rates_end_in_the_hold(rotation_model):
    params = load_system_params(config_path('cable'))
    names = ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw')
    reference = Constant(names, [2.0, 0.8, 0.1, 3.0, 0.2])
    flat = flat_outputs_from_trajectory(reference, 0.0)
    platform = PlatformState.static()
    nominal = FlatnessMap(params, 'a').evaluate(flat, platform)
    controller = DflController(params, 'a', rotation_model=rotation_model,
                               rate_loop_bandwidth_rad_s=[9.0, 9.0, 8.5])
    controller.engage(0.0, nominal.state, platform, nominal.link_force,
                      nominal.inputs.thrust_n)
    assert controller.update(0.0, nominal.state, platform, flat, 0.004).status == 'tracking'
    _assert_finite_hold(controller.update(0.004, _absurd(nominal.state), platform, flat,
                                          0.004))


def test_hierarchical_overflowing_rates_end_in_the_hold():
    params = load_system_params(config_path('cable'))
    reference = Constant(('link_length', 'elevation', 'azimuth', 'link_force', 'yaw'),
                         [2.0, 0.8, 0.1, 3.0, 0.2])
    flat = flat_outputs_from_trajectory(reference, 0.0)
    platform = PlatformState.static()
    nominal = FlatnessMap(params, 'a').evaluate(flat, platform)
    controller = HierarchicalController(params, 'a')
    controller.engage(0.0, nominal.state, platform, nominal.link_force,
                      nominal.inputs.thrust_n)
    _assert_finite_hold(controller.update(0.0, _absurd(nominal.state), platform, flat, 0.004))
    assert controller.update(0.004, nominal.state, platform, flat, 0.004).status == 'tracking'


@pytest.mark.parametrize('kind', [PlanarSflController, PlanarDflController])
def test_planar_controllers_overflowing_state_end_in_the_hold(kind):
    params = load_system_params(config_path('planar_imu_only'))
    length = params.actuator.fixed_length_m
    reference = Constant(('elevation', 'thrust_angle'), [0.8, 0.1])
    flat = flat_outputs_from_trajectory(reference, 0.0, length)
    platform = PlatformState.static()
    nominal = FlatnessMap(params, 'planar').evaluate(flat, platform)
    controller = kind(params)
    controller.engage(0.0, nominal.state, platform, thrust_n=nominal.inputs.thrust_n)
    state = nominal.state
    absurd = TetherState(q=state.q, q_dot=[0.0, 1e200, 0.0], rotation_wr=state.rotation_wr,
                         omega_r=[0.0, 1e308, 0.0])
    # Twice: the second step's extrapolation 1.5 v_k - 0.5 v_(k-1) of two infinite v is NaN.
    first = controller.update(0.0, absurd, platform, flat, 0.004)
    assert all(math.isfinite(v) for v in (first.thrust_n, first.thrust_rate_n_s,
                                          *first.body_rates_flu, *first.torque_flu_nm))
    _assert_finite_hold(controller.update(0.004, absurd, platform, flat, 0.004))
    assert controller.update(0.008, state, platform, flat, 0.004).status != 'singularity_hold'
