"""Every setting of the pipeline, declared once, grouped in one settings object per stage.

A stage's settings object is a frozen dataclass (as vqf's ``VQFParams``): each field is
one ``Setting`` with its type (the default's), default, allowed values (``limit``, a
``core.limits.Limit``; ``choices``; or a ``check`` with its words in ``allowed``) and
help. Everything else is derived from these declarations:

* ROS parameters: a node's ``PARAMS`` list holds the declarations themselves
  (``nodes.params.declare_all`` declares and validates them);
* ``wimu`` flags: ``add_flag(parser, setting)`` (``--name-with-dashes`` unless the
  declaration names its ``flag``; a list of strings is a repeated flag, a list of
  numbers takes that many values, a ``False`` default is a switch);
* config/wimu.yaml: test/test_settings.py checks each value it sets against the
  declaration of the node parameter it sets.

A bad value is refused with the same words wherever it comes from
(``Setting.refusal``): the node says ``parameter 'rate_hz' = 0.0 is not allowed: ...``,
a flag ``argument --rate: '0' is not allowed: ...``, a settings object built in
Python ``setting 'rate_hz' = 0.0 is not allowed: ...``; nodes and ``wimu`` exit 2.

ROS cannot declare an empty string array: a declared default ``['']`` is the empty
list (its flag starts empty, ``cli_default``).
"""
from __future__ import annotations

import dataclasses
import importlib
import math
from typing import Any, Callable, ClassVar, Mapping, Optional, Sequence, Union

from . import limits
from .limits import DEFAULT_FIELD_STRENGTH_T, MAGNETIC_INCLINATION_DEG, MAX_MOTION_DEG, Limit

Choices = Union[Sequence[Any], Callable[[], Sequence[Any]], None]


class SettingError(ValueError):
    """A setting refused (one line: the setting, the value, what is allowed)."""


def lazy(module: str, name: str) -> Callable[[], tuple]:
    """Choices read from ``module.name`` when first needed (registries living elsewhere,
    modules that would import this one). A node's own parameters must not name a module
    the node does not import anyway: the check imports it at start."""
    def get() -> tuple:
        return tuple(getattr(importlib.import_module(module), name))
    get.__name__ = f'{module}.{name}'
    return get


def _methods() -> tuple:
    from .orientation import ORIENTATION_METHODS  # the registry as it is now (methods registered since count)
    return tuple(ORIENTATION_METHODS.names())


def _fused_presets() -> tuple:
    from .orientation import AUTO_PRESET, FUSED_PRESETS
    return (AUTO_PRESET, *FUSED_PRESETS)


def _finite(v: Any) -> bool:
    return not (isinstance(v, float) and not math.isfinite(v))


