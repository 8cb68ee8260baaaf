"""Joint-space paths q = f(s), s in [0, 1], and trajectories sampled at the control rate.

A path is geometry only (toppra's separation of path and timing); a timing s(t)
makes it a trajectory:

    q(t) = f(s),  q'(t) = f'(s) s',  q''(t) = f''(s) s'^2 + f'(s) s''

``Trajectory`` holds the reference sampled once per control period, so the loop
only indexes a table. As a work cycle it repeats (out and back, as an industrial
robot repeats a task), else it holds its last point at rest.

File format (``--out`` of ``rtcore plan``, read by ``rtcore sim --trajectory``):
CSV, first line ``# rtcore-trajectory v1 {json metadata}``, then a header
``t_s,q2_rad,q3_rad,qd2_rad_s,qd3_rad_s,qdd2_rad_s2,qdd3_rad_s2`` and one row per
control period. The metadata holds at least ``rate_hz``; a planned trajectory adds
``kp``, ``kv``, ``tolerance_rad`` and the planner's figures.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Literal

import numpy as np

from rtcore.schema import ConfigError, spec

FORMAT_TAG = "rtcore-trajectory v1"
COLUMNS = ("t_s", "q2_rad", "q3_rad", "qd2_rad_s", "qd3_rad_s", "qdd2_rad_s2", "qdd3_rad_s2")


class Path:
    """Geometric path f(s) on s in [0, 1]; vectorised: s of shape (N,) -> (N, 2)."""

    def eval(self, s) -> np.ndarray:
        raise NotImplementedError

    def d(self, s) -> np.ndarray:
        raise NotImplementedError

    def dd(self, s) -> np.ndarray:
        raise NotImplementedError


class BumpPath(Path):
    """The paper's test path (Sec. VI): each joint rises by its amplitude and returns,
    f(s) = q0 + A (1 - cos 2 pi s) / 2, starting and ending at rest under any timing."""

    def __init__(self, start_rad, amplitude_rad):
        self.q0 = np.asarray(start_rad, float)
        self.amp = np.asarray(amplitude_rad, float)

    def eval(self, s):
        s = np.atleast_1d(np.asarray(s, float))[:, None]
        return self.q0 + self.amp * (1.0 - np.cos(2 * np.pi * s)) / 2.0

    def d(self, s):
        s = np.atleast_1d(np.asarray(s, float))[:, None]
        return self.amp * np.pi * np.sin(2 * np.pi * s)

    def dd(self, s):
        s = np.atleast_1d(np.asarray(s, float))[:, None]
        return self.amp * 2 * np.pi ** 2 * np.cos(2 * np.pi * s)


class WaypointPath(Path):
    """Cubic spline through joint-space waypoints at chord-length s, zero slope at the ends."""

    def __init__(self, waypoints_rad):
        from scipy.interpolate import CubicSpline

        w = np.asarray(waypoints_rad, float)
        chord = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))]
        if chord[-1] <= 0.0 or np.any(np.diff(chord) <= 0.0):
            raise ValueError("waypoints must be distinct in sequence")
        self._spline = CubicSpline(chord / chord[-1], w, bc_type="clamped")

    def eval(self, s):
        return self._spline(np.atleast_1d(np.asarray(s, float)))

    def d(self, s):
        return self._spline(np.atleast_1d(np.asarray(s, float)), 1)

    def dd(self, s):
        return self._spline(np.atleast_1d(np.asarray(s, float)), 2)


@dataclass(frozen=True)
class PathSpec:
    """The task's path, from the scenario."""

    kind: Literal["bump", "waypoints"] = "bump"
    start_deg: tuple[float, float] = spec((0.0, 0.0), min=-360.0, max=360.0)
    amplitude_deg: tuple[float, float] = spec((20.0, 20.0), min=-180.0, max=180.0)
    waypoints_deg: tuple[tuple[float, float], ...] = ()
    period_s: float = spec(10.0, gt=0.0, doc="nominal (trial) traversal time of the path")
    dwell_s: float = spec(0.0, min=0.0, doc="rest between repetitions of the work cycle")
    repeat: bool = spec(True, doc="repeat the path as a work cycle")

    def _validate(self, file, key):
        where = f"{key}.waypoints_deg" if key else "waypoints_deg"
        if self.kind != "waypoints":
            return
        if len(self.waypoints_deg) < 2:
            raise ConfigError(file, where, "a waypoint path needs at least 2 points")
        if not np.all(np.abs(np.asarray(self.waypoints_deg, float)) <= 360.0):
            raise ConfigError(file, where, "every angle must be finite and within +-360 deg")
        try:
            self.build()
        except ValueError as exc:       # e.g. two points in a row the same
            raise ConfigError(file, where, str(exc)) from None

    def build(self) -> Path:
        if self.kind == "bump":
            return BumpPath(np.radians(self.start_deg), np.radians(self.amplitude_deg))
        return WaypointPath(np.radians(self.waypoints_deg))

    @property
    def start_rad(self) -> tuple[float, float]:
        q = self.build().eval(0.0)[0]
        return float(q[0]), float(q[1])


