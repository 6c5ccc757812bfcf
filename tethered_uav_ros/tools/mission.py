"""Fly one mission against a running stack: engage, offboard, arm, setpoint, trajectory, stop.

usage: ``python -m tethered_uav_ros.tools.mission [--config NAME|FILE] [--duration S]
[--ns NAME] [--stack-timeout S]``

An rclpy client of the stack started by ``scripts/launch_stack.sh`` (same namespace, default
``tether``; same ``ROS_DOMAIN_ID``, default 42, and LOCALHOST discovery unless set). It streams
no command itself; the controller does. The sequence:

1. wait until ``tether/state``, ``mavlink/imu/raw`` and ``mavlink/armed`` have published and
   the services ``controller/engage``, ``mavlink/set_offboard``, ``mavlink/arm`` exist
   (``stack_timeout_s``);
2. ``controller/engage(true)``: the controller initialises from the current estimate and
   streams ``cmd/body_rate_thrust``; wait ``engage_settle_s`` (> 1 s: PX4 only accepts
   OFFBOARD after the setpoint stream has run for a while, docs/mavlink.md) and check that
   commands arrive;
3. ``mavlink/set_offboard``, then ``mavlink/arm`` (each at most ``attempts`` times);
4. publish ``reference/setpoint`` (the controller plans a smooth transition) and hold it for
   ``setpoint_hold_s``;
5. publish ``reference/trajectory`` until ``duration_s`` after arming: waypoints every
   ``waypoint_dt_s`` of a smooth tension profile (raised cosine of period ``period_s`` and
   amplitude ``tension_amplitude_n`` on ``link_force``) and a figure-eight of the elevation
   (twice the frequency) and azimuth around the setpoint. Elevation and azimuth are angles
   in the platform frame ``F_C``, so the motion is relative to the moving platform;
6. the safe ending (also after a failure, on Ctrl-C / SIGTERM, after a node died): never a
   motor cut in the air. Armed, the vehicle goes to a hold: at the end of the mission the
   controller holds the setpoint (or flies the ``landing_setpoint``, a controlled descent,
   and waits ``landing_timeout_s`` for the landed condition); after a failure or an
   interrupt the setpoint becomes where the reference is now, so the controller holds there;
   a dead controller leaves the hold to the autopilot's offboard-loss failsafe. The mission
   disarms only when the landed condition holds (``tools/flight_safety.py``: height above the
   anchor, speed relative to the platform and commanded thrust low, contact evidence not
   against it, all for ``landed.confirm_s``), then disengages. Not landed, it leaves the
   vehicle armed and engaged in the hold and says so (``ENDED AIRBORNE``). Disarmed (or
   never armed), it disengages.

The whole operation (``operation: true``, with the controller's ``operation.enabled``,
``docs/operation.md``): after the arming on the platform (idle thrust), ``operation/take_off``;
wait for the controller's ``operation/phase`` to reach ``flight`` (``take_off_timeout_s``);
hold the flight point ``flight_hold_s``; ``operation/land``; wait for ``operation/landed``
(``operation_landing_timeout_s``: the controller's landed condition, from the estimate); disarm
and disengage. The operation's phases are mirrored on ``mission/phase`` and written to the
result (``operation_phases``); ``abort_hold`` fails the flight. After a failure the ending
disarms only a vehicle on its feet (``grounded``, ``tension_up`` or landed).

In flight it judges live evidence, not latched state: every process of the launcher's
``pids`` file alive (``--pids``; the composed process runs several nodes and is named with
them), and the counters of the nodes' ``/diagnostics`` growing (commands
reaching the bridge, setpoints sent, estimates published, autopilot messages) within
``liveness_timeout_s``, and the tracking error of ``controller/error`` within
``max_tracking_error``. When the autopilot's failsafe leaves OFFBOARD, the mission waits for a
fresh setpoint stream, a healthy estimate (``estimator/health`` nominal, or the estimator's
diagnostics when that topic is absent), a tracking controller and the plan reachable (the
estimate within ``reentry.max_offset`` of the hold point, or the controller's
``resume_replan`` feasible) held for ``reentry.settle_s`` and then requests OFFBOARD again
(``reentry.attempts`` within ``reentry.timeout_s``; else it aborts into the hold). In
OFFBOARD a controller that holds instead of tracking for ``reentry.track_timeout_s`` fails
the flight. It publishes its phase on ``mission/phase`` (latched ``String``).

While waiting for the stack, a progress bar on a terminal names what is still missing
(``tools/progress.py``). Progress (flight time and time left, |tracking error| per output from
``controller/error``, armed, mode) is printed every ``progress_period_s``. Parameters: the
defaults of :class:`MissionParams`, overridden by a ``mission`` block of the config file
(``mission:``, ``/**/mission:`` or ``/<ns>/mission:``, with ``ros__parameters:``;
``setpoint`` and ``landing_setpoint`` are maps name -> value, ``landed`` and ``reentry`` maps
of :class:`~tethered_uav_ros.tools.flight_safety.LandedConfig` and ``ReentryConfig``), then
by the command line. ``--result FILE`` writes the outcome as JSON (status, reason, how the
vehicle was left) for ``scripts/run_sim.sh``.

Exit status: 0 success; 2 invalid parameters; 3 timeout waiting for the stack or a service;
4 a service refused (after the retries); 5 aborted in flight (disarmed by someone else, or
OFFBOARD lost and not regained); 6 a node of the stack died (named); 7 the flight stalled (no
live evidence, named); 130 interrupted (SIGINT or SIGTERM; the safe ending still runs).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from tethered_uav_ros.tools.flight_safety import LandedConfig, ReentryConfig
from tethered_uav_ros.tools.progress import Progress

EXIT_OK = 0
EXIT_INVALID = 2
EXIT_TIMEOUT = 3
EXIT_REFUSED = 4
EXIT_ABORTED = 5
EXIT_NODE_DIED = 6
EXIT_STALLED = 7
EXIT_INTERRUPTED = 130

#: Same default domain as scripts/lib_launch.sh, so a stack started there is found.
DEFAULT_DOMAIN_ID = '42'
CONFIG_DIR = Path(__file__).resolve().parents[2] / 'config'
TENSION_NAME = 'link_force'


@dataclass(frozen=True)
class MissionParams:
    """Mission parameters (SI units, radians; angles in the platform frame ``F_C``)."""

    duration_s: float = 40.0
    stack_timeout_s: float = 30.0
    service_timeout_s: float = 5.0
    engage_settle_s: float = 1.5
    attempts: int = 3
    retry_delay_s: float = 1.0
    setpoint_hold_s: float = 10.0
    progress_period_s: float = 2.0
    #: Desired flat outputs by name (``reference/setpoint``, docs/interfaces.md).
    setpoint: Mapping[str, float] = field(default_factory=lambda: {
        'link_length': 2.0, 'elevation': 0.8, 'azimuth': 0.0, 'link_force': 5.0, 'yaw': 0.0})
    tension_amplitude_n: float = 2.0
    elevation_amplitude_rad: float = 0.1
    azimuth_amplitude_rad: float = 0.3
    period_s: float = 10.0
    waypoint_dt_s: float = 0.5
    #: Counters of /diagnostics that stop growing for this long fail the flight [s].
    liveness_timeout_s: float = 3.0
    #: A tracking error of link_length [m], elevation or azimuth [rad] above this fails the
    #: flight: the vehicle left its reference although every node is alive.
    max_tracking_error: float = 1.0
    #: A node of the pids file may be gone this long before the flight fails [s] (0:
    #: fail-stop; a launcher that restarts nodes needs its restart delay plus the start-up).
    node_grace_s: float = 0.0
    #: Where the controlled descent of the ending goes (empty: hold the setpoint).
    landing_setpoint: Mapping[str, float] = field(default_factory=dict)
    #: How long the ending waits for the landed condition after a descent [s].
    landing_timeout_s: float = 20.0
    #: Contact evidence (std_msgs/Bool, true in contact) for the landed condition.
    contact_topic: str = 'sim/truth/contact'
    landed: LandedConfig = field(default_factory=LandedConfig)
    reentry: ReentryConfig = field(default_factory=ReentryConfig)
    #: The whole operation (the controller's ``operation.enabled``): armed at rest on the
    #: platform, ``operation/take_off``, the flight, ``operation/land``, disarm when the
    #: controller reports ``operation/landed`` (from the estimate, not the truth).
    operation: bool = False
    #: Take-off request to the FLIGHT phase, at most [s].
    take_off_timeout_s: float = 60.0
    #: The tethered flight in FLIGHT before the landing request [s].
    flight_hold_s: float = 10.0
    #: In FLIGHT fly the tension profile and figure-eight of ``reference/trajectory`` around
    #: ``setpoint`` over ``flight_hold_s`` (``setpoint`` must be the controller's flight
    #: point ``operation.flight_q``, ``operation.flight_link_force``, ``operation.yaw_rad``: the
    #: trajectory leaves and returns to it, and the approach starts there); false: hold it.
    flight_trajectory: bool = False
    #: Landing request to ``operation/landed``, at most [s] (a deck's touchdown window is
    #: waited for up to the controller's ``operation.max_window_wait``).
    operation_landing_timeout_s: float = 90.0

    def __post_init__(self) -> None:
        positive = ('duration_s', 'stack_timeout_s', 'service_timeout_s', 'retry_delay_s',
                    'progress_period_s', 'period_s', 'waypoint_dt_s', 'liveness_timeout_s',
                    'max_tracking_error',
                    'landing_timeout_s', 'take_off_timeout_s', 'flight_hold_s',
                    'operation_landing_timeout_s')
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f'{name}={value!r}: must be a finite number > 0')
        for name in ('setpoint_hold_s', 'tension_amplitude_n', 'elevation_amplitude_rad',
                     'azimuth_amplitude_rad', 'node_grace_s'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f'{name}={value!r}: must be a finite number >= 0')
        if not self.engage_settle_s > 1.0:
            raise ValueError(f'engage_settle_s={self.engage_settle_s!r}: must be > 1 s (PX4 '
                             'needs a running setpoint stream before OFFBOARD)')
        for name in ('operation', 'flight_trajectory'):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f'{name}={getattr(self, name)!r}: must be true or false')
        if not (isinstance(self.attempts, int) and 1 <= self.attempts <= 20):
            raise ValueError(f'attempts={self.attempts!r}: must be an integer in 1..20')
        if self.setpoint_hold_s >= self.duration_s:
            raise ValueError(f'setpoint_hold_s={self.setpoint_hold_s!r}: must be < '
                             f'duration_s={self.duration_s!r} (the trajectory needs time)')
        if self.waypoint_dt_s > self.period_s / 4:
            raise ValueError(f'waypoint_dt_s={self.waypoint_dt_s!r}: must be <= period_s / 4 '
                             f'= {self.period_s / 4!r} to resolve the figure-eight')
        if not self.setpoint or not all(isinstance(k, str) for k in self.setpoint):
            raise ValueError(f'setpoint={self.setpoint!r}: must map output names to values')
        for name, value in self.setpoint.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f'setpoint={dict(self.setpoint)!r}: {name} must be finite')
        for name in ('link_length', 'elevation', 'azimuth'):
            if name not in self.setpoint:
                raise ValueError(f'setpoint={dict(self.setpoint)!r}: must include {name}')
        for name, value in self.landing_setpoint.items():
            if name not in self.setpoint or not (isinstance(value, (int, float))
                                                 and math.isfinite(value)):
                raise ValueError(f'landing_setpoint={dict(self.landing_setpoint)!r}: {name} '
                                 f'must be an output of setpoint ({sorted(self.setpoint)}) '
                                 'with a finite value')
        if not isinstance(self.landed, LandedConfig) or not isinstance(self.reentry,
                                                                       ReentryConfig):
            raise ValueError('landed / reentry: must be LandedConfig / ReentryConfig')
        if self.tension_amplitude_n > 0 and TENSION_NAME not in self.setpoint:
            raise ValueError(f'tension_amplitude_n={self.tension_amplitude_n!r}: needs '
                             f'{TENSION_NAME} in setpoint (else set it to 0)')

    @property
    def trajectory_duration_s(self) -> float:
        """Time left for the trajectory after the setpoint hold [s]."""
        return self.duration_s - self.setpoint_hold_s


def _mission_block(document: Mapping[str, Any], namespace: str) -> dict[str, Any]:
    for key in ('mission', '/**/mission', f'/{namespace}/mission'):
        block = document.get(key)
        if isinstance(block, Mapping):
            return dict(block.get('ros__parameters', {}) or {})
    return {}


def resolve_config(config: str) -> Path:
    """A params file path, or ``config/<name>.yaml`` of the package."""
    path = Path(config)
    if path.is_file():
        return path
    candidate = CONFIG_DIR / f'{config}.yaml'
    if candidate.is_file():
        return candidate
    raise ValueError(f'config={config!r}: neither a file nor {candidate}')


def load_params(config_path: Path | None, namespace: str = 'tether',
                overrides: Mapping[str, Any] | None = None) -> MissionParams:
    """Defaults, then the config's ``mission`` block, then ``overrides``; validated.

    Also checks the tension profile against ``link.force_min`` / ``link.force_max`` of the
    config's ``/**`` block when both are given.
    """
    from tethered_uav_ros.core.params import load_params_document

    document: Mapping[str, Any] = {}
    if config_path is not None:
        document = load_params_document(config_path)
    values = _mission_block(document, namespace)
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    known = {f.name for f in fields(MissionParams)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f'mission parameters {unknown}: unknown (known: {sorted(known)})')
    if 'attempts' in values and isinstance(values['attempts'], float) \
            and values['attempts'].is_integer():
        values['attempts'] = int(values['attempts'])
    for name, cls in (('landed', LandedConfig), ('reentry', ReentryConfig)):
        if name in values:
            block = values[name]
            known_fields = {f.name for f in fields(cls)}
            if not isinstance(block, Mapping) or set(block) - known_fields:
                raise ValueError(f'mission parameter {name}={block!r}: must map some of '
                                 f'{sorted(known_fields)} to values')
            values[name] = cls(**block)
    params = MissionParams(**values)
    link = document.get('/**', {}).get('ros__parameters', {}).get('link', {}) \
        if isinstance(document.get('/**'), Mapping) else {}
    if TENSION_NAME in params.setpoint and 'force_min' in link and 'force_max' in link:
        low = params.setpoint[TENSION_NAME]
        high = low + params.tension_amplitude_n
        if low < link['force_min'] or high > link['force_max']:
            raise ValueError(f'setpoint.{TENSION_NAME}={low!r} with tension_amplitude_n='
                             f'{params.tension_amplitude_n!r}: the profile [{low}, {high}] N '
                             f"must lie in link.force_min..force_max = [{link['force_min']}, "
                             f"{link['force_max']}] N")
    return params


def vehicle_weight(config_path: Path | None) -> tuple[float, float]:
    """``(vehicle.mass [kg], gravity [m/s^2])`` of the config's ``/**`` block.

    Defaults: the cable config's 1.5 kg and standard gravity (used by the landed condition).
    """
    from tethered_uav_ros.core.params import load_params_document

    shared: Mapping[str, Any] = {}
    if config_path is not None:
        document = load_params_document(config_path)
        block = document.get('/**') if isinstance(document, Mapping) else None
        if isinstance(block, Mapping):
            shared = block.get('ros__parameters') or {}
    vehicle = shared.get('vehicle') or {}
    return float(vehicle.get('mass', 1.5)), float(shared.get('gravity', 9.80665))


def position_at(names: Sequence[str], times_s: np.ndarray, positions: np.ndarray,
                t_s: float) -> dict[str, float]:
    """The trajectory's outputs at ``t_s`` after its start: where the reference is now.

    Linear between waypoints, held after the last; the hold of the safe ending goes there.
    """
    return {name: float(np.interp(t_s, times_s, positions[:, i]))
            for i, name in enumerate(names)}


def trajectory_waypoints(params: MissionParams) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The trajectory as ``(names, times_s, positions[k, name])``, from and back to the setpoint.

    ``f_L(t) = f0 + A_f w(t) (1 - cos(2 pi t / T)) / 2``, ``elevation = e0 + A_e w(t)
    sin(4 pi t / T)`` and ``azimuth = a0 + A_a w(t) sin(2 pi t / T)`` over the trajectory's
    duration ``D``, with the envelope ``w(t) = sin(pi t / D)^4``: every output leaves and
    returns to the setpoint with zero velocity, acceleration and jerk, whatever ``D`` is. The
    DFL's position channels are of relative degree 4 (Sect. 4.5): a trajectory that stopped
    mid-motion (a velocity step when the controller holds the last waypoint) would ask for an
    unbounded snap; measured in the SITL flight, where the last second of a figure-eight cut
    at full speed diverged. Other outputs stay constant.
    """
    names = list(params.setpoint)
    duration_s = params.trajectory_duration_s
    n = int(math.floor(duration_s / params.waypoint_dt_s + 1e-9)) + 1
    t = params.waypoint_dt_s * np.arange(n)
    period = params.period_s
    envelope = np.sin(np.pi * np.clip(t / duration_s, 0.0, 1.0)) ** 4
    positions = np.tile([float(params.setpoint[name]) for name in names], (n, 1))
    motion = {
        TENSION_NAME: (params.tension_amplitude_n * envelope * 0.5
                       * (1.0 - np.cos(2 * np.pi * t / period))),
        'elevation': params.elevation_amplitude_rad * envelope * np.sin(4 * np.pi * t / period),
        'azimuth': params.azimuth_amplitude_rad * envelope * np.sin(2 * np.pi * t / period),
    }
    for name, offset in motion.items():
        if name in names:
            positions[:, names.index(name)] += offset
    return names, t, positions


