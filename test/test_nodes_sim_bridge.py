"""The ``sim`` and ``mavlink_bridge`` nodes as real processes on an isolated ROS domain.

Both are started with ``python -m tethered_uav_ros.nodes.<name>`` and a params file written
here with free ports, and observed from an in-process rclpy node (the ``probe`` fixture of
the conftest's isolated environment). Every wait polls with a deadline; none of them is a
timing assertion except the loose IMU rate bound explained where it is checked.
"""

from __future__ import annotations

import socket
import time

import pytest
from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Bool, String
from std_srvs.srv import SetBool, Trigger

from ros_testing import NodeProcess, RosProbe
from tethered_uav_ros.ros.qos import COMMAND, LATCHED, SENSOR
from tethered_uav_ros.nodes.mavlink_bridge import log_with_severity
from tethered_uav_ros.protocols.mavlink_px4 import px4_mode_name
from tethered_uav_ros.protocols import mavlink_px4 as px4

# Generous bounds for discovery and start-up on a loaded 2-core machine; each wait ends as
# soon as its condition holds.
START_TIMEOUT_S = 20.0
EXIT_TIMEOUT_S = 15.0
IMU_RATE_HZ = 200.0
HOVER_THRUST_N = 1.5 * 9.80665


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', 0))
        return int(sock.getsockname()[1])


class Probe(RosProbe):
    """In-process observer: IMU, mode, diagnostics; command publisher; service clients."""

    def __init__(self) -> None:
        super().__init__('test_probe_sim_bridge', START_TIMEOUT_S, 0.005)
        self.imu: list[tuple[float, Imu]] = []
        self.modes: list[str] = []
        self.node.create_subscription(Imu, 'mavlink/imu/raw', self._on_imu, SENSOR)
        self.node.create_subscription(String, 'mavlink/mode',
                                      lambda m: self.modes.append(m.data), LATCHED)
        self.record_diagnostics()
        self.command_pub = self.node.create_publisher(TwistStamped, 'cmd/body_rate_thrust',
                                                      COMMAND)
        self.arm = self.node.create_client(SetBool, 'mavlink/arm')
        self.offboard = self.node.create_client(Trigger, 'mavlink/set_offboard')
        self.streaming = False
        self._last_command_s = 0.0

    def _on_imu(self, msg: Imu) -> None:
        self.imu.append((time.monotonic(), msg))

    def _stream(self) -> None:
        now = time.monotonic()
        if self.streaming and now - self._last_command_s >= 0.01:
            # 100 Hz hover command, as a controller would stream it.
            self._last_command_s = now
            msg = TwistStamped()
            msg.twist.linear.z = HOVER_THRUST_N
            self.command_pub.publish(msg)

    def spin_until(self, condition, timeout_s: float | None = None, action=None) -> bool:
        return super().spin_until(condition, timeout_s, action or self._stream)

    def diagnostic(self, name: str, key: str) -> str | None:
        return self.diagnostics.get(name, {}).get(key)


@pytest.fixture
def probe(isolated_ros_env):
    p = Probe()
    yield p
    p.close()


def params_file(px4_port: int, bridge_port: int, extra_sim: str = '',
                extra_bridge: str = '') -> str:
    return f"""/**:
  ros__parameters:
    vehicle:
      mass: 1.5
      inertia_diag: [0.029, 0.029, 0.055]
      thrust_max: 35.0
sim:
  ros__parameters:
    px4:
      listen_port: {px4_port}
      remote_port: {bridge_port}
    winch:
      port: 0
    gimbal:
      port: 0
    diagnostics_period_s: 0.2
{extra_sim}
mavlink_bridge:
  ros__parameters:
    connection_url: udpin:127.0.0.1:{bridge_port}
    highres_imu_rate_hz: {IMU_RATE_HZ}
    # The probe streams from a Python loop on a loaded machine: 0.25 s (not the default
    # 0.1 s) keeps a scheduling hiccup of the probe from counting as a stale controller.
    command_timeout_s: 0.25
    diagnostics_period_s: 0.2
{extra_bridge}
"""


