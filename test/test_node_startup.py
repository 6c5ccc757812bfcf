"""A SIGINT during a node's start-up is a clean stop, not a traceback.

``run_node`` starts rclpy before it builds the node and its executor; rclpy's signal handler
is installed from ``rclpy.init`` on, so a SIGINT that lands while the node is still being
built raises ``KeyboardInterrupt`` there (seen in a full suite run: the gimbal driver, stopped
by its test while it built its executor, exited 1 with a traceback). The node below signals
itself in the middle of its construction, deterministically, in a real process.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

#: Generous: a cold rclpy import and init on a loaded 2-core machine take a few seconds.
EXIT_TIMEOUT_S = 60.0

NODE_SCRIPT = textwrap.dedent('''
    import os
    import signal
    import time

    from rclpy.node import Node
    from std_msgs.msg import String

    from tethered_uav_ros.ros.process import run_node


    class Interrupted(Node):
        NODE_NAME = 'interrupted'

        def __init__(self):
            super().__init__(self.NODE_NAME)
            self.create_publisher(String, 'before', 1)
            os.kill(os.getpid(), signal.{signal})
            # The handler runs here, at the next bytecode, in the middle of the build.
            time.sleep(0.5)
            self.create_publisher(String, 'after', 1)
            print('built', flush=True)


    run_node(Interrupted, [])
''')


@pytest.mark.parametrize('signal_name', ['SIGINT', 'SIGTERM'])
def test_a_signal_while_the_node_is_built_exits_0_without_a_traceback(
        signal_name, isolated_ros_env):
    result = subprocess.run([sys.executable, '-c', NODE_SCRIPT.format(signal=signal_name)],
                            env=isolated_ros_env, stdin=subprocess.DEVNULL,
                            capture_output=True, text=True, timeout=EXIT_TIMEOUT_S)
    assert 'Traceback' not in result.stderr, result.stderr
    assert result.returncode == 0, (result.returncode, result.stdout, result.stderr)
