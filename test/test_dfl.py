"""Closed-loop tests of the DFL controllers DFL^a, DFL^b, DFL^c and fixed length (Sect. 4.6).

Ideal conditions: true state, exact parameters, rigid link, a ship-like platform that
translates, turns and rolls. The plant is the independent world-Cartesian
:class:`~tethered_uav_ros.sim.plant.CartesianPlant` (RK4, 1 kHz) fed with
:meth:`Command.inputs_profile`; the rate-loop variant runs on an RK4 integration of the model
(4.10) with the first-order rate loop ``omega_R' = K_w (omega_cmd - omega_R)`` in place of
(4.3), since the Cartesian plant takes torques. Initial states come from the flatness map with
offsets of 0.05 m / rad in ``q`` and 0.05 rad in yaw.

Tolerances: the floor of the sampled-data loop is about 1e-8 (q, f_L) and 1e-9 rad (yaw) at
1 kHz (measured; the mid-period input extrapolation of DflController makes the sampling error
O(dt^2)), so "below 1e-6 after the transient" has two decades of margin while the transient
(5e-2 decaying at 4/s) is still 1e-4 at 2 s, i.e. the check can fail. The decay rate is
fitted on log|e| over 2..4 s where the error is above 1e-7 and 30x the output's own late floor;
the next pole (-5 or -6) still contributes a few percent there, inside the 10 % band.

The controllers run on the generated, compiled law whenever this machine has a C compiler
(``EXPECTED_BACKEND``; the bounds above hold on that path), else on the interpreted one.
"""

from __future__ import annotations

import math
import shutil
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest

from tethered_uav_ros.control.base import Command, PoleGains
from tethered_uav_ros.control.dfl import DflController, DflLimits, _clamped_polynomial
from tethered_uav_ros.control.extended_model import ExtendedModel
from tethered_uav_ros.core.flatness import FlatnessMap, FlatOutputs
from tethered_uav_ros.core.frames import link_direction, rot_z
from tethered_uav_ros.core.model import TetherState, forward_dynamics
from tethered_uav_ros.core.params import ActuatorParams, LinkParams, SystemParams, VehicleParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.symbolic import hat, link_dynamics
from tethered_uav_ros.core.trajectories import Sinusoid
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig
from tethered_uav_ros.sim.platform_motion import ShipPlatform

DT_S = 1e-3
EXPECTED_BACKEND = ('compiled' if any(shutil.which(cc) for cc in ('cc', 'gcc', 'clang'))
                    else 'interpreted')
SLOWEST_POLE = 4.0
FLOOR_CHECK = 1e-6
Q_NAMES = ('link_length', 'elevation', 'azimuth')


class CachedMotion:
    """A platform motion whose ``state(t)`` is computed once per time (the plant and the
    loop both ask for it every step; this halves the test's cost)."""

    def __init__(self, motion) -> None:
        self._motion = motion
        self._cache: dict = {}

    def state(self, t_s: float) -> PlatformState:
        if t_s not in self._cache:
            if len(self._cache) > 8:
                self._cache.clear()
            self._cache[t_s] = self._motion.state(t_s)
        return self._cache[t_s]

    def world_kinematics(self, t_s: float):
        return self._motion.world_kinematics(t_s)


SHIP = CachedMotion(ShipPlatform(heave_amplitude_m=0.1, heave_frequency_rad_s=0.8,
                                 roll_amplitude_rad=0.05, roll_frequency_rad_s=0.9,
                                 pitch_amplitude_rad=0.03, pitch_frequency_rad_s=0.6,
                                 forward_speed_m_s=0.5, yaw_rate_rad_s=0.05))
HORIZON_S = 4.5
OUTPUT_NAMES = {'a': Q_NAMES + ('link_force', 'yaw'), 'b': Q_NAMES + ('thrust_angle', 'yaw'),
                'c': Q_NAMES + ('yaw',), 'fixed': Q_NAMES + ('link_force', 'yaw')}
MODE = {'a': 'active', 'b': 'active', 'c': 'passive', 'fixed': 'fixed'}
OFFSET = {'link_length': 2.0, 'elevation': 0.7, 'azimuth': 0.1, 'link_force': 3.0,
          'thrust_angle': 0.25, 'yaw': 0.1}
