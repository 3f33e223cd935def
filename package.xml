<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>flexmpc_ros</name>
  <version>0.1.0</version>
  <description>Constrained MPC of a flexible four-link mechanism: ERLS FEM plant emulator, Kalman observer, OSQP MPC and PID as ROS 2 nodes, with MCAP recordings.</description>
  <maintainer email="dev@flexmpc.invalid">flexmpc_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS 2 packages the code imports (rmw_fastrtps_cpp: the nodes' Fast DDS profile) -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>rmw_fastrtps_cpp</exec_depend>

  <!-- Python dependencies (pyproject.toml) as rosdep keys; -pip keys are installed by pip -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-osqp-pip</exec_depend>
  <exec_depend>python3-mcap-pip</exec_depend>
  <exec_depend>python3-mcap-ros2-support-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-rosbags-pip</test_depend>
  <test_depend>python3-pymcap-cli-pip</test_depend>
  <test_depend>python3-colcon-common-extensions</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
