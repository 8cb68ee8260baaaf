"""On-line neural-network fault estimator (Sec. IV, Eqs. 20-25).

Estimation model as a stable filter (Eqs. 22-24), per joint:

    w' = -p w + b,   b = p q' + M^-1(q) (tau - n(q, q')) + beta_hat(x; theta),   w(0) = q'(0)
    E  = q' - w                                           (residual)

which gives E' = -p E + (beta - beta_hat): the residual is the unexplained joint
acceleration, low-passed by 1/(s + p). The network (Eq. 20) is three layers,

    h = sigma(W1 [x; 1]),   beta_hat = W2 [h; 1]          x: normalised (q, q') [and tau]

with W2 = 0 at start so beta_hat = 0 (Eq. 21). Adaptive law (Eq. 25), Z = d beta_hat / d theta
analytically:

    W2' = Gamma E [h; 1]^T
    W1' = Gamma ((W2[:, :H]^T E) * h * (1 - h)) [x; 1]^T

then the projection G: theta is scaled back onto the ball ||theta|| <= R (the paper's 12).
A dead zone |E| < dead_zone stops adaptation on noise (no drift). Detection: a fault is
declared when |E_j| >= delta_j for ``debounce_cycles`` samples in a row, once the
estimator is armed (after ``arm_after_s`` of learning the healthy robot's model error:
what it then detects is the change from healthy, DESIGN.md's design note).

Discretisation at the control period dt: w is advanced exactly for the held input b
(w_k = a w_{k-1} + (1 - a)/p b_{k-1}, a = exp(-p dt)); theta by Euler. All arrays are
preallocated, the adaptive law included; a step allocates no arrays.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from scipy.special import expit as _sigmoid  # one ufunc call for 1 / (1 + exp(-z))

from rtcore.config import EstimatorConfig

# Arming after one whole traversal with rows still lacking a healthy mean (missed deadlines
# skipped them while it learned) is allowed while they are at most this share of the work
# cycle: more would leave long stretches of the path unjudged, so arming waits for them.
UNJUDGED_ROWS_MAX_FRACTION = 0.01


def fill_inputs(x: list, inputs: str, q, qd, ref, tau_nm, sign_width_rad_s: float) -> None:
    """The network's raw inputs (``EstimatorConfig.inputs``) into ``x`` (a list of n_inputs):
    q, q' of joints 2 and 3, then the delivered torque (``_tau``), or tanh(q_r' / w) (``_sign``:
    the reference's direction of motion, which Coulomb friction follows; the reference's, as
    the controller's friction term, because a measured velocity near zero flips with noise)
    and the reference acceleration q_r'' (``_acc``: an inertia change scales with it, so the
    learned fault carries over to another timing of the path). ``ref``: the trajectory row
    (q2, q3, q2', q3', q2'', q3'')."""
    x[0], x[1], x[2], x[3] = q[0], q[1], qd[0], qd[1]
    if inputs == "q_qd":
        return
    if inputs == "q_qd_tau":
        x[4], x[5] = tau_nm
        return
    w = sign_width_rad_s
    x[4], x[5] = math.tanh(ref[2] / w), math.tanh(ref[3] / w)
    if inputs == "q_qd_sign_acc":
        x[6], x[7] = ref[4], ref[5]


class Detection(enum.IntEnum):
    LEARNING = 0     # not armed yet
    ARMED = 1
    ALARM = 2        # a fault is declared (latched)


# The members as module constants for the per-cycle code (why: rtcore.records, DRIVE_ENABLED).
LEARNING, ARMED, ALARM = Detection.LEARNING, Detection.ARMED, Detection.ALARM


# Built every cycle: slotted, not frozen (a frozen dataclass costs ~2 us more to build,
# one object.__setattr__ per field). Never mutated after construction.
@dataclass(slots=True)
class EstimatorOutput:
    residual_rad_s: tuple[float, float]      # E
    beta_hat_rad_s2: tuple[float, float]     # network output beta_hat (Eq. 27 applies it as eta once reconfigured)
    over_threshold_mask: int                 # bit j: |Edet_j| >= delta_j this cycle (the low-passed statistic)
    state: Detection
    alarm_time_s: float | None


class NNFaultEstimator:
    """Eqs. 22-25 for joints 2 and 3; one ``step`` per control cycle."""

    def __init__(self, cfg: EstimatorConfig, dt_s: float):
        self.cfg = cfg
        self.dt = dt_s
        n_in, H = cfg.n_inputs, cfg.hidden
        rng = np.random.default_rng(cfg.init_seed)
        self.theta = np.zeros(H * (n_in + 1) + 2 * (H + 1))
        self.W1 = self.theta[: H * (n_in + 1)].reshape(H, n_in + 1)
        self.W2 = self.theta[H * (n_in + 1):].reshape(2, H + 1)
        self.W1[:, :n_in] = rng.normal(0.0, cfg.init_gain / math.sqrt(n_in), (H, n_in))
        self.W1[:, n_in] = rng.uniform(-1.0, 1.0, H)   # biases spread the sigmoids over the inputs
        if np.linalg.norm(self.theta) > cfg.projection_radius:
            self.theta *= cfg.projection_radius / np.linalg.norm(self.theta)
        self._theta0 = self.theta.copy()
        self._x = np.ones(n_in + 1)
        self._h = np.ones(H + 1)
        self._xv, self._hv = self._x[:n_in], self._h[:H]
        self._y = np.zeros(2)
        # Work arrays of the adaptive law: no allocation per cycle.
        self._W2h = self.W2[:, :H]
        self._ge = np.zeros(2)               # Gamma dt E
        self._back, self._tmp = np.zeros(H), np.zeros(H)
        self._outer = np.zeros((H, n_in + 1))
        self._outer2 = np.zeros((2, H + 1))
        self._n_in = n_in
        self._off = [float(v) for v in cfg.input_offset]
        self._inv_scale = [1.0 / v for v in cfg.input_scale]
        self._p = cfg.filter_pole
        self._arm_after_s = cfg.arm_after_s
        self._baseline_from_s = cfg.baseline_from_s
        self._debounce = cfg.debounce_cycles
        self._a = math.exp(-cfg.filter_pole * dt_s)
        self._c = (1.0 - self._a) / cfg.filter_pole
        self._delta = cfg.threshold_rad_s
        self._delta_plain = cfg.threshold_rad_s if cfg.plain_threshold_rad_s is None else cfg.plain_threshold_rad_s
        self._judge_plain = cfg.judge_without_baseline
        tf = cfg.detection_filter_s
        self._lp = math.exp(-dt_s / tf) if tf > 0.0 else 0.0
        g_mon = cfg.learning_rate if cfg.monitor_learning_rate is None else cfg.monitor_learning_rate
        g_fault = cfg.learning_rate if cfg.fault_learning_rate is None else cfg.fault_learning_rate
        self._gain = {Detection.LEARNING: cfg.learning_rate, Detection.ARMED: g_mon,
                      Detection.ALARM: g_fault}
        self.reset()

    def reset(self) -> None:
        self.theta[:] = self._theta0
        self.w = None                      # the filter state omega, (2,) once started
        self._qd_prev = (0.0, 0.0)
        self.beta_hat = (0.0, 0.0)
        self.residual = (0.0, 0.0)
        self.state = Detection.LEARNING if self.cfg.arm_after_s > 0 else Detection.ARMED
        self.alarm_time_s = None
        self.armed_at_s = None if self.cfg.arm_after_s > 0 else 0.0
        self.rows_without_baseline = 0      # repeating rows that had no healthy mean at arming
        self._streak = 0
        self.t_s = 0.0
        self.residual_lp = (0.0, 0.0)
        self._base_sum2 = self._base_sum3 = self._base_n = None
        self._base_covered = 0
        self._base_first = 0
        self._base_traversed_s = math.inf

    def _baseline_complete(self) -> bool:
        """Armed once every row of the work cycle has a healthy mean (a cycle longer than the
        learning time delays arming by a traversal), or once a whole traversal has passed with
        the baseline learning and at most ``UNJUDGED_ROWS_MAX_FRACTION`` of the rows lack one:
        rows that missed deadlines skipped then would otherwise wait for traversals that skip
        others. A row still without one is not judged (``step``): on the raw residual it would
        be held against a delta calibrated on the baselined one."""
        if self._base_n is None:
            return True
        missing = self._rows_missing_baseline()
        return missing == 0 or (self.t_s >= self._base_traversed_s
                                and missing <= UNJUDGED_ROWS_MAX_FRACTION * (len(self._base_n) - self._base_first))

    def _rows_missing_baseline(self) -> int:
        """Repeating rows of the work cycle with no healthy mean yet."""
        return len(self._base_n) - self._base_first - self._base_covered

    def set_work_cycle(self, rows: int | None, first_repeating_row: int = 1) -> None:
        """The reference has ``rows`` rows, of which ``first_repeating_row`` .. rows - 1 repeat
        (None: it does not repeat, or it was replaced): the per-row residual baseline is
        learned over them, or dropped. Arming waits until each repeating row has one, or a
        whole traversal has passed (``_baseline_complete``). Called at start-up, before the
        baseline's time (``baseline_from_s``) begins; an estimator already armed (arm_after_s
        0) keeps no baseline: it would have none to judge by."""
        if rows is None or not self.cfg.phase_baseline or self.state is not LEARNING:
            self._base_sum2 = self._base_sum3 = self._base_n = None
            return
        # Lists of floats: the step reads one row a cycle, and numpy scalar indexing costs more.
        self._base_sum2, self._base_sum3 = [0.0] * rows, [0.0] * rows
        self._base_n = [0] * rows
        self._base_covered = 0
        self._base_first = first_repeating_row
        # The end of the first whole traversal of the repeating rows that the baseline sees
        # (a period later: under a lockstep clock every row is covered first, as before).
        self._base_traversed_s = (max(self._baseline_from_s, first_repeating_row * self.dt)
                                  + (rows - first_repeating_row + 1) * self.dt)

    # -- the network --------------------------------------------------------------------
    def _forward(self, raw_inputs) -> tuple[float, float]:
        xv, hv = self._xv, self._hv          # preallocated views: no slicing per call
        off, inv = self._off, self._inv_scale
        for i in range(self._n_in):          # element-wise on floats: cheaper than a ufunc on a list
            xv[i] = (raw_inputs[i] - off[i]) * inv[i]
        # The array's own dot: np.dot's __array_function__ dispatch costs ~0.7 us a call more.
        self.W1.dot(self._x, out=hv)
        _sigmoid(hv, hv)
        self.W2.dot(self._h, out=self._y)
        y2, y3 = self._y.tolist()
        return y2, y3

    def output_at(self, raw_inputs) -> tuple[float, float]:
        """beta_hat at the given raw inputs (no adaptation): eta(q, q'; theta) of Eq. 26."""
        return self._forward(np.asarray(raw_inputs, float))

    def gradient(self, raw_inputs) -> np.ndarray:
        """Z = d beta_hat / d theta at the inputs, shape (2, len(theta)) (for tests)."""
        self._forward(np.asarray(raw_inputs, float))
        H = self.cfg.hidden
        h, x = self._h, self._x
        Z = np.zeros((2, self.theta.size))
        n1 = self.W1.size
        for j in range(2):
            dW1 = np.outer(self.W2[j, :H] * h[:H] * (1.0 - h[:H]), x)
            dW2 = np.zeros_like(self.W2)
            dW2[j] = h
            Z[j, :n1] = dW1.ravel()
            Z[j, n1:] = dW2.ravel()
        return Z

    def _adapt(self, e2: float, e3: float, periods: int = 1) -> None:
        dz = self.cfg.dead_zone_rad_s
        if abs(e2) < dz and abs(e3) < dz:
            return
        state = self.state
        if state is LEARNING and self._base_n is not None and self.t_s >= self._baseline_from_s:
            state = ARMED     # the baseline is averaged with the network held still
        # Eq. 25 integrated over the sample's span (E held): n periods' worth of learning.
        g = periods * self.dt * self._gain[state]
        if g == 0.0:
            return
        hv, tmp, back, ge = self._hv, self._tmp, self._back, self._ge
        ge[0], ge[1] = g * e2, g * e3
        # Hidden-layer term first: it uses W2 before this step's change (one gradient, Eq. 25).
        ge.dot(self._W2h, out=back)
        np.subtract(1.0, hv, tmp)
        tmp *= hv
        back *= tmp
        np.multiply.outer(back, self._x, out=self._outer)
        self.W1 += self._outer
        np.multiply.outer(ge, self._h, out=self._outer2)
        self.W2 += self._outer2
        norm = math.sqrt(float(self.theta @ self.theta))
        if norm > self.cfg.projection_radius:
            self.theta *= self.cfg.projection_radius / norm

    # -- one cycle ----------------------------------------------------------------------
    def step(self, qd_rad_s, raw_inputs, accel_model_prev_rad_s2, t_s: float, row: int = -1,
             periods: int = 1, on_reference: bool = True) -> EstimatorOutput:
        """Advance the filter from the last sample to sample k (``periods`` periods), then adapt.

        qd_rad_s                 q'_k, the controller's velocity estimate, (2,)
        raw_inputs               network inputs at sample k (q, q' [, tau]), un-normalised
        accel_model_prev_rad_s2  M^-1(q_prev) (tau - n(q_prev, q'_prev)) at the last sample, with
                                 tau the torque actually applied since: the nominal model's
                                 acceleration, (2,); ignored on the first call
        row                      the reference's table row (Trajectory.lookup), for the
                                 per-row residual baseline; -1: none
        on_reference             the arm moves with the reference (the loop's velocity band):
                                 a row's healthy mean holds only there, so a sample off it
                                 is not judged on the baselined statistic (a saturated drive,
                                 a stall leave the arm behind its rows)
        periods                  sampling periods since the last step: more than 1 after a
                                 missed deadline, when the drives held the torque that long.
                                 Eq. 24's filter then spans them (b held: a^n and
                                 (1 - a^n) / p) and Eq. 25 learns n periods' worth, so the late
                                 sample is not read as a fault. The detection low-pass weighs
                                 each sample alike, whatever its span: it averages the samples'
                                 noise, and a span weighted as n periods would let one sample's
                                 noise through (1 - lp^n, most of it after a long stall)
        """
        self.t_s = t_s
        qd2, qd3 = qd_rad_s
        w = self.w
        if w is None:
            self.w = w = [qd2, qd3]                                # omega(0) = q'(0)
        else:
            # b of Eq. 24 at the previous sample, held over the period.
            p = self._p
            qp2, qp3 = self._qd_prev
            bp2, bp3 = self.beta_hat
            am2, am3 = accel_model_prev_rad_s2
            a, c = self._a, self._c
            if periods != 1:
                a = a ** periods
                c = (1.0 - a) / p
            w[0] = a * w[0] + c * (p * qp2 + am2 + bp2)
            w[1] = a * w[1] + c * (p * qp3 + am3 + bp3)
        e2, e3 = qd2 - w[0], qd3 - w[1]
        bh2, bh3 = self._forward(raw_inputs)
        self._adapt(e2, e3, periods)
        self.beta_hat = (bh2, bh3)
        self.residual = (e2, e3)
        self._qd_prev = (qd2, qd3)
        # Detection statistic: E less its healthy mean at this point of the work cycle (the
        # healthy model error the network has not absorbed repeats with the path), through a
        # first-order low-pass (quantisation noise is the floor that remains).
        state = self.state
        if state is LEARNING and t_s >= self._arm_after_s and self._baseline_complete():
            self.state = state = ARMED
            self.armed_at_s = t_s
            if self._base_n is not None:
                self.rows_without_baseline = self._rows_missing_baseline()
            self.residual_lp = (0.0, 0.0)   # the low-pass starts on the baselined statistic
        d2, d3 = e2, e3
        judged = True
        base_n = self._base_n
        if base_n is not None and 0 <= row < len(base_n):
            n = base_n[row]
            if state is LEARNING:
                if t_s >= self._baseline_from_s:
                    self._base_sum2[row] += e2
                    self._base_sum3[row] += e3
                    base_n[row] = n + 1
                    if n == 0 and row >= self._base_first:
                        self._base_covered += 1
            elif n > 0 and on_reference:
                d2 -= self._base_sum2[row] / n
                d3 -= self._base_sum3[row] / n
            else:
                judged = False              # no healthy mean here (_baseline_complete), or off it
        if base_n is None and not self._judge_plain:
            judged = False                  # no baseline here: the plain statistic is not judged
        f2, f3 = self.residual_lp
        if judged:
            lp = self._lp                   # per sample, not per period (docstring)
            f2, f3 = lp * f2 + (1.0 - lp) * d2, lp * f3 + (1.0 - lp) * d3
            self.residual_lp = (f2, f3)
        # The plain statistic (no healthy mean here) has its own delta.
        d2, d3 = self._delta if base_n is not None else self._delta_plain
        mask = (abs(f2) >= d2) | ((abs(f3) >= d3) << 1)
        if state is ARMED and judged:       # an unjudged sample moves neither statistic nor streak
            self._streak = self._streak + 1 if mask else 0
            if self._streak >= self._debounce:
                self.state = state = ALARM
                self.alarm_time_s = t_s
        return EstimatorOutput(self.residual, self.beta_hat, mask, state, self.alarm_time_s)

    @property
    def delta_now(self) -> tuple[float, float]:
        """The delta the statistic is held against now (baselined or plain)."""
        return self._delta if self._base_n is not None else self._delta_plain

    def declare_fault(self, t_s: float) -> None:
        """Another residual (the momentum observer) declared a fault: latch the alarm here too,
        so that the network learns the fault at ``fault_learning_rate`` for Eq. 27."""
        if self.state is not ALARM:
            self.state = ALARM
            self.alarm_time_s = t_s

    @property
    def theta_norm(self) -> float:
        return float(np.linalg.norm(self.theta))

