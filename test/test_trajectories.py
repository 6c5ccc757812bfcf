"""Tests of tethered_uav_ros.core.trajectories: jets up to the 4th derivative.

Layers: closed forms (sinusoid, smoothstep, its peak rate), an independent formulation
(numpy.polynomial derivatives of the known polynomial; the 2-waypoint spline against the
rest-to-rest polynomial), high-order finite differences between consecutive derivative rows,
C^4 continuity at every break point, validation errors, and evaluate_many == evaluate.
"""

import math

import numpy as np
import pytest
from numpy.polynomial import Polynomial
from numpy.polynomial import polynomial as npoly
from scipy.interpolate import make_interp_spline

from tethered_uav_ros.core.trajectories import (
    MAX_ORDER, Constant, FigureEightOnSphere, Rebased, RestToRest, SetpointSchedule, Sinusoid,
    Stacked, Stopped, Trajectory, Transition, WaypointSpline, select, smoothstep_c4)

SMOOTHSTEP_COEFFS = np.array([0, 0, 0, 0, 0, 126, -420, 540, -315, 70], dtype=float)


def _cases():
    """Representative trajectories with their break points (where the jet is only C^4)."""
    rest = RestToRest(("link_length", "elevation"), 1.5, 4.0, [2.0, 0.3], [3.5, 1.1])
    sine = Sinusoid(("link_force", "yaw"), offset=[10.0, 0.2], amplitude=[2.0, -0.4],
                    frequency_hz=[0.7, 0.25], phase_rad=[0.3, -1.2])
    ramped = Sinusoid(("thrust_angle",), offset=0.5, amplitude=0.3, frequency_hz=0.4,
                      phase_rad=0.9, ramp_time=2.0, t0=1.0)
    eight = FigureEightOnSphere(0.7, 0.25, 0.6, period=8.0, ramp_time=3.0, t0=0.5)
    spline = WaypointSpline(("link_length", "azimuth"), [0.0, 1.0, 2.5, 3.0, 5.0],
                            [[2.0, 0.0], [2.5, 0.2], [2.2, -0.3], [3.0, -0.1], [2.8, 0.0]])
    schedule = SetpointSchedule(("link_length", "elevation"), [2.0, 0.5],
                                [(1.0, [3.0, 0.8], 3.0), (2.5, [2.5, np.nan], 2.0),
                                 (3.0, [np.nan, 0.2], 1.5), (6.0, [2.0, 0.4], 1.0)])
    stacked = Stacked(Constant(("yaw",), [0.1]), select(rest, ["link_length"]), eight)
    rebased = Rebased(sine, offset=[1.5, -0.4], t0=1.0, duration=2.0)
    return {
        "rebased": (rebased, [1.0, 3.0]),
        "rest_to_rest": (rest, [1.5, 4.0]),
        "sinusoid": (sine, []),
        "sinusoid_ramped": (ramped, [1.0, 3.0]),
        "figure_eight": (eight, [0.5, 3.5]),
        "waypoint_spline": (spline, [0.0, 1.0, 2.5, 3.0, 5.0]),
        "setpoint_schedule": (schedule, [1.0, 2.5, 3.0, 4.0, 4.5, 4.5, 6.0, 7.0]),
        "stacked": (stacked, [0.5, 1.5, 3.5, 4.0]),
        "selected": (select(stacked, ["azimuth", "yaw", "link_length"]), [0.5, 1.5, 3.5, 4.0]),
    }


CASES = _cases()


def _window(trajectory, breaks):
    """A finite time window covering the interesting part of a trajectory."""
    points = list(breaks) + [t for t in (trajectory.t_start, trajectory.t_end)
                             if math.isfinite(t)]
    return (min(points) - 1.0, max(points) + 1.0) if points else (-3.0, 9.0)


def _row_scales(trajectory, breaks):
    """max |row k| over a dense grid, per row and channel (floored at 1 for tolerances)."""
    lo, hi = _window(trajectory, breaks)
    jets = trajectory.evaluate_many(np.linspace(lo, hi, 4001))
    return np.maximum(np.max(np.abs(jets), axis=0), 1.0)


def _assert_within(error, bound, message=""):
    """Elementwise ``|error| <= bound`` with broadcasting, reporting the worst ratio."""
    ratio = np.abs(error) / bound
    assert np.all(ratio <= 1.0), f"{message} worst |error|/bound = {ratio.max():.3g}"


def _max_jump(trajectory, t, eps):
    """|jet(t + eps) - jet(t - eps)|, shape (5, n)."""
    return np.abs(trajectory.evaluate(t + eps) - trajectory.evaluate(t - eps))


