"""Seeded Monte-Carlo campaign: tethered vs free-flying landings on a slope or a ship deck.

Each run draws, from its own seed, the deck's motion phases (uniform) and amplitudes (80 to
100 % of roll 10 deg, pitch 5 deg, heave 0.3 m), a gust model (mean wind up to 1 N, Gauss-
Markov gusts of 0.2 to 1 N, 1 s), mass and thrust-model errors (uniform +-5 %) and sensor
noise (the default IMU; always on), then flies

- the tethered vehicle: the whole operation of :func:`~tethered_uav_ros.tools.operation.
  run_operation` (take-off, which measures the thrust gain, a short flight, the landing),
  with the robust DFL in the tracking phases (``--plain-dfl``: the plain one),
- the free-flying one: :func:`~tethered_uav_ros.tools.operation.run_free_flying_landing`
  (SE(3) position control, level, same descent and contact detection, no link),

and counts a landing as successful with no tip-over, no slide beyond 5 cm and a touchdown
at most 0.3 m/s (and the landed state reached). Runs execute in parallel on the local
cores (``--engine local``, a process pool) or on a Dask cluster (``--engine dask``; a
local cluster of ``--workers`` processes, or ``--scheduler HOST:PORT`` of a running one)
with the same function per run. On a terminal a progress bar counts the runs with the
elapsed and the remaining time (``tools/progress.py``; ``TETHERED_UAV_PROGRESS=lines`` for a
log file); the summary table and a PNG close the run::

    python -m tethered_uav_ros.tools.landing_campaign --runs 200 --surface deck --out DIR
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from tethered_uav_ros.tools.progress import Progress
from tethered_uav_ros.tools.operation import (OperationScenario, run_free_flying_landing,
                                              run_operation)

ENGINES = ('local', 'dask')


def draw_scenario(seed: int, surface: str, slope_deg: float,
                  robust_dfl: bool = True) -> OperationScenario:
    """The scenario of run ``seed`` (module docstring), reproducible from the seed alone."""
    rng = np.random.default_rng(seed)
    scale = rng.uniform(0.8, 1.0)
    return OperationScenario(
        surface=surface, slope_deg=slope_deg,
        roll_amplitude_deg=10.0 * scale, pitch_amplitude_deg=5.0 * scale,
        heave_amplitude_m=0.3 * scale,
        roll_phase_rad=float(rng.uniform(0.0, 2.0 * math.pi)),
        pitch_phase_rad=float(rng.uniform(0.0, 2.0 * math.pi)),
        heave_phase_rad=float(rng.uniform(0.0, 2.0 * math.pi)),
        mass_error=float(rng.uniform(-0.05, 0.05)),
        thrust_error=float(rng.uniform(-0.05, 0.05)),
        wind_n=tuple(float(v) for v in np.append(rng.uniform(-0.7, 0.7, 2), 0.0)),
        gust_std_n=float(rng.uniform(0.2, 1.0)), noise=True, flight_time_s=2.0,
        seed=int(seed), robust_dfl=robust_dfl)


def one_run(seed: int, surface: str, slope_deg: float, robust_dfl: bool = True) -> dict:
    """Both vehicles on the scenario of ``seed``; their metrics as plain dicts."""
    scenario = draw_scenario(seed, surface, slope_deg, robust_dfl)
    started = time.perf_counter()
    tethered = run_operation(scenario).metrics
    free = run_free_flying_landing(scenario).metrics
    return {'seed': seed, 'tethered': asdict(tethered), 'free': asdict(free),
            'wall_s': time.perf_counter() - started}


def run_local(seeds, surface: str, slope_deg: float, workers: int, progress: Progress,
              robust_dfl: bool = True) -> list:
    """The runs on a local process pool."""
    from concurrent.futures import ProcessPoolExecutor, as_completed
    results = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(one_run, seed, surface, slope_deg, robust_dfl)
                   for seed in seeds]
        for future in as_completed(futures):
            results.append(future.result())
            progress.advance()
    return results


def run_dask(seeds, surface: str, slope_deg: float, workers: int, scheduler: str | None,
             progress: Progress, robust_dfl: bool = True) -> list:
    """The runs on Dask: a local cluster of ``workers`` processes, or ``scheduler``'s."""
    from dask.distributed import Client, LocalCluster, as_completed
    if scheduler:
        client = Client(scheduler)
        cluster = None
    else:
        # One thread per worker process: each run is single-threaded Python; loopback only.
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               host='127.0.0.1', dashboard_address=None)
        client = Client(cluster)
    try:
        futures = client.map(one_run, list(seeds), surface=surface, slope_deg=slope_deg,
                             robust_dfl=robust_dfl, pure=False)
        results = []
        for future in as_completed(futures):
            results.append(future.result())
            progress.advance()
        return results
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def summarize(results: list) -> dict:
    """Success rate and the touchdown figures of each vehicle."""
    summary = {}
    for vehicle in ('tethered', 'free'):
        rows = [r[vehicle] for r in results]
        finite = lambda key: np.array([row[key] for row in rows  # noqa: E731
                                       if math.isfinite(row[key])])
        speed, tilt, slide = (finite(k) for k in ('touchdown_normal_speed_m_s',
                                                  'touchdown_tilt_deg', 'slide_m'))
        summary[vehicle] = {
            'runs': len(rows), 'success_rate': float(np.mean([row['success'] for row in rows])),
            'tip_overs': int(sum(row['tipped_over'] for row in rows)),
            'touchdown_speed_median_m_s': float(np.median(speed)) if speed.size else math.nan,
            'touchdown_speed_max_m_s': float(np.max(speed)) if speed.size else math.nan,
            'tilt_median_deg': float(np.median(tilt)) if tilt.size else math.nan,
            'tilt_p95_deg': float(np.percentile(tilt, 95)) if tilt.size else math.nan,
            'slide_median_m': float(np.median(slide)) if slide.size else math.nan,
            'slide_p95_m': float(np.percentile(slide, 95)) if slide.size else math.nan,
            'failures': sorted({row['failure'][:60] for row in rows if row['failure']})[:5],
        }
    return summary