class Trajectory:
    """A reference sampled at the control rate: arrays of shape (N, 2) for q, q', q''."""

    def __init__(self, rate_hz: float, q, qd, qdd, *, repeat: bool = False, dwell_s: float = 0.0,
                 metadata: dict | None = None, s=None, loop_start: int = 0):
        self.rate_hz = float(rate_hz)
        q, qd, qdd = (np.ascontiguousarray(a, float) for a in (q, qd, qdd))
        if not (q.shape == qd.shape == qdd.shape and q.ndim == 2 and q.shape[1] == 2 and len(q) >= 2):
            raise ValueError("q, qd, qdd must all have shape (N >= 2, 2)")
        n_dwell = round(dwell_s * rate_hz)
        if s is not None:
            s = np.asarray(s, float)
            if s.shape != (len(q),):
                raise ValueError("s must have one value per row")
        if n_dwell:
            q = np.vstack([q, np.repeat(q[-1:], n_dwell, axis=0)])
            qd = np.vstack([qd, np.zeros((n_dwell, 2))])
            qdd = np.vstack([qdd, np.zeros((n_dwell, 2))])
            if s is not None:
                s = np.r_[s, np.full(n_dwell, s[-1])]
        if not 0 <= loop_start < len(q) - 1:
            raise ValueError("loop_start must index a row before the last")
        self.q, self.qd, self.qdd = q, qd, qdd
        self.s = s                          # path parameter per row, when known
        self.repeat = repeat
        self.loop_start = loop_start        # repetition restarts after this row (its twin is the last)
        self.metadata = dict(metadata or {})
        # Rows as tuples of floats: the loop's reference task indexes them without numpy.
        # One (N, 6) table: a row is one tolist() (~0.4 us), and the object pickles as arrays,
        # so a replanned trajectory crosses a pipe and is swapped in within microseconds.
        self._table = np.ascontiguousarray(np.hstack([q, qd, qdd]))
        self._n = len(self._table)
        self._rest = (float(q[-1, 0]), float(q[-1, 1]), 0.0, 0.0, 0.0, 0.0)
        self._rows = [None] * self._n

    # Each row becomes a tuple the first time it is asked for, and is then indexed without
    # numpy: a work cycle repeats its rows, and a numpy index and tolist() after the loop's
    # idle time cost ~7 us against ~3 (rtcore.tools.idle_cost's way). Built lazily, not here nor
    # when unpickled: a replanned trajectory is unpickled in the control thread at its swap.
    def __getstate__(self):
        state = self.__dict__.copy()
        del state["_rows"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._rows = [None] * self._n

    @property
    def samples(self) -> int:
        return self._n

    @property
    def cycle_s(self) -> float:
        """Duration of one repetition of the work cycle (the whole table if it does not repeat)."""
        return (self.samples - 1 - self.loop_start) / self.rate_hz

    @property
    def duration_s(self) -> float:
        """Duration of one traversal (rows - 1 periods)."""
        return (self.samples - 1) / self.rate_hz

    def lookup(self, k: int) -> tuple[int, tuple[float, ...]]:
        """(i, row) at cycle k: the table row i in force (the work cycle wrapped; past the end
        of a single traversal, len(rows) - 1) and (q2, q3, qd2, qd3, qdd2, qdd3) there (past
        that end, the rest row: the last angles, zero velocity and acceleration)."""
        n = self._n
        if k < n:
            i = k
        elif self.repeat:
            # The last row of a traversal equals the first of the next: skip it when wrapping.
            ls = self.loop_start
            i = ls + 1 + (k - n) % (n - 1 - ls)
        else:
            return n - 1, self._rest
        r = self._rows[i]
        if r is None:
            r = self._rows[i] = tuple(self._table[i].tolist())
        return i, r

    def row(self, k: int) -> tuple[float, ...]:
        """(q2, q3, qd2, qd3, qdd2, qdd3) at cycle k (``lookup``)."""
        return self.lookup(k)[1]

    def index(self, k: int) -> int:
        """The table row in force at cycle k (``lookup``)."""
        return self.lookup(k)[0]

    def nearest_row(self, q_rad, qd_rad_s, rows: int | None = None, horizon_s: float = 0.02) -> int:
        """The row among the first ``rows`` closest to the state (q, q'): distance in angle,
        plus the velocity difference times ``horizon_s`` (so that the two sides of a turning
        point, equal in angle, are told apart by the direction of motion)."""
        n = rows or len(self.q)
        dq = self.q[:n] - np.asarray(q_rad, float)
        dv = (self.qd[:n] - np.asarray(qd_rad_s, float)) * horizon_s
        return int(np.argmin((dq ** 2).sum(axis=1) + (dv ** 2).sum(axis=1)))

    @classmethod
    def then_repeat(cls, prefix: Trajectory, cycle: Trajectory) -> Trajectory:
        """``prefix`` once, then ``cycle`` as a work cycle (the prefix must end where it starts)."""
        if abs(prefix.rate_hz - cycle.rate_hz) > 1e-9:
            raise ValueError("both parts must have the same rate")
        gap = np.abs(prefix.q[-1] - cycle.q[0]).max()
        if gap > 1e-9:
            raise ValueError(f"the prefix ends {gap:.3g} rad away from the cycle's start")
        s = None if prefix.s is None or cycle.s is None else np.r_[prefix.s, cycle.s[1:]]
        return cls(prefix.rate_hz, np.vstack([prefix.q, cycle.q[1:]]), np.vstack([prefix.qd, cycle.qd[1:]]),
                   np.vstack([prefix.qdd, cycle.qdd[1:]]), repeat=True, s=s,
                   loop_start=len(prefix.q) - 1, metadata=dict(cycle.metadata))

    def sample_range(self, cycles: int) -> np.ndarray:
        """(cycles, 6) array of row(k), for analysis and plots."""
        return np.array([self.row(k) for k in range(cycles)])

    @classmethod
    def from_timing(cls, path: Path, rate_hz: float, s, sd, sdd, **kw) -> Trajectory:
        """From a timing s(t) sampled at the control rate (arrays of shape (N,))."""
        s, sd, sdd = (np.asarray(a, float) for a in (s, sd, sdd))
        fs, fd, fdd = path.eval(s), path.d(s), path.dd(s)
        return cls(rate_hz, fs, fd * sd[:, None], fdd * (sd ** 2)[:, None] + fd * sdd[:, None], s=s, **kw)

    @classmethod
    def nominal(cls, path: Path, rate_hz: float, period_s: float, **kw) -> Trajectory:
        """The trial timing s = t / T (the paper's 10 s traversal)."""
        n = round(period_s * rate_hz) + 1
        t = np.arange(n) / rate_hz
        return cls.from_timing(path, rate_hz, t / period_s, np.full(n, 1.0 / period_s), np.zeros(n), **kw)

    # -- file format --------------------------------------------------------------------
    def save(self, path: str | FsPath) -> None:
        meta = dict(self.metadata, rate_hz=self.rate_hz, repeat=self.repeat)
        t = np.arange(self.samples) / self.rate_hz
        data = np.column_stack([t, self.q, self.qd, self.qdd])
        with open(path, "w") as fh:
            fh.write(f"# {FORMAT_TAG} {json.dumps(meta, sort_keys=True)}\n")
            fh.write(",".join(COLUMNS) + "\n")
            np.savetxt(fh, data, delimiter=",", fmt="%.17g")

    @classmethod
    def load(cls, path: str | FsPath) -> Trajectory:
        path = FsPath(path)
        try:
            with open(path) as fh:
                first = fh.readline()
                header = fh.readline().strip()
                if not first.startswith(f"# {FORMAT_TAG}"):
                    raise ConfigError(path, "", f"not an rtcore trajectory (first line must start with '# {FORMAT_TAG}')")
                meta = json.loads(first[len(f"# {FORMAT_TAG}"):].strip() or "{}")
                if tuple(header.split(",")) != COLUMNS:
                    raise ConfigError(path, "", f"header must be {','.join(COLUMNS)}")
                data = np.loadtxt(fh, delimiter=",", ndmin=2)
        except FileNotFoundError:
            raise ConfigError(path, "", "file not found") from None
        except OSError as exc:
            raise ConfigError(path, "", f"cannot read: {exc.strerror}") from None
        except (ValueError, json.JSONDecodeError) as exc:   # UnicodeDecodeError too
            raise ConfigError(path, "", f"malformed trajectory file: {exc}") from None
        if data.shape[1] != len(COLUMNS) or len(data) < 2 or not np.all(np.isfinite(data)):
            raise ConfigError(path, "", "expected >= 2 finite rows of 7 columns")
        rate = meta.get("rate_hz", 0) if isinstance(meta, dict) else None
        if not isinstance(meta, dict) or isinstance(rate, bool) or not isinstance(rate, (int, float)):
            raise ConfigError(path, "rate_hz", "the first line's metadata must be a JSON object with a number rate_hz")
        rate = float(rate)
        if not math.isfinite(rate) or rate <= 0 or not math.isclose(data[1, 0] - data[0, 0], 1.0 / rate, rel_tol=1e-6):
            raise ConfigError(path, "rate_hz", "metadata rate_hz does not match the t_s column")
        return cls(rate, data[:, 1:3], data[:, 3:5], data[:, 5:7], repeat=bool(meta.get("repeat", False)),
                   metadata=meta)


def stop_trajectory(q_rad, qd_rad_s, decel_rad_s2, rate_hz: float) -> Trajectory:
    """From the state (q, q') to rest: every joint decelerates uniformly so that both stop
    together, none faster than its ``decel_rad_s2``; then the rest position, which ``lookup``
    holds past the table's end. A controlled stop's reference (IEC 60204-1 category 1): the
    arm leaves its path by the chord of the last stretch, not by an overshoot of the held point.
    At least 2 rows, shape (N, 2) each."""
    q0 = np.asarray(q_rad, float)
    v0 = np.asarray(qd_rad_s, float)
    t_stop = float(np.max(np.abs(v0) / np.asarray(decel_rad_s2, float)))
    n = max(math.ceil(t_stop * rate_hz - 1e-9), 1) + 1
    t = (np.arange(n) / rate_hz)[:, None]
    a = -v0 / ((n - 1) / rate_hz)
    q = q0 + v0 * t + 0.5 * a * t * t
    qd = v0 + a * t
    qd[-1] = 0.0
    qdd = np.repeat(a[None, :], n, axis=0)
    qdd[-1] = 0.0
    return Trajectory(rate_hz, q, qd, qdd, metadata={"stop_from_rad": q0.tolist(), "stop_s": (n - 1) / rate_hz})


def _hermite(table_q, table_qd, rate_hz: float, phi):
    """q and q' at fractional rows ``phi`` (shape (M,)) of a table sampled at ``rate_hz``:
    the cubic Hermite interpolant of q through its rows with slopes q' (O(h^4) in q,
    O(h^3) in q'). Shapes (M, 2) each."""
    n = len(table_q)
    i = np.clip(np.floor(phi).astype(int), 0, n - 2)
    u = (phi - i)[:, None]
    h = 1.0 / rate_hz
    p0, p1 = table_q[i], table_q[i + 1]
    m0, m1 = table_qd[i] * h, table_qd[i + 1] * h
    u2, u3 = u * u, u * u * u
    q = (2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * m0 + (-2 * u3 + 3 * u2) * p1 + (u3 - u2) * m1
    dq = (6 * u2 - 6 * u) * p0 + (3 * u2 - 4 * u + 1) * m0 + (-6 * u2 + 6 * u) * p1 + (3 * u2 - 2 * u) * m1
    return q, dq * rate_hz


def time_scaled(traj: Trajectory, k: int, factor: float, ramp_s: float) -> Trajectory:
    """``traj`` from its cycle k on, slowed to ``factor`` (0 < factor <= 1) of its speed: time
    scaling t -> phi(t) with phi' = lambda(t), lambda moving from 1 to ``factor`` over ``ramp_s``
    (a smoothstep, so the reference's velocity stays continuous), until the end of the
    traversal in progress; then, if ``traj`` repeats, its work cycle at ``factor`` throughout.

        q(t) = q_old(phi),  q'(t) = lambda q_old'(phi),  q''(t) = lambda^2 q_old'' + lambda' q_old'

    q and q' are interpolated between the table's rows (``_hermite``); q'' is, as in
    ``rtcore.planning.topp.reference_rows``, the mean over the period that starts at the row.
    The geometry is the old one exactly; the metadata's ``slowdown`` is the speed relative to
    the plan before any time scaling. Pure: call it off the control thread."""
    if not 0.0 < factor <= 1.0:
        raise ValueError(f"slowdown factor {factor} must lie in (0, 1]")
    rate = traj.rate_hz
    n, ls = traj.samples, traj.loop_start
    end = float(n - 1)
    i0 = traj.index(k)
    ramp_n = max(1, round(ramp_s * rate))
    steps = math.ceil((end - i0) / factor) + ramp_n + 2
    x = np.minimum(np.arange(steps + 1) / ramp_n, 1.0)
    lam = 1.0 + (factor - 1.0) * x * x * (3.0 - 2.0 * x)
    phi = i0 + np.r_[0.0, np.cumsum(0.5 * (lam[1:] + lam[:-1]))]
    last = int(np.searchsorted(phi, end))           # the first row at or past the traversal's end
    phi, lam = phi[: last + 1].copy(), lam[: last + 1].copy()
    phi[-1] = end
    if len(phi) < 2:
        phi, lam = np.r_[phi, end], np.r_[lam, lam[-1]]
    meta = dict(traj.metadata, slowdown=float(traj.metadata.get("slowdown", 1.0)) * factor,
                slowed_from_row=int(i0))

    def rows(phi, lam, wrap):
        q, qd_old = _hermite(traj.q, traj.qd, rate, phi)
        qd = qd_old * lam[:, None]
        qdd = np.empty_like(qd)
        qdd[:-1] = np.diff(qd, axis=0) * rate
        qdd[-1] = qdd[0] if wrap else traj.qdd[int(phi[-1])] * lam[-1] ** 2
        s = None if traj.s is None else np.interp(phi, np.arange(n), traj.s)
        return q, qd, qdd, s

    q, qd, qdd, s = rows(phi, lam, wrap=False)
    if not traj.repeat:
        return Trajectory(rate, q, qd, qdd, s=s, metadata=meta)
    m = max(2, math.ceil((end - ls) / factor - 1e-9))
    phi_c = ls + np.arange(m + 1) * ((end - ls) / m)
    lam_c = np.full(m + 1, (end - ls) / m)
    cq, cqd, cqdd, cs = rows(phi_c, lam_c, wrap=True)
    qdd[-1] = (cqd[1] - qd[-1]) * rate          # the junction's mean, into the cycle's first period
    prefix = Trajectory(rate, q, qd, qdd, s=s, metadata=meta)
    cycle = Trajectory(rate, cq, cqd, cqdd, s=cs, repeat=True, metadata=meta)
    return Trajectory.then_repeat(prefix, cycle)
