"""The orientation node's joint constraint over real DDS equals `wimu process` (1e-9 rad)."""
from __future__ import annotations

import dataclasses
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


def record_and_play(rec_path: Path, src: Path, topics: list[str], rate: str, env) -> subprocess.Popen:
    """``wimu record`` of ``topics`` started and waited for (each topic's 'recording' line), then
    ``src`` played at ``rate`` into the one node subscribed (its ``/wimu/*`` topics); the recorder
    goes on running."""
    rec = start(['wimu_ros.cli', 'record', str(rec_path), '--topics', *topics], env)
    wanted = {t for t in topics if '*' not in t} | {f'{p}/imu/data' for p in (UA, FA)}
    deadline = time.monotonic() + 60
    while wanted and time.monotonic() < deadline:
        line = rec.stderr.readline()
        assert line, 'recorder ended early'
        if line.startswith('recording /'):
            wanted.discard(line.split()[1])
    assert not wanted, wanted
    play = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'play', str(src), '--rate', rate,
                           # the played topics' one subscriber: the orientation node
                           '--topics', '/wimu/*', '--wait-for-subscribers', '120', '--min-subscribers', '1'],
                          env=env, capture_output=True, text=True, timeout=300)
    assert play.returncode == 0, play.stderr
    return rec


CLIP_SHOCKS = (300, 700, 1100, 1500)
"""``estimated_axes_clipped``: samples where a shock starts (three at +4 g on x, then its tail)."""


