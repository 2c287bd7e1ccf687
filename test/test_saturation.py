"""Accelerometer saturation (core.saturation, issue 17): clipped samples found as flat tops at
the sensor's range, kept out of the fused filter's tilt; nothing changes where nothing clips."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wimu_ros.core import saturation as sat
from wimu_ros.core.orientation import FusedMethod

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / 'benchmarks'))
import robust as rb  # noqa: E402  (the robustness matrix's recordings: the impacts stand-in)

G = sat.G
CLIP = 4.0 * G


def _sequence() -> np.ndarray:
    """At rest (gravity on z) with flat tops of +4 g on x and one on y (constructed)."""
    a = np.tile([0.0, 0.0, G], (40, 1))
    a[[5, 6, 7], 0] = CLIP            # a flat top: hits 1, 2, 3 -> the third is clipped
    a[8, 0] = 20.0                    # the shock's tail (norm above 1.5 g): skipped
    a[9, 0] = 2.0                     # back under 1.5 g: used again
    a[15, 0] = CLIP                   # one sample at the level taken for the range: clipped
    a[20, 1] = -CLIP                  # y's first at that value: the same range (one setting for all axes)
    a[21, 1] = -14.0                  # the tail
    a[22, 1] = -14.0                  # and on
    a[25, 0] = 18.0                   # large but under the range, no clip before it: used
    a[30, 0] = 45.0                   # beyond x's level: that was no range, a new level
    a[31, 0] = CLIP                   # no longer at a range
    a[35, 2] = 2.5 * G                # a large vertical reading, once: used
    return a


SKIPPED = [7, 8, 15, 20, 21, 22]
CLIPPED = [7, 15, 20]


def test_detector_finds_exactly_the_clipped_samples_of_a_constructed_sequence():
    d = sat.SaturationDetector()
    got = d.rows(_sequence())
    assert np.flatnonzero(got).tolist() == SKIPPED
    assert (d.clipped, d.skipped) == (len(CLIPPED), len(SKIPPED))
    assert d.found == {0: CLIP}      # x+ at 39.2266 m/s^2
    assert d.range_text() == 'x +39.23 m/s^2 (up to 4.00 g)'
    one = sat.SaturationDetector()   # streaming: the same, and the same across batch boundaries
    assert [i for i, a in enumerate(_sequence()) if one.step(a)] == SKIPPED
    parts = sat.SaturationDetector()
    cut = np.concatenate([parts.rows(_sequence()[a:b]) for a, b in ((0, 7), (7, 8), (8, 21), (21, 40))])
    assert np.flatnonzero(cut).tolist() == SKIPPED


def test_a_known_range_clips_from_the_first_sample_and_nan_ends_a_shock():
    a = _sequence()
    a[12] = np.nan
    d = sat.SaturationDetector(limits=(np.full(3, -CLIP), np.full(3, CLIP)))
    got = d.rows(a)
    # 5, 6 now clipped at once (the range known); 30 beyond it and 31 at it: clipped too
    assert np.flatnonzero(got).tolist() == [5, 6, 7, 8, 15, 20, 21, 22, 30, 31]
    b = np.tile([0.0, 0.0, G], (6, 1))
    b[[1, 3], 0] = CLIP
    b[2] = np.nan  # not judged: ends the shock, 3 is a new one
    log = sat.SaturationLog('/x/imu/data_raw')
    skipped = sat.SaturationDetector(limits=(np.full(3, -CLIP), np.full(3, CLIP))).rows(b)
    log.add(np.arange(6) * 0.5 + 100.0, skipped)
    assert log.spans == [[100.5, 100.5], [101.5, 101.5]]


def test_two_equal_readings_at_a_peak_are_not_a_clip():
    """A smooth peak read twice at the same value (BROAD's fast translation trial has such pairs at
    3.00 g, its stationary-magnet trial at 2.40 g) is not a range: three hits are needed."""
    a = np.tile([0.0, 0.0, G], (12, 1))
    a[[3, 4], 0] = 29.45
    a[[8, 9], 0] = 25.0
    d = sat.SaturationDetector()
    assert not d.rows(a).any() and d.clipped == 0


def _tilt_rmse(rec, k: int, detect: bool) -> tuple[float, int]:
    t = rec.true_t[k]
    g, a, _ = rec.signals[k]
    f = FusedMethod(preset='default', detect_clipping=detect)
    out = f.batch(a, None, g, np.diff(np.concatenate([[t[0] - 0.01], t])))
    up = Rotation.from_quat(out['quat6d']).as_matrix()[:, 2, :]
    true_up = rec.truth[k](t)[:, 2, :]
    e = np.degrees(np.arccos(np.clip(np.sum(up * true_up, axis=1), -1.0, 1.0)))[t > 10.0]
    return float(np.sqrt(np.mean(e ** 2))), int(out['accel_skipped'].sum())


def test_clipped_impacts_tilt_error_drops_against_the_truth():
    """robust.py's impacts stand-in (a 30 ms shock of 6-12 g every 6 s, clipped at 4 g; seed 0):
    the 6D tilt's RMSE after 10 s against the true orientation, both sensors."""
    rec = rb.make(next(c for c in rb.CASES if c.name == 'impacts, clipped at 4 g'), 0)
    for k, (before, after, skipped) in enumerate(((1.177, 0.617, 19), (1.221, 0.794, 17))):
        e_raw, n_raw = _tilt_rmse(rec, k, False)
        e, n = _tilt_rmse(rec, k, True)
        assert n_raw == 0 and n == skipped
        assert e_raw == pytest.approx(before, abs=5e-3) and e == pytest.approx(after, abs=5e-3)
        assert e < 0.7 * e_raw


