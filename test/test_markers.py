"""The 3D markers: scene geometry in closed form, the MarkerArray's form, the sim node live.

Layers: :mod:`tethered_uav_ros.viz.scene` against formulas written out here (deck plane,
link length, reference point of (4.1)), the link-force colours at their thresholds for each
link type, the rate gate on a 25 Hz stream, the conversion to ``visualization_msgs`` (frame,
namespaces and ids, action, lifetime, scale, colour alpha), and the ``sim`` node as a real
process observed by a real subscriber: every marker set carries the stamp of the truth
topics published with it, and its anchor and vehicle are exactly ``platform/odom`` and
``sim/truth/vehicle_odom`` of that stamp, so the drawn link has the true link length.
"""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker, MarkerArray

from ros_testing import NodeProcess, RosProbe, free_port
from tethered_uav_ros.core.frames import (link_direction, rot_x, rot_y, rot_z,
                                          rotation_from_quaternion_xyzw)
from tethered_uav_ros.core.params import LinkParams
from tethered_uav_ros.nodes.markers import MARKERS_QOS, NAMESPACES, scene_markers
from tethered_uav_ros.ros.qos import SENSOR
from tethered_uav_ros.viz import scene as sc

RNG_SEED = 14
# Geometry is a handful of float64 products and sums of O(1) numbers: 1e-12 m is far above
# their rounding (1e-15) and far below anything a wrong formula would give.
TOL_M = 1e-12
CABLE = LinkParams('cable', force_min_n=1.0, force_max_n=30.0)
STRUT = LinkParams('strut', force_min_n=-25.0, force_max_n=-0.5)
BAR = LinkParams('bar', force_min_n=-20.0, force_max_n=20.0)


def _random_rotation(rng) -> np.ndarray:
    return rot_z(rng.uniform(-3, 3)) @ rot_y(rng.uniform(-0.5, 0.5)) @ rot_x(
        rng.uniform(-0.5, 0.5))


def _state(rng, reference=None, thrust=14.7, force=5.0) -> sc.FlightState:
    anchor = rng.normal(size=3) * 3.0
    rotation_wc = _random_rotation(rng)
    q = (rng.uniform(0.5, 5.0), rng.uniform(0.2, 1.3), rng.uniform(-0.8, 0.8))
    vehicle = anchor + q[0] * rotation_wc @ link_direction(q[1], q[2])
    return sc.FlightState(t_s=1.0, anchor_w=anchor, rotation_wc=rotation_wc, vehicle_w=vehicle,
                          rotation_wr=_random_rotation(rng), link_force_n=force,
                          thrust_n=thrust, reference=reference), q


# --- scene geometry ------------------------------------------------------------------------

def test_scene_geometry_matches_the_closed_form():
    rng = np.random.default_rng(RNG_SEED)
    settings = sc.VizSettings()
    for _ in range(50):
        reference = {'link_length': rng.uniform(0.5, 5.0), 'elevation': rng.uniform(0.2, 1.3),
                     'azimuth': rng.uniform(-0.8, 0.8)}
        state, q = _state(rng, reference)
        scene = sc.build_scene(state, CABLE, settings)
        assert scene.link_length_m == pytest.approx(q[0], abs=TOL_M)
        normal = state.rotation_wc[:, 2]
        np.testing.assert_allclose(scene.deck_normal_w, normal, atol=TOL_M)
        # Deck: a square of the configured side, in the plane through the anchor normal to
        # z_C, centred on the anchor.
        offsets = scene.deck_corners_w - state.anchor_w
        np.testing.assert_allclose(offsets @ normal, 0.0, atol=TOL_M)
        np.testing.assert_allclose(offsets.mean(axis=0), 0.0, atol=TOL_M)
        sides = np.linalg.norm(np.diff(np.vstack([offsets, offsets[:1]]), axis=0), axis=1)
        np.testing.assert_allclose(sides, settings.deck_size_m, atol=TOL_M)
        # Body axes along the columns of R_R; thrust along z_R with f_R s.
        for k in range(3):
            np.testing.assert_allclose(
                scene.axis_tips_w[k],
                state.vehicle_w + settings.body_axis_length_m * state.rotation_wr[:, k],
                atol=TOL_M)
        np.testing.assert_allclose(
            scene.thrust_tip_w,
            state.vehicle_w + 14.7 * settings.thrust_scale_m_per_n * state.rotation_wr[:, 2],
            atol=TOL_M)
        # (4.1) written out: d = (cos delta cos phi, -sin delta, cos delta sin phi) in F_C.
        l_d, phi, delta = (reference[k] for k in ('link_length', 'elevation', 'azimuth'))
        d_c = np.array([math.cos(delta) * math.cos(phi), -math.sin(delta),
                        math.cos(delta) * math.sin(phi)])
        np.testing.assert_allclose(scene.reference_w,
                                   state.anchor_w + l_d * state.rotation_wc @ d_c, atol=TOL_M)


