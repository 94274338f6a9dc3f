"""slam-compare's harness: logs, simulator, runs, metrics, plots, reports and the CLI.

The public Python API is the pipeline's entry point::

    from comparisons import compare
    result = compare("arena", estimators=["ekf", "gtsam"], seed=0)   # a scenario, folder or Log
    result.table()            # metrics, one row per estimator (pandas DataFrame)
    result.traces["ekf"]      # what the estimator did, step by step
    result.write("out/")      # metrics.json, trajectories, figures and report.html
"""

from __future__ import annotations

from typing import Any

__all__ = ["Comparison", "LogSpec", "compare"]


def __getattr__(name: str) -> Any:
    # The harness pulls in numpy, scipy and the metrics: load it on first use, so that the CLI
    # and ``import comparisons.errors`` stay fast.
    if name in __all__:
        from . import harness

        return getattr(harness, name)
    raise AttributeError(name)