class MissionError(Exception):
    """A failed mission step: ``exit_code`` and a reason for the user."""

    def __init__(self, exit_code: int, reason: str) -> None:
        super().__init__(reason)
        self.exit_code = exit_code


class Interrupts:
    """SIGINT / SIGTERM: raise :class:`KeyboardInterrupt` in flight, only count in the ending.

    Installed at entry whatever the parent's dispositions were (a parent that ignores SIGINT,
    a background job of a script, ``nohup``), so the mission can always be stopped; a second
    signal during the safe ending must not break it off half-way (it cuts a descent short
    into the hold instead).
    """

    def __init__(self) -> None:
        self.count = 0
        self.last = ''
        self.raising = True

    def install(self) -> None:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._handle)

    def _handle(self, signum: int, _frame: Any) -> None:
        self.count += 1
        self.last = signal.Signals(signum).name
        if self.raising:
            raise KeyboardInterrupt


class MissionClient:
    """The rclpy side: subscriptions, publishers, service clients and a spin-with-deadline."""

    def __init__(self, namespace: str, log: Callable[[str], None] = print) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import TwistStamped
        from sensor_msgs.msg import Imu, JointState
        from std_msgs.msg import Bool, String
        from std_srvs.srv import SetBool, Trigger
        from trajectory_msgs.msg import JointTrajectory

        from tethered_uav_ros.ros.qos import DIAGNOSTICS_QOS, LATCHED, LATCHED_EVENTS, SENSOR
        from tethered_uav_ros.tools.flight_safety import DiagnosticsView

        self._rclpy = rclpy
        self.log = log
        self.node = Node('mission', namespace=namespace)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.counts = {'tether/state': 0, 'mavlink/imu/raw': 0, 'mavlink/armed': 0,
                       'cmd/body_rate_thrust': 0}
        self.armed: bool | None = None
        self.mode: str | None = None
        self.error: dict[str, float] = {}
        self.error_sq_sum: dict[str, float] = {}
        self.error_count = 0
        self.diagnostics = DiagnosticsView()
        #: The latest estimator/health quality (None: that topic has not published).
        self.health_quality: str | None = None
        self._evidence: list[Any] = []
        self._state_raw: bytes | None = None
        self._detector: Any = None
        self._SENSOR, self._JointState, self._TwistStamped = SENSOR, JointState, TwistStamped
        self._Bool, self._String = Bool, String

        def count(topic: str) -> Callable[[Any], None]:
            def on_message(_msg: Any) -> None:
                self.counts[topic] += 1
            return on_message

        # Best effort receives from reliable and best-effort publishers alike; the latched
        # topics need transient local to get the value published before we joined.
        # The counted streams (50-100 Hz) only show that the stack is up and commanding;
        # :meth:`stop_counting` drops them then, since every message costs this client an
        # executor callback on the CPU the flight stack shares. Liveness in flight comes from
        # /diagnostics (about one message per node and second).
        self._counted = {
            topic: self.node.create_subscription(msg_type, topic, count(topic), SENSOR)
            for topic, msg_type in (('tether/state', JointState), ('mavlink/imu/raw', Imu),
                                    ('cmd/body_rate_thrust', TwistStamped))}
        self.node.create_subscription(Bool, 'mavlink/armed', self._on_armed, LATCHED)
        self.node.create_subscription(String, 'mavlink/mode', self._on_mode, LATCHED)
        self.node.create_subscription(JointState, 'controller/error', self._on_error, SENSOR)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics,
                                      DIAGNOSTICS_QOS)
        self.node.create_subscription(DiagnosticArray, 'estimator/health', self._on_health,
                                      LATCHED)
        # Latched: reaches volatile and transient-local subscribers, and a controller that
        # (re)subscribes late still gets the current reference.
        self.setpoint_pub = self.node.create_publisher(JointState, 'reference/setpoint',
                                                       LATCHED)
        self.trajectory_pub = self.node.create_publisher(JointTrajectory,
                                                         'reference/trajectory', LATCHED)
        self.phase_pub = self.node.create_publisher(String, 'mission/phase', LATCHED)
        self.engage_client = self.node.create_client(SetBool, 'controller/engage')
        self.offboard_client = self.node.create_client(Trigger, 'mavlink/set_offboard')
        self.arm_client = self.node.create_client(SetBool, 'mavlink/arm')
        self.take_off_client = self.node.create_client(Trigger, 'operation/take_off')
        self.land_client = self.node.create_client(Trigger, 'operation/land')
        #: The controller's operation phase and landed state (None: not published yet).
        self.operation_phase: str | None = None
        self.operation_landed: bool | None = None
        self.operation_phases: list[tuple[float, str]] = []
        self.node.create_subscription(String, 'operation/phase', self._on_operation_phase,
                                      LATCHED_EVENTS)
        self.node.create_subscription(Bool, 'operation/landed', self._on_operation_landed,
                                      LATCHED)
        self.SetBool, self.Trigger = SetBool, Trigger

    def _on_armed(self, msg: Any) -> None:
        self.counts['mavlink/armed'] += 1
        self.armed = bool(msg.data)

    def _on_operation_phase(self, msg: Any) -> None:
        self.operation_phase = str(msg.data)
        self.operation_phases.append((time.monotonic(), self.operation_phase))

    def _on_operation_landed(self, msg: Any) -> None:
        self.operation_landed = bool(msg.data)

    def _on_mode(self, msg: Any) -> None:
        self.mode = str(msg.data)

    def _on_error(self, msg: Any) -> None:
        self.error = {name: float(v) for name, v in zip(msg.name, msg.position)}
        for name, value in self.error.items():
            self.error_sq_sum[name] = self.error_sq_sum.get(name, 0.0) + value * value
        self.error_count += 1

    def _on_diagnostics(self, msg: Any) -> None:
        now = time.monotonic()
        for status in msg.status:
            level = status.level[0] if isinstance(status.level, bytes) else int(status.level)
            self.diagnostics.observe(now, status.name, level, status.message,
                                     {kv.key: kv.value for kv in status.values})

    def _on_health(self, msg: Any) -> None:
        for status in msg.status:
            for kv in status.values:
                if kv.key == 'quality':
                    self.health_quality = kv.value

    def publish_phase(self, phase: str) -> None:
        self.phase_pub.publish(self._String(data=phase))

    def prepare_landing(self, contact_topic: str) -> None:
        """Subscribe now to the evidence of the landed condition, for :meth:`watch_landing`.

        ``tether/state``, ``cmd/body_rate_thrust`` and the contact topic, subscribed once the
        stack is up, not at the ending: a subscription created at the ending must first be
        matched by the publishers (DDS endpoint discovery) within the ending's wait
        (``landed.confirm_s + 0.5`` s). Until :meth:`watch_landing` the messages arrive
        serialized and are dropped unread (``raw``: no deserialization, the least this client
        can spend on the CPU the flight stack shares at 50-100 Hz).
        """
        if self._evidence:
            return
        from rclpy.serialization import deserialize_message

        def on_state(raw: bytes) -> None:
            self._state_raw = raw
            if self._detector is None:
                return
            q_and_rate = self._q_and_rate(raw)
            if q_and_rate is not None:
                self._detector.observe_estimate(time.monotonic(), *q_and_rate)

        def on_command(raw: bytes) -> None:
            if self._detector is not None:
                msg = deserialize_message(raw, self._TwistStamped)
                self._detector.observe_thrust(time.monotonic(), float(msg.twist.linear.z))

        def on_contact(raw: bytes) -> None:
            if self._detector is not None:
                msg = deserialize_message(raw, self._Bool)
                self._detector.observe_contact(time.monotonic(), bool(msg.data))

        self._evidence = [
            self.node.create_subscription(self._JointState, 'tether/state', on_state,
                                          self._SENSOR, raw=True),
            self.node.create_subscription(self._TwistStamped, 'cmd/body_rate_thrust',
                                          on_command, self._SENSOR, raw=True),
            self.node.create_subscription(self._Bool, contact_topic, on_contact, self._SENSOR,
                                          raw=True)]

    def _q_and_rate(self, raw: bytes) -> tuple[list[float], list[float]] | None:
        """``q`` (l, phi, delta) and ``q'`` of a serialized ``tether/state``, or None."""
        from rclpy.serialization import deserialize_message

        from tethered_uav_ros.ros.messages import MalformedMessage, joint_values

        names = ('link_length', 'elevation', 'azimuth')
        msg = deserialize_message(raw, self._JointState)
        # Only q and q' are read: tether/state carries f_L in the effort of link_length and
        # NaN in the other efforts, which joint_values refuses for a requested name (every
        # estimate was dropped so, and the landed check never had one).
        msg.effort = []
        try:
            values = joint_values(msg, names, required=('position', 'velocity'))
        except MalformedMessage:
            return None
        return [values[n].position for n in names], [values[n].velocity for n in names]

    def latest_q(self) -> list[float] | None:
        """(l, phi, delta) of the newest ``tether/state`` (after :meth:`prepare_landing`)."""
        q_and_rate = None if self._state_raw is None else self._q_and_rate(self._state_raw)
        return None if q_and_rate is None else q_and_rate[0]

    def watch_landing(self, detector: Any, contact_topic: str) -> None:
        """Feed ``detector`` from the estimate, the commands and the contact topic from now on.

        Subscribes first if :meth:`prepare_landing` was not called (then discovery may keep
        the first messages away for a while).
        """
        self.prepare_landing(contact_topic)
        self._detector = detector

    def spin_for(self, duration_s: float, until: Callable[[], bool] | None = None,
                 every: Callable[[], None] | None = None) -> bool:
        """Spin for ``duration_s`` or until ``until()``; returns whether ``until`` held."""
        deadline = time.monotonic() + duration_s
        while True:
            if until is not None and until():
                return True
            if every is not None:
                every()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            self.executor.spin_once(timeout_sec=min(0.05, remaining))

    def stop_counting(self, *topics: str) -> None:
        """Unsubscribe from counted ``topics`` (their counts stay as they are)."""
        for topic in topics:
            subscription = self._counted.pop(topic, None)
            if subscription is not None:
                self.node.destroy_subscription(subscription)

    def call(self, client: Any, request: Any, timeout_s: float) -> Any:
        """Call a service and return its response (None on timeout)."""
        if not client.service_is_ready() and not self.spin_for(timeout_s,
                                                               client.service_is_ready):
            return None
        future = client.call_async(request)
        self.spin_for(timeout_s, future.done)
        return future.result() if future.done() else None

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


