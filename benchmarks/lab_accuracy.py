#!/usr/bin/env python3
"""Joint angles in a simulated real lab (issue 17): disturbed field, random straps, soft tissue.

Every run is the product's offline path on a real bag: ``core.simulate`` (fast
motion at 100 Hz, gyro packets, 6 g accelerometer range, every sensor strapped
at its own random angle, 3 deg RMS soft-tissue wobble) -> ``bag.simulated.write_session``
-> ``bag.processor.process`` (``wimu process``) -> ``/arm/joint_states`` scored
against the simulator's truth (``core.evaluate``), estimates after ``SCORE_FROM`` s.

Scenarios (``SCENARIOS``): ``disturbed`` (``simlab.disturbed_field``: steel near
the forearm, a gradient along the body, the field's heading turning), ``clean``
(the uniform Earth field, everything else the same) and ``trunk`` (clean field,
the subject turning +-90 deg with a trunk sensor on the sternum; the trunk
sensor is strapped straight, the arm's at random angles).

Modes (``MODES``, rows of the table):

- ``9D posture``: today's product: ``--method fused`` (9D VQF per sensor) and the
  mounting captured from the held start posture (``--reference-window``);
- ``9D true mounting``: 9D with the simulator's true mountings (an oracle: what
  the field and the filter alone cost);
- ``6D+elbow true axes+mounting``: magnetometer-free (``--constraint
  /wimu/upper_arm:/wimu/forearm:elbow:FLEX:PRON`` with the true axes, mode
  ``magfree``) with the true mountings (an oracle: what the constraint alone costs);
- ``6D+elbow self-cal``, ``combined self-cal``, ``6D+elbow self-cal smooth``: no
  held posture: the axes are estimated (``core.joint_axes.estimate_elbow_axes``)
  from 20 s of the recording's motion (``AXIS_SPAN``), saved to a mounting file
  (``core.mounting.save_joint_axes``: the mounting then comes from the axes,
  ``core.joint_axes.elbow_mounting``) and the whole recording is processed with
  that file and the elbow constraint on those axes (two passes, offline), in
  constraint mode ``magfree``, ``combined`` and magfree with ``--smooth``.
  Flexion and forearm rotation are then right up to a constant offset each (the
  zero of flexion comes from the elbow's place seen by the accelerometers; the
  zero of forearm rotation is a convention no motion shows): the table gives the
  RMSE and, ``offset-free``, the error's standard deviation.

- ``... + start posture`` (``6D+elbow self-cal + start posture``, ``combined self-cal +
  start posture``, ``6D+elbow self-cal smooth + start posture``): the same self-calibrated
  axes in the mounting file, and the start posture known (the subject's first pose, as the
  held-out real recordings are scored: ``--reference-window`` over the start rest with
  ``--reference-posture`` the simulator's first angles). The capture then takes only the
  zeros from the posture (``core.mounting.estimate`` with joint axes: flexion and
  pronation about the estimated axes, the upper arm's long axis and the forearm's y from
  the posture), and ``wimu process`` holds the chain's start samples until the
  constraint's heading is established (``core.constraint.Settings.startup_hold``), so the
  posture held before any motion is captured in the right relative heading (causal; the
  smoothed offsets reach back to the start by themselves).

With a trunk sensor (scenarios ``trunk``, ``trunk_disturbed``): ``6D+trunk ball+elbow true
axes+mounting`` (the arm hung from the trunk by the ``ball`` joint, ``--constraint
/wimu/trunk:/wimu/upper_arm:ball`` before the elbow's, the true mountings), the same
``combined`` and ``--smooth``, and ``6D+trunk ball+elbow true axes + start posture`` (the true
elbow axes in the mounting file, the start posture known: the capture lines the arm up with
the axes and aligns the trunk in that heading, so the arm's heading against the trunk is the
start posture's). The tables of these scenarios end with the true field's azimuth at the
upper arm minus at the sternum (``field_heading_difference``): the heading error a relative
magnetometer heading makes, during the held start posture and over the scored span.

A held posture alone (no axes) does not work in the magnetometer-free frames: the
root's 6D heading frame is not north, so the posture's heading is unknown and the
captured mountings are off by a turn about the vertical (20-70 deg errors, measured);
the axes fix that heading (the posture's flexion and pronation axes lined up with them).
The soft tissue alone (1.5 deg RMS per sensor) costs about 1.3 deg on each elbow
angle (the clean ``9D true mounting`` row); at 3 deg RMS it is 2.5 deg.

Modes whose code is not on this branch yet are listed as not run. Shoulder angles
of the magnetometer-free modes are in the upper arm's own 6D heading frame, so
only their elbow columns mean anything; the ``trunk`` scenario runs the 9D
modes only. Targets (reported, not asserted): elbow flexion and pronation
<= 2 deg RMSE with self-calibrated axes in the disturbed field (the issue says "no
held posture"; no motion shows the zero of pronation, so the row judged is the one
with the start posture known, as the held-out recordings are scored), within
+-0.5 deg of that in the clean field; shoulder angles with a trunk sensor <= 2 deg.
"""
from __future__ import annotations

