"""Contact of the landing gear with the platform's surface (``sim/contact.py``).

Closed-form checks at the simulator's real-time step (RK4, 2 ms): a resting vehicle stays
at rest, friction holds below the friction angle ``atan(mu)`` and lets the vehicle slide
above it with the Coulomb acceleration ``g (sin a - mu cos a)``, a bounce loses energy, and
the truth accessor of the simulator core reports the forces.
"""

import math
import socket

import numpy as np
import pytest

from tethered_uav_ros.core.frames import rot_y
from tethered_uav_ros.core.model import Inputs
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.sim.contact import ContactParams, ContactPhase, resting_pose
from tethered_uav_ros.sim.hil import HilConfig, HilSimulator, PlatformSpec
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig, PlantState
from tethered_uav_ros.sim.platform_motion import ShipPlatform, StaticPlatform

PARAMS = load_system_params(config_path('cable'))
MASS, G = PARAMS.vehicle.mass_kg, PARAMS.gravity_m_s2
DT_S = 2e-3  # the real-time simulator's step (config/*.yaml, sim.dt_s)
IDLE = Inputs(0.0, np.zeros(3), 0.0)
ROLLING_DECK = dict(heave_amplitude_m=0.3, heave_frequency_rad_s=0.8, roll_amplitude_rad=0.1,
                    roll_frequency_rad_s=0.6, pitch_amplitude_rad=0.05,
                    pitch_frequency_rad_s=0.5)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', 0))
        return int(sock.getsockname()[1])


def _standing(platform, contact, xy=(1.0, 0.0), t_s=0.0, slack_m=0.0):
    """A plant with the vehicle standing on the surface; the cable ``slack_m`` longer."""
    state = platform.state(t_s)
    position, velocity, rotation, omega = resting_pose(PARAMS, contact, state, xy)
    length = float(np.linalg.norm(position - state.position_w)) + slack_m
    initial = PlantState(t_s, position, velocity, rotation, omega, length, 0.0)
    return CartesianPlant(PARAMS, platform, PlantConfig(dt_s=DT_S, link_model='compliant'),
                          initial, contact)


def _position_c(plant):
    """The vehicle's position in F_C [m] (relative to the possibly moving deck)."""
    platform = plant.platform.state(plant.t_s)
    return platform.rotation_wc.T @ (plant.state.position_w - platform.position_w)


def _steps(seconds):
    return int(round(seconds / DT_S))


@pytest.mark.parametrize('name, platform', [
    ('flat', StaticPlatform()),
    ('slope 25 deg', StaticPlatform(rotation_wc=rot_y(math.radians(25.0)))),
    ('rolling deck', ShipPlatform(**ROLLING_DECK)),
])
def test_a_resting_vehicle_stays_at_rest_for_10_s(name, platform):
    contact = ContactParams(friction_coefficient=0.6)
    plant = _standing(platform, contact)
    for _ in range(_steps(1.0)):  # the static deflection settles (stiffest mode 250 rad/s)
        plant.step(IDLE)
    start = _position_c(plant)
    worst = 0.0
    for _ in range(_steps(10.0)):
        plant.step(IDLE)
        worst = max(worst, float(np.linalg.norm(_position_c(plant) - start)))
    state = plant.contact_state()
    assert state.phase == ContactPhase.RESTING
    # Sticking feet only deflect elastically: mu F_n / k_t = 0.6 * 3.7 / 2e4 = 0.1 mm per
    # foot at most; the deck's accelerations (0.19 m/s^2 heave, 0.04 rad/s^2 roll) load them
    # far below that. Measured 0 (static), 4e-5 m (deck). Bound: 0.1 mm, no drift.
    assert worst < 1e-4, f'{name}: moved {worst:.2e} m relative to the surface'
    # The surface carries the weight's normal component (the cable is slack-free at 0 N).
    normal = MASS * G * platform.state(plant.t_s).rotation_wc[2, 2]
    assert state.normal_force_n == pytest.approx(normal, rel=0.05)


def _slide_on_slope(slope_deg, mu, seconds=2.0):
    contact = ContactParams(friction_coefficient=mu)
    # The cable 5 m slack (vehicle downhill of the anchor): it stays slack while sliding.
    plant = _standing(StaticPlatform(rotation_wc=rot_y(math.radians(slope_deg))), contact,
                      xy=(1.0, 0.0), slack_m=5.0)
    start = _position_c(plant)
    for _ in range(_steps(seconds)):
        plant.step(IDLE)
    return plant, _position_c(plant) - start


def test_friction_holds_below_the_friction_angle():
    mu = 0.6  # friction angle atan(0.6) = 31.0 deg
    plant, moved = _slide_on_slope(28.0, mu)
    # Measured 2.6e-4 m: the initial settling (static deflection, elastic loading of the
    # stick points at the start); nothing after.
    assert np.linalg.norm(moved) < 5e-4
    assert plant.contact_state().phase == ContactPhase.RESTING


