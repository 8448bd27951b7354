# A plant that differs from the observers' and the controller's model, in ROS 2 params-file
# format; sections not given keep the defaults of config/panda.yaml:
#   sensorless-impedance experiment --params-file config/mismatch.yaml
#   sensorless-impedance mismatch-report       (reads this file's panda_sim section)
panda_sim:
  ros__parameters:
    # link masses and inertias +-10 %, alternating along the chain (the last entry also scales
    # the hand and fingers)
    link_mass_scales: [1.1, 0.9, 1.1, 0.9, 1.1, 0.9, 1.1]
    # friction 1.5 x the model's Gaz friction
    friction_scale: 1.5
    # rotor inertia the URDF lacks [kg m^2]
    armature: [0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05]
    # payload at the TCP unknown to the model [kg]
    payload_mass: 0.5
