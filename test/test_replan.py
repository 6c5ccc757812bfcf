"""The replan of a resume without ROS: from a state far from the plan, moving, back onto it.

The state is the one measured in a SITL flight of ``config/cable.yaml`` when PX4 came back to
OFFBOARD after its failsafe hold on the moving deck (1 m/s): ``l`` 2.70 m and ``phi`` 2.66
rad against the plan's 2.0 m and 0.8 rad, moving away at ``l'`` 0.49 m/s and ``phi'`` 0.17
rad/s, the winch at 0.59 N. Layers: the reference manager's replan against its defining
conditions (starts at the state's values and derivatives, C4 to the 4th derivative the
DFL^a needs, ends on the plan, feasible on a fine grid), the dry run for the mission, and
the in-process closed loop through PX4's position hold (``run_closed_loop``'s
``autopilot_holds``): the resume from the far state starts with the law's error zero and
converges.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from tethered_uav_ros.control.base import PoleGains
from tethered_uav_ros.control.dfl import DflController
from tethered_uav_ros.control.extended_model import OUTPUT_SETS
from tethered_uav_ros.control.reference_manager import (REPLAN_MEAN_SPEED_M_S, REPLAN_STRETCHES,
                                                        ReferenceConfig, ReferenceManager)
from tethered_uav_ros.core.flatness import FlatnessMap, check_feasibility, \
    flat_outputs_from_trajectory
from tethered_uav_ros.core.frames import link_direction
from tethered_uav_ros.core.model import vehicle_position_w
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.core.trajectories import MAX_ORDER, Rebased
from tethered_uav_ros.estimation.hgo import GeneralObserver, GeneralObserverConfig
from tethered_uav_ros.sim.platform_motion import ShipPlatform
from tethered_uav_ros.tools.closed_loop import ClosedLoopConfig, run_closed_loop
from tethered_uav_ros.tools.scenario import SHIP_MOTION, plan_reference

PARAMS = load_system_params(config_path('cable'))
NAMES = OUTPUT_SETS['a']
FLATNESS = FlatnessMap(PARAMS, 'a')
SHIP = ShipPlatform(**SHIP_MOTION)
DECK = SHIP.state(10.0)
PLAN = np.array([2.0, 0.8, 0.0, 5.0, 0.0])
#: The measured state at the resume (module docstring); NaN: rates the estimate does not give.
FAR = np.array([2.70, 2.66, 0.003, 0.59, 0.001])
FAR_RATES = np.array([[0.49, 0.17, 0.0, math.nan, math.nan]])
T_RESUME = 10.0


def held_plan() -> ReferenceManager:
    manager = ReferenceManager(PARAMS, NAMES, 'a', FLATNESS, ReferenceConfig())
    assert manager.hold(PLAN, 0.0, DECK) == ''
    return manager


def test_the_replan_starts_at_the_state_is_c4_ends_on_the_plan_and_is_feasible():
    manager = held_plan()
    reason, what = manager.rebase(FAR, T_RESUME, DECK, FAR_RATES)
    assert reason == '', reason
    fade = manager._fade
    duration = fade.duration
    # 3.79 m from the plan's position: the fade takes that at REPLAN_MEAN_SPEED_M_S (7.6 s),
    # not the 3 s of a short gap, which carrying the state's rates would ask for more than
    # the body-rate limit (measured: 7.4 rad/s against 5 at t+1.5 s).
    distance = np.linalg.norm(FAR[0] * link_direction(FAR[1], FAR[2])
                              - PLAN[0] * link_direction(PLAN[1], PLAN[2]))
    assert duration == REPLAN_STRETCHES[0] * distance / REPLAN_MEAN_SPEED_M_S, what
    assert 'over 7.58 s' in what or 'over 7.58' in what, what
    short = Rebased(manager.plan, FAR - PLAN, T_RESUME, 3.0, np.nan_to_num(FAR_RATES))
    assert 'body_rate_max' in manager._check_fade(short, T_RESUME, DECK)
    start = manager.jet(T_RESUME, MAX_ORDER)
    # Values and the measured rates are the state's; the link force and yaw rates (not
    # measured) and the 2nd..4th derivatives are the plan's (a hold: zero). The polynomials
    # are exact: 1e-12 is rounding.
    np.testing.assert_allclose(start[0], FAR, atol=1e-12)
    np.testing.assert_allclose(start[1], np.nan_to_num(FAR_RATES[0]), atol=1e-12)
    np.testing.assert_allclose(start[2:], 0.0, atol=1e-9)
    # C4, the order the DFL^a's link-length and angle channels need: inside the fade each
    # row is the derivative of the one above (central differences, h = 1e-4 s: truncation
    # ~h^2 |y^(5)| < 1e-6); 1e-7 s before its end every derivative is that of the plan to
    # 1e-4 (the 4th vanishes linearly there); after it, the plan itself.
    h = 1e-4
    for t in T_RESUME + duration * np.array([0.1, 0.5, 0.9]):
        ahead, behind = manager.jet(t + h, MAX_ORDER), manager.jet(t - h, MAX_ORDER)
        np.testing.assert_allclose((ahead[:-1] - behind[:-1]) / (2 * h),
                                   manager.jet(t, MAX_ORDER)[1:], atol=1e-5)
    end = T_RESUME + duration
    np.testing.assert_allclose(manager.jet(end - 1e-7, MAX_ORDER)[0], PLAN, atol=1e-4)
    np.testing.assert_allclose(manager.jet(end - 1e-7, MAX_ORDER)[1:], 0.0, atol=1e-4)
    np.testing.assert_allclose(manager.jet(end + 1.0, MAX_ORDER)[0], PLAN, atol=1e-12)
    # Feasible on a grid 10x finer than the replan's own check: every bound but the link
    # force during the fade (it starts at the slack 0.59 N, below force_min, on purpose),
    # every bound from its end on.
    report = check_feasibility(FLATNESS, manager.reference, lambda _t: DECK, T_RESUME, end,
                               0.03)
    during = [v for v in report.violations if not v.bound.startswith('link_force')]
    assert not during, during
    after = check_feasibility(FLATNESS, manager.reference, lambda _t: DECK, end, end + 2.0,
                              0.05)
    assert after.feasible, after.violations


def test_the_dry_run_changes_nothing_and_without_derivatives_the_plans_are_taken():
    """``plan_rebase`` (the supervisor's dry run for the mission) leaves the plan alone; the
    rebase without derivatives (as before the replan) starts with the plan's rates."""
    manager = held_plan()
    replan = manager.plan_rebase(FAR, T_RESUME, DECK, FAR_RATES)
    assert replan.reason == '' and replan.fade is not None
    np.testing.assert_allclose(manager.jet(T_RESUME, 1), [PLAN, np.zeros(5)], atol=1e-12)
    assert manager._fade is None
    manager.rebase(FAR, T_RESUME, DECK)
    np.testing.assert_allclose(manager.jet(T_RESUME, 1)[1], 0.0, atol=1e-12)
    assert manager._fade.duration == pytest.approx(7.58, abs=0.01)
    assert manager.plan_rebase(FAR, T_RESUME, DECK, [0.1, math.inf, 0.0, 0.0, 0.0]).reason
    assert 'at most 4 rows' in manager.plan_rebase(FAR, T_RESUME, DECK, np.zeros((5, 5))).reason


POLES = {name: (-1.5, -2.0, -2.5, -3.0) for name in ('link_length', 'elevation', 'azimuth')}
POLES.update({name: (-2.0, -3.0) for name in ('link_force', 'yaw')})
HOLD = (2.0, 5.0)


@functools.lru_cache(maxsize=None)
def fly_through_the_autopilot_hold():
    """The scenario's flight on the deck with PX4's failsafe hold over HOLD (cached)."""
    duration_s = 14.0
    reference = plan_reference(PARAMS, 'a', duration_s)
    nominal = FLATNESS.evaluate(flat_outputs_from_trajectory(reference, 0.0), SHIP.state(0.0))
    observer = GeneralObserver(PARAMS, GeneralObserverConfig())
    observer.initialize(0.0, nominal.state)
    controller = DflController(PARAMS, 'a', PoleGains(POLES), rotation_model='rate',
                               rate_loop_bandwidth_rad_s=(25.0, 25.0, 15.0))
    config = ClosedLoopConfig(duration_s=duration_s, settle_time_s=2.0, control_period_s=0.01,
                              plant_dt_s=0.002, actuators='px4_rate_loop')
    trace: list = []
    log = run_closed_loop(PARAMS, controller, reference, SHIP, nominal.state, config,
                          rng=np.random.default_rng(7), estimator=observer,
                          link_force_estimate=nominal.link_force,
                          initial_thrust_n=nominal.inputs.thrust_n, autopilot_holds=[HOLD],
                          trace=trace)
    assert log.completed, log.failure
    return log, trace, reference


def test_after_the_autopilots_hold_the_resume_replans_from_the_far_state_and_converges():
    log, trace, plan = fly_through_the_autopilot_hold()
    changes = [(float(log.t[i]), str(log.mode[i])) for i in range(len(log.t))
               if i == 0 or log.mode[i] != log.mode[i - 1]]
    assert [mode for _, mode in changes] == ['tracking', 'failsafe_hold', 'tracking'], changes
    resumed_s = changes[2][0]
    assert abs(resumed_s - HOLD[1]) <= 0.02, changes  # two control periods
    step = next(s for s in trace if s.now_s >= resumed_s)
    # Far: the plan is more than the mission's former max_offset (0.5) away at the resume.
    planned = np.asarray(plan.evaluate(resumed_s, 0))[0]
    state = step.estimate.state
    assert np.max(np.abs(state.q[:2] - planned[:2])) > 0.5, (state.q, planned)
    # The reference starts at the estimate's values and rates (of l, phi, delta), and at the
    # law's 2nd and 3rd derivatives (the DFL's xi with the compensator the resume started):
    # exact, the law's error is zero in every component at the resume.
    reference = step.output.reference
    np.testing.assert_allclose(reference[0][:3], state.q, atol=1e-9)
    np.testing.assert_allclose(reference[1][:3], state.q_dot, atol=1e-9)
    # Bumpless: measured max errors in the first 0.2 s after the resume 1.6e-4 m, 1.5e-4 and
    # 3.0e-4 rad (bounds 30x: estimation noise). The rebase on values only (before the
    # replan) reached 0.36 m of length error after this resume, the replan 0.015 m.
    first = (log.t >= resumed_s) & (log.t < resumed_s + 0.2)
    bump = np.abs(log.error[first][:, :3]).max(axis=0)
    assert np.all(bump < [0.005, 0.005, 0.01]), bump
    # Airborne throughout, the link never beyond force_max; measured: >= 1.56 m above the
    # deck, f_L <= 5.0 N.
    heights = [vehicle_position_w(q, SHIP.state(t))[2] - SHIP.state(t).position_w[2]
               for q, t in zip(log.q, log.t)]
    assert min(heights) > 1.0 and log.link_force_n.max() < PARAMS.link.force_max_n
    # Tracked all the way back from 1.3 rad away and on the plan after the fade (6.75 s):
    # measured max errors after the resume 0.015 m, 0.010, 0.010 rad, 0.033 N, 8.4e-3 rad,
    # in the last 2 s 6.0e-3 m, 9.8e-3, 3.7e-3 rad, 2.1e-3 N, 6.4e-3 rad; bounds 3-5x.
    after = np.abs(log.error[log.t >= resumed_s]).max(axis=0)
    assert np.all(after < [0.08, 0.05, 0.04, 0.25, 0.03]), dict(zip(log.output_names, after))
    late = log.t >= log.t[-1] - 2.0
    worst = np.abs(log.error[late]).max(axis=0)
    assert np.all(worst < [0.025, 0.04, 0.01, 0.01, 0.02]), dict(zip(log.output_names, worst))
    # The last 2 s are after the fade.
    assert log.t[-1] - 2.0 > resumed_s + 6.75
