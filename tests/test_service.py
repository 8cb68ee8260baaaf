"""The daemons as systemd services: the shipped units, sd_notify from ``rtcore run --sim-plant``
under a socket bound here as ``$NOTIFY_SOCKET`` (as systemd's would be), the watchdog against a
loop stalled on purpose (the ``RTCORE_TEST_STALL_AT_CYCLE`` test hook), ``sim-plant``'s
notifications, and ``--log-format json`` read line by line with a strict JSON parser.

The daemon runs as a subprocess (its own signals, its own real-time set-up). Nothing here
asserts a time: messages are checked for their order and content, the watchdog's rate limit
on the kernel's receive stamps (a lower bound on the spacing, which load can only lengthen),
and the stall by silence after the loop said it hangs, as long as systemd would wait.
"""

from __future__ import annotations

import itertools
import os
import re
import resource
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import uuid
import warnings
from pathlib import Path

import can
import pytest

from tests import strict_json

REPO = Path(__file__).resolve().parents[1]
UNITS = REPO / "config" / "systemd"
BIN = Path(sys.executable).parent
WATCHDOG_USEC = 200_000               # 0.2 s: WATCHDOG=1 at most every 0.1 s
SO_TIMESTAMPNS = 35                   # Linux, asm-generic (SCM_TIMESTAMPNS)


# --------------------------------------------------------------------------------------------
# The units


