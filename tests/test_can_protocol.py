"""CAN protocol layer: struct codec vs config/rtcore.dbc, classifier, CiA 402 state machine,
bus configuration, and a scripted SYNC/TPDO/RPDO conversation on python-can's virtual bus.

One module because every test here holds the same frame layout (one DBC, one codec) from a
side of its own; split, the golden frames would be defined twice."""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rtcore.drivers.can import bus as canbus
from rtcore.drivers.can import cia402
from rtcore.drivers.can import protocol as p
from rtcore.drivers.can.cia402 import DriveState as S
from rtcore.drivers.can.cia402 import Event
from rtcore.drivers.can.protocol import Command, MessageKind, NmtCommand, NmtState
from rtcore.drivers.can.sdo import eds_torque_scale

DBC_PATH = Path(__file__).resolve().parents[1] / "config" / "rtcore.dbc"
DB = cantools.database.load_file(DBC_PATH, strict=True)
SCALE = eds_torque_scale()  # the DBC's torque factor: per mille of the simulated drives' 30 N*m
PROPERTY = settings(max_examples=300, deadline=None)


# --------------------------------------------------------------------------------------------
# Codec <-> DBC signal dictionaries, per message kind. The DBC signal names are the record
# field names but the torque, which the DBC decodes to N*m (SCALE) from the codec's per mille;
# EMCY's manufacturer bytes are a 40-bit LE integer.


def _torque_signals(rec) -> dict:
    sig = rec._asdict()
    sig["torque_nm"] = SCALE.to_nm(sig.pop("torque_permille"))
    return sig


def _to_signals(kind: MessageKind, data: bytes) -> dict:
    if kind is MessageKind.NMT:
        rec = p.decode_nmt(data)
        return {"command": int(rec.command), "node": rec.node}
    if kind is MessageKind.SYNC:
        return {"counter": p.decode_sync(data)}
    if kind is MessageKind.TPDO1:
        return _torque_signals(p.decode_tpdo(data))
    if kind is MessageKind.RPDO1:
        return _torque_signals(p.decode_rpdo(data))
    if kind is MessageKind.EMCY:
        rec = p.decode_emcy(data)
        return {
            "error_code": rec.error_code,
            "error_register": rec.error_register,
            "manufacturer": int.from_bytes(rec.manufacturer, "little"),
        }
    if kind is MessageKind.HEARTBEAT:
        return {"nmt_state": int(p.decode_heartbeat(data))}
    raise AssertionError(kind)


def _from_signals(kind: MessageKind, node: int, sig: dict) -> tuple[int, bytes]:
    if kind is MessageKind.NMT:
        return p.encode_nmt(sig["command"], sig["node"])
    if kind is MessageKind.SYNC:
        return p.encode_sync(sig["counter"])
    if kind is MessageKind.TPDO1:
        return p.encode_tpdo(node, sig["position_counts"], sig["statusword"], SCALE.to_permille(sig["torque_nm"]))
    if kind is MessageKind.RPDO1:
        return p.encode_rpdo(node, sig["controlword"], SCALE.to_permille(sig["torque_nm"]), sig["sync_counter"])
    if kind is MessageKind.EMCY:
        manufacturer = sig["manufacturer"].to_bytes(5, "little")
        return p.encode_emcy(node, sig["error_code"], sig["error_register"], manufacturer)
    if kind is MessageKind.HEARTBEAT:
        return p.encode_heartbeat(node, sig["nmt_state"])
    raise AssertionError(kind)


def _kind_node(message) -> tuple[MessageKind, int]:
    c = p.classify(message.frame_id, message.length)
    return c.kind, c.node


# Signals whose DBC value table is the whole set of legal values (the codec rejects others).
ENUMERATED = {"command", "nmt_state"}


def _raw_bounds(signal) -> tuple[int, int]:
    lo = round((signal.minimum - signal.offset) / signal.scale)
    hi = round((signal.maximum - signal.offset) / signal.scale)
    return lo, hi


def _signal_value(draw, signal):
    if signal.name in ENUMERATED:
        return draw(st.sampled_from(sorted(signal.choices)))
    lo, hi = _raw_bounds(signal)
    raw = draw(st.integers(lo, hi))
    return raw * signal.scale + signal.offset if signal.scale != 1 else raw


# --------------------------------------------------------------------------------------------
# Golden frames: hand-written hex, checked against the codec both ways and against cantools.

