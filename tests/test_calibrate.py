"""`rtcore calibrate`: delta from healthy runs, measured only where the estimator was armed.
(On a Dask cluster against the runs computed one after another: tests/test_campaign.py.)"""

import json

import numpy as np

from rtcore.cli import main as cli


def test_calibrate_takes_the_armed_part_of_each_healthy_run(capsys):
    rc = cli.main(["calibrate", "--runs", "1", "--duration", "3.5", "--workers", "1", "--json"])
    assert rc == 0
    r = json.loads(capsys.readouterr().out)
    worst = np.array(r["max_abs_residual_rad_s"])
    assert np.all(worst > 0) and np.allclose(r["threshold_rad_s"], 1.5 * worst)
    assert r["per_run_max_abs_residual_rad_s"] == [worst.tolist()]


def test_calibrate_refuses_runs_in_which_the_estimator_never_armed(capsys):
    rc = cli.main(["calibrate", "--runs", "1", "--duration", "2", "--workers", "1"])    # arms at 3 s
    assert rc == 2
    err = capsys.readouterr().err
    assert "paper-fault: the fault estimator never armed in the 2-s run" in err and "--duration" in err
