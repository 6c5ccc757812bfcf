"""The degradation ladder in closed loop, in-process: sensor gaps during a flight.

``config/cable.yaml`` on the ship deck of the scenario, flying its figure-eight with the tension
profile; DFL^a with the rate model (poles of the SITL configs) commands body rates through the
PX4-like rate loop (motor lag, 500 Hz plant), the general observer estimates from the
simulated IMU and encoders, both behind the same supervisors as the nodes. In a sensor gap
every IMU, winch and gimbal sample is lost (the platform and the applied inputs still
arrive). Ladder thresholds (the nodes' defaults): the inputs are stale after 0.1 s, the
estimator bridges up to ``gap_horizon_s`` = 0.5 s by prediction (DEGRADED), then withholds;
the controller's estimate is stale 0.1 s later (SAFE_HOLD). When the samples return after a
withheld gap the estimate is ``recovering`` (DEGRADED) for ``gap_recovery_s`` = 0.35 s
while the observer re-converges; the safe hold resumes only on a nominal estimate.

Assertions are physical: the modes in order and when, no new engage (the resume restarts the
compensator itself: one more ``engage`` call of the law, none of the supervisor), the cable
taut (``f_L`` above ``link.force_min`` = 1 N) and the vehicle airborne (over 1 m above the
deck) throughout, no thrust jump, and the tracking error back down after the gap. Bounds are
about 3x the values measured with this seed (noted at each).
"""

from __future__ import annotations

import functools

import numpy as np

from tethered_uav_ros.control.base import PoleGains
from tethered_uav_ros.control.dfl import DflController
from tethered_uav_ros.core.flatness import FlatnessMap, flat_outputs_from_trajectory
from tethered_uav_ros.core.model import vehicle_position_w
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.estimation.hgo import GeneralObserver, GeneralObserverConfig
from tethered_uav_ros.sim.platform_motion import ShipPlatform
from tethered_uav_ros.tools.closed_loop import ClosedLoopConfig, run_closed_loop
from tethered_uav_ros.tools.scenario import SHIP_MOTION, plan_reference

PARAMS = load_system_params(config_path('cable'))
PLATFORM = ShipPlatform(**SHIP_MOTION)
PERIOD_S = 0.01
GAP_START_S = 4.0
#: When the inputs turn stale, the estimator stops bridging, the controller sees it, and
#: how long the estimate is recovering after the gap.
STALE_S, HORIZON_S, ESTIMATE_TIMEOUT_S, RECOVERY_S = 0.1, 0.5, 0.1, 0.35
#: Mode changes happen at the first control period after a threshold: two periods of slack.
SLACK_S = 2 * PERIOD_S
POLES = {name: (-1.5, -2.0, -2.5, -3.0) for name in ('link_length', 'elevation', 'azimuth')}
POLES.update({name: (-2.0, -3.0) for name in ('link_force', 'yaw')})


