"""The MCAP recorder: what `rtcore sim --log` writes, read back with decoders that are not ours.

Oracles: the official ``mcap`` reader (indexed), ``json`` + ``jsonschema`` for the JSON
channels, the ``mcap_ros2`` decoder for sensor_msgs/JointState, and the in-memory trace of
the same run (TraceBuffer) for the values.
"""

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from rtcore.cli.main import main as rtcore_main
from rtcore.cli.wiring import load_scenario, run_sim
from rtcore.log.reader import read_log
from rtcore.log.recorder import McapRecorder, RecorderError
from rtcore.log.schemas import (
    META_CONFIG,
    META_LAYOUT,
    META_RUN,
    META_SOFTWARE,
    META_SUMMARY,
    TOPIC_CAN,
    TOPIC_CYCLE,
    TOPIC_EVENTS,
    TOPIC_JOINT_STATES,
    TOPIC_TIMING,
)
from rtcore.log.writer import LogConfig
from rtcore.records import RecordLayout
from tests import strict_json

jsonschema = pytest.importorskip("jsonschema")


@pytest.fixture(scope="module")
def logged_run(tmp_path_factory, cfg):
    path = tmp_path_factory.mktemp("log") / "run.mcap"
    run = run_sim(cfg, load_scenario("nominal"), duration_s=2.0, log_path=path)
    return run, path


def _read_all(path):
    out = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            out.setdefault(channel.topic, []).append((schema, channel, message))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    return summary, out, metadata, attachments


def test_official_reader_reads_every_channel_and_counts_match(logged_run):
    run, path = logged_run
    summary, msgs, metadata, attachments = _read_all(path)
    topics = {c.topic for c in summary.channels.values()}
    assert {TOPIC_CYCLE, TOPIC_JOINT_STATES, TOPIC_EVENTS, TOPIC_TIMING} <= topics
    assert TOPIC_CAN not in topics                      # no bus, no CAN channel
    cycles = run.result.cycles
    assert len(msgs[TOPIC_CYCLE]) == cycles == len(run.rows) == 2000
    assert len(msgs[TOPIC_JOINT_STATES]) == cycles
    seqs = [m.sequence for _, _, m in msgs[TOPIC_CYCLE]]
    assert seqs == list(range(cycles))                  # gap-free
    assert len(msgs[TOPIC_TIMING]) == 2                 # one per second of loop time
    kinds = [strict_json.loads(m.data)["kind"] for _, _, m in msgs[TOPIC_EVENTS]]
    assert kinds[-1] == "run_end"
    assert {META_SOFTWARE, META_CONFIG, META_LAYOUT, META_RUN, META_SUMMARY} <= set(metadata)
    assert json.loads(metadata[META_LAYOUT]["columns"]) == list(run.loop.layout.columns)
    assert "config.yaml" in attachments and "scenario.yaml" in attachments
    s = strict_json.loads(metadata[META_SUMMARY]["json"])
    assert s["records"] == cycles and s["missing_records"] == 0 and s["dropped_rows"] == 0


def test_each_schema_decodes_with_independent_decoders(logged_run):
    run, path = logged_run
    _, msgs, _, _ = _read_all(path)
    for topic in (TOPIC_CYCLE, TOPIC_EVENTS, TOPIC_TIMING):
        schema = msgs[topic][0][0]
        assert schema.encoding == "jsonschema"
        validator = jsonschema.Draft202012Validator(json.loads(schema.data))
        for _, channel, message in msgs[topic]:
            assert channel.message_encoding == "json"
            validator.validate(strict_json.loads(message.data))
    # The cycle channel carries every column of the trace, exactly (NaN as null).
    layout = run.loop.layout
    decoded = np.array([[np.nan if (v := strict_json.loads(m.data)[c]) is None else v for c in layout.columns]
                        for _, _, m in msgs[TOPIC_CYCLE]])
    np.testing.assert_array_equal(decoded, run.rows)
    # JointState through mcap_ros2's own CDR decoder.
    factory = DecoderFactory()
    schema, channel, _ = msgs[TOPIC_JOINT_STATES][0]
    assert (schema.name, schema.encoding, channel.message_encoding) == \
        ("sensor_msgs/msg/JointState", "ros2msg", "cdr")
    decode = factory.decoder_for("cdr", schema)
    for i, (_, _, m) in enumerate(msgs[TOPIC_JOINT_STATES]):
        js = decode(m.data)
        row = run.rows[i]
        assert list(js.name) == ["joint2", "joint3"]
        assert js.header.stamp.sec * 10**9 + js.header.stamp.nanosec == int(layout.col(run.rows, "stamp_ns")[i])
        assert list(js.position) == [row[layout.index["q2_meas_rad"]], row[layout.index["q3_meas_rad"]]]
        assert list(js.velocity) == [row[layout.index["qd2_est_rad_s"]], row[layout.index["qd3_est_rad_s"]]]
        assert list(js.effort) == [row[layout.index["tau2_actual_nm"]], row[layout.index["tau3_actual_nm"]]]


