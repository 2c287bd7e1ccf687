#!/usr/bin/env python3
"""Joint-constraint heading (core.constraint): accuracy table and live CPU.

Accuracy: synthetic two-segment chains with known truth (core.twoseg.make_chain: a
hinge with oblique axes, an elbow with a 10 deg carrying angle; 100 Hz, fast
random motion, gyro bias 0.5 deg/s) in three fields: ``clean``; ``turned``:
B's field turns by up to 60 deg about the vertical (steel that keeps norm and
dip, the worst case for a magnetometer); ``steel``: a field of 0.6 x the
earth's added at B from 10 s on (norm and dip change). Rows: ``9D fused``
(VQF with magnetometer per sensor, today's ``--method fused``), ``constraint``
(6D per sensor + the joint, causal as the live node), ``combined`` (the
magnetometer where clean and the constraint is blind), ``smoothed`` (offline,
the whole recording). Figure: RMSE and max of the relative orientation of B
to A (deg) after 10 s, over ``--seeds`` seeds.

Simulated arm: the package's own simulator (core.simulate; fast free motion at
100 Hz with gyro; clean or disturbed field; rigid or 2 deg soft tissue)
through ``wimu process``: elbow flexion and forearm rotation RMSE (deg) after
10 s and after 30 s, for 9D fused, the elbow constraint with the nominal axes
(magfree, combined, smoothed) and with the axes estimated (core.joint_axes,
first 20 s).

Held-out-like hinge chains (``CONDITIONS``; what the real recordings of issue 17 have,
made synthetically since those are not here): the truth on a 1 kHz grid, sampled at
50-400 Hz with 10 % jitter of the intervals, gaps (both sensors, one sensor), a still
span, 10 minutes, 3 and 6 deg RMS soft tissue (scored against the segments), 3 deg RMS
play of the hinge about a second axis, a pendulum in a clean field, a chain /a:/b, /b:/c;
written as a REP 145 bag and run through ``wimu process --constraint`` (rate measured
from the stamps), beside 9D VQF per sensor and ``qmt.headingCorrection`` (the published
method, test-only oracle) on the same VQF 6D quaternions. Rows ``combined``: ours with
``--constraint-mode combined``; rows ``start posture known``: every column scored with the
relative orientation's error over the first second removed (``Condition.start_known``).

Live CPU: the orientation node as its own process, fed a 2 x 100 Hz chain bag
by ``wimu play`` in real time over DDS, ``method: fused`` without and with
``constraint: elbow``; CPU seconds of the node (utime + stime) over the play,
as percent of one core. Also the in-process cost per sample of the core.
Goal (reported, not asserted): constraint CPU <= 2 x fused CPU.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
for p in (str(REPO), str(REPO / 'test')):
    if p not in sys.path:
        sys.path.insert(0, p)

from wimu_ros.core import constraint as cs  # noqa: E402
from wimu_ros.core import twoseg as sc  # noqa: E402
from wimu_ros.core.orientation import FusedMethod  # noqa: E402

FIELDS = {'clean': {}, 'turned': {'disturb': math.radians(60.0)}, 'steel': {'steel': 0.6}}
AXES = {'hinge': ((0.2, 0.9, 0.3), (-0.4, 0.8, 0.1)), 'elbow': ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0))}
SKIP_S = 10.0


def _batches(ch: sc.TwoSegmentData, mag: bool) -> dict[str, dict]:
    out = {}
    for p, g, a, m in (('/a', ch.gyr_a, ch.acc_a, ch.mag_a), ('/b', ch.gyr_b, ch.acc_b, ch.mag_b)):
        r = FusedMethod(preset='default').batch(a, m if mag else None, g, 1.0 / ch.rate_hz)
        r.update(stamp=np.round(ch.t * 1e9).astype(np.int64), gyro=g, accel=a, mag=m, dt=np.full(len(ch.t), 0.01))
        out[p] = r
    return out


def _through(ch: sc.TwoSegmentData, kind: str, mode: str, smooth: bool) -> tuple[np.ndarray, np.ndarray]:
    """Both sensors' published quaternions, through the ``wimu process`` stage."""
    res = _batches(ch, mag=mode == 'combined')
    ax = AXES[kind]
    spec = f'/a:/b:{kind}:{",".join(map(str, ax[0]))}:{",".join(map(str, ax[1]))}'
    m = FusedMethod(preset='default')
    stage = cs.OfflineConstraints([spec], ['/a', '/b'], mode, ch.rate_hz, smooth, vqf=(m.vqf_params, m.gyro_sampling))
    got: dict[str, list] = {'/a': [], '/b': []}
    for chunk in range(0, len(ch.t), 2000):
        for p in ('/a', '/b'):
            part = {k: (v[chunk:chunk + 2000] if isinstance(v, np.ndarray) and v.ndim else v)
                    for k, v in res[p].items()}
            for q, d in stage.feed(p, part).items():
                got[q].append(d['quat'])
    for q, d in stage.finish().items():
        got[q].append(d['quat'])
    return np.concatenate(got['/a']), np.concatenate(got['/b'])


