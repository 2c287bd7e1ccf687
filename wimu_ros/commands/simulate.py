"""`wimu simulate OUT`: write a simulated session (raw packets, sensor topics, truth) to a bag."""
from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction, name: str, help_text: str
             ) -> argparse.ArgumentParser:
    from wimu_ros.core.simulate import PROTOCOLS, SPEEDS

    p = subparsers.add_parser(
        name, help=help_text, description=(
            'Simulate the arm, the Shimmer2r sensors and the radio link, and write what the '
            'driver would publish (/wimu/<sensor>/imu/data_raw, imu/mag, raw packets on '
            '/wimu/raw) with the true joint angles on /reference/joint_states.'))
    p.add_argument('out', metavar='OUT', help='output bag directory (must not exist)')
    p.add_argument('--protocol', choices=PROTOCOLS, default='free', help='movement (default free)')
    p.add_argument('--speed', choices=SPEEDS, default='slow', help='protocol speed (default slow)')
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help="seconds (default: the protocol's own length); simulated and written "
                   'in chunks (bag.simulated.CHUNK_SECONDS), each with its own noise stream, so '
                   'memory stays flat')
    p.add_argument('--rate', type=float, default=20.0, metavar='HZ', help='sample rate (default 20)')
    p.add_argument('--sensors', type=int, default=2, metavar='N',
                   help='sensors: 1 upper_arm, 2 forearm, more alternate (default 2)')
    p.add_argument('--side', choices=('right', 'left'), default='right', help='which arm')
    p.add_argument('--gyro', action='store_true', help='packets with gyroscope (AM type 0x81)')
    p.add_argument('--seed', type=int, default=0, help='noise seed (same seed, same bag)')
    p.add_argument('--drop', type=float, default=0.0, metavar='P',
                   help='probability that a packet is lost on the link')
    p.add_argument('--t0', type=float, default=None, metavar='EPOCH_S',
                   help='time of the first sample (default 1700000000)')
    p.add_argument('--no-raw', action='store_true', help='leave out the raw packets')
    p.add_argument('--storage', choices=('sqlite3', 'mcap'), default='sqlite3')
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from wimu_ros.bag.simulated import DEFAULT_T0, session_chunks, write_session
    from wimu_ros.core.simulate import Faults

    if not 0.0 <= args.drop < 1.0:
        print(f'wimu simulate: --drop {args.drop}: must be in [0, 1)', file=sys.stderr)
        return 2
    try:
        chunks = session_chunks(args.protocol, args.duration, args.rate, sensors=args.sensors,
                                gyro=args.gyro, seed=args.seed, side=args.side,
                                faults=Faults(drop_prob=args.drop), speed=args.speed)
        counts = write_session(args.out, chunks, DEFAULT_T0 if args.t0 is None else args.t0,
                               args.storage, raw=not args.no_raw)
    except (FileExistsError, ValueError) as exc:
        print(f'wimu simulate: {exc}', file=sys.stderr)
        return 1
    width = max(len(t) for t in counts)
    for topic in sorted(counts):
        print(f'{topic:<{width}}  {counts[topic]}')
    return 0
