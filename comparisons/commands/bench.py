"""``slam-compare bench``: FastSLAM's speed, milliseconds per step at several particle counts;
with ``--clutter N``, every estimator's milliseconds per step under heavy clutter.

Each particle count runs the whole log ``--repeat`` times through ``comparisons.runner`` and
reports the fastest run (``Trace.runtime_s``: predict + correct + estimate, the filter loop only)
as ms per step, the whole-log time and microseconds per particle-step. The reference is a plain
per-particle implementation (one Python object per particle, deepcopy on resampling): about
0.4 ms per particle and step.

``--clutter N`` (``benchmarks/heavy_clutter.py``): the simulated ``arena`` cut to its first
``--steps`` steps (default 30) with Poisson clutter of mean N per step, each of ``--estimators``
(default: the harness's default set and fastslam2) run once with default parameters; per
estimator the step loop's ms per step, the slowest step, the ``finish`` seconds, the final
map's landmarks and the status.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from comparisons.logs import FORMATS, Log

# The benchmark log: the real Lego log beside the checkout (relative to the working folder).
DEFAULT_LOG = Path("../shared/data/lego_robot")

DEFAULT_PARTICLES = (25, 100, 1000, 10000)
CLUTTER_SCENARIO = "arena"
CLUTTER_STEPS = 30
CLUTTER_ESTIMATORS = ("deadreckoning", "fastslam", "fastslam2", "ekf", "gtsam")
# Wall seconds of one estimator's step loop after which the clutter benchmark stops it: an
# estimator whose cost grows with the clutter-made map would otherwise run for hours.
CLUTTER_BUDGET_S = 60.0


class BudgetExceeded(Exception):
    """Raised between two steps when an estimator has used up the clutter benchmark's budget."""
PLAIN_MS_PER_PARTICLE_STEP = 0.4
# The particle filters the particle benchmark measures side by side.
PARTICLE_ESTIMATORS = ("fastslam", "fastslam2")


def bench(log: Log, particles: list[int], repeat: int = 1, seed: int = 1,
          estimators: tuple[str, ...] = PARTICLE_ESTIMATORS) -> list[dict]:
    """One row per particle estimator and count: estimator, particles, ms_per_step,
    log_seconds, us_per_particle_step, speedup (against PLAIN_MS_PER_PARTICLE_STEP)."""
    from comparisons.config import RunConfig, build_params
    from comparisons.runner import run_estimator

    rows = []
    for name in estimators:
        for P in particles:
            params = build_params(log, RunConfig(), name, particles=int(P))
            best = min(run_estimator(log, name, params, np.random.default_rng(seed)).runtime_s
                       for _ in range(max(repeat, 1)))
            ms = 1000.0 * best / log.num_steps
            per = 1000.0 * ms / P
            rows.append({"estimator": name, "particles": int(P), "ms_per_step": ms,
                         "log_seconds": best, "us_per_particle_step": per,
                         "speedup": 1000.0 * PLAIN_MS_PER_PARTICLE_STEP / per})
    return rows


def clutter_bench(clutter: float, steps: int = CLUTTER_STEPS,
                  estimators: list[str] | tuple[str, ...] = CLUTTER_ESTIMATORS, seed: int = 1,
                  particles: int | None = None, budget_s: float = CLUTTER_BUDGET_S
                  ) -> tuple[Log, list[dict]]:
    """The clutter log (module docstring) and one row per estimator: estimator, steps (run
    before the budget ran out), ms_per_step (over those steps), max_step_ms, finish_s,
    landmarks, status."""
    import time

    from comparisons.config import RunConfig, build_params
    from comparisons.harness import LogSpec, build_log, parse_estimators, stream_rng
    from comparisons.runner import run_estimator

    names = parse_estimators(",".join(estimators))
    spec = LogSpec(scenario=CLUTTER_SCENARIO, scenario_seed=seed,
                   scenario_changes={"scenario.steps": int(steps)},
                   perturb={"clutter_rate": float(clutter)})
    log = build_log(spec, seed)
    rows = []
    for name in names:
        overrides = {} if particles is None else {"particles": int(particles)}
        params = build_params(log, RunConfig(), name, **overrides)
        start = time.perf_counter()
        done = [0]

        def on_step(k: int, start: float = start, done: list[int] = done) -> None:
            done[0] = k + 1
            if k + 1 < log.num_steps and time.perf_counter() - start > budget_s:
                raise BudgetExceeded(f"stopped after {k + 1} steps: over the {budget_s:g} s "
                                     "budget")

        trace = run_estimator(log, name, params, stream_rng(seed, name), on_step=on_step)
        steps_run = max(done[0], 1)
        status = trace.final.status
        if done[0] < log.num_steps:
            status = f"stopped after {done[0]} of {log.num_steps} steps ({budget_s:g} s budget)"
        rows.append({"estimator": name, "steps": done[0],
                     "ms_per_step": 1000.0 * trace.runtime_s / steps_run,
                     "max_step_ms": 1000.0 * float(np.max(trace.step_seconds)),
                     "finish_s": trace.finish_seconds,
                     "landmarks": len(trace.final.landmark_ids),
                     "status": status})
    return log, rows