@pytest.mark.parametrize("name", sorted(CASES))
def test_all_cases_implement_the_protocol(name):
    trajectory, _ = CASES[name]
    assert isinstance(trajectory, Trajectory)
    assert trajectory.evaluate(0.3).shape == (MAX_ORDER + 1, len(trajectory.names))


def test_smoothstep_closed_forms_match_numpy_polynomial_derivatives():
    # Factored closed forms vs polyder of the monomial coefficients: two independent
    # formulations of the same polynomial. Values of s^(k) stay below ~1e3 on [0, 1], so 1e-10
    # absolute leaves room for the cancellation of the monomial form while catching any
    # wrong coefficient (which would be O(1)).
    tau = np.linspace(0.0, 1.0, 1001)
    profile = smoothstep_c4(tau)
    for k in range(MAX_ORDER + 1):
        reference = npoly.polyval(tau, npoly.polyder(SMOOTHSTEP_COEFFS, k))
        np.testing.assert_allclose(profile[k], reference, rtol=0.0, atol=1e-10)
    # The defining conditions: s(0) = 0, s(1) = 1, s^(1..4) = 0 at both ends, bit-exactly.
    np.testing.assert_array_equal(smoothstep_c4([0.0, 1.0])[:, 0], [0, 0, 0, 0, 0])
    np.testing.assert_array_equal(smoothstep_c4([0.0, 1.0])[:, 1], [1, 0, 0, 0, 0])


def test_smoothstep_peak_rate_is_315_over_128_at_the_midpoint():
    # Independent derivation: the only root of s'' in the open interval is tau = 1/2, and
    # s'(1/2) = 630 (1/4)^4 = 315/128 = 2.4609375 (exact in binary floating point).
    second = Polynomial(npoly.polyder(SMOOTHSTEP_COEFFS, 2))
    # s'' also has triple roots at 0 and 1, which the companion-matrix solver perturbs by
    # ~eps^(1/3) ~ 1e-5 (possibly off the real axis); keep the roots well inside.
    roots = second.roots()
    interior = [r.real for r in roots if abs(r.imag) < 1e-3 and 1e-3 < r.real < 1 - 1e-3]
    np.testing.assert_allclose(interior, [0.5], atol=1e-6)
    first = Polynomial(npoly.polyder(SMOOTHSTEP_COEFFS, 1))
    assert first(0.5) == pytest.approx(315.0 / 128.0, rel=1e-15)
    assert smoothstep_c4([0.5])[1, 0] == 315.0 / 128.0


def test_rest_to_rest_matches_numpy_polynomial_in_physical_time():
    t0, t1 = 1.5, 4.0
    start, goal = np.array([2.0, 0.3]), np.array([3.5, -1.1])
    trajectory = RestToRest(("link_length", "elevation"), t0, t1, start, goal)
    tau_of_t = Polynomial([-t0 / (t1 - t0), 1.0 / (t1 - t0)])
    smooth = Polynomial(SMOOTHSTEP_COEFFS)(tau_of_t)
    ts = np.random.default_rng(1).uniform(t0, t1, 200)
    jets = trajectory.evaluate_many(ts)
    for c in range(2):
        poly = start[c] + (goal[c] - start[c]) * smooth
        for k in range(MAX_ORDER + 1):
            # The physical-time monomial form cancels terms up to ~1e4; 1e-8 absolute is still
            # far below any error of scaling (a missing 1/T^k factor is > 1e-1 here).
            np.testing.assert_allclose(jets[:, k, c], poly.deriv(k)(ts), rtol=0.0, atol=1e-8)


def test_rest_to_rest_boundaries_hold_and_monotone():
    trajectory = RestToRest(("link_length",), 2.0, 5.0, [1.0], [4.0])
    np.testing.assert_array_equal(trajectory.evaluate(2.0)[:, 0], [1.0, 0, 0, 0, 0])
    np.testing.assert_array_equal(trajectory.evaluate(5.0)[:, 0], [4.0, 0, 0, 0, 0])
    np.testing.assert_array_equal(trajectory.evaluate(-7.0)[:, 0], [1.0, 0, 0, 0, 0])
    np.testing.assert_array_equal(trajectory.evaluate(50.0)[:, 0], [4.0, 0, 0, 0, 0])
    ts = np.linspace(1.0, 6.0, 5001)
    jets = trajectory.evaluate_many(ts)
    assert np.all(np.diff(jets[:, 0, 0]) >= 0.0)
    assert np.all(jets[:, 1, 0] >= 0.0)
    inside = (ts > 2.0) & (ts < 5.0)
    assert np.all(np.diff(jets[inside, 0, 0]) > 0.0)
    # Decreasing direction: monotone the other way.
    down = RestToRest(("link_length",), 2.0, 5.0, [4.0], [1.0]).evaluate_many(ts)
    assert np.all(np.diff(down[:, 0, 0]) <= 0.0)


