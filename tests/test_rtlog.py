"""rtlog: info, plot, export, jitter, doctor, recover, on logs from run_sim(log_path=) and on
files cut off at chosen byte offsets. The oracle for "every complete chunk" is the official
mcap library's own stream reader and chunk decoder run on the intact file."""

import csv
import hashlib
import json
import sys

import numpy as np
import pytest
from mcap.reader import breakup_chunk, make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader
from rtcore.tools.rtlog import info as rtlog_info
from rtcore.tools.rtlog.cli import main as rtlog_main
from rtcore.tools.rtlog.doctor import doctor
from rtcore.tools.rtlog.info import log_info

from rtcore.cli.wiring import load_scenario, run_sim
from rtcore.log import reader as log_reader
from rtcore.log.reader import read_log
from tests import strict_json


@pytest.fixture(scope="module")
def log(tmp_path_factory, cfg):
    path = tmp_path_factory.mktemp("rtlog") / "run.mcap"
    run = run_sim(cfg, load_scenario("nominal"), duration_s=5.0, log_path=path)
    return run, path


def _key(topics, m):
    return (topics[m.channel_id], m.log_time, m.sequence, hashlib.sha1(m.data).hexdigest())


def _chunks_of(path):
    """[(start, end, [message keys])] per chunk of an intact file, with mcap's own readers."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    topics = {cid: c.topic for cid, c in summary.channels.items()}
    with open(path, "rb") as fh:
        chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) == len(summary.chunk_indexes) >= 8
    out = []
    for idx, ch in zip(summary.chunk_indexes, chunks):
        msgs = [_key(topics, r) for r in breakup_chunk(ch) if isinstance(r, Message)]
        out.append((idx.chunk_start_offset, idx.chunk_start_offset + idx.chunk_length, msgs))
    return out, summary


def _messages(path):
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None, "the recovered file must be indexed"
        topics = {cid: c.topic for cid, c in summary.channels.items()}
        return [_key(topics, m) for _, _, m in reader.iter_messages(log_time_order=False)]


def test_intact_log_is_healthy(log, capsys):
    _, path = log
    assert rtlog_main(["doctor", str(path)]) == 0
    assert "OK" in capsys.readouterr().out


def test_json_outputs_are_strict_json(log, tmp_path, capsys):
    _, path = log
    assert rtlog_main(["doctor", str(path), "--json"]) == 0
    assert strict_json.loads(capsys.readouterr().out)["ok"] is True
    assert rtlog_main(["info", str(path), "--json"]) == 0
    strict_json.loads(capsys.readouterr().out)
    out = tmp_path / "copy.mcap"
    assert rtlog_main(["recover", str(path), str(out), "--json"]) == 0
    r = strict_json.loads(capsys.readouterr().out)
    assert r["truncated_at"] is None and r["output"] == str(out)


def test_truncated_logs_are_recovered_chunk_for_chunk(log, tmp_path):
    _, path = log
    chunks, summary = _chunks_of(path)
    data = path.read_bytes()
    size = len(data)
    mid5 = (chunks[5][0] + chunks[5][1]) // 2
    cuts = {
        "after the first metadata": chunks[0][0] - 5,
        "inside chunk 5": mid5,
        "at the end of chunk 7": chunks[7][1],
        "inside the last chunk": chunks[-1][1] - 40,
        "inside the summary": size - 200,
        "inside the closing magic": size - 3,
    }
    for what, cut in cuts.items():
        bad = tmp_path / f"cut{cut}.mcap"
        bad.write_bytes(data[:cut])
        # The default indexed reader gets nothing from it...
        with open(bad, "rb") as fh, pytest.raises(Exception):  # noqa: B017  any error: the reader fails
            list(make_reader(fh).iter_messages())
        # ...doctor names the damage...
        report = doctor(bad)
        assert not report["ok"], what
        assert any(p.startswith(f"truncated at byte {cut}") for p in report["problems"]), (what, report)
        assert any("summary" in p or "magic" in p for p in report["problems"]), (what, report)
        # ...and recover keeps every complete chunk, plus complete messages of the cut one.
        out = tmp_path / f"rec{cut}.mcap"
        assert rtlog_main(["recover", str(bad), str(out)]) == 0, what
        got = _messages(out)
        complete = [k for s, e, msgs in chunks if e <= cut for k in msgs]
        cut_chunk = next((msgs for s, e, msgs in chunks if s < cut < e), [])
        assert got[: len(complete)] == complete, what
        extra = got[len(complete):]
        assert extra == cut_chunk[: len(extra)], what
        assert doctor(out)["ok"], (what, doctor(out))
        if cut >= chunks[-1][1]:
            assert len(got) == summary.statistics.message_count, what
    # A recovered file still replays its cycles and says what the run did.
    rec = tmp_path / f"rec{mid5}.mcap"
    info = log_info(rec)
    assert info["indexed"] and info["records"] == info["cycles"] > 0
    assert info["records"] == len(read_log(rec).rows)


def test_doctor_names_a_corrupted_chunk(log, tmp_path):
    _, path = log
    chunks, _ = _chunks_of(path)
    data = bytearray(path.read_bytes())
    s, e, _ = chunks[3]
    data[(s + e) // 2] ^= 0xFF
    bad = tmp_path / "flip.mcap"
    bad.write_bytes(bytes(data))
    report = doctor(bad)
    assert not report["ok"]
    assert any(p.startswith(f"chunk at byte {s}:") for p in report["problems"]), report["problems"]


def test_info_reads_the_index_not_the_messages(log, monkeypatch, capsys):
    run, path = log

    def no_scan(*a, **k):
        raise AssertionError("info decoded the messages although the file is indexed")

    monkeypatch.setattr(rtlog_info, "scan", no_scan)
    monkeypatch.setattr(log_reader, "read_log", no_scan)
    info = log_info(path)
    assert info["indexed"] and info["cycles"] == info["records"] == len(run.rows) == 5000
    assert info["sequence_gaps"] == 0 and info["missing_records"] == 0
    assert info["duration_s"] == pytest.approx(5.0)
    assert info["rate_hz"] == pytest.approx(1000.0)
    assert set(info["timing"]["tasks"]) == set(run.loop.layout.task_names)
    assert info["stop"]["reason"] == "completed"
    assert rtlog_main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "/rtcore/cycle" in out and "5000" in out
    assert rtlog_main(["jitter", str(path), "--json"]) == 0
    j = strict_json.loads(capsys.readouterr().out)
    assert j["source"] == "summary"
    assert set(j["series"]) == {"wake_latency", *run.loop.layout.task_names}
    assert j["series"]["wake_latency"]["count"] == 0      # lockstep: not measured


def test_info_on_a_cut_off_file_scans_it(log, tmp_path):
    _, path = log
    data = path.read_bytes()
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[: len(data) // 2])
    info = log_info(bad)
    assert not info["indexed"] and info["truncated_at"] is not None
    assert 0 < info["records"] < 5000 and info["sequence_gaps"] == 0


def test_export_csv_gives_the_rows_back(log, tmp_path):
    run, path = log
    out = tmp_path / "run.csv"
    assert rtlog_main(["export", str(path), "--out", str(out)]) == 0
    with open(out) as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    assert header[1:] == list(run.loop.layout.columns)
    got = np.array([[float(v) if v != "" else np.nan for v in r[1:]] for r in body])
    np.testing.assert_array_equal(got, run.rows)
    js = tmp_path / "js.csv"
    assert rtlog_main(["export", str(path), "--channel", "/joint_states", "--out", str(js)]) == 0
    with open(js) as fh:
        jrows = list(csv.DictReader(fh))
    assert len(jrows) == 500                     # LogConfig.joint_states_hz: 100 Hz of 1 kHz
    i = run.loop.layout.index
    assert float(jrows[10]["position.joint3"]) == run.rows[100, i["q3_meas_rad"]]


def test_export_parquet_without_pyarrow_says_how_to_install(log, tmp_path, capsys, monkeypatch):
    # pyarrow is a dependency (rtcore campaign's tables); a user's environment may still lack it.
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    _, path = log
    assert rtlog_main(["export", str(path), "--format", "parquet", "--out", str(tmp_path / "x.parquet")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install pyarrow" in err[0]


def test_plot_and_jitter_figures(log, tmp_path):
    _, path = log
    png = tmp_path / "t.png"
    assert rtlog_main(["plot", str(path), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000
    sig = tmp_path / "s.png"
    assert rtlog_main(["plot", str(path), "--out", str(sig), "--signals", "E2_rad_s,beta_hat2_rad_s2,alarm_mask"]) == 0
    assert sig.stat().st_size > 5_000
    assert rtlog_main(["plot", str(path), "--out", str(sig), "--signals", "nope"]) == 2
    jp = tmp_path / "j.png"
    assert rtlog_main(["jitter", str(path), "--out", str(jp)]) == 0
    assert jp.stat().st_size > 5_000


@pytest.mark.parametrize("cmd", ["info", "doctor", "jitter", "plot", "export"])
def test_missing_empty_and_foreign_files_are_one_line_errors(tmp_path, capsys, cmd):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    foreign = tmp_path / "foreign.mcap"
    foreign.write_text("hello, not a log\n")
    extra = ["--out", str(tmp_path / "x.png")] if cmd == "plot" else []
    for f, msg in ((tmp_path / "missing.mcap", "no such file"), (empty, "empty file"),
                   (foreign, "not an MCAP file")):
        assert rtlog_main([cmd, str(f), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], (cmd, err)


def test_recover_refuses_to_overwrite_its_source(log, capsys):
    _, path = log
    assert rtlog_main(["recover", str(path), str(path)]) == 2


@pytest.mark.slow
def test_ten_minute_log_info_from_the_index(tmp_path):
    from rtcore.tools.mcap_bench import make_log

    r = make_log(tmp_path / "long.mcap", 600.0, progress=False)
    assert r["records"] == r["cycles"] == 600_000 and r["missing_records"] == 0 and r["dropped_rows"] == 0
    print(json.dumps(r, indent=2))


def _foreign_log(path, compression):
    """1000 JSON messages written by the mcap library itself, in ``compression`` chunks."""
    import json

    from mcap.writer import Writer

    with open(path, "wb") as fh:
        w = Writer(fh, compression=compression, chunk_size=4096)
        w.start()
        cid = w.register_channel("/x", "json", w.register_schema("x", "jsonschema", b'{"type": "object"}'))
        for i in range(1000):
            w.add_message(cid, log_time=i * 1000, publish_time=i * 1000, data=json.dumps({"i": i}).encode(),
                          sequence=i)
        w.finish()


def test_lz4_logs_are_read_checked_and_recovered_whole(tmp_path, capsys):
    # MCAP's other compression: rtlog read only zstd and none, so doctor said DAMAGED and
    # recover wrote 0 of 1000 messages with exit 0.
    from mcap.reader import make_reader
    from mcap.writer import CompressionType

    src = tmp_path / "lz4.mcap"
    _foreign_log(src, CompressionType.LZ4)
    assert rtlog_main(["doctor", str(src)]) == 0
    assert "OK:" in capsys.readouterr().out
    assert rtlog_main(["recover", str(src), str(tmp_path / "out.mcap"), "--json"]) == 0
    assert strict_json.loads(capsys.readouterr().out)["messages"] == 1000
    with open(tmp_path / "out.mcap", "rb") as fh:
        assert [m.sequence for _, _, m in make_reader(fh).iter_messages()] == list(range(1000))
    # Cut off mid-file: every complete lz4 chunk comes back.
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[:20000])
    assert rtlog_main(["recover", str(cut), str(tmp_path / "cut-out.mcap")]) == 0
    with open(tmp_path / "cut-out.mcap", "rb") as fh:
        kept = [m.sequence for _, _, m in make_reader(fh).iter_messages()]
    assert kept == list(range(len(kept))) and len(kept) >= 500


def test_a_chunk_in_an_unknown_compression_is_damage_and_recover_says_so(tmp_path, capsys):
    from mcap.writer import CompressionType

    src = tmp_path / "lz4.mcap"
    _foreign_log(src, CompressionType.LZ4)
    data = bytearray(src.read_bytes())
    at = data.find(b"\x03\x00\x00\x00lz4")          # the first chunk's compression string
    data[at + 4: at + 7] = b"xyz"
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    capsys.readouterr()
    assert rtlog_main(["doctor", str(bad)]) == 1
    assert "unsupported chunk compression 'xyz'" in capsys.readouterr().out
    assert rtlog_main(["recover", str(bad), str(tmp_path / "out.mcap")]) == 1
    assert "1 damaged chunk(s) skipped" in capsys.readouterr().out
