# Parameters of every node of sensorless_impedance, in ROS 2 params-file format:
#   ros2 run sensorless_impedance NODE --ros-args --params-file config/panda.yaml
# The values equal the code's defaults (sensorless_impedance/core/params.py; a test checks
# it). Regenerate with: sensorless-impedance params-file > config/panda.yaml

impedance_controller:
  ros__parameters:
    # take the time from the plant's /clock (rclpy's default: false)
    use_sim_time: true
    # impedance inertia M per axis [kg, kg, kg, kg m^2, kg m^2, kg m^2]
    mass: [10.0, 10.0, 10.0, 10.0, 10.0, 10.0]
    # impedance stiffness K per axis [N/m x3, Nm/rad x3]
    stiffness: [2000.0, 2000.0, 2000.0, 100.0, 100.0, 100.0]
    # impedance damping ratio h per axis, D = 2 h sqrt(M K) [-]
    damping_ratio: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    # joint PID proportional gains Kp [1/s^2], accelerations: the torque is B(q) (Kp e + Kd e_dot + Ki int e)
    kp: [400.0, 400.0, 400.0, 400.0, 9200.0, 3700.0, 22000.0]
    # joint PID derivative gains Kd [1/s] (dt Kd < 1 keeps a joint stable with its command one sample late)
    kd: [40.0, 40.0, 40.0, 40.0, 230.0, 370.0, 370.0]
    # joint PID integral gains Ki [1/s^3]
    ki: [8.0, 8.0, 8.0, 8.0, 920.0, 550.0, 6000.0]
    # CLIK gain K_pc on the pose error x_imp - x(q_measured) [1/s]; the loop's margin with it is checked against core/stability.py at run time
    k_pc: 5.0
    # null-space gain pulling q_d to the start configuration [1/s]
    k_null: 1.0
    # smallest singular value of the TCP Jacobian [-] below which the wrench the impedance yields to is scaled down along the near-singular directions (by (s_i / threshold)^2, see core/controller.py); 0 turns the conditioning off
    wrench_sigma_threshold: 0.03
    # damping lambda of the TCP Jacobian's damped pseudo-inverse [-]
    pinv_damping: 0.001
    # add g(q) to the command (false when the robot compensates gravity itself, as Franka's torque interface does) (read-only)
    compensate_gravity: true
    # add the friction model tau_f(qd) to the command
    compensate_friction: true
    # rotor inertia added to B(q)'s diagonal in the model [kg m^2] (read-only)
    armature: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # delivery of the 1 kHz streams: 'lockstep' (reliable, deep, transient-local queues; the plant steps only once the command and the observers' estimates of the sample are in, so a run is deterministic) or 'realtime' (best-effort keep-last; the plant steps at 1 kHz wall clock). Set the same mode on every node (read-only)
    mode: "lockstep"
    # WrenchStamped topic of the external wrench estimate that closes the impedance loop (base frame, at the TCP); '' for none (stiff position control) (read-only)
    wrench_topic: "/ekf_observer/external_wrench_in_base_frame"
    # numpy .npz file written at shutdown with the controller's per-cycle times (joint state received, command published, wrench estimate received) (monotonic-clock ns, for `sensorless-impedance benchmark --graph`); '' for none (read-only)
    stats_file: ""
    # configure and activate the (lifecycle-managed) controller at start-up, as in simulation; false: it waits unconfigured for `ros2 lifecycle set /impedance_controller configure` and `activate` (a robot's operator) (read-only)
    autostart: true
    # a wrench estimate older than this many samples (1 ms each, of the joint states' time) is stale: the controller uses zero wrench (stiff position hold) [samples] (read-only)
    stale_wrench_samples: 5
    # time over which a wrench estimate that is valid again is ramped in [s] (read-only)
    wrench_ramp_time: 0.1
    # a joint state stamped more than this many samples (1 ms each) after the last valid one is refused as a gap (a filter restarts at the next one; a single lost best-effort sample is not a gap) [samples] (read-only)
    max_joint_state_gap: 5
    # no valid joint state for this many samples (1 ms each, of the node's clock, /clock with use_sim_time): the controller reports it is not commanding [samples] (read-only)
    stale_joint_state_samples: 20
    # estimated force above which the controller yields no further (the wrench is scaled down to it) and reports (ISO/TS 15066 transient contact) [N]
    max_wrench_force: 150.0
    # fastest change of the estimated force the controller follows (a faster step is followed as a ramp at this rate); 0: no bound. Default: 50x the fastest scripted push (~100 N/s) and 2x the fastest sample-to-sample change of any observer's estimate in the scenarios (~2200 N/s, noise included) [N/s] (read-only)
    max_wrench_force_rate: 5000.0
    # fastest change of the estimated torque about the TCP the controller follows; 0: no bound. Default: ~3x the fastest change of any observer's estimate in the scenarios (~350 Nm/s, noise included) [Nm/s] (read-only)
    max_wrench_torque_rate: 1000.0
    # largest move of the equilibrium position taken at once [m] (read-only)
    max_equilibrium_step: 0.1
    # largest rotation of the equilibrium taken at once [rad] (read-only)
    max_equilibrium_rotation: 0.5
    # an equilibrium pose beyond max_equilibrium_step/rotation: 'refuse' it, or 'approach' it at equilibrium_speed/angular_speed (read-only)
    equilibrium_policy: "refuse"
    # speed of the equilibrium approaching a far target [m/s] (read-only)
    equilibrium_speed: 0.05
    # angular speed of the equilibrium approaching a far target [rad/s] (read-only)
    equilibrium_angular_speed: 0.25
    # sensor_msgs/JointState topic of the driver (ros2_control's joint_state_broadcaster: /joint_states); the joints are taken by name, in any order, extra joints ignored (read-only)
    joint_states_topic: "/joint_states"
    # QoS of the joint states and the commands: 'stream' (the mode's 1 kHz profile: lockstep reliable transient-local, realtime best-effort keep-last 1), 'reliable' (RELIABLE, VOLATILE, keep-last 10: what ros2_control's joint_state_broadcaster publishes and a JointGroupEffortController subscribes) or 'best_effort' (BEST_EFFORT, VOLATILE, keep-last 1) (read-only)
    driver_qos: "stream"
    # the driver's name of each model joint, in URDF order (panda_joint1 .. panda_joint7; an FR3's driver says fr3_joint1 .. fr3_joint7); joint states and command_joints use these names (read-only)
    driver_joint_names: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # std_msgs/Float64MultiArray topic of the effort commands [Nm], one value per command_joints entry (a JointGroupEffortController's /<name>/commands) (read-only)
    command_topic: "/effort_command"
    # joints of the effort command, in its order (the effort controller's 'joints' list): each model joint once; extra joints get 0 Nm (read-only)
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # fully qualified name of the node whose estimates on wrench_topic are taken; '' for the node named by the topic's first segment (e.g. /ekf_observer for /ekf_observer/external_wrench_in_base_frame). Another publisher's are refused, naming it (read-only)
    wrench_publisher: ""