def test_fast_unclipped_impacts_are_not_taken_for_clips():
    """The same shocks (6-12 g) never clipped (a 16 g range) and read with a 16-bit converter's
    steps: nothing found, the output bit for bit that of VQF given every sample."""
    rec = rb.make(rb.Case('impacts, 16 g range', clip_g=16.0), 0)
    lsb = 16.0 * G / 32768.0
    for k in range(2):
        t = rec.true_t[k]
        g, a, m = rec.signals[k]
        a = np.round(a / lsb) * lsb
        assert np.max(np.linalg.norm(a, axis=1)) > 6.0 * G
        dts = np.diff(np.concatenate([[t[0] - 0.01], t]))
        on = FusedMethod(preset='default').batch(a, m, g, dts)
        off = FusedMethod(preset='default', detect_clipping=False).batch(a, m, g, dts)
        assert not on['accel_skipped'].any()
        assert np.array_equal(on['quat'], off['quat']) and np.array_equal(on['quat6d'], off['quat6d'])


def test_update_equals_batch_with_clips():
    rec = rb.make(next(c for c in rb.CASES if c.name == 'impacts, clipped at 4 g'), 1)
    t = rec.true_t[1]
    g, a, m = rec.signals[1]
    dts = np.diff(np.concatenate([[t[0] - 0.01], t]))
    bulk = FusedMethod(preset='default')
    outs = [bulk.batch(a[i:i + 97], m[i:i + 97], g[i:i + 97], dts[i:i + 97]) for i in range(0, len(t), 97)]
    one = FusedMethod(preset='default')
    res = [one.update(a[i], m[i], g[i], dts[i]) for i in range(len(t))]
    skipped = np.concatenate([o['accel_skipped'] for o in outs])
    assert skipped.sum() == 17 and np.array_equal(skipped, [r.accel_skipped for r in res])
    np.testing.assert_allclose(np.concatenate([o['quat'] for o in outs]), [r.quat for r in res], rtol=0, atol=1e-12)
    assert (bulk.saturation.clipped, one.saturation.clipped) == (15, 15)


