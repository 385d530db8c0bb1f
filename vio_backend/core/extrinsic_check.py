"""Does ``camera.T_BC``'s rotation match what the images and the gyro show?

A rotation of the rig turns the camera by the same angle about the same axis, seen from
the camera: R_B0B1 = R_BC R_C0C1 R_BCᵀ. The gyro gives R_B0B1 between two images, the
images' essential matrix gives R_C0C1, so every turn of the rig tests the configured
R_BC (turns about different axes would fix it: the hand-eye problem, as VINS-Mono's
initial extrinsic rotation solves it; a yawing flight's turns do not). The check only
reports: a wrong extrinsic, such as Kalibr's T_cam_imu given where T_imu_cam (T_BC) is
meant, otherwise shows only as tracks that the gates refuse and an estimate that drifts.

It looks at pairs of images at least ``MIN_TURN_DEG`` apart in rotation, within
``MAX_SPAN_NS`` of each other, until ``PAIRS`` of them are in; then it judges once.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import so3_exp, so3_log
from .types import FeatureFrame

MIN_TURN_DEG = 4.0  # a pair of images this far apart in rotation tests R_BC
MAX_SPAN_NS = 1_500_000_000  # a slower turn starts a new pair: tracks would be lost
MIN_COMMON_TRACKS = 20
MIN_INLIERS = 15
RANSAC_PX = 1.5
PAIRS = 15
# of each turn's angle, what the configured R_BC leaves unexplained (median over the
# turns): about 0.07 with a good calibration, 0.6 and more for an inverted one
MAX_UNEXPLAINED = 0.25


@dataclass(frozen=True)
class ExtrinsicVerdict:
    """The check's outcome: over ``pairs`` turns, the median angle between the gyro's
    rotation and the images' mapped by the configured R_BC (``residual_deg``), the same
    with the configured transform inverted (``inverse_residual_deg``), and the gyro bias
    fitted with the first [rad/s]. The residual grows with the turns' angles: a wrong
    axis shows as a fraction of each turn, so the check catches a gross error (an
    inverted or mistyped transform, a camera mounted otherwise than configured), not a
    degree of miscalibration (3° gave 0.41° against 0.34°)."""

    pairs: int
    residual_deg: float
    inverse_residual_deg: float
    gyro_bias: np.ndarray
    unexplained: float  # median of residual / turn angle
    inverse_unexplained: float

    @property
    def ok(self) -> bool:
        return self.unexplained <= MAX_UNEXPLAINED

    @property
    def message(self) -> str:
        if self.ok:
            return (f"camera.T_BC's rotation agrees with the images and the gyro "
                    f"({self.residual_deg:.2f} deg median over {self.pairs} turns)")
        hint = (f"; inverted it fits ({self.inverse_residual_deg:.2f} deg): was T_CB "
                f"(Kalibr's T_cam_imu) given?" if self.inverse_unexplained <= MAX_UNEXPLAINED
                else "")
        return (f"camera.T_BC's rotation disagrees with the images and the gyro by "
                f"{self.residual_deg:.1f} deg ({100 * self.unexplained:.0f} % of the turns, "
                f"median over {self.pairs} of them){hint}")


class ExtrinsicCheck:
    """Feed every cam0 image with the gyro since the one before (``add``); ``verdict`` is
    set once enough turns were seen."""

    def __init__(self, R_BC: np.ndarray) -> None:
        self.R_BC = np.asarray(R_BC, dtype=float)
        self.verdict: ExtrinsicVerdict | None = None
        self._anchor: FeatureFrame | None = None
        self._R_gyro = np.eye(3)  # body rotation from the anchor to the newest image
        self._last_t_ns: int | None = None
        # (gyro's R_B0B1, images' R_C0C1, span [s]) of every turn seen
        self._turns: list[tuple[np.ndarray, np.ndarray, float]] = []

    @property
    def last_t_ns(self) -> int | None:
        """The stamp of the image before the next one: the gyro is wanted from here."""
        return None if self.verdict is not None else self._last_t_ns

    def add(self, frame: FeatureFrame, t_ns: np.ndarray | None = None,
            gyro: np.ndarray | None = None) -> None:
        """One image, and the gyro samples (stamps, rates) from the image before it to
        this one (None for the first image, or after a gap). The gyro's bias is fitted
        with the verdict, so the rates are the raw ones."""
        if self.verdict is not None:
            return
        self._last_t_ns = frame.t_ns
        if self._anchor is None or t_ns is None or len(t_ns) < 2:
            self._restart(frame)
            return
        # one image interval turns the rig by a few degrees at most: the exponential of the
        # summed increments differs from their product by far less than the check sees
        increment = (gyro[:-1] * (np.diff(t_ns) * 1e-9)[:, None]).sum(axis=0)
        self._R_gyro = self._R_gyro @ so3_exp(increment)
        if frame.t_ns - self._anchor.t_ns > MAX_SPAN_NS:
            self._restart(frame)
            return
        if np.degrees(np.linalg.norm(so3_log(self._R_gyro))) < MIN_TURN_DEG:
            return
        R_C0C1 = image_rotation(self._anchor, frame)
        if R_C0C1 is not None:
            self._turns.append((self._R_gyro, R_C0C1, (frame.t_ns - self._anchor.t_ns) * 1e-9))
            if len(self._turns) >= PAIRS:
                self.verdict = judge(self.R_BC, self._turns)
        self._restart(frame)

    def _restart(self, frame: FeatureFrame) -> None:
        self._anchor = frame
        self._R_gyro = np.eye(3)


def image_rotation(first: FeatureFrame, second: FeatureFrame) -> np.ndarray | None:
    """R_C0C1, the camera's rotation from ``first`` to ``second`` by the essential matrix
    of their common tracks (normalized coordinates), or None when too few agree."""
    common, i0, i1 = np.intersect1d(np.asarray(first.ids), np.asarray(second.ids),
                                    return_indices=True)
    if len(common) < MIN_COMMON_TRACKS:
        return None
    x0 = np.asarray(first.xy, dtype=np.float64).reshape(-1, 2)[i0]
    x1 = np.asarray(second.xy, dtype=np.float64).reshape(-1, 2)[i1]
    try:
        # the threshold in normalized units for a focal length of about 460 px
        E, mask = cv2.findEssentialMat(x0, x1, np.eye(3), cv2.RANSAC, 0.999, RANSAC_PX / 460.0)
        if E is None or E.shape[0] < 3 or mask is None or int(mask.sum()) < MIN_INLIERS:
            return None
        R_a, R_b, _ = cv2.decomposeEssentialMat(E[:3])
    except cv2.error:  # a degenerate configuration (all points on a line, repeated)
        return None
    # E gives two rotations, the second turned by 180° about the baseline; a turn of the
    # few degrees checked here is the smaller one. (recoverPose's cheirality test would
    # pick it too, but refuses a turn with little translation: its points lie too far.)
    R = min((R_a, R_b), key=lambda r: np.linalg.norm(so3_log(r)))
    return R.T  # E's rotation maps first-camera points into the second: R_C1C0


def residuals_deg(R_BC: np.ndarray, turns: list[tuple[np.ndarray, np.ndarray, float]]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per turn, the angle [deg] between the gyro's rotation and the image's mapped by
    R_BC, once the gyro bias that fits them best is taken out; and that bias [rad/s].
    A bias b turns the integrated gyro by Exp(b Δt), so its share of each residual
    Log(R_gᵀ R_BC R_c R_BCᵀ) is −b Δt."""
    e = np.array([so3_log(R_g.T @ R_BC @ R_c @ R_BC.T) for R_g, R_c, _ in turns])
    dt = np.array([span for _, _, span in turns])
    bias = -(e * dt[:, None]).sum(axis=0) / float(np.sum(dt ** 2))
    return np.degrees(np.linalg.norm(e + bias * dt[:, None], axis=1)), bias


def judge(R_BC: np.ndarray, turns: list[tuple[np.ndarray, np.ndarray, float]]
          ) -> ExtrinsicVerdict:
    angles = np.array([np.degrees(np.linalg.norm(so3_log(R_g))) for R_g, _, _ in turns])
    residual, bias = residuals_deg(R_BC, turns)
    inverse, _ = residuals_deg(R_BC.T, turns)
    return ExtrinsicVerdict(len(turns), float(np.median(residual)), float(np.median(inverse)),
                            bias, float(np.median(residual / angles)),
                            float(np.median(inverse / angles)))
