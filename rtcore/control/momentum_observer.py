"""Generalized momentum observer: the field's standard fault residual (De Luca & Mattone
2005; Haddadin et al. 2017), beside the paper's NN estimator.

From what the controller knows (the encoder angles q, its velocity estimate q', the
torques the drives applied, its model M, n), per sample k:

    p_k   = M(q_k) q'_k                                            generalized momentum
    p^_k  = p^_(k-1) + n dt (tau - n(q, q') + r1)_(k-1) + (M_k - M_(k-1)) (q'_k + q'_(k-1)) / 2
    r1_k  = K (p_k - p^_k)                                         first order: K / (s + K) tau_ext
    r2_k  = r2_(k-1) + (1 - exp(-K n dt)) (r1_k - r2_(k-1))        second order: K^2 / (s + K)^2 tau_ext

(M' q' over the period as the change of M times the mean velocity: p' = tau - n + M' q',
with n = C q' + g + f the model's bias; n the sample's span in periods.) r estimates the
external (unmodelled) joint torque, N m; the second order is the critically damped case
(K1 = 2K, K2 = K^2) of the second-order observer, which filters the encoder noise twice.

Coulomb friction switches with the sign of the true velocity. The estimate's sign is no
guide near zero (its error is 0.005-0.008 rad/s rms on the 1000-count encoders), the
reference's is: the controller compensates the friction by the reference's sign, so when
the reference reverses the flipped compensation pushes the arm through zero within a
sample (measured: the true and reference signs disagree for 1 sample at each crossing of
the shipped paths). So n takes the Coulomb sign from the reference velocity where the
estimate agrees with it, and from the estimate where that clearly moves the other way (a
saturated drive leaves the reference behind); it is ambiguous for ``ambiguous_samples``
samples from a reference crossing, while the reference is slower than
``ambiguous_speed_rad_s`` (at rest the friction is anywhere between its two levels), and
where the two disagree within the estimate's noise. There n has the midpoint of the two Coulomb levels and u_j their
half-difference as an uncertainty. The threshold knows it (issue 25 item 3): u passes
through the same filter as r (b = K / (s + K) u, twice for the second order), and the
statistic judged is

    excess_j = |r_j| - b_j,   over threshold when excess_j >= delta_j.

On a repeating path (``set_work_cycle``, ``phase_baseline``) the healthy residual repeats with
the path too (what the identified model still misses, the quantisation's pattern): its mean
at each row of the work cycle is averaged over ``baseline_s`` from ``arm_after_s``, and from
then on the statistic is |r_j - mean_j(row)| - f b_j against ``baseline_threshold_nm``, with
f = ``baseline_bound_fraction`` (the mean holds the friction switch as the healthy robot makes
it, at the same row each traversal to within a sample, so less of it is unknown; rows
the baseline did not see are judged on the plain statistic). Elsewhere, and after the
reference is replaced (a replan, a stop), |r_j| - b_j against ``threshold_nm``. Both are
calibrated by ``rtcore calibrate`` (``max_excess_nm``, ``max_baselined_excess_nm``).

Preallocated floats only; a step allocates nothing but its tuple results.
"""

from __future__ import annotations

import math

from rtcore.config import MomentumObserverConfig


