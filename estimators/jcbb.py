"""Joint compatibility branch and bound (JCBB; Neira & Tardos 2001, "Data association in
stochastic mapping using the joint compatibility test").

Notation. A step has m observations z_i and n candidate landmarks. For the pairing (i, j) of
observation i with landmark j, nu_ij = z_i - h_j(x) is the innovation (2,) and H_ij = dh_j/dx
(2, d) the Jacobian of the expected measurement with respect to a state x of d coordinates with
covariance P (d, d): typically the pose and the n candidate landmarks, x = (pose, m_0, ...,
m_{n-1}), d = 3 + 2 n. A hypothesis H = {(i, j_i)} pairs some observations, each with a distinct
landmark (the others are unpaired: "null"). Its joint innovation nu_H stacks the nu_ij; its
covariance is

    S_H = H_H P H_H^T + R_H,    H_H = [H_ij; ...] (2|H|, d),  R_H = blockdiag(R_i) (2|H|, 2|H|),

so the pairings are correlated through the pose and the landmarks, and its joint NIS is
D2_H = nu_H^T S_H^-1 nu_H.

Criterion. Individual compatibility: a pairing (i, j) is a candidate when
nu_ij^T S_ij^-1 nu_ij <= chi2(2, p) (p the gate probability). Joint compatibility: the search runs
over the observations in order, each either paired with a candidate landmark not yet used or
left unpaired, and continues from a hypothesis only when D2_H <= chi2(2 |H|, p) (this holds for
every prefix of the returned hypothesis: the hypotheses of Neira & Tardos' recursion). Among
those it returns the best under one of two objectives:

* likelihood (``null_density`` lambda given): the largest log-likelihood ratio of the hypothesis
  against leaving every observation unpaired,

      Lambda_H = ln N(nu_H; 0, S_H) - |H| ln lambda
               = -D2_H / 2 - ln det(2 pi S_H) / 2 - |H| ln lambda,

  where lambda (1 / measurement-space volume) is the density of an observation that is none of
  the candidates: clutter or a landmark not yet mapped. A pairing is worth making only where it
  explains its observation better than that density does, so a clutter observation that happens
  to be jointly compatible with some landmark stays unpaired. Pairings one after the other add
  to Lambda_H the gain ln N(r; 0, S_c) - ln lambda of each, with r, S_c the innovation and its
  covariance conditioned on the pairings before it (the factor below), and Lambda_H does not
  depend on their order. One observation and one candidate: paired exactly when
  N(nu; 0, S) >= lambda (and inside the gate), the per-observation likelihood rule of
  estimators/association.py with min_likelihood = lambda. Ties go to the first found.
* pairings (``null_density`` None; Neira & Tardos' rule): the most pairings, ties to the smaller
  D2_H (to the first found when equal). It has no model of clutter: a hypothesis that pairs a
  clutter observation or the first sighting of an unmapped landmark with a jointly compatible
  landmark beats the one that leaves it out, however unlikely the pairing; with clutter or
  closely spaced landmarks this forces observations onto wrong landmarks.

Method. Depth-first branch and bound. Candidates of an observation are tried in order of their
individual NIS (likelihood: their individual ln N(nu_ij; 0, S_ij)), the null pairing last.
Pairings: a branch is pruned when its pairings plus the observations left cannot exceed the best
pairings found, or can only equal them with a D2_H already no smaller than the best one's (D2_H
never decreases as pairings are added). Likelihood: a branch is pruned when Lambda_H plus the
most the observations left can add cannot exceed the best Lambda_H found. A pairing (i, j) adds
at most g_ij = max(0, -ln(2 pi sqrt(det R_i)) - ln lambda), since every conditional S_c >= R_i.
With ``landmark_columns`` the floor is higher: no other pairing observes landmark j (mutual
exclusion), so what the pairings before it tell about the state is at most the state without
landmark j, exactly, and S_c >= H_m C_j H_m^T + R_i, C_j = ((P^-1)_jj)^-1 the covariance of
landmark j given every other coordinate, so g_ij = max(0, -ln(2 pi sqrt(det of that floor)) -
ln lambda). The observations left, each paired with a distinct landmark or with none, add at
most the heaviest matching of their g_ij (one assignment problem per suffix of the order,
solved once per call), which is no more than the sum of each one's largest g_ij. S_H is
never inverted: the search keeps L^-1 for the Cholesky factor S_H = L L^T of the current
hypothesis and extends it by the 2x2 block of each new pairing, so a node costs
O(|H| (|H| + d)), its D2_H grows by one 2-vector's squared norm and ln det S_H by
2 ln det L22.

Complexity. Worst case exponential, O((n + 1)^m) nodes, when everything is compatible with
everything; with a tight gate few pairings are candidates and a step visits tens of nodes.

Budget. ``max_nodes`` (default :data:`DEFAULT_MAX_NODES`) caps the nodes visited (a node is a
hypothesis extended by one observation, paired or null; the root counts). When the cap is reached
the search stops and returns the best hypothesis found so far with ``cut=True``: a jointly
compatible hypothesis that is a lower bound on the optimum (pairings: on its number of
pairings, and its D2_H is not necessarily the smallest among hypotheses with that many;
likelihood: on Lambda_H). An ``initial`` hypothesis is the first incumbent, its pairings taken
in the search's order and each left out where it would break the joint compatibility, so a cut
search returns one at least as good as that part of it.

Order. ``order = "given"`` decides the observations in the order they come;
``"fewest_candidates"`` first those with the fewest individually compatible candidates (fail
first: the few-way decisions near the root, the many-way ones deep in the tree, where the bound
prunes them against a better incumbent). Uncut, each returns the optimum over the hypotheses
that are jointly compatible at every prefix in its order (Neira & Tardos' recursion in that
order: for a few hypotheses the two sets differ); under a budget the order decides what the
search reaches. On ``dense`` with 1 false detection per step (EKF-SLAM, about 21 observations
and 30 candidate landmarks per step, the landmark floor and the matching in the bound) the
budget of 10 000 nodes cuts the search in 100-252 of 499 steps on scenario seeds 1-5 in the
given order and in 66-205 with the fewest candidates first (README, "Association").
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from .association import NEW_LANDMARK, assign_exclusive, chi2_gate
from .models.measurement import (
    measurement_residual,
    measurement_with_jacobians,
)

DEFAULT_MAX_NODES = 10_000
ORDERS = ("given", "fewest_candidates")
POSE_DIM = 3
_TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class JCBBResult:
    """The hypothesis JCBB returns.

    landmark (m,): the landmark index paired with each observation, NEW_LANDMARK (-1) if none.
    nis: its joint NIS D2_H = nu_H^T S_H^-1 nu_H (0 for no pairing).
    log_likelihood_ratio: its Lambda_H under the likelihood criterion (module note; 0 for no
        pairing), NaN under the pairings criterion.
    nodes: nodes visited.
    cut: True when the node budget stopped the search (the result is then a lower bound).
    compatible (m, n): the individually compatible pairings.
    objective: "likelihood" or "pairings" (module note).
    """

    landmark: np.ndarray
    nis: float
    log_likelihood_ratio: float
    nodes: int
    cut: bool
    compatible: np.ndarray
    objective: str = "pairings"

    @property
    def num_pairings(self) -> int:
        return int(np.count_nonzero(self.landmark != NEW_LANDMARK))

    @property
    def displaced(self) -> np.ndarray:
        """(m,) True where an observation is unpaired although it has an individually compatible
        landmark (taken by another observation, or jointly incompatible): ambiguous, better
        dropped than started as a new landmark (see estimators/association.py)."""
        return (self.landmark == NEW_LANDMARK) & self.compatible.any(axis=-1)


def jcbb(nu: np.ndarray, H: np.ndarray, P: np.ndarray, R: np.ndarray, gate_probability: float,
         max_nodes: int = DEFAULT_MAX_NODES, allowed: np.ndarray | None = None,
         initial: np.ndarray | None = None, null_density: float | None = None,
         order: str = "given", landmark_columns: np.ndarray | None = None) -> JCBBResult:
    """Joint compatibility branch and bound over a step's observations (see the module note).

    nu (m, n, 2): innovation nu_ij = z_i - h_j(x) of observation i against landmark j, the
        bearing wrapped.
    H (n, 2, d) or (m, n, 2, d): H_ij = dh_j/dx; (n, 2, d) when it depends on the landmark only
        (the usual case: the expected measurement of landmark j is the same for every i).
    P (d, d): covariance of the state coordinates H differentiates by (symmetric, PSD).
    R (2, 2) or (m, 2, 2): measurement noise covariance of each observation (SPD).
    gate_probability: p of the chi-square gates, in (0, 1).
    max_nodes: node budget (>= 1).
    allowed (m, n) bool, optional: pairings that may be considered at all (e.g. landmarks in the
        field of view); others count as incompatible.
    initial (m,) int, optional: a hypothesis to start from (landmark index or -1 per
        observation, for example the per-observation choice under mutual exclusion). Its
        pairings that keep it jointly compatible, in the search's order (module note,
        "Budget"), are the incumbent the search must beat, so that the bound prunes from the
        first node on and a search cut by the budget returns a hypothesis at least as good as
        they are.
    null_density: lambda > 0, the density (1 / measurement-space volume, e.g. 1 / (m rad)) of
        an observation that is none of the candidates (clutter or a landmark not yet mapped):
        the likelihood criterion (module note). None: the pairings criterion.
    order: the order in which the search decides the observations (module note, "Order"):
        "given" (as they come) or "fewest_candidates" (fewest individually compatible
        candidates first).
    landmark_columns (n, 2) int, optional: the state columns of landmark j, when every H_ij is
        zero outside the pose (and calibration) columns and landmark j's own. The likelihood
        objective's bound then uses each landmark's covariance given the rest of the state
        (module note, "Method"): the same optimum, fewer nodes.
    """
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    nu = np.asarray(nu, dtype=float)
    if nu.ndim != 3 or nu.shape[-1] != 2:
        raise ValueError(f"nu must be (m, n, 2), got {nu.shape}")
    if landmark_columns is not None:
        landmark_columns = np.asarray(landmark_columns, dtype=int)
        if landmark_columns.shape != (nu.shape[1], 2):
            raise ValueError(f"landmark_columns must be (n, 2) = ({nu.shape[1]}, 2) column "
                             f"indices, got shape {landmark_columns.shape}")
    m, n = nu.shape[:2]
    P = np.asarray(P, dtype=float)
    d = P.shape[0]
    H = np.asarray(H, dtype=float)
    if H.shape[-3:] != (n, 2, d) or H.ndim not in (3, 4) or H.shape[:-3] not in ((), (m,)) \
            or P.shape != (d, d):
        raise ValueError(f"H must be (n, 2, d) or (m, n, 2, d) and P (d, d); got H {H.shape}, "
                         f"P {P.shape} for m={m}, n={n}")
    R = np.broadcast_to(np.asarray(R, dtype=float), (m, 2, 2))
    if max_nodes < 1:
        raise ValueError(f"max_nodes must be at least 1, got {max_nodes}")
    if null_density is not None and not null_density > 0.0:
        raise ValueError(f"null_density must be positive, got {null_density}")
    gate = _chi2(gate_probability, 2)
    thresholds = [0.0, gate] + [_chi2(gate_probability, 2 * k) for k in range(2, m + 1)]

    HP = H @ P                                                    # ([m,] n, 2, d)
    S = HP @ np.swapaxes(H, -1, -2) + R[:, None]                  # (m, n, 2, 2)
    H_given = H                                                   # ([m,] n, 2, d)
    H, HP = np.broadcast_to(H, (m, n, 2, d)), np.broadcast_to(HP, (m, n, 2, d))
    det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
    x, y = nu[..., 0], nu[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        d2 = (S[..., 1, 1] * x * x - (S[..., 0, 1] + S[..., 1, 0]) * x * y
              + S[..., 0, 0] * y * y) / det
    compatible = (det > 0) & (S[..., 0, 0] > 0) & (d2 <= gate)
    if allowed is not None:
        compatible &= np.asarray(allowed, dtype=bool)
    log_null = most_gain = None
    rank = d2
    if null_density is not None:
        log_null = float(np.log(null_density))
        with np.errstate(invalid="ignore"):
            rank = 0.5 * d2 + 0.5 * np.log(det)   # -ln N(nu_ij; 0, S_ij) up to a constant
        # S_c >= R_i for every conditional S_c of observation i (module note), so a pairing
        # (i, j) adds at most -ln(2 pi sqrt(det R_i)) - ln lambda, and 0 when i stays unpaired
        det_R = R[:, 0, 0] * R[:, 1, 1] - R[:, 0, 1] * R[:, 1, 0]
        per_R = np.maximum(0.0, -np.log(_TWO_PI * np.sqrt(det_R)) - log_null)
        gain = np.where(compatible, per_R[:, None], 0.0)                 # (m, n)
        if landmark_columns is not None and compatible.any():
            # on H as given: (n, 2, d) when it is the same for every observation
            _check_landmark_columns(H_given, landmark_columns)
            tight = _landmark_floor_gain(H_given, P, R, compatible, landmark_columns, log_null)
            if tight is not None:
                # a margin for C_j's round-off, so that the floor never prunes a near-tie
                tight = tight + 1e-9 * (1.0 + np.abs(tight))
                gain = np.where(np.isfinite(tight), np.minimum(gain, tight), gain)
    perm = np.arange(m)
    if order == "fewest_candidates":
        # fail first: a stable sort keeps the given order among equally many candidates
        perm = np.argsort(compatible.sum(axis=1), kind="stable")
        # the search reads observation k's rows as perm[k]'s (only these copies cost anything)
        nu, H, HP, S = nu[perm], H[perm], HP[perm], S[perm]
        if log_null is not None:
            gain = gain[perm]
    if log_null is not None:
        most_gain = _suffix_matchings(gain)
    candidates = [sorted(np.flatnonzero(compatible[i]).tolist(), key=lambda j, i=i: rank[i, j])
                  for i in perm]
    search = _Search(nu, H, HP, S, candidates, thresholds, max_nodes, d, log_null, most_gain)
    if initial is not None:
        search.seed([(k, int(initial[i])) for k, i in enumerate(perm)
                     if initial[i] >= 0 and compatible[i, initial[i]]])
    search.run()
    landmark = np.full(m, NEW_LANDMARK, dtype=int)
    for k, j in search.best:
        landmark[perm[k]] = j
    if log_null is None:
        return JCBBResult(landmark, search.best_nis, float("nan"), search.nodes, search.cut,
                          compatible, "pairings")
    return JCBBResult(landmark, search.best_nis, search.best_score, search.nodes, search.cut,
                      compatible, "likelihood")


def _check_landmark_columns(H: np.ndarray, columns: np.ndarray) -> None:
    """Refuse ``landmark_columns`` (n, 2) that are outside the state or that another
    candidate's H reads: the floor holds only when landmark j's columns are its own."""
    n, d = H.shape[-3], H.shape[-1]
    if columns.min(initial=0) < 0 or columns.max(initial=0) >= d:
        raise ValueError(f"landmark_columns must be in [0, {d}), got {columns.min()} .. "
                         f"{columns.max()}")
    read = np.abs(H[..., columns.ravel()]).reshape(*H.shape[:-1], n, 2).sum(axis=(-3, -1))
    read[..., np.arange(n), np.arange(n)] = 0.0            # (.., n, n): H_l on j's columns
    if np.any(read > 0.0):
        raise ValueError("landmark_columns: some candidate's H is nonzero in another "
                         "candidate's columns")


def _suffix_matchings(gain: np.ndarray) -> np.ndarray:
    """(m + 1,) the bound of the likelihood search: entry k is the most observations k .. m-1
    (in the search's order) can add to Lambda_H, the heaviest matching of those rows of
    ``gain`` (m, n) (each pairing's largest gain, >= 0; 0 where incompatible) with distinct
    landmarks (mutual exclusion: two observations never gain from one landmark); the last is 0.
    It is never above the sum of each row's largest gain, the bound without the exclusion."""
    m = len(gain)
    out = np.zeros(m + 1)
    for k in range(m - 1, -1, -1):
        rows = gain[k:]
        live = rows.any(axis=0)
        if not live.any():
            continue
        sub = rows[:, live]
        r, c = linear_sum_assignment(sub, maximize=True)
        out[k] = float(sub[r, c].sum())
    return out


def _landmark_floor_gain(H, P, R, compatible, columns, log_null):
    """(m, n) the most the pairing (i, j) can add to Lambda_H (0 where incompatible), for
    H ([m,] n, 2, d), P (d, d), R (m, 2, 2), compatible (m, n), when each candidate j's H_ij
    is zero outside the pose block and j's own columns ``columns[j]`` ((n, 2)): no other
    pairing observes landmark j, so every conditional S_c of (i, j) is at least
    H_m C_j H_m^T + R_i, with C_j = ((P^-1)_jj)^-1 the covariance of landmark j given every
    other coordinate (NaN where that floor is not a covariance). None when P is not positive
    definite."""
    try:
        L = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return None
    Li = np.linalg.solve(L, np.eye(len(P)))
    info = Li.T @ Li                                              # P^-1
    cols = np.asarray(columns, dtype=int)                         # (n, 2)
    blocks = info[cols[:, :, None], cols[:, None, :]]             # (n, 2, 2)
    C = np.linalg.inv(blocks)                                     # (n, 2, 2)
    n = len(cols)
    # H_ij's two columns of landmark j, ([m,] n, 2, 2)
    Hm = H[..., np.arange(n)[:, None, None], np.arange(2)[None, :, None], cols[:, None, :]]
    S = Hm @ C @ np.swapaxes(Hm, -1, -2) + R[:, None]                 # (m, n, 2, 2)
    det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        g = -np.log(_TWO_PI * np.sqrt(det)) - log_null
    return np.where(compatible, np.maximum(0.0, g), 0.0)


@lru_cache(maxsize=256)
def _chi2(probability: float, dof: int) -> float:
    """:func:`chi2_gate`, remembered: scipy's ppf costs tens of microseconds a call."""
    return chi2_gate(probability, dof)


class _Search:
    """The depth-first search of :func:`jcbb` with the factor of S_H kept incrementally.

    For the current hypothesis of k pairings: Linv[:2k, :2k] = L^-1 with S_H = L L^T,
    HPpath[:2k] = H_H P (2k, d) and w[:2k] = L^-1 nu_H, so that D2_H = |w|^2.

    A node is (k, nis, score): its pairings, D2_H and Lambda_H (0 for the pairings criterion).
    ``log_null`` is ln(lambda) for the likelihood criterion, None for the pairings criterion;
    ``most_gain[i]`` is the largest gain the observations i .. m-1 can still add (the bound).
    """

    def __init__(self, nu, H, HP, S, order, thresholds, max_nodes, d, log_null=None,
                 most_gain=None):
        m = len(order)
        self.nu, self.H, self.HP, self.S = nu, H, HP, S
        self.order, self.thresholds, self.max_nodes, self.m = order, thresholds, max_nodes, m
        self.log_null, self.most_gain = log_null, most_gain
        self.Linv = np.zeros((2 * m, 2 * m))
        self.HPpath = np.zeros((2 * m, d))
        self.w = np.zeros(2 * m)
        self.used: set[int] = set()
        self.path: list[tuple[int, int]] = []
        self.best: list[tuple[int, int]] = []
        self.best_nis = 0.0
        self.best_score = 0.0
        self.nodes = 0
        self.cut = False

    def run(self) -> None:
        self._visit(0, 0.0, 0.0)

    def seed(self, pairs: list[tuple[int, int]]) -> None:
        """Take ``pairs`` (in observation order) as the incumbent, each in turn where it keeps
        the hypothesis jointly compatible and its landmark is not taken yet, and left unpaired
        where not: a hypothesis of the search (jointly compatible at every prefix), kept when it
        is better than the empty one. One pairing that breaks the joint test costs the incumbent
        that pairing, not the others."""
        kept: list[tuple[int, int]] = []
        used: set[int] = set()
        nis = score = 0.0
        for i, j in pairs:
            if j in used:            # a landmark taken twice: no hypothesis of the search
                continue
            grown = self._extend(len(kept), i, j, nis)
            if grown is None:
                continue
            nis, gain = grown
            score += gain
            kept.append((i, j))
            used.add(j)
        if self._better(len(kept), nis, score):
            self.best, self.best_nis, self.best_score = kept, nis, score

    def _better(self, k: int, nis: float, score: float) -> bool:
        """Is the hypothesis (k pairings, D2_H = nis, Lambda_H = score) better than the best?"""
        if self.log_null is not None:
            return score > self.best_score
        best = len(self.best)
        return k > best or (k == best and nis < self.best_nis)

    def _bound_allows(self, i: int, k: int, nis: float, score: float) -> bool:
        """Can a branch at (k pairings, nis, score) with observations i .. m-1 still to decide
        beat the best? Pairings: at most k + m - i of them, D2_H >= nis (it never decreases as
        pairings are added); likelihood: Lambda_H at most score + most_gain[i]."""
        if self.log_null is not None:
            return score + self.most_gain[i] > self.best_score
        most, best = k + self.m - i, len(self.best)
        return most > best or (most == best and nis < self.best_nis)

    def _visit(self, i: int, nis: float, score: float) -> None:
        """Visit the node of the current path (observations before i decided), D2_H = nis,
        Lambda_H = score."""
        if self.nodes >= self.max_nodes:
            self.cut = True
            return
        self.nodes += 1
        k = len(self.path)
        if self._better(k, nis, score):
            self.best, self.best_nis, self.best_score = list(self.path), nis, score
        if i == self.m:
            return
        for j in self.order[i]:
            if self.cut:
                return
            if j in self.used or not self._bound_allows(i, k + 1, nis, score):
                continue
            grown = self._extend(k, i, j, nis)
            if grown is None:
                continue
            new_nis, gain = grown
            if not self._bound_allows(i + 1, k + 1, new_nis, score + gain):
                continue
            self.path.append((i, j))
            self.used.add(j)
            self._visit(i + 1, new_nis, score + gain)
            self.path.pop()
            self.used.discard(j)
        if not self.cut and self._bound_allows(i + 1, k, nis, score):
            self._visit(i + 1, nis, score)

    def _extend(self, k: int, i: int, j: int, nis: float) -> tuple[float, float] | None:
        """(D2, gain) of the current hypothesis (k pairings) plus (i, j) if jointly compatible,
        with the factor rows 2k:2k+2 written for it; None if not compatible. The gain is the
        pairing's term of Lambda_H (0 for the pairings criterion).

        With S_H' = [[S_H, B], [B^T, S_ij]], B = H_H P H_ij^T and X = L^-1 B, the new factor
        block is L22 = chol(S_ij - X^T X) and the new part of L^-1 nu is
        L22^-1 (nu_ij - X^T w); det S_H' = det S_H (det L22)^2."""
        Sij, nij = self.S[i, j], self.nu[i, j]
        if k:
            B = self.HPpath[:2 * k] @ self.H[i, j].T                     # (2k, 2)
            X = self.Linv[:2 * k, :2 * k] @ B                            # (2k, 2)
            Sc = Sij - X.T @ X
            r = nij - X.T @ self.w[:2 * k]
        else:
            X, Sc, r = None, Sij, nij
        a2 = Sc[0, 0]
        if not a2 > 0.0:
            return None
        a = np.sqrt(a2)
        b = 0.5 * (Sc[0, 1] + Sc[1, 0]) / a
        c2 = Sc[1, 1] - b * b
        if not c2 > 0.0:
            return None
        c = np.sqrt(c2)
        w0 = r[0] / a
        w1 = (r[1] - b * w0) / c
        step = w0 * w0 + w1 * w1
        grown = nis + step
        if not grown <= self.thresholds[k + 1]:
            return None
        L22inv = np.array([[1.0 / a, 0.0], [-b / (a * c), 1.0 / c]])
        rows = slice(2 * k, 2 * k + 2)
        if k:
            self.Linv[rows, :2 * k] = -L22inv @ X.T @ self.Linv[:2 * k, :2 * k]
        self.Linv[rows, rows] = L22inv
        self.HPpath[rows] = self.HP[i, j]
        self.w[2 * k], self.w[2 * k + 1] = w0, w1
        gain = 0.0
        if self.log_null is not None:
            # ln N(r; 0, Sc) - ln lambda, with det Sc = (a c)^2
            gain = -0.5 * step - float(np.log(_TWO_PI * a * c)) - self.log_null
        return float(grown), gain


def null_density(params: Any) -> float | None:
    """The ``null_density`` of :func:`jcbb` for an estimator's parameters (``jcbb_objective``
    and ``min_likelihood``, estimators/params.py): min_likelihood for the likelihood objective,
    None for the pairings objective."""
    return params.min_likelihood if params.jcbb_objective == "likelihood" else None


def estimator_jcbb(nu: np.ndarray, H: np.ndarray, P: np.ndarray, R: np.ndarray, params: Any,
                   log_likelihood: np.ndarray, mahalanobis2: np.ndarray, gate: float,
                   first: int) -> JCBBResult:
    """:func:`jcbb` as EKF-SLAM and the GTSAM smoother run it (``association = "jcbb"``).

    nu, H, P, R: as for :func:`jcbb`, in the layout of :func:`pair_innovations` with the
        candidates' columns from ``first`` on (the landmark floor's ``landmark_columns``).
    params: the estimator's parameters (gate_probability, jcbb_max_nodes, jcbb_objective with
        min_likelihood, jcbb_order; estimators/params.py).
    log_likelihood, mahalanobis2 (m, n): each pairing's individual score, and gate the
        chi-square gate: the choice under mutual exclusion (nearest neighbour, Mahalanobis,
        :func:`estimators.association.assign_exclusive`) is where the search starts: its
        pairings that keep the joint test are the first incumbent (:func:`jcbb`, ``initial``),
        so that a search the budget cuts returns a hypothesis at least as good as they are.
    """
    start = assign_exclusive(log_likelihood, mahalanobis2, "mahalanobis", params.min_likelihood,
                             gate).landmark
    return jcbb(nu, H, P, R, params.gate_probability, max_nodes=params.jcbb_max_nodes,
                initial=start, null_density=null_density(params), order=params.jcbb_order,
                landmark_columns=pair_columns(first, nu.shape[1]))


def pair_columns(first: int, n: int) -> np.ndarray:
    """(n, 2) the state columns of the n candidates in the layout of :func:`pair_innovations`
    (the robot block's ``first`` columns, then two per candidate): ``landmark_columns``."""
    return first + 2 * np.arange(n)[:, None] + np.arange(2)


def pair_innovations(pose: np.ndarray, landmarks: np.ndarray, z: np.ndarray, offset: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The inputs of :func:`jcbb` from the project's measurement model.

    pose (3,): robot pose (x, y, theta); landmarks (n, 2): candidate landmark means m_j;
    z (m, 2): the step's observations (range, bearing); offset: the sensor offset.
    The state is x = (pose, m_0, ..., m_{n-1}), d = 3 + 2 n, so P is the joint covariance of
    those coordinates in that order (EKF-SLAM: the sub-matrix of its P; a smoother: the joint
    marginal of the pose and the candidate landmarks, the pose block in the same world-frame
    (x, y, theta) coordinates; GTSAM's Pose2 marginals are in the body frame, so their
    translation rows and columns are first rotated by the heading).
    Returns nu (m, n, 2), nu_ij = z_i - h(pose, m_j) with the bearing wrapped, and
    H (n, 2, d): H_j = dh(pose, m_j)/dx, nonzero in the pose columns and in landmark j's.
    """
    pose = np.asarray(pose, dtype=float)
    landmarks = np.asarray(landmarks, dtype=float).reshape(-1, 2)
    z = np.asarray(z, dtype=float).reshape(-1, 2)
    n = len(landmarks)
    z_hat, Hx, Hm = measurement_with_jacobians(pose, landmarks, offset)  # (n, 2), ...
    nu = measurement_residual(z[:, None, :], z_hat[None, :, :])          # (m, n, 2)
    H = np.zeros((n, 2, POSE_DIM + 2 * n))
    H[:, :, :POSE_DIM] = Hx
    for j in range(n):
        H[j, :, POSE_DIM + 2 * j:POSE_DIM + 2 * j + 2] = Hm[j]
    return nu, H
