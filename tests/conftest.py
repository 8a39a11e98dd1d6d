from pathlib import Path

import pytest

from controller_helpers import DRIFT_DEG_S, DRIFT_START_S

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def repo_root() -> Path:
    return REPO


@pytest.fixture(scope="module")
def drift_csv(tmp_path_factory):
    """A hand turning the base slowly in yaw: the hold law has to move the setpoints, so a
    setpoint that is held (RECOVER) or not sent (FAULT) is told apart from one that is."""
    p = tmp_path_factory.mktemp("motion") / "drift.csv"
    t_end = 60.0
    p.write_text(f"t_s,yaw_deg,pitch_deg,roll_deg\n0,0,0,0\n{DRIFT_START_S},0,0,0\n"
                 f"{t_end},{DRIFT_DEG_S * (t_end - DRIFT_START_S)},0,0\n")
    return str(p)
