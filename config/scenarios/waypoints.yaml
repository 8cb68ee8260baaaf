name: waypoints
description: >
  A second task, not from the paper, so that nothing is tuned to the paper's path: a
  clamped cubic spline through joint-space waypoints, closed (it ends where it starts, at rest), run as a
  work cycle, with the same model error as `nominal` (5 % more friction on joint 2, 3 %
  heavier forearm) and 1000-count motor encoders; the planned reference (Cahill's Steps 1-4).
duration_s: 10.0
seed: 2
path:
  kind: waypoints
  waypoints_deg: [[0.0, 0.0], [15.0, -10.0], [30.0, 20.0], [10.0, 35.0], [0.0, 0.0]]
  period_s: 10.0
  repeat: true
plant:
  mass_scale: [1.0, 1.03]
  viscous_scale: [1.05, 1.0]
  coulomb_scale: [1.05, 1.0]
sensors:
  ideal: false
faults: []
reference: planned
