"""Flatness round trip through the independent plant.

The criterion of docs/conventions_and_model.md, section 7.

For each flat output and link type, the nominal inputs of the flatness map, fed open loop to
the Cartesian plant (rigid link, RK4 at 1 kHz, inputs evaluated at every RK4 stage), must
reproduce the flat outputs over 0.5 s within 1e-6. The map is exact (CasADi jet) and RK4's
local error is O(dt^5) ~ 1e-15 per step on these smooth references, so the bound leaves room
for the open-loop error growth of the unstable dynamics over 0.5 s but would catch any
modelling mismatch (a wrong sign or term gives errors of 1e-3 or more within 0.1 s).
"""

import dataclasses

import numpy as np
import pytest

from tethered_uav_ros.core import trajectories as tr
from tethered_uav_ros.core.flatness import FlatnessMap, flat_outputs_from_trajectory
from tethered_uav_ros.core.frames import yaw_from_rotation
from tethered_uav_ros.core.params import LinkParams, config_path, load_system_params
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig
from tethered_uav_ros.sim.platform_motion import ShipPlatform, StaticPlatform

DT_S = 1e-3
HORIZON_S = 0.5
TOLERANCE = 1e-6

SHIP = dict(heave_amplitude_m=0.3, heave_frequency_rad_s=1.1, roll_amplitude_rad=0.08,
            roll_frequency_rad_s=0.9, pitch_amplitude_rad=0.05, pitch_frequency_rad_s=0.7,
            forward_speed_m_s=1.0, yaw_rate_rad_s=0.05)

#: Force references matching each link type: a cable in tension, a strut in compression and
#: a bar crossing from tension to compression within the horizon.
FORCE = {'cable': (3.0, 1.0), 'strut': (-5.0, 1.0), 'bar': (0.5, 3.0)}
#: Thrust-angle references: tilting away from the anchor pulls (cable), towards it pushes.
ANGLE = {'cable': (0.3, 0.05), 'strut': (-0.3, 0.05), 'bar': (0.0, 0.2)}


def system(config, link_type):
    params = load_system_params(config_path(config))
    bounds = {'cable': (1.0, 30.0), 'strut': (-25.0, -0.5), 'bar': (-20.0, 20.0)}[link_type]
    link = LinkParams(link_type, *bounds)
    return dataclasses.replace(params, link=link)


def sinusoids(names, offsets, amplitudes):
    n = len(names)
    return tr.Sinusoid(names, offset=offsets, amplitude=amplitudes,
                       frequency_hz=np.linspace(0.6, 1.3, n), phase_rad=np.linspace(0.2, 1.5, n))


def thrust_angle(rotation_wr, direction_w):
    """theta_A of (4.24)-(4.26) in FLU (docs/conventions_and_model.md, section 3)."""
    z_l = np.array([0.0, 0.0, 1.0])
    y_l = np.cross(z_l, direction_w)
    y_l /= np.linalg.norm(y_l)
    x_l = np.cross(y_l, z_l)
    t = rotation_wr[:, 2]
    return np.arctan2(x_l @ t, z_l @ t)


def fly_open_loop(params, output, reference, platform, fixed_length=None):
    """Feed the nominal inputs to the plant; return the worst error of every output."""
    flatness = FlatnessMap(params, output)

    def nominal(t):
        return flatness.evaluate(flat_outputs_from_trajectory(reference, t, fixed_length),
                                 platform.state(t))

    plant = CartesianPlant.from_tether_state(params, platform, PlantConfig(dt_s=DT_S), 0.0,
                                             nominal(0.0).state)
    errors = {}

    def record(name, value):
        errors[name] = max(errors.get(name, 0.0), abs(value))

    for _ in range(int(round(HORIZON_S / DT_S))):
        plant.step(lambda t: nominal(t).inputs)
        t = plant.t_s
        point = nominal(t)
        state = plant.tether_state()
        for index, name in enumerate(('l', 'phi', 'delta')):
            record(name, state.q[index] - point.state.q[index])
        force = plant.link_force(point.inputs)
        if output in ('a', 'fixed', 'b', 'c', 'planar'):
            record('f_L', force - point.link_force)
        if output != 'planar':
            yaw_error = yaw_from_rotation(state.rotation_wr) - yaw_from_rotation(
                point.state.rotation_wr)
            record('psi', np.angle(np.exp(1j * yaw_error)))
        if output in ('b', 'planar'):
            direction = platform.state(t).rotation_wc @ np.array(
                [np.cos(state.q[2]) * np.cos(state.q[1]), -np.sin(state.q[2]),
                 np.cos(state.q[2]) * np.sin(state.q[1])])
            record('theta_A', thrust_angle(state.rotation_wr, direction) - point.thrust_angle)
    return errors


