"""CPU per estimate of the ``controller`` node, in one process, against a minimal rclpy relay.

The controller node of ``config/cable.yaml`` (DFL^a, rate model, engaged and tracking, no
pre-arm hold) runs on a SingleThreadedExecutor with a driver node that publishes, per
estimate, ``platform/odom``, ``tether/state`` and ``vehicle/odom`` (what the estimator
publishes), stamped 10 ms apart, and waits for the command with that stamp. The CPU time of
the executor thread (``time.thread_time``) while it spins from the publication to the
command's arrival is the cost of one estimate: the controller's callbacks, its publications
and the driver's receipt of the command (the publications of the driver are outside the
measured interval). The process CPU (``time.process_time``, every thread, DDS's included,
and the driver's publications) over the same estimates is printed as well. The same is
measured in the same run for a relay node with the same subscriptions as the controller had
before issue 10 (``tether/state``, ``vehicle/odom``, ``platform/odom``) that publishes one
``TwistStamped`` per ``tether/state`` (the cost of rclpy itself for such a node), so the
ratio controller / relay compares runs on a loaded machine, and the same script run on an
older commit gives the before/after figures (docs/nodes.md).
The step time inside the node's callback (``step_time_ms`` of its diagnostics) is printed
too.

Usage: ``python benchmarks/bench_controller_node.py [--estimates 400]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import rclpy
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from tethered_uav_ros.core.frames import E3, link_direction, rotation_from_thrust_axis_and_yaw
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.nodes import conversions
from tethered_uav_ros.ros.parameters import use_command_line
from tethered_uav_ros.ros.qos import COMMAND, SENSOR

PERIOD_MS = 10
WARM_UP = 50
Q = np.array([2.0, 0.8, 0.1])
LINK_FORCE_N = 5.0
YAW = 0.3


def hover() -> TetherState:
    """The static equilibrium of (4.10) above a platform at rest (thrust m g e3 + f_L d_W)."""
    params = load_system_params(config_path('cable'))
    thrust = (params.vehicle.mass_kg * params.gravity_m_s2 * E3
              + LINK_FORCE_N * link_direction(Q[1], Q[2]))
    rotation = rotation_from_thrust_axis_and_yaw(thrust / np.linalg.norm(thrust), YAW)
    return TetherState(q=Q, q_dot=np.zeros(3), rotation_wr=rotation, omega_r=np.zeros(3))


class Relay(Node):
    """The controller's estimate subscriptions, one command per ``tether/state``."""

    def __init__(self) -> None:
        super().__init__('relay')
        self._pub = self.create_publisher(TwistStamped, 'cmd/body_rate_thrust', COMMAND)
        self.create_subscription(JointState, 'tether/state', self._on_tether, SENSOR)
        self.create_subscription(Odometry, 'vehicle/odom', lambda _msg: None, SENSOR)
        self.create_subscription(Odometry, 'platform/odom', lambda _msg: None, SENSOR)

    def _on_tether(self, msg: JointState) -> None:
        out = TwistStamped()
        out.header.stamp = msg.header.stamp
        out.twist.linear.z = 1.0
        self._pub.publish(out)


class Driver(Node):
    """Publishes the estimates and receives the commands."""

    def __init__(self) -> None:
        super().__init__('bench_driver')
        self.state = hover()
        self.platform = PlatformState.static()
        self.pubs = {topic: self.create_publisher(kind, topic, SENSOR)
                     for topic, kind in (('platform/odom', Odometry),
                                         ('tether/state', JointState),
                                         ('vehicle/odom', Odometry))}
        self.received: set[tuple[int, int]] = set()
        self.create_subscription(TwistStamped, 'cmd/body_rate_thrust', self._on_command,
                                 COMMAND)
        self.engage = self.create_client(SetBool, 'controller/engage')
        self.base_sec = self.get_clock().now().to_msg().sec

    def stamp(self, k: int):
        ms = k * PERIOD_MS
        return conversions.seconds_to_stamp(self.base_sec + ms / 1000.0)

    def publish(self, k: int) -> tuple[int, int]:
        stamp = self.stamp(k)
        self.pubs['platform/odom'].publish(
            conversions.platform_odometry(stamp, self.platform, 'odom', 'platform'))
        self.pubs['tether/state'].publish(
            conversions.tether_joint_state(stamp, self.state, LINK_FORCE_N))
        self.pubs['vehicle/odom'].publish(
            conversions.vehicle_odometry(stamp, self.state, self.platform, 'odom', 'base_link'))
        return stamp.sec, stamp.nanosec

    def _on_command(self, msg: TwistStamped) -> None:
        self.received.add((msg.header.stamp.sec, msg.header.stamp.nanosec))


