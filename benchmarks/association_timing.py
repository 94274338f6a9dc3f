"""Timing of the joint association rules on MRCLAM-like steps (a benchmark, not a test).

JCBB (estimators/jcbb.py): n = 15 candidate landmarks standing in clusters of 2-3 (0.18-0.28 m
apart, as in MRCLAM; or the real positions with ``--landmarks Landmark_Groundtruth.dat``), a pose
with an EKF-like uncertainty (0.15 m, 0.05 rad; landmark errors correlated with the pose's),
m = 2-6 true observations of visible landmarks with range / bearing noise 0.15 m / 0.025 rad,
gate probability 0.99. Prints per m the median and the largest time per call, the nodes visited
and how often the hypothesis is the true one.

assign_exclusive (estimators/association.py): 1000 particles, m = 2-6 observations, K = 15
candidates; scores of a true candidate per observation (chi-square 2) and of the others
(uniform 0-40, a cluster neighbour now and then close), which puts a conflict into a share of
the particles that the output reports; plus the extremes "no conflict" and "all conflict".

    PYTHONPATH=. python benchmarks/association_timing.py [--landmarks PATH] [--steps 300]

Times are CPU times of the calling process (time.process_time), which on a shared machine move
less than wall times do.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from estimators.association import assign_exclusive
from estimators.jcbb import jcbb, pair_innovations
from estimators.models import expected_measurement

R = np.diag([0.15 ** 2, 0.025 ** 2])
FOV = (-0.6, 0.5)
MAX_RANGE = 9.0


def clustered_landmarks(rng: np.random.Generator) -> np.ndarray:
    """15 landmarks in clusters of 2-3, members 0.18-0.28 m apart, in a 6 x 8 m arena."""
    out = []
    while len(out) < 15:
        c = rng.uniform([-3.0, -4.0], [3.0, 4.0])
        for _ in range(min(int(rng.integers(2, 4)), 15 - len(out))):
            a = rng.uniform(-np.pi, np.pi)
            out.append(c + rng.uniform(0.09, 0.14) * np.array([np.cos(a), np.sin(a)]))
    return np.array(out)


def step(rng: np.random.Generator, landmarks: np.ndarray, m: int, scale: float = 1.0):
    """A random step: (nu, H, P, R, truth) with m observations of visible landmarks, every
    standard deviation times ``scale``."""
    n = len(landmarks)
    while True:
        pose = np.r_[rng.uniform(-3.0, 3.0, 2), rng.uniform(-np.pi, np.pi)]
        z = expected_measurement(pose, landmarks, 0.0)
        visible = np.flatnonzero((z[:, 0] < MAX_RANGE) & (z[:, 1] > FOV[0]) & (z[:, 1] < FOV[1]))
        if len(visible) >= m:
            break
    truth = rng.choice(visible, m, replace=False)
    Rs = R * scale ** 2
    zs = z[truth] + rng.multivariate_normal(np.zeros(2), Rs, size=m)
    # state error w = (pose error, own landmark errors); landmark error = 0.9 pose xy error + own
    d = 3 + 2 * n
    T = np.eye(d)
    for j in range(n):
        T[3 + 2 * j:5 + 2 * j, :2] = 0.9 * np.eye(2)
    D = np.diag(np.r_[0.15 ** 2, 0.15 ** 2, 0.05 ** 2, np.full(2 * n, 0.1 ** 2)])
    P = T @ (D * scale ** 2) @ T.T
    e = rng.multivariate_normal(np.zeros(d), P)
    est_pose, est_lm = pose + e[:3], landmarks + e[3:].reshape(n, 2)
    nu, H = pair_innovations(est_pose, est_lm, zs, 0.0)
    return nu, H, P, Rs, truth


def time_jcbb(rng: np.random.Generator, landmarks: np.ndarray, steps: int, scale: float) -> None:
    print(f"JCBB, n = 15, gate 0.99, standard deviations x {scale} (CPU ms per call)")
    print("  m   median ms   max ms   median nodes   max nodes   cut   true pairings   "
          "true hypotheses")
    jcbb(*step(rng, landmarks, 2)[:4], 0.99)  # imports scipy.stats outside the timing
    for m in range(2, 7):
        times, nodes, cut, right, whole = [], [], 0, 0, 0
        for _ in range(steps):
            nu, H, P, Rs, truth = step(rng, landmarks, m, scale)
            t0 = time.process_time()
            res = jcbb(nu, H, P, Rs, 0.99)
            times.append(time.process_time() - t0)
            nodes.append(res.nodes)
            cut += res.cut
            right += int(np.count_nonzero(res.landmark == truth))
            whole += bool(np.array_equal(res.landmark, truth))
        print(f"  {m}   {1e3 * np.median(times):9.3f}   {1e3 * max(times):6.2f}   "
              f"{np.median(nodes):12.0f}   {max(nodes):9d}   {cut:3d}   "
              f"{right / (m * steps):13.0%}   {whole / steps:15.0%}")


def time_exclusive(rng: np.random.Generator, repeats: int = 20) -> None:
    P, K = 1000, 15
    print(f"assign_exclusive, 1000 particles, K = 15 (CPU ms per call, median of {repeats})")
    print("  m   realistic (conflict share)   no conflict   all conflict")
    for m in range(2, 7):
        d2 = rng.uniform(0.0, 40.0, (P, m, K))
        truth = np.stack([rng.choice(K, m, replace=False) for _ in range(P)])
        np.put_along_axis(d2, truth[..., None], rng.chisquare(2, (P, m, 1)), axis=-1)
        ll = -0.5 * d2
        clean = np.full((P, m, K), 50.0)
        np.put_along_axis(clean, np.broadcast_to(np.arange(m), (P, m))[..., None], 1.0, axis=-1)
        clash = np.full((P, m, K), 50.0)
        clash[:, :, 0] = 1.0 + np.arange(m)  # every observation best at candidate 0
        clash[:, np.arange(m), 1 + np.arange(m)] = 2.0 + m
        out = []
        for s in (d2, clean, clash):
            t = []
            for _ in range(repeats):
                t0 = time.process_time()
                assign_exclusive(-0.5 * s, s, "mahalanobis", 1e-3, 9.21)
                t.append(time.process_time() - t0)
            out.append(1e3 * np.median(t))
        greedy = assign_exclusive(ll, d2, "mahalanobis", 1e-3, 9.21, mode="sequential").landmark
        srt = np.sort(greedy, axis=-1)
        share = ((srt[:, 1:] == srt[:, :-1]) & (srt[:, 1:] >= 0)).any(axis=-1).mean()
        print(f"  {m}   {out[0]:9.2f} ({share:4.0%})            {out[1]:7.2f}      {out[2]:9.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--landmarks", help="Landmark_Groundtruth.dat (subject x y sd_x sd_y)")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 0.5],
                    help="factors on every standard deviation of the JCBB steps")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    if args.landmarks:
        landmarks = np.loadtxt(args.landmarks, comments="#")[:, 1:3]
    else:
        landmarks = clustered_landmarks(rng)
    for scale in args.scales:
        time_jcbb(rng, landmarks, args.steps, scale)
    time_exclusive(rng)


if __name__ == "__main__":
    main()
