"""Bags whose writer died or whose file is damaged: scanning, salvage reading, reindex.

rosbag2 keeps its metadata (metadata.yaml, and for MCAP the summary at the end
of the file) until the writer closes. ``BagWriter`` commits sqlite3 and closes
MCAP chunks as it goes, so a writer killed mid-session leaves every committed
message on disk; ``reindex`` rebuilds the metadata from what is there, as
``ros2 bag reindex`` does:

* sqlite3: the database is opened read-write (sqlite rolls back a transaction
  the dead writer left half done), damaged indexes are rebuilt (the rows copied into a
  new file, its indexes built from them) and metadata.yaml is written from its topics and messages
  tables;
* MCAP: the file is walked record by record (``McapScan``); every complete
  chunk is kept, a damaged region is skipped up to the next chunk that parses,
  and the messages are written to a new, complete MCAP file that replaces the
  old one (with metadata.yaml).

``McapScan`` is also what ``BagReader`` falls back on when rosbags cannot read
an MCAP file (no summary, bytes overwritten): the damage is reported, the rest
is read.
"""
from __future__ import annotations

import heapq
import mmap
import os
import shutil
import sqlite3
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_DATA_END = 0x0F
KNOWN_OPS = set(range(0x01, 0x11))
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')
_MSG_HEAD = struct.Struct('<HIQQ')
_CHUNK_HEAD = struct.Struct('<QQQI')


class RepairError(ValueError):
    """A bag that cannot be scanned or reindexed (the message names the file)."""


@dataclass
class Channel:
    id: int
    topic: str
    msgtype: str
    schema_encoding: str
    schema_data: str
    encoding: str
    qos: str


@dataclass
class Chunk:
    """A complete chunk record at ``offset``, or (``loose``) message records found in a
    damaged region (their file offsets), read one by one."""

    offset: int
    start: int
    end: int
    count: int
    loose: list[int] | None = None


@dataclass
class McapScan:
    """What a walk over an MCAP file found: channels, complete chunks, damage."""

    path: Path
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[Chunk] = field(default_factory=list)
    damage: list[str] = field(default_factory=list)
    counts: dict[int, int] = field(default_factory=dict)
    complete: bool = False
    """True when the file ends with a data end record (its writer closed it)."""

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    def messages(self, start: int | None = None, stop: int | None = None,
                 channels: set[int] | None = None) -> Iterator[tuple[Channel, int, bytes]]:
        """(channel, log time ns, data) in time order, chunk by chunk (one open at a time
        unless chunks overlap in time)."""
        lo = -1 if start is None else start
        hi = 2 ** 64 if stop is None else stop
        if not self.chunks:
            return
        with open(self.path, 'rb') as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            def one(chunk: Chunk) -> Iterator[tuple[int, int, Any]]:
                yield chunk.start, -1, None   # opened only when its time comes
                msgs = []
                records = _chunk_records(mm, chunk.offset) if chunk.loose is None else (
                    (OP_MESSAGE, _record_at(mm, off)) for off in chunk.loose)
                for op, body in records:
                    if op == OP_MESSAGE and len(body) >= _MSG_HEAD.size:
                        cid, _, log_time, _ = _MSG_HEAD.unpack_from(body)
                        if lo <= log_time < hi and cid in self.channels and \
                                (channels is None or cid in channels):
                            msgs.append((log_time, cid, bytes(body[_MSG_HEAD.size:])))
                msgs.sort(key=lambda m: m[0])
                for n, (t, cid, data) in enumerate(msgs):
                    yield t, n, (self.channels[cid], data)
            sources = [one(c) for c in sorted(self.chunks, key=lambda c: c.start) if c.end >= lo]
            for t, _, item in heapq.merge(*sources, key=lambda e: (e[0], e[1] >= 0)):
                if item is not None:
                    yield item[0], t, item[1]


