"""Per-sample cost of the real-time cores: the DFL step and the general observer (no ROS).

Prints a before/after table measured in one process, interleaved call by call (so both
columns see the same load): "interpreted" is the CasADi virtual machine behind the same
Python code (the fallback when no compiler is present), "compiled" the generated C code of
:mod:`tethered_uav_ros.core.codegen`. Per call [us]: the median and 90th percentile of the
thread's CPU time (``time.thread_time_ns``: the cost of the call, not the time spent
waiting for a core the other processes hold) and, for the compiled path, the median of the
wall-clock time (``time.perf_counter``), which includes that waiting.

Controller, per DFL variant (the configs' rate model; DFL^a also with the torque model) and
per reference object the controller node builds (a ``SetpointSchedule`` in transition on
every channel, and ``select(Stacked(WaypointSpline, Constant))`` as ``reference/trajectory``
does): the node's step, ``flat_outputs_from_trajectory`` then ``DflController.update``
(the reference jets, the errors, b/E, the solve, the clamps, the Command), and
``update_from_trajectory``; its parts on the compiled path (jets alone, ``update`` alone).
A new ``PlatformState`` every step (a moving deck), so its packing is included. Target 100 us.

Robust DFL^a (``control/robust.py``) on the same kind of step, interleaved with the plain
DFL^a: without its disturbance observer, with the observer step by step in Python and with
the observer's generated step (the ratio of the last two is the gain of the generated step).

Observer: the general observer of ``config/cable.yaml`` (its observer settings) on exact
samples of a vehicle flying a sinusoidal reference (IMU 250 Hz, encoders 100 Hz, inputs set
at every IMU sample like the controller's compensator topic): ``update_imu`` plus the
``estimate`` published for that sample (target 150 us), ``update_gimbal`` and
``update_link_length`` (target 50 us each).

The load average of the machine is printed before and after, and a reference workload that
does not use the project's code (fixed small numpy calls and scalar Python, 20 numpy calls
and ~150 bytecode-level float operations) is timed in the same run: the other processes
share the cores and slow everything alike, so compare the columns of one run, and other
runs by their times divided by the reference.

Usage: ``python benchmarks/bench_step.py [--steps 1500] [--imu-samples 2500]``.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import time
from types import SimpleNamespace

import numpy as np

from tethered_uav_ros.control.dfl import DflController
from tethered_uav_ros.control.robust import (RobustDflConfig, RobustDflController,
                                             make_dfl_controller)
from tethered_uav_ros.core.codegen import CodegenSettings
from tethered_uav_ros.core.flatness import FlatnessMap, flat_outputs_from_trajectory
from tethered_uav_ros.core.frames import E3
from tethered_uav_ros.core.params import config_path, load_parameter_file, load_system_params
from tethered_uav_ros.core.trajectories import (Constant, SetpointSchedule, Sinusoid, Stacked,
                                                WaypointSpline, select)
from tethered_uav_ros.estimation.attitude import AttitudeFilterConfig
from tethered_uav_ros.estimation.hgo import GeneralObserver, GeneralObserverConfig
from tethered_uav_ros.sim.platform_motion import ShipPlatform

BANDWIDTH = [9.0, 9.0, 8.5]
DT_S = 0.004
CASES = (('DFL^a rate', 'cable', 'a', 'rate'), ('DFL^b rate', 'cable', 'b', 'rate'),
         ('DFL^a torque', 'cable', 'a', 'torque'), ('DFL^c rate', 'passive_leash', 'c', 'rate'),
         ('DFL fixed rate', 'fixed_cable', 'fixed', 'rate'))
NAMES = {'a': ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw'),
         'b': ('link_length', 'elevation', 'azimuth', 'thrust_angle', 'yaw'),
         'c': ('link_length', 'elevation', 'azimuth', 'yaw'),
         'fixed': ('elevation', 'azimuth', 'link_force', 'yaw')}
START = {'link_length': 2.0, 'elevation': 0.8, 'azimuth': 0.0, 'link_force': 3.0,
         'thrust_angle': 0.2, 'yaw': 0.0}
GOAL = {'link_length': 2.3, 'elevation': 0.9, 'azimuth': 0.15, 'link_force': 4.0,
        'thrust_angle': 0.25, 'yaw': 0.3}
SHIP = ShipPlatform(heave_amplitude_m=0.1, heave_frequency_rad_s=0.8, roll_amplitude_rad=0.05,
                    roll_frequency_rad_s=0.9, pitch_amplitude_rad=0.03,
                    pitch_frequency_rad_s=0.6, forward_speed_m_s=0.5, yaw_rate_rad_s=0.05)
INTERPRETED = CodegenSettings(enabled=False)


def references(names: tuple, duration_s: float) -> dict:
    """The controller node's two kinds of reference over ``duration_s``."""
    schedule = SetpointSchedule(names, [START[n] for n in names]).append(
        0.0, [GOAL[n] for n in names], duration_s)
    moving = ('elevation', 'azimuth')
    times = np.linspace(0.0, duration_s, 5)
    values = np.column_stack([START['elevation'] + 0.1 * np.sin(times),
                              START['azimuth'] + 0.1 * np.sin(0.7 * times)])
    others = tuple(n for n in names if n not in moving)
    spline = select(Stacked(WaypointSpline(moving, times, values),
                            Constant(others, [START[n] for n in others])), names)
    return {'setpoint': schedule, 'trajectory': spline}


