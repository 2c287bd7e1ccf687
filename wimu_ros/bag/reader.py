"""Reading bags: rosbag2 directories (sqlite3 or mcap) and ROS 1 ``.bag`` files.

A rosbag2 bag is a directory (whatever its name, ``session.bag/`` included);
a ROS 1 bag is a file. Messages come out in time order as CDR bytes of the
ROS 2 type (ROS 1 messages are converted), so any of them can be copied into a
rosbag2 bag or published as they are. Also here: picking topics by name
patterns and the REP 145 IMU prefixes a bag holds.
"""
from __future__ import annotations

import fnmatch
import itertools
import sqlite3
import struct
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import apsw
import numpy as np
from rosbags.interfaces import Connection, ConnectionExtRosbag2, MessageDefinition, MessageDefinitionFormat
from rosbags.rosbag2 import Reader as Reader2
from rosbags.rosbag2 import ReaderError
from rosbags.rosbag2.metadata import ReaderMetadata, parse_qos
from rosbags.rosbag2.reader import DirectoryReader
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

from wimu_ros.bag.typestore import typestore
from wimu_ros.core.types import normalize_prefix  # noqa: F401 (the rule of every --prefix; a name of this module)

DATA_RAW = 'imu/data_raw'
MAG = 'imu/mag'
DATA = 'imu/data'
RPY = 'rpy'
DEFAULT_PATTERNS = ('/wimu/*', '/arm/*', '/reference/*', '/diagnostics')
"""The topics ``wimu record`` records unless told otherwise."""


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: its ROS 2 type, message count and recorded QoS profiles."""

    name: str
    msgtype: str
    count: int
    offered_qos: tuple[Any, ...] = ()


@dataclass
class RawChunk:
    """Consecutive messages of a bag: ``topics[index[k]]`` is message k's (topic, msgtype)."""

    topics: list[tuple[str, str]]
    index: np.ndarray
    times: np.ndarray
    data: list[Any]
    first: dict[str, int] = field(default_factory=dict)
    """Per topic: the index (in its topic, from the bag's start) of its first message here."""

    @classmethod
    def of(cls, items: Sequence[tuple[str, str, int, Any]]) -> RawChunk:
        """A chunk of (topic, msgtype, time, CDR) messages."""
        where: dict[tuple[str, str], int] = {}
        index = [where.setdefault((it[0], it[1]), len(where)) for it in items]
        return cls(list(where), np.array(index, dtype=np.int64),
                   np.array([it[2] for it in items], dtype=np.int64), [it[3] for it in items])

    def __len__(self) -> int:
        return len(self.data)

    def items(self) -> list[tuple[str, str, int, Any]]:
        """The messages as (topic, msgtype, time ns, CDR bytes)."""
        return [(*self.topics[i], t, d) for i, t, d in zip(self.index.tolist(), self.times.tolist(),
                                                            self.data)]

    def select(self, topic: str) -> np.ndarray:
        """Positions of ``topic``'s messages."""
        ks = [k for k, (name, _) in enumerate(self.topics) if name == topic]
        if not ks:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(np.isin(self.index, ks)) if len(ks) > 1 else np.flatnonzero(self.index == ks[0])


class SqliteFile(NamedTuple):
    """One database file of a rosbag2 SQLite bag (``BagReader.sqlite_files``)."""

    path: Path
    ids: dict[int, tuple[str, str]]
    """topic id -> (topic, msgtype)"""
    counts: dict[int, int]
    """topic id -> messages in this file"""
    messages: int
    """messages in this file (more than the counts' sum: some have no topic)"""


COUNT_TOPICS_MAX = 64
"""Topics up to which ``CountingSqlite3Reader`` counts in one pass (each row is compared
with every topic id; beyond this rosbags' own join is cheaper)."""


