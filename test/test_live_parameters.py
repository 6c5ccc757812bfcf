"""Live tuning with the ROS tools: a parameter client (as ``ros2 param``) against running nodes.

The winch driver runs as a process (no device: its port refuses, it keeps reconnecting) and
an in-process rclpy node talks to it through the parameter services, as ``ros2 param
describe / set / get`` do. What must hold:

- tunable parameters are writable and say so; the others are read-only and say that they
  need a restart;
- a valid change takes effect (observed on ``/diagnostics``: a winch command is clamped to
  the new torque limit);
- an invalid change is refused with its rule as the reason, by the same rules as at start-up
  (a range, and a rule between two parameters), and the value in force is unchanged;
- the controller as a process: a reference offset set live moves the commands without a
  jump (compared with the same flight without it and with the offset as a step) and equals
  the in-process supervisor's; an offset out of range, on a channel the law lacks or with an
  infeasible reference is refused with its rule.
"""

from __future__ import annotations

import pytest
from rcl_interfaces.msg import ParameterType
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient

from ros_testing import NodeProcess, RosProbe
from tethered_uav_ros.ros.messages import joint_state
from tethered_uav_ros.ros.qos import COMMAND

START_TIMEOUT_S = 30.0
POLL_S = 0.05
NAMESPACE = '/live'
#: 1 N of winch force at r_W = 0.05 m, gear 1: 0.05 N m per N of force.
RADIUS_M = 0.05
PARAMS = f"""/**:
  ros__parameters:
    actuator: {{mode: active, radius: {RADIUS_M}}}
/**/winch_driver:
  ros__parameters:
    port_url: socket://127.0.0.1:9
    reconnect_min_s: 1.0
    torque_limit_nm: 0.2
    diagnostics_period_s: 0.1
"""


class Probe(RosProbe):
    def __init__(self) -> None:
        super().__init__('live_parameter_probe', START_TIMEOUT_S, POLL_S)
        self.record_diagnostics()
        self.client = AsyncParameterClient(self.node, f'{NAMESPACE}/winch_driver')

    def wait(self, future):
        assert self.spin_until(future.done), 'the parameter service did not answer'
        return future.result()

    def winch(self, key: str) -> str | None:
        return self.diagnostics.get('winch_driver: winch', {}).get(key)


@pytest.fixture
def probe(isolated_ros_env):
    p = Probe()
    yield p
    p.close()


@pytest.fixture
def winch(isolated_ros_env, tmp_path, probe):
    node = NodeProcess('winch_driver', isolated_ros_env, tmp_path,
                       ['-r', f'__ns:={NAMESPACE}'], params_text=PARAMS)
    assert probe.spin_until(lambda: probe.client.services_are_ready()
                            and probe.winch('state') is not None), node.output()
    yield node
    assert node.stop() == 0, node.output()


def test_descriptors_say_what_is_tunable_and_what_needs_a_restart(probe, winch):
    names = ['torque_limit_nm', 'hold_time_s', 'stamp_limits.max_age_s', 'port_url',
             'feedback_rate_hz']
    descriptors = {d.name: d for d in probe.wait(probe.client.describe_parameters(names))
                   .descriptors}
    for name in ('torque_limit_nm', 'hold_time_s', 'stamp_limits.max_age_s'):
        assert not descriptors[name].read_only and 'tunable' in descriptors[name].description
    for name in ('port_url', 'feedback_rate_hz'):
        assert descriptors[name].read_only and 'restart' in descriptors[name].description
    limit = descriptors['torque_limit_nm']
    assert limit.type == ParameterType.PARAMETER_DOUBLE and '[N m]' in limit.description
    assert (limit.floating_point_range[0].from_value,
            limit.floating_point_range[0].to_value) == (1e-6, 100.0)


def _set(probe: Probe, name: str, value) -> tuple[bool, str]:
    (result,) = probe.wait(probe.client.set_parameters([Parameter(name, value=value)])).results
    return result.successful, result.reason


def _get(probe: Probe, name: str):
    (value,) = probe.wait(probe.client.get_parameters([name])).values
    return value.double_value