#: How the ending left the vehicle (``--result``'s ``vehicle``).
LEFT_NOT_FLOWN = 'not flown'
LEFT_LANDED = 'landed and disarmed'
LEFT_HOLDING = 'airborne, armed, holding'
LEFT_DISARMED = 'disarmed'


class Mission:
    """The mission sequence of the module docstring on a :class:`MissionClient`."""

    def __init__(self, params: MissionParams, client: MissionClient,
                 weight: tuple[float, float] = (1.5, 9.80665), pid_file: Path | None = None,
                 interrupts: Interrupts | None = None) -> None:
        from tethered_uav_ros.tools.flight_safety import (
            Liveness, NodeWatch, ReentryGate)

        self.params = params
        self.client = client
        self.weight = weight
        self.interrupts = interrupts or Interrupts()
        self.engaged = False
        self.arm_requested = False
        self.flying = False
        self.vehicle = LEFT_NOT_FLOWN
        self.reengagements = 0
        self.offboard_requests = 0
        self._start_s = time.monotonic()
        self._next_progress_s = 0.0
        self._armed_at_s = time.monotonic()
        self._offboard_seen = False
        self._holding_since: float | None = None
        self._trajectory_start_s: float | None = None
        self._trajectory_shape: tuple[list[str], np.ndarray, np.ndarray] | None = None
        self._operation_phase: str | None = None
        self.nodes = None if pid_file is None else NodeWatch(pid_file, params.node_grace_s)
        self.liveness = Liveness(client.diagnostics, params.liveness_timeout_s)
        self.reentry = ReentryGate(params.reentry)

    def log(self, text: str) -> None:
        self.client.log(f'mission [{time.monotonic() - self._start_s:6.1f} s] {text}')

    def phase(self, name: str) -> None:
        self.client.publish_phase(name)

    def _call_with_retries(self, what: str, client: Any, request: Any) -> None:
        p = self.params
        reason = 'no answer'
        for attempt in range(1, p.attempts + 1):
            response = self.client.call(client, request, p.service_timeout_s)
            if response is None:
                reason = f'no answer within {p.service_timeout_s} s'
            elif response.success:
                self.log(f'{what}: ok ({response.message})')
                return
            else:
                reason = f'refused: {response.message!r}'
            self.log(f'{what}: attempt {attempt}/{p.attempts} failed ({reason})')
            if attempt < p.attempts:
                self.client.spin_for(p.retry_delay_s)
        code = EXIT_TIMEOUT if reason.startswith('no answer') else EXIT_REFUSED
        raise MissionError(code, f'{what} failed after {p.attempts} attempts: {reason}')

    def wait_for_stack(self) -> None:
        c = self.client
        needed = ('tether/state', 'mavlink/imu/raw', 'mavlink/armed')
        services = {'controller/engage': c.engage_client,
                    'mavlink/set_offboard': c.offboard_client, 'mavlink/arm': c.arm_client}
        if self.params.operation:
            services.update({'operation/take_off': c.take_off_client,
                             'operation/land': c.land_client})

        def ready() -> bool:
            return (all(c.counts[t] > 0 for t in needed)
                    and all(s.service_is_ready() for s in services.values()))

        def waiting_for() -> str:
            silent = [t for t in needed if c.counts[t] == 0]
            missing = [n for n, s in services.items() if not s.service_is_ready()]
            return ', '.join(silent + missing)

        self.log(f'waiting for the stack ({", ".join(needed)} and services) in '
                 f'{c.node.get_namespace()}')
        # The bar's total is the timeout: "time left" is the longest the wait can still take.
        progress = Progress(self.params.stack_timeout_s, 'mission: waiting for the stack',
                            unit='s')
        start = time.monotonic()

        def every() -> None:
            self._check_nodes()
            progress.update(round(time.monotonic() - start, 1), f'waiting for {waiting_for()}')

        with progress:
            up = c.spin_for(self.params.stack_timeout_s, ready, every=every)
            progress.set_status('up' if up else f'still waiting for {waiting_for()}')
        if not up:
            silent = [t for t in needed if c.counts[t] == 0]
            missing = [n for n, s in services.items() if not s.service_is_ready()]
            raise MissionError(EXIT_TIMEOUT, f'stack not ready after {self.params.stack_timeout_s}'
                               f' s: no messages on {silent}, no services {missing}')
        c.stop_counting('tether/state', 'mavlink/imu/raw')
        c.prepare_landing(self.params.contact_topic)
        self.log(f'stack is up after {time.monotonic() - start:.1f} s')

    def _joint_state(self, names: Sequence[str], values: Sequence[float]) -> Any:
        from sensor_msgs.msg import JointState

        msg = JointState()
        msg.header.stamp = self.client.node.get_clock().now().to_msg()
        msg.name = list(names)
        msg.position = [float(v) for v in values]
        return msg

    def _trajectory(self, params: MissionParams | None = None) -> Any:
        from builtin_interfaces.msg import Duration
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        names, times, positions = trajectory_waypoints(self.params if params is None else params)
        self._trajectory_shape = (names, times, positions)
        msg = JointTrajectory()
        msg.header.stamp = self.client.node.get_clock().now().to_msg()
        msg.joint_names = names
        for t, row in zip(times, positions):
            point = JointTrajectoryPoint()
            point.positions = [float(v) for v in row]
            sec = int(math.floor(t))
            point.time_from_start = Duration(sec=sec, nanosec=int(round((t - sec) * 1e9)))
            msg.points.append(point)
        return msg

    # --- live judgement -----------------------------------------------------------------------

    def _check_nodes(self) -> None:
        if self.nodes is None:
            return
        dead = self.nodes.dead(time.monotonic())
        if dead:
            names = ', '.join(self.nodes.describe(name, pid) for name, pid in dead)
            raise MissionError(EXIT_NODE_DIED, f'node {names} of the stack died')

    def _check_in_flight(self) -> None:
        c = self.client
        now = time.monotonic()
        self._check_nodes()
        stale = self.liveness.stale(now)
        if stale:
            from tethered_uav_ros.tools.flight_safety import describe_stale
            raise MissionError(EXIT_STALLED, f'the flight stalled: {describe_stale(stale)}')
        if c.armed is False:
            raise MissionError(EXIT_ABORTED, 'the vehicle disarmed during the mission')
        from tethered_uav_ros.tools.flight_safety import diverged
        why = diverged(c.error, self.params.max_tracking_error)
        if why:
            raise MissionError(EXIT_ABORTED, why)
        if c.mode == 'OFFBOARD':
            self._offboard_seen = True
            if self.reentry.lost_s is not None:
                self.log(f'back in OFFBOARD after {now - self.reentry.lost_s:.1f} s')
                self.phase('flying')
            self.reentry.recovered()
            self._check_tracking(now)
        else:
            self._holding_since = None
            if self._offboard_seen and c.mode is not None:
                self._recover_offboard(now)

    def _check_tracking(self, now: float) -> None:
        """In OFFBOARD the controller tracks; a safe hold beyond ``track_timeout_s`` fails.

        The autopilot flies the hold's commands (zero rates, a quasi-static thrust), which do
        not hold a position: measured in SITL, a controller whose replan after a failsafe
        re-entry was infeasible held for 16 s while the cable ran out to 8 m, and the flight
        was reported a success (``controller/error`` is not published in a hold).
        """
        from tethered_uav_ros.tools.flight_safety import controller_holding

        config = self.params.reentry
        why = controller_holding(self.client.diagnostics, now, config.status_max_age_s)
        if not why:
            self._holding_since = None
            return
        if self._holding_since is None:
            self._holding_since = now
        elif now - self._holding_since > config.track_timeout_s:
            raise MissionError(EXIT_ABORTED, f'the autopilot is in OFFBOARD but the controller '
                               f'has not tracked for {now - self._holding_since:.1f} s '
                               f'(> reentry.track_timeout_s {config.track_timeout_s:g}): {why}')

    def _recover_offboard(self, now: float) -> None:
        """After the failsafe left OFFBOARD: re-enter it once stream and estimate are healthy."""
        from tethered_uav_ros.tools.flight_safety import (estimate_healthy, reachable,
                                                          replan_feasible, stream_fresh)

        c, gate = self.client, self.reentry
        if gate.lost_s is None:
            gate.lost(now)
            self.phase('offboard_lost')
            self.log(f'the autopilot left OFFBOARD (mode {c.mode}, its failsafe holds); '
                     'OFFBOARD again after a fresh stream and a healthy estimate')
        if gate.expired(now):
            raise MissionError(EXIT_ABORTED, f'the autopilot left OFFBOARD (mode {c.mode}) and '
                               f'it was not regained within {gate.config.timeout_s} s with '
                               f'{gate.requests} request(s): {gate.reason}')
        max_age = gate.config.status_max_age_s
        plan = [self.params.setpoint[n] for n in ('link_length', 'elevation', 'azimuth')]
        if not gate.ready(now, stream_fresh(c.diagnostics, now, max_age),
                          estimate_healthy(c.diagnostics, c.health_quality, now, max_age)
                          or reachable(c.latest_q(), plan, gate.config.max_offset,
                                       replan_feasible(c.diagnostics, now, max_age))):
            return
        gate.requested(now)
        self.offboard_requests += 1
        response = c.call(c.offboard_client, c.Trigger.Request(), self.params.service_timeout_s)
        self.log(f'mavlink/set_offboard (re-entry {gate.requests}/{gate.config.attempts}): '
                 f'{_outcome(response)}')

    def _progress(self) -> None:
        now = time.monotonic()
        if now < self._next_progress_s:
            return
        self._next_progress_s = now + self.params.progress_period_s
        c = self.client
        errors = ' '.join(f'{n}={abs(v):.3g}' for n, v in c.error.items()) or 'none yet'
        flown = now - self._armed_at_s
        extra = f' (OFFBOARD lost: {self.reentry.reason})' if self.reentry.lost_s else ''
        self.log(f'flight {flown:.0f}/{self.params.duration_s:.0f} s '
                 f'(~{max(self.params.duration_s - flown, 0.0):.0f} s left); |error| {errors}; '
                 f'armed={c.armed} mode={c.mode}{extra}')

    def _fly(self, duration_s: float) -> None:
        def check() -> None:
            self._check_in_flight()
            self._progress()
        self.client.spin_for(duration_s, every=check)

    def run(self) -> None:
        """Run the sequence; raises :class:`MissionError` (the safe ending runs anyway)."""
        p, c = self.params, self.client
        self.phase('waiting')
        self.wait_for_stack()
        self.engaged = True
        self.phase('engaging')
        self._call_with_retries('controller/engage(true)', c.engage_client,
                                c.SetBool.Request(data=True))
        before = c.counts['cmd/body_rate_thrust']
        c.spin_for(p.engage_settle_s, every=self._check_nodes)
        if c.counts['cmd/body_rate_thrust'] == before:
            raise MissionError(EXIT_ABORTED, 'engaged, but no cmd/body_rate_thrust arrived '
                               f'within {p.engage_settle_s} s')
        c.stop_counting('cmd/body_rate_thrust')
        self._call_with_retries('mavlink/set_offboard', c.offboard_client, c.Trigger.Request())
        self.arm_requested = True
        self.phase('arming')
        self._call_with_retries('mavlink/arm(true)', c.arm_client, c.SetBool.Request(data=True))
        # The in-flight check treats armed=False as a disarm, so first see the arm itself
        # on mavlink/armed (published from the HEARTBEAT, possibly after the ACK).
        if not c.spin_for(p.service_timeout_s, lambda: c.armed is True):
            raise MissionError(EXIT_ABORTED, 'mavlink/arm succeeded but mavlink/armed did '
                               f'not report armed within {p.service_timeout_s} s')
        self.flying = True
        self._armed_at_s = time.monotonic()
        self.liveness.start(self._armed_at_s)
        if p.operation:
            self._operation()
            return
        c.setpoint_pub.publish(self._joint_state(list(p.setpoint), p.setpoint.values()))
        self.phase('setpoint')
        self.log(f'setpoint {dict(p.setpoint)}; holding {p.setpoint_hold_s} s')
        self._fly(p.setpoint_hold_s)
        trajectory = self._trajectory()
        c.trajectory_pub.publish(trajectory)
        self._trajectory_start_s = time.monotonic()
        self.phase('trajectory')
        self.log(f'trajectory: {len(trajectory.points)} waypoints over '
                 f'{p.trajectory_duration_s:.1f} s')
        self._fly(p.trajectory_duration_s)
        if self.reentry.lost_s is not None:
            # The mission's time is up while the autopilot still flies its own failsafe: the
            # flight did not do what it was for, whatever the vehicle does now.
            raise MissionError(EXIT_ABORTED, 'the flight ended with the autopilot in its '
                               f'failsafe (mode {c.mode}), OFFBOARD not regained: '
                               f'{self.reentry.reason or "no re-entry yet"}')
        rms = {n: math.sqrt(s / c.error_count) for n, s in c.error_sq_sum.items()}
        self.log('done; RMS tracking error over the mission: '
                 + (' '.join(f'{n}={v:.3g}' for n, v in rms.items()) or 'no controller/error'))

    # --- the whole operation ------------------------------------------------------------------

    def _follow_operation(self) -> None:
        """Mirror the controller's phase on ``mission/phase``; an abort fails the flight."""
        c = self.client
        phase = c.operation_phase
        if phase is not None and phase != self._operation_phase:
            self._operation_phase = phase
            self.phase(phase)
            self.log(f'operation phase: {phase}')
        if phase == 'abort_hold':
            raise MissionError(EXIT_ABORTED, 'the operation aborted into its hold (the '
                               "controller's log names the cause)")

    def _fly_until(self, done: Callable[[], bool], timeout_s: float, what: str) -> None:
        def check() -> None:
            self._check_in_flight()
            self._follow_operation()
            self._progress()
        if not self.client.spin_for(timeout_s, done, every=check):
            raise MissionError(EXIT_ABORTED, f'{what} not done within {timeout_s:g} s (operation '
                               f'phase {self.client.operation_phase})')
        self._follow_operation()

    def _operation(self) -> None:
        """Take off from the platform, fly, land back on it, disarm (``operation``)."""
        p, c = self.params, self.client
        self._fly_until(lambda: c.operation_phase is not None, p.service_timeout_s,
                        'the first operation/phase')
        self._call_with_retries('operation/take_off', c.take_off_client, c.Trigger.Request())
        self._fly_until(lambda: c.operation_phase == 'flight', p.take_off_timeout_s,
                        'the take-off (operation/phase flight)')
        if p.flight_trajectory:
            trajectory = self._trajectory(replace(p, duration_s=p.flight_hold_s,
                                                  setpoint_hold_s=0.0))
            c.trajectory_pub.publish(trajectory)
            self._trajectory_start_s = time.monotonic()
            self.log(f'tethered flight: tension profile and figure-eight, '
                     f'{len(trajectory.points)} waypoints over {p.flight_hold_s:g} s around '
                     f'{dict(p.setpoint)}')
        else:
            self.log(f'tethered flight: the flight point held for {p.flight_hold_s:g} s')
        flight_end_s = time.monotonic() + p.flight_hold_s
        self._fly_until(lambda: time.monotonic() >= flight_end_s, p.flight_hold_s + 1.0,
                        'the flight')
        self._call_with_retries('operation/land', c.land_client, c.Trigger.Request())
        self._fly_until(lambda: c.operation_landed is True, p.operation_landing_timeout_s,
                        'the landing (operation/landed)')
        self._disarm_landed('operation/landed (the controller: from the estimate)')

    def _disarm_landed(self, why: str) -> None:
        """Disarm a vehicle the controller reports landed (or never lifted), then disengage."""
        c, p = self.client, self.params
        self.phase('landed')
        response = c.call(c.arm_client, c.SetBool.Request(data=False), p.service_timeout_s)
        self.log(f'{why}: mavlink/arm(false): {_outcome(response)}')
        if response is None or not response.success:
            raise MissionError(EXIT_REFUSED, f'{why}, but mavlink/arm(false): '
                               f'{_outcome(response)}')
        # The disarm as the autopilot reports it (HEARTBEAT, after the ACK): the bag and the
        # controller see it before the stack stops.
        if not c.spin_for(p.service_timeout_s, lambda: c.armed is False):
            raise MissionError(EXIT_ABORTED, f'{why}: mavlink/arm(false) succeeded but '
                               f'mavlink/armed did not report disarmed within '
                               f'{p.service_timeout_s} s')
        self.vehicle = LEFT_LANDED
        self.phase('disarmed')
        self.engaged = False
        response = c.call(c.engage_client, c.SetBool.Request(data=False), p.service_timeout_s)
        self.log(f'controller/engage(false): {_outcome(response)}')

    # --- the safe ending ----------------------------------------------------------------------

    def _hold_here(self) -> dict[str, float]:
        """Where the reference is now: the setpoint, or the trajectory at this instant."""
        p = self.params
        if self._trajectory_start_s is None or self._trajectory_shape is None:
            return dict(p.setpoint)
        names, times, positions = self._trajectory_shape
        return position_at(names, times, positions, time.monotonic() - self._trajectory_start_s)

    def _controller_commanding(self) -> bool:
        """The controller's process lives and its commands still reach the bridge."""
        now = time.monotonic()
        if self.nodes is not None and self.nodes.runs_dead_node('controller', now):
            return False
        return 'commands' not in dict(self.liveness.stale(now))

    def end(self, completed: bool) -> None:
        """The safe ending of the module docstring; failures are reported, never raised.

        ``completed``: the mission flew to its end (else: a failure or an interrupt, which
        must be over within ~2 s: the hold is commanded and the landed condition assessed
        for at most ``landed.confirm_s + 0.5`` s).
        """
        from tethered_uav_ros.tools.flight_safety import LandedDetector

        self.interrupts.raising = False
        signals_before = self.interrupts.count
        c, p = self.client, self.params
        try:
            if self.vehicle == LEFT_LANDED:
                return
            if p.operation and self.flying and c.armed is True:
                self._end_operation()
                return
            if not self.flying and c.armed is not True:
                if self.engaged:
                    self.engaged = False
                    response = c.call(c.engage_client, c.SetBool.Request(data=False),
                                      p.service_timeout_s)
                    self.log(f'not flying (armed={c.armed}): controller/engage(false): '
                             f'{_outcome(response)}')
                self.vehicle = LEFT_NOT_FLOWN if not self.flying else LEFT_DISARMED
                return
            if c.armed is False:
                self.vehicle = LEFT_DISARMED
                self.phase('disarmed')
                self.log('the vehicle is disarmed (not by the mission); nothing to stop')
                return
            detector = LandedDetector(p.landed, *self.weight)
            c.watch_landing(detector, p.contact_topic)
            controller = self._controller_commanding()
            descending = completed and bool(p.landing_setpoint) and controller
            if descending:
                target = dict(self._hold_here(), **p.landing_setpoint)
                self.phase('descending')
                self.log(f'controlled descent to {target}; waiting up to '
                         f'{p.landing_timeout_s} s for the landed condition')
                wait_s = p.landing_timeout_s
            else:
                target = self._hold_here()
                # Long enough for the landed condition to be confirmed, short enough for an
                # interrupted mission to end within 2 s.
                wait_s = p.landed.confirm_s + 0.5
            if controller:
                c.setpoint_pub.publish(self._joint_state(list(target), target.values()))
            landed = c.spin_for(wait_s, lambda: detector.landed(time.monotonic()) or (
                not descending and detector.evidence_against)
                or self.interrupts.count > signals_before)
            landed = landed and detector.landed(time.monotonic())
            if landed:
                self.phase('landed')
                response = c.call(c.arm_client, c.SetBool.Request(data=False),
                                  p.service_timeout_s)
                self.log(f'{detector.reason}: mavlink/arm(false): {_outcome(response)}')
                if response is not None and response.success:
                    self.vehicle = LEFT_LANDED
                    self.engaged = False
                    response = c.call(c.engage_client, c.SetBool.Request(data=False),
                                      p.service_timeout_s)
                    self.log(f'controller/engage(false): {_outcome(response)}')
                    self.phase('disarmed')
                    return
            self.vehicle = LEFT_HOLDING
            self.phase('holding')
            where = (f'the controller holds {target}' if controller else
                     'the controller is dead or commands nothing: the autopilot\'s '
                     'offboard-loss failsafe holds')
            height = detector.height_m()
            self.log(f'ENDED AIRBORNE, NOT DISARMED ({detector.reason}; height above the anchor '
                     f'{height:.2f} m): {where}; armed={c.armed} mode={c.mode}. Land the vehicle '
                     'with the ground station or the RC; never disarm it in the air')
        except Exception as exc:  # noqa: BLE001 - the ending reports, it never raises
            self.log(f'the safe ending failed: {exc!r}; nothing was disarmed')
        finally:
            self.interrupts.raising = True

    def _end_operation(self) -> None:
        """The operation's ending after a failure: disarm only on the feet, else hold."""
        c = self.client
        on_feet = c.operation_landed is True or c.operation_phase in ('grounded', 'tension_up')
        if on_feet:
            self._disarm_landed(f'on the surface (operation phase {c.operation_phase})')
            return
        self.vehicle = LEFT_HOLDING
        self.phase('holding')
        self.log(f'ENDED AIRBORNE, NOT DISARMED (operation phase {c.operation_phase}): the '
                 f"controller's operation holds its reference; armed={c.armed} mode={c.mode}. "
                 'Land the vehicle with operation/land, the ground station or the RC; never '
                 'disarm it in the air')


