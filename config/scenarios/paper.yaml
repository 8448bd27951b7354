# The default scenario of `sensorless-impedance experiment`: from the ready pose, the operator
# pushes along both directions of every base axis and twists about every base axis (about 30 s),
# then holds a push for 7 s and a twist for 4.5 s. Forces [N] and torques [Nm] act on the TCP,
# expressed in the base frame panda_link0. Magnitudes are kept where a 2000 N/m translational
# spring yields at most ~15 mm and a 100 Nm/rad rotational spring at most ~0.03 rad.
name: paper
description: >-
  Pushes (15-25 N) along +-x, +-y, +-z and twists (1.5-2.5 Nm) about +-x, +-y, +-z, 2.2 s each
  with 0.5 s ramps and 0.6 s rest between (about 34 s); then a 20 N push along -z held for 7 s
  and a 2 Nm twist about +z held for 4.5 s.
duration: 51.0  # [s]
initial_configuration: [0.0, -0.7853981633974483, 0.0, -2.356194490192345, 0.0, 1.5707963267948966, 0.7853981633974483]  # [rad] ready pose
surface: null
events:
  # Pushes along every base axis, both signs: 2.2 s each, 0.5 s ramps (a person's push rises
  # over about half a second), 1.2 s flat tops, 0.6 s rest between.
  - {kind: push, vector: [20.0, 0.0, 0.0], start: 1.0, duration: 2.2, ramp: 0.5}
  - {kind: push, vector: [-20.0, 0.0, 0.0], start: 3.8, duration: 2.2, ramp: 0.5}
  - {kind: push, vector: [0.0, 15.0, 0.0], start: 6.6, duration: 2.2, ramp: 0.5}
  - {kind: push, vector: [0.0, -15.0, 0.0], start: 9.4, duration: 2.2, ramp: 0.5}
  - {kind: push, vector: [0.0, 0.0, 25.0], start: 12.2, duration: 2.2, ramp: 0.5}
  - {kind: push, vector: [0.0, 0.0, -25.0], start: 15.0, duration: 2.2, ramp: 0.5}
  # Twists about every base axis, both signs, with the same timing.
  - {kind: twist, vector: [2.0, 0.0, 0.0], start: 17.8, duration: 2.2, ramp: 0.5}
  - {kind: twist, vector: [-2.0, 0.0, 0.0], start: 20.6, duration: 2.2, ramp: 0.5}
  - {kind: twist, vector: [0.0, 1.5, 0.0], start: 23.4, duration: 2.2, ramp: 0.5}
  - {kind: twist, vector: [0.0, -1.5, 0.0], start: 26.2, duration: 2.2, ramp: 0.5}
  - {kind: twist, vector: [0.0, 0.0, 2.5], start: 29.0, duration: 2.2, ramp: 0.5}
  - {kind: twist, vector: [0.0, 0.0, -2.5], start: 31.8, duration: 2.2, ramp: 0.5}
  # Long holds, with rest before and after: 20 N down, flat from 35.5 s to 42.5 s (7 s) ...
  - {kind: push, vector: [0.0, 0.0, -20.0], start: 35.0, duration: 8.0, ramp: 0.5}
  # ... and 2 Nm about +z, flat from 44.5 s to 49.0 s (4.5 s); rest until 51 s.
  - {kind: twist, vector: [0.0, 0.0, 2.0], start: 44.0, duration: 5.5, ramp: 0.5}
