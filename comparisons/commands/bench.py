"""``slam-compare bench``: FastSLAM's speed, milliseconds per step at several particle counts,
beside a plain per-particle implementation measured in the same process and the Gaussian
estimators' milliseconds per step; with ``--clutter N``, every estimator's milliseconds per step
under heavy clutter.

Each particle count runs the whole log ``--repeat`` times through ``comparisons.runner`` and
reports the fastest run that ran to the end (``Trace.ms_per_step``: predict + correct +
estimate, the filter loop only; a failed run only when every repeat failed, with its status and
its ms over the steps it ran) as ms per step, the whole-log time and microseconds per
particle-step, for FastSLAM 1.0 with each of ``--kernels`` (the compiled numba kernel and the
vectorised numpy path) and FastSLAM 2.0.
Before any timing, the numba kernel runs once on the log's first steps, so that its compilation
(or the load of its on-disk cache) is not in the figures; the output gives that warm-up time
apart.

The reference, "x plain", is ``fastslam.plain.PlainFastSLAM`` (one Python object per particle,
loops over particles and landmarks, deepcopy on resampling; the same filter) with
``--plain-particles`` particles (default 25) over the first ``--plain-steps`` steps (default:
the whole log), timed like the rows (predict + correct + estimate per step), in microseconds per
particle-step; each row's "x plain" is that figure over the row's.

``--per-step`` (default ekf gtsam): those estimators' ms per step on the same log (fastest of
``--repeat`` runs, the step loop; the smoother's final ``finish`` apart).

``--clutter N`` (``benchmarks/heavy_clutter.py``): the simulated ``arena`` cut to its first
``--steps`` steps (default 30) with Poisson clutter of mean N per step, each of ``--estimators``
(default: the harness's default set and fastslam2) run once with default parameters; per
estimator the step loop's ms per step, the slowest step, the ``finish`` seconds, the final
map's landmarks and the status.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from comparisons.logs import FORMATS, Log
from comparisons.trace import Trace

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


# The particle filters the particle benchmark measures side by side.
PARTICLE_ESTIMATORS = ("fastslam", "fastslam2")
KERNELS = ("numba", "numpy")
# The plain implementation's particles: enough for resampling to matter, few enough that the
# whole Lego log takes seconds, not minutes (its cost per particle-step hardly depends on P).
PLAIN_PARTICLES = 25
PER_STEP_ESTIMATORS = ("ekf", "gtsam")
# The warm-up's cut of the log and particles: every kernel runs (new landmarks, updates,
# contested observations, resampling) within the Lego log's first 30 steps.
WARMUP_STEPS, WARMUP_PARTICLES = 30, 5


def warm_up(log: Log, seed: int = 1) -> float:
    """Run FastSLAM's numba kernel on the log's first steps, so that numba compiles it (or loads
    it from its on-disk cache) before anything is timed; FastSLAM warms the kernel up when it
    is built, and this run also takes every path of a step once. Returns the seconds it took."""
    from comparisons.config import RunConfig, build_params
    from comparisons.runner import run_estimator

    start = time.perf_counter()
    short = log.head(WARMUP_STEPS)
    for assignment in ("exclusive", "sequential"):
        params = build_params(short, RunConfig(), "fastslam", particles=WARMUP_PARTICLES,
                              kernel="numba", assignment=assignment)
        run_estimator(short, "fastslam", params, np.random.default_rng(seed))
    return time.perf_counter() - start


def plain_bench(log: Log, particles: int = PLAIN_PARTICLES, steps: int | None = None,
                seed: int = 1) -> dict:
    """The plain per-particle FastSLAM (``fastslam.plain``) with the default FastSLAM
    parameters on the first ``steps`` steps (None: all): a row with particles, steps, seconds
    and us_per_particle_step (predict + correct + estimate per step, as the runner times)."""
    from comparisons.config import RunConfig, build_params
    from fastslam.plain import PlainFastSLAM

    cut = log if steps is None else log.head(steps)
    params = build_params(cut, RunConfig(), "fastslam", particles=int(particles))
    filt = PlainFastSLAM(params, np.random.default_rng(seed))
    total = 0.0
    for k in range(cut.num_steps):
        z = cut.observations(k)
        t0 = time.perf_counter()
        filt.predict(cut.controls[k])
        filt.correct(z)
        filt.estimate()
        total += time.perf_counter() - t0
    return {"particles": int(particles), "steps": cut.num_steps, "seconds": total,
            "us_per_particle_step": 1e6 * total / (cut.num_steps * int(particles))}


def fastest(traces: list[Trace]) -> Trace:
    """The fastest of repeated runs (machines vary from run to run), among those that ran to
    the end where any did: a run that failed early is not the fast one, it is a shorter one
    (its ms per step is over the steps it ran)."""
    ok = [t for t in traces if not t.failed]
    return min(ok or traces, key=lambda t: math.inf if t.ms_per_step is None else t.ms_per_step)


def bench(log: Log, particles: list[int], repeat: int = 1, seed: int = 1,
          estimators: tuple[str, ...] = PARTICLE_ESTIMATORS,
          kernels: tuple[str, ...] = KERNELS, plain_us: float | None = None) -> list[dict]:
    """One row per particle estimator, kernel and count: estimator, kernel, particles,
    ms_per_step, log_seconds, us_per_particle_step, speedup (plain_us over the row's
    us_per_particle_step, for FastSLAM 1.0, the filter the plain implementation is; None
    without plain_us and for another filter) and status. FastSLAM 1.0 runs once per
    kernel; the other particle filters have the numpy path only. The fastest of the ``repeat``
    runs counts (:func:`fastest`)."""
    from comparisons.config import RunConfig, build_params
    from comparisons.runner import run_estimator

    rows = []
    for name in estimators:
        for kernel in (kernels if name == "fastslam" else ("numpy",)):
            for P in particles:
                extra = {"kernel": kernel} if name == "fastslam" else {}
                params = build_params(log, RunConfig(), name, particles=int(P), **extra)
                best = fastest([run_estimator(log, name, params, np.random.default_rng(seed))
                                for _ in range(max(repeat, 1))])
                ms = best.ms_per_step
                per = None if ms is None else 1000.0 * ms / P
                rows.append({"estimator": name, "kernel": kernel, "particles": int(P),
                             "ms_per_step": ms, "log_seconds": best.timings["runtime_s"],
                             "us_per_particle_step": per,
                             "speedup": None if plain_us is None or per is None
                             or name != "fastslam" else plain_us / per,
                             "status": best.final.status})
    return rows


def per_step_bench(log: Log, estimators: tuple[str, ...] = PER_STEP_ESTIMATORS,
                   repeat: int = 1, seed: int = 1) -> list[dict]:
    """One row per estimator with its default parameters: estimator, ms_per_step (fastest of
    ``repeat`` runs of the step loop), log_seconds, finish_s (of that run) and status."""
    from comparisons.config import RunConfig, build_params
    from comparisons.harness import stream_rng
    from comparisons.runner import run_estimator

    rows = []
    for name in estimators:
        params = build_params(log, RunConfig(), name)
        traces = [run_estimator(log, name, params, stream_rng(seed, name))
                  for _ in range(max(repeat, 1))]
        best = fastest(traces)
        t = best.timings
        rows.append({"estimator": name, "ms_per_step": t["ms_per_step"],
                     "log_seconds": t["runtime_s"], "finish_s": t["finish_s"],
                     "status": best.final.status})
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
        status = trace.final.status
        if done[0] < log.num_steps:
            status = f"stopped after {done[0]} of {log.num_steps} steps ({budget_s:g} s budget)"
        rows.append({"estimator": name, "steps": done[0],
                     "ms_per_step": trace.ms_per_step,
                     "max_step_ms": 1000.0 * float(np.max(trace.step_seconds)),
                     "finish_s": trace.finish_seconds,
                     "landmarks": len(trace.final.landmark_ids),
                     "status": status})
    return log, rows


def _columns(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """Rows as right-aligned columns: (key, header, format spec) each; None shows as "-"."""
    cells = [[h for _, h, _ in columns]]
    cells += [["-" if r[k] is None else format(r[k], spec) for k, _, spec in columns]
              for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(columns))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True))
                     for row in cells)


def format_clutter_table(rows: list[dict]) -> str:
    return _columns(rows, [("estimator", "estimator", ""), ("steps", "steps", "d"),
                           ("ms_per_step", "ms/step", ".2f"),
                           ("max_step_ms", "max step ms", ".1f"), ("finish_s", "finish s", ".2f"),
                           ("landmarks", "landmarks", "d"), ("status", "status", "")])


def format_table(rows: list[dict]) -> str:
    return _columns(rows, [("estimator", "estimator", ""), ("kernel", "kernel", ""),
                           ("particles", "particles", "d"),
                           ("ms_per_step", "ms/step", ".2f"), ("log_seconds", "log s", ".2f"),
                           ("us_per_particle_step", "us/particle-step", ".2f"),
                           ("speedup", "x plain", ".0f"), ("status", "status", "")])


def format_plain(row: dict) -> str:
    return (f"plain per-particle FastSLAM (fastslam/plain.py): {row['particles']} particles, "
            f"{row['steps']} steps, {row['seconds']:.2f} s: "
            f"{row['us_per_particle_step']:.1f} us per particle-step")


def format_per_step_table(rows: list[dict]) -> str:
    return _columns(rows, [("estimator", "estimator", ""), ("ms_per_step", "ms/step", ".3f"),
                           ("log_seconds", "log s", ".2f"), ("finish_s", "finish s", ".3f"),
                           ("status", "status", "")])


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
    p.add_argument("--kernels", nargs="+", choices=KERNELS, default=list(KERNELS),
                   help="FastSLAM 1.0's kernels to measure (default: numba numpy)")
    p.add_argument("--plain-particles", type=int, default=PLAIN_PARTICLES,
                   help=f"particles of the plain per-particle reference (default "
                   f"{PLAIN_PARTICLES}; 0: no reference)")
    p.add_argument("--plain-steps", type=int,
                   help="steps of the log the plain reference runs (default: all)")
    p.add_argument("--per-step", nargs="*", default=list(PER_STEP_ESTIMATORS),
                   help="estimators whose ms per step the bench also measures (default: "
                   f"{' '.join(PER_STEP_ESTIMATORS)}; none: --per-step alone)")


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
    for flag, value, least in (("--plain-particles", args.plain_particles, 0),
                               ("--plain-steps", args.plain_steps, 1)):
        if value is not None and value < least:
            raise ConfigError("bench", flag, f"must be >= {least}, got {value}")
    per_step = tuple(parse_per_step(args.per_step))
    log = build_log(LogSpec(path=str(args.log or DEFAULT_LOG), format=args.format), args.seed)
    print(f"{', '.join(names)} on {log.name}: {log.num_steps} steps, "
          f"{log.num_observations} observations")
    warm = None
    if "fastslam" in names and "numba" in args.kernels:
        warm = warm_up(log, args.seed)
        print(f"numba kernel warm-up (compilation or on-disk cache load, first "
              f"{min(WARMUP_STEPS, log.num_steps)} steps): {warm:.2f} s, not in the figures")
    plain = None
    if args.plain_particles:
        plain = plain_bench(log, args.plain_particles, args.plain_steps, args.seed)
        print(format_plain(plain))
    rows = bench(log, args.particles, repeat=args.repeat, seed=args.seed, estimators=names,
                 kernels=tuple(args.kernels),
                 plain_us=None if plain is None else plain["us_per_particle_step"])
    print(format_table(rows))
    others = per_step_bench(log, per_step, repeat=args.repeat, seed=args.seed)
    if others:
        print(format_per_step_table(others))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"log": log.name, "steps": log.num_steps,
                                         "warm_up_s": warm, "plain": plain, "rows": rows,
                                         "per_step": others}, indent=2) + "\n")
    return 0


def parse_per_step(names: list[str]) -> list[str]:
    """--per-step's names, checked: known estimators without particles."""
    from comparisons.errors import ConfigError
    from comparisons.harness import parse_estimators
    from estimators import uses_particles

    out = parse_estimators(",".join(names), "--per-step") if names else []
    for name in out:
        if uses_particles(name):
            raise ConfigError("bench", "--per-step", f"{name} has particles: the particle "
                              "table measures it (--estimators)")
    return out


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
