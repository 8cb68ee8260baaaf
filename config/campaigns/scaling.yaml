name: scaling
description: >
  A tenth of false-alarm-bound, in the same proportions (each robot commissioned, five
  healthy runs to one faulted, eleven runs on each faulted robot): its first 100 healthy
  robots and the link-3 mass sweep on robots 0 and 1, 120 runs. For runs per minute against
  --workers in minutes rather than an hour.
scenario: paper-fault
seed: 5000
healthy_robots: 100
fault_robots: 2
faults:
  kind: [link_mass]
  link: [3]
  scale: [1.02, 1.05, 1.10, 1.15, 1.20, 1.25, 1.30, 1.35, 1.40, 1.50]
  time_s: [4.0]
  profile: [abrupt]
factors:
  model_error: [0.05]
