"""Feature-track synthesis: what a KLT-style front-end would publish for a landmark map.

For each image, landmarks are projected through the camera model (pose T_WC = T_WB · T_BC);
existing tracks continue while their landmark stays in view and is not lost (a random
per-frame loss with a configurable mean lifetime models occlusion and tracker failure);
new tracks are spawned on visible untracked landmarks, filling the emptiest cells of an
image grid first (as trackers enforce a minimum distance between features), until the
target count is reached. Track ids are never reused: a re-detected landmark gets a new id.

Measurements are the true distorted pixel plus Gaussian noise; a configurable fraction are
outliers, replaced by a uniformly random pixel. Normalized coordinates come from the
camera model's undistortion of the measured pixel, exactly as a real front-end computes
them, and velocities are finite differences of those between consecutive images (0 on a
track's first observation, as in VINS-Mono).

Stereo (:func:`add_cam1`) follows a VINS-Fusion front-end: tracks live in cam0, and in
every image each cam0 feature whose landmark cam1 sees (in front, inside the image with the
border) is matched into cam1 and reported again with the same id and camera id 1, unless
the left-right match fails (a random fraction per image). Its cam1 pixel gets noise and
outliers of its own, its normalized coordinates come from cam1's undistortion and its
velocity from cam1's previous image.
"""
from __future__ import annotations

import heapq
from dataclasses import dataclass, field, replace
from typing import Iterable, Iterator

import numpy as np

from ..core.camera import CameraModel
from ..core.types import FeatureFrame


@dataclass(frozen=True)
class TrackParams:
    """Front-end behaviour: ``target_per_frame`` tracks per image, mean track lifetime in
    images (random loss), pixel noise σ, outlier fraction, spawn grid (columns, rows) and
    a border in pixels where no feature is detected."""

    target_per_frame: int = 120
    mean_lifetime_frames: float = 30.0
    pixel_noise: float = 1.0
    outlier_fraction: float = 0.0
    grid: tuple[int, int] = (8, 6)
    border_px: float = 3.0

    def __post_init__(self) -> None:
        if self.target_per_frame < 1:
            raise ValueError(f"target_per_frame must be >= 1, got {self.target_per_frame}")
        if self.mean_lifetime_frames < 1.0:
            raise ValueError(f"mean_lifetime_frames must be >= 1, got {self.mean_lifetime_frames}")
        if self.pixel_noise < 0.0:
            raise ValueError(f"pixel_noise must be >= 0, got {self.pixel_noise}")
        if not 0.0 <= self.outlier_fraction < 1.0:
            raise ValueError(f"outlier_fraction must be in [0, 1), got {self.outlier_fraction}")


@dataclass(frozen=True)
class StereoParams:
    """The left-right matching of a stereo front-end: in every image a fraction
    ``unmatched_fraction`` of the cam0 features visible in cam1 get no cam1 row (the match
    failed in that image). Noise, outliers and the border are those of :class:`TrackParams`,
    drawn independently per camera."""

    unmatched_fraction: float = 0.1

    def __post_init__(self) -> None:
        if not 0.0 <= self.unmatched_fraction <= 1.0:
            raise ValueError(f"unmatched_fraction must be in [0, 1], got "
                             f"{self.unmatched_fraction}")


@dataclass(frozen=True)
class SyntheticFrame:
    """The tracks of one image, with the truth behind them.

    ``uv`` measured (noisy, possibly outlier) distorted pixels; ``xy`` their undistorted
    normalized coordinates; ``velocity`` normalized-coordinate velocity [1/s];
    ``landmark_ids`` which landmark each track follows; ``uv_true`` the noise-free pixel;
    ``outlier`` which measurements are outliers; ``camera_ids`` which camera each row is
    of (0 without stereo; with stereo a cam1 row follows the cam0 row of its id).
    """

    t_ns: int
    ids: np.ndarray
    uv: np.ndarray
    xy: np.ndarray
    velocity: np.ndarray
    landmark_ids: np.ndarray
    uv_true: np.ndarray
    outlier: np.ndarray
    camera_ids: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.camera_ids is None:
            object.__setattr__(self, "camera_ids", np.zeros(len(self.ids), dtype=np.int64))

    def __len__(self) -> int:
        return len(self.ids)

    def to_feature_frame(self) -> FeatureFrame:
        return FeatureFrame(self.t_ns, self.ids, self.xy, self.camera_ids)

    def of_camera(self, camera: int) -> "SyntheticFrame":
        """The rows of one camera."""
        keep = self.camera_ids == camera
        return SyntheticFrame(self.t_ns, self.ids[keep], self.uv[keep], self.xy[keep],
                              self.velocity[keep], self.landmark_ids[keep],
                              self.uv_true[keep], self.outlier[keep], self.camera_ids[keep])