def test_rest_to_rest_peak_velocity_closed_form():
    t0, t1, start, goal = 0.5, 3.7, -0.4, 1.3
    trajectory = RestToRest(("elevation",), t0, t1, [start], [goal])
    expected = 315.0 / 128.0 * (goal - start) / (t1 - t0)
    midpoint = trajectory.evaluate(0.5 * (t0 + t1))
    # Only rounding of (t - t0)/T separates these: 1e-12 relative.
    assert midpoint[1, 0] == pytest.approx(expected, rel=1e-12)
    assert abs(midpoint[2, 0]) < 1e-12
    velocity = trajectory.evaluate_many(np.linspace(t0, t1, 100001))[:, 1, 0]
    assert velocity.max() == pytest.approx(expected, rel=1e-9)
    assert velocity.max() <= expected * (1.0 + 1e-12)


def test_sinusoid_matches_closed_form_derivatives():
    offset, amplitude, frequency, phase = 10.0, 2.0, 0.7, 0.3
    trajectory = Sinusoid(("link_force",), offset, amplitude, frequency, phase)
    ts = np.random.default_rng(2).uniform(-20.0, 20.0, 300)
    w = 2.0 * np.pi * frequency
    arg = w * ts + phase
    expected = np.stack([offset + amplitude * np.sin(arg), amplitude * w * np.cos(arg),
                         -amplitude * w ** 2 * np.sin(arg), -amplitude * w ** 3 * np.cos(arg),
                         amplitude * w ** 4 * np.sin(arg)], axis=1)
    jets = trajectory.evaluate_many(ts)[:, :, 0]
    for k in range(MAX_ORDER + 1):
        # Arguments up to ~90 rad are rounded to ~1e-14; 1e-11 of the row's amplitude
        # A w^k (plus the offset for k = 0) covers that and nothing else.
        scale = amplitude * w ** k + (offset if k == 0 else 0.0)
        np.testing.assert_allclose(jets[:, k], expected[:, k], rtol=0.0, atol=1e-11 * scale)


def test_sinusoid_ramp_starts_at_rest_and_becomes_the_plain_sinusoid():
    plain = Sinusoid(("thrust_angle",), 0.5, 0.3, 0.4, 0.9, t0=1.0)
    ramped = Sinusoid(("thrust_angle",), 0.5, 0.3, 0.4, 0.9, ramp_time=2.0, t0=1.0)
    np.testing.assert_array_equal(ramped.evaluate(1.0)[:, 0], [0.5, 0, 0, 0, 0])
    np.testing.assert_array_equal(ramped.evaluate(-4.0)[:, 0], [0.5, 0, 0, 0, 0])
    ts = np.linspace(3.0, 12.0, 500)
    np.testing.assert_allclose(ramped.evaluate_many(ts), plain.evaluate_many(ts),
                               rtol=0.0, atol=1e-14)
    # Inside the ramp the amplitude is really reduced (the envelope is not a no-op).
    assert abs(ramped.evaluate(1.5)[0, 0] - 0.5) < abs(plain.evaluate(1.5)[0, 0] - 0.5)


def test_figure_eight_closed_form_and_period():
    phi0, a_phi, a_delta, period = 0.7, 0.25, 0.6, 8.0
    eight = FigureEightOnSphere(phi0, a_phi, a_delta, period)
    assert eight.names == ("elevation", "azimuth")
    w = 2.0 * np.pi / period
    ts = np.random.default_rng(3).uniform(0.0, 30.0, 100)
    jets = eight.evaluate_many(ts)
    # Closed forms of the first two rows; tolerance as for the sinusoid.
    np.testing.assert_allclose(jets[:, 0, 0], phi0 + a_phi * np.sin(2 * w * ts), atol=1e-12)
    np.testing.assert_allclose(jets[:, 0, 1], a_delta * np.sin(w * ts), atol=1e-12)
    np.testing.assert_allclose(jets[:, 1, 0], 2 * w * a_phi * np.cos(2 * w * ts), atol=1e-12)
    np.testing.assert_allclose(jets[:, 4, 1], a_delta * w ** 4 * np.sin(w * ts), atol=1e-12)
    np.testing.assert_allclose(eight.evaluate_many(ts + period), jets, atol=1e-11)
    # The self-crossing of the eight at half periods.
    np.testing.assert_allclose(eight.evaluate(period / 2)[0], [phi0, 0.0], atol=1e-12)


def _fd_derivative(trajectory, ts, h):
    """4th-order central difference of rows 0..3, an estimate of rows 1..4."""
    stencil = [(-2, 1.0), (-1, -8.0), (1, 8.0), (2, -1.0)]
    total = sum(weight * trajectory.evaluate_many(ts + shift * h) for shift, weight in stencil)
    return total[:, :-1, :] / (12.0 * h)


