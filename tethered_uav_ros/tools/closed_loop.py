"""In-process closed-loop runner: a controller of Table 4.4 flying the Cartesian plant.

One run: every control period ``T_c`` the controller gets the (true, noisy or estimated)
state, the platform motion and the reference sample, and returns a
:class:`~tethered_uav_ros.control.base.Command`; the plant
(:class:`~tethered_uav_ros.sim.plant.CartesianPlant`, RK4 with step ``h``, ``T_c = n h``)
then integrates ``n`` steps with the actuator model:

- ``ideal``: the command's :meth:`~tethered_uav_ros.control.base.Command.inputs_profile`
  (thrust and winch-force polynomials of a DFL compensator, torque held), evaluated at every
  RK4 stage, so an ideal DFL loop reaches the numerical floor;
- ``lag``: :class:`~tethered_uav_ros.sim.actuators.RotorActuators` (first-order motor lag and
  saturation of thrust and torque) fed with the command at each plant step;
- ``px4_rate_loop``: the command's body rates through
  :class:`~tethered_uav_ros.sim.actuators.RateLoop` (PX4's rate PID, run every plant step on
  the true rates) whose torque, with the commanded thrust, goes through the same motor lag.

The winch force always follows the command's profile (an ideal winch drive). Errors are
``reference - measured`` per output channel, measured on the TRUE state (also when the
controller sees noise or an estimate); angle errors are wrapped to ``(-pi, pi]``.

The controller is driven by a :class:`~tethered_uav_ros.control.supervisor.ControlSupervisor`,
the one the ``controller`` node uses: it engages on the first state with the given reference
as its plan (no pre-arm hold: the vehicle counts as armed), computes ``dt`` from the stamps,
measures the outputs and runs the same mode machine. With an estimator the observer sits in
an :class:`~tethered_uav_ros.estimation.supervisor.EstimatorSupervisor` (the ``estimator``
node's core, the observer initialised by the caller), so sensor gaps (``sensor_gaps``) walk the
same ladder as on the vehicle: bridged by prediction (DEGRADED), then withheld (the
supervisor's SAFE_HOLD), then resumed.

In an autopilot hold (``autopilot_holds``, a window of the autopilot's offboard-loss failsafe)
the supervisor is told that the autopilot is in ``AUTO.LOITER`` and the rotors fly PX4's
position hold instead of the command (:class:`~tethered_uav_ros.sim.px4_emulator.
PositionHold`, the SITL emulator's, on the true position and velocity, through the rate loop
of ``px4_rate_loop``); the winch still follows the command (the supervisor's FAILSAFE_HOLD).
At the end of the window the autopilot is in ``OFFBOARD`` again and the supervisor resumes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from tethered_uav_ros.control.base import Command
from tethered_uav_ros.control.supervisor import (ControlSupervisor, StateEstimate,
                                                 SupervisorConfig, SupervisorOutput)
from tethered_uav_ros.core.errors import SingularityError
from tethered_uav_ros.core.frames import hat, vector_frd_to_flu
from tethered_uav_ros.core.measurements import AppliedInputs
from tethered_uav_ros.core.model import Inputs, TetherState
from tethered_uav_ros.core.outputs import measured_outputs, measured_values, output_errors
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.trajectories import Trajectory
from tethered_uav_ros.estimation.supervisor import (EstimatorSupervisor,
                                                    EstimatorSupervisorConfig)
from tethered_uav_ros.protocols.mavlink_px4 import ThrustModel
from tethered_uav_ros.sim.actuators import RateLoop, RateLoopGains, RotorActuators
from tethered_uav_ros.sim.plant import LINK_MODELS, CartesianPlant, PlantConfig
from tethered_uav_ros.sim.px4_emulator import EmulatorConfig, PositionHold
from tethered_uav_ros.sim.platform_motion import PlatformMotion
from tethered_uav_ros.sim.sensors import (GimbalEncoderModel, ImuModel, SensorSuite,
                                          WinchEncoderModel)

ACTUATOR_MODELS = ('ideal', 'lag', 'px4_rate_loop')
SENSOR_MODELS = ('ideal', 'noisy')
#: Output channels a log can hold, with the unit of their error.
OUTPUT_UNITS = {'link_length': 'm', 'elevation': 'rad', 'azimuth': 'rad', 'link_force': 'N',
                'thrust_angle': 'rad', 'yaw': 'rad'}
#: Relative tolerance for "the thrust is on its bound" and for T_c / h being an integer.
_BOUND_TOLERANCE = 1e-9


def _check(owner: str, name: str, value: float, ok: bool, rule: str) -> None:
    if not ok:
        raise ValueError(f'{owner}.{name}={value!r}: {rule}')


def _px4_like_rate_gains() -> RateLoopGains:
    # Inertia-scaled (angular-acceleration) gains: omega' ~ kp (omega_cmd - omega), i.e. a
    # rate-loop bandwidth of about 25 rad/s, the order of PX4's defaults on a 450 mm frame.
    return RateLoopGains(kp=(25.0, 25.0, 15.0), ki=(10.0, 10.0, 5.0), kd=(0.05, 0.05, 0.0),
                         integrator_limit=(5.0, 5.0, 5.0))


@dataclass(frozen=True)
class StateNoise:
    """Standard deviations of the additive noise of the ``noisy`` sensor model (per axis).

    Attributes:
        q: on ``(l [m], phi [rad], delta [rad])``.
        q_dot: on ``q'`` [m/s, rad/s, rad/s].
        attitude_rad: rotation vector ``n`` of ``R_meas = R exp([n]x)`` [rad] (body frame).
        rates_rad_s: on ``omega_R`` [rad/s] (FLU).
    """

    q: tuple = (1e-3, 1e-3, 1e-3)
    q_dot: tuple = (5e-3, 5e-3, 5e-3)
    attitude_rad: float = 2e-3
    rates_rad_s: float = 5e-3

    def __post_init__(self) -> None:
        for name in ('q', 'q_dot', 'attitude_rad', 'rates_rad_s'):
            value = np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (3,))
            _check('StateNoise', name, getattr(self, name),
                   bool(np.all(np.isfinite(value)) and np.all(value >= 0.0)),
                   'must be finite and >= 0 (scalar or 3 values)')
            object.__setattr__(self, name, tuple(float(v) for v in value))


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Settings of one closed-loop run.

    Attributes:
        control_period_s: ``T_c`` [s], an integer multiple of ``plant_dt_s``.
        plant_dt_s: RK4 step ``h`` of the plant [s].
        duration_s: simulated time [s].
        link_model: ``rigid`` or ``compliant`` (:data:`~tethered_uav_ros.sim.plant.
            LINK_MODELS`).
        actuators: ``ideal``, ``lag`` or ``px4_rate_loop`` (module docstring).
        motor_time_constant_s: first-order lag of thrust and torque [s] (``lag``,
            ``px4_rate_loop``).
        torque_limit_nm: per-axis torque bound of the motors [N m].
        rate_loop_gains: the PX4-like rate PID (inertia-scaled gains, see
            :class:`~tethered_uav_ros.sim.actuators.RateLoopGains`).
        sensors: ``ideal`` (the controller sees the true state) or ``noisy``.
        noise: :class:`StateNoise` of the ``noisy`` sensor model.
        settle_time_s: the summary metrics use samples with ``t >= settle_time_s``.
        progress_every_s: simulated time between two progress callbacks [s].
    """

    control_period_s: float = 1e-3
    plant_dt_s: float = 1e-3
    duration_s: float = 10.0
    link_model: str = 'rigid'
    actuators: str = 'ideal'
    motor_time_constant_s: float = 0.02
    torque_limit_nm: float = 2.0
    rate_loop_gains: RateLoopGains = field(default_factory=_px4_like_rate_gains)
    sensors: str = 'ideal'
    noise: StateNoise = field(default_factory=StateNoise)
    settle_time_s: float = 2.0
    progress_every_s: float = 1.0

    def __post_init__(self) -> None:
        owner = 'ClosedLoopConfig'
        for name in ('control_period_s', 'plant_dt_s', 'duration_s', 'torque_limit_nm',
                     'progress_every_s'):
            value = getattr(self, name)
            _check(owner, name, value, isinstance(value, (int, float)) and math.isfinite(value)
                   and value > 0.0, 'must be finite and > 0')
        for name in ('motor_time_constant_s', 'settle_time_s'):
            value = getattr(self, name)
            _check(owner, name, value, isinstance(value, (int, float)) and math.isfinite(value)
                   and value >= 0.0, 'must be finite and >= 0')
        ratio = self.control_period_s / self.plant_dt_s
        _check(owner, 'control_period_s', self.control_period_s,
               ratio >= 1.0 - _BOUND_TOLERANCE
               and abs(ratio - round(ratio)) <= _BOUND_TOLERANCE * ratio,
               f'must be an integer multiple (>= 1) of plant_dt_s={self.plant_dt_s}')
        _check(owner, 'link_model', self.link_model, self.link_model in LINK_MODELS,
               f'must be one of {LINK_MODELS}')
        _check(owner, 'actuators', self.actuators, self.actuators in ACTUATOR_MODELS,
               f'must be one of {ACTUATOR_MODELS}')
        _check(owner, 'sensors', self.sensors, self.sensors in SENSOR_MODELS,
               f'must be one of {SENSOR_MODELS}')
        _check(owner, 'settle_time_s', self.settle_time_s,
               self.settle_time_s < self.duration_s, f'must be < duration_s={self.duration_s}')

    @property
    def substeps(self) -> int:
        """Plant steps per control period."""
        return int(round(self.control_period_s / self.plant_dt_s))

    @property
    def steps(self) -> int:
        """Control periods in the run."""
        return int(math.floor(self.duration_s / self.control_period_s + _BOUND_TOLERANCE))


