from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LEGO = SHARED_DATA / "lego_robot"
MRCLAM = SHARED_DATA / "mrclam_dataset6"


@pytest.fixture(scope="session")
def lego_path() -> Path:
    if not (LEGO / "robot4_motors.txt").is_file():
        pytest.skip(f"real Lego log not found at {LEGO}")
    return LEGO


@pytest.fixture(scope="session")
def mrclam_path() -> Path:
    if not (MRCLAM / "Robot1_Odometry.dat").is_file():
        pytest.skip(f"MRCLAM dataset 6 not found at {MRCLAM}")
    return MRCLAM


@pytest.fixture(scope="session")
def lego_log(lego_path):
    from comparisons.logs.lego import read_lego

    return read_lego(lego_path)