GOLDEN = [
    # (frame from the codec, COB-ID, hex payload, DBC signals)
    (p.encode_nmt(NmtCommand.START, 0), 0x000, "0100", {"command": 1, "node": 0}),
    (p.encode_nmt(NmtCommand.RESET_NODE, 3), 0x000, "8103", {"command": 0x81, "node": 3}),
    (p.encode_sync(1), 0x080, "01", {"counter": 1}),
    (p.encode_sync(240), 0x080, "F0", {"counter": 240}),
    # torque: per mille of 30 N*m on the wire, -411 = 0xFE65 (-12.33 N*m), 3000 = 0x0BB8 (90 N*m)
    (
        p.encode_tpdo(2, -123456, 0x0627, -411),
        0x182,
        "C01DFEFF270665FE",
        {"position_counts": -123456, "statusword": 0x0627, "torque_nm": -411 * 0.03},
    ),
    (
        p.encode_tpdo(3, 1_000_000, 0x1237, 3000),
        0x183,
        "40420F003712B80B",
        {"position_counts": 1_000_000, "statusword": 0x1237, "torque_nm": 3000 * 0.03},
    ),
    (
        p.encode_rpdo(2, 0x000F, 2999, 17),
        0x202,
        "0F00B70B11",
        {"controlword": 0x0F, "torque_nm": 2999 * 0.03, "sync_counter": 17},
    ),
    (
        p.encode_rpdo(3, 0x0080, -3000),
        0x203,
        "800048F400",
        {"controlword": 0x80, "torque_nm": -3000 * 0.03, "sync_counter": 0},
    ),
    (
        p.encode_emcy(2, p.EmcyCode.EXCESS_TORQUE, 0x21, b"\x01\x02\x03\x04\x05"),
        0x082,
        "1183210102030405",
        {"error_code": 0x8311, "error_register": 0x21, "manufacturer": 0x0504030201},
    ),
    (
        p.encode_emcy(3, p.EmcyCode.NO_ERROR),
        0x083,
        "0000000000000000",
        {"error_code": 0, "error_register": 0, "manufacturer": 0},
    ),
    (p.encode_heartbeat(2, NmtState.OPERATIONAL), 0x702, "05", {"nmt_state": 5}),
    (p.encode_heartbeat(3, NmtState.PRE_OPERATIONAL), 0x703, "7F", {"nmt_state": 0x7F}),
    (p.encode_heartbeat(3, NmtState.BOOT_UP), 0x703, "00", {"nmt_state": 0}),
]


@pytest.mark.parametrize("frame, cob_id, hexdata, signals", GOLDEN)
def test_golden_frames(frame, cob_id, hexdata, signals):
    data = bytes.fromhex(hexdata)
    assert frame == (cob_id, data)
    msg = DB.get_message_by_frame_id(cob_id)
    kind, node = _kind_node(msg)
    assert msg.length == len(data) == p.expected_dlc(kind)
    assert DB.decode_message(cob_id, data, decode_choices=False) == signals
    assert DB.encode_message(cob_id, signals) == data
    assert _to_signals(kind, data) == signals
    assert _from_signals(kind, node, signals) == frame


def test_golden_covers_every_dbc_message_kind():
    kinds = {p.classify(cob_id, len(bytes.fromhex(h))).kind for _, cob_id, h, _ in GOLDEN}
    assert kinds == {_kind_node(m)[0] for m in DB.messages}


# --------------------------------------------------------------------------------------------
# The DBC and the codec describe the same frames.


def test_dbc_has_exactly_the_protocol_frames_for_nodes_2_and_3():
    expected = {p.NMT_ID: p.NMT_DLC, p.SYNC_ID: p.SYNC_DLC}
    for n in p.DEFAULT_NODE_IDS:
        expected[p.emcy_id(n)] = p.EMCY_DLC
        expected[p.tpdo1_id(n)] = p.TPDO1_DLC
        expected[p.rpdo1_id(n)] = p.RPDO1_DLC
        expected[p.heartbeat_id(n)] = p.HEARTBEAT_DLC
    assert {m.frame_id: m.length for m in DB.messages} == expected
    for m in DB.messages:
        assert not m.is_extended_frame
        assert all(s.byte_order == "little_endian" for s in m.signals)
        # every bit of every payload belongs to a signal: no hidden padding in the codec
        assert sum(s.length for s in m.signals) == 8 * m.length


@pytest.mark.parametrize("message", DB.messages, ids=lambda m: m.name)
@PROPERTY
@given(data=st.data())
def test_cantools_encode_codec_decode_and_back(message, data):
    kind, node = _kind_node(message)
    signals = {s.name: _signal_value(data.draw, s) for s in message.signals}
    payload = DB.encode_message(message.frame_id, signals)
    assert _to_signals(kind, payload) == signals
    assert _from_signals(kind, node, signals) == (message.frame_id, payload)


@pytest.mark.parametrize("message", DB.messages, ids=lambda m: m.name)
@PROPERTY
@given(data=st.data())
def test_random_payload_decodes_the_same_or_is_rejected_for_a_reason(message, data):
    payload = data.draw(st.binary(min_size=message.length, max_size=message.length))
    kind, node = _kind_node(message)
    decoded = DB.decode_message(message.frame_id, payload, decode_choices=False, scaling=True)
    try:
        ours = _to_signals(kind, payload)
    except p.FrameError:
        # the codec refuses only what the DBC also calls out of range / not in the value table
        outside = [
            s.name
            for s in message.signals
            if (s.name in ENUMERATED and decoded[s.name] not in s.choices)
            or not s.minimum <= decoded[s.name] <= s.maximum
        ]
        assert outside, (payload.hex(), decoded)
        return
    assert ours == decoded
    assert _from_signals(kind, node, ours) == (message.frame_id, payload)


