"""Joint-drive emulation on the CAN bus: one CiA 402 node per joint around the simulated arm.

``DriveSet`` is the drive side of ``drivers/can/protocol.py``: it owns a ``Plant`` (joints 2
and 3, coupled, so one plant for both nodes) and one ``DriveNode`` per joint, and turns
received frames into the frames a pair of CiA 402 cyclic-synchronous-torque drives would
send. It does no IO itself: frames come in through ``handle_message`` / ``handle`` with the
receiver's time, go out through the ``send`` callable, and ``tick(now_s)`` runs the timers
(heartbeats, SYNC watchdog). ``InProcessDrives`` pumps it synchronously from a python-can bus
in the caller's thread (lockstep runs); ``rtcore/cli/sim_plant_cmd.py`` runs it as a process.

Behaviour (what the controller can rely on):

* Physics is SYNC-stepped, never wall-clock stepped: on SYNC k the arm is integrated one
  control period under the last target torque received before SYNC k (zero-order hold, the
  same semantics as the in-process ``sim`` backend), then the encoders are sampled and each
  node answers with TPDO1. However late or jittery the SYNCs, the trajectory of the plant is
  a function of the commands alone.
* Brakes: the drives share one brake / safe-torque-off chain, as most arm controllers wire
  it. A period is integrated only if every node was OPERATION_ENABLED at the SYNC that began
  it and stayed so; otherwise the brakes hold the arm (state frozen, plant time frozen, torque
  actual 0). So an enabled arm starts moving one SYNC after the enable command, from rest
  exactly where it was, and a disable or a fault stops it on the spot. Scenario fault times
  are therefore plant times: time under power. A drive that is not enabled reads zero torque.
* Encoders: sampled once per integrated period; while the brakes hold the arm the last
  reading is repeated (a shaft at rest reads a constant count), so the plant's noise
  generator is drawn exactly as by the ``sim`` backend: once per control cycle from the first.
* Target torque: applied within the drive's present limits (``Plant.step`` saturates, also to
  a derated limit: actuator saturation is a plant fault, not a drive fault). A target beyond
  the drive's rated limit (``PlantSpec.torque_limit_nm``) by more than half a bit is an
  out-of-range command: fault EXCESS_TORQUE (0x8311).
* Faults (transitions 13 and 14 at once: the fault reaction is "torque off, brake"): SYNC
  lost (the counter jumps by more than ``max_missed_syncs`` + 1, or no SYNC for
  ``sync_timeout_s`` while monitoring: 0x8700), no fresh RPDO for ``rpdo_timeout_syncs``
  SYNCs while enabled (0x8250), excess torque, leaving NMT OPERATIONAL while enabled
  (0x8100), or an injected drive fault (``inject_fault``). Each sends EMCY once; a fault reset
  (controlword bit 7 rising edge) clears a fault that is no longer present and sends EMCY
  0x0000, or, for a persistent one, re-enters FAULT and repeats the EMCY.
* SYNC with its counter (1 data byte, 1..240) or without (0 bytes: CiA 301 with the counter
  overflow value 0x1019 = 0, as canopen's ``SyncProducer`` sends it). Both step the plant and
  are answered alike; without a counter a lost SYNC is seen only by the SYNC timeout, and
  the counter checks resume at the second counted SYNC after a change of form.
* RPDO1 is accepted only in NMT OPERATIONAL, and only if its SYNC-counter echo is 0 or the
  counter of the last SYNC (else it is stale: counted, ignored; after a SYNC without counter
  only echo 0 is fresh). Wrong-length RPDO or SYNC (a SYNC of 2..8 bytes): not processed,
  EMCY 0x8210 / 0x8240 (CiA 301), no fault.
* NMT: boot-up message then PRE_OPERATIONAL at power-on and after a reset; START, STOP,
  ENTER_PRE_OPERATIONAL, RESET_NODE (also resets the PDS to SWITCH_ON_DISABLED and clears
  non-persistent faults), RESET_COMMUNICATION. TPDOs only in OPERATIONAL; heartbeats every
  ``heartbeat_period_s`` in every state. SYNC monitoring starts at the first SYNC seen in
  OPERATIONAL and restarts after an NMT command or a SYNC fault.
* Frames with other ids, our drive-to-controller ids sent by someone else, wrong lengths and
  error frames are counted (``counters``) and otherwise ignored; nothing raises.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import can
from rtcore.drivers.can import cia402
from rtcore.drivers.can.cia402 import DriveState, Event
from rtcore.drivers.can.protocol import (
    SYNC_COUNTER_MAX,
    SYNC_ID,
    SYNC_NO_COUNTER,
    TORQUE_NM_PER_BIT,
    EmcyCode,
    ErrorRegister,
    FrameError,
    MessageKind,
    NmtCommand,
    NmtState,
    Statusword,
    check_node_ids,
    classify,
    decode_nmt,
    decode_rpdo,
    decode_sync,
    encode_emcy,
    encode_heartbeat,
    encode_tpdo,
)
from rtcore.sim_plant.plant import Plant

from rtcore.config import spec

# CiA 301 Table 21 "communication, generic" (0x8100): what a drive reports when it loses
# its NMT OPERATIONAL state while enabled (CiA 402 0x6007 abort connection option 1).
COMMUNICATION_ABORTED = 0x8100

_FAULTY = (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE)
_VOLTAGE_ON = (DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE)
_EMCY_STATES = (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL)  # CiA 301: no EMCY when STOPPED


@dataclass(frozen=True)
class DriveSpec:
    """Communication parameters of the emulated drives (the same for every node)."""

    heartbeat_period_s: float = spec(0.1, gt=0.0, doc="CiA 301 0x1017 producer heartbeat time")
    sync_timeout_s: float = spec(0.05, gt=0.0, doc="no SYNC for this long while monitoring: fault")
    max_missed_syncs: int = spec(2, min=0, doc="a larger jump of the SYNC counter: fault")
    rpdo_timeout_syncs: int = spec(3, min=1, doc="enabled without a fresh RPDO this many SYNCs: fault")
    step_on: Literal["sync", "elapsed"] = spec(
        "sync", doc="sync: the arm moves one control period per SYNC (lockstep runs); elapsed: by the "
                    "periods since the last SYNC, from the frames' receive times (drives on a wall clock)")


@dataclass
class DriveNode:
    """The mutable state of one emulated drive (CiA 301 NMT + CiA 402 PDS)."""

    node: int
    joint: int  # 0: joint 2, 1: joint 3 (index into the plant's pairs)
    rated_torque_nm: float
    nmt: NmtState = NmtState.BOOT_UP
    state: DriveState = cia402.INITIAL_STATE
    controlword: int = 0
    target_torque_nm: float = 0.0
    fault_code: int = 0  # the present fault's EMCY code, 0: none
    fault_persistent: bool = False
    powered: bool = False  # OPERATION_ENABLED at the last SYNC and ever since
    # SYNC counter last seen (None: not monitoring; SYNC_NO_COUNTER: the last SYNC had none)
    last_counter: int | None = None
    last_rpdo_sync: int = 0  # DriveSet.sync_index when the last RPDO was accepted
    next_heartbeat_s: float = 0.0
    limit_active: bool = False  # the last step saturated this joint's torque


class DriveSet:
    """The emulated drive nodes of joints 2 and 3 around one ``Plant``; see the module doc.

    ``send(frame)`` transmits ``(arbitration_id, data)``; ``log(text)`` reports events (state
    changes, faults, NMT). Times are seconds on the receiver's clock (any origin).
    """

    def __init__(self, plant: Plant, node_ids=(2, 3), spec: DriveSpec = DriveSpec(), *,
                 send: Callable[[tuple[int, bytes]], None], log: Callable[[str], None] | None = None):
        nodes = check_node_ids(tuple(node_ids))
        if len(nodes) != 2:
            raise ValueError(f"need one node id per joint (2 and 3), got {nodes!r}")
        self.plant = plant
        self.spec = spec
        self.node_ids = nodes
        limits = plant.spec.torque_limit_nm
        self.nodes = [DriveNode(n, j, float(limits[j])) for j, n in enumerate(nodes)]
        self._by_node = {d.node: d for d in self.nodes}
        self.send = send
        self.log = log or (lambda text: None)
        self.sync_index = 0  # SYNCs processed since power-on
        self.steps = 0  # periods integrated
        # step_on elapsed: the first SYNC's receive time, and the periods counted since it.
        self._sync_t0: float | None = None
        self._sync_periods = 0
        self.last_sync_s: float | None = None
        self.started = False
        self._sample = None  # the encoders' last reading (PlantSample)
        self.counters: dict[str, int] = dict.fromkeys(
            ("rx", "sync", "sync_no_counter", "rpdo", "nmt", "unknown", "bad_length", "foreign",
             "bus_errors", "stale_rpdo", "ignored_rpdo", "malformed", "missed_syncs", "tx",
             "tx_errors", "emcy_sent"), 0)

    # -- frames out -----------------------------------------------------------------------
    def _emit(self, frame: tuple[int, bytes]) -> None:
        try:
            self.send(frame)
        except can.CanError:  # bus off, tx queue full, interface down: the frame is lost
            self.counters["tx_errors"] += 1
        else:
            self.counters["tx"] += 1

    def _emcy(self, d: DriveNode, code: int, register: int) -> None:
        if d.nmt in _EMCY_STATES:
            self._emit(encode_emcy(d.node, code, register))
            self.counters["emcy_sent"] += 1

    def _set_state(self, d: DriveNode, new: DriveState, why: str = "") -> None:
        if new is not d.state:
            self.log(f"node {d.node}: {d.state.name} -> {new.name}{f' ({why})' if why else ''}")
            d.state = new
        if new is not DriveState.OPERATION_ENABLED:
            d.powered = False

    def _set_nmt(self, d: DriveNode, new: NmtState) -> None:
        if new is not d.nmt:
            self.log(f"node {d.node}: NMT {d.nmt.name} -> {new.name}")
            d.nmt = new

    # -- faults ---------------------------------------------------------------------------
    def _fault(self, d: DriveNode, code: int, register: int, why: str, persistent: bool = False) -> None:
        """Transitions 13 + 14: torque off, brake, EMCY once per fault entry."""
        d.fault_persistent = d.fault_persistent or persistent
        if d.state in _FAULTY:
            return
        d.fault_code = code
        d.target_torque_nm = 0.0
        reacting = cia402.apply(d.state, Event.FAULT)
        self._set_state(d, cia402.apply(reacting, Event.FAULT_REACTION_DONE),
                        f"fault 0x{code:04X}: {why}")
        self._emcy(d, code, register | ErrorRegister.GENERIC)

    def inject_fault(self, node: int, code: int = EmcyCode.GENERIC, *, persistent: bool = False,
                     why: str = "injected") -> None:
        """A drive-internal fault (over-temperature, encoder, ...). Before ``start`` the node
        powers up in FAULT (a fault kept from before power-on); ``persistent`` faults survive
        fault reset."""
        d = self._by_node[node]
        if not self.started:
            d.fault_code, d.fault_persistent = int(code), persistent
            return
        self._fault(d, int(code), ErrorRegister.MANUFACTURER, why, persistent)

    def _fault_reset(self, d: DriveNode) -> None:
        if d.fault_persistent:
            # 15 then 13 at once: the fault is still present.
            self.log(f"node {d.node}: fault reset refused, fault 0x{d.fault_code:04X} still present")
            self._emcy(d, d.fault_code, ErrorRegister.GENERIC | ErrorRegister.MANUFACTURER)
            return
        self._set_state(d, DriveState.SWITCH_ON_DISABLED, "fault reset")
        d.fault_code = 0
        self._emcy(d, EmcyCode.NO_ERROR, 0)

    # -- life cycle -----------------------------------------------------------------------
    def _boot(self, d: DriveNode, now_s: float, reset_application: bool,
              power_on: bool = False) -> None:
        if reset_application:
            d.state = cia402.apply(cia402.INITIAL_STATE, Event.INITIALISED)
            d.controlword, d.target_torque_nm, d.powered = 0, 0.0, False
            if not (d.fault_persistent or power_on):
                d.fault_code = 0
        d.nmt = NmtState.BOOT_UP
        self._emit(encode_heartbeat(d.node, NmtState.BOOT_UP))  # the boot-up message
        self._set_nmt(d, NmtState.PRE_OPERATIONAL)
        d.last_counter = None
        d.next_heartbeat_s = now_s + self.spec.heartbeat_period_s
        if reset_application and d.fault_code:
            d.state = cia402.INITIAL_STATE
            self._fault(d, d.fault_code, ErrorRegister.MANUFACTURER, "present at power-on",
                        d.fault_persistent)

    def start(self, now_s: float) -> None:
        """Power on: every node boots (boot-up message), PRE_OPERATIONAL, SWITCH_ON_DISABLED."""
        self.started = True
        self.last_sync_s = None
        for d in self.nodes:
            self._boot(d, now_s, reset_application=True, power_on=True)

    # -- frames in ------------------------------------------------------------------------
    def handle_message(self, msg: can.Message, now_s: float, periods: int | None = None) -> None:
        """One received python-can message (see ``handle``); its ``timestamp`` is its receive time."""
        self.handle(msg.arbitration_id, msg.data, now_s, is_extended_id=msg.is_extended_id,
                    is_remote_frame=msg.is_remote_frame, is_error_frame=msg.is_error_frame,
                    received_s=msg.timestamp, periods=periods)

    def sync_periods(self, received_s: float | None) -> int:
        """How many control periods the arm moves at this SYNC: one (``step_on: sync``), or the
        periods since the last SYNC by the receive times (``elapsed``): a SYNC sent late by a
        master that missed its release finds the arm moved on under the torque it held, as a
        real one would have. Counted from the first SYNC, so rounding does not accumulate;
        at most the SYNC watchdog's time (``sync_timeout_s``), past which a drive faults."""
        if self.spec.step_on == "sync" or received_s is None:
            return 1
        period = self.plant.period_s
        if self._sync_t0 is None:
            self._sync_t0 = received_s - period
        total = round((received_s - self._sync_t0) / period)
        n = min(max(total - self._sync_periods, 1), max(1, round(self.spec.sync_timeout_s / period)))
        self._sync_periods = max(total, self._sync_periods + n)
        return n

    def handle(self, arbitration_id: int, data, now_s: float, *, is_extended_id: bool = False,
               is_remote_frame: bool = False, is_error_frame: bool = False,
               received_s: float | None = None, periods: int | None = None) -> None:
        """One received frame. Never raises on bad input: it is counted instead.
        ``received_s``: its receive time (``step_on: elapsed``); ``periods``: for a SYNC, the
        periods the arm moves, when whoever pumps the drives knows them (``InProcessDrives``)."""
        c = self.counters
        c["rx"] += 1
        cls = classify(arbitration_id, len(data), self.node_ids, is_extended_id=is_extended_id,
                       is_remote_frame=is_remote_frame, is_error_frame=is_error_frame)
        kind = cls.kind
        try:
            if kind is MessageKind.SYNC:
                c["sync"] += 1
                counter = decode_sync(bytes(data))
                if counter == SYNC_NO_COUNTER:
                    c["sync_no_counter"] += 1
                self._on_sync(counter, now_s, periods if periods is not None else self.sync_periods(received_s))
            elif kind is MessageKind.RPDO1:
                c["rpdo"] += 1
                self._on_rpdo(self._by_node[cls.node], bytes(data))
            elif kind is MessageKind.NMT:
                c["nmt"] += 1
                self._on_nmt(decode_nmt(bytes(data)), now_s)
            elif kind is MessageKind.BAD_LENGTH:
                c["bad_length"] += 1
                self._on_bad_length(cls)
            elif kind is MessageKind.UNKNOWN:
                c["unknown"] += 1
            elif kind is MessageKind.BUS_ERROR:
                c["bus_errors"] += 1
            else:  # TPDO1, EMCY, heartbeat of our nodes: only we may send those
                c["foreign"] += 1
        except FrameError:
            c["malformed"] += 1

    def _on_bad_length(self, cls) -> None:
        if cls.id_kind is MessageKind.RPDO1:
            self._emcy(self._by_node[cls.node], EmcyCode.PDO_LENGTH, ErrorRegister.COMMUNICATION)
        elif cls.id_kind is MessageKind.SYNC:
            for d in self.nodes:
                if d.nmt is NmtState.OPERATIONAL:
                    self._emcy(d, EmcyCode.SYNC_LENGTH, ErrorRegister.COMMUNICATION)

    def _on_nmt(self, rec, now_s: float) -> None:
        targets = self.nodes if rec.node == 0 else [d for d in self.nodes if d.node == rec.node]
        cmd = rec.command
        for d in targets:
            d.last_counter = None
            if cmd is NmtCommand.START:
                if d.nmt is not NmtState.OPERATIONAL:
                    d.last_rpdo_sync = self.sync_index
                self._set_nmt(d, NmtState.OPERATIONAL)
                continue
            if d.state is DriveState.OPERATION_ENABLED:
                self._fault(d, COMMUNICATION_ABORTED, ErrorRegister.COMMUNICATION,
                            f"NMT {cmd.name} while enabled")
            if cmd is NmtCommand.STOP:
                self._set_nmt(d, NmtState.STOPPED)
            elif cmd is NmtCommand.ENTER_PRE_OPERATIONAL:
                self._set_nmt(d, NmtState.PRE_OPERATIONAL)
            else:
                self._boot(d, now_s, reset_application=cmd is NmtCommand.RESET_NODE)

    def _on_rpdo(self, d: DriveNode, data: bytes) -> None:
        if d.nmt is not NmtState.OPERATIONAL:
            self.counters["ignored_rpdo"] += 1
            return
        rec = decode_rpdo(data)
        if rec.sync_counter and rec.sync_counter != d.last_counter:
            self.counters["stale_rpdo"] += 1
            return
        d.last_rpdo_sync = self.sync_index
        previous = d.controlword
        d.controlword = rec.controlword
        command = cia402.command_from_controlword(rec.controlword, previous)
        if d.state is DriveState.FAULT and command is cia402.Command.FAULT_RESET:
            self._fault_reset(d)
        else:
            self._set_state(d, cia402.apply(d.state, command))
        if d.state is not DriveState.OPERATION_ENABLED:
            d.target_torque_nm = 0.0
        elif abs(rec.torque_nm) > d.rated_torque_nm + 0.5 * TORQUE_NM_PER_BIT:
            self._fault(d, EmcyCode.EXCESS_TORQUE, ErrorRegister.CURRENT,
                        f"target torque {rec.torque_nm:.2f} N*m beyond the rated ±{d.rated_torque_nm:g}")
        else:
            d.target_torque_nm = rec.torque_nm

    def _on_sync(self, counter: int, now_s: float, periods: int = 1) -> None:
        self.sync_index += 1
        self.last_sync_s = now_s
        spec = self.spec
        operational = [d for d in self.nodes if d.nmt is NmtState.OPERATIONAL]
        for d in operational:
            # A counter gap only between two counted SYNCs.
            if d.last_counter not in (None, SYNC_NO_COUNTER) and counter != SYNC_NO_COUNTER:
                missed = (counter - d.last_counter - 1) % SYNC_COUNTER_MAX
                if missed > spec.max_missed_syncs:
                    self._fault(d, EmcyCode.SYNC_CONTROLLER, ErrorRegister.COMMUNICATION,
                                f"SYNC counter {d.last_counter} -> {counter}: {missed} SYNCs lost")
                else:
                    self.counters["missed_syncs"] += missed
            d.last_counter = counter
            if (d.state is DriveState.OPERATION_ENABLED
                    and self.sync_index - d.last_rpdo_sync > spec.rpdo_timeout_syncs):
                self._fault(d, EmcyCode.RPDO_TIMEOUT, ErrorRegister.COMMUNICATION,
                            f"no RPDO for {self.sync_index - d.last_rpdo_sync} SYNCs")
        plant = self.plant
        n2, n3 = self.nodes
        stepped = n2.powered and n3.powered
        if stepped:
            lim = plant.torque_limit_at(plant.t_s)
            tau = (n2.target_torque_nm, n3.target_torque_nm)
            for _ in range(periods):            # the torque held over every period that passed
                plant.step(tau)
            self.steps += periods
            for d in self.nodes:
                d.limit_active = abs(d.target_torque_nm) > lim[d.joint]
        for d in self.nodes:
            d.powered = d.state is DriveState.OPERATION_ENABLED
        if stepped or self._sample is None:
            # A braked arm does not move: its encoders read what they read when it stopped
            # (the count noise model is of a moving shaft), so no new sample is drawn.
            self._sample = plant.sample()
        sample = self._sample
        for d in operational:
            if d.nmt is not NmtState.OPERATIONAL:
                continue
            # No current flows through a drive that is not enabled: it reads zero torque.
            enabled = stepped or d.state is DriveState.OPERATION_ENABLED
            torque = sample.torque_actual_nm[d.joint] if enabled else 0.0
            self._emit(encode_tpdo(d.node, sample.counts[d.joint], self.statusword(d), torque))

    def statusword(self, d: DriveNode) -> int:
        """Statusword 0x6041 of node ``d``: its state plus the voltage / remote / limit bits."""
        bits = Statusword.REMOTE
        if d.state in _VOLTAGE_ON:
            bits |= Statusword.VOLTAGE_ENABLED
        if d.state is DriveState.OPERATION_ENABLED:
            bits |= Statusword.DRIVE_FOLLOWS_COMMAND
            if d.limit_active:
                bits |= Statusword.INTERNAL_LIMIT_ACTIVE
        return cia402.statusword_for(d.state, bits)

    # -- timers ---------------------------------------------------------------------------
    def tick(self, now_s: float) -> None:
        """Heartbeats that are due and the SYNC watchdog, at receiver time ``now_s``."""
        if not self.started:
            return
        period = self.spec.heartbeat_period_s
        for d in self.nodes:
            if now_s >= d.next_heartbeat_s:
                self._emit(encode_heartbeat(d.node, d.nmt))
                d.next_heartbeat_s += period
                if d.next_heartbeat_s <= now_s:  # far behind (the process was stopped): re-phase
                    d.next_heartbeat_s = now_s + period
            if (d.nmt is NmtState.OPERATIONAL and d.last_counter is not None
                    and self.last_sync_s is not None
                    and now_s - self.last_sync_s > self.spec.sync_timeout_s):
                d.last_counter = None
                self._fault(d, EmcyCode.SYNC_CONTROLLER, ErrorRegister.COMMUNICATION,
                            f"no SYNC for {1e3 * (now_s - self.last_sync_s):.0f} ms")

    def next_timer_s(self) -> float:
        """When ``tick`` next has something to do (heartbeat or SYNC timeout), receiver time."""
        t = min(d.next_heartbeat_s for d in self.nodes)
        if self.last_sync_s is not None and any(
                d.nmt is NmtState.OPERATIONAL and d.last_counter is not None for d in self.nodes):
            t = min(t, self.last_sync_s + self.spec.sync_timeout_s)
        return t

    def describe(self) -> str:
        """One line: each node's NMT and PDS state (for status lines)."""
        return ", ".join(f"node {d.node} {d.nmt.name}/{d.state.name}"
                         + (f" fault 0x{d.fault_code:04X}" if d.fault_code else "") for d in self.nodes)


