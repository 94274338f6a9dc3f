"""How the default scenario was chosen: the arena's sensor noise against the association ceiling
and the estimators' differences.

For each candidate (sigma_range, sigma_bearing) of the arena (everything else as in
``data/scenarios/arena_hard.toml``) and each scenario seed 1 .. S: the log's association ceiling
(nearest neighbour given the true pose and map, ``comparisons.metrics.difficulty``) and one run
of FastSLAM (per-particle association), EKF-SLAM (one association sequence) and the GTSAM
smoother; reported as the mean over the seeds with the 95 % t-interval
(``comparisons.metrics.aggregate.mean_ci``), and the paired differences against EKF-SLAM on the
same logs (the interval of the mean difference: what "measurably differ" means here). The numbers
are in data/scenarios/README.md.

    python benchmarks/default_scenario.py [--seeds 10] [--runs 5]

``--runs``: the scenario seeds the estimators run on (the ceiling uses all ``--seeds``).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from comparisons.harness import compare
from comparisons.metrics.aggregate import mean_ci
from comparisons.metrics.difficulty import log_association_ceiling
from comparisons.simulator import load_scenario, simulate_seeded
from comparisons.simulator.scenario import SCENARIO_DIR

CANDIDATES = ((200.0, 15.0), (100.0, 15.0), (150.0, 10.0), (200.0, 5.0))
ESTIMATORS = ("fastslam", "ekf", "gtsam")
KEYS = ("association_accuracy", "ate_rmse", "map_gospa")


def candidate(folder: Path, sigma_range: float, sigma_bearing_deg: float):
    path = folder / f"arena_{sigma_range:g}_{sigma_bearing_deg:g}.toml"
    path.write_text(f'base = "{SCENARIO_DIR / "arena_hard.toml"}"\n'
                    f'name = "arena_{sigma_range:g}mm_{sigma_bearing_deg:g}deg"\n'
                    f"[sensor]\nsigma_range = {sigma_range}\n"
                    f"sigma_bearing_deg = {sigma_bearing_deg}\n")
    return load_scenario(path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="scenario seeds for the ceiling")
    ap.add_argument("--runs", type=int, default=5, help="scenario seeds for the estimators")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for sr, sb in CANDIDATES:
            sc = candidate(Path(tmp), sr, sb)
            ceil = []
            per: dict[str, dict[str, list[float]]] = {n: {k: [] for k in KEYS} for n in ESTIMATORS}
            for seed in range(1, args.seeds + 1):
                log = simulate_seeded(sc, seed)
                ceil.append(log_association_ceiling(log).nearest)
                if seed <= args.runs:
                    res = compare(log, list(ESTIMATORS), seed=seed, seeds=1, progress=False)
                    for n in ESTIMATORS:
                        for k in KEYS:
                            per[n][k].append(res.metrics[n][k])
            parts = [f"sigma {sr:g} mm / {sb:g} deg: ceiling {mean_ci(ceil).text(3)}"]
            for n in ESTIMATORS:
                parts.append(f"  {n:9s} " + "  ".join(f"{k} {mean_ci(per[n][k]).text(3)}"
                                                     for k in KEYS))
            for n in ESTIMATORS:
                if n == "ekf":
                    continue
                diffs = []
                for k in KEYS:
                    pairs = [a - b for a, b in zip(per[n][k], per["ekf"][k], strict=True)
                             if a is not None and b is not None]
                    diffs.append(f"{k} {mean_ci(pairs).text(3)}")
                parts.append(f"  {n} - ekf (paired): " + "  ".join(diffs))
            print("\n".join(parts), flush=True)


if __name__ == "__main__":
    main()