ekf_observer:
  ros__parameters:
    # take the time from the plant's /clock (rclpy's default: false)
    use_sim_time: true
    # variance per step of the unmodelled joint torque [Nm^2], entering the state through d f / d tau (dt B(q)^-1 on qd). Default: about 2% of a joint PID's torque response to the default measurement noise, Kp^2 sigma_q^2 + Kd^2 sigma_qd^2 in joint-torque gains (the paper's on joints 1-4, the defaults at the ready pose's inertia on 5-7)
    process_noise_torque: [0.00022, 0.00048, 0.00046, 0.0005, 3.4e-05, 1.6e-05, 4.6e-06]
    # Q block of qd: variance per 1 ms step [(rad/s)^2]
    process_noise_velocity: [1.0e-10, 1.0e-10, 1.0e-10, 1.0e-10, 1.0e-10, 1.0e-10, 1.0e-10]
    # Q block of q: variance per step [rad^2]
    process_noise_position: [1.0e-12, 1.0e-12, 1.0e-12, 1.0e-12, 1.0e-12, 1.0e-12, 1.0e-12]
    # Q block of int q: variance per step [(rad s)^2]
    process_noise_integral: [1.0e-16, 1.0e-16, 1.0e-16, 1.0e-16, 1.0e-16, 1.0e-16, 1.0e-16]
    # Q block of tau_ext (random walk): variance per step [Nm^2]
    process_noise_tau_ext: [0.0008, 0.005, 0.0008, 0.0008, 0.0003, 0.0003, 0.0003]
    # R block of measured qd: variance [(rad/s)^2]
    measurement_noise_velocity: [1.0e-06, 1.0e-06, 1.0e-06, 1.0e-06, 1.0e-06, 1.0e-06, 1.0e-06]
    # R block of measured q: variance [rad^2]
    measurement_noise_position: [1.0e-08, 1.0e-08, 1.0e-08, 1.0e-08, 1.0e-08, 1.0e-08, 1.0e-08]
    # initial variance of the tau_ext state [Nm^2]
    initial_covariance_tau_ext: 1.0
    # rotor inertia in the observer's model [kg m^2] (read-only)
    armature: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # calibration file (YAML, see core/calibration.py) applied to the observer's model, or empty for the nominal model [path] (read-only)
    calibration: ""
    # which observer this node runs: 'ekf' (publishes under /ekf_observer/), 'momentum' (publishes under /momentum_observer/), 'ekf_commanded_torque' (publishes under /ekf_commanded_torque_observer/) (read-only)
    observer: "ekf"
    # delivery of the 1 kHz streams: 'lockstep' (reliable, deep, transient-local queues; the plant steps only once the command and the observers' estimates of the sample are in, so a run is deterministic) or 'realtime' (best-effort keep-last; the plant steps at 1 kHz wall clock). Set the same mode on every node (read-only)
    mode: "lockstep"
    # node whose kp, kd, ki the EKF's model follows (read at start, then from /parameter_events); '' to use the default gains of core/params.py (read-only)
    controller_node: "/impedance_controller"
    # realtime mode: process joint state k when the controller's reference of k arrives (published right after the command for k, so in one process after the plant's receipt of it) instead of at once: 'always', 'never', or 'auto': when the controller_node shares this node's executor (one process, e.g. bringup), else not. In one executor this keeps the filter's step from running between the controller's command and the plant's receipt of it; in separate processes it would only delay the estimate. The estimates are the same either way. Ignored in lockstep (read-only)
    process_on_reference: "auto"
    # a joint state stamped more than this many samples (1 ms each) after the last valid one is refused as a gap (a filter restarts at the next one; a single lost best-effort sample is not a gap) [samples] (read-only)
    max_joint_state_gap: 5
    # publish ~/diagnostics (innovation norms and NIS of that step) every this many filter steps; 1: every step. The health monitor checks every step whatever this is. Default 10 (100 Hz), which keeps a 1 kHz publication off the observer's cycle [steps] (read-only)
    diagnostics_period: 10
    # samples of the windowed NIS divergence test [samples] (read-only)
    nis_window: 100
    # false-alarm probability per window of the chi-square bound on the windowed NIS of a consistent filter [-] (read-only)
    nis_false_alarm: 1.0e-06
    # allowance for model mismatch: divergence is declared above this times the chi-square bound [-] (read-only)
    nis_scale: 3.0
    # sensor_msgs/JointState topic of the driver (ros2_control's joint_state_broadcaster: /joint_states); the joints are taken by name, in any order, extra joints ignored (read-only)
    joint_states_topic: "/joint_states"
    # QoS of the joint states and the commands: 'stream' (the mode's 1 kHz profile: lockstep reliable transient-local, realtime best-effort keep-last 1), 'reliable' (RELIABLE, VOLATILE, keep-last 10: what ros2_control's joint_state_broadcaster publishes and a JointGroupEffortController subscribes) or 'best_effort' (BEST_EFFORT, VOLATILE, keep-last 1) (read-only)
    driver_qos: "stream"
    # the driver's name of each model joint, in URDF order (panda_joint1 .. panda_joint7; an FR3's driver says fr3_joint1 .. fr3_joint7); joint states and command_joints use these names (read-only)
    driver_joint_names: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # observers that take the applied torque (momentum, ekf_commanded_torque): 'effort', the joint state's effort (a Franka's measured link-side torque), or 'command', the controller's command on command_topic as published (plus g(q) with robot_adds_gravity), for a driver whose effort is absent or not the applied torque. Ignored by the paper's EKF (read-only)
    applied_torque_input: "effort"
    # std_msgs/Float64MultiArray topic of the effort commands [Nm], one value per command_joints entry (a JointGroupEffortController's /<name>/commands) (read-only)
    command_topic: "/effort_command"
    # joints of the effort command, in its order (the effort controller's 'joints' list): each model joint once; extra joints get 0 Nm (read-only)
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # with applied_torque_input 'command': the robot adds g(q) to each command (a Franka does; the controller then has compensate_gravity false) (read-only)
    robot_adds_gravity: false

