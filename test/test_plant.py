"""The Cartesian reference plant: constraint drift, energy, unilateral links, determinism."""

import numpy as np
import pytest

from tethered_uav_ros.core.errors import SingularityError
from tethered_uav_ros.core.frames import rotation_from_euler_zyx
from tethered_uav_ros.core.model import Inputs, TetherState
from tethered_uav_ros.core.params import ActuatorParams, LinkParams, SystemParams, \
    VehicleParams
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig, PlantState
from tethered_uav_ros.sim.platform_motion import ShipPlatform, StaticPlatform
from tethered_uav_ros.sim.sensors import GimbalEncoderModel, ImuModel, SensorSuite, \
    WinchEncoderModel

MASS_KG = 1.5
G = 9.80665
VEHICLE = VehicleParams(mass_kg=MASS_KG, inertia_kg_m2=((0.029, 0.0, 0.0), (0.0, 0.029, 0.0),
                                                        (0.0, 0.0, 0.055)))
LINKS = {'cable': LinkParams('cable'),
         'strut': LinkParams('strut', force_min_n=-50.0, force_max_n=0.0),
         'bar': LinkParams('bar', force_min_n=-50.0, force_max_n=50.0)}
FIXED = ActuatorParams('fixed', fixed_length_m=2.0)
SHIP = ShipPlatform([1.0, -2.0, 0.5], heave_amplitude_m=0.5, heave_frequency_rad_s=0.9,
                    roll_amplitude_rad=0.1, roll_frequency_rad_s=1.2,
                    pitch_amplitude_rad=0.05, pitch_frequency_rad_s=0.8,
                    forward_speed_m_s=1.0, yaw_rate_rad_s=0.05)
NO_INPUT = Inputs(0.0, np.zeros(3))


def _tether(q, q_dot=(0.0, 0.0, 0.0), attitude=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0)):
    return TetherState(q=q, q_dot=q_dot, rotation_wr=rotation_from_euler_zyx(*attitude),
                       omega_r=omega)


def _run(plant, inputs, steps):
    forces, errors = [], []
    for _ in range(steps):
        plant.step(inputs)
        forces.append(plant.link_force())
        errors.append(plant.constraint_error_m())
    return np.array(forces), np.array(errors)


@pytest.mark.parametrize('mode', ['passive', 'fixed'])
def test_rigid_constraint_drift_over_10_s_on_a_ship(mode):
    actuator = (FIXED if mode == 'fixed' else
                ActuatorParams('passive', inertia_kg_m2=1e-4, passive_torque_nm=-0.12))
    params = SystemParams(VEHICLE, LINKS['cable'], actuator)
    plant = CartesianPlant.from_tether_state(
        params, SHIP, PlantConfig(), 0.0,
        _tether([2.0, 0.8, 0.2], [0.0, 0.3, -0.2], (0.1, 0.2, -0.1), (0.1, -0.2, 0.05)))
    # thrust tilted by the initial attitude, 10 % above hover: the vehicle swings with the
    # heaving, rolling deck; the passive winch (6 N reel-in force, below the 5.5..9 N
    # tension) pays out, so the constraint is followed at a varying length
    inputs = Inputs(1.1 * MASS_KG * G, np.array([0.0, 0.0, 0.0]))
    _, errors = _run(plant, inputs, 10000)
    # RK4 at 1 kHz has a local error ~1e-13 m on this motion; Baumgarte (alpha = beta = 10/s)
    # keeps the drift from accumulating: measured 2e-11 .. 3e-11 m. Bound: 1e-8 m.
    assert np.max(np.abs(errors)) < 1e-8


