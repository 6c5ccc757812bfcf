"""Device I/O of a node in its own thread (blocking reads, no polling timer)."""

from __future__ import annotations

import math
import threading
from typing import Callable

from rclpy.node import Node


class DeviceThread:
    """Run a node's device I/O in its own daemon thread instead of an executor timer.

    rclpy's executor costs about 0.5-1 ms of CPU per timer callback on the 2-core reference
    machine (measured: an empty 100 Hz timer is 8-11 % of a core, a sleeping Python thread
    at 500 Hz 2-3 %), so a driver that polled its port every few milliseconds spent most of
    its CPU in the executor. A ``DeviceThread`` calls ``step()`` back to back; ``step`` is
    expected to block on the device (a read with a timeout, a ``select``) or to sleep until its
    next deadline, and may publish (rclpy publishers are thread-safe). Everything ``step``
    shares with executor callbacks must be guarded by :attr:`lock`.

    An exception from ``step`` is logged (throttled, naming the node and the cause) and
    counted in :attr:`errors`; the loop goes on after ``error_pause_s``, so a driver bug never
    silently stops the device stream. The loop ends when :meth:`stop` is called or the
    node's context shuts down.
    """

    def __init__(self, node: Node, name: str, step: Callable[[], None], *,
                 error_pause_s: float = 0.05) -> None:
        if not (math.isfinite(error_pause_s) and error_pause_s >= 0.0):
            raise ValueError(f'error_pause_s={error_pause_s!r}: must be finite and >= 0')
        self.lock = threading.RLock()
        self.errors = 0
        self._node = node
        self._step = step
        self._error_pause_s = error_pause_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f'{node.get_name()}.{name}',
                                        daemon=True)

    @property
    def running(self) -> bool:
        """The thread was started and has not ended."""
        return self._thread.is_alive()

    def start(self) -> None:
        """Start the loop (once)."""
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ask the loop to end and wait up to ``timeout_s`` for the current ``step``."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    @property
    def stopping(self) -> bool:
        """:meth:`stop` was called (a blocking ``step`` may check this to return early)."""
        return self._stop.is_set()

    def wait(self, timeout_s: float) -> bool:
        """Sleep up to ``timeout_s`` [s] inside ``step``; :meth:`stop` ends it at once.

        Returns :attr:`stopping` (True: return from ``step`` without new device work).
        """
        return self._stop.wait(max(0.0, timeout_s))

    def _run(self) -> None:
        while not self._stop.is_set() and self._node.context.ok():
            try:
                self._step()
            except Exception as exc:  # noqa: BLE001 - reported, counted, and the loop goes on
                if self._stop.is_set() or not self._node.context.ok():
                    return
                self.errors += 1
                self._node.get_logger().error(
                    f'{self._node.get_name()}: device loop error {type(exc).__name__}: {exc} '
                    f'({self.errors} so far); continuing. This is a bug: please report it '
                    'with the node log.', throttle_duration_sec=5.0)
                self._stop.wait(self._error_pause_s)