AMPLITUDE = {'link_length': 0.2, 'elevation': 0.15, 'azimuth': 0.1, 'link_force': 1.0,
             'thrust_angle': 0.1, 'yaw': 0.2}
FREQUENCY_HZ = {'link_length': 0.1, 'elevation': 0.12, 'azimuth': 0.08, 'link_force': 0.15,
                'thrust_angle': 0.1, 'yaw': 0.07}


def make_params(output: str, link: LinkParams | None = None) -> SystemParams:
    vehicle = VehicleParams(mass_kg=1.5, inertia_kg_m2=((0.02, 0, 0), (0, 0.02, 0),
                                                        (0, 0, 0.035)))
    actuator = ActuatorParams(mode=MODE[output], fixed_length_m=2.0, passive_torque_nm=-0.06)
    return SystemParams(vehicle=vehicle, link=link or LinkParams(), actuator=actuator)


def make_reference(output: str, **overrides) -> Sinusoid:
    """Sinusoids on every channel; ``overrides``: name -> (offset, amplitude, frequency)."""
    names = OUTPUT_NAMES[output]
    values = {n: (OFFSET[n], AMPLITUDE[n], FREQUENCY_HZ[n]) for n in names}
    if output == 'fixed':
        values['link_length'] = (2.0, 0.0, 0.0)
    values.update(overrides)
    return Sinusoid(names=names, offset=[values[n][0] for n in names],
                    amplitude=[values[n][1] for n in names],
                    frequency_hz=[values[n][2] for n in names], phase_rad=np.zeros(len(names)))


def flat_at(trajectory: Sinusoid, t: float) -> FlatOutputs:
    jets = dict(zip(trajectory.names, trajectory.evaluate(t).T))
    three = {name: jets[name][:3] if name in jets else None
             for name in ('link_force', 'thrust_angle', 'yaw')}
    return FlatOutputs(q=np.column_stack([jets[n] for n in Q_NAMES]), force=three['link_force'],
                       thrust_angle=three['thrust_angle'], yaw=three['yaw'])


def thrust_angle(state: TetherState, platform: PlatformState) -> float:
    """``theta_A`` of (4.26), evaluated independently in numpy.

    docs/conventions_and_model.md, section 3.
    """
    d_w = platform.rotation_wc @ link_direction(state.q[1], state.q[2])
    d_h = np.array([d_w[0], d_w[1], 0.0])
    axis = state.rotation_wr[:, 2]
    return float(np.arctan2(d_h @ axis, np.linalg.norm(d_h) * axis[2]))


def measured_outputs(names, state: TetherState, platform: PlatformState,
                     link_force: float) -> np.ndarray:
    values = {'link_length': state.q[0], 'elevation': state.q[1], 'azimuth': state.q[2],
              'link_force': link_force, 'yaw': np.arctan2(state.rotation_wr[1, 0],
                                                          state.rotation_wr[0, 0])}
    if 'thrust_angle' in names:
        values['thrust_angle'] = thrust_angle(state, platform)
    return np.array([values[n] for n in names])


def reference_values(names, flat: FlatOutputs) -> np.ndarray:
    values = {'link_length': flat.q[0, 0], 'elevation': flat.q[0, 1], 'azimuth': flat.q[0, 2]}
    for name, jet in (('link_force', flat.force), ('thrust_angle', flat.thrust_angle),
                      ('yaw', flat.yaw)):
        if jet is not None:
            values[name] = jet[0]
    return np.array([values[n] for n in names])


