"""The object dictionary of one emulated drive: canopen's SDO server and the PDOs it configures.

``sdo_server`` builds a ``canopen.LocalNode`` from ``config/rtcore_drive.eds`` whose reads
and writes go to the drive (``DriveSet``, sim_plant/drive.py): every read answers from the
drive's live state, every write takes effect or is refused with the CiA 301 abort code.
canopen checks what the EDS says (no such object 0x06020000, no such sub-index 0x06090011,
read-only 0x06010002, length 0x06070010); the drive checks the values.

``PdoChannel`` is one PDO (communication parameter 0x1400 / 0x1800, mapping 0x1600 / 0x1A00)
as CiA 301 §7.5.2.35-36 has a master change it: invalidate (COB-ID bit 31), clear the count
(sub-index 0), write the entries, set the count, validate. Its codec is one ``struct`` built
from the mapping, so a remapped drive sends and takes the frames its mapping says.
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from canopen import LocalNode
from canopen.objectdictionary import ODVariable, datatypes
from canopen.sdo import SdoAbortedError
from rtcore.drivers.can.sdo import PDO_INVALID, PDO_RTR_NOT_ALLOWED, drive_od

# CiA 301 Table 22: SDO abort codes the drive raises itself.
ABORT_CANNOT_MAP = 0x06040041  # object cannot be mapped to the PDO
ABORT_PDO_LENGTH = 0x06040042  # mapped objects would exceed the PDO length
ABORT_INCOMPATIBLE = 0x06040043  # general parameter incompatibility
ABORT_VALUE_RANGE = 0x06090030  # value range of parameter exceeded
ABORT_VALUE_HIGH = 0x06090031  # value of parameter written too high
ABORT_DEVICE_STATE = 0x08000022  # not possible in the present device state

_FORMAT = {datatypes.INTEGER8: "b", datatypes.UNSIGNED8: "B", datatypes.INTEGER16: "h",
           datatypes.UNSIGNED16: "H", datatypes.INTEGER32: "i", datatypes.UNSIGNED32: "I"}
MAX_ENTRIES = 8


def abort(code: int) -> SdoAbortedError:
    return SdoAbortedError(code)


class PdoChannel:
    """One PDO of one drive. ``receive``: an RPDO (mapped objects must be writable) or a TPDO
    (readable). ``indices`` and ``codec`` describe the frame while ``valid``."""

    def __init__(self, node: int, comm_index: int, map_index: int, cob_id: int, receive: bool):
        self.od = drive_od(node)
        self.comm_index, self.map_index = comm_index, map_index
        self.cob_id, self.receive = cob_id, receive
        self.reset(())

    def reset(self, entries: tuple[int, ...]) -> None:
        """Power-on / reset communication: valid, synchronous, mapped as ``entries``."""
        self.valid, self.transmission = True, 1
        self.entries = [*entries, *[0] * (MAX_ENTRIES - len(entries))]
        self.count = len(entries)
        self._rebuild()

    @property
    def name(self) -> str:
        return ("RPDO" if self.receive else "TPDO") + str(self.comm_index - (0x1400 if self.receive else 0x1800) + 1)

    def _variable(self, entry: int) -> ODVariable:
        index, sub, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
        try:
            var = self.od[index]
            var = var if isinstance(var, ODVariable) else var[sub]
        except KeyError:
            raise abort(0x06020000) from None  # object does not exist
        if not var.pdo_mappable or not (var.writable if self.receive else var.readable):
            raise abort(ABORT_CANNOT_MAP)
        if var.data_type not in _FORMAT or len(var) != bits:
            raise abort(ABORT_INCOMPATIBLE)
        return var

    def _rebuild(self) -> None:
        live = self.entries[:self.count]
        self.indices = tuple(e >> 16 for e in live)
        self.codec = struct.Struct("<" + "".join(_FORMAT[self._variable(e).data_type] for e in live))

    @property
    def dlc(self) -> int:
        return self.codec.size

    def read(self, index: int, sub: int) -> int | None:
        if index == self.comm_index:
            if sub == 1:
                return self.cob_id | (0 if self.valid else PDO_INVALID)
            return self.transmission if sub == 2 else None
        return self.count if sub == 0 else self.entries[sub - 1]

    def write(self, index: int, sub: int, value: int) -> str:
        """A write to this PDO's objects; returns what changed, for the drive's log."""
        if index == self.comm_index:
            if sub == 1:
                if value & 0x1FFFFFFF & ~PDO_RTR_NOT_ALLOWED != self.cob_id:
                    raise abort(ABORT_VALUE_RANGE)  # this drive keeps the pre-defined COB-IDs
                self.valid = not value & PDO_INVALID
                return f"{self.name} {'valid' if self.valid else 'invalid'}"
            if sub == 2:
                if value != 1:
                    raise abort(ABORT_VALUE_RANGE)  # synchronous, every SYNC, is all it does
                self.transmission = value
                return f"{self.name} transmission type {value}"
            raise abort(0x06090011)
        if self.valid:
            raise abort(ABORT_DEVICE_STATE)  # step 1 missing: invalidate the PDO first
        if sub == 0:
            if value > MAX_ENTRIES:
                raise abort(ABORT_VALUE_HIGH)
            live = self.entries[:value]
            if 0 in live:
                raise abort(ABORT_INCOMPATIBLE)
            if sum(e & 0xFF for e in live) > 64:
                raise abort(ABORT_PDO_LENGTH)
            self.count = value
            self._rebuild()
            return f"{self.name} mapping {'/'.join(f'{e:08X}' for e in live) or 'empty'}"
        if self.count:
            raise abort(ABORT_DEVICE_STATE)  # step 2 missing: clear sub-index 0 first
        if value:
            self._variable(value)
        self.entries[sub - 1] = value
        return ""


class _Link:
    """What canopen's SdoServer sends its answers through (its ``network``)."""

    def __init__(self, send: Callable[[tuple[int, bytes]], None]):
        self._send = send

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self._send((can_id, bytes(data)))


def sdo_server(node: int, *, read: Callable[[int, int], int | None],
               write: Callable[[int, int, int], None], send: Callable[[tuple[int, bytes]], None]) -> LocalNode:
    """canopen's ``LocalNode`` for drive ``node``: ``read(index, sub)`` the live value (None:
    the EDS's), ``write(index, sub, value)`` applies a write or raises ``SdoAbortedError``.
    Requests go in by ``node.sdo.on_request(can_id, data, timestamp)``; answers out by ``send``."""
    local = LocalNode(node, drive_od(node))
    # Its NMT slave would start canopen's own heartbeat task on a 0x1017 write: the drive beats.
    local._write_callbacks.remove(local.nmt.on_write)
    local.sdo.network = _Link(send)

    def on_read(index, subindex, od, **_):
        return read(index, subindex)

    def on_write(index, subindex, od, data, **_):
        write(index, subindex, od.decode_raw(data))

    local.add_read_callback(on_read)
    local.add_write_callback(on_write)
    return local
