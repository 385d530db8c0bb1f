"""Drive an estimator straight from a ``Recording`` (no bag, no messages).

Tests and benchmarks use this to skip serialization; samples and frames are interleaved
in stamp order as a bag replay would deliver them (an image after the IMU sample with
the same stamp).
"""
from __future__ import annotations

from typing import Callable, Iterator

from ..core.estimator import Estimator, KeyframeOutput
from ..core.types import FeatureFrame, ImuSample
from .bag_maker import Recording


def events(recording: Recording) -> Iterator[ImuSample | FeatureFrame]:
    frames = recording.frames
    j = 0
    for i, t in enumerate(recording.imu_t_ns):
        yield ImuSample(int(t), recording.imu_acc[i], recording.imu_gyro[i])
        while j < len(frames) and frames[j].t_ns <= t:
            yield frames[j].to_feature_frame()
            j += 1


def run(estimator: Estimator, recording: Recording, keep_features: bool = True,
        skip: Callable[[ImuSample | FeatureFrame], bool] | None = None
        ) -> list[KeyframeOutput]:
    """All keyframe outputs of one pass; ``keep_features=False`` sends every image empty
    (the same timing, no vision) to show what vision contributes; the events ``skip``
    picks are never delivered (a gap in the IMU or in the images)."""
    outputs: list[KeyframeOutput] = []
    for event in events(recording):
        if skip is not None and skip(event):
            continue
        if isinstance(event, ImuSample):
            outputs += estimator.add_imu(event)
        elif keep_features:
            outputs += estimator.add_features(event)
        else:
            outputs += estimator.add_features(FeatureFrame(event.t_ns, event.ids[:0], event.xy[:0]))
    return outputs
