"""Accuracy on the simulated arm (benchmarks/accuracy.py on fewer protocols/methods).

Each run is the whole core: simulated bytes -> DriverCore -> orientation ->
joint angles, scored against the simulator's truth after the warm-up. Bounds
are the targets where the current core meets them; where it does not, the
test pins the measured cause (see the benchmark's report).
"""
from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from wimu_ros.core import simulate
from wimu_ros.core.pipeline import JointSeries, evaluate_session, run_core_pipeline, session_readings

_SPEC = importlib.util.spec_from_file_location('accuracy_bench', Path(__file__).resolve().parent.parent
                                               / 'benchmarks' / 'accuracy.py')
bench = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = bench
_SPEC.loader.exec_module(bench)
EXP = {e.name: e for e in bench.EXPERIMENTS}
SWEEPS = simulate.SWEEP_PROTOCOLS
_cache: dict = {}


def result(exp: str, protocol: str, method: str) -> dict:
    key = (exp, protocol, method)
    if key not in _cache:
        _cache[key] = bench.run_one(EXP[exp], protocol, method, seed=1, duration=EXP[exp].duration,
                                    warmup=bench.WARMUP)
    return _cache[key]


def rmse(series: JointSeries, session, warmup: float = bench.WARMUP) -> np.ndarray:
    return np.degrees([d.stats.rmse for d in evaluate_session(series, session, skip=warmup).dofs])


@pytest.mark.parametrize('protocol', bench.PROTOCOLS)
def test_ecompass_slow_under_2_deg_per_dof_once_its_averaging_delay_is_removed(protocol):
    """ecompass on the slow protocols: under 2 deg per DoF at the window's centre.

    The live estimate is the mean of the last N = 5 samples, stamped with the
    newest: it lags by (N - 1) / 2 samples = 0.1 s, which alone costs up to
    2.2 deg on the fastest slow sweeps (forearm rotation 22 deg/s)."""
    live = np.array(result('slow_20hz', protocol, 'ecompass')['rmse_deg'])
    assert np.all(live < 2.5), live
    s = simulate.simulate_session(protocol, None, 20.0, seed=1)
    series = run_core_pipeline(s, 'ecompass')
    np.testing.assert_allclose(rmse(series, s), live, rtol=1e-12)
    centred = JointSeries(series.t - 2 / 20.0, series.angles, series.trigger, series.names)
    assert np.all(rmse(centred, s) < 2.0), rmse(centred, s)


def test_ecompass_slow_delay_is_the_whole_miss_on_pronation():
    live = result('slow_20hz', 'pronation', 'ecompass')['rmse_deg'][4]
    # 0.1 s lag on 70 deg * 2 pi / 20 s peak rate: 2.2 deg peak, 1.55 deg RMS, on ~0.9 deg noise
    assert 2.0 < live < 2.4
    s = simulate.simulate_session('pronation', None, 20.0, seed=1)
    n1 = rmse(run_core_pipeline(s, 'ecompass', history_size=1), s)[4]
    assert n1 < 1.2


@pytest.mark.parametrize('protocol', SWEEPS)
def test_paper_facts_on_the_slow_protocols(protocol):
    paper = np.array(result('slow_20hz', protocol, 'paper')['rmse_deg'])
    ecompass = np.array(result('slow_20hz', protocol, 'ecompass')['rmse_deg'])
    # elevation is the accelerometer pitch acos(g_x): the same as ecompass's within 0.05 deg
    assert abs(paper[0] - ecompass[0]) < 0.05
    assert paper[0] < 2.0
    if protocol == 'direction':   # arm horizontal: the paper's geometry holds, all DoF near-exact
        assert np.all(paper < 2.5), paper
    if protocol == 'flexion':     # forearm across the body: yaw beyond +-90 deg folds, sigma1 wrong
        assert paper[3] > 40.0
    if protocol == 'pronation':   # roll = asin(...) cannot leave +-90 deg: sigma2 wrong
        assert paper[4] > 60.0


