"""Detecting that the rig is at rest, from IMU statistics that survive rotor vibration.

On a real MAV at rest the raw samples are far from quiet (EuRoC V1_01: accelerometer std up
to 1 m/s², gyro std up to 0.08 rad/s), so per-sample spread cannot tell rest from motion.
Means over half-windows can: vibration averages out, while motion shows as a change of
the mean specific force (the rig accelerates or tilts) or of the mean rate (it turns).
The specific-force norm must also match gravity, which rules out steady acceleration.

Constant velocity is invisible to an IMU: a slow cruise with gentle turns passes every
test above. So when feature frames cover the window, rest also needs the images to agree:
the tracks seen at both ends of the window have not moved (:func:`window_flow_px`).
Without images the IMU's answer stands, and the check says it was the IMU alone.

In flight the gyro bias is known, so the check can take the rotation the gyro measured
out of the tracks first: a rig that rests while its rotors tilt it by a few tenths of a
degree moves the tracks by a few pixels without moving at all, while a cruise's flow comes
from its translation, which no rotation explains.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from .config import Config
from .geometry import so3_exp, so3_exp_many
from .types import FeatureFrame

# A frame with fewer features than this says nothing about the scene (a blank image).
MIN_FRAME_FEATURES = 5
# Tracks seen at both ends of the window needed to judge the flow; at rest tracks persist.
MIN_COMMON_TRACKS = 5
# The head and the tail of the window are its first and last quarter: each track's
# position there is the median over those frames, so one noisy or outlying measurement
# neither fakes motion nor hides it (a single frame pair with 1 px noise shows a median
# displacement of 1.7 px at rest; medians over the quarters bring it to about 1.1 px).
END_FRACTION = 0.25


@dataclass(frozen=True)
class RestCheck:
    """The outcome of one window, with the reason when it is not at rest."""

    at_rest: bool
    reason: str
    mean_acc: np.ndarray
    mean_gyro: np.ndarray
    by_images: bool = False  # the images confirmed the IMU's answer (else the IMU alone)
    flow_px: float | None = None  # median feature displacement over the window, if seen


class RestDetector:
    """Applies the ``init.*`` thresholds to a window of IMU samples and the feature frames
    received over it (``add_frame``)."""

    def __init__(self, cfg: Config) -> None:
        self.window_ns = int(cfg["init.rest_window_s"] * 1e9)
        self.gravity = cfg["imu.gravity"]
        self.acc_norm_tol = cfg["init.acc_norm_tolerance"]
        self.acc_drift = cfg["init.acc_mean_drift"]
        self.gyro_drift = cfg["init.gyro_mean_drift"]
        self.gyro_max = cfg["init.gyro_mean_max"]
        self.max_flow_px = cfg["init.rest_max_flow_px"]
        self.focal = np.asarray(cfg["camera.intrinsics"][:2], dtype=float)
        self.R_BC = cfg.T_BC[:3, :3]
        self._frames: deque[FeatureFrame] = deque()

    def add_frame(self, frame: FeatureFrame) -> None:
        """Remember an image's tracks for the windows that will contain it."""
        self._frames.append(frame)
        while self._frames and self._frames[0].t_ns < frame.t_ns - 2 * self.window_ns:
            self._frames.popleft()

    def clear(self) -> None:
        """Forget the frames (a reset)."""
        self._frames.clear()

    def check(self, t_ns: np.ndarray, acc: np.ndarray, gyro: np.ndarray,
              gyro_bias: np.ndarray | None = None) -> RestCheck:
        """Is the rig at rest over these samples (expected to span ``window_ns``), and do
        the frames received over the same span agree? With ``gyro_bias`` (in flight, where
        it is estimated) the frames' tracks are first rotated by the gyro's rotation to
        the window's end, so only a translation counts as motion."""
        imu = self._check_imu(t_ns, acc, gyro)
        if not imu.at_rest:
            return imu
        end = int(t_ns[-1])
        frames = [f for f in self._frames if end - self.window_ns <= f.t_ns <= end]
        if gyro_bias is not None:
            frames = self._derotated(frames, t_ns, gyro - np.asarray(gyro_bias, dtype=float))
        flow = window_flow_px(frames, end - self.window_ns, end, self.focal)
        if flow is None:
            if frames and len(frames[-1]) >= MIN_FRAME_FEATURES:
                return RestCheck(False, "images do not cover the rest window yet",
                                 imu.mean_acc, imu.mean_gyro)
            return RestCheck(True, "at rest by the IMU alone", imu.mean_acc, imu.mean_gyro)
        if flow > self.max_flow_px:
            why = ("the tracks do not persist over the window" if not np.isfinite(flow)
                   else f"the features moved by {flow:.1f} px")
            return RestCheck(False, why, imu.mean_acc, imu.mean_gyro, flow_px=flow)
        return RestCheck(True, "at rest", imu.mean_acc, imu.mean_gyro, True, flow)

    def _derotated(self, frames: list[FeatureFrame], t_ns: np.ndarray,
                   rate: np.ndarray) -> list[FeatureFrame]:
        """The frames with each track rotated into the camera at the last IMU sample, by
        the bias-corrected gyro ``rate`` integrated from the frame's stamp."""
        if not frames:
            return frames
        # R_B0_Bk at every sample, from the products of the rate over each interval
        steps = so3_exp_many(rate[:-1] * (np.diff(t_ns) * 1e-9)[:, None])
        R = np.empty((len(t_ns), 3, 3))
        R[0] = np.eye(3)
        for k in range(1, len(t_ns)):
            R[k] = R[k - 1] @ steps[k - 1]
        R_end = R[-1]
        out = []
        for f in frames:
            k = min(int(np.searchsorted(t_ns, f.t_ns)), len(t_ns) - 1)
            R_CeC = self.R_BC.T @ R_end.T @ R[k] @ self.R_BC
            xy = np.asarray(f.xy, dtype=float).reshape(-1, 2)
            bearings = np.column_stack([xy, np.ones(len(xy))]) @ R_CeC.T
            ahead = bearings[:, 2] > 1e-6
            keep = np.flatnonzero(ahead)
            moved = bearings[keep, :2] / bearings[keep, 2:]
            out.append(FeatureFrame(f.t_ns, np.asarray(f.ids)[keep], moved))
        return out

    def _check_imu(self, t_ns: np.ndarray, acc: np.ndarray, gyro: np.ndarray) -> RestCheck:
        """The IMU's half of the test: window statistics that survive vibration."""
        if len(t_ns) < 10 or t_ns[-1] - t_ns[0] < 0.9 * self.window_ns:
            return RestCheck(False, "not enough IMU data yet", np.zeros(3), np.zeros(3))
        mean_acc = acc.mean(axis=0)
        mean_gyro = gyro.mean(axis=0)
        half = len(t_ns) // 2
        acc_change = np.linalg.norm(acc[:half].mean(axis=0) - acc[half:].mean(axis=0))
        gyro_change = np.linalg.norm(gyro[:half].mean(axis=0) - gyro[half:].mean(axis=0))
        norm_error = abs(np.linalg.norm(mean_acc) - self.gravity)
        if norm_error > self.acc_norm_tol:
            reason = f"specific force {np.linalg.norm(mean_acc):.2f} m/s^2 is not gravity"
        elif acc_change > self.acc_drift:
            reason = f"mean specific force changes by {acc_change:.2f} m/s^2"
        elif gyro_change > self.gyro_drift:
            reason = f"mean rotation rate changes by {gyro_change:.3f} rad/s"
        elif np.linalg.norm(mean_gyro) > self.gyro_max:
            reason = f"rotating at {np.linalg.norm(mean_gyro):.2f} rad/s"
        else:
            return RestCheck(True, "at rest", mean_acc, mean_gyro)
        return RestCheck(False, reason, mean_acc, mean_gyro)


