"""``slam-compare validate-ekf``: replay FastSLAM's landmark EKF updates through filterpy.

Runs FastSLAM on a log with every landmark EKF update recorded, repeats each update with
``filterpy.kalman.ExtendedKalmanFilter`` (same prior, H, R = Q, bearing-wrapping residual) and
prints how many were compared and the largest absolute and relative deviations of the updated
means and covariances. Exit status 0 when the largest relative deviation is at most 1e-9, else 1.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from comparisons.logs import FORMATS, Log


def load_log(path: Path | None, format: str | None = None) -> Log:
    """The log at ``path``, or the embedded default (the simulated arena) when none is given."""
    from comparisons.harness import DEFAULT_SCENARIO, LogSpec, build_log

    if path is None:
        return build_log(LogSpec(scenario=DEFAULT_SCENARIO, scenario_seed=1), seed=0)
    return build_log(LogSpec(path=str(path), format=format), seed=0)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log", type=Path,
                   help="log folder (default: the simulated arena scenario)")
    p.add_argument("--format", choices=FORMATS, help="force the log format")
    p.add_argument("--particles", type=int, default=25, help="FastSLAM particles (default 25)")
    p.add_argument("--seed", type=int, default=1, help="seed of FastSLAM's randomness (default 1)")


def main(args: argparse.Namespace) -> int:
    from comparisons.harness import validate_landmark_ekf

    log = load_log(args.log, args.format)
    result = validate_landmark_ekf(log, particles=args.particles, seed=args.seed)
    print(f"log {log.name}: {log.num_steps} steps, {args.particles} particles, seed {args.seed}")
    print(result.summary())
    return 0 if result.ok else 1
