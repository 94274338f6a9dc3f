"""FastSLAM 1.0's correction, resampling gather and slot-grid scan, compiled with numba.

The vectorised numpy path of :class:`fastslam.estimator.FastSLAM` spends most of a step in the
per-call overhead of numpy (a few dozen elementwise calls per observation on (P, U) planes of a
few landmarks each, and per-row work for the particles whose observations contest a landmark).
These kernels walk the particles one by one and each particle's landmark slots one by one, with
the arithmetic of the numpy path in its order (``estimators.models.measurement``'s
``measurement_entries`` and ``landmark_covariance_entries``, ``fastslam.landmark_ekf``'s
``ekf_update_stacked`` and ``new_landmark_entries``, ``estimators.models.angles.wrap_angle``),
so that with one seed both paths give the same numbers up to the round-off of the
transcendental functions (tests/test_fastslam_kernel.py holds them to 1e-12). The numpy path
stays the reference.

Per step, :func:`score_planes` scores every (particle, slot) once (with numpy's vectorised
arctan2 and log around it: :func:`landmark_directions`, :func:`finish_log_norm`) and applies
the landmark policy's "expected" event; :func:`correct_particles` associates each particle's
observations (the rule of ``estimators.association.choose_landmark``, and for a step whose
observations contest a landmark :func:`exclusive_assignment`, the criterion of
``assign_exclusive``), updates the landmark EKFs, applies the "observed" event and the weight
factors; :func:`start_landmarks` starts the new landmarks; :func:`take_particles` is
resampling's gather, :func:`gather_columns`, :func:`scatter_columns` and :func:`highest_used`
its deferred gather of the slots a step touches
(``fastslam/particles.py``); :func:`slot_cells` is the slot grid's refresh scan
(``fastslam/slot_grid.py``). The landmark policy's numbers come from
``LandmarkPolicy.expected_delta`` and ``observed_delta``.

Once the map is large, the caller passes :func:`score_planes` and :func:`correct_particles`
compact copies of the slots near the sensor in place of the whole arrays
(``fastslam/slot_grid.py``): there "slot" is a slot of those copies, M and U their number.

What stays in numpy, shared with the numpy path: the prediction (the motion model's draws and
``move``), the step's end (pruning by the landmark policy, normalisation, the best particle, the
resampling indices), the estimate, oracle steps (``correct_known``).

Layouts (P particles, M landmark slots, U = the used slots, n observations):

    sensor   (3, P)      sensor x, y and robot heading of each particle
    lm       (6, P, M)   landmark entries: mean x, mean y, Sigma00, Sigma01, Sigma10, Sigma11
    active   (P, M)      slot holds a landmark;  ids (P, M) its landmark id
    tracks   (P, M, 3)   the landmark policy's state of each slot
    planes   (NS, P, U)  the score planes below, at the step's start (refreshed where an update
                         changed a landmark that a later observation of the step may choose)
    z        (n, 2)      the step's observations (range, bearing)

Numba compiles each kernel on its first call and keeps the machine code on disk
(``cache=True``), so that later processes load it instead of compiling again.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# The score planes of the step, (NS, P, U): per (particle, slot) the expected range and bearing,
# the entries 00, 2 x 01 and 11 of Ql^-1 (Ql = H Sigma H^T + Q) and the log norm
# -log(2 pi) - log(det Ql) / 2. One contiguous (P, U) plane each, as in the numpy path's step
# cache: the loops over a particle's slots then run over contiguous memory without branches,
# which the compiler vectorises.
S_ZR, S_ZB, S_I00, S_I01X2, S_I11, S_LN = range(6)
NS = 6

TWO_PI = 2.0 * np.pi
# the numpy path's constant, computed as it computes it
NEG_LOG_2PI = float(-np.log(2.0 * np.pi))


@njit(cache=True, error_model="numpy", inline="always")
def _wrap(a: float) -> float:
    # wrap_angle's floor form, in its order: a - 2 pi floor((a + pi) / (2 pi)), with its turn
    # back where rounding leaves [-pi, pi)
    r = a - math.floor((a + np.pi) / TWO_PI) * TWO_PI
    if r < -np.pi:
        r += TWO_PI
    if r >= np.pi:
        r -= TWO_PI
    return r


@njit(cache=True, error_model="numpy", inline="always")
def _innovation(dx: float, dy: float, s00: float, s01: float, s11: float, q: np.ndarray
                ) -> tuple[float, float, float, float, float, float, float, float, float]:
    """For a landmark at (dx, dy) from the sensor with covariance entries s00, s01 (= s10), s11
    and Q's entries q (4,) (00, 01, 10, 11): the expected range r, H = dh/dlandmark (00, 01,
    10, 11), Ql = H Sigma H^T + Q (00, 01 = 10, 11) and det Ql, with the arithmetic of
    ``measurement_entries`` and ``landmark_covariance_entries`` in their order."""
    qq = dx * dx + dy * dy
    sq = math.sqrt(qq)
    h00 = dx / sq
    h01 = dy / sq
    h10 = -dy / qq
    h11 = dx / qq
    cc = h00 * h00
    ss = h01 * h01
    cs = h00 * h01
    t = cs * s01
    t = t + t
    q00 = cc * s00
    q00 += ss * s11
    q00 += t
    q00 += q[0]
    q11 = ss * s00
    q11 += cc * s11
    q11 -= t
    q11 /= sq * sq
    q11 += q[3]
    q01 = s11 - s00
    q01 *= cs
    q01 += (cc - ss) * s01
    q01 /= sq
    q01 += 0.5 * (q[1] + q[2])
    det = q00 * q11 - q01 * q01
    return sq, h00, h01, h10, h11, q00, q01, q11, det


def landmark_directions(sensor: np.ndarray, lm: np.ndarray, U: int) -> np.ndarray:
    """atan2 of every (particle, slot < U) landmark's offset from its particle's sensor, (P, U):
    numpy's arctan2 over the whole plane, as the numpy path computes it; libm's atan2, which
    the kernels would call one pair at a time, costs several times more."""
    # empty slots hold whatever their memory held (never read): no warnings for their numbers
    with np.errstate(over="ignore", invalid="ignore"):
        dx = lm[0, :, :U] - sensor[0][:, None]
        dy = lm[1, :, :U] - sensor[1][:, None]
        return np.arctan2(dy, dx, out=dy)


@njit(cache=True, error_model="numpy")
def score_planes(sensor: np.ndarray, lm: np.ndarray, active: np.ndarray, bearing: np.ndarray,
                 q: np.ndarray, fov_min: float, fov_max: float, max_range: float,
                 count_visible: bool, expected_delta: np.ndarray, tracks: np.ndarray,
                 planes: np.ndarray) -> None:
    """The step's score planes (NS, P, U) of every slot below U = planes.shape[2], active or
    not (an empty slot's numbers are meaningless and never read: every reader checks
    ``active``). bearing (P, U): :func:`landmark_directions`. The plane S_LN receives det Ql:
    the caller turns it into the log norm with numpy (:func:`finish_log_norm`), whose log is
    vectorised.

    With ``count_visible``, every active landmark whose expected measurement the sensor sees
    (``RangeBearingSensor.sees``: the wrapped bearing inside [fov_min, fov_max], the range at
    most max_range) gets the landmark policy's ``expected_delta`` (3,) added to its state in
    tracks (P, M, 3)."""
    P, U = planes.shape[1], planes.shape[2]
    for p in range(P):
        sx, sy, th = sensor[0, p], sensor[1, p], sensor[2, p]
        for s in range(U):
            r, _, _, _, _, q00, q01, q11, det = _innovation(
                lm[0, p, s] - sx, lm[1, p, s] - sy, lm[2, p, s], lm[3, p, s], lm[5, p, s], q)
            planes[S_ZR, p, s] = r
            planes[S_ZB, p, s] = _wrap(bearing[p, s] - th)
            planes[S_I00, p, s] = q11 / det
            planes[S_I01X2, p, s] = (-q01 / det) * 2.0
            planes[S_I11, p, s] = q00 / det
            planes[S_LN, p, s] = det
        if count_visible:
            for s in range(U):
                if not active[p, s]:
                    continue
                b = _wrap(planes[S_ZB, p, s])
                if b >= fov_min and b <= fov_max and planes[S_ZR, p, s] <= max_range:
                    for e in range(tracks.shape[2]):
                        tracks[p, s, e] += expected_delta[e]


def finish_log_norm(planes: np.ndarray) -> None:
    """det Ql in the plane S_LN becomes -log(2 pi) - log(det Ql) / 2, in the numpy path's
    order (empty slots may hold anything, hence no warnings)."""
    ln = planes[S_LN]
    with np.errstate(divide="ignore", invalid="ignore"):
        np.log(ln, out=ln)
    ln *= 0.5
    np.subtract(NEG_LOG_2PI, ln, out=ln)


@njit(cache=True, error_model="numpy", inline="always")
def _score(planes: np.ndarray, p: int, s: int, z0: float, z1: float
           ) -> tuple[float, float, float, float]:
    """Residual (range, wrapped bearing), squared Mahalanobis distance and log likelihood of
    the observation (z0, z1) against slot s of particle p, in the numpy path's order."""
    dr = z0 - planes[S_ZR, p, s]
    db = _wrap(z1 - planes[S_ZB, p, s])
    d2 = planes[S_I00, p, s] * dr
    d2 += planes[S_I01X2, p, s] * db
    d2 *= dr
    t = planes[S_I11, p, s] * db
    t *= db
    d2 += t
    return dr, db, d2, planes[S_LN, p, s] - d2 * 0.5


