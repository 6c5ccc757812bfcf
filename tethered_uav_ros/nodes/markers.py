"""3D markers of the truth (``sim``) and of the estimate (``estimator``) for rviz and Foxglove.

A thin adapter: :class:`MarkerPublisher` gives a node a ``visualization_msgs/MarkerArray``
topic at ``markers.rate_hz``, built from a :class:`~tethered_uav_ros.viz.scene.FlightState`
by :func:`~tethered_uav_ros.viz.scene.build_scene` and converted here by
:func:`scene_markers`. The node offers a state at its own publish point
(:meth:`MarkerPublisher.offer`, with a function that builds it, called only when a marker set
is due), so the markers carry the stamp and frame of the data they show and no TF tree is
needed. The publisher subscribes to ``controller/reference`` for the reference point; a node
that receives ``controller/compensator`` anyway (the estimator) hands it the thrust
(:meth:`MarkerPublisher.note_thrust`), so the topic costs no second callback per command.

Every marker set is complete (fixed ``ns``/``id``, action ADD, which replaces the previous
marker of that ``ns``/``id``), in the data's world frame, with a lifetime of
``max(1 s, 3 periods)`` so that the markers of a stopped node vanish;
``docs/visualization.md`` lists each marker.

Shared message code of the ``sim`` and ``estimator`` nodes (no node of its own); its ROS-free
core is :mod:`tethered_uav_ros.viz.scene`. Parameters: the fields of
:class:`~tethered_uav_ros.viz.scene.MarkerSettings` under ``markers.`` (each with its spec,
all tunable at run time), listed by :data:`MARKER_PARAMETERS`.
"""

from __future__ import annotations

import math
import time
from typing import Callable, Mapping

import numpy as np
from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import Point
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from tethered_uav_ros.core.frames import quaternion_xyzw_from_rotation
from tethered_uav_ros.core.params import LinkParams
from tethered_uav_ros.ros.messages import seconds_to_stamp, stamp_to_seconds
from tethered_uav_ros.ros.parameters import config_entries, declare_config
from tethered_uav_ros.ros.qos import SENSOR
from tethered_uav_ros.viz.scene import (ANCHOR_COLOUR, AXIS_COLOURS, DECK_COLOUR,
                                        REFERENCE_COLOUR, THRUST_COLOUR, VEHICLE_COLOURS,
                                        FlightState, MarkerSettings, RateGate, Scene,
                                        VizSettings, build_scene)

#: Reliable (rviz subscribes reliably by default and would not match a best-effort
#: publisher), volatile, a few sets deep.
MARKERS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
#: Outputs of ``controller/reference`` that place the reference point.
REFERENCE_NAMES = ('link_length', 'elevation', 'azimuth')
#: A reference or thrust older than this (receive time) is not drawn [s]: the controller
#: publishes at 30-50 Hz while engaged and stops when disengaged.
INPUT_TIMEOUT_S = 1.0
#: Shortest marker lifetime [s].
MIN_LIFETIME_S = 1.0
#: Marker namespaces, in the order of ``docs/visualization.md``.
NAMESPACES = ('deck', 'anchor', 'link', 'vehicle', 'body_axes', 'thrust', 'reference',
              'link_force')
_LINE_WIDTH_M = 0.02
_ANCHOR_DIAMETER_M = 0.08
_REFERENCE_DIAMETER_M = 0.1
_DISC_THICKNESS_M = 0.03
_TEXT_HEIGHT_M = 0.12


def _colour(rgba: tuple[float, float, float, float]) -> ColorRGBA:
    r, g, b, a = (float(v) for v in rgba)
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _set_colour(target: ColorRGBA, rgba: tuple[float, float, float, float]) -> None:
    target.r, target.g, target.b, target.a = (float(v) for v in rgba)


def _duration(seconds: float) -> Duration:
    sec = int(math.floor(seconds))
    return Duration(sec=sec, nanosec=int(round((seconds - sec) * 1e9)))