def accuracy(seeds: int, duration: float) -> dict:
    rows = {}
    for kind in ('hinge', 'elbow'):
        for field, kw in FIELDS.items():
            errs: dict[str, list] = {m: [] for m in ('9D fused', 'constraint', 'combined', 'smoothed')}
            for seed in range(seeds):
                ch = sc.make_chain(kind, duration=duration, seed=100 + seed, axis_a=AXES[kind][0],
                                   axis_b=AXES[kind][1], **kw)
                keep = ch.t >= SKIP_S
                r9 = _batches(ch, mag=True)
                e = sc.relative_error_deg(ch.R_a, ch.R_b, r9['/a']['quat'], r9['/b']['quat'])
                errs['9D fused'].append(e[keep])
                for name, mode, smooth in (('constraint', 'magfree', False), ('combined', 'combined', False),
                                           ('smoothed', 'magfree', True)):
                    qa, qb = _through(ch, kind, mode, smooth)
                    errs[name].append(sc.relative_error_deg(ch.R_a, ch.R_b, qa, qb)[keep])
            rows[f'{kind}/{field}'] = {m: {'rmse_deg': float(np.sqrt(np.mean(np.concatenate(v) ** 2))),
                                           'max_deg': float(np.max(np.concatenate(v)))} for m, v in errs.items()}
    return rows


ARM_SPEC = '/wimu/upper_arm:/wimu/forearm:elbow'
NOMINAL = ':0,1,0:1,0,0'


def _arm_errors(out: Path, t_from: float) -> np.ndarray:
    """RMSE (deg) of the five joint angles of a processed bag against its reference, after t_from s."""
    from wimu_ros.bag import writer as wr
    from wimu_ros.bag.reader import BagReader

    def series(topic):
        with BagReader(out) as b:
            rows = [(wr.stamp_ns(m.header), list(m.position)) for _, _, _, m in b.messages([topic])]
        return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
    te, pe = series('/arm/joint_states')
    tr, pr = series('/reference/joint_states')
    ref = np.stack([np.interp(te, tr, np.unwrap(pr[:, k])) for k in range(5)], axis=1)
    err = np.degrees(np.angle(np.exp(1j * (pe - ref))))
    keep = te >= te[0] + t_from * 1e9
    return np.sqrt(np.mean(err[keep] ** 2, axis=0))


def simulated_arm(seeds: int, duration: float) -> dict:
    """The package's simulated arm (core.simulate: fast free motion, 100 Hz, gyro), clean and
    disturbed field (steel near the forearm, a gradient, a slowly turning heading), sensors
    strapped as core.frames says, rigid or on soft tissue; through ``wimu process``."""
    from wimu_ros.bag.processor import ProcessOptions, process
    from wimu_ros.bag.simulated import write_session
    from wimu_ros.core.simulate import simulate_session

    methods = {'9D fused': {}, 'constraint': {'constraints': [ARM_SPEC + NOMINAL]},
               'combined': {'constraints': [ARM_SPEC + NOMINAL], 'constraint_mode': 'combined'},
               'constraint, axes estimated': {'constraints': [ARM_SPEC]},
               'smoothed': {'constraints': [ARM_SPEC + NOMINAL], 'smooth': True}}
    rows = {}
    for field in ('clean', 'disturbed'):
        for tissue in (0.0, 2.0):
            acc: dict[str, list] = {m: [] for m in methods}
            for seed in range(seeds):
                with tempfile.TemporaryDirectory(prefix='wimu-bench-arm-') as tmp:
                    src = Path(tmp) / 'in.bag'
                    write_session(src, simulate_session('free', duration, 100.0, 2, gyro=True, seed=20 + seed,
                                                        speed='fast', field_model=None if field == 'clean' else field,
                                                        soft_tissue=tissue or None), raw=False)
                    for name, kw in methods.items():
                        out = Path(tmp) / f'{len(acc[name])}_{name.replace(" ", "_").replace(",", "")}.bag'
                        process(src, out, ProcessOptions(method='fused', rate_hz=100.0, **kw),
                                progress=_Quiet())
                        acc[name].append(np.concatenate([_arm_errors(out, 10.0), _arm_errors(out, 30.0)]))
            rows[f'{field}, soft tissue {tissue:.0f} deg'] = {
                m: dict(zip(('after10', 'after30'), np.mean(v, axis=0).reshape(2, 5)[:, 3:].tolist()))
                for m, v in acc.items()}
    return rows


class _Quiet:
    def update(self, done: int) -> None:
        pass

    def finish(self, text: str) -> None:
        pass


def core_cost(seconds: float = 20.0) -> dict:
    """us per sample pair (two sensors, 100 Hz) of the node's per-sample calls."""
    ch = sc.make_chain('elbow', duration=seconds, seed=5)
    n = len(ch.t)
    out = {}
    for name in ('fused 9D', 'fused 6D + constraint'):
        ms = [FusedMethod(preset='default'), FusedMethod(preset='default')]
        cc = cs.ChainCorrector([cs.parse_spec('/a:/b:elbow:0,1,0:1,0,0')]) if 'constraint' in name else None
        t0 = time.perf_counter()
        for k in range(n):
            for i, (p, g, a, m) in enumerate((('/a', ch.gyr_a, ch.acc_a, ch.mag_a),
                                              ('/b', ch.gyr_b, ch.acc_b, ch.mag_b))):
                gk, ak, mk = tuple(g[k].tolist()), tuple(a[k].tolist()), tuple(m[k].tolist())
                r = ms[i].update(ak, None if cc else mk, gk, 0.01)
                if cc is not None:
                    cc.push(p, k * 0.01, r.quat6d.tolist(), r.quat.tolist(), r.mag_delta, mk, not r.fallback,
                            None, (gk, ak))
        out[name] = 1e6 * (time.perf_counter() - t0) / n
    return out


