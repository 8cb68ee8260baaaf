"""``rtlog``: inspect, plot, export, check and repair rtcore MCAP logs.

    rtlog info LOG              channels, counts, duration, gaps, faults, delays, timing
    rtlog plot LOG --out PNG    the paper's figures from a log (or --signals COL,...)
    rtlog export LOG            one channel as CSV (or parquet, with pyarrow)
    rtlog jitter LOG [--out PNG] wake-up latency and per-task time percentiles, overruns
    rtlog doctor LOG            structure check; names the damage
    rtlog recover LOG OUT       rebuild a readable, indexed file from a cut-off one

``info`` and ``jitter`` read the summary section and the ``rtcore.summary`` metadata
record written at close (constant time whatever the length of the run); on a file
without them (cut off by a crash) they fall back to a streaming scan and say so.
A missing, empty or non-MCAP file is one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import struct
import sys
import time
import zlib
from pathlib import Path

import numpy as np

from drivers.mcap_log import (
    LOG_CHANNEL_DOCS,
    META_CONFIG,
    META_LAYOUT,
    META_RUN,
    META_SCENARIO,
    META_SOFTWARE,
    META_SUMMARY,
    TOPIC_CYCLE,
    LogConfig,
    LogError,
    RunSummary,
    chunk_records,
    iter_raw_records,
    parse_record,
    partial_chunk,
    read_log,
    scan,
)
from rtcore import jsonout
from rtcore.timing import Histogram

EXIT_OK, EXIT_DAMAGED, EXIT_USAGE = 0, 1, 2
_OPCODE_NAMES = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message",
                 0x06: "chunk", 0x07: "message index", 0x08: "chunk index", 0x09: "attachment",
                 0x0A: "attachment index", 0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata index",
                 0x0E: "summary offset", 0x0F: "data end"}


class Progress:
    """A one-line progress indicator on stderr (only when stderr is a terminal, or forced)."""

    def __init__(self, label: str, force: bool | None = None):
        self.label = label
        self.on = sys.stderr.isatty() if force is None else force
        self._last = 0.0
        self.shown = False

    def __call__(self, done: float, total: float) -> None:
        if not self.on or not total:
            return
        now = time.monotonic()
        if now - self._last >= 0.25:
            self._last = now
            self.shown = True
            print(f"\r{self.label}: {100.0 * done / total:5.1f} %", end="", file=sys.stderr, flush=True)

    def done(self) -> None:
        if self.shown:
            print("\r" + " " * (len(self.label) + 12) + "\r", end="", file=sys.stderr, flush=True)


# -- info -------------------------------------------------------------------------------------
def _indexed_summary(path: Path):
    """(mcap Summary, {metadata name: dict}, header) from the summary section, or None if the file
    has none (cut off) or it cannot be read."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            header = reader.get_header()
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            return summary, metadata, header
    except (McapError, ValueError, EOFError, OSError, KeyError, IndexError, Exception):  # noqa: BLE001
        return None


def _config_plain(metadata: dict) -> dict:
    import yaml

    text = metadata.get(META_CONFIG, {}).get("yaml")
    try:
        return yaml.safe_load(text) if text else {}
    except yaml.YAMLError:
        return {}


