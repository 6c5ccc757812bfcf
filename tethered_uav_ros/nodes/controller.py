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

Inputs: the estimate is one ``tether/state`` (``q``, ``q'``, ``f_L``, the attitude and the body
rates: :func:`~tethered_uav_ros.nodes.conversions.tether_state_from_msg`; one subscription
and one callback per estimate, issue 10), flagged degraded by the latest ``estimator/health``
change stamped at or before it (nominal without one); the platform is ``platform/odom`` +
``platform/accel`` (while fresh); ``mavlink/armed`` is the autopilot's armed state (before its
first message: disarmed if some node publishes the topic, armed if none does, a bench set-up).

Triggering: the callback that completes a new estimate runs the supervisor's step (at most
``rate_hz``, module doc of the supervisor), so every command follows its estimate with no timer
wait and carries its header stamp unchanged; a watchdog timer at 20 Hz steps only once the
estimate is stale (``stale_timeout.estimate_s``): the safe hold and its stream. Modes, the
pre-arm hold, the safe hold and the resume are those of the supervisor (docs/nodes.md). In
``DISENGAGED`` nothing is published; in the hold modes the command topics and
``controller/compensator``; in ``TRACKING`` and ``DEGRADED`` also ``controller/reference`` and
``controller/error``.

Parameters: the specs of :class:`ControllerSettings` (read-only), :class:`ControllerTuning`,
:class:`DflPoles` / :class:`SflPoles` of the configured law, ``link.force_min`` /
``link.force_max`` and ``stamp_limits.*`` (tunable, applied at the next step with the law's
compensator kept: bumpless), :class:`HierarchicalSettings` (read-only); ``--help`` lists them.
Inputs with a stamp implausibly far from their receive time are dropped and counted
(``stamp_limits``). ``/diagnostics`` reports the law's backend (``compiled`` generated C code,
``interpreted`` CasADi, or ``numpy``) and why.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Any, Mapping

from builtin_interfaces.msg import Time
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
from tethered_uav_ros.control.extended_model import OUTPUT_SETS
from tethered_uav_ros.control.hierarchical import (HierarchicalController, HierarchicalGains,
                                                   HierarchicalLimits)
from tethered_uav_ros.control.planar_sfl import (PlanarSflController, PlanarSflGains,
                                                 PlanarSflLimits)
from tethered_uav_ros.control.reference_manager import Decision, ReferenceConfig
from tethered_uav_ros.control.supervisor import (LAW_MODES, ControlSupervisor, Mode,
                                                 StateEstimate, SupervisorConfig,
                                                 SupervisorOutput)
from tethered_uav_ros.core.flatness import FlatnessMap
from tethered_uav_ros.core.health import DiagnosticsSettings, LogThrottle, StampLimits
from tethered_uav_ros.core.specs import FRAME_NAME, check_fields, param, require, vector
from tethered_uav_ros.nodes.conversions import (
    body_rate_thrust, compensator_joint_state, health_from_msg,
    platform_state_from_msgs, setpoint_from_msg, tether_state_from_msg, waypoints_from_msg,
    winch_command, wrench)
from tethered_uav_ros.ros.diagnostics import (ERROR, OK, STALE, WARN, DiagnosticsPublisher,
                                              RateMeter, Staleness, StartupReport)
from tethered_uav_ros.ros.messages import (MalformedMessage, StampCheck, joint_state,
                                           seconds_to_stamp, stamp_to_seconds)
from tethered_uav_ros.ros.parameters import (ParameterError, config_entries, declare_config,
                                             declare_system_parameters, system_entries)
from tethered_uav_ros.ros.process import run_node
from tethered_uav_ros.ros.qos import COMMAND, LATCHED, SENSOR

CONTROLLERS = ('dfl', 'hierarchical', 'sfl')
OUTPUTS_OF = {'dfl': ('a', 'b', 'c', 'fixed'), 'hierarchical': ('a', 'b', 'c'),
              'sfl': ('planar',)}
