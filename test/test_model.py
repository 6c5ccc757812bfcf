"""The W-matrix model (4.10)-(4.15): closed-form cases, its CasADi twin, singularities."""

import numpy as np
import pytest

from tethered_uav_ros.core import model
from tethered_uav_ros.core.errors import SingularityError
from tethered_uav_ros.core.frames import rotation_from_euler_zyx
from tethered_uav_ros.core.params import (
    ActuatorParams, LinkParams, SystemParams, VehicleParams, config_path, load_system_params)
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.symbolic import SymbolicModel

G = 9.80665


def system(mode='active', link_type='cable'):
    link = {'cable': LinkParams('cable', 1.0, 30.0), 'bar': LinkParams('bar', -20.0, 20.0),
            'strut': LinkParams('strut', -20.0, -0.5)}[link_type]
    return SystemParams(
        vehicle=VehicleParams(mass_kg=1.5, inertia_kg_m2=[
            [0.03, 0.001, 0.0], [0.001, 0.035, 0.002], [0.0, 0.002, 0.05]]),
        link=link, actuator=ActuatorParams(mode=mode, inertia_kg_m2=1e-4, radius_m=0.02,
                                           passive_torque_nm=-0.06, fixed_length_m=2.0))


def random_platform(rng):
    return PlatformState(
        position_w=rng.normal(size=3),
        rotation_wc=rotation_from_euler_zyx(*rng.uniform(-0.5, 0.5, size=3)),
        velocity_c=rng.normal(size=3), angular_velocity_c=0.5 * rng.normal(size=3),
        velocity_c_dot=rng.normal(size=3), angular_velocity_c_dot=0.5 * rng.normal(size=3))


def random_state(rng, fixed_length=None):
    q = np.array([rng.uniform(0.5, 5.0), rng.uniform(-3.0, 3.0), rng.uniform(-1.3, 1.3)])
    q_dot = rng.normal(size=3)
    if fixed_length is not None:
        q[0], q_dot[0] = fixed_length, 0.0
    return model.TetherState(q=q, q_dot=q_dot,
                             rotation_wr=rotation_from_euler_zyx(*rng.uniform(-1, 1, size=3)),
                             omega_r=rng.normal(size=3))


def test_hover_above_the_anchor_closed_form():
    """Static platform, vehicle straight above O_C, at rest and level: f_L = f_R - m g and an
    active winch holding it still needs taubar_W = -f_L (4.6)."""
    params = system()
    state = model.TetherState(q=[2.0, np.pi / 2, 0.0], q_dot=np.zeros(3),
                              rotation_wr=np.eye(3), omega_r=np.zeros(3))
    thrust = 20.0
    f_l_expected = thrust - 1.5 * G
    q_ddot, f_l = model.forward_dynamics(
        state, model.Inputs(thrust, np.zeros(3), -f_l_expected), PlatformState.static(), params)
    assert f_l == pytest.approx(f_l_expected, rel=1e-12)
    assert np.allclose(q_ddot, 0.0, atol=1e-12)


def test_platform_acceleration_is_felt_as_inertial_force():
    """Fixed length, vehicle above O_C, platform accelerating up at a: like gravity g + a."""
    params = system(mode='fixed')
    state = model.TetherState(q=[2.0, np.pi / 2, 0.0], q_dot=np.zeros(3),
                              rotation_wr=np.eye(3), omega_r=np.zeros(3))
    platform = PlatformState(velocity_c_dot=[0.0, 0.0, 2.0])
    _, f_l = model.forward_dynamics(state, model.Inputs(30.0, np.zeros(3)), platform, params)
    assert f_l == pytest.approx(30.0 - 1.5 * (G + 2.0), rel=1e-12)


@pytest.mark.parametrize('mode', ['active', 'passive', 'fixed'])
def test_w_matrix_and_symbolic_closed_form_agree(mode):
    """Two formulations of (4.10): numpy.linalg.solve of W and the projected closed form in
    CasADi. Rounding only (cond(W) < 1e4 on these states): relative 1e-10."""
    params = system(mode=mode)
    symbolic = SymbolicModel(params)
    rng = np.random.default_rng(7)
    for _ in range(200):
        platform = random_platform(rng)
        state = random_state(rng, 2.0 if mode == 'fixed' else None)
        inputs = model.Inputs(rng.uniform(5, 30), rng.normal(size=3), rng.normal(scale=5.0))
        q_ddot, f_l = model.forward_dynamics(state, inputs, platform, params)
        x = np.concatenate([state.q, state.q_dot, state.rotation_wr.reshape(-1, order='F'),
                            state.omega_r])
        u = np.concatenate([[inputs.thrust_n], inputs.torque_flu_nm, [inputs.winch_force_n]])
        x_dot, f_l_sym = symbolic.dynamics(x, u, platform.as_vector())
        x_dot = np.asarray(x_dot).ravel()
        scale = max(1.0, np.abs(q_ddot).max())
        assert np.abs(x_dot[3:6] - q_ddot).max() / scale < 1e-10
        assert abs(float(f_l_sym) - f_l) / max(1.0, abs(f_l)) < 1e-10
        omega_dot = model.angular_acceleration(state.omega_r, inputs.torque_flu_nm, params)
        assert np.allclose(x_dot[15:18], omega_dot, rtol=1e-10, atol=1e-12)


