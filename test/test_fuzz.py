"""Seeded, bounded fuzzing of every parser, without ROS.

Each test draws its inputs from ``numpy.random.default_rng`` with a fixed seed (a failure is
reproducible) and a fixed number of cases (the run is bounded: a few seconds each), mixing
random bytes, valid messages and mutations of valid messages (bit flips, truncations, inserted
garbage, extreme and non-finite values). What must hold for every case:

- no exception escapes except the parser's own documented error type;
- nothing non-finite leaves (samples, feedback, setpoints on the wire);
- what the parser keeps between calls stays bounded.

The parsers: the ODrive ASCII client (``protocols/odrive_ascii.py``), the gimbal line parser
(``protocols/gimbal_board.py``), MAVLink through the bridge core
(``drivers/mavlink_bridge.py``: codec, dispatch, every handler, the setpoint stream) and the
IMU preprocessing (``estimation/imu_preprocessing.py``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fakes import MemoryLink
from tethered_uav_ros.drivers.mavlink_bridge import (BridgeCallbacks, BridgeConfig,
                                                     MavlinkBridgeCore)
from tethered_uav_ros.estimation.imu_preprocessing import (ImuIngestConfig, ImuPreprocessor,
                                                           ImuResult, MagResult, Rejected)
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.protocols.gimbal_board import (MAX_LINE_BYTES, GimbalBoardCalibration,
                                                     GimbalCalibration, GimbalFrame,
                                                     GimbalLineParser, encode_gimbal_line)
from tethered_uav_ros.protocols.odrive_ascii import (ODriveAsciiClient, ProtocolError, checksum,
                                                     decode_reply, parse_feedback, parse_float,
                                                     parse_int)

#: Values a hostile sender puts in a float field (float32-representable where the wire is).
EXTREMES = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e38, -1e38, 3.4e38, 1e-45, 5e-324)


def _mutate(rng: np.random.Generator, data: bytes) -> bytes:
    """One random mutation: a bit flip, a truncation, a duplication or inserted garbage."""
    data = bytearray(data)
    kind = rng.integers(5)
    if kind == 0 and data:
        index = int(rng.integers(len(data)))
        data[index] ^= 1 << int(rng.integers(8))
    elif kind == 1 and data:
        data = data[:int(rng.integers(len(data)))]
    elif kind == 2 and data:
        start = int(rng.integers(len(data)))
        data = data[:start] + data[start:] + data[start:]
    elif kind == 3:
        index = int(rng.integers(len(data) + 1))
        data[index:index] = rng.integers(0, 256, int(rng.integers(1, 20)),
                                         dtype=np.uint8).tobytes()
    return bytes(data)


def _number_text(rng: np.random.Generator) -> str:
    choice = rng.integers(6)
    if choice == 0:
        return str(rng.choice(['nan', 'inf', '-inf', '1e400', '-1e400', '', '-', '1e', '0x10']))
    if choice == 1:
        return repr(float(rng.choice(EXTREMES)))
    if choice == 2:
        return str(int(rng.integers(-2 ** 62, 2 ** 62)))
    return repr(float(rng.normal(0.0, 10.0 ** rng.integers(0, 12))))


# --------------------------------------------------------------------------------------------
# ODrive ASCII
# --------------------------------------------------------------------------------------------

class ScriptedPort:
    """A serial port whose replies are given line by line (``b''`` = the read timed out)."""

    in_waiting = 0

    def __init__(self) -> None:
        self.replies: list[bytes] = []
        self.written: list[bytes] = []

    def write(self, data: bytes) -> int:
        self.written.append(bytes(data))
        return len(data)

    def read(self, size: int = 1) -> bytes:
        return b''

    def readline(self) -> bytes:
        return self.replies.pop(0) if self.replies else b''

    def read_until(self, terminator: bytes, size: int) -> bytes:
        return self.readline()[:size]


def _odrive_reply(rng: np.random.Generator, use_checksum: bool) -> bytes:
    kind = rng.integers(4)
    if kind == 0:
        return bytes(rng.integers(0, 256, int(rng.integers(0, 40)), dtype=np.uint8))
    if kind == 1:
        text = f'{_number_text(rng)} {_number_text(rng)}'
    else:
        text = _number_text(rng)
    if use_checksum and rng.random() < 0.8:
        text = f'{text}*{checksum(text)}'
    line = (text + '\r\n').encode('ascii', errors='replace')
    return _mutate(rng, line) if rng.random() < 0.3 else line


@pytest.mark.parametrize('use_checksum', [True, False])
def test_fuzz_odrive_client_raises_only_protocol_errors_and_returns_finite_values(use_checksum):
    rng = np.random.default_rng(1101 + use_checksum)
    port = ScriptedPort()
    # Replies come from the script at once; the timeout only bounds a port that never ends.
    client = ODriveAsciiClient(port, 0, 0.01, use_checksum, 'error')
    requests = (client.read_feedback, client.read_errors, client.read_state,
                lambda: client.read_float('axis0.config.watchdog_timeout'))
    results = {'ok': 0, 'refused': 0}
    for _ in range(3000):
        port.replies = [_odrive_reply(rng, use_checksum) for _ in range(int(rng.integers(0, 4)))]
        request = requests[int(rng.integers(len(requests)))]
        try:
            value = request()
        except ProtocolError:
            results['refused'] += 1
            continue
        results['ok'] += 1
        numbers = (value.pos_turns, value.vel_turns_s) if hasattr(value, 'pos_turns') \
            else (value,)
        assert all(math.isfinite(v) for v in numbers), value
    # Both outcomes occur, so the cases reach the parsers and not only their first check.
    assert results['ok'] > 100 and results['refused'] > 100, results


def test_fuzz_odrive_reply_functions_raise_only_protocol_errors():
    rng = np.random.default_rng(1103)
    for _ in range(5000):
        raw = _odrive_reply(rng, bool(rng.integers(2)))
        for parse in (parse_feedback, parse_int, parse_float):
            try:
                text = decode_reply(raw, bool(rng.integers(2)))
                value = parse(text)
            except ProtocolError:
                continue
            finite = (value.pos_turns, value.vel_turns_s) if parse is parse_feedback \
                else (float(value),)
            assert all(math.isfinite(v) for v in finite), (raw, value)


# --------------------------------------------------------------------------------------------
# Gimbal lines
# --------------------------------------------------------------------------------------------

def _random_frame(rng: np.random.Generator, seq: int) -> GimbalFrame:
    return GimbalFrame(seq=seq % 65536, device_time_us=int(rng.integers(0, 2 ** 32)),
                       counts_axis0=int(rng.integers(0, 4096)),
                       counts_axis1=int(rng.integers(0, 4096)),
                       status=int(rng.choice([0, 0, 0, 0x1, 0x80, 0x100, 0xFFFF])))


def test_fuzz_gimbal_parser_never_raises_stays_bounded_and_keeps_every_intact_line():
    rng = np.random.default_rng(1107)
    calibration = GimbalCalibration(zero_offset_counts=100, direction=-1, counts_per_rev=4096)
    parser = GimbalLineParser(GimbalBoardCalibration(calibration, calibration))
    intact_parser = GimbalLineParser(GimbalBoardCalibration(calibration, calibration))
    samples, intact = [], []
    for seq in range(6000):
        line = encode_gimbal_line(_random_frame(rng, seq))
        intact.append(line)
        kind = rng.random()
        if kind < 0.15:
            data = _mutate(rng, line)
        elif kind < 0.2:
            data = bytes(rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8))
        elif kind < 0.22:
            data = b'$' * int(rng.integers(1, 300))
        else:
            data = line
        # Random chunking: a line may arrive in pieces.
        cut = int(rng.integers(len(data) + 1))
        samples += parser.feed(data[:cut]) + parser.feed(data[cut:])
        assert len(parser._buffer) <= MAX_LINE_BYTES
    for sample in samples:
        assert -math.pi < sample.elevation_rad <= math.pi
        assert -math.pi < sample.azimuth_rad <= math.pi
    # The same lines intact, in random chunks: every one comes back, none is invented.
    stream = b''.join(intact)
    cuts = np.sort(rng.integers(0, len(stream), 2000))
    recovered = [s for a, b in zip([0, *cuts], [*cuts, len(stream)])
                 for s in intact_parser.feed(stream[a:b])]
    assert len(recovered) == len(intact) and intact_parser.stats.corrupt_total == 0
    assert parser.stats.corrupt_total > 0 and len(samples) > 4000


# --------------------------------------------------------------------------------------------
# MAVLink through the bridge core
# --------------------------------------------------------------------------------------------

def _float(rng: np.random.Generator) -> float:
    return float(rng.choice(EXTREMES)) if rng.random() < 0.3 else float(rng.normal(0.0, 50.0))


def _autopilot_message(rng: np.random.Generator, mav) -> object:
    kind = rng.integers(7)
    if kind == 0:
        return mav.heartbeat_encode(2, 12, int(rng.integers(256)), int(rng.integers(2 ** 32)),
                                    int(rng.integers(256)), 3)
    if kind == 1:
        return mav.highres_imu_encode(
            int(rng.integers(2 ** 63)), *(_float(rng) for _ in range(13)),
            int(rng.integers(2 ** 16)), 0)
    if kind == 2:
        return mav.attitude_quaternion_encode(int(rng.integers(2 ** 32)),
                                              *(_float(rng) for _ in range(7)))
    if kind == 3:
        return mav.command_ack_encode(int(rng.choice([176, 400, 511, 0, 65535])),
                                      int(rng.integers(256)), 0, 0, int(rng.integers(256)), 0)
    if kind == 4:
        text = bytes(rng.integers(0, 256, 50, dtype=np.uint8))
        return mav.statustext_encode(int(rng.integers(256)), text, int(rng.integers(3)),
                                     int(rng.integers(256)))
    if kind == 5:
        return mav.timesync_encode(int(rng.integers(-2 ** 63, 2 ** 63)),
                                   int(rng.integers(-2 ** 63, 2 ** 63)))
    return mav.attitude_encode(int(rng.integers(2 ** 32)), *(_float(rng) for _ in range(6)))


def test_fuzz_bridge_core_never_raises_and_sends_and_passes_on_only_finite_bounded_values():
    rng = np.random.default_rng(1109)
    imu = []
    link = MemoryLink()
    max_rate = 5.0
    config = BridgeConfig(thrust_model=px4.ThrustModel(30.0, 0.3), max_body_rate_rad_s=max_rate,
                          command_timeout_s=0.05, stale_action='safe_command',
                          safe_omega_flu_radps=(0.0, 0.0, 9.0))
    bridge = MavlinkBridgeCore(config, BridgeCallbacks(on_imu=lambda s, t: imu.append(s),
                                                       on_attitude=lambda s, t: None,
                                                       on_statustext=lambda *a: None),
                               transport=link)
    autopilot = px4.MavlinkCodec(1, 1)
    refused = 0
    now_s = 0.0
    for _ in range(4000):
        now_s += float(rng.exponential(0.005))
        for _ in range(int(rng.integers(0, 4))):
            packet = autopilot.pack(_autopilot_message(rng, autopilot.mav))
            link.inbox.append(_mutate(rng, packet) if rng.random() < 0.2 else packet)
        if rng.random() < 0.05:
            link.inbox.append(bytes(rng.integers(0, 256, int(rng.integers(1, 300)),
                                                 dtype=np.uint8)))
        bridge.poll(now_s)
        bridge.tick(now_s)
        if rng.random() < 0.5:
            with np.errstate(over='ignore'):
                # Scaled up to 1e300: finite values of any size, and products that overflow.
                omega = np.array([_float(rng) for _ in range(3)]) * 10.0 ** rng.integers(300)
                thrust = float(np.float64(_float(rng)) * 10.0 ** rng.integers(300))
            try:
                bridge.set_command(now_s, omega, thrust)
            except ValueError:
                refused += 1
                assert not (np.all(np.isfinite(omega)) and math.isfinite(thrust))
    status = bridge.status(now_s)
    codec = px4.MavlinkCodec(255, 0)
    setpoints = [m for data in link.sent for m in codec.decode(data, datagram=True).messages
                 if m.get_type() == 'SET_ATTITUDE_TARGET']
    # float32 on the wire: the limit holds to its rounding (2^-24 relative).
    for sp in setpoints:
        rates = np.array([sp.body_roll_rate, sp.body_pitch_rate, sp.body_yaw_rate])
        assert np.all(np.isfinite(rates)) and np.linalg.norm(rates) <= max_rate * (1 + 1e-6)
        assert 0.0 <= sp.thrust <= 1.0
    for sample in imu:
        assert np.all(np.isfinite(sample.specific_force_frd_mps2))
        assert np.all(np.isfinite(sample.gyro_frd_radps))
        assert not sample.mag_updated or np.all(np.isfinite(sample.mag_frd_tesla))
    assert status.pack_errors == 0 and refused > 100 and len(setpoints) > 1000
    assert status.rx_nonfinite > 50 and len(imu) > 50 and status.rate_clamped > 100
    assert status.rx_bad_packets > 50 and status.rx_invalid > 0


# --------------------------------------------------------------------------------------------
# IMU preprocessing
# --------------------------------------------------------------------------------------------

def _vector(rng: np.random.Generator, scale: float) -> tuple:
    if rng.random() < 0.1:
        return tuple(float(rng.choice(EXTREMES)) for _ in range(3))
    return tuple(float(v) for v in rng.normal(0.0, scale, 3))


def test_fuzz_imu_preprocessing_never_raises_and_accepts_only_finite_samples():
    rng = np.random.default_rng(1113)
    pre = ImuPreprocessor(ImuIngestConfig(calibration_duration_s=0.2, nominal_rate_hz=250.0))
    stamp_s = 1000.0
    counts = {'imu': 0, 'mag': 0, 'rejected': 0}
    for _ in range(8000):
        # Stamps mostly at ~250 Hz, with gaps, repeats and non-finite values; a stamp far in
        # the future is the node's to reject (its StampGate, tested in test_input_boundaries).
        step = rng.random()
        if step < 0.95:
            stamp_s += float(rng.exponential(0.004))
        elif step < 0.97:
            stamp_s += float(rng.exponential(0.5))
        candidate = (float(rng.choice([math.nan, math.inf, -math.inf, stamp_s - 1.0]))
                     if rng.random() < 0.03 else stamp_s)
        if rng.random() < 0.8:
            result = pre.process((candidate, _vector(rng, 10.0), _vector(rng, 1.0)),
                                 str(rng.choice(['frd', 'flu'])))
            if isinstance(result, ImuResult):
                counts['imu'] += 1
                values = (result.stamp_s, *result.accel_flu_m_s2, *result.gyro_flu_rad_s,
                          *result.gyro_bias_flu_rad_s, *result.accel_covariance,
                          *result.gyro_covariance)
                assert all(math.isfinite(v) for v in values), result
        else:
            result = pre.process_mag((candidate, _vector(rng, 5e-5)))
            if isinstance(result, MagResult):
                counts['mag'] += 1
                assert all(math.isfinite(v) for v in (result.stamp_s, *result.mag_flu_tesla))
        if isinstance(result, Rejected):
            counts['rejected'] += 1
    assert counts['imu'] > 1000 and counts['mag'] > 100 and counts['rejected'] > 1000, counts