@dataclasses.dataclass(frozen=True, eq=False)
class Setting:
    """One setting: its name (the ROS parameter, the attribute of its stage's object),
    default, help and allowed values; ``flag``: the ``wimu`` flag when it is not
    ``--name-with-dashes``; ``metavar``: the flag's value name."""

    name: str
    default: Any
    help: str = ''
    choices: Choices = None
    check: Optional[Callable[[Any], bool]] = None
    allowed: str = ''          # words for the values ``check`` accepts
    limit: Optional[Limit] = None  # numbers (or each number of a list)
    flag: Optional[str] = None
    metavar: Any = None
    element: Any = None        # an empty list or a None default (a flag only): a sample value (its type)
    nargs: Optional[str] = None  # a None default: '+' (values after the flag), 'append' (repeated flag);
    # a list of numbers: '+' any count (its stage checks the count: reference_posture_deg, the chain's)

    # ROS parameter machinery (nodes/params.py) reads the help as the description
    @property
    def description(self) -> str:
        return self.help

    @property
    def allowed_choices(self) -> Optional[tuple]:
        if self.choices is None:
            return None
        return tuple(self.choices() if callable(self.choices) else self.choices)

    @property
    def option(self) -> str:
        """The ``wimu`` flag of this setting."""
        return self.flag or '--' + self.name.replace('_', '-')

    @property
    def dest(self) -> str:
        """The attribute of the parsed flags holding this setting (argparse's from the flag)."""
        return self.option.lstrip('-').replace('-', '_')

    @property
    def kind(self) -> str:
        """switch (bool), repeat (list of strings), numbers (list of numbers), value."""
        d = self.default
        if isinstance(d, bool):
            return 'switch'
        if isinstance(d, list):
            return 'numbers' if d and all(_is_number(x) for x in d) else 'repeat'
        return 'value'

    @property
    def cli_default(self) -> Any:
        """The flag's default: the declared one (``['']``, ROS's empty list, is ``[]``)."""
        if self.kind == 'repeat':
            return [x for x in self.default if x != '']
        return list(self.default) if isinstance(self.default, list) else self.default

    # ------------------------------------------------------------- checking
    def refusal(self, value: Any) -> Optional[str]:
        """None when ``value`` is allowed, else the words after the value:
        ``is not allowed: expected ...`` or ``is not allowed; allowed values: ...``."""
        if value is None and self.default is None:
            return None   # (a flag not given)
        values = value if isinstance(value, (list, tuple)) else [value]
        if self.limit is not None:
            for v in values:
                number = limits._number(v, self.limit.integer)
                if number is None or not self.limit.ok(float(number)):
                    return f'is not allowed: expected {self.limit.words()}'
        if not all(_finite(v) for v in values):
            return 'is not allowed: expected finite numbers'
        if self.kind == 'numbers' and self.nargs != '+' and len(values) != len(self.default):
            return f'is not allowed: expected {len(self.default)} numbers'
        if self.element is not None and not all(isinstance(v, type(self.element)) and not isinstance(v, bool)
                                                for v in values):
            return f'is not allowed: expected {type(self.element).__name__} values like {[self.element]!r}'
        choices = self.allowed_choices
        if choices is not None and value not in choices:
            return f"is not allowed; allowed values: {', '.join(map(str, choices))}"
        if self.check is not None:
            try:
                ok = bool(self.check(value))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                return f'is not allowed; allowed: {self.allowed}'
        return None

    def coerce(self, value: Any) -> Any:
        """``value`` in the declared type where that is exact (an integer limit: 5.0 -> 5)."""
        if self.limit is not None and not isinstance(value, (list, tuple)):
            number = limits._number(value, self.limit.integer)
            return value if number is None else number
        return value

    def validate(self, value: Any, who: Optional[str] = None) -> Any:
        """``value`` (coerced) or SettingError ``<who> = <value> is not allowed ...``."""
        value = self.coerce(value)
        reason = self.refusal(value)
        if reason is not None:
            raise SettingError(f"{who or f'setting {self.name!r}'} = {value!r} {reason}")
        return value

    # ------------------------------------------------------------- command line
    def parse_text(self, text: str) -> Any:
        """One flag value as the declared type (a list setting: one element), checked."""
        import argparse
        sample = (self.default[0] if self.default else self.element) if isinstance(self.default, list) \
            else self.element if self.default is None else self.default
        try:
            if isinstance(sample, bool):
                raise ValueError
            value: Any = (int(text, 0) if isinstance(sample, int) and self.limit is None else
                          limits._number(text, self.limit.integer) if self.limit is not None else
                          float(text) if isinstance(sample, float) else text)
            if value is None:
                raise ValueError
        except ValueError:
            reason = (f'is not allowed: expected {self.limit.words()}' if self.limit is not None else
                      f'is not allowed: expected {type(sample).__name__} like {sample!r}')
            raise argparse.ArgumentTypeError(f'{text!r} {reason}') from None
        if isinstance(self.default, list):   # the element: its own range; the whole list later
            reason = self.refusal(value) if self.kind == 'value' else (
                None if self.limit is None or self.limit.ok(float(value)) else
                f'is not allowed: expected {self.limit.words()}')
        else:
            reason = self.refusal(value)
        if reason is not None:
            raise argparse.ArgumentTypeError(f'{text!r} {reason}')
        return value


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def add_flag(parser, setting: Setting, *aliases: str, **extra) -> Any:
    """The ``wimu`` flag of ``setting`` on ``parser`` (or an argument group); ``aliases``: a
    short form (``-v``); ``extra``: presentation only (``more`` help added to the declared
    one, metavar, required). The action carries the declaration (``action.setting``) for
    test_settings and ``check_args``."""
    help_text = setting.help + (f' ({extra.pop("more")})' if 'more' in extra else '')
    shown = setting.cli_default
    if shown not in (None, False, '', []):
        help_text += f" (default {' '.join(map(str, shown)) if isinstance(shown, list) else shown})"
    if '%' in help_text:
        help_text = help_text.replace('%', '%%')
    kind = setting.kind
    choices = setting.allowed_choices
    metavar = extra.pop('metavar', setting.metavar or (
        '{' + ','.join(map(str, choices)) + '}' if choices is not None else None))
    names = (*aliases, setting.option)
    if setting.default is None:   # a flag only, None when not given
        more = {'nargs': '+'} if setting.nargs == '+' else {'action': 'append'} if setting.nargs == 'append' else {}
        action = parser.add_argument(*names, type=setting.parse_text, default=None, metavar=metavar,
                                     help=help_text, **more, **extra)
    elif kind == 'switch':
        action = parser.add_argument(*names, action='store_true', help=help_text, **extra)
    elif kind == 'repeat':   # (a non-empty start would be appended to: filled in by check_args)
        action = parser.add_argument(*names, action='append', type=setting.parse_text,
                                     default=None if setting.cli_default else [], metavar=metavar,
                                     help=help_text, **extra)
    elif kind == 'numbers':
        action = parser.add_argument(*names, nargs=setting.nargs or len(setting.default), type=setting.parse_text,
                                     default=setting.cli_default, metavar=metavar, help=help_text, **extra)
    else:
        action = parser.add_argument(*names, type=setting.parse_text, default=setting.default,
                                     metavar=metavar, help=help_text, **extra)
    action.setting = setting
    return action


def from_args(stage: type, args) -> Any:
    """The settings object ``stage`` of parsed ``wimu`` flags: each declaration of the stage
    given as a flag (``add_flag``) takes its value; the others keep their defaults."""
    decls = stage.declarations()
    return stage(**{name: getattr(args, d.dest) for name, d in decls.items() if hasattr(args, d.dest)})


def check_args(parser, args) -> None:
    """After parsing: repeated flags start from their declared default, and list values
    are checked whole (``parser.error``: one line, exit 2)."""
    for action in parser._actions:
        setting = getattr(action, 'setting', None)
        if setting is None:
            continue
        value = getattr(args, action.dest, None)
        if setting.kind == 'repeat' and value is None:
            setattr(args, action.dest, setting.cli_default)
            continue
        if setting.kind in ('repeat', 'numbers'):
            reason = setting.refusal(list(value))
            if reason is not None:
                parser.error(f"argument {setting.option}: {' '.join(map(str, value))!r} {reason}")


# ---------------------------------------------------------------------------- stages
def setting(default: Any, help: str = '', **kw) -> Any:
    """A field of a stage's settings object: its declaration (``Setting``, named by the
    field) in the field's metadata."""
    decl = dict(default=default, help=help, **kw)
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: list(default), metadata={'setting': decl})
    return dataclasses.field(default=default, metadata={'setting': decl})


def shared(stage: type, name: str) -> Any:
    """A field of a stage's settings object that is another stage's declaration (the same
    object: one declaration, e.g. the calibration's ``port`` is the driver's)."""
    decl = stage.declaration(name)
    if isinstance(decl.default, list):
        return dataclasses.field(default_factory=lambda: list(decl.default), metadata={'shared': decl})
    return dataclasses.field(default=decl.default, metadata={'shared': decl})