def _set_point(target: Point, values: np.ndarray) -> None:
    target.x, target.y, target.z = (float(v) for v in values)


def _set_pose(marker: Marker, position: np.ndarray, rotation: np.ndarray | None) -> None:
    _set_point(marker.pose.position, position)
    orientation = marker.pose.orientation
    if rotation is None:
        orientation.x = orientation.y = orientation.z = 0.0
        orientation.w = 1.0
        return
    orientation.x, orientation.y, orientation.z, orientation.w = (
        float(v) for v in quaternion_xyzw_from_rotation(rotation))


class MarkerSet:
    """The markers of one topic, built once and updated in place for every scene.

    A ``Marker`` costs about 0.3 ms to construct in rclpy (nested messages), ten of them more
    than the rest of a set; the set is filled by assignment instead. ``who`` (``truth``,
    ``estimate``) starts the text, shifts it so both texts read when both topics are shown,
    and picks the rotor disc's colour.
    """

    def __init__(self, lifetime_s: float, settings: VizSettings = VizSettings(),
                 who: str = '') -> None:
        self.settings, self.who = settings, who
        self.array = MarkerArray()
        self._by_ns: dict[str, Marker] = {}
        lifetime = _duration(lifetime_s)
        for ns, kind, index in (('deck', Marker.CUBE, 0), ('anchor', Marker.SPHERE, 0),
                                ('link', Marker.LINE_STRIP, 0),
                                ('vehicle', Marker.CYLINDER, 0),
                                *(('body_axes', Marker.ARROW, k) for k in range(3)),
                                ('thrust', Marker.ARROW, 0), ('reference', Marker.SPHERE, 0),
                                ('link_force', Marker.TEXT_VIEW_FACING, 0)):
            m = Marker(ns=ns, id=index, type=kind, action=Marker.ADD, lifetime=lifetime)
            m.pose.orientation.w = 1.0
            self.array.markers.append(m)
            self._by_ns[ns if ns != 'body_axes' else f'body_axes/{index}'] = m
        get = self._by_ns
        get['deck'].scale.x = get['deck'].scale.y = settings.deck_size_m
        get['deck'].scale.z = settings.deck_thickness_m
        get['deck'].color = _colour(DECK_COLOUR)
        get['anchor'].scale.x = get['anchor'].scale.y = get['anchor'].scale.z = (
            _ANCHOR_DIAMETER_M)
        get['anchor'].color = _colour(ANCHOR_COLOUR)
        get['link'].scale.x = _LINE_WIDTH_M
        get['vehicle'].scale.x = get['vehicle'].scale.y = settings.vehicle_diameter_m
        get['vehicle'].scale.z = _DISC_THICKNESS_M
        get['vehicle'].color = _colour(VEHICLE_COLOURS.get(who, VEHICLE_COLOURS['truth']))
        for k, rgba in enumerate(AXIS_COLOURS):
            axis = get[f'body_axes/{k}']
            axis.scale.x, axis.scale.y, axis.scale.z = 0.015, 0.03, 0.05
            axis.color = _colour(rgba)
        get['thrust'].scale.x, get['thrust'].scale.y, get['thrust'].scale.z = 0.025, 0.05, 0.07
        get['thrust'].color = _colour(THRUST_COLOUR)
        reference = get['reference']
        reference.scale.x = reference.scale.y = reference.scale.z = _REFERENCE_DIAMETER_M
        reference.color = _colour(REFERENCE_COLOUR)
        get['link_force'].scale.z = _TEXT_HEIGHT_M
        for name in ('link', 'body_axes/0', 'body_axes/1', 'body_axes/2', 'thrust'):
            get[name].points = [Point(), Point()]

    def fill(self, scene: Scene, stamp: Time, frame_id: str) -> MarkerArray:
        """The set showing ``scene`` (the same :class:`MarkerArray` object every time)."""
        get = self._by_ns
        for m in self.array.markers:
            m.header.stamp, m.header.frame_id = stamp, frame_id
        # The top face holds the anchor: the box's centre is half a thickness below, along z_C.
        _set_pose(get['deck'], scene.anchor_w
                  - 0.5 * self.settings.deck_thickness_m * scene.deck_normal_w,
                  scene.rotation_wc)
        _set_pose(get['anchor'], scene.anchor_w, None)
        link = get['link']
        _set_point(link.points[0], scene.anchor_w)
        _set_point(link.points[1], scene.vehicle_w)
        _set_colour(link.color, scene.colour)
        _set_pose(get['vehicle'], scene.vehicle_w, scene.rotation_wr)
        for k, tip in enumerate(scene.axis_tips_w):
            axis = get[f'body_axes/{k}']
            _set_point(axis.points[0], scene.vehicle_w)
            _set_point(axis.points[1], tip)
        thrust = get['thrust']
        thrust.action = Marker.DELETE if scene.thrust_tip_w is None else Marker.ADD
        if scene.thrust_tip_w is not None:
            _set_point(thrust.points[0], scene.vehicle_w)
            _set_point(thrust.points[1], scene.thrust_tip_w)
        reference = get['reference']
        reference.action = Marker.DELETE if scene.reference_w is None else Marker.ADD
        if scene.reference_w is not None:
            _set_pose(reference, scene.reference_w, None)
        text = get['link_force']
        lift = 0.25 if self.who != 'estimate' else 0.1
        _set_pose(text, 0.5 * (scene.anchor_w + scene.vehicle_w) + np.array([0.0, 0.0, lift]),
                  None)
        _set_colour(text.color, scene.colour)
        text.text = f'{self.who} {scene.label}'.strip()
        return self.array


