"""World generation: the true landmarks of a scenario."""

from __future__ import annotations

import numpy as np

from comparisons.errors import ConfigError

from .scenario import RandomLayout, Scenario

MAX_ATTEMPTS_PER_LANDMARK = 200
BATCH = 256
MAX_IDLE_BATCHES = 20  # this many batches without a placement: the bounds are full


def path_segments(waypoints: np.ndarray, loop: bool, start: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The path's straight segments as (S, 2) start and end points: from the start position
    through the waypoints, and back to the first waypoint when ``loop``."""
    pts = np.asarray(waypoints, dtype=float)
    if start is not None:
        pts = np.vstack([np.asarray(start, dtype=float)[:2], pts])
    if loop and len(waypoints) > 1:
        pts = np.vstack([pts, np.asarray(waypoints, dtype=float)[:1]])
    if len(pts) == 1:
        return pts, pts
    return pts[:-1], pts[1:]


def distance_to_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 2) to the nearest of the segments a -> b (S, 2), (n,)."""
    p = np.asarray(points, dtype=float)[:, None, :]
    ab = b - a
    len2 = np.einsum("ij,ij->i", ab, ab)
    t = np.einsum("nij,ij->ni", p - a, ab) / np.where(len2 > 0, len2, 1.0)
    t = np.clip(np.where(len2 > 0, t, 0.0), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.min(np.linalg.norm(p - closest, axis=-1), axis=1)


def random_layout(layout: RandomLayout, rng: np.random.Generator,
                  segments: tuple[np.ndarray, np.ndarray] | None = None,
                  existing: np.ndarray | None = None, source: str = "<scenario>") -> np.ndarray:
    """``layout.count`` landmarks uniform in the bounds, pairwise at least ``min_spacing`` apart
    (also from ``existing`` ones) and ``clearance`` away from the path ``segments``.

    Dart throwing: candidates are drawn in batches, those too near the path are dropped at once,
    the rest are accepted one by one against the landmarks placed so far. Raises ConfigError
    (world.random.count) when the bounds cannot hold that many.
    """
    xmin, ymin, xmax, ymax = layout.bounds
    placed = np.zeros((layout.count, 2))
    n = 0
    others = np.zeros((0, 2)) if existing is None else np.asarray(existing, dtype=float)
    spacing2 = layout.min_spacing**2
    attempts = idle = 0
    budget = MAX_ATTEMPTS_PER_LANDMARK * layout.count
    while n < layout.count:
        if attempts >= budget or idle >= MAX_IDLE_BATCHES:
            raise ConfigError(source, "world.random.count",
                              f"could place only {n} of {layout.count} landmarks "
                              f"{layout.min_spacing} apart in the bounds (after {attempts} tries):"
                              " lower count, min_spacing or clearance, or widen the bounds")
        cand = np.column_stack([rng.uniform(xmin, xmax, BATCH), rng.uniform(ymin, ymax, BATCH)])
        attempts += BATCH
        if segments is not None and layout.clearance > 0:
            cand = cand[distance_to_segments(cand, *segments) >= layout.clearance]
        # Against everything placed before this batch at once, then one by one within the batch.
        fixed = np.vstack([others, placed[:n]])
        if len(fixed) and len(cand):
            d2 = np.min(((cand[:, None, :] - fixed[None, :, :]) ** 2).sum(-1), axis=1)
            cand = cand[d2 >= spacing2]
        start = n
        for p in cand:
            if n > start and np.min(np.sum((placed[start:n] - p) ** 2, axis=1)) < spacing2:
                continue
            placed[n] = p
            n += 1
            if n == layout.count:
                break
        idle = idle + 1 if n == start else 0
    return placed


def make_landmarks(scenario: Scenario, rng: np.random.Generator) -> np.ndarray:
    """The scenario's true landmarks (L, 2): the listed ones, then the random layout."""
    listed = np.asarray(scenario.landmarks, dtype=float).reshape(-1, 2)
    if scenario.layout is None:
        return listed.copy()
    segments = path_segments(scenario.waypoints, scenario.loop, scenario.start)
    extra = random_layout(scenario.layout, rng, segments, listed, scenario.source)
    return np.vstack([listed, extra])