def live_cpu(seconds: float) -> dict:
    """CPU of the orientation node at 2 x 100 Hz, fused with and without the elbow constraint."""
    from live import cpu_seconds, node_cmd
    from test_constraint_process import write_chain_bag

    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    out = {}
    with tempfile.TemporaryDirectory(prefix='wimu-bench-constraint-') as tmp:
        bag = Path(tmp) / 'chain.bag'
        write_chain_bag(bag, sc.make_chain('elbow', duration=seconds, seed=9, disturb=math.radians(40)),
                        prefixes=('/wimu/upper_arm', '/wimu/forearm'))
        for name, extra in (('fused', {}), ('fused + constraint: elbow', {'constraint': 'elbow'})):
            params = dict(method='fused', fused_preset='default', rate_hz=100.0, **extra)
            node = subprocess.Popen(node_cmd('wimu_ros.nodes.orientation', params), env=env, cwd=str(REPO),
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                time.sleep(2.0)
                c0, t0 = cpu_seconds(node.pid), time.monotonic()
                play = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'play', str(bag), '--topics',
                                       '/wimu/*', '--wait-for-subscribers', '30'], env=env, capture_output=True,
                                      text=True, timeout=seconds + 120)
                time.sleep(0.5)
                c1, t1 = cpu_seconds(node.pid), time.monotonic()
                if play.returncode:
                    raise RuntimeError(f'wimu play: {play.stderr[-500:]}')
            finally:
                node.terminate()
                try:
                    node.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    node.kill()
                    node.wait()
            out[name] = {'cpu_percent': 100.0 * (c1 - c0) / (t1 - t0), 'cpu_s': c1 - c0, 'wall_s': t1 - t0}
    out['ratio'] = out['fused + constraint: elbow']['cpu_percent'] / out['fused']['cpu_percent']
    return out


# ---------------------------------------------------------------- held-out-like conditions vs qmt

QMT_NOTE = ('qmt.headingCorrection (Laidig et al., MIT; a test-only oracle, never a runtime dependency) on the '
            "same VQF 6D quaternions, its default settings; its hinge takes one axis for both frames, so B's "
            'quaternion and gyro are turned once so that its axis reads as A\'s (the heading offset is unchanged)')


@dataclass(frozen=True)
class Condition:
    """One row of the held-out-like table: a synthetic chain of hinges, sampled as a real IMU would."""

    name: str
    rate_hz: float = 100.0
    jitter: float = 0.0
    """relative standard deviation of each sample interval (real stamps are not exactly periodic)."""
    duration: float = 60.0
    gaps: tuple = ()
    """(t0, t1, which) spans without samples: which 'both', 'a' or 'b'."""
    still: Optional[tuple] = None
    """(t0, t1): both segments at rest (too little motion)."""
    soft_deg: float = 0.0
    """RMS soft-tissue wobble of each sensor on its segment (deg; scored against the segments)."""
    play_deg: float = 0.0
    """RMS play of the hinge about a second axis, perpendicular to the hinge (deg; part of the truth)."""
    pendulum: bool = False
    """A nearly still, the hinge axis horizontal, B swinging in a clean field."""
    chain3: bool = False
    """Three segments, hinges /a:/b and /b:/c (both joints scored)."""
    seeds: int = 3
    estimate_axes: bool = False
    """the axes omitted from ``--constraint``: ours estimates them from the data (core.joint_axes);
    qmt is still given the true axis (the published method is)."""
    mount_deg: Optional[tuple] = None
    """(lo, hi) deg: each sensor strapped with its hinge axis this far from the nominal one (the
    sensor's y), in a random direction per seed (else the fixed oblique axes of ``AXES``)."""
    gyro_bias_deg: float = 0.5
    """deg/s: each sensor's gyro bias, each component uniform in +-this."""
    acc_bias: float = 0.0
    """m/s^2: each accelerometer's offset, each component uniform in +-this (a consumer IMU: 0.1-0.3)."""
    acc_scale: float = 0.0
    """each accelerometer axis' scale error, uniform in +-this (relative)."""
    field: str = 'clean'
    """'disturbed': B's field turns up to 40 deg about the vertical and its norm changes by up to
    25 % (steel); only the 9D column reads the magnetometers."""
    clock_ppm: float = 0.0
    """the sensors' clock runs this much fast: the stamps are the sensor's, the motion happens at
    stamp * (1 + ppm 1e-6) (no jitter: stamps from the sensor are periodic)."""
    mode: str = 'magfree'
    """ours: ``--constraint-mode`` (``combined``: the magnetometers where the field is clean and
    the constraint does not see the heading)."""
    start_known: bool = False
    """every column scored with the start posture known: the relative orientation's error at the
    start (its mean over the first second, taken in A's frame: E = R_rel,est R_rel,true^T) removed
    from every later sample's, as a grader aligning the two segments at a known start does."""


