"""Node ``gimbal_driver``: the two-axis gimbal encoder board -> ``gimbal/joint_state``.

A thin adapter on :mod:`tethered_uav_ros.protocols.gimbal_board` (see
``docs/gimbal_protocol.md`` and ``docs/nodes_drivers.md``). A :class:`DeviceThread` waits on
the port (``select``, at most ``read_timeout_s``), reads whatever bytes have arrived, feeds them
to :class:`GimbalLineParser` and publishes every accepted line at once, from that thread, as
``sensor_msgs/JointState`` with names ``elevation`` (phi) and ``azimuth`` (delta), positions
[rad] in ``F_C`` (4.1), sensor-data QoS. The executor runs only the diagnostics timer.

- Threading: the device thread owns the port and the parser; the counters, rates and
  staleness it updates are guarded by the thread's lock, under which the diagnostics timer
  reads them. Stopping the node (SIGINT / SIGTERM, ``destroy_node``) wakes a reconnection
  wait at once and otherwise waits at most ``read_timeout_s`` for the blocked read, then
  closes the port. The port must be selectable: a serial device or ``socket://``.
- Validity: a message is published only when both axes of the line are valid, so every
  message is one consistent, NaN-free sample of the link direction; lines with a faulty axis
  are counted per axis and reported on ``/diagnostics``.
- Stamps: the host receive time (node clock) of the read that delivered the line. When one
  read delivers several lines, the older ones are stamped earlier by their device-clock
  spacing to the newest (``device_time_us`` differences modulo 2^32), so the samples keep
  their spacing; the device clock itself is not used as a time base (its offset and
  drift are unknown).
- Corrupt lines (by cause), sequence gaps, repeats and resyncs, the rate against
  ``expected_rate_hz`` and the age of the last sample go to ``/diagnostics``; a failed port
  (an error of the wait or the read, or an end of file) is closed and reopened with a bounded
  exponential backoff, in the device thread.
"""

from __future__ import annotations

import select
import time
from typing import Any, Mapping

from rclpy.node import Node
from rclpy.time import Time
from sensor_msgs.msg import JointState

from tethered_uav_ros.core.health import DiagnosticsSettings
from tethered_uav_ros.drivers.device_link import DeviceLinkConfig, ReconnectBackoff
from tethered_uav_ros.drivers.gimbal import (MIN_RATE_FRACTION, EncoderAxisConfig,
                                             GimbalDriverConfig, backdates_ns)
from tethered_uav_ros.protocols.gimbal_board import (CorruptCause, GimbalBoardCalibration,
                                                     GimbalLineParser, GimbalSample,
                                                     GimbalStatus)
from tethered_uav_ros.protocols.odrive_ascii import SerialLike, open_serial_port
from tethered_uav_ros.ros.device_thread import DeviceThread
from tethered_uav_ros.ros.diagnostics import (ERROR, OK, WARN, DiagnosticsPublisher,
                                              RateMeter, Staleness, StartupReport)
from tethered_uav_ros.ros.messages import joint_state
from tethered_uav_ros.ros.parameters import config_entries, declare_config
from tethered_uav_ros.ros.process import run_node
from tethered_uav_ros.ros.qos import SENSOR

ELEVATION = 'elevation'
AZIMUTH = 'azimuth'
JOINT_NAMES = (ELEVATION, AZIMUTH)
"""Joint names of ``gimbal/joint_state``: axis 0 = elevation phi, axis 1 = azimuth delta."""

READ_CHUNK_BYTES = 4096
"""Bytes asked for per read; reads repeat while they come back full."""

MAX_READS_PER_WAKE = 16
"""Bounds the bytes parsed between two waits when the board streams faster than the node
drains it (the next wait returns at once, so nothing is lost)."""

STOP_MARGIN_S = 1.0
"""Added to ``read_timeout_s`` for the wait for the device thread when the node stops."""

#: Everything ``--help`` lists, in the order of ``docs/nodes_drivers.md``.
GIMBAL_PARAMETERS = (config_entries(DeviceLinkConfig)
                     + config_entries(EncoderAxisConfig, f'{ELEVATION}.')
                     + config_entries(EncoderAxisConfig, f'{AZIMUTH}.')
                     + config_entries(GimbalDriverConfig) + config_entries(DiagnosticsSettings))


