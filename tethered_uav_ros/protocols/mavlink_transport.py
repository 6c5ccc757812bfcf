"""Byte links under the MAVLink bridge: UDP, serial or TCP through pymavlink's ``mavutil``.

Only bytes cross this boundary: packing and parsing are done by
:class:`~tethered_uav_ros.protocols.mavlink_px4.MavlinkCodec`.
"""

from __future__ import annotations

from typing import Protocol


class ByteTransport(Protocol):
    """Byte link under the bridge (UDP, serial, ...); non-blocking."""

    datagram: bool

    def recv(self) -> bytes:
        """Return pending bytes (one datagram for UDP), or ``b''`` when nothing is pending."""

    def fileno(self) -> int | None:
        """A descriptor ``select()`` reports readable when data is pending, or None."""

    def write(self, data: bytes) -> None:
        """Send ``data`` (best effort)."""

    def close(self) -> None:
        """Release the link."""


class MavutilTransport:
    """:class:`ByteTransport` over a pymavlink ``mavutil`` connection (udpin/udpout/serial/tcp).

    Only the byte I/O of ``mavutil`` is used; packing and parsing are done by
    :class:`~tethered_uav_ros.protocols.mavlink_px4.MavlinkCodec` (MAVLink 2, common dialect)
    so the process-wide mavutil dialect and protocol version are irrelevant.
    """

    def __init__(self, url: str, baud: int) -> None:
        from pymavlink import mavutil

        self._conn = mavutil.mavlink_connection(url, baud=baud, autoreconnect=True)
        self.datagram = isinstance(self._conn, mavutil.mavudp)

    def recv(self) -> bytes:
        """Non-blocking read (``mavudp`` is non-blocking; serial reads what is waiting)."""
        data = self._conn.recv(4096)
        if not data:
            return b''
        return bytes(data) if not isinstance(data, str) else data.encode('latin-1')

    def fileno(self) -> int | None:
        """The connection's current descriptor (UDP socket, serial device, TCP socket).

        Read on every call: a reconnecting serial or TCP link gets a new one. None when
        mavutil has none (then the bridge's owner polls).
        """
        fd = getattr(self._conn, 'fd', None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    def write(self, data: bytes) -> None:
        """Send through the mavutil connection."""
        self._conn.write(data)

    def close(self) -> None:
        """Close the mavutil connection."""
        self._conn.close()
