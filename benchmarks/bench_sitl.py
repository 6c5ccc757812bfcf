"""SITL benchmark: the default mission flown by ``scripts/run_sim.sh``, separate vs composed.

Each variant is one flight of ``scripts/run_sim.sh CONFIG --duration S --ports free
--compose ... --handoff ...`` (its own run directory and ROS domain), optionally at other
rates (``--rate HZ``: HIGHRES_IMU, estimates and control all at HZ, through an extra params
file, ``run_sim.sh --params``), optionally beside a CPU hog: a process
that keeps ``--hog`` of one core busy for the whole flight (busy 7 ms, idle 3 ms at 0.7), as
other work on a companion computer would. Read from the flight's ``report/summary.json``
(``tools/analyze_bag.py``), per variant:

- in-flight rates [Hz]: IMU (``imu/data``), estimate (``tether/state``), command
  (``cmd/body_rate_thrust``), setpoints sent (the bridge's counter);
- IMU-to-setpoint latency p50 / p90 / p99 / max [ms] (the bridge's measurement) and the match
  counts (exact / preceding stamp);
- CPU per process in flight [% of one core] and the stack's total (the hog not included);
- tracking RMS against the simulator's truth (link length [m], elevation, azimuth [rad],
  link force [N]); stale-command events; the run's exit status (0 = the mission flew);

then the ratios of each variant against the first one (the separate-process baseline) of
the same invocation. The machine's other load is printed before and after (``os.getloadavg``):
on a shared machine compare ratios within one invocation, and repeat (``--repeat``).

Variants (``--variants``, comma-separated): ``separate`` (every node its own process),
``composed`` (imu_ingest, estimator, controller in one process, delivering to each other over
DDS), ``direct`` (the same process, ``imu/data`` and ``tether/state`` handed from node to node
in the publishing call: ``ros/handoff.py``), ``direct-state`` (only ``tether/state`` handed
off: the estimator keeps taking ``imu/data`` from its queue, in arrival order with the
encoders), ``composed+bridge`` and ``direct+bridge`` (and
the MAVLink bridge in that process, on its own thread); each with ``:hog`` for the CPU-hog
flight.

Usage: ``python benchmarks/bench_sitl.py [--config cable] [--duration 20] [--rate HZ]
[--variants separate,composed,direct,separate:hog,composed:hog,direct:hog] [--repeat 1]
[--hog 0.7]``.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tethered_uav_ros.tools.progress import Progress

REPO_ROOT = Path(__file__).resolve().parents[1]
RUN_SIM = REPO_ROOT / 'scripts' / 'run_sim.sh'
CHAIN = 'imu_ingest estimator controller'
HANDED_OFF = 'imu/data tether/state'
#: Variant -> (run_sim.sh --compose, --handoff).
COMPOSE = {'separate': ('separate', 'none'), 'composed': (CHAIN, 'none'),
           'direct': (CHAIN, HANDED_OFF), 'direct-state': (CHAIN, 'tether/state'),
           'composed+bridge': (f'{CHAIN} mavlink_bridge', 'none'),
           'direct+bridge': (f'{CHAIN} mavlink_bridge', HANDED_OFF)}
#: Targets of the real-time fast path (issue "Real-time fast path"), printed next to the
#: figures.
TARGETS = {'rate_fraction': 0.95, 'p50_ms': 3.0, 'p99_ms': 8.0, 'cpu_total': 130.0,
           'link_length': 0.01, 'elevation': 5e-3, 'azimuth': 5e-3, 'link_force': 0.1}


def hog(fraction: float, stop: multiprocessing.Event) -> None:
    """Keep ``fraction`` of one core busy until ``stop`` is set (10 ms duty cycle)."""
    busy_s, idle_s = 0.01 * fraction, 0.01 * (1.0 - fraction)
    x = 0.0
    while not stop.is_set():
        end = time.perf_counter() + busy_s
        while time.perf_counter() < end:
            x = math.sin(x + 1.0)
        time.sleep(idle_s)


def rate_params(rate_hz: float, path: Path) -> Path:
    """A params file that runs HIGHRES_IMU at ``rate_hz`` and estimation and control on every
    IMU sample (the 250 Hz configuration at ``--rate 250``)."""
    path.write_text(f'''# bench_sitl.py --rate {rate_hz:g}: the IMU at that rate, estimation and
# control on every IMU sample.
/**/mavlink_bridge:
  ros__parameters:
    highres_imu_rate_hz: {float(rate_hz)}
/**/estimator:
  ros__parameters:
    publish_rate_hz: {float(rate_hz)}
    publish_every_imu_sample: true
/**/controller:
  ros__parameters:
    rate_hz: {float(rate_hz)}
    step_every_estimate: true
''')
    return path


def fly(config: str, duration_s: float, variant: str, hog_fraction: float, work: Path,
        extra_params: Path | None = None) -> dict:
    """One flight; the summary's figures."""
    kind, _, load = variant.partition(':')
    run_dir = work / f'{variant.replace(":", "_").replace("+", "_")}_{time.monotonic_ns()}'
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               ROS_DOMAIN_ID=str(random.randint(60, 99)))
    stop = multiprocessing.Event()
    hogger = None
    if load == 'hog':
        hogger = multiprocessing.Process(target=hog, args=(hog_fraction, stop), daemon=True)
        hogger.start()
    started = time.monotonic()
    try:
        proc = subprocess.run(['bash', str(RUN_SIM), config, '--duration', str(duration_s),
                               '--ports', 'free', '--compose', COMPOSE[kind][0],
                               '--handoff', COMPOSE[kind][1], '--run-dir', str(run_dir),
                               *(['--params', str(extra_params)] if extra_params else [])],
                              cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL)
    finally:
        stop.set()
        if hogger is not None:
            hogger.join(timeout=5.0)
    summary_path = run_dir / 'report' / 'summary.json'
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    realtime = summary.get('realtime', {})
    tracking = summary.get('tracking', {})
    latency = realtime.get('latency_imu_to_setpoint', {})
    return {
        'variant': variant, 'exit': proc.returncode, 'wall_s': time.monotonic() - started,
        'run_dir': str(run_dir), 'rates': realtime.get('rates_hz', {}),
        'latency': {k: latency.get(k, math.nan)
                    for k in ('n', 'p50_ms', 'p90_ms', 'p99_ms', 'max_ms')},
        'matches': realtime.get('latency_matches', {}),
        'cpu': realtime.get('cpu_percent', {}),
        'cpu_total': realtime.get('cpu_percent_total', math.nan),
        'tracking': {k: tracking.get(k, {}).get('rms', math.nan)
                     for k in ('link_length', 'elevation', 'azimuth', 'link_force')},
        'stale_events': realtime.get('stale_command_events', math.nan),
        'tail': proc.stdout.splitlines()[-3:]}


