"""Sensor models: REP-145 specific force, noise statistics, biases, quantisation and rates."""

import math

import numpy as np
import pytest

from tethered_uav_ros.core.frames import rotation_from_euler_zyx
from tethered_uav_ros.core.model import Inputs, TetherState
from tethered_uav_ros.core.params import ActuatorParams, LinkParams, SystemParams, \
    VehicleParams
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig
from tethered_uav_ros.sim.platform_motion import StaticPlatform
from tethered_uav_ros.core.measurements import GimbalMeasurement, ImuMeasurement, \
    LinkLengthMeasurement
from tethered_uav_ros.sim.sensors import GimbalEncoderModel, ImuModel, SensorSuite, \
    WinchEncoderModel

G = 9.80665
VEHICLE = VehicleParams(mass_kg=1.5, inertia_kg_m2=((0.029, 0.0, 0.0), (0.0, 0.029, 0.0),
                                                    (0.0, 0.0, 0.055)))
PARAMS = SystemParams(VEHICLE, LinkParams('bar', force_min_n=-50.0, force_max_n=50.0),
                      ActuatorParams('fixed', fixed_length_m=2.0))
NO_INPUT = Inputs(0.0, np.zeros(3))
SAMPLES = 20000
# The sample standard deviation of N Gaussian samples has a relative spread 1/sqrt(2 N)
# (0.5 % for N = 20000): a 3 % bound is 6 sigma, so it fails only if the model is wrong
# (e.g. sigma = N instead of N sqrt(f) is off by a factor sqrt(200) = 14).
STD_RELATIVE_TOLERANCE = 0.03


def _resting_plant(attitude=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0)):
    """A rigid bar holding the vehicle at rest 2 m above the anchor (no thrust)."""
    tether = TetherState(q=[2.0, 0.5 * math.pi, 0.0], q_dot=[0.0, 0.0, 0.0],
                         rotation_wr=rotation_from_euler_zyx(*attitude), omega_r=omega)
    return CartesianPlant.from_tether_state(PARAMS, StaticPlatform([0.5, 1.0, 0.0]),
                                            PlantConfig(), 0.0, tether)


def _noiseless_imu(**kwargs):
    values = dict(accel_noise_density_m_s2_rt_hz=0.0, accel_bias_random_walk_m_s3_rt_hz=0.0,
                  gyro_noise_density_rad_s_rt_hz=0.0, gyro_bias_random_walk_rad_s2_rt_hz=0.0,
                  mag_noise_density_t_rt_hz=0.0)
    values.update(kwargs)
    return ImuModel(200.0, **values)


def test_imu_reads_plus_g_along_z_at_rest():
    plant = _resting_plant()
    # the vehicle is at rest: the rigid bar carries its weight
    np.testing.assert_allclose(plant.accelerations(plant.state, NO_INPUT)[0], 0.0,
                               atol=1e-12)
    sample = _noiseless_imu().sample(0.0, plant, NO_INPUT, np.random.default_rng(0))
    np.testing.assert_allclose(sample.specific_force_flu, [0.0, 0.0, G], atol=1e-12)


def test_imu_rotates_gravity_rates_and_field_into_flu():
    attitude = rotation_from_euler_zyx(0.7, -0.3, 0.4)
    plant = _resting_plant((0.7, -0.3, 0.4), omega=(0.1, -0.2, 0.3))
    field = np.array([0.0, 2.2e-5, -4.2e-5])
    sample = _noiseless_imu(magnetic_field_enu_t=field, gyro_bias_flu_rad_s=(0.01, 0.0, 0.0)
                            ).sample(0.0, plant, NO_INPUT, np.random.default_rng(0))
    np.testing.assert_allclose(sample.specific_force_flu, attitude.T @ [0.0, 0.0, G],
                               atol=1e-12)
    np.testing.assert_allclose(sample.gyro_flu, [0.11, -0.2, 0.3], atol=1e-15)
    np.testing.assert_allclose(sample.mag_flu_tesla, attitude.T @ field, atol=1e-18)


def test_imu_white_noise_and_constant_bias_statistics():
    rate_hz, accel_density, gyro_density, mag_density = 200.0, 2e-3, 1e-4, 1e-8
    accel_bias, gyro_bias = np.array([0.05, -0.02, 0.1]), np.array([0.003, 0.0, -0.002])
    imu = ImuModel(rate_hz, accel_noise_density_m_s2_rt_hz=accel_density,
                   accel_bias_flu_m_s2=accel_bias, accel_bias_random_walk_m_s3_rt_hz=0.0,
                   gyro_noise_density_rad_s_rt_hz=gyro_density, gyro_bias_flu_rad_s=gyro_bias,
                   gyro_bias_random_walk_rad_s2_rt_hz=0.0,
                   mag_noise_density_t_rt_hz=mag_density)
    plant = _resting_plant()
    rng = np.random.default_rng(42)
    samples = [imu.sample(k / rate_hz, plant, NO_INPUT, rng) for k in range(SAMPLES)]
    accel = np.array([s.specific_force_flu for s in samples]) - [0.0, 0.0, G]
    gyro = np.array([s.gyro_flu for s in samples])
    mag = np.array([s.mag_flu_tesla for s in samples]) - np.array(imu.magnetic_field_enu_t)
    for values, density, bias in ((accel, accel_density, accel_bias),
                                  (gyro, gyro_density, gyro_bias),
                                  (mag, mag_density, np.zeros(3))):
        sigma = density * math.sqrt(rate_hz)
        np.testing.assert_allclose(values.std(axis=0), sigma, rtol=STD_RELATIVE_TOLERANCE)
        # the mean's standard error is sigma / sqrt(N); 5 standard errors
        np.testing.assert_allclose(values.mean(axis=0), bias, rtol=0.0,
                                   atol=5.0 * sigma / math.sqrt(SAMPLES))
    # axes are independent: sample correlations are O(1/sqrt(N)) = 0.007
    correlation = np.corrcoef(accel.T)
    assert np.max(np.abs(correlation - np.eye(3))) < 0.05


