"""The controller's configuration tree (config/rtcore.yaml), loaded and validated once.

Every section's class is here, the algorithms' included (the estimator, filters, planner and
supervisor take theirs as arguments), so loading a config imports none of the algorithms.

The machinery (``parse``, ``spec``, ``ConfigError``, ``load_yaml``) lives in
``rtcore.schema``; it is re-exported here so callers have one import.
"""

from __future__ import annotations

import dataclasses
import enum
import itertools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from rtcore.fuzzy.tree import FaultTree
from rtcore.schema import (  # noqa: F401  (re-exported)
    CONFIG_DIR,
    ConfigError,
    _convert,
    load_yaml,
    parse,
    spec,
    to_plain,
)


@dataclasses.dataclass(frozen=True)
class TaskBudget:
    budget_us: float = spec(gt=0.0, doc="time budget of the task per run, us")
    every: int = spec(1, min=1, max=1_000_000, doc="run every N cycles")
    optional: bool = spec(False, doc="may be skipped in an overrunning cycle")


@dataclasses.dataclass(frozen=True)
class RealtimeConfig:
    """Process set-up for a wall-clock run (rtcore.runtime.realtime); each is applied only if asked for."""

    sched_fifo: bool = spec(False, doc="run the control thread SCHED_FIFO")
    priority: int = spec(80, min=1, max=99, doc="SCHED_FIFO priority")
    cpus: tuple[int, ...] = spec((), min=0, doc="CPU affinity of the control thread (empty: any)")
    mlockall: bool = spec(False, doc="lock current and future memory (no page faults)")
    timer_slack_ns: int = spec(0, min=0, doc="prctl timer slack, ns (0: leave the default)")
    cpu_dma_latency: bool = spec(False, doc="hold /dev/cpu_dma_latency at 0 while running")
    gc_freeze: bool = spec(True, doc="collect and freeze the start-up heap before the loop")
    gc_disable: bool = spec(True, doc="no garbage collection while the loop runs")
    move_children: bool = spec(True, doc="with cpus: move child processes to the other CPUs")


@dataclasses.dataclass(frozen=True)
class TimingConfig:
    tasks: dict[str, TaskBudget] = spec(doc="per-task budgets, by task name")
    rate_hz: float = spec(1000.0, min=1.0, max=20000.0, doc="control rate")
    cycle_budget_us: float = spec(600.0, gt=0.0, doc="optional tasks are skipped past this")
    max_consecutive_misses: int = spec(10, min=1, doc="then: safe stop")
    warn_interval_s: float = spec(1.0, min=0.0)
    spin_us: float = spec(150.0, min=0.0, doc="WallClock: spin this long before each deadline")
    sleep_slice_us: float = spec(0.0, min=0.0, doc="WallClock: sleep in pieces no longer than this (0: one sleep)")
    realtime: RealtimeConfig = spec(RealtimeConfig(), doc="wall-clock process set-up")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)

    def _validate(self, file, key):
        if abs(1e9 / self.rate_hz - self.period_ns) > 1e-6 * self.period_ns:
            raise ConfigError(file, f"{key}.rate_hz", "the period must be a whole number of ns")


@dataclasses.dataclass(frozen=True)
class ControlConfig:
    state_filter: KalmanTuning = spec(doc="encoder -> (q, q', q'') Kalman filter")
    robot: str = spec("puma560.yaml", doc="nominal robot model, relative to this file")
    encoder_counts_per_motor_rev: int = spec(1000, min=1, doc="motor encoder resolution")
    torque_limit_nm: tuple[float, float] = spec((90.0, 90.0), gt=0.0, doc="Eq. 7, per joint")
    tolerance_rad: tuple[float, float] = spec((0.005, 0.0025), gt=0.0, doc="prescribed |e|, Sec. VI")
    kp: tuple[float, float] = spec((191.4, 942.2), gt=0.0, doc="hand-set gains, 1/s^2")
    kv: tuple[float, float] = spec((27.7, 61.4), gt=0.0, doc="hand-set gains, 1/s")
    stop_decel_rad_s2: tuple[float, float] = spec(
        (15.0, 15.0), gt=0.0, doc="a controlled stop brings each joint to rest no faster than this")


