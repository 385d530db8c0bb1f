"""cam1 rows for an existing monocular bag (``vio-backend simulate --from-bag BAG --stereo``).

A bag holds no landmark map, so the point behind each cam0 track is triangulated from the
track's own rows with the bag's ground truth (``/groundtruth``, body poses; camera poses
T_WC0 = T_WB · T_BC0 with the configuration's ``camera.T_BC``). That point then plays the
landmark: cam1 (``camera1.*``) sees it as in a recording (:class:`Cam1Matcher`: visibility,
failed matches, noise and outliers of its own). A track gets no cam1 rows when its rows do
not fix the point: fewer than two rows that agree with one point (in front of their
cameras, within :data:`GATE_PX`), or less than :data:`MIN_PARALLAX_DEG` between their
rays (a rig at rest, a short track).

The cam0 rows are left exactly as they were; each cam1 row follows the cam0 row of its id
in the same message. ``/cam1/camera_info`` follows each ``/cam0/camera_info`` and the
``/tf_static`` messages holding imu0 -> cam0 also get imu0 -> cam1.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.camera import CameraModel
from ..io import messages as msgs
from ..io.groundtruth import Trajectory
from .bag_maker import CAM1_INFO, StreamMessage, with_cam1_info, with_cam1_transform
from .features import Cam1Matcher, StereoParams, SyntheticFrame, TrackParams

TOPIC_FEATURES = "/cam0/features"
TOPIC_GT = "/groundtruth"
GATE_PX = 5.0             # a row farther than this from the track's point is not used
MIN_PARALLAX_DEG = 1.0    # between the most different rays of a track
GAUSS_NEWTON_STEPS = 5
TF_TOLERANCE = 1e-6       # bag extrinsic vs configuration, per matrix entry


@dataclass(frozen=True)
class Cam1Summary:
    """What :func:`add_cam1_to_stream` did: tracks whose point could be triangulated, of
    all tracks, the cam1 rows written and the feature messages with points left as they
    were (malformed, or in the 5-channel unnamed layout, which has no camera id)."""

    tracks: int
    of: int
    rows: int
    left_alone: int = 0


def _column(msg: Any, name: str, names: list[str]) -> np.ndarray | None:
    if name not in names:
        return None
    return np.asarray(msg.channels[names.index(name)].values, dtype=float)


def _layout(msg: Any) -> list[str] | None:
    """The channel names of a feature message (VINS-Fusion's six when unnamed), or None
    for one that cannot take cam1 rows: empty, without ids, with channels of other lengths
    than the points, or unnamed in another layout."""
    if not msg.points or any(len(c.values) != len(msg.points) for c in msg.channels):
        return None
    names = [str(c.name).strip() for c in msg.channels]
    if any(names):
        return names if "id" in names else None
    return list(msgs.VINS_FUSION_ORDER) if len(names) == 6 else None


def _groundtruth(stream: list[StreamMessage]) -> Trajectory:
    poses = [msgs.posestamped_to_pose(item.msg) for item in stream if item.topic == TOPIC_GT]
    stamps, first = np.unique(np.array([p.t_ns for p in poses], dtype=np.int64),
                              return_index=True)
    if len(stamps) < 2:
        raise ValueError("--stereo with --from-bag needs the bag's /groundtruth (the points "
                         "behind the tracks are triangulated with it)")
    return Trajectory(stamps, np.array([poses[i].position for i in first]),
                      np.array([poses[i].quat_xyzw for i in first]))


def _check_extrinsics(stream: list[StreamMessage], T_BC0: np.ndarray,
                      T_BC1: np.ndarray) -> bool:
    """Whether the bag already has imu0 -> cam1; refuses extrinsics that disagree with the
    configuration (the triangulation would use the wrong camera)."""
    has_cam1 = False
    for item in stream:
        if item.topic != "/tf_static":
            continue
        for tf in msgs.transforms_from_msg(item.msg):
            expected = {"cam0": T_BC0, "cam1": T_BC1}.get(tf.child)
            if tf.parent != "imu0" or expected is None:
                continue
            if np.max(np.abs(tf.T_parent_child - expected)) > TF_TOLERANCE:
                key = "camera.T_BC" if tf.child == "cam0" else "camera1.T_BC"
                raise ValueError(f"--stereo: the bag's imu0 -> {tf.child} differs from "
                                 f"{key} of the configuration; pass its calibration with "
                                 "--config")
            has_cam1 |= tf.child == "cam1"
    return has_cam1


def _reprojection_px(R_WC: np.ndarray, p_WC: np.ndarray, xy: np.ndarray, X: np.ndarray,
                     focal: float, min_depth: float) -> np.ndarray:
    """Reprojection errors (M, N) [px] of points X (M, 3) in the N cameras; inf where a
    point is not in front of a camera."""
    P = np.einsum("nji,mnj->mni", R_WC, X[:, None, :] - p_WC[None])
    z = P[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        error = np.linalg.norm(P[..., :2] / z[..., None] - xy[None], axis=2) * focal
    return np.where(z > min_depth, error, np.inf)


def _parallax_deg(rays: np.ndarray) -> float:
    """The largest angle between two of the unit ``rays``."""
    return float(np.degrees(np.arccos(np.clip((rays @ rays.T).min(), -1.0, 1.0))))


def _two_ray_midpoints(d1: np.ndarray, c1: np.ndarray, d2: np.ndarray, c2: np.ndarray
                       ) -> np.ndarray:
    """Midpoints (M, 3) of the closest approach of ray pairs (unit directions d, origins c);
    NaN for parallel pairs."""
    b = np.sum(d1 * d2, axis=1)
    w = c1 - c2
    d, e = np.sum(d1 * w, axis=1), np.sum(d2 * w, axis=1)
    denom = 1.0 - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12, (b * e - d) / denom, np.nan)
        u = np.where(denom > 1e-12, (e - b * d) / denom, np.nan)
    return 0.5 * (c1 + s[:, None] * d1 + c2 + u[:, None] * d2)


def triangulate(R_WC: np.ndarray, p_WC: np.ndarray, xy: np.ndarray, focal: float,
                gate_px: float = GATE_PX, min_parallax_deg: float = MIN_PARALLAX_DEG,
                min_depth: float = 0.1) -> np.ndarray | None:
    """The world point (3,) seen at normalized coordinates ``xy`` (N, 2) from cameras
    R_WC (N, 3, 3), p_WC (N, 3), or None when the rows do not fix one.

    The point of two rows (pairs among up to 8 rows spread over the track) that most rows
    agree with (within ``gate_px``, pixels at ``focal``) starts Gauss-Newton on the
    reprojection error of those rows; rows that then disagree are left out and the point
    solved again. The rows kept must be at least two, in front of their cameras, and their
    rays ``min_parallax_deg`` apart."""
    n = len(xy)
    if n < 2:
        return None
    rays = np.einsum("nij,nj->ni", R_WC, np.column_stack([xy, np.ones(n)]))
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    if _parallax_deg(rays) < min_parallax_deg:
        return None
    spread = np.unique(np.linspace(0, n - 1, min(n, 8)).round().astype(int))
    a, b = np.triu_indices(len(spread), 1)
    a, b = spread[a], spread[b]
    seeds = _two_ray_midpoints(rays[a], p_WC[a], rays[b], p_WC[b])
    seeds = seeds[np.all(np.isfinite(seeds), axis=1)]
    if len(seeds) == 0:
        return None
    errors = _reprojection_px(R_WC, p_WC, xy, seeds, focal, min_depth)
    agree = errors <= gate_px
    score = agree.sum(axis=1) - np.where(agree, errors, 0.0).sum(axis=1) / (gate_px * n + 1)
    best = int(np.argmax(score))
    X, keep = seeds[best], agree[best]
    for _ in range(4):
        if keep.sum() < 2 or _parallax_deg(rays[keep]) < min_parallax_deg:
            return None
        X = _gauss_newton(R_WC[keep], p_WC[keep], xy[keep], X, min_depth)
        error = _reprojection_px(R_WC, p_WC, xy, X[None], focal, min_depth)[0]
        if np.array_equal(error <= gate_px, keep):
            return X
        keep = error <= gate_px
    return None


def _gauss_newton(R_WC: np.ndarray, p_WC: np.ndarray, xy: np.ndarray, X: np.ndarray,
                  min_depth: float) -> np.ndarray:
    """X refined on the normalized reprojection error; stops where a camera would see it
    behind (the gate then sorts the rows out)."""
    R_CW = np.transpose(R_WC, (0, 2, 1))
    for _ in range(GAUSS_NEWTON_STEPS):
        P = np.einsum("nij,nj->ni", R_CW, X - p_WC)
        z = P[:, 2]
        if np.any(z <= min_depth):
            break
        r = (P[:, :2] / z[:, None] - xy).ravel()
        dpi = np.zeros((len(P), 2, 3))
        dpi[:, 0, 0] = dpi[:, 1, 1] = 1.0 / z
        dpi[:, :, 2] = -P[:, :2] / (z * z)[:, None]
        J = np.einsum("nij,njk->nik", dpi, R_CW).reshape(-1, 3)
        step = np.linalg.lstsq(J, r, rcond=None)[0]
        X = X - step
        if np.linalg.norm(step) < 1e-9 * max(1.0, float(np.linalg.norm(X))):
            break
    return X


def add_cam1_to_stream(topics: dict[str, str], stream: list[StreamMessage], cfg: Any,
                       params: TrackParams, stereo: StereoParams, rng: np.random.Generator,
                       types: msgs.MessageTypes
                       ) -> tuple[dict[str, str], list[StreamMessage], Cam1Summary]:
    """The bag ``stream`` (declaring ``topics``) with cam1's rows, camera_info and
    extrinsic added. Raises ValueError for a bag that cannot take them."""
    if TOPIC_FEATURES not in topics:
        raise ValueError("--stereo: the bag has no /cam0/features")
    T_BC0, T_BC1 = cfg.T_BC, cfg.camera_T_BC(1)
    camera0 = CameraModel.from_config(cfg)
    camera1 = CameraModel.from_config(cfg, camera=1)
    has_cam1_tf = _check_extrinsics(stream, T_BC0, T_BC1)
    gt = _groundtruth(stream)
    images = [i for i, item in enumerate(stream) if item.topic == TOPIC_FEATURES]

    # The cam0 rows of every image: (track id, normalized xy), usable rows only.
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []   # ids, xy, row index
    layouts = [_layout(stream[i].msg) for i in images]
    for i, names in zip(images, layouts):
        msg = stream[i].msg
        if names is None:
            rows.append((np.zeros(0, dtype=np.int64), np.zeros((0, 2)),
                         np.zeros(0, dtype=np.int64)))
            continue
        ids = _column(msg, "id", names)
        cams = _column(msg, "camera_id", names)
        if cams is not None and np.any(cams[np.isfinite(cams)] != 0):
            raise ValueError("--stereo: the bag's feature messages already have rows of "
                             "other cameras")
        xy = np.array([(p.x, p.y) for p in msg.points], dtype=float).reshape(-1, 2)
        usable = (np.isfinite(ids) & (ids >= 0) & (ids == np.floor(ids))
                  & np.all(np.isfinite(xy), axis=1))
        _, first = np.unique(ids[usable], return_index=True)   # a repeated id: its first row
        index = np.flatnonzero(usable)[np.sort(first)]
        rows.append((ids[index].astype(np.int64), xy[index], index))

    stamps = np.array([msgs.stamp_to_ns(stream[i].msg.header.stamp) for i in images],
                      dtype=np.int64)
    inside = (stamps >= gt.t_ns[0]) & (stamps <= gt.t_ns[-1])
    poses = gt.interpolate(np.clip(stamps, gt.t_ns[0], gt.t_ns[-1]))
    R_WB, p_WB = poses.rotations(), poses.positions
    R_WC0 = R_WB @ T_BC0[:3, :3]
    p_WC0 = p_WB + R_WB @ T_BC0[:3, 3]

    seen: dict[int, list[tuple[int, np.ndarray]]] = {}
    for k, (ids, xy, _) in enumerate(rows):
        if inside[k]:
            for track, point in zip(ids.tolist(), xy):
                seen.setdefault(track, []).append((k, point))
    points: dict[int, np.ndarray] = {}
    for track, observations in seen.items():
        ks = np.array([k for k, _ in observations])
        X = triangulate(R_WC0[ks], p_WC0[ks], np.array([p for _, p in observations]),
                        float(camera0.K[0, 0]))
        if X is not None:
            points[track] = X
    all_tracks = {int(t) for ids, _, _ in rows for t in ids}

    matcher = Cam1Matcher(camera1, T_BC1, params, stereo, rng)
    out = list(stream)
    written = 0
    for k, i in enumerate(images):
        ids, xy, index = rows[k]
        known = np.array([inside[k] and int(t) in points for t in ids], dtype=bool)
        tracks = ids[known]
        world = np.array([points[int(t)] for t in tracks]).reshape(-1, 3)
        cam1 = matcher.match(int(stamps[k]), R_WB[k], p_WB[k], tracks, world,
                             index[known])
        if layouts[k] is not None:
            out[i] = out[i]._replace(msg=_with_rows(stream[i].msg, layouts[k], cam1, types))
            written += len(cam1)

    out = _with_camera_info(out, camera1, types, CAM1_INFO in topics)
    if not has_cam1_tf:
        out = [item._replace(msg=with_cam1_transform(item.msg, types, T_BC1,
                                                     msgs.stamp_to_ns(
                                                         item.msg.transforms[0].header.stamp)))
               if item.topic == "/tf_static" and _has_cam0(item.msg) else item
               for item in out]
    if CAM1_INFO not in topics:
        topics = with_cam1_info(topics)
    left_alone = sum(names is None and bool(stream[i].msg.points)
                     for i, names in zip(images, layouts))
    return topics, out, Cam1Summary(len(points), len(all_tracks), written, left_alone)


def _has_cam0(msg: Any) -> bool:
    return any(tf.parent == "imu0" and tf.child == "cam0"
               for tf in msgs.transforms_from_msg(msg))


def _with_camera_info(stream: list[StreamMessage], camera1: CameraModel,
                      types: msgs.MessageTypes, already: bool) -> list[StreamMessage]:
    """A /cam1/camera_info right after every /cam0/camera_info (same stamp and log time)."""
    if already:
        return stream
    out: list[StreamMessage] = []
    for item in stream:
        out.append(item)
        if item.topic == "/cam0/camera_info":
            t = msgs.stamp_to_ns(item.msg.header.stamp)
            out.append(StreamMessage(CAM1_INFO, item.log_ns,
                                     msgs.camera_info_msg(types, camera1, t, frame_id="cam1")))
    return out


def _with_rows(msg: Any, names: list[str], cam1: SyntheticFrame,
               types: msgs.MessageTypes) -> Any:
    """A copy of a cam0 feature message (channels ``names``) with cam1's rows, each right
    after the row its ``landmark_ids`` names (the cam0 row index); a ``camera_id`` channel
    is added if the message has none."""
    n = len(msg.points)
    after = np.asarray(cam1.landmark_ids, dtype=np.int64)
    order = np.argsort(np.concatenate([np.arange(n, dtype=float), after + 0.5]),
                       kind="stable")
    source = np.concatenate([np.arange(n), after])[order]   # which cam0 row a row copies
    is_cam1 = np.concatenate([np.zeros(n, bool), np.ones(len(after), bool)])[order]
    slot = np.where(is_cam1, order - n, -1)                  # which cam1 row, for cam1 rows
    values = {"u": cam1.uv[:, 0], "v": cam1.uv[:, 1], "velocity_x": cam1.velocity[:, 0],
              "velocity_y": cam1.velocity[:, 1], "camera_id": np.ones(len(cam1))}
    channels = []
    for channel, name in zip(msg.channels, names):
        column = np.asarray(channel.values, dtype=float)[source]
        if name in values:
            column[is_cam1] = values[name][slot[is_cam1]]
        channels.append(dataclasses.replace(channel, values=types.float32_seq(column)))
    if "camera_id" not in names:   # named: the unnamed layout taken has one
        channels.append(types.cls("sensor_msgs/msg/ChannelFloat32")(
            name="camera_id", values=types.float32_seq(is_cam1.astype(float))))
    point = types.cls("geometry_msgs/msg/Point32")
    new_points = [point(x=float(x), y=float(y), z=1.0) for x, y in cam1.xy]
    points = [msg.points[j] if not c else new_points[s]
              for j, c, s in zip(source, is_cam1, slot)]
    return dataclasses.replace(msg, points=points, channels=channels)
