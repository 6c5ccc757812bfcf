"""Benchmark of the real-time simulator's step (prints figures, no asserts, no ROS).

Builds :class:`~tethered_uav_ros.sim.hil.HilSimulator` as the ``sim`` node does for a params
file (``config/cable.yaml`` by default: ship platform, compliant cable, ``dt_s`` 0.002; the
node's parameter names and defaults), flies it through a real
:class:`~tethered_uav_ros.drivers.mavlink_bridge.MavlinkBridgeCore` on 127.0.0.1 (free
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

Usage: ``python benchmarks/bench_sim.py [--params config/cable.yaml] [--steps 5000]``.
"""

from __future__ import annotations

import argparse
import math
import socket
import statistics
import time
from collections import defaultdict
from dataclasses import replace
from typing import Any, Callable

import numpy as np

from tethered_uav_ros.core.params import config_path, load_parameter_file, system_params_from_dict
from tethered_uav_ros.core.specs import build
from tethered_uav_ros.drivers.mavlink_bridge import BridgeConfig, MavlinkBridgeCore
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.sim.hil import HilConfig, HilSimulator
from tethered_uav_ros.sim.hil import hil_config as sim_hil_config

#: The bridge's setpoint stream and poll period [s of simulated time] (the controller's 50 Hz).
BRIDGE_PERIOD_S = 0.02
#: Steady flight before timing starts [s]: rotor and rate-loop transients have decayed.
SETTLE_S = 1.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', 0))
        return int(sock.getsockname()[1])


def hil_config(flat: dict, listen_port: int, remote_port: int) -> HilConfig:
    """The ``HilConfig`` the ``sim`` node builds for the params ``flat`` (dotted keys).

    Same parameter names, defaults and rules as the node (``sim.hil.hil_config`` over the
    specs); only the ports are free ones here, and the autopilot runs on simulated time.
    """
    config = sim_hil_config(lambda cls, prefix, given: build(cls, flat, prefix, given))
    return replace(config, px4_listen_port=listen_port, px4_remote_port=remote_port,
                   winch_port=0, gimbal_port=0, autopilot_clock='simulation')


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
    try:
        # Before arming: the vehicle held on the (moving) platform, a reset at every step.
        held = time_calls(flight.sim.step, args.steps)
        flight.take_off()
        config = flight.config
        print(f'bench_sim: {args.params}: platform {config.platform.kind}, link model '
              f'{config.link_model}, dt {config.dt_s} s, autopilot every '
              f'{config.autopilot_divider} steps; flying since '
              f'{flight.sim.t_s:.2f} s simulated, {args.steps} steps per run')
        steps = time_steps(flight, args.steps)
        reference = time_calls(reference_workload, args.steps)
        print(summary('step() held (before arming)', held, config.dt_s))
        print(summary('step()', steps, config.dt_s))
        print(summary('reference workload', reference))
        ratio = statistics.median(steps) / statistics.median(reference)
        print(f'  step / reference (median)    {ratio:.2f}')
        print('per phase (timing wrappers included):')
        for label, times in phase_split(flight, args.steps).items():
            print(summary(label, times))
        print('other threads, per call (one step between calls, so at a new instant):')
        print(summary('truth() (50 Hz topics)',
                      time_calls(flight.sim.truth, 1000, flight.sim.step)))
        print(summary('gimbal state (100 Hz)',
                      time_calls(flight.sim._gimbal_state, 1000, flight.sim.step)))
        state = flight.sim.plant.state
        print(f'end: t {flight.sim.t_s:.3f} s, p_R {np.round(state.position_w, 6).tolist()}, '
              f'l {state.link_length_m:.6f} m, fault {flight.sim.fault}')
    finally:
        flight.close()


if __name__ == '__main__':
    main()