ROTATION_MODELS = ('rate', 'torque')
#: System parameters the controller applies at run time (the reference's bounds, the hold).
LIVE_SYSTEM_NAMES = ('link.force_min', 'link.force_max')
#: estimator/health changes kept to flag the estimates stamped after each.
_HEALTH_DEPTH = 8
#: Watchdog period [s]: half the bridge's default command_timeout_s (0.1 s), so the command
#: stream never pauses long enough to be called stale while the estimate is fresh.
_WATCHDOG_PERIOD_S = 0.05
#: Reasons of DISENGAGED that are no failure.
_QUIET_REASONS = ('not engaged', 'disengaged by request')
_POLES_4 = vector(4, below=0.0)
_POLES_2 = vector(2, below=0.0)
_POSITIVE_3 = vector(3, above=0.0)
_STABLE = 'left half-plane: a stable error'
_RESTART = 'read-only: the hierarchical law caches its gains, restart to change them'


@dataclass(frozen=True)
class ControllerSettings:
    """The controller node's structure and timing (read-only: they need a restart)."""

    controller: str = param('dfl', description="control law: 'dfl' (Sect. 4.6), "
                            "'hierarchical' (4.5) or 'sfl' (planar, 4.6.4)", unit='choice',
                            choices=CONTROLLERS)
    output: str = param('a', description="flat output: 'a' (l, phi, delta, f_L, psi), 'b' "
                        "(theta_A for f_L), 'c' (passive), 'fixed', 'planar'", unit='choice',
                        choices=('a', 'b', 'c', 'fixed', 'planar'))
    rotation_model: str = param('rate', description="DFL rotational input: 'rate' (PX4 rate "
                                "loop omega' = K_w (omega_cmd - omega)) or 'torque' (rigid "
                                'body)', unit='choice', choices=ROTATION_MODELS)
    rate_loop_bandwidth_rad_s: tuple = param(
        (20.0, 20.0, 10.0), description="diagonal of K_w, the autopilot's rate-loop "
        'bandwidth (roll, pitch, yaw)', unit='rad/s', rules=(_POSITIVE_3,))
    rate_hz: float = param(100.0, description='largest control rate (steps follow the '
                           'estimates; dt about 1/rate_hz)', unit='Hz', min=1.0, max=1000.0)
    step_every_estimate: bool = param(False, description='step on every new estimate, without '
                                      'the rate_hz bound (control on every IMU sample with '
                                      'the estimator\'s publish_every_imu_sample); rate_hz '
                                      'then only starts dt', unit='bool')
    hold_until_armed: bool = param(True, description='while mavlink/armed is false, stream the '
                                   'hold command (hover thrust, zero rates, zero winch force) '
                                   'instead of tracking; tracking starts on arming',
                                   unit='bool')
    platform_required: bool = param(True, description='command only with fresh platform/odom '
                                    '(false: a platform at rest at the origin until the first '
                                    'one)', unit='bool')
    feasibility_horizon_s: float = param(120.0, description='longest stretch of a new '
                                         'reference that is checked', unit='s', min=0.0,
                                         max=3600.0, name='feasibility.horizon_s')
    feasibility_dt_s: float = param(0.02, description='sampling period of the feasibility '
                                    'check', unit='s', min=1e-3, max=1.0,
                                    name='feasibility.dt_s')
    base_frame_id: str = param('base_link', description='frame_id of the commands (FLU body)',
                               unit='frame name', rules=(FRAME_NAME,))

    def __post_init__(self) -> None:
        check_fields(self)
        require(self.output in OUTPUTS_OF[self.controller], 'output', self.output,
                f'controller {self.controller!r} supports outputs '
                f'{list(OUTPUTS_OF[self.controller])}')


