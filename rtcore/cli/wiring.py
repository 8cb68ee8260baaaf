"""Wiring: scenarios, plant and backends assembled around the controller.

This module and ``rtcore.cli`` are the only parts of rtcore that import
``drivers`` and ``sim_plant`` (the design's dependency rule: the controller
itself knows neither).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from rtcore import compiled
from rtcore.compiled import LoadReport
from rtcore.config import CONFIG_DIR, ConfigError, RtcoreConfig, load_yaml, spec
from rtcore.control.loop import ControlLoop
from rtcore.drivers.base import create_backend
from rtcore.planning.trajectory import PathSpec, Trajectory
from rtcore.records import WALL_CLOCK_STEP_ROWS, BoundedTrace, RecordLayout
from rtcore.runtime.clock import Clock, SimClock
from rtcore.runtime.executive import Executive, RunResult
from rtcore.schema import load_named
from rtcore.sim_plant.faults import FaultSpec
from rtcore.sim_plant.model import PumaArm
from rtcore.sim_plant.plant import Plant, PlantSpec
from rtcore.sim_plant.sensors import SensorSpec

SCENARIO_DIR = CONFIG_DIR / "scenarios"


@dataclass(frozen=True)
class Scenario:
    """A task and a world: the path, how the real robot differs from the model, faults."""

    name: str
    duration_s: float = spec(gt=0.0)
    description: str = ""
    seed: int = spec(0, min=0)
    path: PathSpec = PathSpec()
    plant: PlantSpec = PlantSpec()
    sensors: SensorSpec = SensorSpec()
    faults: tuple[FaultSpec, ...] = ()
    reference: str = spec("nominal", doc="'nominal': the path at its period_s; 'planned': Cahill Step 4")
    source: str = ""

    @property
    def first_fault_s(self) -> float | None:
        """When the first of the faults begins, s (None: a healthy robot)."""
        return min((f.time_s for f in self.faults), default=None)

    def _validate(self, file, key):
        if self.reference not in ("nominal", "planned"):
            raise ConfigError(file, f"{key}.reference" if key else "reference",
                              f"{self.reference!r} is not one of 'nominal', 'planned'")


def run_end_s(scenario: Scenario, duration_s: float | None = None, option: str = "--duration") -> float:
    """The end of a run of ``scenario``, s: ``duration_s`` when the command line's ``option``
    gives it, else the scenario's ``duration_s``. A fault at or after the end would never act
    and the run would report a healthy robot: refused (ConfigError naming the scenario file,
    the fault's ``time_s`` and what set the end). Each command that simulates the scenario's
    faults calls this once with the duration it runs for, before any planning."""
    end = scenario.duration_s if duration_s is None else duration_s
    by = f"{option} {end:g} s" if duration_s is not None else f"the scenario's duration_s, {end:g} s"
    for i, f in enumerate(scenario.faults):
        if f.time_s >= end:
            raise ConfigError(scenario.source or None, f"faults[{i}].time_s",
                              f"{f.time_s:g} s is at or after the end of the run ({by}): the fault would never act")
    return end


def load_scenario(name_or_file: str | None) -> Scenario:
    """A shipped scenario by name (config/scenarios/NAME.yaml) or a YAML file path."""
    return load_named(Scenario, name_or_file or "nominal", SCENARIO_DIR, "scenario")


def nominal_model(cfg: RtcoreConfig) -> PumaArm:
    return PumaArm.from_yaml(cfg.resolve(cfg.control.robot))


_COMMISSIONED: dict = {}


def commission(cfg: RtcoreConfig, scenario: Scenario, *, use_cache: bool = True):
    """Commissioning (issue 25): the scenario's healthy robot runs the excitation trial
    (``identification.excitation_*``) under computed torque on the nominal model, with no
    estimator, observer or supervisor; its encoder angles and applied torques give the
    robot's base parameters (``rtcore.control.identification.identify``, the nominal model
    as prior). Returns (the identified PumaArm, the Identification, the trial's duration s).
    Memoised per process on the robot (plant, sensors, seed, start) and the config."""
    from rtcore.control.identification import excitation_trajectory, identify, trial_samples
    from rtcore.sim_plant.model import BASE_PARAMETERS  # noqa: F401  (the order of pi)

    ic = cfg.identification
    key = (repr(scenario.plant), repr(scenario.sensors), scenario.seed, scenario.path.start_rad,
           repr(ic), repr(cfg.control), cfg.timing.rate_hz)
    if use_cache and key in _COMMISSIONED:
        return _COMMISSIONED[key]
    nominal = nominal_model(cfg)
    plain = dataclasses.replace(
        cfg, estimator=dataclasses.replace(cfg.estimator, enabled=False),
        momentum_observer=dataclasses.replace(cfg.momentum_observer, enabled=False),
        supervisor=dataclasses.replace(cfg.supervisor, enabled=False))
    healthy = dataclasses.replace(scenario, faults=(), reference="nominal")
    traj = excitation_trajectory(scenario.path.start_rad, cfg.timing.rate_hz, ic.excitation_period_s,
                                 ic.excitation_periods, ic.excitation_amplitude_rad)
    duration_s = traj.samples / cfg.timing.rate_hz
    run = run_sim(plain, healthy, trajectory=traj, duration_s=duration_s, model=nominal, accommodation=False)
    layout, rows = run.loop.layout, run.rows
    samples = trial_samples(layout.pair(rows, "q", "meas_rad"), layout.pair(rows, "tau", "actual_nm"),
                            1.0 / cfg.timing.rate_hz, window_s=ic.window_s, min_speed_rad_s=ic.min_speed_rad_s)
    fit = identify(samples, nominal.base_parameters(), prior_rel_std=ic.prior_rel_std)
    out = (PumaArm.from_base_parameters(nominal.params, fit.pi), fit, duration_s)
    if use_cache:
        _COMMISSIONED[key] = out
    return out


def controller_model(cfg: RtcoreConfig, scenario: Scenario) -> PumaArm:
    """The model the controller (and so the estimator and observer) believes in for a simulated
    scenario: the commissioned robot's when ``identification.enabled``, else the nominal one."""
    if cfg.identification.enabled:
        return commission(cfg, scenario)[0]
    return nominal_model(cfg)


def load_identified_model(cfg: RtcoreConfig) -> PumaArm:
    """The model ``rtcore commission --out`` saved (``identification.model_file``)."""
    from rtcore.sim_plant.model import BASE_PARAMETERS

    path = cfg.resolve(cfg.identification.model_file)
    if not path.exists():
        raise ConfigError(path, "", "no commissioned model: run `rtcore commission --out` first "
                          "(or identification.enabled: false)")
    data = load_yaml(path).get("base_parameters")
    if not isinstance(data, dict) or set(data) != set(BASE_PARAMETERS):
        raise ConfigError(path, "base_parameters", f"expected the keys {', '.join(BASE_PARAMETERS)}")
    return PumaArm.from_base_parameters(nominal_model(cfg).params, [float(data[n]) for n in BASE_PARAMETERS])


def rad_per_count(cfg: RtcoreConfig, model: PumaArm) -> tuple[float, float]:
    cpr = cfg.control.encoder_counts_per_motor_rev
    return tuple(2.0 * math.pi / (cpr * abs(lk.gear_ratio)) for lk in model.params.links)


def build_plant(cfg: RtcoreConfig, scenario: Scenario, model: PumaArm, q0=None) -> Plant:
    return Plant(model.params, scenario.plant, scenario.sensors, scenario.faults,
                 1.0 / cfg.timing.rate_hz, q0 if q0 is not None else scenario.path.start_rad,
                 counts_per_motor_rev=cfg.control.encoder_counts_per_motor_rev, seed=scenario.seed)


# The largest path table a scenario may ask for (48 B a sample: 96 MB): 2000 s at 1 kHz.
MAX_TRAJECTORY_SAMPLES = 2_000_000


def nominal_trajectory(cfg: RtcoreConfig, scenario: Scenario) -> Trajectory:
    """The scenario's path at its nominal timing (``path.period_s``, then ``dwell_s`` at rest),
    sampled at the control rate; a ConfigError naming the key when that is under 2 control
    periods or over ``MAX_TRAJECTORY_SAMPLES`` samples."""
    p, rate = scenario.path, cfg.timing.rate_hz
    for key, seconds, least in (("path.period_s", p.period_s, 2), ("path.dwell_s", p.dwell_s, 0)):
        n = seconds * rate
        if not least <= n <= MAX_TRAJECTORY_SAMPLES:
            raise ConfigError(scenario.source or scenario.name, key,
                              f"{seconds:g} s is {n:.4g} control periods at {rate:g} Hz; a path takes "
                              f"{least} to {MAX_TRAJECTORY_SAMPLES}")
    return Trajectory.nominal(p.build(), rate, p.period_s, repeat=p.repeat, dwell_s=p.dwell_s)


def planned_trajectory(cfg: RtcoreConfig, scenario: Scenario, *, use_cache: bool = True):
    """(trajectory, kp, kv) the scenario runs on: its nominal timing with the configured gains,
    or the planner's Step 4 trajectory with the Step 2 gains (``reference: planned``;
    ``use_cache``: ``plan_scenario``'s memo)."""
    if scenario.reference == "nominal":
        return nominal_trajectory(cfg, scenario), None, None
    plan = plan_scenario(cfg, scenario, use_cache=use_cache)
    return plan.trajectory, plan.kp, plan.kv


def plan_scenario(cfg: RtcoreConfig, scenario: Scenario, *, verify: bool = False, use_cache: bool = True,
                  progress=None):
    """Cahill's Steps 1-4 (rtcore.planning) for ``scenario``, wired to this world: the nominal
    model, the scenario's plant as the robot that runs the trial (and, with ``verify``, the
    Step 4 verification), its true model to measure the Kalman low-pass against. The plan is
    made for the healthy robot: the scenario's faults are left out of every planning run, as
    are the fault estimator's accommodation and the supervisor (Eq. 5 alone, as Sec. III
    assumes). Memoised per process; returns a ``PlanResult`` (``.trajectory``, ``.kp``, ``.kv``)."""
    from rtcore.planning.tolerance import plan_for_scenario

    healthy = dataclasses.replace(scenario, faults=(), reference="nominal")
    plain = dataclasses.replace(cfg, supervisor=dataclasses.replace(cfg.supervisor, enabled=False))
    model = controller_model(cfg, healthy)

    def run_trial(trajectory, kp, kv, duration_s):
        return run_sim(plain, healthy, trajectory=trajectory, kp=kp, kv=kv, duration_s=duration_s,
                       accommodation=False)

    return plan_for_scenario(cfg, healthy, model=model, run_trial=run_trial,
                             rad_per_count=rad_per_count(cfg, model),
                             true_model=build_plant(cfg, healthy, model).arm, verify=verify,
                             use_cache=use_cache, progress=progress)


def replan_function(cfg: RtcoreConfig, scenario: Scenario, model: PumaArm):
    """The supervisor's SATURATION remedy, Cahill's planning steps repeated with the torque
    the drives really deliver from where the robot is on the path now, and its fallback's
    time scaling (a request with ``slowdown``: ``rtcore.planning.trajectory.time_scaled``).

    The robot's path parameter is found by projecting its angles onto the path near the
    reference's s; the rest of this traversal is re-timed from there (at the robot's own
    path velocity, or the fastest the new limits can still bring to rest), then the whole
    path repeats as the work cycle under the new limits. What the fault estimator has
    learned since its alarm is planned for as a torque beyond the model along the path
    (``learned_torque``). The plan in force's reserves are kept, once, on the torque
    delivered: Eq. 19's compensation margin and the accommodation reserve of Eq. 27
    (``planner.accommodation_reserve_nm``); where the torque left cannot hold the arm still
    with them, they are halved until it can (the feedback torque a creep needs is small),
    down to none, and only then is the path refused: slower is always possible while the
    static torques fit.
    """
    from rtcore.planning.topp import PlanFailure, PlanningError, TorqueLimits, plan_time_optimal
    from rtcore.planning.trajectory import time_scaled

    path = scenario.path.build()
    rate = cfg.timing.rate_hz
    grid = np.linspace(0.0, 1.0, 4001)
    f_grid = path.eval(grid)
    fd_grid = path.d(grid)
    tol = np.asarray(cfg.control.tolerance_rad)
    ramp_s = cfg.supervisor.fallback.ramp_s

    def plan(req) -> Trajectory:
        if req.slowdown is not None:
            return time_scaled(req.trajectory, req.row_k, req.slowdown, ramp_s)
        s_ref = req.s_ref if req.s_ref is not None else 0.0
        qd = np.asarray(req.qd_rad_s)
        # Near the reference, and moving the way the path goes there (a turning point is
        # at equal angles on both sides).
        window = (grid >= s_ref - 0.25) & (grid <= s_ref + 0.02)
        if float(qd @ qd) > 1e-4:
            window &= (fd_grid @ qd) >= 0.0
        d = np.abs((f_grid[window] - np.asarray(req.q_rad)) / tol).max(axis=1)
        s0 = float(grid[window][int(np.argmin(d))])
        s0 = min(s0, 1.0 - 1e-3)
        fd = path.d(s0)[0]
        sd0 = max(float(fd @ np.asarray(req.qd_rad_s) / (fd @ fd)), 0.0) if fd @ fd > 1e-12 else 0.0
        hi = req.torque_limit_nm
        extra = learned_torque(cfg, path, model, req)
        margin = req.metadata.get("tau_cm_margin_nm", {"low": [0.0, 0.0], "high": [0.0, 0.0]})
        acc = np.asarray(cfg.planner.accommodation_reserve_nm)
        low, high = np.asarray(margin["low"]) - acc, np.asarray(margin["high"]) + acc
        meta = dict(req.metadata, replanned_from_s=s0, replanned_torque_limit_nm=list(hi),
                    replanned_with_learned_torque=extra is not None)
        reserved = bool(np.any(low != 0.0) or np.any(high != 0.0))
        for share in (1.0, 0.5, 0.25, 0.0) if reserved else (0.0,):
            limits = TorqueLimits.symmetric(hi)
            if share > 0.0:
                limits = limits.reserve(share * low, share * high)
            try:
                cycle = plan_time_optimal(path, model, limits, rate, repeat=True, extra_torque=extra,
                                          metadata=dict(meta, replan_margin_share=share))
                break
            except PlanningError as exc:
                if share == 0.0 or exc.reason not in (PlanFailure.STATIC_TORQUE, PlanFailure.INVALID_LIMITS):
                    raise
        for _ in range(8):
            try:
                prefix = plan_time_optimal(path, model, limits, rate, s_start=s0, sd_start=sd0,
                                           extra_torque=extra)
                break
            except PlanningError as exc:
                if exc.reason is not PlanFailure.START_VELOCITY:
                    raise
                sd0 *= 0.7           # faster than the new limits can stop on the path: slow the start
        else:
            prefix = plan_time_optimal(path, model, limits, rate, s_start=s0, sd_start=0.0, extra_torque=extra)
        return Trajectory.then_repeat(prefix, cycle)

    return plan


def learned_torque(cfg: RtcoreConfig, path, model: PumaArm, req):
    """What the fault estimator has learned since its alarm, as the torque the robot needs
    beyond the model along ``path``: -M(q) beta_hat(q, q') (Eq. 27's correction, Eq. 26's
    eta) at each path point, with q' the velocity of the trajectory in force there (the
    network has learned the fault at that speed), where it asks for more torque than the
    model's on that trajectory (never less: a drive's limit is not traded for a learned
    guess). A function s (G,) -> (G, 2), or None without learned weights or a path
    parameter in the trajectory."""
    from rtcore.control.estimator import NNFaultEstimator

    traj = req.trajectory
    ec = cfg.estimator
    if req.learned_theta is None or traj is None or traj.s is None or ec.inputs == "q_qd_tau":
        return None
    est = NNFaultEstimator(cfg.estimator, 1.0 / cfg.timing.rate_hz)
    est.theta[:] = req.learned_theta
    first = traj.loop_start if traj.repeat else 0
    s_rows = traj.s[first:]
    order = np.argsort(s_rows, kind="stable")
    s_sorted = s_rows[order]
    ref_sorted = np.hstack([traj.q, traj.qd, traj.qdd])[first:][order]

    def extra(s):
        s = np.asarray(s, float)
        q = path.eval(s)
        ref = np.column_stack([np.interp(s, s_sorted, ref_sorted[:, j]) for j in range(6)])
        out = np.empty((len(s), 2))
        for i in range(len(s)):
            b2, b3 = est.output_at_state(q[i], ref[i, 2:4], ref[i])
            m11, m12, m22 = model.mass_matrix_f(float(q[i, 0]), float(q[i, 1]))
            out[i] = (-(m11 * b2 + m12 * b3), -(m12 * b2 + m22 * b3))
        # Trusted only where it asks for more torque than the model does on the trajectory in
        # force: a learned correction that would ask for less (a network that has learned a
        # drive's clamp as a dynamics change) must not let a plan past the drive's limit.
        tau = np.array([model.inverse_dynamics(r[0:2], r[2:4], r[4:6]) for r in ref])
        return np.where(out * tau > 0.0, out, 0.0)

    return extra


def build_supervision(cfg: RtcoreConfig, scenario: Scenario, model: PumaArm, clock, priority=None):
    """The fuzzy supervisor and its replanner for a run (None, None when disabled)."""
    if not cfg.supervisor.enabled:
        return None, None
    from rtcore.config import Priority
    from rtcore.control.supervisor import Supervisor, build_tree
    from rtcore.planning.replan import ProcessReplanner, ThreadedReplanner

    period = 1.0 / cfg.timing.rate_hz
    sup = Supervisor(cfg.supervisor, build_tree(cfg.fault_tree, file=cfg.source), period,
                     cfg.control.torque_limit_nm, priority=Priority(priority) if priority else None)
    plan = replan_function(cfg, scenario, model)
    latency = round(cfg.supervisor.replan_latency_s / period)
    if clock.is_lockstep:
        replanner = ThreadedReplanner(plan, lockstep=True, latency_cycles=latency, period_s=period)
    else:
        replanner = ProcessReplanner(plan, latency_cycles=latency, period_s=period)
    return sup, replanner


@dataclass
class Controller:
    """One controller assembled around a HAL (``build_controller``): the loop with its filters,
    estimator, supervisor and replanner, its executive on the run's clock, and the recorder
    when the run is logged. ``run`` starts the replanner's worker, runs the executive with
    the HAL started, and closes the worker and the log."""

    loop: ControlLoop
    executive: Executive
    replanner: object | None = None
    recorder: object | None = None
    started: bool = False
    # What loading the compiled kernels cost at start-up (rtcore.compiled.load).
    kernels: LoadReport | None = None

    def start(self) -> None:
        """Start the replanner's worker. Under the wall clock it is a forked process: start it
        before the real-time set-up, so that it inherits neither SCHED_FIFO nor the control
        CPU (the daemon does). ``run`` starts it if this was not called."""
        if not self.started and self.replanner is not None:
            self.replanner.start()
        self.started = True

    def close(self, result: RunResult | None = None) -> None:
        """Stop the replanner's worker and close the log with the run's outcome (None: it
        never ran)."""
        if self.replanner is not None and self.started:
            self.replanner.close()
        if self.recorder is not None:
            self.recorder.close_run(self.loop, result)
            self.recorder = None

    def run(self, max_cycles: int | None = None, around_run=contextlib.nullcontext,
            start_hal: bool = True) -> RunResult:
        """The run, then ``close``; ``start_hal=False`` when the caller started the HAL itself
        (the daemon's start-up is its own phase, with its own errors)."""
        result = None
        self.start()
        try:
            with (self.loop.hal if start_hal else contextlib.nullcontext()), around_run():
                if self.recorder is not None:
                    # The log's time base: loop time 0 in Unix ns, taken just before the first release.
                    from rtcore.log.writer import run_epoch_ns

                    self.recorder.mark_start(run_epoch_ns(self.executive.clock.is_lockstep))
                result = self.executive.run(max_cycles=max_cycles)
        finally:
            self.close(result)
        return result


def build_controller(cfg: RtcoreConfig, scenario: Scenario, hal, clock: Clock, *,
                     trajectory: Trajectory, model: PumaArm | None = None, kp=None, kv=None,
                     accommodation: bool = True, priority: str | None = None, sink=None,
                     log_path=None, backend: str = "", log_extra: dict | None = None,
                     on_warning=None, live: tuple[str, int] | None = None,
                     trace: BoundedTrace | None = None) -> Controller:
    """The whole controller for a run, the one way every entry point builds it (``rtcore sim``,
    ``replay``, ``run``, ``bench``): they differ only in ``hal``, ``clock`` and ``sink``.

    ``scenario`` gives the supervisor's replanning its path; ``priority`` overrides the
    supervisor's hypothesis order. ``log_path``: record every cycle, and a CAN backend's frames,
    to this MCAP file (lossless under a lockstep clock); ``log_extra`` goes into its run
    metadata. ``live``: (host, port) to serve the same channels on over the Foxglove WebSocket
    protocol from the recorder's writer process (with or without ``log_path``).
    ``on_warning``: the executive's overrun warnings (the daemon logs them).
    ``trace``: a ``BoundedTrace`` the sink puts rows into (``sink`` itself if it is one),
    folded in the executive's slack, a few rows at a time under a wall clock."""
    # Every kernel compiled or loaded from the cache now, before any drive is enabled: the
    # loop never compiles (rtcore.compiled).
    kernels = compiled.load()
    if model is None:
        model = load_identified_model(cfg) if cfg.identification.enabled else nominal_model(cfg)
    supervisor, replanner = build_supervision(cfg, scenario, model, clock, priority)
    loop = ControlLoop(cfg, model, hal, trajectory, rad_per_count(cfg, model), kp=kp, kv=kv,
                       accommodation=accommodation, supervisor=supervisor, replanner=replanner)
    loop.sink = sink
    executive = loop.make_executive(clock, on_warning=on_warning)
    if trace is None and isinstance(sink, BoundedTrace):
        trace = sink
    if trace is not None:
        if not clock.is_lockstep:
            trace.step_rows = min(trace.step_rows, WALL_CLOCK_STEP_ROWS)
        executive.slack = trace.fold_step
    recorder = None
    if log_path is not None or live is not None:
        from rtcore.log.recorder import start_run_log

        # The controller's model (nominal or commissioned): what a replay must believe in too.
        extra = {"controller_model_base_parameters": list(model.base_parameters()), **(log_extra or {})}
        recorder = start_run_log(log_path, cfg, scenario, loop, backend=backend, extra=extra, live=live)
        if hasattr(hal, "frame_sink"):  # the CAN backend: its raw frames on /rtcore/can
            hal.frame_sink = recorder
    return Controller(loop, executive, replanner, recorder, kernels=kernels)


@dataclass
class SimRun:
    """What a lockstep run leaves: the trace (a ``BoundedTrace``, its figures folded as the run
    went; or a ``TraceBuffer``), the executive's statistics, the outcome."""

    cfg: RtcoreConfig
    scenario: Scenario
    loop: ControlLoop
    trace: BoundedTrace
    result: RunResult
    wall_s: float

    @property
    def rows(self) -> np.ndarray:
        """The trace's rows: every cycle's, unless the run was longer than a trace keeps
        (``trace.complete``)."""
        return self.trace.view()


def run_sim(cfg: RtcoreConfig, scenario: Scenario, *, trajectory: Trajectory | None = None,
            duration_s: float | None = None, backend: str = "sim", kp=None, kv=None,
            accommodation: bool = True, clock: Clock | None = None, make_sink=BoundedTrace,
            around_run=contextlib.nullcontext, log_path=None, priority: str | None = None,
            on_loop=None, live: tuple[str, int] | None = None, model: PumaArm | None = None) -> SimRun:
    """Run ``scenario`` in lockstep (SimClock) on the given backend and return the trace.

    ``clock`` (default SimClock) and ``around_run`` (a context-manager factory entered
    just around ``executive.run``, after the HAL started: rtcore bench's real-time set-up)
    serve wall-clock runs; ``make_sink(layout, cycles)`` builds the record sink (None: no
    recording; the run's ``trace`` is then None): by default a ``BoundedTrace``, in constant
    memory for any duration, with the report's figures folded as the run goes. ``log_path``: also record every cycle to
    this MCAP file (rtcore.log; lossless under a lockstep clock). ``priority``
    overrides the supervisor's hypothesis order (auto | dynamics | saturation).
    ``on_loop(loop)`` is called once the loop and its executive are built, before the run.
    ``live``: serve the channels live (``build_controller``).
    ``model``: the controller's model (default ``controller_model``: commissioned or nominal).
    """
    nominal = nominal_model(cfg)
    model = model if model is not None else controller_model(cfg, scenario)
    traj = trajectory if trajectory is not None else nominal_trajectory(cfg, scenario)
    q0 = (traj.q[0, 0], traj.q[0, 1])
    plant = build_plant(cfg, scenario, nominal, q0=q0)
    clock = clock if clock is not None else SimClock()
    hal = plant_backend(cfg, plant, nominal, backend, clock)
    cycles = round((duration_s if duration_s is not None else scenario.duration_s) * cfg.timing.rate_hz)
    trace = make_sink(RecordLayout(ControlLoop.TASK_ORDER), cycles) if make_sink is not None else None
    ctl = build_controller(cfg, scenario, hal, clock, trajectory=traj, model=model, kp=kp, kv=kv,
                           accommodation=accommodation, priority=priority, sink=trace,
                           log_path=log_path, backend=backend, live=live)
    from rtcore.cli.report import watch_run

    watch_run(trace, cfg, scenario, ctl.loop)
    if on_loop is not None:
        on_loop(ctl.loop)
    t0 = time.perf_counter()
    result = ctl.run(max_cycles=cycles, around_run=around_run)
    return SimRun(cfg, scenario, ctl.loop, trace, result, time.perf_counter() - t0)


def plant_backend(cfg: RtcoreConfig, plant: Plant, model: PumaArm, backend: str, clock: Clock):
    """The HAL around a simulated plant: ``sim`` (the plant called in-process), ``can`` (the
    plant behind emulated CiA 402 drives on a private python-can virtual channel, pumped by
    the controller), or another registered backend given the plant."""
    limits = cfg.control.torque_limit_nm
    if backend == "sim":
        return create_backend("sim", plant=plant, torque_limit_nm=limits, clock=clock)
    if backend == "can":
        from rtcore.sim_plant.drive import in_process_can_backend

        return in_process_can_backend(cfg=cfg, plant=plant, rad_per_count=rad_per_count(cfg, model),
                                      torque_limit_nm=limits, clock=clock)
    return create_backend(backend, plant=plant, torque_limit_nm=limits, cfg=cfg)
