"""Stereo feature messages for tests, made from a monocular bag (DESIGN §3 layouts).

A VINS-Fusion front-end in stereo mode sends one message per stereo pair in which every
point matched left-right appears twice, with the same ``id`` and ``camera_id`` 0 and 1.
Here every cam0 row is followed by a cam1 row of the same id, its point shifted by
``SHIFT`` in x (and its pixel by as much), which is all a monocular estimator must learn
to ignore. The cam0 rows keep their values exactly, so a replay that drops cam1 gives
the trajectory of the original bag.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vio_backend.io.messages import RosbagsTypes, VINS_FUSION_ORDER
from vio_backend.sim.bag_maker import bag_stream, write_stream
from vio_backend.sim.faults import channel_names

SHIFT = 0.01  # normalized coordinates: about 5 px at EuRoC's focal length
FX = 458.654
# "named": the six VINS-Fusion channels by name; "unnamed": the same order without
# names; "vins-mono": five unnamed channels whose id is feature_id * 2 + camera.
LAYOUTS = ("named", "unnamed", "vins-mono")


def _column(msg: Any, name: str) -> np.ndarray:
    names = channel_names(msg)
    if name not in names:
        return np.zeros(len(msg.points))
    return np.asarray(msg.channels[names.index(name)].values, dtype=float)


def stereo_copy(msg: Any, layout: str, types: RosbagsTypes) -> Any:
    """A cam0-only PointCloud rewritten as a stereo message in ``layout``."""
    n = len(msg.points)
    cam = np.tile([0.0, 1.0], n)
    columns = {name: np.repeat(_column(msg, name), 2) for name in VINS_FUSION_ORDER}
    columns["camera_id"] = cam
    columns["u"] = columns["u"] + cam * SHIFT * FX
    point = types.cls("geometry_msgs/msg/Point32")
    points = []
    for p in msg.points:
        points += [p, point(x=float(np.float32(p.x + SHIFT)), y=p.y, z=p.z)]
    channel = types.cls("sensor_msgs/msg/ChannelFloat32")
    if layout == "vins-mono":
        columns["id"] = columns["id"] * 2 + cam
        order: tuple[str, ...] = ("id", "u", "v", "velocity_x", "velocity_y")
    else:
        order = VINS_FUSION_ORDER
    named = layout == "named"
    return replace(msg, points=points, channels=[
        channel(name=name if named else "", values=types.float32_seq(columns[name]))
        for name in order])


def write_stereo_cut(source: Path, out: Path, layout: str | None, start_s: float,
                     duration_s: float) -> Path:
    """A cut of ``source`` with its feature messages in ``layout`` (None: unchanged)."""
    topics, stream = bag_stream(source, start_s, duration_s)
    if layout is not None:
        types = RosbagsTypes()
        stream = [item._replace(msg=stereo_copy(item.msg, layout, types))
                  if item.topic == "/cam0/features" else item for item in stream]
    write_stream(out, stream, topics, "mcap")
    return out
