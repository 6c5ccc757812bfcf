"""Node ``estimator``: the observers of Table 4.6 behind the tether-state topics.

A thin adapter on :class:`~tethered_uav_ros.estimation.supervisor.EstimatorSupervisor`, which
holds the start-up (quasi-static TRIAD initialisation), the input acceptance, the publish
schedule and the gap ladder (ROS-free, usable in-process). The node declares the parameters,
converts the messages (:mod:`tethered_uav_ros.nodes.conversions`), passes every sample with its
receive time (``time.monotonic``), publishes what the supervisor returns and reports on
``/diagnostics``. Observers:

- ``mode: general``: :class:`~tethered_uav_ros.estimation.hgo.GeneralObserver` (attitude
  complementary filter + high-gain observer of ``q``, IMU + winch + gimbal encoders +
  platform motion, Sect. 4.7).
- ``mode: planar``: :class:`~tethered_uav_ros.estimation.planar.PlanarObserver` (IMU only,
  fixed length, static platform, two observers for the sign of ``eta``, Sect. 4.8).

Subscribes ``imu/data``, ``imu/mag``, ``winch/joint_state``, ``gimbal/joint_state``,
``platform/odom``, ``platform/accel`` (sensor-data QoS) and ``controller/compensator`` (the
applied thrust, its rate and the winch force). Publishes ``tether/state`` and
``vehicle/odom`` (sensor-data QoS) at ``publish_rate_hz`` on the IMU stamps, each at the time
of the IMU sample that made it due and carrying that sample's header stamp unchanged (the
watchdog's estimates: the newest accepted sample's time, predicted beyond it only while an
IMU gap is bridged), in
the world frame of the platform's odometry (``p_R = p_C + l R_C d`` lives where ``p_C`` does;
``odom``, REP-105's continuous frame, before the first one), or in ``world_frame_id`` when
that is set, and then ``platform/odom`` in any other frame is rejected; and
``estimator/health`` (latched) whenever the quality of the estimate changes (nominal;
degraded: the observer's prediction bridges a gap shorter than ``gap_horizon_s``, or it
re-converges for ``gap_recovery_s`` after a withheld one; withheld). A watchdog timer
(period ``max(0.1 s, 1 / publish_rate_hz)``) runs the publish step without IMU samples, and
while the IMU is bridged a second one runs it at ``publish_rate_hz``. Malformed messages are
counted per topic, logged (throttled) and dropped; the thresholds and the safe behaviour are
in docs/nodes.md.

Parameters: the specs of :class:`EstimatorSettings` (read-only), :class:`EstimatorTuning`
(stale timeouts, gap thresholds), :class:`GeneralObserverSettings` /
:class:`PlanarObserverSettings` (``eps_s`` of the configured observer tunable: the state is
kept) and ``stamp_limits.*``; ``--help`` lists them. An observer without a finite estimate
(:class:`~tethered_uav_ros.estimation.base.EstimatorFailure`) makes the supervisor withhold
that estimate (reported on ``estimator/health`` and ``/diagnostics``), never a crash.
``/diagnostics`` reports the observer model's backend and why.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState, MagneticField
from std_msgs.msg import String

from tethered_uav_ros.core.errors import InvalidParameterError
from tethered_uav_ros.core.health import DiagnosticsSettings, LogThrottle, StampLimits
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.specs import FRAME_NAME, Rule, check_fields, param, shared
from tethered_uav_ros.control.operation import GROUND_PHASES
from tethered_uav_ros.estimation.attitude import AttitudeFilterConfig
from tethered_uav_ros.estimation.ground import GroundSettings, SurfaceSwitchingEstimator
from tethered_uav_ros.estimation.hgo import GeneralObserver, GeneralObserverConfig
from tethered_uav_ros.estimation.planar import PlanarObserver, PlanarObserverConfig
from tethered_uav_ros.estimation.supervisor import (INPUTS, EstimateOutput, EstimatorSupervisor,
                                                    EstimatorSupervisorConfig, Quality,
                                                    StaleTimeouts)
from tethered_uav_ros.nodes.conversions import (
    compensator_from_msg, estimate_health, gimbal_from_msg, imu_from_msg,
    link_length_from_msg, platform_state_from_msgs, tether_joint_state, vehicle_odometry)
from tethered_uav_ros.nodes.markers import MARKER_PARAMETERS, MarkerPublisher
from tethered_uav_ros.ros.diagnostics import (ERROR, OK, STALE, WARN, DiagnosticsPublisher,
                                              RateMeter, StartupReport)
from tethered_uav_ros.ros.messages import MalformedMessage, StampCheck, stamp_to_seconds
from tethered_uav_ros.ros.parameters import (ParameterError, config_entries, declare_config,
                                             declare_system_parameters, system_entries)
from tethered_uav_ros.ros.process import run_node
from tethered_uav_ros.ros.qos import LATCHED, SENSOR
from tethered_uav_ros.viz.scene import flight_state_from_estimate

#: World frame of vehicle/odom before the first platform/odom (REP-105's continuous frame).
DEFAULT_WORLD_FRAME = 'odom'
#: Shortest period of the bridging timer [s] (1 / publish_rate_hz, at least this).
_BRIDGING_MIN_PERIOD_S = 0.01
#: An empty frame name, or one without spaces.
_OPTIONAL_FRAME = Rule("must be empty or a frame name without spaces",
                       lambda value: isinstance(value, str) and ' ' not in value)


@dataclass(frozen=True)
class EstimatorSettings:
    """The estimator node's structure (read-only: they need a restart)."""

    mode: str = shared(EstimatorSupervisorConfig, 'mode')
    publish_rate_hz: float = shared(EstimatorSupervisorConfig, 'publish_rate_hz')
    publish_every_imu_sample: bool = shared(EstimatorSupervisorConfig, 'every_imu_sample')
    vehicle_odom_rate_hz: float = param(0.0, description='rate of vehicle/odom (for users: '
                                        'rviz, the analysis; the controller needs only '
                                        'tether/state); 0 = with every estimate', unit='Hz',
                                        min=0.0, max=1000.0)
    world_frame_id: str = param('', description="world frame of vehicle/odom (REP-105); '' = "
                                "the frame of platform/odom ('odom' before the first one); a "
                                'name = platform/odom must use it', unit='frame name',
                                rules=(_OPTIONAL_FRAME,))
    base_frame_id: str = param('base_link', description='child frame of vehicle/odom (FLU '
                               'body)', unit='frame name', rules=(FRAME_NAME,))
    platform_required: bool = shared(EstimatorSupervisorConfig, 'platform_required')

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class EstimatorTuning:
    """What may change in flight: the stale timeouts and the gap ladder's thresholds."""

    imu: float = shared(StaleTimeouts, 'imu')
    mag: float = shared(StaleTimeouts, 'mag')
    winch: float = shared(StaleTimeouts, 'winch')
    gimbal: float = shared(StaleTimeouts, 'gimbal')
    platform: float = shared(StaleTimeouts, 'platform')
    platform_accel: float = shared(StaleTimeouts, 'platform_accel')
    inputs: float = shared(StaleTimeouts, 'inputs')
    gap_horizon_s: float = shared(EstimatorSupervisorConfig, 'gap_horizon_s')
    gap_recovery_s: float = shared(EstimatorSupervisorConfig, 'recovery_s')

    def __post_init__(self) -> None:
        check_fields(self)

    def timeouts(self) -> dict[str, float]:
        """``stale_timeouts_s`` of :class:`EstimatorSupervisorConfig`."""
        return {name: getattr(self, name) for name in INPUTS}


