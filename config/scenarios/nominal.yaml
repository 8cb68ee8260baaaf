name: nominal
description: >
  The paper's test path (Sec. VI: each joint a 20 deg bump, nominal period 10 s) with
  no fault. The real robot differs from the controller's model as a real one does:
  5 % more viscous and Coulomb friction on joint 2, 3 % heavier forearm; 1000-count
  motor encoders.
duration_s: 10.0
seed: 1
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
faults: []
