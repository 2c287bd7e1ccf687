"""Writing rosbag2 bags (sqlite3 or mcap) and building the messages wimu_ros writes.

``BagWriter`` adds a connection per topic on first use and counts messages per
topic. It makes what it wrote durable as it goes (``flush_period``): sqlite3
commits, MCAP closes its chunk and the file is synced, so a writer that dies
(SIGKILL, power cut) loses at most the last period; ``wimu reindex`` then
rebuilds the metadata (bag/repair.py). The ``*_msg`` builders make rosbags message objects of the Jazzy types;
``BagWriter.write`` serialises them with the shared type store, so nothing here
needs rclpy.
"""
from __future__ import annotations

import os
import shutil
import sqlite3
import struct
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import apsw
import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.enums import CompressionMode
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer
from rosbags.rosbag2.writer import WriterError

from wimu_ros.bag.cdr_fast import diagnostic_array as diagnostic_array_cdr  # noqa: F401 (wimu process)
from wimu_ros.bag.cdr_fast import split_stamp
from wimu_ros.bag.storages import STORAGES
from wimu_ros.bag.typestore import WIMU_PACKET, has_type, store_for, typestore
from wimu_ros.core.types import COV_NOT_PROVIDED, COV_ZERO, AmPacket, RawSample, stamp_to_ns

BAG_VERSION = 8
FLUSH_PERIOD = 0.5
"""s between commits (sqlite3) / closed chunks (MCAP): what a crash can lose at most."""

IMU = 'sensor_msgs/msg/Imu'
MAG = 'sensor_msgs/msg/MagneticField'
JOINT_STATE = 'sensor_msgs/msg/JointState'
VECTOR3_STAMPED = 'geometry_msgs/msg/Vector3Stamped'
DIAGNOSTIC_ARRAY = 'diagnostic_msgs/msg/DiagnosticArray'
CLOCK = 'rosgraph_msgs/msg/Clock'
RAW_TOPIC = '/wimu/raw'
"""Topic of the raw radio packets (WimuPacket) in bags."""


class _UnsyncedSqlite3Writer(Sqlite3Writer):
    """rosbags' SQLite writer with ``synchronous=OFF`` before its schema: rosbags creates the
    tables one statement (one transaction, two or three fsync calls) at a time, 0.15 s of
    waiting on this machine's disk before ``wimu process`` writes anything. For the bags not
    ``durable`` (their files are synced once at ``close``); the same database file."""

    SQLITE_SCHEMA = 'PRAGMA synchronous=OFF;\n' + Sqlite3Writer.SQLITE_SCHEMA


class SqlNotKnown(RuntimeError):
    """A statement ``_ApswConnection`` does not know how to run (a rosbags version that writes
    other SQL): refused, never run outside a transaction unnoticed."""


class _ApswConnection:
    """What rosbags' SQLite writer and ``BagWriter`` call of a ``sqlite3.Connection`` (and of
    its cursor: ``cursor()`` is the connection itself), over an apsw connection: apsw links a
    newer SQLite than Python's ``sqlite3`` on this platform, whose bulk inserts into a bag
    with the ``timestamp_idx`` index take less CPU (``write_blocks``: 0.44-0.47 s instead of
    0.53 s for the 360,000 output rows of an hour's 2-sensor 20 Hz bag). For the scratch bags
    of ``wimu process`` only (``BagWriter(scratch=True)``).

    The ``sqlite3`` module's transactions (its default ``isolation_level``), for the statements
    rosbags and ``BagWriter`` send, each known by its first word (``KINDS``): one that changes
    rows (INSERT, DELETE) opens a transaction when none is open, ``commit`` ends it; reads and
    the pragmas run as they are; ATTACH / DETACH need none open. rosbags' last statement,
    ``PRAGMA optimize``, is left out: the newer SQLite runs ANALYZE there (tables
    ``sqlite_stat1`` and ``sqlite_stat4`` in the bag, a schema other than rosbags' own, which
    ``copy_sqlite`` of that bag would then refuse to copy whole), the older one did not. Any
    other statement raises ``SqlNotKnown`` (test_bag_bulk: the commits counted by apsw's hook)."""

    KINDS = {'INSERT': 'change', 'DELETE': 'change', 'SELECT': 'read', 'ATTACH': 'read', 'DETACH': 'read',
             'PRAGMA': 'pragma'}
    """First word -> what the statement is: ``change`` (in a transaction), ``read`` (as it is)."""
    PRAGMAS = {'synchronous': 'read', 'journal_mode': 'read', 'table_info': 'read', 'encoding': 'read',
               'optimize': 'skip'}
    """``PRAGMA`` name -> ``read`` (run as it is) or ``skip`` (left out)."""

    def __init__(self, path: str | Path) -> None:
        self._db = apsw.Connection(str(path), flags=apsw.SQLITE_OPEN_READWRITE | apsw.SQLITE_OPEN_CREATE
                                   | apsw.SQLITE_OPEN_URI)

    def _kind(self, sql: str) -> str:
        """``change``, ``read`` or ``skip``; SqlNotKnown for anything else."""
        words = sql.split(None, 2)
        kind = self.KINDS.get(words[0].upper(), '') if words else ''
        if kind == 'pragma':
            kind = self.PRAGMAS.get(words[1].split('=', 1)[0].split('(', 1)[0].lower(), '') if len(words) > 1 else ''
        if not kind:
            raise SqlNotKnown(f'SQLite statement {" ".join(sql.split())[:80]!r}: not one the bag writer knows '
                              '(bag.writer._ApswConnection.KINDS); a rosbags version writing other SQL?')
        return kind

    def cursor(self) -> _ApswConnection:
        return self

    def execute(self, sql: str, params: Sequence[Any] = ()) -> Any:
        kind = self._kind(sql)
        if kind == 'skip':
            return self._db.execute('SELECT 1 WHERE 0')
        if kind == 'change' and self._db.getautocommit():
            self._db.execute('BEGIN')
        return self._db.execute(sql, params)

    def executemany(self, sql: str, rows: Any) -> Any:
        if self._kind(sql) != 'change':
            raise SqlNotKnown(f'SQLite executemany of {" ".join(sql.split())[:80]!r}: only row changes')
        if self._db.getautocommit():
            self._db.execute('BEGIN')
        return self._db.executemany(sql, rows)

    def executescript(self, script: str) -> Any:
        self.commit()  # as sqlite3's: the open transaction first, then the script as it is (rosbags' schema)
        return self._db.execute(script)

    def commit(self) -> None:
        if not self._db.getautocommit():
            self._db.execute('COMMIT')

    def rollback(self) -> None:
        if not self._db.getautocommit():
            self._db.execute('ROLLBACK')

    def close(self) -> None:
        self._db.close()


