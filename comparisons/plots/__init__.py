"""Figures of a comparison (matplotlib, no pyplot): pure functions of a Log and its traces, plus
:func:`save_figure` that writes PNG and SVG."""

from .aligned import AlignedTrace, align_trace, alignment_to_truth, transform_poses
from .figures import (
    CORRECT,
    FIGURES,
    NOT_USED,
    TRUTH_UNKNOWN,
    WRONG,
    association_outcomes,
    association_sequence,
    make_figures,
    plot_association_diversity,
    plot_association_timeline,
    plot_consistency,
    plot_map,
    plot_position_error,
    plot_runtime,
    plot_trajectories,
)
from .style import ellipse_axes, estimator_colors, save_figure

__all__ = [
    "CORRECT",
    "FIGURES",
    "NOT_USED",
    "TRUTH_UNKNOWN",
    "WRONG",
    "AlignedTrace",
    "align_trace",
    "alignment_to_truth",
    "association_outcomes",
    "association_sequence",
    "ellipse_axes",
    "estimator_colors",
    "make_figures",
    "plot_association_diversity",
    "plot_association_timeline",
    "plot_consistency",
    "plot_map",
    "plot_position_error",
    "plot_runtime",
    "plot_trajectories",
    "save_figure",
    "transform_poses",
]
