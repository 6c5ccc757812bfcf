"""The state estimate while the vehicle stands on the platform's surface.

On its feet the vehicle moves with the deck, and the general observer's two model-based
pieces do not hold: (4.80) reads the link direction from ``f_R e3 - m w5``, which now also
holds the surface's force, and the HGO's ``sigma`` (4.11) predicts an acceleration the
surface prevents. :class:`GroundEstimator` therefore uses what is true on the surface:

- attitude: the accelerometer measures the deck point's acceleration,
  ``w5 = R_R^T (a_P + g e3)`` with ``a_P = p_C'' + R_C (omega_C' x r + omega_C x (omega_C x
  r))`` the rigid-body acceleration of the vehicle's point ``r`` (in ``F_C``) of the deck
  (the transport terms of (4.7) at ``q' = q'' = 0``), so a TRIAD of
  ``(w5, a_P + g e3)`` with the magnetometer (4.81)-(4.83), fused with the gyro in the
  same complementary filter as in flight (:mod:`~tethered_uav_ros.estimation.attitude`);
- ``q``: the encoders directly, ``q' = 0`` (at rest relative to the deck).

A host switches to it at touchdown and back to the general observer at lift-off,
initialising each from the other (``tools/operation.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tethered_uav_ros.core.frames import E3, hat
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import check_fields, param
from tethered_uav_ros.estimation.attitude import (AttitudeFilterConfig,
                                                  ComplementaryAttitudeFilter, triad)
from tethered_uav_ros.estimation.base import Estimate, EstimatorHealth, SensorTimes
from tethered_uav_ros.estimation.hgo import DEFAULT_MAGNETIC_FIELD_ENU_T


def deck_point_acceleration_w(platform: PlatformState, point_c: np.ndarray) -> np.ndarray:
    """``a_P`` [m/s^2] in ``F_W`` of the deck point ``point_c`` [m] in ``F_C`` ((4.7), q' = 0)."""
    omega = hat(platform.angular_velocity_c)
    return platform.acceleration_w + platform.rotation_wc @ (
        hat(platform.angular_velocity_c_dot) @ point_c + omega @ (omega @ point_c))


class GroundEstimator:
    """Attitude and link coordinates of a vehicle standing on the surface (module docstring).

    Args:
        params: the system (gravity).
        attitude: the complementary filter's gains.
        magnetic_field_enu_t: ``h_W`` [T] (its direction).
    """

    def __init__(self, params: SystemParams,
                 attitude: AttitudeFilterConfig | None = None,
                 magnetic_field_enu_t=DEFAULT_MAGNETIC_FIELD_ENU_T) -> None:
        self.params = params
        self.attitude = ComplementaryAttitudeFilter(attitude or AttitudeFilterConfig())
        self._field_w = np.asarray(magnetic_field_enu_t, dtype=float)
        self._platform = PlatformState.static()
        self._q = np.array([params.link.length_min_m, 0.0, 0.0])

    def initialize(self, state: TetherState) -> None:
        """Start from ``state`` (its attitude and ``q``)."""
        self.attitude.reset(state.rotation_wr)
        self._q = np.array(state.q, dtype=float)

    def set_platform(self, platform: PlatformState) -> None:
        """The platform motion ``X_C`` now."""
        self._platform = platform

    def update_imu(self, meas) -> None:
        """Gyro prediction corrected by the TRIAD of the deck point's specific force."""
        length, phi, delta = self._q
        point_c = length * np.array([math.cos(delta) * math.cos(phi), -math.sin(delta),
                                     math.cos(delta) * math.sin(phi)])
        expected_w = (deck_point_acceleration_w(self._platform, point_c)
                      + self.params.gravity_m_s2 * E3)
        measured = triad(np.asarray(meas.specific_force_flu, dtype=float), expected_w,
                         np.asarray(meas.mag_flu_tesla, dtype=float), self._field_w, 0.1)
        self.attitude.update(float(meas.t_s), meas.gyro_flu, measured)

    def update_link_length(self, meas) -> None:
        """The winch encoder's ``l``."""
        self._q[0] = float(meas.length_m)

    def update_gimbal(self, meas) -> None:
        """The gimbal encoders' ``phi``, ``delta``."""
        self._q[1], self._q[2] = float(meas.elevation_rad), float(meas.azimuth_rad)

    def estimate(self, t_s: float) -> TetherState:
        """``(q, 0, R^, omega^)`` at ``t_s``."""
        return TetherState(q=self._q.copy(), q_dot=np.zeros(3),
                           rotation_wr=self.attitude.predict(t_s),
                           omega_r=self.attitude.omega_flu_rad_s)


@dataclass(frozen=True)
class GroundSettings:
    """The estimator's ground mode (``ground.*``).

    Attributes:
        enabled: the ground estimator replaces the general observer while the vehicle
            stands on the surface: from the start, and whenever the controller's
            ``operation/phase`` is a phase on the feet.
    """

    enabled: bool = param(False, description='on the surface (at the start, and while '
                          "operation/phase is a phase on the feet) the ground estimator "
                          'replaces the general observer (docs/operation.md)', unit='bool',
                          name='enabled')

    def __post_init__(self) -> None:
        check_fields(self, 'ground.')


class SurfaceSwitchingEstimator:
    """The general observer in the air, :class:`GroundEstimator` on the feet.

    The hand-over of the in-process runner (``tools/operation.py``) for the ``estimator``
    node: :meth:`set_on_surface` switches at lift-off (the general observer initialised from
    the ground estimate, its attitude trusted) and at touchdown (the ground estimator from
    the observer's estimate). Only the estimator in use is fed (the other starts from it at
    the hand-over). On the feet the estimate is ``(q, 0, R^, omega^)`` with the link force the
    winch's ``-taubar_W`` (4.6) at rest, and the health of a converged estimate.

    Args:
        params: the system.
        observer: the general observer (:class:`~tethered_uav_ros.estimation.hgo.
            GeneralObserver`).
        on_surface: where the vehicle is at the start.
        magnetic_field_enu_t: ``h_W`` [T] of the ground estimator's TRIAD.
    """

    def __init__(self, params: SystemParams, observer, on_surface: bool = True,
                 magnetic_field_enu_t=DEFAULT_MAGNETIC_FIELD_ENU_T) -> None:
        self.params = params
        self.observer = observer
        self.ground = GroundEstimator(params, magnetic_field_enu_t=magnetic_field_enu_t)
        self.on_surface = bool(on_surface)
        self.hand_overs = 0
        self._winch_force_n = 0.0
        self._times = {'imu_s': None, 'link_length_s': None, 'gimbal_s': None,
                       'inputs_s': None, 'platform_s': None}

    def __getattr__(self, name: str):
        # set_eps, backend, backend_reason, ...: the general observer's.
        return getattr(self.__dict__['observer'], name)

    def initialize(self, t_s: float, state: TetherState, attitude_trusted: bool = False) -> None:
        """Start both from ``state`` (the estimator's quasi-static start-up)."""
        self.observer.initialize(t_s, state, attitude_trusted=attitude_trusted)
        self.ground.initialize(state)

    def set_on_surface(self, on_surface: bool, t_s: float) -> bool:
        """Switch to the ground estimator (``True``) or the observer; returns if it switched."""
        on_surface = bool(on_surface)
        if on_surface == self.on_surface:
            return False
        if on_surface:
            self.ground.initialize(self.observer.estimate(t_s).state)
        else:
            self.observer.initialize(t_s, self.ground.estimate(t_s), attitude_trusted=True)
        self.on_surface = on_surface
        self.hand_overs += 1
        return True

    def ground_time_s(self) -> float | None:
        """The newest IMU stamp [s] (the hand-over's time), or ``None`` before the first."""
        return self._times['imu_s']

    def update_imu(self, meas) -> None:
        """An IMU sample to the estimator in use."""
        self._times['imu_s'] = float(meas.t_s)
        (self.ground if self.on_surface else self.observer).update_imu(meas)

    def update_link_length(self, meas) -> None:
        """A winch encoder sample to the estimator in use."""
        self._times['link_length_s'] = float(meas.t_s)
        (self.ground if self.on_surface else self.observer).update_link_length(meas)

    def update_gimbal(self, meas) -> None:
        """A gimbal encoder sample to the estimator in use."""
        self._times['gimbal_s'] = float(meas.t_s)
        (self.ground if self.on_surface else self.observer).update_gimbal(meas)

    def set_inputs(self, t_s: float, thrust_n: float, thrust_rate_n_s: float,
                   winch_force_n: float) -> None:
        """The applied inputs: to the observer always (its input history spans the switch)."""
        self.observer.set_inputs(t_s, thrust_n, thrust_rate_n_s, winch_force_n)
        self._winch_force_n = float(winch_force_n)
        self._times['inputs_s'] = float(t_s)

    def set_platform(self, platform_state: PlatformState, t_s: float | None = None) -> None:
        """The platform motion to both (the ground estimator's TRIAD needs the deck's)."""
        self.observer.set_platform(platform_state, t_s)
        self.ground.set_platform(platform_state)
        if t_s is not None:
            self._times['platform_s'] = float(t_s)

    def estimate(self, t_s: float):
        """The estimate of the estimator in use at ``t_s``."""
        if not self.on_surface:
            return self.observer.estimate(t_s)
        state = self.ground.estimate(t_s)
        health = EstimatorHealth(converged=True, prediction_only=False, eta_sign=1,
                                 sign_confirmed=self.params.link.link_type != 'bar',
                                 last_update=SensorTimes(**self._times))
        return Estimate(t_s=float(t_s), state=state, link_force_n=-self._winch_force_n,
                        gyro_bias_flu_rad_s=self.ground.attitude.gyro_bias_flu_rad_s,
                        health=health)
