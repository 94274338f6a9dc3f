"""FastSLAM 2.0 against FastSLAM 1.0: accuracy per particle, on simulated and real logs.

Every run goes through ``comparisons.harness.compare`` (what ``slam-compare run`` measures; the
estimators' random streams are ``stream_rng(seed, name)``). Groups (``--groups``, default all):

    arena   the arena scenario with a sensor far more accurate than the motion: sensor noise
            18 mm / 2 deg (the Lego log's measured residuals), motion noise 0.35 / 0.6 (the
            lecture's factors), drawn and assumed alike; scenario seeds 1-5 (the estimator seed
            equals the scenario seed). FastSLAM 1.0 with 100 particles, FastSLAM 2.0
            with 1 / 10, dead reckoning for scale; with the parameters' default
            association (likelihood against min_likelihood) and with the Mahalanobis gate.
    lego    the Lego log, 25 particles, seeds 1-5, the log's own constants.
    mrclam  MRCLAM dataset 6 robots 1, 2, 4 with data/configs/mrclam.toml, seeds 1-5, both
            FastSLAM versions at the same particle count (``--mrclam-particles``, default 1000,
            the configuration's FastSLAM 2.0 setting; its FastSLAM 1.0 runs 3000).
    speed   ms per step on the Lego log at 25 / 100 / 1000 particles (seed 1; a shared machine
            makes these noisy: the median of ``--repeats`` runs).

Tables: mean with the 95 % t-interval over seeds (mean +- t_{0.975, n-1} s / sqrt(n)).

    python benchmarks/fastslam2_study.py --data ../shared/data --groups arena,lego
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from comparisons.config import RunConfig, load_config  # noqa: E402
from comparisons.harness import compare  # noqa: E402
from comparisons.logs import read_log  # noqa: E402
from comparisons.simulator import load_scenario  # noqa: E402
from comparisons.simulator.simulate import simulate_seeded  # noqa: E402

SEEDS = (1, 2, 3, 4, 5)
GROUPS = ("arena", "lego", "mrclam", "speed")


def t_interval(values: list[float]) -> tuple[float, float]:
    """Mean and the half-width of its 95 % Student-t interval."""
    from scipy.stats import t

    x = np.asarray(values, dtype=float)
    if len(x) < 2:
        return float(x.mean()), math.nan
    return float(x.mean()), float(t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x)))


def fmt(values: list[float], digits: int = 1) -> str:
    mean, half = t_interval(values)
    return f"{mean:.{digits}f} +- {half:.{digits}f}"


def run(log: Any, name: str, seed: int, cfg: RunConfig | None = None, **params: Any
        ) -> dict[str, Any]:
    """One run of ``name`` with estimator seed ``seed`` (``compare`` with seeds=1)."""
    return compare(log, [name], cfg or RunConfig(), seed, progress=False, seeds=1,
                   **params).metrics[name]


def arena_scenario():
    """The arena with the Lego log's measured sensor noise and the lecture's motion noise."""
    scenario = load_scenario("arena")
    sensor = dataclasses.replace(scenario.sensor, sigma_range=18.0,
                                 sigma_bearing=math.radians(2.0))
    motion = dataclasses.replace(scenario.motion, motion_factor=0.35, turn_factor=0.6)
    return dataclasses.replace(scenario, sensor=sensor, motion=motion)


def arena() -> None:
    scenario = arena_scenario()
    logs = {s: simulate_seeded(scenario, s) for s in SEEDS}
    rows = [("deadreckoning", 1, "likelihood")] + [
        (name, P, association) for association in ("likelihood", "mahalanobis")
        for name, P in (("fastslam", 100), ("fastslam2", 10), ("fastslam2", 1))]
    print("\n## arena: sensor 18 mm / 2 deg, motion 0.35 / 0.6, scenario seeds 1-5\n")
    print("| estimator | particles | association | ATE online (mm) | ATE final (mm) "
          "| per seed (online) | landmarks | spurious | ms/step |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, P, association in rows:
        ms = [run(logs[s], name, s, particles=P, association=association) for s in SEEDS]
        online = [m["ate_rmse_online"] for m in ms]
        print(f"| {name} | {P if name != 'deadreckoning' else '-'} "
              f"| {association if name != 'deadreckoning' else '-'} | {fmt(online)} "
              f"| {fmt([m['ate_rmse'] for m in ms])} | {' '.join(f'{v:.0f}' for v in online)} "
              f"| {' '.join(str(m['landmarks']) for m in ms)} "
              f"| {' '.join(str(m['spurious']) for m in ms)} "
              f"| {np.mean([m['ms_per_step'] for m in ms]):.2f} |", flush=True)


def lego(data: Path) -> None:
    log = read_log(data / "lego_robot", format="lego")
    print("\n## Lego log, 25 particles, seeds 1-5\n")
    print("| estimator | assignment | ATE online (mm) | ATE final (mm) | per seed (online) "
          "| landmarks | spurious | map RMSE (mm) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, assignment in [(n, a) for n in ("fastslam", "fastslam2")
                             for a in ("exclusive", "sequential")]:
        ms = [run(log, name, s, particles=25, assignment=assignment) for s in SEEDS]
        online = [m["ate_rmse_online"] for m in ms]
        print(f"| {name} | {assignment} | {fmt(online)} | {fmt([m['ate_rmse'] for m in ms])} "
              f"| {' '.join(f'{v:.1f}' for v in online)} "
              f"| {' '.join(str(m['landmarks']) for m in ms)} "
              f"| {' '.join(str(m['spurious']) for m in ms)} "
              f"| {fmt([m['map_rmse'] for m in ms])} |", flush=True)


def mrclam(data: Path, particles: int, robots: tuple[int, ...] = (1, 2, 4),
           seeds: tuple[int, ...] = SEEDS) -> None:
    cfg = load_config(ROOT / "data" / "configs" / "mrclam.toml")
    print(f"\n## MRCLAM dataset 6, data/configs/mrclam.toml, {particles} particles, "
          f"seeds {', '.join(map(str, seeds))}\n")
    print("| robot | estimator | assignment | ATE online (m) | ATE final (m) "
          "| association accuracy | landmarks | ms/step |")
    print("|---|---|---|---|---|---|---|---|")
    for robot in robots:
        log = read_log(data / "mrclam_dataset6", format="mrclam", robot=robot)
        for name, assignment in [(n, a) for n in ("fastslam", "fastslam2")
                                 for a in ("exclusive", "sequential")]:
            ms = [run(log, name, s, cfg, particles=particles, assignment=assignment)
                  for s in seeds]
            print(f"| {robot} | {name} | {assignment} "
                  f"| {fmt([m['ate_rmse_online'] for m in ms], 3)} "
                  f"| {fmt([m['ate_rmse'] for m in ms], 3)} "
                  f"| {fmt([m['association_accuracy'] for m in ms], 3)} "
                  f"| {' '.join(str(m['landmarks']) for m in ms)} "
                  f"| {np.mean([m['ms_per_step'] for m in ms]):.2f} |", flush=True)


def speed(data: Path, repeats: int) -> None:
    log = read_log(data / "lego_robot", format="lego")
    print(f"\n## ms per step on the Lego log (median of {repeats} runs, seed 1)\n")
    print("| particles | fastslam | fastslam2 | ratio |")
    print("|---|---|---|---|")
    for P in (25, 100, 1000):
        t = {}
        for name in ("fastslam", "fastslam2"):
            t[name] = float(np.median([run(log, name, 1, particles=P)["ms_per_step"]
                                       for _ in range(repeats)]))
        print(f"| {P} | {t['fastslam']:.2f} | {t['fastslam2']:.2f} "
              f"| {t['fastslam2'] / t['fastslam']:.1f} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data",
                   help="folder with lego_robot/ and mrclam_dataset6/")
    p.add_argument("--groups", default=",".join(GROUPS), help=f"comma-separated: {GROUPS}")
    p.add_argument("--mrclam-particles", type=int, default=1000)
    p.add_argument("--mrclam-robots", default="1,2,4", help="comma-separated robot numbers")
    p.add_argument("--mrclam-seeds", type=int, default=len(SEEDS), help="seeds 1 .. this")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    for group in args.groups.split(","):
        if group == "arena":
            arena()
        elif group == "lego":
            lego(args.data)
        elif group == "mrclam":
            mrclam(args.data, args.mrclam_particles,
                   tuple(int(r) for r in args.mrclam_robots.split(",")),
                   tuple(range(1, args.mrclam_seeds + 1)))
        elif group == "speed":
            speed(args.data, args.repeats)
        else:
            p.error(f"unknown group {group!r}; known: {', '.join(GROUPS)}")
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