class Settings:
    """Base of the stages' settings objects: values checked on construction
    (SettingError names the setting), ``declaration(name)``, ``declarations()``."""

    _declared: ClassVar[dict]

    def __post_init__(self) -> None:
        for name, decl in self.declarations().items():
            object.__setattr__(self, name, decl.validate(getattr(self, name)))

    @classmethod
    def declarations(cls) -> dict[str, Setting]:
        cached = cls.__dict__.get('_declared')
        if cached is None:
            cached = {f.name: f.metadata['shared'] if 'shared' in f.metadata else Setting(f.name, **f.metadata['setting'])
                      for f in dataclasses.fields(cls) if 'setting' in f.metadata or 'shared' in f.metadata}
            cls._declared = cached
        return cached

    @classmethod
    def declaration(cls, name: str) -> Setting:
        return cls.declarations()[name]

    @classmethod
    def params(cls, *names: str) -> list[Setting]:
        """These declarations (all when no names), as a node's PARAMS entries."""
        decls = cls.declarations()
        return [decls[n] for n in (names or decls)]

    @classmethod
    def from_values(cls, values: Mapping[str, Any]):
        """The object from a mapping (e.g. a node's parameters): its own keys only."""
        own = cls.declarations()
        return cls(**{k: v for k, v in values.items() if k in own})

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


def _sensor_name(v: Any) -> bool:
    return bool(v) and str(v).replace('_', '').isalnum()


def topic_prefix_ok(prefix: str) -> bool:
    """A topic namespace: '/' (the root), or names of letters, digits and '_' between
    single slashes (``/imu``, ``wimu/forearm``), absolute or relative."""
    parts = prefix.strip('/').split('/')
    return prefix == '/' or (prefix.count('//') == 0 and all(
        p and p.replace('_', '').isalnum() and not p[0].isdigit() for p in parts))


def parse_sensors(entries: Sequence[str], allow_empty: bool = False) -> dict[int, str]:
    """``['1:upper_arm', '2:forearm']`` -> {1: 'upper_arm', 2: 'forearm'}.

    Raises SettingError naming the bad entry (parameter 'sensors').
    """
    out: dict[int, str] = {}
    for entry in entries:
        ident, sep, name = str(entry).partition(':')
        try:
            node_id = int(ident, 0)
        except ValueError:
            node_id = -1
        if not sep or not name or not (0 <= node_id <= 0xFFFF) or not name.replace('_', '').isalnum():
            raise SettingError(
                f"parameter 'sensors' entry {entry!r} is not allowed; expected 'NODE_ID:NAME' "
                "with a node id 0..65535 and a name of letters, digits and '_' (e.g. '1:upper_arm')")
        if node_id in out:
            raise SettingError(f"parameter 'sensors' names node id {node_id} twice")
        out[node_id] = name
    if not out and not allow_empty:
        raise SettingError("parameter 'sensors' is empty; give at least one 'NODE_ID:NAME'")
    return out


def sensor_names(entries: Sequence[str]) -> list[str]:
    """Names from 'sensors' entries, accepting both 'ID:NAME' and plain 'NAME'."""
    names = []
    for entry in entries:
        name = str(entry).partition(':')[2] if ':' in str(entry) else str(entry)
        if not name or not name.replace('_', '').isalnum():
            raise SettingError(f"parameter 'sensors' entry {entry!r} is not a valid sensor name")
        names.append(name)
    return names


SENSOR_NAME = dict(check=_sensor_name, allowed='a sensor name', metavar='NAME')


SIM_SWEEPS = ('elevation', 'direction', 'rotation', 'flexion', 'pronation')
SIM_PROTOCOLS = SIM_SWEEPS + ('free', 'static', 'cycle')
"""The simulated arm's movement protocols (core.simulate), named here so that the driver's
``sim_protocol`` is checked without importing the simulator."""
SIM_SPEEDS = ('slow', 'fast')

BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)


@dataclasses.dataclass(frozen=True)
class DriverSettings(Settings):
    """The driver stage (link, decoding, stamps, health): the driver node's parameters and
    ``core.driver_core.DriverCore``'s settings."""

    source: str = setting('serial', 'where the bytes come from (links.registry)',
                          choices=lazy('wimu_ros.links.registry', 'SOURCES'))
    protocol: str = setting('auto', "packet protocol (core.protocols): auto = the source's own (wimu; "
                            'shimmer3 for source shimmer3)', choices=lazy('wimu_ros.core.protocols', 'CHOICES'))
    shimmer3_ports: list = setting(['/dev/rfcomm0:upper_arm', '/dev/rfcomm1:forearm'],
                                   "source shimmer3: one 'PORT:NAME' per unit (a Bluetooth serial port each)")
    shimmer3_timeout: float = setting(1.0, 'source shimmer3: seconds to wait for an ack or a response '
                                      '(doubles after each failure, up to 8)', limit=limits.TIMEOUT_S)
    port: str = setting('/dev/ttyUSB0', 'path of the serial device of the base station (a tty, a pty, '
                        '/dev/rfcommN; not a pyserial URL): the driver retries it until it exists, '
                        'wimu calibrate refuses a path that does not exist')
    baud: int = setting(115200, 'serial baud rate', choices=BAUDS)
    sf_host: str = setting('127.0.0.1', 'SerialForwarder host')
    sf_port: int = setting(9002, 'SerialForwarder TCP port', limit=limits.PORT)
    sensors: list = setting(['1:upper_arm', '2:forearm'],
                            "sensors as 'NODE_ID:NAME' (the orientation node also takes NAME)")
    rate_hz: float = setting(20.0, "Rs = Rt: each sensor's sample rate (Hz)", limit=limits.RATE_HZ)
    layout: str = setting('', "payload layout file (empty: the protocol's own)")
    calibration_dir: str = setting('', 'folder of sensor_<id>.yaml calibration files')
    accel_range: str = setting('1.5g', 'accelerometer range for the Shimmer2r defaults', choices=('1.5g', '6g'))
    rssi_warn_dbm: int = setting(-85, 'WARN below this RSSI (dBm)', limit=Limit(-128, 0, integer=True, unit=' dBm'))
    stale_timeout: float = setting(2.0, 'STALE after this many seconds of silence', limit=limits.TIMEOUT_S)
    stamp_source: str = setting('receive', 'header stamps', choices=('receive', 'packet'))
    unknown_sensors: str = setting('publish', 'node ids not in sensors', choices=('publish', 'drop'))
    expected_sensors: int = setting(2, 'M: sensors expected in the network; one WARN if fewer are heard '
                                    'stale_timeout s after the start (0: no check)',
                                    limit=Limit(0, 10 ** 6, integer=True))
    raw_bag: str = setting('', 'also write the raw packets to this bag (empty = off)')
    sim_protocol: str = setting('free', 'source sim: movement protocol', choices=SIM_PROTOCOLS)
    sim_speed: str = setting('slow', 'source sim: slow | fast', choices=SIM_SPEEDS)
    sim_gyro: bool = setting(False, 'source sim: sensors with a gyroscope (AM type 0x81)')

    @classmethod
    def for_sensors(cls, sensors: Mapping[int, str], **values) -> 'DriverSettings':
        """The settings with ``sensors`` given as {node id: name} (``{}``: every node id is
        unknown, published or dropped by ``unknown_sensors``)."""
        return cls(sensors=[f'{k}:{v}' for k, v in sensors.items()], **values)

    def sensor_map(self) -> dict[int, str]:
        """{node id: name} of ``sensors`` (SettingError naming a bad entry)."""
        return parse_sensors(self.sensors, allow_empty=True)


