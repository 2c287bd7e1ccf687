"""Bulk bag I/O: write_many / write_block / copy_sqlite / raw_chunks give the one-by-one results."""
from __future__ import annotations

import contextlib
import sqlite3

import numpy as np
import pytest

from wimu_ros.bag import cdr_fast as cf
from wimu_ros.bag import writer as wr
from wimu_ros.bag.reader import BagReader

STAMPS = [1_700_000_000_000_000_000 + 7_000_000 * k for k in range(300)]


def _messages():
    """A mix of topics and sizes, in time order with ties, as (topic, msgtype, time, CDR)."""
    imu = cf.encode_by_frame(wr.IMU, ['upper_arm'] * len(STAMPS), {
        **cf.stamp_fields(np.array(STAMPS)), 'linear_acceleration.z': np.arange(len(STAMPS)) * 0.5})
    joints = cf.joint_states(np.array(STAMPS), ['a', 'b'], np.c_[np.arange(300.0), -np.arange(300.0)])
    out = []
    for k, t in enumerate(STAMPS):
        out.append(('/wimu/upper_arm/imu/data_raw', wr.IMU, t, imu[k]))
        out.append(('/arm/joint_states', wr.JOINT_STATE, t, joints[k]))
        if k % 3 == 0:
            out.append(('/wimu/raw_text', 'std_msgs/msg/String', t, bytes(
                wr.typestore().serialize_cdr(wr.typestore().types['std_msgs/msg/String'](data='x' * k),
                                             'std_msgs/msg/String'))))
    return out


def _content(path):
    with BagReader(path) as b:
        return [(topic, msgtype, t, bytes(raw)) for topic, msgtype, t, raw in b.raw_messages()], \
            {k: v.count for k, v in b.topics.items()}, (b.start_time, b.end_time)


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_write_many_and_write_block_equal_write_raw(tmp_path, storage):
    msgs = _messages()
    with wr.BagWriter(tmp_path / 'one', storage) as w:
        for it in msgs:
            w.write_raw(*it)
    with wr.BagWriter(tmp_path / 'many', storage) as w:
        w.write_many(msgs[:100])
        w.write_many(msgs[100:])
    assert _content(tmp_path / 'many') == _content(tmp_path / 'one')
    # one topic's fixed-size messages from one block
    lay = cf.joint_state_layout(['a', 'b'])
    block = cf.encode(lay, len(STAMPS), {**cf.stamp_fields(np.array(STAMPS)),
                                         'position': np.c_[np.arange(300.0), -np.arange(300.0)]})
    with wr.BagWriter(tmp_path / 'block', storage) as w:
        w.write_block('/arm/joint_states', wr.JOINT_STATE, STAMPS, block, lay.size)
        assert w.counts == {'/arm/joint_states': 300}
    got, counts, span = _content(tmp_path / 'block')
    want = [m for m in _content(tmp_path / 'one')[0] if m[0] == '/arm/joint_states']
    assert got == want and counts == {'/arm/joint_states': 300} and span == (STAMPS[0], STAMPS[-1])
    with wr.BagWriter(tmp_path / 'bad', storage) as w, pytest.raises(ValueError, match='bytes for'):
        w.write_block('/arm/joint_states', wr.JOINT_STATE, STAMPS, block[:-1], lay.size)
    # two topics of the same times from uint8 buffers (encode_buffer, as wimu process writes
    # imu/data and rpy): each topic's messages in one block, one after the other, the same
    # messages and ids as write_raw of the first topic's then the second's
    imu_lay = cf.layout(wr.IMU, ('upper_arm',))
    values = {**cf.stamp_fields(np.array(STAMPS)), 'linear_acceleration.z': np.arange(len(STAMPS)) * 0.5}
    imu_block = cf.encode_buffer(imu_lay, len(STAMPS), values)
    assert isinstance(imu_block, np.ndarray) and imu_block.tobytes() == cf.encode(imu_lay, len(STAMPS), values)
    joint_block = cf.encode_buffer(lay, len(STAMPS), {**cf.stamp_fields(np.array(STAMPS)),
                                                      'position': np.c_[np.arange(300.0), -np.arange(300.0)]})
    with wr.BagWriter(tmp_path / 'two', storage) as w:
        w.write_blocks(np.array(STAMPS), [('/wimu/upper_arm/imu/data_raw', wr.IMU, imu_block, imu_lay.size),
                                          ('/arm/joint_states', wr.JOINT_STATE, joint_block, lay.size)])
    with wr.BagWriter(tmp_path / 'two_raw', storage) as w:
        for topic in ('/wimu/upper_arm/imu/data_raw', '/arm/joint_states'):
            for it in msgs:
                if it[0] == topic:
                    w.write_raw(*it)
    assert _content(tmp_path / 'two') == _content(tmp_path / 'two_raw')
    assert len(_content(tmp_path / 'two')[0]) == 600
    if storage == 'sqlite3':  # the ids too: the first topic's block, then the second's
        def rows(path):
            db = sqlite3.connect(next(path.glob('*.db3')))
            return db.execute('SELECT id, topic_id, timestamp, data FROM messages ORDER BY id').fetchall()
        assert rows(tmp_path / 'two') == rows(tmp_path / 'two_raw')
    with wr.BagWriter(tmp_path / 'bad2', storage) as w, pytest.raises(ValueError, match='bytes for'):
        w.write_blocks(STAMPS, [('/arm/joint_states', wr.JOINT_STATE, joint_block[:-1], lay.size)])


