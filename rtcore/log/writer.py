"""The writer process: drains the rings, encodes the messages (ROS 2 CDR, rtcore.log.schemas)
and writes the MCAP file in zstd chunks through the Foxglove SDK's native writer, and serves
them live (rtcore.log.live) when asked, so neither a chunk flush, a client nor the writer's
Python work stalls the loop.
"""

from __future__ import annotations

import json
import math
import pickle
import sys
import time
from dataclasses import dataclass

import numpy as np

from rtcore import jsonout
from rtcore.log.ring import (
    _CLOSED,
    _DROPPED,
    _EPOCH,
    _EPOCH_SET,
    _LIVE_CLIENTS,
    _LIVE_DROPPED,
    _LIVE_PORT,
    _LIVE_SENT,
    _READY,
    ShmRing,
)
from rtcore.log.schemas import (
    CAN_MSGDEF,
    CAN_TYPE,
    CYCLE_TYPE,
    EVENT_MSGDEF,
    EVENT_TYPE,
    JOINT_STATE_MSGDEF,
    JOINT_STATE_TYPE,
    LOCKSTEP_EPOCH_NS,
    META_RUN,
    META_SUMMARY,
    TIMING_MSGDEF,
    TIMING_TYPE,
    TOPIC_CAN,
    TOPIC_CYCLE,
    TOPIC_EVENTS,
    TOPIC_JOINT_STATES,
    TOPIC_TIMING,
    CycleCdr,
    encode_event,
    encode_frames,
    encode_timing,
)
from rtcore.log.summary import _MODE_NAMES, RunSummary, SummarySpec, TaskTiming, _pct
from rtcore.runtime.timing import Histogram
from rtcore.schema import spec


# -- the writer process ------------------------------------------------------------------------
@dataclass(frozen=True)
class LogConfig:
    """How the recorder buffers and writes: ring sizes, chunk size, polling (the recorder's
    own settings, not a section of config/rtcore.yaml)."""

    ring_rows: int = spec(16384, min=64, doc="per-cycle rows buffered between loop and writer")
    ring_events: int = spec(256, min=16, doc="events buffered (JSON, <= event_bytes each)")
    ring_frames: int = spec(65536, min=64, doc="CAN frames buffered")
    event_bytes: int = spec(8192, min=128, max=65536, doc="largest event, bytes of JSON")
    chunk_bytes: int = spec(262144, min=4096, doc="MCAP chunk size before zstd, bytes")
    timing_interval_s: float = spec(1.0, gt=0.0, doc="one /rtcore/timing message per interval")
    joint_states: bool = spec(True, doc="also write /joint_states (sensor_msgs/JointState)")
    joint_states_hz: float = spec(100.0, gt=0.0, doc="/joint_states rate (every cycle at or above the control rate; "
                                                     "/rtcore/cycle has every cycle's values)")
    poll_ms: float = spec(50.0, gt=0.0, doc="writer process: sleep between drains unless more was pending than one "
                                           "drain took (the live view's update interval)")


@dataclass
class WriterSpec:
    path: str
    columns: tuple
    task_names: tuple
    rows: tuple
    events: tuple
    frames: tuple
    log: dict
    metadata: dict
    attachments: list
    scenario_faults: list
    rate_hz: float
    live: tuple | None = None       # (host, port) of the live view, or None


# The writer process's exit codes the recorder names.
EXIT_OPEN_FAILED, EXIT_LIVE_FAILED = 3, 4




def run_epoch_ns(lockstep: bool) -> int:
    """Unix ns of loop time 0: the fixed ``LOCKSTEP_EPOCH_NS`` under a lockstep clock (the log
    stays reproducible), else now (taken just before the executive's first release)."""
    return LOCKSTEP_EPOCH_NS if lockstep else time.time_ns()


def _control_config(metadata: dict) -> dict:
    """The ``control`` section of the run's resolved config (rtcore.config metadata), or {}."""
    import yaml

    from rtcore.log.schemas import META_CONFIG

    try:
        return (yaml.safe_load(metadata.get(META_CONFIG, {}).get("yaml") or "") or {}).get("control") or {}
    except yaml.YAMLError:
        return {}


def _ros2_schema(foxglove, name: str, msgdef: str):
    return foxglove.Schema(name=name, encoding="ros2msg", data=msgdef.encode())