def test_reference_point_defaults_for_fixed_and_planar_references():
    anchor, rotation = np.array([1.0, 2.0, 3.0]), rot_z(0.4)
    # A fixed-length reference has no link_length: the current length is used; a planar one
    # has no azimuth: 0.
    point = sc.reference_position_w(anchor, rotation, {'elevation': 0.5}, 2.5)
    np.testing.assert_allclose(point, anchor + 2.5 * rotation @ link_direction(0.5, 0.0))
    assert sc.reference_position_w(anchor, rotation, {'link_force': 5.0}, 2.0) is None
    assert sc.reference_position_w(anchor, rotation, {'elevation': math.nan}, 2.0) is None


def test_missing_thrust_and_reference_draw_nothing():
    state, _ = _state(np.random.default_rng(RNG_SEED), reference=None, thrust=None)
    scene = sc.build_scene(state, CABLE)
    assert scene.thrust_tip_w is None and scene.reference_w is None


@pytest.mark.parametrize('link, cases', [
    (CABLE, [(5.0, sc.TENSION), (2.01, sc.TENSION), (1.99, sc.NEAR_MINIMUM),
             (0.5, sc.NEAR_MINIMUM), (0.05, sc.SLACK), (0.0, sc.SLACK), (-3.0, sc.SLACK),
             (30.5, sc.OVERLOAD)]),
    (STRUT, [(-5.0, sc.COMPRESSION), (-1.51, sc.COMPRESSION), (-1.49, sc.NEAR_MINIMUM),
             (-0.2, sc.NEAR_MINIMUM), (-0.05, sc.SLACK), (2.0, sc.SLACK),
             (-25.5, sc.OVERLOAD)]),
    (BAR, [(5.0, sc.TENSION), (-5.0, sc.COMPRESSION), (0.5, sc.NEAR_MINIMUM),
           (-0.99, sc.NEAR_MINIMUM), (0.0, sc.NEAR_MINIMUM), (20.5, sc.OVERLOAD),
           (-20.5, sc.OVERLOAD)]),
])
def test_link_force_status_at_the_thresholds(link, cases):
    # Default margin 1 N above force_min (cable) or below force_max (strut), slack at 0.05 N.
    for force, expected in cases:
        assert sc.classify_link_force(force, link) == expected, (link.link_type, force)
    assert sc.classify_link_force(math.nan, link) == sc.FAULT
    assert sc.classify_link_force(5.0, link, fault='SingularityError') == sc.FAULT


def test_status_colours_say_the_status():
    c = sc.STATUS_COLOURS
    green, amber, blue, red = c[sc.TENSION], c[sc.NEAR_MINIMUM], c[sc.COMPRESSION], c[sc.SLACK]
    assert green[1] > max(green[0], green[2])
    assert amber[0] > amber[1] > amber[2]
    assert blue[2] > max(blue[0], blue[1])
    assert red[0] > max(red[1], red[2]) and c[sc.FAULT] == red == c[sc.OVERLOAD]


def test_rate_gate_forwards_a_25_hz_stream_at_exactly_10_hz_without_bursts():
    gate = sc.RateGate(10.0)
    stamps = [1000.0 + 0.04 * k for k in range(2501)]  # 100 s at 25 Hz
    forwarded = [t for t in stamps if gate.due(t)]
    # One per 0.1 s slot over 100 s (the first at the first stamp): 1000 or 1001 sets.
    assert len(forwarded) in (1000, 1001)
    gaps = np.diff(forwarded)
    assert gaps.min() > 0.079 and gaps.max() < 0.121
    # After a pause the grid restarts at the next stamp: no burst of catch-up sets.
    assert gate.due(2000.0) and not gate.due(2000.04) and not gate.due(2000.08)
    assert not sc.RateGate(0.0).due(0.0)


