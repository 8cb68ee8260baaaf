"""The log's channels: topic and metadata names, the ROS 2 message definitions (``ros2msg``)
of every channel and their CDR encoders and decoders.

Every channel is a ROS 2 message in CDR (XCDR1, little endian), the encoding Foxglove decodes
natively (``@foxglove/rosmsg`` + ``@foxglove/rosmsg2-serialization``) and ROS 2's own tools
read from MCAP; docs/logging.md says why it was chosen over protobuf (bytes per cycle, writer
CPU per row, measured by ``python -m rtcore.tools.log_encoding_bench``).

The fixed-size messages (``rtcore_msgs/msg/Cycle``, ``sensor_msgs/msg/JointState`` with fixed
joint names, ``rtcore_msgs/msg/CanFrame``) are encoded and decoded a batch at a time as a numpy
structured array laid out at CDR's offsets (``FixedCdr``); the rare variable-size ones
(``rtcore_msgs/msg/Event``, ``rtcore_msgs/msg/Timing``) by ``mcap_ros2``'s encoder.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np

TOPIC_CYCLE = "/rtcore/cycle"
TOPIC_JOINT_STATES = "/joint_states"
TOPIC_EVENTS = "/rtcore/events"
TOPIC_CAN = "/rtcore/can"
TOPIC_TIMING = "/rtcore/timing"

META_SOFTWARE = "rtcore.software"
META_CONFIG = "rtcore.config"
META_SCENARIO = "rtcore.scenario"
META_LAYOUT = "rtcore.layout"
META_RUN = "rtcore.run"
META_SUMMARY = "rtcore.summary"

JOINT_NAMES = ("joint2", "joint3")

CYCLE_TYPE = "rtcore_msgs/msg/Cycle"
EVENT_TYPE = "rtcore_msgs/msg/Event"
TIMING_TYPE = "rtcore_msgs/msg/Timing"
CAN_TYPE = "rtcore_msgs/msg/CanFrame"
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"

# Log times of a lockstep run: this fixed epoch plus the loop time, so that its log stays
# byte-for-byte reproducible (2020-01-01T00:00:00Z). A wall-clock run's epoch is the
# executive's start in Unix time.
LOCKSTEP_EPOCH_NS = 1_577_836_800_000_000_000

LOG_CHANNEL_DOCS = f"""\
  {TOPIC_CYCLE:<16} cdr ({CYCLE_TYPE}): one message per cycle, every record column (lower-case field names)
  {TOPIC_JOINT_STATES:<16} cdr ({JOINT_STATE_TYPE}): measured q, estimated q', actual torque
  {TOPIC_EVENTS:<16} cdr ({EVENT_TYPE}): run end, safe stops, alarms, mode changes, decisions, drops
  {TOPIC_CAN:<16} cdr ({CAN_TYPE}): raw CAN frames, rx and tx (only when on a bus)
  {TOPIC_TIMING:<16} cdr ({TIMING_TYPE}): per-window wake-up latency, task-time percentiles, overruns
  log times: Unix ns (the run's start + loop time; lockstep runs: 2020-01-01 + loop time)
  metadata: {"rtcore.software, rtcore.config, rtcore.scenario, rtcore.layout, rtcore.run, rtcore.summary"}"""
MCAP_MAGIC = b"\x89MCAP0\r\n"

# ROS 2 field names (rosidl): lower case, digits and single underscores, a letter first, no
# trailing underscore.
ROS2_FIELD_NAME = re.compile(r"^(?!.*__)(?!.*_$)[a-z][a-z0-9_]*$")

# Record columns that hold integers, and their ROS 2 type; every other column is float64.
_INT_TYPES = {"seq": "uint64", "stamp_ns": "int64", "sample_periods": "uint32", "counts2": "int32",
              "counts3": "int32", "clamp_mask": "uint8", "alarm_mask": "uint8", "mode": "uint8",
              "decision": "uint8", "overrun_mask": "uint32", "skipped_mask": "uint32"}


def field_name(column: str) -> str:
    """The Cycle message's field of a record column: the column lower-cased (``E2_rad_s`` ->
    ``e2_rad_s``); the record, rtlog's tables and every other reader keep the column's name."""
    name = column.lower()
    if not ROS2_FIELD_NAME.match(name):
        raise ValueError(f"record column {column!r} has no valid ROS 2 field name ({name!r})")
    return name


def cycle_fields(columns, *, integer_types: bool = True) -> list[tuple[str, str, str]]:
    """(column, field, ROS 2 type) of each record column, in the record's order (every one
    float64 unless ``integer_types``: the log's choice, the other measured against it)."""
    return [(c, field_name(c), _INT_TYPES.get(c, "float64") if integer_types else "float64") for c in columns]


