"""Observers of Table 4.6 on the simulator's Cartesian plant with its sensor models.

The plant (sim.plant, rigid link) is independent of the model (4.10) the observers use. The
vehicle is kept on a moving reference by a hand-written hierarchical PD on the true state
(``q''* = q''_d + 4 (q'_d - q') + 4 (q_d - q)``, thrust vector from the W model, attitude
PD), i.e. open loop with respect to the observer. All runs are seeded. The general
observer's model runs as compiled generated code whenever this machine has a C compiler.
"""

import math
import shutil

import numpy as np
import pytest

from tethered_uav_ros.core.frames import (
    E3, link_direction, rot_y, rotation_from_thrust_axis_and_yaw, vee, wrap_angle)
from tethered_uav_ros.core.measurements import (GimbalMeasurement, ImuMeasurement,
                                                LinkLengthMeasurement)
from tethered_uav_ros.core.model import Inputs, TetherState, link_jacobian, link_jacobian_dot
from tethered_uav_ros.core.params import config_path, load_system_params
from tethered_uav_ros.estimation.attitude import AttitudeFilterConfig, so3_exp, triad
from tethered_uav_ros.estimation.base import StateEstimator
from tethered_uav_ros.estimation.hgo import (
    ChainHighGainObserver, GeneralObserver, GeneralObserverConfig)
from tethered_uav_ros.estimation.planar import PlanarObserver, PlanarObserverConfig
from tethered_uav_ros.sim.plant import CartesianPlant, PlantConfig
from tethered_uav_ros.sim.platform_motion import StaticPlatform
from tethered_uav_ros.sim.sensors import (
    GimbalEncoderModel, ImuModel, SensorSuite, WinchEncoderModel)

DT_SIM_S = 0.002
EXPECTED_BACKEND = ('compiled' if any(shutil.which(cc) for cc in ('cc', 'gcc', 'clang'))
                    else 'interpreted')
# Reference q_d(t) = centre + amplitude sin(rate t): the elevation is never constant.
REF_CENTRE = np.array([2.0, 0.6, 0.0])
REF_AMPLITUDE = np.array([0.2, 0.15, 0.2])
REF_RATE = np.array([0.2, 1.1, 0.9])
# Datasheet-like IMU (TDK ICM-42688-P): accel noise density 70 ug/sqrt(Hz) = 6.9e-4
# m/s^2/sqrt(Hz), gyro 2.8 mdps/sqrt(Hz) = 4.9e-5 rad/s/sqrt(Hz), gyro bias of the order of
# its +-0.5 dps offset; magnetometer 0.3 uT rms at 250 Hz (IST8310 class, assumed).
NOISY_IMU = dict(accel_noise_density_m_s2_rt_hz=6.9e-4, gyro_noise_density_rad_s_rt_hz=4.9e-5,
                 gyro_bias_flu_rad_s=(0.005, -0.008, 0.003), mag_noise_density_t_rt_hz=2e-8)
IDEAL_IMU = dict(accel_noise_density_m_s2_rt_hz=0.0, gyro_noise_density_rad_s_rt_hz=0.0,
                 accel_bias_random_walk_m_s3_rt_hz=0.0, gyro_bias_random_walk_rad_s2_rt_hz=0.0,
                 mag_noise_density_t_rt_hz=0.0)


def _reference(t):
    s, c = np.sin(REF_RATE * t), np.cos(REF_RATE * t)
    return (REF_CENTRE + REF_AMPLITUDE * s, REF_AMPLITUDE * REF_RATE * c,
            -REF_AMPLITUDE * REF_RATE ** 2 * s)


def _thrust_vector_w(params, state, q_ddot, force_n):
    """``m p_R'' + m g e3 + f_L d_W`` (4.5) with a static platform: the required thrust."""
    m, q = params.vehicle.mass_kg, state.q
    acceleration = link_jacobian_dot(q, state.q_dot) @ state.q_dot + link_jacobian(q) @ q_ddot
    return m * acceleration + m * params.gravity_m_s2 * E3 + force_n * link_direction(q[1], q[2])


