"""Sensors at rates of their own, or on stamps of their own, in a joint constraint (issue 17):
``core.constraint.ChainCorrector`` pairs each child sample with its parent's orientation at
the child's stamp (slerped between the parent's samples on both sides), live and offline alike;
a parent that stops does not stop the child."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from wimu_ros.core import constraint as cs
from wimu_ros.core import twoseg as sc
from wimu_ros.core.orientation import FusedMethod
from wimu_ros.core.pairing import MAX_GAP

FINE = 400.0
"""Hz: the grid the truth is made on; each sensor takes every n-th instant of it."""
T0 = 100.0
SKIP = 10.0


def standin(kind: str, turn_dps: float, step_a: int, step_b: int, shift_b: int, duration: float = 40.0,
            seed: int = 3, stop_a: float = np.inf) -> tuple:
    """A two-segment chain (``twoseg.make_chain`` on the 400 Hz grid, turned steadily about the
    vertical by ``turn_dps``) sampled by A at every ``step_a``-th instant and by B at every
    ``step_b``-th from ``shift_b`` on (A until ``stop_a`` s); each sensor's gyro the mean rate
    over its own sample interval (plus bias and noise), VQF 6D on each. (the ``--constraint``,
    {prefix: the truth of A and of B at B's samples}, {prefix: ``wimu process`` batch})."""
    ch = sc.make_chain(kind, duration=duration, rate_hz=FINE, seed=seed)
    turn = Rotation.from_rotvec(np.radians(turn_dps) * ch.t[:, None] * np.array([0.0, 0.0, 1.0])).as_matrix()
    rng = np.random.default_rng(seed)
    res = {}
    segs = {'/a': turn @ ch.R_a, '/b': turn @ ch.R_b}
    for p, R, start, step in (('/a', segs['/a'], 0, step_a), ('/b', segs['/b'], shift_b, step_b)):
        ix = np.arange(start, len(ch.t), step)
        if p == '/a':
            ix = ix[ch.t[ix] < stop_a]
        Rs, dt = R[ix], step / FINE
        rel = Rotation.from_matrix(np.swapaxes(Rs[:-1], 1, 2) @ Rs[1:]).as_rotvec() / dt
        g = np.vstack([rel[:1], rel]) + np.radians(0.3) * rng.uniform(-1, 1, 3) + rng.normal(0, 0.005, (len(ix), 3))
        a = np.einsum('nji,j->ni', Rs, [0.0, 0.0, 9.80665]) + rng.normal(0, 0.05, (len(ix), 3))
        r = FusedMethod(preset='default').batch(a, None, g, dt)
        r.update(stamp=np.round((T0 + ch.t[ix]) * 1e9).astype(np.int64), gyro=g, accel=a, dt=np.full(len(ix), dt))
        res[p] = r
    at_b = np.arange(shift_b, len(ch.t), step_b)
    truth = {p: R[at_b] for p, R in segs.items()}
    spec = f'/a:/b:{kind}:' + ','.join(map(str, ch.axis_a)) + ':' + ','.join(map(str, ch.axis_b))
    return spec, truth, res


def process(spec: str, res: dict, bulk: bool = True, chunk: int = 100) -> tuple[dict, cs.OfflineConstraints]:
    """``wimu process``'s constraint stage (``OfflineConstraints``) fed chunk by chunk per sensor:
    {prefix: {'stamp' ns, 'quat'}} of everything released, and the stage."""
    stage = cs.OfflineConstraints([spec], ['/a', '/b'], 'magfree', 25.0, bulk=bulk)
    got = []
    for i in range(0, max(len(r['stamp']) for r in res.values()), chunk):
        for p in ('/a', '/b'):
            got.append(stage.feed(p, {k: v[i:i + chunk] for k, v in res[p].items()}))
    got.append(stage.finish())
    return {p: {k: np.concatenate([g[p][k] for g in got if p in g]) for k in ('stamp', 'quat')}
            for p in ('/a', '/b')}, stage


def rmse(truth: dict, out: dict) -> float:
    """Relative orientation of B to A, RMSE (deg) after SKIP s at B's outputs, A's output
    slerped to each of B's stamps (scipy)."""
    ta, tb = out['/a']['stamp'] * 1e-9, out['/b']['stamp'] * 1e-9
    ok = (tb >= ta[0]) & (tb <= ta[-1]) & (tb - T0 >= SKIP)
    qa = Slerp(ta, Rotation.from_quat(out['/a']['quat']))(tb[ok]).as_quat()
    e = sc.relative_error_deg(truth['/a'][ok], truth['/b'][ok], qa, out['/b']['quat'][ok])
    return float(np.sqrt(np.mean(e ** 2)))


def live_order(res: dict) -> list[tuple[str, int]]:
    """Every row of both sensors in stamp order (ties: A first), as the node gets them."""
    return [(p, k) for _, _, p, k in sorted((int(st), r, p, k) for r, p in enumerate(('/a', '/b'))
                                            for k, st in enumerate(res[p]['stamp'].tolist()))]


def spy_pairs(monkeypatch) -> list[tuple[float, tuple]]:
    """(child stamp, parent 6D quaternion) of every pair ``JointEstimator.add`` gets."""
    pairs: list[tuple[float, tuple]] = []
    real = cs.JointEstimator.add

    def add(self, t, q_a, q_b, mag_delta=None, raw=None):
        pairs.append((t, tuple(q_a)))
        return real(self, t, q_a, q_b, mag_delta, raw)
    monkeypatch.setattr(cs.JointEstimator, 'add', add)
    return pairs


def test_a_pair_takes_the_parents_orientation_at_the_childs_stamp(monkeypatch):
    """A at 50 Hz, B at 40 Hz (their stamps coincide every 0.1 s): each pair the node's push
    loop makes has A's own 6D quaternion where A has a sample at B's stamp (bit for bit: the
    outputs there are what they were), else A's slerped to B's stamp between its samples on
    both sides (scipy's Slerp to 1e-12 rad). Outputs: every sample of each sensor, in stamp order
    with its stamp; ``wimu process`` in bulk gives the push loop's numbers bit for bit."""
    spec, _, res = standin('elbow', 60.0, 8, 10, 0, duration=12.0)
    pairs = spy_pairs(monkeypatch)
    cc = cs.ChainCorrector([cs.parse_spec(spec)], rate_hz=50.0)
    out: dict[str, list] = {'/a': [], '/b': []}
    for p, k in live_order(res):
        for r in cc.push(p, *cs._row_args(res[p], k, float(res[p]['stamp'][k]) * 1e-9)):
            out[r.prefix].append((r.stamp, r.quat))
    for r in cc.flush():
        out[r.prefix].append((r.stamp, r.quat))
    for p in ('/a', '/b'):
        assert [s for s, _ in out[p]] == (res[p]['stamp'] * 1e-9).tolist()
    ta, qa = res['/a']['stamp'] * 1e-9, res['/a']['quat6d']
    own = {round(t * 1e6): tuple(q) for t, q in zip(ta.tolist(), qa.tolist())}
    exact = [(t, q) for t, q in pairs if round(t * 1e6) in own]
    between = [(t, q) for t, q in pairs if round(t * 1e6) not in own]
    assert len(pairs) == len(res['/b']['stamp']) and len(exact) == 120 and len(between) == 360
    assert all(q == own[round(t * 1e6)] for t, q in exact)
    tb = np.array([t for t, _ in between])
    want = Slerp(ta, Rotation.from_quat(qa))(tb)
    assert (want.inv() * Rotation.from_quat([q for _, q in between])).magnitude().max() < 1e-12
    # the same rows through wimu process's stage, row by row and in bulk
    loop, _ = process(spec, res, bulk=False)
    bulk, _ = process(spec, res, bulk=True)
    for p in ('/a', '/b'):
        assert loop[p]['quat'].tobytes() == bulk[p]['quat'].tobytes()
        assert loop[p]['stamp'].tolist() == res[p]['stamp'].tolist()
        np.testing.assert_array_equal(loop[p]['quat'], np.array([q for _, q in out[p]]))


@pytest.mark.parametrize('kind', ['hinge', 'elbow'])
def test_two_rates_and_unaligned_stamps_are_as_good_as_aligned_ones(kind):
    """A 25 Hz chain turning at 60 deg/s: B half a period after A, and B at 30.8 Hz, against
    the same chain with both sensors on the same stamps. Paired with the parent's newest
    sample (up to a period old) it was 1.63 / 1.36 deg (hinge) and 1.12 / 0.80 (elbow)
    against 0.56 and 0.29 aligned; now 0.56 / 0.60 and 0.29 / 0.37."""
    spec, truth, res = standin(kind, 60.0, 16, 16, 0)
    aligned = rmse(truth, process(spec, res)[0])
    assert aligned < (0.6 if kind == 'hinge' else 0.35)
    for step_b, shift_b in ((16, 8), (13, 0)):
        spec, truth, res = standin(kind, 60.0, 16, step_b, shift_b)
        got = rmse(truth, process(spec, res)[0])
        assert got < aligned + (0.06 if kind == 'hinge' else 0.1), (step_b, shift_b, got, aligned)


def test_a_parent_that_stops_does_not_stop_the_child(monkeypatch):
    """A (100 Hz) stops at 15 s of 30, B (80 Hz) goes on: every sample of both comes out, in
    stamp order (the node's push loop and ``wimu process``); B is paired with A's newest sample
    for ``MAX_GAP`` s after A's last (A's own quaternion) and not after; said once, live and
    offline."""
    spec, _, res = standin('hinge', 0.0, 4, 5, 0, duration=30.0, stop_a=15.0)
    pairs = spy_pairs(monkeypatch)
    cc = cs.ChainCorrector([cs.parse_spec(spec)], rate_hz=100.0)
    out: dict[str, list] = {'/a': [], '/b': []}
    lines = []
    for p, k in live_order(res):
        for r in cc.push(p, *cs._row_args(res[p], k, float(res[p]['stamp'][k]) * 1e-9)):
            out[r.prefix].append(r.stamp)
        lines += cs.stop_lines(cc, T0)
    for r in cc.flush():
        out[r.prefix].append(r.stamp)
    lines += cs.stop_lines(cc, T0)
    for p in ('/a', '/b'):
        assert out[p] == (res[p]['stamp'] * 1e-9).tolist()
    assert len(out['/b']) == 2400 and len(out['/a']) == 1500
    t_last = float(res['/a']['stamp'][-1]) * 1e-9
    after = [(t, q) for t, q in pairs if t > t_last]
    assert after and max(t for t, _ in after) <= t_last + MAX_GAP
    assert max(t for t, _ in after) > t_last + MAX_GAP - 0.0125
    assert all(q == tuple(res['/a']['quat6d'][-1]) for _, q in after)
    assert len(lines) == 1 and 'no sample of /a after 14.99 s' in lines[0], lines
    # wimu process: the same samples, the same numbers, the same line once
    got, stage = process(spec, res, bulk=True)
    assert [got[p]['stamp'].tolist() for p in ('/a', '/b')] == [res[p]['stamp'].tolist() for p in ('/a', '/b')]
    notes = [n for n in stage.notes() if 'no sample of' in n]
    assert notes == ['warning: ' + lines[0]], stage.notes()


def test_a_sensor_that_never_comes_is_not_said_as_a_parent_that_stopped():
    """/a (80 Hz):/b (100 Hz) and /a:/c, /c never comes: the samples of /a and /b go out every
    ``max_queue`` samples of /b (the release cannot wait for /c), and /b's last ones before each
    such release have no later sample of /a yet; /a did not stop (its next sample comes a period later): nothing
    is said of /a stopping. (Before: 'no sample of /a after ... while /b goes on', a false
    warning on every recording with a sensor missing.) A real stop of /a is still said once."""
    spec, _, res = standin('hinge', 0.0, 5, 4, 0, duration=30.0)
    axes = spec.split(':', 3)[3]
    for stop in (None, 15.0):
        if stop is not None:
            spec, _, res = standin('hinge', 0.0, 5, 4, 0, duration=30.0, stop_a=stop)
        cc = cs.ChainCorrector([cs.parse_spec(spec), cs.parse_spec('/a:/c:hinge:' + axes)], rate_hz=100.0)
        n, lines = 0, []
        for p, k in live_order(res):
            n += len(cc.push(p, *cs._row_args(res[p], k, float(res[p]['stamp'][k]) * 1e-9)))
            lines += cs.stop_lines(cc, T0)
        n += len(cc.flush())
        lines += cs.stop_lines(cc, T0)
        assert n == len(res['/a']['stamp']) + len(res['/b']['stamp'])
        if stop is None:
            assert lines == [] and cc.stops == {}, lines
        else:
            assert len(lines) == 1 and 'no sample of /a after 14.99 s' in lines[0], lines


def test_a_parent_gap_longer_than_max_gap_is_said_once():
    """/a (100 Hz) silent from 10 to 11.8 s (longer than MAX_GAP), /b (200 Hz) goes on: /b is
    paired with /a's newest sample until MAX_GAP, said once even though /a comes back before
    the child's stamps are MAX_GAP past its last (/b's queue is released every 200 samples, 1 s);
    a gap of 0.5 s is not said."""
    for gap, said in ((1.8, True), (0.5, False)):
        spec, _, res = standin('hinge', 0.0, 4, 2, 0, duration=20.0)
        t = res['/a']['stamp'] * 1e-9 - T0
        keep = ~((t >= 10.0) & (t < 10.0 + gap))
        res['/a'] = {k: v[keep] for k, v in res['/a'].items()}
        cc = cs.ChainCorrector([cs.parse_spec(spec)], rate_hz=100.0)
        lines = []
        for p, k in live_order(res):
            cc.push(p, *cs._row_args(res[p], k, float(res[p]['stamp'][k]) * 1e-9))
            lines += cs.stop_lines(cc, T0)
        cc.flush()
        lines += cs.stop_lines(cc, T0)
        if said:
            assert len(lines) == 1 and 'no sample of /a after 9.99 s' in lines[0], lines
        else:
            assert lines == [], lines
