# A short scenario for tests: one 20 N push down on the TCP (base frame), held for 3 s.
name: push_hold
description: One 20 N push along -z with 0.3 s ramps, flat from 1.3 s to 4.3 s.
duration: 6.0  # [s]
surface: null
events:
  - kind: push             # force [N] at the TCP, base frame
    vector: [0.0, 0.0, -20.0]
    start: 1.0             # [s]
    duration: 3.6          # [s] onset + 3 s flat top + release
    ramp: 0.3              # [s]
