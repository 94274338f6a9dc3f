"""``slam-compare bench``: FastSLAM's speed, milliseconds per step at several particle counts.

Each particle count runs the whole log ``--repeat`` times through ``comparisons.runner`` and
reports the fastest run (``Trace.runtime_s``: predict + correct + estimate, the filter loop only)
as ms per step, the whole-log time and microseconds per particle-step. The reference is a plain
per-particle implementation (one Python object per particle, deepcopy on resampling): about
0.4 ms per particle and step.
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
PLAIN_MS_PER_PARTICLE_STEP = 0.4


def bench(log: Log, particles: list[int], repeat: int = 1, seed: int = 1) -> list[dict]:
    """One row per particle count: particles, ms_per_step, log_seconds, us_per_particle_step,
    speedup (against PLAIN_MS_PER_PARTICLE_STEP)."""
    from comparisons.config import RunConfig, build_params
    from comparisons.runner import run_estimator

    rows = []
    for P in particles:
        params = build_params(log, RunConfig(), "fastslam", particles=int(P))
        best = min(run_estimator(log, "fastslam", params, np.random.default_rng(seed)).runtime_s
                   for _ in range(max(repeat, 1)))
        ms = 1000.0 * best / log.num_steps
        per = 1000.0 * ms / P
        rows.append({"particles": int(P), "ms_per_step": ms, "log_seconds": best,
                     "us_per_particle_step": per,
                     "speedup": 1000.0 * PLAIN_MS_PER_PARTICLE_STEP / per})
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [f"{'particles':>9}  {'ms/step':>9}  {'log s':>8}  {'us/particle-step':>16}  "
             f"{'x plain':>8}"]
    for r in rows:
        lines.append(f"{r['particles']:>9}  {r['ms_per_step']:>9.2f}  {r['log_seconds']:>8.2f}  "
                     f"{r['us_per_particle_step']:>16.2f}  {r['speedup']:>8.0f}")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log", type=Path, help=f"log folder (default: {DEFAULT_LOG})")
    p.add_argument("--format", choices=FORMATS, help="force the log format")
    p.add_argument("--particles", type=int, nargs="+", default=list(DEFAULT_PARTICLES),
                   help="particle counts (default: 25 100 1000 10000)")
    p.add_argument("--repeat", type=int, default=3,
                   help="runs per count; the fastest counts (default 3: machines vary run to run)")
    p.add_argument("--seed", type=int, default=1, help="seed of FastSLAM's randomness")
    p.add_argument("--json", type=Path, help="also write the table as JSON to this file")


def main(args: argparse.Namespace) -> int:
    from comparisons.harness import LogSpec, build_log

    log = build_log(LogSpec(path=str(args.log or DEFAULT_LOG), format=args.format), args.seed)
    rows = bench(log, args.particles, repeat=args.repeat, seed=args.seed)
    print(f"FastSLAM on {log.name}: {log.num_steps} steps, {log.num_observations} observations")
    print(format_table(rows))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"log": log.name, "steps": log.num_steps,
                                         "rows": rows}, indent=2) + "\n")
    return 0