def test_rigid_pendulum_conserves_energy():
    """Fixed-length bar, static platform, no thrust or torque: a conservative system."""
    params = SystemParams(VEHICLE, LINKS['bar'], FIXED)
    plant = CartesianPlant.from_tether_state(
        params, StaticPlatform([0.3, -0.2, 1.0]), PlantConfig(), 0.0,
        _tether([2.0, -0.5, 0.3], [0.0, 0.8, -0.5], (0.1, 0.2, -0.1), (0.5, -1.0, 2.0)))
    inertia = VEHICLE.inertia

    def energy(state):
        return (0.5 * MASS_KG * state.velocity_w @ state.velocity_w
                + MASS_KG * G * state.position_w[2] + 0.5 * state.omega_r @ inertia
                @ state.omega_r)

    e0 = energy(plant.state)
    drift = 0.0
    for _ in range(10000):
        plant.step(NO_INPUT)
        drift = max(drift, abs(energy(plant.state) - e0))
    # The swing's kinetic energy is ~2 J; RK4 at 1 kHz (local error ~(omega dt)^5) and the
    # Baumgarte terms (which only act on the ~1e-11 m drift) change the energy by ~1e-9 J
    # over 10 s (measured). Bound: 1e-7 J, i.e. 1e-8 relative to the energy scale m g l.
    assert drift < 1e-7


def _above_anchor(link, link_model='compliant', attitude=(0.0, 0.0, 0.0)):
    params = SystemParams(VEHICLE, LINKS[link], FIXED)
    return CartesianPlant.from_tether_state(params, StaticPlatform(),
                                            PlantConfig(link_model=link_model), 0.0,
                                            _tether([2.0, 0.5 * np.pi - 1e-3, 0.0],
                                                    attitude=attitude))


def test_compliant_cable_goes_slack_where_the_rigid_link_would_push():
    # vehicle above the anchor without thrust: gravity pushes it towards O_C
    rigid = _above_anchor('bar', 'rigid')
    rigid_force, _ = _run(rigid, NO_INPUT, 1)
    assert rigid_force[0] == pytest.approx(-MASS_KG * G, rel=1e-3)  # compression needed
    cable = _above_anchor('cable')
    forces, stretch = _run(cable, NO_INPUT, 200)
    assert np.all(forces == 0.0)  # exactly zero: a cable cannot push
    assert stretch[-1] < -0.1     # and the vehicle falls (0.2 s: ~0.2 m)
    # free fall: the vehicle's acceleration is -g e3 (nothing else acts)
    acceleration = cable.accelerations(cable.state, NO_INPUT)[0]
    np.testing.assert_allclose(acceleration, [0.0, 0.0, -G], atol=1e-12)


def test_compliant_strut_pushes_and_never_pulls():
    strut = _above_anchor('strut')
    forces, stretch = _run(strut, NO_INPUT, 1500)
    assert np.all(forces <= 0.0)
    # settles at the static compression m g / k (damping ratio ~0.14: decayed after 1.5 s)
    assert forces[-1] == pytest.approx(-MASS_KG * G, rel=1e-3)
    # thrust above the weight pulls the vehicle away: a strut cannot hold it
    pulled = _above_anchor('strut')
    forces, stretch = _run(pulled, Inputs(2.0 * MASS_KG * G, np.zeros(3)), 200)
    assert np.all(forces <= 0.0)
    assert np.all(forces[stretch > 0.0] == 0.0)
    assert stretch[-1] > 0.05


def test_compliant_bar_pushes_and_pulls():
    bar = _above_anchor('bar')
    forces, _ = _run(bar, NO_INPUT, 1500)
    assert forces[-1] == pytest.approx(-MASS_KG * G, rel=1e-3)
    bar = _above_anchor('bar')
    forces, _ = _run(bar, Inputs(2.0 * MASS_KG * G, np.zeros(3)), 1500)
    assert forces[-1] == pytest.approx(MASS_KG * G, rel=1e-3)