@PROPERTY
@given(
    node=st.sampled_from(p.DEFAULT_NODE_IDS),
    position=st.integers(-(2**31), 2**31 - 1),
    statusword=st.integers(0, 0xFFFF),
    controlword=st.integers(0, 0xFFFF),
    permille=st.integers(p.PERMILLE_MIN, p.PERMILLE_MAX),
    torque_nm=st.floats(p.PERMILLE_MIN * SCALE.nm_per_bit, p.PERMILLE_MAX * SCALE.nm_per_bit),
    sync_counter=st.integers(0, 240),
)
def test_codec_encode_cantools_decode(
    node, position, statusword, controlword, permille, torque_nm, sync_counter
):
    cob_id, data = p.encode_tpdo(node, position, statusword, permille)
    assert DB.decode_message(cob_id, data) == {
        "position_counts": position,
        "statusword": statusword,
        "torque_nm": SCALE.to_nm(permille),
    }
    cob_id, data = p.encode_rpdo(node, controlword, permille, sync_counter)
    assert DB.decode_message(cob_id, data) == {
        "controlword": controlword,
        "torque_nm": SCALE.to_nm(permille),
        "sync_counter": sync_counter,
    }
    # and the edge's conversion rounds exactly as cantools does
    signal = DB.get_message_by_frame_id(cob_id).get_signal_by_name("torque_nm")
    assert SCALE.to_permille(torque_nm) == signal.conversion.scaled_to_raw(torque_nm)


def test_rpdo_without_the_sync_echo():
    # A drive that maps no 0x2001 (bus.drives[i].sync_echo: false): controlword and torque only.
    assert p.encode_rpdo(2, 0x000F, 100, None) == (0x202, bytes.fromhex("0F006400"))
    assert p.decode_rpdo(bytes.fromhex("0F006400")) == (0x0F, 100, 0)
    assert p.classify(0x202, 4) == (MessageKind.RPDO1, 2, MessageKind.RPDO1)
    assert p.classify(0x202, 3).kind is MessageKind.BAD_LENGTH


# --------------------------------------------------------------------------------------------
# Torque: per mille of the rated torque at the edge; saturation, rejection, no silent wrap.


def test_torque_grid_round_trips_for_every_int16():
    raws = np.arange(-(2**15), 2**15)
    assert all(SCALE.to_permille(SCALE.to_nm(int(r))) == r for r in raws)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, np.float64("nan")])
@pytest.mark.parametrize("saturate", [False, True])
def test_non_finite_torque_is_rejected_even_when_saturating(bad, saturate):
    with pytest.raises(p.TorqueEncodingError):
        SCALE.to_permille(bad, saturate=saturate)


@pytest.mark.parametrize("bad", [1.0, 0x8000, -0x8001, "1"])
def test_the_codec_takes_per_mille_integers_only(bad):
    with pytest.raises(p.TorqueEncodingError):
        p.encode_rpdo(2, 0x0F, bad)
    with pytest.raises(p.TorqueEncodingError):
        p.encode_tpdo(2, 0, 0x27, bad)


@pytest.mark.parametrize(
    "rated_nm, torque_nm, raw",
    [
        (30.0, 983.01, 32767),
        (30.0, -983.04, -32768),
        (30.0, 0.01, 0),
        (30.0, 0.02, 1),
        (30.0, 90.0, 3000),
        (30.0, -90.0, -3000),
        (30.0, np.float64(12.5), 417),
        # ties, where the scale is exact in binary: half to even, as cantools
        (1000.0, 0.5, 0),
        (1000.0, 1.5, 2),
        (1000.0, 2.5, 2),
        (1000.0, -1.5, -2),
    ],
)
def test_torque_in_range_rounds_half_even(rated_nm, torque_nm, raw):
    scale = p.TorqueScale(rated_nm)
    assert scale.to_permille(torque_nm) == raw
    assert isinstance(scale.to_permille(torque_nm), int)


def test_torque_scale_from_the_rated_torque_object():
    assert p.TorqueScale.from_mnm(30000).nm_per_bit == 0.03 == SCALE.nm_per_bit
    assert p.TorqueScale.from_mnm(1500).to_nm(1000) == 1.5  # 1000 per mille = the rated torque
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            p.TorqueScale(bad)


@pytest.mark.parametrize(
    "torque_nm, saturated",
    [
        (983.03, 32767),
        (2000.0, 32767),
        (-983.07, -32768),
        (-1e6, -32768),
        (1e300, 32767),
        (-1e300, -32768),
    ],
)
def test_out_of_range_torque_raises_or_saturates_never_wraps(torque_nm, saturated):
    with pytest.raises(p.TorqueEncodingError):
        SCALE.to_permille(torque_nm)
    assert SCALE.to_permille(torque_nm, saturate=True) == saturated
    _, data = p.encode_rpdo(3, 0x0F, SCALE.to_permille(torque_nm, saturate=True))
    assert p.decode_rpdo(data).torque_permille == saturated


# --------------------------------------------------------------------------------------------
# Argument checks and malformed frames.


@pytest.mark.parametrize(
    "call",
    [
        lambda: p.encode_rpdo(0, 0, 0),
        lambda: p.encode_rpdo(128, 0, 0),
        lambda: p.encode_rpdo(2, 0x10000, 0),
        lambda: p.encode_rpdo(2, -1, 0),
        lambda: p.encode_rpdo(2, 0, 0, 241),
        lambda: p.encode_tpdo(2, 2**31, 0, 0),
        lambda: p.encode_tpdo(2, 0, 0x10000, 0),
        lambda: p.encode_sync(0),
        lambda: p.encode_sync(241),
        lambda: p.encode_nmt(0x03, 0),
        lambda: p.encode_nmt(NmtCommand.START, 128),
        lambda: p.encode_heartbeat(2, 0x06),
        lambda: p.encode_emcy(2, 0x10000),
        lambda: p.encode_emcy(2, 0x1000, 0, bytes(6)),
        lambda: p.check_node_ids((2, 2)),
    ],
)
def test_encoders_refuse_what_the_wire_cannot_carry(call):
    with pytest.raises(ValueError):
        call()