# -- descriptions (the message definitions' comments) --------------------------------------
_UNIT_WORDS = {"rad": "rad", "rad_s": "rad/s", "rad_s2": "rad/s^2", "nm": "N m", "us": "us", "s": "s",
               "ns": "ns"}
_DESCRIPTIONS = {
    "seq": "cycles run before this one (a gap: cycles not recorded, e.g. dropped when the ring was full)",
    "t_s": "loop time k * period",
    "stamp_ns": "the sample's time on the plant's clock (the release it was taken at)",
    "sample_periods": "control periods since the previous sample (more than 1 after skipped releases)",
    "wake_latency_us": "wake-up latency of the cycle",
    "counts2": "joint 2 encoder counts", "counts3": "joint 3 encoder counts",
    "clamp_mask": "bit j-2: joint j torque clamped (Eq. 7)",
    "E2_rad_s": "joint 2 residual E of Eqs. 22-24 [rad/s]",
    "E3_rad_s": "joint 3 residual E of Eqs. 22-24 [rad/s]",
    "Edet2_rad_s": "joint 2 detection statistic Edet (E less its per-row healthy mean, low-passed), "
                   "compared with delta [rad/s]",
    "Edet3_rad_s": "joint 3 detection statistic Edet (E less its per-row healthy mean, low-passed), "
                   "compared with delta [rad/s]",
    "beta_hat2_rad_s2": "joint 2 network output beta_hat (Eq. 20); Eq. 27 applies it as eta once "
                        "reconfigured (mode bit 0) [rad/s^2]",
    "beta_hat3_rad_s2": "joint 3 network output beta_hat (Eq. 20); Eq. 27 applies it as eta once "
                        "reconfigured (mode bit 0) [rad/s^2]",
    "alarm_mask": "bits 0-1: joint 2, 3 |Edet_j| >= delta_j (once armed); bit 2: fault declared (latched)",
    "mode": "supervisor mode: bit 0 reconfigured (Eq. 27), bit 1 replanned, bit 2 work cycle slowed (fallback); "
            "8 safe stop",
    "decision": "the supervisor's last decision: 0 none, 1 trigger, 2 apply reconfiguration, "
                "3 apply replanning, 4 switch, 5 accommodated, 6 failed, 7 slowdown, 8 stop",
    "overrun_mask": "bit i: task i over budget", "skipped_mask": "bit i: task i skipped",
    "compute_us": "sum of this cycle's task times before record",
}


def describe(col: str) -> str:
    if col in _DESCRIPTIONS:
        return _DESCRIPTIONS[col]
    for suffix, unit in sorted(_UNIT_WORDS.items(), key=lambda kv: -len(kv[0])):
        if col.endswith("_" + suffix):
            return f"{col[: -len(suffix) - 1]} [{unit}]"
    return col


