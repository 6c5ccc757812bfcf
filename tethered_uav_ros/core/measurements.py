"""The measurements of the observers (Table 4.6): one frozen type per measurement.

The simulator's sensors (:mod:`tethered_uav_ros.sim.sensors`) produce them, the nodes'
message conversions (:mod:`tethered_uav_ros.nodes.conversions`) parse them from the ROS
topics, and the estimators (:mod:`tethered_uav_ros.estimation`) consume them; nothing else
defines a measurement type. Conventions (docs/conventions_and_model.md): body frame FLU,
world frame ENU, the link angles ``phi``, ``delta`` in the platform frame ``F_C``, SI units,
times in seconds on the sensors' clock.

Other sample types of the package are deliberately different things and say so in their
names: the raw source-frame IMU samples of the ingest
(:class:`~tethered_uav_ros.estimation.imu_preprocessing.RawImuSample`), the autopilot's FRD
sample (:class:`~tethered_uav_ros.protocols.mavlink_px4.ImuSampleFrd`) and the encoder
board's calibrated line with its sequence number and status
(:class:`~tethered_uav_ros.protocols.gimbal_board.GimbalSample`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Union

import numpy as np


def _finite_time(owner: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f'{owner}.t_s={value!r}: must be finite')
    return value


def _finite_scalar(owner: str, name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f'{owner}.{name}={value!r}: must be finite')
    return value


def _finite_vector3(owner: str, name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float).reshape(-1)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ValueError(f'{owner}.{name}={array.tolist()}: must be 3 finite values')
    return array


@dataclass(frozen=True, eq=False)
class ImuMeasurement:
    """One calibrated IMU sample in the body frame FLU, with the magnetometer.

    Attributes:
        t_s: sample time [s].
        specific_force_flu: accelerometer ``w5 = R_R^T (p_R'' + g e3)`` [m/s^2], (4.78): at
            rest ``+g`` along ``z_R`` (REP-145).
        gyro_flu: gyroscope ``w6 = omega_R`` (+ bias) [rad/s].
        mag_flu_tesla: magnetometer ``w7 = R_R^T h_W`` [T], (4.79).
    """

    t_s: float
    specific_force_flu: np.ndarray
    gyro_flu: np.ndarray
    mag_flu_tesla: np.ndarray

    def __post_init__(self) -> None:
        owner = 'ImuMeasurement'
        object.__setattr__(self, 't_s', _finite_time(owner, self.t_s))
        for name in ('specific_force_flu', 'gyro_flu', 'mag_flu_tesla'):
            object.__setattr__(self, name, _finite_vector3(owner, name, getattr(self, name)))


@dataclass(frozen=True)
class LinkLengthMeasurement:
    """One winch encoder sample: ``t_s`` [s], ``length_m`` = ``w2 = l`` [m]."""

    t_s: float
    length_m: float

    def __post_init__(self) -> None:
        owner = 'LinkLengthMeasurement'
        object.__setattr__(self, 't_s', _finite_time(owner, self.t_s))
        object.__setattr__(self, 'length_m', _finite_scalar(owner, 'length_m', self.length_m))


@dataclass(frozen=True)
class GimbalMeasurement:
    """One gimbal encoder sample: ``t_s`` [s], ``w3 = phi``, ``w4 = delta`` [rad] in ``F_C``."""

    t_s: float
    elevation_rad: float
    azimuth_rad: float

    def __post_init__(self) -> None:
        owner = 'GimbalMeasurement'
        object.__setattr__(self, 't_s', _finite_time(owner, self.t_s))
        for name in ('elevation_rad', 'azimuth_rad'):
            object.__setattr__(self, name, _finite_scalar(owner, name, getattr(self, name)))


@dataclass(frozen=True)
class AppliedInputs:
    """The inputs applied at ``t_s`` [s] as the controller reports them.

    ``controller/compensator``: ``f_R`` [N], ``f_R'`` [N/s], ``taubar_W`` [N] and
    ``taubar_W'`` [N/s] (the winch values are 0 for passive or fixed links). The observers
    use them as the known inputs of the model (Sect. 4.7).
    """

    t_s: float
    thrust_n: float
    thrust_rate_n_s: float
    winch_force_n: float
    winch_force_rate_n_s: float

    def __post_init__(self) -> None:
        owner = 'AppliedInputs'
        object.__setattr__(self, 't_s', _finite_time(owner, self.t_s))
        for name in ('thrust_n', 'thrust_rate_n_s', 'winch_force_n', 'winch_force_rate_n_s'):
            object.__setattr__(self, name, _finite_scalar(owner, name, getattr(self, name)))


#: A measurement of one of the observers' sensors.
Measurement = Union[ImuMeasurement, LinkLengthMeasurement, GimbalMeasurement]