class RateLoopPlant:
    """RK4 of the model (4.10) with ``omega_R' = K_w (omega_cmd - omega_R)`` (PX4-like rate
    loop, first order) instead of (4.3); thrust and winch force from the command's profile."""

    def __init__(self, params: SystemParams, bandwidth_rad_s: np.ndarray, t0: float,
                 state: TetherState) -> None:
        x = ca.SX.sym('x', 18)
        u = ca.SX.sym('u', 5)   # f_R, omega_cmd (3), taubar_W
        p = ca.SX.sym('p', PlatformState().as_vector().size)
        rotation = ca.reshape(x[6:15], 3, 3)
        q_ddot, _ = link_dynamics(x[0:3], x[3:6], rotation, u[0], u[4], p, params)
        omega_dot = ca.DM(bandwidth_rad_s) * (u[1:4] - x[15:18])
        x_dot = ca.vertcat(x[3:6], q_ddot, ca.reshape(rotation @ hat(x[15:18]), 9, 1),
                           omega_dot)
        self._f = ca.Function('rate_loop_plant', [x, u, p], [x_dot])
        self.t = t0
        self.x = np.concatenate((state.q, state.q_dot, state.rotation_wr.reshape(-1, order='F'),
                                 state.omega_r))

    def _u(self, command: Command, elapsed: float) -> np.ndarray:
        return np.concatenate(([command.thrust_at(elapsed)], command.body_rates_flu,
                               [command.winch_force_at(elapsed)]))

    def step(self, command: Command, h: float) -> None:
        def f(x, elapsed):
            p = SHIP.state(self.t + elapsed).as_vector()
            return np.asarray(self._f(x, self._u(command, elapsed), p)).reshape(-1)
        k1 = f(self.x, 0.0)
        k2 = f(self.x + 0.5 * h * k1, 0.5 * h)
        k3 = f(self.x + 0.5 * h * k2, 0.5 * h)
        k4 = f(self.x + h * k3, h)
        self.x = self.x + h / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)
        self.t += h

    def tether_state(self) -> TetherState:
        x = self.x
        return TetherState(q=x[0:3], q_dot=x[3:6], rotation_wr=x[6:15].reshape(3, 3, order='F'),
                           omega_r=x[15:18])


def run(output: str, params: SystemParams, trajectory: Sinusoid, horizon_s: float, *,
        q_offset=(0.05, 0.05, -0.05), yaw_offset: float = 0.05, controller_kw=None,
        rate_loop_rad_s=None, stop_after_hold_s: float | None = None) -> dict:
    """Close the loop; errors ``reference - measured`` per output at each sample."""
    names = OUTPUT_NAMES[output]
    fmap = FlatnessMap(params, output)
    nominal = fmap.evaluate(flat_at(trajectory, 0.0), SHIP.state(0.0))
    initial = TetherState(q=nominal.state.q + np.asarray(q_offset), q_dot=nominal.state.q_dot,
                          rotation_wr=rot_z(yaw_offset) @ nominal.state.rotation_wr,
                          omega_r=nominal.state.omega_r)
    kw = dict(controller_kw or {})
    if rate_loop_rad_s is not None:
        kw.update(rotation_model='rate', rate_loop_bandwidth_rad_s=rate_loop_rad_s)
        plant = RateLoopPlant(params, np.asarray(rate_loop_rad_s), 0.0, initial)
    else:
        plant = CartesianPlant.from_tether_state(params, SHIP, PlantConfig(dt_s=DT_S), 0.0,
                                                 initial)
    controller = DflController(params, output, **kw)
    controller.engage(0.0, initial, SHIP.state(0.0), link_force_estimate=nominal.link_force,
                      thrust_n=nominal.inputs.thrust_n)
    times, errors, forces, commands, states = [], [], [], [], []
    hold_since = None
    for k in range(int(round(horizon_s / DT_S))):
        t = k * DT_S
        state, platform = plant.tether_state(), SHIP.state(t)
        flat = flat_at(trajectory, t)
        command = controller.update(t, state, platform, flat, DT_S)
        inputs = command.inputs_profile(t)
        if rate_loop_rad_s is not None:
            link_force = forward_dynamics(state, inputs(t), platform, params)[1]
            plant.step(command, DT_S)
        else:
            link_force = plant.link_force(inputs(t))
            plant.step(inputs)
        error = reference_values(names, flat) - measured_outputs(names, state, platform,
                                                                 link_force)
        error[names.index('yaw')] = np.angle(np.exp(1j * error[names.index('yaw')]))
        times.append(t)
        errors.append(error)
        forces.append(link_force)
        commands.append(command)
        states.append((state, platform))
        if command.status == 'singularity_hold' and hold_since is None:
            hold_since = t
        if hold_since is not None and stop_after_hold_s is not None \
                and t - hold_since >= stop_after_hold_s:
            break
    return {'t': np.array(times), 'error': np.array(errors), 'link_force': np.array(forces),
            'commands': commands, 'names': names, 'controller': controller,
            'hold_since': hold_since, 'states': states}