import importlib
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from wimu_ros.bag import writer as wr
from wimu_ros.bag.processor import ProcessOptions, process
from wimu_ros.bag.reader import BagReader
from wimu_ros.bag.simulated import DEFAULT_T0, write_session
from wimu_ros.core import mounting as core_mounting
from wimu_ros.core import simulate
from wimu_ros.core.evaluate import evaluate_joints

RATE_HZ = 100.0
DURATION = 60.0
SCORE_FROM = 25.0
"""s: estimates before this are not scored (the self-calibration collects 20 s of motion,
``core.constraint.Settings.axis_time``, then the constraint's window settles)."""
SOFT_TISSUE_DEG = 1.5
POSTURE_WINDOW = (1.0, simulate.START_REST['fast'])
POSTURE_MAX_MOTION_DEG = 10.0
"""The soft tissue wobbles during the held start posture too: the capture's limit."""
AXIS_SPAN = (simulate.START_REST['fast'] + simulate.START_BLEND, 23.0 + simulate.START_BLEND)
"""s of the recording the ``no posture`` mode estimates the axes from (20 s of motion)."""
PROTOCOL = 'free'
SEEDS = (1, 2, 3)
"""Each seed: its own straps, soft tissue and noise on the fast free motion."""
QUICK_SEEDS = (1,)
ELBOW = '/wimu/upper_arm:/wimu/forearm:elbow'


@dataclass(frozen=True)
class Scenario:
    name: str
    field_model: str
    trunk: Optional[str] = None
    title: str = ''
    soft_tissue_deg: float = SOFT_TISSUE_DEG


SCENARIOS = (
    Scenario('disturbed', 'disturbed', title='disturbed field'),
    Scenario('clean', 'clean', title='clean field'),
    Scenario('disturbed_rigid', 'disturbed', title='disturbed field, rigid mounting (no soft tissue)',
             soft_tissue_deg=0.0),
    Scenario('trunk', 'clean', 'turning', title='clean field, subject turning, trunk sensor'),
    Scenario('trunk_disturbed', 'disturbed', 'turning', title='disturbed field, subject turning, trunk sensor'),
)


@dataclass(frozen=True)
class Mode:
    name: str
    constraint: Optional[str] = None
    """None (9D), 'true' (the true axes) or 'axes' (self-calibrated, two passes)."""
    constraint_mode: str = 'magfree'
    smooth: bool = False
    mounting: str = 'posture'
    """'posture' (held start posture), 'truth' (the true mountings) or 'axes' (from the estimated axes)."""
    needs: tuple[str, ...] = field(default=())
    """(module, attribute) the mode needs, e.g. ('wimu_ros.core.joint_axes', 'estimate_elbow_axes')."""
    arm_only_elbow: bool = False
    trunk_ball: bool = False
    """The arm chain hangs from the trunk sensor by a ball joint (``/wimu/trunk:/wimu/upper_arm:ball``,
    the relative magnetometer heading); only in scenarios with a trunk sensor."""


