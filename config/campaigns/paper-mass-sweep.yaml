name: paper-mass-sweep
description: >
  The paper's question (Sec. VI): how the detection delay and the accommodation outcome
  change with the link-3 mass fault, from +2 % to +50 %. The paper's scenario (the Step 4
  time-optimal trajectory, the fault at t = 4 s, abrupt) on 10 robots, each within +-5 % of
  the scenario's robot in link masses and frictions; 20 healthy robots for the false alarms.
scenario: paper-fault
seed: 1
healthy_robots: 20
fault_robots: 10
faults:
  kind: [link_mass]
  link: [3]
  scale: [1.02, 1.05, 1.10, 1.15, 1.20, 1.30, 1.40, 1.50]
  time_s: [4.0]
  profile: [abrupt]
factors:
  model_error: [0.05]
