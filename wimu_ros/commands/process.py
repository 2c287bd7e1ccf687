"""`wimu process IN OUT`: the offline pipeline (orientation, joint angles) over a bag."""
from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction, name: str, help_text: str
             ) -> argparse.ArgumentParser:
    from wimu_ros.core.orientation import FUSED_PRESETS, METHODS

    p = subparsers.add_parser(
        name, help=help_text, description=(
            'Run calibration, orientation and joint angles over a bag (rosbag2 or ROS 1) with '
            'no ROS graph, through the same core as the live nodes. OUT holds the input plus '
            'P/imu/data, P/rpy and /arm/joint_states.'))
    p.add_argument('inp', metavar='IN', help='input bag')
    p.add_argument('out', metavar='OUT', help='output bag directory (must not exist)')
    p.add_argument('--method', choices=METHODS, default='ecompass', help='orientation method')
    p.add_argument('--max-skew', type=float, default=0.0, metavar='S',
                   help="as the joint_angles node's max_skew: join only samples at most S seconds apart")
    p.add_argument('--fused-preset', choices=tuple(FUSED_PRESETS), default='default',
                   help='settings of the fused method (as the orientation node\'s fused_preset)')
    p.add_argument('--history-size', type=int, default=5, metavar='N', help='samples averaged')
    p.add_argument('--inclination', type=float, default=41.0, metavar='DEG',
                   help='magnetic inclination (paper method)')
    p.add_argument('--rate', type=float, default=20.0, metavar='HZ',
                   help='nominal sample rate: dt of the first sample (default 20)')
    p.add_argument('--definition', choices=('auto', 'paper', 'exact', 'isb'), default='auto',
                   help='joint angle definitions (auto: paper for --method paper, else exact)')
    p.add_argument('--side', choices=('right', 'left'), default='right')
    p.add_argument('--shoulder-sensor', default='upper_arm', metavar='NAME')
    p.add_argument('--elbow-sensor', default='forearm', metavar='NAME')
    p.add_argument('--prefix', action='append', default=None, metavar='P',
                   help='read the REP 145 IMU P/imu/data_raw + P/imu/mag (repeatable; "/" is '
                   'the root namespace; default: every P/imu/data_raw in the bag)')
    p.add_argument('--calibration', default=None, metavar='FILE_OR_DIR',
                   help='decode the raw packets with this calibration (implies --from-raw)')
    p.add_argument('--from-raw', action='store_true',
                   help='decode /wimu/raw packets instead of reading the sensor topics')
    p.add_argument('--storage', choices=('sqlite3', 'mcap'), default='sqlite3')
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from wimu_ros.bag.processor import ProcessOptions, process
    from wimu_ros.core.calibration import CalibrationError

    opts = ProcessOptions(method=args.method, fused_preset=args.fused_preset, max_skew=args.max_skew,
                          history_size=args.history_size,
                          magnetic_inclination_deg=args.inclination, rate_hz=args.rate,
                          definition=args.definition, side=args.side,
                          shoulder_sensor=args.shoulder_sensor, elbow_sensor=args.elbow_sensor,
                          prefixes=args.prefix, from_raw=True if args.from_raw else None,
                          calibration=args.calibration, storage=args.storage)
    try:
        report = process(args.inp, args.out, opts)
    except (FileNotFoundError, FileExistsError, ValueError, CalibrationError) as exc:
        print(f'wimu process: {exc}', file=sys.stderr)
        return 1
    for note in report.notes:
        print(f'wimu process: {note}', file=sys.stderr)
    if report.replaced:
        print('wimu process: replaced input topics: ' + ', '.join(report.replaced), file=sys.stderr)
    return 0