def assert_exact_tracking(result: dict, settle_s: float = 4.0) -> None:
    assert result['controller'].backend == EXPECTED_BACKEND, result['controller'].backend_reason
    t, error = result['t'], np.abs(result['error'])
    late = t >= settle_s
    worst = error[late].max(axis=0)
    assert np.all(worst < FLOOR_CHECK), dict(zip(result['names'], worst))
    assert all(c.status == 'tracking' for c in result['commands'])


def assert_decay_rate(result: dict) -> None:
    t, error = result['t'], np.abs(result['error'])
    for i, name in enumerate(result['names']):
        floor = error[t >= t[-1] - 0.5, i].max()
        window = (t >= 2.0) & (t <= 4.0) & (error[:, i] > max(1e-7, 30.0 * floor))
        if window.sum() < 200:
            # This output started (almost) on its reference: nothing to fit.
            assert error[t >= 2.0, i].max() < 1e-6, name
            continue
        slope = np.polyfit(t[window], np.log(error[window, i]), 1)[0]
        assert abs(-slope - SLOWEST_POLE) < 0.1 * SLOWEST_POLE, (name, slope)


def assert_all_finite(commands) -> None:
    for c in commands:
        values = [c.thrust_n, c.thrust_rate_n_s, c.singularity_margin, *c.body_rates_flu,
                  *c.torque_flu_nm]
        assert np.all(np.isfinite(values[:2] + values[3:])) and not np.isnan(values[2])


# --- closed loop ------------------------------------------------------------------------


def test_dfl_a_cable_tracks_position_and_tension_on_moving_platform():
    params = make_params('a', LinkParams('cable', force_min_n=0.5))
    result = run('a', params, make_reference('a'), HORIZON_S)
    assert_exact_tracking(result)
    assert_decay_rate(result)
    # A feasible reference (3 +- 1 N >= 0.5 N): the tension never drops below the minimum,
    # transient included.
    assert result['link_force'].min() > params.link.force_min_n


def test_dfl_a_bar_force_crosses_from_tension_to_compression():
    params = make_params('a', LinkParams('bar', force_min_n=-20.0, force_max_n=20.0))
    result = run('a', params, make_reference('a', link_force=(0.5, 2.0, 0.15)), HORIZON_S)
    assert_exact_tracking(result)
    late = result['t'] >= 1.0
    assert result['link_force'][late].max() > 1.0 and result['link_force'][late].min() < -1.0


def test_dfl_a_strut_stays_in_compression():
    params = make_params('a', LinkParams('strut', force_min_n=-20.0, force_max_n=-0.5))
    result = run('a', params, make_reference('a', link_force=(-3.0, 1.0, 0.15)), HORIZON_S)
    assert_exact_tracking(result)
    assert result['link_force'].max() < params.link.force_max_n


def test_dfl_b_tracks_thrust_angle():
    params = make_params('b', LinkParams('cable', force_min_n=0.5))
    result = run('b', params, make_reference('b'), HORIZON_S)
    assert_exact_tracking(result)
    assert_decay_rate(result)
    assert result['link_force'].min() > params.link.force_min_n


def test_dfl_c_keeps_link_force_within_planned_bounds():
    params = make_params('c', LinkParams('cable', force_min_n=0.5))
    trajectory = make_reference('c')
    result = run('c', params, trajectory, HORIZON_S)
    assert_exact_tracking(result)
    assert_decay_rate(result)
    fmap = FlatnessMap(params, 'c')
    planned = np.array([fmap.evaluate(flat_at(trajectory, t), SHIP.state(t)).link_force
                        for t in np.arange(0.0, HORIZON_S, 0.05)])
    # The plan is feasible for the cable, so the closed loop must be too, transient included.
    assert planned.min() > params.link.force_min_n
    assert params.link.force_min_n < result['link_force'].min()
    assert result['link_force'].max() < params.link.force_max_n
    # After the transient the force is the planned one: l'' = l_d'' to the floor, and
    # f_L = Jbar l'' - taubar_W' (4.31); 1e-5 N covers the 0.05 s sampling of the plan.
    late = result['link_force'][result['t'] >= 4.0]
    assert planned.min() - 1e-5 < late.min() and late.max() < planned.max() + 1e-5


