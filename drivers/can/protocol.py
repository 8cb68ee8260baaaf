"""rtcore's CAN frame layout and codec: CiA 301 services + CiA 402 cyclic synchronous torque.

Pure functions, no IO: every encoder returns ``(arbitration_id, data)`` and every decoder takes
the data bytes, so a frame can be built, logged and checked without a bus. ``drivers/can/bus.py``
turns them into python-can messages. ``config/rtcore.dbc`` describes exactly these frames
(for the default node ids 2 and 3; ``python -m rtcore.tools.can_dbc`` writes it for any) and
``tests/test_can_protocol.py`` holds the two together. The slow services (SDO, the object
dictionary ``config/rtcore_drive.eds``) are canopen's: ``drivers/can/sdo.py``.

All multi-byte fields are little-endian (CANopen, CiA 301 §7.1.2: "Intel" byte order).
Standard 11-bit identifiers only; the COB-IDs are the CiA 301 pre-defined connection set.

====================  =========  ===  =====================================================
message               COB-ID     DLC  payload (byte offsets)
====================  =========  ===  =====================================================
NMT node control      0x000        2  0: command specifier (NmtCommand), 1: node id (0 = all)
SYNC                  0x080        1  0: sync counter 1..240 (CiA 301 object 0x1019 = 240)
                                   0  no counter (0x1019 = 0): accepted, never sent by rtcore
EMCY                  0x080+n      8  0-1: error code u16 (0x603F / 0x1003), 2: error register
                                      u8 (0x1001), 3-7: manufacturer-specific (opaque)
TPDO1  drive -> ctrl  0x180+n      8  0-3: position actual value i32 counts (0x6064),
                                      4-5: statusword u16 (0x6041),
                                      6-7: torque actual value i16, per mille of 0x6076 (0x6077)
RPDO1  ctrl -> drive  0x200+n      5  0-1: controlword u16 (0x6040),
                                      2-3: target torque i16, per mille of 0x6076 (0x6071),
                                      4: sync counter echo u8 (0x2001; 0 = not tied to a SYNC)
                                   4  the same without the echo (a drive without 0x2001)
SDO    ctrl -> drive  0x600+n      8  CiA 301 SDO request (canopen's client; start-up only)
SDO    drive -> ctrl  0x580+n      8  CiA 301 SDO response (canopen's LocalNode in sim-plant)
Heartbeat             0x700+n      1  0: NMT state (NmtState; CiA 301 §7.2.8.3.2.2)
====================  =========  ===  =====================================================

Choices and why:

* Torque in CiA 402 units: per mille of the rated torque (0x6076), int16. The codec carries
  the wire integer (``torque_permille``); ``TorqueScale`` converts at the edge (the backend
  and the drive, each with the rated torque the drive reports), so a real drive's target
  torque means what its profile says. The simulated drives' 0x6076 is 30 N·m at the joint
  (one step 0.03 N·m; ``config/rtcore.dbc`` decodes the signals to N·m with that factor).
* SYNC carries the CiA 301 sync counter (overflow value 240, counter 1..240), not a 0-byte
  SYNC: a drive sees a lost SYNC at the next one (the issue asks drives to fault on lost
  SYNC), a capture shows gaps, and RPDO1 echoes the counter so a drive can tell a command
  meant for this cycle from a stale one. TPDO1 is full (8 bytes), so its freshness is by the
  window it arrives in (after SYNC k, before SYNC k+1), as on a real synchronous TPDO.
  A SYNC without data is a SYNC too: CiA 301 sends it so when the counter overflow value
  (0x1019) is 0, as canopen's ``SyncProducer`` does. ``classify`` takes both lengths as SYNC,
  ``decode_sync`` returns ``SYNC_NO_COUNTER`` (0) for it and ``encode_sync(None)`` builds it;
  any other length is BAD_LENGTH (the drives answer it with EMCY 0x8240).
* Torque that cannot be represented is never wrapped: NaN/inf always raise
  ``TorqueEncodingError``; finite values beyond the int16 range raise unless ``saturate=True``.
  (Limiting to the arm's ±90 N·m is the controller's torque clamp, not the codec's job.)
* Records are ``NamedTuple`` (immutable, and cheaper to build than a frozen dataclass in the
  per-cycle path). Decoders raise ``FrameError`` (a ValueError) on a bad length or a value the
  standard does not define; ``classify`` never raises, so unknown ids and wrong lengths can be
  counted and ignored before any decoding.

One module because it is one frame layout: the identifiers, the enumerations the frames carry,
the codec and the classifier are each other's definitions (the DBC generator and the tests
read them as one).
"""

