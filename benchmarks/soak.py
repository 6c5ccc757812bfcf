"""A long SITL flight: memory and CPU of every node, and the command gaps.

usage: ``python benchmarks/soak.py [--config cable] [--duration 600] [--period 5]
[--run-dir DIR]``

Flies ``scripts/run_sim.sh CONFIG --duration S --ports free`` and samples every node of the
run's ``pids`` file every ``--period`` seconds: RSS (``VmRSS`` of ``/proc/PID/status``) and
CPU (``utime + stime`` of ``/proc/PID/stat``). After the flight it prints, per node, the RSS
at the arming, at the end and its growth (goal: < 5 MB per node), the mean CPU share of one
core, and, from the bag, the gaps between consecutive ``cmd/body_rate_thrust`` commands
(receive times in the bag) against the control period ``1 / rate_hz`` of the config's
controller (goal: no gap > 3 periods), and the machine's 1-minute load average over the flight
(median and maximum: other work on the machine stretches the gaps). Writes ``DIR/soak.json``
and ``DIR/soak_rss.png``.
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


def sample(pid: int) -> tuple[float, float] | None:
    """``(RSS [MB], CPU time [s])`` of a process, None when it is gone."""
    try:
        status = Path(f'/proc/{pid}/status').read_text()
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return None
    rss_kb = next((int(line.split()[1]) for line in status.splitlines()
                   if line.startswith('VmRSS:')), None)
    if rss_kb is None:  # a zombie has no memory left to measure
        return None
    fields = stat[stat.rfind(')') + 2:].split()
    return rss_kb / 1024.0, (int(fields[11]) + int(fields[12])) / PAGE_TICKS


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

    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--config', default='cable')
    parser.add_argument('--duration', type=float, default=600.0)
    parser.add_argument('--period', type=float, default=5.0)
    parser.add_argument('--run-dir', type=Path, default=None)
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
    series: dict[str, list[tuple[float, float, float]]] = {}
    loads: list[float] = []
    armed_s = None
    start = time.monotonic()
    from tethered_uav_ros.tools.progress import Progress

    with Progress(args.duration + 30.0, 'soak', unit='s') as progress:
        while proc.poll() is None:
            now = time.monotonic()
            if armed_s is None and 'setpoint {' in (run_dir / 'run_sim.out').read_text(
                    errors='replace'):
                armed_s = now
            pids = {}
            if (run_dir / 'pids').is_file():
                for line in (run_dir / 'pids').read_text().splitlines():
                    name, pid = line.split()
                    pids[name] = int(pid)
            loads.append(os.getloadavg()[0])
            for name, pid in pids.items():
                value = sample(pid)
                if value is not None:
                    series.setdefault(name, []).append((now - start, *value))
            progress.update(min(now - start, args.duration + 30.0),
                            'armed' if armed_s else 'starting')
            time.sleep(args.period)
    out.close()
    code = proc.returncode
    t_armed = (armed_s - start) if armed_s else 0.0
    report: dict = {'exit': code, 'duration_s': args.duration, 'nodes': {}}
    print(f'soak: run_sim.sh exit {code}; {args.duration:.0f} s flight; run in {run_dir}')
    print(f"{'node':16s} {'RSS armed [MB]':>15s} {'RSS end [MB]':>13s} {'growth [MB]':>12s} "
          f"{'CPU [% core]':>13s}")
    worst_growth = 0.0
    for name, values in sorted(series.items()):
        flight = [v for v in values if v[0] >= t_armed] or values
        first, last = flight[0], flight[-1]
        growth = last[1] - first[1]
        cpu = 100.0 * (last[2] - first[2]) / max(last[0] - first[0], 1e-9)
        worst_growth = max(worst_growth, growth)
        report['nodes'][name] = {'rss_armed_mb': first[1], 'rss_end_mb': last[1],
                                 'growth_mb': growth, 'cpu_percent': cpu}
        print(f'{name:16s} {first[1]:15.1f} {last[1]:13.1f} {growth:12.2f} {cpu:13.1f}')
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
