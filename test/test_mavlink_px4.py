"""Protocol facts and conversions of the MAVLink layer (no network).

Asymmetric values are used on purpose: equal components would hide a swapped or unflipped
axis. Tolerances: 1e-12 for pure double-precision arithmetic (a few ulps of O(1) values);
MAVLink floats are float32, so values that went through the wire are compared at a relative
1e-6 (float32 has a 6e-8 relative step; 1e-6 leaves room for one product).
"""

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2
import pytest

from tethered_uav_ros.core import frames
from tethered_uav_ros.protocols import mavlink_px4 as px4

OMEGA_FLU = np.array([0.31, -0.72, 1.13])
WIRE_RTOL = 1e-6


def test_constants_match_pymavlink_common():
    assert px4.MSG_ID_HEARTBEAT == mavlink2.MAVLink_heartbeat_message.id
    assert px4.MSG_ID_ATTITUDE == mavlink2.MAVLink_attitude_message.id
    assert px4.MSG_ID_ATTITUDE_QUATERNION == mavlink2.MAVLink_attitude_quaternion_message.id
    assert px4.MSG_ID_COMMAND_LONG == mavlink2.MAVLink_command_long_message.id
    assert px4.MSG_ID_COMMAND_ACK == mavlink2.MAVLink_command_ack_message.id
    assert px4.MSG_ID_SET_ATTITUDE_TARGET == mavlink2.MAVLink_set_attitude_target_message.id
    assert px4.MSG_ID_ATTITUDE_TARGET == mavlink2.MAVLink_attitude_target_message.id
    assert px4.MSG_ID_HIGHRES_IMU == mavlink2.MAVLink_highres_imu_message.id
    assert px4.MSG_ID_TIMESYNC == mavlink2.MAVLink_timesync_message.id
    assert px4.MSG_ID_STATUSTEXT == mavlink2.MAVLink_statustext_message.id
    assert px4.MAV_CMD_DO_SET_MODE == mavlink2.MAV_CMD_DO_SET_MODE
    assert px4.MAV_CMD_COMPONENT_ARM_DISARM == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
    assert px4.MAV_CMD_SET_MESSAGE_INTERVAL == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
    assert px4.MAV_TYPE_GCS == mavlink2.MAV_TYPE_GCS
    assert px4.MAV_TYPE_QUADROTOR == mavlink2.MAV_TYPE_QUADROTOR
    assert px4.MAV_TYPE_ONBOARD_CONTROLLER == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
    assert px4.MAV_AUTOPILOT_PX4 == mavlink2.MAV_AUTOPILOT_PX4
    assert px4.MAV_AUTOPILOT_INVALID == mavlink2.MAV_AUTOPILOT_INVALID
    assert px4.MAV_MODE_FLAG_SAFETY_ARMED == mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED == mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert px4.TYPEMASK_BODY_ROLL_RATE_IGNORE == (
        mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE)
    assert px4.TYPEMASK_BODY_PITCH_RATE_IGNORE == (
        mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE)
    assert px4.TYPEMASK_BODY_YAW_RATE_IGNORE == (
        mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
    assert px4.TYPEMASK_THROTTLE_IGNORE == mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
    assert px4.TYPEMASK_ATTITUDE_IGNORE == mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    for result in px4.MavResult:
        assert getattr(mavlink2, f'MAV_RESULT_{result.name}') == result.value
    for severity in px4.MavSeverity:
        assert getattr(mavlink2, f'MAV_SEVERITY_{severity.name}') == severity.value


def test_px4_custom_mode_encoding():
    assert px4.px4_custom_mode(px4.Px4MainMode.OFFBOARD) == 6 << 16 == 393216
    loiter = px4.px4_custom_mode(px4.Px4MainMode.AUTO, px4.Px4AutoSubMode.LOITER)
    assert loiter == (4 << 16) | (3 << 24)
    assert px4.px4_main_mode(loiter) == 4
    assert px4.px4_sub_mode(loiter) == 3
    with pytest.raises(ValueError, match='main_mode=256'):
        px4.px4_custom_mode(256)


def test_heartbeat_state_flags():
    state = px4.HeartbeatState(
        vehicle_type=2, autopilot=12, base_mode=px4.MAV_MODE_FLAG_SAFETY_ARMED | 1,
        custom_mode=px4.px4_custom_mode(px4.Px4MainMode.OFFBOARD), system_status=4)
    assert state.armed and state.offboard and state.main_mode == 6
    disarmed = px4.HeartbeatState(2, 12, 1, px4.px4_custom_mode(3), 3)
    assert not disarmed.armed and not disarmed.offboard


def test_message_interval():
    assert px4.message_interval_us(200.0) == pytest.approx(5000.0, abs=1e-9)
    assert px4.message_interval_us(0.0) == px4.MESSAGE_INTERVAL_DISABLE_US


@pytest.mark.parametrize('fac', [0.0, 0.3, 1.0])
def test_thrust_model_round_trip(fac):
    model = px4.ThrustModel(max_thrust_n=31.7, fac=fac)
    for u in np.linspace(0.0, 1.0, 101):
        thrust_n, clamped = model.newtons_from_normalized(u)
        assert not clamped
        back, clamped = model.normalized_from_newtons(thrust_n)
        assert not clamped
        assert back == pytest.approx(u, abs=1e-12)


def test_thrust_model_closed_form_and_clamping():
    model = px4.ThrustModel(max_thrust_n=30.0, fac=0.3)
    # f / f_max = 0.3 * 0.25 + 0.7 * 0.5 = 0.425.
    assert model.newtons_from_normalized(0.5)[0] == pytest.approx(12.75, abs=1e-12)
    assert model.normalized_from_newtons(12.75)[0] == pytest.approx(0.5, abs=1e-12)
    assert model.normalized_from_newtons(45.0) == (1.0, True)
    assert model.normalized_from_newtons(-2.0) == (0.0, True)
    assert model.newtons_from_normalized(1.2) == (30.0, True)
    assert model.newtons_from_normalized(-0.1) == (0.0, True)
    with pytest.raises(ValueError, match='thrust_n=nan'):
        model.normalized_from_newtons(math.nan)


@pytest.mark.parametrize('kwargs, field', [
    ({'max_thrust_n': 0.0}, 'max_thrust_n'),
    ({'max_thrust_n': math.inf}, 'max_thrust_n'),
    ({'max_thrust_n': 10.0, 'fac': -0.1}, 'fac'),
    ({'max_thrust_n': 10.0, 'fac': 1.1}, 'fac'),
])
def test_thrust_model_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        px4.ThrustModel(**kwargs)


def test_attitude_target_from_rates_thrust():
    model = px4.ThrustModel(max_thrust_n=30.0, fac=0.3)
    fields, clamped = px4.attitude_target_from_rates_thrust(OMEGA_FLU, 12.75, model)
    assert not clamped
    assert fields.type_mask == 128
    assert fields.q_wxyz == (1.0, 0.0, 0.0, 0.0)
    assert (fields.target_system, fields.target_component) == (1, 1)
    # FLU (p, q, r) -> FRD (p, -q, -r).
    assert (fields.body_roll_rate, fields.body_pitch_rate, fields.body_yaw_rate) == (
        pytest.approx(0.31, abs=1e-12), pytest.approx(0.72, abs=1e-12),
        pytest.approx(-1.13, abs=1e-12))
    assert fields.thrust == pytest.approx(0.5, abs=1e-12)
    over, clamped = px4.attitude_target_from_rates_thrust(OMEGA_FLU, 40.0, model)
    assert clamped and over.thrust == 1.0
    with pytest.raises(ValueError, match='omega_flu_radps'):
        px4.attitude_target_from_rates_thrust(np.array([0.0, math.nan, 0.0]), 1.0, model)


def test_rates_thrust_round_trip_through_the_wire():
    model = px4.ThrustModel(max_thrust_n=30.0, fac=0.3)
    fields, _ = px4.attitude_target_from_rates_thrust(OMEGA_FLU, 17.3, model, 1, 1, 1234)
    sender = px4.MavlinkCodec(255, 0)
    receiver = px4.MavlinkCodec(1, 1)
    data = sender.pack(sender.mav.set_attitude_target_encode(
        fields.time_boot_ms, fields.target_system, fields.target_component, fields.type_mask,
        list(fields.q_wxyz), fields.body_roll_rate, fields.body_pitch_rate,
        fields.body_yaw_rate, fields.thrust))
    decoded = receiver.decode(data, datagram=True)
    assert decoded.bad_packets == 0 and len(decoded.messages) == 1
    received = px4.AttitudeTargetFields.from_message(decoded.messages[0])
    sp = px4.rates_thrust_from_attitude_target(received, model)
    assert sp.accepted and sp.rates_path and sp.offboard_signal
    np.testing.assert_allclose(frames.vector_frd_to_flu(sp.omega_frd_radps), OMEGA_FLU,
                               rtol=WIRE_RTOL)
    assert sp.thrust_n == pytest.approx(17.3, rel=WIRE_RTOL)
    np.testing.assert_allclose(sp.thrust_body_frd, [0.0, 0.0, -fields.thrust], rtol=WIRE_RTOL)


def _fields(type_mask, target_system=1, target_component=1, thrust=0.4):
    return px4.AttitudeTargetFields(
        time_boot_ms=0, target_system=target_system, target_component=target_component,
        type_mask=type_mask, q_wxyz=(1.0, 0.0, 0.0, 0.0), body_roll_rate=0.1,
        body_pitch_rate=-0.2, body_yaw_rate=0.3, thrust=thrust)


def test_type_mask_semantics():
    model = px4.ThrustModel(max_thrust_n=20.0)
    yaw_ignored = px4.rates_thrust_from_attitude_target(_fields(128 | 4), model)
    assert yaw_ignored.offboard_signal
    assert yaw_ignored.omega_frd_radps[:2] == pytest.approx([0.1, -0.2], abs=1e-12)
    assert math.isnan(yaw_ignored.omega_frd_radps[2])
    roll_pitch_ignored = px4.rates_thrust_from_attitude_target(_fields(128 | 1 | 2), model)
    assert np.isnan(roll_pitch_ignored.omega_frd_radps[:2]).all()
    assert roll_pitch_ignored.omega_frd_radps[2] == pytest.approx(0.3, abs=1e-12)
    throttle_ignored = px4.rates_thrust_from_attitude_target(_fields(128 | 64), model)
    assert not throttle_ignored.offboard_signal
    assert math.isnan(throttle_ignored.thrust_n)
    assert math.isnan(throttle_ignored.thrust_body_frd[2])
    attitude_path = px4.rates_thrust_from_attitude_target(_fields(0), model)
    assert not attitude_path.rates_path and not attitude_path.offboard_signal
    linear = px4.rates_thrust_from_attitude_target(_fields(128), model)
    assert linear.thrust_n == pytest.approx(8.0, abs=1e-12)
    assert linear.thrust_body_frd[2] == pytest.approx(-0.4, abs=1e-12)


def test_target_ids_as_px4_reads_them():
    model = px4.ThrustModel(max_thrust_n=20.0)
    assert px4.rates_thrust_from_attitude_target(_fields(128, 0, 0), model).accepted
    assert px4.rates_thrust_from_attitude_target(_fields(128, 1, 0), model).accepted
    wrong = px4.rates_thrust_from_attitude_target(_fields(128, 2, 1), model)
    assert not wrong.accepted and not wrong.offboard_signal
    assert not px4.rates_thrust_from_attitude_target(_fields(128, 1, 7), model).accepted


def test_attitude_target_fields_validation():
    with pytest.raises(ValueError, match='type_mask=300'):
        _fields(300)


def test_highres_imu_frd_gauss_to_si():
    assert px4.gauss_from_tesla(np.array([5e-5]))[0] == pytest.approx(0.5, abs=1e-12)
    force_flu = np.array([0.4, -1.3, 9.7])
    gyro_flu = np.array([0.02, -0.05, 0.11])
    mag_flu_t = np.array([2.1e-5, -0.6e-5, -4.3e-5])
    fields = px4.highres_imu_fields_from_flu(123456789, force_flu, gyro_flu, mag_flu_t)
    assert fields['zacc'] == pytest.approx(-9.7, abs=1e-12)
    assert fields['ymag'] == pytest.approx(0.06, abs=1e-12)
    codec = px4.MavlinkCodec(1, 1)
    decoded = px4.MavlinkCodec(255, 0).decode(
        codec.pack(codec.mav.highres_imu_encode(**fields)), datagram=True)
    sample = px4.imu_sample_from_highres_imu(decoded.messages[0])
    assert sample.time_usec == 123456789
    np.testing.assert_allclose(sample.specific_force_frd_mps2, [0.4, 1.3, -9.7],
                               rtol=WIRE_RTOL)
    np.testing.assert_allclose(sample.gyro_frd_radps, [0.02, 0.05, -0.11], rtol=WIRE_RTOL)
    np.testing.assert_allclose(sample.mag_frd_tesla, [2.1e-5, 0.6e-5, 4.3e-5], rtol=WIRE_RTOL)
    force_back, gyro_back, mag_back = sample.to_flu()
    np.testing.assert_allclose(force_back, force_flu, rtol=WIRE_RTOL)
    np.testing.assert_allclose(gyro_back, gyro_flu, rtol=WIRE_RTOL)
    np.testing.assert_allclose(mag_back, mag_flu_t, rtol=WIRE_RTOL)


def test_timesync_offset_formula():
    # Local clock = remote + 500 ns, 100 ns each way: sent at local 1000, the remote answers
    # at remote 600 (local 1100), received at local 1200.
    assert px4.timesync_offset_ns(ts1_ns=1000, tc1_ns=600, now_ns=1200) == 500


def test_codec_counts_malformed_input_and_keeps_good_messages():
    sender = px4.MavlinkCodec(1, 1)
    heartbeat = sender.pack(sender.mav.heartbeat_encode(2, 12, 0, 0, 3, 3))
    receiver = px4.MavlinkCodec(255, 0)
    garbage = bytes(range(1, 40))
    result = receiver.decode(garbage + heartbeat, datagram=True)
    assert result.bad_packets == 1 and len(result.messages) == 1
    corrupted = bytearray(heartbeat)
    corrupted[-1] ^= 0xFF
    assert receiver.decode(bytes(corrupted), datagram=True).bad_packets == 1
    truncated = receiver.decode(heartbeat[:7], datagram=True)
    assert truncated.bad_packets == 1 and truncated.truncated_bytes == 7
    # The truncated piece is dropped, so the next datagram decodes cleanly.
    assert len(receiver.decode(heartbeat, datagram=True).messages) == 1


def test_statustext_chunks():
    assert px4.statustext_chunks('') == ['']
    assert [len(c) for c in px4.statustext_chunks('x' * 120)] == [50, 50, 20]
    assert [len(c) for c in px4.statustext_chunks('x' * 100)] == [50, 50, 0]
    assert [len(c) for c in px4.statustext_chunks('x' * 50)] == [50]


def test_highres_imu_mag_bits_mark_a_new_magnetometer_sample():
    values = (np.array([0.4, -1.3, 9.7]), np.array([0.02, -0.05, 0.11]),
              np.array([2.1e-5, -0.6e-5, -4.3e-5]))
    fresh = px4.highres_imu_fields_from_flu(1000, *values)
    held = px4.highres_imu_fields_from_flu(2000, *values, mag_updated=False)
    accel_gyro = px4.HIGHRES_IMU_UPDATED_ACCEL | px4.HIGHRES_IMU_UPDATED_GYRO
    assert fresh['fields_updated'] == accel_gyro | px4.HIGHRES_IMU_UPDATED_MAG == 0b111111111
    assert held['fields_updated'] == accel_gyro == 0b000111111
    codec = px4.MavlinkCodec(1, 1)
    receiver = px4.MavlinkCodec(255, 0)
    samples = [px4.imu_sample_from_highres_imu(receiver.decode(
        codec.pack(codec.mav.highres_imu_encode(**fields)), datagram=True).messages[0])
        for fields in (fresh, held)]
    assert [s.mag_updated for s in samples] == [True, False]
    # One or two of the three bits is not a complete new vector.
    partial = px4.ImuSampleFrd(0, np.zeros(3), np.zeros(3), np.zeros(3),
                               accel_gyro | 0b011000000)
    assert not partial.mag_updated
