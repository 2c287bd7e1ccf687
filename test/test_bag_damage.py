"""Damaged bags: every tool skips what it cannot read, says so in one line, and goes on.

A corrupt CDR message, 4 KB of random bytes inside an MCAP file, a folder that is not a
bag, random bytes named .bag: `wimu process`, `evaluate`, `plot` (and the reader `play`
uses) never print a traceback, name the file, and count what they skipped.
"""
from __future__ import annotations

import os
import random
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from wimu_ros.bag.processor import ProcessOptions, process
from wimu_ros.bag.reader import BagReader

REPO = Path(__file__).resolve().parent.parent


def wimu(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'wimu_ros.cli', *args], text=True,
                          capture_output=True, timeout=120, cwd=REPO)


@pytest.fixture(scope='module')
def processed(tmp_path_factory) -> Path:
    """A simulated, processed session (joint states and reference), sqlite3 and mcap."""
    d = tmp_path_factory.mktemp('damage')
    for storage in ('sqlite3', 'mcap'):
        assert wimu('simulate', str(d / f'sim_{storage}'), '--duration', '20', '--no-raw',
                    '--storage', storage).returncode == 0
        assert wimu('process', str(d / f'sim_{storage}'), str(d / storage),
                    '--storage', storage).returncode == 0
    return d


def corrupt_one_message(bag: Path, topic: str, index: int) -> int:
    """Overwrite the CDR bytes of message ``index`` of ``topic`` (sqlite3); returns its time."""
    db = next(bag.glob('*.db3'))
    with sqlite3.connect(db) as conn:
        tid = conn.execute('SELECT id FROM topics WHERE name = ?', (topic,)).fetchone()[0]
        mid, t = conn.execute('SELECT id, timestamp FROM messages WHERE topic_id = ? ORDER BY '
                              'timestamp LIMIT 1 OFFSET ?', (tid, index)).fetchone()
        conn.execute('UPDATE messages SET data = ? WHERE id = ?', (b'\x00\x01\x00\x00\xff\xff', mid))
    return t


def test_one_corrupt_message_is_skipped_by_every_tool(processed, tmp_path):
    src = tmp_path / 'in'
    assert wimu('simulate', str(src), '--duration', '10', '--no-raw').returncode == 0
    t = corrupt_one_message(src, '/wimu/forearm/imu/data_raw', 7)
    res = wimu('process', str(src), str(tmp_path / 'out'))
    assert res.returncode == 0, res.stderr
    assert 'Traceback' not in res.stderr
    warns = [ln for ln in res.stderr.splitlines() if 'warning' in ln]
    assert any(f'/wimu/forearm/imu/data_raw message 7 (t={t} ns): cannot deserialise' in w
               for w in warns), res.stderr
    assert any('skipped 1 undecodable message(s) on /wimu/forearm/imu/data_raw' in w for w in warns)
    with BagReader(tmp_path / 'out') as out:
        assert out.topics['/wimu/forearm/imu/data'].count == 199  # all other 199 samples
        assert out.topics['/wimu/upper_arm/imu/data'].count == 200
        assert out.topics['/arm/joint_states'].count >= 199

    bag = tmp_path / 'joints'
    os.system(f'cp -r {processed / "sqlite3"} {bag}')
    t = corrupt_one_message(bag, '/arm/joint_states', 3)
    ev = wimu('evaluate', str(bag))
    assert ev.returncode == 0 and f'/arm/joint_states message 3 (t={t} ns)' in ev.stderr
    assert 'Traceback' not in ev.stderr
    pl = wimu('plot', str(bag), '--out', str(tmp_path / 'figs'))
    assert pl.returncode == 0 and f'/arm/joint_states message 3 (t={t} ns)' in pl.stderr
    assert len(list((tmp_path / 'figs').glob('*.png'))) == 5
    warned = []
    with BagReader(bag, warn=warned.append) as r:
        n = sum(1 for _ in r.messages(['/arm/joint_states']))
        assert n == r.topics['/arm/joint_states'].count - 1
        assert r.skipped == {'/arm/joint_states': 1} and len(warned) == 1


