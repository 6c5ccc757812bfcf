<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tethered_uav_ros</name>
  <version>0.1.0</version>
  <description>
    ROS 2 (rclpy) nodes that fly a multirotor tethered to a winch on a possibly moving
    platform: modelling, flatness-based planning, controllers and high-gain observers, a
    PX4 MAVLink bridge commanding collective thrust and body rates, device drivers and a
    hardware-emulating simulator.
  </description>
  <maintainer email="maintainer@tethered-uav.example.org">tethered_uav_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-serial</exec_depend>
  <exec_depend>python3-pymavlink-pip</exec_depend>
  <exec_depend>casadi-pip</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- The bag analysis' 3D replay: ffmpeg writes the MP4 (in the venv the imageio-ffmpeg
       wheel brings its own; rosdep has no key for that wheel, and viz/replay.py runs the
       ffmpeg on the PATH without it), Pillow the GIF fallback. -->
  <exec_depend>ffmpeg</exec_depend>
  <exec_depend>python3-pil</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-dask</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-pytest-timeout</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