@dataclass(frozen=True)
class ControllerTuning:
    """What may change in flight: timeouts, holds, transitions and the torque bound."""

    transition_duration_s: float = param(3.0, description='duration of the smooth transition '
                                         'to a setpoint (and of the ramp-in and the rebase)',
                                         unit='s', min=0.05, max=600.0, tunable=True)
    stale_hold_s: float = param(0.5, description='while disarmed: how long the pre-arm hold '
                                'streams without a fresh estimate before the node stops '
                                'commanding (in the air the safe hold never stops)', unit='s',
                                min=0.0, max=10.0, tunable=True)
    safe_hold_blend_s: float = param(0.5, description='blend of the safe hold from the last '
                                     'command to the hold thrust and winch force', unit='s',
                                     min=0.0, max=10.0, name='safe_hold.blend_s', tunable=True)
    estimate_timeout_s: float = param(0.1, description='age after which the estimate is stale '
                                      '(safe hold)', unit='s', min=1e-3, max=60.0,
                                      name='stale_timeout.estimate_s', tunable=True)
    platform_timeout_s: float = param(0.5, description='age after which platform/odom is '
                                      'stale', unit='s', min=1e-3, max=60.0,
                                      name='stale_timeout.platform_s', tunable=True)
    platform_accel_timeout_s: float = param(0.5, description='age after which platform/accel '
                                            'is stale (then not used)', unit='s', min=1e-3,
                                            max=60.0, name='stale_timeout.platform_accel_s',
                                            tunable=True)
    torque_max_nm: float = param(2.0, description='per-axis bound of the body torque (torque '
                                 'model, hold)', unit='N m', min=1e-3, max=100.0,
                                 name='limits.torque_max_nm', tunable=True)
    monitor_rate_hz: float = param(10.0, description='rate of controller/reference and '
                                   'controller/error while tracking (decimated: the error is '
                                   'computed only for a published step); 0 = every step',
                                   unit='Hz', min=0.0, max=1000.0, tunable=True)

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class DflPoles:
    """Error poles of DFL (4.56), one set per output channel (``poles.<channel>``)."""

    link_length: tuple = param((-4.0, -5.0, -6.0, -7.0), description='DFL error poles of '
                               'link_length (relative degree 4, (4.56))', unit='1/s',
                               rules=(_POLES_4,), note=_STABLE, tunable=True)
    elevation: tuple = param((-4.0, -5.0, -6.0, -7.0), description='DFL error poles of '
                             'elevation (relative degree 4, (4.56))', unit='1/s',
                             rules=(_POLES_4,), note=_STABLE, tunable=True)
    azimuth: tuple = param((-4.0, -5.0, -6.0, -7.0), description='DFL error poles of azimuth '
                           '(relative degree 4, (4.56))', unit='1/s', rules=(_POLES_4,),
                           tunable=True)
    link_force: tuple = param((-4.0, -6.0), description='DFL error poles of link_force '
                              '(relative degree 2, (4.56))', unit='1/s', rules=(_POLES_2,),
                              tunable=True)
    thrust_angle: tuple = param((-4.0, -6.0), description='DFL error poles of thrust_angle '
                                '(relative degree 2, (4.56))', unit='1/s', rules=(_POLES_2,),
                                tunable=True)
    yaw: tuple = param((-4.0, -6.0), description='DFL error poles of yaw (relative degree 2, '
                       '(4.56))', unit='1/s', rules=(_POLES_2,), note=_STABLE, tunable=True)

    def __post_init__(self) -> None:
        check_fields(self, 'poles.')

    def gains(self, names) -> PoleGains:
        """The :class:`PoleGains` of the output channels ``names``."""
        return PoleGains({name: getattr(self, name) for name in names})


_HC = HierarchicalGains()


@dataclass(frozen=True)
class HierarchicalSettings:
    """Gains of HC (4.34), (4.40), (4.41) (``hierarchical.<gain>``)."""

    kp_q: tuple = param(_HC.kp_q, description='HC gain kp_q ((4.34))', unit='1/s^2',
                        rules=(_POSITIVE_3,), note=_RESTART)
    kd_q: tuple = param(_HC.kd_q, description='HC gain kd_q ((4.34))', unit='1/s',
                        rules=(_POSITIVE_3,), note=_RESTART)
    kp_attitude: tuple = param(_HC.kp_attitude, description='HC gain kp_attitude ((4.41))',
                               unit='1/s^2', rules=(_POSITIVE_3,), note=_RESTART)
    kd_attitude: tuple = param(_HC.kd_attitude, description='HC gain kd_attitude ((4.41))',
                               unit='1/s', rules=(_POSITIVE_3,), note=_RESTART)
    k_rate: tuple = param(_HC.k_rate, description='HC gain k_rate ((4.40))', unit='1/s',
                          rules=(_POSITIVE_3,), note=_RESTART)

    def __post_init__(self) -> None:
        check_fields(self, 'hierarchical.')


