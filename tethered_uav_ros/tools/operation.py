"""In-process runner of the whole operation: take-off, a short tethered flight, landing.

One run flies :class:`~tethered_uav_ros.control.operation.OperationManager` on the reference
plant with contact (:mod:`tethered_uav_ros.sim.contact`), a compliant cable and the
platform's surface (a static slope or a rolling, pitching, heaving deck), with

- the sensors of ``sim/sensors.py`` (noise on by default) and the observers of Table 4.6 in
  the loop: the general observer (Sect. 4.7) in the air, the ground estimator
  (``estimation/ground.py``) on the feet; contact and lift-off are detected from the
  normal-force estimate (IMU, thrust, winch-side link force), never from the truth;
- the DFL of Table 4.4 (``y^a`` / ``y^b`` as the phase asks, torque model) at 250 Hz, or
  with ``robust_dfl`` the robust DFL of ``control/robust.py`` (integral action and the
  feed-forward of its disturbance observer's force and thrust-scale estimate): the gusts
  of the campaign (0.2-1 N) moved the plain law's vehicle up to 0.5 m sideways off the
  touchdown point over the deck;
- model errors: the plant's mass and thrust differ from the controller's by
  ``mass_error`` and ``thrust_error`` (relative);
- optional wind: a mean force and Gauss-Markov gusts on the vehicle.

:func:`run_free_flying_landing` flies the comparison: the same vehicle without a link (the
cable slack) landing with an SE(3) position controller (Lee et al.'s geometric law), level,
descending at the same constant rate until the same contact detection.

Both return an :class:`OperationResult` (log and :class:`LandingMetrics`);
:func:`plot_operation` draws it with the phases marked. Command line::

    python -m tethered_uav_ros.tools.operation --surface slope --slope-deg 50 --out DIR
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from tethered_uav_ros.control.operation import (GROUND_PHASES, ContactForceEstimator,
                                                OperationCommand, OperationConfig,
                                                OperationInputs, OperationManager, Phase)
from tethered_uav_ros.control.robust import RobustDflConfig, make_dfl_controller
from tethered_uav_ros.core.errors import SingularityError
from tethered_uav_ros.core.flatness import FlatOutputs
from tethered_uav_ros.core.frames import E3, rot_y, rotation_from_thrust_axis_and_yaw, vee
from tethered_uav_ros.core.model import Inputs, TetherState
from tethered_uav_ros.core.params import (LinkParams, SystemParams, config_path,
                                          load_system_params)
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import NON_EMPTY, check_fields, param, vector
from tethered_uav_ros.core.trajectories import SetpointSchedule
from tethered_uav_ros.estimation.attitude import so3_exp
from tethered_uav_ros.estimation.ground import GroundEstimator
from tethered_uav_ros.estimation.hgo import GeneralObserver, GeneralObserverConfig
from tethered_uav_ros.sim.actuators import trusted_inputs
from tethered_uav_ros.sim.contact import ContactParams, ContactPhase, resting_pose
from tethered_uav_ros.sim.plant import (CartesianPlant, PlantConfig, PlantState,
                                        plant_state_from_tether_state)
from tethered_uav_ros.sim.platform_motion import ShipPlatform, StaticPlatform
from tethered_uav_ros.sim.sensors import (GimbalEncoderModel, GimbalMeasurement, ImuModel,
                                          ImuMeasurement, LinkLengthMeasurement, SensorSuite,
                                          WinchEncoderModel)

SURFACES = ('slope', 'deck')
NOISE_FREE_IMU = dict(accel_noise_density_m_s2_rt_hz=0.0, gyro_noise_density_rad_s_rt_hz=0.0,
                      accel_bias_random_walk_m_s3_rt_hz=0.0,
                      gyro_bias_random_walk_rad_s2_rt_hz=0.0, mag_noise_density_t_rt_hz=0.0)
#: Success criteria of a landing (issue targets): no tip-over, slide, touchdown speed.
MAX_SLIDE_M = 0.05
MAX_TOUCHDOWN_SPEED_M_S = 0.3
#: A tilt from the surface normal beyond this after touchdown is a tip-over [rad].
TIP_OVER_RAD = math.radians(30.0)
PLANT_DT_S = 2e-3
CONTROL_PERIOD_S = 4e-3


@dataclass(frozen=True)
class OperationScenario:
    """One run's surface, errors, disturbances and options.

    Attributes:
        surface: ``slope`` (static, tilted by ``slope_deg`` about ``y_C``, ``x_C`` downhill)
            or ``deck`` (the ship deck below).
        slope_deg: the slope [deg].
        roll_amplitude_deg, pitch_amplitude_deg, heave_amplitude_m: the deck's motion.
        roll_frequency_rad_s, pitch_frequency_rad_s, heave_frequency_rad_s: its frequencies.
        roll_phase_rad, pitch_phase_rad, heave_phase_rad: its phases at ``t = 0``.
        mass_error, thrust_error: the plant's mass and thrust relative to the controller's
            model (``0.05`` = 5 % more).
        noise: sensor noise (the default IMU, 14-bit gimbal, 0.1 mm winch) or noise-free IMU.
        wind_n: mean wind force on the vehicle [N] in ``F_W``.
        gust_std_n, gust_time_constant_s: Gauss-Markov gusts (per horizontal axis, 0.3 of it
            vertically) [N], [s].
        friction: Coulomb ``mu`` of the feet on the surface.
        land_only: start in the air at the flight point (FLIGHT) instead of on the surface.
        robust_dfl: the tracking phases fly the robust DFL (``control/robust.py``, its
            defaults) instead of the plain one.
        flight_time_s: time in FLIGHT before the landing [s].
        seed: the sensors' and the gusts' generator.
        config: the system configuration (``config/`` name).
    """

    surface: str = param('slope', description='slope (static, tilted) or deck (ship)',
                         unit='choice', choices=SURFACES)
    slope_deg: float = param(50.0, description='slope angle about y_C', unit='deg', min=0.0,
                             below=80.0)
    roll_amplitude_deg: float = param(10.0, description='deck roll amplitude', unit='deg',
                                      min=0.0, max=45.0)
    pitch_amplitude_deg: float = param(5.0, description='deck pitch amplitude', unit='deg',
                                       min=0.0, max=45.0)
    heave_amplitude_m: float = param(0.3, description='deck heave amplitude', unit='m',
                                     min=0.0, max=5.0)
    roll_frequency_rad_s: float = param(0.6, description='deck roll frequency', unit='rad/s',
                                        min=0.0, max=20.0)
    pitch_frequency_rad_s: float = param(0.5, description='deck pitch frequency',
                                         unit='rad/s', min=0.0, max=20.0)
    heave_frequency_rad_s: float = param(0.8, description='deck heave frequency',
                                         unit='rad/s', min=0.0, max=20.0)
    roll_phase_rad: float = param(0.0, description='deck roll phase at t = 0', unit='rad',
                                  min=-10.0, max=10.0)
    pitch_phase_rad: float = param(0.0, description='deck pitch phase at t = 0', unit='rad',
                                   min=-10.0, max=10.0)
    heave_phase_rad: float = param(0.0, description='deck heave phase at t = 0', unit='rad',
                                   min=-10.0, max=10.0)
    mass_error: float = param(0.0, description="plant mass relative to the model's, minus 1",
                              unit='1', above=-0.5, below=0.5)
    thrust_error: float = param(0.0, description="plant thrust relative to the model's, minus "
                                '1', unit='1', above=-0.5, below=0.5)
    noise: bool = param(True, description='sensor noise on', unit='bool')
    wind_n: tuple = param((0.0, 0.0, 0.0), description='mean wind force in F_W', unit='N',
                          rules=(vector(3),))
    gust_std_n: float = param(0.0, description='Gauss-Markov gust standard deviation per '
                              'horizontal axis', unit='N', min=0.0, max=100.0)
    gust_time_constant_s: float = param(1.0, description='gust correlation time', unit='s',
                                        above=0.0, max=100.0)
    friction: float = param(0.6, description='Coulomb mu of the feet on the surface',
                            unit='1', min=0.0, max=10.0)
    land_only: bool = param(False, description='start in the air at the flight point',
                            unit='bool')
    robust_dfl: bool = param(False, description='fly the robust DFL (integral action, '
                             'disturbance feed-forward) in the tracking phases', unit='bool')
    flight_time_s: float = param(4.0, description='time in FLIGHT before the landing',
                                 unit='s', min=0.0, max=600.0)
    seed: int = param(0, description='seed of the sensors and the gusts', unit='1', min=0,
                      max=2 ** 63 - 1)
    config: str = param('cable', description='system configuration (config/ name)',
                        unit='name', rules=(NON_EMPTY,))

    def __post_init__(self) -> None:
        object.__setattr__(self, 'wind_n', tuple(self.wind_n))
        check_fields(self)
        object.__setattr__(self, 'wind_n', tuple(float(v) for v in self.wind_n))

    def platform(self):
        """The platform motion of the surface."""
        if self.surface == 'slope':
            return StaticPlatform(rotation_wc=rot_y(math.radians(self.slope_deg)))
        # The winch and gimbal mounted with x_C athwartships: the roll (the larger motion)
        # lies in the link's vertical plane and theta_A can follow it; the pitch is met by
        # timing (docs/operation.md).
        return ShipPlatform(
            heave_amplitude_m=self.heave_amplitude_m,
            heave_frequency_rad_s=self.heave_frequency_rad_s,
            heave_phase_rad=self.heave_phase_rad,
            roll_amplitude_rad=math.radians(self.roll_amplitude_deg),
            roll_frequency_rad_s=self.roll_frequency_rad_s, roll_phase_rad=self.roll_phase_rad,
            pitch_amplitude_rad=math.radians(self.pitch_amplitude_deg),
            pitch_frequency_rad_s=self.pitch_frequency_rad_s,
            pitch_phase_rad=self.pitch_phase_rad, mount_yaw_rad=0.5 * math.pi)

    @property
    def nominal_slope_rad(self) -> float:
        """The surface's mean tilt [rad]."""
        return math.radians(self.slope_deg) if self.surface == 'slope' else 0.0


