"""`wimu calibrate-axes BAG`: joint axes from 10-30 s of motion in a bag (core.joint_axes).

Reads the two sensors' REP 145 ``P/imu/data_raw`` (gyro and accelerometer),
joins each of A's samples with B's nearest one (at most half a sample period
apart), estimates the hinge or elbow axes over [--start, --start + --duration)
s after A's first sample and, with ``--save FILE``, adds them to the mounting
file (``core.mounting.save_joint_axes``): the joint_angles node and ``wimu
process --mounting FILE`` then use the mounting the axes give. Exit status 0:
estimated; 1: too little motion or a bad fit (the message names the time
span); 2: bad settings or a bag without the sensors.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from wimu_ros.core.settings import ToolSettings, add_flag


def register(subparsers: argparse._SubParsersAction, name: str, help_text: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help=help_text, description=__doc__.split('\n\n', 1)[1],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('bag', metavar='BAG', help='input bag (rosbag2 folder or ROS 1 file)')
    t = ToolSettings.declaration
    for key in ('joint', 'axes_prefix', 'start', 'axes_duration', 'save', 'name'):
        add_flag(p, t(key))
    p.set_defaults(func=run)
    return p


class InputError(Exception):
    """A bag or setting that cannot give axes (exit 2)."""


def read_pair(bag: Path, prefixes: list[str]) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """(stamps s (n,), [gyr_a, gyr_b, acc_a, acc_b], [skip_a, skip_b]) of A's samples joined with
    B's nearest; skip: the accelerometer clipped there (core.saturation's causal rule over each
    sensor's samples in stamp order, as the fused filter marks them: ``accel_skipped``)."""
    from wimu_ros.core.saturation import SaturationDetector
    from wimu_ros.bag import reader as rd

    if not bag.exists():
        raise InputError(f'{bag}: no such bag')
    try:
        bag_reader = rd.BagReader(bag)
    except (OSError, ValueError) as exc:
        raise InputError(str(exc)) from None
    with bag_reader as reader:
        # P/imu/data_raw, else a sensor_msgs/Imu P/imu/data (reader.imu_input, as wimu process)
        topics = [rd.imu_input(reader.topics, p) or rd.prefix_topic(p, rd.DATA_RAW) for p in prefixes]
        for p, t in zip(prefixes, topics):
            if t not in reader.topics:
                have = ', '.join(rd.imu_prefixes(reader.topics) + rd.data_only_prefixes(reader.topics)) or 'none'
                raise InputError(f'--prefix {p}: {bag} has no {t} (IMU prefixes in it: {have})')
        data: dict[str, tuple[list, list, list]] = {t: ([], [], []) for t in topics}
        for topic, _, t, msg in reader.messages(topics):
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec or t
            if msg.angular_velocity_covariance[0] == -1.0:
                raise InputError(f'--prefix {prefixes[topics.index(topic)]}: {topic} has no gyroscope '
                                 '(angular_velocity_covariance[0] = -1)')
            w, a = msg.angular_velocity, msg.linear_acceleration
            data[topic][0].append(stamp)
            data[topic][1].append((w.x, w.y, w.z))
            data[topic][2].append((a.x, a.y, a.z))
    (ta, ga, fa), (tb, gb, fb) = ((np.array(s, dtype=np.int64), np.array(g, float).reshape(-1, 3),
                                   np.array(f, float).reshape(-1, 3)) for s, g, f in (data[t] for t in topics))
    for p, ts in zip(prefixes, (ta, tb)):
        if len(ts) < 2:
            raise InputError(f'--prefix {p}: fewer than 2 samples in {bag}')
    oa, ob = np.argsort(ta, kind='stable'), np.argsort(tb, kind='stable')
    ta, ga, fa, tb, gb, fb = ta[oa], ga[oa], fa[oa], tb[ob], gb[ob], fb[ob]
    period = float(np.median(np.diff(ta)))
    k = np.clip(np.searchsorted(tb, ta), 1, len(tb) - 1)
    k = np.where(np.abs(tb[k - 1] - ta) <= np.abs(tb[k] - ta), k - 1, k)
    near = np.abs(tb[k] - ta) <= 0.5 * period
    t = (ta - ta[0]) * 1e-9
    skip_a, skip_b = (SaturationDetector().rows(np.where(np.all(np.isfinite(f), axis=1)[:, None], f, np.nan))
                      for f in (fa, fb))
    return t, [ga, np.where(near[:, None], gb[k], np.nan), fa, np.where(near[:, None], fb[k], np.nan)], \
        [skip_a, skip_b[k] & near]


def run(args: argparse.Namespace) -> int:
    from wimu_ros.bag import reader as rd
    from wimu_ros.core import joint_axes, mounting

    prefixes = args.prefix or ['/wimu/upper_arm', '/wimu/forearm']
    if len(prefixes) != 2:
        print(f'wimu calibrate-axes: error: --prefix: give exactly two (sensor A, sensor B), got {len(prefixes)}',
              file=sys.stderr)
        return 2
    try:
        t, (ga, gb, fa, fb), (sa, sb) = read_pair(Path(args.bag), prefixes)
    except InputError as exc:
        print(f'wimu calibrate-axes: error: {exc}', file=sys.stderr)
        return 2
    rate = 1.0 / float(np.median(np.diff(t)))
    pick = (t >= args.start - 1e-6) & (t < args.start + args.duration - 1e-6)
    if not np.any(pick):
        print(f'wimu calibrate-axes: error: --start {args.start:g}: the recording is {t[-1]:.1f} s long',
              file=sys.stderr)
        return 2
    first = int(np.flatnonzero(pick)[0])
    f = joint_axes.estimate_hinge_axes if args.joint == 'hinge' else joint_axes.estimate_elbow_axes
    est = f(ga[pick], gb[pick], fa[pick], fb[pick], rate, t0=float(t[first]), acc_skipped_a=sa[pick],
            acc_skipped_b=sb[pick])
    names = tuple(rd.sensor_name(p) for p in prefixes)
    line = (f'{args.joint} axes of {names[0]} -> {names[1]} from {est.t_start:.1f}-{est.t_end:.1f} s at '
            f'{rate:.1f} Hz: axis_a {np.round(est.axis_a, 4).tolist()}, axis_b {np.round(est.axis_b, 4).tolist()} '
            f'(RMS residual {est.rms_residual:.3g}, excitation {est.excitation:.2f}'
            + ('' if est.axis_sd_deg is None else
               f', standard error {est.axis_sd_deg[0]:.2f} / {est.axis_sd_deg[1]:.2f} deg') + ')')
    if not est.ok:
        print(f'wimu calibrate-axes: not estimated: {est.message}', file=sys.stderr)
        return 1
    clipped = int(sa[pick].sum()), int(sb[pick].sum())
    if any(clipped):
        line += (f'; the accelerometer clipped in {clipped[0]} / {clipped[1]} of the samples (core.saturation): '
                 'not used for the tilt or the joint position')
    print(line + (f'; {est.message}' if est.message else ''))
    if args.save:
        try:
            path = mounting.save_joint_axes(args.save, [mounting.JointAxes.from_estimate(est, names, args.name)])
        except (mounting.MountingError, OSError) as exc:
            print(f'wimu calibrate-axes: error: {exc}', file=sys.stderr)
            return 2
        print(f'saved to {path}')
    return 0
