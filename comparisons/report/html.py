"""Building ``report.html`` (one self-contained page) and ``summary.md`` from a ReportContext.

The page embeds every figure as a base64 PNG (the SVG versions are written beside it in
``figures/``), and carries its stylesheet, script and the step-through view's data inline: it
opens offline and references nothing outside itself.
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path
from typing import Any

from ..metrics.aggregate import CI_SUFFIX, PER_SEED, UNCALIBRATED
from ..metrics.difficulty import ceiling_summary
from ..metrics.evaluate import CALIBRATION_PREFIX
from ..plots import FIGURES, estimator_colors, make_figures, save_figure
from ..results import json_text
from .assets import CSS, JS
from .data import ReportContext, software_versions
from .stepview import step_view_data

REPORT_HTML = "report.html"
SUMMARY_MD = "summary.md"
FIGURES_DIR = "figures"

# (key, header, whether the value is a length in the log's unit), in table order.
METRIC_COLUMNS: tuple[tuple[str, str, bool], ...] = (
    ("ate_rmse", "ATE", True),
    ("ate_rmse_online", "ATE online", True),
    ("rpe_rmse", "RPE", True),
    ("ate_rmse_unaligned", "ATE unaligned", True),
    ("ate_rmse_scaled", "ATE scale-aligned", True),
    ("landmarks", "landmarks", False),
    ("spurious", "spurious", False),
    ("missed", "missed", False),
    ("duplicates", "duplicates", False),
    ("map_gospa", "map GOSPA", True),
    ("map_gospa_localisation", "GOSPA localisation", True),
    ("map_gospa_missed", "GOSPA missed", False),
    ("map_gospa_false", "GOSPA false", False),
    ("map_rmse", "map RMSE", True),
    ("association_accuracy", "association accuracy", False),
    ("nees_share_in_band", "NEES steps in 95 % band", False),
    ("nees_mean", "NEES mean", False),
    ("nis_share_in_band", "NIS steps in 95 % band", False),
    ("nis_mean", "NIS mean", False),
    ("runtime_s", "run time [s]", False),
    ("ms_per_step", "ms / step", False),
)
MISSING = "–"
# The rows of the with/without calibration table (keys of METRIC_COLUMNS; LANDMARKS_ROW is the
# landmarks / spurious pair in one cell), in table order.
LANDMARKS_ROW = "landmarks / spurious"
TWIN_ROWS: tuple[str, ...] = ("ate_rmse", "ate_rmse_online", "ate_rmse_scaled",
                              "association_accuracy", "map_rmse", "map_gospa", LANDMARKS_ROW,
                              "runtime_s", "finish_s")
# Headers of further metrics the harness writes (any other key is shown under its own name).
EXTRA_LABELS: dict[str, str] = {
    "finish_s": "finish [s]",
    "ate_scale": "scale of the scale-aligned ATE",
    "false_new": "false new landmarks", "wrong_merges": "wrong merges",
    "clutter_merged": "clutter merged", "clutter_landmarks": "clutter landmarks",
    "hypothesis": "association hypothesis kept",
    "revised_associations": "revised associations", "merged_landmarks": "merged landmarks",
    "loop_closures": "loop closures",
    "born_landmarks": "landmarks born (map search)", "split_landmarks": "landmarks split",
    "removed_landmarks": "landmarks removed",
}


def per_estimator_metrics(metrics: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """name -> metrics, from a metrics.json dict (under "estimators") or a plain mapping."""
    if isinstance(metrics.get("estimators"), dict):
        return {k: v for k, v in metrics["estimators"].items() if isinstance(v, dict)}
    return {k: v for k, v in metrics.items() if isinstance(v, dict) and k != "log"}


def format_value(value: Any) -> str:
    """A metric value as table text: 4 significant digits, MISSING for null / NaN."""
    if value is None:
        return MISSING
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return MISSING if not math.isfinite(value) else f"{value:.4g}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    return str(value)


def format_metric(m: dict[str, Any], key: str) -> str:
    """A metric of one estimator as table text: the value (the mean over its runs) and, where its
    runs give a 95 % t-interval (``<key>_ci95``), "mean ± half-width"."""
    text = format_value(m.get(key))
    return text if text == MISSING else text + _half_width(m, key)


def _half_width(m: dict[str, Any], key: str) -> str:
    """" ± half-width" of ``key``'s 95 % t-interval over the runs, "" without one."""
    ci = m.get(key + CI_SUFFIX)
    if isinstance(ci, list | tuple) and len(ci) == 2 and None not in ci:
        return f" ± {(ci[1] - ci[0]) / 2:.2g}"
    return ""


