name: waypoints-once
description: >
  The waypoints path of `waypoints` once, at its nominal 10 s (no planning), on the same
  healthy robot: a motion that does not repeat (no per-row baseline).
duration_s: 10.0
seed: 2
path:
  kind: waypoints
  waypoints_deg: [[0.0, 0.0], [15.0, -10.0], [30.0, 20.0], [10.0, 35.0], [0.0, 0.0]]
  period_s: 10.0
  repeat: false
plant:
  mass_scale: [1.0, 1.03]
  viscous_scale: [1.05, 1.0]
  coulomb_scale: [1.05, 1.0]
sensors:
  ideal: false
faults: []