def _controller(params, state, t, force_n):
    q_d, q_d1, q_d2 = _reference(t)
    q_ddot = q_d2 + 4.0 * (q_d1 - state.q_dot) + 4.0 * (q_d - state.q)
    thrust = _thrust_vector_w(params, state, q_ddot, force_n)
    thrust_n = float(np.linalg.norm(thrust))
    r_d = rotation_from_thrust_axis_and_yaw(thrust / thrust_n, 0.0)
    r = state.rotation_wr
    e_r = 0.5 * vee(r_d.T @ r - r.T @ r_d)
    inertia = params.vehicle.inertia
    torque = inertia @ (-150.0 * e_r - 25.0 * state.omega_r) + np.cross(
        state.omega_r, inertia @ state.omega_r)
    return Inputs(thrust_n, torque, params.actuator.jbar_kg * q_ddot[0] - force_n)


def _angle(r):
    return math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(r) - 1.0))))


def run_general(config_name, force=lambda t: 5.0, duration_s=4.0, observer_config=None,
                attitude_error_rad=0.0, rate_error=0.0, noisy=False, seed=7):
    """Simulate; return (times, attitude error, q error, q' error, f_L error, health list)."""
    params = load_system_params(config_path(config_name))
    q0, q0_dot, _ = _reference(0.0)
    start = TetherState(q=q0, q_dot=q0_dot, rotation_wr=np.eye(3), omega_r=np.zeros(3))
    thrust = _thrust_vector_w(params, start, np.zeros(3), force(0.0))
    start = TetherState(q=q0, q_dot=q0_dot, omega_r=np.zeros(3),
                        rotation_wr=rotation_from_thrust_axis_and_yaw(
                            thrust / np.linalg.norm(thrust), 0.0))
    plant = CartesianPlant.from_tether_state(params, StaticPlatform(), PlantConfig(DT_SIM_S),
                                             0.0, start)
    if noisy:
        models = [ImuModel(250.0, **NOISY_IMU), WinchEncoderModel(100.0, 1e-4, 1e-4),
                  GimbalEncoderModel(100.0, noise_std_rad=1e-4)]
    else:
        models = [ImuModel(250.0, **IDEAL_IMU), WinchEncoderModel(100.0, 1e-9),
                  GimbalEncoderModel(100.0, 1e-9)]
    suite = SensorSuite(models, np.random.default_rng(seed))
    observer = GeneralObserver(params, observer_config or GeneralObserverConfig())
    assert isinstance(observer, StateEstimator)
    assert observer.backend == EXPECTED_BACKEND, observer.backend_reason
    axis = np.array([1.0, 1.0, 0.3]) / np.linalg.norm([1.0, 1.0, 0.3])
    observer.initialize(0.0, TetherState(
        q=q0, q_dot=q0_dot + rate_error, omega_r=np.zeros(3),
        rotation_wr=start.rotation_wr @ so3_exp(attitude_error_rad * axis)))
    log = []
    for _ in range(int(round(duration_s / DT_SIM_S))):
        t, truth = plant.t_s, plant.tether_state()
        inputs = _controller(params, truth, t, force(t))
        observer.set_inputs(t, inputs.thrust_n, 0.0, inputs.winch_force_n)
        for meas in suite.poll(t, plant, inputs):
            if isinstance(meas, ImuMeasurement):
                observer.update_imu(meas)
            elif isinstance(meas, LinkLengthMeasurement):
                observer.update_link_length(meas)
            elif isinstance(meas, GimbalMeasurement):
                observer.update_gimbal(meas)
        est = observer.estimate(t)
        log.append((t, _angle(est.state.rotation_wr.T @ truth.rotation_wr),
                    est.state.q - truth.q, est.state.q_dot - truth.q_dot,
                    est.link_force_n - plant.link_force(inputs), est.health))
        plant.step(inputs)
    times = np.array([row[0] for row in log])
    return (times, np.array([row[1] for row in log]), np.array([row[2] for row in log]),
            np.array([row[3] for row in log]), np.array([row[4] for row in log]),
            [row[5] for row in log])


