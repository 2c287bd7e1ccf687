#!/usr/bin/env python3
"""Robustness matrix (issue 17): what recordings of other labs have that the held-out-like table
(benchmarks/constraint.py ``--only heldout``) does not, each case written as a bag the way
``ros2 bag record`` of another lab's IMU drivers writes it and run through the command line
``wimu process --method fused --prefix ... --constraint ...`` (a subprocess: its exit status and
its warnings are part of the result).

The motion is constraint.py's (``_segments``: a hinge chain on a 1 kHz grid, optionally a third
segment; ``_imu``: exact mean gyro rates over each sample's interval, gravity, the Earth's
field); on top of it each ``Case`` adds one trait of real recordings:

- no ``imu/mag`` topic at all (6D IMUs), magfree and combined mode;
- sensors at different rates (100 / 120 Hz, 200 / 286 Hz), each on its own clock: header stamps
  from the sensor's clock (an offset of seconds, tens of ppm fast), receive (log) times on the
  host's (the sample's true time + 4-5 ms);
- random dropped samples, 0.5-2 s gaps of one sensor;
- the start posture held 5-30 s, long rests in the middle (the motion time stands still; the
  gyros read bias and noise only);
- messages out of order in the bag, duplicated messages (same stamp twice);
- frame ids: empty, one for both, the same for every sensor;
- ``imu/data`` only, its orientation filled by the IMU's own filter (covariance[0] 0.01) or
  not (all zeros, covariance[0] = -1);
- large gyro bias (2-5 deg/s per axis), accelerometer range clipping during impacts (30 ms
  shocks of 6-12 g, clipped at +-4 g or +-8 g per axis);
- a third segment: hinge /a:/b and elbow /b:/c (flexion axis in B, pronation axis in C);
- namespaced prefixes (/subject1/imu_thigh, ...).

Score: the relative orientation of each joint's child to its parent (sensor frames, as
constraint.py's table), RMSE deg over the child's samples after 10 s (of true time), at each
child output the parent's output slerped to its stamp: the pairing in time is part of what is
scored. The oracle: ``qmt.headingCorrection`` (test-only, MIT) given the true axes, the true
sample times, each sensor's VQF 6D quaternions and gyros resampled onto one 100 Hz grid (qmt
needs equidistant stamps), scored the same way over the grid points where both sensors have
a sample within 1.5 periods. ``--live NAME``: the case also through the live orientation node
(``prefixes``, ``constraints`` parameters; the bag played by ``wimu play``), scored alike.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
for p in (str(REPO), str(HERE), str(REPO / 'test')):
    if p not in sys.path:
        sys.path.insert(0, p)

import constraint as cb  # noqa: E402  (benchmarks/constraint.py: the motion)
from wimu_ros.core import twoseg as sc  # noqa: E402
from wimu_ros.core.orientation import FusedMethod  # noqa: E402

T0 = 1_700_000_000.0
"""s: the host clock's value at the recording's true time 0."""
LATENCY = 0.004
"""s: each message's receive (log) time after its sample (plus up to 1 ms of jitter)."""
SKIP_S = 10.0
G = 9.80665
MAG_OWN_STAMP = 1_000_000
"""ns: a slower magnetometer's messages (``Case.mag_every``) stamped this long after their IMU sample."""


@dataclass(frozen=True)
class Case:
    """One row of the matrix: the motion (``base``, constraint.py's Condition) and a trait."""

    name: str
    base: cb.Condition = cb.Condition('rigid, 100 Hz', seeds=2)
    rates: Optional[tuple] = None
    """Hz per sensor (None: base.rate_hz for all)."""
    mag: bool = True
    mode: str = 'magfree'
    clocks: tuple = ()
    """per sensor (offset s, ppm): the sensor's header stamps against the host clock."""
    drop: float = 0.0
    """fraction of B's samples lost at random."""
    gaps: tuple = ()
    """(t0, t1, sensor index): that sensor sends nothing (true time)."""
    rest_start: float = 0.0
    """s: the start posture held before any motion."""
    rests: tuple = ()
    """(t0, t1): both segments at rest (true time)."""
    swap_every: int = 0
    """every n-th pair of B's messages written in swapped order (stamps out of order)."""
    dup_every: int = 0
    """every n-th message of B written twice (the same stamp)."""
    frames: Optional[tuple] = None
    """frame_id per sensor (None: the prefix's last part)."""
    topic: str = 'imu/data_raw'
    own_orientation: bool = False
    """the IMU's own orientation in the Imu message (covariance[0] 0.01); else zeros, -1."""
    gyro_bias_deg: Optional[float] = None
    clip_g: float = 0.0
    """accelerometer range (g per axis), with impacts; 0: no impacts."""
    elbow_c: bool = False
    """a third segment C on B by an elbow (flexion axis in B, pronation axis in C)."""
    prefixes: tuple = ('/lab/a', '/lab/b', '/lab/c')
    estimate_axes: bool = False
    smooth: bool = True
    extra: tuple = ()
    storage: str = 'sqlite3'
    """the bag's storage: 'sqlite3' or 'mcap' (what ``ros2 bag record`` writes by default since Iron)."""
    mag_every: int = 1
    """a MagneticField message with every n-th IMU sample only (a slower magnetometer), stamped
    ``MAG_OWN_STAMP`` after it (its own sampling instants); 1: one with each sample, same stamp."""
    nan_every: int = 0
    """NaN in the gyro of every n-th message of each sensor (A's at 0, n, 2n ..., B's half a step
    later); 0: none."""