@dataclasses.dataclass(frozen=True)
class DriveConfig:
    """One joint drive's start-up configuration over SDO, before NMT start (drivers/can/sdo.py)."""

    pdo_mapping: Literal["set", "check"] = spec(
        "set", doc="set: write RPDO1/TPDO1 mapping and communication parameters, then read them back; "
                   "check: read them, refuse a drive mapped otherwise")
    mode_of_operation: Literal["set", "check"] = spec(
        "set", doc="set: write 0x6060 = 10 (cyclic synchronous torque) and read 0x6061 back; check: read only")
    sync_echo: bool = spec(True, doc="RPDO1 carries the SYNC counter echo (object 0x2001); false for a "
                                     "drive without it (4-byte RPDO1)")
    heartbeat_producer_ms: int = spec(100, min=1, max=65535, doc="written to the drive's 0x1017")
    heartbeat_consumer_ms: int = spec(
        500, min=1, max=65535, doc="the controller's consumer time: no heartbeat this long, the drive is lost")
    vendor_id: int | None = spec(None, min=0, max=0xFFFFFFFF, doc="expected 0x1018:1 (null: any)")
    product_code: int | None = spec(None, min=0, max=0xFFFFFFFF, doc="expected 0x1018:2 (null: any)")
    rated_torque_mnm: int | None = spec(None, min=1, max=0xFFFFFFFF,
                                        doc="expected 0x6076, mN m (null: use what the drive reports)")

    def _validate(self, file, key):
        if self.heartbeat_consumer_ms <= self.heartbeat_producer_ms:
            raise ConfigError(file, f"{key}.heartbeat_consumer_ms" if key else "heartbeat_consumer_ms",
                              f"{self.heartbeat_consumer_ms} ms must exceed heartbeat_producer_ms "
                              f"({self.heartbeat_producer_ms} ms)")


@dataclasses.dataclass(frozen=True)
class BusConfig:
    """The CAN bus of the controller daemon (drivers/can/backend.py, rtcore run)."""

    node_ids: tuple[int, int] = spec((2, 3), min=1, max=127, doc="CANopen node ids of the joint 2, 3 drives")
    interface: str | None = spec(None, doc="python-can interface (None: CAN_INTERFACE / can.conf, else socketcan)")
    channel: str | None = spec(None, doc="python-can channel (None: CAN_CHANNEL / can.conf, else vcan0)")
    bitrate: int | None = spec(None, min=1, doc="bit/s (None: python-can's configuration)")
    stale_tpdo_cycles: int = spec(2, min=0, doc="a drive's TPDO may miss its window this many cycles in a row")
    silent_tpdo_cycles: int = spec(2, min=0, doc="a drive may send no TPDO at all this many cycles in a row")
    tpdo_wait_fraction: float = spec(0.5, gt=0.0, max=0.95, doc="of the period: how long read() waits for TPDOs")
    drives: tuple[DriveConfig, DriveConfig] = spec(
        (DriveConfig(), DriveConfig()), doc="per drive (joint 2, joint 3): what start-up configures and expects")
    sdo_timeout_s: float = spec(0.5, gt=0.0, doc="start-up: an SDO request unanswered this long fails")
    startup_timeout_s: float = spec(10.0, gt=0.0, doc="start-up waits this long for every drive's heartbeat")
    enable_timeout_s: float = spec(2.0, gt=0.0, doc="the CiA 402 enable sequence must end within this")
    disable_timeout_s: float = spec(1.0, gt=0.0, doc="stop: read the drives' states back this long at most")
    stop_hold_cycles: int = spec(200, min=0, doc="rtcore run on SIGINT/SIGTERM: hold this many cycles, then disable")
    max_speed_rad_s: float = spec(10.0, gt=0.0, doc="a TPDO implying a faster joint is malformed")

    def _validate(self, file, key):
        if self.node_ids[0] == self.node_ids[1]:
            raise ConfigError(file, f"{key}.node_ids" if key else "bus.node_ids", "the two node ids must differ")


# -- the algorithms' sections ----------------------------------------------------------------
@dataclass(frozen=True)
class KalmanTuning:
    jerk_psd: float = spec(gt=0.0, doc="white-jerk power spectral density, (rad/s^3)^2 / Hz")
    measurement_std_counts: float = spec(0.2887, gt=0.0, doc="1/sqrt(12): quantisation")


