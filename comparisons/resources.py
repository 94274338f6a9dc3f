"""What a run will need, checked before it starts: memory against what the machine has.

A run that asks numpy for more memory than the machine has dies late with ``MemoryError``
(``--particles 1000000000`` asks for tens of GiB); the estimate here refuses it up front with the
one-line error naming the option.
"""

from __future__ import annotations

import os
from typing import Any

from estimators import EstimatorParams

from .errors import ConfigError

# Landmarks assumed for a log that does not say how many it has: the map of a small indoor log
# plus the tentative landmarks clutter starts.
DEFAULT_LANDMARKS = 256


def available_memory() -> int | None:
    """Bytes the machine can give a new process now (MemAvailable), None where unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def expected_landmarks(log: Any) -> int:
    """About how many landmarks an estimator maps on ``log``: the true ones plus a margin for
    spurious ones, or, without a true map, a share of the observations (bounded)."""
    if log.landmarks is not None:
        return len(log.landmarks) + 16
    return min(DEFAULT_LANDMARKS, log.num_observations // 4 + 16)


def check_memory(log: Any, params: dict[str, EstimatorParams],
                 available: int | None = None) -> None:
    """Refuse a run whose largest estimator would need more memory than is available (the
    estimators run one after the other, so the largest one counts)."""
    available = available_memory() if available is None else available
    if available is None or not params:
        return
    need = {name: p.memory_bytes(log.num_steps, log.num_observations, expected_landmarks(log))
            for name, p in params.items()}
    name = max(need, key=need.__getitem__)
    if need[name] > available:
        option = "--particles" if "particles" in type(params[name]).model_fields else name
        raise ConfigError("command line", option,
                          f"{name} would need about {need[name] / 2**30:.1f} GiB on this log, "
                          f"{available / 2**30:.1f} GiB are available")
