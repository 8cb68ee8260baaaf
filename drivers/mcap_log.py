"""MCAP recording of every cycle, off the control thread: shared-memory rings + a writer process.

The control thread's side (``McapRecorder``) costs one row copy and a counter store per
cycle: ``put(row)`` writes the loop's flat float64 row (``rtcore.records.RecordLayout``)
into a preallocated ring in shared memory and publishes the new write count. A writer
**process** drains the rings, encodes the messages and writes the MCAP file (zstd chunks
of ``chunk_bytes``), so neither a chunk flush nor the writer's Python work (the GIL) ever
stalls the loop. Each ring is single producer / single consumer with monotonically
increasing write and read counters; when a ring is full the item is dropped and counted
(the sequence numbers of ``/rtcore/cycle`` show the gap), unless the recorder is
``lossless`` (lockstep simulation: nothing is real time, so the loop waits for space and
the record count equals the cycle count).

Channels (every one in a schema a viewer decodes without a plugin; see README "Log"):

``/rtcore/cycle``   JSON + JSON Schema: one message per cycle, every record column by name
                    (NaN as null); message ``sequence`` = the ``seq`` column.
``/joint_states``   ROS 2 ``sensor_msgs/msg/JointState`` (CDR): measured q, estimated q',
                    actual torque, per cycle.
``/rtcore/events``  JSON: run start / end, safe stops, supervisor decisions, alarms, drops,
                    whatever ``event(kind, **fields)`` is given.
``/rtcore/can``     JSON: raw CAN frames (``put_frame``), only when on a bus.
``/rtcore/timing``  JSON: once per ``timing_interval_s`` of loop time, wake-up latency and
                    per-task time percentiles, overruns, drops in that window.

Metadata records: ``rtcore.software`` (version, git describe), ``rtcore.config`` and
``rtcore.scenario`` (resolved YAML, also as attachments), ``rtcore.layout`` (columns),
``rtcore.run`` (rate, gains, options), and at close ``rtcore.summary`` (record count,
gaps, drops, alarms, mode changes, fault detection and accommodation delays, timing
histograms): what ``rtlog info`` reads without decoding a message.

The reading side (``scan``, ``read_log``) walks the file record by record, so a file cut
off by a crash still gives back every complete chunk (the indexed reader needs the
summary at the end of the file).
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import pickle
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from rtcore import jsonout
from rtcore.records import Mode, RecordLayout, row_writer
from rtcore.schema import spec
from rtcore.timing import Histogram

TOPIC_CYCLE = "/rtcore/cycle"
TOPIC_JOINT_STATES = "/joint_states"
TOPIC_EVENTS = "/rtcore/events"
TOPIC_CAN = "/rtcore/can"
TOPIC_TIMING = "/rtcore/timing"

META_SOFTWARE = "rtcore.software"
META_CONFIG = "rtcore.config"
META_SCENARIO = "rtcore.scenario"
META_LAYOUT = "rtcore.layout"
META_RUN = "rtcore.run"
META_SUMMARY = "rtcore.summary"

JOINT_NAMES = ("joint2", "joint3")

LOG_CHANNEL_DOCS = f"""\
  {TOPIC_CYCLE:<16} json (JSON Schema rtcore.Cycle): one message per cycle, every record column by name
  {TOPIC_JOINT_STATES:<16} cdr (ros2msg sensor_msgs/msg/JointState): measured q, estimated q', actual torque
  {TOPIC_EVENTS:<16} json (rtcore.Event): run start/end, safe stops, alarms, mode changes, decisions, drops
  {TOPIC_CAN:<16} json (rtcore.CanFrame): raw CAN frames, rx and tx (only when on a bus)
  {TOPIC_TIMING:<16} json (rtcore.Timing): per-window wake-up latency, task-time percentiles, overruns
  metadata: {"rtcore.software, rtcore.config, rtcore.scenario, rtcore.layout, rtcore.run, rtcore.summary"}"""
MCAP_MAGIC = b"\x89MCAP0\r\n"

# Column names that hold integers (counts, masks, enums); every other column is a float.
_INT_COLUMNS = {"seq", "stamp_ns", "sample_periods", "mode", "decision"}


def is_integer_column(name: str) -> bool:
    return name in _INT_COLUMNS or name.startswith("counts") or name.endswith("_mask")


def cycle_json_encoder(columns, int_columns):
    """``encode(row) -> bytes`` of one /rtcore/cycle message: the bytes of
    ``json.dumps(dict(zip(columns, values)))`` with NaN and +-inf as null and the integer
    columns as ints, from one format string built here: about half the time of building the
    dict and dumping it; the float reprs are most of what remains (json writes floats with
    ``float.__repr__`` too). ``row``: the column values as Python floats."""
    fmt = "{" + ", ".join(json.dumps(c).replace("%", "%%") + ": %s" for c in columns) + "}"
    flags = tuple(bool(i) for i in int_columns)

    def encode(row) -> bytes:
        # v - v is 0.0 for a finite float and NaN for NaN and +-inf: one test, and the row of
        # a non-finite torque (the cycle that stops safely) is still strict JSON.
        return (fmt % tuple(["null" if v - v != 0.0 else (str(int(v)) if i else repr(v))
                             for v, i in zip(row, flags)])).encode()
    return encode


class RecorderError(RuntimeError):
    """The log cannot be written (bad path, writer process died)."""


@dataclass(frozen=True)
class LogConfig:
    """The ``log:`` section: how the recorder buffers and writes (config/rtcore.yaml)."""

    ring_rows: int = spec(16384, min=64, doc="per-cycle rows buffered between loop and writer")
    ring_events: int = spec(256, min=16, doc="events buffered (JSON, <= event_bytes each)")
    ring_frames: int = spec(65536, min=64, doc="CAN frames buffered")
    event_bytes: int = spec(8192, min=128, max=65536, doc="largest event, bytes of JSON")
    chunk_bytes: int = spec(262144, min=4096, doc="MCAP chunk size before zstd, bytes")
    timing_interval_s: float = spec(1.0, gt=0.0, doc="one /rtcore/timing message per interval")
    joint_states: bool = spec(True, doc="also write /joint_states (sensor_msgs/JointState)")
    poll_ms: float = spec(10.0, gt=0.0, doc="writer process: sleep between drains unless more was pending than one drain took")


# -- shared-memory rings --------------------------------------------------------------------
_CTL_WORDS = 8          # int64: write count, read count, dropped, closed, ready, spare...
_W, _R, _DROPPED, _CLOSED, _READY = range(5)
_CTL_BYTES = 64

FRAME_DTYPE = np.dtype([("after_row", "<i8"), ("stamp_ns", "<i8"), ("id", "<u4"),
                        ("dlc", "u1"), ("flags", "u1"), ("data", "<u8")])
FRAME_RX, FRAME_EXTENDED, FRAME_ERROR, FRAME_REMOTE = 1, 2, 4, 8


class ShmRing:
    """Single-producer / single-consumer ring of fixed-size items in shared memory.

    ``item_shape`` () for structured items, (width,) for float64 rows. The producer writes
    the item, then publishes ``write``; the consumer copies items [read, write) and then
    publishes ``read``. Counters only grow, so ``write - read`` is the fill level. (Store
    order: CPython's stores reach memory in program order on x86-64's TSO.)
    """

    def __init__(self, dtype, capacity: int, item_shape=(), name: str | None = None):
        self.dtype = np.dtype(dtype)
        self.capacity = int(capacity)
        self.item_shape = tuple(item_shape)
        item_bytes = self.dtype.itemsize * int(np.prod(self.item_shape, dtype=np.int64))
        size = _CTL_BYTES + self.capacity * item_bytes
        self.owner = name is None
        if self.owner:
            self.shm = shared_memory.SharedMemory(create=True, size=size)
        else:
            self.shm = shared_memory.SharedMemory(name=name)
            _untrack(self.shm)
        self.ctl = self.shm.buf[:_CTL_BYTES].cast("q")
        self.data = np.ndarray((self.capacity, *self.item_shape), self.dtype, self.shm.buf, _CTL_BYTES)
        self._w = self.ctl[_W]
        # Float64 rows go in by struct (rtcore.records.row_writer), structured items by numpy.
        self._write_row = None
        if not self.dtype.names and self.dtype == np.float64 and len(self.item_shape) == 1:
            self._write_row = row_writer(self.item_shape[0])
            self._buf = self.shm.buf
            self._item_bytes = item_bytes

    @property
    def name(self) -> str:
        return self.shm.name

    def spec(self) -> tuple:
        return (self.dtype.descr if self.dtype.names else self.dtype.str, self.capacity, self.item_shape, self.name)

    @classmethod
    def attach(cls, spec: tuple) -> ShmRing:
        dtype, capacity, shape, name = spec
        return cls(np.dtype(dtype if isinstance(dtype, str) else [tuple(d) for d in dtype]), capacity,
                   shape, name=name)

    # producer -------------------------------------------------------------------------
    def try_put(self, item) -> bool:
        """Write one item unless the ring is full (then False; the caller counts the drop)."""
        w = self._w
        if w - self.ctl[_R] >= self.capacity:
            return False
        if self._write_row is not None:
            self._write_row(self._buf, _CTL_BYTES + (w % self.capacity) * self._item_bytes, *item)
        else:
            self.data[w % self.capacity] = item
        self._w = w + 1
        self.ctl[_W] = w + 1
        return True

    def full(self) -> bool:
        return self._w - self.ctl[_R] >= self.capacity

    # consumer -------------------------------------------------------------------------
    def pending(self) -> int:
        return self.ctl[_W] - self.ctl[_R]

    def drain(self, limit: int) -> np.ndarray:
        """Copy out up to ``limit`` items and release their slots."""
        r, w = self.ctl[_R], self.ctl[_W]
        n = min(w - r, limit)
        if n <= 0:
            return self.data[:0].copy()
        i = r % self.capacity
        j = i + n
        if j <= self.capacity:
            out = self.data[i:j].copy()
        else:
            out = np.concatenate([self.data[i:], self.data[: j - self.capacity]])
        self.ctl[_R] = r + n
        return out

    def close(self) -> None:
        self.data = self._buf = self._write_row = None
        if self.ctl is not None:
            self.ctl.release()
            self.ctl = None
        self.shm.close()
        if self.owner:
            self.shm.unlink()


def _untrack(shm: shared_memory.SharedMemory) -> None:
    # Python 3.11 registers an attached segment with the resource tracker as if it owned it,
    # which would unlink it (and warn) when the writer exits; the recorder owns it.
    try:
        from multiprocessing import resource_tracker

        resource_tracker.unregister(shm._name, "shared_memory")
    except (ImportError, KeyError, OSError):
        return


# -- the control thread's side ---------------------------------------------------------------
class McapRecorder:
    """A record sink (``put(row)``) that writes an MCAP log from a writer process.

    ``layout``: the loop's RecordLayout; ``metadata``: {record name: {key: str}} written at
    the start (see ``run_metadata``); ``attachments``: [(name, media_type, bytes)];
    ``lossless``: wait for ring space instead of dropping (lockstep runs only).
    Use as ``start()`` ... ``put`` / ``event`` / ``put_frame`` ... ``close(stop=...)``.
    """

    def __init__(self, path, layout: RecordLayout, *, log: LogConfig = LogConfig(), lossless: bool = False,
                 metadata: dict | None = None, attachments=(), scenario_faults=(), rate_hz: float = 1000.0):
        self.path = Path(path)
        self.layout = layout
        self.log = log
        self.lossless = lossless
        self.metadata = dict(metadata or {})
        self.attachments = list(attachments)
        self.scenario_faults = [dict(f) for f in scenario_faults]
        self.rate_hz = float(rate_hz)
        self.rows: ShmRing | None = None
        self.events: ShmRing | None = None
        self.frames: ShmRing | None = None
        self._proc = None
        self._puts = 0
        self.dropped_rows = 0
        self.dropped_events = 0
        self.dropped_frames = 0
        self.waits = 0
        self.writer_exitcode: int | None = None
        self.writer_error = ""

    # lifecycle --------------------------------------------------------------------------
    def start(self, timeout_s: float = 30.0) -> McapRecorder:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "wb"):
                pass
        except OSError as exc:
            raise RecorderError(f"{self.path}: cannot write the log: {exc.strerror}") from None
        lg = self.log
        self.rows = ShmRing(np.float64, lg.ring_rows, (self.layout.width,))
        self.events = ShmRing(np.dtype([("after_row", "<i8"), ("cycle", "<i8"), ("len", "<i4"),
                                        ("text", f"S{lg.event_bytes}")]),
                              lg.ring_events)
        self.frames = ShmRing(FRAME_DTYPE, lg.ring_frames)
        spec = WriterSpec(str(self.path), tuple(self.layout.columns), tuple(self.layout.task_names),
                          self.rows.spec(), self.events.spec(), self.frames.spec(), dataclasses.asdict(lg),
                          self.metadata, self.attachments, self.scenario_faults, self.rate_hz)
        # A plain interpreter running only the writer (not multiprocessing's spawn, which
        # re-imports the caller's __main__): nothing of the control process is shared but the rings.
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(Path(__file__).resolve().parent.parent), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        self._proc = subprocess.Popen(
            [sys.executable, "-c", "from drivers.mcap_log import _writer_entry; _writer_entry()"],
            stdin=subprocess.PIPE, env=env)
        self._proc.stdin.write(pickle.dumps(dataclasses.asdict(spec)))
        self._proc.stdin.close()
        deadline = time.monotonic() + timeout_s
        while not self.rows.ctl[_READY]:
            if self._proc.poll() is not None:
                code = self._proc.returncode
                self._proc = None
                self._cleanup()
                raise RecorderError(f"{self.path}: the MCAP writer process failed to start (exit code {code})")
            if time.monotonic() > deadline:
                self._proc.kill()
                self._proc.wait()
                self._proc = None
                self._cleanup()
                raise RecorderError(f"{self.path}: the MCAP writer process did not start in {timeout_s:g} s")
            time.sleep(0.005)
        return self

    def __enter__(self) -> McapRecorder:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self, stop: dict | None = None, timeout_s: float = 600.0) -> None:
        """Flush and finish the file. ``stop``: the run's outcome (reason, detail, statistics),
        written as the ``run_end`` event and into ``rtcore.summary``."""
        if self._proc is None:
            return
        self.event("run_end", **(stop or {}))
        self.rows.ctl[_CLOSED] = 1
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
            self.writer_error = f"the writer did not finish within {timeout_s:g} s"
        self.writer_exitcode = self._proc.returncode
        self.dropped_rows = self.rows.ctl[_DROPPED]
        self.dropped_events = self.events.ctl[_DROPPED]
        self.dropped_frames = self.frames.ctl[_DROPPED]
        self._proc = None
        self._cleanup()
        if self.writer_exitcode != 0 and not self.writer_error:
            self.writer_error = f"the writer exited with code {self.writer_exitcode}"
        if self.writer_error:
            raise RecorderError(f"{self.path}: {self.writer_error}")

    def _cleanup(self) -> None:
        for ring in (self.rows, self.events, self.frames):
            if ring is not None:
                ring.close()
        self.rows = self.events = self.frames = None

    # hot path ------------------------------------------------------------------------------
    def put(self, row) -> None:
        """One cycle's row (a tuple in ``layout.columns`` order): one copy, never blocks
        unless ``lossless``."""
        self._puts += 1
        ring = self.rows
        if ring.try_put(row):
            return
        if not (self.lossless and self._wait_for_space(ring) and ring.try_put(row)):
            ring.ctl[_DROPPED] += 1

    def _wait_for_space(self, ring: ShmRing) -> bool:
        self.waits += 1
        spins = 0
        while ring.full():
            time.sleep(0.0002)
            spins += 1
            if spins % 50 == 0 and self._proc.poll() is not None:
                self.lossless = False      # the writer is gone: drop from now on, close() reports it
                return False
        return True

    def event(self, kind: str, **fields) -> None:
        """A discrete event (decision, alarm, safe stop, ...), JSON-able fields; non-blocking.

        It is stamped with the cycle in progress (``cycle``: the number of rows put so far)
        unless ``cycle`` / ``stamp_ns`` are among the fields."""
        ring = self.events
        if ring is None:
            return
        text = json.dumps({"kind": str(kind), **fields}, default=str).encode()
        if len(text) > ring.dtype["text"].itemsize:
            text = json.dumps({"kind": str(kind), "truncated": True,
                               "text": text[: ring.dtype["text"].itemsize // 2].decode(errors="replace")}
                              ).encode()
        item = (self.rows._w, self._puts, len(text), text)
        if not ring.try_put(item) and not (self.lossless and self._wait_for_space(ring) and ring.try_put(item)):
            ring.ctl[_DROPPED] += 1

    def put_frame(self, stamp_ns: int, can_id: int, data: bytes, *, rx: bool, extended: bool = False,
                  error: bool = False, remote: bool = False) -> None:
        """One raw CAN frame (classical CAN, <= 8 data bytes) seen or sent by the backend.
        ``stamp_ns`` in the loop's time base (that of ``Measurement.stamp_ns``)."""
        ring = self.frames
        if ring is None:
            return
        flags = (FRAME_RX if rx else 0) | (FRAME_EXTENDED if extended else 0) | \
                (FRAME_ERROR if error else 0) | (FRAME_REMOTE if remote else 0)
        if not ring.try_put((self._puts, int(stamp_ns), int(can_id), len(data), flags,
                             int.from_bytes(bytes(data[:8]).ljust(8, b"\0"), "little"))):
            ring.ctl[_DROPPED] += 1

    def tee(self, *others) -> SinkTee:
        """A sink that puts each row into ``others`` (e.g. a TraceBuffer) and this recorder."""
        return SinkTee(*others, self)

    def close_run(self, loop, result=None) -> None:
        """Close with the run's outcome: stop reason and detail, the executive's statistics."""
        stop = {}
        if result is not None:
            stop = {"reason": result.reason.value, "detail": result.detail, "cycles": result.cycles,
                    "last_cycle": result.last_cycle}
        ex = getattr(loop, "executive", None)
        if ex is not None:
            stop["executive"] = jsonout.json_safe(ex.stats.as_dict())
        for name in ("status_faults", "alarm_time_s", "reconfigured_at_s"):
            if hasattr(loop, name):
                stop[name] = getattr(loop, name)
        self.close(stop=stop)


