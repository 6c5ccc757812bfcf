"""Drivers' protocol clients against the device emulators over real TCP sockets.

Every connection goes through ``serial.serial_for_url('socket://127.0.0.1:PORT')``, the
same call the driver nodes use for a real serial device. Waits are bounded loops that
fail with a message; no assertion depends on how fast the machine is.
"""

from collections.abc import Callable, Iterator
import math
import time

import numpy as np
import pytest
import serial

from tethered_uav_ros.protocols.gimbal_board import (
    CorruptCause, GimbalBoardCalibration, GimbalCalibration, GimbalLineParser, GimbalSample,
    GimbalStatus)
from tethered_uav_ros.protocols.odrive_ascii import (
    AXIS_ERROR_WATCHDOG_TIMER_EXPIRED, AXIS_STATE_CLOSED_LOOP_CONTROL, AXIS_STATE_IDLE,
    CommandRejectedError, DeviceStateError, LinkError, NoReplyError, ODriveAsciiClient,
    ProtocolError, WinchGeometry)
from tethered_uav_ros.sim.device_emulators import GimbalBoardEmulator, ODriveAsciiEmulator

REPLY_TIMEOUT_S = 0.3
# The firmware prints floats with 6 decimals, so values survive the link to 5e-7.
PRINT_RESOLUTION = 5e-7 + 1e-12


class FakeClock:
    """Monotonic time the test advances by hand, so the watchdog expires without sleeping."""

    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s

    def advance(self, dt_s: float) -> None:
        self.now_s += dt_s


class MotorState:
    """The simulator's side of the winch: what ``f`` reports and the torques received."""

    def __init__(self) -> None:
        self.pos_turns = 13.75
        self.vel_turns_s = -0.4
        self.torques_nm: list[float] = []

    def read(self) -> tuple[float, float]:
        return self.pos_turns, self.vel_turns_s


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def motor() -> MotorState:
    return MotorState()


@pytest.fixture
def odrive(motor: MotorState, clock: FakeClock) -> Iterator[ODriveAsciiEmulator]:
    with ODriveAsciiEmulator(motor.read, axis=1, torque_sink=motor.torques_nm.append,
                             clock=clock) as emulator:
        yield emulator


@pytest.fixture
def odrive_port(odrive: ODriveAsciiEmulator) -> Iterator[serial.Serial]:
    with serial.serial_for_url(f'socket://127.0.0.1:{odrive.port}',
                               timeout=REPLY_TIMEOUT_S) as port:
        yield port


@pytest.fixture
def client(odrive_port: serial.Serial) -> ODriveAsciiClient:
    return ODriveAsciiClient(odrive_port, axis=1, timeout_s=REPLY_TIMEOUT_S)


# Asymmetric winch so that a lost sign, gear ratio or offset shows.
GEOMETRY = WinchGeometry(radius_m=0.04, direction=-1, zero_turns=2.5, length_at_zero_m=1.5,
                         gear_ratio=4.0)


def test_torque_command_arrives_with_sign_and_value(client, odrive, motor) -> None:
    client.configure_torque_control(watchdog_timeout_s=0.5)
    assert odrive.current_state == AXIS_STATE_CLOSED_LOOP_CONTROL
    assert odrive.watchdog_enabled and odrive.watchdog_timeout_s == pytest.approx(0.5)
    taubar_n = 25.0
    client.set_torque(GEOMETRY.motor_torque_nm(taubar_n))
    # `c` has no reply; a request after it returns only once the emulator executed it.
    client.read_feedback()
    # 25 N * 0.04 m / 4 = 0.25 N m, negative because direction = -1.
    assert odrive.commanded_torque_nm == pytest.approx(-0.25, abs=PRINT_RESOLUTION)
    assert motor.torques_nm[-1] == pytest.approx(-0.25, abs=PRINT_RESOLUTION)
    assert GEOMETRY.winch_force_n(odrive.commanded_torque_nm) == pytest.approx(
        taubar_n, abs=PRINT_RESOLUTION * 4.0 / 0.04)
    client.idle()
    assert client.read_state() == AXIS_STATE_IDLE
    assert odrive.commanded_torque_nm == 0.0
    assert motor.torques_nm[-1] == 0.0


def test_torque_is_not_applied_outside_closed_loop(client, odrive) -> None:
    client.set_torque(1.0)
    client.read_feedback()
    assert odrive.commanded_torque_nm == 0.0


