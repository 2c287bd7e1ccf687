"""`wimu process --constraint`: a synthetic chain in a real bag, through the CLI."""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wimu_ros.bag import writer as wr
from wimu_ros.bag.reader import BagReader
from wimu_ros.core import twoseg as sc

T0 = 1_000_000_000_000  # ns: the recording starts at 1000 s
PA, PB = '/lab/thigh', '/lab/shank'


def write_chain_bag(path: Path, ch: sc.TwoSegmentData, prefixes=(PA, PB), gyro=(True, True), mag=True,
                    shift_ns=(0, 0)) -> None:
    """``shift_ns``: each sensor's stamps moved by this (stamps of its own)."""
    with wr.BagWriter(path) as bag:
        for k, t in enumerate(ch.t):
            for p, g, a, m, has_g, sh in zip(prefixes, (ch.gyr_a, ch.gyr_b), (ch.acc_a, ch.acc_b),
                                             (ch.mag_a, ch.mag_b), gyro, shift_ns):
                stamp = T0 + int(round(t * 1e9)) + sh
                frame = p.rsplit('/', 1)[-1]
                if mag:
                    bag.write(f'{p}/imu/mag', wr.MAG, stamp, wr.mag_msg(stamp, frame, m[k]))
                bag.write(f'{p}/imu/data_raw', wr.IMU, stamp,
                          wr.imu_msg(stamp, frame, a[k], g[k] if has_g else None))


def orientations(path: Path, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """(stamps ns, quaternions xyzw) of P/imu/data."""
    stamps, quats = [], []
    with BagReader(path) as bag:
        for _, _, _, m in bag.messages([f'{prefix}/imu/data']):
            stamps.append(wr.stamp_ns(m.header))
            o = m.orientation
            quats.append((o.x, o.y, o.z, o.w))
    return np.array(stamps), np.array(quats)


def wimu_process(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'process', *map(str, args)],
                          capture_output=True, text=True, timeout=300)


def rel_error(ch: sc.TwoSegmentData, out: Path) -> np.ndarray:
    sa, qa = orientations(out, PA)
    sb, qb = orientations(out, PB)
    assert len(sa) == len(sb) == len(ch.t)
    assert np.array_equal(sa, sb) and np.array_equal(sa, T0 + np.round(ch.t * 1e9).astype(np.int64))
    assert np.all(np.isfinite(qb))
    return sc.relative_error_deg(ch.R_a, ch.R_b, qa, qb)


COMMON = ('--method', 'fused', '--fused-preset', 'default', '--rate', '100', '--prefix', PA, '--prefix', PB)


@pytest.fixture(scope='module')
def disturbed(tmp_path_factory):
    """A hinge chain 40 s at 100 Hz, B's field turning by up to 60 deg."""
    d = tmp_path_factory.mktemp('chain')
    ch = sc.make_chain('hinge', duration=40.0, seed=1, disturb=math.radians(60.0),
                       axis_a=(0.2, 0.9, 0.3), axis_b=(-0.4, 0.8, 0.1))
    write_chain_bag(d / 'in.bag', ch)
    return ch, d


def test_process_hinge_constraint_against_9d(disturbed):
    ch, d = disturbed
    r9 = wimu_process(d / 'in.bag', d / 'out9.bag', *COMMON)
    assert r9.returncode == 0, r9.stderr
    e9 = rel_error(ch, d / 'out9.bag')
    spec = f'{PA}:{PB}:hinge:{",".join(map(str, ch.axis_a))}:{",".join(map(str, ch.axis_b))}'
    r = wimu_process(d / 'in.bag', d / 'out.bag', *COMMON, '--constraint', spec)
    assert r.returncode == 0, r.stderr
    e = rel_error(ch, d / 'out.bag')
    rmse = float(np.sqrt(np.mean(e[1000:] ** 2)))
    rmse9 = float(np.sqrt(np.mean(e9[1000:] ** 2)))
    assert rmse9 > 20.0 and rmse < 2.0, (rmse, rmse9)
    assert 'too little motion' not in r.stderr
    # the offline smoothing pass: at least as good, and better at the start
    rs = wimu_process(d / 'in.bag', d / 'outs.bag', *COMMON, '--constraint', spec, '--smooth')
    assert rs.returncode == 0, rs.stderr
    es = rel_error(ch, d / 'outs.bag')
    assert float(np.sqrt(np.mean(es[1000:] ** 2))) <= rmse + 0.2
    assert float(np.sqrt(np.mean(es[:1000] ** 2))) < float(np.sqrt(np.mean(e[:1000] ** 2)))


