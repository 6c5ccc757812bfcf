"""Sensor models of the simulator: IMU (accelerometer, gyroscope, magnetometer) and encoders.

Measurement model of the observers (Sect. 4.7, docs/conventions_and_model.md, section 5),
in FLU:

- specific force ``w5 = R_R^T (p_R'' + g e3)``: at rest the accelerometer reads ``+g`` along
  ``z_R`` (REP-145);
- gyroscope ``w6 = omega_R``;
- magnetometer ``w7 = R_R^T h_W`` [T] for a configurable world field ``h_W`` (ENU);
- winch encoder ``l`` (the link actuator's pay-out), gimbal encoders ``phi``, ``delta`` in
  ``F_C``, each quantised to its resolution.

Noise: white noise of density ``N`` [unit/sqrt(Hz)] sampled at ``f`` [Hz] has the standard
deviation ``N sqrt(f)`` per sample (the convention of ``estimation.imu_preprocessing``); a
bias random walk of density ``N_b`` [unit/s/sqrt(Hz)] moves by ``N_b sqrt(1/f)`` per sample.
All randomness comes from the ``numpy.random.Generator`` given to :class:`SensorSuite`, drawn
in a fixed order, so a seed reproduces every sample. The samples are the measurement types of
:mod:`tethered_uav_ros.core.measurements`, the ones the nodes parse and the observers take.
"""

from __future__ import annotations

import math
from typing import Protocol, Sequence

import numpy as np

from tethered_uav_ros.core.measurements import (GimbalMeasurement, ImuMeasurement,
                                                LinkLengthMeasurement, Measurement)
from tethered_uav_ros.sim.plant import CartesianPlant, InputSource

#: Earth's field in ENU [T], mid-latitude northern hemisphere (north and down components).
DEFAULT_MAGNETIC_FIELD_ENU_T = (0.0, 2.2e-5, -4.2e-5)
#: Two sample times closer than this [s] are the same instant (float accumulation of dt).
_TIME_TOLERANCE_S = 1e-9


def _vector3(owner: str, value) -> np.ndarray:
    array = np.broadcast_to(np.asarray(value, dtype=float), (3,)).copy()
    if not np.all(np.isfinite(array)):
        raise ValueError(f'{owner}={value!r}: must be finite (scalar or 3 values)')
    return array


def _non_negative(owner: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f'{owner}={value!r}: must be finite and >= 0')
    return value


def _positive(owner: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f'{owner}={value!r}: must be finite and > 0')
    return value


class SensorModel(Protocol):
    """A sensor sampled at ``rate_hz`` [Hz]."""

    rate_hz: float

    def sample(self, t_s: float, plant: CartesianPlant, inputs: InputSource,
               rng: np.random.Generator) -> Measurement:
        """One measurement of the plant's current state, stamped ``t_s``."""


class ImuModel:
    """Accelerometer, gyroscope and magnetometer with white noise and biases (module doc).

    Each of the accelerometer and gyroscope has a constant bias plus a random walk started at
    zero; the magnetometer has white noise only.
    """

    def __init__(self, rate_hz: float = 200.0, *,
                 accel_noise_density_m_s2_rt_hz: float = 2.0e-3,
                 accel_bias_flu_m_s2=(0.0, 0.0, 0.0),
                 accel_bias_random_walk_m_s3_rt_hz: float = 1.0e-4,
                 gyro_noise_density_rad_s_rt_hz: float = 1.0e-4,
                 gyro_bias_flu_rad_s=(0.0, 0.0, 0.0),
                 gyro_bias_random_walk_rad_s2_rt_hz: float = 1.0e-5,
                 mag_noise_density_t_rt_hz: float = 1.0e-8,
                 magnetic_field_enu_t=DEFAULT_MAGNETIC_FIELD_ENU_T) -> None:
        self.rate_hz = _positive('ImuModel.rate_hz', rate_hz)
        root_rate = math.sqrt(self.rate_hz)
        root_period = math.sqrt(1.0 / self.rate_hz)
        self.accel_sigma = root_rate * _non_negative(
            'ImuModel.accel_noise_density_m_s2_rt_hz', accel_noise_density_m_s2_rt_hz)
        self.gyro_sigma = root_rate * _non_negative(
            'ImuModel.gyro_noise_density_rad_s_rt_hz', gyro_noise_density_rad_s_rt_hz)
        self.mag_sigma = root_rate * _non_negative('ImuModel.mag_noise_density_t_rt_hz',
                                                   mag_noise_density_t_rt_hz)
        self.accel_walk_sigma = root_period * _non_negative(
            'ImuModel.accel_bias_random_walk_m_s3_rt_hz', accel_bias_random_walk_m_s3_rt_hz)
        self.gyro_walk_sigma = root_period * _non_negative(
            'ImuModel.gyro_bias_random_walk_rad_s2_rt_hz', gyro_bias_random_walk_rad_s2_rt_hz)
        self.accel_bias_constant = _vector3('ImuModel.accel_bias_flu_m_s2', accel_bias_flu_m_s2)
        self.gyro_bias_constant = _vector3('ImuModel.gyro_bias_flu_rad_s', gyro_bias_flu_rad_s)
        self.magnetic_field_enu_t = _vector3('ImuModel.magnetic_field_enu_t',
                                             magnetic_field_enu_t)
        self._accel_walk = np.zeros(3)
        self._gyro_walk = np.zeros(3)

    @property
    def accel_bias_flu_m_s2(self) -> np.ndarray:
        """The accelerometer's current total bias [m/s^2]."""
        return self.accel_bias_constant + self._accel_walk

    @property
    def gyro_bias_flu_rad_s(self) -> np.ndarray:
        """The gyroscope's current total bias [rad/s]."""
        return self.gyro_bias_constant + self._gyro_walk

    def sample(self, t_s: float, plant: CartesianPlant, inputs: InputSource,
               rng: np.random.Generator) -> ImuMeasurement:
        """Sample ``(w5, w6, w7)`` of the plant's current state plus noise and bias.

        The biases then take one random-walk step.
        """
        state = plant.state
        applied = inputs(state.t_s) if callable(inputs) else inputs
        acceleration_w = plant.accelerations(state, applied)[0]
        rotation_t = state.rotation_wr.T
        specific_force = rotation_t @ (acceleration_w
                                       + np.array([0.0, 0.0, plant.params.gravity_m_s2]))
        noise = rng.standard_normal(9)
        measurement = ImuMeasurement(
            t_s=float(t_s),
            specific_force_flu=specific_force + self.accel_bias_flu_m_s2
            + self.accel_sigma * noise[0:3],
            gyro_flu=state.omega_r + self.gyro_bias_flu_rad_s + self.gyro_sigma * noise[3:6],
            mag_flu_tesla=rotation_t @ self.magnetic_field_enu_t + self.mag_sigma * noise[6:9])
        walk = rng.standard_normal(6)
        self._accel_walk = self._accel_walk + self.accel_walk_sigma * walk[0:3]
        self._gyro_walk = self._gyro_walk + self.gyro_walk_sigma * walk[3:6]
        return measurement