@dataclass(frozen=True, eq=False)
class ClosedLoopMetrics:
    """Summary of a run, over the samples with ``t >= settle_time_s``.

    Attributes:
        settle_time_s: start of the evaluated window [s].
        rms_error, max_error: per output channel (unit of :data:`OUTPUT_UNITS`).
        link_force_min_n, link_force_max_n: over the whole run [N].
        thrust_saturation_fraction: fraction of control periods whose commanded thrust is
            on (or beyond) a thrust bound of the vehicle.
        step_time_median_s, step_time_p99_s: wall time of ``controller.update`` [s].
    """

    settle_time_s: float
    rms_error: Mapping[str, float]
    max_error: Mapping[str, float]
    link_force_min_n: float
    link_force_max_n: float
    thrust_saturation_fraction: float
    step_time_median_s: float
    step_time_p99_s: float


@dataclass(frozen=True, eq=False)
class ClosedLoopLog:
    """Everything a run recorded, one row per control period (at its start ``t``).

    Attributes:
        t: times [s], shape (N,).
        q, q_dot: true ``(l, phi, delta)`` and rates, shape (N, 3).
        link_force_n: true ``f_L`` [N] with the inputs applied at ``t``, shape (N,).
        link_force_bounds_n: ``(link.force_min, link.force_max)`` of the plant [N].
        output_names: the controller's output channels.
        reference, measured, error: per output channel, shape (N, n_out); ``error =
            reference - measured`` (yaw wrapped).
        thrust_n: commanded ``f_R`` [N] at ``t``; body_rates_flu, torque_flu_nm: (N, 3).
        winch_force_n: commanded ``taubar_W`` [N] (0 where none is commanded).
        status: the command's status per period, shape (N,) of ``str``.
        mode: the supervisor's mode per period (:class:`~tethered_uav_ros.control.
            supervisor.Mode` values), shape (N,) of ``str``.
        step_time_s: wall time of each ``controller.update`` [s] (NaN in the periods of a
            supervisor's hold, which does not call it).
        completed: the run reached ``duration_s``; otherwise ``failure`` says why.
        metrics: :class:`ClosedLoopMetrics`.
    """

    t: np.ndarray
    q: np.ndarray
    q_dot: np.ndarray
    link_force_n: np.ndarray
    link_force_bounds_n: tuple
    output_names: tuple
    reference: np.ndarray
    measured: np.ndarray
    error: np.ndarray
    thrust_n: np.ndarray
    body_rates_flu: np.ndarray
    torque_flu_nm: np.ndarray
    winch_force_n: np.ndarray
    status: np.ndarray
    mode: np.ndarray
    step_time_s: np.ndarray
    completed: bool
    failure: str
    metrics: ClosedLoopMetrics

    def error_of(self, name: str) -> np.ndarray:
        """The error column of output ``name``."""
        return self.error[:, self.output_names.index(name)]


