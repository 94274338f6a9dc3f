"""The self-contained HTML report and the Markdown summary of a comparison, and the saved data
they are rebuilt from (``slam-compare report DIR``).

Typical use by the harness::

    context = save_run_data(out_dir, log, traces, metrics, config, validation=summary)
    build_report(out_dir, context)            # out_dir/report.html, summary.md, figures/

and later, with no estimator re-run::

    build_report(out_dir, load_run_data(out_dir))
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..logs.log import Log
from ..trace import Trace
from .data import (
    DATA_JSON,
    DATA_NPZ,
    ReportContext,
    load_run_data,
    save_run_data,
    software_versions,
)
from .html import REPORT_HTML, SUMMARY_MD, build_report, metrics_table, summary_markdown
from .stepview import step_view_data


def write_report(out_dir: str | Path, log: Log, traces: Mapping[str, Trace],
                 metrics: Mapping[str, Any], config: Mapping[str, Any], *,
                 validation: Mapping[str, Any] | None = None) -> Path:
    """Save the report data and build the report in ``out_dir``; returns report.html's path."""
    context = save_run_data(out_dir, log, traces, metrics, config, validation=validation)
    return build_report(out_dir, context)


__all__ = [
    "DATA_JSON",
    "DATA_NPZ",
    "REPORT_HTML",
    "SUMMARY_MD",
    "ReportContext",
    "build_report",
    "load_run_data",
    "metrics_table",
    "save_run_data",
    "software_versions",
    "step_view_data",
    "summary_markdown",
    "write_report",
]