def test_feedback_converts_to_link_length_and_rate(client, motor) -> None:
    feedback = client.read_feedback()
    assert feedback.pos_turns == pytest.approx(13.75, abs=PRINT_RESOLUTION)
    assert feedback.vel_turns_s == pytest.approx(-0.4, abs=PRINT_RESOLUTION)
    metres_per_turn = 2.0 * math.pi * 0.04 / 4.0
    # 11.25 turns past the zero with direction -1: the link is shorter than 1.5 m.
    assert GEOMETRY.length_m(feedback.pos_turns) == pytest.approx(
        1.5 - 11.25 * metres_per_turn, abs=PRINT_RESOLUTION * metres_per_turn)
    assert GEOMETRY.rate_m_s(feedback.vel_turns_s) == pytest.approx(
        0.4 * metres_per_turn, abs=PRINT_RESOLUTION * metres_per_turn)


def test_watchdog_expiry_disarms_until_errors_are_cleared(client, odrive, clock) -> None:
    client.configure_torque_control(watchdog_timeout_s=0.2)
    client.set_torque(0.3)
    # `c` and `u` have no reply: a request after each one makes sure the emulator has
    # executed it before the fake clock moves on.
    client.read_feedback()
    clock.advance(0.15)
    client.feed_watchdog()
    client.read_feedback()
    clock.advance(0.15)
    assert client.read_state() == AXIS_STATE_CLOSED_LOOP_CONTROL
    assert client.read_errors() == 0
    clock.advance(0.25)
    assert client.read_state() == AXIS_STATE_IDLE
    assert client.read_errors() & AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
    assert odrive.commanded_torque_nm == 0.0
    assert odrive.watchdog_trips == 1
    with pytest.raises(DeviceStateError):
        client.configure_torque_control(watchdog_timeout_s=0.2)
    client.clear_errors()
    client.configure_torque_control(watchdog_timeout_s=0.2)
    assert client.read_errors() == 0
    assert odrive.current_state == AXIS_STATE_CLOSED_LOOP_CONTROL


def test_injected_device_error_is_reported(client, odrive) -> None:
    client.configure_torque_control(watchdog_timeout_s=0.5)
    odrive.set_error(0x40)
    assert client.read_errors() == 0x40
    assert client.read_state() == AXIS_STATE_IDLE


def test_missing_reply_raises_and_is_counted(client, odrive) -> None:
    odrive.drop_replies(1)
    with pytest.raises(NoReplyError):
        client.read_feedback()
    assert client.stats.no_reply == 1
    assert client.read_feedback().pos_turns == pytest.approx(13.75, abs=PRINT_RESOLUTION)
    assert client.stats.replies_ok == 1


def test_garbage_from_the_device_is_survived(client, odrive) -> None:
    # A whole garbage line before the reply is skipped.
    odrive.inject_garbage(b'\xff\x00\xfe junk \x1b[2J\r\n')
    assert client.read_feedback().vel_turns_s == pytest.approx(-0.4, abs=PRINT_RESOLUTION)
    assert client.stats.malformed_lines == 1
    # Garbage glued to the reply spoils that reply only.
    odrive.inject_garbage(b'\x13\x37')
    with pytest.raises(ProtocolError):
        client.read_feedback()
    assert client.read_feedback().pos_turns == pytest.approx(13.75, abs=PRINT_RESOLUTION)
    assert client.stats.malformed_lines == 2


def test_garbage_sent_to_the_device_is_survived(client, odrive, odrive_port) -> None:
    # Undecodable bytes, wrong arguments, a wrong axis, a forbidden write, an overlong line.
    odrive_port.write(b'\xff\xfe\n\x00zz 1\n c 1 nan\n f 7\n w axis1.error 3\n'
                      + b'x' * 600 + b'\n')
    assert client.read_feedback().pos_turns == pytest.approx(13.75, abs=PRINT_RESOLUTION)
    assert odrive.current_state == AXIS_STATE_IDLE and odrive.error == 0
    with pytest.raises(CommandRejectedError):
        client.read_int('axis1.no_such_property')


def test_client_without_checksums(odrive) -> None:
    with serial.serial_for_url(f'socket://127.0.0.1:{odrive.port}',
                               timeout=REPLY_TIMEOUT_S) as port:
        plain = ODriveAsciiClient(port, axis=1, timeout_s=REPLY_TIMEOUT_S, use_checksum=False)
        assert plain.read_float('vbus_voltage') == pytest.approx(24.0)
        assert plain.read_feedback().pos_turns == pytest.approx(13.75, abs=PRINT_RESOLUTION)