class GimbalDriverNode(Node):
    """Adapts the ``$GMB`` byte stream of the encoder board to ``gimbal/joint_state``.

    :attr:`device` is the :class:`DeviceThread` doing the port I/O; it starts with the node.
    """

    NODE_NAME = 'gimbal_driver'

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.link = declare_config(self, DeviceLinkConfig)
        axes = {axis: declare_config(self, EncoderAxisConfig, prefix=f'{axis}.').calibration()
                for axis in JOINT_NAMES}
        self.calibration = GimbalBoardCalibration(**axes)
        self.config = declare_config(self, GimbalDriverConfig, apply=self._apply_config)
        diagnostics = declare_config(self, DiagnosticsSettings)
        self.parser = GimbalLineParser(self.calibration)
        self._backoff = ReconnectBackoff(self.link.reconnect_min_s, self.link.reconnect_max_s)
        self._port: SerialLike | None = None
        self._rate = RateMeter()
        self._stale = Staleness(self.config.stale_timeout_s)
        self.counts: dict[str, int] = {name: 0 for name in (
            'published', 'invalid_lines', 'invalid_elevation', 'invalid_azimuth',
            'board_resets', 'connects', 'link_errors')}
        self._last_status = 0
        self._last_valid = True
        self._reported_problems = 0

        self._publisher = self.create_publisher(JointState, 'gimbal/joint_state', SENSOR)
        self.device = DeviceThread(self, 'port', self._step)
        self._lock = self.device.lock
        self._diagnostics = DiagnosticsPublisher(self, self.get_name(),
                                                 hardware_id=self.link.port_url,
                                                 period_s=diagnostics.diagnostics_period_s)
        self._diagnostics.add('gimbal', self.status)
        self.startup = StartupReport(
            self, f'encoder board at {self.config.expected_rate_hz:g} Hz, '
            f'{self.calibration.elevation.counts_per_rev} / '
            f'{self.calibration.azimuth.counts_per_rev} counts per revolution',
            [f'lines from {self.link.port_url}'], self._diagnostics)
        self.device.start()

    def _apply_config(self, config: GimbalDriverConfig) -> None:
        with self._lock:
            self.config = config
            self._stale.timeout_s = config.stale_timeout_s

    # --- port (device thread) ------------------------------------------------------------

    def _step(self) -> None:
        """One wait on the port and what it delivered; or one reconnection attempt."""
        if self.device.stopping:
            # destroy_node is stopping the thread: no new connection.
            return
        port = self._port
        if port is None:
            self._reconnect()
            return
        try:
            readable, _, _ = select.select([port], [], [], self.config.read_timeout_s)
            if not readable:
                return
            data = self._read_available(port)
        except (OSError, ValueError) as exc:
            # pyserial's SerialException (a lost device, a closed socket) is an OSError; a
            # port closed under the wait makes select see fd -1, a ValueError.
            self._on_link_error(exc)
            return
        if not data:
            # Readable but empty is an end of file; waiting again would spin.
            self._on_link_error(OSError('the port reports data but delivers none'))
            return
        receive_ns = self.get_clock().now().nanoseconds
        with self._lock:
            self._process(data, receive_ns)

    def _reconnect(self) -> None:
        now_s = time.monotonic()
        with self._lock:
            wait_s = self._backoff.next_attempt_s - now_s
        if wait_s > 0.0:
            self.device.wait(wait_s)
            return
        url = self.link.port_url
        try:
            # timeout 0: reads return at once with what has arrived; select does the waiting.
            port = open_serial_port(url, 0.0)
        except (OSError, ValueError) as exc:
            # pyserial's SerialException is an OSError; a malformed URL is a ValueError.
            self._connect_failed(url, str(exc), now_s)
            return
        try:
            port.fileno()
        except (OSError, ValueError) as exc:
            # io.UnsupportedOperation (both): e.g. loop://, which select cannot wait on.
            port.close()
            self._connect_failed(url, f'the port cannot be waited on: {exc}', now_s)
            return
        with self._lock:
            self._port = port
            # A new connection starts a new numbering; do not count the jump as a gap.
            self.parser.reset_sequence()
            self._backoff.success()
            self.counts['connects'] += 1
        self.get_logger().info(f'{self.NODE_NAME}: connected to {url}')

    def _connect_failed(self, url: str, cause: str, now_s: float) -> None:
        with self._lock:
            delay_s = self._backoff.failure(now_s)
        self.get_logger().warn(
            f'{self.NODE_NAME}: cannot open {url} ({cause}). Check that the encoder board '
            'is powered and connected and port_url (a serial device or socket://); retrying '
            f'in {delay_s:.2f} s.', throttle_duration_sec=10.0)

    def _on_link_error(self, exc: Exception) -> None:
        try:
            self._port.close()
        except OSError:
            # The port is already broken; closing is only housekeeping.
            pass
        with self._lock:
            self._port = None
            self.counts['link_errors'] += 1
            delay_s = self._backoff.failure(time.monotonic())
        self.get_logger().error(
            f"{self.NODE_NAME}: link to {self.link.port_url} failed ({exc}). Check the "
            f'cable and power; reconnecting in {delay_s:.2f} s.', throttle_duration_sec=5.0)

    @staticmethod
    def _read_available(port: SerialLike) -> bytes:
        chunks = []
        for _ in range(MAX_READS_PER_WAKE):
            chunk = port.read(READ_CHUNK_BYTES)
            if chunk:
                chunks.append(chunk)
            if len(chunk) < READ_CHUNK_BYTES:
                break
        return b''.join(chunks)

    # --- samples (device thread, under the lock) -----------------------------------------

    def _process(self, data: bytes, receive_ns: int) -> None:
        samples = self.parser.feed(data)
        for sample, behind_ns in zip(samples, backdates_ns(samples)):
            self._last_status = int(sample.status)
            if sample.status & GimbalStatus.BOARD_RESET:
                self.counts['board_resets'] += 1
            self._last_valid = sample.elevation_valid and sample.azimuth_valid
            if not self._last_valid:
                self._count_invalid(sample)
                continue
            stamp = Time(nanoseconds=receive_ns - behind_ns,
                         clock_type=self.get_clock().clock_type).to_msg()
            self.startup.arrived(f'lines from {self.link.port_url}')
            self._publisher.publish(joint_state(stamp, JOINT_NAMES,
                                                position=[sample.elevation_rad,
                                                          sample.azimuth_rad]))
            self.counts['published'] += 1
            self._rate.tick()
            self._stale.mark()

    def _count_invalid(self, sample: GimbalSample) -> None:
        self.counts['invalid_lines'] += 1
        if not sample.elevation_valid:
            self.counts['invalid_elevation'] += 1
        if not sample.azimuth_valid:
            self.counts['invalid_azimuth'] += 1
        self.get_logger().warn(
            f'{self.NODE_NAME}: encoder fault {GimbalStatus(sample.status & 0xFF)!r} '
            f'(status 0x{int(sample.status):04X}); the sample is not published. Check the '
            'magnet distance and the encoder wiring.', throttle_duration_sec=5.0)

    # --- diagnostics ---------------------------------------------------------------------

    def status(self) -> tuple[int, str, Mapping[str, Any]]:
        """Return the ``/diagnostics`` status: level, message and key values (any thread)."""
        with self._lock:
            return self._status_locked()

    def _status_locked(self) -> tuple[int, str, Mapping[str, Any]]:
        now_s = time.monotonic()
        stats = self.parser.stats
        rate_hz = self._rate.rate_hz(now_s)
        problems_total = (stats.corrupt_total + stats.seq_gaps + stats.seq_repeats
                          + stats.seq_resyncs + self.counts['invalid_lines'])
        new_problems = problems_total - self._reported_problems
        self._reported_problems = problems_total
        level, problems = OK, []
        if new_problems > 0:
            level, problems = WARN, [f'{new_problems} corrupt, invalid or missing lines']
        if not self._last_valid:
            level, problems = WARN, problems + ['encoder fault in the last line']
        if rate_hz < MIN_RATE_FRACTION * self.config.expected_rate_hz:
            level, problems = WARN, problems + [f'rate {rate_hz:.4g} Hz below expected '
                                                f"{self.config.expected_rate_hz:.4g} Hz"]
        if self._stale.level(now_s) > OK:
            level, problems = self._stale.level(now_s), ['no valid samples within '
                                                         'stale_timeout_s'] + problems
        if self._port is None:
            level, problems = ERROR, ['disconnected']
        values: dict[str, Any] = {
            'connected': self._port is not None, 'rate_hz': rate_hz,
            'expected_rate_hz': self.config.expected_rate_hz, 'age_s': self._stale.age_s(now_s),
            'lines_ok': stats.lines_ok, 'corrupt_total': stats.corrupt_total,
            'seq_gaps': stats.seq_gaps, 'lines_missed': stats.lines_missed,
            'seq_repeats': stats.seq_repeats, 'seq_resyncs': stats.seq_resyncs,
            'bytes_discarded': stats.bytes_discarded, 'last_status': f'0x{self._last_status:04X}',
            'reconnect_failures': self._backoff.failures}
        values.update({f'corrupt_{cause.value}': stats.corrupt[cause] for cause in CorruptCause})
        values.update(self.counts)
        return level, '; '.join(problems) or 'ok', values

    def destroy_node(self) -> None:
        """Stop the device thread, close the port, then destroy the node."""
        self.device.stop(self.config.read_timeout_s + STOP_MARGIN_S)
        with self._lock:
            port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except OSError:
                pass
        super().destroy_node()


DESCRIPTION = ('Gimbal driver: two-axis encoder board ($GMB lines) -> gimbal/joint_state '
               '(elevation, azimuth [rad] in F_C).')


def main(args: list[str] | None = None) -> None:
    """Console-script entry point ``gimbal_driver``."""
    run_node(GimbalDriverNode, args, description=DESCRIPTION, parameters=GIMBAL_PARAMETERS)


if __name__ == '__main__':
    main()
