"""Take-off and landing on the platform's surface (``control/operation.py``, the runner).

Closed-form pieces of the phase machine first (the normal-force estimate, the deck-motion
predictor, the jets), then whole operations in-process: take-off, a short tethered flight and
the landing on the reference plant with contact, sensor noise on and the observers of
Table 4.6 in the loop (contact and lift-off detected from the estimates, never the truth),
against the issue's targets; the free-flying SE(3) comparison; a short campaign.
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import numpy as np
import pytest

from tethered_uav_ros.control.operation import (ContactForceEstimator, DeckMotionPredictor,
                                                OperationConfig, OperationInputs,
                                                OperationManager, point_c_from_q,
                                                q_jet_from_point_jet, surface_angle_jet,
                                                surface_normal_derivatives)
from tethered_uav_ros.core.flatness import FlatOutputs, yb_from_ya
from tethered_uav_ros.core.frames import E3, rot_y
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.sim.platform_motion import ShipPlatform, StaticPlatform
from tethered_uav_ros.tools import landing_campaign
from tethered_uav_ros.tools.operation import (OperationScenario, operation_config,
                                              plot_operation, run_free_flying_landing,
                                              run_operation)

PARAMS = load_system_params(config_path('cable'))
MASS, G = PARAMS.vehicle.mass_kg, PARAMS.gravity_m_s2


# --- closed form -------------------------------------------------------------------------------


def test_the_normal_force_estimate_closes_the_force_balance():
    # At rest on a 30 deg slope (body aligned), thrust 4 N along z_R, tension 6 N towards
    # the anchor uphill along the surface: the surface carries m g cos a - f_R (the link
    # lies in the surface), N = 12.74 - 4 = 8.74 N.
    alpha = math.radians(30.0)
    rotation = rot_y(alpha)
    specific_force = rotation.T @ (G * E3)  # the accelerometer at rest
    d_w = rotation @ np.array([1.0, 0.0, 0.0])  # anchor -> vehicle, downhill
    value = ContactForceEstimator.raw(MASS, rotation, specific_force, 4.0, 6.0, d_w,
                                      rotation @ E3)
    assert value == pytest.approx(MASS * G * math.cos(alpha) - 4.0, abs=1e-12)


def test_the_deck_motion_predictor_predicts_the_surface_normal_5_s_ahead():
    deck = ShipPlatform(roll_amplitude_rad=0.17, roll_frequency_rad_s=0.6, roll_phase_rad=0.3,
                        pitch_amplitude_rad=0.09, pitch_frequency_rad_s=0.5,
                        heave_amplitude_m=0.3, heave_frequency_rad_s=0.8)
    predictor = DeckMotionPredictor()
    for k in range(2500):  # 10 s of platform states at 250 Hz
        predictor.add(k * 0.004, deck.state(k * 0.004))
    predicted = predictor.predict_tilt([5.0])[0]
    truth = surface_normal_derivatives(deck.state(9.996 + 5.0))[0][:2]
    # The horizontal components of z_C are sinusoids up to the coupling of roll and pitch
    # (products of sines of 0.17 and 0.09 rad): measured error 1.3e-3 (0.08 deg); bound
    # 5e-3 (0.3 deg), a tenth of the deck target of 3 deg.
    assert np.max(np.abs(predicted - truth)) < 5e-3


def test_the_q_jet_of_a_point_matches_finite_differences():
    jet = np.array([[1.0, 0.2, 0.3], [0.1, -0.2, -0.12], [0.05, 0.0, 0.02],
                    [0.0, 0.01, 0.0], [0.0, 0.0, 0.003]])

    def q_at(t):
        r = sum(jet[k] * t ** k / math.factorial(k) for k in range(5))
        length = np.linalg.norm(r)
        return np.array([length, math.atan2(r[2], r[0]), -math.asin(r[1] / length)])

    q = q_jet_from_point_jet(jet)
    h = 1e-3
    assert np.allclose(q[0], q_at(0.0), atol=1e-15)
    # Central differences: error O(h^2) ~ 1e-7 on these O(1) derivatives.
    assert np.allclose(q[1], (q_at(h) - q_at(-h)) / (2 * h), atol=1e-6)
    assert np.allclose(q[2], (q_at(h) - 2 * q_at(0.0) + q_at(-h)) / h ** 2, atol=1e-5)


def test_the_surface_angle_of_a_static_slope_is_the_slope():
    alpha = math.radians(50.0)
    platform = StaticPlatform(rotation_wc=rot_y(alpha)).state(0.0)
    q = q_jet_from_point_jet(np.vstack(([1.0, 0.0, 0.08], np.zeros((4, 3)))))
    theta = surface_angle_jet(platform, q)
    # The link points downhill (x_C): the normal leans away from the anchor by the slope.
    assert theta[0] == pytest.approx(alpha, abs=1e-12)
    assert np.allclose(theta[1:], 0.0, atol=1e-9)


def _deck_manager(seconds: float = 10.0):
    """The deck scenario's manager with ``seconds`` of platform history at 250 Hz."""
    scenario = OperationScenario(surface='deck')
    deck = scenario.platform()
    manager = OperationManager(PARAMS, operation_config(scenario), 0.0, moving_deck=True)
    steps = int(round(seconds / 0.004))
    for k in range(steps):
        manager.predictor.add(k * 0.004, deck.state(k * 0.004))
    return manager, deck, (steps - 1) * 0.004


