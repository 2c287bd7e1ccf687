"""Parameter declaration with validation for the wimu_ros nodes.

A bad value is refused at start: the node logs one line naming the parameter,
the value given and the allowed values, and exits with status 2.
"""
from __future__ import annotations

import os
from typing import Any, Callable, Sequence

from rcl_interfaces.msg import ParameterDescriptor

from wimu_ros.core.settings import (Setting, SettingError, parse_sensors, sensor_names,  # noqa: F401 (nodes import them here)
                                    topic_prefix_ok)


class ParameterValueError(SettingError):
    """A parameter has a value the node cannot use."""


Param = Setting
"""A node parameter is a setting's declaration (core.settings): a node's ``PARAMS`` lists
declarations of the stages' settings objects (test_settings checks each is one)."""


def positive(v) -> bool:
    return float(v) > 0


def _floating(default: Any) -> bool:
    """A float parameter, or a list of floats: whole numbers are accepted for it too."""
    if isinstance(default, float):
        return True
    return isinstance(default, list) and bool(default) and all(isinstance(x, float) for x in default)


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _to_float(p: Param, value: Any) -> Any:
    """``value`` of a float (list) parameter as float(s): 90 -> 90.0, [2, 4] -> [2.0, 4.0]."""
    if isinstance(p.default, float):
        if _number(value):
            return float(value)
    elif not isinstance(value, (str, bytes)) and hasattr(value, '__len__') and all(_number(x) for x in value):
        return [float(x) for x in value]
    raise ParameterValueError(f"parameter '{p.name}' has the wrong type: expected "
                              f"{'a number' if isinstance(p.default, float) else 'a list of numbers'} "
                              f"like {p.default!r}, got {value!r}")


def declare_all(node, params: Sequence[Param]) -> dict[str, Any]:
    """Declare ``params`` on ``node``, read and validate them; return name -> value.

    Raises ParameterValueError (message names the parameter) on a bad value,
    including a value of the wrong type given on the command line or in a file.
    Float parameters (and float lists) also take whole numbers (``rate_hz:=100``).
    They are declared read only: a node takes each value once, at start.
    """
    import array

    from rclpy.exceptions import InvalidParameterTypeException, ParameterException

    values = {}
    for p in params:
        floating = _floating(p.default)
        empty = p.default == []   # ROS has no empty typed list: one value or a list of them
        try:
            # read only: every value is taken once, at start; `ros2 param set` is refused with
            # that reason rather than accepted and ignored (and then reported as in use)
            node.declare_parameter(p.name, p.default, ParameterDescriptor(description=p.description,
                                                                          dynamic_typing=floating or empty,
                                                                          read_only=True))
        except (InvalidParameterTypeException, ParameterException) as exc:
            raise ParameterValueError(
                f"parameter '{p.name}' has the wrong type: expected "
                f"{type(p.default).__name__} like {p.default!r} ({exc})") from None
        value = node.get_parameter(p.name).value
        if empty:
            value = list(value) if isinstance(value, (list, tuple, array.array)) else [value]
        try:
            values[p.name] = p.validate(_to_float(p, value) if floating else value, f"parameter '{p.name}'")
        except SettingError as exc:
            raise ParameterValueError(str(exc)) from None
    return values


LAUNCH_PARAMS_PREFIX = 'launch_params_'
"""launch_ros writes a Node's ``parameters=[{...}]`` dicts to a temporary file named so, under
``/**`` (``Node._create_params_file_from_dict``): one node's parameters, not a shared file's."""


def shared_file_parameters(args=None) -> set[str]:
    """Names that only a params file's sections for any node (``/**``, ``/ns/*``; not
    ``/**/wimu_orientation``, which names its node) give:
    meant for several nodes (the shipped config/wimu.yaml's ``/**`` ``method`` is the
    orientation's and joint_angles', not the driver's), so a node that does not declare one of them
    is not warned for it. A name also given with ``-p`` is not among them (``-p`` is for every
    node too, but typed for this run: a typo there is warned), nor one of a launch file's
    ``parameters=[{...}]`` (``LAUNCH_PARAMS_PREFIX``: for this node, though under ``/**``)."""
    import sys

    argv = list(sys.argv if args is None else args)
    files, cli = [], set()
    for flag, value in zip(argv, argv[1:]):
        if flag == '--params-file':
            files.append(value)
        elif flag in ('-p', '--param') and ':=' in value:
            cli.add(value.split(':=', 1)[0].rsplit(':', 1)[-1])
    if not files:
        return set()
    import yaml

    names: set[str] = set()
    for path in files:
        if os.path.basename(path).startswith(LAUNCH_PARAMS_PREFIX):
            continue  # a launch file's parameters=[{...}] for this node: as -p (a typo warned)
        try:
            with open(path, encoding='utf-8') as f:
                data = yaml.safe_load(f)
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            continue
        for key, section in (data.items() if isinstance(data, dict) else ()):
            params = section.get('ros__parameters') if isinstance(section, dict) else None
            if '*' in str(key).rsplit('/', 1)[-1] and isinstance(params, dict):  # /**, /ns/*: any node
                names |= {str(n) for n in params}
    return names - cli


