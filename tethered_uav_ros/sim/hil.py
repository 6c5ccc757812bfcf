"""Hardware-in-the-loop simulator: the plant behind the real device protocols, in real time.

:class:`HilSimulator` owns the reference plant (:class:`~tethered_uav_ros.sim.plant.
CartesianPlant`, compliant cable by default), the platform motion, and three emulators that
expose the plant only through the protocols of the real hardware:

- :class:`~tethered_uav_ros.sim.px4_emulator.Px4Emulator` (MAVLink over UDP) flies the
  vehicle through :class:`PlantVehicleIO`: it reads the IMU (the seeded
  :class:`~tethered_uav_ros.sim.sensors.ImuModel` at the plant state) and the true attitude
  (PX4's attitude estimate is taken as perfect), and its rate loop's thrust and torque go
  through :class:`~tethered_uav_ros.sim.actuators.RotorActuators` (first-order rotor lag,
  saturation at the vehicle's limits) into the plant. The emulator's own motor lag is set to
  (practically) zero so that the lag is modelled once, as physics.
- :class:`~tethered_uav_ros.sim.device_emulators.ODriveAsciiEmulator` (TCP) reports the
  winch motor ``(pos_turns, vel_turns_s)`` from the plant's winch coordinate ``l``, ``l'``
  through the inverse of :class:`~tethered_uav_ros.protocols.odrive_ascii.WinchGeometry`, and
  its applied motor torque becomes the linear winch force
  ``taubar_W = direction * tau_motor * gear / r_W`` of (4.6) (``docs/winch_odrive.md``: a
  positive ``taubar_W`` pays the link out). Passive and fixed actuators still report ``l``
  but the torque is ignored (the plant uses ``taubar_W'`` or the fixed length).
- :class:`~tethered_uav_ros.sim.device_emulators.GimbalBoardEmulator` (TCP) streams the
  plant's link angles ``phi``, ``delta`` in ``F_C`` (inverse kinematics of the vehicle
  position relative to ``O_C``, (4.1)).

Before arming, the vehicle is **held**: its position is fixed in ``F_C`` at the initial link
coordinates ``q0 = (l0, phi0, delta0)`` (moving with the platform), its attitude is level
with the initial yaw, its body rates are zero, and the plant is not integrated (a person or a
cradle holds it with the cable unstretched). The IMU then reads the specific force of the
held body, ``R_R^T (p_R'' + g e3)`` with ``p_R''`` the acceleration of the held point
(``(0, 0, +g)`` FLU on a static platform). When the emulator reports *armed* the rotors
start at idle (``vehicle.thrust_min``) and spin up towards the commanded thrust while the
vehicle is still held (a cradle does not let go during spin-up); after
``_SPIN_UP_TIME_CONSTANTS`` rotor time constants the vehicle is released from exactly the
held state and from then on integrated freely. Releasing at the arming instant instead would
drop the vehicle for the spin-up while the controller's thrust (which the observer takes as
applied, ``controller/compensator``) is the hover thrust: a transient force residual of up
to ``m g`` that the observer reads as a link force along the body ``z`` axis and "corrects"
the attitude with. After the spin-up; disarming stops the rotors (zero thrust and torque) but
does not hold the vehicle again (the emulator has no landed detector). This makes arming
and offboard entry behave as on a real vehicle: a controller can stream for the required
second before the switch without the vehicle drifting, and after arming it takes over from
rest. Hovering before arming (the emulator's POSCTL hold) is not used because a disarmed
PX4 gives no thrust at all.

:meth:`HilSimulator.step` advances one plant step (``dt``, 1 kHz by default) and runs the
autopilot emulator every ``autopilot_divider`` steps (500 Hz by default);
:meth:`HilSimulator.run_realtime` paces the steps to the wall clock (absolute deadlines
scaled by the real-time factor, overruns counted).
:meth:`HilSimulator.truth` gives the ground truth for the simulator node's topics.
Everything is thread-safe: the TCP emulators read the plant from their own threads under the
simulator's lock.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from tethered_uav_ros.core.errors import SingularityError
from tethered_uav_ros.core.frames import hat, rot_y, rot_z
from tethered_uav_ros.core.model import Inputs
from tethered_uav_ros.core.params import SystemParams
from tethered_uav_ros.core.specs import check_fields, param, require, vector
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.drivers.gimbal import EncoderAxisConfig
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.protocols.gimbal_board import GimbalBoardCalibration, GimbalCalibration
from tethered_uav_ros.protocols.odrive_ascii import WinchGeometry
from tethered_uav_ros.sim.actuators import RotorActuators, WinchActuator, trusted_inputs
from tethered_uav_ros.sim.contact import ContactParams, ContactState, resting_pose
from tethered_uav_ros.sim.device_emulators import GimbalBoardEmulator, ODriveAsciiEmulator
from tethered_uav_ros.sim.plant import (LINK_MODELS, CartesianPlant, PlantConfig, PlantState,
                                        trusted_plant_state)
from tethered_uav_ros.sim.platform_motion import (HEADING_MODES, CirclePlatform,
                                                  ConstantVelocityPlatform, PlatformMotion,
                                                  ShipPlatform, StaticPlatform)
from tethered_uav_ros.sim.px4_emulator import (EmulatorConfig, OffboardLossAction, Px4Emulator)
from tethered_uav_ros.sim.sensors import DEFAULT_MAGNETIC_FIELD_ENU_T, ImuModel

PLATFORM_KINDS = ('static', 'constant_velocity', 'circle', 'ship')
#: Default TCP ports of the device emulators (the drivers' params files point at them).
DEFAULT_WINCH_PORT = 5760
DEFAULT_GIMBAL_PORT = 5761
#: The emulator's motor lag [s]: effectively none (``exp(-dt / tau) = 0`` at 1 kHz); the
#: rotor lag is the plant's (:class:`RotorActuators`), so it is not applied twice.
_EMULATOR_MOTOR_TIME_CONSTANT_S = 1e-6
#: Rotor time constants of spin-up between arming and the release of the held vehicle: after
#: 5 the first-order lag has covered 1 - e^-5 = 99.3 % of the idle-to-command step, so a hover
#: command leaves a thrust error of 0.007 (m g - thrust_min), ~0.1 N for the 1.5 kg vehicle,
#: below the observer's default link-force threshold of the attitude correction (0.5 N).
_SPIN_UP_TIME_CONSTANTS = 5.0
#: Held steps whose platform pose and twist are evaluated in one call (moving platforms).
_HELD_PREFETCH_STEPS = 64


@dataclass(frozen=True)
class PlatformSpec:
    """The platform motion by kind and numbers (``sim/platform_motion.py``).

    Attributes:
        kind: ``static``, ``constant_velocity``, ``circle`` or ``ship``.
        position_w: ``p_C`` at ``t = 0`` (static, constant velocity, ship) or the circle's
            centre [m] in ``F_W`` (ENU).
        yaw_rad: heading of ``F_C`` (static, constant velocity, fixed-heading circle, the
            ship's initial heading) [rad].
        velocity_w: world velocity of the constant-velocity platform [m/s].
        circle_radius_m, circle_rate_rad_s: the circle (``O_C`` starts at
            ``centre + radius e_x``), radius > 0 [m], angular rate [rad/s].
        circle_heading: ``tangent`` (``x_C`` along the velocity) or ``fixed`` (``yaw_rad``).
        heave_*, roll_*, pitch_*: ship oscillations, amplitudes [m, rad], frequencies
            [rad/s] (phases zero).
        forward_speed_m_s, yaw_rate_rad_s: the ship's speed along its heading and turn rate.
        slope_rad: the static platform's surface tilted by this angle about ``y_C``
            (``R_C = R_z(yaw) R_y(slope)``: ``x_C`` points downhill), |slope| < 80 deg [rad].
        heave_phase_rad, roll_phase_rad, pitch_phase_rad: the ship's oscillation phases [rad].
        mount_yaw_rad: the ship's ``F_C`` turned about the deck normal relative to the hull
            [rad] (:class:`~tethered_uav_ros.sim.platform_motion.ShipPlatform`).
    """

    kind: str = param('static', description='platform motion', unit='choice',
                      choices=PLATFORM_KINDS)
    position_w: tuple = param((0.0, 0.0, 0.0), description='p_C at t = 0 (circle: the '
                              'centre) in the world frame ENU', unit='m', rules=(vector(3),),
                              name='position')
    yaw_rad: float = param(0.0, description='heading of F_C', unit='rad', min=-10.0, max=10.0,
                           name='yaw')
    velocity_w: tuple = param((0.0, 0.0, 0.0), description='world velocity of the '
                              'constant_velocity platform', unit='m/s', rules=(vector(3),),
                              name='velocity')
    circle_radius_m: float = param(2.0, description='circle radius', unit='m', min=1e-3,
                                   max=1e4, name='circle_radius')
    circle_rate_rad_s: float = param(0.2, description='circle angular rate', unit='rad/s',
                                     min=-10.0, max=10.0, name='circle_rate')
    circle_heading: str = param('tangent', description='heading of F_C on the circle',
                                unit='choice', choices=HEADING_MODES)
    heave_amplitude_m: float = param(0.0, description='ship heave amplitude', unit='m',
                                     min=0.0, max=20.0, name='heave_amplitude')
    heave_frequency_rad_s: float = param(0.0, description='ship heave frequency',
                                         unit='rad/s', min=0.0, max=20.0,
                                         name='heave_frequency')
    roll_amplitude_rad: float = param(0.0, description='ship roll amplitude', unit='rad',
                                      min=0.0, max=1.0, name='roll_amplitude')
    roll_frequency_rad_s: float = param(0.0, description='ship roll frequency', unit='rad/s',
                                        min=0.0, max=20.0, name='roll_frequency')
    pitch_amplitude_rad: float = param(0.0, description='ship pitch amplitude', unit='rad',
                                       min=0.0, max=1.0, name='pitch_amplitude')
    pitch_frequency_rad_s: float = param(0.0, description='ship pitch frequency',
                                         unit='rad/s', min=0.0, max=20.0,
                                         name='pitch_frequency')
    forward_speed_m_s: float = param(0.0, description='ship speed along its heading',
                                     unit='m/s', min=-50.0, max=50.0, name='forward_speed')
    yaw_rate_rad_s: float = param(0.0, description='ship turn rate', unit='rad/s', min=-5.0,
                                  max=5.0, name='yaw_rate')
    slope_rad: float = param(0.0, description='static platform: surface tilted about y_C '
                             '(x_C points downhill)', unit='rad', min=-1.396, max=1.396,
                             note='80 deg', name='slope')
    heave_phase_rad: float = param(0.0, description='ship heave phase', unit='rad', min=-10.0,
                                   max=10.0, name='heave_phase')
    roll_phase_rad: float = param(0.0, description='ship roll phase', unit='rad', min=-10.0,
                                  max=10.0, name='roll_phase')
    pitch_phase_rad: float = param(0.0, description='ship pitch phase', unit='rad', min=-10.0,
                                   max=10.0, name='pitch_phase')
    mount_yaw_rad: float = param(0.0, description='ship: F_C turned about the deck normal '
                                 'relative to the hull', unit='rad', min=-math.pi, max=math.pi,
                                 name='mount_yaw')

    def __post_init__(self) -> None:
        check_fields(self, 'platform.')
        for name in ('position_w', 'velocity_w'):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))

    def build(self) -> PlatformMotion:
        """The :class:`PlatformMotion` of this spec."""
        rotation = rot_z(self.yaw_rad)
        if self.kind == 'static':
            return StaticPlatform(self.position_w, rotation @ rot_y(self.slope_rad))
        if self.kind == 'constant_velocity':
            return ConstantVelocityPlatform(self.position_w, self.velocity_w, rotation)
        if self.kind == 'circle':
            return CirclePlatform(self.position_w, self.circle_radius_m, self.circle_rate_rad_s,
                                  heading=self.circle_heading, yaw_rad=self.yaw_rad)
        return ShipPlatform(
            self.position_w, heave_amplitude_m=self.heave_amplitude_m,
            heave_frequency_rad_s=self.heave_frequency_rad_s,
            roll_amplitude_rad=self.roll_amplitude_rad,
            roll_frequency_rad_s=self.roll_frequency_rad_s,
            pitch_amplitude_rad=self.pitch_amplitude_rad,
            pitch_frequency_rad_s=self.pitch_frequency_rad_s,
            forward_speed_m_s=self.forward_speed_m_s, yaw0_rad=self.yaw_rad,
            yaw_rate_rad_s=self.yaw_rate_rad_s, heave_phase_rad=self.heave_phase_rad,
            roll_phase_rad=self.roll_phase_rad, pitch_phase_rad=self.pitch_phase_rad,
            mount_yaw_rad=self.mount_yaw_rad)


@dataclass(frozen=True)
class ImuSettings:
    """The autopilot's IMU (:class:`ImuModel` arguments; densities as in ``sim/sensors.py``).

    ``rate_hz`` sets the per-sample noise (``sigma = N sqrt(rate)``): the HIGHRES_IMU rate
    the bridge requests (200 Hz by default).
    """

    rate_hz: float = param(200.0, description='IMU sample rate the noise is scaled for',
                           unit='Hz', min=1.0, max=1000.0)
    accel_noise_density_m_s2_rt_hz: float = param(2.0e-3, description='accelerometer white '
                                                  'noise', unit='m/s^2/sqrt(Hz)', min=0.0,
                                                  max=1.0, name='accel_noise_density')
    accel_bias_flu_m_s2: tuple = param((0.0, 0.0, 0.0), description='constant accelerometer '
                                       'bias FLU', unit='m/s^2', rules=(vector(3),),
                                       name='accel_bias')
    accel_bias_random_walk_m_s3_rt_hz: float = param(1.0e-4, description='accelerometer bias '
                                                     'random walk', unit='m/s^3/sqrt(Hz)',
                                                     min=0.0, max=1.0,
                                                     name='accel_bias_random_walk')
    gyro_noise_density_rad_s_rt_hz: float = param(1.0e-4, description='gyroscope white noise',
                                                  unit='rad/s/sqrt(Hz)', min=0.0, max=1.0,
                                                  name='gyro_noise_density')
    gyro_bias_flu_rad_s: tuple = param((0.0, 0.0, 0.0), description='constant gyroscope bias '
                                       'FLU', unit='rad/s', rules=(vector(3),),
                                       name='gyro_bias')
    gyro_bias_random_walk_rad_s2_rt_hz: float = param(1.0e-5, description='gyroscope bias '
                                                      'random walk', unit='rad/s^2/sqrt(Hz)',
                                                      min=0.0, max=1.0,
                                                      name='gyro_bias_random_walk')
    mag_noise_density_t_rt_hz: float = param(1.0e-8, description='magnetometer white noise',
                                             unit='T/sqrt(Hz)', min=0.0, max=1e-3,
                                             name='mag_noise_density')
    magnetic_field_enu_t: tuple = DEFAULT_MAGNETIC_FIELD_ENU_T

    def __post_init__(self) -> None:
        check_fields(self, 'imu.')
        for name in ('accel_bias_flu_m_s2', 'gyro_bias_flu_rad_s', 'magnetic_field_enu_t'):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        # ImuModel validates the field vector; building one here reports a bad value at once.
        self.build()

    def build(self) -> ImuModel:
        """A fresh :class:`ImuModel` (biases' random walks start at zero)."""
        return ImuModel(
            self.rate_hz, accel_noise_density_m_s2_rt_hz=self.accel_noise_density_m_s2_rt_hz,
            accel_bias_flu_m_s2=self.accel_bias_flu_m_s2,
            accel_bias_random_walk_m_s3_rt_hz=self.accel_bias_random_walk_m_s3_rt_hz,
            gyro_noise_density_rad_s_rt_hz=self.gyro_noise_density_rad_s_rt_hz,
            gyro_bias_flu_rad_s=self.gyro_bias_flu_rad_s,
            gyro_bias_random_walk_rad_s2_rt_hz=self.gyro_bias_random_walk_rad_s2_rt_hz,
            mag_noise_density_t_rt_hz=self.mag_noise_density_t_rt_hz,
            magnetic_field_enu_t=self.magnetic_field_enu_t)


@dataclass(frozen=True)
class WinchSettings:
    """The emulated ODrive axis and drum (``WinchGeometry`` without the radius).

    The drum radius is ``actuator.radius`` of the system parameters. ``time_constant_s`` is
    the lag of the motor's torque loop (0 = none; an ODrive current loop is ~kHz).
    """

    direction: int = param(1, description='+1 if positive motor turns unwind the drum',
                           unit='sign', choices=(1, -1))
    zero_turns: float = param(0.0, description='motor position at length_at_zero_m',
                              unit='turns', min=-1e6, max=1e6)
    length_at_zero_m: float = param(0.0, description='link length at zero_turns', unit='m',
                                    min=0.0, max=1000.0)
    gear_ratio: float = param(1.0, description='motor turns per drum turn', unit='1',
                              min=1e-3, max=1000.0)
    axis: int = param(0, description='ODrive axis of the winch', unit='axis', choices=(0, 1))
    time_constant_s: float = param(0.0, description='torque-loop lag (0 = none)', unit='s',
                                   min=0.0, max=1.0)

    def __post_init__(self) -> None:
        check_fields(self, 'winch.')

    def geometry(self, radius_m: float) -> WinchGeometry:
        """The :class:`WinchGeometry` with drum radius ``radius_m`` [m]."""
        return WinchGeometry(radius_m=radius_m, direction=self.direction,
                             zero_turns=self.zero_turns,
                             length_at_zero_m=self.length_at_zero_m, gear_ratio=self.gear_ratio)


_DEFAULT_AXIS_CALIBRATION = GimbalCalibration(zero_offset_counts=0, direction=1,
                                              counts_per_rev=4096)


@dataclass(frozen=True)
class GimbalSettings:
    """The emulated encoder board: calibration per axis, line rate [Hz], count noise."""

    elevation: GimbalCalibration = _DEFAULT_AXIS_CALIBRATION
    azimuth: GimbalCalibration = _DEFAULT_AXIS_CALIBRATION
    rate_hz: float = param(200.0, description='encoder board line rate', unit='Hz', min=1.0,
                           max=1000.0)
    noise_std_counts: float = param(0.0, description='Gaussian encoder noise', unit='counts',
                                    min=0.0, max=1e4)

    def __post_init__(self) -> None:
        check_fields(self, 'gimbal.')

    @property
    def calibration(self) -> GimbalBoardCalibration:
        """Both axes as the board's calibration."""
        return GimbalBoardCalibration(elevation=self.elevation, azimuth=self.azimuth)


#: Clocks of the autopilot emulator (:attr:`HilConfig.autopilot_clock`).
AUTOPILOT_CLOCKS = ('wall', 'simulation')


@dataclass(frozen=True)
class HilConfig:
    """Settings of :class:`HilSimulator`.

    Attributes:
        dt_s: plant step [s] (1 kHz default).
        autopilot_divider: the autopilot emulator (receive, rate loop, telemetry) runs every
            this many plant steps (2: 500 Hz, about PX4's default rate-loop rate of 400 Hz,
            ``IMU_GYRO_RATEMAX``); it bounds the HIGHRES_IMU rate at ``1 / (divider dt)``.
        link_model: ``compliant`` (stiff unilateral spring-damper, a realistic cable: it can
            go slack) or ``rigid`` (bilateral constraint).
        platform: the platform motion.
        rotor_time_constant_s: first-order lag of thrust and torque [s] (0 = none).
        torque_limit_nm: body torque saturation (roll, pitch, yaw) [N m], the emulator's
            and the rotors'.
        imu, winch, gimbal: the sensors and devices.
        px4_instance: SITL instance ``N`` (binds 14580 + N, sends to 14540 + N).
        px4_listen_port, px4_remote_port: explicit UDP ports (0 = from the instance).
        winch_port, gimbal_port: TCP ports of the device emulators (0 = any free one).
        thrust_model_fac: the emulator's ``THR_MDL_FAC``; full throttle is
            ``vehicle.thrust_max``. The bridge's thrust model must be the same.
        com_of_loss_t_s: the emulator's ``COM_OF_LOSS_T`` [s].
        offboard_loss_action: its ``COM_OBL_RC_ACT`` (0 hold, 4 land, 7 disarm).
        initial_link_length_m, initial_elevation_rad, initial_azimuth_rad: ``q0`` where the
            vehicle is held before arming (a fixed link uses ``actuator.fixed_length``).
        initial_yaw_rad: the held vehicle's yaw (level attitude) [rad].
        autopilot_clock: ``wall`` (the emulator's clock, which stamps its messages and
            answers TIMESYNC, is disciplined to ``time.monotonic`` as autopilot hardware runs
            on wall time; for real-time runs; see :class:`~tethered_uav_ros.sim.px4_emulator.
            Px4Emulator`) or ``simulation`` (the simulated time; deterministic, for
            lock-step tests).
        real_time_factor: simulated seconds per wall-clock second in :meth:`run_realtime`.
        max_lag_s: :meth:`run_realtime` gives up catching up (resynchronises the deadlines)
            when it falls this far behind [s].
        steps_per_wake: :meth:`run_realtime` sleeps once per this many steps (1: before
            every step). Each wake-up of a Python thread costs about as much CPU as a plant
            step; 2 halves that cost for at most ``(steps_per_wake - 1) dt`` of timing jitter.
        seed: seeds the IMU and gimbal noise (independent streams).
        contact: the landing gear on the platform's surface
            (:class:`~tethered_uav_ros.sim.contact.ContactParams`); ``None``: no contact (the
            plant has no ground, the vehicle can only be held or fly).
        start_on_platform: the vehicle starts standing still on the platform's surface
            (needs ``contact``) instead of being held in the air at ``q0``: the plant is
            integrated from the start, the feet at ``initial_link_length_m (cos delta0,
            -sin delta0)`` in the surface's plane (``F_C``), the body aligned with the surface
            at ``initial_yaw_rad`` relative to ``x_C``, the link unstretched.
    """

    dt_s: float = param(1e-3, description='plant integration step', unit='s', min=1e-4,
                        max=0.01)
    autopilot_divider: int = param(2, description='the autopilot emulator (rate loop, '
                                   'telemetry) runs every N plant steps', unit='steps', min=1,
                                   max=100)
    autopilot_clock: str = param('wall', description='clock of the autopilot emulator: wall '
                                 '(disciplined to the monotonic clock, like autopilot '
                                 'hardware) or simulation (the simulated time)', unit='choice',
                                 choices=AUTOPILOT_CLOCKS, name='px4.clock')
    link_model: str = param('compliant', description='compliant (cable can go slack) or rigid',
                            unit='choice', choices=LINK_MODELS)
    platform: PlatformSpec = field(default_factory=PlatformSpec)
    rotor_time_constant_s: float = param(0.03, description='rotor thrust/torque lag',
                                         unit='s', min=0.0, max=1.0)
    torque_limit_nm: tuple = param((1.0, 1.0, 0.5), description='body torque saturation '
                                   '(roll, pitch, yaw)', unit='N m',
                                   rules=(vector(3, above=0.0),))
    imu: ImuSettings = field(default_factory=ImuSettings)
    winch: WinchSettings = field(default_factory=WinchSettings)
    gimbal: GimbalSettings = field(default_factory=GimbalSettings)
    px4_instance: int = param(0, description='PX4 SITL instance N', unit='index', min=0,
                              max=100, name='px4.instance')
    px4_listen_port: int = param(0, description='UDP port the autopilot binds (0 = 14580 + '
                                 'instance)', unit='port', min=0, max=65535,
                                 name='px4.listen_port')
    px4_remote_port: int = param(0, description='UDP port the autopilot sends to before it '
                                 'hears from the bridge (0 = 14540 + instance)', unit='port',
                                 min=0, max=65535, name='px4.remote_port')
    winch_port: int = param(DEFAULT_WINCH_PORT, description='TCP port of the ODrive emulator '
                            '(0 = any free one)', unit='port', min=0, max=65535,
                            name='winch.port')
    gimbal_port: int = param(DEFAULT_GIMBAL_PORT, description='TCP port of the encoder board '
                             'emulator (0 = any free one)', unit='port', min=0, max=65535,
                             name='gimbal.port')
    thrust_model_fac: float = param(0.0, description='THR_MDL_FAC of the emulated PX4 (full '
                                    'throttle = vehicle.thrust_max)', unit='1', min=0.0,
                                    max=1.0, name='px4.thrust_model_fac')
    com_of_loss_t_s: float = param(1.0, description='COM_OF_LOSS_T offboard timeout',
                                   unit='s', min=0.01, max=60.0, name='px4.com_of_loss_t_s')
    offboard_loss_action: int = param(int(OffboardLossAction.HOLD), description='COM_OBL_RC_ACT'
                                      ': 0 hold, 4 land, 7 disarm', unit='enum',
                                      choices=tuple(int(a) for a in OffboardLossAction),
                                      name='px4.offboard_loss_action')
    initial_link_length_m: float = param(2.0, description='link length where the vehicle is '
                                         'held before arming (fixed link: '
                                         'actuator.fixed_length)', unit='m', min=1e-3,
                                         max=1e4, name='initial.link_length')
    initial_elevation_rad: float = param(0.8, description='held elevation phi in F_C',
                                         unit='rad', min=-math.pi, max=math.pi,
                                         name='initial.elevation')
    initial_azimuth_rad: float = param(0.0, description='held azimuth delta in F_C',
                                       unit='rad', min=-1.5, max=1.5,
                                       note='away from the pole +-pi/2 of (4.1)',
                                       name='initial.azimuth')
    initial_yaw_rad: float = param(0.0, description='held yaw (level attitude)', unit='rad',
                                   min=-math.pi, max=math.pi, name='initial.yaw')
    real_time_factor: float = param(1.0, description='simulated seconds per wall-clock second',
                                    unit='1', min=0.01, max=10.0)
    max_lag_s: float = 0.1
    steps_per_wake: int = param(1, description='plant steps per wake-up of the real-time loop '
                                '(2 halves its wake-up cost for dt of jitter)', unit='steps',
                                min=1, max=50)
    seed: int = param(0, description='seed of the IMU and encoder noise', unit='1', min=0,
                      max=2 ** 31 - 1)
    contact: ContactParams | None = None
    start_on_platform: bool = param(False, description='start standing still on the platform '
                                    'surface instead of held in the air (needs '
                                    'contact.enabled)', unit='bool', name='initial.on_platform')

    def __post_init__(self) -> None:
        check_fields(self)
        require(not self.start_on_platform or self.contact is not None, 'initial.on_platform',
                self.start_on_platform, 'needs contact.enabled (the landing gear to stand on)')
        require(math.isfinite(self.max_lag_s) and self.max_lag_s > 0.0, 'max_lag_s',
                self.max_lag_s, 'must be finite and > 0')
        object.__setattr__(self, 'torque_limit_nm',
                           tuple(float(v) for v in self.torque_limit_nm))


@dataclass(frozen=True)
class ContactSettings:
    """Whether the simulator has the landing gear's contact (``contact.enabled``).

    The law's parameters are :class:`~tethered_uav_ros.sim.contact.ContactParams`
    (``contact.*``), declared whether or not it is enabled.
    """

    enabled: bool = param(False, description='contact of the landing gear with the platform '
                          'surface (sim/contact.py; off: no ground, as before)', unit='bool')

    def __post_init__(self) -> None:
        check_fields(self, 'contact.')


#: The parameter groups of :class:`HilConfig` as the ``sim`` node declares them:
#: (dataclass, prefix of its parameter names).
HIL_PARAMETER_GROUPS = ((HilConfig, ''), (PlatformSpec, 'platform.'), (ImuSettings, 'imu.'),
                        (WinchSettings, 'winch.'), (GimbalSettings, 'gimbal.'),
                        (EncoderAxisConfig, 'gimbal.elevation.'),
                        (EncoderAxisConfig, 'gimbal.azimuth.'),
                        (ContactSettings, 'contact.'), (ContactParams, 'contact.'))

Reader = Callable[[type, str, dict], object]
"""``read(cls, prefix, given)``: one group of parameters as an instance of ``cls``."""


def hil_config(read: Reader) -> HilConfig:
    """:class:`HilConfig` from its parameters, each group read by ``read`` (see :data:`Reader`).

    The ``sim`` node reads through the ROS declaration
    (``tethered_uav_ros.ros.parameters.declare_config``), a tool from a params file
    (``tethered_uav_ros.core.specs.build``); both get the same names, defaults and rules.
    """
    axes = {axis: read(EncoderAxisConfig, f'gimbal.{axis}.', {}).calibration()
            for axis in ('elevation', 'azimuth')}
    contact = read(ContactParams, 'contact.', {})
    if not read(ContactSettings, 'contact.', {}).enabled:
        contact = None
    return read(HilConfig, '', {
        'platform': read(PlatformSpec, 'platform.', {}), 'imu': read(ImuSettings, 'imu.', {}),
        'winch': read(WinchSettings, 'winch.', {}),
        'gimbal': read(GimbalSettings, 'gimbal.', axes), 'contact': contact})


@dataclass(frozen=True, eq=False)
class HilTruth:
    """Ground truth at one instant (for ``sim/truth/*`` and the platform topics).

    Attributes:
        t_s: simulation time [s].
        plant: the plant state (``p_R``, ``p_R'`` in ``F_W``, ``R_R``, ``omega_R`` FLU,
            winch ``l``, ``l'``); its own ``t_s`` is that of the last integration or reset
            (older while held on a static platform): use :attr:`t_s`.
        platform: ``X_C^4`` at ``t_s``.
        q, q_dot: ``(l, phi, delta)`` and rates; ``l = |p_R - p_C|`` for the compliant link,
            the winch's ``l`` for the rigid one (NaN at the azimuth pole).
        link_force_n: ``f_L`` [N], positive = tension.
        thrust_n, torque_flu_nm: applied rotor thrust [N] and body torque FLU [N m].
        winch_force_n: applied ``taubar_W`` [N] (0 unless the actuator is active).
        motor_torque_nm: the winch motor torque the ODrive applies [N m].
        released: the vehicle was released (armed once).
        armed, main_mode, sub_mode, failsafe: the autopilot emulator's state.
        fault: why the simulation stopped (a singularity or a non-finite state), or None.
        contact: the true contact of the landing gear
            (:class:`~tethered_uav_ros.sim.contact.ContactState`), or None without contact.
    """

    t_s: float
    plant: PlantState
    platform: PlatformState
    q: np.ndarray
    q_dot: np.ndarray
    link_force_n: float
    thrust_n: float
    torque_flu_nm: np.ndarray
    winch_force_n: float
    motor_torque_nm: float
    released: bool
    armed: bool
    main_mode: int
    sub_mode: int
    failsafe: bool
    fault: str | None
    contact: ContactState | None = None


@dataclass
class RealtimeStats:
    """Pacing of :meth:`HilSimulator.run_realtime`.

    Attributes:
        steps: plant steps taken by the loop.
        overruns: steps that ended after the deadline of the next one (the loop ran late).
        resyncs: times the loop fell more than ``max_lag_s`` behind and reset its deadlines
            (simulated time then lags the wall clock).
        real_time_factor: simulated / wall-clock time over the last second (or since start).
    """

    steps: int = 0
    overruns: int = 0
    resyncs: int = 0
    real_time_factor: float = 0.0


class PlantVehicleIO:
    """The :class:`~tethered_uav_ros.sim.px4_emulator.VehicleIO` the emulator flies.

    Called from inside :meth:`HilSimulator.step` (the simulator's lock is held).
    """

    def __init__(self, simulator: 'HilSimulator') -> None:
        self._sim = simulator

    def imu_flu(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(specific_force_flu [m/s^2], gyro_flu [rad/s], mag_flu [T])`` with noise."""
        return self._sim._imu_sample()

    def attitude_enu_flu(self) -> tuple[np.ndarray, np.ndarray]:
        """True ``(R FLU -> ENU, omega_flu [rad/s])``."""
        state = self._sim.plant.state
        return state.rotation_wr, state.omega_r

    def position_velocity_enu(self) -> tuple[np.ndarray, np.ndarray]:
        """True ``(p_R [m], p_R' [m/s])`` in ``F_W`` (ENU): PX4's EKF has them on a vehicle."""
        state = self._sim.plant.state
        return state.position_w, state.velocity_w

    def apply(self, thrust_n: float, torque_flu_nm: np.ndarray) -> None:
        """Store the autopilot's commanded thrust [N] and torque FLU [N m] for the rotors."""
        thrust = float(thrust_n)
        torque = np.asarray(torque_flu_nm, dtype=float)
        # One finite sum instead of Inputs' per-field validation at the autopilot's rate;
        # anything unusual (non-finite, wrong shape) still gets the full check.
        if torque.shape == (3,) and math.isfinite(thrust + float(torque.sum())):
            self._sim._rotor_command = trusted_inputs(thrust, torque.copy())
        else:
            self._sim._rotor_command = Inputs(thrust, torque)


class HilSimulator:
    """The plant behind the emulated autopilot, winch and gimbal (module docstring).

    The UDP socket of the autopilot emulator is bound at construction; :meth:`start` opens
    the TCP servers of the winch and gimbal emulators; :meth:`close` releases everything.
    """

    def __init__(self, params: SystemParams, config: HilConfig) -> None:
        self.params = params
        self.config = config
        actuator, link = params.actuator, params.link
        length0 = (actuator.fixed_length_m if actuator.mode == 'fixed'
                   else config.initial_link_length_m)
        require(link.length_min_m <= length0 <= link.length_max_m, 'initial.link_length',
                length0, f'must lie in [link.length_min, link.length_max] = '
                f'[{link.length_min_m}, {link.length_max_m}] m')
        self.platform = config.platform.build()
        cphi, sphi = math.cos(config.initial_elevation_rad), math.sin(config.initial_elevation_rad)
        cdel, sdel = math.cos(config.initial_azimuth_rad), math.sin(config.initial_azimuth_rad)
        # (4.1): d = [cos(delta) cos(phi), -sin(delta), cos(delta) sin(phi)] in F_C.
        self._held_r_c = length0 * np.array([cdel * cphi, -sdel, cdel * sphi])
        self._held_r_c_list = self._held_r_c.tolist()
        self._held_cache: dict[float, list] = {}
        # Simulation time on an integer step count (no drift from summing dt).
        self._t0_s, self._steps, self._t_s = 0.0, 0, 0.0
        self._held_length_m = float(length0)
        self._held_rotation = rot_z(config.initial_yaw_rad)
        initial = self._held_state(0.0)
        if config.start_on_platform:
            initial = self._standing_state(0.0)
        self.plant = CartesianPlant(params, self.platform,
                                    PlantConfig(dt_s=config.dt_s, link_model=config.link_model),
                                    initial, config.contact)
        self.geometry = config.winch.geometry(actuator.radius_m)
        imu_seed, gimbal_seed = np.random.SeedSequence(config.seed).spawn(2)
        self._imu_rng = np.random.default_rng(imu_seed)
        self.imu = config.imu.build()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._rotor_command = Inputs(0.0, np.zeros(3))
        self._rotors: RotorActuators | None = None
        self._armed_at_s = math.inf
        self._winch = WinchActuator(config.winch.time_constant_s, actuator)
        self._motor_torque_nm = 0.0
        self._applied = Inputs(0.0, np.zeros(3), 0.0)
        # Standing on the platform the vehicle is never held: the plant runs from the start.
        self.released = config.start_on_platform
        self.fault: str | None = None
        self.stats = RealtimeStats()
        # While held on a static platform the plant state is constant: no per-step reset.
        self._static_platform = isinstance(self.platform, StaticPlatform)
        vehicle = params.vehicle
        thrust_model = px4.ThrustModel(vehicle.thrust_max_n, config.thrust_model_fac)
        hover_n = min(vehicle.mass_kg * params.gravity_m_s2, vehicle.thrust_max_n)
        self.emulator_config = EmulatorConfig(
            thrust_model=thrust_model, hover_thrust_n=hover_n, instance=config.px4_instance,
            listen_port=config.px4_listen_port or None,
            remote_port=config.px4_remote_port or None,
            com_of_loss_t_s=config.com_of_loss_t_s,
            offboard_loss_action=OffboardLossAction(config.offboard_loss_action),
            torque_limit_nm=config.torque_limit_nm,
            motor_time_constant_s=_EMULATOR_MOTOR_TIME_CONSTANT_S,
            imu_max_hz=max(250.0, config.imu.rate_hz))
        self.emulator = Px4Emulator(self.emulator_config, PlantVehicleIO(self),
                                    time.monotonic if config.autopilot_clock == 'wall'
                                    else None)
        try:
            self.winch_emulator = ODriveAsciiEmulator(
                self._winch_state, port=config.winch_port, axis=config.winch.axis,
                torque_sink=self._on_motor_torque)
            self.gimbal_emulator = GimbalBoardEmulator(
                self._gimbal_state, config.gimbal.rate_hz, config.gimbal.calibration,
                port=config.gimbal_port, noise_std_counts=config.gimbal.noise_std_counts,
                rng=np.random.default_rng(gimbal_seed))
        except ValueError:
            self.emulator.close()
            raise

    # --- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        """Open the winch and gimbal TCP servers (the UDP autopilot link is already bound)."""
        self.winch_emulator.start()
        try:
            self.gimbal_emulator.start()
        except OSError:
            self.winch_emulator.stop()
            raise

    def stop(self) -> None:
        """Ask :meth:`run_realtime` to return after its current step."""
        self._stop.set()

    def close(self) -> None:
        """Stop the loop and every emulator; release the sockets."""
        self.stop()
        self.gimbal_emulator.stop()
        self.winch_emulator.stop()
        self.emulator.close()

    def __enter__(self) -> 'HilSimulator':
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # --- stepping -----------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """Simulation time [s]."""
        return self._t_s

    def step(self) -> None:
        """One plant step of ``dt``; every ``autopilot_divider`` steps the autopilot emulator.

        The rotor and winch actuators advance over the step towards the last commands of the
        emulator (a computation delay of at most one autopilot period, as on a real
        autopilot). After a fault (singularity, non-finite state) the plant stays frozen.
        """
        with self._lock:
            dt = self.config.dt_s
            inputs = self._actuate(dt)
            self._steps += 1
            t_next = self._t0_s + self._steps * dt
            if self.fault is None:
                if self.released:
                    try:
                        self.plant.step(inputs)
                    except (SingularityError, FloatingPointError) as exc:
                        self.fault = f'{type(exc).__name__}: {exc}'
                elif not self._static_platform:
                    self.plant.reset(self._held_state(t_next))
            self._t_s = t_next
            self._applied = inputs
            if self._steps % self.config.autopilot_divider == 0:
                self.emulator.step(t_next)
            spun_up = (t_next - self._armed_at_s
                       >= _SPIN_UP_TIME_CONSTANTS * self.config.rotor_time_constant_s)
            if self.emulator.armed and spun_up and not self.released and self.fault is None:
                # Released from the held state at this instant (a static platform's held
                # state is constant, so only its time is brought up to date here).
                self.plant.reset(self._held_state(t_next))
                self.released = True

    def _actuate(self, dt_s: float) -> Inputs:
        armed = self.emulator.armed
        if armed and self._rotors is None:
            # Motors spin up from idle on arming.
            self._armed_at_s = self._t_s
            self._rotors = RotorActuators(self.config.rotor_time_constant_s,
                                          self.params.vehicle, self.config.torque_limit_nm)
        elif not armed:
            self._rotors = None
            self._armed_at_s = math.inf
        active = self.params.actuator.mode == 'active'
        winch_cmd_n = self.geometry.winch_force_n(self._motor_torque_nm) if active else 0.0
        winch_n = self._winch.update(dt_s, winch_cmd_n)
        if self._rotors is None:
            return trusted_inputs(0.0, np.zeros(3), winch_n)
        applied = self._rotors.update(dt_s, self._rotor_command)
        return trusted_inputs(applied.thrust_n, applied.torque_flu_nm, winch_n)

    def _held_state(self, t_s: float) -> PlantState:
        position_c, rotation, velocity_c, omega_c = self._held_platform(t_s)[:4]
        wx, wy, wz = omega_c.tolist()
        x, y, z = self._held_r_c_list
        # omega_C x r_c on floats (np.cross costs ~10 us on 3-vectors, at every held step).
        transport = np.array([wy * z - wz * y, wz * x - wx * z, wx * y - wy * x])
        # Valid by construction (a finite platform pose, q0 and the level yaw checked at
        # construction): built without PlantState's validation, as the plant's own states.
        return trusted_plant_state(
            float(t_s), position_c + rotation @ self._held_r_c,
            rotation @ (velocity_c + transport), self._held_rotation, np.zeros(3),
            self._held_length_m, 0.0)

    def _standing_state(self, t_s: float) -> PlantState:
        """The vehicle standing still on the surface (``HilConfig.start_on_platform``)."""
        config = self.config
        r = config.initial_link_length_m
        xy = (r * math.cos(config.initial_azimuth_rad), -r * math.sin(config.initial_azimuth_rad))
        platform = self.platform.state(t_s)
        position, velocity, rotation, omega = resting_pose(
            self.params, config.contact, platform, xy, config.initial_yaw_rad)
        length = float(np.linalg.norm(position - platform.position_w))
        if self.params.actuator.mode == 'fixed':
            length = self.params.actuator.fixed_length_m
        return PlantState(t_s=float(t_s), position_w=position, velocity_w=velocity,
                          rotation_wr=rotation, omega_r=omega, link_length_m=length,
                          link_rate_m_s=0.0)

    def _held_platform(self, t_s: float) -> tuple[np.ndarray, ...]:
        """``(p_C, R_C, v_C, omega_C, v_C', omega_C')`` at ``t_s``, from ``platform.state``.

        A platform with ``pose_rates_many`` is evaluated at the next ``_HELD_PREFETCH_STEPS``
        step times in one call (times computed as :meth:`step` computes them, so the keys
        match bit for bit) and gives the same values.
        """
        many = getattr(self.platform, 'pose_rates_many', None)
        row = self._held_cache.get(t_s)
        if row is None and many is not None:
            dt = self.config.dt_s
            times = [self._t0_s + index * dt
                     for index in range(self._steps, self._steps + _HELD_PREFETCH_STEPS)]
            rows = many(times)
            if all(math.isfinite(sum(values)) for values in rows):
                self._held_cache = dict(zip(times, rows))
                row = self._held_cache.get(t_s)
        if row is None:
            platform = self.platform.state(t_s)
            return (platform.position_w, platform.rotation_wc, platform.velocity_c,
                    platform.angular_velocity_c, platform.velocity_c_dot,
                    platform.angular_velocity_c_dot)
        vector = np.array(row)
        # Views in the layout of PlatformState.from_vector (R_C column-major): the same
        # memory layout, so the same products below.
        return (vector[0:3], vector[3:12].reshape(3, 3, order='F'), vector[12:15],
                vector[15:18], vector[18:21], vector[21:24])

    def _held_acceleration_w(self, t_s: float) -> np.ndarray:
        """``p_R''`` [m/s^2] of the point held fixed in ``F_C`` (rigid-body kinematics)."""
        _, rotation, velocity_c, omega_c, velocity_c_dot, omega_c_dot = self._held_platform(t_s)
        omega = hat(omega_c)
        r_c = self._held_r_c
        # p_C'' = R_C (Omega_C v_C + v_C'), as PlatformState.acceleration_w.
        acceleration_c_w = rotation @ (omega @ velocity_c + velocity_c_dot)
        return acceleration_c_w + rotation @ (hat(omega_c_dot) @ r_c + omega @ (omega @ r_c))

    def _imu_sample(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sample = self.imu.sample(self._t_s, self.plant, self._applied, self._imu_rng)
        force = sample.specific_force_flu
        if not self.released:
            # The sample holds the free-flight acceleration; the held body's replaces it.
            state = self.plant.state
            free_w = self.plant.accelerations(state, self._applied)[0]
            force = force + state.rotation_wr.T @ (self._held_acceleration_w(self._t_s) - free_w)
        return force, sample.gyro_flu, sample.mag_flu_tesla

    def run_realtime(self, duration_s: float | None = None,
                     on_step: Callable[[float], None] | None = None) -> RealtimeStats:
        """Step on the wall clock until ``duration_s`` [s of simulated time] or :meth:`stop`.

        Step ``k`` is due at ``start + k dt / real_time_factor`` (absolute deadlines, so a
        late sleep does not accumulate); after every ``steps_per_wake`` steps the loop sleeps
        until the next deadline, counts a group that ends after it as an overrun and catches
        up back to back, and resets the deadlines (a resync) when it is more than
        ``max_lag_s`` behind. ``on_step(t_s)`` is called after every step. Returns
        :attr:`stats` (also updated while running).
        """
        if duration_s is not None and not (math.isfinite(duration_s) and duration_s >= 0.0):
            raise ValueError(f'run_realtime: duration_s={duration_s!r} must be finite and >= 0')
        self._stop.clear()
        period = self.config.dt_s / self.config.real_time_factor
        t_end = None if duration_s is None else self.t_s + duration_s
        start = time.monotonic()
        window_wall, window_sim = start, self.t_s
        k = 0
        while not self._stop.is_set() and (t_end is None or self.t_s < t_end - 1e-12):
            self.step()
            if on_step is not None:
                on_step(self.t_s)
            k += 1
            self.stats.steps += 1
            if k % self.config.steps_per_wake:
                continue
            now = time.monotonic()
            deadline = start + k * period
            if now > deadline:
                self.stats.overruns += 1
                if now - deadline > self.config.max_lag_s:
                    self.stats.resyncs += 1
                    start, k = now, 0
            else:
                time.sleep(deadline - now)
            if now - window_wall >= 1.0:
                self.stats.real_time_factor = (self.t_s - window_sim) / (now - window_wall)
                window_wall, window_sim = now, self.t_s
            elif self.stats.real_time_factor == 0.0 and now > window_wall:
                self.stats.real_time_factor = (self.t_s - window_sim) / (now - window_wall)
        return self.stats

    # --- device state sources (called from the emulators' threads) ---------------------------

    def _winch_state(self) -> tuple[float, float]:
        with self._lock:
            state = self.plant.state
            return (self.geometry.turns_from_length(state.link_length_m),
                    self.geometry.turns_s_from_rate(state.link_rate_m_s))

    def _on_motor_torque(self, torque_nm: float) -> None:
        self._motor_torque_nm = float(torque_nm)

    def _gimbal_state(self) -> tuple[float, float]:
        with self._lock:
            q = self._link_coordinates()[0]
        return float(q[1]), float(q[2])

    def _link_coordinates(self) -> tuple[np.ndarray, np.ndarray]:
        try:
            tether = self.plant.tether_state()
        except SingularityError:
            return np.full(3, math.nan), np.full(3, math.nan)
        return tether.q, tether.q_dot

    # --- truth ---------------------------------------------------------------------------------

    @property
    def winch_force_n(self) -> float:
        """The applied linear winch force ``taubar_W`` [N]."""
        return self._applied.winch_force_n

    @property
    def applied_inputs(self) -> Inputs:
        """The plant inputs of the last step: rotor thrust, body torque FLU, ``taubar_W``."""
        return self._applied

    def contact_truth(self) -> ContactState | None:
        """The true contact of the landing gear now, or None without a contact model.

        Per foot: penetration, normal and friction force, slip velocity, contact and sliding
        flags; in total: force (``F_W``), torque (``F_R``), normal force and the phase
        (airborne, touching, resting, sliding).
        """
        with self._lock:
            return self.plant.contact_state()

    def truth(self) -> HilTruth:
        """Ground truth now (see :class:`HilTruth`)."""
        with self._lock:
            state = self.plant.state
            q, q_dot = self._link_coordinates()
            applied = self._applied
            emulator = self.emulator
            return HilTruth(
                t_s=self._t_s, plant=state, platform=self.platform.state(self._t_s), q=q,
                q_dot=q_dot, link_force_n=self.plant.link_force(applied),
                thrust_n=applied.thrust_n, torque_flu_nm=applied.torque_flu_nm.copy(),
                winch_force_n=applied.winch_force_n, motor_torque_nm=self._motor_torque_nm,
                released=self.released, armed=emulator.armed, main_mode=emulator.main_mode,
                sub_mode=emulator.sub_mode, failsafe=emulator.failsafe_active,
                fault=self.fault, contact=self.plant.contact_state())