@dataclass(frozen=True, eq=False)
class ClosedLoopStep:
    """What the supervisor got and gave at one control period (``run_closed_loop(trace=)``).

    Attributes:
        now_s: the period's start [s] (the receive time and the stamps).
        estimate: the estimate it stepped on, or ``None`` when the estimator withheld it.
        platform: the platform state it had.
        output: its output (``None`` when disengaged).
    """

    now_s: float
    estimate: StateEstimate | None
    platform: PlatformState
    output: SupervisorOutput | None


def _noisy(state: TetherState, noise: StateNoise, rng: np.random.Generator) -> TetherState:
    draws = rng.standard_normal(12)
    rotation_vector = np.asarray(noise.attitude_rad) * draws[6:9]
    angle = float(np.linalg.norm(rotation_vector))
    skew = hat(rotation_vector)
    # Rodrigues' formula: exp([n]x) exactly, so the measured attitude stays a rotation.
    if angle > 0.0:
        exp = (np.eye(3) + math.sin(angle) / angle * skew
               + (1.0 - math.cos(angle)) / angle ** 2 * skew @ skew)
    else:
        exp = np.eye(3)
    return TetherState(q=state.q + np.asarray(noise.q) * draws[0:3],
                       q_dot=state.q_dot + np.asarray(noise.q_dot) * draws[3:6],
                       rotation_wr=state.rotation_wr @ exp,
                       omega_r=state.omega_r + np.asarray(noise.rates_rad_s) * draws[9:12])


