"""`wimu calibrate-axes`: joint axes from a simulated bag into the mounting file, and its errors."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
import yaml

from wimu_ros import cli
from wimu_ros.core import mounting as mt


def deg(a, b) -> float:
    return math.degrees(math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0))))


def simulate(tmp_path, name, *extra):
    bag, truth = tmp_path / f'{name}.bag', tmp_path / f'{name}_truth.yaml'
    assert cli.main(['simulate', str(bag), '--speed', 'fast', '--rate', '100', '--duration', '24',
                     '--strap', 'random', '--truth', str(truth), '--no-raw', *extra]) == 0
    return bag, yaml.safe_load(truth.read_text())


def imu_bag(path, p):
    """A bag of the two sensors' P/imu/data_raw from a ``twoseg.SimulatedPair`` (SI as simulated;
    ``wimu simulate``'s fast bags decode the 6 g accelerometer with the 1.5 g default calibration)."""
    from wimu_ros.bag import writer as wr
    with wr.BagWriter(path) as bag:
        for name, g, f in ((p.names[0], p.gyr_a, p.acc_a), (p.names[1], p.gyr_b, p.acc_b)):
            topic = f'/wimu/{name}/imu/data_raw'
            bag.add_topic(topic, 'sensor_msgs/msg/Imu')
            for k in range(len(g)):
                stamp = 1_000_000_000 + k * 10_000_000
                bag.write(topic, 'sensor_msgs/msg/Imu', stamp, wr.imu_msg(stamp, name, f[k], g[k]))
    return path


def test_elbow_axes_from_a_bag_into_the_mounting_file(tmp_path, capsys):
    from wimu_ros.core import twoseg
    p = twoseg.simulated_pair('arm', 3, 0.0, 22.0)
    bag = imu_bag(tmp_path / 'arm.bag', p)
    mfile = tmp_path / 'mounting.yaml'
    rc = cli.main(['calibrate-axes', str(bag), '--start', '1', '--duration', '20', '--save', str(mfile)])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert 'elbow axes of upper_arm -> forearm from 1.0-21.0 s at 100.0 Hz' in out.out
    # each axis' standard error (rigid straps: tenths of a degree at most), and the errors within 3 of them
    sd = re.search(r'standard error (\d+\.\d+) / (\d+\.\d+) deg\)', out.out)
    assert sd and 0.0 < float(sd[1]) < 0.5 and 0.0 < float(sd[2]) < 0.5, out.out
    m = mt.load(mfile)
    (ja,) = m.joint_axes
    assert m.source == 'joint_axes' and ja.sensors == ('upper_arm', 'forearm')
    assert deg(ja.axis_a, p.axis_a) < 1.0 and deg(ja.axis_b, p.axis_b) < 1.0
    assert deg(ja.axis_a, p.axis_a) < 3 * float(sd[1]) and deg(ja.axis_b, p.axis_b) < 3 * float(sd[2])
    assert ja.time_span == pytest.approx((1.0, 20.99), abs=0.011)  # first and last sample used


def test_errors_name_the_option_and_too_little_motion_the_span(tmp_path, capsys):
    bag, _ = simulate(tmp_path, 'nogyro')
    assert cli.main(['calibrate-axes', str(bag)]) == 2
    assert '--prefix /wimu/upper_arm: /wimu/upper_arm/imu/data_raw has no gyroscope' in capsys.readouterr().err
    assert cli.main(['calibrate-axes', str(bag), '--prefix', '/wimu/knee', '--prefix', '/wimu/forearm']) == 2
    assert '--prefix /wimu/knee: ' in capsys.readouterr().err
    assert cli.main(['calibrate-axes', str(bag), '--prefix', '/wimu/forearm']) == 2
    assert 'give exactly two' in capsys.readouterr().err
    still, _ = simulate(tmp_path, 'still', '--gyro', '--protocol', 'static')
    assert cli.main(['calibrate-axes', str(still), '--save', str(tmp_path / 'm.yaml')]) == 1
    assert 'too little motion between 0.0 and 20.0 s' in capsys.readouterr().err
    assert not (tmp_path / 'm.yaml').exists()


def test_clipped_accelerometers_are_left_out_of_the_axes(tmp_path, capsys):
    """benchmarks/robust.py's impacts stand-in (a 30 ms shock of 6-12 g every 6 s, clipped at 4 g;
    seed 0) over 20-40 s: the samples core.saturation's rule marks are left out of the 6D pass
    and the joint position, said in the line; both axes against the true ones (deg: 0.99 / 0.08
    with them, core.joint_axes given every sample). The plain recording's line says nothing of it."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / 'benchmarks'))
    import robust as rb
    for name, want in (('impacts, clipped at 4 g', (0.334, 0.046)), ('plain (reference)', None)):
        case = next(c for c in rb.CASES if c.name == name)
        rec = rb.make(case, 0)
        bag = tmp_path / f'{bool(want)}.bag'
        rb.write_bag(bag, case, rec)
        assert cli.main(['calibrate-axes', str(bag), '--joint', 'hinge', '--prefix', '/lab/a', '--prefix', '/lab/b',
                         '--start', '20', '--duration', '20']) == 0
        out = capsys.readouterr().out
        a, b = (np.array([float(x) for x in re.search(rf'{k} \[([^\]]*)\]', out).group(1).split(',')])
                for k in ('axis_a', 'axis_b'))
        errs = [min(deg(v / np.linalg.norm(v), t), deg(-v / np.linalg.norm(v), t)) for v, t in zip((a, b), rec.joints[0])]
        if want is None:
            assert 'clipped' not in out and max(errs) < 1.0, out
            continue
        assert 'the accelerometer clipped in 13 / 11 of the samples (core.saturation)' in out, out
        assert errs == pytest.approx(want, abs=0.01), out