# -- ROS 2 message definitions -----------------------------------------------------------------
_SEPARATOR = "=" * 80
HEADER_MSGDEF = f"""{_SEPARATOR}
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
{_SEPARATOR}
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

# sensor_msgs/msg/JointState with its dependencies, as ROS 2 tools embed it (ros2msg).
JOINT_STATE_MSGDEF = """std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
""" + HEADER_MSGDEF


# Fields of the Cycle message past the record's columns, for the viewers' plots (the paper's
# Figs. 4-6: the error against its tolerance band, the torque against its limit): derived by
# the writer from the row and the run's config; readers of the record ignore them. Display
# values, so the error is whole microradians (int32: its noise costs 2 bytes a cycle in the
# file, a float64's 7.5) and the limits float32.
DERIVED_FIELDS = (
    ("e2_urad", "int32", ("joint 2 tracking error q_ref - q, 1 urad steps (q: the true angle where the "
                          "record has it, else the encoder's)")),
    ("e3_urad", "int32", "joint 3 tracking error q_ref - q, 1 urad steps"),
    ("tolerance2_urad", "int32", "joint 2 prescribed tracking tolerance (control.tolerance_rad)"),
    ("tolerance3_urad", "int32", "joint 3 prescribed tracking tolerance"),
    ("tau2_limit_nm", "float32", "joint 2 torque limit of Eq. 7 (control.torque_limit_nm)"),
    ("tau3_limit_nm", "float32", "joint 3 torque limit of Eq. 7"),
)
_DERIVED_FROM = ("q2_ref_rad", "q3_ref_rad", "q2_true_rad", "q3_true_rad", "q2_meas_rad", "q3_meas_rad")


def has_derived_fields(columns) -> bool:
    return all(c in columns for c in _DERIVED_FROM)


def cycle_msgdef(columns, *, integer_types: bool = True, derived: bool = True) -> str:
    """``rtcore_msgs/msg/Cycle`` for a record layout: a header (stamp: the cycle's log time),
    one field per record column, then the ``DERIVED_FIELDS`` (when the layout has their inputs)."""
    lines = ["# One control cycle of rtcore (the per-cycle record, docs/logging.md).",
             "std_msgs/Header header  # stamp: log time (Unix ns of the run's start + t_s)"]
    lines += [f"{t} {f}  # {describe(c)}" for c, f, t in cycle_fields(columns, integer_types=integer_types)]
    if derived and has_derived_fields(columns):
        lines += [f"{t} {f}  # derived: {d}" for f, t, d in DERIVED_FIELDS]
    return "\n".join(lines) + "\n" + HEADER_MSGDEF


EVENT_MSGDEF = """# A discrete event: run end, safe stop, supervisor decision, alarm, dropped records.
std_msgs/Header header  # stamp: log time of the cycle it follows
string kind
uint64 cycle  # the cycle in progress
int64 stamp_ns  # that cycle's sample stamp (the loop's time base)
float64 t_s  # loop time (NaN: not known)
string reason
string fields_json  # every other field of the event, one JSON object
""" + HEADER_MSGDEF

TIMING_MSGDEF = f"""# Loop timing over one window (us): wake-up latency, per-task time, overruns, drops.
std_msgs/Header header
float64 t_s  # loop time of the window's first cycle
float64 window_s
uint32 cycles
rtcore_msgs/Percentiles wake_latency_us
rtcore_msgs/TaskTiming[] tasks
uint32 overrun_cycles
uint32 missing_records
{_SEPARATOR}
MSG: rtcore_msgs/Percentiles
float64 median  # NaN: nothing measured
float64 p99
float64 max
{_SEPARATOR}
MSG: rtcore_msgs/TaskTiming
string name
rtcore_msgs/Percentiles time_us
uint32 overruns
""" + HEADER_MSGDEF

CAN_MSGDEF = """# One raw CAN frame as seen (rx) or sent (tx) by the controller.
std_msgs/Header header  # stamp: the frame's time in Unix ns (the run's time base)
int64 stamp_ns  # as the backend stamped it (the loop's time base)
uint64 cycle  # cycles recorded before it
uint32 id
bool extended
bool rx  # true: received, false: sent
bool error
bool remote
uint8 dlc
uint8[8] data  # the first dlc bytes are the frame's
""" + HEADER_MSGDEF


# -- fixed-size CDR messages, a batch at a time --------------------------------------------------
_NUMPY = {"bool": "u1", "uint8": "u1", "int8": "i1", "uint16": "<u2", "int16": "<i2", "uint32": "<u4",
          "int32": "<i4", "float32": "<f4", "uint64": "<u8", "int64": "<i8", "float64": "<f8"}
_ENCAPSULATION = b"\x00\x01\x00\x00"      # CDR, little endian
_EMPTY_STRING = b"\x01\x00\x00\x00\x00"   # a string's length (1, with its NUL) and the NUL
_HEADER_ITEMS = (("stamp_sec", "int32"), ("stamp_nanosec", "uint32"), ("const", 4, _EMPTY_STRING))


class FixedCdr:
    """A ROS 2 message of fixed size in CDR (XCDR1, little endian) as a numpy structured dtype at
    CDR's offsets: primitive fields (``(name, type)`` or ``(name, type, count)`` for a fixed
    array) and constant bytes (``("const", alignment, bytes)``: an empty string, a sequence's
    length, a fixed joint name). Offsets align to each primitive's size, counted from after the
    4-byte encapsulation header; padding is zero.

    ``packer(sources)`` encodes a batch in one numpy gather: each field element takes the low
    bytes of one 8-byte column of a staging array (float64, or int64 in two's complement, whose
    low 4 bytes are the int32 / uint32 of an in-range value)."""

    def __init__(self, items):
        names, formats, offsets, consts = [], [], [], []
        self.elements: dict[str, list[tuple[int, int]]] = {}     # field -> [(offset, width)]
        off = 0
        for item in items:
            if item[0] == "const":
                _, align, data = item
                off += -off % align
                consts.append((4 + off, data))
                off += len(data)
                continue
            name, typ = item[0], item[1]
            count = item[2] if len(item) > 2 else 1
            dt = np.dtype(_NUMPY[typ])
            off += -off % dt.itemsize
            names.append(name)
            formats.append((dt, (count,)) if count > 1 else dt)
            offsets.append(4 + off)
            self.elements[name] = [(4 + off + j * dt.itemsize, dt.itemsize) for j in range(count)]
            off += dt.itemsize * count
        self.size = 4 + off
        self.dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": self.size})
        template = bytearray(self.size)
        template[:4] = _ENCAPSULATION
        for o, data in consts:
            template[o:o + len(data)] = data
        self.template = np.frombuffer(bytes(template), np.uint8)

    def packer(self, sources: dict):
        """``pack(staging) -> [bytes]``: ``staging`` (n, m) float64 or int64, C order; ``sources``:
        field -> staging column (every element from it), or -> [(column, byte), ...] per element
        (a uint8[8] from the bytes of one 8-byte column)."""
        dst, src = [], []
        for name, elems in self.elements.items():
            spec = sources[name]
            spec = [(spec, 0)] * len(elems) if isinstance(spec, int) else spec
            for (o, w), (col, byte) in zip(elems, spec, strict=True):
                dst += range(o, o + w)
                src += range(8 * col + byte, 8 * col + byte + w)
        dst_ix, src_ix = np.array(dst), np.array(src)
        template, size = self.template, self.size

        def pack(staging: np.ndarray) -> list[bytes]:
            n = len(staging)
            if n == 0:
                return []
            out = np.tile(template, (n, 1))
            out[:, dst_ix] = staging.view(np.uint8).reshape(n, -1)[:, src_ix]
            buf = out.tobytes()
            return [buf[i:i + size] for i in range(0, n * size, size)]
        return pack

    def decode(self, datas) -> np.ndarray:
        """The messages (each ``size`` bytes) as one structured array; ValueError otherwise."""
        datas = list(datas)
        bad = next((len(d) for d in datas if len(d) != self.size), None)
        if bad is not None:
            raise ValueError(f"a message of {bad} bytes where the schema's is {self.size}")
        return np.frombuffer(b"".join(datas), self.dtype)


_STAMP_SOURCES = ("stamp_sec", "stamp_nanosec")


def stamp_columns(log_ns) -> np.ndarray:
    """(n, 2) int64: a header stamp's sec and nanosec of each log time (Unix ns)."""
    sec, nsec = np.divmod(np.asarray(log_ns, dtype=np.int64), 1_000_000_000)
    return np.stack([sec, nsec], axis=1)