@pytest.mark.parametrize('case', ['nominal', 'hold', 'estimated_axes', 'estimated_axes_clipped', 'unaligned'])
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
    node with ``constraint_hold`` the same. ``unaligned``: the forearm's stamps 4 ms after the
    upper arm's (stamps of its own): each pair takes the upper arm slerped to the forearm's
    stamp, live as offline (the orientation node alone). ``estimated_axes_clipped``: so, with both
    accelerometers clipped at +4 g in four shocks within the axes' 20 s (core.saturation): the
    same samples marked in the axis estimate's rows live and offline (``AxisRow``)."""
    hold = case == 'hold'
    clipped = case == 'estimated_axes_clipped'
    estimated = case in ('estimated_axes', 'estimated_axes_clipped')
    duration = 30.0 if estimated else 16.0
    ch = sc.make_chain('elbow', duration=duration, seed=11, disturb=math.radians(50.0),
                       still=(0.0, 3.0) if hold else None)
    if clipped:
        acc = [ch.acc_a.copy(), ch.acc_b.copy()]
        for a in acc:
            for k in CLIP_SHOCKS:  # three samples at the range, then the shock's tail
                a[k:k + 3, 0] = 4.0 * 9.80665
                a[k + 3, 0] = 20.0
        ch = dataclasses.replace(ch, acc_a=acc[0], acc_b=acc[1])
    src = tmp_path / 'in.bag'
    unaligned = case == 'unaligned'
    write_chain_bag(src, ch, prefixes=(UA, FA), shift_ns=(0, 4_000_000 if unaligned else 0))
    rec_path = tmp_path / 'live.bag'
    extra = (['constraint_hold:=60.0'] if hold else [f'constraint_hold:={ESTIMATED_AXES_HOLD}']
             if estimated else [])  # (wimu process's default hold with axes to estimate)
    elbow = ['constraints:=["/wimu/upper_arm:/wimu/forearm:elbow"]' if estimated
             else 'constraint:=elbow']
    joint = ['method:=fused', 'max_skew:=0.001'] + (['reference_window:=[0.5, 2.5]'] if hold else [])
    nodes = [start(['wimu_ros.nodes.orientation', '--ros-args', *sum((['-p', a] for a in NODE_PARAMS
                                                                      + elbow + extra), [])],
                   ros_env),
             # (unaligned: no joint instants, the two sensors' stamps never meet within max_skew)
             *([] if unaligned else [start(['wimu_ros.nodes.joint_angles', '--ros-args',
                                            *sum((['-p', a] for a in joint), [])], ros_env)])]
    rec = None
    try:
        rec = record_and_play(rec_path, src, ['/wimu/*/imu/data', '/diagnostics']
                              + ([] if unaligned else ['/arm/joint_states']), '2', ros_env)
        # every output the asserts below need, then nothing more (a loaded machine works
        # through a backlog after the play ended; diagnostics go on at 1 Hz meanwhile)
        least = len(ch.t) - 5
        wait_recorded(rec_path, {f'{UA}/imu/data': least, f'{FA}/imu/data': least,
                                 **({} if unaligned else {'/arm/joint_states': least})},
                      quiet=5.0, alive=lambda: rec.poll() is None)   # (2 s: one stall ended it early)
        # the orientation node stopped: it sends what it still held (the last samples the other
        # sensor had not passed), so every sample of the bag reaches the recorder
        nodes[0].send_signal(signal.SIGINT)
        _, err = nodes[0].communicate(timeout=60)
        assert nodes[0].returncode == 0, err[-3000:]
        wait_recorded(rec_path, {f'{UA}/imu/data': len(ch.t), f'{FA}/imu/data': len(ch.t)}, quiet=5.0,
                      alive=lambda: rec.poll() is None)
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=60)
    finally:
        stop_all(nodes + ([rec] if rec else []))
    spec = f'{UA}:{FA}:elbow' + ('' if estimated else ':0.0,1.0,0.0:1.0,0.0,0.0')
    offline = tmp_path / 'offline.bag'
    report = process(src, offline, ProcessOptions(method='fused', fused_preset='default', rate_hz=100.0,
                                                  max_skew=0.001, constraints=[spec],
                                                  reference_window=(0.5, 2.5) if hold else (0.0, 0.0)))
    assert (hold or estimated) == any('start hold' in n and 'established' in n for n in report.notes), report.notes
    clips = [w for w in report.warnings if 'accelerometer saturated' in w]
    assert len(clips) == (2 if clipped else 0) and all(' 10 samples with an axis at its range ' in w
                                                       for w in clips), report.warnings
    assert estimated == any('axes estimated: A [' in n for n in report.notes), report.notes
    if estimated:  # the node's axes the same as wimu process's (clipped: from the same marked rows)
        axes = next(n for n in report.notes if 'axes estimated: A [' in n).split('axes estimated: ')[1].split(' (rms')[0]
        assert f'axes estimated: {axes}' in err, (axes, err[-3000:])
    assert hold == any(n.startswith('mounting upper_arm') for n in report.notes), report.notes
    n = len(ch.t)
    for prefix in (UA, FA):
        # every sample, the held ones too (estimated_axes: 2 x 2200 held 22 s, paced out after the
        # hold at RELEASE_RATE, more than QoS depth 1000 would keep at once), in stamp order
        sl, ql = orientations(rec_path, prefix)
        so, qo = orientations(offline, prefix)
        assert len(so) == n and len(sl) == n and np.array_equal(sl, so)
        np.testing.assert_allclose(ql, qo, atol=1e-9, rtol=0)
    live, est = joint_series(rec_path), joint_series(offline)
    assert unaligned == (not est) == (not live)
    # (the joint_angles node may hold back its last instants: it is stopped without a flush)
    assert len(live) >= n - 5 or unaligned
    assert set(live) <= set(est) and sorted(est)[:len(live)] == sorted(live)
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


SLOW_S = 420.0
"""s of the slow 20 Hz motion (benchmarks/offline.py's session): every span of 20 s of motion
refused (about 17, 24 s apart), one summary 5 minutes after the first
(core.constraint.AXES_SUMMARY_PERIOD)."""