def log_info(path, *, progress=None) -> dict:
    """What ``rtlog info`` reports, as data."""
    path = Path(path)
    next(iter(iter_raw_records(path)), None)   # missing / empty / not MCAP -> LogError
    t0 = time.perf_counter()
    size = path.stat().st_size
    got = _indexed_summary(path)
    out: dict = {"file": str(path), "size_bytes": size}
    if got is not None:
        summary, metadata, header = got
        st = summary.statistics
        counts = st.channel_message_counts
        out.update(indexed=True, library=header.library, profile=header.profile,
                   messages=st.message_count, chunks=st.chunk_count,
                   attachments=[a.name for a in summary.attachment_indexes],
                   start_ns=st.message_start_time, end_ns=st.message_end_time)
        channels = summary.channels
        schemas = summary.schemas
        run = json.loads(metadata[META_SUMMARY]["json"]) if META_SUMMARY in metadata else None
    else:
        counts: dict = {}
        metadata_rows = []
        state = {"summary": None, "start": None, "end": None}

        def on_message(ch, msg, _schema):
            counts[ch.id] = counts.get(ch.id, 0) + 1
            state["start"] = msg.log_time if state["start"] is None else min(state["start"], msg.log_time)
            state["end"] = msg.log_time if state["end"] is None else max(state["end"], msg.log_time)
            if ch.topic == TOPIC_CYCLE:
                metadata_rows.append(msg.data)

        res = scan(path, on_message=on_message, progress=progress)
        metadata = res.metadata
        channels, schemas = res.channels, res.schemas
        run = _summary_from_rows(metadata_rows, metadata)
        out.update(indexed=False, library=res.header.library if res.header else "",
                   profile=res.header.profile if res.header else "",
                   messages=sum(counts.values()), chunks=res.complete_chunks,
                   attachments=[a.name for a in res.attachments], start_ns=state["start"], end_ns=state["end"],
                   truncated_at=res.truncated_at,
                   note="no summary section (the writer did not finish): scanned the whole file; "
                        "`rtlog recover` rebuilds an indexed file")
    out["channels"] = [
        {"topic": c.topic, "messages": int(counts.get(cid, 0)), "message_encoding": c.message_encoding,
         "schema": schemas[c.schema_id].name if c.schema_id in schemas else "",
         "schema_encoding": schemas[c.schema_id].encoding if c.schema_id in schemas else ""}
        for cid, c in sorted(channels.items())]
    out["software"] = metadata.get(META_SOFTWARE, {})
    out["scenario"] = metadata.get(META_SCENARIO, {}).get("name")
    out["config_source"] = metadata.get(META_CONFIG, {}).get("source")
    rm = metadata.get(META_RUN, {})
    out["run"] = {k: rm.get(k) for k in ("rate_hz", "backend", "lossless", "started_utc", "kp", "kv") if k in rm}
    n_cycle = next((ch["messages"] for ch in out["channels"] if ch["topic"] == TOPIC_CYCLE), 0)
    if out.get("start_ns") is not None and out.get("end_ns") is not None:
        period = 1.0 / float(rm.get("rate_hz", 1000.0))
        out["duration_s"] = (out["end_ns"] - out["start_ns"]) * 1e-9 + period if n_cycle else 0.0
        out["rate_hz"] = (n_cycle - 1) / ((out["end_ns"] - out["start_ns"]) * 1e-9) \
            if n_cycle > 1 and out["end_ns"] > out["start_ns"] else None
    out["cycles"] = n_cycle
    if run is not None:
        out["records"] = run.get("records")
        out["sequence_gaps"] = len(run.get("seq_gaps", []))
        out["missing_records"] = run.get("missing_records")
        out["first_gaps"] = run.get("seq_gaps", [])[:10]
        out["dropped"] = {k: run.get(k) for k in ("dropped_rows", "dropped_events", "dropped_frames") if k in run}
        out["faults"] = run.get("faults", [])
        out["alarm_onsets"] = sum(1 for a in run.get("alarms", []) if a.get("mask"))
        out["first_alarm"] = next((a for a in run.get("alarms", []) if a.get("mask")), None)
        out["mode_changes"] = run.get("modes", [])[:20]
        out["decisions"] = len(run.get("decisions", []))
        out["events"] = run.get("events", {})
        out["safe_stops"] = run.get("safe_stops", [])
        stop = run.get("stop") or {}
        out["stop"] = {k: stop.get(k) for k in ("reason", "detail", "cycles") if k in stop}
        out["clamped_cycles"] = run.get("clamped_cycles")
        out["overrun_cycles"] = run.get("overrun_cycles")
        tm = run.get("timing", {})
        out["timing"] = {"wake_latency_us": _strip_hist(tm.get("wake_latency_us", {})),
                         "tasks": {t: _strip_hist(v) for t, v in tm.get("tasks", {}).items()}}
        out["writer"] = run.get("writer")
    out["info_s"] = time.perf_counter() - t0
    return out


def _strip_hist(d: dict) -> dict:
    return {k: v for k, v in d.items() if k != "histogram"}


def _summary_from_rows(cycle_messages, metadata) -> dict | None:
    """rtcore.summary recomputed from decoded /rtcore/cycle messages (when the writer never wrote it)."""
    lm = metadata.get(META_LAYOUT)
    if lm is None or not cycle_messages:
        return None
    cols = json.loads(lm["columns"])
    tasks = json.loads(lm["task_names"])
    rate = float(metadata.get(META_RUN, {}).get("rate_hz", 1000.0))
    faults = []
    sc = metadata.get(META_SCENARIO, {}).get("yaml")
    if sc:
        import yaml

        faults = (yaml.safe_load(sc) or {}).get("faults", []) or []
    rs = RunSummary(cols, tasks, faults, 1.0 / rate,
                    lockstep=metadata.get(META_RUN, {}).get("lossless") == "true")
    for i in range(0, len(cycle_messages), 8192):
        rows = np.array([[math.nan if (v := d.get(c)) is None else v for c in cols]
                         for d in map(json.loads, cycle_messages[i:i + 8192])], dtype=np.float64)
        rs.add_rows(rows)
    return rs.result(recomputed=True)