class CountingDfl(DflController):
    """DFL^a that counts its ``engage`` calls."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.engages = 0

    def engage(self, *args, **kwargs) -> None:
        self.engages += 1
        super().engage(*args, **kwargs)


@functools.lru_cache(maxsize=None)
def fly(gap_end_s: float, duration_s: float):
    """One flight with a sensor gap from GAP_START_S to ``gap_end_s`` (cached: ~15 s)."""
    reference = plan_reference(PARAMS, 'a', duration_s)
    nominal = FlatnessMap(PARAMS, 'a').evaluate(flat_outputs_from_trajectory(reference, 0.0),
                                                PLATFORM.state(0.0))
    observer = GeneralObserver(PARAMS, GeneralObserverConfig())
    observer.initialize(0.0, nominal.state)
    controller = CountingDfl(PARAMS, 'a', PoleGains(POLES), rotation_model='rate',
                             rate_loop_bandwidth_rad_s=(25.0, 25.0, 15.0))
    config = ClosedLoopConfig(duration_s=duration_s, settle_time_s=2.0, control_period_s=PERIOD_S,
                              plant_dt_s=0.002, actuators='px4_rate_loop')
    log = run_closed_loop(PARAMS, controller, reference, PLATFORM, nominal.state, config,
                          rng=np.random.default_rng(7), estimator=observer,
                          link_force_estimate=nominal.link_force,
                          initial_thrust_n=nominal.inputs.thrust_n,
                          sensor_gaps=[(GAP_START_S, gap_end_s)])
    assert log.completed, log.failure
    return log, controller.engages


def mode_changes(log) -> list[tuple[float, str]]:
    return [(float(log.t[i]), str(log.mode[i])) for i in range(len(log.t))
            if i == 0 or log.mode[i] != log.mode[i - 1]]


def assert_taut_airborne_and_smooth(log) -> None:
    # Measured: f_L >= 3.99 N, >= 1.56 m above the deck, thrust steps <= 0.05 N per 10 ms.
    assert log.link_force_n.min() > PARAMS.link.force_min_n
    heights = [vehicle_position_w(q, PLATFORM.state(t))[2] - PLATFORM.state(t).position_w[2]
               for q, t in zip(log.q, log.t)]
    assert min(heights) > 1.0
    assert np.abs(np.diff(log.thrust_n)).max() < 0.15
    assert log.metrics.thrust_saturation_fraction == 0.0


def test_a_short_gap_is_bridged_degraded_and_tracking_goes_on_without_a_new_engage():
    gap_end_s = GAP_START_S + 0.3
    log, engages = fly(gap_end_s, 7.0)
    changes = mode_changes(log)
    assert [mode for _, mode in changes] == ['tracking', 'degraded', 'tracking'], changes
    assert abs(changes[1][0] - (GAP_START_S + STALE_S)) <= SLACK_S
    assert abs(changes[2][0] - gap_end_s) <= SLACK_S
    assert engages == 1
    assert_taut_airborne_and_smooth(log)
    # The prediction carries the loop: measured max errors during the gap and 0.5 s after
    # 4.7e-3 m, 9.4e-3 rad, 6.5e-3 rad, 8.0e-3 N, 3.9e-3 rad (before it 9.5e-3 m, 6.7e-3).
    window = (log.t >= GAP_START_S) & (log.t < gap_end_s + 0.5)
    worst = np.abs(log.error[window]).max(axis=0)
    assert np.all(worst < [0.03, 0.03, 0.03, 0.03, 0.015]), dict(zip(log.output_names, worst))


def test_a_long_gap_holds_safely_keeps_the_cable_taut_and_resumes_from_the_estimate():
    gap_end_s = GAP_START_S + 2.0
    log, engages = fly(gap_end_s, 10.0)
    changes = mode_changes(log)
    assert [mode for _, mode in changes] == ['tracking', 'degraded', 'safe_hold',
                                             'tracking'], changes
    assert abs(changes[1][0] - (GAP_START_S + STALE_S)) <= SLACK_S
    assert abs(changes[2][0] - (GAP_START_S + HORIZON_S + ESTIMATE_TIMEOUT_S)) <= SLACK_S
    assert abs(changes[3][0] - (gap_end_s + RECOVERY_S)) <= SLACK_S
    # The resume restarts the law's compensator (its second engage); nobody engaged again.
    assert engages == 2
    hold = log.mode == 'safe_hold'
    assert np.all(log.status[hold] == 'hold') and not np.any(log.body_rates_flu[hold])
    # The winch holds the tension (measured -4.94 .. -4.73 N; f_L >= 4.59 N in the hold).
    assert np.all(log.winch_force_n[hold] < -PARAMS.link.force_min_n)
    assert log.link_force_n[hold].min() > PARAMS.link.force_min_n
    assert_taut_airborne_and_smooth(log)
    # The plan went on during the hold; the resume replans from the estimate's values and
    # derivatives (the law's xi: the swing the vehicle had, so the law's error starts at
    # zero) and fades back into the plan over 3 s. Bumpless: in the first 0.2 s measured max
    # errors 1.1e-3 m, 7e-4, 8e-4 rad, 0.061 N (the estimate's link force), 1.4e-3 rad (the
    # rebase on values only, before the replan: 0.26 m/s of length rate error at once).
    # Measured max errors after the resume 0.020 m, 0.028, 4.0e-3 rad, 0.061 N, 0.023 rad
    # (values only: 0.072 m, 0.031, 0.17 rad, 0.16 N, 0.026 rad); in the last second (the
    # fade over) 0.017 m, 0.017, 2.1e-3 rad, 8.6e-3 N, 5.9e-3 rad.
    resumed = log.t >= changes[3][0]
    first = resumed & (log.t < changes[3][0] + 0.2)
    bump = np.abs(log.error[first]).max(axis=0)
    assert np.all(bump < [0.005, 0.003, 0.003, 0.2, 0.005]), dict(zip(log.output_names, bump))
    after = np.abs(log.error[resumed]).max(axis=0)
    assert np.all(after < [0.08, 0.1, 0.05, 0.2, 0.08]), dict(zip(log.output_names, after))
    late = log.t >= log.t[-1] - 1.0
    worst = np.abs(log.error[late]).max(axis=0)
    assert np.all(worst < [0.05, 0.06, 0.15, 0.03, 0.025]), dict(zip(log.output_names, worst))