def window_flow_px(frames: list[FeatureFrame], t0_ns: int, t1_ns: int,
                   focal: np.ndarray) -> float | None:
    """Median displacement [px of the ideal pinhole] of the tracks seen in both the head
    (first quarter) and the tail (last quarter) of [t0, t1], each end a per-track median
    position; inf when too few tracks are seen at both ends; None when the frames do not
    cover both ends with features (no images, or a blank camera)."""
    span = END_FRACTION * (t1_ns - t0_ns)
    head = _positions([f for f in frames if f.t_ns <= t0_ns + span])
    tail = _positions([f for f in frames if f.t_ns >= t1_ns - span])
    if head is None or tail is None:
        return None
    common = head.keys() & tail.keys()
    if len(common) < MIN_COMMON_TRACKS:
        return float("inf")
    moved = np.array([(tail[i] - head[i]) * focal for i in common])
    return float(np.median(np.linalg.norm(moved, axis=1)))


def _positions(frames: list[FeatureFrame]) -> dict[int, np.ndarray] | None:
    """Per track id, the median of its normalized positions over ``frames``; None when
    no frame has enough features to stand for the scene."""
    frames = [f for f in frames if len(f) >= MIN_FRAME_FEATURES]
    if not frames:
        return None
    ids = np.concatenate([np.asarray(f.ids, dtype=np.int64) for f in frames])
    xy = np.concatenate([np.asarray(f.xy, dtype=float).reshape(-1, 2) for f in frames])
    unique, counts = np.unique(ids, return_counts=True)
    starts = np.cumsum(counts) - counts  # of each id's run, once sorted by id
    # each coordinate sorted within its id: the median is the middle (or the mean of the
    # two middle) of each run, as np.median of the group
    median = np.empty((len(unique), 2))
    for c in range(2):
        ordered = xy[np.lexsort((xy[:, c], ids)), c]
        median[:, c] = 0.5 * (ordered[starts + (counts - 1) // 2] + ordered[starts + counts // 2])
    return dict(zip(unique.tolist(), median))


def gravity_aligned_rotation(mean_acc: np.ndarray) -> np.ndarray:
    """R_WB that maps the measured specific force direction onto world +z.

    At rest the accelerometer reads -g expressed in the body, i.e. "up". The rotation is
    the shortest arc from that direction to +z; its heading is the gauge choice "yaw 0"
    (yaw is unobservable, and Euler yaw is undefined for an IMU mounted x-up as on EuRoC).
    """
    a = np.asarray(mean_acc, dtype=float)
    a = a / np.linalg.norm(a)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(a, z)
    s = np.linalg.norm(axis)
    c = float(np.dot(a, z))
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return so3_exp(axis / s * np.arctan2(s, c))
