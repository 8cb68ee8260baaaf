"""Foxglove's own readers and decoders under Node.js, on a fresh log and on the live view.

The packages (tests/js/package.json, pinned by its package-lock.json: @mcap/core,
@foxglove/rosmsg, @foxglove/rosmsg2-serialization, @foxglove/ws-protocol, their wasm
decompressors and ``ws``) are installed by ``npm ci`` once into a cache directory keyed by the
lock file (~/.cache/rtcore/npm-<hash>, or $RTCORE_NPM_CACHE), and the scripts run there. The
test skips, saying why, only when node or npm is not installed.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rtcore.cli.wiring import load_scenario, run_sim
from rtcore.log.reader import read_log
from rtcore.log.schemas import (
    TOPIC_CAN,
    TOPIC_CYCLE,
    TOPIC_EVENTS,
    TOPIC_JOINT_STATES,
    TOPIC_TIMING,
)

JS = Path(__file__).parent / "js"
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def node_env():
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip(f"SKIPPED LOUDLY: Foxglove's decoders need Node.js and npm, not found on PATH "
                    f"(node: {node}, npm: {npm})")
    lock = (JS / "package-lock.json").read_bytes()
    key = hashlib.sha256(lock + (JS / "package.json").read_bytes()).hexdigest()[:16]
    base = Path(os.environ.get("RTCORE_NPM_CACHE") or Path.home() / ".cache" / "rtcore")
    env_dir = base / f"npm-{key}"
    if not (env_dir / ".installed").exists():
        env_dir.mkdir(parents=True, exist_ok=True)
        for f in ("package.json", "package-lock.json"):
            shutil.copy(JS / f, env_dir / f)
        r = subprocess.run([npm, "ci", "--ignore-scripts", "--no-audit", "--no-fund"], check=False, cwd=env_dir,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"npm ci in {env_dir} failed:\n{r.stderr[-2000:]}"
        (env_dir / ".installed").write_text(key)
    for script in JS.glob("*.mjs"):          # beside node_modules, so that imports resolve
        shutil.copy(script, env_dir / script.name)
    return node, env_dir


def _node(node_env, script, *args, timeout=120) -> dict:
    node, env_dir = node_env
    r = subprocess.run([node, str(env_dir / script), *map(str, args)], check=False, capture_output=True, text=True,
                       timeout=timeout, cwd=env_dir)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def can_run(tmp_path_factory, cfg):
    """A fresh log of every channel: the CAN emulation (for /rtcore/can) with the paper's fault
    (supervisor events)."""
    path = tmp_path_factory.mktemp("node") / "all.mcap"
    run = run_sim(cfg, load_scenario("paper-fault"), duration_s=2.2, backend="can", log_path=path)
    return run, path


def test_mcap_core_reads_every_channel_and_rosmsg2_decodes_every_message(node_env, can_run):
    run, path = can_run
    got = _node(node_env, "read_log.mjs", path)
    assert got["errors"] == []
    topics = got["topics"]
    assert set(topics) == {TOPIC_CYCLE, TOPIC_JOINT_STATES, TOPIC_EVENTS, TOPIC_TIMING, TOPIC_CAN}
    for topic, t in topics.items():
        assert t["messages"] > 0 and t["errors"] == 0, topic
    assert sum(t["messages"] for t in topics.values()) == got["statistics_messages"]
    assert topics[TOPIC_CYCLE]["messages"] == len(run.rows)
    # Every numeric field of the cycle, under its ROS 2 name, with the trace's values.
    layout = run.loop.layout
    for key, k in (("first", 0), ("last", len(run.rows) - 1)):
        msg = topics[TOPIC_CYCLE][key]
        for c in layout.columns:
            v = msg[c.lower()]
            want = run.rows[k, layout.index[c]]
            assert isinstance(v, (int, float)) or (isinstance(v, str) and not np.isfinite(want)), (c, v)
            if np.isfinite(want):
                assert v == want, (c, v, want)
    # Log times: the lockstep epoch plus loop time (Unix ns, 2020-01-01).
    assert topics[TOPIC_CYCLE]["log_time_first"] == 1_577_836_800_000_000_000
    stamp = topics[TOPIC_CYCLE]["first"]["header"]["stamp"]
    assert (stamp["sec"], stamp["nanosec"]) == (1_577_836_800, 0)
    assert topics[TOPIC_EVENTS]["last"]["kind"] == "run_end"
    assert {t["name"] for t in topics[TOPIC_TIMING]["first"]["tasks"]} == set(layout.task_names)
    assert topics[TOPIC_JOINT_STATES]["first"]["name"] == ["joint2", "joint3"]
    assert len(topics[TOPIC_CAN]["first"]["data"]) == 8


def test_layout_message_paths_resolve_to_fields_of_the_schemas(can_run):
    """Every message path of config/foxglove/*.json names a topic of the log and a field of that
    topic's message definition (nested fields, arrays with a filter, and a field of the
    filtered element)."""
    from rtcore.log.schemas import (
        CAN_MSGDEF,
        EVENT_MSGDEF,
        JOINT_STATE_MSGDEF,
        TIMING_MSGDEF,
        cycle_msgdef,
    )

    run, _ = can_run
    defs = {TOPIC_CYCLE: cycle_msgdef(run.loop.layout.columns), TOPIC_EVENTS: EVENT_MSGDEF,
            TOPIC_TIMING: TIMING_MSGDEF, TOPIC_CAN: CAN_MSGDEF, TOPIC_JOINT_STATES: JOINT_STATE_MSGDEF}
    layouts = sorted((REPO / "config" / "foxglove").glob("*.json"))
    assert layouts, "no shipped layout"
    paths = []
    for f in layouts:
        text = f.read_text()
        json.loads(text)
        paths += re.findall(r'"value": "(/[a-z_/]+\.[^"]+)"', text.replace('\\"', "'"))
        for topic in re.findall(r'"topicPath": "([^"]+)"', text):
            assert topic in defs, (f.name, topic)
    assert len(paths) >= 15
    for p in paths:
        topic, _, rest = p.partition(".")
        assert topic in defs, p
        _resolve(defs[topic], rest, p)


def _msg_types(msgdef: str) -> dict[str, dict[str, str]]:
    """{type name: {field: type}} of a concatenated ROS 2 definition (first: "")."""
    out: dict[str, dict[str, str]] = {}
    for i, section in enumerate(msgdef.split("=" * 80)):
        name = ""
        fields = {}
        for line in section.splitlines():
            line = line.split("#")[0].strip()
            if line.startswith("MSG:"):
                name = line.split()[1]
            elif line:
                typ, field = line.split()[:2]
                fields[field] = typ
        out[name if i else ""] = fields
    return out


def _resolve(msgdef: str, path: str, whole: str) -> None:
    types = _msg_types(msgdef)
    alias = {"builtin_interfaces/Time": {"sec": "int32", "nanosec": "uint32"}}
    fields = types[""]
    path = re.sub(r"\.@(abs|negative)$", "", path)        # Foxglove's math modifiers: not fields
    for part in re.findall(r"[a-z_0-9]+(?:\[[^\]]*\])?(?:\{[^}]*\})?", path):
        name = part.split("[")[0].split("{")[0]
        assert name in fields, (whole, name, sorted(fields))
        typ = fields[name]
        filt = re.search(r"\{(\w+)==", part)
        base = typ.rstrip("[]").split("[")[0]
        nested = types.get(base) or types.get(base.replace("/msg/", "/")) or alias.get(base)
        if filt:
            assert nested is not None and filt.group(1) in nested, (whole, part)
        fields = nested or {}


def test_live_view_with_foxgloves_client_while_the_loop_runs(node_env, tmp_path):
    log = tmp_path / "live.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "rtcore.cli.main", "sim", "--wall-clock", "--live", "0",
                             "--duration", "5", "--log", str(log), "--json"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                break
            m = re.search(r"live view on (ws://\S+)", line)
            url = m.group(1) if m else None
        assert url is not None, "no live view announced"
        started_ns = time.time_ns()
        got = _node(node_env, "live_client.mjs", url, TOPIC_CYCLE, 2.0, timeout=60)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert got["server"] == "rtcore" and got["errors"] == []
    assert {TOPIC_CYCLE, TOPIC_JOINT_STATES, TOPIC_EVENTS, TOPIC_TIMING} <= set(got["advertised"])
    # Decoded while the loop ran: cycles in order, stamped in Unix time.
    assert got["messages"] >= 20
    first, last = got["first"], got["last"]
    assert last["seq"] - first["seq"] + 1 >= got["messages"]
    assert started_ns - 10 * 10**9 < got["log_times"][0] < got["log_times"][1] < time.time_ns()
    assert last["t_s"] > first["t_s"]
    # The same messages are in the log, and the writer counted what it sent and dropped.
    data = read_log(log)
    k = np.flatnonzero(data.layout.col(data.rows, "seq") == first["seq"])[0]
    assert data.rows[k, data.layout.index["q2_meas_rad"]] == first["q2_meas_rad"]
    live = data.summary["live"]
    assert live["clients"] == 1 and live["sent"] >= got["messages"]
    # Every cycle the log holds between the first and the last the client decoded reached it,
    # unless the server counted drops (a client too slow for the loop).
    seq = data.layout.col(data.rows, "seq")
    in_window = int(np.count_nonzero((seq >= first["seq"]) & (seq <= last["seq"])))
    assert got["messages"] == in_window if live["dropped"] == 0 else got["messages"] < in_window
