"""A long SITL flight: memory and CPU of every node, and the command gaps.

usage: ``python benchmarks/soak.py [--config cable] [--duration 600] [--period 5]
[--run-dir DIR] [--warm-up 30]``

Flies ``scripts/run_sim.sh CONFIG --duration S --ports free`` and samples every process of the
run's ``pids`` file (a node's own, or ``composed`` for the nodes the launch runs in one
process) every ``--period`` seconds: RSS (``VmRSS`` of ``/proc/PID/status``), its
anonymous part (``RssAnon``: the heap, where a leak grows; the file-backed rest is the mapped
libraries) and CPU (``utime + stime`` of ``/proc/PID/stat``). After the flight it prints, per
node, the RSS and the anonymous RSS from ``--warm-up`` seconds after the arming (the
trajectory is taken then: its spline's tables are a step of a few MB, no growth) to the
mission's end (its ``done``, ``FAILED`` or ``ENDED`` line; the stop after it frees memory),
their growth and the least-squares slope of the anonymous RSS per 10 minutes (goal: growth
< 5 MB per node, either measure), the mean CPU share of one core, and, from the bag, the gaps
between consecutive ``cmd/body_rate_thrust`` commands (receive times in the bag) against the
control period ``1 / rate_hz`` of the config's controller (goal: no gap > 3 periods), and the
machine's 1-minute load average over the flight (median and maximum: other work on the
machine stretches the gaps). Writes ``DIR/soak.json`` and ``DIR/soak_rss.png``.
"""

import argparse
import json
import math
import os
from pathlib import Path
import random
import statistics
import subprocess
import sys
import time

REPO_ROOT = Path(__file__).resolve().parents[1]
PAGE_TICKS = os.sysconf('SC_CLK_TCK')


def sample(pid: int) -> tuple[float, float, float] | None:
    """``(RSS [MB], anonymous RSS [MB], CPU time [s])`` of a process, None when it is gone."""
    try:
        status = Path(f'/proc/{pid}/status').read_text()
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return None
    kb = {line.split(':')[0]: int(line.split()[1]) for line in status.splitlines()
          if line.startswith(('VmRSS:', 'RssAnon:'))}
    if 'VmRSS' not in kb:  # a zombie has no memory left to measure
        return None
    fields = stat[stat.rfind(')') + 2:].split()
    return (kb['VmRSS'] / 1024.0, kb.get('RssAnon', 0) / 1024.0,
            (int(fields[11]) + int(fields[12])) / PAGE_TICKS)


def slope_per_10_min(points: list[tuple[float, float]]) -> float:
    """Least-squares slope of ``(t [s], value)`` points, per 600 s (nan for < 2 points)."""
    if len(points) < 2:
        return math.nan
    ts, values = [p[0] for p in points], [p[1] for p in points]
    t_mean, v_mean = statistics.fmean(ts), statistics.fmean(values)
    var = sum((t - t_mean) ** 2 for t in ts)
    if var == 0.0:
        return math.nan
    return 600.0 * sum((t - t_mean) * (v - v_mean) for t, v in zip(ts, values)) / var


def command_gaps(bag: Path, topic: str = '/tether/cmd/body_rate_thrust') -> list[float]:
    """Gaps [s] between consecutive messages of ``topic`` by their bag (receive) times."""
    from rosbags.rosbag2 import Reader

    times = []
    with Reader(bag) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        times = [t for _, t, _ in reader.messages(connections=connections)]
    return [(b - a) * 1e-9 for a, b in zip(times, times[1:])]


