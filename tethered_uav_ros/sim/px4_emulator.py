"""A PX4-like autopilot on a real MAVLink UDP link, for the simulator and the tests.

:class:`Px4Emulator` plays the part of PX4 SITL's offboard link (instance ``N`` listens on
``127.0.0.1:14580+N`` and sends to ``127.0.0.1:14540+N``; like PX4 it then replies to the
address the last packet came from). It follows the PX4 rules of ``docs/mavlink.md``
("What PX4 requires"):

- HEARTBEAT at 1 Hz: MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, ``base_mode`` with the
  custom-mode and armed flags, ``custom_mode = main << 16 | sub << 24``;
- COMMAND_LONG 176 / 400 / 511 answered with COMMAND_ACK: OFFBOARD is TEMPORARILY_REJECTED
  unless a valid offboard setpoint arrived within ``COM_OF_LOSS_T``; arming is
  TEMPORARILY_REJECTED (with a STATUSTEXT) without a GCS HEARTBEAT (type 6) within
  ``gcs_timeout_s``;
- SET_ATTITUDE_TARGET read as PX4 does
  (:func:`~tethered_uav_ros.protocols.mavlink_px4.rates_thrust_from_attitude_target`);
- a body-rate PID in FRD (PX4's rate-controller form: P on the error, I with the
  ``1 - (e / 400 deg/s)^2`` factor, saturation-aware anti-windup and a limit, D on the measured
  rate), torque and thrust saturation, first-order motor lag;
- offboard-loss failsafe after ``COM_OF_LOSS_T`` (``COM_OBL_RC_ACT``: hold, land, disarm);
  the hold (``AUTO.LOITER``, also ``POSCTL`` without sticks) is PX4's position hold: the
  position and altitude where it began are held by PX4's cascade (position P -> velocity PI
  -> acceleration -> tilt and collective thrust, :class:`PositionHold`) on the vehicle's
  position and velocity (:meth:`VehicleIO.position_velocity_enu`; PX4 has them from its own
  EKF), so an external pull (a winch) is resisted instead of dragging a level hover away;
- HIGHRES_IMU (FRD, gauss) at the requested interval (default 50 Hz, capped), ATTITUDE and
  ATTITUDE_QUATERNION (NED/FRD), TIMESYNC answers and requests;
- a magnetometer slower than the IMU, as on real hardware: it samples at ``mag_hz``
  (default 20 Hz) and, as in PX4, only a HIGHRES_IMU carrying a new magnetometer sample sets
  the ``fields_updated`` mag bits (the others repeat the last sample with the bits clear).

:meth:`Px4Emulator.step` does everything for one instant (network I/O non-blocking), so a
simulator calls it once per physics step; :meth:`Px4Emulator.start` runs it in a thread on the
wall clock instead. Attitude setpoints (bit 128 clear) are counted but not flown.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
import enum
import errno
import math
import socket
import threading
import time
from typing import Any, Protocol

import numpy as np

from tethered_uav_ros.core import frames
from tethered_uav_ros.protocols import mavlink_px4 as px4

#: PX4 SITL offboard link of instance 0: PX4 binds 14580 + N and sends to 14540 + N.
SITL_OFFBOARD_BIND_PORT = 14580
SITL_OFFBOARD_REMOTE_PORT = 14540
#: PX4's rate controller scales the integrator gain by ``1 - (e / e_ref)^2`` with this e_ref.
_RATE_I_REFERENCE_RADPS = math.radians(400.0)
_UDP_MAX_PACKET = 65535
#: Gravity the position hold's thrust vector is scaled with [m/s^2] (its integrator absorbs a
#: difference to the plant's).
HOLD_GRAVITY_M_S2 = 9.81


class VehicleIO(Protocol):
    """The vehicle the emulator flies (the simulator's plant, or a test rigid body)."""

    def imu_flu(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(specific_force_flu [m/s^2], gyro_flu [rad/s], mag_flu [T])``."""

    def attitude_enu_flu(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R FLU body -> ENU world, omega_flu [rad/s])``."""

    def apply(self, thrust_n: float, torque_flu_nm: np.ndarray) -> None:
        """Actuate collective thrust [N] along body ``+z`` and body torque FLU [N m]."""

    def position_velocity_enu(self) -> tuple[np.ndarray, np.ndarray]:
        """``(position_enu [m], velocity_enu [m/s])``: what PX4's EKF estimates."""


class OffboardLossAction(enum.IntEnum):
    """``COM_OBL_RC_ACT`` values the emulator implements (PX4 numbering)."""

    HOLD = 0  # position hold where the failsafe began (PositionHold), zero yaw rate
    LAND = 4  # level attitude, thrust ramping down, then disarm
    DISARM = 7  # motors off at once


def _triple(owner: str, name: str, value: tuple[float, ...], minimum: float) -> None:
    if len(value) != 3 or not all(math.isfinite(v) and v >= minimum for v in value):
        raise ValueError(f'{owner}.{name}={value} must be 3 finite values >= {minimum}')


@dataclass(frozen=True)
class EmulatorConfig:
    """Parameters of :class:`Px4Emulator` (PX4 parameter names in brackets).

    Attributes:
        thrust_model: the emulator's own newtons <-> normalized thrust map.
        hover_thrust_n: thrust that holds the vehicle level [N] (failsafe hold / land).
        instance: SITL instance ``N`` for the default ports.
        host: address bound and sent to (loopback only in this project).
        listen_port: UDP port bound (default 14580 + N).
        remote_port: UDP port sent to until a packet arrives (default 14540 + N).
        system_id, component_id: the emulator's ids [MAV_SYS_ID / MAV_COMP_ID].
        fwdextsp: accept external setpoints [MAV_FWDEXTSP].
        com_of_loss_t_s: offboard signal timeout [COM_OF_LOSS_T] [s].
        offboard_loss_action: failsafe action [COM_OBL_RC_ACT].
        gcs_timeout_s: a GCS HEARTBEAT older than this blocks arming [COM_DL_LOSS_T] [s].
        rate_p, rate_i, rate_d: roll/pitch/yaw rate gains [N m s/rad, N m/rad, N m s^2/rad]
            (PX4 MC_*RATE_P/I/D, here in physical units).
        rate_int_limit_nm: integrator limit per axis [N m] [MC_*R_INT_LIM].
        torque_limit_nm: torque saturation per axis (roll, pitch, yaw) [N m].
        motor_time_constant_s: first-order lag of thrust and torque [s].
        attitude_gain_radps_per_rad: attitude P gain of the hold modes [1/s] [MC_ROLL_P].
        hold_position_p: position -> velocity gains (horizontal, vertical) [1/s]
            [MPC_XY_P, MPC_Z_P].
        hold_velocity_p, hold_velocity_i: velocity -> acceleration PI gains (horizontal,
            vertical) [1/s, 1/s^2] [MPC_XY_VEL_P_ACC, MPC_XY_VEL_I_ACC, MPC_Z_VEL_*_ACC].
        hold_speed_max_m_s: velocity setpoint limit of the hold (horizontal, vertical) [m/s]
            [MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP].
        hold_tilt_max_rad: tilt limit of the hold [rad] [MPC_TILTMAX_AIR].
        land_duration_s: thrust ramp from hover to zero during the land failsafe [s].
        imu_default_hz, imu_max_hz: HIGHRES_IMU default rate and cap [Hz] [IMU_INTEG_RATE].
        mag_hz: magnetometer sample rate [Hz], checked at each HIGHRES_IMU (so at most the
            IMU rate). 20 Hz by default: real PX4 magnetometers run at 50-100 Hz, but only
            the update rate of the heading reference matters downstream, every mag message
            costs a callback in imu_ingest and the estimator, and 20 Hz also exercises the
            consumers' handling of a mag slower than the IMU.
        attitude_hz: ATTITUDE / ATTITUDE_QUATERNION default rate [Hz].
        heartbeat_hz: HEARTBEAT rate [Hz]; timesync_hz: TIMESYNC request rate [Hz].
    """

    thrust_model: px4.ThrustModel
    hover_thrust_n: float
    instance: int = 0
    host: str = '127.0.0.1'
    listen_port: int | None = None
    remote_port: int | None = None
    system_id: int = 1
    component_id: int = 1
    fwdextsp: bool = True
    com_of_loss_t_s: float = 1.0
    offboard_loss_action: OffboardLossAction = OffboardLossAction.HOLD
    gcs_timeout_s: float = 10.0
    rate_p: tuple[float, float, float] = (0.30, 0.30, 0.50)
    rate_i: tuple[float, float, float] = (0.20, 0.20, 0.10)
    rate_d: tuple[float, float, float] = (0.003, 0.003, 0.0)
    rate_int_limit_nm: tuple[float, float, float] = (0.3, 0.3, 0.3)
    torque_limit_nm: tuple[float, float, float] = (1.0, 1.0, 0.5)
    motor_time_constant_s: float = 0.03
    attitude_gain_radps_per_rad: float = 6.0
    hold_position_p: tuple[float, float] = (0.95, 1.0)
    hold_velocity_p: tuple[float, float] = (1.8, 4.0)
    hold_velocity_i: tuple[float, float] = (0.4, 2.0)
    hold_speed_max_m_s: tuple[float, float] = (2.0, 1.0)
    hold_tilt_max_rad: float = math.radians(35.0)
    land_duration_s: float = 5.0
    imu_default_hz: float = 50.0
    imu_max_hz: float = 250.0
    mag_hz: float = 20.0
    attitude_hz: float = 50.0
    heartbeat_hz: float = 1.0
    timesync_hz: float = 1.0

    def __post_init__(self) -> None:
        owner = 'EmulatorConfig'
        if not isinstance(self.thrust_model, px4.ThrustModel):
            raise ValueError(f'{owner}.thrust_model={self.thrust_model!r} must be a ThrustModel')
        if not (math.isfinite(self.hover_thrust_n)
                and 0.0 < self.hover_thrust_n <= self.thrust_model.max_thrust_n):
            raise ValueError(f'{owner}.hover_thrust_n={self.hover_thrust_n} must be in '
                             f'(0, thrust_model.max_thrust_n={self.thrust_model.max_thrust_n}]')
        if not 0 <= self.instance <= 100:
            raise ValueError(f'{owner}.instance={self.instance} must be in 0..100')
        for name in ('listen_port', 'remote_port'):
            value = getattr(self, name)
            if value is not None and not 1 <= value <= 65535:
                raise ValueError(f'{owner}.{name}={value} must be in 1..65535')
        for name in ('system_id', 'component_id'):
            value = getattr(self, name)
            if not 1 <= value <= 255:
                raise ValueError(f'{owner}.{name}={value} must be in 1..255')
        for name in ('com_of_loss_t_s', 'gcs_timeout_s', 'motor_time_constant_s',
                     'attitude_gain_radps_per_rad', 'hold_tilt_max_rad', 'land_duration_s',
                     'imu_default_hz',
                     'imu_max_hz', 'mag_hz', 'attitude_hz', 'heartbeat_hz', 'timesync_hz'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{owner}.{name}={value} must be finite and > 0')
        if self.imu_default_hz > self.imu_max_hz:
            raise ValueError(f'{owner}.imu_default_hz={self.imu_default_hz} must not exceed '
                             f'imu_max_hz={self.imu_max_hz}')
        for name in ('rate_p', 'rate_i', 'rate_d', 'rate_int_limit_nm'):
            _triple(owner, name, getattr(self, name), 0.0)
        for name in ('hold_position_p', 'hold_velocity_p', 'hold_velocity_i',
                     'hold_speed_max_m_s'):
            value = getattr(self, name)
            if len(value) != 2 or not all(math.isfinite(v) and v >= 0.0 for v in value):
                raise ValueError(f'{owner}.{name}={value} must be 2 finite values >= 0')
        if self.hold_tilt_max_rad >= math.pi / 2.0:
            raise ValueError(f'{owner}.hold_tilt_max_rad={self.hold_tilt_max_rad} must be '
                             '< pi/2')
        _triple(owner, 'torque_limit_nm', self.torque_limit_nm, 1e-9)
        if self.offboard_loss_action not in tuple(OffboardLossAction):
            raise ValueError(f'{owner}.offboard_loss_action={self.offboard_loss_action} must be '
                             f'one of {[int(a) for a in OffboardLossAction]}')

    @property
    def bind_port(self) -> int:
        """UDP port bound: ``listen_port`` or 14580 + instance."""
        return self.listen_port if self.listen_port is not None else (
            SITL_OFFBOARD_BIND_PORT + self.instance)

    @property
    def send_port(self) -> int:
        """UDP port sent to before any packet arrived: ``remote_port`` or 14540 + instance."""
        return self.remote_port if self.remote_port is not None else (
            SITL_OFFBOARD_REMOTE_PORT + self.instance)


class RateController:
    """Body-rate PID in FRD with PX4's integrator rules.

    ``tau = P e + I_int - D d(omega)/dt`` with ``e = omega_sp - omega``; the integrator grows by
    ``k_i max(0, 1 - (e / 400 deg/s)^2) e dt`` unless the axis saturated in the direction of
    ``e`` on the previous step (anti-windup), and is clamped to ``rate_int_limit_nm``. A NaN
    setpoint axis is uncontrolled (zero torque, integrator reset), as in PX4.
    """

    def __init__(self, config: EmulatorConfig) -> None:
        self._kp = np.asarray(config.rate_p, dtype=float)
        self._ki = np.asarray(config.rate_i, dtype=float)
        self._kd = np.asarray(config.rate_d, dtype=float)
        self._int_limit = np.asarray(config.rate_int_limit_nm, dtype=float)
        self._limit = np.asarray(config.torque_limit_nm, dtype=float)
        self.integral_nm = np.zeros(3)
        self._previous_rate: np.ndarray | None = None
        self._saturation = np.zeros(3)

    def reset(self) -> None:
        """Zero the integrator and the derivative memory."""
        self.integral_nm = np.zeros(3)
        self._previous_rate = None
        self._saturation = np.zeros(3)

    def update(self, rate_sp_frd: np.ndarray, rate_frd: np.ndarray, dt_s: float) -> np.ndarray:
        """Torque FRD [N m] for the setpoint and measured rates FRD [rad/s]."""
        controlled = np.isfinite(rate_sp_frd)
        error = np.where(controlled, np.nan_to_num(rate_sp_frd) - rate_frd, 0.0)
        if self._previous_rate is None or dt_s <= 0.0:
            rate_derivative = np.zeros(3)
        else:
            rate_derivative = (rate_frd - self._previous_rate) / dt_s
        self._previous_rate = np.asarray(rate_frd, dtype=float).copy()
        if dt_s > 0.0:
            i_factor = np.clip(1.0 - (error / _RATE_I_REFERENCE_RADPS) ** 2, 0.0, 1.0)
            winding = np.sign(error) * self._saturation > 0.0
            growth = np.where(winding, 0.0, self._ki * i_factor * error * dt_s)
            self.integral_nm = np.clip(self.integral_nm + growth, -self._int_limit,
                                       self._int_limit)
        self.integral_nm = np.where(controlled, self.integral_nm, 0.0)
        raw = self._kp * error + self.integral_nm - self._kd * rate_derivative
        torque = np.clip(raw, -self._limit, self._limit)
        self._saturation = np.sign(raw - torque)
        return np.where(controlled, torque, 0.0)


class PositionHold:
    """PX4's multicopter position hold, the cascade of its position controller.

    The hold point is the position where the hold began (:meth:`reset` forgets it). Per axis
    (horizontal gains on x, y, vertical on z, ENU): ``v_sp = K_p (p_hold - p)`` limited to the
    hold speeds, ``a_sp = K_v (v_sp - v) + K_i int (v_sp - v) dt`` (the integrator bounded to
    the accelerations the tilt limit and the weight allow), the thrust vector
    ``F = T_hover (a_sp / g + e_z)`` with its tilt limited to ``hold_tilt_max_rad``; the
    collective thrust is ``F`` projected on the current body ``z`` (as PX4 does), and the
    body rates turn the body ``z`` towards ``F`` with the attitude gain, yaw rate zero.
    """

    def __init__(self, config: EmulatorConfig) -> None:
        self._config = config
        xy_p, z_p = config.hold_position_p
        self._kp = np.array([xy_p, xy_p, z_p])
        xy_v, z_v = config.hold_velocity_p
        self._kv = np.array([xy_v, xy_v, z_v])
        xy_i, z_i = config.hold_velocity_i
        self._ki = np.array([xy_i, xy_i, z_i])
        tilt_acc = HOLD_GRAVITY_M_S2 * math.tan(config.hold_tilt_max_rad)
        self._integral_limit = np.array([tilt_acc, tilt_acc, 0.5 * HOLD_GRAVITY_M_S2])
        self.target_enu: np.ndarray | None = None
        self.integral_m_s2 = np.zeros(3)

    def reset(self) -> None:
        """Forget the hold point and the integrator (a new hold starts where it is)."""
        self.target_enu = None
        self.integral_m_s2 = np.zeros(3)

    def update(self, position_enu: np.ndarray, velocity_enu: np.ndarray,
               rotation_enu_flu: np.ndarray, dt_s: float) -> tuple[np.ndarray, float]:
        """Rates FRD [rad/s] and collective thrust [N] that hold the hold point."""
        config = self._config
        position = np.asarray(position_enu, dtype=float)
        if self.target_enu is None:
            self.target_enu = position.copy()
        velocity_sp = self._kp * (self.target_enu - position)
        xy_max, z_max = config.hold_speed_max_m_s
        horizontal = math.hypot(velocity_sp[0], velocity_sp[1])
        if horizontal > xy_max:
            velocity_sp[:2] *= xy_max / horizontal
        velocity_sp[2] = min(max(velocity_sp[2], -z_max), z_max)
        velocity_error = velocity_sp - np.asarray(velocity_enu, dtype=float)
        self.integral_m_s2 = np.clip(self.integral_m_s2 + self._ki * velocity_error * dt_s,
                                     -self._integral_limit, self._integral_limit)
        acceleration = self._kv * velocity_error + self.integral_m_s2
        force = config.hover_thrust_n * (acceleration / HOLD_GRAVITY_M_S2 + frames.E3)
        force[2] = max(force[2], 0.1 * config.hover_thrust_n)
        lateral = math.hypot(force[0], force[1])
        lateral_max = force[2] * math.tan(config.hold_tilt_max_rad)
        if lateral > lateral_max:
            force[:2] *= lateral_max / lateral
        z_body = rotation_enu_flu[:, 2]
        thrust = float(force @ z_body)
        axis_flu = rotation_enu_flu.T @ np.cross(z_body, force / np.linalg.norm(force))
        rates_flu = config.attitude_gain_radps_per_rad * axis_flu
        rates_flu[2] = 0.0
        return frames.vector_flu_to_frd(rates_flu), thrust


@dataclass(frozen=True)
class ReceivedSetpoint:
    """The last SET_ATTITUDE_TARGET the emulator took, with its arrival time [s]."""

    time_s: float
    setpoint: px4.Px4RatesSetpoint


@dataclass
class EmulatorCounters:
    """What the emulator has seen (for tests and diagnostics)."""

    rx_messages: int = 0
    rx_bad_packets: int = 0
    setpoints_accepted: int = 0
    setpoints_wrong_target: int = 0
    setpoints_attitude_path: int = 0
    setpoints_ignored_fwdextsp: int = 0
    commands: int = 0
    acks_sent: dict[int, list[int]] = field(default_factory=dict)
    highres_imu_sent: int = 0
    mag_samples_sent: int = 0
    failsafes: int = 0


@dataclass
class _Stream:
    interval_s: float | None
    next_s: float = -math.inf

    def due(self, now_s: float) -> bool:
        if self.interval_s is None or now_s < self.next_s:
            return False
        self.next_s = (now_s + self.interval_s if now_s - self.next_s > self.interval_s
                       else self.next_s + self.interval_s)
        return True


#: Largest rate difference [fraction] of the autopilot clock against the wall clock it is
#: disciplined to (:class:`Px4Emulator`): IMU stamp intervals stay within 10 % of the sample
#: period, and a 0.1 s lag of the simulator is absorbed in 1 s.
CLOCK_SLEW_FRACTION = 0.1
#: A lag of the autopilot clock behind the wall clock beyond this is stepped forward [s].
CLOCK_STEP_S = 0.5


class Px4Emulator:
    """PX4-like MAVLink autopilot flying a :class:`VehicleIO` (see the module docstring)."""

    def __init__(self, config: EmulatorConfig, vehicle: VehicleIO,
                 clock: Callable[[], float] | None = None) -> None:
        """Bind the MAVLink endpoint; ``clock`` is the wall clock the autopilot follows.

        ``clock`` [s] (e.g. ``time.monotonic``): the autopilot's own clock is disciplined
        to it; ``None``: the autopilot clock is the time ``t_s`` passed to :meth:`step`
        (deterministic, for lock-step simulation).

        The autopilot clock stamps ``time_usec`` / ``time_boot_ms`` and answers TIMESYNC. A
        real autopilot's clock runs at wall-clock rate whatever the plant does; a real-time
        simulator that runs slightly slower than real time (or drops behind and
        resynchronises) would otherwise give a clock that drifts against the companion's,
        and every TIMESYNC update would step the bridge's mapped IMU stamps. Stamping with
        ``clock()`` itself would instead copy the simulator's scheduling jitter (samples
        emitted in a catch-up burst 0.1 ms apart). So the autopilot clock advances with the
        simulated time and is steered towards ``clock()`` at most
        :data:`CLOCK_SLEW_FRACTION` faster or slower (a lag beyond :data:`CLOCK_STEP_S` is
        stepped forward at once; the clock never steps back).
        """
        self.config = config
        self.vehicle = vehicle
        self._clock = clock
        self._boot_clock_s: float | None = None
        self._autopilot_s = 0.0
        self._codec = px4.MavlinkCodec(config.system_id, config.component_id)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((config.host, config.bind_port))
        self._sock.setblocking(False)
        self._remote = (config.host, config.send_port)
        self.counters = EmulatorCounters()
        self.rate_controller = RateController(config)
        self.position_hold = PositionHold(config)
        self.armed = False
        self.main_mode = int(px4.Px4MainMode.POSCTL)
        self.sub_mode = 0
        self.failsafe_active = False
        self.failsafe_time_s: float | None = None
        self.last_setpoint: ReceivedSetpoint | None = None
        self.last_offboard_signal_s = -math.inf
        self.last_gcs_heartbeat_s = -math.inf
        self.thrust_n = 0.0
        self.torque_frd_nm = np.zeros(3)
        self.timesync_offset_ns: int | None = None
        self._statustext_id = 0
        self._boot_s: float | None = None
        self._previous_s: float | None = None
        self._land_start_s = 0.0
        self._streams: dict[int, _Stream] = {}
        self._heartbeat = _Stream(1.0 / config.heartbeat_hz)
        self._timesync = _Stream(1.0 / config.timesync_hz)
        self._magnetometer = _Stream(1.0 / config.mag_hz)
        self._mag_flu_tesla = np.zeros(3)
        self._reset_streams()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._dispatch: dict[str, Callable[[Any, float], None]] = {
            'HEARTBEAT': self._on_heartbeat,
            'COMMAND_LONG': self._on_command_long,
            'SET_ATTITUDE_TARGET': self._on_set_attitude_target,
            'TIMESYNC': self._on_timesync,
        }

    # --- lifecycle ----------------------------------------------------------------------------

    @property
    def port(self) -> int:
        """UDP port bound."""
        return int(self._sock.getsockname()[1])

    def start(self, rate_hz: float = 500.0,
              on_step: Callable[[float, float], None] | None = None) -> None:
        """Run :meth:`step` in a thread on ``time.monotonic`` at ``rate_hz``.

        ``on_step(t_s, dt_s)`` is called after each step (e.g. to integrate a test plant).
        """
        if self._thread is not None:
            raise RuntimeError('Px4Emulator.start: already running')
        if not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f'Px4Emulator.start: rate_hz={rate_hz} must be finite and > 0')
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(rate_hz, on_step),
                                        name='px4_emulator', daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread started by :meth:`start` (no-op otherwise)."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._thread = None

    def close(self) -> None:
        """Stop and release the socket."""
        self.stop()
        self._sock.close()

    def _run(self, rate_hz: float, on_step: Callable[[float, float], None] | None) -> None:
        period = 1.0 / rate_hz
        next_s = time.monotonic()
        previous = next_s
        while not self._stop.is_set():
            now = time.monotonic()
            self.step(now)
            if on_step is not None:
                on_step(now, now - previous)
            previous = now
            # Absolute deadlines keep the average rate even when one sleep overshoots.
            next_s += period
            delay = next_s - time.monotonic()
            if delay > 0.0:
                time.sleep(delay)
            else:
                next_s = time.monotonic()

    # --- one step -----------------------------------------------------------------------------

    def step(self, t_s: float) -> None:
        """Receive, run the failsafe logic and the rate loop, actuate, send telemetry."""
        if self._boot_s is None:
            self._boot_s = t_s
            if self._clock is not None:
                self._boot_clock_s = self._clock()
        dt_s = 0.0 if self._previous_s is None else max(0.0, t_s - self._previous_s)
        self._previous_s = t_s
        if self._clock is not None:
            self._discipline_clock(dt_s)
        self._receive(t_s)
        self._check_offboard_loss(t_s)
        self._control(t_s, dt_s)
        self._send_telemetry(t_s)

    def time_boot_ms(self, t_s: float) -> int:
        """Emulator time since boot [ms]."""
        return int(self._since_boot_s(t_s) * 1e3) & 0xFFFFFFFF

    def _discipline_clock(self, dt_s: float) -> None:
        self._autopilot_s += dt_s
        error_s = (self._clock() - self._boot_clock_s) - self._autopilot_s
        if error_s > CLOCK_STEP_S:
            self._autopilot_s += error_s
        else:
            slew_s = CLOCK_SLEW_FRACTION * dt_s
            self._autopilot_s += min(max(error_s, -slew_s), slew_s)

    def _since_boot_s(self, t_s: float) -> float:
        if self._boot_s is None:
            return 0.0
        if self._clock is not None:
            return self._autopilot_s
        return t_s - self._boot_s

    def _receive(self, t_s: float) -> None:
        while True:
            try:
                data, address = self._sock.recvfrom(_UDP_MAX_PACKET)
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                    raise
                return
            result = self._codec.decode(data, datagram=True)
            self.counters.rx_bad_packets += result.bad_packets
            if result.messages:
                # PX4 replies to whoever talks to it on this link.
                self._remote = address
            for msg in result.messages:
                self.counters.rx_messages += 1
                if msg.get_srcSystem() == self.config.system_id:
                    continue
                handler = self._dispatch.get(msg.get_type())
                if handler is not None:
                    handler(msg, t_s)

    def _offboard_signal_ok(self, t_s: float) -> bool:
        return t_s - self.last_offboard_signal_s <= self.config.com_of_loss_t_s

    def _check_offboard_loss(self, t_s: float) -> None:
        if (not self.armed or self.main_mode != px4.Px4MainMode.OFFBOARD
                or self._offboard_signal_ok(t_s)):
            return
        action = self.config.offboard_loss_action
        self.failsafe_active = True
        self.failsafe_time_s = t_s
        self.counters.failsafes += 1
        if action is OffboardLossAction.HOLD:
            self._set_mode(px4.Px4MainMode.AUTO, px4.Px4AutoSubMode.LOITER)
            what = 'holding'
        elif action is OffboardLossAction.LAND:
            self._set_mode(px4.Px4MainMode.AUTO, px4.Px4AutoSubMode.LAND)
            self._land_start_s = t_s
            what = 'landing'
        else:
            self._disarm()
            what = 'disarming'
        self._statustext(px4.MavSeverity.CRITICAL,
                         f'Failsafe activated: no offboard signal, {what}')

    def _control(self, t_s: float, dt_s: float) -> None:
        rotation_enu_flu, omega_flu = self.vehicle.attitude_enu_flu()
        omega_frd = frames.vector_flu_to_frd(omega_flu)
        if not self.armed:
            self.rate_controller.reset()
            thrust_cmd, torque_cmd = 0.0, np.zeros(3)
        else:
            rate_sp_frd, thrust_cmd = self._rate_setpoint(t_s, dt_s, rotation_enu_flu)
            torque_cmd = self.rate_controller.update(rate_sp_frd, omega_frd, dt_s)
        thrust_cmd = min(max(thrust_cmd, 0.0), self.config.thrust_model.max_thrust_n)
        # Exact discretization of the first-order motor lag over dt.
        alpha = 1.0 - math.exp(-dt_s / self.config.motor_time_constant_s)
        self.thrust_n += alpha * (thrust_cmd - self.thrust_n)
        self.torque_frd_nm = self.torque_frd_nm + alpha * (torque_cmd - self.torque_frd_nm)
        self.vehicle.apply(self.thrust_n, frames.vector_frd_to_flu(self.torque_frd_nm))

    def _rate_setpoint(self, t_s: float, dt_s: float,
                       rotation_enu_flu: np.ndarray) -> tuple[np.ndarray, float]:
        """Rates FRD [rad/s] and thrust [N] the current mode asks for."""
        if self.main_mode == px4.Px4MainMode.OFFBOARD and self.last_setpoint is not None:
            sp = self.last_setpoint.setpoint
            thrust = 0.0 if math.isnan(sp.thrust_n) else sp.thrust_n
            return sp.omega_frd_radps, thrust
        landing = (self.main_mode == px4.Px4MainMode.AUTO
                   and self.sub_mode == px4.Px4AutoSubMode.LAND)
        if self.main_mode in (px4.Px4MainMode.AUTO, px4.Px4MainMode.POSCTL) and not landing:
            position, velocity = self.vehicle.position_velocity_enu()
            return self.position_hold.update(position, velocity, rotation_enu_flu, dt_s)
        _, pitch, roll = frames.euler_zyx_from_rotation(
            frames.rotation_enu_flu_to_ned_frd(rotation_enu_flu))
        gain = self.config.attitude_gain_radps_per_rad
        # Small-angle level hold: Euler-angle rates ~ body rates near level.
        rate_sp = np.array([-gain * roll, -gain * pitch, 0.0])
        tilt_cos = max(math.cos(roll) * math.cos(pitch), 0.5)
        thrust = self.config.hover_thrust_n / tilt_cos
        if landing:
            remaining = 1.0 - (t_s - self._land_start_s) / self.config.land_duration_s
            if remaining <= 0.0:
                self._disarm()
                self._statustext(px4.MavSeverity.INFO, 'Landing complete, disarmed')
                return rate_sp, 0.0
            thrust *= remaining
        return rate_sp, thrust

    # --- handlers -----------------------------------------------------------------------------

    def _on_heartbeat(self, msg: Any, t_s: float) -> None:
        if int(msg.type) == px4.MAV_TYPE_GCS:
            self.last_gcs_heartbeat_s = t_s

    def _on_set_attitude_target(self, msg: Any, t_s: float) -> None:
        if not self.config.fwdextsp:
            self.counters.setpoints_ignored_fwdextsp += 1
            return
        fields = px4.AttitudeTargetFields.from_message(msg)
        sp = px4.rates_thrust_from_attitude_target(
            fields, self.config.thrust_model, self.config.system_id, self.config.component_id)
        if not sp.accepted:
            self.counters.setpoints_wrong_target += 1
            return
        if not sp.rates_path:
            self.counters.setpoints_attitude_path += 1
            return
        self.counters.setpoints_accepted += 1
        self.last_setpoint = ReceivedSetpoint(time_s=t_s, setpoint=sp)
        if sp.offboard_signal:
            self.last_offboard_signal_s = t_s

    def _on_timesync(self, msg: Any, t_s: float) -> None:
        now_ns = int(self._since_boot_s(t_s) * 1e9)
        if int(msg.tc1) == 0:
            self._send(self._codec.mav.timesync_encode(now_ns, int(msg.ts1)))
        else:
            self.timesync_offset_ns = px4.timesync_offset_ns(int(msg.ts1), int(msg.tc1), now_ns)

    def _on_command_long(self, msg: Any, t_s: float) -> None:
        if int(msg.target_system) not in (0, self.config.system_id) or int(
                msg.target_component) not in (0, self.config.component_id):
            return
        self.counters.commands += 1
        command = int(msg.command)
        if command == px4.MAV_CMD_DO_SET_MODE:
            result = self._command_set_mode(msg, t_s)
        elif command == px4.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._command_arm(msg, t_s)
        elif command == px4.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._command_message_interval(msg)
        else:
            result = px4.MavResult.UNSUPPORTED
        self.counters.acks_sent.setdefault(command, []).append(int(result))
        self._send(self._codec.mav.command_ack_encode(
            command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _command_set_mode(self, msg: Any, t_s: float) -> px4.MavResult:
        if not int(msg.param1) & px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return px4.MavResult.DENIED
        main_mode, sub_mode = int(msg.param2), int(msg.param3)
        if main_mode == px4.Px4MainMode.OFFBOARD:
            if not self._offboard_signal_ok(t_s):
                self._statustext(px4.MavSeverity.CRITICAL,
                                 'Switching to Offboard is currently not available')
                return px4.MavResult.TEMPORARILY_REJECTED
            self._set_mode(px4.Px4MainMode.OFFBOARD, 0)
            self.failsafe_active = False
            return px4.MavResult.ACCEPTED
        if main_mode == px4.Px4MainMode.POSCTL:
            self._set_mode(px4.Px4MainMode.POSCTL, 0)
            return px4.MavResult.ACCEPTED
        auto_modes = (px4.Px4AutoSubMode.LOITER, px4.Px4AutoSubMode.LAND)
        if main_mode == px4.Px4MainMode.AUTO and sub_mode in auto_modes:
            self._set_mode(px4.Px4MainMode.AUTO, sub_mode)
            self._land_start_s = t_s
            return px4.MavResult.ACCEPTED
        self._statustext(px4.MavSeverity.WARNING,
                         f'Emulator: mode {main_mode}.{sub_mode} is not emulated')
        return px4.MavResult.DENIED

    def _command_arm(self, msg: Any, t_s: float) -> px4.MavResult:
        if msg.param1 == 0.0:
            self._disarm()
            return px4.MavResult.ACCEPTED
        if msg.param1 != 1.0:
            return px4.MavResult.DENIED
        if self.armed:
            return px4.MavResult.ACCEPTED
        if t_s - self.last_gcs_heartbeat_s > self.config.gcs_timeout_s:
            self._statustext(px4.MavSeverity.CRITICAL,
                             'Arming denied: No connection to the ground control station')
            return px4.MavResult.TEMPORARILY_REJECTED
        if self.main_mode == px4.Px4MainMode.OFFBOARD and not self._offboard_signal_ok(t_s):
            self._statustext(px4.MavSeverity.CRITICAL, 'Arming denied: no offboard signal')
            return px4.MavResult.TEMPORARILY_REJECTED
        self.armed = True
        self.failsafe_active = False
        return px4.MavResult.ACCEPTED

    def _command_message_interval(self, msg: Any) -> px4.MavResult:
        msg_id = int(msg.param1)
        if msg_id not in self._streams:
            return px4.MavResult.UNSUPPORTED
        interval_us = float(msg.param2)
        if interval_us == px4.MESSAGE_INTERVAL_DEFAULT_US:
            interval_s = self._default_interval_s(msg_id)
        elif interval_us < 0.0:
            interval_s = None
        else:
            cap_s = 1.0 / self.config.imu_max_hz if msg_id == px4.MSG_ID_HIGHRES_IMU else 0.0
            interval_s = max(interval_us * 1e-6, cap_s)
        self._streams[msg_id] = _Stream(interval_s)
        return px4.MavResult.ACCEPTED

    # --- sending ------------------------------------------------------------------------------

    def stream_interval_s(self, msg_id: int) -> float | None:
        """Current interval of a telemetry stream [s] (None when off)."""
        return self._streams[msg_id].interval_s

    def _default_interval_s(self, msg_id: int) -> float:
        if msg_id == px4.MSG_ID_HIGHRES_IMU:
            return 1.0 / self.config.imu_default_hz
        return 1.0 / self.config.attitude_hz

    def _reset_streams(self) -> None:
        self._streams = {msg_id: _Stream(self._default_interval_s(msg_id)) for msg_id in
                         (px4.MSG_ID_HIGHRES_IMU, px4.MSG_ID_ATTITUDE,
                          px4.MSG_ID_ATTITUDE_QUATERNION)}

    def _set_mode(self, main_mode: int, sub_mode: int) -> None:
        if (int(main_mode), int(sub_mode)) != (self.main_mode, self.sub_mode):
            self.position_hold.reset()
        self.main_mode, self.sub_mode = int(main_mode), int(sub_mode)

    def _disarm(self) -> None:
        self.armed = False
        self.rate_controller.reset()
        self.position_hold.reset()

    def _send_telemetry(self, t_s: float) -> None:
        mav = self._codec.mav
        if self._heartbeat.due(t_s):
            base_mode = px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                px4.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            status = (px4.MAV_STATE_CRITICAL if self.failsafe_active else
                      px4.MAV_STATE_ACTIVE if self.armed else px4.MAV_STATE_STANDBY)
            self._send(mav.heartbeat_encode(
                px4.MAV_TYPE_QUADROTOR, px4.MAV_AUTOPILOT_PX4, base_mode,
                px4.px4_custom_mode(self.main_mode, self.sub_mode), status, 3))
        if self._timesync.due(t_s):
            self._send(mav.timesync_encode(0, int(self._since_boot_s(t_s) * 1e9)))
        if self._streams[px4.MSG_ID_HIGHRES_IMU].due(t_s):
            # The vehicle is sampled every time (its noise sequence does not depend on
            # mag_hz); the magnetometer keeps its last sample between its own updates.
            force_flu, gyro_flu, mag_flu = self.vehicle.imu_flu()
            mag_updated = self._magnetometer.due(t_s)
            if mag_updated:
                self._mag_flu_tesla = np.asarray(mag_flu, dtype=float).copy()
                self.counters.mag_samples_sent += 1
            fields = px4.highres_imu_fields_from_flu(
                int(self._since_boot_s(t_s) * 1e6), force_flu, gyro_flu, self._mag_flu_tesla,
                mag_updated)
            self._send(mav.highres_imu_encode(**fields))
            self.counters.highres_imu_sent += 1
        attitude_due = self._streams[px4.MSG_ID_ATTITUDE].due(t_s)
        quaternion_due = self._streams[px4.MSG_ID_ATTITUDE_QUATERNION].due(t_s)
        if attitude_due or quaternion_due:
            rotation_enu_flu, omega_flu = self.vehicle.attitude_enu_flu()
            r_ned_frd = frames.rotation_enu_flu_to_ned_frd(rotation_enu_flu)
            omega_frd = frames.vector_flu_to_frd(omega_flu)
            time_ms = self.time_boot_ms(t_s)
            if attitude_due:
                yaw, pitch, roll = frames.euler_zyx_from_rotation(r_ned_frd)
                self._send(mav.attitude_encode(time_ms, roll, pitch, yaw, *omega_frd))
            if quaternion_due:
                q = frames.quaternion_wxyz_from_xyzw(
                    frames.quaternion_xyzw_from_rotation(r_ned_frd))
                self._send(mav.attitude_quaternion_encode(time_ms, *q, *omega_frd,
                                                          [0.0, 0.0, 0.0, 0.0]))

    def _statustext(self, severity: int, text: str) -> None:
        chunks = px4.statustext_chunks(text)
        text_id = 0
        if len(chunks) > 1:
            self._statustext_id = self._statustext_id % 0xFFFF + 1
            text_id = self._statustext_id
        for seq, chunk in enumerate(chunks):
            self._send(self._codec.mav.statustext_encode(
                int(severity), chunk.encode('ascii', 'replace'), text_id, seq))

    def _send(self, msg: Any) -> None:
        try:
            self._sock.sendto(self._codec.pack(msg), self._remote)
        except OSError:
            # Nobody listening yet (ICMP port unreachable) is normal for UDP telemetry.
            pass
