# rtcore controller configuration. Every key is validated when the file is loaded;
# `rtcore sim --config FILE` takes another one.
control:
  robot: puma560.yaml            # the nominal model the controller believes (plant may differ)
  encoder_counts_per_motor_rev: 1000   # joint counts/rev = this * |gear ratio|
  torque_limit_nm: [90.0, 90.0]  # Eq. 7 (Sec. VI: current and voltage limits of the motors)
  tolerance_rad: [0.005, 0.0025] # prescribed tracking tolerance e, joints 2 and 3 (Sec. VI)
  kp: [191.4, 942.2]             # hand-set gains until the planner sets them (paper's result)
  kv: [27.7, 61.4]
  stop_decel_rad_s2: [15.0, 15.0]   # a controlled stop (SIGINT): to rest no faster than this; at the
                                    # time-optimal path's fastest point 15 needs no clamping (tests/test_hold.py)
  state_filter:
    jerk_psd: 1000.0             # white-jerk PSD of the encoder Kalman filter, (rad/s^3)^2/Hz
    measurement_std_counts: 0.2887

estimator:                       # NN fault estimator, Sec. IV; docs/estimator.md explains the choices
  enabled: true
  inputs: q_qd                   # Sec. VI: the network's inputs are q and q' (4), outputs one per joint
  hidden: 35                     # paper: 35 sigmoid hidden units
  filter_pole: 30.0              # p, 1/s (paper: 1; docs/estimator.md says why)
  learning_rate: 2.6             # Gamma while learning the healthy robot (paper: 2.6)
  monitor_learning_rate: 0.0     # Gamma while armed: the network holds the healthy model still
  fault_learning_rate: 800.0     # Gamma once a fault is declared: learn it fast for Eq. 27 (docs/estimator.md: measured)
  projection_radius: 12.0        # the ball of the projection G (paper: 12)
  dead_zone_rad_s: 0.0
  input_offset: [0.17, 0.17, 0.0, 0.0]   # q centred on the path, q' on rest
  input_scale: [0.2, 0.2, 3.0, 3.0]      # inputs scaled to about +-1
  init_seed: 0
  arm_after_s: 3.0               # learn the healthy robot first, then detect
  phase_baseline: true           # detect on E less its healthy mean at each row of the work cycle ...
  baseline_from_s: 1.5           # ... averaged from here (network held still) until armed
  detection_filter_s: 0.01       # ... through a 10 ms low-pass
  threshold_file: thresholds.yaml   # delta per joint, written by `rtcore calibrate`
  threshold_rad_s: [0.02, 0.02]  # used only without a threshold_file
  debounce_cycles: 1

supervisor:                      # the fuzzy supervisor of Sec. V (rtcore/control/supervisor.py)
  enabled: true
  priority: auto                 # auto: the fault tree decides; or dynamics / saturation first
  window_s: 0.9                  # a remedy is judged this long after it was applied ...
  settle_s: 0.6                  # ... it worked if the error was inside tolerance this long by then (~1 traversal)
  evidence_window_s: 0.05
  tracking_trigger: 1.0          # X1: |e| reaches the tolerance
  saturation_torque_nm: 0.5      # X2: a drive delivered this much less than it was sent ...
  saturation_trigger: 0.2        # ... in this fraction of the evidence window
  available_torque_margin: 1.0   # the torque a saturated drive delivered is its limit (the replan keeps Eq. 19's margin)
  early_settle_s: 0.25           # judged sooner: worked once inside this long and not rising ...
  early_fail_s: 0.15             # ... failed once outside this long and not falling
  trend_s: 0.1                   # rising / falling: the error's peak over the last 0.1 s against the one before
  relapse_s: 0.005               # accommodated, then outside this long: the other remedy, or the fallback
  fallback:                      # once both remedies have failed (docs/supervisor.md)
    slowdown_factors: [0.8, 0.6, 0.4, 0.25]   # time scaling of the work cycle, tried in turn
    ramp_s: 0.2                  # the speed moves to a new factor over this long
    stop_within_s: 3.0           # controlled stop if nothing holds the error inside by then
  hypotheses: {X3: dynamics, X2: saturation}
  evidence:
    X1: {signal: tracking_error, full_at: 2.0}
    X2: {signal: saturation, full_at: 3.0}
    X3: {signal: residual, full_at: 3.0}

