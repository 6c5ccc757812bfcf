"""The mission's landed check gets the estimate (rclpy, in process, on an isolated domain).

``tether/state`` as the estimator publishes it: ``f_L`` in the effort of ``link_length``,
NaN in the other efforts and NaN attitude rates. Before the fix every such message was
dropped as malformed by the ending's evidence subscription, so every SITL flight ended
"ENDED AIRBORNE, NOT DISARMED (no fresh estimate; height above the anchor nan m)".
"""

import math
import os
import threading
import time

import pytest

NAN = math.nan


def test_the_landed_check_reads_the_estimators_tether_state(ros_domain_id):
    os.environ['ROS_DOMAIN_ID'] = str(ros_domain_id)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from tethered_uav_ros.ros.qos import SENSOR
    from tethered_uav_ros.tools.flight_safety import LandedConfig, LandedDetector
    from tethered_uav_ros.tools.mission import MissionClient

    if rclpy.ok():
        pytest.skip('the global rclpy context is in use by another test')
    rclpy.init()
    publisher_context = Context()
    rclpy.init(context=publisher_context)
    stop = threading.Event()
    client = None
    try:
        estimator = Node('estimator', namespace='/t', context=publisher_context)
        publisher = estimator.create_publisher(JointState, 'tether/state', SENSOR)
        names = ['link_length', 'elevation', 'azimuth', 'attitude_x', 'attitude_y',
                 'attitude_z', 'attitude_w', 'body_rate_x', 'body_rate_y', 'body_rate_z']
        message = JointState(
            name=names, position=[2.0, 0.8, 0.1, 0.0, 0.0, 0.0, 1.0, NAN, NAN, NAN],
            velocity=[0.0, 0.0, 0.0, NAN, NAN, NAN, NAN, 0.0, 0.0, 0.0],
            effort=[5.0] + [NAN] * 9)

        def publish() -> None:
            while not stop.is_set():
                publisher.publish(message)
                time.sleep(0.03)

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        client = MissionClient('/t', log=lambda _text: None)
        client.prepare_landing('sim/truth/contact')
        detector = LandedDetector(LandedConfig(), 1.5, 9.81)
        client.watch_landing(detector, 'sim/truth/contact')
        # Bounded wait (discovery on a loaded machine), not a timed assertion.
        # As the mission's ending asks it.
        client.spin_for(20.0, lambda: detector.landed(time.monotonic())
                        or detector.evidence_against)
        expected = 2.0 * math.cos(0.1) * math.sin(0.8)
        assert detector.height_m() == pytest.approx(expected, abs=1e-12), detector.reason
        assert detector.reason == f'height {expected:.2f} m > 0.15 m'
    finally:
        stop.set()
        if client is not None:
            client.close()
        rclpy.try_shutdown()
        rclpy.try_shutdown(context=publisher_context)