def start_run_log(path, cfg, scenario, loop, *, backend: str = "", log: LogConfig = LogConfig(),
                  extra: dict | None = None) -> McapRecorder:
    """Start recording ``loop`` (a ControlLoop with its executive made) to ``path``: the recorder
    becomes (or joins) the loop's sink; lossless when the executive's clock is lockstep."""
    lossless = bool(loop.executive is not None and loop.executive.clock.is_lockstep)
    sup = getattr(loop, "supervisor", None)
    traj = loop.trajectory
    extra = {"accommodation": bool(getattr(loop, "accommodation", True)),
             "trajectory": {"samples": traj.samples, "repeat": bool(traj.repeat),
                            "loop_start": int(getattr(traj, "loop_start", 0))},
             "supervisor_priority": sup.priority.value if sup is not None else None, **(extra or {})}
    meta, attachments, faults = run_metadata(cfg, scenario, layout=loop.layout, kp=loop.controller.kp,
                                             kv=loop.controller.kv, backend=backend, lossless=lossless,
                                             extra=extra)
    rec = McapRecorder(path, loop.layout, log=log, lossless=lossless, metadata=meta, attachments=attachments,
                       scenario_faults=faults, rate_hz=cfg.timing.rate_hz).start()
    loop.sink = rec.tee(loop.sink) if loop.sink is not None else rec
    return rec