@pytest.mark.parametrize("name", sorted(CASES))
def test_each_derivative_matches_finite_difference_of_the_previous(name):
    trajectory, breaks = CASES[name]
    lo, hi = _window(trajectory, breaks)
    h = 1e-3
    ts = np.random.default_rng(4).uniform(lo, hi, 400)
    if breaks:
        # The stencil must not straddle a point where the 5th derivative jumps: there the
        # difference formula degrades to first order.
        distance = np.min(np.abs(ts[:, None] - np.array(breaks)[None, :]), axis=1)
        ts = ts[distance > 3 * h]
    estimate = _fd_derivative(trajectory, ts, h)
    exact = trajectory.evaluate_many(ts)[:, 1:, :]
    scales = _row_scales(trajectory, breaks)[1:, :]
    # Truncation error ~ h^4 |f^(5)| / 30 and rounding ~ eps |f| / h are both ~1e-10 of the
    # row scale for these smooth cases; 1e-6 relative catches a wrong factor or sign (O(1)).
    _assert_within(estimate - exact, 1e-6 * scales)


@pytest.mark.parametrize("name", sorted(CASES))
def test_jet_is_continuous_at_every_break_point(name):
    trajectory, breaks = CASES[name]
    scales = _row_scales(trajectory, breaks)
    eps = 1e-7
    for t in breaks:
        # A C^4 jet changes by ~2 eps |row k+1| across the point, i.e. < 1e-5 of the scale
        # (rows differ by at most a factor ~50 here); a jump of a derivative is O(scale).
        _assert_within(_max_jump(trajectory, t, eps), 1e-4 * scales, f"jump at t={t}:")


def test_continuity_check_detects_a_degree7_spline_ending_with_a_4th_derivative_jump():
    # The brief's alternative (k = 7, zero 1st..3rd derivatives at the ends) has a nonzero
    # 4th derivative at the ends, so holding the end value outside makes the 4th derivative
    # jump there. This checks that the test above can fail, and why degree 9 is used.
    times = np.array([0.0, 1.0, 2.5, 3.0, 5.0])
    values = np.array([2.0, 2.5, 2.2, 3.0, 2.8])
    rest3 = [(k, 0.0) for k in (1, 2, 3)]
    k7 = make_interp_spline(times, values, k=7, bc_type=(rest3, rest3))
    fourth_at_end = abs(float(k7(5.0, nu=4)))
    degree9 = WaypointSpline(("link_length",), times, values)
    scale = _row_scales(degree9, list(times))[4, 0]
    assert fourth_at_end > 1e-2 * scale
    assert abs(degree9.evaluate(5.0 - 1e-9)[4, 0]) < 1e-4 * scale


def test_waypoint_spline_interpolates_and_rests_at_the_ends():
    times = np.array([0.0, 1.0, 2.5, 3.0, 5.0])
    values = np.array([[2.0, 0.0], [2.5, 0.2], [2.2, -0.3], [3.0, -0.1], [2.8, 0.0]])
    spline = WaypointSpline(("link_length", "azimuth"), times, values)
    jets = spline.evaluate_many(times)
    # Interpolation conditions solved by a banded LU: 1e-9 of values of order 1.
    np.testing.assert_allclose(jets[:, 0, :], values, rtol=0.0, atol=1e-9)
    scales = _row_scales(spline, list(times))
    for t in (times[0], times[-1]):
        # The end conditions are imposed up to the same rounding, relative to the row scale.
        _assert_within(spline.evaluate(t)[1:], 1e-9 * scales[1:], f"end t={t}:")
    np.testing.assert_array_equal(spline.evaluate(-1.0), np.vstack([values[0], np.zeros((4, 2))]))
    np.testing.assert_array_equal(spline.evaluate(9.0), np.vstack([values[-1], np.zeros((4, 2))]))
    # The spline really moves through the interior waypoints (non-zero velocity there).
    assert np.all(np.abs(spline.evaluate_many(times[1:-1])[:, 1, 0]) > 1e-3)


def test_two_waypoint_spline_is_the_rest_to_rest_polynomial():
    spline = WaypointSpline(("link_length", "yaw"), [1.0, 3.0], [[0.0, 1.0], [2.0, -1.0]])
    rest = RestToRest(("link_length", "yaw"), 1.0, 3.0, [0.0, 1.0], [2.0, -1.0])
    ts = np.linspace(0.0, 4.0, 401)
    # Same unique degree-9 polynomial from two solvers; 1e-9 absolute with rows up to ~1e2.
    np.testing.assert_allclose(spline.evaluate_many(ts), rest.evaluate_many(ts),
                               rtol=0.0, atol=1e-9)