class CountingSqlite3Reader(Sqlite3Reader):
    """rosbags' SQLite storage reader with the same connections and metadata, its topics'
    message counts taken in one pass over the messages table (``count(*) FILTER`` per topic
    id). rosbags counts them with a join that builds an automatic index of the whole table
    on every open: 0.30 s CPU of an hour's 2-sensor 20 Hz bag (504,000 messages), this
    0.08 s (about a third of rosbags' raw iteration of that bag). Databases of schemas
    before 4 (rosbag2 before Iron; the ``message_definitions`` table), more than
    ``COUNT_TOPICS_MAX`` topics, or a path that is not a file: rosbags' own ``_open``."""

    def _open(self) -> None:
        if not isinstance(self.path, Path):
            super()._open()
            return
        conn = apsw.Connection(f'file:{self.path}?immutable=1',
                               flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)
        try:
            if not self._open_counting(conn.cursor()):
                super()._open()
        finally:
            conn.close()

    def _open_counting(self, cur: Any) -> bool:
        """rosbags' ``_open`` for schema 4 and later; False (nothing set) for anything else."""
        (tables,), = cur.execute('SELECT count(*) FROM sqlite_master WHERE type="table" AND name IN '
                                 '("messages", "topics", "schema", "message_definitions")').fetchall()
        if tables != 4:
            return False
        schema, = cur.execute('SELECT schema_version FROM schema').fetchone() or (-1,)
        if schema < 4:
            return False
        topics = cur.execute('SELECT id, name, type, serialization_format, offered_qos_profiles, '
                             'type_description_hash FROM topics ORDER BY id').fetchall()
        if len(topics) > COUNT_TOPICS_MAX or any(not isinstance(t[0], int) for t in topics):
            return False
        counts = cur.execute('SELECT ' + ', '.join(f'count(*) FILTER (WHERE topic_id = {t[0]})' for t in topics)
                             + ' FROM messages').fetchone() if topics else ()
        msgtypes = [{'name': x[0], 'encoding': x[1], 'msgdef': x[2], 'digest': x[3]} for x in cur.execute(
            'SELECT topic_type, encoding, encoded_message_definition, type_description_hash '
            'FROM message_definitions ORDER BY id')]
        formats = {'ros2msg': MessageDefinitionFormat.MSG, 'ros2idl': MessageDefinitionFormat.IDL}

        def msgdef(name: str) -> MessageDefinition:  # the first definition of that type, as rosbags
            found = next((x for x in msgtypes if x['name'] == name), None)
            if found is None:
                return MessageDefinition(MessageDefinitionFormat.NONE, '')
            return MessageDefinition(formats[found['encoding']], found['msgdef'])
        connections = [Connection(cid, topic, msgtype, msgdef(msgtype), digest, int(n),
                                  ConnectionExtRosbag2(fmt, parse_qos(qos)), self)
                       for (cid, topic, msgtype, fmt, qos, digest), n in zip(topics, counts)]
        (start, end, total), = cur.execute('SELECT MIN(timestamp), MAX(timestamp) + 1, COUNT(*) FROM messages')
        self.schema = schema
        self.msgtypes = msgtypes
        self.connections = connections
        self.metadata = ReaderMetadata(end - start if start is not None and end is not None else 0,
                                       start if start is not None else 2**63 - 1,
                                       end if end is not None else 0, total, None, None, None, None)
        return True