def test_general_converges_from_attitude_and_rate_errors():
    times, att, q_err, rate_err, force_err, health = run_general(
        'cable', attitude_error_rad=math.radians(30.0), rate_error=1.0)
    late = times > 3.5
    # Attitude: the filter's double pole at -k_P/2 = -2 1/s gives (1 + 2t) exp(-2t) of
    # 0.52 rad at t = 3.5 s ~ 4e-3 rad (the bias estimate unwinds); measured ~1e-3.
    assert att[late].max() < 5e-3
    # The HGO's rate error follows the attitude error through sigma: e2 ~ alpha_1 eps
    # dsigma/alpha_2 with dsigma ~ f_R/(m l) * attitude error ~ 5 rad/s^2 per rad.
    assert np.abs(rate_err[late]).max() < 5e-3
    assert np.abs(q_err[late]).max() < 1e-3
    assert np.abs(force_err[late]).max() < 0.05
    assert health[-1].converged and not health[-1].prediction_only
    assert not health[0].converged


def _settling_time(times, errors, threshold):
    above = np.nonzero(np.abs(errors).max(axis=1) >= threshold)[0]
    return times[above[-1] + 1] if above.size else times[0]


def test_rate_errors_decay_at_the_rate_set_by_eps():
    settle = {}
    for eps in (0.02, 0.05):
        times, _, _, rate_err, _, _ = run_general(
            'cable', duration_s=1.0, rate_error=1.0,
            observer_config=GeneralObserverConfig(eps_s=eps))
        settle[eps] = _settling_time(times, rate_err, 0.01)
        # alphas (2, 1): double eigenvalue -1/eps, e2(t) = (1 + t/eps) exp(-t/eps) from
        # e2(0) = 1 (q measured), which falls below 0.01 at t = 6.6 eps. The encoders'
        # 10 ms sampling and the model floor (~2e-4 rad/s) allow 4..10 eps.
        assert 4.0 * eps < settle[eps] < 10.0 * eps, (eps, settle[eps])
    # The time scales with eps (ratio 2.5 expected).
    assert 2.0 < settle[0.05] / settle[0.02] < 3.2


def test_noise_gives_bounded_steady_errors():
    config = GeneralObserverConfig(eps_s=0.1, eps_transient_s=0.02, gain_switch_time_s=0.5)
    times, att, q_err, rate_err, force_err, _ = run_general(
        'cable', duration_s=5.0, observer_config=config, noisy=True,
        attitude_error_rad=math.radians(10.0), rate_error=0.5)
    late = times > 3.0
    print(f'noisy steady state (t > 3 s): attitude max {att[late].max():.2e} rad, '
          f'q max {np.abs(q_err[late]).max(axis=0)}, q\' rms {rate_err[late].std(axis=0)}, '
          f'f_L rms {force_err[late].std():.3f} N')
    # Bounds about 3x the seeded run's values: the TRIAD noise (accel 0.011 m/s^2 rms
    # times m / |f_L| ~ 3e-3 rad per sample) low-passed by k_P = 4 1/s; encoder noise 1e-4
    # differentiated by the eps = 0.1 s HGO.
    assert att[late].max() < 1e-2
    assert np.abs(q_err[late]).max() < 2e-3
    assert np.abs(rate_err[late]).max() < 0.05
    assert np.abs(force_err[late]).max() < 1.0


@pytest.mark.parametrize('config_name', ['strut', 'bar'])
def test_compression_gives_the_right_attitude(config_name):
    times, att, _, rate_err, force_err, health = run_general(
        config_name, force=lambda t: -5.0, duration_s=4.0,
        attitude_error_rad=math.radians(20.0))
    # As in the cable case: the filter's (1 + 2t) exp(-2t) tail from 0.35 rad.
    late = times > 3.5
    assert att[late].max() < 5e-3
    assert np.abs(rate_err[late]).max() < 5e-3
    assert np.abs(force_err[late]).max() < 0.05
    assert health[-1].eta_sign == -1


def _bar_force(t):
    """+4 N, then a smooth passage to -4 N over 1.5 s starting at t = 1 s."""
    s = min(max((t - 1.0) / 1.5, 0.0), 1.0)
    return 4.0 * math.cos(math.pi * s)