CASES = (
    Case('plain (reference)'),
    Case('no imu/mag, magfree', mag=False),
    Case('no imu/mag, combined', mag=False, mode='combined'),
    Case('no imu/mag, combined, axes estimated', mag=False, mode='combined', estimate_axes=True),
    Case('rates 100 / 120 Hz', rates=(100.0, 120.0)),
    Case('rates 200 / 286 Hz', rates=(200.0, 286.0), base=cb.Condition('x', rate_hz=200.0, seeds=2)),
    Case('own clocks: B +3 s 40 ppm, A -1.5 s -30 ppm', clocks=((-1.5, -30.0), (3.0, 40.0))),
    Case('rates 200 / 286 Hz, own clocks, no mag', rates=(200.0, 286.0), clocks=((0.7, 20.0), (-2.2, -45.0)),
         mag=False),
    Case('B drops 5 % at random', drop=0.05),
    Case('B drops 20 % at random', drop=0.2),
    Case('B gaps 0.5, 1, 2 s', gaps=((15.0, 15.5, 1), (25.0, 26.0, 1), (40.0, 42.0, 1))),
    Case('A gaps 0.5, 1, 2 s', gaps=((15.0, 15.5, 0), (25.0, 26.0, 0), (40.0, 42.0, 0))),
    Case('start posture held 5 s', rest_start=5.0),
    Case('start posture held 30 s', rest_start=30.0, base=cb.Condition('x', duration=90.0, seeds=2)),
    Case('start held 30 s, axes estimated', rest_start=30.0, estimate_axes=True,
         base=cb.Condition('x', duration=90.0, seeds=2)),
    Case('rests 20-50 s and 70-100 s', rests=((20.0, 50.0), (70.0, 100.0)),
         base=cb.Condition('x', duration=130.0, seeds=2)),
    Case('rests 20-50 s and 70-100 s, axes estimated', rests=((20.0, 50.0), (70.0, 100.0)), estimate_axes=True,
         base=cb.Condition('x', duration=130.0, seeds=2)),
    Case('B swapped pairs every 50th', swap_every=50),
    Case('B duplicated every 20th', dup_every=20),
    Case('frame_id empty', frames=('', '', '')),
    Case('frame_id imu_link for both', frames=('imu_link', 'imu_link', 'imu_link')),
    Case('imu/data only, own orientation', topic='imu/data', own_orientation=True, mag=False),
    Case('imu/data only, covariance -1', topic='imu/data', mag=False),
    Case('gyro bias 2 deg/s', gyro_bias_deg=2.0),
    Case('gyro bias 5 deg/s', gyro_bias_deg=5.0),
    Case('gyro bias 5 deg/s, combined', gyro_bias_deg=5.0, mode='combined'),
    Case('gyro bias 5 deg/s, start held 10 s', gyro_bias_deg=5.0, rest_start=10.0,
         base=cb.Condition('x', duration=70.0, seeds=2)),
    Case('gyro bias 5 deg/s, --fused-preset large_bias', gyro_bias_deg=5.0, extra=('--fused-preset', 'large_bias')),
    Case('gyro bias 5 deg/s, start held 10 s, large_bias', gyro_bias_deg=5.0, rest_start=10.0,
         base=cb.Condition('x', duration=70.0, seeds=2), extra=('--fused-preset', 'large_bias')),
    Case('impacts, clipped at 8 g', clip_g=8.0),
    Case('impacts, clipped at 4 g', clip_g=4.0),
    Case('impacts, clipped at 8 g, --accel-range 8', clip_g=8.0, extra=('--accel-range', '8')),
    Case('impacts, clipped at 4 g, --accel-range 4', clip_g=4.0, extra=('--accel-range', '4')),
    Case('impacts, clipped at 4 g, axes estimated', clip_g=4.0, estimate_axes=True),
    Case('impacts, clipped at 4 g, --accel-range 4, axes estimated', clip_g=4.0, estimate_axes=True,
         extra=('--accel-range', '4')),
    Case('chain hinge /a:/b + elbow /b:/c', elbow_c=True),
    Case('chain hinge + elbow, axes estimated', elbow_c=True, estimate_axes=True),
    Case('namespaced /subject1/imu_thigh ...', elbow_c=True,
         prefixes=('/subject1/imu_thigh', '/subject1/imu_shank', '/subject1/imu_foot')),
)


def _gate(t: np.ndarray, spans) -> np.ndarray:
    """1 while moving, 0 in each rest span, 0.5 s ramps (so the rest starts and ends smoothly)."""
    g = np.ones_like(t)
    for a, b in spans:
        ramp = np.clip(np.minimum(t - a, b - t) / 0.5, 0.0, 1.0)  # 0 at the edges, 1 inside
        g = np.minimum(g, 1.0 - ramp)
    return g


@dataclass
class Recording:
    prefixes: list
    kinds: list            # joint kinds: 'hinge' / 'elbow'
    joints: list           # (axis in parent sensor, axis in child sensor)
    truth: list            # per sensor: function true time (s) -> (n, 3, 3)
    true_t: list           # per sensor: the true sample times
    header_ns: list        # per sensor: header stamps (ns)
    log_ns: list           # per sensor: receive times (ns)
    signals: list          # per sensor: (gyr, acc, mag)
    rates: list


@functools.lru_cache(maxsize=1)
def _segments(c: cb.Condition, seed: int) -> tuple:
    """constraint.py's motion, the last one kept: the 30-minute cells that differ only in a clock
    share it (making it is most of their time)."""
    return cb._segments(c, seed)


