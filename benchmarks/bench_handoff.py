"""Direct in-process handoff vs delivery over DDS in one composed process, per message.

usage: ``python benchmarks/bench_handoff.py [--rate 250] [--seconds 10] [--repeat 3]``

A chain shaped like the fast path runs in one process on the events loop of
:class:`~tethered_uav_ros.ros.process.ComposedProcess`: ``ingest`` takes ``bench/raw``
(``sensor_msgs/Imu``) and publishes ``bench/imu`` (``Imu``), ``estimate`` takes that and
publishes ``bench/state`` (``sensor_msgs/JointState``), ``control`` takes that and publishes
``bench/cmd`` (``geometry_msgs/TwistStamped``); each copies the header stamp. The feeder (this
process, another executor thread) publishes ``bench/raw`` at ``--rate`` stamped with the wall
clock and takes ``bench/cmd``: the chain's latency is the receive time minus the stamp. Two
modes, alternating, each ``--repeat`` times: ``dds`` (every hop over DDS, as the composed
process does by default) and ``handoff`` (``bench/imu`` and ``bench/state`` handed off by
``ros/handoff.py``; still published). Printed per mode, medians over the repeats: the chain
process's CPU per raw sample [us] (``time.process_time`` of that process, which also takes the
raw samples and publishes all three topics in both modes), commands per raw sample, latency
p50 / p99 [ms]; then the handoff / dds ratios. The machine's load average is printed before
and after: compare the ratios of one invocation.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
MODES = ('dds', 'handoff')
HANDED_OFF = ('bench/imu', 'bench/state')


def chain(mode: str, seconds: float) -> None:
    """The chain process: three relays in one process; prints its CPU time as JSON."""
    import rclpy
    from geometry_msgs.msg import TwistStamped
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu, JointState

    from tethered_uav_ros.ros.handoff import link_in_process
    from tethered_uav_ros.ros.process import ComposedProcess

    rclpy.init()
    counts = {'raw': 0}

    def relay(name, in_type, in_topic, out_type, out_topic, fill):
        node = Node(f'bench_{name}')
        pub = node.create_publisher(out_type, out_topic, qos_profile_sensor_data)

        def on_message(msg):
            out = out_type()
            out.header.stamp = msg.header.stamp
            fill(out)
            pub.publish(out)

        node.create_subscription(in_type, in_topic, on_message, qos_profile_sensor_data)
        return node

    def on_raw(out):
        counts['raw'] += 1
        out.angular_velocity.x = 0.1

    def state(out):
        out.name = ['link_length', 'elevation', 'azimuth']
        out.position = [2.0, 0.9, 0.0]

    def command(out):
        out.twist.linear.z = 15.0

    nodes = [relay('ingest', Imu, 'bench/raw', Imu, 'bench/imu', on_raw),
             relay('estimate', Imu, 'bench/imu', JointState, 'bench/state', state),
             relay('control', JointState, 'bench/state', TwistStamped, 'bench/cmd', command)]
    links = link_in_process(nodes, HANDED_OFF if mode == 'handoff' else ())
    composed = ComposedProcess(nodes, spin_timeout_s=0.05)
    print(json.dumps({'ready': True, 'links': [link.describe() for link in links]}),
          flush=True)
    cpu_at_start = None
    end = None
    while rclpy.ok():
        composed.spin_once()
        if cpu_at_start is None and counts['raw']:
            cpu_at_start, raw_at_start = time.process_time(), counts['raw']
            end = time.monotonic() + seconds
        if end is not None and time.monotonic() >= end:
            break
    cpu_s = time.process_time() - cpu_at_start
    print(json.dumps({'cpu_s': cpu_s, 'raw': counts['raw'] - raw_at_start}), flush=True)
    composed.shutdown()
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown()


def run_mode(mode: str, rate_hz: float, seconds: float, env: dict) -> dict:
    """One measurement: the chain process and the feeder / probe here."""
    import rclpy
    from geometry_msgs.msg import TwistStamped
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Imu

    proc = subprocess.Popen([sys.executable, __file__, '--chain', mode, '--seconds',
                             str(seconds)], cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE,
                            text=True, stdin=subprocess.DEVNULL)
    assert json.loads(proc.stdout.readline())['ready']
    context = Context()
    rclpy.init(context=context)
    node = Node('bench_feeder', context=context)
    pub = node.create_publisher(Imu, 'bench/raw', qos_profile_sensor_data)
    latencies: list[float] = []

    def on_cmd(msg):
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        latencies.append(time.time() - stamp)

    node.create_subscription(TwistStamped, 'bench/cmd', on_cmd, qos_profile_sensor_data)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    stop = threading.Event()
    spinner = threading.Thread(target=lambda: [executor.spin_once(timeout_sec=0.05)
                                               for _ in iter(stop.is_set, True)], daemon=True)
    spinner.start()
    deadline = time.monotonic() + 30.0
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    period = 1.0 / rate_hz
    sent = 0
    next_s = time.monotonic()
    try:
        while proc.poll() is None:
            msg = Imu()
            now = time.time()
            msg.header.stamp.sec = int(now)
            msg.header.stamp.nanosec = int((now - int(now)) * 1e9)
            pub.publish(msg)
            sent += 1
            next_s += period
            time.sleep(max(0.0, next_s - time.monotonic()))
        result = json.loads(proc.stdout.readline() or '{}')
    finally:
        stop.set()
        spinner.join(timeout=2.0)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    latencies.sort()

    def pct(q):
        return 1e3 * latencies[min(len(latencies) - 1, int(q * len(latencies)))] \
            if latencies else float('nan')

    raw = max(result.get('raw', 0), 1)
    return {'mode': mode, 'cpu_us_per_sample': 1e6 * result.get('cpu_s', float('nan')) / raw,
            'commands_per_sample': len(latencies) / max(sent, 1), 'p50_ms': pct(0.5),
            'p99_ms': pct(0.99)}


def main() -> int:
    """Alternate the modes, print medians and ratios."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--rate', type=float, default=250.0, help='raw samples per second')
    parser.add_argument('--seconds', type=float, default=10.0, help='per measurement')
    parser.add_argument('--repeat', type=int, default=3)
    parser.add_argument('--chain', choices=MODES, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.chain:
        chain(args.chain, args.seconds)
        return 0
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    env.setdefault('ROS_DOMAIN_ID', str(random.SystemRandom().randrange(60, 100)))
    os.environ.update(env)
    print(f'load average before: {os.getloadavg()}; {args.rate:g} Hz, {args.seconds:g} s x '
          f'{args.repeat} per mode', flush=True)
    results: dict[str, list[dict]] = {mode: [] for mode in MODES}
    for k in range(args.repeat):
        for mode in MODES:
            r = run_mode(mode, args.rate, args.seconds, env)
            results[mode].append(r)
            print(f"  {k + 1}/{args.repeat} {mode}: CPU {r['cpu_us_per_sample']:.0f} us/sample, "
                  f"commands/sample {r['commands_per_sample']:.3f}, latency p50 "
                  f"{r['p50_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms", flush=True)
    print(f'load average after: {os.getloadavg()}')
    keys = ('cpu_us_per_sample', 'commands_per_sample', 'p50_ms', 'p99_ms')
    medians = {mode: {key: statistics.median(r[key] for r in results[mode]) for key in keys}
               for mode in MODES}
    print('\n| mode | CPU [us / sample] | commands / sample | latency p50 [ms] | p99 [ms] |')
    print('|---|---|---|---|---|')
    for mode in MODES:
        m = medians[mode]
        print(f"| {mode} | {m['cpu_us_per_sample']:.0f} | {m['commands_per_sample']:.3f} | "
              f"{m['p50_ms']:.2f} | {m['p99_ms']:.2f} |")
    print('\nhandoff / dds (medians): ' + ', '.join(
        f"{key} {medians['handoff'][key] / medians['dds'][key]:.2f}" for key in keys))
    return 0


if __name__ == '__main__':
    sys.exit(main())
