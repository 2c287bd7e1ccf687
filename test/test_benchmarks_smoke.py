"""Smoke test of benchmarks/run_all.py: the quick deframer and a 3 s live run, real processes over DDS.

Checks the JSON's shape and that every figure is a positive, finite number;
no speed is asserted (speed is for the benchmarks themselves).
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
QUICK_LIVE_S = 3.0
PAPER_SENSORS, PAPER_RATE = 2, 20.0


def positive(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def test_run_all_quick_deframer_and_live(ros_env, tmp_path):
    out = tmp_path / 'results.json'
    p = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'run_all.py'), '--quick',
                        '--parts', 'deframer,live', '--json', str(out)],
                       env=ros_env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    res = json.loads(out.read_text())
    assert {'machine', 'deframer', 'live', 'memory'} <= res.keys()
    assert 'Deframer:' in p.stdout and 'Live pipeline' in p.stdout

    d = res['deframer']
    frames = d['stream']['frames']
    assert frames == 16 * 100 * 3  # 16 sensors x 100 Hz x 3 s, one frame per sample
    assert set(d['decoders']) == {'deframer_whole', 'deframer_read64', 'driver_core', 'tinyos3'}
    for row in d['decoders'].values():
        assert row['frames'] == frames
        assert positive(row['frames_per_s']) and positive(row['seconds']) and positive(row['mbytes_per_s'])
    assert positive(d['speedup_vs_tinyos3'])
    assert isinstance(d['goal']['met'], bool)

    live = res['live']
    assert res['live']['domain_id'] == ros_env['ROS_DOMAIN_ID']
    (run,) = live['runs']
    assert 'error' not in run, run.get('error')
    assert (run['sensors'], run['rate_hz']) == (PAPER_SENSORS, PAPER_RATE)
    expected = int(PAPER_SENSORS * PAPER_RATE * QUICK_LIVE_S)
    assert run['frames_expected'] == expected
    assert run['frames_written'] == expected and run['overflow_bytes'] == 0
    assert 0 < run['driver_samples'] <= expected
    assert run['lost_driver'] == expected - run['driver_samples']
    assert 0 < run['imu_data_received'] <= expected
    assert run['joint_states_received'] > 0
    for kind in ('joint_states', 'imu_data'):
        lat = run['latency'][kind]
        assert lat['count'] > 0
        assert all(positive(lat[k]) for k in ('p50_ms', 'p99_ms', 'max_ms'))
        assert lat['p50_ms'] <= lat['p99_ms'] <= lat['max_ms']
    for node in ('driver', 'orientation', 'joint_angles'):
        assert positive(run['cpu_percent'][node])
        mem = run['memory_kib'][node]
        assert positive(mem['rss_start']) and positive(mem['rss_end'])
        assert mem['peak'] >= max(mem['rss_start'], mem['rss_end'])
    assert isinstance(run['passed'], bool)

    nodes = res['memory']['nodes_mib'][f'{PAPER_SENSORS}x{PAPER_RATE:g}']
    assert positive(nodes['driver']['peak'])


def test_live_driver_counts_only_this_runs_driver():
    """benchmarks/live.py reads 'samples received' only from its own driver's statuses: every
    node of the DDS domain publishes on /diagnostics (an orientation node with constraints,
    another arm's driver); the latest message taken as the driver's, when it was another
    node's, read as 0 samples: every sample of the run lost."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    sys.path.insert(0, str(REPO / 'benchmarks'))
    import live

    def status(name, hw, samples=None):
        values = [KeyValue(key='node id', value='1')]
        if samples is not None:
            values.append(KeyValue(key='samples received', value=str(samples)))
        return DiagnosticStatus(name=name, hardware_id=hw, values=values)

    sensors = {1: 'upper_arm', 2: 'forearm'}
    ours = [status('wimu_driver: upper_arm', 'node 1', 1200), status('wimu_driver: forearm', 'node 2', 1199)]
    assert live.driver_counts(ours, sensors) == {'upper_arm': 1200, 'forearm': 1199}
    constraint = [status('elbow: heading', 'wimu_orientation')]
    assert live.driver_counts(constraint, sensors) == {}
    other_arm = [status('/left_arm/wimu_driver: upper_arm', 'node 1', 7),
                 status('wimu_driver: forearm', 'node 9', 3)]
    assert live.driver_counts(other_arm, sensors) == {}


def test_robust_other_labs_small_mode(tmp_path):
    """benchmarks/robust.py --other-labs --small: README's 'Recordings from other labs' table on
    20 s recordings, each cell a bag through the wimu process command line. The same samples in
    MCAP, on imu/data only, with an orientation beside the raw data or another frame_id give the
    plain recording's orientations, so the very same RMSE; B's clock 3 s ahead gets its one
    warning and stays within 0.2 deg of it."""
    out = tmp_path / 'other_labs.json'
    p = subprocess.run([sys.executable, str(REPO / 'benchmarks' / 'robust.py'), '--other-labs', '--small',
                        '--json', str(out)], capture_output=True, text=True, timeout=600, cwd=str(REPO))
    assert p.returncode == 0, p.stdout + p.stderr
    res = json.loads(out.read_text())
    labels = list(res)
    assert len(labels) == 3 and labels[0].startswith('plain') and labels[2].startswith("B's clock 3 s ahead")
    (plain,), = res[labels[0]]
    plain = plain['now']
    assert plain['exit'] == 0 and plain['warnings'] == [] and plain['info']['finite']
    assert 0.0 < plain['rmse'] < 3.0  # 2.07 deg on the 10 s scored (the filter still settling)
    assert plain['info']['outputs'] == plain['samples'] and min(plain['samples']) > 1990  # none lost
    assert plain['info']['unmatched'] == [0]
    layouts = [cell['now'] for (cell,) in res[labels[1]]]
    assert len(layouts) == 4 and all(c['exit'] == 0 and c['rmse'] == plain['rmse'] for c in layouts)
    (clock,), = res[labels[2]]
    clock = clock['now']
    assert len(clock['warnings']) == 1 and 'header.stamp 2.996 s ahead of the receive times' in clock['warnings'][0]
    assert abs(clock['rmse'] - plain['rmse']) < 0.2
    assert f"| {labels[0]} | {plain['rmse']:.2f} |" in p.stdout.splitlines()
    assert 'load average' in p.stdout and '[6/6]' in p.stderr