def test_dfl_fixed_length_tracks_angles_force_and_yaw():
    params = make_params('fixed', LinkParams('cable', force_min_n=0.5))
    result = run('fixed', params, make_reference('fixed'), HORIZON_S, q_offset=(0.0, 0.05, -0.05))
    assert_exact_tracking(result)
    assert_decay_rate(result)


def test_dfl_rate_model_converges_with_first_order_rate_loop():
    params = make_params('a', LinkParams('cable', force_min_n=0.5))
    result = run('a', params, make_reference('a'), HORIZON_S,
                 rate_loop_rad_s=[25.0, 25.0, 15.0])
    assert_exact_tracking(result)
    assert_decay_rate(result)


# --- singularities and saturation ------------------------------------------------------


def test_reference_towards_azimuth_pole_holds_and_never_nan():
    params = make_params('a', LinkParams('bar', force_min_n=-20.0, force_max_n=20.0))
    # delta_d = 0.1 + 1.5 sin(0.2 pi t) crosses |cos(delta)| = 0.1 (delta = 1.47) at ~1.8 s.
    trajectory = make_reference('a', azimuth=(0.1, 1.5, 0.1))
    result = run('a', params, trajectory, 3.0, stop_after_hold_s=0.3)
    commands = result['commands']
    assert result['hold_since'] is not None and 1.0 < result['hold_since'] < 2.5
    first = next(i for i, c in enumerate(commands) if c.status == 'singularity_hold')
    assert commands[first - 1].singularity_margin >= 1.0 > commands[first].singularity_margin
    held = commands[first:]
    assert all(c.status == 'singularity_hold' for c in held)
    # The hold keeps the height while it levels the vehicle, with zero thrust rate and the
    # winch force held (the last good thrust, kept before, could be below the weight).
    assert all(c.thrust_rate_n_s == 0.0 and c.winch_force_rate_n_s == 0.0 for c in held)
    assert all(c.winch_force_n == held[0].winch_force_n for c in held)
    vehicle = params.vehicle
    for command, (state, platform) in zip(held, result['states'][first:]):
        # Closed form: f_R z_R,z = F_z, F = m (g e3 + p_C'') + f_L d_W, f_L = -taubar_W,
        # z_R,z at least cos(max_tilt), within the thrust bounds (1e-9 N: rounding).
        d_w = platform.rotation_wc @ link_direction(state.q[1], state.q[2])
        force_z = (vehicle.mass_kg * (params.gravity_m_s2 + platform.acceleration_w[2])
                   - command.winch_force_n * d_w[2])
        cosine = max(state.rotation_wr[2, 2], math.cos(vehicle.max_tilt_rad))
        expected = min(max(force_z / cosine, vehicle.thrust_min_n), vehicle.thrust_max_n)
        assert command.thrust_n == pytest.approx(expected, abs=1e-9)
    assert_all_finite(commands)
    assert result['controller'].holding


def test_non_finite_reference_enters_hold():
    params = make_params('a')
    controller = DflController(params, 'a')
    state = TetherState(q=[2.0, 0.7, 0.1], q_dot=np.zeros(3), rotation_wr=np.eye(3),
                        omega_r=np.zeros(3))
    platform = PlatformState.static()
    controller.engage(0.0, state, platform, link_force_estimate=3.0)
    reference = SimpleNamespace(q=np.full((5, 3), np.nan), force=np.zeros(3),
                                thrust_angle=None, yaw=np.zeros(3))
    command = controller.update(0.0, state, platform, reference, DT_S)
    assert command.status == 'singularity_hold' and controller.holding
    assert np.all(np.isfinite(command.body_rates_flu)) and np.isfinite(command.thrust_n)
    # Latched until engage.
    good = flat_at(make_reference('a'), 0.0)
    assert controller.update(DT_S, state, platform, good, DT_S).status == 'singularity_hold'
    controller.engage(DT_S, state, platform, link_force_estimate=3.0)
    assert controller.update(DT_S, state, platform, good, DT_S).status != 'singularity_hold'


