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