class _TimedLaw:
    """A controller that keeps the wall time of its last ``update`` (the step-time metric)."""

    def __init__(self, controller) -> None:
        self.inner = controller
        self.output_names = controller.output_names
        self.update_s = math.nan

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def engage(self, *args, **kwargs) -> None:
        """The inner controller's ``engage``."""
        self.inner.engage(*args, **kwargs)

    def update(self, *args) -> Command:
        """The inner controller's ``update``, timed."""
        start = time.perf_counter()
        command = self.inner.update(*args)
        self.update_s = time.perf_counter() - start
        return command


class _Actuation:
    """The actuator model between the command and the plant (module docstring)."""

    def __init__(self, params: SystemParams, config: ClosedLoopConfig,
                 initial: Inputs) -> None:
        self.mode = config.actuators
        self.dt = config.plant_dt_s
        self.rotors = None
        self.rate_loop = None
        if self.mode != 'ideal':
            self.rotors = RotorActuators(config.motor_time_constant_s, params.vehicle,
                                         config.torque_limit_nm, initial)
        if self.mode == 'px4_rate_loop':
            self.rate_loop = RateLoop(config.rate_loop_gains, params.vehicle.inertia,
                                      config.torque_limit_nm)

    def inputs(self, command: Command, t_period: float, t: float, plant: CartesianPlant):
        """The plant's input source for the step starting at ``t``."""
        profile = command.inputs_profile(t_period)
        if self.mode == 'ideal':
            return profile
        wanted = profile(t)
        if self.mode == 'px4_rate_loop':
            torque = self.rate_loop.torque(command.body_rates_flu, plant.state.omega_r,
                                           self.dt)
            wanted = Inputs(wanted.thrust_n, torque, wanted.winch_force_n)
        return self.rotors.update(self.dt, wanted)

    def hold_inputs(self, hold: PositionHold, command: Command, t_period: float, t: float,
                    plant: CartesianPlant) -> Inputs:
        """The autopilot's position hold on the rotors, the command's winch force."""
        state = plant.state
        rates_frd, thrust = hold.update(state.position_w, state.velocity_w, state.rotation_wr,
                                        self.dt)
        torque = self.rate_loop.torque(vector_frd_to_flu(rates_frd), state.omega_r, self.dt)
        winch = command.inputs_profile(t_period)(t).winch_force_n
        return self.rotors.update(self.dt, Inputs(thrust, torque, winch))


