"""The controller side of the CAN bus: the ``can`` HAL backend (CiA 402 cyclic synchronous torque).

One cycle, as ``read()`` then ``write()``:

1. drain what arrived since the last cycle (heartbeats, EMCY, late TPDOs, strangers);
2. send SYNC k (counter 1..240);
3. collect TPDO1 of every drive, waiting at most ``tpdo_wait_fraction`` of the period (with
   in-process drives: pump them, then take what they queued; no waiting, no thread);
4. ``write`` sends RPDO1 to each drive: controlword ENABLE_OPERATION, target torque, and the
   SYNC counter k it answers.

The drives step their physics on SYNC k with the torque of cycle k-1: the zero-order hold of
the in-process ``sim`` backend, so ``rtcore sim --backend can`` runs the same loop. Under a
wall clock (``clock``) a SYNC after missed releases spans their periods: the measurement
says so (``sample_periods``), in-process drives move the arm by as many, and the position
plausibility check allows as many periods' worth.

What ``read()`` reports (``Measurement.status`` / ``detail``; anything but ENABLED makes the
loop stop safely in the same cycle):

* FAULT: an EMCY with a non-zero error code since start-up; a drive's statusword in FAULT or
  FAULT_REACTION_ACTIVE; a malformed frame sequence: a statusword that is no CiA 402 state, a
  heartbeat with an undefined NMT state, or a SYNC, RPDO or NMT frame this controller did not
  send (another master on the bus).
* LOST: a silent drive, no TPDO at all from it (not even a late one) for more than
  ``silent_tpdo_cycles`` cycles in a row (shipped 2: the third such cycle stops the run,
  naming the node: a killed process, a node gone, a cut cable); a drive whose TPDOs keep
  missing their window (late ones count) for more than ``stale_tpdo_cycles`` cycles in a row
  (until then the last values are held and counted as ``missed_tpdo``); no heartbeat for
  its consumer time (``bus.drives[i].heartbeat_consumer_ms``; start-up writes the producer
  time to the drive's 0x1017); a heartbeat saying the drive left NMT OPERATIONAL.
* DISABLED: a drive answers but is not OPERATION_ENABLED (someone disabled it).

Never a crash: unknown ids, wrong lengths, error frames, late and duplicate TPDOs are counted
in ``counters`` and ignored; send and receive errors of the interface are counted (their
consequence, missing TPDOs, is the LOST rule above). Torques reach the wire only through
``JointIO.write`` (finite, within the limits) and the strict encoder, in per mille of each
drive's rated torque (0x6076, read at start-up). SDO frames of another client are counted.

Start-up (``start``): wait for every drive's heartbeat (``startup_timeout_s``), configure each
by SDO (``drivers/can/sdo.py``: identity, mode 10, the PDO mapping of these frames, rated
torque, encoder and gear factors, heartbeat; a mismatch is a ``DriveConfigError``), NMT START
them, then run SYNC cycles at the control rate, stepping each drive through the CiA 402 state
machine (fault reset, shutdown, switch on) until all are SWITCHED_ON, and send ENABLE_OPERATION
with zero torque (``enable_timeout_s``; ``HalError`` naming the drives that did not make it).
The first ``read`` then finds them OPERATION_ENABLED, the arm at rest where start-up found it.

Shutdown (``stop``): RPDO SHUTDOWN with zero torque (drives to READY_TO_SWITCH_ON, power
stage off; the controller's last disabled command already applied the brakes), SYNCs to
read back their states (``final_states``) until none is enabled or ``disable_timeout_s``, NMT ENTER_PRE_OPERATIONAL (no PDOs, no SYNC
watchdog, so the drives do not fault when the controller goes away), close the bus.

One module because it is one master's cyclic conversation: the start-up, the cycle and the
shutdown share the frame windows, the counters and the per-drive judgements.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import can
from rtcore.drivers.base import (
    Command,
    DriveStatus,
    HalError,
    JointIO,
    Measurement,
)
from rtcore.drivers.can import cia402
from rtcore.drivers.can.bus import open_bus, resolve_bus_config
from rtcore.drivers.can.cia402 import DriveState
from rtcore.drivers.can.protocol import Command as Cw
from rtcore.drivers.can.protocol import (
    EmcyCode,
    FrameError,
    MessageKind,
    NmtCommand,
    NmtState,
    TorqueEncodingError,
    check_node_ids,
    classify,
    decode_emcy,
    decode_heartbeat,
    decode_tpdo,
    encode_nmt,
    encode_rpdo,
    encode_sync,
    next_sync_counter,
)
from rtcore.drivers.can.sdo import DriveSetup, SdoTransport, configure_drive, eds_torque_scale

_SEVERITY = {DriveStatus.ENABLED: 0, DriveStatus.DISABLED: 1, DriveStatus.LOST: 2, DriveStatus.FAULT: 3}
_EMCY_NAMES = {c.value: c.name.lower().replace("_", " ") for c in EmcyCode}
COUNTER_NAMES = (
    "rx", "tpdo", "emcy", "heartbeat", "unknown", "bad_length", "bus_errors", "foreign",
    "malformed", "late_tpdo", "duplicate_tpdo", "missed_tpdo", "tx", "tx_errors", "rx_errors", "sdo",
)


def emcy_text(node: int, code: int, register: int) -> str:
    name = _EMCY_NAMES.get(code, "")
    return f"node {node} EMCY 0x{code:04X}{f' ({name})' if name else ''}, error register 0x{register:02X}"


class CanJointIO(JointIO):
    """The two joint drives over CAN. ``bus`` is an open python-can bus; ``drives`` (optional)
    an in-process drive emulator with ``pump()``, ``idle(dt)``, ``now_s``, ``truth()`` and
    ``close()`` (``rtcore.sim_plant.drive.InProcessDrives``) for lockstep runs. ``configure``
    False: no SDO at start-up, torque in the EDS's scale (peers without an SDO server: the
    cyclic-path benchmark's echo drives)."""

    name = "can"

    def __init__(self, bus: can.BusABC, bus_cfg, *, rate_hz: float, torque_limit_nm,
                 rad_per_count, drives=None, owns_bus: bool = True, clock=None,
                 log: Callable[[str], None] | None = None, description: str = "",
                 configure: bool = True):
        super().__init__(torque_limit_nm)
        self.bus = bus
        self.cfg = bus_cfg
        self.nodes = check_node_ids(tuple(bus_cfg.node_ids))
        self._index = {n: i for i, n in enumerate(self.nodes)}
        self.period_s = 1.0 / rate_hz
        self.rad_per_count = (float(rad_per_count[0]), float(rad_per_count[1]))
        self._max_step_counts = tuple(bus_cfg.max_speed_rad_s * self.period_s / r
                                      for r in self.rad_per_count)
        # Per drive, from start-up's SDO dialogue (configure_drive): the wire's torque scale
        # (0x6076), whether RPDO1 carries the SYNC echo, the heartbeat consumer time.
        self.setups: list[DriveSetup] = []
        self.configure = configure
        self._scale = [eds_torque_scale()] * 2  # until start-up reads 0x6076
        self._nm_per_bit = (self._scale[0].nm_per_bit,) * 2
        self._echo = [d.sync_echo for d in bus_cfg.drives]
        self._heartbeat_timeout_s = [d.heartbeat_consumer_ms / 1e3 for d in bus_cfg.drives]
        self.drives = drives
        self.owns_bus = owns_bus
        self.log = log or (lambda text: None)
        self.description = description or getattr(bus, "channel_info", "CAN bus")
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        # Anything with put_frame(stamp_ns, can_id, data, *, rx, extended, error, remote)
        # (rtcore.log's recorder): every frame sent and received, as it happens.
        self.frame_sink = None
        self.running = False
        # The executive's clock (a wall clock; None in lockstep): how many periods each SYNC
        # follows the last by, when the loop missed releases (Measurement.sample_periods).
        self.clock = clock if clock is not None and not clock.is_lockstep else None
        self._period_ns = round(1e9 / rate_hz)
        self._last_sync_release_ns: int | None = None
        self._sample_periods = 1
        # Per drive: control periods since its last accepted TPDO (its position may move that
        # many periods' worth: a SYNC after missed releases spans several).
        self._periods_since = [0, 0]
        self.sync_counter = 0
        self.startup_cycles = 0
        self.final_states: dict[int, DriveState | None] = {}
        self.last_emcy: dict[int, tuple[int, int]] = {}
        self._tpdo: list = [None, None]  # this window's TPDO1 per node
        self._late: list = [None, None]  # a TPDO1 that came after its window, per node
        self._confirming = [False, False]  # enabled at start-up, not yet seen OPERATION_ENABLED
        self._last: list = [None, None]  # last TPDO1 received per node
        self._missed = [0, 0]  # cycles in a row without a fresh TPDO (late ones count)
        self._silent = [0, 0]  # cycles in a row without any TPDO (late ones do not count)
        self._heard_s: list[float | None] = [None, None]
        self._nmt: list[NmtState | None] = [None, None]
        self._latched: tuple[DriveStatus, str] | None = None
        self._seq = 0
        self._sync_ns = 0
        self._tx_error_logged = self._rx_error_logged = -float("inf")

    # -- time: virtual with in-process drives, monotonic on a real bus ------------------------
    def _now(self) -> float:
        return self.drives.now_s if self.drives is not None else time.monotonic()

    def _pause_until(self, t_s: float) -> None:
        if self.drives is not None:
            self.drives.idle(max(t_s - self.drives.now_s, 0.0))
        else:
            dt = t_s - time.monotonic()
            if dt > 0:
                time.sleep(dt)

    # -- frames out -------------------------------------------------------------------------
    def _frame_stamp_ns(self) -> int:
        """Now, in the time base of ``Measurement.stamp_ns`` (plant time in-process)."""
        if self.drives is not None:
            return round(self.drives.truth()[0] * 1e9)
        return time.monotonic_ns()

    def _send(self, frame: tuple[int, bytes]) -> bool:
        arbitration_id, data = frame
        if self.frame_sink is not None:
            self.frame_sink.put_frame(self._frame_stamp_ns(), arbitration_id, data, rx=False)
        try:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        except can.CanError as exc:
            self.counters["tx_errors"] += 1
            now = self._now()
            if now - self._tx_error_logged > 1.0:  # one line per second at most
                self._tx_error_logged = now
                self.log(f"send failed (0x{arbitration_id:03X}): {exc}"
                         f" [{self.counters['tx_errors']} send errors so far]")
            return False
        self.counters["tx"] += 1
        return True

    def _send_sync(self) -> bool:
        self.sync_counter = next_sync_counter(self.sync_counter)
        self._tpdo[0] = self._tpdo[1] = None
        self._sync_ns = time.monotonic_ns()
        periods = 1
        release = self.clock.release_ns if self.clock is not None else None
        if release is not None:
            if self._last_sync_release_ns is not None:
                periods = max(1, round((release - self._last_sync_release_ns) / self._period_ns))
            self._last_sync_release_ns = release
        self._sample_periods = periods
        self._periods_since[0] += periods
        self._periods_since[1] += periods
        ok = self._send(encode_sync(self.sync_counter))
        if self.drives is not None:
            self.drives.pump(periods)
        return ok

    # -- frames in --------------------------------------------------------------------------
    def _latch(self, status: DriveStatus, detail: str) -> None:
        if self._latched is None or _SEVERITY[status] > _SEVERITY[self._latched[0]]:
            if self._latched is None:
                self.log(detail)
            self._latched = (status, detail)

    def _on_frame(self, msg: can.Message, in_window: bool) -> None:
        c = self.counters
        c["rx"] += 1
        data = msg.data
        if self.frame_sink is not None:
            self.frame_sink.put_frame(self._frame_stamp_ns(), msg.arbitration_id, data, rx=True,
                                      extended=msg.is_extended_id, error=msg.is_error_frame,
                                      remote=msg.is_remote_frame)
        cls = classify(msg.arbitration_id, len(data), self.nodes, is_extended_id=msg.is_extended_id,
                       is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame)
        kind = cls.kind
        if kind is MessageKind.TPDO1:
            c["tpdo"] += 1
            i = self._index[cls.node]
            if not in_window:  # answers an earlier SYNC: the freshest data, but stale
                c["late_tpdo"] += 1
                self._late[i] = decode_tpdo(data)
                return
            if self._tpdo[i] is not None:
                c["duplicate_tpdo"] += 1
            self._tpdo[i] = decode_tpdo(data)
        elif kind is MessageKind.UNKNOWN:
            c["unknown"] += 1
        elif kind is MessageKind.BAD_LENGTH:
            c["bad_length"] += 1
            key = f"bad_length_{cls.id_kind.name.lower()}"
            c[key] = c.get(key, 0) + 1
        elif kind is MessageKind.HEARTBEAT:
            c["heartbeat"] += 1
            self._on_heartbeat(cls.node, bytes(data))
        elif kind is MessageKind.EMCY:
            c["emcy"] += 1
            rec = decode_emcy(data)
            self.last_emcy[cls.node] = (rec.error_code, rec.error_register)
            text = emcy_text(cls.node, rec.error_code, rec.error_register)
            if rec.error_code == EmcyCode.NO_ERROR:
                self.log(text)
            elif self.running:
                self._latch(DriveStatus.FAULT, text)
            else:
                self.log(text)
        elif kind is MessageKind.BUS_ERROR:
            c["bus_errors"] += 1
        elif kind is MessageKind.SDO_REQUEST or kind is MessageKind.SDO_RESPONSE:
            c["sdo"] += 1  # start-up's answers, or another client's (a tool reading a drive)
        else:  # SYNC, RPDO1, NMT: frames only this controller may send
            c["foreign"] += 1
            self._latch(DriveStatus.FAULT,
                        f"malformed frame sequence: {kind.name} frame 0x{msg.arbitration_id:03X} "
                        "not sent by this controller (another master on the bus?)")

    def _on_heartbeat(self, node: int, data: bytes) -> None:
        i = self._index[node]
        try:
            state = decode_heartbeat(data)
        except FrameError as exc:
            self.counters["malformed"] += 1
            self._latch(DriveStatus.FAULT, f"malformed frame sequence: node {node} {exc}")
            return
        if self._heard_s[i] is None:
            self.log(f"node {node}: heartbeat {state.name}")
        self._heard_s[i] = self._now()
        self._nmt[i] = state
        if self.running and state is not NmtState.OPERATIONAL:
            self._latch(DriveStatus.LOST, f"node {node} left NMT OPERATIONAL (heartbeat {state.name})")

    def _receive(self, timeout_s: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout_s)
        except can.CanError as exc:
            self.counters["rx_errors"] += 1
            now = self._now()
            if now - self._rx_error_logged > 1.0:  # one line per second at most
                self._rx_error_logged = now
                self.log(f"receive failed: {exc} [{self.counters['rx_errors']} receive errors so far]")
            return None

    def _drain(self, in_window: bool) -> None:
        """Handle everything already queued (no waiting)."""
        while (msg := self._receive(0.0)) is not None:
            self._on_frame(msg, in_window)

    def _collect(self, wait_s: float | None = None, whole_window: bool = False) -> None:
        """After SYNC: the drives' TPDOs, waiting until all are in (or, ``whole_window``, the
        last ones) or the window closes (``wait_s`` after the SYNC; default
        ``tpdo_wait_fraction`` of the period)."""
        if self.drives is not None:
            self._drain(True)
            return
        tpdo = self._tpdo
        if wait_s is None:
            wait_s = self.cfg.tpdo_wait_fraction * self.period_s
        deadline = self._sync_ns * 1e-9 + wait_s
        while whole_window or tpdo[0] is None or tpdo[1] is None:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                break
            msg = self._receive(remaining)
            if msg is None:
                break
            self._on_frame(msg, True)

    # -- the HAL ------------------------------------------------------------------------------
    def _read(self) -> Measurement:
        # What the drain finds came after the last window: late answers, used by _measure
        # (cleared here, not at the SYNC, which follows the drain).
        self._late[0] = self._late[1] = None
        self._drain(False)
        sync_ok = self._send_sync()
        self._collect()
        return self._measure(sync_ok)

    def _measure(self, sync_ok: bool) -> Measurement:
        status, details = DriveStatus.ENABLED, []
        if self._latched is not None:
            status, text = self._latched
            details.append(text)
        now = self._now()
        for i, node in enumerate(self.nodes):
            rec = self._tpdo[i]
            if rec is not None:
                self._silent[i] = 0
                s, text = self._judge(i, node, rec, fresh=True)
            elif self._late[i] is not None:
                self._silent[i] = 0  # late, but the drive is there
                s, text = self._judge(i, node, self._late[i], fresh=False)
            else:
                self._silent[i] += 1
                s, text = self._judge_missing(i, node, sync_ok)
            heard = self._heard_s[i]
            if (heard is not None and now - heard > self._heartbeat_timeout_s[i]
                    and (s is None or _SEVERITY[s] < _SEVERITY[DriveStatus.LOST])):
                s, text = DriveStatus.LOST, f"node {node}: no heartbeat for {now - heard:.2f} s"
            if s is not None:
                if text not in details:
                    details.append(text)
                if _SEVERITY[s] > _SEVERITY[status]:
                    status = s
        a, b = self._last
        if a is None or b is None:  # start() did not complete: nothing was ever measured
            raise HalError("can: read() without a completed start-up")
        c2, c3 = a.position_counts, b.position_counts
        self._seq += 1
        if self.drives is not None:
            t_s, q_true, qd_true = self.drives.truth()
            stamp_ns = round(t_s * 1e9)
        else:
            q_true = qd_true = None
            stamp_ns = self._sync_ns
        r2, r3 = self.rad_per_count
        s2, s3 = self._nm_per_bit
        return Measurement(
            seq=self._seq, stamp_ns=stamp_ns, counts=(c2, c3), position_rad=(c2 * r2, c3 * r3),
            torque_actual_nm=(a.torque_permille * s2, b.torque_permille * s3), status=status,
            true_position_rad=q_true, true_velocity_rad_s=qd_true, detail="; ".join(details),
            sample_periods=self._sample_periods)

    def _judge_missing(self, i: int, node: int, sync_ok: bool = True) -> tuple[DriveStatus | None, str]:
        """No fresh TPDO this cycle: tolerated ``stale_tpdo_cycles`` times in a row, and
        ``silent_tpdo_cycles`` times in a row if not even a late one came."""
        self._missed[i] += 1
        self.counters["missed_tpdo"] += 1
        missed, silent = self._missed[i], self._silent[i]
        why = "" if sync_ok else " (SYNC not sent: bus error)"
        if silent > self.cfg.silent_tpdo_cycles or (missed > self.cfg.stale_tpdo_cycles
                                                    and silent == missed):
            return DriveStatus.LOST, f"node {node}: no TPDO for {silent} cycles{why}"
        if missed > self.cfg.stale_tpdo_cycles:
            return DriveStatus.LOST, f"node {node}: no TPDO in time for {missed} cycles (late or missing){why}"
        return None, ""  # the last values stand in

    def _malformed(self, text: str) -> tuple[DriveStatus, str]:
        self.counters["malformed"] += 1
        text = f"malformed frame sequence: {text}"
        self._latch(DriveStatus.FAULT, text)
        return DriveStatus.FAULT, text

    def _judge(self, i: int, node: int, rec, fresh: bool) -> tuple[DriveStatus | None, str]:
        """A TPDO: a measurement, unless it is implausible (then a fault). One that is not
        ``fresh`` (it came after its window) is used, but counts as a missing one."""
        last = self._last[i]
        if last is not None:
            jump = abs(rec.position_counts - last.position_counts)
            periods = max(self._periods_since[i], self._missed[i] + 1)
            if jump > self._max_step_counts[i] * periods:
                return self._malformed(
                    f"node {node} position jumped {jump} counts in {periods} period(s) "
                    f"(faster than {self.cfg.max_speed_rad_s:g} rad/s)")
        state = cia402.state_from_statusword(rec.statusword)
        if state is None:
            return self._malformed(f"node {node} statusword 0x{rec.statusword:04X} is no CiA 402 state")
        self._last[i] = rec
        self._periods_since[i] = 0
        # Just after start-up, SWITCHED_ON is the answer to the last start-up SYNC, still in
        # flight when the enable command went out: stale, not disabled.
        confirming = self._confirming[i] and state is DriveState.SWITCHED_ON
        if fresh and not confirming:
            self._missed[i] = 0
            self._confirming[i] = False
            return self._state_status(node, state, rec.statusword)
        stale = self._judge_missing(i, node)
        said = (None, "") if confirming else self._state_status(node, state, rec.statusword)
        worse = said[0] is not None and (stale[0] is None or _SEVERITY[said[0]] > _SEVERITY[stale[0]])
        return said if worse else stale

    @staticmethod
    def _state_status(node: int, state: DriveState, statusword: int) -> tuple[DriveStatus | None, str]:
        if state is DriveState.OPERATION_ENABLED:
            return None, ""
        if state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return DriveStatus.FAULT, f"node {node} in {state.name} (statusword 0x{statusword:04X})"
        return DriveStatus.DISABLED, f"node {node} {state.name}"

    def _write(self, command: Command) -> None:
        if command.enable:
            cw, (t2, t3) = Cw.ENABLE_OPERATION, command.torque_nm
        else:
            # Disable operation (5): SWITCHED_ON, brake applied, torque off.
            cw, t2, t3 = Cw.DISABLE_OPERATION, 0.0, 0.0
        counter = self.sync_counter
        for i, torque in enumerate((t2, t3)):
            try:
                permille = self._scale[i].to_permille(torque)
            except TorqueEncodingError:  # unreachable past JointIO.write; never send it anyway
                self.rejected_commands += 1
                permille = 0
            self._send(self._rpdo(i, cw, permille, counter))

    def _rpdo(self, i: int, controlword: int, permille: int = 0, counter: int = 0) -> tuple[int, bytes]:
        """RPDO1 to drive ``i``, with the SYNC echo if its mapping has one."""
        return encode_rpdo(self.nodes[i], controlword, permille, counter if self._echo[i] else None)

    # -- start-up and shutdown ----------------------------------------------------------------
    def _start(self) -> None:
        self.running = False
        self._latched = None
        try:
            self.log(f"waiting for the drives' heartbeats on {self.description} "
                     f"(up to {self.cfg.startup_timeout_s:g} s)")
            self._drain(False)
            self._wait_for_heartbeats()
            if self.configure:
                self._configure()
            for node in self.nodes:
                self._send(encode_nmt(NmtCommand.START, node))
            self.log(f"NMT start nodes {', '.join(map(str, self.nodes))}")
            self._enable()
        except BaseException:
            # Leave the drives as stop() would (power stage off, PDOs off) and free the bus.
            self._stop()
            raise
        self._missed = [0, 0]
        self._silent = [0, 0]
        self._confirming = [True, True]
        self._latched = None
        self.running = True

    def _wait_for_heartbeats(self) -> None:
        timeout = self.cfg.startup_timeout_s
        deadline = self._now() + timeout
        while None in self._heard_s:
            if self._latched is not None:
                raise HalError(f"start-up aborted: {self._latched[1]}")
            now = self._now()
            if now > deadline:
                missing = [str(n) for n, t in zip(self.nodes, self._heard_s) if t is None]
                raise HalError(
                    f"no heartbeat from drive node {', '.join(missing)} within {timeout:g} s on "
                    f"{self.description}: is sim-plant (or the drives) running on the same bus?")
            if self.drives is not None:
                self.drives.idle(self.period_s)
                self._drain(False)
            else:
                msg = self._receive(min(deadline - now, 0.1))
                if msg is not None:
                    self._on_frame(msg, False)

    def _configure(self) -> None:
        """Each drive by SDO before NMT START (``configure_drive``); ``DriveConfigError``
        (a ``HalError``) names the node, object and value that do not match."""
        transport = SdoTransport(self._send, self._receive, lambda msg: self._on_frame(msg, False),
                                 timeout_s=self.cfg.sdo_timeout_s,
                                 pump=self.drives.pump if self.drives is not None else None)
        self.setups = []
        for i, node in enumerate(self.nodes):
            setup = configure_drive(transport.client(node), node, self.cfg.drives[i],
                                    counts_per_joint_rev=2.0 * math.pi / self.rad_per_count[i],
                                    torque_limit_nm=self.torque_limit_nm[i])
            self.log(setup.summary)
            self.setups.append(setup)
            self._scale[i] = setup.scale
            self._heartbeat_timeout_s[i] = setup.heartbeat_consumer_s
        self._nm_per_bit = (self._scale[0].nm_per_bit, self._scale[1].nm_per_bit)

    def _enable(self) -> None:
        timeout = self.cfg.enable_timeout_s
        t0 = self._now()
        deadline = t0 + timeout
        previous = [0, 0]
        seen: list[DriveState | None] = [None, None]
        silent = [0, 0]
        cycles = 0
        while True:
            release = self._now() + self.period_s
            self._drain(False)
            self._send_sync()
            self._collect()
            cycles += 1
            if self._latched is not None:
                raise HalError(f"start-up aborted: {self._latched[1]}")
            states: list[DriveState | None] = [None, None]
            for i, node in enumerate(self.nodes):
                rec = self._tpdo[i]
                if rec is None:
                    silent[i] += 1
                    if silent[i] % 10 == 0:  # NMT START lost or the drive rebooted: say it again
                        self._send(encode_nmt(NmtCommand.START, node))
                    continue
                silent[i] = 0
                self._last[i] = rec
                states[i] = state = cia402.state_from_statusword(rec.statusword)
                if state is not seen[i]:
                    name = state.name if state is not None else f"statusword 0x{rec.statusword:04X}"
                    self.log(f"node {node}: {name}")
                    seen[i] = state
            if all(s is DriveState.SWITCHED_ON for s in states):
                for i in range(len(self.nodes)):
                    self._send(self._rpdo(i, Cw.ENABLE_OPERATION, 0, self.sync_counter))
                self.startup_cycles = cycles
                self.log(f"drives enabled after {cycles} SYNC cycles "
                         f"({1e3 * (self._now() - t0):.0f} ms)")
                return
            if self._now() > deadline:
                where = ", ".join(
                    f"node {n} " + (s.name if s is not None else "silent") + self._emcy_note(n)
                    for n, s in zip(self.nodes, states))
                raise HalError(f"drives not enabled within {timeout:g} s: {where}")
            for i, node in enumerate(self.nodes):
                state = states[i]
                if self._tpdo[i] is None:
                    continue
                if state in (DriveState.OPERATION_ENABLED, DriveState.SWITCHED_ON):
                    cw = int(Cw.SWITCH_ON)  # from OPERATION_ENABLED this is disable operation (5)
                else:
                    cw = cia402.enabling_controlword(state, previous[i])
                previous[i] = cw
                self._send(self._rpdo(i, cw, 0, self.sync_counter))
            self._pause_until(release)

    def _emcy_note(self, node: int) -> str:
        if node not in self.last_emcy:
            return ""
        code = self.last_emcy[node][0]
        return f" (last EMCY 0x{code:04X}{f' {_EMCY_NAMES[code]}' if code in _EMCY_NAMES else ''})"

    def _stop(self) -> None:
        self.running = False
        try:
            for i in range(len(self.nodes)):
                self._send(self._rpdo(i, Cw.SHUTDOWN))
            self._drain(False)
            # No deadline to keep any more: wait for the answers to each SYNC, not a late one.
            # A drive applies the SHUTDOWN at a SYNC and may answer that SYNC with its state
            # from before it, or answer several SYNCs late (a slow host, a TCG guest): read
            # back SYNC after SYNC until none is enabled, for disable_timeout_s at most.
            give_up = self._now() + self.cfg.disable_timeout_s
            while True:
                self._send_sync()
                self._collect(wait_s=max(self.period_s, 0.25), whole_window=True)
                self.final_states = {
                    node: (cia402.state_from_statusword(rec.statusword) if rec is not None else None)
                    for node, rec in zip(self.nodes, self._tpdo)}
                if (all(st is not cia402.DriveState.OPERATION_ENABLED for st in self.final_states.values())
                        or self._now() >= give_up):
                    break
            for node in self.nodes:
                self._send(encode_nmt(NmtCommand.ENTER_PRE_OPERATIONAL, node))
            if self.drives is not None:
                self.drives.pump()
        finally:
            if self.owns_bus:
                self.bus.shutdown()
                if self.drives is not None:
                    self.drives.close()

    @property
    def position_rad(self) -> tuple[float, float]:
        """The joint angles of the last TPDOs received (start-up included), rad."""
        a, b = self._last
        if a is None or b is None:
            raise HalError("can: no position received yet")
        r2, r3 = self.rad_per_count
        return a.position_counts * r2, b.position_counts * r3

    def describe_final_states(self) -> str:
        return ", ".join(f"node {n} {s.name if s is not None else 'silent'}"
                         for n, s in self.final_states.items())