class SinkTee:
    """Several record sinks as one; ``event`` / ``put_frame`` go to the recorder among them."""

    def __init__(self, *sinks):
        self.sinks = sinks
        self._puts = tuple(s.put for s in sinks)
        rec = [s for s in sinks if isinstance(s, McapRecorder)]
        self.recorder = rec[0] if rec else None

    def put(self, row) -> None:
        for put in self._puts:
            put(row)

    def event(self, kind: str, **fields) -> None:
        if self.recorder is not None:
            self.recorder.event(kind, **fields)

    def put_frame(self, *args, **kw) -> None:
        if self.recorder is not None:
            self.recorder.put_frame(*args, **kw)


# -- metadata ---------------------------------------------------------------------------------
def software_version() -> dict[str, str]:
    """rtcore's distribution version and, when run from a git work tree, ``git describe``."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": sys.version.split()[0]}
    for dist in ("rtcore", "mcap", "numpy"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "unknown"
    repo = Path(__file__).resolve().parent.parent
    try:
        r = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], check=False, cwd=repo,
                           capture_output=True, text=True, timeout=5)
        out["git_describe"] = r.stdout.strip() if r.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        out["git_describe"] = ""
    return out


def run_metadata(cfg, scenario=None, *, layout: RecordLayout, kp=None, kv=None, backend: str = "",
                 lossless: bool = False, extra: dict | None = None):
    """(metadata, attachments, scenario_faults) for ``McapRecorder`` from a run's config objects."""
    import yaml

    from rtcore.config import to_plain

    plain_cfg = to_plain(cfg)
    source = plain_cfg.pop("source", "")
    cfg_yaml = yaml.safe_dump(plain_cfg, sort_keys=False)
    robot_path = cfg.resolve(cfg.control.robot)
    try:
        robot_yaml = robot_path.read_text()
    except OSError:
        robot_yaml = ""
    meta = {
        META_SOFTWARE: software_version(),
        META_CONFIG: {"yaml": cfg_yaml, "source": source, "robot_file": str(robot_path),
                      "robot_yaml": robot_yaml},
        META_LAYOUT: {"columns": json.dumps(list(layout.columns)),
                      "task_names": json.dumps(list(layout.task_names))},
    }
    run = {"rate_hz": repr(cfg.timing.rate_hz), "period_ns": str(cfg.timing.period_ns),
           "kp": json.dumps(list(kp or cfg.control.kp)), "kv": json.dumps(list(kv or cfg.control.kv)),
           "backend": backend, "lossless": json.dumps(lossless), "argv": json.dumps(sys.argv),
           "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "host": os.uname().nodename}
    attachments = [("config.yaml", "application/yaml", cfg_yaml.encode())]
    faults = []
    if scenario is not None:
        plain_sc = to_plain(scenario)
        plain_sc.pop("source", None)
        sc_yaml = yaml.safe_dump(plain_sc, sort_keys=False)
        meta[META_SCENARIO] = {"yaml": sc_yaml, "name": scenario.name, "source": getattr(scenario, "source", "")}
        run["velocity_sensor"] = json.dumps(bool(scenario.sensors.ideal))
        attachments.append(("scenario.yaml", "application/yaml", sc_yaml.encode()))
        faults = plain_sc.get("faults", [])
    run.update({k: json.dumps(v) for k, v in (extra or {}).items()})
    meta[META_RUN] = run
    return meta, attachments, faults


# -- schemas ----------------------------------------------------------------------------------
_UNIT_WORDS = {"rad": "rad", "rad_s": "rad/s", "rad_s2": "rad/s^2", "nm": "N m", "us": "us", "s": "s",
               "ns": "ns"}
_DESCRIPTIONS = {
    "seq": "cycle sequence number (gap = dropped records)", "t_s": "loop time k * period",
    "stamp_ns": "measurement time stamp",
    "sample_periods": "control periods since the previous sample (more than 1 after skipped releases)",
    "wake_latency_us": "wake-up latency of the cycle",
    "counts2": "joint 2 encoder counts", "counts3": "joint 3 encoder counts",
    "clamp_mask": "bit j-2: joint j torque clamped (Eq. 7)", "alarm_mask": "bit j-2: joint j residual over threshold",
    "mode": "supervisor mode (0 nominal, 1 reconfigured, 2 replanning, 3 safe stop)",
    "decision": "supervisor decision code", "overrun_mask": "bit i: task i over budget",
    "skipped_mask": "bit i: task i skipped", "compute_us": "read+estimate+control+write time",
}


def _describe(col: str) -> str:
    if col in _DESCRIPTIONS:
        return _DESCRIPTIONS[col]
    for suffix, unit in sorted(_UNIT_WORDS.items(), key=lambda kv: -len(kv[0])):
        if col.endswith("_" + suffix):
            return f"{col[: -len(suffix) - 1]} [{unit}]"
    return col


def cycle_json_schema(columns) -> dict:
    """JSON Schema (draft 2020-12) of a ``/rtcore/cycle`` message: one property per column."""
    props = {}
    for c in columns:
        t = "integer" if is_integer_column(c) else "number"
        props[c] = {"type": [t, "null"], "description": _describe(c)}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "rtcore.Cycle",
            "description": "One control cycle of rtcore (the per-cycle record); null = not available (NaN).",
            "type": "object", "properties": props, "required": list(columns), "additionalProperties": False}