def test_copy_sqlite_copies_inside_sqlite_in_time_order(tmp_path):
    msgs = _messages()
    with wr.BagWriter(tmp_path / 'src') as w:
        w.write_many(msgs)
    with BagReader(tmp_path / 'src') as src:
        files = src.sqlite_files()
        assert files is not None and len(files) == 1
        with wr.BagWriter(tmp_path / 'copy') as w:
            assert w.copy_sqlite(files, {'/wimu/upper_arm/imu/data_raw', '/wimu/raw_text'})
            assert w.counts == {'/wimu/upper_arm/imu/data_raw': 300, '/wimu/raw_text': 100}
        with wr.BagWriter(tmp_path / 'copy.mcap', 'mcap') as w:
            assert not w.copy_sqlite(files, {'/wimu/raw_text'})   # not SQLite: the caller copies
    got, counts, span = _content(tmp_path / 'copy')
    assert got == [m for m in msgs if m[0] != '/arm/joint_states']
    assert counts == {'/wimu/upper_arm/imu/data_raw': 300, '/wimu/raw_text': 100}
    assert span == (STAMPS[0], STAMPS[-1])


def _ids_in_time_order(bag, leave_out=0):
    """Message ids in time order, without the ``leave_out`` highest."""
    with sqlite3.connect(next(bag.glob('*.db3'))) as conn:
        ids = [r[0] for r in conn.execute('SELECT id FROM messages ORDER BY timestamp, id')]
    top = set(sorted(ids)[len(ids) - leave_out:])
    return [i for i in ids if i not in top]


@pytest.mark.parametrize('topics', [
    {'/wimu/upper_arm/imu/data_raw', '/arm/joint_states', '/wimu/raw_text'},  # all: the file as it is
    {'/wimu/upper_arm/imu/data_raw', '/arm/joint_states'}])                   # the last topic's rows deleted
def test_copy_sqlite_of_a_whole_file_reads_back_as_the_row_copy(tmp_path, topics):
    """Where copy_sqlite copies the database file itself (nothing written yet, ids 1..k), the
    bag reads back as the row-by-row copy's: messages written out of time order, ties, and
    messages written after the copy at the copied ones' times (they come after them)."""
    msgs = _messages()[::-1]   # ids against time order: the file copy keeps them, the row copy renumbers
    with wr.BagWriter(tmp_path / 'src') as w:
        w.write_many(msgs)
    later = [('/arm/joint_states', wr.JOINT_STATE, STAMPS[k], b'later %d' % k) for k in (0, 5, 299)]
    with BagReader(tmp_path / 'src') as src:
        files = src.sqlite_files()
        want = sorted([m for m in _content(tmp_path / 'src')[0] if m[0] in topics] + later, key=lambda m: m[2])
        for name, first in (('file', None), ('rows', ('/wimu/other', 'std_msgs/msg/String'))):
            with wr.BagWriter(tmp_path / name, durable=name == 'rows') as w:
                if first:   # a topic already there: the row copy
                    w.add_topic(*first)
                assert w.copy_sqlite(files, topics)
                w.write_many(later)
    copied = {name: _ids_in_time_order(tmp_path / name, len(later)) for name in ('file', 'rows')}
    assert copied['rows'] == sorted(copied['rows']) and copied['file'] != sorted(copied['file'])
    got, counts, span = _content(tmp_path / 'file')
    assert got == want and got == _content(tmp_path / 'rows')[0]
    assert counts == {t: sum(1 for m in want if m[0] == t) for t in topics} == \
        {t: n for t, n in _content(tmp_path / 'rows')[1].items() if t != '/wimu/other'}
    assert span == (STAMPS[0], STAMPS[-1])


