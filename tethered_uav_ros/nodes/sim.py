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
- ``sim/truth/contact`` (``std_msgs/Bool``, only with ``contact.enabled``): a foot of the
  landing gear touches the platform's surface (true contact, ``docs/operation.md``);
- ``/diagnostics``: real-time factor, overruns, link force, the autopilot's armed state,
  mode and failsafe, the device emulators' state.

Fault injection (``tools/fault_injection.py``): ``SIGUSR1`` makes the winch emulator drop its
client's TCP connection, ``SIGUSR2`` the gimbal board's (as a device reset or a cut cable
would); the drivers must reconnect (``<device>_connections`` and ``<device>_drops`` in the
``devices`` status).
"""

from __future__ import annotations

import signal
import sys
import threading
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from geometry_msgs.msg import AccelStamped, WrenchStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Bool

from tethered_uav_ros.core.frames import quaternion_xyzw_from_rotation
from tethered_uav_ros.core.health import DiagnosticsSettings
from tethered_uav_ros.core.specs import FRAME_NAME, check_fields, param
from tethered_uav_ros.nodes.conversions import platform_accel, platform_odometry
from tethered_uav_ros.nodes.markers import MARKER_PARAMETERS, MarkerPublisher
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.protocols.mavlink_px4 import px4_mode_name
from tethered_uav_ros.ros.diagnostics import ERROR, OK, WARN, DiagnosticsPublisher, StartupReport
from tethered_uav_ros.ros.parameters import (config_entries, declare_config,
                                             declare_system_parameters, system_entries)
from tethered_uav_ros.ros.process import run_node, tolerate_shutdown
from tethered_uav_ros.ros.qos import SENSOR
from tethered_uav_ros.sim.contact import ContactPhase
from tethered_uav_ros.sim.hil import HIL_PARAMETER_GROUPS, HilSimulator, HilTruth, hil_config
from tethered_uav_ros.viz.scene import flight_state_from_truth

TETHER_JOINTS = ('link_length', 'elevation', 'azimuth')
#: Below this measured real-time factor the diagnostics warn (10 % slack for scheduling).
_RTF_WARN = 0.9


@dataclass(frozen=True)
class SimNodeSettings:
    """What the node adds to the simulator: the topics' rate and frame names."""

    publish_rate_hz: float = param(100.0, description='rate of the platform and truth topics',
                                   unit='Hz', min=1.0, max=1000.0)
    world_frame: str = param('world', description='frame_id of world (ENU) poses',
                             unit='frame name', rules=(FRAME_NAME,))
    platform_frame: str = param('platform', description='frame id of F_C', unit='frame name',
                                rules=(FRAME_NAME,))
    vehicle_frame: str = param('base_link', description='frame id of the vehicle body (FLU)',
                               unit='frame name', rules=(FRAME_NAME,))

    def __post_init__(self) -> None:
        check_fields(self)


#: Everything ``--help`` lists.
SIM_PARAMETERS = (system_entries()
                  + [entry for cls, prefix in HIL_PARAMETER_GROUPS
                     for entry in config_entries(cls, prefix, skip=('platform', 'imu', 'winch',
                                                                    'gimbal'))]
                  + config_entries(SimNodeSettings) + config_entries(DiagnosticsSettings)
                  + MARKER_PARAMETERS)