from __future__ import annotations

import math
import operator
import struct
from enum import IntEnum, IntFlag
from functools import lru_cache
from typing import NamedTuple

# --------------------------------------------------------------------------------------------
# Identifiers (CiA 301 pre-defined connection set)

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
SDO_RESPONSE_BASE = 0x580  # server -> client (the drive answers)
SDO_REQUEST_BASE = 0x600  # client -> server
HEARTBEAT_BASE = 0x700

DEFAULT_NODE_IDS: tuple[int, ...] = (2, 3)  # node id = joint number (PUMA joints 2 and 3)

SYNC_COUNTER_MAX = 240  # CiA 301 0x1019 "synchronous counter overflow value", 2..240
SYNC_NO_COUNTER = 0  # decode_sync of a SYNC without data (0x1019 = 0: no counter)

_INT16_MIN, _INT16_MAX = -0x8000, 0x7FFF
PERMILLE_MIN, PERMILLE_MAX = _INT16_MIN, _INT16_MAX  # 0x6071 / 0x6077 are INTEGER16


# The frames above as CiA 301 PDO mappings (0x1600 / 0x1A00 entries: index << 16 | sub-index
# << 8 | bits), and the CiA 402 mode they carry: what start-up writes or checks on every drive.
SYNC_ECHO_INDEX = 0x2001  # manufacturer-specific: the SYNC counter an RPDO answers (u8)
RPDO1_MAPPING = (0x60400010, 0x60710010, 0x20010008)
RPDO1_MAPPING_NO_ECHO = (0x60400010, 0x60710010)
TPDO1_MAPPING = (0x60640020, 0x60410010, 0x60770010)
PDO_TRANSMISSION_SYNC = 1  # 0x1400 / 0x1800 sub-index 2: synchronous, every SYNC
MODE_CYCLIC_SYNC_TORQUE = 10  # 0x6060 / 0x6061


class FrameError(ValueError):
    """A frame whose length or content the protocol does not define (malformed frame)."""


class TorqueEncodingError(ValueError):
    """A torque that cannot be put on the wire: NaN, infinite, or out of the int16 range."""


def _check_node(node: int) -> int:
    # CiA 301: node ids 1..127; 0 is only the NMT broadcast address.
    if not 1 <= node <= 127:
        raise ValueError(f"CANopen node id must be 1..127, got {node!r}")
    return node


def tpdo1_id(node: int) -> int:
    """COB-ID of TPDO1 (drive -> controller) of ``node``."""
    return TPDO1_BASE + _check_node(node)


def rpdo1_id(node: int) -> int:
    """COB-ID of RPDO1 (controller -> drive) of ``node``."""
    return RPDO1_BASE + _check_node(node)


def emcy_id(node: int) -> int:
    """COB-ID of the EMCY object (0x1014 default) of ``node``."""
    return EMCY_BASE + _check_node(node)


def sdo_request_id(node: int) -> int:
    """COB-ID of the SDO requests to ``node`` (client -> server, CiA 301 default)."""
    return SDO_REQUEST_BASE + _check_node(node)


def sdo_response_id(node: int) -> int:
    """COB-ID of the SDO responses of ``node`` (server -> client)."""
    return SDO_RESPONSE_BASE + _check_node(node)


def heartbeat_id(node: int) -> int:
    """COB-ID of the NMT error-control (heartbeat) object of ``node``."""
    return HEARTBEAT_BASE + _check_node(node)


# --------------------------------------------------------------------------------------------
# CiA 301 enumerations


