"""The BROAD metric and benchmark on the real trials in ../shared/broad (skipped when absent)."""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wimu_ros.core import evaluate as ev

REPO = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location('broad_bench', REPO / 'benchmarks' / 'broad.py')
broad = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = broad  # dataclasses look their module up there
_spec.loader.exec_module(broad)

TRIAL = '30_disturbed_stationary_magnet_C'
SLICE = (17000, 23000)  # movement starts and stops inside; 31 NaN reference samples in movement


def _readme_errors(q_est_wxyz: np.ndarray, q_ref_wxyz: np.ndarray) -> np.ndarray:
    """The README's definitions, literally: q_err = q_est * conj(q_ref) in (w, x, y, z)."""
    w1, x1, y1, z1 = q_est_wxyz.T
    w2, x2, y2, z2 = q_ref_wxyz.T * np.array([1.0, -1.0, -1.0, -1.0])[:, None]
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    total = 2 * np.arccos(np.minimum(np.abs(w), 1.0))
    heading = 2 * np.arctan(np.abs(z / w))
    inclination = 2 * np.arccos(np.minimum(np.sqrt(w * w + z * z), 1.0))
    return np.stack([total, heading, inclination])


def test_slice_loads_in_package_units_and_order(broad_dir):
    path = broad_dir / f'{TRIAL}.hdf5'
    trial = broad.load_trial(path, *SLICE)
    with h5py.File(path, 'r') as f:
        raw_q = f['opt_quat'][SLICE[0]:SLICE[1]]
        raw_mag = f['imu_mag'][SLICE[0]:SLICE[1]]
        rate = f.attrs['sampling_rate']
    assert trial.rate == rate
    assert trial.accel.shape == (6000, 3) and trial.movement.shape == (6000,)
    np.testing.assert_array_equal(trial.mag, raw_mag * 1e-6)
    np.testing.assert_array_equal(trial.reference[:, 3], raw_q[:, 0])
    np.testing.assert_array_equal(trial.reference[:, :3], raw_q[:, 1:])
    field = np.linalg.norm(trial.mag, axis=1)
    assert 20e-6 < np.median(field) < 80e-6   # tesla now
    assert int((np.isnan(trial.reference).any(axis=1) & trial.movement).sum()) == 31
    assert 0 < trial.movement.sum() < 6000


def test_metric_reproduces_the_readme_on_constructed_errors(broad_dir):
    trial = broad.load_trial(broad_dir / f'{TRIAL}.hdf5', *SLICE)
    ref_xyzw = trial.reference
    ok = np.isfinite(ref_xyzw).all(axis=1)
    rng = np.random.default_rng(7)
    err = Rotation.from_rotvec(rng.normal(scale=0.2, size=(len(ref_xyzw), 3)))
    est_xyzw = np.full_like(ref_xyzw, np.nan)
    est_xyzw[ok] = (err[ok] * Rotation.from_quat(ref_xyzw[ok])).as_quat()
    est_xyzw[::2] *= -1.0  # sign flips do not matter
    expected = _readme_errors(np.roll(est_xyzw, 1, axis=1), np.roll(ref_xyzw, 1, axis=1))
    got = np.stack(ev.orientation_errors(est_xyzw, ref_xyzw))
    np.testing.assert_allclose(got[:, ok], expected[:, ok], atol=1e-9)
    assert np.isnan(got[:, ~ok]).all()
    # the total error is the angle of the constructed error rotation
    np.testing.assert_allclose(got[0, ok], err[ok].magnitude(), atol=1e-9)
    use = trial.movement & ok
    rmse = ev.broad_rmse(est_xyzw, ref_xyzw, trial.movement)
    for value, row in zip((rmse['total'], rmse['heading'], rmse['inclination']), expected):
        assert value == pytest.approx(np.sqrt(np.mean(row[use] ** 2)), rel=1e-12)


def test_median_dip_of_a_known_field():
    inclination = np.radians(68.0)
    rot = Rotation.random(200, random_state=np.random.default_rng(2))
    up_world = np.array([0.0, 0.0, 9.81])
    field = np.array([0.0, np.cos(inclination), -np.sin(inclination)]) * 50e-6
    trial = broad.Trial('k', 100.0, rot.inv().apply(up_world), np.zeros((200, 3)),
                        rot.inv().apply(field), rot.as_quat(), np.ones(200, bool))
    assert broad.median_dip_deg(trial) == pytest.approx(68.0, abs=1e-9)