def test_passive_actuator_uses_its_constant_force():
    """Passive: the input's winch force is ignored; taubar_W' = tau_W'/r_W = -3 N (4.31)."""
    params = system(mode='passive')
    rng = np.random.default_rng(8)
    state, platform = random_state(rng), random_platform(rng)
    a = model.forward_dynamics(state, model.Inputs(15.0, np.zeros(3), 100.0), platform, params)
    b = model.forward_dynamics(state, model.Inputs(15.0, np.zeros(3), -3.0), platform,
                               system(mode='active'))
    assert np.allclose(a[0], b[0], rtol=1e-12) and a[1] == pytest.approx(b[1], rel=1e-12)
    # (4.31): f_L = Jbar_W l'' - taubar_W'
    assert a[1] == pytest.approx(params.actuator.jbar_kg * a[0][0] + 3.0, rel=1e-9)


def test_kinematics_derivatives_match_finite_differences():
    """p_R' of (4.4) and J_q' against central differences along a smooth path (h = 1e-5:
    truncation O(h^2) ~ 1e-10, rounding ~ 1e-16 / 1e-5 = 1e-11)."""
    rng = np.random.default_rng(9)
    q0, q1 = np.array([2.0, 0.7, 0.2]), rng.normal(size=3) * 0.3

    def q_of(t):
        return q0 + q1 * np.sin(t)

    t, h = 0.4, 1e-5
    platform = PlatformState.static(position_w=[1.0, -2.0, 0.5],
                                    rotation_wc=rotation_from_euler_zyx(0.3, 0.1, -0.2))
    q_dot = q1 * np.cos(t)
    fd = (model.vehicle_position_w(q_of(t + h), platform)
          - model.vehicle_position_w(q_of(t - h), platform)) / (2 * h)
    assert np.allclose(model.vehicle_velocity_w(q_of(t), q_dot, platform), fd, atol=1e-8)
    fd_j = (model.link_jacobian(q_of(t + h)) - model.link_jacobian(q_of(t - h))) / (2 * h)
    assert np.allclose(model.link_jacobian_dot(q_of(t), q_dot), fd_j, atol=1e-8)
    q_back = model.link_coordinates(model.vehicle_position_w(q_of(t), platform), platform)
    assert np.allclose(q_back, q_of(t), atol=1e-12)


@pytest.mark.parametrize('q, cause', [
    ([0.0, 0.3, 0.2], 'link_length_zero'),
    ([1e-9, 0.3, 0.2], 'link_length_zero'),
    ([2.0, 0.3, np.pi / 2], 'azimuth_pole'),
    ([2.0, 0.3, -np.pi / 2], 'azimuth_pole'),
])
def test_singularities_raise_with_their_cause(q, cause):
    params = system()
    state = model.TetherState(q=q, q_dot=np.zeros(3), rotation_wr=np.eye(3),
                              omega_r=np.zeros(3))
    with pytest.raises(SingularityError) as info:
        model.forward_dynamics(state, model.Inputs(10.0, np.zeros(3)), PlatformState.static(),
                               params)
    assert info.value.cause == cause and cause.replace('_', ' ').split()[0] in str(info.value)


def test_non_finite_state_and_inputs_are_rejected():
    with pytest.raises(ValueError, match='TetherState.q'):
        model.TetherState(q=[np.nan, 0, 0], q_dot=np.zeros(3), rotation_wr=np.eye(3),
                          omega_r=np.zeros(3))
    with pytest.raises(ValueError, match='rotation'):
        model.TetherState(q=[1, 0, 0], q_dot=np.zeros(3), rotation_wr=2 * np.eye(3),
                          omega_r=np.zeros(3))
    with pytest.raises(ValueError, match='thrust_n'):
        model.Inputs(float('inf'), np.zeros(3))
    with pytest.raises(ValueError, match='rotation_wc'):
        PlatformState(rotation_wc=np.ones((3, 3)))


def test_platform_vector_round_trip():
    rng = np.random.default_rng(10)
    platform = random_platform(rng)
    back = PlatformState.from_vector(platform.as_vector())
    assert np.allclose(back.rotation_wc, platform.rotation_wc)
    assert np.allclose(back.angular_velocity_c_dot, platform.angular_velocity_c_dot)


def test_default_config_builds_a_model():
    params = load_system_params(config_path('cable'))
    assert SymbolicModel(params).dynamics.n_in() == 3


# --- the holds' thrust: the vertical balance (core.model.hold_thrust_n) -----------------------

