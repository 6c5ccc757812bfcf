"""MAVLink protocol facts for PX4 offboard control with thrust + body rates (no ROS).

Everything here follows ``docs/mavlink.md`` ("What PX4 requires") and the MAVLink ``common.xml``
definitions shipped with pymavlink (``pymavlink.dialects.v20.common``); the tests check the
numeric constants against that module. Frame conversions (FLU <-> FRD, ENU <-> NED) go
through :mod:`tethered_uav_ros.core.frames` only.

Contents:

- named protocol numbers (message ids, commands, PX4 custom modes, type-mask bits, results);
- :class:`ThrustModel`: collective thrust in newtons <-> PX4's normalized thrust in ``[0, 1]``;
- the SET_ATTITUDE_TARGET encoding the bridge sends and the decoding PX4 applies;
- HIGHRES_IMU in FRD / gauss <-> SI values;
- :class:`MavlinkCodec`: MAVLink 2 packing and robust datagram parsing shared by the bridge
  and the emulator.
"""

from __future__ import annotations

from dataclasses import dataclass
import enum
import math
import struct
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from tethered_uav_ros.core import frames

# --- message ids (common.xml) -------------------------------------------------------------
MSG_ID_HEARTBEAT = 0
MSG_ID_ATTITUDE = 30
MSG_ID_ATTITUDE_QUATERNION = 31
MSG_ID_COMMAND_LONG = 76
MSG_ID_COMMAND_ACK = 77
MSG_ID_SET_ATTITUDE_TARGET = 82
MSG_ID_ATTITUDE_TARGET = 83
MSG_ID_HIGHRES_IMU = 105
MSG_ID_TIMESYNC = 111
MSG_ID_STATUSTEXT = 253

# --- commands (MAV_CMD) -------------------------------------------------------------------
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511

# --- heartbeat fields ---------------------------------------------------------------------
MAV_TYPE_GENERIC = 0
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_PX4 = 12
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_CRITICAL = 5

#: MAV_CMD_DO_SET_MODE param1: "custom mode enabled" (the PX4 main mode is in param2).
DO_SET_MODE_PARAM1_CUSTOM = float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
#: SET_MESSAGE_INTERVAL param2 values with a special meaning [us].
MESSAGE_INTERVAL_DISABLE_US = -1.0
MESSAGE_INTERVAL_DEFAULT_US = 0.0

# --- SET_ATTITUDE_TARGET type_mask bits (ATTITUDE_TARGET_TYPEMASK) -------------------------
TYPEMASK_BODY_ROLL_RATE_IGNORE = 1
TYPEMASK_BODY_PITCH_RATE_IGNORE = 2
TYPEMASK_BODY_YAW_RATE_IGNORE = 4
#: Newer common.xml (thrust_body extension); not present in every pymavlink release.
TYPEMASK_THRUST_BODY_SET = 32
TYPEMASK_THROTTLE_IGNORE = 64
TYPEMASK_ATTITUDE_IGNORE = 128
#: What the bridge sends: attitude ignored, all three rates and the thrust used.
TYPEMASK_RATES_AND_THRUST = TYPEMASK_ATTITUDE_IGNORE
#: The identity quaternion [w, x, y, z] sent in the (unread) ``q`` field.
Q_IDENTITY_WXYZ = (1.0, 0.0, 0.0, 0.0)

# --- HIGHRES_IMU fields_updated bits -------------------------------------------------------
# PX4 sets each sensor's three bits together, in the message that carries a new sample of it:
# accel and gyro in every message, the magnetometer only at its own (slower) rate.
HIGHRES_IMU_UPDATED_ACCEL = 0b000000111
HIGHRES_IMU_UPDATED_GYRO = 0b000111000
HIGHRES_IMU_UPDATED_MAG = 0b111000000

#: 1 gauss = 1e-4 tesla (HIGHRES_IMU carries the magnetic field in gauss).
TESLA_PER_GAUSS = 1e-4

#: STATUSTEXT carries at most 50 characters per chunk.
STATUSTEXT_MAX_CHARS = 50

#: Passed as MAV_CMD_COMPONENT_ARM_DISARM param2 it forces arming on some autopilots; PX4 does
#: not skip its preflight checks for commands arriving over MAVLink, so the bridge never
#: relies on it.
ARM_FORCE_MAGIC = 21196.0