def run_closed_loop(params: SystemParams, controller, reference: Trajectory,
                    platform_motion: PlatformMotion, initial_state: TetherState,
                    config: ClosedLoopConfig, rng: np.random.Generator | None = None,
                    progress: Callable[[float, float], None] | None = None, *,
                    estimator=None, link_force_estimate: float | None = None,
                    initial_thrust_n: float | None = None,
                    sensor_models: Sequence | None = None,
                    supervisor_config: SupervisorConfig | None = None,
                    estimator_config: EstimatorSupervisorConfig | None = None,
                    sensor_gaps: Sequence[tuple[float, float]] = (),
                    trace: list | None = None,
                    plant_disturbance=None,
                    autopilot_holds: Sequence[tuple[float, float]] = ()) -> ClosedLoopLog:
    """Fly ``controller`` on the Cartesian plant of ``params`` (module docstring).

    Args:
        params: the plant's (true) parameters.
        controller: a ``Controller`` (:mod:`tethered_uav_ros.control.base`) with an
            ``output_names`` attribute (the channels of its output set).
        reference: a :class:`~tethered_uav_ros.core.trajectories.Trajectory` with (at least)
            the controller's channels (see
            :func:`~tethered_uav_ros.core.flatness.flat_outputs_from_trajectory`): the
            supervisor's plan from ``t = 0``, taken as checked.
        platform_motion: the platform (:class:`~tethered_uav_ros.sim.platform_motion.
            PlatformMotion`).
        initial_state: the model state at ``t = 0``.
        config: :class:`ClosedLoopConfig`.
        rng: the generator of the ``noisy`` sensors and of the estimator's sensors
            (required for those, unused otherwise).
        progress: called as ``progress(t_s, duration_s)`` every ``config.progress_every_s``.
        estimator: ``None`` or a ``StateEstimator`` (:mod:`tethered_uav_ros.estimation.base`),
            initialised by the caller, fed by the simulator's IMU, winch and gimbal encoders
            (seeded by ``rng``), the applied thrust and winch force and the platform through
            an :class:`~tethered_uav_ros.estimation.supervisor.EstimatorSupervisor`; the
            controller then sees its estimate (at every period, predicted to its start). It is
            a stateful object, hence an argument and not configuration.
        sensor_models: the sensors feeding ``estimator`` (``SensorModel`` objects of
            :mod:`tethered_uav_ros.sim.sensors`, e.g. a noise-free ``ImuModel``); ``None``:
            the default ``ImuModel``, ``WinchEncoderModel`` and ``GimbalEncoderModel``.
        link_force_estimate, initial_thrust_n: for ``controller.engage`` (via the
            supervisor's engage).
        supervisor_config: the supervisor's settings; default: ``rate_hz = 1 / T_c``, no
            pre-arm hold, the node's defaults otherwise.
        estimator_config: the estimator supervisor's settings; default: the node's defaults
            with ``start='given'``, mode ``planar`` when no gimbal encoder is among the sensors
            (the IMU-only observer), ``publish_rate_hz = 1 / T_c``.
        sensor_gaps: ``(start_s, end_s)`` intervals in which every sensor sample is lost (the
            platform and the applied inputs still arrive).
        trace: if a list, one :class:`ClosedLoopStep` per period is appended to it.
        plant_disturbance: ``None`` or a :class:`~tethered_uav_ros.sim.disturbances.
            PlantDisturbance` (wind, gusts, thrust-model error) acting on the plant only; the
            estimator gets the unscaled inputs.
        autopilot_holds: ``(start_s, end_s)`` windows of the autopilot's failsafe hold
            (module docstring; needs ``actuators='px4_rate_loop'``).

    A :class:`SingularityError` or ``FloatingPointError`` of the plant ends the run early
    (``completed = False``, ``failure`` names it); the log holds what was flown.
    """
    if (config.sensors == 'noisy' or estimator is not None) \
            and not isinstance(rng, np.random.Generator):
        raise ValueError(f'rng={rng!r}: noisy sensors and estimators need a '
                         'numpy.random.Generator')
    names = tuple(controller.output_names)
    unknown = [name for name in names if name not in OUTPUT_UNITS]
    if unknown:
        raise ValueError(f'controller.output_names={names!r}: unknown channels {unknown}')
    if not isinstance(reference, Trajectory):
        raise ValueError(f'reference={reference!r}: must be a Trajectory of the channels '
                         f'{names}')
    holds = tuple((float(a), float(b)) for a, b in autopilot_holds)
    if holds and config.actuators != 'px4_rate_loop':
        raise ValueError(f'autopilot_holds={holds!r}: the autopilot hold flies through the '
                         "rate loop (actuators='px4_rate_loop')")
    period = config.control_period_s
    law = _TimedLaw(controller)
    supervisor = ControlSupervisor(params, law, supervisor_config or SupervisorConfig(
        rate_hz=1.0 / period, hold_until_armed=False))
    plant = CartesianPlant.from_tether_state(
        params, platform_motion, PlantConfig(dt_s=config.plant_dt_s,
                                             link_model=config.link_model),
        0.0, initial_state)
    hover = Inputs(params.vehicle.mass_kg * params.gravity_m_s2, np.zeros(3))
    actuation = _Actuation(params, config, hover if initial_thrust_n is None
                           else Inputs(initial_thrust_n, np.zeros(3)))
    suite = core = None
    if estimator is not None:
        models = (sensor_models if sensor_models is not None
                  else (ImuModel(), WinchEncoderModel(), GimbalEncoderModel()))
        suite = SensorSuite(models, rng)
        planar = not any(isinstance(model, GimbalEncoderModel) for model in models)
        core = EstimatorSupervisor(params, estimator, estimator_config or (
            EstimatorSupervisorConfig(mode='planar' if planar else 'general',
                                      publish_rate_hz=1.0 / period, start='given')))
        core.on_platform(0.0, 0.0, platform_motion.state(0.0))
        core.start_given(0.0)
    gaps = tuple((float(a), float(b)) for a, b in sensor_gaps)
    weight = params.vehicle.mass_kg * params.gravity_m_s2
    position_hold = PositionHold(EmulatorConfig(ThrustModel(params.vehicle.thrust_max_n),
                                                weight))
    autopilot_mode = None
    rows: dict = {key: [] for key in ('t', 'q', 'q_dot', 'f_l', 'ref', 'meas', 'thrust',
                                      'rates', 'torque', 'winch', 'status', 'mode', 'timing')}
    failure = ''
    next_progress = config.progress_every_s
    for k in range(config.steps):
        t = k * period
        platform = platform_motion.state(t)
        supervisor.on_platform(t, platform)
        true_state = plant.tether_state()
        if holds:
            in_hold = any(a <= t < b for a, b in holds)
            mode = 'AUTO.LOITER' if in_hold else 'OFFBOARD'
            if mode != autopilot_mode:
                autopilot_mode = mode
                supervisor.on_autopilot_mode(mode, t)
                position_hold.reset()
            supervisor.on_autopilot_stream(t)
        estimate = _seen(core, config, rng, t, true_state)
        law.update_s = math.nan
        if k == 0:
            supervisor.on_estimate(t, estimate)
            engaged, message = supervisor.engage(t, plan=reference, thrust_n=initial_thrust_n,
                                                 link_force_estimate=link_force_estimate)
            if not engaged:
                raise ValueError(f'run_closed_loop: {message}')
            output = supervisor.step_again(t)
        else:
            output = None if estimate is None else supervisor.on_estimate(t, estimate)
            if output is None:
                output = supervisor.step_again(t)
        rows['timing'].append(law.update_s)
        if trace is not None:
            trace.append(ClosedLoopStep(t, estimate, platform, output))
        command = output.command
        try:
            for j in range(config.substeps):
                t_step = t + j * plant.config.dt_s
                if autopilot_mode == 'AUTO.LOITER':
                    source = plant_source = actuation.hold_inputs(position_hold, command, t,
                                                                  t_step, plant)
                else:
                    source = plant_source = actuation.inputs(command, t, t_step, plant)
                if plant_disturbance is not None:
                    plant.set_external_force(plant_disturbance.force_w(t_step))
                    plant_source = plant_disturbance.scaled(source)
                if j == 0:
                    applied = plant_source(t) if callable(plant_source) else plant_source
                    link_force = plant.link_force(applied)
                plant.step(plant_source)
                if core is not None:
                    _feed_estimator(core, suite, plant, source, platform_motion, command, t,
                                    gaps, plant_source)
        except (SingularityError, FloatingPointError) as error:
            failure = f'{type(error).__name__} at t={t:.4f} s: {error}'
        if failure:
            break
        _record(rows, t, true_state, link_force, names, platform, output)
        if progress is not None and t + period >= next_progress - _BOUND_TOLERANCE:
            progress(t + period, config.duration_s)
            next_progress += config.progress_every_s
    return _build_log(rows, names, params, config, failure)