def _records(buf: Any, pos: int, end: int) -> Iterator[tuple[int, int, memoryview]]:
    """(offset, opcode, body) of well-formed records in buf[pos:end]; stops at the first bad one
    (raises _Bad with its offset)."""
    view = memoryview(buf) if isinstance(buf, (bytes, bytearray, memoryview)) else None
    while pos < end:
        if end - pos < 9:
            raise _Bad(pos, f'{end - pos} stray bytes')
        op = buf[pos]
        length = _U64.unpack_from(buf, pos + 1)[0]
        if op not in KNOWN_OPS:
            raise _Bad(pos, f'unknown record type 0x{op:02x}')
        if length > end - pos - 9:
            raise _Bad(pos, f'record of {length} bytes runs past the end ({end - pos - 9} left)')
        a, b = pos + 9, pos + 9 + length
        yield pos, op, (view[a:b] if view is not None else memoryview(buf[a:b]))
        pos = b


class _Bad(Exception):
    def __init__(self, offset: int, why: str) -> None:
        super().__init__(why)
        self.offset = offset
        self.why = why


def _string(body: memoryview, pos: int) -> tuple[str, int]:
    n = _U32.unpack_from(body, pos)[0]
    if pos + 4 + n > len(body):
        raise _Bad(pos, 'string runs past its record')
    return bytes(body[pos + 4: pos + 4 + n]).decode('utf-8'), pos + 4 + n


def _chunk_payload(body: memoryview) -> bytes | memoryview:
    """The records of a chunk record's body (decompressed, checked); raises _Bad."""
    if len(body) < _CHUNK_HEAD.size + 4:
        raise _Bad(0, 'chunk too short')
    _, _, size, crc = _CHUNK_HEAD.unpack_from(body)
    compression, pos = _string(body, _CHUNK_HEAD.size)
    if pos + 8 > len(body):
        raise _Bad(0, 'chunk too short')
    n = _U64.unpack_from(body, pos)[0]
    if pos + 8 + n != len(body):
        raise _Bad(0, 'chunk length fields disagree')
    data = body[pos + 8: pos + 8 + n]
    if compression == '':
        raw: bytes | memoryview = data
    elif compression == 'zstd':
        try:
            from backports import zstd  # rosbags' own dependency
            raw = zstd.decompress(bytes(data))
        except Exception as exc:  # noqa: BLE001 - any decoder failure is damage
            raise _Bad(0, f'zstd chunk does not decompress ({exc})') from None
    elif compression == 'lz4':
        try:
            import lz4.frame
            raw = lz4.frame.decompress(bytes(data))
        except Exception as exc:  # noqa: BLE001
            raise _Bad(0, f'lz4 chunk does not decompress ({exc})') from None
    else:
        raise _Bad(0, f'unknown chunk compression {compression[:20]!r}')
    if len(raw) != size:
        raise _Bad(0, f'chunk holds {len(raw)} bytes, its header says {size}')
    if crc and zlib.crc32(raw) != crc:
        raise _Bad(0, 'chunk checksum mismatch')
    return raw


def _chunk_records(mm: Any, offset: int) -> Iterator[tuple[int, memoryview]]:
    length = _U64.unpack_from(mm, offset + 1)[0]
    raw = _chunk_payload(memoryview(mm[offset + 9: offset + 9 + length]))
    for _, op, body in _records(raw, 0, len(raw)):
        yield op, body


def _record_at(mm: Any, off: int) -> memoryview:
    length = _U64.unpack_from(mm, off + 1)[0]
    return memoryview(mm[off + 9: off + 9 + length])


def _plausible(mm: Any, p: int, end: int, scan: McapScan) -> bool:
    """Whether a record that parses starts at p (after damage: where reading goes on)."""
    if end - p < 9:
        return False
    op = mm[p]
    length = _U64.unpack_from(mm, p + 1)[0]
    if op not in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK) or length > end - p - 9:
        return False
    body = memoryview(mm[p + 9: p + 9 + length])
    try:
        if op == OP_CHUNK:
            raw = _chunk_payload(body)
            for _ in _records(raw, 0, len(raw)):
                pass
            return True
        if op == OP_MESSAGE:
            if length < _MSG_HEAD.size or _U16.unpack_from(body)[0] not in scan.channels:
                return False
        elif op == OP_SCHEMA:
            _, pos = _string(body, 2)
            _, pos = _string(body, pos)
            if _string(body, pos)[1] != length:
                return False
        else:
            _, pos = _string(body, 4)
            _, pos = _string(body, pos)
            if pos + 4 + _U32.unpack_from(body, pos)[0] != length:
                return False
    except (_Bad, struct.error, UnicodeDecodeError):
        return False
    q = p + 9 + length
    return q == end or (end - q >= 9 and mm[q] in KNOWN_OPS
                        and _U64.unpack_from(mm, q + 1)[0] <= end - q - 9)