@dataclass(frozen=True, eq=False)
class LandingMetrics:
    """What a run achieved (true values, measured on the plant).

    Attributes:
        landed: ``may_disarm`` was given.
        touchdown_s: first contact of a foot during the landing [s] (NaN: none).
        touchdown_normal_speed_m_s: the centre of mass's speed towards the surface at it.
        touchdown_tilt_deg: angle between the thrust axis and the surface normal at it.
        slide_m: largest in-plane displacement relative to the surface after touchdown.
        tipped_over: the tilt from the normal exceeded 30 deg after touchdown.
        min_link_force_n: smallest true link force from the end of TENSION_UP (or the start
            of a land-only run) to the disarm [N]; NaN for the free-flying vehicle.
        take_off_slide_m: in-plane displacement on the surface before lift-off [m] (NaN if
            the run started in the air).
        thrust_gain: the lift-off's measured thrust gain (``OperationCommand.thrust_gain``;
            NaN without a lift-off); the true one is ``(1 + mass_error) / (1 + thrust_error)``.
        success: landed, no tip-over, slide <= 5 cm, touchdown <= 0.3 m/s.
        failure: why the phase machine aborted, or a plant fault ('' if none).
    """

    landed: bool
    touchdown_s: float
    touchdown_normal_speed_m_s: float
    touchdown_tilt_deg: float
    slide_m: float
    tipped_over: bool
    min_link_force_n: float
    take_off_slide_m: float
    success: bool
    failure: str
    thrust_gain: float = math.nan