def test_flight_state_rejects_bad_geometry():
    with pytest.raises(ValueError, match='anchor_w'):
        sc.FlightState(t_s=0.0, anchor_w=[0.0, math.nan, 0.0], rotation_wc=np.eye(3),
                       vehicle_w=np.zeros(3), rotation_wr=np.eye(3), link_force_n=1.0)
    with pytest.raises(ValueError, match='rotation_wr'):
        sc.FlightState(t_s=0.0, anchor_w=np.zeros(3), rotation_wc=np.eye(3),
                       vehicle_w=np.zeros(3), rotation_wr=np.eye(2), link_force_n=1.0)


# --- MarkerArray form ---------------------------------------------------------------------

def _check_well_formed(array: MarkerArray, frame_id: str, stamp: Time) -> dict[str, Marker]:
    """Assert what rviz and Foxglove need; returns the markers by ``ns`` (``ns/id``)."""
    seen = {}
    for m in array.markers:
        assert m.header.frame_id == frame_id and m.header.stamp == stamp
        assert (m.ns, m.id) not in seen, (m.ns, m.id)
        seen[(m.ns, m.id)] = m
        assert m.ns in NAMESPACES
        if m.action == Marker.DELETE:
            continue
        assert m.action == Marker.ADD
        lifetime = m.lifetime.sec + 1e-9 * m.lifetime.nanosec
        assert 0.0 < lifetime < 10.0
        assert 0.0 < m.color.a <= 1.0
        q = m.pose.orientation
        assert math.isclose(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2, 1.0, abs_tol=1e-9)
        if m.type in (Marker.LINE_STRIP, Marker.ARROW):
            # Lines use scale.x (width); arrows with points: shaft, head diameter, head length.
            assert len(m.points) == 2 and m.scale.x > 0.0
            if m.type == Marker.ARROW:
                assert m.scale.y > 0.0 and m.scale.z > 0.0
        elif m.type == Marker.TEXT_VIEW_FACING:
            assert m.scale.z > 0.0 and m.text
        else:
            assert min(m.scale.x, m.scale.y, m.scale.z) > 0.0
    return {(ns if ns != 'body_axes' else f'{ns}/{i}'): m for (ns, i), m in seen.items()}


def _xyz(point) -> np.ndarray:
    return np.array([point.x, point.y, point.z])


def test_marker_array_is_well_formed_and_holds_the_scene():
    rng = np.random.default_rng(RNG_SEED)
    state, q = _state(rng, {'elevation': 0.7, 'azimuth': 0.1, 'link_length': 2.0}, force=0.8)
    scene = sc.build_scene(state, CABLE)
    stamp = Time(sec=12, nanosec=5)
    markers = _check_well_formed(scene_markers(scene, stamp, 'world', 1.0, who='truth'),
                                 'world', stamp)
    assert set(markers) == {'deck', 'anchor', 'link', 'vehicle', 'body_axes/0', 'body_axes/1',
                            'body_axes/2', 'thrust', 'reference', 'link_force'}
    link = markers['link']
    np.testing.assert_array_equal(_xyz(link.points[0]), state.anchor_w)
    np.testing.assert_array_equal(_xyz(link.points[1]), state.vehicle_w)
    # f_L 0.8 N on a cable with force_min 1 N: amber, and the text says so.
    colour = link.color
    assert (colour.r, colour.g, colour.b) == pytest.approx(sc.STATUS_COLOURS[sc.NEAR_MINIMUM][:3])
    assert markers['link_force'].text == 'truth f_L = 0.80 N (near the minimum)'
    # The deck's top face holds the anchor: its centre is half a thickness below along z_C.
    deck = markers['deck']
    rotation = rotation_from_quaternion_xyzw(np.array([
        deck.pose.orientation.x, deck.pose.orientation.y, deck.pose.orientation.z,
        deck.pose.orientation.w]))
    np.testing.assert_allclose(rotation, state.rotation_wc, atol=1e-12)
    top = _xyz(deck.pose.position) + 0.5 * deck.scale.z * rotation[:, 2]
    np.testing.assert_allclose(top, state.anchor_w, atol=TOL_M)
    np.testing.assert_allclose(_xyz(markers['reference'].pose.position), scene.reference_w,
                               atol=TOL_M)
    # Without a thrust or a reference those markers are deleted, not left stale.
    bare = sc.build_scene(sc.FlightState(
        t_s=1.0, anchor_w=state.anchor_w, rotation_wc=state.rotation_wc,
        vehicle_w=state.vehicle_w, rotation_wr=state.rotation_wr, link_force_n=5.0), CABLE)
    markers = _check_well_formed(scene_markers(bare, stamp, 'world', 1.0), 'world', stamp)
    assert markers['thrust'].action == Marker.DELETE
    assert markers['reference'].action == Marker.DELETE