class BagReader:
    """An open bag (context manager). ``topics`` maps topic name -> TopicInfo.

    A bag that cannot be opened raises ValueError in one line naming it ("not a
    bag", or "run wimu reindex" for a rosbag2 folder whose writer died). Damage
    does not stop reading: an MCAP file rosbags cannot read is walked by
    ``repair.McapScan`` (damaged regions skipped), and ``decode`` skips a message
    that does not deserialise. Each is reported once through ``warn`` (default:
    kept in ``warnings``) and counted in ``skipped``.
    """

    def __init__(self, path: str | Path, warn: Callable[[str], None] | None = None) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f'{self.path}: no such bag')
        self.warnings: list[str] = []
        self._warn = warn or self.warnings.append
        self.skipped: dict[str, int] = {}
        """Messages skipped per topic (undecodable), and 'damaged regions' of the file."""
        self._index: dict[str, int] = {}
        self.is_ros1 = self.path.is_file()
        self._scan: Any = None
        self._mcap_file: Path | None = None
        if not self.is_ros1 and not (self.path / 'metadata.yaml').exists():
            from wimu_ros.bag.repair import RepairError, data_files
            try:
                storage, _ = data_files(self.path)
            except RepairError as exc:
                raise ValueError(str(exc)) from None
            raise ValueError(f'{self.path}: {storage} bag without metadata.yaml (its writer did not '
                             f'finish): run `wimu reindex {self.path}` first')
        try:
            if self.is_ros1:
                from rosbags.highlevel import AnyReader  # ROS 1 only (imported when needed)
                self._reader: Any = AnyReader([self.path], default_typestore=typestore())
            else:
                self._reader = Reader2(self.path)
                if isinstance(self._reader.storage, DirectoryReader):  # its SQLite files: counted in one pass
                    self._reader.storage.STORAGE_PLUGINS = {**DirectoryReader.STORAGE_PLUGINS,
                                                            'sqlite3': CountingSqlite3Reader}
            self._reader.open()
        except Exception as exc:  # rosbags raises several reader error types
            if not self.is_ros1 and self._open_salvage(exc):
                pass
            elif self.is_ros1:
                raise ValueError(f'{self.path}: not a bag ({_short(exc)})') from None
            else:
                hint = ('; `wimu reindex --force` rebuilds a damaged sqlite3 index'
                        if 'malformed' in str(exc) else '')
                raise ValueError(f'{self.path}: cannot open bag: {_short(exc)}{hint}') from None
        self._converters: dict[str, Callable[[bytes], bytes | memoryview]] = {}
        self.topics: dict[str, TopicInfo] = {}
        for conn in self._reader.connections:
            qos = tuple(getattr(conn.ext, 'offered_qos_profiles', ()) or ())
            old = self.topics.get(conn.topic)
            count = conn.msgcount + (old.count if old else 0)
            self.topics[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count, qos)

    def _open_salvage(self, exc: BaseException) -> bool:
        """An MCAP bag rosbags cannot open: read what ``repair.scan_mcap`` finds."""
        from wimu_ros.bag import repair
        try:
            storage, files = repair.data_files(self.path)
        except repair.RepairError:
            return False
        if storage != 'mcap' or len(files) != 1:
            return False
        try:
            scan = repair.scan_mcap(files[0])
        except (OSError, repair.RepairError):
            return False
        self._salvage(scan, f'rosbags cannot read it ({_short(exc)})')
        return True

    def _salvage(self, scan: Any, why: str) -> None:
        self._scan = scan
        self._reader = _ScanReader(scan, self._reader if hasattr(self, '_reader') else None)
        self.skipped['damaged regions'] = len(scan.damage)
        self._warn(f'{scan.path}: damaged MCAP, {why}; reading the {scan.message_count} messages '
                   'of its parts that parse'
                   + ''.join(f'; {d}' for d in scan.damage[:5])
                   + (f'; and {len(scan.damage) - 5} more' if len(scan.damage) > 5 else ''))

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

        ``start``/``stop`` bound the time in ns (stop exclusive). An MCAP file that
        fails part way is read on from where it failed by ``repair.McapScan``.
        """
        wanted = None if topics is None else set(topics)
        conns = [c for c in self._reader.connections if wanted is None or c.topic in wanted]
        if wanted is not None and not conns:
            return
        index = self._index
        last_t, at_last = -1, 0
        try:
            for conn, t, raw in self._reader.messages(connections=conns, start=start, stop=stop):
                t = int(t)
                at_last = at_last + 1 if t == last_t else 1
                last_t = t
                index[conn.topic] = index.get(conn.topic, -1) + 1
                if not isinstance(raw, (bytes, bytearray, memoryview)):  # a damaged sqlite row
                    self.undecodable(conn.topic, conn.msgtype, t, ValueError('no message bytes'))
                    continue
                yield conn.topic, conn.msgtype, t, self._to_cdr(raw, conn.msgtype)
        except (ReaderError, ValueError, OverflowError, KeyError, IndexError, EOFError, OSError,
                struct.error, *DB_ERRORS) as exc:
            if self.is_ros1:
                raise
            if self._scan is not None or not self._resalvage(exc):
                raise ValueError(f'{self.path}: cannot read on after message {sum(index.values()) + len(index)}: '
                                 f'{_short(exc)}') from None
            resume = last_t if last_t >= 0 else start
            skip = at_last if last_t >= 0 else 0
            for conn, t, raw in self._reader.messages(connections=conns, start=resume, stop=stop):
                if skip and t == last_t:
                    skip -= 1
                    continue
                skip = 0
                index[conn.topic] = index.get(conn.topic, -1) + 1
                yield conn.topic, conn.msgtype, int(t), raw

    def _resalvage(self, exc: BaseException) -> bool:
        from wimu_ros.bag import repair
        try:
            storage, files = repair.data_files(self.path)
            if storage != 'mcap' or len(files) != 1:
                return False
            scan = repair.scan_mcap(files[0])
        except (OSError, repair.RepairError):
            return False
        self._salvage(scan, f'rosbags failed part way ({_short(exc)})')
        return True

    def decode(self, topic: str, msgtype: str, t: int, raw: bytes | memoryview,
               index: int | None = None) -> Any | None:
        """The message object of ``raw``; None (warned, counted) when it does not deserialise.

        Call right after ``raw_messages`` yielded it: the warning names its index in
        the topic.
        """
        try:
            return typestore().deserialize_cdr(raw, msgtype)
        except Exception as exc:  # noqa: BLE001 - rosbags serde errors are of several types
            self.undecodable(topic, msgtype, t, exc, index)
            return None

    def undecodable(self, topic: str, msgtype: str, t: int, exc: BaseException,
                    index: int | None = None) -> None:
        """Count (and warn about) a message of ``topic`` that does not deserialise; ``index``:
        its index in the topic (default: the one ``raw_messages`` yielded last)."""
        n = self.skipped.get(topic, 0) + 1
        self.skipped[topic] = n
        if sum(v for k, v in self.skipped.items() if k != 'damaged regions') <= MAX_WARNINGS:
            at = self._index.get(topic, 0) if index is None else index
            self._warn(f'{self.path}: {topic} message {at} (t={t} ns): '
                       f'cannot deserialise {msgtype} ({_short(exc)}); skipped')

    def skipped_summary(self) -> str | None:
        """One line of what was skipped (None: nothing)."""
        msgs = {k: v for k, v in self.skipped.items() if k != 'damaged regions' and v}
        if not msgs and not self.skipped.get('damaged regions'):
            return None
        parts = [f'{v} undecodable message(s) on {k}' for k, v in sorted(msgs.items())]
        if self.skipped.get('damaged regions'):
            parts.append(f"{self.skipped['damaged regions']} damaged region(s) of the file")
        return f'{self.path}: skipped ' + ', '.join(parts)

    def sqlite_files(self) -> list[SqliteFile] | None:
        """For a rosbag2 SQLite bag stored as written (no compression): each database file
        with its topic ids -> (topic, msgtype), messages per topic id and in all; None for any
        other bag."""
        if self.is_ros1 or not isinstance(self._reader, Reader2):
            return None
        directory = getattr(self._reader, 'storage', None)  # rosbags' DirectoryReader
        meta = getattr(directory, 'metadata', None)
        if meta is None or getattr(meta, 'compression_mode', 'unknown'):
            return None
        out = []
        for storage in getattr(directory, 'storages', []):
            dbconn = getattr(storage, 'dbconn', None)
            if dbconn is None or not isinstance(getattr(storage, 'path', None), Path):
                return None
            ids = {int(i): (str(name), str(msgtype)) for i, name, msgtype in
                   dbconn.cursor().execute('SELECT id, name, type FROM topics')}
            # rosbags counted each topic id's messages when it opened the file
            counts = {int(c.id): int(c.msgcount) for c in getattr(storage, 'connections', ())}
            total = getattr(getattr(storage, 'metadata', None), 'message_count', None)
            if set(counts) != set(ids) or not isinstance(total, int):
                return None
            out.append(SqliteFile(Path(storage.path), ids, counts, total))
        return out or None

    def raw_chunks(self, topics: Iterable[str] | None = None, size: int = 8000) -> Iterator[RawChunk]:
        """``raw_messages`` in chunks of up to ``size`` messages (``RawChunk``); a plain SQLite
        bag is read with rosbags' query per database file, fetched in bulk."""
        files = self.sqlite_files()
        if files is None:  # raw_messages keeps the topics' message indices
            it = iter(self.raw_messages(topics))
            while items := list(itertools.islice(it, size)):
                chunk = RawChunk.of(items)
                counts = np.bincount(chunk.index, minlength=len(chunk.topics))
                for k, (topic, _) in enumerate(chunk.topics):
                    chunk.first[topic] = self._index[topic] - int(counts[k]) + 1
                yield chunk
            return
        wanted = None if topics is None else set(topics)
        for storage, (_, ids, _, _) in zip(self._reader.storage.storages, files):
            keep = {i: v for i, v in ids.items() if wanted is None or v[0] in wanted}
            if not keep:
                continue
            local = sorted(keep)
            lookup = np.zeros(max(local) + 1, dtype=np.int64)
            lookup[local] = np.arange(len(local))
            names = [keep[i] for i in local]
            cur = storage.dbconn.cursor().execute(
                'SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN '
                f'({",".join(str(i) for i in local)}) ORDER BY timestamp')
            while True:
                try:
                    rows = list(itertools.islice(cur, size))
                except apsw.Error as exc:
                    raise ValueError(f'{self.path}: cannot read on after message '
                                     f'{sum(self._index.values()) + len(self._index)}: {_short(exc)}') from None
                if not rows:
                    break
                ids_, times, data = zip(*rows)
                index = lookup[np.array(ids_, dtype=np.int64)]
                counts = np.bincount(index, minlength=len(names))
                first = {}
                for k, (topic, _) in enumerate(names):
                    if counts[k]:
                        first[topic] = self._index.get(topic, -1) + 1
                        self._index[topic] = first[topic] + int(counts[k]) - 1
                yield RawChunk(names, index, np.array(times, dtype=np.int64), list(data), first)

    def messages(self, topics: Iterable[str] | None = None, start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[str, str, int, Any]]:
        """(topic, msgtype, time ns, message object) in time order; undecodable ones skipped."""
        for topic, msgtype, t, raw in self.raw_messages(topics, start, stop):
            msg = self.decode(topic, msgtype, t, raw)
            if msg is not None:
                yield topic, msgtype, t, msg

    def _to_cdr(self, raw: bytes, msgtype: str) -> bytes | memoryview:
        if not self.is_ros1:
            return raw
        conv = self._converters.get(msgtype)
        if conv is None:
            from rosbags.convert.converter import generate_message_converter
            if msgtype not in typestore().fielddefs:
                raise ValueError(f'{self.path}: ROS 1 type {msgtype} has no ROS 2 counterpart')
            conv = generate_message_converter(self._reader.typestore, typestore(), msgtype,
                                              msgtype, {}, src_is2=False, dst_is2=True)
            self._converters[msgtype] = conv
        return conv(raw)