@dataclass(frozen=True, eq=False)
class OperationResult:
    """A run's log (one row per control period) and metrics.

    Log columns: ``t`` [s], ``phase`` (str), ``height_m`` (centre of mass above the surface),
    ``position_c`` (N, 3) in ``F_C``, ``tilt_deg`` (thrust axis to the surface normal),
    ``normal_speed_m_s`` (towards the surface, relative to it), ``link_force_n`` (true),
    ``contact_normal_n`` (true), ``normal_estimate_n`` (``N^``), ``thrust_n``,
    ``winch_force_n`` (commands), ``contact_phase`` (str).
    """

    scenario: OperationScenario
    tethered: bool
    log: dict
    metrics: LandingMetrics
    phases: tuple
    reports: dict = field(default_factory=dict)


class _Gusts:
    """Mean wind plus first-order Gauss-Markov gusts (the force on the vehicle) [N]."""

    def __init__(self, scenario: OperationScenario, rng: np.random.Generator) -> None:
        self.mean = np.asarray(scenario.wind_n, dtype=float)
        self.std = np.array([1.0, 1.0, 0.3]) * scenario.gust_std_n
        self.tau = scenario.gust_time_constant_s
        self.rng = rng
        self.state = self.std * rng.standard_normal(3)

    def step(self, dt: float) -> np.ndarray:
        decay = math.exp(-dt / self.tau)
        self.state = (decay * self.state
                      + self.std * math.sqrt(1.0 - decay ** 2) * self.rng.standard_normal(3))
        return self.mean + self.state


def _params(scenario: OperationScenario) -> tuple[SystemParams, SystemParams]:
    """``(model, plant)``: the controller's parameters and the true ones (mass error)."""
    model = load_system_params(config_path(scenario.config))
    vehicle = replace(model.vehicle, mass_kg=model.vehicle.mass_kg * (1.0 + scenario.mass_error))
    return model, replace(model, vehicle=vehicle)


def _mount_yaw(scenario: OperationScenario) -> float:
    return 0.5 * math.pi if scenario.surface == 'deck' else 0.0


def _flight_schedule(config: OperationConfig, t0: float, duration: float) -> SetpointSchedule:
    """The short tethered flight: a tension step and a sideways move, back to the point."""
    names = ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw')
    l0, phi0, delta0 = config.flight_q
    start = [l0, phi0, delta0, config.flight_link_force_n, config.yaw_rad]
    half = 0.5 * duration
    out = [l0 + 0.2, phi0, delta0 + 0.15, config.flight_link_force_n + 2.0, config.yaw_rad]
    return SetpointSchedule(names, start, [(t0, out, half), (t0 + half, start, half)])


def _flat_from_schedule(schedule: SetpointSchedule, t: float) -> FlatOutputs:
    jets = schedule.evaluate(t, 4)
    q = jets[:, 0:3]
    return FlatOutputs(q=q, force=jets[:3, 3], yaw=jets[:3, 4])


def operation_config(scenario: OperationScenario) -> OperationConfig:
    """The phase machine's settings for the scenario's surface."""
    if scenario.surface == 'slope':
        # 1 m downhill of the anchor; the flight point 40 deg above the slope (10 deg below
        # the anchor's horizontal at 50 deg).
        return OperationConfig(touchdown_xy_c_m=(1.0, 0.0), flight_q=(1.8, 0.7, 0.0))
    # The deck: a smaller tension margin (0.5 N) widens the roll window in which the
    # surface-aligned thrust keeps the cable above its minimum (docs/operation.md). The
    # vehicle stands with its x axis along x_C: its world yaw is the mount's (pi/2).
    return OperationConfig(touchdown_xy_c_m=(1.0, 0.0), flight_q=(2.0, 0.9, 0.0),
                           tension_margin_n=0.5, yaw_rad=0.5 * math.pi)