# --- the sim node, live --------------------------------------------------------------------

START_TIMEOUT_S = 40.0
SIM_PARAMS = """/**:
  ros__parameters:
    vehicle:
      mass: 1.5
      inertia_diag: [0.029, 0.029, 0.055]
      thrust_max: 35.0
    link:
      force_min: 1.0
sim:
  ros__parameters:
    px4:
      listen_port: {listen}
      remote_port: {remote}
    winch:
      port: 0
    gimbal:
      port: 0
    publish_rate_hz: 25.0
    markers:
      rate_hz: 10.0
    platform:
      kind: ship
      heave_amplitude: 0.2
      heave_frequency: 0.8
      roll_amplitude: 0.1
      roll_frequency: 0.9
      pitch_amplitude: 0.05
      pitch_frequency: 0.5
      forward_speed: 1.0
      yaw_rate: 0.05
    initial:
      link_length: 2.5
      elevation: 0.9
      azimuth: 0.2
"""


class MarkerProbe(RosProbe):
    """Subscribes to the markers and the truth topics, keyed by their header stamps."""

    def __init__(self) -> None:
        super().__init__('test_probe_markers', START_TIMEOUT_S, 0.01)
        self.markers: dict[tuple, MarkerArray] = {}
        self.platform: dict[tuple, Odometry] = {}
        self.vehicle: dict[tuple, Odometry] = {}
        self.tether: dict[tuple, JointState] = {}
        self.node.create_subscription(MarkerArray, 'sim/truth/markers', self._keep(self.markers),
                                      MARKERS_QOS)
        for topic, kind, store in (('platform/odom', Odometry, self.platform),
                                   ('sim/truth/vehicle_odom', Odometry, self.vehicle),
                                   ('sim/truth/tether_state', JointState, self.tether)):
            self.node.create_subscription(kind, topic, self._keep(store), SENSOR)
        self.reference_pub = self.node.create_publisher(JointState, 'controller/reference',
                                                        SENSOR)

    @staticmethod
    def _keep(store):
        def on_message(msg) -> None:
            stamp = (msg.markers[0].header.stamp if isinstance(msg, MarkerArray)
                     else msg.header.stamp)
            store[(stamp.sec, stamp.nanosec)] = msg
        return on_message

    def matched(self) -> list[tuple]:
        """Stamps seen on the markers and on all three truth topics."""
        return sorted(set(self.markers) & set(self.platform) & set(self.vehicle)
                      & set(self.tether))


@pytest.fixture
def marker_probe(isolated_ros_env):
    p = MarkerProbe()
    yield p
    p.close()