def test_read_log_gives_back_the_trace(logged_run):
    run, path = logged_run
    data = read_log(path)
    np.testing.assert_array_equal(data.rows, run.rows)
    assert data.layout.columns == run.loop.layout.columns
    assert data.rate_hz == 1000.0


def _recorder(path, layout, **kw):
    return McapRecorder(path, layout, metadata={META_LAYOUT: {"columns": json.dumps(layout.columns),
                                                              "task_names": json.dumps(layout.task_names)}},
                        **kw)


def _row(layout, k):
    r = [0.0] * layout.width
    r[layout.index["seq"]] = k
    r[layout.index["t_s"]] = k * 1e-3
    r[layout.index["stamp_ns"]] = k * 1_000_000
    return tuple(r)


def test_events_and_frames_land_on_their_channels(tmp_path):
    layout = RecordLayout(("read", "control", "record"))
    path = tmp_path / "ev.mcap"
    rec = _recorder(path, layout, lossless=True).start()
    for k in range(50):
        if k == 20:
            rec.event("supervisor", decision="RECONFIGURE", reason="residual over threshold")
            rec.put_frame(k * 1_000_000, 0x181, bytes([1, 2, 3]), rx=True)
            rec.put_frame(k * 1_000_000, 0x201, bytes(8), rx=False)
        rec.put(_row(layout, k))
    rec.close(stop={"reason": "completed"})
    _, msgs, _, _ = _read_all(path)
    evs = [strict_json.loads(m.data) for _, _, m in msgs[TOPIC_EVENTS]]
    sup = [e for e in evs if e["kind"] == "supervisor"]
    assert sup == [{"kind": "supervisor", "decision": "RECONFIGURE", "reason": "residual over threshold",
                    "cycle": 20, "stamp_ns": 19_000_000, "t_s": 0.02}]
    frames = [strict_json.loads(m.data) for _, _, m in msgs[TOPIC_CAN]]
    assert frames[0] == {"stamp_ns": 20_000_000, "cycle": 20, "id": 0x181, "extended": False, "dlc": 3,
                         "data": "010203", "direction": "rx"}
    assert frames[1]["direction"] == "tx" and frames[1]["data"] == "00" * 8
    validator = jsonschema.Draft202012Validator(json.loads(msgs[TOPIC_CAN][0][0].data))
    for f in frames:
        validator.validate(f)


def test_the_row_encoder_gives_json_dumps_bytes():
    # Oracle: json.dumps of the row as a dict (NaN and +-inf as None, integer columns as int).
    import math

    from rtcore.log.schemas import cycle_json_encoder, is_integer_column

    cols = RecordLayout(("read", "detect", "record")).columns + ("odd%name", 'quote"d')
    ints = [is_integer_column(c) for c in cols]
    rng = np.random.default_rng(7)
    specials = [0.0, -0.0, 1e300, -5e-324, 0.1, 2.0 ** 53, -7.0, math.nan, math.inf, -math.inf]
    encode = cycle_json_encoder(cols, ints)
    for _ in range(300):
        row = [float(rng.choice(specials)) if rng.random() < 0.3 else
               (float(rng.integers(-2**40, 2**40)) if i else float(rng.normal() * 10.0 ** rng.integers(-12, 12)))
               for i in ints]
        oracle = json.dumps({c: None if not math.isfinite(v) else (int(v) if i else v)
                             for c, v, i in zip(cols, row, ints)}).encode()
        assert encode(row) == oracle