def _quantize(value: float, resolution: float) -> float:
    return round(value / resolution) * resolution


class WinchEncoderModel:
    """The winch's pay-out ``l`` [m] from encoder counts.

    Gaussian noise [m] (e.g. cable stretch or drum slip) is added, then the value is
    quantised to ``resolution_m_per_count``.
    """

    def __init__(self, rate_hz: float = 100.0, resolution_m_per_count: float = 1.0e-4,
                 noise_std_m: float = 0.0) -> None:
        self.rate_hz = _positive('WinchEncoderModel.rate_hz', rate_hz)
        self.resolution_m_per_count = _positive('WinchEncoderModel.resolution_m_per_count',
                                                resolution_m_per_count)
        self.noise_std_m = _non_negative('WinchEncoderModel.noise_std_m', noise_std_m)

    def sample(self, t_s: float, plant: CartesianPlant, inputs: InputSource,
               rng: np.random.Generator) -> LinkLengthMeasurement:
        """``l`` of the plant's link actuator, noisy and quantised."""
        noisy = plant.state.link_length_m + self.noise_std_m * rng.standard_normal()
        return LinkLengthMeasurement(float(t_s), _quantize(noisy, self.resolution_m_per_count))


class GimbalEncoderModel:
    """The link angles ``(phi, delta)`` [rad] in ``F_C`` from a two-axis encoder.

    Gaussian noise [rad] is added, then the value is quantised to
    ``resolution_rad_per_count``.
    """

    def __init__(self, rate_hz: float = 100.0,
                 resolution_rad_per_count: float = 2.0 * math.pi / 2 ** 14,
                 noise_std_rad: float = 0.0) -> None:
        self.rate_hz = _positive('GimbalEncoderModel.rate_hz', rate_hz)
        self.resolution_rad_per_count = _positive(
            'GimbalEncoderModel.resolution_rad_per_count', resolution_rad_per_count)
        self.noise_std_rad = _non_negative('GimbalEncoderModel.noise_std_rad', noise_std_rad)

    def sample(self, t_s: float, plant: CartesianPlant, inputs: InputSource,
               rng: np.random.Generator) -> GimbalMeasurement:
        """``(phi, delta)`` by inverse kinematics of the plant's state, noisy and quantised."""
        _, phi, delta = plant.tether_state().q
        noise = self.noise_std_rad * rng.standard_normal(2)
        resolution = self.resolution_rad_per_count
        return GimbalMeasurement(float(t_s), _quantize(float(phi) + noise[0], resolution),
                                 _quantize(float(delta) + noise[1], resolution))


class SensorSuite:
    """Several sensors, each at its own rate, sharing one seeded generator.

    Sample times of a sensor at ``rate`` are ``t_first + k / rate`` (``t_first``: the first
    :meth:`poll`), so the rate holds without drift whatever the polling step; a poll later
    than several sample times yields one (the latest) sample of that sensor.
    """

    def __init__(self, models: Sequence[SensorModel], rng: np.random.Generator) -> None:
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f'SensorSuite.rng={rng!r}: must be a numpy.random.Generator')
        self.models = tuple(models)
        self._rng = rng
        self._t_first: float | None = None
        self._next_index = [0] * len(self.models)

    def poll(self, t_s: float, plant: CartesianPlant,
             inputs: InputSource) -> list[Measurement]:
        """Return the measurements due at ``t_s`` [s] (normally ``plant.t_s``), in order."""
        t_s = float(t_s)
        if self._t_first is None:
            self._t_first = t_s
        elapsed = t_s - self._t_first
        due = []
        for index, model in enumerate(self.models):
            if elapsed + _TIME_TOLERANCE_S >= self._next_index[index] / model.rate_hz:
                due.append(model.sample(t_s, plant, inputs, self._rng))
                self._next_index[index] = math.floor(
                    (elapsed + _TIME_TOLERANCE_S) * model.rate_hz) + 1
        return due