def _resync(mm: Any, pos: int, end: int, scan: McapScan) -> int:
    """Offset of the next record at or after pos that parses (see _plausible); -1 if none."""
    while pos < end:
        candidates = [c for c in (mm.find(bytes([op]), pos, end)
                                  for op in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK)) if c >= 0]
        if not candidates:
            return -1
        p = min(candidates)
        if _plausible(mm, p, end, scan):
            return p
        pos = p + 1
    return -1


def scan_mcap(path: str | Path) -> McapScan:
    """Walk an MCAP file from its start; raises RepairError when it is not MCAP at all."""
    path = Path(path)
    scan = McapScan(path)
    schemas: dict[int, tuple[str, str, str]] = {}
    size = path.stat().st_size
    with open(path, 'rb') as fh:
        if size == 0:
            scan.damage.append('empty file (its writer died before the first chunk)')
            return scan
        if fh.read(len(MAGIC)) != MAGIC:
            raise RepairError(f'{path}: not an MCAP file (no MCAP magic at its start)')
        if size == len(MAGIC):
            return scan
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            pos = len(MAGIC)
            loose: Chunk | None = None
            while pos < size:
                try:
                    for off, op, body in _records(mm, pos, size):
                        pos = off + 9 + len(body)
                        if op == OP_CHUNK:
                            _add_chunk(scan, schemas, mm, off)
                            loose = None
                        elif op == OP_MESSAGE and _MSG_HEAD.size <= len(body):
                            cid, _, t, _ = _MSG_HEAD.unpack_from(body)
                            if cid in scan.channels:
                                if loose is None:
                                    loose = Chunk(off, 2 ** 64, 0, 0, [])
                                    scan.chunks.append(loose)
                                loose.loose.append(off)
                                loose.start, loose.end = min(loose.start, t), max(loose.end, t)
                                loose.count += 1
                                scan.counts[cid] += 1
                        elif op in (OP_SCHEMA, OP_CHANNEL):
                            _inner(scan, schemas, op, body)
                        elif op == OP_DATA_END:
                            scan.complete = True
                            return scan
                    break
                except (_Bad, struct.error, UnicodeDecodeError) as exc:
                    at = exc.offset if isinstance(exc, _Bad) and exc.offset else pos
                    why = exc.why if isinstance(exc, _Bad) else str(exc)
                    nxt = _resync(mm, at + 1, size, scan)
                    if nxt < 0:
                        tail = 'truncated record at the end (the writer did not finish)' \
                            if 'past the end' in why or 'stray' in why else why
                        scan.damage.append(f'bytes {at}..{size}: {tail}; skipped')
                        break
                    scan.damage.append(f'bytes {at}..{nxt}: {why}; read on at byte {nxt}')
                    pos, loose = nxt, None
    return scan


def _add_chunk(scan: McapScan, schemas: dict, mm: Any, offset: int) -> None:
    chunk = Chunk(offset, 2 ** 64, 0, 0)
    counts: dict[int, int] = {}
    try:
        for op, body in _chunk_records(mm, offset):
            if op == OP_MESSAGE:
                cid, _, t, _ = _MSG_HEAD.unpack_from(body)
                if cid in scan.channels:
                    chunk.start, chunk.end = min(chunk.start, t), max(chunk.end, t)
                    counts[cid] = counts.get(cid, 0) + 1
                    chunk.count += 1
            else:
                _inner(scan, schemas, op, body)
    except (_Bad, struct.error, UnicodeDecodeError) as exc:
        why = exc.why if isinstance(exc, _Bad) else str(exc)
        raise _Bad(offset, f'chunk at byte {offset}: {why}') from None
    for cid, n in counts.items():
        scan.counts[cid] += n
    scan.chunks.append(chunk)


