"""The log's channels: topic and metadata names, the JSON Schemas of the JSON channels,
the /rtcore/cycle row encoder and the ROS 2 JointState CDR encoder.
"""

from __future__ import annotations

import json
import struct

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

LOG_CHANNEL_DOCS = f"""\
  {TOPIC_CYCLE:<16} json (JSON Schema rtcore.Cycle): one message per cycle, every record column by name
  {TOPIC_JOINT_STATES:<16} cdr (ros2msg sensor_msgs/msg/JointState): measured q, estimated q', actual torque
  {TOPIC_EVENTS:<16} json (rtcore.Event): run start/end, safe stops, alarms, mode changes, decisions, drops
  {TOPIC_CAN:<16} json (rtcore.CanFrame): raw CAN frames, rx and tx (only when on a bus)
  {TOPIC_TIMING:<16} json (rtcore.Timing): per-window wake-up latency, task-time percentiles, overruns
  metadata: {"rtcore.software, rtcore.config, rtcore.scenario, rtcore.layout, rtcore.run, rtcore.summary"}"""
MCAP_MAGIC = b"\x89MCAP0\r\n"

# Column names that hold integers (counts, masks, enums); every other column is a float.
_INT_COLUMNS = {"seq", "stamp_ns", "sample_periods", "mode", "decision"}


def is_integer_column(name: str) -> bool:
    return name in _INT_COLUMNS or name.startswith("counts") or name.endswith("_mask")


def cycle_json_encoder(columns, int_columns):
    """``encode(row) -> bytes`` of one /rtcore/cycle message: the bytes of
    ``json.dumps(dict(zip(columns, values)))`` with NaN and +-inf as null and the integer
    columns as ints, from one format string built here: about half the time of building the
    dict and dumping it; the float reprs are most of what remains (json writes floats with
    ``float.__repr__`` too). ``row``: the column values as Python floats."""
    fmt = "{" + ", ".join(json.dumps(c).replace("%", "%%") + ": %s" for c in columns) + "}"
    flags = tuple(bool(i) for i in int_columns)

    def encode(row) -> bytes:
        # v - v is 0.0 for a finite float and NaN for NaN and +-inf: one test, and the row of
        # a non-finite torque (the cycle that stops safely) is still strict JSON.
        return (fmt % tuple(["null" if v - v != 0.0 else (str(int(v)) if i else repr(v))
                             for v, i in zip(row, flags)])).encode()
    return encode




# -- schemas ----------------------------------------------------------------------------------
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
    "Edet2_rad_s": "joint 2 detection statistic Edet (E less its per-row healthy mean where one was "
                   "learned, low-passed), compared with delta [rad/s]",
    "Edet3_rad_s": "joint 3 detection statistic Edet (E less its per-row healthy mean where one was "
                   "learned, low-passed), compared with delta [rad/s]",
    "beta_hat2_rad_s2": "joint 2 network output beta_hat (Eq. 20), recorded every cycle; Eq. 27 applies "
                        "it as eta once reconfigured (mode bit 0) [rad/s^2]",
    "beta_hat3_rad_s2": "joint 3 network output beta_hat (Eq. 20), recorded every cycle; Eq. 27 applies "
                        "it as eta once reconfigured (mode bit 0) [rad/s^2]",
    "alarm_mask": "bits 0-1: joint 2, 3 detection statistic |Edet_j| >= delta_j (always 0 until the "
                  "estimator is armed); bit 2: fault declared (the alarm, latched)",
    "mode": "supervisor mode: 0 nominal, 1 reconfigured (Eq. 27 in force), 2 replanned (a replanned "
            "trajectory in use), 3 both, 8 safe stop",
    "decision": "the supervisor's last decision: 0 none, 1 trigger, 2 apply reconfiguration, "
                "3 apply replanning, 4 switch, 5 accommodated, 6 failed",
    "overrun_mask": "bit i: task i over budget", "skipped_mask": "bit i: task i skipped",
    "compute_us": "sum of this cycle's task times before record (read, estimate, detect, supervise, "
                  "control, write; 0 for a task that did not run this cycle)",
}


def _describe(col: str) -> str:
    if col in _DESCRIPTIONS:
        return _DESCRIPTIONS[col]
    for suffix, unit in sorted(_UNIT_WORDS.items(), key=lambda kv: -len(kv[0])):
        if col.endswith("_" + suffix):
            return f"{col[: -len(suffix) - 1]} [{unit}]"
    return col


