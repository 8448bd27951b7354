# Driver profile: a generic effort-controlled arm under ros2_control on ROS 2 Jazzy (a hardware
# interface with an effort command interface, mujoco_ros2_control, gz_ros2_control), commanded
# through an effort_controllers/JointGroupEffortController named effort_controller:
#   ros2 run sensorless_impedance impedance_controller --ros-args --params-file config/ros2_control_effort.yaml
#   ros2 run sensorless_impedance ekf_observer --ros-args --params-file config/ros2_control_effort.yaml \
#     -r __node:=ekf_commanded_torque_observer
# The model is the Panda's (the URDF of this package): the arm must be a Panda, its joints
# named as below (driver_joint_names maps other names). Keys not given keep the code's defaults.
#
# What such an arm offers:
# - /joint_states from joint_state_broadcaster (RELIABLE, VOLATILE, keep-last 10), the names in
#   the interface order; effort = the effort state interface, often the commanded or motor
#   torque, or absent: the observers take the controller's command as the applied torque;
# - /effort_controller/commands: one torque [Nm] per entry of the controller's `joints` list;
# - no gravity compensation by the robot: the controller adds g(q) itself.
# In simulation (Gazebo, mujoco_ros2_control) the driver publishes /clock: set
# use_sim_time: true on every node.

impedance_controller:
  ros__parameters:
    # a robot's controller starts unconfigured: the operator configures and activates it
    # (ros2 lifecycle set /impedance_controller configure, then activate)
    autostart: false
    use_sim_time: false
    mode: realtime
    driver_qos: "reliable"
    joint_states_topic: "/joint_states"
    command_topic: "/effort_controller/commands"
    # the effort controller's `joints` list, in its order
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    compensate_gravity: true
    wrench_topic: "/ekf_commanded_torque_observer/external_wrench_in_base_frame"

ekf_commanded_torque_observer:
  ros__parameters:
    use_sim_time: false
    mode: realtime
    driver_qos: "reliable"
    joint_states_topic: "/joint_states"
    # the effort state may be absent or not the applied torque: the command as published
    applied_torque_input: "command"
    command_topic: "/effort_controller/commands"
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    robot_adds_gravity: false

momentum_observer:
  ros__parameters:
    use_sim_time: false
    mode: realtime
    driver_qos: "reliable"
    joint_states_topic: "/joint_states"
    applied_torque_input: "command"
    command_topic: "/effort_controller/commands"
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    robot_adds_gravity: false

ekf_observer:
  ros__parameters:
    use_sim_time: false
    mode: realtime
    driver_qos: "reliable"
    joint_states_topic: "/joint_states"