def make(case: Case, seed: int) -> Recording:
    c = replace(case.base, chain3=False, gyro_bias_deg=case.base.gyro_bias_deg if case.gyro_bias_deg is None
                else case.gyro_bias_deg)
    spans = list(case.rests) + ([(-1.0, case.rest_start)] if case.rest_start else [])
    duration = c.duration
    # the motion time stands still in the rests: the fine motion is made for its span only
    tt_fine = np.arange(int(duration * cb.FINE_HZ)) / cb.FINE_HZ
    mot = np.concatenate([[0.0], np.cumsum(_gate(tt_fine, spans)[:-1]) / cb.FINE_HZ])
    tf, segs, joints = _segments(replace(c, duration=max(mot[-1], 20.0) + 1.0), seed)
    segs, joints = list(segs), list(joints)  # the cached lists stay as made
    kinds = ['hinge']
    if case.elbow_c:
        ch2 = sc.make_chain('elbow', duration=tf[-1] + 1e-3, rate_hz=cb.FINE_HZ, seed=seed + 70)
        n = min(len(tf), len(ch2.t))
        tf, segs = tf[:n], [s[:n] for s in segs]
        segs.append(segs[1] @ np.swapaxes(ch2.R_a[:n], 1, 2) @ ch2.R_b[:n])
        joints.append((np.asarray(ch2.axis_a), np.asarray(ch2.axis_b)))
        kinds.append('elbow')
    slerps = [Slerp(tf, Rotation.from_matrix(R)) for R in segs]
    truth = [(lambda t, s=s: s(np.clip(np.interp(t, tt_fine, mot), tf[0], tf[-1])).as_matrix()) for s in slerps]
    rng = np.random.default_rng(7000 + seed)
    ns = len(segs)
    rates = (list(case.rates) + [case.rates[-1]] * ns)[:ns] if case.rates else [c.rate_hz] * ns
    rec = Recording(list(case.prefixes[:ns]), kinds, joints, truth, [], [], [], [], rates)
    impacts = np.sort(rng.uniform(3.0, duration - 1.0, int(duration / 6.0)))
    for k in range(ns):
        off, ppm = case.clocks[k] if k < len(case.clocks) else (0.0, 0.0)
        n = int(duration * rates[k] * 1.2) + 10
        local = np.cumsum((1.0 / rates[k]) * np.clip(1.0 + c.jitter * rng.standard_normal(n), 0.3, 1.7))
        local = np.round(local * 1e6) * 1e-6
        t = local / (1.0 + 1e-6 * ppm)  # true times: the sensor's clock runs ppm fast
        keep = t < duration - 0.01
        for a, b, who in case.gaps:
            if who == k:
                keep &= ~((t >= a) & (t < b))
        if case.drop and k == 1:
            keep &= rng.random(n) >= case.drop
        t, local = t[keep], local[keep]
        R = truth[k](t)
        bias = np.radians(c.gyro_bias_deg) * rng.uniform(-1, 1, 3)
        gyr, acc, mag = cb._imu(R, t, rng, bias)
        if case.clip_g:
            for ti in impacts:  # a 30 ms shock of 6-12 g in a random direction (the segment's path: not turned)
                d = rng.normal(size=3)
                d *= rng.uniform(6.0, 12.0) * G / np.linalg.norm(d)
                w = (t >= ti) & (t < ti + 0.03)
                acc[w] += np.sin(np.pi * (t[w] - ti) / 0.03)[:, None] * d
            acc = np.clip(acc, -case.clip_g * G, case.clip_g * G)
        rec.true_t.append(t)
        rec.header_ns.append(np.round(1e9 * (T0 + off + local)).astype(np.int64))
        rec.log_ns.append(np.round(1e9 * (T0 + t + LATENCY + rng.uniform(0, 1e-3, len(t)))).astype(np.int64))
        rec.signals.append((gyr, acc, mag))
    return rec