def test_the_deck_touchdown_tension_puts_the_thrust_on_the_predicted_deck_normal():
    manager, deck, now = _deck_manager()
    config = manager.config
    point = manager.touchdown_point_c(config.standing_height_m)
    q = q_jet_from_point_jet(np.vstack((point, np.zeros((4, 3)))))
    # The touchdown at the deck's next roll peak in P_L (where the tension is largest and
    # the angle stationary), as WAIT_WINDOW times it.
    leads = np.arange(0.5, 12.0, 0.01)
    angles = [surface_angle_jet(deck.state(now + lead), q)[0] for lead in leads]
    lead = float(leads[int(np.argmax(angles))])
    force = manager.touchdown_force(deck.state(now), lead)
    assert force > manager.f_min_n  # above the clamp: the test is not of the clamp
    future = deck.state(now + lead)
    flat = FlatOutputs(q=q, force=np.array([force, 0.0, 0.0]),
                       yaw=np.array([config.yaw_rad, 0.0, 0.0]))
    theta = yb_from_ya(manager.map_a, flat, future).thrust_angle[0]
    # The y^a hover at that tension, on the true deck of the predicted instant, has its thrust
    # on the deck normal. Error sources: the predictor's (0.08 deg, the test above) and the
    # deck's acceleration taken from now instead of then (heave 0.19 m/s^2 and the roll's
    # 0.06 m/s^2 at 1 m change the hover's balance by ~2 % of g, ~0.1 deg of angle at a
    # 2.6 N tension), 8.3 s ahead here. Measured 0.25 deg; bound 0.5 deg, a sixth of the
    # 3 deg target.
    assert math.degrees(abs(theta - surface_angle_jet(future, q)[0])) < 0.5
    assert manager.descent_output == 'a'


