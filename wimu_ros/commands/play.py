"""`wimu play IN`: publish a bag with its original timing."""
from __future__ import annotations

import argparse
import sys

from wimu_ros.commands import print_counts, stderr_log, stop_on_signals
from wimu_ros.core.settings import PlaySettings, add_flag


def register(subparsers: argparse._SubParsersAction, name: str, help_text: str
             ) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        name, help=help_text, description=(
            'Publish the messages of a bag (rosbag2 directory or ROS 1 .bag file) with their '
            'recorded timing. Ctrl-C or SIGTERM stops.'))
    p.add_argument('bag', metavar='IN', help='input bag')
    for decl in PlaySettings.params():
        add_flag(p, decl)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from wimu_ros.bag.player import play

    if args.min_subscribers > 1 and not args.wait_for_subscribers:
        print('wimu play: error: argument --min-subscribers: needs --wait-for-subscribers S '
              '(how long to wait for them)', file=sys.stderr)
        return 2
    log = stderr_log(args.quiet)
    with stop_on_signals() as stop:
        try:
            counts = play(args.bag, args.topics, args.rate, args.loop, args.start_offset,
                          args.clock, args.wait_for_subscribers, args.delay, stop, log,
                          min_subscribers=args.min_subscribers, warn=stderr_log(False))
        except (OSError, ValueError) as exc:
            print(f'wimu play: {exc}', file=sys.stderr)
            return 1
    print_counts(counts)
    return 0