@dataclasses.dataclass(frozen=True)
class OrientationSettings(Settings):
    """The orientation stage: the orientation node's parameters, ``wimu process``'s
    orientation flags, ``core.orientation.make_method``'s settings."""

    method: str = setting('ecompass', 'orientation method (core.orientation.ORIENTATION_METHODS)', choices=_methods)
    history_size: int = setting(5, 'N: samples averaged (paper Table I)', limit=limits.HISTORY_SIZE,
                                metavar='N')
    magnetic_inclination_deg: float = setting(
        MAGNETIC_INCLINATION_DEG, "Theta: magnetic inclination in degrees (the paper method's yaw)",
        limit=limits.INCLINATION_DEG, flag='--inclination', metavar='DEG')
    rate_hz: float = setting(
        0.0, 'expected sample rate (Hz), checked against the rate measured from the stamps '
        '(WARN when more than 5 % off; the measured one is used); 0: measure only',
        limit=limits.EXPECTED_RATE_HZ, flag='--rate', metavar='HZ')
    fused_preset: str = setting(
        'auto', 'settings of the fused method (VQF): shimmer for the Shimmer2r (gyro sampled at the '
        'instant), default for an IMU whose gyro is averaged over each interval; auto: shimmer for the '
        'WIMU sensors, default for REP 145 prefixes',
        choices=_fused_presets)
    accel_range_g: float = setting(
        0.0, "the accelerometers' range per axis (g) when known (fused): a reading within 2 % of it is "
        "taken as clipped from the first and not used for the tilt, and only such readings; 0: unknown, "
        "a clip is found as an axis reading the same extreme beyond 1.5 g three times, more often than the "
        "values just under it (core.saturation)",
        check=lambda v: float(v) == 0.0 or 1.5 <= float(v) <= 1000.0, allowed='0 (unknown) or 1.5 <= g <= 1000',
        flag='--accel-range', metavar='G')
    prefixes: list = setting(
        [''], "topic namespaces to read instead of wimu/<name> (REP 145 IMUs P/imu/data_raw + P/imu/mag; "
        "relative to the node's namespace unless they start with '/'; '/' is the root; none: wimu process "
        "reads every P/imu/data_raw in the bag)",
        check=lambda v: all(topic_prefix_ok(p) for p in v if p), allowed="namespaces like '/imu' or 'imu'",
        flag='--prefix', metavar='P')
    calibration: list = setting(
        [''], 'SI calibration files or folders (domain: si, written by wimu calibrate --method ellipsoid '
        '--from-bag BAG --prefix P): each applies to the sensor its sensor field names (the last part '
        'of the prefix), or to the only sensor; any other file is refused')
    publish_rpy: str = setting("auto", "the rpy topics: 'auto' only for method paper (whose joint angles "
                               "use them), 'always', 'never'", choices=('auto', 'always', 'never'))


@dataclasses.dataclass(frozen=True)
class ConstraintSettings(Settings):
    """Joint constraints (core.constraint): the orientation node and ``wimu process``."""

    constraints: list = setting(
        [''], "joint constraints '/A:/B:hinge[:AX,AY,AZ[:BX,BY,BZ]]', '/A:/B:elbow[:FX,FY,FZ[:PX,PY,PZ]]' "
        "(axes in A's, then B's sensor frame; omitted: estimated) or '/A:/B:ball' (no axes: the two "
        "sensors' relative magnetometer heading, e.g. trunk to upper arm): B's orientation is then "
        "published in A's heading frame (method fused); repeatable for chains (/A:/B then /B:/C)",
        flag='--constraint', metavar='SPEC')
    constraint: str = setting(
        '', "'elbow': the arm chain with the elbow constraint (flexion about the upper-arm sensor's y, "
        "pronation about the forearm sensor's x) between shoulder_sensor and elbow_sensor, hung from "
        "trunk_sensor by a ball joint when that sensor is among the sensors; '' none",
        choices=('', 'elbow'))
    constraint_mode: str = setting(
        'magfree', 'magfree: 6D per sensor + constraint; combined: the magnetometer where both fields pass '
        'the norm and dip checks and the constraint does not see the heading',
        choices=lazy('wimu_ros.core.constraint', 'MODES'))
    constraint_hold: float = setting(
        0.0, "hold the chain's samples at the start until every joint's heading is established, at most "
        "this long (s of stamps), then publish them with it: a posture held at the start (the "
        "joint_angles node's reference_window) is captured in the right heading; 0: publish at once "
        "(wimu process: 600 with --reference-window, else the first axis span, its delay and 3 s "
        "where a hinge's or elbow's axes are estimated)", limit=limits.NON_NEGATIVE_S, metavar='S')