ekf_commanded_torque_observer:
  ros__parameters:
    # take the time from the plant's /clock (rclpy's default: false)
    use_sim_time: true
    # variance per step of an unmodelled joint torque entering like the input [Nm^2] (through dt B(q)^-1 on qd; the input is the applied torque itself, so 0 by default)
    process_noise_torque: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # Q block of qd: variance per 1 ms step [(rad/s)^2]
    process_noise_velocity: [1.0e-10, 1.0e-10, 1.0e-10, 1.0e-10, 1.0e-10, 1.0e-10, 1.0e-10]
    # Q block of q: variance per step [rad^2]
    process_noise_position: [1.0e-12, 1.0e-12, 1.0e-12, 1.0e-12, 1.0e-12, 1.0e-12, 1.0e-12]
    # Q block of tau_ext (random walk): variance per step [Nm^2]
    process_noise_tau_ext: [0.0006, 0.0006, 0.0006, 0.0006, 0.0003, 0.0003, 0.0003]
    # R block of measured qd: variance [(rad/s)^2]
    measurement_noise_velocity: [1.0e-06, 1.0e-06, 1.0e-06, 1.0e-06, 1.0e-06, 1.0e-06, 1.0e-06]
    # R block of measured q: variance [rad^2]
    measurement_noise_position: [1.0e-08, 1.0e-08, 1.0e-08, 1.0e-08, 1.0e-08, 1.0e-08, 1.0e-08]
    # initial variance of the tau_ext state [Nm^2]
    initial_covariance_tau_ext: 1.0
    # rotor inertia in the observer's model [kg m^2] (read-only)
    armature: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # calibration file (YAML, see core/calibration.py) applied to the observer's model, or empty for the nominal model [path] (read-only)
    calibration: ""
    # which observer this node runs: 'ekf' (publishes under /ekf_observer/), 'momentum' (publishes under /momentum_observer/), 'ekf_commanded_torque' (publishes under /ekf_commanded_torque_observer/) (read-only)
    observer: "ekf_commanded_torque"
    # delivery of the 1 kHz streams: 'lockstep' (reliable, deep, transient-local queues; the plant steps only once the command and the observers' estimates of the sample are in, so a run is deterministic) or 'realtime' (best-effort keep-last; the plant steps at 1 kHz wall clock). Set the same mode on every node (read-only)
    mode: "lockstep"
    # a joint state stamped more than this many samples (1 ms each) after the last valid one is refused as a gap (a filter restarts at the next one; a single lost best-effort sample is not a gap) [samples] (read-only)
    max_joint_state_gap: 5
    # publish ~/diagnostics (innovation norms and NIS of that step) every this many filter steps; 1: every step. The health monitor checks every step whatever this is. Default 10 (100 Hz), which keeps a 1 kHz publication off the observer's cycle [steps] (read-only)
    diagnostics_period: 10
    # samples of the windowed NIS divergence test [samples] (read-only)
    nis_window: 100
    # false-alarm probability per window of the chi-square bound on the windowed NIS of a consistent filter [-] (read-only)
    nis_false_alarm: 1.0e-06
    # allowance for model mismatch: divergence is declared above this times the chi-square bound [-] (read-only)
    nis_scale: 3.0
    # sensor_msgs/JointState topic of the driver (ros2_control's joint_state_broadcaster: /joint_states); the joints are taken by name, in any order, extra joints ignored (read-only)
    joint_states_topic: "/joint_states"
    # QoS of the joint states and the commands: 'stream' (the mode's 1 kHz profile: lockstep reliable transient-local, realtime best-effort keep-last 1), 'reliable' (RELIABLE, VOLATILE, keep-last 10: what ros2_control's joint_state_broadcaster publishes and a JointGroupEffortController subscribes) or 'best_effort' (BEST_EFFORT, VOLATILE, keep-last 1) (read-only)
    driver_qos: "stream"
    # the driver's name of each model joint, in URDF order (panda_joint1 .. panda_joint7; an FR3's driver says fr3_joint1 .. fr3_joint7); joint states and command_joints use these names (read-only)
    driver_joint_names: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # observers that take the applied torque (momentum, ekf_commanded_torque): 'effort', the joint state's effort (a Franka's measured link-side torque), or 'command', the controller's command on command_topic as published (plus g(q) with robot_adds_gravity), for a driver whose effort is absent or not the applied torque. Ignored by the paper's EKF (read-only)
    applied_torque_input: "effort"
    # std_msgs/Float64MultiArray topic of the effort commands [Nm], one value per command_joints entry (a JointGroupEffortController's /<name>/commands) (read-only)
    command_topic: "/effort_command"
    # joints of the effort command, in its order (the effort controller's 'joints' list): each model joint once; extra joints get 0 Nm (read-only)
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # with applied_torque_input 'command': the robot adds g(q) to each command (a Franka does; the controller then has compensate_gravity false) (read-only)
    robot_adds_gravity: false

