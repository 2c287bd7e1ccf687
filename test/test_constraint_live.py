"""The orientation node's joint constraint over real DDS equals `wimu process` (1e-9 rad)."""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from wimu_ros.bag import writer as wr
from wimu_ros.bag.processor import ESTIMATED_AXES_HOLD, ProcessOptions, process
from wimu_ros.bag.reader import BagReader
from wimu_ros.core import twoseg as sc

from conftest import wait_recorded
from test_constraint_process import orientations, write_chain_bag

UA, FA = '/wimu/upper_arm', '/wimu/forearm'
REPO = Path(__file__).resolve().parent.parent
NODE_PARAMS = ['method:=fused', 'fused_preset:=default', 'rate_hz:=100.0']


def start(args, env):
    return subprocess.Popen([sys.executable, '-m', *args], env=env, cwd=str(REPO),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop_all(procs):
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.communicate()


def joint_series(path: Path) -> dict[int, np.ndarray]:
    with BagReader(path) as bag:
        return {wr.stamp_ns(m.header): np.asarray(m.position)
                for _, _, _, m in bag.messages(['/arm/joint_states'])}


@pytest.mark.parametrize('case', ['nominal', 'hold', 'estimated_axes'])
def test_live_elbow_constraint_equals_offline(tmp_path, ros_env, case):
    """An elbow chain 16 s at 100 Hz (forearm field turned by up to 50 deg) played into
    the orientation node (``constraint: elbow``) and the joint_angles node, recorded;
    the same bag through ``wimu process --constraint``: the same forearm orientations
    and joint angles at every stamp the node published. ``hold``: the chain still for its
    first 3 s, the orientation node holding the start until the heading is established
    (``constraint_hold``) and the joint_angles node capturing a posture then
    (``reference_window``), as ``wimu process --reference-window`` does.
    ``estimated_axes``: 30 s, the axes omitted: estimated from the first 20 s on the node's
    worker thread, in effect 2 s of stamps later in both; ``wimu process`` then holds the
    start until the axes and the heading are known (its default with axes to estimate), the
    node with ``constraint_hold`` the same."""
    hold = case == 'hold'
    duration = 30.0 if case == 'estimated_axes' else 16.0
    ch = sc.make_chain('elbow', duration=duration, seed=11, disturb=math.radians(50.0),
                       still=(0.0, 3.0) if hold else None)
    src = tmp_path / 'in.bag'
    write_chain_bag(src, ch, prefixes=(UA, FA))
    rec_path = tmp_path / 'live.bag'
    extra = (['constraint_hold:=60.0'] if hold else [f'constraint_hold:={ESTIMATED_AXES_HOLD}']
             if case == 'estimated_axes' else [])  # (wimu process's default hold with axes to estimate)
    elbow = ['constraints:=["/wimu/upper_arm:/wimu/forearm:elbow"]' if case == 'estimated_axes'
             else 'constraint:=elbow']
    joint = ['method:=fused', 'max_skew:=0.001'] + (['reference_window:=[0.5, 2.5]'] if hold else [])
    nodes = [start(['wimu_ros.nodes.orientation', '--ros-args', *sum((['-p', a] for a in NODE_PARAMS
                                                                      + elbow + extra), [])],
                   ros_env),
             start(['wimu_ros.nodes.joint_angles', '--ros-args', *sum((['-p', a] for a in joint), [])], ros_env)]
    rec = start(['wimu_ros.cli', 'record', str(rec_path), '--topics', '/wimu/*/imu/data', '/arm/joint_states',
                 '/diagnostics'], ros_env)
    try:
        wanted = {'/arm/joint_states', f'{UA}/imu/data', f'{FA}/imu/data', '/diagnostics'}
        deadline = time.monotonic() + 60
        while wanted and time.monotonic() < deadline:
            line = rec.stderr.readline()
            assert line, 'recorder ended early'
            if line.startswith('recording /'):
                wanted.discard(line.split()[1])
        assert not wanted, wanted
        play = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'play', str(src), '--rate', '2',
                               # the played topics' one subscriber: the orientation node
                               '--topics', '/wimu/*', '--wait-for-subscribers', '120', '--min-subscribers', '1'],
                              env=ros_env, capture_output=True, text=True, timeout=180)
        assert play.returncode == 0, play.stderr
        # every output the asserts below need, then nothing more (a loaded machine works
        # through a backlog after the play ended; diagnostics go on at 1 Hz meanwhile)
        least = len(ch.t) - 5
        wait_recorded(rec_path, {f'{UA}/imu/data': least, f'{FA}/imu/data': least, '/arm/joint_states': least},
                      quiet=5.0, alive=lambda: rec.poll() is None)   # (2 s: one stall ended it early)
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=60)
    finally:
        stop_all(nodes + [rec])
    spec = f'{UA}:{FA}:elbow' + ('' if case == 'estimated_axes' else ':0.0,1.0,0.0:1.0,0.0,0.0')
    offline = tmp_path / 'offline.bag'
    report = process(src, offline, ProcessOptions(method='fused', fused_preset='default', rate_hz=100.0,
                                                  max_skew=0.001, constraints=[spec],
                                                  reference_window=(0.5, 2.5) if hold else (0.0, 0.0)))
    assert (case != 'nominal') == any('start hold' in n and 'established' in n for n in report.notes), report.notes
    assert hold == any(n.startswith('mounting upper_arm') for n in report.notes), report.notes
    n = len(ch.t)
    late = 1_024_000_000_000  # ns: 24 s into the bag (it starts at 1000 s)
    for prefix in (UA, FA):
        sl, ql = orientations(rec_path, prefix)
        so, qo = orientations(offline, prefix)
        assert len(so) == n
        if case == 'estimated_axes':
            # the 22 s held come out in one burst of 2 x 2200 samples, more than a publisher's and
            # a subscription's history keep (QoS depth 1000): of the start only some reach the
            # recorder live (all of them idle, about 2000 of 3000 beside a CPU hog); every one
            # after the burst does, and each equals the offline one
            at = np.searchsorted(so, sl)
            assert np.array_equal(so[at], sl) and set(so[so >= late].tolist()) <= set(sl.tolist())
            np.testing.assert_allclose(ql, qo[at], atol=1e-9, rtol=0)
            continue
        # the node holds back only the samples the other sensor has not passed yet
        assert n - 5 <= len(sl) <= n and np.array_equal(sl, so[:len(sl)])
        np.testing.assert_allclose(ql, qo[:len(sl)], atol=1e-9, rtol=0)
    live, est = joint_series(rec_path), joint_series(offline)
    if case == 'estimated_axes':  # (the joint_angles node got only part of the burst, as above)
        assert len([t for t in est if t >= late]) > 500 and {t for t in est if t >= late} <= set(live)
        assert set(live) <= set(est)
    else:
        assert len(live) >= n - 5 and set(live) <= set(est)
    for t in live:
        np.testing.assert_allclose(live[t], est[t], atol=1e-9, rtol=0)
    # the forearm is right in the upper arm's heading frame (the truth)
    _, qa = orientations(offline, UA)
    _, qb = orientations(offline, FA)
    e = sc.relative_error_deg(ch.R_a, ch.R_b, qa, qb)
    assert float(np.sqrt(np.mean(e[1000:] ** 2))) < 3.0  # (estimated axes: the start held until they are known)
    # /diagnostics: the joint's status, OK with its confidence by the end
    with BagReader(rec_path) as bag:
        st = [s for _, _, _, m in bag.messages(['/diagnostics']) for s in m.status
              if s.name == f'wimu constraint {UA}:{FA}:elbow']
    assert len(st) >= 5
    last = st[-1]
    values = {kv.key: kv.value for kv in last.values}
    assert last.level == 0 and float(values['confidence']) > 0.5 and values['source'] == 'constraint'
    assert all(math.isfinite(float(values[k])) for k in ('confidence', 'heading_offset_deg'))


def test_node_refuses_bad_constraints_with_one_line(ros_env):
    cases = [
        (['method:=fused', 'constraints:=["/wimu/upper_arm:/wimu/hand:hinge"]'],
         "parameter 'constraints' '/wimu/upper_arm:/wimu/hand:hinge': unknown prefix '/wimu/hand'"),
        (['method:=fused', 'constraints:=["/wimu/upper_arm:/wimu/forearm:hinge:1,0"]'],
         "hinge axis '1,0' must be three finite numbers"),
        (['method:=ecompass', 'constraint:=elbow'], "parameter 'constraint' needs 'method' fused"),
    ]
    for params, words in cases:
        p = subprocess.run([sys.executable, '-m', 'wimu_ros.nodes.orientation', '--ros-args',
                            *sum((['-p', a] for a in params), [])],
                           env=ros_env, cwd=str(REPO), capture_output=True, text=True, timeout=60)
        assert p.returncode == 2, (params, p.stderr)
        lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
        assert len(lines) == 1 and words in lines[0], p.stderr
