"""Node ``sim``: the hardware-in-the-loop simulator (``docs/simulator.md``).

Runs :class:`tethered_uav_ros.sim.hil.HilSimulator` in a background thread on the wall clock.
The plant is reachable only through the real device protocols on 127.0.0.1 (PX4-like MAVLink
autopilot on UDP, ODrive ASCII winch and gimbal encoder board on TCP), plus these topics:

- ``platform/odom`` (``nav_msgs/Odometry``, sensor QoS): pose of ``F_C`` (``O_C`` and
  ``R_C``) in the world frame (ENU); twist in the child frame ``F_C``: linear ``v_C =
  R_C^T p_C'``, angular ``omega_C`` (4.13)-(4.14);
- ``platform/accel`` (``geometry_msgs/AccelStamped``, frame ``F_C``): linear ``v_C'``, the
  time derivative of the ``F_C`` vector ``v_C`` (not the acceleration expressed in ``F_C``,
  which is ``v_C' + omega_C x v_C``), angular ``omega_C'``;
- ``sim/truth/tether_state`` (``sensor_msgs/JointState``, layout of ``tether/state``: names
  ``link_length``, ``elevation``, ``azimuth``; position ``q``, velocity ``q'``, effort
  ``[f_L, 0, 0]`` with the true link force [N]);
- ``sim/truth/vehicle_odom`` (world ENU pose, body FLU twist, child frame ``base_link``);
- ``sim/truth/wrench`` (applied thrust in ``force.z`` [N], body torque FLU [N m]);
- ``sim/truth/markers`` (``visualization_msgs/MarkerArray``, ``markers.rate_hz``): the true
  geometry for rviz and Foxglove (:mod:`tethered_uav_ros.nodes.markers`,
  ``docs/visualization.md``), from the same truth and stamp as the topics above;
- ``/diagnostics``: real-time factor, overruns, link force, the autopilot's armed state,
  mode and failsafe, the device emulators' state.
"""

from __future__ import annotations

import math
import sys
import threading
from typing import Any, Mapping

import numpy as np
from geometry_msgs.msg import AccelStamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import JointState

from tethered_uav_ros.core.frames import quaternion_xyzw_from_rotation
from tethered_uav_ros.nodes.common import (ERROR, OK, SENSOR, WARN, DiagnosticsPublisher,
                                           ParameterError, declare_system_parameters,
                                           declare_validated, run_node, tolerate_shutdown)
from tethered_uav_ros.nodes.markers import MarkerPublisher
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.protocols.mavlink_px4 import px4_mode_name
from tethered_uav_ros.protocols.gimbal_board import MAX_COUNTS, GimbalCalibration
from tethered_uav_ros.sim.hil import (AUTOPILOT_CLOCKS, DEFAULT_GIMBAL_PORT,
                                      DEFAULT_WINCH_PORT, PLATFORM_KINDS, GimbalSettings,
                                      HilConfig, HilSimulator, HilTruth, ImuSettings,
                                      PlatformSpec, WinchSettings)
from tethered_uav_ros.sim.plant import LINK_MODELS
from tethered_uav_ros.sim.platform_motion import HEADING_MODES
from tethered_uav_ros.sim.px4_emulator import OffboardLossAction
from tethered_uav_ros.viz.scene import flight_state_from_truth

TETHER_JOINTS = ('link_length', 'elevation', 'azimuth')
#: Below this measured real-time factor the diagnostics warn (10 % slack for scheduling).
_RTF_WARN = 0.9


def _finite_vector3(value: Any) -> bool:
    """Return whether ``value`` is three finite numbers."""
    return len(value) == 3 and all(math.isfinite(v) for v in value)


