"""Seeded, bounded fuzzing of the input callbacks of the device and IMU nodes, in-process.

Each node is built in this process on the default context and never spun; the test calls its
input callback directly with random messages (names, array lengths, values including NaN,
infinities and 1e300, stamps from zero to far in the future) and captures what it publishes
by replacing its publishers. What must hold for every case: no exception escapes the
callback, and nothing non-finite (nor a rate above ``vehicle.max_body_rate``, nor a torque
above the limit) leaves the node. The device threads keep running meanwhile (the drivers'
ports refuse connections), as in a real process.

Nodes: ``winch_driver`` (``winch/command``), ``gimbal_driver`` (the board's bytes),
``imu_ingest`` (``mavlink/imu/raw``, ``mavlink/imu/mag``) and ``mavlink_bridge``
(``cmd/body_rate_thrust`` and MAVLink from the autopilot).
"""

from __future__ import annotations

import contextlib
import math
import socket
import time

import numpy as np
import pytest
from geometry_msgs.msg import TwistStamped
from sensor_msgs.msg import Imu, JointState, MagneticField

from fakes import MemoryLink
from tethered_uav_ros.core.params import params_file_args
from tethered_uav_ros.protocols import mavlink_px4 as px4
from tethered_uav_ros.protocols.gimbal_board import GimbalFrame, encode_gimbal_line

CASES = 1500
EXTREMES = (math.nan, math.inf, -math.inf, 1e300, -1e300, 1e39, 0.0, 5e-324)


class CapturingPublisher:
    """Stands in for an rclpy publisher: keeps every message."""

    def __init__(self) -> None:
        self.messages: list = []

    def publish(self, msg) -> None:
        self.messages.append(msg)


@contextlib.contextmanager
def in_process(factory, params_text: str, tmp_path, *extra: str):
    import rclpy
    params = tmp_path / 'fuzz.yaml'
    params.write_text(params_text)
    args = ['--ros-args', *params_file_args('cable'), '--params-file',
            str(params), *extra]
    rclpy.init(args=args)
    node = None
    try:
        node = factory()
        yield node
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


def refused_url() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(('127.0.0.1', 0))
        return f'socket://127.0.0.1:{sock.getsockname()[1]}'


def _value(rng: np.random.Generator) -> float:
    return float(rng.choice(EXTREMES)) if rng.random() < 0.3 else float(rng.normal(0.0, 30.0))


_LAST_NOW = [0.0]


def _stamp(rng: np.random.Generator, msg) -> None:
    """A stamp: now (most), a little behind the previous one, zero, far ahead, far behind, or
    random.

    "Now" stamps increase by at least 0.6 ms whatever the speed of the loop (two calls can
    read the same clock value; imu_ingest rejects IMU samples less than 1/max_rate = 0.5 ms
    apart), so how many samples pass the order and rate checks depends on the seed alone,
    not on the load of the machine (the run time of the callbacks had spaced them before
    their suppressed warnings got cheap); the step back of 5 ms exercises the order check.
    """
    choice = rng.random()
    if choice < 0.55:
        t = _LAST_NOW[0] = max(time.time(), _LAST_NOW[0] + 6e-4)
    elif choice < 0.6:
        t = _LAST_NOW[0] - 0.005
    elif choice < 0.7:
        t = 0.0
    elif choice < 0.8:
        t = time.time() + 3600.0
    elif choice < 0.9:
        t = time.time() - 3600.0
    else:
        t = float(rng.uniform(0.0, 2 ** 31 - 1))
    msg.header.stamp.sec = int(t)
    msg.header.stamp.nanosec = int((t - int(t)) * 1e9) % 1_000_000_000


def _joint_state(rng: np.random.Generator, pool: tuple[str, ...]) -> JointState:
    msg = JointState()
    _stamp(rng, msg)
    names = [str(rng.choice(pool)) for _ in range(int(rng.integers(0, 4)))]
    msg.name = names
    for field in ('position', 'velocity', 'effort'):
        length = len(names) if rng.random() < 0.8 else int(rng.integers(0, 5))
        setattr(msg, field, [_value(rng) for _ in range(length)])
    return msg