def _inner(scan: McapScan, schemas: dict, op: int, body: memoryview) -> None:
    """A schema or channel record."""
    if op == OP_SCHEMA:
        sid = _U16.unpack_from(body)[0]
        name, pos = _string(body, 2)
        enc, pos = _string(body, pos)
        data, _ = _string(body, pos)
        schemas[sid] = (name, enc, data)
    elif op == OP_CHANNEL:
        cid, sid = struct.unpack_from('<HH', body)
        topic, pos = _string(body, 4)
        enc, pos = _string(body, pos)
        meta_len = _U32.unpack_from(body, pos)[0]
        pos += 4
        meta, qos = body[pos: pos + meta_len], ''
        mpos = 0
        while mpos < len(meta):
            key, mpos = _string(meta, mpos)
            value, mpos = _string(meta, mpos)
            if key == 'offered_qos_profiles':
                qos = value
        name, sch_enc, sch_data = schemas.get(sid, ('', '', ''))
        if cid not in scan.channels:
            scan.channels[cid] = Channel(cid, topic, name, sch_enc, sch_data, enc, qos)
            scan.counts[cid] = 0


# ---------------------------------------------------------------------------- reindex

def _open_parts(path: Path, suffix: str) -> list[Path]:
    """Data files of parts a split recording had open (``bag.split``: OUT/OUT_k/OUT_k.db3)."""
    return [p for p in path.glob(f'*/*{suffix}') if p.parent.name == p.stem]


def data_files(path: Path) -> tuple[str, list[Path]]:
    """(storage, data files) of a rosbag2 folder, by the storages' file suffixes
    (``bag.storages``); raises RepairError when it has none or several kinds."""
    from wimu_ros.bag.storages import STORAGES

    found = {s.name: sorted(path.glob(f'*{s.suffix}')) + _open_parts(path, s.suffix)
             for s in STORAGES.values()}
    found = {name: files for name, files in found.items() if files}
    suffixes = ' and '.join(STORAGES[n].suffix for n in found)
    if len(found) == 1:
        return next(iter(found.items()))
    if found:
        raise RepairError(f'{path}: holds both {suffixes} files; cannot tell which is the bag')
    raise RepairError(f'{path}: not a bag (no metadata.yaml and no '
                      + ' or '.join(s.suffix for s in STORAGES.values()) + ' file)')


def reindex(path: str | Path, force: bool = False) -> dict[str, Any]:
    """Rebuild the metadata of the rosbag2 folder ``path``; returns a summary.

    Refuses a bag that has metadata.yaml already unless ``force``. The summary:
    storage, files, messages per topic, damage found.
    """
    path = Path(path)
    if not path.is_dir():
        raise RepairError(f'{path}: not a bag folder' if path.exists() else f'{path}: no such bag')
    meta = path / 'metadata.yaml'
    if meta.exists() and not force:
        raise RepairError(f'{path}: has metadata.yaml already (use --force to rebuild it)')
    storage, files = data_files(path)
    for f in _open_parts(path, '.db3' if storage == 'sqlite3' else '.mcap'):
        os.replace(f, path / f.name)   # the part a split recording had open joins the others
        shutil.rmtree(f.parent)
    files = sorted(path.glob('*.db3' if storage == 'sqlite3' else '*.mcap'),
                   key=lambda f: (len(f.stem), f.stem))
    if storage == 'sqlite3':
        topics, file_infos, damage = _sqlite_index(files)
    else:
        topics, file_infos, damage = _mcap_rewrite(path, files)
    write_metadata(path, storage, topics, file_infos)
    return {'storage': storage, 'files': [f['path'] for f in file_infos],
            'counts': {t['name']: t['count'] for t in topics}, 'damage': damage}