@njit(cache=True, error_model="numpy", inline="always")
def _scores(planes: np.ndarray, p: int, z0: float, z1: float, ll: np.ndarray, d2: np.ndarray
            ) -> None:
    """:func:`_score`'s distance and log likelihood against every slot of particle p, into
    ll and d2 (U,): one loop without branches."""
    for s in range(ll.shape[0]):
        _, _, d, l = _score(planes, p, s, z0, z1)
        d2[s] = d
        ll[s] = l


@njit(cache=True, error_model="numpy", inline="always")
def _choose(active_p: np.ndarray, ll: np.ndarray, d2: np.ndarray, likelihood: bool,
            accept_log: float, gate: float) -> int:
    """``choose_landmark`` for one observation of one particle from its scores ll, d2 (U,):
    the active slot of largest log likelihood (of smallest squared distance), the first on a
    tie, or -1 where that fails the acceptance rule (or there is no active slot). NaN never
    wins."""
    best = -1
    best_v = -np.inf if likelihood else np.inf
    for s in range(ll.shape[0]):
        if not active_p[s]:
            continue
        if likelihood:
            if ll[s] > best_v:
                best, best_v = s, ll[s]
        elif d2[s] < best_v:
            best, best_v = s, d2[s]
    if best < 0:
        return -1
    if likelihood:
        return best if best_v >= accept_log else -1
    return best if best_v <= gate else -1


