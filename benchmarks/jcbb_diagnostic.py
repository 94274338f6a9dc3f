"""Where JCBB's decisions differ from nearest neighbour's: per-step decisions of the association
rules on the same EKF-SLAM state, against the truth (a diagnostic, not a test).

One EKF-SLAM run (``--drive``, default JCBB with its default objective) on ``dense`` with
``--clutter`` false detections per step (default 1; scenario seed = estimator seed = ``--seed``).
At every step, before the correction, each rule of ``--rules`` decides the step's observations
against the same prior (``EKFSLAM._joint_choice`` with the rule's parameters):

    nn          nearest neighbour (Mahalanobis, 99 % gate) under mutual exclusion
    likelihood  JCBB, likelihood-ratio objective (null density min_likelihood)
    pairings    JCBB, most pairings (Neira & Tardos)

Each estimated landmark is labelled with the true id of the observation that started it. An
observation's decision is then: ``right`` (paired with a landmark of its own label), ``wrong``
(a landmark observation paired with another label; ``unmapped`` when its true landmark has no
estimated landmark yet), ``clutter paired``, ``dropped`` (displaced: neither update nor new
landmark) or ``new`` (starts a landmark). Per window of ``--window`` steps the table gives, for
each rule, the right pairings, the wrong ones (of which unmapped), clutter paired, dropped, and
the mean number of pairings against the truth's (the observations whose true landmark is
mapped), with the driving run's position error and NEES for context.

    PYTHONPATH=. python benchmarks/jcbb_diagnostic.py [--seed 1] [--drive pairings]
        [--steps 500] [--window 50]
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from comparisons.config import RunConfig, build_params  # noqa: E402
from comparisons.harness import LogSpec, build_log, stream_rng  # noqa: E402
from comparisons.metrics.consistency import pose_nees  # noqa: E402
from estimators import make_estimator  # noqa: E402
from estimators.base import StepAssociations  # noqa: E402

RULES = {"nn": {"association": "mahalanobis", "assignment": "exclusive"},
         "likelihood": {"association": "jcbb", "jcbb_objective": "likelihood"},
         "pairings": {"association": "jcbb", "jcbb_objective": "pairings"}}


def classify(slots: np.ndarray, dropped: np.ndarray, truth: np.ndarray,
             slot_label: np.ndarray) -> list[str]:
    """The kind of each observation's decision (module docstring)."""
    mapped = set(slot_label.tolist())
    kinds = []
    for s, d, t in zip(slots, dropped, truth, strict=True):
        if d:
            kinds.append("dropped")
        elif s < 0:
            kinds.append("new")
        elif t < 0:
            kinds.append("clutter paired")
        elif slot_label[s] == t:
            kinds.append("right")
        else:
            kinds.append("wrong" if t in mapped else "unmapped")
    return kinds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--scenario", default="dense")
    p.add_argument("--clutter", type=float, default=1.0)
    p.add_argument("--drive", default="likelihood", choices=list(RULES))
    p.add_argument("--rules", default="nn,likelihood,pairings")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--window", type=int, default=50)
    args = p.parse_args(argv)
    rules = args.rules.split(",")
    log = build_log(LogSpec(scenario=args.scenario, scenario_seed=args.seed,
                            perturb={"clutter_rate": args.clutter} if args.clutter else {}),
                    args.seed)
    base = build_params(log, RunConfig(), "ekf", **RULES[args.drive])
    est = make_estimator("ekf", base, stream_rng(args.seed, "ekf"))
    rule_params = {r: base.replace(**RULES[r]) for r in rules}
    label: dict[int, int] = {}        # estimated landmark id -> true id that started it
    counts: dict[str, Counter] = {r: Counter() for r in rules}
    context: list[tuple[float, float]] = []
    print(f"{args.scenario} + clutter {args.clutter:g}, seed {args.seed}, EKF-SLAM driven by "
          f"{args.drive}\n")
    header = " | ".join(f"{r}: right wrong (unmapped) clutter dropped, pairings" for r in rules)
    print(f"| steps | error (m) / NEES | {header} | truth pairings |")
    print("|---|---|" + "---|" * len(rules) + "---|")
    truth_pairs = []
    steps = min(args.steps, log.num_steps)
    for k in range(steps):
        truth = log.observation_truth(k)
        z = np.asarray(log.observations(k), dtype=float).reshape(-1, 2)
        est.predict(log.controls[k])
        candidates = np.arange(est.num_landmarks)
        if len(z) and len(candidates):
            slot_label = np.array([label.get(int(i), -99) for i in est.ids])
            truth_pairs.append(int(np.isin(truth[truth >= 0], slot_label).sum()))
            for r in rules:
                est.params, est.criterion = rule_params[r], rule_params[r].association
                step = StepAssociations.none(len(z))
                step.extras["candidates"] = np.zeros(len(z))
                slots, dropped = est._joint_choice(z, candidates, np.full(len(z), np.nan),
                                                   np.full(len(z), np.nan), step)
                kinds = classify(slots, dropped, truth, slot_label)
                counts[r].update(kinds)
                counts[r]["pairings"] += int(np.sum((slots >= 0) & ~dropped))
            est.params, est.criterion = base, base.association
        out = est.correct(z)
        for i in np.flatnonzero(out.is_new):
            label[int(out.landmark_ids[i])] = int(truth[i])
        nees = pose_nees(est.pose[None], est.ekf.P[None, :3, :3], log.truth_xy[k:k + 1],
                         log.truth_heading[k:k + 1])[0]
        context.append((float(np.hypot(*(est.pose[:2] - log.truth_xy[k]))), float(nees)))
        if (k + 1) % args.window == 0 or k + 1 == steps:
            lo = k + 1 - len(context)
            cells = []
            for r in rules:
                c = counts[r]
                cells.append(f"{c['right']} {c['wrong'] + c['unmapped']} ({c['unmapped']}) "
                             f"{c['clutter paired']} {c['dropped']}, "
                             f"{c['pairings'] / max(len(truth_pairs), 1):.1f}")
            err = np.mean([a for a, _ in context])
            nees = np.mean([b for _, b in context])
            print(f"| {lo}-{k} | {err:.3f} / {nees:.0f} | {' | '.join(cells)} "
                  f"| {np.mean(truth_pairs) if truth_pairs else 0:.1f} |", flush=True)
            counts = {r: Counter() for r in rules}
            context, truth_pairs = [], []
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
