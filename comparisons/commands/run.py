"""``slam-compare run``: estimators side by side on one log; metrics, trajectories, report."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from comparisons.errors import ConfigError, OutputError
from comparisons.logs import FORMATS, Log

# The simulated log's seed when --scenario-seed is not given: LogSpec's default (not imported
# here: the CLI starts fast; tests/test_hostile_cli.py holds the two together).
DEFAULT_SCENARIO_SEED = 1

TABLE_COLUMNS = [("ate_rmse", "ATE"), ("ate_rmse_online", "ATE online"), ("landmarks", "lm"),
                 ("spurious", "spur"), ("map_gospa", "map GOSPA"), ("map_rmse", "map RMSE"),
                 ("association_accuracy", "assoc"), ("nees_share_in_band", "NEES in band"),
                 ("ms_per_step", "ms/step")]


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--log", type=Path, help="log folder, iSAM file or victoria-park; "
                     "default: the simulated 'arena' scenario")
    src.add_argument("--scenario", help="simulate this scenario (name or TOML file) instead")
    p.add_argument("--scenario-seed", type=int, default=None,
                   help=f"seed of the simulated log (default {DEFAULT_SCENARIO_SEED})")
    p.add_argument("--format", choices=FORMATS, help="force the log format")
    p.add_argument("--robot", type=int, help="MRCLAM robot number (default 1; only for an MRCLAM "
                   "log)")
    # the default set is comparisons.harness.DEFAULT_ESTIMATORS (not imported here: the CLI
    # starts fast; tests/test_hostile_cli.py holds the two together)
    p.add_argument("--estimators", help="comma-separated names (default: "
                   "deadreckoning,fastslam,ekf,gtsam; fastslam2 on request)")
    p.add_argument("--particles", type=int, help="FastSLAM particle count")
    p.add_argument("--seed", type=int, default=0, help="seed of the estimators' randomness")
    p.add_argument("--seeds", type=int, help="runs of each estimator that draws random numbers, "
                   "with estimator seeds seed, seed+1, ... on the same log (default 5; a "
                   "deterministic estimator runs once)")
    p.add_argument("--config", type=Path, help="TOML configuration (see README)")
    p.add_argument("--out", type=Path, default=Path("slam-compare-out"), help="output folder")
    p.add_argument("--oracle", action="store_true",
                   help="give every estimator the ground-truth associations")
    p.add_argument("--clutter", type=float, help="add Poisson clutter, mean per step")
    p.add_argument("--detection-probability", type=float, help="keep each detection with this p")
    p.add_argument("--noise-scale", type=float, help="scale the measurement noise by this factor")
    p.add_argument("--no-uncalibrated", action="store_true",
                   help="do not also run each estimator that calibrates (calibrate) without its "
                   "calibration (default: run it, for the report's with/without table)")
    p.add_argument("--no-report", action="store_true", help="skip plots and report.html")
    p.add_argument("--no-validate", action="store_true",
                   help="skip the landmark-EKF validation against filterpy shown in the report")


def log_spec(args: argparse.Namespace, cfg_perturb: dict) -> Any:
    """The run's log source and perturbation (``[perturb]``, then the command line)."""
    from comparisons.harness import DEFAULT_SCENARIO, LogSpec

    settings = {**cfg_perturb}
    for key, value in (("clutter_rate", args.clutter),
                       ("detection_probability", args.detection_probability),
                       ("noise_scale", args.noise_scale)):
        if value is not None:
            settings[key] = value
    if args.log is not None:
        if args.scenario_seed is not None:
            raise ConfigError("run", "--scenario-seed", "seeds the scenario a run simulates "
                              f"(--scenario); --log {args.log} is read as it was written")
        check_robot(args.log, args.format, args.robot)
        robot = 1 if args.robot is None else args.robot
        return LogSpec(path=str(args.log), format=args.format, robot=robot, perturb=settings)
    if args.robot is not None:
        raise ConfigError("run", "--robot", "only an MRCLAM log (--log) has robots; the "
                          "simulated scenario has one")
    return LogSpec(scenario=args.scenario or DEFAULT_SCENARIO,
                   scenario_seed=scenario_seed(args), perturb=settings)


def scenario_seed(args: argparse.Namespace) -> int:
    """--scenario-seed, or its default."""
    return DEFAULT_SCENARIO_SEED if args.scenario_seed is None else args.scenario_seed


def check_robot(path: Path, format: str | None, robot: int | None) -> None:
    """An explicit ``--robot`` is refused unless the log is an MRCLAM log (the other formats
    hold one robot, and a silently ignored robot number would compare the wrong data)."""
    from comparisons.logs import detect_format, isam

    if robot is None:
        return
    if format is None:
        if path.exists():
            format = detect_format(path)
        elif str(path) in isam.DATASETS:
            format = "isam"
        else:
            return  # read_log reports a missing log, a dangling link or a link loop
    if format != "mrclam":
        raise ConfigError("run", "--robot", f"only an MRCLAM log has robots; {path} is in the "
                          f"{format} format (leave --robot out)")


