"""rtlog on logs other writers made and on files that are no logs; the CAN channel as can-utils,
Vector and python-can want it.

Oracles: the mcap library's own writer (every compression MCAP has) and reader; python-can's
LogReader on the exported CAN logs and cantools with config/rtcore.dbc; the run's in-memory
trace for the values.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory
from rtcore.tools.rtlog.cli import main as rtlog_main

from rtcore.cli.wiring import load_scenario, run_sim
from rtcore.log.reader import read_log
from rtcore.log.schemas import LOCKSTEP_EPOCH_NS, TOPIC_CAN
from tests import strict_json

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_log(tmp_path_factory, cfg):
    path = tmp_path_factory.mktemp("interop") / "run.mcap"
    run = run_sim(cfg, load_scenario("paper-fault"), duration_s=1.5, log_path=path)
    return run, path


def _rewrite(src: Path, dst: Path, compression: CompressionType) -> int:
    """Every schema, channel, message, metadata record and attachment of ``src`` written again by
    the mcap library's own Writer in ``compression`` chunks; returns the message count."""
    with open(src, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        messages = [(c.id, m) for _, c, m in reader.iter_messages(log_time_order=False)]
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        attachments = list(reader.iter_attachments())
    with open(dst, "wb") as fh:
        w = Writer(fh, compression=compression, chunk_size=65536)
        w.start(profile="ros2", library="mcap python")
        sid = {i: w.register_schema(s.name, s.encoding, s.data) for i, s in summary.schemas.items()}
        cid = {i: w.register_channel(c.topic, c.message_encoding, sid[c.schema_id]) for i, c in summary.channels.items()}
        for name, data in metadata:
            w.add_metadata(name, data)
        for a in attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        for c, m in messages:
            w.add_message(cid[c], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    return len(messages)


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE],
                         ids=["zstd", "lz4", "none"])
def test_every_command_on_a_log_the_mcap_library_wrote(run_log, tmp_path, capsys, compression):
    run, path = run_log
    src = tmp_path / "lib.mcap"
    n = _rewrite(path, src, compression)
    with open(src, "rb") as fh:        # the library's own chunks, in that compression
        assert {c.compression for c in make_reader(fh).get_summary().chunk_indexes} == \
            {compression.name.lower() if compression is not CompressionType.NONE else ""}
    capsys.readouterr()
    assert rtlog_main(["info", str(src), "--json"]) == 0
    info = strict_json.loads(capsys.readouterr().out)
    assert info["indexed"] and info["records"] == info["cycles"] == len(run.rows) and info["messages"] == n
    assert rtlog_main(["doctor", str(src)]) == 0
    assert "OK:" in capsys.readouterr().out
    out = tmp_path / "rec.mcap"
    assert rtlog_main(["recover", str(src), str(out), "--json"]) == 0
    assert strict_json.loads(capsys.readouterr().out)["messages"] == n        # every message kept
    np.testing.assert_array_equal(read_log(out).rows, run.rows)
    assert rtlog_main(["plot", str(src), "--out", str(tmp_path / "p.png")]) == 0
    capsys.readouterr()
    assert rtlog_main(["jitter", str(src), "--json"]) == 0
    assert strict_json.loads(capsys.readouterr().out)["records"] == len(run.rows)
    csv_out = tmp_path / "c.csv"
    assert rtlog_main(["export", str(src), "--out", str(csv_out)]) == 0
    body = csv_out.read_text().splitlines()[1:]
    got = np.array([[float(v) if v else np.nan for v in line.split(",")[1:]] for line in body])
    np.testing.assert_array_equal(got, run.rows)
    assert rtlog_main(["export", str(src), "--channel", "/rtcore/events", "--out", str(tmp_path / "e.csv")]) == 0


def _junk_files(tmp_path: Path, log: Path) -> dict[str, Path]:
    rng = np.random.default_rng(3)
    junk = {"random 1 MB": rng.bytes(1 << 20), "MCAP magic + random 1 MB": b"\x89MCAP0\r\n" + rng.bytes(1 << 20),
            "cut before any message": log.read_bytes()[:300]}
    out = {}
    for name, data in junk.items():
        p = tmp_path / (name.replace(" ", "_").replace("+", "") + ".mcap")
        p.write_bytes(data)
        out[name] = p
    return out


@pytest.mark.parametrize("cmd", ["info", "jitter", "plot", "export", "export-candump"])
def test_junk_and_cut_files_are_one_line_and_a_nonzero_exit(run_log, tmp_path, capsys, cmd):
    _, path = run_log
    for what, f in _junk_files(tmp_path, path).items():
        argv = {"plot": ["plot", str(f), "--out", str(tmp_path / "x.png")],
                "export": ["export", str(f), "--out", str(tmp_path / "x.csv")],
                "export-candump": ["export", str(f), "--format", "candump", "--out", str(tmp_path / "x.log")]
                }.get(cmd, [cmd, str(f)])
        capsys.readouterr()
        assert rtlog_main(argv) == 2, (cmd, what)
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"rtlog: {f}"), (cmd, what, err)


