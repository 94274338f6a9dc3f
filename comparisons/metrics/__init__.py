"""Metrics: pure functions of estimates and ground truth (formulas in each module's docstring)."""

from .alignment import RigidTransform2D, align_rigid
from .mapping import MapMatch, match_map
from .trajectory import ate, position_errors, rpe

__all__ = ["MapMatch", "RigidTransform2D", "align_rigid", "ate", "match_map", "position_errors",
           "rpe"]