CONDITIONS = (
    Condition('rigid, 100 Hz'),
    Condition('rigid, 50 Hz, 10 % jitter', rate_hz=50.0, jitter=0.1),
    Condition('rigid, 400 Hz, 10 % jitter', rate_hz=400.0, jitter=0.1),
    Condition('rigid, gaps (2 s both, 1 s B)', gaps=((20.0, 22.0, 'both'), (40.0, 41.0, 'b'))),
    Condition('rigid, still 20-40 s', still=(20.0, 40.0)),
    Condition('rigid, 10 min', duration=600.0, seeds=1),
    Condition('rigid, play 3 deg in 2nd axis', play_deg=3.0),
    Condition('soft tissue 3 deg', soft_deg=3.0),
    Condition('soft tissue 6 deg', soft_deg=6.0),
    Condition('soft 3 deg + play 3 deg, 60 Hz jitter', rate_hz=60.0, jitter=0.1, soft_deg=3.0, play_deg=3.0),
    Condition('pendulum, clean field', pendulum=True),
    Condition('chain /a:/b, /b:/c', chain3=True),
    # the axes omitted (estimated by core.joint_axes from the data; qmt still given the true axis)
    Condition('rigid, 100 Hz, axes estimated', estimate_axes=True),
    Condition('rigid, 50 Hz, 10 % jitter, axes estimated', rate_hz=50.0, jitter=0.1, estimate_axes=True),
    Condition('rigid, play 3 deg in 2nd axis, axes estimated', play_deg=3.0, estimate_axes=True),
    Condition('soft tissue 3 deg, axes estimated', soft_deg=3.0, estimate_axes=True),
    Condition('pendulum, clean field, axes estimated', pendulum=True, estimate_axes=True),
    Condition('pendulum, clean field, axes estimated, start posture known', pendulum=True, estimate_axes=True,
              start_known=True),
    Condition('pendulum, clean field, axes estimated, combined', pendulum=True, estimate_axes=True,
              mode='combined'),
    Condition('pendulum, clean field, axes estimated, combined, start posture known', pendulum=True,
              estimate_axes=True, mode='combined', start_known=True),
    Condition('chain /a:/b, /b:/c, axes estimated', chain3=True, estimate_axes=True),
    # what real recordings have beside: axes 20-40 deg off the sensor's y, a consumer IMU's
    # accelerometer offsets and scale errors, 2 deg/s gyro bias, a disturbed field (only the 9D
    # column reads it), the sensor's own periodic stamps on a clock 50 ppm fast, minutes long
    *(Condition(f'real traits, 286 Hz, 3 min{", axes estimated" if est else ""}', rate_hz=286.0, duration=180.0,
                mount_deg=(20.0, 40.0), gyro_bias_deg=2.0, acc_bias=0.3, acc_scale=0.02, field='disturbed',
                clock_ppm=50.0, seeds=2, estimate_axes=est) for est in (False, True)),
    *(Condition(f'real traits + soft 3 deg, 200 Hz, 5 min{", axes estimated" if est else ""}', rate_hz=200.0,
                duration=300.0, soft_deg=3.0, mount_deg=(20.0, 40.0), gyro_bias_deg=2.0, acc_bias=0.3,
                acc_scale=0.02, field='disturbed', clock_ppm=50.0, seeds=1, estimate_axes=est) for est in (False, True)),
    *(Condition(f'real traits, pendulum, 200 Hz, 3 min, axes estimated{extra}', rate_hz=200.0, duration=180.0,
                pendulum=True, mount_deg=(20.0, 40.0), gyro_bias_deg=2.0, acc_bias=0.3, acc_scale=0.02, clock_ppm=50.0,
                seeds=2, estimate_axes=True, **kw)
      for extra, kw in (('', {}), (', start posture known', {'start_known': True}),
                        (', combined', {'mode': 'combined'}))),
    # the same with the axes given (the floor of the estimated axes' rows above)
    Condition('real traits, pendulum, 200 Hz, 3 min, axes given', rate_hz=200.0, duration=180.0, pendulum=True,
              mount_deg=(20.0, 40.0), gyro_bias_deg=2.0, acc_bias=0.3, acc_scale=0.02, clock_ppm=50.0, seeds=2),
)
FINE_HZ = 1000.0
"""the truth is made on this grid, then sampled at the condition's (irregular) stamps."""


def _band(rng, t, rms_rad, freqs=(0.3, 3.0), k=5) -> np.ndarray:
    """(n, 3) band-limited rotation vectors of the given RMS angle."""
    out = np.zeros((len(t), 3))
    for i in range(3):
        for _ in range(k):
            out[:, i] += np.sin(2 * np.pi * rng.uniform(*freqs) * t + rng.uniform(0, 2 * np.pi))
    out *= rms_rad / max(1e-12, float(np.sqrt(np.mean(np.sum(out ** 2, axis=1)))))
    return out


def _stamps(c: Condition, rng) -> np.ndarray:
    dt = (1.0 / c.rate_hz) * np.clip(1.0 + c.jitter * rng.standard_normal(int(c.duration * c.rate_hz * 1.2) + 10),
                                     0.3, 1.7)
    t = np.round(np.cumsum(dt) * 1e6) * 1e-6  # whole microseconds: the bag's stamps give them back exactly
    return t[t < c.duration - 0.01]


