"""Hostile values in the real logs: out-of-range records, numpy-free messages, a BOM, a folder or
a symbolic link loop where a file should be. Each is one line naming the file (and line), exit 2.

The corrupted logs are copies of the real ones (tmp_path) with one record changed.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from comparisons.cli import main
from comparisons.errors import LogFormatError
from comparisons.logs import read_log
from comparisons.logs.mrclam import read_measurements, read_odometry

# ../shared/data beside the checkout; a git worktree sits one folder deeper (wt/<name>)
_HERE = Path(__file__).resolve()
SHARED = next((p / "shared" / "data" for p in _HERE.parents[1:4]
               if (p / "shared" / "data").is_dir()), _HERE.parents[2] / "shared" / "data")
LEGO = SHARED / "lego_robot"
MRCLAM = SHARED / "mrclam_dataset6"
MRCLAM_FILES = ("Robot1_Odometry.dat", "Robot1_Measurement.dat", "Robot1_Groundtruth.dat",
                "Landmark_Groundtruth.dat", "Barcodes.dat")


def need(folder: Path) -> Path:
    """The real data folder; a failure under CI=true, else a skip, when it is missing."""
    if not folder.is_dir():
        if os.environ.get("CI") == "true":
            pytest.fail(f"real data missing at {folder}")
        pytest.skip(f"real data not found at {folder}")
    return folder


def copy_log(kind: str, tmp_path: Path) -> Path:
    src = need(LEGO if kind == "lego" else MRCLAM)
    dst = tmp_path / src.name
    dst.mkdir()
    names = MRCLAM_FILES if kind == "mrclam" else [p.name for p in src.iterdir()]
    for name in names:
        shutil.copyfile(src / name, dst / name)
    return dst


def set_field(path: Path, line: int, field: int, value: str) -> None:
    """Replace whitespace-separated field ``field`` (0 = first token) of line ``line``."""
    lines = path.read_text().splitlines()
    tokens = lines[line - 1].split()
    tokens[field] = value
    lines[line - 1] = " ".join(tokens)
    path.write_text("\n".join(lines) + "\n")


def run_cli(folder: Path, tmp_path: Path, capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    rc = main(["run", "--log", str(folder), "--estimators", "deadreckoning",
               "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


# (log, file, line, field index counting the tag as 0, value, words the message must hold)
BOUNDS = {
    "lego left tick 1e308": ("lego", "robot4_motors.txt", 10, 2, "1e308", "left wheel ticks"),
    "lego right tick -1e300": ("lego", "robot4_motors.txt", 10, 6, "-1e300",
                               "right wheel ticks"),
    "lego tick step 5000": ("lego", "robot4_motors.txt", 50, 2, "+5000", "wheel step"),
    "lego reference 1e308": ("lego", "robot4_reference.txt", 10, 2, "1e308", "reference x"),
    "lego reference y -20000": ("lego", "robot4_reference.txt", 7, 3, "-20000", "reference y"),
    "lego scan range 1e6": ("lego", "robot4_scan.txt", 5, 100, "1000000", "range [mm]"),
    "lego negative scan range": ("lego", "robot4_scan.txt", 5, 100, "-5", "range [mm]"),
    "lego timestamp 1e300": ("lego", "robot4_motors.txt", 3, 1, "1e300", "ts [ms]"),
    "lego landmark 1e308": ("lego", "robot_arena_landmarks.txt", 2, 2, "1e308", "landmark x"),
    "mrclam odometry v 1e308": ("mrclam", "Robot1_Odometry.dat", 100, 1, "1e308", "v [m/s]"),
    "mrclam odometry omega -50": ("mrclam", "Robot1_Odometry.dat", 200, 2, "-50", "omega"),
    "mrclam range 1e308": ("mrclam", "Robot1_Measurement.dat", 30, 2, "1e308", "range [m]"),
    "mrclam bearing 1e10": ("mrclam", "Robot1_Measurement.dat", 31, 3, "1e10", "bearing"),
    "mrclam barcode 1e308": ("mrclam", "Robot1_Measurement.dat", 32, 1, "1e308", "barcode"),
    "mrclam groundtruth x 1e308": ("mrclam", "Robot1_Groundtruth.dat", 500, 1, "1e308",
                                   "ground truth x"),
    "mrclam groundtruth theta 1e5": ("mrclam", "Robot1_Groundtruth.dat", 501, 3, "1e5",
                                     "theta"),
    "mrclam landmark y -1e308": ("mrclam", "Landmark_Groundtruth.dat", 6, 2, "-1e308",
                                 "landmark y"),
    "mrclam time 1e308": ("mrclam", "Robot1_Odometry.dat", 300, 0, "1e308", "time [s]"),
}


@pytest.mark.parametrize("case", sorted(BOUNDS))
def test_out_of_range_value_is_one_line_naming_file_and_line(tmp_path, capsys, case):
    kind, name, line, field, value, words = BOUNDS[case]
    folder = copy_log(kind, tmp_path)
    set_field(folder / name, line, field, value)
    rc, err = run_cli(folder, tmp_path, capsys)
    assert rc == 2
    assert len(err) == 1, err
    assert f"{name}:{line}: " in err[0]
    assert words in err[0] and "outside" in err[0]
    assert "np." not in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "out" / "metrics.json").exists()


@pytest.mark.parametrize("kind", ["lego", "mrclam"])
def test_real_logs_are_inside_their_bounds(kind):
    log = read_log(need(LEGO if kind == "lego" else MRCLAM))
    assert log.num_steps > 0 and np.all(np.isfinite(log.controls))


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_time_order_error_prints_plain_numbers(tmp_path):
    path = write(tmp_path / "odo.dat", "# h\n1248444171.5 0.1 0.0\n1248444170.0 0.1 0.0\n")
    with pytest.raises(LogFormatError) as info:
        read_odometry(path)
    assert str(info.value) == (f"{path}:3: time 1248444170.0 after 1248444171.5: times must "
                               "not decrease")


@pytest.mark.parametrize("row, expect", [
    ("1248444171.5 7.5 1.0 0.1", "barcode must be an integer, got 7.5"),
    ("1248444171.5 7 -1.0 0.1", "range must be positive, got -1.0"),
])
def test_measurement_errors_print_plain_numbers(tmp_path, row, expect):
    path = write(tmp_path / "meas.dat", f"# h\n{row}\n")
    with pytest.raises(LogFormatError) as info:
        read_measurements(path)
    assert str(info.value) == f"{path}:2: {expect}"


@pytest.mark.parametrize("kind, name", [("lego", "robot4_motors.txt"),
                                        ("lego", "robot_arena_landmarks.txt"),
                                        ("mrclam", "Robot1_Odometry.dat")])
def test_byte_order_mark_is_reported_as_such(tmp_path, capsys, kind, name):
    folder = copy_log(kind, tmp_path)
    path = folder / name
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    rc, err = run_cli(folder, tmp_path, capsys)
    assert rc == 2 and len(err) == 1, err
    assert f"{name}:1: starts with a UTF-8 byte-order mark" in err[0]


def make_folder(path: Path) -> str:
    path.unlink()
    path.mkdir()
    return "is a folder, not a file"


def make_loop(path: Path) -> str:
    path.unlink()
    os.symlink(path.name, path)  # a link to itself
    return "is a symbolic link loop"


def make_dangling(path: Path) -> str:
    path.unlink()
    os.symlink("nowhere.txt", path)
    return "is a dangling symbolic link (to nowhere.txt)"


@pytest.mark.parametrize("make", [make_folder, make_loop, make_dangling],
                         ids=["folder", "link loop", "dangling link"])
@pytest.mark.parametrize("kind, name", [("lego", "robot4_motors.txt"),
                                        ("lego", "robot4_reference.txt"),
                                        ("mrclam", "Robot1_Measurement.dat"),
                                        ("mrclam", "Barcodes.dat")])
def test_folder_or_link_where_a_file_should_be(tmp_path, capsys, kind, name, make):
    folder = copy_log(kind, tmp_path)
    words = make(folder / name)
    rc, err = run_cli(folder, tmp_path, capsys)
    assert rc == 2 and len(err) == 1, err
    assert f"{name}: {words}" in err[0]
    assert "file not found" not in err[0]


def test_missing_file_is_still_file_not_found(tmp_path, capsys):
    folder = copy_log("mrclam", tmp_path)
    (folder / "Robot1_Groundtruth.dat").unlink()
    rc, err = run_cli(folder, tmp_path, capsys)
    assert rc == 2 and "Robot1_Groundtruth.dat: file not found (MRCLAM robot 1)" in err[0]