EVENT_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "rtcore.Event",
    "description": "A discrete event: run start/end, safe stop, supervisor decision, alarm, dropped records.",
    "type": "object",
    "properties": {"kind": {"type": "string"}, "cycle": {"type": "integer", "description": "cycle in progress"},
                   "stamp_ns": {"type": "integer"}, "t_s": {"type": ["number", "null"]},
                   "reason": {"type": "string"}},
    "required": ["kind", "cycle", "stamp_ns"], "additionalProperties": True,
}

CAN_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "rtcore.CanFrame",
    "description": "One raw CAN frame as seen (rx) or sent (tx) by the controller.",
    "type": "object",
    "properties": {"stamp_ns": {"type": "integer"}, "cycle": {"type": "integer"},
                   "id": {"type": "integer", "minimum": 0}, "extended": {"type": "boolean"},
                   "dlc": {"type": "integer", "minimum": 0, "maximum": 8},
                   "data": {"type": "string", "pattern": "^([0-9a-f]{2})*$", "description": "hex bytes"},
                   "direction": {"enum": ["rx", "tx"]}, "error": {"type": "boolean"},
                   "remote": {"type": "boolean"}},
    "required": ["stamp_ns", "cycle", "id", "extended", "dlc", "data", "direction"], "additionalProperties": False,
}

