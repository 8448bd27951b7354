# Driver profile: a Franka Panda (or FR3) under franka_ros2 on ROS 2 Jazzy, commanded through an
# effort_controllers/JointGroupEffortController named effort_controller. A params file for every
# node of this package that talks to the robot, and for the stand-in driver (franka_standin):
#   ros2 run sensorless_impedance impedance_controller --ros-args --params-file config/franka_ros2.yaml
#   ros2 run sensorless_impedance ekf_observer --ros-args --params-file config/franka_ros2.yaml \
#     -r __node:=ekf_commanded_torque_observer
# Keys not given keep the code's defaults (config/panda.yaml lists them all). Walkthrough and
# the checks before the first activation: docs/franka_ros2.md.
#
# What the robot offers (franka_ros2, ros2_control):
# - /joint_states from joint_state_broadcaster: sensor_msgs/JointState, RELIABLE, VOLATILE,
#   keep-last 10, the names in the hardware's interface order, with the gripper's finger joints
#   where the bringup merges them; effort = the measured link-side joint torque tau_J [Nm];
#   stamped with the controller manager's clock (the system clock: no /clock);
# - /effort_controller/commands: std_msgs/Float64MultiArray, one torque [Nm] per entry of the
#   controller's `joints` list, in its order (command_joints below must be that list);
# - gravity: the robot adds g(q) to every command (a command is the torque on top of it);
# - Franka's limits (libfranka), also those of the stand-in's plant (torque_limits: true):
#   |tau| <= 87 Nm on joints 1-4 and 12 Nm on joints 5-7, |d tau/dt| <= 1000 Nm/s; a command
#   beyond them trips the robot's reflex.

impedance_controller:
  ros__parameters:
    # a robot's controller starts unconfigured: the operator configures and activates it
    # (ros2 lifecycle set /impedance_controller configure, then activate)
    autostart: false
    # the robot publishes no /clock: the nodes run on the system clock, as the driver stamps
    use_sim_time: false
    # a robot does not wait for its commands
    mode: realtime
    # joint_state_broadcaster publishes, and the effort controller subscribes, RELIABLE VOLATILE
    driver_qos: "reliable"
    joint_states_topic: "/joint_states"
    # the driver's names of panda_joint1 .. panda_joint7 (an FR3: fr3_joint1 .. fr3_joint7)
    driver_joint_names: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    command_topic: "/effort_controller/commands"
    # the effort controller's `joints` list, in its order
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # the robot adds g(q) itself
    compensate_gravity: false
    # close the loop on the commanded-torque EKF, whose input is the torque the robot applied
    # (a late cycle of a robot that does not wait is no phantom torque to it)
    wrench_topic: "/ekf_commanded_torque_observer/external_wrench_in_base_frame"

ekf_commanded_torque_observer:
  ros__parameters:
    use_sim_time: false
    mode: realtime
    driver_qos: "reliable"
    joint_states_topic: "/joint_states"
    driver_joint_names: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # a Franka's effort is the measured link-side torque: the command plus the gravity it adds
    applied_torque_input: "effort"
    # used with applied_torque_input: command (the command as published, plus g(q))
    command_topic: "/effort_controller/commands"
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    robot_adds_gravity: true

momentum_observer:
  ros__parameters:
    use_sim_time: false
    mode: realtime
    driver_qos: "reliable"
    joint_states_topic: "/joint_states"
    driver_joint_names: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    applied_torque_input: "effort"
    command_topic: "/effort_controller/commands"
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    robot_adds_gravity: true

ekf_observer:
  ros__parameters:
    use_sim_time: false
    mode: realtime
    driver_qos: "reliable"
    joint_states_topic: "/joint_states"
    driver_joint_names: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]

franka_standin:
  ros__parameters:
    command_topic: "/effort_controller/commands"
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # Franka's torque and torque-rate limits (above)
    torque_limits: true