# -- Cahill Step 1: low-pass of the encoder-derived acceleration disturbance (Sec. VI) ------------
@dataclass(frozen=True)
class DisturbanceFilterTuning:
    """Kalman low-pass of q_d'' (Eq. 12) identified from finite differences of encoder data."""

    process_psd: float = spec(
        1.0e5, gt=0.0, doc="white noise on d^2(q_d'')/dt^2 of the filter's model, (rad/s^4)^2 / Hz")
    measurement_std_counts: float = spec(
        0.2887, gt=0.0, doc="encoder noise, counts rms (1/sqrt(12): quantisation)")
    smoother: Literal["rts", "none"] = spec(
        "rts", doc="rts: Rauch-Tung-Striebel smoothing (offline, zero lag); none: the causal filter")


@dataclass(frozen=True)
class EstimatorConfig:
    enabled: bool = spec(True, doc="run the fault estimator task")
    inputs: Literal["q_qd", "q_qd_tau", "q_qd_sign", "q_qd_sign_acc"] = spec(
        "q_qd", doc="network inputs (Sec. VI: q and q'); _tau adds the torque delivered, _sign "
                    "tanh(q_r' / sign_width) per joint, _acc the reference acceleration q_r''")
    sign_width_rad_s: float = spec(0.05, gt=0.0, doc="velocity over which the _sign input turns over")
    hidden: int = spec(35, min=1, max=1000, doc="hidden sigmoid units (paper: 35)")
    filter_pole: float = spec(1.0, gt=0.0, doc="p of Eqs. 22-24, 1/s (paper: 1)")
    learning_rate: float = spec(2.6, min=0.0, doc="Gamma of Eq. 25 (paper: 2.6) while learning the healthy robot")
    monitor_learning_rate: float | None = spec(None, min=0.0, doc="Gamma while armed and healthy (None: learning_rate)")
    fault_learning_rate: float | None = spec(None, min=0.0, doc="Gamma once a fault is declared (None: learning_rate)")
    detection_filter_s: float = spec(0.0, min=0.0, doc="time constant of a low-pass of E for detection, at the control period; a late sample counts as one (0: none)")
    phase_baseline: bool = spec(True, doc="subtract E's mean per work-cycle row, learned before arming")
    baseline_from_s: float = spec(1.0, min=0.0, doc="network held from here; E averaged per row until armed")
    projection_radius: float = spec(12.0, gt=0.0, doc="radius of the ball of the projection G (paper: 12)")
    dead_zone_rad_s: float = spec(0.0, min=0.0, doc="no adaptation while every |E_j| is below this")
    input_offset: tuple[float, ...] = spec((0.0, 0.0, 0.0, 0.0), doc="subtracted from the raw inputs")
    input_scale: tuple[float, ...] = spec((0.5, 0.5, 3.0, 3.0), gt=0.0, doc="raw inputs are divided by this")
    init_seed: int = spec(0, min=0, doc="seed of the hidden-layer initialisation")
    init_gain: float = spec(1.0, gt=0.0, doc="std of the hidden weights times sqrt(inputs)")
    arm_after_s: float = spec(3.0, min=0.0, doc="learn the healthy robot this long before detecting")
    threshold_rad_s: tuple[float, float] = spec((0.05, 0.05), gt=0.0, doc="delta per joint, if no threshold_file")
    baseline_band_rad_s: float | None = spec(None, gt=0.0, doc="the per-row baselines judge a sample only "
                                             "while the estimated velocity is this close to the reference's "
                                             "(None: always)")
    judge_without_baseline: bool = spec(True, doc="judge the statistic where no per-row baseline is "
                                        "(false: there only the momentum observer detects)")
    plain_threshold_rad_s: tuple[float, float] | None = spec(
        None, gt=0.0, doc="delta where no per-row baseline is judged (a path that does not repeat, a "
        "replanned one); None: threshold_rad_s")
    threshold_file: str = spec("", doc="YAML written by `rtcore calibrate`, relative to the config")
    debounce_cycles: int = spec(1, min=1, doc="samples over threshold in a row before an alarm")

    @property
    def n_inputs(self) -> int:
        return {"q_qd": 4, "q_qd_tau": 6, "q_qd_sign": 6, "q_qd_sign_acc": 8}[self.inputs]

    def _validate(self, file, key):
        if self.phase_baseline and self.baseline_from_s >= self.arm_after_s:
            raise ConfigError(file, f"{key}.baseline_from_s", "must be earlier than arm_after_s")
        for name in ("input_offset", "input_scale"):
            if len(getattr(self, name)) != self.n_inputs:
                raise ConfigError(file, f"{key}.{name}",
                                  f"needs {self.n_inputs} values for inputs {self.inputs!r}")


