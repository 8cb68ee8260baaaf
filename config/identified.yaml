# Written by `rtcore commission`; do not edit by hand.
base_parameters:
  k11: 3.9933450625229137
  k12: 0.11518383603735705
  k22: 0.691283626108012
  ax: -0.000760480717757393
  ay: 0.1514688800117715
  g2x: 32.28717851760966
  g2y: 1.0746238507215295
  g3x: -4.988662375311673e-05
  g3y: 3.3970575551522852
  b2: 9.996489289454377
  b3: 3.840791319380887
  cp2: 14.530456405745477
  cp3: 7.199200836490358
  cn2: -7.781848671448434
  cn3: -5.747572556158339
provenance:
  nominal:
    k11: 3.949384797
    k12: 0.10951999999999999
    k22: 0.6863933319379999
    ax: 0.0
    ay: 0.1450848
    g2x: 31.939790400000003
    g2y: 1.0241639999999999
    g3x: 0.0
    g3y: 3.2961600000000004
    b2: 9.496868641825001
    b3: 3.9804259903721997
    cp2: 13.58469
    cp3: 7.0892316
    cn2: -7.654864999999999
    cn3: -5.639161499999999
  residual_rms_nm:
  - 0.03495045792831696
  - 0.15109075102353234
  samples:
  - 5544
  - 6860
  trial_rank: 15
  command: rtcore commission --scenario nominal --out config/identified.yaml
  date: '2026-12-18'
  scenario: nominal
  trial_s: 8.001
  excitation:
    period_s: 4.0
    periods: 2
    amplitude_rad:
    - - 0.3
      - -0.1
      - 0.05
    - - 0.3
      - 0.12
      - -0.04
  prior_rel_std: 0.1
  robot: /work/wt-anypath/config/puma560.yaml