class CycleCdr:
    """``rtcore_msgs/msg/Cycle`` of a record layout, and ``sensor_msgs/msg/JointState`` from the
    same rows: ``encode(rows, log_ns)`` -> (cycle messages, joint-state messages or None), rows
    (n, width) float64 in ``columns`` order, log_ns (n,) int64; ``decode`` back to rows. Float
    columns go bit for bit (NaN and +-inf included); integer columns carry the loop's integers
    (a non-finite value there is written as 0)."""

    JOINT_COLUMNS = (("q2_meas_rad", "q3_meas_rad"), ("qd2_est_rad_s", "qd3_est_rad_s"),
                     ("tau2_actual_nm", "tau3_actual_nm"))

    def __init__(self, columns, *, joint_states: bool = True, integer_types: bool = True, derived: bool = True,
                 tolerance_rad=(math.nan, math.nan), torque_limit_nm=(math.nan, math.nan)):
        self.columns = tuple(columns)
        self.fields = cycle_fields(self.columns, integer_types=integer_types)
        self.msgdef = cycle_msgdef(self.columns, integer_types=integer_types, derived=derived)
        ix = {c: i for i, c in enumerate(self.columns)}
        self._derive = [ix[c] for c in _DERIVED_FROM] if derived and has_derived_fields(self.columns) else None
        tol = np.nan_to_num(np.asarray(tolerance_rad, dtype=np.float64) * 1e6)
        self._tolerance_urad = np.rint(tol).astype(np.int64)
        self._limits_f32 = np.asarray(torque_limit_nm, dtype=np.float32).view(np.uint32).astype(np.int64)
        derived = [(f, t) for f, t, _ in DERIVED_FIELDS] if self._derive is not None else []
        self.cdr = FixedCdr((*_HEADER_ITEMS, *((f, t) for _, f, t in self.fields), *derived))
        w = len(self.columns)
        self._ints = np.array([i for i, (_, _, t) in enumerate(self.fields) if t != "float64"], dtype=np.intp)
        # Staging columns: the row's values, the derived fields, the integer columns as int64,
        # then the stamp's sec and nanosec.
        self._w = w + len(derived)
        int_col = {int(i): self._w + j for j, i in enumerate(self._ints)}
        src = {f: int_col.get(i, i) for i, (_, f, _) in enumerate(self.fields)}
        src.update({f: w + j for j, (f, _) in enumerate(derived)})
        src.update({s: self._w + len(self._ints) + j for j, s in enumerate(_STAMP_SOURCES)})
        self._pack = self.cdr.packer(src)
        self._pack_joints = None
        ix = {c: i for i, c in enumerate(self.columns)}
        if joint_states and all(c in ix for pair in self.JOINT_COLUMNS for c in pair):
            js = JointStateCdr()
            jsrc = {fld: [(ix[c], 0) for c in pair] for fld, pair in zip(("position", "velocity", "effort"),
                                                                        self.JOINT_COLUMNS)}
            jsrc.update({s: src[s] for s in _STAMP_SOURCES})
            self._pack_joints = js.cdr.packer(jsrc)

    def encode(self, rows: np.ndarray, log_ns, joint_rows=None):
        """(cycle messages, joint-state messages of the rows ``joint_rows`` selects (a boolean
        mask; None: every row) or None without joint states)."""
        n, w = rows.shape
        staging = np.empty((n, self._w + len(self._ints) + 2), np.float64)
        staging[:, :w] = rows
        if self._derive is not None:
            r2, r3, t2, t3, m2, m3 = (rows[:, i] for i in self._derive)
            d = staging[:, w:self._w].view(np.int64)
            e = np.stack([r2 - np.where(np.isfinite(t2), t2, m2), r3 - np.where(np.isfinite(t3), t3, m3)], axis=1)
            d[:, :2] = np.rint(np.nan_to_num(e * 1e6, nan=0.0, posinf=2**31 - 1, neginf=-(2**31))).clip(-(2**31), 2**31 - 1)
            d[:, 2:4] = self._tolerance_urad
            # A float32's bits in the low 4 bytes of its 8-byte staging column (FixedCdr.packer).
            d[:, 4:] = self._limits_f32
        ints = staging[:, self._w:].view(np.int64)
        vals = rows[:, self._ints]
        ints[:, :len(self._ints)] = np.where(np.isfinite(vals), vals, 0.0)
        ints[:, len(self._ints):] = stamp_columns(log_ns)
        if self._pack_joints is None:
            return self._pack(staging), None
        return self._pack(staging), self._pack_joints(staging if joint_rows is None else staging[joint_rows])

    def decode(self, datas) -> np.ndarray:
        arr = self.cdr.decode(datas)
        out = np.empty((len(arr), len(self.fields)), np.float64)
        for i, (_, f, _) in enumerate(self.fields):
            out[:, i] = arr[f]
        return out


