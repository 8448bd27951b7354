# Free-motion excitation for calibration (`sensorless-impedance calibrate`): no operator, no
# contact; the impedance equilibrium follows a smooth joint-space multi-sine around the ready pose
# (see sensorless_impedance/core/reference.py), within the Panda's joint limits less 0.1 rad and
# within half its velocity limits. Three harmonics with incommensurate frequencies, Schroeder
# phases shifted per joint, faded in and out over 2 s.
name: excitation
description: >-
  Free motion for calibration: joint-space multi-sine (0.11, 0.19, 0.31 Hz) of up to 0.5 rad per
  joint around the ready pose for 40 s, no external wrench.
duration: 42.0  # [s]
initial_configuration: [0.0, -0.7853981633974483, 0.0, -2.356194490192345, 0.0, 1.5707963267948966, 0.7853981633974483]  # [rad] ready pose
surface: null
joint_trajectory:
  kind: multisine
  amplitude: [0.5, 0.4, 0.5, 0.5, 0.6, 0.5, 0.6]  # [rad] bound of |q_ref - q_0|
  frequencies: [0.11, 0.19, 0.31]                # [Hz]
  start: 0.5      # [s]
  duration: 41.0  # [s] fade-in + motion + fade-out
  ramp: 2.0       # [s]
events: []
