"""The project's own log format: exact round trips and a clear error for every kind of bad input."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from comparisons.errors import ConfigError, LogFormatError
from comparisons.logs.log import CLUTTER, UNKNOWN, Log
from comparisons.logs.native import is_native_folder, read_native, write_native
from estimators.models import DifferentialDrive, OdometryIncrement, RangeBearingSensor

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LEGO = DATA / "lego_robot"

ARRAYS = ("timestamps", "controls", "obs_start", "obs_z", "start_pose", "start_cov", "truth_xy",
          "truth_heading", "landmarks", "landmark_ids", "truth_ids")


def assert_identical(a: Log, b: Log) -> None:
    """Every array bit for bit (dtype, shape, bytes), every scalar and model equal."""
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        assert x.dtype == y.dtype, name
        assert x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name
    for name in ("name", "length_unit", "truth_point", "min_likelihood", "sensor"):
        assert getattr(a, name) == getattr(b, name), name
    assert a.motion.to_dict() == b.motion.to_dict()
    strip = ("format", "path")
    assert ({k: v for k, v in a.info.items() if k not in strip}
            == {k: v for k, v in b.info.items() if k not in strip})


def awkward_log(rng: np.random.Generator) -> Log:
    """A log with values that are hard to print exactly, NaN truth, empty steps, all id kinds."""
    T = 7
    counts = np.array([2, 0, 3, 0, 0, 1, 4])
    N = int(counts.sum())
    z = np.column_stack([rng.uniform(0, 5, N) * 1e-7 + rng.uniform(0, 1e3, N),
                         rng.uniform(-math.pi, math.pi, N)])
    z[0, 0] = 0.0
    z[1, 1] = -math.pi
    xy = rng.standard_normal((T, 2)) * 1e5
    xy[2] = np.nan
    heading = rng.uniform(-math.pi, math.pi, T)
    heading[4] = np.nan
    heading[0] = -0.0
    return Log(
        name="awkward name with \"quotes\" and unicode é", length_unit="m",
        timestamps=np.cumsum(rng.uniform(0, 1, T)) + 1e9 / 3, controls=rng.standard_normal((T, 3)),
        obs_start=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), obs_z=z,
        motion=OdometryIncrement(k_along=0.1 / 3, s_theta=1e-300),
        sensor=RangeBearingSensor(0.1, 0.2 / 7, math.radians(1.0 / 3), -1.0, 1.0, 12.5),
        start_pose=np.array([1 / 3, -2 / 3, 3.0]), start_cov=np.diag([1e-6, 2e-6, 1e-300]),
        truth_xy=xy, truth_heading=heading, truth_point="sensor",
        landmarks=rng.standard_normal((3, 2)), landmark_ids=np.array([10, 3, 7], dtype=np.int64),
        truth_ids=np.array([10, CLUTTER, 3, UNKNOWN, 7, 7, 10, CLUTTER, 3, 3], dtype=np.int64),
        min_likelihood=1.0 / 3,
        info={"note": "line\nbreak", "nested": {"a": 1.0 / 7, "b": [1, 2.5, "x"]}, "flag": True,
              "none": None})


def test_round_trip_is_bit_exact(tmp_path: Path) -> None:
    log = awkward_log(np.random.default_rng(5))
    write_native(log, tmp_path / "log")
    assert is_native_folder(tmp_path / "log")
    back = read_native(tmp_path / "log")
    assert "none" not in back.info  # TOML has no null: None values are left out
    log = replace(log, info={k: v for k, v in log.info.items() if v is not None})
    assert_identical(log, back)
    assert math.copysign(1.0, back.truth_heading[0]) == -1.0  # -0.0 stays -0.0
    assert back.info["format"] == "native"
    # and writing what was read gives the same bytes
    write_native(back, tmp_path / "again")
    for f in (tmp_path / "log").iterdir():
        assert f.read_bytes() == (tmp_path / "again" / f.name).read_bytes(), f.name


def test_round_trip_of_minimal_log(tmp_path: Path) -> None:
    """No truth, no landmarks, no start, no observations: all stay absent."""
    log = Log(name="m", length_unit="mm", timestamps=np.array([0.0, 1.0]),
              controls=np.array([[1.0, 2.0], [3.0, 4.0]]), obs_start=np.zeros(3, dtype=np.int64),
              obs_z=np.zeros((0, 2)), motion=DifferentialDrive(155.0),
              sensor=RangeBearingSensor(30.0, 200.0, 0.26))
    write_native(log, tmp_path)
    assert not (tmp_path / "truth.txt").exists()
    assert_identical(log, read_native(tmp_path))


def test_heading_only_truth_round_trip(tmp_path: Path) -> None:
    log = Log(name="h", length_unit="mm", timestamps=np.array([0.0]),
              controls=np.array([[1.0, 2.0]]), obs_start=np.array([0, 0]),
              obs_z=np.zeros((0, 2)), motion=DifferentialDrive(155.0),
              sensor=RangeBearingSensor(30.0, 200.0, 0.26), truth_heading=np.array([0.5]))
    write_native(log, tmp_path)
    back = read_native(tmp_path)
    assert back.truth_xy is None
    assert back.truth_heading.tobytes() == log.truth_heading.tobytes()


@pytest.mark.skipif(not LEGO.is_dir(), reason="real Lego log not in ../shared/data")
def test_lego_log_round_trip(tmp_path: Path) -> None:
    from comparisons.logs.lego import read_lego

    log = read_lego(LEGO)
    write_native(log, tmp_path / "lego")
    back = read_native(tmp_path / "lego")
    assert back.num_steps == 278
    assert_identical(log, back)


# ------------------------------------------------------------------------------- bad input

@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """A valid native log to corrupt."""
    log = awkward_log(np.random.default_rng(9))
    log = replace(log, info={})
    return write_native(log, tmp_path / "log")


def edit_line(path: Path, line_no: int, text: str | None) -> None:
    lines = path.read_text(encoding="utf-8").splitlines()
    if text is None:
        del lines[line_no - 1]
    else:
        lines[line_no - 1] = text
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def first_data_line(path: Path) -> int:
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.startswith("#"):
            return i
    raise AssertionError


def expect_log_error(folder: Path, file: str, line: int | None, match: str) -> None:
    with pytest.raises(LogFormatError, match=match) as info:
        read_native(folder)
    assert info.value.path.name == file
    assert info.value.line == line
    where = f"{file}:{line}" if line is not None else file
    assert where in str(info.value)


@pytest.mark.parametrize("file", ["steps.txt", "observations.txt", "truth.txt", "landmarks.txt",
                                  "manifest.toml"])
def test_missing_file(folder: Path, file: str) -> None:
    (folder / file).unlink()
    expect_log_error(folder, file, None, "file not found")


@pytest.mark.parametrize("file", ["steps.txt", "observations.txt", "truth.txt", "landmarks.txt"])
def test_truncated_line(folder: Path, file: str) -> None:
    path = folder / file
    n = first_data_line(path) + 1
    line = path.read_text().splitlines()[n - 1]
    edit_line(path, n, line.rsplit(" ", 1)[0])
    expect_log_error(folder, file, n, "truncated")


@pytest.mark.parametrize("file", ["steps.txt", "observations.txt", "truth.txt", "landmarks.txt"])
def test_extra_field(folder: Path, file: str) -> None:
    path = folder / file
    n = first_data_line(path)
    edit_line(path, n, path.read_text().splitlines()[n - 1] + " 1.0")
    expect_log_error(folder, file, n, "expected")


@pytest.mark.parametrize(("file", "column", "token", "match"), [
    ("steps.txt", 1, "abc", "not a number"),
    ("steps.txt", 2, "nan", "finite"),
    ("steps.txt", 3, "inf", "finite"),
    ("steps.txt", 0, "1.5", "not an integer"),
    ("observations.txt", 1, "nan", "finite"),
    ("observations.txt", 1, "-1.0", r"range must be in \[0, "),
    ("observations.txt", 2, "-inf", "finite"),
    ("observations.txt", 3, "x", "not an integer"),
    ("truth.txt", 1, "inf", "finite or nan"),
    ("truth.txt", 2, "1,5", "not a number"),
    ("landmarks.txt", 1, "nan", "finite"),
    ("landmarks.txt", 0, "2e0", "not an integer"),
    ("observations.txt", 1, "2e9", r"range must be in \[0, 1e\+09\]"),
    ("steps.txt", 2, "-1e10", r"\|value\| must be <= 1e\+09"),
    ("truth.txt", 2, "1e300", r"\|value\| must be <= 1e\+09"),
    ("landmarks.txt", 2, "-2e9", r"\|value\| must be <= 1e\+09"),
])
def test_bad_value(folder: Path, file: str, column: int, token: str, match: str) -> None:
    path = folder / file
    n = first_data_line(path)
    tokens = path.read_text().splitlines()[n - 1].split()
    tokens[column] = token
    edit_line(path, n, " ".join(tokens))
    expect_log_error(folder, file, n, match)


def test_unknown_step_index_in_observations(folder: Path) -> None:
    path = folder / "observations.txt"
    n = len(path.read_text().splitlines())
    tokens = path.read_text().splitlines()[n - 1].split()
    tokens[0] = "7"  # the log has steps 0..6
    edit_line(path, n, " ".join(tokens))
    expect_log_error(folder, "observations.txt", n, "unknown step index 7")


def test_observations_out_of_step_order(folder: Path) -> None:
    path = folder / "observations.txt"
    n = len(path.read_text().splitlines())
    tokens = path.read_text().splitlines()[n - 1].split()
    tokens[0] = "0"
    edit_line(path, n, " ".join(tokens))
    expect_log_error(folder, "observations.txt", n, "grouped by step")


@pytest.mark.parametrize("file", ["steps.txt", "truth.txt"])
def test_unknown_or_missing_step_row(folder: Path, file: str) -> None:
    path = folder / file
    n = first_data_line(path)
    tokens = path.read_text().splitlines()[n - 1].split()
    tokens[0] = "99"
    edit_line(path, n, " ".join(tokens))
    expect_log_error(folder, file, n, "unknown step index 99")
    tokens[0] = "1"  # a repeated / out-of-order step
    edit_line(path, n, " ".join(tokens))
    expect_log_error(folder, file, n, "expected step 0")


@pytest.mark.parametrize("file", ["steps.txt", "observations.txt", "truth.txt", "landmarks.txt"])
def test_counts_disagree_with_table(folder: Path, file: str) -> None:
    path = folder / file
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n")  # drop the last record
    with pytest.raises(LogFormatError, match=r"but the manifest's counts\.") as info:
        read_native(folder)
    assert info.value.path.name == file


def test_manifest_count_disagrees(folder: Path) -> None:
    m = folder / "manifest.toml"
    m.write_text(m.read_text().replace("observations = 10", "observations = 11"))
    expect_log_error(folder, "observations.txt", None, "counts.observations is 11")


def test_empty_log(folder: Path) -> None:
    (folder / "steps.txt").write_text("# step t dx dy dtheta\n")
    expect_log_error(folder, "steps.txt", None, "empty log")
    m = folder / "manifest.toml"
    m.write_text(m.read_text().replace("steps = 7", "steps = 0"))
    with pytest.raises(ConfigError, match=r"counts\.steps"):
        read_native(folder)


def test_truth_id_must_name_a_landmark(folder: Path) -> None:
    path = folder / "observations.txt"
    n = first_data_line(path)
    tokens = path.read_text().splitlines()[n - 1].split()
    tokens[3] = "4"  # landmark ids are 10, 3, 7
    edit_line(path, n, " ".join(tokens))
    expect_log_error(folder, "observations.txt", n, "truth id 4")


def test_duplicate_landmark_id(folder: Path) -> None:
    path = folder / "landmarks.txt"
    n = first_data_line(path)
    tokens = path.read_text().splitlines()[n].split()
    tokens[0] = path.read_text().splitlines()[n - 1].split()[0]
    edit_line(path, n + 1, " ".join(tokens))
    expect_log_error(folder, "landmarks.txt", n + 1, "duplicate landmark id")


def test_crlf_and_missing_final_newline(folder: Path) -> None:
    before = read_native(folder)
    for f in folder.glob("*.txt"):
        f.write_bytes(f.read_bytes().rstrip(b"\n").replace(b"\n", b"\r\n"))
    assert_identical(before, read_native(folder))


@pytest.mark.parametrize(("old", "new", "key"), [
    ('format = "slam-compare-log"', 'format = "other"', "format"),
    ("version = 1", "version = 2", "version"),
    ("version = 1", 'version = "1"', "version"),
    ('length_unit = "m"', "length_unit = 3", "length_unit"),
    ('truth_point = "sensor"', 'truth_point = "tail"', "truth_point"),
    ('model = "odometry_increment"', 'model = "teleport"', "motion.model"),
    ("k_along = ", "k_sideways = 1.0\nk_along = ", "motion.k_sideways"),
    ("sigma_range = ", "sigma_range = -1.0\nx_ = ", "sensor.x_"),
    ("[counts]", "colour = 1\n[counts]", "colour"),
    ("[counts]\nsteps = 7", "[counts]\nsteps = 7.0", "counts.steps"),
    ("pose = [", "pose = [1.0, ", "start.pose"),
    ('[files]\nsteps = "steps.txt"', '[files]\nsteps = "../steps.txt"', "files.steps"),
])
def test_bad_manifest_value_names_the_key(folder: Path, old: str, new: str, key: str) -> None:
    m = folder / "manifest.toml"
    text = m.read_text()
    assert old in text
    m.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        read_native(folder)
    assert info.value.key == key
    assert "manifest.toml" in str(info.value)


def test_manifest_missing_key(folder: Path) -> None:
    m = folder / "manifest.toml"
    m.write_text("\n".join(line for line in m.read_text().splitlines()
                           if not line.startswith("sigma_bearing")) + "\n")
    with pytest.raises(ConfigError, match=r"sensor\.sigma_bearing: required key is missing"):
        read_native(folder)


def test_manifest_toml_syntax_error_names_line(folder: Path) -> None:
    m = folder / "manifest.toml"
    lines = m.read_text().splitlines()
    lines[3] = "name = = 1"
    m.write_text("\n".join(lines) + "\n")
    expect_log_error(folder, "manifest.toml", 4, "invalid TOML")


def test_read_log_detects_the_native_format(folder: Path) -> None:
    try:
        from comparisons.logs import read_log

        back = read_log(folder)
    except ImportError as exc:  # another format's reader not written yet
        pytest.skip(f"comparisons.logs cannot import all readers yet: {exc}")
    assert_identical(read_native(folder), back)


@pytest.mark.parametrize(("prefix", "value", "key"), [
    ("sigma_range = ", "-1.0", "sensor.sigma_range"),
    ("sigma_bearing = ", "0.0", "sensor.sigma_bearing"),
    ("max_range = ", "nan", "sensor.max_range"),
    ("fov_min = ", "2.0", "sensor.fov_min"),
    ("k_along = ", "-0.1", "motion.k_along"),
    ("min_likelihood = ", "0.0", "min_likelihood"),
    ("cov = ", "[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]", "start.cov"),
])
def test_bad_manifest_number(folder: Path, prefix: str, value: str, key: str) -> None:
    # the manifest is edited as data (tomli-w writes arrays over several lines)
    m = folder / "manifest.toml"
    data = tomllib.loads(m.read_text())
    *tables, name = key.split(".")
    table = data
    for t in tables:
        table = table[t]
    assert prefix == f"{name} = " and name in table
    table[name] = tomllib.loads(f"v = {value}")["v"]
    m.write_text(tomli_w.dumps(data))
    with pytest.raises(ConfigError) as info:
        read_native(folder)
    assert info.value.key == key


def test_bearing_outside_pi_is_wrapped_when_read(folder: Path) -> None:
    path = folder / "observations.txt"
    n = first_data_line(path)
    tokens = path.read_text().splitlines()[n - 1].split()
    tokens[2] = "4.0"
    edit_line(path, n, " ".join(tokens))
    assert read_native(folder).obs_z[0, 1] == pytest.approx(4.0 - 2 * math.pi)