#: The vehicle of config/base.yaml: 1.5 kg, thrust 0.5..35 N, max_tilt 1.0 rad.
HOLD_VEHICLE = VehicleParams(mass_kg=1.5, inertia_kg_m2=np.diag([0.029, 0.029, 0.055]),
                             thrust_min_n=0.5, thrust_max_n=35.0, max_tilt_rad=1.0)


def _tilted(tilt_rad: float, yaw_rad: float = 0.3) -> np.ndarray:
    """A rotation whose z_R is tilted by ``tilt_rad`` from the vertical (towards +x_W)."""
    return rotation_from_euler_zyx(yaw_rad, 0.0, 0.0) @ rotation_from_euler_zyx(
        0.0, tilt_rad, 0.0)


@pytest.mark.parametrize('tilt_rad', [0.0, 0.3, 0.9])
def test_the_hold_thrust_balances_the_weight_vertically_whatever_the_tilt(tilt_rad):
    """Closed form: ``f_R cos(tilt) = m g`` for the weight alone, up to ``max_tilt`` (1.0 rad).

    The projection ``z_R . F`` (the quasi-static thrust the holds used) is ``m g cos(tilt)``:
    at 0.9 rad 9.1 N of a 14.7 N weight, and the vehicle sinks.
    """
    vehicle = HOLD_VEHICLE
    weight_w = np.array([0.0, 0.0, vehicle.mass_kg * G])
    rotation = _tilted(tilt_rad)
    assert rotation[2, 2] == pytest.approx(np.cos(tilt_rad), abs=1e-12)
    thrust = model.hold_thrust_n(rotation, weight_w, vehicle)
    # 1e-9 N: rounding of the rotation's entries only.
    assert thrust == pytest.approx(vehicle.mass_kg * G / np.cos(tilt_rad), abs=1e-9)
    assert thrust * rotation[2, 2] == pytest.approx(vehicle.mass_kg * G, abs=1e-9)
    projection = float(rotation[:, 2] @ weight_w)
    assert projection == pytest.approx(vehicle.mass_kg * G * np.cos(tilt_rad), abs=1e-9)


def test_the_hold_thrust_adds_the_link_pull_and_stops_at_max_tilt_and_the_bounds():
    vehicle = HOLD_VEHICLE
    # A cable at elevation 0.8 rad pulling 5 N: F_z = m g + 5 sin(0.8) (d_W points from the
    # anchor to the vehicle; the tension pulls it back, the thrust must give +f_L d_W).
    force_w = np.array([5.0 * np.cos(0.8), 0.0, vehicle.mass_kg * G + 5.0 * np.sin(0.8)])
    level = np.eye(3)
    assert model.hold_thrust_n(level, force_w, vehicle) == pytest.approx(force_w[2], abs=1e-12)
    # Beyond max_tilt the thrust of max_tilt: F_z / cos(1.0), and never more than thrust_max.
    beyond = model.hold_thrust_n(_tilted(1.3), force_w, vehicle)
    assert beyond == pytest.approx(force_w[2] / np.cos(1.0), abs=1e-9)
    upside_down = model.hold_thrust_n(_tilted(np.pi), force_w, vehicle)
    assert upside_down == pytest.approx(force_w[2] / np.cos(1.0), abs=1e-9)
    heavy = np.array([0.0, 0.0, 30.0])
    assert model.hold_thrust_n(_tilted(0.9), heavy, vehicle) == vehicle.thrust_max_n
    # A link pushing up harder than the weight, or no number: the lower bound, finite.
    assert model.hold_thrust_n(level, np.array([0.0, 0.0, -2.0]), vehicle) == 0.5
    assert model.hold_thrust_n(level, np.array([0.0, 0.0, np.nan]), vehicle) == 0.5
    assert model.hold_thrust_n(np.full((3, 3), np.nan), force_w, vehicle) == pytest.approx(
        force_w[2] / np.cos(1.0), abs=1e-9)


def test_the_quasi_static_force_is_the_thrust_vector_of_the_equilibrium():
    """``F = m (g e3 + p_C'') + f_L d_W``; its projection on ``z_R`` is the quasi-static thrust."""
    params = system()
    state = model.TetherState(q=[2.0, 0.8, 0.1], q_dot=np.zeros(3),
                              rotation_wr=_tilted(0.4), omega_r=np.zeros(3))
    platform = PlatformState.static()
    force_w = model.quasi_static_force_w(state, platform, 5.0, params)
    d_w = np.array([np.cos(0.1) * np.cos(0.8), -np.sin(0.1), np.cos(0.1) * np.sin(0.8)])
    np.testing.assert_allclose(force_w, params.vehicle.mass_kg * G * np.array([0, 0, 1.0])
                               + 5.0 * d_w, atol=1e-12)
    assert model.quasi_static_thrust_n(state, platform, 5.0, params) == pytest.approx(
        float(state.rotation_wr[:, 2] @ force_w), abs=1e-12)
