"""Self-calibration on the simulator: recovery of injected calibration errors.

On ``arena_calibration`` (travel x1.05, range x1.03 + 40 mm, bearing +2 deg; sensor 20 mm /
1 deg) and on the same scenario without the errors, scenario seeds 1-5, with the calibration
``--calibrate`` (default: travel_scale, range_scale, range_offset, bearing_offset):

* EKF-SLAM with its own association and with the true associations (oracle), the GTSAM
  smoother (iSAM2 online, batch at the end) with its own association, and the calibrated GTSAM
  batch (``estimators/gtsam_calibration.py``) with the true associations;
* each estimated parameter against the truth: the error, in sigmas and relative (the offsets:
  the range offset relative to the log's median range, the bearing offset in degrees);
* ATE (rigid alignment) against the same estimator given the true calibration (the log with the
  calibration removed: controls a(u, c), observations h_c^-1) and without calibration.

    python benchmarks/calibration_study.py [--seeds 5] [--scenario arena_calibration]
        [--calibrate NAMES] [--nominal NAMES] [--no-ekf] [--no-gtsam]

Measured (seeds 1-5; "ratio" = ATE / ATE given the true calibration, ATE in mm):

* all four free (travel x1.05, range x1.03 + 40 mm, bearing +2 deg injected): every estimate
  within 3 sigma and 1 % (0.2 deg) for EKF-SLAM (own and oracle associations) and the batch;
  sigmas 0.3 % (scales), 1.1 mm, 0.03 deg. Ratio: batch 1.15-1.48 (ATE 2.5-3.4), EKF-SLAM
  2.3-7.2 (7-22): with both length scales free the world scale is seen only through the turn,
  its 0.3 % sigma is 3-6 mm over the arena, and the filter keeps the path it estimated before
  the calibration settled. Without injected errors: estimates within 0.25 % of nominal; batch
  ATE 0.96-1.11 x, EKF-SLAM 2-4 x the uncalibrated run's.
* the GTSAM smoother with its own association, all four free: every estimate within 3 sigma
  and 1 % (0.2 deg) on every seed (at most 2.2 sigma, 0.37 %, 0.07 deg), sigmas as the batch's;
  ATE 2.6-3.5 mm, ratio 1.13-1.50 (the oracle batch 1.15-1.48), association accuracy
  0.977-0.987, 6-7 landmarks with at most one spurious (clutter), where the uncalibrated
  smoother loses the map (ATE 440-514 mm, accuracy 0.12-0.13, 8-12 spurious). Without
  injected errors: estimates within 0.28 % of nominal (0.05 deg, 1.1 mm), ATE 0.99-1.18 x the
  uncalibrated run's.
* travel_scale, range_offset, bearing_offset free, range scale not injected (the odometry as
  the metric reference): estimates within 1 % (0.2 deg), within 3 sigma except seed 4's bearing
  offset (3.1-3.6 sigma, 0.11-0.13 deg off); ratio: batch 0.91-1.17, EKF-SLAM 1.35-2.4.
  Without injected errors: batch 0.96-1.08 x, EKF-SLAM 1.17-1.65 x the uncalibrated run's.

``--nominal range_scale`` removes that injected error (the odometry-as-reference case, where
the world scale is fixed by the odometry rather than only through the turn).
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

from comparisons.harness import score
from comparisons.metrics.trajectory import ate
from comparisons.runner import run_estimator
from comparisons.simulator import load_scenario, simulate_seeded
from estimators import params_class
from estimators.calibration import Calibration
from estimators.gtsam_calibration import smooth_with_calibration

DEFAULT_SET = "travel_scale,range_scale,range_offset,bearing_offset"


def truth_vector(log, names):
    truth = log.info.get("calibration_truth") or {}
    calib = Calibration.build(names, log.motion, log.sensor)
    return calib, np.array([truth.get(n, v) for n, v in zip(calib.names, calib.prior_mean,
                                                            strict=True)])


def corrected_log(log, names):
    """The log with its true calibration removed (what the nominal model expects)."""
    truth = log.info.get("calibration_truth") or {}
    all_names = tuple(truth)
    if not all_names:
        return log
    calib = Calibration(all_names, np.zeros(len(all_names)), np.ones(len(all_names)),
                        log.motion, log.sensor)
    c = np.array([truth[n] for n in calib.names])
    return dataclasses.replace(log, controls=calib.true_controls(log.controls, c),
                               obs_z=calib.true_observations(log.obs_z, c))


def errors(report, calib, c_true, median_range):
    out = {}
    for i, n in enumerate(calib.names):
        est, sig = report[n]["estimate"], report[n]["sigma"]
        err = est - c_true[i]
        if n == "bearing_offset":
            rel, unit = math.degrees(err), "deg"
        elif n == "range_offset":
            rel, unit = 100 * err / median_range, "% of median range"
        else:
            rel, unit = 100 * err / c_true[i], "%"
        out[n] = (est, sig, err / sig, rel, unit)
    return out


def estimator(name, log, names, oracle):
    """A registered estimator (ekf, gtsam) with ``calibrate = names``: metrics and report."""
    p = params_class(name).from_log(log, calibrate=names)
    tr = run_estimator(log, name, p, np.random.default_rng(0), oracle=oracle)
    m = score(log, tr)
    return m, tr.final.info.get("calibration")


def gtsam_batch(log, names):
    calib = Calibration.build(names, log.motion, log.sensor) if names else None
    r = smooth_with_calibration(log, calib, log.start_pose, log.start_cov, log.truth_ids)
    return ate(log.truth_point_of(r.poses), log.truth_xy), r.calibration


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--scenario", default="arena_calibration")
    ap.add_argument("--calibrate", default=DEFAULT_SET)
    ap.add_argument("--no-gtsam", action="store_true")
    ap.add_argument("--no-ekf", action="store_true")
    ap.add_argument("--nominal", default="",
                    help="comma-separated injected parameters to set to nominal instead")
    args = ap.parse_args()
    names = args.calibrate.split(",")
    injected = load_scenario(args.scenario)
    if args.nominal:
        truth = dict(injected.calibration)
        for name in args.nominal.split(","):
            truth[name] = 0.0 if name in ("range_offset", "bearing_offset") else 1.0
        injected = dataclasses.replace(injected, calibration=truth)
    for label, scenario in (("injected", injected),
                            ("nominal", dataclasses.replace(injected, calibration=None))):
        print(f"== {label} ({args.scenario}), calibrate = {names}")
        for seed in range(1, args.seeds + 1):
            log = simulate_seeded(scenario, seed)
            calib, c_true = truth_vector(log, names)
            med = float(np.median(log.obs_z[:, 0]))
            truth_log = corrected_log(log, names)
            runs = [] if args.no_ekf else [
                ("ekf", lambda lg, nm: estimator("ekf", lg, nm, False)),
                ("ekf-oracle", lambda lg, nm: estimator("ekf", lg, nm, True))]
            if not args.no_gtsam:
                runs += [("gtsam", lambda lg, nm: estimator("gtsam", lg, nm, False)),
                         ("gtsam-batch-oracle", gtsam_batch)]
            for est, fn in runs:
                res = fn(log, names)
                ref = fn(truth_log, [])
                plain = fn(log, []) if label == "nominal" else None
                if not est.startswith("gtsam-batch"):
                    (m, report), ate_true = res, ref[0]["ate_rmse"]
                    a, extra = m["ate_rmse"], (f"lm {m['landmarks']}/{m['spurious']} acc "
                                               f"{m['association_accuracy']:.3f}")
                    a_plain = None if plain is None else plain[0]["ate_rmse"]
                else:
                    (a, report), ate_true, extra = res, ref[0], ""
                    a_plain = None if plain is None else plain[0]
                errs = errors(report, calib, c_true, med)
                ok3 = all(abs(e[2]) <= 3 for e in errs.values())
                ok1 = all(abs(e[3]) <= (0.2 if n == "bearing_offset" else 1.0)
                          for n, e in errs.items())
                text = "  ".join(f"{n} {e[0]:.4f}±{e[1]:.4f} ({e[2]:+.1f}σ, {e[3]:+.2f})"
                                 for n, e in errs.items())
                cmp = f"ATE {a:.1f} / true-calib {ate_true:.1f} = {a / ate_true:.2f}"
                if a_plain is not None:
                    cmp += f" / uncalibrated {a_plain:.1f}"
                print(f"seed {seed} {est:19s} {cmp}  3σ {ok3} 1% {ok1}  {extra}\n    {text}",
                      flush=True)


if __name__ == "__main__":
    main()