def test_wimu_process_says_the_clips_once_per_sensor_with_their_spans(tmp_path):
    """The impacts bag through ``wimu process`` (in process): one warning per sensor naming the
    range, the counts and the shocks' times; the plain recording says nothing of it."""
    from wimu_ros.bag.processor import ProcessOptions, process
    for name, expect in (('impacts, clipped at 4 g', True), ('plain (reference)', False)):
        case = next(c for c in rb.CASES if c.name == name)
        rec = rb.make(case, 0)
        src = tmp_path / f'{expect}.bag'
        rb.write_bag(src, case, rec)
        opts = ProcessOptions(method='fused', prefixes=list(rec.prefixes[:2]), fused_preset='default')
        report = process(src, tmp_path / f'{expect}_out.bag', opts)
        notes = [w for w in report.warnings if 'accelerometer saturated' in w]
        if not expect:
            assert notes == []
            continue
        assert len(notes) == 2, report.warnings
        a = next(w for w in notes if w.startswith('/lab/a/imu/data_raw: '))
        assert '15 samples with an axis at its range (x -39.23, y +39.23, z +39.23, z -39.23 m/s^2 (up to 4.00 g))' in a
        assert 'in 8 shocks (22.79-22.81 s, 29.37-29.38 s, ' in a and '4 more in the same shocks' in a
        assert 'were not used for the tilt' in a


def test_the_simulators_recordings_never_clip_and_are_unchanged():
    """The package's simulator (free motion, fast, 100 Hz, both accelerometer models) stays under
    1.5 g: nothing is judged, and the fused output is bit for bit VQF's given every sample."""
    from wimu_ros.core import shimmer
    from wimu_ros.core import simulate as sm
    for fast_model in (False, True):
        s = sm.simulate_session('free', rate_hz=100.0, speed='fast', gyro=True, seed=0,
                                sensors=sm.default_sensors(2, fast=fast_model))
        for sen in s.sensors:
            raw = s.raw[sen.node_id]
            acc, gyr = sen.accel_model.to_si(raw.accel), shimmer.GYRO.to_si(raw.gyro)
            mag = shimmer.MAG.to_si(raw.mag)
            on = FusedMethod(preset='shimmer')
            out = on.batch(acc, mag, gyr, 0.01)
            ref = FusedMethod(preset='shimmer', detect_clipping=False).batch(acc, mag, gyr, 0.01)
            assert on.saturation.skipped == 0 and not out['accel_skipped'].any()
            assert np.array_equal(out['quat'], ref['quat']) and np.array_equal(out['quat6d'], ref['quat6d'])


def test_the_wimu_sensors_adc_rails_are_found_through_their_calibration():
    """A Shimmer2r accelerometer (1.5 g setting) whose 12-bit ADC reads 4095 on one chip axis and
    0 on another in three shocks, through the default calibration (a signed axis permutation):
    the rails are flat tops in SI too (+-2.07 g), found from the third hit on."""
    from wimu_ros.core import shimmer
    counts = np.tile([2048.0, 2048.0, 2048.0 + 101.0 * G], (30, 1))
    for k in (4, 12, 20):
        counts[k, 0] = shimmer.ADC_MAX     # x chip axis at its top rail
        counts[k + 1, 1] = 0.0             # y chip axis at its bottom rail
    si = shimmer.ACCEL_1_5G.to_si(counts)
    d = sat.SaturationDetector()
    assert np.flatnonzero(d.rows(si)).tolist() == [20, 21]
    # x reads -(4095 - 2048) / 101 m/s^2 (the axis turned), y +2048 / 101
    assert d.found == {1: pytest.approx(2047 / 101.0, abs=1e-12), 2: pytest.approx(2048 / 101.0, abs=1e-12)}


