"""The mission against a fake stack: its judgement of a flight and the whole operation.

Beside ``test_launch_scripts.py`` (whose fake stack and mission runner these tests use; the
``fake_stack`` fixture is in ``conftest.py``), so that module stays short enough to run as a
background job with SIGINT ignored within its time budget.
"""

import json
from pathlib import Path
import textwrap
import time

from test_launch_scripts import _mission_config, _run_mission
from tethered_uav_ros.tools import mission


def test_a_flight_that_ends_in_the_autopilots_failsafe_is_not_a_success(
        fake_stack, isolated_ros_env, tmp_path):
    """PX4's failsafe leaves OFFBOARD and it is not regained before the mission's time is up:
    exit 5 naming the failsafe (it was reported as success), no disarm in the air."""
    stack = fake_stack()

    def failsafe_in_flight(_process):
        if (stack.armed_at is not None and not stack.refuse_offboard
                and time.monotonic() - stack.armed_at > 0.5):
            stack.refuse_offboard = True
            stack.mode_pub.publish(stack.String(data='AUTO.LOITER'))
    status, output = _run_mission(stack, isolated_ros_env, tmp_path, '--config',
                                  str(_mission_config(tmp_path)), '--duration', '3',
                                  every=failsafe_in_flight)
    assert status == mission.EXIT_ABORTED, output
    assert ('the flight ended with the autopilot in its failsafe (mode AUTO.LOITER)'
            in output), output
    assert 'arm(False)' not in stack.calls and 'ENDED AIRBORNE' in output, output


def test_mission_fails_a_flight_whose_vehicle_left_its_reference(
        fake_stack, isolated_ros_env, tmp_path):
    """Every node alive, every counter growing, but the link length 6.1 m off its reference
    (a fall after a failsafe re-entry, as measured in SITL): exit 5 naming it, no disarm."""
    stack = fake_stack()

    def diverge_in_flight(_process):
        if stack.armed_at is not None and time.monotonic() - stack.armed_at > 0.5:
            stack.tracking_error = [-6.1, 0.3]
    status, output = _run_mission(stack, isolated_ros_env, tmp_path, '--config',
                                  str(_mission_config(tmp_path)), '--duration', '20',
                                  every=diverge_in_flight)
    assert status == mission.EXIT_ABORTED, output
    assert ('the vehicle left its reference: |error link_length| = 6.1 > max_tracking_error 1'
            in output), output
    assert 'arm(False)' not in stack.calls and 'ENDED AIRBORNE' in output, output


def _operation_config(tmp_path: Path) -> Path:
    config = tmp_path / 'operation.yaml'
    config.write_text(textwrap.dedent('''\
        /**/mission:
          ros__parameters:
            engage_settle_s: 1.1
            progress_period_s: 0.5
            retry_delay_s: 0.1
            attempts: 2
            operation: true
            flight_hold_s: 0.5
            take_off_timeout_s: 5.0
            operation_landing_timeout_s: 5.0
        '''))
    return config


def test_mission_operation_takes_off_lands_and_disarms_on_operation_landed(
        fake_stack, isolated_ros_env, tmp_path):
    """The whole operation: arm on the deck, take-off, flight, landing, disarm when the
    controller reports operation/landed (no setpoint or trajectory is published)."""
    stack = fake_stack(landed=True, operation='nominal')
    result = tmp_path / 'result.json'
    status, output = _run_mission(stack, isolated_ros_env, tmp_path, '--config',
                                  str(_operation_config(tmp_path)), '--result', str(result))
    assert status == 0, output
    assert stack.calls == ['engage(True)', 'set_offboard', 'arm(True)', 'take_off', 'land',
                           'arm(False)', 'engage(False)'], output
    assert not stack.setpoints and not stack.trajectories
    outcome = json.loads(result.read_text())
    assert outcome['vehicle'] == mission.LEFT_LANDED and outcome['status'] == 0, outcome
    assert outcome['operation_phases'] == [
        'grounded', 'tension_up', 'thrust_ramp', 'climb', 'flight', 'approach', 'wait_window',
        'descent', 'ramp_down', 'landed'], outcome
    assert 'operation/landed (the controller: from the estimate): mavlink/arm(false)' in output


def test_mission_operation_abort_in_the_air_fails_and_never_disarms(
        fake_stack, isolated_ros_env, tmp_path):
    stack = fake_stack(operation='abort')
    status, output = _run_mission(stack, isolated_ros_env, tmp_path, '--config',
                                  str(_operation_config(tmp_path)))
    assert status == mission.EXIT_ABORTED, output
    assert 'the operation aborted into its hold' in output, output
    assert 'arm(False)' not in stack.calls and 'land' not in stack.calls, stack.calls
    assert 'ENDED AIRBORNE, NOT DISARMED (operation phase abort_hold)' in output, output
