"""JCBB against nearest neighbour in EKF-SLAM (and the GTSAM smoother): association accuracy
over scenario seeds, with and without clutter.

Cells (``--cells``, default all): a shipped scenario with Poisson clutter of a given mean per
step added by ``comparisons.perturb`` (what ``slam-compare run --clutter C`` adds), e.g.
``dense+1`` (the dense layout, clutter 1 per step), ``arena+0`` (the default arena, none).
Every run is ``comparisons.harness.compare`` on the log of scenario seed S with estimator seed S
(``slam-compare run --scenario X --scenario-seed S --seed S --clutter C``), S = 1 .. ``--seeds``.
Variants (``--variants``, default nn-exclusive, nn-sequential, jcbb):

    nn-exclusive    EKF-SLAM, nearest neighbour (Mahalanobis, 99 % gate), mutual exclusion
    nn-sequential   EKF-SLAM, nearest neighbour, one observation after the other
    jcbb            EKF-SLAM, JCBB with its default objective (the likelihood ratio)
    jcbb-pairings   EKF-SLAM, JCBB maximising the number of pairings (Neira & Tardos' rule)
    jcbb-fewest     EKF-SLAM, JCBB (likelihood) deciding the observations with the fewest
                    candidates first (``jcbb_order``)
    gtsam-nn        the GTSAM smoother, nearest neighbour, mutual exclusion
    gtsam-jcbb      the GTSAM smoother, JCBB (likelihood ratio)
    gtsam-mrclam    the smoother's association settings of data/configs/mrclam.toml (criterion,
                    confirmation, robust kernel, final re-association, its hypotheses, the map
                    search) with the scenario's own noise: the multi-hypothesis smoother
    gtsam-mrclam-1  the same without the hypotheses (its hypothesis 0 alone, no map search)
    gtsam-mrclam-nosearch  the multi-hypothesis smoother without the map search

``--set KEY=VALUE ...`` adds estimator parameters to every variant (VALUE as JSON: 3.04, true,
"given"; the variant's own fields are overridden), e.g. ``--set min_likelihood=3.04``: on
``dense`` (sigmas 0.1 m, 3 deg) ten times the density every log gets by default,
0.01 / (2 pi sigma_range sigma_bearing) = 0.304 per m rad (``estimators/params.py``).

Each table gives the mean over the seeds with the half-width of its 95 % Student-t interval
(``comparisons.metrics.aggregate.mean_ci``), the per-seed accuracies, and for every variant
after the first its paired difference in accuracy from the first (the same logs, so the
per-seed differences carry the comparison), also with its 95 % interval.

    PYTHONPATH=. python benchmarks/jcbb_study.py [--cells dense+1,arena+0] [--seeds 5]
        [--variants nn-exclusive,nn-sequential,jcbb] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from comparisons.errors import ConfigError  # noqa: E402
from comparisons.harness import LogSpec, build_log, compare  # noqa: E402
from comparisons.metrics.aggregate import mean_ci  # noqa: E402
from comparisons.schema import read_toml  # noqa: E402
from estimators import params_class  # noqa: E402

# The fields of the shipped MRCLAM smoother that are association settings, not noise.
MRCLAM_FIELDS = ("association", "jcbb_objective", "track_confirmation", "robust_kernel",
                 "reassociate", "hypotheses", "map_search")


def shipped_smoother(hypotheses: bool = True, map_search: bool = True) -> dict[str, Any]:
    """data/configs/mrclam.toml's [estimators.gtsam] association fields (MRCLAM_FIELDS);
    without the hypotheses also without the map search."""
    table = read_toml(ROOT / "data" / "configs" / "mrclam.toml")["estimators"]["gtsam"]
    out = {k: table[k] for k in MRCLAM_FIELDS if k in table}
    if not hypotheses:
        out.pop("hypotheses", None)
    if not (hypotheses and map_search):
        out.pop("map_search", None)
    return out


CELLS = ("dense+1", "arena+0", "arena+1", "arena_hard+0", "arena_hard+1")
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "nn-exclusive": ("ekf", {"association": "mahalanobis", "assignment": "exclusive"}),
    "nn-sequential": ("ekf", {"association": "mahalanobis", "assignment": "sequential"}),
    "jcbb": ("ekf", {"association": "jcbb"}),
    "jcbb-pairings": ("ekf", {"association": "jcbb", "jcbb_objective": "pairings"}),
    "jcbb-fewest": ("ekf", {"association": "jcbb", "jcbb_order": "fewest_candidates"}),
    "gtsam-nn": ("gtsam", {"association": "mahalanobis", "assignment": "exclusive"}),
    "gtsam-jcbb": ("gtsam", {"association": "jcbb"}),
    "gtsam-mrclam": ("gtsam", shipped_smoother()),
    "gtsam-mrclam-1": ("gtsam", shipped_smoother(hypotheses=False)),
    "gtsam-mrclam-nosearch": ("gtsam", shipped_smoother(map_search=False)),
}
DEFAULT_VARIANTS = ("nn-exclusive", "nn-sequential", "jcbb")
KEYS = ("association_accuracy", "ate_rmse", "false_new", "wrong_merges", "clutter_merged")


def parse_cell(cell: str) -> tuple[str, float]:
    """'scenario+clutter' -> (scenario, clutter per step)."""
    scenario, _, clutter = cell.partition("+")
    return scenario, float(clutter or 0.0)


def parse_settings(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` items -> {KEY: VALUE}, VALUE read as JSON where it is JSON (3.04, true,
    "x"), as the text otherwise. null is refused: an override of None means "not given" to
    the harness, so it would change nothing."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"expected KEY=VALUE, got {item!r}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        if value is None:
            raise ValueError(f"{key.strip()}: null would leave the parameter as it is")
        out[key.strip()] = value
    return out


def run_cell(cell: str, seeds: list[int], variants: list[str],
             settings: dict[str, Any] | None = None) -> tuple[dict[str, list[dict]], str]:
    """The metrics of every variant on every seed of one cell, and the logs' length unit;
    ``settings`` are added to every variant's parameters."""
    scenario, clutter = parse_cell(cell)
    out: dict[str, list[dict]] = {v: [] for v in variants}
    for s in seeds:
        spec = LogSpec(scenario=scenario, scenario_seed=s,
                       perturb={"clutter_rate": clutter} if clutter else {})
        log = build_log(spec, s)
        for v in variants:
            name, overrides = VARIANTS[v]
            m = compare(log, [name], None, s, progress=False, seeds=1,
                        **{**overrides, **(settings or {})}).metrics[name]
            out[v].append(m)
            print(f"  {cell} seed {s} {v}: accuracy {m['association_accuracy']:.3f}, "
                  f"ATE {m['ate_rmse']:.4g}, {m['ms_per_step']:.1f} ms/step",
                  file=sys.stderr, flush=True)
    return out, log.length_unit


