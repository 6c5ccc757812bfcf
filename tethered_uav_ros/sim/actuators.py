"""Actuator models of the simulator: rotor lag, winch lag and a PX4-like body-rate loop.

Each lag is first order, ``tau x' = sat(x_cmd) - x``, discretised exactly for a command held
over the step (``x += (sat(x_cmd) - x) (1 - exp(-dt / tau))``), so it is stable for any
``dt``. The command is saturated before the lag: a motor cannot be asked beyond its limits,
and the lag then keeps the applied value inside them too.

The rate loop follows PX4's multicopter rate controller (``RateControl``: proportional and
integral on the rate error, derivative on the measured rate, integrator clamped), written in
FLU: its output is a body torque ``tau_R`` [N m] for the plant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tethered_uav_ros.core.model import Inputs
from tethered_uav_ros.core.params import ActuatorParams, VehicleParams


def _lag_gain(dt_s: float, time_constant_s: float) -> float:
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f'dt_s={dt_s!r}: must be finite and > 0 s')
    if time_constant_s == 0.0:
        return 1.0
    return -math.expm1(-dt_s / time_constant_s)


def trusted_inputs(thrust_n: float, torque_flu_nm: np.ndarray,
                   winch_force_n: float = 0.0) -> Inputs:
    """:class:`Inputs` without ``__post_init__``, for values the simulator derived itself.

    Only for finite floats and a float array of shape ``(3,)`` computed from validated
    inputs (lags, saturations, the winch geometry): validating them again costs more than
    the rest of a simulator step's actuation. Anything from outside goes through
    ``Inputs(...)``.
    """
    inputs = object.__new__(Inputs)
    object.__setattr__(inputs, 'thrust_n', thrust_n)
    object.__setattr__(inputs, 'torque_flu_nm', torque_flu_nm)
    object.__setattr__(inputs, 'winch_force_n', winch_force_n)
    return inputs


def _time_constant(owner: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f'{owner}.time_constant_s={value!r}: must be finite and >= 0 s '
                         '(0 = no lag)')
    return value


class RotorActuators:
    """Collective thrust and body torque through first-order lags with saturation.

    Thrust is clipped to ``[vehicle.thrust_min_n, vehicle.thrust_max_n]``, each torque
    component to ``+-torque_limit_nm`` (a scalar or one limit per FLU axis). The winch force
    of the commanded :class:`Inputs` passes through unchanged (see :class:`WinchActuator`).
    """

    def __init__(self, time_constant_s: float, vehicle: VehicleParams,
                 torque_limit_nm, initial: Inputs | None = None) -> None:
        self.time_constant_s = _time_constant('RotorActuators', time_constant_s)
        self.thrust_min_n = vehicle.thrust_min_n
        self.thrust_max_n = vehicle.thrust_max_n
        limit = np.broadcast_to(np.asarray(torque_limit_nm, dtype=float), (3,)).copy()
        if not (np.all(np.isfinite(limit)) and np.all(limit > 0.0)):
            raise ValueError(f'RotorActuators.torque_limit_nm={torque_limit_nm!r}: must be '
                             'finite and > 0 N m (scalar or per FLU axis)')
        self.torque_limit_nm = limit
        self._torque_limit_list = limit.tolist()
        start = initial if initial is not None else Inputs(self.thrust_min_n, np.zeros(3))
        self._thrust_n = float(np.clip(start.thrust_n, self.thrust_min_n, self.thrust_max_n))
        self._torque_nm = np.clip(start.torque_flu_nm, -limit, limit)

    def update(self, dt_s: float, commanded: Inputs) -> Inputs:
        """Advance the lags by ``dt_s`` [s] towards ``commanded``; return the applied inputs."""
        gain = _lag_gain(dt_s, self.time_constant_s)
        thrust_cmd = min(max(commanded.thrust_n, self.thrust_min_n), self.thrust_max_n)
        # Per component on floats, as np.clip and the array lag would compute them (the same
        # operations, so the same bits) without numpy's overhead on 3 values; the lagged
        # values of validated commands stay finite, so the result needs no new validation.
        torque = [value + gain * (min(max(cmd, -limit), limit) - value) for value, cmd, limit
                  in zip(self._torque_nm.tolist(), commanded.torque_flu_nm.tolist(),
                         self._torque_limit_list)]
        self._thrust_n += gain * (thrust_cmd - self._thrust_n)
        self._torque_nm = np.array(torque)
        return trusted_inputs(self._thrust_n, np.array(torque), commanded.winch_force_n)

    @property
    def applied(self) -> tuple[float, np.ndarray]:
        """The current ``(thrust [N], torque [N m] FLU)``."""
        return self._thrust_n, self._torque_nm.copy()


class WinchActuator:
    """The link actuator's force ``taubar_W`` [N] through a first-order lag.

    Clipped to ``+-actuator.max_force_n`` (``max_torque / r_W``, (4.6)).
    """

    def __init__(self, time_constant_s: float, actuator: ActuatorParams,
                 initial_force_n: float = 0.0) -> None:
        self.time_constant_s = _time_constant('WinchActuator', time_constant_s)
        self.max_force_n = actuator.max_force_n
        self._force_n = min(max(float(initial_force_n), -self.max_force_n), self.max_force_n)

    def update(self, dt_s: float, commanded_force_n: float) -> float:
        """Advance the lag by ``dt_s`` [s]; return the applied ``taubar_W`` [N]."""
        commanded = float(commanded_force_n)
        if not math.isfinite(commanded):
            raise ValueError(f'WinchActuator.update: commanded_force_n={commanded!r} must be '
                             'finite')
        target = min(max(commanded, -self.max_force_n), self.max_force_n)
        self._force_n += _lag_gain(dt_s, self.time_constant_s) * (target - self._force_n)
        return self._force_n

    @property
    def applied_force_n(self) -> float:
        """The current ``taubar_W`` [N]."""
        return self._force_n


def _gain_vector(name: str, value) -> tuple:
    array = np.broadcast_to(np.asarray(value, dtype=float), (3,))
    if not (np.all(np.isfinite(array)) and np.all(array >= 0.0)):
        raise ValueError(f'RateLoopGains.{name}={value!r}: must be 3 finite values >= 0 '
                         '(roll, pitch, yaw about the FLU axes)')
    return tuple(float(v) for v in array)


@dataclass(frozen=True)
class RateLoopGains:
    """PX4-style rate-loop gains per FLU axis (``MC_ROLLRATE_P`` ... in PX4's naming).

    With ``inertia_scaled`` rate loops the gains have units of angular acceleration
    (``kp`` [1/s], ``ki`` [1/s^2], ``kd`` [-]) and the output is multiplied by ``J_R``;
    otherwise they are torque gains (``kp`` [N m s/rad] ...), as in PX4, where the output is
    a normalised torque. ``integrator_limit`` bounds the integral term (same unit as the
    output before scaling).
    """

    kp: tuple = (0.15, 0.15, 0.2)
    ki: tuple = (0.2, 0.2, 0.1)
    kd: tuple = (0.003, 0.003, 0.0)
    integrator_limit: tuple = (0.3, 0.3, 0.3)

    def __post_init__(self) -> None:
        for name in ('kp', 'ki', 'kd', 'integrator_limit'):
            object.__setattr__(self, name, _gain_vector(name, getattr(self, name)))


class RateLoop:
    """Body-rate PID in FLU, as PX4's ``RateControl::update`` (without feed-forward).

    ``e = omega_cmd - omega``, ``i += ki e dt`` clamped to ``+-integrator_limit``,
    ``out = kp e + i - kd (omega - omega_prev) / dt`` (derivative on the measurement, so a
    step in the command does not kick), ``tau_R = J_R out`` if ``inertia_kg_m2`` is given,
    else ``out``. The integrator is frozen on an axis while the output there is beyond
    ``torque_limit_nm`` and the error would push it further (anti-windup, as PX4 does with
    the mixer's saturation flags).
    """

    def __init__(self, gains: RateLoopGains, inertia_kg_m2=None,
                 torque_limit_nm=None) -> None:
        self.gains = gains
        self._kp, self._ki, self._kd = (np.array(v) for v in (gains.kp, gains.ki, gains.kd))
        self._limit = np.array(gains.integrator_limit)
        self._inertia = None
        if inertia_kg_m2 is not None:
            self._inertia = np.asarray(inertia_kg_m2, dtype=float)
        if self._inertia is not None and self._inertia.shape != (3, 3):
            raise ValueError(f'RateLoop.inertia_kg_m2={inertia_kg_m2!r}: must be 3x3 kg m^2')
        self._torque_limit = None if torque_limit_nm is None else np.broadcast_to(
            np.asarray(torque_limit_nm, dtype=float), (3,)).copy()
        limit = self._torque_limit
        if limit is not None and not (np.all(np.isfinite(limit)) and np.all(limit > 0.0)):
            raise ValueError(f'RateLoop.torque_limit_nm={torque_limit_nm!r}: must be finite '
                             'and > 0 N m (scalar or per FLU axis)')
        self.reset()

    def reset(self) -> None:
        """Clear the integrator and the derivative's memory (e.g. on arming)."""
        self._integral = np.zeros(3)
        self._previous_omega: np.ndarray | None = None

    def torque(self, omega_cmd_flu, omega_flu, dt_s: float) -> np.ndarray:
        """``tau_R`` [N m] in FLU for the commanded and measured body rates [rad/s]."""
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f'RateLoop.torque: dt_s={dt_s!r} must be finite and > 0 s')
        omega_cmd = np.asarray(omega_cmd_flu, dtype=float)
        omega = np.asarray(omega_flu, dtype=float)
        if not (np.all(np.isfinite(omega_cmd)) and np.all(np.isfinite(omega))):
            raise ValueError(f'RateLoop.torque: rates must be finite (command {omega_cmd}, '
                             f'measured {omega})')
        error = omega_cmd - omega
        derivative = (np.zeros(3) if self._previous_omega is None
                      else (omega - self._previous_omega) / dt_s)
        self._previous_omega = omega.copy()
        output = self._kp * error + self._integral - self._kd * derivative
        out = output if self._inertia is None else self._inertia @ output
        integrate = np.ones(3, dtype=bool)
        if self._torque_limit is not None:
            saturated = np.abs(out) >= self._torque_limit
            integrate = ~(saturated & (np.sign(error) == np.sign(out)))
            out = np.clip(out, -self._torque_limit, self._torque_limit)
        self._integral = np.where(
            integrate, np.clip(self._integral + self._ki * error * dt_s, -self._limit,
                               self._limit), self._integral)
        return out