@pytest.mark.parametrize('storage', ['sqlite3', 'mcap'])
def test_raw_chunks_are_raw_messages_in_chunks(tmp_path, storage):
    msgs = _messages()
    with wr.BagWriter(tmp_path / 'b', storage) as w:
        w.write_many(msgs)
    with BagReader(tmp_path / 'b') as b:
        assert (b.sqlite_files() is None) == (storage == 'mcap')
        for topics in (None, ['/arm/joint_states', '/wimu/raw_text'], ['/nothing']):
            chunks = list(b.raw_chunks(topics, size=64))
            assert all(0 < len(c) <= 64 for c in chunks)
            flat = [(t, m, int(ti), bytes(d)) for c in chunks for t, m, ti, d in c.items()]
            assert flat == [(t, m, ti, bytes(d)) for t, m, ti, d in b.raw_messages(topics)]
            for c in chunks:
                sel = c.select('/arm/joint_states')
                assert [c.items()[k][0] for k in sel] == ['/arm/joint_states'] * len(sel)


def _rosbags_view(storage):
    """What rosbags' SQLite reader knows after opening a file (its owner left out)."""
    return ([c._replace(owner=None) for c in storage.connections], storage.metadata, storage.msgtypes,
            storage.schema)


@pytest.mark.parametrize('case', ['mixed', 'empty_topic', 'orphans', 'empty_bag', 'many_topics', 'old_schema'])
def test_counting_open_knows_what_rosbags_knows(tmp_path, case):
    """BagReader opens SQLite bags with its one-pass count (CountingSqlite3Reader): the same
    connections (message counts, definitions, QoS), metadata (times, count) and schema as
    rosbags' own open, which counts with a join; rosbags' own where it does not apply."""
    from pathlib import Path

    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

    from wimu_ros.bag import reader as rd
    bag = tmp_path / 'bag'
    with wr.BagWriter(bag) as w:
        if case != 'empty_bag':
            w.write_many(_messages())
        if case == 'empty_topic':
            w.add_topic('/wimu/silent', wr.MAG)
        if case == 'many_topics':
            for k in range(rd.COUNT_TOPICS_MAX + 1):
                w.write_raw(f'/t{k}', wr.JOINT_STATE, STAMPS[k], _messages()[1][3])
    db = next(bag.glob('*.db3'))
    if case == 'orphans':  # messages of a topic id without a topics row count in the total only
        with sqlite3.connect(db) as conn:
            conn.execute('INSERT INTO messages (topic_id, timestamp, data) VALUES (99, ?, ?)', (STAMPS[5], b'x'))
    if case == 'old_schema':
        with sqlite3.connect(db) as conn:
            conn.execute('UPDATE schema SET schema_version = 3')
    with BagReader(bag) as ours:
        mine = ours._reader.storage.storages[0]
        assert type(mine) is rd.CountingSqlite3Reader
        theirs = Sqlite3Reader(Path(db))
        theirs.open()
        try:
            assert _rosbags_view(mine) == _rosbags_view(theirs)
        finally:
            theirs.close()
        counts = {k: v.count for k, v in ours.topics.items()}
        meta = mine.metadata
    expected = {'mixed': 700, 'empty_topic': 700, 'orphans': 700, 'empty_bag': 0, 'many_topics': 700 + 65,
                'old_schema': 700}[case]
    assert sum(counts.values()) == expected
    if case == 'mixed':
        assert counts == {'/wimu/upper_arm/imu/data_raw': 300, '/arm/joint_states': 300, '/wimu/raw_text': 100}
        assert meta.message_count == 700 and meta.start_time == STAMPS[0] and meta.end_time == STAMPS[-1] + 1
    if case == 'empty_topic':
        assert counts['/wimu/silent'] == 0
    if case == 'orphans':
        assert meta.message_count == 701