def test_doctor_and_recover_on_junk_say_damaged(run_log, tmp_path, capsys):
    _, path = run_log
    files = _junk_files(tmp_path, path)
    assert rtlog_main(["doctor", str(files["random 1 MB"])]) == 2
    assert rtlog_main(["doctor", str(files["MCAP magic + random 1 MB"])]) == 1
    assert "DAMAGED" in capsys.readouterr().out
    # Bytes that are no MCAP records are data lost: recover says how much and exits 1.
    assert rtlog_main(["recover", str(files["MCAP magic + random 1 MB"]), str(tmp_path / "r.mcap")]) == 1
    assert f"{1 << 20} bytes from byte 8 are no MCAP records" in capsys.readouterr().out


def test_a_reader_that_goes_away_ends_rtlog_quietly(run_log):
    # `rtlog info LOG | head`: the pipe closes before rtlog has written; no message, exit 0.
    _, path = run_log
    for argv in (["info", str(path)], ["export", str(path), "--out", "-"]):
        p = subprocess.Popen([sys.executable, "-m", "rtcore.tools.rtlog.cli", *argv], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, cwd=REPO)
        p.stdout.close()                 # the reader is gone before the first write
        err = p.stderr.read().decode()
        assert p.wait(60) == 0 and err == "", (argv, err)
    shell = subprocess.run(f"set -o pipefail; '{sys.executable}' -m rtcore.tools.rtlog.cli export '{path}' --out - "
                           "| head -n 2", check=False, shell=True, executable="/bin/bash", capture_output=True, text=True, cwd=REPO)
    assert shell.returncode == 0 and shell.stderr == "" and len(shell.stdout.splitlines()) == 2


def test_a_candump_to_a_closed_pipe_ends_quietly(can_log):
    path, frames = can_log
    shell = subprocess.run(f"set -o pipefail; '{sys.executable}' -m rtcore.tools.rtlog.cli export '{path}' --format candump "
                           "--out - | head -n 2", check=False, shell=True, executable="/bin/bash", capture_output=True,
                           text=True, cwd=REPO)
    assert shell.returncode == 0 and shell.stderr == "" and len(shell.stdout.splitlines()) == 2
    # ...and to a pipe that stays open, every frame.
    whole = subprocess.run([sys.executable, "-m", "rtcore.tools.rtlog.cli", "export", str(path), "--format", "candump",
                            "--out", "-"], check=False, capture_output=True, text=True, cwd=REPO)
    assert whole.returncode == 0 and len(whole.stdout.splitlines()) == len(frames)


@pytest.fixture(scope="module")
def can_log(tmp_path_factory, cfg):
    path = tmp_path_factory.mktemp("can") / "can.mcap"
    run_sim(cfg, load_scenario("nominal"), duration_s=0.3, backend="can", log_path=path)
    frames = []
    with open(path, "rb") as fh:
        for _, _, m, f in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[TOPIC_CAN], log_time_order=False):
            frames.append((m.log_time, f.id, bytes(f.data[:f.dlc]), f.rx))
    assert len(frames) >= 5 * 300
    return path, frames


@pytest.mark.parametrize("fmt, suffix", [("candump", "log"), ("asc", "asc"), ("blf", "blf")])
def test_can_export_reads_back_with_python_can_and_decodes_with_the_dbc(can_log, tmp_path, fmt, suffix):
    import can
    import cantools

    path, frames = can_log
    out = tmp_path / f"bus.{suffix}"
    assert rtlog_main(["export", str(path), "--format", fmt, "--out", str(out)]) == 0
    got = list(can.LogReader(str(out)))
    assert len(got) == len(frames)
    want = sorted(frames, key=lambda f: f[0])
    db = cantools.database.load_file(str(REPO / "config" / "rtcore.dbc"))
    t0 = want[0][0] / 1e9
    sdo = 0
    for g, (t_ns, can_id, data, rx) in zip(got, want):
        assert (g.arbitration_id, bytes(g.data)) == (can_id, data)
        if fmt == "candump":             # absolute Unix time, microseconds
            assert g.timestamp == pytest.approx(t_ns / 1e9, abs=1e-6) and g.is_rx == rx
            assert g.channel == "can0"
        else:                            # ASC and BLF: relative to the first frame (ASC: ms)
            assert g.timestamp - got[0].timestamp == pytest.approx(t_ns / 1e9 - t0, abs=1e-3)
        if 0x580 <= g.arbitration_id < 0x680:
            sdo += 1                     # start-up SDO (CiA 301): not in the cyclic DBC
        else:
            db.decode_message(g.arbitration_id, g.data)   # every other frame is one of the DBC's
    assert sdo < len(got) / 10
    assert want[0][0] >= LOCKSTEP_EPOCH_NS


def test_candump_export_replays_with_python_can_player(can_log, tmp_path):
    path, frames = can_log
    out = tmp_path / "bus.log"
    assert rtlog_main(["export", str(path), "--format", "candump", "--out", str(out), "--can-channel", "vcan7"]) == 0
    assert all(line.split()[1] == "vcan7" for line in out.read_text().splitlines())
    # python -m can.player onto python-can's virtual bus, as fast as it goes: every frame sent.
    r = subprocess.run([sys.executable, "-m", "can.player", "-i", "virtual", "-c", "replay", "--ignore-timestamps",
                        "-v", str(out)], check=False, capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert r.returncode == 0, r.stderr
    assert sum(1 for line in r.stdout.splitlines() if line.startswith("Timestamp:")) == len(frames)
