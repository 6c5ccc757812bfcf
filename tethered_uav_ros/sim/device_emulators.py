"""Emulators of the winch motor controller and the gimbal encoder board on TCP sockets.

Each emulator is a TCP server on 127.0.0.1 speaking the device's real protocol, so the
drivers run unchanged against ``socket://127.0.0.1:<port>`` (pyserial's
``serial_for_url``). Like a serial port, a server talks to one client at a time; a
client that disconnects may reconnect. Both take their physical state from a callable
supplied by the simulator, have fault injection for tests, ``start()``/``stop()`` (which
joins the threads and closes the sockets) and work as context managers.

- :class:`ODriveAsciiEmulator`: the ODrive ASCII subset of ``docs/winch_odrive.md``
  (``c``, ``f``, ``u``, ``r``, ``w``, ``sc``, optional checksums) with the watchdog.
- :class:`GimbalBoardEmulator`: the ``$GMB`` line stream of ``docs/gimbal_protocol.md``.
"""

import abc
import math
import select
import socket
import threading
import time
from typing import Callable

import numpy as np

from tethered_uav_ros.protocols.gimbal_board import (
    DEVICE_TIME_MODULUS, encode_gimbal_line, GimbalBoardCalibration, GimbalFrame,
    GimbalStatus, MAX_STATUS, SEQ_MODULUS)
from tethered_uav_ros.protocols.odrive_ascii import (
    AXIS_ERROR_WATCHDOG_TIMER_EXPIRED, AXIS_STATE_CLOSED_LOOP_CONTROL, AXIS_STATE_IDLE,
    checksum, CONTROL_MODE_TORQUE, INPUT_MODE_PASSTHROUGH, VALID_AXES)

LOOPBACK_HOST = '127.0.0.1'
"""The only address the emulators bind to."""

_POLL_S = 0.005
"""Socket poll period: bounds the latency of the watchdog check and of ``stop()``."""

_MAX_COMMAND_BYTES = 256
"""Like the firmware's line buffer, a longer command line is dropped."""

_JOIN_TIMEOUT_S = 5.0

_DEFAULT_CONTROL_MODE = 3
"""``ControlMode.POSITION_CONTROL``, the firmware's default until torque mode is written."""


