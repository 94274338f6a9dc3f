"""Garbage inside results.jsonl is counted and reported on resume; result writers on hostile
values (comparisons/results.py)."""

from __future__ import annotations

import io

import numpy as np
import pytest

from comparisons.results import atomic_write_text, tum_lines
from comparisons.sweep import parse_sweep, run_sweep
from comparisons.sweep.store import RESULTS, read_results, scan_results


def record(tid: str) -> bytes:
    return b'{"trial_id": "%s", "status": "ok"}\n' % tid.encode()


def test_scan_counts_garbage_lines_but_not_the_torn_tail(tmp_path):
    path = tmp_path / RESULTS
    path.write_bytes(record("a") + b"garbage\n" + b"\n" + b"[1, 2]\n" + b"\xff\xfe\n"
                     + b'{"no_id": 1}\n' + record("b") + record("a") + b'{"trial_id": "c"')
    scan = scan_results(tmp_path)
    assert [r["trial_id"] for r in scan.records] == ["a", "b"]
    assert scan.skipped_lines == [2, 4, 5, 6]  # the blank line 3 loses nothing
    assert scan.torn_tail and scan.duplicates == 1
    assert read_results(path) == scan.records
    warning = scan.warning(path)
    assert warning.startswith(f"warning: {path}: skipped 4 unreadable lines (lines 2, 4, 5, 6)")


def test_clean_file_has_no_warning(tmp_path):
    (tmp_path / RESULTS).write_bytes(record("a") + record("b"))
    scan = scan_results(tmp_path)
    assert scan.skipped_lines == [] and not scan.torn_tail and scan.warning("x") is None


def test_resumed_sweep_prints_the_skipped_lines(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    sweep = parse_sweep({"sweep": {"name": "g", "seeds": 2, "estimators": ["deadreckoning"],
                                   "logs": [{"path": "no/such/log", "label": "missing"}]}})
    out = tmp_path / "S"
    first = run_sweep(sweep, out, workers=1, stream=io.StringIO(), tty=False)
    assert first.ran == 2
    path = out / RESULTS
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(lines[0] + b"{not json at all\n" + lines[1])  # a line in the middle
    buf = io.StringIO()
    again = run_sweep(sweep, out, workers=1, stream=buf, tty=False)
    assert again.ran == 0 and again.skipped == 2
    warnings = [ln for ln in buf.getvalue().splitlines() if "warning" in ln]
    assert len(warnings) == 1
    assert "skipped 1 unreadable line (line 2)" in warnings[0] and str(path) in warnings[0]


def test_atomic_write_failure_keeps_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "metrics.json"
    path.write_text("old")
    with pytest.raises(UnicodeEncodeError):
        atomic_write_text(path, "bad \ud800 surrogate")
    assert path.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def test_tum_lines_with_infinite_heading_and_huge_position():
    xy = np.array([[1.0, 2.0], [1e308, 3.0], [np.inf, 0.0]])
    rows = tum_lines(np.array([0.0, 1.0, 2.0]), xy, np.array([np.inf, np.nan, 0.0]))
    lines = rows.splitlines()
    assert len(lines) == 2  # the infinite position is left out
    assert lines[0].endswith(" 0 1") and lines[1].split()[1] == "1e+308"


def test_results_file_that_is_a_folder_is_one_clear_error(tmp_path):
    from comparisons.errors import InputError
    from comparisons.sweep.store import ResultStore

    (tmp_path / RESULTS).mkdir()
    with pytest.raises(InputError, match=r"results\.jsonl: cannot be read"):
        scan_results(tmp_path)
    with pytest.raises(InputError, match="cannot be opened for appending"), ResultStore(tmp_path):
        pass


def test_sweep_folder_that_cannot_be_created_is_one_clear_error():
    from comparisons.errors import InputError
    from comparisons.sweep.store import ResultStore

    with pytest.raises(InputError, match="/proc/x: cannot write a sweep here"), \
            ResultStore("/proc/x"):
        pass