class SimNode(Node):
    """The hardware-in-the-loop simulator: plant + platform behind emulated PX4, winch, gimbal.

    Publishes platform/odom, platform/accel, sim/truth/{tether_state,vehicle_odom,wrench,
    markers} and /diagnostics; serves MAVLink on UDP (PX4 SITL ports) and the winch and gimbal
    protocols on TCP 127.0.0.1.
    """

    NODE_NAME = 'sim'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.params = declare_system_parameters(self)
        config = self._declare_config()
        link = self.params.link
        if self.params.actuator.mode != 'fixed' and not (
                link.length_min_m <= config.initial_link_length_m <= link.length_max_m):
            raise ParameterError('initial.link_length', config.initial_link_length_m,
                                 f'must lie in [link.length_min, link.length_max] = '
                                 f'[{link.length_min_m}, {link.length_max_m}] m')
        self.publish_rate_hz = self._param('publish_rate_hz', 100.0, 'rate of the platform and '
                                           'truth topics', 'Hz', min=1.0, max=1000.0)
        self.world_frame = self._param('world_frame', 'world', 'frame_id of world (ENU) poses',
                                       'frame name')
        self.platform_frame = self._param('platform_frame', 'platform', 'frame id of F_C',
                                          'frame name')
        self.vehicle_frame = self._param('vehicle_frame', 'base_link', 'frame id of the '
                                         'vehicle body (FLU)', 'frame name')
        diagnostics_period_s = self._param('diagnostics_period_s', 1.0, 'period of the '
                                           '/diagnostics status', 's', min=0.01, max=60.0)
        try:
            self.sim = HilSimulator(self.params, config)
            self.sim.start()
        except OSError as exc:
            raise ValueError(f'px4.listen_port / winch.port / gimbal.port: cannot bind on '
                             f'127.0.0.1 ({exc}); choose free ports') from exc
        self._odom_pub = self.create_publisher(Odometry, 'platform/odom', SENSOR)
        self._accel_pub = self.create_publisher(AccelStamped, 'platform/accel', SENSOR)
        self._tether_pub = self.create_publisher(JointState, 'sim/truth/tether_state', SENSOR)
        self._vehicle_pub = self.create_publisher(Odometry, 'sim/truth/vehicle_odom', SENSOR)
        self._wrench_pub = self.create_publisher(WrenchStamped, 'sim/truth/wrench', SENSOR)
        self._markers = MarkerPublisher(self, 'sim/truth/markers', self.params.link, 'truth')
        self.create_timer(1.0 / self.publish_rate_hz, self._publish)
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(), hardware_id='hil_sim',
                                                 period_s=diagnostics_period_s)
        self._diagnostics.add('simulator', self._sim_status)
        self._diagnostics.add('autopilot', self._autopilot_status)
        self._diagnostics.add('devices', self._device_status)
        self._thread_error: str | None = None
        self._fault_logged = False
        self._thread = threading.Thread(target=self._run, name='hil_sim', daemon=True)
        self._thread.start()
        emulator = self.sim.emulator_config
        self.get_logger().info(
            f'{self.NODE_NAME}: {self.params.link.link_type} link '
            f'({config.link_model} model), actuator {self.params.actuator.mode}, platform '
            f'{config.platform.kind}; PX4 MAVLink on udp 127.0.0.1:{emulator.bind_port} '
            f'(sends to {emulator.send_port}), winch ODrive on '
            f'{self.sim.winch_emulator.url}, gimbal board on {self.sim.gimbal_emulator.url}; '
            'the vehicle is held at the initial state until armed')

    # --- parameters ---------------------------------------------------------------------------

    def _param(self, name: str, default: Any, description: str, unit: str, **rules: Any) -> Any:
        return declare_validated(self, name, default, description, unit, read_only=True,
                                 **rules)

    def _vector(self, name: str, default: list, description: str, unit: str) -> tuple:
        return tuple(self._param(name, default, description, unit, rule=_finite_vector3,
                                 rule_text='must be 3 finite numbers'))

    def _declare_config(self) -> HilConfig:
        p = self._param
        platform = PlatformSpec(
            kind=p('platform.kind', 'static', 'platform motion', 'choice',
                   choices=PLATFORM_KINDS),
            position_w=self._vector('platform.position', [0.0, 0.0, 0.0], 'p_C at t = 0 '
                                    '(circle: the centre) in the world frame ENU', 'm'),
            yaw_rad=p('platform.yaw', 0.0, 'heading of F_C', 'rad', min=-10.0, max=10.0),
            velocity_w=self._vector('platform.velocity', [0.0, 0.0, 0.0], 'world velocity of '
                                    'the constant_velocity platform', 'm/s'),
            circle_radius_m=p('platform.circle_radius', 2.0, 'circle radius', 'm', min=1e-3,
                              max=1e4),
            circle_rate_rad_s=p('platform.circle_rate', 0.2, 'circle angular rate', 'rad/s',
                                min=-10.0, max=10.0),
            circle_heading=p('platform.circle_heading', 'tangent', 'heading of F_C on the '
                             'circle', 'choice', choices=HEADING_MODES),
            heave_amplitude_m=p('platform.heave_amplitude', 0.0, 'ship heave amplitude', 'm',
                                min=0.0, max=20.0),
            heave_frequency_rad_s=p('platform.heave_frequency', 0.0, 'ship heave frequency',
                                    'rad/s', min=0.0, max=20.0),
            roll_amplitude_rad=p('platform.roll_amplitude', 0.0, 'ship roll amplitude', 'rad',
                                 min=0.0, max=1.0),
            roll_frequency_rad_s=p('platform.roll_frequency', 0.0, 'ship roll frequency',
                                   'rad/s', min=0.0, max=20.0),
            pitch_amplitude_rad=p('platform.pitch_amplitude', 0.0, 'ship pitch amplitude',
                                  'rad', min=0.0, max=1.0),
            pitch_frequency_rad_s=p('platform.pitch_frequency', 0.0, 'ship pitch frequency',
                                    'rad/s', min=0.0, max=20.0),
            forward_speed_m_s=p('platform.forward_speed', 0.0, 'ship speed along its heading',
                                'm/s', min=-50.0, max=50.0),
            yaw_rate_rad_s=p('platform.yaw_rate', 0.0, 'ship turn rate', 'rad/s', min=-5.0,
                             max=5.0))
        imu = ImuSettings(
            rate_hz=p('imu.rate_hz', 200.0, 'IMU sample rate the noise is scaled for', 'Hz',
                      min=1.0, max=1000.0),
            accel_noise_density_m_s2_rt_hz=p('imu.accel_noise_density', 2.0e-3,
                                             'accelerometer white noise', 'm/s^2/sqrt(Hz)',
                                             min=0.0, max=1.0),
            accel_bias_flu_m_s2=self._vector('imu.accel_bias', [0.0, 0.0, 0.0],
                                             'constant accelerometer bias FLU', 'm/s^2'),
            accel_bias_random_walk_m_s3_rt_hz=p('imu.accel_bias_random_walk', 1.0e-4,
                                                'accelerometer bias random walk',
                                                'm/s^3/sqrt(Hz)', min=0.0, max=1.0),
            gyro_noise_density_rad_s_rt_hz=p('imu.gyro_noise_density', 1.0e-4,
                                             'gyroscope white noise', 'rad/s/sqrt(Hz)',
                                             min=0.0, max=1.0),
            gyro_bias_flu_rad_s=self._vector('imu.gyro_bias', [0.0, 0.0, 0.0],
                                             'constant gyroscope bias FLU', 'rad/s'),
            gyro_bias_random_walk_rad_s2_rt_hz=p('imu.gyro_bias_random_walk', 1.0e-5,
                                                 'gyroscope bias random walk',
                                                 'rad/s^2/sqrt(Hz)', min=0.0, max=1.0),
            mag_noise_density_t_rt_hz=p('imu.mag_noise_density', 1.0e-8,
                                        'magnetometer white noise', 'T/sqrt(Hz)', min=0.0,
                                        max=1e-3))
        winch = WinchSettings(
            direction=p('winch.direction', 1, '+1 if positive motor turns unwind the drum',
                        'sign', choices=(1, -1)),
            zero_turns=p('winch.zero_turns', 0.0, 'motor position at length_at_zero_m',
                         'turns', min=-1e6, max=1e6),
            length_at_zero_m=p('winch.length_at_zero_m', 0.0, 'link length at zero_turns',
                               'm', min=0.0, max=1000.0),
            gear_ratio=p('winch.gear_ratio', 1.0, 'motor turns per drum turn', '1', min=1e-3,
                         max=1000.0),
            axis=p('winch.axis', 0, 'ODrive axis of the winch', 'axis', choices=(0, 1)),
            time_constant_s=p('winch.time_constant_s', 0.0, 'torque-loop lag (0 = none)', 's',
                              min=0.0, max=1.0))
        gimbal = GimbalSettings(
            elevation=self._axis_calibration('gimbal.elevation'),
            azimuth=self._axis_calibration('gimbal.azimuth'),
            rate_hz=p('gimbal.rate_hz', 200.0, 'encoder board line rate', 'Hz', min=1.0,
                      max=1000.0),
            noise_std_counts=p('gimbal.noise_std_counts', 0.0, 'Gaussian encoder noise',
                               'counts', min=0.0, max=1e4))
        listen = p('px4.listen_port', 0, 'UDP port the autopilot binds (0 = 14580 + instance)',
                   'port', min=0, max=65535)
        remote = p('px4.remote_port', 0, 'UDP port the autopilot sends to before it hears '
                   'from the bridge (0 = 14540 + instance)', 'port', min=0, max=65535)
        return HilConfig(
            dt_s=p('dt_s', 1e-3, 'plant integration step', 's', min=1e-4, max=0.01),
            autopilot_clock=p('px4.clock', 'wall', 'clock of the autopilot emulator: wall '
                              '(disciplined to the monotonic clock, like autopilot hardware) '
                              'or simulation (the simulated time)', 'choice',
                              choices=AUTOPILOT_CLOCKS),
            autopilot_divider=p('autopilot_divider', HilConfig.autopilot_divider, 'the '
                                'autopilot emulator (rate loop, telemetry) runs every N plant '
                                'steps', 'steps', min=1, max=100),
            link_model=p('link_model', 'compliant', 'compliant (cable can go slack) or rigid',
                         'choice', choices=LINK_MODELS),
            platform=platform,
            rotor_time_constant_s=p('rotor_time_constant_s', 0.03, 'rotor thrust/torque lag',
                                    's', min=0.0, max=1.0),
            torque_limit_nm=self._vector('torque_limit_nm', [1.0, 1.0, 0.5], 'body torque '
                                         'saturation (roll, pitch, yaw)', 'N m'),
            imu=imu, winch=winch, gimbal=gimbal,
            px4_instance=p('px4.instance', 0, 'PX4 SITL instance N', 'index', min=0, max=100),
            px4_listen_port=listen or None, px4_remote_port=remote or None,
            winch_port=p('winch.port', DEFAULT_WINCH_PORT, 'TCP port of the ODrive emulator '
                         '(0 = any free one)', 'port', min=0, max=65535),
            gimbal_port=p('gimbal.port', DEFAULT_GIMBAL_PORT, 'TCP port of the encoder board '
                          'emulator (0 = any free one)', 'port', min=0, max=65535),
            thrust_model_fac=p('px4.thrust_model_fac', 0.0, 'THR_MDL_FAC of the emulated PX4 '
                               '(full throttle = vehicle.thrust_max)', '1', min=0.0, max=1.0),
            com_of_loss_t_s=p('px4.com_of_loss_t_s', 1.0, 'COM_OF_LOSS_T offboard timeout',
                              's', min=0.01, max=60.0),
            offboard_loss_action=p('px4.offboard_loss_action', int(OffboardLossAction.HOLD),
                                   'COM_OBL_RC_ACT: 0 hold, 4 land, 7 disarm', 'enum',
                                   choices=tuple(int(a) for a in OffboardLossAction)),
            initial_link_length_m=p('initial.link_length', 2.0, 'link length where the vehicle '
                                    'is held before arming (fixed link: actuator.fixed_length)',
                                    'm', min=1e-3, max=1e4),
            initial_elevation_rad=p('initial.elevation', 0.8, 'held elevation phi in F_C',
                                    'rad', min=-math.pi, max=math.pi),
            initial_azimuth_rad=p('initial.azimuth', 0.0, 'held azimuth delta in F_C', 'rad',
                                  min=-1.5, max=1.5),
            initial_yaw_rad=p('initial.yaw', 0.0, 'held yaw (level attitude)', 'rad',
                              min=-math.pi, max=math.pi),
            steps_per_wake=p('steps_per_wake', 1, 'plant steps per wake-up of the real-time '
                             'loop (2 halves its wake-up cost for dt of jitter)', 'steps',
                             min=1, max=50),
            real_time_factor=p('real_time_factor', 1.0, 'simulated seconds per wall-clock '
                               'second', '1', min=0.01, max=10.0),
            seed=p('seed', 0, 'seed of the IMU and encoder noise', '1', min=0, max=2 ** 31 - 1))

    def _axis_calibration(self, prefix: str) -> GimbalCalibration:
        counts_per_rev = self._param(f'{prefix}.counts_per_rev', 4096, 'encoder counts per '
                                     'revolution', 'counts', min=2, max=MAX_COUNTS + 1)
        zero = self._param(f'{prefix}.zero_offset_counts', 0, 'raw reading at angle zero '
                           '(< counts_per_rev)', 'counts', min=0, max=MAX_COUNTS)
        direction = self._param(f'{prefix}.direction', 1, '+1 when the counts grow with the '
                                'angle', 'sign', choices=(1, -1))
        if zero >= counts_per_rev:
            raise ValueError(f'{prefix}.zero_offset_counts={zero!r}: must be < '
                             f'{prefix}.counts_per_rev ({counts_per_rev})')
        return GimbalCalibration(zero_offset_counts=zero, direction=direction,
                                 counts_per_rev=counts_per_rev)

    # --- simulation thread --------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self.sim.run_realtime()
        except Exception as exc:  # noqa: BLE001 - reported in /diagnostics and the log
            self._thread_error = f'{type(exc).__name__}: {exc}'
            self.get_logger().error(f'{self.NODE_NAME}: simulation thread stopped: '
                                    f'{self._thread_error}')

    def destroy_node(self) -> None:
        """Stop the simulation thread and close every emulator socket."""
        self.sim.stop()
        self._thread.join(timeout=2.0)
        self.sim.close()
        super().destroy_node()

    # --- publishing ---------------------------------------------------------------------------

    @tolerate_shutdown
    def _publish(self) -> None:
        truth = self.sim.truth()
        if truth.fault is not None and not self._fault_logged:
            self._fault_logged = True
            self.get_logger().error(f'{self.NODE_NAME}: the plant stopped at t = '
                                    f'{truth.t_s:.3f} s: {truth.fault}')
        stamp = self.get_clock().now().to_msg()
        self._odom_pub.publish(self._platform_odom(truth, stamp))
        self._accel_pub.publish(self._platform_accel(truth, stamp))
        self._tether_pub.publish(self._tether_state(truth, stamp))
        self._vehicle_pub.publish(self._vehicle_odom(truth, stamp))
        self._wrench_pub.publish(self._wrench(truth, stamp))
        self._markers.offer(stamp, self.world_frame,
                            lambda markers: flight_state_from_truth(truth, markers.reference))

    @staticmethod
    def _set_pose(msg: Odometry, position: np.ndarray, rotation: np.ndarray) -> None:
        pose = msg.pose.pose
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
        q = quaternion_xyzw_from_rotation(rotation)
        (pose.orientation.x, pose.orientation.y, pose.orientation.z,
         pose.orientation.w) = (float(v) for v in q)

    @staticmethod
    def _set_vector(target: Any, values: np.ndarray) -> None:
        target.x, target.y, target.z = (float(v) for v in values)

    def _platform_odom(self, truth: HilTruth, stamp: Any) -> Odometry:
        msg = Odometry()
        msg.header.stamp, msg.header.frame_id = stamp, self.world_frame
        msg.child_frame_id = self.platform_frame
        platform = truth.platform
        self._set_pose(msg, platform.position_w, platform.rotation_wc)
        self._set_vector(msg.twist.twist.linear, platform.velocity_c)
        self._set_vector(msg.twist.twist.angular, platform.angular_velocity_c)
        return msg

    def _platform_accel(self, truth: HilTruth, stamp: Any) -> AccelStamped:
        msg = AccelStamped()
        msg.header.stamp, msg.header.frame_id = stamp, self.platform_frame
        self._set_vector(msg.accel.linear, truth.platform.velocity_c_dot)
        self._set_vector(msg.accel.angular, truth.platform.angular_velocity_c_dot)
        return msg

    def _tether_state(self, truth: HilTruth, stamp: Any) -> JointState:
        msg = JointState()
        msg.header.stamp, msg.header.frame_id = stamp, self.platform_frame
        msg.name = list(TETHER_JOINTS)
        msg.position = [float(v) for v in truth.q]
        msg.velocity = [float(v) for v in truth.q_dot]
        msg.effort = [float(truth.link_force_n), 0.0, 0.0]
        return msg

    def _vehicle_odom(self, truth: HilTruth, stamp: Any) -> Odometry:
        msg = Odometry()
        msg.header.stamp, msg.header.frame_id = stamp, self.world_frame
        msg.child_frame_id = self.vehicle_frame
        plant = truth.plant
        self._set_pose(msg, plant.position_w, plant.rotation_wr)
        self._set_vector(msg.twist.twist.linear, plant.rotation_wr.T @ plant.velocity_w)
        self._set_vector(msg.twist.twist.angular, plant.omega_r)
        return msg

    def _wrench(self, truth: HilTruth, stamp: Any) -> WrenchStamped:
        msg = WrenchStamped()
        msg.header.stamp, msg.header.frame_id = stamp, self.vehicle_frame
        msg.wrench.force.z = float(truth.thrust_n)
        self._set_vector(msg.wrench.torque, truth.torque_flu_nm)
        return msg

    # --- diagnostics --------------------------------------------------------------------------

    def _sim_status(self) -> tuple[int, str, Mapping[str, Any]]:
        truth = self.sim.truth()
        stats = self.sim.stats
        level, message = OK, 'ok'
        if stats.real_time_factor < _RTF_WARN:
            level, message = WARN, (f'real-time factor {stats.real_time_factor:.3g} below '
                                    f'{self.sim.config.real_time_factor:.3g}')
        if truth.fault is not None or self._thread_error is not None:
            level, message = ERROR, f'simulation stopped: {truth.fault or self._thread_error}'
        return level, message, {
            'sim_time_s': truth.t_s, 'real_time_factor': stats.real_time_factor,
            'steps': stats.steps, 'overruns': stats.overruns, 'resyncs': stats.resyncs,
            'released': truth.released, 'link_force_n': truth.link_force_n,
            'link_length_m': float(truth.q[0]), 'winch_length_m': truth.plant.link_length_m,
            'thrust_n': truth.thrust_n, 'winch_force_n': truth.winch_force_n,
            'link_model': self.sim.config.link_model}

    def _autopilot_status(self) -> tuple[int, str, Mapping[str, Any]]:
        emulator = self.sim.emulator
        counters = emulator.counters
        mode = px4_mode_name(emulator.main_mode, emulator.sub_mode)
        level = ERROR if emulator.failsafe_active else OK
        interval = emulator.stream_interval_s(px4.MSG_ID_HIGHRES_IMU)
        return level, f"{'armed' if emulator.armed else 'disarmed'} {mode}" + (
            ', failsafe active' if emulator.failsafe_active else ''), {
            'armed': emulator.armed, 'mode': mode, 'failsafe': emulator.failsafe_active,
            'failsafes': counters.failsafes, 'port': emulator.port,
            'highres_imu_interval_s': -1.0 if interval is None else interval,
            'highres_imu_sent': counters.highres_imu_sent,
            'setpoints_accepted': counters.setpoints_accepted,
            'setpoints_wrong_target': counters.setpoints_wrong_target,
            'commands': counters.commands, 'rx_bad_packets': counters.rx_bad_packets}

    def _device_status(self) -> tuple[int, str, Mapping[str, Any]]:
        winch, gimbal = self.sim.winch_emulator, self.sim.gimbal_emulator
        return OK, 'ok', {
            'winch_url': winch.url, 'winch_connections': winch.connections_accepted,
            'winch_state': winch.current_state, 'winch_error': winch.error,
            'winch_motor_torque_nm': winch.commanded_torque_nm,
            'winch_watchdog_trips': winch.watchdog_trips, 'gimbal_url': gimbal.url,
            'gimbal_connections': gimbal.connections_accepted,
            'gimbal_lines_sent': gimbal.lines_sent}


#: GIL switch interval of the simulator process [s]. The plant thread sleeps between steps
#: and must get the GIL back within a fraction of its 2 ms period, while the emulators' and
#: the executor's threads run Python too; with CPython's default 5 ms a woken plant thread can
#: wait longer than a whole step (measured: real-time factor 0.25-0.7 at 20 % CPU).
GIL_SWITCH_INTERVAL_S = 2e-4


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``sim``."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    run_node(SimNode, args)


if __name__ == '__main__':
    main()
