"""The controller node flies the robust DFL when configured (``robust.*``, ``disturbance.*``).

A real ``controller`` process on an isolated ROS domain closes the loop through its topics
with a plant in this test (lockstep: an estimate, the node's command for it, 20 ms of plant,
the next estimate). The plant is the node's own model with a 10 % heavier vehicle than the
node's ``vehicle.mass``: a mass error, which the plain DFL's exact cancellation turns into a
steady error and the robust DFL's integral action (plus its force estimate) removes
(docs/robust_control.md). Every wait polls with a deadline; nothing asserts on timing.
"""

import dataclasses
import math
import time

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import TwistStamped
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from ros_testing import NodeProcess, RosProbe
from tethered_uav_ros.control.robust import RobustDflController
from tethered_uav_ros.core.flatness import FlatnessMap, flat_outputs_from_trajectory
from tethered_uav_ros.core.model import Inputs
from tethered_uav_ros.core.outputs import measured_outputs, measured_values
from tethered_uav_ros.core.params import config_path, load_params_document, load_system_params
from tethered_uav_ros.core.trajectories import Sinusoid
from tethered_uav_ros.nodes.conversions import (platform_accel, platform_odometry,
                                                tether_joint_state)
from tethered_uav_ros.ros.messages import seconds_to_stamp, stamp_to_seconds
from tethered_uav_ros.ros.qos import COMMAND, SENSOR
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig
from tethered_uav_ros.sim.platform_motion import StaticPlatform

# Bounds for discovery and start-up (the DFL loads its generated law) on a loaded 2-core
# machine, for one command, and for the exit; each wait ends as soon as its condition holds.
START_TIMEOUT_S = 60.0
STEP_TIMEOUT_S = 10.0
EXIT_TIMEOUT_S = 15.0
POLL_S = 0.002

NAMES = ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw')
HOVER = [2.0, 0.8, 0.1, 5.0, 0.3]
PERIOD_S = 0.02
PLANT_DT_S = 1e-3
STEPS = 600                       # 12 s of flight after the engage
LATE_S = 10.0                     # the steady window: the last 2 s
MASS_ERROR = 1.1
BANDWIDTH = (9.0, 9.0, 8.5)       # K_w of the node's rate model (config/base.yaml)

BLOCK = """
controller:
  ros__parameters:
    controller: dfl
    output: a
    rotation_model: rate
    rate_loop_bandwidth_rad_s: [9.0, 9.0, 8.5]
    rate_hz: 50.0
    hold_until_armed: false
    monitor_rate_hz: 0.0
    diagnostics_period_s: 0.2
    stamp_limits:                # the plant's clock runs in lockstep, not with the wall clock
      max_age_s: 1.0e6
      max_future_s: 1.0e6
    stale_timeout:
      estimate_s: 30.0
      platform_s: 30.0
    robust:
      enabled: {enabled}
"""


def params_text(enabled: bool) -> str:
    return (yaml.safe_dump(load_params_document(config_path('cable')))
            + BLOCK.format(enabled='true' if enabled else 'false'))