def test_fuzz_winch_command_callback(isolated_ros_env, tmp_path):
    from tethered_uav_ros.nodes.winch_driver import WinchDriverNode
    rng = np.random.default_rng(2201)
    params = f'/**/winch_driver:\n  ros__parameters:\n    port_url: {refused_url()}\n'
    with in_process(WinchDriverNode, params, tmp_path) as node:
        limit = node.supervisor.limits.torque_limit_nm
        clamps = 0
        for _ in range(CASES):
            node._on_command(_joint_state(rng, ('link_length', 'elevation', 'x', '')))
            with node.device.lock:
                torque = node.supervisor.commanded_torque_nm
                phase_torque, _ = node.supervisor.output(time.monotonic())
                clamps = node.supervisor.clamps
            assert math.isfinite(torque) and abs(torque) <= limit
            assert math.isfinite(phase_torque) and abs(phase_torque) <= limit
        counts = node.counts
        assert counts['rejected_commands'] > 100 and clamps > 10, counts
        assert node._stamps.gate.rejected > 100


def test_fuzz_gimbal_bytes(isolated_ros_env, tmp_path):
    from tethered_uav_ros.nodes.gimbal_driver import GimbalDriverNode
    rng = np.random.default_rng(2203)
    params = f'/**/gimbal_driver:\n  ros__parameters:\n    port_url: {refused_url()}\n'
    with in_process(GimbalDriverNode, params, tmp_path) as node:
        publisher = node._publisher = CapturingPublisher()
        for seq in range(CASES):
            frame = GimbalFrame(seq, int(rng.integers(0, 2 ** 32)), int(rng.integers(4096)),
                                int(rng.integers(4096)), int(rng.choice([0, 0, 0x1, 0x100])))
            data = bytearray(encode_gimbal_line(frame) * int(rng.integers(1, 4)))
            for _ in range(int(rng.integers(0, 3))):
                data[int(rng.integers(len(data)))] = int(rng.integers(256))
            if rng.random() < 0.1:
                data += bytes(rng.integers(0, 256, int(rng.integers(1, 500)), dtype=np.uint8))
            with node.device.lock:
                node._process(bytes(data), int(rng.integers(0, 2 ** 62)))
        assert len(publisher.messages) > 500
        for msg in publisher.messages:
            assert list(msg.name) == ['elevation', 'azimuth']
            assert all(math.isfinite(v) and abs(v) <= math.pi for v in msg.position)


def _imu(rng: np.random.Generator) -> Imu:
    msg = Imu()
    _stamp(rng, msg)
    msg.header.frame_id = str(rng.choice(['base_link_frd', 'imu_link', '']))
    a, w = msg.linear_acceleration, msg.angular_velocity
    a.x, a.y, a.z = (_value(rng) for _ in range(3))
    w.x, w.y, w.z = (_value(rng) * 0.1 for _ in range(3))
    return msg


def _mag(rng: np.random.Generator) -> MagneticField:
    msg = MagneticField()
    _stamp(rng, msg)
    f = msg.magnetic_field
    f.x, f.y, f.z = (_value(rng) * 1e-6 for _ in range(3))
    return msg


def test_fuzz_imu_ingest_callbacks(isolated_ros_env, tmp_path):
    from tethered_uav_ros.nodes.imu_ingest import ImuIngestNode
    rng = np.random.default_rng(2207)
    params = '/**/imu_ingest:\n  ros__parameters:\n    calibration_duration_s: 0.0\n'
    with in_process(ImuIngestNode, params, tmp_path) as node:
        imu_out = node._imu_pub = CapturingPublisher()
        mag_out = node._mag_pub = CapturingPublisher()
        for _ in range(CASES):
            if rng.random() < 0.8:
                node._on_imu(_imu(rng))
            else:
                node._on_mag(_mag(rng))
        assert len(imu_out.messages) > 100 and len(mag_out.messages) > 10
        for msg in imu_out.messages:
            a, w = msg.linear_acceleration, msg.angular_velocity
            assert all(math.isfinite(v) for v in (a.x, a.y, a.z, w.x, w.y, w.z))
            assert all(math.isfinite(v) for v in (*msg.linear_acceleration_covariance,
                                                  *msg.angular_velocity_covariance))
        for msg in mag_out.messages:
            f = msg.magnetic_field
            assert all(math.isfinite(v) for v in (f.x, f.y, f.z))


