"""CANopen's slow services for rtcore: the drives' object dictionary and the start-up SDO dialogue.

The cyclic path (SYNC, PDOs, heartbeat, EMCY) is ``protocol.py``'s struct codec; what is not
cyclic is the ``canopen`` library's: the object dictionary of the simulated drive
(``config/rtcore_drive.eds``, ``drive_od``), its SDO server (``sim_plant/drive.py``: a
``canopen.LocalNode``) and the controller's SDO client here.

``SdoTransport`` runs canopen's ``SdoClient`` over a bus the controller already owns, with no
canopen ``Network`` and no notifier thread: a request is sent through the backend (counted,
logged), then the answer is pulled from the bus in the caller's thread, every other frame
meanwhile handed to the backend as usual (heartbeats, EMCY). With in-process drives the
transport pumps them after each request, so a lockstep run stays deterministic.

``configure_drive`` is what start-up does to each drive before NMT START (``bus.drives`` in
config/rtcore.yaml, ``DriveConfig``): read the identity, set or check the mode of operation
(cyclic synchronous torque, 10) and the PDO mapping rtcore's frames are, write the heartbeat
producer time, read the rated and maximum torque and the encoder and gear factors. Whatever
does not match ends start-up with ``DriveConfigError``: one line naming the node, the
object and the value.
"""

from __future__ import annotations

import math
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoClient, SdoCommunicationError, SdoVariable
from rtcore.drivers.base import HalError
from rtcore.drivers.can.protocol import (
    MODE_CYCLIC_SYNC_TORQUE,
    PDO_TRANSMISSION_SYNC,
    RPDO1_MAPPING,
    RPDO1_MAPPING_NO_ECHO,
    TPDO1_MAPPING,
    TorqueScale,
    rpdo1_id,
    sdo_request_id,
    sdo_response_id,
    tpdo1_id,
)

from rtcore.schema import CONFIG_DIR

DRIVE_EDS = CONFIG_DIR / "rtcore_drive.eds"
CIA402_PROFILE = 402  # 0x1000 bits 0-15: the device profile number
PDO_INVALID = 0x80000000  # COB-ID bit 31: the PDO does not exist (CiA 301 §7.5.2.35)
PDO_RTR_NOT_ALLOWED = 0x40000000


@lru_cache(maxsize=32)
def drive_od(node: int) -> canopen.ObjectDictionary:
    """The simulated drive's object dictionary for ``node`` (``$NODEID`` resolved); shared,
    read-only."""
    return canopen.import_od(str(DRIVE_EDS), node)


class DriveConfigError(HalError):
    """A drive is not what the controller is configured for (start-up exit 3)."""


class _PulledResponses:
    """Stands in for ``SdoClient.responses`` (a queue fed by canopen's notifier thread): ``get``
    reads the bus until this server's answer comes, handing every frame to ``on_frame``."""

    def __init__(self, transport: SdoTransport, cob_id: int):
        self._t = transport
        self._cob_id = cob_id

    def empty(self) -> bool:
        return True

    def put(self, data: bytes) -> None:  # canopen's on_response; never subscribed here
        raise AssertionError("responses are pulled from the bus, not pushed")

    def get(self, block: bool = True, timeout: float | None = None) -> bytes:
        t = self._t
        deadline = time.monotonic() + (timeout if timeout is not None else t.timeout_s)
        while True:
            remaining = 0.0 if t.pump is not None else max(deadline - time.monotonic(), 0.0)
            msg = t.receive(remaining)
            if msg is None:
                if t.pump is not None or time.monotonic() >= deadline:
                    raise queue.Empty
                continue
            t.on_frame(msg)
            if (msg.arbitration_id == self._cob_id and not msg.is_extended_id
                    and not msg.is_remote_frame and len(msg.data) == 8):
                return bytes(msg.data)


class SdoTransport:
    """canopen's ``SdoClient`` over the controller's bus (see the module doc).

    ``send(frame) -> bool`` transmits ``(id, data)``; ``receive(timeout_s)`` returns a python-can
    message or None; ``on_frame(msg)`` takes every received frame; ``pump()`` (in-process
    drives) lets the drives answer, and then nothing is waited for.
    """

    def __init__(self, send: Callable[[tuple[int, bytes]], bool], receive, on_frame, *,
                 timeout_s: float, pump: Callable[[], None] | None = None):
        self.send, self.receive, self.on_frame, self.pump = send, receive, on_frame, pump
        self.timeout_s = timeout_s

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        """canopen's ``Network.send_message``, the one method its ``SdoClient`` calls."""
        if not self.send((can_id, bytes(data))):
            raise can.CanError(f"SDO request 0x{can_id:03X} not sent")
        if self.pump is not None:
            self.pump()

    def client(self, node: int, od: canopen.ObjectDictionary | None = None) -> SdoClient:
        c = SdoClient(sdo_request_id(node), sdo_response_id(node), od if od is not None else drive_od(node))
        c.network = self
        c.responses = _PulledResponses(self, c.tx_cobid)
        c.RESPONSE_TIMEOUT = self.timeout_s
        return c


