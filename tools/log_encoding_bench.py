"""Which binary encoding for the cycle channel: bytes per cycle and encoder CPU per row.

    python -m rtcore.tools.log_encoding_bench [--seconds 10]

The rows of a real lockstep run (the nominal scenario) are encoded as one ``/rtcore/cycle``
message per row in each candidate encoding, written into an MCAP file with zstd chunks of
the recorder's size (the same compression for all), and timed:

``ros2_cdr``          rtcore_msgs/msg/Cycle as the writer encodes it (rtcore.log.schemas.CycleCdr:
                      integer columns as integers, a batch at a time through numpy), the record's
                      columns only (without the derived display fields, which the others lack)
``ros2_cdr_float64``  the same with every column float64
``protobuf_fixed``    protobuf with every field present in a fixed-width wire type (double,
                      fixed64/sfixed64): the only protobuf layout that encodes a batch at a time
                      like CDR (the tags are constant bytes)
``protobuf_canonical`` protobuf as its own encoders write it (proto3: zero fields left out,
                      integers as varints); encoded here field by field in Python, so its CPU
                      figure is not that of a native encoder: bytes only
``json``              ``json.dumps`` of the row as a dict (NaN as null)

Reports bytes per cycle of the chunked, compressed file and the encoder's CPU per row.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import struct
import sys
import time

import numpy as np

from rtcore import jsonout


def _mcap_bytes(messages) -> int:
    from mcap.writer import CompressionType, Writer

    from rtcore.log.writer import LogConfig

    buf = io.BytesIO()
    w = Writer(buf, chunk_size=LogConfig().chunk_bytes, compression=CompressionType.ZSTD)
    w.start()
    ch = w.register_channel("/rtcore/cycle", "x", w.register_schema("x", "x", b""))
    for i, m in enumerate(messages):
        w.add_message(ch, i, m, i)
    w.finish()
    return len(buf.getvalue())


def _varint(v: int) -> bytes:
    out = bytearray()
    v &= (1 << 64) - 1
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _protobuf_fixed(fields):
    """A FixedCdr-like numpy layout of protobuf with every field present, fixed width."""
    names, formats, offsets, consts = [], [], [], []
    off = 0
    for n, (_, f, t) in enumerate(fields, start=1):
        wire = 1                                        # 64-bit: double, fixed64, sfixed64
        tag = _varint(n << 3 | wire)
        consts.append((off, tag))
        off += len(tag)
        names.append(f)
        formats.append("<f8" if t == "float64" else ("<i8" if t.startswith("int") else "<u8"))
        offsets.append(off)
        off += 8
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": off})
    template = bytearray(off)
    for o, tag in consts:
        template[o:o + len(tag)] = tag
    return dtype, np.frombuffer(bytes(template), np.uint8)


def _protobuf_canonical(row, fields) -> bytes:
    out = bytearray()
    for n, ((_, _, t), v) in enumerate(zip(fields, row), start=1):
        if t == "float64":
            if v != 0.0 or math.copysign(1.0, v) < 0:
                out += _varint(n << 3 | 1) + struct.pack("<d", v)
        elif math.isfinite(v) and int(v) != 0:
            out += _varint(n << 3 | 0) + _varint(int(v))
    return bytes(out)


def measure(seconds: float = 10.0) -> dict:
    from rtcore.cli.wiring import load_scenario, run_sim
    from rtcore.config import load_config
    from rtcore.log.schemas import CycleCdr, cycle_fields

    cfg = load_config()
    run = run_sim(cfg, load_scenario("nominal"), duration_s=seconds)
    rows = run.rows
    cols = run.loop.layout.columns
    n = len(rows)
    log_ns = np.arange(n, dtype=np.int64) * cfg.timing.period_ns
    fields = cycle_fields(cols)
    out = {"rows": n, "columns": len(cols), "encodings": {}}
    batch = 256          # what the writer process folds at a time

    def timed(encode_batch):
        msgs = []
        t0 = time.process_time()
        for i in range(0, n, batch):
            msgs += encode_batch(i, min(i + batch, n))
        cpu = time.process_time() - t0
        return msgs, cpu / n * 1e6

    for name, integer_types in (("ros2_cdr", True), ("ros2_cdr_float64", False)):
        cdr = CycleCdr(cols, joint_states=False, integer_types=integer_types, derived=False)
        msgs, us = timed(lambda a, b, cdr=cdr: cdr.encode(rows[a:b], log_ns[a:b])[0])
        out["encodings"][name] = {"message_bytes": len(msgs[0]), "bytes_per_cycle": _mcap_bytes(msgs) / n,
                                  "encode_us_per_row": us}
    dtype, template = _protobuf_fixed(fields)

    def pb_fixed(a, b):
        arr = np.tile(template, b - a).view(dtype)
        for i, (_, f, t) in enumerate(fields):
            col = rows[a:b, i]
            arr[f] = col if t == "float64" else np.where(np.isfinite(col), col, 0.0)
        buf, s = arr.tobytes(), dtype.itemsize
        return [buf[j:j + s] for j in range(0, len(buf), s)]

    msgs, us = timed(pb_fixed)
    out["encodings"]["protobuf_fixed"] = {"message_bytes": len(msgs[0]), "bytes_per_cycle": _mcap_bytes(msgs) / n,
                                          "encode_us_per_row": us}
    msgs = [_protobuf_canonical(r, fields) for r in rows.tolist()]
    out["encodings"]["protobuf_canonical"] = {"message_bytes": sum(map(len, msgs)) / n,
                                              "bytes_per_cycle": _mcap_bytes(msgs) / n, "encode_us_per_row": None}

    def js(a, b):
        return [json.dumps({c: (None if v - v != 0.0 else v) for c, v in zip(cols, r)}).encode()
                for r in rows[a:b].tolist()]

    msgs, us = timed(js)
    out["encodings"]["json"] = {"message_bytes": sum(map(len, msgs)) / n, "bytes_per_cycle": _mcap_bytes(msgs) / n,
                                "encode_us_per_row": us}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rtcore.tools.log_encoding_bench",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="lockstep run length (rows at the control rate)")
    args = p.parse_args(argv)
    print(jsonout.dumps(measure(args.seconds), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
