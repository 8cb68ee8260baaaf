"""Inputs the fuzz suite (tests/test_fuzz.py) found failing, kept as regression cases: each
once ended in a traceback or a hang (what it raised is said at each), and is now one line
naming the file, key or option, exit 2."""

from __future__ import annotations

import copy

import pytest
import yaml

from tests.fuzzing import CONFIG, SCENARIOS, call


def test_found_a_config_that_is_not_text(tmp_path, capsys):
    from rtcore.cli.main import main

    path = tmp_path / "binary.yaml"
    path.write_bytes(bytes(range(256)))           # was: UnicodeDecodeError
    code, _, err = call(main, ["sim", "--config", path, "--duration", "0.01"], capsys)
    assert code == 2 and f"{path}: not UTF-8 text (byte 128)" in err


def test_found_a_trajectory_that_is_a_directory(tmp_path, capsys):
    from rtcore.cli.main import main

    for command in (["sim"], ["run", "--sim-plant"]):         # was: IsADirectoryError
        code, _, err = call(main, [*command, "--trajectory", tmp_path, "--duration", "0.01"], capsys)
        assert code == 2 and f"{tmp_path}: cannot read: Is a directory" in err


def _first_chunk(raw: bytes) -> tuple[int, int]:
    """(offset of the first chunk record's body, its length) in an MCAP file's bytes."""
    import struct

    off = 8
    while True:
        opcode, length = struct.unpack_from("<BQ", raw, off)
        if opcode == 0x06:
            return off + 9, length
        off += 9 + length


def _chunk_damage(raw: bytes, how: str) -> bytes:
    import struct

    body, _ = _first_chunk(raw)
    b = bytearray(raw)
    clen = struct.unpack_from("<I", b, body + 28)[0]
    data = body + 32 + clen + 8                    # the compressed records
    if how == "data":            # was: ValueError chunk CRC mismatch / RuntimeError LZ4F_... / ZstdError
        b[data + 16] ^= 0x5A
    elif how == "compression":   # was: ValueError unsupported chunk compression 'stdK'
        b[body + 32] ^= 0x20
    elif how == "length":        # was: OverflowError cannot fit 'int' into an index-sized integer
        struct.pack_into("<Q", b, body + 32 + clen, 2 ** 63)
    return bytes(b)


@pytest.mark.parametrize("kind, how", [(k, h) for k in (("rtcore", False), ("lz4", True), ("none", False))
                                       for h in ("data", "compression", "length")
                                       if not (k[0] == "none" and h == "compression")])   # no name to garble
def test_found_damaged_chunks(kind, how, fuzz_logs, tmp_path, capsys):
    from rtcore.tools.rtlog.cli import main as rtlog_main

    from rtcore.cli.main import main as rtcore_main

    path = tmp_path / "in.mcap"
    path.write_bytes(_chunk_damage(fuzz_logs[kind], how))
    # (rtlog info reads an indexed file's summary section: its chunks are not decoded.)
    for main, argv in ((rtlog_main, ["export", path, "--out", tmp_path / "x.csv"]), (rtcore_main, ["replay", path])):
        code, _, err = call(main, argv, capsys)
        assert code == 2 and "damaged record (opcode 0x06) at byte" in err, (argv, err)
    assert call(rtlog_main, ["doctor", path], capsys)[0] == 1


@pytest.mark.parametrize("file, key, value, message", [
    # was: OverflowError (Python int too large to convert to C long), in the timing table's numpy
    ("config", ("timing", "tasks", "supervise", "every"), 2 ** 63, "is above the maximum 1000000"),
    # was: ValueError (q, qd, qdd must all have shape (N >= 2, 2)) building the path table
    ("scenario", ("path", "period_s"), 1e-300, "control periods at 1000 Hz; a path takes 2 to 2000000"),
    # was: OverflowError (cannot convert float infinity to integer); 1e4 s: a 10-million-row table
    ("scenario", ("path", "period_s"), 1e308, "inf control periods"),
    ("scenario", ("path", "period_s"), 1e4, "1e+07 control periods"),
    ("scenario", ("path", "dwell_s"), 1e308, "inf control periods"),
    # was: a hang (RK4 steps of 1e-300 s)
    ("scenario", ("plant", "max_step_s"), 1e-300, "is below the minimum 1e-06"),
    # was: ValueError (waypoints must be distinct in sequence) building the path
    ("scenario:waypoints", ("path", "waypoints_deg", 1), [0.0, 0.0], "waypoints must be distinct in sequence"),
    ("scenario:waypoints", ("path", "waypoints_deg", 1), [1e308, 0.0], "finite and within +-360 deg"),
])
def test_found_values_past_what_a_run_can_hold(file, key, value, message, tmp_path, capsys):
    from rtcore.cli.main import main

    file, _, name = file.partition(":")
    plain = copy.deepcopy(CONFIG if file == "config" else SCENARIOS[name or "nominal"])
    node = plain
    for k in key[:-1]:
        node = node[k]
    node[key[-1]] = value
    path = tmp_path / f"{file}.yaml"
    path.write_text(yaml.safe_dump(plain))
    code, _, err = call(main, ["sim", f"--{file}", path, "--duration", "0.01"], capsys, limit_s=20)
    where = ".".join(str(k) for k in key if not isinstance(k, int))
    assert code == 2 and f"{path}: {where}: " in err and message in err, err


def test_found_a_control_character_as_a_number(capsys):
    from rtcore.cli.main import main

    code, _, err = call(main, ["sim", "--duration", "\x7f"], capsys)       # was: yaml ReaderError
    assert code == 2 and "argument --duration" in err


def test_found_a_damaged_summary_record(fuzz_logs, tmp_path, capsys):
    from rtcore.tools.rtlog.cli import main as rtlog_main

    from rtcore.log.schemas import META_SUMMARY

    raw = bytearray(fuzz_logs[("zstd", False)])
    at = raw.index(b'{"', raw.index(META_SUMMARY.encode()))     # the record's JSON (no CRC covers it)
    raw[at + 1] ^= 0x01                               # was: JSONDecodeError in rtlog info
    path = tmp_path / "in.mcap"
    path.write_bytes(bytes(raw))
    code, _, err = call(rtlog_main, ["info", path], capsys)
    assert code == 2 and f"rtlog: {path}: damaged content: JSONDecodeError" in err