def test_thrust_saturation_clamps_with_anti_windup_and_never_nan():
    params = make_params('a', LinkParams('cable', force_min_n=0.5))
    trajectory = make_reference('a')
    nominal = FlatnessMap(params, 'a').evaluate(flat_at(trajectory, 0.0), SHIP.state(0.0))
    # A bound 2 % above the nominal start thrust: unclamped, this run's thrust climbs 5 %
    # within 1 s (measured), so the clamp must act.
    limits = DflLimits.from_params(params, thrust_max_n=1.02 * nominal.inputs.thrust_n)
    result = run('a', params, trajectory, 1.5, controller_kw={'limits': limits})
    commands = result['commands']
    assert any(c.status == 'saturated' for c in commands)
    assert_all_finite(commands)
    for c in commands:
        assert limits.thrust_min_n <= c.thrust_n <= limits.thrust_max_n
        assert c.thrust_at(DT_S) <= limits.thrust_max_n
        if c.thrust_n >= limits.thrust_max_n:
            assert c.thrust_rate_n_s <= 0.0


# --- pieces ----------------------------------------------------------------------------


def test_engage_keeps_thrust_continuous():
    params = make_params('a')
    controller = DflController(params, 'a')
    state = TetherState(q=[2.0, 0.7, 0.1], q_dot=np.zeros(3), rotation_wr=np.eye(3),
                        omega_r=np.zeros(3))
    platform = PlatformState.static()
    controller.engage(0.0, state, platform, thrust_n=17.5)
    command = controller.update(0.0, state, platform, flat_at(make_reference('a'), 0.0), DT_S)
    assert command.thrust_n == 17.5
    # Without the previous thrust: hover thrust along z_R, here level with f_L_hat = 0.
    controller.engage(0.0, state, platform)
    assert controller.compensator[0] == pytest.approx(1.5 * params.gravity_m_s2, rel=1e-12)
    assert controller.compensator[1] == 0.0


def test_inputs_profile_reproduces_compensator():
    command = Command(thrust_n=10.0, thrust_rate_n_s=2.0, body_rates_flu=np.zeros(3),
                      torque_flu_nm=[0.1, 0.0, 0.0], winch_force_n=-3.0,
                      winch_force_rate_n_s=1.0, status='tracking', singularity_margin=5.0,
                      thrust_accel_n_s2=40.0, winch_force_accel_n_s2=-20.0,
                      thrust_bounds_n=(0.0, 30.0))
    inputs = command.inputs_profile(1.0)(1.0 + 0.01)
    assert inputs.thrust_n == pytest.approx(10.0 + 0.02 + 0.5 * 40.0 * 1e-4, abs=1e-14)
    assert inputs.winch_force_n == pytest.approx(-3.0 + 0.01 - 0.5 * 20.0 * 1e-4, abs=1e-14)
    rate, accel, end, end_rate, _ = _clamped_polynomial(10.0, 2.0, 40.0, 0.01, 0.0, 30.0)
    assert end == pytest.approx(inputs.thrust_n, abs=1e-14) and end_rate == 2.4


def test_clamped_polynomial_stops_integrating_outwards():
    rate, accel, end, end_rate, saturated = _clamped_polynomial(30.0, 1.0, 5.0, 0.01, 0.0, 30.0)
    assert (rate, accel, end, end_rate, saturated) == (0.0, 0.0, 30.0, 0.0, True)
    rate, accel, end, _, saturated = _clamped_polynomial(30.0, 0.0, -5.0, 0.01, 0.0, 30.0)
    assert rate == 0.0 and accel == -5.0 and end < 30.0 and saturated is False
    rate, accel, end, _, saturated = _clamped_polynomial(0.0, -1.0, 2.0, 0.01, 0.0, 30.0)
    assert (rate, accel, saturated) == (0.0, 2.0, True) and end > 0.0
    _, _, end, end_rate, saturated = _clamped_polynomial(29.999, 1.0, 0.0, 0.01, 0.0, 30.0)
    assert end == 30.0 and end_rate == 0.0 and saturated


