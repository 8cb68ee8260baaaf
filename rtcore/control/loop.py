"""The controller's cycle as executive tasks:
read -> estimate -> detect -> supervise -> control -> write -> record.

ros2_control's read / update / write, with the update split into tasks so each has its own
budget: ``estimate`` the state filter (q, q', q'') against the reference, ``detect`` the NN
fault estimator (Eqs. 22-25) and then the supervisor's evidence of this cycle, ``supervise``
the fuzzy supervisor's decision on that evidence (at its own rate), ``control`` the
computed-torque law (Eqs. 5, 13, 14, 27). ``ControlLoop`` owns the state that passes between
tasks; the maths lives in the filter, controller and estimator objects it is given. It
depends on no backend: ``hal`` is anything with ``read() -> Measurement`` and
``write(Command)``, ``sink`` anything with ``put(row)``; the row is built by column name
(``_RECORD_SOURCES``, checked against the layout when the loop is built).
"""

from __future__ import annotations

import math
import operator

from rtcore.config import RtcoreConfig
from rtcore.control.controller import ComputedTorqueController
from rtcore.control.estimator import ALARM, LEARNING, Detection, NNFaultEstimator
from rtcore.control.momentum_observer import MomentumObserver
from rtcore.control.state_filter import JointStateFilter
from rtcore.control.supervisor import RemedyKind
from rtcore.planning.trajectory import Trajectory, stop_trajectory
from rtcore.records import (
    DRIVE_ENABLED,
    Command,
    DriveStatus,
    Measurement,
    Mode,
    RecordLayout,
    compile_row,
)
from rtcore.runtime.executive import Executive, OverrunPolicy, Task

_NAN2 = (math.nan, math.nan)
_ZERO2 = (0.0, 0.0)
_ZERO6 = (0.0,) * 6
_DETECTION = tuple(Detection)       # the kernel's state number -> the member
_LAST_NS = operator.attrgetter("last_ns")
_NS_TO_US = (1e-3).__mul__

# The record row, column by column: what fills each column of rtcore.records.BASE_COLUMNS
# and the task times, in terms of the record task's arguments (s the loop, k the cycle, ex
# its executive, m the measurement, cmd the controller's output, task_us each task's time
# this cycle). rtcore.records.compile_row checks the table against the layout once, at
# start-up. Each pair is unpacked whole, one opcode a pair instead of four a value.
_RECORD_ARGS = ("s", "k", "ex", "m", "cmd", "task_us")
_RECORD_SOURCES = (
    ("seq", "ex.stats.cycles"),
    ("t_s", "k * s.period_s"),
    ("stamp_ns", "m.stamp_ns"),
    ("sample_periods", "m.sample_periods"),
    ("wake_latency_us", "ex.wake_latency_ns / 1000.0"),
    (("counts2", "counts3"), "*m.counts"),
    (("q2_meas_rad", "q3_meas_rad"), "*m.position_rad"),
    (("qd2_est_rad_s", "qd3_est_rad_s"), "*s.qd"),
    (("qdd2_est_rad_s2", "qdd3_est_rad_s2"), "*s.qdd"),
    # The reference row: q, q', q'' of joints 2 and 3 (rtcore.planning.trajectory).
    (("q2_ref_rad", "q3_ref_rad", "qd2_ref_rad_s", "qd3_ref_rad_s", "qdd2_ref_rad_s2", "qdd3_ref_rad_s2"),
     "*s.ref"),
    (("tau2_cmd_nm", "tau3_cmd_nm"), "*cmd.tau_cmd_nm"),
    (("tau2_nm", "tau3_nm"), "*cmd.tau_nm"),
    (("tau2_actual_nm", "tau3_actual_nm"), "*m.torque_actual_nm"),
    (("tau2_cm_nm", "tau3_cm_nm"), "*cmd.tau_cm_nm"),
    ("clamp_mask", "cmd.clamped[0] | (cmd.clamped[1] << 1)"),
    (("E2_rad_s", "E3_rad_s"), "*s.residual"),
    (("Edet2_rad_s", "Edet3_rad_s"), "*s.residual_detect"),
    (("beta_hat2_rad_s2", "beta_hat3_rad_s2"), "*s.beta_hat"),
    ("alarm_mask", "s.alarm_mask"),
    ("mode", "int(s.mode)"),
    ("decision", "s.decision"),
    (("q2_true_rad", "q3_true_rad"), "*(m.true_position_rad or _NAN2)"),
    (("qd2_true_rad_s", "qd3_true_rad_s"), "*(m.true_velocity_rad_s or _NAN2)"),
    ("overrun_mask", "ex.cycle_overrun_mask"),
    ("skipped_mask", "ex.cycle_skipped_mask"),
    ("compute_us", "sum(task_us[:-1])"),
)