def test_imu_bias_random_walk_statistics():
    rate_hz, accel_walk, gyro_walk = 100.0, 1e-3, 1e-4
    imu = ImuModel(rate_hz, accel_noise_density_m_s2_rt_hz=0.0,
                   accel_bias_random_walk_m_s3_rt_hz=accel_walk,
                   gyro_noise_density_rad_s_rt_hz=0.0,
                   gyro_bias_random_walk_rad_s2_rt_hz=gyro_walk, mag_noise_density_t_rt_hz=0.0)
    plant = _resting_plant()
    rng = np.random.default_rng(3)
    samples = [imu.sample(k / rate_hz, plant, NO_INPUT, rng) for k in range(SAMPLES)]
    accel = np.array([s.specific_force_flu for s in samples])
    gyro = np.array([s.gyro_flu for s in samples])
    # the first sample has no walk yet; each later one moved by density sqrt(1 / f)
    np.testing.assert_allclose(accel[0], [0.0, 0.0, G], atol=1e-12)
    np.testing.assert_allclose(np.diff(accel, axis=0).std(axis=0),
                               accel_walk / math.sqrt(rate_hz), rtol=STD_RELATIVE_TOLERANCE)
    np.testing.assert_allclose(np.diff(gyro, axis=0).std(axis=0),
                               gyro_walk / math.sqrt(rate_hz), rtol=STD_RELATIVE_TOLERANCE)


def test_encoders_quantise_and_add_noise():
    plant = _resting_plant()
    length = plant.state.link_length_m
    _, phi, delta = plant.tether_state().q
    rng = np.random.default_rng(11)
    exact_winch = WinchEncoderModel(100.0, resolution_m_per_count=1e-3)
    exact_gimbal = GimbalEncoderModel(100.0, resolution_rad_per_count=1e-3)
    reading = exact_winch.sample(0.0, plant, NO_INPUT, rng)
    assert abs(reading.length_m - length) <= 0.5e-3 + 1e-12
    assert reading.length_m / 1e-3 == pytest.approx(round(reading.length_m / 1e-3), abs=1e-9)
    angles = exact_gimbal.sample(0.0, plant, NO_INPUT, rng)
    assert abs(angles.elevation_rad - phi) <= 0.5e-3 + 1e-12
    assert abs(angles.azimuth_rad - delta) <= 0.5e-3 + 1e-12

    noisy_winch = WinchEncoderModel(100.0, resolution_m_per_count=1e-5, noise_std_m=2e-3)
    noisy_gimbal = GimbalEncoderModel(100.0, resolution_rad_per_count=1e-5,
                                      noise_std_rad=3e-3)
    lengths = np.array([noisy_winch.sample(0.0, plant, NO_INPUT, rng).length_m
                        for _ in range(SAMPLES)])
    gimbal = np.array([[m.elevation_rad, m.azimuth_rad] for m in
                       (noisy_gimbal.sample(0.0, plant, NO_INPUT, rng) for _ in range(SAMPLES))])
    # quantisation adds a uniform error of variance res^2 / 12 (here 1e-11): negligible
    assert lengths.std() == pytest.approx(2e-3, rel=STD_RELATIVE_TOLERANCE)
    np.testing.assert_allclose(gimbal.std(axis=0), 3e-3, rtol=STD_RELATIVE_TOLERANCE)
    np.testing.assert_allclose(gimbal.mean(axis=0), [phi, delta], rtol=0.0,
                               atol=5.0 * 3e-3 / math.sqrt(SAMPLES))


def _poll_one_second(models):
    """Stamps per measurement type of a suite polled at 1 kHz (the plant's rate) for 1 s."""
    plant = _resting_plant()
    suite = SensorSuite(models, np.random.default_rng(1))
    stamps = {ImuMeasurement: [], LinkLengthMeasurement: [], GimbalMeasurement: []}
    for k in range(1000):
        for measurement in suite.poll(k * 1e-3, plant, NO_INPUT):
            stamps[type(measurement)].append(measurement.t_s)
    return stamps


def test_suite_polls_each_sensor_at_its_rate():
    stamps = _poll_one_second([ImuModel(200.0), WinchEncoderModel(100.0),
                               GimbalEncoderModel(250.0)])
    assert [len(stamps[kind]) for kind in (ImuMeasurement, LinkLengthMeasurement,
                                           GimbalMeasurement)] == [200, 100, 250]
    # stamped with the poll time, spaced by 1 / rate
    np.testing.assert_allclose(np.diff(stamps[ImuMeasurement]), 5e-3, atol=1e-12)
    np.testing.assert_allclose(np.diff(stamps[LinkLengthMeasurement]), 10e-3, atol=1e-12)
    np.testing.assert_allclose(np.diff(stamps[GimbalMeasurement]), 4e-3, atol=1e-12)
    # a rate that does not divide the polling rate keeps its mean rate without drift
    odd = _poll_one_second([ImuModel(300.0)])[ImuMeasurement]
    assert len(odd) == 300
    assert set(np.round(np.diff(odd) * 1e3).astype(int)) == {3, 4}


def test_invalid_sensor_settings_are_rejected():
    with pytest.raises(ValueError, match='rate_hz'):
        ImuModel(0.0)
    with pytest.raises(ValueError, match='noise_std_m'):
        WinchEncoderModel(100.0, noise_std_m=-1.0)
    with pytest.raises(ValueError, match='rng'):
        SensorSuite([ImuModel()], np.random.RandomState(0))