def _sqlite_index(files: list[Path]) -> tuple[list[dict], list[dict], list[str]]:
    topics: dict[str, dict] = {}
    infos, damage = [], []
    for f in files:
        try:
            conn = sqlite3.connect(f'file:{f}', uri=True)  # read-write: rolls back a hot journal
            try:
                conn.execute('BEGIN IMMEDIATE')  # takes the lock: recovery runs now
                conn.rollback()
                fixed = _rebuild_damaged_indexes(conn, f)
                if fixed:
                    damage.append(f'{f.name}: {fixed}')
                    conn = sqlite3.connect(f'file:{f}', uri=True)
                rows = conn.execute('SELECT id, name, type, serialization_format, '
                                    'offered_qos_profiles, type_description_hash FROM topics').fetchall()
                stats = dict((r[0], r[1:]) for r in conn.execute(
                    'SELECT topic_id, COUNT(*), MIN(timestamp), MAX(timestamp) FROM messages '
                    'GROUP BY topic_id'))
            finally:
                conn.close()
        except sqlite3.DatabaseError as exc:
            raise RepairError(f'{f}: not a readable sqlite3 bag ({exc})') from None
        lo, hi, n = None, None, 0
        for tid, name, msgtype, fmt, qos, digest in rows:
            count, tmin, tmax = stats.get(tid, (0, None, None))
            t = topics.setdefault(name, {'name': name, 'type': msgtype, 'format': fmt, 'qos': qos,
                                         'digest': digest, 'count': 0})
            t['count'] += count
            n += count
            if count:
                lo = tmin if lo is None else min(lo, tmin)
                hi = tmax if hi is None else max(hi, tmax)
        orphans = set(stats) - {r[0] for r in rows}
        if orphans:
            damage.append(f'{f.name}: messages of unknown topic ids {sorted(orphans)} left out')
        infos.append({'path': f.name, 'start': lo or 0, 'end': hi or 0, 'count': n})
    return list(topics.values()), infos, damage


def _first_problem(lines: list[str]) -> str:
    """The first thing PRAGMA quick_check found, on one line."""
    text = [ln.strip() for row in lines for ln in row.splitlines()
            if ln.strip() and not ln.startswith('*** in database')]
    return (text or ['?'])[0] + (f' (and {len(text) - 1} more)' if len(text) > 1 else '')


def _rebuild_damaged_indexes(conn: sqlite3.Connection, db: Path) -> str | None:
    """A database whose indexes are damaged (its rows intact: rosbags' reads by timestamp fail
    with 'database disk image is malformed'): its tables are copied row by row, in rowid order
    (the tables' own b-trees), into a new file, whose indexes are then built from them
    (REINDEX, DROP INDEX and VACUUM all walk the damaged index pages and fail), and the copy
    takes the file's place once it passes the check. What was found and done, or None when
    the check passes; RepairError (the file left as it was) when the rows cannot be copied out
    whole. ``conn`` is closed when the file was replaced."""
    problems = [r[0] for r in conn.execute('PRAGMA quick_check')]
    if problems == ['ok']:
        return None
    problems = [_first_problem(problems)]
    copy = db.with_name(db.name + '.rebuilt')
    copy.unlink(missing_ok=True)
    schema = conn.execute("SELECT type, name, sql FROM sqlite_master WHERE sql IS NOT NULL "
                          "AND name NOT LIKE 'sqlite_%'").fetchall()
    try:
        new = sqlite3.connect(copy)
        try:
            for kind, name, sql in schema:
                if kind != 'table':
                    continue
                new.execute(sql)
                rows = conn.execute(f'SELECT * FROM "{name}"')
                marks = ', '.join('?' * len(rows.description))
                while batch := rows.fetchmany(1000):
                    new.executemany(f'INSERT INTO "{name}" VALUES ({marks})', batch)
            for kind, _, sql in schema:
                if kind != 'table':
                    new.execute(sql)
            new.commit()
            after = [r[0] for r in new.execute('PRAGMA quick_check')]
        finally:
            new.close()
    except sqlite3.DatabaseError as exc:
        copy.unlink(missing_ok=True)
        raise RepairError(f'{db}: damaged ({problems[0]}); its rows could not be copied out ({exc})') from None
    if after != ['ok']:
        copy.unlink(missing_ok=True)
        raise RepairError(f'{db}: damaged ({problems[0]}); a copy of its rows is damaged too '
                          f'({_first_problem(after)})')
    conn.close()
    os.replace(copy, db)
    return f'damaged index rebuilt from the messages table (quick_check said: {problems[0]})'


