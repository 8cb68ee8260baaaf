"""Reading a log record by record (``scan``, ``read_log``): a file cut off by a crash still
gives back every complete chunk (the indexed reader needs the summary at the file's end).
"""

from __future__ import annotations

import bisect
import io
import json
import math
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rtcore.log.schemas import (
    MCAP_MAGIC,
    META_LAYOUT,
    META_RUN,
    META_SUMMARY,
    TOPIC_CYCLE,
    TOPIC_EVENTS,
    CycleCdr,
    decode_event,
    field_name,
    ros2_decoder,
)
from rtcore.records import RecordLayout


# -- reading ----------------------------------------------------------------------------------
class LogError(Exception):
    """A log cannot be read (missing, empty, not MCAP, no rtcore records); str() names the file."""


@dataclass
class RawRecord:
    offset: int
    opcode: int
    length: int
    body: bytes | None          # None: the record is cut off (truncated file)


def iter_raw_records(path, start: int = 8) -> Iterator[RawRecord]:
    """Every top-level MCAP record in file order from byte ``start`` (a record's offset; 8: the
    first), framing only (opcode, length, body).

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
        off = max(8, start)
        fh.seek(off)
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


_COMPRESSIONS = ("", "zstd", "lz4")          # MCAP's chunk compressions
_MESSAGE_HEAD = struct.Struct("<HIQQ")         # a Message's channel id, sequence, log and publish time


def chunk_records(chunk, *, partial: bool = False, channel_id: int | None = None):
    """(records, complete) inside a chunk: Schema, Channel and Message objects (with
    ``channel_id``, only that channel's messages: the others are skipped unparsed).

    A complete chunk is decompressed and its CRC checked by the mcap library's own
    ``get_chunk_data_stream`` (ValueError on a mismatch, a failed decompression or a
    compression MCAP does not define). ``partial``: the chunk's data is cut off; decode what
    the zstd or lz4 stream gives (their streaming decompressors: the library has none) and
    keep every complete record."""
    from mcap.data_stream import ReadDataStream
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import CRCValidationError, get_chunk_data_stream

    if chunk.compression not in _COMPRESSIONS:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if not partial:
        import zstandard

        try:
            stream, n = get_chunk_data_stream(chunk, validate_crc=True)
        except CRCValidationError:
            raise ValueError("chunk CRC mismatch") from None
        except (McapError, RuntimeError, zstandard.ZstdError) as exc:   # RuntimeError: lz4's
            raise ValueError(f"{chunk.compression} chunk does not decompress: {exc}") from None
        data = stream.read(n)
    elif chunk.compression == "zstd":
        import zstandard

        data = zstandard.ZstdDecompressor().decompressobj().decompress(chunk.data)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data)
    else:
        data = chunk.data
    out = []
    off, n = 0, len(data)
    while off + 9 <= n:
        opcode, length = struct.unpack_from("<BQ", data, off)
        if off + 9 + length > n:
            return out, False
        if opcode == 0x05 and length >= _MESSAGE_HEAD.size:
            # Message's fixed fields unpacked here: mcap's reader takes ~4x as long, and a
            # replay reads its log three times.
            channel, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, off + 9)
            if channel_id is None or channel == channel_id:
                out.append(Message(channel_id=channel, sequence=sequence, log_time=log_time,
                                   publish_time=publish_time,
                                   data=data[off + 9 + _MESSAGE_HEAD.size: off + 9 + length]))
        elif opcode in (0x03, 0x04, 0x05):
            s = ReadDataStream(io.BytesIO(data[off + 9: off + 9 + length]))
            out.append(Message.read(s, length) if opcode == 0x05 else
                       Schema.read(s) if opcode == 0x03 else Channel.read(s))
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
    res = ScanResult()
    want = None if topics is None else set(topics)
    for _offset, ch, msg in scan_messages(path, res, partial=partial, progress=progress):
        if on_message is not None and (want is None or ch.topic in want):
            on_message(ch, msg, res.schemas.get(ch.schema_id))
    return res


def scan_messages(path, res: ScanResult, *, start: int = 8, partial: bool = True, progress=None,
                  channel_id: int | None = None) -> Iterator[tuple[int, object, object]]:
    """(record offset, channel, message) of every message (``channel_id``: of that channel)
    from byte ``start`` on, in file order (a chunk's messages with the chunk's offset); the
    schemas, channels, metadata, attachments and header met go into ``res`` (``scan``'s
    reading, one record at a time). A message of a channel not (yet) known is skipped.
    LogError on a damaged record."""
    from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema

    size = Path(path).stat().st_size if Path(path).exists() else 0

    def handle(offset, obj):
        if isinstance(obj, Schema):
            res.schemas[obj.id] = obj
        elif isinstance(obj, Channel):
            res.channels[obj.id] = obj
        elif isinstance(obj, Message):
            ch = res.channels.get(obj.channel_id)
            if ch is not None:
                return offset, ch, obj
        return None

    for rec in iter_raw_records(path, start):
        if progress is not None:
            progress(rec.offset, size)
        if rec.body is None:
            res.truncated_at = rec.offset
            if partial and rec.opcode == 0x06:
                ch = partial_chunk(rec, path)
                if ch is not None:
                    try:
                        salvaged = chunk_records(ch, partial=True, channel_id=channel_id)[0]
                    except Exception:  # noqa: BLE001  (any decoding failure of the cut-off chunk)
                        salvaged = []          # the cut-off chunk gives nothing back
                    for obj in salvaged:
                        if (m := handle(rec.offset, obj)) is not None:
                            yield m
            break
        if channel_id is not None and (rec.opcode == 0x07 or (
                rec.opcode == 0x05 and len(rec.body) >= 2 and struct.unpack_from("<H", rec.body)[0] != channel_id)):
            continue            # a message index, or another channel's message: not parsed
        try:
            obj = parse_record(rec)
            inner = chunk_records(obj, channel_id=channel_id)[0] if isinstance(obj, Chunk) else None
        except Exception as exc:  # noqa: BLE001  (whatever mcap's parsers or a decompressor raise on bad bytes)
            raise LogError(f"{path}: damaged record (opcode 0x{rec.opcode:02x}) at byte {rec.offset}: "
                           f"{type(exc).__name__}: {exc} (rtlog doctor names the damage, rtlog recover "
                           f"keeps the rest)") from None
        if inner is not None:
            for o in inner:
                if (m := handle(rec.offset, o)) is not None:
                    yield m
            res.complete_chunks += 1
        elif isinstance(obj, Metadata):
            res.metadata[obj.name] = dict(obj.metadata)
        elif isinstance(obj, Attachment):
            res.attachments.append(obj)
        elif isinstance(obj, Header):
            res.header = obj
        elif (m := handle(rec.offset, obj)) is not None:
            yield m


class LoggedLayout(RecordLayout):
    """The record layout as a log recorded it (its columns may differ from today's)."""

    def __init__(self, columns, task_names):
        self.task_names = tuple(task_names)
        self.columns = tuple(columns)
        self.index = {c: i for i, c in enumerate(self.columns)}


class _LogMetadata:
    """What a read log says of itself (``metadata``: name -> {key: value})."""

    metadata: dict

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


@dataclass
class LogData(_LogMetadata):
    """A log's cycles as rows (the recorded layout), its metadata and events."""

    path: Path
    rows: np.ndarray
    layout: LoggedLayout
    metadata: dict
    events: list
    scan: ScanResult


def cycle_decoder(schema, columns):
    """``decode(datas) -> rows``: /rtcore/cycle messages as rows of the record ``columns``:
    rtcore_msgs/msg/Cycle (CDR, the layout's fixed encoding, or any Cycle definition through
    mcap_ros2 by field name) or the JSON rows of logs written before it (NaN for a column a
    message lacks). Built once for a log's schema, called batch by batch."""
    columns = list(columns)
    empty = np.empty((0, len(columns)))
    if schema is not None and schema.encoding == "ros2msg":
        cc = CycleCdr(columns)
        if schema.data.decode(errors="replace") == cc.msgdef:
            return lambda datas: cc.decode(datas) if datas else empty
        decode = ros2_decoder(schema.name, schema.data.decode())
        fields = [field_name(c) for c in columns]

        def generic(datas):
            out = np.full((len(datas), len(columns)), np.nan)
            for i, d in enumerate(datas):
                m = decode(d)
                out[i] = [getattr(m, f, math.nan) for f in fields]
            return out

        return generic

    def from_json(datas):
        rows = []
        for d in datas:
            obj = json.loads(d)
            rows.append([math.nan if obj.get(c) is None else obj[c] for c in columns])
        return np.array(rows, dtype=np.float64).reshape(len(rows), len(columns))

    return from_json


def decode_cycles(schema, datas, columns) -> np.ndarray:
    """/rtcore/cycle messages as rows of the record ``columns`` (``cycle_decoder``)."""
    return cycle_decoder(schema, columns)(list(datas))


def decode_events(schema, datas) -> list[dict]:
    """/rtcore/events messages as the event dicts the recorder was given (CDR or older JSON)."""
    if schema is not None and schema.encoding == "ros2msg":
        return [decode_event(d, schema.data.decode()) for d in datas]
    return [json.loads(d) for d in datas]


def message_columns(schema, first_data: bytes) -> list[str] | None:
    """The record columns a log's first cycle message names, for a log without rtcore.layout:
    the JSON keys, or the Cycle definition's fields (lower-case) as they are."""
    if schema is not None and schema.encoding == "ros2msg":
        fields = [line.split()[1] for line in schema.data.decode().split("=" * 80)[0].splitlines()
                  if line.strip() and not line.startswith("#") and len(line.split()) > 1]
        return [f for f in fields if f != "header"]
    return list(json.loads(first_data))


_DECODE_ERRORS = (ValueError, TypeError, KeyError, IndexError, AttributeError, EOFError, struct.error)
# AttributeError: a JSON message that is not an object (no .get)


def _logged_layout(path, res: ScanResult, schema, first_data: bytes | None) -> LoggedLayout:
    """The recorded layout: the rtcore.layout metadata's, else what the first cycle message names."""
    layout_meta = res.metadata.get(META_LAYOUT)
    if layout_meta is None and first_data is None:
        raise LogError(f"{path}: no rtcore records (no {META_LAYOUT} metadata and no {TOPIC_CYCLE} messages)")
    try:
        cols = json.loads(layout_meta["columns"]) if layout_meta else message_columns(schema, first_data)
    except _DECODE_ERRORS as exc:
        raise LogError(f"{path}: a {TOPIC_CYCLE} message does not decode: {exc}") from None
    tasks = json.loads(layout_meta["task_names"]) if layout_meta else \
        [c[:-3] for c in cols if c.endswith("_us") and c not in ("wake_latency_us", "compute_us")]
    return LoggedLayout(cols, tasks)


def read_log(path, *, progress=None) -> LogData:
    """All ``/rtcore/cycle`` rows of a log (tolerant of a cut-off file), plus metadata and events.
    The rows of a log of any length without holding them all: ``open_log``."""
    path = Path(path)
    cycles: list[bytes] = []
    events: list[bytes] = []
    schemas = {}
    state: dict = {}

    def on_message(ch, msg, schema):
        if ch.topic == TOPIC_CYCLE and state.setdefault("channel", ch.id) != ch.id:
            return              # another channel on the topic (another program's): not the record
        schemas[ch.topic] = schema
        (cycles if ch.topic == TOPIC_CYCLE else events).append(msg.data)

    res = scan(path, topics=(TOPIC_CYCLE, TOPIC_EVENTS), on_message=on_message, progress=progress)
    layout = _logged_layout(path, res, schemas.get(TOPIC_CYCLE), cycles[0] if cycles else None)
    try:
        rows = decode_cycles(schemas.get(TOPIC_CYCLE), cycles, layout.columns)
        evs = decode_events(schemas.get(TOPIC_EVENTS), events)
    except _DECODE_ERRORS as exc:
        raise LogError(f"{path}: a {TOPIC_CYCLE} or {TOPIC_EVENTS} message does not decode: {exc}") from None
    return LogData(path, rows, layout, res.metadata, evs, res)


# Cycles a LogStream batch holds at least (the rest of its last record too): a chunk of
# rtcore's (~300 cycles), decoded in ~1 ms, in the slack of a paced replay.
STREAM_BATCH_ROWS = 256
SEEK_ROWS = 1024                # cycles between two entries of a LogStream's seek table, at least


@dataclass
class LogStream(_LogMetadata):
    """A log's cycles read again batch by batch, never all held (``open_log``): its metadata,
    recorded layout and number of cycles, and where every ``SEEK_ROWS``-th cycle or so
    starts in the file (``seek``: (record offset, index of its first cycle)), so ``batches(i)``
    starts at the record that holds cycle i."""

    path: Path
    layout: LoggedLayout
    metadata: dict
    cycles: int
    scan: ScanResult
    channel_id: int | None
    seek: list

    def batches(self, start: int = 0) -> Iterator[tuple[int, np.ndarray]]:
        """(index of the first cycle, rows (n, width) in the recorded layout) from cycle
        ``start`` on, in order; LogError (naming the file) on a message that does not decode."""
        if self.channel_id is None:
            return
        i = max(0, bisect.bisect_right([c for _, c in self.seek], start) - 1)
        from_offset, first = self.seek[i] if self.seek else (8, 0)
        res = ScanResult(schemas=dict(self.scan.schemas), channels=dict(self.scan.channels))
        schema = res.schemas.get(res.channels[self.channel_id].schema_id) if self.channel_id in res.channels else None
        decode = cycle_decoder(schema, self.layout.columns)
        datas: list[bytes] = []
        last_offset = None

        def batch():
            try:
                rows = decode(datas)
            except _DECODE_ERRORS as exc:
                raise LogError(f"{self.path}: a {TOPIC_CYCLE} message does not decode: {exc}") from None
            skip = max(0, start - first)
            return first + skip, rows[skip:]

        for offset, _ch, msg in scan_messages(self.path, res, start=from_offset, channel_id=self.channel_id):
            if offset != last_offset and len(datas) >= STREAM_BATCH_ROWS:
                if first + len(datas) > start:
                    yield batch()
                first += len(datas)
                datas = []
            last_offset = offset
            datas.append(msg.data)
        if datas and first + len(datas) > start:
            yield batch()


def open_log(path, *, progress=None) -> LogStream:
    """A log's metadata, layout and number of cycles, read once without holding its rows
    (tolerant of a cut-off file, as ``read_log``); its rows then come from ``batches``."""
    path = Path(path)
    res = ScanResult()
    channel = first_data = None
    cycles = 0
    seek: list[tuple[int, int]] = []
    last_offset = None
    for offset, ch, msg in scan_messages(path, res, progress=progress):
        if ch.topic != TOPIC_CYCLE or channel not in (None, ch.id):
            continue            # another channel on the topic (another program's): not the record
        if channel is None:
            channel, first_data = ch.id, msg.data
        if offset != last_offset and (not seek or cycles - seek[-1][1] >= SEEK_ROWS):
            seek.append((offset, cycles))
        last_offset = offset
        cycles += 1
    schema = res.schemas.get(res.channels[channel].schema_id) if channel is not None else None
    layout = _logged_layout(path, res, schema, first_data)
    return LogStream(path, layout, res.metadata, cycles, res, channel, seek)
