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
  the max torque 0x6072 (at power-on ``PlantSpec.torque_limit_nm``) is an out-of-range
  command: fault EXCESS_TORQUE (0x8311).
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
* Object dictionary (``config/rtcore_drive.eds``): each node's SDO server is canopen's
  ``LocalNode`` (``sim_plant/drive_od.py``), in NMT PRE_OPERATIONAL and OPERATIONAL, answering
  from the live state (statusword, position, torque actual, mode, PDO parameters, ...). Writes
  take effect: the PDO mapping and communication parameters (the TPDO sent and the RPDO taken
  follow them), 0x6060 (0: no mode, in which enable operation is refused; 10: cyclic
  synchronous torque; not while enabled), 0x1017 (the heartbeat period), 0x6072 (the excess-
  torque threshold), 0x6040 / 0x6071 as by RPDO. Read-only objects and bad values get the
  CiA 301 abort codes. A reset restores the communication parameters, RESET_NODE the rest.
* Torque on the wire in per mille of 0x6076 (30 N·m at the joint, the EDS's value); 0x6072
  at power-on is the plant's torque limit (3000 per mille of 30 N·m = 90 N·m).

One module because it is one device: the NMT and CiA 402 state machines, the SYNC-stepped
plant and the object dictionary's live values share every node's state; the PDO channels and
the SDO server's plumbing are ``drive_od.py``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction
from typing import Literal

import can
from canopen import LocalNode
from rtcore.drivers.can import cia402
from rtcore.drivers.can.cia402 import DriveState, Event
from rtcore.drivers.can.protocol import (
    MODE_CYCLIC_SYNC_TORQUE,
    RPDO1_MAPPING,
    SYNC_COUNTER_MAX,
    SYNC_ECHO_INDEX,
    SYNC_ID,
    SYNC_NO_COUNTER,
    TPDO1_MAPPING,
    EmcyCode,
    ErrorRegister,
    FrameError,
    MessageKind,
    NmtCommand,
    NmtState,
    Statusword,
    TorqueScale,
    check_node_ids,
    classify,
    decode_nmt,
    decode_sync,
    encode_emcy,
    encode_heartbeat,
    rpdo1_id,
    tpdo1_id,
)
from rtcore.drivers.can.sdo import drive_od
from rtcore.sim_plant.drive_od import (
    ABORT_DEVICE_STATE,
    ABORT_VALUE_HIGH,
    ABORT_VALUE_RANGE,
    PdoChannel,
    abort,
    sdo_server,
)
from rtcore.sim_plant.plant import Plant

from rtcore.config import spec

# CiA 301 Table 21 "communication, generic" (0x8100): what a drive reports when it loses
# its NMT OPERATIONAL state while enabled (CiA 402 0x6007 abort connection option 1).
COMMUNICATION_ABORTED = 0x8100

_FAULTY = (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE)
_VOLTAGE_ON = (DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE)
_EMCY_STATES = (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL)  # CiA 301: no EMCY when STOPPED
_SDO_STATES = _EMCY_STATES  # CiA 301: no SDO when STOPPED
MODES = (0, MODE_CYCLIC_SYNC_TORQUE)  # no mode, cyclic synchronous torque (0x6502: CST only)
# CiA 402's default mapping of a drive fresh from the factory: status and control words only.
CIA402_TPDO1, CIA402_RPDO1 = (0x60410010,), (0x60400010,)


@dataclass(frozen=True)
class DriveSpec:
    """Communication parameters of the emulated drives (the same for every node)."""

    heartbeat_period_s: float = spec(0.1, gt=0.0, doc="CiA 301 0x1017 producer heartbeat time at power-on")
    mode_at_power_on: Literal[0, 10] = spec(10, doc="0x6060 at power-on: 10 cyclic synchronous torque, 0 no mode")
    pdo_at_power_on: Literal["rtcore", "cia402"] = spec(
        "rtcore", doc="PDO mapping at power-on: rtcore's frames, or CiA 402's factory default "
                      "(TPDO1 statusword, RPDO1 controlword) that a master must remap")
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
    scale: TorqueScale  # 0x6076
    max_torque_permille: int  # 0x6072 at power-on: the plant's torque limit
    rpdo: PdoChannel
    tpdo: PdoChannel
    sdo: LocalNode | None = None
    nmt: NmtState = NmtState.BOOT_UP
    state: DriveState = cia402.INITIAL_STATE
    controlword: int = 0
    mode: int = MODE_CYCLIC_SYNC_TORQUE  # 0x6060 (0x6061 displays it at once)
    max_permille: int = 0  # 0x6072 now
    heartbeat_ms: int = 100  # 0x1017 now
    target_permille: int = 0  # 0x6071
    target_torque_nm: float = 0.0  # what the plant gets at the next SYNC
    torque_actual_permille: int = 0  # 0x6077, as last reported
    sync_echo: int = 0  # 0x2001, as last received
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
                 send: Callable[[tuple[int, bytes]], None], log: Callable[[str], None] | None = None,
                 counts_per_motor_rev: int = 1000):
        nodes = check_node_ids(tuple(node_ids))
        if len(nodes) != 2:
            raise ValueError(f"need one node id per joint (2 and 3), got {nodes!r}")
        self.plant = plant
        self.spec = spec
        self.node_ids = nodes
        self.counts_per_motor_rev = counts_per_motor_rev
        limits = plant.spec.torque_limit_nm
        self.nodes = []
        for j, n in enumerate(nodes):
            scale = TorqueScale.from_mnm(drive_od(n)[0x6076].default)
            d = DriveNode(n, j, scale, scale.to_permille(float(limits[j])),
                          PdoChannel(n, 0x1400, 0x1600, rpdo1_id(n), receive=True),
                          PdoChannel(n, 0x1800, 0x1A00, tpdo1_id(n), receive=False))
            d.sdo = sdo_server(n, read=lambda i, k, d=d: self._read_object(d, i, k),
                               write=lambda i, k, v, d=d: self._write_object(d, i, k, v), send=self._emit)
            self.nodes.append(d)
        self._by_node = {d.node: d for d in self.nodes}
        self._now_s = 0.0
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
             "tx_errors", "emcy_sent", "sdo"), 0)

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
        d.target_torque_nm, d.target_permille = 0.0, 0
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
        spec = self.spec
        if reset_application:
            d.state = cia402.apply(cia402.INITIAL_STATE, Event.INITIALISED)
            d.controlword, d.target_torque_nm, d.target_permille, d.powered = 0, 0.0, 0, False
            d.mode, d.max_permille = spec.mode_at_power_on, d.max_torque_permille
            if not (d.fault_persistent or power_on):
                d.fault_code = 0
        # Communication parameters (0x1000-0x1FFF) at every reset, application ones above.
        rtcore_pdos = spec.pdo_at_power_on == "rtcore"
        d.rpdo.reset(RPDO1_MAPPING if rtcore_pdos else CIA402_RPDO1)
        d.tpdo.reset(TPDO1_MAPPING if rtcore_pdos else CIA402_TPDO1)
        d.heartbeat_ms = max(1, round(1e3 * spec.heartbeat_period_s))
        d.nmt = NmtState.BOOT_UP
        self._emit(encode_heartbeat(d.node, NmtState.BOOT_UP))  # the boot-up message
        self._set_nmt(d, NmtState.PRE_OPERATIONAL)
        d.last_counter = None
        d.next_heartbeat_s = now_s + d.heartbeat_ms / 1e3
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
        self._now_s = now_s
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
            elif kind is MessageKind.RPDO1 or cls.id_kind is MessageKind.RPDO1:
                # The length is the drive's own mapping's (classify knows rtcore's only).
                self._on_rpdo(self._by_node[cls.node], bytes(data))
            elif kind is MessageKind.SDO_REQUEST:
                d = self._by_node[cls.node]
                if d.nmt in _SDO_STATES:
                    c["sdo"] += 1
                    d.sdo.sdo.on_request(arbitration_id, bytes(data), now_s)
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
            else:  # TPDO1, EMCY, heartbeat, SDO answers of our nodes: only we may send those
                c["foreign"] += 1
        except FrameError:
            c["malformed"] += 1

    def _on_bad_length(self, cls) -> None:
        if cls.id_kind is MessageKind.SYNC:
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
        c, pdo = self.counters, d.rpdo
        if d.nmt is not NmtState.OPERATIONAL or not pdo.valid:  # CiA 301: no PDO then
            c["rpdo"] += 1
            c["ignored_rpdo"] += 1
            return
        if len(data) != pdo.dlc:
            c["bad_length"] += 1
            self._emcy(d, EmcyCode.PDO_LENGTH, ErrorRegister.COMMUNICATION)
            return
        c["rpdo"] += 1
        got = dict(zip(pdo.indices, pdo.codec.unpack(data)))
        echo = got.get(SYNC_ECHO_INDEX, 0)
        if echo and echo != d.last_counter:
            self.counters["stale_rpdo"] += 1
            return
        d.last_rpdo_sync = self.sync_index
        d.sync_echo = echo
        if 0x6060 in got and got[0x6060] != d.mode:
            if got[0x6060] not in MODES or d.state is DriveState.OPERATION_ENABLED:
                self.log(f"node {d.node}: RPDO mode of operation {got[0x6060]} ignored")
            else:
                d.mode = got[0x6060]
        if 0x6040 in got:
            self._on_controlword(d, got[0x6040])
        self._on_target_torque(d, got.get(0x6071, d.target_permille))

    def _on_controlword(self, d: DriveNode, controlword: int) -> None:
        previous = d.controlword
        d.controlword = controlword
        command = cia402.command_from_controlword(controlword, previous)
        if d.state is DriveState.FAULT and command is cia402.Command.FAULT_RESET:
            self._fault_reset(d)
            return
        new = cia402.apply(d.state, command)
        if (new is DriveState.OPERATION_ENABLED and d.state is not new
                and d.mode != MODE_CYCLIC_SYNC_TORQUE):
            # Enabled in no mode the drive would follow nothing: it stays switched on.
            self.log(f"node {d.node}: enable operation refused in mode of operation {d.mode}")
            new = DriveState.SWITCHED_ON if d.state in (DriveState.READY_TO_SWITCH_ON,
                                                         DriveState.SWITCHED_ON) else d.state
        self._set_state(d, new)

    def _on_target_torque(self, d: DriveNode, permille: int) -> None:
        d.target_permille = permille
        if d.state is not DriveState.OPERATION_ENABLED:
            d.target_torque_nm = 0.0
        elif abs(permille) > d.max_permille:
            self._fault(d, EmcyCode.EXCESS_TORQUE, ErrorRegister.CURRENT,
                        f"target torque {permille} per mille ({d.scale.to_nm(permille):.2f} N*m) beyond "
                        f"the max torque {d.max_permille} per mille (±{d.scale.to_nm(d.max_permille):g} N*m)")
        else:
            d.target_torque_nm = d.scale.to_nm(permille)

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
            # No current flows through a drive that is not enabled: it reads zero torque.
            enabled = stepped or d.state is DriveState.OPERATION_ENABLED
            torque = sample.torque_actual_nm[d.joint] if enabled else 0.0
            d.torque_actual_permille = d.scale.to_permille(torque, saturate=True)
            if d.nmt is not NmtState.OPERATIONAL or not d.tpdo.valid:
                continue
            tpdo = d.tpdo
            try:
                data = tpdo.codec.pack(*(self._read_object(d, index, 0) for index in tpdo.indices))
            except struct.error:  # a value beyond its mapped type (a position past int32)
                self.counters["tx_errors"] += 1
                continue
            self._emit((tpdo.cob_id, data))

    def statusword(self, d: DriveNode) -> int:
        """Statusword 0x6041 of node ``d``: its state plus the voltage / remote / limit bits."""
        bits = Statusword.REMOTE
        if d.state in _VOLTAGE_ON:
            bits |= Statusword.VOLTAGE_ENABLED
        if d.state is DriveState.OPERATION_ENABLED and d.mode == MODE_CYCLIC_SYNC_TORQUE:
            bits |= Statusword.DRIVE_FOLLOWS_COMMAND
            if d.limit_active:
                bits |= Statusword.INTERNAL_LIMIT_ACTIVE
        return cia402.statusword_for(d.state, bits)

    # -- the object dictionary (SDO and PDO) ------------------------------------------------
    def _read_object(self, d: DriveNode, index: int, sub: int) -> int | None:
        """The live value of object ``index:sub`` of drive ``d`` (None: the EDS's default)."""
        if 0x1400 <= index < 0x1C00:
            pdo = d.rpdo if index in (0x1400, 0x1600) else d.tpdo if index in (0x1800, 0x1A00) else None
            return pdo.read(index, sub) if pdo is not None else None
        j = d.joint
        if index == 0x6064:
            return self._encoder_sample().counts[j]
        if index == 0x6041:
            return self.statusword(d)
        if index == 0x6077:
            return d.torque_actual_permille
        if index in (0x6060, 0x6061):
            return d.mode
        if index == 0x606C:  # increments per second
            return round(self.plant.qd[j] / self.plant.encoders[j].rad_per_count)
        if index == 0x6040:
            return d.controlword
        if index == 0x6071:
            return d.target_permille
        if index == 0x6072:
            return d.max_permille
        if index == SYNC_ECHO_INDEX:
            return d.sync_echo
        if index == 0x603F:
            return d.fault_code
        if index == 0x1001:
            return int(ErrorRegister.GENERIC) if d.fault_code else 0
        if index == 0x1017:
            return d.heartbeat_ms
        if index == 0x1018 and sub == 4:
            return d.node  # serial number
        if index == 0x608F:
            return (self.counts_per_motor_rev, 1)[sub - 1] if sub else None
        if index == 0x6091:
            gear = self._gear_ratio(j)
            return (gear.numerator, gear.denominator)[sub - 1] if sub else None
        return None

    def _encoder_sample(self):
        if self._sample is None:  # read before the first SYNC: the first sample, drawn now
            self._sample = self.plant.sample()
        return self._sample

    def _gear_ratio(self, joint: int) -> Fraction:
        """Motor revolutions per joint revolution (0x6091), from the encoder's counts per joint
        revolution and its counts per motor revolution (0x608F)."""
        per_joint_rev = 2.0 * math.pi / self.plant.encoders[joint].rad_per_count
        return Fraction(per_joint_rev / self.counts_per_motor_rev).limit_denominator(100_000)

    def _write_object(self, d: DriveNode, index: int, sub: int, value: int) -> None:
        """An SDO write that canopen let through (the object exists and is writable): take
        effect, or raise the abort code a drive would answer."""
        said = ""
        if 0x1400 <= index < 0x1C00:
            pdo = d.rpdo if index in (0x1400, 0x1600) else d.tpdo
            said = pdo.write(index, sub, value)
        elif index == 0x6060:
            if value not in MODES:
                raise abort(ABORT_VALUE_RANGE)
            if value != d.mode and d.state is DriveState.OPERATION_ENABLED:
                raise abort(ABORT_DEVICE_STATE)
            d.mode, said = value, f"mode of operation {value}"
        elif index == 0x6040:
            self._on_controlword(d, value)
        elif index == 0x6071:
            self._on_target_torque(d, value)
        elif index == 0x6072:
            if value > d.max_torque_permille:
                raise abort(ABORT_VALUE_HIGH)
            d.max_permille, said = value, f"max torque {value} per mille"
        elif index == 0x1017:
            d.heartbeat_ms = value
            d.next_heartbeat_s = self._now_s + value / 1e3
            said = f"heartbeat {value} ms"
        elif index == 0x1005:
            if value != SYNC_ID:
                raise abort(ABORT_VALUE_RANGE)
        elif index == SYNC_ECHO_INDEX:
            d.sync_echo = value
        if said:
            self.log(f"node {d.node}: SDO set {said}")

    # -- timers ---------------------------------------------------------------------------
    def tick(self, now_s: float) -> None:
        """Heartbeats that are due and the SYNC watchdog, at receiver time ``now_s``."""
        if not self.started:
            return
        for d in self.nodes:
            period = d.heartbeat_ms / 1e3
            if period and now_s >= d.next_heartbeat_s:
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
        t = min((d.next_heartbeat_s for d in self.nodes if d.heartbeat_ms), default=math.inf)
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
    drive_set = DriveSet(plant, cfg.bus.node_ids, drive_spec or DriveSpec(), send=lambda f: None,
                         counts_per_motor_rev=cfg.control.encoder_counts_per_motor_rev)
    pumped = InProcessDrives(drive_set, drive_bus, 1.0 / cfg.timing.rate_hz)
    pumped.start()
    return create_backend("can", cfg=cfg, rad_per_count=rad_per_count, torque_limit_nm=torque_limit_nm,
                          bus=ctrl_bus, drives=pumped, owns_bus=True, log=log, clock=clock,
                          description=f"virtual channel {channel!r} (in-process drives)")
