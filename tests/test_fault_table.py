"""rtcore.tools.fault_table: its feasibility oracle and its verdict (the table itself is a
10-minute run: docs/results.md)."""

import dataclasses

import pytest
from rtcore.sim_plant.faults import FaultKind, FaultSpec
from rtcore.tools import fault_table

from rtcore.cli.wiring import load_scenario, nominal_model
from rtcore.config import load_config


@pytest.fixture(scope="module")
def world():
    cfg = load_config(None)
    return cfg, load_scenario("paper-fault"), nominal_model(cfg)


@pytest.mark.parametrize("scale,expected", [(0.6, True), (0.5, False)])
def test_a_derated_drive_is_absorbable_only_if_it_holds_the_arm_still(world, scale, expected):
    # Joint 2 needs 45.5 N m at the path's start (gravity 31.9 + Coulomb 13.6 N m, with the
    # scenario's 5 % friction error): 54 N m (60 %) holds it, 45 N m (50 %) does not.
    cfg, sc, model = world
    sc = dataclasses.replace(sc, faults=(FaultSpec(FaultKind.TORQUE_DERATING, time_s=4.0, scale=scale, joint=2),))
    assert fault_table.absorbable(cfg, sc, model) is expected


def test_a_heavy_payload_is_absorbable_and_an_impossible_one_is_not(world):
    cfg, sc, model = world
    light = dataclasses.replace(sc, faults=(FaultSpec(FaultKind.PAYLOAD, time_s=4.0, scale=5.0),))
    heavy = dataclasses.replace(sc, faults=(FaultSpec(FaultKind.PAYLOAD, time_s=4.0, scale=40.0),))
    assert fault_table.absorbable(cfg, light, model)
    assert not fault_table.absorbable(cfg, heavy, model)


def test_the_verdict_holds_absorbable_faults_inside_and_the_others_stopped():
    def run(outcome, inside, acc=True):
        return {"priority": "auto", "accommodation": acc, "outcome": outcome, "inside_at_end": inside}
    rows = [{"case": "a", "absorbable": True, "runs": [run("degraded", True), run("not_accommodated", False, False)]},
            {"case": "b", "absorbable": True, "runs": [run("stopped", True)]},
            {"case": "c", "absorbable": False, "runs": [run("stopped", True)]},
            {"case": "d", "absorbable": False, "runs": [run("accommodated", True)]},
            {"case": "e", "absorbable": True, "runs": [run("accommodated", False)]}]
    v = fault_table.verdict(rows)
    assert v["as_required"] == 2
    assert v["not"] == ["b [auto]: stopped", "d [auto]: accommodated", "e [auto]: accommodated"]


def test_the_table_covers_the_kinds_times_and_pairs():
    kinds = fault_table.kinds()
    assert len(kinds) == 25
    assert {f.kind for (f,) in kinds} == set(FaultKind)
    others = fault_table.others(4.362)
    times = {f.time_s for case in others for f in case}
    assert {2.0, 4.362, 4.0} <= times
    assert any(len(case) == 2 for case in others)
