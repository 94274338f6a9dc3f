"""Joint compatibility branch and bound (estimators/jcbb.py) against brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from finite_differences import numeric_jacobian

from estimators.association import NEW_LANDMARK, chi2_gate, choose_landmark
from estimators.jcbb import JCBBResult, _suffix_matchings, jcbb, pair_innovations
from estimators.models import (
    expected_measurement,
    gaussian_log_likelihood,
    mahalanobis_squared,
    measurement_residual,
)

PROB = 0.99


def _joint(pairs, nu, H, P, R) -> tuple[np.ndarray, np.ndarray]:
    """The joint innovation nu_H and its covariance S_H of the pairings [(i, j), ...], built
    from scratch."""
    HH = np.vstack([H[i, j] for i, j in pairs])
    S = HH @ P @ HH.T
    for a, (i, _) in enumerate(pairs):
        S[2 * a:2 * a + 2, 2 * a:2 * a + 2] += R[i]
    return np.concatenate([nu[i, j] for i, j in pairs]), S


def joint_nis(pairs, nu, H, P, R) -> float:
    """nu_H^T S_H^-1 nu_H built from scratch for the pairings [(i, j), ...]."""
    if not pairs:
        return 0.0
    v, S = _joint(pairs, nu, H, P, R)
    return float(v @ np.linalg.solve(S, v))


def joint_log_likelihood_ratio(pairs, nu, H, P, R, null_density) -> float:
    """Lambda_H = ln N(nu_H; 0, S_H) - |H| ln(lambda), built from scratch (0 for no pairing)."""
    if not pairs:
        return 0.0
    v, S = _joint(pairs, nu, H, P, R)
    _, logdet = np.linalg.slogdet(2.0 * np.pi * S)
    return float(-0.5 * v @ np.linalg.solve(S, v) - 0.5 * logdet
                 - len(pairs) * np.log(null_density))


def brute_force(nu, H, P, R, prob=PROB):
    """Every hypothesis whose pairings are individually compatible and whose every prefix (in
    observation order) is jointly compatible, as (pairings, joint NIS, assignment), best first:
    all extensions of every feasible prefix, each NIS solved from scratch."""
    m, n = nu.shape[:2]
    H = np.broadcast_to(H, (m, *H.shape[-3:])) if H.ndim == 3 else H
    R = np.broadcast_to(R, (m, 2, 2))
    gate = chi2_gate(prob, 2)
    options = [[j for j in range(n) if joint_nis([(i, j)], nu, H, P, R) <= gate] for i in range(m)]
    out = []

    def grow(i, pairs):  # every extension of a feasible prefix: a feasible hypothesis
        if i == m:
            a = [NEW_LANDMARK] * m
            for oi, j in pairs:
                a[oi] = j
            out.append((len(pairs), joint_nis(pairs, nu, H, P, R), tuple(a)))
            return
        grow(i + 1, pairs)
        for j in options[i]:
            new = [*pairs, (i, j)]
            if j not in {lj for _, lj in pairs} and (
                    joint_nis(new, nu, H, P, R) <= chi2_gate(prob, 2 * len(new))):
                grow(i + 1, new)

    grow(0, [])
    out.sort(key=lambda t: (-t[0], t[1]))
    return out


def random_problem(rng: np.random.Generator, m: int, n: int, per_pair_H: bool = False,
                   plausible: float = 0.9, landmark_scale: float = 0.1,
                   pose_scale: float = 6.0):
    """A step with a common state error e ~ N(0, P): nu_ij = H_ij e + v_ij for the true pairing
    of observation i (some observations have none: clutter). A wrong pairing is, with
    probability ``plausible``, H_ij e' with a state error e' of its own (individually as
    plausible as a true one, jointly not), else off by a random offset. P is a random SPD matrix
    with correlations over (pose, landmarks), the pose part ``pose_scale`` and the landmark part
    ``landmark_scale`` times a standard normal square root."""
    d = 3 + 2 * n
    G = rng.normal(size=(d, d)) * np.r_[np.full(3, pose_scale), np.full(2 * n, landmark_scale)][:, None]
    P = G @ G.T / d + 0.01 * np.eye(d)
    shape = (m, n) if per_pair_H else (n,)
    H = np.zeros((*shape, 2, d))
    H[..., :3] = rng.normal(size=(*shape, 2, 3))
    for j in range(n):
        H[..., j, :, 3 + 2 * j:5 + 2 * j] = rng.normal(size=(*shape[:-1], 2, 2))
    A = rng.normal(size=(m, 2, 2)) * 0.3
    R = A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(2)
    e = rng.multivariate_normal(np.zeros(d), P)
    Hb = np.broadcast_to(H, (m, n, 2, d))
    nu = Hb @ e + rng.normal(size=(m, n, 2)) * 0.3
    truth = rng.permutation(max(n, m) + 2)[:m]      # observation i is landmark truth[i] if < n
    for i in range(m):
        for j in range(n):
            if j == truth[i]:
                continue
            if rng.random() < plausible:  # individually plausible, but of another state error
                nu[i, j] = Hb[i, j] @ rng.multivariate_normal(np.zeros(d), P)
            else:
                nu[i, j] += rng.normal(size=2) * rng.uniform(0.5, 3.0)
    return nu, H, P, R


def check_against_brute_force(got: JCBBResult, ranked, nu, H, P, R):
    best_n, best_nis, best_a = ranked[0]
    assert got.num_pairings == best_n
    assert not got.cut
    assert got.nis == pytest.approx(best_nis, rel=1e-9, abs=1e-9)
    m = len(got.landmark)
    Hb = np.broadcast_to(H, (m, *H.shape[-3:])) if H.ndim == 3 else H
    pairs = [(i, j) for i, j in enumerate(got.landmark) if j != NEW_LANDMARK]
    assert joint_nis(pairs, nu, Hb, P, np.broadcast_to(R, (m, 2, 2))) == pytest.approx(
        got.nis, rel=1e-9, abs=1e-9)
    unique = len(ranked) == 1 or ranked[1][0] < best_n or ranked[1][1] - best_nis > 1e-7
    if unique:
        assert tuple(got.landmark.tolist()) == best_a


def brute_force_likelihood(nu, H, P, R, null_density, prob=PROB):
    """The hypotheses of :func:`brute_force` as (Lambda_H, assignment), the largest first."""
    m = nu.shape[0]
    Hb = np.broadcast_to(H, (m, *H.shape[-3:])) if H.ndim == 3 else H
    Rb = np.broadcast_to(R, (m, 2, 2))
    out = []
    for _, _, a in brute_force(nu, H, P, R, prob):
        pairs = [(i, j) for i, j in enumerate(a) if j != NEW_LANDMARK]
        out.append((joint_log_likelihood_ratio(pairs, nu, Hb, P, Rb, null_density), a))
    out.sort(key=lambda t: -t[0])
    return out


@pytest.mark.parametrize("per_pair_H", [False, True])
def test_likelihood_objective_matches_brute_force(per_pair_H):
    """The likelihood objective returns the jointly compatible hypothesis of largest
    Lambda_H = ln N(nu_H; 0, S_H) - |H| ln(lambda) among all of them, enumerated."""
    rng = np.random.default_rng(4048 + per_pair_H)
    differs = unpaired = 0
    for _ in range(60):
        m, n = int(rng.integers(1, 6)), int(rng.integers(1, 7))
        # landmarks as uncertain as the pose too, so that the bound's landmark floor matters
        nu, H, P, R = random_problem(rng, m, n, per_pair_H,
                                     landmark_scale=float(rng.choice([0.1, 1.0, 3.0])))
        # null densities from 1e-6 to 1 times the peak density of N(0, R_0)
        lam = 10.0 ** rng.uniform(-6.0, 0.0) / (2.0 * np.pi * np.sqrt(np.linalg.det(R[0])))
        got = jcbb(nu, H, P, R, PROB, null_density=lam)
        ranked = brute_force_likelihood(nu, H, P, R, lam)
        best, best_a = ranked[0]
        assert not got.cut
        assert got.log_likelihood_ratio == pytest.approx(best, rel=1e-9, abs=1e-9)
        m_ = len(got.landmark)
        Hb = np.broadcast_to(H, (m_, *H.shape[-3:])) if H.ndim == 3 else H
        pairs = [(i, j) for i, j in enumerate(got.landmark) if j != NEW_LANDMARK]
        Rb = np.broadcast_to(R, (m_, 2, 2))
        assert joint_log_likelihood_ratio(pairs, nu, Hb, P, Rb, lam) == pytest.approx(
            got.log_likelihood_ratio, rel=1e-9, abs=1e-9)
        assert joint_nis(pairs, nu, Hb, P, Rb) == pytest.approx(got.nis, rel=1e-9, abs=1e-9)
        if len(ranked) == 1 or best - ranked[1][0] > 1e-7:
            assert tuple(got.landmark.tolist()) == best_a
        most = jcbb(nu, H, P, R, PROB)
        differs += tuple(most.landmark.tolist()) != tuple(got.landmark.tolist())
        unpaired += got.num_pairings < most.num_pairings
    # the objectives do disagree on these problems, and the likelihood leaves pairings out
    assert differs >= 8 and unpaired >= 5


@pytest.mark.parametrize("per_pair_H", [False, True])
def test_jcbb_matches_brute_force(per_pair_H):
    rng = np.random.default_rng(2026 + per_pair_H)
    joint_mattered = 0
    for _ in range(60):
        m, n = int(rng.integers(1, 6)), int(rng.integers(1, 7))
        nu, H, P, R = random_problem(rng, m, n, per_pair_H)
        got = jcbb(nu, H, P, R, PROB)
        ranked = brute_force(nu, H, P, R)
        check_against_brute_force(got, ranked, nu, H, P, R)
        # the most pairings of individually compatible landmarks, ignoring the joint test
        most = max(len(set(a) - {NEW_LANDMARK}) for a in itertools.product(
            *[[NEW_LANDMARK, *np.flatnonzero(row).tolist()] for row in got.compatible])
            if len(set(a) - {NEW_LANDMARK}) == sum(j != NEW_LANDMARK for j in a))
        joint_mattered += got.num_pairings < most
    assert joint_mattered >= 8  # the joint test does cost pairings in these problems


def test_jcbb_rejects_individually_compatible_but_jointly_incompatible_pairings():
    # A heading error shifts the bearings of both landmarks alike: bearing innovations of
    # opposite sign, each well inside the gate, cannot both be right.
    pose = np.array([0.0, 0.0, 0.0])
    landmarks = np.array([[100.0, 50.0], [100.0, -50.0]])
    P = np.diag([1.0, 1.0, 0.05 ** 2, 1.0, 1.0, 1.0, 1.0])
    R = np.diag([1.0, np.radians(0.5) ** 2])
    z_hat = expected_measurement(pose, landmarks, 0.0)
    for signs, pairings in (((1.0, -1.0), 1), ((1.0, 1.0), 2)):
        z = z_hat + np.array([[0.0, 0.08 * signs[0]], [0.0, 0.08 * signs[1]]])
        nu, H = pair_innovations(pose, landmarks, z, 0.0)
        got = jcbb(nu, H, P, R, PROB)
        assert got.compatible[0, 0] and got.compatible[1, 1]
        assert got.num_pairings == pairings
        assert set(got.landmark.tolist()) <= {0, 1, NEW_LANDMARK}
        check_against_brute_force(got, brute_force(nu, H, P, R), nu, H, P, R)
        # the per-observation rule accepts both either way
        S = H @ P @ np.swapaxes(H, -1, -2) + R
        d2 = mahalanobis_squared(nu, S)
        choice = choose_landmark(gaussian_log_likelihood(nu, S), d2, "mahalanobis", 1e-3,
                                 chi2_gate(PROB))
        np.testing.assert_array_equal(choice, [0, 1])
    np.testing.assert_array_equal(got.displaced, [False, False])


def test_a_start_keeps_its_pairings_that_stay_jointly_compatible():
    """A start whose second pairing breaks the joint test (bearing innovations of opposite sign
    under a heading error) keeps its first and third pairings: the incumbent of a search cut at
    once, a hypothesis of the search (jointly compatible at every prefix)."""
    pose = np.array([0.0, 0.0, 0.0])
    landmarks = np.array([[100.0, 50.0], [100.0, -50.0], [100.0, 0.0]])
    P = np.diag([1.0, 1.0, 0.05 ** 2] + [1.0] * 6)
    R = np.diag([1.0, np.radians(0.5) ** 2])
    z = expected_measurement(pose, landmarks, 0.0) + np.array([[0.0, 0.08], [0.0, -0.08],
                                                               [0.0, 0.08]])
    nu, H = pair_innovations(pose, landmarks, z, 0.0)
    start = np.array([0, 1, 2])
    for null in (None, 1e-3):
        got = jcbb(nu, H, P, R, PROB, max_nodes=1, initial=start, null_density=null)
        assert got.cut and got.compatible[1, 1]
        np.testing.assert_array_equal(got.landmark, [0, NEW_LANDMARK, 2])
        Hb, Rb = np.broadcast_to(H, (3, *H.shape)), np.broadcast_to(R, (3, 2, 2))
        assert got.nis == pytest.approx(joint_nis([(0, 0), (2, 2)], nu, Hb, P, Rb), rel=1e-9)
        assert (2, pytest.approx(got.nis), (0, NEW_LANDMARK, 2)) in brute_force(nu, H, P, R)
    # a start that takes one landmark twice keeps its first pairing with it
    got = jcbb(nu[[0, 0]], H, P, R, PROB, max_nodes=1, initial=np.array([0, 0]))
    np.testing.assert_array_equal(got.landmark, [0, NEW_LANDMARK])


def test_node_budget_returns_a_compatible_lower_bound():
    # everything compatible with everything, more observations than landmarks: the search has
    # to rule out many hypotheses before it knows that five pairings are the most
    rng = np.random.default_rng(5)
    m, n = 6, 5
    nu, H, P, R = random_problem(rng, m, n)
    nu = nu * 0.02
    full = jcbb(nu, H, P, R, PROB, max_nodes=10 ** 7)
    assert full.compatible.all() and not full.cut and full.num_pairings == 5 and full.nodes > 200
    again = jcbb(nu, H, P, R, PROB, max_nodes=full.nodes)
    assert not again.cut
    np.testing.assert_array_equal(again.landmark, full.landmark)
    for budget in (1, 3, 20, full.nodes // 2):
        cut = jcbb(nu, H, P, R, PROB, max_nodes=budget)
        assert cut.cut and cut.nodes == budget
        assert cut.num_pairings <= full.num_pairings
        assert cut.nis >= full.nis or cut.num_pairings < full.num_pairings
        pairs = [(i, j) for i, j in enumerate(cut.landmark) if j != NEW_LANDMARK]
        Hb, Rb = np.broadcast_to(H, (m, n, 2, 3 + 2 * n)), np.broadcast_to(R, (m, 2, 2))
        assert joint_nis(pairs, nu, Hb, P, Rb) == pytest.approx(cut.nis, rel=1e-9, abs=1e-12)
        for k in range(1, len(pairs) + 1):
            assert joint_nis(pairs[:k], nu, Hb, P, Rb) <= chi2_gate(PROB, 2 * k)
    with pytest.raises(ValueError, match="max_nodes"):
        jcbb(nu, H, P, R, PROB, max_nodes=0)


def test_no_observations_or_no_landmarks():
    d = 3 + 2 * 3
    got = jcbb(np.zeros((0, 3, 2)), np.zeros((3, 2, d)), np.eye(d), np.eye(2), PROB)
    assert got.landmark.shape == (0,) and got.nis == 0.0 and not got.cut
    assert got.compatible.shape == (0, 3)
    got = jcbb(np.zeros((4, 0, 2)), np.zeros((0, 2, 3)), np.eye(3), np.eye(2), PROB)
    np.testing.assert_array_equal(got.landmark, [NEW_LANDMARK] * 4)
    assert got.nis == 0.0 and not got.cut and not got.displaced.any()


def test_allowed_mask_and_shape_errors():
    rng = np.random.default_rng(9)
    nu, H, P, R = random_problem(rng, 3, 4)
    nu *= 0.01
    allowed = np.ones((3, 4), dtype=bool)
    allowed[:, 2] = False
    nu[1, 3] = np.nan  # an innovation that cannot be computed pairs nothing
    got = jcbb(nu, H, P, R, PROB, allowed=allowed)
    assert not got.compatible[:, 2].any() and 2 not in got.landmark
    assert not got.compatible[1, 3] and got.landmark[1] != 3
    assert got.compatible[0, 3] and got.num_pairings == 3
    with pytest.raises(ValueError, match="nu must be"):
        jcbb(np.zeros((3, 4)), H, P, R, PROB)
    with pytest.raises(ValueError, match="H must be"):
        jcbb(nu, H[:, :, :5], P, R, PROB)


def test_pair_innovations_follow_the_measurement_model():
    rng = np.random.default_rng(1)
    offset = 30.0
    pose = np.array([120.0, -40.0, 2.9])
    landmarks = pose[:2] + rng.uniform(-300.0, 300.0, size=(4, 2))
    z = np.column_stack([rng.uniform(50.0, 400.0, 3), rng.uniform(-np.pi, np.pi, 3)])
    nu, H = pair_innovations(pose, landmarks, z, offset)
    assert nu.shape == (3, 4, 2) and H.shape == (4, 2, 11)
    for i in range(3):
        for j in range(4):
            np.testing.assert_allclose(
                nu[i, j], measurement_residual(z[i], expected_measurement(pose, landmarks[j], offset)))
    x = np.concatenate([pose, landmarks.ravel()])
    for j in range(4):
        def h(s, j=j):
            return expected_measurement(s[:3], s[3 + 2 * j:5 + 2 * j], offset)
        np.testing.assert_allclose(H[j], numeric_jacobian(h, x, wrap_rows=(1,)), atol=1e-6)


def test_a_jointly_compatible_start_is_kept_or_beaten():
    """Seeded with a hypothesis, JCBB returns one at least as good (more pairings, or as many
    with no larger joint NIS), also when the budget cuts the search at once."""
    rng = np.random.default_rng(11)
    for _ in range(40):
        m, n = int(rng.integers(2, 5)), int(rng.integers(2, 6))
        nu, H, P, R = random_problem(rng, m, n)
        free = jcbb(nu, H, P, R, 0.99)
        for budget in (1, 10_000):
            seeded = jcbb(nu, H, P, R, 0.99, max_nodes=budget, initial=free.landmark)
            assert seeded.num_pairings == free.num_pairings
            assert seeded.nis == pytest.approx(free.nis, abs=1e-9)


def mixed_problem(rng: np.random.Generator, objective: str):
    """A random problem (m, nu, H, P, R, null density or None) whose observations have
    different numbers of candidates (fewer plausible pairings, pose uncertainties from small
    to large), so that ordering them by that number changes the order."""
    m, n = int(rng.integers(2, 6)), int(rng.integers(1, 7))
    nu, H, P, R = random_problem(rng, m, n, per_pair_H=bool(rng.integers(2)),
                                 plausible=float(rng.uniform(0.1, 0.9)),
                                 pose_scale=float(rng.choice([0.3, 1.0, 6.0])))
    lam = (None if objective == "pairings" else
           10.0 ** rng.uniform(-6.0, 0.0) / (2.0 * np.pi * np.sqrt(np.linalg.det(R[0]))))
    return m, nu, H, P, R, lam


@pytest.mark.parametrize("objective", ["pairings", "likelihood"])
def test_fewest_candidates_order_matches_brute_force_in_that_order(objective):
    """order="fewest_candidates" decides the observations with the fewest individually
    compatible candidates first: uncut, it returns the best hypothesis among those jointly
    compatible at every prefix in that order (brute force on the problem with its observations
    permuted so), mapped back to the given observations."""
    rng = np.random.default_rng(77 + (objective == "likelihood"))
    reordered = 0
    for _ in range(60):
        m, nu, H, P, R, lam = mixed_problem(rng, objective)
        got = jcbb(nu, H, P, R, PROB, null_density=lam, order="fewest_candidates")
        assert not got.cut
        perm = np.argsort(got.compatible.sum(axis=1), kind="stable")
        reordered += bool((perm != np.arange(m)).any())
        Hp = H[perm] if H.ndim == 4 else H
        Rp = np.broadcast_to(R, (m, 2, 2))[perm]
        if lam is None:
            ranked = brute_force(nu[perm], Hp, P, Rp)
            best_n, best_nis, best_a = ranked[0]
            assert got.num_pairings == best_n
            assert got.nis == pytest.approx(best_nis, rel=1e-9, abs=1e-9)
            unique = len(ranked) == 1 or ranked[1][0] < best_n or ranked[1][1] - best_nis > 1e-7
        else:
            ranked = brute_force_likelihood(nu[perm], Hp, P, Rp, lam)
            best, best_a = ranked[0]
            assert got.log_likelihood_ratio == pytest.approx(best, rel=1e-9, abs=1e-9)
            unique = len(ranked) == 1 or best - ranked[1][0] > 1e-7
        if unique:
            expected = np.full(m, NEW_LANDMARK)
            expected[perm] = best_a
            np.testing.assert_array_equal(got.landmark, expected)
    assert reordered >= 20   # the order does differ from the given one on these problems
    with pytest.raises(ValueError, match="order"):
        jcbb(nu, H, P, R, PROB, order="random")


@pytest.mark.parametrize("objective", ["pairings", "likelihood"])
def test_fewest_candidates_order_keeps_a_seeded_start(objective):
    """Seeded, the reordered search returns a hypothesis at least as good as the start, also
    when the budget cuts it at once."""
    rng = np.random.default_rng(12)
    for _ in range(40):
        m, n = int(rng.integers(2, 5)), int(rng.integers(2, 6))
        nu, H, P, R = random_problem(rng, m, n)
        lam = None if objective == "pairings" else 1e-3
        free = jcbb(nu, H, P, R, PROB, null_density=lam, order="fewest_candidates")
        for budget in (1, 10_000):
            seeded = jcbb(nu, H, P, R, PROB, max_nodes=budget, initial=free.landmark,
                          null_density=lam, order="fewest_candidates")
            assert seeded.num_pairings == free.num_pairings
            assert seeded.nis == pytest.approx(free.nis, abs=1e-9)
            if lam is not None:
                assert seeded.log_likelihood_ratio == pytest.approx(free.log_likelihood_ratio,
                                                                    abs=1e-9)


@pytest.mark.parametrize("objective", ["pairings", "likelihood"])
def test_fewest_candidates_order_is_the_given_order_search_on_sorted_observations(objective):
    """order="fewest_candidates" is exactly the given-order search on the observations sorted
    by their number of individually compatible candidates (ascending, stable), mapped back:
    the same hypothesis, NIS, nodes and cut, also under budgets that cut the search (where the
    two orders reach different hypotheses)."""
    rng = np.random.default_rng(91 + (objective == "likelihood"))
    differed = 0
    for _ in range(60):
        m, nu, H, P, R, lam = mixed_problem(rng, objective)
        start = jcbb(nu, H, P, R, PROB, null_density=lam).landmark
        counts = jcbb(nu, H, P, R, PROB, max_nodes=1).compatible.sum(axis=1)
        perm = np.argsort(counts, kind="stable")
        Hp = H[perm] if H.ndim == 4 else H
        Rp = np.broadcast_to(R, (m, 2, 2))[perm]
        for budget in (1, 3, 10, 10_000):
            for initial in (None, start):
                got = jcbb(nu, H, P, R, PROB, max_nodes=budget, null_density=lam,
                           initial=initial, order="fewest_candidates")
                ref = jcbb(nu[perm], Hp, P, Rp, PROB, max_nodes=budget, null_density=lam,
                           initial=None if initial is None else initial[perm], order="given")
                np.testing.assert_array_equal(got.landmark[perm], ref.landmark)
                assert (got.nodes, got.cut) == (ref.nodes, ref.cut)
                assert got.nis == ref.nis
                np.testing.assert_array_equal(got.compatible[perm], ref.compatible)
                plain = jcbb(nu, H, P, R, PROB, max_nodes=budget, null_density=lam,
                             initial=initial)
                differed += bool((plain.landmark != got.landmark).any()
                                 or plain.nodes != got.nodes)
    assert differed >= 20   # the order changes the search on these problems


def test_fewest_candidates_first():
    """The observation with fewer candidates is decided first: with a budget of two nodes
    (the root and one child) the search pairs only the first observation it decides."""
    # observation 0 is compatible with landmarks 0 and 1, observation 1 with landmark 1 only
    P = np.eye(7) * 1e-6
    H = np.zeros((2, 2, 7))
    H[0, :, 3:5] = H[1, :, 5:7] = np.eye(2)
    R = np.eye(2)
    nu = np.array([[[0.1, 0.0], [0.2, 0.0]], [[50.0, 0.0], [0.0, 0.1]]])
    for order, first in (("given", 0), ("fewest_candidates", 1)):
        got = jcbb(nu, H, P, R, PROB, max_nodes=2, order=order)
        assert got.cut and got.num_pairings == 1 and got.landmark[first] != NEW_LANDMARK


@pytest.mark.parametrize("order", ["given", "fewest_candidates"])
def test_landmark_floor_bound_keeps_the_optimum_and_prunes_more(order):
    """``landmark_columns`` tightens the likelihood objective's bound with each landmark's
    covariance given the rest of the state: the same optimum as brute force, in no more nodes
    than the bound from R alone, and fewer on some problems (landmarks as uncertain as the pose)."""
    rng = np.random.default_rng(303 + (order == "given"))
    fewer = 0
    for _ in range(120):
        m, n = int(rng.integers(1, 6)), int(rng.integers(1, 7))
        # the landmarks' own uncertainty the larger part of S: the floor near S itself
        nu, H, P, R = random_problem(rng, m, n, per_pair_H=bool(rng.integers(2)),
                                     landmark_scale=float(rng.choice([1.0, 3.0])),
                                     pose_scale=float(rng.choice([0.1, 0.3, 1.0])))
        lam = 10.0 ** rng.uniform(-6.0, 0.0) / (2.0 * np.pi * np.sqrt(np.linalg.det(R[0])))
        columns = 3 + 2 * np.arange(n)[:, None] + np.arange(2)
        tight = jcbb(nu, H, P, R, PROB, null_density=lam, order=order, landmark_columns=columns)
        loose = jcbb(nu, H, P, R, PROB, null_density=lam, order=order)
        assert not tight.cut and tight.nodes <= loose.nodes
        fewer += tight.nodes < loose.nodes
        assert tight.log_likelihood_ratio == pytest.approx(loose.log_likelihood_ratio,
                                                           rel=1e-12, abs=1e-12)
        np.testing.assert_array_equal(tight.landmark, loose.landmark)
        if order == "given":
            best = brute_force_likelihood(nu, H, P, R, lam)[0][0]
            assert tight.log_likelihood_ratio == pytest.approx(best, rel=1e-9, abs=1e-9)
    assert fewer >= 10
    with pytest.raises(ValueError, match="landmark_columns"):
        jcbb(nu, H, P, R, PROB, null_density=lam, landmark_columns=columns[:, :1])


def test_landmark_floor_bound_is_attained():
    """A case where the first pairing's conditional S is exactly the floor (no pose part in H,
    P block-diagonal): the optimum [0, 1] beats the incumbent [0, 2] by 1e-6 / 2 only, so a
    floor too high by any factor prunes the optimum."""
    n, d = 3, 9
    P = np.diag([0.04] * 3 + [0.5] * 6)
    H = np.zeros((n, 2, d))
    for j in range(n):
        H[j, :, 3 + 2 * j:5 + 2 * j] = np.eye(2)
    R = 0.1 * np.eye(2)
    nu = np.full((2, n, 2), 5.0)          # everything else far outside the gate
    nu[0, 0] = 0.0
    nu[1, 1] = 0.0                        # (1, 1): a gain exactly its floor's
    nu[1, 2] = [1e-3, 0.0]                # (1, 2): 1e-6 / 2 less
    cols = 3 + 2 * np.arange(n)[:, None] + np.arange(2)
    got = jcbb(nu, H, P, R, PROB, null_density=1e-3, initial=np.array([0, 2]),
               landmark_columns=cols)
    assert got.landmark.tolist() == [0, 1]
    # columns another candidate's H reads, outside the state, or too few: refused
    for bad in (cols[::-1], cols + 20, cols[:2]):
        with pytest.raises(ValueError, match="landmark_columns"):
            jcbb(nu, H, P, R, PROB, null_density=1e-3, landmark_columns=bad)


def test_the_bound_is_the_heaviest_matching_of_each_suffix():
    """The likelihood search's bound for observations k .. m-1 is the heaviest matching of
    their pairing gains with distinct landmarks (enumerated here), never above the sum of
    each observation's largest gain; two observations whose one candidate is the same landmark
    bound at one gain, not two."""
    rng = np.random.default_rng(5)
    for _ in range(60):
        m, n = int(rng.integers(1, 5)), int(rng.integers(1, 5))
        gain = np.where(rng.random((m, n)) < 0.6, rng.exponential(2.0, (m, n)), 0.0)
        got = _suffix_matchings(gain)
        assert got.shape == (m + 1,) and got[m] == 0.0
        for k in range(m):
            best = 0.0
            for choice in itertools.product(range(-1, n), repeat=m - k):
                used = [j for j in choice if j >= 0]
                if len(used) == len(set(used)):
                    best = max(best, sum(gain[k + a, j] for a, j in enumerate(choice) if j >= 0))
            assert got[k] == pytest.approx(best, abs=1e-12)
            assert got[k] <= gain[k:].max(axis=1).sum() + 1e-12
    np.testing.assert_allclose(_suffix_matchings(np.array([[3.0, 0.0], [2.0, 0.0]])),
                               [3.0, 2.0, 0.0])
