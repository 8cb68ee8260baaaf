"""The writer process: drains the rings, encodes the messages and writes the MCAP file in
zstd chunks, so neither a chunk flush nor the writer's Python work stalls the loop.
"""

from __future__ import annotations

import json
import pickle
import sys
import time
from dataclasses import dataclass

import numpy as np

from rtcore import jsonout
from rtcore.log.metadata import software_version
from rtcore.log.ring import (
    _CLOSED,
    _DROPPED,
    _READY,
    FRAME_ERROR,
    FRAME_EXTENDED,
    FRAME_REMOTE,
    FRAME_RX,
    ShmRing,
)
from rtcore.log.schemas import (
    CAN_SCHEMA,
    EVENT_SCHEMA,
    JOINT_STATE_MSGDEF,
    META_RUN,
    META_SUMMARY,
    TIMING_SCHEMA,
    TOPIC_CAN,
    TOPIC_CYCLE,
    TOPIC_EVENTS,
    TOPIC_JOINT_STATES,
    TOPIC_TIMING,
    JointStateCdr,
    cycle_json_encoder,
    cycle_json_schema,
    is_integer_column,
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
    poll_ms: float = spec(10.0, gt=0.0, doc="writer process: sleep between drains unless more was pending than one drain took")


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




class LogWriter:
    """Encodes rows, events, frames and timing windows into an MCAP file (the writer process's
    work, also used directly by ``rtlog recover`` and the synthetic benchmark)."""

    def __init__(self, path, columns, task_names, *, log: LogConfig = LogConfig(), metadata=None,
                 attachments=(), scenario_faults=(), rate_hz: float = 1000.0):
        from mcap.writer import CompressionType, Writer

        self.columns = tuple(columns)
        self.ix = {c: i for i, c in enumerate(self.columns)}
        self.task_names = tuple(task_names)
        self.log = log
        self.period_s = 1.0 / rate_hz
        self._fh = open(path, "wb")
        self.mcap = Writer(self._fh, chunk_size=log.chunk_bytes, compression=CompressionType.ZSTD)
        self.mcap.start(profile="", library=f"rtcore/{software_version().get('rtcore', '?')}")
        w = self.mcap

        def json_channel(topic, schema):
            sid = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            return w.register_channel(topic, "json", sid)

        self.ch_cycle = json_channel(TOPIC_CYCLE, cycle_json_schema(self.columns))
        self.ch_joints = None
        if log.joint_states:
            sid = w.register_schema("sensor_msgs/msg/JointState", "ros2msg", JOINT_STATE_MSGDEF.encode())
            self.ch_joints = w.register_channel(TOPIC_JOINT_STATES, "cdr", sid)
        self.ch_events = json_channel(TOPIC_EVENTS, EVENT_SCHEMA)
        self.ch_timing = json_channel(TOPIC_TIMING, TIMING_SCHEMA)
        self._can_schema = None
        self.ch_can = None
        for name, data in (metadata or {}).items():
            w.add_metadata(name, {k: str(v) for k, v in data.items()})
        for name, media, data in attachments:
            w.add_attachment(0, 0, name, media, data)
        lockstep = (metadata or {}).get(META_RUN, {}).get("lossless") == "true"
        self.lockstep = lockstep
        # The figures are computed against the spec the recorder wrote into rtcore.run (the
        # one rtcore sim's report uses), or what the metadata says for a log without it.
        spec = SummarySpec.from_metadata(metadata or {}, self.task_names, faults=list(scenario_faults),
                                         period_s=self.period_s, lockstep=lockstep)
        self.summary = RunSummary(self.columns, self.task_names, scenario_faults, self.period_s,
                                  lockstep=lockstep, spec=spec)
        self._jsc = JointStateCdr()
        self._encode_row = cycle_json_encoder(self.columns, [is_integer_column(c) for c in self.columns])
        jc = [("q2_meas_rad", "q3_meas_rad"), ("qd2_est_rad_s", "qd3_est_rad_s"),
              ("tau2_actual_nm", "tau3_actual_nm")]
        self._joint_ix = [tuple(self.ix.get(c) for c in pair) for pair in jc]
        self._last_stamp = 0
        self._window = self._new_window(None)
        self._pending: list[tuple[np.ndarray, list]] = []   # rows (and log times) not yet in the figures
        self._pending_rows = 0
        self.messages = 0

    # -- rows -----------------------------------------------------------------------------------
    def _new_window(self, t0):
        # The window's timing table folds the rows' attribution (rtcore.log.summary): the same
        # definition as the run's; a lagged task's time (record) counts in the window of the
        # row that reports it, one row after its cycle.
        return {"t0": t0, "cycles": 0, "wake": Histogram(), "timing": TaskTiming(self.summary.spec.tasks),
                "missing": 0, "last_seq": None}

    def write_rows(self, rows: np.ndarray) -> None:
        if len(rows) == 0:
            return
        sm = self.summary
        before = (len(sm.alarms), len(sm.modes), len(sm.decisions))
        sm.add_log_rows(rows)
        self._pending.append((rows, self._write_rows(rows)))
        self._pending_rows += len(rows)
        if self._pending_rows >= self.FIGURE_CHUNK:
            self._fold_pending()
        # Changes of alarm mask, mode and decision, as events derived from the record.
        for kind, lst, n0 in (("alarm", sm.alarms, before[0]), ("mode", sm.modes, before[1]),
                              ("decision", sm.decisions, before[2])):
            for tr in lst[n0:]:
                ev = dict(tr, kind=kind, source="record")
                if kind == "mode":
                    ev["mode_name"] = _MODE_NAMES.get(tr["mode"], str(tr["mode"]))
                self.write_event(ev, tr["cycle"], tr["stamp_ns"], count=False)

    # The run's figures and the timing windows are folded in chunks of at least this many
    # rows: at 1 kHz a drain brings ~10, and the fold's numpy work costs per call.
    FIGURE_CHUNK = 256

    def _write_rows(self, rows: np.ndarray) -> list:
        """The rows' messages; returns each row's log time."""
        ix = self.ix
        i_seq, i_stamp = ix["seq"], ix["stamp_ns"]
        encode_row = self._encode_row
        add_msg, ch_cycle, ch_joints = self.mcap.add_message, self.ch_cycle, self.ch_joints
        enc = self._jsc.encode
        (p2, p3), (v2, v3), (e2, e3) = self._joint_ix
        joints_ok = ch_joints is not None and None not in (p2, p3, v2, v3, e2, e3)
        log_times = []
        for r in rows.tolist():
            stamp = int(r[i_stamp]) if r[i_stamp] == r[i_stamp] else self._last_stamp
            self._last_stamp = stamp
            seq = int(r[i_seq])
            log_time = max(stamp, 0)
            log_times.append(log_time)
            add_msg(ch_cycle, log_time, encode_row(r), log_time, seq & 0xFFFFFFFF)
            if joints_ok:
                add_msg(ch_joints, log_time, enc(log_time, (r[p2], r[p3]), (r[v2], r[v3]), (r[e2], r[e3])),
                        log_time, seq & 0xFFFFFFFF)
            self.messages += 2 if joints_ok else 1
        return log_times

    def _fold_pending(self) -> None:
        """The pending rows into the run's figures and the per-second timing windows."""
        if not self._pending:
            return
        rows = self._pending[0][0] if len(self._pending) == 1 else np.concatenate([p[0] for p in self._pending])
        log_times = [lt for p in self._pending for lt in p[1]]
        self._pending, self._pending_rows = [], 0
        att = self.summary.figures.add_rows(rows)
        ix = self.ix
        i_seq, i_t = ix["seq"], ix["t_s"]
        i_wake = ix.get("wake_latency_us")
        win = self._window
        interval = self.log.timing_interval_s
        lo = 0                       # first row of this chunk in the current window
        for i, r in enumerate(rows.tolist()):
            # Timing window (by loop time t_s).
            seq, t = int(r[i_seq]), r[i_t]
            if win["t0"] is None:
                win["t0"] = t
            elif t - win["t0"] >= interval - 1e-9:
                win["timing"].fold(att, lo, i)
                lo = i
                self._emit_window(win, log_times[i])
                win = self._window = self._new_window(t)
            if win["last_seq"] is not None and seq - win["last_seq"] > 1:
                win["missing"] += seq - win["last_seq"] - 1
            win["last_seq"] = seq
            win["cycles"] += 1
            if i_wake is not None and not self.lockstep and r[i_wake] == r[i_wake]:
                win["wake"].add(r[i_wake])
            win["t_end"] = t
        win["timing"].fold(att, lo)

    def _emit_window(self, win, log_time) -> None:
        if not win["cycles"]:
            return
        tm = win["timing"]
        msg = {"t_s": win["t0"], "window_s": win.get("t_end", win["t0"]) - win["t0"] + self.period_s,
               "cycles": win["cycles"], "wake_latency_us": _pct(win["wake"]),
               "tasks": {t: _pct(h) for t, h in tm.hist.items()}, "overruns": dict(tm.overruns),
               "overrun_cycles": tm.overrun_cycles, "missing_records": win["missing"]}
        self.mcap.add_message(self.ch_timing, log_time, jsonout.dumps(msg).encode(), log_time)
        self.messages += 1

    # -- events and frames ------------------------------------------------------------------------
    def write_event(self, ev: dict, cycle: int, stamp_ns: int | None = None, *, count: bool = True) -> None:
        ev = dict(ev)
        ev.setdefault("cycle", int(cycle) if cycle >= 0 else self.summary.last_seq or 0)
        ev["stamp_ns"] = int(ev.get("stamp_ns", stamp_ns if stamp_ns is not None else self._last_stamp))
        ev.setdefault("t_s", ev["cycle"] * self.period_s)
        ev = jsonout.json_safe(ev)
        if count:
            self.summary.add_event(ev)
        t = max(ev["stamp_ns"], 0)
        self.mcap.add_message(self.ch_events, t, json.dumps(ev).encode(), t)
        self.messages += 1

    def write_frames(self, frames: np.ndarray) -> None:
        if len(frames) == 0:
            return
        if self.ch_can is None:
            sid = self.mcap.register_schema(CAN_SCHEMA["title"], "jsonschema", json.dumps(CAN_SCHEMA).encode())
            self.ch_can = self.mcap.register_channel(TOPIC_CAN, "json", sid)
        for f in frames:
            n = int(f["dlc"])
            flags = int(f["flags"])
            msg = {"stamp_ns": int(f["stamp_ns"]), "cycle": int(f["after_row"]), "id": int(f["id"]),
                   "extended": bool(flags & FRAME_EXTENDED), "dlc": n,
                   "data": int(f["data"]).to_bytes(8, "little")[:n].hex(),
                   "direction": "rx" if flags & FRAME_RX else "tx"}
            if flags & FRAME_ERROR:
                msg["error"] = True
            if flags & FRAME_REMOTE:
                msg["remote"] = True
            t = max(msg["stamp_ns"], 0)
            self.mcap.add_message(self.ch_can, t, json.dumps(msg).encode(), t)
            self.messages += 1

    def finish(self, extra_summary: dict | None = None) -> dict:
        self._fold_pending()
        last = self.summary.finish()        # the last cycle's record time, from run_end
        if last is not None:
            self._window["timing"].fold(last)
        self._emit_window(self._window, self._last_stamp)
        result = self.summary.result(**(extra_summary or {}))
        self.mcap.add_metadata(META_SUMMARY, {"json": jsonout.dumps(result)})
        self.mcap.finish()
        self._fh.close()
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
    try:
        lw = LogWriter(spec.path, spec.columns, spec.task_names, log=log, metadata=spec.metadata,
                       attachments=spec.attachments, scenario_faults=spec.scenario_faults, rate_hz=spec.rate_hz)
    except Exception as exc:  # noqa: BLE001  (any failure to open: the parent sees the exit code)
        print(f"rtcore mcap writer: {spec.path}: {exc}", file=sys.stderr)
        sys.exit(3)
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
        frames = fr_ring.drain(4096)
        if len(frames):
            lw.write_frames(frames)
        behind = behind or fr_ring.pending() > 0
        # ``closed`` was read before these drains: once set, nothing more comes.
        if closed and not behind and ev_ring.pending() == 0:
            break
        if not behind:
            time.sleep(poll)
    write_until(1 << 62)
    cpu = time.process_time() - cpu0
    extra = {"dropped_rows": int(rows_ring.ctl[_DROPPED]), "dropped_events": int(ev_ring.ctl[_DROPPED]),
             "dropped_frames": int(fr_ring.ctl[_DROPPED]),
             "writer": {"cpu_s": cpu, "wall_s": time.monotonic() - wall0,
                        "cpu_us_per_cycle": cpu / rows_seen * 1e6 if rows_seen else None}}
    lw.finish(extra)
    for r in (rows_ring, ev_ring, fr_ring):
        r.close()




