"""Data association rules shared by the estimators: one pure decision per observation.

Every estimator scores an observation against its candidate landmarks (innovation dz and its
covariance S, however the method builds S) and then applies the same rule:

* ``"likelihood"`` (the IKG lecture, FastSLAM): the candidate of largest Gaussian likelihood
  N(dz; 0, S); a new landmark when that likelihood is below ``min_likelihood``.
* ``"mahalanobis"``: the candidate of smallest squared Mahalanobis distance dz^T S^-1 dz; a new
  landmark when that distance is outside the chi-square gate of probability ``gate_probability``
  (2 degrees of freedom for a range-bearing observation).

:func:`choose_landmark` decides each observation alone ("sequential": two observations of one
step may pick the same landmark). :func:`assign_exclusive` decides a step's observations
together under mutual exclusion ("exclusive"); :func:`assign_pairs` does the same for a problem
given as its list of acceptable pairings, where most pairings are not (heavy clutter):

* Criterion: among the assignments in which no two observations share a landmark and every
  pairing passes the acceptance rule above, the one with the most pairings; among those, the
  largest total log-likelihood ("likelihood") or the smallest total squared distance
  ("mahalanobis").
* Method: the per-observation choice of :func:`choose_landmark` first; where it pairs no landmark
  twice it is already optimal (every observation that can be paired is, each to its best
  candidate). Only the leading-dimension rows (particles) with a conflict are solved exactly, by
  the shortest augmenting path method of ``scipy.optimize.linear_sum_assignment`` on gated costs:
  many rows of few observations (particles) at once by its vectorised port, few rows of many
  observations (a filter, heavy clutter) one by one by scipy on the observations that contest a
  candidate. Cost: O(B m K) for the check over B rows of m observations and K candidates, plus
  O(m^2 K) per conflicting row at most.
* An observation left without a landmark because each of its acceptable candidates went to
  another observation is "displaced" and flagged apart from one that has no acceptable candidate
  at all. Recommended handling: drop a displaced observation (neither update nor start a
  landmark). It lies inside the acceptance region of a mapped landmark, so a landmark started from
  it duplicates that landmark; it comes from clutter or a second detection near the landmark.
  The caller decides; both cases read NEW_LANDMARK in the returned indices.

Before the exact scores, the filter and the smoother rule out landmarks by a conservative
pre-gate (:func:`pregate_distances`, :func:`pregate_threshold`): a lower bound of the squared
distance from the robot's and each landmark's own covariance, which the exact distance cannot
beat, against the largest squared distance the rule accepts.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import numpy as np

from .models import mahalanobis_squared, measurement_residual

CRITERIA = ("likelihood", "mahalanobis")
ASSIGNMENT_MODES = ("sequential", "exclusive")
NEW_LANDMARK = -1
# assign_exclusive solves a step row by row on its contested parts when it has at least this many
# observations and at most m^2 / 4 conflicting rows; otherwise the vectorised solver, which is
# faster there (measured).
ROW_BY_ROW_MIN_OBSERVATIONS = 8
# A row's contested observations are split into connected parts only from this many on; below,
# one assignment problem costs less than the split.
SPLIT_MIN_OBSERVATIONS = 8


def chi2_gate(probability: float, dof: int = 2) -> float:
    """The squared Mahalanobis distance that a chi-square(dof) variable stays below with the
    given probability (scipy's chi2.ppf)."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability must be in (0, 1), got {probability}")
    from scipy.stats import chi2  # scipy.stats takes a second or more to import: only when used

    return float(chi2.ppf(probability, dof))


def likelihood_contour(min_likelihood: float, Q: np.ndarray) -> float:
    """The squared Mahalanobis distance d2 at which N(0, Q) has the density ``min_likelihood``:
    -2 log(2 pi sqrt(det Q) min_likelihood). No observation passes the likelihood rule
    N(dz; 0, S) >= min_likelihood with dz^T S^-1 dz beyond it when S >= Q (det S >= det Q
    lowers the density)."""
    return -2.0 * math.log(2.0 * math.pi * math.sqrt(float(np.linalg.det(Q))) * min_likelihood)


def pregate_threshold(criterion: str, min_likelihood: float, Q: np.ndarray,
                      gate: float) -> float:
    """The largest squared distance that the rule ``criterion`` can accept for an observation
    of noise Q (2, 2): :func:`likelihood_contour` for "likelihood" (S >= Q), else ``gate``
    (the chi-square gate, also JCBB's individual compatibility)."""
    return likelihood_contour(min_likelihood, Q) if criterion == "likelihood" else gate


def pregate_distances(z: np.ndarray, z_hat: np.ndarray, Hr: np.ndarray, P_rr: np.ndarray,
                      Hm: np.ndarray, P_mm: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Lower bounds (n, A) of the squared distances dz^T S^-1 dz of observations z (n, 2)
    against A landmarks, from the robot's covariance P_rr (r, r) and each landmark's P_mm
    (A, 2, 2) alone, without their cross-covariance:

        S = [Hr Hm] P[(r, m), (r, m)] [Hr Hm]^T + Q
          <= 2 (Hr P_rr Hr^T + Hm P_mm Hm^T) + Q = S_bound     ((a + b)(a + b)^T <= 2 (a a^T + b b^T))

    so that dz^T S_bound^-1 dz <= dz^T S^-1 dz; a P_mm no smaller than the landmark's marginal
    keeps it a bound. z_hat (A, 2): the expected observations; Hr (A, 2, r) and Hm (A, 2, 2):
    the measurement's Jacobians with respect to the robot block and the landmark."""
    S = 2.0 * (Hr @ P_rr @ np.swapaxes(Hr, -1, -2) + Hm @ P_mm @ np.swapaxes(Hm, -1, -2)) + Q
    dz = measurement_residual(np.asarray(z)[:, None, :], z_hat[None])
    return mahalanobis_squared(dz, S[None])


def choose_landmark(log_likelihood: np.ndarray, mahalanobis2: np.ndarray, criterion: str,
                    min_likelihood: float, gate: float) -> np.ndarray:
    """Which candidate each observation is associated with, or NEW_LANDMARK (-1).

    log_likelihood (..., K): log N(dz_k; 0, S_k) of each of K candidates.
    mahalanobis2 (..., K): dz_k^T S_k^-1 dz_k of each candidate.
    criterion: "likelihood" (argmax likelihood, new below ``min_likelihood``) or "mahalanobis"
        (argmin distance, new beyond ``gate``, a squared distance as from :func:`chi2_gate`).
    Leading dimensions (for example particles) are decided independently. Returns (...) ints,
    the index of the chosen candidate along the last axis, -1 where a new landmark starts
    (always when K == 0).
    """
    log_likelihood = np.asarray(log_likelihood, dtype=float)
    mahalanobis2 = np.asarray(mahalanobis2, dtype=float)
    if criterion not in CRITERIA:
        raise ValueError(f"unknown association criterion {criterion!r}; known: {CRITERIA}")
    score = log_likelihood if criterion == "likelihood" else mahalanobis2
    if score.shape[-1] == 0:
        return np.full(score.shape[:-1], NEW_LANDMARK, dtype=int)
    likelihood = criterion == "likelihood"
    K = score.shape[-1]
    flat = score.reshape(-1, K)
    # argmax / argmin stop at the first NaN, so a NaN best flags the rows that hold one; only
    # those rows are decided again with NaN (degenerate S) as impossible
    best = np.argmax(flat, axis=-1) if likelihood else np.argmin(flat, axis=-1)
    best_score = flat.ravel().take(np.arange(0, flat.size, K) + best)
    bad = np.flatnonzero(np.isnan(best_score))
    if len(bad):
        fixed = np.where(np.isnan(flat[bad]), -np.inf if likelihood else np.inf, flat[bad])
        best[bad] = np.argmax(fixed, axis=-1) if likelihood else np.argmin(fixed, axis=-1)
        best_score[bad] = fixed[np.arange(len(bad)), best[bad]]
    if likelihood:
        accept = best_score >= math.log(min_likelihood)
    else:
        accept = best_score <= gate
    best, accept = best.reshape(score.shape[:-1]), accept.reshape(score.shape[:-1])
    return np.where(accept, best, NEW_LANDMARK)


class Assignment(NamedTuple):
    """A step's association under :func:`assign_exclusive`.

    landmark (..., m): the candidate index of each observation, NEW_LANDMARK (-1) where it has
        none.
    displaced (..., m): True where landmark is -1 although the observation has an acceptable
        candidate, because every acceptable candidate went to another observation of the step
        (always False in "sequential" mode). Where landmark is -1 and displaced is False, no
        candidate passes the acceptance rule: a new landmark.
    """

    landmark: np.ndarray
    displaced: np.ndarray


def acceptable(log_likelihood: np.ndarray, mahalanobis2: np.ndarray, criterion: str,
               min_likelihood: float, gate: float) -> np.ndarray:
    """Which pairings pass the acceptance rule of :func:`choose_landmark`, (...) bool: log
    likelihood >= log(min_likelihood) ("likelihood") or squared distance <= gate
    ("mahalanobis"); NaN (degenerate S) never passes. Inputs as in :func:`choose_landmark`."""
    if criterion not in CRITERIA:
        raise ValueError(f"unknown association criterion {criterion!r}; known: {CRITERIA}")
    if criterion == "likelihood":
        return np.asarray(log_likelihood, dtype=float) >= math.log(min_likelihood)
    return np.asarray(mahalanobis2, dtype=float) <= gate


def assign_exclusive(log_likelihood: np.ndarray, mahalanobis2: np.ndarray, criterion: str,
                     min_likelihood: float, gate: float, mode: str = "exclusive") -> Assignment:
    """Associate a step's m observations with K candidates, no landmark taken twice.

    log_likelihood (..., m, K): log N(dz_ik; 0, S_ik) of observation i against candidate k.
    mahalanobis2 (..., m, K): dz_ik^T S_ik^-1 dz_ik.
    criterion, min_likelihood, gate: the acceptance rule and score of :func:`choose_landmark`
        (NaN is never accepted).
    mode: "exclusive" (the default): the assignment with the most accepted pairings, no candidate
        used twice, then the best total score (sum of log-likelihoods, largest; or sum of squared
        distances, smallest); ties go to the per-observation choice where that is optimal.
        "sequential": :func:`choose_landmark` for each observation alone, which may pair two
        observations with one landmark.
    Leading dimensions (for example particles) are decided independently. Returns an
    :class:`Assignment` of (..., m) arrays; see the module note for displaced observations.
    """
    if mode not in ASSIGNMENT_MODES:
        raise ValueError(f"unknown assignment mode {mode!r}; known: {ASSIGNMENT_MODES}")
    log_likelihood = np.asarray(log_likelihood, dtype=float)
    mahalanobis2 = np.asarray(mahalanobis2, dtype=float)
    if log_likelihood.shape != mahalanobis2.shape or log_likelihood.ndim < 2:
        raise ValueError("log_likelihood and mahalanobis2 must both be (..., m, K), got "
                         f"{log_likelihood.shape} and {mahalanobis2.shape}")
    choice = np.asarray(choose_landmark(log_likelihood, mahalanobis2, criterion, min_likelihood,
                                        gate))
    displaced = np.zeros(choice.shape, dtype=bool)
    m, K = log_likelihood.shape[-2:]
    if mode == "sequential" or m < 2 or K == 0:
        return Assignment(choice, displaced)
    flat = choice.reshape(-1, m)
    # a row conflicts when two observations chose one candidate: sort, compare neighbours
    s = np.sort(flat, axis=-1)
    rows = np.flatnonzero(((s[:, 1:] == s[:, :-1]) & (s[:, 1:] >= 0)).any(axis=-1))
    if len(rows) == 0:
        return Assignment(choice, displaced)
    likelihood = criterion == "likelihood"
    score = (log_likelihood if likelihood else mahalanobis2).reshape(-1, m, K)
    ok = acceptable(log_likelihood, mahalanobis2, criterion, min_likelihood,
                    gate).reshape(-1, m, K)
    flat = flat.copy()
    if m >= ROW_BY_ROW_MIN_OBSERVATIONS and 4 * len(rows) <= m * m:
        # few rows of many observations (heavy clutter): each row alone, where the vectorised
        # solver's m (m + 1) / 2 passes would cost more than a loop over the rows
        flat[rows] = _assign_contested(score[rows], ok[rows], flat[rows], likelihood)
    else:
        # candidates acceptable in none of these rows cannot be paired: leave them out
        cols = np.flatnonzero(ok[rows].any(axis=(0, 1)))
        sub_ok = ok[rows][..., cols]
        got = _assign_rows(gated_costs(score[rows][..., cols], sub_ok, likelihood), sub_ok)
        flat[rows] = np.where(got >= 0, cols[np.maximum(got, 0)], NEW_LANDMARK)
    flat_displaced = displaced.reshape(-1, m)
    flat_displaced[rows] = (flat[rows] == NEW_LANDMARK) & ok[rows].any(axis=-1)
    return Assignment(flat.reshape(choice.shape), flat_displaced.reshape(choice.shape))


def assign_pairs(row: np.ndarray, obs: np.ndarray, cand: np.ndarray, score: np.ndarray,
                 shape: tuple[int, int, int], criterion: str, mode: str = "exclusive"
                 ) -> Assignment:
    """:func:`assign_exclusive` for B rows of m observations and K candidates given as the
    acceptable pairings alone: pairing t of observation obs[t] with candidate cand[t] in row
    row[t], of score score[t] (log-likelihood or squared distance, as the criterion ranks;
    finite), each (T,), at most once each; shape = (B, m, K). Every pairing not listed is
    unacceptable. The result equals that of :func:`assign_exclusive` on the dense scores
    (the listed ones, and elsewhere any unacceptable value): the same per-observation
    choice (the first candidate on a tie), the same solver for the rows with a conflict (row
    by row on the contested parts, or the vectorised one, by the same rule), on the same
    cost matrices. The work is O(T) plus the conflicting rows' parts instead of O(B m K).
    Returns an :class:`Assignment` of (B, m) arrays."""
    if mode not in ASSIGNMENT_MODES:
        raise ValueError(f"unknown assignment mode {mode!r}; known: {ASSIGNMENT_MODES}")
    if criterion not in CRITERIA:
        raise ValueError(f"unknown association criterion {criterion!r}; known: {CRITERIA}")
    B, m, K = shape
    likelihood = criterion == "likelihood"
    row, obs, cand = (np.asarray(a, dtype=np.int64) for a in (row, obs, cand))
    score = np.asarray(score, dtype=float)
    choice = np.full((B, m), NEW_LANDMARK, dtype=np.int64)
    displaced = np.zeros((B, m), dtype=bool)
    if len(row) == 0:
        return Assignment(choice, displaced)
    # the pairings in order of (row, observation, candidate)
    key = row * m + obs
    order = np.argsort(key * K + cand, kind="stable")
    row, obs, cand, score, key = row[order], obs[order], cand[order], score[order], key[order]
    # choose_landmark: per (row, observation) the best score, the first candidate on a tie
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    best = (np.maximum if likelihood else np.minimum).reduceat(score, start)
    size = np.diff(np.r_[start, len(key)])
    at = np.flatnonzero(score == np.repeat(best, size))
    group = np.repeat(np.arange(len(start)), size)[at]
    first = at[np.r_[True, group[1:] != group[:-1]]]
    choice.reshape(-1)[key[first]] = cand[first]
    if mode == "sequential" or m < 2 or K == 0:
        return Assignment(choice, displaced)
    # a row conflicts when two observations chose one candidate
    taken = np.bincount(row[first] * K + cand[first], minlength=B * K).reshape(B, K)
    rows = np.flatnonzero((taken >= 2).any(axis=1))
    if len(rows) == 0:
        return Assignment(choice, displaced)
    has = np.zeros(B * m, dtype=bool)
    has[key] = True
    hit = np.zeros(B, dtype=bool)
    hit[rows] = True
    in_rows = hit[row]
    if m >= ROW_BY_ROW_MIN_OBSERVATIONS and 4 * len(rows) <= m * m:
        pick = np.flatnonzero(in_rows)
        _assign_contested_pairs(row[pick], obs[pick], cand[pick],
                                -score[pick] if likelihood else score[pick], choice, K)
    else:
        # the vectorised solver on the dense problem of these rows, as assign_exclusive
        local = np.searchsorted(rows, row[in_rows])
        ok = np.zeros((len(rows), m, K), dtype=bool)
        sc = np.zeros((len(rows), m, K))
        ok[local, obs[in_rows], cand[in_rows]] = True
        sc[local, obs[in_rows], cand[in_rows]] = score[in_rows]
        cols = np.flatnonzero(ok.any(axis=(0, 1)))
        sub_ok = ok[..., cols]
        got = _assign_rows(gated_costs(sc[..., cols], sub_ok, likelihood), sub_ok)
        choice[rows] = np.where(got >= 0, cols[np.maximum(got, 0)], NEW_LANDMARK)
    displaced[rows] = (choice[rows] == NEW_LANDMARK) & has.reshape(B, m)[rows]
    return Assignment(choice, displaced)


def _assign_contested_pairs(row: np.ndarray, obs: np.ndarray, cand: np.ndarray,
                            cost: np.ndarray, choice: np.ndarray, K: int) -> None:
    """:func:`_assign_contested` on the acceptable pairings of the conflicting rows (row, obs,
    cand in order of (row, obs, cand), and cost = -score or score, each (T,)), into choice
    (B, m), K candidates: per row, the observations with an acceptable candidate that
    another observation also accepts, in connected parts (from SPLIT_MIN_OBSERVATIONS of
    them on), each part's observations and candidates in ascending order, the same gated
    cost matrix for ``scipy.optimize.linear_sum_assignment``."""
    from scipy.optimize import linear_sum_assignment
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    B, m = choice.shape
    # candidates accepted by two or more observations of their row, and the observations
    # with such a candidate
    rc = row * K + cand
    contested = np.bincount(rc, minlength=B * K)[rc] >= 2
    ro = row * m + obs
    hot = np.zeros(B * m, dtype=bool)
    hot[ro[contested]] = True
    keep = hot[ro]
    row, obs, cand, cost = row[keep], obs[keep], cand[keep], cost[keep]
    if len(row) == 0:
        return
    bounds = np.r_[np.flatnonzero(np.r_[True, row[1:] != row[:-1]]), len(row)]
    seen = np.zeros(K, dtype=bool)
    for a, b in itertools.pairwise(bounds):
        r = int(row[a])
        o = obs[a:b]
        new_o = np.r_[True, o[1:] != o[:-1]]          # sorted within the row
        o_ids = o[new_o]
        if len(o_ids) < 2:
            continue
        o_of = np.cumsum(new_o) - 1
        c = cand[a:b]
        seen[:] = False
        seen[c] = True
        c_ids = np.flatnonzero(seen)
        c_of = (np.cumsum(seen) - 1)[c]
        n_o, n_c = len(o_ids), len(c_ids)
        if n_o < SPLIT_MIN_OBSERVATIONS:
            part = np.zeros(n_o + n_c, dtype=int)
        else:
            graph = coo_matrix((np.ones(b - a), (o_of, n_o + c_of)),
                               shape=(n_o + n_c, n_o + n_c))
            _, part = connected_components(graph, directed=False)
        choice[r, o_ids] = NEW_LANDMARK
        single = not part.any()
        pair_part = part[o_of]
        for p in range(int(part[:n_o].max()) + 1):
            if single:
                po, pc, t = np.arange(n_o), np.arange(n_c), np.arange(b - a)
            else:
                po = np.flatnonzero(part[:n_o] == p)
                if len(po) == 0:
                    continue
                pc = np.flatnonzero(part[n_o:] == p)
                t = np.flatnonzero(pair_part == p)
            ct = cost[a + t]
            lo, hi = ct.min(), ct.max()
            # gated_costs' W; every accepted cost c - lo <= hi - lo lies below it
            W = len(po) * (hi - lo) * (1.0 + 1e-9) + 1.0
            gated = np.full((len(po), len(pc)), W)
            gated[np.searchsorted(po, o_of[t]), np.searchsorted(pc, c_of[t])] = ct - lo
            rr, col = linear_sum_assignment(gated)
            paired = gated[rr, col] < W
            choice[r, o_ids[po[rr[paired]]]] = c_ids[pc[col[paired]]]


def gated_costs(score: np.ndarray, ok: np.ndarray, likelihood: bool) -> np.ndarray:
    """The lexicographic objective of :func:`assign_exclusive` as one linear assignment cost.

    score (B, m, K), ok (B, m, K) the acceptable pairings; likelihood: True when larger scores
    are better. Returns (B, m, K + m) costs >= 0: m dummy columns (cost W, "unpaired") so that
    every observation can be assigned, a pairing that is not acceptable also W, an accepted one
    c in [0, C], the score turned into a cost and shifted per row, with W = m C (1 + 1e-9) + 1. An
    assignment with one accepted pairing more always costs less (the at most m pairings spread
    over less than W); among equally many, the total c decides.
    """
    B, m, K = score.shape
    c = -score if likelihood else score
    flat_ok = ok.reshape(B, -1)
    any_ok = flat_ok.any(axis=-1)
    lo = np.where(any_ok, np.where(flat_ok, c.reshape(B, -1), np.inf).min(axis=-1, initial=np.inf), 0.0)
    hi = np.where(any_ok, np.where(flat_ok, c.reshape(B, -1), -np.inf).max(axis=-1, initial=-np.inf),
                  0.0)
    W = (m * (hi - lo) * (1.0 + 1e-9) + 1.0)[:, None, None]   # + 1 alone is lost for huge C
    cost = np.empty((B, m, K + m))
    cost[..., :K] = np.where(ok, c - lo[:, None, None], W)
    cost[..., K:] = W
    return cost


def _assign_contested(score: np.ndarray, ok: np.ndarray, choice: np.ndarray,
                      likelihood: bool) -> np.ndarray:
    """The exclusive assignment of each of B rows alone, solved only where it can differ from
    the per-observation choice.

    score, ok (B, m, K) as in :func:`gated_costs`; choice (B, m) the per-observation choice.
    The objective decomposes over the connected parts of the graph of acceptable pairings, and
    a part with one observation is decided by its choice. So per row each part with two or more
    observations goes alone to ``scipy.optimize.linear_sum_assignment``: under heavy clutter
    many parts of a few observations each, where one problem over all of them would cost the
    cube of their number. Returns the (B, m) assignment.
    """
    from scipy.optimize import linear_sum_assignment
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    out = choice.copy()
    for b in range(len(score)):
        okb = ok[b]
        obs = np.flatnonzero((okb & (okb.sum(axis=0) >= 2)).any(axis=1))
        if len(obs) < 2:
            continue
        cands = np.flatnonzero(okb[obs].any(axis=0))
        sub_ok = okb[np.ix_(obs, cands)]
        n_o, n_c = len(obs), len(cands)
        if n_o < SPLIT_MIN_OBSERVATIONS:   # one small problem: not worth splitting
            part = np.zeros(n_o + n_c, dtype=int)
        else:
            i, k = np.nonzero(sub_ok)
            graph = coo_matrix((np.ones(len(i)), (i, n_o + k)), shape=(n_o + n_c, n_o + n_c))
            _, part = connected_components(graph, directed=False)
        sub = score[b][np.ix_(obs, cands)]
        c_all = -sub if likelihood else sub
        out[b, obs] = NEW_LANDMARK
        # parts in order of their label: one stable sort instead of a search per part
        order_o = np.argsort(part[:n_o], kind="stable")
        order_c = np.argsort(part[n_o:], kind="stable")
        bounds_o = np.searchsorted(part[:n_o][order_o], np.arange(part.max() + 2))
        bounds_c = np.searchsorted(part[n_o:][order_c], np.arange(part.max() + 2))
        for p in range(part.max() + 1):
            po = order_o[bounds_o[p]:bounds_o[p + 1]]
            if len(po) == 0:
                continue
            pc = order_c[bounds_c[p]:bounds_c[p + 1]]
            p_ok = sub_ok[np.ix_(po, pc)]
            c = c_all[np.ix_(po, pc)]
            # gated_costs without the dummy columns: a rectangular assignment leaves the
            # surplus rows unpaired, and a pairing at cost W is one too; the same optimum of a
            # smaller problem
            lo, hi = c[p_ok].min(), c[p_ok].max()
            # W > n C also where C is so large that + 1 would be lost in round-off
            cost = np.where(p_ok, c - lo, len(po) * (hi - lo) * (1.0 + 1e-9) + 1.0)
            r, col = linear_sum_assignment(cost)
            paired = p_ok[r, col]
            out[b, obs[po[r[paired]]]] = cands[pc[col[paired]]]
    return out


def _assign_rows(cost: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Minimum-cost assignment of every observation to a distinct column, for B rows at once.

    cost (B, m, K + m) from :func:`gated_costs`, ok (B, m, K). Returns (B, m) candidate indices,
    NEW_LANDMARK where an observation got a dummy column or a pairing that is not acceptable.

    The shortest augmenting path method of ``scipy.optimize.linear_sum_assignment`` (Crouse 2016,
    "On implementing 2D rectangular assignment algorithms"), vectorised over the rows: observation
    r = 0 .. m-1 is added by a Dijkstra search on reduced costs that passes at most r assigned
    columns before it reaches a free one: at most m (m + 1) / 2 steps of O(B (K + m)), each step
    on the rows still searching only (most reach a free column at once).
    """
    B, m, C = cost.shape
    K = C - m
    ar = np.arange(B)
    u = np.zeros((B, m))
    v = np.zeros((B, C))
    col4row = np.full((B, m), -1)
    row4col = np.full((B, C), -1)
    for cur in range(m):
        shortest = np.full((B, C), np.inf)
        path = np.full((B, C), -1)
        SR = np.zeros((B, m), dtype=bool)
        SC = np.zeros((B, C), dtype=bool)
        i = np.full(B, cur)
        min_val = np.zeros(B)
        sink = np.full(B, -1)
        idx = ar  # the rows still searching; most reach a free column at the first step
        while len(idx):
            ii = i[idx]
            SR[idx, ii] = True
            r = min_val[idx, None] + cost[idx, ii] - u[idx, ii][:, None] - v[idx]
            sh, sc = shortest[idx], SC[idx]
            better = ~sc & (r < sh)
            sh = np.where(better, r, sh)
            shortest[idx] = sh
            path[idx] = np.where(better, ii[:, None], path[idx])
            open_ = np.where(sc, np.inf, sh)
            low = open_.min(axis=1)
            tie = open_ == low[:, None]
            r4c = row4col[idx]
            free = tie & (r4c == -1)  # among equally short, a free column ends the search
            j = np.where(free.any(axis=1), free.argmax(axis=1), tie.argmax(axis=1))
            min_val[idx] = low
            SC[idx, j] = True
            owner = r4c[np.arange(len(idx)), j]
            reached = owner == -1
            sink[idx[reached]] = j[reached]
            i[idx[~reached]] = owner[~reached]
            idx = idx[~reached]
        u[:, cur] += min_val
        others = SR.copy()
        others[:, cur] = False
        through = np.take_along_axis(shortest, np.maximum(col4row, 0), axis=1)
        u += np.where(others, min_val[:, None] - through, 0.0)
        v -= np.where(SC, min_val[:, None] - shortest, 0.0)
        j = sink.copy()
        idx = ar
        while len(idx):  # augment along the path back to observation cur
            jj = j[idx]
            ii = path[idx, jj]
            row4col[idx, jj] = ii
            j[idx] = col4row[idx, ii]
            col4row[idx, ii] = jj
            idx = idx[ii != cur]
    out = np.where(col4row < K, col4row, NEW_LANDMARK)
    rows, obs = np.nonzero(out >= 0)
    reject = ~ok[rows, obs, out[rows, obs]]
    out[rows[reject], obs[reject]] = NEW_LANDMARK
    return out
