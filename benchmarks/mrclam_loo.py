"""One MRCLAM configuration chosen across logs, by leave-one-out.

For every estimator, a grid of candidate settings (sensor noise the estimator assumes, the
association criterion, mutual exclusion, track confirmation, the outlier gate, the smoother's
revision and final re-association, the robust kernel, the particle filters' particle count and
resampling threshold; for the multi-hypothesis smoother the map search) is run on each of the logs
(MRCLAM dataset 6 robots 1, 2 and 4 by default). Then, for each log in turn, the setting with the
lowest mean rigid-aligned ATE on the *other* logs is chosen and scored on the held-out one: the
leave-one-out table says how a setting chosen without a log does on it. The shipped
configuration (``data/configs/mrclam.toml``) is the setting chosen on all the logs together;
its figures on each log are the "all" rows.

Every run goes through ``comparisons.harness.compare`` with a run configuration, exactly what
``slam-compare run --log LOG --robot R --config FILE`` measures; a stochastic estimator is the
mean over SEEDS. Nothing here names a robot or a dataset inside a setting.

    python benchmarks/mrclam_loo.py --log ../shared/data/mrclam_dataset6 --robots 1 2 4 \\
        --out loo-out [--estimators ekf gtsam fastslam fastslam2] [--workers 2]

``--only KEY=VALUE ...`` runs the candidates with those fields only (``--estimators gtsam --only
hypotheses=true``: the multi-hypothesis smoothers, with and without the map search), and the
choice is then among them.

Output: ``loo-out/runs.jsonl`` (every run), ``loo-out/loo.md`` (the tables) and
``loo-out/chosen.json`` (the setting chosen on all logs, per estimator).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from comparisons.harness import LogSpec, build_log, compare
from estimators import REGISTRY

# The camera's residuals against Vicon have an RMS of 0.122 m and 0.0194 rad (the reader's
# defaults); the estimators see more than the camera (timing, the odometry's yaw bias), so the
# candidates inflate it.
SENSORS = {"x1.5": {"sigma_range": 0.18, "sigma_bearing": 0.03},
           "x2": {"sigma_range": 0.24, "sigma_bearing": 0.04},
           "x2.5": {"sigma_range": 0.30, "sigma_bearing": 0.05}}
SEEDS = (1, 2, 3, 4, 5)
MAP_GATE = 0.12
# Settings every candidate shares: the chi-square gate, no existence counters (the camera misses
# landmarks in view too often for the "-1 whenever expected" rule).
COMMON = {"association": "mahalanobis", "gate_probability": 0.99, "existence_counters": False,
          "assignment": "exclusive"}

# Per estimator: axes of candidate settings (every combination is a candidate).
AXES: dict[str, dict[str, list[Any]]] = {
    "ekf": {"sensor": list(SENSORS), "association": ["mahalanobis", "jcbb"],
            "jcbb_objective": ["pairings", "likelihood"],
            "track_confirmation": [None, [2, 4]], "outlier_probability": [None, 0.9999]},
    "gtsam": {"sensor": list(SENSORS), "association": ["mahalanobis", "jcbb"],
              "jcbb_objective": ["pairings", "likelihood"],
              "track_confirmation": [None, [2, 4]], "robust_kernel": [1.345],
              "revise": [False, True], "reassociate": [False, True],
              "hypotheses": [False, True], "map_search": [False, True]},
    "fastslam": {"sensor": list(SENSORS), "track_confirmation": [None, [2, 4]],
                 "particles": [300, 1000], "resample_threshold": [1.0, 0.5]},
    "fastslam2": {"sensor": list(SENSORS), "track_confirmation": [None, [2, 4]],
                  "particles": [100], "resample_threshold": [1.0, 0.5]},
}

# Candidates beyond the grids' products, per estimator: more particles, run for the grid's best
# region only (FastSLAM: 3 000 at 2 x and 2.5 x the camera noise without confirmation, where
# 1 000 beat 300; FastSLAM 2.0: 300 at its two best settings, then 1 000 and 3 000 at the
# better of them); each costs 10-40 s per seed and log (FastSLAM 2.0 at 3 000: 1.5-2 minutes).
EXTRA: dict[str, list[dict[str, Any]]] = {
    "fastslam": [{"sensor": s, "track_confirmation": None, "particles": 3000,
                  "resample_threshold": t} for s in ("x2", "x2.5") for t in (1.0, 0.5)],
    "fastslam2": [*({"sensor": s, "track_confirmation": None, "particles": 300,
                     "resample_threshold": 0.5} for s in ("x1.5", "x2")),
                  *({"sensor": "x2", "track_confirmation": None, "particles": n,
                     "resample_threshold": 0.5} for n in (1000, 3000))],
}


# The association settings of a multi-hypothesis candidate (``hypotheses = true``): the first is
# the smoother's own, the others its ``hypotheses`` (estimators/gtsam_hypotheses.py). Together
# they are the association axes above, so such a candidate has no association axes of its own;
# it is run with the final re-association (which brings every hypothesis to a fixed point of
# the same model) and without revision.
ASSOCIATION_SETTINGS: list[dict[str, Any]] = [
    {"association": a, **({"jcbb_objective": o} if a == "jcbb" else {}),
     "track_confirmation": c}
    for a, o in (("jcbb", "pairings"), ("jcbb", "likelihood"), ("mahalanobis", None))
    for c in ([2, 4], None)]
MULTI_HYPOTHESIS_FIXED = {"revise": False, "reassociate": True}


def hypotheses_table() -> list[dict[str, Any]]:
    """ASSOCIATION_SETTINGS[1:] as ``hypotheses`` entries relative to the first."""
    own = ASSOCIATION_SETTINGS[0]
    out = []
    for h in ASSOCIATION_SETTINGS[1:]:
        entry = {k: v for k, v in h.items() if own.get(k) != v and v is not None}
        if h.get("track_confirmation") is None:
            entry["track_confirmation"] = "none"
        out.append(entry)
    return out


def candidates(estimator: str) -> list[dict[str, Any]]:
    """Every combination of the estimator's axes, dropping the fields its type does not have."""
    fields = REGISTRY[estimator].params.model_fields
    axes = {k: v for k, v in AXES[estimator].items() if k == "sensor" or k in fields}
    out = []
    for values in itertools.product(*axes.values()):
        setting = dict(zip(axes, values, strict=True))
        if setting.get("map_search") is False:
            del setting["map_search"]
        elif setting.get("map_search") and not setting.get("hypotheses"):
            continue           # the map search only from a multi-hypothesis fixed point
        if setting.get("hypotheses") is False:
            del setting["hypotheses"]
        elif setting.get("hypotheses"):
            setting = {k: v for k, v in setting.items() if k not in ASSOCIATION_SETTINGS[0]}
            setting.update(MULTI_HYPOTHESIS_FIXED)
        if setting.get("association", "jcbb") != "jcbb":
            setting.pop("jcbb_objective", None)   # JCBB's alone: no duplicate runs
        if setting not in out:
            out.append(setting)
    return out + [e for e in EXTRA.get(estimator, []) if e not in out]