def test_schedule_first_transition_from_rest_is_rest_to_rest():
    schedule = SetpointSchedule(("link_length", "elevation"), [2.0, 0.5],
                                [Transition(1.0, [3.0, 0.8], 3.0)])
    rest = RestToRest(("link_length", "elevation"), 1.0, 4.0, [2.0, 0.5], [3.0, 0.8])
    ts = np.linspace(0.0, 5.0, 501)
    # The Hermite solve reproduces the smoothstep coefficients to ~1e-13; rows are < 10.
    np.testing.assert_allclose(schedule.evaluate_many(ts), rest.evaluate_many(ts),
                               rtol=0.0, atol=1e-10)
    assert (schedule.t_start, schedule.t_end) == (1.0, 4.0)


def test_schedule_interruption_starts_from_the_reached_jet_and_arrives_at_rest():
    before = SetpointSchedule(("link_length",), [2.0], [(1.0, [3.0], 3.0)])
    after = before.append(2.0, [1.0], 1.5)
    # Until the interruption the plan is unchanged, bit-exactly.
    ts = np.linspace(0.0, 2.0, 201)
    np.testing.assert_array_equal(after.evaluate_many(ts), before.evaluate_many(ts))
    # At the interruption the new segment starts from the full jet reached (1e-10: the
    # solve for the segment coefficients, rows below ~10).
    np.testing.assert_allclose(after.evaluate(2.0), before.evaluate(2.0), rtol=0.0, atol=1e-10)
    np.testing.assert_array_equal(after.evaluate(3.5)[:, 0], [1.0, 0, 0, 0, 0])
    np.testing.assert_array_equal(after.evaluate(10.0)[:, 0], [1.0, 0, 0, 0, 0])
    assert after.t_end == 4.0


def test_schedule_nan_keeps_the_other_channel_plan():
    names = ("link_length", "elevation")
    single = SetpointSchedule(names, [2.0, 0.5], [(1.0, [3.0, 0.8], 3.0)])
    both = single.append(2.0, {"elevation": 0.2}, 1.0)
    ts = np.linspace(0.0, 6.0, 601)
    np.testing.assert_array_equal(both.evaluate_many(ts)[:, :, 0],
                                  single.evaluate_many(ts)[:, :, 0])
    assert both.evaluate(3.0)[0, 1] == 0.2
    with pytest.raises(KeyError, match="'winch'"):
        single.append(2.0, {"winch": 1.0}, 1.0)


def test_schedule_random_setpoints_stay_c4():
    rng = np.random.default_rng(5)
    names = ("link_length", "elevation", "link_force")
    schedule = SetpointSchedule(names, [2.0, 0.5, 8.0])
    breaks = []
    t = 0.0
    for _ in range(12):
        t += rng.uniform(0.2, 2.0)
        duration = rng.uniform(0.5, 3.0)
        setpoint = rng.uniform([1.0, 0.0, 5.0], [4.0, 1.2, 15.0])
        setpoint[rng.random(3) < 0.3] = np.nan
        if np.all(np.isnan(setpoint)):
            setpoint[0] = 2.5
        schedule = schedule.append(t, setpoint, duration)
        breaks += [t, t + duration]
    scales = _row_scales(schedule, breaks)
    for b in breaks:
        # Same argument as test_jet_is_continuous_at_every_break_point.
        _assert_within(_max_jump(schedule, b, 1e-7), 1e-4 * scales, f"jump at t={b}:")
    final = schedule.evaluate(t + 10.0)
    assert np.all(final[1:] == 0.0)


def test_rebased_starts_at_the_offset_and_fades_into_its_source():
    source = CASES["sinusoid"][0]
    offset = np.array([1.5, -0.4])
    rebased = Rebased(source, offset=offset, t0=1.0, duration=2.0)
    start, plain = rebased.evaluate(1.0), source.evaluate(1.0)
    np.testing.assert_allclose(start[0], plain[0] + offset, atol=1e-12)
    # The fading term has zero 1st..4th derivatives at both ends: the source's jet.
    np.testing.assert_allclose(start[1:], plain[1:], atol=1e-12)
    np.testing.assert_array_equal(rebased.evaluate_many([3.0, 4.0, 10.0]),
                                  source.evaluate_many([3.0, 4.0, 10.0]))
    np.testing.assert_allclose(rebased.evaluate(0.0)[0], source.evaluate(0.0)[0] + offset,
                               atol=1e-12)
    # Half way the smoothstep is 1/2.
    np.testing.assert_allclose(rebased.evaluate(2.0)[0], source.evaluate(2.0)[0] + offset / 2,
                               atol=1e-12)
    assert rebased.names == source.names
    with pytest.raises(ValueError, match="duration"):
        Rebased(source, offset=offset, t0=1.0, duration=0.0)
    with pytest.raises(ValueError, match="offset"):
        Rebased(source, offset=[1.0], t0=1.0, duration=1.0)