class MavResult(enum.IntEnum):
    """COMMAND_ACK ``result`` (MAV_RESULT)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class MavSeverity(enum.IntEnum):
    """STATUSTEXT ``severity`` (MAV_SEVERITY, RFC-5424 levels)."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


class Px4MainMode(enum.IntEnum):
    """PX4 main modes (``px4_custom_mode.h``), carried in ``custom_mode`` bits 16..23."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class Px4AutoSubMode(enum.IntEnum):
    """PX4 sub modes of ``AUTO`` (``px4_custom_mode.h``), in ``custom_mode`` bits 24..31."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT ``custom_mode`` of a PX4 mode: ``main_mode << 16 | sub_mode << 24``."""
    if not 0 <= main_mode <= 0xFF:
        raise ValueError(f'main_mode={main_mode} must be in 0..255')
    if not 0 <= sub_mode <= 0xFF:
        raise ValueError(f'sub_mode={sub_mode} must be in 0..255')
    return (main_mode << 16) | (sub_mode << 24)


def px4_main_mode(custom_mode: int) -> int:
    """PX4 main mode of a HEARTBEAT ``custom_mode``: ``(custom_mode >> 16) & 0xFF``."""
    return (int(custom_mode) >> 16) & 0xFF


def px4_sub_mode(custom_mode: int) -> int:
    """PX4 sub mode of a HEARTBEAT ``custom_mode``: ``(custom_mode >> 24) & 0xFF``."""
    return (int(custom_mode) >> 24) & 0xFF


def message_interval_us(rate_hz: float) -> float:
    """SET_MESSAGE_INTERVAL param2 for a rate: ``1e6 / rate`` [us]; ``rate <= 0`` disables."""
    if not math.isfinite(rate_hz):
        raise ValueError(f'rate_hz={rate_hz} must be finite')
    if rate_hz <= 0.0:
        return MESSAGE_INTERVAL_DISABLE_US
    return 1e6 / rate_hz


@dataclass(frozen=True)
class ThrustModel:
    """Collective thrust [N] <-> PX4 normalized thrust ``u`` in ``[0, 1]``.

    PX4's ``THR_MDL_FAC`` form: ``f / f_max = fac u^2 + (1 - fac) u``, with ``f_max`` the
    collective thrust at full throttle (``max_thrust_n``). ``fac = 0`` is linear, ``fac = 1``
    purely quadratic (thrust ~ rotor speed squared with speed ~ throttle).

    Attributes:
        max_thrust_n: collective thrust at ``u = 1`` [N], finite and > 0.
        fac: thrust-model factor, in ``[0, 1]``.
    """

    max_thrust_n: float
    fac: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_thrust_n) and self.max_thrust_n > 0.0):
            raise ValueError(
                f'ThrustModel.max_thrust_n={self.max_thrust_n} must be finite and > 0')
        if not (math.isfinite(self.fac) and 0.0 <= self.fac <= 1.0):
            raise ValueError(f'ThrustModel.fac={self.fac} must be in [0, 1]')

    def newtons_from_normalized(self, normalized: float) -> tuple[float, bool]:
        """``(f [N], clamped)``: ``u`` is clamped to ``[0, 1]`` first; ``clamped`` says so."""
        if not math.isfinite(normalized):
            raise ValueError(f'normalized thrust {normalized} must be finite')
        u = min(max(float(normalized), 0.0), 1.0)
        ratio = self.fac * u * u + (1.0 - self.fac) * u
        return self.max_thrust_n * ratio, u != normalized

    def normalized_from_newtons(self, thrust_n: float) -> tuple[float, bool]:
        """``(u, clamped)``: exact inverse of :meth:`newtons_from_normalized` on ``[0, f_max]``.

        Solves ``fac u^2 + (1 - fac) u - r = 0`` with ``r = f / f_max`` clamped to ``[0, 1]``
        using the cancellation-free root ``u = 2 r / ((1 - fac) + sqrt((1 - fac)^2 + 4 fac r))``
        (valid for every ``fac`` in ``[0, 1]``, including the linear case ``fac = 0``).
        """
        if not math.isfinite(thrust_n):
            raise ValueError(f'thrust_n={thrust_n} must be finite')
        ratio = float(thrust_n) / self.max_thrust_n
        r = min(max(ratio, 0.0), 1.0)
        if r == 0.0:
            return 0.0, r != ratio
        b = 1.0 - self.fac
        u = 2.0 * r / (b + math.sqrt(b * b + 4.0 * self.fac * r))
        return min(u, 1.0), r != ratio