def _seen(core: EstimatorSupervisor | None, config: ClosedLoopConfig,
          rng: np.random.Generator | None, t: float,
          true_state: TetherState) -> StateEstimate | None:
    """What the controller sees at ``t``: the estimate (None if withheld) or the state."""
    if core is not None:
        output = core.estimate_at(t, t)
        if output is None:
            return None
        estimate = output.estimate
        return StateEstimate(t, estimate.state, estimate.link_force_n, output.degraded_by)
    state = _noisy(true_state, config.noise, rng) if config.sensors == 'noisy' else true_state
    return StateEstimate(t, state)


def _feed_estimator(core: EstimatorSupervisor, suite: SensorSuite, plant: CartesianPlant,
                    source, platform_motion: PlatformMotion, command: Command, t_period: float,
                    gaps: Sequence[tuple[float, float]], plant_source) -> None:
    t_s = plant.t_s
    applied = source(t_s) if callable(source) else source
    # f_R' of the command's polynomial (exact for ideal actuators, the commanded rate
    # otherwise); the planar observer needs it (docs/conventions_and_model.md, section 5).
    thrust_rate = command.thrust_rate_n_s + command.thrust_accel_n_s2 * (t_s - t_period)
    core.on_platform(t_s, t_s, platform_motion.state(t_s))
    core.on_inputs(t_s, AppliedInputs(t_s, applied.thrust_n, thrust_rate,
                                      applied.winch_force_n, 0.0))
    # The sensors are polled in a gap too, so the seeded noise does not depend on the gaps.
    measurements = suite.poll(t_s, plant, plant_source)
    if any(start <= t_s < end for start, end in gaps):
        return
    for measurement in measurements:
        core.on_measurement(t_s, measurement)


