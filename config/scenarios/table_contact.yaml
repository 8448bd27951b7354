# Interaction with an environment: a stiff table 10 mm below the fingertips
# of the ready pose. No operator: the impedance equilibrium of the TCP is moved 20 mm down over
# 2 s (10 mm to reach the table, 10 mm of commanded penetration below its top), held for 6 s, and
# moved back. With K_z = 2000 N/m the impedance law asks for K_z x 10 mm = 20 N on the table.
# The ground truth includes the contact (MuJoCo's qfrc_constraint and contact wrench).
name: table_contact
description: >-
  The TCP equilibrium is moved 20 mm down into a table whose top is 10 mm below the fingertips
  (10 mm commanded penetration, 20 N expected), held for 6 s, then moved back up.
duration: 12.0  # [s]
initial_configuration: [0.0, -0.7853981633974483, 0.0, -2.356194490192345, 0.0, 1.5707963267948966, 0.7853981633974483]  # [rad] ready pose
surface:
  height: 0.4674  # [m] table top in the base frame: the ready pose's fingertips (0.4774 m) - 10 mm
equilibrium_moves:
  - {translation: [0.0, 0.0, -0.020], start: 1.0, duration: 2.0}  # [m], [s], [s]
  - {translation: [0.0, 0.0, 0.0], start: 9.0, duration: 2.0}
events: []