@pytest.mark.parametrize(
    "decode, data",
    [
        (p.decode_tpdo, bytes(7)),
        (p.decode_tpdo, bytes(9)),
        (p.decode_rpdo, bytes(3)),
        (p.decode_rpdo, bytes(8)),
        (p.decode_sync, b"\x00"),
        (p.decode_sync, b"\xf1"),
        (p.decode_sync, b"\x01\x00"),
        (p.decode_nmt, b"\x01"),
        (p.decode_nmt, b"\x07\x00"),
        (p.decode_nmt, b"\x01\x80"),
        (p.decode_emcy, bytes(7)),
        (p.decode_heartbeat, b"\x01"),
        (p.decode_heartbeat, b"\x05\x00"),
        (p.decode_rpdo, b"\x0f\x00\x00\x00\xf1"),
    ],
)
def test_decoders_raise_frame_error_on_malformed_frames(decode, data):
    with pytest.raises(p.FrameError):
        decode(data)


def test_emcy_pads_short_manufacturer_field_and_sync_counter_wraps():
    assert p.encode_emcy(2, 0x8700, 0x11, b"\xaa")[1] == bytes.fromhex("008711AA00000000")
    assert [p.next_sync_counter(c) for c in (1, 2, 239, 240)] == [2, 3, 240, 1]


# --------------------------------------------------------------------------------------------
# Classifier: never raises; unknown ids and wrong lengths are told apart.


def test_classifier_on_every_protocol_id_and_every_length():
    for m in DB.messages:
        kind, node = _kind_node(m)
        assert kind not in (MessageKind.UNKNOWN, MessageKind.BAD_LENGTH)
        assert node == (0 if kind in (MessageKind.NMT, MessageKind.SYNC) else int(m.name[5]))
        # The DBC's length, for SYNC also 0 (no counter), for RPDO1 also 4 (no echo): nothing else.
        accepted = {m.length, {MessageKind.SYNC: 0, MessageKind.RPDO1: 4}.get(kind, m.length)}
        assert set(p.accepted_dlcs(kind)) == accepted and p.accepted_dlcs(kind)[0] == m.length
        for dlc in range(9):
            c = p.classify(m.frame_id, dlc)
            if dlc in accepted:
                assert c == (kind, node, kind)
            else:
                assert c == (MessageKind.BAD_LENGTH, node, kind)


def test_sync_without_counter_golden_bytes():
    # CiA 301 with 0x1019 = 0, as canopen's SyncProducer sends it: COB-ID 0x080, no data.
    assert p.encode_sync(None) == (0x080, b"")
    assert p.classify(0x080, 0) == (MessageKind.SYNC, 0, MessageKind.SYNC)
    assert p.decode_sync(b"") == p.SYNC_NO_COUNTER == 0
    msg = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
    assert p.classify_message(msg).kind is MessageKind.SYNC
    # With the counter: one byte, 1..240; two to eight bytes are no SYNC (EMCY 0x8240 at a drive).
    assert p.encode_sync(17) == (0x080, b"\x11")
    for n in range(2, 9):
        assert p.classify(0x080, n) == (MessageKind.BAD_LENGTH, 0, MessageKind.SYNC)


@pytest.mark.parametrize(
    "cob_id", [0x001, 0x081, 0x181, 0x184, 0x202 + 0x80, 0x581, 0x584, 0x601, 0x604, 0x701, 0x704, 0x7FF, 0x100]
)
def test_classifier_unknown_ids(cob_id):
    for dlc in (0, 1, 8):
        assert p.classify(cob_id, dlc).kind is MessageKind.UNKNOWN


def test_classifier_frame_flags_and_other_node_sets():
    assert p.classify(0x182, 8, is_extended_id=True).kind is MessageKind.UNKNOWN
    assert p.classify(0x182, 8, is_remote_frame=True).kind is MessageKind.UNKNOWN
    assert p.classify(0x182, 8, is_error_frame=True).kind is MessageKind.BUS_ERROR
    assert p.classify(0x185, 8, (5, 9)) == (MessageKind.TPDO1, 5, MessageKind.TPDO1)
    assert p.classify(0x709, 1, (5, 9)) == (MessageKind.HEARTBEAT, 9, MessageKind.HEARTBEAT)
    assert p.classify(0x182, 8, (5, 9)).kind is MessageKind.UNKNOWN
    # an invalid node set is a configuration error elsewhere; here it still does not raise
    assert p.classify(0x182, 8, (0, 200)).kind is MessageKind.UNKNOWN
    assert p.classify(0x182, 8, [2, 3]).kind is MessageKind.TPDO1  # a list from YAML works
    assert p.classify(0x182, 8, [[2], 3]).kind is MessageKind.UNKNOWN


@PROPERTY
@given(st.integers(-(2**40), 2**40), st.integers(-5, 100))
def test_classifier_never_raises(cob_id, dlc):
    c = p.classify(cob_id, dlc)
    assert isinstance(c.kind, MessageKind)


def test_classify_message_uses_the_payload_length():
    msg = can.Message(arbitration_id=0x183, data=bytes(3), is_extended_id=False)
    assert p.classify_message(msg) == (MessageKind.BAD_LENGTH, 3, MessageKind.TPDO1)
    msg = can.Message(arbitration_id=0x183, data=bytes(8), is_extended_id=False)
    assert p.classify_message(msg) == (MessageKind.TPDO1, 3, MessageKind.TPDO1)


# --------------------------------------------------------------------------------------------
# CiA 402 command coding and statusword.


