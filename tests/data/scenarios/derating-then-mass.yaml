name: derating-then-mass
description: >
  After the derating is accommodated by replanning, a second fault: +10 % link-3 mass at 6 s.
  Actuator derating (Sec. V's second kind of fault): the same planned work cycle as
  paper-fault, but from t = 4 s joint 2's drive can deliver only 75 % of its torque (a
  drive limit in the plant, unknown to the controller), which makes the planned
  trajectory infeasible. The right remedy is replanning within the torque that is
  really available.
duration_s: 8.0
seed: 1
reference: planned
path:
  kind: bump
  start_deg: [0.0, 0.0]
  amplitude_deg: [20.0, 20.0]
  period_s: 10.0
  repeat: true
plant:
  mass_scale: [1.0, 1.03]
  viscous_scale: [1.05, 1.0]
  coulomb_scale: [1.05, 1.0]
sensors:
  ideal: false
  noise_counts_rms: 0.1
faults:
  - {kind: torque_derating, joint: 2, scale: 0.75, time_s: 4.0, profile: abrupt}
  - {kind: link_mass, link: 3, scale: 1.10, time_s: 6.0, profile: abrupt}