try:  # rosbags reads sqlite3 through apsw where it is installed
    import apsw
    DB_ERRORS: tuple[type[BaseException], ...] = (sqlite3.DatabaseError, apsw.Error)
except ImportError:  # pragma: no cover
    DB_ERRORS = (sqlite3.DatabaseError,)

MAX_WARNINGS = 10
"""Undecodable messages warned about one by one; later ones are only counted."""


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0][:200] if text else '') or type(exc).__name__


class _ScanReader:
    """rosbags' reader interface (connections, messages, times) over a repair.McapScan."""

    def __init__(self, scan: Any, previous: Any = None) -> None:
        from rosbags.interfaces import Connection, ConnectionExtRosbag2
        from rosbags.rosbag2.metadata import parse_qos
        self.scan = scan
        self._by_id = {}
        for cid, ch in scan.channels.items():
            try:
                qos = parse_qos(ch.qos) if ch.qos else []
            except Exception:  # noqa: BLE001 - damaged QoS text: none
                qos = []
            self._by_id[cid] = Connection(
                id=cid, topic=ch.topic, msgtype=ch.msgtype, msgdef=None, digest='',
                msgcount=scan.counts.get(cid, 0),
                ext=ConnectionExtRosbag2(serialization_format=ch.encoding or 'cdr',
                                         offered_qos_profiles=qos), owner=self)
        self.connections = list(self._by_id.values())
        times = [c.start for c in scan.chunks if c.count] + [c.end for c in scan.chunks if c.count]
        self.start_time = min(times, default=0)
        self.end_time = max(times, default=0) + 1

    def messages(self, connections: Sequence[Any] = (), start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[Any, int, bytes]]:
        names = {c.topic for c in connections}
        ids = {cid for cid, ch in self.scan.channels.items() if ch.topic in names} \
            if connections else None
        for ch, t, data in self.scan.messages(start, stop, ids):
            yield self._by_id[ch.id], t, data

    def close(self) -> None:
        pass


