"""Run one estimator over one log and record what it did, step by step, as a :class:`Trace`.

This is the only place where an estimator is driven; the harness, the sweeps, the benchmark and
the validation all go through :func:`run_estimator`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from estimators import Estimate, EstimatorParams, make_estimator

from .logs.log import Log
from .trace import MAX_RECORDED_SAMPLES, MapSnapshot, Trace


def run_estimator(log: Log, name: str, params: EstimatorParams, rng: np.random.Generator, *,
                  oracle: bool = False, record_maps: bool = False,
                  on_step: Callable[[int], None] | None = None) -> Trace:
    """Drive estimator ``name`` through every step of ``log``.

    oracle: give the estimator the log's true associations (``correct_known``); the log must have
        them. record_maps: keep a map snapshot and the belief's samples at every step.
    """
    if oracle and log.truth_ids is None:
        raise ValueError(f"log {log.name!r} has no ground-truth associations for an oracle run")
    est = make_estimator(name, params, rng)
    T, N = log.num_steps, log.num_observations
    poses = np.zeros((T, 3))
    covs = np.zeros((T, 3, 3))
    assoc = np.full(N, -1, dtype=int)
    is_new = np.zeros(N, dtype=bool)
    nis = np.full(N, np.nan)
    extras: dict[str, np.ndarray] = {}
    seconds = np.zeros(T)
    maps: list[MapSnapshot] | None = [] if record_maps else None
    samples: list[np.ndarray | None] | None = [] if record_maps else None

    for k in range(T):
        z = log.observations(k)
        lo, hi = log.obs_start[k], log.obs_start[k + 1]
        t0 = time.perf_counter()
        est.predict(log.controls[k])
        if oracle:
            result = est.correct_known(z, log.truth_ids[lo:hi])
        else:
            result = est.correct(z)
        snapshot: Estimate = est.estimate()
        seconds[k] = time.perf_counter() - t0

        poses[k] = snapshot.pose
        covs[k] = snapshot.pose_cov
        assoc[lo:hi] = result.landmark_ids
        is_new[lo:hi] = result.is_new
        nis[lo:hi] = result.nis
        for key, values in result.extras.items():
            if key not in extras:
                extras[key] = np.full(N, np.nan)
            extras[key][lo:hi] = values
        if maps is not None and samples is not None:
            maps.append(MapSnapshot(snapshot.landmark_ids.copy(), snapshot.landmarks.copy(),
                                    snapshot.landmark_covs.copy()))
            s = snapshot.samples
            samples.append(None if s is None else np.array(s[:MAX_RECORDED_SAMPLES]))
        if on_step is not None:
            on_step(k)

    t0 = time.perf_counter()
    final = est.finish()
    finish_seconds = time.perf_counter() - t0
    # What the estimator leaves to the record: a filter's history, the returned associations.
    if final.trajectory is None:
        final = replace(final, trajectory=poses.copy(), trajectory_cov=covs.copy())
    if final.associations is None:
        final = replace(final, associations=assoc.copy())
    return Trace(name, oracle, poses, covs, assoc, is_new, nis, extras, seconds, final,
                 finish_seconds, maps, samples)
