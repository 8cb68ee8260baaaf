"""``rtlog export``: one channel of a log as a table (CSV or JSON lines).
"""

from __future__ import annotations

import json

from rtcore.log.reader import (
    LogError,
    scan,
)
from rtcore.log.schemas import (
    META_LAYOUT,
    TOPIC_CYCLE,
)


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




