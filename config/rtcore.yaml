# rtcore controller configuration. Every key is validated when the file is loaded;
# `rtcore sim --config FILE` takes another one.
control:
  robot: puma560.yaml            # the nominal model the controller believes (plant may differ)
  encoder_counts_per_motor_rev: 1000   # joint counts/rev = this * |gear ratio|
  torque_limit_nm: [90.0, 90.0]  # Eq. 7 (Sec. VI: current and voltage limits of the motors)
  tolerance_rad: [0.005, 0.0025] # prescribed tracking tolerance e, joints 2 and 3 (Sec. VI)
  kp: [191.4, 942.2]             # hand-set gains until the planner sets them (paper's result)
  kv: [27.7, 61.4]
  state_filter:
    jerk_psd: 1.0e+4             # white-jerk PSD of the encoder Kalman filter, (rad/s^3)^2/Hz
    measurement_std_counts: 0.2887

timing:
  rate_hz: 1000
  cycle_budget_us: 600           # optional tasks are skipped once a cycle has used this
  max_consecutive_misses: 10     # consecutive deadline misses before a safe stop
  warn_interval_s: 1.0
  spin_us: 150
  tasks:                         # per-task budgets, us (measured every cycle)
    read:     {budget_us: 150}
    estimate: {budget_us: 50}
    detect:   {budget_us: 80}    # the NN fault estimator, Eqs. 22-25
    control:  {budget_us: 50}
    write:    {budget_us: 100}
    record:   {budget_us: 50}