def _segments(c: Condition, seed: int) -> tuple[np.ndarray, list[np.ndarray], list[tuple]]:
    """(fine t, segment rotations per segment, (axis in parent, axis in child) per joint)."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(1000 + seed)
    if c.pendulum:
        t = np.arange(int(c.duration * FINE_HZ)) / FINE_HZ
        sway = np.stack([0.02 * np.sin(2 * np.pi * 0.11 * t), 0.03 * np.sin(2 * np.pi * 0.07 * t + 1),
                         0.05 * np.sin(2 * np.pi * 0.05 * t)], 1)
        R_a = Rotation.from_rotvec(sway).as_matrix() @ Rotation.from_euler('z', rng.uniform(0, 6.28)).as_matrix()
        ja = np.array([0.0, 1.0, 0.0])  # horizontal in A, A upright: a horizontal pendulum axis
        jb = np.array([0.3, 0.9, -0.2]) / np.linalg.norm([0.3, 0.9, -0.2])
        amp = 0.9 * np.exp(-t / 80.0)
        theta = amp * np.sin(2 * np.pi * 0.6 * t) + 0.1 * np.sin(2 * np.pi * 0.13 * t)
        M = sc._rot_between(jb, ja)
        R_b = R_a @ Rotation.from_rotvec(theta[:, None] * ja).as_matrix() @ M
        return t, [R_a, R_b], [(ja, jb)]
    ax = AXES['hinge'] if c.mount_deg is None else ((0.0, 1.0, 0.0), (0.0, 1.0, 0.0))
    ch = sc.make_chain('hinge', duration=c.duration, rate_hz=FINE_HZ, seed=seed, axis_a=ax[0], axis_b=ax[1],
                       still=c.still)
    segs, joints = [ch.R_a, ch.R_b], [(np.asarray(ch.axis_a), np.asarray(ch.axis_b))]
    if c.play_deg:
        jb = np.asarray(ch.axis_b)
        p = np.cross(jb, [0.0, 0.0, 1.0] if abs(jb[2]) < 0.9 else [1.0, 0.0, 0.0])
        p /= np.linalg.norm(p)
        psi = _band(rng, ch.t, math.radians(c.play_deg), (0.2, 1.5))[:, 0] * math.sqrt(3.0)
        segs[1] = segs[1] @ Rotation.from_rotvec(psi[:, None] * p).as_matrix()
    if c.chain3:
        ch2 = sc.make_chain('hinge', duration=c.duration, rate_hz=FINE_HZ, seed=seed + 50, axis_a=(0.1, 0.7, -0.5),
                            axis_b=(0.5, 0.6, 0.2))
        segs.append(segs[1] @ np.swapaxes(ch2.R_a, 1, 2) @ ch2.R_b)
        joints.append((np.asarray(ch2.axis_a), np.asarray(ch2.axis_b)))
    return ch.t, segs, joints


def _mounted(c: Condition, seed: int, segs: list, joints: list) -> tuple[list, list]:
    """Each sensor strapped on its segment turned by ``c.mount_deg`` (a random angle in the range
    about a random axis perpendicular to the nominal hinge axis y, per sensor and seed): the
    sensor's rotation R_seg @ M, each axis in it M^T j. The hinges of ``_segments`` are then
    made about y in both segments (``AXES`` not used), so each axis is that far off y."""
    from scipy.spatial.transform import Rotation
    if c.mount_deg is None:
        return segs, joints
    rng = np.random.default_rng(4000 + seed)
    Ms = []
    for _ in segs:
        phi = rng.uniform(0.0, 2.0 * np.pi)
        u = np.array([math.cos(phi), 0.0, math.sin(phi)])  # perpendicular to y
        Ms.append(Rotation.from_rotvec(math.radians(rng.uniform(*c.mount_deg)) * u).as_matrix())
    segs = [R @ M for R, M in zip(segs, Ms)]
    joints = [(Ms[k].T @ ja, Ms[k + 1].T @ jb) for k, (ja, jb) in enumerate(joints)]
    return segs, joints


def _imu(R: np.ndarray, t: np.ndarray, rng, bias, acc_error=None, field=None
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """REP 145 readings at (true) times t of a sensor whose orientation is R (n, 3, 3): gyro the mean
    rate over the interval ending at each sample (exact), accelerometer gravity, field the Earth's
    (``field``: (n, 3) world field instead); noise and gyro bias as core.twoseg's make_chain;
    ``acc_error``: (offset (3,) m/s^2, scale (3,)) of the accelerometer."""
    from scipy.spatial.transform import Rotation
    n = len(R)
    rel = Rotation.from_matrix(np.swapaxes(R[:-1], 1, 2) @ R[1:]).as_rotvec() / np.diff(t)[:, None]
    gyr = np.vstack([rel[:1], rel]) + bias + rng.normal(0, 0.005, (n, 3))
    acc = np.einsum('nji,j->ni', R, [0.0, 0.0, 9.80665]) + rng.normal(0, 0.05, (n, 3))
    if acc_error is not None:
        acc = acc * (1.0 + acc_error[1]) + acc_error[0]
    if field is None:
        mag = np.einsum('nji,j->ni', R, sc.EARTH_FIELD)
    else:
        mag = np.einsum('nji,nj->ni', R, field)
    mag = mag + rng.normal(0, 0.3e-6, (n, 3))
    return gyr, acc, mag


def _disturbed_field(t: np.ndarray, duration: float) -> np.ndarray:
    """(n, 3) world field at B in a disturbed lab: the Earth's turned up to 40 deg about the vertical
    and scaled by up to 1.25, both slowly (steel the segment moves near)."""
    from scipy.spatial.transform import Rotation
    ph = 0.5 - 0.5 * np.cos(2 * np.pi * t / max(duration, 1e-9) * 2.0)
    f = Rotation.from_rotvec((math.radians(40.0) * ph)[:, None] * np.array([0.0, 0.0, 1.0])).apply(sc.EARTH_FIELD)
    return f * (1.0 + 0.25 * np.sin(2 * np.pi * t / 23.0) ** 2)[:, None]


@dataclass
class Recording:
    prefixes: list
    stamps: list          # per sensor: stamps s (with its gaps)
    truth: list           # per sensor: segment rotation at its stamps
    signals: list         # per sensor: (gyr, acc, mag)
    joints: list          # (axis in parent sensor, axis in child sensor)


def make_recording(c: Condition, seed: int) -> Recording:
    from scipy.spatial.transform import Rotation, Slerp
    rng = np.random.default_rng(2000 + seed)
    tf, segs, joints = _segments(c, seed)
    segs, joints = _mounted(c, seed, segs, joints)
    t = _stamps(c, rng)
    traits = np.random.default_rng(5000 + seed)  # the real-data traits' own draws (the rows before keep theirs)
    prefixes = ['/lab/a', '/lab/b', '/lab/c'][:len(segs)]
    out = Recording(prefixes, [], [], [], joints)
    for k, R in enumerate(segs):
        keep = np.ones(len(t), bool)
        for a, b, which in c.gaps:
            if which == 'both' or which == 'ab'[min(k, 1)]:
                keep &= ~((t >= a) & (t < b))
        tk = t[keep]
        tt = np.minimum(tk * (1.0 + 1e-6 * c.clock_ppm), tf[-1])  # when the samples were taken
        Rs = Slerp(tf, Rotation.from_matrix(R))(tt).as_matrix()
        Rsens = Rs
        if c.soft_deg:
            Rsens = Rs @ Rotation.from_rotvec(_band(rng, tk, math.radians(c.soft_deg))).as_matrix()
        bias = np.radians(c.gyro_bias_deg) * rng.uniform(-1, 1, 3)
        acc_error = None
        if c.acc_bias or c.acc_scale:
            acc_error = (c.acc_bias * traits.uniform(-1, 1, 3), c.acc_scale * traits.uniform(-1, 1, 3))
        field = _disturbed_field(tt, c.duration) if c.field == 'disturbed' and k >= 1 else None
        out.stamps.append(tk)
        out.truth.append(Rs)
        out.signals.append(_imu(Rsens, tt, rng, bias, acc_error, field))
    return out


def _write_bag(path: Path, rec: Recording) -> None:
    from wimu_ros.bag import writer as wr
    rows = sorted((int(round(1e9 * (1000.0 + st))), k, i) for k, ts in enumerate(rec.stamps)
                  for i, st in enumerate(ts.tolist()))
    with wr.BagWriter(path) as bag:
        for stamp, k, i in rows:
            p = rec.prefixes[k]
            g, a, m = (s[i] for s in rec.signals[k])
            frame = p.rsplit('/', 1)[-1]
            bag.write(f'{p}/imu/mag', wr.MAG, stamp, wr.mag_msg(stamp, frame, m))
            bag.write(f'{p}/imu/data_raw', wr.IMU, stamp, wr.imu_msg(stamp, frame, a, g))


def _spec(rec: Recording, k: int, estimate: bool = False) -> str:
    """Joint k's ``--constraint`` (``estimate``: without axes, for core.joint_axes to estimate)."""
    ja, jb = rec.joints[k]
    if estimate:
        return f'{rec.prefixes[k]}:{rec.prefixes[k + 1]}:hinge'
    return f'{rec.prefixes[k]}:{rec.prefixes[k + 1]}:hinge:{",".join(map(str, ja))}:{",".join(map(str, jb))}'


