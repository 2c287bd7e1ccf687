"""`ros2 run wimu_ros calibrate`: the interactive calibration in the terminal.

Takes the options of `wimu calibrate` either as plain arguments
(``calibrate --source sf --node-id 2``) or as ROS parameters of the same names
with underscores (``calibrate --ros-args -p source:=sf -p node_id:=2
-p calibration_dir:=~/wimu_cal``, ``--params-file`` too; node name
``wimu_calibrate``). It reads the sensor link itself (the driver must not hold
the same serial port) and publishes nothing: rclpy is used only to read the
parameters.
"""
from __future__ import annotations

import argparse
import sys
from typing import Optional

from wimu_ros.commands.calibrate import add_arguments, run

NODE_NAME = 'wimu_calibrate'


def _ros_parameters(parser: argparse.ArgumentParser, args: argparse.Namespace,
                    ros_argv: list[str]) -> None:
    """Overwrite ``args`` with the ROS parameters given after --ros-args."""
    import rclpy
    from rclpy.exceptions import InvalidParameterTypeException, ParameterException

    rclpy.init(args=['calibrate', *ros_argv])
    node = rclpy.create_node(NODE_NAME)
    try:
        for action in parser._actions:
            dest = action.dest
            if dest == 'help':
                continue
            default = getattr(args, dest)
            if dest == 'node_id':
                default = default[0] if default else 1
            try:
                node.declare_parameter(dest, default)
            except (InvalidParameterTypeException, ParameterException) as exc:
                raise SystemExit(f"[FATAL] parameter '{dest}': expected "
                                 f'{type(default).__name__} like {default!r} ({exc})') from None
            value = node.get_parameter(dest).value
            if action.choices is not None and value not in action.choices:
                raise SystemExit(f"[FATAL] parameter '{dest}' = {value!r} is not allowed; "
                                 f"allowed values: {', '.join(action.choices)}")
            if value != default:
                setattr(args, dest, [value] if dest == 'node_id' else value)
    finally:
        node.destroy_node()
        rclpy.shutdown()


def main(argv: Optional[list[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog='calibrate', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    ros_argv: list[str] = []
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        argv, ros_argv = argv[:i], argv[i:]
    args = parser.parse_args(argv)
    if ros_argv:
        _ros_parameters(parser, args, ros_argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        print('\ncalibration interrupted, nothing written for this sensor', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
