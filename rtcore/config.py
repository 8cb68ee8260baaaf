"""The controller's configuration tree (config/rtcore.yaml), loaded and validated once.

The machinery (``parse``, ``spec``, ``ConfigError``, ``load_yaml``) lives in
``rtcore.schema``; it is re-exported here so callers have one import.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

# -- the controller's configuration tree (config/rtcore.yaml) ----------------------------------
from rtcore.estimator import EstimatorConfig
from rtcore.filters import KalmanTuning
from rtcore.planner import PlannerConfig
from rtcore.schema import (  # noqa: F401  (re-exported)
    CONFIG_DIR,
    ConfigError,
    _convert,
    load_yaml,
    parse,
    spec,
    to_plain,
)
from rtcore.supervisor import SupervisorConfig, build_tree


@dataclasses.dataclass(frozen=True)
class TaskBudget:
    budget_us: float = spec(gt=0.0, doc="time budget of the task per run, us")
    every: int = spec(1, min=1, doc="run every N cycles")
    optional: bool = spec(False, doc="may be skipped in an overrunning cycle")


@dataclasses.dataclass(frozen=True)
class RealtimeConfig:
    """Process set-up for a wall-clock run (rtcore.realtime); each is applied only if asked for."""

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


@dataclasses.dataclass(frozen=True)
class BusConfig:
    """The CAN bus of the controller daemon (drivers/can/backend.py, rtcore run)."""

    node_ids: tuple[int, int] = spec((2, 3), min=1, max=127, doc="CANopen node ids of the joint 2, 3 drives")
    interface: str | None = spec(None, doc="python-can interface (None: CAN_INTERFACE / can.conf, else socketcan)")
    channel: str | None = spec(None, doc="python-can channel (None: CAN_CHANNEL / can.conf, else vcan0)")
    bitrate: int | None = spec(None, min=1, doc="bit/s (None: python-can's configuration)")
    stale_tpdo_cycles: int = spec(2, min=0, doc="a drive's TPDO may be missing this many cycles in a row")
    tpdo_wait_fraction: float = spec(0.5, gt=0.0, max=0.95, doc="of the period: how long read() waits for TPDOs")
    heartbeat_timeout_s: float = spec(0.5, gt=0.0, doc="a drive heard no longer than this ago is lost")
    startup_timeout_s: float = spec(10.0, gt=0.0, doc="start-up waits this long for every drive's heartbeat")
    enable_timeout_s: float = spec(2.0, gt=0.0, doc="the CiA 402 enable sequence must end within this")
    disable_timeout_s: float = spec(1.0, gt=0.0, doc="stop: read the drives' states back this long at most")
    stop_hold_cycles: int = spec(200, min=0, doc="rtcore run on SIGINT/SIGTERM: hold this many cycles, then disable")
    max_speed_rad_s: float = spec(10.0, gt=0.0, doc="a TPDO implying a faster joint is malformed")

    def _validate(self, file, key):
        if self.node_ids[0] == self.node_ids[1]:
            raise ConfigError(file, f"{key}.node_ids" if key else "bus.node_ids", "the two node ids must differ")


@dataclasses.dataclass(frozen=True)
class RtcoreConfig:
    control: ControlConfig
    timing: TimingConfig
    estimator: EstimatorConfig = EstimatorConfig()
    bus: BusConfig = BusConfig()
    supervisor: SupervisorConfig = dataclasses.field(default_factory=SupervisorConfig)
    fault_tree: Any = None            # the fuzzy fault tree of Sec. V (rtcore fault-tree format)
    planner: PlannerConfig = PlannerConfig()
    source: str = ""

    def _validate(self, file, key):
        if self.fault_tree is not None:
            build_tree(self.fault_tree, file=file)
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
    return cfg