class LockstepPlant:
    """The plant with the heavier vehicle, fed by the node's commands (module docstring).

    The thrust and the winch force of each command are held over the period; the body-rate
    command goes through the first-order rate loop the node's rate model assumes,
    ``tau = J K_w (omega_cmd - omega) + omega x J omega`` at every plant step.
    """

    def __init__(self) -> None:
        nominal = load_system_params(config_path('cable'))
        vehicle = dataclasses.replace(nominal.vehicle,
                                      mass_kg=nominal.vehicle.mass_kg * MASS_ERROR)
        self.params = dataclasses.replace(nominal, vehicle=vehicle)
        self.platform_motion = StaticPlatform([0.3, -0.2, 0.1], np.eye(3))
        self.platform = self.platform_motion.state(0.0)
        hover = Sinusoid(names=NAMES, offset=HOVER, amplitude=[0.0] * 5,
                         frequency_hz=[0.1] * 5, phase_rad=[0.0] * 5)
        equilibrium = FlatnessMap(nominal, 'a').evaluate(
            flat_outputs_from_trajectory(hover, 0.0), self.platform)
        self.plant = CartesianPlant.from_tether_state(
            self.params, self.platform_motion, PlantConfig(dt_s=PLANT_DT_S), 0.0,
            equilibrium.state)
        self.inertia = np.asarray(vehicle.inertia)
        self.bandwidth = np.diag(BANDWIDTH)
        self.link_force_n = equilibrium.link_force
        self.held = Inputs(equilibrium.inputs.thrust_n, np.zeros(3),
                           equilibrium.inputs.winch_force_n)

    def outputs(self) -> np.ndarray:
        state = self.plant.tether_state()
        return measured_values(NAMES, measured_outputs(
            NAMES, state, self.platform.rotation_wc, self.link_force_n))

    def advance(self, thrust_n: float, rates_flu, winch_n: float) -> None:
        for _ in range(round(PERIOD_S / PLANT_DT_S)):
            omega = self.plant.tether_state().omega_r
            torque = (self.inertia @ self.bandwidth @ (np.asarray(rates_flu) - omega)
                      + np.cross(omega, self.inertia @ omega))
            inputs = Inputs(thrust_n, torque, winch_n)
            self.link_force_n = self.plant.link_force(inputs)
            self.plant.step(inputs)


def fly(isolated_ros_env, processes, tmp_path, enabled: bool) -> dict:
    """Engage the node on the plant, fly :data:`STEPS` periods; outputs and reference."""
    tag = 'robust' if enabled else 'plain'
    node = NodeProcess('controller', isolated_ros_env, tmp_path, params_text=params_text(enabled),
                       tag=f'controller_{tag}')
    processes.append(node)
    probe = RosProbe(f'probe_{tag}', STEP_TIMEOUT_S, POLL_S, ready_s=START_TIMEOUT_S)
    try:
        return _fly(probe, node, LockstepPlant())
    finally:
        probe.close()
        # Let the last messages drain before SIGINT (see the controller node tests).
        assert node.stop(timeout_s=EXIT_TIMEOUT_S) == 0, node.stderr()[-3000:]


def _fly(probe, node, plant: LockstepPlant) -> dict:
    commands: dict[float, TwistStamped] = {}
    winch: dict[float, float] = {}
    probe.node.create_subscription(
        TwistStamped, 'cmd/body_rate_thrust',
        lambda m: commands.setdefault(stamp_to_seconds(m.header.stamp), m), COMMAND)
    probe.node.create_subscription(
        JointState, 'winch/command',
        lambda m: winch.setdefault(stamp_to_seconds(m.header.stamp), m.effort[0]), COMMAND)
    pubs = {'tether': probe.node.create_publisher(JointState, 'tether/state', SENSOR),
            'odom': probe.node.create_publisher(type(platform_odometry(
                seconds_to_stamp(0.0), plant.platform, 'odom', 'platform')), 'platform/odom',
                SENSOR),
            'accel': probe.node.create_publisher(type(platform_accel(
                seconds_to_stamp(0.0), plant.platform, 'platform')), 'platform/accel', SENSOR)}
    engage = probe.node.create_client(SetBool, 'controller/engage')
    t0 = math.floor(probe.node.get_clock().now().nanoseconds * 1e-9)

    def publish(k: int) -> float:
        stamp_s = t0 + k * PERIOD_S
        stamp = seconds_to_stamp(stamp_s)
        pubs['odom'].publish(platform_odometry(stamp, plant.platform, 'odom', 'platform'))
        pubs['accel'].publish(platform_accel(stamp, plant.platform, 'platform'))
        pubs['tether'].publish(tether_joint_state(stamp, plant.plant.tether_state(),
                                                  plant.link_force_n))
        return stamp_s

    # Before the engage: the unstepped plant's estimate every 20 ms of wall time until the
    # node has its inputs and engages on them.
    last = {'s': -math.inf}

    def before() -> None:
        now = time.monotonic()
        if now - last['s'] >= PERIOD_S:
            last['s'] = now
            publish(0)

    for _ in range(100):
        result = probe.call(engage, SetBool.Request(data=True), before)
        if result.success:
            break
        probe.spin_until(lambda: False, 0.1, before)
    assert result.success, result.message
    # The held reference: the outputs the node engaged on.
    reference = plant.outputs()
    outputs, times = [], []
    for k in range(1, STEPS + 1):
        stamp_s = publish(k)
        assert probe.spin_until(lambda: stamp_s in commands and stamp_s in winch,
                                STEP_TIMEOUT_S), (k, node.stderr()[-3000:])
        command = commands[stamp_s]
        plant.advance(command.twist.linear.z, (command.twist.angular.x,
                                               command.twist.angular.y,
                                               command.twist.angular.z), winch[stamp_s])
        outputs.append(plant.outputs())
        times.append(k * PERIOD_S)
    error = reference - np.array(outputs)
    late = np.array(times) >= LATE_S
    return {'error': error, 'late': late,
            'worst': {name: float(np.max(np.abs(error[late, i])))
                      for i, name in enumerate(NAMES)},
            'drift': {name: float(np.ptp(error[late, i])) for i, name in enumerate(NAMES)}}