def test_a_non_finite_row_is_written_as_strict_json(tmp_path):
    # The cycle with a non-finite torque (the one that stops safely) records tau_cmd as it was:
    # +-inf and NaN must reach the log as null, in float and in integer columns alike.
    layout = RecordLayout(("read", "record"))
    path = tmp_path / "inf.mcap"
    rec = _recorder(path, layout, lossless=True).start()
    ix = layout.index
    for k in range(5):
        r = list(_row(layout, k))
        if k == 3:
            r[ix["tau2_cmd_nm"]], r[ix["tau3_cmd_nm"]] = float("inf"), float("-inf")
            r[ix["E2_rad_s"]], r[ix["mode"]] = float("nan"), float("inf")
        rec.put(tuple(r))
    rec.close(stop={"reason": "safe_stop"})
    _, msgs, _, _ = _read_all(path)
    rows = [strict_json.loads(m.data) for _, _, m in msgs[TOPIC_CYCLE]]
    assert [r["seq"] for r in rows] == list(range(5))
    bad = rows[3]
    assert (bad["tau2_cmd_nm"], bad["tau3_cmd_nm"], bad["E2_rad_s"], bad["mode"]) == (None, None, None, None)
    assert rows[2]["tau2_cmd_nm"] == 0.0 and rows[2]["mode"] == 0


def test_a_full_ring_drops_counts_and_the_sequence_shows_the_gap(tmp_path):
    layout = RecordLayout(("read", "record"))
    path = tmp_path / "drop.mcap"
    # A ring of 64 rows and a writer that sleeps 0.5 s between drains: the loop outruns it.
    rec = _recorder(path, layout, lossless=False, log=LogConfig(ring_rows=64, poll_ms=500.0)).start()
    for k in range(1000):
        rec.put(_row(layout, k))
    time.sleep(1.2)                                     # the writer catches up; later rows fit again
    for k in range(1000, 1010):
        rec.put(_row(layout, k))
    rec.close()
    assert rec.dropped_rows > 0
    data = read_log(path)
    s = data.summary
    assert s["dropped_rows"] == rec.dropped_rows
    assert s["records"] + rec.dropped_rows == 1010
    assert data.layout.col(data.rows, "seq")[-1] == 1009
    assert s["missing_records"] == rec.dropped_rows     # each dropped row is a missing seq
    seq = data.layout.col(data.rows, "seq")
    assert np.all(np.diff(seq) >= 1) and np.count_nonzero(np.diff(seq) > 1) == len(s["seq_gaps"])
    assert any(e["kind"] == "records_dropped" for e in data.events)


def test_lossless_recorder_keeps_every_row_through_a_small_ring(tmp_path):
    layout = RecordLayout(("read", "record"))
    path = tmp_path / "lossless.mcap"
    rec = _recorder(path, layout, lossless=True, log=LogConfig(ring_rows=64, poll_ms=1.0)).start()
    for k in range(3000):
        rec.put(_row(layout, k))
    rec.close()
    assert rec.dropped_rows == 0 and rec.waits > 0
    assert read_log(path).layout.col(read_log(path).rows, "seq").tolist() == list(range(3000))


def test_unwritable_log_path_is_one_line_exit_2(tmp_path, capsys, cfg):
    from rtcore.cli.wiring import nominal_trajectory

    bad = tmp_path / "file"
    bad.write_text("x")
    with pytest.raises(RecorderError, match="cannot write"):
        _recorder(bad / "sub" / "x.mcap", RecordLayout(("read",))).start()
    traj = tmp_path / "t.csv"
    nominal_trajectory(cfg, load_scenario("nominal")).save(traj)
    capsys.readouterr()
    assert rtcore_main(["sim", "--duration", "0.05", "--trajectory", str(traj), "--log", str(bad / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write" in err[0]