def scene_markers(scene: Scene, stamp: Time, frame_id: str, lifetime_s: float,
                  settings: VizSettings = VizSettings(), who: str = '') -> MarkerArray:
    """A new :class:`MarkerArray` of ``scene`` (``docs/visualization.md`` lists the markers)."""
    return MarkerSet(lifetime_s, settings, who).fill(scene, stamp, frame_id)


def reference_from_msg(msg: JointState) -> dict[str, float]:
    """The finite positions of :data:`REFERENCE_NAMES` in ``controller/reference``."""
    if len(msg.position) != len(msg.name):
        return {}
    return {name: float(value) for name, value in zip(msg.name, msg.position)
            if name in REFERENCE_NAMES and math.isfinite(value)}


#: Prefix of the marker parameters (``markers.rate_hz``, ``markers.deck_size_m``, ...).
PARAMETER_PREFIX = 'markers.'
#: The marker parameters as ``--help`` lists them; a node that has a marker topic adds them
#: to its own list (``run_node(..., parameters=...)``).
MARKER_PARAMETERS = config_entries(MarkerSettings, PARAMETER_PREFIX)


def lifetime_s(rate_hz: float) -> float:
    """Marker lifetime [s] at ``rate_hz``: three periods, at least :data:`MIN_LIFETIME_S`."""
    return max(MIN_LIFETIME_S, 3.0 / rate_hz) if rate_hz > 0.0 else MIN_LIFETIME_S


