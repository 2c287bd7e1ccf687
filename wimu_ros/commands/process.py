"""`wimu process IN OUT`: the offline pipeline (orientation, joint angles) over a bag.

Its flags are the declarations of core.settings (the same names, defaults and ranges as
the live nodes' parameters; ``--inclination`` is ``magnetic_inclination_deg``)."""
from __future__ import annotations

import argparse
import sys

from wimu_ros.commands import add_storage_argument
from wimu_ros.core.settings import (ConstraintSettings, JointSettings, OrientationSettings, ProcessSettings,
                                    SettingError, add_flag, from_args)


def register(subparsers: argparse._SubParsersAction, name: str, help_text: str
             ) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        name, help=help_text, description=(
            'Run calibration, orientation and joint angles over a bag (rosbag2 or ROS 1) with '
            'no ROS graph, through the same core as the live nodes. OUT holds the input plus '
            'P/imu/data, P/rpy and /arm/joint_states.'))
    p.add_argument('inp', metavar='IN', help='input bag')
    p.add_argument('out', metavar='OUT', help='output bag directory (must not exist)')
    o, j = OrientationSettings.declaration, JointSettings.declaration
    add_flag(p, o('method'))
    add_flag(p, j('max_skew'), more="as the joint_angles node's max_skew")
    add_flag(p, o('fused_preset'), more='REP 145 prefixes: the IMUs read with --prefix')
    add_flag(p, o('accel_range_g'))
    for key in ('history_size', 'magnetic_inclination_deg', 'rate_hz'):
        add_flag(p, o(key))
    for key in ('definition', 'side', 'shoulder_sensor', 'elbow_sensor', 'trunk_sensor', 'trunk_timeout', 'chain'):
        add_flag(p, j(key))
    add_flag(p, o('prefixes'), more='repeatable')
    add_flag(p, ProcessSettings.declaration('calibration'))
    add_flag(p, ProcessSettings.declaration('from_raw'))
    add_storage_argument(p)
    c = p.add_argument_group('joint constraints (magnetometer-free heading of a chain; needs --method fused)')
    add_flag(c, ConstraintSettings.declaration('constraints'))
    add_flag(c, ConstraintSettings.declaration('constraint_mode'))
    add_flag(c, ProcessSettings.declaration('smooth'))
    g = p.add_argument_group('mounting alignment (as the joint_angles node; exact and isb definitions)')
    add_flag(g, j('mounting_file'), more='written by the node or by --save-mounting')
    for key in ('reference_window', 'reference_posture_deg', 'reference_heading_deg',
                'reference_estimate_heading', 'reference_max_motion_deg'):
        add_flag(g, j(key))
    add_flag(g, ProcessSettings.declaration('save_mounting'))
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from wimu_ros.bag.processor import ProcessOptions, process
    from wimu_ros.core.calibration import CalibrationError
    from wimu_ros.core.chain import ChainError
    from wimu_ros.core.constraint import ConstraintError
    from wimu_ros.core.settings import SettingError

    try:
        opts = from_args(ProcessOptions, args)   # every flag is one of its declarations (test_settings)
    except SettingError as exc:
        print(f'wimu process: {exc}', file=sys.stderr)
        return 2
    try:
        report = process(args.inp, args.out, opts)
    except ConstraintError as exc:
        print(f'wimu process: {exc}', file=sys.stderr)
        return 2
    except (CalibrationError, ChainError, SettingError) as exc:  # a bad setting (file, or posture for the chain): 2
        print(f'wimu process: {exc}', file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f'wimu process: {exc}', file=sys.stderr)
        return 1
    for warning in report.warnings:
        print(f'wimu process: warning: {warning}', file=sys.stderr)
    for note in report.notes:
        print(f'wimu process: {note}', file=sys.stderr)
    if report.replaced:
        print('wimu process: replaced input topics: ' + ', '.join(report.replaced), file=sys.stderr)
    return 0
