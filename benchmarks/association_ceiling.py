"""Association ceiling of the shipped logs, and of the arena at other sensor noise levels.

The ceiling (comparisons/metrics/difficulty.py) is the share of landmark observations that
nearest neighbour (Mahalanobis, S = Q), the likelihood rule and the 99 % chi-square gate
associate correctly when given the true poses and the true map: an upper bound for any
estimator on the log.

    PYTHONPATH=. python benchmarks/association_ceiling.py [--mrclam ../shared/data/mrclam_dataset6]
        [--seeds 10] [--sigma-range 50 100 200] [--sigma-bearing-deg 5 10 15]

(from the repository root; PYTHONPATH=. makes this checkout's packages the ones imported)

prints (1) the ceiling of MRCLAM dataset 6 robots 1, 2, 4 with the reader's sensor constants,
(2) that of the simulated scenarios arena, dense and clutter (seed 1, and the mean over the
seeds), and (3) a table of the arena's ceiling for candidate sensor noise levels (sigma_range x
sigma_bearing; the scenario's min_likelihood rule follows the noise), the mean over the seeds.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from comparisons.metrics.difficulty import AssociationCeiling, log_association_ceiling
from comparisons.simulator import Scenario, load_scenario, simulate

SIGMA_RANGES = (50.0, 100.0, 200.0)  # mm, the arena's unit
SIGMA_BEARINGS_DEG = (5.0, 10.0, 15.0)
RULES = ("nearest", "likelihood", "gated", "ambiguous")


def scenario_ceilings(scenario: Scenario, seeds: range) -> list[AssociationCeiling]:
    """The ceiling of the scenario's log for each seed (numpy.random.default_rng(seed))."""
    return [log_association_ceiling(simulate(scenario, np.random.default_rng(s))) for s in seeds]


def with_sensor_noise(scenario: Scenario, sigma_range: float, sigma_bearing: float) -> Scenario:
    """The scenario with other sensor sigmas (length unit, rad); everything else unchanged."""
    sensor = replace(scenario.sensor, sigma_range=sigma_range, sigma_bearing=sigma_bearing)
    return replace(scenario, sensor=sensor)


def noise_table(scenario: Scenario, sigma_ranges: tuple[float, ...],
                sigma_bearings: tuple[float, ...], seeds: range) -> list[dict[str, float]]:
    """Mean ceiling over the seeds for each (sigma_range, sigma_bearing) pair."""
    rows = []
    for sr in sigma_ranges:
        for sb in sigma_bearings:
            cs = scenario_ceilings(with_sensor_noise(scenario, sr, sb), seeds)
            rows.append({"sigma_range": sr, "sigma_bearing": sb,
                         **{k: float(np.mean([getattr(c, k) for c in cs])) for k in RULES},
                         "scored": float(np.mean([c.scored for c in cs]))})
    return rows


def _row(name: str, c: AssociationCeiling | dict) -> str:
    get = (lambda k: c[k]) if isinstance(c, dict) else (lambda k: getattr(c, k))
    return (f"| {name} | {get('scored'):.0f} | " + " | ".join(f"{get(k):.3f}" for k in RULES)
            + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mrclam", type=Path, default=Path("../shared/data/mrclam_dataset6"),
                    help="MRCLAM dataset 6 folder (skipped when missing)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--sigma-range", type=float, nargs="+", default=SIGMA_RANGES,
                    help="candidate range sigmas (mm)")
    ap.add_argument("--sigma-bearing-deg", type=float, nargs="+", default=SIGMA_BEARINGS_DEG,
                    help="candidate bearing sigmas (deg)")
    args = ap.parse_args()
    seeds = range(1, args.seeds + 1)
    header = "| log | scored | nearest | likelihood | gated 99 % | ambiguous |\n|---|---|---|---|---|---|"

    print(header)
    if (args.mrclam / "Robot1_Odometry.dat").is_file():
        from comparisons.logs import read_log

        for robot in (1, 2, 4):
            log = read_log(str(args.mrclam), robot=robot)
            print(_row(f"MRCLAM ds6 robot {robot}", log_association_ceiling(log)))
    for name in ("arena", "dense", "clutter"):
        scenario = load_scenario(name)
        cs = scenario_ceilings(scenario, seeds)
        print(_row(f"{name} seed 1", cs[0]))
        mean = {k: float(np.mean([getattr(c, k) for c in cs])) for k in (*RULES, "scored")}
        print(_row(f"{name} mean of {len(cs)} seeds", mean))

    print("\narena, other sensor noise (mean over the seeds)\n")
    print("| sigma_range | sigma_bearing | nearest | likelihood | gated 99 % | ambiguous |\n"
          "|---|---|---|---|---|---|")
    for r in noise_table(load_scenario("arena"), tuple(args.sigma_range),
                         tuple(math.radians(b) for b in args.sigma_bearing_deg), seeds):
        print(f"| {r['sigma_range']:.0f} mm | {math.degrees(r['sigma_bearing']):.0f} deg | "
              + " | ".join(f"{r[k]:.3f}" for k in RULES) + " |")


if __name__ == "__main__":
    main()
