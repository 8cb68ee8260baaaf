"""Write the DBC of rtcore's CAN frames for the configured drive nodes (``config/rtcore.dbc``).

``python -m rtcore.tools.can_dbc [--config FILE] [--nodes N2,N3] [--out FILE]`` prints (or
writes) a DBC describing exactly the frames of ``drivers/can/protocol.py`` for the node ids of
``bus.node_ids`` (or ``--nodes``), so cantools, SavvyCAN and candump users can decode a capture.
The torque signals (``torque_nm``) decode to N·m: the wire's per mille of each drive's rated
torque 0x6076 times its factor, rated_torque / 1000, from ``bus.drives[i].rated_torque_mnm`` or
else the simulated drive's EDS (30 000 mN·m: 0.03 N·m per bit). The shipped
``config/rtcore.dbc`` is this tool's output for the shipped config; a test holds them equal.
SDO frames (start-up only) are not in the DBC: canopen decodes them with the EDS.

Exit status: 0 written, 2 bad arguments or config.
"""

from __future__ import annotations

import sys

from rtcore.drivers.can.protocol import (
    EMCY_DLC,
    HEARTBEAT_DLC,
    NMT_DLC,
    PERMILLE_MAX,
    PERMILLE_MIN,
    RPDO1_DLC,
    SYNC_COUNTER_MAX,
    SYNC_DLC,
    SYNC_ID,
    TPDO1_DLC,
    EmcyCode,
    NmtCommand,
    NmtState,
    TorqueScale,
    emcy_id,
    heartbeat_id,
    rpdo1_id,
    tpdo1_id,
)
from rtcore.drivers.can.sdo import eds_torque_scale

# The DBC's names for the EMCY codes (the VAL_ table; EmcyCode's own names but SYNC lost).
_EMCY_VALUES = {EmcyCode.SYNC_CONTROLLER: "sync_lost"}


def _num(x: float) -> str:
    return format(x, ".10g")


def _torque(scale: TorqueScale) -> str:
    f = scale.nm_per_bit
    return f"({_num(f)},0) [{_num(PERMILLE_MIN * f)}|{_num(PERMILLE_MAX * f)}] \"Nm\""


