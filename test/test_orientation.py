"""Orientation methods (core/orientation.py) against hand-worked values and truth."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from wimu_ros.core import frames
import vqf

from wimu_ros.core.orientation import FUSED_PRESETS, METHODS, VQF_DEFAULTS, OrientationResult, make_method

G0 = frames.G0
INC = np.radians(41.0)
FIELD = frames.earth_field(INC, 48e-6)


def readings(R, field=FIELD):
    """Noiseless accel (specific force) and mag of a sensor with rotation R."""
    R = np.asarray(R)
    return np.swapaxes(R, -1, -2) @ np.array([0.0, 0.0, G0]), np.swapaxes(R, -1, -2) @ field


def rot_angle(Ra, Rb):
    """Angle of the rotation between two rotations, rad."""
    c = (np.trace(np.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(c, -1, 1))


def quat_matrix(q):
    return Rotation.from_quat(q).as_matrix()


# ---------------------------------------------------------------- paper


def test_paper_hand_worked_case():
    # g = -a/G0 = (1/2, sqrt3/4, 3/4), |g| = 1
    # pitch = acos(1/2) = 60 deg; sin(pitch) = sqrt3/2
    # roll = asin((sqrt3/4) / (sqrt3/2)) = asin(1/2) = 30 deg
    # m = (1, 1, 0)/sqrt2: num = cos30/sqrt2 = 0.612372, den = 1/sqrt2 + cos41 cos60
    #   = 0.707107 + 0.377355 = 1.084462; yaw = atan(0.564678) = 29.4525 deg
    a = -G0 * np.array([0.5, np.sqrt(3) / 4, 0.75])
    m = np.array([2e-5, 2e-5, 0.0])
    r = make_method('paper').update(a, m, None, 0.05)
    assert isinstance(r, OrientationResult) and r.valid
    assert r.pitch == pytest.approx(np.radians(60.0), abs=1e-12)
    assert r.roll == pytest.approx(np.radians(30.0), abs=1e-12)
    assert np.degrees(r.yaw) == pytest.approx(29.4525, abs=1e-4)
    np.testing.assert_allclose(quat_matrix(r.quat), frames.rotation_from_angles(r.pitch, r.yaw, r.roll),
                               atol=1e-12)


def test_paper_uses_mean_of_last_n_without_renormalising():
    meth = make_method('paper', history_size=5)
    # g_x sequence 1, 0, 0, 0, 0, 0.5 (others 0): last five average to 0.1
    for gx in (1.0, 0.0, 0.0, 0.0, 0.0):
        meth.update(-G0 * np.array([gx, 0, 0]), np.array([1.0, 0, 0]), None, 0.05)
    r = meth.update(-G0 * np.array([0.5, 0, 0]), np.array([1.0, 0, 0]), None, 0.05)
    assert r.pitch == pytest.approx(np.arccos(0.1), abs=1e-12)
    # first sample alone: the window holds one sample
    meth.reset()
    assert meth.update(-G0 * np.array([0.5, 0, 0]), np.array([1.0, 0, 0]), None, 0.0).pitch == \
        pytest.approx(np.pi / 3, abs=1e-12)


def test_paper_zero_denominator_gives_plus_minus_90():
    # pitch 90 (g = (0, 0, 1)): roll = asin(0) = 0; den = m_x = 0
    a = np.array([0.0, 0.0, -G0])
    r = make_method('paper').update(a, np.array([0.0, 3e-5, 0.0]), None, 0)
    assert (r.pitch, r.roll, r.yaw) == (pytest.approx(np.pi / 2), 0.0, np.pi / 2)
    r = make_method('paper').update(a, np.array([0.0, -3e-5, 0.0]), None, 0)
    assert r.yaw == -np.pi / 2
    # numerator 0 too (m = z): yaw 0
    r = make_method('paper').update(a, np.array([0.0, 0.0, 3e-5]), None, 0)
    assert r.yaw == 0.0 and r.valid


@pytest.mark.parametrize('accel, pitch, roll', [
    ((-G0, 0, 0), 0.0, 0.0),              # hanging: sin(pitch) = 0, roll defined 0
    ((G0, 0, 0), np.pi, 0.0),             # pointing up
    ((-2 * G0, 0.3, 0.1), 0.0, 0.0),      # |g_x| > 1 clipped
    ((0.0, -2 * G0, 0.0), np.pi / 2, np.pi / 2),  # g_y / sin(pitch) = 2 clipped
    ((0.0, 2 * G0, 0.0), np.pi / 2, -np.pi / 2),
])
def test_paper_singular_and_out_of_range_are_defined(accel, pitch, roll):
    r = make_method('paper').update(np.array(accel, float), np.array([1e-5, 2e-5, 3e-5]), None, 0)
    assert r.pitch == pytest.approx(pitch, abs=1e-12)
    assert r.roll == pytest.approx(roll, abs=1e-12)
    assert np.isfinite(r.yaw) and np.all(np.isfinite(r.quat)) and r.valid


def test_paper_zero_or_missing_inputs_are_defined_and_invalid():
    meth = make_method('paper')
    r = meth.update(np.zeros(3), np.array([1e-5, 0, 0]), None, 0)   # zero accel: g = 0
    assert (r.pitch, r.roll, r.valid) == (pytest.approx(np.pi / 2), 0.0, False)
    r = make_method('paper').update(np.array([-G0, 0, 0]), np.zeros(3), None, 0)  # zero mag
    assert (r.yaw, r.valid) == (0.0, False)
    r = make_method('paper').update(np.array([np.nan, 0, 0]), None, None, 0)  # nothing usable
    assert (r.pitch, r.yaw, r.roll, r.valid) == (pytest.approx(np.pi / 2), 0.0, 0.0, False)
    assert np.all(np.isfinite(r.quat))


@settings(max_examples=60, deadline=None)
@given(st.floats(-89.0, 89.0), st.floats(-89.0, 89.0))
def test_paper_exact_for_horizontal_segment(yaw_deg, roll_deg):
    # pitch 90: m_x = cos(I) cos(yaw), numerator = cos(I) sin(yaw): atan gives yaw exactly
    R = frames.rotation_from_angles(np.pi / 2, np.radians(yaw_deg), np.radians(roll_deg))
    a, m = readings(R)
    r = make_method('paper').update(a, m, None, 0)
    assert np.degrees(r.pitch) == pytest.approx(90.0, abs=1e-9)
    assert np.degrees(r.yaw) == pytest.approx(yaw_deg, abs=1e-9)
    assert np.degrees(r.roll) == pytest.approx(roll_deg, abs=1e-9)


def test_paper_is_not_exact_off_horizontal():
    # Where the paper is wrong (documented): pitch 30, yaw 40 -> the atan form
    # lacks sin(pitch) and uses cos(Theta) for -sin(I): yaw comes out far off.
    R = frames.rotation_from_angles(np.radians(30), np.radians(40), 0.0)
    a, m = readings(R)
    r = make_method('paper').update(a, m, None, 0)
    assert r.pitch == pytest.approx(np.radians(30), abs=1e-12)  # pitch and roll still exact
    assert r.roll == pytest.approx(0.0, abs=1e-12)
    # m = (sin30 cos40 cosI + cos30 sinI, sin40 cosI, ...): num = m_y = 0.485118,
    # den = 0.289070 + 0.568164 + cos41 cos30 (0.653598) = 1.510832
    # -> yaw = atan(0.321092) = 17.80 deg, not 40
    assert np.degrees(r.yaw) == pytest.approx(17.80, abs=0.01)


# ---------------------------------------------------------------- ecompass


@pytest.mark.parametrize('inc_deg', [-70.0, 0.0, 41.0, 80.0])
def test_ecompass_recovers_random_orientations_exactly(inc_deg):
    Rs = Rotation.random(300, random_state=int(inc_deg) + 100).as_matrix()
    a, m = readings(Rs, frames.earth_field(np.radians(inc_deg), 50e-6))
    out = make_method('ecompass', magnetic_inclination_deg=0.0).batch(a, m, None, 0.01)
    # history holds different orientations: compare sample-by-sample with fresh objects
    Rhat = np.array([quat_matrix(make_method('ecompass').update(a[i], m[i], None, 0).quat)
                     for i in range(len(Rs))])
    assert np.max(rot_angle(Rhat, Rs)) < 1e-7
    assert out['valid'].all()
    p, y, r = frames.angles_from_rotation(Rs)
    single = [make_method('ecompass').update(a[i], m[i], None, 0) for i in range(20)]
    np.testing.assert_allclose([s.pitch for s in single], p[:20], atol=1e-9)
    np.testing.assert_allclose(frames.wrap_pi(np.array([s.yaw for s in single]) - y[:20]), 0, atol=1e-7)
    np.testing.assert_allclose(frames.wrap_pi(np.array([s.roll for s in single]) - r[:20]), 0, atol=1e-7)


def test_ecompass_degenerate_inputs_are_defined():
    e = make_method('ecompass')
    r = e.update(np.zeros(3), np.array([1e-5, 0, 0]), None, 0)  # no gravity
    np.testing.assert_allclose(quat_matrix(r.quat), frames.rotation_from_angles(0, 0, 0), atol=1e-12)
    assert not r.valid
    # field parallel to gravity: tilt only, yaw 0
    R = frames.rotation_from_angles(1.0, 0.8, 0.4)
    a, _ = readings(R)
    r = make_method('ecompass').update(a, -a * 1e-6, None, 0)
    assert (r.pitch, r.yaw, r.roll, r.valid) == (pytest.approx(1.0), pytest.approx(0.0, abs=1e-12),
                                                 pytest.approx(0.4), False)
    r = make_method('ecompass').update(a, None, None, 0)
    assert r.pitch == pytest.approx(1.0) and not r.valid


# ---------------------------------------------------------------- batch == update


def noisy_stream(n, seed):
    rng = np.random.default_rng(seed)
    Rs = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)).as_matrix()
    a, m = readings(Rs)
    a = a + rng.normal(0, 0.2, a.shape)
    m = m + rng.normal(0, 1e-6, m.shape)
    g = rng.normal(0, 0.5, (n, 3))
    a[rng.random(n) < 0.05] = np.nan     # dropped samples
    m[rng.random(n) < 0.05] = np.inf
    g[rng.random(n) < 0.05] = np.nan
    m[0] = np.nan                        # no field yet: first estimate invalid
    dt = rng.uniform(0.009, 0.011, n)
    return a, m, g, dt


@pytest.mark.parametrize('name,params', [(n, {}) for n in METHODS] + [('fused', {'preset': 'shimmer'}),
                                                                    ('fused', {'preset': 'vqf'})])
def test_batch_equals_streaming(name, params):
    a, m, g, dt = noisy_stream(400, 3)
    s = make_method(name, **params)
    rows = [s.update(a[i], m[i], g[i], dt[i]) for i in range(len(a))]
    b = make_method(name, **params)
    out1 = b.batch(a[:150], m[:150], g[:150], dt[:150])
    out2 = b.batch(a[150:], m[150:], g[150:], dt[150:])
    out = {k: np.concatenate([out1[k], out2[k]]) for k in out1}
    np.testing.assert_allclose(out['quat'], [r.quat for r in rows], rtol=0, atol=1e-12)
    for k in ('pitch', 'yaw', 'roll'):
        np.testing.assert_allclose(out[k], [getattr(r, k) for r in rows], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out['valid'], [r.valid for r in rows])
    assert all(np.all(np.isfinite(out[k])) for k in ('quat', 'pitch', 'yaw', 'roll'))
    assert 0 < out['valid'].sum() < len(a)


def test_unknown_method_and_bad_shapes():
    with pytest.raises(ValueError, match='paper, ecompass, fused'):
        make_method('madgwick')
    with pytest.raises(ValueError, match='accel must have shape'):
        make_method('paper').update(np.zeros(2), None, None, 0)
    with pytest.raises(ValueError, match=r'mag must have shape \(4, 3\)'):
        make_method('ecompass').batch(np.zeros((4, 3)), np.zeros((3, 3)), None, 0.1)
    with pytest.raises(ValueError, match='history_size'):
        make_method('paper', history_size=0)


# ---------------------------------------------------------------- fused


def spinning(n, dt, w, R0):
    """Constant body rate w from R0: truth rotations and noiseless readings."""
    t = np.arange(1, n + 1) * dt
    Rs = R0 @ Rotation.from_rotvec(np.outer(t, w)).as_matrix()
    a, m = readings(Rs)
    return Rs, a, m, np.tile(w, (n, 1))


def test_fused_converges_to_truth_in_enu():
    dt = 0.02
    R0 = frames.rotation_from_angles(1.1, 2.0, -0.7)
    Rs, a, m, g = spinning(1500, dt, np.array([0.3, -0.2, 0.25]), R0)
    out = make_method('fused').batch(a, m, g, dt)
    err = np.degrees(rot_angle(quat_matrix(out['quat']), Rs))
    assert np.max(err) < 0.1  # measured: under 0.04 deg throughout
    assert out['valid'].all() and not out['fallback'].any()


def test_fused_variable_dt_integrates_gyro_exactly():
    # no accel/mag (NaN rows, skipped by VQF): pure gyro integration with scaled dt
    rng = np.random.default_rng(5)
    n = 200
    dt = rng.uniform(0.005, 0.015, n)
    w = np.array([0.4, 0.1, -0.3])
    f = make_method('fused')
    out = f.batch(np.full((n, 3), np.nan), None, np.tile(w, (n, 1)), dt)
    truth = Rotation.from_rotvec(w * np.sum(dt))
    assert (Rotation.from_quat(out['quat'][-1]) * truth.inv()).magnitude() < 1e-9
    assert not out['valid'].any()


@pytest.mark.parametrize('sampling,lead', [('instant', 0.0), ('interval', 0.5)])
def test_fused_gyro_sampling_rule_on_a_rate_ramp(sampling, lead):
    # rate w(t) = c t about a fixed axis, sampled at t_k = k dt: the true turn to
    # t_n is c t_n^2 / 2. Trapezoid ('instant'): exact from the first interval on
    # (the first sample alone gives 0). 'interval' takes each sample as its
    # interval's mean: c dt^2 n (n + 1) / 2, half a sample ahead.
    n, dt = 100, 0.01
    c = np.array([0.0, 0.0, 2.0])
    t = np.arange(n) * dt
    f = make_method('fused', gyro_sampling=sampling)
    out = f.batch(np.full((n, 3), np.nan), None, np.outer(t, c), dt)
    angle = Rotation.from_quat(out['quat'][-1]).as_rotvec()[2]
    k = n - 1
    expected = 2.0 * dt ** 2 * (k * k / 2 + lead * k)
    assert angle == pytest.approx(expected, abs=1e-9)


def test_fused_parameters_presets_and_vqf_names():
    assert make_method('fused').vqf_params == {'restThGyr': 1.0, 'magNewMinGyr': 5.0}
    assert make_method('fused').gyro_sampling == 'interval'
    shimmer = make_method('fused', preset='shimmer', restThGyr=0.5)
    assert shimmer.gyro_sampling == 'instant' and shimmer.vqf_params == {'restThGyr': 0.5, 'magNewMinGyr': 5.0}
    assert make_method('fused', preset='vqf', tau_acc=2.0).vqf_params == {'tauAcc': 2.0}
    # the filter VQF runs with: the package's defaults but for the given ones
    f = make_method('fused', preset='vqf', rest_th_gyr=0.25, magDistRejectionEnabled=False)
    f.update(*readings(np.eye(3)), np.zeros(3), 0.01)
    assert f._vqf.params == {**VQF_DEFAULTS, 'restThGyr': 0.25, 'magDistRejectionEnabled': False}
    assert vqf.VQF(0.01).params == VQF_DEFAULTS and set(FUSED_PRESETS) == {'default', 'vqf', 'shimmer', 'large_bias'}
    for kw, match in [({'rest_th': 1.0}, "unknown parameter 'rest_th'.*rest_th_gyr"),
                      ({'preset': 'fast'}, "unknown fused preset 'fast'"),
                      ({'rest_th_gyr': 'x'}, 'rest_th_gyr must be a finite number'),
                      ({'tau_mag': np.inf}, 'tau_mag must be a finite number'),
                      ({'rest_bias_est_enabled': 1}, 'rest_bias_est_enabled must be true or false'),
                      ({'gyro_sampling': 'mean'}, 'gyro_sampling must be one of interval, instant'),
                      ({'tau_acc': 1.0, 'tauAcc': 2.0}, 'tauAcc given twice')]:
        with pytest.raises(ValueError, match=match):
            make_method('fused', **kw)


def test_fused_without_gyro_falls_back_to_ecompass():
    R = frames.rotation_from_angles(0.9, -2.5, 1.5)
    a, m = readings(R)
    r = make_method('fused').update(a, m, None, 0.02)
    e = make_method('ecompass').update(a, m, None, 0.02)
    assert r.fallback and not e.fallback
    np.testing.assert_array_equal(r.quat, e.quat)
    assert r.valid


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.sampled_from([1, 4]), st.lists(st.integers(1, 60), min_size=1, max_size=5))
def test_fused_batch_fallback_rows_are_the_ecompass_batch_bit_for_bit(seed, n_hist, chunks):
    """``fused`` batches (their ecompass solved at the fallback rows only) give at every row
    without a usable gyro what ``ecompass`` batches over all the rows give, bit for bit (its
    history also takes the rows VQF ran on), and VQF's quaternion elsewhere."""
    rng = np.random.default_rng(seed)
    n = sum(chunks)
    R = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)).as_matrix()
    a = np.einsum('nji,j->ni', R, [0.0, 0.0, G0]) + rng.normal(0, 0.05, (n, 3))
    m = np.einsum('nji,j->ni', R, frames.earth_field(64.0)) + rng.normal(0, 1e-7, (n, 3))
    g = rng.normal(0, 0.3, (n, 3))
    g[rng.random(n) < 0.3] = np.nan  # no gyro: the fallback
    a[rng.random(n) < 0.1] = np.nan
    f, e = make_method('fused', history_size=n_hist), make_method('ecompass', history_size=n_hist)
    outs, k = [], 0
    for c in chunks:
        outs.append((f.batch(a[k:k + c], m[k:k + c], g[k:k + c], 0.01), e.batch(a[k:k + c], m[k:k + c], None, 0.01)))
        k += c
    k = 0
    for (fo, eo), c in zip(outs, chunks):
        fb = fo['fallback']
        assert np.all(fb[~np.all(np.isfinite(g[k:k + c]), axis=1)])  # every row without a gyro
        k += c
        for key in ('quat', 'pitch', 'yaw', 'roll', 'valid'):
            assert fo[key][fb].tobytes() == eo[key][fb].tobytes(), key
        assert fo['quat6d'][fb].tobytes() == eo['quat'][fb].tobytes()
        assert np.all(fo['mag_delta'][fb] == 0.0)
        assert np.allclose(np.linalg.norm(fo['quat'][~fb], axis=1), 1.0)