@dataclass(frozen=True)
class DriveSetup:
    """What start-up found and set on one drive."""

    node: int
    scale: TorqueScale  # from 0x6076
    max_torque_nm: float | None  # 0x6072 (None: the drive has no such object)
    sync_echo: bool
    heartbeat_consumer_s: float
    identity: tuple[int, int, int]  # vendor, product, revision (0x1018:1..3)
    summary: str


def _name(od, index: int, sub: int) -> str:
    try:
        obj = od[index]
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            return obj.name
        return f"{obj.name}, {obj[sub].name.lower()}"
    except KeyError:
        return "not in the EDS"


def _where(od, index: int, sub: int) -> str:
    try:
        record = not isinstance(od[index], canopen.objectdictionary.ODVariable)
    except KeyError:
        record = bool(sub)
    return f"0x{index:04X}" + (f":{sub:02X}" if record else "") + f" ({_name(od, index, sub)})"


class _Dialogue:
    """One drive's SDO conversation, errors as one-line ``DriveConfigError``."""

    def __init__(self, client: SdoClient, node: int):
        self.c, self.node, self.od = client, node, client.od

    def fail(self, text: str) -> DriveConfigError:
        return DriveConfigError(f"node {self.node}: {text}")

    def _lost(self, exc: Exception, doing: str) -> DriveConfigError:
        if isinstance(exc, SdoCommunicationError) and "No SDO response" in str(exc):
            return self.fail(f"no SDO answer {doing} within {self.c.RESPONSE_TIMEOUT:g} s")
        return self.fail(f"SDO {doing} failed: {exc}")  # an unexpected answer, a send error

    def read(self, index: int, sub: int = 0, *, optional: bool = False) -> int | None:
        try:
            return self._sdo_var(index, sub).raw
        except SdoAbortedError as exc:
            if optional and exc.code in (0x06020000, 0x06090011):  # no such object / sub-index
                return None
            raise self.fail(f"reading {_where(self.od, index, sub)} aborted: {exc}") from None
        except (SdoCommunicationError, can.CanError) as exc:
            raise self._lost(exc, f"reading {_where(self.od, index, sub)}") from None

    def write(self, index: int, sub: int, value: int) -> None:
        try:
            self._sdo_var(index, sub).raw = value
        except SdoAbortedError as exc:
            raise self.fail(f"writing {_where(self.od, index, sub)} = {value:#x} aborted: {exc}") from None
        except (SdoCommunicationError, can.CanError) as exc:
            raise self._lost(exc, f"writing {_where(self.od, index, sub)}") from None

    def _sdo_var(self, index: int, sub: int):
        try:
            obj = self.c[index]
            return obj if isinstance(obj, SdoVariable) else obj[sub]
        except KeyError:
            raise self.fail(f"0x{index:04X}:{sub:02X} is not in {DRIVE_EDS.name}") from None

    def expect(self, index: int, sub: int, value: int | None, want: int, what: str = "", *,
               hex_: bool = False) -> None:
        if value != want:
            show = (lambda v: f"{v:#x}") if hex_ else str
            got = "absent" if value is None else show(value)
            raise self.fail(f"{_where(self.od, index, sub)} is {got}, expected {show(want)}"
                            + (f" ({what})" if what else ""))


def _pdo(d: _Dialogue, comm: int, mapping: int, cob_id: int, entries: tuple[int, ...], name: str,
         write: bool) -> None:
    """CiA 301 §7.5.2.36's sequence (invalidate, clear, map, count, validate), then read back."""
    if write:
        d.write(comm, 1, cob_id | PDO_INVALID)
        d.write(comm, 2, PDO_TRANSMISSION_SYNC)
        d.write(mapping, 0, 0)
        for k, entry in enumerate(entries, 1):
            d.write(mapping, k, entry)
        d.write(mapping, 0, len(entries))
        d.write(comm, 1, cob_id)
    got = d.read(comm, 1)
    if got & ~PDO_RTR_NOT_ALLOWED != cob_id:
        state = "invalid (bit 31 set)" if got & PDO_INVALID else f"COB-ID 0x{got & 0x1FFFFFFF:X}"
        raise d.fail(f"{_where(d.od, comm, 1)} of {name} is {got:#010x}: {state}, expected {cob_id:#x}")
    d.expect(comm, 2, d.read(comm, 2), PDO_TRANSMISSION_SYNC, "synchronous, every SYNC")
    d.expect(mapping, 0, d.read(mapping, 0), len(entries), f"{name}: {len(entries)} objects")
    for k, entry in enumerate(entries, 1):
        d.expect(mapping, k, d.read(mapping, k), entry,
                 f"{name}: 0x{entry >> 16:04X} ({_name(d.od, entry >> 16, (entry >> 8) & 0xFF)}), "
                 f"{entry & 0xFF} bits", hex_=True)


