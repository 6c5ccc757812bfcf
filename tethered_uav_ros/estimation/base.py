"""The state estimators' common interface (Table 4.6): measurements in, one estimate out.

Measurements are timestamped and asynchronous (IMU at 200-250 Hz, encoders at 100 Hz); each
``update_*`` call consumes one sample at its own time stamp and :meth:`StateEstimator.estimate`
predicts to any requested time. The measurement types are those of
:mod:`tethered_uav_ros.core.measurements` (:class:`~tethered_uav_ros.core.measurements.
ImuMeasurement`, :class:`~tethered_uav_ros.core.measurements.LinkLengthMeasurement`,
:class:`~tethered_uav_ros.core.measurements.GimbalMeasurement`), the ones the simulator's
sensors produce and the nodes parse.

The estimate is covariance-free (high-gain observers and a complementary filter have none);
its health says whether the estimate has converged, whether the last correction was skipped
because the link force was too small ((4.106): prediction only), which sign of ``eta`` the
planar observer selected, and when each sensor was last used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Protocol, runtime_checkable

import numpy as np

from tethered_uav_ros.core.measurements import (GimbalMeasurement, ImuMeasurement,
                                                LinkLengthMeasurement)
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.platform import PlatformState


def _optional_time(owner: str, value: Optional[float]) -> Optional[float]:
    if value is None:
        return None
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f'{owner}={value!r}: must be finite or None (never updated)')
    return value


@dataclass(frozen=True)
class SensorTimes:
    """Time [s] of the last sample each source delivered (``None``: never).

    Attributes:
        imu_s, link_length_s, gimbal_s: measurements.
        inputs_s: the applied inputs (``controller/compensator``).
        platform_s: the platform state.
    """

    imu_s: Optional[float] = None
    link_length_s: Optional[float] = None
    gimbal_s: Optional[float] = None
    inputs_s: Optional[float] = None
    platform_s: Optional[float] = None

    def __post_init__(self) -> None:
        for name in ('imu_s', 'link_length_s', 'gimbal_s', 'inputs_s', 'platform_s'):
            object.__setattr__(self, name,
                               _optional_time(f'SensorTimes.{name}', getattr(self, name)))


@dataclass(frozen=True)
class EstimatorHealth:
    """Covariance-free health of an estimate.

    Attributes:
        converged: the estimator's own convergence test passed (see each estimator).
        prediction_only: the last correction was skipped because ``|f_L|`` was below the
            threshold (4.106) or the measurement geometry was degenerate.
        eta_sign: the sign of ``eta = f_L / m`` the planar observer selected (+1 / -1); the
            general observer reports the sign of ``f_L`` it used in (4.80) (0 before any).
        sign_confirmed: the planar observer has switched the other sign's observer off
            (Sect. 4.8.4); the general observer reports ``True`` for a cable or strut (sign
            known from the link type) and ``False`` for a bar.
        last_update: time of the last sample of each source.
    """

    converged: bool
    prediction_only: bool
    eta_sign: int
    sign_confirmed: bool
    last_update: SensorTimes

    def __post_init__(self) -> None:
        if self.eta_sign not in (-1, 0, 1):
            raise ValueError(f'EstimatorHealth.eta_sign={self.eta_sign!r}: must be -1, 0 or +1')


@dataclass(frozen=True, eq=False)
class Estimate:
    """The estimate of the state ``x`` of (4.15) at ``t_s``.

    Attributes:
        t_s: time of the estimate [s].
        state: ``(q, q', R_R, omega_R)``; ``omega_R`` is the bias-corrected gyro.
        link_force_n: estimate of ``f_L`` [N] (positive = tension).
        gyro_bias_flu_rad_s: the gyro bias the estimator subtracts [rad/s] (FLU).
        health: :class:`EstimatorHealth`.
    """

    t_s: float
    state: TetherState
    link_force_n: float
    gyro_bias_flu_rad_s: np.ndarray
    health: EstimatorHealth

    def __post_init__(self) -> None:
        for name in ('t_s', 'link_force_n'):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f'Estimate.{name}={value!r}: must be finite')
            object.__setattr__(self, name, value)
        bias = np.asarray(self.gyro_bias_flu_rad_s, dtype=float).reshape(3)
        if not np.all(np.isfinite(bias)):
            raise ValueError(f'Estimate.gyro_bias_flu_rad_s={bias.tolist()}: must be finite')
        object.__setattr__(self, 'gyro_bias_flu_rad_s', bias)


@runtime_checkable
class StateEstimator(Protocol):
    """One interface for every observer of Table 4.6 (general HGO, planar IMU-only)."""

    def update_imu(self, meas: ImuMeasurement) -> None:
        """Consume one IMU sample (accelerometer, gyro, magnetometer; FLU)."""

    def update_link_length(self, meas: LinkLengthMeasurement) -> None:
        """Consume one winch encoder sample."""

    def update_gimbal(self, meas: GimbalMeasurement) -> None:
        """Consume one gimbal encoder sample."""

    def set_inputs(self, t_s: float, thrust_n: float, thrust_rate_n_s: float,
                   winch_force_n: float) -> None:
        """Applied ``f_R`` [N], ``f_R'`` [N/s], ``taubar_W`` [N] (``controller/compensator``)."""

    def set_platform(self, platform_state: PlatformState, t_s: float | None = None) -> None:
        """The platform motion ``X_C`` (Sect. 4.7.2); ``t_s`` [s] stamps it for the health."""

    def estimate(self, t_s: float) -> Estimate:
        """The state estimate predicted to ``t_s`` [s] (no later measurement is used)."""


class EstimatorFailure(ValueError):
    """No finite estimate exists (e.g. a poisoned internal state or an overflowing model).

    ``cause`` names it (``state_not_finite``, ``state_invalid``); the observer restarts the
    affected parts from its next samples, so a caller publishes nothing for this request,
    reports the failure and asks again later.
    """

    def __init__(self, cause: str, detail: str) -> None:
        self.cause = cause
        super().__init__(f'estimate unavailable ({cause}): {detail}')
