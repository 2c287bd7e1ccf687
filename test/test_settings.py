"""Every setting is declared once (core.settings): node parameters, `wimu` flags and
config/wimu.yaml are derived from the declarations and cannot drift from them; a bad
value is refused with the same words in every entry point (one line, exit 2)."""
from __future__ import annotations

import os

import pytest
import yaml

from conftest import REPO, run_cli
from wimu_ros.core import settings as S

CONFIG = REPO / 'config' / 'wimu.yaml'
DECLARED = {id(d): d for stage in S.STAGES for d in stage.declarations().values()}
NODES = {'wimu_driver': 'driver', 'wimu_orientation': 'orientation', 'wimu_joint_angles': 'joint_angles',
         'wimu_simulator': 'simulator', 'wimu_calibrate': 'calibrate'}
COMMANDS = ['process', 'simulate', 'demo', 'calibrate', 'record', 'play', 'evaluate', 'plot', 'reindex',
            'sf-server', 'soak', 'calibrate-axes']
"""`wimu` subcommands whose every flag is a declaration (all of them: test_all_commands_are_covered)."""
POSITIONAL = {'process': ['in', 'out'], 'simulate': ['out'], 'record': ['out'], 'play': ['in'],
              'evaluate': ['in'], 'plot': ['in'], 'reindex': ['in'], 'calibrate-axes': ['in']}


def node_params() -> dict[str, list]:
    import importlib
    return {node: importlib.import_module(f'wimu_ros.nodes.{module}').PARAMS for node, module in NODES.items()}


def subparsers() -> dict:
    from wimu_ros.cli import build_parser
    return next(a for a in build_parser()._actions if a.dest == 'command').choices


def flags(command: str) -> list:
    return [a for a in subparsers()[command]._actions if a.option_strings and a.dest != 'help']


def test_every_stage_builds_with_its_defaults_and_names_a_bad_value():
    for stage in S.STAGES:
        obj = stage()
        for name, decl in stage.declarations().items():
            assert getattr(obj, name) == decl.default, (stage.__name__, name)
            assert decl.help, f'{stage.__name__}.{name} has no help'
    with pytest.raises(S.SettingError, match=r"^setting 'history_size' = 0 is not allowed: expected an integer"):
        S.OrientationSettings(history_size=0)
    with pytest.raises(S.SettingError, match=r"^setting 'method' = 'magic' is not allowed; allowed values: "
                                             r'paper, ecompass, fused$'):
        S.OrientationSettings(method='magic')
    assert S.JointSettings(trunk_timeout=2).trunk_timeout == 2.0


@pytest.mark.parametrize('node', NODES)
def test_every_node_parameter_is_a_declaration(node):
    params = node_params()[node]
    names = [p.name for p in params]
    assert len(names) == len(set(names)), names
    strays = [p.name for p in params if id(p) not in DECLARED]
    assert strays == [], f'{node}: declare {strays} in core.settings (a stage) and list the declaration'


@pytest.mark.parametrize('command', COMMANDS)
def test_every_flag_is_a_declaration_with_its_default(command):
    for action in flags(command):
        decl = getattr(action, 'setting', None)
        assert decl is not None and id(decl) in DECLARED, \
            f'wimu {command} {action.option_strings[-1]}: add it with core.settings.add_flag'
        assert decl.option in action.option_strings
        default = action.default if decl.kind != 'repeat' or decl.default is None else []
        assert default == decl.cli_default, (command, decl.name, default, decl.cli_default)