def test_emulator_binds_loopback_only(motor) -> None:
    with pytest.raises(ValueError):
        ODriveAsciiEmulator(motor.read, host='0.0.0.0')


# Gimbal board ----------------------------------------------------------------------------

CALIBRATION = GimbalBoardCalibration(
    elevation=GimbalCalibration(zero_offset_counts=300, direction=-1, counts_per_rev=4096),
    azimuth=GimbalCalibration(zero_offset_counts=9000, direction=1, counts_per_rev=16384))
PHI_RAD, DELTA_RAD = 0.7, -1.1
RECEIVE_DEADLINE_S = 5.0


def _collect(port: serial.Serial, parser: GimbalLineParser, count: int,
             until: Callable[[list[GimbalSample]], bool] = lambda samples: True
             ) -> list[GimbalSample]:
    """Read until ``count`` samples arrived and ``until(samples)`` holds; fail at the deadline."""
    samples: list[GimbalSample] = []
    deadline = time.monotonic() + RECEIVE_DEADLINE_S
    while len(samples) < count or not until(samples):
        assert time.monotonic() < deadline, f'only {len(samples)} samples, {parser.stats}'
        samples += parser.feed(port.read(256))
    return samples


@pytest.fixture
def board() -> Iterator[GimbalBoardEmulator]:
    with GimbalBoardEmulator(lambda: (PHI_RAD, DELTA_RAD), rate_hz=500.0,
                             calibration=CALIBRATION) as emulator:
        yield emulator


@pytest.fixture
def board_port(board: GimbalBoardEmulator) -> Iterator[serial.Serial]:
    with serial.serial_for_url(f'socket://127.0.0.1:{board.port}', timeout=0.05) as port:
        yield port


def _assert_true_angles(samples: list[GimbalSample]) -> None:
    for sample in samples:
        # Quantisation to the nearest count: half a count, plus float slack.
        assert sample.elevation_rad == pytest.approx(
            PHI_RAD, abs=0.5 * CALIBRATION.elevation.resolution_rad + 1e-12)
        assert sample.azimuth_rad == pytest.approx(
            DELTA_RAD, abs=0.5 * CALIBRATION.azimuth.resolution_rad + 1e-12)


def test_gimbal_lines_decode_to_the_true_angles(board_port) -> None:
    parser = GimbalLineParser(CALIBRATION)
    samples = _collect(board_port, parser, 20)
    _assert_true_angles(samples)
    # Only the first line after power-up is flagged. Opening the port flushes its input
    # (pyserial does, like a real serial port), so that line may or may not be received.
    assert all(bool(s.status & GimbalStatus.BOARD_RESET) == (s.seq == 0) for s in samples)
    assert [s.seq for s in samples] == list(range(samples[0].seq, samples[0].seq + len(samples)))
    assert parser.stats.corrupt_total == 0 and parser.stats.lines_missed == 0
    assert all(b.device_time_us > a.device_time_us for a, b in zip(samples, samples[1:]))


def test_gimbal_faults_are_counted_and_rejected(board, board_port) -> None:
    parser = GimbalLineParser(CALIBRATION)
    corrupt = parser.stats.corrupt
    samples = _collect(board_port, parser, 5)
    board.corrupt_checksums(3)
    samples += _collect(board_port, parser, 2, lambda _: corrupt[CorruptCause.BAD_CHECKSUM] == 3)
    board.skip_sequence(5)
    samples += _collect(board_port, parser, 2, lambda _: parser.stats.seq_gaps == 2)
    board.repeat_lines(2)
    samples += _collect(board_port, parser, 2, lambda _: parser.stats.seq_repeats == 2)
    board.inject_garbage(b'\x00\xff$GMB,1,2\r\nnoise')
    samples += _collect(board_port, parser, 2,
                        lambda _: corrupt[CorruptCause.MISSING_CHECKSUM] == 1)
    board.set_status(GimbalStatus.MAGNET_WEAK_AXIS1)
    flagged = _collect(board_port, parser, 1, lambda got: not got[-1].azimuth_valid)
    _assert_true_angles(samples + flagged)
    assert corrupt[CorruptCause.BAD_CHECKSUM] == 3
    assert corrupt[CorruptCause.MISSING_CHECKSUM] == 1
    assert parser.stats.corrupt_total == 4
    # The three corrupted lines and the five skipped ones are the missing numbers.
    assert parser.stats.lines_missed == 3 + 5
    assert parser.stats.seq_repeats == 2
    assert parser.stats.bytes_discarded >= len(b'\x00\xff') + len(b'noise')
    assert len({s.seq for s in samples}) == len(samples)
    assert not flagged[-1].azimuth_valid and flagged[-1].elevation_valid


