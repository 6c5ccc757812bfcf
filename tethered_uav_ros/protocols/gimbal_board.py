r"""Line protocol of the two-axis gimbal encoder board (see ``docs/gimbal_protocol.md``).

The board streams one ASCII line per sample::

    $GMB,<seq>,<device_time_us>,<counts_axis0>,<counts_axis1>,<status_hex>*<XX>\r\n

with ``XX`` the NMEA-style checksum: the XOR of every byte strictly between ``$`` and ``*``,
as two hexadecimal digits. Axis 0 measures the elevation ``phi`` and axis 1 the azimuth
``delta`` of the link direction ``d(phi, delta)`` of (4.1), both in the platform frame
``F_C``. This module holds only pure functions and data types (no I/O, no ROS): the
encoder used by the emulator, the decoder, the per-axis calibration counts -> angle and a
byte-stream parser that never raises on garbage and counts what it rejects, by cause.
"""

from dataclasses import dataclass, field
import enum
import math
import re

TALKER = 'GMB'
"""Sentence identifier following ``$``."""

SEQ_MODULUS = 1 << 16
"""The sequence number is a 16-bit counter that wraps to 0 after 65535."""

DEVICE_TIME_MODULUS = 1 << 32
"""The device time is a 32-bit microsecond counter (wraps after about 71.6 min)."""

MAX_COUNTS = (1 << 24) - 1
"""Largest raw count the protocol carries (single-turn encoders of up to 24 bits)."""

MAX_STATUS = 0xFFFF
"""The status word is 16 bits wide."""

MAX_LINE_BYTES = 82
r"""Longest valid line including ``$`` and ``\r\n`` (the NMEA 0183 limit)."""

_SEQ_BACKWARDS_THRESHOLD = SEQ_MODULUS // 2
"""A forward sequence step of at least half the modulus is read as a step backwards."""

_TWO_PI = 2.0 * math.pi


class GimbalStatus(enum.IntFlag):
    """Bits of the status word; a set bit reports a fault of that axis or of the board."""

    MAGNET_WEAK_AXIS0 = 1 << 0
    MAGNET_WEAK_AXIS1 = 1 << 1
    MAGNET_STRONG_AXIS0 = 1 << 2
    MAGNET_STRONG_AXIS1 = 1 << 3
    OVERSPEED_AXIS0 = 1 << 4
    OVERSPEED_AXIS1 = 1 << 5
    READ_ERROR_AXIS0 = 1 << 6
    READ_ERROR_AXIS1 = 1 << 7
    BOARD_RESET = 1 << 8


AXIS0_FAULTS = (GimbalStatus.MAGNET_WEAK_AXIS0 | GimbalStatus.MAGNET_STRONG_AXIS0
                | GimbalStatus.OVERSPEED_AXIS0 | GimbalStatus.READ_ERROR_AXIS0)
"""Status bits that make the axis-0 (elevation) counts of a line untrustworthy."""

AXIS1_FAULTS = (GimbalStatus.MAGNET_WEAK_AXIS1 | GimbalStatus.MAGNET_STRONG_AXIS1
                | GimbalStatus.OVERSPEED_AXIS1 | GimbalStatus.READ_ERROR_AXIS1)
"""Status bits that make the axis-1 (azimuth) counts of a line untrustworthy."""


class CorruptCause(enum.Enum):
    """Why a line was rejected; the parser keeps one counter per cause."""

    BAD_CHECKSUM = 'bad_checksum'
    MISSING_CHECKSUM = 'missing_checksum'
    NON_ASCII = 'non_ascii'
    BAD_HEADER = 'bad_header'
    FIELD_COUNT = 'field_count'
    BAD_FIELD = 'bad_field'
    TOO_LONG = 'too_long'
    TRUNCATED = 'truncated'


