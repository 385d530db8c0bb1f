"""The metrics.json of a replay (DESIGN §5) and its one-screen summary.

Everything in the dictionary is plain Python (dict, list, str, int, float, bool, None) so
it serializes as strict JSON and reads back identically; non-finite floats become None.
Metrics that cannot be computed are None, with the reason in ``notes``, so a run
without ground truth or a failed run still yields a complete file.
"""
from __future__ import annotations

import dataclasses
import json
import math
from enum import Enum
from pathlib import Path, PurePath
from typing import Any, Mapping, Sequence

import numpy as np

from vio_backend.eval.metrics import ate, latency_stats, rpe, scale_error


def to_plain(value: Any) -> Any:
    """Recursively convert numpy types, enums, paths and dataclasses to JSON-ready values.

    Raises TypeError for anything else, rather than writing an unreadable ``repr``.
    """
    if isinstance(value, Enum):
        return to_plain(value.value)
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.generic):
        return to_plain(value.item())
    if isinstance(value, np.ndarray):
        return to_plain(value.tolist())
    if isinstance(value, PurePath):
        return str(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_plain({f.name: getattr(value, f.name) for f in dataclasses.fields(value)})
    if isinstance(value, Mapping):
        return {str(to_plain(k)): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [to_plain(v) for v in value]
    raise TypeError(f"cannot store a {type(value).__name__} in metrics.json")


def build_metrics(*, num_keyframes: int, wall_time_s: float,
                  bag_duration_s: float | None,
                  keyframe_update_ms: Sequence[float] | np.ndarray,
                  final_state: Mapping[str, Any] | None = None,
                  estimate: Any | None = None, reference: Any | None = None,
                  rpe_delta_m: float = 1.0, max_diff_s: float = 0.01,
                  extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Assemble metrics.json: accuracy against ``reference`` (if any), timing, final state.

    ``estimate``/``reference`` are trajectories (``t_ns``, ``positions``, ``quats_xyzw``);
    the headline ``ate_rmse_m`` is SE(3)-aligned, as DESIGN §5 requires.
    ``realtime_factor`` = bag duration / wall time (> 1 is faster than real time).
    ``extra`` adds top-level keys; it may not overwrite the ones built here.
    """
    notes: list[str] = []
    ate_summary = None
    rpe_result = None
    scale = None
    if reference is None:
        notes.append("no ground truth: ATE and RPE not computed")
    elif estimate is None or len(estimate.t_ns) == 0:
        notes.append("empty estimate: ATE and RPE not computed")
    else:
        try:
            ate_summary = ate(estimate, reference, max_diff_s=max_diff_s, align="se3").summary()
            scale = scale_error(estimate, reference, max_diff_s=max_diff_s)
        except ValueError as exc:
            notes.append(f"ATE not computed: {exc}")
        try:
            rpe_result = rpe(estimate, reference, delta=rpe_delta_m, unit="m",
                             max_diff_s=max_diff_s)
        except ValueError as exc:
            notes.append(f"RPE not computed: {exc}")

    realtime = (bag_duration_s / wall_time_s
                if bag_duration_s is not None and wall_time_s > 0 else None)
    metrics: dict[str, Any] = {
        "ate_rmse_m": ate_summary["rmse_m"] if ate_summary else None,
        "ate": ate_summary,
        "scale_error": scale,
        "rpe": rpe_result,
        "num_keyframes": int(num_keyframes),
        "wall_time_s": float(wall_time_s),
        "bag_duration_s": bag_duration_s,
        "realtime_factor": realtime,
        "keyframe_update_ms": latency_stats(keyframe_update_ms),
        "final_state": final_state,
        "notes": notes,
    }
    if extra:
        clash = sorted(set(extra) & set(metrics))
        if clash:
            raise ValueError(f"extra metrics would overwrite built-in keys: {clash}")
        metrics.update(extra)
    return to_plain(metrics)


def write_metrics(path: str | Path, metrics: Mapping[str, Any]) -> Path:
    """Write strict JSON (indent 2, sorted keys) so runs diff cleanly against each other."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(to_plain(metrics), indent=2, sort_keys=True, allow_nan=False)
                   + "\n", encoding="utf-8")
    return out


def _num(value: Any, fmt: str, unit: str = "") -> str:
    return "n/a" if value is None else f"{value:{fmt}}{unit}"


def format_summary(metrics: Mapping[str, Any]) -> str:
    """A few lines for the end of a replay: accuracy, keyframes, speed, update latency,
    what the input adapter had to drop or recover from, and the check of the camera's
    extrinsic rotation once it has judged.

    Works on the dictionary from build_metrics or on a metrics.json read back.
    """
    lines = []
    ate_s = metrics.get("ate")
    if ate_s:
        lines.append(
            f"ATE  {ate_s['rmse_m']:.3f} m RMSE, SE(3)-aligned (mean {ate_s['mean_m']:.3f}, "
            f"max {ate_s['max_m']:.3f} m; {ate_s['num_matched']} poses, "
            f"{ate_s['coverage']:.0%} of the run)"
            + (f"; scale error {100 * metrics['scale_error']:+.2f} %"
               if metrics.get("scale_error") is not None else ""))
    else:
        lines.append("ATE  n/a")
    rpe_s = metrics.get("rpe")
    if rpe_s:
        lines.append(
            f"RPE  {rpe_s['trans_rmse_m']:.3f} m, {rpe_s['rot_rmse_deg']:.2f} deg RMSE per "
            f"{rpe_s['delta']:g} {rpe_s['delta_unit']} ({rpe_s['num_pairs']} segments)")
    else:
        lines.append("RPE  n/a")
    rtf = metrics.get("realtime_factor")
    lines.append(
        f"keyframes {metrics.get('num_keyframes', 0)}; "
        f"{_num(metrics.get('bag_duration_s'), '.1f', ' s')} of data in "
        f"{_num(metrics.get('wall_time_s'), '.1f', ' s')} "
        f"({_num(rtf, '.1f', 'x')} real time)")
    kf = metrics.get("keyframe_update_ms") or {}
    lines.append(
        f"keyframe update p50 {_num(kf.get('p50'), '.1f', ' ms')}, "
        f"p99 {_num(kf.get('p99'), '.1f', ' ms')}, max {_num(kf.get('max'), '.1f', ' ms')}")
    inputs = (metrics.get("final_state") or {}).get("inputs")
    if inputs:
        lines.append(
            f"inputs: {inputs.get('estimator_exceptions', 0)} estimator exceptions (each "
            f"reset the estimator), {inputs.get('malformed_feature_messages', 0)} malformed "
            f"feature messages, {inputs.get('features_other_camera', 0)} features of "
            "other cameras dropped")
    extrinsic = ((metrics.get("final_state") or {}).get("estimator") or {}).get(
        "extrinsic_check")
    if extrinsic:
        lines.append(f"extrinsic: {extrinsic}")
    lines.extend(f"note: {n}" for n in metrics.get("notes", []))
    return "\n".join(lines)