class MarkerPublisher:
    """A node's marker topic (module docstring); declares the ``markers.*`` parameters.

    The parameters are the fields of :class:`~tethered_uav_ros.viz.scene.MarkerSettings`,
    declared with :func:`~tethered_uav_ros.ros.parameters.declare_config` under ``markers.``
    and tunable at run time (``ros2 param set <node> markers.rate_hz 5.0``): a change rebuilds
    the marker set (sizes, lifetime) and the rate gate, and a first rate above 0 creates the
    topic. The publisher needs nothing else from its node, so a node with a config dataclass
    of its own and a node that declares its parameters one by one use it alike: one line to
    create it (the node's ``--help`` list adds :data:`MARKER_PARAMETERS`), one
    :meth:`offer` at the node's publish point. Everything runs on the node's executor thread
    (``offer`` from the node's publish callback, the change from the parameter service).

    Args:
        node: the owning node (parameters, publisher, subscriptions).
        topic: the marker topic (``sim/truth/markers``, ``tether/markers``).
        link: the link parameters (colour thresholds).
        who: ``truth`` or ``estimate`` (text prefix, vehicle colour).
    """

    def __init__(self, node: Node, topic: str, link: LinkParams, who: str,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.link = link
        self.who = who
        self.topic = topic
        self.published = 0
        self.skipped = 0
        self._node = node
        self._clock = clock
        self._reference: Mapping[str, float] = {}
        self._reference_at = -math.inf
        self._thrust_n: float | None = None
        self._thrust_at = -math.inf
        self._pub = None
        self._apply(declare_config(node, MarkerSettings, prefix=PARAMETER_PREFIX,
                                   apply=self._apply))

    def _apply(self, settings: MarkerSettings) -> None:
        """Use ``settings`` from the next set on (at start and after a valid change)."""
        self.settings = settings
        self.rate_hz = settings.rate_hz
        self.lifetime_s = lifetime_s(settings.rate_hz)
        self._gate = RateGate(settings.rate_hz)
        self._set = MarkerSet(self.lifetime_s, settings, self.who)
        if settings.rate_hz > 0.0 and self._pub is None:
            node = self._node
            self._pub = node.create_publisher(MarkerArray, self.topic, MARKERS_QOS)
            node.create_subscription(JointState, 'controller/reference', self._on_reference,
                                     SENSOR)

    def _on_reference(self, msg: JointState) -> None:
        reference = reference_from_msg(msg)
        if 'elevation' in reference:
            self._reference = reference
            self._reference_at = self._clock()

    def note_thrust(self, thrust_n: float) -> None:
        """The newest ``controller/compensator`` thrust [N], from the owning node's callback."""
        if math.isfinite(thrust_n):
            self._thrust_n, self._thrust_at = float(thrust_n), self._clock()

    @property
    def reference(self) -> Mapping[str, float] | None:
        """The newest reference outputs, or None when none arrived within the timeout."""
        if self._clock() - self._reference_at > INPUT_TIMEOUT_S:
            return None
        return self._reference

    @property
    def thrust_n(self) -> float | None:
        """The newest noted thrust [N] (:meth:`note_thrust`), or None (none or too old)."""
        if self._clock() - self._thrust_at > INPUT_TIMEOUT_S:
            return None
        return self._thrust_n

    def offer(self, stamp: Time | float, frame_id: str,
              make_state: Callable[['MarkerPublisher'], FlightState]) -> bool:
        """Publish the markers of ``make_state(self)`` if a set is due at ``stamp``.

        ``stamp`` is the stamp of the data (a ``builtin_interfaces/Time`` or float seconds,
        as the node holds it). ``make_state`` receives this publisher (for :attr:`reference`
        and :attr:`thrust_n`) and is called only when due. Returns whether a set was
        published; a state that cannot be drawn (``ValueError``: non-finite positions or
        stamp) is counted in :attr:`skipped` and logged (throttled), never raised.
        """
        if self._pub is None:
            return False
        try:
            if isinstance(stamp, Time):
                t_s = stamp_to_seconds(stamp)
            else:
                t_s, stamp = float(stamp), seconds_to_stamp(float(stamp))
            if not self._gate.due(t_s):
                return False
            scene = build_scene(make_state(self), self.link, self.settings)
        except ValueError as exc:
            # Non-finite geometry (a plant that stopped on a fault): nothing to draw, and the
            # node's own publish step must go on.
            self.skipped += 1
            self._node.get_logger().warn(f'{self.topic}: marker set skipped: {exc}',
                                         throttle_duration_sec=5.0)
            return False
        self._pub.publish(self._set.fill(scene, stamp, frame_id))
        self.published += 1
        return True