def _is_shown(value: Any) -> bool:
    scalar = (int, float, str)
    return value is None or isinstance(value, scalar) or (
        isinstance(value, list | tuple) and all(isinstance(v, scalar) for v in value))


def metrics_table(context: ReportContext) -> tuple[list[str], list[list[str]], list[str]]:
    """(headers, rows, row names) of the metrics table: the known columns, then any other scalar
    metric the results carry, then the estimator's status where one did not finish "ok"."""
    per = per_estimator_metrics(context.metrics)
    names = list(context.traces) + [n for n in per if n not in context.traces]
    unit = context.metrics.get("length_unit") or context.log.length_unit
    keys = [k for k, _, _ in METRIC_COLUMNS]
    extra: list[str] = []
    for n in names:
        for k, v in per.get(n, {}).items():
            if k.endswith(CI_SUFFIX) or k == PER_SEED:
                continue
            if (k not in keys and k not in extra and _is_shown(v)
                    and not k.startswith(CALIBRATION_PREFIX)):   # their own table
                extra.append(k)
    headers = ["estimator"] + [f"{h} [{unit}]" if is_len else h for _, h, is_len in METRIC_COLUMNS]
    headers.insert(1, "runs (estimator seeds)")
    headers += [EXTRA_LABELS.get(k, k) for k in extra]
    statuses = {n: t.final.status for n, t in context.traces.items()}
    show_status = "status" not in extra and any(s != "ok" for s in statuses.values())
    if show_status:
        headers.append("status")
    rows = []
    for n in names:
        m = per.get(n, {})
        row = [n, str(len(m.get(PER_SEED) or [None]))]
        row += [format_metric(m, k) for k in keys + extra]
        if show_status:
            row.append(statuses.get(n, MISSING))
        rows.append(row)
    return headers, rows, names


def calibrated_parameters(m: dict[str, Any]) -> list[str]:
    """The calibration parameters an estimator's metrics report an estimate of."""
    return [k[len(CALIBRATION_PREFIX):] for k in m
            if k.startswith(CALIBRATION_PREFIX) and not k.endswith(CI_SUFFIX)
            and not k.endswith(("_sigma", "_nominal", "_true"))]


def calibration_table(context: ReportContext) -> tuple[list[str], list[list[str]]] | None:
    """(headers, rows) of the estimated calibration: one row per estimator and parameter it
    estimates (estimate, its marginal sigma, the nominal value, the true value where the log
    knows it); None when no estimator estimates any."""
    per = per_estimator_metrics(context.metrics)
    rows = []
    for name, m in per.items():
        for p in calibrated_parameters(m):
            key = CALIBRATION_PREFIX + p
            rows.append([name, p, _to_sigma(m, key), format_metric(m, key + "_sigma"),
                         format_value(m.get(key + "_nominal")), _to_sigma(m, key + "_true",
                                                                          key)])
    if not rows:
        return None
    return (["estimator", "parameter", "estimate", "sigma", "nominal", "true"], rows)


def uncalibrated_table(context: ReportContext) -> tuple[list[str], list[list[str]]] | None:
    """(headers, rows) of the with/without calibration table: one row per metric of TWIN_ROWS
    (then the status where a run did not finish "ok"), two columns per estimator with an
    uncalibrated twin (``comparisons/harness.py``, "Uncalibrated twins"): with its calibration,
    then without; None when no estimator has a twin."""
    per = per_estimator_metrics(context.metrics)
    params = context.config.get("params") or {}
    columns: list[tuple[str, dict[str, Any]]] = []
    for name, m in per.items():
        twin = m.get(UNCALIBRATED)
        if not isinstance(twin, dict):
            continue
        # the parameters it reports, else (a failed run) those it was configured to estimate
        names = calibrated_parameters(m) or list((params.get(name) or {}).get("calibrate") or [])
        columns += [(f"{name}, with {', '.join(names) or 'calibration'}", m),
                    (f"{name}, without", twin)]
    if not columns:
        return None
    unit = context.metrics.get("length_unit") or context.log.length_unit
    labels = {k: f"{h} [{unit}]" if is_len else h for k, h, is_len in METRIC_COLUMNS}
    labels.update(EXTRA_LABELS)
    rows = []
    for key in TWIN_ROWS:
        if key == LANDMARKS_ROW:
            rows.append([key] + [f"{format_metric(m, 'landmarks')} / "
                                 f"{format_metric(m, 'spurious')}" for _, m in columns])
        else:
            rows.append([labels[key]] + [format_metric(m, key) for _, m in columns])
    statuses = [str(m.get("status", "ok")) for _, m in columns]
    if any(st != "ok" for st in statuses):
        rows.append(["status", *statuses])
    return ["metric"] + [label for label, _ in columns], rows


