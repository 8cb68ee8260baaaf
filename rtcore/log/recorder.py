"""The control thread's side of the MCAP log: ``McapRecorder.put(row)`` copies the loop's
row into a shared-memory ring and publishes its write count; the writer process does the
rest (``rtcore.log.writer``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from rtcore import jsonout
from rtcore.log.metadata import run_metadata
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
    FRAME_DTYPE,
    FRAME_ERROR,
    FRAME_EXTENDED,
    FRAME_REMOTE,
    FRAME_RX,
    ShmRing,
)
from rtcore.log.summary import SummarySpec, end_of_run
from rtcore.log.writer import EXIT_LIVE_FAILED, LogConfig, WriterSpec, run_epoch_ns
from rtcore.records import RecordLayout


class RecorderError(RuntimeError):
    """The log cannot be written (bad path, writer process died)."""







# -- the control thread's side ---------------------------------------------------------------
class McapRecorder:
    """A record sink (``put(row)``) that writes an MCAP log from a writer process.

    ``layout``: the loop's RecordLayout; ``metadata``: {record name: {key: str}} written at
    the start (see ``run_metadata``); ``attachments``: [(name, media_type, bytes)];
    ``lossless``: wait for ring space instead of dropping (lockstep runs only);
    ``live``: (host, port) to serve the channels on over the Foxglove WebSocket protocol, from
    the writer process (rtcore.log.live); ``path`` None: the live view only, no file.
    Use as ``start()`` ... ``mark_start(epoch_ns)`` ... ``put`` / ``event`` / ``put_frame`` ...
    ``close(stop=...)``.
    """

    def __init__(self, path, layout: RecordLayout, *, log: LogConfig = LogConfig(), lossless: bool = False,
                 metadata: dict | None = None, attachments=(), scenario_faults=(), rate_hz: float = 1000.0,
                 live: tuple[str, int] | None = None):
        self.path = Path(path) if path is not None else None
        self.live = tuple(live) if live is not None else None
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
        self.live_port: int | None = None        # the port bound (after start)
        self._live_stats: dict | None = None

    # lifecycle --------------------------------------------------------------------------
    def start(self, timeout_s: float = 30.0) -> McapRecorder:
        try:
            if self.path is not None:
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
        # Until the run's own (mark_start): a lossless (lockstep) log takes the fixed epoch.
        self.mark_start(run_epoch_ns(self.lossless))
        spec = WriterSpec(str(self.path) if self.path is not None else None, tuple(self.layout.columns),
                          tuple(self.layout.task_names), self.rows.spec(), self.events.spec(), self.frames.spec(),
                          dataclasses.asdict(lg), self.metadata, self.attachments, self.scenario_faults,
                          self.rate_hz, self.live)
        # A plain interpreter running only the writer (not multiprocessing's spawn, which
        # re-imports the caller's __main__): nothing of the control process is shared but the rings.
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(
            [str(Path(__file__).resolve().parents[2]), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        self._proc = subprocess.Popen(
            [sys.executable, "-c", "from rtcore.log.writer import _writer_entry; _writer_entry()"],
            stdin=subprocess.PIPE, env=env)
        self._proc.stdin.write(pickle.dumps(dataclasses.asdict(spec)))
        self._proc.stdin.close()
        deadline = time.monotonic() + timeout_s
        while not self.rows.ctl[_READY]:
            if self._proc.poll() is not None:
                code = self._proc.returncode
                self._proc = None
                self._cleanup()
                if code == EXIT_LIVE_FAILED:
                    raise RecorderError(f"--live {self.live[0]}:{self.live[1]}: cannot listen there "
                                        "(in use, or not an address of this machine)")
                raise RecorderError(f"{self.path}: the MCAP writer process failed to start (exit code {code})")
            if time.monotonic() > deadline:
                self._proc.kill()
                self._proc.wait()
                self._proc = None
                self._cleanup()
                raise RecorderError(f"{self.path}: the MCAP writer process did not start in {timeout_s:g} s")
            time.sleep(0.005)
        if self.live is not None:
            self.live_port = int(self.rows.ctl[_LIVE_PORT])
        return self

    def live_stats(self) -> dict | None:
        """The live view's {address, clients (connected so far), sent, dropped} messages, as the
        writer last reported it (final after ``close``); None without a live view."""
        if self.live is None:
            return None
        if self.rows is not None:
            c = self.rows.ctl
            self._live_stats = {"address": f"{self.live[0]}:{self.live_port}", "clients": int(c[_LIVE_CLIENTS]),
                                "sent": int(c[_LIVE_SENT]), "dropped": int(c[_LIVE_DROPPED])}
        return self._live_stats

    def mark_start(self, epoch_ns: int) -> None:
        """The run's time base: Unix ns of loop time 0 (rtcore.log.writer.run_epoch_ns), given
        before the first ``put``; the writer stamps every message from it."""
        if self.rows is not None:
            self.rows.ctl[_EPOCH] = int(epoch_ns)
            self.rows.ctl[_EPOCH_SET] = 1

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
        self.live_stats()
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
        # What the rows cannot say (the last cycle's record time, the work cycle in use at the
        # end): the writer's summary finishes the figures with it, as rtcore sim's report does.
        stop["end_of_run"] = end_of_run(loop, result)
        self.close(stop=stop)


def start_run_log(path, cfg, scenario, loop, *, backend: str = "", log: LogConfig = LogConfig(),
                  extra: dict | None = None, live: tuple[str, int] | None = None) -> McapRecorder:
    """Start recording ``loop`` (a ControlLoop with its executive made) to ``path`` (None: no
    file) and serving it on ``live``: the recorder becomes (or joins) the loop's sink; lossless
    when the executive's clock is lockstep."""
    lossless = bool(loop.executive is not None and loop.executive.clock.is_lockstep)
    sup = getattr(loop, "supervisor", None)
    traj = loop.trajectory
    extra = {"accommodation": bool(getattr(loop, "accommodation", True)),
             "trajectory": {"samples": traj.samples, "repeat": bool(traj.repeat),
                            "loop_start": int(getattr(traj, "loop_start", 0))},
             "supervisor_priority": sup.priority.value if sup is not None else None,
             # What the summary's figures are computed against (rtcore.log.summary.SummarySpec):
             # the writer, rtlog info / recover and rtcore sim's report use the same.
             "summary_spec": SummarySpec.from_run(cfg, scenario, loop).as_dict(), **(extra or {})}
    meta, attachments, faults = run_metadata(cfg, scenario, layout=loop.layout, kp=loop.controller.kp,
                                             kv=loop.controller.kv, backend=backend, lossless=lossless,
                                             extra=extra)
    rec = McapRecorder(path, loop.layout, log=log, lossless=lossless, metadata=meta, attachments=attachments,
                       scenario_faults=faults, rate_hz=cfg.timing.rate_hz, live=live).start()
    loop.sink = rec.tee(loop.sink) if loop.sink is not None else rec
    return rec


class SinkTee:
    """Several record sinks as one: rows and ``event`` to every sink that takes them,
    ``put_frame`` to the recorder among them."""

    def __init__(self, *sinks):
        self.sinks = sinks
        self._puts = tuple(s.put for s in sinks)
        self._events = tuple(s.event for s in sinks if hasattr(s, "event"))
        rec = [s for s in sinks if isinstance(s, McapRecorder)]
        self.recorder = rec[0] if rec else None

    def put(self, row) -> None:
        for put in self._puts:
            put(row)

    def event(self, kind: str, **fields) -> None:
        for event in self._events:
            event(kind, **fields)

    def put_frame(self, *args, **kw) -> None:
        if self.recorder is not None:
            self.recorder.put_frame(*args, **kw)






def recorder_of(sink) -> McapRecorder | None:
    """The McapRecorder a loop's sink is, or holds (a SinkTee); None if it has none."""
    if isinstance(sink, McapRecorder):
        return sink
    return getattr(sink, "recorder", None)