def test_a_range_given_in_g_finds_every_clipped_sample():
    """``accel_range_g`` (the orientation node's parameter, ``wimu process --accel-range``): the
    impacts stand-in clipped at 4 g with its range given: every one of the 19 clipped samples of
    sensor A is found from the first shock on (the flat-top rule found 15), the tilt lower still."""
    from wimu_ros.core.orientation import make_method
    from wimu_ros.core.settings import OrientationSettings, SettingError
    rec = rb.make(next(c for c in rb.CASES if c.name == 'impacts, clipped at 4 g'), 0)
    t = rec.true_t[0]
    g, a, _ = rec.signals[0]
    clipped = np.abs(a).max(axis=1) >= CLIP * (1 - 1e-12)
    m = make_method(OrientationSettings(method='fused', fused_preset='default', accel_range_g=4.0), wimu_sensor=False)
    out = m.batch(a, None, g, np.diff(np.concatenate([[t[0] - 0.01], t])))
    assert int(clipped.sum()) == 19 and np.all(out['accel_skipped'][clipped])
    assert (m.saturation.clipped, m.saturation.skipped) == (19, 23)
    up = Rotation.from_quat(out['quat6d']).as_matrix()[:, 2, :]
    e = np.degrees(np.arccos(np.clip(np.sum(up * rec.truth[0](t)[:, 2, :], axis=1), -1.0, 1.0)))[t > 10.0]
    assert float(np.sqrt(np.mean(e ** 2))) < 0.617
    plain = make_method(OrientationSettings(method='fused', fused_preset='default'), wimu_sensor=False)
    assert plain.saturation.limits is None
    with pytest.raises(SettingError, match="accel_range_g"):
        OrientationSettings(method='fused', accel_range_g=1.0)


def test_a_known_range_under_the_shock_threshold_is_found():
    """``accel_range_g`` 1.5 (the smallest allowed; MMA7361-class parts at 1.5 g): its limit is
    1.47 g (2 % margin), under the 1.5 g norm a sample must reach to be looked at. A reading at
    the limit on one axis with the others near 0 (a converter stopping a little short, the
    margin's reason) is clipped, and the shock's tail goes on down to the limit, not 1.5 g.
    (Before: never judged, nothing clipped.)"""
    lo, hi = sat.range_limits(1.5)
    a = np.zeros((6, 3))
    a[:, 2] = 0.05 * G
    a[1, 0] = hi[0]                 # at the limit: clipped
    a[2, 0] = 1.49 * G              # over the limit too: clipped
    a[3, 0] = 1.40 * G              # under the limit, norm under it: used
    a[4, 1] = lo[1] * 1.001         # beyond the negative limit: clipped
    d = sat.SaturationDetector((lo, hi))
    assert np.flatnonzero(d.rows(a)).tolist() == [1, 2, 4]
    one = sat.SaturationDetector((lo, hi))
    assert [i for i, r in enumerate(a) if one.step(r)] == [1, 2, 4]
    assert (d.clipped, d.skipped) == (3, 3)
    # a range of 4 g: the threshold stays 1.5 g (the --accel-range rows unchanged)
    assert sat.SaturationDetector(sat.range_limits(4.0)).min == 1.5 * G