EXTREME = st.sampled_from([0.0, 1e-300, -1e-5, 3e-5, 9.8, -9.8, 1e100, 1e300, np.nan, np.inf, -np.inf])


@settings(max_examples=80, deadline=None)
@given(st.sampled_from(METHODS), st.lists(EXTREME, min_size=9, max_size=9),
       st.sampled_from([0.01, 0.0, -1.0, np.nan]))
def test_any_input_gives_finite_unit_quaternion(name, v, dt):
    meth = make_method(name)
    good_a, good_m = readings(frames.rotation_from_angles(1.0, 0.5, 0.2))
    meth.update(good_a, good_m, np.zeros(3), 0.01)
    for r in (meth.update(v[0:3], v[3:6], v[6:9], dt),
              meth.update(good_a, good_m, np.zeros(3), 0.01)):
        assert np.all(np.isfinite(r.quat)) and np.isclose(np.linalg.norm(r.quat), 1.0)
        assert np.all(np.isfinite([r.pitch, r.yaw, r.roll]))


# ---------------------------------------------------------------- one-sample fast path


def _as_rows(results):
    return {'quat': np.array([r.quat for r in results]),
            **{k: np.array([getattr(r, k) for r in results]) for k in ('pitch', 'yaw', 'roll', 'valid')}}