@dataclass(frozen=True)
class MomentumObserverConfig:
    """The generalized momentum observer (rtcore.control.momentum_observer), a second residual."""

    enabled: bool = spec(False, doc="compute the observer's residual every cycle")
    order: int = spec(2, min=1, max=2, doc="1: K/(s+K); 2: K^2/(s+K)^2 of the external torque")
    gain_1_s: float = spec(30.0, gt=0.0, doc="observer gain K, 1/s")
    ambiguous_speed_rad_s: float = spec(0.015, min=0.0, doc="a reference slower than this leaves the Coulomb "
                                        "sign unknown (the arm's velocity is within ~0.015 rad/s of it)")
    phase_baseline: bool = spec(True, doc="on a repeating path, judge r less its healthy mean at each row")
    baseline_s: float = spec(1.5, gt=0.0, doc="the per-row mean is averaged this long from arm_after_s")
    baseline_bound_fraction: float = spec(0.5, min=0.0, max=1.0, doc="share of the Coulomb bound the "
                                          "baselined statistic subtracts (docs/estimator.md: how it was chosen)")
    ambiguous_samples: int = spec(2, min=0, doc="... and so do this many samples after the reference reverses")
    confident_speed_rad_s: float = spec(0.04, gt=0.0, doc="an estimate this fast against the reference's "
                                        "sign gives the sign (the velocity estimate's error stays below it)")
    arm_after_s: float = spec(0.5, min=0.0, doc="judged from here (the observer's start-up transient)")
    threshold_nm: tuple[float, float] = spec((2.0, 2.0), gt=0.0, doc="delta per joint, if the threshold file has none")
    baseline_threshold_nm: tuple[float, float] = spec((1.0, 1.0), gt=0.0, doc="delta of the baselined statistic, "
                                                      "if the threshold file has none")


@dataclass(frozen=True)
class IdentificationConfig:
    """Commissioning: the healthy robot's base parameters from a trial (rtcore.control.identification)."""

    enabled: bool = spec(False, doc="the controller uses the commissioned model instead of the nominal one")
    model_file: str = spec("identified.yaml", doc="written by `rtcore commission`, relative to the config "
                           "(rtcore run reads it; simulated scenarios commission their own robot)")
    excitation_period_s: float = spec(4.0, gt=0.0, doc="period of the multi-sine excitation")
    excitation_periods: int = spec(2, min=1, doc="periods run")
    excitation_amplitude_rad: tuple[tuple[float, float, float], tuple[float, float, float]] = spec(
        ((0.3, -0.1, 0.05), (0.3, 0.12, -0.04)),
        doc="per joint, the amplitudes of (1 - cos l w t) for l = (1, 2, 4) on joint 2, (1, 3, 5) on joint 3")
    window_s: float = spec(0.08, gt=0.0, doc="zero-phase Savitzky-Golay window of the fit's samples")
    min_speed_rad_s: float = spec(0.1, min=0.0, doc="slower samples leave that joint's equation (Coulomb)")
    prior_rel_std: float = spec(0.1, gt=0.0, doc="the nominal model as prior: relative std of each parameter")


@dataclass(frozen=True)
class PlannerConfig:
    """The ``planner:`` section of config/rtcore.yaml."""

    grid_intervals: int = spec(400, min=10, max=20000, doc="uniform s-grid intervals of a toppra solve")
    grid_refine_levels: int = spec(
        8, min=0, max=30, doc="extra grid points halving towards the path's ends and rest points")
    viscous_tolerance_nm: float = spec(1e-3, gt=0.0, doc="stop the viscous iteration below this, N m")
    max_viscous_iterations: int = spec(30, min=1, doc="toppra solves of the viscous iteration")
    max_dense_iterations: int = spec(8, min=1, doc="re-solves after a control-cycle limit check fails")
    trial_timing: Literal["optimal", "nominal"] = spec(
        "optimal", doc="Step 1 trial: time-optimal with no reserve, or the path's nominal period_s")
    trial_traversals: int = spec(3, min=1, doc="traversals of the path in the trial run")
    tolerance_fraction: float = spec(
        0.5, gt=0.0, max=1.0, doc="Eq. 18 uses this fraction of control.tolerance_rad (safety factor)")
    accommodation_reserve_nm: tuple[float, float] = spec(
        (0.0, 0.0), min=0.0, doc="torque held back beyond Eq. 19's margins, for fault accommodation (Eq. 27)")
    margin_rounds: int = spec(
        3, min=0, doc="runs of the Step 4 plan that may widen the margins to what was commanded")
    verify_duration_s: float | None = spec(
        None, gt=0.0, doc="Step 4 verification run length, s (None: the scenario's duration_s)")
    disturbance_filter: DisturbanceFilterTuning = spec(  # noqa: RUF009  (frozen: shared default is safe)
        DisturbanceFilterTuning(), doc="Kalman low-pass of the identified q_d'' (Step 1)")


