"""The composed runner (``tethered_uav_ros.ros.composition``): what its executors dispatch, the
node set in one real process, and the same commands as separate processes for the same inputs.

- In-process: the EventsExecutor driven by ``spin_once`` dispatches timers, subscriptions,
  services and the parameter services; it refuses guard conditions and does not await
  coroutine callbacks, so :func:`needs_wait_set_executor` sends such nodes (the MAVLink bridge)
  to a SingleThreadedExecutor thread, where the guard condition and the coroutine run.
- As a process: ``imu_ingest estimator controller mavlink_bridge`` in one process answer a
  parameter set, the controller's service and the bridge's coroutine services, and exit 0 on
  SIGINT; a bad parameter of one of them exits 2.
- The direct handoff (``ros/handoff.py``): the subscriber in the process gets the same message
  object inside the publishing call, and only there; the topic is still published over DDS;
  a handoff that would re-enter its publisher is refused.
- Parity: a deterministic lock-step replay (each step's inputs, then the IMU sample, then the
  wait for that sample's estimate or command) gives the same commands, stamp by stamp, from the
  composed process (over DDS and with the direct handoff) and from three separate processes.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time

import numpy as np
import pytest
import yaml

from ros_testing import CommandProcess, NodeProcess, REPO_ROOT, RosProbe
from tethered_uav_ros.core.params import load_params_document
from tethered_uav_ros.ros import composition, process

WAIT_S = 20.0
START_TIMEOUT_S = 40.0
EXIT_TIMEOUT_S = 15.0


def cable_params_text() -> str:
    """config/cable.yaml stacked on config/base.yaml, as one params file's text."""
    return yaml.safe_dump(load_params_document(REPO_ROOT / 'config' / 'cable.yaml'))


# --- executors, in process ----------------------------------------------------------------------