@pytest.mark.parametrize('where', [0.3, 0.6])
def test_random_bytes_inside_mcap_skip_only_the_damage(processed, tmp_path, where):
    bag = tmp_path / 'mcap'
    os.system(f'cp -r {processed / "mcap"} {bag}')
    data = next(bag.glob('*.mcap'))
    size = data.stat().st_size
    with open(data, 'r+b') as fh:
        fh.seek(int(size * where))
        fh.write(random.Random(where).randbytes(4096))
    with BagReader(processed / 'mcap') as r:
        total = r.message_count
    warned = []
    with BagReader(bag, warn=warned.append) as r:
        n = sum(1 for _ in r.messages())
    assert total - 60 < n < total  # 4 KB holds some 20 messages
    assert 'damaged MCAP' in warned[0] and str(data) in warned[0]
    # a message the damage starts in keeps its record but not its bytes: skipped as undecodable
    assert all('cannot deserialise' in w for w in warned[1:]) and len(warned) <= 3
    for cmd in (['evaluate', str(bag)], ['plot', str(bag), '--out', str(tmp_path / 'f')],
                ['process', str(bag), str(tmp_path / 'p')]):
        res = wimu(*cmd)
        assert res.returncode == 0, (cmd, res.stderr)
        assert 'Traceback' not in res.stderr and 'damaged MCAP' in res.stderr, cmd
    with BagReader(tmp_path / 'p') as out:
        assert out.topics['/arm/joint_states'].count > 300


def test_whole_file_failures_are_one_line_naming_the_file(tmp_path):
    (tmp_path / 'folder').mkdir()
    (tmp_path / 'folder' / 'notes.txt').write_text('hello')
    (tmp_path / 'random.bag').write_bytes(random.Random(1).randbytes(4096))
    (tmp_path / 'crashed').mkdir()
    (tmp_path / 'crashed' / 'crashed.mcap').write_bytes(b'\x89MCAP0\r\n')
    cases = {tmp_path / 'folder': 'not a bag', tmp_path / 'random.bag': 'not a bag',
             tmp_path / 'crashed': f'run `wimu reindex {tmp_path / "crashed"}`'}
    for bag, words in cases.items():
        for cmd in (['process', str(bag), str(tmp_path / 'out')], ['evaluate', str(bag)],
                    ['plot', str(bag), '--out', str(tmp_path / 'f')], ['play', str(bag)]):
            res = wimu(*cmd)
            lines = res.stderr.strip().splitlines()
            assert res.returncode == 1 and len(lines) == 1, (cmd, res.stderr)
            assert str(bag) in lines[0] and words in lines[0], (cmd, lines)
        assert not (tmp_path / 'out').exists() and not (tmp_path / 'f').exists()


def test_failed_process_leaves_nothing_at_out(tmp_path, monkeypatch):
    src = tmp_path / 'in'
    assert wimu('simulate', str(src), '--duration', '5', '--no-raw').returncode == 0
    import wimu_ros.bag.processor as proc

    def boom(*a, **k):
        raise RuntimeError('disk full')
    monkeypatch.setattr(proc, '_write_orientations', boom)
    with pytest.raises(RuntimeError):
        process(src, tmp_path / 'out', ProcessOptions())
    assert sorted(p.name for p in tmp_path.iterdir()) == ['in']   # no OUT, no temporary left
    monkeypatch.undo()
    report = process(src, tmp_path / 'out', ProcessOptions())
    assert report.counts['/arm/joint_states'] == 100
    assert sorted(p.name for p in tmp_path.iterdir()) == ['in', 'out']


