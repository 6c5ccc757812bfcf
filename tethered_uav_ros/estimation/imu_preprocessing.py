"""IMU ingest core: FRD -> FLU, validation, start-up gyro bias calibration, REP-145 covariances.

ROS-free (numpy only); ``tethered_uav_ros.nodes.imu_ingest`` adapts messages to it.

The accelerometer measures the specific force ``w5 = R_R^T (p_R'' + g e3)`` in the body frame
(docs/conventions_and_model.md, section 5), so at rest it reads ``+g`` along ``z`` of
FLU (REP-145) and ``-g`` along ``z`` of PX4's FRD. The gyroscope measures the body rates plus
a slowly varying bias; the bias is estimated once at start while the vehicle is stationary
(the mean gyro over the calibration window) and subtracted from every later sample.

Discrete-time noise covariances follow the usual white-noise sampling rule: a continuous noise
density ``N`` [unit/sqrt(Hz)] sampled at ``f`` [Hz] has variance ``sigma^2 = N^2 f`` per axis.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from tethered_uav_ros.core import frames
from tethered_uav_ros.core.params import STANDARD_GRAVITY_M_S2
from tethered_uav_ros.core.specs import check_fields, param, require
#: Samples needed at least in a calibration window, so a short window at a low rate still
#: averages the noise down by a factor of ``sqrt(10)`` or more.
MIN_CALIBRATION_SAMPLES = 10
#: REP-145: ``covariance[0] = -1`` marks a quantity the message does not provide.
NOT_PROVIDED_COVARIANCE = (-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

SOURCE_FRAMES = ('frd', 'flu')


class RawImuSample(NamedTuple):
    """One raw IMU sample in the source frame (a plain 3-tuple unpacks the same way)."""

    stamp_s: float
    accel_m_s2: Sequence[float]
    gyro_rad_s: Sequence[float]


class RawMagSample(NamedTuple):
    """One raw magnetometer sample in the source frame [T]."""

    stamp_s: float
    mag_tesla: Sequence[float]


class RejectCause(str, enum.Enum):
    """Why a sample was rejected (the values are the keys of the rejection counters)."""

    NON_FINITE = 'non_finite'
    ACCEL_RANGE = 'accel_range'
    GYRO_RANGE = 'gyro_range'
    MAG_RANGE = 'mag_range'
    TIMESTAMP_ORDER = 'timestamp_order'
    RATE_HIGH = 'rate_high'


IMU_REJECT_CAUSES = (RejectCause.NON_FINITE, RejectCause.ACCEL_RANGE, RejectCause.GYRO_RANGE,
                     RejectCause.TIMESTAMP_ORDER, RejectCause.RATE_HIGH)
MAG_REJECT_CAUSES = (RejectCause.NON_FINITE, RejectCause.MAG_RANGE, RejectCause.TIMESTAMP_ORDER,
                     RejectCause.RATE_HIGH)


class CalibrationState(str, enum.Enum):
    """State of the start-up gyro bias calibration."""

    CALIBRATING = 'calibrating'
    CALIBRATED = 'calibrated'
    DISABLED = 'disabled'


@dataclass(frozen=True)
class Rejected:
    """A rejected sample: the cause and a human-readable detail."""

    cause: RejectCause
    detail: str


@dataclass(frozen=True)
class ImuResult:
    """A validated IMU sample in body FLU with its REP-145 covariances (row-major 3x3).

    ``gyro_flu_rad_s`` has the estimated bias removed; ``calibrated`` is False while the
    start-up calibration is still running (the bias is then zero and the rates are raw).
    ``after_gap`` is True when the sample followed a gap longer than ``1 / min_rate_hz``.
    """

    stamp_s: float
    accel_flu_m_s2: tuple[float, float, float]
    gyro_flu_rad_s: tuple[float, float, float]
    gyro_bias_flu_rad_s: tuple[float, float, float]
    calibrated: bool
    after_gap: bool
    accel_covariance: tuple[float, ...]
    gyro_covariance: tuple[float, ...]
    orientation_covariance: tuple[float, ...] = NOT_PROVIDED_COVARIANCE


@dataclass(frozen=True)
class MagResult:
    """A validated magnetometer sample in body FLU [T] with its covariance (row-major 3x3)."""

    stamp_s: float
    mag_flu_tesla: tuple[float, float, float]
    after_gap: bool
    mag_covariance: tuple[float, ...]


@dataclass(frozen=True)
class ImuIngestConfig:
    """Parameters of :class:`ImuPreprocessor` (SI units; frames as named).

    The bounds are physical plausibility limits (datasheet full scales and rates of MEMS
    IMUs), not tuning limits.

    - ``source_frame``: body frame of the raw samples, ``'frd'`` (PX4) or ``'flu'``.
    - ``accel_range_m_s2`` / ``gyro_range_rad_s`` / ``mag_range_tesla``: per-axis full scale;
      a component beyond it is a saturated or corrupt reading.
    - ``min_rate_hz`` / ``max_rate_hz``: expected sample-rate band. A sample closer than
      ``1 / max_rate_hz`` to the previous accepted one is rejected (duplicate or burst); a gap
      longer than ``1 / min_rate_hz`` is counted and restarts a running calibration, but the
      sample after it is accepted, since rejecting it would only lengthen the gap.
    - ``mag_min_rate_hz`` / ``mag_max_rate_hz``: the same band for the magnetometer, which
      is usually slower than the IMU (PX4 publishes a new magnetometer sample with 20-100 Hz;
      HIGHRES_IMU's ``fields_updated`` says which).
    - ``nominal_rate_hz``: sample rate used to turn noise densities into variances.
    - ``calibration_duration_s``: stationary time averaged for the gyro bias; 0 disables the
      calibration (bias taken as zero).
    - ``stationary_accel_tolerance_m_s2``: stationary when ``| |a| - gravity_m_s2 |`` is below it.
    - ``stationary_gyro_threshold_rad_s``: and when ``|omega|`` (bias included) is below it.
    - ``accel_noise_density_m_s2_sqrt_hz``, ``gyro_noise_density_rad_s_sqrt_hz``: white-noise
      densities; ``mag_noise_tesla``: standard deviation of one magnetometer sample.
    """

    source_frame: str = param('frd', description="body frame of the raw samples unless a "
                              "frame_id ends in '_frd'", unit='frame name',
                              choices=SOURCE_FRAMES)
    accel_range_m_s2: float = param(16.0 * STANDARD_GRAVITY_M_S2, description='accelerometer '
                                    'full scale per axis', unit='m/s^2', min=1.0, max=2000.0)
    gyro_range_rad_s: float = param(math.radians(2000.0), description='gyroscope full scale '
                                    'per axis', unit='rad/s', min=0.1, max=100.0)
    mag_range_tesla: float = param(1.0e-3, description='magnetometer full scale per axis',
                                   unit='T', min=1.0e-6, max=0.1)
    min_rate_hz: float = param(50.0, description='lowest expected IMU rate; longer gaps are '
                               'counted', unit='Hz', min=0.1, max=1.0e5)
    max_rate_hz: float = param(2000.0, description='highest expected IMU rate; closer samples '
                               'are rejected', unit='Hz', min=0.1, max=1.0e5)
    nominal_rate_hz: float = param(250.0, description='IMU rate used for the noise variances',
                                   unit='Hz', min=0.1, max=1.0e5)
    mag_min_rate_hz: float = param(5.0, description='lowest expected magnetometer rate; longer '
                                   'gaps are counted', unit='Hz', min=0.1, max=1.0e5)
    mag_max_rate_hz: float = param(500.0, description='highest expected magnetometer rate',
                                   unit='Hz', min=0.1, max=1.0e5)
    calibration_duration_s: float = param(2.0, description='stationary time averaged for the '
                                          'gyro bias (0 disables)', unit='s', min=0.0,
                                          max=600.0)
    stationary_accel_tolerance_m_s2: float = param(0.5, description='stationary when | |a| - '
                                                   'g | is below this', unit='m/s^2',
                                                   min=1.0e-3, max=5.0,
                                                   note='below gravity: free fall must not pass')
    stationary_gyro_threshold_rad_s: float = param(0.1, description='stationary when |omega| '
                                                   'is below this', unit='rad/s', min=1.0e-4,
                                                   max=1.0)
    gravity_m_s2: float = param(STANDARD_GRAVITY_M_S2, description='local gravity magnitude',
                                unit='m/s^2', min=9.7, max=9.9)
    accel_noise_density_m_s2_sqrt_hz: float = param(2.0e-3, description='accelerometer '
                                                    'white-noise density',
                                                    unit='m/s^2/sqrt(Hz)', min=0.0, max=1.0)
    gyro_noise_density_rad_s_sqrt_hz: float = param(2.0e-4, description='gyroscope '
                                                    'white-noise density',
                                                    unit='rad/s/sqrt(Hz)', min=0.0, max=1.0)
    mag_noise_tesla: float = param(5.0e-7, description='magnetometer noise standard deviation',
                                   unit='T', min=0.0, max=1.0e-3)

    def __post_init__(self) -> None:
        check_fields(self)
        require(self.min_rate_hz < self.max_rate_hz, 'min_rate_hz', self.min_rate_hz,
                f'must be < max_rate_hz={self.max_rate_hz!r}')
        require(self.mag_min_rate_hz < self.mag_max_rate_hz, 'mag_min_rate_hz',
                self.mag_min_rate_hz, f'must be < mag_max_rate_hz={self.mag_max_rate_hz!r}')
        require(self.min_rate_hz <= self.nominal_rate_hz <= self.max_rate_hz,
                'nominal_rate_hz', self.nominal_rate_hz,
                f'must lie in [min_rate_hz, max_rate_hz]=[{self.min_rate_hz!r}, '
                f'{self.max_rate_hz!r}]')

    def accel_covariance(self) -> tuple[float, ...]:
        """Diagonal accelerometer covariance [(m/s^2)^2], ``N_a^2 f_nominal`` per axis."""
        return _diagonal(self.accel_noise_density_m_s2_sqrt_hz ** 2 * self.nominal_rate_hz)

    def gyro_covariance(self) -> tuple[float, ...]:
        """Diagonal gyroscope covariance [(rad/s)^2], ``N_g^2 f_nominal`` per axis."""
        return _diagonal(self.gyro_noise_density_rad_s_sqrt_hz ** 2 * self.nominal_rate_hz)

    def mag_covariance(self) -> tuple[float, ...]:
        """Diagonal magnetometer covariance [T^2], ``sigma_m^2`` per axis."""
        return _diagonal(self.mag_noise_tesla ** 2)


def _diagonal(variance: float) -> tuple[float, ...]:
    """Row-major 3x3 covariance with ``variance`` on the diagonal (REP-103 layout)."""
    return (variance, 0.0, 0.0, 0.0, variance, 0.0, 0.0, 0.0, variance)


def source_frame_for(frame_id: str, default_frame: str) -> str:
    """Body frame of a message: ``'frd'`` when ``frame_id`` ends in ``_frd`` (REP-103 suffix).

    Otherwise the configured ``default_frame``, because a bare name such as ``imu_link`` does
    not say which convention the producer used.
    """
    return 'frd' if frame_id.endswith('_frd') else default_frame


def _to_flu(vector: np.ndarray, source_frame: str) -> np.ndarray:
    return frames.vector_frd_to_flu(vector) if source_frame == 'frd' else vector


def _as_tuple(vector: np.ndarray) -> tuple[float, float, float]:
    return (float(vector[0]), float(vector[1]), float(vector[2]))


class _RateGate:
    """Strict timestamp order and the rate band, shared by the IMU and magnetometer streams."""

    def __init__(self, max_rate_hz: float, min_rate_hz: float) -> None:
        self._min_dt_s = 1.0 / max_rate_hz
        self._max_dt_s = 1.0 / min_rate_hz
        self.last_stamp_s: float | None = None
        self.gaps = 0

    def check(self, stamp_s: float) -> Rejected | bool:
        """A :class:`Rejected`, or whether the accepted sample follows a gap."""
        if self.last_stamp_s is None:
            return False
        dt_s = stamp_s - self.last_stamp_s
        if dt_s <= 0.0:
            return Rejected(RejectCause.TIMESTAMP_ORDER,
                            f'stamp {stamp_s!r} s is not after the last accepted '
                            f'{self.last_stamp_s!r} s')
        if dt_s < self._min_dt_s:
            return Rejected(RejectCause.RATE_HIGH,
                            f'dt {dt_s!r} s is below 1/max_rate = {self._min_dt_s!r} s')
        return dt_s > self._max_dt_s

    def accept(self, stamp_s: float, after_gap: bool) -> None:
        self.last_stamp_s = stamp_s
        self.gaps += int(after_gap)


class ImuPreprocessor:
    """Validates raw IMU / magnetometer samples, converts them to FLU and removes the gyro bias.

    Stateful (last stamps, calibration sums, counters); one instance per sensor stream.
    """

    def __init__(self, config: ImuIngestConfig) -> None:
        self.config = config
        self._imu_gate = _RateGate(config.max_rate_hz, config.min_rate_hz)
        self._mag_gate = _RateGate(config.mag_max_rate_hz, config.mag_min_rate_hz)
        self.rejected: dict[str, int] = {cause.value: 0 for cause in IMU_REJECT_CAUSES}
        self.mag_rejected: dict[str, int] = {cause.value: 0 for cause in MAG_REJECT_CAUSES}
        self.accepted = 0
        self.mag_accepted = 0
        self.calibration_restarts = 0
        self._gyro_bias_flu = np.zeros(3)
        self._accel_cov = config.accel_covariance()
        self._gyro_cov = config.gyro_covariance()
        self._mag_cov = config.mag_covariance()
        if config.calibration_duration_s == 0.0:
            self.calibration_state = CalibrationState.DISABLED
        else:
            self.calibration_state = CalibrationState.CALIBRATING
        self._reset_calibration_window()

    @property
    def gyro_bias_flu_rad_s(self) -> tuple[float, float, float]:
        """Current gyro bias estimate in FLU [rad/s] (zero until calibrated)."""
        return _as_tuple(self._gyro_bias_flu)

    @property
    def calibrated(self) -> bool:
        """True once the bias is known (or calibration is disabled)."""
        return self.calibration_state is not CalibrationState.CALIBRATING

    @property
    def gaps(self) -> int:
        """Number of IMU gaps longer than ``1 / min_rate_hz``."""
        return self._imu_gate.gaps

    @property
    def mag_gaps(self) -> int:
        """Number of magnetometer gaps longer than ``1 / min_rate_hz``."""
        return self._mag_gate.gaps

    def process(self, sample: RawImuSample | tuple, source_frame: str | None = None
                ) -> ImuResult | Rejected:
        """Validate one ``(stamp_s, accel[3], gyro[3])`` sample and return it in FLU.

        ``source_frame`` overrides the configured frame for this sample (see
        :func:`source_frame_for`). Rejected samples leave the state untouched except for
        their counter.
        """
        stamp_s, accel, gyro = sample
        frame = self.config.source_frame if source_frame is None else source_frame
        accel_raw = np.asarray(accel, dtype=float).reshape(3)
        gyro_raw = np.asarray(gyro, dtype=float).reshape(3)
        verdict = self._validate_imu(float(stamp_s), accel_raw, gyro_raw)
        if isinstance(verdict, Rejected):
            self.rejected[verdict.cause.value] += 1
            return verdict
        after_gap = verdict
        stamp_s = float(stamp_s)
        self._imu_gate.accept(stamp_s, after_gap)
        self.accepted += 1
        accel_flu = _to_flu(accel_raw, frame)
        gyro_flu = _to_flu(gyro_raw, frame)
        if self.calibration_state is CalibrationState.CALIBRATING:
            self._calibrate(stamp_s, accel_flu, gyro_flu, after_gap)
        return ImuResult(
            stamp_s=stamp_s,
            accel_flu_m_s2=_as_tuple(accel_flu),
            gyro_flu_rad_s=_as_tuple(gyro_flu - self._gyro_bias_flu),
            gyro_bias_flu_rad_s=self.gyro_bias_flu_rad_s,
            calibrated=self.calibrated,
            after_gap=after_gap,
            accel_covariance=self._accel_cov,
            gyro_covariance=self._gyro_cov,
        )

    def process_mag(self, sample: RawMagSample | tuple, source_frame: str | None = None
                    ) -> MagResult | Rejected:
        """Validate one ``(stamp_s, mag_tesla[3])`` sample and return it in FLU."""
        stamp_s, mag = sample
        frame = self.config.source_frame if source_frame is None else source_frame
        mag_raw = np.asarray(mag, dtype=float).reshape(3)
        stamp_s = float(stamp_s)
        verdict: Rejected | bool
        if not (math.isfinite(stamp_s) and np.all(np.isfinite(mag_raw))):
            verdict = Rejected(RejectCause.NON_FINITE,
                               f'stamp {stamp_s!r} or mag {mag_raw.tolist()} not finite')
        elif np.any(np.abs(mag_raw) > self.config.mag_range_tesla):
            verdict = Rejected(RejectCause.MAG_RANGE,
                               f'mag {mag_raw.tolist()} T beyond +-{self.config.mag_range_tesla}')
        else:
            verdict = self._mag_gate.check(stamp_s)
        if isinstance(verdict, Rejected):
            self.mag_rejected[verdict.cause.value] += 1
            return verdict
        self._mag_gate.accept(stamp_s, verdict)
        self.mag_accepted += 1
        return MagResult(stamp_s=stamp_s, mag_flu_tesla=_as_tuple(_to_flu(mag_raw, frame)),
                         after_gap=verdict, mag_covariance=self._mag_cov)

    def _validate_imu(self, stamp_s: float, accel: np.ndarray, gyro: np.ndarray
                      ) -> Rejected | bool:
        if not (math.isfinite(stamp_s) and np.all(np.isfinite(accel))
                and np.all(np.isfinite(gyro))):
            return Rejected(RejectCause.NON_FINITE,
                            f'stamp {stamp_s!r}, accel {accel.tolist()} or gyro '
                            f'{gyro.tolist()} not finite')
        if np.any(np.abs(accel) > self.config.accel_range_m_s2):
            return Rejected(RejectCause.ACCEL_RANGE,
                            f'accel {accel.tolist()} m/s^2 beyond '
                            f'+-{self.config.accel_range_m_s2}')
        if np.any(np.abs(gyro) > self.config.gyro_range_rad_s):
            return Rejected(RejectCause.GYRO_RANGE,
                            f'gyro {gyro.tolist()} rad/s beyond +-{self.config.gyro_range_rad_s}')
        return self._imu_gate.check(stamp_s)

    def _reset_calibration_window(self) -> None:
        self._window_start_s: float | None = None
        self._window_gyro_sum = np.zeros(3)
        self._window_count = 0

    def _is_stationary(self, accel_flu: np.ndarray, gyro_flu: np.ndarray) -> bool:
        accel_error = abs(float(np.linalg.norm(accel_flu)) - self.config.gravity_m_s2)
        return (accel_error < self.config.stationary_accel_tolerance_m_s2
                and float(np.linalg.norm(gyro_flu)) < self.config.stationary_gyro_threshold_rad_s)

    def _calibrate(self, stamp_s: float, accel_flu: np.ndarray, gyro_flu: np.ndarray,
                   after_gap: bool) -> None:
        """Average the gyro over a stationary window; motion or a gap restarts the window."""
        stationary = self._is_stationary(accel_flu, gyro_flu)
        if after_gap or not stationary:
            if self._window_count > 0:
                self.calibration_restarts += 1
            self._reset_calibration_window()
        if not stationary:
            return
        if self._window_start_s is None:
            self._window_start_s = stamp_s
        self._window_gyro_sum += gyro_flu
        self._window_count += 1
        elapsed_s = stamp_s - self._window_start_s
        if (elapsed_s >= self.config.calibration_duration_s
                and self._window_count >= MIN_CALIBRATION_SAMPLES):
            self._gyro_bias_flu = self._window_gyro_sum / self._window_count
            self.calibration_state = CalibrationState.CALIBRATED
