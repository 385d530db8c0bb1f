"""Landmark maps: 3D points for the simulated camera to see.

The synthetic room, the corridor and the EuRoC halls are all boxes, so landmarks sit in a
shell around a box: each face of the box gets points in proportion to its area, placed
between an inner and an outer boundary, which gives depth variety instead of perfectly
flat walls. Seen from inside the box the walls are never occluded by each other, so
visibility is purely geometric (in front of the camera and inside the image).
"""
from __future__ import annotations

import numpy as np

ROOM_LO = (-5.0, -5.0, 0.0)
ROOM_HI = (5.0, 5.0, 4.0)


def shell_landmarks(inner_lo: np.ndarray, inner_hi: np.ndarray, outer_lo: np.ndarray,
                    outer_hi: np.ndarray, density_per_m2: float,
                    rng: np.random.Generator) -> np.ndarray:
    """Points (N, 3) on the six faces of a box, each face a slab between the inner and the
    outer box (x = lo face: x uniform in [outer_lo.x, inner_lo.x], y and z uniform over the
    inner face). ``density_per_m2`` is per square metre of inner face."""
    inner_lo, inner_hi = np.asarray(inner_lo, float), np.asarray(inner_hi, float)
    outer_lo, outer_hi = np.asarray(outer_lo, float), np.asarray(outer_hi, float)
    if np.any(inner_hi <= inner_lo) or np.any(outer_lo > inner_lo) or np.any(outer_hi < inner_hi):
        raise ValueError("shell_landmarks: need outer_lo <= inner_lo < inner_hi <= outer_hi")
    size = inner_hi - inner_lo
    points = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        area = size[others[0]] * size[others[1]]
        for depth_range in ((outer_lo[axis], inner_lo[axis]), (inner_hi[axis], outer_hi[axis])):
            n = int(rng.poisson(density_per_m2 * area))
            p = np.empty((n, 3))
            p[:, axis] = rng.uniform(*depth_range, n)
            for a in others:
                p[:, a] = rng.uniform(inner_lo[a], inner_hi[a], n)
            points.append(p)
    return np.vstack(points)


def room_landmarks(rng: np.random.Generator, density_per_m2: float = 8.0,
                   lo: tuple[float, float, float] = ROOM_LO,
                   hi: tuple[float, float, float] = ROOM_HI,
                   jitter_m: float = 0.1) -> np.ndarray:
    """Points on the walls, floor and ceiling of a room box, jittered ±``jitter_m`` across
    each surface (the default room is 10 m x 10 m x 4 m, floor at z = 0)."""
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    return shell_landmarks(lo_a + jitter_m, hi_a - jitter_m, lo_a - jitter_m, hi_a + jitter_m,
                           density_per_m2, rng)


def surrounding_landmarks(positions: np.ndarray, rng: np.random.Generator,
                          density_per_m2: float = 1.5,
                          wall_margin_m: tuple[float, float] = (3.0, 8.0),
                          floor_margin_m: tuple[float, float] = (0.5, 1.5),
                          ceiling_margin_m: tuple[float, float] = (3.0, 6.0)) -> np.ndarray:
    """A hall around a recorded trajectory: walls 3–8 m beyond the horizontal extent of
    ``positions`` (N, 3), a floor 0.5–1.5 m below its lowest point and a ceiling 3–6 m
    above its highest (EuRoC's machine hall and Vicon room are such halls)."""
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    lo, hi = p.min(axis=0), p.max(axis=0)
    near = np.array([wall_margin_m[0], wall_margin_m[0], floor_margin_m[0]])
    far = np.array([wall_margin_m[1], wall_margin_m[1], floor_margin_m[1]])
    near_hi = np.array([wall_margin_m[0], wall_margin_m[0], ceiling_margin_m[0]])
    far_hi = np.array([wall_margin_m[1], wall_margin_m[1], ceiling_margin_m[1]])
    return shell_landmarks(lo - near, hi + near_hi, lo - far, hi + far_hi, density_per_m2, rng)


def corridor_landmarks(positions: np.ndarray, rng: np.random.Generator,
                       density_per_m2: float = 8.0, half_width_m: float = 1.5,
                       height_m: float = 3.0, end_margin_m: float = 5.0,
                       jitter_m: float = 0.1) -> np.ndarray:
    """A corridor along world x around a path ``positions`` (N, 3): walls
    ``half_width_m`` beside its widest sideways excursions, the floor at z = 0, the ceiling
    at ``height_m`` (or 1 m above the path), and end walls ``end_margin_m`` beyond it."""
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    lo, hi = p.min(axis=0), p.max(axis=0)
    return room_landmarks(rng, density_per_m2,
                          (lo[0] - end_margin_m, lo[1] - half_width_m, 0.0),
                          (hi[0] + end_margin_m, hi[1] + half_width_m,
                           max(height_m, hi[2] + 1.0)), jitter_m)
