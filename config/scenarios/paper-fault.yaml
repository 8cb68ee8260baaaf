name: paper-fault
description: >
  The paper's fault scenario (Sec. VI): the Step 4 time-optimal trajectory of Cahill's
  scheme on the paper's path (each joint a 20 deg bump), repeated as a work cycle; at
  t = 4 s the mass of link 3 rises by 10 % (plant only: the controller's model does not
  know). The healthy robot already differs from the model (5 % friction on joint 2, 3 %
  heavier forearm) and the encoders quantise with a little count noise.
duration_s: 7.0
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
  - {kind: link_mass, link: 3, scale: 1.10, time_s: 4.0, profile: abrupt}
