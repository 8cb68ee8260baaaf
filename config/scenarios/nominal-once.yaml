name: nominal-once
description: >
  The paper's test path (each joint a 20 deg bump) once, at its nominal 10 s, on the
  healthy robot of `nominal` (5 % more friction on joint 2, 3 % heavier forearm): a motion
  that does not repeat, so no per-row baseline; what the residuals must hold on any path.
duration_s: 10.0
seed: 1
path:
  kind: bump
  start_deg: [0.0, 0.0]
  amplitude_deg: [20.0, 20.0]
  period_s: 10.0
  repeat: false
plant:
  mass_scale: [1.0, 1.03]
  viscous_scale: [1.05, 1.0]
  coulomb_scale: [1.05, 1.0]
sensors:
  ideal: false
faults: []