@njit(cache=True, error_model="numpy", inline="always")
def _clash(choice_p: np.ndarray, seen: np.ndarray) -> bool:
    """Whether two observations chose one landmark (choice_p (n,), -1 for none); seen (U,)
    all False on entry and on return (scratch)."""
    n = choice_p.shape[0]
    found = False
    for i in range(n):
        s = choice_p[i]
        if s < 0:
            continue
        if seen[s]:
            found = True
            break
        seen[s] = True
    for i in range(n):
        if choice_p[i] >= 0:
            seen[choice_p[i]] = False
    return found


@njit(cache=True, error_model="numpy")
def lsap(cost: np.ndarray) -> np.ndarray:
    """Minimum-cost assignment of each row of cost (r, c), r <= c, to a distinct column:
    the column of each row (r,). The shortest augmenting path method of
    ``scipy.optimize.linear_sum_assignment`` (Crouse 2016, "On implementing 2D rectangular
    assignment algorithms"; its tie rule: among equally short columns, a free one ends the
    search), as ``estimators.association._assign_rows`` vectorises it."""
    nr, nc = cost.shape
    u = np.zeros(nr)
    v = np.zeros(nc)
    shortest = np.empty(nc)
    path = np.full(nc, -1)
    col4row = np.full(nr, -1)
    row4col = np.full(nc, -1)
    SR = np.empty(nr, dtype=np.bool_)
    SC = np.empty(nc, dtype=np.bool_)
    remaining = np.empty(nc, dtype=np.int64)
    for cur in range(nr):
        min_val = 0.0
        for it in range(nc):
            remaining[it] = nc - it - 1
        SR[:] = False
        SC[:] = False
        shortest[:] = np.inf
        num_remaining = nc
        sink = -1
        i = cur
        while sink == -1:
            index = -1
            lowest = np.inf
            SR[i] = True
            for it in range(num_remaining):
                j = remaining[it]
                r = min_val + cost[i, j] - u[i] - v[j]
                if r < shortest[j]:
                    path[j] = i
                    shortest[j] = r
                if shortest[j] < lowest or (shortest[j] == lowest and row4col[j] == -1):
                    lowest = shortest[j]
                    index = it
            min_val = lowest
            j = remaining[index]
            if row4col[j] == -1:
                sink = j
            else:
                i = row4col[j]
            SC[j] = True
            num_remaining -= 1
            remaining[index] = remaining[num_remaining]
        u[cur] += min_val
        for i in range(nr):
            if SR[i] and i != cur:
                u[i] += min_val - shortest[col4row[i]]
        for j in range(nc):
            if SC[j]:
                v[j] -= min_val - shortest[j]
        j = sink
        while True:
            i = path[j]
            row4col[j] = i
            col4row[i], j = j, col4row[i]
            if i == cur:
                break
    return col4row


@njit(cache=True, error_model="numpy")
def _root(parent: np.ndarray, i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True, error_model="numpy")
def lsap_rect(cost: np.ndarray) -> np.ndarray:
    """:func:`lsap` for any shape (r, c): the column of each row (r,), -1 for the rows left
    over when r > c, which are solved as scipy solves them (on the transpose)."""
    nr, nc = cost.shape
    if nr <= nc:
        return lsap(cost)
    row4col = lsap(cost.T.copy())
    col4row = np.full(nr, -1)
    for j in range(nc):
        col4row[row4col[j]] = j
    return col4row