def _outcome(response: Any) -> str:
    if response is None:
        return 'no answer'
    return f"{'ok' if response.success else 'refused'} ({response.message})"


def write_result(path: Path | None, status: int, reason: str, vehicle: str,
                 offboard_requests: int, operation_phases: Sequence[str] = ()) -> None:
    """The outcome as JSON for ``scripts/run_sim.sh`` (written atomically).

    ``operation_phases``: the controller's operation phases in the order seen (the whole
    operation; empty otherwise).
    """
    if path is None:
        return
    import json

    tmp = Path(f'{path}.tmp')
    tmp.write_text(json.dumps({'status': status, 'reason': reason, 'vehicle': vehicle,
                               'offboard_reentries': offboard_requests,
                               'operation_phases': list(operation_phases)}) + '\n')
    tmp.replace(path)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (see the module docstring)."""
    # First of all: SIGINT and SIGTERM as this tool expects them, whatever the parent set
    # (Python leaves a SIGINT that was ignored at start ignored).
    interrupts = Interrupts()
    interrupts.install()
    parser = argparse.ArgumentParser(
        prog='mission', description=__doc__.split('\n\n')[0],
        epilog='Exit status: 0 success, 2 invalid parameters, 3 timeout, 4 refused, '
        '5 aborted in flight, 6 a node died, 7 the flight stalled, 130 interrupted.')
    parser.add_argument('--config', default='cable',
                        help='config/<NAME>.yaml or a params file (default: cable)')
    parser.add_argument('--duration', type=float, default=None, dest='duration_s',
                        help='seconds from arming to the stop (default: the mission block)')
    parser.add_argument('--stack-timeout', type=float, default=None, dest='stack_timeout_s',
                        help='seconds to wait for the stack to come up')
    parser.add_argument('--setpoint-hold', type=float, default=None, dest='setpoint_hold_s',
                        help='seconds to hold the setpoint before the trajectory')
    parser.add_argument('--ns', default='tether', help='namespace of the stack (default tether)')
    parser.add_argument('--pids', type=Path, default=None,
                        help="the launcher's pids file: every node in it must stay alive")
    parser.add_argument('--result', type=Path, default=None,
                        help='write the outcome (status, reason, vehicle) as JSON here')
    args, ros_args = parser.parse_known_args(argv)
    try:
        config_path = resolve_config(args.config)
        params = load_params(config_path, args.ns.strip('/'), {
            'duration_s': args.duration_s, 'stack_timeout_s': args.stack_timeout_s,
            'setpoint_hold_s': args.setpoint_hold_s})
        weight = vehicle_weight(config_path)
    except (ValueError, TypeError, OSError) as exc:
        print(f'mission: invalid parameters: {exc}', file=sys.stderr)
        write_result(args.result, EXIT_INVALID, f'invalid parameters: {exc}', LEFT_NOT_FLOWN, 0)
        return EXIT_INVALID

    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', DEFAULT_DOMAIN_ID)
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    # rclpy's own handler would shut the context down on Ctrl-C, and the safe ending could
    # no longer publish or call a service; ours raises KeyboardInterrupt instead.
    rclpy.init(args=['mission', *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    status, reason, completed = EXIT_OK, 'success', False
    client = mission = None
    try:
        client = MissionClient('/' + args.ns.strip('/'), log=lambda s: print(s, flush=True))
        mission = Mission(params, client, weight, args.pids, interrupts)
        mission.run()
        completed = True
    except MissionError as exc:
        status, reason = exc.exit_code, str(exc)
        if mission is not None:
            mission.log(f'FAILED: {exc}')
    except (KeyboardInterrupt, ExternalShutdownException):
        status, reason = EXIT_INTERRUPTED, f'interrupted ({interrupts.last or "SIGINT"})'
        if mission is not None:
            mission.log('interrupted: the safe ending runs')
    finally:
        vehicle = LEFT_NOT_FLOWN
        phases: list[str] = []
        if mission is not None:
            mission.end(completed)
            vehicle = mission.vehicle
            if status == EXIT_OK:
                mission.log('success' if vehicle != LEFT_HOLDING else
                            'success (the vehicle is left holding in the air, see above)')
            offboard = mission.offboard_requests
            phases = [phase for _, phase in client.operation_phases]
        else:
            offboard = 0
        write_result(args.result, status, reason, vehicle, offboard, phases)
        if client is not None:
            client.close()
        rclpy.try_shutdown()
    return status


def console_main() -> None:
    """Console-script entry point: exit with the status of :func:`main`."""
    sys.exit(main())


if __name__ == '__main__':
    sys.exit(main())