@pytest.fixture
def context(ros_domain_id):
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def spin_until(spin_once, condition, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        spin_once()
        if condition():
            return True
    return False


def test_events_executor_dispatches_timers_topics_services_and_parameters(context):
    from rclpy.experimental import EventsExecutor
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from std_msgs.msg import Int32
    from std_srvs.srv import SetBool

    server = Node('composition_server', context=context)
    server.declare_parameter('gain', 1.0)
    counts = {'timer': 0, 'message': 0, 'service': 0}
    received: list[int] = []
    server.create_timer(0.01, lambda: counts.__setitem__('timer', counts['timer'] + 1))
    pub = server.create_publisher(Int32, 'composition_topic', 10)
    server.create_subscription(Int32, 'composition_topic', lambda m: received.append(m.data), 10)

    def answer(request, response):
        counts['service'] += 1
        response.success = request.data
        response.message = 'served'
        return response

    server.create_service(SetBool, 'composition_service', answer)
    assert not process.needs_wait_set_executor(server)
    events = EventsExecutor(context=context)
    events.add_node(server)

    # The clients run on their own executor in another thread, as a remote process would.
    client_node = Node('composition_client', context=context)
    client_executor = SingleThreadedExecutor(context=context)
    client_executor.add_node(client_node)
    stop = threading.Event()
    thread = threading.Thread(target=lambda: [client_executor.spin_once(timeout_sec=0.01)
                                              for _ in iter(stop.is_set, True)], daemon=True)
    thread.start()
    try:
        client = client_node.create_client(SetBool, 'composition_service')
        parameters = AsyncParameterClient(client_node, 'composition_server')

        def spin_events():
            events.spin_once(timeout_sec=0.01)

        for k in range(5):
            pub.publish(Int32(data=k))
        assert spin_until(spin_events, lambda: len(received) == 5 and counts['timer'] >= 5)
        assert received == list(range(5))
        assert spin_until(spin_events, client.service_is_ready)
        future = client.call_async(SetBool.Request(data=True))
        assert spin_until(spin_events, future.done)
        assert future.result().success and future.result().message == 'served'
        assert spin_until(spin_events, parameters.services_are_ready)
        result = parameters.set_parameters([Parameter('gain', value=2.5)])
        assert spin_until(spin_events, result.done)
        assert result.result().results[0].successful
        assert server.get_parameter('gain').value == 2.5
        listed = parameters.list_parameters()
        assert spin_until(spin_events, listed.done)
        assert 'gain' in listed.result().result.names
    finally:
        stop.set()
        thread.join(timeout=2.0)
        client_executor.shutdown()
        events.shutdown()
        server.destroy_node()
        client_node.destroy_node()


def test_guard_conditions_and_coroutines_go_to_the_wait_set_thread(context):
    """The EventsExecutor refuses a guard condition (the reason for the routing); in a
    ComposedProcess the node that has one, and a coroutine service, is served by the
    wait-set thread while another node runs on the events loop."""
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from rclpy.task import Future
    from std_srvs.srv import Trigger

    import rclpy

    probe_node = Node('composition_refused', context=context)
    probe_node.create_guard_condition(lambda: None)
    assert process.needs_wait_set_executor(probe_node)
    refusing = EventsExecutor(context=context)
    refusing.add_node(probe_node)
    with pytest.raises(RuntimeError, match='Guard conditions not supported'):
        refusing.spin_once(timeout_sec=0.01)
    refusing.shutdown()
    probe_node.destroy_node()

    # ComposedProcess builds its executors on the default context: use it for this part.
    rclpy.init()
    try:
        waiting = Node('composition_waiting')
        pending: list[Future] = []
        fired = []

        def resolve():
            fired.append(threading.current_thread().name)
            for future in pending:
                future.set_result(True)
            pending.clear()

        # Its own callback group: the waiting coroutine holds the service's group (as in the
        # MAVLink bridge).
        guard = waiting.create_guard_condition(resolve,
                                               callback_group=MutuallyExclusiveCallbackGroup())

        async def slow(_request, response):
            future = Future()
            pending.append(future)
            # Triggered from another thread, as the bridge's device thread does.
            threading.Timer(0.05, guard.trigger).start()
            await future
            response.success, response.message = True, 'after the guard condition'
            return response

        waiting.create_service(Trigger, 'composition_slow', slow)
        ticking = Node('composition_ticking')
        ticks = []
        ticking.create_timer(0.01, lambda: ticks.append(threading.current_thread().name))
        caller = Node('composition_caller')
        client = caller.create_client(Trigger, 'composition_slow')
        composed = process.ComposedProcess([waiting, ticking, caller], spin_timeout_s=0.01)
        assert composed.on_wait_set == [waiting]
        assert 'composition_waiting' in composed.describe()
        try:
            assert spin_until(composed.spin_once, client.service_is_ready)
            future = client.call_async(Trigger.Request())
            assert spin_until(composed.spin_once, future.done)
            assert future.result().message == 'after the guard condition'
            assert fired == ['wait_set_executor']
            assert ticks and set(ticks) == {threading.main_thread().name}
        finally:
            composed.shutdown()
            for node in (waiting, ticking, caller):
                node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_a_handed_off_topic_reaches_the_callback_in_the_publishing_call_and_dds_too(context):
    """``ros.handoff.link_in_process``: the subscriber in the process gets the very message
    object inside ``publish`` (before it returns) and only there (its DDS subscription is
    gone); a subscriber outside the link still gets it over DDS; a raw subscription and a
    topic without an in-process publisher are left alone."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Int32

    from tethered_uav_ros.ros import handoff

    upstream = Node('handoff_upstream', context=context)
    downstream = Node('handoff_downstream', context=context)
    outside = Node('handoff_outside', context=context)
    pub = upstream.create_publisher(Int32, 'handoff_topic', 10)
    handed: list[tuple[Int32, bool]] = []
    in_publish = threading.local()
    downstream.create_subscription(
        Int32, 'handoff_topic', lambda m: handed.append((m, getattr(in_publish, 'on', False))),
        10)
    raw: list[bytes] = []
    downstream.create_subscription(Int32, 'handoff_topic', raw.append, 10, raw=True)
    downstream.create_subscription(Int32, 'handoff_elsewhere', lambda m: None, 10)
    over_dds: list[int] = []
    outside.create_subscription(Int32, 'handoff_topic', lambda m: over_dds.append(m.data), 10)
    links = handoff.link_in_process([upstream, downstream],
                                    ['handoff_topic', 'handoff_elsewhere'])
    assert [link.describe() for link in links] == [
        '/handoff_topic: handoff_upstream -> handoff_downstream']
    # The plain subscription is gone; the raw one and the other topic's stay.
    assert sorted((s.topic_name, s.raw) for s in downstream.subscriptions) == [
        ('/handoff_elsewhere', False), ('/handoff_topic', True)]
    executor = SingleThreadedExecutor(context=context)
    for node in (upstream, downstream, outside):
        executor.add_node(node)
    try:
        assert spin_until(lambda: executor.spin_once(timeout_sec=0.01),
                          lambda: pub.get_subscription_count() >= 2)
        messages = [Int32(data=k) for k in range(3)]
        for msg in messages:
            in_publish.on = True
            pub.publish(msg)
            in_publish.on = False
        # Handed off at once, the same objects, inside publish.
        assert [(m is msg, inside) for (m, inside), msg in zip(handed, messages)] == [
            (True, True)] * 3
        assert spin_until(lambda: executor.spin_once(timeout_sec=0.01),
                          lambda: len(over_dds) == 3 and len(raw) == 3)
        assert over_dds == [0, 1, 2] and len(handed) == 3  # never twice
    finally:
        executor.shutdown()
        for node in (upstream, downstream, outside):
            node.destroy_node()


def test_a_handoff_that_would_publish_back_into_its_publisher_is_refused(context):
    """estimator -> controller (tether/state) with controller -> estimator
    (controller/compensator) handed off would re-enter the estimator's callback."""
    from rclpy.node import Node
    from std_msgs.msg import Int32

    from tethered_uav_ros.ros import handoff

    a, b = Node('handoff_a', context=context), Node('handoff_b', context=context)
    a.create_publisher(Int32, 'forward', 10)
    b.create_subscription(Int32, 'forward', lambda m: None, 10)
    b.create_publisher(Int32, 'back', 10)
    a.create_subscription(Int32, 'back', lambda m: None, 10)
    try:
        with pytest.raises(ValueError, match='publish back into'):
            handoff.link_in_process([a, b], ['forward', 'back'])
        # Nothing was changed by the refused call.
        assert len(list(a.subscriptions)) == 1 and len(list(b.subscriptions)) == 1
        assert [link.topic for link in handoff.link_in_process([a, b], ['forward'])] == [
            '/forward']
    finally:
        a.destroy_node()
        b.destroy_node()


def test_node_class_is_found_by_its_node_name():
    from tethered_uav_ros.nodes.controller import ControllerNode
    from tethered_uav_ros.nodes.imu_ingest import ImuIngestNode
    assert composition.node_class('controller') is ControllerNode
    assert composition.node_class('tethered_uav_ros.nodes.imu_ingest') is ImuIngestNode
    with pytest.raises(ValueError, match='no module'):
        composition.node_class('no_such_node')
    with pytest.raises(ValueError, match='NODE_NAME'):
        composition.node_class('conversions')


# --- the node set in one process --------------------------------------------------------------

def composed_process(nodes, env, log_dir, params_path, name='composed',
                     handoff: str = 'none') -> CommandProcess:
    command = [sys.executable, '-m', 'tethered_uav_ros.ros.composition', *nodes,
               '--handoff', handoff, '--ros-args', '--params-file', str(params_path)]
    return CommandProcess(name, command, env, log_dir, REPO_ROOT)


def test_the_fast_path_in_one_process_serves_parameters_services_and_stops_on_sigint(
        isolated_ros_env, tmp_path, processes):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
    from std_srvs.srv import SetBool

    from ros_testing import free_port
    import socket

    params = tmp_path / 'params.yaml'
    params.write_text(cable_params_text() + f"""
/**/mavlink_bridge:
  ros__parameters:
    connection_url: udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}
    service_timeout_s: 0.5
""")
    proc = composed_process(['imu_ingest', 'estimator', 'controller', 'mavlink_bridge'],
                            isolated_ros_env, tmp_path, params)
    processes.append(proc)
    probe = RosProbe('test_probe_composition', WAIT_S, 0.01, ready_s=START_TIMEOUT_S)
    try:
        probe.record_diagnostics()
        for node in ('imu_ingest', 'estimator', 'controller', 'mavlink_bridge'):
            assert probe.spin_until(lambda: f'{node}: process' in probe.diagnostics,
                                    START_TIMEOUT_S), proc.output()
        pids = {probe.diagnostics[f'{n}: process']['pid'] for n in (
            'imu_ingest', 'estimator', 'controller', 'mavlink_bridge')}
        assert pids == {str(proc.process.pid)}
        # A parameter service of a node on the events loop: a tunable value is set...
        client = probe.node.create_client(SetParameters, 'imu_ingest/set_parameters')
        request = SetParameters.Request(
            parameters=[Parameter('stale_timeout_s', value=0.75).to_parameter_msg()])
        result = probe.call(client, request)
        assert result.results[0].successful, result.results[0].reason
        # ... and an invalid one refused with its rule.
        request = SetParameters.Request(
            parameters=[Parameter('stale_timeout_s', value=-1.0).to_parameter_msg()])
        assert not probe.call(client, request).results[0].successful
        # A plain service on the events loop: refused for want of an estimate.
        engage = probe.node.create_client(SetBool, 'controller/engage')
        answer = probe.call(engage, SetBool.Request(data=True))
        assert not answer.success and 'estimate' in answer.message
        # The bridge's coroutine service on the wait-set thread: no autopilot, so it ends at
        # service_timeout_s through its timer, with the reason.
        arm = probe.node.create_client(SetBool, 'mavlink/arm')
        answer = probe.call(arm, SetBool.Request(data=True))
        assert not answer.success and 'no final ACK' in answer.message, answer.message
    finally:
        probe.close()
    assert proc.stop(signal.SIGINT, EXIT_TIMEOUT_S) == 0, proc.output()
    assert 'EventsExecutor (spin_once loop): imu_ingest, estimator, controller' in proc.output()


def test_an_invalid_parameter_of_one_composed_node_exits_2_naming_it(isolated_ros_env, tmp_path):
    params = tmp_path / 'params.yaml'
    params.write_text(cable_params_text()
                      + '\n/**/imu_ingest:\n  ros__parameters:\n    stale_timeout_s: -3.0\n')
    proc = composed_process(['imu_ingest', 'controller'], isolated_ros_env, tmp_path, params)
    assert proc.wait(START_TIMEOUT_S) == 2, proc.output()
    assert 'stale_timeout_s' in proc.output()
    unknown = composed_process(['no_such_node'], isolated_ros_env, tmp_path, params, 'bad')
    assert unknown.wait(START_TIMEOUT_S) == 2
    assert 'no_such_node' in unknown.output()


# --- parity: composed vs separate ------------------------------------------------------------

PARITY_BLOCK = """
/**/estimator:
  ros__parameters:
    use_sim_time: true
    publish_rate_hz: 50.0
    stale_timeout:
      imu_s: 2.0
      winch_s: 2.0
      gimbal_s: 2.0
      platform_s: 2.0
      platform_accel_s: 2.0
    stamp_limits:
      max_future_s: 60.0
/**/controller:
  ros__parameters:
    use_sim_time: true
    rate_hz: 50.0
    stale_hold_s: 2.0
    stale_timeout:
      estimate_s: 2.0
      platform_s: 2.0
      platform_accel_s: 2.0
    stamp_limits:
      max_future_s: 60.0
/**/imu_ingest:
  ros__parameters:
    use_sim_time: true
    stamp_limits:
      max_future_s: 60.0
"""
#: Lock-step replay: samples 20 ms apart on the stamp clock (the observers' largest sample
#: period), the controller engaged after ENGAGE_AT estimates, then STEPS commands compared.
#: The nodes run on simulated time frozen at one /clock value before the first stamp: their
#: timers (the controller's 20 Hz watchdog, which steps on the last estimate when no step ran
#: for 1.5 / rate_hz of wall time, the estimator's watchdog, diagnostics) never fire, so the
#: replay's pace (slower than real time, and varying with the machine's load) cannot add
#: steps. imu_ingest takes the stamps ahead of that clock (max_future_s).
PERIOD_MS = 20
ENGAGE_AT = 10
STEPS = 50
#: How long the feeder lets the encoder and platform samples of a step, and the previous
#: step's controller/compensator, travel before it publishes the step's IMU sample (which
#: triggers the estimate). The first compensator switches the observer from prediction only
#: to attitude corrections, so one that arrives after the next IMU sample changes every later
#: command: with 20 ms that happened in one replay of three on a machine loaded with other
#: work (load average ~15); 50 ms, after the probe itself has the compensator.
SETTLE_S = 0.05


class Replay(RosProbe):
    """Publishes the hover's inputs with a slow, known motion; waits for each step's output."""

    def __init__(self, handed_off: tuple[str, ...] = ()) -> None:
        from geometry_msgs.msg import AccelStamped, TwistStamped
        from nav_msgs.msg import Odometry
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import Imu, JointState, MagneticField

        from tethered_uav_ros.ros.qos import SENSOR
        super().__init__('test_replay', WAIT_S, 0.002, ready_s=START_TIMEOUT_S)
        #: Topics the composed process hands off directly: their subscriber in the process has
        #: no DDS subscription (ros/handoff.py), so the graph cannot show it.
        self.handed_off = handed_off
        self.pubs = {
            'imu': self.node.create_publisher(Imu, 'mavlink/imu/raw', SENSOR),
            'mag': self.node.create_publisher(MagneticField, 'mavlink/imu/mag', SENSOR),
            'winch': self.node.create_publisher(JointState, 'winch/joint_state', SENSOR),
            'gimbal': self.node.create_publisher(JointState, 'gimbal/joint_state', SENSOR),
            'platform': self.node.create_publisher(Odometry, 'platform/odom', SENSOR),
            'accel': self.node.create_publisher(AccelStamped, 'platform/accel', SENSOR)}
        self.estimates: set[int] = set()
        self.odoms: set[int] = set()
        self.commands: dict[int, tuple[float, float, float, float]] = {}
        self.compensators: set[int] = set()
        self.node.create_subscription(JointState, 'controller/compensator',
                                      lambda m: self.compensators.add(self._ns(m)), SENSOR)
        self.clock_pub = self.node.create_publisher(Clock, '/clock', 10)
        self.node.create_subscription(JointState, 'tether/state',
                                      lambda m: self.estimates.add(self._ns(m)), SENSOR)
        self.node.create_subscription(Odometry, 'vehicle/odom',
                                      lambda m: self.odoms.add(self._ns(m)), SENSOR)
        self.node.create_subscription(TwistStamped, 'cmd/body_rate_thrust', self._on_command,
                                      SENSOR)
        self.base_sec = self.node.get_clock().now().to_msg().sec
        self.clock = Clock()
        self.clock.clock.sec = self.base_sec - 1

    @staticmethod
    def _ns(msg) -> int:
        # To the millisecond of the replay's grid: the estimator and the controller rebuild
        # stamps from float seconds (~0.1 us off at 1.8e9 s), whole milliseconds survive.
        ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        return round(ns / 1e6) * 10**6

    def _on_command(self, msg) -> None:
        w = msg.twist.angular
        self.commands[self._ns(msg)] = (w.x, w.y, w.z, msg.twist.linear.z)

    def stamp(self, k: int):
        from builtin_interfaces.msg import Time
        ms = k * PERIOD_MS
        return Time(sec=self.base_sec + ms // 1000, nanosec=(ms % 1000) * 1_000_000)

    def stamp_ns(self, k: int) -> int:
        stamp = self.stamp(k)
        return stamp.sec * 10**9 + stamp.nanosec

    def graph_ready(self) -> bool:
        node = self.node
        inner = ('imu/data', 'imu/mag', 'tether/state', 'vehicle/odom', 'controller/compensator')
        # Over DDS only: a handed-off subscriber is no longer in the graph. Without this the
        # handoff's readiness held only while the graph still showed the subscriptions the
        # handoff had just destroyed (a race the replay won or lost by its start-up time).

        def subscribers(topic: str, over_dds: int) -> int:
            return over_dds - (1 if topic in self.handed_off else 0)

        return (all(p.get_subscription_count() >= 1 for p in self.pubs.values())
                # tether/state: this probe and the controller (which needs nothing else of
                # the estimate); vehicle/odom: this probe.
                and node.count_publishers('tether/state') >= 1
                and node.count_subscribers('tether/state') >= subscribers('tether/state', 2)
                and all(node.count_publishers(t) >= 1
                        and node.count_subscribers(t) >= subscribers(t, 1) for t in inner)
                and node.count_publishers('cmd/body_rate_thrust') >= 1
                # Every node's time source listens to /clock (the first /clock message makes
                # each timer fire once: that must happen before the replay starts).
                and self.clock_pub.get_subscription_count() >= 3)

    def publish_step(self, k: int) -> None:
        from sensor_msgs.msg import Imu, MagneticField

        from tethered_uav_ros.core import frames
        from tethered_uav_ros.nodes.conversions import platform_accel, platform_odometry
        from tethered_uav_ros.ros.messages import joint_state
        from test_nodes_estimator_controller import MAG_FLU, PLATFORM, Q, SPECIFIC_FORCE_FLU

        t = k * PERIOD_MS * 1e-3
        stamp = self.stamp(k)
        pubs = self.pubs
        self.clock_pub.publish(self.clock)
        pubs['platform'].publish(platform_odometry(stamp, PLATFORM, 'odom', 'platform'))
        pubs['accel'].publish(platform_accel(stamp, PLATFORM, 'platform'))
        q = Q + np.array([0.05 * math.sin(1.3 * t), 0.03 * math.sin(0.9 * t),
                          0.04 * math.sin(0.7 * t)])
        pubs['winch'].publish(joint_state(stamp, ['link_length'], [q[0]], [0.0]))
        pubs['gimbal'].publish(joint_state(stamp, ['elevation', 'azimuth'], q[1:]))
        mag = MagneticField()
        mag.header.stamp, mag.header.frame_id = stamp, 'base_link_frd'
        m = frames.vector_flu_to_frd(MAG_FLU)
        mag.magnetic_field.x, mag.magnetic_field.y, mag.magnetic_field.z = (float(v) for v in m)
        pubs['mag'].publish(mag)
        self.spin_until(lambda: False, SETTLE_S)
        force = SPECIFIC_FORCE_FLU + 0.05 * np.array([math.sin(2.0 * t), math.cos(1.7 * t), 0.0])
        gyro = 0.02 * np.array([math.sin(t), math.cos(1.1 * t), math.sin(0.5 * t)])
        imu = Imu()
        imu.header.stamp, imu.header.frame_id = stamp, 'base_link_frd'
        imu.orientation_covariance[0] = -1.0
        a, w = frames.vector_flu_to_frd(force), frames.vector_flu_to_frd(gyro)
        imu.linear_acceleration.x, imu.linear_acceleration.y, imu.linear_acceleration.z = (
            float(v) for v in a)
        imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z = (
            float(v) for v in w)
        pubs['imu'].publish(imu)

    def run(self) -> dict[int, tuple[float, float, float, float]]:
        """The replay; the commands by step index."""
        from std_srvs.srv import SetBool
        assert self.spin_until(self.graph_ready, START_TIMEOUT_S,
                               lambda: self.clock_pub.publish(self.clock)), \
            'the nodes did not come up'
        # Endpoints seen in the graph match each other within a DDS discovery round.
        self.spin_until(lambda: False, 2.0)
        for k in range(ENGAGE_AT + 1):
            self.publish_step(k)
            assert self.spin_until(lambda: self.stamp_ns(k) in self.estimates
                                   and self.stamp_ns(k) in self.odoms), f'no estimate {k}'
        # The controller has the pair of step ENGAGE_AT (its second topic may trail the
        # probe's view by a hop): engage on it.
        self.spin_until(lambda: False, 0.3)
        engage = self.node.create_client(SetBool, 'controller/engage')
        answer = self.call(engage, SetBool.Request(data=True))
        assert answer.success, answer.message
        first = ENGAGE_AT + 1
        for k in range(first, first + STEPS):
            self.publish_step(k)
            assert self.spin_until(lambda: self.stamp_ns(k) in self.commands
                                   and self.stamp_ns(k) in self.compensators), f'no command {k}'
        # One command per estimate, none added by a timer.
        assert sorted(self.commands) == [self.stamp_ns(k) for k in range(first, first + STEPS)]
        return {k: self.commands[self.stamp_ns(k)] for k in range(first, first + STEPS)}


def _replay(start, isolated_ros_env, tmp_path, processes, handed_off=()) -> dict:
    params = tmp_path / 'parity.yaml'
    params.write_text(cable_params_text() + PARITY_BLOCK)
    procs = start(params)
    processes.extend(procs)
    replay = Replay(handed_off)
    try:
        commands = replay.run()
    finally:
        replay.close()
    for proc in procs:
        assert proc.stop(signal.SIGINT, EXIT_TIMEOUT_S) == 0, proc.output()
    return commands


def test_composed_and_separate_processes_give_the_same_commands(isolated_ros_env, tmp_path,
                                                                processes):
    def separate(params):
        return [NodeProcess(node, isolated_ros_env, params.parent, ['--params-file',
                                                                    str(params)])
                for node in ('imu_ingest', 'estimator', 'controller')]

    def composed(params, handoff='none'):
        return [composed_process(['imu_ingest', 'estimator', 'controller'], isolated_ros_env,
                                 params.parent, params, handoff=handoff)]

    handed_off = ('imu/data', 'tether/state')

    def direct(params):
        return composed(params, ','.join(handed_off))

    for name in ('separate', 'composed', 'direct'):
        (tmp_path / name).mkdir()
    apart = _replay(separate, isolated_ros_env, tmp_path / 'separate', processes)
    together = _replay(composed, isolated_ros_env, tmp_path / 'composed', processes)
    handed = _replay(direct, isolated_ros_env, tmp_path / 'direct', processes, handed_off)
    assert set(apart) == set(together) == set(handed)
    values_apart = np.array([apart[k] for k in sorted(apart)])
    values_together = np.array([together[k] for k in sorted(together)])
    values_handed = np.array([handed[k] for k in sorted(handed)])
    # The commands move (the replay's motion reaches them), so equality is not trivial.
    assert np.ptp(values_apart[:, 3]) > 1e-3 and np.ptp(values_apart[:, :3]) > 1e-4
    # The same samples in the same order through the same code: the same floating-point
    # results, bit for bit, whether the nodes meet over DDS or by the direct handoff.
    np.testing.assert_array_equal(values_together, values_apart)
    np.testing.assert_array_equal(values_handed, values_apart)
