"""Stand-ins shared by the ROS-free and in-process tests (no ROS imported here)."""


class MemoryLink:
    """The MAVLink bridge core's byte link in memory: datagrams to receive, bytes it sent."""

    datagram = True

    def __init__(self) -> None:
        self.inbox: list[bytes] = []
        self.sent: list[bytes] = []

    def recv(self) -> bytes:
        return self.inbox.pop(0) if self.inbox else b''

    def fileno(self) -> None:
        return None

    def write(self, data: bytes) -> None:
        self.sent.append(bytes(data))

    def close(self) -> None:
        pass
