"""Victoria Park's reference and derived noise: the figures data/README.md quotes.

Reads ``victoria-park`` (the reference comes from the cache when it is there; ``--fresh`` puts
the cache in a temporary folder so that the solve is timed) and prints: the reference's solve
times and iterations, its cost per factor against the file-noise start, which start the
file-noise solve kept and each start's error, the derived noise and
one more round of the rule (to show its drift), the nearest-neighbour ceiling of the
association (smallest Mahalanobis distance under Q, and smallest world-frame distance, given the
reference's poses and map), and dead reckoning's ATE against the reference.

    python benchmarks/victoria_park_reference.py [--fresh]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile

import numpy as np

from comparisons.logs import read_log
from comparisons.logs.isam import nearest_neighbour_agreement
from comparisons.metrics.alignment import align_rigid
from comparisons.metrics.trajectory import ate
from estimators.models import inverse_measurement


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fresh", action="store_true", help="solve again in a temporary cache")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.fresh:
            os.environ["SLAM_COMPARE_CACHE"] = tmp
        log = read_log("victoria-park")
    info = log.info
    print(f"steps {log.num_steps}, sightings {log.num_observations}, "
          f"landmarks {len(log.landmark_ids)}, from cache: {info['reference_from_cache']}")
    print(f"reference: {info['reference_solve_seconds']:.1f} s in all (an iSAM2 pass and three solves), "
          f"{info['reference_iterations']} iterations of the final solve; chi-square per factor "
          f"{info['reference_chi2_per_factor']:.2f} (file-noise start "
          f"{info['file_noise_chi2_per_factor']:.2f})")
    print(f"file-noise solve: kept the {info['reference_start']} start; final error per start "
          f"{json.dumps(info['reference_start_errors'])}")
    print("motion:", json.dumps(log.motion.to_dict()))
    print("sensor:", json.dumps(log.sensor.to_dict()))
    print("figures:", json.dumps(info["noise_figures"]))
    print("one more round:", json.dumps({k: info["noise_rederived"][k]
                                         for k in ("motion", "sensor")}))

    print(f"nearest neighbour (Mahalanobis, Q): {nearest_neighbour_agreement(log):.3f}")
    poses = np.column_stack([log.truth_xy, log.truth_heading])[log.obs_step]
    world = inverse_measurement(poses, log.obs_z, log.sensor.offset)
    dist = np.linalg.norm(world[:, None, :] - log.landmarks[None, :, :], axis=2)
    euclid = np.mean(log.landmark_ids[np.argmin(dist, axis=1)] == log.truth_ids)
    print(f"nearest neighbour (world distance): {euclid:.3f}")

    dr = np.zeros((log.num_steps + 1, 3))
    for k in range(log.num_steps):
        dr[k + 1] = log.motion.move(dr[k], log.controls[k])
    unaligned = float(np.sqrt(np.mean(np.sum((dr[1:, :2] - log.truth_xy) ** 2, axis=1))))
    aligned = ate(dr[1:, :2], log.truth_xy, align_rigid(dr[1:, :2], log.truth_xy))
    print(f"dead reckoning ATE: {aligned:.1f} {log.length_unit} (rigidly aligned), "
          f"{unaligned:.1f} {log.length_unit} (unaligned)")


if __name__ == "__main__":
    main()