def test_sim_and_bridge_arm_enter_offboard_and_fail_safe_on_stale_commands(
        isolated_ros_env, tmp_path, probe, processes):
    px4_port, bridge_port = free_udp_port(), free_udp_port()
    params = params_file(px4_port, bridge_port)
    processes.append(NodeProcess('mavlink_bridge', isolated_ros_env, tmp_path, params_text=params))
    processes.append(NodeProcess('sim', isolated_ros_env, tmp_path, params_text=params))
    bridge, sim = processes

    assert probe.spin_until(lambda: len(probe.imu) >= 50), bridge.output() + sim.output()
    # The emulator was asked for exactly 5 ms HIGHRES_IMU (diagnostics report its interval).
    assert probe.spin_until(lambda: probe.diagnostic('sim: autopilot',
                                                     'highres_imu_interval_s') == '0.005')
    start = len(probe.imu)
    window_start = time.monotonic()
    probe.spin_until(lambda: False, 1.0)
    received = sum(1 for t, _ in probe.imu[start:] if t >= window_start)
    # Rate over 1 s, loose on purpose: best-effort DDS to a Python subscriber on a loaded
    # 2-core machine may drop or delay samples; a stream at the 50 Hz default would fail.
    assert received >= 0.5 * IMU_RATE_HZ, received
    msg = probe.imu[-1][1]
    assert msg.header.frame_id == 'base_link_frd'
    # FRD at rest (held before arming): specific force (0, 0, -g); the IMU noise is
    # 2e-3 * sqrt(200) = 0.03 m/s^2 per sample, the bias walk far smaller: 0.2 bounds both.
    a = msg.linear_acceleration
    assert abs(a.x) < 0.2 and abs(a.y) < 0.2 and a.z == pytest.approx(-9.80665, abs=0.2)
    assert probe.spin_until(lambda: 'POSCTL' in probe.modes)

    probe.streaming = True
    probe.spin_until(lambda: False, 1.3)  # PX4 wants > 1 s of offboard signal first
    result = probe.call(probe.offboard, Trigger.Request())
    assert result.success, result.message
    result = probe.call(probe.arm, SetBool.Request(data=True))
    assert result.success, result.message
    assert probe.spin_until(lambda: probe.modes[-1] == 'OFFBOARD', 5.0), probe.modes
    assert probe.spin_until(lambda: probe.diagnostic('sim: simulator', 'released') == 'True')

    probe.streaming = False
    assert probe.spin_until(lambda: probe.diagnostic('mavlink_bridge: command', 'stale')
                            == 'True', 5.0)
    assert probe.diagnostics['mavlink_bridge: command']['_level'] == '2'  # ERROR
    # COM_OF_LOSS_T = 1 s after the last setpoint the emulator's failsafe holds.
    assert probe.spin_until(lambda: probe.modes[-1] == 'AUTO.LOITER', 5.0), probe.modes
    assert probe.spin_until(lambda: probe.diagnostic('sim: autopilot', 'failsafe') == 'True')
    assert sim.stop(timeout_s=EXIT_TIMEOUT_S) == 0, sim.output()
    assert bridge.stop(timeout_s=EXIT_TIMEOUT_S) == 0, bridge.output()


def test_sim_starts_standing_on_the_slope_and_publishes_the_contact(
        isolated_ros_env, tmp_path, probe, processes):
    # contact.enabled, initial.on_platform and a 20 deg slope: the vehicle stands on its
    # feet from the start (the plant integrated, not held), sim/truth/contact is true and
    # the diagnostics report the resting contact carrying the weight's normal share.
    params = params_file(free_udp_port(), free_udp_port(), extra_sim="""    contact:
      enabled: true
      friction: 0.6
    initial:
      on_platform: true
      link_length: 1.0
    platform:
      slope: 0.349""")
    contacts: list[bool] = []
    tether: list[JointState] = []
    probe.node.create_subscription(Bool, 'sim/truth/contact',
                                   lambda m: contacts.append(m.data), SENSOR)
    probe.node.create_subscription(JointState, 'sim/truth/tether_state', tether.append, SENSOR)
    processes.append(NodeProcess('sim', isolated_ros_env, tmp_path, params_text=params))
    sim = processes[0]
    assert probe.spin_until(lambda: len(contacts) >= 20 and len(tether) >= 20), sim.output()
    assert all(contacts[-20:]), contacts[-20:]
    assert probe.spin_until(lambda: probe.diagnostic('sim: simulator', 'contact_phase')
                            == 'resting'), probe.diagnostics.get('sim: simulator')
    assert probe.diagnostic('sim: simulator', 'released') == 'True'
    # m g cos(20 deg) = 13.83 N on the feet; 5 % for the winch's parked tension along the
    # surface (it adds no normal force) and the contact's damping transients.
    normal = float(probe.diagnostic('sim: simulator', 'contact_normal_force_n'))
    assert normal == pytest.approx(1.5 * 9.80665 * 0.9397, rel=0.05)
    # At rest on the surface: the link length stays at the initial 1 m (the feet at
    # (1, 0) in F_C; the CoM 8 cm above the surface adds 3 mm), the rates near zero.
    assert tether[-1].position[0] == pytest.approx(1.0, abs=0.01)
    assert abs(tether[-1].velocity[0]) < 0.01
    assert 'stands on the platform' in sim.all_output()
    assert sim.stop(timeout_s=EXIT_TIMEOUT_S) == 0, sim.output()


def test_broken_params_exit_2_naming_the_parameter(isolated_ros_env, tmp_path, processes):
    params = params_file(free_udp_port(), free_udp_port(), extra_sim='    link_model: elastic',
                         extra_bridge='    setpoint_rate_hz: 1000.0')
    processes.append(NodeProcess('mavlink_bridge', isolated_ros_env, tmp_path, params_text=params))
    processes.append(NodeProcess('sim', isolated_ros_env, tmp_path, params_text=params))
    for proc, name in zip(processes, ('setpoint_rate_hz', 'link_model')):
        assert proc.process.wait(timeout=START_TIMEOUT_S) == 2, proc.output()
        assert name in proc.output()


def test_mode_names_and_logging_every_severity_from_one_place(probe):
    assert px4_mode_name(px4.Px4MainMode.OFFBOARD) == 'OFFBOARD'
    assert px4_mode_name(px4.Px4MainMode.AUTO, px4.Px4AutoSubMode.LOITER) == 'AUTO.LOITER'
    assert px4_mode_name(0) == 'UNKNOWN'
    # rclpy refuses a logging call site whose severity changes between calls; a bridge
    # event ERROR followed by a NOTICE (stale, then fresh again) must not raise.
    logger = probe.node.get_logger()
    for severity in (px4.MavSeverity.ERROR, px4.MavSeverity.NOTICE, px4.MavSeverity.WARNING,
                     px4.MavSeverity.DEBUG, px4.MavSeverity.CRITICAL, px4.MavSeverity.INFO):
        log_with_severity(logger, int(severity), f'severity {severity.name}')