class _Sensors:
    """The encoders' latest values and rates (for the "still" test of LANDED)."""

    def __init__(self) -> None:
        self.q = None
        self.rates = np.zeros(3)
        self._t = None
        self.specific_force = np.array([0.0, 0.0, 9.80665])

    def gimbal(self, meas: GimbalMeasurement) -> None:
        self._update(meas.t_s, 1, np.array([meas.elevation_rad, meas.azimuth_rad]))

    def length(self, meas: LinkLengthMeasurement) -> None:
        self._update(meas.t_s, 0, np.array([meas.length_m]))

    def _update(self, t_s: float, first: int, values: np.ndarray) -> None:
        if self.q is None:
            self.q = np.zeros(3)
            self._t = np.full(3, math.nan)
        for k, value in enumerate(values):
            index = first + k
            if math.isfinite(self._t[index]) and t_s > self._t[index]:
                raw = (value - self.q[index]) / (t_s - self._t[index])
                # low-pass over ~0.1 s: the quantisation steps of the encoders are rate spikes
                self.rates[index] += 0.1 * (raw - self.rates[index])
            self.q[index], self._t[index] = value, t_s


def _truth_row(plant: CartesianPlant, platform: PlatformState, command: OperationCommand | None,
               applied: Inputs, estimate_n: float, phase: str) -> dict:
    state = plant.state
    normal = platform.rotation_wc @ E3
    r_w = state.position_w - platform.position_w
    omega_w = platform.rotation_wc @ platform.angular_velocity_c
    surface_velocity = platform.velocity_w + np.cross(omega_w, r_w)
    contact = plant.contact_state()
    tilt = math.degrees(math.acos(max(-1.0, min(1.0, float(state.rotation_wr[:, 2] @ normal)))))
    return dict(t=plant.t_s, phase=phase, height_m=float(normal @ r_w),
                position_c=platform.rotation_wc.T @ r_w, tilt_deg=tilt,
                normal_speed_m_s=-float(normal @ (state.velocity_w - surface_velocity)),
                link_force_n=plant.link_force(applied),
                contact_normal_n=contact.normal_force_n, normal_estimate_n=estimate_n,
                thrust_n=applied.thrust_n, winch_force_n=applied.winch_force_n,
                contact_phase=contact.phase.value)


def _metrics(rows: list, landing_start_s: float, tension_from_s: float | None,
             landed: bool, failure: str, lift_off_s: float | None,
             tethered: bool) -> LandingMetrics:
    t = np.array([r['t'] for r in rows])
    airborne = np.array([r['contact_phase'] == ContactPhase.AIRBORNE.value for r in rows])
    after = (t >= landing_start_s) & ~airborne
    nan = math.nan
    if not np.any(after):
        touchdown, speed, tilt, slide, tipped = nan, nan, nan, nan, False
    else:
        k = int(np.flatnonzero(after)[0])
        touchdown = float(t[k])
        # The impact speed: the largest approach speed over the last 40 ms before contact
        # and the contact period itself.
        window = slice(max(0, k - 10), k + 1)
        speed = max(r['normal_speed_m_s'] for r in rows[window])
        tilt = rows[k]['tilt_deg']
        origin = rows[k]['position_c'][:2]
        slide = max(float(np.linalg.norm(r['position_c'][:2] - origin)) for r in rows[k:])
        tipped = max(r['tilt_deg'] for r in rows[k:]) > math.degrees(TIP_OVER_RAD)
    link_min = nan
    if tethered and tension_from_s is not None:
        end = t[-1]
        forces = [r['link_force_n'] for r in rows if tension_from_s <= r['t'] <= end]
        link_min = float(min(forces)) if forces else nan
    take_off_slide = nan
    if lift_off_s is not None:
        ground = [r for r in rows if r['t'] <= lift_off_s]
        if ground:
            origin = ground[0]['position_c'][:2]
            take_off_slide = max(float(np.linalg.norm(r['position_c'][:2] - origin))
                                 for r in ground)
    success = bool(landed and not failure and not tipped and math.isfinite(slide)
                   and slide <= MAX_SLIDE_M and speed <= MAX_TOUCHDOWN_SPEED_M_S)
    return LandingMetrics(landed=landed, touchdown_s=touchdown,
                          touchdown_normal_speed_m_s=float(speed), touchdown_tilt_deg=float(tilt),
                          slide_m=float(slide), tipped_over=bool(tipped),
                          min_link_force_n=link_min, take_off_slide_m=take_off_slide,
                          success=success, failure=failure)


def _rate_torque(inertia: np.ndarray, rates_cmd: np.ndarray, omega: np.ndarray) -> np.ndarray:
    # A first-order rate loop (20 1/s) on the body, as the DFL's hold uses.
    return inertia @ (20.0 * (rates_cmd - omega)) + np.cross(omega, inertia @ omega)


def _sensor_suite(scenario: OperationScenario, rng: np.random.Generator) -> SensorSuite:
    imu = ImuModel() if scenario.noise else ImuModel(**NOISE_FREE_IMU)
    return SensorSuite((imu, WinchEncoderModel(), GimbalEncoderModel()), rng)


