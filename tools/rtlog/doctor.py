"""``rtlog doctor`` and ``rtlog recover``: what is damaged in a log, and a new log with every
recoverable message.
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

from rtcore.tools.rtlog.info import _summary_from_rows

from rtcore import jsonout
from rtcore.log.reader import (
    LogError,
    chunk_records,
    iter_raw_records,
    parse_record,
    partial_chunk,
)
from rtcore.log.schemas import (
    META_SUMMARY,
    TOPIC_CYCLE,
    TOPIC_EVENTS,
)
from rtcore.log.writer import LogConfig

_OPCODE_NAMES = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message",
                 0x06: "chunk", 0x07: "message index", 0x08: "chunk index", 0x09: "attachment",
                 0x0A: "attachment index", 0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata index",
                 0x0E: "summary offset", 0x0F: "data end"}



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
    stats = {"complete_chunks": 0, "bad_chunks": 0, "salvaged_messages": 0, "loose_messages": 0,
             "unreadable_bytes": 0}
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
            if rec.opcode not in _OPCODE_NAMES:
                # Not a record cut off by the end of the file but bytes that are none: damage.
                stats["unreadable_bytes"] = size - rec.offset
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
            stats["unreadable_bytes"] = size - rec.offset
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

            def channel_data(topic):
                ids = {cid for cid, c in channels.items() if c.topic == topic}
                schema = next((schemas.get(channels[cid].schema_id) for cid in ids), None)
                return schema, [m.data for m in messages if m.channel_id in ids]

            run = _summary_from_rows(channel_data(TOPIC_CYCLE), md, channel_data(TOPIC_EVENTS))
            if run is not None:
                run["recovered_from"] = str(src)
                run["truncated_at"] = size if truncated is not None else None
                w.add_metadata(META_SUMMARY, {"json": jsonout.dumps(run)})
        w.finish()
    return {"source": str(src), "output": str(dst), "messages": kept, **stats,
            "truncated_at": size if truncated is not None else None,
            "truncated_at_record": truncated.offset if truncated is not None else None,
            "channels": len(channels), "metadata": [m[0] for m in metadata]}