def test_compliant_and_rigid_agree_when_taut():
    """A swinging cable pendulum (always in tension) on a moving ship."""
    params = SystemParams(VEHICLE, LINKS['cable'], FIXED)
    tether = _tether([2.0, -1.2, 0.3], [0.0, 0.5, -0.3])
    rigid = CartesianPlant.from_tether_state(params, SHIP, PlantConfig(), 0.0, tether)
    compliant = CartesianPlant.from_tether_state(
        params, SHIP, PlantConfig(link_model='compliant'), 0.0, tether)
    position_gap, force_gap, force_max = 0.0, 0.0, 0.0
    for step in range(2000):
        rigid.step(NO_INPUT)
        compliant.step(NO_INPUT)
        position_gap = max(position_gap, np.linalg.norm(compliant.state.position_w
                                                        - rigid.state.position_w))
        force_rigid = rigid.link_force()
        force_max = max(force_max, abs(force_rigid))
        if step >= 1000:  # after the start-up spring transient (decays as exp(-17 t))
            force_gap = max(force_gap, abs(compliant.link_force() - force_rigid))
        assert compliant.link_force() > 0.0
    # The compliant cable stretches by f_L / k (~1e-3 m at k = 2e4 N/m); the swing then
    # differs by that order (measured: 1.2e-3 m for f_max / k = 8.5e-4 m). Bounds: positions
    # within 5 f_max / k; forces within 2 % of f_max after the transient (measured 0.03 %:
    # the stretch changes the pendulum length, hence f_L, by ~f/(k l)).
    stretch_scale = force_max / params.link.stiffness_n_m
    assert position_gap < 5.0 * stretch_scale
    assert force_gap < 0.02 * force_max


def test_runs_are_deterministic():
    def run(seed):
        params = SystemParams(VEHICLE, LINKS['cable'],
                              ActuatorParams('active', inertia_kg_m2=1e-4))
        plant = CartesianPlant.from_tether_state(
            params, SHIP, PlantConfig(link_model='compliant'), 0.0,
            _tether([2.0, 0.8, 0.2], [0.1, 0.3, -0.2], (0.1, 0.2, -0.1)))
        suite = SensorSuite([ImuModel(250.0), WinchEncoderModel(100.0, noise_std_m=1e-3),
                             GimbalEncoderModel(100.0, noise_std_rad=1e-3)],
                            np.random.default_rng(seed))

        def inputs(t):
            return Inputs(1.2 * MASS_KG * G, np.array([0.01 * np.sin(t), 0.0, 0.0]), -3.0)

        samples = []
        for _ in range(300):
            plant.step(inputs)
            for m in suite.poll(plant.t_s, plant, inputs):
                samples.append(np.hstack([np.ravel(v) for v in vars(m).values()]))
        return plant.state, np.concatenate(samples)

    (state_a, samples_a), (state_b, samples_b) = run(5), run(5)
    assert np.array_equal(state_a.position_w, state_b.position_w)
    assert np.array_equal(state_a.rotation_wr, state_b.rotation_wr)
    assert np.array_equal(samples_a, samples_b)
    assert not np.array_equal(samples_a, run(6)[1])


def test_singularities_and_invalid_states_are_reported():
    params = SystemParams(VEHICLE, LINKS['bar'], FIXED)
    plant = _above_anchor('bar', 'rigid')
    at_anchor = PlantState(0.0, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), 2.0, 0.0)
    with pytest.raises(SingularityError, match='link_length_zero'):
        plant.accelerations(at_anchor, NO_INPUT)
    with pytest.raises(ValueError, match='link_rate_m_s'):
        CartesianPlant(params, StaticPlatform(), PlantConfig(),
                       PlantState(0.0, [0.0, 0.0, 2.0], np.zeros(3), np.eye(3), np.zeros(3),
                                  2.0, 0.1))
    with pytest.raises(ValueError, match='rotation_wr'):
        PlantState(0.0, np.zeros(3), np.zeros(3), 2.0 * np.eye(3), np.zeros(3), 2.0, 0.0)
    with pytest.raises(ValueError, match='link_model'):
        PlantConfig(link_model='elastic')
    with pytest.raises(ValueError, match='dt_s'):
        PlantConfig(dt_s=0.0)
    with pytest.raises(ValueError, match='rigid link force depends on the inputs'):
        _above_anchor('bar', 'rigid').link_force()


