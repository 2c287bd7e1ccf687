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