EDGE = st.sampled_from([0.0, -0.0, 1e-300, -1e-5, 3e-5, 1.0, -9.80665, 9.80665, 1e100, 2e100, np.nan, -np.inf])


@settings(max_examples=60, deadline=None)
@given(st.sampled_from([('paper', {}), ('ecompass', {}), ('fused', {}), ('fused', {'preset': 'shimmer'})]),
       st.sampled_from([1, 3, 5]), st.lists(st.lists(EDGE, min_size=9, max_size=9), min_size=1, max_size=12),
       st.integers(0, 12), st.sampled_from([0.01, 0.0, np.nan]))
def test_update_equals_batch_on_edge_inputs(method, n_hist, rows, split, dt):
    """update() (scalar code) and batch() agree on zeros, -0.0, vertical and parallel fields,
    missing rows and the fused fallback, also when the two are mixed on one object."""
    name, params = method
    good_a, good_m = readings(frames.rotation_from_angles(1.0, 0.5, 0.2))
    v = np.array(rows + [list(good_a) + list(good_m) + [0.1, 0.0, 0.0]], dtype=float)
    a, m, g = v[:, 0:3], v[:, 3:6], v[:, 6:9]
    dts = np.full(len(v), dt)
    dts[-1] = 0.01
    s = make_method(name, history_size=n_hist, **params)
    single = _as_rows([s.update(a[i], m[i], g[i], dts[i]) for i in range(len(v))])
    b = make_method(name, history_size=n_hist, **params)
    k = min(split, len(v))
    first = b.batch(a[:k], m[:k], g[:k], dts[:k]) if k else None
    mixed = [b.update(a[k], m[k], g[k], dts[k])] if k < len(v) else []
    rest = b.batch(a[k + 1:], m[k + 1:], g[k + 1:], dts[k + 1:]) if k + 1 < len(v) else None
    parts = [p for p in (first, _as_rows(mixed) if mixed else None, rest) if p is not None]
    both = {key: np.concatenate([p[key] for p in parts]) for key in single}
    for key in ('quat', 'pitch', 'yaw', 'roll'):
        np.testing.assert_allclose(both[key], single[key], rtol=0, atol=1e-12, err_msg=key)
    np.testing.assert_array_equal(both['valid'], single['valid'])