def _fmt(v, spec=".4g") -> str:
    return "-" if v is None else format(v, spec)


def print_info(r: dict) -> None:
    print(f"{r['file']}: {r['size_bytes'] / 1e6:.2f} MB, {r['messages']} messages in {r['chunks']} chunks, "
          f"{'indexed' if r['indexed'] else 'NOT indexed'}")
    if not r["indexed"]:
        print(f"  note: {r['note']}" + (f" (cut off at byte {r['truncated_at']})" if r.get("truncated_at") else ""))
    sw = r.get("software", {})
    print(f"  software: rtcore {sw.get('rtcore', '?')} ({sw.get('git_describe') or 'no git'}), "
          f"writer {r.get('library', '')}")
    if r.get("scenario") or r.get("config_source"):
        print(f"  scenario: {r.get('scenario')}   config: {r.get('config_source')}")
    print(f"  duration {_fmt(r.get('duration_s'), '.3f')} s, {r['cycles']} cycles, rate {_fmt(r.get('rate_hz'), '.1f')} Hz")
    print("  channel                messages  encoding  schema")
    for c in r["channels"]:
        print(f"  {c['topic']:<22}{c['messages']:>9}  {c['message_encoding']:<8}  {c['schema']} ({c['schema_encoding']})")
    if "records" not in r:
        print("  (no rtcore records: no per-run summary)")
        return
    gaps = r["sequence_gaps"]
    print(f"  sequence: {gaps} gap(s), {r['missing_records']} missing record(s); dropped {r.get('dropped') or {}}")
    for g in r.get("first_gaps", [])[:5]:
        print(f"    after seq {g[0]}: {g[1]} missing")
    for f in r.get("faults", []):
        print(f"  fault {f['kind']} at t = {f['time_s']:g} s: detected {_fmt(f['detected_t_s'], '.3f')} s "
              f"(delay {_fmt(f['detection_delay_s'], '.3f')} s), first remedy "
              f"{_fmt(f['remedy_t_s'], '.3f')} s (delay {_fmt(f['remedy_delay_s'], '.3f')} s)")
    fa = r.get("first_alarm")
    print(f"  alarms: {r['alarm_onsets']} onset(s)" + (f", first at t = {fa['t_s']:.3f} s (mask {fa['mask']})"
                                                       if fa else ""))
    for m in r.get("mode_changes", [])[:5]:
        print(f"  mode {m['from']} -> {m['mode']} at t = {m['t_s']:.3f} s (cycle {m['cycle']})")
    for s in r.get("safe_stops", []):
        print(f"  SAFE STOP: {s.get('reason')} {s.get('detail', '')}")
    st = r.get("stop", {})
    print(f"  stop: {st.get('reason', '?')} {st.get('detail') or ''}".rstrip())
    print(f"  clamped cycles {r['clamped_cycles']}, overrun cycles {r['overrun_cycles']}")
    print("  timing [us]        median      p99      max  overruns")
    wl = r["timing"]["wake_latency_us"]
    print(f"  {'wake latency':<16}{_fmt(wl.get('median'), '9.1f')}{_fmt(wl.get('p99'), '9.1f')}"
          f"{_fmt(wl.get('max'), '9.1f')}")
    for t, s in r["timing"]["tasks"].items():
        print(f"  {t:<16}{_fmt(s.get('median'), '9.1f')}{_fmt(s.get('p99'), '9.1f')}{_fmt(s.get('max'), '9.1f')}"
              f"{s.get('overruns', 0):10d}")
    w = r.get("writer") or {}
    if w.get("cpu_us_per_cycle") is not None:
        print(f"  writer: {w['cpu_us_per_cycle']:.1f} us CPU per cycle ({w['cpu_s']:.2f} s)")


# -- plot -------------------------------------------------------------------------------------
def _scenario_fault_time(metadata) -> float | None:
    import yaml

    sc = metadata.get(META_SCENARIO, {}).get("yaml")
    if not sc:
        return None
    faults = (yaml.safe_load(sc) or {}).get("faults") or []
    return float(faults[0]["time_s"]) if faults else None