class LogWriter:
    """Encodes rows, events, frames and timing windows as ROS 2 messages (CDR) into an MCAP file
    through the Foxglove SDK's native writer, and hands the same messages to a live server
    (the writer process's work, also used directly by the synthetic benchmark).

    ``path`` None: no file (a live view only). ``epoch_ns``: Unix ns of loop time 0 (None:
    ``run_epoch_ns``; the writer process takes the recorder's from the ring). Log time of a
    cycle: epoch + its loop time ``t_s``; of an event: that of the cycle it follows; of a CAN
    frame: epoch + its stamp less the stamps' offset from loop time (the first row's
    ``stamp_ns - t_s``), so frames and cycles share one time base."""

    def __init__(self, path, columns, task_names, *, log: LogConfig = LogConfig(), metadata=None,
                 attachments=(), scenario_faults=(), rate_hz: float = 1000.0, epoch_ns: int | None = None,
                 live=None):
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.columns = tuple(columns)
        self.ix = {c: i for i, c in enumerate(self.columns)}
        self.task_names = tuple(task_names)
        self.log = log
        self.period_s = 1.0 / rate_hz
        lockstep = (metadata or {}).get(META_RUN, {}).get("lossless") == "true"
        self.lockstep = lockstep
        self.epoch_ns = run_epoch_ns(lockstep) if epoch_ns is None else int(epoch_ns)
        self._stamp_offset_ns: int | None = None      # stamp_ns - loop time, from the first row
        self._ctx = foxglove.Context()
        self.mcap = None
        if path is not None:
            # compression_threads 0: zstd on this thread, not on every core the controller shares.
            self.mcap = foxglove.open_mcap(str(path), allow_overwrite=True, context=self._ctx, writer_options=MCAPWriteOptions(
                compression=MCAPCompression.Zstd, chunk_size=log.chunk_bytes, compression_threads=0, profile="ros2"))
        self.live = live
        ctl = _control_config(metadata or {})
        self._cycle = CycleCdr(self.columns, joint_states=log.joint_states,
                               tolerance_rad=ctl.get("tolerance_rad") or (math.nan, math.nan),
                               torque_limit_nm=ctl.get("torque_limit_nm") or (math.nan, math.nan))

        def channel(topic, type_name, msgdef):
            ch = foxglove.Channel(topic, schema=_ros2_schema(foxglove, type_name, msgdef), message_encoding="cdr",
                                  context=self._ctx)
            if live is not None:
                live.advertise(topic, type_name, msgdef)
            return ch.base.log

        self._log_cycle = channel(TOPIC_CYCLE, CYCLE_TYPE, self._cycle.msgdef)
        self._log_joints = None
        self._joints_every = max(1, round(rate_hz / log.joint_states_hz))
        if self._cycle._pack_joints is not None:
            self._log_joints = channel(TOPIC_JOINT_STATES, JOINT_STATE_TYPE, JOINT_STATE_MSGDEF)
        self._log_events = channel(TOPIC_EVENTS, EVENT_TYPE, EVENT_MSGDEF)
        self._log_timing = channel(TOPIC_TIMING, TIMING_TYPE, TIMING_MSGDEF)
        self._channel = channel
        self._log_can = None
        if self.mcap is not None:
            for name, data in (metadata or {}).items():
                self.mcap.write_metadata(name, {k: str(v) for k, v in data.items()})
            for name, media, data in attachments:
                self.mcap.attach(log_time=self.epoch_ns, create_time=self.epoch_ns, name=name, media_type=media,
                                 data=bytes(data))
        # The figures are computed against the spec the recorder wrote into rtcore.run (the
        # one rtcore sim's report uses), or what the metadata says for a log without it.
        spec = SummarySpec.from_metadata(metadata or {}, self.task_names, faults=list(scenario_faults),
                                         period_s=self.period_s, lockstep=lockstep)
        self.summary = RunSummary(self.columns, self.task_names, scenario_faults, self.period_s,
                                  lockstep=lockstep, spec=spec)
        self._last_log_ns = self.epoch_ns
        self._last_seq = 0
        self._last_stamp = 0
        self._window = self._new_window(None)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []   # rows (and log times) not yet in the figures
        self._pending_rows = 0
        self.messages = 0

    def _publish(self, log_fn, topic: str, log_ns, datas) -> None:
        for t, d in zip(log_ns.tolist() if isinstance(log_ns, np.ndarray) else log_ns, datas):
            log_fn(d, t)
        if self.live is not None:
            self.live.publish(topic, log_ns, datas)
        self.messages += len(datas)

    def log_time_ns(self, t_s: float) -> int:
        return self.epoch_ns + round(t_s * 1e9)

    # -- rows -----------------------------------------------------------------------------------
    def _new_window(self, t0):
        # The window's timing table folds the rows' attribution (rtcore.log.summary): the same
        # definition as the run's; a lagged task's time (record) counts in the window of the
        # row that reports it, one row after its cycle.
        return {"t0": t0, "cycles": 0, "wake": Histogram(), "timing": TaskTiming(self.summary.spec.tasks),
                "missing": 0, "last_seq": None}

    def write_rows(self, rows: np.ndarray) -> None:
        """The rows' messages now; their figures, transitions and timing windows in chunks."""
        if len(rows) == 0:
            return
        self._pending.append((rows, self._write_rows(rows)))
        self._pending_rows += len(rows)
        if self._pending_rows >= self.FIGURE_CHUNK:
            self._fold_pending()

    # The run's figures, the transitions and the timing windows are folded in chunks of at
    # least this many rows: at 1 kHz a drain brings ~50, and their numpy work costs per call.
    FIGURE_CHUNK = 1024

    def _write_rows(self, rows: np.ndarray) -> np.ndarray:
        """The rows' messages; returns each row's log time (Unix ns)."""
        ix = self.ix
        t_s = rows[:, ix["t_s"]]
        log_ns = self.epoch_ns + np.rint(np.nan_to_num(t_s) * 1e9).astype(np.int64)
        if self._stamp_offset_ns is None:
            stamp0 = rows[0, ix["stamp_ns"]]
            self._stamp_offset_ns = int(stamp0) - int(log_ns[0] - self.epoch_ns) if np.isfinite(stamp0) else 0
        self._last_log_ns = int(log_ns[-1])
        last = rows[-1]
        self._last_seq = int(last[ix["seq"]])
        if np.isfinite(last[ix["stamp_ns"]]):
            self._last_stamp = int(last[ix["stamp_ns"]])
        if self._log_joints is None:
            self._publish(self._log_cycle, TOPIC_CYCLE, log_ns, self._cycle.encode(rows, log_ns)[0])
            return log_ns
        # JointState every joint_states_every-th cycle (by seq), right after its cycle: zstd
        # finds its values in the cycle just before.
        with_joints = rows[:, ix["seq"]] % self._joints_every == 0
        cycles, joints = self._cycle.encode(rows, log_ns, with_joints)
        log_cycle, log_joints = self._log_cycle, self._log_joints
        it = iter(joints)
        for t, c, j in zip(log_ns.tolist(), cycles, with_joints.tolist()):
            log_cycle(c, t)
            if j:
                log_joints(next(it), t)
        self.messages += len(cycles) + len(joints)
        if self.live is not None:
            self.live.publish(TOPIC_CYCLE, log_ns, cycles)
            self.live.publish(TOPIC_JOINT_STATES, log_ns[with_joints], joints)
        return log_ns

    def _fold_pending(self) -> None:
        """The pending rows into the run's figures, the transitions (as events derived from the
        record) and the per-interval timing windows."""
        if not self._pending:
            return
        rows = self._pending[0][0] if len(self._pending) == 1 else np.concatenate([p[0] for p in self._pending])
        log_times = np.concatenate([p[1] for p in self._pending])
        self._pending, self._pending_rows = [], 0
        sm = self.summary
        before = (len(sm.alarms), len(sm.modes), len(sm.decisions))
        sm.add_log_rows(rows)
        for kind, lst, n0 in (("alarm", sm.alarms, before[0]), ("mode", sm.modes, before[1]),
                              ("decision", sm.decisions, before[2])):
            for tr in lst[n0:]:
                ev = dict(tr, kind=kind, source="record")
                if kind == "mode":
                    ev["mode_name"] = _MODE_NAMES.get(tr["mode"], str(tr["mode"]))
                self.write_event(ev, tr["cycle"], tr["stamp_ns"], count=False, log_ns=self.log_time_ns(tr["t_s"]))
        att = sm.figures.add_rows(rows)
        ix = self.ix
        seq, t = rows[:, ix["seq"]], rows[:, ix["t_s"]]
        wake = rows[:, ix["wake_latency_us"]] if "wake_latency_us" in ix and not self.lockstep else None
        interval = self.log.timing_interval_s
        n = len(rows)
        lo = 0                       # first row of this chunk in the current window
        while lo < n:
            win = self._window
            if win["t0"] is None:
                win["t0"] = float(t[lo])
            # The window ends at the first row an interval (of loop time) after its start; the
            # row that opened it (t - t0 = 0) never ends it.
            after = np.flatnonzero(t[lo:] - win["t0"] >= interval - 1e-9)
            end = lo + int(after[0]) if len(after) else n
            if end > lo:
                seg = slice(lo, end)
                prev = win["last_seq"]
                d = np.diff(seq[seg] if prev is None else np.concatenate([[prev], seq[seg]]))
                win["missing"] += int(np.sum(d[d > 1] - 1))
                win["last_seq"] = int(seq[end - 1])
                win["cycles"] += end - lo
                win["t_end"] = float(t[end - 1])
                if wake is not None:
                    w = wake[seg]
                    win["wake"].add_many_ns(np.rint(w[~np.isnan(w)] * 1000.0).astype(np.int64))
                win["timing"].fold(att, lo, end)
            if end < n:
                self._emit_window(win, int(log_times[end]))
                self._window = self._new_window(float(t[end]))
            lo = end

    def _emit_window(self, win, log_time) -> None:
        if not win["cycles"]:
            return
        tm = win["timing"]
        msg = {"t_s": win["t0"], "window_s": win.get("t_end", win["t0"]) - win["t0"] + self.period_s,
               "cycles": win["cycles"], "wake_latency_us": _pct(win["wake"]),
               "tasks": {t: _pct(h) for t, h in tm.hist.items()}, "overruns": dict(tm.overruns),
               "overrun_cycles": tm.overrun_cycles, "missing_records": win["missing"]}
        self._publish(self._log_timing, TOPIC_TIMING, [log_time], [encode_timing(msg, log_time)])

    # -- events and frames ------------------------------------------------------------------------
    def write_event(self, ev: dict, cycle: int, stamp_ns: int | None = None, *, count: bool = True,
                    log_ns: int | None = None) -> None:
        """One event, logged at ``log_ns`` (default: the log time of the last cycle written)."""
        ev = dict(ev)
        ev.setdefault("cycle", int(cycle) if cycle >= 0 else self._last_seq)
        ev["stamp_ns"] = int(ev.get("stamp_ns", stamp_ns if stamp_ns is not None else self._last_stamp))
        ev.setdefault("t_s", ev["cycle"] * self.period_s)
        ev = jsonout.json_safe(ev)
        if count:
            self.summary.add_event(ev)
        t = self._last_log_ns if log_ns is None else int(log_ns)
        self._publish(self._log_events, TOPIC_EVENTS, [t], [encode_event(ev, t)])

    def write_frames(self, frames: np.ndarray) -> None:
        if len(frames) == 0:
            return
        if self._log_can is None:
            self._log_can = self._channel(TOPIC_CAN, CAN_TYPE, CAN_MSGDEF)
        offset = self._stamp_offset_ns or 0
        log_ns = self.epoch_ns + frames["stamp_ns"].astype(np.int64) - offset
        self._publish(self._log_can, TOPIC_CAN, log_ns, encode_frames(frames, log_ns))

    def finish(self, extra_summary: dict | None = None) -> dict:
        self._fold_pending()
        last = self.summary.finish()        # the last cycle's record time, from run_end
        if last is not None:
            self._window["timing"].fold(last)
        self._emit_window(self._window, self._last_log_ns)
        result = self.summary.result(**(extra_summary or {}))
        result["epoch_ns"] = self.epoch_ns
        if self.mcap is not None:
            self.mcap.write_metadata(META_SUMMARY, {"json": jsonout.dumps(result)})
            self.mcap.close()
        return result