def run_operation(scenario: OperationScenario, max_time_s: float = 90.0,
                  progress: Callable[[float], None] | None = None) -> OperationResult:
    """The tethered operation of the module docstring (take-off, flight, landing)."""
    model, truth_params = _params(scenario)
    platform_motion = scenario.platform()
    config = operation_config(scenario)
    contact = ContactParams(friction_coefficient=scenario.friction)
    rng_sensors, rng_gusts, rng_init = (np.random.default_rng(s) for s in
                                        np.random.SeedSequence(scenario.seed).spawn(3))
    manager = OperationManager(model, config, scenario.nominal_slope_rad,
                               moving_deck=scenario.surface == 'deck')
    platform0 = platform_motion.state(0.0)
    stiffness = truth_params.link.stiffness_n_m
    if scenario.land_only:
        flat = FlatOutputs(q=np.vstack((config.flight_q, np.zeros((4, 3)))),
                           force=np.array([config.flight_link_force_n, 0.0, 0.0]),
                           yaw=np.array([config.yaw_rad, 0.0, 0.0]))
        nominal = manager.map_a.evaluate(flat, platform0)
        start = plant_state_from_tether_state(platform0, 0.0, nominal.state)
        initial = replace(start, link_length_m=start.link_length_m
                          - config.flight_link_force_n / stiffness)
        manager.phase = Phase.FLIGHT
        manager.phase_log.append((0.0, Phase.FLIGHT.value))
        thrust0 = nominal.inputs.thrust_n
        winch0 = nominal.inputs.winch_force_n
    else:
        position, velocity, rotation, omega = resting_pose(
            truth_params, contact, platform0, config.touchdown_xy_c_m,
            config.yaw_rad - _mount_yaw(scenario))
        # Parked: the winch holds the hold tension (friction alone cannot hold the vehicle
        # on a slope steeper than atan(mu)), the cable stretched by it.
        winch0 = -manager.hold_tension_n
        length = (float(np.linalg.norm(position - platform0.position_w))
                  + winch0 / stiffness)
        initial = PlantState(0.0, position, velocity, rotation, omega, length, 0.0)
        thrust0 = model.vehicle.thrust_min_n
    plant = CartesianPlant(truth_params, platform_motion,
                           PlantConfig(dt_s=PLANT_DT_S, link_model='compliant'), initial, contact)
    tether0 = plant.tether_state()
    # The estimators start from the truth with a realistic error (3 deg attitude).
    error = so3_exp(rng_init.normal(size=3) * math.radians(3.0) / math.sqrt(3.0))
    prior = TetherState(q=tether0.q, q_dot=tether0.q_dot,
                        rotation_wr=tether0.rotation_wr @ error, omega_r=tether0.omega_r)
    ground = GroundEstimator(model)
    ground.initialize(prior)
    observer = GeneralObserver(model, GeneralObserverConfig())
    airborne_estimator = scenario.land_only
    if airborne_estimator:
        observer.initialize(0.0, prior)
    suite = _sensor_suite(scenario, rng_sensors)
    sensors = _Sensors()
    gusts = _Gusts(scenario, rng_gusts)
    robust = RobustDflConfig(enabled=scenario.robust_dfl)
    controllers = {output: make_dfl_controller(model, output, rotation_model='torque',
                                               config=robust) for output in ('a', 'b')}
    inertia = model.vehicle.inertia
    thrust_scale = 1.0 + scenario.thrust_error
    thrust_cmd, winch_cmd, thrust_rate = thrust0, winch0, 0.0
    rows, failure = [], ''
    landing_start = math.inf
    tension_from = 0.0 if scenario.land_only else None
    flight_started = None
    steps = int(round(max_time_s / CONTROL_PERIOD_S))
    substeps = int(round(CONTROL_PERIOD_S / PLANT_DT_S))
    next_progress = 5.0
    if not scenario.land_only:
        manager.take_off()
    for k in range(steps):
        t = k * CONTROL_PERIOD_S
        platform = platform_motion.state(t)
        ground.set_platform(platform)
        observer.set_platform(platform, t)
        estimate = observer.estimate(t).state if airborne_estimator else ground.estimate(t)
        inputs = OperationInputs(t_s=t, estimate=estimate, platform=platform,
                                 specific_force_flu=sensors.specific_force,
                                 thrust_n=thrust_cmd, winch_force_n=winch_cmd,
                                 encoder_rates=sensors.rates.copy(),
                                 encoder_q=None if sensors.q is None else sensors.q.copy())
        before = manager.phase
        command = manager.update(inputs)
        phase = manager.phase
        # Estimator hand-over at lift-off and at touchdown.
        if before in GROUND_PHASES and phase not in GROUND_PHASES:
            observer.initialize(t, estimate, attitude_trusted=True)
            airborne_estimator = True
            estimate = observer.estimate(t).state
        elif before not in GROUND_PHASES and phase in GROUND_PHASES:
            ground.initialize(estimate)
            airborne_estimator = False
        if phase == Phase.THRUST_RAMP and tension_from is None:
            tension_from = t
        if phase == Phase.FLIGHT and flight_started is None:
            flight_started = t
            manager.set_flight_reference(
                lambda s, sched=_flight_schedule(config, t, scenario.flight_time_s):
                _flat_from_schedule(sched, s))
        if (phase == Phase.FLIGHT and flight_started is not None
                and t >= flight_started + scenario.flight_time_s):
            manager.land()
        if phase == Phase.APPROACH and not math.isfinite(landing_start):
            landing_start = t
        if command.output is not None:
            controller = controllers[command.output]
            if command.engage:
                controller.engage(t, estimate, platform, link_force_estimate=-winch_cmd,
                                  thrust_n=thrust_cmd)
            dfl = controller.update(t, estimate, platform, command.reference, CONTROL_PERIOD_S)
            thrust_cmd, thrust_rate = dfl.thrust_n, dfl.thrust_rate_n_s
            winch_cmd = dfl.winch_force_n

            def source(s, dfl=dfl, gain=command.thrust_gain * thrust_scale):
                elapsed = s - t
                return trusted_inputs(dfl.thrust_at(elapsed) * gain, dfl.torque_flu_nm,
                                      dfl.winch_force_at(elapsed))
        else:
            direct = command.direct
            thrust_cmd, thrust_rate, winch_cmd = direct.thrust_n, 0.0, direct.winch_force_n
            torque = _rate_torque(inertia, direct.body_rates_flu, estimate.omega_r)
            held = Inputs(direct.thrust_n * thrust_scale, torque, direct.winch_force_n)

            def source(s, held=held):
                return held
        plant.set_external_force(gusts.step(CONTROL_PERIOD_S))
        applied0 = source(t)
        if k % 5 == 0:
            rows.append(_truth_row(plant, platform, command, applied0, command.normal_force_n,
                                   phase.value))
        try:
            for j in range(substeps):
                plant.step(source)
                t_now = plant.t_s
                observer_inputs = (thrust_cmd + thrust_rate * (t_now - t), winch_cmd)
                if airborne_estimator:
                    observer.set_inputs(t_now, observer_inputs[0], thrust_rate, winch_cmd)
                for meas in suite.poll(t_now, plant, source):
                    # Only the estimator in use is fed (the other is initialised from it at
                    # the hand-over).
                    active = observer if airborne_estimator else ground
                    if isinstance(meas, ImuMeasurement):
                        sensors.specific_force = meas.specific_force_flu
                        active.update_imu(meas)
                    elif isinstance(meas, GimbalMeasurement):
                        sensors.gimbal(meas)
                        active.update_gimbal(meas)
                    else:
                        sensors.length(meas)
                        active.update_link_length(meas)
        except (SingularityError, FloatingPointError, ValueError) as exc:
            # A crash the integrator cannot follow (the state left its valid set).
            failure = f'plant: {type(exc).__name__}: {str(exc)[:120]}'
            break
        if command.may_disarm or phase == Phase.ABORT_HOLD:
            rows.append(_truth_row(plant, platform_motion.state(plant.t_s), command,
                                   applied0, command.normal_force_n, phase.value))
            break
        if progress is not None and t >= next_progress:
            progress(t)
            next_progress += 5.0
    landed = bool(rows) and manager.phase == Phase.LANDED and command.may_disarm
    failure = failure or manager.failure or ('' if landed else
                                             f'not landed within {max_time_s:.0f} s '
                                             f'(phase {manager.phase.value})')
    metrics = _metrics(rows, landing_start, tension_from, landed, failure, manager.lift_off_s,
                       True)
    if manager.lift_off_s is not None:
        metrics = replace(metrics, thrust_gain=float(manager.thrust_gain))
    reports = {name: duration for name, (duration, _) in manager.reports.items()}
    return OperationResult(scenario, True, _columns(rows), metrics,
                           tuple(manager.phase_log), reports)


