"""Heading by kinematic constraints (core.constraint) on synthetic chains with known truth."""
from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from wimu_ros.core import constraint as cs
from wimu_ros.core import twoseg as sc
from wimu_ros.core.orientation import FusedMethod

SKIP = 1000  # samples (10 s at 100 Hz): the estimate's start-up


def orient(ch: sc.TwoSegmentData, mag: bool):
    """Both sensors through VQF (9D with mag, 6D without), as the processor does."""
    dt = 1.0 / ch.rate_hz
    run = [FusedMethod(preset='default').batch(acc, m if mag else None, g, dt)
           for g, acc, m in ((ch.gyr_a, ch.acc_a, ch.mag_a), (ch.gyr_b, ch.acc_b, ch.mag_b))]
    return run[0], run[1]


def correct(ch: sc.TwoSegmentData, ra, rb, spec: cs.ConstraintSpec, mode='magfree', order=None, settings=cs.Settings()):
    """Feed the chain into a ChainCorrector; the released quaternions per prefix, in stamp order."""
    cc = cs.ChainCorrector([spec], settings, mode)
    mags = {'/a': ch.mag_a, '/b': ch.mag_b}
    events = order if order is not None else [(p, k) for k in range(len(ch.t)) for p in ('/a', '/b')]
    out = {'/a': [], '/b': []}
    for p, k in events:
        r = ra if p == '/a' else rb
        for rel in cc.push(p, float(ch.t[k]), r['quat6d'][k].tolist(), r['quat'][k].tolist(),
                           float(r['mag_delta'][k]), mags[p][k].tolist() if mode == 'combined' else None):
            out[rel.prefix].append((rel.stamp, rel.quat))
    for rel in cc.flush():
        out[rel.prefix].append((rel.stamp, rel.quat))
    return cc, out


def rel_rmse(ch, out):
    qa = np.array([q for _, q in out['/a']])
    qb = np.array([q for _, q in out['/b']])
    e = sc.relative_error_deg(ch.R_a, ch.R_b, qa, qb)
    return float(np.sqrt(np.mean(e[SKIP:] ** 2))), e


def true_offset(ch, ra, rb):
    """delta of the truth: heading of B's 6D frame to A's 6D frame."""
    def heading(q, R):
        M = Rotation.from_quat(q).as_matrix() @ np.swapaxes(R, 1, 2)
        return np.arctan2(M[:, 1, 0], M[:, 0, 0])
    return cs._wrap(heading(ra['quat6d'], ch.R_a) - heading(rb['quat6d'], ch.R_b))


# -- parsing -----------------------------------------------------------------------------------

def test_spec_parsing():
    s = cs.parse_spec('/wimu/upper_arm:/wimu/forearm:elbow:0,1,0:2,0,0')
    assert (s.parent, s.child, s.kind) == ('/wimu/upper_arm', '/wimu/forearm', 'elbow')
    assert s.axis_a == (0.0, 1.0, 0.0) and s.axis_b == (1.0, 0.0, 0.0)  # normalised
    h = cs.parse_spec('/a:/b:hinge:0,0,3')
    assert h.axis_a == h.axis_b == (0.0, 0.0, 1.0)  # one axis: the same in both frames
    assert cs.parse_spec('/:/b:hinge').parent == '' and cs.parse_spec('/a/:/b:hinge').axis_a is None


def test_spec_prefixes_follow_the_prefix_rule():
    """A prefix without the leading '/' is relative: resolved in the root namespace, as
    ``--prefix`` resolves it (core.types.normalize_prefix; it was refused: "must start with
    '/'"), or by the caller's ``resolve`` (the node: its namespace); absolute ones as given."""
    s = cs.parse_spec(' lab/a : lab/b/ :hinge:0,0,1')
    assert (s.parent, s.child, s.axis_a) == ('/lab/a', '/lab/b', (0.0, 0.0, 1.0))
    plain = cs.parse_spec('/lab/a:/lab/b:hinge')
    rel = cs.parse_spec('lab/a:lab/b:hinge')
    assert (rel.parent, rel.child, rel.kind) == (plain.parent, plain.child, plain.kind)
    ns = cs.parse_spec('lab/a:/lab/b:elbow', resolve=lambda p: p if p.startswith('/') else '/ns/' + p)
    assert (ns.parent, ns.child) == ('/ns/lab/a', '/lab/b')
    assert cs.check_specs([rel], ['lab/a', '/lab/b/']) == [rel]   # known prefixes by the same rule
    with pytest.raises(cs.ConstraintError, match="same sensor"):
        cs.parse_spec('lab/a:/lab/a/:hinge')


@pytest.mark.parametrize('text, words', [
    ('/a:/b', 'expected PARENT:CHILD:KIND'),
    ('/a:/b:knee', "unknown joint kind 'knee'"),
    ('/a:/b:hinge:1,2', "hinge axis '1,2' must be three finite numbers"),
    ('/a:/b:hinge:1,x,2', 'must be three finite numbers'),
    ('/a:/b:hinge:0,0,0', 'is zero'),
    ('/a:/b:elbow:0,1,0', 'pronation axis'),
    ('/a:/b:elbow:0,1,0:nan,0,1', 'pronation axis'),
    (':/b:hinge', "parent prefix is empty ('/' is the root namespace)"),
    ('/a:/a:hinge', 'same sensor'),
])
def test_spec_errors_name_option_and_problem(text, words):
    with pytest.raises(cs.ConstraintError) as e:
        cs.parse_spec(text)
    msg = str(e.value)
    assert msg.startswith(f'--constraint {text!r}') and words in msg and '\n' not in msg


def test_chain_checks():
    a_b, b_c = cs.parse_spec('/a:/b:hinge'), cs.parse_spec('/b:/c:hinge')
    assert cs.check_specs([a_b, b_c], ['/a', '/b', '/c']) == [a_b, b_c]
    with pytest.raises(cs.ConstraintError, match="unknown prefix '/c'; sensors: /a, /b"):
        cs.check_specs([a_b, b_c], ['/a', '/b'])
    with pytest.raises(cs.ConstraintError, match='already has parent'):
        cs.check_specs([a_b, cs.parse_spec('/c:/b:hinge')])
    with pytest.raises(cs.ConstraintError, match='cycle'):
        cs.check_specs([a_b, cs.parse_spec('/b:/a:hinge')])


# -- window estimates --------------------------------------------------------------------------

def test_hinge_offset_is_exact_and_rated():
    rng = np.random.default_rng(3)
    va = Rotation.random(200, random_state=4).apply([0.0, 0.0, 1.0])
    for delta in (-3.0, -0.4, 0.0, 1.2, 3.1):
        vb = Rotation.from_rotvec([0, 0, -delta]).apply(va)
        est = cs.hinge_offset(va, vb)
        assert abs(cs.wrap(est.delta - delta)) < 1e-12
        assert est.residual < 1e-12
        # confidence: the mean horizontal part of the axis (product of both), here
        assert est.confidence == pytest.approx(np.sqrt(np.mean(np.sum(va[:, :2] ** 2, axis=1))), rel=1e-9)
    vertical = np.tile([0.0, 0.0, 1.0], (50, 1)) + rng.normal(0, 1e-3, (50, 3))
    assert cs.hinge_offset(vertical, vertical).confidence < 1e-2


def test_elbow_offset_is_exact_and_needs_motion():
    ch = sc.make_chain('elbow', duration=10.0, rate_hz=10.0, seed=5, gyro_bias_deg=0.0)
    fa = np.einsum('nij,j->ni', ch.R_a, ch.axis_a)
    pb = np.einsum('nij,j->ni', ch.R_b, ch.axis_b)
    for delta in (-2.5, 0.3, 1.7):
        est = cs.elbow_offset(fa, Rotation.from_rotvec([0, 0, -delta]).apply(pb))
        assert abs(cs.wrap(est.delta - delta)) < 1e-6 and est.residual < 1e-6
        assert est.confidence > 0.5
    still = cs.elbow_offset(np.repeat(fa[:1], 50, 0), np.repeat(pb[:1], 50, 0))
    assert still.confidence < 1e-12 and math.isfinite(still.delta)


