"""The W-matrix model (4.10) and the world-Cartesian rigid-link plant agree.

docs/conventions_and_model.md, section 7.

On seeded random states with a moving and rotating platform and every actuator mode, three
formulations must give the same ``q''`` and ``f_L``:

- ``core.model.forward_dynamics``: solves (4.10) with ``numpy.linalg.solve``;
- ``core.symbolic.SymbolicModel``: the closed-form CasADi solution of (4.10);
- ``sim.plant.CartesianPlant``: Newton-Euler in ``F_W`` with ``f_L`` the Lagrange multiplier
  of ``|p_R - p_C|^2 = l^2``. Its ``q''`` is obtained here without (4.7): the inverse
  kinematics ``q(p_R, p_C, R_C)`` is differentiated twice in time by CasADi along the
  Cartesian motion (``p_R'' `` from the plant, ``p_C''`` and ``R_C'' = R_C (Omega_C^2 +
  Omega_C')`` from the platform).
"""

import casadi as ca
import numpy as np
import pytest

from tethered_uav_ros.core.frames import rotation_from_quaternion_xyzw
from tethered_uav_ros.core.model import Inputs, TetherState, angular_acceleration, \
    forward_dynamics
from tethered_uav_ros.core.params import ActuatorParams, SystemParams, VehicleParams
from tethered_uav_ros.core.platform import PlatformState
from tethered_uav_ros.core.symbolic import SymbolicModel
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig
from tethered_uav_ros.sim.platform_motion import world_kinematics_from_state

SAMPLES = 1000
# Relative error bound of docs/conventions_and_model.md, section 7. Three formulations do O(100)
# floating point operations on O(1..100) quantities; cond(W) stays below ~1e2 for l >= 0.5 and
# |delta| <= 1.3 (cos(delta) >= 0.27), so agreement to ~1e-13 is expected and 1e-9 is the
# acceptance bound. The error is normalised by max(|reference|, 1) in the quantity's unit
# (m/s^2, rad/s^2, N): below that magnitude an absolute 1e-9 is the meaningful bound (e.g.
# the fixed link's l'' = 0 against a geometric second derivative that is 0 up to roundoff).
RELATIVE_TOLERANCE = 1e-9

INERTIA = ((0.029, 0.001, -0.002), (0.001, 0.031, 0.0015), (-0.002, 0.0015, 0.055))
VEHICLE = VehicleParams(mass_kg=1.5, inertia_kg_m2=INERTIA, thrust_max_n=40.0)
MODES = {
    'active': ActuatorParams(mode='active', inertia_kg_m2=1e-4, radius_m=0.02),
    'passive': ActuatorParams(mode='passive', inertia_kg_m2=1e-4, radius_m=0.02,
                              passive_torque_nm=0.1),
    'fixed': ActuatorParams(mode='fixed', fixed_length_m=1.0),
}


class _SnapshotPlatform:
    """A PlatformMotion that reports one given platform state at every time."""

    def __init__(self, state: PlatformState) -> None:
        self._state = state

    def state(self, t_s):
        return self._state

    def world_kinematics(self, t_s):
        return world_kinematics_from_state(self._state)


def _hat(v):
    return ca.vertcat(ca.horzcat(0, -v[2], v[1]), ca.horzcat(v[2], 0, -v[0]),
                      ca.horzcat(-v[1], v[0], 0))


def _inverse_kinematics_derivatives() -> ca.Function:
    """``(q, q', q'')`` at ``t = 0`` of ``q(t) = IK(p_R(t), p_C(t), R_C(t))``.

    The motions are their second-order Taylor polynomials at 0, so the first and second
    time derivatives at 0 are exact; ``R_C(t)`` need not stay orthogonal for that.
    """
    t = ca.SX.sym('t')
    names = ('p_r', 'v_r', 'a_r', 'p_c', 'v_c', 'a_c')
    p_r, v_r, a_r, p_c, v_c, a_c = (ca.SX.sym(name, 3) for name in names)
    rotation = ca.SX.sym('rotation_wc', 3, 3)
    omega, omega_dot = ca.SX.sym('omega_c', 3), ca.SX.sym('omega_c_dot', 3)
    big_omega = _hat(omega)
    rotation_t = rotation @ (ca.SX.eye(3) + big_omega * t
                             + (big_omega @ big_omega + _hat(omega_dot)) * t ** 2 / 2)
    r_w = (p_r + v_r * t + a_r * t ** 2 / 2) - (p_c + v_c * t + a_c * t ** 2 / 2)
    r_c = rotation_t.T @ r_w
    length = ca.norm_2(r_c)
    q = ca.vertcat(length, ca.atan2(r_c[2], r_c[0]), -ca.asin(r_c[1] / length))
    q_dot = ca.jacobian(q, t)
    q_ddot = ca.jacobian(q_dot, t)
    inputs = [p_r, v_r, a_r, p_c, v_c, a_c, rotation, omega, omega_dot]
    outputs = [ca.substitute(e, t, ca.SX(0)) for e in (q, q_dot, q_ddot)]
    return ca.Function('ik_derivatives', inputs, outputs)


def _random_rotation(rng):
    return rotation_from_quaternion_xyzw(rng.normal(size=4))