def _columns(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """Rows as right-aligned columns: (key, header, format spec) each."""
    cells = [[h for _, h, _ in columns]]
    cells += [[format(r[k], spec) for k, _, spec in columns] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True))
                     for row in cells)


def format_clutter_table(rows: list[dict]) -> str:
    return _columns(rows, [("estimator", "estimator", ""), ("steps", "steps", "d"),
                           ("ms_per_step", "ms/step", ".2f"),
                           ("max_step_ms", "max step ms", ".1f"), ("finish_s", "finish s", ".2f"),
                           ("landmarks", "landmarks", "d"), ("status", "status", "")])


def format_table(rows: list[dict]) -> str:
    return _columns(rows, [("estimator", "estimator", ""), ("particles", "particles", "d"),
                           ("ms_per_step", "ms/step", ".2f"), ("log_seconds", "log s", ".2f"),
                           ("us_per_particle_step", "us/particle-step", ".2f"),
                           ("speedup", "x plain", ".0f")])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log", type=Path, help=f"log folder (default: {DEFAULT_LOG})")
    p.add_argument("--format", choices=FORMATS, help="force the log format")
    p.add_argument("--particles", type=int, nargs="+", default=list(DEFAULT_PARTICLES),
                   help="particle counts (default: 25 100 1000 10000)")
    p.add_argument("--repeat", type=int, default=3,
                   help="runs per count; the fastest counts (default 3: machines vary run to run)")
    p.add_argument("--seed", type=int, default=1, help="seed of FastSLAM's randomness")
    p.add_argument("--json", type=Path, help="also write the table as JSON to this file")
    p.add_argument("--clutter", type=float, help="instead: every estimator on the simulated "
                   "arena with this many false detections per step (Poisson mean), ms per step")
    p.add_argument("--steps", type=int, help=f"with --clutter: steps of the arena (default "
                   f"{CLUTTER_STEPS})")
    p.add_argument("--estimators", help="comma-separated names (default: "
                   f"{','.join(PARTICLE_ESTIMATORS)}; with --clutter: "
                   f"{','.join(CLUTTER_ESTIMATORS)})")


def main(args: argparse.Namespace) -> int:
    from comparisons.errors import ConfigError
    from comparisons.harness import LogSpec, build_log

    if args.clutter is None:
        if args.steps is not None:
            raise ConfigError("bench", "--steps", "only with --clutter")
    else:
        return clutter_main(args)

    names = PARTICLE_ESTIMATORS
    if args.estimators is not None:
        from comparisons.harness import parse_estimators
        from estimators import uses_particles

        names = tuple(parse_estimators(args.estimators))
        for name in names:
            if not uses_particles(name):
                raise ConfigError("bench", "--estimators", f"{name} has no particles; the "
                                  "particle benchmark takes particle filters (or use --clutter)")
    log = build_log(LogSpec(path=str(args.log or DEFAULT_LOG), format=args.format), args.seed)
    rows = bench(log, args.particles, repeat=args.repeat, seed=args.seed, estimators=names)
    print(f"{', '.join(names)} on {log.name}: {log.num_steps} steps, "
          f"{log.num_observations} observations")
    print(format_table(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"log": log.name, "steps": log.num_steps,
                                         "rows": rows}, indent=2) + "\n")
    return 0


def clutter_main(args: argparse.Namespace) -> int:
    """``bench --clutter N``: the clutter table (module docstring)."""
    from comparisons.errors import ConfigError

    if args.log is not None or args.format is not None:
        raise ConfigError("bench", "--log" if args.log is not None else "--format",
                          "--clutter runs on the simulated arena, not on a log")
    particles = None
    if args.particles != list(DEFAULT_PARTICLES):  # given on the command line
        if len(args.particles) != 1:
            raise ConfigError("bench", "--particles", "give one particle count with --clutter")
        particles = args.particles[0]
    estimators = CLUTTER_ESTIMATORS if args.estimators is None else args.estimators.split(",")
    log, rows = clutter_bench(args.clutter, args.steps or CLUTTER_STEPS, estimators,
                              seed=args.seed, particles=particles)
    print(f"{log.name}: {log.num_steps} steps, {log.num_observations} observations, clutter "
          f"{args.clutter:g} per step")
    print(format_clutter_table(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"log": log.name, "steps": log.num_steps,
                                         "clutter": args.clutter, "rows": rows}, indent=2) + "\n")
    return 0