_PCTL = {"type": "object", "properties": {k: {"type": ["number", "null"]} for k in ("median", "p99", "max")}}
TIMING_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "rtcore.Timing",
    "description": "Loop timing over one window (us): wake-up latency, per-task time, overruns, drops.",
    "type": "object",
    "properties": {"t_s": {"type": "number"}, "window_s": {"type": "number"}, "cycles": {"type": "integer"},
                   "wake_latency_us": _PCTL, "tasks": {"type": "object", "additionalProperties": _PCTL},
                   "overruns": {"type": "object", "additionalProperties": {"type": "integer"}},
                   "overrun_cycles": {"type": "integer"}, "missing_records": {"type": "integer"}},
    "required": ["t_s", "window_s", "cycles", "wake_latency_us", "tasks", "overruns"],
}

# sensor_msgs/msg/JointState with its dependencies, as ROS 2 tools embed it (ros2msg).
JOINT_STATE_MSGDEF = """std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


class JointStateCdr:
    """CDR (little endian, XCDR1) encoding of sensor_msgs/JointState for fixed joint names."""

    def __init__(self, names=JOINT_NAMES, frame_id: str = ""):
        fmt = ["<4s", "i", "I"]          # encapsulation header, stamp
        off = 8

        def align(n):
            nonlocal off
            pad = (-off) % n
            if pad:
                fmt.append(f"{pad}x")
                off += pad

        def string(s):
            nonlocal off
            align(4)
            b = s.encode() + b"\0"
            fmt.append(f"I{len(b)}s")
            off += 4 + len(b)
            return [len(b), b]

        consts = [b"\x00\x01\x00\x00"]
        off = 8
        consts_after = string(frame_id)
        align(4)
        fmt.append("I")
        off += 4
        consts_after.append(len(names))
        for n in names:
            consts_after += string(n)
        self._n = len(names)
        for _ in range(3):              # position, velocity, effort
            align(4)
            fmt.append("I")
            off += 4
            align(8)
            fmt.append(f"{self._n}d")
            off += 8 * self._n
        self._struct = struct.Struct("".join(fmt))
        self._head = consts
        self._names = tuple(consts_after)

    def encode(self, stamp_ns: int, position, velocity, effort) -> bytes:
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        n = self._n
        return self._struct.pack(self._head[0], sec, nsec, *self._names, n, *position, n, *velocity, n, *effort)


# -- the writer process ------------------------------------------------------------------------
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


def _pct(h: Histogram) -> dict:
    if h.n == 0:
        return {"median": None, "p99": None, "max": None}
    return {"median": h.percentile(50), "p99": h.percentile(99), "max": h.hi}


class RunSummary:
    """What a log's rows say about the run, accumulated batch by batch (writer, recover, info).

    Sequence gaps, alarm onsets, mode and decision changes, timing histograms, overruns;
    ``result()`` adds fault detection and remedy delays against the scenario's fault times
    (detection: first alarm at or after the fault; remedy: first change of mode away from
    nominal at or after it). The accommodation delay proper (error back inside the
    tolerance for good) is ``rtcore.metrics.fault_summary``'s, which needs the whole run."""

    def __init__(self, columns, task_names, scenario_faults=(), period_s: float = 1e-3, *,
                 lockstep: bool = False):
        self.columns = tuple(columns)
        self.ix = {c: i for i, c in enumerate(self.columns)}
        self.task_names = tuple(task_names)
        self.faults = list(scenario_faults)
        self.period_s = period_s
        self.lockstep = lockstep          # wake-up latency means nothing under a lockstep clock
        self.records = 0
        self.first_seq = self.last_seq = None
        self.gaps: list[list[int]] = []
        self.missing = 0
        self.first_t = self.last_t = None
        self.first_stamp = self.last_stamp = None
        self.wake = Histogram()
        self.task_h = {t: Histogram() for t in self.task_names}
        self.overruns = {t: 0 for t in self.task_names}
        self.skipped = {t: 0 for t in self.task_names}
        self.overrun_cycles = 0
        self.clamped_cycles = 0
        self.alarms: list[dict] = []
        self.modes: list[dict] = []
        self.decisions: list[dict] = []
        self._prev = {"alarm_mask": 0, "mode": 0, "decision": 0}
        self.events: dict[str, int] = {}
        self.safe_stops: list[dict] = []
        self.stop: dict = {}
        self._task_cols = [self.ix.get(f"{t}_us") for t in self.task_names]

    def add_rows(self, rows: np.ndarray) -> None:
        if len(rows) == 0:
            return
        ix = self.ix
        seq = rows[:, ix["seq"]].astype(np.int64)
        prev = self.last_seq
        if prev is not None:
            seq_all = np.concatenate([[prev], seq])
        else:
            seq_all = seq
            self.first_seq = int(seq[0])
            self.first_t = float(rows[0, ix["t_s"]])
            self.first_stamp = int(rows[0, ix["stamp_ns"]])
        d = np.diff(seq_all)
        for i in np.flatnonzero(d != 1):
            if len(self.gaps) < 1000:
                self.gaps.append([int(seq_all[i]), int(d[i] - 1)])
            if d[i] > 1:
                self.missing += int(d[i] - 1)
        self.last_seq = int(seq[-1])
        self.last_t = float(rows[-1, ix["t_s"]])
        self.last_stamp = int(rows[-1, ix["stamp_ns"]])
        self.records += len(rows)
        t_s = rows[:, ix["t_s"]]
        stamps = rows[:, ix["stamp_ns"]]
        for name, key, out in (("alarm_mask", "mask", self.alarms), ("mode", "mode", self.modes),
                               ("decision", "decision", self.decisions)):
            if name not in ix:
                continue
            v = np.nan_to_num(rows[:, ix[name]]).astype(np.int64)
            v_all = np.concatenate([[self._prev[name]], v])
            for i in np.flatnonzero(np.diff(v_all) != 0):
                if len(out) < 1000:
                    out.append({"cycle": int(seq[i]), "t_s": float(t_s[i]),
                                "stamp_ns": int(stamps[i]) if stamps[i] == stamps[i] else 0,
                                "from": int(v_all[i]), key: int(v[i])})
            self._prev[name] = int(v[-1])
        if "clamp_mask" in ix:
            self.clamped_cycles += int(np.count_nonzero(np.nan_to_num(rows[:, ix["clamp_mask"]])))
        om = np.nan_to_num(rows[:, ix["overrun_mask"]]).astype(np.int64) if "overrun_mask" in ix else None
        sm = np.nan_to_num(rows[:, ix["skipped_mask"]]).astype(np.int64) if "skipped_mask" in ix else None
        if om is not None:
            self.overrun_cycles += int(np.count_nonzero(om))
        for b, t in enumerate(self.task_names):
            if om is not None:
                self.overruns[t] += int(np.count_nonzero(om & (1 << b)))
            if sm is not None:
                self.skipped[t] += int(np.count_nonzero(sm & (1 << b)))
        add_w = self.wake.add
        for v in ([] if self.lockstep else rows[:, ix["wake_latency_us"]].tolist()):
            if not math.isnan(v):
                add_w(v)
        for t, c in zip(self.task_names, self._task_cols):
            if c is None:
                continue
            add = self.task_h[t].add
            skipped = sm & (1 << self.task_names.index(t)) if sm is not None else None
            vals = rows[:, c] if skipped is None else rows[skipped == 0, c]
            for v in vals.tolist():
                if not math.isnan(v):
                    add(v)

    def add_event(self, ev: dict) -> None:
        k = ev.get("kind", "")
        self.events[k] = self.events.get(k, 0) + 1
        stopped = k == "safe_stop" or (k == "run_end" and ev.get("reason") in (
            "safe_stop", "deadline_misses", "task_error"))
        if stopped and len(self.safe_stops) < 100:
            self.safe_stops.append({kk: ev.get(kk) for kk in ("cycle", "t_s", "reason", "detail") if kk in ev})
        if k == "run_end":
            self.stop = {kk: v for kk, v in ev.items() if kk not in ("kind",)}

    def fault_report(self) -> list[dict]:
        out = []
        for f in self.faults:
            t_f = float(f.get("time_s", 0.0))
            det = next((a for a in self.alarms if a["t_s"] >= t_f - 1e-12 and a["mask"]), None)
            acc = next((m for m in self.modes if m["t_s"] >= t_f - 1e-12 and m["mode"] != 0), None)
            within = self.last_t is not None and t_f <= self.last_t
            out.append({"kind": f.get("kind"), "time_s": t_f, "in_log": within,
                        "detected_t_s": det["t_s"] if det else None,
                        "detection_delay_s": det["t_s"] - t_f if det else None,
                        "remedy_t_s": acc["t_s"] if acc else None,
                        "remedy_mode": acc["mode"] if acc else None,
                        "remedy_delay_s": acc["t_s"] - t_f if acc else None})
        return out

    def result(self, **extra) -> dict:
        span = (self.last_t - self.first_t) if self.records else 0.0
        stamp_span = (self.last_stamp - self.first_stamp) if self.records else 0
        return {
            "records": self.records, "first_seq": self.first_seq, "last_seq": self.last_seq,
            "missing_records": self.missing, "seq_gaps": self.gaps,
            "first_t_s": self.first_t, "last_t_s": self.last_t,
            "duration_s": span + self.period_s if self.records else 0.0,
            "first_stamp_ns": self.first_stamp, "last_stamp_ns": self.last_stamp,
            "rate_hz": (self.records - 1) / (stamp_span * 1e-9) if self.records > 1 and stamp_span > 0 else None,
            "clamped_cycles": self.clamped_cycles, "overrun_cycles": self.overrun_cycles,
            "alarms": self.alarms, "modes": self.modes, "decisions": self.decisions,
            "faults": self.fault_report(), "events": self.events, "safe_stops": self.safe_stops,
            "stop": self.stop,
            "timing": {
                "wake_latency_us": dict(self.wake.summary().as_dict(), histogram=self.wake.to_dict()),
                "tasks": {t: dict(h.summary().as_dict(), overruns=self.overruns[t], skipped=self.skipped[t],
                                  histogram=h.to_dict()) for t, h in self.task_h.items()},
            },
            **extra,
        }