class _Spawner:
    """Chooses new tracks: always from the grid cell with the fewest tracks so far."""

    def __init__(self, camera: CameraModel, grid: tuple[int, int]) -> None:
        self.camera = camera
        self.grid = grid

    def cells(self, uv: np.ndarray) -> np.ndarray:
        cols, rows = self.grid
        c = np.clip((uv[:, 0] / self.camera.width * cols).astype(int), 0, cols - 1)
        r = np.clip((uv[:, 1] / self.camera.height * rows).astype(int), 0, rows - 1)
        return r * cols + c

    def choose(self, tracked_uv: np.ndarray, candidates: np.ndarray, candidate_uv: np.ndarray,
               count: int, rng: np.random.Generator) -> np.ndarray:
        """Up to ``count`` of ``candidates`` (landmark ids), spread over the grid."""
        if count <= 0 or len(candidates) == 0:
            return np.zeros(0, dtype=np.int64)
        n_cells = self.grid[0] * self.grid[1]
        occupancy = np.bincount(self.cells(tracked_uv), minlength=n_cells)
        order = rng.permutation(len(candidates))
        cand_cells = self.cells(candidate_uv[order])
        pools: dict[int, list[int]] = {}
        for index, cell in zip(order, cand_cells):
            pools.setdefault(int(cell), []).append(int(index))
        heap = [(int(occupancy[cell]), float(rng.random()), cell) for cell in pools]
        heapq.heapify(heap)
        chosen: list[int] = []
        while heap and len(chosen) < count:
            occ, tie, cell = heapq.heappop(heap)
            chosen.append(pools[cell].pop())
            if pools[cell]:
                heapq.heappush(heap, (occ + 1, tie, cell))
        return candidates[np.array(chosen, dtype=np.int64)]


def synthesize_tracks(landmarks: np.ndarray, t_ns: np.ndarray, R_WB: np.ndarray,
                      p_WB: np.ndarray, camera: CameraModel, T_BC: np.ndarray,
                      params: TrackParams, rng: np.random.Generator) -> Iterator[SyntheticFrame]:
    """One :class:`SyntheticFrame` per image stamp ``t_ns`` (N,), body poses R_WB (N, 3, 3)
    and p_WB (N, 3). Deterministic given ``rng``'s seed."""
    landmarks = np.asarray(landmarks, dtype=float)
    R_BC, t_BC = T_BC[:3, :3], T_BC[:3, 3]
    spawner = _Spawner(camera, params.grid)
    lose_p = 1.0 / params.mean_lifetime_frames
    active: dict[int, int] = {}          # landmark id -> track id
    previous_xy: dict[int, np.ndarray] = {}  # track id -> xy at the previous image
    next_id = 0
    previous_t: int | None = None
    for t, R, p in zip(np.asarray(t_ns, dtype=np.int64), R_WB, p_WB):
        R_WC = R @ R_BC
        p_WC = p + R @ t_BC
        uv_all, valid = camera.project((landmarks - p_WC) @ R_WC)  # rows: R_WCᵀ (L − p)
        valid &= camera.in_image(uv_all, params.border_px)

        # Tracks continue while in view and not lost; a landmark whose track ended in this
        # image is not re-detected in the same image.
        before = np.fromiter(active, dtype=np.int64, count=len(active))
        kept = [lm for lm in active if valid[lm] and rng.random() >= lose_p]
        active = {lm: active[lm] for lm in kept}
        tracked = np.array(kept, dtype=np.int64)
        untracked = np.setdiff1d(np.flatnonzero(valid), before)
        new = spawner.choose(uv_all[tracked], untracked, uv_all[untracked],
                             params.target_per_frame - len(tracked), rng)
        for lm in new:
            active[int(lm)] = next_id
            next_id += 1

        landmark_ids = np.array(list(active), dtype=np.int64)
        ids = np.array([active[lm] for lm in landmark_ids], dtype=np.int64)
        order = np.argsort(ids)
        landmark_ids, ids = landmark_ids[order], ids[order]
        yield _measure(int(t), ids, landmark_ids, uv_all[landmark_ids], camera, params,
                       previous_xy, previous_t, rng)
        previous_t = int(t)


def _measure(t_ns: int, ids: np.ndarray, landmark_ids: np.ndarray, uv_true: np.ndarray,
             camera: CameraModel, params: TrackParams, previous_xy: dict[int, np.ndarray],
             previous_t: int | None, rng: np.random.Generator) -> SyntheticFrame:
    """Noisy measurements, outliers, normalized coordinates and velocities of one image;
    updates ``previous_xy`` for the next image."""
    n = len(ids)
    uv = uv_true + rng.standard_normal((n, 2)) * params.pixel_noise
    outlier = rng.random(n) < params.outlier_fraction
    uv[outlier] = rng.uniform([0.0, 0.0], [camera.width - 1.0, camera.height - 1.0],
                              (int(outlier.sum()), 2))
    uv[:, 0] = np.clip(uv[:, 0], 0.0, camera.width - 1.0)
    uv[:, 1] = np.clip(uv[:, 1], 0.0, camera.height - 1.0)
    xy = camera.undistort(uv)
    velocity = np.zeros((n, 2))
    if previous_t is not None:
        dt = (t_ns - previous_t) / 1e9
        for i, track in enumerate(ids):
            before = previous_xy.get(int(track))
            if before is not None:
                velocity[i] = (xy[i] - before) / dt
    previous_xy.clear()
    previous_xy.update({int(track): xy[i] for i, track in enumerate(ids)})
    return SyntheticFrame(t_ns, ids, uv, xy, velocity, landmark_ids, uv_true, outlier)


