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

import numpy as np
import pytest

from tethered_uav_ros.control.operation import (ContactForceEstimator, DeckMotionPredictor,
                                                OperationConfig, q_jet_from_point_jet,
                                                surface_angle_jet, surface_normal_derivatives)
from tethered_uav_ros.core.frames import E3, rot_y
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.sim.platform_motion import ShipPlatform, StaticPlatform
from tethered_uav_ros.tools import landing_campaign
from tethered_uav_ros.tools.operation import (OperationScenario, plot_operation,
                                              run_free_flying_landing, run_operation)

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