def test_command_coding_table_40_with_dont_care_bits():
    # bits 4-6 and 8-15 never select a command; "x" bits of Table 40 are swept too
    for high in (0x0000, 0x0070, 0x0100, 0xFF00):
        for low in range(16):
            cw = high | low
            got = p.command_from_controlword(cw)
            if not low & 0b0010:
                assert got is Command.DISABLE_VOLTAGE  # 0 x x 0 x
            elif not low & 0b0100:
                assert got is Command.QUICK_STOP  # 0 x 0 1 x
            elif not low & 0b0001:
                assert got is Command.SHUTDOWN  # 0 x 1 1 0
            elif low == 0b0111:
                assert got is Command.SWITCH_ON is Command.DISABLE_OPERATION
            else:
                assert low == 0b1111 and got is Command.ENABLE_OPERATION
    for cmd in Command:
        assert p.command_from_controlword(int(cmd)) is cmd  # canonical words decode to themselves


def test_fault_reset_acts_on_the_rising_edge_only():
    assert p.command_from_controlword(0x80, 0x00) is Command.FAULT_RESET
    assert p.command_from_controlword(0x86, 0x06) is Command.FAULT_RESET
    assert p.command_from_controlword(0x80, 0x80) is None
    assert p.command_from_controlword(0x8F, 0x80) is None


def test_flag_values_are_the_cia402_bits():
    assert [int(b) for b in p.Statusword][:8] == [1 << i for i in range(8)]
    assert (p.Controlword.ENABLE_VOLTAGE | p.Controlword.QUICK_STOP) == Command.SHUTDOWN
    assert (p.Controlword.SWITCH_ON | Command.SHUTDOWN) == Command.SWITCH_ON
    assert (p.Controlword.ENABLE_OPERATION | Command.SWITCH_ON) == Command.ENABLE_OPERATION
    assert p.Controlword.FAULT_RESET == Command.FAULT_RESET


# --------------------------------------------------------------------------------------------
# CiA 402 state machine.

# CiA 402-2 Figure 6, written independently of cia402.TRANSITIONS: number -> (from, to).
FIGURE_6 = {
    0: (None, S.NOT_READY_TO_SWITCH_ON),
    1: (S.NOT_READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED),
    2: (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON),
    3: (S.READY_TO_SWITCH_ON, S.SWITCHED_ON),
    4: (S.SWITCHED_ON, S.OPERATION_ENABLED),
    5: (S.OPERATION_ENABLED, S.SWITCHED_ON),
    6: (S.SWITCHED_ON, S.READY_TO_SWITCH_ON),
    7: (S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED),
    8: (S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON),
    9: (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED),
    10: (S.SWITCHED_ON, S.SWITCH_ON_DISABLED),
    11: (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE),
    12: (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED),
    13: ("any", S.FAULT_REACTION_ACTIVE),
    14: (S.FAULT_REACTION_ACTIVE, S.FAULT),
    15: (S.FAULT, S.SWITCH_ON_DISABLED),
    16: (S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED),
}


def test_transition_table_is_figure_6():
    assert {t.number for t in cia402.TRANSITIONS} == set(range(17))
    for t in cia402.TRANSITIONS:
        src, dst = FIGURE_6[t.number]
        if t.trigger is Command.ENABLE_OPERATION and t.source is S.READY_TO_SWITCH_ON:
            assert t.target is S.OPERATION_ENABLED  # "switch on + enable operation" = 3 + 4
            continue
        assert t.target is dst
        assert src == "any" or t.source is src
    # 13 from every state that is not already in fault handling
    sources_13 = {t.source for t in cia402.TRANSITIONS if t.number == 13}
    assert sources_13 == set(S) - {S.FAULT_REACTION_ACTIVE, S.FAULT}


@pytest.mark.parametrize(
    "t",
    [t for t in cia402.TRANSITIONS if t.source is not None],
    ids=lambda t: f"{t.number}:{t.source.name}:{t.trigger.name}",
)
def test_every_transition_fires(t):
    if isinstance(t.trigger, Event):
        assert cia402.apply(t.source, t.trigger) is t.target
    else:
        assert cia402.next_state(t.source, int(t.trigger), previous_controlword=0) is t.target


def test_controlword_walk_of_the_standard_enable_and_disable():
    s = cia402.apply(cia402.INITIAL_STATE, Event.INITIALISED)
    assert s is S.SWITCH_ON_DISABLED
    for cw, expected in [
        (0x06, S.READY_TO_SWITCH_ON),
        (0x07, S.SWITCHED_ON),
        (0x0F, S.OPERATION_ENABLED),
        (0x07, S.SWITCHED_ON),
        (0x0F, S.OPERATION_ENABLED),
        (0x02, S.QUICK_STOP_ACTIVE),
        (0x0F, S.OPERATION_ENABLED),
        (0x06, S.READY_TO_SWITCH_ON),
        (0x0F, S.OPERATION_ENABLED),
        (0x00, S.SWITCH_ON_DISABLED),
    ]:
        s = cia402.next_state(s, cw)
        assert s is expected, hex(cw)


