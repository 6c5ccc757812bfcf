"""The mission's judgement of a flight against a fake stack: what must not end as success.

Beside ``test_launch_scripts.py`` (whose fake stack and mission runner these tests use), so
that module stays short enough to run as a background job with SIGINT ignored within its
time budget.
"""

import time

import pytest

from test_launch_scripts import FakeStack, _mission_config, _run_mission
from tethered_uav_ros.tools import mission


@pytest.fixture
def stack(isolated_ros_env):
    fake = FakeStack()
    yield fake
    fake.close()


def test_a_flight_that_ends_in_the_autopilots_failsafe_is_not_a_success(
        stack, isolated_ros_env, tmp_path):
    """PX4's failsafe leaves OFFBOARD and it is not regained before the mission's time is up:
    exit 5 naming the failsafe (it was reported as success), no disarm in the air."""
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
        stack, isolated_ros_env, tmp_path):
    """Every node alive, every counter growing, but the link length 6.1 m off its reference
    (a fall after a failsafe re-entry, as measured in SITL): exit 5 naming it, no disarm."""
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