def timed(call) -> tuple[int, float]:
    """``(CPU ns, wall s)`` of one call."""
    cpu, wall = time.thread_time_ns(), time.perf_counter()
    call()
    return time.thread_time_ns() - cpu, time.perf_counter() - wall


def summary(samples: list) -> tuple[float, float, float]:
    """Median and p90 of the CPU time and median of the wall time [us]."""
    cpu = 1e-3 * np.array([sample[0] for sample in samples], dtype=float)
    wall = 1e6 * np.array([sample[1] for sample in samples])
    return float(np.median(cpu)), float(np.percentile(cpu, 90)), float(np.median(wall))


def reference_workload() -> float:
    """Fixed work without the project's code (module docstring)."""
    vector, total = np.arange(3.0), 0.0
    for i in range(20):
        total += float(np.dot(vector, vector)) * i
        for j in range(3):
            total += math.sqrt(total + j) * 0.5
    return total


def bench_controller(label: str, config: str, output: str, rotation: str, steps: int,
                     rows: list) -> None:
    params = load_system_params(config_path(config))
    fixed = params.actuator.fixed_length_m if output == 'fixed' else None
    duration = steps * DT_S
    flatness = FlatnessMap(params, output)
    for kind, reference in references(NAMES[output], duration).items():
        ts = DT_S * np.arange(steps)
        platforms = [SHIP.state(float(t)) for t in ts]
        states = [flatness.evaluate(flat_outputs_from_trajectory(reference, float(t), fixed),
                                    p).state for t, p in zip(ts, platforms)]
        controllers = {}
        for name, settings in (('interpreted', INTERPRETED), ('compiled', None),
                               ('direct', None), ('law', None)):
            controller = DflController(params, output, rotation_model=rotation,
                                       rate_loop_bandwidth_rad_s=BANDWIDTH, codegen=settings)
            nominal = flatness.evaluate(flat_outputs_from_trajectory(reference, 0.0, fixed),
                                        platforms[0])
            controller.engage(0.0, nominal.state, platforms[0], nominal.link_force,
                              nominal.inputs.thrust_n)
            controllers[name] = controller
        flats = [flat_outputs_from_trajectory(reference, float(t), fixed) for t in ts]
        parts = {name: [] for name in ('interpreted', 'compiled', 'direct', 'jets', 'law')}
        for k, (t, state, platform) in enumerate(zip(ts.tolist(), states, platforms)):
            calls = [
                ('interpreted', lambda c=controllers['interpreted']: c.update(
                    t, state, platform, flat_outputs_from_trajectory(reference, t, fixed),
                    DT_S)),
                ('compiled', lambda c=controllers['compiled']: c.update(
                    t, state, platform, flat_outputs_from_trajectory(reference, t, fixed),
                    DT_S)),
                ('direct', lambda c=controllers['direct']: c.update_from_trajectory(
                    t, state, platform, reference, DT_S)),
                ('jets', lambda: flat_outputs_from_trajectory(reference, t, fixed)),
                ('law', lambda c=controllers['law'], flat=flats[k]: c.update(
                    t, state, platform, flat, DT_S)),
            ]
            # Rotate the order every step: no path always runs first (cold caches) or last.
            for name, call in calls[k % len(calls):] + calls[:k % len(calls)]:
                parts[name].append(timed(call))
        backend = controllers['compiled'].backend
        holding = sorted(name for name, c in controllers.items() if c.holding)
        rows.append((f'{label}, {kind}', parts, backend, holding))
        print(f'  {label:<15s} {kind:<10s} done ({backend}; controllers in the hold: '
              f'{holding or "none"})', flush=True)


