"""The sweep report: ``DIR/report.html`` (one self-contained page: figures embedded as base64 PNG,
inline stylesheet, no scripts) and ``DIR/summary.md``, both rebuilt from ``DIR/results.jsonl``
alone (``DIR/sweep.json``, when present, adds the sweep's name, source and the pairs of its
``compare`` list, whose seed-by-seed differences get a section of their own, and says which of
the recorded trials are the current sweep file's, under which labels and with which
divergence thresholds: :func:`current_records`)."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

from comparisons.results import atomic_write_text

from .analysis import (
    AXIS_NAMES,
    CURVE_METRICS,
    Curve,
    Overview,
    PairedCell,
    by_pair,
    cell_text,
    curves,
    findings,
    nees_curves,
    overview,
    paired,
    paired_findings,
)
from .plots import write_figures, write_paired_figures
from .store import RESULTS, is_sweep_folder, read_results

REPORT_HTML = "report.html"
SUMMARY_MD = "summary.md"
FIGURES_DIR = "figures"
SWEEP_JSON = "sweep.json"
MAX_FAILED_LISTED = 50
TABLE_METRICS = ("association_accuracy", "ate_rmse", "spurious", "duplicates", "choices_mean",
                 "diverged")
SHORT = {"association_accuracy": "assoc. accuracy", "ate_rmse": "ATE", "spurious": "spurious",
         "duplicates": "duplicates", "choices_mean": "diversity", "diverged": "diverged"}


def _meta(folder: Path) -> dict[str, Any]:
    try:
        return json.loads((folder / SWEEP_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def current_records(records: list[dict[str, Any]], meta: dict[str, Any]
                    ) -> tuple[list[dict[str, Any]], int]:
    """The records of the sweep as ``sweep.json`` describes it now, and how many others
    ``results.jsonl`` holds. A folder resumed with a changed sweep file keeps the trials of the
    earlier file (nothing written is lost), but the report is the current file's: only its
    trials (``current_trials``), each under its current label and line and with its current
    ``diverged_ate`` (none of them changes a run, so a changed one reruns nothing). Without
    ``current_trials`` (a folder written before sweep.json listed them) every record is the
    sweep's."""
    current = meta.get("current_trials")
    if not isinstance(current, dict):
        return records, 0
    kept = []
    for r in records:
        now = current.get(r.get("trial_id"))
        if isinstance(now, dict):
            kept.append({**r, **{k: now[k] for k in ("label", "line", "diverged_ate")
                                  if k in now}})
    return kept, len(records) - len(kept)


def _units(records: list[dict[str, Any]]) -> dict[str, str]:
    out = {}
    for r in records:
        unit = (r.get("log") or {}).get("length_unit")
        if unit:
            out.setdefault(r["label"], unit)
    return out


def _esc(v: Any) -> str:
    return html.escape(str(v))


def _cell(metric: str, stat: Any) -> str:
    if metric == "diverged" and stat.n:  # a share: k of n runs, no t-interval
        return f"{stat.mean:.2f} ({round(stat.mean * stat.n)}/{stat.n})"
    return stat.text()


def curve_table(c: Curve) -> tuple[list[str], list[list[str]]]:
    head = [c.axis, "estimator"] + [SHORT[m] for m in TABLE_METRICS] + ["n"]
    rows = []
    for i, x in enumerate(c.xs):
        for line, table in c.stats.items():
            n = max(table[m][i].n for m in TABLE_METRICS)
            if n == 0:
                continue
            rows.append([f"{x:g}", line] + [_cell(m, table[m][i]) for m in TABLE_METRICS] + [str(n)])
    return head, rows


def paired_table(cells: list[PairedCell], units: dict[str, str]
                 ) -> tuple[list[str], list[list[str]]]:
    """One comparison's cells (:func:`analysis.paired`), one row per (log, cell) and metric; ATE
    in the log's unit."""
    head = ["log", "cell", "metric", "seeds", cells[0].line, cells[0].baseline, "difference",
            "95 % interval"]
    rows = []
    for c in cells:
        iv = c.difference.interval
        metric = SHORT.get(c.metric, c.metric)
        if c.metric == "ate_rmse" and c.label in units:
            metric += f" [{units[c.label]}]"
        seeds = "1 run (the seeds repeat it)" if c.repeated else str(c.difference.n)
        if c.unpaired:
            seeds += f" ({c.unpaired} unpaired left out)"
        rows.append([c.label, cell_text(c.cell), metric, seeds, f"{c.line_mean:.3g}",
                     f"{c.baseline_mean:.3g}", c.difference.text(),
                     "–" if iv is None else f"[{iv[0]:+.3g}, {iv[1]:+.3g}]"
                     + (" excludes 0" if c.verdict in ("higher", "lower") else "")])
    return head, rows


