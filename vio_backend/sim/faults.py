"""Faults for robustness tests: what a broken sensor, tracker, recorder or player does to a bag.

A fault transforms the time-ordered message stream of a bag (:class:`StreamMessage`: topic,
log time, message) before it is written, or the written file itself (``truncate``,
``corrupt``). ``vio-backend simulate --fault NAME[:k=v,...]`` applies them, in the order
given, to any of its sources, and records what it did in ``faults.json`` next to the bag's
``metadata.yaml``, so a test checks the estimator against the truth and not against a guess.

Times (``start``, ``at``, ``back``) are seconds from the stream's first message. A message
is placed in time by its header stamp (the instant it describes; its log time for messages
without a header). Every random choice comes from the seed and the fault's name, so a bag
is reproducible and adding a fault does not change which samples another one hits.

Faults that hit a fraction of the samples or features accept ``start`` and ``duration`` to
confine them to a window (default: the whole bag), so a test can place them after the
estimator has started tracking.

Stereo bags (cam1 rows with ``camera_id`` 1 in the cam0 message) have faults of their own:
``camera-blackout`` with ``camera=N`` removes only that camera's rows, and
``stereo-mismatches`` moves cam1 rows along the epipolar line (a left-right match on the
wrong spot: the same id at another depth).
"""
from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..core.camera import CameraModel
from ..io.messages import (VINS_FUSION_ORDER, VINS_MONO_ORDER, MessageTypes,
                           ns_to_stamp_fields, stamp_to_ns)
from .bag_maker import StreamMessage

NS_PER_S = 10**9
TOPIC_IMU = "/imu0"
TOPIC_FEATURES = "/cam0/features"
FAULTS_FILE = "faults.json"
NON_FINITE = (math.nan, math.inf, -math.inf)
# "Slightly different" duplicate IMU readings: about one noise sigma of a MEMS IMU.
DUPLICATE_GYRO_SIGMA = 1e-3  # rad/s
DUPLICATE_ACC_SIGMA = 1e-2   # m/s^2
MALFORMED_KINDS = ("empty", "unnamed", "extra-channel", "mismatched-lengths")
EXTRA_CHANNEL = "response"   # a detector score, as some front-ends add


@dataclass(frozen=True)
class FaultContext:
    """What faults need besides the stream: message classes for new messages, the camera
    (random pixels to normalized coordinates), the time origin of ``start``/``at`` and, for
    the stereo faults, cam1's model and both extrinsics (T_BC of cam0 and cam1)."""

    types: MessageTypes
    camera: CameraModel
    t0_ns: int
    camera1: CameraModel | None = None
    T_BC: np.ndarray | None = None
    T_BC1: np.ndarray | None = None

    @classmethod
    def from_config(cls, types: MessageTypes, cfg: Any, t0_ns: int) -> "FaultContext":
        """Both cameras of a :class:`vio_backend.core.config.Config` (``camera.*`` and
        ``camera1.*``)."""
        return cls(types, CameraModel.from_config(cfg), t0_ns,
                   CameraModel.from_config(cfg, camera=1), cfg.T_BC, cfg.camera_T_BC(1))


@dataclass(frozen=True)
class FaultSpec:
    """A fault as requested: its name and every parameter (defaults filled in)."""

    name: str
    params: dict[str, float | None]


StreamFault = Callable[[list[StreamMessage], dict[str, Any], FaultContext,
                        np.random.Generator], tuple[list[StreamMessage], dict[str, Any]]]
FileFault = Callable[[Path, dict[str, Any]], dict[str, Any]]


@dataclass(frozen=True)
class _Kind:
    defaults: dict[str, float | None]
    required: tuple[str, ...]
    help: str
    stream: StreamFault | None = None
    file: FileFault | None = None


# --------------------------------------------------------------------------- helpers


def stamp_of(item: StreamMessage) -> int:
    """The header stamp of a stream message, or its log time without a header."""
    header = getattr(item.msg, "header", None)
    return item.log_ns if header is None else stamp_to_ns(header.stamp)


def _window(params: dict[str, Any], ctx: FaultContext) -> tuple[int, int | None]:
    """[begin, end) in stamp nanoseconds; end None means to the end of the bag."""
    begin = ctx.t0_ns + round(float(params["start"]) * NS_PER_S)
    duration = params["duration"]
    return begin, None if duration is None else begin + round(float(duration) * NS_PER_S)


def _inside(t_ns: int, window: tuple[int, int | None]) -> bool:
    begin, end = window
    return t_ns >= begin and (end is None or t_ns < end)


def _indices(stream: list[StreamMessage], topic: str,
             window: tuple[int, int | None]) -> list[int]:
    return [i for i, item in enumerate(stream)
            if item.topic == topic and _inside(stamp_of(item), window)]


def _how_many(fraction: float, n: int) -> int:
    """round(fraction * n), halves up (Python's round would go to even)."""
    return min(int(math.floor(fraction * n + 0.5)), n)