ROBUST_PATHS = (('DFL^a', dict(enabled=False)),
                ('robust, observer off', dict(enabled=True, disturbance_source='off')),
                ('robust, observer step by step', dict(enabled=True)),
                ('robust, observer generated', dict(enabled=True)))


def bench_robust(steps: int) -> dict:
    """The node's DFL^a step (cable, rate model, setpoint in transition), plain and robust.

    Interleaved call by call: the plain law, the robust law without its observer, and with
    its observer step by step in Python (before) or in the generated kernel (after).
    """
    params = load_system_params(config_path('cable'))
    flatness = FlatnessMap(params, 'a')
    reference = references(NAMES['a'], steps * DT_S)['setpoint']
    ts = DT_S * np.arange(steps)
    platforms = [SHIP.state(float(t)) for t in ts]
    states = [flatness.evaluate(flat_outputs_from_trajectory(reference, float(t)), p).state
              for t, p in zip(ts, platforms)]
    nominal = flatness.evaluate(flat_outputs_from_trajectory(reference, 0.0), platforms[0])
    controllers = {}
    for label, config in ROBUST_PATHS:
        controller = make_dfl_controller(params, 'a', rotation_model='rate',
                                         rate_loop_bandwidth_rad_s=BANDWIDTH,
                                         config=RobustDflConfig(**config))
        if label.endswith('step by step'):
            controller = RobustDflController(params, 'a', rotation_model='rate',
                                             rate_loop_bandwidth_rad_s=BANDWIDTH,
                                             config=RobustDflConfig(**config),
                                             generated_observer=False)
        controller.engage(0.0, nominal.state, platforms[0], nominal.link_force,
                          nominal.inputs.thrust_n)
        controllers[label] = controller
    parts = {label: [] for label in controllers}
    for k, (t, state, platform) in enumerate(zip(ts.tolist(), states, platforms)):
        calls = [(label, functools.partial(c.update_from_trajectory, t, state, platform,
                                           reference, DT_S))
                 for label, c in controllers.items()]
        for label, call in calls[k % len(calls):] + calls[:k % len(calls)]:
            parts[label].append(timed(call))
    print(f'  robust DFL^a done (observer {controllers[ROBUST_PATHS[-1][0]].observer.backend})',
          flush=True)
    return parts