def _mcap_rewrite(path: Path, files: list[Path]) -> tuple[list[dict], list[dict], list[str]]:
    """Each MCAP file rewritten whole (complete chunks only) by rosbags' writer."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.metadata import parse_qos

    topics: dict[str, dict] = {}
    infos, damage = [], []
    for f in files:
        scan = scan_mcap(f)
        damage += [f'{f.name}: {d}' for d in scan.damage]
        tmp_dir = path / f'.reindex-{os.getpid()}'
        if tmp_dir.exists():
            shutil.rmtree(tmp_dir)
        work = tmp_dir / f.stem
        writer = Writer(work, version=8, storage_plugin=StoragePlugin.MCAP)
        writer.open()
        conns: dict[int, Any] = {}
        for cid, ch in scan.channels.items():
            conns[cid] = writer.add_connection(
                ch.topic, ch.msgtype, msgdef=ch.schema_data, rihs01=_rihs01(ch),
                serialization_format=ch.encoding or 'cdr',
                offered_qos_profiles=parse_qos(ch.qos) if ch.qos else [])
        lo, hi, n = None, None, 0
        for ch, t, data in scan.messages():
            writer.write(conns[ch.id], t, data)
            lo = t if lo is None else min(lo, t)
            hi = t if hi is None else max(hi, t)
            n += 1
        writer.close()
        os.replace(work / f'{f.stem}.mcap', f)
        shutil.rmtree(tmp_dir)
        for cid, ch in scan.channels.items():
            t = topics.setdefault(ch.topic, {'name': ch.topic, 'type': ch.msgtype,
                                             'format': ch.encoding or 'cdr', 'qos': ch.qos,
                                             'digest': _rihs01(ch), 'count': 0})
            t['count'] += scan.counts[cid]
        infos.append({'path': f.name, 'start': lo or 0, 'end': hi or 0, 'count': n})
    return list(topics.values()), infos, damage


def _rihs01(ch: Channel) -> str:
    """The type hash of a channel's type: from the shared type store, else its schema."""
    from rosbags.typesys import get_types_from_msg

    from wimu_ros.bag.typestore import typestore

    store = typestore()
    if ch.msgtype in store.fielddefs:
        return store.hash_rihs01(ch.msgtype)
    try:
        from rosbags.typesys import Stores, get_typestore
        own = get_typestore(Stores.EMPTY)
        own.register(get_types_from_msg(ch.schema_data, ch.msgtype))
        return own.hash_rihs01(ch.msgtype)
    except Exception:  # noqa: BLE001 - an unparsable schema still copies; no hash then
        return 'RIHS01_' + '0' * 64


def write_metadata(path: Path, storage: str, topics: list[dict], files: list[dict]) -> None:
    """metadata.yaml (rosbag2 version 8, as rosbags writes it), written atomically."""
    counted = [f for f in files if f['count']]
    start = min((f['start'] for f in counted), default=0)
    end = max((f['end'] for f in counted), default=0)
    total = sum(f['count'] for f in files)
    doc = {'rosbag2_bagfile_information': {
        'version': 8,
        'storage_identifier': storage,
        'relative_file_paths': [f['path'] for f in files],
        'duration': {'nanoseconds': max(0, end - start)},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': total,
        'topics_with_message_count': [
            {'topic_metadata': {'name': t['name'], 'type': t['type'],
                                'serialization_format': t['format'],
                                'offered_qos_profiles': t['qos'] or '',
                                'type_description_hash': t['digest']},
             'message_count': t['count']} for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'files': [{'path': f['path'], 'starting_time': {'nanoseconds_since_epoch': f['start']},
                   'duration': {'nanoseconds': max(0, f['end'] - f['start'])},
                   'message_count': f['count']} for f in files],
        'custom_data': None,
        'ros_distro': 'rosbags',
    }}
    tmp = path / 'metadata.yaml.tmp'
    tmp.write_text(yaml.safe_dump(doc, default_flow_style=False, sort_keys=False), encoding='utf-8')
    os.replace(tmp, path / 'metadata.yaml')