@pytest.mark.parametrize('protocol', SWEEPS)
def test_fast_100hz_paper_and_ecompass_fail_fused_within_2_5_deg(protocol):
    paper = np.array(result('fast_100hz', protocol, 'paper')['rmse_deg'])
    ecompass = np.array(result('fast_100hz', protocol, 'ecompass')['rmse_deg'])
    fused = np.array(result('fast_100hz', protocol, 'fused')['rmse_deg'])
    assert paper.max() > 25.0 and ecompass.max() > 5.0
    assert fused.max() < 2.5, fused
    assert fused.max() < ecompass.max() / 2


def _trapezoid_gyro(readings):
    """Each gyro sample replaced by the mean of it and the sensor's previous one."""
    last: dict = {}
    out = []
    for r in readings:
        prev = last.get(r.sensor, r.gyro)
        last[r.sensor] = r.gyro
        out.append(dataclasses.replace(r, gyro=0.5 * (prev + r.gyro)))
    return out


@pytest.mark.parametrize('rate', [20.0, 100.0])
@pytest.mark.parametrize('protocol', ['rotation', 'flexion', 'pronation', 'free'])
def test_fused_fast_under_1_5_deg_with_the_two_proposed_fixes(protocol, rate):
    """Fused, fast protocols: the 1.5 deg target holds with (1) the gyro rate
    averaged over each sample interval before VQF and (2) joint outputs only
    from simultaneous samples (max_skew half a period)."""
    s = simulate.simulate_session(protocol, bench.FAST_DURATION, rate, gyro=True, seed=1, speed='fast')
    series = run_core_pipeline(_trapezoid_gyro(session_readings(s)), 'fused', rate_hz=rate, max_skew=0.5 / rate)
    err = rmse(series, s)
    assert np.all(err < 1.5), err


@pytest.mark.parametrize('protocol', SWEEPS)
def test_fused_fast_20hz_error_is_half_a_sample_of_rotation(protocol):
    """VQF integrates each gyro sample over the interval before it: the estimate
    leads by half a sample, 360 deg/s * 0.025 s = 9 deg peak, 6.4 deg RMS."""
    swept = result('fast_20hz', protocol, 'fused')['swept_rmse_deg']
    assert 6.0 < swept < 7.0


def test_magnet_near_the_forearm_spoils_ecompass_flexion_not_fused():
    clean = result('slow_20hz', 'flexion', 'ecompass')['rmse_deg'][3]
    disturbed = result('disturbed_20hz', 'flexion', 'ecompass')['rmse_deg'][3]
    fused = result('disturbed_20hz', 'flexion', 'fused')['rmse_deg']
    upper_only = result('disturbed_20hz', 'flexion', 'ecompass')['rmse_deg'][:3]
    assert clean < 2.0 and disturbed > 4.0
    assert max(fused) < 2.5
    # only the forearm sensor feels it: the shoulder angles are unchanged
    np.testing.assert_allclose(upper_only, result('slow_20hz', 'flexion', 'ecompass')['rmse_deg'][:3], rtol=1e-12)


def test_benchmark_tables_and_targets_from_a_quick_run():
    out = bench.run_experiment(EXP['slow_20hz'], quick=True, protocols=('direction',), methods=('paper', 'ecompass'))
    assert [r['duration_s'] for r in out['runs']] == [bench.QUICK_DURATION['slow']] * 2
    assert out['runs'][0]['samples'] == 2 * int((bench.QUICK_DURATION['slow'] - bench.WARMUP) * 20)
    md = bench.format_table(out, markdown=True).splitlines()
    assert md[2] == '| method | elevation | direction | rotation | flexion | forearm rot. | average |'
    assert md[4].startswith('| paper | ') and md[5].startswith('| ecompass | ')
    cells = [float(c) for c in md[5].strip('|').split('|')[1:]]
    np.testing.assert_allclose(cells[:5], out['runs'][1]['rmse_deg'], atol=0.005)
    targets = bench.check_targets({'slow_20hz': out})
    assert [t['method'] for t in targets] == ['ecompass']
    assert targets[0]['worst_deg'] == max(out['runs'][1]['rmse_deg'])