def test_rebased_with_derivatives_starts_at_the_state_and_ends_c4_on_its_source():
    """The replan's form: from a measured jet at t0 back onto the source."""
    source = CASES["sinusoid"][0]
    offset = np.array([1.5, -0.4])
    derivatives = np.array([[-0.8, 0.3], [2.0, -1.0], [-5.0, 4.0]])
    rebased = Rebased(source, offset=offset, t0=1.0, duration=2.0, derivatives=derivatives)
    start, plain = rebased.evaluate(1.0), source.evaluate(1.0)
    np.testing.assert_allclose(start[0], plain[0] + offset, atol=1e-12)
    np.testing.assert_allclose(start[1:4], plain[1:4] + derivatives, atol=1e-9)
    # The 4th derivative, not given, is the source's.
    np.testing.assert_allclose(start[4], plain[4], atol=1e-9)
    np.testing.assert_array_equal(rebased.evaluate_many([3.0, 4.0, 10.0]),
                                  source.evaluate_many([3.0, 4.0, 10.0]))
    # An independent formulation: the Hermite fade as numpy.polynomial's degree-9 solution
    # of its 10 conditions, per channel, against the jets.
    taus = np.linspace(0.0, 1.0, 9)
    for j in range(2):
        conditions = np.zeros((10, 10))
        targets = np.zeros(10)
        for k in range(5):
            conditions[k] = [math.perm(i, k) * 0.0 ** (i - k) if i >= k else 0.0
                             for i in range(10)]
            conditions[5 + k] = [math.perm(i, k) if i >= k else 0.0 for i in range(10)]
            targets[k] = ([0.0] + list(derivatives[:, j]) + [0.0])[k] * 2.0 ** k
        fade = Polynomial(np.linalg.solve(conditions, targets))
        for k in range(MAX_ORDER + 1):
            expected = (source.evaluate_many(1.0 + 2.0 * taus, k)[:, k, j]
                        + fade.deriv(k)(taus) / 2.0 ** k)
            expected += (offset[j] * (k == 0) - offset[j]
                         * npoly.polyval(taus, npoly.polyder(SMOOTHSTEP_COEFFS, k)) / 2.0 ** k)
            np.testing.assert_allclose(rebased.evaluate_many(1.0 + 2.0 * taus, k)[:, k, j],
                                       expected, atol=1e-8)
    # C^4 at the end of the fade: 1e-7 s before it the fading terms are gone to every order
    # (the 4th derivative vanishes linearly; 1e-4 bounds it).
    before = 3.0 - 1e-7
    _assert_within(rebased.evaluate(before) - source.evaluate(before), 1e-4, "at the end:")
    # A shorter derivative window: the same start, the derivative offsets gone after it.
    short = Rebased(source, offset, 1.0, 2.0, derivatives, derivative_duration=0.5)
    np.testing.assert_allclose(short.evaluate(1.0), start, atol=1e-9)
    np.testing.assert_allclose(short.evaluate_many([1.6, 2.5]),
                               Rebased(source, offset, 1.0, 2.0).evaluate_many([1.6, 2.5]),
                               atol=1e-12)
    with pytest.raises(ValueError, match="derivative_duration"):
        Rebased(source, offset, 1.0, 2.0, derivatives, derivative_duration=3.0)
    assert Rebased(source, offset, 1.0, 2.0).derivatives.shape == (0, 2)
    with pytest.raises(ValueError, match="derivatives"):
        Rebased(source, offset=offset, t0=1.0, duration=1.0, derivatives=[1.0])
    with pytest.raises(ValueError, match="derivatives"):
        Rebased(source, offset=offset, t0=1.0, duration=1.0, derivatives=np.ones((5, 2)))


def test_stacked_and_select():
    rest = RestToRest(("link_length",), 0.0, 2.0, [1.0], [2.0])
    eight = FigureEightOnSphere(0.7, 0.2, 0.4, 6.0)
    stacked = Stacked(rest, eight)
    assert stacked.names == ("link_length", "elevation", "azimuth")
    assert (stacked.t_start, stacked.t_end) == (0.0, math.inf)
    ts = np.linspace(-1.0, 5.0, 61)
    jets = stacked.evaluate_many(ts, order=2)
    np.testing.assert_array_equal(jets[:, :, :1], rest.evaluate_many(ts, order=2))
    np.testing.assert_array_equal(jets[:, :, 1:], eight.evaluate_many(ts, order=2))
    chosen = select(stacked, ["azimuth", "link_length"])
    assert chosen.names == ("azimuth", "link_length")
    np.testing.assert_array_equal(chosen.evaluate_many(ts),
                                  stacked.evaluate_many(ts)[:, :, [2, 0]])
    with pytest.raises(KeyError, match="'yaw'"):
        select(stacked, ["elevation", "yaw"])
    with pytest.raises(ValueError, match="unique"):
        select(stacked, ["elevation", "elevation"])
    with pytest.raises(ValueError, match="unique"):
        Stacked(rest, RestToRest(("link_length",), 0.0, 1.0, [0.0], [1.0]))
    with pytest.raises(ValueError, match="at least one"):
        Stacked()
    with pytest.raises(ValueError, match="Trajectory"):
        Stacked(rest, np.zeros(3))