def _random_sample(rng, mode):
    q = np.array([rng.uniform(0.5, 5.0), rng.uniform(-np.pi, np.pi), rng.uniform(-1.3, 1.3)])
    q_dot = rng.normal(size=3)
    if mode == 'fixed':
        q_dot[0] = 0.0
    tether = TetherState(q=q, q_dot=q_dot, rotation_wr=_random_rotation(rng),
                         omega_r=rng.normal(size=3))
    platform = PlatformState(
        position_w=rng.normal(scale=2.0, size=3), rotation_wc=_random_rotation(rng),
        velocity_c=rng.normal(size=3), angular_velocity_c=rng.normal(scale=0.5, size=3),
        velocity_c_dot=rng.normal(size=3), angular_velocity_c_dot=rng.normal(size=3))
    inputs = Inputs(thrust_n=rng.uniform(0.0, 40.0),
                    torque_flu_nm=rng.normal(scale=0.5, size=3),
                    winch_force_n=rng.uniform(-20.0, 20.0))
    return tether, platform, inputs


def _relative_error(value, reference):
    value, reference = np.atleast_1d(value), np.atleast_1d(reference)
    return float(np.max(np.abs(value - reference)) / max(np.max(np.abs(reference)), 1.0))


@pytest.mark.parametrize('mode', sorted(MODES))
def test_model_symbolic_and_cartesian_plant_agree(mode):
    rng = np.random.default_rng(20240611 + sorted(MODES).index(mode))
    params = SystemParams(vehicle=VEHICLE, actuator=MODES[mode])
    symbolic = SymbolicModel(params)
    ik = _inverse_kinematics_derivatives()
    config = PlantConfig(link_model='rigid')
    worst = {'model_vs_plant_q': 0.0, 'model_vs_plant_f': 0.0, 'model_vs_winch': 0.0,
             'symbolic_vs_model_q': 0.0, 'symbolic_vs_model_f': 0.0, 'omega_dot': 0.0,
             'ik_rates': 0.0}
    for _ in range(SAMPLES):
        tether, platform, inputs = _random_sample(rng, mode)
        q_ddot_model, f_model = forward_dynamics(tether, inputs, platform, params)

        x = np.concatenate((tether.q, tether.q_dot, tether.rotation_wr.ravel(order='F'),
                            tether.omega_r))
        u = np.concatenate(([inputs.thrust_n], inputs.torque_flu_nm, [inputs.winch_force_n]))
        q_ddot_sym, f_sym = (np.asarray(v).ravel() for v in
                             symbolic.link(x, u, platform.as_vector()))

        plant = CartesianPlant.from_tether_state(params, _SnapshotPlatform(platform), config,
                                                 0.0, tether)
        state = plant.state
        a_r, omega_dot, winch_ddot, f_plant = plant.accelerations(state, inputs)
        q_ik, q_dot_ik, q_ddot_plant = (np.asarray(v).ravel() for v in ik(
            state.position_w, state.velocity_w, a_r, platform.position_w,
            platform.velocity_w, platform.acceleration_w, platform.rotation_wc,
            platform.angular_velocity_c, platform.angular_velocity_c_dot))

        # the Cartesian state reproduces q, q' (checks from_tether_state and tether_state)
        round_trip = plant.tether_state()
        worst['ik_rates'] = max(worst['ik_rates'], _relative_error(q_dot_ik, tether.q_dot),
                                _relative_error(round_trip.q_dot, tether.q_dot),
                                _relative_error(q_ik, tether.q))
        worst['model_vs_plant_q'] = max(worst['model_vs_plant_q'],
                                        _relative_error(q_ddot_plant, q_ddot_model))
        worst['model_vs_plant_f'] = max(worst['model_vs_plant_f'],
                                        _relative_error(f_plant, f_model))
        worst['model_vs_winch'] = max(worst['model_vs_winch'],
                                      _relative_error(winch_ddot, q_ddot_model[0]))
        worst['symbolic_vs_model_q'] = max(worst['symbolic_vs_model_q'],
                                           _relative_error(q_ddot_sym, q_ddot_model))
        worst['symbolic_vs_model_f'] = max(worst['symbolic_vs_model_f'],
                                           _relative_error(f_sym, f_model))
        worst['omega_dot'] = max(worst['omega_dot'], _relative_error(
            omega_dot, angular_acceleration(tether.omega_r, inputs.torque_flu_nm, params)))
    assert max(worst.values()) < RELATIVE_TOLERANCE, worst


def test_plant_q_ddot_is_sensitive_to_a_wrong_link_force():
    """The comparison can fail: perturbing f_L by 1e-6 N changes q'' far beyond the bound."""
    rng = np.random.default_rng(7)
    params = SystemParams(vehicle=VEHICLE, actuator=MODES['active'])
    tether, platform, inputs = _random_sample(rng, 'active')
    q_ddot_model, f_model = forward_dynamics(tether, inputs, platform, params)
    plant = CartesianPlant.from_tether_state(params, _SnapshotPlatform(platform),
                                             PlantConfig(), 0.0, tether)
    a_r, _, _, f_plant = plant.accelerations(plant.state, inputs)
    direction_w = (plant.state.position_w - platform.position_w) / tether.q[0]
    a_wrong = a_r - 1e-6 * direction_w / VEHICLE.mass_kg
    q_ddot = np.asarray(_inverse_kinematics_derivatives()(
        plant.state.position_w, plant.state.velocity_w, a_wrong, platform.position_w,
        platform.velocity_w, platform.acceleration_w, platform.rotation_wc,
        platform.angular_velocity_c, platform.angular_velocity_c_dot)[2]).ravel()
    assert _relative_error(f_plant, f_model) < RELATIVE_TOLERANCE
    assert _relative_error(q_ddot, q_ddot_model) > 10 * RELATIVE_TOLERANCE
