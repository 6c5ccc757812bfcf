"""Benchmark of the ``recorder`` node's CPU: SingleThreadedExecutor vs the EventsExecutor loop.

A publisher process sends a flight's mix of messages (``sensor_msgs/JointState`` on ten
topics, ``--rate`` messages per second in all, about what ``scripts/run_sim.sh`` records)
for ``--duration`` seconds. The recorder records them twice, one after the other, each in a
process of its own on the same params:

- ``single``: :class:`~tethered_uav_ros.nodes.recorder.RecorderNode` spun by ``rclpy.spin``
  (a SingleThreadedExecutor: the recorder before it moved to the EventsExecutor);
- ``events``: the node's executable (``python -m tethered_uav_ros.nodes.recorder``:
  ``run_node``, whose default is the EventsExecutor loop).

Both subscribe serialized messages (``raw=True``, no deserialisation) and write them with
``rosbags``. Printed per variant: the recorder's CPU over the publishing window (user + system
from ``/proc``, % of one core), messages recorded, CPU per message [us]; and the ratio
events / single of the same run. The machine's other load changes both alike; repeat with
``--repeat`` and read the medians.

Usage: ``python benchmarks/bench_recorder.py [--rate 1000] [--duration 10] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rosbags.rosbag2 import Reader

REPO_ROOT = Path(__file__).resolve().parents[1]
TOPICS = [f'bench/topic_{i}' for i in range(10)]

PUBLISHER = r'''
import sys, time
import rclpy
from rclpy.node import Node
from sensor_msgs.msg import JointState
from tethered_uav_ros.ros.qos import SENSOR
rate, duration, topics = float(sys.argv[1]), float(sys.argv[2]), sys.argv[3:]
rclpy.init()
node = Node('bench_publisher')
pubs = [node.create_publisher(JointState, t, SENSOR) for t in topics]
msg = JointState(name=['link_length', 'elevation', 'azimuth'], position=[2.0, 0.8, 0.1],
                 velocity=[0.0, 0.0, 0.0], effort=[5.0, 0.0, 0.0])
deadline = time.monotonic() + 3.0
while time.monotonic() < deadline and min(p.get_subscription_count() for p in pubs) < 1:
    time.sleep(0.05)
time.sleep(1.0)
print('START', time.monotonic(), flush=True)
period, start, k = 1.0 / rate, time.monotonic(), 0
while time.monotonic() < start + duration:
    msg.header.stamp = node.get_clock().now().to_msg()
    pubs[k % len(pubs)].publish(msg)
    k += 1
    time.sleep(max(0.0, start + k * period - time.monotonic()))
print('END', time.monotonic(), k, flush=True)
'''

SINGLE_RUNNER = r'''
import sys
import rclpy
from rclpy.executors import ExternalShutdownException
from tethered_uav_ros.nodes.recorder import RecorderNode
rclpy.init(args=sys.argv)
node = RecorderNode()
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
'''


def cpu_s(pid: int) -> float:
    """User + system CPU time of ``pid`` so far [s]."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def run_variant(variant: str, rate: float, duration: float, work: Path, env: dict) -> dict:
    bag = work / f'bag_{variant}_{time.monotonic_ns()}'
    params = work / f'recorder_{variant}.yaml'
    topics = ', '.join(f"'{t}'" for t in TOPICS)
    types = ', '.join("'sensor_msgs/msg/JointState'" for _ in TOPICS)
    params.write_text(f"recorder:\n  ros__parameters:\n    bag_path: '{bag}'\n"
                      f"    topics: [{topics}]\n    types: [{types}]\n")
    ros_args = ['--ros-args', '--params-file', str(params)]
    if variant == 'single':
        command = [sys.executable, '-c', SINGLE_RUNNER, *ros_args]
    else:
        command = [sys.executable, '-m', 'tethered_uav_ros.nodes.recorder', *ros_args]
    recorder = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
    time.sleep(4.0)  # imports and start-up, outside the measured window
    publisher = subprocess.Popen([sys.executable, '-c', PUBLISHER, str(rate), str(duration),
                                  *TOPICS], env=env, stdout=subprocess.PIPE, text=True)
    line = publisher.stdout.readline()
    cpu0, t0 = cpu_s(recorder.pid), time.monotonic()
    end = publisher.stdout.readline().split()
    cpu1, t1 = cpu_s(recorder.pid), time.monotonic()
    publisher.wait()
    recorder.send_signal(signal.SIGINT)
    recorder.communicate(timeout=20)
    sent = int(end[2]) if len(end) == 3 else 0
    with Reader(bag) as reader:
        recorded = reader.message_count
    if not line.startswith('START'):
        raise RuntimeError(f'{variant}: the publisher did not start')
    percent = 100.0 * (cpu1 - cpu0) / (t1 - t0)
    return {'cpu_percent': percent, 'sent': sent, 'recorded': recorded,
            'us_per_msg': 1e6 * (cpu1 - cpu0) / max(sent, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--rate', type=float, default=1000.0, help='messages per second')
    parser.add_argument('--duration', type=float, default=10.0, help='seconds per variant')
    parser.add_argument('--repeat', type=int, default=3, help='runs of each variant')
    args = parser.parse_args()
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('ROS_DOMAIN_ID', str(random.randint(60, 99)))
    results: dict[str, list[dict]] = {'single': [], 'events': []}
    with tempfile.TemporaryDirectory(prefix='bench_recorder_') as tmp:
        for run in range(args.repeat):
            for variant in ('single', 'events'):
                r = run_variant(variant, args.rate, args.duration, Path(tmp), env)
                results[variant].append(r)
                print(f'run {run + 1}/{args.repeat} {variant:6s}: CPU {r["cpu_percent"]:5.1f} % '
                      f'of a core, {r["recorded"]}/{r["sent"]} messages recorded, '
                      f'{r["us_per_msg"]:.0f} us CPU per message', flush=True)
    print(f'\nrecorder at {args.rate:g} msg/s on {len(TOPICS)} topics, {args.duration:g} s, '
          f'medians of {args.repeat} runs (ROS_DOMAIN_ID={env["ROS_DOMAIN_ID"]}):')
    print('| executor | CPU [% core] | us CPU / msg | recorded / sent |')
    print('|---|---|---|---|')
    med = {}
    for variant, rows in results.items():
        med[variant] = statistics.median(r['cpu_percent'] for r in rows)
        us = statistics.median(r['us_per_msg'] for r in rows)
        rec = statistics.median(r['recorded'] / max(r['sent'], 1) for r in rows)
        print(f'| {variant} | {med[variant]:.1f} | {us:.0f} | {rec:.3f} |')
    print(f'ratio events / single (CPU): {med["events"] / med["single"]:.2f}')


if __name__ == '__main__':
    main()