class JointStateCdr:
    """``sensor_msgs/msg/JointState`` of fixed joint names (``JOINT_NAMES``) in CDR."""

    def __init__(self, names=JOINT_NAMES):
        items = [*_HEADER_ITEMS, ("const", 4, len(names).to_bytes(4, "little"))]
        for n in names:
            b = n.encode() + b"\0"
            items.append(("const", 4, len(b).to_bytes(4, "little") + b))
        for fld in ("position", "velocity", "effort"):
            items += [("const", 4, len(names).to_bytes(4, "little")), (fld, "float64", len(names))]
        self.cdr = FixedCdr(items)


CAN_CDR = FixedCdr((*_HEADER_ITEMS, ("stamp_ns", "int64"), ("cycle", "uint64"), ("id", "uint32"),
                    ("extended", "bool"), ("rx", "bool"), ("error", "bool"), ("remote", "bool"),
                    ("dlc", "uint8"), ("data", "uint8", 8)))


_CAN_PACK = CAN_CDR.packer({"stamp_sec": 0, "stamp_nanosec": 1, "stamp_ns": 2, "cycle": 3, "id": 4,
                            "extended": 5, "rx": 6, "error": 7, "remote": 8, "dlc": 9,
                            "data": [(10, j) for j in range(8)]})


