"""Shared fixtures: an isolated ROS environment for tests that start or talk to ROS nodes.

Nothing here imports rclpy, so the core tests run without ROS. Isolation follows the
project's environment rules: DDS discovery only on the loopback interface
(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) and a ROS_DOMAIN_ID reserved for this pytest
session, so concurrent test runs on one machine do not see each other's nodes.
"""

from collections.abc import Callable, Iterator
import contextlib
import os
from pathlib import Path
import sys

import pytest

# domain_coordinator hands out ids in 1..100; the fallback uses the same range.
DOMAIN_ID_MIN = 1
DOMAIN_ID_COUNT = 100
# 0..101 is the range ROS 2 documents as safe on Linux with the default DDS port mapping
# (larger ids can map onto the ephemeral port range), so a caller-provided id outside it is
# rejected.
DOMAIN_ID_VALID_MAX = 101


def _pid_seeded_selector() -> Callable[[], int]:
    """Return candidate domain ids 1..100, starting at an offset taken from the PID.

    domain_coordinator's default selector always tries 1 first; starting elsewhere keeps
    concurrent sessions from probing the same ids in the same order.
    """
    offset = os.getpid()
    counter = iter(range(DOMAIN_ID_COUNT))

    def select() -> int:
        return (offset + next(counter)) % DOMAIN_ID_COUNT + DOMAIN_ID_MIN

    return select


def _fallback_domain_id() -> int:
    """Return ROS_DOMAIN_ID from the environment (scripts/test.sh sets it), else a PID-based id."""
    raw = os.environ.get('ROS_DOMAIN_ID', '')
    if not raw:
        return os.getpid() % DOMAIN_ID_COUNT + DOMAIN_ID_MIN
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(
            f'ROS_DOMAIN_ID={raw!r} is not an integer (must be 0..{DOMAIN_ID_VALID_MAX})'
        ) from None
    if not 0 <= value <= DOMAIN_ID_VALID_MAX:
        raise ValueError(f'ROS_DOMAIN_ID={value} is outside 0..{DOMAIN_ID_VALID_MAX}')
    return value


@pytest.fixture(scope='session')
def ros_domain_id() -> Iterator[int]:
    """Reserve a free ROS_DOMAIN_ID for the whole session and export it to this process.

    The reservation uses ros-jazzy-domain-coordinator (it holds a socket bound to a port
    derived from the id, without listening, for as long as the id is in use). When that
    package is missing or finds no free id, the id comes from the environment instead.
    The id and LOCALHOST discovery are also set in os.environ for the session, so rclpy
    nodes created inside the test process join the same isolated domain as the nodes the
    test starts as subprocesses; the previous values are restored afterwards.
    """
    with contextlib.ExitStack() as stack:
        try:
            import domain_coordinator
            domain = stack.enter_context(domain_coordinator.domain_id(_pid_seeded_selector()))
        except (ImportError, RuntimeError):
            domain = _fallback_domain_id()
        exported = {
            'ROS_DOMAIN_ID': str(domain),
            'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
        }
        previous = {name: os.environ.get(name) for name in exported}
        os.environ.update(exported)
        try:
            yield domain
        finally:
            for name, value in previous.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value


def ros_subprocess_env(ros_domain_id: int) -> dict[str, str]:
    """Return an environment for subprocesses that use ROS, isolated as described above.

    It is a copy of this process's environment with LOCALHOST discovery, the session's
    domain id, the venv's bin directory first on PATH (so console scripts are found),
    unbuffered Python output (so a test reading a node's output sees it at once) and the
    non-interactive Matplotlib back end.
    """
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(ros_domain_id)
    env['PATH'] = os.pathsep.join([str(Path(sys.executable).parent), env.get('PATH', '')])
    env['PYTHONUNBUFFERED'] = '1'
    env['MPLBACKEND'] = 'Agg'
    return env


@pytest.fixture
def isolated_ros_env(ros_domain_id: int) -> dict[str, str]:
    """:func:`ros_subprocess_env` of the session's domain."""
    return ros_subprocess_env(ros_domain_id)


@pytest.fixture
def processes() -> Iterator[list]:
    """A list for the node processes a test starts; any still running at teardown is killed.

    The entries are ``ros_testing.NodeProcess`` objects (anything with ``kill_if_running``);
    the test stops them itself, so this only cleans up after a test that failed early.
    """
    started: list = []
    yield started
    for proc in started:
        proc.kill_if_running()


@pytest.fixture
def fake_stack(isolated_ros_env):
    """Make in-process fakes of the stack (``test_launch_scripts.FakeStack``); closed after."""
    from test_launch_scripts import FakeStack

    stacks = []

    def make(**kwargs):
        stacks.append(FakeStack(**kwargs))
        return stacks[-1]
    yield make
    for stack in stacks:
        stack.close()