# The paper's fuzzy fault tree (Eq. 28); the same sets as config/fault_tree.yaml, which
# explains them (`rtcore fault-tree config/rtcore.yaml` reads this section too).
fault_tree:
  label: accommodation signal
  top: "X3 | (X1 & X2)"
  events:
    X1: {label: path-tracking error, probability: [0.15, 0.20, 0.25, 0.30]}
    X2: {label: actuator saturation, probability: [0.05, 0.06, 0.07, 0.10]}
    X3: {label: robot dynamics error or other fault, probability: [0.012, 0.014, 0.016, 0.018]}

momentum_observer:               # the field's standard residual beside the paper's (rtcore/control/momentum_observer.py)
  enabled: false                 # config/anypath.yaml turns it on
  order: 2                       # K^2 / (s + K)^2 of the external torque (docs/estimator.md: 1 vs 2 measured)
  gain_1_s: 30.0
  ambiguous_speed_rad_s: 0.015   # the Coulomb sign is unknown below this reference speed ...
  ambiguous_samples: 2           # ... and for 2 samples after the reference reverses
  confident_speed_rad_s: 0.04    # an estimate this fast against the reference's sign gives the sign
  arm_after_s: 0.5
  phase_baseline: true           # on a repeating path: r less its healthy mean at each row ...
  baseline_s: 1.5                # ... averaged over 1.5 s from arm_after_s
  baseline_bound_fraction: 0.5
  threshold_nm: [2.0, 2.0]       # used only without momentum thresholds in estimator.threshold_file
  baseline_threshold_nm: [1.0, 1.0]

identification:                  # commissioning: the robot's own model (rtcore commission; rtcore/control/identification.py)
  enabled: false                 # config/anypath.yaml turns it on
  model_file: identified.yaml    # rtcore run reads it; simulated scenarios commission their own robot
  excitation_period_s: 4.0
  excitation_periods: 2
  excitation_amplitude_rad: [[0.3, -0.1, 0.05], [0.3, 0.12, -0.04]]
  window_s: 0.08
  min_speed_rad_s: 0.1
  prior_rel_std: 0.1

timing:
  rate_hz: 1000
  cycle_budget_us: 600           # optional tasks are skipped once a cycle has used this
  max_consecutive_misses: 10     # consecutive deadline misses before a safe stop
  warn_interval_s: 1.0
  spin_us: 150                   # WallClock: sleep to this long before each release, then spin
  sleep_slice_us: 100            # ... sleeping at most 100 us at a time: a VM's vCPU idle longer than the
                                 # host's halt polling is descheduled and wakes late, caches cold (docs/realtime.md)
  realtime:                      # wall-clock runs (rtcore bench, the daemon); each reported at start
    sched_fifo: true             # SCHED_FIFO for the control thread, where permitted
    priority: 80
    cpus: [1]                    # pin the control thread (empty list: leave the affinity)
    mlockall: true               # MCL_CURRENT | MCL_FUTURE
    timer_slack_ns: 1            # prctl(PR_SET_TIMERSLACK); 0 leaves the default (50 us)
    cpu_dma_latency: true        # hold /dev/cpu_dma_latency at 0 (no deep C-states)
    gc_freeze: true              # gc.freeze() the start-up heap
    gc_disable: true             # no garbage collection inside the loop
    move_children: true          # child processes (MCAP writer, replanner) off the control CPU
  tasks:                         # per-task budgets, us (measured every cycle; an overrun is counted, warned)
    # From `rtcore bench --duration 60 --suggest-budgets` (p99.9 x 1.25, rounded up to 10 us) on the
    # docs/results.md's machine, 2026-12-16 20:07 UTC, the slower of two runs; all of them: 840 us.
    read:     {budget_us: 70}
    estimate: {budget_us: 60}
    detect:   {budget_us: 200}   # the NN fault estimator, Eqs. 22-25
    supervise: {budget_us: 250, every: 10, optional: true}   # fuzzy supervisor at 100 Hz
    control:  {budget_us: 110}
    write:    {budget_us: 50}
    record:   {budget_us: 100}

