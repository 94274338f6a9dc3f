"""Metrics: pure functions of estimates and ground truth (formulas in each module's docstring)."""

from .alignment import RigidTransform2D, align_rigid
from .trajectory import ate, position_errors, rpe

__all__ = ["RigidTransform2D", "align_rigid", "ate", "position_errors", "rpe"]