def test_bar_force_crossing_zero_is_survived():
    times, att, _, rate_err, _, health = run_general('bar', force=_bar_force, duration_s=4.0)
    predicted = np.array([h.prediction_only for h in health])
    crossing = (times > 1.0) & (times < 2.5)
    # |f_L| < 0.5 N for ~0.08 s around t = 1.75 s: the attitude is only predicted there.
    assert predicted[crossing].any() and not predicted[times > 2.5].any()
    assert att[crossing].max() < 0.02
    late = times > 3.5
    assert att[late].max() < 2e-3 and np.abs(rate_err[late]).max() < 5e-3
    assert health[-1].eta_sign == -1 and health[int(0.9 / DT_SIM_S)].eta_sign == 1


def test_triad_recovers_the_rotation_for_either_force_sign():
    rng = np.random.default_rng(3)
    for _ in range(20):
        rotation = so3_exp(rng.normal(size=3))
        d_w, h_w = rng.normal(size=3), rng.normal(size=3)
        for sign in (1.0, -1.0):
            # (4.80): the body vector f_R e3 - m w5 = f_L R^T d_W.
            force_flu = sign * 3.0 * rotation.T @ d_w / np.linalg.norm(d_w)
            found = triad(sign * force_flu, d_w, rotation.T @ h_w, h_w, 1e-3)
            np.testing.assert_allclose(found, rotation, atol=1e-12)


def test_exact_discretisation_is_stable_for_any_period():
    # eps 100 times smaller than the period: forward Euler would diverge (|1 - alpha_1 dt/eps|
    # = 199); the exact discretisation settles on the constant measurement.
    hgo = ChainHighGainObserver(2, 1, (2.0, 1.0), 1e-4, (False,), -np.inf, np.inf)
    hgo.initialize(0, 0.0, (0.0, 0.0))
    for k in range(1, 50):
        hgo.step(0, 0.01 * k, np.zeros(2), 1.0)
    np.testing.assert_allclose(hgo.z[0], (1.0, 0.0), atol=1e-9)


def test_configurations_are_validated():
    with pytest.raises(ValueError, match='max_sample_period_s'):
        GeneralObserverConfig(eps_s=0.01, max_sample_period_s=0.02)
    with pytest.raises(ValueError, match='eps_transient_s'):
        GeneralObserverConfig(eps_s=0.05, eps_transient_s=0.1)
    with pytest.raises(ValueError, match='Hurwitz'):
        PlanarObserverConfig(alphas=(1.0, 1.0, 5.0))
    with pytest.raises(ValueError, match='kp_1_s'):
        AttitudeFilterConfig(kp_1_s=100.0, max_period_s=0.01)
    with pytest.raises(ValueError, match='fixed-length'):
        PlanarObserver(load_system_params(config_path('cable')), PlanarObserverConfig())


def run_planar(excite=True, duration_s=6.0, initial_offset_rad=0.4, phi0=0.6, theta0=0.3):
    """Open loop: f_R = F0 + 1.5 sin(1.3 t), theta = theta0 + 0.1 sin(t) by exact torque.

    With tension the elevation is a stable undamped pendulum about the equilibrium
    (f_R cos(phi + theta) = m g cos(phi)); ``excite=False`` holds that equilibrium.
    """
    params = load_system_params(config_path('planar_imu_only'))
    m, g, length = params.vehicle.mass_kg, params.gravity_m_s2, params.actuator.fixed_length_m
    j_yy = params.vehicle.inertia[1, 1]
    f0 = m * g * math.cos(phi0) / math.cos(phi0 + theta0)
    amp_f, amp_t = (1.5, 0.1) if excite else (0.0, 0.0)

    def inputs(t):
        return Inputs(f0 + amp_f * math.sin(1.3 * t),
                      np.array([0.0, -j_yy * amp_t * math.sin(t), 0.0]))

    start = TetherState(q=[length, phi0, 0.0], q_dot=np.zeros(3), rotation_wr=rot_y(theta0),
                        omega_r=[0.0, amp_t, 0.0])
    plant = CartesianPlant.from_tether_state(params, StaticPlatform(), PlantConfig(DT_SIM_S),
                                             0.0, start)
    suite = SensorSuite([ImuModel(250.0, **IDEAL_IMU)], np.random.default_rng(5))
    observer = PlanarObserver(params, PlanarObserverConfig(),
                              initial_z=(phi0 + theta0 + initial_offset_rad, 0.0, 0.0))
    assert isinstance(observer, StateEstimator)
    log = []
    for _ in range(int(round(duration_s / DT_SIM_S))):
        t = plant.t_s
        observer.set_inputs(t, inputs(t).thrust_n, 1.3 * amp_f * math.cos(1.3 * t), 0.0)
        for meas in suite.poll(t, plant, inputs):
            observer.update_imu(meas)
        truth, est = plant.tether_state(), observer.estimate(t)
        theta = math.atan2(truth.rotation_wr[0, 2], truth.rotation_wr[0, 0])
        theta_hat = math.atan2(est.state.rotation_wr[0, 2], est.state.rotation_wr[0, 0])
        log.append((t, wrap_angle(est.state.q[1] - truth.q[1]), est.state.q_dot[1]
                    - truth.q_dot[1], wrap_angle(theta_hat - theta), est.health.eta_sign,
                    est.health.sign_confirmed))
        plant.step(inputs)
    return np.array(log, dtype=float), observer


