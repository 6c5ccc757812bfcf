"""Tests of the robust DFL's parts: integral action, disturbance feed-forward, plant disturbances.

Closed loops fly the Cartesian plant (RK4, 1 kHz, ``tools/closed_loop.py``, ideal actuators)
on a platform moving at constant velocity, from the flatness map's state with offsets of
0.03 m / rad. Tolerances: the ideal DFL's floor is about 1e-8 (``test_dfl.py``); the
integral action is started so that it does not excite its own pole (``PoleGains``), so the
ideal transient is that of the law without it and "below 1e-6 after 4 s" keeps two decades
of margin while the error at 2 s is still above 1e-5 (the check can fail).
"""

from __future__ import annotations

import numpy as np
import pytest

from tethered_uav_ros.control.base import PoleGains
from tethered_uav_ros.control.dfl import DflController
from tethered_uav_ros.control.robust import (RobustDflConfig, RobustDflController,
                                             make_dfl_controller)
from tethered_uav_ros.core.flatness import FlatnessMap, flat_outputs_from_trajectory
from tethered_uav_ros.core.model import TetherState
from tethered_uav_ros.core.params import ActuatorParams, LinkParams, SystemParams, VehicleParams
from tethered_uav_ros.core.trajectories import Sinusoid
from tethered_uav_ros.estimation.disturbance import (AngularResidualObserver,
                                                     DisturbanceObserverConfig, InertiaEstimator)
from tethered_uav_ros.sim.disturbances import GustModel, PlantDisturbance
from tethered_uav_ros.sim.platform_motion import ConstantVelocityPlatform
from tethered_uav_ros.tools.closed_loop import ClosedLoopConfig, run_closed_loop

PLATFORM = ConstantVelocityPlatform([0.0, 0.0, 0.0], [0.5, 0.2, 0.0])
NAMES = {'a': ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw'),
         'b': ('link_length', 'elevation', 'azimuth', 'thrust_angle', 'yaw'),
         'c': ('link_length', 'elevation', 'azimuth', 'yaw'),
         'fixed': ('link_length', 'elevation', 'azimuth', 'link_force', 'yaw')}
OFFSET = {'link_length': 2.0, 'elevation': 0.7, 'azimuth': 0.1, 'link_force': 3.0,
          'thrust_angle': 0.25, 'yaw': 0.1}
AMPLITUDE = {'link_length': 0.2, 'elevation': 0.15, 'azimuth': 0.1, 'link_force': 1.0,
             'thrust_angle': 0.1, 'yaw': 0.2}
FREQUENCY_HZ = {'link_length': 0.1, 'elevation': 0.12, 'azimuth': 0.08, 'link_force': 0.15,
                'thrust_angle': 0.1, 'yaw': 0.07}
MODE = {'a': 'active', 'b': 'active', 'c': 'passive', 'fixed': 'fixed'}


def make_params(output: str = 'a', mass_scale: float = 1.0) -> SystemParams:
    vehicle = VehicleParams(mass_kg=1.5 * mass_scale,
                            inertia_kg_m2=((0.02, 0, 0), (0, 0.02, 0), (0, 0, 0.035)),
                            thrust_min_n=0.5, thrust_max_n=35.0)
    return SystemParams(vehicle=vehicle, link=LinkParams('bar', force_min_n=-30.0),
                        actuator=ActuatorParams(mode=MODE[output], fixed_length_m=2.0,
                                                passive_torque_nm=-0.06))


def make_reference(output: str) -> Sinusoid:
    names = NAMES[output]
    amplitude = [0.0 if (output == 'fixed' and n == 'link_length') else AMPLITUDE[n]
                 for n in names]
    return Sinusoid(names=names, offset=[OFFSET[n] for n in names], amplitude=amplitude,
                    frequency_hz=[FREQUENCY_HZ[n] for n in names],
                    phase_rad=np.zeros(len(names)))


def fly(controller, output: str = 'a', plant_params: SystemParams | None = None,
        disturbance: PlantDisturbance | None = None, duration_s: float = 4.5):
    """Fly ``controller`` (the nominal model's) on the plant of ``plant_params``."""
    params = make_params(output)
    reference = make_reference(output)
    nominal = FlatnessMap(params, output).evaluate(flat_outputs_from_trajectory(reference, 0.0),
                                                   PLATFORM.state(0.0))
    offset = np.array([0.0 if output == 'fixed' else 0.03, 0.03, -0.03])
    state = TetherState(q=nominal.state.q + offset, q_dot=nominal.state.q_dot,
                        rotation_wr=nominal.state.rotation_wr, omega_r=nominal.state.omega_r)
    config = ClosedLoopConfig(control_period_s=1e-3, plant_dt_s=1e-3, duration_s=duration_s,
                              settle_time_s=duration_s - 0.5)
    return run_closed_loop(plant_params or params, controller, reference, PLATFORM, state,
                           config, link_force_estimate=nominal.link_force,
                           initial_thrust_n=nominal.inputs.thrust_n,
                           plant_disturbance=disturbance)