def _columns(rows: list) -> dict:
    if not rows:
        return {}
    return {key: np.array([r[key] for r in rows]) for key in rows[0]}


# --- the free-flying comparison ---------------------------------------------------------------


class Se3PositionController:
    """Geometric SE(3) position control (Lee, Leok, McClamroch 2010) with a rate output.

    ``F = m (a_d + g e3) - k_x e_x - k_v e_v``, ``f_R = F . z_R``, ``z_d = F / |F|``, ``R_d``
    from ``z_d`` and the yaw, ``e_R = vee(R_d^T R - R^T R_d) / 2``, body rates
    ``omega = -k_R e_R`` (a rate-level vehicle), torque by a first-order rate loop.
    """

    def __init__(self, mass_kg: float, gravity: float, k_x: float = 6.0, k_v: float = 4.5,
                 k_r: float = 8.0) -> None:
        self.mass, self.gravity = mass_kg, gravity
        self.k_x, self.k_v, self.k_r = k_x, k_v, k_r

    def update(self, position_w, velocity_w, rotation_wr, target_w, target_velocity_w,
               target_acceleration_w, yaw_rad: float) -> tuple[float, np.ndarray]:
        """``(thrust [N], body rates FLU [rad/s])``."""
        force = (self.mass * (np.asarray(target_acceleration_w) + self.gravity * E3)
                 - self.k_x * self.mass * (position_w - target_w)
                 - self.k_v * self.mass * (velocity_w - target_velocity_w))
        thrust = float(force @ rotation_wr[:, 2])
        desired = rotation_from_thrust_axis_and_yaw(force / np.linalg.norm(force), yaw_rad)
        e_r = 0.5 * vee(desired.T @ rotation_wr - rotation_wr.T @ desired)
        return max(thrust, 0.0), -self.k_r * e_r