def signals_figure(rows, layout, signals, out_png, *, title: str = "") -> None:
    """One panel per signal (record column) against t_s."""
    from rtcore.plots import _pyplot

    plt = _pyplot()
    t = layout.col(rows, "t_s")
    fig, axes = plt.subplots(len(signals), 1, figsize=(11, 2.2 * len(signals) + 0.6), sharex=True, squeeze=False)
    for ax, s in zip(axes[:, 0], signals):
        ax.plot(t, layout.col(rows, s), lw=0.8)
        ax.set_ylabel(s, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t [s]")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


# -- jitter -----------------------------------------------------------------------------------
def jitter_data(path, *, progress=None) -> dict:
    """{series: Histogram} of wake-up latency and per-task time, overruns, budgets."""
    got = _indexed_summary(Path(path))
    metadata = got[1] if got is not None else None
    run = json.loads(metadata[META_SUMMARY]["json"]) if metadata and META_SUMMARY in metadata else None
    source = "summary"
    if run is None:
        data = read_log(path, progress=progress)
        metadata = data.metadata
        rs = RunSummary(data.layout.columns, data.layout.task_names, (), 1.0 / data.rate_hz,
                        lockstep=data.meta_json(META_RUN, "lossless", False))
        rs.add_rows(data.rows)
        run = rs.result()
        source = "rows"
    tm = run["timing"]
    budgets = {t: (v or {}).get("budget_us") for t, v in
               (_config_plain(metadata).get("timing", {}).get("tasks", {}) or {}).items()}
    series = {"wake_latency": Histogram.from_dict(tm["wake_latency_us"]["histogram"])}
    overruns = {}
    for t, v in tm["tasks"].items():
        series[t] = Histogram.from_dict(v["histogram"])
        overruns[t] = v.get("overruns", 0)
    return {"series": series, "overruns": overruns, "budgets": budgets, "source": source,
            "overrun_cycles": run.get("overrun_cycles"), "records": run.get("records")}


def jitter_figure(series: dict, budgets: dict, out_png, *, title: str = "") -> None:
    from rtcore.plots import _pyplot

    plt = _pyplot()
    names = [n for n, h in series.items() if h.n]
    fig, axes = plt.subplots(len(names), 1, figsize=(10, 1.9 * len(names) + 0.6), squeeze=False)
    for ax, n in zip(axes[:, 0], names):
        edges, counts = series[n].bins()
        ax.step(edges, counts, where="pre", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylabel(n, fontsize=8)
        for p, ls in ((50, "--"), (99, ":")):
            ax.axvline(series[n].percentile(p), color="k", ls=ls, lw=0.8)
        if budgets.get(n):
            ax.axvline(budgets[n], color="r", lw=1)
    axes[-1, 0].set_xlabel("time [us]  (dashed: median, dotted: p99, red: budget)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


# -- export -----------------------------------------------------------------------------------
def _flatten(d, prefix="", out=None) -> dict:
    out = {} if out is None else out
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            _flatten(v, key + ".", out)
        elif isinstance(v, (list, tuple)):
            for i, x in enumerate(v):
                if isinstance(x, dict):
                    _flatten(x, f"{key}[{i}].", out)
                else:
                    out[f"{key}[{i}]"] = x
        else:
            out[key] = v
    return out


def export_table(path, channel: str, *, progress=None) -> tuple[list[str], list[list]]:
    """(columns, rows) of one channel: JSON messages flattened, ROS 2 messages decoded (mcap_ros2)."""
    recs: list[dict] = []
    decoders = {}

    def on_message(ch, msg, schema):
        if ch.message_encoding == "json":
            d = json.loads(msg.data)
        elif ch.message_encoding == "cdr" and schema is not None:
            dec = decoders.get(ch.id)
            if dec is None:
                from mcap_ros2.decoder import DecoderFactory

                dec = decoders[ch.id] = DecoderFactory().decoder_for("cdr", schema)
            m = dec(msg.data)
            d = {"stamp_ns": m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec}
            for fld in ("position", "velocity", "effort"):
                for name, v in zip(m.name, getattr(m, fld)):
                    d[f"{fld}.{name}"] = v
        else:
            d = {"data_hex": msg.data.hex()}
        recs.append({"log_time_ns": msg.log_time, **_flatten(d)})

    res = scan(path, topics=(channel,), on_message=on_message, progress=progress)
    if not any(c.topic == channel for c in res.channels.values()):
        topics = ", ".join(sorted({c.topic for c in res.channels.values()}))
        raise LogError(f"{path}: no channel {channel!r} (channels: {topics})")
    if channel == TOPIC_CYCLE and META_LAYOUT in res.metadata:
        cols = ["log_time_ns", *json.loads(res.metadata[META_LAYOUT]["columns"])]
    else:
        cols = list(dict.fromkeys(k for r in recs for k in r))
    return cols, [[r.get(c) for c in cols] for r in recs]


# -- doctor and recover ------------------------------------------------------------------------
def doctor(path, *, progress=None) -> dict:
    """Walk the file record by record and name what is wrong with it.

    Findings: cut off (at which byte, inside which record), missing data end / summary /
    footer / closing magic, chunk CRC or decompression failures, summary CRC mismatch,
    statistics that disagree with the messages counted, sequence gaps per channel,
    records the writer dropped (from ``rtcore.summary``)."""
    from mcap.records import Channel, Chunk, DataEnd, Footer, Metadata, Schema, Statistics

    path = Path(path)
    size = path.stat().st_size if path.exists() else 0
    problems: list[str] = []
    notes: list[str] = []
    counts = {"chunks": 0, "messages": 0, "bad_chunks": 0}
    per_channel: dict[int, int] = {}
    channels: dict[int, Channel] = {}
    last_seq: dict[int, int] = {}
    gaps: dict[int, list] = {}
    seen = {"data_end": False, "summary": False, "footer": False, "statistics": None}
    summary_start = None
    metadata: dict = {}
    truncated = None
    footer_rec = None

    def on_msg(m):
        counts["messages"] += 1
        per_channel[m.channel_id] = per_channel.get(m.channel_id, 0) + 1
        if m.sequence:
            prev = last_seq.get(m.channel_id)
            if prev is not None and m.sequence != prev + 1:
                gaps.setdefault(m.channel_id, []).append((prev, m.sequence))
            last_seq[m.channel_id] = m.sequence

    for rec in iter_raw_records(path):
        if progress is not None:
            progress(rec.offset, size)
        if rec.body is None:
            truncated = rec
            break
        if seen["data_end"] and summary_start is None and rec.opcode != 0x02:
            summary_start = rec.offset
            seen["summary"] = True
        try:
            obj = parse_record(rec)
        except Exception as exc:  # noqa: BLE001  (a damaged record: name it and stop)
            problems.append(f"unreadable {_OPCODE_NAMES.get(rec.opcode, hex(rec.opcode))} record at byte "
                            f"{rec.offset}: {exc}")
            break
        if isinstance(obj, Chunk):
            counts["chunks"] += 1
            try:
                inner, _ = chunk_records(obj)
            except Exception as exc:  # noqa: BLE001
                counts["bad_chunks"] += 1
                problems.append(f"chunk at byte {rec.offset}: {exc}")
                continue
            for o in inner:
                if isinstance(o, Channel):
                    channels[o.id] = o
                elif not isinstance(o, Schema):
                    on_msg(o)
        elif isinstance(obj, Channel):
            channels[obj.id] = obj
        elif isinstance(obj, Metadata):
            metadata[obj.name] = dict(obj.metadata)
        elif isinstance(obj, DataEnd):
            seen["data_end"] = True
        elif isinstance(obj, Statistics):
            seen["statistics"] = obj
        elif isinstance(obj, Footer):
            seen["footer"] = True
            footer_rec = (rec, obj)
    if truncated is not None:
        what = _OPCODE_NAMES.get(truncated.opcode, "record header" if truncated.length < 0 else
                                 f"opcode 0x{truncated.opcode:02x}")
        if truncated.opcode == -1 and truncated.length == 8:
            problems.append(f"truncated at byte {size}: inside the leading magic")
        elif truncated.length < 0:
            problems.append(f"truncated at byte {size}: a record header cut off at byte {truncated.offset}")
        else:
            got = size - truncated.offset - 9
            problems.append(f"truncated at byte {size}: inside a {what} record that starts at byte "
                            f"{truncated.offset} ({max(got, 0)} of {truncated.length} bytes present)")
            if truncated.opcode == 0x06:
                ch = partial_chunk(truncated, path)
                n = 0
                if ch is not None:
                    try:
                        n = sum(1 for o in chunk_records(ch, partial=True)[0] if hasattr(o, "sequence"))
                    except Exception:  # noqa: BLE001
                        n = 0
                notes.append(f"the cut-off chunk holds {n} complete message(s) that `rtlog recover` salvages")
    if truncated is None and not seen["footer"]:
        problems.append(f"truncated at byte {size}: the file ends after a complete record, before the footer")
    if not seen["data_end"]:
        problems.append("missing data end record")
    if not seen["footer"]:
        problems.append("missing summary section and footer (the writer did not finish: crash or power loss?)")
    elif footer_rec is not None:
        rec, footer = footer_rec
        with open(path, "rb") as fh:
            fh.seek(rec.offset + 9 + rec.length)
            tail = fh.read(8)
        if tail != b"\x89MCAP0\r\n":
            end = rec.offset + 9 + rec.length
            if len(tail) < 8 and tail == b"\x89MCAP0\r\n"[: len(tail)]:
                problems.append(f"truncated at byte {size}: inside the closing magic after the footer")
            else:
                problems.append(f"missing closing magic after the footer at byte {end}")
        if footer.summary_start == 0:
            problems.append("no summary section (footer says so): no index")
        elif footer.summary_crc:
            with open(path, "rb") as fh:
                fh.seek(footer.summary_start)
                data = fh.read(rec.offset - footer.summary_start)
            crc = zlib.crc32(struct.pack("<BQQQ", 0x02, 20, footer.summary_start, footer.summary_offset_start),
                             zlib.crc32(data))
            if crc != footer.summary_crc:
                problems.append("summary section CRC mismatch")
    stats = seen["statistics"]
    if stats is not None:
        if stats.message_count != counts["messages"]:
            problems.append(f"statistics say {stats.message_count} messages, the chunks hold {counts['messages']}")
        if stats.chunk_count != counts["chunks"]:
            problems.append(f"statistics say {stats.chunk_count} chunks, the file has {counts['chunks']}")
    for cid, g in gaps.items():
        topic = channels[cid].topic if cid in channels else str(cid)
        missing = sum(b - a - 1 for a, b in g if b > a)
        first = ", ".join(f"{a}->{b}" for a, b in g[:5])
        problems.append(f"{topic}: {len(g)} sequence gap(s), {missing} missing message(s) (first: {first})")
    run = json.loads(metadata[META_SUMMARY]["json"]) if META_SUMMARY in metadata else None
    if run is not None:
        for k in ("dropped_rows", "dropped_events", "dropped_frames"):
            if run.get(k):
                problems.append(f"the writer dropped {run[k]} {k.split('_')[1]} (ring full)")
    elif seen["footer"]:
        notes.append(f"no {META_SUMMARY} metadata (not written by rtcore's recorder, or recovered without it)")
    return {"file": str(path), "size_bytes": size, "ok": not problems, "problems": problems, "notes": notes,
            "chunks": counts["chunks"], "messages": counts["messages"],
            "messages_per_channel": {channels[c].topic if c in channels else str(c): n
                                     for c, n in sorted(per_channel.items())},
            "truncated_at": size if truncated is not None else None}


def recover(src, dst, *, progress=None) -> dict:
    """Rebuild a readable, indexed MCAP from ``src`` (typically cut off): every complete chunk,
    the complete messages of a chunk cut off at the end, schemas, channels, metadata and
    attachments. A missing ``rtcore.summary`` is recomputed from the recovered cycles."""
    from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise LogError(f"{dst}: recover writes a new file; give another name")
    size = src.stat().st_size if src.exists() else 0
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: list[tuple[str, dict]] = []
    attachments: list = []
    messages: list[Message] = []
    header = None
    stats = {"complete_chunks": 0, "bad_chunks": 0, "salvaged_messages": 0, "loose_messages": 0}
    truncated = None

    def take(objs, salvaged=False):
        for o in objs:
            if isinstance(o, Schema):
                schemas.setdefault(o.id, o)
            elif isinstance(o, Channel):
                channels.setdefault(o.id, o)
            elif isinstance(o, Message):
                messages.append(o)
                if salvaged:
                    stats["salvaged_messages"] += 1

    for rec in iter_raw_records(src):
        if progress is not None:
            progress(rec.offset, size)
        if rec.body is None:
            truncated = rec
            if rec.opcode == 0x06:
                ch = partial_chunk(rec, src)
                if ch is not None:
                    try:
                        take(chunk_records(ch, partial=True)[0], salvaged=True)
                    except Exception:  # noqa: BLE001, S110  (nothing decodable in the cut-off chunk)
                        pass
            break
        try:
            obj = parse_record(rec)
        except Exception:  # noqa: BLE001
            truncated = rec
            break
        if isinstance(obj, Chunk):
            try:
                take(chunk_records(obj)[0])
                stats["complete_chunks"] += 1
            except Exception:  # noqa: BLE001  (CRC mismatch: the chunk is damaged, skip it)
                stats["bad_chunks"] += 1
        elif isinstance(obj, Header):
            header = obj
        elif isinstance(obj, Metadata):
            if obj.name not in [m[0] for m in metadata]:
                metadata.append((obj.name, dict(obj.metadata)))
        elif isinstance(obj, Attachment):
            attachments.append(obj)
        elif isinstance(obj, Message):
            stats["loose_messages"] += 1
            messages.append(obj)
        elif isinstance(obj, (Schema, Channel)):
            take([obj])
    with open(dst, "wb") as fh:
        w = Writer(fh, chunk_size=LogConfig().chunk_bytes, compression=CompressionType.ZSTD)
        w.start(profile=header.profile if header else "", library=(header.library if header else "") +
                " (rtlog recover)")
        sid_map = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in sorted(schemas.items())}
        cid_map = {cid: w.register_channel(c.topic, c.message_encoding, sid_map.get(c.schema_id, 0),
                                           dict(c.metadata)) for cid, c in sorted(channels.items())}
        names = {m[0] for m in metadata}
        for name, data in metadata:
            w.add_metadata(name, data)
        for a in attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        kept = 0
        for m in messages:
            if m.channel_id in cid_map:
                w.add_message(cid_map[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
                kept += 1
        if META_SUMMARY not in names:
            md = dict(metadata)
            cyc = [m.data for m in messages if channels.get(m.channel_id) is not None and
                   channels[m.channel_id].topic == TOPIC_CYCLE]
            run = _summary_from_rows(cyc, md)
            if run is not None:
                run["recovered_from"] = str(src)
                run["truncated_at"] = size if truncated is not None else None
                w.add_metadata(META_SUMMARY, {"json": jsonout.dumps(run)})
        w.finish()
    return {"source": str(src), "output": str(dst), "messages": kept, **stats,
            "truncated_at": size if truncated is not None else None,
            "channels": len(channels), "metadata": [m[0] for m in metadata]}


# -- the command -----------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtlog", description="Inspect, plot, export, check and repair rtcore MCAP logs "
                                  "(written by `rtcore sim --log`, `rtcore demo`, the daemon).",
        epilog="Channels:\n" + LOG_CHANNEL_DOCS, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    s = sub.add_parser("info", help="channels, counts, duration, gaps, faults, delays, timing",
                       description="Summarise a log from its summary section and rtcore.summary metadata "
                                   "(fast on any length); a file without them is scanned.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=_cmd_info)
    s = sub.add_parser("plot", help="the paper's figures from a log",
                       description="Joint angles desired vs actual, error against tolerance, torques against "
                                   "limits (rtcore.plots.tracking_figure); or chosen record columns.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("--out", required=True, metavar="PNG")
    s.add_argument("--signals", metavar="COL,...",
                   help="plot these record columns instead (e.g. eta2_rad_s2,eta3_rad_s2,E2_rad_s,alarm_mask)")
    s.set_defaults(func=_cmd_plot)
    s = sub.add_parser("export", help="one channel as CSV or parquet",
                       description="Write one channel as a table: /rtcore/cycle one column per record column; "
                                   "other JSON channels flattened; /joint_states decoded.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("--format", choices=("csv", "parquet"), default="csv")
    s.add_argument("--channel", default=TOPIC_CYCLE, metavar="TOPIC", help=f"default {TOPIC_CYCLE}")
    s.add_argument("--out", metavar="FILE", help="default: LOG with .csv / .parquet ('-': stdout, csv only)")
    s.set_defaults(func=_cmd_export)
    s = sub.add_parser("jitter", help="wake-up latency and per-task time percentiles, overruns",
                       description="Percentiles of the wake-up latency and of each task's time (from the "
                                   "histograms in rtcore.summary, or from the rows), overruns, budgets.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("--out", metavar="PNG", help="also draw the histograms")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_jitter)
    s = sub.add_parser("doctor", help="check a file's structure and name the damage",
                       description="Walk the file record by record: truncation (at which byte, inside what), "
                                   "missing summary / footer, CRC mismatches, statistics, sequence gaps, drops. "
                                   "Exit 0 if healthy, 1 if damaged.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_doctor)
    s = sub.add_parser("recover", help="rebuild a readable indexed file from a cut-off one",
                       description="Copy every complete chunk (and the complete messages of a chunk cut off at "
                                   "the end), schemas, channels, metadata and attachments into a new, indexed "
                                   "file; recompute rtcore.summary if it was lost.")
    s.add_argument("log", metavar="LOG")
    s.add_argument("out", metavar="OUT")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=_cmd_recover)
    return p


def _cmd_info(args) -> int:
    prog = Progress("scanning")
    r = log_info(args.log, progress=prog)
    prog.done()
    if args.json:
        print(jsonout.dumps(r, indent=2))
    else:
        print_info(r)
    return EXIT_OK


def _cmd_plot(args) -> int:
    from rtcore.plots import tracking_figure

    prog = Progress("reading")
    data = read_log(args.log, progress=prog)
    prog.done()
    if len(data.rows) == 0:
        raise LogError(f"{args.log}: no cycles to plot")
    title = f"{Path(args.log).name}"
    sc = data.metadata.get(META_SCENARIO, {}).get("name")
    if sc:
        title += f": scenario {sc}"
    if args.signals:
        sig = [s.strip() for s in args.signals.split(",") if s.strip()]
        bad = [s for s in sig if s not in data.layout.index]
        if bad:
            raise LogError(f"{args.log}: no column {bad[0]!r} (columns: {', '.join(data.layout.columns)})")
        signals_figure(data.rows, data.layout, sig, args.out, title=title)
    else:
        ctl = _config_plain(data.metadata).get("control", {})
        tracking_figure(data.rows, data.layout, ctl.get("tolerance_rad", (0.005, 0.0025)), args.out,
                        title=title, torque_limit_nm=ctl.get("torque_limit_nm"),
                        fault_time_s=_scenario_fault_time(data.metadata))
    print(f"{args.out}: {len(data.rows)} cycles")
    return EXIT_OK


def _cmd_export(args) -> int:
    out = args.out or str(Path(args.log).with_suffix("." + args.format))
    if args.format == "parquet":
        try:
            import pyarrow
            import pyarrow.parquet as pq
        except ImportError:
            raise LogError("parquet export needs pyarrow: `.venv/bin/pip install pyarrow` "
                           "(or use --format csv)") from None
        if out == "-":
            raise LogError("parquet cannot go to stdout; give --out FILE")
    prog = Progress("reading")
    cols, rows = export_table(args.log, args.channel, progress=prog)
    prog.done()
    if args.format == "parquet":
        table = pyarrow.table({c: [r[i] for r in rows] for i, c in enumerate(cols)})
        pq.write_table(table, out)
    else:
        fh = sys.stdout if out == "-" else open(out, "w", newline="")
        try:
            w = csv.writer(fh)
            w.writerow(cols)
            for r in rows:
                w.writerow(["" if v is None else (repr(v) if isinstance(v, float) else v) for v in r])
        finally:
            if fh is not sys.stdout:
                fh.close()
    if out != "-":
        print(f"{out}: {len(rows)} rows x {len(cols)} columns ({args.channel})")
    return EXIT_OK


def _cmd_jitter(args) -> int:
    prog = Progress("reading")
    j = jitter_data(args.log, progress=prog)
    prog.done()
    table = {}
    for n, h in j["series"].items():
        s = h.summary().as_dict()
        s["budget_us"] = j["budgets"].get(n)
        s["overruns"] = j["overruns"].get(n)
        table[n] = s
    if args.out:
        jitter_figure(j["series"], j["budgets"], args.out, title=Path(args.log).name)
    if args.json:
        print(jsonout.dumps({"source": j["source"], "records": j["records"], "overrun_cycles": j["overrun_cycles"],
                          "series": table, "plot": args.out}, indent=2))
        return EXIT_OK
    print(f"{args.log}: {j['records']} cycles, {j['overrun_cycles']} with an overrun (from the {j['source']})")
    print("  [us]             count      min   median      p99    p99.9      max   budget  overruns")
    for n, s in table.items():
        if not s["count"]:
            print(f"  {n:<14}{0:>8}  (not measured{': lockstep run' if n == 'wake_latency' else ''})")
            continue
        print(f"  {n:<14}{s['count']:>8}{s['min']:9.1f}{s['median']:9.1f}{s['p99']:9.1f}{s['p999']:9.1f}"
              f"{s['max']:9.1f}{_fmt(s['budget_us'], '9.0f'):>9}{'' if s['overruns'] is None else s['overruns']:>10}")
    if args.out:
        print(f"  plot: {args.out}")
    return EXIT_OK


def _cmd_doctor(args) -> int:
    prog = Progress("checking")
    r = doctor(args.log, progress=prog)
    prog.done()
    if args.json:
        print(jsonout.dumps(r, indent=2))
    else:
        print(f"{r['file']}: {'OK' if r['ok'] else 'DAMAGED'}: {r['size_bytes']} bytes, {r['chunks']} chunks, "
              f"{r['messages']} messages")
        for p in r["problems"]:
            print(f"  problem: {p}")
        for n in r["notes"]:
            print(f"  note: {n}")
        if not r["ok"] and r["truncated_at"] is not None:
            print(f"  fix: rtlog recover {args.log} OUT.mcap")
    return EXIT_OK if r["ok"] else EXIT_DAMAGED


def _cmd_recover(args) -> int:
    prog = Progress("recovering")
    r = recover(args.log, args.out, progress=prog)
    prog.done()
    if args.json:
        print(jsonout.dumps(r, indent=2))
    else:
        cut = f", source cut off at byte {r['truncated_at']}" if r["truncated_at"] is not None else ""
        print(f"{r['output']}: {r['messages']} messages from {r['complete_chunks']} complete chunk(s)"
              f" + {r['salvaged_messages']} salvaged from a cut-off chunk{cut}"
              + (f"; {r['bad_chunks']} damaged chunk(s) skipped" if r["bad_chunks"] else ""))
    return EXIT_OK


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except LogError as exc:
        print(f"rtlog: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"rtlog: {exc.filename or ''}: {exc.strerror}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("rtlog: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
