"""The robust DFL: integral action, disturbance feed-forward and the actuators' lags.

An exact cancellation (4.54) turns every model error into a tracking error. The robust
variant of :class:`~tethered_uav_ros.control.dfl.DflController` adds, all inside the one
generated law or as inputs of it:

- integral action on the linearised output errors (one extra pole per integrated channel,
  :class:`~tethered_uav_ros.control.base.PoleGains` ``integral_poles``), with anti-windup on
  every bound of the law and a bumpless engage;
- the feed-forward of an estimated external force and thrust scale
  (:meth:`DflController.set_disturbance_estimate`), from a
  :class:`~tethered_uav_ros.estimation.disturbance.DisturbanceObserver` the controller runs
  on the state it is given (``disturbance_source = 'controller'``) or from the estimator
  (``'external'``: the caller sets it, e.g. from the general observer's
  ``disturbance_estimate``);
- the rotors' thrust lag (the command leads it, :attr:`DflController.thrust_lag_s`) and,
  with the rate model, the rate loop identified from the autopilot
  (``rate_loop_bandwidth_rad_s``, ``tools/identify_rate_loop.py``);
- the residual of ``omega_R'`` (an extended state on (4.3), :class:`~tethered_uav_ros.
  estimation.disturbance.AngularResidualObserver` on the gyro), cancelled in the rotational
  input (:attr:`DflController.angular_acceleration_offset`): an inertia error, a torque
  disturbance, the rate loop's difference from its first-order model;
- optionally (``estimate_inertias``, off) the mass and the winch's ``Jbar_W`` (4.6)
  (:class:`~tethered_uav_ros.estimation.disturbance.InertiaEstimator`) in the law's model,
  which takes a winch-inertia error out of the fed-forward force.

:class:`RobustDflConfig` holds the switches and poles (specs of ``core/specs.py``);
:func:`robust_gains` turns them into the :class:`PoleGains` of the law;
:func:`make_dfl_controller` is what a node calls (a plain :class:`DflController` while
``enabled`` is false); :func:`check_observer_sampling` is the node's rule between its step
period and the observer's ``eps``. ``docs/robust_control.md`` has the equations and
measured figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tethered_uav_ros.control.base import Command, PoleGains
from tethered_uav_ros.control.dfl import MAX_THRUST_LAG_S, DflController, DflLimits
from tethered_uav_ros.control.extended_model import RELATIVE_DEGREES
from tethered_uav_ros.core.errors import InvalidParameterError
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import check_fields, param
from tethered_uav_ros.core.frames import E3, link_direction
from tethered_uav_ros.core.model import TetherState, acceleration_bias, link_jacobian
from tethered_uav_ros.estimation.disturbance import (AngularResidualObserver,
                                                     DisturbanceEstimate, DisturbanceObserver,
                                                     DisturbanceObserverConfig,
                                                     InertiaEstimator)
from tethered_uav_ros.estimation.hgo import check_sampling

DISTURBANCE_SOURCES = ('controller', 'external', 'off')


@dataclass(frozen=True)
class RobustDflConfig:
    """Switches and poles of the robust DFL (module docstring)."""

    enabled: bool = param(False, description='fly the robust DFL (integral action, '
                          'disturbance feed-forward, rotor-lag lead); false: the plain DFL',
                          unit='switch')
    integral_action: bool = param(True, description='integrate the output errors (one extra '
                                  'pole per channel)', unit='switch')
    integral_pole_q: float = param(-2.0, description='integral pole of l, phi, delta',
                                   unit='1/s', min=-50.0, below=0.0, tunable=True)
    integral_pole_force: float = param(-2.0, description='integral pole of f_L (and '
                                       'theta_A)', unit='1/s', min=-50.0, below=0.0,
                                       tunable=True)
    integral_pole_yaw: float = param(-2.0, description='integral pole of the yaw',
                                     unit='1/s', min=-50.0, below=0.0, tunable=True)
    disturbance_source: str = param('controller', description="where the fed-forward force "
                                    "and thrust scale come from: 'controller' (its own "
                                    "extended HGO on the state it gets), 'external' (set by "
                                    "the caller, e.g. the estimator), 'off'", unit='choice',
                                    choices=DISTURBANCE_SOURCES)
    thrust_lag_s: float = param(0.0, description="time constant of the rotors' thrust lag "
                                'the command leads (0: none)', unit='s', min=0.0,
                                max=MAX_THRUST_LAG_S, tunable=True)
    angular_observer: bool = param(True, description="estimate the residual of omega_R' "
                                   '(inertia error, torque disturbance) from the gyro and '
                                   'cancel it in the rotational input', unit='switch')
    angular_eps_s: float = param(0.005, description='eps of the angular-residual observer: '
                                 'double pole at -1/eps', unit='s', above=0.0, max=1.0,
                                 tunable=True)
    estimate_inertias: bool = param(False, description='estimate the vehicle mass and the '
                                    'winch inertia Jbar_W from the estimated force and the '
                                    'accelerations (active winch, own observer)',
                                    unit='switch')
    inertia_memory_s: float = param(2.0, description='memory of the mass and winch-inertia '
                                    'estimates (forgetting)', unit='s', above=0.0, max=1000.0,
                                    tunable=True)
    inertia_prior: float = param(0.3, description='prior standard deviation of the mass and '
                                 'winch-inertia errors, relative to their values', unit='1',
                                 above=0.0, max=1.0)
    max_angular_residual_rad_s2: float = param(50.0, description='bound of the cancelled '
                                               "omega_R' residual, per axis", unit='rad/s^2',
                                               above=0.0, max=1000.0)

    def __post_init__(self) -> None:
        check_fields(self)

    def integral_pole(self, name: str) -> float:
        """The integral pole of output channel ``name``."""
        if name == 'yaw':
            return self.integral_pole_yaw
        if RELATIVE_DEGREES[name] == 2:
            return self.integral_pole_force
        return self.integral_pole_q


def robust_gains(gains: PoleGains, config: RobustDflConfig, names) -> PoleGains:
    """``gains`` with the integral poles of ``config`` on ``names`` (none if switched off)."""
    if not config.integral_action:
        return PoleGains(gains.poles)
    return gains.with_integral({name: config.integral_pole(name) for name in names})


def check_observer_sampling(config: RobustDflConfig, disturbance: DisturbanceObserverConfig,
                            step_period_s: float, period_source: str = 'the step period') -> None:
    """The robust law's own observer steps once per control step: ``eps`` must allow it.

    With ``config.enabled`` and ``disturbance_source = 'controller'`` the
    :class:`~tethered_uav_ros.estimation.disturbance.DisturbanceObserver` gets one sample per
    step, so ``step_period_s`` is its sample period and must satisfy the rule of the
    high-gain observers, ``T <= MAX_PERIOD_OVER_EPS * eps`` (:func:`~tethered_uav_ros.
    estimation.hgo.check_sampling`; beyond it the discretised gains of (4.85) are outside
    what they were validated for, and the estimate peaks or lags). Nothing is checked when
    the observer does not run. ``period_source`` says where the period comes from (e.g.
    ``'1/rate_hz = 0.03 s'``), for the message.

    :raises InvalidParameterError: naming ``disturbance.eps_s``, its value and the rule.
    """
    if not config.enabled or config.disturbance_source != 'controller':
        return
    try:
        check_sampling('disturbance.eps_s', disturbance.eps_s, step_period_s)
    except InvalidParameterError as exc:
        raise InvalidParameterError(
            exc.name, exc.value,
            f'{exc.rule}: the robust DFL steps its disturbance observer once per control '
            f'step ({period_source}); raise disturbance.eps_s (and '
            'disturbance.max_sample_period_s) to at least that period, or step faster') \
            from exc


def make_dfl_controller(params: SystemParams, output: str, gains: PoleGains | None = None,
                        rotation_model: str = 'rate', rate_loop_bandwidth_rad_s=None,
                        limits: DflLimits | None = None,
                        config: RobustDflConfig | None = None,
                        disturbance: DisturbanceObserverConfig | None = None, *,
                        codegen=None):
    """The DFL a node flies: the robust one if ``config.enabled``, else the plain one.

    :class:`RobustDflController` or :class:`DflController` with the same arguments
    (``gains``: the poles without integral action).
    """
    config = config if config is not None else RobustDflConfig()
    if not config.enabled:
        return DflController(params, output, gains, rotation_model, rate_loop_bandwidth_rad_s,
                             limits, codegen=codegen)
    return RobustDflController(params, output, gains, rotation_model,
                               rate_loop_bandwidth_rad_s, limits, config, disturbance,
                               codegen=codegen)


class RobustDflController:
    """:class:`DflController` with the additions of the module docstring; ``Controller``.

    Args:
        params: the model's parameters (the controller's belief, not the plant's).
        output, rotation_model, rate_loop_bandwidth_rad_s, limits, codegen: as
            :class:`DflController`.
        gains: the poles without integral action (``PoleGains.uniform`` by default); the
            integral poles come from ``config``.
        config: :class:`RobustDflConfig`.
        disturbance: the :class:`DisturbanceObserverConfig` of the controller's own observer
            (``disturbance_source = 'controller'``).
        generated_observer: the observer's step in generated code (default) or step by step
            in Python (the same numbers; the reference of the tests and benchmarks).

    Attributes:
        dfl: the wrapped :class:`DflController`.
        observer: the :class:`DisturbanceObserver` or ``None``.
        angular: the :class:`AngularResidualObserver` (``angular_observer``) or ``None``.
        inertias: the :class:`InertiaEstimator` (``estimate_inertias``) or ``None``.
    """

    def __init__(self, params: SystemParams, output: str = 'a', gains: PoleGains | None = None,
                 rotation_model: str = 'torque', rate_loop_bandwidth_rad_s=None,
                 limits: DflLimits | None = None, config: RobustDflConfig | None = None,
                 disturbance: DisturbanceObserverConfig | None = None, *,
                 codegen=None, generated_observer: bool = True) -> None:
        self.config = config if config is not None else RobustDflConfig()
        self.dfl = DflController(params, output, None, rotation_model,
                                 rate_loop_bandwidth_rad_s, limits, codegen=codegen)
        self.params = params
        self.output_names = self.dfl.output_names
        self.gains = gains if gains is not None else PoleGains.uniform(self.output_names)
        self.dfl.thrust_lag_s = self.config.thrust_lag_s
        self.observer = None
        if self.config.disturbance_source == 'controller':
            self.observer = DisturbanceObserver(
                params, disturbance if disturbance is not None else DisturbanceObserverConfig(),
                codegen=codegen, generated=generated_observer)
        self._t_observed: float | None = None
        self.angular = None
        if self.config.angular_observer:
            self.angular = AngularResidualObserver(self.config.angular_eps_s,
                                                   self.config.max_angular_residual_rad_s2)
        self._inertia = params.vehicle.inertia
        self._inertia_inverse = np.linalg.inv(self._inertia)
        self._bandwidth = np.asarray(self.dfl.model.bandwidth_vector, dtype=float)
        self._rotational_input: np.ndarray | None = None
        self.inertias = None
        self._mass, self._jbar = params.vehicle.mass_kg, params.actuator.jbar_kg
        if (self.config.estimate_inertias and self.observer is not None
                and self.dfl.output in ('a', 'b') and self._jbar > 0.0):
            prior = self.config.inertia_prior
            self.inertias = InertiaEstimator(prior * self._mass, prior * self._jbar,
                                             self.config.inertia_memory_s, 0.5 * self._mass,
                                             0.5 * self._jbar)

    @property
    def backend(self) -> str:
        """Which code runs the law: ``'compiled'`` or ``'interpreted'``."""
        return self.dfl.backend

    @property
    def last_disturbance(self) -> DisturbanceEstimate | None:
        """The observer's estimate at its last step (``None`` before one or without it)."""
        if self.observer is None or self._t_observed is None:
            return None
        return self.observer.estimate(self._t_observed)

    @property
    def backend_reason(self) -> str:
        """Why :attr:`backend` is used (:attr:`DflController.backend_reason`)."""
        return self.dfl.backend_reason

    @property
    def gains(self) -> PoleGains:
        """The error poles without integral action; assigning keeps the integral poles."""
        return self._base_gains

    @gains.setter
    def gains(self, gains: PoleGains) -> None:
        self.dfl.gains = robust_gains(gains, self.config, self.output_names)
        self._base_gains = PoleGains(gains.poles)

    @property
    def limits(self) -> DflLimits:
        """The wrapped law's bounds and guards (:attr:`DflController.limits`)."""
        return self.dfl.limits

    @limits.setter
    def limits(self, limits: DflLimits) -> None:
        self.dfl.limits = limits

    def retune(self, config: RobustDflConfig) -> None:
        """Apply a new ``config`` at the next step: integral poles, thrust lag and memories.

        ``angular_eps_s`` and ``inertia_memory_s`` change too (the estimators' states kept).

        The integrals and the compensator are kept (a new pole changes the command by what
        the new gains make of the same errors, as a new error pole does). The switches
        (``enabled``, ``integral_action``, ``disturbance_source``) build a different law:
        changing them raises ``ValueError``.
        """
        for name in ('enabled', 'integral_action', 'disturbance_source', 'angular_observer',
                     'max_angular_residual_rad_s2', 'estimate_inertias', 'inertia_prior'):
            if getattr(config, name) != getattr(self.config, name):
                raise ValueError(f'robust.{name}={getattr(config, name)!r}: read-only, '
                                 'restart to change it')
        self.config = config
        self.gains = self._base_gains
        self.dfl.thrust_lag_s = config.thrust_lag_s
        if self.angular is not None:
            self.angular.eps_s = config.angular_eps_s
        if self.inertias is not None:
            self.inertias.memory_s = config.inertia_memory_s

    @property
    def holding(self) -> bool:
        """Whether the law is latched in ``'singularity_hold'``."""
        return self.dfl.holding

    @property
    def compensator(self) -> np.ndarray:
        """The wrapped law's ``(f_R, f_R', ...)`` (:attr:`DflController.compensator`)."""
        return self.dfl.compensator

    @property
    def integral(self) -> np.ndarray:
        """The integrals of the output errors (:attr:`DflController.integral`)."""
        return self.dfl.integral

    def set_disturbance_estimate(self, external_force_w_n=(0.0, 0.0, 0.0),
                                 thrust_scale: float = 1.0) -> None:
        """Feed forward an estimate from outside (``disturbance_source = 'external'``)."""
        if self.config.disturbance_source != 'external':
            raise ValueError(f"RobustDflController.set_disturbance_estimate: the source is "
                             f"{self.config.disturbance_source!r}; 'external' takes it")
        self.dfl.set_disturbance_estimate(external_force_w_n, thrust_scale)

    def engage(self, t: float, state: TetherState, platform: PlatformState,
               link_force_estimate: float | None = None,
               thrust_n: float | None = None) -> None:
        """Engage the law (bumpless) and start the observer at ``state``."""
        if self.observer is not None:
            self.observer.initialize(t, state.q, state.q_dot)
            self.dfl.set_disturbance_estimate()
        if self.inertias is not None:
            self.inertias.reset()
            self.dfl.set_inertias(self._mass, self._jbar)
        self._t_observed = None
        if self.angular is not None:
            self.angular.initialize(t, state.omega_r)
            self.dfl.angular_acceleration_offset = np.zeros(3)
        self._rotational_input = None
        self.dfl.engage(t, state, platform, link_force_estimate, thrust_n)

    def update(self, t: float, state: TetherState, platform: PlatformState, reference,
               dt: float) -> Command:
        """Observer step on ``state`` with the thrust and winch force acting now, then the law."""
        self._observe(t, state, platform)
        return self._applied(state, self.dfl.update(t, state, platform, reference, dt))

    def update_from_trajectory(self, t: float, state: TetherState, platform: PlatformState,
                               trajectory, dt: float) -> Command:
        """:meth:`update` with the jets of ``trajectory``.

        As :meth:`DflController.update_from_trajectory`.
        """
        self._observe(t, state, platform)
        return self._applied(state, self.dfl.update_from_trajectory(t, state, platform,
                                                                    trajectory, dt))

    def _applied(self, state: TetherState, command: Command) -> Command:
        """Give the angular-residual observer the rotational input of ``command``."""
        if self.angular is not None:
            self._rotational_input = (command.torque_flu_nm if self.dfl.rotation_model ==
                                      'torque' else command.body_rates_flu)
            self.angular.set_input(self._model_angular_accel(state.omega_r))
        return command

    def _model_angular_accel(self, omega: np.ndarray) -> np.ndarray:
        """The nominal ``omega_R'`` at ``omega`` with the held rotational input."""
        held = self._rotational_input
        if self.dfl.rotation_model == 'torque':
            # J^-1 (tau - omega x J omega), the cross product written out (numpy's cross
            # costs more than the rest of the step's arithmetic at this size).
            wx, wy, wz = omega.tolist()
            hx, hy, hz = (self._inertia @ omega).tolist()
            gyro = np.array((wy * hz - wz * hy, wz * hx - wx * hz, wx * hy - wy * hx))
            return self._inertia_inverse @ (held - gyro)
        return self._bandwidth * (held - omega)

    def _separate_inertias(self, t: float, state: TetherState, platform: PlatformState,
                           force: np.ndarray) -> np.ndarray:
        """Mass and winch inertia out of the split's force; returns the force to feed."""
        # The accelerations of the last step's reference (q'') at the measured (q, q'):
        # noise-free, and the outputs' own while they track.
        q_ddot = np.array([self.dfl.reference_derivative(name, 2)
                           for name in ('link_length', 'elevation', 'azimuth')])
        accel_w = platform.rotation_wc @ (link_jacobian(state.q) @ q_ddot + acceleration_bias(
            state.q, state.q_dot, platform))
        d_w = platform.rotation_wc @ link_direction(state.q[1], state.q[2])
        estimator = self.inertias
        estimator.update(t, force, accel_w, d_w, q_ddot[0])
        mass_error = estimator.mass_error_kg
        self.dfl.set_inertias(self._mass + mass_error,
                              self._jbar + estimator.winch_inertia_error_kg)
        return estimator.force_w_n + mass_error * self.params.gravity_m_s2 * E3

    def _observe(self, t: float, state: TetherState, platform: PlatformState) -> None:
        if self.angular is not None:
            end = (None if self._rotational_input is None
                   else self._model_angular_accel(state.omega_r))
            self.dfl.angular_acceleration_offset = self.angular.update(t, state.omega_r, end)
        if self.observer is None:
            return
        compensator = self.dfl.compensator
        winch = compensator[2] if compensator.size == 4 else 0.0
        self.observer.update(t, state.q, state.rotation_wr, float(compensator[0]),
                             float(winch), platform)
        self._t_observed = float(t)
        force, scale = self.observer.feedforward()
        if self.inertias is not None:
            force = self._separate_inertias(t, state, platform, force)
        if np.all(np.isfinite(force)) and math.isfinite(scale):
            self.dfl.set_disturbance_estimate(force, scale)