def test_groups_hold_only_the_trials_present(broad_dir):
    present = sorted(p.stem for p in broad_dir.glob('*.hdf5'))
    groups = broad.trial_groups(broad_dir / 'trials.json', present)
    assert groups['all_trials'] == present
    doc = json.loads((broad_dir / 'trials.json').read_text())
    for g, names in groups.items():
        assert names == [t for t in present if g in doc['trials'][t]['groups']]
    assert groups['undisturbed'] == [t for t in present if int(t[:2]) <= 23]
    assert groups.get('disturbed', []) == [t for t in present if int(t[:2]) >= 24]


def test_fused_matches_vqf_on_every_trial(broad_dir):
    for path in sorted(broad_dir.glob('*.hdf5')):
        trial = broad.load_trial(path)
        res = broad.evaluate_trial(trial, ['fused', 'vqf'], history_size=71, inclination_deg=41.0)
        assert abs(res['fused']['total'] - res['vqf']['total']) <= broad.TARGET_DEG, path.stem
        assert res['fused']['total'] < 5.0, path.stem   # a working 9D filter on this data
        assert res['fused']['invalid_movement_samples'] == 0


def test_benchmark_script_end_to_end_with_a_bad_file(broad_dir, tmp_path):
    data = tmp_path / 'broad'
    data.mkdir()
    (data / 'trials.json').write_text((broad_dir / 'trials.json').read_text())
    sources = sorted(broad_dir.glob('*.hdf5'))[:2]
    for src in sources:   # short slices in a temporary folder, never in the repo
        with h5py.File(src, 'r') as f, h5py.File(data / src.name, 'w') as g:
            g.attrs['sampling_rate'] = f.attrs['sampling_rate']
            for key in broad.DATASETS:
                g[key] = f[key][9000:15000]
    with h5py.File(data / '99_broken.hdf5', 'w') as g:
        g.attrs['sampling_rate'] = 100.0
        g['imu_acc'] = np.zeros((10, 3))
    out = tmp_path / 'result.json'
    proc = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'broad.py'), '--data', str(data),
                           '--json', str(out), '--methods', 'ecompass,fused,vqf'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "99_broken.hdf5: dataset 'imu_gyr' missing" in proc.stderr
    doc = json.loads(out.read_text())
    assert sorted(doc['trials']) == [s.stem for s in sources]
    assert list(doc['failed']) == ['99_broken']
    assert doc['target']['met'] is True
    for src in sources:
        trial = broad.load_trial(data / src.name)
        assert doc['settings'][src.stem]['history_size'] == 71
        dip = doc['settings'][src.stem]['median_dip_deg']
        expect = broad.evaluate_trial(trial, ['ecompass'], 71, dip)['ecompass']
        assert doc['trials'][src.stem]['ecompass']['total'] == pytest.approx(expect['total'], rel=1e-12)
        line = next(row for row in proc.stdout.splitlines() if row.startswith(src.stem))
        assert line.split()[1:3] == ['ecompass', f"{expect['total']:.2f}"]
    mean_total = np.mean([doc['trials'][s.stem]['vqf']['total'] for s in sources])
    assert doc['groups']['all_trials']['vqf']['total'] == pytest.approx(mean_total)
    assert doc['group_members']['all_trials'] == [s.stem for s in sources]


def test_no_real_trial_is_taken_for_clipped(broad_dir):
    """Issue 17: BROAD's real fast motion (fast translation up to 9.9 g, tapping up to 15.8 g)
    has no flat top at a range: on every trial nothing is kept from the fused filter's tilt and
    its output is bit for bit that of VQF given every sample; the fast translation trial's
    figure stays 0.75 deg."""
    from wimu_ros.core.orientation import FusedMethod
    for path in sorted(broad_dir.glob('*.hdf5')):
        trial = broad.load_trial(path)
        args = (trial.accel, trial.mag, trial.gyro, 1.0 / trial.rate)
        on = FusedMethod(preset='default')
        out = on.batch(*args)
        ref = FusedMethod(preset='default', detect_clipping=False).batch(*args)
        assert not out['accel_skipped'].any() and on.saturation.clipped == 0, path.stem
        assert np.array_equal(out['quat'], ref['quat']) and np.array_equal(out['quat6d'], ref['quat6d']), path.stem
        if path.stem == '16_undisturbed_fast_translation_B':
            res = broad.evaluate_trial(trial, ['fused'], history_size=71, inclination_deg=41.0)
            assert f"{res['fused']['total']:.2f}" == '0.75'