def test_elbow_offsets_of_many_windows_are_each_windows_own():
    """``elbow_offsets`` (the bulk form of ``wimu process``) gives each window what
    ``elbow_offset`` gives it alone, bit for bit, and each window's own heading: windows of
    another offset each, overlapping, of 0-2 pairs and a still one."""
    ch = sc.make_chain('elbow', duration=30.0, rate_hz=10.0, seed=7, gyro_bias_deg=0.0)
    fa = np.einsum('nij,j->ni', ch.R_a, ch.axis_a)
    pb = np.einsum('nij,j->ni', ch.R_b, ch.axis_b)
    deltas = np.linspace(-3.0, 3.0, len(fa) // 40)
    pb_turned = pb.copy()
    for k, d in enumerate(deltas):  # 4 s at each offset
        pb_turned[40 * k:40 * k + 40] = Rotation.from_rotvec([0, 0, -d]).apply(pb[40 * k:40 * k + 40])
    fa[260:300], pb_turned[260:300] = fa[260], pb_turned[260]  # still
    bounds = [(40 * k, 40 * k + 40) for k in range(len(deltas))] + [(5, 85), (100, 100), (7, 8), (9, 11), (260, 300)]
    many = cs.elbow_offsets(fa, pb_turned, bounds)
    for (a, b), est in zip(bounds, many):
        assert dataclasses.astuple(est) == dataclasses.astuple(cs.elbow_offset(fa[a:b], pb_turned[a:b]))
        assert est.n == b - a
    for k, d in enumerate(deltas):
        if not 260 <= 40 * k < 300:
            assert abs(cs.wrap(many[k].delta - d)) < 1e-6 and many[k].confidence > 0.3, (k, d, many[k])
    assert many[-1].confidence < 1e-9 and many[-4].confidence == 0.0 and many[-3].n == 1


# -- whole chains ------------------------------------------------------------------------------

@pytest.mark.parametrize('kind', ['hinge', 'elbow'])
def test_magnetometer_free_chain_beats_9d_in_a_disturbed_field(kind):
    """B's field turns by up to 60 deg (norm and dip unchanged): 9D VQF follows it, the
    constraint does not use it at all."""
    ch = sc.make_chain(kind, duration=60.0, seed=1, disturb=math.radians(60.0))
    ra9, rb9 = orient(ch, mag=True)
    e9 = sc.relative_error_deg(ch.R_a, ch.R_b, ra9['quat'], rb9['quat'])
    rmse9 = float(np.sqrt(np.mean(e9[SKIP:] ** 2)))
    ra, rb = orient(ch, mag=False)
    cc, out = correct(ch, ra, rb, cs.ConstraintSpec('/a', '/b', kind, tuple(ch.axis_a), tuple(ch.axis_b)))
    rmse, e = rel_rmse(ch, out)
    assert rmse9 > 25.0
    assert rmse < 2.0 and e[SKIP:].max() < 4.0, (rmse, rmse9)
    st = cc.joints['/b'].status
    assert st.good and st.source == 'constraint' and st.confidence > 0.5
    # the uncorrected 6D frames are far apart: the constraint did the work
    assert np.degrees(np.abs(true_offset(ch, ra, rb))).min() > 10.0


def test_released_in_stamp_order_with_the_parents_own_orientation():
    ch = sc.make_chain('hinge', duration=5.0, seed=2)
    ra, rb = orient(ch, mag=False)
    _, out = correct(ch, ra, rb, cs.ConstraintSpec('/a', '/b', 'hinge', tuple(ch.axis_a), tuple(ch.axis_b)))
    assert [s for s, _ in out['/a']] == ch.t.tolist() == [s for s, _ in out['/b']]
    np.testing.assert_array_equal(np.array([q for _, q in out['/a']]), ra['quat6d'])


@settings(max_examples=15, deadline=None)
@given(st.lists(st.integers(0, 1), min_size=400, max_size=400), st.integers(1, 40))
def test_arrival_order_does_not_change_the_output(choices, burst):
    """Live, DDS interleaves the two sensors' samples in any order (one sensor may run up
    to max_queue samples ahead): the released samples are the same, bit for bit."""
    ch = sc.make_chain('elbow', duration=4.0, seed=7)
    ra, rb = orient(ch, mag=False)
    spec = cs.ConstraintSpec('/a', '/b', 'elbow', tuple(ch.axis_a), tuple(ch.axis_b))
    small = cs.Settings(window=2.0, period=0.5, min_window=0.5)
    _, ref = correct(ch, ra, rb, spec, settings=small)
    ia = ib = 0
    order = []
    n = len(ch.t)
    for c in choices * 4:
        for _ in range(burst):
            if c == 0 and ia < n and ia - ib < 150 or ib >= n or ib - ia >= 150:
                if ia < n:
                    order.append(('/a', ia))
                    ia += 1
            else:
                order.append(('/b', ib))
                ib += 1
    order += [('/a', k) for k in range(ia, n)] + [('/b', k) for k in range(ib, n)]
    _, got = correct(ch, ra, rb, spec, order=order, settings=small)
    assert got == ref


def test_too_little_motion_warns_and_keeps_the_last_good_offset():
    ch = sc.make_chain('elbow', duration=60.0, seed=3, still=(20.0, 40.0))
    ra, rb = orient(ch, mag=False)
    cc, out = correct(ch, ra, rb, cs.ConstraintSpec('/a', '/b', 'elbow', tuple(ch.axis_a), tuple(ch.axis_b)))
    j = cc.joints['/b']
    est = np.array(j.estimates)
    still = (est[:, 0] > 26.0) & (est[:, 0] < 36.0)
    assert np.all(est[still, 2] < cs.Settings().min_confidence)
    assert np.all(est[(est[:, 0] > 10) & (est[:, 0] < 14), 2] > 0.5)
    spans = j.status.low_spans
    assert any(a < 28.0 and b > 36.0 for a, b in spans), spans
    assert all(a > 15.0 and b < 50.0 or b < 5.0 for a, b in spans), spans  # (and the start-up)
    q = np.array([q for _, q in out['/b']])
    assert np.all(np.isfinite(q))
    rmse, e = rel_rmse(ch, out)
    assert rmse < 3.0 and e[SKIP:].max() < 6.0  # kept through the still span


def test_combined_uses_the_clean_magnetometer_only_where_the_constraint_is_blind():
    """Elbow at rest 15..50 s: the constraint sees nothing there. It keeps its last offset
    for fit_span s; after that, in a clean field the magnetometers carry the offset; with
    steel at B (norm and dip off) they are not used and the last good offset is kept."""
    for steel in (0.0, 0.6):
        ch = sc.make_chain('elbow', duration=65.0, seed=3, still=(15.0, 50.0), steel=steel)
        spec = cs.ConstraintSpec('/a', '/b', 'elbow', tuple(ch.axis_a), tuple(ch.axis_b))
        ra9, rb9 = orient(ch, mag=True)
        cc, out = correct(ch, ra9, rb9, spec, mode='combined')
        j = cc.joints['/b']
        t_est = np.array([x[0] for x in j.estimates])
        src = np.array(j.sources)
        assert set(src[(t_est > 5.0) & (t_est < 10.0) | (t_est > 56.0)]) == {'constraint'}
        assert set(src[(t_est > 20.0) & (t_est < 25.0)]) == {'held'}  # within fit_span of the last
        assert set(src[(t_est > 35.0) & (t_est < 44.0)]) == ({'magnetometer'} if steel == 0 else {'held'})
        rmse, e = rel_rmse(ch, out)
        assert rmse < 3.0, (steel, rmse)
        # the root is published in its 9D (north) frame
        np.testing.assert_array_equal(np.array([q for _, q in out['/a']]), ra9['quat'])
        if steel:
            e9 = sc.relative_error_deg(ch.R_a, ch.R_b, ra9['quat'], rb9['quat'])
            assert float(np.sqrt(np.mean(e9[SKIP:] ** 2))) > 2 * rmse
    # in a clean field the magnetometers set the offset before the first constraint estimate
    ch = sc.make_chain('elbow', duration=20.0, seed=3, still=(0.0, 12.0))
    ra9, rb9 = orient(ch, mag=True)
    cc, out = correct(ch, ra9, rb9, cs.ConstraintSpec('/a', '/b', 'elbow', tuple(ch.axis_a), tuple(ch.axis_b)),
                      mode='combined')
    _, e = rel_rmse(ch, out)
    assert e[:1000].max() < 5.0


def test_chain_of_three_adds_offsets():
    """/a:/b and /b:/c: c is published in a's frame with both joints' offsets."""
    specs = [cs.parse_spec('/a:/b:hinge:0,0,1'), cs.parse_spec('/b:/c:hinge:0,0,1')]
    cc = cs.ChainCorrector(specs)
    cc.joints['/b'].delta, cc.joints['/b'].n_good = 0.3, 1
    cc.joints['/c'].delta, cc.joints['/c'].n_good = -0.1, 1
    q = Rotation.from_euler('xyz', [0.2, -0.3, 0.5]).as_quat().tolist()
    out = []
    for p in ('/a', '/b', '/c'):
        out += cc.push(p, 1.0, q, q)
    got = {r.prefix: Rotation.from_quat(r.quat) for r in out}
    assert (got['/a'].inv() * Rotation.from_quat(q)).magnitude() < 1e-12
    for p, d in (('/b', 0.3), ('/c', 0.2)):
        want = Rotation.from_rotvec([0, 0, d]) * Rotation.from_quat(q)
        assert (got[p].inv() * want).magnitude() < 1e-9


def test_smoothing_bridges_a_gap_from_both_sides():
    t_est = np.arange(0.0, 60.0, 1.0)
    truth = 0.2 + 0.004 * t_est
    conf = np.where((t_est > 20) & (t_est < 40), 0.0, 1.0)
    delta = np.where(conf > 0, truth, 2.0)  # garbage where not observed
    t = np.linspace(0, 59, 600)
    sm = cs.smooth_offsets(t_est, delta, conf, t, 3.0, 0.2)
    assert np.max(np.abs(sm - (0.2 + 0.004 * t))) < 0.01
    assert np.all(cs.smooth_offsets(t_est, delta, conf * 0, t, 3.0, 0.2) == 0.0)


qmt = pytest.importorskip('qmt')


@pytest.mark.parametrize('kind', ['hinge', 'elbow'])
def test_offset_agrees_with_qmt_heading_correction(kind):
    """qmt.headingCorrection (Laidig et al., MIT; test-only oracle) on the same 6D
    quaternions: its hinge assumes the same axis in both frames, its 2-DoF 'euler'
    constraint perpendicular axes, so the chain is made that way."""
    if kind == 'hinge':
        ch = sc.make_chain('hinge', duration=60.0, seed=1, axis_a=(0.3, 0.8, 0.2), axis_b=(0.3, 0.8, 0.2))
        joint = ch.axis_a
    else:
        ch = sc.make_chain('elbow', duration=60.0, seed=1, carry_deg=0.0)
        joint = np.array([ch.axis_a, ch.axis_b])
    ra, rb = orient(ch, mag=False)
    spec = cs.ConstraintSpec('/a', '/b', kind, tuple(ch.axis_a), tuple(ch.axis_b))
    cc = cs.ChainCorrector([spec])
    mine = []
    for k in range(len(ch.t)):
        cc.push('/a', float(ch.t[k]), ra['quat6d'][k].tolist(), ra['quat'][k].tolist())
        cc.push('/b', float(ch.t[k]), rb['quat6d'][k].tolist(), rb['quat'][k].tolist())
        mine.append(cc.joints['/b'].offset_at(float(ch.t[k])))
    wxyz = [r['quat6d'][:, [3, 0, 1, 2]] for r in (ra, rb)]
    theirs = qmt.headingCorrection(ch.gyr_a, ch.gyr_b, wxyz[0], wxyz[1], ch.t, joint, None)[2]
    truth = true_offset(ch, ra, rb)
    diff = np.degrees(np.abs(cs._wrap(np.asarray(mine) - theirs)))[SKIP:]
    e_mine = np.degrees(np.abs(cs._wrap(np.asarray(mine) - truth)))[SKIP:]
    e_qmt = np.degrees(np.abs(cs._wrap(theirs - truth)))[SKIP:]
    assert np.median(diff) < 5.0 and diff.max() < 8.0, (np.median(diff), diff.max())
    assert np.sqrt(np.mean(e_mine ** 2)) <= np.sqrt(np.mean(e_qmt ** 2)) + 0.5


def test_diagnostics_levels_and_values():
    """One status per joint: WARN before the first estimate and while too low, OK when
    observed, ERROR while a sensor's samples have no gyro; values always finite."""
    ch = sc.make_chain('elbow', duration=30.0, seed=3, still=(15.0, 30.0))
    ra, rb = orient(ch, mag=False)
    spec = cs.ConstraintSpec('/a', '/b', 'elbow', tuple(ch.axis_a), tuple(ch.axis_b))
    cc = cs.ChainCorrector([spec])
    seen = {}
    for k in range(len(ch.t)):
        for p, r in (('/a', ra), ('/b', rb)):
            cc.push(p, float(ch.t[k]), r['quat6d'][k].tolist(), r['quat'][k].tolist())
        if k in (50, 1200, 2900):
            (d,) = cs.diagnostics(cc)
            seen[k] = d
            values = dict(d.values)
            assert d.name == 'wimu constraint /a:/b:elbow'
            assert all(math.isfinite(float(values[x])) for x in ('confidence', 'heading_offset_deg'))
    assert seen[50].level == cs.WARN and seen[50].message == 'no estimate yet'
    assert seen[1200].level == cs.OK and dict(seen[1200].values)['source'] == 'constraint'
    assert seen[2900].level == cs.WARN and 'too little motion' in seen[2900].message
    held = float(dict(seen[2900].values)['heading_offset_deg'])
    cc.push('/b', 30.0, rb['quat6d'][-1].tolist(), rb['quat'][-1].tolist(), ok=False)
    cc.push('/a', 30.0, ra['quat6d'][-1].tolist(), ra['quat'][-1].tolist())
    (d,) = cs.diagnostics(cc)
    assert d.level == cs.ERROR and d.message.startswith('/b: no gyroscope samples')
    assert abs(float(dict(d.values)['heading_offset_deg']) - held) < 2.0


def test_start_hold_releases_the_start_in_the_established_heading():
    """Settings.startup_hold: the samples of a still start come out only once the joint's
    heading is established, all of them, in stamp order, turned by that heading (the child
    without the hold keeps its own 6D heading there); from then on the output is the
    same as without the hold, bit for bit."""
    ch = sc.make_chain('elbow', duration=30.0, seed=5, still=(0.0, 4.0))
    ra, rb = orient(ch, mag=False)
    spec = cs.ConstraintSpec('/a', '/b', 'elbow', tuple(ch.axis_a), tuple(ch.axis_b))
    _, free = correct(ch, ra, rb, spec)
    cc, held = correct(ch, ra, rb, spec, settings=cs.Settings(startup_hold=60.0))
    assert 'established' in cc.hold_note and not cc.holding
    for p in ('/a', '/b'):
        assert [s for s, _ in held[p]] == ch.t.tolist()
    qa = np.array([q for _, q in held['/a']])
    np.testing.assert_array_equal(qa, ra['quat6d'])  # the root as it is
    start = ch.t < 3.0
    e_free = sc.relative_error_deg(ch.R_a, ch.R_b, ra['quat6d'], np.array([q for _, q in free['/b']]))
    e_held = sc.relative_error_deg(ch.R_a, ch.R_b, qa, np.array([q for _, q in held['/b']]))
    assert np.degrees(np.abs(true_offset(ch, ra, rb)[start])).min() > 10.0  # the 6D frames' offset
    assert e_free[start].min() > 10.0 and e_held[start].max() < 3.0
    # how long it held: the samples up to the release differ, none after it
    differ = np.flatnonzero(np.any(np.array([q for _, q in free['/b']]) != np.array([q for _, q in held['/b']]),
                                   axis=1))
    assert 400 < len(differ) and differ[-1] < 0.5 * len(ch.t)
    assert np.array_equal(differ, np.arange(len(differ)))


def test_start_hold_ends_after_its_time_without_an_estimate():
    ch = sc.make_chain('elbow', duration=12.0, seed=5, still=(0.0, 20.0))
    ra, rb = orient(ch, mag=False)
    spec = cs.ConstraintSpec('/a', '/b', 'elbow', tuple(ch.axis_a), tuple(ch.axis_b))
    cc = cs.ChainCorrector([spec], cs.Settings(startup_hold=5.0))
    out = []
    for k in range(len(ch.t)):
        for p, r in (('/a', ra), ('/b', rb)):
            out += cc.push(p, float(ch.t[k]), r['quat6d'][k].tolist(), r['quat'][k].tolist())
        if k == 499:  # 4.99 s: still held
            assert out == []
    assert 'without every joint established' in cc.hold_note
    out += cc.flush()
    assert [r.stamp for r in out if r.prefix == '/b'] == ch.t.tolist()


def _push_all(cc, ch, ra, rb, until=None, each=None):
    out = []
    for k in range(len(ch.t)):
        for p, r, g, a in (('/a', ra, ch.gyr_a, ch.acc_a), ('/b', rb, ch.gyr_b, ch.acc_b)):
            out += cc.push(p, float(ch.t[k]), r['quat6d'][k].tolist(), r['quat'][k].tolist(),
                           raw=(g[k].tolist(), a[k].tolist()))
        if each is not None:
            each(k, out)
    return out + cc.flush()


def test_axis_estimate_on_a_worker_gives_the_same_output_and_the_chain_goes_on_meanwhile(monkeypatch):
    """Axes omitted: the estimate of the first axis_time s runs on the executor and takes
    effect axis_delay s (stamps) later. The released samples are the same, bit for bit, as
    computed in the call; while the worker is busy (here: blocked until the test lets it go
    on) pushes return and samples come out; the axes are in use from the due stamp on."""
    from concurrent.futures import ThreadPoolExecutor
    import threading

    ch = sc.make_chain('elbow', duration=30.0, seed=4)
    ra, rb = orient(ch, mag=False)
    spec = cs.ConstraintSpec('/a', '/b', 'elbow')
    s = cs.Settings(axis_time=12.0, axis_delay=2.0)
    ref = _push_all(cs.ChainCorrector([spec], s), ch, ra, rb)
    with ThreadPoolExecutor(max_workers=1) as pool:
        got = _push_all(cs.ChainCorrector([spec], s, executor=pool), ch, ra, rb)
    assert [(r.prefix, r.stamp, r.quat) for r in got] == [(r.prefix, r.stamp, r.quat) for r in ref]
    real = cs._axes_estimator('elbow')
    go, started = threading.Event(), threading.Event()

    def slow(*args, **kwargs):
        started.set()
        assert go.wait(120), 'the test never let the estimate go on'
        return real(*args, **kwargs)

    monkeypatch.setattr(cs, '_axes_estimator', lambda kind: slow)
    seen = {}

    def each(k, out):
        t = float(ch.t[k])
        if not go.is_set() and t >= 13.5:  # 1.5 s of stamps pushed while the worker has the data
            assert started.wait(60), 'the estimate never started'
            seen['released'] = len(out)
            seen['axes'] = cc.joints['/b'].has_axes
            go.set()

    with ThreadPoolExecutor(max_workers=1) as pool:
        cc = cs.ChainCorrector([spec], s, executor=pool)
        slow_out = _push_all(cc, ch, ra, rb, each=each)
    assert go.is_set() and seen['axes'] is False and seen['released'] > 2 * 1300
    assert [(r.prefix, r.stamp, r.quat) for r in slow_out] == [(r.prefix, r.stamp, r.quat) for r in ref]
    j = cc.joints['/b']
    assert j.has_axes and 'axes estimated' in j.axes_message
    # the axes took effect at the due stamp (14 s): the samples released before it kept the
    # child's 6D heading, those after are turned; the pairs collected meanwhile went through the
    # window estimates then (``_backfill``), so the estimates reach back to the start
    b = [r for r in slow_out if r.prefix == '/b']
    assert all(r.quat == tuple(rb['quat6d'][k]) for k, r in enumerate(b) if r.stamp < 14.0)
    assert any(r.quat != tuple(rb['quat6d'][k]) for k, r in enumerate(b) if 14.0 <= r.stamp < 14.1)
    assert min(e[0] for e in j.estimates) < 1.0 and j.sources.count('constraint') > 25


def test_start_hold_in_combined_mode_waits_for_the_constraint_not_the_magnetometer():
    """The forearm's field turned 40 deg about the vertical from the start (norm and dip as
    the earth's, so it passes the checks): combined mode's magnetometer estimates of the
    still start are 40 deg off; the hold waits for the constraint's own estimates, so the
    held start comes out in the constraint's heading."""
    import dataclasses

    ch = sc.make_chain('elbow', duration=30.0, seed=5, still=(0.0, 6.0))
    turned = Rotation.from_rotvec([0.0, 0.0, math.radians(40.0)]).apply(sc.EARTH_FIELD)
    ch = dataclasses.replace(ch, mag_b=np.einsum('nji,j->ni', ch.R_b, turned))
    ra, rb = orient(ch, mag=True)
    spec = cs.ConstraintSpec('/a', '/b', 'elbow', tuple(ch.axis_a), tuple(ch.axis_b))
    cc, held = correct(ch, ra, rb, spec, mode='combined', settings=cs.Settings(startup_hold=60.0))
    j = cc.joints['/b']
    assert 'magnetometer' in j.sources[:5] and 'established' in cc.hold_note
    qa = np.array([q for _, q in held['/a']])
    e = sc.relative_error_deg(ch.R_a, ch.R_b, qa, np.array([q for _, q in held['/b']]))
    start = ch.t < 5.0
    assert e[start].max() < 3.0, e[start].max()


def _bench():
    import importlib.util
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parent.parent
    if 'bench_constraint' not in sys.modules:
        spec = importlib.util.spec_from_file_location('bench_constraint', root / 'benchmarks' / 'constraint.py')
        mod = importlib.util.module_from_spec(spec)
        sys.modules['bench_constraint'] = mod
        spec.loader.exec_module(mod)
    return sys.modules['bench_constraint']


def test_real_data_shape_irregular_stamps_gaps_and_a_chain_through_wimu_process(tmp_path):
    """What real recordings have (benchmarks/constraint.py's held-out-like conditions): 50 Hz
    stamps with 10 % jitter, a 2 s gap of both sensors and a 1 s gap of one, a three-segment
    chain /a:/b, /b:/c; through ``wimu process --constraint`` (rate measured from the stamps):
    every joint's relative orientation within 2.5 deg RMS after 10 s, and no worse than
    qmt.headingCorrection on the same 6D quaternions."""
    b = _bench()
    c = b.Condition('test', rate_hz=50.0, jitter=0.1, duration=40.0, chain3=True,
                    gaps=((20.0, 22.0, 'both'), (30.0, 31.0, 'b')))
    rec = b.make_recording(c, 0)
    steps = np.diff(rec.stamps[0])
    assert steps.std() > 0.05 * steps.mean() and steps.max() > 1.5  # irregular, with the gap
    ours = b._ours(rec, tmp_path, False)
    theirs = b._qmt(rec)
    assert len(ours) == 2
    for e, q in zip(ours, theirs):
        assert np.all(np.isfinite(e)) and len(e) > 1000
        rms, rms_q = float(np.sqrt(np.mean(e ** 2))), float(np.sqrt(np.mean(q ** 2)))
        assert rms < 2.5 and rms <= rms_q + 0.5, (rms, rms_q)


def _through_stage(stage: cs.OfflineConstraints, res: dict) -> dict[str, list]:
    """Each sensor's batch through the stage (one after the other, then finish): the output
    quaternions per prefix, in pieces."""
    out: dict[str, list] = {}
    for p in res:
        for q, d in stage.feed(p, res[p]).items():
            out.setdefault(q, []).append(d['quat'])
    for q, d in stage.finish().items():
        out.setdefault(q, []).append(d['quat'])
    return out


def _stage_batches(ch: sc.TwoSegmentData, mag: bool = False) -> dict[str, dict]:
    """Both sensors of a chain as ``wimu process`` batches (VQF 6D, or 9D with ``mag``), stamped from 100 s."""
    res = {}
    for p, g, a, m in (('/a', ch.gyr_a, ch.acc_a, ch.mag_a), ('/b', ch.gyr_b, ch.acc_b, ch.mag_b)):
        r = FusedMethod(preset='default').batch(a, m if mag else None, g, 1.0 / ch.rate_hz)
        r.update(stamp=np.round((100.0 + ch.t) * 1e9).astype(np.int64), gyro=g, accel=a, mag=m,
                 dt=np.full(len(ch.t), 1.0 / ch.rate_hz))
        res[p] = r
    return res


def test_axes_are_estimated_from_the_motion_after_a_still_start():
    """Axes omitted, the chain still for its first 24 s (a start posture held): the axis data
    starts at the first motion (AXIS_MOTION_RATE), so no span is refused and the axes come from
    the 20 s of motion after it (before: '0.0-20.0 s: too little motion', the axes from the
    next span's 10 s of motion); never NaN."""
    ch = sc.make_chain('elbow', duration=50.0, seed=3, still=(0.0, 24.0))
    stage = cs.OfflineConstraints(['/a:/b:elbow'], ['/a', '/b'])
    out = _through_stage(stage, _stage_batches(ch))
    notes = stage.notes()
    assert not [n for n in notes if 'the joint axes not estimated from' in n], notes
    j = stage.corrector.joints['/b']
    moving = ch.t[np.flatnonzero(np.maximum(np.linalg.norm(ch.gyr_a, axis=1), np.linalg.norm(ch.gyr_b, axis=1))
                                 >= cs.AXIS_MOTION_RATE)[0]]
    assert abs(j.first_motion - (100.0 + moving)) < 0.02 and 22.5 < moving < 24.0, (j.first_motion, moving)
    assert any(n.startswith('constraint /a:/b:elbow: axes estimated') for n in notes), notes
    for got, true in ((j.axis_a, ch.axis_a), (j.axis_b, ch.axis_b)):
        assert math.degrees(math.acos(min(1.0, abs(float(np.dot(got, true)))))) < 2.0, (got, true)
    assert all(np.all(np.isfinite(np.concatenate(v))) for v in out.values())


def test_a_start_posture_held_longer_than_the_hold_waits_for_the_axes():
    """A hinge whose recording starts with 30 s of rest, the axes omitted, held as ``wimu process``
    holds such a start (25 s, ESTIMATED_AXES_HOLD): the hold counts from the first motion, so
    the rest and the motion come out once the axes (from 30-50 s) and the heading are known,
    each sample turned by the heading estimated about it. RMSE of B relative to A after 10 s:
    0.1-0.2 deg (before: the hold ran out at 25 s, the child in its own 6D heading until the
    axes of a second span: 12 deg on the benchmark's recording)."""
    ch = sc.make_chain('hinge', duration=70.0, seed=5, axis_a=(0.2, 0.9, 0.3), axis_b=(-0.4, 0.8, 0.1),
                       still=(0.0, 30.0))
    stage = cs.OfflineConstraints(['/a:/b:hinge'], ['/a', '/b'], settings=cs.Settings(startup_hold=25.0))
    out = _through_stage(stage, _stage_batches(ch))
    qa, qb = (np.concatenate(out[p]) for p in ('/a', '/b'))
    assert len(qa) == len(qb) == len(ch.t) and np.all(np.isfinite(qb))
    e = sc.relative_error_deg(ch.R_a, ch.R_b, qa, qb)
    assert float(np.sqrt(np.mean(e[SKIP:] ** 2))) < 1.0, float(np.sqrt(np.mean(e[SKIP:] ** 2)))
    assert float(np.max(e[SKIP:3000])) < 2.0  # the rest too (a hinge's heading is seen at rest)
    note = stage.corrector.hold_note
    assert 'established' in note and 49.0 < float(note.split('(')[1].split(' s)')[0]) < 56.0, note


def test_a_recording_that_never_moves_is_held_at_most_rest_hold_more():
    """Axes omitted and no motion at all for 100 s: the hold (25 s) ends REST_HOLD s later than it
    would have, not at the end; nothing NaN, the child in its own 6D heading (no axes)."""
    ch = sc.make_chain('hinge', duration=100.0, seed=5, still=(0.0, 200.0))
    stage = cs.OfflineConstraints(['/a:/b:hinge'], ['/a', '/b'], settings=cs.Settings(startup_hold=25.0))
    out = _through_stage(stage, _stage_batches(ch))
    assert all(np.all(np.isfinite(np.concatenate(v))) for v in out.values())
    note = stage.corrector.hold_note
    held = float(note.split('(')[1].split(' s)')[0])
    assert 'without every joint established' in note and abs(held - (25.0 + cs.REST_HOLD)) < 0.05, note


def _pendulum(duration: float = 50.0, rate: float = 100.0, traits: bool = False) -> tuple:
    """A pendulum: A (the frame it hangs from) nearly still (1-3 deg of slow sway), B swinging
    0.9 rad about A's y (horizontal). (t, R_a, R_b, per sensor (gyro, accel, mag)). ``traits``:
    what real sensors have beside, per sensor: accelerometer offsets of 0.2-0.3 m/s^2 and scale
    errors up to 2 % per axis, a gyro bias of 2 deg/s per axis."""
    t = np.arange(int(duration * rate)) / rate
    sway = np.stack([0.02 * np.sin(2 * np.pi * 0.11 * t), 0.03 * np.sin(2 * np.pi * 0.07 * t + 1),
                     0.05 * np.sin(2 * np.pi * 0.05 * t)], 1)
    R_a = Rotation.from_rotvec(sway).as_matrix() @ Rotation.from_euler('z', 0.7).as_matrix()
    theta = 0.9 * np.sin(2 * np.pi * 0.6 * t)
    R_b = R_a @ Rotation.from_rotvec(theta[:, None] * np.array([0.0, 1.0, 0.0])).as_matrix() \
        @ Rotation.from_euler('xz', [0.4, 1.1]).as_matrix()
    rng = np.random.default_rng(7)
    out = []
    for k, R in enumerate((R_a, R_b)):
        w = Rotation.from_matrix(np.swapaxes(R[:-1], 1, 2) @ R[1:]).as_rotvec() * rate
        gyr = np.vstack([w[:1], w]) + rng.normal(0, 0.005, (len(t), 3))
        acc = np.einsum('nji,j->ni', R, [0.0, 0.0, 9.80665]) + rng.normal(0, 0.05, (len(t), 3))
        if traits:
            gyr += np.radians(2.0) * np.array([[1.0, -1.0, 0.7], [-0.8, 1.0, 1.0]][k])
            acc = acc * (1.0 + np.array([[0.02, -0.015, 0.01], [-0.02, 0.02, 0.015]][k])) \
                + np.array([[0.3, -0.25, 0.2], [-0.3, 0.3, 0.25]][k])
        mag = np.einsum('nji,j->ni', R, sc.EARTH_FIELD)
        out.append((gyr, acc, mag))
    return t, R_a, R_b, out


def _pendulum_stage(mode: str, smooth: bool = False, hold: float = 0.0, traits: bool = False):
    """The pendulum with the axes omitted through ``OfflineConstraints``: (stage, R_a, R_b,
    published quaternions of A and B, the batches)."""
    t, R_a, R_b, sig = _pendulum(traits=traits)
    res = {}
    for p, (g, a, m) in zip(('/a', '/b'), sig):
        r = FusedMethod(preset='default').batch(a, m, g, 0.01)
        r.update(stamp=np.round((100.0 + t) * 1e9).astype(np.int64), gyro=g, accel=a, mag=m, dt=np.full(len(t), 0.01))
        res[p] = r
    fm = FusedMethod(preset='default')
    stage = cs.OfflineConstraints(['/a:/b:hinge'], ['/a', '/b'], mode, smooth=smooth,
                                  settings=cs.Settings(startup_hold=hold), vqf=(fm.vqf_params, fm.gyro_sampling))
    out = _through_stage(stage, res)
    qa, qb = (np.concatenate(out[p]) for p in ('/a', '/b'))
    assert len(qb) == len(t) and np.all(np.isfinite(qa)) and np.all(np.isfinite(qb))
    return stage, R_a, R_b, qa, qb, res


@pytest.mark.parametrize('traits', [False, True], ids=['clean', 'traits'])
@pytest.mark.parametrize('mode', ['magfree', 'combined'])
def test_a_pendulum_without_axes_takes_one_axis_in_its_still_frame_from_the_childs(mode, traits):
    """A pendulum with the axes omitted: its frame A hardly turns (tilt 1.5 deg RMS), so the hinge
    fit does not see the axis in A (any axis in A's horizontal plane fits with another heading:
    excitation 0.06-0.08 < 0.25). B's axis is (B turns about it); A's is taken once from it
    and what both sensors see alike of the axis: gravity's part (combined: and the clean
    field's) and its change with A's slight sway, which constant accelerometer offsets do not
    bend; a warning says so, the diagnostics' ``axes`` say where they came from, and it is
    kept: the relative orientation's error is then constant (the constraint follows the 6D
    frames' drift), never NaN. ``traits``: accelerometer offsets 0.3 m/s^2, 2 % scale errors,
    2 deg/s gyro bias (the old axis from the mean parts and the heading: A's axis 0.6-4.4 deg
    off with those offsets in combined mode, 9-51 deg magnetometer-free, on the benchmark's
    stand-ins; 61 deg here). A's axis within 0.5 deg of the truth combined, 2 deg without the
    field, the error after 10 s as with the axes given."""
    stage, R_a, R_b, qa, qb, _ = _pendulum_stage(mode, hold=25.0, traits=traits)
    notes = stage.notes()
    assert not [n for n in notes if 'the joint axes not estimated from' in n], notes
    taken = [n for n in notes if cs.STILL_PARENT_NOTE in n]
    assert len(taken) == 1 and taken[0].startswith('warning: constraint /a:/b:hinge: axes estimated: A ') \
        and 'between 0.0 and 20.0 s' in taken[0], notes
    parts = "the field's and gravity's parts along the axis and their" if mode == 'combined' \
        else "gravity's part along the axis and its"
    assert f"{parts} change with the parent's sway (heading standard error " in taken[0], taken
    j = stage.corrector.joints['/b']
    ja = np.array(j.axis_a)
    # B's axis in its own frame (R_b = R_a Ry(theta) Rxz(0.4, 1.1): y seen from B), up to its sign
    jb_true = Rotation.from_euler('xz', [0.4, 1.1]).inv().apply([0.0, 1.0, 0.0])
    assert math.degrees(math.acos(min(1.0, abs(float(np.dot(j.axis_b, jb_true)))))) < 1.0
    # A's true axis: y (0.48 / 1.57 deg off magnetometer-free, 0.11 / 0.04 combined, clean / traits)
    assert math.degrees(math.acos(min(1.0, abs(ja[1])))) < (0.5 if mode == 'combined' else 2.0), ja
    e = sc.relative_error_deg(R_a, R_b, qa, qb)[1000:]
    # the error of the relative orientation in A's frame: constant (a heading offset kept)
    E = Rotation.from_quat(qa).inv() * Rotation.from_quat(qb) * (Rotation.from_matrix(
        np.swapaxes(R_a, 1, 2) @ R_b)).inv()
    drift = (E[1000:] * E[1000].inv()).magnitude()
    if not traits:
        assert math.degrees(float(np.sqrt(np.mean(drift ** 2)))) < 2.5, mode  # the causal hinge's own noise
        assert float(np.std(e)) < 1.0, mode
    # (with the traits the 6D tilts converge slowly with 2 deg/s of gyro bias, 6 -> 2.7 deg for A
    # from 10 to 50 s: the axes given give 4.77 deg here, the old axis 61 deg magnetometer-free)
    assert float(np.sqrt(np.mean(e ** 2))) < (5.1 if traits else 2.5), (mode, traits)
    # /diagnostics: where the axes came from
    axes = {dict(d.values)['axes'] for _, ds in stage.take_diagnostics() for d in ds
            if d.name == 'wimu constraint /a:/b:hinge'}
    assert cs.AXES_FROM_STILL_PARENT in axes and axes <= {'pending', cs.AXES_FROM_STILL_PARENT}, axes


def test_a_pendulum_whose_axes_are_refused_keeps_the_6d_heading_or_the_clean_field(monkeypatch):
    """Where A's axis cannot be taken either (here: every parent counts as turning), every 20 s
    span is refused: the first named, then one summary of both; magfree keeps the child's 6D heading (never NaN),
    combined the clean field's heading, causal and ``--smooth`` alike (smoothing used no
    magnetometer where the constraint had no estimate: 20-25 deg before)."""
    from wimu_ros.core import joint_axes
    monkeypatch.setattr(joint_axes, 'STILL_PARENT_TILT_DEG', 0.0)
    for mode, smooth in (('magfree', False), ('combined', False), ('combined', True)):
        stage, R_a, R_b, qa, qb, res = _pendulum_stage(mode, smooth)
        notes = stage.notes()
        spans = [n for n in notes if 'the joint axes' in n]  # the first span, then all in one summary
        assert len(spans) == 2 and spans[0].startswith(
            'warning: constraint /a:/b:hinge: the joint axes not estimated from 0.0-20.0 s: too little motion '
            'between 0.0 and 20.0 s (excitation 0.0'), notes
        assert spans[1].startswith('warning: constraint /a:/b:hinge: the joint axes refused for 2 spans, 0.0-42.0 s: '
                                   'too little motion: move both segments about different axes (2 spans, excitation 0.0')
        assert spans[1].endswith(' < 0.25); none estimated by the end'), spans
        rmse = float(np.sqrt(np.mean(sc.relative_error_deg(R_a, R_b, qa, qb)[1000:] ** 2)))
        if mode == 'magfree':
            np.testing.assert_array_equal(qb, res['/b']['quat6d'])
            assert any('no usable estimate of the heading offset' in n for n in notes), notes
            six_d = rmse
        else:  # the magnetometers' heading offset (a clean field) while the constraint has none:
            # VQF's 9D relative heading (the pendulum's 9D fused row: 7 deg), not the 6D one's
            assert rmse < (5.0 if not smooth else 10.0) and rmse < 0.5 * six_d, (smooth, rmse, six_d)


def test_combined_smoothing_takes_the_magnetometers_where_the_constraint_is_blind_for_long():
    """Elbow at rest 15..60 s (the constraint sees nothing): ``--smooth`` in combined mode bridges
    a blind spell from both sides only within ``fit_span`` of a constraint estimate; beyond, the
    clean magnetometers' offsets (VQF's offline 9D deltas), as the causal combined mode does."""
    ch = sc.make_chain('elbow', duration=75.0, seed=3, still=(15.0, 60.0))
    res = _stage_batches(ch, mag=True)
    fm = FusedMethod(preset='default')
    spec = f'/a:/b:elbow:{",".join(map(str, ch.axis_a))}:{",".join(map(str, ch.axis_b))}'
    stage = cs.OfflineConstraints([spec], ['/a', '/b'], 'combined', smooth=True,
                                  vqf=(fm.vqf_params, fm.gyro_sampling))
    out = _through_stage(stage, res)
    qa, qb = (np.concatenate(out[p]) for p in ('/a', '/b'))
    j = stage.corrector.joints['/b']
    tm, dm = (np.array(x) for x in zip(*j.mag_pairs))
    own = [e for e, src in zip(j.estimates, j.sources) if src == 'constraint']
    t_own = np.array([e[0] for e in own])
    t = 100.0 + ch.t
    far = np.min(np.abs(t[:, None] - t_own[None, :]), axis=1) > cs.Settings().fit_span
    assert far.sum() > 300  # the middle of the still span
    # there B is its offline 6D orientation turned by the magnetometers' offset at its stamp (and
    # the root's 9D heading: combined publishes the root in its north frame)
    off = {}
    for p in ('/a', '/b'):
        off[p] = dict(res[p])
        cs.offline_orientation(off[p], fm.vqf_params, fm.gyro_sampling, use_mag=True)
    got = Rotation.from_quat(qb[far]) * Rotation.from_quat(off['/b']['quat6d'][far]).inv()
    turn = got.as_rotvec()
    assert np.allclose(turn[:, :2], 0.0, atol=1e-9)
    want = cs._wrap(np.interp(t[far], tm, np.unwrap(dm)) + off['/a']['mag_delta'][far])
    assert np.max(np.abs(cs._wrap(turn[:, 2] - want))) < 1e-6
    rmse = float(np.sqrt(np.mean(sc.relative_error_deg(ch.R_a, ch.R_b, qa, qb)[SKIP:] ** 2)))
    assert rmse < 3.0


@lru_cache(maxsize=None)
def _bulk_case(kind: str, seed: int) -> dict[str, dict]:
    """Three sensors /a:/b:/c (the second joint's child from another recording) as ``wimu
    process`` batches: VQF 9D and 6D, stamps (ns), gyro, accel, mag, dt."""
    one, two = (sc.make_chain(kind, duration=24.0, rate_hz=50.0, seed=seed + k) for k in (0, 1))
    out = {}
    for p, g, a, m in (('/a', one.gyr_a, one.acc_a, one.mag_a), ('/b', one.gyr_b, one.acc_b, one.mag_b),
                       ('/c', two.gyr_b, two.acc_b, two.mag_b)):
        r = FusedMethod(preset='default').batch(a, m, g, 0.02)
        r.update(stamp=np.round((100.0 + one.t) * 1e9).astype(np.int64), gyro=g, accel=a, mag=m,
                 dt=np.full(len(one.t), 0.02))
        out[p] = r
    return out


def _same(a, b, path: str = '') -> None:
    """a and b equal, arrays bit for bit (NaN where NaN)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _same(a[k], b[k], f'{path}/{k}')
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), path
        for k, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f'{path}[{k}]')
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), path
    else:
        assert a == b or (a != a and b != b), (path, a, b)


@settings(max_examples=20, deadline=None)
@given(st.data())
def test_bulk_push_equals_the_push_loop(data):
    """``OfflineConstraints`` (``wimu process``) in bulk (``ChainCorrector.push_ordered``) gives
    what ``push`` row by row (the live node's calls) gives, bit for bit: every batch released,
    the diagnostics, the notes and the joints' state; over random batches and their order, a
    sensor starting late, gaps, the parent at half the rate, a child on stamps of its own, a repeated stamp, rows without a gyro, hinge and elbow chains of
    two and three, small queues, a start hold, estimated axes and combined mode."""
    kind = data.draw(st.sampled_from(['hinge', 'elbow']))
    base = _bulk_case(kind, data.draw(st.integers(0, 1)))
    three = data.draw(st.booleans())
    texts = ['/a:/b:' + kind + ('' if data.draw(st.integers(0, 4)) == 0 else
                                ':0,1,0:1,0,0' if kind == 'elbow' else ':0,0,1')]
    if three:
        texts.append('/b:/c:' + kind + (':0,1,0:1,0,0' if kind == 'elbow' else ':0,0,1'))
    prefixes = ['/a', '/b', '/c'] if three else ['/a', '/b']
    n = len(base['/a']['stamp'])
    res = {}
    for p in prefixes:
        keep = np.ones(n, bool)
        keep[:data.draw(st.integers(0, 300))] = False  # starts late
        if data.draw(st.booleans()):
            g0 = data.draw(st.integers(0, n - 1))
            keep[g0:g0 + data.draw(st.integers(1, 200))] = False  # a gap
        if p == '/a' and data.draw(st.integers(0, 2)) == 0:
            keep[1::2] = False  # the parent at half the rate
        r = {k: np.array(v[keep]) for k, v in base[p].items()}
        if p != '/a' and data.draw(st.integers(0, 2)) == 0:  # stamps of its own (the parent's slerped to them)
            r['stamp'] = r['stamp'] + data.draw(st.integers(1, 39)) * 1_000_000
        if data.draw(st.integers(0, 4)) == 0 and len(r['stamp']) > 2:
            k = data.draw(st.integers(1, len(r['stamp']) - 1))
            r['stamp'][k] = r['stamp'][k - 1]  # a repeated stamp
        if data.draw(st.integers(0, 4)) == 0 and len(r['stamp']):
            r['fallback'][data.draw(st.integers(0, len(r['stamp']) - 1))] = True  # no gyro there
        res[p] = r
    s = cs.Settings(window=2.0, hinge_window=1.0, period=0.5, min_window=0.5, fit_span=4.0, axis_time=6.0,
                    axis_delay=1.0, max_queue=data.draw(st.sampled_from([20, 60, 200])),
                    startup_hold=data.draw(st.sampled_from([0.0, 0.0, 2.0])))
    mode = data.draw(st.sampled_from(['magfree', 'magfree', 'magfree', 'combined']))
    rng = np.random.default_rng(data.draw(st.integers(0, 2 ** 32 - 1)))  # the batches and their order
    feeds, pos = [], {p: 0 for p in prefixes}
    while any(pos[p] < len(res[p]['stamp']) for p in prefixes):
        p = rng.choice([q for q in prefixes if pos[q] < len(res[q]['stamp'])])
        m = int(rng.integers(1, 250))
        feeds.append((p, {k: v[pos[p]:pos[p] + m] for k, v in res[p].items()}))
        pos[p] += m

    def run(bulk: bool) -> tuple:
        stage = cs.OfflineConstraints(texts, prefixes, mode, 50.0, settings=s, bulk=bulk)
        got = [(stage.feed(p, r), stage.take_diagnostics()) for p, r in feeds]
        got.append((stage.finish(), stage.take_diagnostics()))
        state = [(j.estimates, j.sources, j.delta, j.rate, j.t_ref, j.n_good, j.axis_a, j.axis_b,
                  dataclasses.asdict(j.status)) for j in stage.corrector.joints.values()]
        return got, stage.notes(), state

    _same(run(False), run(True))


def test_bulk_push_takes_the_rows_of_a_plain_chain_in_bulk(monkeypatch):
    """Magnetometer-free elbow with its axes, rows in order: after the first row of each sensor
    every row goes through the bulk form (``push`` is not called for them), and the output is
    the row-by-row one."""
    res = _bulk_case('elbow', 0)
    pushed = []
    real = cs.ChainCorrector.push
    monkeypatch.setattr(cs.ChainCorrector, 'push', lambda self, p, *a, **k: pushed.append(p) or real(self, p, *a, **k))
    outs = []
    for bulk in (True, False):
        pushed.clear()
        stage = cs.OfflineConstraints(['/a:/b:elbow:0,1,0:1,0,0'], ['/a', '/b'], 'magfree', 50.0, bulk=bulk)
        got = [stage.feed(p, {k: v[i:i + 100] for k, v in res[p].items()}) for i in range(0, 1200, 100)
               for p in ('/a', '/b')]
        outs.append((got, stage.finish(), stage.corrector.joints['/b'].estimates))
        n_pushed = len(pushed)
    assert n_pushed == 2400 and len(outs[0][2]) >= 20  # 24 s of stamps, one estimate a second
    _same(outs[0], outs[1])
    pushed.clear()
    stage = cs.OfflineConstraints(['/a:/b:elbow:0,1,0:1,0,0'], ['/a', '/b'], 'magfree', 50.0)
    for i in range(0, 1200, 100):
        for p in ('/a', '/b'):
            stage.feed(p, {k: v[i:i + 100] for k, v in res[p].items()})
    assert len(pushed) <= 2  # the first row of /a, then /b's first: bulk from there


def test_axes_refused_on_slow_motion_live_lines_first_then_every_period():
    """The slow 20 Hz motion of benchmarks/offline.py (every 20 s span refused), 12 minutes row by
    row through ``ChainCorrector.push`` as the live node pushes, ``axes_lines`` after each: one
    warning at the first refused span, then a summary at the first refusal at least
    AXES_SUMMARY_PERIOD s of stamps after the one last said (two here: the rule written out in the
    test), each counting every span refused by then; nothing for the spans between;
    ``diagnostics`` WARN all along after the first, its message the summary, never NaN."""
    from wimu_ros.core.calibration import shimmer_default
    from wimu_ros.core.simulate import simulate_session

    s = simulate_session('free', 720.0, 20.0, 2, gyro=True, seed=11)
    res = {}
    for p, (nid, r) in zip(('/a', '/b'), sorted(s.raw.items())):
        cal = shimmer_default(node_id=nid)
        a, g = cal.accel_si(r.accel.astype(float)), cal.gyro_si(r.gyro.astype(float))
        out = FusedMethod(preset='shimmer').batch(a, None, g, 0.05)
        out.update(stamp=np.round((100.0 + np.arange(len(a)) * 0.05) * 1e9).astype(np.int64), gyro=g, accel=a,
                   mag=None, dt=np.full(len(a), 0.05))
        res[p] = out
    corr = cs.ChainCorrector([cs.parse_spec('/a:/b:elbow')], rate_hz=20.0)
    said, levels, ends = [], [], []
    j = corr.joints['/b']
    for k in range(len(res['/a']['stamp'])):
        for p in ('/a', '/b'):
            n = j.refusals.count
            corr.push(p, *cs._row_args(res[p], k, float(res[p]['stamp'][k]) * 1e-9))
            if j.refusals.count != n:
                ends.append(j.refusals.t_end)  # every refused span's end
            for warn, line in cs.axes_lines(corr):
                said.append((warn, line, j.refusals.count, corr._now))
        if k % 200 == 0:
            levels.append(cs.diagnostics(corr)[0])
    assert not j.has_axes and j.refusals.count == len(ends) >= 25, j.refusals
    assert [w for w, *_ in said] == [True, True, True], said
    a, b = (x - j.t_origin for x in j.refusals.first[:2])  # (the first span: 20 s of pairs)
    assert said[0][1].startswith(f'constraint /a:/b:elbow: the joint axes not estimated from {a:.1f}-{b:.1f} s: too '
                                 f'little motion between {a:.1f} and {b:.1f} s (excitation ') and said[0][2] == 1
    assert abs(b - a - 20.0) < 0.1
    assert said[0][1].endswith('; trying again on the next 20 s (summarised every 300 s)')
    # the rule written out: a summary at the first refused span ending a period after the last said
    due, last = [1], ends[0]
    for k, e in enumerate(ends[1:], 2):
        if e - last >= cs.AXES_SUMMARY_PERIOD:
            due.append(k)
            last = e
    assert [n for _, _, n, _ in said] == due and len(due) == 3, (said, ends)
    for _, line, n, _ in said[1:]:
        assert line.startswith(f'constraint /a:/b:elbow: the joint axes refused for {n} spans, {a:.1f}-'
                               f'{ends[n - 1] - j.t_origin:.1f} s: too little motion: flex and pronate the elbow '
                               f'while moving the upper arm ({n} spans, excitation 0.'), line
    after = [d for d in levels if dict(d.values)['axes_refused_spans'] != '0']
    assert after and all(d.level == cs.WARN and d.message.startswith('no joint axes yet: refused for ')
                         and dict(d.values)['axes'] == 'pending' for d in after)
    assert all(math.isfinite(float(dict(d.values)['heading_offset_deg'])) for d in levels)


def test_no_field_check_says_once_after_the_learning_span_without_a_field():
    """Live combined mode: no magnetometer sample in the first mag_learn_time s of stamps ->
    True once (the node's WARN); a field in that span (even late in it) -> never."""
    c = cs.NoFieldCheck(3.0)
    said = [c.push(10.0 + 0.01 * k, False) for k in range(400)]
    assert said.index(True) == 300 and sum(said) == 1
    late = cs.NoFieldCheck(3.0)
    assert not any(late.push(10.0 + 0.01 * k, k == 250) for k in range(1000))
    assert cs.no_field_note('') == ('constraint mode combined: no field to combine with for / (no imu/mag): '
                                    "its joints' heading from the constraint alone, as magfree")


def test_axes_refusals_counted_by_the_estimators_reason_code_with_the_same_words():
    """AxesRefusals counts refused spans by the estimator's reason code (AxisEstimate.reason;
    the summary's words from core.joint_axes.refusal_words), not by its message with the span
    and the numbers stripped by a regex: the words are what that stripping gave (the old rule,
    written out here), and the summary line is exact."""
    import re
    from wimu_ros.core import joint_axes as ja

    def old_words(message):  # the rule this replaces
        m = re.sub(r' between -?[0-9.]+ and -?[0-9.]+ s', '', message)
        return re.sub(r'\s*\([^)]*\)', '', m).strip()

    rng = np.random.default_rng(2)
    n = 400
    still = np.zeros((n, 3))
    up = np.tile([0.0, 0.0, 9.81], (n, 1))
    ident = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    turning = rng.normal(0.0, 1.0, (n, 3))
    cases = [  # (estimate, code): each refusal the estimators give on such data
        (ja.estimate_hinge_axes(still[:5], still[:5], up[:5], up[:5], 100.0, t0=2.0), 'few_samples'),
        (ja.estimate_elbow_axes(still[:5], still[:5], up[:5], up[:5], 100.0, t0=2.0), 'few_samples'),
        (ja.estimate_hinge_axes(still, still, up, up, 100.0, t0=2.0), 'no_rotation'),
        (ja.estimate_elbow_axes(still, still, up, up, 100.0, ident, ident, t0=2.0), 'little_motion'),
        (ja.hinge_axes_still_parent(turning, Rotation.random(n, random_state=1).as_quat(), ident, t0=2.0),
         'parent_turns'),
        (ja.hinge_axes_still_parent(turning, ident, ident, t0=2.0), 'child_axes'),
    ]
    for est, code in cases:
        assert not est.ok and est.reason == code, (est.reason, est.message)
        assert ja.refusal_words(code, est.joint) == old_words(est.message), est.message
    assert set(ja.REFUSALS) >= {c for _, c in cases}
    # the words of the codes no data above gives, as the messages' own words
    assert ja.refusal_words('little_motion', 'hinge') == old_words(
        'too little motion between 0.0 and 20.0 s (excitation 0.05 < 0.25): move both segments about different axes')
    assert ja.refusal_words('misfit', 'elbow') == old_words(
        'the motion between 1.0 and 21.0 s does not fit a elbow joint (RMS residual 0.3 > 0.2)')
    assert ja.refusal_words('no_finite', 'hinge') == 'no finite estimate'
    r = cs.AxesRefusals()
    for t0, (est, code) in zip((2.0, 26.0, 50.0), (cases[3], cases[1], cases[3])):
        r.add(t0, t0 + 20.0, f'axes not estimated yet: {est.message}', est.excitation, est.reason,
              ja.refusal_words(est.reason, 'elbow'))
    r.add(74.0, 94.0, 'axis estimation failed: boom', None, 'failed', 'axis estimation failed: boom')
    assert r.summary(2.0) == ('refused for 4 spans, 0.0-92.0 s: too little motion: flex and pronate the elbow while '
                              'moving the upper arm (2 spans, excitation 0.00-0.00 < 0.25); too few samples (1 span, '
                              'excitation 0.00-0.00 < 0.25); axis estimation failed: boom (1 span)')
    assert r.first_line(2.0) == ('the joint axes not estimated from 0.0-20.0 s: ' + cases[3][0].message)
