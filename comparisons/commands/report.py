"""``slam-compare report DIR``: rebuild report.html and summary.md from the results saved in DIR
(no estimator is re-run)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("results", metavar="DIR", type=Path,
                        help="results folder written by `slam-compare run` or `slam-compare sweep`")
    parser.add_argument("--out", type=Path, default=None, metavar="OUT",
                        help="write a run's report here instead of into DIR (sweeps: always DIR)")


def main(args: argparse.Namespace) -> int:
    from ..report import build_report, load_run_data
    from ..sweep import build_sweep_report, is_sweep_folder

    if is_sweep_folder(args.results):  # a sweep folder: rebuilt from results.jsonl, in place
        if args.out is not None:
            from ..errors import InputError

            raise InputError(f"report: --out: a sweep's report is rebuilt in its own folder "
                             f"({args.results}); leave --out out")
        paths = build_sweep_report(args.results)
        print(f"wrote {paths['html']} and {paths['summary']}")
        return 0
    context = load_run_data(args.results)
    path = build_report(args.out or args.results, context)
    print(f"wrote {path} and {path.parent / 'summary.md'}")
    return 0