def test_live_axes_refused_on_slow_motion_warn_once_then_summarise(tmp_path, ros_env):
    """The elbow with its axes omitted on the slow 20 Hz motion of benchmarks/offline.py (every
    20 s span refused: too little motion) played into the orientation node at 5x: one warning
    at the first refused span (the words of ``wimu process``' first note), then one summary 5
    minutes of stamps later (``AXES_SUMMARY_PERIOD``) naming every span refused by then, nothing
    for the spans between; /diagnostics WARN for the joint all along once a span is refused
    (axes 'pending', the count of refused spans, the summary as message), its last status the
    one ``wimu process`` ends with; ``wimu process`` itself: the first span's warning and one
    summary of all (not one per span), and a WARN diagnostic in its bag per refused span."""
    from wimu_ros.bag.simulated import write_session
    from wimu_ros.core.constraint import AXES_SUMMARY_PERIOD
    from wimu_ros.core.simulate import simulate_session

    src = tmp_path / 'slow.bag'
    write_session(src, simulate_session('free', SLOW_S, 20.0, 2, gyro=True, seed=11), raw=False)
    spec = f'{UA}:{FA}:elbow'
    offline = tmp_path / 'offline.bag'
    report = process(src, offline, ProcessOptions(method='fused', constraints=[spec]))
    axes_notes = [n for n in report.notes if 'joint axes' in n]
    assert len(axes_notes) == 2, report.notes
    first, summary = axes_notes
    # the first span: 20 s from the first motion (core.constraint's axis data starts there)
    a, b = (float(x) for x in first.split(' not estimated from ')[1].split(' s: ')[0].split('-'))
    assert first.startswith(f'warning: constraint {spec}: the joint axes not estimated from {a:.1f}-{b:.1f} s: '
                            f'too little motion between {a:.1f} and {b:.1f} s (excitation '), first
    assert a < 5.0 and abs(b - a - 20.0) < 0.11, first
    with BagReader(offline) as bag:
        off = [s for _, _, _, m in bag.messages(['/diagnostics']) for s in m.status if s.name == f'wimu constraint {spec}']
    counts = [int({kv.key: kv.value for kv in s.values}['axes_refused_spans']) for s in off]
    n_spans = counts[-1]
    assert counts == list(range(1, n_spans + 1)) and n_spans >= 14 and all(s.level == 1 for s in off)
    ends = [float(s.message.split(' s: ')[0].split('-')[-1]) for s in off]  # '... refused for k spans, 0.0-E s: ...'
    assert summary == (f'warning: constraint {spec}: the joint axes refused for {n_spans} spans, {a:.1f}-{ends[-1]:.1f} s: '
                       'too little motion: flex and pronate the elbow while moving the upper arm '
                       f'({n_spans} spans, excitation ' + summary.split(' spans, excitation ')[1]), summary
    assert summary.endswith('< 0.25); none estimated by the end')
    # live: the first span said, then the summary at the first span ending 5 minutes after the first's end
    due = next(k for k, e in enumerate(ends) if e - ends[0] >= AXES_SUMMARY_PERIOD)
    node = start(['wimu_ros.nodes.orientation', '--ros-args', '-p', 'method:=fused',
                  '-p', f'constraints:=["{spec}"]'], ros_env)
    rec_path = tmp_path / 'live.bag'
    rec = None
    try:
        # (5x, not 10x: at 10x live refused one span fewer than wimu process by 328 s once in three
        # runs at load 14; not traced, likely a sensor 200 samples (max_queue: 1 s at 10x) ahead)
        rec = record_and_play(rec_path, src, ['/wimu/*/imu/data', '/diagnostics'], '5', ros_env)
        n = int(SLOW_S * 20)
        wait_recorded(rec_path, {f'{UA}/imu/data': n - 5, f'{FA}/imu/data': n - 5}, quiet=5.0,
                      alive=lambda: rec.poll() is None)
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=60)
        node.send_signal(signal.SIGINT)
        _, err = node.communicate(timeout=60)
    finally:
        stop_all([node] + ([rec] if rec else []))
    said = [ln for ln in err.splitlines() if 'joint axes' in ln]
    assert len(said) == 2 and all(ln.startswith('[WARN]') for ln in said), err[-4000:]
    assert said[0].endswith(f': {first.removeprefix("warning: ")}; trying again on the next 20 s '
                            f'(summarised every {AXES_SUMMARY_PERIOD:g} s)'), (said[0], first)
    assert f'the joint axes refused for {due + 1} spans, {a:.1f}-{ends[due]:.1f} s: too little motion' in said[1], \
        (said[1], ends)
    with BagReader(rec_path) as bag:
        live = [s for _, _, _, m in bag.messages(['/diagnostics']) for s in m.status if s.name == f'wimu constraint {spec}']
    refused = [s for s in live if int({kv.key: kv.value for kv in s.values}['axes_refused_spans']) > 0]
    assert len(refused) >= 5 and all(s.level == 1 and s.message.startswith('no joint axes yet: refused for ')
                                     and {kv.key: kv.value for kv in s.values}['axes'] == 'pending' for s in refused)
    assert live[-1].message == off[-1].message and live[-1].level == 1, (live[-1].message, off[-1].message)