def test_the_deck_descent_is_timed_from_the_measured_height():
    manager, deck, now = _deck_manager(1.0)
    config = manager.config
    nominal = (config.clearance_m / config.descent_rate_m_s
               + 0.5 * config.descent_ramp_time_s)
    hold = config.standing_height_m + config.clearance_m

    def inputs_at(height_m: float, platform) -> OperationInputs:
        x, y = config.touchdown_xy_c_m
        point = np.array([x, y, height_m])
        q = np.array([np.linalg.norm(point), math.atan2(height_m, x),
                      -math.asin(y / np.linalg.norm(point))])
        assert point_c_from_q(q) == pytest.approx(point, abs=1e-12)
        estimate = TetherState(q=q, q_dot=np.zeros(3), rotation_wr=np.eye(3),
                               omega_r=np.zeros(3))
        return OperationInputs(t_s=now, estimate=estimate, platform=platform,
                               specific_force_flu=np.array([0.0, 0.0, G]), thrust_n=MASS * G,
                               winch_force_n=-2.0, encoder_q=q)

    platform = deck.state(now)
    # At the held pose: the nominal time; 6 cm above it (the steady offset the descent's
    # ramp keeps): 0.06 m / 0.12 m/s = 0.5 s later (exact: the constant-rate descent).
    assert manager.descent_lead_s(inputs_at(hold, platform)) == pytest.approx(nominal, abs=1e-9)
    assert manager.descent_lead_s(inputs_at(hold + 0.06, platform)) == pytest.approx(
        nominal + 0.06 / config.descent_rate_m_s, abs=1e-9)
    # A static slope keeps the nominal timing (the y^b blend of its thrust angle).
    slope = OperationManager(PARAMS, OperationConfig(), math.radians(30.0))
    static = StaticPlatform(rotation_wc=rot_y(math.radians(30.0))).state(0.0)
    assert slope.descent_lead_s(inputs_at(hold + 0.06, static)) == pytest.approx(nominal)
    assert slope.descent_output == 'b'


def test_the_lift_off_measures_the_thrust_gain_on_the_heaving_deck():
    # The campaign's seed 5 without its wind: 4.5 % lighter, 1.2 % less thrust than the
    # model. The deck heaves 0.3 m at 0.8 rad/s (+-0.19 m/s^2, 2 % of g): the model's hover
    # thrust is taken at the lift-off instant; taken at the thrust ramp's start, as before,
    # it gave a gain 5.1 % off on this deck (measured).
    scenario = replace(landing_campaign.draw_scenario(5, 'deck', 0.0, robust_dfl=False),
                       wind_n=(0.0, 0.0, 0.0), gust_std_n=0.0)
    metrics = run_operation(scenario, max_time_s=30.0).metrics
    true = (1.0 + scenario.mass_error) / (1.0 + scenario.thrust_error)
    # Error sources left: the lift-off's acceleration correction from one accelerometer
    # sample (the IMU's noise, ~0.07 m/s^2, 0.5 % of g) and the tension's share. Measured
    # -0.13 %; bound 1 %, a fifth of the error before.
    assert abs(metrics.thrust_gain / true - 1.0) < 0.01, metrics.thrust_gain


def test_operation_config_rejects_bad_values():
    with pytest.raises(ValueError, match='operation.descent_rate'):
        OperationConfig(descent_rate_m_s=0.0)
    with pytest.raises(ValueError, match='operation.durations'):
        OperationConfig(durations_s=(4.0, 3.0))


# --- whole operations, noise on, observers in the loop -----------------------------------------


@functools.lru_cache(maxsize=None)
def _operation(surface: str, slope_deg: float = 0.0, mass_error: float = 0.0,
               thrust_error: float = 0.0):
    return run_operation(OperationScenario(surface=surface, slope_deg=slope_deg,
                                           mass_error=mass_error, thrust_error=thrust_error,
                                           noise=True, seed=3))


def _assert_slope_targets(metrics):
    assert metrics.success, metrics.failure
    # Issue targets on slopes of 10-50 deg.
    assert metrics.touchdown_normal_speed_m_s <= 0.3
    assert metrics.touchdown_tilt_deg <= 2.0
    assert metrics.slide_m <= 0.02
    assert metrics.min_link_force_n >= PARAMS.link.force_min_n
    assert not metrics.tipped_over


def test_take_off_and_landing_on_the_50_degree_slope_meet_the_targets(tmp_path):
    result = _operation('slope', 50.0)
    metrics = result.metrics
    # Measured (seed 3): touchdown 0.120 m/s (the descent rate), tilt 0.01 deg, slide
    # 0.3 cm, link force >= 4.0 N, take-off slide < 0.01 mm.
    _assert_slope_targets(metrics)
    assert metrics.take_off_slide_m <= 0.02
    phases = [name for _, name in result.phases]
    assert phases == ['tension_up', 'thrust_ramp', 'climb', 'flight', 'approach',
                      'wait_window', 'descent', 'ramp_down', 'landed']
    plot_operation(result, str(tmp_path / 'slope.png'))
    assert (tmp_path / 'slope.png').stat().st_size > 10_000


