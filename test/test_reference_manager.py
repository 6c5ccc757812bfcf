"""The controller's reference manager without ROS: every way a reference is taken or refused.

System ``config/cable.yaml``, output ``y^a``; the current outputs are a hover at ``q = (2.0,
0.8, 0.1)``, 5 N of tension, yaw 0.3 rad, above a displaced and yawed platform. References
are compared with the trajectories they must equal (values to 1e-9: the polynomials are
exact, only rounding differs).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tethered_uav_ros.control.extended_model import OUTPUT_SETS
from tethered_uav_ros.control.reference_manager import ReferenceConfig, ReferenceManager
from tethered_uav_ros.core.flatness import FlatnessMap
from tethered_uav_ros.core.frames import rot_z
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.trajectories import Rebased, SetpointSchedule, Sinusoid

PARAMS = load_system_params(config_path('cable'))
NAMES = OUTPUT_SETS['a']
FLATNESS = FlatnessMap(PARAMS, 'a')
PLATFORM = PlatformState.static(position_w=[0.3, -0.2, 0.1], rotation_wc=rot_z(0.2))
HOVER = np.array([2.0, 0.8, 0.1, 5.0, 0.3])
CONFIG = ReferenceConfig(transition_duration_s=1.0, feasibility_horizon_s=5.0)
TOL = 1e-9


def held(values=HOVER) -> ReferenceManager:
    manager = ReferenceManager(PARAMS, NAMES, 'a', FLATNESS, CONFIG)
    assert manager.hold(np.array(values, dtype=float), 0.0, PLATFORM) == ''
    return manager


def test_hold_clips_the_link_force_and_refuses_undefined_or_infeasible_outputs():
    manager = held([2.0, 0.8, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(manager.values(7.0), [2.0, 0.8, 0.1, 1.0, 0.3], atol=TOL)
    assert manager.source == 'setpoint'
    fresh = ReferenceManager(PARAMS, NAMES, 'a', FLATNESS, CONFIG)
    assert 'not all defined' in fresh.hold(np.array([2.0, 0.8, 0.1, math.nan, 0.3]), 0.0,
                                           PLATFORM)
    assert 'link_length_max' in fresh.hold(np.array([9.0, 0.8, 0.1, 5.0, 0.3]), 0.0, PLATFORM)
    assert fresh.reference is None


def test_setpoints_transition_smoothly_keep_nan_channels_and_turn_the_short_way():
    manager = held()
    decision = manager.setpoint(np.array([2.3, math.nan, math.nan, 6.0,
                                          0.3 - 2 * math.pi + 0.2]), 2.0, PLATFORM)
    assert decision.accepted and manager.accepted == 1
    expected = SetpointSchedule(NAMES, HOVER, [(2.0, [2.3, 0.8, 0.1, 6.0, 0.5], 1.0)])
    for t in (1.5, 2.0, 2.4, 3.0, 9.0):
        np.testing.assert_allclose(manager.jet(t, 4), expected.evaluate(t), atol=TOL)
    # A second setpoint during the transition joins it C4 (it is appended).
    assert manager.setpoint(np.array([2.5, math.nan, math.nan, math.nan, math.nan]), 2.5,
                            PLATFORM).accepted
    # Across 2e-9 s the jet moves by 2e-9 times the 5th derivative (< 1e4 here): < 1e-4.
    before, after = manager.jet(2.5 - 1e-9, 4), manager.jet(2.5 + 1e-9, 4)
    np.testing.assert_allclose(before, after, atol=1e-4)
    # Infeasible (40 N > link.force_max 30 N): refused, the reference kept.
    kept = manager.reference
    decision = manager.setpoint(np.array([math.nan, math.nan, math.nan, 40.0, math.nan]), 2.6,
                                PLATFORM)
    assert not decision.accepted and 'link_force_max' in decision.reason
    assert manager.reference is kept and manager.rejected == 1
    assert manager.last_rejection.startswith('reference/setpoint: infeasible')


def test_trajectories_start_from_the_current_reference_or_are_refused():
    manager = held()
    # While the setpoint transition runs, no trajectory.
    assert manager.setpoint(np.array([2.2, math.nan, math.nan, math.nan, math.nan]), 0.0,
                            PLATFORM).accepted
    joints, times = ('link_length', 'yaw'), np.array([1.0, 2.0])
    values = np.array([[2.3, 0.3 + 2 * math.pi], [2.4, 0.2 + 2 * math.pi]])
    decision = manager.trajectory(joints, times, values, 0.5, 0.5, PLATFORM)
    assert not decision.accepted and 'runs until' in decision.reason
    # After it: a first point later than the start gets the current reference prepended, the
    # yaw is unwrapped onto the current one (no turn), other channels are held.
    decision = manager.trajectory(joints, times, values, 1.5, 1.5, PLATFORM)
    assert decision.accepted, decision.reason
    np.testing.assert_allclose(manager.values(1.5), [2.2, 0.8, 0.1, 5.0, 0.3], atol=TOL)
    np.testing.assert_allclose(manager.values(2.5), [2.3, 0.8, 0.1, 5.0, 0.3], atol=1e-6)
    np.testing.assert_allclose(manager.values(3.5), [2.4, 0.8, 0.1, 5.0, 0.2], atol=1e-6)
    assert manager.source == 'trajectory' and manager.busy_until_s == pytest.approx(3.5)
    # A setpoint while it runs is refused; so is another trajectory.
    assert 'a trajectory runs' in manager.setpoint(np.full(5, 0.1), 2.0, PLATFORM).reason
    assert 'runs until' in manager.trajectory(joints, times, values, 2.0, 2.0, PLATFORM).reason
    # Later: a first point at the start time must equal the current reference ...
    jump = manager.trajectory(('link_length',), np.array([0.0, 1.0]), np.array([[2.5], [2.6]]),
                              4.0, 4.0, PLATFORM)
    assert not jump.accepted and 'a jump' in jump.reason
    # ... a trajectory must not end before now, and must be a valid spline.
    past = manager.trajectory(('link_length',), np.array([0.5]), np.array([[2.4]]), 2.0, 4.0,
                              PLATFORM)
    assert not past.accepted and 'ends before' in past.reason
    on_time = manager.trajectory(('link_length',), np.array([0.0, 1.0]),
                                 np.array([[2.4], [2.5]]), 4.0, 4.0, PLATFORM)
    assert on_time.accepted, on_time.reason
    assert manager.rejected == 5


def test_ramp_in_goes_to_a_setpoint_received_during_the_hold():
    manager = held()
    assert manager.setpoint(np.array([2.2, 0.9, math.nan, 6.0, math.nan]), 0.5,
                            PLATFORM).accepted
    estimated = np.array([2.05, 0.85, 0.1, 0.1, 0.3])
    reason, what = manager.ramp_in(estimated, 3.0, PLATFORM)
    assert reason == '' and 'reaching' in what
    np.testing.assert_allclose(manager.values(3.0), estimated, atol=TOL)
    np.testing.assert_allclose(manager.values(4.0), [2.2, 0.9, 0.1, 6.0, 0.3], atol=TOL)
    # A new setpoint during the ramp-in is checked from its end on (the ramp starts with a
    # slack cable, outside the feasible set, on purpose).
    assert manager.setpoint(np.array([2.3, math.nan, math.nan, math.nan, math.nan]), 3.5,
                            PLATFORM).accepted


def test_rebase_returns_to_a_setpoint_or_fades_into_a_trajectory():
    manager = held()
    assert manager.setpoint(np.array([2.2, math.nan, math.nan, math.nan, math.nan]), 0.0,
                            PLATFORM).accepted
    estimated = np.array([2.1, 0.75, 0.12, 4.0, 0.3 + 2 * math.pi - 0.05])
    reason, what = manager.rebase(estimated, 0.5, PLATFORM)
    assert reason == '' and 'setpoint' in what
    np.testing.assert_allclose(manager.values(0.5), [2.1, 0.75, 0.12, 4.0, 0.25], atol=TOL)
    np.testing.assert_allclose(manager.values(1.5), [2.2, 0.8, 0.1, 5.0, 0.3], atol=TOL)
    # A trajectory (here a plan) goes on where it is by now, the offset fading out.
    plan = Sinusoid(NAMES, offset=HOVER, amplitude=[0.1, 0.05, 0.05, 0.5, 0.1],
                    frequency_hz=[0.1] * 5, phase_rad=np.zeros(5))
    manager.set_plan(plan)
    reason, what = manager.rebase(estimated, 4.0, PLATFORM)
    assert reason == '' and 'fading offset' in what
    assert isinstance(manager.reference, Rebased) and manager.source == 'trajectory'
    np.testing.assert_allclose(manager.values(4.0), [2.1, 0.75, 0.12, 4.0, 0.25], atol=TOL)
    np.testing.assert_allclose(manager.jet(5.0, 4), plan.evaluate(5.0), atol=TOL)
    # ... with the plan's rates and higher derivatives (the fade starts at rest).
    np.testing.assert_allclose(manager.jet(4.0, 4)[1:], plan.evaluate(4.0)[1:], atol=TOL)


def test_references_during_a_fade_change_the_plan_under_it():
    manager = held()
    estimated = np.array([2.1, 0.75, 0.12, 4.0, 0.3])
    assert manager.rebase(estimated, 1.0, PLATFORM)[0] == ''
    fade_end = 2.0
    # A setpoint half way through the fade: accepted (relative to the plan, the held
    # outputs, at rest), the reference continuous where it is taken, the new plan after.
    before = manager.jet(1.5, 4)
    decision = manager.setpoint(np.array([2.3, math.nan, math.nan, math.nan, math.nan]), 1.5,
                                PLATFORM)
    assert decision.accepted, decision.reason
    np.testing.assert_allclose(manager.jet(1.5, 4), before, atol=TOL)
    expected = SetpointSchedule(NAMES, HOVER, [(1.5, [2.3, 0.8, 0.1, 5.0, 0.3], 1.0)])
    for t in (fade_end, 2.5, 4.0):
        np.testing.assert_allclose(manager.jet(t, 4), expected.evaluate(t), atol=TOL)
    # A trajectory once the plan is at rest, while a new fade runs, starts from the plan.
    assert manager.rebase(estimated, 3.0, PLATFORM)[0] == ''
    decision = manager.trajectory(('link_length',), np.array([1.0]), np.array([[2.5]]), 3.2,
                                  3.2, PLATFORM)
    assert decision.accepted, decision.reason
    assert manager.source == 'trajectory' and manager.busy_until_s == pytest.approx(4.2)
    np.testing.assert_allclose(manager.values(4.2), [2.5, 0.8, 0.1, 5.0, 0.3], atol=1e-6)