def _window_ok(v) -> bool:
    return len(v) == 2 and (list(v) == [0.0, 0.0] or 0.0 <= float(v[0]) < float(v[1]) < math.inf)


@dataclasses.dataclass(frozen=True)
class JointSettings(Settings):
    """The joint angles stage: the joint_angles node's parameters, ``wimu process``'s joint
    and mounting flags."""

    side: str = setting('right', 'which arm: joint names start with it', choices=('right', 'left'))
    shoulder_sensor: str = setting('upper_arm', 'sensor on the lower upper arm', **SENSOR_NAME)
    elbow_sensor: str = setting('forearm', 'sensor on the lower forearm', **SENSOR_NAME)
    definition: str = setting('auto', 'joint angle definitions (auto: paper for method paper, else exact)',
                              choices=lazy('wimu_ros.core.arm', 'DEFINITION_CHOICES'))
    namespace: str = setting("wimu", "where the sensors publish (<namespace>/<sensor>/...; relative to "
                             "the node's namespace unless it starts with '/')",
                             check=lambda v: topic_prefix_ok(str(v)), allowed="a namespace like 'wimu' or '/wimu'")
    trunk_sensor: str = setting(
        'trunk', "trunk (sternum) sensor: shoulder angles relative to the thorax once it is heard (exact "
        "and isb definitions); '' = none", check=lambda v: str(v) == '' or _sensor_name(v),
        allowed='a sensor name or empty', metavar='NAME')
    trunk_timeout: float = setting(1.0, 'seconds a trunk sample stays in use (then magnetic north again)',
                                   limit=limits.TIMEOUT_S, metavar='S')
    chain: str = setting('', 'chain configuration file (YAML, core.chain: segments with their sensors, joints '
                         "such as a wrist); '' = the arm of shoulder_sensor, elbow_sensor and trunk_sensor",
                         metavar='FILE')
    max_skew: float = setting(0.0, "publish only when the two samples are at most this far apart (s); "
                              "0 = on every update with the other sensor's latest sample (the paper)",
                              limit=limits.MAX_SKEW_S, metavar='S')
    mounting_file: str = setting('', 'sensor mounting alignment file: read at start if it exists, '
                                 'written by every capture (empty: none)', flag='--mounting', metavar='FILE')
    reference_posture_deg: list = setting(
        [0.0, 0.0, 0.0, 0.0, 0.0], 'joint angles (deg, exact definition) of the posture held for a '
        "mounting capture, one per joint angle of the chain in its order (the arm: 5; with a hand's "
        'wrist: 7, wrist flexion and deviation last); all 0: arm hanging at the side, elbow and wrist '
        'straight, in any chain', limit=limits.ANGLE_DEG, nargs='+', flag='--reference-posture', metavar='DEG')
    reference_heading_deg: float = setting(
        0.0, 'direction the subject faces during the capture (deg CCW from magnetic north)',
        limit=limits.ANGLE_DEG, flag='--reference-heading', metavar='DEG')
    reference_estimate_heading: bool = setting(False, 'estimate that heading from the sensors instead',
                                               flag='--estimate-heading')
    reference_window: list = setting(
        [0.0, 0.0], 'capture the posture over [t0, t1) s after the first output ([0, 0]: no capture '
        'at start)', limit=limits.NON_NEGATIVE_S, check=_window_ok,
        allowed='[t0, t1] with 0 <= t0 < t1 (finite), or [0.0, 0.0]', metavar=('T0', 'T1'))
    reference_duration: float = setting(1.0, 'seconds of samples the ~/capture_reference service uses',
                                        check=lambda v: 0.0 < float(v) <= 60.0, allowed='0 < s <= 60')
    reference_max_motion_deg: float = setting(
        MAX_MOTION_DEG, 'refuse a capture when a sensor moved more than this (RMS, deg)',
        limit=limits.MOTION_DEG, flag='--max-motion', metavar='DEG')

    @property
    def capture_window(self) -> Optional[tuple[float, float]]:
        """``reference_window`` as (t0, t1) s; None for [0, 0] (no capture at start). The
        joint_angles node and ``wimu process`` (``ProcessOptions``) read it here."""
        w = self.reference_window
        return (float(w[0]), float(w[1])) if w[1] else None

    @property
    def capture_heading_deg(self) -> Optional[float]:
        """The subject's heading during a capture (deg): ``reference_heading_deg``, None
        with ``reference_estimate_heading`` (estimated from the sensors)."""
        return None if self.reference_estimate_heading else float(self.reference_heading_deg)


@dataclasses.dataclass(frozen=True)
class ProcessSettings(Settings):
    """``wimu process``'s own settings (input and output of the offline pipeline)."""

    calibration: str = setting(
        '', 'calibration: with --prefix, SI fits (domain: si, from wimu calibrate --from-bag) applied to the '
        'SI topics, each to the sensor it names; without, the raw packets (/wimu/raw) decoded with it (a file '
        'must name one of the node ids; a bag without raw packets: its SI topics, as with --prefix). A file '
        'that cannot apply is refused (exit 2)', metavar='FILE_OR_DIR')
    from_raw: bool = setting(False, 'decode /wimu/raw packets instead of reading the sensor topics')
    storage: str = setting('sqlite3', 'storage of the output bag (bag.storages)',
                           choices=lazy('wimu_ros.bag.storages', 'STORAGES'))
    smooth: bool = setting(False, 'estimate the heading offsets from the whole recording (forward and '
                           'backward) instead of causally as the live node')
    save_mounting: str = setting('', 'write the captured mounting here', metavar='FILE')


