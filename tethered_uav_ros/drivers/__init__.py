"""ROS-free cores of the device nodes: the MAVLink bridge, the winch and the gimbal drivers."""
