"""Platform motions: analytic derivatives against finite differences of the lower ones.

Central differences with step ``h`` have truncation error ``h^2/6 |f'''|`` and roundoff
``eps |f| / h``. With ``h = 1e-4`` s and motions whose derivatives are O(1..10) (frequencies
up to ~1.5 rad/s, amplitudes up to a few m), the truncation term is ~1e-8 x O(10) and the
roundoff ~1e-12, so agreement within 1e-6 (absolute, in the derivative's unit) checks the
derivatives while leaving two orders of margin; an error in any derivative (a missing
transport term, a wrong frame) shows up at O(0.01..1).
"""

import numpy as np
import pytest

from tethered_uav_ros.core.frames import hat, rotation_from_euler_zyx
from tethered_uav_ros.core.platform import PLATFORM_VECTOR_LAYOUT, PLATFORM_VECTOR_SIZE, \
    PlatformState
from tethered_uav_ros.sim.platform_motion import CirclePlatform, ConstantVelocityPlatform, \
    PlatformMotion, ShipPlatform, StaticPlatform

STEP_S = 1e-4
TOLERANCE = 1e-6
TIMES_S = (0.0, 0.7, 3.1, 12.4)

MOTIONS = {
    'static': StaticPlatform([1.0, -2.0, 0.5], rotation_from_euler_zyx(0.3, 0.1, -0.2)),
    'constant_velocity': ConstantVelocityPlatform([0.0, 1.0, 2.0], [1.5, -0.5, 0.1],
                                                  rotation_from_euler_zyx(-1.0, 0.05, 0.1)),
    'circle_tangent': CirclePlatform([1.0, 2.0, 0.3], 4.0, 0.4, phase_rad=0.2),
    'circle_tangent_clockwise': CirclePlatform([0.0, 0.0, 0.0], 2.0, -0.6),
    'circle_fixed': CirclePlatform([1.0, 2.0, 0.3], 4.0, 0.4, heading='fixed', yaw_rad=0.7),
    'ship': ShipPlatform([5.0, -3.0, 1.0], heave_amplitude_m=0.8, heave_frequency_rad_s=0.9,
                         heave_phase_rad=0.3, roll_amplitude_rad=0.15,
                         roll_frequency_rad_s=1.3, roll_phase_rad=-0.4,
                         pitch_amplitude_rad=0.08, pitch_frequency_rad_s=0.7,
                         pitch_phase_rad=1.1, forward_speed_m_s=3.0, yaw0_rad=0.5,
                         yaw_rate_rad_s=0.05),
    'ship_straight': ShipPlatform(heave_amplitude_m=0.5, heave_frequency_rad_s=1.1,
                                  roll_amplitude_rad=0.2, roll_frequency_rad_s=0.8,
                                  forward_speed_m_s=2.0, yaw0_rad=-0.3),
}
CHAINS = (('velocity_c', 'velocity_c_dot'), ('velocity_c_dot', 'velocity_c_ddot'),
          ('velocity_c_ddot', 'velocity_c_dddot'),
          ('angular_velocity_c', 'angular_velocity_c_dot'),
          ('angular_velocity_c_dot', 'angular_velocity_c_ddot'),
          ('angular_velocity_c_ddot', 'angular_velocity_c_dddot'))


def _central(motion, t, name):
    after, before = motion.state(t + STEP_S), motion.state(t - STEP_S)
    return (getattr(after, name) - getattr(before, name)) / (2.0 * STEP_S)