def test_process_elbow_chain_with_the_nominal_axes_and_a_still_span(tmp_path):
    ch = sc.make_chain('elbow', duration=50.0, seed=3, still=(20.0, 36.0), disturb=math.radians(50.0))
    write_chain_bag(tmp_path / 'in.bag', ch)
    r = wimu_process(tmp_path / 'in.bag', tmp_path / 'out.bag', *COMMON,
                     '--constraint', f'{PA}:{PB}:elbow:0,1,0:1,0,0')
    assert r.returncode == 0, r.stderr
    e = rel_error(ch, tmp_path / 'out.bag')
    assert float(np.sqrt(np.mean(e[1000:] ** 2))) < 3.0
    warn = [ln for ln in r.stderr.splitlines() if 'too little motion' in ln]
    spans = [tuple(float(x) for x in ln.split('between ')[1].split(' s')[0].split(' and ')) for ln in warn]
    assert any(a < 26.0 and b > 34.0 for a, b in spans), r.stderr
    assert all(ln.startswith(f'wimu process: warning: constraint {PA}:{PB}:elbow') for ln in warn)


@pytest.mark.parametrize('extra, words', [
    (('--constraint', f'{PA}:/lab/hip:hinge:0,0,1'), "unknown prefix '/lab/hip'"),
    (('--constraint', f'{PA}:{PB}:hinge:0,1'), "hinge axis '0,1' must be three finite numbers"),
    (('--constraint', f'{PA}:{PB}:elbow:0,1,0:a,b,c'), "pronation axis 'a,b,c'"),
    (('--constraint', f'{PA}:{PB}:knee'), "unknown joint kind 'knee'"),
])
def test_process_bad_constraints_exit_2_with_one_line(disturbed, tmp_path, extra, words):
    _, d = disturbed
    r = wimu_process(d / 'in.bag', tmp_path / 'out.bag', *COMMON, *extra)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('wimu process: --constraint ') and words in lines[0], r.stderr
    assert not (tmp_path / 'out.bag').exists()


def test_process_constraint_needs_fused_and_gyro(tmp_path):
    ch = sc.make_chain('hinge', duration=3.0, seed=2)
    write_chain_bag(tmp_path / 'in.bag', ch, gyro=(True, False))
    spec = f'{PA}:{PB}:hinge:0,0,1'
    r = wimu_process(tmp_path / 'in.bag', tmp_path / 'o1.bag', '--method', 'ecompass', '--prefix', PA,
                     '--prefix', PB, '--constraint', spec)
    assert r.returncode == 2 and r.stderr.strip() == ('wimu process: --constraint needs --method fused '
                                                      '(the gyroscope and VQF), not ecompass')
    r = wimu_process(tmp_path / 'in.bag', tmp_path / 'o2.bag', *COMMON, '--constraint', spec)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == (
        f"wimu process: --constraint '{spec}': sensor {PB} has no gyroscope "
        "(imu/data_raw angular_velocity_covariance[0] = -1)")