@dataclass(frozen=True)
class GeneralObserverSettings:
    """The general observer's parameters (``observer.*``, :class:`GeneralObserverConfig`)."""

    eps_s: float = shared(GeneralObserverConfig, 'eps_s')
    alphas: tuple = shared(GeneralObserverConfig, 'alphas')
    eps_transient_s: float = param(0.0, description='switched gain (Sect. 4.9.2): eps during '
                                   'the first gain_switch_time_s; 0 = one gain', unit='s',
                                   min=0.0, max=10.0)
    gain_switch_time_s: float = shared(GeneralObserverConfig, 'gain_switch_time_s')
    max_sample_period_s: float = shared(GeneralObserverConfig, 'max_sample_period_s')
    min_link_force_n: float = shared(GeneralObserverConfig, 'min_link_force_n')
    input_delay_s: float = shared(GeneralObserverConfig, 'input_delay_s')
    max_link_rate_m_s: float = shared(GeneralObserverConfig, 'max_link_rate_m_s')
    max_angle_rate_rad_s: float = shared(GeneralObserverConfig, 'max_angle_rate_rad_s')
    magnetic_field_enu_t: tuple = shared(GeneralObserverConfig, 'magnetic_field_enu_t')
    attitude_kp_1_s: float = shared(AttitudeFilterConfig, 'kp_1_s', 'attitude_')
    attitude_ki_1_s2: float = shared(AttitudeFilterConfig, 'ki_1_s2', 'attitude_')

    def __post_init__(self) -> None:
        check_fields(self, 'observer.')
        try:
            self.config()
        except InvalidParameterError:
            # Names a field (declare_config adds the prefix): the rule as the core says it.
            raise
        except ValueError as exc:
            raise InvalidParameterError('observer.*', '', str(exc)) from exc

    def config(self) -> GeneralObserverConfig:
        """The :class:`GeneralObserverConfig` (its rules between fields raise ValueError)."""
        return GeneralObserverConfig(
            eps_s=self.eps_s, alphas=self.alphas, eps_transient_s=self.eps_transient_s or None,
            gain_switch_time_s=self.gain_switch_time_s,
            max_sample_period_s=self.max_sample_period_s,
            magnetic_field_enu_t=self.magnetic_field_enu_t,
            min_link_force_n=self.min_link_force_n, max_link_rate_m_s=self.max_link_rate_m_s,
            max_angle_rate_rad_s=self.max_angle_rate_rad_s, input_delay_s=self.input_delay_s,
            attitude=AttitudeFilterConfig(kp_1_s=self.attitude_kp_1_s,
                                          ki_1_s2=self.attitude_ki_1_s2))


