"""What the fault and calibration benchmarks share: their flights, and the table row of a
fault's ATE against the same flight without it.

Flights: ``synthetic`` room flights of 30 s, or an EuRoC sequence's real IMU (shared/data,
synthesized tracks), 60 s from 20 s in.
"""
from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

from vio_backend.core.config import Config
from vio_backend.sim.bag_maker import Recording, euroc_recording, synthetic_recording
from vio_backend.sim.features import TrackParams

EUROC = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc"


def recording_of(kind: str, seed: int) -> Recording:
    if kind == "synthetic":
        return synthetic_recording(Config(), TrackParams(), seed, duration_s=30.0)
    return euroc_recording(EUROC / kind, Config(), TrackParams(), seed=seed,
                           start_offset_s=20.0, duration_s=60.0)


def ratio_row(kind: str, label: str, ates: list[float | None], clean: list[float]) -> str:
    """``| kind | label | ATE min – max | × clean: min – median – max |`` over runs whose
    ATE is None when they never started; ``clean`` pairs each run with its reference."""
    started = [(a, c) for a, c in zip(ates, clean) if a is not None]
    values = [a for a, _ in started]
    ratios = [a / c for a, c in started if c]
    lost = len(ates) - len(started)
    return (f"| {kind} | {label} | {min(values):.3f} – {max(values):.3f} | "
            f"{min(ratios):.2f} – {statistics.median(ratios):.2f} – {max(ratios):.2f}"
            f"{f' ({lost} never started)' if lost else ''} |")


def write_results(path: str, results: dict[tuple, float | None], fields: tuple[str, ...]) -> None:
    """Every run as JSON: its job tuple's values under ``fields``, and its ``ate_m``."""
    rows: list[dict[str, Any]] = [{**dict(zip(fields, job)), "ate_m": ate_m}
                                  for job, ate_m in results.items()]
    Path(path).write_text(json.dumps(rows, indent=2))
