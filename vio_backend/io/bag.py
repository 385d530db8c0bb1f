"""Reading and writing recorded data (rosbag2 with MCAP or sqlite3 storage, ROS 1 .bag),
without a ROS installation: a thin layer over ``rosbags``.

Readers yield messages in header-stamp order, which is what an estimator needs and what a
bag's log (receive) time is not: a feature tracker publishes an image's tracks tens of
milliseconds after the IMU samples of the same instant. A bounded reorder buffer (a heap
holding ``lookahead_ns`` of log time) restores stamp order with bounded memory on long bags.
Arrival (log) order is available too, for tests of what a live host receives.

Every failure (missing path, not a bag, corrupt or truncated storage, absent topics, wrong
types) becomes a :class:`BagError` with a one-line reason naming the file or topic. A
failure in the middle of a bag is raised by the iterator after everything read before it
has been yielded, so a caller keeps what it has computed.
"""
from __future__ import annotations

import heapq
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Iterable, Iterator, Mapping, NamedTuple

from rosbags.highlevel import AnyReader
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from .messages import RosbagsTypes, stamp_to_ns

DEFAULT_LOOKAHEAD_NS = 500_000_000
# rosbag2 metadata version 8 is what ROS 2 Jazzy's rosbag2 (0.26) writes and reads.
BAG_VERSION = 8
LATCHED_QOS = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE,
                  QosDurability.TRANSIENT_LOCAL, QosTime(0, 0), QosTime(0, 0),
                  QosLiveliness.AUTOMATIC, QosTime(0, 0), False)


class BagError(Exception):
    """A bag that cannot be read or written; the message is one line naming the file."""


class BagMessage(NamedTuple):
    topic: str
    msgtype: str
    t_ns: int      # header stamp, or log time for messages without a header
    msg: Any


class LoggedMessage(NamedTuple):
    """A message as the storage holds it: with its log (write) time and its stamp."""

    topic: str
    msgtype: str
    log_ns: int
    t_ns: int      # header stamp, or log time for messages without a header
    msg: Any


@dataclass(frozen=True)
class TopicSummary:
    msgtype: str
    count: int


@dataclass(frozen=True)
class BagSummary:
    path: Path
    topics: dict[str, TopicSummary]
    start_ns: int
    end_ns: int

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    @property
    def duration_s(self) -> float:
        return max(self.end_ns - self.start_ns, 0) / 1e9

    def describe(self) -> str:
        """Multi-line text for a terminal: duration, then one line per topic."""
        lines = [f"{self.path}: {self.duration_s:.1f} s, {self.message_count} messages"]
        lines += [f"  {name}  {t.msgtype}  {t.count}" for name, t in sorted(self.topics.items())]
        return "\n".join(lines)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def jazzy_typestore() -> Any:
    return get_typestore(Stores.ROS2_JAZZY)