@dataclass(frozen=True)
class PlanarObserverSettings:
    """The planar observer's parameters (``planar.*``, :class:`PlanarObserverConfig`)."""

    eps_s: float = shared(PlanarObserverConfig, 'eps_s')
    max_sample_period_s: float = shared(PlanarObserverConfig, 'max_sample_period_s')
    discount_rate_1_s: float = shared(PlanarObserverConfig, 'discount_rate_1_s')
    min_link_force_n: float = shared(PlanarObserverConfig, 'min_link_force_n')
    max_elevation_rate_rad_s: float = shared(PlanarObserverConfig, 'max_elevation_rate_rad_s')
    max_elevation_accel_rad_s2: float = shared(PlanarObserverConfig,
                                               'max_elevation_accel_rad_s2')
    alphas: tuple = shared(PlanarObserverConfig, 'alphas')
    sign_from_link_type: bool = shared(PlanarObserverConfig, 'sign_from_link_type')

    def __post_init__(self) -> None:
        check_fields(self, 'planar.')
        try:
            self.config()
        except InvalidParameterError:
            # Names a field (declare_config adds the prefix): the rule as the core says it.
            raise
        except ValueError as exc:
            raise InvalidParameterError('planar.*', '', str(exc)) from exc

    def config(self) -> PlanarObserverConfig:
        """The :class:`PlanarObserverConfig` (its rules between fields raise ValueError)."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return PlanarObserverConfig(**values)


#: Everything ``--help`` lists.
ESTIMATOR_PARAMETERS = (
    system_entries() + config_entries(EstimatorSettings) + config_entries(EstimatorTuning)
    + config_entries(GeneralObserverSettings, 'observer.')
    + config_entries(PlanarObserverSettings, 'planar.') + config_entries(StampLimits)
    + config_entries(DiagnosticsSettings) + MARKER_PARAMETERS
    + config_entries(GroundSettings, 'ground.'))
#: ``operation/phase`` values of the phases on the feet (the ground estimator's).
_GROUND_PHASE_NAMES = frozenset(phase.value for phase in GROUND_PHASES)


class EstimatorNode(Node):
    """Observers of Table 4.6: IMU + encoders (+ platform) -> tether/state, vehicle/odom."""

    NODE_NAME = 'estimator'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.params = declare_system_parameters(self)
        self.settings = declare_config(self, EstimatorSettings)
        self.mode = self.settings.mode
        self.required_world_frame = self.settings.world_frame_id
        self.world_frame_id = self.required_world_frame or DEFAULT_WORLD_FRAME
        self.base_frame_id = self.settings.base_frame_id
        self.tuning = declare_config(self, EstimatorTuning, apply=self._apply_tuning)
        self._stamps = StampCheck(self, declare_config(self, StampLimits,
                                                       apply=self._apply_stamp_limits))
        diagnostics = declare_config(self, DiagnosticsSettings)
        rate_hz = self.settings.publish_rate_hz
        observer = self._make_observer()
        self.core = EstimatorSupervisor(self.params, observer,
                                        self._supervisor_config(self.tuning))
        self._rates = {name: RateMeter() for name in INPUTS}
        self._reject_log = LogThrottle()
        self._accel_msg: AccelStamped | None = None
        self._health_published = None
        self._odom_stamp_s = -math.inf

        self._tether_pub = self.create_publisher(JointState, 'tether/state', SENSOR)
        self._odom_pub = self.create_publisher(Odometry, 'vehicle/odom', SENSOR)
        self._markers = MarkerPublisher(self, 'tether/markers', self.params.link, 'estimate')
        self._health_pub = self.create_publisher(DiagnosticArray, 'estimator/health', LATCHED)
        # Shallow queues on purpose (SENSOR, depth 5 = 50 ms of a 100 Hz stream): a node that
        # falls behind drops old samples instead of working through a backlog, which would
        # delay every estimate and pair IMU samples with inputs (f_R) from other times; with
        # a depth of 50 a SITL flight diverged that way.
        self.create_subscription(Imu, 'imu/data', self._on_imu, SENSOR)
        self.create_subscription(MagneticField, 'imu/mag', self._on_mag, SENSOR)
        self.create_subscription(JointState, 'winch/joint_state', self._on_winch, SENSOR)
        self.create_subscription(JointState, 'gimbal/joint_state', self._on_gimbal, SENSOR)
        self.create_subscription(Odometry, 'platform/odom', self._on_platform, SENSOR)
        self.create_subscription(AccelStamped, 'platform/accel', self._on_platform_accel,
                                 SENSOR)
        self.create_subscription(JointState, 'controller/compensator', self._on_inputs, SENSOR)
        if isinstance(observer, SurfaceSwitchingEstimator):
            self.create_subscription(String, 'operation/phase', self._on_operation_phase,
                                     LATCHED)
        # The watchdog as before: it acts after the IMU silence watchdog_silence_s. While the
        # IMU is bridged a second timer runs it at the publish rate, so the predicted estimate
        # keeps the controller's stream (created and destroyed with the bridging).
        self.create_timer(self.core.watchdog_silence_s, self._watchdog)
        self._bridging_period_s = max(1.0 / rate_hz, _BRIDGING_MIN_PERIOD_S)
        self._bridging_timer = None
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(), hardware_id='estimator',
                                                 period_s=diagnostics.diagnostics_period_s)
        self._diagnostics.add('inputs', self._inputs_status)
        self._diagnostics.add('estimate', self._estimate_status)
        needed = ['imu/data'] + (['imu/mag'] if self.mode == 'general' else [])
        needed += [f'{name}/joint_state' for name in self.core.needed_encoders()]
        if 'platform' in self.core.needed_inputs():
            needed.append('platform/odom')
        self.startup = StartupReport(
            self, f'{self.mode} observer, {self._backend()[0]} model backend, publishing at '
            f'{rate_hz:g} Hz', needed, self._diagnostics)

    # --- parameters ----------------------------------------------------------------------

    def _make_observer(self):
        """Declare the observer parameters of both modes and build the selected observer."""
        general = declare_config(self, GeneralObserverSettings, prefix='observer.',
                                 apply=self._apply_general if self.mode == 'general' else None)
        planar = declare_config(self, PlanarObserverSettings, prefix='planar.',
                                apply=self._apply_planar if self.mode == 'planar' else None)
        self._magnetic_field_enu_t = general.magnetic_field_enu_t
        ground = declare_config(self, GroundSettings, prefix='ground.')
        try:
            if self.mode == 'general' and ground.enabled:
                return SurfaceSwitchingEstimator(
                    self.params, GeneralObserver(self.params, general.config()),
                    on_surface=True, magnetic_field_enu_t=general.magnetic_field_enu_t)
            if self.mode == 'general':
                return GeneralObserver(self.params, general.config())
            return PlanarObserver(self.params, planar.config())
        except ValueError as exc:
            prefix = 'observer' if self.mode == 'general' else 'planar'
            raise ParameterError(f'{prefix}.* (mode={self.mode})', '', str(exc)) from exc

    def _supervisor_config(self, tuning: EstimatorTuning) -> EstimatorSupervisorConfig:
        settings = self.settings
        return EstimatorSupervisorConfig(
            mode=self.mode, publish_rate_hz=settings.publish_rate_hz,
            platform_required=settings.platform_required, stale_timeouts_s=tuning.timeouts(),
            gap_horizon_s=tuning.gap_horizon_s, recovery_s=tuning.gap_recovery_s,
            start='triad', magnetic_field_enu_t=self._magnetic_field_enu_t,
            every_imu_sample=settings.publish_every_imu_sample)

    # --- live tuning (docs/node_infrastructure.md) -----------------------------------------

    def _apply_tuning(self, tuning: EstimatorTuning) -> None:
        self.tuning = tuning
        self.core.configure(self._supervisor_config(tuning))
        self.get_logger().info(f'{self.get_name()}: stale timeouts / gap ladder changed at run '
                               'time')

    def _apply_general(self, general: GeneralObserverSettings) -> None:
        # Validated by the live group (GeneralObserverSettings.config() in its build); the
        # observer's state is kept, only the gain changes (bumpless).
        self.core.observer.set_eps(general.eps_s)
        self.get_logger().info(f'{self.get_name()}: observer.eps_s={general.eps_s:g} s in force')

    def _apply_planar(self, planar: PlanarObserverSettings) -> None:
        self.core.observer.set_eps(planar.eps_s)
        self.get_logger().info(f'{self.get_name()}: planar.eps_s={planar.eps_s:g} s in force')

    def _apply_stamp_limits(self, limits: StampLimits) -> None:
        self._stamps.limits = limits

    def _backend(self) -> tuple[str, str]:
        """How the observer's model is evaluated: ``compiled`` / ``interpreted`` or ``numpy``."""
        observer = self.core.observer
        backend = getattr(observer, 'backend', None)
        if backend is None:
            return 'numpy', f'the {self.mode} observer is numpy code (no generated kernel)'
        return backend, observer.backend_reason

    # --- inputs --------------------------------------------------------------------------

    def _arrived(self, topic: str, msg) -> bool:
        """Note the topic for the start-up line; False for an implausible stamp (counted)."""
        self.startup.arrived(topic)
        return self._stamps.plausible(msg.header.stamp, topic)

    def _reject(self, name: str, exc: Exception) -> None:
        self.core.count_malformed(name)
        if self._reject_log.due():
            self.get_logger().warn(f'malformed {name} message dropped: {exc}')

    def _on_mag(self, msg: MagneticField) -> None:
        self._rates['mag'].tick()
        if not self._arrived('imu/mag', msg):
            return
        m = msg.magnetic_field
        values = np.array([m.x, m.y, m.z], dtype=float)
        if not np.all(np.isfinite(values)) or not np.any(values):
            self._reject('mag', MalformedMessage(f'imu/mag field {values.tolist()} is not '
                                                 'finite and non-zero'))
            return
        self.core.on_mag(time.monotonic(), stamp_to_seconds(msg.header.stamp), values)

    def _on_imu(self, msg: Imu) -> None:
        self._rates['imu'].tick()
        if not self._arrived('imu/data', msg):
            return
        mag = self.core.mag_for_imu()
        if mag is None:
            return
        try:
            sample = imu_from_msg(msg, mag)
        except (MalformedMessage, ValueError) as exc:
            self._reject('imu', exc)
            return
        # An estimate this sample makes due is at its time: its header copies the sample's
        # stamp (no float round trip), so the bridge matches the command to the sample.
        self._publish(self.core.on_imu(time.monotonic(), sample), msg.header.stamp)

    def _on_winch(self, msg: JointState) -> None:
        self._rates['winch'].tick()
        if not self._arrived('winch/joint_state', msg):
            return
        try:
            sample = link_length_from_msg(msg)
        except (MalformedMessage, ValueError) as exc:
            self._reject('winch', exc)
            return
        self.core.on_link_length(time.monotonic(), sample)
        self._report()

    def _on_gimbal(self, msg: JointState) -> None:
        self._rates['gimbal'].tick()
        if not self._arrived('gimbal/joint_state', msg):
            return
        try:
            sample = gimbal_from_msg(msg)
        except (MalformedMessage, ValueError) as exc:
            self._reject('gimbal', exc)
            return
        self.core.on_gimbal(time.monotonic(), sample)
        self._report()

    def _on_operation_phase(self, msg: String) -> None:
        """The controller's operation phase: the ground estimator on the feet (ground.*)."""
        observer, t_s = self.core.observer, self.core.observer.ground_time_s()
        on_surface = str(msg.data) in _GROUND_PHASE_NAMES
        if t_s is None or not self.core.initialized:
            observer.on_surface = on_surface
            return
        if observer.set_on_surface(on_surface, t_s):
            self.get_logger().info(f'operation/phase {msg.data}: the '
                                   + ('ground estimator' if on_surface else 'general observer')
                                   + f' from t={t_s:.3f} s')

    def _on_platform(self, msg: Odometry) -> None:
        self._rates['platform'].tick()
        if not self._arrived('platform/odom', msg):
            return
        now = time.monotonic()
        try:
            frame = msg.header.frame_id
            if self.required_world_frame and frame not in ('', self.required_world_frame):
                raise MalformedMessage(f'platform/odom frame_id {frame!r} is not the world '
                                       f'frame {self.required_world_frame!r}')
            accel = None if self.core.is_stale('platform_accel', now) else self._accel_msg
            platform = platform_state_from_msgs(msg, accel)
        except (MalformedMessage, ValueError) as exc:
            self._reject('platform', exc)
            return
        if self.core.on_platform(now, stamp_to_seconds(msg.header.stamp), platform) \
                and not self.required_world_frame and msg.header.frame_id:
            self.world_frame_id = msg.header.frame_id

    def _on_platform_accel(self, msg: AccelStamped) -> None:
        self._rates['platform_accel'].tick()
        if not self._arrived('platform/accel', msg):
            return
        values = [msg.accel.linear.x, msg.accel.linear.y, msg.accel.linear.z,
                  msg.accel.angular.x, msg.accel.angular.y, msg.accel.angular.z]
        if not all(math.isfinite(v) for v in values):
            self._reject('platform_accel', MalformedMessage(f'platform/accel {values} is not '
                                                            'finite'))
            return
        if self.core.on_platform_accel(time.monotonic(), stamp_to_seconds(msg.header.stamp)):
            self._accel_msg = msg

    def _on_inputs(self, msg: JointState) -> None:
        self._rates['inputs'].tick()
        if not self._arrived('controller/compensator', msg):
            return
        try:
            inputs = compensator_from_msg(msg)
        except (MalformedMessage, ValueError) as exc:
            self._reject('inputs', exc)
            return
        self.core.on_inputs(time.monotonic(), inputs)
        # The markers draw this thrust: one callback per command, not a second subscription.
        self._markers.note_thrust(inputs.thrust_n)

    # --- publishing ------------------------------------------------------------------------

    def _watchdog(self) -> None:
        """The publish step without IMU samples (the supervisor decides)."""
        self._publish(self.core.on_watchdog(time.monotonic()))

    def _publish(self, output: EstimateOutput | None, imu_stamp: Time | None = None) -> None:
        """Publish ``estimator/health`` if it changed, then the estimate (if any).

        ``imu_stamp``: the header stamp of the IMU sample that made the estimate due (the
        estimate is at its time); the watchdog's estimates are stamped from their time.
        """
        self._report()
        if output is None:
            return
        estimate = output.estimate
        stamp = imu_stamp if imu_stamp is not None else estimate.t_s
        platform = self.core.platform if self.mode == 'general' else PlatformState.static()
        self._tether_pub.publish(tether_joint_state(stamp, estimate.state,
                                                    estimate.link_force_n))
        odom_rate_hz = self.settings.vehicle_odom_rate_hz
        # A quarter period of slack on the stamps, as the estimate's own schedule.
        if odom_rate_hz <= 0.0 or estimate.t_s >= self._odom_stamp_s + 0.75 / odom_rate_hz:
            self._odom_stamp_s = estimate.t_s
            self._odom_pub.publish(vehicle_odometry(stamp, estimate.state, platform,
                                                    self.world_frame_id, self.base_frame_id))
        # The markers carry the estimate's own stamp, so a viewer pairs them with it.
        self._markers.offer(stamp, self.world_frame_id,
                            lambda markers: flight_state_from_estimate(
                                estimate.t_s, estimate.state, platform, estimate.link_force_n,
                                markers.thrust_n, markers.reference))

    def _report(self) -> None:
        """Log the supervisor's events; publish a changed quality (before its estimate)."""
        for text in self.core.events:
            self.get_logger().info(text)
        self.core.events.clear()
        health = self.core.health
        if health != self._health_published and math.isfinite(health.stamp_s):
            self._health_published = health
            self._health_pub.publish(estimate_health(health.stamp_s, health.quality.value,
                                                     health.degraded_by, health.reason))
            bridging = 'imu' in health.degraded_by
            if bridging and self._bridging_timer is None:
                self._bridging_timer = self.create_timer(self._bridging_period_s,
                                                         self._watchdog)
            elif not bridging and self._bridging_timer is not None:
                self.destroy_timer(self._bridging_timer)
                self._bridging_timer = None
            text = f'estimate {health.quality.value}: {health.reason}'
            # rclpy binds a severity to each call site: one call per level.
            if health.quality is Quality.NOMINAL:
                self.get_logger().info(text)
            elif health.quality is Quality.DEGRADED:
                self.get_logger().warn(text)
            else:
                self.get_logger().error(text)

    # --- diagnostics ---------------------------------------------------------------------

    def _inputs_status(self) -> tuple[int, str, Mapping[str, Any]]:
        now = time.monotonic()
        core = self.core
        values: dict[str, Any] = {}
        for name in INPUTS:
            values[f'{name}_rate_hz'] = self._rates[name].rate_hz()
            values[f'{name}_age_s'] = core.age_s(name, now)
            values[f'{name}_malformed'] = core.malformed[name]
            values[f'{name}_out_of_order'] = core.out_of_order[name]
        values.update(self._stamps.gate.counts())
        stale = core.stale_inputs(now)
        if stale:
            return STALE, 'stale: ' + ', '.join(stale), values
        optional = [name for name in ('mag', 'inputs') if core.is_stale(name, now)]
        if optional:
            return WARN, 'stale (estimate still published): ' + ', '.join(optional), values
        return OK, 'ok', values

    def _estimate_status(self) -> tuple[int, str, Mapping[str, Any]]:
        core = self.core
        health = core.health
        backend, backend_reason = self._backend()
        values: dict[str, Any] = {'mode': self.mode, 'backend': backend,
                                  'backend_reason': backend_reason,
                                  'estimate_failures': core.failures,
                                  'last_failure': core.last_failure,
                                  'published': core.published,
                                  'published_by_watchdog': core.published_by_watchdog,
                                  'publishing': not core.withheld_reason,
                                  'initialized': core.initialized,
                                  'quality': health.quality.value,
                                  'degraded_by': ','.join(health.degraded_by)}
        estimate = core.last_estimate
        if estimate is not None:
            observer_health = estimate.health
            values.update({'converged': observer_health.converged,
                           'prediction_only': observer_health.prediction_only,
                           'eta_sign': observer_health.eta_sign,
                           'sign_confirmed': observer_health.sign_confirmed,
                           't_s': estimate.t_s, 'link_force_n': estimate.link_force_n,
                           'link_length_m': estimate.state.q[0],
                           'elevation_rad': estimate.state.q[1],
                           'azimuth_rad': estimate.state.q[2]})
        if core.withheld_reason:
            return ERROR, f'not publishing: {core.withheld_reason}', values
        if health.quality is Quality.DEGRADED:
            return WARN, f'degraded: {health.reason}', values
        if backend == 'interpreted':
            return WARN, f'interpreted model backend: {backend_reason}', values
        if not values.get('converged', False):
            reason = 'prediction only' if values.get('prediction_only') else 'not converged'
            return WARN, reason, values
        return OK, 'converged', values


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``estimator``."""
    run_node(EstimatorNode, args, parameters=ESTIMATOR_PARAMETERS)


if __name__ == '__main__':
    main()