def run_free_flying_landing(scenario: OperationScenario, max_time_s: float = 60.0
                            ) -> OperationResult:
    """The same vehicle without the link, landing level with the SE(3) controller.

    It starts hovering 0.5 m above the touchdown point (in ``F_C``), follows that point
    (the deck's motion as the feed-forward), descends along the world vertical at the
    tethered landing's rate until the normal-force estimate (IMU and thrust; no link)
    detects contact, then ramps the thrust to idle. The state it flies on is the true
    state with the noise of a good position estimate (1 cm, 2 cm/s, 0.2 deg).
    """
    model, truth_params = _params(scenario)
    slack = replace(truth_params, link=LinkParams('cable', force_min_n=0.5, force_max_n=50.0,
                                                  length_max_m=20.0))
    platform_motion = scenario.platform()
    config = operation_config(scenario)
    contact = ContactParams(friction_coefficient=scenario.friction)
    rng_sensors, rng_gusts, _ = (np.random.default_rng(s) for s in
                                 np.random.SeedSequence(scenario.seed).spawn(3))
    platform0 = platform_motion.state(0.0)
    point_c = np.array([*config.touchdown_xy_c_m, config.standing_height_m])
    hover_c = point_c + np.array([0.0, 0.0, 0.5])
    position = platform0.position_w + platform0.rotation_wc @ hover_c
    initial = PlantState(0.0, position, platform0.velocity_w
                         + np.cross(platform0.rotation_wc @ platform0.angular_velocity_c,
                                    platform0.rotation_wc @ hover_c),
                         rotation_from_thrust_axis_and_yaw(E3, config.yaw_rad), np.zeros(3),
                         15.0, 0.0)
    plant = CartesianPlant(slack, platform_motion,
                           PlantConfig(dt_s=PLANT_DT_S, link_model='compliant'), initial, contact)
    controller = Se3PositionController(model.vehicle.mass_kg, model.gravity_m_s2)
    estimator = ContactForceEstimator(model.vehicle.mass_kg)
    imu = ImuModel() if scenario.noise else ImuModel(**NOISE_FREE_IMU)
    suite = SensorSuite((imu,), rng_sensors)
    gusts = _Gusts(scenario, rng_gusts)
    inertia = model.vehicle.inertia
    thrust_scale = 1.0 + scenario.thrust_error
    noise = np.random.default_rng(scenario.seed + 7919)
    specific_force = np.array([0.0, 0.0, model.gravity_m_s2])
    hover_time, rate = 3.0, config.descent_rate_m_s
    phase, touchdown_cmd, since, ramp_start = 'hover', None, None, (0.0, 0.0)
    rows, landed, landed_since = [], False, None
    thrust_cmd = model.vehicle.mass_kg * model.gravity_m_s2
    steps = int(round(max_time_s / CONTROL_PERIOD_S))
    for k in range(steps):
        t = k * CONTROL_PERIOD_S
        platform = platform_motion.state(t)
        state = plant.state
        attitude = state.rotation_wr @ so3_exp(noise.normal(size=3) * math.radians(0.2))
        measured_p = state.position_w + 0.01 * noise.normal(size=3)
        measured_v = state.velocity_w + 0.02 * noise.normal(size=3)
        omega = state.omega_r + 0.005 * noise.normal(size=3)
        n_hat = estimator.update(t, attitude, specific_force, thrust_cmd, 0.0, E3,
                                 platform.rotation_wc @ E3)
        drop = 0.0 if phase == 'hover' else rate * max(0.0, t - hover_time)
        omega_w = platform.rotation_wc @ platform.angular_velocity_c
        target_c = hover_c
        target = platform.position_w + platform.rotation_wc @ target_c - drop * E3
        r_w = target - platform.position_w
        target_v = platform.velocity_w + np.cross(omega_w, r_w) - (0.0 if phase == 'hover'
                                                                   else rate) * E3
        target_a = (platform.acceleration_w + np.cross(omega_w, np.cross(omega_w, r_w)))
        if phase == 'hover' and t >= hover_time:
            phase = 'descent'
        if phase == 'descent':
            if n_hat > config.contact_normal_n:
                since = t if since is None else since
                if t - since >= config.detection_time_s:
                    phase, touchdown_cmd, ramp_start = 'ramp_down', t, (thrust_cmd, 0.0)
            else:
                since = None
        if phase in ('hover', 'descent'):
            thrust_cmd, rates = controller.update(measured_p, measured_v, attitude, target,
                                                  target_v, target_a, config.yaw_rad)
        else:
            share = min(1.0, (t - touchdown_cmd) / config.ramp_down_time_s)
            thrust_cmd = ramp_start[0] + share * (model.vehicle.thrust_min_n - ramp_start[0])
            rates = attitude.T @ omega_w
            if share >= 1.0:
                landed_since = t if landed_since is None else landed_since
                if t - landed_since >= config.landed_time_s:
                    landed = True
        torque = _rate_torque(inertia, rates, omega)
        held = Inputs(thrust_cmd * thrust_scale, torque, 0.0)
        plant.set_external_force(gusts.step(CONTROL_PERIOD_S))
        if k % 5 == 0:
            rows.append(_truth_row(plant, platform, None, held, n_hat, phase))
        try:
            for _ in range(int(round(CONTROL_PERIOD_S / PLANT_DT_S))):
                plant.step(held)
                for meas in suite.poll(plant.t_s, plant, held):
                    specific_force = meas.specific_force_flu
        except (SingularityError, FloatingPointError, ValueError) as exc:
            return OperationResult(scenario, False, _columns(rows), _metrics(
                rows, hover_time, None, False, f'plant: {exc}', None, False), ())
        if landed:
            break
    failure = '' if landed else f'not landed within {max_time_s:.0f} s'
    metrics = _metrics(rows, hover_time, None, landed, failure, None, False)
    return OperationResult(scenario, False, _columns(rows), metrics,
                           ((0.0, 'hover'), (hover_time, 'descent')))