class SimNode(Node):
    """The hardware-in-the-loop simulator: plant + platform behind emulated PX4, winch, gimbal.

    Publishes platform/odom, platform/accel, sim/truth/{tether_state,vehicle_odom,wrench,
    markers}, sim/truth/contact (with contact.enabled) and /diagnostics; serves MAVLink on
    UDP (PX4 SITL ports) and the winch and gimbal protocols on TCP 127.0.0.1.
    """

    NODE_NAME = 'sim'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.params = declare_system_parameters(self)
        config = hil_config(lambda cls, prefix, given: declare_config(self, cls, prefix=prefix,
                                                                      given=given))
        settings = declare_config(self, SimNodeSettings)
        self.publish_rate_hz = settings.publish_rate_hz
        self.world_frame = settings.world_frame
        self.platform_frame = settings.platform_frame
        self.vehicle_frame = settings.vehicle_frame
        diagnostics = declare_config(self, DiagnosticsSettings)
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
        self._contact_pub = (self.create_publisher(Bool, 'sim/truth/contact', SENSOR)
                             if config.contact is not None else None)
        self.create_timer(1.0 / self.publish_rate_hz, self._publish)
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(), hardware_id='hil_sim',
                                                 period_s=diagnostics.diagnostics_period_s)
        self._diagnostics.add('simulator', self._sim_status)
        self._diagnostics.add('autopilot', self._autopilot_status)
        self._diagnostics.add('devices', self._device_status)
        self._thread_error: str | None = None
        self._fault_logged = False
        self._thread = threading.Thread(target=self._run, name='hil_sim', daemon=True)
        self._thread.start()
        if threading.current_thread() is threading.main_thread():
            for signum, device in ((signal.SIGUSR1, 'winch'), (signal.SIGUSR2, 'gimbal')):
                signal.signal(signum, lambda _signum, _frame, device=device:
                              self._drop_client(device))
        emulator = self.sim.emulator_config
        self.startup = StartupReport(
            self, f'{self.params.link.link_type} link ({config.link_model} model), actuator '
            f'{self.params.actuator.mode}, platform {config.platform.kind}; PX4 MAVLink on udp '
            f'127.0.0.1:{emulator.bind_port} (sends to {emulator.send_port}), winch ODrive on '
            f'{self.sim.winch_emulator.url}, gimbal board on {self.sim.gimbal_emulator.url}; '
            + ('the vehicle stands on the platform (contact on)' if config.start_on_platform
               else 'the vehicle is held at the initial state until armed'
               + (' (contact on)' if config.contact is not None else '')), ['arming'],
            self._diagnostics)

    def _drop_client(self, device: str) -> None:
        """A fault on request: the emulator of ``device`` drops its client's connection."""
        emulator = getattr(self.sim, f'{device}_emulator')
        dropped = emulator.drop_client()
        self.get_logger().warn(f'{self.NODE_NAME}: fault injected: the {device} emulator '
                               + ('dropped its client connection' if dropped
                                  else 'had no client to drop'))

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
        if truth.armed:
            self.startup.arrived('arming')
        stamp = self.get_clock().now().to_msg()
        self._odom_pub.publish(platform_odometry(stamp, truth.platform, self.world_frame,
                                                 self.platform_frame))
        self._accel_pub.publish(platform_accel(stamp, truth.platform, self.platform_frame))
        self._tether_pub.publish(self._tether_state(truth, stamp))
        self._vehicle_pub.publish(self._vehicle_odom(truth, stamp))
        self._wrench_pub.publish(self._wrench(truth, stamp))
        self._markers.offer(stamp, self.world_frame,
                            lambda markers: flight_state_from_truth(truth, markers.reference))
        if self._contact_pub is not None and truth.contact is not None:
            self._contact_pub.publish(Bool(data=truth.contact.phase != ContactPhase.AIRBORNE))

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
            'link_model': self.sim.config.link_model,
            **self._contact_values(truth)}

    @staticmethod
    def _contact_values(truth: HilTruth) -> dict:
        if truth.contact is None:
            return {}
        return {'contact_phase': truth.contact.phase.value,
                'contact_normal_force_n': truth.contact.normal_force_n}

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
            'winch_drops': winch.connections_dropped,
            'winch_state': winch.current_state, 'winch_error': winch.error,
            'winch_motor_torque_nm': winch.commanded_torque_nm,
            'winch_watchdog_trips': winch.watchdog_trips, 'gimbal_url': gimbal.url,
            'gimbal_connections': gimbal.connections_accepted,
            'gimbal_drops': gimbal.connections_dropped,
            'gimbal_lines_sent': gimbal.lines_sent}


#: GIL switch interval of the simulator process [s]. The plant thread sleeps between steps
#: and must get the GIL back within a fraction of its 2 ms period, while the emulators' and
#: the executor's threads run Python too; with CPython's default 5 ms a woken plant thread can
#: wait longer than a whole step (measured: real-time factor 0.25-0.7 at 20 % CPU).
GIL_SWITCH_INTERVAL_S = 2e-4


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``sim``."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    run_node(SimNode, args, parameters=SIM_PARAMETERS)


if __name__ == '__main__':
    main()