@njit(cache=True, error_model="numpy")
def exclusive_assignment(ll: np.ndarray, d2: np.ndarray, active_p: np.ndarray,
                         choice_p: np.ndarray, likelihood: bool, accept_log: float, gate: float,
                         landmark: np.ndarray, displaced: np.ndarray) -> None:
    """``estimators.association.assign_exclusive`` for one particle's step: its n observations
    against its U slots, scores ll and d2 (n, U), the slots ``active_p`` (U,) the candidates,
    choice_p (n,) the per-observation choice. Writes landmark (n,) (the slot of each
    observation, -1 for none) and displaced (n,) (-1 although an acceptable slot exists).

    The criterion is the shared rule's: the most accepted pairings with no slot taken twice,
    then the largest total log likelihood (smallest total squared distance). As there
    (``_assign_contested``), it decomposes over the connected parts of the graph of acceptable
    pairings, and only the contested observations (an acceptable slot that another observation
    also accepts) can differ from their choice; a part whose choices do not collide keeps
    them, every other part is solved by :func:`lsap_rect` on the rectangular cost of its
    observations and their acceptable slots (an accepted pairing c - lo in [0, hi - lo], any
    other W = m (hi - lo) (1 + 1e-9) + 1: a pairing at cost W is none). The work is linear in
    n U outside the parts, so clutter that makes many small parts stays cheap. The optimum is
    the shared rule's; where two assignments tie exactly (equal pairings and total score), the
    one chosen may differ from that of the shared rule's vectorised solver (its path for fewer
    than ROW_BY_ROW_MIN_OBSERVATIONS observations), which scores of real data do not meet."""
    n, U = ll.shape
    ok = np.empty((n, U), dtype=np.bool_)
    takers = np.zeros(U, dtype=np.int64)
    for i in range(n):
        for s in range(U):
            a = active_p[s] and ((ll[i, s] >= accept_log) if likelihood else (d2[i, s] <= gate))
            ok[i, s] = a
            if a:
                takers[s] += 1
    parent = np.arange(n)
    for s in range(U):
        if takers[s] < 2:
            continue
        first = -1
        for i in range(n):
            if ok[i, s]:
                if first < 0:
                    first = i
                else:
                    a, b = _root(parent, first), _root(parent, i)
                    if a != b:
                        parent[b] = a
    # the parts as runs of one counting sort by root; a part of two or more observations is
    # one of contested observations (they are joined only through slots of several takers)
    start = np.zeros(n + 1, dtype=np.int64)
    part = np.empty(n, dtype=np.int64)
    for i in range(n):
        landmark[i] = choice_p[i]
        displaced[i] = False
        part[i] = _root(parent, i)
        start[part[i] + 1] += 1
    for r in range(n):
        start[r + 1] += start[r]
    fill = start[:n].copy()
    members = np.empty(n, dtype=np.int64)
    for i in range(n):
        members[fill[part[i]]] = i
        fill[part[i]] += 1
    cands = np.empty(U, dtype=np.int64)
    mark = np.zeros(U, dtype=np.bool_)
    for r in range(n):
        m = start[r + 1] - start[r]
        if m < 2:
            continue
        obs = members[start[r]:start[r + 1]]
        if not _clash(choice_p[obs], mark):
            continue
        k = 0
        for a in range(m):
            for s in range(U):
                if ok[obs[a], s] and not mark[s]:
                    mark[s] = True
                    cands[k] = s
                    k += 1
        cands[:k].sort()
        for b in range(k):
            mark[cands[b]] = False
        lo, hi = np.inf, -np.inf
        for a in range(m):
            for b in range(k):
                if ok[obs[a], cands[b]]:
                    c = -ll[obs[a], cands[b]] if likelihood else d2[obs[a], cands[b]]
                    lo = min(lo, c)
                    hi = max(hi, c)
        W = m * (hi - lo) * (1.0 + 1e-9) + 1.0
        cost = np.full((m, k), W)
        for a in range(m):
            for b in range(k):
                if ok[obs[a], cands[b]]:
                    c = -ll[obs[a], cands[b]] if likelihood else d2[obs[a], cands[b]]
                    cost[a, b] = c - lo
        col = lsap_rect(cost)
        for a in range(m):
            i = obs[a]
            paired = col[a] >= 0 and ok[i, cands[col[a]]]
            landmark[i] = cands[col[a]] if paired else -1
            if not paired:
                displaced[i] = True   # contested: it has an acceptable slot


