"""`wimu record OUT`: record wimu and arm topics (or the given ones) to a rosbag2 bag."""
from __future__ import annotations

import argparse
import sys

from wimu_ros.bag.reader import DEFAULT_PATTERNS
from wimu_ros.commands import add_storage_argument, print_counts, stderr_log, stop_on_signals
from wimu_ros.core.settings import RecordSettings, add_flag


def register(subparsers: argparse._SubParsersAction, name: str, help_text: str
             ) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        name, help=help_text, description=(
            'Record topics to a rosbag2 bag from raw subscriptions (nothing is re-serialised). '
            'Topics are looked for again every 0.1 s, so late publishers are recorded too; start '
            'the recorder first and give `wimu play` --wait-for-subscribers (with --min-subscribers N when '
            'nodes read the played topics too: the recorder and the nodes) so the first messages are not '
            'sent before the subscriptions match. '
            'Ctrl-C or SIGTERM closes the bag cleanly and prints the counts per topic. What is '
            'written is committed every 0.5 s: a recorder killed outright (SIGKILL, power cut) '
            'loses at most that (and the last 0.05 s, not yet handed to the bag); run `wimu reindex OUT` '
            'on what it left. Messages are taken as they come and written by a thread of their own, '
            'so a slow disk delays the bag, not the subscriptions; stopping writes everything received. '
            'OUT must not exist; its folder must.'))
    p.add_argument('out', metavar='OUT', help='output bag directory (must not exist)')
    r = RecordSettings.declaration
    add_flag(p, r('topics'))
    add_storage_argument(p)
    for key in ('duration', 'max_duration', 'max_size', 'quiet'):
        add_flag(p, r(key))
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from wimu_ros.bag.recorder import record

    log = stderr_log(args.quiet)
    with stop_on_signals() as stop:
        try:
            counts = record(args.out, args.topics or DEFAULT_PATTERNS, args.storage, stop=stop,
                            duration=args.duration, log=log, max_duration=args.max_duration,
                            max_size=args.max_size,
                            on_ready=lambda: log(f'recording to {args.out}'))
        except (OSError, ValueError) as exc:
            print(f'wimu record: {exc}', file=sys.stderr)
            return 1
    print_counts(counts)
    return 0