_MODE_NAMES = {m.value: m.name.lower() for m in Mode}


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
        self.summary = RunSummary(self.columns, self.task_names, scenario_faults, self.period_s, lockstep=lockstep)
        self._jsc = JointStateCdr()
        self._encode_row = cycle_json_encoder(self.columns, [is_integer_column(c) for c in self.columns])
        jc = [("q2_meas_rad", "q3_meas_rad"), ("qd2_est_rad_s", "qd3_est_rad_s"),
              ("tau2_actual_nm", "tau3_actual_nm")]
        self._joint_ix = [tuple(self.ix.get(c) for c in pair) for pair in jc]
        self._last_stamp = 0
        self._window = self._new_window(None)
        self.messages = 0

    # -- rows -----------------------------------------------------------------------------------
    def _new_window(self, t0):
        return {"t0": t0, "cycles": 0, "wake": Histogram(), "tasks": {t: Histogram() for t in self.task_names},
                "overruns": {t: 0 for t in self.task_names}, "overrun_cycles": 0, "missing": 0, "last_seq": None}

    def write_rows(self, rows: np.ndarray) -> None:
        if len(rows) == 0:
            return
        sm = self.summary
        before = (len(sm.alarms), len(sm.modes), len(sm.decisions))
        sm.add_rows(rows)
        self._write_rows(rows)
        # Changes of alarm mask, mode and decision, as events derived from the record.
        for kind, lst, n0 in (("alarm", sm.alarms, before[0]), ("mode", sm.modes, before[1]),
                              ("decision", sm.decisions, before[2])):
            for tr in lst[n0:]:
                ev = dict(tr, kind=kind, source="record")
                if kind == "mode":
                    ev["mode_name"] = _MODE_NAMES.get(tr["mode"], str(tr["mode"]))
                self.write_event(ev, tr["cycle"], tr["stamp_ns"], count=False)

    def _write_rows(self, rows: np.ndarray) -> None:
        ix = self.ix
        i_seq, i_stamp, i_t = ix["seq"], ix["stamp_ns"], ix["t_s"]
        i_wake = ix.get("wake_latency_us")
        i_om, i_sm = ix.get("overrun_mask"), ix.get("skipped_mask")
        task_cols = [(t, ix.get(f"{t}_us"), b) for b, t in enumerate(self.task_names)]
        encode_row = self._encode_row
        add_msg, ch_cycle, ch_joints = self.mcap.add_message, self.ch_cycle, self.ch_joints
        enc = self._jsc.encode
        (p2, p3), (v2, v3), (e2, e3) = self._joint_ix
        joints_ok = ch_joints is not None and None not in (p2, p3, v2, v3, e2, e3)
        win = self._window
        interval = self.log.timing_interval_s
        for r in rows.tolist():
            stamp = int(r[i_stamp]) if r[i_stamp] == r[i_stamp] else self._last_stamp
            self._last_stamp = stamp
            seq = int(r[i_seq])
            log_time = max(stamp, 0)
            add_msg(ch_cycle, log_time, encode_row(r), log_time, seq & 0xFFFFFFFF)
            if joints_ok:
                add_msg(ch_joints, log_time, enc(log_time, (r[p2], r[p3]), (r[v2], r[v3]), (r[e2], r[e3])),
                        log_time, seq & 0xFFFFFFFF)
            self.messages += 2 if joints_ok else 1
            # Timing window (by loop time t_s).
            t = r[i_t]
            if win["t0"] is None:
                win["t0"] = t
            elif t - win["t0"] >= interval - 1e-9:
                self._emit_window(win, log_time)
                win = self._window = self._new_window(t)
            if win["last_seq"] is not None and seq - win["last_seq"] > 1:
                win["missing"] += seq - win["last_seq"] - 1
            win["last_seq"] = seq
            win["cycles"] += 1
            if i_wake is not None and not self.lockstep and r[i_wake] == r[i_wake]:
                win["wake"].add(r[i_wake])
            om = int(r[i_om]) if i_om is not None and r[i_om] == r[i_om] else 0
            sm = int(r[i_sm]) if i_sm is not None and r[i_sm] == r[i_sm] else 0
            if om:
                win["overrun_cycles"] += 1
            for name, c, b in task_cols:
                if om >> b & 1:
                    win["overruns"][name] += 1
                if c is not None and not (sm >> b & 1) and r[c] == r[c]:
                    win["tasks"][name].add(r[c])
            win["t_end"] = t

    def _emit_window(self, win, log_time) -> None:
        if not win["cycles"]:
            return
        msg = {"t_s": win["t0"], "window_s": win.get("t_end", win["t0"]) - win["t0"] + self.period_s,
               "cycles": win["cycles"], "wake_latency_us": _pct(win["wake"]),
               "tasks": {t: _pct(h) for t, h in win["tasks"].items()}, "overruns": win["overruns"],
               "overrun_cycles": win["overrun_cycles"], "missing_records": win["missing"]}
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