def test_a_valid_change_takes_effect_and_an_invalid_one_is_refused_with_its_rule(probe, winch):
    command_pub = probe.node.create_publisher(type(joint_state(0.0, ['x'])), f'{NAMESPACE}/'
                                              'winch/command', COMMAND)
    # 8 N needs 0.4 N m: clamped to the 0.2 N m of the params file.
    force_n = 8.0

    def command():
        command_pub.publish(joint_state(0.0, ['link_length'], effort=[force_n]))

    assert probe.spin_until(lambda: probe.winch('commanded_torque_nm') == '0.2', action=command)

    assert _set(probe, 'torque_limit_nm', 0.5) == (True, '')
    assert _get(probe, 'torque_limit_nm') == 0.5
    # In effect at once: the next command is clamped to the new limit no more.
    assert probe.spin_until(lambda: probe.winch('commanded_torque_nm') == '0.4', action=command)

    # The range is the descriptor's too, so rclpy refuses it first, naming the range.
    ok, reason = _set(probe, 'torque_limit_nm', -1.0)
    assert not ok and 'torque_limit_nm' in reason and '1e-06' in reason and '100.0' in reason
    ok, reason = _set(probe, 'safe_torque_nm', 0.7)
    assert not ok and reason == ('safe_torque_nm=0.7: |safe_torque_nm| must be <= '
                                 'torque_limit_nm (0.5)')
    ok, reason = _set(probe, 'torque_limit_nm', 7)
    assert not ok, 'an integer for a double parameter must be refused'
    ok, reason = _set(probe, 'port_url', 'socket://127.0.0.1:10')
    assert not ok and 'read-only' in reason.lower()
    assert _get(probe, 'torque_limit_nm') == 0.5
    assert probe.spin_until(lambda: probe.winch('commanded_torque_nm') == '0.4', action=command)
    assert winch.alive(), winch.output()


# --- the controller and the estimator, in-process: what each change reaches ------------------

def _in_process(module: str, class_name: str, config: str = 'cable'):
    """A node of ``module`` built in this process from ``config/<config>.yaml``."""
    import importlib

    import rclpy

    from tethered_uav_ros.core.params import params_file_args
    from tethered_uav_ros.ros.parameters import use_command_line
    args = ['--ros-args', *params_file_args(config)]
    use_command_line(args)
    rclpy.init(args=args)
    return getattr(importlib.import_module(f'tethered_uav_ros.nodes.{module}'), class_name)()


@pytest.fixture
def in_process(isolated_ros_env):
    import rclpy

    from tethered_uav_ros.ros.parameters import use_command_line
    nodes = []

    def make(module: str, class_name: str, config: str = 'cable'):
        nodes.append(_in_process(module, class_name, config))
        return nodes[-1]

    yield make
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown()
    use_command_line([])


def _refused(node, name: str, value) -> str:
    (result,) = node.set_parameters([Parameter(name, value=value)])
    assert not result.successful, f'{name}={value!r} was accepted'
    return result.reason


def test_controller_changes_reach_the_supervisor_and_the_law(in_process):
    node = in_process('controller', 'ControllerNode')
    sup, law = node.supervisor, node.controller
    assert all(node.set_parameters([Parameter('stale_timeout.estimate_s', value=0.35),
                                    Parameter('safe_hold.blend_s', value=1.5),
                                    Parameter('limits.torque_max_nm', value=0.8),
                                    Parameter('transition_duration_s', value=2.0)]))
    assert (sup.config.estimate_timeout_s, sup.config.safe_hold_blend_s) == (0.35, 1.5)
    assert sup.reference.config.transition_duration_s == 2.0
    assert law.limits.torque_max_nm == 0.8
    assert node.set_parameters([Parameter('poles.yaw', value=[-1.0, -2.0])])[0].successful
    assert law.gains.poles['yaw'] == (-1.0, -2.0)
    # The link-force bounds: the reference checks and the hold use the new ones.
    assert node.set_parameters([Parameter('link.force_max', value=12.0)])[0].successful
    assert sup.params.link.force_max_n == 12.0
    assert sup.reference.flatness.params.link.force_max_n == 12.0
    # Refused with the rule, nothing changed.
    assert 'taut' in _refused(node, 'link.force_min', 0.0)
    assert 'must be > link.force_min' in _refused(node, 'link.force_max', 0.1)
    assert 'left half-plane' in _refused(node, 'poles.elevation', [-1.0, -2.0, -3.0, 0.5])
    assert 'read-only' in _refused(node, 'rate_hz', 50.0).lower()
    assert sup.params.link.force_max_n == 12.0 and law.gains.poles['yaw'] == (-1.0, -2.0)
    # The offsets: before engage taken as they are (nothing is commanded), checked by rule.
    assert node.set_parameters([Parameter('reference_offset.yaw', value=0.2)])[0].successful
    assert sup.reference.offset_values(0.0).tolist() == [0.0, 0.0, 0.0, 0.0, 0.2]
    assert 'have no thrust_angle' in _refused(node, 'reference_offset.thrust_angle', 0.1)
    assert 'reference_offset.link_length' in _refused(node, 'reference_offset.link_length', 3.0)