def _pick_features(stream: list[StreamMessage], messages: list[int], fraction: float,
                   rng: np.random.Generator, finite_only: bool = False
                   ) -> tuple[dict[int, list[int]], int, int]:
    """A random ``fraction`` of the features (points) of ``messages`` (only finite ones
    with ``finite_only``), grouped as {message index: point indices}; with how many were
    picked, of how many."""
    features = [(i, j) for i in messages for j, p in enumerate(stream[i].msg.points)
                if not finite_only or (math.isfinite(p.x) and math.isfinite(p.y))]
    chosen = rng.choice(len(features), _how_many(fraction, len(features)),
                        replace=False) if features else []
    by_message: dict[int, list[int]] = {}
    for k in sorted(int(c) for c in chosen):
        i, j = features[k]
        by_message.setdefault(i, []).append(j)
    return by_message, len(chosen), len(features)


def _interval_record(window: tuple[int, int | None], ctx: FaultContext) -> dict[str, Any]:
    begin, end = window
    assert end is not None
    return {"interval_s": [(begin - ctx.t0_ns) / NS_PER_S, (end - ctx.t0_ns) / NS_PER_S],
            "interval_ns": [begin, end]}


def _imu_components(msg: Any) -> np.ndarray:
    """[gyro x y z, acc x y z] of a sensor_msgs/Imu."""
    g, a = msg.angular_velocity, msg.linear_acceleration
    return np.array([g.x, g.y, g.z, a.x, a.y, a.z], dtype=float)


def _imu_with(msg: Any, values: np.ndarray) -> Any:
    """A copy of an Imu message with [gyro; acc] replaced (the original is shared)."""
    gx, gy, gz, ax, ay, az = (float(v) for v in values)
    return replace(msg, angular_velocity=replace(msg.angular_velocity, x=gx, y=gy, z=gz),
                   linear_acceleration=replace(msg.linear_acceleration, x=ax, y=ay, z=az))


def channel_names(msg: Any) -> list[str]:
    """The channels' names, or for an unnamed cloud the names its layout implies
    (VINS-Mono for 5 channels, VINS-Fusion for 6; DESIGN §3)."""
    names = [str(c.name).strip() for c in msg.channels]
    if any(names):
        return names
    return list({5: VINS_MONO_ORDER, 6: VINS_FUSION_ORDER}.get(len(names), names))


def _channel(msg: Any, name: str) -> int | None:
    names = channel_names(msg)
    return names.index(name) if name in names else None


def camera_column(msg: Any) -> np.ndarray:
    """The camera id of every row (0 without a ``camera_id`` channel)."""
    index = _channel(msg, "camera_id")
    if index is None or len(msg.channels[index].values) != len(msg.points):
        return np.zeros(len(msg.points))
    return np.asarray(msg.channels[index].values, dtype=float)


def _replace_channel(msg: Any, index: int, values: np.ndarray) -> Any:
    """A copy of a cloud with channel ``index`` holding ``values``."""
    channels = list(msg.channels)
    channels[index] = replace(channels[index],
                              values=np.asarray(values, dtype=np.float32).ravel())
    return replace(msg, channels=channels)


# --------------------------------------------------------------------------- stream faults