def format_cell(m: dict, key: str) -> str:
    """A metric as table text: the value (mean over the runs) and, where the runs give one, the
    half-width of its 95 % t-interval, "mean ± h"."""
    from comparisons.metrics.aggregate import CI_SUFFIX

    v = m.get(key)
    if v is None:
        return "-"
    text = f"{v:.3g}" if isinstance(v, float) else str(v)
    ci = m.get(key + CI_SUFFIX)
    if ci is not None:
        text += f" ± {(ci[1] - ci[0]) / 2:.2g}"
    return text


def format_table(metrics: dict[str, dict], unit: str) -> str:
    """The metrics table printed after a run: a row per estimator, followed by its uncalibrated
    twin's row where it has one."""
    from comparisons.metrics.aggregate import PER_SEED, UNCALIBRATED

    head = ["estimator", "runs"] + [f"{label} [{unit}]" if "rmse" in key or "gospa" in key
                                    else label for key, label in TABLE_COLUMNS]
    rows = [head]
    for name, metric in metrics.items():
        twin = metric.get(UNCALIBRATED)
        for label, m in ((name, metric), (f"{name} uncalibrated", twin)):
            if m is None:
                continue
            row = [label, str(len(m.get(PER_SEED) or [None]))]
            row += [format_cell(m, key) for key, _ in TABLE_COLUMNS]
            rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows)


def main(args: argparse.Namespace) -> int:
    # imported here: the CLI starts fast for every other command
    from comparisons.config import load_config
    from comparisons.harness import DEFAULT_SCENARIO, build_log, compare, parse_estimators
    from comparisons.output import output_folder, prepare_output
    from comparisons.run_output import write_run

    prepare_output(args.out, "--out")   # before any work: a bad folder is refused at once
    refuse_out_over_log(args.out, args.log)
    cfg = load_config(args.config)
    estimators = parse_estimators(args.estimators)
    log = build_log(log_spec(args, cfg.perturb), args.seed)
    print(f"log {log.name}: {log.num_steps} steps, {log.num_observations} observations",
          flush=True)
    if log.reference:
        print(f"no ground truth: the reference is a {log.reference}", flush=True)
    ceiling = log_ceiling(log)
    if ceiling is not None:
        # a share is None when no observation could be scored (a log without observations)
        nearest, rule = (("-" if ceiling[k] is None else f"{ceiling[k]:.3f}")
                         for k in ("nearest", "likelihood"))
        print(f"association ceiling ({log.truth_adjective} pose and map): nearest neighbour "
              f"{nearest}, the estimators' rule {rule}", flush=True)
    result = compare(log, estimators, cfg, args.seed, oracle=args.oracle,
                     record_maps=not args.no_report, seeds=args.seeds,
                     uncalibrated=not args.no_uncalibrated, particles=args.particles)
    print(format_table(result.metrics, log.length_unit))
    print("mean ± half-width of the 95 % t-interval over the runs (estimator seeds "
          f"{args.seed}, {args.seed + 1}, ...)")
    validation = None
    if not args.no_report and not args.no_validate:
        validation = landmark_ekf_validation(log, args)
    out: Path = args.out
    # Written into a fresh folder beside the target and moved into place when complete: an
    # earlier run there is replaced whole, an interrupted one leaves it as it was.
    with output_folder(out, "--out", command="run") as tmp:
        write_run(tmp, result, report=not args.no_report, validation=validation,
                  command=sys.argv[1:], oracle=args.oracle,
                  log=str(args.log) if args.log else None,
                  scenario=None if args.log else (args.scenario or DEFAULT_SCENARIO),
                  scenario_seed=None if args.log else scenario_seed(args))
    print(f"wrote {out / 'metrics.json'}")
    if not args.no_report:
        print(f"wrote {out / 'report.html'}")
    for name, status in result.failures.items():
        print(f"slam-compare: {name} {status}", file=sys.stderr)
    for name, status in result.uncalibrated_failures.items():
        print(f"slam-compare: {name} without calibration {status}", file=sys.stderr)
    # Exit 0 when at least one estimator finished: the others' results are there to read.
    return 1 if len(result.failures) == len(result.metrics) else 0


def refuse_out_over_log(out: str | Path, log: str | Path | None) -> None:
    """OutputError when the output folder ``out`` is the ``--log`` folder or holds it:
    replacing the folder with the run's results would delete the log."""
    if log is None or not Path(log).exists():
        return
    # the log as the reader opens it; the folder as prepare_output makes it absolute
    target = Path(os.path.abspath(Path(out).expanduser())).resolve()
    source = Path(log).resolve()
    if source == target or target in source.parents:
        raise OutputError("--out", out, f"holds the log given by --log ({log}); writing the "
                          "results there would delete it: choose another folder")


def log_ceiling(log: Log) -> dict | None:
    """The log's association ceiling as metrics.json has it (None without true associations)."""
    from comparisons.metrics.difficulty import ceiling_summary

    return ceiling_summary(log)


def landmark_ekf_validation(log: Log, args: argparse.Namespace) -> dict:
    """FastSLAM's landmark EKF updates on this log replayed through filterpy (for the report)."""
    from comparisons.harness import validate_landmark_ekf

    v = validate_landmark_ekf(log, particles=args.particles or 25, seed=args.seed)
    return {"ok": v.ok, "updates": v.updates, "max_abs_mean": v.max_abs_mean,
            "max_rel_mean": v.max_rel_mean, "max_abs_cov": v.max_abs_cov,
            "max_rel_cov": v.max_rel_cov, "tolerance_relative": 1e-9}