def _record(rows: dict, t: float, state: TetherState, link_force: float, names,
            platform: PlatformState, output: SupervisorOutput) -> None:
    command = output.command
    measured = measured_outputs(names, state, platform.rotation_wc, link_force)
    rows['t'].append(t)
    rows['q'].append(state.q)
    rows['q_dot'].append(state.q_dot)
    rows['f_l'].append(link_force)
    rows['ref'].append(output.reference[0])
    rows['meas'].append(measured_values(names, measured))
    rows['thrust'].append(command.thrust_n)
    rows['rates'].append(command.body_rates_flu)
    rows['torque'].append(command.torque_flu_nm)
    rows['winch'].append(0.0 if command.winch_force_n is None else command.winch_force_n)
    rows['status'].append(command.status)
    rows['mode'].append(output.mode.value)


def _build_log(rows: dict, names, params: SystemParams, config: ClosedLoopConfig,
               failure: str) -> ClosedLoopLog:
    n_out = len(names)
    t = np.asarray(rows['t'], dtype=float)
    reference = np.asarray(rows['ref'], dtype=float).reshape(-1, n_out)
    measured = np.asarray(rows['meas'], dtype=float).reshape(-1, n_out)
    error = output_errors(names, reference, measured)
    thrust = np.asarray(rows['thrust'], dtype=float)
    link_force = np.asarray(rows['f_l'], dtype=float)
    timing = np.asarray(rows['timing'], dtype=float)
    law_steps = bool(np.any(np.isfinite(timing)))
    window = t >= config.settle_time_s
    low, high = params.vehicle.thrust_min_n, params.vehicle.thrust_max_n
    on_bound = ((thrust <= low + _BOUND_TOLERANCE * max(1.0, abs(low)))
                | (thrust >= high - _BOUND_TOLERANCE * high))
    late = error[window]
    metrics = ClosedLoopMetrics(
        settle_time_s=config.settle_time_s,
        rms_error={name: float(np.sqrt(np.mean(late[:, i] ** 2))) if late.size else math.nan
                   for i, name in enumerate(names)},
        max_error={name: float(np.max(np.abs(late[:, i]))) if late.size else math.nan
                   for i, name in enumerate(names)},
        link_force_min_n=float(link_force.min()) if link_force.size else math.nan,
        link_force_max_n=float(link_force.max()) if link_force.size else math.nan,
        thrust_saturation_fraction=float(on_bound.mean()) if thrust.size else 0.0,
        step_time_median_s=float(np.nanmedian(timing)) if law_steps else math.nan,
        step_time_p99_s=float(np.nanpercentile(timing, 99.0)) if law_steps else math.nan)
    return ClosedLoopLog(
        t=t, q=np.asarray(rows['q'], dtype=float).reshape(-1, 3),
        q_dot=np.asarray(rows['q_dot'], dtype=float).reshape(-1, 3), link_force_n=link_force,
        link_force_bounds_n=(params.link.force_min_n, params.link.force_max_n),
        output_names=tuple(names), reference=reference, measured=measured, error=error,
        thrust_n=thrust, body_rates_flu=np.asarray(rows['rates'], dtype=float).reshape(-1, 3),
        torque_flu_nm=np.asarray(rows['torque'], dtype=float).reshape(-1, 3),
        winch_force_n=np.asarray(rows['winch'], dtype=float),
        status=np.asarray(rows['status'], dtype=str),
        mode=np.asarray(rows['mode'], dtype=str), step_time_s=timing,
        completed=not failure, failure=failure, metrics=metrics)