def flight_samples(params, count: int) -> list:
    """Exact IMU, encoder and input samples of a flight along a sinusoidal reference."""
    names = NAMES['a']
    reference = Sinusoid(names, offset=[START[n] for n in names],
                         amplitude=[0.2, 0.1, 0.1, 1.0, 0.2],
                         frequency_hz=[0.1, 0.12, 0.08, 0.15, 0.07], phase_rad=np.zeros(5))
    flatness = FlatnessMap(params, 'a')
    field = np.array(GeneralObserverConfig().magnetic_field_enu_t)
    bias = np.array([0.002, -0.001, 0.001])
    events = []
    for k in range(count):
        t = DT_S * k
        platform = SHIP.state(t)
        nominal = flatness.evaluate(flat_outputs_from_trajectory(reference, t), platform)
        rotation = nominal.state.rotation_wr
        acceleration = nominal.position_w_derivs[1]
        imu = SimpleNamespace(t_s=t, specific_force_flu=rotation.T @ (
            acceleration + params.gravity_m_s2 * E3), gyro_flu=nominal.state.omega_r + bias,
            mag_flu_tesla=rotation.T @ field, rotation_true=rotation)
        events.append(('inputs', (t, nominal.inputs.thrust_n, nominal.thrust_dot,
                                  nominal.inputs.winch_force_n)))
        events.append(('platform', (platform, t)))
        if k % 5 in (0, 2):
            # 100 Hz encoders between IMU samples (offset stamps, as the drivers' are).
            q = nominal.state.q
            events.append(('gimbal', SimpleNamespace(t_s=t - 0.001, elevation_rad=q[1],
                                                     azimuth_rad=q[2])))
            events.append(('winch', SimpleNamespace(t_s=t - 0.002, length_m=q[0])))
        events.append(('imu', imu))
    return events, flatness.evaluate(flat_outputs_from_trajectory(reference, 0.0),
                                     SHIP.state(0.0)).state


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.arccos(np.clip(0.5 * (np.trace(a.T @ b) - 1.0), -1.0, 1.0)))


def observer_config() -> GeneralObserverConfig:
    """The estimator's settings of config/cable.yaml (the observer block)."""
    values = load_parameter_file(config_path('cable'), 'estimator')
    attitude = AttitudeFilterConfig(kp_1_s=values.get('observer.attitude_kp_1_s', 4.0),
                                    ki_1_s2=values.get('observer.attitude_ki_1_s2', 4.0))
    return GeneralObserverConfig(min_link_force_n=values.get('observer.min_link_force_n', 0.5),
                                 input_delay_s=values.get('observer.input_delay_s', 0.0),
                                 attitude=attitude)


