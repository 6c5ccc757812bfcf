"""tethered_uav_ros.viz: the flight drawn in 3D (scene geometry, bag replay); no ROS."""