class InProcessDrives:
    """A ``DriveSet`` on its own python-can bus, pumped synchronously by the controller.

    No thread: the controller calls ``pump()`` right after sending SYNC and reads the TPDOs
    the drives queued meanwhile, so a lockstep run is deterministic. Receiver time is
    virtual: it advances one control period per SYNC received and by ``idle(dt)`` (what the
    controller calls instead of sleeping), so heartbeats and watchdogs follow the bus's
    schedule, not the CPU's.
    """

    def __init__(self, drives: DriveSet, bus: can.BusABC, period_s: float):
        self.drives = drives
        self.bus = bus
        self.period_s = period_s
        self.now_s = 0.0
        drives.send = self._send

    def _send(self, frame: tuple[int, bytes]) -> None:
        arbitration_id, data = frame
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    def start(self) -> None:
        self.drives.start(self.now_s)

    def pump(self, periods: int = 1) -> None:
        """Handle every frame queued for the drives, then run their timers. ``periods``: the
        control periods since the last SYNC (the controller's releases: more than one after
        it missed some), which the arm moves at this SYNC and the drives' time advances by."""
        recv, handle, drives = self.bus.recv, self.drives.handle_message, self.drives
        while (msg := recv(0.0)) is not None:
            sync = msg.arbitration_id == SYNC_ID and not msg.is_extended_id
            if sync:
                self.now_s += self.period_s * periods
            handle(msg, self.now_s, periods if sync else None)
        drives.tick(self.now_s)

    def idle(self, dt_s: float) -> None:
        """Let ``dt_s`` of bus time pass (the controller is waiting)."""
        self.pump()
        self.now_s += dt_s
        self.drives.tick(self.now_s)

    def truth(self) -> tuple[float, tuple[float, float], tuple[float, float]]:
        """(plant time s, true q rad, true q' rad/s): simulation-only knowledge."""
        p = self.drives.plant
        return p.t_s, (p.q[0], p.q[1]), (p.qd[0], p.qd[1])

    def close(self) -> None:
        self.bus.shutdown()