def encode_frames(frames: np.ndarray, log_ns) -> list[bytes]:
    """``rtcore_msgs/msg/CanFrame`` of the recorder's frame items (rtcore.log.ring.FRAME_DTYPE)."""
    from rtcore.log.ring import FRAME_ERROR, FRAME_EXTENDED, FRAME_REMOTE, FRAME_RX

    staging = np.empty((len(frames), 11), np.int64)
    staging[:, :2] = stamp_columns(log_ns)
    flags = frames["flags"].astype(np.int64)
    staging[:, 2], staging[:, 3], staging[:, 4], staging[:, 9] = \
        frames["stamp_ns"], frames["after_row"], frames["id"], frames["dlc"]
    for col, bit in ((5, FRAME_EXTENDED), (6, FRAME_RX), (7, FRAME_ERROR), (8, FRAME_REMOTE)):
        staging[:, col] = (flags & bit) != 0
    staging[:, 10] = frames["data"].astype(np.uint64).view(np.int64)
    return _CAN_PACK(staging)


def decode_frames(datas) -> list[dict]:
    """The CanFrame messages as dicts: stamp (log time, Unix ns), stamp_ns, cycle, id, extended,
    rx, error, remote, dlc and data (the dlc bytes)."""
    arr = CAN_CDR.decode(datas)
    out = []
    for r in arr.tolist():
        sec, nsec, stamp_ns, cycle, can_id, ext, rx, err, rtr, dlc, data = r
        out.append({"log_time_ns": sec * 1_000_000_000 + nsec, "stamp_ns": stamp_ns, "cycle": cycle,
                    "id": can_id, "extended": bool(ext), "rx": bool(rx), "error": bool(err),
                    "remote": bool(rtr), "dlc": dlc, "data": bytes(data[:min(dlc, 8)])})
    return out


# -- the variable-size messages: mcap_ros2's encoder ---------------------------------------------
_ENCODERS: dict = {}
_DECODERS: dict = {}