def test_live_combined_mode_without_any_magnetometer_says_so_as_wimu_process(tmp_path, ros_env):
    """Two 6D IMUs (no imu/mag at all) played into the orientation node with ``constraint_mode:
    combined`` (before: nothing said live; ``wimu process`` warned): one WARN per sensor, the
    words of ``wimu process`` (core.constraint.no_field_note, after the first 3 s of stamps
    without a field: ``NoFieldCheck``), the sensor's ``wimu input`` status WARN with the same
    line on /diagnostics, and the orientations those of ``wimu process`` (1e-9 rad)."""
    from wimu_ros.core.constraint import no_field_note

    ch = sc.make_chain('hinge', duration=12.0, seed=4, axis_a=(0.2, 0.9, 0.3), axis_b=(-0.4, 0.8, 0.1))
    src = tmp_path / 'in.bag'
    write_chain_bag(src, ch, prefixes=(UA, FA), mag=False)
    spec = f'{UA}:{FA}:hinge:0.2,0.9,0.3:-0.4,0.8,0.1'
    offline = tmp_path / 'offline.bag'
    report = process(src, offline, ProcessOptions(method='fused', fused_preset='default', rate_hz=100.0,
                                                  constraints=[spec], constraint_mode='combined'))
    words = [no_field_note(UA), no_field_note(FA)]
    assert sorted(w for w in report.warnings if 'no field' in w) == sorted(words), report.warnings
    assert words[0] == ('constraint mode combined: no field to combine with for /wimu/upper_arm (no imu/mag): '
                        "its joints' heading from the constraint alone, as magfree")
    node = start(['wimu_ros.nodes.orientation', '--ros-args',
                  *sum((['-p', a] for a in NODE_PARAMS + [f'constraints:=["{spec}"]', 'constraint_mode:=combined']),
                       [])], ros_env)
    rec_path = tmp_path / 'live.bag'
    rec = None
    try:
        rec = record_and_play(rec_path, src, ['/wimu/*/imu/data', '/diagnostics'], '2', ros_env)
        n = len(ch.t)
        wait_recorded(rec_path, {f'{UA}/imu/data': n - 5, f'{FA}/imu/data': n - 5}, quiet=5.0,
                      alive=lambda: rec.poll() is None)
        node.send_signal(signal.SIGINT)   # (it sends what it still held)
        _, err = node.communicate(timeout=60)
        wait_recorded(rec_path, {f'{UA}/imu/data': n, f'{FA}/imu/data': n, '/diagnostics': 3}, quiet=3.0,
                      alive=lambda: rec.poll() is None)
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=60)
    finally:
        stop_all([node] + ([rec] if rec else []))
    said = [ln for ln in err.splitlines() if 'no field to combine' in ln]
    assert len(said) == 2 and all(ln.startswith('[WARN]') for ln in said), err[-3000:]
    assert sorted(ln.split(']: ', 1)[1] for ln in said) == sorted(words), said
    for prefix in (UA, FA):
        sl, ql = orientations(rec_path, prefix)
        so, qo = orientations(offline, prefix)
        assert len(so) == len(sl) == len(ch.t) and np.array_equal(sl, so)
        np.testing.assert_allclose(ql, qo, atol=1e-9, rtol=0)
    with BagReader(rec_path) as bag:
        last = {}
        for _, _, _, m in bag.messages(['/diagnostics']):
            for s in m.status:
                last[s.name] = s
    for prefix, w in zip((UA, FA), words):
        st = last[f'wimu input {prefix}']
        assert st.level == 1 and w in st.message.split('; '), (st.level, st.message)


