"""The offboard setpoints the bridge streams to PX4, one small class per setpoint kind.

:class:`RatesThrustSetpoint` is the only kind the package flies: body rates and collective
thrust, sent as SET_ATTITUDE_TARGET with the attitude ignored (``type_mask`` 128, see
:func:`tethered_uav_ros.protocols.mavlink_px4.attitude_target_from_rates_thrust`). It is
built with :meth:`RatesThrustSetpoint.bounded`, which never lets a value through that PX4
cannot use or that the wire format cannot carry:

- a non-finite rate or thrust is refused (``ValueError``);
- the rate vector is scaled down to the body-rate limit (``vehicle.max_body_rate``) when its
  norm exceeds it, keeping its direction; finite values of any size are fine (1e39 rad/s does
  not reach the float32 packing);
- the thrust is clamped to ``[0, f_max]`` of the thrust model on the way to PX4's normalized
  thrust.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from tethered_uav_ros.protocols import mavlink_px4 as px4


@dataclass(frozen=True)
class RatesThrustSetpoint:
    """Body rates FLU [rad/s] and collective thrust [N] for PX4's rate controller.

    Attributes:
        omega_flu_radps: body rates FLU, ``|omega| <=`` the limit it was bounded with.
        thrust_n: collective thrust along ``+z_R`` [N], finite.
        rate_clamped: the requested rates were scaled down to the limit.
    """

    omega_flu_radps: tuple[float, float, float]
    thrust_n: float
    rate_clamped: bool = False

    @classmethod
    def bounded(cls, omega_flu_radps: Sequence[float], thrust_n: float,
                max_rate_rad_s: float) -> RatesThrustSetpoint:
        """The setpoint for a command, its rate norm limited to ``max_rate_rad_s`` (> 0).

        :raises ValueError: a rate or the thrust is not finite, or not 3 rates.
        """
        if not (math.isfinite(max_rate_rad_s) and max_rate_rad_s > 0.0):
            raise ValueError(f'max_rate_rad_s={max_rate_rad_s!r}: must be finite and > 0')
        omega = np.asarray(omega_flu_radps, dtype=float)
        if omega.shape != (3,) or not np.all(np.isfinite(omega)):
            raise ValueError(f'omega_flu_radps={omega_flu_radps}: must be 3 finite values')
        if not math.isfinite(thrust_n):
            raise ValueError(f'thrust_n={thrust_n}: must be finite')
        # The norm of finite values can overflow (3 x 1e200): scale first, then measure.
        scale = float(np.max(np.abs(omega)))
        norm = scale * float(np.linalg.norm(omega / scale)) if scale > 0.0 else 0.0
        clamped = norm > max_rate_rad_s
        if clamped:
            omega = (omega / scale) * (max_rate_rad_s / (norm / scale))
        return cls(tuple(float(v) for v in omega), float(thrust_n), clamped)

    def fields(self, thrust_model: px4.ThrustModel, target_system: int,
               target_component: int, time_boot_ms: int
               ) -> tuple[px4.AttitudeTargetFields, bool]:
        """The SET_ATTITUDE_TARGET fields and whether the thrust was clamped to its range."""
        return px4.attitude_target_from_rates_thrust(
            np.array(self.omega_flu_radps), self.thrust_n, thrust_model, target_system,
            target_component, time_boot_ms)

    def encode(self, mav: Any, thrust_model: px4.ThrustModel, target_system: int,
               target_component: int, time_boot_ms: int) -> tuple[Any, bool]:
        """The pymavlink message (``mav.set_attitude_target_encode``) and the thrust clamp."""
        fields, thrust_clamped = self.fields(thrust_model, target_system, target_component,
                                             time_boot_ms)
        return mav.set_attitude_target_encode(
            fields.time_boot_ms, fields.target_system, fields.target_component,
            fields.type_mask, list(fields.q_wxyz), fields.body_roll_rate,
            fields.body_pitch_rate, fields.body_yaw_rate, fields.thrust), thrust_clamped