def test_pole_gains_validation_and_coefficients():
    gains = PoleGains({'yaw': (-2.0, -3.0), 'elevation': (-1 + 1j, -1 - 1j, -4.0, -5.0)})
    np.testing.assert_allclose(gains.coefficients('yaw'), [6.0, 5.0])
    expected = np.real(np.poly([-1 + 1j, -1 - 1j, -4.0, -5.0]))[::-1][:-1]
    np.testing.assert_allclose(gains.coefficients('elevation'), expected)
    assert gains.slowest_decay_rate('elevation') == 1.0
    with pytest.raises(ValueError, match='needs 2 poles'):
        PoleGains({'yaw': (-1.0, -2.0, -3.0)})
    with pytest.raises(ValueError, match='real part < 0'):
        PoleGains({'yaw': (-1.0, 0.5)})
    with pytest.raises(ValueError, match='conjugate'):
        PoleGains({'yaw': (-1 + 1j, -2.0)})
    with pytest.raises(ValueError, match='unknown output'):
        PoleGains({'height': (-1.0, -2.0)})
    with pytest.raises(ValueError, match='no poles'):
        DflController(make_params('a'), 'a', gains=PoleGains({'yaw': (-1.0, -2.0)}))


def test_command_and_model_validation():
    with pytest.raises(ValueError, match='status'):
        Command(1.0, 0.0, np.zeros(3), np.zeros(3), None, None, 'flying', 1.0)
    with pytest.raises(ValueError, match='finite'):
        Command(np.nan, 0.0, np.zeros(3), np.zeros(3), None, None, 'tracking', 1.0)
    with pytest.raises(ValueError, match='both or neither'):
        Command(1.0, 0.0, np.zeros(3), np.zeros(3), 1.0, None, 'tracking', 1.0)
    with pytest.raises(ValueError, match='passive'):
        ExtendedModel(make_params('a'), 'c')
    with pytest.raises(ValueError, match='rate model'):
        ExtendedModel(make_params('a'), 'a', rotation_model='rate')
    with pytest.raises(ValueError, match='thrust_max_n'):
        DflLimits(thrust_min_n=5.0, thrust_max_n=1.0)


def test_decoupling_matrix_matches_finite_differences():
    """``b + E ubar`` equals the numerical derivative of ``y^(r-1)`` along the extended
    field (central differences, step 1e-6 s: truncation ~1e-9, rounding ~1e-8 relative)."""
    params = make_params('b')
    model = ExtendedModel(params, 'b')
    rng = np.random.default_rng(7)
    s = np.zeros(model.extended_state_size)
    s[0:3], s[3:6] = [2.0, 0.6, 0.2], rng.normal(0.0, 0.2, 3)
    s[6:15] = (rot_z(0.3) @ SHIP.state(0.0).rotation_wc).reshape(-1, order='F')
    s[15:18], s[18:22] = rng.normal(0.0, 0.3, 3), [18.0, 1.0, -3.0, 0.5]
    ubar = rng.normal(0.0, 1.0, model.input_size)
    field = ca.Function('field', [model.symbols['s'], model.symbols['p'],
                                  model.symbols['ubar']], [model.symbols['field']])
    b, e_matrix, _, _ = model.evaluate(s, SHIP.state(1.0).as_vector())
    h = 1e-6

    def top(s_val, t):
        _, _, xi, _ = model.evaluate(s_val, SHIP.state(t).as_vector())
        return np.array([x[-1] for x in xi])

    s_dot = np.asarray(field(s, SHIP.state(1.0).as_vector(), ubar)).reshape(-1)
    numeric = (top(s + h * s_dot, 1.0 + h) - top(s - h * s_dot, 1.0 - h)) / (2 * h)
    np.testing.assert_allclose(b + e_matrix @ ubar, numeric, rtol=1e-5, atol=1e-5)
