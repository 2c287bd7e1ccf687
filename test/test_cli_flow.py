"""The offline flow a lab runs, through the `wimu` command as a user types it:
simulate -> process -> evaluate (Table II, JSON, figures) -> plot, with bags
named *.bag (rosbag2 folders)."""
import json
import os
import subprocess
import sys

from conftest import REPO

ENV = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', ''))


def wimu(*args, cwd):
    run = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', *args], cwd=cwd, capture_output=True,
                         text=True, timeout=300, env=ENV)
    assert run.returncode == 0, run.stdout + run.stderr
    return run.stdout + run.stderr


def test_simulate_process_evaluate_plot(tmp_path):
    wimu('simulate', 'sim.bag', '--protocol', 'flexion', '--duration', '20', cwd=tmp_path)
    wimu('process', 'sim.bag', 'out.bag', '--method', 'ecompass', cwd=tmp_path)
    out = wimu('evaluate', 'out.bag', '--json', 'ev.json', '--plot', 'figs', cwd=tmp_path)
    assert 'right_elbow_flexion' in out and 'average' in out
    report = json.loads((tmp_path / 'ev.json').read_text())
    text = json.dumps(report)
    assert 'right_forearm_rotation' in text
    rmse = {}

    def walk(node):
        if isinstance(node, dict):
            if 'name' in node and 'rmse_deg' in node:
                rmse[node['name']] = node['rmse_deg']
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)
    walk(report)
    assert set(rmse) >= {'right_shoulder_elevation', 'right_elbow_flexion', 'average'}
    assert all(0.0 < v < 2.0 for v in rmse.values()), rmse
    assert len(list((tmp_path / 'figs').glob('*.png'))) == 6
    wimu('plot', 'out.bag', '--out', 'plots', cwd=tmp_path)
    assert len(list((tmp_path / 'plots').glob('*.png'))) >= 5


def test_fast_session_with_mounting_alignment(tmp_path):
    """The fast sweep with gyro at 100 Hz, processed with `fused` and a mounting captured
    over the start rest, then reused from its file: under 1.5 deg per DoF."""
    import numpy as np

    from wimu_ros.core.simulate import ArmTrajectory

    start = [f'{a:.6f}' for a in np.degrees(ArmTrajectory('direction', 'fast').angles(0.0))]
    wimu('simulate', 'fast.bag', '--protocol', 'direction', '--speed', 'fast', '--rate', '100', '--gyro',
         '--duration', '10', cwd=tmp_path)
    common = ['--method', 'fused', '--fused-preset', 'shimmer', '--rate', '100', '--max-skew', '0.005']
    out = wimu('process', 'fast.bag', 'aligned.bag', *common, '--reference-window', '1', '3',
               '--reference-posture', *start, '--save-mounting', 'mounting.yaml', cwd=tmp_path)
    assert 'wimu process: mounting upper_arm ' in out and 'mounting saved to mounting.yaml' in out, out
    wimu('process', 'fast.bag', 'again.bag', *common, '--mounting', 'mounting.yaml', cwd=tmp_path)
    for bag in ('aligned.bag', 'again.bag'):
        wimu('evaluate', bag, '--json', f'{bag}.json', cwd=tmp_path)
        report = json.loads((tmp_path / f'{bag}.json').read_text())
        rmse = [d['rmse_deg'] for d in report['dofs']]
        assert len(rmse) == 5 and max(rmse) < 1.5, (bag, rmse)
    bad = subprocess.run([sys.executable, '-m', 'wimu_ros.cli', 'process', 'fast.bag', 'paper.bag',
                          '--method', 'paper', '--reference-window', '1', '3'], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300, env=ENV)
    assert bad.returncode == 1
    assert bad.stderr.strip() == 'wimu process: mounting alignment needs the exact or isb definition, not paper'
    assert not (tmp_path / 'paper.bag').exists()
