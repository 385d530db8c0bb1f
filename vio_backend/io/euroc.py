"""Read EuRoC MAV "ASL" folders: ``<sequence>/mav0/{imu0,cam0,state_groundtruth_estimate0}``.

Every function accepts either the sequence folder or its ``mav0`` folder, so a path copied
from any EuRoC tool works. Timestamps are parsed exactly into integer nanoseconds.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .groundtruth import Trajectory, parse_ns, read_trajectory


def mav0(folder: str | Path) -> Path:
    """The ``mav0`` folder of a sequence (``folder`` may already be it)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: no such directory")
    if (folder / "mav0").is_dir():
        return folder / "mav0"
    if folder.name == "mav0" or (folder / "imu0").is_dir():
        return folder
    raise ValueError(f"{folder}: not an EuRoC ASL folder (no mav0/ inside)")


def _csv_rows(path: Path, columns: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact int64 stamps of the first column and the float values of the others."""
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    stamps, values = [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tokens = [tok.strip() for tok in line.split(",")]
        if len(tokens) < columns:
            raise ValueError(f"{path}:{number}: {len(tokens)} columns, expected {columns}")
        try:
            stamps.append(parse_ns(tokens[0]))
            values.append([float(tok) for tok in tokens[1:columns]])
        except ValueError as exc:
            raise ValueError(f"{path}:{number}: {exc}") from None
    if not stamps:
        raise ValueError(f"{path}: no data rows")
    return np.array(stamps, dtype=np.int64), np.array(values, dtype=float).reshape(
        len(stamps), columns - 1)


def read_imu(folder: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``imu0/data.csv`` -> (t_ns int64 (N,), gyro (N, 3) rad/s, acc (N, 3) m/s²).

    Rows are sorted by time and exact duplicate stamps dropped (keeping the first), since
    preintegration cannot use a zero time step.
    """
    path = mav0(folder) / "imu0" / "data.csv"
    t, values = _csv_rows(path, 7)
    order = np.argsort(t, kind="stable")
    t, values = t[order], values[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, values = t[keep], values[keep]
    return t, values[:, 0:3], values[:, 3:6]


def read_groundtruth(folder: str | Path) -> Trajectory:
    """``state_groundtruth_estimate0/data.csv`` (pose-only or full state) as a Trajectory."""
    return read_trajectory(mav0(folder) / "state_groundtruth_estimate0" / "data.csv")


def read_camera_stamps(folder: str | Path, camera: str = "cam0") -> np.ndarray | None:
    """Image stamps of ``<camera>/data.csv`` (sorted int64), or None without that file."""
    path = mav0(folder) / camera / "data.csv"
    if not path.is_file():
        return None
    t, _ = _csv_rows(path, 1)
    return np.unique(t)


@dataclass(frozen=True)
class SensorInfo:
    """The fields of an EuRoC ``sensor.yaml`` that calibration needs; absent ones are None."""

    sensor_type: str | None
    T_BS: np.ndarray
    rate_hz: float | None = None
    resolution: tuple[int, int] | None = None
    intrinsics: np.ndarray | None = None
    distortion_model: str | None = None
    distortion_coefficients: np.ndarray | None = None
    gyroscope_noise_density: float | None = None
    gyroscope_random_walk: float | None = None
    accelerometer_noise_density: float | None = None
    accelerometer_random_walk: float | None = None


class _LenientLoader(yaml.SafeLoader):
    """SafeLoader that reads OpenCV's ``!!opencv-matrix`` tag as a plain mapping."""


_LenientLoader.add_constructor("tag:yaml.org,2002:opencv-matrix",
                               lambda loader, node: loader.construct_mapping(node, deep=True))


def _matrix(value: Any) -> np.ndarray:
    if isinstance(value, dict) and "data" in value:
        rows, cols = int(value.get("rows", 4)), int(value.get("cols", 4))
        return np.asarray(value["data"], dtype=float).reshape(rows, cols)
    return np.asarray(value, dtype=float).reshape(4, 4)


def read_sensor_yaml(path: str | Path) -> SensorInfo:
    """Read an EuRoC/Kalibr ``sensor.yaml`` (camera or IMU).

    Tolerates the ``%YAML:1.0`` first line that OpenCV-oriented copies carry (PyYAML
    rejects that directive) and OpenCV matrix tags.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
    text = "\n".join(line for line in text.splitlines() if not line.startswith("%YAML"))
    try:
        doc = yaml.load(text, Loader=_LenientLoader) or {}
    except yaml.YAMLError as exc:
        reason = str(exc).splitlines()[0]
        raise ValueError(f"{path}: not valid YAML ({reason})") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a sensor.yaml (top level is not a mapping)")

    def number(name: str) -> float | None:
        return None if doc.get(name) is None else float(doc[name])

    def array(name: str) -> np.ndarray | None:
        return None if doc.get(name) is None else np.asarray(doc[name], dtype=float)

    try:
        T_BS = _matrix(doc["T_BS"]) if "T_BS" in doc else np.eye(4)
        resolution = doc.get("resolution")
        return SensorInfo(
            sensor_type=doc.get("sensor_type"),
            T_BS=T_BS,
            rate_hz=number("rate_hz"),
            resolution=None if resolution is None else (int(resolution[0]), int(resolution[1])),
            intrinsics=array("intrinsics"),
            distortion_model=doc.get("distortion_model"),
            distortion_coefficients=array("distortion_coefficients"),
            gyroscope_noise_density=number("gyroscope_noise_density"),
            gyroscope_random_walk=number("gyroscope_random_walk"),
            accelerometer_noise_density=number("accelerometer_noise_density"),
            accelerometer_random_walk=number("accelerometer_random_walk"),
        )
    except (TypeError, ValueError, IndexError) as exc:
        raise ValueError(f"{path}: malformed sensor.yaml ({exc})") from None
