"""What the fuzz suite (tests/test_fuzz.py) and its kept failures (tests/test_fuzz_found.py)
share: the in-process call and its rules, the time limit, hostile values and mutations of the
shipped config and scenarios, and the logs to damage (rtcore's and the mcap library's copies)."""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import signal
from pathlib import Path

import yaml
from hypothesis import HealthCheck, Phase, settings
from hypothesis import strategies as st

from rtcore.config import CONFIG_DIR

SCALE = int(os.environ.get("RTCORE_FUZZ", "0") or 0)


def fuzz(examples: int):
    """Hypothesis settings of a fuzz case: ``examples`` derandomised, or RTCORE_FUZZ x as many random."""
    # Without the explain phase: its line tracing slows a run (a plot) many times over.
    return settings(max_examples=examples * max(SCALE, 1), deadline=None, derandomize=SCALE == 0,
                    database=None, phases=[p for p in Phase if p is not Phase.explain],
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                           HealthCheck.data_too_large])


class Hang(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds: float):
    """Fail (``Hang``) a call that runs longer than ``seconds``."""
    def on_alarm(signum, frame):
        raise Hang(f"still running after {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def call(main, argv, capsys, limit_s: float = 30.0) -> tuple[int, str, str]:
    """``main(argv)`` in process: its exit status, stdout and stderr, checked against the rules
    every command keeps on any input."""
    capsys.readouterr()
    with time_limit(limit_s):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:           # argparse's --help
            code = exc.code or 0
    out, err = capsys.readouterr()
    assert isinstance(code, int), (argv, code)
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    if code == 2:
        assert len(lines) == 1, (argv, err)
    elif code != 0:
        assert len(lines) <= 1, (argv, err)
    return code, out, err


# -- hostile values ---------------------------------------------------------------------------
HOSTILE = [None, True, False, 0, -1, 1, 2, 3, 7, 2 ** 63, -(2 ** 63), 10 ** 12, 0.5, -0.0, 1e-300, 1e308,
           -1e308, math.nan, math.inf, -math.inf, "", "abc", "1e6", "1_000", "nan", "\x00", "ü" * 3,
           [], [1], [0, 0], [1, 2, 3], [math.nan, 1.0], ["a", "b"], [[1, 2]], {}, {"x": 1}]
# Command-line words: every kind of number, and none.
WORDS = ["nan", "inf", "-inf", "-1", "0", "1", "0.001", "1e-9", "1e308", "1e309", "2.5", "7", "1_000",
         "1e3", "0x10", "", "abc", "-", "--", "--json", " ", "ü", "\x7f", "20000", "20001", "127", "128"]


def paths(node, prefix=()):
    """Every path to a node of a nested dict/list (the root excluded)."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        yield (*prefix, k)
        yield from paths(v, (*prefix, k))


def mutate(data, plain: dict, *, keep=()) -> dict:
    """1-3 of: a node set to a hostile value, a key deleted, an unknown key added."""
    plain = copy.deepcopy(plain)
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        where = [p for p in paths(plain) if p[0] not in keep]
        if not where:
            break
        path = data.draw(st.sampled_from(where), label="path")
        parent = plain
        for k in path[:-1]:
            parent = parent[k]
        op = data.draw(st.sampled_from(["set", "set", "delete", "add"]), label="op")
        if op == "set":
            parent[path[-1]] = copy.deepcopy(data.draw(st.sampled_from(HOSTILE), label="value"))
        elif op == "delete" and isinstance(parent, dict):
            del parent[path[-1]]
        elif op == "delete":
            parent.pop(path[-1])
        elif isinstance(parent, dict):
            parent[data.draw(st.sampled_from(["bogus", "x", "1", "duration", "path"]), label="key")] = 1
    return plain


def garbled(data, plain) -> str:
    """The YAML of ``plain``, sometimes with characters flipped or cut off."""
    text = yaml.safe_dump(plain, sort_keys=False, allow_unicode=True)
    if data.draw(st.booleans(), label="garble"):
        chars = list(text)
        for _ in range(data.draw(st.integers(1, 4), label="flips")):
            i = data.draw(st.integers(0, len(chars) - 1), label="at")
            chars[i] = data.draw(st.sampled_from(list(":-[]{}'\"#&*!|>%@`\t\n ,?0.e")), label="char")
        text = "".join(chars)
    if data.draw(st.booleans(), label="cut"):
        text = text[: data.draw(st.integers(0, len(text)), label="cut_at")]
    return text


def shipped_config() -> dict:
    plain = yaml.safe_load((CONFIG_DIR / "rtcore.yaml").read_text())
    # The files it names, absolute: the mutated copy lives elsewhere.
    plain["control"]["robot"] = str(CONFIG_DIR / plain["control"]["robot"])
    plain["estimator"]["threshold_file"] = str(CONFIG_DIR / plain["estimator"]["threshold_file"])
    return plain


def spy_drive_writes(monkeypatch) -> list:
    """Every torque the simulated plant's HAL passes to its drives (``SimJointIO._write``),
    from now on (conftest's ``drive_writes``)."""
    from rtcore.drivers.sim import SimJointIO

    seen = []
    write = SimJointIO._write

    def spy(self, command):
        seen.append((command.torque_nm, self.torque_limit_nm))
        return write(self, command)

    monkeypatch.setattr(SimJointIO, "_write", spy)
    return seen


def check_run(code: int, out: str, writes) -> None:
    """A run that started: it did not end because a task raised; the drives got finite torques
    within the HAL's limits."""
    if code in (0, 1) and out.lstrip().startswith("{"):
        report = json.loads(out)
        assert report["stop_reason"] != "task_error", report["stop_detail"]
    for (t2, t3), (l2, l3) in writes:
        assert math.isfinite(t2) and math.isfinite(t3) and abs(t2) <= l2 and abs(t3) <= l3


CONFIG = shipped_config()


SCENARIOS = {n: yaml.safe_load((CONFIG_DIR / "scenarios" / f"{n}.yaml").read_text())
             for n in ("nominal", "waypoints", "derating", "paper-fault", "ideal")}
for _plain in SCENARIOS.values():
    _plain["reference"] = "nominal"        # no planning per example (its own fuzz would be slow)
    for _f in _plain.get("faults") or ():
        _f["time_s"] = 0.01                # inside the short run


def transcode(src: Path, dst: Path, compression: str, foreign: bool) -> None:
    """``src`` rewritten by the mcap library in ``compression`` chunks: every schema, channel,
    message, metadata record and attachment; with ``foreign``, channels of another program too
    (JSON on a topic of its own, raw bytes under a schema rtcore does not know, and a second
    channel on rtcore's cycle topic whose messages are not rows)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    with open(src, "rb") as fi, open(dst, "wb") as fo:
        reader = make_reader(fi)
        w = Writer(fo, compression=CompressionType[compression.upper()], chunk_size=8192)
        w.start(profile="", library="test_fuzz")
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas.get(channel.schema_id, 0), channel.metadata)
            w.add_message(channels[channel.id], log_time=msg.log_time, publish_time=msg.publish_time,
                          data=msg.data, sequence=msg.sequence)
        if foreign:
            sj = w.register_schema("other.Thing", "jsonschema", b'{"type": "object"}')
            sb = w.register_schema("other.Blob", "protobuf", b"\x0a\x03abc")
            cj = w.register_channel("/other/json", "json", sj)
            cb = w.register_channel("/other/blob", "protobuf", sb)
            cc = w.register_channel("/rtcore/cycle", "json", sj)
            for i in range(50):
                w.add_message(cj, log_time=i * 10**6, publish_time=i * 10**6, data=b'{"i": %d}' % i)
                w.add_message(cb, log_time=i * 10**6, publish_time=i * 10**6, data=bytes([i] * i))
                w.add_message(cc, log_time=i * 10**6, publish_time=i * 10**6,
                              data=[b'{"seq": "x"}', b"[1, 2]", b'{"t_s": null}', b"not json"][i % 4])
        for rec in reader.iter_metadata():
            w.add_metadata(rec.name, rec.metadata)
        for att in reader.iter_attachments():
            w.add_attachment(att.create_time, att.log_time, att.name, att.media_type, att.data)
        w.finish()


def make_logs(tmp: Path) -> dict:
    """A short paper-fault log as rtcore writes it (zstd, the fault at 0.01 s), and the mcap library's copies of it
    in each compression, with and without foreign channels: {(compression, foreign): bytes}
    (conftest's ``fuzz_logs``)."""
    from rtcore.cli.main import main

    class Logs(dict):
        def __repr__(self):            # not the bytes, in a failure's report
            return f"<logs {sorted(self)}>"

    base = tmp / "base.mcap"
    scenario = tmp / "paper-fault.yaml"          # its fault inside the 0.3-s run (SCENARIOS)
    scenario.write_text(yaml.safe_dump(SCENARIOS["paper-fault"]))
    assert main(["sim", "--scenario", str(scenario), "--duration", "0.3", "--log", str(base)]) == 0
    out = Logs({("rtcore", False): base.read_bytes()})
    for compression in ("zstd", "lz4", "none"):
        for foreign in (False, True):
            dst = tmp / f"{compression}-{foreign}.mcap"
            transcode(base, dst, compression, foreign)
            out[(compression, foreign)] = dst.read_bytes()
    return out