def _f(value, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return 'n/a'
    return f'{value:.{digits}g}'


def print_table(results: list[dict], imu_rate_hz: float | None) -> None:
    base = results[0]
    print('\n| variant | exit | IMU Hz | est Hz | cmd Hz | setpt Hz | lat p50 | p90 | p99 | '
          'max [ms] | exact/preceding | CPU total [%] | RMS l [m] | el | az [rad] | f_L [N] '
          '| stale |')
    print('|' + '---|' * 17)
    for r in results:
        rates, lat, trk = r['rates'], r['latency'], r['tracking']
        print(f"| {r['variant']} | {r['exit']} | {_f(rates.get('imu'))} | "
              f"{_f(rates.get('estimate'))} | {_f(rates.get('command'))} | "
              f"{_f(rates.get('setpoint'))} | {_f(lat['p50_ms'])} | {_f(lat['p90_ms'])} | "
              f"{_f(lat['p99_ms'])} | {_f(lat['max_ms'])} | "
              f"{r['matches'].get('matched_exact', '-')}/"
              f"{r['matches'].get('matched_preceding', '-')} | {_f(r['cpu_total'])} | "
              f"{_f(trk['link_length'])} | {_f(trk['elevation'])} | {_f(trk['azimuth'])} | "
              f"{_f(trk['link_force'])} | {r['stale_events']} |")
    print('\nCPU per process in flight [% of one core]:')
    for r in results:
        print(f"  {r['variant']}: " + ', '.join(f'{k} {_f(v)}' for k, v in r['cpu'].items()))
    print(f"\nRatios against {base['variant']} (same invocation):")

    def ratio(a, b):
        return _f(a / b, 3) if a and b and math.isfinite(a) and math.isfinite(b) else 'n/a'

    for r in results[1:]:
        print(f"  {r['variant']}: latency p50 "
              f"{ratio(r['latency']['p50_ms'], base['latency']['p50_ms'])}, p99 "
              f"{ratio(r['latency']['p99_ms'], base['latency']['p99_ms'])}, CPU total "
              f"{ratio(r['cpu_total'], base['cpu_total'])}, estimate rate "
              f"{ratio(r['rates'].get('estimate'), base['rates'].get('estimate'))}, RMS link "
              f"length {ratio(r['tracking']['link_length'], base['tracking']['link_length'])}")
    target = TARGETS
    if imu_rate_hz:
        print(f"\nTargets: estimate and command >= {target['rate_fraction']:.0%} of "
              f"{imu_rate_hz:g} Hz = {target['rate_fraction'] * imu_rate_hz:g} Hz; latency p50 <= "
              f"{target['p50_ms']} ms, p99 <= {target['p99_ms']} ms; stack <= "
              f"{target['cpu_total']} % CPU; RMS <= {target['link_length']} m, "
              f"{target['elevation']} rad, {target['link_force']} N.")


def configured_imu_rate(config: str) -> float | None:
    from tethered_uav_ros.core.params import load_params_document
    document = load_params_document(REPO_ROOT / 'config' / f'{config}.yaml')
    block = (document.get('/**/mavlink_bridge') or {}).get('ros__parameters') or {}
    return block.get('highres_imu_rate_hz')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--config', default='cable')
    parser.add_argument('--duration', type=float, default=20.0, help='flight after arming [s]')
    parser.add_argument('--variants',
                        default='separate,composed,direct,separate:hog,composed:hog,direct:hog')
    parser.add_argument('--rate', type=float, default=None,
                        help='HIGHRES_IMU, estimate and control rate [Hz] (default: the config)')
    parser.add_argument('--repeat', type=int, default=1)
    parser.add_argument('--hog', type=float, default=0.7, help='fraction of a core')
    parser.add_argument('--keep', action='store_true', help='keep the run directories')
    args = parser.parse_args()
    variants = [v for v in args.variants.split(',') if v]
    for variant in variants:
        kind, _, load = variant.partition(':')
        if kind not in COMPOSE or load not in ('', 'hog'):
            parser.error(f'unknown variant {variant!r}')
    work = Path(tempfile.mkdtemp(prefix='bench_sitl_'))
    extra = rate_params(args.rate, work / 'rate.yaml') if args.rate else None
    print(f'load average before: {os.getloadavg()}; runs in {work}'
          + (f'; rates {args.rate:g} Hz' if args.rate else ''), flush=True)
    results = []
    progress = Progress(args.repeat * len(variants), 'bench_sitl', unit='flights')
    for repeat in range(args.repeat):
        for variant in variants:
            progress.set_status(f'flight {repeat + 1}/{args.repeat} {variant}')
            result = fly(args.config, args.duration, variant, args.hog, work, extra)
            progress.print(f"flight {repeat + 1}/{args.repeat} {variant}: exit "
                           f"{result['exit']}, {result['wall_s']:.0f} s: "
                           + ' / '.join(result['tail']))
            progress.advance()
            results.append(result)
    progress.close()
    print(f'load average after: {os.getloadavg()}')
    print_table(results, args.rate or configured_imu_rate(args.config))
    (work / 'bench_sitl.json').write_text(json.dumps(results, indent=2))
    print(f'\nraw figures: {work / "bench_sitl.json"}')
    if not args.keep:
        for r in results:
            shutil.rmtree(os.path.join(r['run_dir'], 'bag'), ignore_errors=True)
    sys.exit(0)


if __name__ == '__main__':
    main()