def test_quat_to_matrix9_equals_scipy():
    from wimu_ros.core.orientation import quat_to_matrix9
    rng = np.random.default_rng(5)
    q = rng.normal(0, 1, (500, 4)) * rng.uniform(1e-3, 1e3, (500, 1))  # not normalised
    q[:4] = [[0, 0, 0, 1], [1, 0, 0, 0], [0, -1e-9, 0, -2], [1, 1, 1, 1]]
    mine = np.array([quat_to_matrix9(*row) for row in q]).reshape(-1, 3, 3)
    np.testing.assert_allclose(mine, Rotation.from_quat(q).as_matrix(), rtol=0, atol=2e-15)
    np.testing.assert_array_equal(mine[0], np.eye(3))


# accel, mag, gyro rows that reach every branch of the methods
CRAFTED = [
    [1e100, 1.0, 0.0, 1e-5, 2e-5, 3e-5, 0.1, 0, 0],        # |g_x| > 1, segment vertical, g_y != 0
    [G0, 0, 0, 1e-5, 2e-5, 3e-5, 0, 0.2, 0],                # pointing up
    [0.0, -2 * G0, 0.0, 1e-5, 2e-5, 3e-5, 0, 0, 0],         # paper: roll clipped
    [0.0, 0.0, -G0, 0.0, 3e-5, 0.0, np.nan, 0, 0],          # paper: yaw denominator 0; no gyro
    [0.0, 0.0, -G0, 0.0, -0.0, 3e-5, 0, 0, 0],              # numerator -0.0
    [0.0, 0.0, 0.0, 1e-5, 0, 0, 0, 0, 0],                   # zero accel
    [-0.0, -0.0, -0.0, -0.0, -0.0, -0.0, 0, 0, 0],          # -0.0 everywhere
    [3.0, 4.0, 5.0, -3e-6, -4e-6, -5e-6, 0, 0, 1.0],        # field parallel to gravity
    [np.nan, 0, 0, np.inf, 0, 0, 0, 0, 0],                  # nothing usable
    [-G0, 0, 0, 0.0, 0.0, 0.0, 2e3, 0, 0],                  # hanging, zero field, gyro too fast
    [1.0, -2.0, 9.0, 2e-5, -1e-5, -4e-5, 0.3, -0.2, 0.1],   # ordinary
]


@pytest.mark.parametrize('n_hist', [1, 2, 5])
@pytest.mark.parametrize('name,params', [('paper', {}), ('ecompass', {}), ('fused', {}),
                                         ('fused', {'preset': 'shimmer'})])
def test_update_equals_batch_on_crafted_rows(name, params, n_hist):
    v = np.array(CRAFTED * 2 + CRAFTED[::-1], dtype=float)
    a, m, g = v[:, 0:3], v[:, 3:6], v[:, 6:9]
    s = make_method(name, history_size=n_hist, **params)
    single = _as_rows([s.update(a[i], m[i], g[i], 0.01) for i in range(len(v))])
    out = make_method(name, history_size=n_hist, **params).batch(a, m, g, 0.01)
    for key in ('quat', 'pitch', 'yaw', 'roll'):
        np.testing.assert_allclose(out[key], single[key], rtol=0, atol=1e-12, err_msg=key)
        np.testing.assert_array_equal(np.signbit(out[key]) & (out[key] == 0),
                                      np.signbit(single[key]) & (single[key] == 0), err_msg=key)
    np.testing.assert_array_equal(out['valid'], single['valid'])
    assert single['valid'].any() and (n_hist > 1 or not single['valid'].all())