@pytest.mark.parametrize('name', sorted(MOTIONS))
def test_derivatives_match_finite_differences(name):
    motion = MOTIONS[name]
    assert isinstance(motion, PlatformMotion)
    for t in TIMES_S:
        state = motion.state(t)
        rotation_dot = _central(motion, t, 'rotation_wc')
        # R_C' = R_C [omega_C]x (4.13): omega_C is the body-frame (F_C) angular velocity
        np.testing.assert_allclose(rotation_dot, state.rotation_wc @ hat(
            state.angular_velocity_c), rtol=0.0, atol=TOLERANCE)
        # v_C = R_C^T p_C'
        np.testing.assert_allclose(state.rotation_wc @ state.velocity_c,
                                   _central(motion, t, 'position_w'), rtol=0.0,
                                   atol=TOLERANCE)
        for lower, higher in CHAINS:
            np.testing.assert_allclose(getattr(state, higher), _central(motion, t, lower),
                                       rtol=0.0, atol=TOLERANCE, err_msg=f'{name} {higher}')
        position, velocity, acceleration = motion.world_kinematics(t)
        np.testing.assert_allclose(position, state.position_w, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(velocity, state.velocity_w, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(acceleration, state.acceleration_w, rtol=0.0, atol=1e-12)


def test_ship_attitude_is_zyx_of_the_oscillations():
    ship = MOTIONS['ship']
    t = 2.3
    yaw = 0.5 + 0.05 * t
    pitch = 0.08 * np.sin(0.7 * t + 1.1)
    roll = 0.15 * np.sin(1.3 * t - 0.4)
    np.testing.assert_allclose(ship.state(t).rotation_wc,
                               rotation_from_euler_zyx(yaw, pitch, roll), atol=1e-14)
    assert ship.state(t).position_w[2] == pytest.approx(1.0 + 0.8 * np.sin(0.9 * t + 0.3),
                                                        abs=1e-14)


def test_circle_tangent_heading_moves_along_x_c():
    for key in ('circle_tangent', 'circle_tangent_clockwise'):
        motion = MOTIONS[key]
        state = motion.state(1.7)
        speed = motion.radius_m * abs(motion.angular_rate_rad_s)
        np.testing.assert_allclose(state.velocity_c, [speed, 0.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(state.angular_velocity_c,
                                   [0.0, 0.0, motion.angular_rate_rad_s], atol=1e-12)


def test_invalid_motion_parameters_are_rejected():
    with pytest.raises(ValueError, match='radius_m'):
        CirclePlatform([0.0, 0.0, 0.0], -1.0, 0.3)
    with pytest.raises(ValueError, match='heading'):
        CirclePlatform([0.0, 0.0, 0.0], 1.0, 0.3, heading='north')
    with pytest.raises(ValueError, match='rotation_wc'):
        StaticPlatform([0.0, 0.0, 0.0], np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match='pitch_amplitude_rad'):
        ShipPlatform(pitch_amplitude_rad=2.0)


@pytest.mark.parametrize('name', ['circle_tangent', 'circle_fixed', 'ship', 'ship_straight'])
def test_batched_kinematics_and_trusted_states_equal_the_single_validated_ones(name):
    # The fast paths evaluate the same expression graph and skip only checks: the values
    # must be bit-identical (the simulator's trajectories depend on it), not just close.
    motion = MOTIONS[name]
    times = [0.0, 0.7, 0.7 + 1e-3, 3.1, 12.4, -2.5]
    for count in (1, len(times)):
        rows = motion.world_kinematics_many(times[:count])
        assert len(rows) == count
        for t, row in zip(times, rows):
            assert row == np.concatenate(motion.world_kinematics(t)).tolist()
    for t, row in zip(times, motion.pose_rates_many(times)):
        assert row == motion.state(t).as_vector()[:24].tolist()
    for t in times:
        raw = np.array(motion._function(t)).ravel()[:PLATFORM_VECTOR_SIZE]
        validated = PlatformState.from_vector(raw)
        fast = motion.state(t)
        assert np.array_equal(fast.as_vector(), validated.as_vector())
        assert motion.state(t) is fast  # the same instant is evaluated once
        for field_name, _ in PLATFORM_VECTOR_LAYOUT:
            assert getattr(fast, field_name).shape == getattr(validated, field_name).shape


def test_trusted_platform_vector_still_rejects_non_finite_values():
    vector = PlatformState().as_vector()
    vector[16] = np.nan  # angular_velocity_c[1] (after p_C 3, R_C 9, v_C 3)
    with pytest.raises(ValueError, match='angular_velocity_c'):
        PlatformState.from_trusted_vector(vector)