@pytest.mark.parametrize('command', COMMANDS)
def test_every_flag_shows_its_declarations_help_choices_and_default(command):
    """A flag's help is its declaration's (plus presentation added after it), with the
    declared default and choices: written once, they cannot drift."""
    for action in flags(command):
        decl = action.setting
        text = action.help.replace('%%', '%')
        assert text.startswith(decl.help), (command, decl.option, text)
        shown = decl.cli_default
        if shown not in (None, False, '', []):
            words = ' '.join(map(str, shown)) if isinstance(shown, list) else str(shown)
            assert text.endswith(f'(default {words})'), (command, decl.option, text)
        else:
            assert '(default ' not in text[len(decl.help):], (command, decl.option, text)
        choices = decl.allowed_choices
        if choices is not None and decl.metavar is None:
            assert action.metavar == '{' + ','.join(map(str, choices)) + '}', (command, decl.option)
    usage = subparsers()[command].format_help()   # argparse renders every help text
    assert usage


def test_process_options_are_the_declarations_of_the_process_flags():
    """`wimu process`'s options object (bag.processor.ProcessOptions) holds the stages'
    declarations themselves: no second default; every flag lands in it by its declaration."""
    import dataclasses

    from wimu_ros.bag.processor import ProcessOptions
    from wimu_ros.cli import build_parser
    decls = ProcessOptions.declarations()
    own = [f.name for f in dataclasses.fields(ProcessOptions) if f.name not in decls]
    assert own == ['chunk'], own
    assert all(id(d) in DECLARED for d in decls.values())
    defaults = ProcessOptions()
    assert all(getattr(defaults, n) == d.default for n, d in decls.items())
    by_id = {id(d) for d in decls.values()}
    strays = [a.setting.option for a in flags('process') if id(a.setting) not in by_id]
    assert strays == [], f'wimu process flags that do not reach ProcessOptions: {strays}'
    args = build_parser().parse_args(['process', 'in', 'out', '--inclination', '30', '--estimate-heading',
                                      '--reference-window', '1', '2', '--prefix', '/a', '--prefix', '/b',
                                      '--rate', '50', '--mounting', 'm.yaml', '--constraint', '/a:/b:elbow'])
    opts = S.from_args(ProcessOptions, args)
    assert (opts.magnetic_inclination_deg, opts.reference_estimate_heading, opts.capture_window, opts.rate_hz,
            opts.named_prefixes, opts.mounting_file, opts.constraint_specs) == \
        (30.0, True, (1.0, 2.0), 50.0, ['/a', '/b'], 'm.yaml', ['/a:/b:elbow'])
    plain = S.from_args(ProcessOptions, build_parser().parse_args(['process', 'in', 'out']))
    assert plain == dataclasses.replace(defaults, prefixes=[], constraints=[])   # (a flag starts empty)
    assert plain.named_prefixes is None and plain.constraint_specs == [] and plain.capture_window is None
    with pytest.raises(S.SettingError, match=r"^setting 'history_size' = 0 is not allowed"):
        ProcessOptions(history_size=0)


def test_config_file_values_are_the_declared_defaults():
    doc = yaml.safe_load(CONFIG.read_text())
    params = node_params()
    common = doc['/**']['ros__parameters']
    for node, declared in params.items():
        by_name = {p.name: p for p in declared}
        section = doc[node]['ros__parameters']
        for name, value in {**{k: v for k, v in common.items() if k in by_name}, **section}.items():
            assert name in by_name, f'{CONFIG}: {node}.{name} is not a parameter of {node}'
            assert value == by_name[name].default, (node, name, value, by_name[name].default)
        # (a params file cannot hold an empty list: such a parameter is left out)
        missing = [n for n in by_name if n not in section and n not in common and by_name[n].default != []]
        assert missing == [], f'{CONFIG}: {node} does not document {missing}'
    assert set(doc) == {'/**', *params}, sorted(doc)


def _bad_values(decl: S.Setting) -> list:
    """Values the declaration must refuse (text for a flag)."""
    out = []
    if decl.allowed_choices is not None:
        out.append('magic' if isinstance(decl.default, str) else '7')
    if decl.limit is not None:
        lim = decl.limit
        out.append(str(lim.hi * 2 + 1) if lim.hi < 1e300 else str(lim.lo - 1) if lim.lo > -1e300 else 'nan')
        out.append('nan')
    return out


