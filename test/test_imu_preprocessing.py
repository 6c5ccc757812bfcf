"""ROS-free tests of the IMU ingest core (frames, validation, bias calibration, covariances)."""

import math

import numpy as np
import pytest

from tethered_uav_ros.core import frames
from tethered_uav_ros.core.errors import InvalidParameterError
from tethered_uav_ros.core.params import STANDARD_GRAVITY_M_S2
from tethered_uav_ros.estimation.imu_preprocessing import (NOT_PROVIDED_COVARIANCE,
                                                           CalibrationState, ImuIngestConfig,
                                                           ImuPreprocessor, ImuResult,
                                                           MagResult, Rejected, RejectCause,
                                                           source_frame_for)

G = STANDARD_GRAVITY_M_S2
# Exact arithmetic: the FRD -> FLU map only flips signs, so results must match to rounding.
EXACT = 1e-12


def _uncalibrated(**overrides) -> ImuPreprocessor:
    return ImuPreprocessor(ImuIngestConfig(calibration_duration_s=0.0, **overrides))


def test_frd_sample_maps_to_flu_with_asymmetric_values():
    pre = _uncalibrated(source_frame='frd')
    result = pre.process((0.0, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3)))
    assert isinstance(result, ImuResult)
    # Asymmetric on purpose: a swapped or unflipped axis would show.
    np.testing.assert_allclose(result.accel_flu_m_s2, (1.0, -2.0, -3.0), atol=EXACT)
    np.testing.assert_allclose(result.gyro_flu_rad_s, (0.1, -0.2, -0.3), atol=EXACT)
    assert result.calibrated and pre.calibration_state is CalibrationState.DISABLED


def test_px4_rest_reading_becomes_plus_g_on_flu_z():
    # REP-145: specific force at rest reads +g on z of FLU; PX4 (FRD) reads -g on its z.
    result = _uncalibrated().process((0.0, (0.0, 0.0, -G), (0.0, 0.0, 0.0)))
    np.testing.assert_allclose(result.accel_flu_m_s2, (0.0, 0.0, G), atol=EXACT)


def test_flu_source_and_per_sample_frame_override():
    pre = _uncalibrated(source_frame='flu')
    flu = pre.process((0.0, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3)))
    np.testing.assert_allclose(flu.accel_flu_m_s2, (1.0, 2.0, 3.0), atol=EXACT)
    frd = pre.process((0.01, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3)),
                      source_frame_for('imu_frd', 'flu'))
    np.testing.assert_allclose(frd.accel_flu_m_s2, (1.0, -2.0, -3.0), atol=EXACT)
    assert source_frame_for('imu_link', 'flu') == 'flu'
    assert source_frame_for('imu_link', 'frd') == 'frd'
    assert source_frame_for('base_link_frd', 'flu') == 'frd'


@pytest.mark.parametrize('sample', [
    (0.0, (math.nan, 0.0, G), (0.0, 0.0, 0.0)),
    (0.0, (0.0, 0.0, G), (0.0, math.inf, 0.0)),
    (math.nan, (0.0, 0.0, G), (0.0, 0.0, 0.0)),
])
def test_non_finite_samples_are_rejected_and_counted(sample):
    pre = _uncalibrated()
    result = pre.process(sample)
    assert isinstance(result, Rejected) and result.cause is RejectCause.NON_FINITE
    assert pre.rejected['non_finite'] == 1 and pre.accepted == 0
    # The rejection left no state behind: a valid sample at t = 0 is still accepted.
    assert isinstance(pre.process((0.0, (0.0, 0.0, G), (0.0, 0.0, 0.0))), ImuResult)


def test_timestamp_order_rate_and_range_rejections_are_counted_by_cause():
    pre = _uncalibrated(max_rate_hz=1000.0, min_rate_hz=50.0, nominal_rate_hz=250.0,
                        accel_range_m_s2=100.0, gyro_range_rad_s=10.0)
    rest = ((0.0, 0.0, G), (0.0, 0.0, 0.0))
    assert isinstance(pre.process((1.0, *rest)), ImuResult)
    outcomes = [
        pre.process((0.99, *rest)),                         # older than the last accepted
        pre.process((1.0, *rest)),                          # equal: not strictly increasing
        pre.process((1.0005, *rest)),                       # 0.5 ms < 1 / 1000 Hz
        pre.process((1.01, (0.0, 100.5, 0.0), (0.0, 0.0, 0.0))),
        pre.process((1.01, (0.0, 0.0, G), (0.0, 0.0, -10.5))),
    ]
    assert [r.cause for r in outcomes] == [
        RejectCause.TIMESTAMP_ORDER, RejectCause.TIMESTAMP_ORDER, RejectCause.RATE_HIGH,
        RejectCause.ACCEL_RANGE, RejectCause.GYRO_RANGE]
    assert pre.rejected == {'non_finite': 0, 'accel_range': 1, 'gyro_range': 1,
                            'timestamp_order': 2, 'rate_high': 1}
    # After the rejections the next in-order sample is accepted.
    assert isinstance(pre.process((1.01, *rest)), ImuResult)
    assert pre.accepted == 2


