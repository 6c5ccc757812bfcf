"""winch_driver and gimbal_driver as real processes against their emulators over TCP.

Each node runs as ``python -m tethered_uav_ros.nodes.<name>`` in the isolated environment of
``conftest.isolated_ros_env`` (LOCALHOST discovery, a reserved ROS_DOMAIN_ID) and talks to an
emulator thread of this test process on ``socket://127.0.0.1:<port>``; an in-process rclpy node
(own context) publishes commands and observes topics and ``/diagnostics``. Every wait polls
with a deadline; none of them is a timing assertion. The stale-command logic is also tested
in-process with an injected clock.
"""

import contextlib
import math
from pathlib import Path
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from sensor_msgs.msg import JointState

from ros_testing import NodeProcess, RosProbe
from tethered_uav_ros.drivers.device_link import ReconnectBackoff
from tethered_uav_ros.drivers.winch import CommandLimits, CommandSupervisor, next_deadline_s
from tethered_uav_ros.nodes.gimbal_driver import GimbalDriverNode
from tethered_uav_ros.nodes.winch_driver import WinchDriverNode, disable_nagle
from tethered_uav_ros.ros.diagnostics import ERROR, OK, STALE, WARN
from tethered_uav_ros.ros.messages import joint_state, stamp_to_seconds
from tethered_uav_ros.ros.qos import COMMAND, SENSOR
from tethered_uav_ros.protocols.gimbal_board import (GimbalBoardCalibration, GimbalCalibration,
                                                     GimbalStatus)
from tethered_uav_ros.protocols.odrive_ascii import (AXIS_ERROR_WATCHDOG_TIMER_EXPIRED,
                                                     AXIS_STATE_CLOSED_LOOP_CONTROL,
                                                     AXIS_STATE_IDLE, WinchGeometry,
                                                     open_serial_port)
from tethered_uav_ros.sim.device_emulators import GimbalBoardEmulator, ODriveAsciiEmulator

REPO_ROOT = Path(__file__).resolve().parents[1]
# Generous bounds for start-up and discovery on a loaded 2-core machine; each wait ends as
# soon as its condition holds (typically well under a second), the bound only turns a hang
# into a failure.
WAIT_S = 20.0
EXIT_TIMEOUT_S = 15.0
POLL_S = 0.02
# The emulator prints torques and positions with 6 decimals ('%.6f'): 5e-7 of rounding, so
# 2e-6 is a tolerance that still catches any wrong factor, sign or offset.
PRINT_TOL = 2e-6

WINCH_DIAG = 'winch_driver: winch'
GIMBAL_DIAG = 'gimbal_driver: gimbal'

# Asymmetric winch geometry: a sign, radius, gear or offset error changes every expectation.
RADIUS_M = 0.04
GEAR = 4.0
DIRECTION = -1
ZERO_TURNS = 100.0
LENGTH_AT_ZERO_M = 5.0
TORQUE_LIMIT_NM = 0.2
SAFE_TORQUE_NM = 0.02
#: The winch's stale command ramps to the failsafe link force, a cable's link.force_min of
#: tension: taubar_W = -1.5 N, at the motor direction * taubar_W * r_W / gear = +0.015 N m.
LINK_FORCE_MIN_N = 1.5
STALE_TORQUE_NM = DIRECTION * -LINK_FORCE_MIN_N * RADIUS_M / GEAR
METRES_PER_TURN = DIRECTION * 2.0 * math.pi * RADIUS_M / GEAR


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------

class Probe(RosProbe):
    """The driver tests' observer: joint states by topic, and every diagnostics status."""

    def __init__(self) -> None:
        super().__init__('driver_test_probe', WAIT_S, POLL_S)
        self.diag_history: dict[str, list[dict[str, str]]] = {}
        self.messages: dict[str, list[JointState]] = {}
        self.record_diagnostics()

    def listen(self, topic: str) -> list[JointState]:
        received: list[JointState] = []
        self.messages[topic] = received
        self.node.create_subscription(JointState, topic, received.append, SENSOR)
        return received

    def on_status(self, name: str, values: dict[str, str]) -> None:
        self.diag_history.setdefault(name, []).append(values)

    def diag(self, name: str, key: str, default: str = '') -> str:
        return self.diagnostics.get(name, {}).get(key, default)

    def count(self, name: str, key: str) -> float:
        return float(self.diag(name, key, 'nan'))


@pytest.fixture
def probe(isolated_ros_env):
    # isolated_ros_env exported the domain id and LOCALHOST discovery to os.environ, which
    # rclpy.init reads, so the probe joins the nodes' domain.
    p = Probe()
    yield p
    p.close()


class MotorState:
    """The emulated motor position [turns] and velocity [turns/s], settable by the test."""

    def __init__(self, pos_turns: float, vel_turns_s: float) -> None:
        self.value = (pos_turns, vel_turns_s)

    def __call__(self) -> tuple[float, float]:
        return self.value


