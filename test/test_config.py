"""config/wimu.yaml: every parameter it sets is one the node declares, with the
node's own default (the file documents the defaults), and the file starts the
nodes as they are (a params file rclpy parses)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
import yaml

from conftest import REPO

CONFIG = REPO / 'config' / 'wimu.yaml'


def node_params():
    from wimu_ros.nodes import driver, joint_angles, orientation
    return {'wimu_driver': driver.PARAMS, 'wimu_orientation': orientation.PARAMS,
            'wimu_joint_angles': joint_angles.PARAMS}


def test_every_value_in_the_file_is_a_declared_default():
    doc = yaml.safe_load(CONFIG.read_text())
    params = node_params()
    common = doc['/**']['ros__parameters']
    for node, declared in params.items():
        defaults = {p.name: p.default for p in declared}
        section = doc.get(node, {}).get('ros__parameters', {})
        for name, value in {**{k: v for k, v in common.items() if k in defaults}, **section}.items():
            assert name in defaults, f'{CONFIG}: {node}.{name} is not a parameter of {node}'
            assert value == defaults[name], (node, name, value, defaults[name])
    # every joint_angles parameter is documented in the file
    section = doc['wimu_joint_angles']['ros__parameters']
    missing = [p.name for p in params['wimu_joint_angles'] if p.name not in section and p.name not in common]
    assert missing == [], missing


@pytest.mark.parametrize('module', ['orientation', 'joint_angles'])
def test_nodes_start_with_the_file(ros_env, tmp_path, module):
    log = tmp_path / 'node.log'
    proc = subprocess.Popen([sys.executable, '-m', f'wimu_ros.nodes.{module}', '--ros-args',
                             '--params-file', str(CONFIG)], env=ros_env, stdout=open(log, 'w'),
                            stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 30
    while 'joint angles from' not in log.read_text() and 'method ecompass' not in log.read_text():
        assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=15) == 0, log.read_text()