def test_sim_markers_show_the_truth_geometry_of_the_same_instant(
        isolated_ros_env, tmp_path, marker_probe, processes):
    # Free ports: the node binds them on 127.0.0.1, beside any other flight on the machine.
    params = SIM_PARAMS.format(listen=free_port(socket.SOCK_DGRAM),
                               remote=free_port(socket.SOCK_DGRAM))
    processes.append(NodeProcess('sim', isolated_ros_env, tmp_path, params_text=params))
    sim = processes[0]
    probe = marker_probe
    assert probe.spin_until(lambda: len(probe.matched()) >= 5), sim.output()

    for key in probe.matched():
        stamp = probe.markers[key].markers[0].header.stamp
        markers = _check_well_formed(probe.markers[key], 'world', stamp)
        platform, vehicle = probe.platform[key].pose.pose, probe.vehicle[key].pose.pose
        anchor_w, vehicle_w = _xyz(platform.position), _xyz(vehicle.position)
        link = markers['link']
        # The same float64 values travel in both messages: equal, not just close.
        np.testing.assert_array_equal(_xyz(link.points[0]), anchor_w)
        np.testing.assert_array_equal(_xyz(link.points[1]), vehicle_w)
        tether = probe.tether[key]
        length = tether.position[list(tether.name).index('link_length')]
        # |p_R - O_C| of the drawn link against the simulator's link length l (here the
        # compliant model's |p_R - p_C|): equal within 1e-6 m (they differ by rounding only).
        assert np.linalg.norm(vehicle_w - anchor_w) == pytest.approx(length, abs=1e-6)
        assert markers['deck'].pose.orientation == platform.orientation
        assert markers['vehicle'].pose.orientation == vehicle.orientation
        assert markers['vehicle'].pose.position == vehicle.position
        # Held before arming, the true link force is 0: a slack cable, drawn red.
        force = tether.effort[list(tether.name).index('link_length')]
        assert force == pytest.approx(0.0, abs=1e-9)
        assert markers['link_force'].text == 'truth f_L = 0.00 N (slack)'
        assert (link.color.r, link.color.g, link.color.b) == pytest.approx(
            sc.STATUS_COLOURS[sc.SLACK][:3])
        assert markers['reference'].action == Marker.DELETE
    stamps = [k[0] + 1e-9 * k[1] for k in sorted(probe.markers)]
    # 10 Hz on a 25 Hz stream: every gap is 2 or 3 ticks (80 or 120 ms), none shorter.
    assert min(np.diff(stamps)) > 0.07

    # A reference on controller/reference puts the reference point where (4.1) says, on the
    # platform of the same instant.
    reference = JointState(name=['link_length', 'elevation', 'azimuth', 'link_force', 'yaw'],
                           position=[2.2, 0.8, -0.1, 5.0, 0.0])
    before = set(probe.markers)

    def drawn(key) -> bool:
        return any(m.ns == 'reference' and m.action == Marker.ADD
                   for m in probe.markers[key].markers)

    def with_reference() -> bool:
        probe.reference_pub.publish(reference)
        return any(drawn(k) for k in set(probe.matched()) - before)

    assert probe.spin_until(with_reference), sim.output()
    key = next(k for k in sorted(set(probe.matched()) - before) if drawn(k))
    markers = _check_well_formed(probe.markers[key], 'world',
                                 probe.markers[key].markers[0].header.stamp)
    pose = probe.platform[key].pose.pose
    rotation = rotation_from_quaternion_xyzw(np.array([
        pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w]))
    expected = _xyz(pose.position) + 2.2 * rotation @ link_direction(0.8, -0.1)
    # The quaternion of platform/odom round-trips R_C to ~1e-16: 1e-9 m on a 2.2 m lever.
    np.testing.assert_allclose(_xyz(markers['reference'].pose.position), expected, atol=1e-9)
    assert sim.stop() == 0, sim.output()