def table(summary: dict) -> str:
    """The summary as a Markdown table."""
    lines = ['| vehicle | runs | success | tip-overs | touchdown m/s (median / max) | '
             'tilt deg (median / p95) | slide cm (median / p95) |',
             '|---|---|---|---|---|---|---|']
    for vehicle, label in (('tethered', 'tethered, y^b'), ('free', 'free-flying, SE(3)')):
        s = summary[vehicle]
        lines.append(f'| {label} | {s["runs"]} | {100 * s["success_rate"]:.1f} % | '
                     f'{s["tip_overs"]} | {s["touchdown_speed_median_m_s"]:.3f} / '
                     f'{s["touchdown_speed_max_m_s"]:.3f} | {s["tilt_median_deg"]:.2f} / '
                     f'{s["tilt_p95_deg"]:.2f} | {100 * s["slide_median_m"]:.2f} / '
                     f'{100 * s["slide_p95_m"]:.2f} |')
    return '\n'.join(lines)


def plot(results: list, path_png: str, title: str) -> None:
    """Touchdown speed, tilt and slide of every run, both vehicles, with the limits."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 3, figsize=(13, 4))
    for vehicle, colour in (('tethered', 'tab:blue'), ('free', 'tab:red')):
        values = {key: np.array([r[vehicle][key] for r in results], dtype=float)
                  for key in ('touchdown_normal_speed_m_s', 'touchdown_tilt_deg', 'slide_m')}
        for ax, key, scale in zip(axes, values, (1.0, 1.0, 100.0)):
            data = values[key][np.isfinite(values[key])] * scale
            ax.hist(data, bins=20, alpha=0.6, color=colour, label=vehicle)
    for ax, limit, label in zip(axes, (0.3, 3.0, 5.0), ('touchdown speed [m/s]',
                                                        'tilt to the normal [deg]',
                                                        'slide after touchdown [cm]')):
        ax.axvline(limit, color='k', linestyle='--', linewidth=0.8)
        ax.set_xlabel(label)
        ax.legend(fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path_png, dpi=90)
    plt.close(figure)


def main(argv: list[str] | None = None) -> None:
    """Command line (module docstring); exits 1 when the tethered success rate < --target."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--runs', type=int, default=200)
    parser.add_argument('--first-seed', type=int, default=0)
    parser.add_argument('--surface', choices=('deck', 'slope'), default='deck')
    parser.add_argument('--slope-deg', type=float, default=50.0)
    parser.add_argument('--engine', choices=ENGINES, default='local')
    parser.add_argument('--workers', type=int, default=2)
    parser.add_argument('--scheduler', default=None, help='a Dask scheduler HOST:PORT')
    parser.add_argument('--target', type=float, default=0.99,
                        help='required tethered success rate')
    parser.add_argument('--out', default='results/landing_campaign')
    parser.add_argument('--plain-dfl', action='store_true',
                        help='the tethered vehicle flies the plain DFL (default: the robust)')
    args = parser.parse_args(argv)
    if args.runs < 1 or args.workers < 1:
        parser.error('--runs and --workers must be >= 1')
    seeds = range(args.first_seed, args.first_seed + args.runs)
    progress = Progress(args.runs, 'campaign', unit='runs')
    robust = not args.plain_dfl
    print(f'campaign: {args.runs} seeded runs on the {args.surface}, engine {args.engine} '
          f'({args.workers} workers), tethered: {"robust" if robust else "plain"} DFL',
          flush=True)
    if args.engine == 'local':
        results = run_local(seeds, args.surface, args.slope_deg, args.workers, progress,
                            robust)
    else:
        results = run_dask(seeds, args.surface, args.slope_deg, args.workers, args.scheduler,
                           progress, robust)
    progress.close()
    results.sort(key=lambda r: r['seed'])
    summary = summarize(results)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'runs.json').write_text(json.dumps(results, indent=1, default=str) + '\n')
    (out / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    text = table(summary)
    (out / 'summary.md').write_text(f'# Landing campaign ({args.surface}, {args.runs} runs)\n\n'
                                    + text + '\n\n![campaign](campaign.png)\n')
    plot(results, str(out / 'campaign.png'), f'{args.runs} seeded landings on the '
         f'{args.surface}')
    print(text)
    for vehicle in ('tethered', 'free'):
        for failure in summary[vehicle]['failures']:
            print(f'  {vehicle} failure: {failure}')
    print(f'campaign: wrote {out}/summary.md, summary.json, runs.json, campaign.png')
    sys.exit(0 if summary['tethered']['success_rate'] >= args.target else 1)


if __name__ == '__main__':
    main()
