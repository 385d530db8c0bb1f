"""The node's logic fed as a player at a given rate and the middleware would feed it.

What happens to a live node that is slower than its inputs cannot be seen in an offline
replay, which waits for every solve. Here the messages are offered at their stamps'
pace divided by ``rate`` (as ``ros2 bag play --rate`` or the package's player would),
each is handled when the node is free, the node's clock reads the data time of the
moment it handles it (simulated time, as /clock would give it), and the time a callback
takes is the wall time it really took. A topic's queue holds at most ``depth`` messages
(KEEP_LAST, as the subscriptions are), so messages that wait while it is full are lost,
oldest first, as DDS would lose them. Benchmarks and tests use this to measure the node
under load, without ROS.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from ..io.messages import stamp_to_ns
from .logic import NodeLogic, Publications

IMU_TOPIC = "/imu0"


@dataclass
class PacedRun:
    """What a paced run did: messages lost per topic, keyframe odometry published, the
    longest the node was behind its inputs, and the wall time the callbacks took."""

    lost: Counter = field(default_factory=Counter)
    keyframes: list[Any] = field(default_factory=list)
    max_behind_s: float = 0.0
    busy_s: float = 0.0
    data_s: float = 0.0


def paced_run(logic: NodeLogic, messages: Sequence[tuple[str, Any]], rate: float,
              depth: int, timer: Callable[[], float] = time.perf_counter) -> PacedRun:
    """Feed ``messages`` ((topic, msg) in stamp order) into ``logic`` at ``rate`` times
    real time through queues of ``depth`` per topic; see the module docstring."""
    if not messages:
        return PacedRun()
    stamps = [stamp_to_ns(msg.header.stamp) for _, msg in messages]
    t0 = stamps[0]
    arrival = [(t - t0) * 1e-9 / rate for t in stamps]
    run = PacedRun(data_s=(stamps[-1] - t0) * 1e-9)
    waiting: dict[str, list[int]] = {}  # per topic: indices arrived and not yet handled
    clock = 0.0  # wall seconds since the start
    offered = 0
    handled: set[int] = set()
    nxt = 0
    while nxt < len(messages):
        if nxt in handled:
            nxt += 1
            continue
        clock = max(clock, arrival[nxt])
        while offered < len(messages) and arrival[offered] <= clock:
            topic = messages[offered][0]
            queue = waiting.setdefault(topic, [])
            queue.append(offered)
            if len(queue) > depth:  # the oldest waiting message of this topic is lost
                lost = queue.pop(0)
                handled.add(lost)
                run.lost[topic] += 1
            offered += 1
        if nxt in handled:
            continue
        topic, msg = messages[nxt]
        waiting[topic].remove(nxt)
        handled.add(nxt)
        run.max_behind_s = max(run.max_behind_s, clock - arrival[nxt])
        now_ns = t0 + int(clock * rate * 1e9)
        start = timer()
        pubs: Publications = (logic.on_imu(msg, now_ns) if topic == IMU_TOPIC
                              else logic.on_features(msg, now_ns))
        spent = timer() - start
        clock += spent
        run.busy_s += spent
        run.keyframes += pubs.odometry
        nxt += 1
    return run