def _typed(decl: S.Setting, bad: str):
    """``bad`` as a node parameter value of the declaration's type (None: none)."""
    sample = decl.default[0] if isinstance(decl.default, list) and decl.default else \
        decl.element if decl.default is None or decl.default == [] else decl.default
    if isinstance(sample, str):
        value = bad
    elif isinstance(sample, float):
        value = float(bad)
    elif bad == 'nan':
        return None
    else:
        value = int(float(bad))
    return [value] * len(decl.default) if isinstance(decl.default, list) else value


@pytest.mark.parametrize('command', COMMANDS)
def test_flags_refuse_a_bad_value_in_one_line_naming_the_flag_and_allowed_values(command, tmp_path):
    positional = [str(tmp_path / a) for a in POSITIONAL.get(command, [])]
    checked = 0
    for action in flags(command):
        decl = action.setting
        for bad in _bad_values(decl):
            n = len(decl.default) if decl.kind == 'numbers' else 1
            rc, err = run_cli([command, *positional, decl.option, *[bad] * n])
            lines = err.strip().splitlines()
            assert rc == 2 and len(lines) == 1, (decl.option, bad, err)
            head = f'wimu {command}: error: argument {decl.option}: {bad!r} '
            assert lines[0].startswith(head), lines
            typed = _typed(decl, bad)
            reason = decl.refusal(typed[0] if decl.kind == 'numbers' else typed) if typed is not None else None
            assert lines[0][len(head):].startswith(reason or 'is not allowed'), (lines[0], reason)
            checked += 1
    assert checked >= (0 if command in ('plot', 'reindex') else 1)   # (those two have no range or choice)


def test_all_commands_are_covered():
    from wimu_ros.cli import SUBCOMMANDS
    assert sorted(COMMANDS) == sorted(SUBCOMMANDS)


def test_node_refuses_a_bad_value_with_the_words_of_the_flag(rcl):
    """Every declared parameter of every node: a bad value -> ParameterValueError, one line
    naming the parameter and the allowed values, the same words the flag uses."""
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from wimu_ros.nodes.params import ParameterValueError, declare_all
    checked = 0
    for node, params in node_params().items():
        for p in params:
            for bad in _bad_values(p):
                value = _typed(p, bad)
                if value is None:
                    continue
                n = Node(f'settings_{node}', context=rcl, parameter_overrides=[Parameter(p.name, value=value)])
                try:
                    with pytest.raises(ParameterValueError) as exc:
                        declare_all(n, params)
                finally:
                    n.destroy_node()
                text = str(exc.value)
                assert text == f"parameter '{p.name}' = {value!r} {p.refusal(value)}", text
                checked += 1
    assert checked >= 20