def fmt(values: list[float], digits: int = 3) -> str:
    s = mean_ci(values)
    if s.n < 2:
        return f"{s.mean:.{digits}f}"
    return f"{s.mean:.{digits}f} ± {s.half_width:.{digits}f}"


def table(cell: str, results: dict[str, list[dict]], unit: str) -> str:
    variants = list(results)
    first = variants[0]
    base = np.array([m["association_accuracy"] for m in results[first]])
    lines = [f"\n## {cell} (scenario+clutter per step), seeds 1-{len(base)}\n",
             f"| variant | association accuracy | per seed | minus {first} | ATE ({unit}) "
             "| false new | wrong merges | clutter merged | ms/step |",
             "|---|---|---|---|---|---|---|---|---|"]
    for v in variants:
        ms = results[v]
        acc = np.array([m["association_accuracy"] for m in ms])
        diff = "–" if v == first else fmt(list(acc - base))
        lines.append(
            f"| {v} | {fmt(list(acc))} | {' '.join(f'{a:.3f}' for a in acc)} | {diff} "
            f"| {fmt([m['ate_rmse'] for m in ms], 3 if unit == 'm' else 1)} "
            f"| {fmt([m['false_new'] for m in ms], 0)} | {fmt([m['wrong_merges'] for m in ms], 0)} "
            f"| {fmt([m['clutter_merged'] for m in ms], 0)} "
            f"| {np.mean([m['ms_per_step'] for m in ms]):.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cells", default=",".join(CELLS),
                   help="comma-separated scenario+clutter cells, e.g. dense+1,arena+0")
    p.add_argument("--seeds", type=int, default=5, help="scenario (and estimator) seeds 1 .. this")
    p.add_argument("--variants", default=",".join(DEFAULT_VARIANTS),
                   help=f"comma-separated, from: {', '.join(VARIANTS)}")
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", dest="settings",
                   help="estimator parameters added to every variant (VALUE as JSON)")
    args = p.parse_args(argv)
    try:
        settings = parse_settings(args.settings)
    except ValueError as exc:
        p.error(str(exc))
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for v in variants:
        if v not in VARIANTS:
            p.error(f"unknown variant {v!r}; known: {', '.join(VARIANTS)}")
    for key in settings:   # a key none of the variants' estimators has would change nothing
        if not any(key in params_class(VARIANTS[v][0]).model_fields for v in variants):
            p.error(f"--set {key}: none of the variants' estimators has this parameter")
    seeds = list(range(1, args.seeds + 1))
    t0 = time.perf_counter()
    for cell in args.cells.split(","):
        try:
            results = run_cell(cell, seeds, variants, settings)
        except ConfigError as exc:   # a --set key or value the estimator refuses
            p.exit(2, f"{p.prog}: error: {exc}\n")
        print(table(cell, *results), flush=True)
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