def _to_sigma(m: dict[str, Any], key: str, of: str | None = None) -> str:
    """A calibration value with the digits its sigma resolves (two significant digits of the
    sigma of ``of``, default ``key``): a scale near 1 with sigma 3e-4 needs five decimals."""
    value, sigma = m.get(key), m.get((of or key) + "_sigma")
    if not isinstance(value, float) or not math.isfinite(value) or not isinstance(sigma, float) \
            or not sigma > 0 or not math.isfinite(sigma):
        return format_metric(m, key)
    decimals = max(0, 1 - math.floor(math.log10(sigma)))
    return f"{value:.{decimals}f}" + _half_width(m, key)


def calibration_html(context: ReportContext) -> str:
    """The Calibration section: the estimates, then each calibrating estimator with and without
    its calibration; "" when no estimator calibrates."""
    table = calibration_table(context)
    twins = uncalibrated_table(context)
    if table is None and twins is None:
        return ""
    parts = ['<section id="calibration">', "<h2>Calibration</h2>"]
    if table is not None:
        headers, rows = table
        head = "".join(f"<th>{_esc(h)}</th>" for h in headers)
        body = "".join("<tr>" + "".join(f"<td>{_esc(c)}</td>" for c in r) + "</tr>"
                       for r in rows)
        parts.append(f'<table class="metrics"><thead><tr>{head}</tr></thead><tbody>{body}'
                     "</tbody></table>")
        parts.append("""<p class="muted">The calibration each estimator estimated with the path
and the map (<code>calibrate</code>): the estimate (mean ± half-width of the 95 % t-interval over
the runs where there are several), its marginal sigma, the nominal value the log declares and, on
a simulated log, the value the simulator used. The metrics above are those of the calibrating
estimators.</p>""")
    if twins is None:
        parts.append("""<p class="muted">This run did not also run the calibrating estimators
without their calibration (<code>--no-uncalibrated</code>).</p>""")
    else:
        headers, rows = twins
        head = "".join(f'<th scope="col">{_esc(h)}</th>' for h in headers)
        body = "".join(f'<tr><th scope="row">{_esc(r[0])}</th>'
                       + "".join(f'<td class="num">{_esc(c)}</td>' for c in r[1:]) + "</tr>"
                       for r in rows)
        parts.append(f"<h3>With and without calibration</h3>"
                     f'<table class="metrics" id="uncalibrated-table"><thead><tr>{head}</tr>'
                     f"</thead><tbody>{body}</tbody></table>")
        parts.append("""<p class="muted">Each calibrating estimator beside its second run in
this comparison, without the calibration (<code>calibrate</code> and
<code>calibration_sigmas</code> empty, every other setting and the estimator seeds the same): the
difference is the calibration's. metrics.json has the second run's metrics as the estimator's
<code>uncalibrated</code> block. Lengths in the log's unit; ATE after the rigid alignment, the
scale-aligned ATE after one that also fits a uniform scale (what is left when a scale mismatch
is taken out); map RMSE and GOSPA as in the metrics table; run time of the step loop, finish
of the final solve. <code>--no-uncalibrated</code> leaves the second runs out.</p>""")
    parts.append("</section>\n")
    return "\n".join(parts)


def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _kv_table(rows: list[tuple[str, Any]], cls: str = "kv") -> str:
    body = "".join(f"<tr><th>{_esc(k)}</th><td>{_esc(format_value(v))}</td></tr>"
                   for k, v in rows)
    return f'<table class="{cls}">{body}</table>'