@njit(cache=True, error_model="numpy", inline="always")
def _apply_particle(p: int, planes: np.ndarray, sensor: np.ndarray, lm: np.ndarray,
                    active: np.ndarray, ids: np.ndarray, tracks: np.ndarray,
                    log_weights: np.ndarray, z: np.ndarray, first_id: int, plan_p: np.ndarray,
                    dropped_p: np.ndarray, use_plan: bool, likelihood: bool, accept_log: float,
                    gate: float, update_gate: float, log_min: float, q: np.ndarray,
                    observed_delta: np.ndarray, chosen: np.ndarray, new: np.ndarray,
                    nis: np.ndarray, updated: np.ndarray, record: bool, prior_out: np.ndarray,
                    post_out: np.ndarray, ll_s: np.ndarray, d2_s: np.ndarray) -> None:
    """The step's observations, in order, for particle p (see :func:`correct_particles`):
    with ``use_plan`` the slot plan_p (n,) of each observation (-1: none) and dropped_p (n,),
    else the sequential rule; ll_s, d2_s (U,) scratch."""
    M = lm.shape[2]
    n = z.shape[0]
    U = planes.shape[2]
    sx, sy, th = sensor[0, p], sensor[1, p], sensor[2, p]
    lw = log_weights[p]
    for i in range(n):
        z0, z1 = z[i, 0], z[i, 1]
        if use_plan:
            s = plan_p[i]
            drop = dropped_p[i]
        else:
            s = -1
            if U:
                _scores(planes, p, z0, z1, ll_s, d2_s)
                s = _choose(active[p], ll_s, d2_s, likelihood, accept_log, gate)
            drop = False
        updated[i, p] = -1
        dr = db = d2 = ll = 0.0
        if s >= 0:
            dr, db, d2, ll = _score(planes, p, s, z0, z1)
            if d2 > update_gate:  # refused: unexplained, neither update nor new landmark
                s = -1
                drop = True
        if s < 0:
            lw += log_min
            chosen[i, p] = -1 if drop else first_id + i
            new[i, p] = not drop
            continue
        lw += ll
        chosen[i, p] = ids[p, s]
        new[i, p] = False
        nis[i, p] = d2
        updated[i, p] = p * M + s
        for e in range(tracks.shape[2]):
            tracks[p, s, e] += observed_delta[e]
        m0, m1 = lm[0, p, s], lm[1, p, s]
        s00, s01, s10, s11 = lm[2, p, s], lm[3, p, s], lm[4, p, s], lm[5, p, s]
        _, h00, h01, h10, h11, q00, q01, q11, det = _innovation(m0 - sx, m1 - sy, s00, s01, s11,
                                                                q)
        # ekf_update_stacked: K = Sigma H^T Ql^-1; mu + K dz; Sigma - K (Sigma H^T)^T,
        # symmetrised
        a00, a01, a10, a11 = q11 / det, -q01 / det, -q01 / det, q00 / det
        t00 = s00 * h00 + s01 * h01
        t01 = s00 * h10 + s01 * h11
        t10 = s10 * h00 + s11 * h01
        t11 = s10 * h10 + s11 * h11
        k00 = t00 * a00 + t01 * a10
        k01 = t00 * a01 + t01 * a11
        k10 = t10 * a00 + t11 * a10
        k11 = t10 * a01 + t11 * a11
        n0 = m0 + (k00 * dr + k01 * db)
        n1 = m1 + (k10 * dr + k11 * db)
        c00 = s00 - (k00 * t00 + k01 * t01)
        off = (s01 - (k00 * t10 + k01 * t11)) + (s10 - (k10 * t00 + k11 * t01))
        c01 = off * 0.5
        c11 = s11 - (k10 * t10 + k11 * t11)
        if record:
            for e in range(6):
                prior_out[i, e, p] = lm[e, p, s]
        lm[0, p, s] = n0
        lm[1, p, s] = n1
        lm[2, p, s] = c00
        lm[3, p, s] = c01
        lm[4, p, s] = c01
        lm[5, p, s] = c11
        if record:
            for e in range(6):
                post_out[i, e, p] = lm[e, p, s]
        if not use_plan and i + 1 < n:
            # a later observation of the step may pick this landmark again (a plan never
            # does: mutual exclusion)
            r, _, _, _, _, q00, q01, q11, det = _innovation(n0 - sx, n1 - sy, c00, c01, c11, q)
            planes[S_ZR, p, s] = r
            planes[S_ZB, p, s] = _wrap(math.atan2(n1 - sy, n0 - sx) - th)
            planes[S_I00, p, s] = q11 / det
            planes[S_I01X2, p, s] = (-q01 / det) * 2.0
            planes[S_I11, p, s] = q00 / det
            planes[S_LN, p, s] = NEG_LOG_2PI - math.log(det) * 0.5
    log_weights[p] = lw


@njit(cache=True, error_model="numpy")
def correct_particles(planes: np.ndarray, sensor: np.ndarray, lm: np.ndarray,
                      active: np.ndarray, ids: np.ndarray, tracks: np.ndarray,
                      log_weights: np.ndarray, z: np.ndarray, first_id: int, exclusive: bool,
                      likelihood: bool, accept_log: float, gate: float, update_gate: float,
                      log_min: float, q: np.ndarray, observed_delta: np.ndarray,
                      chosen: np.ndarray, new: np.ndarray, nis: np.ndarray,
                      updated: np.ndarray, record: bool, prior_out: np.ndarray,
                      post_out: np.ndarray) -> int:
    """The step's observations for every particle, against the score planes of the step's
    start.

    Association (accept_log = log(min_likelihood) as ``choose_landmark`` computes it, gate its
    Mahalanobis gate): with ``exclusive``, every observation is scored first and chosen by the
    per-observation rule; where two observations chose one landmark, the step's assignment is
    :func:`exclusive_assignment` (that of ``assign_exclusive``), and a displaced observation
    is dropped. Without ``exclusive``, each observation is chosen in turn against the landmarks
    as the earlier ones left them (the lecture's order).

    Then, per observation in order: the outlier gate ``update_gate`` on the update's NIS (a
    refused update counts as dropped), the landmark EKF update (into lm), the landmark policy's
    ``observed_delta`` (3,) on its state in tracks, and the log weight factor (the chosen
    landmark's log likelihood, else log_min, the filter's log min_likelihood).

    Writes chosen (n, P) (the landmark id; ``first_id + i`` for a new landmark from observation
    i; -1 for a dropped observation), new (n, P), nis (n, P) (left NaN where nothing was
    updated) and updated (n, P) (the flat slot index p M + s of the update, -1 for none). With
    ``record``, prior_out and post_out (n, 6, P) receive the landmark entries before and after
    each update. New landmarks are not started here (:func:`start_landmarks`). Returns the
    number of particles whose observations contested a landmark."""
    P, U = planes.shape[1], planes.shape[2]
    n = z.shape[0]
    ll = np.empty((n, U))
    d2 = np.empty((n, U))
    ll_s, d2_s = np.empty(U), np.empty(U)  # the sequential rule's scratch
    choice = np.empty(n, dtype=np.int64)
    seen = np.zeros(U, dtype=np.bool_)
    plan = np.empty(n, dtype=np.int64)
    dropped = np.zeros(n, dtype=np.bool_)
    count = 0
    for p in range(P):
        if exclusive:
            for i in range(n):
                _scores(planes, p, z[i, 0], z[i, 1], ll[i], d2[i])
                choice[i] = _choose(active[p], ll[i], d2[i], likelihood, accept_log, gate)
            if _clash(choice, seen):
                count += 1
                exclusive_assignment(ll, d2, active[p], choice, likelihood, accept_log, gate,
                                     plan, dropped)
            else:
                plan[:] = choice
                dropped[:] = False
        _apply_particle(p, planes, sensor, lm, active, ids, tracks, log_weights, z, first_id,
                        plan, dropped, exclusive, likelihood, accept_log, gate, update_gate,
                        log_min, q, observed_delta, chosen, new, nis, updated, record,
                        prior_out, post_out, ll_s, d2_s)
    return count


