"""Controller interface: the command, the controller protocol and pole-placement gains.

Every tracking controller of Table 4.4 returns a :class:`Command`: collective thrust and body
rates (what PX4 takes in offboard mode), the equivalent body torque (for torque-level
simulation), and the link-actuator force. A dynamic controller (DFL, Sect. 4.6) also reports
the rates of its compensator so :meth:`Command.inputs_profile` can reproduce the exact input
evolution within one control period.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Callable, Mapping, Protocol

import numpy as np

from tethered_uav_ros.control.extended_model import RELATIVE_DEGREES
from tethered_uav_ros.core.frames import (E3, rotation_from_thrust_axis_and_yaw, vee,
                                          yaw_from_rotation)
from tethered_uav_ros.core.model import (Inputs, TetherState, hold_thrust_n,
                                         quasi_static_force_w)
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import check_fields, param

if TYPE_CHECKING:
    from tethered_uav_ros.core.flatness import FlatOutputs

#: ``tracking``: the control law is applied unmodified; ``saturated``: the thrust, the winch
#: force or the torque / rate command was clamped to its bound this period (the law is
#: applied with anti-windup); ``singularity_hold``: the controller is near a singularity (or
#: met a non-finite value) and holds the safe behaviour documented by the controller;
#: ``hold``: not the control law's command but a hold of the supervisor
#: (:mod:`tethered_uav_ros.control.supervisor`: the pre-arm hold, the safe hold).
COMMAND_STATUSES = ('tracking', 'saturated', 'singularity_hold', 'hold')


def _finite_float(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f'Command.{name}={value}: must be finite')
    return value


def _finite_vec3(name: str, value) -> np.ndarray:
    # Plain-float checks: a command is built at every control step, and numpy's reductions
    # on 3 values cost more than the control law's arithmetic.
    array = np.asarray(value, dtype=float)
    if array.shape != (3,):
        array = array.reshape(-1)
    if array.shape != (3,) or not all(map(math.isfinite, array.tolist())):
        raise ValueError(f'Command.{name}={array.tolist()}: must be 3 finite values')
    return array


@dataclass(frozen=True, eq=False)
class Command:
    """One control period's command, valid from the time it was computed for ``period_s``.

    Attributes:
        thrust_n: collective thrust ``f_R`` [N] along ``+z_R`` at the start of the period.
        thrust_rate_n_s: ``f_R'`` [N/s] used over the period.
        body_rates_flu: body-rate command [rad/s] in ``F_R`` (FLU), what PX4 takes.
        torque_flu_nm: body torque [N m] in ``F_R`` (FLU), held over the period.
        winch_force_n: ``taubar_W = tau_W / r_W`` [N] at the start of the period; ``None``
            for passive or fixed links.
        winch_force_rate_n_s: ``taubar_W'`` [N/s]; ``None`` for passive or fixed links.
        status: one of :data:`COMMAND_STATUSES`.
        singularity_margin: ratio of the monitored quantity nearest its guard threshold to
            that threshold (``>= 1`` far from every singularity; the hold starts below 1).
        thrust_accel_n_s2: ``f_R''`` [N/s^2] over the period (0 for static controllers).
        winch_force_accel_n_s2: ``taubar_W''`` [N/s^2]; ``None`` with ``winch_force_n``.
        thrust_bounds_n: ``(min, max)`` thrust clamp [N] applied by :meth:`inputs_profile`.
        winch_force_bounds_n: ``(min, max)`` winch-force clamp [N].
    """

    thrust_n: float
    thrust_rate_n_s: float
    body_rates_flu: np.ndarray
    torque_flu_nm: np.ndarray
    winch_force_n: float | None
    winch_force_rate_n_s: float | None
    status: str
    singularity_margin: float
    thrust_accel_n_s2: float = 0.0
    winch_force_accel_n_s2: float | None = None
    thrust_bounds_n: tuple = (0.0, np.inf)
    winch_force_bounds_n: tuple = (-np.inf, np.inf)

    def __post_init__(self) -> None:
        for name in ('thrust_n', 'thrust_rate_n_s', 'thrust_accel_n_s2'):
            object.__setattr__(self, name, _finite_float(name, getattr(self, name)))
        for name in ('body_rates_flu', 'torque_flu_nm'):
            object.__setattr__(self, name, _finite_vec3(name, getattr(self, name)))
        winch = (self.winch_force_n, self.winch_force_rate_n_s)
        if (winch[0] is None) != (winch[1] is None):
            raise ValueError(f'Command.winch_force_n={winch[0]}, winch_force_rate_n_s='
                             f'{winch[1]}: both or neither must be None')
        if winch[0] is not None:
            object.__setattr__(self, 'winch_force_n', _finite_float('winch_force_n', winch[0]))
            object.__setattr__(self, 'winch_force_rate_n_s',
                               _finite_float('winch_force_rate_n_s', winch[1]))
            accel = 0.0 if self.winch_force_accel_n_s2 is None else self.winch_force_accel_n_s2
            object.__setattr__(self, 'winch_force_accel_n_s2',
                               _finite_float('winch_force_accel_n_s2', accel))
        elif self.winch_force_accel_n_s2 is not None:
            raise ValueError(f'Command.winch_force_accel_n_s2={self.winch_force_accel_n_s2}: '
                             'must be None without a winch force')
        if self.status not in COMMAND_STATUSES:
            raise ValueError(f'Command.status={self.status!r}: must be one of '
                             f'{COMMAND_STATUSES}')
        margin = float(self.singularity_margin)
        if math.isnan(margin):
            raise ValueError('Command.singularity_margin=nan: must not be NaN')
        object.__setattr__(self, 'singularity_margin', margin)
        for name in ('thrust_bounds_n', 'winch_force_bounds_n'):
            low, high = (float(v) for v in getattr(self, name))
            if not low <= high:
                raise ValueError(f'Command.{name}=({low}, {high}): must have min <= max')
            object.__setattr__(self, name, (low, high))

    @classmethod
    def _from_checked(cls, thrust_n: float, thrust_rate_n_s: float, body_rates_flu: np.ndarray,
                      torque_flu_nm: np.ndarray, winch_force_n: float | None,
                      winch_force_rate_n_s: float | None, status: str,
                      singularity_margin: float, thrust_accel_n_s2: float,
                      winch_force_accel_n_s2: float | None, thrust_bounds_n: tuple,
                      winch_force_bounds_n: tuple) -> 'Command':
        """A command from values its builder has checked (a controller's hot path).

        The caller guarantees what :meth:`__post_init__` would check: finite floats, float
        arrays of shape (3,), a status of :data:`COMMAND_STATUSES`, ordered float bounds, the
        winch fields all set or all ``None``. Nothing is checked here.
        """
        command = object.__new__(cls)
        # The instance dictionary directly: the frozen dataclass refuses attribute setting.
        command.__dict__.update(
            thrust_n=thrust_n, thrust_rate_n_s=thrust_rate_n_s, body_rates_flu=body_rates_flu,
            torque_flu_nm=torque_flu_nm, winch_force_n=winch_force_n,
            winch_force_rate_n_s=winch_force_rate_n_s, status=status,
            singularity_margin=singularity_margin, thrust_accel_n_s2=thrust_accel_n_s2,
            winch_force_accel_n_s2=winch_force_accel_n_s2, thrust_bounds_n=thrust_bounds_n,
            winch_force_bounds_n=winch_force_bounds_n)
        return command

    def thrust_at(self, elapsed_s: float) -> float:
        """``f_R`` [N] ``elapsed_s`` after the period start.

        The compensator's polynomial ``f_R + f_R' s + f_R'' s^2 / 2`` clamped to
        :attr:`thrust_bounds_n`.
        """
        value = (self.thrust_n + self.thrust_rate_n_s * elapsed_s
                 + 0.5 * self.thrust_accel_n_s2 * elapsed_s ** 2)
        return float(np.clip(value, *self.thrust_bounds_n))

    def winch_force_at(self, elapsed_s: float) -> float:
        """``taubar_W`` [N] ``elapsed_s`` after the period start (0 without a winch)."""
        if self.winch_force_n is None:
            return 0.0
        value = (self.winch_force_n + self.winch_force_rate_n_s * elapsed_s
                 + 0.5 * self.winch_force_accel_n_s2 * elapsed_s ** 2)
        return float(np.clip(value, *self.winch_force_bounds_n))

    def inputs_profile(self, t0: float) -> Callable[[float], Inputs]:
        """``t -> Inputs`` over the period starting at ``t0`` [s].

        Reproduces the compensator's exact evolution (``f_R(t)``, ``taubar_W(t)`` quadratic
        in ``t - t0``, clamped like the compensator) with the torque held, so a plant
        integrating it with RK4 sees exactly the input the DFL design assumes.
        """
        torque = self.torque_flu_nm.copy()

        def profile(t: float) -> Inputs:
            elapsed = t - t0
            return Inputs(thrust_n=self.thrust_at(elapsed), torque_flu_nm=torque,
                          winch_force_n=self.winch_force_at(elapsed))

        return profile


@dataclass(frozen=True)
class ActuatorLimits:
    """The actuator bounds every controller of Table 4.4 clamps to (the base of its limits).

    Attributes:
        thrust_min_n, thrust_max_n: thrust clamp [N], ``0 <= min < max``.
        torque_max_nm: per-axis bound of ``tau_R`` [N m] (FLU): the torque model and the
            holds (the node's tunable ``limits.torque_max_nm``; its spec is written here).
        body_rate_max_rad_s: bound of the body-rate command [rad/s].

    A subclass adds its guards; every field without a spec must be a finite number > 0
    (``thrust_min_n`` >= 0). :meth:`from_params` takes the bounds from the vehicle (and the
    winch force bound from the actuator, where the subclass has ``winch_force_max_n``).
    """

    thrust_min_n: float = 0.0
    thrust_max_n: float = 40.0
    torque_max_nm: float = param(2.0, description='per-axis bound of the body torque (torque '
                                 'model, hold)', unit='N m', min=1e-3, max=100.0,
                                 name='limits.torque_max_nm', tunable=True)
    body_rate_max_rad_s: float = 6.0

    def __post_init__(self) -> None:
        check_fields(self)
        owner = type(self).__name__
        for item in fields(self):
            value = getattr(self, item.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value):
                raise ValueError(f'{owner}.{item.name}={value!r}: must be a finite number')
            object.__setattr__(self, item.name, float(value))
            if item.name != 'thrust_min_n' and value <= 0.0:
                raise ValueError(f'{owner}.{item.name}={value!r}: must be > 0')
        if not 0.0 <= self.thrust_min_n < self.thrust_max_n:
            raise ValueError(f'{owner}.thrust_min_n={self.thrust_min_n}, thrust_max_n='
                             f'{self.thrust_max_n}: need 0 <= min < max')

    @classmethod
    def from_params(cls, params: SystemParams, **overrides):
        """Bounds from the vehicle and actuator parameters, guards at their defaults."""
        values = {'thrust_min_n': params.vehicle.thrust_min_n,
                  'thrust_max_n': params.vehicle.thrust_max_n,
                  'body_rate_max_rad_s': params.vehicle.max_body_rate_rad_s}
        if 'winch_force_max_n' in {item.name for item in fields(cls)}:
            values['winch_force_max_n'] = params.actuator.max_force_n
        values.update(overrides)
        return cls(**values)


def check_update(owner: str, engaged: bool, dt: float) -> float:
    """Validate the common arguments of a controller's ``update``; return ``dt`` [s]."""
    if not engaged:
        raise RuntimeError(f'{owner}.update: call engage() first')
    dt = float(dt)
    if not math.isfinite(dt) or dt <= 0.0:
        raise ValueError(f'dt={dt}: must be a finite period > 0 s')
    return dt


class Controller(Protocol):
    """A tracking controller of Table 4.4 (one instance per flight)."""

    def engage(self, t: float, state: TetherState, platform: PlatformState,
               link_force_estimate: float | None = None,
               thrust_n: float | None = None) -> None:
        """Initialise the internal (compensator) state from the current state at ``t`` [s].

        The thrust must not jump; ``thrust_n`` is the thrust commanded until now, if known.
        """

    def update(self, t: float, state: TetherState, platform: PlatformState,
               reference: FlatOutputs, dt: float) -> Command:
        """The command for the period ``[t, t + dt]``."""


def characteristic_coefficients(poles) -> np.ndarray:
    """Coefficients ``(a_0, ..., a_{r-1})`` of ``prod (s - p_i) = s^r + sum a_k s^k``."""
    coefficients = np.poly(np.asarray(poles, dtype=complex))
    return np.real(coefficients[::-1][:-1]).copy()


@dataclass(frozen=True, eq=False)
class PoleGains:
    """Pole-placement gains of the linear error dynamics (4.56), one pole set per output.

    ``poles`` maps an output channel (``link_length``, ``elevation``, ``azimuth``,
    ``link_force``, ``thrust_angle``, ``yaw``) to its closed-loop poles [1/s]: as many as the
    channel's relative degree (4 or 2), real parts < 0, complex ones in conjugate pairs.
    The error ``e = y_d - y`` then obeys ``e^(r) + a_{r-1} e^(r-1) + ... + a_0 e = 0`` with
    ``prod (s - p_i) = s^r + sum a_k s^k``; :meth:`coefficients` returns ``(a_0..a_{r-1})``,
    the chapter's ``k_i`` in reverse order.

    ``integral_poles`` (optional) adds integral action on a channel: one more real pole
    ``p_I < 0`` per integrated channel. With ``v = y_d^(r) + sum_k c_{k+1} e^(k) + c_0 int e``
    the error obeys ``e^(r+1) + c_r e^(r) + ... + c_1 e' + c_0 e = 0`` with
    ``prod (s - p_i) (s - p_I) = s^(r+1) + sum c_k s^k``; :meth:`integral_coefficients`
    returns ``(c_0, ..., c_r)``. The chain without the integral keeps :meth:`coefficients`
    (the law a bumpless engage starts from).
    """

    poles: Mapping[str, tuple]
    integral_poles: Mapping[str, float] = field(default_factory=dict)
    _coefficients: dict = field(init=False, repr=False)
    _integral_coefficients: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        checked, coefficients = {}, {}
        for name, poles in dict(self.poles).items():
            if name not in RELATIVE_DEGREES:
                raise ValueError(f'PoleGains.poles[{name!r}]: unknown output; known: '
                                 f'{tuple(RELATIVE_DEGREES)}')
            values = np.atleast_1d(np.asarray(poles, dtype=complex))
            degree = RELATIVE_DEGREES[name]
            if values.size != degree:
                raise ValueError(f'PoleGains.poles[{name!r}]={poles!r}: needs {degree} poles '
                                 '(the relative degree)')
            if not np.all(np.isfinite(values)) or not np.all(values.real < 0.0):
                raise ValueError(f'PoleGains.poles[{name!r}]={poles!r}: every pole needs a '
                                 'finite real part < 0')
            if not np.allclose(np.sort_complex(values), np.sort_complex(values.conj())):
                raise ValueError(f'PoleGains.poles[{name!r}]={poles!r}: complex poles must '
                                 'come in conjugate pairs')
            checked[name] = tuple(complex(v) if v.imag else float(v.real) for v in values)
            coefficients[name] = characteristic_coefficients(values)
        integral_checked, integral = {}, {}
        for name, pole in dict(self.integral_poles).items():
            if name not in checked:
                raise ValueError(f'PoleGains.integral_poles[{name!r}]: the channel has no '
                                 f'poles (channels {tuple(checked)})')
            if isinstance(pole, bool) or not isinstance(pole, (int, float)) \
                    or not math.isfinite(pole) or pole >= 0.0:
                raise ValueError(f'PoleGains.integral_poles[{name!r}]={pole!r}: must be one '
                                 'finite real pole < 0')
            integral_checked[name] = float(pole)
            integral[name] = characteristic_coefficients(checked[name] + (float(pole),))
        object.__setattr__(self, 'poles', checked)
        object.__setattr__(self, 'integral_poles', integral_checked)
        object.__setattr__(self, '_coefficients', coefficients)
        object.__setattr__(self, '_integral_coefficients', integral)

    @classmethod
    def uniform(cls, names, fourth_order=(-4.0, -5.0, -6.0, -7.0),
                second_order=(-4.0, -6.0), integral_pole: float | None = None) -> 'PoleGains':
        """The same poles for every relative-degree-4 and every relative-degree-2 output.

        ``integral_pole``: the same integral pole on every channel (``None``: no integral).
        """
        names = tuple(names)
        return cls({name: fourth_order if RELATIVE_DEGREES[name] == 4 else second_order
                    for name in names},
                   {} if integral_pole is None else dict.fromkeys(names, integral_pole))

    def with_integral(self, integral_poles: Mapping[str, float]) -> 'PoleGains':
        """The same poles with ``integral_poles`` (replacing any given before)."""
        return PoleGains(self.poles, integral_poles)

    def coefficients(self, name: str) -> np.ndarray:
        """``(a_0, ..., a_{r-1})`` of ``name``'s characteristic polynomial."""
        if name not in self._coefficients:
            raise KeyError(f'PoleGains has no poles for output {name!r}')
        return self._coefficients[name]

    def integral_coefficients(self, name: str) -> np.ndarray | None:
        """``(c_0, ..., c_r)`` with the integral pole (class docstring), ``None`` without."""
        if name not in self._coefficients:
            raise KeyError(f'PoleGains has no poles for output {name!r}')
        return self._integral_coefficients.get(name)

    def slowest_decay_rate(self, name: str) -> float:
        """``min |Re p|`` [1/s]: the asymptotic decay rate of ``name``'s error."""
        poles = self.poles[name] + ((self.integral_poles[name],)
                                    if name in self.integral_poles else ())
        return float(min(-np.real(p) for p in poles))


def clamp_rate_norm(rates_flu: np.ndarray, max_rate_rad_s: float) -> tuple[np.ndarray, bool]:
    """Scale body rates [rad/s] to the norm bound ``max_rate_rad_s``; True when scaled.

    Scaling (not clipping per axis) keeps the direction of the commanded rotation.
    """
    norm = float(np.linalg.norm(rates_flu))
    if norm > max_rate_rad_s:
        return rates_flu * (max_rate_rad_s / norm), True
    return rates_flu, False


def singularity_hold_thrust_n(state: TetherState, platform: PlatformState | None,
                              winch_force_n: float | None, params: SystemParams) -> float:
    """The thrust of every controller's singularity hold [N]: the height kept while levelling.

    :func:`~tethered_uav_ros.core.model.hold_thrust_n` (the vertical balance, within the thrust
    bounds and ``vehicle.max_tilt``) of the weight, the platform's acceleration and the link
    force at rest, ``f_L = -taubar_W`` (4.6) with ``winch_force_n`` the winch force the hold
    keeps (an active winch's last command, a passive one's constant force; ``None``, a fixed
    link: ``f_L = 0``, the weight alone). The holds had kept the last compensator thrust,
    which can be below the weight (10.1 N for a 14.7 N vehicle in SITL, and it fell).
    ``platform`` ``None`` is a platform at rest. Always finite.
    """
    platform = PlatformState.static() if platform is None else platform
    link_force_n = 0.0 if winch_force_n is None else -float(winch_force_n)
    with np.errstate(over='ignore', invalid='ignore'):
        force_w = quasi_static_force_w(state, platform, link_force_n, params)
    return hold_thrust_n(state.rotation_wr, force_w, params.vehicle)


def level_hold(state: TetherState, inertia: np.ndarray, attitude_gain_1_s: float,
               rate_gain_1_s: float, max_rate_rad_s: float,
               max_torque_nm: float) -> tuple[np.ndarray, np.ndarray]:
    """Body rates and torque [rad/s, N m] (FLU) that level the vehicle at its current yaw.

    The singularity hold of every controller: the attitude error to the level attitude of
    the same ZYX yaw, ``e_R = -(1/2) vee(R*^T R - R^T R*)`` as in (4.39), a rate command
    ``K e_R`` (norm-bounded) and, for torque-level vehicles, its rate loop with the
    gyroscopic term, clipped per axis. A non-finite torque component (an overflowing rate
    estimate, ``inf - inf``) is not applied: it is set to zero.
    """
    rotation, omega = state.rotation_wr, state.omega_r
    level = rotation_from_thrust_axis_and_yaw(E3, yaw_from_rotation(rotation))
    attitude_error = -0.5 * vee(level.T @ rotation - rotation.T @ level)
    rates, _ = clamp_rate_norm(attitude_gain_1_s * attitude_error, max_rate_rad_s)
    with np.errstate(over='ignore', invalid='ignore'):
        torque = np.clip(inertia @ (rate_gain_1_s * (rates - omega))
                         + np.cross(omega, inertia @ omega), -max_torque_nm, max_torque_nm)
    torque[~np.isfinite(torque)] = 0.0
    return rates, torque
