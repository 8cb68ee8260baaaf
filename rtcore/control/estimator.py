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
(w_k = a w_{k-1} + (1 - a)/p b_{k-1}, a = exp(-p dt)); theta by Euler. The maths is the
compiled kernels of ``rtcore.compiled.estimator`` on this object's preallocated arrays; a
step allocates nothing.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass

import numpy as np

from rtcore.compiled import entry
from rtcore.compiled import estimator as K
from rtcore.config import EstimatorConfig

# Arming after one whole traversal with rows still lacking a healthy mean (missed deadlines
# skipped them while it learned) is allowed while they are at most this share of the work
# cycle: more would leave long stretches of the path unjudged, so arming waits for them.
UNJUDGED_ROWS_MAX_FRACTION = K.UNJUDGED_ROWS_MAX_FRACTION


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
    """Eqs. 22-25 for joints 2 and 3; one ``step`` per control cycle: the kernels of
    ``rtcore.compiled.estimator`` on this object's parameter, state and weight arrays."""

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
        self._n_in = n_in
        self._x = np.ones(n_in + 1)          # inputs, then the bias 1
        self._h = np.ones(H + 1)             # hidden layer, then the bias 1
        self._back = np.zeros(H)
        P = self._params = np.zeros(K.PARAMS)
        P[K.N_IN], P[K.HIDDEN] = n_in, H
        P[K.OFF:K.OFF + n_in] = cfg.input_offset
        P[K.INV:K.INV + n_in] = [1.0 / v for v in cfg.input_scale]
        P[K.POLE] = cfg.filter_pole
        P[K.A] = math.exp(-cfg.filter_pole * dt_s)
        P[K.C] = (1.0 - P[K.A]) / cfg.filter_pole
        P[K.ARM_AFTER], P[K.BASE_FROM], P[K.DEBOUNCE] = cfg.arm_after_s, cfg.baseline_from_s, cfg.debounce_cycles
        self._delta = cfg.threshold_rad_s
        self._delta_plain = cfg.threshold_rad_s if cfg.plain_threshold_rad_s is None else cfg.plain_threshold_rad_s
        P[K.DELTA:K.DELTA + 2] = self._delta
        P[K.DELTA_PLAIN:K.DELTA_PLAIN + 2] = self._delta_plain
        P[K.JUDGE_PLAIN] = float(cfg.judge_without_baseline)
        tf = cfg.detection_filter_s
        P[K.LP] = math.exp(-dt_s / tf) if tf > 0.0 else 0.0
        g_mon = cfg.learning_rate if cfg.monitor_learning_rate is None else cfg.monitor_learning_rate
        g_fault = cfg.learning_rate if cfg.fault_learning_rate is None else cfg.fault_learning_rate
        P[K.GAIN:K.GAIN + 3] = (cfg.learning_rate, g_mon, g_fault)
        P[K.DEAD_ZONE], P[K.RADIUS] = cfg.dead_zone_rad_s, cfg.projection_radius
        P[K.INPUTS] = K.INPUT_MODES.index(cfg.inputs)
        P[K.SIGN_WIDTH], P[K.DT] = cfg.sign_width_rad_s, dt_s
        band = cfg.baseline_band_rad_s
        P[K.BAND] = math.nan if band is None else band
        self._state = np.zeros(K.STATE)
        self._forward_k = functools.partial(entry(K.forward), P, self.theta, self._x, self._h)
        self.reset()

    def _bind(self) -> None:
        """The kernels' leading arguments, after the baseline's arrays changed."""
        args = (self._params, self._state, self.theta, self._base_sum, self._base_n_arr, self._x, self._h, self._back)
        self._step_k = functools.partial(entry(K.step), *args)
        self.cycle = functools.partial(entry(K.cycle), *args)
        """``cycle(model_out, q2, q3, qd2, qd3, ref, tau2, tau3, t_s, row, periods)``: the
        loop's detect step (``rtcore.compiled.estimator.cycle``), returning (E2, E3, beta_hat2,
        beta_hat3, Edet2, Edet3, mask, state, alarm time or nan) as floats."""

    def reset(self) -> None:
        self.theta[:] = self._theta0
        s = self._state
        s[:] = 0.0
        s[K.DET] = K.LEARNING if self.cfg.arm_after_s > 0 else K.ARMED
        s[K.ALARM_T] = math.nan
        s[K.ARMED_T] = math.nan if self.cfg.arm_after_s > 0 else 0.0
        s[K.BASE_TRAVERSED] = math.inf
        self._base_sum, self._base_n_arr = np.zeros((2, 0)), np.zeros(0, dtype=np.int64)
        self._bind()

    # -- the state, as the rest of the controller reads it ---------------------------------
    @property
    def state(self) -> Detection:
        return Detection(int(self._state[K.DET]))

    @property
    def alarm_time_s(self) -> float | None:
        t = float(self._state[K.ALARM_T])
        return None if math.isnan(t) else t

    @property
    def armed_at_s(self) -> float | None:
        t = float(self._state[K.ARMED_T])
        return None if math.isnan(t) else t

    @property
    def w(self) -> list[float] | None:
        """The filter state omega (2,), None before the first sample."""
        return self._state[K.W:K.W + 2].tolist() if self._state[K.W_ON] else None

    @w.setter
    def w(self, value) -> None:
        self._state[K.W:K.W + 2] = value
        self._state[K.W_ON] = 1.0

    @property
    def _streak(self) -> int:
        """Armed samples over delta in a row (the debounce)."""
        return int(self._state[K.STREAK])

    @_streak.setter
    def _streak(self, value: int) -> None:
        self._state[K.STREAK] = value

    @property
    def beta_hat(self) -> tuple[float, float]:
        return tuple(self._state[K.BETA:K.BETA + 2].tolist())

    @beta_hat.setter
    def beta_hat(self, value) -> None:
        self._state[K.BETA:K.BETA + 2] = value

    @property
    def residual(self) -> tuple[float, float]:
        return tuple(self._state[K.RESID:K.RESID + 2].tolist())

    @property
    def residual_lp(self) -> tuple[float, float]:
        """The detection statistic Edet (2,): the low-passed, baselined residual."""
        return tuple(self._state[K.LPF:K.LPF + 2].tolist())

    @residual_lp.setter
    def residual_lp(self, value) -> None:
        self._state[K.LPF:K.LPF + 2] = value

    @property
    def t_s(self) -> float:
        return float(self._state[K.T])

    @property
    def rows_without_baseline(self) -> int:
        """Repeating rows that had no healthy mean at arming."""
        return int(self._state[K.UNJUDGED])

    @property
    def _base_n(self):
        """The per-row baseline's sample counts (rows,), None without a baseline."""
        return self._base_n_arr if self._state[K.BASE_ON] else None

    def set_work_cycle(self, rows: int | None, first_repeating_row: int = 1) -> None:
        """The reference has ``rows`` rows, of which ``first_repeating_row`` .. rows - 1 repeat
        (None: it does not repeat, or it was replaced): the per-row residual baseline is
        learned over them, or dropped. Arming waits until each repeating row has one, or a
        whole traversal has passed with at most ``UNJUDGED_ROWS_MAX_FRACTION`` of the rows
        lacking one (rows that missed deadlines skipped then would otherwise wait for traversals
        that skip others); a row still without one is not judged (on the raw residual it would
        be held against a delta calibrated on the baselined one). Called at start-up, before the
        baseline's time (``baseline_from_s``) begins; an estimator already armed (arm_after_s
        0) keeps no baseline: it would have none to judge by."""
        s = self._state
        if rows is None or not self.cfg.phase_baseline or s[K.DET] != K.LEARNING:
            s[K.BASE_ON] = 0.0
            self._base_sum, self._base_n_arr = np.zeros((2, 0)), np.zeros(0, dtype=np.int64)
            self._bind()
            return
        self._base_sum, self._base_n_arr = np.zeros((2, rows)), np.zeros(rows, dtype=np.int64)
        s[K.BASE_ON], s[K.BASE_COVERED], s[K.BASE_FIRST] = 1.0, 0.0, first_repeating_row
        # The end of the first whole traversal of the repeating rows that the baseline sees
        # (a period later: under a lockstep clock every row is covered first).
        s[K.BASE_TRAVERSED] = (max(self.cfg.baseline_from_s, first_repeating_row * self.dt)
                               + (rows - first_repeating_row + 1) * self.dt)
        self._bind()

    # -- the network --------------------------------------------------------------------
    def _forward(self, raw_inputs) -> tuple[float, float]:
        self._x[:self._n_in] = raw_inputs
        return self._forward_k()

    def output_at_state(self, q, qd, ref, tau_nm=None) -> tuple[float, float]:
        """beta_hat at the state (q, q'), the reference row ``ref`` (q2, q3, q2', q3', q2'', q3'')
        and the delivered torque (needed by the ``q_qd_tau`` inputs only), the inputs formed as
        in the loop's ``cycle``; no adaptation."""
        if tau_nm is None:
            if self.cfg.inputs == "q_qd_tau":
                raise ValueError("the q_qd_tau inputs need the delivered torque")
            tau_nm = (0.0, 0.0)
        return entry(K.output_at_state)(self._params, self.theta, self._x, self._h, float(q[0]), float(q[1]),
                                        float(qd[0]), float(qd[1]), tuple(map(float, ref)),
                                        float(tau_nm[0]), float(tau_nm[1]))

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
        """Eq. 25 at the inputs of the last ``_forward`` (for tests; ``step`` adapts itself)."""
        K.adapt(self._params, self._state, self.theta, self._x, self._h, self._back, e2, e3, periods)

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

        The loop calls ``cycle`` instead: the same kernel, the inputs formed inside it.
        """
        self._x[:self._n_in] = raw_inputs
        e2, e3, b2, b3, _f2, _f3, mask, det, alarm_t = self._step_k(
            qd_rad_s[0], qd_rad_s[1], accel_model_prev_rad_s2[0], accel_model_prev_rad_s2[1], t_s, row, periods,
            on_reference)
        return EstimatorOutput((e2, e3), (b2, b3), int(mask), Detection(int(det)),
                               None if math.isnan(alarm_t) else alarm_t)

    @property
    def delta_now(self) -> tuple[float, float]:
        """The delta the statistic is held against now (baselined or plain)."""
        return self._delta if self._base_n is not None else self._delta_plain

    def declare_fault(self, t_s: float) -> None:
        """Another residual (the momentum observer) declared a fault: latch the alarm here too,
        so that the network learns the fault at ``fault_learning_rate`` for Eq. 27."""
        if self._state[K.DET] != K.ALARM:
            self._state[K.DET] = K.ALARM
            self._state[K.ALARM_T] = t_s

    @property
    def theta_norm(self) -> float:
        return float(np.linalg.norm(self.theta))

