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
``vehicle/odom`` (sensor-data QoS) at ``publish_rate_hz`` on the IMU stamps, stamped with the
time of the newest accepted sample (predicted beyond it only while an IMU gap is bridged), in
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
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Mapping

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState, MagneticField

from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.estimation.attitude import AttitudeFilterConfig
from tethered_uav_ros.estimation.hgo import (DEFAULT_MAGNETIC_FIELD_ENU_T, MAX_INPUT_DELAY_S,
                                             GeneralObserver, GeneralObserverConfig)
from tethered_uav_ros.estimation.planar import PlanarObserver, PlanarObserverConfig
from tethered_uav_ros.estimation.supervisor import (DEFAULT_STALE_TIMEOUTS_S, INPUTS, MODES,
                                                    EstimateOutput, EstimatorSupervisor,
                                                    EstimatorSupervisorConfig, Quality)
from tethered_uav_ros.nodes.conversions import (
    compensator_from_msg, estimate_health, gimbal_from_msg, imu_from_msg,
    link_length_from_msg, platform_state_from_msgs, tether_joint_state, vehicle_odometry)
from tethered_uav_ros.ros.diagnostics import (ERROR, OK, STALE, WARN, DiagnosticsPublisher,
                                              RateMeter)
from tethered_uav_ros.ros.messages import MalformedMessage, stamp_to_seconds
from tethered_uav_ros.ros.parameters import (ParameterError, declare_system_parameters,
                                             declare_validated)
from tethered_uav_ros.ros.process import run_node
from tethered_uav_ros.ros.qos import LATCHED, SENSOR

#: World frame of vehicle/odom before the first platform/odom (REP-105's continuous frame).
DEFAULT_WORLD_FRAME = 'odom'
#: Shortest period of the bridging timer [s] (1 / publish_rate_hz, at least this).
_BRIDGING_MIN_PERIOD_S = 0.01


def _positive_values(count: int) -> Callable[[Any], bool]:
    def rule(value) -> bool:
        return len(value) == count and all(math.isfinite(v) and v > 0.0 for v in value)
    return rule


def _finite_nonzero_3(value) -> bool:
    return len(value) == 3 and all(math.isfinite(v) for v in value) and any(value)


def _valid_frame(value: str) -> bool:
    return bool(value) and ' ' not in value


def _optional_frame(value: str) -> bool:
    return ' ' not in value


