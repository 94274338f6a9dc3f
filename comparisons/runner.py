"""Run one estimator over one log and record what it did, step by step, as a :class:`Trace`.

This is the only place where an estimator is driven; the harness, the sweeps, the benchmark and
the validation all go through :func:`run_estimator`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from estimators import Estimate, EstimatorParams, FinalEstimate, make_estimator

from .logs.log import Log
from .trace import MAX_RECORDED_SAMPLES, MapSnapshot, Trace, failure_status


def run_estimator(log: Log, name: str, params: EstimatorParams, rng: np.random.Generator, *,
                  oracle: bool = False, record_maps: bool = False,
                  on_step: Callable[[int], None] | None = None,
                  on_finish: Callable[[], None] | None = None) -> Trace:
    """Drive estimator ``name`` through every step of ``log``.

    oracle: give the estimator the log's true associations (``correct_known``); the log must have
        them. record_maps: keep a map snapshot and the belief's samples at every step.
    on_step(k) after step k; on_finish() before the estimator's ``finish`` (progress).
    """
    if oracle and log.truth_ids is None:
        raise ValueError(f"log {log.name!r} has no ground-truth associations for an oracle run")
    T, N = log.num_steps, log.num_observations
    poses = np.full((T, 3), np.nan)
    covs = np.full((T, 3, 3), np.nan)
    assoc = np.full(N, -1, dtype=int)
    is_new = np.zeros(N, dtype=bool)
    nis = np.full(N, np.nan)
    extras: dict[str, np.ndarray] = {}
    seconds = np.zeros(T)
    maps: list[MapSnapshot] | None = [] if record_maps else None
    samples: list[np.ndarray | None] | None = [] if record_maps else None
    finish_seconds = 0.0

    k = -1
    timed = 0   # steps whose predict, correct and estimate ran (and were timed)
    try:
        est = make_estimator(name, params, rng)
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
            timed = k + 1
            if not (np.all(np.isfinite(snapshot.pose)) and np.all(np.isfinite(snapshot.pose_cov))):
                raise FloatingPointError("non-finite pose estimate")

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

        k = T
        if on_finish is not None:
            on_finish()
        t0 = time.perf_counter()
        final = est.finish()
        finish_seconds = time.perf_counter() - t0
        # What the estimator leaves to the record: a filter's history, the returned associations.
        if final.trajectory is None:
            final = replace(final, trajectory=poses.copy(), trajectory_cov=covs.copy())
        if final.associations is None:
            final = replace(final, associations=assoc.copy())
        if not (np.all(np.isfinite(final.trajectory)) and np.all(np.isfinite(final.landmarks))):
            raise FloatingPointError("non-finite final trajectory or map")
    except Exception as exc:  # an estimator that fails is a result: the comparison goes on
        where = "at the start" if k < 0 else f"at step {k}" if k < T else "at the end"
        final = FinalEstimate(poses.copy(), None, np.zeros(0, dtype=int), np.zeros((0, 2)),
                              np.zeros((0, 2, 2)), assoc.copy(),
                              status=failure_status(where, exc))
    return Trace(name, oracle, poses, covs, assoc, is_new, nis, extras, seconds, final,
                 finish_seconds, maps, samples, steps_timed=timed)