@pytest.mark.parametrize("name", sorted(CASES))
def test_evaluate_many_agrees_with_evaluate(name):
    trajectory, breaks = CASES[name]
    lo, hi = _window(trajectory, breaks)
    ts = np.random.default_rng(6).uniform(lo, hi, 40)
    many = trajectory.evaluate_many(ts)
    assert many.shape == (40, MAX_ORDER + 1, len(trajectory.names))
    scales = _row_scales(trajectory, breaks)
    for i, t in enumerate(ts):
        # Vectorised ufunc loops may round differently from the length-1 call by an ulp.
        _assert_within(many[i] - trajectory.evaluate(t), 1e-13 * scales, f"t={t}:")
    low_order = trajectory.evaluate_many(ts, order=2)
    _assert_within(low_order - many[:, :3, :], 1e-13 * scales[:3], "order=2:")
    assert trajectory.evaluate_many([]).shape == (0, MAX_ORDER + 1, len(trajectory.names))


def _spline(times=(0.0, 1.0, 2.0), values=((0.0,), (1.0,), (0.5,))):
    return WaypointSpline(("link_length",), times, values)


@pytest.mark.parametrize("build, match", [
    (lambda: Constant("yaw", [0.0]), "names='yaw'"),
    (lambda: Constant((), []), "at least one"),
    (lambda: Constant(("yaw", "yaw"), [0.0, 1.0]), "unique"),
    (lambda: Constant(("yaw", ""), [0.0, 1.0]), "non-empty"),
    (lambda: Constant(("yaw",), [0.0, 1.0]), r"values=\[0.0, 1.0\]: must have shape \(1,\)"),
    (lambda: Constant(("yaw",), [np.nan]), "values=.*finite"),
    (lambda: RestToRest(("yaw",), 2.0, 2.0, [0.0], [1.0]), "t1=2.0: must be greater"),
    (lambda: RestToRest(("yaw",), np.inf, 3.0, [0.0], [1.0]), "t0=inf: must be finite"),
    (lambda: RestToRest(("yaw",), 0.0, 1.0, [0.0], [np.inf]), "goal="),
    (lambda: Sinusoid(("yaw",), 0.0, 1.0, -1.0, 0.0), "frequency_hz=.*>= 0"),
    (lambda: Sinusoid(("yaw",), 0.0, 1.0, 1.0, 0.0, ramp_time=-1.0), "ramp_time=-1.0"),
    (lambda: Sinusoid(("yaw",), 0.0, [1.0, 2.0], 1.0, 0.0), "amplitude="),
    (lambda: FigureEightOnSphere(0.5, 0.1, 1.6, 5.0), "azimuth_amplitude=1.6"),
    (lambda: FigureEightOnSphere(0.5, -0.1, 0.3, 5.0), "elevation_amplitude=-0.1"),
    (lambda: FigureEightOnSphere(0.5, 0.1, 0.3, 0.0), "period=0.0"),
    (lambda: FigureEightOnSphere(0.5, 0.1, 0.3, 5.0, names=("a",)), "exactly two"),
    (lambda: _spline(times=(0.0, 1.0, 1.0)), "strictly increasing"),
    (lambda: _spline(times=(0.0,), values=((1.0,),)), "at least 2"),
    (lambda: _spline(times=(0.0, np.nan, 2.0)), "times=.*finite"),
    (lambda: _spline(values=((0.0,), (1.0,))), r"shape \(2, 1\).*\(3, 1\)"),
    (lambda: _spline(values=((0.0,), (np.nan,), (1.0,))), "values=.*finite"),
    (lambda: Transition(0.0, [1.0], 0.0), "duration=0.0: must be > 0"),
    (lambda: Transition(0.0, [np.nan], 1.0), "all entries are NaN"),
    (lambda: Transition(0.0, [np.inf], 1.0), "finite or NaN"),
    (lambda: SetpointSchedule(("yaw",), [0.0], [(1.0, [1.0, 2.0], 1.0)]), "one entry per"),
    (lambda: SetpointSchedule(("yaw",), [0.0], [(2.0, [1.0])]), r"transitions\[0\]=.*triple"),
    (lambda: SetpointSchedule(("yaw",), [0.0], [(2.0, [1.0], 1.0), (1.0, [0.0], 1.0)]),
     r"transitions\[1\].time=1.0: must be >="),
])
def test_constructors_reject_invalid_input(build, match):
    with pytest.raises(ValueError, match=match):
        build()