bus:                             # the CAN bus of `rtcore run` (drivers/can/backend.py); docs/can.md
  node_ids: [2, 3]               # CANopen node ids of the joint 2 and joint 3 drives
  interface: null                # null: python-can's config (CAN_INTERFACE, can.conf), else socketcan
  channel: null                  # null: python-can's config (CAN_CHANNEL, can.conf), else vcan0
  bitrate: null                  # null: python-can's config
  stale_tpdo_cycles: 2           # a drive's TPDO may miss its window (late or missing) 2 cycles in a row; the 3rd: safe stop
  silent_tpdo_cycles: 2          # no TPDO at all, not even late, 2 cycles in a row; the 3rd: drive lost, safe stop
  tpdo_wait_fraction: 0.5        # read() waits up to half a period for the TPDOs after SYNC
  sdo_timeout_s: 0.5             # start-up: an SDO request unanswered this long fails (exit 3)
  drives:                        # joint 2, joint 3: configured over SDO before NMT start (docs/can.md)
    - &drive
      pdo_mapping: set           # set: write RPDO1/TPDO1 as rtcore frames them; check: refuse another mapping
      mode_of_operation: set     # set: 0x6060 = 10 (cyclic synchronous torque); check: 0x6061 must be 10
      sync_echo: true            # RPDO1 maps the SYNC counter echo 0x2001 (false: a drive without it)
      heartbeat_producer_ms: 100 # written to the drive's 0x1017
      heartbeat_consumer_ms: 500 # no heartbeat for this long: the drive is lost
      vendor_id: null            # expected identity 0x1018:1 / :2 (null: any)
      product_code: null
      rated_torque_mnm: null     # expected 0x6076 (null: the drive's, used to scale torque)
    - *drive
  startup_timeout_s: 10.0        # start-up waits this long for every drive's heartbeat
  enable_timeout_s: 2.0          # the CiA 402 enable sequence must end within this
  disable_timeout_s: 1.0         # stop: SYNC and read the states back until no drive is enabled
  stop_hold_cycles: 200          # SIGINT/SIGTERM: hold position (gravity compensated) 200 cycles, then disable
  max_speed_rad_s: 10.0          # a TPDO implying a faster joint is a malformed frame

planner:                         # Cahill's Steps 1-4 (rtcore plan; docs/planning.md)
  grid_intervals: 400            # uniform s-grid of each toppra solve (plus refinement at the ends)
  grid_refine_levels: 8          # grid points halving towards the path's ends and rest points
  viscous_tolerance_nm: 1.0e-3   # Newton iteration on the viscous term stops below this
  max_viscous_iterations: 30
  max_dense_iterations: 8        # re-solves with tightened limits if a control cycle exceeds one
  trial_timing: optimal          # Step 1 trial: time-optimal at the full limits, hand-set gains
  trial_traversals: 3            # trial (and margin-round) runs: this many traversals of the path
  tolerance_fraction: 0.5        # Eq. 18 with half the tolerance: the safety factor (docs/planning.md says why)
  margin_rounds: 3               # Step 4 runs that may widen the margins to what was commanded
  accommodation_reserve_nm: [8.0, 3.0]   # held back for Eq. 27 once a fault changes the dynamics
  verify_duration_s: null        # null: the scenario's duration_s
  disturbance_filter:            # Kalman low-pass of the encoder-derived q_d'' (filterpy)
    process_psd: 1.0e+5          # (rad/s^4)^2/Hz; docs/planning.md: how this was chosen
    measurement_std_counts: 0.2887   # encoder quantisation, 1/sqrt(12) count
    smoother: rts                # rts: offline zero-lag smoothing; none: the causal filter