def test_flatness_style_input_function_keeps_rk4_order():
    """Inputs as a function of time are sampled at the RK4 stages: halving dt divides the
    error by ~16 (fourth order); holding them per step would give first order."""
    params = SystemParams(VEHICLE, LINKS['bar'], FIXED)
    tether = _tether([2.0, 0.6, 0.1], [0.0, 0.2, 0.1])

    def inputs(t):
        return Inputs(MASS_KG * G * (1.2 + 0.3 * np.sin(3.0 * t)),
                      np.array([0.02 * np.cos(2.0 * t), -0.01, 0.0]))

    def final_position(dt, use_function):
        plant = CartesianPlant.from_tether_state(params, SHIP, PlantConfig(dt_s=dt), 0.0,
                                                 tether)
        for k in range(round(0.5 / dt)):
            plant.step(inputs if use_function else inputs(plant.t_s))
        return plant.state.position_w

    reference = final_position(1.25e-4, True)
    coarse = np.linalg.norm(final_position(4e-3, True) - reference)
    fine = np.linalg.norm(final_position(2e-3, True) - reference)
    held = np.linalg.norm(final_position(2e-3, False) - reference)
    assert coarse / fine > 12.0   # ~16 for fourth order
    assert held > 100.0 * fine


def test_actuator_lags_saturate_and_match_the_first_order_response():
    from tethered_uav_ros.sim.actuators import RotorActuators, WinchActuator
    rotors = RotorActuators(0.02, VEHICLE, torque_limit_nm=(0.5, 0.5, 0.2),
                            initial=Inputs(VEHICLE.thrust_min_n, np.zeros(3)))
    command = Inputs(20.0, np.array([0.3, -1.0, 0.1]), winch_force_n=-4.0)
    for _ in range(20):  # one time constant at 1 kHz: 1 - 1/e of the (clipped) step
        applied = rotors.update(1e-3, command)
    step = 20.0 - VEHICLE.thrust_min_n
    assert applied.thrust_n == pytest.approx(VEHICLE.thrust_min_n + step * (1 - np.exp(-1)),
                                             rel=1e-12)
    np.testing.assert_allclose(applied.torque_flu_nm, np.array([0.3, -0.5, 0.1])
                               * (1 - np.exp(-1)), rtol=1e-12)
    assert applied.winch_force_n == -4.0
    for _ in range(2000):
        applied = rotors.update(1e-3, Inputs(1e3, np.zeros(3)))
    assert applied.thrust_n == pytest.approx(VEHICLE.thrust_max_n, abs=1e-9)
    winch = WinchActuator(0.0, ActuatorParams(max_torque_nm=0.5, radius_m=0.02))
    assert winch.update(1e-3, 100.0) == 25.0  # no lag, clipped to max_torque / r_W


def test_rate_loop_is_a_pid_on_the_rate_error():
    from tethered_uav_ros.sim.actuators import RateLoop, RateLoopGains
    gains = RateLoopGains(kp=(2.0, 2.0, 1.0), ki=(10.0, 10.0, 5.0), kd=(0.1, 0.1, 0.0),
                          integrator_limit=(0.05, 0.05, 0.05))
    loop = RateLoop(gains)
    first = loop.torque([1.0, 0.0, 0.0], [0.0, 0.0, 0.0], 1e-3)
    np.testing.assert_allclose(first, [2.0, 0.0, 0.0])  # P only; no D kick on the first call
    second = loop.torque([1.0, 0.0, 0.0], [0.0, 0.1, 0.0], 1e-3)
    # P on the error, I after one step (10 * 1 * 1e-3), D on the measured rate change
    np.testing.assert_allclose(second, [2.0 + 0.01, -0.2 - 0.1 * 0.1 / 1e-3, 0.0])
    for _ in range(1000):
        out = loop.torque([1.0, 0.0, 0.0], [0.0, 0.1, 0.0], 1e-3)
    assert out[0] == pytest.approx(2.0 + 0.05)  # integrator clamped
    scaled = RateLoop(gains, inertia_kg_m2=VEHICLE.inertia)
    np.testing.assert_allclose(scaled.torque([0.0, 0.0, 1.0], np.zeros(3), 1e-3),
                               VEHICLE.inertia @ [0.0, 0.0, 1.0])