def test_gap_longer_than_min_rate_is_counted_but_accepted():
    pre = _uncalibrated(min_rate_hz=50.0)
    rest = ((0.0, 0.0, G), (0.0, 0.0, 0.0))
    assert not pre.process((0.0, *rest)).after_gap
    assert not pre.process((0.01, *rest)).after_gap
    late = pre.process((0.2, *rest))                     # 190 ms > 1 / 50 Hz
    assert isinstance(late, ImuResult) and late.after_gap
    assert pre.gaps == 1 and sum(pre.rejected.values()) == 0


def _stationary_stream(rng, bias_frd, n, rate_hz, t0_s, gyro_sigma, accel_sigma):
    for k in range(n):
        accel = np.array([0.0, 0.0, -G]) + rng.normal(0.0, accel_sigma, 3)
        gyro = bias_frd + rng.normal(0.0, gyro_sigma, 3)
        yield (t0_s + k / rate_hz, accel, gyro)


def test_bias_calibration_estimates_a_seeded_random_bias():
    rng = np.random.default_rng(20261213)
    config = ImuIngestConfig(source_frame='frd', calibration_duration_s=2.0)
    rate_hz = config.nominal_rate_hz
    gyro_sigma = config.gyro_noise_density_rad_s_sqrt_hz * math.sqrt(rate_hz)
    accel_sigma = config.accel_noise_density_m_s2_sqrt_hz * math.sqrt(rate_hz)
    bias_frd = rng.uniform(-0.05, 0.05, 3)
    pre = ImuPreprocessor(config)
    results = [pre.process(s) for s in _stationary_stream(
        rng, bias_frd, 600, rate_hz, 10.0, gyro_sigma, accel_sigma)]
    # 2 s at 250 Hz: the window closes at sample 501 (index 500), not before.
    assert not any(r.calibrated for r in results[:500])
    assert all(r.calibrated for r in results[500:])
    # Mean of 501 samples with sigma = 3.2e-3 rad/s: standard error 1.4e-4 rad/s; 1e-3 is
    # about 7 standard errors, so a correct estimator passes and a missing FRD -> FLU flip
    # of a bias component (error >= 2 |b| unless |b| < 5e-4) fails.
    np.testing.assert_allclose(pre.gyro_bias_flu_rad_s, frames.vector_frd_to_flu(bias_frd),
                               atol=1e-3)
    assert np.max(np.abs(bias_frd)) > 5e-3  # the seeded bias is not trivially zero
    # After calibration the output rate is the true rate (zero) up to sample noise.
    residual = np.array([r.gyro_flu_rad_s for r in results[500:]])
    np.testing.assert_allclose(residual.mean(axis=0), 0.0, atol=1e-3)


def test_motion_restarts_the_calibration_window():
    rng = np.random.default_rng(7)
    config = ImuIngestConfig(calibration_duration_s=1.0, nominal_rate_hz=100.0)
    pre = ImuPreprocessor(config)
    bias_frd = np.array([0.02, -0.01, 0.03])
    for sample in _stationary_stream(rng, bias_frd, 80, 100.0, 0.0, 1e-3, 1e-2):
        assert not pre.process(sample).calibrated
    # A rotation of 0.5 rad/s (> the 0.1 rad/s stationary threshold) during calibration.
    moving = pre.process((0.80, (0.0, 0.0, -G), bias_frd + np.array([0.5, 0.0, 0.0])))
    assert not moving.calibrated and pre.calibration_restarts == 1
    results = [pre.process(s) for s in _stationary_stream(
        rng, bias_frd, 150, 100.0, 0.81, 1e-3, 1e-2)]
    # The new window starts at 0.81 s and needs 1.0 s: calibrated from the sample at 1.81 s.
    assert [r.calibrated for r in results].index(True) == 100
    # The moving sample is not in the mean: its 0.5 rad/s would shift the estimate by
    # 0.5 / 101 = 5e-3 rad/s; the noise alone gives 1e-3 / sqrt(101) = 1e-4 rad/s.
    np.testing.assert_allclose(pre.gyro_bias_flu_rad_s, frames.vector_frd_to_flu(bias_frd),
                               atol=1e-3)