class NmtCommand(IntEnum):
    """NMT node-control command specifier (CiA 301 §7.2.8.3.1)."""

    START = 0x01  # start remote node -> OPERATIONAL
    STOP = 0x02  # stop remote node -> STOPPED
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """NMT state in the heartbeat byte (CiA 301 §7.2.8.3.2.2; toggle bit 7 unused)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


class ErrorRegister(IntFlag):
    """Error register, object 0x1001 (CiA 301 §7.5.2.2), sent in every EMCY."""

    GENERIC = 0x01
    CURRENT = 0x02
    VOLTAGE = 0x04
    TEMPERATURE = 0x08
    COMMUNICATION = 0x10
    DEVICE_PROFILE = 0x20
    MANUFACTURER = 0x80


class EmcyCode(IntEnum):
    """The EMCY error codes the rtcore drives use (CiA 301 Table 21, CiA 402 / IEC 61800-7-201).

    Any other uint16 may arrive on the bus; ``EmcyRecord.error_code`` stays a plain int.
    """

    NO_ERROR = 0x0000  # "error reset or no error": sent when a fault is cleared
    GENERIC = 0x1000
    HEARTBEAT = 0x8130  # "life guard error or heartbeat error"
    PDO_LENGTH = 0x8210  # "PDO not processed due to length error"
    SYNC_LENGTH = 0x8240  # "unexpected SYNC data length"
    RPDO_TIMEOUT = 0x8250
    EXCESS_TORQUE = 0x8311  # CiA 402: out-of-range target torque
    SYNC_CONTROLLER = 0x8700  # CiA 402 "sync controller": SYNC lost


# --------------------------------------------------------------------------------------------
# CiA 402 controlword (0x6040) and statusword (0x6041)


class Controlword(IntFlag):
    """Controlword bits, object 0x6040 (CiA 402-2 §8.4.1 / IEC 61800-7-201 Table 38).

    Note that QUICK_STOP is active low: the bit must be 1 for the drive to run.
    """

    SWITCH_ON = 0x0001
    ENABLE_VOLTAGE = 0x0002
    QUICK_STOP = 0x0004
    ENABLE_OPERATION = 0x0008
    FAULT_RESET = 0x0080  # acts on the 0 -> 1 edge only
    HALT = 0x0100


class Command(IntEnum):
    """The device-control commands (CiA 402 Table 40) as the canonical controlword to send.

    ``SWITCH_ON`` and ``DISABLE_OPERATION`` are the same bit pattern (0b0111); the drive
    state decides which transition it is (3 or 5). ``FAULT_RESET`` acts on the rising edge of
    bit 7, so the word before it must have bit 7 clear.
    """

    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    SHUTDOWN = 0x06
    SWITCH_ON = 0x07
    DISABLE_OPERATION = 0x07  # alias of SWITCH_ON
    ENABLE_OPERATION = 0x0F  # also "switch on + enable operation" from READY_TO_SWITCH_ON
    FAULT_RESET = 0x80


def command_from_controlword(controlword: int, previous_controlword: int = 0) -> Command | None:
    """Decode a controlword into a CiA 402 command (Table 40), or None if it is none.

    Bit 7 (fault reset) counts only on its rising edge from ``previous_controlword``; while it
    stays set without an edge the word is not a defined command (the table has bit 7 = 0 for
    every other command) and None is returned so the drive holds its state. Bits 4-6 and 8-15
    (operation-mode specific, halt, manufacturer) do not select a command.
    """
    if controlword & 0x80:
        return Command.FAULT_RESET if not previous_controlword & 0x80 else None
    if not controlword & 0x02:  # 0 x x 0 x
        return Command.DISABLE_VOLTAGE
    if not controlword & 0x04:  # 0 x 0 1 x
        return Command.QUICK_STOP
    if not controlword & 0x01:  # 0 x 1 1 0
        return Command.SHUTDOWN
    if not controlword & 0x08:  # 0 0 1 1 1
        return Command.SWITCH_ON
    return Command.ENABLE_OPERATION  # 0 1 1 1 1


class Statusword(IntFlag):
    """Statusword bits, object 0x6041 (CiA 402-2 §8.4.2 / IEC 61800-7-201 Table 30)."""

    READY_TO_SWITCH_ON = 0x0001
    SWITCHED_ON = 0x0002
    OPERATION_ENABLED = 0x0004
    FAULT = 0x0008
    VOLTAGE_ENABLED = 0x0010
    QUICK_STOP = 0x0020  # active low: 0 = quick stop in progress
    SWITCH_ON_DISABLED = 0x0040
    WARNING = 0x0080
    REMOTE = 0x0200
    TARGET_REACHED = 0x0400
    INTERNAL_LIMIT_ACTIVE = 0x0800
    # Cyclic synchronous modes: bit 12 = 1 "drive follows the command value", 0 = target
    # ignored (CiA 402-2, cyclic synchronous torque mode statusword).
    DRIVE_FOLLOWS_COMMAND = 0x1000


# --------------------------------------------------------------------------------------------
# Records


class NmtRecord(NamedTuple):
    command: NmtCommand
    node: int  # 0 = all nodes


class TpdoRecord(NamedTuple):
    """TPDO1 content: position actual value, statusword, torque actual value (per mille)."""

    position_counts: int
    statusword: int
    torque_permille: int


class RpdoRecord(NamedTuple):
    """RPDO1 content: controlword, target torque (per mille) and the SYNC counter it answers
    (0 = none, also for the 4-byte RPDO without the echo)."""

    controlword: int
    torque_permille: int
    sync_counter: int


class EmcyRecord(NamedTuple):
    error_code: int
    error_register: int
    manufacturer: bytes  # 5 bytes, opaque


# --------------------------------------------------------------------------------------------
# Codec. Precompiled structs: the hot path is one pack/unpack per frame.

_NMT = struct.Struct("<BB")
_SYNC = struct.Struct("<B")
_TPDO1 = struct.Struct("<iHh")
_RPDO1 = struct.Struct("<HhB")
_RPDO1_NO_ECHO = struct.Struct("<Hh")
_EMCY = struct.Struct("<HB5s")
_HEARTBEAT = struct.Struct("<B")

NMT_DLC = _NMT.size  # 2
SYNC_DLC = _SYNC.size  # 1, the SYNC rtcore sends; 0 (no counter) is accepted too
TPDO1_DLC = _TPDO1.size  # 8
RPDO1_DLC = _RPDO1.size  # 5
RPDO1_NO_ECHO_DLC = _RPDO1_NO_ECHO.size  # 4
SDO_DLC = 8
EMCY_DLC = _EMCY.size  # 8
HEARTBEAT_DLC = _HEARTBEAT.size  # 1

_NMT_COMMANDS = {c.value: c for c in NmtCommand}
_NMT_STATES = {s.value: s for s in NmtState}


class TorqueScale:
    """N·m <-> the wire's per mille of the rated torque (CiA 402 0x6071 / 0x6077 / 0x6072).

    ``rated_torque_nm`` is the drive's 0x6076 (mN·m on the bus) / 1000; one wire step is a
    thousandth of it. ``to_permille`` rounds half-to-even (as cantools does; ``nm_per_bit`` is
    the DBC's factor) and never wraps: NaN and ±inf always raise ``TorqueEncodingError``, a
    finite value beyond int16 too, unless ``saturate`` (then the int16 end).
    """

    __slots__ = ("nm_per_bit", "rated_torque_nm")

    def __init__(self, rated_torque_nm: float):
        if not (math.isfinite(rated_torque_nm) and rated_torque_nm > 0.0):
            raise ValueError(f"rated torque must be a positive number of N·m, got {rated_torque_nm!r}")
        self.rated_torque_nm = float(rated_torque_nm)
        self.nm_per_bit = self.rated_torque_nm / 1000.0

    @classmethod
    def from_mnm(cls, rated_torque_mnm: int) -> TorqueScale:
        """From 0x6076 as the bus carries it (UNSIGNED32, mN·m)."""
        return cls(rated_torque_mnm / 1000.0)

    def to_permille(self, torque_nm: float, *, saturate: bool = False) -> int:
        if not math.isfinite(torque_nm):  # NaN or inf: never on the wire
            raise TorqueEncodingError(f"torque is not finite: {torque_nm!r}")
        scaled = torque_nm / self.nm_per_bit
        # Range-check before rounding: a huge finite float must not overflow or wrap anywhere;
        # float() so a numpy scalar rounds to a Python int that struct accepts.
        raw = round(float(scaled)) if -1e6 < scaled < 1e6 else (1 << 20 if scaled > 0 else -(1 << 20))
        if raw > _INT16_MAX or raw < _INT16_MIN:
            if not saturate:
                raise TorqueEncodingError(
                    f"torque {torque_nm!r} N·m outside the int16 per mille of {self.rated_torque_nm:g} N·m "
                    f"(±{_INT16_MAX * self.nm_per_bit:.2f} N·m)")
            raw = _INT16_MAX if raw > 0 else _INT16_MIN
        return raw

    def to_nm(self, permille: int) -> float:
        """Per mille -> N·m (raw * nm_per_bit, the product cantools computes)."""
        return permille * self.nm_per_bit

    def __repr__(self) -> str:
        return f"TorqueScale({self.rated_torque_nm!r})"


def _check_permille(value: int, what: str) -> int:
    try:
        raw = operator.index(value)  # an integer (numpy's too), never a float
    except TypeError:
        raise TorqueEncodingError(f"{what} {value!r}: per mille must be an integer") from None
    if not _INT16_MIN <= raw <= _INT16_MAX:
        raise TorqueEncodingError(f"{what} {value!r} per mille outside int16")
    return raw


def _unpack(s: struct.Struct, data: bytes, what: str) -> tuple:
    try:
        return s.unpack(data)
    except struct.error:
        raise FrameError(f"{what}: {len(data)} data bytes, expected {s.size}") from None


def encode_nmt(command: NmtCommand | int, node: int = 0) -> tuple[int, bytes]:
    """NMT node control (COB-ID 0x000); ``node`` 0 addresses all nodes."""
    if command not in _NMT_COMMANDS:
        raise ValueError(f"not an NMT command specifier: {command!r}")
    if not 0 <= node <= 127:
        raise ValueError(f"NMT node id must be 0..127, got {node!r}")
    return NMT_ID, _NMT.pack(command, node)


def decode_nmt(data: bytes) -> NmtRecord:
    command, node = _unpack(_NMT, data, "NMT")
    cmd = _NMT_COMMANDS.get(command)
    if cmd is None or node > 127:
        raise FrameError(f"NMT: undefined command 0x{command:02X} / node {node}")
    return NmtRecord(cmd, node)


def next_sync_counter(counter: int) -> int:
    """The counter of the next SYNC: 1, 2, ..., 240, 1, ... (CiA 301 §7.2.5)."""
    return 1 if counter >= SYNC_COUNTER_MAX else counter + 1


def encode_sync(counter: int | None) -> tuple[int, bytes]:
    """SYNC (COB-ID 0x080) with its sync counter, 1..240; ``None``: the SYNC without data
    (CiA 301 with 0x1019 = 0, as canopen's ``SyncProducer`` sends it)."""
    if counter is None:
        return SYNC_ID, b""
    if not 1 <= counter <= SYNC_COUNTER_MAX:
        raise ValueError(f"sync counter must be 1..{SYNC_COUNTER_MAX}, got {counter!r}")
    return SYNC_ID, _SYNC.pack(counter)


def decode_sync(data: bytes) -> int:
    """The sync counter of a SYNC frame: 1..240, or ``SYNC_NO_COUNTER`` (0) for a SYNC without
    data. FrameError for a counter byte of 0 or >240, or another length."""
    if not data:
        return SYNC_NO_COUNTER
    (counter,) = _unpack(_SYNC, data, "SYNC")
    if not 1 <= counter <= SYNC_COUNTER_MAX:
        raise FrameError(f"SYNC: counter {counter} outside 1..{SYNC_COUNTER_MAX}")
    return counter


def encode_tpdo(node: int, position_counts: int, statusword: int, torque_permille: int) -> tuple[int, bytes]:
    """TPDO1 of a drive; the torque actual value in per mille (``TorqueScale.to_permille``)."""
    torque_permille = _check_permille(torque_permille, "torque actual value")
    try:
        data = _TPDO1.pack(position_counts, statusword, torque_permille)
    except struct.error as exc:  # position beyond int32 or statusword beyond uint16
        raise ValueError(f"TPDO1 field out of range: {exc}") from None
    return tpdo1_id(node), data


def decode_tpdo(data: bytes) -> TpdoRecord:
    return TpdoRecord(*_unpack(_TPDO1, data, "TPDO1"))


def encode_rpdo(node: int, controlword: int, torque_permille: int,
                sync_counter: int | None = 0) -> tuple[int, bytes]:
    """RPDO1 to a drive: controlword, target torque (per mille) and the SYNC counter answered;
    ``sync_counter=None``: the 4-byte RPDO1 of a drive that maps no echo (0x2001)."""
    if not 0 <= controlword <= 0xFFFF:
        raise ValueError(f"controlword must be uint16, got {controlword!r}")
    torque_permille = _check_permille(torque_permille, "target torque")
    if sync_counter is None:
        return rpdo1_id(node), _RPDO1_NO_ECHO.pack(controlword, torque_permille)
    if not 0 <= sync_counter <= SYNC_COUNTER_MAX:
        raise ValueError(f"sync counter echo must be 0..{SYNC_COUNTER_MAX}, got {sync_counter!r}")
    return rpdo1_id(node), _RPDO1.pack(controlword, torque_permille, sync_counter)


def decode_rpdo(data: bytes) -> RpdoRecord:
    """RPDO1 of 5 bytes (with the SYNC counter echo) or 4 (without: echo 0)."""
    if len(data) == RPDO1_NO_ECHO_DLC:
        return RpdoRecord(*_RPDO1_NO_ECHO.unpack(data), 0)
    controlword, torque_permille, sync_counter = _unpack(_RPDO1, data, "RPDO1")
    if sync_counter > SYNC_COUNTER_MAX:
        raise FrameError(f"RPDO1: sync counter echo {sync_counter} > {SYNC_COUNTER_MAX}")
    return RpdoRecord(controlword, torque_permille, sync_counter)


def encode_emcy(
    node: int, error_code: int, error_register: int = 0, manufacturer: bytes = bytes(5)
) -> tuple[int, bytes]:
    """EMCY write (CiA 301 §7.2.7): error code, error register 0x1001, 5 manufacturer bytes."""
    if len(manufacturer) > 5:
        raise ValueError("EMCY manufacturer-specific field is at most 5 bytes")
    try:
        data = _EMCY.pack(error_code, error_register, bytes(manufacturer))  # 5s zero-pads
    except struct.error as exc:
        raise ValueError(f"EMCY field out of range: {exc}") from None
    return emcy_id(node), data


def decode_emcy(data: bytes) -> EmcyRecord:
    return EmcyRecord(*_unpack(_EMCY, data, "EMCY"))


def encode_heartbeat(node: int, state: NmtState | int) -> tuple[int, bytes]:
    """Heartbeat producer message (CiA 301 §7.2.8.3.2.2); BOOT_UP doubles as boot-up message."""
    if state not in _NMT_STATES:
        raise ValueError(f"not an NMT state: {state!r}")
    return heartbeat_id(node), _HEARTBEAT.pack(state)


def decode_heartbeat(data: bytes) -> NmtState:
    (state,) = _unpack(_HEARTBEAT, data, "heartbeat")
    nmt_state = _NMT_STATES.get(state)
    if nmt_state is None:
        raise FrameError(f"heartbeat: undefined NMT state 0x{state:02X}")
    return nmt_state


# --------------------------------------------------------------------------------------------
# Classifier


class MessageKind(IntEnum):
    UNKNOWN = 0  # not one of ours: extended id, RTR, other node, other service
    BAD_LENGTH = 1  # one of our ids with the wrong DLC
    BUS_ERROR = 2  # an error frame reported by the interface
    NMT = 3
    SYNC = 4
    EMCY = 5
    TPDO1 = 6
    RPDO1 = 7
    HEARTBEAT = 8
    SDO_REQUEST = 9  # client -> a drive's SDO server
    SDO_RESPONSE = 10  # a drive's SDO server -> client


class Classification(NamedTuple):
    kind: MessageKind
    node: int  # drive node id; 0 for NMT/SYNC/unknown
    id_kind: MessageKind  # what the id alone says (lets BAD_LENGTH be counted per message)


_DLC = {
    MessageKind.NMT: NMT_DLC,
    MessageKind.SYNC: SYNC_DLC,
    MessageKind.EMCY: EMCY_DLC,
    MessageKind.TPDO1: TPDO1_DLC,
    MessageKind.RPDO1: RPDO1_DLC,
    MessageKind.HEARTBEAT: HEARTBEAT_DLC,
    MessageKind.SDO_REQUEST: SDO_DLC,
    MessageKind.SDO_RESPONSE: SDO_DLC,
}
# Message kinds that come in more than one length: SYNC with and without its counter, RPDO1
# with and without the counter echo.
_DLCS = {MessageKind.SYNC: (SYNC_DLC, 0), MessageKind.RPDO1: (RPDO1_DLC, RPDO1_NO_ECHO_DLC)}
_UNKNOWN = Classification(MessageKind.UNKNOWN, 0, MessageKind.UNKNOWN)
_BUS_ERROR = Classification(MessageKind.BUS_ERROR, 0, MessageKind.BUS_ERROR)


def expected_dlc(kind: MessageKind) -> int:
    """The data length of a message kind as rtcore sends it (KeyError for
    UNKNOWN/BAD_LENGTH/BUS_ERROR)."""
    return _DLC[kind]


def accepted_dlcs(kind: MessageKind) -> tuple[int, ...]:
    """Every data length ``classify`` takes as ``kind``: ``expected_dlc`` first; SYNC also 0,
    RPDO1 also 4 (no echo)."""
    return _DLCS.get(kind, (_DLC[kind],))


def check_node_ids(nodes: tuple[int, ...]) -> tuple[int, ...]:
    """Validate a node-id set: 1..127 each, no duplicates (CiA 301)."""
    for n in nodes:
        _check_node(n)
    if len(set(nodes)) != len(nodes):
        raise ValueError(f"duplicate node ids: {nodes!r}")
    return tuple(nodes)


@lru_cache(maxsize=8)
def _id_table(nodes: tuple[int, ...]) -> dict[int, tuple[Classification, Classification, tuple]]:
    # arbitration id -> (verdict when the DLC is right, verdict when it is wrong, the right
    # DLCs); built once per node set so classify is one dict lookup and one membership test.
    entries = [(NMT_ID, MessageKind.NMT, 0), (SYNC_ID, MessageKind.SYNC, 0)]
    for n in check_node_ids(nodes):
        entries += [
            (emcy_id(n), MessageKind.EMCY, n),
            (tpdo1_id(n), MessageKind.TPDO1, n),
            (rpdo1_id(n), MessageKind.RPDO1, n),
            (heartbeat_id(n), MessageKind.HEARTBEAT, n),
            (sdo_request_id(n), MessageKind.SDO_REQUEST, n),
            (sdo_response_id(n), MessageKind.SDO_RESPONSE, n),
        ]
    return {
        cob_id: (Classification(kind, n, kind), Classification(MessageKind.BAD_LENGTH, n, kind),
                 accepted_dlcs(kind))
        for cob_id, kind, n in entries
    }


def classify(
    arbitration_id: int,
    dlc: int,
    nodes: tuple[int, ...] = DEFAULT_NODE_IDS,
    *,
    is_extended_id: bool = False,
    is_remote_frame: bool = False,
    is_error_frame: bool = False,
) -> Classification:
    """Which of our messages a frame is, from its id and DLC alone. Never raises.

    Frames with an extended id or the RTR bit are UNKNOWN (the protocol uses neither; CiA 301
    discourages RTR); our ids with another DLC are BAD_LENGTH (``accepted_dlcs``: SYNC is
    taken with 1 or 0 data bytes, RPDO1 with 5 or 4).
    """
    if is_error_frame:
        return _BUS_ERROR
    if is_extended_id or is_remote_frame:
        return _UNKNOWN
    try:
        entry = _id_table(nodes).get(arbitration_id)
    except TypeError:  # a list from a config file: accept it (slow path)
        try:
            entry = _id_table(tuple(nodes)).get(arbitration_id)
        except (TypeError, ValueError):
            return _UNKNOWN
    except ValueError:  # invalid node set (validate with check_node_ids at start-up)
        return _UNKNOWN
    if entry is None:
        return _UNKNOWN
    return entry[0] if dlc in entry[2] else entry[1]


def classify_message(msg, nodes: tuple[int, ...] = DEFAULT_NODE_IDS) -> Classification:
    """``classify`` for a python-can ``Message`` (or anything with the same attributes).

    The DLC is taken as ``len(msg.data)``: that is what a decoder will see.
    """
    return classify(
        msg.arbitration_id,
        len(msg.data),
        nodes,
        is_extended_id=msg.is_extended_id,
        is_remote_frame=msg.is_remote_frame,
        is_error_frame=msg.is_error_frame,
    )
