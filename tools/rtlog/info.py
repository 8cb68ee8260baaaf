"""``rtlog info``: what a log holds, from its summary records (constant time), or from a
streaming scan on a file without them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from rtcore.log.reader import (
    LogError,
    decode_cycles,
    decode_events,
    iter_raw_records,
    scan,
)
from rtcore.log.schemas import (
    META_CONFIG,
    META_LAYOUT,
    META_RUN,
    META_SCENARIO,
    META_SOFTWARE,
    META_SUMMARY,
    TOPIC_CYCLE,
    TOPIC_EVENTS,
)
from rtcore.log.summary import RunSummary, SummarySpec

# The figures rtcore sim --json reports (rtcore.log.summary.RunFigures), by its names: info
# lists them at its top level, from rtcore.summary's "figures" (timing: under timing.tasks).
FIGURE_KEYS = ("fault_time_s", "fault_in_run", "detected", "detection_time_s", "detection_delay_s", "false_alarms",
               "over_threshold_cycles_pre_fault", "over_threshold_cycles", "alarm_time_s",
               "accommodation_delay_s", "error_by_phase_rad", "reconfiguration_time_s", "replanning_time_s",
               "first_remedy", "remedy_delay_s", "remedies", "decision_changes", "supervisor_events")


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
        kept = {TOPIC_CYCLE: [None, []], TOPIC_EVENTS: [None, []]}
        state = {"summary": None, "start": None, "end": None}

        def on_message(ch, msg, schema):
            counts[ch.id] = counts.get(ch.id, 0) + 1
            state["start"] = msg.log_time if state["start"] is None else min(state["start"], msg.log_time)
            state["end"] = msg.log_time if state["end"] is None else max(state["end"], msg.log_time)
            if ch.topic in kept:
                kept[ch.topic][0] = schema
                kept[ch.topic][1].append(msg.data)

        res = scan(path, on_message=on_message, progress=progress)
        if not counts and res.header is None and not res.channels and not res.metadata:
            raise LogError(f"{path}: no MCAP record could be read (cut off or damaged at byte {res.truncated_at or 8}; "
                           "`rtlog doctor` names the damage)")
        if not counts and res.truncated_at is not None:
            raise LogError(f"{path}: cut off at byte {res.truncated_at} before any complete message "
                           "(nothing to summarise; `rtlog doctor` names the damage)")
        metadata = res.metadata
        channels, schemas = res.channels, res.schemas
        run = _summary_from_rows(kept[TOPIC_CYCLE], metadata, kept[TOPIC_EVENTS])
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
        fig = run.get("figures")
        if fig is not None:
            # The alarm is the alarm bit (2) of alarm_mask; bits 0-1 (over delta) are not one.
            out["alarm_onsets"] = fig.get("alarm_onsets", 0)
            out["first_alarm"] = next((a for a in run.get("alarms", []) if int(a.get("mask", 0)) & 4 and
                                       not int(a.get("from", 0)) & 4), None)
            out.update({k: fig[k] for k in FIGURE_KEYS if k in fig})
        else:       # a summary written before the figures: onsets of any nonzero mask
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


def _summary_from_rows(cycle, metadata, event=None) -> dict | None:
    """rtcore.summary recomputed from the /rtcore/cycle messages (when the writer never wrote
    it) and the /rtcore/events messages (supervisor decisions, run_end), against the spec the
    log records: the writer's own computation, on what the file still holds. ``cycle``,
    ``event``: (schema, [message data]) of each channel."""
    lm = metadata.get(META_LAYOUT)
    if lm is None or not cycle or not cycle[1]:
        return None
    cols = json.loads(lm["columns"])
    tasks = json.loads(lm["task_names"])
    rate = float(metadata.get(META_RUN, {}).get("rate_hz", 1000.0))
    spec = SummarySpec.from_metadata(metadata, tasks, period_s=1.0 / rate)
    rs = RunSummary(cols, tasks, spec.faults, 1.0 / rate, lockstep=spec.lockstep, spec=spec)
    schema, datas = cycle
    for i in range(0, len(datas), 8192):
        rs.add_rows(decode_cycles(schema, datas[i:i + 8192], cols))
    for ev in decode_events(*event) if event else ():
        if ev.get("source") != "record":        # transitions derived from the rows: counted there
            rs.add_event(ev)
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
        det = (f"detected {_fmt(f['detected_t_s'], '.3f')} s (delay {_fmt(f['detection_delay_s'], '.3f')} s)"
               if f.get("detected_t_s") is not None else "NOT detected")
        remedy = f" {f['remedy']}" if f.get("remedy") else ""
        print(f"  fault {f['kind']} at t = {f['time_s']:g} s: {det}, false alarms {f.get('false_alarms', '-')}, "
              f"first remedy{remedy} {_fmt(f['remedy_t_s'], '.3f')} s (delay {_fmt(f['remedy_delay_s'], '.3f')} s), "
              f"accommodation delay {_fmt(f.get('accommodation_delay_s'), '.3f')} s")
    fa = r.get("first_alarm")
    print(f"  alarms: {r['alarm_onsets']} onset(s) of the alarm bit" +
          (f", first at t = {fa['t_s']:.3f} s (mask {fa['mask']})" if fa else "") +
          (f"; {r['over_threshold_cycles']} cycle(s) over delta" if r.get("over_threshold_cycles") is not None else ""))
    for e in r.get("supervisor_events", [])[:10]:
        print(f"  supervisor {e['t_s']:8.3f} s  {e['decision']:<22} {e.get('reason') or ''}")
    for m in r.get("mode_changes", [])[:5]:
        print(f"  mode {m['from']} -> {m['mode']} at t = {m['t_s']:.3f} s (cycle {m['cycle']})")
    for s in r.get("safe_stops", []):
        print(f"  SAFE STOP: {s.get('reason')} {s.get('detail', '')}")
    st = r.get("stop", {})
    print(f"  stop: {st.get('reason', '?')} {st.get('detail') or ''}".rstrip())
    print(f"  clamped cycles {r['clamped_cycles']}, overrun cycles {r['overrun_cycles']}")
    print("  timing [us]        median      p99      max   budget  overruns     runs")
    wl = r["timing"]["wake_latency_us"]
    print(f"  {'wake latency':<16}{_fmt(wl.get('median'), '9.1f')}{_fmt(wl.get('p99'), '9.1f')}"
          f"{_fmt(wl.get('max'), '9.1f')}")
    for t, s in r["timing"]["tasks"].items():
        runs = s.get("runs")
        print(f"  {t:<16}{_fmt(s.get('median'), '9.1f')}{_fmt(s.get('p99'), '9.1f')}{_fmt(s.get('max'), '9.1f')}"
              f"{_fmt(s.get('budget_us'), '9.0f')}{s.get('overruns', 0):10d}{'' if runs is None else f'{runs:9d}'}")
    w = r.get("writer") or {}
    if w.get("cpu_us_per_cycle") is not None:
        print(f"  writer: {w['cpu_us_per_cycle']:.1f} us CPU per cycle ({w['cpu_s']:.2f} s)")