@pytest.mark.parametrize('link_type', ['cable', 'strut', 'bar'])
def test_round_trip_ya_active(link_type):
    params = system('cable', link_type)
    reference = sinusoids(('link_length', 'elevation', 'azimuth', 'link_force', 'yaw'),
                          [2.0, 1.0, 0.1, FORCE[link_type][0], 0.3],
                          [0.2, 0.1, 0.1, FORCE[link_type][1], 0.2])
    errors = fly_open_loop(params, 'a', reference, ShipPlatform(**SHIP))
    assert max(errors.values()) < TOLERANCE, errors


@pytest.mark.parametrize('link_type', ['cable', 'strut', 'bar'])
def test_round_trip_yb_active(link_type):
    params = system('cable', link_type)
    reference = sinusoids(('link_length', 'elevation', 'azimuth', 'thrust_angle', 'yaw'),
                          [2.0, 1.0, 0.1, ANGLE[link_type][0], 0.3],
                          [0.2, 0.1, 0.1, ANGLE[link_type][1], 0.2])
    errors = fly_open_loop(params, 'b', reference, ShipPlatform(**SHIP))
    assert max(errors.values()) < TOLERANCE, errors


def test_round_trip_yc_passive_leash():
    params = load_system_params(config_path('passive_leash'))
    reference = sinusoids(('link_length', 'elevation', 'azimuth', 'yaw'),
                          [2.0, 1.0, 0.1, 0.3], [0.2, 0.1, 0.1, 0.2])
    errors = fly_open_loop(params, 'c', reference, ShipPlatform(**SHIP))
    assert max(errors.values()) < TOLERANCE, errors


@pytest.mark.parametrize('link_type', ['cable', 'strut', 'bar'])
def test_round_trip_fixed_length(link_type):
    params = system('fixed_cable', link_type)
    reference = sinusoids(('elevation', 'azimuth', 'link_force', 'yaw'),
                          [1.0, 0.1, FORCE[link_type][0], 0.3],
                          [0.1, 0.1, FORCE[link_type][1], 0.2])
    errors = fly_open_loop(params, 'fixed', reference, ShipPlatform(**SHIP),
                           fixed_length=params.actuator.fixed_length_m)
    assert max(errors.values()) < TOLERANCE, errors


def test_round_trip_planar():
    params = load_system_params(config_path('planar_imu_only'))
    reference = sinusoids(('elevation', 'thrust_angle'), [0.9, 0.25], [0.1, 0.05])
    errors = fly_open_loop(params, 'planar', reference, StaticPlatform(),
                           fixed_length=params.actuator.fixed_length_m)
    assert max(errors.values()) < TOLERANCE, errors


def test_round_trip_detects_a_model_mismatch():
    """The check can fail: a 2 % mass error in the map breaks the 1e-6 bound at once."""
    params = system('cable', 'cable')
    heavier = dataclasses.replace(params, vehicle=dataclasses.replace(
        params.vehicle, mass_kg=params.vehicle.mass_kg * 1.02))
    reference = sinusoids(('link_length', 'elevation', 'azimuth', 'link_force', 'yaw'),
                          [2.0, 1.0, 0.1, 3.0, 0.3], [0.2, 0.1, 0.1, 1.0, 0.2])
    flatness = FlatnessMap(heavier, 'a')
    platform = ShipPlatform(**SHIP)

    def nominal(t):
        return flatness.evaluate(flat_outputs_from_trajectory(reference, t), platform.state(t))

    plant = CartesianPlant.from_tether_state(params, platform, PlantConfig(dt_s=DT_S), 0.0,
                                             nominal(0.0).state)
    for _ in range(100):
        plant.step(lambda t: nominal(t).inputs)
    error = np.abs(plant.tether_state().q - nominal(plant.t_s).state.q).max()
    assert error > 100 * TOLERANCE
