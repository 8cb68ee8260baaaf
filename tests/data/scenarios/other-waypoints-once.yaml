name: other-waypoints-once
description: >
  Waypoints no calibration runs (rtcore calibrate's scenarios are paper-fault, nominal-once
  and waypoints-once), once at 10 s, on the healthy robot of `nominal`.
duration_s: 10.0
seed: 3
path:
  kind: waypoints
  waypoints_deg: [[0.0, 0.0], [-10.0, 15.0], [25.0, 30.0], [35.0, 5.0], [0.0, 0.0]]
  period_s: 10.0
  repeat: false
plant:
  mass_scale: [1.0, 1.03]
  viscous_scale: [1.05, 1.0]
  coulomb_scale: [1.05, 1.0]
sensors:
  ideal: false
faults: []