class _ScratchSqlite3Writer(_UnsyncedSqlite3Writer):
    """The unsynced writer on an ``_ApswConnection`` (``BagWriter(scratch=True)``)."""

    def __init__(self, path: Path, compression: CompressionMode) -> None:
        if compression == CompressionMode.STORAGE:
            super().__init__(path, compression)  # rosbags' refusal
        self.path = path / f'{path.name}.db3'
        self.conn = _ApswConnection(f'file:{self.path}')
        self.conn.executescript(self.SQLITE_SCHEMA)
        self.cursor = self.conn.cursor()


def _connect(path: Path, scratch: bool) -> Any:
    """A connection to the SQLite database ``path`` as ``BagWriter`` writes it."""
    return _ApswConnection(f'file:{path}') if scratch else sqlite3.connect(f'file:{path}', uri=True)


class BagWriter:
    """A rosbag2 bag being written; use as a context manager (closes on exit).

    ``counts`` holds messages written per topic. Closing on an exception still
    leaves a complete, readable bag with everything written so far.
    ``flush_period``: at most that many seconds between the writes made durable
    (``maybe_flush``, also called by every write); None: only at close.
    """

    def __init__(self, path: str | Path, storage: str = 'sqlite3',
                 flush_period: float | None = None, durable: bool = True, scratch: bool = False) -> None:
        """``durable=False`` (outputs that can be made again: ``wimu process``, ``wimu simulate``)
        skips SQLite's fsync calls while writing, which on a busy disk take longer than the
        writing; ``close`` then syncs the finished files once (``sync_tree``). ``scratch``
        (with ``durable=False``: a bag thrown away unless it is finished, as ``wimu process``
        writes under a temporary name) writes no rollback journal (journal_mode OFF): a failure
        part way leaves a database only good for deleting."""
        if storage not in STORAGES:
            raise ValueError(f'storage {storage!r}: expected one of {", ".join(STORAGES)}')
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f'{self.path}: output bag exists already')
        check_parent(self.path)
        self.flush_period = flush_period
        self.flushes = 0
        self._dirty = False
        self._last_flush = time.monotonic()
        self.storage = storage
        self.counts: dict[str, int] = {}
        self._types: dict[str, str] = {}
        self._conns: dict[str, Any] = {}
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=StoragePlugin[STORAGES[storage].plugin])
        self.durable = durable
        self.scratch = scratch and not durable
        if not durable:  # the schema too goes in without fsync calls
            plugin = _ScratchSqlite3Writer if self.scratch else _UnsyncedSqlite3Writer
            self._writer.STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.SQLITE3: plugin}
        self._writer.open()
        self._open = True
        self._pragmas()

    def _pragmas(self) -> None:
        if not self.durable and isinstance(getattr(self._writer, 'storage', None), Sqlite3Writer):
            # no fsync: a crash of this process still leaves a consistent database (the
            # rollback journal stays), only a power cut can lose what the OS had not written
            self._writer.storage.conn.execute('PRAGMA synchronous=OFF')
            if self.scratch:  # no copy of the pages a transaction changes (nor memory for one)
                self._writer.storage.conn.execute('PRAGMA journal_mode=OFF')

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        # a scratch bag left by an exception is deleted by its owner (wimu process): not synced
        # (a Ctrl-C then waits for no fsync); every other bag is synced as it closes
        self.close(sync=exc_type is None or not self.scratch)

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Any] = ()) -> None:
        """Declare ``topic`` with ``msgtype``; a second call must name the same type."""
        known = self._types.get(topic)
        if known is not None:
            if known != msgtype:
                raise ValueError(f'topic {topic}: type {msgtype} but already written as {known}')
            return
        store = store_for(msgtype)
        if msgtype not in store.fielddefs:
            raise KeyError(f'topic {topic}: message type {msgtype} is not in the type store')
        try:
            conn = self._writer.add_connection(topic, msgtype, typestore=store,
                                               offered_qos_profiles=list(offered_qos))
        except WriterError as exc:
            raise ValueError(f'topic {topic}: {exc}') from exc
        self._types[topic] = msgtype
        self._conns[topic] = conn
        self.counts[topic] = 0

    def write_raw(self, topic: str, msgtype: str, stamp_ns: int, data: bytes | memoryview) -> None:
        """Write one already serialised (CDR) message received at ``stamp_ns``."""
        if topic not in self._conns:
            self.add_topic(topic, msgtype)
        self._writer.write(self._conns[topic], int(stamp_ns), data)
        self.counts[topic] += 1
        self._dirty = True
        if self.flush_period is not None:
            self.maybe_flush()

    def maybe_flush(self) -> None:
        """``flush`` when the flush period has passed since the last one."""
        if self._dirty and time.monotonic() - self._last_flush >= (self.flush_period or 0.0):
            self.flush()

    def flush(self) -> None:
        """Make everything written so far durable (sqlite3 commit / MCAP chunk closed, synced)."""
        self._last_flush = time.monotonic()
        storage = getattr(self._writer, 'storage', None)
        if not self._open or storage is None or not self._dirty:
            return
        self._dirty = False
        self.flushes += 1
        if self.storage == 'sqlite3':
            storage.conn.commit()
        else:
            if storage.chunk.bio.tell():
                storage.close_chunk()
            storage.bio.flush()
            os.fsync(storage.bio.fileno())

    def write_many(self, items: Sequence[tuple[str, str, int, bytes | memoryview]]) -> None:
        """Write (topic, msgtype, time ns, CDR bytes) messages in this order, in bulk.

        The same bag as ``write_raw`` on each: SQLite gets one ``executemany``,
        MCAP its message records packed into the chunk directly.
        """
        if not items:
            return
        for topic, msgtype in dict.fromkeys((it[0], it[1]) for it in items):  # first-seen order
            if topic not in self._conns:
                self.add_topic(topic, msgtype)
            elif self._types[topic] != msgtype:
                self.add_topic(topic, msgtype)  # raises: a second type on one topic
        conns = self._conns
        writer = self._writer
        ids = [conns[it[0]].id for it in items]
        times = [int(it[2]) for it in items]
        if not _bulk(writer, ids, times, [it[3] for it in items]):
            for it, t in zip(items, times):
                writer.write(conns[it[0]], t, it[3])
        else:
            for topic, n in Counter(it[0] for it in items).items():
                writer.counts[conns[topic].id] += n
            writer.min_timestamp = min(writer.min_timestamp, min(times))
            writer.max_timestamp = max(writer.max_timestamp, max(times))
        for topic, n in Counter(it[0] for it in items).items():
            self.counts[topic] += n
        self._wrote()

    def _wrote(self) -> None:
        """After a bulk write: as after ``write_raw`` (dirty; flushed when the period has passed)."""
        self._dirty = True
        if self.flush_period is not None:
            self.maybe_flush()

    def copy_sqlite(self, files: Sequence[Any], topics: set[str]) -> bool:
        """Copy every message of ``topics`` from rosbag2 SQLite database ``files``
        (``BagReader.sqlite_files``: path, topic ids, messages per topic id) inside SQLite,
        bytes untouched, in time order.

        False (nothing copied) when this bag is not a plain SQLite one; then copy
        through ``write_many``.
        """
        writer = self._writer
        storage = getattr(writer, 'storage', None)
        if not isinstance(storage, Sqlite3Writer) or \
                getattr(writer, 'compression_mode', None) != CompressionMode.NONE:
            return False
        if self._copy_file(files, topics):
            return True
        for _, ids, _, _ in files:
            for topic, msgtype in ids.values():
                if topic in topics:
                    self.add_topic(topic, msgtype)
        conn = storage.conn
        for path, ids, counts, _ in files:
            mapping = {i: self._conns[t].id for i, (t, _) in ids.items() if t in topics}
            if not mapping:
                continue
            conn.commit()  # ATTACH cannot run inside a transaction
            conn.execute('ATTACH DATABASE ? AS wimu_src',
                         (path.resolve().as_uri() + '?mode=ro&immutable=1',))
            try:
                keys = ','.join(str(i) for i in mapping)
                case = ' '.join(f'WHEN {i} THEN {c}' for i, c in mapping.items())
                where = f'FROM wimu_src.messages WHERE topic_id IN ({keys})'
                # first and last time through the timestamp index (the counts are the reader's)
                span = [conn.execute(f'SELECT timestamp {where} ORDER BY timestamp {d} LIMIT 1').fetchone()
                        for d in ('ASC', 'DESC')]
                conn.execute(
                    f'INSERT INTO messages (topic_id, timestamp, data) SELECT CASE topic_id {case} END, '
                    f'timestamp, data {where} ORDER BY timestamp, id')
                conn.commit()
            finally:
                conn.execute('DETACH DATABASE wimu_src')
            for src_id in mapping:
                topic = ids[src_id][0]
                writer.counts[self._conns[topic].id] += counts[src_id]
                self.counts[topic] += counts[src_id]
            if span[0] is not None:
                writer.min_timestamp = min(writer.min_timestamp, int(span[0][0]))
                writer.max_timestamp = max(writer.max_timestamp, int(span[1][0]))
        self._wrote()
        return True

    def _copy_file(self, files: Sequence[Any], topics: set[str]) -> bool:
        """``copy_sqlite`` page by page: the input's database file copied whole over this
        bag's new one, then its other topics' messages deleted and its topics, message
        definitions and metadata rows rewritten as this writer writes them. Only where the
        result is the database ``copy_sqlite`` makes row by row, read back the same:
        nothing written here yet; one input file in rosbags' own schema (the same
        ``sqlite_master`` and ``schema`` rows as this bag's), rollback journal, no message
        without a topic; the copied topics' ids 1..k in order, as ``add_topic`` numbers them
        here. Messages keep their ids (time order with ties in id order, as the row copy
        orders them; the ones written later come after them). False: nothing done."""
        storage = self._writer.storage
        if len(files) != 1 or self._conns:
            return False
        path, ids, counts, total = files[0]
        copied = [i for i, (t, _) in ids.items() if t in topics]
        if not copied or copied != list(range(1, len(copied) + 1)) \
                or any(i <= len(copied) for i in ids if i not in copied) or sum(counts.values()) != total:
            return False
        try:
            with open(path, 'rb') as fh:
                head = fh.read(100)
        except OSError:
            return False
        if len(head) < 100 or not head.startswith(b'SQLite format 3\x00') or head[18:20] != b'\x01\x01':
            return False
        dst = Path(storage.path)

        def schema(conn: Any) -> tuple:
            return (conn.execute('SELECT type, name, tbl_name, sql FROM sqlite_master ORDER BY name').fetchall(),
                    conn.execute('SELECT * FROM schema').fetchall(), conn.execute('PRAGMA encoding').fetchall())
        src = sqlite3.connect(path.resolve().as_uri() + '?mode=ro&immutable=1', uri=True)
        try:
            if schema(src) != schema(storage.conn):
                return False
        finally:
            src.close()
        storage.conn.close()
        shutil.copyfile(path, dst)
        storage.conn = _connect(dst, self.scratch)
        storage.cursor = storage.conn.cursor()
        self._pragmas()
        conn = storage.conn
        gone = [i for i in ids if i not in copied and counts.get(i)]
        if gone:
            conn.execute(f'DELETE FROM messages WHERE topic_id IN ({",".join(map(str, gone))})')
        for table in ('metadata', 'topics', 'message_definitions'):
            conn.execute(f'DELETE FROM {table}')
        for i in copied:
            self.add_topic(*ids[i])
            if self._conns[ids[i][0]].id != i:  # cannot happen: ids are numbered as they are added
                raise RuntimeError(f'{dst}: topic {ids[i][0]} got id {self._conns[ids[i][0]].id}, not {i}')
            self._writer.counts[i] += counts[i]
            self.counts[ids[i][0]] += counts[i]
        keys = ','.join(map(str, copied))
        span = [conn.execute(f'SELECT timestamp FROM messages WHERE topic_id IN ({keys}) '
                             f'ORDER BY timestamp {d} LIMIT 1').fetchone() for d in ('ASC', 'DESC')]
        if span[0] is not None:
            self._writer.min_timestamp = min(self._writer.min_timestamp, int(span[0][0]))
            self._writer.max_timestamp = max(self._writer.max_timestamp, int(span[1][0]))
        conn.commit()
        self._wrote()
        return True

    def write_block(self, topic: str, msgtype: str, stamps_ns: Sequence[int] | np.ndarray,
                    block: bytes | np.ndarray, size: int) -> None:
        """Write len(stamps_ns) messages of one topic, each ``size`` bytes, from one block
        (``cdr_fast.encode``'s bytes or ``encode_buffer``'s uint8 array): SQLite cuts and
        inserts them in one statement."""
        self.write_blocks(stamps_ns, [(topic, msgtype, block, size)])

    def write_blocks(self, stamps_ns: Sequence[int] | np.ndarray,
                     blocks: Sequence[tuple[str, str, bytes | np.ndarray, int]]) -> None:
        """``write_block`` of each (topic, msgtype, block, size) in turn, all with the same
        times ``stamps_ns`` (e.g. imu/data and rpy of the same samples: their times are
        written out for SQLite once)."""
        n = len(stamps_ns)
        if n == 0:
            return
        for topic, _, block, size in blocks:
            if len(block) != n * size:
                raise ValueError(f'topic {topic}: {len(block)} bytes for {n} messages of {size}')
        storage = getattr(self._writer, 'storage', None)
        if not isinstance(storage, Sqlite3Writer) or \
                getattr(self._writer, 'compression_mode', None) != CompressionMode.NONE:
            for topic, msgtype, block, size in blocks:
                block = bytes(block)
                self.write_topic(topic, msgtype, stamps_ns, [block[i:i + size] for i in range(0, n * size, size)])
            return
        times = np.asarray(stamps_ns, dtype=np.int64)
        stamps = str(times.tolist())
        first, last = int(times.min()), int(times.max())
        writer = self._writer
        for topic, msgtype, block, size in blocks:
            self.add_topic(topic, msgtype)
            cid = self._conns[topic].id
            # the stamps as a JSON array: SQLite's json_each walks it, substr cuts the block; the
            # order by position sorts the (position, stamp) pairs only, before the cutting (an
            # ORDER BY on the outer query sorted the rows with their bytes: a third of the time)
            storage.cursor.execute(
                'INSERT INTO messages (topic_id, timestamp, data) SELECT ?, t, substr(?, k * ? + 1, ?) '
                'FROM (SELECT key AS k, value AS t FROM json_each(?) ORDER BY key)',
                (cid, block, size, size, stamps))
            writer.counts[cid] += n
            writer.min_timestamp = min(writer.min_timestamp, first)
            writer.max_timestamp = max(writer.max_timestamp, last)
            self.counts[topic] += n
        self._wrote()

    def write_topic(self, topic: str, msgtype: str, stamps_ns: Sequence[int] | np.ndarray,
                    datas: Sequence[bytes]) -> None:
        """Write many messages of one topic (times ``stamps_ns``) in bulk."""
        self.write_many(list(zip([topic] * len(datas), [msgtype] * len(datas),
                                 np.asarray(stamps_ns, dtype=np.int64).tolist(), datas)))

    def write(self, topic: str, msgtype: str, stamp_ns: int, msg: object) -> None:
        """Serialise a rosbags message object and write it."""
        self.write_raw(topic, msgtype, stamp_ns, typestore().serialize_cdr(msg, msgtype))

    def close(self, sync: bool = True) -> None:
        """Finish the bag (metadata and index); safe to call twice. Not ``durable``: its files
        are synced now, so that a caller that then renames the bag into place (``wimu
        process``) publishes a complete one even across a power cut; ``sync`` False: not
        (a scratch bag closed by an exception, to be deleted: ``__exit__``)."""
        if self._open:
            self._open = False
            self._writer.close()
            if not self.durable and sync:
                sync_tree(self.path)