def unknown_parameters(nodes: Sequence[Any], args=None) -> list[str]:
    """One line per parameter given (-p, params file) that none of ``nodes`` declares,
    with the closest declared name (a typo like ``metod`` is otherwise silently ignored);
    not for the names of a params file's wildcard sections (``shared_file_parameters``)."""
    import difflib

    declared: set[str] = set()
    given: set[str] = set()
    for node in nodes:
        declared |= set(node._parameters)
        given |= set(getattr(node, '_parameter_overrides', {}))
    lines = []
    for name in sorted(given - declared - shared_file_parameters(args)):
        close = difflib.get_close_matches(name, sorted(declared), n=1, cutoff=0.6)
        lines.append(f"unknown parameter '{name}' ignored" +
                     (f"; did you mean '{close[0]}'?" if close else
                      f"; known: {', '.join(sorted(declared))}"))
    return lines


STOP = None  # threading.Event set by SIGINT/SIGTERM (see init_rclpy)


def init_rclpy(args=None) -> None:
    """rclpy.init with Ctrl-C and SIGTERM only setting a flag that the spin loop checks.

    No exception is thrown into whatever rclpy call is running; the node
    closes its links and bags and logs its summary while the context is
    still valid, and only then is rclpy shut down.
    """
    import signal
    import threading

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    global STOP
    STOP = threading.Event()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, lambda signum, frame: STOP.set())
    signal.signal(signal.SIGTERM, lambda signum, frame: STOP.set())


def read_raw(raw: bytes, msg_type: Any, reader: Callable[[bytes], Any]) -> Any:
    """``reader(raw)`` (a bag.cdr_fast reader such as ``ImuIn.of``) of a raw subscription's
    bytes; for bytes it does not take as they are (another byte order, say), the message as
    rclpy reads it and writes it again. None when even that does not suit the reader."""
    got = reader(raw)
    if got is None:
        from rclpy.serialization import deserialize_message, serialize_message
        got = reader(serialize_message(deserialize_message(raw, msg_type)))
    return got


def with_receive_time(callback: Callable[[bytes, int], None], sim_clock: Any = None) -> Callable:
    """A subscription callback getting each message's receive time: ``callback(raw,
    received_ns)``, ``received_ns`` the middleware's ``received_timestamp`` (the system clock
    at reception, what ``wimu record`` writes as a bag's log time; the time now where the
    middleware gives none). With ``sim_clock`` (the node's clock, use_sim_time: a replay's
    /clock) the receive time is that clock at the message's take, one read per message,
    the time `wimu play --clock` / `ros2 bag play --clock` gives it: the recording's log
    time, what `wimu process` takes; before the first /clock (the clock at 0) the
    ``received_timestamp``.

    rclpy passes MessageInfo to a callback of two parameters, which it tells by the
    signature; rclpy Jazzy's EventsExecutor then calls it with one argument, the (message,
    info) tuple, the Python executors with two: this callable takes both.
    """
    import inspect
    import time

    now = sim_clock.now if sim_clock is not None else None

    def call(*args):
        raw, info = args if len(args) == 2 else args[0]
        callback(raw, info.get('received_timestamp') or time.time_ns())

    def call_sim(*args):
        raw, info = args if len(args) == 2 else args[0]
        callback(raw, now().nanoseconds or info.get('received_timestamp') or time.time_ns())

    if sim_clock is not None:
        call = call_sim

    two = inspect.Parameter.POSITIONAL_ONLY
    call.__signature__ = inspect.Signature([inspect.Parameter('msg', two), inspect.Parameter('info', two)])
    return call


