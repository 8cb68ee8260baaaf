# Written by `rtcore commission`; do not edit by hand.
base_parameters:
  k11: 3.993345062522899
  k12: 0.11518383603734555
  k22: 0.6912836261080284
  ax: -0.0007604807177510236
  ay: 0.15146888001176492
  g2x: 32.28717851760962
  g2y: 1.074623850721632
  g3x: -4.988662375082242e-05
  g3y: 3.397057555152249
  b2: 9.99648928945436
  b3: 3.8407913193808896
  coulomb2_pos: 14.53045640574555
  coulomb2_neg: -7.781848671448354
  coulomb3_pos: 7.1992008364903635
  coulomb3_neg: -5.747572556158348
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
    coulomb2_pos: 13.58469
    coulomb2_neg: -7.654864999999999
    coulomb3_pos: 7.0892316
    coulomb3_neg: -5.639161499999999
  residual_rms_nm:
  - 0.03495045792831699
  - 0.15109075102353214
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