class GimbalLineError(ValueError):
    """A line that is not a valid ``$GMB`` sentence; ``cause`` says why."""

    def __init__(self, cause: CorruptCause, detail: str) -> None:
        super().__init__(f'{cause.value}: {detail}')
        self.cause = cause


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap an angle to the half-open interval (-pi, pi] [rad]."""
    wrapped = math.remainder(angle_rad, _TWO_PI)
    # remainder() returns [-pi, pi]; the interval is closed at +pi so -pi maps there.
    return math.pi if wrapped <= -math.pi else wrapped


def nmea_checksum(payload: bytes) -> int:
    """XOR of all bytes of ``payload`` (the bytes between ``$`` and ``*``)."""
    value = 0
    for byte in payload:
        value ^= byte
    return value


@dataclass(frozen=True)
class GimbalFrame:
    """The raw content of one line, before calibration.

    ``counts_axis0`` is the elevation encoder, ``counts_axis1`` the azimuth encoder, both
    raw single-turn counts; ``device_time_us`` is the board clock when both encoders were
    latched [us, wraps at 2^32].
    """

    seq: int
    device_time_us: int
    counts_axis0: int
    counts_axis1: int
    status: int

    def __post_init__(self) -> None:
        _check_int_range('seq', self.seq, 0, SEQ_MODULUS - 1)
        _check_int_range('device_time_us', self.device_time_us, 0, DEVICE_TIME_MODULUS - 1)
        _check_int_range('counts_axis0', self.counts_axis0, 0, MAX_COUNTS)
        _check_int_range('counts_axis1', self.counts_axis1, 0, MAX_COUNTS)
        _check_int_range('status', self.status, 0, MAX_STATUS)


def _check_int_range(name: str, value: int, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f'{name}={value!r}: must be an int')
    if not low <= value <= high:
        raise ValueError(f'{name}={value}: must be in [{low}, {high}]')


def encode_gimbal_line(frame: GimbalFrame) -> bytes:
    r"""Format ``frame`` as one protocol line, checksum and ``\r\n`` included."""
    payload = (f'{TALKER},{frame.seq},{frame.device_time_us},{frame.counts_axis0},'
               f'{frame.counts_axis1},{frame.status:04X}').encode('ascii')
    return b'$' + payload + f'*{nmea_checksum(payload):02X}\r\n'.encode('ascii')


_DECIMAL = re.compile(r'[0-9]{1,10}')
_HEX_CHECKSUM = re.compile(r'[0-9A-Fa-f]{2}')
_HEX_STATUS = re.compile(r'[0-9A-Fa-f]{1,4}')
_FIELD_COUNT = 6


def decode_gimbal_line(line: bytes) -> GimbalFrame:
    r"""Decode one line (with or without its ``\r\n``) into a :class:`GimbalFrame`.

    Raises :class:`GimbalLineError` naming the cause for anything that is not a valid
    sentence; never any other exception, whatever the bytes.
    """
    body = line.rstrip(b'\r\n')
    if len(body) + 2 > MAX_LINE_BYTES:
        raise GimbalLineError(CorruptCause.TOO_LONG, f'{len(body)} bytes')
    if any(byte < 0x20 or byte > 0x7E for byte in body):
        raise GimbalLineError(CorruptCause.NON_ASCII, repr(body))
    if not body.startswith(b'$'):
        raise GimbalLineError(CorruptCause.BAD_HEADER, 'line does not start with $')
    star = body.rfind(b'*')
    if star < 0:
        raise GimbalLineError(CorruptCause.MISSING_CHECKSUM, 'no *')
    payload = body[1:star]
    checksum_text = body[star + 1:].decode('ascii', errors='replace')
    if not _HEX_CHECKSUM.fullmatch(checksum_text):
        raise GimbalLineError(CorruptCause.MISSING_CHECKSUM, repr(checksum_text))
    expected = nmea_checksum(payload)
    if int(checksum_text, 16) != expected:
        raise GimbalLineError(CorruptCause.BAD_CHECKSUM,
                              f'got {checksum_text}, computed {expected:02X}')
    fields = payload.decode('ascii', errors='replace').split(',')
    if fields[0] != TALKER:
        raise GimbalLineError(CorruptCause.BAD_HEADER, repr(fields[0]))
    if len(fields) != _FIELD_COUNT:
        raise GimbalLineError(CorruptCause.FIELD_COUNT,
                              f'{len(fields)} fields, expected {_FIELD_COUNT}')
    decimals = fields[1:5]
    if not all(_DECIMAL.fullmatch(text) for text in decimals):
        raise GimbalLineError(CorruptCause.BAD_FIELD, f'non-decimal field in {decimals}')
    if not _HEX_STATUS.fullmatch(fields[5]):
        raise GimbalLineError(CorruptCause.BAD_FIELD, f'status {fields[5]!r}')
    try:
        return GimbalFrame(seq=int(fields[1]), device_time_us=int(fields[2]),
                           counts_axis0=int(fields[3]), counts_axis1=int(fields[4]),
                           status=int(fields[5], 16))
    except ValueError as exc:
        raise GimbalLineError(CorruptCause.BAD_FIELD, str(exc)) from exc


@dataclass(frozen=True)
class GimbalCalibration:
    """Calibration of one encoder axis: raw counts -> joint angle [rad].

    ``angle = wrap(direction * 2 pi (counts - zero_offset_counts) / counts_per_rev)``,
    wrapped to (-pi, pi]. ``zero_offset_counts`` is the raw reading at angle zero,
    ``direction`` is +1 when the counts grow with the angle and -1 otherwise.
    """

    zero_offset_counts: int
    direction: int
    counts_per_rev: int

    def __post_init__(self) -> None:
        _check_int_range('counts_per_rev', self.counts_per_rev, 2, MAX_COUNTS + 1)
        _check_int_range('zero_offset_counts', self.zero_offset_counts, 0,
                         self.counts_per_rev - 1)
        if self.direction not in (1, -1) or isinstance(self.direction, bool):
            raise ValueError(f'direction={self.direction!r}: must be +1 or -1')

    @property
    def resolution_rad(self) -> float:
        """Angle of one count [rad]."""
        return _TWO_PI / self.counts_per_rev

    def angle_rad(self, counts: int) -> float:
        """Joint angle [rad] in (-pi, pi] of a raw reading."""
        return wrap_angle_rad(
            self.direction * (counts - self.zero_offset_counts) * self.resolution_rad)

    def counts_from_angle(self, angle_rad: float) -> int:
        """Raw reading in [0, counts_per_rev) of an angle [rad], rounded to the nearest count."""
        if not math.isfinite(angle_rad):
            raise ValueError(f'angle_rad={angle_rad}: must be finite')
        exact = self.zero_offset_counts + self.direction * angle_rad / self.resolution_rad
        return round(exact) % self.counts_per_rev


@dataclass(frozen=True)
class GimbalBoardCalibration:
    """Both axes: axis 0 = elevation ``phi``, axis 1 = azimuth ``delta``, in ``F_C`` (4.1)."""

    elevation: GimbalCalibration
    azimuth: GimbalCalibration

    def __post_init__(self) -> None:
        for name in ('elevation', 'azimuth'):
            if not isinstance(getattr(self, name), GimbalCalibration):
                raise ValueError(f'{name}={getattr(self, name)!r}: must be a GimbalCalibration')


@dataclass(frozen=True)
class GimbalSample:
    """One accepted line, calibrated.

    ``elevation_rad`` (phi) and ``azimuth_rad`` (delta) are in ``F_C``, wrapped to
    (-pi, pi]; ``lines_missed_before`` is the number of sequence numbers skipped just
    before this line (0 normally).
    """

    seq: int
    device_time_us: int
    elevation_rad: float
    azimuth_rad: float
    status: GimbalStatus
    counts_axis0: int
    counts_axis1: int
    lines_missed_before: int

    @property
    def elevation_valid(self) -> bool:
        """True when no axis-0 fault bit is set."""
        return not self.status & AXIS0_FAULTS

    @property
    def azimuth_valid(self) -> bool:
        """True when no axis-1 fault bit is set."""
        return not self.status & AXIS1_FAULTS


def calibrate_frame(frame: GimbalFrame, calibration: GimbalBoardCalibration,
                    lines_missed_before: int = 0) -> GimbalSample:
    """Apply the per-axis calibration to a decoded frame."""
    return GimbalSample(
        seq=frame.seq, device_time_us=frame.device_time_us,
        elevation_rad=calibration.elevation.angle_rad(frame.counts_axis0),
        azimuth_rad=calibration.azimuth.angle_rad(frame.counts_axis1),
        status=GimbalStatus(frame.status), counts_axis0=frame.counts_axis0,
        counts_axis1=frame.counts_axis1, lines_missed_before=lines_missed_before)


def _zero_causes() -> dict[CorruptCause, int]:
    return {cause: 0 for cause in CorruptCause}


@dataclass
class GimbalParserStats:
    """Counters of the parser (mutable: updated on every :meth:`GimbalLineParser.feed`).

    ``corrupt`` counts rejected lines by cause. Sequence events: ``seq_gaps`` counts
    jumps forward, ``lines_missed`` the sequence numbers they skipped, ``seq_repeats`` the
    lines rejected because they repeated the previous number, ``seq_resyncs`` the jumps
    backwards (board reset, or a line so late it cannot be a gap) after which the parser
    follows the new numbering. ``bytes_discarded`` counts bytes outside any line.
    """

    lines_ok: int = 0
    corrupt: dict[CorruptCause, int] = field(default_factory=_zero_causes)
    seq_gaps: int = 0
    lines_missed: int = 0
    seq_repeats: int = 0
    seq_resyncs: int = 0
    bytes_discarded: int = 0

    @property
    def corrupt_total(self) -> int:
        """All rejected lines, whatever the cause."""
        return sum(self.corrupt.values())


class GimbalLineParser:
    """Accumulates bytes from the board, splits them into lines and returns samples.

    Checks framing, checksum, fields and sequence; a line with a fault is dropped and
    counted in :attr:`stats`. :meth:`feed` never raises on any input bytes.
    """

    def __init__(self, calibration: GimbalBoardCalibration) -> None:
        if not isinstance(calibration, GimbalBoardCalibration):
            raise ValueError(f'calibration={calibration!r}: must be a GimbalBoardCalibration')
        self._calibration = calibration
        self._buffer = bytearray()
        self._last_seq: int | None = None
        self.stats = GimbalParserStats()

    def reset_sequence(self) -> None:
        """Forget the last sequence number (e.g. after reopening the port)."""
        self._last_seq = None
        self._buffer.clear()

    def feed(self, data: bytes) -> list[GimbalSample]:
        """Append received bytes; return the samples of every complete valid line.

        Linear in the bytes buffered: each byte is scanned a bounded number of times (the next
        newline is found once per line, the ``$`` before it counted in one pass), and the
        buffer is shortened once per call.
        """
        buffer = self._buffer
        buffer += data
        size = len(buffer)
        samples = []
        cursor = 0
        # The first newline at or after the sentence start; ``size`` when there is none.
        newline = -1
        while True:
            start = buffer.find(b'$', cursor)
            if start < 0:
                self.stats.bytes_discarded += size - cursor
                cursor = size
                break
            self.stats.bytes_discarded += start - cursor
            if newline < start:
                newline = buffer.find(b'\n', start)
                if newline < 0:
                    newline = size
            last_start = buffer.rfind(b'$', start, newline)
            if last_start > start:
                # New sentences began before this one ended: bytes were lost in between.
                # Every '$' before the last one before the line end starts a cut sentence
                # (counted in C, so a flood of '$' costs no Python loop per byte).
                self.stats.corrupt[CorruptCause.TRUNCATED] += buffer.count(b'$', start,
                                                                           last_start)
                start = last_start
            if newline == size:
                if size - start > MAX_LINE_BYTES:
                    # No terminator within the longest valid line: drop it so the buffer
                    # stays bounded whatever the device sends.
                    self.stats.corrupt[CorruptCause.TOO_LONG] += 1
                    cursor = size
                else:
                    cursor = start
                break
            line = bytes(buffer[start:newline + 1])
            cursor = newline + 1
            sample = self._accept_line(line)
            if sample is not None:
                samples.append(sample)
        del buffer[:cursor]
        return samples

    def _accept_line(self, line: bytes) -> GimbalSample | None:
        try:
            frame = decode_gimbal_line(line)
        except GimbalLineError as exc:
            self.stats.corrupt[exc.cause] += 1
            return None
        missed = 0
        if self._last_seq is not None and not frame.status & GimbalStatus.BOARD_RESET:
            step = (frame.seq - self._last_seq) % SEQ_MODULUS
            if step == 0:
                self.stats.seq_repeats += 1
                return None
            if step >= _SEQ_BACKWARDS_THRESHOLD:
                self.stats.seq_resyncs += 1
            elif step > 1:
                missed = step - 1
                self.stats.seq_gaps += 1
                self.stats.lines_missed += missed
        self._last_seq = frame.seq
        self.stats.lines_ok += 1
        return calibrate_frame(frame, self._calibration, missed)