_AXES = ('wimu_ros.core.joint_axes', 'estimate_elbow_axes')
_SAVE = ('wimu_ros.core.mounting', 'save_joint_axes')
MODES = (
    Mode('9D posture'),
    Mode('9D true mounting', mounting='truth'),
    Mode('6D+elbow true axes+mounting', 'true', mounting='truth', arm_only_elbow=True),
    Mode('6D+elbow self-cal', 'axes', mounting='axes', needs=_AXES + _SAVE, arm_only_elbow=True),
    Mode('combined self-cal', 'axes', 'combined', mounting='axes', needs=_AXES + _SAVE, arm_only_elbow=True),
    Mode('6D+elbow self-cal smooth', 'axes', smooth=True, mounting='axes', needs=_AXES + _SAVE,
         arm_only_elbow=True),
    Mode('6D+trunk ball+elbow true axes+mounting', 'true', mounting='truth', trunk_ball=True),
    Mode('combined trunk ball+elbow true axes+mounting', 'true', 'combined', mounting='truth', trunk_ball=True),
    Mode('6D+trunk ball+elbow, smooth', 'true', smooth=True, mounting='truth', trunk_ball=True),
    Mode('6D+trunk ball+elbow true axes + start posture', 'true', mounting='axes+posture', trunk_ball=True),
    Mode('6D+elbow self-cal + start posture', 'axes', mounting='axes+posture', needs=_AXES + _SAVE,
         arm_only_elbow=True),
    Mode('combined self-cal + start posture', 'axes', 'combined', mounting='axes+posture', needs=_AXES + _SAVE,
         arm_only_elbow=True),
    Mode('6D+elbow self-cal smooth + start posture', 'axes', smooth=True, mounting='axes+posture',
         needs=_AXES + _SAVE, arm_only_elbow=True),
)
TRUNK_BALL = '/wimu/trunk:/wimu/upper_arm:ball'


def available(mode: Mode) -> bool:
    """True when the code a mode needs is importable."""
    for module, attr in zip(mode.needs[::2], mode.needs[1::2]):
        try:
            mod = importlib.import_module(module)
        except ImportError:
            return False
        if not hasattr(mod, attr):
            return False
    return True


def lab_session(scenario: Scenario, protocol: str, seed: int, duration: float = DURATION) -> simulate.Session:
    """The simulated lab session of a scenario (fast, 100 Hz, gyro, 6 g)."""
    soft = simulate.SoftTissue(scenario.soft_tissue_deg) if scenario.soft_tissue_deg > 0 else None
    sims = simulate.default_sensors(2, fast=True, seed=seed, strap='random', soft_tissue=soft)
    if scenario.trunk:
        sims.append(simulate.SensorSim(3, simulate.TRUNK, simulate.TRUNK, accel_model=sims[0].accel_model,
                                       seed=seed, soft_tissue=soft))
    return simulate.simulate_session(protocol, duration, RATE_HZ, sims, gyro=True, seed=seed, speed='fast',
                                     field_model=scenario.field_model, trunk=scenario.trunk)


def _axis_text(v) -> str:
    return ','.join(f'{float(x):.9f}' for x in v)


def estimated_axes(session: simulate.Session):
    """``core.joint_axes.estimate_elbow_axes`` on AXIS_SPAN of the session's decoded readings."""
    from wimu_ros.core import joint_axes
    from wimu_ros.core.pipeline import session_readings

    rows = {}
    for r in session_readings(session):
        if AXIS_SPAN[0] <= r.stamp < AXIS_SPAN[1] and r.gyro is not None:
            rows.setdefault(r.sensor, {})[round(r.stamp * RATE_HZ)] = (r.gyro, r.accel)
    common = sorted(set(rows['upper_arm']) & set(rows['forearm']))
    g_a, a_a = (np.array([rows['upper_arm'][k][i] for k in common]) for i in (0, 1))
    g_b, a_b = (np.array([rows['forearm'][k][i] for k in common]) for i in (0, 1))
    return joint_axes.estimate_elbow_axes(g_a, g_b, a_a, a_b, RATE_HZ, t0=common[0] / RATE_HZ)