def _writer_entry() -> None:
    """Entry point of the writer process: its WriterSpec arrives pickled on stdin."""
    spec = WriterSpec(**pickle.loads(sys.stdin.buffer.read()))
    _writer_main(spec)


def _writer_main(spec: WriterSpec) -> None:
    """The writer process: drain the rings into a LogWriter until the recorder closes.

    Events are held until the rows before them are written, so that an event lands after
    the cycle it follows and takes that cycle's stamp."""
    cpu0, wall0 = time.process_time(), time.monotonic()
    rows_ring = ShmRing.attach(spec.rows)
    ev_ring = ShmRing.attach(spec.events)
    fr_ring = ShmRing.attach(spec.frames)
    log = LogConfig(**spec.log)
    live = None
    if spec.live is not None:
        from rtcore.log.live import LiveServer

        live = LiveServer(*spec.live)
        try:
            live.start()
        except OSError as exc:
            print(f"rtcore mcap writer: --live {spec.live[0]}:{spec.live[1]}: cannot listen: {exc.strerror}",
                  file=sys.stderr)
            sys.exit(EXIT_LIVE_FAILED)
    try:
        lw = LogWriter(spec.path, spec.columns, spec.task_names, log=log, metadata=spec.metadata,
                       attachments=spec.attachments, scenario_faults=spec.scenario_faults, rate_hz=spec.rate_hz,
                       live=live)
    except Exception as exc:  # noqa: BLE001  (any failure to open: the parent sees the exit code)
        print(f"rtcore mcap writer: {spec.path}: {exc}", file=sys.stderr)
        sys.exit(EXIT_OPEN_FAILED)
    if live is not None:
        rows_ring.ctl[_LIVE_PORT] = live.port

    def report_live() -> None:
        if live is not None:
            st = live.stats()
            rows_ring.ctl[_LIVE_CLIENTS], rows_ring.ctl[_LIVE_SENT], rows_ring.ctl[_LIVE_DROPPED] = \
                st["clients"], st["sent"], st["dropped"]

    rows_ring.ctl[_READY] = 1
    poll = log.poll_ms / 1000.0
    rows_seen = 0
    held: list[tuple[int, int, dict]] = []     # (after_row, cycle, event)
    reported_drops = 0
    batch = max(256, min(4096, log.ring_rows // 4))

    def write_until(limit: int) -> None:
        nonlocal held
        keep = []
        for after, cycle, ev in held:
            if after <= limit:
                lw.write_event(ev, cycle)
            else:
                keep.append((after, cycle, ev))
        held = keep

    while True:
        closed = rows_ring.ctl[_CLOSED]
        # Events first: those drained now were put before any row drained after them.
        for e in ev_ring.drain(256):
            try:
                ev = json.loads(bytes(e["text"][: int(e["len"])]).decode())
            except (ValueError, UnicodeDecodeError):
                ev = {"kind": "malformed_event"}
            held.append((int(e["after_row"]), int(e["cycle"]), ev))
        held.sort(key=lambda h: h[0])
        drops = int(rows_ring.ctl[_DROPPED])
        if drops > reported_drops:
            held.append((rows_seen + rows_ring.pending(), -1, {
                "kind": "records_dropped", "count": drops - reported_drops, "total": drops,
                "reason": "writer behind: ring full"}))
            reported_drops = drops
        rows = rows_ring.drain(batch)
        if rows_seen == 0 and len(rows) and rows_ring.ctl[_EPOCH_SET]:
            lw.epoch_ns = int(rows_ring.ctl[_EPOCH])     # the recorder's mark_start, before any row
        # More waiting than a drain takes: drain again at once. Otherwise let rows gather for
        # a poll: draining each row as it came kept this process ~95 % busy at 1 kHz.
        behind = rows_ring.pending() > 0
        start = 0
        for after, _cycle, _ev in held:
            cut = after - rows_seen
            if cut > len(rows):
                break
            if cut > start:
                lw.write_rows(rows[start:cut])
                start = cut
            write_until(rows_seen + start)
        lw.write_rows(rows[start:])
        rows_seen += len(rows)
        write_until(rows_seen)
        # Frames wait for the first row: their log time needs the stamps' offset from loop time.
        frames = fr_ring.drain(4096 if rows_seen or closed else 0)
        if len(frames):
            lw.write_frames(frames)
        behind = behind or (fr_ring.pending() > 0 and (rows_seen or closed))
        # ``closed`` was read before these drains: once set, nothing more comes.
        if closed and not behind and ev_ring.pending() == 0:
            break
        report_live()
        if not behind:
            time.sleep(poll)
    write_until(1 << 62)
    cpu = time.process_time() - cpu0
    extra = {"dropped_rows": int(rows_ring.ctl[_DROPPED]), "dropped_events": int(ev_ring.ctl[_DROPPED]),
             "dropped_frames": int(fr_ring.ctl[_DROPPED]),
             "writer": {"cpu_s": cpu, "wall_s": time.monotonic() - wall0,
                        "cpu_us_per_cycle": cpu / rows_seen * 1e6 if rows_seen else None}}
    if live is not None:
        live.close()
        report_live()
        extra["live"] = live.stats()
    lw.finish(extra)
    for r in (rows_ring, ev_ring, fr_ring):
        r.close()