@pytest.mark.parametrize("call, match", [
    (lambda tr: tr.evaluate(0.0, order=5), "order=5"),
    (lambda tr: tr.evaluate(0.0, order=-1), "order=-1"),
    (lambda tr: tr.evaluate(0.0, order=True), "order=True"),
    (lambda tr: tr.evaluate(np.nan), "t=nan"),
    (lambda tr: tr.evaluate_many([[0.0, 1.0]]), "one-dimensional"),
    (lambda tr: tr.evaluate_many([0.0, np.inf]), "finite"),
])
def test_evaluation_rejects_invalid_arguments(call, match):
    with pytest.raises(ValueError, match=match):
        call(RestToRest(("yaw",), 0.0, 1.0, [0.0], [1.0]))


@pytest.mark.parametrize("name", ["waypoint_spline", "setpoint_schedule", "stacked",
                                  "selected"])
def test_one_time_jets_equal_the_vectorised_ones_bit_for_bit(name):
    # evaluate() runs the generated Horner kernel, evaluate_many() numpy's: the same IEEE
    # operations in the same order, so the same numbers.
    trajectory, breaks = CASES[name]
    lo, hi = _window(trajectory, breaks)
    ts = np.concatenate([np.random.default_rng(8).uniform(lo, hi, 200), breaks])
    many = trajectory.evaluate_many(ts)
    np.testing.assert_array_equal(np.array([trajectory.evaluate(float(t)) for t in ts]), many)


def test_spline_pieces_equal_the_b_spline():
    """The spline is evaluated as polynomial pieces (Taylor coefficients at the waypoints);
    scipy's B-spline of the same interpolation problem agrees to rounding: 1e-12 of each
    row's scale (measured 1.3e-13)."""
    times = np.array([0.0, 1.0, 2.5, 3.0, 5.0])
    values = np.array([[2.0, 0.0], [2.5, 0.2], [2.2, -0.3], [3.0, -0.1], [2.8, 0.0]])
    spline = WaypointSpline(("link_length", "azimuth"), times, values)
    rest = [(k, np.zeros(2)) for k in range(1, MAX_ORDER + 1)]
    reference = make_interp_spline(times, values, k=9, bc_type=(rest, rest))
    ts = np.random.default_rng(9).uniform(0.0, 5.0, 500)
    expected = np.stack([reference(ts, nu=k) for k in range(MAX_ORDER + 1)], axis=1)
    scales = _row_scales(spline, list(times))
    _assert_within(spline.evaluate_many(ts) - expected, 1e-12 * scales)


def test_stopped_follows_its_source_then_comes_to_rest_c4_where_it_was():
    source = Sinusoid(("a", "b"), offset=[1.0, -2.0], amplitude=[0.5, 0.2],
                      frequency_hz=[0.3, 0.7], phase_rad=[0.1, 1.0])
    t0, duration = 2.0, 1.5
    stop = Stopped(source, t0, duration)
    assert stop.t_end == t0 + duration and stop.names == ("a", "b")
    # Before t0 it is the source; at t0 the source's full jet (to the 4th derivative).
    np.testing.assert_array_equal(stop.evaluate(1.0), source.evaluate(1.0))
    np.testing.assert_allclose(stop.evaluate(t0), source.evaluate(t0), atol=1e-9)
    # At and after the end: at rest at the source's value at t0.
    for t in (t0 + duration, t0 + 10.0):
        jet = stop.evaluate(t)
        np.testing.assert_allclose(jet[0], source.evaluate(t0, 0)[0], atol=1e-9)
        np.testing.assert_allclose(jet[1:], 0.0, atol=1e-9)
    # The derivative rows are the derivatives of the value row (central differences of the
    # degree-9 segment: h = 1e-5 s gives ~1e-9 truncation, rounding 1e-16 / h^k per row).
    t, h = t0 + 0.6, 1e-5
    for k in range(1, 5):
        diff = (stop.evaluate(t + h, 4)[k - 1] - stop.evaluate(t - h, 4)[k - 1]) / (2 * h)
        np.testing.assert_allclose(diff, stop.evaluate(t, 4)[k], rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(stop.evaluate_many([1.0, t, 9.0]),
                               np.stack([stop.evaluate(x) for x in (1.0, t, 9.0)]), atol=1e-12)
    with pytest.raises(ValueError, match="duration"):
        Stopped(source, t0, 0.0)