def options(mode: Mode, session: simulate.Session, work: Path) -> ProcessOptions:
    """``wimu process`` settings of a mode on a session."""
    kw: dict = dict(method='fused', rate_hz=RATE_HZ, max_skew=0.5 / RATE_HZ,
                    reference_max_motion_deg=POSTURE_MAX_MOTION_DEG, constraints=[])
    if mode.constraint == 'axes':
        est = estimated_axes(session)
        path = work / 'axes_mounting.yaml'
        core_mounting.save_joint_axes(path, [core_mounting.JointAxes.from_estimate(est, ('upper_arm', 'forearm'),
                                                                                   'elbow')])
        kw['mounting_file'] = str(path)
        kw['constraints'] = [f'{ELBOW}:{_axis_text(est.axis_a)}:{_axis_text(est.axis_b)}']
    elif mode.constraint == 'true':
        axes = session.joint_axes()['elbow']
        kw['constraints'] = [f'{ELBOW}:{_axis_text(axes["upper_arm"])}:{_axis_text(axes["forearm"])}']
        if mode.mounting == 'axes+posture':  # the true axes in the file, the zeros from the posture
            path = work / 'true_axes_mounting.yaml'
            core_mounting.save_joint_axes(path, [core_mounting.JointAxes(
                'elbow', 'elbow', ('upper_arm', 'forearm'), np.asarray(axes['upper_arm'], float),
                np.asarray(axes['forearm'], float))])
            kw['mounting_file'] = str(path)
    if mode.trunk_ball:
        kw['constraints'] = [TRUNK_BALL, *kw['constraints']]
    kw['constraint_mode'] = mode.constraint_mode
    kw['smooth'] = mode.smooth
    if mode.mounting in ('posture', 'axes+posture'):
        kw['reference_window'] = list(POSTURE_WINDOW)
        kw['reference_posture_deg'] = [float(np.degrees(a)) for a in session.angles[0]]
    elif mode.mounting == 'truth':
        by = {s.name: s for s in session.sensors}
        m = core_mounting.Mounting(by['upper_arm'].mounting, by['forearm'].mounting)
        path = work / 'true_mounting.yaml'
        core_mounting.save(m, path)
        kw['mounting_file'] = str(path)
    return ProcessOptions(**kw)


def field_heading_difference(session: simulate.Session, a: str = 'trunk', b: str = 'upper_arm') -> np.ndarray:
    """Per sample (deg): the azimuth of the true horizontal field at sensor ``b``'s place minus
    at sensor ``a``'s (the simulator's ``LabField`` at each sensor; 0 in a uniform field). A
    relative magnetometer heading (the ``ball`` joint) turns ``b`` by this much against ``a``."""
    az = {}
    for name in (a, b):
        s = next(x for x in session.sensors if x.name == name)
        si = session.truth_si[s.node_id]
        B = np.einsum('nij,nj->ni', si.R, si.mag)  # ENU
        az[name] = np.arctan2(B[:, 0], B[:, 1])
    return np.degrees(np.angle(np.exp(1j * (az[b] - az[a]))))


def field_summary(session: simulate.Session) -> dict:
    """``field_heading_difference`` during the held start posture (mean) and over the scored
    span (mean, median, 5 and 95 %), deg."""
    d, t = field_heading_difference(session), session.t
    start = d[(t >= POSTURE_WINDOW[0]) & (t < POSTURE_WINDOW[1])]
    scored = d[t >= SCORE_FROM]
    return {'start_deg': float(np.mean(start)), 'scored_mean_deg': float(np.mean(scored)),
            'scored_median_deg': float(np.median(scored)),
            'scored_p5_deg': float(np.percentile(scored, 5)), 'scored_p95_deg': float(np.percentile(scored, 95))}