def test_planar_converges_and_locks_the_right_sign():
    log, observer = run_planar()
    times, errors = log[:, 0], log[:, 1:4]
    # The notes' case: 0.4 rad initial error, eps = 0.05; errors ~1e-5 after 1 s noise-free.
    assert np.abs(errors[times > 1.0]).max() < 1e-3
    assert (log[times > 0.5, 4] == 1).all()
    locked = times[log[:, 5] > 0]
    assert locked.size and locked[0] < 5.0
    assert observer.active == (1,)


def test_planar_selects_the_right_sign_from_the_wrong_candidate():
    # Both observers start at z1 + pi: the wrong (eta_-) one starts consistent with its
    # measurement and is selected first; the moving elevation exposes it.
    log, observer = run_planar(initial_offset_rad=math.pi)
    times, signs = log[:, 0], log[:, 4]
    assert signs[times < 0.5].min() == -1
    wrong = times[signs == -1]
    assert wrong[-1] < 4.0
    assert observer.locked and observer.selected == 1
    assert np.abs(log[times > 5.0, 1:4]).max() < 1e-3


def test_planar_constant_elevation_cannot_discriminate():
    # Sect. 4.8.4: with phi' = 0 both observers converge (the eta_- one to phi + pi with
    # the right theta), both prediction errors vanish and no sign is confirmed.
    log, observer = run_planar(excite=False, duration_s=5.0)
    assert not observer.locked and len(observer.active) == 2
    assert max(observer.prediction_errors.values()) < 1e-3
    right = observer.recover(observer.observers[1].z[0], observer._eta[1])
    wrong = observer.recover(observer.observers[-1].z[0], observer._eta[-1])
    assert abs(wrap_angle(right[0] - 0.6)) < 1e-6 and abs(right[2] - 0.3) < 1e-6
    assert abs(wrap_angle(wrong[0] - 0.6 - math.pi)) < 1e-6 and abs(wrong[2] - 0.3) < 1e-6


def test_attitude_outliers_are_gated_after_a_trusted_start():
    """A held vehicle (at rest, level, slack cable) while 20 N are commanded: (4.80) reads
    f_R e3 - m w5 = 5.3 N along z_R as a link force and TRIAD turns z_R onto the link
    (0.67 rad away). With a trusted start the gate rejects it; without, the filter follows
    it; after reacquire_after_s of rejections the gate opens again."""
    from tethered_uav_ros.core.model import TetherState
    from tethered_uav_ros.core.params import config_path, load_system_params
    from tethered_uav_ros.core.platform import PlatformState
    from tethered_uav_ros.estimation.attitude import rotation_angle
    from tethered_uav_ros.estimation.hgo import GeneralObserver, GeneralObserverConfig

    params = load_system_params(config_path('cable'))
    g = params.gravity_m_s2

    def fly(trusted: bool, duration_s: float):
        observer = GeneralObserver(params, GeneralObserverConfig(min_link_force_n=2.0))
        observer.set_platform(PlatformState.static(), 0.0)
        observer.initialize(0.0, TetherState(q=[2.0, 0.9, 0.0], q_dot=np.zeros(3),
                                             rotation_wr=np.eye(3), omega_r=np.zeros(3)),
                            attitude_trusted=trusted)
        field = np.array(observer.config.magnetic_field_enu_t)
        steps = int(round(duration_s / 0.004))
        for k in range(1, steps + 1):
            t = 0.004 * k
            observer.set_inputs(t, 20.0, 0.0, 0.0)
            observer.update_imu(ImuMeasurement(t, np.array([0.0, 0.0, g]), np.zeros(3), field))
        return observer, rotation_angle(observer.estimate(duration_s).state.rotation_wr)

    gated, angle = fly(True, 0.4)
    assert gated.rejected_attitude_measurements == 100 and angle < 1e-9
    followed, angle = fly(False, 0.4)
    assert followed.rejected_attitude_measurements == 0 and angle > 0.05
    reopened, angle = fly(True, 1.6)
    # 1 s of rejections (250 samples, the first counted at t = 0.004 s), then accepted.
    assert reopened.rejected_attitude_measurements == 250 and angle > 0.05


