"""MavlinkBridgeCore against Px4Emulator over real UDP on 127.0.0.1 (free ports), the setpoint
stream on a simulated clock, and the ``mavlink_bridge`` node in-process.

The emulator runs in its background thread at 500 Hz on the wall clock and flies a small
rigid body of this file (rotation only, its centre held as on a gimbal test stand, so the
accelerometer reads ``R^T g e3``). The bridge is driven from the test thread, with commands
at 50 Hz as the controller sends them. Waits are bounded ("until this happens or N s"), so a
broken behaviour fails instead of hanging; rates and delays are checked with tolerances
stated where they are used. The setpoint-stream tests use an in-memory transport and a
simulated clock, so their timing checks are exact.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator
import contextlib
from dataclasses import replace
import math
import socket
import threading
import time

import numpy as np
import pytest

from tethered_uav_ros.core import frames
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.drivers.mavlink_bridge import (BridgeCallbacks, BridgeConfig, CommandState,
                                                     MavlinkBridgeCore)
from tethered_uav_ros.sim.px4_emulator import (CLOCK_SLEW_FRACTION, EmulatorConfig,
                                               OffboardLossAction, Px4Emulator)

GRAVITY_MPS2 = 9.81
THRUST_MODEL = px4.ThrustModel(max_thrust_n=30.0, fac=0.3)
HOVER_THRUST_N = 15.0
#: Asymmetric FLU command: a dropped sign flip or a swapped axis changes the result.
OMEGA_FLU = np.array([0.3, -0.7, 1.1])
THRUST_N = 11.0
EMULATOR_RATE_HZ = 500.0
#: The controller's command rate (config/*.yaml ``controller.rate_hz``).
COMMAND_PERIOD_S = 0.02


class StandBody:
    """Rigid body rotating about its held centre: ``J w' = tau - w x J w`` (FLU)."""

    def __init__(self, rotation_enu_flu: np.ndarray | None = None) -> None:
        self.inertia = np.diag([0.03, 0.032, 0.05])
        self.rotation = np.eye(3) if rotation_enu_flu is None else rotation_enu_flu
        self.omega_flu = np.zeros(3)
        self.thrust_n = 0.0
        self.torque_flu = np.zeros(3)
        self.mag_enu_t = np.array([0.0, 2.2e-5, -4.2e-5])

    def imu_flu(self):
        force = self.rotation.T @ (GRAVITY_MPS2 * frames.E3)
        return force, self.omega_flu.copy(), self.rotation.T @ self.mag_enu_t

    def attitude_enu_flu(self):
        return self.rotation.copy(), self.omega_flu.copy()

    def position_velocity_enu(self):
        # Held at its centre: PX4's position hold sees it at rest where it is.
        return np.zeros(3), np.zeros(3)

    def apply(self, thrust_n, torque_flu_nm):
        self.thrust_n = thrust_n
        self.torque_flu = np.asarray(torque_flu_nm, dtype=float)

    def advance(self, _t_s: float, dt_s: float) -> None:
        # Explicit Euler for the rates; exact rotation increment for the attitude.
        w = self.omega_flu
        w_dot = np.linalg.solve(self.inertia, self.torque_flu - np.cross(w, self.inertia @ w))
        self.omega_flu = w + dt_s * w_dot
        angle = np.linalg.norm(self.omega_flu) * dt_s
        if angle > 0.0:
            axis = self.omega_flu / np.linalg.norm(self.omega_flu)
            k = frames.hat(axis)
            step = np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * k @ k
            self.rotation = frames.orthonormalize(self.rotation @ step)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', 0))
        return int(sock.getsockname()[1])


class Recorder:
    """Collects what the bridge reports."""

    def __init__(self) -> None:
        self.imu: list[px4.ImuSampleFrd] = []
        self.statustext: list[str] = []
        self.events: list[str] = []
        self.heartbeats: list[px4.HeartbeatState] = []

    def callbacks(self) -> BridgeCallbacks:
        return BridgeCallbacks(
            on_imu=lambda sample, _t: self.imu.append(sample),
            on_heartbeat=lambda state, _t: self.heartbeats.append(state),
            on_statustext=lambda _sev, text, _t: self.statustext.append(text),
            on_event=lambda _sev, text: self.events.append(text))


class Rig:
    """A bridge and an emulator wired over two free loopback ports."""

    def __init__(self, bridge_kwargs: dict, emulator_kwargs: dict,
                 vehicle: StandBody | None = None, udpout: bool = False) -> None:
        self.bridge_port = free_udp_port()
        self.emulator_port = free_udp_port()
        self.vehicle = vehicle or StandBody()
        self.emulator_kwargs = emulator_kwargs
        self.recorder = Recorder()
        url = (f'udpout:127.0.0.1:{self.emulator_port}' if udpout
               else f'udpin:127.0.0.1:{self.bridge_port}')
        self.bridge_config = BridgeConfig(thrust_model=THRUST_MODEL, connection_url=url,
                                          **bridge_kwargs)
        # The bridge binds first so the emulator's first HEARTBEAT is not lost.
        self.bridge = MavlinkBridgeCore(self.bridge_config, self.recorder.callbacks())
        self.emulator = self.start_emulator()

    def start_emulator(self) -> Px4Emulator:
        config = EmulatorConfig(thrust_model=THRUST_MODEL, hover_thrust_n=HOVER_THRUST_N,
                                listen_port=self.emulator_port, remote_port=self.bridge_port,
                                **self.emulator_kwargs)
        emulator = Px4Emulator(config, self.vehicle)
        emulator.start(EMULATOR_RATE_HZ, on_step=self.vehicle.advance)
        return emulator

    def replace_bridge(self, **changes) -> None:
        self.bridge.close()
        self.bridge_config = replace(self.bridge_config, **changes)
        self.bridge = MavlinkBridgeCore(self.bridge_config, self.recorder.callbacks())

    def drive(self, duration_s: float, until: Callable[[], bool] | None = None,
              command: bool = True) -> bool:
        """Poll/tick the bridge (the test command every 20 ms) until ``until`` or the time."""
        end_s = time.monotonic() + duration_s
        next_command_s = -math.inf
        while True:
            now_s = time.monotonic()
            if command and now_s >= next_command_s:
                next_command_s = now_s + COMMAND_PERIOD_S
                self.bridge.set_command(now_s, OMEGA_FLU, THRUST_N)
            self.bridge.poll(now_s)
            self.bridge.tick(now_s)
            if until is not None and until():
                return True
            if now_s >= end_s:
                return until is None
            time.sleep(0.001)

    def arm_in_offboard(self) -> None:
        """Link up, stream >= COM_OF_LOSS_T, switch to OFFBOARD, arm (asserting each step)."""
        assert self.drive(3.0, lambda: self.bridge.link_ok), 'no autopilot heartbeat'
        self.drive(self.emulator.config.com_of_loss_t_s + 0.1)
        offboard = self.bridge.request_offboard()
        assert self.drive(3.0, lambda: offboard.done) and offboard.ok, offboard
        arm = self.bridge.request_arm(True)
        assert self.drive(3.0, lambda: arm.done) and arm.ok, arm

    def close(self) -> None:
        self.emulator.close()
        self.bridge.close()


