"""Map-size scaling: every estimator's milliseconds per step against the size of its map on the
``large`` scenario (1 200 landmarks, about 680 m, 1 400 steps), as a plot and a table (a
measurement, not a test).

Each estimator runs once with default parameters through ``comparisons.runner.run_estimator``
(the log and the estimator streams as ``slam-compare run`` builds them). Per step it records
the step loop's time (predict + correct + estimate) and the landmarks the estimator has started
so far (the running count of its new-landmark decisions, tentative ones included; pruned
landmarks still count, so it bounds the map the estimator carries from above). The table gives
the ms per step over the first and the last tenth of the run and their ratio (the scaling
target: at most 2); the plot shows ms per step (a running median over 25 steps) against the
landmarks started, one line per estimator.

    PYTHONPATH=. python benchmarks/map_scaling.py [--estimators deadreckoning,fastslam,ekf,gtsam]
        [--steps 1400] [--out bench_large]

EKF-SLAM's step is O(n^2) in its state: on the whole log it takes 6-7 s on this machine, GTSAM
22-25 s (``--steps`` cuts the log).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def scaling_rows(estimators: list[str], steps: int | None = None, seed: int = 1
                 ) -> tuple[object, list[dict]]:
    """The ``large`` log and, per estimator, its per-step seconds and map sizes with the
    first- and last-tenth ms per step (module docstring)."""
    from comparisons.config import RunConfig, build_params
    from comparisons.harness import LogSpec, build_log, stream_rng
    from comparisons.runner import run_estimator

    changes = {} if steps is None else {"scenario.steps": int(steps)}
    log = build_log(LogSpec(scenario="large", scenario_seed=seed, scenario_changes=changes), seed)
    rows = []
    for name in estimators:
        params = build_params(log, RunConfig(), name)
        trace = run_estimator(log, name, params, stream_rng(seed, name))
        started = np.cumsum(np.bincount(log.obs_step[trace.is_new], minlength=log.num_steps))
        sec = np.asarray(trace.step_seconds, dtype=float)
        if trace.final.status != "ok":   # a failed run's later steps did not run: leave them out
            sec = sec[:max(int(np.count_nonzero(sec)), 1)]
        tenth = max(len(sec) // 10, 1)
        first, last = 1000.0 * sec[:tenth].mean(), 1000.0 * sec[-tenth:].mean()
        rows.append({"estimator": name, "status": trace.final.status,
                     "ms_first_tenth": first, "ms_last_tenth": last,
                     "ratio": last / first if first > 0 else float("nan"),
                     "landmarks_started": int(started[-1]) if len(started) else 0,
                     "seconds": float(trace.runtime_s),
                     "step_ms": (1000.0 * sec).tolist(), "map_size": started[:len(sec)].tolist()})
    return log, rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.ndimage import median_filter

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for r in rows:
        ms = median_filter(np.asarray(r["step_ms"]), size=25, mode="nearest")
        ax.plot(r["map_size"], ms, label=f"{r['estimator']} (last / first tenth "
                f"{r['ratio']:.1f})")
    ax.set_yscale("log")
    ax.set_xlabel("landmarks started so far")
    ax.set_ylabel("ms per step (running median of 25)")
    ax.set_title("large: per-step cost against map size")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimators", default="deadreckoning,fastslam,ekf,gtsam")
    ap.add_argument("--steps", type=int, help="cut the log to its first N steps")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("bench_large"))
    args = ap.parse_args()
    log, rows = scaling_rows(args.estimators.split(","), args.steps, args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    plot(rows, args.out / "map_scaling.png")
    (args.out / "map_scaling.json").write_text(json.dumps(rows))
    print(f"{log.name}: {log.num_steps} steps, {len(log.landmark_ids)} true landmarks")
    print(f"{'estimator':>13} {'first 10% ms':>13} {'last 10% ms':>12} {'ratio':>6} "
          f"{'landmarks':>9} {'seconds':>8}  status")
    for r in rows:
        print(f"{r['estimator']:>13} {r['ms_first_tenth']:>13.2f} {r['ms_last_tenth']:>12.2f} "
              f"{r['ratio']:>6.1f} {r['landmarks_started']:>9d} {r['seconds']:>8.1f}  {r['status']}")
    print(f"wrote {args.out / 'map_scaling.png'}")


if __name__ == "__main__":
    main()
