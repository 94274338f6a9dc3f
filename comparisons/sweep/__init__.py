"""Association-robustness sweeps: seeded trials over a grid of conditions, run on local
processes or a Dask cluster, stored append-only in ``DIR/results.jsonl``, summarised as
robustness curves in ``DIR/report.html`` and ``DIR/summary.md``.

    sweep = load_sweep("data/experiments/smoke.toml")   # config.py: the schema
    run_sweep(sweep, "S", workers=2)                    # execute.py; resumes what is there
    build_sweep_report("S")                             # report.py; from results.jsonl alone
"""

from pathlib import Path

from .config import SweepConfig, Trial, expand_trials, load_sweep, parse_sweep, trial_id
from .execute import SweepOutcome, run_sweep
from .store import RESULTS, ResultStore, is_sweep_folder, read_results
from .trial import comparable, run_trial


def build_sweep_report(folder: str | Path) -> dict[str, Path]:
    """Write DIR/report.html, DIR/summary.md and DIR/figures/ from DIR/results.jsonl (see
    report.py; imported here only when called, so that workers never load matplotlib)."""
    from .report import build_sweep_report as build

    return build(folder)

__all__ = ["RESULTS", "ResultStore", "SweepConfig", "SweepOutcome", "Trial", "build_sweep_report",
           "comparable", "expand_trials", "is_sweep_folder", "load_sweep", "parse_sweep",
           "read_results", "run_sweep", "run_trial", "trial_id"]
