"""Benchmark: the controller's per-cycle bus cost (HAL read + write) on python-can's virtual bus.

    .venv/bin/python -m rtcore.tools.can_bus_bench [--cycles N] [--json]

Times ``read()`` + ``write()`` of one control cycle, per cycle (perf_counter_ns, rtcore's
Histogram), in three set-ups, lockstep, in one thread, collector off as in ``rtcore run``:

can-echo  the ``can`` backend against a minimal drive peer that answers every SYNC with two
          pre-encoded TPDOs (no physics): the bus path alone (SYNC out, two TPDOs in, two
          RPDOs out, python-can's virtual bus with its per-receiver message copy, the codec,
          the controller's frame handling), and the peer's receive loop.
can-mem   the ``can`` backend on an in-memory bus that answers the same way without
          python-can's virtual interface (no copies, no queues, no peer): the controller's own
          share (frame building and handling, codec, state checks).
can-sim   the ``can`` backend against the drive emulation (rtcore.sim_plant.drive) around the plant:
          what ``rtcore sim --backend can`` pays per cycle.
sim       the in-process ``sim`` backend: the plant's physics alone, for comparison.

The commands are a fixed sinusoidal torque pattern (no controller in the loop), so the three
differ only in the HAL. Progress on stderr; figures (us) on stdout.
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
import uuid

import can
from rtcore.drivers.base import Command, create_backend
from rtcore.drivers.can import cia402
from rtcore.drivers.can import protocol as p
from rtcore.drivers.can.backend import CanJointIO
from rtcore.drivers.can.cia402 import DriveState as S
from rtcore.sim_plant.drive import in_process_can_backend

from rtcore import jsonout
from rtcore.cli.wiring import build_plant, load_scenario, nominal_model, rad_per_count
from rtcore.config import load_config
from rtcore.runtime.timing import Histogram


class EchoDrives:
    """Two drive nodes reduced to their answers: boot-up, then a TPDO pair on every SYNC
    (SWITCHED_ON until the first ENABLE_OPERATION, then OPERATION_ENABLED)."""

    def __init__(self, bus: can.BusABC, nodes=(2, 3)):
        self.bus = bus
        self.nodes = nodes
        self.now_s = 0.0
        self.enabled = False
        self._tpdo = {}
        for enabled in (False, True):
            sw = cia402.statusword_for(S.OPERATION_ENABLED if enabled else S.SWITCHED_ON)
            self._tpdo[enabled] = [
                can.Message(arbitration_id=p.tpdo1_id(n), data=p.encode_tpdo(n, 1000 * n, sw, 0)[1],
                            is_extended_id=False) for n in nodes]
        for n in nodes:
            self.bus.send(can.Message(arbitration_id=p.heartbeat_id(n), data=b"\x00",
                                      is_extended_id=False))

    def pump(self) -> None:
        while (msg := self.bus.recv(0.0)) is not None:
            cob = msg.arbitration_id
            if cob == p.SYNC_ID:
                for m in self._tpdo[self.enabled]:
                    self.bus.send(m)
            elif not self.enabled and cob in (p.rpdo1_id(self.nodes[0]), p.rpdo1_id(self.nodes[1])):
                self.enabled = msg.data[0] == p.Command.ENABLE_OPERATION

    def idle(self, dt_s: float) -> None:
        self.pump()
        self.now_s += dt_s

    def truth(self):
        return self.now_s, (0.0, 0.0), (0.0, 0.0)

    def close(self) -> None:
        self.bus.shutdown()


class EchoBus(can.BusABC):
    """An in-memory bus with the EchoDrives answers built in: send(SYNC) queues the TPDOs."""

    def __init__(self, nodes=(2, 3)):
        super().__init__(channel="echo")
        self.channel_info = "in-memory echo bus"
        self._rx: list[can.Message] = [
            can.Message(arbitration_id=p.heartbeat_id(n), data=b"\x00", is_extended_id=False)
            for n in nodes]
        self.nodes = nodes
        self.enabled = False
        self._tpdo = {e: [can.Message(arbitration_id=p.tpdo1_id(n), is_extended_id=False, data=p.encode_tpdo(
            n, 1000 * n, cia402.statusword_for(S.OPERATION_ENABLED if e else S.SWITCHED_ON), 0)[1])
            for n in nodes] for e in (False, True)}

    def send(self, msg, timeout=None):
        cob = msg.arbitration_id
        if cob == p.SYNC_ID:
            self._rx.extend(self._tpdo[self.enabled])
        elif not self.enabled and cob in (p.rpdo1_id(self.nodes[0]), p.rpdo1_id(self.nodes[1])):
            self.enabled = msg.data[0] == p.Command.ENABLE_OPERATION

    def _recv_internal(self, timeout):
        return (self._rx.pop(0), True) if self._rx else (None, True)


def _hal(kind: str, cfg):
    model = nominal_model(cfg)
    plant = build_plant(cfg, load_scenario("nominal"), model)
    limits = cfg.control.torque_limit_nm
    if kind == "sim":
        return create_backend("sim", plant=plant, torque_limit_nm=limits)
    if kind == "can-sim":
        return in_process_can_backend(cfg=cfg, plant=plant, rad_per_count=rad_per_count(cfg, model), torque_limit_nm=limits)
    if kind == "can-mem":
        return CanJointIO(EchoBus(cfg.bus.node_ids), cfg.bus, rate_hz=cfg.timing.rate_hz,
                          torque_limit_nm=limits, rad_per_count=rad_per_count(cfg, model), configure=False)
    channel = f"bench-{uuid.uuid4().hex}"
    ctrl = can.Bus(interface="virtual", channel=channel)
    peer = EchoDrives(can.Bus(interface="virtual", channel=channel), cfg.bus.node_ids)
    return CanJointIO(ctrl, cfg.bus, rate_hz=cfg.timing.rate_hz, torque_limit_nm=limits,
                      rad_per_count=rad_per_count(cfg, model), drives=peer, configure=False)


def measure(kind: str, cfg, cycles: int) -> dict:
    hal = _hal(kind, cfg)
    h = Histogram()
    clock = time.perf_counter_ns
    with hal:
        gc.collect()
        gc.disable()
        try:
            for k in range(cycles):
                tau = (20.0 * math.sin(k * 1e-3), 5.0 * math.cos(k * 1.3e-3))
                t0 = clock()
                hal.read()
                hal.write(Command(tau))
                h.add((clock() - t0) / 1000.0)
        finally:
            gc.enable()
    return h.summary().as_dict()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m rtcore.tools.can_bus_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=20_000, help="cycles per set-up (default 20000)")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)
    cfg = load_config()
    out = {}
    for kind in ("can-echo", "can-mem", "can-sim", "sim"):
        print(f"can_bus_bench: {kind}, {args.cycles} cycles ...", file=sys.stderr, flush=True)
        out[kind] = measure(kind, cfg, args.cycles)
    if args.json:
        print(jsonout.dumps(out, indent=2))
    else:
        print("read + write per cycle, us     median      p99     p999      max")
        for kind, s in out.items():
            print(f"  {kind:<12}{s['median']:19.1f}{s['p99']:9.1f}{s['p999']:9.1f}{s['max']:9.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
