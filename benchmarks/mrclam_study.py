"""MRCLAM parameter study: which generic settings make the estimators hold up on a real log.

Every run goes through ``comparisons.harness.compare`` with a ``RunConfig``, i.e. exactly what
``slam-compare run --log LOG --config FILE --seed S [--oracle] [--particles N]`` would measure.

Factors (groups, run with ``--groups``; default all):

    sensor     sensor sigmas x association rule x existence counters, own association
               (EKF, FastSLAM 25; GTSAM on a subset because a run takes ~15-25 s)
    gate       gate probability / min-likelihood rule at the plain-std sigmas
    particles  FastSLAM 25 / 100 / 300 particles, own association and oracle
    huber      GTSAM robust kernel None / 1.345 / 2.0, own association and oracle
    inflation  the plain-std sigmas inflated by 1 / 1.25 / 1.5 / 2 / 2.5 (Mahalanobis gate)
    resampling FastSLAM resampling threshold (every step vs N_eff / N < 0.5), 25 / 100 particles
    motion     the odometry's yaw noise constants scaled by 1 / 1.5 / 2 (the odometry overstates
               the yaw rate by 7-14 %: a bias the fitted noise only partly covers)
    fastslam_final  FastSLAM with the shipped configuration at 25 / 100 / 300 / 3000 particles
    tuned      around the recommended setting (plain x2.5): FastSLAM particles and resampling,
               GTSAM Huber kernel, yaw noise x1.5
    oracle     sensor sigmas with the true associations (every estimator)
    final      the log's default constants against the recommended configuration
               (data/configs/mrclam.toml), every estimator, own association and oracle

Sensor variants (explicit [sensor] overrides, so that the study does not depend on the reader's
defaults): "robust" 1.4826 MAD of the residuals against Vicon (0.08 m, 0.011 rad), "plain" the
plain std (0.122 m, 0.0194 rad), "mid" in between (0.10 m, 0.015 rad), "wide" the top of the
range quoted against Vicon (0.17 m, 0.03 rad). "log" uses the log's own constants.

The map gate of the metrics is fixed at MAP_GATE (0.12 m) in every row so that the map columns
do not move when the sensor sigmas (and with them the default 1.5-sigma gate) change.

FastSLAM runs use SEEDS (mean over seeds, ATE spread as min-max); EKF-SLAM and GTSAM draw no
random numbers, so one seed each. Output: a Markdown table per group and every raw row as JSON
lines in ``--out``.

    python benchmarks/mrclam_study.py --log ../shared/data/mrclam_dataset6 --out study-out
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from comparisons.config import RunConfig, load_config, parse_config  # noqa: E402
from comparisons.harness import compare  # noqa: E402
from comparisons.logs import read_log  # noqa: E402
from comparisons.metrics.association import majority_labels, primary_estimates  # noqa: E402
from estimators import EstimatorParams  # noqa: E402

DEFAULT_LOG = ROOT.parent / "shared" / "data" / "mrclam_dataset6"
RECOMMENDED = ROOT / "data" / "configs" / "mrclam.toml"
MAP_GATE = 0.12
SEEDS = (1, 2, 3)
SENSORS: dict[str, dict[str, float]] = {
    "log": {},
    "robust": {"sigma_range": 0.08, "sigma_bearing": 0.011},
    "mid": {"sigma_range": 0.10, "sigma_bearing": 0.015},
    "plain": {"sigma_range": 0.122, "sigma_bearing": 0.0194},
    "wide": {"sigma_range": 0.17, "sigma_bearing": 0.03},
    **{f"plain x{f:g}": {"sigma_range": 0.122 * f, "sigma_bearing": 0.0194 * f}
       for f in (1.25, 1.5, 2.0, 2.5)},
}
KEYS = ("ate_rmse", "ate_rmse_online", "association_accuracy", "wrong_merges", "landmarks",
        "spurious", "duplicates", "missed", "map_rmse", "ms_per_step")


@dataclass(frozen=True)
class Experiment:
    group: str
    label: str
    estimator: str
    oracle: bool = False
    particles: int | None = None
    sensor: str = "log"
    params: dict[str, Any] = field(default_factory=dict)
    config_file: str | None = None
    motion_scale: float = 1.0  # scales the log's yaw noise constants (k_turn, k_yaw_per_travel)

    def config(self) -> RunConfig:
        if self.config_file is not None:
            return load_config(self.config_file)
        motion = {}
        if self.motion_scale != 1.0:
            m = _LOG.motion
            motion = {"k_turn": m.k_turn * self.motion_scale,
                      "k_yaw_per_travel": m.k_yaw_per_travel * self.motion_scale,
                      "s_theta": m.s_theta * self.motion_scale}
        common = set(EstimatorParams.config_fields())
        shared = {k: v for k, v in self.params.items() if k in common}
        own = {k: v for k, v in self.params.items() if k not in common}
        return parse_config({"params": shared, "sensor": dict(SENSORS[self.sensor]),
                             "motion": motion, "metrics": {"map_gate": MAP_GATE},
                             "estimators": {self.estimator: own} if own else {}},
                            f"study:{self.label}")

    def seeds(self) -> tuple[int, ...]:
        return SEEDS if self.estimator == "fastslam" else SEEDS[:1]


def assoc_variants() -> dict[str, dict[str, Any]]:
    """Association rule variants: the likelihood threshold as the density on the p contour of Q
    (EstimatorParams' rule, p = 0.99 by default) and the chi-square gate of probability p."""
    return {"lik.99": {"association": "likelihood"},
            "mah.99": {"association": "mahalanobis", "gate_probability": 0.99},
            "mah.999": {"association": "mahalanobis", "gate_probability": 0.999}}


def min_likelihood_for(sensor: str, probability: float) -> float:
    s = SENSORS[sensor]
    return (1.0 - probability) / (2.0 * math.pi * s["sigma_range"] * s["sigma_bearing"])


def experiments(groups: Iterable[str]) -> list[Experiment]:
    out: list[Experiment] = []
    groups = set(groups)
    if "sensor" in groups:
        for sensor in ("robust", "mid", "plain", "wide"):
            for aname, a in assoc_variants().items():
                for counters in (True, False):
                    for est in ("ekf", "fastslam", "gtsam"):
                        if est == "gtsam" and (sensor == "mid" or aname == "mah.999"):
                            continue  # bounded: GTSAM's own association costs ~20 s per run
                        out.append(Experiment("sensor", f"{sensor} {aname} counters="
                                              f"{'on' if counters else 'off'}", est, sensor=sensor,
                                              params={**a, "existence_counters": counters}))
    if "gate" in groups:
        for sensor in ("plain", "wide"):
            for p in (0.9, 0.99, 0.999, 0.9999):
                for counters in (True, False):
                    for est in ("ekf", "fastslam"):
                        c = "on" if counters else "off"
                        out.append(Experiment("gate", f"{sensor} mah p={p} counters={c}", est,
                                              sensor=sensor,
                                              params={"association": "mahalanobis",
                                                      "gate_probability": p,
                                                      "existence_counters": counters}))
                        out.append(Experiment("gate", f"{sensor} lik p={p} counters={c}", est,
                                              sensor=sensor,
                                              params={"association": "likelihood",
                                                      "min_likelihood": min_likelihood_for(sensor, p),
                                                      "existence_counters": counters}))
            # the lecture's fixed threshold, whatever the noise
            out.append(Experiment("gate", f"{sensor} lik lecture 0.001 counters=off", "fastslam",
                                  sensor=sensor, params={"association": "likelihood",
                                                         "min_likelihood": 0.001,
                                                         "existence_counters": False}))
    if "particles" in groups:
        for sensor in ("robust", "plain"):
            for n in (25, 100, 300):
                for oracle in (False, True):
                    out.append(Experiment("particles", f"{sensor} mah.99 counters=off N={n}",
                                          "fastslam", oracle=oracle, particles=n, sensor=sensor,
                                          params={"association": "mahalanobis",
                                                  "existence_counters": False}))
    if "huber" in groups:
        for sensor in ("robust", "plain"):
            for k in (None, 1.345, 2.0):
                for oracle in (False, True):
                    params: dict[str, Any] = {"association": "mahalanobis",
                                              "existence_counters": False}
                    if k is not None:
                        params["robust_kernel"] = k
                    out.append(Experiment("huber", f"{sensor} mah.99 counters=off huber={k}",
                                          "gtsam", oracle=oracle, sensor=sensor, params=params))
    if "inflation" in groups:
        for sensor in ("plain", "plain x1.25", "plain x1.5", "plain x2", "plain x2.5"):
            for gp in (0.99, 0.999):
                for est in ("ekf", "fastslam", "gtsam"):
                    for oracle in (False, True):
                        if oracle and gp != 0.99:
                            continue
                        out.append(Experiment(
                            "inflation", f"{sensor} mah p={gp} counters=off", est, oracle=oracle,
                            sensor=sensor, params={"association": "mahalanobis",
                                                   "gate_probability": gp,
                                                   "existence_counters": False}))
    if "resampling" in groups:
        for sensor in ("plain", "plain x1.5"):
            for gp in (0.99, 0.999):
                for n in (25, 100):
                    for thr in (1.0, 0.5):
                        for oracle in (False, True):
                            if oracle and gp != 0.99:
                                continue
                            out.append(Experiment(
                                "resampling", f"{sensor} mah p={gp} counters=off N={n} "
                                f"resample below N_eff/N={thr}", "fastslam", oracle=oracle,
                                particles=n, sensor=sensor,
                                params={"association": "mahalanobis", "gate_probability": gp,
                                        "existence_counters": False, "resample_threshold": thr}))
    if "motion" in groups:
        for scale in (1.0, 1.5, 2.0):
            for est in ("ekf", "fastslam", "gtsam"):
                for oracle in (False, True):
                    out.append(Experiment(
                        "motion", f"plain x1.5 mah.99 counters=off yaw noise x{scale}", est,
                        oracle=oracle, sensor="plain x1.5", motion_scale=scale,
                        params={"association": "mahalanobis", "existence_counters": False}))
    if "tuned" in groups:  # around the recommended setting: plain x2.5, Mahalanobis 0.99, no counters
        base = {"association": "mahalanobis", "gate_probability": 0.99,
                "existence_counters": False}
        for n in (25, 100, 300):
            for thr in (1.0, 0.5):
                for oracle in (False, True):
                    if oracle and thr != 1.0:
                        continue
                    out.append(Experiment("tuned", f"plain x2.5 N={n} resample below "
                                          f"N_eff/N={thr}", "fastslam", oracle=oracle,
                                          particles=n, sensor="plain x2.5",
                                          params={**base, "resample_threshold": thr}))
        for k in (1.345, 2.0):
            for oracle in (False, True):
                out.append(Experiment("tuned", f"plain x2.5 huber={k}", "gtsam", oracle=oracle,
                                      sensor="plain x2.5", params={**base, "robust_kernel": k}))
        for est in ("ekf", "fastslam", "gtsam"):
            out.append(Experiment("tuned", "plain x2.5 yaw noise x1.5", est, sensor="plain x2.5",
                                  motion_scale=1.5, params=base))
    if "fastslam_final" in groups:  # the shipped configuration at four particle counts
        for n in (25, 100, 300, 3000):
            for oracle in (False, True):
                out.append(Experiment("fastslam_final", f"data/configs/mrclam.toml N={n}",
                                      "fastslam", oracle=oracle, particles=n,
                                      config_file=str(RECOMMENDED)))
    if "oracle" in groups:
        for sensor in ("robust", "mid", "plain", "wide"):
            for est in ("ekf", "fastslam", "gtsam"):
                out.append(Experiment("oracle", f"{sensor}", est, oracle=True, sensor=sensor))
    if "final" in groups:
        for est in ("deadreckoning", "ekf", "fastslam", "gtsam"):
            for oracle in (False, True):
                if est == "deadreckoning" and oracle:
                    continue
                out.append(Experiment("final", "log defaults", est, oracle=oracle,
                                      params={}))
                out.append(Experiment("final", "data/configs/mrclam.toml", est, oracle=oracle,
                                      config_file=str(RECOMMENDED)))
    return out


_LOG = None


def _init(log_path: str) -> None:
    global _LOG
    _LOG = read_log(log_path)


def run_one(exp: Experiment, seed: int) -> dict[str, Any]:
    t = time.perf_counter()
    cfg = exp.config()
    if exp.config_file is None and not exp.params and exp.group == "final":
        cfg = RunConfig()  # the log's constants and the CLI's defaults, untouched
    kw = {} if exp.particles is None else {"particles": exp.particles}
    res = compare(_LOG, [exp.estimator], cfg, seed, oracle=exp.oracle, progress=False, seeds=1,
                  **kw)
    m = res.metrics[exp.estimator]
    row = {"group": exp.group, "label": exp.label, "estimator": exp.estimator,
           "oracle": exp.oracle, "seed": seed, "status": m["status"],
           "wall_s": time.perf_counter() - t}
    row.update({k: m.get(k) for k in KEYS})  # null where undefined (dead reckoning, oracle)
    row["assoc_strict"] = strict_accuracy(res.traces[exp.estimator].final.associations,
                                          _LOG.truth_ids)
    return row


def strict_accuracy(assoc: np.ndarray, truth: np.ndarray) -> float | None:
    """Share of the landmark observations associated with their true landmark's primary
    estimate *and* that estimate labelled with that true landmark: the rule of
    ``association_accuracy`` restricted to landmark observations (the metric also scores
    clutter; on MRCLAM, which has none, the two are equal)."""
    assoc, truth = np.asarray(assoc, dtype=int), np.asarray(truth, dtype=int)
    known = truth >= 0
    if not known.any() or not (assoc >= 0).any():
        return None
    a, t = assoc[known], truth[known]
    labels, primary = majority_labels(a, t), primary_estimates(a, t)
    ok = [ai >= 0 and primary.get(int(ti)) == ai and labels.get(int(ai)) == ti
          for ai, ti in zip(a.tolist(), t.tolist(), strict=True)]
    return float(np.mean(ok))


def _mean(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r.get(key) for r in rows if r.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def summarise(rows: list[dict[str, Any]]) -> str:
    """One Markdown table per group: means over seeds, ATE as mean [min-max] for several."""
    lines: list[str] = []
    by_group: dict[str, dict[tuple, list[dict]]] = {}
    for r in rows:
        by_group.setdefault(r["group"], {}).setdefault(
            (r["label"], r["estimator"], r["oracle"]), []).append(r)
    head = ("| setting | estimator | assoc | seeds | ATE [m] | ATE online [m] | assoc acc | "
            "strict acc | wrong merges | lm | spur | dup | missed | map RMSE [m] | ms/step |")
    for group, table in by_group.items():
        lines += [f"\n### {group}\n", head, "|" + "---|" * 15]
        for (label, est, oracle), rs in table.items():
            def f(key: str, fmt: str = ".3f", rs: list = rs) -> str:
                v = _mean(rs, key)
                return "-" if v is None else format(v, fmt)
            ate = f("ate_rmse")
            if len(rs) > 1:
                a = [r["ate_rmse"] for r in rs if r["ate_rmse"] is not None]
                ate += f" [{min(a):.2f}-{max(a):.2f}]"
            bad = [r["status"] for r in rs if r["status"] != "ok"]
            lines.append(f"| {label}{' (' + bad[0][:40] + ')' if bad else ''} | {est} | "
                         f"{'oracle' if oracle else 'own'} | {len(rs)} | {ate} | "
                         f"{f('ate_rmse_online')} | {f('association_accuracy', '.2f')} | "
                         f"{f('assoc_strict', '.2f')} | {f('wrong_merges', '.0f')} | "
                         f"{f('landmarks', '.1f')} | {f('spurious', '.1f')} | "
                         f"{f('duplicates', '.1f')} | {f('missed', '.1f')} | {f('map_rmse')} | "
                         f"{f('ms_per_step', '.1f')} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--log", type=Path, default=DEFAULT_LOG)
    p.add_argument("--out", type=Path, default=Path("mrclam-study-out"))
    p.add_argument("--groups", default="sensor,gate,particles,huber,inflation,tuned,oracle,"
                   "fastslam_final,final")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--seeds", type=int, default=3, help="FastSLAM seeds (1..N)")
    args = p.parse_args(argv)
    global SEEDS
    SEEDS = tuple(range(1, args.seeds + 1))
    groups = [g.strip() for g in args.groups.split(",") if g.strip()]
    exps = experiments(groups)
    tasks = [(e, s) for e in exps for s in e.seeds()]
    # GTSAM runs first so that the long ones do not trail at the end of the pool
    tasks.sort(key=lambda t: (t[0].estimator != "gtsam", t[0].oracle))
    args.out.mkdir(parents=True, exist_ok=True)
    raw = args.out / f"rows_{'_'.join(groups)}.jsonl"
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs, initializer=_init, initargs=(str(args.log),)) as pool, \
            raw.open("w") as fh:
        futures = [pool.submit(run_one, e, s) for e, s in tasks]
        for i, fut in enumerate(futures):
            row = {"index": exps.index(tasks[i][0]), **fut.result()}
            rows.append(row)
            fh.write(json.dumps(row) + "\n")
            fh.flush()
            print(f"[{i + 1}/{len(tasks)} {time.perf_counter() - t0:.0f}s] {row['group']} "
                  f"{row['label']} {row['estimator']} oracle={row['oracle']} seed={row['seed']}: "
                  f"ATE {row['ate_rmse']}, assoc {row['association_accuracy']}", file=sys.stderr)
    text = summarise(sorted(rows, key=lambda r: r["index"]))  # back in the experiments' order
    table = args.out / f"table_{'_'.join(groups)}.md"
    table.write_text(f"# MRCLAM study ({args.log.name})\n\nMap gate {MAP_GATE} m, except the "
                     "'log defaults' rows (the CLI's default, 1.5 x the log's sigma_range) and "
                     "configuration files (their own [metrics] map_gate).\n"
                     "strict acc: association_accuracy over the landmark observations only.\n"
                     f"{text}")
    print(text)
    print(f"wrote {table} and {raw}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
