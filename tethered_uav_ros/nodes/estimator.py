"""Node ``estimator``: the observers of Table 4.6 behind the tether-state topics.

A thin adapter: messages are converted by :mod:`tethered_uav_ros.nodes.conversions` and fed,
time-stamped, to a :class:`~tethered_uav_ros.estimation.base.StateEstimator`:

- ``mode: general``: :class:`~tethered_uav_ros.estimation.hgo.GeneralObserver` (attitude
  complementary filter + high-gain observer of ``q``, IMU + winch + gimbal encoders +
  platform motion, Sect. 4.7).
- ``mode: planar``: :class:`~tethered_uav_ros.estimation.planar.PlanarObserver` (IMU only,
  fixed length, static platform, two observers for the sign of ``eta``, Sect. 4.8).

Subscribes ``imu/data``, ``imu/mag``, ``winch/joint_state``, ``gimbal/joint_state``,
``platform/odom``, ``platform/accel`` (sensor-data QoS) and ``controller/compensator`` (the
applied thrust, its rate and the winch force). Publishes ``tether/state`` and
``vehicle/odom`` (sensor-data QoS) at ``publish_rate_hz``, stamped with the time of the
newest accepted sample (the estimate is predicted to it, never beyond), in the world frame of
the platform's odometry (``p_R = p_C + l R_C d`` lives where ``p_C`` does; ``odom``, REP-105's
continuous frame, before the first one), or in ``world_frame_id`` when that is set, and then
``platform/odom`` in any other frame is rejected.

Triggering: the IMU drives the output. The IMU callback that feeds a sample at least
``(1 - 0.25) / publish_rate_hz`` after the last published stamp publishes at once, with no
timer wait (IMU at 100 Hz and ``publish_rate_hz: 50``: every other sample). The quarter period
of slack keeps the rate when the IMU runs at exactly ``publish_rate_hz`` with stamp jitter;
counting from the last published stamp (not from a fixed grid) keeps it when the IMU stamps
jitter by several milliseconds (a loaded autopilot link), where a grid restarted by every late
sample loses estimates. The stamp is the newest accepted sample's, which is that IMU sample's
unless an encoder sample is newer. A watchdog timer (period ``max(0.1 s, 1 / publish_rate_hz)``)
covers the IMU's absence: when no IMU sample was accepted for one watchdog period it runs the
same publish step, so the stale inputs are reported (and nothing is published) once the IMU
is stale, and until then (an IMU silence between the watchdog period and
``stale_timeout.imu_s``; none with the defaults, both 0.1 s) the estimate predicted to the
newest sample (an encoder's) is published at the watchdog's rate. A stamp is never published
twice (the controller would drop the repeat).

Start-up (general mode): once a magnetometer sample, an IMU sample and every encoder sample
have arrived, the observer is initialised quasi-statically (Sect. 4.8.3): ``q`` from the
encoders with zero rates, ``R_R`` from the TRIAD of the accelerometer (taken as gravity) and
the magnetometer; from then on every sample is fed. IMU samples need a magnetometer sample
first (the TRIAD (4.81) uses it); the newest one is used with each IMU sample.

Safe behaviour (documented in docs/nodes.md): ``tether/state`` and ``vehicle/odom`` are not
published while the IMU, a needed encoder or (``platform_required``) the platform odometry is
older than its stale timeout; ``/diagnostics`` then reports STALE (inputs) and ERROR
(estimate) naming the stale inputs. Without ``controller/compensator`` (before the controller
engages, or stale) the observer keeps the last applied inputs, the general observer runs
prediction-only for the attitude (reported), and the estimate is still published. Malformed
messages (missing names, non-finite values, zero stamps, non-unit quaternions) are counted per
topic, logged (throttled) and dropped; out-of-order stamps are counted and dropped.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import numpy as np
from geometry_msgs.msg import AccelStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import Imu, JointState, MagneticField

from tethered_uav_ros.core.frames import E3
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.estimation.attitude import AttitudeFilterConfig, triad
from tethered_uav_ros.estimation.hgo import (DEFAULT_MAGNETIC_FIELD_ENU_T, MAX_INPUT_DELAY_S,
                                             GeneralObserver, GeneralObserverConfig)
from tethered_uav_ros.estimation.planar import PlanarObserver, PlanarObserverConfig
from tethered_uav_ros.nodes.conversions import (
    compensator_from_msg, gimbal_from_msg, imu_from_msg,
    link_length_from_msg, platform_state_from_msgs, tether_joint_state, vehicle_odometry)
from tethered_uav_ros.ros.diagnostics import (ERROR, OK, STALE, WARN, DiagnosticsPublisher,
                                              RateMeter, Staleness)
from tethered_uav_ros.ros.messages import MalformedMessage, stamp_to_seconds
from tethered_uav_ros.ros.parameters import (ParameterError, declare_system_parameters,
                                             declare_validated)
from tethered_uav_ros.ros.process import run_node
from tethered_uav_ros.ros.qos import SENSOR

MODES = ('general', 'planar')
INPUTS = ('imu', 'mag', 'winch', 'gimbal', 'platform', 'platform_accel', 'inputs')
#: Smallest sine of the angle between gravity and the magnetic field (body and world) for the
#: start-up TRIAD; below it the start attitude is the identity (corrected later by (4.81)).
_START_MIN_SIN = 0.1
#: World frame of vehicle/odom before the first platform/odom (REP-105's continuous frame).
DEFAULT_WORLD_FRAME = 'odom'
#: Slack of the publish period for IMU stamp jitter [fraction of the period].
_JITTER_FRACTION = 0.25
#: Shortest period of the watchdog that publishes (or reports) without IMU samples [s]; it
#: acts after an IMU silence of one watchdog period, longer than a late batch of samples.
_WATCHDOG_PERIOD_S = 0.1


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
        self.platform_required = declare_validated(
            self, 'platform_required', True, 'general mode: publish only with fresh '
            'platform/odom (false: a platform at rest at the origin until the first one)',
            'bool', read_only=True)
        timeouts = {'imu': 0.1, 'mag': 1.0, 'winch': 0.1, 'gimbal': 0.1, 'platform': 0.5,
                    'platform_accel': 0.5, 'inputs': 0.2}
        self._stale = {name: Staleness(declare_validated(
            self, f'stale_timeout.{name}_s', default, f'age after which {name} is stale', 's',
            min=1e-3, max=60.0, read_only=True)) for name, default in timeouts.items()}
        diagnostics_period_s = declare_validated(
            self, 'diagnostics_period_s', 1.0, 'period of the /diagnostics status', 's',
            min=0.01, max=60.0, read_only=True)
        self.observer = self._make_observer()
        self._field_w = np.array(self._magnetic_field_enu_t)

        self._rates = {name: RateMeter() for name in INPUTS}
        self._malformed = dict.fromkeys(INPUTS, 0)
        self._out_of_order = dict.fromkeys(INPUTS, 0)
        self._last_stamp = dict.fromkeys(INPUTS, -math.inf)
        self._mag_flu: np.ndarray | None = None
        self._latest_imu = None
        self._latest_length = None
        self._latest_gimbal = None
        self._accel_msg: AccelStamped | None = None
        self._platform: PlatformState = PlatformState.static()
        self._initialized = self.mode == 'planar'
        self._t_estimate = -math.inf
        self._period_s = 1.0 / rate_hz
        self._last_due_s = -math.inf
        self._published_stamp_s = -math.inf
        self._published = 0
        self._published_by_watchdog = 0
        self._withheld_reason = 'no samples yet'
        self._last_estimate = None

        self._tether_pub = self.create_publisher(JointState, 'tether/state', SENSOR)
        self._odom_pub = self.create_publisher(Odometry, 'vehicle/odom', SENSOR)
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
        self._watchdog_s = max(_WATCHDOG_PERIOD_S, self._period_s)
        self.create_timer(self._watchdog_s, self._watchdog)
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

    def _accept(self, name: str, t_s: float) -> bool:
        """Mark an input's arrival; False (counted) for a stamp older than the last one."""
        self._rates[name].tick()
        if t_s < self._last_stamp[name]:
            self._out_of_order[name] += 1
            return False
        self._last_stamp[name] = t_s
        self._stale[name].mark()
        return True

    def _reject(self, name: str, exc: Exception) -> None:
        self._rates[name].tick()
        self._malformed[name] += 1
        self.get_logger().warn(f'malformed {name} message dropped: {exc}',
                               throttle_duration_sec=5.0)

    def _on_mag(self, msg: MagneticField) -> None:
        m = msg.magnetic_field
        values = np.array([m.x, m.y, m.z], dtype=float)
        if not np.all(np.isfinite(values)) or not np.any(values):
            self._reject('mag', MalformedMessage(f'imu/mag field {values.tolist()} is not '
                                                 'finite and non-zero'))
            return
        if self._accept('mag', stamp_to_seconds(msg.header.stamp)):
            self._mag_flu = values

    def _on_imu(self, msg: Imu) -> None:
        if self.mode == 'general' and self._mag_flu is None:
            self._rates['imu'].tick()
            self._withheld_reason = 'waiting for the first imu/mag sample'
            return
        mag = self._mag_flu if self._mag_flu is not None else np.zeros(3)
        try:
            sample = imu_from_msg(msg, mag)
        except (MalformedMessage, ValueError) as exc:
            self._reject('imu', exc)
            return
        if not self._accept('imu', sample.t_s):
            return
        self._latest_imu = sample
        if self._ready_to_feed():
            self.observer.update_imu(sample)
            self._t_estimate = max(self._t_estimate, sample.t_s)
            if self._publish_due(sample.t_s):
                self._publish()

    def _on_winch(self, msg: JointState) -> None:
        try:
            sample = link_length_from_msg(msg)
        except MalformedMessage as exc:
            self._reject('winch', exc)
            return
        if not self._accept('winch', sample.t_s):
            return
        self._latest_length = sample
        if self._ready_to_feed():
            self.observer.update_link_length(sample)
            self._t_estimate = max(self._t_estimate, sample.t_s)

    def _on_gimbal(self, msg: JointState) -> None:
        try:
            sample = gimbal_from_msg(msg)
        except MalformedMessage as exc:
            self._reject('gimbal', exc)
            return
        if not self._accept('gimbal', sample.t_s):
            return
        self._latest_gimbal = sample
        if self._ready_to_feed():
            self.observer.update_gimbal(sample)
            self._t_estimate = max(self._t_estimate, sample.t_s)

    def _on_platform(self, msg: Odometry) -> None:
        try:
            frame = msg.header.frame_id
            if self.required_world_frame and frame not in ('', self.required_world_frame):
                raise MalformedMessage(f'platform/odom frame_id {frame!r} is not the world '
                                       f'frame {self.required_world_frame!r}')
            accel = self._accel_msg if self._stale['platform_accel'].level() == OK else None
            platform = platform_state_from_msgs(msg, accel)
        except (MalformedMessage, ValueError) as exc:
            self._reject('platform', exc)
            return
        t_s = stamp_to_seconds(msg.header.stamp)
        if not self._accept('platform', t_s):
            return
        self._platform = platform
        if not self.required_world_frame and msg.header.frame_id:
            self.world_frame_id = msg.header.frame_id
        self.observer.set_platform(platform, t_s)

    def _on_platform_accel(self, msg: AccelStamped) -> None:
        values = [msg.accel.linear.x, msg.accel.linear.y, msg.accel.linear.z,
                  msg.accel.angular.x, msg.accel.angular.y, msg.accel.angular.z]
        if not all(math.isfinite(v) for v in values):
            self._reject('platform_accel', MalformedMessage(f'platform/accel {values} is not '
                                                            'finite'))
            return
        if self._accept('platform_accel', stamp_to_seconds(msg.header.stamp)):
            self._accel_msg = msg

    def _on_inputs(self, msg: JointState) -> None:
        try:
            data = compensator_from_msg(msg)
        except MalformedMessage as exc:
            self._reject('inputs', exc)
            return
        if self._accept('inputs', data.t_s):
            self.observer.set_inputs(data.t_s, data.thrust_n, data.thrust_rate_n_s,
                                     data.winch_force_n)

    # --- start-up and publishing -----------------------------------------------------------

    def _needed_encoders(self) -> tuple[str, ...]:
        if self.mode == 'planar':
            return ()
        return ('gimbal',) if self.params.actuator.mode == 'fixed' else ('winch', 'gimbal')

    def _ready_to_feed(self) -> bool:
        """Whether samples go to the observer (after the quasi-static initialisation)."""
        if not self._initialized:
            self._try_initialize()
        return self._initialized

    def _try_initialize(self) -> None:
        latest = {'winch': self._latest_length, 'gimbal': self._latest_gimbal}
        missing = [name for name in self._needed_encoders() if latest[name] is None]
        if self._latest_imu is None or missing:
            self._withheld_reason = 'waiting for the first samples of ' + ', '.join(
                (['imu'] if self._latest_imu is None else []) + missing)
            return
        imu, gimbal = self._latest_imu, self._latest_gimbal
        length = (self.params.actuator.fixed_length_m if self._latest_length is None
                  else self._latest_length.length_m)
        rotation = triad(imu.specific_force_flu, E3, imu.mag_flu_tesla, self._field_w,
                         _START_MIN_SIN)
        t_s = max(s.t_s for s in (imu, gimbal, self._latest_length) if s is not None)
        state = TetherState(q=(length, gimbal.elevation_rad, gimbal.azimuth_rad),
                            q_dot=np.zeros(3),
                            rotation_wr=np.eye(3) if rotation is None else rotation,
                            omega_r=imu.gyro_flu)
        # At rest the accelerometer reads gravity: a TRIAD attitude good to a few degrees (on
        # a moving deck, its accelerations), so the observer's outlier gate acts at once.
        trusted = rotation is not None and self.mode == 'general'
        if trusted:
            self.observer.initialize(t_s, state, attitude_trusted=True)
        else:
            self.observer.initialize(t_s, state)
        self._t_estimate = t_s
        self._initialized = True
        self.get_logger().info(f'observer initialised at t={t_s:.3f} s: q={state.q.tolist()}')

    def stale_inputs(self) -> list[str]:
        """Inputs whose age exceeds their timeout and without which nothing is published."""
        needed = ['imu', *self._needed_encoders()]
        if self.mode == 'general' and self.platform_required:
            needed.append('platform')
        return [name for name in needed if self._stale[name].level() != OK]

    def _publish_due(self, t_s: float) -> bool:
        """Whether the IMU sample at ``t_s`` [s] is due (module docstring); records it."""
        if t_s < self._last_due_s + (1.0 - _JITTER_FRACTION) * self._period_s:
            return False
        self._last_due_s = t_s
        return True

    def _watchdog(self) -> None:
        """The publish step without IMU samples (reports stale inputs, predicts to encoders)."""
        if self._stale['imu'].age_s() >= self._watchdog_s:
            if self._publish():
                self._published_by_watchdog += 1

    def _publish(self) -> bool:
        """Publish the estimate at the newest accepted sample; False if withheld or a repeat."""
        stale = self.stale_inputs()
        if stale:
            self._withheld_reason = 'stale: ' + ', '.join(stale)
            return False
        if not self._initialized or not self._t_estimate > self._published_stamp_s:
            return False
        estimate = self.observer.estimate(self._t_estimate)
        self._last_estimate = estimate
        stamp = self._t_estimate
        platform = self._platform if self.mode == 'general' else PlatformState.static()
        self._tether_pub.publish(tether_joint_state(stamp, estimate.state, estimate.link_force_n))
        self._odom_pub.publish(vehicle_odometry(stamp, estimate.state, platform,
                                                self.world_frame_id, self.base_frame_id))
        self._published += 1
        self._published_stamp_s = stamp
        self._withheld_reason = ''
        return True

    # --- diagnostics ---------------------------------------------------------------------

    def _inputs_status(self) -> tuple[int, str, Mapping[str, Any]]:
        stale = self.stale_inputs()
        values: dict[str, Any] = {}
        for name in INPUTS:
            values[f'{name}_rate_hz'] = self._rates[name].rate_hz()
            values[f'{name}_age_s'] = self._stale[name].age_s()
            values[f'{name}_malformed'] = self._malformed[name]
            values[f'{name}_out_of_order'] = self._out_of_order[name]
        if stale:
            return STALE, 'stale: ' + ', '.join(stale), values
        optional = [name for name in ('mag', 'inputs') if self._stale[name].level() != OK]
        if optional:
            return WARN, 'stale (estimate still published): ' + ', '.join(optional), values
        return OK, 'ok', values

    def _estimate_status(self) -> tuple[int, str, Mapping[str, Any]]:
        values: dict[str, Any] = {'mode': self.mode, 'published': self._published,
                                  'published_by_watchdog': self._published_by_watchdog,
                                  'publishing': not self._withheld_reason,
                                  'initialized': self._initialized}
        estimate = self._last_estimate
        if estimate is not None:
            health = estimate.health
            values.update({'converged': health.converged,
                           'prediction_only': health.prediction_only,
                           'eta_sign': health.eta_sign, 'sign_confirmed': health.sign_confirmed,
                           't_s': estimate.t_s, 'link_force_n': estimate.link_force_n,
                           'link_length_m': estimate.state.q[0],
                           'elevation_rad': estimate.state.q[1],
                           'azimuth_rad': estimate.state.q[2]})
        if self._withheld_reason:
            return ERROR, f'not publishing: {self._withheld_reason}', values
        if not values.get('converged', False):
            reason = 'prediction only' if values.get('prediction_only') else 'not converged'
            return WARN, reason, values
        return OK, 'converged', values


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``estimator``."""
    run_node(EstimatorNode, args)


if __name__ == '__main__':
    main()
