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

from wimu_ros.commands.calibrate import PORT_EXPECTED, add_arguments, port_missing, run
from wimu_ros.core.settings import CalibrationSettings

NODE_NAME = 'wimu_calibrate'
PARAMS = CalibrationSettings.params()


def _fatal(text: str) -> SystemExit:
    """A bad parameter: one line, exit status 2 (as every wimu_ros node)."""
    print(f'[FATAL] {text}', file=sys.stderr, flush=True)
    return SystemExit(2)


def _ros_parameters(args: argparse.Namespace, ros_argv: list[str]) -> None:
    """Overwrite ``args`` with the ROS parameters given after --ros-args (the declarations
    of core.settings.CalibrationSettings, checked as every node's parameters are)."""
    import rclpy

    from wimu_ros.nodes.params import ParameterValueError, declare_all, unknown_parameters

    rclpy.init(args=['calibrate', *ros_argv])
    node = rclpy.create_node(NODE_NAME)
    try:
        try:
            values = declare_all(node, CalibrationSettings.params())
        except ParameterValueError as exc:
            raise _fatal(str(exc)) from None
        for decl in CalibrationSettings.params():
            if values[decl.name] != decl.default:   # given as a parameter
                setattr(args, decl.name, values[decl.name])
        for line in unknown_parameters([node], ['calibrate', *ros_argv]):
            node.get_logger().warning(line)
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
        try:
            _ros_parameters(args, ros_argv)
        except SystemExit as exc:
            return int(exc.code or 0)
    if port_missing(args):
        print(f"[FATAL] parameter 'port' = {args.port!r} is not allowed: {PORT_EXPECTED}",
              file=sys.stderr, flush=True)
        return 2
    try:
        return run(args)
    except KeyboardInterrupt:
        print('\ncalibration interrupted, nothing written for this sensor', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
