"""How much work the estimator spends per second of data, in levels a host can lower.

A live node that cannot keep up with its inputs falls further behind every second until
its queues overflow and IMU samples are lost (then the estimate is worse than any
cheaper one). So a host that sees itself lagging sheds load instead: level 0 is the
configuration as given; each higher level is cheaper, by the knobs that cost the most
per second of data, in the order that costs accuracy least:

1. keyframes at least 0.15 s apart, one solver iteration per keyframe (fixed-lag; iSAM2
   always takes one);
2. keyframes at least 0.2 s apart, 60 % of the tracks;
3. keyframes at least 0.25 s apart, the track floor (``node.min_features_under_load``).

Measured on the bundled bag (isam2, 100 tracks, keyframes at least 0.1 s apart: 0.050 m
ATE): 0.15 s apart 0.041 m in 0.6 of the time, 0.2 s apart 0.054 m in 0.45, with 60
tracks 0.056 m in 0.37, 40 tracks and 0.25 s 0.097 m in 0.34. Fewer keyframes cost
little: at 20 Hz images most keyframes come from the parallax rule, not the time rule.

The levels only change per-keyframe settings; the graph, its states and the tracks
already in it stay, so moving between levels costs nothing and loses nothing.
"""
from __future__ import annotations

from dataclasses import dataclass

from .config import Config


@dataclass(frozen=True)
class Effort:
    """The per-keyframe settings of one level."""

    level: int
    max_features: int
    max_iterations: int
    min_keyframe_interval_s: float

    def describe(self) -> str:
        return (f"{self.max_features} tracks, {self.max_iterations} solver iteration"
                f"{'s' if self.max_iterations != 1 else ''}, keyframes at least "
                f"{self.min_keyframe_interval_s:.2f} s apart")


def effort_levels(cfg: Config) -> list[Effort]:
    """Level 0 (the configuration) first, the cheapest last."""
    tracks = cfg["tracks.max_features"]
    floor = min(cfg["node.min_features_under_load"], tracks)
    iterations = cfg["fixed_lag.max_iterations"]
    interval = cfg["keyframe.min_interval_s"]
    slowest = cfg["keyframe.max_interval_s"]
    def apart(s: float) -> float:
        return max(interval, min(s, slowest))

    return [
        Effort(0, tracks, iterations, interval),
        Effort(1, tracks, 1, apart(0.15)),
        Effort(2, max(floor, round(0.6 * tracks)), 1, apart(0.2)),
        Effort(3, floor, 1, apart(0.25)),
    ]