def dbc_text(nodes: tuple[int, int], scales: tuple[TorqueScale, TorqueScale]) -> str:
    """The DBC for drive ``nodes`` (joint 2, joint 3) with their torque ``scales``."""
    names = [f"Drive{n}" for n in nodes]
    drives = ",".join(names)
    out = ['VERSION "rtcore 1"', "", "NS_ :", "\tCM_", "\tVAL_", "", "BS_:", "",
           f"BU_: Controller {' '.join(names)}", "", ""]
    out += [f"BO_ 0 NMT: {NMT_DLC} Controller",
            f' SG_ command : 0|8@1+ (1,0) [0|255] "" {drives}',
            f' SG_ node : 8|8@1+ (1,0) [0|127] "" {drives}', "",
            f"BO_ {SYNC_ID} SYNC: {SYNC_DLC} Controller",
            f' SG_ counter : 0|8@1+ (1,0) [1|{SYNC_COUNTER_MAX}] "" {drives}', ""]
    for n, name, scale in zip(nodes, names, scales):
        up = name.upper()
        out += [f"BO_ {emcy_id(n)} {up}_EMCY: {EMCY_DLC} {name}",
                ' SG_ error_code : 0|16@1+ (1,0) [0|65535] "" Controller',
                ' SG_ error_register : 16|8@1+ (1,0) [0|255] "" Controller',
                ' SG_ manufacturer : 24|40@1+ (1,0) [0|1099511627775] "" Controller', "",
                f"BO_ {tpdo1_id(n)} {up}_TPDO1: {TPDO1_DLC} {name}",
                ' SG_ position_counts : 0|32@1- (1,0) [-2147483648|2147483647] "counts" Controller',
                ' SG_ statusword : 32|16@1+ (1,0) [0|65535] "" Controller',
                f" SG_ torque_nm : 48|16@1- {_torque(scale)} Controller", "",
                f"BO_ {rpdo1_id(n)} {up}_RPDO1: {RPDO1_DLC} Controller",
                f' SG_ controlword : 0|16@1+ (1,0) [0|65535] "" {name}',
                f" SG_ torque_nm : 16|16@1- {_torque(scale)} {name}",
                f' SG_ sync_counter : 32|8@1+ (1,0) [0|{SYNC_COUNTER_MAX}] "" {name}', "",
                f"BO_ {heartbeat_id(n)} {up}_HEARTBEAT: {HEARTBEAT_DLC} {name}",
                ' SG_ nmt_state : 0|8@1+ (1,0) [0|127] "" Controller', ""]
    out += ["",
            (f'CM_ "rtcore CAN layout: CiA 301 services and CiA 402 cyclic synchronous torque for drive '
             f'nodes {nodes[0]} and {nodes[1]} (joints 2 and 3). Little-endian. Source of truth in code: '
             'drivers/can/protocol.py; written by python -m rtcore.tools.can_dbc; tests/test_can_protocol.py '
             'checks this file against it.";'),
            'CM_ BU_ Controller "rtcore controller: NMT master, SYNC producer, sends RPDO1";']
    out += [f'CM_ BU_ {name} "joint {j} drive, CANopen node {n}";' for j, n, name in zip((2, 3), nodes, names)]
    out += ['CM_ BO_ 0 "NMT node control (CiA 301); node 0 = all nodes";',
            (f'CM_ BO_ {SYNC_ID} "SYNC with sync counter (CiA 301, overflow value 0x1019 = {SYNC_COUNTER_MAX}); '
             'sent every control cycle. The drives also accept SYNC with 0 data bytes (no counter, 0x1019 = 0, '
             'as canopen SyncProducer sends it); any other length gets EMCY 0x8240";'),
            f'CM_ SG_ {SYNC_ID} counter "1..{SYNC_COUNTER_MAX}, then back to 1; a gap means a lost SYNC";']
    for n, scale in zip(nodes, scales):
        per = (f"per mille of the rated torque 0x6076 ({round(1000 * scale.rated_torque_nm)} mN m) on the "
               f"wire, decoded to Nm (factor {_num(scale.nm_per_bit)})")
        e, t, r, h = emcy_id(n), tpdo1_id(n), rpdo1_id(n), heartbeat_id(n)
        out += [f'CM_ BO_ {e} "EMCY of node {n} (CiA 301); error code 0 = error reset";',
                f'CM_ SG_ {e} error_code "Error code (CiA 301 / CiA 402, e.g. 0x8311 excess torque, 0x8700 SYNC lost)";',
                f'CM_ SG_ {e} error_register "Error register, object 0x1001";',
                f'CM_ SG_ {e} manufacturer "Manufacturer-specific error field, bytes 3..7, opaque";',
                f'CM_ BO_ {t} "TPDO1 of node {n}, synchronous: sent after each SYNC";',
                f'CM_ SG_ {t} position_counts "Position actual value, object 0x6064, encoder counts";',
                f'CM_ SG_ {t} statusword "Statusword, object 0x6041 (CiA 402)";',
                f'CM_ SG_ {t} torque_nm "Torque actual value, object 0x6077: {per}";',
                f'CM_ BO_ {r} "RPDO1 of node {n}: sent by the controller once per SYNC";',
                f'CM_ SG_ {r} controlword "Controlword, object 0x6040 (CiA 402)";',
                f'CM_ SG_ {r} torque_nm "Target torque, object 0x6071: {per}";',
                (f'CM_ SG_ {r} sync_counter "Counter of the SYNC this command answers (object 0x2001); 0 = not '
                 'tied to a SYNC. A drive configured without it (sync_echo: false) takes 4 bytes";'),
                f'CM_ BO_ {h} "Heartbeat of node {n} (CiA 301); also the boot-up message (state 0)";']
    out.append("")
    commands = " ".join(f'{c.value} "{c.name.lower()}"' for c in NmtCommand)
    states = " ".join(f'{s.value} "{s.name.lower()}"' for s in sorted(NmtState, key=int))
    codes = " ".join(f'{c.value} "{_EMCY_VALUES.get(c, c.name.lower())}"'
                     for c in sorted(EmcyCode, key=int))
    out.append(f"VAL_ 0 command {commands} ;")
    for n in nodes:
        out += [f"VAL_ {heartbeat_id(n)} nmt_state {states} ;", f"VAL_ {emcy_id(n)} error_code {codes} ;"]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    from rtcore.cli.args import OneLineParser, node_ids, parse
    from rtcore.config import ConfigError, load_config

    p = OneLineParser(prog="python -m rtcore.tools.can_dbc", description=__doc__.splitlines()[0])
    p.add_argument("--config", metavar="FILE", help="rtcore config: bus.node_ids, bus.drives (default: shipped)")
    p.add_argument("--nodes", type=node_ids, metavar="N2,N3", help="node ids of the joint 2, 3 drives")
    p.add_argument("--out", metavar="FILE", help="write here (default: stdout)")
    args = parse(p, sys.argv[1:] if argv is None else argv)
    if isinstance(args, int):
        return args
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"can_dbc: config error: {exc}", file=sys.stderr)
        return 2
    nodes = args.nodes or cfg.bus.node_ids
    scales = tuple(TorqueScale.from_mnm(d.rated_torque_mnm) if d.rated_torque_mnm else eds_torque_scale()
                   for d in cfg.bus.drives)
    text = dbc_text(tuple(nodes), scales)
    if args.out:
        with open(args.out, "w", encoding="ascii") as f:
            f.write(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