def sync_tree(folder: Path) -> None:
    """fsync every file in ``folder`` (not recursive), then the folder itself."""
    for f in sorted(folder.iterdir()):
        if f.is_file():
            fd = os.open(f, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_parent(path: Path) -> None:
    """Refuse an output path under a folder that does not exist (as ros2 bag record does
    not, we do not create folders from the root up on a typo)."""
    parent = path.absolute().parent
    if not parent.is_dir():
        raise FileNotFoundError(f'{path}: folder {parent} does not exist (create it first)')


_MCAP_MESSAGE = struct.Struct('<BQHIQQ')


def _bulk(writer: Writer, ids: list[int], times: list[int], datas: list[Any]) -> bool:
    """Messages straight into rosbags' storage (one SQLite ``executemany``, or MCAP records
    packed into the open chunk as rosbags' own ``write`` packs them); False when the
    storage is not one of those (or compresses per message): then write them one by one."""
    storage = getattr(writer, 'storage', None)
    if getattr(writer, 'compression_mode', None) == CompressionMode.MESSAGE:
        return False
    if isinstance(storage, Sqlite3Writer):
        storage.cursor.executemany('INSERT INTO messages (topic_id, timestamp, data) VALUES(?, ?, ?)',
                                   zip(ids, times, datas))
        return True
    if isinstance(storage, McapWriter):
        _mcap_records(storage, ids, times, datas)
        return True
    return False


def _mcap_records(storage: McapWriter, ids: list[int], times: list[int], datas: list[Any]) -> None:
    """MCAP message records (op 0x05) into the pending chunk, closing it past 1 MiB as rosbags does."""
    pack = _MCAP_MESSAGE.pack
    k, n = 0, len(ids)
    while k < n:
        chunk = storage.chunk
        bio = chunk.bio
        offset = bio.tell()
        parts = []
        start = k
        while k < n and offset <= 2**20:
            cid, t, d = ids[k], times[k], datas[k]
            chunk.msgs[cid].append((t, offset))
            rec = pack(0x05, 22 + len(d), cid, 0, t, t)
            parts.append(rec)
            parts.append(d)
            offset += 31 + len(d)
            k += 1
        bio.write(b''.join(parts))
        ts = times[start:k]
        chunk.message_start_time = min(chunk.message_start_time, min(ts))
        chunk.message_end_time = max(chunk.message_end_time, max(ts))
        storage.message_start_time = min(storage.message_start_time, chunk.message_start_time)
        storage.message_end_time = max(storage.message_end_time, chunk.message_end_time)
        for cid in ids[start:k]:
            storage.channel_stats[cid] += 1
        if offset > 2**20:
            storage.close_chunk()


seconds_to_ns = stamp_to_ns
"""A float time in seconds as integer ns, rounded as the driver node stamps headers."""


def stamp_ns(header: Any) -> int:
    """Integer nanoseconds of a message header's stamp (rosbags or rclpy object)."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def header(stamp: int, frame_id: str) -> Any:
    """std_msgs/Header for a stamp in nanoseconds."""
    t = typestore().types
    sec, nsec = split_stamp(stamp)
    return t['std_msgs/msg/Header'](stamp=t['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec),
                                    frame_id=frame_id)


def _vec3(v: Sequence[float] | np.ndarray | None) -> Any:
    x, y, z = (0.0, 0.0, 0.0) if v is None else (float(c) for c in v)
    return typestore().types['geometry_msgs/msg/Vector3'](x=x, y=y, z=z)


def _cov(c: Sequence[float] | np.ndarray | None, default: np.ndarray) -> np.ndarray:
    arr = default if c is None else np.asarray(c, dtype=np.float64).reshape(9)
    return np.array(arr, dtype=np.float64)


def imu_msg(stamp: int, frame_id: str, accel: Sequence[float] | np.ndarray | None,
            gyro: Sequence[float] | np.ndarray | None,
            orientation: Sequence[float] | np.ndarray | None = None,
            accel_cov: Sequence[float] | None = None, gyro_cov: Sequence[float] | None = None,
            orientation_cov: Sequence[float] | None = None) -> Any:
    """sensor_msgs/Imu (REP 145): m/s^2, rad/s, quaternion (x, y, z, w) sensor -> ENU.

    A missing orientation or gyro gets covariance[0] = -1 ("not provided").
    """
    t = typestore().types
    if orientation is None:
        quat = t['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)
        o_cov = COV_NOT_PROVIDED
    else:
        qx, qy, qz, qw = (float(c) for c in orientation)
        quat = t['geometry_msgs/msg/Quaternion'](x=qx, y=qy, z=qz, w=qw)
        o_cov = _cov(orientation_cov, COV_ZERO)
    return t[IMU](
        header=header(stamp, frame_id),
        orientation=quat,
        orientation_covariance=np.array(o_cov, dtype=np.float64),
        angular_velocity=_vec3(gyro),
        angular_velocity_covariance=_cov(gyro_cov, COV_NOT_PROVIDED if gyro is None else COV_ZERO),
        linear_acceleration=_vec3(accel),
        linear_acceleration_covariance=_cov(accel_cov, COV_NOT_PROVIDED if accel is None else COV_ZERO),
    )


def mag_msg(stamp: int, frame_id: str, field: Sequence[float] | np.ndarray,
            cov: Sequence[float] | None = None) -> Any:
    """sensor_msgs/MagneticField in tesla."""
    return typestore().types[MAG](header=header(stamp, frame_id), magnetic_field=_vec3(field),
                                  magnetic_field_covariance=_cov(cov, COV_ZERO))


def joint_state_msg(stamp: int, names: Sequence[str], positions: Sequence[float] | np.ndarray,
                    frame_id: str = '') -> Any:
    """sensor_msgs/JointState with positions only (rad)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1)
    if len(pos) != len(names):
        raise ValueError(f'joint state: {len(names)} names but {len(pos)} positions')
    empty = np.zeros(0, dtype=np.float64)
    return typestore().types[JOINT_STATE](header=header(stamp, frame_id), name=list(names),
                                          position=pos, velocity=empty, effort=empty)


