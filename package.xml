<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>sensorless_impedance</name>
  <version>0.1.0</version>
  <description>
    Sensorless Cartesian impedance control of a position-controlled Franka Panda: an EKF estimates
    the external joint torques from joint positions and commanded torques, and an impedance law
    shifts the position controller's reference. Simulated with MuJoCo, modelled with Pinocchio.
  </description>
  <maintainer email="maintainers@users.noreply.sensorlessimpedance.example">Sensorlessimpedance maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <!-- ROS 2 -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>lifecycle_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>

  <!-- Python libraries -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <!-- Robot model and recording -->
  <exec_depend>pinocchio</exec_depend>
  <exec_depend>example-robot-data</exec_depend>
  <!-- MuJoCo (the simulated plant) comes from pip (`mujoco`, see requirements.txt):
       python3-mujoco is not a rosdep key on every platform, so it is not declared here. -->
  <!-- The MCAP recorder uses the Python packages `mcap` and `mcap-ros2-support`, also from pip
       (requirements.txt); the Python MCAP library has no rosdep key on every platform either. -->
  <!-- rosbags (pip, requirements.txt) writes the rosbag2 metadata and reads messages of any
       installed type; it has no rosdep key. -->
  <!-- Optuna (pip, requirements.txt) is the optimiser of `sensorless-impedance tune`; it has
       no rosdep key on every platform, so it is not declared here either. -->
  <!-- Ray (pip, requirements.txt) runs `sensorless-impedance sweep` locally or on a cluster;
       it has no rosdep key. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