class EstimatorNode(Node):
    """Observers of Table 4.6: IMU + encoders (+ platform) -> tether/state, vehicle/odom."""

    NODE_NAME = 'estimator'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.params = declare_system_parameters(self)
        self.mode = declare_validated(self, 'mode', 'general', "observer: 'general' (IMU + "
                                      "encoders, Sect. 4.7) or 'planar' (IMU only, Sect. 4.8)",
                                      'choice', choices=MODES, read_only=True)
        rate_hz = declare_validated(self, 'publish_rate_hz', 100.0, 'rate of tether/state and '
                                    'vehicle/odom (on imu/data stamps)', 'Hz', min=1.0,
                                    max=1000.0, read_only=True)
        self.required_world_frame = declare_validated(
            self, 'world_frame_id', '', "world frame of vehicle/odom (REP-105); '' = the "
            "frame of platform/odom ('odom' before the first one); a name = platform/odom "
            'must use it', 'frame', rule=_optional_frame,
            rule_text='must be empty or a frame name without spaces', read_only=True)
        self.world_frame_id = self.required_world_frame or DEFAULT_WORLD_FRAME
        self.base_frame_id = declare_validated(
            self, 'base_frame_id', 'base_link', 'child frame of vehicle/odom (FLU body)',
            'frame', rule=_valid_frame, rule_text='must be a non-empty frame name',
            read_only=True)
        platform_required = declare_validated(
            self, 'platform_required', True, 'general mode: publish only with fresh '
            'platform/odom (false: a platform at rest at the origin until the first one)',
            'bool', read_only=True)
        timeouts = {name: declare_validated(
            self, f'stale_timeout.{name}_s', default, f'age after which {name} is stale', 's',
            min=1e-3, max=60.0, read_only=True)
            for name, default in DEFAULT_STALE_TIMEOUTS_S.items()}
        gap_horizon_s = declare_validated(
            self, 'gap_horizon_s', 0.5, 'longest gap of a needed input (imu, encoders, '
            'platform) that the observer\'s prediction bridges, published as degraded; after '
            'it nothing is published', 's', min=0.0, max=10.0, read_only=True)
        recovery_s = declare_validated(
            self, 'gap_recovery_s', 0.35, 'after a withheld gap, how long the estimate stays '
            'degraded (recovering) once every needed input is fresh again: the observer '
            're-converges (6.6 eps for 1 % of the rate errors)', 's', min=0.0, max=10.0,
            read_only=True)
        diagnostics_period_s = declare_validated(
            self, 'diagnostics_period_s', 1.0, 'period of the /diagnostics status', 's',
            min=0.01, max=60.0, read_only=True)
        observer = self._make_observer()
        self.core = EstimatorSupervisor(self.params, observer, EstimatorSupervisorConfig(
            mode=self.mode, publish_rate_hz=rate_hz, platform_required=platform_required,
            stale_timeouts_s=timeouts, gap_horizon_s=gap_horizon_s, recovery_s=recovery_s,
            start='triad',
            magnetic_field_enu_t=self._magnetic_field_enu_t))
        self._rates = {name: RateMeter() for name in INPUTS}
        self._accel_msg: AccelStamped | None = None
        self._health_published = None

        self._tether_pub = self.create_publisher(JointState, 'tether/state', SENSOR)
        self._odom_pub = self.create_publisher(Odometry, 'vehicle/odom', SENSOR)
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
        # The watchdog as before: it acts after the IMU silence watchdog_silence_s. While the
        # IMU is bridged a second timer runs it at the publish rate, so the predicted estimate
        # keeps the controller's stream (created and destroyed with the bridging).
        self.create_timer(self.core.watchdog_silence_s, self._watchdog)
        self._bridging_period_s = max(1.0 / rate_hz, _BRIDGING_MIN_PERIOD_S)
        self._bridging_timer = None
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(), hardware_id='estimator',
                                                 period_s=diagnostics_period_s)
        self._diagnostics.add('inputs', self._inputs_status)
        self._diagnostics.add('estimate', self._estimate_status)

    # --- parameters ----------------------------------------------------------------------

    def _make_observer(self):
        """Declare the observer parameters of both modes and build the selected observer."""
        general = GeneralObserverConfig()
        attitude = AttitudeFilterConfig()
        g = {
            'eps_s': declare_validated(self, 'observer.eps_s', general.eps_s, 'HGO eps (4.85)',
                                       's', min=1e-4, max=10.0, read_only=True),
            'alphas': list(declare_validated(
                self, 'observer.alphas', list(general.alphas), 'HGO (alpha_1, alpha_2), '
                's^2 + alpha_1 s + alpha_2 Hurwitz', '-', rule=_positive_values(2),
                rule_text='must be 2 values > 0 (Hurwitz)', read_only=True)),
            'eps_transient_s': declare_validated(
                self, 'observer.eps_transient_s', 0.0, 'switched gain (Sect. 4.9.2): eps '
                'during the first gain_switch_time_s; 0 = one gain', 's', min=0.0, max=10.0,
                read_only=True),
            'gain_switch_time_s': declare_validated(
                self, 'observer.gain_switch_time_s', general.gain_switch_time_s,
                'duration of the transient gain', 's', min=1e-3, max=600.0, read_only=True),
            'max_sample_period_s': declare_validated(
                self, 'observer.max_sample_period_s', general.max_sample_period_s,
                'largest encoder period (<= eps)', 's', min=1e-5, max=1.0, read_only=True),
            'min_link_force_n': declare_validated(
                self, 'observer.min_link_force_n', general.min_link_force_n, 'below this |f_L| '
                'the attitude is predicted only (4.106)', 'N', min=1e-3, max=1e3,
                read_only=True),
            'input_delay_s': declare_validated(
                self, 'observer.input_delay_s', general.input_delay_s, 'f_R acting at a '
                'sample is the controller/compensator value stamped this much earlier (command '
                'link + rotor lag)', 's', min=0.0, max=MAX_INPUT_DELAY_S, read_only=True),
            'max_link_rate_m_s': declare_validated(
                self, 'observer.max_link_rate_m_s', general.max_link_rate_m_s,
                "saturation of l' (peaking)", 'm/s', min=1e-3, max=100.0, read_only=True),
            'max_angle_rate_rad_s': declare_validated(
                self, 'observer.max_angle_rate_rad_s', general.max_angle_rate_rad_s,
                "saturation of phi', delta'", 'rad/s', min=1e-3, max=100.0, read_only=True),
            'magnetic_field_enu_t': tuple(declare_validated(
                self, 'observer.magnetic_field_enu_t', list(DEFAULT_MAGNETIC_FIELD_ENU_T),
                'Earth field h_W in ENU (direction used)', 'T', rule=_finite_nonzero_3,
                rule_text='must be 3 finite values, not all zero', read_only=True)),
        }
        self._magnetic_field_enu_t = g['magnetic_field_enu_t']
        kp = declare_validated(self, 'observer.attitude_kp_1_s', attitude.kp_1_s,
                               'complementary filter k_P', '1/s', min=1e-3, max=100.0,
                               read_only=True)
        ki = declare_validated(self, 'observer.attitude_ki_1_s2', attitude.ki_1_s2,
                               'complementary filter k_I (0: no gyro bias estimate)', '1/s^2',
                               min=0.0, max=1e3, read_only=True)
        planar = PlanarObserverConfig()
        p = {name: declare_validated(self, f'planar.{name}', getattr(planar, name), text, unit,
                                     min=low, max=high, read_only=True)
             for name, text, unit, low, high in (
                 ('eps_s', 'planar HGO eps (4.100)', 's', 1e-4, 10.0),
                 ('max_sample_period_s', 'largest IMU period (<= eps)', 's', 1e-5, 1.0),
                 ('discount_rate_1_s', 'lambda of the prediction errors', '1/s', 1e-3, 1e3),
                 ('min_link_force_n', 'below this |f_L| predict only (4.106)', 'N', 1e-3, 1e3),
                 ('max_elevation_rate_rad_s', "saturation of phi'", 'rad/s', 1e-3, 100.0),
                 ('max_elevation_accel_rad_s2', "saturation of phi''", 'rad/s^2', 1e-3, 1e4))}
        p['alphas'] = list(declare_validated(
            self, 'planar.alphas', list(planar.alphas), 'planar HGO (alpha_1..alpha_3), '
            'Hurwitz', '-', rule=_positive_values(3), rule_text='must be 3 values > 0 '
            '(Hurwitz)', read_only=True))
        p['sign_from_link_type'] = declare_validated(
            self, 'planar.sign_from_link_type', planar.sign_from_link_type, 'use the link '
            "type's sign of eta (cable +, strut -) and run one observer", 'bool',
            read_only=True)
        try:
            if self.mode == 'general':
                eps_transient = g.pop('eps_transient_s') or None
                config = GeneralObserverConfig(
                    eps_transient_s=eps_transient,
                    attitude=AttitudeFilterConfig(kp_1_s=kp, ki_1_s2=ki), **g)
                return GeneralObserver(self.params, config)
            return PlanarObserver(self.params, PlanarObserverConfig(**p))
        except ValueError as exc:
            prefix = 'observer' if self.mode == 'general' else 'planar'
            raise ParameterError(f'{prefix}.* (mode={self.mode})', '', str(exc)) from exc

    # --- inputs --------------------------------------------------------------------------

    def _reject(self, name: str, exc: Exception) -> None:
        self.core.count_malformed(name)
        self.get_logger().warn(f'malformed {name} message dropped: {exc}',
                               throttle_duration_sec=5.0)

    def _on_mag(self, msg: MagneticField) -> None:
        self._rates['mag'].tick()
        m = msg.magnetic_field
        values = np.array([m.x, m.y, m.z], dtype=float)
        if not np.all(np.isfinite(values)) or not np.any(values):
            self._reject('mag', MalformedMessage(f'imu/mag field {values.tolist()} is not '
                                                 'finite and non-zero'))
            return
        self.core.on_mag(time.monotonic(), stamp_to_seconds(msg.header.stamp), values)

    def _on_imu(self, msg: Imu) -> None:
        self._rates['imu'].tick()
        mag = self.core.mag_for_imu()
        if mag is None:
            return
        try:
            sample = imu_from_msg(msg, mag)
        except (MalformedMessage, ValueError) as exc:
            self._reject('imu', exc)
            return
        self._publish(self.core.on_imu(time.monotonic(), sample))

    def _on_winch(self, msg: JointState) -> None:
        self._rates['winch'].tick()
        try:
            sample = link_length_from_msg(msg)
        except (MalformedMessage, ValueError) as exc:
            self._reject('winch', exc)
            return
        self.core.on_link_length(time.monotonic(), sample)
        self._report()

    def _on_gimbal(self, msg: JointState) -> None:
        self._rates['gimbal'].tick()
        try:
            sample = gimbal_from_msg(msg)
        except (MalformedMessage, ValueError) as exc:
            self._reject('gimbal', exc)
            return
        self.core.on_gimbal(time.monotonic(), sample)
        self._report()

    def _on_platform(self, msg: Odometry) -> None:
        self._rates['platform'].tick()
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
        try:
            inputs = compensator_from_msg(msg)
        except (MalformedMessage, ValueError) as exc:
            self._reject('inputs', exc)
            return
        self.core.on_inputs(time.monotonic(), inputs)

    # --- publishing ------------------------------------------------------------------------

    def _watchdog(self) -> None:
        """The publish step without IMU samples (the supervisor decides)."""
        self._publish(self.core.on_watchdog(time.monotonic()))

    def _publish(self, output: EstimateOutput | None) -> None:
        """Publish ``estimator/health`` if it changed, then the estimate (if any)."""
        self._report()
        if output is None:
            return
        estimate = output.estimate
        platform = self.core.platform if self.mode == 'general' else PlatformState.static()
        self._tether_pub.publish(tether_joint_state(estimate.t_s, estimate.state,
                                                    estimate.link_force_n))
        self._odom_pub.publish(vehicle_odometry(estimate.t_s, estimate.state, platform,
                                                self.world_frame_id, self.base_frame_id))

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
        values: dict[str, Any] = {'mode': self.mode, 'published': core.published,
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
        if not values.get('converged', False):
            reason = 'prediction only' if values.get('prediction_only') else 'not converged'
            return WARN, reason, values
        return OK, 'converged', values


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``estimator``."""
    run_node(EstimatorNode, args)


if __name__ == '__main__':
    main()