@contextmanager
def open_bag(path: str | Path) -> Iterator[AnyReader]:
    """An open ``AnyReader`` on a rosbag2 directory, a bare .mcap/.db3 file or a ROS 1 .bag.

    Bags without embedded type definitions are read with the ROS 2 Jazzy types.
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such file or directory")
    try:
        reader = AnyReader([path], default_typestore=jazzy_typestore())
        reader.open()
    # Any failure inside the storage parsers (struct, sqlite3, yaml, ... errors) means the
    # file is not a usable bag; say so in one line rather than leak a parser traceback.
    except Exception as exc:  # noqa: BLE001
        hint = ""
        if "end magic" in str(exc):
            # rosbags needs the MCAP footer, which an interrupted recording lacks.
            hint = "; a truncated or unfinished MCAP file, try 'mcap recover'"
        raise BagError(f"{path}: not a readable bag ({_one_line(exc)}{hint})") from None
    try:
        yield reader
    finally:
        try:
            reader.close()
        except Exception:  # noqa: BLE001 - closing a broken file must not hide the real error
            pass


def _stamp(msg: Any, log_ns: int) -> int:
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    return log_ns if stamp is None else stamp_to_ns(stamp)


def read_logged(path: str | Path,
                topics: Mapping[str, str | None] | Iterable[str]) -> Iterator[LoggedMessage]:
    """Deserialized messages of ``topics`` in the storage's log-time (arrival) order.

    ``topics`` as for :func:`read_messages`, with the same refusals. A failure part-way is
    raised after every message read before it has been yielded.
    """
    expected = dict(topics) if isinstance(topics, Mapping) else {t: None for t in topics}
    path = Path(path)
    with open_bag(path) as reader:
        connections = [c for c in reader.connections if c.topic in expected]
        if not connections:
            present = ", ".join(sorted({c.topic for c in reader.connections})) or "none"
            raise BagError(f"{path}: none of the topics {', '.join(expected)} is in the bag "
                           f"(topics: {present})")
        for connection in connections:
            want = expected[connection.topic]
            if want is not None and connection.msgtype != want:
                raise BagError(f"{path}: topic {connection.topic} has type "
                               f"{connection.msgtype}, expected {want}")
        raw = reader.messages(connections=connections)
        count = 0
        while True:
            try:
                item = next(raw, None)
                if item is None:
                    return
                connection, log_ns, data = item
                msg = reader.deserialize(data, connection.msgtype)
            except Exception as exc:  # noqa: BLE001 - see open_bag: the storage is corrupt
                raise BagError(f"{path}: unreadable after {count} messages "
                               f"({_one_line(exc)})") from None
            count += 1
            yield LoggedMessage(connection.topic, connection.msgtype, log_ns,
                                _stamp(msg, log_ns), msg)


def read_messages(path: str | Path, topics: Mapping[str, str | None] | Iterable[str],
                  lookahead_ns: int = DEFAULT_LOOKAHEAD_NS,
                  arrival_order: bool = False) -> Iterator[BagMessage]:
    """Deserialized messages of ``topics`` in header-stamp order.

    ``topics`` is a list of names, or a mapping name -> expected type (e.g.
    ``{'/imu0': 'sensor_msgs/msg/Imu'}``; None accepts any type). Topics absent from the
    bag are skipped, but at least one must be present. Stamp order is exact for messages
    logged at most ``lookahead_ns`` after their stamp; a message logged later than that is
    yielded as soon as it is read, out of order, so consumers should still check time.
    Ties keep log order. A stamp more than ``lookahead_ns`` behind the newest one read is a
    jump back in time (a looped recording), not a late message: everything buffered before
    it is yielded first, so the two passes never interleave.

    ``arrival_order=True`` yields the messages in log order instead, unsorted, as a live
    subscriber would have received them.
    """
    logged = read_logged(path, topics)
    if arrival_order:
        for item in logged:
            yield BagMessage(item.topic, item.msgtype, item.t_ns, item.msg)
        return
    heap: list[tuple[int, int, BagMessage]] = []
    count = 0
    newest: int | None = None
    # Stamps after a jump are compared with log time shifted by the jumps so far, so the
    # buffer keeps reordering within the later pass instead of letting everything through.
    shift = 0
    try:
        for item in logged:
            count += 1
            if newest is not None and item.t_ns < newest - lookahead_ns:
                while heap:
                    yield heapq.heappop(heap)[2]
                shift += newest - item.t_ns
                newest = None
            newest = item.t_ns if newest is None else max(newest, item.t_ns)
            heapq.heappush(heap, (item.t_ns, count,
                                  BagMessage(item.topic, item.msgtype, item.t_ns, item.msg)))
            while heap and heap[0][0] + shift <= item.log_ns - lookahead_ns:
                yield heapq.heappop(heap)[2]
    except BagError:
        while heap:
            yield heapq.heappop(heap)[2]
        raise
    while heap:
        yield heapq.heappop(heap)[2]


def bag_summary(path: str | Path) -> BagSummary:
    """Topics, types, message counts and time span (log time) of a bag."""
    path = Path(path)
    with open_bag(path) as reader:
        topics = {name: TopicSummary(info.msgtype or "?", info.msgcount)
                  for name, info in reader.topics.items()}
        if reader.message_count == 0:
            return BagSummary(path, topics, 0, 0)
        return BagSummary(path, topics, reader.start_time, reader.end_time)


class BagWriter:
    """Write a rosbag2 directory (MCAP storage with zstd-compressed chunks by default).

    >>> with BagWriter(out) as bag:
    ...     bag.add_topic('/imu0', 'sensor_msgs/msg/Imu')
    ...     bag.write('/imu0', t_ns, imu_to_msg(bag.types, sample))

    Messages may be written in any order; log time is the ``t_ns`` given to :meth:`write`.
    """

    def __init__(self, path: str | Path, *, storage: str = "mcap", compress: bool = True,
                 typestore: Any = None) -> None:
        self.path = Path(path)
        if storage not in ("mcap", "sqlite3"):
            raise BagError(f"{self.path}: unknown storage {storage!r} (mcap or sqlite3)")
        if self.path.exists():
            raise BagError(f"{self.path}: exists already; not overwriting")
        self.typestore = typestore if typestore is not None else jazzy_typestore()
        self.types = RosbagsTypes(self.typestore)
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=plugin)
        if compress and storage == "mcap":
            # Chunk compression inside the MCAP file: readable by ROS 2's MCAP plugin and by
            # rosbags alike, unlike rosbag2's file/message compression modes.
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._connections: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def __enter__(self) -> "BagWriter":
        try:
            self._writer.open()
        except Exception as exc:  # noqa: BLE001 - e.g. an unwritable directory
            raise BagError(f"{self.path}: cannot create ({_one_line(exc)})") from None
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._writer.close()

    def add_topic(self, name: str, msgtype: str, *, latched: bool = False) -> None:
        """Declare a topic; ``latched`` offers transient-local QoS (as for /tf_static), so
        ``ros2 bag play`` delivers it to late subscribers."""
        if name in self._connections:
            raise BagError(f"{self.path}: topic {name} added twice")
        qos = [LATCHED_QOS] if latched else []
        self._connections[name] = self._writer.add_connection(
            name, msgtype, typestore=self.typestore, offered_qos_profiles=qos)
        self.counts[name] = 0

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        connection = self._connections.get(topic)
        if connection is None:
            raise BagError(f"{self.path}: topic {topic} was not added")
        data = self.typestore.serialize_cdr(msg, connection.msgtype)
        self._writer.write(connection, int(t_ns), data)
        self.counts[topic] += 1