def selected(settings: list[dict[str, Any]], only: list[str]) -> list[dict[str, Any]]:
    """The settings whose fields match every ``KEY=VALUE`` of ``only`` (VALUE as JSON: true,
    2.0, "x2"; an absent key reads as false)."""
    wanted = []
    for item in only:
        key, _, text = item.partition("=")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        wanted.append((key, value))
    return [s for s in settings if all(s.get(k, False) == v for k, v in wanted)]


def label(setting: dict[str, Any]) -> str:
    return " ".join(f"{k}={v}" for k, v in setting.items())


def run_config(estimator: str, setting: dict[str, Any]) -> dict[str, Any]:
    own = {k: v for k, v in setting.items() if k not in ("sensor", "hypotheses")}
    if setting.get("hypotheses"):
        own = {**ASSOCIATION_SETTINGS[0], **own, "hypotheses": hypotheses_table()}
    table = {**{k: v for k, v in COMMON.items() if k not in own}, **own,
             "sensor": SENSORS[setting["sensor"]]}
    return {"estimators": {estimator: table}, "metrics": {"map_gate": MAP_GATE}}


def one_run(job: tuple[str, int, str, dict[str, Any], bool]) -> dict[str, Any]:
    folder, robot, estimator, setting, oracle = job
    log = build_log(LogSpec(path=folder, robot=robot), seed=0)
    stochastic = REGISTRY[estimator].stochastic
    t0 = time.perf_counter()
    result = compare(log, [estimator], run_config(estimator, setting), seed=SEEDS[0],
                     seeds=len(SEEDS) if stochastic else 1, oracle=oracle, progress=False)
    m = result.metrics[estimator]
    return {"robot": robot, "estimator": estimator, "setting": setting, "label": label(setting),
            "oracle": oracle, "status": m.get("status"), "ate": m.get("ate_rmse"),
            "ate_ci95": m.get("ate_rmse_ci95"), "accuracy": m.get("association_accuracy"),
            "landmarks": m.get("landmarks"), "map_gospa": m.get("map_gospa"),
            "seconds": time.perf_counter() - t0}