@dataclass(frozen=True)
class SflPoles:
    """Error poles of SFL^b_r (``sfl.poles_<channel>``)."""

    poles_elevation: tuple = param((-4.0, -6.0), description='SFL^b_r error poles of '
                                   'elevation', unit='1/s', rules=(_POLES_2,), note=_STABLE,
                                   tunable=True)
    poles_thrust_angle: tuple = param((-8.0, -12.0), description='SFL^b_r error poles of '
                                      'thrust_angle', unit='1/s', rules=(_POLES_2,),
                                      note=_STABLE, tunable=True)

    def __post_init__(self) -> None:
        check_fields(self, 'sfl.')

    def gains(self) -> PlanarSflGains:
        """PD gains with these poles: ``K_P = p1 p2``, ``K_D = -(p1 + p2)``."""
        (e1, e2), (t1, t2) = self.poles_elevation, self.poles_thrust_angle
        return PlanarSflGains(kp_elevation=e1 * e2, kd_elevation=-(e1 + e2),
                              kp_thrust_angle=t1 * t2, kd_thrust_angle=-(t1 + t2))


#: Everything ``--help`` lists.
CONTROLLER_PARAMETERS = (
    system_entries(LIVE_SYSTEM_NAMES) + config_entries(ControllerSettings)
    + config_entries(ControllerTuning) + config_entries(DflPoles, 'poles.')
    + config_entries(HierarchicalSettings, 'hierarchical.') + config_entries(SflPoles, 'sfl.')
    + config_entries(StampLimits) + config_entries(DiagnosticsSettings))


