"""Node ``controller``: the controllers of Table 4.4 behind the reference and command topics.

A thin adapter on :class:`~tethered_uav_ros.control.supervisor.ControlSupervisor`, which holds
the modes, the engagement, ``dt``, the reference manager and the holds (ROS-free, shared with
the in-process runner). The node declares the parameters, converts the messages
(:mod:`tethered_uav_ros.nodes.conversions`), calls the supervisor with the receive time
(``time.monotonic``), publishes what it returns and reports on ``/diagnostics``. The control
law is one of

- ``controller: dfl``: :class:`~tethered_uav_ros.control.dfl.DflController`, output ``a``,
  ``b``, ``c`` or ``fixed`` (Sect. 4.6), rotation model ``rate`` (PX4's rate loop as
  ``omega' = K_w (omega_cmd - omega)``, the default) or ``torque``; with ``robust.enabled``
  the robust DFL (:class:`~tethered_uav_ros.control.robust.RobustDflController`: integral
  action, its own disturbance observer ``disturbance.*``, docs/robust_control.md);
- ``controller: hierarchical``: :class:`~tethered_uav_ros.control.hierarchical.
  HierarchicalController`, output ``a``, ``b`` or ``c`` (Sect. 4.5);
- ``controller: sfl``: :class:`~tethered_uav_ros.control.planar_sfl.PlanarSflController`,
  output ``planar`` (Sect. 4.6.4).

Inputs: the estimate is one ``tether/state`` (``q``, ``q'``, ``f_L``, the attitude and the body
rates: :func:`~tethered_uav_ros.nodes.conversions.tether_state_from_msg`; one subscription
and one callback per estimate, issue 10), flagged degraded by the latest ``estimator/health``
change stamped at or before it (nominal without one); the platform is ``platform/odom`` +
``platform/accel`` (while fresh); ``mavlink/armed`` is the autopilot's armed state (before its
first message: disarmed if some node publishes the topic, armed if none does, a bench set-up);
``mavlink/mode`` and the arrival of ``mavlink/imu/raw`` (not deserialized) tell whether the
autopilot takes the commands (OFFBOARD, stream younger than ``failsafe.stream_timeout_s``):
if not, the supervisor's ``FAILSAFE_HOLD`` (the winch at the failsafe link force).

Triggering: the callback that completes a new estimate runs the supervisor's step (at most
``rate_hz``, module doc of the supervisor), so every command follows its estimate with no timer
wait and carries its header stamp unchanged; a watchdog timer at 20 Hz steps only once the
estimate is stale (``stale_timeout.estimate_s``): the safe hold and its stream. Modes, the
pre-arm hold, the safe hold and the resume are those of the supervisor (docs/nodes.md). In
``DISENGAGED`` nothing is published; in the hold modes ``cmd/body_rate_thrust``,
``winch/command``, ``controller/compensator`` on every step and ``cmd/wrench`` (for users and
bags; no node reads it) at ``monitor_rate_hz``; in ``TRACKING`` and ``DEGRADED`` also
``controller/reference`` and ``controller/error`` at ``monitor_rate_hz``. Each publish costs
~0.6 ms of CPU, so a step publishes the three topics that drive the bridge, the winch and the
estimator, and the monitoring topics only when due.

The whole operation (``operation.enabled``, docs/operation.md): the supervisor hosts an
:class:`~tethered_uav_ros.control.operation_host.OperationHost` (take-off from the platform,
tethered flight, landing, landed detection from the estimate); the node adds ``imu/data`` in
(the accelerometer for the normal-force estimate), the services ``operation/take_off`` and
``operation/land`` and the latched ``operation/phase`` and ``operation/landed``.

Parameters: the specs of :class:`ControllerSettings` (read-only), :class:`ControllerTuning`,
:class:`DflPoles` / :class:`SflPoles` of the configured law, ``link.force_min`` /
``link.force_max`` and ``stamp_limits.*`` (tunable, applied at the next step with the law's
compensator kept: bumpless), the reference offsets
(:class:`~tethered_uav_ros.control.reference_manager.ReferenceOffsets`, tunable: checked by
the supervisor, moved C4), :class:`HierarchicalSettings` (read-only),
:class:`~tethered_uav_ros.control.robust.RobustDflConfig` (``robust.*``: integral poles and
thrust lag tunable) and :class:`~tethered_uav_ros.estimation.disturbance.
DisturbanceObserverConfig` (``disturbance.*``: ``eps_s`` and the force / thrust-scale split
tunable); ``--help`` lists them.
Where a parameter sets a field of the supervisor, the reference manager or the law's limits,
its spec is that field's (``shared``): the bound is written once, on the core.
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
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Bool, String
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

from tethered_uav_ros.control.base import ActuatorLimits, PoleGains
from tethered_uav_ros.control.dfl import DflController, DflLimits
from tethered_uav_ros.control.extended_model import OUTPUT_SETS
from tethered_uav_ros.control.operation import OperationConfig
from tethered_uav_ros.control.operation_host import OperationHost, OperationSettings
from tethered_uav_ros.control.hierarchical import (HierarchicalController, HierarchicalGains,
                                                   HierarchicalLimits)
from tethered_uav_ros.control.planar_sfl import (PlanarSflController, PlanarSflGains,
                                                 PlanarSflLimits)
from tethered_uav_ros.control.reference_manager import (Decision, ReferenceConfig,
                                                        ReferenceOffsets)
from tethered_uav_ros.control.robust import (RobustDflConfig, RobustDflController,
                                             check_observer_sampling, make_dfl_controller)
from tethered_uav_ros.control.supervisor import (LAW_MODES, ControlSupervisor, Mode,
                                                 StateEstimate, SupervisorConfig,
                                                 SupervisorOutput)
from tethered_uav_ros.core.errors import InvalidParameterError
from tethered_uav_ros.core.flatness import FlatnessMap
from tethered_uav_ros.core.health import DiagnosticsSettings, LogThrottle, StampLimits
from tethered_uav_ros.core.specs import (FRAME_NAME, check_fields, param, require, shared,
                                         vector)
from tethered_uav_ros.estimation.disturbance import DisturbanceObserverConfig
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
from tethered_uav_ros.ros.qos import COMMAND, LATCHED, LATCHED_EVENTS, SENSOR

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
#: Longest time from SIGINT / SIGTERM to the exit [s] (``run_node``'s ``stop_deadline_s``): a
#: fault flight's controller outlived the launcher's SIGINT and SIGTERM stages (10 s each)
#: and was SIGKILLed (status 137); within the first stage, the stacks show where it hung.
STOP_DEADLINE_S = 3.0
#: Reasons of DISENGAGED that are no failure.
_QUIET_REASONS = ('not engaged', 'disengaged by request')
_POLES_4 = vector(4, below=0.0)
_POLES_2 = vector(2, below=0.0)
_POSITIVE_3 = vector(3, above=0.0)
_STABLE = 'left half-plane: a stable error'


@dataclass(frozen=True)
class ControllerSettings:
    """The controller node's structure and timing (read-only: they need a restart).

    Fields of the supervisor and the reference manager take their specs from those core
    dataclasses (``shared``): each bound is written once, on the core field.
    """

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
    rate_hz: float = shared(SupervisorConfig, 'rate_hz')
    step_every_estimate: bool = shared(SupervisorConfig, 'every_estimate')
    hold_until_armed: bool = shared(SupervisorConfig, 'hold_until_armed')
    platform_required: bool = shared(SupervisorConfig, 'platform_required')
    feasibility_horizon_s: float = shared(ReferenceConfig, 'feasibility_horizon_s')
    feasibility_dt_s: float = shared(ReferenceConfig, 'feasibility_dt_s')
    feasibility_ahead_s: float = shared(ReferenceConfig, 'feasibility_ahead_s')
    feasibility_step_samples: int = shared(ReferenceConfig, 'feasibility_step_samples')
    base_frame_id: str = param('base_link', description='frame_id of the commands (FLU body)',
                               unit='frame name', rules=(FRAME_NAME,))

    def __post_init__(self) -> None:
        check_fields(self)
        require(self.output in OUTPUTS_OF[self.controller], 'output', self.output,
                f'controller {self.controller!r} supports outputs '
                f'{list(OUTPUTS_OF[self.controller])}')


@dataclass(frozen=True)
class ControllerTuning:
    """What may change in flight: timeouts, holds, transitions and the torque bound.

    Specs shared with :class:`SupervisorConfig`, :class:`ReferenceConfig` and
    :class:`~tethered_uav_ros.control.base.ActuatorLimits` where those own the value.
    """

    transition_duration_s: float = shared(ReferenceConfig, 'transition_duration_s')
    stale_hold_s: float = shared(SupervisorConfig, 'stale_hold_s')
    safe_hold_blend_s: float = shared(SupervisorConfig, 'safe_hold_blend_s')
    estimate_timeout_s: float = shared(SupervisorConfig, 'estimate_timeout_s')
    platform_timeout_s: float = shared(SupervisorConfig, 'platform_timeout_s')
    platform_accel_timeout_s: float = param(0.5, description='age after which platform/accel '
                                            'is stale (then not used)', unit='s', min=1e-3,
                                            max=60.0, name='stale_timeout.platform_accel_s',
                                            tunable=True)
    torque_max_nm: float = shared(ActuatorLimits, 'torque_max_nm')
    stream_timeout_s: float = shared(SupervisorConfig, 'stream_timeout_s')
    monitor_rate_hz: float = param(10.0, description='rate of controller/reference, '
                                   'controller/error (while tracking) and cmd/wrench '
                                   '(decimated: the error is computed only for a published '
                                   'step); 0 = every step',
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


@dataclass(frozen=True)
class HierarchicalSettings:
    """Gains of HC (4.34), (4.40), (4.41) (``hierarchical.<gain>``; specs of the core's)."""

    kp_q: tuple = shared(HierarchicalGains, 'kp_q')
    kd_q: tuple = shared(HierarchicalGains, 'kd_q')
    kp_attitude: tuple = shared(HierarchicalGains, 'kp_attitude')
    kd_attitude: tuple = shared(HierarchicalGains, 'kd_attitude')
    k_rate: tuple = shared(HierarchicalGains, 'k_rate')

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
    + config_entries(ControllerTuning) + config_entries(ReferenceOffsets)
    + config_entries(DflPoles, 'poles.')
    + config_entries(HierarchicalSettings, 'hierarchical.') + config_entries(SflPoles, 'sfl.')
    + config_entries(RobustDflConfig, 'robust.')
    + config_entries(DisturbanceObserverConfig, 'disturbance.')
    + config_entries(StampLimits) + config_entries(DiagnosticsSettings)
    + config_entries(OperationSettings, 'operation.')
    + config_entries(OperationConfig, 'operation.'))


