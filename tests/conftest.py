import json
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def rtb_oracle():
    return json.loads((DATA / "puma560_joints23_rtb.json").read_text())


@pytest.fixture(scope="session")
def cfg():
    from rtcore.config import load_config

    return load_config()


@pytest.fixture
def drive_writes(monkeypatch):
    """Every torque the simulated plant's HAL passes to its drives (tests/fuzzing.py)."""
    from tests.fuzzing import spy_drive_writes

    return spy_drive_writes(monkeypatch)


@pytest.fixture(scope="session")
def fuzz_logs(tmp_path_factory):
    """Logs to damage: rtcore's and the mcap library's copies in every compression (tests/fuzzing.py)."""
    from tests.fuzzing import make_logs

    return make_logs(tmp_path_factory.mktemp("logs"))