def ros2_encoder(type_name: str, msgdef: str):
    """``encode(dict) -> bytes`` for a ROS 2 message (mcap_ros2)."""
    if type_name not in _ENCODERS:
        from mcap_ros2._dynamic import serialize_dynamic

        _ENCODERS[type_name] = serialize_dynamic(type_name, msgdef)[type_name]
    return _ENCODERS[type_name]


def ros2_decoder(type_name: str, msgdef: str):
    """``decode(bytes) -> message object`` for a ROS 2 message (mcap_ros2)."""
    key = (type_name, msgdef)
    if key not in _DECODERS:
        from mcap_ros2._dynamic import generate_dynamic

        _DECODERS[key] = generate_dynamic(type_name, msgdef)[type_name]
    return _DECODERS[key]


def _header(log_ns: int) -> dict:
    sec, nsec = divmod(int(log_ns), 1_000_000_000)
    return {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": ""}


_EVENT_OWN = ("kind", "cycle", "stamp_ns", "t_s", "reason")


def encode_event(ev: dict, log_ns: int) -> bytes:
    """An event (``kind``, ``cycle``, ``stamp_ns``, optional ``t_s`` and ``reason``, any other
    JSON-able fields) as ``rtcore_msgs/msg/Event``."""
    t = ev.get("t_s")
    rest = {k: v for k, v in ev.items() if k not in _EVENT_OWN}
    return ros2_encoder(EVENT_TYPE, EVENT_MSGDEF)({
        "header": _header(log_ns), "kind": str(ev.get("kind", "")), "cycle": max(int(ev.get("cycle", 0)), 0),
        "stamp_ns": int(ev.get("stamp_ns", 0)), "t_s": math.nan if t is None else float(t),
        "reason": str(ev.get("reason", "") or ""), "fields_json": json.dumps(rest, sort_keys=False)})


def decode_event(data: bytes, msgdef: str = EVENT_MSGDEF) -> dict:
    """An Event message back as the event dict the recorder was given (plus cycle, stamp_ns, t_s)."""
    m = ros2_decoder(EVENT_TYPE, msgdef)(data)
    ev = {"kind": m.kind, **json.loads(m.fields_json or "{}")}
    if m.reason:
        ev["reason"] = m.reason
    ev.update(cycle=m.cycle, stamp_ns=m.stamp_ns, t_s=None if math.isnan(m.t_s) else m.t_s)
    return ev


def _percentiles(p: dict | None) -> dict:
    p = p or {}
    return {k: math.nan if p.get(k) is None else float(p[k]) for k in ("median", "p99", "max")}


def encode_timing(win: dict, log_ns: int) -> bytes:
    """A timing window (``t_s``, ``window_s``, ``cycles``, ``wake_latency_us`` and per-task
    ``tasks`` percentiles, ``overruns`` by task, ``overrun_cycles``, ``missing_records``)."""
    overruns = win.get("overruns", {})
    return ros2_encoder(TIMING_TYPE, TIMING_MSGDEF)({
        "header": _header(log_ns), "t_s": float(win["t_s"]), "window_s": float(win["window_s"]),
        "cycles": int(win["cycles"]), "wake_latency_us": _percentiles(win.get("wake_latency_us")),
        "tasks": [{"name": t, "time_us": _percentiles(p), "overruns": int(overruns.get(t, 0))}
                  for t, p in win.get("tasks", {}).items()],
        "overrun_cycles": int(win.get("overrun_cycles", 0)), "missing_records": int(win.get("missing_records", 0))})


def ros2_to_plain(obj):
    """A decoded mcap_ros2 message as dicts, lists and numbers (NaN as None)."""
    if isinstance(obj, (list, tuple)):
        return [ros2_to_plain(x) for x in obj]
    if isinstance(obj, (bytes, bytearray)):
        return list(obj)
    slots = getattr(obj, "__slots__", None)
    if slots:
        return {s: ros2_to_plain(getattr(obj, s)) for s in slots}
    if isinstance(obj, float) and math.isnan(obj):
        return None
    return obj
