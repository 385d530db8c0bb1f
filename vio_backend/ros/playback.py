"""The bag player's timing and naming, without rclpy.

The player (``bag_player.py``) reads a bag with :func:`vio_backend.io.bag.read_messages`
(header-stamp order) and publishes each message when its time has come: message ``i`` is
due ``(t_i - t_0) / rate`` seconds of wall time after the start. Before each message whose
stamp is newer than the last published clock, /clock is set to that stamp, so a node with
``use_sim_time`` sees the data's time. This module holds those rules so they are tested
here; the player only sleeps and publishes.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Iterator, NamedTuple

# Topics that keep their absolute name whatever the player's namespace (the TF tree and
# the clock are global by convention); the others are published relative to it, so with
# no namespace they keep exactly the bag's names.
GLOBAL_TOPICS = ("/tf", "/tf_static", "/clock")
# Topics offered latched (transient local), so that a node started later still gets them.
LATCHED_TOPICS = ("/tf_static",)


def publish_name(topic: str) -> str:
    """The name the player publishes a bag topic under (relative unless global)."""
    return topic if topic in GLOBAL_TOPICS else topic.lstrip("/")


def is_latched(topic: str) -> bool:
    return topic in LATCHED_TOPICS


class Due(NamedTuple):
    """One message to publish: when (seconds after the start), and whether /clock must be
    set to its stamp first."""

    wall_offset_s: float
    publish_clock: bool
    topic: str
    msgtype: str
    t_ns: int
    msg: Any


@dataclass
class Schedule:
    """Wall-clock offsets of a stream of (topic, msgtype, t_ns, msg) at ``rate``.

    ``rate`` 1.0 is real time, 2.0 twice as fast. The first stamp is the origin; a stamp
    earlier than the newest one seen (a message logged late) is due at once and never sets
    the clock back.
    """

    rate: float = 1.0

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError(f"rate must be > 0, got {self.rate}")

    def __call__(self, messages: Iterable[tuple[str, str, int, Any]]) -> Iterator[Due]:
        t0: int | None = None
        newest: int | None = None
        for topic, msgtype, t_ns, msg in messages:
            if t0 is None:
                t0 = t_ns
            advance = newest is None or t_ns > newest
            newest = t_ns if advance else newest
            offset = (newest - t0) * 1e-9 / self.rate
            yield Due(offset, advance, topic, msgtype, t_ns, msg)
