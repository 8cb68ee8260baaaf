name: fresh-waypoints-once
description: >
  A second path no calibration and no design choice saw: other waypoints, once at 8 s.
duration_s: 9.0
seed: 4
path:
  kind: waypoints
  waypoints_deg: [[5.0, 10.0], [20.0, 25.0], [-5.0, 30.0], [15.0, -5.0], [5.0, 10.0]]
  period_s: 8.0
  repeat: false
plant:
  mass_scale: [1.0, 1.03]
  viscous_scale: [1.05, 1.0]
  coulomb_scale: [1.05, 1.0]
sensors:
  ideal: false
faults: []