# -- outcomes ------------------------------------------------------------------------------------


class Hypothesis(enum.Enum):
    DYNAMICS = "dynamics"          # a change of the robot's dynamics: reconfigure (Eq. 27)
    SATURATION = "saturation"      # actuator saturation: repeat the planning steps (Cahill)


class Priority(enum.Enum):
    AUTO = "auto"                  # the fuzzy fault tree decides
    DYNAMICS = "dynamics"
    SATURATION = "saturation"


class Signal(enum.Enum):
    TRACKING_ERROR = "tracking_error"
    SATURATION = "saturation"
    RESIDUAL = "residual"
    MOMENTUM_RESIDUAL = "momentum_residual"     # the momentum observer's excess over its delta


@dataclass(frozen=True)
class EvidenceSpec:
    signal: Signal
    full_at: float = spec(3.0, gt=1.0, doc="evidence ratio at which the event is certain")


@dataclass(frozen=True)
class FallbackConfig:
    """What the supervisor does once both hypotheses' remedies have failed: slow the work
    cycle down, factor by factor, and stop in a controlled way if nothing holds."""

    slowdown_factors: tuple[float, ...] = spec(
        (0.8, 0.6, 0.4, 0.25), gt=0.0, max=1.0,
        doc="work-cycle speed relative to the plan in force, tried in turn (empty: no time scaling)")
    ramp_s: float = spec(0.2, gt=0.0, doc="the time scale moves to a new factor over this long")
    stop_within_s: float | None = spec(
        3.0, gt=0.0, doc="controlled stop if the error is not back inside this long after the "
                         "second remedy failed (null: never)")

    def _validate(self, file, key):
        f = self.slowdown_factors
        if any(b >= a for a, b in itertools.pairwise(f)):
            raise ConfigError(file, f"{key}.slowdown_factors", "must decrease (each factor slower than the last)")


@dataclass(frozen=True)
class SupervisorConfig:
    hypotheses: dict[str, Hypothesis] = field(
        default_factory=lambda: {"X3": Hypothesis.DYNAMICS, "X2": Hypothesis.SATURATION},
        metadata={"doc": "fault-tree event -> the hypothesis it stands for"})
    evidence: dict[str, EvidenceSpec] = field(
        default_factory=lambda: {"X1": EvidenceSpec(Signal.TRACKING_ERROR, 2.0),
                                 "X2": EvidenceSpec(Signal.SATURATION, 3.0),
                                 "X3": EvidenceSpec(Signal.RESIDUAL, 3.0)},
        metadata={"doc": "fault-tree event -> the evidence that raises it"})
    enabled: bool = spec(True, doc="off: every alarm is answered by reconfiguration (Sec. VI)")
    priority: Priority = spec(Priority.AUTO, doc="auto: fuzzy fault tree; or a forced order")
    window_s: float = spec(0.5, gt=0.0, doc="a remedy is judged this long after it was applied")
    settle_s: float = spec(0.3, min=0.0, doc="worked = error inside tolerance for this long by then")
    evidence_window_s: float = spec(0.05, gt=0.0, doc="evidence gathered over this span")
    tracking_trigger: float = spec(1.0, gt=0.0, doc="X1 true when |e|/e_tol reaches this")
    saturation_torque_nm: float = spec(0.5, gt=0.0, doc="|tau_sent - tau_actual| above this: saturated")
    saturation_trigger: float = spec(0.2, gt=0.0, max=1.0, doc="X2 true when this fraction of recent cycles saturated")
    available_torque_margin: float = spec(0.95, gt=0.0, max=1.0, doc="replan with this share of the torque seen delivered")
    replan_latency_s: float = spec(0.05, min=0.0, doc="the new trajectory is swapped in no sooner (lockstep: exactly then)")
    early_settle_s: float = spec(
        0.25, min=0.0, doc="a remedy has evidently worked once the error is inside for this long and not rising")
    early_fail_s: float = spec(
        0.15, min=0.0, doc="a remedy has evidently failed once the error is outside for this long and not falling")
    trend_s: float = spec(0.1, gt=0.0, doc="rising or falling: the error's peak over the last trend_s against the one before")
    relapse_s: float = spec(
        0.005, gt=0.0, doc="accommodated, then outside the tolerance this long: the other remedy or the fallback")
    fallback: FallbackConfig = FallbackConfig()

    def _validate(self, file, key):
        for name in ("settle_s", "early_settle_s", "early_fail_s"):
            if getattr(self, name) > self.window_s:
                raise ConfigError(file, f"{key}.{name}", "must not exceed window_s")
        if set(self.hypotheses.values()) != set(Hypothesis):
            raise ConfigError(file, f"{key}.hypotheses", "must name events for both 'dynamics' and 'saturation'")