# --- report -------------------------------------------------------------------------------------

_PHASE_COLOURS = {'tension_up': '#fde0c5', 'thrust_ramp': '#facba6', 'climb': '#c7e9c0',
                  'flight': '#e5f5e0', 'approach': '#c6dbef', 'wait_window': '#dadaeb',
                  'descent': '#9ecae1', 'ramp_down': '#fcbba1', 'landed': '#fee0d2',
                  'hover': '#e5f5e0', 'abort_hold': '#fb6a4a'}


def plot_operation(result: OperationResult, path_png: str, title: str = '') -> None:
    """Height, tilt error, normal speed, contact and link forces over time, phases shaded."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    log = result.log
    t = log['t']
    figure, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    phases = list(result.phases) + [(float(t[-1]), 'end')]
    for ax in axes:
        for (start, name), (end, _) in zip(phases[:-1], phases[1:]):
            ax.axvspan(start, end, color=_PHASE_COLOURS.get(name, '#f0f0f0'), alpha=0.6,
                       linewidth=0)
        ax.grid(True, alpha=0.3)
    for start, name in result.phases:
        axes[0].text(start, 1.0, name, transform=axes[0].get_xaxis_transform(), rotation=90,
                     va='top', fontsize=7)
    axes[0].plot(t, log['height_m'], label='centre of mass above the surface [m]')
    axes[0].legend(fontsize=8, loc='upper right')
    axes[1].plot(t, log['tilt_deg'], label='thrust axis to surface normal [deg]')
    axes[1].plot(t, 10.0 * log['normal_speed_m_s'], label='10 x speed towards surface [m/s]')
    axes[1].legend(fontsize=8, loc='upper right')
    axes[2].plot(t, log['contact_normal_n'], label='contact normal force, true [N]')
    axes[2].plot(t, log['normal_estimate_n'], '--', label='normal force estimate N^ [N]')
    axes[2].legend(fontsize=8, loc='upper right')
    if result.tethered:
        axes[3].plot(t, log['link_force_n'], label='link force, true [N]')
    axes[3].plot(t, log['thrust_n'], label='thrust command [N]')
    axes[3].legend(fontsize=8, loc='upper right')
    axes[3].set_xlabel('t [s]')
    m = result.metrics
    figure.suptitle((title + '\n' if title else '')
                    + f'touchdown {m.touchdown_normal_speed_m_s:.2f} m/s, tilt '
                    f'{m.touchdown_tilt_deg:.1f} deg, slide {100 * m.slide_m:.1f} cm, '
                    f'link >= {m.min_link_force_n:.1f} N, success {m.success}', fontsize=10)
    figure.tight_layout()
    figure.savefig(path_png, dpi=90)
    plt.close(figure)


def main(argv: list[str] | None = None) -> None:
    """Console entry: one run, its summary (JSON) and plot."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--surface', choices=SURFACES, default='slope')
    parser.add_argument('--slope-deg', type=float, default=50.0)
    parser.add_argument('--mass-error', type=float, default=0.0)
    parser.add_argument('--thrust-error', type=float, default=0.0)
    parser.add_argument('--no-noise', action='store_true')
    parser.add_argument('--free-flying', action='store_true', help='the SE(3) baseline')
    parser.add_argument('--land-only', action='store_true')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', default='results/operation')
    args = parser.parse_args(argv)
    scenario = OperationScenario(surface=args.surface, slope_deg=args.slope_deg,
                                 mass_error=args.mass_error, thrust_error=args.thrust_error,
                                 noise=not args.no_noise, land_only=args.land_only,
                                 seed=args.seed)
    started = time.perf_counter()

    def progress(t_s: float) -> None:
        print(f'  t = {t_s:.0f} s', flush=True)

    result = (run_free_flying_landing(scenario) if args.free_flying
              else run_operation(scenario, progress=progress))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = f'{args.surface}{"-free" if args.free_flying else ""}'
    plot_operation(result, str(out / f'{name}.png'), name)
    summary = {'scenario': asdict(scenario), 'metrics': asdict(result.metrics),
               'phases': result.phases, 'durations_s': result.reports,
               'wall_time_s': time.perf_counter() - started}
    (out / f'{name}.json').write_text(json.dumps(summary, indent=2, default=str) + '\n')
    print(json.dumps(summary['metrics'], indent=2))
    print(f'operation: wrote {out / name}.png and .json ({summary["wall_time_s"]:.0f} s)')
    sys.exit(0 if result.metrics.success else 1)


if __name__ == '__main__':
    main()