@njit(cache=True, error_model="numpy")
def start_landmarks(sensor: np.ndarray, lm: np.ndarray, active: np.ndarray, ids: np.ndarray,
                    z: np.ndarray, new: np.ndarray, first_id: int, q: np.ndarray,
                    started: np.ndarray) -> int:
    """Start the step's new landmarks: observation i starts one in particle p where new[i, p]
    (n, P), in the particle's first free slots in observation order (as ``nth_free_slots``),
    with mean h^-1(x, z) and covariance J Q J^T (``new_landmark_entries``) and id first_id + i.
    ``started`` (n P,) receives the flat slot indices p M + s of the new landmarks.

    Returns the number of new landmarks (>= 0), or, when some particle has fewer free slots
    than new landmarks, minus the largest shortfall, having changed nothing (the caller grows
    the slots and calls again)."""
    n, P = new.shape
    M = active.shape[1]
    short = 0
    for p in range(P):
        k = 0
        for i in range(n):
            if new[i, p]:
                k += 1
        if k:
            free = 0
            for s in range(M):
                if not active[p, s]:
                    free += 1
            short = max(short, k - free)
    if short > 0:
        return -short
    count = 0
    for p in range(P):
        sx, sy, th = sensor[0, p], sensor[1, p], sensor[2, p]
        s = 0
        for i in range(n):
            if not new[i, p]:
                continue
            while active[p, s]:
                s += 1
            zr, zb = z[i, 0], z[i, 1]
            ang = th + zb
            c, sn = math.cos(ang), math.sin(ang)
            # J = dh^-1/dz = [[c, -r sn], [sn, r c]]; J Q J^T as new_landmark_entries computes it
            j00, j01, j10, j11 = c, -zr * sn, sn, zr * c
            t00 = j00 * q[0] + j01 * q[2]
            t01 = j00 * q[1] + j01 * q[3]
            t10 = j10 * q[0] + j11 * q[2]
            t11 = j10 * q[1] + j11 * q[3]
            c00 = t00 * j00 + t01 * j01
            c01 = t00 * j10 + t01 * j11
            c10 = t10 * j00 + t11 * j01
            c11 = t10 * j10 + t11 * j11
            lm[0, p, s] = sx + zr * c
            lm[1, p, s] = sy + zr * sn
            lm[2, p, s] = 0.5 * (c00 + c00)
            lm[3, p, s] = 0.5 * (c01 + c10)
            lm[4, p, s] = 0.5 * (c10 + c01)
            lm[5, p, s] = 0.5 * (c11 + c11)
            active[p, s] = True
            ids[p, s] = first_id + i
            started[count] = p * M + s
            count += 1
    return count


# The distinct grid cells per slot that slot_cells reports; more: the caller finds them itself.
SLOT_CELLS_MAX = 16


