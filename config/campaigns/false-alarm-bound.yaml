name: false-alarm-bound
description: >
  The false-alarm rate of the shipped threshold, bounded: 1000 healthy robots of the
  paper's scenario (each within +-5 % of its robot in link masses and frictions, the
  seeds rtcore calibrate does not use), and the link-3 mass sweep (+2 % to +50 %) on
  robots 0..19. 0 alarms in 1000 runs bound the rate below 0.37 % (95 %, Clopper-Pearson).
scenario: paper-fault
seed: 5000
healthy_robots: 1000
fault_robots: 20
faults:
  kind: [link_mass]
  link: [3]
  scale: [1.02, 1.05, 1.10, 1.15, 1.20, 1.25, 1.30, 1.35, 1.40, 1.50]
  time_s: [4.0]
  profile: [abrupt]
factors:
  model_error: [0.05]