def _strap_ok(v) -> bool:
    from .simulate import _strap_angle
    try:
        _strap_angle(v)
    except ValueError:
        return False
    return True


def _trunk_choices() -> tuple:
    from .simlab import TRUNK_KINDS
    return ('none', *TRUNK_KINDS)


MAX_SIM_SENSORS = 20
"""The simulator node's sensors (one pty each with device shimmer3)."""


@dataclasses.dataclass(frozen=True)
class SimulationSettings(Settings):
    """The simulated arm and sensors (core.simulate): the simulator node's parameters; the
    ones `wimu simulate` and `wimu demo` share with it are its flags too."""

    protocol: str = setting('cycle', 'movement protocol (cycle: all in turn)',
                            choices=SIM_PROTOCOLS)
    speed: str = setting('slow', 'slow (~10 s per sweep) or fast (peaks ~360 deg/s, ~2 g)',
                         choices=SIM_SPEEDS)
    rate_hz: float = setting(20.0, 'sample rate of every sensor, Hz', limit=limits.RATE_HZ, flag='--rate',
                             metavar='HZ')
    duration: float = setting(0.0, 'seconds to simulate; 0 = forever (the protocol loops)',
                              limit=limits.NON_NEGATIVE_S)
    seed: int = setting(0, 'random seed: same seed, same bytes', limit=limits.INTEGER)
    side: str = shared(JointSettings, 'side')
    gyro: bool = setting(False, 'send gyro packets (AM type 0x81) instead of accel + mag (0x80)')
    sensors: int = setting(2, f'number of sensors (1 upper arm, 2 forearm, copies up to {MAX_SIM_SENSORS})',
                           limit=Limit(1, MAX_SIM_SENSORS, integer=True))
    magnetic_inclination_deg: float = setting(MAGNETIC_INCLINATION_DEG, 'inclination of the simulated earth '
                                              'field, deg', limit=limits.INCLINATION_DEG)
    port_file: str = setting('', 'file to write the pty path to (empty: only log it)')
    time_scale: float = setting(1.0, 'play the session this many times faster than real time (tests)',
                                limit=Limit(0.0, 1e6, lo_open=True))
    device: str = setting('tinyos', 'tinyos: a WIMU base station (one pty; `wimu demo --sensors wimu`); '
                          'shimmer3: one Shimmer3 unit per sensor, a pty each (`wimu demo --sensors shimmer3`)',
                          choices=('tinyos', 'shimmer3'))
    field: str = setting('clean', 'magnetic field: clean (uniform Earth field) or disturbed (steel near the '
                         'forearm, a gradient along the body, a slowly turning heading)',
                         choices=lazy('wimu_ros.core.simlab', 'FIELDS'))
    soft_tissue_deg: float = setting(0.0, 'each sensor wobbles on its segment: band-limited random rotation of '
                                     'this RMS angle and 2 mm translation (0: rigid)',
                                     limit=Limit(0.0, 30.0, unit=' deg'), flag='--soft-tissue', metavar='DEG')
    strap: str = setting('none', 'sensors strapped at a random angle (seeded per sensor): random = any '
                         'rotation, DEG = that angle about a random axis', check=_strap_ok,
                         allowed="'none', 'random' or 0..180", metavar='none|random|DEG')
    trunk: str = setting('none', "the subject's thorax stays still, turns or walks, with a trunk sensor on "
                         'the sternum (the next node id, 3 with 2 sensors)',
                         choices=_trunk_choices)
    start_rest: float = setting(-1.0, 'seconds the arm holds its start posture before moving (sweeps and '
                                "free; -1: the speed's default, 0 s slow, 3 s fast)",
                                check=lambda v: float(v) == -1.0 or 0.0 <= float(v) < math.inf,
                                allowed='-1 or >= 0')


@dataclasses.dataclass(frozen=True)
class SessionSettings(Settings):
    """``wimu simulate``'s own settings (a session written to a bag); the arm and sensors
    are SimulationSettings'."""

    protocol: str = setting('free', 'movement', choices=SIM_PROTOCOLS)
    duration: float = setting(0.0, "seconds (0: the protocol's own length); simulated and written in chunks "
                              '(bag.simulated.CHUNK_SECONDS), each with its own noise stream, so memory '
                              'stays flat', limit=Limit(0.0, 1e6, unit=' s'), metavar='S')
    sensors: int = setting(2, 'sensors: 1 upper_arm, 2 forearm, more alternate',
                           limit=Limit(1, 64, integer=True), metavar='N')
    drop: float = setting(0.0, 'probability that a packet is lost on the link', limit=limits.PROBABILITY,
                          metavar='P')
    t0: float = setting(1_700_000_000.0, 'time of the first sample (epoch s)', limit=Limit(0.0, 4e9, unit=' s'),
                        metavar='EPOCH_S')
    no_raw: bool = setting(False, 'leave out the raw packets')
    chain: str = setting('arm', 'arm, or hinge: a two-segment 1-DoF hinge chain (sensors proximal and '
                         'distal; protocols free and static; truth joint name hinge)',
                         choices=lazy('wimu_ros.core.simlab', 'CHAINS'))
    hand: bool = setting(False, 'the wrist moves, with a hand sensor on the back of the hand (next node id); '
                         '/reference/joint_states adds <side>_wrist_flexion and <side>_wrist_deviation '
                         '(process with --chain config/chains/arm_hand.yaml)')
    heading: float = setting(0.0, 'direction the subject faces, deg CCW from magnetic north',
                             limit=limits.ANGLE_DEG, metavar='DEG')
    reference_orientations: bool = setting(False, "also write each sensor's true orientation on "
                                           '/reference/wimu/<sensor>/imu/data')
    truth: str = setting('', "write the straps, mountings and true joint axes (in the sensors' frames) to "
                         'this YAML file', metavar='FILE')