class _SingleTimeMotion:
    """SHIP without ``world_kinematics_many``: the plant evaluates it one time at a time."""

    def state(self, t_s):
        return SHIP.state(t_s)

    def world_kinematics(self, t_s):
        return SHIP.world_kinematics(t_s)


def _numpy_rk4_step(plant, inputs):
    """The plant's RK4 step written on arrays, one platform evaluation per stage (reference)."""
    h, t = plant.config.dt_s, plant.t_s
    u = (inputs.thrust_n, *inputs.torque_flu_nm.tolist(), inputs.winch_force_n)
    x = plant._x

    def f(s, y):
        kinematics = np.concatenate(SHIP.world_kinematics(s)).tolist()
        return np.array(plant._derivative(kinematics, y.tolist(), u)[0])
    k1 = f(t, x)
    k2 = f(t + 0.5 * h, x + (0.5 * h) * k1)
    k3 = f(t + 0.5 * h, x + (0.5 * h) * k2)
    k4 = f(plant._t0 + (plant._steps + 1) * h, x + h * k3)
    x = x + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    rotation = x[6:15].reshape(3, 3)
    x[6:15] = (rotation @ (1.5 * np.eye(3) - 0.5 * rotation.T @ rotation)).ravel()
    return x


@pytest.mark.parametrize('link_model', ['rigid', 'compliant'])
def test_batched_platform_and_list_arithmetic_give_bit_identical_trajectories(link_model):
    # The plant evaluates the platform for 64 steps per call and does RK4 on lists of floats;
    # both must reproduce the one-time-at-a-time, array-based step bit for bit over a run
    # that crosses several prefetch batches (200 steps) and a reset at an off-grid time.
    params = SystemParams(VEHICLE, LINKS['bar'], ActuatorParams(inertia_kg_m2=1e-4))
    config = PlantConfig(dt_s=2e-3, link_model=link_model)
    start = _tether([2.0, 0.8, 0.2], [0.1, 0.3, -0.2], (0.1, 0.2, -0.1), (0.1, -0.2, 0.05))
    fast = CartesianPlant.from_tether_state(params, SHIP, config, 0.3, start)
    single = CartesianPlant.from_tether_state(params, _SingleTimeMotion(), config, 0.3, start)
    rng = np.random.default_rng(4)
    for index in range(200):
        inputs = Inputs(MASS_KG * G + rng.normal(), rng.normal(scale=0.01, size=3),
                        rng.normal())
        if index == 120:
            state = fast.state
            moved = PlantState(t_s=state.t_s + 1.234567e-4, position_w=state.position_w,
                               velocity_w=state.velocity_w, rotation_wr=state.rotation_wr,
                               omega_r=state.omega_r, link_length_m=state.link_length_m,
                               link_rate_m_s=state.link_rate_m_s)
            fast.reset(moved)
            single.reset(moved)
        reference = _numpy_rk4_step(single, inputs)
        fast.step(inputs)
        single.step(inputs)
        assert np.array_equal(single._x, reference)
        assert np.array_equal(fast._x, single._x)
    assert np.array_equal(fast.accelerations(fast.state, inputs)[0],
                          single.accelerations(single.state, inputs)[0])


def test_rotor_lag_on_floats_equals_the_array_formula():
    from tethered_uav_ros.sim.actuators import RotorActuators
    limit = np.array([0.5, 0.5, 0.2])
    rotors = RotorActuators(0.03, VEHICLE, torque_limit_nm=limit)
    torque = np.zeros(3)
    gain = -np.expm1(-2e-3 / 0.03)
    rng = np.random.default_rng(11)
    for _ in range(100):
        command = rng.normal(scale=0.4, size=3)
        applied = rotors.update(2e-3, Inputs(10.0, command, 1.5))
        torque = torque + gain * (np.clip(command, -limit, limit) - torque)
        assert np.array_equal(applied.torque_flu_nm, torque)
        assert isinstance(applied.thrust_n, float) and applied.winch_force_n == 1.5
