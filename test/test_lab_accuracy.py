"""benchmarks/lab_accuracy.py: one short run per kind of mode gives complete, finite figures."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

_SPEC = importlib.util.spec_from_file_location('lab_accuracy', Path(__file__).resolve().parent.parent
                                               / 'benchmarks' / 'lab_accuracy.py')
lab = importlib.util.module_from_spec(_SPEC)
sys.modules.setdefault('lab_accuracy', lab)
_SPEC.loader.exec_module(sys.modules['lab_accuracy'])
lab = sys.modules['lab_accuracy']


def test_lab_runs_score_the_five_angles_and_the_oracles_are_near_the_soft_tissue_floor():
    clean = next(s for s in lab.SCENARIOS if s.name == 'clean')
    by = {m.name: m for m in lab.MODES}
    nine = lab.run_one(clean, by['9D true mounting'], 'free', 1, duration=30.0)
    six = lab.run_one(clean, by['6D+elbow true axes+mounting'], 'free', 1, duration=30.0)
    for r in (nine, six):
        assert len(r['rmse_deg']) == 5 and np.all(np.isfinite(r['rmse_deg']))
        assert 0.5 < r['rmse_deg'][3] < 2.5 and 0.5 < r['rmse_deg'][4] < 2.5  # 1.5 deg soft tissue
    # the magnetometer-free chain's shoulder angles are in the upper arm's own 6D frame
    assert six['rmse_deg'][1] > 10.0 > nine['rmse_deg'][1]
    trunk = next(s for s in lab.SCENARIOS if s.name == 'trunk')
    assert [m.name for m in lab.modes_for(trunk)] == ['9D posture', '9D true mounting',
                                                      *(m.name for m in lab.MODES if m.trunk_ball)]
    assert not any(m.trunk_ball for m in lab.modes_for(clean))


def test_self_calibrated_axes_with_the_start_posture_known_give_the_elbow_angles():
    """The target's path: axes from 20 s of motion, zeros from the start posture, held in
    the established heading (disturbed field, random straps, soft tissue)."""
    disturbed = next(s for s in lab.SCENARIOS if s.name == 'disturbed')
    by = {m.name: m for m in lab.MODES}
    r = lab.run_one(disturbed, by['6D+elbow self-cal + start posture'], 'free', 1, duration=40.0)
    assert r['rmse_deg'][3] < 2.0 and r['rmse_deg'][4] < 2.0, r
    assert any('start hold' in n and 'established' in n for n in r['notes']), r['notes']
    assert any('zeros: the posture' in n for n in r['notes']), r['notes']


def test_the_ball_joints_heading_error_is_the_field_difference_the_arm_moves_through(tmp_path):
    """Trunk sensor, ball joint (the two sensors' relative magnetometer heading), disturbed
    field: the upper arm's heading error against the trunk is the difference of the true
    local fields at the two sensors, which depends on where the arm is in the gradient
    (13.2 deg with the arm hanging in the start posture, about 5 deg on average in motion).
    So a correction captured at the start posture does not remove it: with the start posture
    known (its arm-to-trunk heading taken at rest) the shoulder's plane of elevation is worse
    in the disturbed field, while in the clean field (no difference) it is as good."""
    from wimu_ros.bag.processor import process
    from wimu_ros.bag.simulated import write_session

    by_sc = {s.name: s for s in lab.SCENARIOS}
    by = {m.name: m for m in lab.MODES}
    s = lab.lab_session(by_sc['trunk_disturbed'], 'free', 1, duration=40.0)
    field = lab.field_summary(s)
    assert 12.5 < field['start_deg'] < 14.0 and 4.0 < field['scored_mean_deg'] < 7.0, field
    assert field['scored_p95_deg'] - field['scored_p5_deg'] > 10.0, field
    clean = lab.field_summary(lab.lab_session(by_sc['trunk'], 'free', 1, duration=40.0))
    assert max(abs(v) for v in clean.values()) < 1e-9, clean  # a uniform field: no difference

    mode = by['6D+trunk ball+elbow true axes+mounting']
    write_session(tmp_path / 'in.bag', s)
    opts = lab.options(mode, s, tmp_path)
    process(tmp_path / 'in.bag', tmp_path / 'out.bag', opts)
    t, err = lab.arm_heading_error(tmp_path / 'out.bag', s)
    d = lab.field_heading_difference(s)
    assert len(t) == len(s.t)
    rest, moving = (t >= 1.0) & (t < 3.0), t >= 25.0
    # the ball joint's error follows the fields' difference (its windows average it)
    assert abs(float(np.mean(err[rest])) - float(np.mean(d[rest]))) < 1.0, (np.mean(err[rest]), np.mean(d[rest]))
    assert abs(float(np.mean(err[moving])) - float(np.mean(d[moving]))) < 1.5, (np.mean(err[moving]),
                                                                               np.mean(d[moving]))

    ball, _ = lab.score(tmp_path / 'out.bag', s)
    posture = lab.run_one(by_sc['trunk_disturbed'], by['6D+trunk ball+elbow true axes + start posture'], 'free', 1,
                          duration=40.0)
    assert 3.0 < ball[1] < 8.0 and posture['rmse_deg'][1] > ball[1] + 2.0, (posture['rmse_deg'], ball)
    assert any('zeros: the posture' in n and 'trunk' in n for n in posture['notes']), posture['notes']
    clean_posture = lab.run_one(by_sc['trunk'], by['6D+trunk ball+elbow true axes + start posture'], 'free', 1,
                                duration=40.0)
    assert max(clean_posture['rmse_deg'][:3]) < 2.5, clean_posture['rmse_deg']