def test_unsynced_schema_writes_the_same_database(tmp_path):
    """A not durable BagWriter's SQLite file (schema created with synchronous=OFF) is byte
    for byte the durable writer's for the same writes; its connection stays unsynced."""
    msgs = _messages()
    files = {}
    for durable in (True, False):
        (tmp_path / str(durable)).mkdir()
        path = tmp_path / str(durable) / 'bag'  # one name: the metadata row holds it
        with wr.BagWriter(path, durable=durable) as w:
            assert (type(w._writer.storage) is wr._UnsyncedSqlite3Writer) is not durable
            assert w._writer.storage.conn.execute('PRAGMA synchronous').fetchone() == ((2,) if durable else (0,))
            w.write_many(msgs)
        files[durable] = (path / f'{path.name}.db3').read_bytes()
    assert files[True] == files[False]
    got, counts, _ = _content(tmp_path / 'False' / 'bag')
    assert [(t, m, s, d) for t, m, s, d in got] == [(t, m, s, bytes(d)) for t, m, s, d in msgs]


def _tables(bag):
    """Every table of a bag's database, row by row, and its schema."""
    with sqlite3.connect(next(bag.glob('*.db3'))) as conn:
        tables = {t: conn.execute(f'SELECT * FROM {t} ORDER BY 1').fetchall()
                  for t in ('messages', 'topics', 'message_definitions', 'metadata', 'schema')}
        tables['sqlite_master'] = conn.execute('SELECT * FROM sqlite_master ORDER BY name').fetchall()
        tables['integrity'] = conn.execute('PRAGMA integrity_check').fetchall()
    return tables


@pytest.mark.parametrize('copy', ['file', 'rows'])
def test_scratch_writer_on_apsw_writes_the_plain_writers_database(tmp_path, copy):
    """``BagWriter(scratch=True)`` (wimu process) writes through apsw's SQLite
    (``_ApswConnection``): the copy of a bag, then rows one by one, in bulk and in blocks,
    give the same tables as the durable writer on Python's sqlite3, and the transactions
    end where sqlite3's would (nothing pending after a flush)."""
    msgs = _messages()
    with wr.BagWriter(tmp_path / 'src') as w:
        w.write_many(msgs[:500])
    lay = cf.joint_state_layout(['a', 'b'])
    block = cf.encode_buffer(lay, 10, {**cf.stamp_fields(np.array(STAMPS[:10])),
                                       'position': np.c_[np.arange(10.0), np.arange(10.0)]})
    topics = {'/wimu/upper_arm/imu/data_raw', '/arm/joint_states', '/wimu/raw_text'}
    with BagReader(tmp_path / 'src') as src:
        files = src.sqlite_files()
        for scratch in (False, True):
            (tmp_path / str(scratch)).mkdir()
            with wr.BagWriter(tmp_path / str(scratch) / 'bag', durable=not scratch, scratch=scratch) as w:
                assert (type(w._writer.storage.conn) is wr._ApswConnection) is scratch
                if copy == 'rows':  # a topic first: the copy goes row by row (ATTACH)
                    w.write_raw('/wimu/other', 'std_msgs/msg/String', STAMPS[3], msgs[2][3])
                assert w.copy_sqlite(files, topics)
                w.write_raw(*msgs[600])
                w.write_many(msgs[501:600])
                w.write_block('/wimu/block', wr.JOINT_STATE, STAMPS[:10], block, lay.size)
                w.flush()
                if scratch:
                    assert w._writer.storage.conn._db.getautocommit()
                    assert w._writer.storage.conn.execute('PRAGMA journal_mode').fetchone() == ('off',)
    assert _tables(tmp_path / 'True' / 'bag') == _tables(tmp_path / 'False' / 'bag')
    got, counts, _ = _content(tmp_path / 'True' / 'bag')
    assert counts['/wimu/block'] == 10 and sum(counts.values()) == 500 + 1 + 99 + 10 + (copy == 'rows')