@njit(cache=True, error_model="numpy")
def slot_cells(lm: np.ndarray, active: np.ndarray, cell: float, slots: np.ndarray,
               stored: np.ndarray, listed: np.ndarray, changed: np.ndarray, cells: np.ndarray,
               ncells: np.ndarray) -> int:
    """The slot grid's refresh scan (``fastslam/slot_grid.py``) over the compact slots
    ``slots`` (K,) (lm (6, P, K), active (P, K): every particle's version of each): the grid
    cells (side ``cell``) that slot k's landmarks lie in, into cells[k, :ncells[k]] (K,
    SLOT_CELLS_MAX, 2; ncells[k] = SLOT_CELLS_MAX + 1 where there are more). A slot stays as
    it is where those are exactly the cells it is listed in (stored (M, SLOT_CELLS_MAX, 2) and
    listed (M,) per slot: its cells and their number, which may exceed SLOT_CELLS_MAX, and then
    it never stays); the positions k of the others go to changed (K,) in order. Returns their
    number."""
    P, K = active.shape
    count = 0
    for k in range(K):
        s = slots[k]
        n = 0
        for p in range(P):
            if not active[p, k]:
                continue
            cx = np.int64(math.floor(lm[0, p, k] / cell))
            cy = np.int64(math.floor(lm[1, p, k] / cell))
            known = False
            for j in range(n):
                if cells[k, j, 0] == cx and cells[k, j, 1] == cy:
                    known = True
                    break
            if not known:
                if n < SLOT_CELLS_MAX:
                    cells[k, n, 0] = cx
                    cells[k, n, 1] = cy
                    n += 1
                else:
                    n = SLOT_CELLS_MAX + 1
                    break
        ncells[k] = n
        same = n <= SLOT_CELLS_MAX and listed[s] == n
        for j in range(n if same else 0):   # n distinct cells, each among the n listed ones
            hit = False
            for i in range(n):
                if stored[s, i, 0] == cells[k, j, 0] and stored[s, i, 1] == cells[k, j, 1]:
                    hit = True
                    break
            if not hit:
                same = False
                break
        if not same:
            changed[count] = k
            count += 1
    return count


@njit(cache=True, error_model="numpy")
def take_particles(index: np.ndarray, used: int, stale: int, poses: np.ndarray, lm: np.ndarray,
                   tracks: np.ndarray, active: np.ndarray, ids: np.ndarray,
                   poses_out: np.ndarray, lm_out: np.ndarray, tracks_out: np.ndarray,
                   active_out: np.ndarray, ids_out: np.ndarray) -> None:
    """Resampling's gather: particle j of the outputs becomes particle index[j] (P,) of the
    inputs. Only the slots below ``used`` are copied (no slot above it holds a landmark); in
    the outputs, slots from ``used`` up to ``stale`` (where the outputs may still hold
    landmarks of their own) are marked empty, and their other entries are left as they are
    (an empty slot's entries are written before it is used)."""
    for j in range(index.shape[0]):
        p = index[j]
        for e in range(3):
            poses_out[j, e] = poses[p, e]
        for e in range(6):
            for s in range(used):
                lm_out[e, j, s] = lm[e, p, s]
        for s in range(used):
            active_out[j, s] = active[p, s]
            ids_out[j, s] = ids[p, s]
            for e in range(tracks.shape[2]):
                tracks_out[j, s, e] = tracks[p, s, e]
        for s in range(used, stale):
            active_out[j, s] = False
            ids_out[j, s] = -1


