"""Benchmark of the real-time simulator's step (prints figures, no asserts, no ROS).

Builds :class:`~tethered_uav_ros.sim.hil.HilSimulator` as the ``sim`` node does for a params
file (``config/cable.yaml`` by default: ship platform, compliant cable, ``dt_s`` 0.002; the
node's parameter names and defaults), flies it through a real
:class:`~tethered_uav_ros.protocols.mavlink_bridge_core.MavlinkBridgeCore` on 127.0.0.1 (free
ports) clocked on *simulated* time (so the run is as fast as the CPU allows and the same on
any machine): link up, offboard, arm, spin-up and release, then a hover command streamed at
50 Hz. It times ``step()`` while the vehicle is held before arming, and in that flying state:

- per step: median and p99 [us], and the share of the 2 ms real-time budget;
- the split per phase (plant RK4, autopilot emulator, IMU sample, actuators) from a second
  run with timing wrappers (their own overhead, ~0.3 us per call, is included);
- per call of what the node's other threads do under the simulator's lock: ``truth()`` (the
  50 Hz topics) and the gimbal emulator's state source (100 Hz), each after a step;
- a reference workload that does not use the project's code (fixed numpy and scalar Python
  work), measured in the same run: the step time divided by it compares runs on a loaded or
  a different machine.

The TCP device emulators are not started (their threads would only add noise here).

Usage: ``python benchmarks/bench_sim.py [--params config/cable.yaml] [--steps 5000]``; on a
terminal a progress bar shows the stage and the time left.
"""

from __future__ import annotations

import argparse
import math
import socket
import statistics
import time
from collections import defaultdict
from typing import Any, Callable

import numpy as np

from tethered_uav_ros.core.params import config_path, load_parameter_file, system_params_from_dict
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.protocols.gimbal_board import GimbalCalibration
from tethered_uav_ros.protocols.mavlink_bridge_core import BridgeConfig, MavlinkBridgeCore
from tethered_uav_ros.sim.hil import (GimbalSettings, HilConfig, HilSimulator, ImuSettings,
                                      PlatformSpec, WinchSettings)
from tethered_uav_ros.tools.progress import Progress

#: The bridge's setpoint stream and poll period [s of simulated time] (the controller's 50 Hz).
BRIDGE_PERIOD_S = 0.02
#: Steady flight before timing starts [s]: rotor and rate-loop transients have decayed.
SETTLE_S = 1.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', 0))
        return int(sock.getsockname()[1])


def hil_config(flat: dict, listen_port: int, remote_port: int) -> HilConfig:
    """The ``HilConfig`` of ``SimNode._declare_config`` for the params ``flat`` (dotted keys).

    Same parameter names and defaults as the node; only the ports are free ones here.
    """
    def p(name: str, default: Any) -> Any:
        return flat.get(name, default)

    def axis(prefix: str) -> GimbalCalibration:
        return GimbalCalibration(zero_offset_counts=p(f'{prefix}.zero_offset_counts', 0),
                                 direction=p(f'{prefix}.direction', 1),
                                 counts_per_rev=p(f'{prefix}.counts_per_rev', 4096))

    platform = PlatformSpec(
        kind=p('platform.kind', 'static'), position_w=tuple(p('platform.position', [0.0] * 3)),
        yaw_rad=p('platform.yaw', 0.0), velocity_w=tuple(p('platform.velocity', [0.0] * 3)),
        circle_radius_m=p('platform.circle_radius', 2.0),
        circle_rate_rad_s=p('platform.circle_rate', 0.2),
        circle_heading=p('platform.circle_heading', 'tangent'),
        heave_amplitude_m=p('platform.heave_amplitude', 0.0),
        heave_frequency_rad_s=p('platform.heave_frequency', 0.0),
        roll_amplitude_rad=p('platform.roll_amplitude', 0.0),
        roll_frequency_rad_s=p('platform.roll_frequency', 0.0),
        pitch_amplitude_rad=p('platform.pitch_amplitude', 0.0),
        pitch_frequency_rad_s=p('platform.pitch_frequency', 0.0),
        forward_speed_m_s=p('platform.forward_speed', 0.0),
        yaw_rate_rad_s=p('platform.yaw_rate', 0.0))
    imu = ImuSettings(
        rate_hz=p('imu.rate_hz', 200.0),
        accel_noise_density_m_s2_rt_hz=p('imu.accel_noise_density', 2.0e-3),
        accel_bias_flu_m_s2=tuple(p('imu.accel_bias', [0.0] * 3)),
        accel_bias_random_walk_m_s3_rt_hz=p('imu.accel_bias_random_walk', 1.0e-4),
        gyro_noise_density_rad_s_rt_hz=p('imu.gyro_noise_density', 1.0e-4),
        gyro_bias_flu_rad_s=tuple(p('imu.gyro_bias', [0.0] * 3)),
        gyro_bias_random_walk_rad_s2_rt_hz=p('imu.gyro_bias_random_walk', 1.0e-5),
        mag_noise_density_t_rt_hz=p('imu.mag_noise_density', 1.0e-8))
    winch = WinchSettings(direction=p('winch.direction', 1), zero_turns=p('winch.zero_turns', 0.0),
                          length_at_zero_m=p('winch.length_at_zero_m', 0.0),
                          gear_ratio=p('winch.gear_ratio', 1.0), axis=p('winch.axis', 0),
                          time_constant_s=p('winch.time_constant_s', 0.0))
    gimbal = GimbalSettings(elevation=axis('gimbal.elevation'), azimuth=axis('gimbal.azimuth'),
                            rate_hz=p('gimbal.rate_hz', 200.0),
                            noise_std_counts=p('gimbal.noise_std_counts', 0.0))
    return HilConfig(
        dt_s=p('dt_s', 1e-3), link_model=p('link_model', 'compliant'), platform=platform,
        rotor_time_constant_s=p('rotor_time_constant_s', 0.03),
        torque_limit_nm=tuple(p('torque_limit_nm', [1.0, 1.0, 0.5])), imu=imu, winch=winch,
        gimbal=gimbal, px4_instance=p('px4.instance', 0), px4_listen_port=listen_port,
        px4_remote_port=remote_port, winch_port=0, gimbal_port=0,
        thrust_model_fac=p('px4.thrust_model_fac', 0.0),
        com_of_loss_t_s=p('px4.com_of_loss_t_s', 1.0),
        offboard_loss_action=p('px4.offboard_loss_action', 0),
        initial_link_length_m=p('initial.link_length', 2.0),
        initial_elevation_rad=p('initial.elevation', 0.8),
        initial_azimuth_rad=p('initial.azimuth', 0.0), initial_yaw_rad=p('initial.yaw', 0.0),
        real_time_factor=p('real_time_factor', 1.0), seed=p('seed', 0))


