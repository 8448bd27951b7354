# The workspace check: hold still 2 s, then 20 N pushes along three directions of the base frame
# and a twist, each held long enough for the TCP to settle. Meant to be run from any
# configuration: sensorless-impedance experiment --scenario workspace --q "q1 ... q7".
name: workspace
description: Hold 2 s, then 20 N along +x, -y, +z (5 s each, 0.3 s ramps) and 2 Nm about z.
duration: 22.0  # [s]
surface: null
events:
  - kind: push             # force [N] at the TCP, base frame
    vector: [20.0, 0.0, 0.0]
    start: 2.0             # [s]
    duration: 4.0          # [s] onset + flat top + release
    ramp: 0.3              # [s]
  - kind: push
    vector: [0.0, -20.0, 0.0]
    start: 7.0
    duration: 4.0
    ramp: 0.3
  - kind: push
    vector: [0.0, 0.0, 20.0]
    start: 12.0
    duration: 4.0
    ramp: 0.3
  - kind: twist            # torque [Nm] about the TCP, base frame
    vector: [0.0, 0.0, 2.0]
    start: 17.0
    duration: 4.5
    ramp: 0.3
