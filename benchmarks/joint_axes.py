#!/usr/bin/env python3
"""Joint-axis self-calibration (core.joint_axes): axis errors vs motion duration and noise.

Experiments (seeded, deterministic; every sensor strapped at a uniformly random
rotation; 100 Hz; no orientations given, so VQF 6D runs inside):

- ``simulator``: ``core.simulate`` fast ``free`` motion (after its start rest)
  of the arm (elbow) and of the hinge chain, with no soft tissue and with the
  simulator's default soft tissue (3 deg RMS wobble, 2 mm, 0.3-3 Hz); the
  Shimmer2r counts converted back to SI (noise and quantisation included).
  Durations 10, 20 and 30 s.
- ``noise``: ``core.twoseg`` random smooth motion, 20 s, sensors 3-4 cm off
  the segment axis, at several gyro noise / gyro bias / soft-tissue levels.
- ``sweep``: the elbow with 3 deg RMS soft tissue after 20 s (the issue's target
  case) over ``--sweep`` seeds (default 20): each seed's error of both axes, the
  median and the worst seed; the same over as many held-out seeds from 100 on
  (``holdout``: nothing is tuned on them). Each seed's error split into the two
  weakly observed directions (the flexion axis tilted towards the forearm's mean
  direction in the upper-arm sensor, the pronation axis towards the flexion axis'
  mean direction in the forearm sensor: with ``c``, the cosine of the angle between
  the axes, they change the residuals almost alike) and the rest.
- ``carry``: ``core.twoseg.make_chain`` elbows (sensors on the segments, 20 s, no soft
  tissue) whose axes are 10 and 20 deg off perpendicular: what the elbow fit's prior
  on that angle (``core.joint_axes.CARRY_PRIOR``, centred on 90 deg) costs.
- ``angles``: on ``simulator`` (20 s), the elbow flexion and forearm rotation
  (``core.arm.joint_angles``) from the true sensor orientations and the
  mountings ``core.joint_axes.elbow_mounting`` builds from the estimated
  axes, RMSE after removing each angle's constant offset.

Per cell: the median and the largest error over the seeds of the worse of the
two axes (deg, signs included: a flipped axis counts 180 deg), how many
estimates said ok, and the mean time per estimate. Target (issue 17): axes
within 2 deg of the true ones on the simulator after 20 s: checked without soft tissue
(the exit status: 1 when missed) and reported for the sweep with 3 deg of it (the worst
seed). Tables on stdout, everything to ``--json FILE``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from wimu_ros.core import arm, frames, twoseg  # noqa: E402
from wimu_ros.core import joint_axes as jx  # noqa: E402

RATE = 100.0
DURATIONS = (10.0, 20.0, 30.0)
SOFT = (0.0, 3.0)
SWEEP_SEEDS = 20
HOLDOUT_START = 100
SWEEP_SOFT = 3.0
CARRY_DEG = (10.0, 20.0)
NOISE_LEVELS = (  # gyro noise rad/s, gyro bias rad/s, soft tissue deg RMS
    (0.005, 0.0, 0.0), (0.01, 0.02, 0.0), (0.03, 0.05, 0.0), (0.01, 0.02, 1.5), (0.01, 0.02, 3.0))
TARGET_DEG = 2.0


def deg(a, b) -> float:
    return math.degrees(math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0))))


def one(joint: str, ga, gb, fa, fb, truth) -> dict:
    f = jx.estimate_hinge_axes if joint == 'hinge' else jx.estimate_elbow_axes
    t0 = time.perf_counter()
    e = f(ga, gb, fa, fb, RATE)
    dt = time.perf_counter() - t0
    return {'err_a': deg(e.axis_a, truth[0]), 'err_b': deg(e.axis_b, truth[1]), 'ok': bool(e.ok),
            'excitation': e.excitation, 'rms': e.rms_residual, 'seconds': dt, 'message': e.message,
            'estimate': e}


def cell(rows: list[dict]) -> dict:
    worst = [max(r['err_a'], r['err_b']) for r in rows]
    return {'median_deg': float(np.median(worst)), 'max_deg': float(np.max(worst)),
            'ok': sum(r['ok'] for r in rows), 'n': len(rows), 'seconds': float(np.mean([r['seconds'] for r in rows]))}


def rmse_after_offset(est, truth) -> float:
    err = frames.wrap_pi(np.asarray(est) - np.asarray(truth))
    err = frames.wrap_pi(err - math.atan2(float(np.mean(np.sin(err))), float(np.mean(np.cos(err)))))
    return math.degrees(float(np.sqrt(np.mean(err ** 2))))


def line_deg(a, b) -> float:
    """Angle between two axes as lines (the chains' truth has no sign convention)."""
    return min(deg(a, b), deg(-np.asarray(a), b))


def weak_split(p: twoseg.SimulatedPair, e) -> dict:
    """Signed parts (deg) of each axis' error along its weakly observed direction
    (``SimulatedPair.weak_directions``) and across it."""
    out = {}
    for key, axis, est, along in zip('ab', (p.axis_a, p.axis_b), (e.axis_a, e.axis_b), p.weak_directions()):
        d = np.asarray(est) - axis
        out[f'weak_{key}'] = math.degrees(float(d @ along))
        out[f'across_{key}'] = math.degrees(float(d @ np.cross(axis, along)))
    return out


def sweep(n_seeds: int, start: int = 0) -> dict:
    """The elbow, SWEEP_SOFT deg RMS soft tissue, 20 s, seeds start .. start + n_seeds - 1."""
    rows = []
    for seed in range(start, start + n_seeds):
        p = twoseg.simulated_pair('arm', seed, SWEEP_SOFT, 20.0, RATE)
        r = one('elbow', p.gyr_a, p.gyr_b, p.acc_a, p.acc_b, (p.axis_a, p.axis_b))
        r.update(weak_split(p, r.pop('estimate')))
        r['seed'] = seed
        rows.append(r)
        print(f'  sweep elbow soft {SWEEP_SOFT:g} 20 s seed {seed}: {r["err_a"]:.2f} / {r["err_b"]:.2f} deg '
              f'ok={r["ok"]}', file=sys.stderr)
    worst = [max(r['err_a'], r['err_b']) for r in rows]
    k = int(np.argmax(worst))
    return {'rows': rows, **cell(rows), 'worst_seed': rows[k]['seed'],
            'within_target': sum(w <= TARGET_DEG for w in worst)}


def carry(seeds) -> dict:
    out = {}
    for c in CARRY_DEG:
        rows = []
        for seed in seeds:
            d = twoseg.make_chain('elbow', 20.0, RATE, seed=seed, carry_deg=c)
            r = one('elbow', d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, (d.axis_a, d.axis_b))
            e = r.pop('estimate')
            r['err_a'], r['err_b'] = line_deg(e.axis_a, d.axis_a), line_deg(e.axis_b, d.axis_b)
            rows.append(r)
        out[f'{c:g}'] = cell(rows)
        print(f'  carry {c:g} deg: {out[f"{c:g}"]}', file=sys.stderr)
    return out


def run(quick: bool, n_sweep: int = SWEEP_SEEDS) -> dict:
    seeds = range(2 if quick else 6)
    out: dict = {'simulator': {}, 'noise': {}, 'angles': {}}
    for chain, joint in (('arm', 'elbow'), ('hinge', 'hinge')):
        for soft in SOFT:
            for dur in ((20.0,) if quick else DURATIONS):
                rows = []
                for seed in seeds:
                    p = twoseg.simulated_pair(chain, seed, soft, dur, RATE)
                    s, k, names = p.session, p.first, p.names
                    r = one(joint, p.gyr_a, p.gyr_b, p.acc_a, p.acc_b, (p.axis_a, p.axis_b))
                    if joint == 'elbow' and dur == 20.0:
                        e = r['estimate']
                        tr = s.truth()
                        Mu, Mf = jx.elbow_mounting(e.axis_a, e.axis_b, e.long_axis_a)
                        a = arm.joint_angles(tr[names[0]].R[k:] @ Mu, tr[names[1]].R[k:] @ Mf)
                        b = arm.joint_angles(tr[names[0]].R[k:] @ tr[names[0]].mounting,
                                             tr[names[1]].R[k:] @ tr[names[1]].mounting)
                        out['angles'].setdefault(f'soft {soft:g}', []).append(
                            {'flexion_deg': rmse_after_offset(a[:, 3], s.angles[k:, 3]),
                             'forearm_rotation_deg': rmse_after_offset(a[:, 4], s.angles[k:, 4]),
                             'true_mounting_flexion_deg': rmse_after_offset(b[:, 3], s.angles[k:, 3]),
                             'true_mounting_forearm_rotation_deg': rmse_after_offset(b[:, 4], s.angles[k:, 4])})
                    r.pop('estimate')
                    rows.append(r)
                    print(f'  simulator {joint} soft {soft:g} {dur:g} s seed {seed}: {r["err_a"]:.2f} / '
                          f'{r["err_b"]:.2f} deg ok={r["ok"]}', file=sys.stderr)
                out['simulator'][f'{joint}|{soft:g}|{dur:g}'] = cell(rows)
    for joint in ('elbow', 'hinge'):
        for noise, bias, soft in NOISE_LEVELS:
            rows = []
            for seed in seeds:
                d = twoseg.make(joint, 20.0, RATE, seed=100 + seed, gyro_noise=noise, gyro_bias=bias,
                                soft_tissue_deg=soft)
                r = one(joint, d.gyr_a, d.gyr_b, d.acc_a, d.acc_b, (d.axis_a, d.axis_b))
                r.pop('estimate')
                rows.append(r)
            out['noise'][f'{joint}|{noise:g}|{bias:g}|{soft:g}'] = cell(rows)
            print(f'  noise {joint} {noise:g} {bias:g} {soft:g}: {out["noise"][f"{joint}|{noise:g}|{bias:g}|{soft:g}"]}',
                  file=sys.stderr)
    out['sweep'] = sweep(n_sweep)
    out['holdout'] = sweep(n_sweep, HOLDOUT_START)
    out['carry'] = carry(seeds)
    clean = [out['simulator'][f'{j}|0|20'] for j in ('elbow', 'hinge')]
    out['target'] = {'what': f'axes within {TARGET_DEG:g} deg after 20 s on the simulator (no soft tissue)',
                     'worst_deg': max(c['max_deg'] for c in clean),
                     'met': all(c['max_deg'] <= TARGET_DEG and c['ok'] == c['n'] for c in clean)}
    return out


def tables(res: dict, quick: bool) -> str:
    lines = ['Joint-axis self-calibration: worse axis error over the seeds, median / max (deg), ok count',
             f'(random straps, 100 Hz, VQF 6D inside; machine load {os.getloadavg()[0]:.1f} at the end)', '',
             'core.simulate fast free motion:',
             f'  {"joint":6} {"soft tissue":>11} ' + ''.join(f'{f"{d:g} s":>22}' for d in
                                                           ((20.0,) if quick else DURATIONS)) + f'{"s/estimate":>12}']
    for joint in ('elbow', 'hinge'):
        for soft in SOFT:
            cells = [res['simulator'][f'{joint}|{soft:g}|{d:g}'] for d in ((20.0,) if quick else DURATIONS)]
            lines.append(f'  {joint:6} {f"{soft:g} deg":>11} ' + ''.join(
                f'{c["median_deg"]:>8.2f} / {c["max_deg"]:5.2f} ({c["ok"]}/{c["n"]})' for c in cells)
                + f'{cells[-1]["seconds"]:>12.2f}')
    lines += ['', 'core.twoseg random motion, 20 s (gyro noise rad/s, gyro bias rad/s, soft tissue deg RMS):',
              f'  {"joint":6} {"noise":>6} {"bias":>6} {"soft":>5} {"median / max (ok)":>22}']
    for joint in ('elbow', 'hinge'):
        for noise, bias, soft in NOISE_LEVELS:
            c = res['noise'][f'{joint}|{noise:g}|{bias:g}|{soft:g}']
            lines.append(f'  {joint:6} {noise:>6g} {bias:>6g} {soft:>5g} '
                         f'{c["median_deg"]:>10.2f} / {c["max_deg"]:5.2f} ({c["ok"]}/{c["n"]})')
    lines += ['', 'Elbow angles from the true sensor orientations (core.simulate, 20 s), RMSE after offset,',
              'mean / max (deg), with the mountings from the estimated axes [and the true mountings: the',
              "sensors' own wobble on the tissue]:"]
    for key, rows in res['angles'].items():
        def mm(k):
            v = [r[k] for r in rows]
            return f'{np.mean(v):.2f} / {np.max(v):.2f}'
        lines.append(f'  {key:8} flexion {mm("flexion_deg")} [{mm("true_mounting_flexion_deg")}]   forearm rotation '
                     f'{mm("forearm_rotation_deg")} [{mm("true_mounting_forearm_rotation_deg")}]')
    sw = res['sweep']
    for name, part in (('', sw), ('held-out ', res['holdout'])):
        lines += ['', f'Elbow, {SWEEP_SOFT:g} deg RMS soft tissue, 20 s, over {part["n"]} {name}seeds: axis A / axis B '
                  '(deg) per seed:']
        lines += ['  ' + '  '.join(f'{r["seed"]}: {r["err_a"]:.2f} / {r["err_b"]:.2f}' for r in part['rows'][i:i + 5])
                  for i in range(0, len(part['rows']), 5)]
        lines.append(f'  worse axis median {part["median_deg"]:.2f}, worst {part["max_deg"]:.2f} deg (seed '
                     f'{part["worst_seed"]}); {part["within_target"]} of {part["n"]} seeds within {TARGET_DEG:g} deg; '
                     f'ok {part["ok"]}/{part["n"]}')
        lines += [f'  seed {r["seed"]}: A {r["weak_a"]:+.2f} along its weak direction, {r["across_a"]:+.2f} across; '
                  f'B {r["weak_b"]:+.2f} along, {r["across_b"]:+.2f} across'
                  for r in part['rows'] if max(r['err_a'], r['err_b']) > TARGET_DEG]
    lines += ['', "core.twoseg.make_chain elbows (20 s, no soft tissue), the axes' angle off 90 deg, "
              'worse axis median / max (deg):']
    lines += [f'  {c} deg off: {v["median_deg"]:.2f} / {v["max_deg"]:.2f} ({v["ok"]}/{v["n"]})'
              for c, v in res['carry'].items()]
    t = res['target']
    lines += ['', f'target: {t["what"]}: worst {t["worst_deg"]:.2f} deg -> {"met" if t["met"] else "MISSED"}',
              f'target with {SWEEP_SOFT:g} deg RMS soft tissue (reported): worst seed {sw["max_deg"]:.2f} deg -> '
              f'{"met" if sw["max_deg"] <= TARGET_DEG else "MISSED"}; held-out seeds: worst '
              f'{res["holdout"]["max_deg"]:.2f} deg']
    return '\n'.join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--quick', action='store_true', help='2 seeds, 20 s only')
    p.add_argument('--sweep', type=int, default=None, metavar='N',
                   help=f'seeds of the soft-tissue elbow sweep (default {SWEEP_SEEDS}; --quick: 4)')
    p.add_argument('--json', metavar='FILE', help='write the results to FILE')
    args = p.parse_args(argv)
    if args.sweep is not None and args.sweep < 1:
        p.error(f'argument --sweep: expected a positive number of seeds, got {args.sweep}')
    t0 = time.perf_counter()
    res = run(args.quick, args.sweep or (4 if args.quick else SWEEP_SEEDS))
    res['seconds'] = time.perf_counter() - t0
    res['load_average_end'] = os.getloadavg()
    print(tables(res, args.quick))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + '\n')
    return 0 if res['target']['met'] else 1


if __name__ == '__main__':
    raise SystemExit(main())
