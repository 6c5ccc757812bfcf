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


class CountingCheck:
    """``check_feasibility`` of the reference manager, recording each call's samples."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        from tethered_uav_ros.control import reference_manager

        self.calls: list[tuple[float, float, float]] = []
        self._original = reference_manager.check_feasibility
        monkeypatch.setattr(reference_manager, 'check_feasibility', self)

    def __call__(self, flatness_map, reference, platform_motion, t_start, t_end, dt):
        self.calls.append((t_start, t_end, dt))
        return self._original(flatness_map, reference, platform_motion, t_start, t_end, dt)

    @staticmethod
    def samples(call: tuple[float, float, float]) -> int:
        t_start, t_end, dt = call
        return int(math.floor((t_end - t_start) / dt + 1e-9)) + 1


def long_trajectory(duration_s: float = 590.0, dt_s: float = 0.5,
                    force_from_s: float = math.inf) -> tuple:
    """The soak's shape: a slow figure-eight with a tension profile, a waypoint every 0.5 s.

    1181 waypoints over 590 s (the soak of ``benchmarks/soak.py``); from ``force_from_s`` on
    the link force ramps to 40 N, above ``link.force_max`` (30 N).
    """
    t = dt_s * np.arange(int(round(duration_s / dt_s)) + 1)
    envelope = np.sin(np.pi * t / duration_s) ** 4
    force = 5.0 + 1.0 * envelope * 0.5 * (1.0 - np.cos(2 * np.pi * t / 20.0))
    force = np.where(t < force_from_s, force,
                     5.0 + 35.0 * np.clip((t - force_from_s) / 5.0, 0.0, 1.0))
    values = np.column_stack([0.8 + 0.05 * envelope * np.sin(4 * np.pi * t / 20.0),
                              0.1 + 0.1 * envelope * np.sin(2 * np.pi * t / 20.0), force])
    return ('elevation', 'azimuth', 'link_force'), t, values


LONG = ReferenceConfig(transition_duration_s=1.0, feasibility_horizon_s=120.0,
                       feasibility_dt_s=0.02, feasibility_ahead_s=1.0,
                       feasibility_step_samples=10)
#: Samples one check may take: the arrival stretch (ahead / dt + 1) or a step's samples.
MOST_SAMPLES = max(round(LONG.feasibility_ahead_s / LONG.feasibility_dt_s) + 1,
                   LONG.feasibility_step_samples)


def test_a_long_trajectory_is_taken_after_bounded_work_and_checked_before_it_is_tracked(
        monkeypatch):
    # The soak's trajectory: its whole horizon (120 s at 0.02 s: 6001 samples, ~3 s of work)
    # was checked in the callback that received it, and the control loop stood still.
    counting = CountingCheck(monkeypatch)
    manager = ReferenceManager(PARAMS, NAMES, 'a', FLATNESS, LONG)
    assert manager.hold(HOVER, 0.0, PLATFORM) == ''
    counting.calls.clear()
    joints, times, values = long_trajectory()
    decision = manager.trajectory(joints, times, values, 1.0, 1.0, PLATFORM)
    assert decision.accepted, decision.reason
    assert [counting.samples(c) for c in counting.calls] == [MOST_SAMPLES]
    assert counting.calls[0][0] == pytest.approx(1.0)
    # Stepped at the control period (33.3 Hz): each step checks a bounded stretch, and the
    # checked stretch stays feasibility_ahead_s ahead of the time until the horizon's end.
    period = 0.03
    checked_until = counting.calls[0][1]
    for k in range(1, 1200):
        t = 1.0 + k * period
        counting.calls.clear()
        assert manager.check_ahead(t, PLATFORM) == ''
        for call in counting.calls:
            assert counting.samples(call) <= MOST_SAMPLES
            # Contiguous on the check's grid: no instant skipped (1e-9: rounding of t).
            assert call[0] <= checked_until + LONG.feasibility_dt_s + 1e-9
            checked_until = call[1]
        assert checked_until >= min(t + LONG.feasibility_ahead_s, 121.0) - 1e-9
    # The whole horizon was checked, then nothing more.
    assert checked_until == pytest.approx(121.0)
    assert counting.calls == [] and manager.rejected == 0 and manager.refused_ahead == 0


def test_a_violation_found_ahead_stops_the_reference_before_it_is_used(monkeypatch):
    manager = ReferenceManager(PARAMS, NAMES, 'a', FLATNESS, LONG)
    assert manager.hold(HOVER, 0.0, PLATFORM) == ''
    # Feasible for 30 s, then the link force goes above its bound: taken on arrival.
    joints, times, values = long_trajectory(force_from_s=30.0)
    assert manager.trajectory(joints, times, values, 0.0, 0.0, PLATFORM).accepted
    period, t, refused = 0.03, 0.0, ''
    while not refused:
        t += period
        refused = manager.check_ahead(t, PLATFORM)
    # Found well before the bound is crossed (at 30 s the force is still 5 N; the thrust
    # bound, 35 N, is crossed first, ~2.8 s later), by the step checks running ahead of
    # the time.
    assert t < 30.0 - LONG.transition_duration_s
    assert 'infeasible: thrust_max at t+' in refused and 'refused before it is used' in refused
    assert manager.rejected == 1 and manager.refused_ahead == 1
    assert manager.last_rejection == f'reference: {refused}'
    assert manager.source == 'trajectory'
    assert manager.busy_until_s == pytest.approx(t + LONG.transition_duration_s)
    # C4 where the stop begins (the jet moves by ~2e-9 times the 5th derivative), at rest
    # where it was after transition_duration_s, and feasible from then on: the infeasible
    # part is never the reference.
    np.testing.assert_allclose(manager.jet(t - 1e-9, 4), manager.jet(t + 1e-9, 4), atol=1e-4)
    rest = manager.jet(t + 5.0, 4)
    np.testing.assert_allclose(rest[0], manager.values(t), atol=TOL)
    np.testing.assert_allclose(rest[1:], 0.0, atol=TOL)
    from tethered_uav_ros.core.flatness import check_feasibility
    report = check_feasibility(FLATNESS, manager.reference, lambda _t: PLATFORM, t, t + 60.0,
                               0.02)
    assert report.feasible, report.violations
    # After the stop, setpoints start from where it rests.
    assert manager.setpoint(np.array([2.1, math.nan, math.nan, math.nan, math.nan]),
                            t + 2.0, PLATFORM).accepted
    np.testing.assert_allclose(manager.values(t + 2.0), rest[0], atol=TOL)