def test_output_under_a_missing_folder_is_refused(tmp_path):
    src = tmp_path / 'in'
    assert wimu('simulate', str(src), '--duration', '2', '--no-raw').returncode == 0
    for cmd in (['process', str(src), str(tmp_path / 'typo' / 'out')],
                ['simulate', str(tmp_path / 'typo' / 'sim')],
                ['plot', str(src), '--out', str(tmp_path / 'typo' / 'figs')]):
        res = wimu(*cmd)
        assert res.returncode == 1, (cmd, res.stderr)
        assert f'folder {tmp_path / "typo"} does not exist' in res.stderr, (cmd, res.stderr)
    assert not (tmp_path / 'typo').exists()


def _overwritten_root(processed: Path, tmp_path: Path, name: str, seed: int) -> tuple[Path, Path]:
    """A copy of the sqlite3 bag whose table or index ``name`` has its root page overwritten
    with garbage after its header byte: (bag, its .db3)."""
    import shutil

    bag = tmp_path / 'bag'
    shutil.copytree(processed / 'sim_sqlite3', bag)
    db = next(bag.glob('*.db3'))
    with sqlite3.connect(db) as conn:
        page = conn.execute('PRAGMA page_size').fetchone()[0]
        root = conn.execute('SELECT rootpage FROM sqlite_master WHERE name = ?', (name,)).fetchone()[0]
    with open(db, 'r+b') as f:
        f.seek((root - 1) * page + 8)
        f.write(bytes(random.Random(seed).randrange(256) for _ in range(page - 8)))
    return bag, db


def test_a_damaged_sqlite3_index_is_named_and_rebuilt_by_reindex(processed, tmp_path):
    """Bytes overwritten in the timestamp index of a .db3 (the rows intact): every read by
    timestamp fails 'database disk image is malformed'. The tools say how to mend it in one
    line, `wimu reindex --force` rebuilds the index from the table, and then every message is
    read again (the same output as the undamaged bag's)."""
    bag, db = _overwritten_root(processed, tmp_path, 'timestamp_idx', 3)
    res = wimu('process', str(bag), str(tmp_path / 'out'))
    assert res.returncode == 1 and 'Traceback' not in res.stderr
    assert res.stderr.strip().splitlines()[-1] == (
        f'wimu process: {bag}: cannot open bag: Cannot open database {db}: database disk image is '
        'malformed; `wimu reindex --force` rebuilds a damaged sqlite3 index'), res.stderr
    res = wimu('reindex', '--force', str(bag))
    assert res.returncode == 0, res.stderr
    warning = [ln for ln in res.stderr.splitlines() if 'warning' in ln]
    assert len(warning) == 1 and warning[0].startswith(
        f'wimu reindex: warning: {db.name}: damaged index rebuilt from the messages table (quick_check said: '), res.stderr
    with BagReader(bag) as fixed, BagReader(processed / 'sim_sqlite3') as good:
        assert fixed.topics == good.topics
        assert [(t, ts, bytes(d)) for t, _, ts, d in fixed.raw_messages()] == \
            [(t, ts, bytes(d)) for t, _, ts, d in good.raw_messages()]
    res = wimu('process', str(bag), str(tmp_path / 'out'))
    assert res.returncode == 0, res.stderr


def test_a_sqlite3_bag_whose_rows_are_damaged_says_why_reindex_cannot_mend_it(processed, tmp_path):
    """The messages table's own root page overwritten (not only an index): reindex cannot copy
    the rows out; it says so in one line (exit 1), the original file left as it was, no copy
    left beside it. (Before: the reason was dropped and the file reopened, 'not a readable
    sqlite3 bag (database disk image is malformed)', the first connection left open.)"""
    bag, db = _overwritten_root(processed, tmp_path, 'messages', 4)
    before = db.read_bytes()
    res = wimu('reindex', '--force', str(bag))
    assert res.returncode == 1 and 'Traceback' not in res.stderr, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert f'{db.name}: damaged (' in last and 'its rows could not be copied out' in last, res.stderr
    assert db.read_bytes() == before and sorted(p.name for p in bag.iterdir()) == sorted(
        p.name for p in (processed / 'sim_sqlite3').iterdir())
