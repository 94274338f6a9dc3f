"""Heavy clutter: milliseconds per step of each estimator with 200 false detections per step
(a measurement, not a test).

The log is the shipped ``arena`` scenario (seed 1) cut to its first ``--steps`` steps (default
30) and perturbed with Poisson clutter of mean ``--clutter`` per step (default 200, drawn by
``comparisons.perturb`` over the sensor's range and field of view), built by the harness's
``build_log`` as every command builds its logs. Each estimator runs once through
``comparisons.runner.run_estimator`` with its default parameters; the table gives the step
loop's ms per step (predict + correct + estimate), the slowest step, ``finish`` (a smoother's
batch solve) in seconds, the landmarks in the final map and the status.

    PYTHONPATH=. python benchmarks/heavy_clutter.py [--steps 30] [--clutter 200]
        [--estimators deadreckoning,fastslam,fastslam2,ekf,gtsam] [--particles N]

``slam-compare bench --clutter 200`` prints the same table.
"""

from __future__ import annotations

import argparse

import numpy as np

from comparisons.commands.bench import clutter_bench, format_clutter_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--clutter", type=float, default=200.0)
    ap.add_argument("--estimators", default="deadreckoning,fastslam,fastslam2,ekf,gtsam")
    ap.add_argument("--particles", type=int, help="FastSLAM particles (default: its default)")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    log, rows = clutter_bench(args.clutter, args.steps, args.estimators.split(","),
                              seed=args.seed, particles=args.particles)
    print(f"{log.name}: {log.num_steps} steps, {log.num_observations} observations "
          f"({np.diff(log.obs_start).mean():.0f} per step), clutter {args.clutter:g} per step")
    print(format_clutter_table(rows))


if __name__ == "__main__":
    main()