class ControllerNode(Node):
    """Controllers of Table 4.4: estimate + reference -> thrust, body rates, winch force."""

    NODE_NAME = 'controller'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.params = declare_system_parameters(self, LIVE_SYSTEM_NAMES,
                                                apply=self._apply_system)
        self.settings = declare_config(self, ControllerSettings)
        self.kind, self.output = self.settings.controller, self.settings.output
        self.rate_hz = self.settings.rate_hz
        self.base_frame_id = self.settings.base_frame_id
        self.tuning = declare_config(self, ControllerTuning, apply=self._apply_tuning)
        self._accel_stale = Staleness(self.tuning.platform_accel_timeout_s)
        self.controller = self._make_controller()
        self._stamps = StampCheck(self, declare_config(self, StampLimits,
                                                       apply=self._apply_stamp_limits))
        diagnostics = declare_config(self, DiagnosticsSettings)
        # The hierarchical controller owns the reference's map already; build it only once.
        flatness = getattr(self.controller, 'flatness_map', None)
        if flatness is None:
            flatness = FlatnessMap(self.params, self.output)
        self.supervisor = ControlSupervisor(self.params, self.controller,
                                            self._supervisor_config(self.tuning), flatness)
        self.names = self.supervisor.names
        self._health: deque = deque(maxlen=_HEALTH_DEPTH)
        self._accel_msg: AccelStamped | None = None
        self._malformed = {'tether/state': 0, 'platform/odom': 0,
                           'platform/accel': 0, 'reference/setpoint': 0,
                           'reference/trajectory': 0, 'estimator/health': 0}
        self._armed: bool | None = None
        # One line per 5 s and topic, decided before the logger is called (LogThrottle).
        self._malformed_log = {topic: LogThrottle() for topic in self._malformed}
        self._rejected_reported = 0
        self._step_rate = RateMeter()
        self._monitor_stamp_s = -math.inf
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
                                                 period_s=diagnostics.diagnostics_period_s)
        self._diagnostics.add('control', self._control_status)
        self._diagnostics.add('inputs', self._inputs_status)
        law = f'{self.kind} output {self.output}'
        if self.kind == 'dfl':
            law += f' ({self.settings.rotation_model} model)'
        self.startup = StartupReport(
            self, f'{law} at up to {self.rate_hz:g} Hz, {self._backend()[0]} backend',
            ['tether/state']
            + (['platform/odom'] if self.settings.platform_required else []),
            self._diagnostics)

    # --- parameters ----------------------------------------------------------------------

    def _make_controller(self):
        """Declare the law's gains (tunable for the configured law) and build it."""
        kind, params = self.kind, self.params
        dfl = declare_config(self, DflPoles, prefix='poles.',
                             apply=self._apply_dfl_poles if kind == 'dfl' else None)
        hc = declare_config(self, HierarchicalSettings, prefix='hierarchical.')
        sfl = declare_config(self, SflPoles, prefix='sfl.',
                             apply=self._apply_sfl_poles if kind == 'sfl' else None)
        torque_max = self.tuning.torque_max_nm
        try:
            if kind == 'dfl':
                return DflController(
                    params, self.output, dfl.gains(OUTPUT_SETS[self.output]),
                    rotation_model=self.settings.rotation_model,
                    rate_loop_bandwidth_rad_s=self.settings.rate_loop_bandwidth_rad_s,
                    limits=DflLimits.from_params(params, torque_max_nm=torque_max))
            if kind == 'hierarchical':
                gains = HierarchicalGains(kp_q=hc.kp_q, kd_q=hc.kd_q, kp_attitude=hc.kp_attitude,
                                          kd_attitude=hc.kd_attitude, k_rate=hc.k_rate)
                return HierarchicalController(
                    params, self.output, gains,
                    HierarchicalLimits.from_params(params, torque_max_nm=torque_max))
            return PlanarSflController(params, sfl.gains(),
                                       PlanarSflLimits.from_params(params,
                                                                   torque_max_nm=torque_max))
        except ValueError as exc:
            raise ParameterError(f'controller/output ({kind}, {self.output})',
                                 f'actuator.mode={params.actuator.mode}', str(exc)) from exc

    def _supervisor_config(self, tuning: ControllerTuning) -> SupervisorConfig:
        settings = self.settings
        return SupervisorConfig(
            rate_hz=settings.rate_hz, estimate_timeout_s=tuning.estimate_timeout_s,
            platform_timeout_s=tuning.platform_timeout_s,
            platform_required=settings.platform_required,
            hold_until_armed=settings.hold_until_armed, stale_hold_s=tuning.stale_hold_s,
            safe_hold_blend_s=tuning.safe_hold_blend_s,
            every_estimate=settings.step_every_estimate,
            reference=ReferenceConfig(transition_duration_s=tuning.transition_duration_s,
                                      feasibility_horizon_s=settings.feasibility_horizon_s,
                                      feasibility_dt_s=settings.feasibility_dt_s))

    # --- live tuning (docs/node_infrastructure.md): each takes effect at the next step -----

    def _tuned(self, what: str) -> None:
        self.get_logger().info(f'{self.get_name()}: {what} changed at run time: in force from '
                               'the next step')

    def _apply_dfl_poles(self, poles: DflPoles) -> None:
        # The compensator state (f_R, f_R', taubar_W, ...) is kept: the command changes only
        # by what the new gains make of the same errors (bumpless; test_live_parameters).
        self.controller.gains = poles.gains(self.controller.output_names)
        self._tuned('poles.*')

    def _apply_sfl_poles(self, poles: SflPoles) -> None:
        self.controller.gains = poles.gains()
        self._tuned('sfl.poles_*')

    def _apply_tuning(self, tuning: ControllerTuning) -> None:
        self.tuning = tuning
        self.supervisor.configure(self._supervisor_config(tuning))
        self._accel_stale.timeout_s = tuning.platform_accel_timeout_s
        limits = self.controller.limits
        if limits.torque_max_nm != tuning.torque_max_nm:
            self.controller.limits = replace(limits, torque_max_nm=tuning.torque_max_nm)
        self._tuned('timeouts, holds, transitions or limits.torque_max_nm')

    def _apply_system(self, params) -> None:
        self.params = params
        self.supervisor.set_link_force_bounds(params)
        self._tuned('link.force_min / link.force_max')

    def _apply_stamp_limits(self, limits: StampLimits) -> None:
        self._stamps.limits = limits

    # --- estimate and platform -------------------------------------------------------------

    def _on_tether(self, msg: JointState) -> None:
        """One estimate: the supervisor's step on it (at most rate_hz), then the command."""
        self.startup.arrived('tether/state')
        if not self._stamps.plausible(msg.header.stamp, 'tether/state'):
            return
        try:
            state, link_force = tether_state_from_msg(msg)
        except (MalformedMessage, ValueError) as exc:
            self._malformed['tether/state'] += 1
            if self._malformed_log['tether/state'].due():
                self.get_logger().warn(f'malformed estimate dropped: {exc}')
            return
        stamp_s = stamp_to_seconds(msg.header.stamp)
        estimate = StateEstimate(stamp_s, state, link_force, self._degraded_by_at(stamp_s))
        self._update_armed_view()
        started = time.perf_counter()
        output = self.supervisor.on_estimate(time.monotonic(), estimate)
        # A step on this estimate carries its stamp unchanged (no float round trip): the
        # bridge matches the command to the IMU sample by it.
        self._publish(output, started, msg.header.stamp
                      if output is not None and output.stamp_s == stamp_s else None)

    def _on_health(self, msg: DiagnosticArray) -> None:
        try:
            stamp_s, quality, degraded_by = health_from_msg(msg)
        except MalformedMessage as exc:
            self._malformed['estimator/health'] += 1
            if self._malformed_log['estimator/health'].due():
                self.get_logger().warn(f'malformed estimator/health dropped: {exc}')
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
        self.startup.arrived('platform/odom')
        if not self._stamps.plausible(msg.header.stamp, 'platform/odom'):
            return
        try:
            accel = self._accel_msg if self._accel_stale.level() == OK else None
            platform = platform_state_from_msgs(msg, accel)
        except (MalformedMessage, ValueError) as exc:
            self._malformed['platform/odom'] += 1
            if self._malformed_log['platform/odom'].due():
                self.get_logger().warn(f'malformed platform/odom dropped: {exc}')
            return
        self.supervisor.on_platform(time.monotonic(), platform)

    def _on_platform_accel(self, msg: AccelStamped) -> None:
        a = msg.accel
        components = (a.linear.x, a.linear.y, a.linear.z, a.angular.x, a.angular.y, a.angular.z)
        if not all(math.isfinite(v) for v in components):
            self._malformed['platform/accel'] += 1
            return
        if not self._stamps.plausible(msg.header.stamp, 'platform/accel'):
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

    def _publish(self, output: SupervisorOutput | None, started_s: float,
                 stamp: Time | None = None) -> None:
        """Publish a step's command (and, tracking, the reference and error); log events.

        ``stamp``: the header stamp of the estimate the step used, copied into every header
        (else the stamp is rebuilt from ``output.stamp_s``).
        """
        if output is not None:
            if output.mode in LAW_MODES:
                self._step_ms = 1e3 * (time.perf_counter() - started_s)
                self._max_step_ms = max(self._max_step_ms, self._step_ms)
                self._step_rate.tick()
            command = output.command
            if stamp is None:
                stamp = seconds_to_stamp(output.stamp_s)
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
            if output.mode in LAW_MODES and self._monitor_due(output.stamp_s):
                self._reference_pub.publish(joint_state(stamp, self.names,
                                                        position=output.reference[0],
                                                        velocity=output.reference[1]))
                self._error_pub.publish(joint_state(stamp, self.names, position=output.error,
                                                    velocity=output.error_rate))
        self._log_events()

    def _monitor_due(self, stamp_s: float) -> bool:
        """Whether controller/reference and /error are due at ``stamp_s`` (monitor_rate_hz)."""
        rate_hz = self.tuning.monitor_rate_hz
        # On the estimate stamps, with a quarter period of slack as the estimator's schedule:
        # steps at exactly the rate with stamp jitter are all published.
        if rate_hz > 0.0 and stamp_s - self._monitor_stamp_s < 0.75 / rate_hz:
            return False
        self._monitor_stamp_s = stamp_s
        return True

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

    def _backend(self) -> tuple[str, str]:
        """How the law is evaluated: ``compiled`` / ``interpreted`` (DFL) or ``numpy``."""
        backend = getattr(self.controller, 'backend', None)
        if backend is None:
            return 'numpy', f'the {self.kind} law is numpy code (no generated kernel)'
        return backend, self.controller.backend_reason

    def _control_status(self) -> tuple[int, str, Mapping[str, Any]]:
        sup, reference = self.supervisor, self.supervisor.reference
        new_rejections = reference.rejected - self._rejected_reported
        self._rejected_reported = reference.rejected
        law = sup.last_law_command
        command_status = 'none' if sup.last_command is None else sup.last_command.status
        backend, backend_reason = self._backend()
        values = {'controller': self.kind, 'output': self.output, 'backend': backend,
                  'backend_reason': backend_reason, 'engaged': sup.engaged,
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
        if backend == 'interpreted':
            return WARN, f'{mode.value}; interpreted backend: {backend_reason}', values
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
        values.update(self._stamps.gate.counts())
        reason = sup.stale_reason(now)
        if reason:
            return STALE, reason, values
        return OK, 'ok', values


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``controller``."""
    run_node(ControllerNode, args, parameters=CONTROLLER_PARAMETERS)


if __name__ == '__main__':
    main()
