"""Hostile input (issue 23): random and mutated config and scenario files, command lines, MCAP
logs and CAN frames, into the commands in process (``main(argv)``) and a few as subprocesses.

What every case holds: no exception leaves a ``main`` (no traceback); a refusal is one line on
stderr and a nonzero exit (2 for bad input); no call runs past its time limit (no hang); a run
that starts never ends because a task raised, and no NaN or out-of-limit torque reaches a
drive (the HAL's ``_write`` on the simulated plant, the RPDOs on the CAN wire).

The examples are derandomised (the same ones every run, well inside a minute in all);
``RTCORE_FUZZ=N`` runs N times as many, freshly random, to search further. Inputs a search
found failing are kept as regression cases in tests/test_fuzz_found.py.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import uuid

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzzing import (
    CONFIG,
    SCENARIOS,
    WORDS,
    call,
    check_run,
    fuzz,
    garbled,
    mutate,
    time_limit,
)


@fuzz(80)
@given(data=st.data())
def test_mutated_config_files(data, tmp_path_factory, capsys, drive_writes):
    from rtcore.cli.main import main

    path = tmp_path_factory.mktemp("cfg") / "rtcore.yaml"
    path.write_text(garbled(data, mutate(data, CONFIG)))
    drive_writes.clear()
    code, out, _ = call(main, ["sim", "--config", path, "--duration", "0.005", "--json"], capsys)
    assert code in (0, 1, 2)
    check_run(code, out, drive_writes)


@fuzz(80)
@given(data=st.data(), name=st.sampled_from(sorted(SCENARIOS)), backend=st.sampled_from(["sim", "can"]))
def test_mutated_scenario_files(data, name, backend, tmp_path_factory, capsys, drive_writes):
    from rtcore.cli.main import main

    path = tmp_path_factory.mktemp("sc") / "scenario.yaml"
    path.write_text(garbled(data, mutate(data, SCENARIOS[name], keep=("reference",))))
    drive_writes.clear()
    code, out, _ = call(main, ["sim", "--scenario", path, "--duration", "0.03", "--backend", backend,
                               "--json"], capsys)
    assert code in (0, 1, 2)
    check_run(code, out, drive_writes)


# -- command lines ----------------------------------------------------------------------------
def _parsers():
    """(main, the words before the options, the parser) of every command."""
    import argparse

    from rtcore.tools.rtlog import cli as rtlog_cli

    from rtcore.cli import main as cli
    from rtcore.cli import sim_plant_cmd

    for name in cli.COMMANDS:
        parser = cli.build_parser([name])
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        yield f"rtcore {name}", cli, [name], sub.choices[name]
    yield "sim-plant", sim_plant_cmd, [], sim_plant_cmd.build_parser()
    sub = next(a for a in rtlog_cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        yield f"rtlog {name}", rtlog_cli, [name], parser


PARSERS = {label: (mod, before, [a for a in parser._actions if a.option_strings])
           for label, mod, before, parser in _parsers()}


@fuzz(200)
@given(data=st.data(), label=st.sampled_from(sorted(PARSERS)))
def test_random_command_lines_parse_or_are_refused_in_one_line(data, label, capsys):
    """Any words after any command: parsed, or one line and exit 2 (the parse alone: the
    commands that run are fuzzed below with bounded run lengths)."""
    from rtcore.cli.args import parse

    mod, before, actions = PARSERS[label]
    words = list(before)
    for _ in range(data.draw(st.integers(0, 6), label="options")):
        action = data.draw(st.sampled_from(actions), label="option")
        words.append(data.draw(st.sampled_from(action.option_strings), label="spelling"))
        if action.nargs != 0:
            words.append(data.draw(st.sampled_from(WORDS + list(action.choices or ())), label="value"))
    if data.draw(st.booleans(), label="junk"):
        words.insert(data.draw(st.integers(0, len(words)), label="junk_at"),
                     data.draw(st.sampled_from(WORDS + ["-x", "--no-such", "sim"]), label="junk_word"))
    parser = mod.build_parser(words) if hasattr(mod, "COMMANDS") else mod.build_parser()

    def parse_only(argv):
        args = parse(parser, argv)
        return args if isinstance(args, int) else 0

    call(parse_only, words, capsys, limit_s=10)


SIM_OPTIONS = {
    "--scenario": ["nominal", "derating", "no-such", "/no/such.yaml", "{tmp}/empty.yaml", "{tmp}",
                   "{tmp}/list.yaml"],
    "--config": ["/no/such.yaml", "{tmp}", "{tmp}/empty.yaml", "{tmp}/list.yaml", "{tmp}/binary.yaml"],
    "--trajectory": ["/no/such.csv", "{tmp}", "{tmp}/empty.yaml", "{tmp}/junk.csv"],
    "--log": ["{tmp}/run.mcap", "/no/such/dir/run.mcap", "{tmp}", "/proc/run.mcap"],
    "--plot": ["{tmp}/p.png", "/no/such/dir/p.png", "{tmp}"],
    "--priority": ["auto", "dynamics", "saturation"],
    "--backend": ["sim", "can"],
    "--no-accommodation": None,
    "--wall-clock": None,
}


@pytest.fixture(scope="module")
def junk_files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("junk")
    (tmp / "empty.yaml").write_text("")
    (tmp / "list.yaml").write_text("- 1\n- 2\n")
    (tmp / "binary.yaml").write_bytes(bytes(range(256)))
    (tmp / "junk.csv").write_text("t,q2\n1,2\nabc\n")
    return tmp


@fuzz(25)
@given(data=st.data())
def test_random_sim_command_lines_run_or_are_refused_in_one_line(data, junk_files, capsys):
    from rtcore.cli.main import main

    words = ["sim", "--duration", data.draw(st.sampled_from(["0.002", "0.02"]), label="duration")]
    for opt in data.draw(st.lists(st.sampled_from(sorted(SIM_OPTIONS)), max_size=3, unique=True), label="opts"):
        words.append(opt)
        if SIM_OPTIONS[opt] is not None:
            words.append(data.draw(st.sampled_from(SIM_OPTIONS[opt]), label=opt).format(tmp=junk_files))
    if data.draw(st.booleans(), label="json"):
        words.append("--json")
    code, out, _ = call(main, words, capsys)
    assert code in (0, 1, 2)
    if code in (0, 1) and "--json" in words:
        assert json.loads(out)["stop_reason"] != "task_error"


# -- MCAP logs ----------------------------------------------------------------------------------
def _damage(data, raw: bytes) -> bytes:
    """Bytes flipped, a range cut out or the file cut off (at least one of them)."""
    b = bytearray(raw)
    ops = data.draw(st.lists(st.sampled_from(["flip", "flip", "cut", "hole", "none"]), min_size=1, max_size=3),
                    label="damage")
    for op in ops:
        if not b:
            break
        if op == "flip":
            for _ in range(data.draw(st.integers(1, 8), label="flips")):
                i = data.draw(st.integers(0, len(b) - 1), label="flip_at")
                b[i] ^= data.draw(st.integers(1, 255), label="xor")
        elif op == "cut":
            b = b[: data.draw(st.integers(0, len(b)), label="cut_at")]
        elif op == "hole":
            i = data.draw(st.integers(0, len(b) - 1), label="hole_at")
            del b[i: i + data.draw(st.integers(1, 64), label="hole_len")]
    return bytes(b)


RTLOG_COMMANDS = ["info", "info --json", "doctor", "doctor --json", "recover", "export", "jitter --json",
                  "plot", "replay"]


@fuzz(60)
@given(data=st.data(),
       kind=st.sampled_from([("rtcore", False)] + [(c, f) for c in ("zstd", "lz4", "none") for f in (False, True)]),
       command=st.sampled_from(RTLOG_COMMANDS))
def test_damaged_logs_into_rtlog_and_replay(data, kind, command, fuzz_logs, tmp_path_factory, capsys):
    from rtcore.tools.rtlog.cli import main as rtlog_main

    from rtcore.cli.main import main as rtcore_main

    tmp = tmp_path_factory.mktemp("log")
    path = tmp / "in.mcap"
    path.write_bytes(_damage(data, fuzz_logs[kind]))
    word, *flags = command.split()
    if word == "replay":
        code, out, _ = call(rtcore_main, ["replay", path, "--json"], capsys)
        assert code in (0, 1, 2)
        if code in (0, 1):
            assert json.loads(out)["stop_reason"] != "task_error"
        return
    argv = [word, path, *flags]
    if word == "recover":
        argv.append(tmp / "out.mcap")
    elif word == "export":
        argv += ["--out", tmp / "out.csv"]
    elif word == "plot":
        argv += ["--out", tmp / "out.png"]
    code, out, _ = call(rtlog_main, argv, capsys)
    assert code in (0, 1, 2)
    if "--json" in flags and code in (0, 1):
        json.loads(out)


@pytest.mark.parametrize("kind", [("rtcore", False), ("zstd", True), ("lz4", False), ("lz4", True),
                                  ("none", False), ("none", True)])
def test_undamaged_copies_are_healthy_and_replay_identically(kind, fuzz_logs, tmp_path, capsys):
    """The fuzz's starting points are sound: every copy is a healthy log, and replays exactly
    (the foreign channels ignored)."""
    from rtcore.tools.rtlog.cli import main as rtlog_main

    from rtcore.cli.main import main as rtcore_main

    path = tmp_path / "in.mcap"
    path.write_bytes(fuzz_logs[kind])
    assert call(rtlog_main, ["doctor", path], capsys)[0] == 0
    code, out, _ = call(rtcore_main, ["replay", path, "--json"], capsys)
    r = json.loads(out)
    assert code == 0 and r["identical"] and r["cycles"] == 300


# -- CAN frames into the controller's backend -------------------------------------------------------
@pytest.fixture(scope="module")
def can_world():
    from rtcore.cli.wiring import (
        build_plant,
        load_scenario,
        nominal_model,
        nominal_trajectory,
        rad_per_count,
    )
    from rtcore.config import load_config

    cfg = load_config()
    cfg = dataclasses.replace(cfg, estimator=dataclasses.replace(cfg.estimator, enabled=False),
                              supervisor=dataclasses.replace(cfg.supervisor, enabled=False))
    sc = load_scenario("nominal")
    model = nominal_model(cfg)
    traj = nominal_trajectory(cfg, sc)
    return cfg, sc, model, traj, lambda: build_plant(cfg, sc, model, q0=traj.q[0]), rad_per_count(cfg, model)


OUR_IDS = [0x000, 0x080, 0x082, 0x083, 0x182, 0x183, 0x202, 0x203, 0x082, 0x702, 0x703, 0x7FF]


@st.composite
def frames(draw):
    """A CAN frame: an id of this bus's protocol or any, standard or extended, data frame of any
    length and content, remote or error frame; for our TPDO, heartbeat and EMCY ids often a
    well-formed payload with hostile fields."""
    from rtcore.drivers.can import protocol as p

    kind = draw(st.sampled_from(["ours", "ours", "ours", "any", "extended", "remote", "error", "encoded"]))
    if kind == "error":
        return can.Message(is_error_frame=True, arbitration_id=draw(st.integers(0, (1 << 29) - 1)),
                           data=draw(st.binary(max_size=8)))
    if kind == "remote":
        return can.Message(arbitration_id=draw(st.sampled_from(OUR_IDS)), is_remote_frame=True,
                           dlc=draw(st.integers(0, 8)), is_extended_id=False)
    if kind == "extended":
        return can.Message(arbitration_id=draw(st.integers(0, (1 << 29) - 1)), is_extended_id=True,
                           data=draw(st.binary(max_size=8)))
    if kind == "encoded":
        node = draw(st.sampled_from([2, 3]))
        what = draw(st.sampled_from(["tpdo", "heartbeat", "emcy"]))
        if what == "tpdo":
            cob, data = p.encode_tpdo(node, draw(st.integers(-(2 ** 31), 2 ** 31 - 1)),
                                      draw(st.integers(0, 0xFFFF)),
                                      draw(st.sampled_from([0, 1, -1000, 1000, 32767, -32768])))
        elif what == "heartbeat":
            cob, data = p.heartbeat_id(node), bytes([draw(st.sampled_from([0, 4, 5, 0x7F, 0x33, 0xFF]))])
        else:
            cob, data = p.emcy_id(node), draw(st.binary(min_size=8, max_size=8))
        return can.Message(arbitration_id=cob, data=data, is_extended_id=False)
    cob = draw(st.sampled_from(OUR_IDS)) if kind == "ours" else draw(st.integers(0, 0x7FF))
    return can.Message(arbitration_id=cob, data=draw(st.binary(max_size=8)), is_extended_id=False)


@fuzz(60)
@given(bursts=st.lists(st.tuples(st.integers(0, 119), st.lists(frames(), min_size=1, max_size=40)),
                       min_size=1, max_size=6))
def test_random_frames_into_the_can_backend(bursts, can_world):
    """Bursts of random frames at random cycles, inside the TPDO window: the run completes or
    stops safely (never by a raising task) within its time, and every RPDO on the wire carries
    a torque within the limits (per mille of the rated torque, an integer: no NaN reaches the wire)."""
    from rtcore.drivers.can import protocol as p
    from rtcore.drivers.can.backend import CanJointIO
    from rtcore.drivers.can.sdo import eds_torque_scale
    from rtcore.sim_plant.drive import DriveSet, DriveSpec, InProcessDrives

    from rtcore.control.loop import ControlLoop
    from rtcore.runtime.clock import SimClock
    from rtcore.runtime.executive import StopReason

    cfg, _sc, model, traj, make_plant, rpc = can_world
    channel = f"fuzz-{uuid.uuid4().hex}"
    ctrl_bus, drive_bus, attacker = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    sent = []
    send = ctrl_bus.send

    def spy(msg, timeout=None):      # what the controller puts on the wire
        sent.append(msg)
        return send(msg, timeout)

    ctrl_bus.send = spy
    drive_set = DriveSet(make_plant(), cfg.bus.node_ids, DriveSpec(), send=lambda f: None)
    pumped = InProcessDrives(drive_set, drive_bus, 1.0 / cfg.timing.rate_hz)
    pumped.start()
    hal = CanJointIO(ctrl_bus, cfg.bus, rate_hz=cfg.timing.rate_hz, torque_limit_nm=cfg.control.torque_limit_nm,
                     rad_per_count=rpc, drives=pumped, log=lambda line: None)
    at = {}
    for k, fs in bursts:
        at.setdefault(k, []).extend(fs)
    pump = pumped.pump

    def pump_and_inject(periods=1):
        pump(periods)
        if hal.running:
            for f in at.get(drive_set.sync_index - hal.startup_cycles - 1, ()):
                attacker.send(f)

    pumped.pump = pump_and_inject
    try:
        loop = ControlLoop(cfg, model, hal, traj, rpc)
        ex = loop.make_executive(SimClock())
        with time_limit(30), hal:
            result = ex.run(max_cycles=150)
        assert result.reason in (StopReason.COMPLETED, StopReason.SAFE_STOP), result.detail
        if result.reason is StopReason.SAFE_STOP:
            assert result.detail
        # The wire carries per mille of the drive's rated torque (its EDS): the limits in that unit.
        wire = eds_torque_scale()
        limit = {p.rpdo1_id(n): wire.to_permille(lim) for n, lim in zip((2, 3), cfg.control.torque_limit_nm)}
        rpdos = [(limit[m.arbitration_id], p.decode_rpdo(bytes(m.data))) for m in sent if m.arbitration_id in limit]
        assert len(rpdos) >= 2 * result.cycles
        for lim, rec in rpdos:
            assert abs(rec.torque_permille) <= lim
    finally:
        if hal.started:
            hal.stop()
        attacker.shutdown()


# -- a few as the user runs them: separate processes, their exit codes -------------------------------
def _cli(*argv, module="rtcore.cli.main") -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *map(str, argv)], capture_output=True, text=True, check=False,
                          timeout=120)


def test_refusals_as_processes(tmp_path, fuzz_logs):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(fuzz_logs[("lz4", True)][:100])
    bad = tmp_path / "bad.yaml"
    bad.write_text("timing: {rate_hz: .nan}\n")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"PK\x03\x04 not a log")
    cases = [
        (_cli("sim", "--duration", "nan"), 2),
        (_cli("sim", "--config", bad, "--duration", "0.01"), 2),
        (_cli("replay", cut), 2),
        (_cli("info", junk, module="rtcore.tools.rtlog.cli"), 2),
        (_cli("doctor", cut, module="rtcore.tools.rtlog.cli"), 1),
    ]
    for proc, want in cases:
        assert proc.returncode == want, (proc.args, proc.stderr)
        assert "Traceback" not in proc.stderr
        if want == 2:
            assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