def late_error(log, since_s: float) -> dict:
    late = log.t >= since_s
    return {name: float(np.max(np.abs(log.error_of(name)[late]))) for name in log.output_names}


def test_integral_coefficients_are_those_of_the_augmented_polynomial():
    gains = PoleGains({'link_force': (-4.0, -6.0)}, {'link_force': -2.0})
    # (s + 4)(s + 6)(s + 2) = s^3 + 12 s^2 + 44 s + 48.
    np.testing.assert_allclose(gains.integral_coefficients('link_force'), [48.0, 44.0, 12.0])
    np.testing.assert_allclose(gains.coefficients('link_force'), [24.0, 10.0])
    assert gains.slowest_decay_rate('link_force') == pytest.approx(2.0)
    assert PoleGains(gains.poles).integral_coefficients('link_force') is None
    for bad in (0.0, 1.0, float('nan'), True, (-1.0, -2.0)):
        with pytest.raises(ValueError, match='integral_poles'):
            PoleGains({'link_force': (-4.0, -6.0)}, {'link_force': bad})
    with pytest.raises(ValueError, match='no poles'):
        PoleGains({'link_force': (-4.0, -6.0)}, {'yaw': -2.0})


@pytest.mark.parametrize('output', ['a', 'b', 'c', 'fixed'])
def test_integral_action_leaves_ideal_tracking_exact(output):
    params = make_params(output)
    plain = DflController(params, output)
    robust = DflController(params, output,
                           gains=PoleGains.uniform(plain.output_names, integral_pole=-2.0))
    log_plain = fly(plain, output)
    log = fly(robust, output)
    # Bumpless: the first command is that of the law without integral action.
    assert log.thrust_n[0] == pytest.approx(log_plain.thrust_n[0], rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(log.body_rates_flu[0], log_plain.body_rates_flu[0], atol=1e-12)
    worst = late_error(log, 4.0)
    assert all(value < 1e-6 for value in worst.values()), worst
    # The transient is still there at 2 s (the check above can fail) ...
    assert max(late_error(log, 2.0).values()) > 1e-5
    # ... and it is the plain law's: the integral's pole (-2) is not excited.
    early = log.t <= 3.0
    for name in log.output_names:
        plain_error = log_plain.error_of(name)[early]
        difference = np.max(np.abs(log.error_of(name)[early] - plain_error))
        # 1e-8: the floor of the sampled-data loop (module docstring).
        assert difference < 1e-3 * np.max(np.abs(plain_error)) + 1e-8, (name, difference)


def test_exact_disturbance_feed_forward_cancels_force_and_thrust_scale():
    disturbance = PlantDisturbance(wind_force_w_n=(2.0, -1.0, 0.5), thrust_scale=0.9)
    informed = DflController(make_params())
    informed.set_disturbance_estimate((2.0, -1.0, 0.5), 0.9)
    worst = late_error(fly(informed, disturbance=disturbance), 4.0)
    assert all(value < 1e-6 for value in worst.values()), worst
    blind = late_error(fly(DflController(make_params()), disturbance=disturbance), 4.0)
    assert max(blind.values()) > 1e-2, blind
    with pytest.raises(ValueError, match='thrust_scale'):
        informed.set_disturbance_estimate((0.0, 0.0, 0.0), 0.1)
    with pytest.raises(ValueError, match='external_force_w_n'):
        informed.set_disturbance_estimate((0.0, float('nan'), 0.0))


def test_gusts_are_seeded_bounded_and_have_their_rms():
    gusts = GustModel(rms_n=(0.5, 0.5, 0.25), band_hz=(0.1, 2.0), components=8, seed=3)
    t = np.arange(0.0, 600.0, 0.01)
    force = np.array([gusts.force_w(v) for v in t])
    # 8 sinusoids over 600 s (>= 60 periods of the slowest): the sample RMS is within 10 %.
    np.testing.assert_allclose(np.sqrt(np.mean(force ** 2, axis=0)), [0.5, 0.5, 0.25],
                               rtol=0.1)
    assert np.all(np.abs(force) <= np.array([0.5, 0.5, 0.25]) * np.sqrt(2.0 * 8))
    again = GustModel(rms_n=(0.5, 0.5, 0.25), band_hz=(0.1, 2.0), components=8, seed=3)
    np.testing.assert_array_equal(again.force_w(12.3), gusts.force_w(12.3))
    for kwargs, match in (({'rms_n': -1.0}, 'rms_n'), ({'band_hz': (2.0, 1.0)}, 'band_hz'),
                          ({'components': 0}, 'components')):
        with pytest.raises(ValueError, match=match):
            GustModel(**kwargs)
    with pytest.raises(ValueError, match='thrust_scale'):
        PlantDisturbance(thrust_scale=0.0)


def hover_case():
    """A constant reference on the constant-velocity platform, from its exact state."""
    names = NAMES['a']
    reference = Sinusoid(names=names, offset=[OFFSET[n] for n in names],
                         amplitude=[0.0] * 5, frequency_hz=[0.1] * 5, phase_rad=[0.0] * 5)
    params = make_params()
    nominal = FlatnessMap(params, 'a').evaluate(flat_outputs_from_trajectory(reference, 0.0),
                                                PLATFORM.state(0.0))
    return params, reference, nominal


@pytest.mark.parametrize('switched_on', [True, False])
def test_constant_force_and_mass_error_converge_only_with_integral_and_estimate(switched_on):
    """2 N horizontal wind and +10 % mass: below 1e-4 after 10 s, or a steady error without.

    Switched off (no integral, no estimate) the steady error is 5e-2 m / 1.6e-1 rad / 0.46 N
    (measured); with both the errors fall to ~1e-9, so 1e-4 has a wide margin either way.
    """
    params, reference, nominal = hover_case()
    config = RobustDflConfig(enabled=True) if switched_on else RobustDflConfig(
        enabled=True, integral_action=False, disturbance_source='off')
    controller = make_dfl_controller(params, 'a', rotation_model='torque', config=config)
    assert isinstance(controller, RobustDflController)
    config_run = ClosedLoopConfig(control_period_s=2e-3, plant_dt_s=1e-3, duration_s=12.0,
                                  settle_time_s=10.0)
    log = run_closed_loop(make_params(mass_scale=1.1), controller, reference, PLATFORM,
                          nominal.state, config_run, link_force_estimate=nominal.link_force,
                          initial_thrust_n=nominal.inputs.thrust_n,
                          plant_disturbance=PlantDisturbance(wind_force_w_n=(1.6, 1.2, 0.0)))
    assert log.completed, log.failure
    worst = late_error(log, 10.0)
    if switched_on:
        converged = ('link_length', 'elevation', 'azimuth', 'link_force')
        assert all(worst[n] < 1e-4 for n in converged), worst
        estimate = controller.last_disturbance
        # Horizontal wind is separable from the mass error (vertical at hover): within 2 %.
        np.testing.assert_allclose(estimate.external_force_w_n[:2], [1.6, 1.2], rtol=0.02)
    else:
        assert max(worst[n] for n in ('link_length', 'elevation', 'link_force')) > 1e-2, worst


def test_plain_dfl_when_disabled():
    params = make_params()
    plain = make_dfl_controller(params, 'a', rate_loop_bandwidth_rad_s=[20.0, 20.0, 10.0])
    assert type(plain) is DflController
    robust = make_dfl_controller(params, 'a', rotation_model='torque',
                                 config=RobustDflConfig(enabled=True))
    assert robust.dfl.gains.integral_poles == dict.fromkeys(robust.output_names, -2.0)
    with pytest.raises(ValueError, match='external'):
        robust.set_disturbance_estimate((1.0, 0.0, 0.0))


@pytest.mark.parametrize('output,split', [('a', True), ('a', False), ('c', True),
                                          ('fixed', False)])
def test_generated_observer_step_gives_the_step_by_step_numbers(output, split):
    """The generated step (one kernel) and the Python step by step agree in closed loop.

    Two independent formulations of the same operations (the chains, the trapezoidal model
    term, the residual force, the Kalman split), run on the same flight with a force and a
    mass error. The trajectories agree to 1e-9 (rounding differs: ``inv`` of the
    3x3 innovation covariance and the sums' order; measured 4e-14 on q over 2 s).
    """
    disturbance = DisturbanceObserverConfig(estimate_thrust_scale=split)
    logs, estimates = [], []
    for generated in (True, False):
        controller = RobustDflController(make_params(output), output, rotation_model='torque',
                                         disturbance=disturbance,
                                         generated_observer=generated)
        logs.append(fly(controller, output, plant_params=make_params(output, mass_scale=1.05),
                        disturbance=PlantDisturbance(wind_force_w_n=(0.8, -0.5, 0.3)),
                        duration_s=1.5))
        assert logs[-1].completed, logs[-1].failure
        estimates.append(controller.last_disturbance)
    assert controller.observer.backend in ('compiled', 'interpreted')
    np.testing.assert_allclose(logs[0].q, logs[1].q, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(logs[0].thrust_n, logs[1].thrust_n, rtol=0.0, atol=1e-7)
    np.testing.assert_allclose(estimates[0].external_force_w_n,
                               estimates[1].external_force_w_n, rtol=0.0, atol=1e-7)
    assert estimates[0].thrust_scale == pytest.approx(estimates[1].thrust_scale, abs=1e-9)
    # The estimate is not trivially zero (the flight has a force to find).
    assert np.linalg.norm(estimates[0].external_force_w_n) > 0.1


def test_angular_residual_observer_places_its_poles_and_finds_a_constant_residual():
    """Closed form: the error contracts with the double eigenvalue p = exp(-T/eps) per step.

    Exact rates of ``omega' = a + rho`` (a and rho constant, so the prediction with the true
    residual is exact): the error ``(omega^ - omega, rho^ - rho)`` obeys ``e_k+1 = M e_k``
    with ``M`` having the double eigenvalue ``p``; after ``n`` steps its size is below
    ``(1 + n (1 - p) / p) p^n`` times the start (a Jordan block), which bounds the test.
    """
    eps, dt, accel, rho = 0.01, 0.002, np.array([1.0, -2.0, 0.5]), np.array([3.0, -1.5, 0.7])
    observer = AngularResidualObserver(eps, 50.0)
    omega0 = np.array([0.1, 0.2, -0.3])
    observer.initialize(0.0, omega0)
    observer.set_input(accel)
    p = np.exp(-dt / eps)
    steps = 60
    for k in range(1, steps + 1):
        t = k * dt
        observer.update(t, omega0 + (accel + rho) * t)
    bound = (1.0 + steps * (1.0 - p) / p) * p ** steps * np.linalg.norm(rho) / dt
    assert np.linalg.norm(observer.residual - rho) < bound
    assert np.linalg.norm(observer.residual - rho) < 2e-2 * np.linalg.norm(rho)
    with pytest.raises(ValueError, match='eps_s'):
        AngularResidualObserver(0.0, 50.0)


def test_inertia_estimator_recovers_mass_and_winch_inertia_from_exact_forces():
    """Synthetic force ``c - dm p'' - dJ l'' d`` with accelerations across and along the link.

    Noise-free and persistently exciting (three frequencies), so least squares converges to
    the true values but for the prior's pull: with unit measurement noise its information
    ``1/prior^2`` against the data's ``sum l''^2`` (about 2900 kg^-2 here) shrinks ``dJ`` by
    ``1/(1 + 2900 prior^2)``, 3 % with a 0.1 kg prior (measured), 3.4e-4 with the weak
    priors used here; 5e-3 relative, while a wrong split (the mass read as winch inertia) is
    off by 100 %.
    """
    estimator = InertiaEstimator(2.0, 1.0, 50.0, 1.0, 0.2)
    c, dm, dj = np.array([1.6, 1.2, -0.5]), 0.15, -0.05
    for k in range(4000):
        t = k * 2e-3
        accel = np.array([np.sin(2.5 * t), np.cos(1.7 * t), 0.5 * np.sin(3.1 * t)])
        direction = np.array([np.cos(0.3 * np.sin(t)), 0.0, np.sin(0.3 * np.sin(t))])
        link_accel = 1.2 * np.sin(1.57 * t)
        force = c - dm * accel - dj * link_accel * direction
        estimator.update(t, force, accel, direction, link_accel)
    assert estimator.mass_error_kg == pytest.approx(dm, rel=5e-3)
    assert estimator.winch_inertia_error_kg == pytest.approx(dj, rel=5e-3)
    np.testing.assert_allclose(estimator.force_w_n, c, rtol=5e-3)


@pytest.mark.parametrize('angular', [True, False])
def test_an_inertia_error_is_absorbed_only_with_the_angular_observer(angular):
    """+20 % inertia on the plant, torque model: the angular observer removes most of it.

    Measured (4.5 s, max over the last 0.5 s of the q and f_L errors): with the observer
    about 1e-5, without it 1e-4..1e-3 (the gain error on the angular acceleration); the
    thresholds sit between with a factor of 3 on each side.
    """
    params = make_params()
    vehicle = params.vehicle
    heavy = SystemParams(
        vehicle=VehicleParams(mass_kg=vehicle.mass_kg,
                              inertia_kg_m2=tuple(map(tuple, 1.2 * vehicle.inertia)),
                              thrust_min_n=0.5, thrust_max_n=35.0),
        link=params.link, actuator=params.actuator)
    controller = RobustDflController(params, 'a', config=RobustDflConfig(
        enabled=True, angular_observer=angular))
    log = fly(controller, plant_params=heavy)
    assert log.completed, log.failure
    worst = max(late_error(log, 4.0)[name] for name in NAMES['a'][:4])
    if angular:
        assert worst < 3e-5, worst
    else:
        assert worst > 1e-4, worst