def test_accelerometer_off_gravity_is_not_stationary():
    pre = ImuPreprocessor(ImuIngestConfig(calibration_duration_s=0.1, nominal_rate_hz=100.0))
    # 2 g along z: far outside the 0.5 m/s^2 tolerance, so the window never fills.
    for k in range(50):
        pre.process((k / 100.0, (0.0, 0.0, -2.0 * G), (0.0, 0.0, 0.0)))
    assert not pre.calibrated


def test_covariance_layout_is_row_major_diagonal_and_orientation_not_provided():
    config = ImuIngestConfig(accel_noise_density_m_s2_sqrt_hz=3e-3,
                             gyro_noise_density_rad_s_sqrt_hz=5e-4, nominal_rate_hz=400.0,
                             mag_noise_tesla=2e-7, calibration_duration_s=0.0)
    pre = ImuPreprocessor(config)
    result = pre.process((0.0, (0.0, 0.0, -G), (0.0, 0.0, 0.0)))
    accel_var = 3e-3 ** 2 * 400.0
    gyro_var = 5e-4 ** 2 * 400.0
    for cov, var in ((result.accel_covariance, accel_var), (result.gyro_covariance, gyro_var)):
        assert len(cov) == 9
        np.testing.assert_allclose(np.reshape(cov, (3, 3)), var * np.eye(3), rtol=1e-12)
    assert result.orientation_covariance == NOT_PROVIDED_COVARIANCE
    assert result.orientation_covariance[0] == -1.0
    mag = pre.process_mag((0.0, (2e-5, -1e-5, 4e-5)))
    np.testing.assert_allclose(np.reshape(mag.mag_covariance, (3, 3)), 4e-14 * np.eye(3),
                               rtol=1e-12)


def test_magnetometer_conversion_and_validation():
    pre = _uncalibrated(source_frame='frd', mag_range_tesla=1e-3)
    mag = pre.process_mag((0.0, (2e-5, 1e-5, 4e-5)))
    assert isinstance(mag, MagResult)
    np.testing.assert_allclose(mag.mag_flu_tesla, (2e-5, -1e-5, -4e-5), atol=1e-18)
    assert pre.process_mag((0.01, (math.nan, 0.0, 0.0))).cause is RejectCause.NON_FINITE
    assert pre.process_mag((0.01, (2e-3, 0.0, 0.0))).cause is RejectCause.MAG_RANGE
    assert pre.process_mag((-1.0, (0.0, 0.0, 0.0))).cause is RejectCause.TIMESTAMP_ORDER
    assert pre.mag_rejected == {'non_finite': 1, 'mag_range': 1, 'timestamp_order': 1,
                                'rate_high': 0}
    # The magnetometer stream has its own clock: an IMU sample at t = 0 is still accepted.
    assert isinstance(pre.process((0.0, (0.0, 0.0, -G), (0.0, 0.0, 0.0))), ImuResult)


def test_magnetometer_gaps_are_judged_by_the_magnetometer_rate_band():
    # A 20 Hz magnetometer (PX4's mag is slower than its IMU) is no gap, whatever the IMU's
    # min_rate_hz (50 Hz here); a 0.5 s silence is one (below mag_min_rate_hz = 5 Hz).
    pre = _uncalibrated(min_rate_hz=50.0)
    for k in range(20):
        assert isinstance(pre.process_mag((0.05 * k, (2e-5, 0.0, 4e-5))), MagResult)
    assert pre.mag_gaps == 0
    assert isinstance(pre.process_mag((0.95 + 0.5, (2e-5, 0.0, 4e-5))), MagResult)
    assert pre.mag_gaps == 1


@pytest.mark.parametrize('overrides, field', [
    ({'source_frame': 'ned'}, 'source_frame'),
    ({'mag_min_rate_hz': 600.0}, 'mag_min_rate_hz'),
    ({'min_rate_hz': 500.0, 'max_rate_hz': 400.0}, 'min_rate_hz'),
    ({'nominal_rate_hz': 10.0}, 'nominal_rate_hz'),
    ({'calibration_duration_s': -1.0}, 'calibration_duration_s'),
    ({'gyro_range_rad_s': math.nan}, 'gyro_range_rad_s'),
    ({'stationary_accel_tolerance_m_s2': 10.0}, 'stationary_accel_tolerance_m_s2'),
])
def test_config_validation_names_field_value_and_rule(overrides, field):
    with pytest.raises(InvalidParameterError) as info:
        ImuIngestConfig(**overrides)
    assert info.value.name == field and 'must' in info.value.rule
    assert repr(overrides[field]) in str(info.value)
