"""Shared look of every figure: fixed estimator colours, 2-sigma ellipses, saving PNG + SVG.

Figures are built with :class:`matplotlib.figure.Figure` directly (never pyplot), so nothing here
touches a global figure manager or a GUI backend; saving goes through matplotlib's Agg (PNG) and
SVG canvases.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

# The same estimator always gets the same colour, in every figure and in the report's step view.
KNOWN_COLORS: dict[str, str] = {
    "deadreckoning": "#7f7f7f",
    "fastslam": "#1f77b4",
    "ekf": "#ff7f0e",
    "gtsam": "#2ca02c",
}
# Names not in KNOWN_COLORS take these in the order they appear.
EXTRA_COLORS: tuple[str, ...] = ("#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22",
                                 "#d62728", "#393b79", "#637939")
TRUTH_COLOR = "#000000"
PNG_DPI = 110


def estimator_colors(names: Iterable[str]) -> dict[str, str]:
    """Colour (hex string) per estimator name: fixed for known names, others in order."""
    colors: dict[str, str] = {}
    extra = 0
    for name in names:
        if name in colors:
            continue
        if name in KNOWN_COLORS:
            colors[name] = KNOWN_COLORS[name]
        else:
            colors[name] = EXTRA_COLORS[extra % len(EXTRA_COLORS)]
            extra += 1
    return colors


def ellipse_axes(covs: np.ndarray, nsigma: float = 2.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Semi-axes and orientation of the ``nsigma`` ellipses of 2-D covariances.

    covs (..., 2, 2): position covariances. Returns (major (...), minor (...), angle (...)), the
    semi-axes in the covariances' length unit and the major axis's angle (rad) from the x axis.
    The ellipse is the contour at Mahalanobis distance ``nsigma``. Non-finite covariances give
    zero-size ellipses.
    """
    covs = np.asarray(covs, dtype=float)
    ok = np.all(np.isfinite(covs), axis=(-2, -1))
    safe = np.where(ok[..., None, None], covs, 0.0)
    safe = 0.5 * (safe + np.swapaxes(safe, -1, -2))
    vals, vecs = np.linalg.eigh(safe)  # ascending eigenvalues
    vals = np.clip(vals, 0.0, None)
    major = nsigma * np.sqrt(vals[..., 1])
    minor = nsigma * np.sqrt(vals[..., 0])
    angle = np.arctan2(vecs[..., 1, 1], vecs[..., 0, 1])
    return major, minor, angle


def save_figure(fig: Figure, out_dir: str | Path, stem: str) -> tuple[Path, Path]:
    """Write ``fig`` as ``out_dir/stem.png`` and ``out_dir/stem.svg``; returns both paths.

    The SVG carries no date and fixed element ids, so that the same figure gives the same bytes.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    png, svg = out / f"{stem}.png", out / f"{stem}.svg"
    fig.savefig(png, format="png", dpi=PNG_DPI, metadata={"Software": None})
    with matplotlib.rc_context({"svg.hashsalt": stem}):
        fig.savefig(svg, format="svg", metadata={"Date": None})
    return png, svg


def message_figure(title: str, message: str) -> Figure:
    """A small figure that says why there is nothing to draw (keeps the report's layout whole)."""
    fig = Figure(figsize=(6.0, 2.0), layout="constrained")
    ax = fig.add_subplot()
    ax.set_axis_off()
    ax.set_title(title)
    ax.text(0.5, 0.5, message, ha="center", va="center", transform=ax.transAxes, fontsize=10,
            color="#555555", wrap=True)
    return fig