def select_topics(topics: Iterable[str], patterns: Sequence[str] | None) -> list[str]:
    """Names in ``topics`` matching any fnmatch pattern ('*' spans '/'); None = all."""
    names = sorted(topics)
    if patterns is None:
        return names
    return [n for n in names if any(fnmatch.fnmatchcase(n, p) for p in patterns)]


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


IMU_TYPE = 'sensor_msgs/msg/Imu'


def imu_input(topics: dict[str, TopicInfo], prefix: str) -> str | None:
    """The topic a sensor's samples are read from: ``P/imu/data_raw``; without one, ``P/imu/data``
    when it is a sensor_msgs/Imu (an IMU whose driver publishes only its own filter's output,
    as many do: its gyro and accelerometer are read, its orientation is not used). None: neither."""
    for suffix in (DATA_RAW, DATA):
        info = topics.get(prefix_topic(prefix, suffix))
        if info is not None and (suffix == DATA_RAW or info.msgtype == IMU_TYPE):
            return info.name
    return None


def data_only_prefixes(topics: dict[str, TopicInfo]) -> list[str]:
    """Prefixes P with a sensor_msgs/Imu ``P/imu/data`` and no ``P/imu/data_raw``, sorted."""
    tail = '/' + DATA
    return sorted(t[: -len(tail)] for t, info in topics.items()
                  if t.endswith(tail) and info.msgtype == IMU_TYPE and t[: -len(tail)] + '/' + DATA_RAW not in topics)