def _mean(values: list[float | None]) -> float:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return sum(vals) / len(vals) if len(vals) == len(values) and vals else math.inf


def choose(rows: list[dict[str, Any]], estimator: str, robots: list[int]) -> dict[str, Any]:
    """The setting of lowest mean ATE over ``robots`` (ties: higher mean accuracy)."""
    by_label: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        if r["estimator"] == estimator and not r["oracle"] and r["robot"] in robots:
            by_label.setdefault(r["label"], []).append(r)
    scored = [(_mean([r["ate"] for r in rs]), -_mean([r["accuracy"] for r in rs]), lab)
              for lab, rs in by_label.items() if len(rs) == len(robots)]
    return by_label[min(scored)[2]][0]["setting"]


def find(rows: list[dict[str, Any]], estimator: str, robot: int, setting: dict[str, Any],
         oracle: bool = False) -> dict[str, Any]:
    return next(r for r in rows if r["estimator"] == estimator and r["robot"] == robot
                and r["label"] == label(setting) and r["oracle"] == oracle)


def fmt(v: float | None, digits: int = 3) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def tables(rows: list[dict[str, Any]], estimators: list[str], robots: list[int]) -> str:
    lines = ["## Leave-one-out: chosen on the other logs, scored on the held-out one", "",
             "| estimator | held out | chosen setting | ATE [m] | assoc. accuracy | landmarks |",
             "|---|---|---|---|---|---|"]
    for e in estimators:
        for r in robots:
            setting = choose(rows, e, [x for x in robots if x != r])
            row = find(rows, e, r, setting)
            lines.append(f"| {e} | robot {r} | {label(setting)} | {fmt(row['ate'])} | "
                         f"{fmt(row['accuracy'])} | {row['landmarks']} |")
    lines += ["", "## Chosen on all logs (the shipped configuration)", "",
              "| estimator | setting | " + " | ".join(f"robot {r} ATE / accuracy" for r in robots)
              + " |", "|---|---|" + "---|" * len(robots)]
    for e in estimators:
        setting = choose(rows, e, robots)
        cells = [f"{fmt(find(rows, e, r, setting)['ate'])} / "
                 f"{fmt(find(rows, e, r, setting)['accuracy'])}" for r in robots]
        lines.append(f"| {e} | {label(setting)} | " + " | ".join(cells) + " |")
    dr = [r for r in rows if r["estimator"] == "deadreckoning"]
    if dr:
        lines += ["", "Dead reckoning: " + ", ".join(f"robot {r['robot']} {fmt(r['ate'])} m"
                                                     for r in dr)]
    oracle = [r for r in rows if r["oracle"]]
    if oracle:
        lines += ["", "GTSAM with the true associations (chosen setting): " + ", ".join(
            f"robot {r['robot']} {fmt(r['ate'])} m" for r in oracle)]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--log", default="../shared/data/mrclam_dataset6")
    p.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--estimators", nargs="+", default=["ekf", "gtsam", "fastslam", "fastslam2"])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("loo-out"))
    p.add_argument("--only", nargs="+", default=[], metavar="KEY=VALUE",
                   help="run only the candidates with these fields (e.g. hypotheses=true): "
                   "the choice is then among them")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    estimators = [e for e in args.estimators if e in REGISTRY]
    jobs = [(args.log, r, e, s, False) for e in estimators
            for s in selected(candidates(e), args.only) for r in args.robots]
    jobs += [(args.log, r, "deadreckoning", {"sensor": "x2"}, False) for r in args.robots]
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool, open(args.out / "runs.jsonl", "w") as f:
        for i, row in enumerate(pool.map(one_run, jobs), 1):
            rows.append(row)
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(f"[{i}/{len(jobs)} {time.perf_counter() - t0:6.0f} s] robot {row['robot']} "
                  f"{row['estimator']:>9} {row['label']}: ATE {fmt(row['ate'])} "
                  f"acc {fmt(row['accuracy'])}", file=sys.stderr)
    if "gtsam" in estimators:
        setting = choose(rows, "gtsam", args.robots)
        oracle_jobs = [(args.log, r, "gtsam", setting, True) for r in args.robots]
        with ProcessPoolExecutor(args.workers) as pool:
            rows += list(pool.map(one_run, oracle_jobs))
    chosen = {e: run_config(e, choose(rows, e, args.robots)) for e in estimators}
    (args.out / "chosen.json").write_text(json.dumps(chosen, indent=2) + "\n")
    text = tables(rows, estimators, args.robots)
    (args.out / "loo.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