def _swing(amp: float, lsb: float, rail_counts: float, seed: int = 1, seconds: float = 120.0) -> np.ndarray:
    """A 1 Hz swing at 100 Hz: x reads 1 g plus ``amp`` g at each peak (2 mg noise per axis), in
    steps of ``lsb`` m/s^2, the converter stopping at +-``rail_counts`` steps."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 0.01)
    a = np.stack([G * (1.0 + amp * np.maximum(0.0, np.sin(2 * np.pi * t)) ** 2),
                  0.2 * G * np.sin(np.pi * t), np.zeros(len(t))], axis=1) + rng.normal(0.0, 0.002 * G, (len(t), 3))
    return np.clip(np.round(a / lsb), -rail_counts, rail_counts) * lsb


@pytest.mark.parametrize('lsb, rail', [(4 * G / 4096, 2047), (1e-3 * G, 2000), (0.01, 1961)],
                         ids=['12-bit at 2 g (Shimmer3 low-noise)', 'integer mg', '0.01 m/s^2 (BNO055)'])
def test_a_coarse_accelerometer_in_motion_is_no_clip_and_its_rail_is(lsb, rail):
    """A coarse accelerometer (a step of 1 mg, 100 times REL_TOL of a 1.8 g peak) swinging to
    1.8 g, under its 2 g range: its running top is read again at later peaks, three times in
    two minutes, but the readings just under it are many more: a smooth top, no clip, no
    warning (before: 1-2 samples taken for clipped, 'saturated ... up to 1.80 g', and the
    rest of their shocks skipped).
    The same swing to 2.6 g, beyond the range: every sample at the rail but the first two hits
    is clipped, as before."""
    for seed in range(6):  # (before: 1-2 samples clipped on 5 of the 6 seeds of each)
        d = sat.SaturationDetector()
        assert not d.rows(_swing(0.8, lsb, rail, seed)).any(), seed
        assert (d.clipped, d.found) == (0, {})
    a = _swing(1.6, lsb, rail)
    at_rail = np.flatnonzero(a[:, 0] >= rail * lsb * (1 - 1e-12))
    d = sat.SaturationDetector()
    got = d.rows(a)
    assert d.clipped == len(at_rail) - 2 and np.all(got[at_rail[2:]]) and not np.any(got[at_rail[:2]])
    assert d.found == {0: pytest.approx(rail * lsb, rel=1e-12)}


def _axis_err(u, v) -> float:
    u, v = np.asarray(u, float), np.asarray(v, float)
    return float(np.degrees(np.arccos(min(1.0, abs(u @ v) / np.linalg.norm(u) / np.linalg.norm(v)))))


def _marks(rec) -> list:
    """Each sensor's ``accel_skipped`` of the fused filter over the whole recording."""
    marks = []
    for t, (g, a, _) in zip(rec.true_t, rec.signals):
        marks.append(FusedMethod(preset='default').batch(a, None, g, np.diff(np.concatenate([[t[0] - 0.01], t])))
                     ['accel_skipped'])
    return marks


def _impact_span(seed: int, t0: float):
    """The impacts stand-in clipped at 4 g, 20 s of it from t0 (B's samples, A's of the same
    stamps), and both sensors' ``accel_skipped`` of the fused filter over the whole recording
    (the causal rule, as the constraint's rows carry them)."""
    rec = rb.make(next(c for c in rb.CASES if c.name == 'impacts, clipped at 4 g'), seed)
    marks = _marks(rec)
    ta, tb = rec.true_t
    sel = np.flatnonzero((tb >= t0) & (tb < t0 + 20.0))
    ia = np.searchsorted(ta, tb[sel])
    assert np.array_equal(ta[ia], tb[sel])  # (the stand-in's two sensors sample together)
    (ga, fa, _), (gb, fb, _) = rec.signals
    return rec, (ga[ia], gb[sel], fa[ia], fb[sel]), (marks[0][ia], marks[1][sel])


