"""Reading bags: rosbag2 directories (sqlite3 or mcap) and ROS 1 ``.bag`` files.

A rosbag2 bag is a directory (whatever its name, ``session.bag/`` included);
a ROS 1 bag is a file. Messages come out in time order as CDR bytes of the
ROS 2 type (ROS 1 messages are converted), so any of them can be copied into a
rosbag2 bag or published as they are. Also here: picking topics by name
patterns and the REP 145 IMU prefixes a bag holds.
"""
from __future__ import annotations

import fnmatch
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from rosbags.convert.converter import generate_message_converter
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader as Reader2

from wimu_ros.bag.typestore import typestore

DATA_RAW = 'imu/data_raw'
MAG = 'imu/mag'
DATA = 'imu/data'
RPY = 'rpy'


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: its ROS 2 type, message count and recorded QoS profiles."""

    name: str
    msgtype: str
    count: int
    offered_qos: tuple[Any, ...] = ()


class BagReader:
    """An open bag (context manager). ``topics`` maps topic name -> TopicInfo."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f'{self.path}: no such bag')
        self.is_ros1 = self.path.is_file()
        try:
            if self.is_ros1:
                self._reader: Any = AnyReader([self.path], default_typestore=typestore())
            else:
                self._reader = Reader2(self.path)
            self._reader.open()
        except Exception as exc:  # rosbags raises several reader error types
            raise ValueError(f'{self.path}: cannot open bag: {exc}') from exc
        self._converters: dict[str, Callable[[bytes], bytes | memoryview]] = {}
        self.topics: dict[str, TopicInfo] = {}
        for conn in self._reader.connections:
            qos = tuple(getattr(conn.ext, 'offered_qos_profiles', ()) or ())
            old = self.topics.get(conn.topic)
            count = conn.msgcount + (old.count if old else 0)
            self.topics[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count, qos)

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        self._reader.close()

    @property
    def start_time(self) -> int:
        """First message time, ns (0 for an empty bag)."""
        return int(self._reader.start_time) if self.message_count else 0

    @property
    def end_time(self) -> int:
        """Last message time, ns (0 for an empty bag); rosbags reports one past it."""
        return int(self._reader.end_time) - 1 if self.message_count else 0

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def select(self, patterns: Sequence[str] | None) -> list[str]:
        """Topics of this bag matching any pattern (fnmatch; None = all)."""
        return select_topics(self.topics, patterns)

    def raw_messages(self, topics: Iterable[str] | None = None, start: int | None = None,
                     stop: int | None = None) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, time ns, CDR bytes) in time order; ROS 1 data converted to CDR.

        ``start``/``stop`` bound the time in ns (stop exclusive).
        """
        wanted = None if topics is None else set(topics)
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if wanted is not None and not conns:
            return
        for conn, t, raw in self._reader.messages(connections=conns, start=start, stop=stop):
            yield conn.topic, conn.msgtype, int(t), self._to_cdr(raw, conn.msgtype)

    def messages(self, topics: Iterable[str] | None = None, start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[str, str, int, Any]]:
        """(topic, msgtype, time ns, message object) in time order."""
        store = typestore()
        for topic, msgtype, t, raw in self.raw_messages(topics, start, stop):
            try:
                msg = store.deserialize_cdr(raw, msgtype)
            except Exception as exc:  # rosbags serde errors carry no position
                raise ValueError(f'{self.path}: topic {topic} at t={t} ns: cannot decode '
                                 f'{msgtype}: {exc}') from exc
            yield topic, msgtype, t, msg

    def _to_cdr(self, raw: bytes, msgtype: str) -> bytes | memoryview:
        if not self.is_ros1:
            return raw
        conv = self._converters.get(msgtype)
        if conv is None:
            if msgtype not in typestore().fielddefs:
                raise ValueError(f'{self.path}: ROS 1 type {msgtype} has no ROS 2 counterpart')
            conv = generate_message_converter(self._reader.typestore, typestore(), msgtype,
                                              msgtype, {}, src_is2=False, dst_is2=True)
            self._converters[msgtype] = conv
        return conv(raw)


def select_topics(topics: Iterable[str], patterns: Sequence[str] | None) -> list[str]:
    """Names in ``topics`` matching any fnmatch pattern ('*' spans '/'); None = all."""
    names = sorted(topics)
    if patterns is None:
        return names
    return [n for n in names if any(fnmatch.fnmatchcase(n, p) for p in patterns)]


def normalize_prefix(prefix: str) -> str:
    """'/wimu/forearm/' -> '/wimu/forearm'; '/' and '' -> '' (the root namespace)."""
    p = prefix.strip().rstrip('/')
    if p and not p.startswith('/'):
        p = '/' + p
    return p


def prefix_topic(prefix: str, suffix: str) -> str:
    """Full topic name of ``suffix`` below ``prefix`` ('/' = root namespace)."""
    return f'{normalize_prefix(prefix)}/{suffix}'


def sensor_name(prefix: str) -> str:
    """The sensor's name: the prefix's last part ('/wimu/forearm' -> 'forearm'; root -> 'imu')."""
    p = normalize_prefix(prefix)
    return p.rsplit('/', 1)[-1] if p else 'imu'


def imu_prefixes(topics: Iterable[str]) -> list[str]:
    """Prefixes P with a ``P/imu/data_raw`` topic, sorted ('' = root namespace)."""
    tail = '/' + DATA_RAW
    return sorted(t[: -len(tail)] for t in topics if t.endswith(tail))
