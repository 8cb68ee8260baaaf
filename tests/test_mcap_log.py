"""The MCAP recorder: what `rtcore sim --log` writes, read back with decoders that are not ours.

Oracles: the official ``mcap`` reader (indexed), ``mcap_ros2``'s own CDR decoder and encoder
for every channel's ROS 2 message (Foxglove's TypeScript decoders: tests/test_foxglove_node.py),
and the in-memory trace of the same run (TraceBuffer) for the values.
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
    LOCKSTEP_EPOCH_NS,
    META_CONFIG,
    META_LAYOUT,
    META_RUN,
    META_SOFTWARE,
    META_SUMMARY,
    ROS2_FIELD_NAME,
    TOPIC_CAN,
    TOPIC_CYCLE,
    TOPIC_EVENTS,
    TOPIC_JOINT_STATES,
    TOPIC_TIMING,
)
from rtcore.log.writer import LogConfig
from rtcore.records import RecordLayout
from tests import strict_json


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
    assert len(msgs[TOPIC_JOINT_STATES]) == cycles // 10     # LogConfig.joint_states_hz 100 of 1000
    seqs = [m.sequence for _, _, m in msgs[TOPIC_CYCLE]]
    assert seqs == list(range(1, cycles + 1))           # gap-free (the writer counts from 1)
    assert len(msgs[TOPIC_TIMING]) == 2                 # one per second of loop time
    kinds = [_decode(s, m).kind for s, _, m in msgs[TOPIC_EVENTS]]
    assert kinds[-1] == "run_end"
    # Log times: the fixed lockstep epoch (2020-01-01) plus loop time, one period apart.
    times = [m.log_time for _, _, m in msgs[TOPIC_CYCLE]]
    assert times == [LOCKSTEP_EPOCH_NS + k * 1_000_000 for k in range(cycles)]
    assert {META_SOFTWARE, META_CONFIG, META_LAYOUT, META_RUN, META_SUMMARY} <= set(metadata)
    assert json.loads(metadata[META_LAYOUT]["columns"]) == list(run.loop.layout.columns)
    assert "config.yaml" in attachments and "scenario.yaml" in attachments
    s = strict_json.loads(metadata[META_SUMMARY]["json"])
    assert s["records"] == cycles and s["missing_records"] == 0 and s["dropped_rows"] == 0


def _decode(schema, message):
    return DecoderFactory().decoder_for("cdr", schema)(message.data)


def _decode(schema, message):
    return DecoderFactory().decoder_for("cdr", schema)(message.data)


def test_each_schema_decodes_with_independent_decoders(logged_run):
    from mcap_ros2._dynamic import serialize_dynamic

    run, path = logged_run
    _, msgs, _, _ = _read_all(path)
    for topic in (TOPIC_CYCLE, TOPIC_EVENTS, TOPIC_TIMING, TOPIC_JOINT_STATES):
        schema, channel, _ = msgs[topic][0]
        assert (schema.encoding, channel.message_encoding) == ("ros2msg", "cdr")
        for s_, _, message in msgs[topic]:
            _decode(s_, message)
    # The cycle channel carries every column of the trace bit for bit, under ROS 2 field names.
    layout = run.loop.layout
    fields = [c.lower() for c in layout.columns]
    assert all(ROS2_FIELD_NAME.match(f) for f in fields) and "e2_rad_s" in fields
    decoded = np.array([[getattr(_decode(s_, m), f) for f in fields] for s_, _, m in msgs[TOPIC_CYCLE]])
    np.testing.assert_array_equal(decoded, run.rows)
    # ...and mcap_ros2's encoder of the same values gives the same bytes.
    schema = msgs[TOPIC_CYCLE][0][0]
    encode = serialize_dynamic(schema.name, schema.data.decode())[schema.name]
    for k in (0, 999, len(run.rows) - 1):
        m = _decode(schema, msgs[TOPIC_CYCLE][k][2])
        assert encode(m) == msgs[TOPIC_CYCLE][k][2].data
    # JointState through mcap_ros2's own CDR decoder.
    factory = DecoderFactory()
    schema, channel, _ = msgs[TOPIC_JOINT_STATES][0]
    assert (schema.name, schema.encoding, channel.message_encoding) == \
        ("sensor_msgs/msg/JointState", "ros2msg", "cdr")
    decode = factory.decoder_for("cdr", schema)
    for j, (_, _, m) in enumerate(msgs[TOPIC_JOINT_STATES]):
        js = decode(m.data)
        i = 10 * j                                      # every 10th cycle (by seq)
        row = run.rows[i]
        assert list(js.name) == ["joint2", "joint3"]
        assert js.header.stamp.sec * 10**9 + js.header.stamp.nanosec == m.log_time == LOCKSTEP_EPOCH_NS + i * 10**6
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
    evs = [_decode(sc, m) for sc, _, m in msgs[TOPIC_EVENTS]]
    sup = [e for e in evs if e.kind == "supervisor"]
    assert len(sup) == 1
    e = sup[0]
    assert (e.cycle, e.stamp_ns, e.t_s, e.reason) == (20, 19_000_000, 0.02, "residual over threshold")
    assert json.loads(e.fields_json) == {"decision": "RECONFIGURE"}
    # No mark_start: a lossless recorder's epoch is the lockstep one; the event takes the log
    # time of the cycle it follows (19).
    i_sup = [x.kind for x in evs].index("supervisor")
    assert msgs[TOPIC_EVENTS][i_sup][2].log_time == LOCKSTEP_EPOCH_NS + 19_000_000
    frames = [_decode(sc, m) for sc, _, m in msgs[TOPIC_CAN]]
    f0, f1 = frames
    assert (f0.stamp_ns, f0.cycle, f0.id, f0.extended, f0.dlc, bytes(f0.data[:3]), f0.rx) == \
        (20_000_000, 20, 0x181, False, 3, bytes([1, 2, 3]), True)
    assert (f1.id, f1.rx, bytes(f1.data)) == (0x201, False, bytes(8))
    # A frame's log time: its stamp on the run's time base (the stamps here are loop time).
    assert [m.log_time for _, _, m in msgs[TOPIC_CAN]] == [LOCKSTEP_EPOCH_NS + 20_000_000] * 2
    assert (f0.header.stamp.sec, f0.header.stamp.nanosec) == divmod(LOCKSTEP_EPOCH_NS + 20_000_000, 10**9)


def test_fixed_cdr_encoders_give_mcap_ros2_bytes():
    # Oracle: mcap_ros2's own CDR encoder of the same values, for random rows with the edge
    # values (NaN, +-inf, -0.0, denormals, negative counts) and every fixed-size message.
    import math

    from mcap_ros2._dynamic import serialize_dynamic

    from rtcore.log import schemas as S
    from rtcore.log.ring import FRAME_DTYPE

    layout = RecordLayout(("read", "estimate", "detect", "supervise", "control", "write", "record"))
    cc = S.CycleCdr(layout.columns, tolerance_rad=(0.005, 0.0025), torque_limit_nm=(90.0, 80.5))
    rng = np.random.default_rng(7)
    specials = [0.0, -0.0, 1e300, -5e-324, math.nan, math.inf, -math.inf]
    n = 200
    rows = rng.normal(size=(n, layout.width)) * 10.0 ** rng.integers(-12, 12, size=(n, layout.width))
    mask = rng.random((n, layout.width)) < 0.2
    rows[mask] = rng.choice(specials, size=mask.sum())
    for c, _, t in cc.fields:
        if t != "float64":
            lo, hi = {"uint8": (0, 255), "int32": (-(2**31), 2**31 - 1), "uint32": (0, 2**32 - 1)}.get(t, (0, 2**53))
            rows[:, layout.index[c]] = rng.integers(lo, hi, size=n, endpoint=True)
    log_ns = S.LOCKSTEP_EPOCH_NS + rng.integers(0, 10**12, size=n)
    joints = rng.random(n) < 0.5
    ix = layout.index
    cycles, js = cc.encode(rows, log_ns, joints)
    enc = serialize_dynamic(S.CYCLE_TYPE, cc.msgdef)[S.CYCLE_TYPE]
    enc_js = serialize_dynamic(S.JOINT_STATE_TYPE, S.JOINT_STATE_MSGDEF)[S.JOINT_STATE_TYPE]
    jit = iter(js)
    def urad(e):          # the derived error: whole microradians, int32 (NaN 0, beyond it clipped)
        if math.isnan(e):
            return 0
        return 2**31 - 1 if e * 1e6 >= 2**31 - 1 else -(2**31) if e * 1e6 <= -(2**31) else round(e * 1e6)

    for k in range(n):
        head = S._header(log_ns[k])
        vals = {f: (int(rows[k, i]) if t != "float64" else float(rows[k, i])) for i, (_, f, t) in enumerate(cc.fields)}
        r = rows[k]
        q = {j: r[ix[f"q{j}_true_rad"]] if math.isfinite(r[ix[f"q{j}_true_rad"]]) else r[ix[f"q{j}_meas_rad"]]
             for j in (2, 3)}
        with np.errstate(invalid="ignore", over="ignore"):
            derived = {"e2_urad": urad(r[ix["q2_ref_rad"]] - q[2]), "e3_urad": urad(r[ix["q3_ref_rad"]] - q[3]),
                       "tolerance2_urad": 5000, "tolerance3_urad": 2500, "tau2_limit_nm": 90.0, "tau3_limit_nm": 80.5}
        assert enc({"header": head, **vals, **derived}) == cycles[k], k
        if joints[k]:
            r = rows[k]
            assert enc_js({"header": head, "name": list(S.JOINT_NAMES),
                           "position": [r[ix["q2_meas_rad"]], r[ix["q3_meas_rad"]]],
                           "velocity": [r[ix["qd2_est_rad_s"]], r[ix["qd3_est_rad_s"]]],
                           "effort": [r[ix["tau2_actual_nm"]], r[ix["tau3_actual_nm"]]]}) == next(jit), k
    np.testing.assert_array_equal(cc.decode(cycles), rows)
    fr = np.zeros(50, FRAME_DTYPE)
    fr["id"] = rng.integers(0, 2**29, 50)
    fr["dlc"] = rng.integers(0, 9, 50)
    fr["flags"] = rng.integers(0, 16, 50)
    fr["data"] = rng.integers(0, 2**63, 50)
    fr["stamp_ns"] = rng.integers(-2**40, 2**40, 50)
    fr["after_row"] = rng.integers(0, 2**40, 50)
    msgs = S.encode_frames(fr, log_ns[:50])
    enc_can = serialize_dynamic(S.CAN_TYPE, S.CAN_MSGDEF)[S.CAN_TYPE]
    for k, f in enumerate(fr):
        flags = int(f["flags"])
        assert enc_can({"header": S._header(log_ns[k]), "stamp_ns": int(f["stamp_ns"]), "cycle": int(f["after_row"]),
                        "id": int(f["id"]), "extended": bool(flags & 2), "rx": bool(flags & 1),
                        "error": bool(flags & 4), "remote": bool(flags & 8), "dlc": int(f["dlc"]),
                        "data": list(int(f["data"]).to_bytes(8, "little"))}) == msgs[k], k


def test_a_non_finite_row_goes_bit_for_bit(tmp_path):
    # The cycle with a non-finite torque (the one that stops safely) records tau_cmd as it was:
    # +-inf and NaN reach the log as such in float columns; an integer column holds the loop's
    # integers, and a non-finite value there is 0.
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
    rows = read_log(path).rows
    assert rows[:, ix["seq"]].tolist() == list(range(5))
    bad = rows[3]
    assert bad[ix["tau2_cmd_nm"]] == float("inf") and bad[ix["tau3_cmd_nm"]] == float("-inf")
    assert np.isnan(bad[ix["E2_rad_s"]]) and bad[ix["mode"]] == 0
    assert rows[2, ix["tau2_cmd_nm"]] == 0.0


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