def test_states_that_ignore_commands():
    for cw in range(0x100):
        for prev in (0x00, 0x80):
            assert cia402.next_state(S.NOT_READY_TO_SWITCH_ON, cw, prev) is S.NOT_READY_TO_SWITCH_ON
            assert cia402.next_state(S.FAULT_REACTION_ACTIVE, cw, prev) is S.FAULT_REACTION_ACTIVE
            leaves = cw & 0x80 and not prev & 0x80
            assert (cia402.next_state(S.FAULT, cw, prev) is S.SWITCH_ON_DISABLED) == bool(leaves)
    # not allowed in a state: no change (e.g. enable operation straight from SWITCH_ON_DISABLED)
    assert cia402.next_state(S.SWITCH_ON_DISABLED, 0x0F) is S.SWITCH_ON_DISABLED
    assert cia402.next_state(S.SWITCH_ON_DISABLED, 0x07) is S.SWITCH_ON_DISABLED
    assert cia402.apply(S.FAULT, Event.FAULT) is S.FAULT


@pytest.mark.parametrize(
    "sw, state",
    [
        (0x0000, S.NOT_READY_TO_SWITCH_ON),
        (0x0250, S.SWITCH_ON_DISABLED),
        (0x0270, S.SWITCH_ON_DISABLED),
        (0x0231, S.READY_TO_SWITCH_ON),
        (0x0233, S.SWITCHED_ON),
        (0x0637, S.OPERATION_ENABLED),
        (0x1237, S.OPERATION_ENABLED),
        (0x0217, S.QUICK_STOP_ACTIVE),
        (0x021F, S.FAULT_REACTION_ACTIVE),
        (0x023F, S.FAULT_REACTION_ACTIVE),
        (0x0218, S.FAULT),
        (0x0238, S.FAULT),
        (0x0001, None),
        (0x0061, None),
        (0x0043, None),
        (0x0004, None),
    ],
)
def test_state_from_statusword_masks(sw, state):
    assert cia402.state_from_statusword(sw) is state


@PROPERTY
@given(st.sampled_from(list(S)), st.integers(0, 0xFFFF))
def test_statusword_round_trip(state, other_bits):
    sw = cia402.statusword_for(state, other_bits)
    assert 0 <= sw <= 0xFFFF
    assert cia402.state_from_statusword(sw) is state
    assert sw & ~cia402.STATE_BITS == other_bits & ~cia402.STATE_BITS


class ScriptedDrive:
    """The smallest drive model: the table, its automatic transitions, a fault that may last
    through some resets, and optionally quick-stop option codes 1-3 (ramp ends by itself)."""

    def __init__(self, state: S, fault_resets_needed: int = 0, quick_stop_ends: bool = False):
        self.state, self.previous = state, 0
        self.fault_resets_needed = fault_resets_needed
        self.quick_stop_ends = quick_stop_ends

    def receive(self, controlword: int) -> None:
        before = self.state
        self.state = cia402.next_state(self.state, controlword, self.previous)
        self.previous = controlword
        if before is S.FAULT and self.state is S.SWITCH_ON_DISABLED and self.fault_resets_needed:
            self.fault_resets_needed -= 1  # 15 needs "no fault present": it comes back, 13
            self.state = cia402.apply(self.state, Event.FAULT)

    def tick(self) -> None:
        for state, event in (
            (S.NOT_READY_TO_SWITCH_ON, Event.INITIALISED),
            (S.FAULT_REACTION_ACTIVE, Event.FAULT_REACTION_DONE),
        ):
            if self.state is state:
                self.state = cia402.apply(self.state, event)
                return
        if self.state is S.QUICK_STOP_ACTIVE and self.quick_stop_ends:
            self.state = cia402.apply(self.state, Event.QUICK_STOP_DONE)

    @property
    def statusword(self) -> int:
        return cia402.statusword_for(self.state, p.Statusword.VOLTAGE_ENABLED)


@pytest.mark.parametrize("start", list(S))
@pytest.mark.parametrize("fault_resets_needed", [0, 2])
@pytest.mark.parametrize("quick_stop_ends", [False, True])
@pytest.mark.parametrize("first_previous", [0x00, 0x80])
def test_enabling_sequence_reaches_operation_enabled(
    start, fault_resets_needed, quick_stop_ends, first_previous
):
    drive = ScriptedDrive(start, fault_resets_needed, quick_stop_ends)
    drive.previous = first_previous
    sent = [first_previous]
    for _ in range(20):
        observed = cia402.state_from_statusword(drive.statusword)
        if observed is S.OPERATION_ENABLED:
            break
        cw = cia402.enabling_controlword(observed, sent[-1])
        assert not (cw & 0x80 and sent[-1] & 0x80), "fault reset needs a 0 -> 1 edge"
        sent.append(cw)
        drive.receive(cw)
        drive.tick()
    assert drive.state is S.OPERATION_ENABLED, [hex(c) for c in sent]
    assert len(sent) <= 4 + 2 * (fault_resets_needed + 1) + 2


def test_enabling_sequence_is_data_for_every_state():
    assert set(cia402.ENABLE_SEQUENCE) == set(S)
    assert cia402.enabling_controlword(None, 0x0F) == Command.DISABLE_VOLTAGE


# --------------------------------------------------------------------------------------------
# Bus configuration by python-can's conventions.


@pytest.fixture
def clean_can_config(monkeypatch, tmp_path):
    for var in (
        "CAN_INTERFACE",
        "CAN_CHANNEL",
        "CAN_BITRATE",
        "CAN_CONFIG",
        "CAN_INTERFACE_RTCORE",
        "CAN_CHANNEL_RTCORE",
        "CAN_CONFIG_RTCORE",
    ):
        monkeypatch.delenv(var, raising=False)
    conf = tmp_path / "can.conf"
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(conf)])
    monkeypatch.setattr(can, "rc", {})
    return conf