def make_executor(events: bool = True):
    """The executor a wimu_ros node spins with: rclpy's EventsExecutor
    (rclpy.experimental) when ``events``, else one SingleThreadedExecutor.

    The driver (and ``lab``, which holds it) spins a SingleThreadedExecutor: its link
    thread decodes and publishes on its own, the executor only runs its 1 Hz timer (no
    gain from the EventsExecutor there); once, with the EventsExecutor, a recorder missed
    about 10 % of the driver's messages in ``wimu soak``, not reproduced since
    (benchmarks/README.md).

    The EventsExecutor takes a message to its callback without the wait-set
    rebuild of rclpy's Python executors; ``spin_until_interrupted``'s bounded
    ``spin_once`` calls return on time with it (it "hung" only in a loop that
    spun without a timeout). ``WIMU_EXECUTOR=single`` (environment) chooses the
    SingleThreadedExecutor for every node, ``WIMU_EXECUTOR=events`` the EventsExecutor
    for every node, the driver and ``lab`` too; the SingleThreadedExecutor is also the
    fallback where rclpy has no
    EventsExecutor. (rclpy's MultiThreadedExecutor used a whole core and fell
    behind at the paper's 2 x 20 Hz.)
    """
    import os

    from rclpy.executors import SingleThreadedExecutor

    choice = os.environ.get('WIMU_EXECUTOR', '')
    if choice == 'events' or (events and choice != 'single'):
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            pass
        else:
            return EventsExecutor()
    return SingleThreadedExecutor()


def spin_until_interrupted(executor) -> None:
    """Spin in short waits until SIGINT/SIGTERM (or rclpy shutdown)."""
    import rclpy

    while rclpy.ok() and not (STOP is not None and STOP.is_set()):
        executor.spin_once(timeout_sec=0.2)


def publish_wanted(pub: Any, direct: bool) -> bool:
    """Whether to publish on ``pub``: always, except for a stage of the ``lab`` node that hands
    its messages on directly (``direct``), where only subscribers outside count."""
    return not direct or pub.get_subscription_count() > 0


def run_nodes(factories: Sequence[Callable[[], Any]], args=None, events: bool = True) -> int:
    """Init rclpy, build the nodes, spin them on one executor until Ctrl-C or SIGTERM.

    A bad parameter is refused with one line and exit status 2. At the end each node's
    ``close()`` (links, bags, summary log) runs while the context is still valid, then
    ``flush_nodes`` waits (bounded) for reliable subscribers to acknowledge the tail.
    """
    import sys

    import rclpy
    from rclpy.executors import ExternalShutdownException

    init_rclpy(args)
    nodes = []
    executor = make_executor(events)
    try:
        for factory in factories:
            nodes.append(factory())
            executor.add_node(nodes[-1])
        for line in unknown_parameters(nodes, args):
            nodes[0].get_logger().warning(line)
        freeze_startup_objects()
        spin_until_interrupted(executor)
    except SettingError as exc:  # ParameterValueError, or a setting refused deeper down
        print(f'[FATAL] {exc}', file=sys.stderr, flush=True)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in reversed(nodes):
            close = getattr(node, 'close', None)
            if close:
                close()
        if nodes and rclpy.ok():
            flush_nodes(nodes)
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


def freeze_startup_objects() -> None:
    """Collect once, then move every object alive (modules, rclpy, numpy, scipy, the type store,
    the nodes: about 43 k) out of the garbage collector's reach (``gc.freeze``), before the
    first message. Python's full collection otherwise walks them all now and then while
    samples flow: 27 ms on a quiet 2-core machine, 44-103 ms on a loaded one (measured in
    the driver, orientation and joint_angles nodes at 8 x 100 Hz), a stall every message in
    that moment waits for. Later collections see only what was made after; the frozen
    objects live as long as the node anyway."""
    import gc

    gc.collect()
    gc.freeze()


def flush_nodes(nodes: Sequence[Any]) -> None:
    """At shutdown, once the nodes are closed (no more messages): wait for every reliable
    subscriber to acknowledge what the nodes published (``qos.wait_for_acks``, bounded in
    all), warning once when the wait ends with topics not acknowledged."""
    from wimu_ros.nodes.qos import not_acked_line, wait_for_acks

    pubs = [pub for node in nodes for pub in node.publishers if pub.topic_name != '/parameter_events']
    late = wait_for_acks(pubs)
    if late:
        nodes[0].get_logger().warning(not_acked_line(late))


def run_node(factory: Callable[[], Any], args=None, events: bool = True) -> int:
    """``run_nodes`` for one node: what each executable's main() calls."""
    return run_nodes([factory], args, events)