def measure(executor, driver: Driver, count: int,
            first: int) -> tuple[list[float], list[float], int]:
    """Thread and process CPU [ms] per estimate (module docstring), and the lost ones.

    The estimate topics are best effort (sensor-data QoS): a message lost in transport on a
    loaded machine gives no command; after 1 s it is counted as lost and left out.
    """
    costs, process, lost = [], [], 0
    for k in range(first, first + count):
        process_started = time.process_time()
        key = driver.publish(k)
        started = time.thread_time()
        deadline = time.monotonic() + 1.0
        while key not in driver.received and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.005)
        if key in driver.received:
            costs.append(1e3 * (time.thread_time() - started))
            process.append(1e3 * (time.process_time() - process_started))
        else:
            lost += 1
    if lost > count // 10:
        raise RuntimeError(f'{lost} of {count} estimates gave no command')
    return costs, process, lost


def run(kind: str, estimates: int) -> tuple[list[float], dict]:
    """Per-estimate costs [ms] of the ``controller`` node or the ``relay``."""
    args = ['--ros-args', '--params-file', str(config_path('cable')), '-p',
            'hold_until_armed:=false', '-p', 'rate_hz:=100.0', '-p',
            'stale_timeout.estimate_s:=30.0', '-p', 'stale_timeout.platform_s:=30.0',
            '-p', 'stamp_limits.max_age_s:=1000000.0', '-p',
            'stamp_limits.max_future_s:=1000000.0']
    use_command_line(args)
    rclpy.init(args=args)
    executor = SingleThreadedExecutor()
    info: dict = {}
    try:
        driver = Driver()
        if kind == 'controller':
            from tethered_uav_ros.nodes.controller import ControllerNode
            node = ControllerNode()
        else:
            node = Relay()
        for n in (driver, node):
            executor.add_node(n)
        # Discovery, then (controller) the engage on the first estimate.
        deadline = time.monotonic() + 20.0
        while not driver.count_subscribers('tether/state') and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        driver.publish(0)
        for _ in range(20):
            executor.spin_once(timeout_sec=0.01)
        if kind == 'controller':
            while not driver.engage.service_is_ready():
                executor.spin_once(timeout_sec=0.05)
            future = driver.engage.call_async(SetBool.Request(data=True))
            executor.spin_until_future_complete(future, timeout_sec=20.0)
            if not future.result().success:
                raise RuntimeError(future.result().message)
        measure(executor, driver, WARM_UP, 1)
        costs, process, lost = measure(executor, driver, estimates, 1 + WARM_UP)
        info = {'lost': lost, 'process_ms': statistics.median(process)}
        if kind == 'controller':
            info.update(step_time_ms=round(node._step_ms, 3),
                        watchdog_steps=node.supervisor.watchdog_steps,
                        mode=node.supervisor.mode.value)
        node.destroy_node()
        driver.destroy_node()
    finally:
        executor.shutdown()
        rclpy.try_shutdown()
    return costs, info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--estimates', type=int, default=400)
    args = parser.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    print(f'load average before: {os.getloadavg()[0]:.2f}')
    relay, relay_info = run('relay', args.estimates)
    controller, info = run('controller', args.estimates)
    relay_after, relay_after_info = run('relay', args.estimates)
    baseline = statistics.median(relay + relay_after)
    print(f'per estimate, thread CPU [ms] over {args.estimates} estimates (median / p90):')
    for name, values in (('relay (same subscriptions)', relay + relay_after),
                         ('controller node', controller)):
        p90 = float(np.percentile(values, 90))
        print(f'  {name:28s} {statistics.median(values):7.3f} / {p90:7.3f}')
    print(f'  controller / relay (median)  {statistics.median(controller) / baseline:7.2f}')
    relay_process = statistics.median([relay_info['process_ms'], relay_after_info['process_ms']])
    print(f'process CPU per estimate [ms] (median; includes the driver publishing the estimate '
          f'and every DDS thread): relay {relay_process:.3f}, controller '
          f'{info["process_ms"]:.3f}, ratio {info["process_ms"] / relay_process:.2f}')
    print(f'  controller: lost {info["lost"]}, step {info["step_time_ms"]} ms, watchdog steps '
          f'{info["watchdog_steps"]}, mode {info["mode"]}; relay lost {relay_info["lost"]} + '
          f'{relay_after_info["lost"]}')
    print(f'load average after: {os.getloadavg()[0]:.2f}')


if __name__ == '__main__':
    main()