def test_defaults_when_nothing_is_configured(clean_can_config):
    assert canbus.resolve_bus_config() == {"interface": "socketcan", "channel": "vcan0"}


def test_environment_variables(clean_can_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "envchan")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    assert canbus.resolve_bus_config() == {
        "interface": "virtual",
        "channel": "envchan",
        "bitrate": 500000,
    }
    assert canbus.resolve_bus_config(channel="arg")["channel"] == "arg"  # arguments win
    monkeypatch.delenv("CAN_CHANNEL")
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    assert canbus.resolve_bus_config()["channel"] == "vcan0"


def test_config_file_and_context(clean_can_config, monkeypatch):
    clean_can_config.write_text(
        "[default]\ninterface = virtual\nchannel = filechan\n\n[rtcore]\nchannel = ctxchan\n"
    )
    assert canbus.resolve_bus_config() == {"interface": "virtual", "channel": "filechan"}
    assert canbus.resolve_bus_config(context="rtcore") == {
        "interface": "virtual",
        "channel": "ctxchan",
    }
    monkeypatch.setenv("CAN_CHANNEL", "envchan")  # environment before files
    assert canbus.resolve_bus_config()["channel"] == "envchan"
    clean_can_config.write_text("[default]\nchannel = can1\n")  # channel only: default iface
    monkeypatch.delenv("CAN_CHANNEL")
    assert canbus.resolve_bus_config() == {"interface": "socketcan", "channel": "can1"}


def test_bad_configuration_is_a_clear_error(clean_can_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "nosuchbus")
    with pytest.raises(canbus.BusUnavailableError, match="nosuchbus.*virtual"):
        canbus.resolve_bus_config()


def test_socketcan_unavailable_is_a_clear_error(clean_can_config, capsys):
    # here: no AF_CAN (errno 97); on a SocketCAN machine: no such interface (ENODEV)
    with pytest.raises(canbus.BusUnavailableError, match="SocketCAN|no such network interface"):
        canbus.open_bus("socketcan", "rtcnoexist0")
    assert canbus.main(["socketcan", "rtcnoexist0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot open socketcan channel 'rtcnoexist0'")
    assert "Traceback" not in err


def test_open_virtual_bus_and_to_message(clean_can_config):
    with canbus.open_bus("virtual", f"rtcore-{uuid.uuid4().hex}") as b:
        assert isinstance(b, can.BusABC)
    msg = canbus.to_message(p.encode_sync(7))
    assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.dlc) == (
        0x080,
        b"\x07",
        False,
        1,
    )


# --------------------------------------------------------------------------------------------
# A scripted conversation on python-can's virtual bus: bytes on the wire.

# Boot-up, NMT start, then five SYNC cycles: the controller enables both drives through the
# state machine (cycles 1-3), commands torque (cycle 4) and sees it applied (cycle 5).
WIRE = [
    ("drive", "702#00"),
    ("drive", "703#00"),
    ("ctrl", "000#0100"),
    ("drive", "702#05"),
    ("drive", "703#05"),
    ("ctrl", "080#01"),
    ("drive", "182#E803000040020000"),
    ("drive", "183#18FCFFFF40020000"),
    ("ctrl", "202#0600000001"),
    ("ctrl", "203#0600000001"),
    ("ctrl", "080#02"),
    ("drive", "182#D007000021020000"),
    ("drive", "183#30F8FFFF21020000"),
    ("ctrl", "202#0700000002"),
    ("ctrl", "203#0700000002"),
    ("ctrl", "080#03"),
    ("drive", "182#B80B000023020000"),
    ("drive", "183#48F4FFFF23020000"),
    ("ctrl", "202#0F00000003"),
    ("ctrl", "203#0F00000003"),
    ("ctrl", "080#04"),
    ("drive", "182#A00F000037120000"),
    ("drive", "183#60F0FFFF37120000"),
    ("ctrl", "202#0F00E20404"),
    ("ctrl", "203#0F002BFD04"),
    ("ctrl", "080#05"),
    ("drive", "182#881300003712E204"),
    ("drive", "183#78ECFFFF37122BFD"),
    ("ctrl", "202#0F00E20405"),
    ("ctrl", "203#0F002BFD05"),
]
TORQUE_PERMILLE = {2: 1250, 3: -725}


def _wire(msg: can.Message) -> str:
    return f"{msg.arbitration_id:03X}#{bytes(msg.data).hex().upper()}"