# -- reading ----------------------------------------------------------------------------------
class LogError(Exception):
    """A log cannot be read (missing, empty, not MCAP, no rtcore records); str() names the file."""


@dataclass
class RawRecord:
    offset: int
    opcode: int
    length: int
    body: bytes | None          # None: the record is cut off (truncated file)


def iter_raw_records(path) -> Iterator[RawRecord]:
    """Every top-level MCAP record in file order, framing only (opcode, length, body).

    Stops at the end of the file or at a record cut off by it (yielded with ``body=None``).
    Raises LogError for a missing, empty or non-MCAP file."""
    path = Path(path)
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror}") from None
    with fh:
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            raise LogError(f"{path}: empty file")
        magic = fh.read(8)
        if magic != MCAP_MAGIC[: len(magic)] or len(magic) < 8:
            if magic == MCAP_MAGIC[: len(magic)]:
                yield RawRecord(0, -1, 8, None)
                return
            raise LogError(f"{path}: not an MCAP file (bad magic bytes)")
        off = 8
        while off < size:
            head = fh.read(9)
            if len(head) < 9:
                yield RawRecord(off, head[0] if head else -1, -1, None)
                return
            opcode, length = struct.unpack("<BQ", head)
            if off + 9 + length > size:
                yield RawRecord(off, opcode, length, None)
                return
            body = fh.read(length)
            yield RawRecord(off, opcode, length, body)
            off += 9 + length
            if opcode == 0x02:      # footer: the closing magic follows
                return


def parse_record(rec: RawRecord):
    """An mcap.records object from a complete raw record (mcap's own parsers), or None."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import (
        Attachment,
        AttachmentIndex,
        Channel,
        Chunk,
        ChunkIndex,
        DataEnd,
        Footer,
        Header,
        Message,
        MessageIndex,
        Metadata,
        MetadataIndex,
        Schema,
        Statistics,
        SummaryOffset,
    )

    table = {0x01: Header, 0x02: Footer, 0x03: Schema, 0x04: Channel, 0x05: Message, 0x06: Chunk,
             0x07: MessageIndex, 0x08: ChunkIndex, 0x09: Attachment, 0x0A: AttachmentIndex,
             0x0B: Statistics, 0x0C: Metadata, 0x0D: MetadataIndex, 0x0E: SummaryOffset, 0x0F: DataEnd}
    cls = table.get(rec.opcode)
    if cls is None or rec.body is None:
        return None
    stream = ReadDataStream(io.BytesIO(rec.body))
    return cls.read(stream, rec.length) if cls is Message else cls.read(stream)


def chunk_records(chunk, *, partial: bool = False):
    """(records, complete) inside a chunk: Schema, Channel and Message objects.

    ``partial``: the chunk's data is cut off; decode what the zstd stream gives and keep
    every complete record. A complete chunk's CRC is checked (ValueError on mismatch)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Message, Schema

    if chunk.compression == "zstd":
        import zstandard

        if partial:
            data = zstandard.ZstdDecompressor().decompressobj().decompress(chunk.data)
        else:
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if not partial and chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    out = []
    off, n = 0, len(data)
    while off + 9 <= n:
        opcode, length = struct.unpack_from("<BQ", data, off)
        if off + 9 + length > n:
            return out, False
        body = data[off + 9: off + 9 + length]
        s = ReadDataStream(io.BytesIO(body))
        if opcode == 0x05:
            out.append(Message.read(s, length))
        elif opcode == 0x03:
            out.append(Schema.read(s))
        elif opcode == 0x04:
            out.append(Channel.read(s))
        off += 9 + length
    return out, off == n