def cycle_json_schema(columns) -> dict:
    """JSON Schema (draft 2020-12) of a ``/rtcore/cycle`` message: one property per column."""
    props = {}
    for c in columns:
        t = "integer" if is_integer_column(c) else "number"
        props[c] = {"type": [t, "null"], "description": _describe(c)}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "rtcore.Cycle",
            "description": "One control cycle of rtcore (the per-cycle record); null = not available (NaN).",
            "type": "object", "properties": props, "required": list(columns), "additionalProperties": False}


EVENT_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "rtcore.Event",
    "description": "A discrete event: run start/end, safe stop, supervisor decision, alarm, dropped records.",
    "type": "object",
    "properties": {"kind": {"type": "string"}, "cycle": {"type": "integer", "description": "cycle in progress"},
                   "stamp_ns": {"type": "integer"}, "t_s": {"type": ["number", "null"]},
                   "reason": {"type": "string"}},
    "required": ["kind", "cycle", "stamp_ns"], "additionalProperties": True,
}

CAN_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "rtcore.CanFrame",
    "description": "One raw CAN frame as seen (rx) or sent (tx) by the controller.",
    "type": "object",
    "properties": {"stamp_ns": {"type": "integer"}, "cycle": {"type": "integer"},
                   "id": {"type": "integer", "minimum": 0}, "extended": {"type": "boolean"},
                   "dlc": {"type": "integer", "minimum": 0, "maximum": 8},
                   "data": {"type": "string", "pattern": "^([0-9a-f]{2})*$", "description": "hex bytes"},
                   "direction": {"enum": ["rx", "tx"]}, "error": {"type": "boolean"},
                   "remote": {"type": "boolean"}},
    "required": ["stamp_ns", "cycle", "id", "extended", "dlc", "data", "direction"], "additionalProperties": False,
}

_PCTL = {"type": "object", "properties": {k: {"type": ["number", "null"]} for k in ("median", "p99", "max")}}
TIMING_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "rtcore.Timing",
    "description": "Loop timing over one window (us): wake-up latency, per-task time, overruns, drops.",
    "type": "object",
    "properties": {"t_s": {"type": "number"}, "window_s": {"type": "number"}, "cycles": {"type": "integer"},
                   "wake_latency_us": _PCTL, "tasks": {"type": "object", "additionalProperties": _PCTL},
                   "overruns": {"type": "object", "additionalProperties": {"type": "integer"}},
                   "overrun_cycles": {"type": "integer"}, "missing_records": {"type": "integer"}},
    "required": ["t_s", "window_s", "cycles", "wake_latency_us", "tasks", "overruns"],
}

# sensor_msgs/msg/JointState with its dependencies, as ROS 2 tools embed it (ros2msg).
JOINT_STATE_MSGDEF = """std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


class JointStateCdr:
    """CDR (little endian, XCDR1) encoding of sensor_msgs/JointState for fixed joint names."""

    def __init__(self, names=JOINT_NAMES, frame_id: str = ""):
        fmt = ["<4s", "i", "I"]          # encapsulation header, stamp
        off = 8

        def align(n):
            nonlocal off
            pad = (-off) % n
            if pad:
                fmt.append(f"{pad}x")
                off += pad

        def string(s):
            nonlocal off
            align(4)
            b = s.encode() + b"\0"
            fmt.append(f"I{len(b)}s")
            off += 4 + len(b)
            return [len(b), b]

        consts = [b"\x00\x01\x00\x00"]
        off = 8
        consts_after = string(frame_id)
        align(4)
        fmt.append("I")
        off += 4
        consts_after.append(len(names))
        for n in names:
            consts_after += string(n)
        self._n = len(names)
        for _ in range(3):              # position, velocity, effort
            align(4)
            fmt.append("I")
            off += 4
            align(8)
            fmt.append(f"{self._n}d")
            off += 8 * self._n
        self._struct = struct.Struct("".join(fmt))
        self._head = consts
        self._names = tuple(consts_after)

    def encode(self, stamp_ns: int, position, velocity, effort) -> bytes:
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        n = self._n
        return self._struct.pack(self._head[0], sec, nsec, *self._names, n, *position, n, *velocity, n, *effort)




