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

import numpy as np

from tethered_uav_ros.core.frames import E3, hat
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.estimation.attitude import (AttitudeFilterConfig,
                                                  ComplementaryAttitudeFilter, triad)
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