@contextlib.contextmanager
def rig(bridge_kwargs: dict | None = None, emulator_kwargs: dict | None = None,
        **kwargs) -> Iterator[Rig]:
    r = Rig(bridge_kwargs or {}, emulator_kwargs or {}, **kwargs)
    try:
        yield r
    finally:
        r.close()


def test_offboard_refused_before_streaming_and_accepted_after_one_second():
    with rig({'command_retries': 0}) as r:
        assert r.drive(3.0, lambda: r.bridge.link_ok, command=False)
        early = r.bridge.request_offboard()
        assert r.drive(2.0, lambda: early.done, command=False)
        assert early.state is CommandState.FAILED
        assert early.result == px4.MavResult.TEMPORARILY_REJECTED
        assert r.drive(1.0, lambda: any('Offboard' in t for t in r.recorder.statustext),
                       command=False)
        assert r.emulator.main_mode != px4.Px4MainMode.OFFBOARD
        # Stream for 1 s (COM_OF_LOSS_T), then ask again.
        r.drive(1.0)
        late = r.bridge.request_offboard()
        assert r.drive(2.0, lambda: late.done) and late.ok, late
        # The 1 Hz HEARTBEAT then reports main mode 6.
        assert r.drive(2.0, lambda: r.bridge.heartbeat.offboard)


def test_arming_needs_a_gcs_heartbeat():
    with rig({'heartbeat_type': px4.MAV_TYPE_ONBOARD_CONTROLLER, 'command_retries': 0}) as r:
        assert r.drive(3.0, lambda: r.bridge.link_ok, command=False)
        refused = r.bridge.request_arm(True)
        assert r.drive(2.0, lambda: refused.done, command=False)
        assert refused.result == px4.MavResult.TEMPORARILY_REJECTED
        assert r.drive(1.0, lambda: any('ground control station' in t
                                        for t in r.recorder.statustext), command=False)
        assert not r.emulator.armed
        r.replace_bridge(heartbeat_type=px4.MAV_TYPE_GCS)
        assert r.drive(3.0, lambda: r.bridge.link_ok, command=False)
        accepted = r.bridge.request_arm(True)
        assert r.drive(2.0, lambda: accepted.done, command=False) and accepted.ok, accepted
        assert r.emulator.armed
        assert r.drive(2.0, lambda: r.bridge.heartbeat.armed, command=False)


def test_rates_and_thrust_arrive_in_frd_and_the_vehicle_follows():
    with rig() as r:
        r.arm_in_offboard()
        received = r.emulator.last_setpoint.setpoint
        assert received.accepted and received.rates_path and received.offboard_signal
        # float32 on the wire: relative 1e-6 (see test_mavlink_px4).
        np.testing.assert_allclose(received.omega_frd_radps, [0.3, 0.7, -1.1], rtol=1e-6)
        assert received.thrust_n == pytest.approx(THRUST_N, rel=1e-6)
        # Closed loop: after 1.5 s the PID (P bandwidth ~10 rad/s with these gains and
        # inertias) has the test-stand body spinning at the commanded FLU rates. The
        # gyroscopic torque (Jz - Jy) q r = -0.014 N m leaves a roll offset of up to
        # 0.014 / P = 0.046 rad/s that the integrator removes with time constant P / I
        # = 1.5 s (measured 0.03 rad/s at 1.5 s); 0.08 rad/s allows for it, while a sign or
        # axis error would be off by >= 0.6 rad/s.
        r.drive(1.5)
        np.testing.assert_allclose(r.vehicle.omega_flu, OMEGA_FLU, atol=0.08)
        # Motor lag 0.03 s: after 1.5 s the thrust has converged to the command.
        assert r.vehicle.thrust_n == pytest.approx(THRUST_N, rel=1e-3)


def test_stale_command_stops_the_stream_and_the_failsafe_fires():
    loss_t = 0.5
    with rig({'command_timeout_s': 0.1},
             {'com_of_loss_t_s': loss_t,
              'offboard_loss_action': OffboardLossAction.HOLD}) as r:
        r.arm_in_offboard()
        # The controller goes silent; the bridge keeps polling and ticking.
        assert r.drive(1.0, lambda: r.bridge.status(time.monotonic()).stale, command=False)
        sent_at_stale = r.bridge.status(time.monotonic()).setpoints_sent
        assert r.drive(loss_t + 1.0, lambda: r.emulator.failsafe_active, command=False)
        status = r.bridge.status(time.monotonic())
        assert status.stale and status.stale_events == 1
        assert status.setpoints_sent == sent_at_stale
        assert any('stale' in e for e in r.recorder.events)
        # Fires after COM_OF_LOSS_T of silence; 0.25 s bounds thread scheduling delay on a
        # loaded 2-core machine (the emulator steps every 2 ms when it gets the CPU).
        silence_s = r.emulator.failsafe_time_s - r.emulator.last_offboard_signal_s
        assert loss_t < silence_s < loss_t + 0.25
        assert (r.emulator.main_mode, r.emulator.sub_mode) == (
            px4.Px4MainMode.AUTO, px4.Px4AutoSubMode.LOITER)
        assert r.drive(1.0, lambda: any('Failsafe' in t for t in r.recorder.statustext),
                       command=False)