momentum_observer:
  ros__parameters:
    # take the time from the plant's /clock (rclpy's default: false)
    use_sim_time: true
    # momentum observer gain K_O per joint [1/s]
    k_o: [50.0, 50.0, 50.0, 50.0, 50.0, 50.0, 50.0]
    # rotor inertia in the observer's model [kg m^2] (read-only)
    armature: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # calibration file (YAML, see core/calibration.py) applied to the observer's model, or empty for the nominal model [path] (read-only)
    calibration: ""
    # which observer this node runs: 'ekf' (publishes under /ekf_observer/), 'momentum' (publishes under /momentum_observer/), 'ekf_commanded_torque' (publishes under /ekf_commanded_torque_observer/) (read-only)
    observer: "momentum"
    # delivery of the 1 kHz streams: 'lockstep' (reliable, deep, transient-local queues; the plant steps only once the command and the observers' estimates of the sample are in, so a run is deterministic) or 'realtime' (best-effort keep-last; the plant steps at 1 kHz wall clock). Set the same mode on every node (read-only)
    mode: "lockstep"
    # a joint state stamped more than this many samples (1 ms each) after the last valid one is refused as a gap (a filter restarts at the next one; a single lost best-effort sample is not a gap) [samples] (read-only)
    max_joint_state_gap: 5
    # sensor_msgs/JointState topic of the driver (ros2_control's joint_state_broadcaster: /joint_states); the joints are taken by name, in any order, extra joints ignored (read-only)
    joint_states_topic: "/joint_states"
    # QoS of the joint states and the commands: 'stream' (the mode's 1 kHz profile: lockstep reliable transient-local, realtime best-effort keep-last 1), 'reliable' (RELIABLE, VOLATILE, keep-last 10: what ros2_control's joint_state_broadcaster publishes and a JointGroupEffortController subscribes) or 'best_effort' (BEST_EFFORT, VOLATILE, keep-last 1) (read-only)
    driver_qos: "stream"
    # the driver's name of each model joint, in URDF order (panda_joint1 .. panda_joint7; an FR3's driver says fr3_joint1 .. fr3_joint7); joint states and command_joints use these names (read-only)
    driver_joint_names: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # observers that take the applied torque (momentum, ekf_commanded_torque): 'effort', the joint state's effort (a Franka's measured link-side torque), or 'command', the controller's command on command_topic as published (plus g(q) with robot_adds_gravity), for a driver whose effort is absent or not the applied torque. Ignored by the paper's EKF (read-only)
    applied_torque_input: "effort"
    # std_msgs/Float64MultiArray topic of the effort commands [Nm], one value per command_joints entry (a JointGroupEffortController's /<name>/commands) (read-only)
    command_topic: "/effort_command"
    # joints of the effort command, in its order (the effort controller's 'joints' list): each model joint once; extra joints get 0 Nm (read-only)
    command_joints: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # with applied_torque_input 'command': the robot adds g(q) to each command (a Franka does; the controller then has compensate_gravity false) (read-only)
    robot_adds_gravity: false