def test_a_scratch_bag_left_by_an_exception_is_not_synced(tmp_path, monkeypatch):
    """``BagWriter(scratch=True)`` (wimu process's bag under its temporary name, deleted after
    an error) left by an exception (Ctrl-C: KeyboardInterrupt) closes without syncing its files
    (it synced them before: seconds on a busy disk); finished, it is synced; any other bag
    (``durable=False``: wimu simulate's) is synced on an exception too; and ``wimu process``
    interrupted leaves nothing, having synced nothing."""
    from wimu_ros.bag.processor import ProcessOptions, process
    synced = []
    real = wr.sync_tree
    monkeypatch.setattr(wr, 'sync_tree', lambda folder: (synced.append(folder.name), real(folder)))
    msgs = _messages()[:50]
    for name, scratch, fail in (('scratch_fail', True, True), ('scratch_ok', True, False),
                                ('unsynced_fail', False, True)):
        with pytest.raises(KeyboardInterrupt) if fail else contextlib.nullcontext():
            with wr.BagWriter(tmp_path / name, durable=False, scratch=scratch) as w:
                w.write_many(msgs)
                if fail:
                    raise KeyboardInterrupt
        assert not w._open
        _, counts, _ = _content(tmp_path / name)  # closed, whole either way (metadata written)
        assert sum(counts.values()) == 50
    assert synced == ['scratch_ok', 'unsynced_fail']
    synced.clear()

    class Interrupted:  # Ctrl-C part way through wimu process
        def update(self, done):
            raise KeyboardInterrupt

        def finish(self, text):
            pass

    with wr.BagWriter(tmp_path / 'src') as w:
        w.write_many(_messages())
    with pytest.raises(KeyboardInterrupt):
        process(tmp_path / 'src', tmp_path / 'out', ProcessOptions(), Interrupted())
    assert synced == [] and sorted(p.name for p in tmp_path.iterdir()) == ['scratch_fail', 'scratch_ok', 'src',
                                                                           'unsynced_fail']


def test_scratch_connection_writes_rows_in_transactions_and_refuses_sql_it_does_not_know(tmp_path, monkeypatch):
    """``_ApswConnection`` (the scratch bags' SQLite, apsw: no implicit transactions of its own):
    every row change goes into a transaction that sqlite3's rule opens (apsw's commit hook
    counts the commits: 300 messages written one by one, 99 in bulk and a block make no commit
    until the flush, one then, none in autocommit), nothing is pending after it, rosbags'
    ``PRAGMA optimize`` is left out (no sqlite_stat tables), and a statement it does not know
    (a rosbags that wrote other SQL) raises ``SqlNotKnown`` naming it instead of running
    outside a transaction."""
    msgs = _messages()
    commits = []
    with wr.BagWriter(tmp_path / 'bag', durable=False, scratch=True) as w:
        conn = w._writer.storage.conn
        assert type(conn) is wr._ApswConnection
        conn._db.set_commit_hook(lambda: commits.append(conn._db.getautocommit()) or False)
        for m in msgs[:300]:
            w.write_raw(*m)
        assert commits == [] and not conn._db.getautocommit()  # all in the one transaction opened
        w.write_many(msgs[300:399])
        lay = cf.joint_state_layout(['a', 'b'])
        w.write_block('/wimu/block', wr.JOINT_STATE, STAMPS[:10], cf.encode_buffer(
            lay, 10, {**cf.stamp_fields(np.array(STAMPS[:10])), 'position': np.zeros((10, 2))}), lay.size)
        assert commits == []
        w.flush()
        assert len(commits) == 1 and conn._db.getautocommit()
        for sql in ('UPDATE messages SET timestamp = 0', 'CREATE TABLE x(a)', 'VACUUM', 'PRAGMA wal_checkpoint',
                    'WITH t AS (SELECT 1) INSERT INTO messages SELECT 1, 1, 1, x\'\' FROM t', '  '):
            with pytest.raises(wr.SqlNotKnown, match='not one the bag writer knows'):
                conn.execute(sql)
        with pytest.raises(wr.SqlNotKnown, match='only row changes'):
            conn.executemany('SELECT ?', [(1,)])
        assert conn.execute('PRAGMA optimize').fetchall() == []
        # rosbags' close (metadata row, commit, PRAGMA optimize) through it: one commit more
    assert len(commits) == 2
    with sqlite3.connect(next((tmp_path / 'bag').glob('*.db3'))) as db:
        assert db.execute('SELECT count(*) FROM messages').fetchone() == (300 + 99 + 10,)
        assert not db.execute("SELECT name FROM sqlite_master WHERE name LIKE 'sqlite_stat%'").fetchall()