def plot_closed_loop(log: ClosedLoopLog, path_png: str, title: str = '') -> None:
    """Outputs vs references, errors (log scale), link force with its bounds, thrust/rates."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    names = log.output_names
    figure, axes = plt.subplots(2, 2, figsize=(12, 8))
    ax = axes[0, 0]
    for i, name in enumerate(names):
        line, = ax.plot(log.t, log.measured[:, i], label=f'{name} [{OUTPUT_UNITS[name]}]')
        ax.plot(log.t, log.reference[:, i], '--', color=line.get_color(), linewidth=0.8)
    ax.set_title('outputs (solid) and references (dashed)')
    ax.legend(fontsize=7)
    ax = axes[0, 1]
    for i, name in enumerate(names):
        ax.semilogy(log.t, np.maximum(np.abs(log.error[:, i]), 1e-14), label=name)
    ax.set_title('|reference - measured|')
    ax.legend(fontsize=7)
    ax = axes[1, 0]
    ax.plot(log.t, log.link_force_n, label='f_L [N]')
    for bound, style in zip(log.link_force_bounds_n, (':', '-.')):
        ax.axhline(bound, color='k', linestyle=style, linewidth=0.8)
    ax.set_title('link force (positive = tension)')
    ax.legend(fontsize=7)
    ax = axes[1, 1]
    ax.plot(log.t, log.thrust_n, label='f_R [N]')
    twin = ax.twinx()
    for i, axis in enumerate('xyz'):
        twin.plot(log.t, log.body_rates_flu[:, i], linewidth=0.7, label=f'omega_{axis} [rad/s]')
    ax.set_title('thrust and body-rate command')
    ax.legend(loc='upper left', fontsize=7)
    twin.legend(loc='upper right', fontsize=7)
    for ax in axes.ravel():
        ax.set_xlabel('t [s]')
        ax.grid(True, alpha=0.3)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path_png, dpi=100)
    plt.close(figure)
