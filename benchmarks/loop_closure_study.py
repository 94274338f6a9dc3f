"""Loop closure by map matching on Victoria Park: the GTSAM smoother with
``data/configs/victoria_park.toml`` and one loop-closure setting changed at a time (one run
each; ATE against the known-association reference, association accuracy against the file's
ids, reported landmarks, closures applied, landmarks merged, seconds).

    PYTHONPATH=. python benchmarks/loop_closure_study.py [--variants shipped,matches-4,...]
        [--jobs 2]

(from the repository root). Each run takes 1.5-2.5 minutes; all variants about 15 minutes with
two jobs. The table it prints is the one in data/configs/README.md ("Loop closure").
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

CONFIG = Path(__file__).resolve().parents[1] / "data" / "configs" / "victoria_park.toml"
# name -> the changes to [estimators.gtsam] of victoria_park.toml
VARIANTS: dict[str, dict[str, Any]] = {
    "shipped": {},
    "off": {"loop_closure": False},
    "shift-25": {"loop_closure_shift": 25.0},
    "shift-80": {"loop_closure_shift": 80.0},
    "shift-150": {"loop_closure_shift": 150.0},
    "unbounded": {"loop_closure_shift": 1e6},
    "unbounded-tolerance-1.67": {"loop_closure_shift": 1e6, "loop_closure_tolerance": 1.6667},
    "unbounded-any-false-alarms": {"loop_closure_shift": 1e6, "loop_closure_false_alarms": 1e12},
    "tolerance-1.5": {"loop_closure_tolerance": 1.5},
    "tolerance-1.67": {"loop_closure_tolerance": 1.6667},
    "tolerance-2.5": {"loop_closure_tolerance": 2.5},
    "window-200": {"loop_closure_window": 200},
    "window-500": {"loop_closure_window": 500},
    "every-50": {"loop_closure_every": 50},
    "matches-4": {"loop_closure_matches": 4},
    "matches-6": {"loop_closure_matches": 6},
    "false-alarms-0.01": {"loop_closure_false_alarms": 0.01},
    "false-alarms-100": {"loop_closure_false_alarms": 100.0},
}


def run_variant(name: str) -> dict[str, Any]:
    """One GTSAM run of the variant on the whole log."""
    from comparisons.config import parse_config
    from comparisons.harness import compare
    from comparisons.logs import read_log
    from comparisons.schema import read_toml

    table = read_toml(CONFIG)
    table.setdefault("estimators", {}).setdefault("gtsam", {}).update(VARIANTS[name])
    log = read_log("victoria-park")
    t0 = time.perf_counter()
    result = compare(log, ["gtsam"], parse_config(table), seed=0, seeds=1, progress=False,
                     record_maps=False)
    m = result.metrics["gtsam"]
    return {"variant": name, "status": result.traces["gtsam"].final.status,
            "ate": m.get("ate_rmse"), "accuracy": m.get("association_accuracy"),
            "landmarks": m.get("landmarks"), "closures": m.get("loop_closures"),
            "merged": m.get("merged_landmarks"), "seconds": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated, of: {', '.join(VARIANTS)}")
    p.add_argument("--jobs", type=int, default=2)
    args = p.parse_args(argv)
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        p.error(f"unknown variant(s): {', '.join(unknown)}")
    with ProcessPoolExecutor(max_workers=max(args.jobs, 1)) as pool:
        rows = list(pool.map(run_variant, names))
    print("| variant | ATE [m] | accuracy | landmarks | closures | merged | s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if r["ate"] is None:
            print(f"| {r['variant']} | failed: {r['status']} | | | | | |")
            continue
        print(f"| {r['variant']} | {r['ate']:.3f} | {r['accuracy']:.3f} | {r['landmarks']:.0f} "
              f"| {r['closures']:.0f} | {r['merged']:.0f} | {r['seconds']:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