def test_robust_dfl_removes_a_steady_error_of_a_mass_error(isolated_ros_env, processes, tmp_path):
    """Plain DFL (robust.enabled false) vs robust DFL, same node, same plant, same engage."""
    plain = fly(isolated_ros_env, processes, tmp_path, enabled=False)
    robust = fly(isolated_ros_env, processes, tmp_path, enabled=True)
    print('max |error| over the last 2 s, plain:', plain['worst'])
    print('max |error| over the last 2 s, robust:', robust['worst'])
    # The plain law settles on an offset: a steady error (it moves less than half of itself
    # over the window) of at least 5e-3 (m, rad, N) on l, phi, delta, f_L. Measured: 0.21 m,
    # 0.67 rad, 0.015 rad, 0.084 N (the slow poles of config/base.yaml); 5e-3 leaves a factor
    # 3 on the smallest.
    for name in NAMES[:4]:
        assert plain['worst'][name] > 5e-3, (name, plain['worst'])
        assert plain['drift'][name] < 0.5 * plain['worst'][name], (name, plain['drift'])
    # The robust law removes it: below 1e-4 after 10 s (the bound). Measured: 2e-5 at
    # 10 s, decaying with the slowest poles (-1.5 1/s of the DFL, -2 1/s of the integral).
    for name in NAMES[:4]:
        assert robust['worst'][name] < 1e-4, (name, robust['worst'])


@pytest.fixture
def robust_node(isolated_ros_env):
    """The controller node in this process on config/cable.yaml with ``robust.enabled``."""
    import rclpy

    from tethered_uav_ros.core.params import params_file_args
    from tethered_uav_ros.nodes.controller import ControllerNode
    from tethered_uav_ros.ros.parameters import use_command_line
    args = ['--ros-args', *params_file_args('cable'), '-p', 'robust.enabled:=true',
            '-p', 'rate_hz:=50.0']
    use_command_line(args)
    rclpy.init(args=args)
    node = ControllerNode()
    yield node
    node.destroy_node()
    rclpy.try_shutdown()
    use_command_line([])


def _set(node, name: str, value) -> tuple[bool, str]:
    (result,) = node.set_parameters([Parameter(name, value=value)])
    return result.successful, result.reason