@njit(cache=True, error_model="numpy", inline="always")
def _compose(history: np.ndarray, k: int, v: int, R: np.ndarray, nxt: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    # R from version k back to version v <= k: R <- h_(k-1)[R], ..., h_v[R]
    while k > v:
        k -= 1
        h = history[k]
        for j in range(R.shape[0]):
            nxt[j] = h[R[j]]
        R, nxt = nxt, R
    return R, nxt


@njit(cache=True, error_model="numpy")
def gather_columns(history: np.ndarray, version: int, slots: np.ndarray, order: np.ndarray,
                   stamp: np.ndarray, lm: np.ndarray, active: np.ndarray, ids: np.ndarray,
                   tracks: np.ndarray, lm_out: np.ndarray, active_out: np.ndarray,
                   ids_out: np.ndarray, tracks_out: np.ndarray) -> None:
    """Deferred resampling's gather (``fastslam/particles.py``): column i of the outputs
    (6, P, K), (P, K), (P, K), (P, K, 3) gets slot column slots[i] (K,) of the set as the
    current particles hold it; ``order`` (K,) lists the i by their column's version ``stamp``,
    newest first. Row j of a column at version v is its stored row R[j], R =
    h_v[h_(v+1)[... h_(version-1)]] with h_k = history[k] (the ancestor indices of the
    resampling from version k to k + 1): the ancestor at version v of particle j."""
    P = active.shape[0]
    R = np.arange(P)
    nxt = np.empty(P, dtype=np.int64)
    k = version
    for i in order:
        c = slots[i]
        R, nxt = _compose(history, k, stamp[c], R, nxt)
        k = min(k, stamp[c])
        for e in range(6):
            for j in range(P):
                lm_out[e, j, i] = lm[e, R[j], c]
        for j in range(P):
            active_out[j, i] = active[R[j], c]
            ids_out[j, i] = ids[R[j], c]
            for e in range(tracks.shape[2]):
                tracks_out[j, i, e] = tracks[R[j], c, e]


@njit(cache=True, error_model="numpy")
def scatter_columns(slots: np.ndarray, lm_in: np.ndarray, active_in: np.ndarray,
                    ids_in: np.ndarray, tracks_in: np.ndarray, lm: np.ndarray,
                    active: np.ndarray, ids: np.ndarray, tracks: np.ndarray) -> None:
    """The inverse of :func:`gather_columns` for the current particles: column i of the
    inputs (6, P, K), (P, K), (P, K), (P, K, 3) is stored at slot column slots[i] (K,)."""
    for e in range(6):
        for j in range(active.shape[0]):
            for i in range(slots.shape[0]):
                lm[e, j, slots[i]] = lm_in[e, j, i]
    for j in range(active.shape[0]):
        for i in range(slots.shape[0]):
            c = slots[i]
            active[j, c] = active_in[j, i]
            ids[j, c] = ids_in[j, i]
            for e in range(tracks.shape[2]):
                tracks[j, c, e] = tracks_in[j, i, e]


@njit(cache=True, error_model="numpy")
def highest_used(history: np.ndarray, version: int, stamp: np.ndarray, active: np.ndarray,
                 used: int) -> int:
    """One past the highest slot column below ``used`` where some particle of the current set
    holds a landmark (0: none), with the columns' rows as in :func:`gather_columns`. Scans from
    the top and stops at the first such column."""
    P = active.shape[0]
    R = np.arange(P)
    nxt = np.empty(P, dtype=np.int64)
    k = version
    for c in range(used - 1, -1, -1):
        v = stamp[c]
        if v > k:  # a newer column than the last: compose again from the current set
            R = np.arange(P)
            k = version
        R, nxt = _compose(history, k, v, R, nxt)
        k = v
        for j in range(P):
            if active[R[j], c]:
                return c + 1
    return 0


@njit(cache=True, error_model="numpy")
def ancestor_rows(history: np.ndarray, version: int, p: int) -> np.ndarray:
    """The ancestors of particle p of the current set at every version (version + 1,): entry v
    is its row in a column at version v (see :func:`gather_columns`)."""
    rows = np.empty(version + 1, dtype=np.int64)
    j = p
    rows[version] = j
    for k in range(version - 1, -1, -1):
        j = history[k, j]
        rows[k] = j
    return rows


_warm = False


def warm_up() -> None:
    """Compile every kernel (or load it from numba's on-disk cache) with the argument types the
    estimator passes, once per process: FastSLAM calls it when it is built, so that no step of
    a run, whose time the runner measures, pays for the compilation."""
    global _warm
    if _warm:
        return
    P, M, U, n = 2, 4, 2, 2
    sensor = np.zeros((3, P))
    lm = np.zeros((6, P, M))
    lm[0] = 1.0 + np.arange(M)
    lm[2] = lm[5] = 1.0
    active = np.zeros((P, M), dtype=bool)
    active[:, :U] = True
    ids = np.arange(P * M, dtype=np.int64).reshape(P, M)
    tracks = np.zeros((P, M, 3), dtype=np.int64)
    delta = np.zeros(3, dtype=np.int64)
    q = np.array([1.0, 0.0, 0.0, 1.0])
    planes = np.empty(NS * P * U).reshape(NS, P, U)
    score_planes(sensor, lm, active, landmark_directions(sensor, lm, U), q, -math.pi, math.pi,
                 math.inf, True, delta, tracks, planes)
    finish_log_norm(planes)
    z = np.array([[1.0, 0.0], [1.0, 0.0]])  # both on slot 0: the exclusive assignment runs
    chosen, updated = np.empty((n, P), dtype=np.int64), np.empty((n, P), dtype=np.int64)
    new, nis = np.empty((n, P), dtype=bool), np.full((n, P), np.nan)
    none = np.empty((0, 6, 0))
    correct_particles(planes, sensor, lm, active, ids, tracks, np.zeros(P), z, 0, True, True,
                      -10.0, math.inf, math.inf, -10.0, q, delta, chosen, new, nis, updated,
                      False, none, none)
    start_landmarks(sensor, lm, active, ids, z, new, 0, q, np.empty(n * P, dtype=np.int64))
    slot_cells(lm, active, 1.0, np.arange(M, dtype=np.int64),
               np.zeros((M, SLOT_CELLS_MAX, 2), dtype=np.int64), np.zeros(M, dtype=np.int64),
               np.empty(M, dtype=np.int64), np.empty((M, SLOT_CELLS_MAX, 2), dtype=np.int64),
               np.empty(M, dtype=np.int64))
    take_particles(np.zeros(P, dtype=np.int64), U, M, np.zeros((P, 3)), lm, tracks, active, ids,
                   np.zeros((P, 3)), np.empty_like(lm), np.empty_like(tracks),
                   np.empty_like(active), np.empty_like(ids))
    history = np.zeros((1, P), dtype=np.int64)
    cols = np.arange(U, dtype=np.int64)
    gather_columns(history, 1, cols, cols, np.zeros(M, dtype=np.int64), lm, active, ids,
                   tracks, np.empty((6, P, U)), np.empty((P, U), dtype=np.bool_),
                   np.empty((P, U), dtype=np.int64), np.empty((P, U, 3), dtype=np.int64))
    scatter_columns(cols, lm[:, :, :U].copy(), active[:, :U].copy(), ids[:, :U].copy(),
                    tracks[:, :U].copy(), lm, active, ids, tracks)
    ancestor_rows(history, 1, 0)
    highest_used(history, 1, np.zeros(M, dtype=np.int64), active, U)
    _warm = True