def test_stale_command_can_be_replaced_by_the_safe_command():
    safe_omega = (0.0, 0.0, 0.2)
    with rig({'command_timeout_s': 0.1, 'stale_action': 'safe_command',
              'safe_thrust_n': 9.0, 'safe_omega_flu_radps': safe_omega},
             {'com_of_loss_t_s': 0.5}) as r:
        r.arm_in_offboard()
        r.drive(1.0, command=False)
        status = r.bridge.status(time.monotonic())
        assert status.stale and status.safe_setpoints_sent > 0
        assert not r.emulator.failsafe_active
        sp = r.emulator.last_setpoint.setpoint
        np.testing.assert_allclose(sp.omega_frd_radps, [0.0, 0.0, -0.2], rtol=1e-6)
        assert sp.thrust_n == pytest.approx(9.0, rel=1e-6)


def test_bridge_recovers_after_link_loss():
    with rig({'link_timeout_s': 0.5, 'highres_imu_rate_hz': 100.0},
             {'heartbeat_hz': 5.0}) as r:
        assert r.drive(2.0, lambda: r.emulator.stream_interval_s(px4.MSG_ID_HIGHRES_IMU)
                       == pytest.approx(0.01), command=False)
        r.emulator.close()
        assert r.drive(2.0, lambda: not r.bridge.link_ok, command=False)
        assert r.bridge.status(time.monotonic()).link_losses == 1
        assert any('link lost' in e for e in r.recorder.events)
        r.emulator = r.start_emulator()
        # A fresh emulator streams HIGHRES_IMU at its 50 Hz default until re-requested.
        assert r.emulator.stream_interval_s(px4.MSG_ID_HIGHRES_IMU) == pytest.approx(0.02)
        assert r.drive(2.0, lambda: r.bridge.link_ok, command=False)
        assert r.bridge.status(time.monotonic()).link_recoveries == 1
        assert r.drive(2.0, lambda: r.emulator.stream_interval_s(px4.MSG_ID_HIGHRES_IMU)
                       == pytest.approx(0.01), command=False)
        count = len(r.recorder.imu)
        assert r.drive(1.0, lambda: len(r.recorder.imu) > count + 10, command=False)


def test_attitude_streams_switched_off_and_left_alone():
    # The default (0, the node's default too) switches them off.
    with rig() as r:
        assert r.drive(3.0, lambda: r.emulator.stream_interval_s(px4.MSG_ID_ATTITUDE) is None
                       and r.emulator.stream_interval_s(px4.MSG_ID_ATTITUDE_QUATERNION)
                       is None, command=False)
    with rig({'attitude_rate_hz': -1.0}) as r:
        # < 0 requests nothing: the autopilot keeps streaming them.
        assert r.drive(1.0, lambda: r.bridge.link_ok, command=False)
        r.drive(0.3, command=False)
        assert r.emulator.stream_interval_s(px4.MSG_ID_ATTITUDE) is not None