class SimTimeFlight:
    """The simulator and a bridge in one thread, the bridge clocked on simulated time."""

    def __init__(self, params_file: str) -> None:
        flat = load_parameter_file(params_file, 'sim')
        self.params = system_params_from_dict(flat)
        bridge_port = free_udp_port()
        self.config = hil_config(flat, free_udp_port(), bridge_port)
        self.sim = HilSimulator(self.params, self.config)
        self.bridge = MavlinkBridgeCore(BridgeConfig(
            thrust_model=px4.ThrustModel(self.params.vehicle.thrust_max_n,
                                         self.config.thrust_model_fac),
            connection_url=f'udpin:127.0.0.1:{bridge_port}', highres_imu_rate_hz=100.0))
        self.hover_n = self.params.vehicle.mass_kg * self.params.gravity_m_s2
        self._next_bridge_s = 0.0

    def _bridge(self) -> None:
        now = self.sim.t_s
        if now + 1e-9 < self._next_bridge_s:
            return
        self._next_bridge_s = now + BRIDGE_PERIOD_S
        self.bridge.set_command(now, np.zeros(3), self.hover_n)
        self.bridge.poll(now)
        self.bridge.tick(now)

    def advance(self, duration_s: float, until: Callable[[], bool] | None = None) -> bool:
        """Step (and serve the bridge) for ``duration_s`` simulated seconds or until ``until``."""
        end = self.sim.t_s + duration_s
        while self.sim.t_s < end:
            self.sim.step()
            self._bridge()
            if until is not None and until():
                return True
        return until is None or until()

    def take_off(self) -> None:
        """Link, offboard, arm, release; then ``SETTLE_S`` of hover."""
        if not self.advance(5.0, lambda: self.bridge.link_ok):
            raise RuntimeError('bench_sim: no MAVLink link to the emulator')
        self.advance(1.2)  # an offboard signal within COM_OF_LOSS_T before the switch
        for handle in (self.bridge.request_offboard(), self.bridge.request_arm(True)):
            if not (self.advance(5.0, lambda: handle.done) and handle.ok):
                raise RuntimeError('bench_sim: offboard / arming refused')
        if not self.advance(2.0, lambda: self.sim.released):
            raise RuntimeError('bench_sim: the vehicle was not released')
        self.advance(SETTLE_S)

    def close(self) -> None:
        self.bridge.close()
        self.sim.close()


def time_steps(flight: SimTimeFlight, steps: int) -> list[float]:
    """Wall time [s] of each of ``steps`` calls of ``step()`` (the bridge between, untimed)."""
    times = []
    clock = time.perf_counter
    for _ in range(steps):
        start = clock()
        flight.sim.step()
        times.append(clock() - start)
        flight._bridge()
    return times