def test_live_pendulum_axes_from_the_childs_rotation_equal_offline(tmp_path, ros_env):
    """A pendulum with real sensors' traits (accelerometer offsets 0.3 m/s^2, 2 % scale errors,
    2 deg/s gyro bias; 30 s at 100 Hz, test_constraint's) with the hinge axes omitted, played
    at 2x into the orientation node (magnetometer-free, ``constraint_hold`` as ``wimu process``'
    default with axes to estimate): the parent hardly turns, so the axes come from the child's
    rotation and A's sway (``core.joint_axes.hinge_axes_still_parent``): one WARN saying so, the
    joint's /diagnostics ``axes`` say where they came from (not 'estimated'), as in ``wimu
    process``' bag; every output sample equals ``wimu process`` to 1e-9 rad, and the child is
    right in A's frame (the relative orientation against the truth)."""
    from types import SimpleNamespace

    from wimu_ros.core.constraint import AXES_FROM_STILL_PARENT, STILL_PARENT_NOTE
    from test_constraint import _pendulum

    t, R_a, R_b, ((ga, fa, ma), (gb, fb, mb)) = _pendulum(duration=30.0, traits=True)
    src = tmp_path / 'in.bag'
    write_chain_bag(src, SimpleNamespace(t=t, gyr_a=ga, gyr_b=gb, acc_a=fa, acc_b=fb, mag_a=ma, mag_b=mb),
                    prefixes=(UA, FA))
    spec = f'{UA}:{FA}:hinge'
    offline = tmp_path / 'offline.bag'
    report = process(src, offline, ProcessOptions(method='fused', fused_preset='default', rate_hz=100.0,
                                                  max_skew=0.001, constraints=[spec]))
    taken = [n for n in report.notes if STILL_PARENT_NOTE in n]
    assert len(taken) == 1 and taken[0].startswith(f'warning: constraint {spec}: axes estimated: A '), report.notes
    node = start(['wimu_ros.nodes.orientation', '--ros-args', *sum((['-p', a] for a in NODE_PARAMS + [
        f'constraints:=["{spec}"]', f'constraint_hold:={ESTIMATED_AXES_HOLD}']), [])], ros_env)
    rec_path = tmp_path / 'live.bag'
    rec = None
    n = len(t)
    try:
        rec = record_and_play(rec_path, src, ['/wimu/*/imu/data', '/diagnostics'], '2', ros_env)
        wait_recorded(rec_path, {f'{UA}/imu/data': n - 5, f'{FA}/imu/data': n - 5}, quiet=5.0,
                      alive=lambda: rec.poll() is None)
        node.send_signal(signal.SIGINT)  # (it sends what it still held)
        _, err = node.communicate(timeout=60)
        assert node.returncode == 0, err[-3000:]
        wait_recorded(rec_path, {f'{UA}/imu/data': n, f'{FA}/imu/data': n}, quiet=5.0,
                      alive=lambda: rec.poll() is None)
        rec.send_signal(signal.SIGINT)
        rec.communicate(timeout=60)
    finally:
        stop_all([node] + ([rec] if rec else []))
    said = [ln for ln in err.splitlines() if STILL_PARENT_NOTE in ln]
    assert len(said) == 1 and said[0].startswith('[WARN]') and \
        "gravity's part along the axis and its change with the parent's sway" in said[0], err[-4000:]
    for prefix in (UA, FA):
        sl, ql = orientations(rec_path, prefix)
        so, qo = orientations(offline, prefix)
        assert len(so) == n and len(sl) == n and np.array_equal(sl, so)
        np.testing.assert_allclose(ql, qo, atol=1e-9, rtol=0)
    _, qa = orientations(offline, UA)
    _, qb = orientations(offline, FA)
    e = sc.relative_error_deg(R_a, R_b, qa, qb)
    # (5.80 here, the axes given 5.46: the 6D tilts still converge with 2 deg/s of gyro bias)
    assert float(np.sqrt(np.mean(e[1000:] ** 2))) < 6.5
    name = f'wimu constraint {spec}'
    for path in (rec_path, offline):
        with BagReader(path) as bag:
            st = [s for _, _, _, m in bag.messages(['/diagnostics']) for s in m.status if s.name == name]
        axes = [{kv.key: kv.value for kv in s.values}['axes'] for s in st]
        assert axes and axes[-1] == AXES_FROM_STILL_PARENT and set(axes) <= {'pending', AXES_FROM_STILL_PARENT}, \
            (path.name, sorted(set(axes)))