class Cam1Matcher:
    """The left-right matching of a stereo front-end, one image after the other.

    :meth:`match` takes the cam0 tracks of an image (track ids and the world points they
    follow) and returns cam1's rows for them; it remembers cam1's coordinates for the next
    image's velocities (0 when the previous image had no cam1 row of the track).
    """

    def __init__(self, camera: CameraModel, T_BC: np.ndarray, params: TrackParams,
                 stereo: StereoParams, rng: np.random.Generator) -> None:
        self.camera = camera
        self.R_BC = np.asarray(T_BC, dtype=float)[:3, :3]
        self.t_BC = np.asarray(T_BC, dtype=float)[:3, 3]
        self.params = params
        self.stereo = stereo
        self.rng = rng
        self.previous_xy: dict[int, np.ndarray] = {}
        self.previous_t: int | None = None

    def match(self, t_ns: int, R_WB: np.ndarray, p_WB: np.ndarray, ids: np.ndarray,
              points_W: np.ndarray, landmark_ids: np.ndarray) -> SyntheticFrame:
        """cam1's rows (``camera_ids`` 1) for the cam0 tracks ``ids`` whose world points
        are ``points_W`` (N, 3); ``landmark_ids`` are carried along for the truth."""
        R_WC = R_WB @ self.R_BC
        p_WC = p_WB + R_WB @ self.t_BC
        points_W = np.asarray(points_W, dtype=float).reshape(-1, 3)
        uv_true, visible = self.camera.project((points_W - p_WC) @ R_WC)
        visible &= self.camera.in_image(uv_true, self.params.border_px)
        matched = self.rng.random(len(ids)) >= self.stereo.unmatched_fraction
        keep = visible & matched
        frame = _measure(int(t_ns), np.asarray(ids)[keep], np.asarray(landmark_ids)[keep],
                         uv_true[keep], self.camera, self.params, self.previous_xy,
                         self.previous_t, self.rng)
        self.previous_t = int(t_ns)
        return replace(frame, camera_ids=np.ones(len(frame), dtype=np.int64))


def merge_cameras(cam0: SyntheticFrame, cam1: SyntheticFrame) -> SyntheticFrame:
    """One frame of both cameras' rows: each cam1 row right after the cam0 row of its id
    (the cam0 rows keep their order)."""
    rows0 = np.arange(len(cam0))
    position = {int(track): k for k, track in enumerate(cam0.ids)}
    after = np.array([position[int(track)] for track in cam1.ids], dtype=float) + 0.5
    order = np.argsort(np.concatenate([rows0.astype(float), after]), kind="stable")

    def both(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.concatenate([a, b])[order]

    return SyntheticFrame(cam0.t_ns, both(cam0.ids, cam1.ids), both(cam0.uv, cam1.uv),
                          both(cam0.xy, cam1.xy), both(cam0.velocity, cam1.velocity),
                          both(cam0.landmark_ids, cam1.landmark_ids),
                          both(cam0.uv_true, cam1.uv_true), both(cam0.outlier, cam1.outlier),
                          both(cam0.camera_ids, cam1.camera_ids))


def add_cam1(frames: Iterable[SyntheticFrame], landmarks: np.ndarray, R_WB: np.ndarray,
             p_WB: np.ndarray, camera: CameraModel, T_BC1: np.ndarray, params: TrackParams,
             stereo: StereoParams, rng: np.random.Generator) -> Iterator[SyntheticFrame]:
    """The cam0 ``frames`` with cam1's rows added (body poses R_WB, p_WB at the frames'
    stamps; ``camera`` and ``T_BC1`` cam1's model and extrinsic). The cam0 rows are left
    exactly as they were; cam1's randomness comes from ``rng`` alone."""
    matcher = Cam1Matcher(camera, T_BC1, params, stereo, rng)
    landmarks = np.asarray(landmarks, dtype=float)
    for frame, R, p in zip(frames, R_WB, p_WB):
        cam1 = matcher.match(frame.t_ns, R, p, frame.ids, landmarks[frame.landmark_ids],
                             frame.landmark_ids)
        yield merge_cameras(frame, cam1)