def test_highres_imu_rate_values_and_cap():
    tilted = frames.rotation_from_euler_zyx(0.4, -0.2, 0.3)
    with rig({'highres_imu_rate_hz': 100.0}, vehicle=StandBody(tilted)) as r:
        assert r.drive(3.0, lambda: r.emulator.stream_interval_s(px4.MSG_ID_HIGHRES_IMU)
                       == pytest.approx(0.01), command=False)
        r.drive(0.1, command=False)
        start = len(r.recorder.imu)
        duration_s = 2.0
        r.drive(duration_s, command=False)
        samples = r.recorder.imu[start:]
        rate_hz = len(samples) / duration_s
        # 100 Hz requested; the emulator steps at 500 Hz on absolute deadlines, so the
        # autopilot-side spacing is 10 ms to within a step (2 ms) and its median is exact
        # to 5 %. The count over wall time also feels how often this process gets the CPU:
        # on a quiet machine it is within 3 %, 20 % keeps it valid on a loaded 2-core box
        # (measured 85 Hz with two busy processes competing) while a wrong rate (the 50 Hz
        # default, or no cap) still fails.
        spacing_us = np.diff([s.time_usec for s in samples])
        assert np.median(spacing_us) == pytest.approx(10000.0, rel=0.05)
        assert rate_hz == pytest.approx(100.0, rel=0.2)
        force_flu, _, mag_flu = r.vehicle.imu_flu()
        last = samples[-1]
        np.testing.assert_allclose(last.specific_force_frd_mps2,
                                   frames.vector_flu_to_frd(force_flu), rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(last.mag_frd_tesla, frames.vector_flu_to_frd(mag_flu),
                                   rtol=1e-6, atol=1e-12)
        # At rest (disarmed) the accelerometer reads specific force of magnitude g.
        norm_mps2 = np.linalg.norm(last.specific_force_frd_mps2)
        assert norm_mps2 == pytest.approx(GRAVITY_MPS2, rel=1e-6)
        fast = r.bridge.request_message_interval(px4.MSG_ID_HIGHRES_IMU, 1000.0)
        assert r.drive(2.0, lambda: fast.done, command=False) and fast.ok
        assert r.emulator.stream_interval_s(px4.MSG_ID_HIGHRES_IMU) == pytest.approx(1 / 250)


def test_udpout_connection_and_timesync():
    with rig(udpout=True) as r:
        # The emulator learns the bridge's address from its first packet, as PX4 does.
        assert r.drive(3.0, lambda: r.bridge.link_ok, command=False)
        assert r.drive(2.5, lambda: r.bridge.timesync_offset_ns is not None, command=False)
        # Both sides use the same monotonic clock: the offset is the emulator's boot time,
        # which lies between the rig's creation and now.
        boot_s = r.bridge.timesync_offset_ns * 1e-9
        assert 0.0 < time.monotonic() - boot_s < 6.0
        arm = r.bridge.request_arm(True)
        assert r.drive(2.0, lambda: arm.done, command=False) and arm.ok
        # The bridge answered the emulator's own TIMESYNC requests as well.
        assert r.drive(1.5, lambda: r.emulator.timesync_offset_ns is not None,
                       command=False)


def test_malformed_and_foreign_packets_are_counted():
    with rig() as r:
        assert r.drive(3.0, lambda: r.bridge.link_ok, command=False)
        before = r.bridge.status(time.monotonic())
        foreign = px4.MavlinkCodec(42, 1)
        heartbeat = foreign.pack(foreign.mav.heartbeat_encode(2, 12, 0, 0, 3, 3))
        corrupted = bytearray(heartbeat)
        corrupted[-2] ^= 0x5A
        garbage = bytes(range(1, 60))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            for _ in range(5):
                sock.sendto(garbage, ('127.0.0.1', r.bridge_port))
            sock.sendto(bytes(corrupted), ('127.0.0.1', r.bridge_port))
            sock.sendto(heartbeat, ('127.0.0.1', r.bridge_port))
            sock.sendto(garbage, ('127.0.0.1', r.emulator_port))
            r.drive(0.3, command=False)
        after = r.bridge.status(time.monotonic())
        assert after.rx_bad_packets - before.rx_bad_packets == 6
        assert after.rx_foreign - before.rx_foreign == 1
        assert after.link_ok
        assert r.emulator.counters.rx_bad_packets == 1


class FreeBody(StandBody):
    """:class:`StandBody` free to translate: ``m p'' = T R e_z - m g e_z + f_ext`` (ENU)."""

    def __init__(self, external_force_enu: np.ndarray) -> None:
        super().__init__()
        self.mass_kg = HOVER_THRUST_N / GRAVITY_MPS2
        self.external_force_enu = np.asarray(external_force_enu, dtype=float)
        self.position_enu = np.zeros(3)
        self.velocity_enu = np.zeros(3)

    def imu_flu(self):
        force = self.rotation[:, 2] * self.thrust_n + self.external_force_enu
        return self.rotation.T @ force / self.mass_kg, self.omega_flu.copy(), \
            self.rotation.T @ self.mag_enu_t

    def position_velocity_enu(self):
        return self.position_enu.copy(), self.velocity_enu.copy()

    def advance(self, t_s: float, dt_s: float) -> None:
        accel = ((self.rotation[:, 2] * self.thrust_n + self.external_force_enu) / self.mass_kg
                 - GRAVITY_MPS2 * frames.E3)
        # Semi-implicit Euler: stable for the oscillatory hold loop at this step.
        self.velocity_enu = self.velocity_enu + dt_s * accel
        self.position_enu = self.position_enu + dt_s * self.velocity_enu
        super().advance(t_s, dt_s)


def _offboard_then_silent(action: OffboardLossAction, body: StandBody, loss_t: float,
                          dt_s: float, silent_s: float,
                          on_step: Callable[[Px4Emulator], None] | None = None
                          ) -> tuple[Px4Emulator, list[float]]:
    """Step an emulator (simulated time) into OFFBOARD, armed, then without setpoints.

    A raw MAVLink peer sends a GCS HEARTBEAT and a rates setpoint each step for 0.6 s, then
    OFFBOARD and arm; then nothing for ``silent_s`` (the failsafe fires after ``loss_t``).
    ``on_step(emulator)`` runs after each silent step. Returns the emulator (closed) and the
    thrust [N] of each silent step.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.bind(('127.0.0.1', 0))
        config = EmulatorConfig(
            thrust_model=THRUST_MODEL, hover_thrust_n=HOVER_THRUST_N,
            listen_port=free_udp_port(), remote_port=peer.getsockname()[1],
            com_of_loss_t_s=loss_t, offboard_loss_action=action, land_duration_s=1.0)
        emulator = Px4Emulator(config, body)
        codec = px4.MavlinkCodec(255, 0)
        address = ('127.0.0.1', emulator.port)
        fields, _ = px4.attitude_target_from_rates_thrust(np.zeros(3), HOVER_THRUST_N,
                                                          THRUST_MODEL)

        def send(msg):
            peer.sendto(codec.pack(msg), address)

        t_s = 100.0
        try:
            for _ in range(int(round(0.6 / dt_s))):
                send(codec.mav.heartbeat_encode(px4.MAV_TYPE_GCS, px4.MAV_AUTOPILOT_INVALID,
                                                0, 0, px4.MAV_STATE_ACTIVE, 3))
                send(codec.mav.set_attitude_target_encode(
                    0, 1, 1, fields.type_mask, list(fields.q_wxyz), fields.body_roll_rate,
                    fields.body_pitch_rate, fields.body_yaw_rate, fields.thrust))
                emulator.step(t_s)
                t_s += dt_s
            send(codec.mav.command_long_encode(1, 1, px4.MAV_CMD_DO_SET_MODE, 0, 1.0, 6.0,
                                               0, 0, 0, 0, 0))
            send(codec.mav.command_long_encode(1, 1, px4.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                               1.0, 0, 0, 0, 0, 0, 0))
            emulator.step(t_s)
            assert emulator.counters.acks_sent == {176: [0], 400: [0]}
            assert emulator.armed and emulator.main_mode == px4.Px4MainMode.OFFBOARD
            thrusts = []
            end_s = emulator.last_offboard_signal_s + silent_s
            while t_s < end_s:
                t_s += dt_s
                emulator.step(t_s)
                body.advance(t_s, dt_s)
                thrusts.append(body.thrust_n)
                if on_step is not None:
                    on_step(emulator)
        finally:
            emulator.close()
    return emulator, thrusts


@pytest.mark.parametrize('action', [OffboardLossAction.LAND, OffboardLossAction.DISARM])
def test_emulator_failsafe_actions_in_step_mode(action):
    """Deterministic ``step(t)`` on simulated time, fed by a raw MAVLink peer socket."""
    loss_t, dt_s = 0.5, 0.01
    emulator, thrusts = _offboard_then_silent(action, StandBody(), loss_t, dt_s, loss_t + 1.5)
    last_signal_s = emulator.last_offboard_signal_s
    # Simulated time: the failsafe fires on the first step past COM_OF_LOSS_T.
    assert loss_t < emulator.failsafe_time_s - last_signal_s <= loss_t + dt_s + 1e-9
    assert not emulator.armed
    if action is OffboardLossAction.LAND:
        assert (emulator.main_mode, emulator.sub_mode) == (
            px4.Px4MainMode.AUTO, px4.Px4AutoSubMode.LAND)
        fired = int(round((emulator.failsafe_time_s - last_signal_s) / dt_s))
        ramp = np.array(thrusts[fired + 10:fired + 90])
        # After the motor lag (0.1 s = 3 time constants) the thrust only decreases.
        assert np.all(np.diff(ramp) < 0.0)
    assert thrusts[-1] < 0.05 * HOVER_THRUST_N


def test_emulator_hold_failsafe_holds_position_and_altitude_against_a_pull():
    """The hold failsafe is PX4's position hold, not a level hover that a winch drags away.

    A 5 N pull towards an anchor below and aside (as a winch holding the reference tension
    while the companion is silent) acts all along. A level hover at the weight's thrust would
    sink at 4 N / m = 2.6 m/s^2 (26 m in the 20 s checked); the position hold must keep the
    vehicle at the point where the failsafe began.
    """
    loss_t, dt_s = 0.5, 0.004
    body = FreeBody(5.0 * np.array([-0.6, 0.0, -0.8]))
    offsets = []

    def log(emulator: Px4Emulator) -> None:
        if emulator.failsafe_active:
            offsets.append(body.position_enu - emulator.position_hold.target_enu)

    emulator, _ = _offboard_then_silent(OffboardLossAction.HOLD, body, loss_t, dt_s,
                                        loss_t + 20.0, log)
    assert (emulator.main_mode, emulator.sub_mode) == (px4.Px4MainMode.AUTO,
                                                       px4.Px4AutoSubMode.LOITER)
    assert emulator.armed
    offsets = np.array(offsets)
    assert len(offsets) > 0.9 * 20.0 / dt_s
    # Measured (this deterministic run): the pull drags it at most 1.09 m aside and 0.47 m
    # down before the velocity integrator takes the load, 0.015 m from the hold point after
    # 20 s. Bounds about 2x (transient) and 3x (final) those.
    assert np.max(np.hypot(offsets[:, 0], offsets[:, 1])) < 2.0
    assert offsets[:, 2].min() > -1.0
    assert np.linalg.norm(offsets[-1]) < 0.05


def test_emulator_clock_is_disciplined_to_the_wall_clock():
    """With ``clock``, time_usec and TIMESYNC follow that clock, smoothly.

    The (fake) wall clock runs 5 % faster than the simulated time (a real-time simulator at a
    real-time factor of 0.95), then jumps 0.2 s ahead (a resynchronisation of the simulator's
    deadlines). The autopilot clock must stay on the wall clock's rate, absorb the jump at
    most CLOCK_SLEW_FRACTION faster than the simulated time (no stamp step), and answer
    TIMESYNC on the same clock.
    """
    wall = {'now_s': 50.0}
    dt_s = 0.01
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.bind(('127.0.0.1', 0))
        peer.setblocking(False)
        config = EmulatorConfig(thrust_model=THRUST_MODEL, hover_thrust_n=HOVER_THRUST_N,
                                listen_port=free_udp_port(), remote_port=peer.getsockname()[1],
                                imu_default_hz=100.0)
        emulator = Px4Emulator(config, StandBody(), clock=lambda: wall['now_s'])
        codec = px4.MavlinkCodec(255, 0)
        usec = []

        def drain() -> list:
            messages = []
            with contextlib.suppress(BlockingIOError):
                while True:
                    messages += codec.decode(peer.recv(65536), datagram=True).messages
            return messages

        def run(steps: int) -> None:
            t_s = emulator._previous_s
            for _ in range(steps):
                t_s += dt_s
                wall['now_s'] += 1.05 * dt_s
                emulator.step(t_s)
                usec.extend(int(m.time_usec) for m in drain() if m.get_type() == 'HIGHRES_IMU')

        try:
            emulator.step(100.0)
            run(200)
            # 2 s of simulated time (from the boot step's sample) = 2.1 s of wall time: the
            # clock followed the wall clock (within its 1 us resolution).
            assert (usec[-1] - usec[0]) * 1e-6 == pytest.approx(2.1, abs=1e-5)
            before_jump = len(usec)
            wall['now_s'] += 0.2
            # Net catch-up: (1 + slew) - 1.05 = 5 % of the simulated time, 4 s for 0.2 s.
            run(500)
            steps = np.diff(usec[before_jump - 1:]) * 1e-6
            # No step: each interval at most (1 + slew) * 1.05 of the sample period; and the
            # 0.2 s were absorbed (the last interval is the plain 5 % fast rate again).
            assert steps.max() <= dt_s * (1.0 + CLOCK_SLEW_FRACTION) + 2e-6
            assert steps[-1] == pytest.approx(1.05 * dt_s, abs=2e-6)
            assert (wall['now_s'] - 50.0) - usec[-1] * 1e-6 < 2 * dt_s
            ts1 = 123_456_789
            peer.sendto(codec.pack(codec.mav.timesync_encode(0, ts1)),
                        ('127.0.0.1', emulator.port))
            emulator.step(emulator._previous_s + dt_s)
            answers = [int(m.tc1) for m in drain()
                       if m.get_type() == 'TIMESYNC' and int(m.ts1) == ts1]
            assert len(answers) == 1
            answer = answers[0]
            assert abs(answer * 1e-9 - (wall['now_s'] - 50.0)) < 2 * dt_s
        finally:
            emulator.close()


# --- the setpoint stream on a simulated clock (in-memory transport) --------------------------

class MemoryTransport:
    """In-memory ``ByteTransport``: keeps what the bridge sends with the simulated time."""

    datagram = True

    def __init__(self) -> None:
        self.now_s = 0.0
        self.inbox: deque[bytes] = deque()
        self.sent: list[tuple[float, bytes]] = []

    def recv(self) -> bytes:
        return self.inbox.popleft() if self.inbox else b''

    def fileno(self) -> None:
        return None

    def write(self, data: bytes) -> None:
        self.sent.append((self.now_s, bytes(data)))

    def close(self) -> None:
        pass


class SimBridge:
    """A bridge on a simulated clock: every call sets the transport's time first."""

    def __init__(self, **changes) -> None:
        self.link = MemoryTransport()
        config = BridgeConfig(thrust_model=THRUST_MODEL, timesync_rate_hz=0.0,
                              highres_imu_rate_hz=0.0, **changes)
        self.core = MavlinkBridgeCore(config, transport=self.link)
        self.autopilot = px4.MavlinkCodec(1, 1)

    def command(self, t_s: float, thrust_n: float) -> None:
        self.link.now_s = t_s
        self.core.set_command(t_s, OMEGA_FLU, thrust_n)

    def tick(self, t_s: float) -> None:
        self.link.now_s = t_s
        self.core.poll(t_s)
        self.core.tick(t_s)

    def heartbeat_from_autopilot(self) -> None:
        self.link.inbox.append(self.autopilot.pack(self.autopilot.mav.heartbeat_encode(
            px4.MAV_TYPE_QUADROTOR, px4.MAV_AUTOPILOT_PX4, 0, 0, px4.MAV_STATE_STANDBY, 3)))

    def setpoints(self) -> list[tuple[float, float]]:
        """``(send time [s], thrust [N])`` of every SET_ATTITUDE_TARGET sent so far."""
        codec = px4.MavlinkCodec(1, 1)
        out = []
        for t_s, data in self.link.sent:
            for msg in codec.decode(data, datagram=True).messages:
                if msg.get_type() == 'SET_ATTITUDE_TARGET':
                    out.append((t_s, THRUST_MODEL.newtons_from_normalized(msg.thrust)[0]))
        return out


#: Thrust through the float32 normalized field (relative step 6e-8, see test_mavlink_px4).
WIRE_RTOL = 1e-6


def test_a_new_command_is_sent_at_once_not_at_the_next_stream_slot():
    sim = SimBridge(command_timeout_s=0.5)
    sim.tick(10.0)
    assert sim.setpoints() == []
    sim.command(10.0037, THRUST_N)
    # Sent by set_command itself: no tick has run since the command arrived.
    (sent_s, thrust_n), = sim.setpoints()
    assert sent_s == 10.0037 and thrust_n == pytest.approx(THRUST_N, rel=WIRE_RTOL)
    # The stream's next slot is one period (10 ms) after this send, not on an older grid.
    assert sim.core.next_due_s(10.0037) == pytest.approx(10.0137, abs=1e-9)


def test_the_stream_repeats_the_last_command_at_the_setpoint_rate_between_commands():
    period_s, step_s = 0.01, 0.0005
    sim = SimBridge(command_timeout_s=0.1, setpoint_rate_hz=1.0 / period_s)
    # Commands at 50 Hz with distinct thrusts, then a 60 ms pause (still fresh), then more.
    command_times = [10.0 + 0.02 * k for k in range(10)] + [10.24 + 0.02 * k for k in range(5)]
    thrusts = {round(t, 6): 5.0 + 0.25 * k for k, t in enumerate(command_times)}
    pending = deque(command_times)
    end_s = 10.5
    steps = int(round((end_s - 10.0) / step_s))
    for i in range(steps + 1):
        t_s = 10.0 + i * step_s
        while pending and pending[0] <= t_s + 1e-12:
            sim.command(t_s, thrusts[round(pending.popleft(), 6)])
        sim.tick(t_s)
    sent = sim.setpoints()
    times = np.array([t for t, _ in sent])
    # Every command goes out at its arrival time, carrying its own thrust.
    by_time = {round(t_s, 6): thrust_n for t_s, thrust_n in sent}
    for t_s, thrust_n in thrusts.items():
        assert by_time[t_s] == pytest.approx(thrust_n, rel=WIRE_RTOL), t_s
    # While fresh (until the last command + command_timeout_s) no gap exceeds one period;
    # the repetition is sent at the first tick at or after its due time, so up to one
    # simulated tick (0.5 ms) late.
    fresh = times[times <= command_times[-1] + 0.1]
    assert np.max(np.diff(fresh)) <= period_s + step_s + 1e-9
    # ... and no setpoint is doubled: a command restarts the period, so with commands every
    # two periods consecutive sends are a period apart (less the tick quantisation).
    assert np.min(np.diff(fresh)) >= period_s - step_s - 1e-9
    # Repetitions carry the latest command's thrust.
    latest = 0.0
    for t_s, thrust_n in sent:
        latest = thrusts.get(round(t_s, 6), latest)
        assert thrust_n == pytest.approx(latest, rel=WIRE_RTOL)
    # After the last command turned stale (stale_action 'stop') the stream stopped.
    assert times[-1] <= command_times[-1] + 0.1 + step_s


def test_commands_closer_than_the_min_interval_wait_and_the_newest_is_sent():
    sim = SimBridge(command_timeout_s=0.5, setpoint_min_interval_s=0.002)
    sim.tick(9.9)  # the first HEARTBEAT: next one due at 10.9
    sim.command(10.0, 5.0)
    sim.command(10.0005, 6.0)
    sim.command(10.001, 7.0)
    assert [t for t, _ in sim.setpoints()] == [10.0]
    assert sim.core.next_due_s(10.001) == pytest.approx(10.002, abs=1e-9)
    sim.tick(10.0015)
    sim.tick(10.0025)
    assert [(t, pytest.approx(f, rel=WIRE_RTOL)) for t, f in sim.setpoints()] == [
        (10.0, 5.0), (10.0025, 7.0)]
    # A repetition does not hold the next command back: only new commands are spaced.
    sim.tick(10.0125)
    sim.command(10.013, 8.0)
    assert [t for t, _ in sim.setpoints()][-2:] == [10.0125, 10.013]


def test_next_due_is_after_every_tick_so_an_owner_waiting_for_it_never_spins():
    sim = SimBridge(command_timeout_s=0.1, link_timeout_s=0.5, ack_timeout_s=0.05,
                    command_retries=1)
    checked = []

    def run(start_s: float, end_s: float, step_s: float = 0.0005) -> None:
        for i in range(int(round((end_s - start_s) / step_s))):
            t_s = start_s + i * step_s
            sim.tick(t_s)
            due_s = sim.core.next_due_s(t_s)
            # Later than now (a tick then has work), and at most a heartbeat period away.
            assert t_s < due_s <= t_s + 1.0, (t_s, due_s, sim.core.status(t_s))
            checked.append(t_s)

    run(10.0, 10.1)                                   # no link, no command
    sim.heartbeat_from_autopilot()
    sim.tick(10.1)
    assert sim.core.link_ok
    first = sim.core.request_arm(True)
    second = sim.core.request_arm(True)               # same id: queued behind the first
    assert sim.core.next_due_s(10.1) == -math.inf     # a command waits to be sent
    sim.command(10.1, THRUST_N)
    run(10.1, 10.45)                                  # retries, timeouts, fresh then stale
    assert first.done and second.done and sim.core.status(10.45).stale
    run(10.45, 11.2)                                  # the link times out
    assert not sim.core.link_ok
    safe = SimBridge(command_timeout_s=0.1, stale_action='safe_command')
    sim = safe
    sim.command(20.0, THRUST_N)
    run(20.0, 20.3)                                   # stale: the safe command streams
    assert sim.core.status(20.3).safe_setpoints_sent > 0
    assert len(checked) > 2000


def test_set_command_reaches_the_autopilot_within_one_read():
    """Over real UDP: the datagram is on the wire when set_command returns."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.bind(('127.0.0.1', 0))
        peer.settimeout(2.0)
        bridge = MavlinkBridgeCore(BridgeConfig(
            thrust_model=THRUST_MODEL,
            connection_url=f'udpout:127.0.0.1:{peer.getsockname()[1]}'))
        try:
            bridge.set_command(time.monotonic(), OMEGA_FLU, THRUST_N)  # no tick, no poll
            messages = px4.MavlinkCodec(1, 1).decode(peer.recv(65535), datagram=True).messages
        finally:
            bridge.close()
    assert [m.get_type() for m in messages] == ['SET_ATTITUDE_TARGET']
    assert THRUST_MODEL.newtons_from_normalized(messages[0].thrust)[0] == pytest.approx(
        THRUST_N, rel=WIRE_RTOL)


def test_wait_readable_blocks_until_a_datagram_arrives():
    port = free_udp_port()
    bridge = MavlinkBridgeCore(BridgeConfig(thrust_model=THRUST_MODEL,
                                            connection_url=f'udpin:127.0.0.1:{port}'))
    try:
        assert bridge.fileno() is not None
        assert not bridge.wait_readable(0.01)
        autopilot = px4.MavlinkCodec(1, 1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(autopilot.pack(autopilot.mav.heartbeat_encode(2, 12, 0, 0, 3, 3)),
                        ('127.0.0.1', port))
        assert bridge.wait_readable(2.0)
        bridge.poll(time.monotonic())
        assert bridge.link_ok
    finally:
        bridge.close()
    # Without a descriptor the wait is a short sleep and the owner polls.
    polled = MavlinkBridgeCore(BridgeConfig(thrust_model=THRUST_MODEL),
                               transport=MemoryTransport())
    assert polled.fileno() is None and polled.wait_readable(1.0)


def test_min_interval_validation():
    with pytest.raises(ValueError, match='setpoint_min_interval_s'):
        BridgeConfig(thrust_model=THRUST_MODEL, setpoint_min_interval_s=0.02)
    with pytest.raises(ValueError, match='setpoint_min_interval_s'):
        BridgeConfig(thrust_model=THRUST_MODEL, setpoint_min_interval_s=-1e-3)


# --- the emulator's magnetometer ---------------------------------------------------------------

def _highres_imu_in_step_mode(mag_hz: float, duration_s: float) -> tuple[Px4Emulator, list]:
    """HIGHRES_IMU at 100 Hz from ``step(t)`` every 2 ms of simulated time, as received."""
    body = StandBody()
    codec = px4.MavlinkCodec(255, 0)
    received = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.bind(('127.0.0.1', 0))
        peer.setblocking(False)
        config = EmulatorConfig(thrust_model=THRUST_MODEL, hover_thrust_n=HOVER_THRUST_N,
                                listen_port=free_udp_port(), remote_port=peer.getsockname()[1],
                                imu_default_hz=100.0, mag_hz=mag_hz)
        emulator = Px4Emulator(config, body)
        try:
            for i in range(int(round(duration_s / 0.002))):
                # A field that changes every step, so a held value is recognisable.
                body.mag_enu_t = np.array([0.0, 2.2e-5, -4.2e-5]) * (1.0 + 1e-3 * i)
                emulator.step(100.0 + 0.002 * i)
                while True:
                    try:
                        data = peer.recv(65535)
                    except BlockingIOError:
                        break
                    received += [m for m in codec.decode(data, datagram=True).messages
                                 if m.get_type() == 'HIGHRES_IMU']
        finally:
            emulator.close()
    return emulator, [px4.imu_sample_from_highres_imu(m) for m in received]


def test_emulator_sets_the_mag_bits_only_for_new_magnetometer_samples():
    emulator, samples = _highres_imu_in_step_mode(mag_hz=20.0, duration_s=1.0)
    assert len(samples) == emulator.counters.highres_imu_sent == 100
    both = px4.HIGHRES_IMU_UPDATED_ACCEL | px4.HIGHRES_IMU_UPDATED_GYRO
    assert all(s.fields_updated & both == both for s in samples)
    updates = [s for s in samples if s.mag_updated]
    # 20 Hz over 1 s; the magnetometer is sampled on the 10 ms IMU grid, where float
    # rounding of the due times can move one update to the next IMU sample.
    assert len(updates) == emulator.counters.mag_samples_sent
    assert 19 <= len(updates) <= 21
    spacing_ms = np.diff([s.time_usec for s in updates]) / 1000.0
    assert np.all(np.abs(spacing_ms - 50.0) <= 10.0 + 1e-6), spacing_ms
    # Between updates the mag fields repeat the last new sample (float32 on the wire).
    last = None
    for sample in samples:
        if sample.mag_updated:
            last = sample.mag_frd_tesla
        else:
            np.testing.assert_allclose(sample.mag_frd_tesla, last, rtol=WIRE_RTOL)
    assert len({tuple(s.mag_frd_tesla) for s in updates}) == len(updates)


def test_emulator_mag_at_or_above_the_imu_rate_updates_every_message():
    emulator, samples = _highres_imu_in_step_mode(mag_hz=250.0, duration_s=0.2)
    assert samples and all(s.mag_updated for s in samples)
    with pytest.raises(ValueError, match='mag_hz'):
        EmulatorConfig(thrust_model=THRUST_MODEL, hover_thrust_n=HOVER_THRUST_N, mag_hz=0.0)


# --- the mavlink_bridge node, in-process ---------------------------------------------------------

NODE_WAIT_S = 15.0


def wait_until(predicate: Callable[[], bool], timeout_s: float = NODE_WAIT_S,
               action: Callable[[], None] | None = None) -> bool:
    end_s = time.monotonic() + timeout_s
    while time.monotonic() < end_s:
        if action is not None:
            action()
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


class NodeRig:
    """The bridge node and a probe node on one executor thread, and an emulator on UDP."""

    def __init__(self, tmp_path, mag_hz: float) -> None:
        import rclpy
        from geometry_msgs.msg import TwistStamped
        from rclpy.executors import SingleThreadedExecutor
        from sensor_msgs.msg import Imu, MagneticField
        from std_srvs.srv import SetBool, Trigger

        from tethered_uav_ros.ros.qos import COMMAND, SENSOR
        from tethered_uav_ros.nodes.mavlink_bridge import MavlinkBridgeNode

        self._twist = TwistStamped
        bridge_port, emulator_port = free_udp_port(), free_udp_port()
        params = tmp_path / 'mavlink_bridge.yaml'
        params.write_text(f"""/**:
  ros__parameters:
    vehicle:
      mass: 1.5
      inertia_diag: [0.03, 0.032, 0.05]
      thrust_max: 30.0
mavlink_bridge:
  ros__parameters:
    connection_url: udpin:127.0.0.1:{bridge_port}
    highres_imu_rate_hz: 100.0
""")
        rclpy.init(args=['--ros-args', '--params-file', str(params)])
        self.node = MavlinkBridgeNode()
        self.probe = rclpy.create_node('test_probe_mavlink_bridge')
        self.imu: list = []
        self.mag: list = []
        self.probe.create_subscription(Imu, 'mavlink/imu/raw', self.imu.append, SENSOR)
        self.probe.create_subscription(MagneticField, 'mavlink/imu/mag', self.mag.append,
                                       SENSOR)
        self.command_pub = self.probe.create_publisher(TwistStamped, 'cmd/body_rate_thrust',
                                                       COMMAND)
        self.arm = self.probe.create_client(SetBool, 'mavlink/arm')
        self.offboard = self.probe.create_client(Trigger, 'mavlink/set_offboard')
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.executor.add_node(self.probe)
        self._stop = threading.Event()
        self._spin_thread = threading.Thread(target=self._spin, daemon=True)
        self._spin_thread.start()
        self.vehicle = StandBody()
        self.emulator = Px4Emulator(EmulatorConfig(
            thrust_model=THRUST_MODEL, hover_thrust_n=HOVER_THRUST_N,
            listen_port=emulator_port, remote_port=bridge_port, mag_hz=mag_hz), self.vehicle)
        self.emulator.start(EMULATOR_RATE_HZ, on_step=self.vehicle.advance)
        self._next_command_s = -math.inf

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def stream(self) -> None:
        """Publish the test command when 20 ms have passed since the last one."""
        now_s = time.monotonic()
        if now_s >= self._next_command_s:
            self._next_command_s = now_s + COMMAND_PERIOD_S
            msg = self._twist()
            msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z = OMEGA_FLU
            msg.twist.linear.z = THRUST_N
            self.command_pub.publish(msg)

    def stream_for(self, duration_s: float) -> None:
        wait_until(lambda: False, duration_s, action=self.stream)

    def call(self, client, request, action=None):
        assert wait_until(client.service_is_ready, action=action), client.srv_name
        future = client.call_async(request)
        assert wait_until(future.done, action=action), f'{client.srv_name} did not answer'
        return future.result()

    def close(self) -> None:
        import rclpy
        self.emulator.close()
        self._stop.set()
        self._spin_thread.join(timeout=2.0)
        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()
        rclpy.try_shutdown()


@pytest.fixture
def node_rig(ros_domain_id, tmp_path) -> Iterator[NodeRig]:
    r = NodeRig(tmp_path, mag_hz=20.0)
    try:
        yield r
    finally:
        r.close()


def test_node_has_no_fast_timer_and_its_services_answer_after_the_ack(node_rig):
    from std_srvs.srv import SetBool, Trigger

    r = node_rig
    assert wait_until(lambda: len(r.imu) >= 20)
    # The link is served by the device thread; every executor timer is 20 Hz or slower.
    assert r.node.device.running
    periods_s = [timer.timer_period_ns * 1e-9 for timer in r.node.timers]
    assert periods_s and min(periods_s) >= 0.05 - 1e-9, periods_s
    # PX4 wants the offboard signal for COM_OF_LOSS_T (1 s) before switching to OFFBOARD.
    r.stream_for(1.2)
    assert r.emulator.last_setpoint is not None
    np.testing.assert_allclose(r.emulator.last_setpoint.setpoint.omega_frd_radps,
                               frames.vector_flu_to_frd(OMEGA_FLU), rtol=WIRE_RTOL)
    result = r.call(r.offboard, Trigger.Request(), action=r.stream)
    assert result.success, result.message
    result = r.call(r.arm, SetBool.Request(data=True), action=r.stream)
    assert result.success, result.message
    assert r.emulator.armed and r.emulator.main_mode == px4.Px4MainMode.OFFBOARD
    # The 20 Hz timer answering the services runs only while one waits.
    assert wait_until(r.node._service_timer.is_canceled, action=r.stream)


def test_node_publishes_mag_only_for_highres_imu_with_the_mag_bits(node_rig):
    r = node_rig
    assert wait_until(lambda: r.emulator.stream_interval_s(px4.MSG_ID_HIGHRES_IMU)
                      == pytest.approx(0.01) and len(r.imu) >= 50)
    r.emulator.stop()
    counters = r.emulator.counters

    def bridge_counts() -> tuple[int, int]:
        with r.node.device.lock:
            return r.node._imu_rate.count, r.node._mag_rate.count

    # Loopback UDP delivers every datagram; wait until the bridge has read the last one.
    assert wait_until(lambda: bridge_counts()[0] == counters.highres_imu_sent, 5.0), (
        bridge_counts(), counters)
    imu_count, mag_count = bridge_counts()
    # One MagneticField per HIGHRES_IMU with the mag bits, none for the others (20 Hz
    # magnetometer, 50 then 100 Hz IMU: about a fifth of the messages carry the bits).
    assert mag_count == counters.mag_samples_sent
    assert 0 < mag_count < 0.5 * imu_count
    assert wait_until(lambda: len(r.mag) > 0, 5.0)
    field = r.mag[-1].magnetic_field
    np.testing.assert_allclose([field.x, field.y, field.z],
                               frames.vector_flu_to_frd(r.vehicle.imu_flu()[2]), rtol=WIRE_RTOL)