class ControlLoop:
    """One controller instance on one HAL. Build, then ``make_executive(clock).run()``."""

    TASK_ORDER = ("read", "estimate", "detect", "supervise", "control", "write", "record")

    def __init__(self, cfg: RtcoreConfig, model, hal, trajectory: Trajectory, rad_per_count,
                 *, sink=None, kp=None, kv=None, accommodation: bool = True,
                 supervisor=None, replanner=None):
        self.cfg = cfg
        self.hal = hal
        self.trajectory = trajectory
        self.period_s = 1.0 / cfg.timing.rate_hz
        if abs(trajectory.rate_hz - cfg.timing.rate_hz) > 1e-9:
            raise ValueError(f"trajectory sampled at {trajectory.rate_hz} Hz, loop runs at {cfg.timing.rate_hz} Hz")
        c = cfg.control
        self.controller = ComputedTorqueController(model, kp or c.kp, kv or c.kv, c.torque_limit_nm)
        self.state_filter = JointStateFilter(self.period_s, rad_per_count, c.state_filter)
        # The compiled steps the tasks call (rtcore.compiled): the filter's, and the
        # controller's M and n that the estimator's Eq. 24 reads a cycle later.
        self._filter_step = self.state_filter._step
        self._model_out = self.controller.model_out
        self.layout = RecordLayout(self.TASK_ORDER)
        self._row = compile_row(self.layout, (*_RECORD_SOURCES, (tuple(f"{n}_us" for n in self.TASK_ORDER), "*task_us")),
                                _RECORD_ARGS, {"_NAN2": _NAN2})
        self.sink = sink
        # k -> whether cycle k is recorded (None: every cycle): rtcore bench switches the
        # recording on and off with it to compare the two within one run.
        self.record_gate = None
        self.executive: Executive | None = None
        self.mode = Mode.NOMINAL
        self.decision = 0
        self.meas: Measurement | None = None
        self.q = self.qd = self.qdd = _ZERO2
        self.ref = (0.0,) * 6
        self.ref_index = 0            # the trajectory table row of self.ref (Trajectory.lookup)
        self._k_prev = -1             # the cycle of the last sample (-1: none yet)
        self.cmd = None
        self.eta = _ZERO2
        self.beta_hat = _ZERO2
        self.residual = _NAN2
        self.residual_detect = _NAN2
        self.alarm_mask = 0
        self.status_faults = 0
        self.accommodation = accommodation
        self.fault_estimator = (NNFaultEstimator(cfg.estimator, self.period_s)
                                if cfg.estimator.enabled else None)
        self.momentum_observer = (MomentumObserver(cfg.momentum_observer, self.period_s, model)
                                  if cfg.momentum_observer.enabled else None)
        self.detection = Detection.LEARNING
        self.nn_crossing_s: float | None = None     # the NN statistic's first crossing of delta, armed
        self.alarm_time_s: float | None = None
        self.reconfigured_at_s: float | None = None
        # The supervisor chooses the remedy (Sec. V); without one, every alarm is answered
        # by reconfiguration, as in the paper's Sec. VI simulation.
        self.supervisor = supervisor
        self.replanner = replanner
        self.reconfigured = False
        self.replanned = False
        self.slowed = False
        self.replan_pending = False
        self._pending_slowdown = False    # the plan in flight is the fallback's time scaling
        self.replanned_at_s: float | None = None
        self.slowed_at_s: float | None = None
        self.supervisor_stop: str | None = None    # the supervisor's reason for a controlled stop
        self.traj_k0 = 0
        # A controlled stop (request_hold): asked for, then in force from the cycle it began.
        self.hold_request: str | None = None
        self.hold_cycles = 0
        self.holding = False
        self.hold_from_k: int | None = None
        self.hold_reason = ""
        self._hold_until = 0
        self.tolerance = cfg.control.tolerance_rad
        self.threshold = cfg.estimator.threshold_rad_s
        self._band = cfg.estimator.baseline_band_rad_s
        self._tau_sent_prev = _ZERO2
        self._clamped_prev = (False, False)
        self.supervisor_events = []
        for residual in (self.fault_estimator, self.momentum_observer):
            if residual is not None:
                residual.set_work_cycle(trajectory.samples if trajectory.repeat else None, trajectory.loop_start + 1)

    # -- tasks --------------------------------------------------------------------------
    def _read(self, k: int) -> None:
        m = self.hal.read()
        self.meas = m
        if m.status is not DRIVE_ENABLED:
            self.status_faults += 1
            if m.status is DriveStatus.ENDED:
                self.executive.request_stop(m.detail or "input ended")
            else:
                self.executive.request_safe_stop(f"drive status {m.status.value}: {m.detail}".rstrip(": "))

    def _estimate(self, k: int) -> None:
        if self.hold_request is not None:
            self._begin_hold(k)
        elif self.holding and k >= self._hold_until:
            self.executive.request_stop(f"hold done ({self.hold_reason})")
        if self.replan_pending:
            result = self.replanner.poll(k)
            if result is not None:
                self.replan_pending = False
                if result.trajectory is None:
                    self._replan_failed(k, result.error, result.no_speed_fits)
                else:
                    self._swap_in(k, result.trajectory)
        self.ref_index, r = self.trajectory.lookup(k - self.traj_k0)
        self.ref = r
        m = self.meas
        # After skipped releases the drives held the torque for several periods: the filters
        # span as many as the sample says (Measurement.sample_periods). Drives that step one
        # period per SYNC span fewer than the releases the loop moved on: the reference's
        # change over the sample is then that of its last n rows, not of all since the last.
        n = m.sample_periods
        then = None
        if self._k_prev >= 0 and k - self._k_prev > n and (j := k - n - self.traj_k0) >= 0:
            then = self.trajectory.lookup(j)[1]
        self._k_prev = k
        p = m.position_rad
        _, _, w2, w3, b2, b3 = self._filter_step(p[0], p[1], r, True, n, then or _ZERO6, then is not None)
        self.qdd = (b2, b3)
        # The encoder angle unfiltered; with an ideal velocity sensor, its velocity.
        self.q = p
        self.qd = (w2, w3) if m.velocity_rad_s is None else m.velocity_rad_s

    def _detect(self, k: int) -> None:
        if self.holding:
            return          # a controlled stop is no fault: nothing is judged while the arm stops
        if self.momentum_observer is not None:
            self._observe_momentum(k)
        if self.fault_estimator is not None:
            self._estimate_fault(k)
        if self.supervisor is not None:
            self._gather_evidence(k)

    def _observe_momentum(self, k: int) -> None:
        """The momentum observer's residual; its first crossing declares the fault to the NN
        estimator too (one alarm for the loop, and Eq. 27's network learns from then on)."""
        obs = self.momentum_observer
        t_s = k * self.period_s
        first = obs.alarm_time_s is None
        r = self.ref
        obs.step(self.q, self.qd, self.meas.torque_actual_nm, t_s, self.meas.sample_periods, (r[2], r[3]),
                 self.ref_index, self._on_reference())
        if first and obs.alarm_time_s is not None:
            self._event("momentum_alarm", t_s=t_s, excess_nm=list(obs.excess_nm), threshold_nm=list(obs.threshold_nm))
            if self.fault_estimator is not None and self.fault_estimator.state is not LEARNING:
                self.fault_estimator.declare_fault(t_s)

    def _on_reference(self) -> bool:
        """The arm's estimated velocity is within ``estimator.baseline_band_rad_s`` of the
        reference's (always, without a band): where the per-row baselines were learned, so
        they hold."""
        r, qd, band = self.ref, self.qd, self._band
        return band is None or (abs(qd[0] - r[2]) <= band and abs(qd[1] - r[3]) <= band)

    def _estimate_fault(self, k: int) -> None:
        m = self.meas
        q, qd, tau_act = self.q, self.qd, m.torque_actual_nm
        # Since the last sample the drives applied tau_act from the state the controller saw
        # then (its M and n, controller.model_out): Eq. 24's model acceleration.
        e2, e3, b2, b3, f2, f3, mask, det, alarm_t = self.fault_estimator.cycle(
            self._model_out, q[0], q[1], qd[0], qd[1], self.ref, tau_act[0], tau_act[1], k * self.period_s,
            self.ref_index, m.sample_periods)
        self.residual = (e2, e3)
        self.residual_detect = (f2, f3)
        # Bits 0-1: |Edet_j| >= delta_j once armed (before, the threshold means nothing); bit 2: alarm.
        state = self.detection = _DETECTION[int(det)]
        over = int(mask) if state is not LEARNING else 0
        if over and self.nn_crossing_s is None:
            self.nn_crossing_s = k * self.period_s
        self.alarm_mask = over | ((state is ALARM) << 2)
        if state is ALARM:
            if self.alarm_time_s is None:
                self.alarm_time_s = alarm_t
                self._event("alarm", t_s=alarm_t, residual_rad_s=list(self.residual_detect),
                            threshold_rad_s=list(self.threshold))
            if self.accommodation and self.supervisor is None and not self.reconfigured:
                self._reconfigure(k)
        # Eq. 27 cancels the learned fault once reconfigured; before, eta is only recorded.
        self.beta_hat = (b2, b3)
        self.eta = self.beta_hat if self.reconfigured else _ZERO2

    def _reconfigure(self, k: int) -> None:
        self.reconfigured = True
        self.reconfigured_at_s = k * self.period_s
        self._update_mode()

    def _update_mode(self) -> None:
        if self.mode is not Mode.SAFE_STOP:
            self.mode = Mode(int(self.reconfigured) | (int(self.replanned) << 1) | (int(self.slowed) << 2))

    def _supervise(self, k: int) -> None:
        sup = self.supervisor
        if sup is None or not self.accommodation or self.holding:
            return
        _, remedy = sup.decide(k * self.period_s)
        self._apply(remedy, k)

    def _apply(self, remedy, k: int) -> None:
        """Log the supervisor's new decisions and carry out its remedy, if any."""
        events = self.supervisor.events
        if remedy is None and len(events) == len(self.supervisor_events):
            return          # nothing new: the usual case, at the supervisor's rate
        for ev in events[len(self.supervisor_events):]:
            self.decision = int(ev.decision)
            self.supervisor_events.append(ev)
            self._event("supervisor", t_s=ev.t_s, decision=ev.decision.name,
                        hypothesis=ev.hypothesis.value if ev.hypothesis else None,
                        reason=ev.reason, importance=ev.importance, ranking=ev.ranking)
        if remedy is None:
            return
        kind = remedy.kind
        if kind is RemedyKind.RECONFIGURE:
            self._reconfigure(k)
        elif kind is RemedyKind.STOP:
            self.supervisor_stop = remedy.reason
            self.request_hold(f"supervisor: {remedy.reason}", self.cfg.bus.stop_hold_cycles)
        elif self.replanner is not None:
            self.replanner.request(k, self.q, self.qd, remedy.available_torque_nm, self,
                                   slowdown=remedy.slowdown)
            self.replan_pending = True
            self._pending_slowdown = kind is RemedyKind.SLOWDOWN

    def _swap_in(self, k: int, swap: Trajectory) -> None:
        """Swapped in between cycles. The plan starts where the robot was when it was asked
        for; the robot moved on meanwhile, so join it at the row nearest to its state now
        (within the re-timed rest of this traversal)."""
        rest = swap.loop_start + 1 if swap.repeat else swap.samples
        waited = k - self.replanner.requested_at
        j = swap.nearest_row(self.meas.position_rad, self.qd, min(rest, 2 * waited + 20))
        self.trajectory, self.traj_k0 = swap, k - j
        if self._pending_slowdown:     # what was asked for, not what the plan's metadata inherited
            self.slowed = True
            self.slowed_at_s = k * self.period_s
        else:
            self.replanned = True
            self.replanned_at_s = k * self.period_s
        if self.supervisor is not None:
            self.supervisor.remedy_in_force(k * self.period_s)
        self.state_filter.forget_reference()
        self._drop_baselines()
        self._update_mode()

    def _drop_baselines(self) -> None:
        """The reference was replaced: its rows are not the work cycle's the baselines learned."""
        for residual in (self.fault_estimator, self.momentum_observer):
            if residual is not None:
                residual.set_work_cycle(None)

    def _event(self, kind: str, **fields) -> None:
        """An event for the sink's log, when the sink keeps one (the recorder, the daemon's)."""
        log_event = getattr(self.sink, "event", None)
        if log_event is not None:
            log_event(kind, **fields)

    def request_hold(self, reason: str, hold_cycles: int) -> None:
        """A controlled stop (IEC 60204-1 category 1), entered between cycles: from the next
        cycle the reference brings the arm from its estimated state to rest, each joint no
        faster than ``control.stop_decel_rad_s2`` (``stop_trajectory``), and holds it there,
        gravity compensated by the computed-torque law; ``hold_cycles`` after it is at rest the
        executive stops (the caller then disables the drives). The state filter and the
        estimator are told as on a trajectory swap; nothing is judged and no remedy applied
        while the arm stops. A second request changes nothing."""
        if self.hold_request is None and not self.holding:
            self.hold_request = reason
            self.hold_cycles = hold_cycles

    def _begin_hold(self, k: int) -> None:
        stop = stop_trajectory(self.q, self.qd, self.cfg.control.stop_decel_rad_s2, self.trajectory.rate_hz)
        # Its row 0 is the state estimated at the last sample, a period ago: this cycle is row 1.
        self.trajectory, self.traj_k0 = stop, k - 1
        self.state_filter.forget_reference()
        self._drop_baselines()
        self.replan_pending = False       # a plan in flight would swap the stop away
        self.holding = True
        self.hold_from_k = k
        self.hold_reason, self.hold_request = self.hold_request, None
        self._hold_until = k + stop.samples - 2 + self.hold_cycles
        self._event("hold", t_s=k * self.period_s, reason=self.hold_reason, from_rad=list(self.q),
                    at_rest_rad=list(stop.q[-1]), stop_s=stop.metadata["stop_s"], hold_cycles=self.hold_cycles)
        if self._hold_until <= k:
            self.executive.request_stop(f"stop ({self.hold_reason})")

    def _replan_failed(self, k: int, error: str, no_speed_fits: bool = False) -> None:
        """The planner found no trajectory: the supervisor moves on to its other remedy now."""
        self._apply(self.supervisor.remedy_failed(k * self.period_s, f"replanning failed: {error}",
                                                  no_speed_fits=no_speed_fits), k)

    def _gather_evidence(self, k: int) -> None:
        """This cycle's evidence for the supervisor (Sec. V's events X1-X3), every cycle and
        before it decides: tracking error over the tolerance, drives that did not deliver what
        was sent over the last period, the detection statistic over delta, the alarm."""
        r, q, m = self.ref, self.q, self.meas
        tol = self.tolerance
        track = max(abs(r[0] - q[0]) / tol[0], abs(r[1] - q[1]) / tol[1])
        sent, act, cl = self._tau_sent_prev, m.torque_actual_nm, self._clamped_prev
        sat_tol = self.supervisor.cfg.saturation_torque_nm
        sat = ((cl[0] or abs(sent[0] - act[0]) > sat_tol)
               | ((cl[1] or abs(sent[1] - act[1]) > sat_tol) << 1))
        e = self.residual_detect
        d = self.threshold if self.fault_estimator is None else self.fault_estimator.delta_now
        resid = max(abs(e[0]) / d[0], abs(e[1]) / d[1]) if e[0] == e[0] else 0.0
        obs = self.momentum_observer
        if obs is None:
            self.supervisor.observe(k * self.period_s, track, sat, resid, self.detection is ALARM, act)
        else:
            self.supervisor.observe(k * self.period_s, track, sat, resid, self.detection is ALARM, act,
                                    obs.ratio(), obs.alarm_time_s is not None)

    def _control(self, k: int) -> None:
        cmd = self.controller.update(self.q, self.qd, self.ref, self.eta)
        self.cmd = cmd
        self._tau_sent_prev = cmd.tau_nm
        self._clamped_prev = cmd.clamped
        if not cmd.finite:
            self.executive.request_safe_stop(f"non-finite torque {cmd.tau_cmd_nm} at cycle {k}")

    def _write(self, k: int) -> None:
        self.hal.write(Command(self.cmd.tau_nm))

    def _record(self, k: int) -> None:
        if self.sink is None or (self.record_gate is not None and not self.record_gate(k)):
            return
        task_us = [*map(_NS_TO_US, map(_LAST_NS, self._task_stats))]   # no comprehension frame
        self.sink.put(self._row(self, k, self.executive, self.meas, self.cmd, task_us))

    # -- assembly -----------------------------------------------------------------------
    def tasks(self) -> list[Task]:
        fns = {"read": self._read, "estimate": self._estimate, "detect": self._detect,
               "supervise": self._supervise, "control": self._control,
               "write": self._write, "record": self._record}
        budgets = self.cfg.timing.tasks
        return [Task(n, fns[n], budgets[n].budget_us, budgets[n].every, budgets[n].optional)
                for n in self.TASK_ORDER]

    def safe_stop(self, reason: str) -> None:
        """Zero torque, drives disabled: the arm rests on its brakes (documented safe stop)."""
        self.mode = Mode.SAFE_STOP
        try:
            self.hal.write(Command(_ZERO2, enable=False))
        except Exception:  # noqa: BLE001, S110  the bus may be why we stop; nothing more to do
            pass

    def make_executive(self, clock, on_warning=None) -> Executive:
        t = self.cfg.timing
        policy = OverrunPolicy(t.cycle_budget_us, t.max_consecutive_misses, t.warn_interval_s)
        self.executive = Executive(self.tasks(), t.period_ns, clock, policy,
                                   on_safe_stop=self.safe_stop, on_warning=on_warning,
                                   between_cycles=getattr(self.hal, "between_cycles", None))
        self._task_stats = [self.executive.stats.tasks[n] for n in self.TASK_ORDER]
        return self.executive