def test_publisher_gates_the_rate_and_skips_undrawable_states_without_raising(
        isolated_ros_env):
    import rclpy
    from rclpy.node import Node

    from tethered_uav_ros.nodes.markers import MarkerPublisher

    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node('test_marker_publisher', context=context)
    try:
        publisher = MarkerPublisher(node, 'test/markers', CABLE, 'truth')
        state, _ = _state(np.random.default_rng(RNG_SEED))

        def broken(_markers):
            # What a plant that stopped on a fault gives: non-finite positions.
            return sc.FlightState(t_s=0.0, anchor_w=[math.nan] * 3, rotation_wc=np.eye(3),
                                  vehicle_w=np.zeros(3), rotation_wr=np.eye(3),
                                  link_force_n=1.0)

        assert publisher.offer(Time(sec=100), 'world', broken) is False
        assert publisher.skipped == 1 and publisher.published == 0
        # The next slot is 0.1 s later (10 Hz): a stamp 0.05 s on is not due, 0.1 s on is.
        assert publisher.offer(Time(sec=100, nanosec=50_000_000), 'world',
                               lambda _m: state) is False
        assert publisher.offer(Time(sec=100, nanosec=100_000_000), 'world',
                               lambda _m: state) is True
        assert publisher.published == 1
        # No controller running: no reference, no compensator thrust.
        assert publisher.reference is None and publisher.thrust_n is None
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_marker_parameters_come_from_the_specs_and_are_tuned_live(isolated_ros_env):
    """``markers.*`` are the fields of ``MarkerSettings`` (what ``--help`` lists), tunable:
    a valid change is used from the next set on, an invalid one is refused by its rule and
    the value in force stays; a node started with the markers off gets its topic later."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from tethered_uav_ros.nodes.markers import MARKER_PARAMETERS, MarkerPublisher

    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node('test_marker_parameters', context=context)
    off = Node('test_marker_parameters_off', context=context,
               parameter_overrides=[Parameter('markers.rate_hz', value=0.0)])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    received: list[MarkerArray] = []
    node.create_subscription(MarkerArray, 'test/markers', received.append, MARKERS_QOS)
    try:
        publisher = MarkerPublisher(node, 'test/markers', CABLE, 'truth')
        names = {entry.name for entry in MARKER_PARAMETERS}
        assert set(node._parameters) - {'use_sim_time', 'start_type_description_service'} \
            == names
        for name in names:
            descriptor = node.describe_parameter(name)
            assert not descriptor.read_only and 'tunable at run time' in descriptor.description
        # f_L 2.5 N on a cable with force_min 1 N: green at the 1 N margin, amber at 2 N.
        state, _ = _state(np.random.default_rng(RNG_SEED), force=2.5)

        def publish(stamp: float) -> dict[str, Marker] | None:
            count = len(received)
            if not publisher.offer(stamp, 'world', lambda _m: state):
                return None
            # The set travels through DDS to this node's own subscription.
            for _ in range(200):
                executor.spin_once(timeout_sec=0.05)
                if len(received) > count:
                    break
            assert len(received) > count, 'the published set did not arrive'
            return _check_well_formed(received[-1], 'world', Time(sec=int(stamp), nanosec=int(
                round((stamp - int(stamp)) * 1e9))))

        def colour(markers) -> tuple:
            link = markers['link'].color
            return pytest.approx((link.r, link.g, link.b)), link

        markers = publish(100.0)
        assert colour(markers)[0] == sc.STATUS_COLOURS[sc.TENSION][:3]
        assert markers['deck'].scale.x == pytest.approx(1.5)
        results = node.set_parameters([Parameter('markers.near_minimum_margin_n', value=2.0),
                                       Parameter('markers.deck_size_m', value=3.0)])
        assert all(r.successful for r in results), results
        markers = publish(100.1)
        assert colour(markers)[0] == sc.STATUS_COLOURS[sc.NEAR_MINIMUM][:3]
        assert markers['deck'].scale.x == pytest.approx(3.0)
        # 2 Hz: sets 0.5 s apart, a lifetime of 3 periods (1.5 s).
        assert node.set_parameters([Parameter('markers.rate_hz', value=2.0)])[0].successful
        markers = publish(101.0)
        assert markers['link'].lifetime.sec == 1 and markers['link'].lifetime.nanosec == 5e8
        assert publish(101.25) is None
        assert publish(101.5) is not None
        # Refused by the spec (0 is inside the descriptor's range [0, 1000], not > 0) and by
        # rclpy's range: the reason names the rule, the value in force stays.
        refused = node.set_parameters([Parameter('markers.slack_threshold_n', value=0.0)])[0]
        assert not refused.successful
        assert refused.reason.startswith('markers.slack_threshold_n=0.0: ')
        assert 'must be > 0.0' in refused.reason
        assert not node.set_parameters([Parameter('markers.rate_hz', value=60.0)])[0].successful
        assert publisher.settings.slack_threshold_n == 0.05 and publisher.rate_hz == 2.0
        assert node.get_parameter('markers.slack_threshold_n').value == 0.05
        # 0 turns the topic off.
        assert node.set_parameters([Parameter('markers.rate_hz', value=0.0)])[0].successful
        assert publish(110.0) is None and publish(120.0) is None

        # Started off: no topic; a rate above 0 creates it.
        late = MarkerPublisher(off, 'test/markers', CABLE, 'truth')
        assert off.count_publishers('test/markers') == 1  # only `node`'s
        assert late.offer(100.0, 'world', lambda _m: state) is False
        assert off.set_parameters([Parameter('markers.rate_hz', value=5.0)])[0].successful
        assert late.offer(100.0, 'world', lambda _m: state) is True
        assert late.published == 1
    finally:
        executor.shutdown()
        off.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_viz_settings_are_validated_by_their_specs():
    with pytest.raises(ValueError, match=r'deck_size_m=0\.01: must lie in \[0\.05, 100\.0\]'):
        sc.VizSettings(deck_size_m=0.01)
    with pytest.raises(ValueError, match=r'rate_hz=nan: must be a finite number'):
        sc.MarkerSettings(rate_hz=math.nan)
    # The markers' settings are the replay's settings plus a rate.
    assert isinstance(sc.MarkerSettings(), sc.VizSettings)