class _LoopbackServer(abc.ABC):
    """A TCP server on 127.0.0.1 serving one client at a time in a background thread."""

    def __init__(self, host: str, port: int, name: str) -> None:
        if host != LOOPBACK_HOST:
            raise ValueError(f'host={host!r}: emulators bind to {LOOPBACK_HOST} only')
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f'port={port!r}: must be an int in [0, 65535] (0 = any free)')
        self._host = host
        self._requested_port = port
        self._name = name
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._bound_port: int | None = None
        self._client: socket.socket | None = None
        self._client_lock = threading.Lock()
        self.connections_accepted = 0
        self.connections_dropped = 0

    @property
    def port(self) -> int:
        """The TCP port actually bound (valid after :meth:`start`)."""
        if self._bound_port is None:
            raise RuntimeError(f'{self._name} is not started')
        return self._bound_port

    @property
    def url(self) -> str:
        """``socket://127.0.0.1:<port>`` for ``serial.serial_for_url``."""
        return f'socket://{self._host}:{self.port}'

    def start(self) -> None:
        """Bind, listen and start the server thread."""
        if self._thread is not None:
            raise RuntimeError(f'{self._name} already started')
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self._host, self._requested_port))
        listener.listen(1)
        listener.settimeout(_POLL_S)
        self._listener = listener
        self._bound_port = listener.getsockname()[1]
        self._stopping.clear()
        self._thread = threading.Thread(target=self._serve, name=self._name, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread, close the client and listening sockets."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(_JOIN_TIMEOUT_S)
            self._thread = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def __enter__(self) -> '_LoopbackServer':
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _serve(self) -> None:
        while not self._stopping.is_set():
            self._on_poll()
            try:
                conn, _ = self._listener.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            with conn:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                conn.settimeout(None)
                self.connections_accepted += 1
                with self._client_lock:
                    self._client = conn
                try:
                    self._handle(conn)
                finally:
                    with self._client_lock:
                        self._client = None

    def drop_client(self) -> bool:
        """Drop the connected client as a device reset or a cut cable would (a fault).

        The connection is shut down both ways (the client sees end of file, then a refused
        or reset send); the server accepts the next connection as usual. Returns whether a
        client was connected. Safe from any thread and from a signal handler.
        """
        with self._client_lock:
            client = self._client
            if client is None:
                return False
            try:
                client.shutdown(socket.SHUT_RDWR)
            except OSError:
                return False
            self.connections_dropped += 1
            return True

    def _on_poll(self) -> None:
        """Called every poll period while no client is connected."""

    @abc.abstractmethod
    def _handle(self, conn: socket.socket) -> None:
        """Serve one client until it disconnects or the server stops."""

    @staticmethod
    def _receive(conn: socket.socket, wait_s: float = _POLL_S) -> bytes | None:
        """Bytes arriving within ``wait_s``: b'' if none, None if the peer is gone."""
        try:
            readable, _, _ = select.select([conn], [], [], wait_s)
            if not readable:
                return b''
            data = conn.recv(4096)
        except OSError:
            return None
        return data if data else None


class ODriveAsciiEmulator(_LoopbackServer):
    """One ODrive axis behind the ASCII protocol, driven by the simulator.

    ``state_source()`` returns the motor ``(pos_turns, vel_turns_s)``. The torque the
    motor applies is :attr:`commanded_torque_nm`: the last ``c`` setpoint while the axis
    is in closed-loop torque control, else 0. ``torque_sink``, if given, is called from
    the server thread with that torque whenever it changes. The watchdog works as in the
    firmware (checked here only in closed loop): if neither ``u`` nor a setpoint command
    arrives within ``config.watchdog_timeout`` the axis drops to idle with error
    ``0x800``; ``sc`` clears it. ``clock`` (monotonic seconds) is injectable so tests
    can expire the watchdog without sleeping. Other axis numbers answer ``invalid motor``.
    """

    def __init__(self, state_source: Callable[[], tuple[float, float]],
                 host: str = LOOPBACK_HOST, port: int = 0, axis: int = 0,
                 torque_sink: Callable[[float], None] | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 vbus_voltage_v: float = 24.0) -> None:
        super().__init__(host, port, 'odrive_ascii_emulator')
        if axis not in VALID_AXES:
            raise ValueError(f'axis={axis!r}: must be one of {VALID_AXES}')
        if not math.isfinite(vbus_voltage_v) or vbus_voltage_v <= 0.0:
            raise ValueError(f'vbus_voltage_v={vbus_voltage_v}: must be finite and > 0')
        self._state_source = state_source
        self._axis = axis
        self._torque_sink = torque_sink
        self._clock = clock
        self._vbus_voltage_v = float(vbus_voltage_v)
        self._lock = threading.RLock()
        self._current_state = AXIS_STATE_IDLE
        self._control_mode = _DEFAULT_CONTROL_MODE
        self._input_mode = INPUT_MODE_PASSTHROUGH
        self._input_torque_nm = 0.0
        self._watchdog_timeout_s = 0.0
        self._watchdog_enabled = False
        self._last_feed_s = clock()
        self._error = 0
        self._published_torque_nm = 0.0
        self._drop_replies = 0
        self._pending_garbage = b''
        self.lines_received = 0
        self.lines_bad_checksum = 0
        self.watchdog_trips = 0

    # --- state seen by the simulator and the tests ---------------------------------

    @property
    def commanded_torque_nm(self) -> float:
        """Torque the motor applies now [N m] (0 unless closed-loop torque control)."""
        with self._lock:
            self._check_watchdog()
            return self._applied_torque_nm()

    @property
    def current_state(self) -> int:
        """``axisN.current_state``."""
        with self._lock:
            self._check_watchdog()
            return self._current_state

    @property
    def error(self) -> int:
        """``axisN.error`` bitfield."""
        with self._lock:
            self._check_watchdog()
            return self._error

    @property
    def watchdog_enabled(self) -> bool:
        """``axisN.config.enable_watchdog``."""
        with self._lock:
            return self._watchdog_enabled

    @property
    def watchdog_timeout_s(self) -> float:
        """``axisN.config.watchdog_timeout`` [s]."""
        with self._lock:
            return self._watchdog_timeout_s

    # --- fault injection -----------------------------------------------------------

    def drop_replies(self, count: int) -> None:
        """Do not send the next ``count`` replies (the commands are still executed)."""
        if count < 0:
            raise ValueError(f'count={count}: must be >= 0')
        with self._lock:
            self._drop_replies = count

    def inject_garbage(self, data: bytes) -> None:
        """Send ``data`` just before the next reply."""
        with self._lock:
            self._pending_garbage += bytes(data)

    def set_error(self, code: int) -> None:
        """Raise error bits as a device fault would: the axis disarms to idle."""
        if code <= 0:
            raise ValueError(f'code={code}: must be a non-zero error bitfield')
        with self._lock:
            self._error |= code
            self._current_state = AXIS_STATE_IDLE
            self._publish_torque()

    # --- protocol ------------------------------------------------------------------

    def _on_poll(self) -> None:
        with self._lock:
            self._check_watchdog()

    def _handle(self, conn: socket.socket) -> None:
        buffer = bytearray()
        while not self._stopping.is_set():
            with self._lock:
                self._check_watchdog()
            data = self._receive(conn)
            if data is None:
                return
            buffer += data.replace(b'\r', b'\n')
            while True:
                end = buffer.find(b'\n')
                if end < 0:
                    break
                line = bytes(buffer[:end])
                del buffer[:end + 1]
                reply = self._process_line(line)
                if reply is not None and not self._transmit(conn, reply):
                    return
            if len(buffer) > _MAX_COMMAND_BYTES:
                buffer.clear()

    def _transmit(self, conn: socket.socket, reply: bytes) -> bool:
        with self._lock:
            if self._drop_replies > 0:
                self._drop_replies -= 1
                return True
            payload = self._pending_garbage + reply
            self._pending_garbage = b''
        try:
            conn.sendall(payload)
        except OSError:
            return False
        return True

    def _process_line(self, line: bytes) -> bytes | None:
        """Execute one command line; the framed reply, or None when there is none."""
        text = line.decode('ascii', errors='replace')
        comment = text.find(';')
        if comment >= 0:
            text = text[:comment]
        star = text.rfind('*')
        with_checksum = star >= 0
        if with_checksum:
            digits = text[star + 1:].strip()
            if not digits.isdigit() or int(digits) != checksum(text[:star]):
                # The firmware ignores a line whose checksum is wrong: no reply at all.
                self.lines_bad_checksum += 1
                return None
            text = text[:star]
        text = text.strip()
        if not text:
            return None
        self.lines_received += 1
        with self._lock:
            self._check_watchdog()
            reply = self._execute(text.split())
            self._publish_torque()
        if reply is None:
            return None
        if with_checksum:
            body = reply + ' '
            return f'{body}*{checksum(body)}\r\n'.encode('ascii', errors='replace')
        return f'{reply}\r\n'.encode('ascii', errors='replace')

    def _execute(self, tokens: list[str]) -> str | None:
        command, args = tokens[0], tokens[1:]
        if command in ('c', 'u', 'f'):
            expected = 2 if command == 'c' else 1
            if len(args) != expected:
                return 'invalid command format'
            if args[0] != str(self._axis):
                return 'invalid motor'
            if command == 'f':
                pos_turns, vel_turns_s = self._state_source()
                return f'{pos_turns:.6f} {vel_turns_s:.6f}'
            if command == 'c':
                torque_nm = _parse_finite(args[1])
                if torque_nm is None:
                    return 'invalid command format'
                self._input_torque_nm = torque_nm
            self._last_feed_s = self._clock()
            return None
        if command == 'r' and len(args) == 1:
            return self._read(args[0])
        if command == 'w' and len(args) == 2:
            return self._write(args[0], args[1])
        if command == 'sc' and not args:
            self._error = 0
            return None
        return 'unknown command'

    def _read(self, name: str) -> str:
        prefix = f'axis{self._axis}.'
        if name == 'vbus_voltage':
            return f'{self._vbus_voltage_v:.6f}'
        if not name.startswith(prefix):
            return 'invalid property'
        pos_turns, vel_turns_s = self._state_source()
        values = {
            'current_state': str(self._current_state),
            'error': str(self._error),
            'active_errors': str(self._error),
            'controller.config.control_mode': str(self._control_mode),
            'controller.config.input_mode': str(self._input_mode),
            'controller.input_torque': f'{self._input_torque_nm:.6f}',
            'config.watchdog_timeout': f'{self._watchdog_timeout_s:.6f}',
            'config.enable_watchdog': '1' if self._watchdog_enabled else '0',
            'encoder.pos_estimate': f'{pos_turns:.6f}',
            'encoder.vel_estimate': f'{vel_turns_s:.6f}',
        }
        return values.get(name[len(prefix):], 'invalid property')

    def _write(self, name: str, text: str) -> str | None:
        prefix = f'axis{self._axis}.'
        if not name.startswith(prefix):
            return 'invalid property'
        name = name[len(prefix):]
        value = _parse_finite(text)
        if value is None:
            return 'invalid value'
        if name == 'requested_state':
            if value == AXIS_STATE_IDLE:
                self._current_state = AXIS_STATE_IDLE
            elif value == AXIS_STATE_CLOSED_LOOP_CONTROL:
                # An axis with an active error refuses to arm, as the firmware does.
                if not self._error:
                    self._current_state = AXIS_STATE_CLOSED_LOOP_CONTROL
            else:
                return 'invalid value'
        elif name == 'controller.config.control_mode' and value in (0, 1, 2, 3):
            self._control_mode = int(value)
        elif name == 'controller.config.input_mode' and value == int(value) and value >= 0:
            self._input_mode = int(value)
        elif name == 'controller.input_torque':
            self._input_torque_nm = value
        elif name == 'config.watchdog_timeout' and value >= 0.0:
            self._watchdog_timeout_s = value
        elif name == 'config.enable_watchdog' and value in (0, 1):
            self._watchdog_enabled = bool(value)
        elif name in ('error', 'active_errors') and value == 0:
            self._error = 0
        else:
            return 'invalid property'
        return None

    def _applied_torque_nm(self) -> float:
        if (self._current_state == AXIS_STATE_CLOSED_LOOP_CONTROL
                and self._control_mode == CONTROL_MODE_TORQUE):
            return self._input_torque_nm
        return 0.0

    def _check_watchdog(self) -> None:
        if (self._watchdog_enabled and self._current_state == AXIS_STATE_CLOSED_LOOP_CONTROL
                and self._clock() - self._last_feed_s > self._watchdog_timeout_s):
            self._error |= AXIS_ERROR_WATCHDOG_TIMER_EXPIRED
            self._current_state = AXIS_STATE_IDLE
            self.watchdog_trips += 1
            self._publish_torque()

    def _publish_torque(self) -> None:
        torque_nm = self._applied_torque_nm()
        if torque_nm != self._published_torque_nm:
            self._published_torque_nm = torque_nm
            if self._torque_sink is not None:
                self._torque_sink(torque_nm)


def _parse_finite(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


class GimbalBoardEmulator(_LoopbackServer):
    """The two-axis encoder board: streams ``$GMB`` lines at ``rate_hz`` to its client.

    ``state_source()`` returns ``(phi_rad, delta_rad)`` (elevation, azimuth in ``F_C``);
    they are converted to raw counts with ``calibration`` (the inverse of the decoder's
    map), with optional Gaussian noise of ``noise_std_counts`` drawn from ``rng``. The
    first line after power-up carries ``BOARD_RESET``. Lines are produced while a client
    is connected; the input from the client is ignored.
    """

    def __init__(self, state_source: Callable[[], tuple[float, float]], rate_hz: float,
                 calibration: GimbalBoardCalibration, host: str = LOOPBACK_HOST,
                 port: int = 0, noise_std_counts: float = 0.0,
                 rng: np.random.Generator | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(host, port, 'gimbal_board_emulator')
        if not math.isfinite(rate_hz) or not 0.0 < rate_hz <= 1000.0:
            raise ValueError(f'rate_hz={rate_hz}: must be in (0, 1000]')
        if not isinstance(calibration, GimbalBoardCalibration):
            raise ValueError(f'calibration={calibration!r}: must be a GimbalBoardCalibration')
        if not math.isfinite(noise_std_counts) or noise_std_counts < 0.0:
            raise ValueError(f'noise_std_counts={noise_std_counts}: must be finite and >= 0')
        if noise_std_counts > 0.0 and rng is None:
            raise ValueError('rng=None: a numpy.random.Generator is required when '
                             f'noise_std_counts={noise_std_counts} > 0')
        self._state_source = state_source
        self._period_s = 1.0 / rate_hz
        self._calibration = calibration
        self._noise_std_counts = float(noise_std_counts)
        self._rng = rng
        self._clock = clock
        self._epoch_s = clock()
        self._lock = threading.Lock()
        self._seq = 0
        self._powered_up = True
        self._status = 0
        self._corrupt_checksums = 0
        self._repeats = 0
        self._pending_garbage = b''
        self._silent = False
        self.lines_sent = 0

    # --- fault injection -----------------------------------------------------------

    def set_status(self, status: int) -> None:
        """Status bits (:class:`GimbalStatus`) of the following lines."""
        if not 0 <= status <= MAX_STATUS:
            raise ValueError(f'status={status}: must be in [0, {MAX_STATUS}]')
        with self._lock:
            self._status = int(status)

    def corrupt_checksums(self, count: int) -> None:
        """Send the next ``count`` lines with a wrong checksum."""
        with self._lock:
            self._corrupt_checksums += _non_negative('count', count)

    def repeat_lines(self, count: int) -> None:
        """Send each of the next ``count`` lines twice (same sequence number)."""
        with self._lock:
            self._repeats += _non_negative('count', count)

    def skip_sequence(self, count: int) -> None:
        """Lose ``count`` lines: the sequence number jumps by ``count`` before the next."""
        with self._lock:
            self._seq = (self._seq + _non_negative('count', count)) % SEQ_MODULUS

    def inject_garbage(self, data: bytes) -> None:
        """Send ``data`` before the next line."""
        with self._lock:
            self._pending_garbage += bytes(data)

    def set_silent(self, silent: bool) -> None:
        """Stop (True) or resume (False) transmitting; the sequence keeps counting."""
        with self._lock:
            self._silent = bool(silent)

    # --- streaming -----------------------------------------------------------------

    def _handle(self, conn: socket.socket) -> None:
        next_s = self._clock()
        while not self._stopping.is_set():
            wait_s = min(_POLL_S, max(0.0, next_s - self._clock()))
            if self._receive(conn, wait_s) is None:
                return
            now_s = self._clock()
            if now_s < next_s:
                continue
            # Skip the missed slots after a stall instead of sending a burst.
            next_s = max(next_s + self._period_s, now_s)
            payload = self._next_payload(now_s)
            if payload:
                try:
                    conn.sendall(payload)
                except OSError:
                    return

    def _next_payload(self, now_s: float) -> bytes:
        phi_rad, delta_rad = self._state_source()
        noise = (self._rng.normal(0.0, self._noise_std_counts, 2)
                 if self._noise_std_counts > 0.0 else np.zeros(2))
        elevation = self._calibration.elevation
        azimuth = self._calibration.azimuth
        with self._lock:
            status = self._status | (GimbalStatus.BOARD_RESET if self._powered_up else 0)
            frame = GimbalFrame(
                seq=self._seq,
                device_time_us=int((now_s - self._epoch_s) * 1e6) % DEVICE_TIME_MODULUS,
                counts_axis0=elevation.counts_from_angle(
                    phi_rad + noise[0] * elevation.resolution_rad),
                counts_axis1=azimuth.counts_from_angle(
                    delta_rad + noise[1] * azimuth.resolution_rad),
                status=int(status))
            self._seq = (self._seq + 1) % SEQ_MODULUS
            if self._silent:
                return b''
            self._powered_up = False
            line = encode_gimbal_line(frame)
            if self._corrupt_checksums > 0:
                self._corrupt_checksums -= 1
                line = _flip_checksum(line)
            if self._repeats > 0:
                self._repeats -= 1
                line = line + line
            payload = self._pending_garbage + line
            self._pending_garbage = b''
            self.lines_sent += 1
        return payload


def _flip_checksum(line: bytes) -> bytes:
    star = line.rfind(b'*')
    wrong = (int(line[star + 1:star + 3], 16) ^ 0x5A) & 0xFF
    return line[:star + 1] + f'{wrong:02X}'.encode('ascii') + line[star + 3:]


def _non_negative(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f'{name}={value!r}: must be an int >= 0')
    return value
