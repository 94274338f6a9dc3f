"""Search or model? The GTSAM smoother's own association against the true one on the same log,
each scored by the smoother's own objective (a measurement, not a test).

For each log the smoother (``--config``, default data/configs/mrclam.toml) runs twice through
``comparisons.runner.run_estimator``, as ``slam-compare run`` runs it: with its own association
and with the true one (``--oracle``). Each run ends at a fixed point of the same model, the batch
Levenberg-Marquardt optimum of its own factor graph. Per run the table gives:

* ATE (rigid-aligned, m) and association accuracy, as in ``metrics.json``;
* the landmarks its association uses, its observation factors and the observations it left
  without a factor (dropped: displaced, refused as outliers, jointly incompatible, or, in the
  oracle run, without a true landmark; those at zero range, which no run can use, are not
  counted);
* its objective: GTSAM's graph error at the optimum (0.5 sum of squared whitened residuals,
  the robust kernel's loss where there is one), and the objective with each dropped observation
  charged as a false detection (:func:`estimators.map_objective.clutter_charge`); a landmark is
  charged nothing here, which favours the larger map of the own association;
* J, the penalised objective (``estimators/map_objective.py``), which also charges ln N per
  landmark and the detection events' negative log-likelihood (``info["hypothesis_objectives"]``
  of the hypothesis the run keeps, before any map search; "-" for a configuration without
  ``hypotheses``), and J after the map search (``map_search``; "-" without it);
* the heading error at the steps with observations (RMS, after the rigid alignment of the ATE):
  the error that moves an observation's predicted bearing;
* the accuracy of one nearest-neighbour pass from the run's own fixed point: every
  observation given the landmark of its final map nearest in Mahalanobis distance (S = Q, the
  sensor noise the smoother assumes; no gate, no exclusion: the shared rule
  estimators.association.choose_landmark) seen from its step's smoothed pose, scored as the
  association accuracy is (comparisons.metrics.association). The "truth" row makes the same
  pass from the true poses and map.

A fixed point whose nearest-neighbour pass scores about its own accuracy supports its own
association (it is self-consistent); a true association whose penalised objective is lower than
the own one's says that the model prefers the truth, and that the own association is a failure
of search, not of the model.

    PYTHONPATH=. python benchmarks/association_objective.py [--mrclam ../shared/data/mrclam_dataset6]
        [--robots 1 2 4] [--config data/configs/mrclam.toml] [--seed 1]

(from the repository root; the smoother draws no random numbers, so one seed is the run).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from comparisons.config import build_params, load_config  # noqa: E402
from comparisons.harness import stream_rng  # noqa: E402
from comparisons.logs import read_log  # noqa: E402
from comparisons.logs.log import Log, true_centre_poses  # noqa: E402
from comparisons.metrics.association import association_scores  # noqa: E402
from comparisons.metrics.evaluate import evaluate, trajectory_alignment  # noqa: E402
from comparisons.runner import run_estimator  # noqa: E402
from estimators.association import NEW_LANDMARK, choose_landmark  # noqa: E402
from estimators.gtsam_smoother import degenerate_observations  # noqa: E402
from estimators.map_objective import (  # noqa: E402
    association_counts,
    clutter_charge,
    measurement_volume,
)
from estimators.models.angles import wrap_angle  # noqa: E402
from estimators.models.measurement import (  # noqa: E402
    expected_measurement,
    gaussian_log_likelihood,
    mahalanobis_squared,
    measurement_residual,
)
from estimators.params import EstimatorParams  # noqa: E402

ESTIMATOR = "gtsam"


def heading_rms_at_observations(log: Log, trajectory: np.ndarray) -> float:
    """RMS heading error (rad) of ``trajectory`` (T, 3) robot-centre poses over the steps with
    observations, after the rigid alignment of the ATE (the same rotation); NaN without a true
    heading at those steps."""
    tf = trajectory_alignment(log, trajectory)
    if tf is None or log.truth_heading is None:
        return math.nan
    steps = np.unique(log.obs_step)
    e = wrap_angle(trajectory[steps, 2] + tf.angle - log.truth_heading[steps])
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e))) if len(e) else math.nan


def nearest_pass_accuracy(log: Log, params: EstimatorParams, poses: np.ndarray,
                          landmarks: np.ndarray, landmark_ids: np.ndarray) -> float | None:
    """The accuracy of one nearest-neighbour pass (module docstring) from robot-centre poses
    (T, 3) and a map (L, 2) with ids (L,); None when nothing is associated (no map)."""
    if not len(landmark_ids):
        return None
    z_hat = expected_measurement(poses[log.obs_step][:, None, :], landmarks[None],
                                 params.sensor.offset)                       # (N, L, 2)
    nu = measurement_residual(log.obs_z[:, None, :], z_hat)
    Q = params.sensor.Q
    pick = choose_landmark(gaussian_log_likelihood(nu, Q), mahalanobis_squared(nu, Q),
                           "mahalanobis", params.min_likelihood, math.inf)
    ids = np.where(pick == NEW_LANDMARK, -1, np.asarray(landmark_ids)[np.maximum(pick, 0)])
    ids[~np.all(np.isfinite(poses[log.obs_step]), axis=1)] = -1
    return association_scores(ids, log.truth_ids, landmark_ids)["association_accuracy"]


def true_pass_accuracy(log: Log, params: EstimatorParams) -> float | None:
    """:func:`nearest_pass_accuracy` from the true poses and map."""
    return nearest_pass_accuracy(log, params, true_centre_poses(log), log.landmarks,
                                 log.landmark_ids)


def fixed_point(log: Log, params: EstimatorParams, oracle: bool, seed: int = 1
                ) -> dict[str, Any]:
    """One run of the smoother and its row of the table (module docstring)."""
    trace = run_estimator(log, ESTIMATOR, params, stream_rng(seed, ESTIMATOR), oracle=oracle)
    final = trace.final
    if final.status != "ok" or final.trajectory is None:
        return {"run": "oracle" if oracle else "own", "status": final.status}
    m = evaluate(log, trace)
    assoc = final.associations if final.associations is not None else trace.associations
    usable = ~degenerate_observations(log.obs_z, params.sensor.sigma_range)
    dropped, landmarks = association_counts(assoc, usable)
    error = float(final.info["batch_error_after"])
    clutter = clutter_charge(dropped, log.num_steps,
                             measurement_volume(params.sensor, log.obs_z[usable]), params.sensor)
    info = final.info
    kept = info.get("hypothesis")
    objectives = info.get("hypothesis_objectives") or []
    J = objectives[kept] if kept is not None and kept < len(objectives) else None
    searched = (info.get("map_search") or {}).get("objective_after")
    return {
        "run": "oracle" if oracle else "own", "status": final.status,
        "ate": m["ate_rmse"], "accuracy": m["association_accuracy"],
        "landmarks": landmarks,
        "observation_factors": int(np.count_nonzero(assoc >= 0)), "dropped": dropped,
        "objective": error, "penalised": error + clutter, "J": J,
        "J_searched": searched,
        "heading_rms": heading_rms_at_observations(log, final.trajectory),
        "nearest_pass": nearest_pass_accuracy(log, params, final.trajectory, final.landmarks,
                                              final.landmark_ids),
    }


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def markdown(rows: list[dict[str, Any]]) -> str:
    """Rows of :func:`fixed_point` (plus a "truth" row with only ``nearest_pass``) as Markdown."""
    out = ["| log | association | ATE [m] | accuracy | landmarks | obs factors | dropped | "
           "objective | penalised | J | J after the map search | heading RMS at obs [rad] | "
           "nearest-neighbour pass |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.get("status", "ok") != "ok":
            out.append(f"| {r['log']} | {r['run']} | failed: {r['status']} |"
                       + " |" * 10)
            continue
        out.append(
            f"| {r['log']} | {r['run']} | {_fmt(r.get('ate'), '.3f')} | "
            f"{_fmt(r.get('accuracy'), '.3f')} | {_fmt(r.get('landmarks'), 'd')} | "
            f"{_fmt(r.get('observation_factors'), 'd')} | {_fmt(r.get('dropped'), 'd')} | "
            f"{_fmt(r.get('objective'), '.1f')} | {_fmt(r.get('penalised'), '.1f')} | "
            f"{_fmt(r.get('J'), '.1f')} | {_fmt(r.get('J_searched'), '.1f')} | "
            f"{_fmt(r.get('heading_rms'), '.4f')} | {_fmt(r.get('nearest_pass'), '.3f')} |")
    return "\n".join(out)


def main() -> None:
    """The command line (module docstring)."""
    ap = argparse.ArgumentParser(description="the smoother's own association against the true "
                                 "one, by its own objective")
    ap.add_argument("--mrclam", type=Path, default=Path("../shared/data/mrclam_dataset6"),
                    help="MRCLAM dataset folder")
    ap.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--config", type=Path, default=ROOT / "data" / "configs" / "mrclam.toml")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    cfg = load_config(args.config)
    rows: list[dict[str, Any]] = []
    for robot in args.robots:
        log = read_log(str(args.mrclam), robot=robot)
        params = build_params(log, cfg, ESTIMATOR)
        name = f"robot {robot}"
        rows.append({"log": name, "run": "truth",
                     "nearest_pass": true_pass_accuracy(log, params)})
        for oracle in (True, False):
            rows.append({"log": name, **fixed_point(log, params, oracle, args.seed)})
            print(f"{name}: {rows[-1]['run']} done", file=sys.stderr, flush=True)
    print(markdown(rows))


if __name__ == "__main__":
    main()