def bench_observer(samples: int, rows: list) -> None:
    params = load_system_params(config_path('cable'))
    events, start = flight_samples(params, samples)
    observers = {}
    for name, settings in (('interpreted', INTERPRETED), ('compiled', None)):
        observer = GeneralObserver(params, observer_config(), codegen=settings)
        observer.set_platform(SHIP.state(0.0), 0.0)
        observer.initialize(0.0, start, attitude_trusted=True)
        observers[name] = observer
    parts = {(kind, name): [] for kind in ('imu', 'gimbal', 'winch')
             for name in observers}
    for k, (kind, value) in enumerate(events):
        order = list(observers.items())[::1 if k % 2 else -1]
        for name, observer in order:
            if kind == 'inputs':
                observer.set_inputs(*value)
            elif kind == 'platform':
                observer.set_platform(*value)
            elif kind == 'imu':
                parts[(kind, name)].append(timed(lambda o=observer: (
                    o.update_imu(value), o.estimate(value.t_s))))
            elif kind == 'gimbal':
                parts[(kind, name)].append(timed(lambda o=observer: o.update_gimbal(value)))
            else:
                parts[(kind, name)].append(timed(lambda o=observer: o.update_link_length(value)))
    last = events[-1][1]
    estimate = observers['compiled'].estimate(last.t_s)
    print(f'  observer done ({observers["compiled"].backend}); at the last sample: converged='
          f'{estimate.health.converged}, attitude error '
          f'{_angle(estimate.state.rotation_wr, last.rotation_true):.2e} rad', flush=True)
    for kind, label, target in (('imu', 'observer: IMU sample + estimate', 150.0),
                                ('gimbal', 'observer: gimbal sample', 50.0),
                                ('winch', 'observer: winch sample', 50.0)):
        rows.append((label, {name: parts[(kind, name)] for name in observers},
                     observers['compiled'].backend, target))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=1500, help='control steps per case')
    parser.add_argument('--imu-samples', type=int, default=2500, help='IMU samples')
    args = parser.parse_args()
    load_before = os.getloadavg()
    print(f'load average before: {load_before[0]:.2f} (1 min), {os.cpu_count()} cores',
          flush=True)
    reference = [timed(reference_workload) for _ in range(3000)]
    controller_rows, observer_rows = [], []
    print('controller (building the kernels at first use may take a while):', flush=True)
    for case in CASES:
        bench_controller(*case, args.steps, controller_rows)
    robust_parts = bench_robust(args.steps)
    print('observer:', flush=True)
    bench_observer(args.imu_samples, observer_rows)
    load_after = os.getloadavg()
    reference += [timed(reference_workload) for _ in range(3000)]
    print()
    print('DFL step per call [us]: CPU median / p90, and the wall median of the compiled path '
          '(target: node step <= 100 us)')
    print(f'  {"case":<28s} {"interpreted":>15s} {"compiled":>15s} {"ratio":>6s} '
          f'{"wall":>6s} {"from trajectory":>16s} {"jets":>13s} {"update":>13s}  target')
    for label, parts, backend, _ in controller_rows:
        (mi, pi, _), (mc, pc, wc) = summary(parts['interpreted']), summary(parts['compiled'])
        (md, pd, _), (mj, pj, _) = summary(parts['direct']), summary(parts['jets'])
        ml, pl, _ = summary(parts['law'])
        verdict = 'met' if mc <= 100.0 and backend == 'compiled' else 'NOT met'
        print(f'  {label:<28s} {mi:7.1f} / {pi:5.1f} {mc:7.1f} / {pc:5.1f} {mi / mc:6.2f} '
              f'{wc:6.1f} {md:8.1f} / {pd:5.1f} {mj:5.1f} / {pj:5.1f} {ml:5.1f} / {pl:5.1f}  '
              f'{verdict}')
    print('robust DFL^a step (cable, rate model, update_from_trajectory on a setpoint in '
          'transition) [us]: CPU median / p90, wall median, ratio to DFL^a')
    plain = summary(robust_parts['DFL^a'])[0]
    for label, samples in robust_parts.items():
        median, p90, wall = summary(samples)
        verdict = 'met' if median <= 100.0 else 'NOT met'
        print(f'  {label:<34s} {median:7.1f} / {p90:5.1f} {wall:7.1f} {median / plain:6.2f}  '
              f'<= 100 us {verdict}')
    before = summary(robust_parts['robust, observer step by step'])[0]
    after = summary(robust_parts['robust, observer generated'])[0]
    print(f'  observer generated / step by step: {after / before:.2f}')
    print('observer per call [us]: CPU median / p90, and the wall median of the compiled path')
    print(f'  {"case":<34s} {"interpreted":>15s} {"compiled":>15s} {"ratio":>6s} '
          f'{"wall":>6s}  target')
    for label, parts, backend, target in observer_rows:
        (mi, pi, _), (mc, pc, wc) = summary(parts['interpreted']), summary(parts['compiled'])
        verdict = 'met' if mc <= target and backend == 'compiled' else 'NOT met'
        print(f'  {label:<34s} {mi:7.1f} / {pi:5.1f} {mc:7.1f} / {pc:5.1f} {mi / mc:6.2f} '
              f'{wc:6.1f}  <= {target:.0f} us {verdict}')
    cpu, _, wall = summary(reference)
    print(f'reference workload (no project code): CPU median {cpu:.1f} us, wall {wall:.1f} us')
    print(f'load average after: {load_after[0]:.2f} (1 min); "jets" = '
          'flat_outputs_from_trajectory, "update" = DflController.update on prebuilt '
          'FlatOutputs, "from trajectory" = update_from_trajectory (all compiled)')


if __name__ == '__main__':
    main()