def test_sfl_poles_and_the_torque_limit_reach_the_planar_law(in_process):
    """The planar SFL law (config planar_imu_only): its poles and torque bound set live."""
    node = in_process('controller', 'ControllerNode', 'planar_imu_only')
    law = node.controller
    assert all(r.successful for r in node.set_parameters(
        [Parameter('sfl.poles_elevation', value=[-2.0, -3.0]),
         Parameter('limits.torque_max_nm', value=0.7)]))
    # K_P = p1 p2, K_D = -(p1 + p2) (SflPoles.gains).
    assert (law.gains.kp_elevation, law.gains.kd_elevation) == (6.0, 5.0)
    assert law.limits.torque_max_nm == 0.7
    assert 'left half-plane' in _refused(node, 'sfl.poles_thrust_angle', [-1.0, 1.0])
    assert 'limits.torque_max_nm' in _refused(node, 'limits.torque_max_nm', 0.0)
    assert (law.gains.kp_elevation, law.limits.torque_max_nm) == (6.0, 0.7)


def test_estimator_changes_reach_the_supervisor_and_the_observer(in_process):
    node = in_process('estimator', 'EstimatorNode')
    core, observer = node.core, node.core.observer
    assert node.set_parameters([Parameter('observer.eps_s', value=0.08)])[0].successful
    assert observer.config.eps_s == 0.08 and observer.hgo.eps_s == 0.08
    assert all(node.set_parameters([Parameter('stale_timeout.gimbal_s', value=0.3),
                                    Parameter('gap_horizon_s', value=1.0)]))
    assert core.config.stale_timeouts_s['gimbal'] == 0.3 and core.config.gap_horizon_s == 1.0
    # eps below the largest encoder period (0.02 s): the discretisation rule refuses it.
    reason = _refused(node, 'observer.eps_s', 0.01)
    assert 'observer.eps_s=0.01' in reason and 'max_sample_period_s' in reason
    assert 'read-only' in _refused(node, 'publish_rate_hz', 10.0).lower()
    assert observer.hgo.eps_s == 0.08


# --- the controller as a process: a reference offset set live, applied bumplessly ----------

#: Estimate after whose command the offset is set (mid-flight, as the DFL pole test).
OFFSET_AT = 25
OFFSET_ELEVATION_RAD = 0.05
#: transition_duration_s set live before the offset: the move of the offset takes this long.
OFFSET_MOVE_S = 3.0