def test_evaluate_reports_the_confidence_and_elbow_angles_are_right(tmp_path):
    """The arm (upper_arm, forearm) as an elbow chain, at rest 20..34 s, the forearm's field
    turned by 50 deg: `wimu process --constraint` writes each joint estimate's status on
    /diagnostics, `wimu evaluate` summarises it; the elbow angles match the truth."""
    from wimu_ros.core import arm

    ua, fa = '/wimu/upper_arm', '/wimu/forearm'
    ch = sc.make_chain('elbow', duration=45.0, seed=3, still=(20.0, 34.0), disturb=math.radians(50.0),
                       carry_deg=0.0)
    src = tmp_path / 'in.bag'
    write_chain_bag(src, ch, prefixes=(ua, fa))
    truth = arm.joint_angles(ch.R_a, ch.R_b)
    ref = tmp_path / 'ref.bag'
    with wr.BagWriter(ref) as bag:
        for k, t in enumerate(ch.t):
            stamp = T0 + int(round(t * 1e9))
            bag.write('/reference/joint_states', wr.JOINT_STATE, stamp,
                      wr.joint_state_msg(stamp, arm.joint_names('right'), truth[k]))
    # one input bag with the sensors and the reference
    both = tmp_path / 'both.bag'
    with wr.BagWriter(both) as dst:
        for path in (src, ref):
            with BagReader(path) as b:
                for topic, msgtype, t, raw in b.raw_messages():
                    dst.write_raw(topic, msgtype, t, raw)
    out = tmp_path / 'out.bag'
    r = wimu_process(both, out, '--method', 'fused', '--fused-preset', 'default', '--rate', '100',
                     '--max-skew', '0.001', '--constraint', f'{ua}:{fa}:elbow:0,1,0:1,0,0')
    assert r.returncode == 0, r.stderr
    ev = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'evaluate', str(out), '--json', '-'],
                        capture_output=True, text=True, timeout=120)
    assert ev.returncode == 0, ev.stderr
    import json
    doc = json.loads(ev.stdout)
    conf = doc['constraint_confidence'][f'{ua}:{fa}:elbow']
    assert conf['count'] >= 40 and 0.1 < conf['warn_share'] < 0.6 and conf['min'] < 0.2 < conf['mean']
    assert any(a < 26.0 and b > 32.0 for a, b in conf['warn_spans']), conf['warn_spans']
    rmse = {d['name']: math.degrees(d['rmse']) for d in doc['dofs']}
    # all of it, with the first 2 s before the first estimate (the 6D frames' own headings)
    assert rmse['right_elbow_flexion'] < 4.0 and rmse['right_forearm_rotation'] < 4.0, rmse
    with BagReader(out) as b:
        js = np.array([m.position for _, _, _, m in b.messages(['/arm/joint_states'])])
    assert len(js) == len(ch.t)
    late = np.degrees(np.abs(js[1000:, 3:] - truth[1000:, 3:]))  # after 10 s, still span included
    assert np.sqrt(np.mean(late ** 2, axis=0)).max() < 1.5 and late.max() < 4.0
    text = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'evaluate', str(out)],
                          capture_output=True, text=True, timeout=120).stdout
    assert f'  {ua}:{fa}:elbow: mean ' in text and '% of' in text


def test_process_estimates_omitted_axes(tmp_path):
    """No axes in --constraint: core.joint_axes estimates them from the first 20 s of
    motion, and the constraint runs with them; the start is held until they and the heading
    are known, then given out turned by the heading estimated about each sample (before: the
    child in its own 6D heading until 22 s: 8-18 deg RMS per 5 s here; now 1.2-1.8)."""
    for kind, axes in (('hinge', ((0.2, 0.9, 0.3), (-0.4, 0.8, 0.1))), ('elbow', (None, None))):
        ch = sc.make_chain(kind, duration=50.0, seed=1, disturb=math.radians(60.0), axis_a=axes[0], axis_b=axes[1])
        write_chain_bag(tmp_path / f'{kind}.bag', ch)
        r = wimu_process(tmp_path / f'{kind}.bag', tmp_path / f'{kind}_out.bag', *COMMON,
                         '--constraint', f'{PA}:{PB}:{kind}')
        assert r.returncode == 0, r.stderr
        assert f'wimu process: constraint {PA}:{PB}:{kind}: axes estimated: A [' in r.stderr
        assert "start hold: " in r.stderr and "held until the joints' headings were established" in r.stderr
        e = rel_error(ch, tmp_path / f'{kind}_out.bag')
        assert float(np.sqrt(np.mean(e[1000:] ** 2))) < 2.5, kind
        assert float(np.sqrt(np.mean(e[1000:2200] ** 2))) < 3.0, kind  # before the axes were known