def configure_drive(client: SdoClient, node: int, cfg, *, counts_per_joint_rev: float,
                    torque_limit_nm: float) -> DriveSetup:
    """Configure and check drive ``node`` by SDO (``cfg``: its ``rtcore.config.DriveConfig``).

    ``counts_per_joint_rev``: the controller's encoder scale (2 pi / rad per count), held
    against 0x608F x 0x6091; ``torque_limit_nm``: its clamp, which 0x6072 must allow.
    ``DriveConfigError`` names the first mismatch.
    """
    d = _Dialogue(client, node)
    device_type = d.read(0x1000)
    if device_type & 0xFFFF != CIA402_PROFILE:
        raise d.fail(f"0x1000 (device type) is {device_type:#010x}: not a CiA 402 drive "
                     f"(profile {device_type & 0xFFFF}, expected {CIA402_PROFILE})")
    vendor, product = d.read(0x1018, 1), d.read(0x1018, 2)
    revision = d.read(0x1018, 3, optional=True) or 0
    if cfg.vendor_id is not None:
        d.expect(0x1018, 1, vendor, cfg.vendor_id, "bus.drives vendor_id", hex_=True)
    if cfg.product_code is not None:
        d.expect(0x1018, 2, product, cfg.product_code, "bus.drives product_code", hex_=True)

    if cfg.mode_of_operation == "set":
        d.write(0x6060, 0, MODE_CYCLIC_SYNC_TORQUE)
    d.expect(0x6061, 0, d.read(0x6061), MODE_CYCLIC_SYNC_TORQUE, "cyclic synchronous torque")

    write = cfg.pdo_mapping == "set"
    rpdo = RPDO1_MAPPING if cfg.sync_echo else RPDO1_MAPPING_NO_ECHO
    _pdo(d, 0x1400, 0x1600, rpdo1_id(node), rpdo, "RPDO1", write)
    _pdo(d, 0x1800, 0x1A00, tpdo1_id(node), TPDO1_MAPPING, "TPDO1", write)

    rated_mnm = d.read(0x6076)
    if not rated_mnm:
        raise d.fail("0x6076 (motor rated torque) is 0 mN m: torque cannot be scaled")
    if cfg.rated_torque_mnm is not None:
        d.expect(0x6076, 0, rated_mnm, cfg.rated_torque_mnm, "bus.drives rated_torque_mnm")
    scale = TorqueScale.from_mnm(rated_mnm)
    max_permille = d.read(0x6072, optional=True)
    max_nm = None if max_permille is None else scale.to_nm(max_permille)
    if max_nm is not None and max_nm < torque_limit_nm * (1.0 - 1e-9):
        raise d.fail(f"0x6072 (max torque) is {max_permille} per mille = {max_nm:g} N m of 0x6076 "
                     f"{rated_mnm} mN m, below the controller's torque limit {torque_limit_nm:g} N m")

    increments, motor_revs = d.read(0x608F, 1, optional=True), d.read(0x608F, 2, optional=True)
    gear_motor, gear_shaft = d.read(0x6091, 1, optional=True), d.read(0x6091, 2, optional=True)
    factors = (increments, motor_revs, gear_motor, gear_shaft)
    encoder = "encoder and gear factors not reported (0x608F / 0x6091 absent): not checked"
    if None not in factors:
        if 0 in (motor_revs, gear_shaft):
            raise d.fail(f"0x608F / 0x6091 (encoder resolution, gear ratio) have a zero divisor: {factors}")
        counts = increments / motor_revs * gear_motor / gear_shaft
        if not math.isclose(counts, counts_per_joint_rev, rel_tol=1e-6):
            raise d.fail(f"0x608F x 0x6091 (encoder increments {increments}/{motor_revs} motor rev, gear "
                         f"{gear_motor}:{gear_shaft}) give {counts:.6g} counts per joint revolution, the "
                         f"controller expects {counts_per_joint_rev:.6g} (control.encoder_counts_per_motor_rev, "
                         "the robot's gear ratio)")
        encoder = f"{counts:.6g} counts per joint revolution"

    d.write(0x1017, 0, cfg.heartbeat_producer_ms)
    d.expect(0x1017, 0, d.read(0x1017), cfg.heartbeat_producer_ms, "producer heartbeat time, ms")
    summary = (f"node {node}: vendor {vendor:#x} product {product:#x} revision {revision:#x}; mode 10 "
               f"(cyclic synchronous torque); RPDO1 {'/'.join(f'{e:08X}' for e in rpdo)}, TPDO1 "
               f"{'/'.join(f'{e:08X}' for e in TPDO1_MAPPING)} ({'set' if write else 'checked'}); rated torque "
               f"{scale.rated_torque_nm:g} N m (step {scale.nm_per_bit:g} N m"
               + (f", max {max_nm:g} N m" if max_nm is not None else "") + f"); {encoder}; heartbeat "
               f"{cfg.heartbeat_producer_ms} ms, consumer {cfg.heartbeat_consumer_ms} ms")
    return DriveSetup(node, scale, max_nm, cfg.sync_echo, cfg.heartbeat_consumer_ms / 1000.0,
                      (vendor, product, revision), summary)


def eds_torque_scale() -> TorqueScale:
    """The simulated drives' wire scale: their 0x6076 as the EDS ships it (30 N·m)."""
    return TorqueScale.from_mnm(drive_od(1)[0x6076].default)
