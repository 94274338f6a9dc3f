"""``slam-compare sweep CONFIG.toml --out DIR``: a Monte Carlo sweep, resumable, then its report.

Runs every trial of the sweep (see ``comparisons/sweep/config.py`` for the schema) that is not yet
in ``DIR/results.jsonl``, on ``--workers`` local processes (default: every core) or on a Dask
cluster (``--dask ADDRESS``, or ``--dask local`` for a LocalCluster), then writes
``DIR/report.html`` and ``DIR/summary.md``. Running the same command again resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", type=Path, help="sweep configuration (TOML)")
    p.add_argument("--out", type=Path, required=True, help="results folder (resumed if it exists)")
    p.add_argument("--workers", type=int, help="local worker processes (default: the number of "
                   "cores); with --dask local, the number of Dask workers")
    p.add_argument("--dask", metavar="ADDRESS|local",
                   help="run the trials on a Dask cluster: a scheduler address, or 'local'")
    p.add_argument("--no-report", action="store_true", help="only run the trials")


def main(args: argparse.Namespace) -> int:
    from comparisons.errors import InputError
    from comparisons.sweep import build_sweep_report, load_sweep, run_sweep

    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    sweep = load_sweep(args.config)
    outcome = run_sweep(sweep, args.out, workers=args.workers, dask=args.dask)
    print(f"sweep {sweep.name}: {outcome.total} trials, {outcome.skipped} already done, "
          f"{outcome.ran} run now, {outcome.failed} of them failed; {args.out / 'results.jsonl'}")
    if not args.no_report:
        paths = build_sweep_report(args.out)
        print(f"wrote {paths['html']} and {paths['summary']}")
    return 0