def partial_chunk(rec: RawRecord, path):
    """The Chunk header and the data present of a chunk record cut off at the end of ``path``."""
    from mcap.records import Chunk

    with open(path, "rb") as fh:
        fh.seek(rec.offset + 9)
        body = fh.read()
    # Chunk: start u64, end u64, uncompressed size u64, crc u32, compression str, records u64 + bytes
    if len(body) < 28:
        return None
    start, end, usize, crc = struct.unpack_from("<QQQI", body, 0)
    (clen,) = struct.unpack_from("<I", body, 28)
    o = 32 + clen
    if len(body) < o + 8:
        return None
    compression = body[32:o].decode(errors="replace")
    return Chunk(compression=compression, data=body[o + 8:], message_end_time=end, message_start_time=start,
                 uncompressed_crc=crc, uncompressed_size=usize)


@dataclass
class ScanResult:
    """Everything a tolerant read of a log gives back."""

    schemas: dict = field(default_factory=dict)       # id -> Schema
    channels: dict = field(default_factory=dict)      # id -> Channel
    metadata: dict = field(default_factory=dict)      # name -> {key: value}
    attachments: list = field(default_factory=list)
    header = None
    complete_chunks: int = 0
    truncated_at: int | None = None


def scan(path, *, topics=None, on_message=None, partial: bool = True, progress=None) -> ScanResult:
    """Read ``path`` front to back (works on a cut-off file): schemas, channels, metadata,
    attachments; every message of ``topics`` (None: all) goes to ``on_message(channel, message, schema)``.
    ``partial``: also salvage complete messages of a chunk cut off by the end of the file."""
    from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema

    res = ScanResult()
    size = Path(path).stat().st_size if Path(path).exists() else 0
    want = None if topics is None else set(topics)

    def handle(obj):
        if isinstance(obj, Schema):
            res.schemas[obj.id] = obj
        elif isinstance(obj, Channel):
            res.channels[obj.id] = obj
        elif isinstance(obj, Message) and on_message is not None:
            ch = res.channels.get(obj.channel_id)
            if ch is not None and (want is None or ch.topic in want):
                on_message(ch, obj, res.schemas.get(ch.schema_id))

    for rec in iter_raw_records(path):
        if progress is not None:
            progress(rec.offset, size)
        if rec.body is None:
            res.truncated_at = rec.offset
            if partial and rec.opcode == 0x06:
                ch = partial_chunk(rec, path)
                if ch is not None:
                    try:
                        salvaged = chunk_records(ch, partial=True)[0]
                    except (ValueError, EOFError, struct.error):
                        salvaged = []          # the cut-off chunk gives nothing back
                    for obj in salvaged:
                        handle(obj)
            break
        obj = parse_record(rec)
        if isinstance(obj, Chunk):
            for o in chunk_records(obj)[0]:
                handle(o)
            res.complete_chunks += 1
        elif isinstance(obj, Metadata):
            res.metadata[obj.name] = dict(obj.metadata)
        elif isinstance(obj, Attachment):
            res.attachments.append(obj)
        elif isinstance(obj, Header):
            res.header = obj
        else:
            handle(obj)
    return res


class LoggedLayout(RecordLayout):
    """The record layout as a log recorded it (its columns may differ from today's)."""

    def __init__(self, columns, task_names):
        self.task_names = tuple(task_names)
        self.columns = tuple(columns)
        self.index = {c: i for i, c in enumerate(self.columns)}


@dataclass
class LogData:
    """A log's cycles as rows (the recorded layout), its metadata and events."""

    path: Path
    rows: np.ndarray
    layout: LoggedLayout
    metadata: dict
    events: list
    scan: ScanResult

    def meta_json(self, record: str, key: str, default=None):
        v = self.metadata.get(record, {}).get(key)
        return json.loads(v) if v is not None else default

    @property
    def rate_hz(self) -> float:
        return float(self.metadata.get(META_RUN, {}).get("rate_hz", 1000.0))

    @property
    def summary(self) -> dict | None:
        s = self.metadata.get(META_SUMMARY, {}).get("json")
        return json.loads(s) if s else None


def read_log(path, *, progress=None) -> LogData:
    """All ``/rtcore/cycle`` rows of a log (tolerant of a cut-off file), plus metadata and events."""
    path = Path(path)
    chunks: list[list] = []
    events: list[dict] = []
    state = {"cols": None}

    def on_message(ch, msg, _schema):
        if ch.topic == TOPIC_CYCLE:
            d = json.loads(msg.data)
            if state["cols"] is None:
                state["cols"] = list(d)
            chunks.append([math.nan if d.get(c) is None else d[c] for c in state["cols"]])
        elif ch.topic == TOPIC_EVENTS:
            events.append(json.loads(msg.data))

    res = scan(path, topics=(TOPIC_CYCLE, TOPIC_EVENTS), on_message=on_message, progress=progress)
    layout_meta = res.metadata.get(META_LAYOUT)
    if layout_meta is None and state["cols"] is None:
        raise LogError(f"{path}: no rtcore records (no {META_LAYOUT} metadata and no {TOPIC_CYCLE} messages)")
    cols = json.loads(layout_meta["columns"]) if layout_meta else state["cols"]
    tasks = json.loads(layout_meta["task_names"]) if layout_meta else \
        [c[:-3] for c in cols if c.endswith("_us") and c not in ("wake_latency_us", "compute_us")]
    if state["cols"] is not None and state["cols"] != cols:
        order = [state["cols"].index(c) if c in state["cols"] else None for c in cols]
        chunks = [[r[i] if i is not None else math.nan for i in order] for r in chunks]
    rows = np.array(chunks, dtype=np.float64).reshape(len(chunks), len(cols))
    return LogData(path, rows, LoggedLayout(cols, tasks), res.metadata, events, res)