START_S = 1.0
"""s: the start over which the relative orientation's error is averaged where the start posture is
known (``Condition.start_known``)."""


def _score(rec: Recording, k: int, ta: np.ndarray, qa: np.ndarray, tb: np.ndarray, qb: np.ndarray,
           skip: float = SKIP_S, start_known: bool = False) -> np.ndarray:
    """Relative orientation error (deg) of joint k (sensor k -> k + 1) at the child's stamps that the
    parent also has, after ``skip`` s (``start_known``: the error of the first ``START_S`` s removed,
    ``Condition.start_known``)."""
    from scipy.spatial.transform import Rotation
    sa = {round(x * 1e6): i for i, x in enumerate(ta.tolist())}
    ia, ib = [], []
    for j, x in enumerate(tb.tolist()):
        i = sa.get(round(x * 1e6))
        if i is not None and (x >= skip or start_known):
            ia.append(i)
            ib.append(j)
    ia, ib = np.array(ia, int), np.array(ib, int)
    ta_i = {round(x * 1e6): i for i, x in enumerate(rec.stamps[k].tolist())}
    tb_i = {round(x * 1e6): i for i, x in enumerate(rec.stamps[k + 1].tolist())}
    Ra = rec.truth[k][[ta_i[round(x * 1e6)] for x in ta[ia].tolist()]]
    Rb = rec.truth[k + 1][[tb_i[round(x * 1e6)] for x in tb[ib].tolist()]]
    if not start_known:
        return sc.relative_error_deg(Ra, Rb, qa[ia], qb[ib])
    t = tb[ib]
    rel_est = Rotation.from_quat(qa[ia]).inv() * Rotation.from_quat(qb[ib])
    E = rel_est * Rotation.from_matrix(np.swapaxes(Ra, 1, 2) @ Rb).inv()  # the error in A's frame
    E0 = E[t < t[0] + START_S].mean()
    return np.degrees((E0.inv() * E).magnitude())[t >= skip]