def arm_heading_error(out_bag: Path, session: simulate.Session, a: str = 'trunk', b: str = 'upper_arm'
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(t s, deg): how far the published orientation of sensor ``b`` is turned about the vertical
    against sensor ``a``'s, beyond the truth (the heading error of the joint between them)."""
    from scipy.spatial.transform import Rotation

    q: dict[str, dict[int, list]] = {a: {}, b: {}}
    with BagReader(out_bag) as bag:
        for topic, _, _, m in bag.messages([f'/wimu/{a}/imu/data', f'/wimu/{b}/imu/data']):
            k = round((wr.stamp_ns(m.header) * 1e-9 - DEFAULT_T0) * session.rate_hz)
            o = m.orientation
            q[topic.split('/')[2]][k] = [o.x, o.y, o.z, o.w]
    ks = np.array(sorted(set(q[a]) & set(q[b])))
    truth = session.truth()
    yaw = []
    for name in (a, b):
        R = Rotation.from_quat([q[name][k] for k in ks.tolist()]).as_matrix() @ np.swapaxes(truth[name].R[ks], 1, 2)
        yaw.append(np.arctan2(R[:, 1, 0] - R[:, 0, 1], R[:, 0, 0] + R[:, 1, 1]))
    return session.t[ks], np.degrees(np.angle(np.exp(1j * (yaw[1] - yaw[0]))))


def score(out_bag: Path, session: simulate.Session) -> tuple[list[float], list[float]]:
    """RMSE and error standard deviation (deg) of the five joint angles after SCORE_FROM s."""
    est: dict[str, list] = {}
    with BagReader(out_bag) as bag:
        for _, _, _, m in bag.messages(['/arm/joint_states']):
            t = wr.stamp_ns(m.header) * 1e-9
            for name, v in zip(m.name, m.position):
                est.setdefault(name, []).append((t, v))
    start = DEFAULT_T0 + SCORE_FROM
    series = {}
    for name, rows in est.items():
        a = np.array([r for r in rows if r[0] >= start - 0.5e-9])
        series[name] = (a[:, 0], a[:, 1])
    ref = {name: (DEFAULT_T0 + session.t, session.angles[:, k]) for k, name in enumerate(session.joint_names)}
    ev = evaluate_joints(series, ref)
    return [float(np.degrees(d.stats.rmse)) for d in ev.dofs], [float(np.degrees(d.stats.std)) for d in ev.dofs]


def run_one(scenario: Scenario, mode: Mode, protocol: str, seed: int, duration: float = DURATION) -> dict:
    session = lab_session(scenario, protocol, seed, duration)
    with tempfile.TemporaryDirectory(prefix='wimu_lab_') as tmp:
        work = Path(tmp)
        write_session(work / 'in.bag', session)
        t0 = time.perf_counter()
        report = process(work / 'in.bag', work / 'out.bag', options(mode, session, work))
        seconds = time.perf_counter() - t0
        rmse, std = score(work / 'out.bag', session)
    return {'scenario': scenario.name, 'mode': mode.name, 'protocol': protocol, 'seed': seed, 'rmse_deg': rmse,
            'std_deg': std, 'process_s': seconds, 'notes': list(report.notes)}


def modes_for(scenario: Scenario) -> list[Mode]:
    return [m for m in MODES if not (scenario.trunk and m.arm_only_elbow) and (m.trunk_ball <= bool(scenario.trunk))]


def run(seed: int = 1, quick: bool = False, scenarios=SCENARIOS, progress: Optional[Callable[[str], None]] = None
        ) -> dict:
    """Every scenario x mode x seed (``seed`` shifts SEEDS); per scenario and mode the mean
    RMSE over the seeds."""
    seeds = [seed - 1 + s for s in (QUICK_SEEDS if quick else SEEDS)]
    duration = DURATION
    out = {'seeds': seeds, 'quick': quick, 'rate_hz': RATE_HZ, 'duration_s': duration, 'score_from_s': SCORE_FROM,
           'soft_tissue_deg': SOFT_TISSUE_DEG, 'protocol': PROTOCOL, 'scenarios': {}}
    for sc in scenarios:
        table, runs, missing = {}, [], []
        for mode in modes_for(sc):
            if not available(mode):
                missing.append(mode.name)
                continue
            rows, stds = [], []
            for sd in seeds:
                t0 = time.perf_counter()
                r = run_one(sc, mode, PROTOCOL, sd, duration)
                runs.append(r)
                rows.append(r['rmse_deg'])
                stds.append(r['std_deg'])
                if progress:
                    progress(f'lab {sc.name:9s} {mode.name:34s} seed {sd} '
                             + ' '.join(f'{v:6.2f}' for v in r['rmse_deg'])
                             + f'  ({time.perf_counter() - t0:.1f} s)')
            rows = np.array(rows)
            table[mode.name] = {'rmse_deg': rows.mean(axis=0).tolist(), 'max_rmse_deg': rows.max(axis=0).tolist(),
                                'std_deg': np.mean(stds, axis=0).tolist()}
        out['scenarios'][sc.name] = {'title': sc.title, 'soft_tissue_deg': sc.soft_tissue_deg, 'table': table,
                                     'runs': runs, 'not_run': missing}
        if sc.trunk:  # what a relative magnetometer heading cannot see: the two sensors' own fields
            out['scenarios'][sc.name]['field'] = [field_summary(lab_session(sc, PROTOCOL, sd, duration))
                                                  for sd in seeds]
    out['targets'] = targets(out)
    return out


def targets(result: dict) -> list[dict]:
    """The issue's targets against the table (the mean over seeds of the relevant columns,
    the worst column counts); the elbow's also without their constant offsets, as info."""
    sc = result['scenarios']
    out = []

    def cell(scenario: str, mode: str, cols, key: str = 'rmse_deg') -> Optional[float]:
        t = sc.get(scenario, {}).get('table', {}).get(mode)
        return None if t is None else float(max(t[key][c] for c in cols))

    best = '6D+elbow self-cal + start posture'
    for key, how in (('rmse_deg', 'RMSE'), ('std_deg', 'offset-free (error std)')):
        d, c = cell('disturbed', best, (3, 4), key), cell('clean', best, (3, 4), key)
        out.append({'what': f'elbow flexion and pronation <= 2 deg {how}, self-calibrated axes, start '
                            'posture known, disturbed field', 'value': d, 'met': None if d is None else d <= 2.0})
        out.append({'what': f'the same in a clean field (<= 2 deg {how} and within 0.5 deg of the disturbed)',
                    'value': c, 'met': None if c is None or d is None else (c <= 2.0 and abs(c - d) <= 0.5)})
    s_ = cell('trunk', '9D posture', (0, 1, 2))
    out.append({'what': 'shoulder angles with a trunk sensor <= 2 deg RMSE (9D, posture)', 'value': s_,
                'met': None if s_ is None else s_ <= 2.0})
    for mode in ('6D+trunk ball+elbow true axes+mounting', '6D+trunk ball+elbow true axes + start posture'):
        s_ = cell('trunk_disturbed', mode, (0, 1, 2))
        out.append({'what': f'shoulder angles with a trunk sensor <= 2 deg RMSE, disturbed field ({mode})',
                    'value': s_, 'met': None if s_ is None else s_ <= 2.0})
    return out


LABELS = ('elevation', 'direction', 'rotation', 'flexion', 'pronation')


def format_tables(result: dict, markdown: bool = False) -> str:
    """One table per scenario: rows = mode, columns = the five DoF RMSE (mean over seeds) and
    the elbow's two without their constant offset (error standard deviation)."""
    parts = []
    for name, sc in result['scenarios'].items():
        head = ['mode', *LABELS, 'flexion offset-free', 'pronation offset-free']
        rows = [[m, *(f'{v:.2f}' for v in t['rmse_deg']), *(f'{v:.2f}' for v in t['std_deg'][3:])]
                for m, t in sc['table'].items()]
        rows += [[m, *(['not run'] + [''] * 6)] for m in sc['not_run']]
        soft = f'{sc["soft_tissue_deg"]:g} deg soft tissue' if sc['soft_tissue_deg'] else 'rigid'
        title = (f'{sc["title"]}: fast free motion at {result["rate_hz"]:g} Hz, random straps, {soft} '
                 f'(RMSE deg, mean over seeds {", ".join(map(str, result["seeds"]))}; scored after '
                 f'{result["score_from_s"]:g} s of {result["duration_s"]:g} s)')
        if markdown:
            lines = [f'**{title}**', '', '| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
            lines += ['| ' + ' | '.join(r) + ' |' for r in rows]
        else:
            w = [max(len(str(r[i])) for r in [head] + rows) for i in range(len(head))]
            lines = [title] + ['  '.join(str(c).rjust(x) if i else str(c).ljust(x) for i, (c, x) in
                                         enumerate(zip(r, w))) for r in [head] + rows]
        if sc.get('field'):
            f = {k: round(float(np.mean([x[k] for x in sc['field']])), 1) + 0.0 for k in sc['field'][0]}  # no -0.0
            lines += ['', f'true field azimuth at the upper arm minus at the sternum (mean over seeds): '
                          f'{f["start_deg"]:.1f} deg during the held start posture, {f["scored_mean_deg"]:.1f} '
                          f'(median {f["scored_median_deg"]:.1f}, 5-95 % {f["scored_p5_deg"]:.1f}..'
                          f'{f["scored_p95_deg"]:.1f}) deg over the scored span']
        parts.append('\n'.join(lines) + '\n')
    for t in result['targets']:
        v = 'n/a' if t['value'] is None else f'{t["value"]:.2f} deg'
        status = 'not run' if t['met'] is None else ('met' if t['met'] else 'MISSED')
        parts.append(f'{status:8s} {t["what"]}: {v}')
    return '\n'.join(parts) + '\n'
