"""Association accuracy against ground-truth correspondences.

Each landmark id an estimator used is labelled with the true id seen most often among the
observations associated with it (majority vote; CLUTTER counts as a label). Each true landmark's
primary estimate is the estimated landmark holding most of its observations. Over the
observations whose truth is known:
    association_accuracy  share of observations handled correctly: a landmark observation
                          associated with its true landmark's primary estimate, which is also
                          labelled with it (so observations that went into duplicates, or into a
                          landmark merged with another, count as wrong); a clutter observation left
                          unused or put into a landmark labelled CLUTTER
    false_new             observations that started a new estimated landmark although their true
                          landmark already had one (a duplicate was born)
    wrong_merges          landmark observations associated with an estimated landmark labelled with
                          another true landmark
    clutter_merged        clutter observations put into a landmark labelled with a real landmark
    clutter_landmarks     estimated landmarks labelled CLUTTER that survive in the final map
An estimator that associates no observation at all (dead reckoning) gets null scores. Note that
rejected clutter counts as correct, so injected clutter can raise the accuracy of a cautious
estimator. The association sequence is the one that goes with the final estimate (FastSLAM: the best
particle's own sequence), so "new" is the first observation of each estimated id in it.
"""

from __future__ import annotations

import numpy as np

from comparisons.logs.log import CLUTTER, UNKNOWN


def majority_labels(assoc: np.ndarray, truth: np.ndarray) -> dict[int, int]:
    """Estimated id -> the true id most often associated with it."""
    labels: dict[int, int] = {}
    used = assoc >= 0
    for est_id in np.unique(assoc[used]):
        ids, counts = np.unique(truth[used & (assoc == est_id)], return_counts=True)
        labels[int(est_id)] = int(ids[np.argmax(counts)])
    return labels


def primary_estimates(assoc: np.ndarray, truth: np.ndarray) -> dict[int, int]:
    """True id -> the estimated id holding most of its observations (landmarks only)."""
    out: dict[int, int] = {}
    used = (assoc >= 0) & (truth >= 0)
    for true_id in np.unique(truth[used]):
        ids, counts = np.unique(assoc[used & (truth == true_id)], return_counts=True)
        out[int(true_id)] = int(ids[np.argmax(counts)])
    return out


def association_scores(assoc: np.ndarray, truth: np.ndarray,
                       final_ids: np.ndarray) -> dict[str, float | int | None]:
    """Scores of an association sequence (N,) against the true ids (N,); see the module docstring."""
    assoc = np.asarray(assoc, dtype=int)
    truth = np.asarray(truth, dtype=int)
    known = truth != UNKNOWN
    if not known.any():
        return {"association_accuracy": None, "false_new": None, "wrong_merges": None,
                "clutter_merged": None, "clutter_landmarks": None}
    a, t = assoc[known], truth[known]
    if not np.any(a >= 0):  # an estimator that associates nothing (dead reckoning) is not scored
        return {"association_accuracy": None, "false_new": None, "wrong_merges": None,
                "clutter_merged": None, "clutter_landmarks": None}
    labels = majority_labels(a, t)
    label = np.array([labels.get(int(i), UNKNOWN) if i >= 0 else UNKNOWN for i in a], dtype=int)
    is_clutter = t == CLUTTER
    primary = primary_estimates(a, t)
    is_primary = np.array([primary.get(int(tt)) == int(aa) for aa, tt in zip(a, t, strict=True)],
                          dtype=bool)
    correct = np.where(is_clutter, (a < 0) | (label == CLUTTER), (a >= 0) & is_primary & (label == t))

    _, first = np.unique(a, return_index=True)
    starts = np.zeros(len(a), dtype=bool)
    starts[first] = True
    starts &= a >= 0
    seen: set[int] = set()
    false_new = 0
    for i in np.flatnonzero(a >= 0):
        if not is_clutter[i] and starts[i] and int(t[i]) in seen:
            false_new += 1
        if label[i] == t[i]:
            seen.add(int(t[i]))
    wrong = (~is_clutter) & (a >= 0) & (label != t) & (label != UNKNOWN)
    merged = is_clutter & (a >= 0) & (label >= 0)
    clutter_lms = sum(1 for i in np.asarray(final_ids, dtype=int) if labels.get(int(i)) == CLUTTER)
    return {
        "association_accuracy": float(correct.mean()),
        "false_new": int(false_new),
        "wrong_merges": int(wrong.sum()),
        "clutter_merged": int(merged.sum()),
        "clutter_landmarks": int(clutter_lms),
    }