@dataclass(frozen=True)
class AttitudeTargetFields:
    """The fields of SET_ATTITUDE_TARGET (id 82), as on the wire.

    Attributes:
        time_boot_ms: sender's time since boot [ms] (PX4 does not read it).
        target_system, target_component: addressee ids (PX4 accepts its own or 0).
        type_mask: ATTITUDE_TARGET_TYPEMASK bits.
        q_wxyz: attitude LOCAL_NED -> BODY_FRD ``[w, x, y, z]`` (unread with bit 128).
        body_roll_rate, body_pitch_rate, body_yaw_rate: body rates FRD [rad/s].
        thrust: normalized collective thrust (0..1 for multicopters).
    """

    time_boot_ms: int
    target_system: int
    target_component: int
    type_mask: int
    q_wxyz: tuple[float, float, float, float]
    body_roll_rate: float
    body_pitch_rate: float
    body_yaw_rate: float
    thrust: float

    def __post_init__(self) -> None:
        for name in ('target_system', 'target_component'):
            value = getattr(self, name)
            if not 0 <= value <= 255:
                raise ValueError(f'AttitudeTargetFields.{name}={value} must be in 0..255')
        if not 0 <= self.type_mask <= 255:
            raise ValueError(f'AttitudeTargetFields.type_mask={self.type_mask} must be in 0..255')
        if len(self.q_wxyz) != 4:
            raise ValueError(f'AttitudeTargetFields.q_wxyz={self.q_wxyz} must have 4 entries')

    @classmethod
    def from_message(cls, msg: Any) -> AttitudeTargetFields:
        """Read the fields of a decoded pymavlink SET_ATTITUDE_TARGET message."""
        return cls(
            time_boot_ms=int(msg.time_boot_ms), target_system=int(msg.target_system),
            target_component=int(msg.target_component), type_mask=int(msg.type_mask),
            q_wxyz=tuple(float(v) for v in msg.q), body_roll_rate=float(msg.body_roll_rate),
            body_pitch_rate=float(msg.body_pitch_rate),
            body_yaw_rate=float(msg.body_yaw_rate), thrust=float(msg.thrust))


def attitude_target_from_rates_thrust(
        omega_flu_radps: np.ndarray, thrust_n: float, thrust_model: ThrustModel,
        target_system: int = 1, target_component: int = 1,
        time_boot_ms: int = 0) -> tuple[AttitudeTargetFields, bool]:
    """SET_ATTITUDE_TARGET for body rates FLU [rad/s] and collective thrust [N].

    ``type_mask = 128`` (attitude ignored, rates and thrust used), ``q = [1, 0, 0, 0]``,
    rates FLU -> FRD ``(p, -q, -r)`` through :func:`frames.vector_flu_to_frd` and thrust
    normalized and clamped to ``[0, 1]`` by ``thrust_model``.

    Returns:
        ``(fields, thrust_clamped)``.
    """
    omega_flu = np.asarray(omega_flu_radps, dtype=float)
    if omega_flu.shape != (3,) or not np.all(np.isfinite(omega_flu)):
        raise ValueError(f'omega_flu_radps={omega_flu_radps} must be 3 finite values')
    omega_frd = frames.vector_flu_to_frd(omega_flu)
    normalized, clamped = thrust_model.normalized_from_newtons(thrust_n)
    fields = AttitudeTargetFields(
        time_boot_ms=int(time_boot_ms) & 0xFFFFFFFF, target_system=target_system,
        target_component=target_component, type_mask=TYPEMASK_RATES_AND_THRUST,
        q_wxyz=Q_IDENTITY_WXYZ, body_roll_rate=float(omega_frd[0]),
        body_pitch_rate=float(omega_frd[1]), body_yaw_rate=float(omega_frd[2]),
        thrust=normalized)
    return fields, clamped