def test_touchdown_on_the_50_degree_slope_with_mass_and_thrust_model_errors():
    # 5 % heavier, 5 % less thrust than the controller believes: the lift-off measures the
    # thrust gain (1.105) and the constant-rate descent with the encoders' contact detection
    # touches down at the descent rate. Measured: 0.130 m/s, tilt 0.03 deg, slide 0.5 cm.
    metrics = _operation('slope', 50.0, 0.05, -0.05).metrics
    _assert_slope_targets(metrics)


def test_take_off_and_landing_on_the_rolling_deck_meet_the_targets():
    metrics = _operation('deck').metrics
    assert metrics.success, metrics.failure
    # Roll +-10 deg, pitch +-5 deg, heave +-0.3 m. Measured (seed 3): touchdown 0.12 m/s,
    # tilt to the deck 1.0 deg (the roll met by theta_A, the pitch by the timing), slide
    # 3.3 cm (the first foot strikes the rolling deck before the others).
    assert metrics.touchdown_normal_speed_m_s <= 0.3
    assert metrics.touchdown_tilt_deg <= 3.0
    assert metrics.slide_m <= 0.05
    assert not metrics.tipped_over


def test_take_off_and_landing_on_flat_ground_at_the_reduced_tension():
    # Flat ground: the last phase at flat_tension (0.4 N, below link.force_min = 1 N), so
    # the thrust needs only asin(0.4 / (m g)) = 1.6 deg of tilt. Measured (seed 3): touchdown
    # 0.11 m/s, tilt 0.56 deg, slide 0.4 cm, link force >= 0.25 N, take-off slide 9 mm.
    result = _operation('slope', 0.0)
    metrics = result.metrics
    assert metrics.success, metrics.failure
    assert metrics.touchdown_normal_speed_m_s <= 0.3
    # The slopes' targets hold for the tilt and the slides ...
    assert metrics.touchdown_tilt_deg <= 2.0
    assert metrics.slide_m <= 0.02
    assert metrics.take_off_slide_m <= 0.02
    # ... and the cable stays taut (> 0.1 N, a quarter of flat_tension: the noise of the
    # tension regulation), though below link.force_min near the surface (the trade-off).
    assert metrics.min_link_force_n > 0.1
    # The hold above the touchdown point ends on the settled state, after the tension ramp.
    phases = dict((name, t) for t, name in result.phases)
    assert phases['descent'] - phases['wait_window'] >= OperationConfig().flat_tension_time_s


def test_the_free_flying_vehicle_cannot_land_on_the_50_degree_slope():
    # Hovering level, it touches down at the slope's angle and slides away (the comparison
    # the theory claims; measured: 49.8 deg, slides 10 m and tips over).
    metrics = run_free_flying_landing(OperationScenario(surface='slope', slope_deg=50.0,
                                                        seed=3)).metrics
    assert not metrics.success
    assert metrics.touchdown_tilt_deg > 45.0
    assert metrics.slide_m > 1.0 or metrics.tipped_over


def test_a_short_seeded_campaign_reports_both_vehicles(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        # On the 50 deg slope: the runs of the deck wait for its motion's history and
        # windows (~1 min each); the deck's campaign is the script's (docs/operation.md).
        landing_campaign.main(['--runs', '2', '--workers', '2', '--target', '0',
                               '--surface', 'slope', '--out', str(tmp_path)])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert 'tethered, y^b' in out and 'free-flying, SE(3)' in out
    assert '| tethered, y^b | 2 |' in out, out
    assert (tmp_path / 'campaign.png').stat().st_size > 10_000
    # The same seed draws the same scenario (reproducible campaigns).
    assert landing_campaign.draw_scenario(5, 'deck', 0.0) == \
        landing_campaign.draw_scenario(5, 'deck', 0.0)
