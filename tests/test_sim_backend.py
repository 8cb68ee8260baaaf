"""The in-process ``sim`` backend: the period's physics between cycles changes no result, and
under a wall clock a read integrates the periods that really passed."""

import numpy as np
import pytest
from rtcore.drivers.base import Command
from rtcore.drivers.sim import SimJointIO

from rtcore.cli.wiring import build_plant, load_scenario, nominal_model, run_sim
from rtcore.runtime.clock import FakeClock

LIMITS = (90.0, 90.0)


def _rows(run):
    cols = run.loop.layout.columns
    # Leave out what depends on the machine (the task times and the masks made from them).
    keep = [i for i, n in enumerate(cols)
            if not n.endswith("_us") and n not in ("overrun_mask", "skipped_mask")]
    return run.rows[:, keep]


@pytest.mark.parametrize("scenario", ["nominal", "paper-fault"])
def test_physics_between_cycles_gives_the_same_run_as_physics_in_the_read(cfg, scenario, monkeypatch):
    sc = load_scenario(scenario)
    between = run_sim(cfg, sc, duration_s=5.0)
    assert between.loop.executive.stats.between_cycles_us.n == between.result.cycles - 1
    monkeypatch.setattr(SimJointIO, "between_cycles", None)   # the physics in the read
    in_read = run_sim(cfg, sc, duration_s=5.0)
    assert in_read.loop.executive.stats.between_cycles_us.n == 0
    a, b = _rows(between), _rows(in_read)
    assert a.shape == b.shape and len(a) == 5000
    assert np.array_equal(a, b, equal_nan=True)
    assert np.ptp(a[:, list(between.loop.layout.columns).index("q2_true_rad")]) > 0.1   # it moved


def _plant(cfg, scenario="nominal"):
    sc = load_scenario(scenario)
    return build_plant(cfg, sc, nominal_model(cfg), q0=sc.path.start_rad)


@pytest.mark.parametrize("scenario", ["nominal", "paper-fault"])   # paper-fault: encoder noise
def test_a_wall_clock_read_integrates_every_release_that_passed(cfg, scenario):
    """Periods are counted in releases (the clock's release_ns, as the executive sleeps to
    them): skipped ones are integrated under the held torque; a late wake-up, even later
    than a period, moves nothing more and the sample is stamped with its release."""
    P = round(1e9 / cfg.timing.rate_hz)
    clock = FakeClock()
    hal = SimJointIO(_plant(cfg, scenario), LIMITS, clock=clock)
    twin = _plant(cfg, scenario)             # stepped and sampled by hand: the oracle
    assert (twin.sensors.noise_counts_rms > 0) == (scenario == "paper-fault")
    twin.sample()                            # the first read's
    hal.start()
    clock.sleep_until(0)
    m = hal.read()
    assert m.stamp_ns == 0
    release = 0
    for tau, gap, between, late in (((20.0, -5.0), 1, True, 0), ((-30.0, 8.0), 3, True, 0),
                                    ((5.0, 1.0), 1, False, P // 3), ((12.0, 0.0), 4, False, 0),
                                    ((-7.0, 2.0), 1, True, 5 * P // 2)):
        hal.write(Command(tau))
        if between:
            hal.between_cycles()
        release += gap * P
        clock.delay_next_wake(late)
        assert clock.sleep_until(release) == release + late
        m = hal.read()
        for _ in range(gap):
            twin.step(tau)
        want = twin.sample()                 # one sample per read, whatever the gap
        assert m.counts == want.counts
        assert hal.plant.rng_state() == twin.rng_state()      # the same noise draws, no more
        assert m.stamp_ns == round(twin.t_s * 1e9)
        assert m.true_position_rad == (twin.q[0], twin.q[1])
        assert m.true_velocity_rad_s == (twin.qd[0], twin.qd[1])
        assert m.torque_actual_nm == tau
        assert m.sample_periods == gap
    assert twin.t_s == pytest.approx(10 * P * 1e-9)


def test_a_read_without_a_write_does_not_move_the_arm(cfg):
    hal = SimJointIO(_plant(cfg), LIMITS)
    hal.start()
    first = hal.read()
    hal.between_cycles()                     # nothing written: nothing to integrate
    again = hal.read()
    assert again.stamp_ns == first.stamp_ns == 0
    assert again.true_position_rad == first.true_position_rad


def test_backends_are_imported_by_name_and_a_failing_import_names_the_backend(monkeypatch):
    from rtcore.drivers import base

    with pytest.raises(base.HalError, match=r"unknown HAL backend 'nope' \(known: can, replay, sim\)"):
        base.create_backend("nope")
    monkeypatch.setitem(base.BACKENDS, "broken", "rtcore.drivers.no_such_module:Factory")
    with pytest.raises(base.HalError, match=r"HAL backend 'broken': cannot import rtcore.drivers.no_such_module: "
                                            r"No module named 'rtcore.drivers.no_such_module'"):
        base.create_backend("broken")