def overview_table(rows: list[Overview], units: dict[str, str]
                   ) -> tuple[list[str], list[list[str]]]:
    head = ["log", "estimator", "trials", "failed", "estimator status not ok"] + [
        SHORT[m] for m in TABLE_METRICS]
    out = []
    for r in rows:
        out.append([r.label, r.line, str(r.trials), str(r.failed), str(r.estimator_failed)]
                   + [_cell(m, r.stats[m]) for m in TABLE_METRICS])
    return head, out


def _md_table(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _html_table(head: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{_esc(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{_esc(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table class="metrics"><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>'


def _failed(records: list[dict[str, Any]]) -> list[list[str]]:
    rows = []
    for r in records:
        if r.get("status") == "ok":
            continue
        grid = ", ".join(f"{k}={v}" for k, v in (r.get("grid") or {}).items())
        rows.append([r["trial_id"], r["label"], r["line"], str(r.get("seed")), grid,
                     str(r.get("error"))])
    return rows


def _grid_text(grid: Any) -> str:
    """A grid as written in the config: a table, or a list of tables whose cells are united."""
    tables = grid if isinstance(grid, list) else [grid or {}]
    text = " ∪ ".join(", ".join(f"{k} = {v}" for k, v in t.items()) or "one cell" for t in tables)
    return text or "one cell"


def _legend_text() -> str:
    return ("Each value is the mean over seeds (± the half-width of the 95 % t-interval of the "
            "mean) of the trials that ran and where the metric is defined. 'diversity' is "
            "FastSLAM's mean number of distinct association choices among its particles per "
            "observation; 'diverged' the share of runs with ATE above the log's threshold, without a "
            "finite estimate, or whose estimator failed on the way. ATE is "
            "in the log's length unit. Curves hold the other grid axes at their easiest value.")


_PAIRED_TEXT = ("For each pair of the sweep's compare list, in every log and grid cell: the mean "
                "over the seeds both lines ran of the per-seed difference (line - baseline), with "
                "its 95 % t-interval; 'excludes 0' marks a difference the seeds resolve. Both "
                "lines see the same simulated log and injected clutter at a seed, so pairing "
                "removes the variation they share.")


def _figure_html(stem: str, png: Path, caption: str) -> str:
    data = base64.b64encode(png.read_bytes()).decode("ascii")
    return (f'<figure id="fig-{_esc(stem)}"><img alt="{_esc(stem)}" '
            f'src="data:image/png;base64,{data}"><figcaption>{_esc(caption)} '
            f"(SVG: {FIGURES_DIR}/{_esc(stem)}.svg)</figcaption></figure>")


def build_sweep_report(folder: str | Path) -> dict[str, Path]:
    """Write ``report.html``, ``summary.md`` and ``figures/`` of the sweep in ``folder`` from its
    ``results.jsonl``; returns the paths ({"html", "summary"})."""
    folder = Path(folder)
    if not is_sweep_folder(folder):
        from comparisons.errors import InputError

        raise InputError(f"{folder}: not a sweep folder (no {RESULTS})")
    meta = _meta(folder)
    records, others = current_records(read_results(folder), meta)
    name = meta.get("name", folder.name)
    units = _units(records)
    curve_list = curves(records)
    rows = overview(records)
    figs = write_figures(curve_list, rows, folder / FIGURES_DIR, units, nees_curves(records))
    found = findings(curve_list)
    pairs = [tuple(p) for p in meta.get("compare", [])]
    pair_cells = paired(records, pairs)
    met = {(c.line, c.baseline) for c in pair_cells}
    pair_found = paired_findings(pair_cells) + [
        f"{a} against {b}: no seed where both ran and have a metric, so no comparison"
        for a, b in pairs if (a, b) not in met]
    pair_figs = write_paired_figures(pair_cells, folder / FIGURES_DIR)
    failed = _failed(records)
    n_ok = sum(r.get("status") == "ok" for r in records)
    counts = (f"{len(records)} trials recorded ({n_ok} ran, {len(failed)} failed)"
              + (f" of {meta['trials']} in the sweep" if "trials" in meta else "")
              + (f"; {others} more in {RESULTS} {'belongs' if others == 1 else 'belong'} to "
                 "an earlier version of the sweep file and are left out" if others else ""))
    head, orow = overview_table(rows, units)

    # ---- summary.md
    md = [f"# Sweep {name}", "", counts + ".", ""]
    if meta.get("source"):
        md += [f"Configuration: `{meta['source']}`.", ""]
    md += [_legend_text(), "", "## Overview (all cells)", "", _md_table(head, orow), ""]
    if found:
        md += ["## Findings (easiest → hardest value)", ""] + [f"- {f}" for f in found] + [""]
    if pair_found:
        md += ["## Paired comparisons (line - baseline, seed by seed)", "",
               _PAIRED_TEXT, ""] + [f"- {f}" for f in pair_found] + [""]
        for group in by_pair(pair_cells):
            h, r = paired_table(group, units)
            md += [f"### {group[0].line} against {group[0].baseline}", "", _md_table(h, r), ""]
    for c in curve_list:
        h, r = curve_table(c)
        unit = units.get(c.label, "")
        md += [f"## {c.label}: against {c.axis}" + (f" (lengths in {unit})" if unit else ""), "",
               _md_table(h, r), ""]
    if failed:
        md += ["## Failed trials", "", _md_table(["trial", "log", "estimator", "seed", "grid",
                                                   "error"], failed[:MAX_FAILED_LISTED]), ""]
        if len(failed) > MAX_FAILED_LISTED:
            md += [f"... and {len(failed) - MAX_FAILED_LISTED} more.", ""]
    atomic_write_text(folder / SUMMARY_MD, "\n".join(md))

    # ---- report.html
    try:
        from comparisons.report.assets import CSS
    except ImportError:  # the run report's stylesheet, when it is there
        CSS = "body { font-family: sans-serif; max-width: 1100px; margin: auto; }"
    try:
        from comparisons.report.data import software_versions

        versions = software_versions()
    except ImportError:
        versions = {}
    parts = [f"<h1>Sweep {_esc(name)}</h1>", f'<p class="muted">{_esc(counts)}.'
             + (f" Configuration: <code>{_esc(meta['source'])}</code>." if meta.get("source")
                else "") + "</p>"]
    if meta.get("logs"):
        parts.append("<h2>Logs and grids</h2><ul>" + "".join(
            f"<li><b>{_esc(lg.get('label'))}</b>: "
            f"{_esc(lg.get('scenario') or lg.get('path'))}; grid "
            + _esc(_grid_text(lg.get("grid")))
            + (f"; diverged above ATE {lg['diverged_ate']:g}" if lg.get("diverged_ate") else "")
            + "</li>" for lg in meta["logs"]) + "</ul>"
            + f"<p>Seeds {_esc(meta.get('seeds'))}; estimators {_esc(meta.get('estimators'))}; "
              + (f"FastSLAM particles {_esc(meta['particles'])}" if meta.get("particles") else
                 "FastSLAM particles as the run configuration gives them (the count ends each "
                 "line's name)") + ".</p>")
    parts += [f"<p>{_esc(_legend_text())}</p>", "<h2>Overview (all cells)</h2>",
              _html_table(head, orow)]
    if found:
        parts.append("<h2>Findings (easiest → hardest value)</h2><ul>"
                     + "".join(f"<li>{_esc(f)}</li>" for f in found) + "</ul>")
    if pair_found:
        parts.append("<h2>Paired comparisons (line - baseline, seed by seed)</h2>"
                     f"<p>{_esc(_PAIRED_TEXT)}</p><ul>"
                     + "".join(f"<li>{_esc(f)}</li>" for f in pair_found) + "</ul>")
        for group, (stem, png, caption) in zip(by_pair(pair_cells), pair_figs, strict=True):
            h, r = paired_table(group, units)
            parts.append(f"<h3>{_esc(group[0].line)} against {_esc(group[0].baseline)}</h3>"
                         + _figure_html(stem, png, caption) + _html_table(h, r))
    parts.append("<h2>Robustness curves</h2>")
    for stem, png, caption in figs:
        parts.append(_figure_html(stem, png, caption))
    for c in curve_list:
        h, r = curve_table(c)
        parts.append(f"<h2>{_esc(c.label)}: against {_esc(AXIS_NAMES.get(c.axis, c.axis))}</h2>"
                     + _html_table(h, r))
    if failed:
        parts.append("<h2>Failed trials</h2>" + _html_table(
            ["trial", "log", "estimator", "seed", "grid", "error"], failed[:MAX_FAILED_LISTED]))
    if versions:
        parts.append("<h2>Software</h2>" + _html_table(["package", "version"],
                                                       [[k, v] for k, v in versions.items()]))
    page = ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>Sweep {_esc(name)}</title><style>{CSS}</style></head><body>"
            + "\n".join(parts) + "</body></html>\n")
    atomic_write_text(folder / REPORT_HTML, page)
    return {"html": folder / REPORT_HTML, "summary": folder / SUMMARY_MD}


__all__ = ["CURVE_METRICS", "build_sweep_report", "is_sweep_folder"]