class WireDrive:
    """Trivial scripted drives for nodes 2 and 3 behind one bus: the state machine, position
    = ±1000 counts per SYNC, torque actual = the target it was last given, clamped to ±3000 per mille."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.state = {n: S.SWITCH_ON_DISABLED for n in p.DEFAULT_NODE_IDS}
        self.previous = {n: 0 for n in p.DEFAULT_NODE_IDS}
        self.torque_permille = {n: 0 for n in p.DEFAULT_NODE_IDS}
        self.received: list[str] = []

    def send(self, frame) -> None:
        self.bus.send(canbus.to_message(frame))

    def boot(self) -> None:
        for n in p.DEFAULT_NODE_IDS:
            self.send(p.encode_heartbeat(n, NmtState.BOOT_UP))

    def handle(self, msg: can.Message) -> None:
        self.received.append(_wire(msg))
        c = p.classify_message(msg)
        if c.kind is MessageKind.NMT:
            assert p.decode_nmt(msg.data) == (NmtCommand.START, 0)
            for n in p.DEFAULT_NODE_IDS:
                self.send(p.encode_heartbeat(n, NmtState.OPERATIONAL))
        elif c.kind is MessageKind.SYNC:
            counter = p.decode_sync(msg.data)
            for n in p.DEFAULT_NODE_IDS:
                sign = 1 if n == 2 else -1
                other = p.Statusword.REMOTE
                if self.state[n] is S.OPERATION_ENABLED:
                    other |= p.Statusword.VOLTAGE_ENABLED | p.Statusword.DRIVE_FOLLOWS_COMMAND
                sw = cia402.statusword_for(self.state[n], other)
                self.send(p.encode_tpdo(n, sign * 1000 * counter, sw, self.torque_permille[n]))
        elif c.kind is MessageKind.RPDO1:
            rec = p.decode_rpdo(msg.data)
            n = c.node
            self.state[n] = cia402.next_state(self.state[n], rec.controlword, self.previous[n])
            self.previous[n] = rec.controlword
            enabled = self.state[n] is S.OPERATION_ENABLED
            self.torque_permille[n] = max(-3000, min(3000, rec.torque_permille)) if enabled else 0
        else:
            raise AssertionError(f"drive got {c}")


def test_scripted_conversation_on_the_virtual_bus(clean_can_config):
    channel = f"rtcore-test-{uuid.uuid4().hex}"
    with (
        canbus.open_bus("virtual", channel) as ctrl_bus,
        canbus.open_bus("virtual", channel) as drive_bus,
    ):
        drive = WireDrive(drive_bus)
        ctrl_received: list[str] = []
        last_cw = {n: 0 for n in p.DEFAULT_NODE_IDS}

        def drive_answers(count: int) -> list[can.Message]:
            msgs = []
            for _ in range(count):
                msg = ctrl_bus.recv(timeout=1.0)
                assert msg is not None, "drive did not answer"
                ctrl_received.append(_wire(msg))
                msgs.append(msg)
            return msgs

        def ctrl_send(frame) -> None:
            ctrl_bus.send(canbus.to_message(frame))
            msg = drive_bus.recv(timeout=1.0)
            assert msg is not None
            drive.handle(msg)

        drive.boot()
        boot = drive_answers(2)
        assert [p.decode_heartbeat(m.data) for m in boot] == [NmtState.BOOT_UP] * 2
        ctrl_send(p.encode_nmt(NmtCommand.START, 0))
        drive_answers(2)
        counter = 0
        for cycle in range(1, 6):
            counter = p.next_sync_counter(counter)
            ctrl_send(p.encode_sync(counter))
            # TPDO1 answers; the controller decides each drive's controlword from its statusword
            for msg in drive_answers(2):
                c = p.classify_message(msg)
                assert c.kind is MessageKind.TPDO1
                tpdo = p.decode_tpdo(msg.data)
                state = cia402.state_from_statusword(tpdo.statusword)
                cw = cia402.enabling_controlword(state, last_cw[c.node])
                torque = TORQUE_PERMILLE[c.node] if state is S.OPERATION_ENABLED else 0
                if cycle == 5:
                    assert tpdo.torque_permille == TORQUE_PERMILLE[c.node]  # the drive applied it
                last_cw[c.node] = cw
                ctrl_send(p.encode_rpdo(c.node, cw, torque, counter))

        # junk on the bus is classified, never decoded into a crash
        drive_bus.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        drive_bus.send(can.Message(arbitration_id=0x182, data=bytes(3), is_extended_id=False))
        kinds = [p.classify_message(m).kind for m in drive_answers(2)]
        assert kinds == [MessageKind.UNKNOWN, MessageKind.BAD_LENGTH]
        del ctrl_received[-2:]

        assert drive.state == {2: S.OPERATION_ENABLED, 3: S.OPERATION_ENABLED}
        assert ctrl_bus.recv(timeout=0.0) is None and drive_bus.recv(timeout=0.0) is None

    assert drive.received == [w for who, w in WIRE if who == "ctrl"]
    assert ctrl_received == [w for who, w in WIRE if who == "drive"]


# --------------------------------------------------------------------------------------------
# The DBC is generated for the configured nodes (python -m rtcore.tools.can_dbc).


def test_shipped_dbc_is_the_generators_output_for_the_shipped_config(tmp_path):
    from rtcore.tools.can_dbc import main

    path = tmp_path / "rtcore.dbc"
    assert main(["--out", str(path)]) == 0
    assert path.read_text() == DBC_PATH.read_text()


def test_generated_dbc_for_other_nodes_describes_their_frames(tmp_path):
    from rtcore.tools.can_dbc import main

    path = tmp_path / "nodes.dbc"
    assert main(["--nodes", "5,9", "--out", str(path)]) == 0
    db = cantools.database.load_file(path, strict=True)
    nodes = (5, 9)
    for m in db.messages:
        c = p.classify(m.frame_id, m.length, nodes)
        assert c.kind not in (MessageKind.UNKNOWN, MessageKind.BAD_LENGTH), m.name
    assert {m.frame_id for m in db.messages} == {
        0x000, 0x080, *(base + n for n in nodes for base in (0x080, 0x180, 0x200, 0x700))}
    _, data = p.encode_tpdo(9, 7, 0x1237, -1000)
    assert db.decode_message(0x189, data)["torque_nm"] == -30.0  # 1000 per mille = 30 N*m
