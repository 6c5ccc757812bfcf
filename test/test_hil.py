"""HilSimulator with its real emulators over 127.0.0.1, driven by the real clients (no ROS).

The autopilot is reached through MavlinkBridgeCore over UDP, the winch through
ODriveAsciiClient and the gimbal through GimbalLineParser over TCP, exactly as the drivers
do. Ports are picked free per test. Waits are bounded ("until this holds or N s"); no
assertion is on a duration.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import replace
import math
import socket
import threading
import time

import numpy as np
import pytest

from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.protocols.gimbal_board import GimbalCalibration, GimbalLineParser
from tethered_uav_ros.drivers.mavlink_bridge import BridgeConfig, MavlinkBridgeCore
from tethered_uav_ros.protocols.odrive_ascii import ODriveAsciiClient, open_serial_port
from tethered_uav_ros.sim.hil import (GimbalSettings, HilConfig, HilSimulator, ImuSettings,
                                      PlatformSpec, PlantVehicleIO, WinchSettings)

PARAMS = load_system_params(config_path('cable'))
HOVER_THRUST_N = PARAMS.vehicle.mass_kg * PARAMS.gravity_m_s2
#: Asymmetric FLU rate command: a dropped sign flip or a swapped axis changes the result.
OMEGA_FLU = np.array([0.4, -0.5, 0.6])
#: A winch geometry with every knob away from its default, so an inverse used the wrong way
#: round shows: reversed direction, gear 4, an offset zero and a length at the zero.
WINCH = WinchSettings(direction=-1, zero_turns=3.0, length_at_zero_m=0.5, gear_ratio=4.0)
GIMBAL = GimbalSettings(elevation=GimbalCalibration(1000, 1, 4096),
                        azimuth=GimbalCalibration(12000, -1, 16384))
WAIT_S = 5.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', 0))
        return int(sock.getsockname()[1])


def wait_until(predicate: Callable[[], bool], timeout_s: float = WAIT_S,
               action: Callable[[], None] | None = None) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if action is not None:
            action()
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


def make_config(**changes) -> tuple[HilConfig, int]:
    bridge_port = free_udp_port()
    config = HilConfig(px4_listen_port=free_udp_port(), px4_remote_port=bridge_port,
                       winch_port=0, gimbal_port=0, winch=WINCH, gimbal=GIMBAL,
                       initial_azimuth_rad=0.1, seed=7, autopilot_clock='simulation')
    return replace(config, **changes), bridge_port


@pytest.fixture
def held_sim() -> Iterator[HilSimulator]:
    config, _ = make_config()
    with HilSimulator(PARAMS, config) as sim:
        yield sim


class Flight:
    """The simulator on the wall clock in a thread, and a bridge driven by the test thread."""

    def __init__(self) -> None:
        config, bridge_port = make_config()
        self.sim = HilSimulator(PARAMS, config)
        self.sim.start()
        self.thread = threading.Thread(target=self.sim.run_realtime, daemon=True)
        self.thread.start()
        self.bridge = MavlinkBridgeCore(BridgeConfig(
            thrust_model=px4.ThrustModel(PARAMS.vehicle.thrust_max_n, 0.0),
            connection_url=f'udpin:127.0.0.1:{bridge_port}'))
        self.omega = np.zeros(3)
        self.thrust_n = HOVER_THRUST_N

    def drive(self, duration_s: float, until: Callable[[], bool] | None = None) -> bool:
        """Stream the current command (poll + tick) for ``duration_s`` or until ``until``."""
        def once() -> None:
            now = time.monotonic()
            self.bridge.set_command(now, self.omega, self.thrust_n)
            self.bridge.poll(now)
            self.bridge.tick(now)
        return wait_until(until or (lambda: False), duration_s, once)

    def command(self, handle) -> bool:
        return self.drive(WAIT_S, lambda: handle.done) and handle.ok

    def close(self) -> None:
        self.bridge.close()
        self.sim.close()
        self.thread.join(timeout=2.0)


@pytest.fixture
def flight() -> Iterator[Flight]:
    f = Flight()
    yield f
    f.close()


def odrive_client(sim: HilSimulator) -> ODriveAsciiClient:
    return ODriveAsciiClient(open_serial_port(sim.winch_emulator.url, 0.5), axis=0,
                             timeout_s=0.5)


def test_held_vehicle_is_seen_through_the_winch_and_gimbal_protocols(held_sim):
    sim = held_sim
    # run_realtime's duration is simulated time: exactly 50 steps of 1 ms, held throughout.
    stats = sim.run_realtime(0.05)
    assert stats.steps == 50 and sim.t_s == pytest.approx(0.05, abs=1e-12)
    truth = sim.truth()
    assert not truth.released
    # The held vehicle sits at the initial link coordinates on the static platform.
    np.testing.assert_allclose(truth.q, [2.0, 0.8, 0.1], atol=1e-9)
    client = odrive_client(sim)
    feedback = client.read_feedback()
    geometry = WINCH.geometry(PARAMS.actuator.radius_m)
    # The ODrive prints turns with 6 decimals: 5e-7 turn * 2 pi r / gear = 1.6e-8 m.
    assert geometry.length_m(feedback.pos_turns) == pytest.approx(2.0, abs=1e-6)
    assert geometry.rate_m_s(feedback.vel_turns_s) == pytest.approx(0.0, abs=1e-6)
    parser = GimbalLineParser(GIMBAL.calibration)
    port = open_serial_port(sim.gimbal_emulator.url, 0.05)
    samples = []
    assert wait_until(lambda: bool(samples) or samples.extend(parser.feed(port.read(4096)))
                      or bool(samples))
    port.close()
    # The board rounds to the nearest count: within half a count of the truth.
    assert samples[-1].elevation_rad == pytest.approx(0.8, abs=math.pi / 4096)
    assert samples[-1].azimuth_rad == pytest.approx(0.1, abs=math.pi / 16384)


def test_commanded_winch_torque_becomes_the_plant_winch_force_with_its_sign(held_sim):
    sim = held_sim
    client = odrive_client(sim)
    client.configure_torque_control(watchdog_timeout_s=5.0)
    client.set_torque(0.05)
    assert wait_until(lambda: sim.winch_emulator.commanded_torque_nm == 0.05)
    sim.step()
    # direction -1: a positive motor torque reels in, taubar_W = -0.05 * 4 / 0.02 = -10 N
    # (docs/winch_odrive.md), and (4.6) then accelerates l negatively (f_L = 0 when held).
    assert sim.winch_force_n == pytest.approx(-10.0, rel=1e-12)
    l_ddot = sim.plant.accelerations(sim.plant.state, sim.applied_inputs)[2]
    assert l_ddot == pytest.approx(-10.0 / PARAMS.actuator.jbar_kg, rel=1e-9)
    client.idle()
    assert wait_until(lambda: sim.winch_emulator.commanded_torque_nm == 0.0)
    sim.step()
    assert sim.winch_force_n == 0.0


def test_fixed_link_reports_its_length_and_ignores_winch_torque():
    fixed = load_system_params(config_path('fixed_cable'))
    config, _ = make_config()
    with HilSimulator(fixed, config) as sim:
        client = odrive_client(sim)
        client.configure_torque_control(watchdog_timeout_s=5.0)
        client.set_torque(0.1)
        assert wait_until(lambda: sim.winch_emulator.commanded_torque_nm == 0.1)
        sim.step()
        assert sim.winch_force_n == 0.0
        length = WINCH.geometry(fixed.actuator.radius_m).length_m(client.read_feedback().pos_turns)
        assert length == pytest.approx(fixed.actuator.fixed_length_m, abs=1e-6)


def test_held_vehicle_on_a_ship_moves_with_the_deck_and_its_imu_reads_that_motion():
    ship = PlatformSpec(kind='ship', heave_amplitude_m=0.3, heave_frequency_rad_s=1.1,
                        roll_amplitude_rad=0.08, roll_frequency_rad_s=0.7,
                        pitch_amplitude_rad=0.05, pitch_frequency_rad_s=0.9,
                        forward_speed_m_s=1.0, yaw_rate_rad_s=0.1)
    quiet = ImuSettings(accel_noise_density_m_s2_rt_hz=0.0, accel_bias_random_walk_m_s3_rt_hz=0.0,
                        gyro_noise_density_rad_s_rt_hz=0.0, gyro_bias_random_walk_rad_s2_rt_hz=0.0,
                        mag_noise_density_t_rt_hz=0.0)
    config, _ = make_config(platform=ship, imu=quiet)
    with HilSimulator(PARAMS, config) as sim:
        vehicle = PlantVehicleIO(sim)
        velocities, forces = [], []
        for _ in range(300):
            sim.step()
            velocities.append(sim.truth().plant.velocity_w)
            forces.append(vehicle.imu_flu()[0])
        truth = sim.truth()
        np.testing.assert_allclose(truth.q, [2.0, 0.8, 0.1], atol=1e-9)
        dt = config.dt_s
        # Central difference of the held velocity vs the accelerometer: the error is
        # dt^2 / 6 * |p'''| ~ 1e-7 m/s^2 for these sub-Hz deck motions; 1e-4 is generous.
        acceleration_fd = (velocities[-1] - velocities[-3]) / (2.0 * dt)
        rotation = truth.plant.rotation_wr
        acceleration_imu = rotation @ forces[-2] - np.array([0.0, 0.0, PARAMS.gravity_m_s2])
        np.testing.assert_allclose(acceleration_imu, acceleration_fd, atol=1e-4)
        assert np.linalg.norm(acceleration_fd) > 0.05  # the deck does accelerate


def test_bridge_arms_enters_offboard_and_the_plant_follows_rates_and_winch(flight):
    assert flight.drive(WAIT_S, lambda: flight.bridge.link_ok)
    flight.drive(1.2)  # PX4 needs an offboard signal within COM_OF_LOSS_T before OFFBOARD
    assert flight.command(flight.bridge.request_offboard())
    assert flight.command(flight.bridge.request_arm(True))
    assert flight.drive(3.0, lambda: flight.bridge.heartbeat.armed
                        and flight.bridge.heartbeat.offboard)
    assert flight.drive(1.0, lambda: flight.sim.truth().released)
    flight.omega = OMEGA_FLU
    flight.drive(0.4)
    truth = flight.sim.truth()
    assert truth.fault is None and truth.main_mode == px4.Px4MainMode.OFFBOARD
    # Rate loop (P 0.3-0.5 N m s/rad on J 0.029-0.055 kg m^2: ~0.1 s) plus rotor lag: after
    # 0.4 s each FLU rate is near its command; 35 % allows the transient and the cable.
    np.testing.assert_allclose(truth.plant.omega_r, OMEGA_FLU, rtol=0.35)
    flight.omega = np.zeros(3)
    length_before = truth.plant.link_length_m
    client = odrive_client(flight.sim)
    client.configure_torque_control(watchdog_timeout_s=5.0)
    # direction -1: a negative motor torque gives taubar_W = +4 N, paying the link out.
    client.set_torque(-0.02)
    flight.drive(0.2)
    truth = flight.sim.truth()
    assert truth.winch_force_n == pytest.approx(4.0, rel=1e-9)
    assert truth.plant.link_rate_m_s > 0.1
    assert truth.plant.link_length_m > length_before
    client.idle()


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match='dt_s'):
        HilConfig(dt_s=0.0)
    with pytest.raises(ValueError, match='kind'):
        PlatformSpec(kind='boat')
    with pytest.raises(ValueError, match='autopilot_divider'):
        HilConfig(autopilot_divider=0)
    config, _ = make_config(initial_link_length_m=20.0)
    with pytest.raises(ValueError, match='initial.link_length'):
        HilSimulator(PARAMS, config)


class _StateOnlyMotion:
    """A motion without the batched evaluations: the simulator falls back to ``state``."""

    def __init__(self, motion) -> None:
        self._motion = motion

    def state(self, t_s):
        return self._motion.state(t_s)

    def world_kinematics(self, t_s):
        return self._motion.world_kinematics(t_s)


def test_held_vehicle_on_a_ship_is_bit_identical_with_and_without_batched_platform():
    # The held state is evaluated for 64 steps per call on a symbolic motion; the held
    # trajectory and its IMU must equal the one-state-per-step path bit for bit (200 steps
    # cross three batches).
    ship = PlatformSpec(kind='ship', heave_amplitude_m=0.3, heave_frequency_rad_s=1.1,
                        roll_amplitude_rad=0.08, roll_frequency_rad_s=0.7,
                        pitch_amplitude_rad=0.05, pitch_frequency_rad_s=0.9,
                        forward_speed_m_s=1.0, yaw_rate_rad_s=0.1)
    sims = []
    for batched in (True, False):
        config, _ = make_config(platform=ship, dt_s=2e-3)
        sim = HilSimulator(PARAMS, config)
        if not batched:
            sim.platform = sim.plant.platform = _StateOnlyMotion(sim.platform)
        sims.append(sim)
    try:
        for _ in range(200):
            samples = []
            for sim in sims:
                sim.step()
                state = sim.plant.state
                samples.append(np.concatenate([state.position_w, state.velocity_w,
                                               *PlantVehicleIO(sim).imu_flu()]))
            assert np.array_equal(samples[0], samples[1])
    finally:
        for sim in sims:
            sim.close()
