"""Cylinder detection in the Lego robot's laser scans (IKG SLAM lecture, unit B).

A falling edge of the scan's derivative (steeper than -depth_jump) opens a cylinder, a rising
edge (steeper than +depth_jump) closes it; the cylinder's bearing comes from the mean ray index
and its range from the mean depth plus ``cylinder_offset`` (the radius, to reach the centre).
Only valid rays (range > min_valid) contribute to the derivative and the means.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RAYS = 660
RAY_STEP = 2.0 * np.pi / 1024.0
MOUNTING_ANGLE = -np.radians(4.0)


def beam_angle(index: np.ndarray | float) -> np.ndarray:
    """Bearing (rad, scanner frame) of ray ``index``: (i - 330) * 2 pi / 1024 - 4 deg."""
    return (np.asarray(index, dtype=float) - 330.0) * RAY_STEP + MOUNTING_ANGLE


@dataclass(frozen=True)
class CylinderDetector:
    depth_jump: float = 100.0
    min_valid: float = 20.0
    cylinder_offset: float = 90.0

    def derivative(self, scan: np.ndarray) -> np.ndarray:
        """Central difference (scan[i+1] - scan[i-1]) / 2 where both neighbours are valid, else 0."""
        scan = np.asarray(scan, dtype=float)
        der = np.zeros_like(scan)
        left, right = scan[:-2], scan[2:]
        valid = (left > self.min_valid) & (right > self.min_valid)
        der[1:-1] = np.where(valid, 0.5 * (right - left), 0.0)
        return der

    def detect(self, scan: np.ndarray) -> np.ndarray:
        """(n, 2) detections (range, bearing) of one scan, in ray order."""
        scan = np.asarray(scan, dtype=float)
        der = self.derivative(scan)
        found = []
        on_cylinder = False
        sum_ray = sum_depth = 0.0
        rays = 0
        for i, d in enumerate(der):
            if d < -self.depth_jump:
                on_cylinder = True
                sum_ray = sum_depth = 0.0
                rays = 0
            elif d > self.depth_jump:
                if on_cylinder and rays:
                    found.append((sum_depth / rays + self.cylinder_offset,
                                  float(beam_angle(sum_ray / rays))))
                on_cylinder = False
            elif on_cylinder and scan[i] > self.min_valid:
                rays += 1
                sum_ray += i
                sum_depth += scan[i]
        return np.array(found, dtype=float).reshape(-1, 2)