panda_sim:
  ros__parameters:
    # seed of the measurement noise [-] (read-only)
    seed: 0
    # std of the Gaussian noise on measured q [rad]
    noise_position: 0.0001
    # std of the noise on measured qd [rad/s]
    noise_velocity: 0.001
    # scale of the plant's Gaz friction (1 = the model's) [-] (read-only)
    friction_scale: 1.0
    # scale of every link's mass and inertia in the plant (1 = the model's) [-] (read-only)
    link_mass_scale: 1.0
    # per-body scale of mass and inertia in the plant, multiplying link_mass_scale: entry i for the body moved by joint i+1 (panda_link1..7; the last also scales the hand and fingers rigidly attached to panda_link7) [-] (read-only)
    link_mass_scales: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    # rotor inertia of the plant's joints [kg m^2] (read-only)
    armature: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # mass at the TCP unknown to the model [kg] (read-only)
    payload_mass: 0.0
    # apply Franka's torque and torque-rate limits
    torque_limits: true
    # franka-like: the plant adds g(q) itself, commands exclude gravity (read-only)
    gravity_compensation: false
    # simulate a stiff horizontal table under the TCP (read-only)
    surface: false
    # height of the table's top in the base frame [m] (read-only)
    surface_height: 0.2
    # largest force a simulated person applies at the TCP (norm of a scenario's pushes, overlapping ones summed, and of a /panda_sim/apply_wrench force; beyond it the scenario is refused, the message ignored): ISO/TS 15066's transient contact limit for hands and arms (2x 140-160 N), about the most one arm pushes [N] (read-only)
    max_applied_force: 300.0
    # largest torque about the TCP a simulated person applies (norm, as max_applied_force, for twists): max_applied_force at a 0.1 m lever arm of a hand on a hand-held TCP [Nm] (read-only)
    max_applied_torque: 30.0
    # delivery of the 1 kHz streams: 'lockstep' (reliable, deep, transient-local queues; the plant steps only once the command and the observers' estimates of the sample are in, so a run is deterministic) or 'realtime' (best-effort keep-last; the plant steps at 1 kHz wall clock). Set the same mode on every node (read-only)
    mode: "lockstep"
    # the scripted operator: a scenario name (config/scenarios), a YAML file, or 'none' (no operator; push with /panda_sim/apply_wrench) (read-only)
    scenario: "paper"
    # simulated time to run [s]; 0: the scenario's duration (without a scenario: until stopped) (read-only)
    duration: 0.0
    # publish /clock (the simulated time t_k, before joint state k) for the nodes on use_sim_time. Realtime: false when every node runs on the wall clock, as with a robot, which publishes no /clock: one 1 kHz publication less on the plant's cycle. Lockstep needs it (its nodes follow /clock): false is refused there (read-only)
    publish_clock: true
    # publish /panda_sim/external_joint_torques and /panda_sim/external_wrench_in_base_frame
    publish_ground_truth: true
    # how long a wrench received on /panda_sim/apply_wrench is applied [s]; 0: until the next message
    apply_wrench_duration: 0.0
    # realtime: consecutive cycles without a fresh command after which the plant raises communication_constraints_violation (brakes, ignores commands until ~/error_recovery) [cycles] (read-only)
    max_missed_cycles: 20
    # distance inside libfranka's joint position limits at which the plant raises joint_position_limits_violation (brakes, ignores commands until ~/error_recovery; joint_velocity_violation above the velocity limits); 0: at the limits, as a Panda [rad] (read-only)
    joint_limit_margin: 0.0
    # numpy .npz file written at shutdown with the per-cycle times of the plant (joint state published, command received, tick) (monotonic-clock ns, for `sensorless-impedance benchmark --graph`); '' for none (read-only)
    stats_file: ""
    # observers (topic prefixes) whose estimate of sample k the plant waits for in lockstep before stepping; empty entries are ignored, [''] waits for none (read-only)
    lockstep_observers: ["ekf_observer"]
    # start stepping once the controller (and the lockstep observers) are connected; false: wait for the ~/start service (std_srvs/Trigger) (read-only)
    autostart: true
    # with autostart: the /joint_states subscribers to wait for (e.g. 3: the controller, the EKF and a recorder), so that no endpoint joins the running loop: a subscriber that matches during a realtime run can stall the plant's publication for up to ~330 ms (docs/late_joiners.md) [subscribers] (read-only)
    autostart_subscribers: 1
    # with autostart: wall time to wait once connected before the first sample, for the discovery of the matched endpoints to settle [s] (read-only)
    autostart_delay: 0.0
    # end the process when the run's duration is reached (read-only)
    exit_when_done: false
    # fully qualified name of the one node whose commands on /effort_command are taken (e.g. '/impedance_controller'); '' for the first publisher that matched. Another publisher's are refused, naming it, until the commander leaves (read-only)
    commander: ""