class MomentumObserver:
    """One ``step`` per control cycle; ``alarm_time_s`` latches the first crossing once armed."""

    def __init__(self, cfg: MomentumObserverConfig, dt_s: float, model):
        self.cfg = cfg
        self.dt = dt_s
        self.model = model
        (cp2, cn2), (cp3, cn3) = model.coulomb_torques()
        self._mid = (0.5 * (cp2 + cn2), 0.5 * (cp3 + cn3))
        self._half = (0.5 * (cp2 - cn2), 0.5 * (cp3 - cn3))
        self._gain = cfg.gain_1_s
        self._second = cfg.order == 2
        self._amb_speed = cfg.ambiguous_speed_rad_s
        self._amb_samples = cfg.ambiguous_samples
        self._conf_speed = cfg.confident_speed_rad_s
        self._base_bound = cfg.baseline_bound_fraction
        self.threshold_nm = tuple(cfg.threshold_nm)
        self.baseline_threshold_nm = tuple(cfg.baseline_threshold_nm)
        self._base = None
        self.reset()

    def set_work_cycle(self, rows: int | None, first_repeating_row: int = 1) -> None:
        """The reference has ``rows`` rows, of which ``first_repeating_row`` .. rows - 1 repeat
        (None: it does not repeat, or it was replaced): the per-row baseline is learned over
        them, or dropped (a baseline still learning then never arms)."""
        if rows is None or not self.cfg.phase_baseline:
            self._base = None
            self.baselined = False
            return
        # Lists of floats: the step reads one row a cycle (numpy scalar indexing costs more).
        self._base = ([0.0] * rows, [0.0] * rows, [0] * rows)
        self._base_first = first_repeating_row
        self._base_end_s = self.cfg.arm_after_s + self.cfg.baseline_s
        self.baselined = False

    def reset(self) -> None:
        self._p_hat = None
        self._prev = None          # (m11, m12, m22, n2, n3, qd2, qd3, u2, u3) of the last sample
        self._vs_prev = (0.0, 0.0)
        self._since = [0, 0]       # samples since each joint's reference velocity changed sign
        self._r1 = [0.0, 0.0]
        self._r2 = [0.0, 0.0]
        self._b1 = [0.0, 0.0]
        self._b2 = [0.0, 0.0]
        self.residual_nm = (0.0, 0.0)
        self.excess_nm = (0.0, 0.0)
        self.max_excess_nm = [0.0, 0.0]     # plain statistic, from arm_after_s (rtcore calibrate)
        self.max_baselined_excess_nm = [0.0, 0.0]   # baselined statistic, once it is judged
        self.baselined = False              # judging the baselined statistic now
        self.baselined_at_s: float | None = None
        self._delta_last = self.threshold_nm
        self.alarm_time_s: float | None = None
        self.first_over_mask = 0

    def _coulomb_signs(self, vs2: float, vs3: float, v2: float, v3: float, periods: int, on_reference: bool):
        """Each joint's Coulomb sign at this sample, 0.0 where it is unknown (module docstring):
        the reference's where the estimate agrees; the estimate's where it clearly disagrees
        (|q'| >= ``confident_speed_rad_s``: the arm is not following, as when a drive
        saturates); unknown near a reference reversal, below ``ambiguous_speed_rad_s``, and,
        where the two disagree, the arm is off the reference, or the estimate is slower than
        ``ambiguous_speed_rad_s`` too, wherever the estimate is slower than
        ``confident_speed_rad_s``."""
        since, last = self._since, self._vs_prev
        amb, conf = self._amb_speed, self._conf_speed
        out = []
        for j, (v, e) in enumerate(((vs2, v2), (vs3, v3))):
            if (v > 0.0) != (last[j] > 0.0) or (v < 0.0) != (last[j] < 0.0):
                since[j] = 0
            else:
                since[j] += periods
            if (v > 0.0) != (e > 0.0) or not on_reference or abs(e) < amb:
                # Not following the reference, or not clearly (the estimate near rest, as for an
                # arm that a derated drive leaves stuck in its friction).
                out.append(e if abs(e) >= conf else 0.0)
            else:
                out.append(0.0 if abs(v) < amb or since[j] <= self._amb_samples else v)
        self._vs_prev = (vs2, vs3)
        return out[0], out[1]

    def step(self, q, qd, tau_applied_nm, t_s: float, periods: int = 1, vs=None, row: int = -1,
             on_reference: bool = True) -> int:
        """Advance to sample k: ``q``, ``qd`` at k, ``tau_applied_nm`` the torque the drives
        applied since the last sample, ``vs`` the reference velocity at k (the Coulomb
        sign; None: q'), ``row`` the reference's table row (the per-row baseline; -1: none),
        ``on_reference`` whether the arm follows the reference (the loop's velocity band).
        Returns the over-threshold mask (bit j: joint j), 0 before ``arm_after_s`` and while
        the baseline is learned."""
        q2, q3 = q
        v2, v3 = qd
        vs2, vs3 = qd if vs is None else vs
        prev = self._prev
        c2, c3 = self._coulomb_signs(vs2, vs3, v2, v3, periods, on_reference)
        a2, a3 = c2 == 0.0, c3 == 0.0
        # Coulomb by that sign, or (unknown) none here and its midpoint added below.
        m11, m12, m22, n2, n3 = self.model.dynamics_f(q2, q3, v2, v3, c2, c3)
        u2 = u3 = 0.0
        if a2:
            n2 += self._mid[0]
            u2 = self._half[0]
        if a3:
            n3 += self._mid[1]
            u3 = self._half[1]
        p2 = m11 * v2 + m12 * v3
        p3 = m12 * v2 + m22 * v3
        r1, r2, b1, b2 = self._r1, self._r2, self._b1, self._b2
        if prev is None:
            self._p_hat = [p2, p3]
        else:
            pm11, pm12, pm22, pn2, pn3, pv2, pv3, pu2, pu3 = prev
            h = periods * self.dt
            t2, t3 = tau_applied_nm
            w2, w3 = 0.5 * (v2 + pv2), 0.5 * (v3 + pv3)
            d11, d12, d22 = m11 - pm11, m12 - pm12, m22 - pm22
            ph = self._p_hat
            ph[0] += h * (t2 - pn2 + r1[0]) + d11 * w2 + d12 * w3
            ph[1] += h * (t3 - pn3 + r1[1]) + d12 * w2 + d22 * w3
            K = self._gain
            r1[0], r1[1] = K * (p2 - ph[0]), K * (p3 - ph[1])
            c = 1.0 - math.exp(-K * h)
            b1[0] += c * (pu2 - b1[0])
            b1[1] += c * (pu3 - b1[1])
            if self._second:
                r2[0] += c * (r1[0] - r2[0])
                r2[1] += c * (r1[1] - r2[1])
                b2[0] += c * (b1[0] - b2[0])
                b2[1] += c * (b1[1] - b2[1])
        self._prev = (m11, m12, m22, n2, n3, v2, v3, u2, u3)
        r, b = (r2, b2) if self._second else (r1, b1)
        x2, x3 = r[0], r[1]
        e2, e3 = abs(x2) - b[0], abs(x3) - b[1]
        self.residual_nm = (x2, x3)
        self.excess_nm = (e2, e3)
        if t_s < self.cfg.arm_after_s:
            return 0
        _raise_to(self.max_excess_nm, e2, e3)
        d2, d3 = self.threshold_nm
        base = self._base
        if base is not None and on_reference and 0 <= row < len(base[2]):
            s2, s3, n = base
            if not self.baselined:
                if t_s < self._base_end_s or not self._covered():
                    s2[row] += x2
                    s3[row] += x3
                    n[row] += 1
                    return 0        # learning the healthy mean: not judged
                self.baselined = True
                self.baselined_at_s = t_s
            c = n[row]
            if c:
                kb = self._base_bound
                e2 = abs(x2 - s2[row] / c) - kb * b[0]
                e3 = abs(x3 - s3[row] / c) - kb * b[1]
                self.excess_nm = (e2, e3)
                _raise_to(self.max_baselined_excess_nm, e2, e3)
                d2, d3 = self.baseline_threshold_nm
        elif base is None:
            self.baselined = False
        self._delta_last = (d2, d3)
        mask = (e2 >= d2) | ((e3 >= d3) << 1)
        if mask and self.alarm_time_s is None:
            self.alarm_time_s = t_s
            self.first_over_mask = mask
        return mask

    def _covered(self) -> bool:
        """Every repeating row has a healthy mean, but for 1 % of them (rows a missed deadline
        skipped; they are judged on the plain statistic)."""
        n = self._base[2]
        missing = n[self._base_first:].count(0)
        return missing <= 0.01 * (len(n) - self._base_first)

    def ratio(self) -> float:
        """max_j excess_j / delta_j of the last step (the supervisor's evidence)."""
        e2, e3 = self.excess_nm
        d2, d3 = self._delta_last
        return max(e2 / d2, e3 / d3)


def _raise_to(mx: list, e2: float, e3: float) -> None:
    """A running per-joint maximum, in place (branches, not max(): a call fewer per cycle)."""
    if e2 > mx[0]:  # noqa: PLR1730
        mx[0] = e2
    if e3 > mx[1]:  # noqa: PLR1730
        mx[1] = e3
