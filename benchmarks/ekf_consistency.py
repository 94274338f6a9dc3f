"""EKF-SLAM's consistency over Monte Carlo runs with oracle associations (Bailey et al. 2006).

Bailey, Nieto, Guivant, Stevens, Nebot (2006), "Consistency of the EKF-SLAM algorithm", fig. 3:
with the true associations, the NEES of the robot pose averaged over Monte Carlo runs leaves the
upper 95 % bound as the run goes on (the linearisation at the estimate makes the filter
over-confident, mostly in heading). This script repeats the experiment on the simulator: R
independent logs (scenario seeds 1 .. R), each run with the oracle associations; per step the
NEES averaged over the R runs against the two-sided bounds chi2(3 R) / R
(``comparisons.metrics.evaluate.monte_carlo_nees``). Dead reckoning runs on the same logs as
the control: its covariance is propagated with the same motion model the simulator draws from.

    python benchmarks/ekf_consistency.py [--runs 30] [--steps 900] [--scenario arena]
        [--estimators ekf,deadreckoning] [--plot nees.png]

Printed per estimator: the share of steps inside the bounds, overall and per third of the run,
the share above the upper bound, and the step after which the average stays above it (if any).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from comparisons.harness import compare
from comparisons.metrics.evaluate import monte_carlo_nees
from comparisons.simulator import load_scenario, simulate_seeded


def stays_above_from(statistic: np.ndarray, upper: np.ndarray, window: int = 20) -> int | None:
    """The first step from which the average lies above the upper bound at every step of every
    later ``window``-step block's majority; None if it never settles above."""
    above = statistic > upper
    T = len(above)
    for k in range(T - window):
        rest = above[k:]
        blocks = [rest[i:i + window].mean() for i in range(0, len(rest) - window + 1, window)]
        if blocks and min(blocks) > 0.5:
            return k
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30, help="Monte Carlo runs R (scenario seeds)")
    ap.add_argument("--steps", type=int, default=900, help="steps per log (arena: 300 = 2.4 loops)")
    ap.add_argument("--scenario", default="arena")
    ap.add_argument("--estimators", default="ekf,deadreckoning")
    ap.add_argument("--plot", help="write the NEES-over-time figure (PNG) here")
    args = ap.parse_args()
    names = [n.strip() for n in args.estimators.split(",") if n.strip()]
    scenario = dataclasses.replace(load_scenario(args.scenario), steps=args.steps)
    logs = [simulate_seeded(scenario, s) for s in range(1, args.runs + 1)]
    tests = {}
    for name in names:
        traces = [compare(log, [name], seed=0, oracle=True, seeds=1,
                          progress=False).traces[name] for log in logs]
        tests[name] = mc = monte_carlo_nees(logs, traces)
        T = len(mc.statistic)
        thirds = [mc.inside[i * T // 3:(i + 1) * T // 3].mean() for i in range(3)]
        above = float(np.mean(mc.statistic > mc.upper))
        settle = stays_above_from(mc.statistic, mc.upper)
        print(f"{name}: R = {args.runs}, T = {T}, bounds [{mc.lower[1]:.3f}, {mc.upper[1]:.3f}]; "
              f"inside {mc.share_inside:.3f} (thirds {thirds[0]:.2f} / {thirds[1]:.2f} / "
              f"{thirds[2]:.2f}), above {above:.3f}, mean NEES {np.nanmean(mc.statistic):.2f}, "
              f"last third {np.nanmean(mc.statistic[2 * T // 3:]):.2f}; "
              f"stays above from step {settle}", flush=True)
    if args.plot:
        from matplotlib.figure import Figure

        fig = Figure(figsize=(9.0, 4.5), layout="constrained")
        ax = fig.add_subplot()
        for name, mc in tests.items():
            ax.plot(mc.statistic, lw=1.0, label=f"{name} ({100 * mc.share_inside:.0f} % inside)")
        mc = next(iter(tests.values()))
        ax.fill_between(np.arange(len(mc.lower)), mc.lower, mc.upper, color="#000", alpha=0.12,
                        lw=0, label=f"95 % bounds of chi2(3 R) / R, R = {args.runs}")
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_ylabel("NEES averaged over the runs")
        ax.set_title(f"{args.scenario}, oracle associations, {args.runs} Monte Carlo runs")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.savefig(args.plot, dpi=110)


if __name__ == "__main__":
    main()