@dataclasses.dataclass(frozen=True)
class RtcoreConfig:
    control: ControlConfig
    timing: TimingConfig
    estimator: EstimatorConfig = EstimatorConfig()
    bus: BusConfig = BusConfig()
    supervisor: SupervisorConfig = dataclasses.field(default_factory=SupervisorConfig)
    fault_tree: Any = None            # the fuzzy fault tree of Sec. V (rtcore fault-tree format)
    planner: PlannerConfig = PlannerConfig()
    momentum_observer: MomentumObserverConfig = MomentumObserverConfig()
    identification: IdentificationConfig = IdentificationConfig()
    source: str = ""

    def _validate(self, file, key):
        if self.fault_tree is not None:
            FaultTree.from_mapping(self.fault_tree, file=file, key="fault_tree")
        elif self.supervisor.enabled:
            raise ConfigError(file, "fault_tree", "the supervisor needs a fault tree (or supervisor.enabled: false)")
        for name in ("read", "estimate", "detect", "supervise", "control", "write", "record"):
            where = f"{key}.timing.tasks.{name}" if key else f"timing.tasks.{name}"
            if name not in self.timing.tasks:
                raise ConfigError(file, where, "missing budget for this task")
            tb = self.timing.tasks[name]
            # A sample's span and the filters' state follow every read; a cycle without one
            # of these would leave the torque, or the span, out of step.
            if name in ("read", "estimate", "detect", "control", "write") and (tb.every != 1 or tb.optional):
                raise ConfigError(file, where, "must run every cycle (every: 1, optional: false); "
                                  "only supervise and record may be thinned or skipped")

    def resolve(self, relative: str) -> Path:
        """A path named in this config, relative to the config file's folder."""
        base = Path(self.source).parent if self.source else CONFIG_DIR
        return (base / relative).resolve()


DEFAULT_CONFIG = CONFIG_DIR / "rtcore.yaml"


def load_config(path: str | Path | None = None, *, require_thresholds: bool = True) -> RtcoreConfig:
    """Load and validate the controller config (None: the shipped config/rtcore.yaml).

    ``require_thresholds=False`` (rtcore calibrate, which writes that file) tolerates a
    missing ``estimator.threshold_file`` and keeps the inline ``threshold_rad_s``."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    data = load_yaml(path)
    if "source" in data:
        raise ConfigError(path, "source", "reserved key")
    cfg = parse(RtcoreConfig, data, file=path)
    cfg = dataclasses.replace(cfg, source=str(path.resolve()))
    if cfg.estimator.threshold_file and (require_thresholds or cfg.resolve(cfg.estimator.threshold_file).exists()):
        tpath = cfg.resolve(cfg.estimator.threshold_file)
        tdata = load_yaml(tpath)
        if "threshold_rad_s" not in tdata:
            raise ConfigError(tpath, "threshold_rad_s", "missing required key")
        thr = _convert(tuple[float, float], tdata["threshold_rad_s"], {"gt": 0.0}, tpath, "threshold_rad_s")
        cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, threshold_rad_s=thr))
        if "plain_threshold_rad_s" in tdata:
            plain = _convert(tuple[float, float], tdata["plain_threshold_rad_s"], {"gt": 0.0}, tpath,
                             "plain_threshold_rad_s")
            cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, plain_threshold_rad_s=plain))
        for key, name in (("momentum_threshold_nm", "threshold_nm"),
                          ("momentum_baseline_threshold_nm", "baseline_threshold_nm")):
            if key in tdata:
                mthr = _convert(tuple[float, float], tdata[key], {"gt": 0.0}, tpath, key)
                cfg = dataclasses.replace(cfg, momentum_observer=dataclasses.replace(cfg.momentum_observer,
                                                                                     **{name: mthr}))
    return cfg