class TorqueLog:
    """Every applied-torque change of the emulator (called from its server thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: list[float] = []

    def __call__(self, torque_nm: float) -> None:
        with self._lock:
            self._values.append(torque_nm)

    def values(self) -> list[float]:
        with self._lock:
            return list(self._values)


def winch_params(url: str, actuator_mode: str = 'active', extra: str = '') -> str:
    return f"""/**:
  ros__parameters:
    actuator:
      mode: {actuator_mode}
      radius: {RADIUS_M}
    link:
      force_min: {LINK_FORCE_MIN_N}
winch_driver:
  ros__parameters:
    port_url: {url}
    direction: {DIRECTION}
    zero_turns: {ZERO_TURNS}
    length_at_zero_m: {LENGTH_AT_ZERO_M}
    gear_ratio: {GEAR}
    torque_limit_nm: {TORQUE_LIMIT_NM}
    safe_torque_nm: {SAFE_TORQUE_NM}
    timeout_s: 0.2
    feedback_rate_hz: 40.0
    watchdog_timeout_s: 2.0
    command_timeout_s: 0.3
    hold_time_s: 0.6
    ramp_rate_nm_s: 0.3
    status_period_s: 0.1
    reconnect_min_s: 0.05
    reconnect_max_s: 0.2
    diagnostics_period_s: 0.1
{extra}"""


def command(force_n: float, name: str = 'link_length') -> JointState:
    return joint_state(0.0, [name], effort=[force_n])


class Paced:
    """Calls ``fn`` at most every ``period_s`` (spin loops return early on every callback)."""

    def __init__(self, fn, period_s: float = 0.05) -> None:
        self.fn = fn
        self.period_s = period_s
        self._last_s = -math.inf

    def __call__(self) -> None:
        now = time.monotonic()
        if now - self._last_s >= self.period_s:
            self._last_s = now
            self.fn()


def near(a: float, b: float, tol: float = PRINT_TOL) -> bool:
    return abs(a - b) <= tol


# --------------------------------------------------------------------------------------------
# In-process: stale-command protection and backoff with injected times
# --------------------------------------------------------------------------------------------

def _supervisor() -> CommandSupervisor:
    geometry = WinchGeometry(RADIUS_M, DIRECTION, ZERO_TURNS, LENGTH_AT_ZERO_M, GEAR)
    limits = CommandLimits(TORQUE_LIMIT_NM, command_timeout_s=0.3, hold_time_s=0.6,
                           safe_torque_nm=SAFE_TORQUE_NM, ramp_rate_nm_s=0.3)
    return CommandSupervisor(geometry, limits, start_s=0.0, stale_force_n=-LINK_FORCE_MIN_N)


def test_command_supervisor_converts_clamps_holds_then_ramps():
    sup = _supervisor()
    assert math.isclose(STALE_TORQUE_NM, 0.015, rel_tol=1e-12)
    # Before any command: a ramp from 0 to the safe torque (0.02 N m at 0.3 N m/s: 1/15 s).
    assert sup.output(0.0) == (0.0, 'waiting_command')
    assert sup.output(1.0) == (SAFE_TORQUE_NM, 'waiting_command')
    # 7.5 N * 0.04 m / 4 with direction -1: -0.075 N m; the exact formula, rounding only.
    assert math.isclose(sup.command(7.5, 10.0), -0.075, rel_tol=1e-12)
    assert sup.output(10.25) == (sup.commanded_torque_nm, 'ok')
    assert sup.output(10.85) == (sup.commanded_torque_nm, 'stale_hold')
    torque, phase = sup.output(11.0)
    # 0.1 s into the ramp at 0.3 N m/s: 0.03 N m from -0.075 towards the stale torque.
    assert phase == 'stale_ramp' and math.isclose(torque, -0.045, rel_tol=1e-9)
    # Not the idle drum of safe_torque_nm: the cable's force_min of tension.
    assert sup.output(20.0) == (STALE_TORQUE_NM, 'stale_ramp')
    # -40 N needs +0.4 N m: clamped to the limit and counted (the ramp back: the next test).
    assert sup.command(-40.0, 30.0) == TORQUE_LIMIT_NM and sup.clamps == 1
    assert math.isclose(sup.command(-2.5, 30.1), 0.025, rel_tol=1e-12) and sup.clamps == 1
    with pytest.raises(ValueError, match='winch_force_n=nan'):
        sup.command(math.nan, 32.0)
    with pytest.raises(ValueError, match='safe_torque_nm=0.5'):
        CommandLimits(0.2, 0.3, 0.6, 0.5, 0.3)


def test_command_supervisor_ramps_back_from_the_stale_torque_and_holds_what_it_applied():
    """The first command after a stale one does not step the drum torque (a stalled controller).

    Before, the stale ramp ended at an idle drum (0 N m) and the first command after the stall
    was applied at once: in SITL the cable went slack while the vehicle flew on, and the
    command snapped it taut again (``stop1.5_controller``).
    """
    sup = _supervisor()
    assert math.isclose(sup.command(-5.0, 0.0), 0.05, rel_tol=1e-12)
    assert sup.output(0.1) == (0.05, 'ok')  # an ordinary command is applied at once
    assert sup.output(5.0) == (STALE_TORQUE_NM, 'stale_ramp')
    # Back after the stall with -15 N (0.15 N m): from 0.015 N m at 0.3 N m/s.
    sup.command(-15.0, 5.0)
    assert sup.output(5.0) == (STALE_TORQUE_NM, 'resume_ramp')
    torque, phase = sup.output(5.2)
    assert phase == 'resume_ramp' and math.isclose(torque, 0.075, rel_tol=1e-9)
    # A command during the ramp restarts it from the torque applied then (0.075 N m).
    sup.command(-20.0, 5.2)
    torque, phase = sup.output(5.4)
    assert phase == 'resume_ramp' and math.isclose(torque, 0.135, rel_tol=1e-9)
    # Again at 5.5 s (from 0.165 N m), reached 0.12 s later: the command itself, and the next
    # one at once.
    sup.command(-20.0, 5.5)
    assert sup.output(5.62) == (TORQUE_LIMIT_NM, 'ok')
    sup.command(-3.0, 5.62)
    assert sup.output(5.62) == (sup.commanded_torque_nm, 'ok')
    # Stale again in the middle of a ramp back: the torque applied when it turned stale is
    # held, not the command it was ramping to.
    sup.output(20.0)
    sup.command(-15.0, 20.0)
    assert sup.output(20.4) == (sup.output(20.3)[0], 'stale_hold')
    assert math.isclose(sup.output(20.4)[0], STALE_TORQUE_NM + 0.09, rel_tol=1e-9)
    with pytest.raises(ValueError, match='stale_force_n=inf'):
        CommandSupervisor(sup.geometry, sup.limits, 0.0, stale_force_n=math.inf)


def test_reconnect_backoff_doubles_up_to_the_bound_and_resets():
    backoff = ReconnectBackoff(0.1, 0.35)
    assert backoff.ready(0.0)
    assert [backoff.failure(0.0) for _ in range(4)] == [0.1, 0.2, 0.35, 0.35]
    assert not backoff.ready(0.3) and backoff.ready(0.35)
    backoff.success()
    assert backoff.ready(0.0) and backoff.failure(1.0) == 0.1


# --------------------------------------------------------------------------------------------
# winch_driver against ODriveAsciiEmulator
# --------------------------------------------------------------------------------------------

def test_winch_driver_units_signs_clamps_malformed_and_stale_hold_then_ramp(
        isolated_ros_env, tmp_path, processes, probe):
    motor = MotorState(ZERO_TURNS + 11.25, 2.0)
    torques = TorqueLog()
    with ODriveAsciiEmulator(motor, torque_sink=torques) as emulator:
        node = NodeProcess('winch_driver', isolated_ros_env, tmp_path,
                           params_text=winch_params(emulator.url))
        processes.append(node)
        feedback = probe.listen('winch/joint_state')
        pub = probe.node.create_publisher(JointState, 'winch/command', COMMAND)

        # Feedback: 11.25 turns past zero with direction -1 are 0.7069 m less link.
        expected_l = LENGTH_AT_ZERO_M + 11.25 * METRES_PER_TURN
        assert math.isclose(expected_l, 5.0 - 0.706858, abs_tol=1e-6)
        assert probe.spin_until(lambda: feedback and emulator.current_state
                                == AXIS_STATE_CLOSED_LOOP_CONTROL), node.all_output()
        msg = feedback[-1]
        assert list(msg.name) == ['link_length']
        assert near(msg.position[0], expected_l) and near(msg.velocity[0], 2.0 * METRES_PER_TURN)
        assert stamp_to_seconds(msg.header.stamp) > 0.0
        assert emulator.watchdog_enabled and emulator.watchdog_timeout_s == 2.0

        # Asymmetric commands: +7.5 N -> -0.075 N m, -2.5 N -> +0.025 N m at the motor.
        for force_n, torque_nm in ((7.5, -0.075), (-2.5, 0.025)):
            send = Paced(lambda f=force_n: pub.publish(command(f)))
            assert probe.spin_until(lambda t=torque_nm: near(emulator.commanded_torque_nm, t),
                                    action=send), (force_n, emulator.commanded_torque_nm)
        # -40 N needs +0.4 N m: clamped to torque_limit_nm, and the clamp is counted.
        send_clamped = Paced(lambda: pub.publish(command(-40.0)))
        assert probe.spin_until(lambda: near(emulator.commanded_torque_nm, TORQUE_LIMIT_NM)
                                and probe.count(WINCH_DIAG, 'clamps') >= 1, action=send_clamped)

        # Malformed commands are counted and rejected; valid ones keep the state 'ok'. The
        # command QoS keeps only the newest message, so each is sent until it is counted.
        bad_length = joint_state(0.0, ['link_length', 'x'], effort=[1.0, 2.0])
        bad_length.effort = [1.0]
        for n, bad in enumerate((command(1.0, name='wrong'), command(math.nan), bad_length)):
            send_bad = Paced(lambda b=bad: pub.publish(b), period_s=0.3)
            assert probe.spin_until(lambda n=n: probe.count(WINCH_DIAG, 'rejected_commands')
                                    >= n + 1, action=send_bad), probe.diagnostics[WINCH_DIAG]
        assert probe.spin_until(lambda: probe.diag(WINCH_DIAG, 'state') == 'ok'
                                and near(emulator.commanded_torque_nm, TORQUE_LIMIT_NM),
                                action=send_clamped), probe.diagnostics[WINCH_DIAG]
        assert near(float(probe.diag(WINCH_DIAG, 'commanded_torque_nm')), TORQUE_LIMIT_NM)

        # Silence: hold, then ramp to the safe torque (the emulator logs every change).
        before = len(torques.values())
        history = probe.diag_history[WINCH_DIAG]
        start = len(history)
        assert probe.spin_until(lambda: near(emulator.commanded_torque_nm, STALE_TORQUE_NM)
                                and probe.diag(WINCH_DIAG, 'state') == 'stale_ramp')
        states = [h['state'] for h in history[start:]]
        assert 'stale_hold' in states and 'stale_ramp' in states
        assert states.index('stale_hold') < states.index('stale_ramp'), states
        ramp = torques.values()[before:]
        # 0.2 -> 0.015 N m at 0.3 N m/s takes 0.62 s: several intermediate values, decreasing.
        assert len(ramp) >= 3 and near(ramp[-1], STALE_TORQUE_NM), ramp
        assert all(b < a for a, b in zip([TORQUE_LIMIT_NM] + ramp, ramp)), ramp
        assert probe.diagnostics[WINCH_DIAG]['_level'] == '1'
        assert node.alive()

        assert node.stop(signal.SIGINT, EXIT_TIMEOUT_S) == 0, node.all_output()
        # A clean exit zeroes the torque and idles the axis.
        assert emulator.current_state == AXIS_STATE_IDLE and emulator.commanded_torque_nm == 0.0


def test_winch_driver_survives_garbage_lost_replies_device_errors_and_link_loss(
        isolated_ros_env, tmp_path, processes, probe):
    motor = MotorState(ZERO_TURNS, 0.0)
    emulator = ODriveAsciiEmulator(motor)
    emulator.start()
    try:
        port = emulator.port
        node = NodeProcess('winch_driver', isolated_ros_env, tmp_path,
                           params_text=winch_params(emulator.url))
        processes.append(node)
        feedback = probe.listen('winch/joint_state')
        assert probe.spin_until(lambda: emulator.current_state == AXIS_STATE_CLOSED_LOOP_CONTROL
                                and probe.diag(WINCH_DIAG, 'state') == 'waiting_command'
                                and feedback), node.all_output()

        def feedback_resumes() -> bool:
            mark = len(feedback)
            return probe.spin_until(lambda: len(feedback) > mark)

        # A garbage line before a reply is skipped; bytes glued to a reply spoil it.
        emulator.inject_garbage(b'\x00\xffnoise\r\n')
        assert probe.spin_until(lambda: probe.count(WINCH_DIAG, 'malformed_lines') >= 1)
        emulator.inject_garbage(b'\xfe\x01')
        assert probe.spin_until(lambda: probe.count(WINCH_DIAG, 'bad_replies') >= 1)
        emulator.drop_replies(3)
        assert probe.spin_until(lambda: probe.count(WINCH_DIAG, 'no_reply') >= 1)
        assert feedback_resumes() and node.alive()

        # A watchdog-only error is cleared and the axis re-armed.
        emulator.set_error(AXIS_ERROR_WATCHDOG_TIMER_EXPIRED)
        assert probe.spin_until(lambda: probe.count(WINCH_DIAG, 'watchdog_trips') >= 1
                                and emulator.current_state == AXIS_STATE_CLOSED_LOOP_CONTROL
                                and emulator.error == 0)

        # Link loss: reported, then the driver reconnects to a new emulator and re-arms.
        emulator.stop()
        assert probe.spin_until(lambda: probe.diag(WINCH_DIAG, 'state') == 'disconnected')
        assert probe.diagnostics[WINCH_DIAG]['_level'] == str(ERROR)
        emulator = ODriveAsciiEmulator(motor, port=port)
        emulator.start()
        assert probe.spin_until(lambda: emulator.current_state == AXIS_STATE_CLOSED_LOOP_CONTROL
                                and probe.count(WINCH_DIAG, 'connects') >= 2)
        assert feedback_resumes()

        # Any other device error: the axis stays disarmed, reported with its code.
        emulator.set_error(0x1)
        assert probe.spin_until(lambda: probe.diag(WINCH_DIAG, 'state') == 'device_error'
                                and probe.diag(WINCH_DIAG, 'device_error_code') == '0x1')
        assert probe.diagnostics[WINCH_DIAG]['_level'] == str(ERROR)
        assert emulator.current_state == AXIS_STATE_IDLE
        # Feedback keeps flowing while disarmed.
        assert feedback_resumes() and node.alive()
        counts = {key: probe.count(WINCH_DIAG, key) for key in (
            'link_errors', 'device_errors', 'arms')}
        assert counts['link_errors'] >= 1 and counts['device_errors'] >= 1, counts
        assert counts['arms'] >= 3, counts  # first start, after the watchdog, after reconnect
        assert node.stop(signal.SIGINT, EXIT_TIMEOUT_S) == 0, node.all_output()
        assert 'motor controller reports axis error 0x1' in node.all_output()
    finally:
        emulator.stop()


def test_winch_driver_read_only_for_a_passive_winch_never_commands(
        isolated_ros_env, tmp_path, processes, probe):
    motor = MotorState(ZERO_TURNS - 2.0, -0.5)
    torques = TorqueLog()
    with ODriveAsciiEmulator(motor, torque_sink=torques) as emulator:
        node = NodeProcess('winch_driver', isolated_ros_env, tmp_path,
                           params_text=winch_params(emulator.url, actuator_mode='passive'))
        processes.append(node)
        feedback = probe.listen('winch/joint_state')
        pub = probe.node.create_publisher(JointState, 'winch/command', COMMAND)
        send = Paced(lambda: pub.publish(command(7.5)))
        assert probe.spin_until(lambda: feedback
                                and probe.count(WINCH_DIAG, 'ignored_commands') >= 2
                                and probe.diag(WINCH_DIAG, 'mode') == 'read_only',
                                action=send), node.all_output()
        assert near(feedback[-1].position[0], LENGTH_AT_ZERO_M - 2.0 * METRES_PER_TURN)
        assert near(feedback[-1].velocity[0], -0.5 * METRES_PER_TURN)
        assert probe.diag(WINCH_DIAG, 'state') == 'ok'
        assert probe.diagnostics[WINCH_DIAG]['_level'] == str(OK)
        assert node.stop(signal.SIGINT, EXIT_TIMEOUT_S) == 0, node.all_output()
        # Never armed, never commanded a torque, never touched the watchdog.
        assert emulator.current_state == AXIS_STATE_IDLE and not emulator.watchdog_enabled
        assert torques.values() == [] and emulator.commanded_torque_nm == 0.0


# --------------------------------------------------------------------------------------------
# gimbal_driver against GimbalBoardEmulator
# --------------------------------------------------------------------------------------------

ELEVATION_CAL = GimbalCalibration(1000, 1, 4096)
AZIMUTH_CAL = GimbalCalibration(12000, -1, 16384)
GIMBAL_PARAMS = """gimbal_driver:
  ros__parameters:
    port_url: URL
    elevation:
      zero_offset_counts: 1000
      direction: 1
      counts_per_rev: 4096
    azimuth:
      zero_offset_counts: 12000
      direction: -1
      counts_per_rev: 16384
    expected_rate_hz: 100.0
    stale_timeout_s: 0.3
    reconnect_min_s: 0.05
    reconnect_max_s: 0.2
    diagnostics_period_s: 0.1
"""


class Angles:
    """The emulated link direction (phi, delta) [rad] in F_C, settable by the test."""

    def __init__(self, phi_rad: float, delta_rad: float) -> None:
        self.value = (phi_rad, delta_rad)

    def __call__(self) -> tuple[float, float]:
        return self.value


def test_gimbal_driver_angles_faults_invalid_axes_silence_and_link_loss(
        isolated_ros_env, tmp_path, processes, probe):
    angles = Angles(0.3, -0.2)
    calibration = GimbalBoardCalibration(ELEVATION_CAL, AZIMUTH_CAL)
    emulator = GimbalBoardEmulator(angles, 100.0, calibration)
    emulator.start()
    try:
        port = emulator.port
        node = NodeProcess('gimbal_driver', isolated_ros_env, tmp_path,
                           params_text=GIMBAL_PARAMS.replace('URL', emulator.url))
        processes.append(node)
        received = probe.listen('gimbal/joint_state')

        def sees(phi: float, delta: float) -> bool:
            if not received:
                return False
            msg = received[-1]
            # The emulator rounds to the nearest count: within half a count (+ float noise).
            return (list(msg.name) == ['elevation', 'azimuth']
                    and abs(msg.position[0] - phi) <= ELEVATION_CAL.resolution_rad / 2 + 1e-12
                    and abs(msg.position[1] - delta) <= AZIMUTH_CAL.resolution_rad / 2 + 1e-12)

        assert probe.spin_until(lambda: sees(0.3, -0.2)), node.all_output()
        assert stamp_to_seconds(received[-1].header.stamp) > 0.0
        angles.value = (-0.5, 2.5)
        assert probe.spin_until(lambda: sees(-0.5, 2.5))
        stamps = [stamp_to_seconds(m.header.stamp) for m in received[-20:]]
        assert all(b > a for a, b in zip(stamps, stamps[1:])), stamps
        assert probe.spin_until(lambda: probe.diag(GIMBAL_DIAG, '_level') == str(OK))

        # Corrupt checksums, garbage with a truncated line and lost lines: the 3 corrupt
        # lines and the 5 skipped sequence numbers make one gap of 8.
        before = {key: probe.count(GIMBAL_DIAG, key) for key in ('lines_missed', 'seq_gaps')}
        emulator.corrupt_checksums(3)
        emulator.inject_garbage(b'\x00\xffnoise$GMB,12,34')
        emulator.skip_sequence(5)
        assert probe.spin_until(lambda: probe.count(GIMBAL_DIAG, 'corrupt_bad_checksum') >= 3
                                and probe.count(GIMBAL_DIAG, 'corrupt_truncated') >= 1
                                and probe.count(GIMBAL_DIAG, 'lines_missed')
                                >= before['lines_missed'] + 8), (
            str(probe.diagnostics.get(GIMBAL_DIAG)))
        assert probe.count(GIMBAL_DIAG, 'lines_missed') == before['lines_missed'] + 8
        assert probe.count(GIMBAL_DIAG, 'seq_gaps') == before['seq_gaps'] + 1
        assert probe.count(GIMBAL_DIAG, 'corrupt_bad_checksum') == 3
        assert probe.count(GIMBAL_DIAG, 'bytes_discarded') >= 7  # '\x00\xffnoise'
        emulator.repeat_lines(2)
        assert probe.spin_until(lambda: probe.count(GIMBAL_DIAG, 'seq_repeats') >= 2)
        mark = len(received)
        assert probe.spin_until(lambda: len(received) > mark + 10 and sees(-0.5, 2.5))

        # An invalid azimuth: nothing is published while it lasts, the lines are counted.
        emulator.set_status(GimbalStatus.MAGNET_WEAK_AXIS1)
        assert probe.spin_until(lambda: probe.diag(GIMBAL_DIAG, 'last_status') == '0x0002')
        published = probe.count(GIMBAL_DIAG, 'published')
        invalid = probe.count(GIMBAL_DIAG, 'invalid_azimuth')
        assert probe.spin_until(lambda: probe.count(GIMBAL_DIAG, 'invalid_azimuth')
                                >= invalid + 10)
        assert probe.count(GIMBAL_DIAG, 'published') == published
        assert probe.count(GIMBAL_DIAG, 'invalid_elevation') == 0
        assert probe.diag(GIMBAL_DIAG, '_level') in (str(WARN), str(STALE))
        emulator.set_status(0)

        # Silence: STALE; on resume the skipped sequence numbers are counted as a gap.
        missed = probe.count(GIMBAL_DIAG, 'lines_missed')
        emulator.set_silent(True)
        assert probe.spin_until(lambda: probe.diag(GIMBAL_DIAG, '_level') == str(STALE))
        emulator.set_silent(False)
        assert probe.spin_until(lambda: probe.diag(GIMBAL_DIAG, '_level') == str(OK)
                                and probe.count(GIMBAL_DIAG, 'lines_missed') > missed)

        # Link loss and reconnection to a new board on the same port.
        emulator.stop()
        assert probe.spin_until(lambda: probe.diag(GIMBAL_DIAG, 'connected') == 'False')
        assert probe.diag(GIMBAL_DIAG, '_level') == str(ERROR)
        emulator = GimbalBoardEmulator(angles, 100.0, calibration, port=port)
        emulator.start()
        mark = len(received)
        assert probe.spin_until(lambda: len(received) > mark and probe.diag(
            GIMBAL_DIAG, '_level') == str(OK) and probe.count(GIMBAL_DIAG, 'connects') >= 2)
        assert node.alive()
        assert node.stop(signal.SIGINT, EXIT_TIMEOUT_S) == 0, node.all_output()
    finally:
        emulator.stop()


# --------------------------------------------------------------------------------------------
# Start-up: parameter errors and --help
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize('module, params, expected', [
    ('winch_driver', 'winch_driver:\n  ros__parameters:\n    safe_torque_nm: 0.5\n'
     '    torque_limit_nm: 0.2\n',
     'invalid parameter safe_torque_nm=0.5: |safe_torque_nm| must be <= torque_limit_nm (0.2)'),
    ('winch_driver', 'winch_driver:\n  ros__parameters:\n    feedback_rate_hz: 5000.0\n',
     'invalid parameter feedback_rate_hz=5000.0: must lie in [1.0, 1000.0]'),
    ('winch_driver', '/**:\n  ros__parameters:\n    actuator:\n      mode: fixed\n'
     'winch_driver:\n  ros__parameters:\n    mode: active\n',
     "invalid parameter mode='active': must not be 'active' when actuator.mode is 'fixed'"),
    ('gimbal_driver', 'gimbal_driver:\n  ros__parameters:\n    elevation:\n'
     '      zero_offset_counts: 5000\n',
     'invalid parameter elevation.zero_offset_counts=5000: must be < counts_per_rev (4096)'),
    ('gimbal_driver', 'gimbal_driver:\n  ros__parameters:\n    expected_rate_hz: 100\n',
     'invalid parameter expected_rate_hz=100: must be a double (write 100.0, not 100)'),
], ids=['winch-cross-rule', 'winch-range', 'winch-mode-vs-actuator', 'gimbal-cross-rule',
        'gimbal-type'])
def test_invalid_params_file_exits_with_code_2_naming_parameter_value_and_rule(
        isolated_ros_env, tmp_path, processes, module, params, expected):
    node = NodeProcess(module, isolated_ros_env, tmp_path, params_text=params)
    processes.append(node)
    try:
        code = node.process.wait(timeout=WAIT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f'{module} kept running with an invalid params file')
    output = node.all_output()
    assert code == 2, output
    assert 'FATAL' in output and expected in output and 'Fix it in the params file' in output


@pytest.mark.parametrize('module', ['winch_driver', 'gimbal_driver'])
def test_help_prints_usage_and_exits_0_without_starting_ros(isolated_ros_env, module):
    env = dict(isolated_ros_env)
    # rclpy.init fails on a non-numeric domain id, so exit code 0 proves ROS was not started.
    env['ROS_DOMAIN_ID'] = 'not-a-number'
    result = subprocess.run([sys.executable, '-m', f'tethered_uav_ros.nodes.{module}', '--help'],
                            cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                            timeout=WAIT_S)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f'usage: {module}') and 'port_url' in result.stdout


# --------------------------------------------------------------------------------------------
# In-process: the device thread (no polling timer, link drop, stop while blocked)
# --------------------------------------------------------------------------------------------

@contextlib.contextmanager
def in_process(factory, params_text: str, tmp_path: Path):
    """``factory()`` built in this process on the default context (never spun).

    Nothing spins the node's executor, so whatever it publishes comes from its device
    thread. The test may destroy the node itself; otherwise it is destroyed on exit.
    """
    import rclpy
    params = tmp_path / 'in_process.yaml'
    params.write_text(params_text)
    # The isolated_ros_env fixture exported the domain id and LOCALHOST discovery.
    rclpy.init(args=['--ros-args', '--params-file', str(params)])
    node = None
    try:
        node = factory()
        yield node
    finally:
        if node is not None and node.device.running:
            node.destroy_node()
        rclpy.try_shutdown()


def executor_timer_periods_s(node) -> list[float]:
    return sorted(timer.timer_period_ns * 1e-9 for timer in node.timers)


def refused_url() -> str:
    """A loopback port nothing listens on: every connection attempt is refused."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(('127.0.0.1', 0))
        return f'socket://127.0.0.1:{sock.getsockname()[1]}'


# Long enough that a reconnection wait that ignores the stop outlasts the stop's join bound
# (read_timeout_s + 1 s for the gimbal, 6 * 2 * timeout_s + 1 s for the winch).
LONG_BACKOFF = '    reconnect_min_s: 30.0\n    reconnect_max_s: 30.0\n'
# Time given to the thread to get from the failed attempt (its log line) into the backoff
# wait. Not an assertion on timing: on a slower machine the stop may land before the wait,
# which passes for a correct driver too; it only weakens the check against a blocking sleep.
SETTLE_S = 0.5


def stop_during_backoff(probe, node) -> None:
    """One refused connection, then the node is destroyed during the 30 s backoff wait."""
    assert probe.spin_until(lambda: node.status()[2]['reconnect_failures'] >= 1)
    probe.spin_until(lambda: False, timeout_s=SETTLE_S)
    # Still one failure: the thread is waiting out the backoff, not retrying.
    assert node.status()[2]['reconnect_failures'] == 1
    node.destroy_node()
    assert not node.device.running and node.device.errors == 0


def test_next_deadline_keeps_the_grid_and_skips_missed_cycles():
    # Exact binary fractions: no rounding in the comparisons.
    assert next_deadline_s(1.0, 0.25, 1.0) == 1.25       # on time
    assert next_deadline_s(1.0, 0.25, 1.125) == 1.25     # late within the period
    assert next_deadline_s(1.0, 0.25, 1.25) == 1.5       # exactly one period late: skip one
    assert next_deadline_s(1.0, 0.25, 1.875) == 2.0      # 3.5 periods late: one cycle, not 4
    with pytest.raises(ValueError, match='period_s=0.0'):
        next_deadline_s(1.0, 0.0, 1.0)
    with pytest.raises(ValueError, match='deadline_s=-inf'):
        next_deadline_s(-math.inf, 0.25, 1.0)


def test_disable_nagle_sets_tcp_nodelay_on_a_socket_port():
    def nodelay(port) -> int:
        with socket.fromfd(port.fileno(), socket.AF_INET, socket.SOCK_STREAM) as sock:
            return sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)

    with ODriveAsciiEmulator(MotorState(0.0, 0.0)) as emulator:
        port = open_serial_port(emulator.url, 0.2)
        try:
            assert nodelay(port) == 0  # pyserial's default: the option matters
            disable_nagle(port)
            assert nodelay(port) != 0
            # The duplicate descriptor was closed, the port still works.
            port.write(b'f 0\n')
            assert port.readline().endswith(b'\r\n')
        finally:
            port.close()


def test_gimbal_driver_thread_publishes_without_executor_and_reconnects_after_a_drop(
        isolated_ros_env, tmp_path, probe):
    angles = Angles(0.3, -0.2)
    calibration = GimbalBoardCalibration(ELEVATION_CAL, AZIMUTH_CAL)
    emulator = GimbalBoardEmulator(angles, 100.0, calibration)
    emulator.start()
    params = GIMBAL_PARAMS.replace('URL', emulator.url) + '    read_timeout_s: 0.2\n'
    try:
        with in_process(GimbalDriverNode, params, tmp_path) as node:
            # The only executor timer is the diagnostics one (0.1 s); no polling timer.
            assert executor_timer_periods_s(node) == [pytest.approx(0.1, abs=1e-9)]
            received = probe.listen('gimbal/joint_state')
            assert probe.spin_until(lambda: len(received) >= 5), node.status()

            # The link drops mid-stream: the thread counts it, reconnects and streams again.
            emulator.stop()
            assert probe.spin_until(lambda: node.status()[2]['link_errors'] >= 1)
            assert node.status()[2]['connected'] is False
            emulator = GimbalBoardEmulator(angles, 100.0, calibration, port=emulator.port)
            emulator.start()
            mark = len(received)
            assert probe.spin_until(lambda: node.status()[2]['connects'] >= 2
                                    and len(received) > mark + 5), node.status()
            assert node.device.running and node.device.errors == 0

            # A silent board leaves the thread in its wait on the port, which ends within
            # read_timeout_s (0.2 s), well inside the 1 s given to the stop. The thread is
            # stopped before destroy_node: closing a socket port would end the wait anyway,
            # a serial device's would not.
            emulator.set_silent(True)
            assert probe.spin_until(lambda: node.status()[2]['age_s'] > 0.3)
            node.device.stop(1.0)
            assert not node.device.running and node.device.errors == 0
            node.destroy_node()
    finally:
        emulator.stop()


def test_gimbal_driver_stop_ends_a_reconnection_wait(isolated_ros_env, tmp_path, probe):
    params = GIMBAL_PARAMS.replace('URL', refused_url()).replace(
        '    reconnect_min_s: 0.05\n    reconnect_max_s: 0.2\n', LONG_BACKOFF)
    with in_process(GimbalDriverNode, params, tmp_path) as node:
        assert node.status()[1] == 'disconnected'
        stop_during_backoff(probe, node)


def test_winch_driver_cycles_in_its_thread_and_stops_while_the_device_is_silent(
        isolated_ros_env, tmp_path, probe):
    motor = MotorState(ZERO_TURNS + 11.25, 2.0)
    with ODriveAsciiEmulator(motor) as emulator:
        with in_process(WinchDriverNode, winch_params(emulator.url), tmp_path) as node:
            # Only the diagnostics timer (0.1 s): the 40 Hz cycle is not an executor timer.
            assert executor_timer_periods_s(node) == [pytest.approx(0.1, abs=1e-9)]
            feedback = probe.listen('winch/joint_state')
            # Armed and publishing with no executor spinning the node.
            assert probe.spin_until(lambda: len(feedback) >= 5 and emulator.current_state
                                    == AXIS_STATE_CLOSED_LOOP_CONTROL), node.status()
            assert near(feedback[-1].position[0], LENGTH_AT_ZERO_M + 11.25 * METRES_PER_TURN)
            assert node.state() == 'waiting_command'

            # The device stops answering: requests time out in the thread, counted.
            emulator.drop_replies(10 ** 6)
            assert probe.spin_until(lambda: node.status()[2]['no_reply'] >= 2)
            # The stop waits for the request in progress, then idles the axis (a write
            # needs no reply) and closes the port.
            node.destroy_node()
            assert not node.device.running and node.device.errors == 0
            assert probe.spin_until(lambda: emulator.current_state == AXIS_STATE_IDLE)
            assert emulator.commanded_torque_nm == 0.0


def test_winch_driver_stop_ends_a_reconnection_wait(isolated_ros_env, tmp_path, probe):
    params = winch_params(refused_url()).replace(
        '    reconnect_min_s: 0.05\n    reconnect_max_s: 0.2\n', LONG_BACKOFF)
    with in_process(WinchDriverNode, params, tmp_path) as node:
        assert node.state() == 'disconnected'
        stop_during_backoff(probe, node)