def test_checking_the_driver_parameters_imports_no_simulator_or_scipy():
    """A node's parameters are checked at start: their choices must not import modules the
    node does not need (the driver once took 3 s longer to start under load and missed the
    simulator's first frames)."""
    import subprocess
    import sys
    code = ('import sys; import wimu_ros.nodes.driver as d; from wimu_ros.core.settings import DriverSettings; '
            '[p.validate(p.default) for p in d.PARAMS]; DriverSettings(); '
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy' or m == 'wimu_ros.core.simulate'))")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == '[]', out.stdout + out.stderr


def test_simulator_and_calibrate_nodes_start_with_the_config_file(ros_env, tmp_path):
    """Their sections override the `/**` values their parameters do not take (the
    simulator's `sensors` is a number, the calibration's `method` minmax or ellipsoid)."""
    import subprocess
    import sys
    import signal
    import time
    log = tmp_path / 'simulator.log'
    with open(log, 'w') as out:
        sim = subprocess.Popen([sys.executable, '-m', 'wimu_ros.nodes.simulator', '--ros-args', '--params-file',
                                str(CONFIG)], env=ros_env, stdout=out, stderr=subprocess.STDOUT, cwd=REPO)
        try:
            deadline = time.monotonic() + 90
            while 'simulated base station' not in log.read_text():
                assert sim.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.1)
        finally:
            sim.send_signal(signal.SIGINT)
            code = sim.wait(timeout=30)
    assert code == 0 and '(cycle, slow, 20.0 Hz, 2 sensors, gyro False)' in log.read_text(), log.read_text()
    # (no -p: a node section of a params file wins over -p, which ROS scopes to all nodes)
    calib = subprocess.run([sys.executable, '-m', 'wimu_ros.nodes.calibrate', '--ros-args', '--params-file',
                            str(CONFIG)], env=ros_env, capture_output=True, text=True, timeout=120, cwd=REPO,
                           stdin=subprocess.DEVNULL)
    # the parameters are taken; then the serial port /dev/ttyUSB0 is refused by name when it
    # does not exist (checked once they are: exit 2, that one line), or, where it exists,
    # the closed input aborts (exit 1)
    if os.path.exists('/dev/ttyUSB0'):
        assert calib.returncode == 1 and 'not allowed' not in calib.stderr, calib.stderr
        assert 'calibration aborted' in calib.stderr, calib.stderr
    else:
        assert calib.returncode == 2, calib.stderr
        assert calib.stderr.strip().splitlines()[-1].startswith(
            "[FATAL] parameter 'port' = '/dev/ttyUSB0' is not allowed: expected the path of an existing serial device")
        assert calib.stderr.count('not allowed') == 1, calib.stderr


@pytest.mark.parametrize('params, argv, window, heading_deg', [
    ({}, [], None, 0.0),   # [0, 0]: no capture at start; the heading faced: 0 deg
    ({'reference_window': [0, 0], 'reference_heading_deg': -45}, ['--reference-window', '0', '0',
                                                                  '--reference-heading', '-45'], None, -45.0),
    ({'reference_window': [0.5, 2.0], 'reference_heading_deg': 30}, ['--reference-window', '0.5', '2',
                                                                     '--reference-heading', '30'], (0.5, 2.0), 30.0),
    ({'reference_window': [0.0, 1.5], 'reference_heading_deg': 30.0, 'reference_estimate_heading': True},
     ['--reference-window', '0', '1.5', '--reference-heading', '30', '--estimate-heading'], (0.0, 1.5), None),
])
def test_joint_angles_node_and_wimu_process_read_the_capture_settings_alike(rcl, params, argv, window,
                                                                            heading_deg):
    """reference_window [0, 0] is "no capture at start" and reference_estimate_heading
    replaces reference_heading_deg by an estimate (None): the joint_angles node (its
    parameters) and `wimu process` (its flags, ProcessOptions) get the same window and the
    same posture from one rule (core.settings.JointSettings), whole numbers included."""
    import math

    from rclpy.parameter import Parameter

    from wimu_ros.bag.processor import ProcessOptions
    from wimu_ros.cli import build_parser
    from wimu_ros.nodes.joint_angles import JointAnglesNode
    overrides = [Parameter('definition', value='exact'), *(Parameter(k, value=v) for k, v in params.items())]
    node = JointAnglesNode(context=rcl, parameter_overrides=overrides)
    try:
        live_window = None if node.alignment.window is None else (node.alignment.window.t0, node.alignment.window.t1)
        live_heading = node.posture.heading
        live_capture = None if node.alignment.window is None else node.alignment.window.posture.heading
    finally:
        node.destroy_node()
    opts = S.from_args(ProcessOptions, build_parser().parse_args(['process', 'in', 'out', *argv]))
    offline = opts.alignment()
    assert live_window == opts.capture_window == window
    assert (offline is None) == (window is None)   # (no mounting file: only a window asks for alignment)
    want = None if heading_deg is None else math.radians(heading_deg)
    assert live_heading == want
    if window is not None:
        assert (offline.window.t0, offline.window.t1) == window
        assert live_capture == offline.window.posture.heading == want
        assert node.posture == offline.window.posture
