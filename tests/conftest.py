from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LEGO = SHARED_DATA / "lego_robot"
MRCLAM = SHARED_DATA / "mrclam_dataset6"


def require(path: Path) -> Path:
    """``path`` (a shared data file or folder) if it is there. Missing, it fails the test under
    CI=true, where the data is always laid out, and skips it elsewhere."""
    if not path.exists():
        message = f"real data not found at {path}"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture(scope="session")
def lego_path() -> Path:
    require(LEGO / "robot4_motors.txt")
    return LEGO


@pytest.fixture(scope="session")
def mrclam_path() -> Path:
    require(MRCLAM / "Robot1_Odometry.dat")
    return MRCLAM


@pytest.fixture(scope="session")
def lego_log(lego_path):
    from comparisons.logs.lego import read_lego

    return read_lego(lego_path)


@pytest.fixture
def jcbb_calls(monkeypatch):
    """The keyword arguments of every :func:`estimators.jcbb.jcbb` call made while the test runs
    (the estimators reach it through ``estimators.jcbb.estimator_jcbb``), in call order."""
    import estimators.jcbb as jcbb_module

    calls: list[dict] = []
    real = jcbb_module.jcbb

    def spy(*args, **kwargs):
        calls.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(jcbb_module, "jcbb", spy)
    return calls
