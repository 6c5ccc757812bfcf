"""Benchmark of the foundation: plant RK4 step and flatness-map evaluation times.

Prints median and p99 per case and, as a machine-independent figure, the ratio to a baseline
measured in the same run: one evaluation of the W-matrix model (4.10) with ``numpy``
(``core.model.forward_dynamics``). Nothing is asserted; run it with
``python -m tethered_uav_ros.tools.bench_foundation`` (or the ``bench_foundation`` script);
on a terminal a progress bar shows the case and the time left (``tools/progress.py``).
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from tethered_uav_ros.core import trajectories as tr
from tethered_uav_ros.core.flatness import FlatnessMap, flat_outputs_from_trajectory
from tethered_uav_ros.core.model import Inputs, forward_dynamics
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig
from tethered_uav_ros.sim.platform_motion import ShipPlatform, StaticPlatform
from tethered_uav_ros.tools.progress import Progress

SHIP = dict(heave_amplitude_m=0.3, heave_frequency_rad_s=1.1, roll_amplitude_rad=0.08,
            roll_frequency_rad_s=0.9, pitch_amplitude_rad=0.05, pitch_frequency_rad_s=0.7,
            forward_speed_m_s=1.0, yaw_rate_rad_s=0.05)


def _timed(function, repeats: int, warmup: int) -> np.ndarray:
    """Wall-clock durations [s] of ``repeats`` calls after ``warmup`` discarded ones."""
    for _ in range(warmup):
        function()
    durations = np.empty(repeats)
    for index in range(repeats):
        start = time.perf_counter()
        function()
        durations[index] = time.perf_counter() - start
    return durations


def _reference(names: tuple, offsets: list, amplitudes: list) -> tr.Sinusoid:
    n = len(names)
    return tr.Sinusoid(names, offset=offsets, amplitude=amplitudes,
                       frequency_hz=np.linspace(0.6, 1.3, n), phase_rad=np.linspace(0.2, 1.5, n))


def _flatness_case(config: str, output: str, names: tuple, offsets: list, amplitudes: list,
                   platform) -> tuple:
    params = load_system_params(config_path(config))
    flatness = FlatnessMap(params, output)
    reference = _reference(names, offsets, amplitudes)
    fixed = params.actuator.fixed_length_m if output in ('fixed', 'planar') else None
    # Samples prebuilt over the 0.5 s the references are planned for, so only the map is timed.
    samples = [(flat_outputs_from_trajectory(reference, t, fixed), platform.state(t))
               for t in np.arange(0.0, 0.5, 1e-3)]
    steps = itertools.count()

    def evaluate():
        flatness.evaluate(*samples[next(steps) % len(samples)])

    return f'flatness {output} ({config})', evaluate


def _plant_case(config: str, link_model: str, platform, label: str) -> tuple:
    """One RK4 step of the plant, hovering at the nominal state of a constant flat output."""
    params = load_system_params(config_path(config))
    fixed = params.actuator.mode == 'fixed'
    flatness = FlatnessMap(params, 'fixed' if fixed else 'a')
    names = ('elevation', 'azimuth', 'link_force', 'yaw')
    values = [1.0, 0.1, 3.0, 0.3]
    if not fixed:
        names, values = ('link_length',) + names, [2.0] + values
    reference = tr.Constant(names, values)
    hover = flatness.evaluate(
        flat_outputs_from_trajectory(reference, 0.0,
                                     params.actuator.fixed_length_m if fixed else None),
        platform.state(0.0))
    plant = CartesianPlant.from_tether_state(params, platform,
                                             PlantConfig(dt_s=1e-3, link_model=link_model),
                                             0.0, hover.state)
    inputs = hover.inputs
    return f'plant RK4 step, {label}', lambda: plant.step(inputs)


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeats', type=int, default=3000, help='timed calls per case')
    parser.add_argument('--warmup', type=int, default=300, help='discarded calls per case')
    args = parser.parse_args(argv)

    params = load_system_params(config_path('cable'))
    rng = np.random.default_rng(0)
    ship = ShipPlatform(**SHIP)
    flatness = FlatnessMap(params, 'a')
    names = ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw')
    point = flatness.evaluate(
        flat_outputs_from_trajectory(_reference(names, [2.0, 1.0, 0.1, 3.0, 0.3],
                                                [0.1] * 5), 0.3), ship.state(0.3))
    platform_state = ship.state(0.3)
    baseline_inputs = Inputs(point.inputs.thrust_n, rng.normal(size=3), -3.0)

    cases = [('baseline: W model (4.10), numpy solve',
              lambda: forward_dynamics(point.state, baseline_inputs, platform_state, params))]
    cases.append(_plant_case('fixed_cable', 'rigid', StaticPlatform(),
                             'static platform, rigid, fixed length'))
    cases.append(_plant_case('cable', 'rigid', ship, 'ship, rigid, active winch'))
    cases.append(_plant_case('cable', 'compliant', ship, 'ship, compliant cable'))
    spatial = ('link_length', 'elevation', 'azimuth')
    cases.append(_flatness_case('cable', 'a', spatial + ('link_force', 'yaw'),
                                [2.0, 1.0, 0.1, 3.0, 0.3], [0.2, 0.1, 0.1, 1.0, 0.2], ship))
    cases.append(_flatness_case('cable', 'b', spatial + ('thrust_angle', 'yaw'),
                                [2.0, 1.0, 0.1, 0.3, 0.3], [0.2, 0.1, 0.1, 0.05, 0.2], ship))
    cases.append(_flatness_case('passive_leash', 'c', spatial + ('yaw',),
                                [2.0, 1.0, 0.1, 0.3], [0.2, 0.1, 0.1, 0.2], ship))
    cases.append(_flatness_case('fixed_cable', 'fixed', ('elevation', 'azimuth', 'link_force',
                                                         'yaw'),
                                [1.0, 0.1, 3.0, 0.3], [0.1, 0.1, 1.0, 0.2], ship))
    cases.append(_flatness_case('planar_imu_only', 'planar', ('elevation', 'thrust_angle'),
                                [0.9, 0.25], [0.1, 0.05], StaticPlatform()))

    print(f'bench_foundation: {args.repeats} timed calls per case after {args.warmup} warm-up')
    rows = []
    with Progress(len(cases), 'bench_foundation', unit='cases') as progress:
        for index, (label, function) in enumerate(cases, start=1):
            progress.set_status(label)
            durations = _timed(function, args.repeats, args.warmup) * 1e6
            rows.append((label, float(np.median(durations)),
                         float(np.percentile(durations, 99))))
            progress.print(f'  [{index}/{len(cases)}] {label}: median {rows[-1][1]:.1f} us')
            progress.advance()
    baseline = rows[0][1]
    print()
    print(f'{"case":52s} {"median [us]":>12s} {"p99 [us]":>10s} {"x baseline":>11s}')
    for label, median, p99 in rows:
        print(f'{label:52s} {median:12.1f} {p99:10.1f} {median / baseline:11.2f}')
    plant_median = rows[2][1]
    print(f'\nsummary: plant step (ship, rigid) {plant_median:.0f} us = '
          f'{1e3 / plant_median:.1f}x real time at 1 kHz; flatness y^a {rows[4][1]:.0f} us')


if __name__ == '__main__':
    main()
