#!/usr/bin/env python3
"""Orientation accuracy of the package's methods on BROAD trials (real IMU, optical truth).

For every ``*.hdf5`` trial in ``--data`` (default ../shared/broad beside the repo)
this runs each method over the whole trial and prints the dataset's official
metric (README there): RMS of the total, heading and inclination error of
``q_est * conj(q_ref)`` over the ``movement`` samples, per trial and per group
(plain mean of the group's trials that are present; groups from trials.json).

Methods: the package's ``paper``, ``ecompass``, ``fused`` (``core.orientation``)
and two references computed with the ``vqf`` package itself, with its defaults:
``vqf`` (``vqf.VQF(Ts).updateBatch``, the causal filter ``fused`` wraps) and
``vqf_offline`` (``vqf.offlineVQF``, acausal). Target: ``fused`` within 0.3 deg
total RMSE of ``vqf`` on every trial (exit status 1 when missed).

``paper`` and ``ecompass`` average their inputs over ``history_size`` samples;
to average over the same time as N = 5 at the WIMU's 20 Hz (0.25 s), the
window is ``round(--window-s * rate)`` samples (71 at 285.7 Hz) unless
``--history-size`` is given. ``paper`` needs the magnetic inclination: by
default each trial's median dip angle of its own field (angle of the
magnetometer reading below the accelerometer's horizontal plane), or
``--inclination-deg``. BROAD's magnetometer is microtesla; the methods get tesla.

Progress goes to stderr, the tables to stdout, everything to ``--json FILE``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import vqf

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from wimu_ros.core.evaluate import broad_rmse, group_means, wxyz_to_xyzw  # noqa: E402
from wimu_ros.core.orientation import make_method  # noqa: E402

DEFAULT_DATA = REPO.parent / 'shared' / 'broad'
PACKAGE_METHODS = ('paper', 'ecompass', 'fused')
REFERENCE_METHODS = ('vqf', 'vqf_offline')
ALL_METHODS = PACKAGE_METHODS + REFERENCE_METHODS
TARGET_DEG = 0.3
MICROTESLA = 1e-6
DATASETS = {'imu_acc': 3, 'imu_gyr': 3, 'imu_mag': 3, 'opt_quat': 4, 'movement': 0}


class TrialError(Exception):
    """A trial file that cannot be used (names the file and dataset)."""


@dataclass(frozen=True)
class Trial:
    """One BROAD trial in the package's units and quaternion order."""

    name: str
    rate: float            # Hz
    accel: np.ndarray      # (n, 3) m/s^2
    gyro: np.ndarray       # (n, 3) rad/s
    mag: np.ndarray        # (n, 3) tesla
    reference: np.ndarray  # (n, 4) x, y, z, w sensor -> ENU, NaN where markers were lost
    movement: np.ndarray   # (n,) bool


def load_trial(path: Path, start: int = 0, stop: int | None = None) -> Trial:
    """Read one trial (optionally the sample slice start:stop), checking every dataset's shape."""
    try:
        f = h5py.File(path, 'r')
    except OSError as exc:
        raise TrialError(f'{path}: not a readable HDF5 file ({exc})') from exc
    with f:
        data = {}
        for key, width in DATASETS.items():
            if key not in f:
                raise TrialError(f'{path}: dataset {key!r} missing (has {", ".join(sorted(f))})')
            a = np.asarray(f[key][start:stop])
            want = (a.shape[0], width) if width else (a.shape[0],)
            if a.shape != want:
                raise TrialError(f'{path}: dataset {key!r} has shape {a.shape}, expected {want}')
            data[key] = a
        if 'sampling_rate' not in f.attrs:
            raise TrialError(f'{path}: attribute sampling_rate missing')
        rate = float(f.attrs['sampling_rate'])
    lengths = {k: len(v) for k, v in data.items()}
    if len(set(lengths.values())) != 1:
        raise TrialError(f'{path}: datasets differ in length: {lengths}')
    if not rate > 0:
        raise TrialError(f'{path}: sampling_rate {rate} is not positive')
    return Trial(path.stem, rate,
                 np.ascontiguousarray(data['imu_acc'], dtype=float),
                 np.ascontiguousarray(data['imu_gyr'], dtype=float),
                 np.ascontiguousarray(data['imu_mag'], dtype=float) * MICROTESLA,
                 wxyz_to_xyzw(data['opt_quat']),
                 data['movement'].astype(bool))


