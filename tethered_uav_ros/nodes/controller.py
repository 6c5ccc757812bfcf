"""Node ``controller``: the controllers of Table 4.4 with the reference generator.

A thin adapter on the core: the estimate (``tether/state`` + ``vehicle/odom`` with the same
stamp) and the platform (``platform/odom`` + ``platform/accel``) are converted by
:mod:`tethered_uav_ros.nodes.conversions`, the reference is a
:class:`~tethered_uav_ros.core.trajectories.SetpointSchedule` (``reference/setpoint``) or a
:class:`~tethered_uav_ros.core.trajectories.WaypointSpline` (``reference/trajectory``), and the
command comes from one of

- ``controller: dfl``: :class:`~tethered_uav_ros.control.dfl.DflController`, output ``a``,
  ``b``, ``c`` or ``fixed`` (Sect. 4.6), rotation model ``rate`` (PX4's rate loop as
  ``omega' = K_w (omega_cmd - omega)``, the default) or ``torque``;
- ``controller: hierarchical``: :class:`~tethered_uav_ros.control.hierarchical.
  HierarchicalController`, output ``a``, ``b`` or ``c`` (Sect. 4.5);
- ``controller: sfl``: :class:`~tethered_uav_ros.control.planar_sfl.PlanarSflController`,
  output ``planar`` (Sect. 4.6.4).

References: every new reference is checked over its horizon with the flatness map's
feasibility report (:func:`~tethered_uav_ros.core.flatness.check_feasibility`, platform held
at its current state) before it replaces the current one; an infeasible, malformed or
ill-timed one is rejected with its reason in the log and on ``/diagnostics`` and the
previous reference is kept. Setpoints start a C^4 transition of ``transition_duration_s``
from the current reference (NaN or missing names keep their channel); a trajectory is a
degree-9 spline through its points (times relative to ``header.stamp``, or to the newest
estimate if the stamp is zero), starting from the current reference when its first point is
later than the stamp. While a transition or a trajectory is in progress, a trajectory or a
setpoint (respectively) is rejected, so the reference never jumps.

Engagement (service ``controller/engage``, ``std_srvs/SetBool``): ``true`` needs a fresh
estimate (and platform, if required); the reference becomes the current outputs held
(link force clipped into the link's bounds), checked for feasibility, and the controller's
compensator is initialised from the estimate. Before engage and after disengage the node
commands nothing: no ``cmd/body_rate_thrust``, ``cmd/wrench``, ``winch/command`` or
``controller/compensator`` is published, so the bridge's stale protection stops the setpoint
stream and PX4 keeps (or falls back to) its own mode. References are rejected while
disengaged.

Pre-arm hold (``hold_until_armed``, default true): while ``mavlink/armed`` reports *false*,
an engaged controller does not track. A disarmed vehicle applies none of the commands (it
stands on the ground or, in the simulator, is held), so the tracking law's compensator would
integrate against a vehicle that does not respond, and the observer, fed the commanded
thrust as the applied one (``controller/compensator``), would explain the difference as a
link force and a tilt. Instead the node streams the **hold command**: the hover thrust
``m_R g`` (the equilibrium of the level vehicle with a slack link, the state it is released
into), zero body rates and torque, zero winch force, compensator rates zero, stamped with the
newest estimate. That stream is what PX4 needs before OFFBOARD and arming, and it keeps the
observer's inputs consistent with the held vehicle (``f_L`` estimated near 0, level
attitude). At the first step after ``mavlink/armed`` reports *true* tracking starts from the
then-current estimate: the compensator is initialised with the hold thrust (no thrust jump)
and, unless a reference was accepted since engage, the reference is re-initialised to the
current outputs. References are accepted during the hold (the mission may send one as soon
as it sees the arming). A disarm while tracking returns to the hold. Until a
``mavlink/armed`` message has arrived the vehicle counts as disarmed if some node publishes
that topic (the bridge is up, its latched state is still on its way) and as armed if none
does (a bench set-up without the bridge); ``hold_until_armed: false`` always tracks.

Stale estimate while engaged: for ``stale_hold_s`` the node publishes a hold command (the
last thrust, zero body rates, zero torque, the last winch force, compensator rates zero),
stamped with the last estimate's stamp; if a fresh estimate returns within that time the
controller is re-engaged with the held thrust (no thrust jump) and tracking resumes; after it
the node disengages (stops publishing, PX4's offboard-loss failsafe takes over) and must be
engaged again. Both are reported as ERROR on ``/diagnostics``.

Triggering: an engaged controller steps in the callback that completes a new estimate (the
second of ``tether/state`` and ``vehicle/odom`` with a new stamp), so every command follows
its estimate with no timer wait and is stamped with it. ``rate_hz`` bounds the step rate: an
estimate stamped less than ``0.75 / rate_hz`` after the last stepped one is skipped (an
estimator at ``rate_hz`` or a multiple of it gives exactly ``rate_hz``; stamp jitter below a
quarter period never skips one). The controller's ``dt`` (the horizon of the command, over
which the compensator advances) is the running mean (weight 0.1, about 10 steps) of the
intervals between stepped estimate stamps, from ``1 / rate_hz`` at engage; intervals over
``3 / rate_hz`` are gaps (lost estimates, a stale hold) and do not enter it, so ``dt`` stays
in ``[0.75, 3] / rate_hz``. The next interval is unknown when the command is computed, and
the mean follows the estimator's actual rate where one late or lost estimate would not.
A watchdog timer at 20 Hz (half the bridge's default ``command_timeout_s``, 0.1 s) runs
the step when none ran for ``1.5 / rate_hz``: with the estimate still fresh it steps again on
the estimate of the last step (the pre-arm hold, or tracking at that estimate, keeping the
command stream alive; a newer estimate that the rate bound skipped is left to the next
step), with the estimate stale it runs the stale hold and stop above (then at 20 Hz).
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from typing import Any, Mapping

import numpy as np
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
                                                 PlanarSflLimits, pitch_rad)
from tethered_uav_ros.core.flatness import (FlatnessMap, check_feasibility,
                                            flat_outputs_from_trajectory)
from tethered_uav_ros.core.frames import E3, link_direction, wrap_angle, yaw_from_rotation
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.trajectories import (Constant, SetpointSchedule, Stacked,
                                                WaypointSpline, select)
from tethered_uav_ros.nodes.conversions import (
    body_rate_thrust, compensator_joint_state,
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
#: A trajectory whose first point is at its start time must begin this close to the current
#: reference (SI units of each channel); a larger difference would be a jump.
START_TOLERANCE = 1e-3
#: Estimates (tether/state, vehicle/odom) kept while waiting for the matching partner.
_PAIRING_DEPTH = 20
#: An estimate stamped less than this many control periods after the last stepped one is
#: skipped (the step rate stays at most rate_hz; a quarter period of stamp jitter is taken).
_MIN_STEP_PERIODS = 0.75
#: Weight of a new estimate interval in the running mean that is the controller's dt.
_DT_WEIGHT = 0.1
#: Estimate intervals longer than this many control periods are gaps, not the estimate rate.
_MAX_INTERVAL_PERIODS = 3.0
#: Watchdog period [s]: half the bridge's default command_timeout_s (0.1 s), so the command
#: stream never pauses long enough to be called stale while the estimate is fresh.
_WATCHDOG_PERIOD_S = 0.05
#: The watchdog steps when no step ran for this many control periods.
_WATCHDOG_PERIODS = 1.5
_ANGLES = ('elevation', 'azimuth', 'yaw', 'thrust_angle')


def _left_half_plane(count: int):
    def rule(value) -> bool:
        return len(value) == count and all(math.isfinite(v) and v < 0.0 for v in value)
    return rule


def _positive_triple(value) -> bool:
    return len(value) == 3 and all(math.isfinite(v) and v > 0.0 for v in value)


def _valid_frame(value: str) -> bool:
    return bool(value) and ' ' not in value


def thrust_angle_3d(rotation_wr: np.ndarray, d_w: np.ndarray) -> float:
    """``theta_A = atan2(x_L . t, z_L . t)`` of (4.24)-(4.26), ``x_L`` = horizontal ``d_W``."""
    horizontal = d_w - (d_w @ E3) * E3
    norm = float(np.linalg.norm(horizontal))
    if norm < 1e-9:
        return math.nan
    t = rotation_wr[:, 2]
    return math.atan2(float(horizontal @ t) / norm, float(t[2]))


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
            self, 'stale_hold_s', 0.5, 'hold time (last thrust, zero rates) with a stale '
            'estimate before the node stops commanding', 's', min=0.0, max=10.0, read_only=True)
        self._stale = {name: Staleness(declare_validated(
            self, f'stale_timeout.{name}_s', default, f'age after which {name} is stale', 's',
            min=1e-3, max=60.0, read_only=True))
            for name, default in (('estimate', 0.1), ('platform', 0.5),
                                  ('platform_accel', 0.5))}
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
        self.names = ('elevation', 'thrust_angle') if self.output == 'planar' \
            else OUTPUT_SETS[self.output]
        # The hierarchical controller owns the reference's map already; build it only once.
        existing = getattr(self.controller, 'flatness_map', None)
        self.flatness = existing if existing is not None else FlatnessMap(self.params,
                                                                          self.output)
        self._fixed_length = (self.params.actuator.fixed_length_m
                              if self.params.actuator.mode == 'fixed' else None)

        self._tethers: OrderedDict = OrderedDict()
        self._odoms: OrderedDict = OrderedDict()
        self._estimate = None
        self._accel_msg: AccelStamped | None = None
        self._platform = PlatformState.static()
        self._malformed = {'tether/state': 0, 'vehicle/odom': 0, 'platform/odom': 0,
                           'platform/accel': 0, 'reference/setpoint': 0,
                           'reference/trajectory': 0}
        self._engaged = False
        self._tracking = False
        self._armed: bool | None = None
        self._ramp_in_until = -math.inf
        self._reference_from_engage = False
        # The hold command's thrust: the weight, which holds the level vehicle with a slack
        # link (the pre-arm hold's state), clipped to what the rotors can give.
        vehicle = self.params.vehicle
        self._hover_thrust_n = min(max(vehicle.mass_kg * self.params.gravity_m_s2,
                                       vehicle.thrust_min_n), vehicle.thrust_max_n)
        self._epoch_s = 0.0
        self._reference = None
        self._schedule: SetpointSchedule | None = None
        self._source = 'none'
        self._busy_until = -math.inf
        self._status = 'disengaged'
        self._hold_since: float | None = None
        self._last = None
        self._rejected = 0
        self._rejected_reported = 0
        self._last_rejection = ''
        self._period_s = 1.0 / self.rate_hz
        self._dt_s = self._period_s
        self._stepped_stamp_s = -math.inf
        self._stepped_at_s = -math.inf
        self._stepped = None
        self._watchdog_steps = 0
        self._step_rate = RateMeter()
        self._step_ms = math.nan
        self._max_step_ms = 0.0
        self._margin = math.nan

        self._rates_pub = self.create_publisher(TwistStamped, 'cmd/body_rate_thrust', COMMAND)
        self._wrench_pub = self.create_publisher(WrenchStamped, 'cmd/wrench', COMMAND)
        self._winch_pub = self.create_publisher(JointState, 'winch/command', COMMAND)
        self._compensator_pub = self.create_publisher(JointState, 'controller/compensator',
                                                      COMMAND)
        self._reference_pub = self.create_publisher(JointState, 'controller/reference', SENSOR)
        self._error_pub = self.create_publisher(JointState, 'controller/error', SENSOR)
        self.create_subscription(JointState, 'tether/state', self._on_tether, SENSOR)
        self.create_subscription(Odometry, 'vehicle/odom', self._on_vehicle, SENSOR)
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
        if self._estimate is not None and stamp_s <= self._estimate[0]:
            return
        try:
            state, link_force = tether_state_from_msgs(tether, odom)
        except (MalformedMessage, ValueError) as exc:
            topic = 'vehicle/odom' if 'odom' in str(exc) else 'tether/state'
            self._malformed[topic] += 1
            self.get_logger().warn(f'malformed estimate dropped: {exc}',
                                   throttle_duration_sec=5.0)
            return
        self._estimate = (stamp_s, state, link_force)
        self._stale['estimate'].mark()
        self._on_estimate(stamp_s)

    def _on_platform(self, msg: Odometry) -> None:
        try:
            accel = self._accel_msg if self._stale['platform_accel'].level() == OK else None
            self._platform = platform_state_from_msgs(msg, accel)
        except (MalformedMessage, ValueError) as exc:
            self._malformed['platform/odom'] += 1
            self.get_logger().warn(f'malformed platform/odom dropped: {exc}',
                                   throttle_duration_sec=5.0)
            return
        self._stale['platform'].mark()

    def _on_platform_accel(self, msg: AccelStamped) -> None:
        a = msg.accel
        components = (a.linear.x, a.linear.y, a.linear.z, a.angular.x, a.angular.y, a.angular.z)
        if not all(math.isfinite(v) for v in components):
            self._malformed['platform/accel'] += 1
            return
        self._accel_msg = msg
        self._stale['platform_accel'].mark()

    def _on_armed(self, msg: Bool) -> None:
        armed = bool(msg.data)
        if armed != self._armed:
            self.get_logger().info(f'mavlink/armed: {armed}')
        self._armed = armed

    def _prearm(self) -> bool:
        """Whether an engaged controller holds instead of tracking (module docstring)."""
        if not self.hold_until_armed:
            return False
        if self._armed is None:
            # An autopilot link exists but its latched state has not arrived yet (discovery
            # on a loaded machine lags): disarmed until it says otherwise. No publisher at
            # all: no autopilot state is known (a bench set-up), so track.
            return self.count_publishers('mavlink/armed') > 0
        return not self._armed

    def _fresh(self) -> str:
        """Empty when the estimate (and the required platform) is fresh, else the reason."""
        if self._estimate is None or self._stale['estimate'].level() != OK:
            return 'no fresh estimate (tether/state + vehicle/odom with one stamp)'
        if self.platform_required and self._stale['platform'].level() != OK:
            return 'no fresh platform/odom'
        return ''

    # --- outputs of the current state ----------------------------------------------------

    def measured(self, state: TetherState, link_force: float | None) -> dict:
        """``name -> (value, rate)`` of the controller's outputs (NaN where not measured)."""
        values = {}
        for i, name in enumerate(('link_length', 'elevation', 'azimuth')):
            values[name] = (float(state.q[i]), float(state.q_dot[i]))
        values['link_force'] = (math.nan if link_force is None else link_force, math.nan)
        values['yaw'] = (yaw_from_rotation(state.rotation_wr), math.nan)
        if self.output == 'planar':
            values['thrust_angle'] = (pitch_rad(state.rotation_wr), float(state.omega_r[1]))
        else:
            d_w = self._platform.rotation_wc @ link_direction(state.q[1], state.q[2])
            values['thrust_angle'] = (thrust_angle_3d(state.rotation_wr, d_w), math.nan)
        return values

    # --- references ----------------------------------------------------------------------

    def _t_now(self) -> float:
        return self._estimate[0] - self._epoch_s

    def _check(self, reference, t_start: float, t_end: float) -> str:
        """Empty if ``reference`` is feasible on ``[t_start, t_end]`` (horizon-bounded)."""
        end = min(t_end, t_start + self.horizon_s) if math.isfinite(t_end) else t_start
        platform = self._platform
        report = check_feasibility(self.flatness, reference, lambda _t: platform, t_start,
                                   max(end, t_start), self.check_dt_s)
        if report.feasible:
            return ''
        parts = [f'{v.bound} at t+{v.t_s - t_start:.3g} s: value {v.value:.4g}, limit '
                 f'{v.limit:.4g}' for v in report.violations]
        return 'infeasible: ' + '; '.join(parts)

    def _reject(self, what: str, reason: str) -> None:
        self._rejected += 1
        self._last_rejection = f'{what}: {reason}'
        self.get_logger().error(f'rejected {what}: {reason}; the previous reference is kept')

    def _current_values(self, t: float) -> np.ndarray:
        return np.asarray(self._reference.evaluate(t, 0))[0]

    def _on_setpoint(self, msg: JointState) -> None:
        try:
            values = setpoint_from_msg(msg, self.names)
        except MalformedMessage as exc:
            self._malformed['reference/setpoint'] += 1
            self._reject('reference/setpoint', f'malformed: {exc}')
            return
        if not self._engaged:
            self._reject('reference/setpoint', 'not engaged (call controller/engage first)')
            return
        t = self._t_now()
        if self._source == 'trajectory' and t < self._busy_until:
            self._reject('reference/setpoint', f'a trajectory runs until t+'
                         f'{self._busy_until - t:.3g} s')
            return
        schedule = self._schedule
        if schedule is None:
            schedule = SetpointSchedule(self.names, self._current_values(t))
        current = self._current_values(t)
        for i, name in enumerate(self.names):
            if name == 'yaw' and not math.isnan(values[i]):
                # The shortest way round: psi is defined modulo 2 pi.
                values[i] = current[i] + wrap_angle(values[i] - current[i])
        candidate = schedule.append(t, values, self.transition_s)
        reason = self._check(candidate, max(t, self._ramp_in_until), candidate.t_end)
        if reason:
            self._reject('reference/setpoint', reason)
            return
        self._reference, self._schedule, self._source = candidate, candidate, 'setpoint'
        self._reference_from_engage = False
        self._busy_until = candidate.t_end
        self.get_logger().info(f'setpoint accepted: {dict(zip(msg.name, msg.position))}')

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        try:
            joints, times, values = waypoints_from_msg(msg, self.names)
        except MalformedMessage as exc:
            self._malformed['reference/trajectory'] += 1
            self._reject('reference/trajectory', f'malformed: {exc}')
            return
        if not self._engaged:
            self._reject('reference/trajectory', 'not engaged (call controller/engage first)')
            return
        t = self._t_now()
        if t < self._busy_until:
            self._reject('reference/trajectory', f'the current {self._source} runs until t+'
                         f'{self._busy_until - t:.3g} s')
            return
        stamp_s = stamp_to_seconds(msg.header.stamp)
        t0 = stamp_s - self._epoch_s if stamp_s > 0.0 else t
        current = self._current_values(t)
        columns = [self.names.index(name) for name in joints]
        values = values.copy()
        for j, name in enumerate(joints):
            if name == 'yaw':
                values[:, j] = current[columns[j]] + np.unwrap(
                    np.concatenate(([0.0], values[:, j] - current[columns[j]])))[1:]
        times = t0 + times
        if times[0] > t0:
            times = np.concatenate(([t0], times))
            values = np.vstack((current[columns], values))
        elif np.max(np.abs(values[0] - current[columns])) > START_TOLERANCE:
            self._reject('reference/trajectory', 'its first point differs from the current '
                         f'reference {current[columns].tolist()} (a jump); start it later '
                         'than time_from_start 0 or at the current reference')
            return
        if times[-1] <= t:
            self._reject('reference/trajectory', 'it ends before the current time')
            return
        try:
            spline = WaypointSpline(joints, times, values)
        except ValueError as exc:
            self._reject('reference/trajectory', str(exc))
            return
        others = [name for name in self.names if name not in joints]
        parts = [spline]
        if others:
            parts.append(Constant(tuple(others),
                                  current[[self.names.index(name) for name in others]]))
        candidate = select(Stacked(*parts), self.names)
        reason = self._check(candidate, max(t, times[0], self._ramp_in_until), times[-1])
        if reason:
            self._reject('reference/trajectory', reason)
            return
        self._reference, self._schedule, self._source = candidate, None, 'trajectory'
        self._reference_from_engage = False
        self._busy_until = times[-1]
        self.get_logger().info(f'trajectory accepted: {len(msg.points)} points over '
                               f'{times[-1] - times[0]:.3g} s')

    # --- engage --------------------------------------------------------------------------

    def _on_engage(self, request: SetBool.Request,
                   response: SetBool.Response) -> SetBool.Response:
        if not request.data:
            was = self._engaged
            self._disengage('disengaged by request')
            response.success, response.message = True, (
                'disengaged: nothing is commanded' if was else 'was not engaged')
            return response
        if self._engaged:
            response.success, response.message = True, 'already engaged'
            return response
        reason = self._fresh()
        if reason:
            response.success, response.message = False, f'cannot engage: {reason}'
            return response
        stamp_s, state, link_force = self._estimate
        schedule, initial, reason = self._hold_reference(state, link_force, 0.0)
        if reason:
            response.success, response.message = False, f'cannot engage: {reason}'
            return response
        self._epoch_s = stamp_s
        self._reference, self._schedule, self._source = schedule, schedule, 'setpoint'
        self._reference_from_engage = True
        self._busy_until = -math.inf
        self._engaged, self._hold_since, self._last = True, None, None
        self._dt_s, self._stepped = self._period_s, None
        outputs = dict(zip(self.names, np.round(initial, 4).tolist()))
        if self._prearm():
            self._tracking, self._status = False, 'prearm_hold'
            message = (f'engaged: pre-arm hold (thrust {self._hover_thrust_n:.3g} N, zero '
                       f'rates) until mavlink/armed; then tracking from {outputs}')
        else:
            self.controller.engage(0.0, state, self._platform, link_force_estimate=link_force)
            self._tracking, self._status = True, 'engaged'
            message = f'engaged: holding {outputs}'
        self.get_logger().info(message)
        response.success, response.message = True, message
        return response

    def _hold_reference(self, state: TetherState, link_force: float | None,
                        t: float) -> tuple[SetpointSchedule | None, list[float], str]:
        """The current outputs held from ``t`` (link force clipped), or the reason not."""
        measured = self.measured(state, link_force)
        link = self.params.link
        initial = []
        for name in self.names:
            value = measured[name][0]
            if name == 'link_force':
                value = min(max(value, link.force_min_n), link.force_max_n)
            initial.append(value)
        if not np.all(np.isfinite(initial)):
            return None, initial, (f'outputs {dict(zip(self.names, initial))} are not all '
                                   'defined')
        schedule = SetpointSchedule(self.names, np.array(initial))
        reason = self._check(schedule, t, t)
        if reason:
            return None, initial, f'current outputs {reason}'
        return schedule, initial, ''

    def _start_tracking(self, t: float, state: TetherState, link_force: float | None) -> bool:
        """Leave the pre-arm hold: compensator from the estimate, hold thrust (no jump).

        The reference is rebased on the outputs as estimated now, so tracking starts with
        zero error: a held vehicle's link is typically slack (``f_L`` ~ 0, below a cable's
        minimum tension), and a reference stepping to the minimum would make the DFL answer
        the step with a burst of thrust and body rate. From there a C4 transition of
        ``transition_duration_s`` leads to the target: the final value of a setpoint received
        during the hold, else the current outputs with the link force clipped into its
        bounds. Only the target is checked for feasibility; the ramp into the feasible set
        is exempt from the link-force bound by construction.
        """
        measured = self.measured(state, link_force)
        initial = np.array([measured[name][0] for name in self.names])
        if self._reference_from_engage or self._source != 'setpoint':
            target = self._clipped_link_force(initial)
        else:
            target = np.asarray(self._reference.evaluate(self._reference.t_end, 0))[0]
        reason = ''
        if not np.all(np.isfinite(initial)):
            reason = f'outputs {dict(zip(self.names, initial))} are not all defined'
        if not reason:
            schedule = SetpointSchedule(self.names, initial, [(t, target, self.transition_s)])
            end = t + self.transition_s
            reason = self._check(schedule, end, end)
        if reason:
            self._disengage(f'armed, but tracking cannot start: {reason}')
            return False
        self._reference, self._schedule, self._source = schedule, schedule, 'setpoint'
        self._busy_until = schedule.t_end
        # References that arrive during the ramp-in are checked from its end on: before it,
        # the reference starts outside the feasible set on purpose.
        self._ramp_in_until = end
        self.controller.engage(t, state, self._platform, link_force_estimate=link_force,
                               thrust_n=self._hover_thrust_n)
        self._tracking, self._hold_since, self._status = True, None, 'engaged'
        self.get_logger().info(
            f'armed: tracking starts from the estimate at t={t:.3f} s '
            f'({dict(zip(self.names, np.round(initial, 3).tolist()))}), reaching '
            f'{dict(zip(self.names, np.round(target, 3).tolist()))} in {self.transition_s:g} s')
        return True

    def _clipped_link_force(self, values: np.ndarray) -> np.ndarray:
        """``values`` of the outputs with the link force clipped into its bounds."""
        link = self.params.link
        target = np.array(values, dtype=float)
        if 'link_force' in self.names:
            i = self.names.index('link_force')
            target[i] = min(max(target[i], link.force_min_n), link.force_max_n)
        return target

    def _disengage(self, why: str) -> None:
        if self._engaged:
            self.get_logger().warn(f'{why}: the controller stops commanding')
        self._engaged = False
        self._tracking = False
        self._hold_since = None
        self._status = 'disengaged' if why == 'disengaged by request' else why

    # --- the control step ----------------------------------------------------------------

    def _on_estimate(self, stamp_s: float) -> None:
        """Step on the new estimate at ``stamp_s`` [s] unless it is too soon (module doc)."""
        if not self._engaged:
            return
        interval_s = stamp_s - self._stepped_stamp_s
        if interval_s < _MIN_STEP_PERIODS * self._period_s:
            return
        if interval_s <= _MAX_INTERVAL_PERIODS * self._period_s:
            self._dt_s += _DT_WEIGHT * (interval_s - self._dt_s)
        self._stepped_stamp_s = stamp_s
        self._stepped = self._estimate
        self._step(self._estimate)

    def _watchdog(self) -> None:
        """Step without a new estimate: hold streams and the stale logic (module doc)."""
        if self._engaged and (time.monotonic() - self._stepped_at_s
                              >= _WATCHDOG_PERIODS * self._period_s):
            self._watchdog_steps += 1
            # An estimate the rate bound skipped is left to the next step, which uses it.
            self._step(self._estimate if self._stepped is None else self._stepped)

    def _step(self, estimate: tuple[float, TetherState, float | None]) -> None:
        """One control step on ``estimate`` (stamp [s], state, link force [N])."""
        if not self._engaged:
            return
        self._stepped_at_s = time.monotonic()
        if self._fresh():
            self._stale_step()
            return
        stamp_s, state, link_force = estimate
        t = stamp_s - self._epoch_s
        if self._prearm():
            if self._tracking:
                self.get_logger().warn('disarmed while tracking: back to the pre-arm hold')
            self._tracking, self._hold_since, self._status = False, None, 'prearm_hold'
            self._last = (stamp_s, self._hover_thrust_n, 0.0)
            self._publish_command(stamp_s, np.zeros(3), self._hover_thrust_n, np.zeros(3), 0.0,
                                  0.0, 0.0)
            return
        if not self._tracking:
            if not self._start_tracking(t, state, link_force):
                return
        elif self._hold_since is not None:
            # Resume with the held thrust (no jump); nothing was held if the estimate went
            # stale before the first command, and the compensator starts from the estimate.
            self.controller.engage(t, state, self._platform, link_force_estimate=link_force,
                                   thrust_n=None if self._last is None else self._last[1])
            self._hold_since = None
            self.get_logger().info('estimate fresh again: tracking resumed')
        flat = flat_outputs_from_trajectory(self._reference, t, self._fixed_length)
        started = time.perf_counter()
        command = self.controller.update(t, state, self._platform, flat, self._dt_s)
        self._step_ms = 1e3 * (time.perf_counter() - started)
        self._max_step_ms = max(self._max_step_ms, self._step_ms)
        self._step_rate.tick()
        self._status, self._margin = command.status, command.singularity_margin
        winch = command.winch_force_n
        self._last = (stamp_s, command.thrust_n, winch)
        self._publish_command(stamp_s, command.body_rates_flu, command.thrust_n,
                              command.torque_flu_nm, command.thrust_rate_n_s, winch,
                              command.winch_force_rate_n_s)
        self._publish_reference(stamp_s, t, state, link_force)

    def _stale_step(self) -> None:
        now = time.monotonic()
        if self._hold_since is None:
            self._hold_since = now
            self.get_logger().error(f'{self._fresh()}: holding the last thrust with zero body '
                                    f'rates for {self.hold_s:g} s')
        if now - self._hold_since > self.hold_s:
            self._disengage('stale_stopped')
            return
        self._status = 'stale_hold'
        if self._last is None:
            # Nothing commanded since engage: nothing to hold, so the stream simply has not
            # started; a fresh estimate within the hold time starts it.
            return
        stamp_s, thrust, winch = self._last
        self._publish_command(stamp_s, np.zeros(3), thrust, np.zeros(3), 0.0, winch,
                              None if winch is None else 0.0)

    def _publish_command(self, stamp_s: float, rates: np.ndarray, thrust: float,
                         torque: np.ndarray, thrust_rate: float, winch: float | None,
                         winch_rate: float | None) -> None:
        stamp = seconds_to_stamp(stamp_s)
        self._rates_pub.publish(body_rate_thrust(stamp, rates, thrust, self.base_frame_id))
        self._wrench_pub.publish(wrench(stamp, thrust, torque, self.base_frame_id))
        if winch is not None and self.params.actuator.mode == 'active':
            self._winch_pub.publish(winch_command(stamp, winch))
        self._compensator_pub.publish(compensator_joint_state(
            stamp, thrust, thrust_rate, 0.0 if winch is None else winch,
            0.0 if winch_rate is None else winch_rate))

    def _publish_reference(self, stamp_s: float, t: float, state: TetherState,
                           link_force: float | None) -> None:
        jet = np.asarray(self._reference.evaluate(t, 1))
        measured = self.measured(state, link_force)
        error, error_rate = [], []
        for i, name in enumerate(self.names):
            value, rate = measured[name]
            difference = jet[0, i] - value
            error.append(wrap_angle(difference) if name in _ANGLES else difference)
            error_rate.append(jet[1, i] - rate)
        stamp = seconds_to_stamp(stamp_s)
        self._reference_pub.publish(joint_state(stamp, self.names, position=jet[0],
                                                velocity=jet[1]))
        self._error_pub.publish(joint_state(stamp, self.names, position=error,
                                            velocity=error_rate))

    # --- diagnostics ---------------------------------------------------------------------

    def _control_status(self) -> tuple[int, str, Mapping[str, Any]]:
        new_rejections = self._rejected - self._rejected_reported
        self._rejected_reported = self._rejected
        values = {'controller': self.kind, 'output': self.output, 'engaged': self._engaged,
                  'status': self._status, 'reference_source': self._source,
                  'rate_hz': self._step_rate.rate_hz(), 'dt_s': self._dt_s,
                  'watchdog_steps': self._watchdog_steps, 'step_time_ms': self._step_ms,
                  'max_step_time_ms': self._max_step_ms, 'singularity_margin': self._margin,
                  'rejected_references': self._rejected, 'last_rejection': self._last_rejection}
        if self._status in ('stale_hold', 'stale_stopped'):
            return ERROR, f'{self._status}: {self._fresh() or "estimate was stale"}', values
        if self._status == 'singularity_hold':
            return ERROR, 'singularity hold (re-engage to leave a DFL hold)', values
        if new_rejections:
            return WARN, f'{new_rejections} reference(s) rejected: {self._last_rejection}', values
        if self._status == 'saturated':
            return WARN, 'saturated', values
        return OK, self._status, values

    def _inputs_status(self) -> tuple[int, str, Mapping[str, Any]]:
        values: dict[str, Any] = {f'{name}_age_s': s.age_s() for name, s in self._stale.items()}
        values.update({f'malformed_{topic}': n for topic, n in self._malformed.items()})
        reason = self._fresh()
        if reason:
            return STALE, reason, values
        return OK, 'ok', values


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``controller``."""
    run_node(ControllerNode, args)


if __name__ == '__main__':
    main()