def _unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """A unit file as {section: {key: [values]}} (keys may repeat; comments dropped)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = out.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        section.setdefault(key.strip(), []).append(value.strip())
    return out


def _systemd_analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        msg = ("systemd-analyze not installed (Debian: apt-get install systemd; .ci/run installs it): "
               "the shipped units were NOT verified")
        warnings.warn(msg, stacklevel=2)
        pytest.skip(msg)
    return exe


def _verify_root(tmp_path: Path) -> Path:
    """A root for ``systemd-analyze verify --root``: this machine's unit tree, the shipped units
    as installed (/etc/systemd/system) and the commands they name at their install paths."""
    root = tmp_path / "root"
    system_units = next((p for p in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system"))
                         if p.is_dir()), None)
    if system_units is None:
        pytest.skip("no systemd unit directory on this machine to verify against")
    shutil.copytree(system_units, root / "usr/lib/systemd/system", symlinks=True)
    etc = root / "etc/systemd/system"
    etc.mkdir(parents=True)
    for unit in UNITS.glob("*.service"):
        shutil.copy(unit, etc / unit.name)
    commands = {"/opt/rtcore/.venv/bin/rtcore": BIN / "rtcore", "/opt/rtcore/.venv/bin/sim-plant": BIN / "sim-plant",
                "/opt/rtcore/tools/vcan_setup.sh": REPO / "tools" / "vcan_setup.sh"}
    for where, source in commands.items():
        dest = root / where.lstrip("/")
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, dest)
    return root


def _verify(exe: str, root: Path, units) -> list[str]:
    """systemd-analyze verify; the lines about our units (verify exits 0 on unknown keys and
    unparsable values, which it only warns about and ignores, so its words count too)."""
    r = subprocess.run([exe, "verify", "--man=no", f"--root={root}", *units], capture_output=True, text=True,
                       timeout=120, check=False)
    ours = [ln for ln in (r.stdout + r.stderr).splitlines()
            if any(u in ln for u in (*units, "/opt/rtcore", "rtcore.env"))]
    if r.returncode != 0:
        ours.append(f"exit status {r.returncode}: {r.stderr.strip()}")
    return ours


def test_systemd_analyze_verify_passes_on_the_shipped_units(tmp_path):
    exe = _systemd_analyze()
    root = _verify_root(tmp_path)
    units = sorted(p.name for p in UNITS.glob("*.service"))
    assert units == ["rtcore.service", "sim-plant.service"]
    assert _verify(exe, root, units) == []
    # The check is not vacuous: a misspelt key in the installed copy is reported.
    broken = root / "etc/systemd/system/rtcore.service"
    broken.write_text(broken.read_text().replace("WatchdogSec=", "WatchdogSecs="))
    assert any("WatchdogSecs" in ln for ln in _verify(exe, root, ["rtcore.service"]))


def test_the_units_grant_what_the_shipped_config_asks_for(cfg):
    rt = _unit(UNITS / "rtcore.service")
    plant = _unit(UNITS / "sim-plant.service")
    svc, psvc = rt["Service"], plant["Service"]
    for s in (svc, psvc):
        assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
        assert s["KillSignal"] == ["SIGINT"] and s["Restart"] == ["no"] and "WatchdogSec" in s
        assert "--config ${RTCORE_CONFIG}" in s["ExecStart"][0]
    assert svc["KillMode"] == ["mixed"]
    assert "sim-plant.service" in rt["Unit"]["After"][0] and "rtcore.service" in plant["Unit"]["Before"][0]
    real = cfg.timing.realtime
    # SCHED_FIFO at timing.realtime.priority by the control thread itself: the limit allows it,
    # and the process does not start real-time (its helpers must not be).
    assert int(svc["LimitRTPRIO"][0]) >= real.priority and svc["CPUSchedulingPolicy"] == ["other"]
    assert svc["LimitMEMLOCK"] == ["infinity"]
    allowed = {int(c) for c in svc["CPUAffinity"][0].split()}
    assert set(real.cpus) <= allowed and allowed - set(real.cpus), "the control CPU and one for the helpers"
    # The simulated drives: real-time below the control thread, off its CPU.
    assert psvc["CPUSchedulingPolicy"] == ["fifo"] and int(psvc["CPUSchedulingPriority"][0]) < real.priority
    assert not {int(c) for c in psvc["CPUAffinity"][0].split()} & set(real.cpus)


# --------------------------------------------------------------------------------------------
# sd_notify from rtcore run --sim-plant


class Manager:
    """The service manager's end: a datagram socket bound at ``path``, read with the kernel's
    receive stamps (s, CLOCK_REALTIME); messages as lists of assignments."""

    def __init__(self, path: Path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self.stamped = True
        except OSError:
            self.stamped = False
        self.messages: list[tuple[float | None, list[str]]] = []

    def receive(self, timeout: float) -> list[str] | None:
        self.sock.settimeout(timeout)
        try:
            data, anc, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(16))
        except TimeoutError:
            return None
        stamp = None
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
                sec, nsec = struct.unpack("qq", payload[:16])
                stamp = sec + nsec * 1e-9
        msg = data.decode().split("\n")
        self.messages.append((stamp, msg))
        return msg

    def until(self, predicate, proc, limit_s: float = 60.0) -> list[str]:
        """Receive until a message satisfies ``predicate``; fail if the daemon exits first."""
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            msg = self.receive(0.5)
            if msg is not None and predicate(msg):
                return msg
            if msg is None and proc.poll() is not None:
                pytest.fail(f"the daemon exited ({proc.returncode}) before the message; got {self.messages}")
        pytest.fail(f"no such message in {limit_s} s; got {self.messages}")

    def kinds(self) -> list[str]:
        """Every assignment received, in order, a STATUS= as "STATUS"."""
        return ["STATUS" if a.startswith("STATUS=") else a for _, m in self.messages for a in m]


def _daemon(tmp_path, manager: Manager | None, *args, env_extra=None) -> tuple[subprocess.Popen, Path]:
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
    if manager is not None:
        env.update(NOTIFY_SOCKET=manager.path, WATCHDOG_USEC=str(WATCHDOG_USEC))
    env.update(env_extra or {})
    err = tmp_path / "stderr.txt"
    # No core file from the SIGABRT of the stall test: the child inherits a zero core limit.
    core = resource.getrlimit(resource.RLIMIT_CORE)
    resource.setrlimit(resource.RLIMIT_CORE, (0, core[1]))
    try:
        # 100 Hz: deadlines that a machine without real-time privileges meets under load too.
        proc = subprocess.Popen([str(BIN / "rtcore"), "run", "--sim-plant", "--rate", "100", *args], env=env,
                                cwd=tmp_path, stdout=subprocess.PIPE, stderr=err.open("w"))
    finally:
        resource.setrlimit(resource.RLIMIT_CORE, core)
    return proc, err


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(30)


STATUS_LINE = re.compile(r"^STATUS=cycle \d+( \(stopping\))?: max \|e\| \([\d.]+, [\d.]+\) mrad, deadline misses "
                         r"\d+, estimator \w+, mode \w+$")


def test_rtcore_run_tells_a_service_manager_ready_status_watchdog_stopping(tmp_path):
    from rtcore.runtime.realtime import child_pids

    manager = Manager(tmp_path / "notify")
    proc, err = _daemon(tmp_path, manager, "--scenario", "nominal", "--duration", "60", "--hold-cycles", "20",
                        "--status-interval", "0.2", "--json")
    try:
        ready = manager.until(lambda m: "READY=1" in m, proc)
        # The drives were enabled before READY=1 (the daemon writes that line, then sends it).
        before_ready = err.read_text()
        assert "drives enabled after" in before_ready and "arm at the path start" in before_ready
        assert all(a.startswith("STATUS=start-up") for _, m in manager.messages[:-1] for a in m)
        assert ready[0] == "READY=1" and ready[1].startswith("STATUS=running")
        # Helpers were forked before the real-time set-up: none of them runs SCHED_FIFO.
        if os.sched_getscheduler(proc.pid) == os.SCHED_FIFO:
            helpers = child_pids(proc.pid)
            assert helpers and all(os.sched_getscheduler(p) != os.SCHED_FIFO for p in helpers)
        manager.until(lambda m: m == ["WATCHDOG=1"], proc)
        manager.until(lambda m: m[0].startswith("STATUS=cycle"), proc)
        manager.until(lambda m: m == ["WATCHDOG=1"], proc)
        assert not any("STOPPING=1" in m for _, m in manager.messages)
        proc.send_signal(signal.SIGINT)
        stopping = manager.until(lambda m: "STOPPING=1" in m, proc)
        assert stopping[1].startswith("STATUS=stopping on SIGINT")
        out, _ = proc.communicate(timeout=60)
    finally:
        _stop(proc)
    while manager.receive(0.2) is not None:
        pass
    assert proc.returncode == 0, err.read_text()[-2000:]
    kinds = manager.kinds()
    assert kinds.count("READY=1") == 1 and kinds.count("STOPPING=1") == 1
    assert kinds.index("READY=1") < kinds.index("WATCHDOG=1") < kinds.index("STOPPING=1")
    statuses = [a for _, m in manager.messages for a in m if a.startswith("STATUS=cycle")]
    assert statuses and all(STATUS_LINE.match(s) for s in statuses), statuses
    assert manager.messages[-1][1][-1].startswith("STATUS=stopped on SIGINT") and "exit 0" in manager.messages[-1][1][-1]
    # At most every half WATCHDOG_USEC (receive stamps; 10 % for the stamping itself).
    stamps = [t for t, m in manager.messages if m == ["WATCHDOG=1"]]
    if manager.stamped and None not in stamps:
        assert all(b - a >= 0.9 * WATCHDOG_USEC / 2e6 for a, b in itertools.pairwise(stamps)), stamps
    summary = strict_json.loads(out)
    assert summary["exit_status"] == 0 and summary["notify"]["watchdog_usec"] == WATCHDOG_USEC


def test_watchdog_stops_when_the_loop_stalls(tmp_path):
    manager = Manager(tmp_path / "notify")
    proc, err = _daemon(tmp_path, manager, "--scenario", "nominal", "--duration", "60",
                        env_extra={"RTCORE_TEST_STALL_AT_CYCLE": "50"})
    try:
        manager.until(lambda m: m[0].startswith("X_RTCORE_TEST_STALL="), proc)
        fed_before = [m for _, m in manager.messages if m == ["WATCHDOG=1"]]
        # 50 cycles at 100 Hz take 0.5 s of releases at least: WATCHDOG=1 came while they completed.
        assert fed_before
        # Then silence, for five times as long as systemd would wait before its watchdog fires.
        silence_until = time.monotonic() + 5 * WATCHDOG_USEC / 1e6
        while time.monotonic() < silence_until:
            msg = manager.receive(max(silence_until - time.monotonic(), 0.01))
            assert msg != ["WATCHDOG=1"], "the stalled loop still fed the watchdog"
        assert proc.poll() is None
        # What systemd's watchdog does (WatchdogSignal=SIGABRT): faulthandler shows the stack.
        proc.send_signal(signal.SIGABRT)
        proc.wait(30)
    finally:
        _stop(proc)
    assert proc.returncode == -signal.SIGABRT
    text = err.read_text()
    assert "test hook RTCORE_TEST_STALL_AT_CYCLE" in text
    assert "Fatal Python error: Aborted" in text and "in put" in text and "run_cmd.py" in text


def test_no_notify_socket_no_messages_and_the_hook_needs_sim_plant(tmp_path, capsys):
    proc, err = _daemon(tmp_path, None, "--duration", "0.3", "--hold-cycles", "5", "--status-interval", "0")
    proc.wait(120)
    assert proc.returncode == 0
    assert "service manager" not in err.read_text()
    from rtcore.cli.main import main as rtcore_main

    os.environ["RTCORE_TEST_STALL_AT_CYCLE"] = "x"
    try:
        assert rtcore_main(["run", "--sim-plant", "--rate", "100", "--duration", "0.1"]) == 2
    finally:
        del os.environ["RTCORE_TEST_STALL_AT_CYCLE"]
    assert "RTCORE_TEST_STALL_AT_CYCLE must be a cycle count" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# sim-plant's notifications (its serve loop in a thread, on a virtual bus)


def test_sim_plant_tells_ready_watchdog_stopping(tmp_path, cfg):
    from rtcore.sim_plant.drive import DriveSet, DriveSpec

    from rtcore.cli import sim_plant_cmd
    from rtcore.cli.wiring import build_plant, load_scenario, nominal_model
    from rtcore.runtime.notify import Notifier

    manager = Manager(tmp_path / "notify")
    notifier = Notifier.from_environ({"NOTIFY_SOCKET": manager.path, "WATCHDOG_USEC": str(WATCHDOG_USEC)})
    bus = can.Bus(interface="virtual", channel=f"svc-{uuid.uuid4().hex}")
    plant = build_plant(cfg, load_scenario("nominal"), nominal_model(cfg))

    def send(frame):
        bus.send(can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False))

    drives = DriveSet(plant, cfg.bus.node_ids, DriveSpec(), send=send, log=lambda text: None)
    stop: list[str] = []
    codes = []
    thread = threading.Thread(target=lambda: codes.append(sim_plant_cmd.serve(
        bus, drives, plant, stop, lambda text: None, period_s=1e-3, status_every_s=0.15, notifier=notifier)))
    thread.start()
    try:
        first = manager.until(lambda m: True, thread_proc(thread))
        assert first[0] == "READY=1" and first[1].startswith("STATUS=serving")
        manager.until(lambda m: m == ["WATCHDOG=1"], thread_proc(thread))
        manager.until(lambda m: m[0].startswith("STATUS=plant t"), thread_proc(thread))
        manager.until(lambda m: m == ["WATCHDOG=1"], thread_proc(thread))
    finally:
        stop.append("SIGTERM")
        thread.join(10)
    last = manager.until(lambda m: "STOPPING=1" in m, thread_proc(thread))
    assert last == ["STOPPING=1", "STATUS=stopping on SIGTERM"] and codes == [sim_plant_cmd.EXIT_OK]


def thread_proc(thread):
    """A thread seen as ``Popen.poll`` sees a process (for ``Manager.until``)."""
    class _P:
        returncode = "thread ended"

        def poll(self):
            return None if thread.is_alive() else self.returncode
    return _P()


# --------------------------------------------------------------------------------------------
# --log-format json


LEVELS = {"debug", "info", "notice", "warning", "error", "critical"}


def _json_lines(text: str) -> list[dict]:
    lines = text.splitlines()
    assert lines
    objs = [strict_json.loads(line) for line in lines]       # every line, or it raises
    for o in objs:
        assert set(o) == {"time", "t_s", "level", "program", "event", "msg", "fields"}, o
        assert o["level"] in LEVELS and isinstance(o["fields"], dict) and o["time"].endswith("Z")
    return objs


def test_log_format_json_is_one_strict_json_object_a_line(tmp_path):
    proc, err = _daemon(tmp_path, None, "--duration", "0.5", "--hold-cycles", "10", "--status-interval", "0.2",
                        "--log-format", "json")
    proc.wait(120)
    assert proc.returncode == 0
    objs = _json_lines(err.read_text())
    events = [o["event"] for o in objs]
    for e in ("config", "bus", "controller", "can", "running", "status", "stopping", "stopped"):
        assert e in events, (e, events)
    status = next(o for o in objs if o["event"] == "status")["fields"]
    assert {"cycle", "max_error_mrad", "deadline_misses", "detection", "bus"} <= set(status)
    assert objs[-1]["fields"]["exit_status"] == 0 and {o["program"] for o in objs} == {"rtcore run"}


def test_log_format_json_errors_are_json_too(tmp_path):
    for args, code in ((["--rate", "0"], 2), (["--scenario", "no-such-scenario"], 2)):
        r = subprocess.run([str(BIN / "rtcore"), "run", "--log-format", "json", *args], capture_output=True,
                           text=True, timeout=120, cwd=tmp_path, check=False)
        assert r.returncode == code
        (obj,) = _json_lines(r.stderr)
        assert obj["level"] == "error" and obj["event"] == "usage_error"
    # sim-plant: a bus this machine may not have (an unknown python-can interface: always fails).
    r = subprocess.run([str(BIN / "sim-plant"), "--log-format", "json", "--interface", "no-such-interface"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path, check=False)
    assert r.returncode in (2, 3)
    objs = _json_lines(r.stderr)
    assert objs[-1]["level"] == "error" and objs[-1]["program"] == "sim-plant"


# --------------------------------------------------------------------------------------------
# The helpers exist before the real-time set-up (they must inherit neither SCHED_FIFO nor the
# control CPU; the set-up then moves them off it)


def test_the_replanner_is_forked_before_the_realtime_session(monkeypatch, capsys):
    import contextlib
    import multiprocessing

    from rtcore.cli import run_cmd
    from rtcore.cli.main import main as rtcore_main

    seen = []

    @contextlib.contextmanager
    def session():
        seen.append(sorted(p.name for p in multiprocessing.active_children()))
        yield None

    monkeypatch.setattr(run_cmd, "_realtime_session", lambda cfg, log: session())
    assert rtcore_main(["run", "--sim-plant", "--rate", "100", "--duration", "0.3", "--hold-cycles", "5",
                        "--status-interval", "0"]) == run_cmd.EXIT_OK
    assert seen == [["rtcore-replan"]]
    assert not multiprocessing.active_children()          # and closed after the run
    assert "stopped after --duration" in capsys.readouterr().err
