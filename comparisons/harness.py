"""The comparison harness: the same log, the same configuration, every estimator.

``compare`` is the one entry point used by ``slam-compare run`` and by every sweep trial: it
builds each estimator's parameters from one configuration, gives each its own random generator
derived from (seed, estimator name) -- so adding an estimator never changes another's numbers --
runs it over the log and evaluates it.
"""

from __future__ import annotations

import sys
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimators import ESTIMATORS, SlamParams

from .config import RunConfig, build_params
from .errors import ConfigError
from .logs.log import Log
from .metrics.evaluate import evaluate
from .runner import Trace, run_estimator

DEFAULT_ESTIMATORS = ("deadreckoning", "fastslam", "ekf", "gtsam")


def stream_rng(seed: int, stream: str) -> np.random.Generator:
    """A generator for one named stream of a seeded run, the same on every machine and worker."""
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(stream.encode())]))


def available_estimators(names: tuple[str, ...] = DEFAULT_ESTIMATORS) -> list[str]:
    return [n for n in names if n in ESTIMATORS]


def parse_estimators(text: str | None) -> list[str]:
    if text is None:
        return available_estimators()
    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        if n not in ESTIMATORS:
            raise ConfigError("--estimators", n, f"unknown estimator; known: {', '.join(ESTIMATORS)}")
    if not names:
        raise ConfigError("--estimators", "<empty>", "name at least one estimator")
    return names


@dataclass
class Comparison:
    log: Log
    params: dict[str, SlamParams]
    traces: dict[str, Trace]
    metrics: dict[str, dict[str, Any]]


def compare(log: Log, estimators: list[str], cfg: RunConfig, seed: int, *,
            oracle: bool = False, record_maps: bool = False, progress: bool | None = None,
            **cli_params: Any) -> Comparison:
    """Run each estimator on ``log`` and evaluate it. ``cli_params`` are SlamParams overrides."""
    if oracle and log.truth_ids is None:
        raise ConfigError("--oracle", "oracle", f"log {log.name!r} has no ground-truth associations")
    if progress is None:
        progress = sys.stderr.isatty()
    params = {name: build_params(log, cfg, name, **cli_params) for name in estimators}
    traces: dict[str, Trace] = {}
    metrics: dict[str, dict[str, Any]] = {}
    for name in estimators:
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=log.num_steps, desc=f"{name:>13}", unit="step", leave=True,
                       file=sys.stderr)
        try:
            trace = run_estimator(log, name, params[name], stream_rng(seed, name), oracle=oracle,
                                  record_maps=record_maps,
                                  on_step=(lambda _k, b=bar: b.update()) if bar else None)
        finally:
            if bar is not None:
                bar.close()
        traces[name] = trace
        metrics[name] = evaluate(log, trace, gate=cfg.metrics.get("map_gate"))
    return Comparison(log, params, traces, metrics)