class ControllerNode(Node):
    """Controllers of Table 4.4: estimate + reference -> thrust, body rates, winch force."""

    NODE_NAME = 'controller'
    #: The composed process that runs this node bounds its stop the same way (composition).
    STOP_DEADLINE_S = STOP_DEADLINE_S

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
        self.operation = self._make_operation()
        self.supervisor = ControlSupervisor(self.params, self.controller,
                                            self._supervisor_config(self.tuning), flatness,
                                            operation=self.operation)
        self.names = self.supervisor.names
        offsets = declare_config(self, ReferenceOffsets, apply=self._apply_offsets,
                                 check=self._check_offsets)
        try:
            self.supervisor.set_reference_offsets(offsets)
        except InvalidParameterError as exc:
            raise ParameterError(exc.name, exc.value, exc.rule) from exc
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
        self.create_subscription(String, 'mavlink/mode', self._on_mode, LATCHED)
        # Only the arrival matters (the autopilot's link is alive): raw, not deserialized.
        self.create_subscription(Imu, 'mavlink/imu/raw', self._on_autopilot_stream, SENSOR,
                                 raw=True)
        self.create_service(SetBool, 'controller/engage', self._on_engage)
        if self.operation is not None:
            self._operation_interfaces()
        self.create_timer(_WATCHDOG_PERIOD_S, self._watchdog)
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(),
                                                 hardware_id='controller',
                                                 period_s=diagnostics.diagnostics_period_s)
        self._diagnostics.add('control', self._control_status)
        self._diagnostics.add('inputs', self._inputs_status)
        law = f'{self.kind} output {self.output}'
        if self.kind == 'dfl':
            robust = ', robust' if isinstance(self.controller, RobustDflController) else ''
            law += f' ({self.settings.rotation_model} model{robust})'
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
        self._poles = dfl
        hc = declare_config(self, HierarchicalSettings, prefix='hierarchical.')
        sfl = declare_config(self, SflPoles, prefix='sfl.',
                             apply=self._apply_sfl_poles if kind == 'sfl' else None)
        robust = declare_config(self, RobustDflConfig, prefix='robust.',
                                apply=self._apply_robust if kind == 'dfl' else None)
        disturbance = declare_config(self, DisturbanceObserverConfig, prefix='disturbance.',
                                     apply=self._apply_disturbance if kind == 'dfl' else None,
                                     check=self._check_disturbance if kind == 'dfl' else None)
        self._robust = robust
        if robust.enabled and robust.disturbance_source == 'external':
            raise ParameterError('robust.disturbance_source', 'external',
                                 "no topic brings the controller node an external estimate: "
                                 "'controller' (its own observer) or 'off'")
        if kind == 'dfl':
            try:
                self._check_disturbance(disturbance)
            except InvalidParameterError as exc:
                raise ParameterError(exc.name, exc.value, exc.rule) from exc
        torque_max = self.tuning.torque_max_nm
        try:
            if kind == 'dfl':
                return make_dfl_controller(
                    params, self.output, dfl.gains(OUTPUT_SETS[self.output]),
                    rotation_model=self.settings.rotation_model,
                    rate_loop_bandwidth_rad_s=self.settings.rate_loop_bandwidth_rad_s,
                    limits=DflLimits.from_params(params, torque_max_nm=torque_max),
                    config=robust, disturbance=disturbance)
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

    def _make_operation(self) -> OperationHost | None:
        """``operation.*``: the host of the operation's phases (docs/operation.md), or None."""
        settings = declare_config(self, OperationSettings, prefix='operation.')
        config = declare_config(self, OperationConfig, prefix='operation.')
        if not settings.enabled:
            return None
        if self.kind != 'dfl' or self.params.actuator.mode != 'active':
            raise ParameterError('operation.enabled', True, 'needs controller dfl and '
                                 f'actuator.mode active (is {self.kind}, '
                                 f'{self.params.actuator.mode})')
        limits = DflLimits.from_params(self.params, torque_max_nm=self.tuning.torque_max_nm)
        laws = {output: DflController(self.params, output,
                                      self._poles.gains(OUTPUT_SETS[output]),
                                      rotation_model=self.settings.rotation_model,
                                      rate_loop_bandwidth_rad_s=(
                                          self.settings.rate_loop_bandwidth_rad_s),
                                      limits=limits)
                for output in ('a', 'b')}
        return OperationHost(self.params, config, settings, laws)

    def _operation_interfaces(self) -> None:
        """IMU in, take-off and landing requests, the phase and the landed state out."""
        self._phase_pub = self.create_publisher(String, 'operation/phase', LATCHED_EVENTS)
        self._landed_pub = self.create_publisher(Bool, 'operation/landed', LATCHED)
        self._landed = None
        self.create_subscription(Imu, 'imu/data', self._on_imu, SENSOR)
        self.create_service(Trigger, 'operation/take_off', self._on_take_off)
        self.create_service(Trigger, 'operation/land', self._on_land)
        self._malformed['imu/data'] = 0

    def _on_imu(self, msg: Imu) -> None:
        a = msg.linear_acceleration
        try:
            self.operation.on_imu((a.x, a.y, a.z))
        except ValueError as exc:
            self._malformed['imu/data'] += 1
            self.get_logger().warn(f'malformed imu/data dropped: {exc}',
                                   throttle_duration_sec=5.0)

    def _on_take_off(self, _request: Trigger.Request,
                     response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = self.operation.take_off()
        self.get_logger().info(f'operation/take_off: {response.message}')
        return response

    def _on_land(self, _request: Trigger.Request,
                 response: Trigger.Response) -> Trigger.Response:
        response.success, response.message = self.operation.land()
        self.get_logger().info(f'operation/land: {response.message}')
        return response

    def _report_operation(self) -> None:
        """``operation/phase`` on every change, ``operation/landed`` on every change."""
        phase = self.operation.phase_changed()
        if phase is not None:
            self._phase_pub.publish(String(data=phase.value))
            failure = self.operation.failure
            self.get_logger().info(f'operation phase: {phase.value}'
                                   + (f' ({failure})' if failure else ''))
        landed = self.operation.may_disarm
        if landed != self._landed:
            self._landed = landed
            self._landed_pub.publish(Bool(data=landed))

    def _supervisor_config(self, tuning: ControllerTuning) -> SupervisorConfig:
        settings = self.settings
        return SupervisorConfig(
            rate_hz=settings.rate_hz, estimate_timeout_s=tuning.estimate_timeout_s,
            platform_timeout_s=tuning.platform_timeout_s,
            platform_required=settings.platform_required,
            hold_until_armed=settings.hold_until_armed, stale_hold_s=tuning.stale_hold_s,
            safe_hold_blend_s=tuning.safe_hold_blend_s,
            every_estimate=settings.step_every_estimate,
            stream_timeout_s=tuning.stream_timeout_s,
            reference=ReferenceConfig(transition_duration_s=tuning.transition_duration_s,
                                      feasibility_horizon_s=settings.feasibility_horizon_s,
                                      feasibility_dt_s=settings.feasibility_dt_s,
                                      feasibility_ahead_s=settings.feasibility_ahead_s,
                                      feasibility_step_samples=(
                                          settings.feasibility_step_samples)))

    # --- live tuning (docs/node_infrastructure.md): each takes effect at the next step -----

    def _tuned(self, what: str) -> None:
        self.get_logger().info(f'{self.get_name()}: {what} changed at run time: in force from '
                               'the next step')

    def _apply_dfl_poles(self, poles: DflPoles) -> None:
        # The compensator state (f_R, f_R', taubar_W, ...) is kept: the command changes only
        # by what the new gains make of the same errors (bumpless; test_live_parameters).
        self.controller.gains = poles.gains(self.controller.output_names)
        if self.operation is not None:
            for law in self.operation.controllers.values():
                law.gains = poles.gains(law.output_names)
        self._tuned('poles.*')

    def _apply_robust(self, config: RobustDflConfig) -> None:
        if not isinstance(self.controller, RobustDflController):
            self.get_logger().warn(f'{self.get_name()}: robust.* changed, but the plain DFL '
                                   'flies (robust.enabled is false): no effect')
            return
        # Integral poles and thrust lag; the integrals and the compensator are kept.
        self.controller.retune(config)
        self._tuned('robust.*')

    def _check_disturbance(self, config: DisturbanceObserverConfig) -> None:
        # The observer steps with the law, at most rate_hz (the fastest the node steps; with
        # step_every_estimate the estimates set the rate and rate_hz is the one the user
        # declares for it).
        period = 1.0 / self.rate_hz
        check_observer_sampling(self._robust, config, period,
                                f'1/rate_hz = {period:.4g} s, rate_hz={self.rate_hz:g}')

    def _apply_disturbance(self, config: DisturbanceObserverConfig) -> None:
        observer = getattr(self.controller, 'observer', None)
        if observer is None:
            self.get_logger().warn(f'{self.get_name()}: disturbance.* changed, but no '
                                   'disturbance observer runs (robust.enabled false or '
                                   "robust.disturbance_source 'off'): no effect")
            return
        observer.retune(config)
        self._tuned('disturbance.*')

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

    def _check_offsets(self, offsets: ReferenceOffsets) -> None:
        decision = self.supervisor.set_reference_offsets(offsets, dry_run=True)
        if not decision.accepted:
            raise ValueError(f'reference_offset.*: {decision.reason}')

    def _apply_offsets(self, offsets: ReferenceOffsets) -> None:
        # Through the reference manager: a C4 move over transition_duration_s (bumpless); the
        # check just ran on the same state (no step runs between a parameter's check and its
        # application).
        decision = self.supervisor.set_reference_offsets(offsets)
        if not decision.accepted:
            raise ValueError(decision.reason)
        self._tuned('reference_offset.*')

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

    def _on_mode(self, msg: String) -> None:
        if msg.data != self.supervisor.autopilot_mode:
            self.get_logger().info(f'mavlink/mode: {msg.data}')
        self.supervisor.on_autopilot_mode(msg.data, time.monotonic())

    def _on_autopilot_stream(self, _raw: bytes) -> None:
        self.supervisor.on_autopilot_stream(time.monotonic())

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
            monitor = self._monitor_due(output.stamp_s)
            if monitor:
                self._wrench_pub.publish(wrench(stamp, command.thrust_n, command.torque_flu_nm,
                                                self.base_frame_id))
            winch = command.winch_force_n
            if winch is not None and self.params.actuator.mode == 'active':
                self._winch_pub.publish(winch_command(stamp, winch))
            self._compensator_pub.publish(compensator_joint_state(
                stamp, command.thrust_n, command.thrust_rate_n_s,
                0.0 if winch is None else winch,
                0.0 if winch is None else command.winch_force_rate_n_s))
            if output.mode in LAW_MODES and monitor:
                self._reference_pub.publish(joint_state(stamp, self.names,
                                                        position=output.reference[0],
                                                        velocity=output.reference[1]))
                self._error_pub.publish(joint_state(stamp, self.names, position=output.error,
                                                    velocity=output.error_rate))
        if self.operation is not None:
            self._report_operation()
        self._log_events()

    def _monitor_due(self, stamp_s: float) -> bool:
        """Whether the monitoring topics are due at ``stamp_s`` (monitor_rate_hz)."""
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
        now = time.monotonic()
        waiting = sup.waiting_for_offboard(now)
        # The replan a resume would fly from the estimate now (the mission's re-entry asks it
        # of a state far from its plan); planned only while the hold waits for OFFBOARD.
        replan = (sup.resume_replan(now) or 'feasible') if waiting else 'not waiting'
        values = {'controller': self.kind, 'output': self.output, 'backend': backend,
                  'backend_reason': backend_reason, 'engaged': sup.engaged,
                  'mode': sup.mode.value, 'reason': sup.reason,
                  'waiting_for_offboard': waiting, 'resume_replan': replan,
                  'command_status': command_status, 'reference_source': reference.source,
                  'rate_hz': self._step_rate.rate_hz(), 'dt_s': sup.dt_s,
                  'watchdog_steps': sup.watchdog_steps, 'step_time_ms': self._step_ms,
                  'max_step_time_ms': self._max_step_ms,
                  'singularity_margin': math.nan if law is None else law.singularity_margin,
                  'accepted_references': reference.accepted,
                  'rejected_references': reference.rejected,
                  'last_rejection': reference.last_rejection}
        estimate = getattr(self.controller, 'last_disturbance', None)
        if estimate is not None:
            # The robust DFL's fed-forward force [N] (F_W) and thrust scale.
            values['disturbance_force_n'] = [round(float(v), 3)
                                             for v in estimate.external_force_w_n]
            values['thrust_scale'] = estimate.thrust_scale
        mode = sup.mode
        if mode in (Mode.SAFE_HOLD, Mode.FAILSAFE_HOLD):
            return ERROR, f'{mode.value}: {sup.reason}', values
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
    run_node(ControllerNode, args, parameters=CONTROLLER_PARAMETERS,
             stop_deadline_s=STOP_DEADLINE_S)


if __name__ == '__main__':
    main()
