name: ideal
description: >
  The plant equals the controller's model and the sensors are ideal (exact angles
  and velocities): the tracking error must sit at numerical-noise level.
duration_s: 10.0
seed: 0
path:
  kind: bump
  start_deg: [0.0, 0.0]
  amplitude_deg: [20.0, 20.0]
  period_s: 10.0
sensors:
  ideal: true
faults: []