def write_bag(path: Path, case: Case, rec: Recording) -> None:
    """The recording as ``ros2 bag record`` writes it (rosbags' own writer, not the package's)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    IMU, MAG = 'sensor_msgs/msg/Imu', 'sensor_msgs/msg/MagneticField'

    def v3(v):
        return T['geometry_msgs/msg/Vector3'](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    rows = []
    for k, p in enumerate(rec.prefixes):
        order = np.arange(len(rec.log_ns[k]))
        logs = rec.log_ns[k].copy()
        if k == 1 and case.swap_every:
            for i in range(case.swap_every, len(order) - 1, case.swap_every):
                order[i], order[i + 1] = order[i + 1], order[i]
        for j, i in enumerate(order.tolist()):
            rows.append((int(logs[j]), k, i))
            if k == 1 and case.dup_every and i % case.dup_every == 0:
                rows.append((int(logs[j]) + 100_000, k, i))
    rows.sort()
    kw = {}
    if case.storage != 'sqlite3':
        from rosbags.rosbag2 import StoragePlugin
        kw['storage_plugin'] = StoragePlugin[case.storage.upper()]
    with Writer(path, version=8, **kw) as w:
        conns = {}
        for k, p in enumerate(rec.prefixes):
            conns[k, 'imu'] = w.add_connection(f'{p}/{case.topic}', IMU, typestore=ts)
            if case.mag:
                conns[k, 'mag'] = w.add_connection(f'{p}/imu/mag', MAG, typestore=ts)
        for log, k, i in rows:
            g, a, m = (s[i] for s in rec.signals[k])
            if case.nan_every and (i + k * (case.nan_every // 2)) % case.nan_every == 0:
                g = np.full(3, np.nan)
            st = int(rec.header_ns[k][i])
            frame = case.frames[k] if case.frames is not None else rec.prefixes[k].rsplit('/', 1)[-1]
            h = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](
                sec=st // 1_000_000_000, nanosec=st % 1_000_000_000), frame_id=frame)
            if case.own_orientation:  # the IMU's own (9D, here: the truth turned 5 deg) filter output
                q = (Rotation.from_matrix(rec.truth[k](rec.true_t[k][i:i + 1])[0])
                     * Rotation.from_rotvec([0, 0, 0.09])).as_quat()
                cov = [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01]
            elif case.topic == 'imu/data':
                q, cov = (0.0, 0.0, 0.0, 0.0), [-1.0] + [0.0] * 8
            else:
                q, cov = (0.0, 0.0, 0.0, 1.0), [-1.0] + [0.0] * 8
            msg = T[IMU](header=h, orientation=T['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]),
                         orientation_covariance=np.array(cov, float), angular_velocity=v3(g),
                         angular_velocity_covariance=np.zeros(9), linear_acceleration=v3(a),
                         linear_acceleration_covariance=np.zeros(9))
            w.write(conns[k, 'imu'], log, ts.serialize_cdr(msg, IMU))
            if case.mag and i % case.mag_every == 0:
                if case.mag_every > 1:
                    h = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](
                        sec=(st + MAG_OWN_STAMP) // 1_000_000_000, nanosec=(st + MAG_OWN_STAMP) % 1_000_000_000),
                        frame_id=frame)
                    log += MAG_OWN_STAMP
                w.write(conns[k, 'mag'], log, ts.serialize_cdr(T[MAG](
                    header=h, magnetic_field=v3(m), magnetic_field_covariance=np.zeros(9)), MAG))


def specs(rec: Recording, estimate: bool) -> list[str]:
    out = []
    for k, (kind, (ja, jb)) in enumerate(zip(rec.kinds, rec.joints)):
        s = f'{rec.prefixes[k]}:{rec.prefixes[k + 1]}:{kind}'
        if not estimate:
            s += f':{",".join(f"{x:.6f}" for x in ja)}:{",".join(f"{x:.6f}" for x in jb)}'
        out.append(s)
    return out


def command(case: Case, rec: Recording, src: Path, out: Path, smooth: bool) -> list[str]:
    cmd = [sys.executable, '-m', 'wimu_ros.cli', 'process', str(src), str(out), '--method', 'fused',
           '--fused-preset', 'default', '--constraint-mode', case.mode]
    for p in rec.prefixes:
        cmd += ['--prefix', p]
    for s in specs(rec, case.estimate_axes):
        cmd += ['--constraint', s]
    return cmd + (['--smooth'] if smooth else []) + list(case.extra)


def read_outputs(path: Path, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    """(header stamps ns, quaternions) of P/imu/data (test_real_lab's reader)."""
    from test_real_lab import outputs
    s, q = outputs(path, prefix)
    return s.astype(np.int64), q.reshape(-1, 4)


def true_times(rec: Recording, k: int, stamps: np.ndarray) -> np.ndarray:
    """The true time of each output of sensor k (NaN: none found). Its stamp is the header stamp
    moved by a shift (0 when unmoved; ``wimu process``: onto the receive clock, followed batch by
    batch; live: onto the node's receive clock): the outputs are walked in order, each matched to
    the header stamp nearest to it minus the last match's shift, within 0.4 sample periods. As many
    outputs as samples, and the walk not one output per sample: the i-th output (in the bag's
    order, which is the input's) is the i-th sample. A followed drift moves the stamps by a new
    shift at each of ``wimu process``'s batches, so a step of more than 0.4 periods (200 ppm
    over a 20 s batch at 100 Hz: 4 ms; 3000 ppm: back by 0.1 s) left the walk unmatched or
    matched to a neighbour."""
    hs, first = np.unique(rec.header_ns[k], return_index=True)
    tt = rec.true_t[k][first]
    out = _walk(hs, tt, stamps, 0.4e9 / rec.rates[k])
    if len(stamps) == len(hs) and (np.isnan(out).any() or len(np.unique(out)) < len(out)):
        return tt.copy()
    return out


def _walk(hs: np.ndarray, tt: np.ndarray, stamps: np.ndarray, half: float) -> np.ndarray:
    """``true_times``' walk: each output matched to the header stamp nearest to it minus the last
    match's shift, within ``half`` ns (NaN: none)."""
    out = np.full(len(stamps), np.nan)
    if not len(stamps):
        return out
    shift = int(stamps[0]) - int(hs[0])
    for j, s in enumerate(stamps.tolist()):
        x = s - shift
        p = int(np.clip(np.searchsorted(hs, x), 1, len(hs) - 1))
        p = p if abs(hs[p] - x) < abs(hs[p - 1] - x) else p - 1
        if abs(int(hs[p]) - x) < half:
            out[j] = tt[p]
            shift = s - int(hs[p])
    return out


def _at(stamps_ns: np.ndarray, quats: np.ndarray, at_ns: np.ndarray, max_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """quats slerped to at_ns (int ns; where the neighbours are at most max_gap s apart)."""
    s, idx = np.unique(stamps_ns, return_index=True)
    q = quats[idx]
    ok = (at_ns >= s[0]) & (at_ns <= s[-1])
    p = np.clip(np.searchsorted(s, at_ns), 1, len(s) - 1)
    ok &= (s[p] - s[p - 1]) <= max_gap * 1e9
    out = np.full((len(at_ns), 4), np.nan)
    if ok.any():
        ref = float(s[0])
        out[ok] = Slerp((s - ref) * 1e-9, Rotation.from_quat(q))((at_ns[ok] - ref) * 1e-9).as_quat()
    return out, ok


def _rel_err(Rp_true, Rc_true, qp, qc) -> np.ndarray:
    Rp, Rc = Rotation.from_quat(qp).as_matrix(), Rotation.from_quat(qc).as_matrix()
    rel_t = np.swapaxes(Rp_true, 1, 2) @ Rc_true
    rel_e = np.swapaxes(Rp, 1, 2) @ Rc
    return np.degrees(Rotation.from_matrix(np.swapaxes(rel_t, 1, 2) @ rel_e).magnitude())


def score_ours(rec: Recording, out: Path) -> tuple[list[float], dict]:
    got = [read_outputs(out, p) for p in rec.prefixes]
    info = {'finite': all(bool(np.all(np.isfinite(q))) for _, q in got), 'outputs': [len(s) for s, _ in got]}
    res = []
    for k in range(len(rec.joints)):
        (sp, qp), (sc_, qc) = got[k], got[k + 1]
        tc = true_times(rec, k + 1, sc_)
        qpa, ok = _at(sp, qp, sc_, 3.0 / min(rec.rates))
        ok &= np.isfinite(tc) & (np.nan_to_num(tc) >= SKIP_S)
        e = _rel_err(rec.truth[k](tc[ok]), rec.truth[k + 1](tc[ok]), qpa[ok], qc[ok])
        res.append(float(np.sqrt(np.mean(e ** 2))) if len(e) else float('nan'))
        info.setdefault('scored', []).append(int(ok.sum()))
        info.setdefault('unmatched', []).append(int(np.sum(~np.isfinite(tc))))
    return res, info


def score_qmt(rec: Recording) -> list[float]:
    import qmt
    grid_hz = 100.0
    t_lo = max(t[0] for t in rec.true_t)
    t_hi = min(t[-1] for t in rec.true_t)
    tg = np.arange(math.ceil(t_lo * grid_hz), math.floor(t_hi * grid_hz)) / grid_hz
    q6, gy, near = [], [], []
    for k in range(len(rec.prefixes)):
        t = rec.true_t[k]
        g, a, _ = rec.signals[k]
        dts = np.diff(np.concatenate([[t[0] - 1.0 / rec.rates[k]], t]))
        # (the oracle as published: VQF given every accelerometer sample, clipped or not)
        q = FusedMethod(preset='default', detect_clipping=False).batch(a, None, g, dts)['quat6d']
        q6.append(Slerp(t, Rotation.from_quat(q))(tg).as_quat())
        gy.append(np.stack([np.interp(tg, t, g[:, i]) for i in range(3)], axis=1))
        p = np.clip(np.searchsorted(t, tg), 1, len(t) - 1)
        near.append(np.minimum(np.abs(t[p] - tg), np.abs(t[p - 1] - tg)) <= 1.5 / rec.rates[k])
    wxyz = lambda q: np.ascontiguousarray(np.asarray(q)[:, [3, 0, 1, 2]])  # noqa: E731
    xyzw = lambda q: np.asarray(q)[:, [1, 2, 3, 0]]  # noqa: E731
    out = []
    parent = q6[0]
    for k, (kind, (ja, jb)) in enumerate(zip(rec.kinds, rec.joints)):
        if kind == 'hinge':  # one axis for both frames: B turned so that its axis reads as A's
            Rm = Rotation.from_matrix(sc._rot_between(np.asarray(ja), np.asarray(jb)))
            qc = (Rotation.from_quat(q6[k + 1]) * Rm).as_quat()
            res = qmt.headingCorrection(gy[k], Rm.inv().apply(gy[k + 1]), wxyz(parent), wxyz(qc), tg,
                                        np.asarray(ja), None)
            corr = (Rotation.from_quat(xyzw(res[0])) * Rm.inv()).as_quat()
        else:
            res = qmt.headingCorrection(gy[k], gy[k + 1], wxyz(parent), wxyz(q6[k + 1]), tg,
                                        np.stack([ja, jb]), None)
            corr = xyzw(res[0])
        ok = near[k] & near[k + 1] & (tg >= SKIP_S)
        e = _rel_err(rec.truth[k](tg[ok]), rec.truth[k + 1](tg[ok]), parent[ok], corr[ok])
        out.append(float(np.sqrt(np.mean(e ** 2))))
        parent = corr
    return out


def run_case(case: Case, seeds: int, work: Path, smooth: bool = True) -> dict:
    row = {'ours': [], 'smooth': [], 'qmt': [], 'errors': [], 'warnings': set(), 'info': []}
    for seed in range(seeds):
        rec = make(case, seed)
        src = work / f'in{seed}.bag'
        write_bag(src, case, rec)
        try:
            row['qmt'].append(score_qmt(rec))
        except Exception as exc:  # the oracle's own limits (reported, not ours)
            row['qmt'].append([float('nan')] * len(rec.joints))
            row['errors'].append(f'qmt: {type(exc).__name__}: {exc}'[:200])
        for key, sm in (('ours', False), ('smooth', True)):
            if sm and not (smooth and case.smooth):
                continue
            out = work / f'{key}{seed}.bag'
            r = subprocess.run(command(case, rec, src, out, sm), capture_output=True, text=True, timeout=1800,
                               cwd=str(REPO))
            if r.returncode:
                row['errors'].append(f'exit {r.returncode}: {r.stderr.strip().splitlines()[-1][:300]}')
                row[key].append([float('nan')] * len(rec.joints))
                continue
            row['warnings'].update(ln for ln in r.stderr.splitlines() if 'warning' in ln)
            e, info = score_ours(rec, out)
            row[key].append(e)
            row['info'].append(info)
    row['warnings'] = sorted(row['warnings'])
    return row


LIVE_CASES = ('no imu/mag, magfree', 'rates 200 / 286 Hz, own clocks, no mag', 'namespaced /subject1/imu_thigh ...',
              'start held 30 s, axes estimated')
"""``--live``: the cases also run through the live orientation node."""


def run_live(case: Case, seed: int, work: Path) -> tuple[list[float], dict, str]:
    """The case's bag played in real time (``wimu play``) into the orientation node (its own
    process; ``prefixes``, ``constraints``, ``constraint_mode``; with axes to estimate the hold
    ``wimu process`` takes, ``constraint_hold``), its imu/data recorded by ``wimu record`` and
    scored as ``wimu process``'s output. (errors per joint, info, the node's WARN lines)"""
    from conftest import play_through_nodes
    from wimu_ros.bag.processor import ESTIMATED_AXES_HOLD
    rec = make(case, seed)
    src, out = work / f'live_in{seed}.bag', work / f'live{seed}.bag'
    write_bag(src, case, rec)
    quoted = lambda xs: '[' + ','.join(f'"{x}"' for x in xs) + ']'  # noqa: E731
    params = ['method:=fused', 'fused_preset:=default', f'prefixes:={quoted(rec.prefixes)}',
              f'constraints:={quoted(specs(rec, case.estimate_axes))}', f'constraint_mode:={case.mode}']
    if case.estimate_axes:
        params.append(f'constraint_hold:={ESTIMATED_AXES_HOLD}')
    node = ['wimu_ros.nodes.orientation', '--ros-args', *sum((['-p', x] for x in params), [])]
    topics = [f'{p}/imu/data' for p in rec.prefixes]
    root = '/' + rec.prefixes[0].strip('/').split('/')[0] + '/*'
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    log = work / 'node.log'
    play_through_nodes(src, out, [node], set(topics), env, record_args=('--topics', *topics), rate=1.0,
                       topics=root, expect={t: len(rec.true_t[k]) - 10 for k, t in enumerate(topics)})
    e, info = score_ours(rec, out)
    return e, info, str(log)


# ------------------------------------------------ README 'Recordings from other labs: what wimu process takes'

@dataclass(frozen=True)
class LabRow:
    """One row of README's table "Recordings from other labs: what ``wimu process`` takes":
    ``groups`` of (Case, seed) cells, each its own bag and ``wimu process`` run; the values of a
    group are joined by ', ' (its seeds), the groups by ' / '. ``small``: in ``--small`` too
    (each recording cut to ``SMALL_S``)."""

    label: str
    groups: tuple
    small: bool = False


def _cell(name: str, seed: int = 0, **kw) -> tuple:
    return Case(name, **kw), seed


def _gap_cells(t0: float, t1: float, seeds: tuple) -> tuple:
    """2 s / 3 s gaps of both / of B / of A, one cell per seed."""
    whos = (('both', (0, 1)), ('B', (1,)), ('A', (0,)))
    return tuple(tuple(_cell(f'{name} out {t0:g}-{t1:g} s', seed, gaps=tuple((t0, t1, k) for k in ks))
                       for seed in seeds) for name, ks in whos)


SMALL_S = 20.0
"""s: each recording's length in ``--small`` (scored after SKIP_S)."""
_MIN30 = cb.Condition('30 min', duration=1800.0, seeds=1)
OTHER_LABS = (
    LabRow('plain (one clock, data_raw + mag, SQLite)', ((_cell('plain'),),), small=True),
    LabRow('MCAP / only imu/data (its own orientation in it) / own orientation beside data_raw / frame_id '
           '`imu_link` for both',
           ((_cell('MCAP', storage='mcap'),), (_cell('imu/data only', topic='imu/data', own_orientation=True),),
            (_cell('own orientation in data_raw', own_orientation=True),),
            (_cell('frame_id imu_link', frames=('imu_link',) * 3),)), small=True),
    LabRow("B's clock 3 s ahead (receive times right)", ((_cell('B +3 s', clocks=((0.0, 0.0), (3.0, 0.0))),),),
           small=True),
    LabRow("B's clock 3 s ahead and 3000 ppm fast (0.18 s over the 60 s)",
           ((_cell('B +3 s 3000 ppm', clocks=((0.0, 0.0), (3.0, 3000.0))),),)),
    LabRow("30 min, B's clock 2 s ahead and 0 / 50 / 200 ppm fast, a 20 s still span (600-620 s)",
           tuple((_cell(f'30 min, B +2 s {ppm:g} ppm', base=_MIN30, clocks=((0.0, 0.0), (2.0, ppm)),
                        rests=((600.0, 620.0),)),) for ppm in (0.0, 50.0, 200.0))),
    LabRow('B out 25-30 s', ((_cell('B out 25-30 s', gaps=((25.0, 30.0, 1),)),),)),
    LabRow('A out 25-30 s (scored where both have samples)', ((_cell('A out 25-30 s', gaps=((25.0, 30.0, 0),)),),)),
    LabRow('both out 20-22 s, then B 40-41 s', ((_cell('both 2 s, B 1 s', gaps=(
        (20.0, 22.0, 0), (20.0, 22.0, 1), (40.0, 41.0, 1))),),)),
    LabRow('2 s gaps (30-32 s) of both / of B / of A, seeds 1 and 2', _gap_cells(30.0, 32.0, (1, 2))),
    LabRow('3 s gaps (30-33 s) of both / of B / of A, seeds 0 and 1', _gap_cells(30.0, 33.0, (0, 1))),
    LabRow('A at 100 Hz, B at 120 Hz / 400 Hz with the magnetometer at 100 Hz (every 4th sample, stamped 1 ms '
           'after it)', ((_cell('100 / 120 Hz', rates=(100.0, 120.0)),),
                         (_cell('400 Hz, mag every 4th', base=cb.Condition('400 Hz', rate_hz=400.0), mag_every=4),))),
    LabRow("B's messages: duplicate stamps every 50th / every 50th pair swapped",
           ((_cell('dup 50', dup_every=50),), (_cell('swap 50', swap_every=50),))),
    LabRow("NaN in the gyro of every 500th sample (A's and B's at different ones)",
           ((_cell('NaN gyro 500', nan_every=500),),)),
    # the paragraph "Not fixed" under the table
    LabRow('gyro bias up to 2 deg/s per axis (0.5 in the other rows)', ((_cell('bias 2', gyro_bias_deg=2.0),),)),
    LabRow('axes estimated (first 20 s), the start held (`--reference-window 0 2`)',
           ((_cell('axes estimated, held', estimate_axes=True, extra=('--reference-window', '0', '2')),),)),
    LabRow('10 min, a 20 s still span (300-320 s), axes estimated',
           ((_cell('10 min, still, estimated', base=cb.Condition('10 min', duration=600.0, seeds=1),
                   rests=((300.0, 320.0),), estimate_axes=True),),)),
)
"""``--other-labs``: README's table, every cell 60 s at 100 Hz of constraint.py's hinge motion (axes
given, magfree, the causal ``wimu process``) unless its row says otherwise."""


def lab_cell(case: Case, seed: int, work: Path, checkouts: dict, say=None) -> dict:
    """One cell: the bag written once, then ``wimu process`` of each checkout (name -> repository),
    each run by benchmarks/memory.py's launcher (its CPU seconds and peak RSS its own); ``say``:
    a line after each step (long recordings)."""
    import time
    import memory
    say = say or (lambda text: None)
    t0 = time.monotonic()
    rec = make(case, seed)
    src = work / 'in.bag'
    write_bag(src, case, rec)
    say(f'    made and written in {time.monotonic() - t0:.0f} s')
    out = {}
    for name, repo in checkouts.items():
        dst = work / f'out_{name}.bag'
        t0 = time.monotonic()
        run = memory.measured_run(command(case, rec, src, dst, False), dict(os.environ, PYTHONPATH=str(repo)),
                                  cwd=repo, tail_chars=1_000_000)
        rc, err = run['returncode'], run['stderr']
        got = {'exit': rc, 'cpu_s': run['cpu_seconds'], 'peak_rss_mib': run['peak_rss_kib'] / 1024.0,
               'warnings': [ln for ln in err.splitlines() if 'warning' in ln],
               'samples': [len(t) for t in rec.true_t]}
        if rc:
            got.update(rmse=float('nan'), said=(err.strip().splitlines() or [''])[-1][:300])
        else:
            t1 = time.monotonic()
            e, info = score_ours(rec, dst)
            got.update(rmse=e[0], info=info)
            say(f'    {name}: wimu process {t1 - t0:.0f} s, scored in {time.monotonic() - t1:.0f} s')
        out[name] = got
    return out


def _lab_text(cells: list) -> str:
    if cells[0]['exit']:
        return f'exit {cells[0]["exit"]}'
    return ', '.join('exit %d' % c['exit'] if c['exit'] else f'{c["rmse"]:.2f}' for c in cells)


def _git(repo: Path) -> str:
    r = subprocess.run(['git', '-C', str(repo), 'rev-parse', '--short', 'HEAD'], capture_output=True, text=True)
    return r.stdout.strip() or '?'


def other_labs(small: bool = False, rows: Optional[str] = None, before: Optional[Path] = None,
               progress=None) -> dict:
    """README's table "Recordings from other labs": each cell's bag through ``wimu process`` of this
    checkout (and of ``before``, another checkout), progress on stderr. Returns the rows' results."""
    import time
    progress = progress or (lambda text: print(text, file=sys.stderr, flush=True))
    checkouts = {'now': REPO} | ({'before': Path(before).resolve()} if before else {})
    todo = [r for r in OTHER_LABS if (r.small or not small) and (not rows or rows in r.label)]
    total = sum(len(g) for r in todo for g in r.groups)
    t_start, done, result = time.monotonic(), 0, {}
    for r in todo:
        groups = []
        for g in r.groups:
            cells = []
            for case, seed in g:
                if small:
                    case = replace(case, base=replace(case.base, duration=SMALL_S))
                done += 1
                progress(f'[{done}/{total}] {r.label[:60]}: {case.name}, seed {seed}, {case.base.duration:g} s ...')
                t0 = time.monotonic()
                with tempfile.TemporaryDirectory(prefix='wimu-other-labs-') as tmp:
                    cell = lab_cell(case, seed, Path(tmp), checkouts,
                                    progress if case.base.duration > 300 else None)
                cells.append(cell)
                progress('    ' + '; '.join(f'{k}: {"exit %d" % c["exit"] if c["exit"] else "%.2f deg" % c["rmse"]}'
                                            f' ({c["cpu_s"]:.1f} s CPU, {c["peak_rss_mib"]:.0f} MiB)'
                                            for k, c in cell.items())
                         + f'; {time.monotonic() - t0:.0f} s, {(time.monotonic() - t_start) / 60:.1f} min in all')
            groups.append(cells)
        result[r.label] = groups
    return result


def print_other_labs(result: dict, before: Optional[Path], load: tuple) -> None:
    names = ['before', 'now'] if before else ['now']
    day, t0 = _utc(load[0])
    print(f'Measured {day} {t0}-{_utc(load[1])[1]} UTC, load average {load[2]:.1f}-{load[3]:.1f} '
          f'({os.cpu_count()} CPUs; accuracy does not depend on it), main {_git(REPO)}'
          + (f', before: {_git(Path(before))}' if before else '') + ':')
    print()
    print('| recording | ' + ' | '.join(names) + ' |')
    print('|---|' + '---|' * len(names))
    for label, groups in result.items():
        print(f'| {label} | ' + ' | '.join(' / '.join(_lab_text([c[n] for c in g]) for g in groups)
                                            for n in names) + ' |')
    print()
    for label, groups in result.items():
        for g in groups:
            for cell in g:
                for n in names:
                    c = cell[n]
                    for w in dict.fromkeys(c['warnings']):
                        print(f'  {n}: {label[:40]}: {w[:240]}')
                    if c['exit']:
                        print(f'  {n}: {label[:40]}: exit {c["exit"]}: {c["said"]}')
                    elif not c['info']['finite']:
                        print(f'  {n}: {label[:40]}: NON-FINITE output')
    long = [(label, n, c) for label, groups in result.items() for g in groups for cell in g for n, c in cell.items()
            if 'info' in c and max(c['info']['outputs']) > 50_000]
    for label, n, c in long:
        print(f'  {n}: {label[:50]}: wimu process {c["cpu_s"]:.1f} s CPU, peak RSS {c["peak_rss_mib"]:.0f} MiB '
              f'(outputs {c["info"]["outputs"]})')


def _utc(t: float) -> tuple[str, str]:
    """(date, HH:MM) UTC of a time.time()."""
    import time
    return time.strftime('%Y-%m-%d', time.gmtime(t)), time.strftime('%H:%M', time.gmtime(t))


def _rms(v) -> str:
    a = np.array(v, float)
    if a.size == 0:
        return '-'
    if np.all(np.isnan(a)):
        return 'fail'
    return ' / '.join(f'{x:.2f}' for x in np.sqrt(np.nanmean(a ** 2, axis=0)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--rows', metavar='TEXT', help='only the cases whose name contains TEXT')
    ap.add_argument('--seeds', type=int, default=None)
    ap.add_argument('--no-smooth', action='store_true')
    ap.add_argument('--live', action='store_true', help=f'also live: {", ".join(LIVE_CASES)} (seed 0, real time)')
    ap.add_argument('--json', metavar='FILE')
    ap.add_argument('--no-matrix', action='store_true', help='only the live cases')
    ap.add_argument('--other-labs', action='store_true', help="README's table 'Recordings from other labs: what "
                    "wimu process takes' (OTHER_LABS; markdown on stdout, progress on stderr); not the matrix")
    ap.add_argument('--small', action='store_true', help=f'--other-labs: only its first rows, {SMALL_S:g} s each')
    ap.add_argument('--before', metavar='CHECKOUT', type=Path,
                    help='--other-labs: also run each bag through the wimu process of this checkout (a column)')
    args = ap.parse_args(argv)
    if args.other_labs:
        import time
        t0, l0 = time.time(), os.getloadavg()[0]
        res = other_labs(args.small, args.rows, args.before)
        l1 = os.getloadavg()[0]
        print_other_labs(res, args.before, (t0, time.time(), min(l0, l1), max(l0, l1)))
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=1, default=str))
        return 0
    result: dict = {}
    load0 = os.getloadavg()[0]
    if args.live:
        print('live orientation node (wimu play in real time, seed 0): RMSE deg after 10 s per joint')
        for name in LIVE_CASES:
            case = next(c for c in CASES if c.name == name)
            if args.rows and args.rows not in name:
                continue
            with tempfile.TemporaryDirectory(prefix='wimu-robust-live-') as tmp:
                e, info, _ = run_live(case, 0, Path(tmp))
            result[f'live: {name}'] = {'ours': e, 'info': info}
            print(f'{name:45s} | live {" / ".join(f"{x:.2f}" for x in e)}  (outputs {info["outputs"]}, '
                  f'finite {info["finite"]})', flush=True)
    if not args.no_matrix:
        print('case | qmt (true axes) | wimu process (causal) | --smooth   (RMSE deg after 10 s; per joint)')
    for case in () if args.no_matrix else CASES:
        if args.rows and args.rows not in case.name:
            continue
        with tempfile.TemporaryDirectory(prefix='wimu-robust-') as tmp:
            row = run_case(case, args.seeds or case.base.seeds, Path(tmp), not args.no_smooth)
        result[case.name] = row
        print(f'{case.name:45s} | {_rms(row["qmt"]):>12s} | {_rms(row["ours"]):>12s} | {_rms(row["smooth"]):>12s}'
              + (f'  ERR {row["errors"]}' if row['errors'] else ''), flush=True)
        for w in row['warnings'][:6]:
            print(f'    {w[:220]}')
        bad = [i for i in row['info'] if not i['finite']]
        if bad:
            print('    NON-FINITE output')
    print(f'load average at start {load0:.2f}, at end {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs)')
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == '__main__':
    sys.exit(main())
