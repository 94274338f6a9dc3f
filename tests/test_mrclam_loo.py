"""benchmarks/mrclam_loo.py: the candidate grid and its selection by fields."""

from __future__ import annotations

import importlib.util
from pathlib import Path

_SPEC = importlib.util.spec_from_file_location(
    "mrclam_loo", Path(__file__).resolve().parents[1] / "benchmarks" / "mrclam_loo.py")
loo = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(loo)


def test_the_map_search_runs_only_from_a_multi_hypothesis_fixed_point():
    settings = loo.candidates("gtsam")
    searched = [s for s in settings if s.get("map_search")]
    assert searched and all(s.get("hypotheses") for s in searched)
    # a candidate without the search carries no map_search field: its label is the same as
    # in a study without the axis
    assert all("map_search" not in s for s in settings if not s.get("map_search"))
    labels = [loo.label(s) for s in settings]
    assert len(labels) == len(set(labels))


def test_selected_keeps_the_candidates_with_the_given_fields():
    settings = loo.candidates("gtsam")
    multi = loo.selected(settings, ["hypotheses=true"])
    assert len(multi) == 2 * len(loo.SENSORS)          # each noise level, searched or not
    assert loo.selected(multi, ["map_search=true", 'sensor="x2"']) == [
        s for s in multi if s.get("map_search") and s["sensor"] == "x2"]
    # an absent field reads as false
    assert all(not s.get("hypotheses") for s in loo.selected(settings, ["hypotheses=false"]))
    assert loo.selected(settings, []) == settings