@pytest.mark.parametrize('seed, t0, before, after, marked', [
    (0, 20.0, (0.995, 0.078), (0.334, 0.046), (13, 11)),
    (1, 0.0, (0.264, 0.126), (0.173, 0.061), (4, 5)),
    (2, 20.0, (1.160, 0.193), (0.236, 0.083), (7, 9)),
])
def test_joint_axes_leave_the_clipped_samples_out_of_their_6d_pass(seed, t0, before, after, marked):
    """core.joint_axes without orientations given (its own VQF 6D pass, ``_six_d``: `wimu
    calibrate-axes`) on 20 s of the impacts stand-in: the rows the saturation rule marks
    (``acc_skipped_a``/``_b``) are a zero accelerometer sample there, as the fused filter is given:
    both axes against the true ones (deg), before and after; nothing marked: the same numbers."""
    from wimu_ros.core import joint_axes as jx
    rec, (ga, gb, fa, fb), (sa, sb) = _impact_span(seed, t0)
    assert (int(sa.sum()), int(sb.sum())) == marked
    ja, jb = rec.joints[0]
    plain = jx.estimate_hinge_axes(ga, gb, fa, fb, 100.0)
    est = jx.estimate_hinge_axes(ga, gb, fa, fb, 100.0, acc_skipped_a=sa, acc_skipped_b=sb)
    assert plain.ok and est.ok
    assert (_axis_err(plain.axis_a, ja), _axis_err(plain.axis_b, jb)) == pytest.approx(before, abs=2e-3)
    assert (_axis_err(est.axis_a, ja), _axis_err(est.axis_b, jb)) == pytest.approx(after, abs=2e-3)
    none = jx.estimate_hinge_axes(ga, gb, fa, fb, 100.0, acc_skipped_a=np.zeros(len(ga), bool),
                                  acc_skipped_b=np.zeros(len(ga), bool))
    assert np.array_equal(none.axis_a, plain.axis_a) and np.array_equal(none.axis_b, plain.axis_b)
    with pytest.raises(ValueError, match='acc_skipped_b'):
        jx.estimate_hinge_axes(ga, gb, fa, fb, 100.0, acc_skipped_b=sb[:-1])


def test_the_constraints_axis_rows_carry_the_clips_into_the_axis_estimate(tmp_path, monkeypatch):
    """``wimu process --constraint /lab/a:/lab/b:hinge`` (axes omitted) of the impacts stand-in
    (seed 1): the rows the axis estimate gets mark exactly the samples the fused filter left out
    of each sensor's tilt (B's own, A's at the same stamps); the estimated axes and the joint's
    relative orientation against the truth (deg). (The axes do not move by the marks here: the
    orientations the constraint gives the estimate are the fused filter's, which left those
    samples out already; the marks keep them out of its sign test and the joint position.)"""
    from wimu_ros.bag.processor import ProcessOptions, process
    from wimu_ros.core import joint_axes as jx
    case = next(c for c in rb.CASES if c.name == 'impacts, clipped at 4 g, axes estimated')
    rec = rb.make(case, 1)
    src = tmp_path / 'in.bag'
    rb.write_bag(src, case, rec)
    seen = []
    orig = jx.estimate_hinge_axes

    def spy(*args, **kw):
        seen.append((np.array(args[1]), kw['acc_skipped_a'], kw['acc_skipped_b']))
        return orig(*args, **kw)

    monkeypatch.setattr(jx, 'estimate_hinge_axes', spy)
    out = tmp_path / 'out.bag'
    report = process(src, out, ProcessOptions(method='fused', prefixes=list(rec.prefixes[:2]), fused_preset='default',
                                              constraints=rb.specs(rec, True)))
    assert len(seen) == 1
    gb, sa, sb = seen[0]
    marks = _marks(rec)
    first = int(np.flatnonzero(np.all(rec.signals[1][0] == gb[0], axis=1))[0])
    rows = slice(first, first + len(gb))
    assert np.array_equal(rec.signals[1][0][rows], gb)
    assert (int(sa.sum()), int(sb.sum())) == (4, 5)
    assert np.array_equal(sb, marks[1][rows]) and np.array_equal(sa, marks[0][rows])
    note = next(n for n in report.notes if 'axes estimated: A [' in n)
    a, b = (np.array([float(x) for x in part.split(']')[0].split(',')]) for part in note.split('[')[1:3])
    assert (_axis_err(a, rec.joints[0][0]), _axis_err(b, rec.joints[0][1])) == pytest.approx((1.010, 0.070), abs=3e-3)
    e, _ = rb.score_ours(rec, out)
    assert e[0] == pytest.approx(1.058, abs=2e-3)
