"""``rtlog export``: one channel of a log as a table (CSV or parquet), or the CAN channel as a
candump log, Vector ASC or BLF through python-can's writers.
"""

from __future__ import annotations

import json
import math

from rtcore.log.reader import (
    LogError,
    decode_cycles,
    scan,
)
from rtcore.log.schemas import (
    JOINT_STATE_TYPE,
    META_CONFIG,
    META_LAYOUT,
    TOPIC_CAN,
    TOPIC_CYCLE,
    decode_frames,
    ros2_decoder,
    ros2_to_plain,
)

CAN_FORMATS = ("candump", "asc", "blf")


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


def _channel_messages(path, channel: str, progress=None):
    """(scan result, schema, [(log_time, data)]) of one channel; LogError if the log has none."""
    got: list = []
    state = {"schema": None}

    def on_message(_ch, msg, schema):
        state["schema"] = schema
        got.append((msg.log_time, msg.data))

    res = scan(path, topics=(channel,), on_message=on_message, progress=progress)
    if not any(c.topic == channel for c in res.channels.values()):
        topics = ", ".join(sorted({c.topic for c in res.channels.values()}))
        raise LogError(f"{path}: no channel {channel!r} (channels: {topics})")
    if state["schema"] is None:
        state["schema"] = next((res.schemas.get(c.schema_id) for c in res.channels.values() if c.topic == channel),
                               None)
    return res, state["schema"], got


def export_table(path, channel: str, *, progress=None) -> tuple[list[str], list[list]]:
    """(columns, rows) of one channel: /rtcore/cycle by record column, JointState by joint,
    other ROS 2 messages and older JSON messages flattened."""
    res, schema, got = _channel_messages(path, channel, progress)
    if channel == TOPIC_CYCLE and META_LAYOUT in res.metadata:
        cols = json.loads(res.metadata[META_LAYOUT]["columns"])
        try:
            rows = decode_cycles(schema, [d for _, d in got], cols)
        except ValueError as exc:
            raise LogError(f"{path}: {channel}: {exc}") from None
        return ["log_time_ns", *cols], [[t, *(None if math.isnan(v) else v for v in r)]
                                        for (t, _), r in zip(got, rows.tolist())]
    recs: list[dict] = []
    if schema is not None and schema.encoding == "ros2msg":
        decode = ros2_decoder(schema.name, schema.data.decode())
        for t, data in got:
            m = decode(data)
            if schema.name == JOINT_STATE_TYPE:
                d = {"stamp_ns": m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec}
                for fld in ("position", "velocity", "effort"):
                    for name, v in zip(m.name, getattr(m, fld)):
                        d[f"{fld}.{name}"] = v
            else:
                d = ros2_to_plain(m)
                d.pop("header", None)
                if "fields_json" in d:          # an event's own fields, by name
                    d.update(json.loads(d.pop("fields_json") or "{}"))
            recs.append({"log_time_ns": t, **_flatten(d)})
    else:
        for t, data in got:
            try:
                d = json.loads(data)
            except ValueError:
                d = {"data_hex": data.hex()}
            recs.append({"log_time_ns": t, **_flatten(d)})
    cols = list(dict.fromkeys(k for r in recs for k in r))
    return cols, [[r.get(c) for c in cols] for r in recs]


def _bus_channel(metadata) -> str:
    import yaml

    try:
        cfg = yaml.safe_load(metadata.get(META_CONFIG, {}).get("yaml") or "") or {}
    except yaml.YAMLError:
        cfg = {}
    return str((cfg.get("bus") or {}).get("channel") or "can0")


def export_can(path, fmt: str, out, *, channel_name: str | None = None, progress=None) -> int:
    """Write the log's /rtcore/can frames to ``out`` as ``fmt`` (candump: ``candump -l``'s
    format, as ``canplayer`` and ``python -m can.player`` replay it; asc; blf) with python-can's
    writers. Each frame's time is its log time (Unix s: the backend's stamp of the frame on
    the run's time base), its channel ``channel_name`` (default: the run's bus channel, else
    can0), rx / tx as recorded. Returns the number of frames written."""
    import can

    res, schema, got = _channel_messages(path, TOPIC_CAN, progress)
    if schema is None or schema.encoding != "ros2msg":
        raise LogError(f"{path}: {TOPIC_CAN} is not in rtcore_msgs/msg/CanFrame (a log written before it)")
    frames = sorted(decode_frames(d for _, d in got), key=lambda f: f["log_time_ns"])
    name = channel_name or _bus_channel(res.metadata)
    writer_cls = {"candump": can.CanutilsLogWriter, "asc": can.ASCWriter, "blf": can.BLFWriter}[fmt]
    # ASC and BLF number their channels (1 = the first bus); candump names the interface.
    writer = writer_cls(out, channel=name) if fmt == "candump" else writer_cls(out, channel=1)
    try:
        for f in frames:
            writer.on_message_received(can.Message(
                timestamp=f["log_time_ns"] / 1e9, arbitration_id=f["id"], is_extended_id=f["extended"],
                is_remote_frame=f["remote"], is_error_frame=f["error"], dlc=f["dlc"],
                data=b"" if f["remote"] else f["data"], is_rx=f["rx"],
                channel=name if fmt == "candump" else None))
    finally:
        writer.stop()
    return len(frames)