def test_hgo_discretisation_is_exact_for_jittered_periods():
    """The cached power of the one-quantum exponential times the Taylor residual equals
    scipy's matrix exponential at arbitrary (real, jittered) periods: 1e-8 relative leaves
    two orders of margin over the measured 1.4e-10 (the Taylor remainder is below 1e-8)."""
    from scipy.linalg import expm
    from tethered_uav_ros.estimation.hgo import ChainHighGainObserver

    rng = np.random.default_rng(11)
    for order, alphas, eps in ((2, (2.0, 1.0), 0.02), (3, (3.0, 3.0, 1.0), 0.05)):
        hgo = ChainHighGainObserver(order, 1, alphas, eps, [False],
                                    np.full((1, order), -1e9), np.full((1, order), 1e9))
        for dt in rng.uniform(0.002, 0.05, 50):
            phi, g0, g0_gain, g1_gain = hgo._matrices(dt)
            e = expm(hgo._block * dt)
            r = order
            expected = (e[:r, :r], e[:r, r:2 * r], e[:r, r:2 * r] @ hgo.gain,
                        e[:r, 2 * r:] @ hgo.gain / dt)
            for got, want in zip((phi, g0, g0_gain, g1_gain), expected):
                assert np.abs(got - want).max() <= 1e-8 * max(1.0, np.abs(want).max())


def test_input_delay_pairs_samples_with_the_thrust_produced_then():
    """A level vehicle hovering at rest (f_R = m g, slack cable: the IMU reads g). The
    controller commands 20 N at t = 0.3 s, produced 50 ms later; the samples up to 0.34 s
    still read hover. With ``input_delay_s = 0.05`` they are paired with the hover thrust
    (|f_L| = 0: prediction only); with 0 the 20 N command gives (4.80) a phantom 5.3 N link
    force along z_R, which the trusted attitude's gate must reject sample after sample."""
    from tethered_uav_ros.core.platform import PlatformState

    params = load_system_params(config_path('cable'))
    hover_n = params.vehicle.mass_kg * params.gravity_m_s2

    def fly(delay_s: float) -> GeneralObserver:
        observer = GeneralObserver(params, GeneralObserverConfig(min_link_force_n=2.0,
                                                                 input_delay_s=delay_s))
        observer.set_platform(PlatformState.static(), 0.0)
        observer.initialize(0.0, TetherState(q=[2.0, 0.9, 0.0], q_dot=np.zeros(3),
                                             rotation_wr=np.eye(3), omega_r=np.zeros(3)),
                            attitude_trusted=True)
        field = np.array(observer.config.magnetic_field_enu_t)
        for k in range(1, 86):
            t = 0.004 * k
            observer.set_inputs(t, hover_n if t < 0.3 else 20.0, 0.0, 0.0)
            observer.update_imu(ImuMeasurement(t, np.array([0.0, 0.0, params.gravity_m_s2]),
                                               np.zeros(3), field))
        return observer

    assert fly(0.05).rejected_attitude_measurements == 0
    # The 11 samples from 0.300 s to 0.340 s, each paired with the unproduced 20 N.
    assert fly(0.0).rejected_attitude_measurements == 11
    with pytest.raises(ValueError, match='input_delay_s'):
        GeneralObserverConfig(input_delay_s=-0.01)