def test_robust_parameters_reach_the_law_and_the_observer(robust_node):
    node = robust_node
    law = node.controller
    assert isinstance(law, RobustDflController) and law.observer is not None
    # The integral pole of l, phi, delta: the law's integral coefficient c_0 of elevation is
    # the product of its five poles (-1.5, -2, -2.5, -3 of config/base.yaml and p_I).
    assert _set(node, 'robust.integral_pole_q', -1.0) == (True, '')
    assert law.config.integral_pole_q == -1.0
    c0 = law.dfl.gains.integral_coefficients('elevation')[0]
    assert c0 == pytest.approx(1.5 * 2.0 * 2.5 * 3.0 * 1.0, rel=1e-12)
    # A new error pole keeps the integral pole (the robust law's gains setter).
    assert _set(node, 'poles.elevation', [-2.0, -2.0, -2.0, -2.0]) == (True, '')
    c0 = law.dfl.gains.integral_coefficients('elevation')[0]
    assert c0 == pytest.approx(16.0, rel=1e-12)
    assert _set(node, 'robust.thrust_lag_s', 0.025)[0] and law.dfl.thrust_lag_s == 0.025
    assert _set(node, 'disturbance.eps_s', 0.05)[0]
    assert law.observer.chains.eps_s == 0.05 and law.observer.config.eps_s == 0.05
    # Refused with the rule; nothing changed.
    ok, reason = _set(node, 'robust.integral_pole_q', 0.5)
    assert not ok and 'robust.integral_pole_q' in reason, reason
    ok, reason = _set(node, 'disturbance.eps_s', 0.01)
    assert not ok and 'max_sample_period_s' in reason, reason
    ok, reason = _set(node, 'robust.enabled', False)
    assert not ok and 'read-only' in reason.lower(), reason
    assert law.config.integral_pole_q == -1.0 and law.observer.chains.eps_s == 0.05


def test_an_external_disturbance_source_exits_2_naming_the_rule(isolated_ros_env, tmp_path):
    text = params_text(True) + "      disturbance_source: external\n"
    node = NodeProcess('controller', isolated_ros_env, tmp_path, params_text=text)
    try:
        assert node.process.wait(timeout=START_TIMEOUT_S) == 2
    finally:
        node.kill_if_running()
    assert 'robust.disturbance_source' in node.stderr() and 'external' in node.stderr()


def test_an_observer_slower_than_its_eps_allows_exits_2_naming_the_rule(isolated_ros_env,
                                                                        tmp_path):
    # 25 Hz: the observer would step every 40 ms with eps = 20 ms (the default), twice the
    # period the discretised gains of its chains are validated for.
    text = params_text(True).replace('rate_hz: 50.0', 'rate_hz: 25.0')
    node = NodeProcess('controller', isolated_ros_env, tmp_path, params_text=text)
    try:
        assert node.process.wait(timeout=START_TIMEOUT_S) == 2
    finally:
        node.kill_if_running()
    stderr = node.stderr()
    assert 'disturbance.eps_s=0.02' in stderr and 'rate_hz=25' in stderr, stderr


def test_a_live_eps_below_the_step_period_is_refused(isolated_ros_env):
    # 25 Hz (40 ms steps) with eps = 50 ms starts; max_sample_period_s = 10 ms lets the
    # observer config's own rule accept eps = 30 ms, which the step period refuses.
    import rclpy
    from tethered_uav_ros.core.params import params_file_args
    from tethered_uav_ros.nodes.controller import ControllerNode
    from tethered_uav_ros.ros.parameters import use_command_line
    args = ['--ros-args', *params_file_args('cable'), '-p', 'robust.enabled:=true',
            '-p', 'rate_hz:=25.0', '-p', 'disturbance.eps_s:=0.05',
            '-p', 'disturbance.max_sample_period_s:=0.01']
    use_command_line(args)
    rclpy.init(args=args)
    try:
        node = ControllerNode()
        try:
            observer = node.controller.observer
            ok, reason = _set(node, 'disturbance.eps_s', 0.03)
            assert not ok and 'disturbance.eps_s' in reason and 'rate_hz=25' in reason, reason
            assert observer.config.eps_s == 0.05
            assert _set(node, 'disturbance.eps_s', 0.04) == (True, '')
            assert observer.config.eps_s == 0.04
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
        use_command_line([])
