"""What one estimator did over one log, step by step: the :class:`Trace` the runner records.

The trace type sits below the runner, the metrics, the plots and the reports, which all read it;
it depends on nothing but the estimator interface's result types.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from estimators import FinalEstimate

MAX_RECORDED_SAMPLES = 100
# The status of an estimator that raised or produced a non-finite estimate: "failed: <one line>".
FAILED = "failed"


# Where a failure of the metrics (not of the estimator) is recorded: ``failed: in the metrics: ...``
IN_THE_METRICS = "in the metrics"


def failure_status(where: str, error: BaseException | str) -> str:
    """``failed: <where>: <the error on one line>``, as recorded in ``metrics.json``."""
    text = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
    return f"{FAILED}: {where}: {' '.join(str(text).split())[:300]}"


@dataclass
class MapSnapshot:
    landmark_ids: np.ndarray
    landmarks: np.ndarray
    landmark_covs: np.ndarray


@dataclass
class Trace:
    """Everything recorded while one estimator ran over one log.

    poses (T, 3), pose_covs (T, 3, 3): the online estimate after each step's correction.
    associations (N,), is_new (N,), nis (N,): per observation, as returned by ``correct``.
    extras: per-observation diagnostics (name -> (N,)), e.g. FastSLAM's association diversity.
    maps: per step, the map estimate (only when recorded); samples: per step, up to
        MAX_RECORDED_SAMPLES poses that represent the belief (particles), or None.
    step_seconds (T,): wall time of predict + correct per step; runtime_s their sum.
    steps_timed: how many steps ran to the end of their estimate (T unless the estimator failed
        on the way; None: all of ``step_seconds``); ms_per_step is over those steps.
    final: what ``finish`` returned; finish_seconds the time it took (e.g. a batch solve).
    """

    estimator: str
    oracle: bool
    poses: np.ndarray
    pose_covs: np.ndarray
    associations: np.ndarray
    is_new: np.ndarray
    nis: np.ndarray
    extras: dict[str, np.ndarray]
    step_seconds: np.ndarray
    final: FinalEstimate
    finish_seconds: float
    maps: list[MapSnapshot] | None = None
    samples: list[np.ndarray | None] | None = None
    info: dict = field(default_factory=dict)
    steps_timed: int | None = None

    @property
    def failed(self) -> bool:
        """Whether the estimator failed (raised, or produced a non-finite estimate)."""
        return self.final.status.startswith(FAILED)

    @property
    def runtime_s(self) -> float:
        return float(self.step_seconds.sum())

    @property
    def ms_per_step(self) -> float | None:
        """Milliseconds per step of the step loop; None when no step was timed (a run that
        failed at its first step has no cost per step)."""
        # a failed run's later steps did not run: its cost per step is over those that did
        steps = len(self.step_seconds) if self.steps_timed is None else self.steps_timed
        return 1000.0 * self.runtime_s / steps if steps > 0 else None

    @property
    def timings(self) -> dict[str, float | None]:
        """``runtime_s``, ``ms_per_step`` and ``finish_s`` as the metrics record them: of a
        failed run only its ms per step (over the steps it ran); its run and finish times are
        None, since a run that failed on the way is a shorter run and one that failed in
        ``finish`` has no finished solve."""
        ok = not self.failed
        return {"runtime_s": self.runtime_s if ok else None, "ms_per_step": self.ms_per_step,
                "finish_s": self.finish_seconds if ok else None}
