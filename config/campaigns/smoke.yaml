name: smoke
description: >
  A quick check of the whole campaign path (12 short runs): 4 healthy robots, and link-3
  mass faults of +10 % and +25 %, abrupt and incipient, on robots 0 and 1. The paper's
  planned scenario, cut to 5 s (the estimator arms at 3 s, the fault comes at 4 s).
scenario: paper-fault
seed: 1
duration_s: 5.0
healthy_robots: 4
fault_robots: 2
faults:
  kind: [link_mass]
  link: [3]
  scale: [1.10, 1.25]
  time_s: [4.0]
  profile: [abrupt, incipient]
  tau_s: [0.2]
factors:
  model_error: [0.05]
timeout_s: 120