def _flatten(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.extend(_flatten(v, key + "."))
        elif isinstance(v, list):
            out.append((key, json_text(v)))
        else:
            out.append((key, v))
    return out


def run_rows(context: ReportContext) -> list[tuple[str, Any]]:
    """The "what was run" summary rows."""
    log, cfg = context.log, context.config
    scenario = cfg.get("scenario") or log.info.get("scenario")
    rows: list[tuple[str, Any]] = [
        ("log", log.name),
        ("source", log.info.get("path") or log.info.get("format")),
        ("scenario", scenario),
        ("scenario seed", cfg.get("scenario_seed")),
        ("steps", log.num_steps),
        ("observations", log.num_observations),
        ("length unit", log.length_unit),
        ("ground truth point", log.truth_point),
        ("reference in place of ground truth", log.reference or None),
        ("true landmarks", None if log.landmarks is None else len(log.landmarks)),
        ("true associations", log.truth_ids is not None),
        ("estimators", ", ".join(context.traces)),
        ("also run without calibration", ", ".join(cfg.get("uncalibrated") or []) or None),
        ("oracle associations", any(t.oracle for t in context.traces.values())),
        ("seed", cfg.get("seed")),
        ("estimator seeds", ", ".join(f"{n}: {', '.join(map(str, v))}"
                                      for n, v in (cfg.get("estimator_seeds") or {}).items())
         or None),
        ("motion model", json_text(log.motion.to_dict())),
        ("sensor", json_text(log.sensor.to_dict())),
    ]
    return [(k, v) for k, v in rows if v is not None]


def log_ceiling(context: ReportContext) -> dict[str, Any] | None:
    """The log's association ceiling: from metrics.json's ``log`` section, else computed."""
    section = context.metrics.get("log")
    if isinstance(section, dict) and "association_ceiling" in section:
        return section["association_ceiling"]
    return ceiling_summary(context.log)


def difficulty_html(context: ReportContext) -> str:
    """The log's difficulty next to the estimators' association accuracy: the shares of the
    observations that nearest neighbour and the estimators' own rules associate correctly given
    the true pose and the true map (upper bounds for any estimator with this noise model)."""
    ceiling = log_ceiling(context)
    if ceiling is None:
        return ('<p class="muted" id="ceiling">The log has no true associations with true poses: '
                "no association ceiling.</p>")
    per = per_estimator_metrics(context.metrics)
    given = context.log.truth_adjective
    rows = [(f"nearest neighbour (Mahalanobis, no gate), {given} pose and map", ceiling["nearest"]),
            ("maximum likelihood with the estimators' min_likelihood", ceiling["likelihood"]),
            (f"chi-square gate {ceiling['gate_probability']:g}", ceiling["gated"]),
            ("ambiguous (more than one landmark in the gate)", ceiling["ambiguous"]),
            ("observations scored", ceiling["scored"])]
    ceil = "".join(f"<tr><th>{_esc(k)}</th><td class=\"num\">{_esc(format_value(v))}</td></tr>"
                   for k, v in rows)
    acc = "".join(
        f"<tr><th>{_esc(n)}</th><td class=\"num\">"
        f"{_esc(format_metric(m, 'association_accuracy'))}</td></tr>"
        for n, m in per.items() if m.get("association_accuracy") is not None)
    return (f'<div class="difficulty" id="ceiling"><table class="kv"><caption>Association '
            f"ceiling of the log (share correct)</caption>{ceil}</table>"
            f'<table class="kv"><caption>association accuracy of the estimators</caption>'
            f"{acc}</table></div>")


def validation_status(validation: dict[str, Any] | None) -> tuple[str, str]:
    """(css class, text) of the filterpy validation badge."""
    if validation is None:
        return "none", "not run"
    ok = validation.get("ok")
    if ok is None:
        return "none", "no verdict"
    return ("ok", "passed") if ok else ("fail", "FAILED")


def _table_html(headers: list[str], rows: list[list[str]], names: list[str],
                colors: dict[str, str]) -> str:
    """The metrics table transposed for the page: one row per metric, one column per estimator
    (a score of metrics stays readable without scrolling sideways)."""
    head = "<th>metric</th>" + "".join(
        f'<th scope="col"><span class="swatch" style="background:{colors.get(n, "#555")}">'
        f"</span>{_esc(n)}</th>" for n in names)
    body = []
    for j, h in enumerate(headers[1:], start=1):
        cells = "".join(f'<td class="num">{_esc(row[j])}</td>' for row in rows)
        body.append(f'<tr><th scope="row">{_esc(h)}</th>{cells}</tr>')
    return (f'<table class="metrics" id="metrics-table"><thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(body)}</tbody></table>")


def _nis_includes_pose(estimator: str) -> bool:
    from estimators import REGISTRY, nis_includes_pose

    return nis_includes_pose(estimator) if estimator in REGISTRY else True


def _json_for_script(value: Any) -> str:
    # Inside <script>, "</" would end the element early.
    return json.dumps(value, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")


def build_report(out_dir: str | Path, context: ReportContext) -> Path:
    """Write ``out_dir/report.html``, ``out_dir/summary.md`` and the figures (PNG + SVG in
    ``out_dir/figures``) for ``context``; returns the path of report.html."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log, traces = context.log, context.traces
    per = per_estimator_metrics(context.metrics)
    colors = estimator_colors(list(traces) + list(per))
    versions = context.versions or software_versions()
    view = context.step_view if context.step_view is not None else step_view_data(log, traces)

    captions = dict(FIGURES)
    figure_html = []
    figs = make_figures(log, traces, colors, gate=(context.config.get("config") or {}).get(
        "metrics", {}).get("map_gate"), nis_traces={
            n: t for n, t in traces.items() if _nis_includes_pose(t.estimator)}, metrics=per)
    for stem, fig in figs.items():
        png, _ = save_figure(fig, out / FIGURES_DIR, stem)
        b64 = base64.b64encode(png.read_bytes()).decode("ascii")
        caption = captions.get(stem, stem)
        figure_html.append(
            f'<figure id="fig-{stem}"><img src="data:image/png;base64,{b64}" '
            f'alt="{_esc(caption)}"><figcaption>{_esc(caption)} '
            f"(SVG: {FIGURES_DIR}/{stem}.svg)</figcaption></figure>")
    if "association_diversity" not in figs:
        figure_html.append('<p class="muted">Association diversity: no estimator recorded '
                           "per-observation choices (only FastSLAM does).</p>")

    headers, rows, names = metrics_table(context)
    v_cls, v_text = validation_status(context.validation)
    v_rows = [] if context.validation is None else [
        (k, v) for k, v in _flatten(context.validation) if k != "ok"]
    view_notes = []
    if not any(e["has_maps"] for e in view["estimators"]):
        view_notes.append("maps were not recorded in this run: poses only")
    if len(view["steps"]) < view["num_steps"]:
        view_notes.append(f"{len(view['steps'])} of {view['num_steps']} steps shown")
    unit = _esc(log.length_unit)
    title = f"slam-compare report: {log.name}"
    calibration = calibration_html(context)
    calibration_link = '<a href="#calibration">Calibration</a>' if calibration else ""
    reference_note = (f'\n<p id="reference-note"><b>{_esc(log.reference_note)}</b></p>'
                      if log.reference_note else "")

    page = f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_esc(title)}</title>
<style>{CSS}</style>
</head>
<body>
<h1>{_esc(title)}</h1>
<p class="muted">{_esc(len(traces))} estimators on {_esc(log.num_steps)} steps,
lengths in {unit}. Everything drawn over the {_esc(log.truth_name)} is aligned to it with the
same rigid alignment as the metrics.</p>{reference_note}
<nav><a href="#difficulty">Difficulty</a><a href="#metrics">Metrics</a>{calibration_link}
<a href="#run">Run</a><a href="#validation">Validation</a>
<a href="#step-view">Step through</a><a href="#figures">Figures</a></nav>

<section id="difficulty">
<h2>Log difficulty</h2>
{difficulty_html(context)}
</section>

<section id="metrics">
<h2>Metrics</h2>
{_table_html(headers, rows, names, colors)}
<p class="muted">Lengths in {unit}; {MISSING} where a metric is not defined for an estimator or
log. An estimator that draws random numbers runs once per estimator seed on the same log: its
figures are the mean ± the half-width of the 95 % t-interval over its runs. ATE after a rigid
2-D alignment; "online" uses each step's filtered estimate. Map GOSPA (p = 2, cut-off c = the
map gate): GOSPA² = localisation² + c²/2 (missed + false). Association accuracy counts an
observation as correct only in its true landmark's primary estimate (duplicates and merges are
wrong). NEES / NIS: the share of steps inside the per-step 95 % chi-square band (about 0.95
for a consistent filter); FastSLAM's NIS is conditional on its best particle's pose and is not
shown.</p>
</section>

{calibration}
<section id="run">
<h2>What was run</h2>
{_kv_table(run_rows(context))}
<details><summary>Effective configuration</summary>
<pre id="config">{_esc(json_text(context.config, indent=2, sort_keys=True))}</pre></details>
<h3>Software</h3>
{_kv_table(list(versions.items()), "kv versions")}
</section>

<section id="validation">
<h2>Landmark EKF against filterpy</h2>
<p>Validation: <span class="badge {v_cls}" id="validation-status">{v_text}</span></p>
{_kv_table(v_rows) if v_rows else ""}
</section>

<section id="step-view">
<h2>Step through</h2>
<p class="muted">Online estimates at each step: pose (triangle, dashed 2σ ellipse), particles
(dots), landmarks with 2σ ellipses; {_esc(log.truth_name)} in black (stars: {_esc(log.truth_landmarks_name)}).
{_esc("; ".join(view_notes))}</p>
<div id="step-controls"><button type="button" id="step-play">Play</button>
<input type="range" id="step-slider" min="0" max="0" value="0" step="1"
aria-label="step"><span id="step-label"></span></div>
<div id="step-legend"></div>
<canvas id="step-canvas" width="960" height="640"></canvas>
<script type="application/json" id="step-data">{_json_for_script({"view": view, "colors": colors})}</script>
<script>{JS}</script>
</section>

<section id="figures">
<h2>Figures</h2>
<p class="muted">The figures and the step-through view show each estimator's first run
(estimator seed {_esc(context.config.get("seed"))}); the table's figures of an estimator with
several runs are means over them.</p>
{"".join(figure_html)}
</section>
</body>
</html>
"""
    report = out / REPORT_HTML
    report.write_text(page, encoding="utf-8")
    (out / SUMMARY_MD).write_text(summary_markdown(context, versions), encoding="utf-8")
    return report


def summary_markdown(context: ReportContext, versions: dict[str, str] | None = None) -> str:
    """The metrics table (and what was run) in Markdown."""
    log = context.log
    versions = versions or context.versions or software_versions()
    headers, rows, _ = metrics_table(context)

    def cell(s: str) -> str:
        return s.replace("|", "\\|")

    lines = [f"# slam-compare summary: {log.name}", ""]
    scenario = context.config.get("scenario") or log.info.get("scenario")
    what = f"Log `{log.name}`: {log.num_steps} steps, {log.num_observations} observations, " \
           f"lengths in {log.length_unit}"
    if scenario:
        what += f"; scenario `{scenario}`"
    lines += [what + ".", ""]
    if log.reference_note:
        lines += [log.reference_note, ""]
    lines.append("| " + " | ".join(cell(h) for h in headers) + " |")
    lines.append("|---" + "|---:" * (len(headers) - 1) + "|")
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    estimates = calibration_table(context)
    if estimates is not None:
        c_headers, c_rows = estimates
        lines += ["", "Calibration (estimate, marginal sigma, nominal, true where simulated):",
                  "", "| " + " | ".join(cell(h) for h in c_headers) + " |",
                  "|---" * len(c_headers) + "|"]
        lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in c_rows]
    twins = uncalibrated_table(context)
    if twins is not None:
        t_headers, t_rows = twins
        lines += ["", "With and without calibration (the same estimator seeds):", "",
                  "| " + " | ".join(cell(h) for h in t_headers) + " |",
                  "|---" + "|---:" * (len(t_headers) - 1) + "|"]
        lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in t_rows]
    _, v_text = validation_status(context.validation)
    lines += ["", f"Landmark EKF against filterpy: {v_text}.", "",
              "Versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()) + ".", ""]
    return "\n".join(lines)