def create_can_backend(*, cfg, rad_per_count, torque_limit_nm=None, bus=None, drives=None, owns_bus=None,
                       log=None, description: str = "", clock=None, **_ignored) -> CanJointIO:
    """The ``can`` backend for ``create_backend``.

    With ``bus``: that open python-can bus (``drives``: an in-process emulation pumped in
    lockstep, ``rtcore.sim_plant.drive.in_process_can_backend``). Without: the bus of
    ``cfg.bus`` opened by python-can's conventions (``rtcore.drivers.can.bus.open_bus``), for
    real drives or ``sim-plant``; ``BusUnavailableError`` if it cannot be opened. ``clock``: the
    executive's (a wall clock), by whose releases a SYNC after missed ones spans its periods.
    """
    b = cfg.bus
    limits = torque_limit_nm if torque_limit_nm is not None else cfg.control.torque_limit_nm
    common = {"rate_hz": cfg.timing.rate_hz, "torque_limit_nm": limits,
              "rad_per_count": rad_per_count, "log": log, "clock": clock}
    if bus is not None:
        return CanJointIO(bus, b, drives=drives, owns_bus=bool(owns_bus), description=description, **common)
    resolved = resolve_bus_config(b.interface, b.channel, b.bitrate)
    opened = open_bus(b.interface, b.channel, b.bitrate)
    where = f"{resolved.get('interface')} channel {resolved.get('channel')!r}"
    if resolved.get("bitrate"):
        where += f" at {resolved['bitrate']} bit/s"
    return CanJointIO(opened, b, owns_bus=True, description=where, **common)
