"""Hostile inputs at the package's boundaries, without ROS: each test reproduces a bug found by
trying the inputs of issue 11 (they failed before the fixes) and states what must hold now.

- the MAVLink bridge core: any finite command is bounded (body rates to
  ``vehicle.max_body_rate``, thrust to the thrust model's range), a rate of 1e39 rad/s no
  longer raises ``OverflowError`` in the float32 packing, a packing error is counted, and a
  HIGHRES_IMU with NaN fields is counted and dropped;
- the gimbal line parser is linear in its input (a flood of ``$`` was quadratic);
- a stamp implausibly far from its receive time is rejected and does not poison the next
  sample (one IMU sample stamped 1 h ahead used to make every later sample out of order).
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from fakes import MemoryLink
from tethered_uav_ros.core.health import LogThrottle, StampGate, StampLimits
from tethered_uav_ros.drivers.mavlink_bridge import (BridgeCallbacks, BridgeConfig,
                                                     MavlinkBridgeCore)
from tethered_uav_ros.estimation.imu_preprocessing import (ImuIngestConfig, ImuPreprocessor,
                                                           ImuResult)
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.protocols.gimbal_board import (CorruptCause, GimbalBoardCalibration,
                                                     GimbalCalibration, GimbalLineParser)
from tethered_uav_ros.protocols.mavlink_setpoints import RatesThrustSetpoint

THRUST_MODEL = px4.ThrustModel(max_thrust_n=30.0, fac=0.3)
MAX_RATE = 5.0
# SET_ATTITUDE_TARGET carries the rates as float32: relative rounding 2^-24 ~ 6e-8.
FLOAT32_RTOL = 1e-6


def _bridge(callbacks: BridgeCallbacks | None = None) -> tuple[MavlinkBridgeCore, MemoryLink]:
    link = MemoryLink()
    config = BridgeConfig(thrust_model=THRUST_MODEL, max_body_rate_rad_s=MAX_RATE,
                          timesync_rate_hz=0.0, highres_imu_rate_hz=0.0)
    return MavlinkBridgeCore(config, callbacks, transport=link), link


def _setpoints(link: MemoryLink) -> list:
    codec = px4.MavlinkCodec(1, 1)
    messages = [m for data in link.sent for m in codec.decode(data, datagram=True).messages]
    return [m for m in messages if m.get_type() == 'SET_ATTITUDE_TARGET']


@pytest.mark.parametrize('omega', [(1e39, 0.0, 0.0), (1e30, -1e30, 2e30), (1000.0, 0.0, 0.0),
                                   (-3.0, 4.0, 0.0 * 1e308), (1e308, 1e308, -1e308)])
def test_bridge_bounds_any_finite_rate_to_the_limit_and_never_raises(omega):
    bridge, link = _bridge()
    # 1e39 rad/s raised OverflowError in the float32 packing and killed the bridge process;
    # 1e30 and 1000 rad/s were sent unclamped.
    bridge.set_command(0.0, np.array(omega), 12.0)
    (sent,) = _setpoints(link)
    rates_frd = np.array([sent.body_roll_rate, sent.body_pitch_rate, sent.body_yaw_rate])
    norm = float(np.linalg.norm(omega / np.max(np.abs(omega))) * np.max(np.abs(omega)))
    expected = min(norm, MAX_RATE)
    assert np.all(np.isfinite(rates_frd))
    assert np.linalg.norm(rates_frd) == pytest.approx(expected, rel=FLOAT32_RTOL)
    # The direction is kept (FRD = (p, -q, -r) of FLU).
    direction = np.array(omega) / np.max(np.abs(omega))
    direction_frd = direction * np.array([1.0, -1.0, -1.0])
    np.testing.assert_allclose(rates_frd / np.linalg.norm(rates_frd),
                               direction_frd / np.linalg.norm(direction_frd), atol=1e-6)
    status = bridge.status(0.0)
    assert status.rate_clamped == int(norm > MAX_RATE) and status.pack_errors == 0


@pytest.mark.parametrize('thrust_n, normalized', [(1e300, 1.0), (-1e300, 0.0), (1e39, 1.0)])
def test_bridge_clamps_any_finite_thrust_to_the_model_range(thrust_n, normalized):
    bridge, link = _bridge()
    bridge.set_command(0.0, np.zeros(3), thrust_n)
    (sent,) = _setpoints(link)
    assert sent.thrust == normalized and bridge.status(0.0).thrust_clamped == 1


@pytest.mark.parametrize('omega, thrust_n', [((math.nan, 0.0, 0.0), 10.0),
                                             ((0.0, math.inf, 0.0), 10.0),
                                             ((0.0, 0.0, 0.0), -math.inf),
                                             ((0.0, 0.0), 10.0)])
def test_bridge_refuses_non_finite_commands_without_sending(omega, thrust_n):
    bridge, link = _bridge()
    with pytest.raises(ValueError):
        bridge.set_command(0.0, np.array(omega), thrust_n)
    assert not link.sent and bridge.status(0.0).command_state == 'none'


def test_a_packing_error_is_counted_and_the_stream_goes_on(monkeypatch):
    bridge, link = _bridge()
    calls = {'n': 0}
    pack = bridge._codec.pack

    def failing_pack(msg):
        calls['n'] += 1
        if calls['n'] == 1:
            raise struct.error('required argument is not a float')
        return pack(msg)

    monkeypatch.setattr(bridge._codec, 'pack', failing_pack)
    bridge.set_command(0.0, np.array([0.1, 0.2, 0.3]), 10.0)
    assert bridge.status(0.0).pack_errors == 1 and not _setpoints(link)
    bridge.tick(0.011)
    assert len(_setpoints(link)) == 1 and bridge.status(0.011).setpoints_sent == 1


def _highres_imu_datagram(**overrides: float) -> bytes:
    autopilot = px4.MavlinkCodec(1, 1)
    fields = px4.highres_imu_fields_from_flu(1_000_000, np.array([0.0, 0.0, 9.8]),
                                             np.zeros(3), np.array([2e-5, 0.0, -4e-5]))
    fields.update(overrides)
    return autopilot.pack(autopilot.mav.highres_imu_encode(**fields))


@pytest.mark.parametrize('field', ['xacc', 'ygyro', 'zgyro', 'xmag'])
def test_non_finite_highres_imu_is_counted_and_never_passed_on(field):
    received = []
    bridge, link = _bridge(BridgeCallbacks(on_imu=lambda sample, t: received.append(sample)))
    link.inbox += [_highres_imu_datagram(**{field: math.nan}), _highres_imu_datagram(),
                   _highres_imu_datagram(**{field: math.inf})]
    bridge.poll(0.0)
    # NaN fields were published on mavlink/imu/raw before.
    assert bridge.status(0.0).rx_nonfinite == 2 and len(received) == 1
    sample = received[0]
    values = (sample.specific_force_frd_mps2, sample.gyro_frd_radps, sample.mag_frd_tesla)
    assert all(np.all(np.isfinite(v)) for v in values)


def test_rates_thrust_setpoint_keeps_small_rates_and_refuses_a_bad_limit():
    setpoint = RatesThrustSetpoint.bounded((0.3, -0.7, 1.1), 11.0, MAX_RATE)
    assert setpoint.omega_flu_radps == (0.3, -0.7, 1.1) and not setpoint.rate_clamped
    with pytest.raises(ValueError, match='max_rate_rad_s'):
        RatesThrustSetpoint.bounded((0.0, 0.0, 0.0), 1.0, math.inf)


class ScanCountingBuffer(bytearray):
    """A bytearray that adds up the bytes its searches cover (a measure of work, not time)."""

    scanned = 0

    def _span(self, start, end) -> int:
        start = 0 if start is None else start
        end = len(self) if end is None else end
        return max(0, end - start)

    def find(self, sub, start=None, end=None):
        self.scanned += self._span(start, end)
        return super().find(sub, *(a for a in (start, end) if a is not None))

    def rfind(self, sub, start=None, end=None):
        self.scanned += self._span(start, end)
        return super().rfind(sub, *(a for a in (start, end) if a is not None))

    def count(self, sub, start=None, end=None):
        self.scanned += self._span(start, end)
        return super().count(sub, *(a for a in (start, end) if a is not None))


@pytest.mark.parametrize('pattern', [b'$', b'$G', b'x$$\r'])
def test_gimbal_parser_work_is_linear_in_a_flood(pattern):
    calibration = GimbalCalibration(zero_offset_counts=0, direction=1, counts_per_rev=4096)
    parser = GimbalLineParser(GimbalBoardCalibration(calibration, calibration))
    parser._buffer = ScanCountingBuffer()
    size = 64 * 1024
    # The old loop searched the whole buffer for the line end once per '$': about
    # size^2 / 2 = 2e9 bytes for 64 KiB of '$' (130-180 ms). A linear parser scans each
    # byte a few times; 8 bytes per byte leaves room for the searches it does.
    assert parser.feed((pattern * size)[:size]) == []
    assert parser._buffer.scanned <= 8 * size
    assert parser.stats.corrupt[CorruptCause.TRUNCATED] > 0 or \
        parser.stats.corrupt[CorruptCause.TOO_LONG] > 0
    assert len(parser._buffer) <= 82


def test_one_far_future_stamp_is_rejected_and_the_next_sample_passes():
    gate = StampGate(StampLimits(max_future_s=0.5, max_age_s=2.0))
    pre = ImuPreprocessor(ImuIngestConfig(calibration_duration_s=0.0))
    accel, gyro = (0.0, 0.0, -9.8), (0.0, 0.0, 0.0)
    now_s = 1_800_000_000.0
    accepted = []
    for k, stamp_s in enumerate([now_s, now_s + 3600.0, now_s + 0.01, now_s + 0.02]):
        receive_s = now_s + 0.01 * k
        if gate.check(stamp_s, receive_s) is None:
            accepted.append(pre.process((stamp_s, accel, gyro)))
    # Without the gate the 1 h stamp was accepted and the two samples after it rejected as
    # out of order (until the clock caught up, an hour later).
    assert gate.future == 1 and gate.past == 0
    assert [type(r) for r in accepted] == [ImuResult] * 3
    assert pre.rejected['timestamp_order'] == 0


@pytest.mark.parametrize('stamp_s, receive_s, reason', [
    (100.0, 103.0, 'before its receive time'), (104.0, 103.0, 'after its receive time'),
    (math.nan, 103.0, 'not a time'), (0.0, 103.0, 'before its receive time')])
def test_stamp_gate_names_the_offset_and_the_limit(stamp_s, receive_s, reason):
    gate = StampGate(StampLimits(max_future_s=0.5, max_age_s=2.0))
    assert reason in gate.check(stamp_s, receive_s)
    assert gate.check(102.0, 103.0) is None and gate.check(103.4, 103.0) is None


def test_an_unstamped_command_passes_where_allowed():
    gate = StampGate(StampLimits(), allow_unstamped=True)
    assert gate.check(0.0, 1e9) is None and gate.counts()['unstamped'] == 1


def test_log_throttle_is_due_once_per_period_and_counts_the_rest():
    """The check a per-message warning makes before calling the logger (LogThrottle)."""
    clock = [100.0]
    throttle = LogThrottle(5.0, clock=lambda: clock[0])
    assert throttle.due()
    clock[0] += 4.999
    assert not throttle.due() and not throttle.due()
    assert throttle.suppressed == 2
    clock[0] += 0.001
    assert throttle.due() and throttle.suppressed == 0
    for bad in (0.0, -1.0, float('nan'), float('inf')):
        with pytest.raises(ValueError, match='period_s'):
            LogThrottle(bad)
