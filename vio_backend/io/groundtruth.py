"""Trajectories on disk: TUM text files, EuRoC ground-truth CSV and OpenVINS vicon2gt CSV.

Timestamps stay integer nanoseconds end to end. TUM files give seconds as decimal text, so
they are parsed as decimals (a float would lose the nanoseconds of an epoch stamp), and
written back from the integer, so a write/read round trip is exact.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

NS_PER_S = 10**9


def parse_ns(token: str) -> int:
    """An integer-nanosecond stamp from text, exactly (also '1.40363657975856E+018')."""
    token = token.strip()
    try:
        return int(token)
    except ValueError:
        pass
    try:
        value = Decimal(token)
    except InvalidOperation:
        raise ValueError(f"not a timestamp: {token!r}") from None
    if not value.is_finite():
        raise ValueError(f"not a timestamp: {token!r}")
    return int(value.to_integral_value())


def seconds_to_ns(token: str) -> int:
    """Decimal seconds as text -> integer nanoseconds, exactly (rounded half to even)."""
    try:
        value = Decimal(token.strip())
    except InvalidOperation:
        raise ValueError(f"not a time in seconds: {token!r}") from None
    if not value.is_finite():
        raise ValueError(f"not a time in seconds: {token!r}")
    return int((value * NS_PER_S).to_integral_value())


def ns_to_seconds_text(t_ns: int) -> str:
    """Integer nanoseconds -> decimal seconds with all nine digits ('-0.000000001')."""
    t_ns = int(t_ns)
    sign = "-" if t_ns < 0 else ""
    t_ns = abs(t_ns)
    return f"{sign}{t_ns // NS_PER_S}.{t_ns % NS_PER_S:09d}"


@dataclass(frozen=True)
class Trajectory:
    """Body poses over time: ``positions`` (N, 3) in the world frame and ``quats_xyzw``
    (N, 4) for R_WB, at ``t_ns`` (int64; strictly increasing when read from a file, which
    :meth:`interpolate` relies on). Files that also carry the velocity (world frame) and the
    IMU biases fill the optional fields."""

    t_ns: np.ndarray
    positions: np.ndarray
    quats_xyzw: np.ndarray
    velocities: np.ndarray | None = None
    gyro_biases: np.ndarray | None = None
    acc_biases: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.t_ns, dtype=np.int64).ravel()
        object.__setattr__(self, "t_ns", t)
        n = len(t)
        for name in ("positions", "quats_xyzw", "velocities", "gyro_biases", "acc_biases"):
            value = getattr(self, name)
            if value is None:
                continue
            value = np.asarray(value, dtype=float)
            width = 4 if name == "quats_xyzw" else 3
            if value.shape != (n, width):
                raise ValueError(f"Trajectory.{name}: expected shape ({n}, {width}), "
                                 f"got {value.shape}")
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def duration_s(self) -> float:
        return float(self.t_ns[-1] - self.t_ns[0]) / NS_PER_S if len(self) else 0.0

    def between(self, t_start_ns: int, t_end_ns: int) -> "Trajectory":
        """The poses with t_start_ns <= t <= t_end_ns."""
        keep = (self.t_ns >= t_start_ns) & (self.t_ns <= t_end_ns)
        return self._take(keep)

    def interpolate(self, t_ns: np.ndarray) -> "Trajectory":
        """Poses at ``t_ns``: positions (and velocity, biases) linearly, orientation by slerp.

        Refuses stamps outside [t_ns[0], t_ns[-1]]: extrapolated ground truth is not truth.
        """
        tq = np.asarray(t_ns, dtype=np.int64).ravel()
        if len(self) == 0:
            raise ValueError("cannot interpolate an empty trajectory")
        if len(tq) and (tq.min() < self.t_ns[0] or tq.max() > self.t_ns[-1]):
            raise ValueError(f"interpolation stamps [{tq.min()}, {tq.max()}] ns outside the "
                             f"trajectory's span [{self.t_ns[0]}, {self.t_ns[-1]}] ns")
        if len(self) == 1:
            return replace(self._take(np.zeros(len(tq), dtype=np.int64)), t_ns=tq)
        i = np.clip(np.searchsorted(self.t_ns, tq, side="right") - 1, 0, len(self) - 2)
        span = (self.t_ns[i + 1] - self.t_ns[i]).astype(float)
        s = (tq - self.t_ns[i]).astype(float) / span

        def lerp(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[i] + s[:, None] * (a[i + 1] - a[i])

        return Trajectory(tq, lerp(self.positions),
                          slerp_batch(self.quats_xyzw[i], self.quats_xyzw[i + 1], s),
                          lerp(self.velocities), lerp(self.gyro_biases), lerp(self.acc_biases))

    def rotations(self) -> np.ndarray:
        """R_WB as an (N, 3, 3) array."""
        return quats_to_rotations(self.quats_xyzw)

    def _take(self, index: np.ndarray) -> "Trajectory":
        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[index]

        return Trajectory(self.t_ns[index], self.positions[index], self.quats_xyzw[index],
                          pick(self.velocities), pick(self.gyro_biases), pick(self.acc_biases))


def quats_to_rotations(q_xyzw: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (x, y, z, w) -> (N, 3, 3) rotation matrices."""
    q = np.asarray(q_xyzw, dtype=float).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def slerp_batch(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Row-wise spherical interpolation of unit quaternions (x, y, z, w), s in [0, 1]."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float).copy()
    s = np.asarray(s, dtype=float)[:, None]
    dot = np.sum(q0 * q1, axis=1)
    q1[dot < 0] *= -1.0  # the shorter arc
    dot = np.clip(np.abs(dot), -1.0, 1.0)[:, None]
    theta = np.arccos(dot)
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(small, s, np.sin(s * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _data_rows(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the lines that are neither blank nor comments."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from None
    rows: list[tuple[int, str]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            rows.append((number, line))
    return rows


def read_trajectory(path: str | Path) -> Trajectory:
    """Read a TUM, EuRoC or vicon2gt trajectory file, detected from its content.

    - TUM: ``t[s] tx ty tz qx qy qz qw``, whitespace separated, '#' comments;
    - EuRoC ground truth: ``timestamp[ns], p, q(w x y z)`` and optionally ``v, b_w, b_a``
      (8 or 17 comma-separated columns);
    - OpenVINS vicon2gt: ``time(ns), p, q(w x y z), v, b_w, b_a`` (same column order).

    Quaternions are normalized on the way in (files print them to a few decimals).
    Raises ``ValueError`` with a one-line reason when the file cannot be used.
    """
    path = Path(path)
    rows = _data_rows(path)
    if not rows:
        raise ValueError(f"{path}: no data rows")
    if "," in rows[0][1]:
        return _read_csv(path, rows)
    return _read_tum(path, rows)


def _numbers(path: Path, number: int, tokens: list[str]) -> list[float]:
    try:
        values = [float(tok) for tok in tokens]
    except ValueError:
        raise ValueError(f"{path}:{number}: not a number in {' '.join(tokens)!r}") from None
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{path}:{number}: non-finite value")
    return values


def _read_tum(path: Path, rows: list[tuple[int, str]]) -> Trajectory:
    stamps, values = [], []
    for number, line in rows:
        tokens = line.split()
        if len(tokens) != 8:
            raise ValueError(f"{path}:{number}: {len(tokens)} columns, a TUM file has 8 "
                             "(t tx ty tz qx qy qz qw)")
        try:
            stamps.append(seconds_to_ns(tokens[0]))
        except ValueError as exc:
            raise ValueError(f"{path}:{number}: {exc}") from None
        values.append(_numbers(path, number, tokens[1:]))
    data = np.array(values)
    return _build(path, stamps, data[:, 0:3], data[:, 3:7], None, None, None)


def _read_csv(path: Path, rows: list[tuple[int, str]]) -> Trajectory:
    stamps, values = [], []
    width = None
    for number, line in rows:
        tokens = [tok.strip() for tok in line.split(",")]
        if tokens and tokens[-1] == "":
            tokens.pop()  # trailing comma
        if len(tokens) not in (8, 17):
            raise ValueError(f"{path}:{number}: {len(tokens)} columns, expected 8 "
                             "(t, p, q) or 17 (t, p, q, v, b_w, b_a)")
        if width is not None and len(tokens) != width:
            raise ValueError(f"{path}:{number}: {len(tokens)} columns, earlier rows have {width}")
        width = len(tokens)
        try:
            stamps.append(parse_ns(tokens[0]))
        except ValueError as exc:
            raise ValueError(f"{path}:{number}: {exc}") from None
        values.append(_numbers(path, number, tokens[1:]))
    data = np.array(values)
    q_xyzw = data[:, [4, 5, 6, 3]]  # file order is w, x, y, z
    if width == 17:
        return _build(path, stamps, data[:, 0:3], q_xyzw, data[:, 7:10], data[:, 10:13],
                      data[:, 13:16])
    return _build(path, stamps, data[:, 0:3], q_xyzw, None, None, None)


def _build(path: Path, stamps: list[int], p: np.ndarray, q: np.ndarray, v: np.ndarray | None,
           bg: np.ndarray | None, ba: np.ndarray | None) -> Trajectory:
    t = np.array(stamps, dtype=np.int64)
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 1
        raise ValueError(f"{path}: timestamps not strictly increasing at data row {k + 1}")
    norms = np.linalg.norm(q, axis=1)
    if np.any(norms < 0.5):
        k = int(np.argmax(norms < 0.5))
        raise ValueError(f"{path}: row {k + 1} has a quaternion of norm {norms[k]:.3g}")
    return Trajectory(t, p, q / norms[:, None], v, bg, ba)


def write_tum(path: str | Path, trajectory: Trajectory) -> None:
    """Write ``t[s] tx ty tz qx qy qz qw`` lines (the format evo reads), stamps exact.

    Positions and quaternion components get nine decimals (nanometres; far below any
    ground truth's accuracy), so a write/read round trip loses nothing that matters.
    """
    lines = ["# t[s] tx ty tz qx qy qz qw"]
    for t, p, q in zip(trajectory.t_ns, trajectory.positions, trajectory.quats_xyzw):
        lines.append(f"{ns_to_seconds_text(t)} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                     f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}")
    Path(path).write_text("\n".join(lines) + "\n")