def test_gimbal_silence_then_gap(board, board_port) -> None:
    parser = GimbalLineParser(CALIBRATION)
    _collect(board_port, parser, 3)
    board.set_silent(True)
    # Drain what was in flight, then the link must stay quiet.
    sent = board.lines_sent
    deadline = time.monotonic() + RECEIVE_DEADLINE_S
    while chunk := board_port.read(256):
        parser.feed(chunk)
        assert time.monotonic() < deadline, 'the board kept sending while silent'
    assert board.lines_sent == sent
    board.set_silent(False)
    _collect(board_port, parser, 2, lambda _: parser.stats.lines_missed > 0)
    assert parser.stats.seq_gaps == 1 and parser.stats.corrupt_total == 0


def test_gimbal_noise_is_seeded_and_of_the_requested_size() -> None:
    def run(seed: int) -> dict[int, int]:
        with GimbalBoardEmulator(lambda: (PHI_RAD, DELTA_RAD), rate_hz=1000.0,
                                 calibration=CALIBRATION, noise_std_counts=2.0,
                                 rng=np.random.default_rng(seed)) as emulator:
            with serial.serial_for_url(emulator.url, timeout=0.05) as port:
                parser = GimbalLineParser(CALIBRATION)
                return {s.seq: s.counts_axis1 for s in _collect(port, parser, 300)}

    first, second = run(5), run(5)
    # The same seed gives the same noise on every line both runs received (the first
    # lines may be flushed when the port opens, so the runs may start at different lines).
    common = sorted(set(first) & set(second))
    assert len(common) >= 250
    assert [first[seq] for seq in common] == [second[seq] for seq in common]
    counts = np.array([first[seq] for seq in sorted(first)][:300])
    true_counts = CALIBRATION.azimuth.counts_from_angle(DELTA_RAD)
    # 300 samples of sigma 2 (plus rounding, variance 1/12): the sample std is within
    # 1.7..2.4 with overwhelming probability, the mean within 0.5 count of the truth.
    assert 1.7 < np.std(counts) < 2.4
    assert abs(np.mean(counts) - true_counts) < 0.5
    with pytest.raises(ValueError):
        GimbalBoardEmulator(lambda: (0.0, 0.0), rate_hz=100.0, calibration=CALIBRATION,
                            noise_std_counts=1.0)


def _wait_for(condition: Callable[[], bool], what: str) -> None:
    deadline = time.monotonic() + RECEIVE_DEADLINE_S
    while not condition():
        assert time.monotonic() < deadline, f'timed out waiting for {what}'
        time.sleep(0.01)


def test_a_dropped_client_sees_the_end_of_the_connection_and_may_reconnect(board, motor,
                                                                           clock) -> None:
    """``drop_client``: the fault of a device reset or a cut cable, for both emulators."""
    assert board.drop_client() is False  # no client yet: nothing dropped
    parser = GimbalLineParser(CALIBRATION)
    with serial.serial_for_url(f'socket://127.0.0.1:{board.port}', timeout=0.05) as port:
        _collect(port, parser, 5)
        assert board.drop_client() is True and board.connections_dropped == 1
        # The client reads what was in flight, then the end of the stream (pyserial's
        # socket:// raises SerialException on a closed peer).
        with pytest.raises(serial.SerialException):
            deadline = time.monotonic() + RECEIVE_DEADLINE_S
            while time.monotonic() < deadline:
                port.read(256)
    with serial.serial_for_url(f'socket://127.0.0.1:{board.port}', timeout=0.05) as port:
        _assert_true_angles(_collect(port, GimbalLineParser(CALIBRATION), 5))
    assert board.connections_accepted == 2
    with ODriveAsciiEmulator(motor.read, axis=1, clock=clock) as odrive:
        for attempt in range(2):
            with serial.serial_for_url(f'socket://127.0.0.1:{odrive.port}',
                                       timeout=REPLY_TIMEOUT_S) as port:
                client = ODriveAsciiClient(port, axis=1, timeout_s=REPLY_TIMEOUT_S)
                client.configure_torque_control(watchdog_timeout_s=0.5)
                _wait_for(lambda: odrive.connections_accepted == attempt + 1, 'the client')
                if attempt == 0:
                    assert odrive.drop_client() is True
                    with pytest.raises((LinkError, NoReplyError)):
                        client.configure_torque_control(watchdog_timeout_s=0.5)
        assert odrive.connections_dropped == 1 and odrive.connections_accepted == 2