def phase_split(flight: SimTimeFlight, steps: int) -> dict[str, list[float]]:
    """Time per call of the step's phases, by wrapping them for ``steps`` steps."""
    sim = flight.sim
    totals: dict[str, list[float]] = defaultdict(list)
    clock = time.perf_counter

    def wrap(owner: Any, name: str, label: str) -> Callable[[], None]:
        original = getattr(owner, name)

        def timed(*args: Any, **kwargs: Any) -> Any:
            start = clock()
            try:
                return original(*args, **kwargs)
            finally:
                totals[label].append(clock() - start)
        setattr(owner, name, timed)
        return lambda: delattr(owner, name)

    restore = [wrap(sim.plant, 'step', 'plant.step (RK4)'),
               wrap(sim.emulator, 'step', 'emulator.step'),
               wrap(sim, '_imu_sample', '  of which IMU sample'),
               wrap(sim, '_actuate', 'actuators')]
    try:
        totals['step (total)'] = time_steps(flight, steps)
    finally:
        for undo in restore:
            undo()
    return totals


def time_calls(function: Callable[[], Any], calls: int,
               between: Callable[[], Any] | None = None) -> list[float]:
    """Wall time [s] of each of ``calls`` calls of ``function`` (``between`` untimed)."""
    times = []
    clock = time.perf_counter
    for _ in range(calls):
        if between is not None:
            between()
        start = clock()
        function()
        times.append(clock() - start)
    return times


def reference_workload() -> None:
    """Fixed work independent of the project's code: 3x3 numpy products and scalar Python."""
    a = np.eye(3) * 1.0001
    v = np.ones(3)
    for _ in range(8):
        v = a @ v + np.cross(v, a[0])
    s = 0.0
    for i in range(100):
        s += math.sqrt(i + 1.0) * 1e-3
    return None


def summary(label: str, times: list[float], budget_s: float | None = None) -> str:
    us = sorted(t * 1e6 for t in times)
    median = statistics.median(us)
    p99 = us[min(len(us) - 1, int(0.99 * len(us)))]
    text = f'  {label:<29} median {median:8.1f} us   p99 {p99:8.1f} us   n {len(us)}'
    if budget_s is not None:
        text += f'   ({100.0 * median * 1e-6 / budget_s:.1f} % of the {budget_s * 1e3:g} ms step)'
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--params', default=str(config_path('cable')),
                        help='ROS 2 params file (the sim node block is used)')
    parser.add_argument('--steps', type=int, default=5000, help='steps timed per run')
    args = parser.parse_args()
    flight = SimTimeFlight(args.params)
    # Stages: held steps, take-off, flying steps, reference, phase split, truth(), gimbal.
    progress = Progress(7, 'bench_sim', unit='stages')
    try:
        # Before arming: the vehicle held on the (moving) platform, a reset at every step.
        progress.set_status('held steps')
        held = time_calls(flight.sim.step, args.steps)
        progress.advance(status='take-off')
        flight.take_off()
        progress.advance(status='flying steps')
        config = flight.config
        out = progress.print
        out(f'bench_sim: {args.params}: platform {config.platform.kind}, link model '
            f'{config.link_model}, dt {config.dt_s} s, autopilot every '
            f'{config.autopilot_divider} steps; flying since '
            f'{flight.sim.t_s:.2f} s simulated, {args.steps} steps per run')
        steps = time_steps(flight, args.steps)
        progress.advance(status='reference workload')
        reference = time_calls(reference_workload, args.steps)
        progress.advance(status='phase split')
        out(summary('step() held (before arming)', held, config.dt_s))
        out(summary('step()', steps, config.dt_s))
        out(summary('reference workload', reference))
        ratio = statistics.median(steps) / statistics.median(reference)
        out(f'  step / reference (median)    {ratio:.2f}')
        out('per phase (timing wrappers included):')
        for label, times in phase_split(flight, args.steps).items():
            out(summary(label, times))
        progress.advance(status='truth()')
        out('other threads, per call (one step between calls, so at a new instant):')
        out(summary('truth() (50 Hz topics)',
                    time_calls(flight.sim.truth, 1000, flight.sim.step)))
        progress.advance(status='gimbal state')
        out(summary('gimbal state (100 Hz)',
                    time_calls(flight.sim._gimbal_state, 1000, flight.sim.step)))
        progress.advance()
        progress.close()
        state = flight.sim.plant.state
        print(f'end: t {flight.sim.t_s:.3f} s, p_R {np.round(state.position_w, 6).tolist()}, '
              f'l {state.link_length_m:.6f} m, fault {flight.sim.fault}')
    finally:
        progress.close()
        flight.close()


if __name__ == '__main__':
    main()