@dataclass(frozen=True)
class Px4RatesSetpoint:
    """What PX4 makes of a SET_ATTITUDE_TARGET on the rates path.

    Attributes:
        accepted: the target ids address this autopilot (own ids or 0).
        rates_path: bit 128 is set (attitude ignored, body rates used).
        offboard_signal: the message counts as an offboard signal (accepted, rates path and
            throttle not ignored; recent PX4 does not count a throttle-ignored message).
        omega_frd_radps: body-rate setpoint FRD [rad/s]; an ignored axis is NaN
            (PX4 then leaves that axis uncontrolled).
        thrust_normalized: normalized thrust as received; NaN when bit 64 is set.
        thrust_body_frd: PX4's multicopter mapping ``(0, 0, -thrust)``; NaN when ignored.
        thrust_n: ``thrust_normalized`` through the thrust model (clamped), NaN when ignored.
        thrust_clamped: the normalized thrust was outside ``[0, 1]``.
    """

    accepted: bool
    rates_path: bool
    offboard_signal: bool
    omega_frd_radps: np.ndarray
    thrust_normalized: float
    thrust_body_frd: np.ndarray
    thrust_n: float
    thrust_clamped: bool


def rates_thrust_from_attitude_target(
        fields: AttitudeTargetFields, thrust_model: ThrustModel, own_system: int = 1,
        own_component: int = 1) -> Px4RatesSetpoint:
    """Decode SET_ATTITUDE_TARGET as PX4's ``handle_message_set_attitude_target`` does.

    Target ids must equal the autopilot's or be 0; bit 128 selects the rates path; bits
    1/2/4 turn the matching rate into NaN; bit 64 leaves the thrust unset (NaN) and, in recent
    PX4, the message is then no offboard signal. For a multicopter ``thrust_body[2] = -thrust``.
    """
    accepted = (fields.target_system in (own_system, 0)
                and fields.target_component in (own_component, 0))
    mask = fields.type_mask
    rates_path = bool(mask & TYPEMASK_ATTITUDE_IGNORE)
    throttle_ignored = bool(mask & TYPEMASK_THROTTLE_IGNORE)
    rates = [fields.body_roll_rate, fields.body_pitch_rate, fields.body_yaw_rate]
    ignore_bits = (TYPEMASK_BODY_ROLL_RATE_IGNORE, TYPEMASK_BODY_PITCH_RATE_IGNORE,
                   TYPEMASK_BODY_YAW_RATE_IGNORE)
    omega_frd = np.array([math.nan if mask & bit else float(rate)
                          for rate, bit in zip(rates, ignore_bits)])
    if throttle_ignored or not math.isfinite(fields.thrust):
        thrust_normalized = math.nan
        thrust_n = math.nan
        clamped = False
    else:
        thrust_normalized = float(fields.thrust)
        thrust_n, clamped = thrust_model.newtons_from_normalized(thrust_normalized)
    thrust_body = np.array([0.0, 0.0, -thrust_normalized])
    return Px4RatesSetpoint(
        accepted=accepted, rates_path=rates_path,
        offboard_signal=accepted and rates_path and not throttle_ignored,
        omega_frd_radps=omega_frd, thrust_normalized=thrust_normalized,
        thrust_body_frd=thrust_body, thrust_n=thrust_n, thrust_clamped=clamped)


def gauss_from_tesla(b_tesla: np.ndarray) -> np.ndarray:
    """Magnetic field tesla -> gauss (1 G = 1e-4 T)."""
    return np.asarray(b_tesla, dtype=float) / TESLA_PER_GAUSS


def tesla_from_gauss(b_gauss: np.ndarray) -> np.ndarray:
    """Magnetic field gauss -> tesla (1 G = 1e-4 T)."""
    return np.asarray(b_gauss, dtype=float) * TESLA_PER_GAUSS


