"""Pinhole camera with lens distortion, shared by the simulator and the estimator's adapters.

The simulator projects landmarks into distorted pixels and turns (noisy) pixels back into
the undistorted normalized coordinates that feature messages carry; a host fed raw pixel
tracks undistorts them the same way. One model keeps both directions consistent.

Projection is plain numpy (the OpenCV formulas, written out so a test can check them);
undistortion goes through OpenCV with explicit termination criteria, because
``cv2.undistortPoints`` with its defaults stops after 5 iterations and leaves up to about
0.5 px of error in the corners of a strongly distorted image such as EuRoC's.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import cv2
import numpy as np

MODELS = ("radtan", "equidistant", "none")

# Iterate until the reprojection error is below 1e-9 px (OpenCV measures it in pixels for
# the pinhole model, in radians of theta for the fisheye one), at most 100 iterations.
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-9)


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics ``K`` (3x3), distortion (``radtan``: k1 k2 p1 p2 as OpenCV's plumb_bob;
    ``equidistant``: k1..k4 as ``cv2.fisheye``; ``none``) and resolution (width, height)."""

    K: np.ndarray
    distortion_model: str
    coefficients: np.ndarray
    resolution: tuple[int, int]
    min_depth: float = 0.1

    def __post_init__(self) -> None:
        if self.distortion_model not in MODELS:
            raise ValueError(f"unknown distortion model {self.distortion_model!r}; "
                             f"expected one of {', '.join(MODELS)}")
        K = np.asarray(self.K, dtype=float).reshape(3, 3)
        coefficients = np.asarray(self.coefficients, dtype=float).ravel()
        if self.distortion_model == "none":
            coefficients = np.zeros(4)
        if coefficients.shape != (4,):
            raise ValueError(f"expected 4 distortion coefficients, got {coefficients.size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "coefficients", coefficients)
        object.__setattr__(self, "resolution", (int(self.resolution[0]), int(self.resolution[1])))

    @classmethod
    def from_config(cls, cfg: Any, camera: int = 0) -> "CameraModel":
        """Camera ``camera``'s model in a :class:`vio_backend.core.config.Config` (0: the
        ``camera.*`` parameters, 1: ``camera1.*``)."""
        from .config import camera_prefix

        prefix = camera_prefix(camera)
        width, height = cfg[f"{prefix}.resolution"]
        return cls(cfg.camera_K(camera), cfg[f"{prefix}.distortion_model"],
                   np.asarray(cfg[f"{prefix}.distortion_coefficients"], dtype=float),
                   (width, height))

    @property
    def width(self) -> int:
        return self.resolution[0]

    @property
    def height(self) -> int:
        return self.resolution[1]

    def project(self, points_C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted pixels (N, 2) of camera-frame points (N, 3), and a validity mask.

        A point is valid when it lies more than ``min_depth`` in front of the camera, inside
        the range where the distortion polynomial is monotonic (beyond it the polynomial
        folds points from outside the field of view back into the image), and inside the
        image (0 <= u <= width-1, 0 <= v <= height-1).
        """
        P = np.asarray(points_C, dtype=float).reshape(-1, 3)
        z = P[:, 2]
        in_front = z > self.min_depth
        safe_z = np.where(in_front, z, 1.0)
        xy = P[:, :2] / safe_z[:, None]
        xy_d, in_range = self._distort(xy)
        uv = xy_d * self.K[[0, 1], [0, 1]] + self.K[:2, 2]
        return uv, in_front & in_range & self.in_image(uv)

    def in_image(self, uv: np.ndarray, border: float = 0.0) -> np.ndarray:
        """Mask of pixels at least ``border`` px inside the image's edge."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        lo = border - 0.5
        u, v = uv[:, 0], uv[:, 1]
        return ((u >= lo) & (u <= self.width - 1 - lo) & (v >= lo) & (v <= self.height - 1 - lo))

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Undistorted normalized coordinates (N, 2) of distorted pixels (N, 2)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        if self.distortion_model == "none":
            return (uv - self.K[:2, 2]) / self.K[[0, 1], [0, 1]]
        src = np.ascontiguousarray(uv.reshape(-1, 1, 2))
        if self.distortion_model == "radtan":
            return _undistort_radtan(src, self.K, self.coefficients).reshape(-1, 2)
        return _undistort_fisheye(src, self.K, self.coefficients).reshape(-1, 2)

    def _distort(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted normalized coordinates and the mask of points in the monotonic range."""
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        if self.distortion_model == "none":
            return xy.copy(), np.ones(len(xy), dtype=bool)
        if self.distortion_model == "radtan":
            k1, k2, p1, p2 = self.coefficients
            radial = 1.0 + k1 * r2 + k2 * r2 * r2
            xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            return np.stack([xd, yd], axis=1), r2 < _radtan_max_r2(*self.coefficients[:2])
        r = np.sqrt(r2)
        theta = np.arctan(r)
        t2 = theta * theta
        k1, k2, k3, k4 = self.coefficients
        theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
        return xy * scale[:, None], t2 < _fisheye_max_theta2(*self.coefficients)


def _smallest_positive_root(poly_in_s: list[float]) -> float:
    """Smallest real positive root of a polynomial in s (coefficients, highest first)."""
    roots = np.roots(poly_in_s) if any(poly_in_s[:-1]) else np.array([])
    positive = [r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 0]
    return min(positive, default=np.inf)


@lru_cache(maxsize=16)
def _radtan_max_r2(k1: float, k2: float) -> float:
    """r² where d/dr [r (1 + k1 r² + k2 r⁴)] = 1 + 3 k1 s + 5 k2 s² first vanishes."""
    return _smallest_positive_root([5.0 * k2, 3.0 * k1, 1.0])


@lru_cache(maxsize=16)
def _fisheye_max_theta2(k1: float, k2: float, k3: float, k4: float) -> float:
    """θ² where the equidistant θ_d(θ) stops increasing, capped at (π/2)²."""
    root = _smallest_positive_root([9.0 * k4, 7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0])
    return min(root, (np.pi / 2) ** 2)


def _undistort_radtan(src: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    # OpenCV 4 takes criteria only through undistortPointsIter; OpenCV 5 dropped that
    # function and added a criteria argument to undistortPoints.
    iterative = getattr(cv2, "undistortPointsIter", None)
    if iterative is not None:
        return iterative(src, K, D, None, None, UNDISTORT_CRITERIA)
    return cv2.undistortPoints(src, K, D, criteria=UNDISTORT_CRITERIA)


@lru_cache(maxsize=1)
def _fisheye_takes_criteria() -> bool:
    """Older OpenCV 4 releases have no criteria argument on fisheye.undistortPoints."""
    probe = np.zeros((1, 1, 2))
    try:
        cv2.fisheye.undistortPoints(probe, np.eye(3), np.zeros(4), criteria=UNDISTORT_CRITERIA)
    except (TypeError, cv2.error):
        return False
    return True


def _undistort_fisheye(src: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    if _fisheye_takes_criteria():
        return cv2.fisheye.undistortPoints(src, K, D, criteria=UNDISTORT_CRITERIA)
    return cv2.fisheye.undistortPoints(src, K, D)