DEMO_RATES = {'wimu': 20.0, 'shimmer3': 51.2}
"""Hz: ``wimu demo``'s sensor rate by ``--sensors`` (the paper's 20 Hz; a Shimmer3's 51.2 Hz)."""


@dataclasses.dataclass(frozen=True)
class DemoSettings(Settings):
    """``wimu demo``'s own settings (the rest: SimulationSettings, OrientationSettings)."""

    duration: float = setting(0.0, 'seconds to run (0 = until Ctrl-C)', limit=limits.NON_NEGATIVE_S)
    rate: float = setting(0.0, 'sensor rate in Hz (0: 20 for wimu as in the paper, 51.2 for shimmer3)',
                          limit=limits.EXPECTED_RATE_HZ)
    sensors: str = setting('wimu', "wimu: the paper's TinyOS network (one base station: the simulator "
                           "node's device tinyos); shimmer3: simulated Shimmer3 units, each on a "
                           "Bluetooth-serial-like pty of its own (device shimmer3)", choices=tuple(DEMO_RATES))
    plain: bool = setting(False, 'plain lines even on a terminal')


@dataclasses.dataclass(frozen=True)
class CalibrationSettings(Settings):
    """``wimu calibrate`` and the ``calibrate`` node (core.calib_procedure): flags
    ``--name-with-dashes`` and parameters ``name`` from the same declarations."""

    method: str = setting('minmax', "minmax: the paper's 12 poses; ellipsoid: turn the sensor freely",
                          choices=('minmax', 'ellipsoid'))
    source: str = shared(DriverSettings, 'source')
    port: str = shared(DriverSettings, 'port')
    baud: int = shared(DriverSettings, 'baud')
    sf_host: str = shared(DriverSettings, 'sf_host')
    sf_port: int = shared(DriverSettings, 'sf_port')
    layout: str = shared(DriverSettings, 'layout')
    node_id: list = setting([], 'sensor node id to calibrate (repeat for several; default 1)', element=1)
    calibration_dir: str = setting('.', 'where sensor_<id>.yaml are written')
    out: str = setting('', 'output file (one sensor only)')
    samples_per_pose: int = setting(100, 'still samples averaged per pose', limit=limits.COUNT)
    window: int = setting(20, 'still-detection window (samples)', limit=Limit(2, 10 ** 6, integer=True))
    still_std: float = setting(4.0, 'still when each accel axis std over the window is below this (counts; '
                               'with --source shimmer3 m/s^2, where 4.0 means the default 0.05)',
                               limit=limits.POSITIVE)
    samples: int = setting(1200, 'ellipsoid: samples of free rotation (1200 = 1 min at 20 Hz)', limit=limits.COUNT)
    min_coverage: float = setting(0.6, 'ellipsoid: refuse below this fraction of orientations covered',
                                  limit=Limit(0.0, 1.0))
    field_strength: float = setting(DEFAULT_FIELD_STRENGTH_T, 'local magnetic field strength (T) written to '
                                    'the file', limit=limits.FIELD_T)
    inclination: float = setting(MAGNETIC_INCLINATION_DEG, 'magnetic inclination (deg)', limit=limits.INCLINATION_DEG)
    accel_range: str = shared(DriverSettings, 'accel_range')
    from_bag: str = setting('', 'ellipsoid offline: read this bag')
    prefix: str = setting('', 'with --from-bag: topics P/imu/data_raw, P/imu/mag')
    on_device: bool = setting(False, "with --from-bag: the topics come from Shimmer3 units (source shimmer3): "
                              "the fit applies on top of the unit's own calibration (domain: device)")
    timeout: float = setting(5.0, 'seconds without data = link lost', limit=limits.TIMEOUT_S)
    rate: float = setting(51.2, "--source shimmer3: the unit's sampling rate while calibrating (Hz)",
                          limit=limits.RATE_HZ)


@dataclasses.dataclass(frozen=True)
class RecordSettings(Settings):
    """``wimu record``'s settings (its ``--storage`` is ProcessSettings')."""

    topics: Any = setting(None, 'topic names or fnmatch patterns (default: the wimu, arm and reference '
                          'topics and /diagnostics)', element='', nargs='+', metavar='PATTERN')
    duration: Any = setting(None, 'stop after S seconds (default: until Ctrl-C / SIGTERM)',
                            limit=limits.TIMEOUT_S, element=1.0, metavar='S')
    max_duration: Any = setting(None, 'a new file every S seconds of messages (OUT/OUT_0.db3, OUT_1.db3, ...)',
                                limit=limits.SPLIT_S, element=1.0, metavar='S')
    max_size: Any = setting(None, 'a new file when the current one holds BYTES', limit=limits.BAG_SIZE_BYTES,
                            element=1, metavar='BYTES')
    quiet: bool = setting(False, 'do not log topics as they appear')