def _ours(rec: Recording, work: Path, smooth: bool, estimate: bool = False, mode: str = 'magfree',
          start_known: bool = False) -> list[np.ndarray]:
    """Each joint's errors through ``wimu process --constraint`` (no --rate: measured; ``estimate``:
    the axes omitted; ``mode``: ``--constraint-mode``; ``start_known``: scored so, ``_score``)."""
    from wimu_ros.bag.processor import ProcessOptions, process
    from test_constraint_process import orientations
    src, out = work / 'in.bag', work / ('smooth.bag' if smooth else 'causal.bag')
    if not src.exists():
        _write_bag(src, rec)
    process(src, out, ProcessOptions(method='fused', fused_preset='default', prefixes=list(rec.prefixes),
                                     constraints=[_spec(rec, k, estimate) for k in range(len(rec.joints))],
                                     smooth=smooth, constraint_mode=mode),
            progress=_Quiet())
    got = [orientations(out, p) for p in rec.prefixes]
    got = [(s * 1e-9 - 1000.0, q) for s, q in got]
    return [_score(rec, k, *got[k], *got[k + 1], start_known=start_known) for k in range(len(rec.joints))]


def _vqf6d(rec: Recording, k: int, t: np.ndarray, idx: np.ndarray) -> np.ndarray:
    g, a, _ = (s[idx] for s in rec.signals[k])
    dts = np.diff(np.concatenate([[t[0] - np.median(np.diff(t))], t]))
    return FusedMethod(preset='default').batch(a, None, g, dts)['quat6d']


def _qmt(rec: Recording, start_known: bool = False) -> list[np.ndarray]:
    """Each joint's errors with qmt.headingCorrection on VQF 6D at the stamps both sensors have;
    chains: B in A's frame, then C in B's corrected frame."""
    import qmt
    from scipy.spatial.transform import Rotation
    out = []
    prev_corr = None
    for k, (ja, jb) in enumerate(rec.joints):
        ta, tb = rec.stamps[k], rec.stamps[k + 1]
        common = np.intersect1d(np.round(ta * 1e6), np.round(tb * 1e6))
        ia = np.flatnonzero(np.isin(np.round(ta * 1e6), common))
        ib = np.flatnonzero(np.isin(np.round(tb * 1e6), common))
        t = ta[ia]
        qa = _vqf6d(rec, k, t, ia) if prev_corr is None else prev_corr(t)
        qb = _vqf6d(rec, k + 1, t, ib)
        M = sc._rot_between(np.asarray(ja), np.asarray(jb))  # M ja = jb: B' = B M reads A's axis
        Rm = Rotation.from_matrix(M)
        qb_p = (Rotation.from_quat(qb) * Rm).as_quat()
        gb_p = Rm.inv().apply(rec.signals[k + 1][0][ib])
        wxyz = lambda q: np.ascontiguousarray(np.asarray(q)[:, [3, 0, 1, 2]])  # noqa: E731
        # qmt asserts equidistant stamps at a multiple of 5 Hz: it gets t0 + k / (the mean rate so rounded)
        nominal = max(5.0, 5.0 * round((len(t) - 1) / (t[-1] - t[0]) / 5.0))
        t_eq = t[0] + np.arange(len(t)) / nominal
        res = qmt.headingCorrection(rec.signals[k][0][ia], gb_p, wxyz(qa), wxyz(qb_p), t_eq, np.asarray(ja), None)
        corr = (Rotation.from_quat(np.asarray(res[0])[:, [1, 2, 3, 0]]) * Rm.inv()).as_quat()
        out.append(_score(rec, k, t, qa, t, corr, start_known=start_known))
        prev_corr = (lambda tt, t=t, corr=corr: corr[np.searchsorted(t, tt)])
    return out


def _nine(rec: Recording, start_known: bool = False) -> list[np.ndarray]:
    out = []
    q = []
    for k in range(len(rec.prefixes)):
        t = rec.stamps[k]
        g, a, m = rec.signals[k]
        dts = np.diff(np.concatenate([[t[0] - np.median(np.diff(t))], t]))
        q.append(FusedMethod(preset='default').batch(a, m, g, dts)['quat'])
    return [_score(rec, k, rec.stamps[k], q[k], rec.stamps[k + 1], q[k + 1], start_known=start_known)
            for k in range(len(rec.joints))]


HELDOUT_METHODS = ('9D fused', 'qmt headingCorrection', 'ours (live, causal)', 'ours --smooth')


