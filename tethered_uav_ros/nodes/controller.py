"""Node ``controller``: the controllers of Table 4.4 behind the reference and command topics.

A thin adapter on :class:`~tethered_uav_ros.control.supervisor.ControlSupervisor`, which holds
the modes, the engagement, ``dt``, the reference manager and the holds (ROS-free, shared with
the in-process runner). The node declares the parameters, converts the messages
(:mod:`tethered_uav_ros.nodes.conversions`), calls the supervisor with the receive time
(``time.monotonic``), publishes what it returns and reports on ``/diagnostics``. The control
law is one of

- ``controller: dfl``: :class:`~tethered_uav_ros.control.dfl.DflController`, output ``a``,
  ``b``, ``c`` or ``fixed`` (Sect. 4.6), rotation model ``rate`` (PX4's rate loop as
  ``omega' = K_w (omega_cmd - omega)``, the default) or ``torque``;
- ``controller: hierarchical``: :class:`~tethered_uav_ros.control.hierarchical.
  HierarchicalController`, output ``a``, ``b`` or ``c`` (Sect. 4.5);
- ``controller: sfl``: :class:`~tethered_uav_ros.control.planar_sfl.PlanarSflController`,
  output ``planar`` (Sect. 4.6.4).

Inputs: the estimate is the pair of ``tether/state`` and ``vehicle/odom`` with one stamp (the
newest stamp present in both), flagged degraded by the latest ``estimator/health`` change
stamped at or before it (nominal without one); the platform is ``platform/odom`` +
``platform/accel`` (while fresh); ``mavlink/armed`` is the autopilot's armed state (before its
first message: disarmed if some node publishes the topic, armed if none does, a bench set-up).

Triggering: the callback that completes a new estimate runs the supervisor's step (at most
``rate_hz``, module doc of the supervisor), so every command follows its estimate with no timer
wait and carries its stamp; a watchdog timer at 20 Hz (half the bridge's default
``command_timeout_s``, 0.1 s) steps when no step ran for ``1.5 / rate_hz``. Modes, the
pre-arm hold, the safe hold and the resume are those of the supervisor (docs/nodes.md). In
``DISENGAGED`` nothing is published; in the hold modes the command topics and
``controller/compensator``; in ``TRACKING`` and ``DEGRADED`` also ``controller/reference`` and
``controller/error``.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict, deque
from typing import Any, Mapping

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped, TwistStamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool
from std_srvs.srv import SetBool
from trajectory_msgs.msg import JointTrajectory

from tethered_uav_ros.control.base import PoleGains
from tethered_uav_ros.control.dfl import DflController, DflLimits
from tethered_uav_ros.control.extended_model import OUTPUT_SETS, RELATIVE_DEGREES
from tethered_uav_ros.control.hierarchical import (HierarchicalController, HierarchicalGains,
                                                   HierarchicalLimits)
from tethered_uav_ros.control.planar_sfl import (PlanarSflController, PlanarSflGains,
                                                 PlanarSflLimits)
from tethered_uav_ros.control.reference_manager import Decision, ReferenceConfig
from tethered_uav_ros.control.supervisor import (LAW_MODES, ControlSupervisor, Mode,
                                                 StateEstimate, SupervisorConfig,
                                                 SupervisorOutput)
from tethered_uav_ros.core.flatness import FlatnessMap
from tethered_uav_ros.nodes.conversions import (
    body_rate_thrust, compensator_joint_state, health_from_msg,
    platform_state_from_msgs, setpoint_from_msg, tether_state_from_msgs, waypoints_from_msg,
    winch_command, wrench)
from tethered_uav_ros.ros.diagnostics import (ERROR, OK, STALE, WARN, DiagnosticsPublisher,
                                              RateMeter, Staleness)
from tethered_uav_ros.ros.messages import (MalformedMessage, joint_state, seconds_to_stamp,
                                           stamp_to_seconds)
from tethered_uav_ros.ros.parameters import (ParameterError, declare_system_parameters,
                                             declare_validated)
from tethered_uav_ros.ros.process import run_node
from tethered_uav_ros.ros.qos import COMMAND, LATCHED, SENSOR

CONTROLLERS = ('dfl', 'hierarchical', 'sfl')
OUTPUTS_OF = {'dfl': ('a', 'b', 'c', 'fixed'), 'hierarchical': ('a', 'b', 'c'),
              'sfl': ('planar',)}
ROTATION_MODELS = ('rate', 'torque')
#: Default closed-loop poles [1/s] of the DFL error dynamics (4.56) by relative degree.
DEFAULT_POLES = {4: [-4.0, -5.0, -6.0, -7.0], 2: [-4.0, -6.0]}
#: Estimates (tether/state, vehicle/odom) kept while waiting for the matching partner.
_PAIRING_DEPTH = 20
#: estimator/health changes kept to flag the estimates stamped after each.
_HEALTH_DEPTH = 8
#: Watchdog period [s]: half the bridge's default command_timeout_s (0.1 s), so the command
#: stream never pauses long enough to be called stale while the estimate is fresh.
_WATCHDOG_PERIOD_S = 0.05
#: Reasons of DISENGAGED that are no failure.
_QUIET_REASONS = ('not engaged', 'disengaged by request')


def _left_half_plane(count: int):
    def rule(value) -> bool:
        return len(value) == count and all(math.isfinite(v) and v < 0.0 for v in value)
    return rule


def _positive_triple(value) -> bool:
    return len(value) == 3 and all(math.isfinite(v) and v > 0.0 for v in value)


def _valid_frame(value: str) -> bool:
    return bool(value) and ' ' not in value


class ControllerNode(Node):
    """Controllers of Table 4.4: estimate + reference -> thrust, body rates, winch force."""

    NODE_NAME = 'controller'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.params = declare_system_parameters(self)
        self.kind = declare_validated(self, 'controller', 'dfl', "control law: 'dfl' (Sect. "
                                      "4.6), 'hierarchical' (4.5) or 'sfl' (planar, 4.6.4)",
                                      'choice', choices=CONTROLLERS, read_only=True)
        self.output = declare_validated(self, 'output', 'a', "flat output: 'a' (l, phi, delta, "
                                        "f_L, psi), 'b' (theta_A for f_L), 'c' (passive), "
                                        "'fixed', 'planar'", 'choice',
                                        choices=('a', 'b', 'c', 'fixed', 'planar'),
                                        read_only=True)
        if self.output not in OUTPUTS_OF[self.kind]:
            raise ParameterError('output', self.output, f'controller {self.kind!r} supports '
                                 f'outputs {list(OUTPUTS_OF[self.kind])}')
        self.rate_hz = declare_validated(
            self, 'rate_hz', 100.0, 'largest control rate (steps follow the estimates; dt '
            'about 1/rate_hz)', 'Hz', min=1.0, max=1000.0, read_only=True)
        self.transition_s = declare_validated(
            self, 'transition_duration_s', 3.0, 'duration of the smooth transition to a '
            'setpoint', 's', min=0.05, max=600.0, read_only=True)
        self.hold_s = declare_validated(
            self, 'stale_hold_s', 0.5, 'while disarmed: how long the pre-arm hold streams '
            'without a fresh estimate before the node stops commanding (in the air the safe '
            'hold never stops)', 's', min=0.0, max=10.0, read_only=True)
        self.blend_s = declare_validated(
            self, 'safe_hold.blend_s', 0.5, 'blend of the safe hold from the last command to '
            'the hold thrust and winch force', 's', min=0.0, max=10.0, read_only=True)
        timeouts = {name: declare_validated(
            self, f'stale_timeout.{name}_s', default, f'age after which {name} is stale', 's',
            min=1e-3, max=60.0, read_only=True)
            for name, default in (('estimate', 0.1), ('platform', 0.5),
                                  ('platform_accel', 0.5))}
        self._accel_stale = Staleness(timeouts['platform_accel'])
        self.hold_until_armed = declare_validated(
            self, 'hold_until_armed', True, 'while mavlink/armed is false, stream the hold '
            'command (hover thrust, zero rates, zero winch force) instead of tracking; '
            'tracking starts on arming', 'bool', read_only=True)
        self.platform_required = declare_validated(
            self, 'platform_required', True, 'command only with fresh platform/odom (false: '
            'a platform at rest at the origin until the first one)', 'bool', read_only=True)
        self.horizon_s = declare_validated(
            self, 'feasibility.horizon_s', 120.0, 'longest stretch of a new reference that is '
            'checked', 's', min=0.0, max=3600.0, read_only=True)
        self.check_dt_s = declare_validated(
            self, 'feasibility.dt_s', 0.02, 'sampling period of the feasibility check', 's',
            min=1e-3, max=1.0, read_only=True)
        self.base_frame_id = declare_validated(
            self, 'base_frame_id', 'base_link', 'frame_id of the commands (FLU body)', 'frame',
            rule=_valid_frame, rule_text='must be a non-empty frame name', read_only=True)
        diagnostics_period_s = declare_validated(
            self, 'diagnostics_period_s', 1.0, 'period of the /diagnostics status', 's',
            min=0.01, max=60.0, read_only=True)
        self.controller = self._make_controller()
        # The hierarchical controller owns the reference's map already; build it only once.
        flatness = getattr(self.controller, 'flatness_map', None)
        if flatness is None:
            flatness = FlatnessMap(self.params, self.output)
        config = SupervisorConfig(
            rate_hz=self.rate_hz, estimate_timeout_s=timeouts['estimate'],
            platform_timeout_s=timeouts['platform'], platform_required=self.platform_required,
            hold_until_armed=self.hold_until_armed, stale_hold_s=self.hold_s,
            safe_hold_blend_s=self.blend_s,
            reference=ReferenceConfig(transition_duration_s=self.transition_s,
                                      feasibility_horizon_s=self.horizon_s,
                                      feasibility_dt_s=self.check_dt_s))
        self.supervisor = ControlSupervisor(self.params, self.controller, config, flatness)
        self.names = self.supervisor.names

        self._tethers: OrderedDict = OrderedDict()
        self._odoms: OrderedDict = OrderedDict()
        self._health: deque = deque(maxlen=_HEALTH_DEPTH)
        self._accel_msg: AccelStamped | None = None
        self._malformed = {'tether/state': 0, 'vehicle/odom': 0, 'platform/odom': 0,
                           'platform/accel': 0, 'reference/setpoint': 0,
                           'reference/trajectory': 0, 'estimator/health': 0}
        self._armed: bool | None = None
        self._rejected_reported = 0
        self._step_rate = RateMeter()
        self._step_ms = math.nan
        self._max_step_ms = 0.0

        self._rates_pub = self.create_publisher(TwistStamped, 'cmd/body_rate_thrust', COMMAND)
        self._wrench_pub = self.create_publisher(WrenchStamped, 'cmd/wrench', COMMAND)
        self._winch_pub = self.create_publisher(JointState, 'winch/command', COMMAND)
        self._compensator_pub = self.create_publisher(JointState, 'controller/compensator',
                                                      COMMAND)
        self._reference_pub = self.create_publisher(JointState, 'controller/reference', SENSOR)
        self._error_pub = self.create_publisher(JointState, 'controller/error', SENSOR)
        self.create_subscription(JointState, 'tether/state', self._on_tether, SENSOR)
        self.create_subscription(Odometry, 'vehicle/odom', self._on_vehicle, SENSOR)
        self.create_subscription(DiagnosticArray, 'estimator/health', self._on_health, LATCHED)
        self.create_subscription(Odometry, 'platform/odom', self._on_platform, SENSOR)
        self.create_subscription(AccelStamped, 'platform/accel', self._on_platform_accel,
                                 SENSOR)
        self.create_subscription(JointState, 'reference/setpoint', self._on_setpoint, COMMAND)
        self.create_subscription(JointTrajectory, 'reference/trajectory', self._on_trajectory,
                                 COMMAND)
        self.create_subscription(Bool, 'mavlink/armed', self._on_armed, LATCHED)
        self.create_service(SetBool, 'controller/engage', self._on_engage)
        self.create_timer(_WATCHDOG_PERIOD_S, self._watchdog)
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(),
                                                 hardware_id='controller',
                                                 period_s=diagnostics_period_s)
        self._diagnostics.add('control', self._control_status)
        self._diagnostics.add('inputs', self._inputs_status)

    # --- parameters ----------------------------------------------------------------------

    def _make_controller(self):
        torque_max = declare_validated(self, 'limits.torque_max_nm', 2.0, 'per-axis bound of '
                                       'the body torque (torque model, hold)', 'N m',
                                       min=1e-3, max=100.0, read_only=True)
        poles = {name: list(declare_validated(
            self, f'poles.{name}', DEFAULT_POLES[degree], f'DFL error poles of {name} '
            f'(relative degree {degree}, (4.56))', '1/s', rule=_left_half_plane(degree),
            rule_text=f'must be {degree} finite values < 0 (left half-plane)', read_only=True))
            for name, degree in RELATIVE_DEGREES.items()}
        rotation_model = declare_validated(
            self, 'rotation_model', 'rate', "DFL rotational input: 'rate' (PX4 rate loop "
            "omega' = K_w (omega_cmd - omega)) or 'torque' (rigid body)", 'choice',
            choices=ROTATION_MODELS, read_only=True)
        bandwidth = list(declare_validated(
            self, 'rate_loop_bandwidth_rad_s', [20.0, 20.0, 10.0], 'diagonal of K_w, the '
            "autopilot's rate-loop bandwidth (roll, pitch, yaw)", 'rad/s',
            rule=_positive_triple, rule_text='must be 3 finite values > 0', read_only=True))
        defaults = HierarchicalGains()
        hc = {name: list(declare_validated(
            self, f'hierarchical.{name}', list(getattr(defaults, name)), f'HC gain {name} '
            '((4.34), (4.40), (4.41))', unit, rule=_positive_triple,
            rule_text='must be 3 finite values > 0', read_only=True))
            for name, unit in (('kp_q', '1/s^2'), ('kd_q', '1/s'), ('kp_attitude', '1/s^2'),
                               ('kd_attitude', '1/s'), ('k_rate', '1/s'))}
        sfl = {name: list(declare_validated(
            self, f'sfl.poles_{name}', default, f'SFL^b_r error poles of {name}', '1/s',
            rule=_left_half_plane(2), rule_text='must be 2 finite values < 0 (left '
            'half-plane)', read_only=True))
            for name, default in (('elevation', [-4.0, -6.0]), ('thrust_angle', [-8.0, -12.0]))}
        params = self.params
        try:
            if self.kind == 'dfl':
                names = OUTPUT_SETS[self.output]
                return DflController(
                    params, self.output, PoleGains({name: poles[name] for name in names}),
                    rotation_model=rotation_model, rate_loop_bandwidth_rad_s=bandwidth,
                    limits=DflLimits.from_params(params, torque_max_nm=torque_max))
            if self.kind == 'hierarchical':
                return HierarchicalController(
                    params, self.output, HierarchicalGains(**hc),
                    HierarchicalLimits.from_params(params, torque_max_nm=torque_max))
            (e1, e2), (t1, t2) = sfl['elevation'], sfl['thrust_angle']
            gains = PlanarSflGains(kp_elevation=e1 * e2, kd_elevation=-(e1 + e2),
                                   kp_thrust_angle=t1 * t2, kd_thrust_angle=-(t1 + t2))
            return PlanarSflController(params, gains,
                                       PlanarSflLimits.from_params(params,
                                                                   torque_max_nm=torque_max))
        except ValueError as exc:
            raise ParameterError(f'controller/output ({self.kind}, {self.output})',
                                 f'actuator.mode={params.actuator.mode}', str(exc)) from exc

    # --- estimate and platform -------------------------------------------------------------

    def _remember(self, store: OrderedDict, msg) -> None:
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        store[key] = msg
        while len(store) > _PAIRING_DEPTH:
            store.popitem(last=False)
        self._pair()

    def _on_tether(self, msg: JointState) -> None:
        self._remember(self._tethers, msg)

    def _on_vehicle(self, msg: Odometry) -> None:
        self._remember(self._odoms, msg)

    def _pair(self) -> None:
        """Use the newest stamp present in both topics (one estimate of the estimator)."""
        common = [key for key in self._tethers if key in self._odoms]
        if not common:
            return
        key = max(common)
        tether, odom = self._tethers.pop(key), self._odoms.pop(key)
        for store in (self._tethers, self._odoms):
            for old in [k for k in store if k < key]:
                del store[old]
        stamp_s = key[0] + key[1] * 1e-9
        try:
            state, link_force = tether_state_from_msgs(tether, odom)
        except (MalformedMessage, ValueError) as exc:
            topic = 'vehicle/odom' if 'odom' in str(exc) else 'tether/state'
            self._malformed[topic] += 1
            self.get_logger().warn(f'malformed estimate dropped: {exc}',
                                   throttle_duration_sec=5.0)
            return
        estimate = StateEstimate(stamp_s, state, link_force, self._degraded_by_at(stamp_s))
        self._update_armed_view()
        started = time.perf_counter()
        output = self.supervisor.on_estimate(time.monotonic(), estimate)
        self._publish(output, started)

    def _on_health(self, msg: DiagnosticArray) -> None:
        try:
            stamp_s, quality, degraded_by = health_from_msg(msg)
        except MalformedMessage as exc:
            self._malformed['estimator/health'] += 1
            self.get_logger().warn(f'malformed estimator/health dropped: {exc}',
                                   throttle_duration_sec=5.0)
            return
        if quality == 'withheld' and not degraded_by:
            degraded_by = ('withheld',)
        self._health.append((stamp_s, degraded_by))

    def _degraded_by_at(self, stamp_s: float) -> tuple[str, ...]:
        """Why the estimate at ``stamp_s`` is degraded (the health change before it), or ()."""
        latest = None
        for changed_s, degraded_by in self._health:
            if changed_s <= stamp_s and (latest is None or changed_s >= latest[0]):
                latest = (changed_s, degraded_by)
        return () if latest is None else latest[1]

    def _on_platform(self, msg: Odometry) -> None:
        try:
            accel = self._accel_msg if self._accel_stale.level() == OK else None
            platform = platform_state_from_msgs(msg, accel)
        except (MalformedMessage, ValueError) as exc:
            self._malformed['platform/odom'] += 1
            self.get_logger().warn(f'malformed platform/odom dropped: {exc}',
                                   throttle_duration_sec=5.0)
            return
        self.supervisor.on_platform(time.monotonic(), platform)

    def _on_platform_accel(self, msg: AccelStamped) -> None:
        a = msg.accel
        components = (a.linear.x, a.linear.y, a.linear.z, a.angular.x, a.angular.y, a.angular.z)
        if not all(math.isfinite(v) for v in components):
            self._malformed['platform/accel'] += 1
            return
        self._accel_msg = msg
        self._accel_stale.mark()

    def _on_armed(self, msg: Bool) -> None:
        armed = bool(msg.data)
        if armed != self._armed:
            self.get_logger().info(f'mavlink/armed: {armed}')
        self._armed = armed
        self.supervisor.armed = armed

    def _update_armed_view(self) -> None:
        """Before the first ``mavlink/armed``: disarmed if the topic has a publisher."""
        if self._armed is None:
            # An autopilot link exists but its latched state has not arrived yet (discovery
            # on a loaded machine lags): disarmed until it says otherwise. No publisher at
            # all: no autopilot state is known (a bench set-up), so track.
            self.supervisor.armed = self.count_publishers('mavlink/armed') == 0

    # --- references and engage -------------------------------------------------------------

    def _decided(self, what: str, decision: Decision, accepted: str) -> None:
        if decision.accepted:
            self.get_logger().info(accepted)
        else:
            self.get_logger().error(f'rejected {what}: {decision.reason}; the previous '
                                    'reference is kept')

    def _on_setpoint(self, msg: JointState) -> None:
        what = 'reference/setpoint'
        try:
            values = setpoint_from_msg(msg, self.names)
        except MalformedMessage as exc:
            self._malformed[what] += 1
            self._decided(what, self.supervisor.reference.reject(what, f'malformed: {exc}'), '')
            return
        self._decided(what, self.supervisor.setpoint(values),
                      f'setpoint accepted: {dict(zip(msg.name, msg.position))}')

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        what = 'reference/trajectory'
        try:
            joints, times, values = waypoints_from_msg(msg, self.names)
        except MalformedMessage as exc:
            self._malformed[what] += 1
            self._decided(what, self.supervisor.reference.reject(what, f'malformed: {exc}'), '')
            return
        decision = self.supervisor.trajectory(joints, times, values,
                                              stamp_to_seconds(msg.header.stamp))
        self._decided(what, decision, f'trajectory accepted: {len(msg.points)} points over '
                      f'{times[-1] - times[0]:.3g} s (from the first point)')

    def _on_engage(self, request: SetBool.Request,
                   response: SetBool.Response) -> SetBool.Response:
        if not request.data:
            was = self.supervisor.disengage()
            response.success, response.message = True, (
                'disengaged: nothing is commanded' if was else 'was not engaged')
        else:
            self._update_armed_view()
            response.success, response.message = self.supervisor.engage(time.monotonic())
        self._log_events()
        return response

    # --- the step --------------------------------------------------------------------------

    def _watchdog(self) -> None:
        """Step without a new estimate: hold streams and the stale logic (supervisor)."""
        self._update_armed_view()
        started = time.perf_counter()
        self._publish(self.supervisor.on_watchdog(time.monotonic()), started)

    def _publish(self, output: SupervisorOutput | None, started_s: float) -> None:
        """Publish a step's command (and, tracking, the reference and error); log events."""
        if output is not None:
            if output.mode in LAW_MODES:
                self._step_ms = 1e3 * (time.perf_counter() - started_s)
                self._max_step_ms = max(self._max_step_ms, self._step_ms)
                self._step_rate.tick()
            command, stamp = output.command, seconds_to_stamp(output.stamp_s)
            self._rates_pub.publish(body_rate_thrust(stamp, command.body_rates_flu,
                                                     command.thrust_n, self.base_frame_id))
            self._wrench_pub.publish(wrench(stamp, command.thrust_n, command.torque_flu_nm,
                                            self.base_frame_id))
            winch = command.winch_force_n
            if winch is not None and self.params.actuator.mode == 'active':
                self._winch_pub.publish(winch_command(stamp, winch))
            self._compensator_pub.publish(compensator_joint_state(
                stamp, command.thrust_n, command.thrust_rate_n_s,
                0.0 if winch is None else winch,
                0.0 if winch is None else command.winch_force_rate_n_s))
            if output.mode in LAW_MODES:
                self._reference_pub.publish(joint_state(stamp, self.names,
                                                        position=output.reference[0],
                                                        velocity=output.reference[1]))
                self._error_pub.publish(joint_state(stamp, self.names, position=output.error,
                                                    velocity=output.error_rate))
        self._log_events()

    def _log_events(self) -> None:
        log = self.get_logger()
        for event in self.supervisor.drain_events():
            # rclpy binds a severity to each call site: one call per level.
            if event.level == 'info':
                log.info(event.text)
            elif event.level == 'warn':
                log.warn(event.text)
            else:
                log.error(event.text)

    # --- diagnostics ---------------------------------------------------------------------

    def _control_status(self) -> tuple[int, str, Mapping[str, Any]]:
        sup, reference = self.supervisor, self.supervisor.reference
        new_rejections = reference.rejected - self._rejected_reported
        self._rejected_reported = reference.rejected
        law = sup.last_law_command
        command_status = 'none' if sup.last_command is None else sup.last_command.status
        values = {'controller': self.kind, 'output': self.output, 'engaged': sup.engaged,
                  'mode': sup.mode.value, 'reason': sup.reason,
                  'command_status': command_status, 'reference_source': reference.source,
                  'rate_hz': self._step_rate.rate_hz(), 'dt_s': sup.dt_s,
                  'watchdog_steps': sup.watchdog_steps, 'step_time_ms': self._step_ms,
                  'max_step_time_ms': self._max_step_ms,
                  'singularity_margin': math.nan if law is None else law.singularity_margin,
                  'accepted_references': reference.accepted,
                  'rejected_references': reference.rejected,
                  'last_rejection': reference.last_rejection}
        mode = sup.mode
        if mode is Mode.SAFE_HOLD:
            return ERROR, f'safe_hold: {sup.reason}', values
        if mode is Mode.DISENGAGED and sup.reason not in _QUIET_REASONS:
            return ERROR, f'stopped: {sup.reason}', values
        if mode in LAW_MODES and command_status == 'singularity_hold':
            return ERROR, 'singularity hold (re-engage to leave a DFL hold)', values
        if mode is Mode.DEGRADED:
            return WARN, f'degraded: {sup.reason}', values
        if new_rejections:
            return WARN, f'{new_rejections} reference(s) rejected: {reference.last_rejection}', \
                values
        if mode in LAW_MODES and command_status == 'saturated':
            return WARN, 'saturated', values
        return OK, mode.value, values

    def _inputs_status(self) -> tuple[int, str, Mapping[str, Any]]:
        now = time.monotonic()
        sup = self.supervisor
        values: dict[str, Any] = {'estimate_age_s': sup.estimate_age_s(now),
                                  'platform_age_s': sup.platform_age_s(now),
                                  'platform_accel_age_s': self._accel_stale.age_s()}
        values.update({f'malformed_{topic}': n for topic, n in self._malformed.items()})
        reason = sup.stale_reason(now)
        if reason:
            return STALE, reason, values
        return OK, 'ok', values


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``controller``."""
    run_node(ControllerNode, args)


if __name__ == '__main__':
    main()