def median_dip_deg(trial: Trial) -> float:
    """Median angle (deg) of the magnetic field below the horizontal plane given by the accelerometer."""
    up = trial.accel / np.linalg.norm(trial.accel, axis=1, keepdims=True)
    m = trial.mag / np.linalg.norm(trial.mag, axis=1, keepdims=True)
    return float(np.degrees(np.nanmedian(np.arcsin(np.clip(-np.sum(up * m, axis=1), -1.0, 1.0)))))


def estimate(method: str, trial: Trial, history_size: int, inclination_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(quat (n, 4) x, y, z, w, valid (n,)) of one method over the whole trial."""
    dt = 1.0 / trial.rate
    if method == 'vqf':
        q = vqf.VQF(dt).updateBatch(trial.gyro, trial.accel, trial.mag)['quat9D']
        return wxyz_to_xyzw(q), np.ones(len(q), dtype=bool)
    if method == 'vqf_offline':
        q = vqf.offlineVQF(trial.gyro, trial.accel, trial.mag, dt)['quat9D']
        return wxyz_to_xyzw(q), np.ones(len(q), dtype=bool)
    m = make_method(method, history_size=history_size, magnetic_inclination_deg=inclination_deg)
    out = m.batch(trial.accel, trial.mag, trial.gyro, dt)
    return np.asarray(out['quat']), np.asarray(out['valid'], dtype=bool)


def evaluate_trial(trial: Trial, methods: list[str], history_size: int,
                   inclination_deg: float) -> dict[str, dict]:
    """Per method: total/heading/inclination RMSE (deg), invalid movement samples, run time (s)."""
    results = {}
    for method in methods:
        t0 = time.perf_counter()
        quat, valid = estimate(method, trial, history_size, inclination_deg)
        seconds = time.perf_counter() - t0
        rmse = broad_rmse(quat, trial.reference, trial.movement)
        results[method] = {**{k: float(np.degrees(v)) for k, v in rmse.items()},
                           'invalid_movement_samples': int(np.sum(~valid & trial.movement)),
                           'seconds': seconds}
    return results


def trial_groups(trials_json: Path, present: list[str]) -> dict[str, list[str]]:
    """Group name -> present trials, in trials.json's group order (empty groups left out)."""
    doc = json.loads(trials_json.read_text())
    groups: dict[str, list[str]] = {g['name']: [] for g in doc['groups']}
    for name in present:
        if name not in doc['trials']:
            raise TrialError(f'{trials_json}: trial {name!r} not listed')
        for g in doc['trials'][name]['groups']:
            groups.setdefault(g, []).append(name)
    return {g: names for g, names in groups.items() if names}


def _table(rows: list[tuple[str, str, dict]], first: str) -> str:
    width = max(len(first), *(len(r[0]) for r in rows))
    head = f'{first:<{width}}  {"method":<11}  {"total":>7}  {"heading":>7}  {"incl.":>7}'
    lines = [head, '-' * len(head)]
    previous = None
    for label, method, r in rows:
        shown = label if label != previous else ''
        previous = label
        lines.append(f'{shown:<{width}}  {method:<11}  {r["total"]:7.2f}  {r["heading"]:7.2f}  '
                     f'{r["inclination"]:7.2f}')
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; 0 when the fused target holds (or is not measured), 1 when missed, 2 on bad input."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--data', type=Path, default=DEFAULT_DATA, help=f'BROAD folder (default {DEFAULT_DATA})')
    parser.add_argument('--json', type=Path, metavar='FILE', help='write all results as JSON')
    parser.add_argument('--methods', default=','.join(ALL_METHODS),
                        help=f'comma-separated, from {",".join(ALL_METHODS)} (default all)')
    parser.add_argument('--window-s', type=float, default=0.25,
                        help='averaging window of paper/ecompass in seconds (default 0.25 = N 5 at 20 Hz)')
    parser.add_argument('--history-size', type=int, help='averaging window in samples (overrides --window-s)')
    parser.add_argument('--inclination-deg', type=float,
                        help="paper's magnetic inclination (default: each trial's median dip angle)")
    args = parser.parse_args(argv)

    methods = [m.strip() for m in args.methods.split(',') if m.strip()]
    unknown = [m for m in methods if m not in ALL_METHODS]
    if unknown or not methods:
        parser.error(f'unknown method(s) {unknown}; choose from {", ".join(ALL_METHODS)}')
    paths = sorted(args.data.glob('*.hdf5'))
    if not paths:
        print(f'broad: no *.hdf5 trials in {args.data}', file=sys.stderr)
        return 2

    per_trial: dict[str, dict] = {}
    settings: dict[str, dict] = {}
    failed: dict[str, str] = {}
    for i, path in enumerate(paths, 1):
        t0 = time.perf_counter()
        try:
            trial = load_trial(path)
        except TrialError as exc:
            failed[path.stem] = str(exc)
            print(f'[{i}/{len(paths)}] {path.stem}: skipped: {exc}', file=sys.stderr)
            continue
        history = args.history_size or max(1, round(args.window_s * trial.rate))
        dip = median_dip_deg(trial)
        inclination = args.inclination_deg if args.inclination_deg is not None else dip
        settings[trial.name] = {'samples': len(trial.movement), 'movement_samples': int(trial.movement.sum()),
                                'rate_hz': trial.rate, 'history_size': history,
                                'median_dip_deg': dip, 'inclination_deg': inclination}
        per_trial[trial.name] = evaluate_trial(trial, methods, history, inclination)
        summary = ', '.join(f'{m} {r["total"]:.2f}' for m, r in per_trial[trial.name].items())
        print(f'[{i}/{len(paths)}] {trial.name}: {len(trial.movement)} samples, N={history}, '
              f'dip {dip:.1f} deg, total RMSE deg: {summary} ({time.perf_counter() - t0:.1f} s)',
              file=sys.stderr)
    if not per_trial:
        return 2

    groups = trial_groups(args.data / 'trials.json', list(per_trial)) if (args.data / 'trials.json').exists() else {}
    group_results = {
        g: {m: {k: group_means({t: per_trial[t][m][k] for t in names}, {g: names})[g]
                for k in ('total', 'heading', 'inclination')} for m in methods}
        for g, names in groups.items()}

    print(f'BROAD: RMSE in degrees over the movement samples ({len(per_trial)} trials, {args.data})')
    print(_table([(t, m, r) for t, res in per_trial.items() for m, r in res.items()], 'trial'))
    if groups:
        print('\nper group: plain mean of the trials present')
        print(_table([(f'{g} ({len(groups[g])})', m, r) for g, res in group_results.items()
                      for m, r in res.items()], 'group (trials)'))

    target = None
    if 'fused' in methods and 'vqf' in methods:
        diff = {t: res['fused']['total'] - res['vqf']['total'] for t, res in per_trial.items()}
        worst = max(diff, key=lambda t: abs(diff[t]))
        target = {'limit_deg': TARGET_DEG, 'fused_minus_vqf_total_deg': diff,
                  'met': all(abs(d) <= TARGET_DEG for d in diff.values())}
        print(f'\ntarget |fused - vqf| <= {TARGET_DEG} deg total RMSE on every trial: '
              f'{"met" if target["met"] else "MISSED"} (largest {diff[worst]:+.4f} deg on {worst})')

    if args.json:
        doc = {'data': str(args.data), 'methods': methods, 'unit': 'deg',
               'metric': 'RMS over movement samples of total/heading/inclination error of q_est*conj(q_ref)',
               'inclination': ('fixed' if args.inclination_deg is not None else 'median dip angle of each trial'),
               'settings': settings, 'trials': per_trial, 'groups': group_results,
               'group_members': groups, 'target': target, 'failed': failed}
        args.json.write_text(json.dumps(doc, indent=2) + '\n')
    return 1 if target is not None and not target['met'] else 0


if __name__ == '__main__':
    sys.exit(main())