def main() -> int:
    """Fly, sample, print the figures; 1 when a goal is missed or the flight failed."""
    from tethered_uav_ros.core.params import load_params_document
    from tethered_uav_ros.tools.flight_safety import read_pids

    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--config', default='cable')
    parser.add_argument('--duration', type=float, default=600.0)
    parser.add_argument('--period', type=float, default=5.0)
    parser.add_argument('--run-dir', type=Path, default=None)
    parser.add_argument('--warm-up', type=float, default=30.0,
                        help='seconds after the arming before the memory baseline')
    args = parser.parse_args()
    run_dir = args.run_dir or REPO_ROOT / 'runs' / time.strftime('soak-%Y%m%d-%H%M%S')
    run_dir.mkdir(parents=True, exist_ok=True)
    config = load_params_document(REPO_ROOT / 'config' / f'{args.config}.yaml')
    rate_hz = config['/**/controller']['ros__parameters']['rate_hz']
    env = dict(os.environ, TETHERED_UAV_PROGRESS='off')
    env.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randrange(60, 100)))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    out = open(run_dir / 'run_sim.out', 'w')
    proc = subprocess.Popen(
        ['bash', str(REPO_ROOT / 'scripts' / 'run_sim.sh'), args.config, '--duration',
         str(args.duration), '--run-dir', str(run_dir), '--ports', 'free', '--replay-fps', '0.2'],
        cwd=REPO_ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    series: dict[str, list[tuple[float, float, float, float]]] = {}
    loads: list[float] = []
    armed_s = ended_s = None
    start = time.monotonic()
    from tethered_uav_ros.tools.progress import Progress

    with Progress(args.duration + 30.0, 'soak', unit='s') as progress:
        while proc.poll() is None:
            now = time.monotonic()
            text = (run_dir / 'run_sim.out').read_text(errors='replace')
            if armed_s is None and 'setpoint {' in text:
                armed_s = now
            if ended_s is None and any(f'] {word}' in text
                                       for word in ('done', 'FAILED', 'ENDED')):
                ended_s = now
            loads.append(os.getloadavg()[0])
            # One entry per process: a node's own, or `composed` for the nodes run together.
            for name, pid in read_pids(run_dir / 'pids').items():
                value = sample(pid)
                if value is not None:
                    series.setdefault(name, []).append((now - start, *value))
            progress.update(min(now - start, args.duration + 30.0),
                            'armed' if armed_s else 'starting')
            time.sleep(args.period)
    out.close()
    code = proc.returncode
    t_armed = (armed_s - start) if armed_s else 0.0
    t_base = t_armed + args.warm_up
    t_ended = (ended_s - start) if ended_s else math.inf
    if t_ended <= t_base + args.period:
        # A flight that ended within the warm-up: its whole flight (short, and with the
        # trajectory's step: say so rather than judge an empty window).
        print(f'soak: the mission ended {t_ended - t_armed:.0f} s after the arming, within '
              f'the {args.warm_up:g} s warm-up: memory from the arming on')
        t_base = t_armed
    report: dict = {'exit': code, 'duration_s': args.duration, 'nodes': {},
                    'window_s': [t_base, t_ended]}
    print(f'soak: run_sim.sh exit {code}; {args.duration:.0f} s flight; run in {run_dir}')
    print(f'memory from {args.warm_up:g} s after the arming to the mission\'s end: '
          f'{min(t_ended, time.monotonic() - start) - t_base:.0f} s')
    print(f"{'node':16s} {'RSS [MB]':>9s} {'growth':>7s} {'anon [MB]':>10s} {'growth':>7s} "
          f"{'anon/10min':>11s} {'CPU [% core]':>13s}")
    worst_growth = 0.0
    for name, values in sorted(series.items()):
        flight = [v for v in values if t_base <= v[0] <= t_ended]
        if not flight:
            continue
        first, last = flight[0], flight[-1]
        growth, anon_growth = last[1] - first[1], last[2] - first[2]
        slope = slope_per_10_min([(v[0], v[2]) for v in flight])
        cpu = 100.0 * (last[3] - first[3]) / max(last[0] - first[0], 1e-9)
        worst_growth = max(worst_growth, growth, anon_growth)
        report['nodes'][name] = {'rss_start_mb': first[1], 'rss_end_mb': last[1],
                                 'growth_mb': growth, 'anon_start_mb': first[2],
                                 'anon_end_mb': last[2], 'anon_growth_mb': anon_growth,
                                 'anon_slope_mb_per_10min': slope, 'cpu_percent': cpu}
        print(f'{name:16s} {last[1]:9.1f} {growth:7.2f} {last[2]:10.1f} {anon_growth:7.2f} '
              f'{slope:11.2f} {cpu:13.1f}')
    gaps = command_gaps(run_dir / 'bag') if (run_dir / 'bag' / 'metadata.yaml').is_file() else []
    period_s = 1.0 / rate_hz
    # Every gap of the bag, the pre-arm hold's stream included (PX4 needs it as much).
    worst = max(gaps) if gaps else math.nan
    over = sum(g > 3 * period_s for g in gaps)
    report.update({'control_period_s': period_s, 'commands': len(gaps) + 1,
                   'worst_gap_s': worst, 'gaps_over_3_periods': over})
    print(f'commands: {len(gaps) + 1}, worst gap {worst * 1e3:.0f} ms = '
          f'{worst / period_s:.1f} control periods ({period_s * 1e3:.0f} ms); '
          f'{over} gaps > 3 periods')
    if loads:
        report.update({'load_1min_median': statistics.median(loads),
                       'load_1min_max': max(loads)})
        print(f'load average (1 min) during the run: median {statistics.median(loads):.1f}, '
              f'max {max(loads):.1f} on {os.cpu_count()} cores')
    (run_dir / 'soak.json').write_text(json.dumps(report, indent=2))
    os.environ.setdefault('MPLBACKEND', 'Agg')
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4))
    for name, values in sorted(series.items()):
        ax.plot([v[0] for v in values], [v[1] for v in values], label=name)
    ax.axvline(t_armed, color='k', ls=':', label='armed')
    ax.axvspan(t_base, min(t_ended, ax.get_xlim()[1]), color='0.9', zorder=0,
               label='memory window')
    ax.set_xlabel('time [s]')
    ax.set_ylabel('RSS [MB]')
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(run_dir / 'soak_rss.png', dpi=100)
    ok = code == 0 and worst_growth < 5.0 and over == 0
    print(f"soak: {'goals met' if ok else 'GOALS MISSED'} (growth < 5 MB per node: "
          f'worst {worst_growth:.2f} MB; no gap > 3 periods: {over} such gaps)')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