@dataclass(frozen=True)
class ImuSampleFrd:
    """One HIGHRES_IMU sample in SI units, body FRD, as the autopilot measured it.

    Attributes:
        time_usec: autopilot time since boot [us].
        specific_force_frd_mps2: accelerometer (specific force) FRD [m/s^2], about
            ``(0, 0, -9.81)`` at rest.
        gyro_frd_radps: angular rate FRD [rad/s].
        mag_frd_tesla: magnetic field FRD [T]; a new sample only when :attr:`mag_updated`,
            else the last one repeated.
        fields_updated: HIGHRES_IMU ``fields_updated`` bits (which values are new).
    """

    time_usec: int
    specific_force_frd_mps2: np.ndarray
    gyro_frd_radps: np.ndarray
    mag_frd_tesla: np.ndarray
    fields_updated: int

    @property
    def mag_updated(self) -> bool:
        """All three magnetometer bits are set: ``mag_frd_tesla`` is a new sample."""
        return self.fields_updated & HIGHRES_IMU_UPDATED_MAG == HIGHRES_IMU_UPDATED_MAG

    def to_flu(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(specific_force_flu [m/s^2], gyro_flu [rad/s], mag_flu [T])`` via frames."""
        return (frames.vector_frd_to_flu(self.specific_force_frd_mps2),
                frames.vector_frd_to_flu(self.gyro_frd_radps),
                frames.vector_frd_to_flu(self.mag_frd_tesla))


def imu_sample_from_highres_imu(msg: Any) -> ImuSampleFrd:
    """HIGHRES_IMU (FRD, mag in gauss) -> :class:`ImuSampleFrd` (FRD, SI)."""
    return ImuSampleFrd(
        time_usec=int(msg.time_usec),
        specific_force_frd_mps2=np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float),
        gyro_frd_radps=np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float),
        mag_frd_tesla=tesla_from_gauss(np.array([msg.xmag, msg.ymag, msg.zmag], dtype=float)),
        fields_updated=int(msg.fields_updated))


def highres_imu_fields_from_flu(
        time_usec: int, specific_force_flu_mps2: np.ndarray, gyro_flu_radps: np.ndarray,
        mag_flu_tesla: np.ndarray, mag_updated: bool = True) -> dict[str, float | int]:
    """HIGHRES_IMU keyword fields (FRD, gauss) from FLU SI values (the emulator's encoder).

    ``fields_updated`` always flags accel and gyro; the magnetometer bits only when
    ``mag_updated`` (``mag_flu_tesla`` is then a new sample, else the last one repeated).
    """
    acc = frames.vector_flu_to_frd(specific_force_flu_mps2)
    gyro = frames.vector_flu_to_frd(gyro_flu_radps)
    mag = gauss_from_tesla(frames.vector_flu_to_frd(mag_flu_tesla))
    return {
        'time_usec': int(time_usec), 'xacc': float(acc[0]), 'yacc': float(acc[1]),
        'zacc': float(acc[2]), 'xgyro': float(gyro[0]), 'ygyro': float(gyro[1]),
        'zgyro': float(gyro[2]), 'xmag': float(mag[0]), 'ymag': float(mag[1]),
        'zmag': float(mag[2]), 'abs_pressure': 0.0, 'diff_pressure': 0.0,
        'pressure_alt': 0.0, 'temperature': 0.0,
        'fields_updated': (HIGHRES_IMU_UPDATED_ACCEL | HIGHRES_IMU_UPDATED_GYRO
                           | (HIGHRES_IMU_UPDATED_MAG if mag_updated else 0)),
        'id': 0,
    }


@dataclass(frozen=True)
class HeartbeatState:
    """What a HEARTBEAT says about the vehicle.

    Attributes:
        vehicle_type: MAV_TYPE; autopilot: MAV_AUTOPILOT; base_mode: MAV_MODE_FLAG bits;
        custom_mode: PX4 custom mode word; system_status: MAV_STATE.
        armed: ``base_mode & MAV_MODE_FLAG_SAFETY_ARMED``.
        main_mode, sub_mode: PX4 modes decoded from ``custom_mode``.
    """

    vehicle_type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        """True when the SAFETY_ARMED flag is set."""
        return bool(self.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def main_mode(self) -> int:
        """PX4 main mode (6 = OFFBOARD)."""
        return px4_main_mode(self.custom_mode)

    @property
    def sub_mode(self) -> int:
        """PX4 sub mode (of AUTO)."""
        return px4_sub_mode(self.custom_mode)

    @property
    def offboard(self) -> bool:
        """True in PX4 OFFBOARD mode with the custom-mode flag set."""
        return (bool(self.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
                and self.main_mode == Px4MainMode.OFFBOARD)

    @classmethod
    def from_message(cls, msg: Any) -> HeartbeatState:
        """Read a decoded pymavlink HEARTBEAT."""
        return cls(vehicle_type=int(msg.type), autopilot=int(msg.autopilot),
                   base_mode=int(msg.base_mode), custom_mode=int(msg.custom_mode),
                   system_status=int(msg.system_status))


def timesync_offset_ns(ts1_ns: int, tc1_ns: int, now_ns: int) -> int:
    """Offset local - remote [ns] from a TIMESYNC answer: ``(ts1 + now - 2 tc1) / 2``.

    ``ts1`` is the local send time echoed back, ``tc1`` the remote time when it answered and
    ``now`` the local receive time; the formula assumes a symmetric path delay.
    """
    return (int(ts1_ns) + int(now_ns) - 2 * int(tc1_ns)) // 2


def statustext_chunks(text: str) -> list[str]:
    """Split ``text`` into STATUSTEXT chunks of at most 50 characters (at least one).

    MAVLink 2 sends a longer text as chunks sharing a non-zero ``id`` with rising
    ``chunk_seq``; a chunk shorter than 50 characters ends the text, so a multi-chunk text
    whose length is a multiple of 50 gets an empty final chunk.
    """
    chunks = [text[i:i + STATUSTEXT_MAX_CHARS]
              for i in range(0, len(text), STATUSTEXT_MAX_CHARS)] or ['']
    if len(chunks) > 1 and len(chunks[-1]) == STATUSTEXT_MAX_CHARS:
        chunks.append('')
    return chunks


class _NullFile:
    """Stand-in for the pymavlink ``file`` argument; the codec packs bytes itself."""

    def write(self, data: bytes) -> None:
        """Discard (never called: :meth:`MavlinkCodec.pack` returns the bytes)."""


@dataclass(frozen=True)
class DecodeResult:
    """Outcome of parsing one datagram or chunk of a byte stream.

    Attributes:
        messages: decoded messages, in order.
        bad_packets: malformed pieces (bad prefix, CRC, unknown id, invalid flags).
        truncated_bytes: bytes of an incomplete packet dropped at the end of a datagram.
    """

    messages: list[Any]
    bad_packets: int
    truncated_bytes: int


class MavlinkCodec:
    """MAVLink 2 (common dialect) packing and robust parsing for one endpoint.

    Parsing never raises on bad input: malformed packets come back counted in
    :class:`DecodeResult`. With ``datagram=True`` every call is one UDP datagram, so an
    incomplete packet at its end is dropped instead of being glued to the next datagram.
    """

    def __init__(self, source_system: int, source_component: int) -> None:
        if not 0 <= source_system <= 255:
            raise ValueError(f'source_system={source_system} must be in 0..255')
        if not 0 <= source_component <= 255:
            raise ValueError(f'source_component={source_component} must be in 0..255')
        self.mav = mavlink2.MAVLink(_NullFile(), srcSystem=source_system,
                                    srcComponent=source_component)
        self.mav.robust_parsing = True

    def pack(self, msg: Any) -> bytes:
        """Serialize a message built with ``self.mav.<name>_encode(...)``; advances the seq."""
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def decode(self, data: bytes, datagram: bool) -> DecodeResult:
        """Parse ``data``; see the class docstring for ``datagram``."""
        messages: list[Any] = []
        bad = 0
        try:
            parsed = self.mav.parse_buffer(data) or []
        except (mavlink2.MAVError, struct.error, ValueError):
            # robust_parsing turns most faults into BAD_DATA; a corrupt payload can still
            # fail inside pymavlink's unpacking, which must not reach the caller.
            parsed = []
            bad += 1
            self._reset()
        for msg in parsed:
            if msg.get_type() == 'BAD_DATA':
                bad += 1
            else:
                messages.append(msg)
        truncated = 0
        if datagram and self.mav.buf_len() > 0:
            truncated = self.mav.buf_len()
            bad += 1
            self._reset()
        return DecodeResult(messages=messages, bad_packets=bad, truncated_bytes=truncated)

    def _reset(self) -> None:
        """Forget buffered bytes (start of a new datagram, or after a parser error)."""
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2


_AUTO_SUB_MODES = {int(mode): mode.name for mode in Px4AutoSubMode}
_MAIN_MODES = {int(mode): mode.name for mode in Px4MainMode}


def px4_mode_name(main_mode: int, sub_mode: int = 0) -> str:
    """PX4 mode name of a HEARTBEAT's main / sub mode: ``OFFBOARD``, ``AUTO.LOITER``, ...

    Unknown numbers give ``MODE_<main>`` / ``AUTO.<sub>``; 0 (no HEARTBEAT yet) ``UNKNOWN``.
    """
    if main_mode == 0:
        return 'UNKNOWN'
    name = _MAIN_MODES.get(int(main_mode), f'MODE_{int(main_mode)}')
    if main_mode == Px4MainMode.AUTO:
        return f"AUTO.{_AUTO_SUB_MODES.get(int(sub_mode), str(int(sub_mode)))}"
    return name