def vector3_stamped_msg(stamp: int, frame_id: str, v: Sequence[float] | np.ndarray) -> Any:
    """geometry_msgs/Vector3Stamped (the rpy topic: x pitch, y yaw, z roll)."""
    return typestore().types[VECTOR3_STAMPED](header=header(stamp, frame_id), vector=_vec3(v))


def diagnostic_array_msg(stamp: int, statuses: Sequence[Any], hardware_id: str = '') -> Any:
    """diagnostic_msgs/DiagnosticArray of records with level, name, message, values ((key, value), ...)."""
    t = typestore().types
    return t[DIAGNOSTIC_ARRAY](header=header(stamp, ''), status=[
        t['diagnostic_msgs/msg/DiagnosticStatus'](
            level=int(s.level), name=s.name, message=s.message, hardware_id=hardware_id,
            values=[t['diagnostic_msgs/msg/KeyValue'](key=k, value=v) for k, v in s.values])
        for s in statuses])


def clock_msg(stamp: int) -> Any:
    """rosgraph_msgs/Clock."""
    sec, nsec = split_stamp(stamp)
    t = typestore().types
    return t[CLOCK](clock=t['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec))


@dataclass
class SampleArrays:
    """DriverCore Readings as arrays: what the driver node's sample messages carry.

    ``stamps`` integer ns (``seconds_to_ns``); vectors (n, 3), zero where the reading has
    none (``has_*`` False: covariance[0] = -1 in the message).
    """

    sensors: np.ndarray
    frames: list[str]
    stamps: np.ndarray
    accel: np.ndarray
    has_accel: np.ndarray
    gyro: np.ndarray
    has_gyro: np.ndarray
    mag: np.ndarray
    has_mag: np.ndarray

    def __len__(self) -> int:
        return len(self.stamps)


def sample_arrays(readings: Sequence[Any]) -> SampleArrays:
    """The arrays of driver_core Readings (in bulk)."""
    n = len(readings)

    def vectors(name: str) -> tuple[np.ndarray, np.ndarray]:
        have = np.array([getattr(r, name) is not None for r in readings], dtype=bool)
        v = np.zeros((n, 3))
        if have.any():
            v[have] = np.array([getattr(r, name) for r, h in zip(readings, have) if h], dtype=np.float64)
        return v, have

    accel, has_accel = vectors('accel')
    gyro, has_gyro = vectors('gyro')
    mag, has_mag = vectors('mag')
    return SampleArrays(np.array([r.sensor for r in readings], dtype=object), [r.frame_id for r in readings],
                        np.array([seconds_to_ns(r.stamp) for r in readings], dtype=np.int64),
                        accel, has_accel, gyro, has_gyro, mag, has_mag)


def reading_messages(readings: Sequence[Any] | SampleArrays, log_times: Sequence[int] | None = None
                     ) -> list[tuple[str, str, int, bytes]]:
    """The driver node's messages for driver_core Readings (or their ``sample_arrays``),
    serialised in bulk: (topic, msgtype, log time, CDR) with ``/wimu/<sensor>/imu/mag``
    (when the reading has a magnetometer sample) before ``imu/data_raw``, as the node
    publishes them.

    The same bytes as ``mag_msg``/``imu_msg`` of each reading; ``log_times``
    default to the header stamps.
    """
    from wimu_ros.bag import cdr_fast

    s = readings if isinstance(readings, SampleArrays) else sample_arrays(readings)
    n = len(s)
    if n == 0:
        return []
    times = s.stamps.tolist() if log_times is None else [int(t) for t in log_times]
    frames = s.frames
    head = cdr_fast.stamp_fields(s.stamps)
    has_mag = s.has_mag
    imu = cdr_fast.encode_by_frame(IMU, frames, {
        **head, 'orientation.w': 1.0, 'orientation_covariance': COV_NOT_PROVIDED,
        **cdr_fast.vec3('angular_velocity', s.gyro),
        'angular_velocity_covariance': np.where(s.has_gyro[:, None], COV_ZERO, COV_NOT_PROVIDED),
        **cdr_fast.vec3('linear_acceleration', s.accel),
        'linear_acceleration_covariance': np.where(s.has_accel[:, None], COV_ZERO, COV_NOT_PROVIDED)})
    mags: list[bytes] = [b''] * n
    if has_mag.any():
        ix = np.flatnonzero(has_mag)
        got = cdr_fast.encode_by_frame(MAG, [frames[k] for k in ix], {
            'header.stamp.sec': head['header.stamp.sec'][ix],
            'header.stamp.nanosec': head['header.stamp.nanosec'][ix],
            **cdr_fast.vec3('magnetic_field', s.mag[ix]), 'magnetic_field_covariance': COV_ZERO})
        for k, m in zip(ix.tolist(), got):
            mags[k] = m
    out = []
    topics = {sensor: (f'/wimu/{sensor}/imu/mag', f'/wimu/{sensor}/imu/data_raw') for sensor in set(s.sensors.tolist())}
    for sensor, t, with_mag, m, d in zip(s.sensors.tolist(), times, has_mag.tolist(), mags, imu):
        mag_topic, raw_topic = topics[sensor]
        if with_mag:
            out.append((mag_topic, MAG, t, m))
        out.append((raw_topic, IMU, t, d))
    return out


_NUMPY_OF = {'bool': np.bool_, 'byte': np.uint8, 'char': np.uint8, 'uint8': np.uint8,
             'int8': np.int8, 'uint16': np.uint16, 'int16': np.int16, 'uint32': np.uint32,
             'int32': np.int32, 'uint64': np.uint64, 'int64': np.int64, 'float32': np.float32,
             'float64': np.float64}


PACKET_FIELDS = {'node_id': 'src', 'src': 'src', 'dest': 'dest', 'group': 'group', 'length': 'length',
                 'am_type': 'am_type', 'dispatch': 'dispatch', 'payload': 'payload', 'data': 'payload'}
"""WimuPacket.msg field names a raw packet may fill -> the AmPacket attribute each holds."""
RSSI_UNKNOWN = -128
"""WimuPacket's rssi of a packet without one."""


def _count_names(name: str) -> tuple[str, str, str]:
    """The field names of a sample's counts (``accel``: accel, accel_counts, has_accel)."""
    return name, f'{name}_counts', f'has_{name}'


def _packet_values(stamp: int, frame_id: str, pkt: AmPacket, raw: Any = None,
                   with_header: bool = True) -> dict[str, Any]:
    """Values of a raw packet by the field names WimuPacket.msg may use."""
    vals: dict[str, Any] = {'header': header(stamp, frame_id) if with_header else None,
                            **{name: getattr(pkt, attr) for name, attr in PACKET_FIELDS.items()}}
    if raw is not None:
        vals.update(packet_number=raw.packet_number,
                    rssi=RSSI_UNKNOWN if raw.rssi is None else raw.rssi,
                    samples_per_packet=raw.samples_per_packet)
        for name in ('accel', 'mag', 'gyro'):
            v = getattr(raw, name)
            plain, counts, has = _count_names(name)
            vals[plain] = vals[counts] = () if v is None else np.asarray(v, float)
            vals[has] = v is not None
    return vals


def _field_value(desc: tuple, value: Any) -> Any:
    kind, spec = desc
    kind = getattr(kind, 'name', kind)
    if kind in ('ARRAY', 'SEQUENCE'):
        (_, (base, _)), length = spec
        arr = np.frombuffer(value, np.uint8) if isinstance(value, (bytes, bytearray)) \
            else np.asarray(value if value is not None else ())
        arr = arr.astype(_NUMPY_OF.get(base, np.float64))
        if kind == 'ARRAY':
            out = np.zeros(length, dtype=arr.dtype)
            out[: min(length, len(arr))] = arr[:length]
            return out
        return arr
    base = spec[0]
    if base == 'string':
        return '' if value is None else str(value)
    if base == 'bool':
        return bool(value)
    if value is None:
        value = 0
    return float(value) if base.startswith('float') else int(value)


def wimu_packet_msg(stamp: int, frame_id: str, pkt: AmPacket, raw: Any = None) -> Any:
    """A WimuPacket message (msg_defs/WimuPacket.msg) of one radio packet.

    ``raw`` is the packet's first decoded RawSample (packet number, RSSI,
    counts). Fields are filled by name; a field the packet has no value for
    gets its zero value. Raises KeyError when WimuPacket.msg is not installed.
    """
    if not has_type(WIMU_PACKET):
        raise KeyError(f'{WIMU_PACKET}: msg_defs/WimuPacket.msg not found')
    store = typestore()
    vals = _packet_values(stamp, frame_id, pkt, raw)
    fields = {}
    for name, desc in store.fielddefs[WIMU_PACKET][1]:
        kind = getattr(desc[0], 'name', desc[0])
        if kind == 'NAME':
            fields[name] = vals[name] if name in vals else store.types[desc[1]]()
        else:
            fields[name] = _field_value(desc, vals.get(name))
    return store.types[WIMU_PACKET](**fields)


def wimu_packet_messages(stamps: Sequence[int], readings: Any, rows: Sequence[int] | np.ndarray) -> list[bytes]:
    """``wimu_packet_msg`` of the packets of rows ``rows`` of driver-core ``readings``
    (``core.driver_core.ReadingArrays``: each row's packet record, frame id and sample
    counts), stamped ``stamps`` (ns), serialised in bulk (the same bytes)."""
    from wimu_ros.bag import cdr_fast

    store = typestore()
    if not has_type(WIMU_PACKET):
        raise KeyError(f'{WIMU_PACKET}: msg_defs/WimuPacket.msg not found')
    rows = np.asarray(rows, dtype=np.int64)
    n = len(rows)
    pkts = [readings.packets[k] for k in rows.tolist()]
    frame_ids = [readings.sensor[k] for k in rows.tolist()]
    fields = [(name, getattr(d[0], 'name', d[0]), d) for name, d in store.fielddefs[WIMU_PACKET][1]]

    def plain(kind: str, desc: tuple) -> bool:
        if kind == 'BASE':
            return desc[1][0] != 'string'
        if kind in ('ARRAY', 'SEQUENCE'):
            sub = desc[1][0]
            return getattr(sub[0], 'name', sub[0]) == 'BASE' and sub[1][0] != 'string'
        return False

    if not all(plain(kind, d) or (kind == 'NAME' and name == 'header') for name, kind, d in fields):
        return [bytes(store.serialize_cdr(wimu_packet_msg(s, f, p, _raw_sample(readings, k)), WIMU_PACKET))
                for s, f, p, k in zip(stamps, frame_ids, pkts, rows.tolist())]
    vals = _packet_columns(pkts, readings, rows)
    columns: dict[str, Any] = {}
    seqs: list[list[np.ndarray]] = []
    for name, kind, d in fields:
        if kind == 'NAME':
            continue
        v = vals.get(name)
        if kind == 'BASE':
            base = d[1][0]
            conv = bool if base == 'bool' else float if base.startswith('float') else int
            columns[name] = np.zeros(n, dtype=conv) if v is None else np.asarray(v).astype(conv)
            continue
        if kind == 'ARRAY':  # as _field_value: the values, cut or padded with zeros
            length = d[1][1]
            col = np.zeros((n, length), dtype=_NUMPY_OF.get(d[1][0][1][0], np.float64))
            if v is not None:
                x = np.asarray(v)
                col[:, :min(length, x.shape[1])] = x[:, :length]
            columns[name] = col
        elif v is not None and all(isinstance(x, (bytes, bytearray)) for x in v):
            seqs.append([len(x) for x in v])   # bytes: stacked per group below (_field_value's values)
            columns[name] = (v, _NUMPY_OF.get(d[1][0][1][0], np.float64))
        else:
            per = [_field_value(d, None if v is None else v[k]) for k in range(n)]
            seqs.append([len(x) for x in per])
            columns[name] = per
    head = cdr_fast.stamp_fields(np.asarray(stamps, dtype=np.int64))
    groups: dict[tuple, list[int]] = {}
    for k, key in enumerate(zip(frame_ids, *seqs)):
        groups.setdefault(key, []).append(k)
    out: list[bytes] = [b''] * n
    for (frame, *counts), idx in groups.items():
        counts = tuple(counts)
        ix = np.asarray(idx)
        part = {f'header.stamp.{k}': v[ix] for k, v in (('sec', head['header.stamp.sec']),
                                                          ('nanosec', head['header.stamp.nanosec']))}
        for name, v in columns.items():
            if isinstance(v, tuple):
                part[name] = np.frombuffer(b''.join([v[0][k] for k in idx]), np.uint8).reshape(len(idx), -1) \
                    .astype(v[1])
            elif isinstance(v, list):
                part[name] = np.array([v[k] for k in idx]).reshape(len(idx), -1)
            else:
                part[name] = v[ix]
        lay = cdr_fast.layout(WIMU_PACKET, (frame,), counts)
        for k, m in zip(idx, cdr_fast.encode_list(lay, len(idx), part)):
            out[k] = m
    return out


def _packet_columns(pkts: Sequence[AmPacket], readings: Any, rows: np.ndarray) -> dict[str, Any]:
    """``_packet_values`` of many packets by the same names, as columns (n,) / (n, 3) / lists;
    the counts of each row's sample (zeros where it has none, as ``()`` fills them)."""
    vals: dict[str, Any] = {name: [getattr(p, attr) for p in pkts] for name, attr in PACKET_FIELDS.items()}
    vals.update(packet_number=readings.packet_number[rows],
                rssi=np.where(readings.has_rssi[rows], readings.rssi[rows], RSSI_UNKNOWN),
                samples_per_packet=readings.samples_per_packet[rows])
    for name in ('accel', 'mag', 'gyro'):
        plain, counts, has = _count_names(name)
        vals[plain] = vals[counts] = getattr(readings, f'raw_{name}')[rows]
        vals[has] = getattr(readings, f'has_{name}')[rows]
    return vals


def _raw_sample(readings: Any, k: int) -> RawSample:
    """Row k of driver-core ``readings`` as the RawSample ``wimu_packet_msg`` takes."""
    def vec(name: str) -> np.ndarray | None:
        return getattr(readings, f'raw_{name}')[k] if getattr(readings, f'has_{name}')[k] else None

    return RawSample(int(readings.node_id[k]), int(readings.packet_number[k]),
                     int(readings.rssi[k]) if readings.has_rssi[k] else None, vec('accel'), vec('mag'), vec('gyro'),
                     sample_index=int(readings.sample_index[k]), samples_per_packet=int(readings.samples_per_packet[k]))


def am_packet_from_msg(msg: Any) -> AmPacket:
    """The AM packet a WimuPacket message holds (inverse of ``wimu_packet_msg``)."""
    payload_field = 'payload' if hasattr(msg, 'payload') else 'data'
    payload = bytes(np.asarray(getattr(msg, payload_field), dtype=np.uint8))
    src = int(getattr(msg, 'node_id', getattr(msg, 'src', 0)))
    return AmPacket(dest=int(getattr(msg, 'dest', 0)), src=src,
                    length=int(getattr(msg, 'length', len(payload))),
                    group=int(getattr(msg, 'group', 0x22)), am_type=int(msg.am_type),
                    payload=payload, dispatch=int(getattr(msg, 'dispatch', 0)))


class RawPacketBag:
    """The driver's raw packet recorder: one WimuPacket per packet on /wimu/raw.

    ``write`` takes a driver_core Reading (its packet and first sample).
    """

    def __init__(self, path: str | Path, storage: str = 'sqlite3', topic: str = RAW_TOPIC,
                 flush_period: float | None = FLUSH_PERIOD) -> None:
        if not has_type(WIMU_PACKET):
            raise KeyError(f'{WIMU_PACKET}: msg_defs/WimuPacket.msg not found')
        self.topic = topic
        self.bag = BagWriter(path, storage, flush_period)

    def write(self, reading: Any) -> None:
        t = seconds_to_ns(reading.stamp)
        self.bag.write(self.topic, WIMU_PACKET, t,
                       wimu_packet_msg(t, reading.frame_id, reading.packet, reading.raw))

    def maybe_flush(self) -> None:
        self.bag.maybe_flush()

    def close(self) -> None:
        self.bag.close()