def _imu_nan(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
             rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """NaN or ±Inf in one random component (gyro or accelerometer) of a fraction of the
    IMU messages."""
    candidates = _indices(stream, TOPIC_IMU, _window(params, ctx))
    hit = np.sort(rng.choice(candidates, _how_many(params["fraction"], len(candidates)),
                             replace=False)) if candidates else np.zeros(0, dtype=int)
    stream = list(stream)
    for i in hit:
        item = stream[int(i)]
        values = _imu_components(item.msg)
        values[rng.integers(6)] = NON_FINITE[rng.integers(3)]
        stream[int(i)] = item._replace(msg=_imu_with(item.msg, values))
    return stream, {"messages": len(hit), "of": len(candidates)}


def _feature_nan(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
                 rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """NaN or ±Inf in x or y of a fraction of all features (points)."""
    messages = _indices(stream, TOPIC_FEATURES, _window(params, ctx))
    by_message, picked, of = _pick_features(stream, messages, params["fraction"], rng)
    stream = list(stream)
    for i, js in by_message.items():
        item = stream[i]
        points = list(item.msg.points)
        for j in js:
            axis = "x" if rng.integers(2) == 0 else "y"
            points[j] = replace(points[j], **{axis: NON_FINITE[rng.integers(3)]})
        stream[i] = item._replace(msg=replace(item.msg, points=points))
    return stream, {"features": picked, "of": of, "messages": len(by_message)}


def _imu_duplicates(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
                    rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """A fraction of the IMU messages written twice, the copy right after the original
    with the same stamp: half of the copies identical, half slightly different."""
    candidates = _indices(stream, TOPIC_IMU, _window(params, ctx))
    chosen = rng.permutation(candidates)[:_how_many(params["fraction"], len(candidates))]
    identical = set(int(i) for i in chosen[:(len(chosen) + 1) // 2])
    different = set(int(i) for i in chosen) - identical
    noise = np.r_[np.full(3, DUPLICATE_GYRO_SIGMA), np.full(3, DUPLICATE_ACC_SIGMA)]
    out: list[StreamMessage] = []
    for i, item in enumerate(stream):
        out.append(item)
        if i in identical:
            out.append(item)
        elif i in different:
            values = _imu_components(item.msg) + rng.standard_normal(6) * noise
            out.append(item._replace(msg=_imu_with(item.msg, values)))
    return out, {"identical": len(identical), "different": len(different),
                 "of": len(candidates)}


def _imu_reorder(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
                 rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """A fraction of the IMU messages delivered late: their log time moved later by up to
    ``max_ms``, their stamp unchanged, so arrival order is no longer stamp order."""
    candidates = _indices(stream, TOPIC_IMU, _window(params, ctx))
    chosen = np.sort(rng.choice(candidates, _how_many(params["fraction"], len(candidates)),
                                replace=False)) if candidates else np.zeros(0, dtype=int)
    max_ns = round(float(params["max_ms"]) * 1e6)
    stream = list(stream)
    for i in chosen:
        item = stream[int(i)]
        stream[int(i)] = item._replace(log_ns=item.log_ns + int(rng.integers(1, max_ns + 1)))
    stream.sort(key=lambda item: item.log_ns)  # stable: undelayed ties keep their order
    newest = None
    out_of_order = 0
    for item in stream:
        if item.topic != TOPIC_IMU:
            continue
        t = stamp_of(item)
        if newest is not None and t < newest:
            out_of_order += 1
        newest = t if newest is None else max(newest, t)
    return stream, {"delayed": len(chosen), "of": len(candidates),
                    "arrive_out_of_order": out_of_order}


def _drop_topic(topic: str) -> StreamFault:
    def drop(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
             rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
        window = _window(params, ctx)
        kept = [item for item in stream
                if item.topic != topic or not _inside(stamp_of(item), window)]
        return kept, {**_interval_record(window, ctx), "removed": len(stream) - len(kept)}

    drop.__doc__ = f"No {topic} messages in [start, start + duration)."
    return drop


def _camera_blackout(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
                     rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """No feature messages in [start, start + duration); with ``camera`` set, the messages
    stay and only that camera's rows (``camera_id``) leave them, as when one camera of a
    stereo rig goes dark."""
    if params["camera"] is None:
        return _drop_topic(TOPIC_FEATURES)(stream, params, ctx, rng)
    window = _window(params, ctx)
    camera = int(params["camera"])
    stream = list(stream)
    removed = messages = 0
    for i in _indices(stream, TOPIC_FEATURES, window):
        msg = stream[i].msg
        if not _rows_consistent(msg):
            continue   # a malformed cloud: which value belongs to which row is unknown
        keep = np.flatnonzero(camera_column(msg) != camera)
        if len(keep) == len(msg.points):
            continue
        removed += len(msg.points) - len(keep)
        messages += 1
        stream[i] = stream[i]._replace(msg=_rows(msg, keep))
    return stream, {**_interval_record(window, ctx), "removed": removed,
                    "messages": messages}


def _rows_consistent(msg: Any) -> bool:
    return all(len(c.values) == len(msg.points) for c in msg.channels)


def _rows(msg: Any, take: np.ndarray) -> Any:
    """A copy of a cloud with the rows ``take`` (indices, in that order)."""
    take = np.asarray(take, dtype=np.int64)
    channels = [replace(c, values=np.asarray(c.values, dtype=np.float32)[take])
                for c in msg.channels]
    return replace(msg, points=[msg.points[int(j)] for j in take], channels=channels)


def _frame_drop(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
                rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """A random fraction of the feature messages never arrive (a front-end that skips
    images under load, or a lossy link)."""
    candidates = _indices(stream, TOPIC_FEATURES, _window(params, ctx))
    chosen = set(rng.choice(candidates, _how_many(params["fraction"], len(candidates)),
                            replace=False).tolist()) if candidates else set()
    return [item for i, item in enumerate(stream) if i not in chosen], {
        "messages": len(chosen), "of": len(candidates)}


def _camera_time_shift(stream: list[StreamMessage], params: dict[str, Any],
                       ctx: FaultContext, rng: np.random.Generator
                       ) -> tuple[list[StreamMessage], dict[str, Any]]:
    """The camera's messages (features and camera info) stamped by a clock ``ms`` behind
    the IMU's: each stamp is the exposure time less ``ms``, so t_imu = t_cam + ms
    (Kalibr's ``timeshift_cam_imu``; negative: ahead). Log times stay: the messages
    arrive when they did."""
    shift = round(params["ms"] * 1e6)
    stream = list(stream)
    shifted = 0
    for i, item in enumerate(stream):
        if item.topic != TOPIC_FEATURES and not item.topic.endswith("/camera_info"):
            continue
        msg = item.msg
        sec, nanosec = ns_to_stamp_fields(stamp_to_ns(msg.header.stamp) - shift)
        stamp = replace(msg.header.stamp, sec=sec, nanosec=nanosec)
        stream[i] = stream[i]._replace(msg=replace(msg, header=replace(msg.header,
                                                                        stamp=stamp)))
        shifted += item.topic == TOPIC_FEATURES
    return stream, {"messages": shifted, "shift_ns": shift}


def _outliers(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
              rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """A fraction of the valid features measured at a uniformly random pixel: the point
    becomes its normalized coordinates (the camera model undistorts the pixel) and the
    u, v channels the pixel, as a tracker that locked onto the wrong spot reports it.
    cam1 rows of a stereo bag get a pixel of cam1's image, undistorted with cam1's model."""
    messages = _indices(stream, TOPIC_FEATURES, _window(params, ctx))
    by_message, picked, of = _pick_features(stream, messages, params["fraction"], rng,
                                            finite_only=True)
    camera = ctx.camera
    stream = list(stream)
    for i, js in by_message.items():
        item = stream[i]
        uv = rng.uniform([0.0, 0.0], [camera.width - 1.0, camera.height - 1.0], (len(js), 2))
        xy = camera.undistort(uv)
        right = camera_column(item.msg)[js] == 1
        if ctx.camera1 is not None and right.any():
            other = ctx.camera1
            uv[right] *= [(other.width - 1.0) / (camera.width - 1.0),
                          (other.height - 1.0) / (camera.height - 1.0)]
            xy[right] = other.undistort(uv[right])
        points = list(item.msg.points)
        for j, (x, y) in zip(js, xy):
            points[j] = replace(points[j], x=float(x), y=float(y))
        msg = replace(item.msg, points=points)
        u, v = _channel(msg, "u"), _channel(msg, "v")
        if u is not None and v is not None:
            for index, column in ((u, 0), (v, 1)):
                values = np.asarray(msg.channels[index].values, dtype=float).copy()
                values[js] = uv[:, column]
                msg = _replace_channel(msg, index, values)
        stream[i] = item._replace(msg=msg)
    return stream, {"features": picked, "of": of, "messages": len(by_message)}


def _wrong_associations(stream: list[StreamMessage], params: dict[str, Any],
                        ctx: FaultContext, rng: np.random.Generator
                        ) -> tuple[list[StreamMessage], dict[str, Any]]:
    """In every image, a fraction of the tracks swap ids in pairs: each of the two points
    is reported under the other's track id (a tracker's wrong association). In a stereo
    bag the tracks are cam0's, and their cam1 rows (matched from the same points) swap
    along."""
    stream = list(stream)
    swapped = 0
    images = 0
    cam1_rows = 0
    for i in _indices(stream, TOPIC_FEATURES, _window(params, ctx)):
        item = stream[i]
        index = _channel(item.msg, "id")
        cams = camera_column(item.msg)
        left = np.flatnonzero(cams == 0)
        n = len(left)
        pairs = min(int(math.floor(params["fraction"] * n / 2 + 0.5)), n // 2)
        if index is None or pairs == 0:
            continue
        ids = np.asarray(item.msg.channels[index].values, dtype=float).copy()
        original = ids.copy()
        chosen = left[rng.choice(n, 2 * pairs, replace=False).reshape(pairs, 2)]
        ids[chosen[:, 0]], ids[chosen[:, 1]] = ids[chosen[:, 1]], ids[chosen[:, 0]].copy()
        right = np.flatnonzero(cams == 1)
        if len(right):
            swap = dict(zip(original[chosen.ravel()].tolist(), ids[chosen.ravel()].tolist()))
            for j in right:
                if float(original[j]) in swap:
                    ids[j] = swap[float(original[j])]
                    cam1_rows += 1
        stream[i] = item._replace(msg=_replace_channel(item.msg, index, ids))
        swapped += 2 * pairs
        images += 1
    record = {"features": swapped, "images": images}
    return stream, record if not cam1_rows else {**record, "cam1_rows": cam1_rows}


def _track_switches(stream: list[StreamMessage], params: dict[str, Any],
                    ctx: FaultContext, rng: np.random.Generator
                    ) -> tuple[list[StreamMessage], dict[str, Any]]:
    """In every image, a fraction of the tracks jump onto the nearest other feature in the
    image and follow it from then on (a KLT tracker sliding onto the next corner): the
    track's id reports that point's measurement in every later image, and the track ends
    when the point it follows leaves the view. The point keeps its own track too. The
    follower reports it with ``noise_px`` (σ per axis) of its own: two trackers on one
    corner settle close to each other, not on the same subpixel. With ``follow=0`` the
    tracker loses the track instead, at the same rate: the track ends there (short
    tracks), which is what a backend that cut every switch at once would have left.
    In a stereo bag the tracks are cam0's; a track reports the cam1 row of the point it
    follows (with noise of its own), right after its cam0 row."""
    stream = list(stream)
    follows: dict[int, int] = {}   # switched track id -> id of the point it now reports
    ended: set[int] = set()
    switches = images = 0
    for i in _indices(stream, TOPIC_FEATURES, _window(params, ctx)):
        msg = stream[i].msg
        index = _channel(msg, "id")
        if index is None or not msg.points:
            continue
        ids = np.asarray(msg.channels[index].values, dtype=float).astype(np.int64)
        cams = camera_column(msg)
        left = np.flatnonzero(cams == 0)
        row_of = {int(ids[j]): int(j) for j in left}
        xy = np.array([[p.x, p.y] for p in msg.points], dtype=float)
        rows: list[tuple[int, int]] = []  # (track id, row of the original it reports)
        for j in left.tolist():
            track = int(ids[j])
            if track in ended or track in follows:
                continue
            rows.append((track, j))
        for track in [t for t, target in follows.items() if target not in row_of]:
            del follows[track]   # the point it followed left the view: the track ends
            ended.add(track)
        rows += [(track, row_of[target]) for track, target in sorted(follows.items())]
        free = [k for k, (track, j) in enumerate(rows)
                if track not in follows and np.all(np.isfinite(xy[j]))]
        count = min(_how_many(params["fraction"], len(rows)), len(free))
        finite = left[np.all(np.isfinite(xy[left]), axis=1)]
        for k in (rng.choice(free, count, replace=False) if count else []):
            track, j = rows[int(k)]
            others = finite[ids[finite] != track]
            if len(others) == 0:
                continue
            target = int(others[np.argmin(np.sum((xy[others] - xy[j]) ** 2, axis=1))])
            switches += 1
            if params["follow"]:
                follows[track] = int(ids[target])
                rows[int(k)] = (track, target)
            else:
                rows[int(k)] = (track, -1)
                ended.add(track)
        rows = [r for r in rows if r[1] >= 0]
        rows.sort(key=lambda r: (r[1], r[0]))
        right = {int(ids[j]): int(j) for j in np.flatnonzero(cams == 1)}
        if right:   # each cam0 row brings the cam1 row of the point it reports
            rows = [row for track, j in rows for row in
                    [(track, j)] + ([(track, right[int(ids[j])])] if int(ids[j]) in right
                                    else [])]
        take = np.array([j for _, j in rows], dtype=int)
        follower = np.array([track != int(ids[j]) for track, j in rows], dtype=bool)
        of_cam1 = cams[take] == 1
        noise = np.zeros((len(rows), 2))
        noise[follower & ~of_cam1] = rng.normal(0.0, params["noise_px"],
                                                (int(np.sum(follower & ~of_cam1)), 2))
        if np.any(follower & of_cam1):
            noise[follower & of_cam1] = rng.normal(0.0, params["noise_px"],
                                                   (int(np.sum(follower & of_cam1)), 2))
        pixel = {_channel(msg, "u"): 0, _channel(msg, "v"): 1}
        channels = []
        for c, channel in enumerate(msg.channels):
            values = np.asarray(channel.values, dtype=float)[take]
            if c == index:
                values = np.array([track for track, _ in rows], dtype=float)
            elif c in pixel:
                values[follower] += noise[follower, pixel[c]]
            channels.append(replace(channel, values=np.asarray(values, dtype=np.float32)))
        focal = ctx.camera.K[[0, 1], [0, 1]]
        focal1 = focal if ctx.camera1 is None else ctx.camera1.K[[0, 1], [0, 1]]
        points = [msg.points[j] for j in take]
        for k in np.flatnonzero(follower):
            p = points[k]
            f = focal1 if of_cam1[k] else focal
            points[k] = replace(p, x=float(p.x + noise[k, 0] / f[0]),
                                y=float(p.y + noise[k, 1] / f[1]))
        stream[i] = stream[i]._replace(msg=replace(msg, points=points, channels=channels))
        images += 1
    return stream, {"switches": switches, "images": images, "ended": len(ended)}


def _stereo_mismatches(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
                       rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """A fraction of the cam1 rows (``camera_id`` 1 with a cam0 row of the same id in the
    message) matched to the wrong spot on the epipolar line: the cam1 measurement becomes
    the projection of the cam0 row's ray at another depth, its disparity off by a random
    ``min_px``..``max_px`` in a random direction (the other one where the first passes
    infinity or leaves cam1's image; rows where both do are skipped and counted). Point and
    ``u``, ``v`` move together; velocities are left as they were."""
    if ctx.camera1 is None or ctx.T_BC is None or ctx.T_BC1 is None:
        raise ValueError("stereo-mismatches: needs cam1's calibration")
    T_C1C0 = np.linalg.inv(ctx.T_BC1) @ ctx.T_BC
    R, t = T_C1C0[:3, :3], T_C1C0[:3, 3]
    camera = ctx.camera1
    focal = float(camera.K[0, 0])
    stream = list(stream)
    candidates: list[tuple[int, int, int]] = []    # message, cam1 row, cam0 row
    for i in _indices(stream, TOPIC_FEATURES, _window(params, ctx)):
        msg = stream[i].msg
        index = _channel(msg, "id")
        if index is None or not _rows_consistent(msg):
            continue
        ids = np.asarray(msg.channels[index].values, dtype=float)
        cams = camera_column(msg)
        xy = np.array([[p.x, p.y] for p in msg.points], dtype=float).reshape(-1, 2)
        finite = np.all(np.isfinite(xy), axis=1)
        left = {float(ids[j]): j for j in np.flatnonzero((cams == 0) & finite)[::-1]}
        candidates += [(i, int(j), left[float(ids[j])]) for j in np.flatnonzero(
            (cams == 1) & finite) if float(ids[j]) in left]
    chosen = sorted(int(c) for c in rng.choice(len(candidates), _how_many(
        params["fraction"], len(candidates)), replace=False)) if candidates else []
    moved: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {}
    skipped = 0
    for c in chosen:
        i, j1, j0 = candidates[c]
        p0, p1 = stream[i].msg.points[j0], stream[i].msg.points[j1]
        a = R @ np.array([p0.x, p0.y, 1.0])        # cam0's ray in cam1: a + rho t, rho = 1/z0
        xy1 = np.array([p1.x, p1.y])
        m = t[:2] - xy1 * t[2]
        rho = float(m @ (xy1 * a[2] - a[:2]) / (m @ m))
        per_px = (a[2] + rho * t[2]) / (focal * float(np.linalg.norm(m)))   # d rho / d pixel
        shift = rng.uniform(params["min_px"], params["max_px"]) * (1 if rng.random() < 0.5
                                                                   else -1)
        for sign in (1.0, -1.0):
            rho_wrong = rho + sign * shift * per_px
            P = a + rho_wrong * t
            uv, valid = camera.project(P[None])
            if rho_wrong > 0.0 and valid[0] and camera.in_image(uv, 3.0)[0]:
                moved.setdefault(i, []).append((j1, P[:2] / P[2], uv[0]))
                break
        else:
            skipped += 1
    for i, rows in moved.items():
        msg = stream[i].msg
        points = list(msg.points)
        for j, xy, _ in rows:
            points[j] = replace(points[j], x=float(xy[0]), y=float(xy[1]))
        msg = replace(msg, points=points)
        for name, column in (("u", 0), ("v", 1)):
            index = _channel(msg, name)
            if index is not None:
                values = np.asarray(msg.channels[index].values, dtype=float).copy()
                for j, _, uv in rows:
                    values[j] = uv[column]
                msg = _replace_channel(msg, index, values)
        stream[i] = stream[i]._replace(msg=msg)
    return stream, {"rows": len(chosen) - skipped, "of": len(candidates), "skipped": skipped,
                    "messages": len(moved)}


def _malformed_copy(msg: Any, kind: str, ctx: FaultContext, rng: np.random.Generator) -> Any:
    channel_cls = ctx.types.cls("sensor_msgs/msg/ChannelFloat32")
    n = len(msg.points)
    if kind == "empty":
        return replace(msg, points=[], channels=[])
    if kind == "unnamed":
        # VINS-Mono's five channels; a stereo message keeps its camera ids in VINS-Fusion's
        # six (an unnamed 5-channel id would have to encode the camera).
        stereo = bool(np.any(camera_column(msg) != 0))
        columns = []
        for name in VINS_FUSION_ORDER if stereo else VINS_MONO_ORDER:
            index = _channel(msg, name)
            if index is None and name.startswith("velocity"):
                columns.append(np.zeros(n))
                continue
            if index is None:
                raise ValueError(f"malformed: a feature message without a '{name}' channel "
                                 "cannot be rewritten in an unnamed layout")
            columns.append(np.asarray(msg.channels[index].values, dtype=float))
        return replace(msg, channels=[channel_cls(name="", values=ctx.types.float32_seq(c))
                                      for c in columns])
    if kind == "extra-channel":
        extra = channel_cls(name=EXTRA_CHANNEL, values=ctx.types.float32_seq(rng.random(n)))
        return replace(msg, channels=[*msg.channels, extra])
    if not msg.channels:
        raise ValueError("malformed: a feature message without channels cannot be given "
                         "mismatched channel lengths")
    longer = np.append(np.asarray(msg.channels[0].values, dtype=float), 0.0)
    return _replace_channel(msg, 0, longer)


def _malformed(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
               rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """A fraction of the feature messages rewritten, cycling in time order through: an
    empty cloud (valid), unnamed channels in the VINS-Mono order (VINS-Fusion's for a
    message with cam1 rows; valid), an extra unknown
    named channel (valid), a channel with one value more than there are points (malformed,
    to be dropped)."""
    candidates = _indices(stream, TOPIC_FEATURES, _window(params, ctx))
    chosen = np.sort(rng.choice(candidates, _how_many(params["fraction"], len(candidates)),
                                replace=False)) if candidates else np.zeros(0, dtype=int)
    stream = list(stream)
    kinds = {kind: 0 for kind in MALFORMED_KINDS}
    for n, i in enumerate(chosen):
        kind = MALFORMED_KINDS[n % len(MALFORMED_KINDS)]
        item = stream[int(i)]
        stream[int(i)] = item._replace(msg=_malformed_copy(item.msg, kind, ctx, rng))
        kinds[kind] += 1
    return stream, {"messages": len(chosen), "of": len(candidates), "kinds": kinds}


def _time_jump(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
               rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """A looped recording: after the last message stamped at or before ``at`` (default:
    the end) the stream starts over with the messages from ``back`` (default: the start)
    to the original end, stamps unchanged. Log times keep increasing, as a recorder of the
    looped playback would write them, so only the stamps jump back."""
    stamps = [stamp_of(item) for item in stream]
    at = max(stamps) if params["at"] is None else ctx.t0_ns + round(params["at"] * NS_PER_S)
    back = ctx.t0_ns + round((params["back"] or 0.0) * NS_PER_S)
    if back >= at:
        raise ValueError(f"time-jump: back ({(back - ctx.t0_ns) / NS_PER_S:g} s) must be "
                         f"before at ({(at - ctx.t0_ns) / NS_PER_S:g} s)")
    first = [item for item, t in zip(stream, stamps) if t <= at]
    again = [item for item, t in zip(stream, stamps) if t >= back]
    if not first or not again:
        raise ValueError("time-jump: no messages on one side of the jump")
    logs = np.array([item.log_ns for item in stream], dtype=np.int64)
    steps = np.diff(np.unique(logs))
    spacing = int(np.median(steps)) if len(steps) else 1
    shift = first[-1].log_ns - again[0].log_ns + spacing
    newest = max(t for item, t in zip(stream, stamps) if t <= at)
    return first + [item._replace(log_ns=item.log_ns + shift) for item in again], {
        "at_s": (newest - ctx.t0_ns) / NS_PER_S, "back_s": (back - ctx.t0_ns) / NS_PER_S,
        "jump_back_s": (newest - back) / NS_PER_S, "log_shift_ns": shift,
        "jump_log_ns": first[-1].log_ns + spacing,
        "interval_s": [(newest - ctx.t0_ns) / NS_PER_S] * 2,
        "replayed": len(again)}


def _imu_spike(stream: list[StreamMessage], params: dict[str, Any], ctx: FaultContext,
               rng: np.random.Generator) -> tuple[list[StreamMessage], dict[str, Any]]:
    """A burst of finite but absurd IMU readings: ``acc`` m/s^2 added to every
    accelerometer axis for ``duration`` s from ``at``."""
    window = _window({"start": params["at"], "duration": params["duration"]}, ctx)
    stream = list(stream)
    hit = _indices(stream, TOPIC_IMU, window)
    for i in hit:
        item = stream[i]
        values = _imu_components(item.msg)
        values[3:] += params["acc"]
        stream[i] = item._replace(msg=_imu_with(item.msg, values))
    return stream, {**_interval_record(window, ctx), "messages": len(hit)}


# --------------------------------------------------------------------------- file faults


def storage_file(bag: Path) -> Path:
    """The one storage file of a bag directory written by ``write_stream``."""
    files = sorted(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))
    if len(files) != 1:
        raise ValueError(f"{bag}: expected one storage file, found {len(files)}")
    return files[0]


def _truncate(bag: Path, params: dict[str, Any]) -> dict[str, Any]:
    """The storage file cut to a fraction of its bytes: a recording that was killed (an
    MCAP file then has no footer)."""
    path = storage_file(bag)
    data = path.read_bytes()
    keep = int(len(data) * params["keep"])
    path.write_bytes(data[:keep])
    return {"file": path.name, "bytes": len(data), "kept_bytes": keep}


def _corrupt(bag: Path, params: dict[str, Any]) -> dict[str, Any]:
    """``length`` bytes zeroed at a fraction ``offset`` of the storage file: a damaged
    disk or a broken copy."""
    path = storage_file(bag)
    data = bytearray(path.read_bytes())
    start = int(len(data) * params["offset"])
    length = min(int(params["length"]), len(data) - start)
    data[start:start + length] = bytes(length)
    path.write_bytes(bytes(data))
    return {"file": path.name, "bytes": len(data), "zeroed": [start, start + length]}


# --------------------------------------------------------------------------- registry

_WINDOW = {"start": 0.0, "duration": None}
KINDS: dict[str, _Kind] = {
    "imu-nan": _Kind({"fraction": 0.01, **_WINDOW}, (),
                     "NaN/Inf in one component of a fraction of the IMU messages", _imu_nan),
    "feature-nan": _Kind({"fraction": 0.01, **_WINDOW}, (),
                         "NaN/Inf in x or y of a fraction of the features", _feature_nan),
    "imu-duplicates": _Kind({"fraction": 0.02, **_WINDOW}, (),
                            "IMU messages written twice (half identical, half slightly "
                            "different)", _imu_duplicates),
    "imu-reorder": _Kind({"max_ms": 50.0, "fraction": 0.1, **_WINDOW}, (),
                         "IMU messages delivered up to max_ms late (log time)", _imu_reorder),
    "imu-gap": _Kind({"start": None, "duration": None}, ("start", "duration"),
                     "no IMU messages in [start, start+duration)", _drop_topic(TOPIC_IMU)),
    "camera-blackout": _Kind({"start": None, "duration": None, "camera": None},
                             ("start", "duration"),
                             "no feature messages in [start, start+duration); with camera=N "
                             "only that camera's rows removed", _camera_blackout),
    "frame-drop": _Kind({"fraction": 0.1, **_WINDOW}, (),
                        "a fraction of the feature messages dropped", _frame_drop),
    "camera-time-shift": _Kind({"ms": 20.0}, (),
                               "feature stamps ms behind the IMU's clock (t_imu = t_cam + ms)",
                               _camera_time_shift),
    "outliers": _Kind({"fraction": 0.1, **_WINDOW}, (),
                      "a fraction of the features measured at a random pixel", _outliers),
    "wrong-associations": _Kind({"fraction": 0.05, **_WINDOW}, (),
                                "a fraction of each image's tracks swap ids in pairs",
                                _wrong_associations),
    "track-switches": _Kind({"fraction": 0.05, "noise_px": 0.3, "follow": 1.0, **_WINDOW}, (),
                            "a fraction of each image's tracks jump onto the nearest other "
                            "feature and follow it", _track_switches),
    "stereo-mismatches": _Kind({"fraction": 0.05, "min_px": 5.0, "max_px": 40.0, **_WINDOW},
                               (), "a fraction of the cam1 rows moved along the epipolar "
                               "line by min_px..max_px of disparity (wrong depth)",
                               _stereo_mismatches),
    "malformed": _Kind({"fraction": 0.05, **_WINDOW}, (),
                       "a fraction of the feature messages empty, unnamed, with an extra "
                       "channel or with mismatched channel lengths", _malformed),
    "time-jump": _Kind({"at": None, "back": None}, (),
                       "the stream starts over from back after at (a looped bag)",
                       _time_jump),
    "imu-spike": _Kind({"at": None, "duration": 0.3, "acc": 60.0}, ("at",),
                       "acc m/s^2 added to every accelerometer axis for duration s",
                       _imu_spike),
    "truncate": _Kind({"keep": 0.6}, (), "the bag file cut to a fraction of its bytes",
                      file=_truncate),
    "corrupt": _Kind({"offset": 0.5, "length": 4096.0}, (),
                     "length bytes zeroed at a fraction offset of the bag file",
                     file=_corrupt),
}


def _check(name: str, params: dict[str, float | None]) -> None:
    def bad(key: str, why: str) -> ValueError:
        return ValueError(f"fault {name}: {key}={params[key]:g} {why}")

    for key, value in params.items():
        if value is None:
            continue
        if not math.isfinite(value):
            raise bad(key, "is not finite")
        if key == "fraction" and not 0.0 <= value <= 1.0:
            raise bad(key, "must be in [0, 1]")
        if key in ("start", "at", "back") and value < 0.0:
            raise bad(key, "must be >= 0")
        if key in ("duration", "max_ms", "length") and value <= 0.0:
            raise bad(key, "must be > 0")
        if key == "keep" and not 0.0 < value < 1.0:
            raise bad(key, "must be in (0, 1)")
        if key == "offset" and not 0.0 <= value < 1.0:
            raise bad(key, "must be in [0, 1)")
        if key == "camera" and not (value >= 0.0 and value == math.floor(value)):
            raise bad(key, "must be a camera id (0, 1, ...)")
        if key in ("min_px", "max_px") and value <= 0.0:
            raise bad(key, "must be > 0")
    if params.get("min_px", 0.0) > params.get("max_px", math.inf):
        raise bad("min_px", f"must not exceed max_px={params['max_px']:g}")


def parse_fault(text: str) -> FaultSpec:
    """``NAME[:k=v,...]`` -> FaultSpec, e.g. ``imu-gap:start=20,duration=0.5``."""
    name, _, args = text.strip().partition(":")
    kind = KINDS.get(name)
    if kind is None:
        raise ValueError(f"unknown fault {name!r}; known: {', '.join(KINDS)}")
    params = dict(kind.defaults)
    for pair in filter(None, (p.strip() for p in args.split(","))):
        key, eq, value = pair.partition("=")
        key = key.strip()
        if not eq or key not in params:
            raise ValueError(f"fault {name}: expected k=v with k one of "
                             f"{', '.join(params)}, got {pair!r}")
        try:
            params[key] = float(value)
        except ValueError:
            raise ValueError(f"fault {name}: {key}={value!r} is not a number") from None
    missing = [key for key in kind.required if params[key] is None]
    if missing:
        raise ValueError(f"fault {name}: needs {', '.join(missing)} "
                         f"(e.g. {name}:{','.join(f'{k}=1' for k in kind.required)})")
    _check(name, params)
    return FaultSpec(name, params)


# What an unset optional parameter means, for --help.
_UNSET = {"duration": "end", "at": "end", "back": "start", "camera": "all"}


def describe_faults() -> str:
    """Every fault for ``--help``: name, parameters with defaults (? = required), meaning."""
    def shown(key: str, value: float | None, kind: _Kind) -> str:
        if key in kind.required:
            return "?"
        return _UNSET[key] if value is None else f"{value:g}"

    return "; ".join(
        f"{name}[:{','.join(f'{k}={shown(k, v, kind)}' for k, v in kind.defaults.items())}]: "
        f"{kind.help}" for name, kind in KINDS.items())


def fault_rng(seed: int, name: str, occurrence: int) -> np.random.Generator:
    """The fault's own random stream: from the seed, its name and how many faults of the
    same name came before it."""
    return np.random.default_rng([seed, zlib.crc32(name.encode()), occurrence])


def apply_stream_faults(stream: list[StreamMessage], faults: list[FaultSpec],
                        ctx: FaultContext, seed: int
                        ) -> tuple[list[StreamMessage], list[dict[str, Any]]]:
    """Apply the stream faults in order; returns the new stream and one record per fault
    (file faults get theirs from :func:`apply_file_faults`)."""
    records: list[dict[str, Any]] = []
    seen: dict[str, int] = {}
    for fault in faults:
        kind = KINDS[fault.name]
        occurrence = seen.get(fault.name, 0)
        seen[fault.name] = occurrence + 1
        if kind.stream is None:
            continue
        stream, details = kind.stream(stream, dict(fault.params), ctx,
                                      fault_rng(seed, fault.name, occurrence))
        records.append({"name": fault.name, "params": dict(fault.params), **details})
    return stream, records


def apply_file_faults(bag: Path, faults: list[FaultSpec]) -> list[dict[str, Any]]:
    """Apply the file faults, in order, to the written bag ``bag``."""
    records = []
    for fault in faults:
        kind = KINDS[fault.name]
        if kind.file is not None:
            records.append({"name": fault.name, "params": dict(fault.params),
                            **kind.file(bag, dict(fault.params))})
    return records


def write_fault_record(bag: Path, seed: int, t0_ns: int,
                       records: list[dict[str, Any]]) -> Path:
    """``faults.json`` beside the bag's metadata.yaml: the seed, the time origin of the
    fault times and what every fault did."""
    path = bag / FAULTS_FILE
    path.write_text(json.dumps({"seed": seed, "t0_ns": t0_ns, "faults": records},
                               indent=2) + "\n")
    return path


def read_fault_record(bag: str | Path) -> dict[str, Any]:
    """The ``faults.json`` of a bag written with faults."""
    return json.loads((Path(bag) / FAULTS_FILE).read_text())