def heldout(quick: bool = False, progress=print, only: Optional[str] = None) -> dict:
    """The held-out-like table (``only``: the conditions whose name contains it)."""
    rows = {}
    for c in CONDITIONS:
        if only and only not in c.name:
            continue
        seeds = 1 if quick else c.seeds
        errs: dict[str, list] = {m: [] for m in HELDOUT_METHODS}
        for seed in range(seeds):
            cq = c if not (quick and c.duration > 60) else dataclasses.replace(c, duration=120.0)
            rec = make_recording(cq, seed)
            with tempfile.TemporaryDirectory(prefix='wimu-bench-heldout-') as tmp:
                known = cq.start_known
                for name, fn in (('9D fused', lambda: _nine(rec, known)),
                                 ('qmt headingCorrection', lambda: _qmt(rec, known)),
                                 ('ours (live, causal)', lambda: _ours(rec, Path(tmp), False, cq.estimate_axes,
                                                                        cq.mode, known)),
                                 ('ours --smooth', lambda: _ours(rec, Path(tmp), True, cq.estimate_axes, cq.mode,
                                                                 known))):
                    errs[name].append(np.concatenate(fn()))
        rows[c.name] = {m: {'rmse_deg': float(np.sqrt(np.mean(np.concatenate(v) ** 2))),
                            'max_deg': float(np.max(np.concatenate(v)))} for m, v in errs.items()}
        if progress:
            progress(f'{c.name:40s}' + ''.join(f'{rows[c.name][m]["rmse_deg"]:>10.2f}' for m in HELDOUT_METHODS))
    return rows


def _synthetic(result: dict, seeds: int, duration: float) -> None:
    """The synthetic chains table (printed, and into result['accuracy'])."""
    acc = accuracy(seeds, duration)
    result['accuracy'] = acc
    methods = ('9D fused', 'constraint', 'combined', 'smoothed')
    print(f'relative orientation B to A after {SKIP_S:.0f} s, RMSE / max deg ({seeds} seeds x {duration:.0f} s, '
          '100 Hz)')
    print(f'{"chain/field":16s}' + ''.join(f'{m:>18s}' for m in methods))
    for key, row in acc.items():
        print(f'{key:16s}' + ''.join(f'{row[m]["rmse_deg"]:>10.2f} / {row[m]["max_deg"]:5.1f}' for m in methods))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--quick', action='store_true', help='one seed, 30 s chains, 8 s of live play')
    ap.add_argument('--seeds', type=int, default=None)
    ap.add_argument('--no-live', action='store_true', help='skip the live CPU part (no ROS)')
    ap.add_argument('--only', choices=('heldout', 'synthetic', 'arm'), help='run only this part (heldout: the held-out-like '
                    'table; synthetic: the synthetic chains table; arm: the simulated arm through wimu process)')
    ap.add_argument('--rows', metavar='TEXT', help='heldout: only the conditions whose name contains TEXT')
    ap.add_argument('--json', metavar='FILE')
    args = ap.parse_args(argv)
    seeds = args.seeds or (1 if args.quick else 3)
    duration = 30.0 if args.quick else 60.0
    result: dict = {'load_average_at_start': os.getloadavg(), 'seeds': seeds, 'duration_s': duration}
    if args.only not in ('synthetic', 'arm'):
        print(f'held-out-like hinge chains (relative orientation after {SKIP_S:.0f} s, RMSE deg; '
              f'{"1 seed" if args.quick else "3 seeds (10 min: 1)"}); {QMT_NOTE}')
        print(f'{"condition":40s}' + ''.join(f'{m[:9]:>10s}' for m in HELDOUT_METHODS))
        result['heldout'] = heldout(args.quick, only=args.rows)
        if args.only == 'heldout':
            return _done(result, args)
    if args.only != 'arm':
        _synthetic(result, seeds, duration)
    if args.only == 'synthetic':
        return _done(result, args)
    arm_rows = simulated_arm(1 if args.quick else 2, 40.0 if args.quick else 60.0)
    result['simulated_arm'] = arm_rows
    print('\nsimulated arm (core.simulate, fast free motion, 100 Hz): elbow flexion / forearm rotation RMSE deg, '
          'after 10 s | after 30 s')
    names = list(next(iter(arm_rows.values())))
    print(f'{"field, tissue":28s}' + ''.join(f'{m:>30s}' for m in names))
    for key, row in arm_rows.items():
        print(f'{key:28s}' + ''.join(f'{r["after10"][0]:>8.2f} /{r["after10"][1]:5.2f} |{r["after30"][0]:5.2f} /'
                                     f'{r["after30"][1]:5.2f}' for r in row.values()))
    if args.only == 'arm':
        return _done(result, args)
    cost = core_cost(10.0 if args.quick else 20.0)
    result['core_us_per_sample_pair'] = cost
    print('core, us per 2-sensor sample: ' + ', '.join(f'{k} {v:.0f}' for k, v in cost.items()))
    if not args.no_live:
        live = live_cpu(8.0 if args.quick else 30.0)
        result['live'] = live
        print('live orientation node at 2 x 100 Hz (wimu play, DDS): '
              + ', '.join(f'{k} {v["cpu_percent"]:.1f} % of a core' for k, v in live.items() if k != 'ratio')
              + f'; ratio {live["ratio"]:.2f} (goal <= 2)')
    return _done(result, args)


def _done(result: dict, args) -> int:
    result['load_average_at_end'] = os.getloadavg()
    print(f'load average at start {result["load_average_at_start"][0]:.2f}, '
          f'at end {result["load_average_at_end"][0]:.2f} ({os.cpu_count()} CPUs)')
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