def _twist(rng: np.random.Generator) -> TwistStamped:
    msg = TwistStamped()
    _stamp(rng, msg)
    scale = 10.0 ** int(rng.integers(0, 300))
    w = msg.twist.angular
    with np.errstate(over='ignore'):
        w.x, w.y, w.z = (float(np.float64(_value(rng)) * scale) for _ in range(3))
        msg.twist.linear.z = float(np.float64(_value(rng)) * scale)
    return msg


def test_fuzz_mavlink_bridge_command_callback_and_autopilot_input(isolated_ros_env, tmp_path):
    from tethered_uav_ros.nodes.mavlink_bridge import MavlinkBridgeNode
    rng = np.random.default_rng(2209)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(('127.0.0.1', 0))
        port = sock.getsockname()[1]
    # The "now" stamps run ahead of the clock by up to 0.6 ms per case when the loop is faster
    # than that (_stamp); the default 0.5 s future limit then refused a number of commands
    # that depended on the machine's speed (a full suite run sent exactly 100, the bound).
    # 60 s keeps every drifted "now" plausible and still refuses the stamps an hour ahead.
    params = (f'/**/mavlink_bridge:\n  ros__parameters:\n    connection_url: '
              f'udpin:127.0.0.1:{port}\n    stamp_limits:\n      max_future_s: 60.0\n')
    with in_process(MavlinkBridgeNode, params, tmp_path) as node:
        link = MemoryLink()
        imu_out = node._imu_pub = CapturingPublisher()
        node._mag_pub = CapturingPublisher()
        with node.device.lock:
            node.core._transport.close()
            node.core._transport = link
        max_rate = node.core.config.max_body_rate_rad_s
        autopilot = px4.MavlinkCodec(1, 1)
        for _ in range(CASES):
            node._on_command(_twist(rng))
            if rng.random() < 0.3:
                with np.errstate(invalid='ignore'):
                    fields = px4.highres_imu_fields_from_flu(
                        int(rng.integers(2 ** 40)), np.array([_value(rng) for _ in range(3)]),
                        np.array([_value(rng) for _ in range(3)]) * 0.01,
                        np.array([_value(rng) for _ in range(3)]) * 1e-6,
                        bool(rng.integers(2)))
                fields = {k: (float(np.clip(v, -3e38, 3e38)) if isinstance(v, float) else v)
                          for k, v in fields.items()}
                with node.device.lock:
                    link.inbox.append(autopilot.pack(autopilot.mav.highres_imu_encode(**fields)))
        # Let the device thread read what is left in the inbox.
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            with node.device.lock:
                if not link.inbox:
                    break
            time.sleep(0.01)
        with node.device.lock:
            sent = list(link.sent)
            status = node.core.status(time.monotonic())
    codec = px4.MavlinkCodec(255, 0)
    setpoints = [m for data in sent for m in codec.decode(data, datagram=True).messages
                 if m.get_type() == 'SET_ATTITUDE_TARGET']
    assert len(setpoints) > 100 and status.rate_clamped > 50
    for sp in setpoints:
        rates = np.array([sp.body_roll_rate, sp.body_pitch_rate, sp.body_yaw_rate])
        assert np.all(np.isfinite(rates)) and np.linalg.norm(rates) <= max_rate * (1 + 1e-6)
        assert 0.0 <= sp.thrust <= 1.0
    assert status.rx_nonfinite > 10 and imu_out.messages
    for msg in imu_out.messages:
        a, w = msg.linear_acceleration, msg.angular_velocity
        assert all(math.isfinite(v) for v in (a.x, a.y, a.z, w.x, w.y, w.z))


pytestmark = pytest.mark.timeout(120)