def test_a_reference_offset_set_live_moves_the_commands_without_a_jump(
        isolated_ros_env, processes, tmp_path):
    """``ros2 param set``-equivalent on the running controller: a reference offset.

    The estimates of a recorded flight go through the controller node in lockstep (the
    parity test's :class:`Lockstep` of test_nodes_estimator_controller); after the command
    for estimate OFFSET_AT a parameter client in this process sets ``transition_duration_s``
    and then ``reference_offset.elevation``, after three refusals: out of range (the
    descriptor's), a channel the output set ``a`` lacks, and an offset whose reference is
    infeasible (the same feasibility check as a new reference). The node's commands equal
    those of the in-process supervisor given the same changes at the same estimate (1e-9, as
    the parity test), so the change reached the reference manager and took effect at the next
    step.

    Bumpless: the offset moves C4 over OFFSET_MOVE_S, so the reference's jet at the change is
    the one without it. The first command after the change has the untuned thrust (the
    compensator integrated it before, 1e-12) and rates within 1e-2 rad/s of the untuned ones:
    in one 20 ms step the 4th derivative that the rate command feeds forward grows to about
    15120 tau / T^4 * 0.05 rad (tau = dt / T) ~ 0.06 rad/s^4, which moves the rates by ~1e-3
    rad/s (7.5e-4 measured). The same offset as a step of the reference moves them by 0.44
    rad/s (measured): the replay with a step shows what the smooth move avoids (> 0.1 rad/s).
    Later the commands move away from the untuned ones (the offset takes effect).
    """
    from dataclasses import replace

    import numpy as np
    from rclpy.parameter_client import AsyncParameterClient

    from test_nodes_estimator_controller import (WAIT_S, Lockstep, Probe as ControllerProbe,
                                                 _recorded_flight, assert_same_commands)
    from tethered_uav_ros.control.reference_manager import ReferenceOffsets
    from tethered_uav_ros.core.trajectories import Constant, Summed

    probe = ControllerProbe()
    try:
        lockstep = Lockstep(probe, processes, isolated_ros_env, tmp_path, _recorded_flight())
        client = AsyncParameterClient(probe.node, 'controller')
        answers = {}

        def set_one(name: str, value) -> tuple[bool, str]:
            future = client.set_parameters([Parameter(name, value=value)])
            assert probe.spin_until(future.done, WAIT_S), 'the parameter service did not answer'
            (result,) = future.result().results
            return result.successful, result.reason

        def tune() -> None:
            assert probe.spin_until(client.services_are_ready, WAIT_S)
            answers['move'] = set_one('transition_duration_s', OFFSET_MOVE_S)
            answers['range'] = set_one('reference_offset.elevation', 0.9)
            answers['channel'] = set_one('reference_offset.thrust_angle', 0.1)
            answers['infeasible'] = set_one('reference_offset.link_force', -19.0)
            answers['offset'] = set_one('reference_offset.elevation', OFFSET_ELEVATION_RAD)

        received = lockstep.fly({OFFSET_AT: tune})
        stderr = lockstep.node.stderr()
    finally:
        probe.close()
    assert answers['move'] == (True, '') and answers['offset'] == (True, ''), answers
    ok, reason = answers['range']
    assert not ok and 'reference_offset.elevation' in reason and '0.5' in reason, reason
    ok, reason = answers['channel']
    assert not ok and reason.startswith('reference_offset.thrust_angle=0.1: must be 0'), reason
    ok, reason = answers['infeasible']
    assert not ok and 'infeasible' in reason and 'link_force_min' in reason, reason
    assert 'reference_offset.* changed at run time' in stderr

    def slower(supervisor) -> None:
        reference = replace(supervisor.config.reference, transition_duration_s=OFFSET_MOVE_S)
        supervisor.configure(replace(supervisor.config, reference=reference))

    def offset(supervisor) -> None:
        slower(supervisor)
        decision = supervisor.set_reference_offsets(
            ReferenceOffsets(elevation=OFFSET_ELEVATION_RAD))
        assert decision.accepted, decision.reason

    def step(supervisor) -> None:
        slower(supervisor)
        manager = supervisor.reference
        values = ReferenceOffsets(elevation=OFFSET_ELEVATION_RAD).values(supervisor.names)
        manager.reference = Summed(manager.reference, Constant(supervisor.names, values))

    expected, supervisor = lockstep.replay(received, {OFFSET_AT: offset})
    assert_same_commands(lockstep, received, expected)
    untuned, _ = lockstep.replay(received, {OFFSET_AT: slower})
    stepped, _ = lockstep.replay(received, {OFFSET_AT: step})
    index = [lockstep.index_of(c) for c in received]
    first = index.index(OFFSET_AT) + 1
    for a, b in zip(expected[:first], untuned[:first]):
        assert (a.thrust_n, *a.body_rates_flu) == (b.thrust_n, *b.body_rates_flu)

    def rate_change(commands, k: int) -> float:
        return float(np.abs(commands[k].body_rates_flu - untuned[k].body_rates_flu).max())

    assert expected[first].thrust_n == pytest.approx(untuned[first].thrust_n, abs=1e-12)
    assert rate_change(expected, first) < 1e-2, rate_change(expected, first)
    assert rate_change(stepped, first) > 0.1, rate_change(stepped, first)
    assert max(rate_change(expected, k) for k in range(first, len(expected))) > 1e-2
    # Part of the way (the flight ends before the move does), always towards the new value.
    moved = supervisor.reference.offset_values(supervisor.t_now())
    assert 0.0 < moved[supervisor.names.index('elevation')] < OFFSET_ELEVATION_RAD