def in_process_can_backend(*, cfg, plant: Plant, rad_per_count, torque_limit_nm=None, log=None,
                           channel: str | None = None, drive_spec: DriveSpec | None = None, clock=None):
    """The controller's CAN backend and an emulation of its drives around ``plant``, on a
    private python-can ``virtual`` channel, pumped in lockstep (``rtcore sim --backend can``,
    benchmarks, ``rtcore run --sim-plant``): every SYNC, TPDO and RPDO encoded as on a real bus.
    ``clock``: the executive's; under a wall clock a SYNC after missed releases moves the arm by
    the periods that passed (``InProcessDrives.pump``), as the controller counts them."""
    from rtcore.drivers.base import create_backend

    channel = channel or f"rtcore-inprocess-{id(plant):x}"
    ctrl_bus = can.Bus(interface="virtual", channel=channel)
    drive_bus = can.Bus(interface="virtual", channel=channel)
    drive_set = DriveSet(plant, cfg.bus.node_ids, drive_spec or DriveSpec(), send=lambda f: None)
    pumped = InProcessDrives(drive_set, drive_bus, 1.0 / cfg.timing.rate_hz)
    pumped.start()
    return create_backend("can", cfg=cfg, rad_per_count=rad_per_count, torque_limit_nm=torque_limit_nm,
                          bus=ctrl_bus, drives=pumped, owns_bus=True, log=log, clock=clock,
                          description=f"virtual channel {channel!r} (in-process drives)")