def test_friction_slides_above_the_friction_angle_at_the_coulomb_acceleration():
    mu, slope_deg = 0.6, 34.0
    contact = ContactParams(friction_coefficient=mu)
    plant = _standing(StaticPlatform(rotation_wc=rot_y(math.radians(slope_deg))), contact,
                      xy=(1.0, 0.0), slack_m=5.0)
    samples = []
    for t_end in (0.5, 1.25, 2.0):
        while plant.t_s < t_end - 1e-9:
            plant.step(IDLE)
        samples.append(_position_c(plant))
    x0, x1, x2 = samples
    # The second difference of a uniformly accelerated motion is exact: a = (x2 - 2 x1 + x0)
    # / 0.75^2. Downhill is +x_C; no lateral motion.
    acceleration = (x2[0] - 2.0 * x1[0] + x0[0]) / 0.75 ** 2
    alpha = math.radians(slope_deg)
    expected = G * (math.sin(alpha) - mu * math.cos(alpha))
    # Measured within 0.1 %; 1 % bound.
    assert acceleration == pytest.approx(expected, rel=0.01)
    assert abs(x2[1]) < 1e-6
    assert plant.contact_state().phase == ContactPhase.SLIDING


def _mechanical_energy(plant):
    state = plant.state
    inertia = PARAMS.vehicle.inertia
    return (0.5 * MASS * float(state.velocity_w @ state.velocity_w)
            + 0.5 * float(state.omega_r @ inertia @ state.omega_r)
            + MASS * G * float(state.position_w[2]))


def test_energy_does_not_grow_in_a_bounce():
    contact = ContactParams(normal_damping_n_s_m=10.0)  # a lively gear: several bounces
    platform = StaticPlatform()
    plant = _standing(platform, contact, slack_m=1.0)
    # Lift it 0.3 m, tilted 10 deg so that the feet strike one after the other, and drop.
    state = plant.state
    tilt = rot_y(math.radians(10.0))
    plant.reset(PlantState(0.0, state.position_w + [0.0, 0.0, 0.3], np.zeros(3),
                           state.rotation_wr @ tilt, np.array([0.3, -0.2, 0.1]),
                           state.link_length_m, 0.0))
    energies, airborne = [], []
    for _ in range(_steps(3.0)):
        plant.step(IDLE)
        energies.append(_mechanical_energy(plant))
        airborne.append(plant.contact_state().phase == ContactPhase.AIRBORNE)
    energies, airborne = np.array(energies), np.array(airborne)
    # Flights: maximal runs of airborne samples. In each, energy is conserved (RK4's error
    # on a free body is ~1e-12 J); across each contact it must not grow.
    starts = np.flatnonzero(airborne[1:] & ~airborne[:-1]) + 1
    ends = np.flatnonzero(airborne[:-1] & ~airborne[1:])
    flights = [(0, ends[0])] + [(s, e) for s, e in zip(starts, ends[1:]) if e > s]
    assert len(flights) >= 3, 'expected at least two bounces'
    levels = [energies[s:e + 1].mean() for s, e in flights]
    for s, e in flights:
        assert np.ptp(energies[s:e + 1]) < 1e-9
    # Each contact dissipates (the gear's damper and friction): strictly, by more than the
    # integration error.
    assert np.all(np.diff(levels) < -1e-6), levels
    assert plant.contact_state().touchdowns >= 6


def test_contact_is_exactly_absent_out_of_reach():
    contact = ContactParams()
    platform = StaticPlatform()
    plant = _standing(platform, contact)
    state = plant.state
    lifted = PlantState(0.0, state.position_w + [0.0, 0.0, 1.0], np.zeros(3),
                        state.rotation_wr, np.zeros(3), state.link_length_m + 0.5, 0.0)
    bare = CartesianPlant(PARAMS, platform, PlantConfig(dt_s=DT_S, link_model='compliant'),
                          lifted)
    plant.reset(lifted)
    inputs = Inputs(MASS * G * 0.9, np.array([0.01, -0.02, 0.0]), 0.0)
    for _ in range(200):
        a, b = plant.step(inputs), bare.step(inputs)
    # The same floating-point operations: bit-identical.
    assert np.array_equal(a.position_w, b.position_w)
    assert np.array_equal(a.rotation_wr, b.rotation_wr)


def test_the_simulator_core_starts_on_the_deck_and_reports_the_true_contact():
    config = HilConfig(dt_s=DT_S, contact=ContactParams(), start_on_platform=True,
                       platform=PlatformSpec(kind='static', slope_rad=math.radians(20.0)),
                       initial_link_length_m=1.0, px4_listen_port=_free_udp_port(),
                       px4_remote_port=_free_udp_port(),
                       winch_port=0, gimbal_port=0)
    simulator = HilSimulator(PARAMS, config)
    try:
        for _ in range(_steps(1.0)):
            simulator.step()
        truth = simulator.truth()
        contact = simulator.contact_truth()
    finally:
        simulator.close()
    assert truth.released and not truth.armed
    assert contact is not None and contact.phase == ContactPhase.RESTING
    assert truth.contact.normal_force_n == pytest.approx(contact.normal_force_n)
    assert contact.normal_force_n == pytest.approx(MASS * G * math.cos(math.radians(20.0)),
                                                   rel=0.05)
    # The friction holds the along-slope component: total force balances the weight.
    assert np.allclose(contact.force_w, [0.0, 0.0, MASS * G], atol=0.05 * MASS * G)


def test_start_on_platform_needs_a_landing_gear():
    with pytest.raises(ValueError, match='initial.on_platform'):
        HilConfig(start_on_platform=True)