@dataclasses.dataclass(frozen=True)
class PlaySettings(Settings):
    """``wimu play``'s settings."""

    rate: float = setting(1.0, 'speed factor', limit=limits.PLAY_RATE)
    loop: bool = setting(False, 'start again at the end')
    start_offset: float = setting(0.0, 'skip the first S seconds of the bag', limit=limits.NON_NEGATIVE_S,
                                  metavar='S')
    topics: Any = setting(None, 'play only these topics (names or fnmatch patterns)', element='', nargs='+',
                          metavar='PATTERN')
    clock: bool = setting(False, 'publish the bag time on /clock (for use_sim_time)')
    wait_for_subscribers: float = setting(
        0.0, 'wait up to S seconds for every topic to have a subscriber (--min-subscribers of them; give a '
        '`wimu record` started first 5 s: without it, the first messages go out before its subscriptions '
        'match and are lost)',
        limit=limits.NON_NEGATIVE_S, metavar='S')
    min_subscribers: int = setting(
        1, 'with --wait-for-subscribers: wait for at least N matched subscriptions on every topic (the nodes '
        'that read it and a `wimu record` recording it: the recorder subscribes only once it sees the topics, '
        'after the nodes alone could let the play start); at the timeout the topics short of N are named',
        limit=Limit(1, 10 ** 4, integer=True), metavar='N')
    delay: float = setting(0.0, 'wait S seconds after creating the publishers (and any subscriber wait), '
                           'a fixed pause (to wait for subscribers, --min-subscribers)', limit=limits.NON_NEGATIVE_S, metavar='S')
    quiet: bool = setting(False, 'no log lines on stderr')


@dataclasses.dataclass(frozen=True)
class EvaluateSettings(Settings):
    """``wimu evaluate`` and ``wimu plot``."""

    estimate: str = setting('/arm/joint_states', 'estimated JointState topic', metavar='TOPIC')
    reference: str = setting('/reference/joint_states', 'reference JointState topic', metavar='TOPIC')
    max_gap: float = setting(0.5, 'do not interpolate the reference across gaps longer than S seconds',
                             limit=limits.TIMEOUT_S, metavar='S')
    plot: Any = setting(None, 'write error-vs-angle and trace PNGs to DIR', element='', metavar='DIR')
    json: Any = setting(None, "write the table as JSON to FILE ('-': stdout only)", element='', metavar='FILE')


@dataclasses.dataclass(frozen=True)
class PlotSettings(Settings):
    """``wimu plot``'s own settings (the reference topic is EvaluateSettings')."""

    out: Any = setting(None, 'folder for the PNG files', element='', metavar='DIR')
    topic: str = setting('/arm/joint_states', 'joint state topic to plot')


@dataclasses.dataclass(frozen=True)
class ToolSettings(Settings):
    """The small tools: ``wimu reindex``, ``wimu sf-server``, ``wimu calibrate-axes``."""

    force: bool = setting(False, 'rebuild even when metadata.yaml exists')
    serial_port: Any = setting(None, 'serial port of the base station, e.g. /dev/ttyUSB0', element='',
                               flag='--port')
    upstream: Any = setting(None, 'read another SerialForwarder instead of a serial port', element='',
                            metavar='HOST:PORT')
    host: str = setting('127.0.0.1', 'address to listen on (0.0.0.0 for all interfaces)')
    listen_port: int = setting(9002, 'TCP port to listen on (0 picks a free one)', limit=Limit(0, 65535, integer=True))
    queue: int = setting(512, 'packets buffered per client before a slow client loses packets',
                         limit=Limit(1, 10 ** 6, integer=True))
    verbose: bool = setting(False, 'log debug messages too')
    joint: str = setting('elbow', 'elbow: flexion axis in A, pronation axis in B; hinge: the axis in both',
                         choices=('elbow', 'hinge'))
    axes_prefix: Any = setting(None, 'sensor A then sensor B (REP 145 prefixes; default /wimu/upper_arm, '
                               '/wimu/forearm)', element='', nargs='append', flag='--prefix', metavar='P')
    start: float = setting(0.0, "s after sensor A's first sample", limit=Limit(0.0, 1e6, unit=' s'), metavar='S')
    axes_duration: float = setting(20.0, 'seconds of motion to use', limit=Limit(0.0, 3600.0, lo_open=True, unit=' s'),
                                   flag='--duration', metavar='S')
    save: Any = setting(None, 'add the axes to this mounting file', element='', metavar='FILE')
    name: Any = setting(None, 'joint name in the file (default: --joint)', element='', metavar='JOINT')


@dataclasses.dataclass(frozen=True)
class SoakSettings(Settings):
    """``wimu soak``'s settings (its ``--method`` is OrientationSettings')."""

    minutes: float = setting(30.0, 'simulated run time', limit=Limit(0.0, 1e5, lo_open=True))
    sensors: int = setting(8, 'number of sensors', limit=Limit(1, 64, integer=True))
    rate: float = setting(100.0, 'sample rate per sensor, Hz', limit=limits.RATE_HZ)
    fault_seed: int = setting(1, 'seed of the simulation and its faults', limit=limits.INTEGER)
    garbage_prob: float = setting(0.002, 'garbage burst per frame', limit=limits.PROBABILITY)
    bad_crc_prob: float = setting(0.002, 'bad-CRC frame per frame', limit=limits.PROBABILITY)
    drop_prob: float = setting(0.002, 'dropped frame per frame', limit=limits.PROBABILITY)
    outage: float = setting(5.0, 'length of each link silence and of the hang-up', limit=limits.NON_NEGATIVE_S,
                            metavar='S')
    rss_interval: float = setting(5.0, 'seconds between RSS samples', limit=limits.TIMEOUT_S, metavar='S')
    max_rss_slope: Any = setting(None, 'largest allowed RSS trend of a pipeline process over the second half '
                                 '(default 20 MB/h from 10 minutes on; a shorter run is too short for a trend '
                                 'and, unless this is given, checks growth over its second half instead: at '
                                 'most 8 MB)', limit=limits.FINITE, element=1.0, metavar='MB_PER_H')
    workdir: Any = setting(None, 'keep the bag and the process logs here (default: a temporary folder)',
                           element='')


STAGES: tuple[type, ...] = (DriverSettings, OrientationSettings, ConstraintSettings, JointSettings,
                            ProcessSettings, SimulationSettings, SessionSettings, DemoSettings,
                            CalibrationSettings, RecordSettings, PlaySettings, EvaluateSettings, PlotSettings,
                            ToolSettings, SoakSettings)
"""Every stage's settings object (test_settings walks them)."""