recorder:
  ros__parameters:
    # take the time from the plant's /clock (rclpy's default: false)
    use_sim_time: true
    # bag directory to create (refused if not empty); '' for rosbag2_YYYY_MM_DD-HH_MM_SS in the working directory (read-only)
    output: ""
    # topics to record (each subscribed once a publisher appears, with that publisher's reliability and durability) (read-only)
    topics: ["/clock", "/joint_states", "/effort_command", "/impedance_controller/reference", "/impedance_controller/current_pose", "/impedance_controller/equilibrium_pose", "/panda_sim/external_joint_torques", "/panda_sim/external_wrench_in_base_frame", "/panda_sim/apply_wrench", "/ekf_observer/external_joint_torques", "/ekf_observer/external_wrench_in_base_frame", "/momentum_observer/external_joint_torques", "/momentum_observer/external_wrench_in_base_frame", "/ekf_commanded_torque_observer/external_joint_torques", "/ekf_commanded_torque_observer/external_wrench_in_base_frame", "/ekf_observer/diagnostics", "/ekf_commanded_torque_observer/diagnostics", "/robot_description", "/visualizer/markers", "/visualizer/tcp_displacement", "/visualizer/force_over_stiffness"]
    # MCAP chunk compression (read-only)
    compression: "zstd"
    # uncompressed size at which an MCAP chunk is closed and written (after a SIGKILL the file is readable up to the last chunk written; smaller loses less) [bytes] (read-only)
    chunk_size: 786432
    # messages received and not yet written that the recorder holds (the default: 10 s of the graph's ~10 kHz, ~45 MB); when it is full new messages are dropped, counted per topic and reported [messages] (read-only)
    queue_capacity: 100000

visualizer:
  ros__parameters:
    # take the time from the plant's /clock (rclpy's default: false)
    use_sim_time: true
    # delivery of the 1 kHz streams: 'lockstep' (reliable, deep, transient-local queues; the plant steps only once the command and the observers' estimates of the sample are in, so a run is deterministic) or 'realtime' (best-effort keep-last; the plant steps at 1 kHz wall clock). Set the same mode on every node (read-only)
    mode: "lockstep"
    # publication rate of the markers and the compliance check, on the node's clock (the plant's /clock with use_sim_time) [Hz] (read-only)
    rate: 30.0
    # mesh URIs of the link markers and /robot_description: 'file' (absolute file:// URIs of example-robot-data's meshes on this machine) or 'package' (package://example-robot-data/..., resolved by the viewer's ROS package path) (read-only)
    mesh_uris: "file"
    # topic prefixes of the observers whose estimated wrench is drawn (read-only)
    observers: ["ekf_observer", "momentum_observer", "ekf_commanded_torque_observer"]
    # translational stiffness of the impedance law, for F/K (set it to the controller's) [N/m]
    stiffness: [2000.0, 2000.0, 2000.0]
