"""Heading of a segment chain from the joints' kinematic constraints (no rclpy).

A magnetometer-free (6D) orientation filter such as VQF gives each sensor its
orientation in a reference frame of its own: the vertical is shared (gravity),
the heading is not, and it drifts apart slowly. Between the 6D frames of a
parent sensor A and a child sensor B there is one unknown, the heading offset
``delta`` (rad, about the vertical): ``R_B in A's frame = Rz(delta) @ R_B_6D``.
A joint between the two segments ties their orientations together, and that
tells ``delta`` without a magnetometer:

- ``hinge`` (1 DoF; Laidig, Kok, Seel, ICORR 2017): the hinge axis is one line
  in space, seen by both sensors: ``R_A j_A = Rz(delta) R_B j_B``. The
  horizontal parts ``h_A``, ``h_B`` of the two world axes give ``delta`` in
  closed form over a window (least squares):
  ``delta = atan2(sum(h_B x h_A)_z, sum(h_A . h_B))``. It is observed while
  the axis is not vertical; no motion is needed.
- ``elbow`` (2 DoF, flexion axis fixed in A, pronation axis fixed in B;
  Laidig, Lehmann, Begin, Seel, EMBC 2019; Laidig, Weygers, Seel, Sensors
  2022): the angle between the two axes is constant, so
  ``f_i(delta) = (R_A j_F) . Rz(delta) (R_B j_P)`` must not change over the
  window. ``delta`` minimises the variance of ``f`` (a trigonometric
  polynomial of degree 2: global search on a 1 deg grid, then Newton). It is
  observed only while the joint moves (flexion and pronation change the
  relative configuration) and the axes are not vertical.
- ``ball`` (3 DoF, e.g. the shoulder between a trunk (sternum) sensor A and
  the upper-arm sensor B): no kinematic constraint tells the heading, so it
  comes from the magnetometers of the two nearby sensors, relatively:
  ``delta = dB - dA`` with dA, dB VQF's heading offsets between each sensor's
  9D and 6D frames (VQF rejects disturbances of its own). A field that turns
  for both sensors alike (a building's, steel moving far away) cancels; what
  is left is the difference of the two sensors' local fields. So a pair
  counts only where both fields agree with each other (``mag_pair_norm_tol``,
  ``mag_pair_dip_tol``) and neither is far from what it was over its first
  ``mag_learn_time`` s (``ball_norm_tol``, ``ball_dip_tol``: loose, as a limb
  moves through the lab's gradient); a window with less than
  ``ball_min_clean`` clean pairs is not used (the offset is held on its drift
  line). Fusion is slow: VQF's own magnetometer update is
  slow, then window means over ``window`` s, then the line over ``fit_span``
  s as for the other kinds. Confidence: the share of clean pairs.

Confidence (0..1) of a window (ball: above):
hinge: sqrt(|mean of h_A h_B rotated into
line|) (the axes' horizontal part, |h| for both alike, times their agreement); elbow: the RMS sensitivity of the
constraint to ``delta`` (how much the motion in the window shows of it), times
a penalty when a second minimum of the cost is nearly as good. Below
``min_confidence`` an estimate is not used: ``delta`` keeps its last good
value (never NaN) and the joint reports WARN.

Streaming (``JointEstimator``, ``ChainCorrector``; the live orientation node
and ``wimu process`` run this same code, the node sample by sample, ``wimu
process`` in bulk where that is the same (``ChainCorrector.push_ordered``: the
joints' ``add`` only at the pairs they take, the other samples turned in
arrays), so live equals offline): pairs (child sample, the parent's orientation at the child's
stamp) are kept at ``data_rate`` over the last ``window`` s (hinge: ``hinge_window``); every ``period`` s of child stamps
a window estimate (taken as the offset at the window's centre) joins the good
estimates of the last ``fit_span`` s; a straight line fitted to them
(weighted by confidence) gives the offset and its drift rate (at most
``max_drift``); between estimates the offset goes on at that rate, which makes
up the half window of lag; each estimate may move the published offset by at
most ``max_rate`` * ``period`` after the first ``startup`` ones. ``ChainCorrector`` merges the sensors of one or more joints
(chains /A:/B, /B:/C) by stamp and releases every sample once all sensors of
the chain have passed its stamp, with the child orientations in the root's
heading frame (offsets add along the chain). The parent's orientation at a child's stamp
(sensors at rates or on clocks of their own) is slerped between the parent's samples on
both sides (``ChainCorrector._parent_at``): the release waits for them anyway (a sample goes
out once every sensor has passed its stamp), so nothing waits longer. A parent that stops:
after ``max_queue`` samples of the others they go out anyway, the child paired with the
parent's newest sample for at most ``pairing.MAX_GAP`` s, said once (``stop_lines``) when the
child is more than that past the parent's last (a release that could not wait for a sensor
that never came also leaves a child's last samples ahead of a parent that goes on). Paired
with the newest sample instead, up to a parent period old, a 25 Hz hinge turning at 60 deg/s
with the child half a period after its parent was 1.63 deg RMSE against 0.56 with the
stamps aligned; now 0.56 (test_constraint_rates).

Combined mode (``mode='combined'``): the root is published in its 9D (north)
frame; a joint uses the magnetometers (VQF's heading offsets of both sensors)
where both sensors' fields pass the norm and dip checks against the field
learned over their first ``mag_learn_time`` s (while learning: against the
mean so far) and the constraint does not observe the offset (too little
motion, axis vertical; before the first estimate too) and has not for
``fit_span`` s (a short blind spell keeps the constraint's last offset), and
the constraint otherwise. The constraint comes first because it is the more accurate of the
two where it sees the heading: on the synthetic chains in a clean field VQF's
9D relative heading is off by 3-8 deg in fast motion (its magnetometer
correction is slow against the gyro drift), the constraint by under 1 deg.

Offline smoothing (``OfflineConstraints(smooth=True)``, ``wimu process
--smooth``): each sensor's orientation from VQF's offline forward-backward
filter (``offline_orientation``), then at each window estimate of the whole
recording a straight line fitted to the good estimates within +-``span`` on
both sides (``smooth_offsets``), interpolated between; gaps of low confidence
are bridged from both sides.
"""
from __future__ import annotations

import dataclasses
import math
from bisect import bisect_left
from collections import deque
from itertools import chain, islice
from operator import itemgetter
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Optional, Sequence

import numpy as np

from .frames import (rotate, rotate_rows, slerp, slerp_rows, turn_z, turn_z_rows, wrap_angle,  # noqa: F401
                     wrap_pi)  # (the names of this module too)
from .pairing import MAX_GAP
from .rate import estimate_rate
from .types import normalize_prefix

KINDS = ('hinge', 'elbow', 'ball')
AXIS_KINDS = ('hinge', 'elbow')
"""The kinds whose heading comes from joint axes (``ball`` has none: its heading comes from
the two sensors' magnetometers)."""
MODES = ('magfree', 'combined')

NOMINAL_ELBOW_AXES = ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0))
"""Flexion axis in the upper-arm sensor, pronation axis in the forearm sensor, for
sensors worn as ``core.frames`` says (flexion about the upper arm's y, rotation about
the forearm's x)."""


class ConstraintError(ValueError):
    """A constraint that cannot be used (the message names the option and what is wrong)."""


@dataclass(frozen=True)
class ConstraintSpec:
    """One joint: parent prefix, child prefix, kind, axes (None: to be estimated).

    hinge: ``axis_a`` the hinge axis in A's sensor frame, ``axis_b`` in B's.
    elbow: ``axis_a`` the flexion axis in A's frame, ``axis_b`` the pronation axis in B's.
    """

    parent: str
    child: str
    kind: str
    axis_a: Optional[tuple] = None
    axis_b: Optional[tuple] = None
    text: str = ''

    def describe(self) -> str:
        return f'{self.parent or "/"}:{self.child or "/"}:{self.kind}'


def _axis(text: str, option: str, spec: str, which: str) -> tuple:
    parts = text.split(',')
    try:
        v = [float(x) for x in parts]
    except ValueError:
        v = []
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ConstraintError(f'{option} {spec!r}: {which} axis {text!r} must be three finite numbers X,Y,Z')
    n = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
    if n < 1e-9:
        raise ConstraintError(f'{option} {spec!r}: {which} axis {text!r} is zero')
    return (v[0] / n, v[1] / n, v[2] / n)


def parse_spec(text: str, option: str = '--constraint',
               resolve: Callable[[str], str] = normalize_prefix) -> ConstraintSpec:
    """``/A:/B:hinge[:AX,AY,AZ[:BX,BY,BZ]]`` or ``/A:/B:elbow[:FX,FY,FZ[:PX,PY,PZ]]``.

    A and B are REP 145 prefixes ('/' is the root namespace), each through ``resolve``: by
    default ``core.types.normalize_prefix``, the rule of ``--prefix`` (a name without the
    leading '/' is relative to the root namespace: 'lab/a' is '/lab/a'); the orientation
    node resolves a relative one in its namespace. One axis given: the same numbers are used
    in B's frame (sensors strapped alike)."""
    parts = str(text).strip().split(':')
    if len(parts) < 3 or len(parts) > 5:
        raise ConstraintError(f'{option} {text!r}: expected PARENT:CHILD:KIND[:AXIS_A[:AXIS_B]] '
                              f'with KIND one of {", ".join(KINDS)}')
    a, b, kind = parts[0].strip(), parts[1].strip(), parts[2].strip()
    for p, which in ((a, 'parent'), (b, 'child')):
        if not p:
            raise ConstraintError(f"{option} {text!r}: {which} prefix is empty ('/' is the root namespace)")
    if kind not in KINDS:
        raise ConstraintError(f'{option} {text!r}: unknown joint kind {kind!r}; allowed: {", ".join(KINDS)}')
    if kind == 'ball' and len(parts) > 3:
        raise ConstraintError(f'{option} {text!r}: a ball joint takes no axes (its heading comes from the '
                              'two sensors\' magnetometers)')
    names = ('hinge', 'hinge') if kind == 'hinge' else ('flexion', 'pronation')
    ax_a = _axis(parts[3], option, text, names[0]) if len(parts) > 3 else None
    ax_b = _axis(parts[4], option, text, names[1]) if len(parts) > 4 else None
    if ax_a is not None and ax_b is None:
        ax_b = ax_a if kind == 'hinge' else None
        if kind == 'elbow':
            raise ConstraintError(f'{option} {text!r}: elbow needs the pronation axis in B too '
                                  '(FX,FY,FZ:PX,PY,PZ) or no axes at all')
    pa, pb = resolve(a), resolve(b)
    if pa == pb:
        raise ConstraintError(f'{option} {text!r}: parent and child are the same sensor')
    return ConstraintSpec(pa, pb, kind, ax_a, ax_b, str(text))


def check_specs(specs: Sequence[ConstraintSpec], known: Optional[Sequence[str]] = None,
                option: str = '--constraint') -> list[ConstraintSpec]:
    """A chain (or tree) of joints: every child one parent, no cycle; prefixes in ``known``."""
    known_set = None if known is None else {normalize_prefix(k) for k in known}
    parent_of: dict[str, str] = {}
    for s in specs:
        if known_set is not None:
            for p in (s.parent, s.child):
                if p not in known_set:
                    raise ConstraintError(f'{option} {s.text!r}: unknown prefix {p or "/"!r}; sensors: '
                                          + ', '.join(sorted(k or '/' for k in known_set)))
        if s.child in parent_of:
            raise ConstraintError(f'{option} {s.text!r}: {s.child or "/"} already has parent '
                                  f'{parent_of[s.child] or "/"}')
        parent_of[s.child] = s.parent
    for s in specs:  # walk up from each child: a cycle never reaches a root
        seen, p = set(), s.child
        while p in parent_of:
            if p in seen:
                raise ConstraintError(f'{option} {s.text!r}: the joints form a cycle')
            seen.add(p)
            p = parent_of[p]
    return list(specs)


@dataclass(frozen=True)
class Settings:
    """Window estimation and filter of every joint (defaults: qmt's, at 10 Hz data)."""

    window: float = 8.0
    """s of pairs in one estimate (elbow, ball)."""
    hinge_window: float = 4.0
    """s of pairs in one hinge estimate: a hinge shows its heading without motion, so a shorter
    window lags less behind the 6D frames' drift (benchmarks/constraint.py, held-out-like table:
    1.13 vs 1.30 deg at 100 Hz, 1.40 vs 2.33 deg with a still span, one seed)."""
    period: float = 1.0
    """s (child stamps) between estimates."""
    data_rate: float = 10.0
    """Hz: pairs kept in the window."""
    fit_span: float = 15.0
    """s of recent good window estimates the offset and its drift are fitted to."""
    min_confidence: float = 0.2
    """Below this an estimate is not used and the joint reports WARN."""
    max_rate: float = math.radians(5.0)
    """rad/s: the filtered offset moves at most this fast after start-up."""
    startup: int = 3
    """good estimates before the rate limit applies."""
    max_drift: float = math.radians(2.0)
    """rad/s: the largest drift rate of the offset the filter follows."""
    max_extrapolate: float = 16.0
    """s: the drift rate carries the offset on for at most this long after the last good estimate."""
    min_window: float = 1.0
    """s of pairs before the first estimate."""
    mag_learn_time: float = 3.0
    """s: the earth field (norm, dip) is learned over each sensor's first samples (combined)."""
    mag_norm_tol: float = 0.1
    """relative norm deviation tolerated (combined)."""
    mag_dip_tol: float = math.radians(10.0)
    """rad of dip deviation tolerated (combined)."""
    mag_min_clean: float = 0.9
    """fraction of clean pairs in the window for the magnetometer to be used (combined, ball)."""
    mag_pair_norm_tol: float = 0.1
    """relative difference of the two sensors' field norms tolerated (combined, ball)."""
    mag_pair_dip_tol: float = math.radians(10.0)
    """rad of difference of the two sensors' dips tolerated (combined, ball)."""
    ball_norm_tol: float = 0.25
    """ball: relative norm deviation of each sensor's field from its learned one tolerated (looser
    than ``mag_norm_tol``: a limb moves through the lab's gradient; the pair check is the tight one)."""
    ball_dip_tol: float = math.radians(20.0)
    """ball: rad of dip deviation from the learned one tolerated."""
    ball_min_clean: float = 0.5
    """ball: fraction of clean pairs in a window for it to be used."""
    axis_time: float = 20.0
    """s of pairs collected for the joint-axis estimate when the axes are not given."""
    axis_delay: float = 2.0
    """s (stamps) after the last pair of the axis data at which the axis estimate takes
    effect. Live it runs on a worker thread meanwhile (``ChainCorrector(executor=...)``) and
    the chain goes on being published; offline it is computed at once and applied at the same
    stamp, so both give the same numbers. A worker not done by then is waited for."""
    max_queue: int = 200
    """samples a sensor may be ahead of the slowest one before samples are released anyway."""
    startup_hold: float = 0.0
    """s (stamps since the chain's first sample): at the start the chain's samples are held
    until every joint has ``startup`` good heading estimates of its own (the constraint's; a
    ball joint's magnetometer ones: ``JointEstimator.established``) or this long has passed, then
    released with the offsets established by then; 0: released at once (before the first
    estimate a child keeps its own 6D heading). A posture held at the start of a recording is
    then captured downstream in the right relative heading."""


RESTART_WINDOW = 0.0
"""s of pairs before the first estimate after a dropout (``JointEstimator.restart``): the
offset held meanwhile is the one before it, wrong by the turn during the gap; a hinge shows
its heading without motion, so its first pair already gives it (too little motion for an
elbow's: that estimate is not used, the next ones come every quarter period). Hinge, 60 s at
100 Hz, B out 25-30 s: 1.21 deg RMSE after 10 s at 0.0, 1.45 at 0.2, 4.29 before restarts."""


wrap = wrap_angle
"""To (-pi, pi], one number (``frames.wrap_angle``: the package's one wrap)."""
_wrap = wrap_pi
"""``wrap`` of arrays (``frames.wrap_pi``)."""


@dataclass(frozen=True)
class WindowEstimate:
    delta: float
    confidence: float
    residual: float
    n: int


def hinge_offset(va: np.ndarray, vb: np.ndarray) -> WindowEstimate:
    """delta with Rz(delta) vb ~ va for world hinge axes va, vb (n, 3) (module docstring)."""
    va, vb = np.asarray(va, float), np.asarray(vb, float)
    n = len(va)
    if n == 0:
        return WindowEstimate(0.0, 0.0, 0.0, 0)
    dot = float(np.sum(va[:, 0] * vb[:, 0] + va[:, 1] * vb[:, 1]))
    cross = float(np.sum(vb[:, 0] * va[:, 1] - vb[:, 1] * va[:, 0]))
    delta = math.atan2(cross, dot)
    conf = math.sqrt(math.hypot(dot, cross) / n)
    c, s = math.cos(delta), math.sin(delta)
    rx = c * vb[:, 0] - s * vb[:, 1] - va[:, 0]
    ry = s * vb[:, 0] + c * vb[:, 1] - va[:, 1]
    res = float(np.sqrt(np.mean(rx * rx + ry * ry)))
    return WindowEstimate(delta, min(1.0, conf), res, n)


_GRID = np.radians(np.arange(0.0, 360.0, 1.0))
_GC, _GS = np.cos(_GRID), np.sin(_GRID)
_G_CC, _G_SS, _G_2CS, _G_2C, _G_2S = _GC * _GC, _GS * _GS, 2 * _GC * _GS, 2 * _GC, 2 * _GS
"""The grid's factors of ``elbow_offset``'s cost, each as its expression forms it (the same numbers)."""

ELBOW_FULL_SENSITIVITY = 0.3
"""RMS d(constraint)/d(delta) at which an elbow window counts as fully observed."""
ELBOW_SEPARATION = 0.5
"""rad: a second cost minimum that is worth less than this offset lowers the confidence."""


def elbow_offset(fa: np.ndarray, pb: np.ndarray) -> WindowEstimate:
    """delta keeping fa . Rz(delta) pb constant over the window (module docstring).

    fa: flexion axis in world (A's frame), pb: pronation axis in world (B's frame), (n, 3)."""
    fa = np.asarray(fa, float)
    return elbow_offsets(fa, pb, [(0, len(fa))])[0]


def elbow_offsets(fa: np.ndarray, pb: np.ndarray, bounds: Sequence[tuple[int, int]]) -> list[WindowEstimate]:
    """``elbow_offset`` of each window ``fa[a:b]``, ``pb[a:b]`` ((a, b) in ``bounds``): the
    same numbers, the grid search of all windows at once."""
    fa, pb = np.asarray(fa, float), np.asarray(pb, float)
    P_all = fa[:, 0] * pb[:, 0] + fa[:, 1] * pb[:, 1]
    Q_all = fa[:, 1] * pb[:, 0] - fa[:, 0] * pb[:, 1]
    Z_all = fa[:, 2] * pb[:, 2]
    add = np.add.reduce  # x.mean() is add.reduce(x) / n
    out: list = [None] * len(bounds)
    use, mom = [], []
    for w, (a, b) in enumerate(bounds):
        n = b - a
        if n < 2:
            out[w] = WindowEstimate(0.0, 0.0, 0.0, n)
            continue
        P, Q, Z = P_all[a:b], Q_all[a:b], Z_all[a:b]
        P, Q, Z = P - add(P) / n, Q - add(Q) / n, Z - add(Z) / n
        use.append(w)
        mom.append((float(P @ P) / n, float(Q @ Q) / n, float(P @ Q) / n,
                    float(P @ Z) / n, float(Q @ Z) / n, float(Z @ Z) / n))
    if not use:
        return out
    m = np.array(mom)
    ks, minima = [], []
    for c0 in range(0, len(m), 256):  # the grid a few hundred windows at a time (in cache)
        cpp_, cqq_, cpq_, cpz_, cqz_, czz_ = (m[c0:c0 + 256, k:k + 1] for k in range(6))
        cost = _G_CC * cpp_ + _G_SS * cqq_ + _G_2CS * cpq_ + _G_2C * cpz_ + _G_2S * cqz_ + czz_  # g(_GC, _GS)
        ks += np.argmin(cost, axis=1).tolist()
        # the cost's local minima (np.roll by 1, -1 along the grid): window, grid index, cost
        left = np.concatenate((cost[:, -1:], cost[:, :-1]), axis=1)
        right = np.concatenate((cost[:, 1:], cost[:, :1]), axis=1)
        rows, cols = np.nonzero((cost <= left) & (cost <= right))
        minima.append((rows + c0, cols, cost[rows, cols]))
    ds = []
    for (cpp, cqq, cpq, cpz, cqz, czz), k in zip(mom, ks):
        d = float(_GRID[k])
        for _ in range(4):  # Newton on g(delta)
            c, s = math.cos(d), math.sin(d)
            g1 = 2 * (c * s * (cqq - cpp) + (c * c - s * s) * cpq - s * cpz + c * cqz)
            g2 = 2 * ((c * c - s * s) * (cqq - cpp) - 4 * c * s * cpq - c * cpz - s * cqz)
            if g2 <= 0:
                break
            step = -g1 / g2
            d += max(-0.02, min(0.02, step))
        ds.append(d)
    # a second local minimum of the cost far from d (every window has one minimum at least)
    rows, cols, val = (np.concatenate(x) for x in zip(*minima))
    far = np.abs(_wrap(_GRID[cols] - np.array(ds)[rows])) > math.radians(20)
    starts = np.flatnonzero(np.concatenate(([True], rows[1:] != rows[:-1])))
    any_far = np.logical_or.reduceat(far, starts).tolist()
    g2nds = np.minimum.reduceat(np.where(far, val, np.inf), starts).tolist()
    for w, (cpp, cqq, cpq, cpz, cqz, czz), d, f, g2nd in zip(use, mom, ds, any_far, g2nds):
        c, s = math.cos(d), math.sin(d)
        g_best = max(0.0, c * c * cpp + s * s * cqq + 2 * c * s * cpq + 2 * c * cpz + 2 * s * cqz + czz)
        sens = math.sqrt(max(0.0, s * s * cpp + c * c * cqq - 2 * c * s * cpq))
        amb = 1.0
        if f and sens > 0:
            amb = min(1.0, max(0.0, g2nd - g_best) / (sens * sens * ELBOW_SEPARATION ** 2))
        conf = min(1.0, sens / ELBOW_FULL_SENSITIVITY) * amb
        out[w] = WindowEstimate(wrap(d), conf, math.sqrt(g_best), bounds[w][1] - bounds[w][0])
    return out


@dataclass
class Status:
    """What a joint reports (diagnostics, evaluate)."""

    joint: str
    delta: float = 0.0
    confidence: float = 0.0
    source: str = 'none'
    """'constraint', 'magnetometer' or 'none' (no good estimate yet)."""
    good: bool = False
    message: str = 'no estimate yet'
    low_spans: list = field(default_factory=list)
    """[(t0, t1)] s spans whose estimates were below min_confidence."""


def no_field_note(prefix: str) -> str:
    """The combined mode's words for a sensor with no magnetometer (a 6D IMU: nothing to combine
    with; said, not refused), the same line from ``wimu process`` (no ``P/imu/mag`` topic) and
    the orientation node (``NoFieldCheck``)."""
    return (f'constraint mode combined: no field to combine with for {prefix or "/"} (no imu/mag): '
            "its joints' heading from the constraint alone, as magfree")


class NoFieldCheck:
    """Live, combined mode: a sensor none of whose samples in its first ``learn_time`` s of
    stamps (``Settings.mag_learn_time``, the span the combined mode learns the field over) came
    with a magnetometer sample has no field to combine with; ``push`` is True once, then."""

    __slots__ = ('learn_time', 'first', 'seen', 'said')

    def __init__(self, learn_time: float = 3.0) -> None:
        self.learn_time = learn_time
        self.first: Optional[float] = None
        self.seen = False
        self.said = False

    def push(self, stamp: float, has_mag: bool) -> bool:
        if self.seen or self.said:
            return False
        if has_mag:
            self.seen = True
            return False
        if self.first is None:
            self.first = stamp
        if stamp - self.first >= self.learn_time:
            self.said = True
            return True
        return False


class _MagCheck:
    """Norm and dip of one sensor's field against the values of its first seconds."""

    def __init__(self, learn_time: float, norm_tol: float, dip_tol: float) -> None:
        self.learn_time, self.norm_tol, self.dip_tol = learn_time, norm_tol, dip_tol
        self.t0: Optional[float] = None
        self.sums = [0.0, 0.0, 0]
        self.ref: Optional[tuple[float, float]] = None
        self.last: Optional[tuple[float, float]] = None
        """(norm, dip rad) of the last sample checked (None: no usable field)."""
        self.dev: Optional[tuple[float, float]] = None
        """(|norm / learned - 1|, |dip - learned| rad) of the last sample (None: no field)."""

    def clean(self, t: float, quat6: Sequence[float], mag: Optional[Sequence[float]]) -> bool:
        self.last = self.dev = None
        if mag is None or not all(math.isfinite(m) for m in mag):
            return False
        norm = math.sqrt(mag[0] ** 2 + mag[1] ** 2 + mag[2] ** 2)
        if norm <= 0:
            return False
        dip = math.asin(max(-1.0, min(1.0, rotate(quat6, mag)[2] / norm)))
        self.last = (norm, dip)
        if self.ref is None:
            if self.t0 is None:
                self.t0 = t
            if t - self.t0 < self.learn_time:  # learning: clean while it agrees with the mean so far
                self.sums[0] += norm
                self.sums[1] += dip
                self.sums[2] += 1
                k = self.sums[2]
                self.dev = (abs(norm * k / self.sums[0] - 1.0), abs(dip - self.sums[1] / k))
                return self.dev[0] <= self.norm_tol and self.dev[1] <= self.dip_tol
            k = self.sums[2]
            if k == 0:
                return False
            self.ref = (self.sums[0] / k, self.sums[1] / k)
        n0, d0 = self.ref
        self.dev = (abs(norm / n0 - 1.0), abs(dip - d0))
        return self.dev[0] <= self.norm_tol and self.dev[1] <= self.dip_tol


AXIS_MOTION_RATE = 0.3
"""rad/s (17 deg/s): the joint-axis data starts at the first pair in which either sensor's gyro
reads more than this (a large bias, 5 deg/s per axis, is 0.15); the pairs before it, a start
posture held still, are not estimated from (a rest gives no axes: 30 s of it left the first
span refused and the axes 44 s late), only turned by the heading once the axes are known."""
REST_HOLD = 60.0
"""s: the start hold's time (``Settings.startup_hold``) counts from the first motion of a joint whose
axes are still to be estimated, but from at most this long after the first sample (a recording
that never moves is not held whole)."""
STILL_PARENT_NOTE = 'the parent hardly turns'
"""How the message of axes taken for a still parent (``core.joint_axes.hinge_axes_still_parent``)
begins its part: ``wimu process`` makes that note a warning."""
AXES_FROM_STILL_PARENT = "from the child's rotation (parent still)"
"""The ``axes`` value of a joint's diagnostics whose axes were taken for a still parent (else
'given', 'estimated' or 'pending')."""

HINGE_SIGN_AGREEMENT = 0.5
"""An estimated hinge's B axis is flipped only where its world vertical part runs against A's by
more than this correlation (-1: opposite, 1: the same)."""


def _axes_estimator(kind: str):
    """core.joint_axes' estimator for ``kind`` (None when that module is not there)."""
    try:
        from . import joint_axes
    except ImportError:
        return None
    return getattr(joint_axes, 'estimate_hinge_axes' if kind == 'hinge' else 'estimate_elbow_axes', None)


class _Done:
    """A finished job with the ``done``/``result`` of a ``concurrent.futures.Future``."""

    def __init__(self, value: Any) -> None:
        self.value = value

    def done(self) -> bool:
        return True

    def result(self) -> Any:
        return self.value


AXES_SUMMARY_PERIOD = 300.0
"""s of stamps between the live node's summaries of the spans the joint axes were refused from
(``AxesRefusals.due``): a recording whose motion never shows the axes (slow 20 Hz motion: every
20 s span refused) then says so once at the first span and once every 5 minutes, not for each
span (about 165 an hour)."""

class AxesOutcome(NamedTuple):
    """One span's joint-axis estimate as the joint takes it (``JointEstimator._axes_from``, on
    the worker)."""

    ok: bool
    axis_a: Optional[tuple]
    axis_b: Optional[tuple]
    message: str
    excitation: Optional[float] = None
    reason: str = ''
    """refused: the estimator's code (``core.joint_axes.REFUSALS``), or ``failed`` /
    ``unavailable``; '' when ok."""
    words: str = ''
    """refused: the reason's words, without the span and the numbers (what a summary says)."""


@dataclass
class AxesRefusals:
    """The spans of pairs a joint's axes could not be estimated from, summarised: the first one
    as it was said, then per reason (the estimator's message without its span and numbers) how
    many and their excitation's range; size bounded by the reasons, not the recording's length."""

    count: int = 0
    first: Optional[tuple] = None
    """(t0, t1, message) of the first span refused."""
    t_end: float = 0.0
    """the last refused span's end (stamp s)."""
    reasons: dict = field(default_factory=dict)
    """reason code -> [spans, smallest excitation, largest excitation, words] (excitation None: not
    measured), in the order first refused."""
    said_at: Optional[float] = None
    """stamp of the refusal the live node last summarised (``due``)."""

    def add(self, t0: float, t1: float, message: str, excitation: Optional[float], reason: str, words: str) -> None:
        """A refused span: its message (the first is said as it is), the estimator's reason code
        (``AxesOutcome.reason``, what the spans are counted by) and its words."""
        self.count += 1
        if self.first is None:
            self.first = (t0, t1, message)
        self.t_end = t1
        r = self.reasons.setdefault(reason, [0, None, None, words])
        r[0] += 1
        if excitation is not None and math.isfinite(excitation):
            r[1] = excitation if r[1] is None else min(r[1], excitation)
            r[2] = excitation if r[2] is None else max(r[2], excitation)

    def first_line(self, origin: float) -> str:
        """The first refused span, its span counted from ``origin`` (the data's first stamp)."""
        a, b, msg = self.first
        return (f'the joint axes not estimated from {max(0.0, a - origin):.1f}-{max(0.0, b - origin):.1f} s: '
                f'{msg.removeprefix("axes not estimated yet: ")}')

    def summary(self, origin: float) -> str:
        """'refused for N spans, 0.0-140.0 s: REASON (N spans, excitation lo-hi < min)'."""
        from .joint_axes import MIN_EXCITATION
        parts = []
        for n, lo, hi, words in self.reasons.values():
            exc = '' if lo is None else f', excitation {lo:.2f}-{hi:.2f} < {MIN_EXCITATION:g}'
            parts.append(f'{words} ({n} span{"s" if n != 1 else ""}{exc})')
        return (f'refused for {self.count} span{"s" if self.count != 1 else ""}, '
                f'{max(0.0, self.first[0] - origin):.1f}-{max(0.0, self.t_end - origin):.1f} s: ' + '; '.join(parts))

    def due(self, t: float, period: float = AXES_SUMMARY_PERIOD) -> bool:
        """Live: whether the refusal recorded at stamp t is to be summarised now (the first one,
        then one at least ``period`` s of stamps after the last summarised); marks it said."""
        if self.said_at is not None and t - self.said_at < period:
            return False
        self.said_at = t
        return True

class AxisRow(NamedTuple):
    """One pair of the axis estimate's data (``JointEstimator.add``'s ``raw``, built by
    ``ChainCorrector._one``): the child's stamp (s), both sensors' gyro and accelerometer
    samples and 6D quaternions (A the parent, B the child), and whether each accelerometer sample
    was skipped (clipped, core.saturation: the fused filter's ``accel_skipped``; the parent's where
    either sample it is paired from was): not the specific force, left out of the estimate's
    accelerometer parts (``core.joint_axes``)."""

    t: float
    gyr_a: Sequence[float]
    gyr_b: Sequence[float]
    acc_a: Sequence[float]
    acc_b: Sequence[float]
    q_a: Sequence[float]
    q_b: Sequence[float]
    fields: Optional[tuple] = None
    """(mag_a, mag_b): both sensors' clean fields where they agree (combined mode), else None
    (a still parent's axis choice, ``_still_parent_axes``)."""
    skip_a: bool = False
    skip_b: bool = False


def raw_row(gyro: Any, accel: Any, skipped: Optional[bool] = None) -> tuple:
    """A sample's axis data as ``ChainCorrector.push`` takes it (``raw``): (gyro, accel) and, from a
    fused filter, (1.0,) where its accelerometer was skipped (``accel_skipped``), else (0.0,) (a
    sequence, interpolated with the rest between a parent's samples: ``_parent_at``)."""
    return (gyro, accel) if skipped is None else (gyro, accel, (1.0 if skipped else 0.0,))


def _skipped(raw: tuple) -> bool:
    return len(raw) > 2 and raw[2][0] > 0.0


class SensorLatest:
    """A sensor's newest sample as its child joints pair with it (``ChainCorrector.latest``):
    ``q6`` its 6D quaternion (x, y, z, w); ``clean`` its field passed the norm and dip checks
    (combined mode, a ball joint's sensors); ``mag_delta`` VQF's 9D heading minus its 6D one
    (rad); ``raw`` (gyro, accel) for the axis estimate or None; ``field`` its field check's last
    values (``_MagCheck.last``, for ``_fields_agree``); ``loose`` its field within the ball
    joint's looser tolerances; ``mag`` the field where clean in combined mode, else None
    (``AxisRow.fields``). One record per sensor, updated in place by each sample (``set``):
    read it at once, never keep it. (The live hot path: a NamedTuple made per sample cost
    0.2-0.6 us of CPU per sample more than the plain tuple this was; this costs the same.)"""

    __slots__ = ('q6', 'clean', 'mag_delta', 'raw', 'field', 'loose', 'mag')

    def __init__(self) -> None:
        self.set((0.0, 0.0, 0.0, 1.0), False, 0.0, None, None, False, None)

    def set(self, q6: Sequence[float], clean: bool, mag_delta: float, raw: Optional[tuple], field: Any,
            loose: bool, mag: Optional[tuple]) -> SensorLatest:
        self.q6 = q6
        self.clean = clean
        self.mag_delta = mag_delta
        self.raw = raw
        self.field = field
        self.loose = loose
        self.mag = mag
        return self


_AXES = itemgetter(1, 2)
"""A window pair's (va, vb)."""


class JointEstimator:
    """The heading offset of one joint's child in its parent's 6D frame, streaming.

    ``add(t, q_a, q_b, ...)`` takes one pair (child sample at stamp t, the parent's 6D
    orientation at t: ``ChainCorrector._parent_at``); ``delta`` is the filtered offset after it. Axes None: collected for
    ``axis_time`` s and estimated with ``core.joint_axes`` (then fixed), on ``executor``
    when one is given, in effect ``axis_delay`` s (stamps) later either way."""

    def __init__(self, spec: ConstraintSpec, settings: Settings = Settings(), mode: str = 'magfree',
                 rate_hz: float = 100.0, executor: Any = None) -> None:
        if mode not in MODES:
            raise ConstraintError(f'constraint mode {mode!r}: allowed {", ".join(MODES)}')
        self.spec, self.s, self.mode, self.rate_hz = spec, settings, mode, float(rate_hz)
        self.executor = executor
        """a ``concurrent.futures`` executor for the axis estimate (None: computed in the call)."""
        self._axes_job: Any = None
        self._axes_due = math.inf
        self.axis_a = None if spec.axis_a is None else tuple(spec.axis_a)
        self.axis_b = None if spec.axis_b is None else tuple(spec.axis_b)
        self.pairs: deque = deque()  # (t, va, vb, mag_delta or None)
        self.next_take: Optional[float] = None
        self.next_est: Optional[float] = None
        self.t_first = 0.0
        self.t_origin: Optional[float] = None
        """the stamp of the first pair (the axis estimates' messages count their spans from it)."""
        self.delta = 0.0
        """filtered offset at ``t_ref`` (rad)."""
        self.rate = 0.0
        """its drift rate (rad/s)."""
        self.t_ref = 0.0
        self.n_good = 0
        self.n_run = 0
        """good estimates since the source last changed (the rate limit starts after ``startup``)."""
        self.status = Status(spec.describe())
        self._low_start: Optional[float] = None
        self.good: deque = deque()  # recent good estimates (t, delta, confidence, source)
        self._calib: list = []
        self._rest = 0
        """rows at the start of ``_calib`` collected before its span's first motion (not estimated from)."""
        self._moving_from: Optional[float] = None
        """stamp of the first pair of the span being collected with motion (``AXIS_MOTION_RATE``)."""
        self.first_motion: Optional[float] = None
        """stamp of the first pair with motion the axis data saw (the start hold counts from it)."""
        self._backlog: list = []
        """the rows of the axis estimate running and those collected since (``_backfill``)."""
        self.no_gyro = ''
        """prefix of a sensor of this joint whose latest sample had no gyroscope (live)."""
        self.axes_message = ''
        self.axes_source = 'given' if self.axis_a is not None else 'pending'
        """where the axes came from (the diagnostics' ``axes``; 'none' for a ball joint)."""
        self.refusals = AxesRefusals()
        """The spans of pairs the joint axes could not be estimated from (summarised)."""
        self._axes_span = (0.0, 0.0)
        self.estimates: list[tuple[float, float, float]] = []
        """(t, delta, confidence) of every window estimate (for offline smoothing)."""
        self.sources: list[str] = []
        """what each estimate did: 'constraint' or 'magnetometer' (used), 'held' (not used)."""
        self._quick = False
        self.restarts: list[tuple[float, float]] = []
        """(last stamp before, first after) of each dropout of its sensors it started again after."""
        self.mag_pairs: Optional[list[tuple[float, float]]] = None
        """(t, magnetometer offset) of every pair whose fields were clean, when kept (a list:
        ``OfflineConstraints`` smoothing in combined mode; None: not kept)."""

    @property
    def has_axes(self) -> bool:
        return self.spec.kind == 'ball' or (self.axis_a is not None and self.axis_b is not None)

    def established(self, n: int) -> bool:
        """At least n good estimates by the joint itself: the constraint's (a ball joint has only
        the magnetometers'; a combined mode's magnetometer estimates of a hinge or an elbow do
        not count: in a disturbed field they are what the constraint is there to replace)."""
        own = 'magnetometer' if self.spec.kind == 'ball' else 'constraint'
        return self.sources.count(own) >= n

    def _collect_axes(self, t: float, raw: Optional[AxisRow]) -> None:
        """Pairs for the axis estimate (``AxisRow``); once ``axis_time`` s are in, the estimate starts (on the
        executor, else at once) and takes effect at the first pair stamped ``axis_delay`` s after
        the last one collected (``_take_axes``), pairs until then are not collected."""
        if self._axes_job is not None:
            if t >= self._axes_due:
                self._take_axes()
            elif raw is not None:
                self._backlog.append(raw)
            return
        if raw is None:
            return
        self._calib.append(raw)
        if self._moving_from is None:
            if max(math.hypot(*raw.gyr_a), math.hypot(*raw.gyr_b)) < AXIS_MOTION_RATE:  # at rest: no axes from it
                if t - self._calib[0].t > 2.0 * self.s.axis_time:  # (the last axis_time s of it kept)
                    self._calib = [r for r in self._calib if t - r.t <= self.s.axis_time]
                return
            self._moving_from = t
            self._rest = len(self._calib) - 1
            if self.first_motion is None:
                self.first_motion = t
        if t - self._moving_from < self.s.axis_time:
            return
        self._backlog = self._calib  # the rest before the motion too: turned once the axes are known
        rows = self._calib[self._rest:]
        self._calib, self._rest, self._moving_from = [], 0, None
        self._axes_due = rows[-1].t + self.s.axis_delay
        self._axes_span = (rows[0].t, rows[-1].t)
        if self.executor is not None:
            self._axes_job = self.executor.submit(self._axes_from, rows)
        else:
            self._axes_job = _Done(self._axes_from(rows))
        if not self.refusals.count:  # (after a refusal the status goes on saying how it stands)
            self.axes_message = f'estimating the joint axes from {rows[-1].t - rows[0].t:.1f} s of motion'

    def _take_axes(self) -> None:
        """The axis estimate's outcome (waiting for the worker if it is not done yet)."""
        job, self._axes_job = self._axes_job, None
        done = job.done()
        try:
            out = job.result()
        except Exception as exc:  # the worker was stopped (the node is shutting down)
            out = AxesOutcome(False, None, None, f'axis estimation failed: {exc!r}', None, 'failed',
                              f'axis estimation failed: {type(exc).__name__}')
        backlog, self._backlog = self._backlog, []
        if out.ok:
            self.axis_a, self.axis_b = out.axis_a, out.axis_b
            self.axes_source = AXES_FROM_STILL_PARENT if STILL_PARENT_NOTE in out.message else 'estimated'
            self._backfill(backlog)
            self.axes_message = out.message + ('' if done else ' (the chain waited for it)')
            return
        self.refusals.add(*self._axes_span, out.message, out.excitation, out.reason, out.words)
        # while no axes are known the status (diagnostics WARN) says how it stands
        self.axes_message = ('no joint axes yet: '
                             + self.refusals.summary(self._axes_span[0] if self.t_origin is None else self.t_origin)
                             + '; the child keeps its own 6D heading')

    def _backfill(self, rows: list) -> None:
        """The pairs collected while the axes were not known (the estimate's and those since,
        ``AxisRow``s) through the window estimates with the
        axes now known, as ``add`` takes them: the heading offset is then established as if the
        axes had been given from the start of the data, and its estimates reach back there (a
        start hold turns its samples by them, ``offset_back``). Hinge, 60 s at 100 Hz, held-out-like
        (benchmarks/constraint.py): the offset is good from the first sample published after
        the axes; before, the first window after them was the only estimate."""
        for r in rows:
            self._pair(r.t, r.q_a, r.q_b, None)

    def _axes_from(self, rows: list) -> AxesOutcome:
        """The estimate from the collected rows (pure: runs on a worker)."""
        est = _axes_estimator(self.spec.kind)
        if est is None:
            words = 'axes not given and core.joint_axes is not available'
            return AxesOutcome(False, None, None, words, None, 'unavailable', words)
        arr = [np.array([r[k] for r in rows], dtype=float) for k in range(1, 7)]  # AxisRow's gyr_a .. q_b
        # the rate of these samples from their stamps (core.rate); the configured one if they cannot tell
        rate = estimate_rate(np.array([r.t for r in rows], dtype=float)) or self.rate_hz
        skips = [np.array([r.skip_a for r in rows], dtype=bool), np.array([r.skip_b for r in rows], dtype=bool)]
        try:
            res = est(arr[0], arr[1], arr[2], arr[3], rate, quat_a=arr[4], quat_b=arr[5],
                      t0=rows[0].t - (rows[0].t if self.t_origin is None else self.t_origin),
                      acc_skipped_a=skips[0], acc_skipped_b=skips[1])
        except Exception as exc:  # the estimator refused this data: try the next span
            return AxesOutcome(False, None, None, f'axis estimation failed: {exc}', None, 'failed',
                               f'axis estimation failed: {exc}')
        still = None
        if not res.ok and self.spec.kind == 'hinge':
            still = self._still_parent_axes(rows, arr, rate, res, skips)
            res = still or res
        if res.ok:
            ja, jb = np.asarray(res.axis_a, float), np.asarray(res.axis_b, float)
            if self.spec.kind == 'hinge' and not still:
                # the hinge is one line in space, so both world axes point the same way up or
                # down (the 6D frames share the vertical): a clear disagreement flips B's; an axis
                # about horizontal all along (a pendulum) leaves the estimator's own sign (its
                # gyro test and orientation fit decide it there; the vertical parts are noise).
                # (A still parent's axis is B's seen from A: its sign is B's already, and the
                # vertical parts differ by the 6D frames' tilt errors, which it does not have)
                za, zb = rotate_rows(arr[4], ja)[:, 2], rotate_rows(arr[5], jb)[:, 2]
                if float(za @ zb) < -HINGE_SIGN_AGREEMENT * 0.5 * float(za @ za + zb @ zb):
                    jb = -jb
            axis_a, axis_b = tuple(float(x) for x in ja), tuple(float(x) for x in jb)
            return AxesOutcome(True, axis_a, axis_b, (f'axes estimated: A {np.round(axis_a, 3).tolist()}, '
                                                      f'B {np.round(axis_b, 3).tolist()} (rms {res.rms_residual:.3g})'
                                                      + (f'; {res.message}' if res.message else '')
                                                      + ('; a constant heading offset may remain' if still else '')))
        from .joint_axes import refusal_words
        return AxesOutcome(False, None, None, f'axes not estimated yet: {res.message}', float(res.excitation),
                           res.reason, refusal_words(res.reason, self.spec.kind))

    def _still_parent_axes(self, rows: list, arr: list, rate: float, res: Any, skips: list) -> Any:
        """A hinge refused for too little excitation whose parent hardly turns (a pendulum's
        frame): ``core.joint_axes.hinge_axes_still_parent``, A's axis from B's and the relative
        heading of these rows (combined: the clean fields' heading difference in the two 6D
        frames, row by row, their circular mean where a row has none; magnetometer-free, or no
        clean field: the refused fit's heading offset), and then the parts of gravity (and of the
        clean fields) along the axis and their change with A's slight sway, which fix the axis
        where they observe it (``hinge_axes_still_parent``; pendulum stand-ins 0.1-1.7 deg off,
        against 3-51 deg for the refused fit's heading and 15-20 for the 6D frames' own).
        One consistent choice, kept (a constant heading offset at most; estimating A's axis again
        span by span would change the heading each time). None where it does not apply."""
        from . import joint_axes
        if res.excitation >= joint_axes.MIN_EXCITATION:
            return None  # (refused as a misfit: not a hinge)
        mags = np.array([(np.nan,) * 6 if r.fields is None else tuple(r.fields[0]) + tuple(r.fields[1]) for r in rows],
                        dtype=float).reshape(-1, 6)
        fa, fb = rotate_rows(arr[4], mags[:, :3]), rotate_rows(arr[5], mags[:, 3:])  # the fields in the 6D frames
        md = _wrap(np.arctan2(fa[:, 1], fa[:, 0]) - np.arctan2(fb[:, 1], fb[:, 0]))  # NaN without both fields
        fill = float(res.heading_offset)  # the refused fit's own (weakly observed, but not arbitrary)
        if np.any(np.isfinite(md)):
            fin = md[np.isfinite(md)]
            fill = math.atan2(float(np.mean(np.sin(fin))), float(np.mean(np.cos(fin))))
        delta = np.where(np.isfinite(md), md, fill)
        alt = joint_axes.hinge_axes_still_parent(arr[1], arr[4], arr[5], delta, res.axis_b, t0=res.t_start,
                                                 rate_hz=rate, acc_a=arr[2], acc_b=arr[3], mag_a=mags[:, :3],
                                                 mag_b=mags[:, 3:], acc_skipped_a=skips[0], acc_skipped_b=skips[1])
        return alt if alt.ok else None

    def restart(self, t_gone: float, t: float) -> None:
        """A sensor of this joint came back after a dropout (``ChainCorrector``: a gap of more
        than ``pairing.MAX_GAP`` s in its stamps): its 6D heading after the gap is not the one
        before (the turn during the gap was never measured), so the window and the fit start
        again; the offset is held (drift rate 0) until the first estimate after the gap, which
        then sets it without the rate limit. Collected axis data starts again too."""
        self.pairs.clear()
        self.next_take = self.next_est = None
        self.good.clear()
        self.n_run = 0
        if self.n_good:
            self.delta, self.rate, self.t_ref = self.offset_at(t), 0.0, t
        self._calib, self._rest, self._moving_from = [], 0, None
        self._backlog = []  # (rows before the gap: in the 6D frames of before)
        self.restarts.append((t_gone, t))
        self._quick = True

    def add(self, t: float, q_a: Sequence[float], q_b: Sequence[float],
            mag_delta: Optional[float] = None, raw: Optional[AxisRow] = None) -> None:
        """One pair at child stamp t (s). ``mag_delta``: the magnetometers' heading
        offset dB - dA when both fields are clean (combined mode), else None.
        ``raw``: the pair's ``AxisRow`` (its ``t`` is t) for the axis estimate, or None."""
        s = self.s
        window = s.hinge_window if self.spec.kind == 'hinge' else s.window
        if self.t_origin is None:
            self.t_origin = t
        if self.next_take is not None and t < self.next_take - 0.5 / s.data_rate - window:
            self.pairs.clear()  # the clock went back: start the window again
            self.next_take = self.next_est = None
        if mag_delta is not None and self.mag_pairs is not None:
            self.mag_pairs.append((t, mag_delta))
        if self.n_good == 0 and mag_delta is not None:
            self.delta = mag_delta  # combined mode: the clean magnetometers until the first estimate
        if not self.has_axes:  # every pair (the sensors' rate) for the axis estimate
            self._collect_axes(t, raw)
            if not self.has_axes:
                self.status.message = self.axes_message or 'collecting motion for the joint axes'
                return
        self._pair(t, q_a, q_b, mag_delta)

    def _pair(self, t: float, q_a: Sequence[float], q_b: Sequence[float], mag_delta: Optional[float]) -> None:
        """``add`` of a joint with its axes: the pair into the window when it is taken, and the
        window estimate when one is due."""
        s = self.s
        window = s.hinge_window if self.spec.kind == 'hinge' else s.window
        if self.next_take is not None and t < self.next_take:
            return
        self.next_take = t + 1.0 / s.data_rate
        if self.spec.kind == 'ball':
            self.pairs.append((t, None, None, mag_delta))
        else:
            self.pairs.append((t, rotate(q_a, self.axis_a), rotate(q_b, self.axis_b), mag_delta))
        while self.pairs and self.pairs[0][0] <= t - window:
            self.pairs.popleft()
        if self.next_est is None:
            self.next_est = t + (RESTART_WINDOW if self._quick else s.min_window)
            self._quick = False
            self.t_first = t
        if t >= self.next_est:
            # start-up: while the window is still filling, estimate four times as often
            self.next_est = t + (s.period if t - self.t_first >= window else 0.25 * s.period)
            self._estimate(t)

    def _takes(self, ts: list) -> list[int]:
        """``add``'s take rule over increasing child stamps ``ts`` (a joint with its axes,
        magnetometer-free): the positions of the pairs it takes; ``next_take`` after them."""
        out, nt, step = [], self.next_take, 1.0 / self.s.data_rate
        if not ts:
            return out
        st = np.array(ts)
        after = np.searchsorted(st, st + step, 'left').tolist()  # the first not before each one's next_take
        i, n = (0 if nt is None else bisect_left(ts, nt)), len(ts)
        while i < n:
            out.append(i)
            i = after[i]
        if out:
            self.next_take = ts[out[-1]] + step
        return out

    def _add_bulk(self, t: np.ndarray, q_a: np.ndarray, q_b: np.ndarray) -> list[tuple[int, tuple]]:
        """``add`` of the pairs it takes (stamps ``t``, increasing; 6D quaternions (n, 4)) at
        once, for a magnetometer-free hinge or elbow with its axes: the pairs' window kept,
        (position, window) of every window estimate due (``_estimate``'s ``window``, the same
        numbers as ``window_estimate(pairs)`` then), for the caller to apply in stamp order."""
        if not len(t):
            return []
        s = self.s
        window = s.hinge_window if self.spec.kind == 'hinge' else s.window
        old = list(self.pairs)
        ts = np.concatenate([np.array([p[0] for p in old], dtype=float), t])
        va = np.concatenate([np.array([p[1] for p in old], dtype=float).reshape(-1, 3),
                             rotate_rows(q_a, self.axis_a)])
        vb = np.concatenate([np.array([p[2] for p in old], dtype=float).reshape(-1, 3),
                             rotate_rows(q_b, self.axis_b)])
        # the first pair left in the window after each add (``add`` drops those at or before t - window)
        lo = np.searchsorted(ts, t - window, 'right').tolist()
        due, bounds = [], []
        ne, tf = self.next_est, self.t_first
        for k, tk in enumerate(t.tolist()):
            if ne is None:
                ne, tf = tk + s.min_window, tk
            if tk >= ne:
                ne = tk + (s.period if tk - tf >= window else 0.25 * s.period)
                due.append((k, tk))
                bounds.append((lo[k], len(old) + k + 1))
        self.next_est, self.t_first = ne, tf
        if self.spec.kind == 'hinge':
            ests = [hinge_offset(va[a:b], vb[a:b]) for a, b in bounds]
        else:
            ests = elbow_offsets(va, vb, bounds)
        out = [(k, (e, 'constraint', float(ts[a]), tk)) for (k, tk), (a, _), e in zip(due, bounds, ests)]
        a = lo[-1]
        self.pairs = deque(zip(ts[a:].tolist(), map(tuple, va[a:].tolist()), map(tuple, vb[a:].tolist()),
                               [None] * (len(ts) - a)))
        return out

    def window_estimate(self, pairs: Sequence[tuple]) -> tuple[WindowEstimate, str]:
        """The estimate of one window of pairs and its source: the constraint; in combined
        mode, where the constraint does not observe the offset (confidence below
        ``min_confidence``) and both fields were clean in ``mag_min_clean`` of the pairs,
        the magnetometers' offset (confidence: that fraction). ``ball``: the magnetometers'
        offset always (confidence that fraction; 0 below ``ball_min_clean``)."""
        if self.spec.kind == 'ball':
            md = [p[3] for p in pairs if p[3] is not None]
            share = len(md) / len(pairs) if pairs else 0.0
            if not md or share < self.s.ball_min_clean:
                return WindowEstimate(0.0, 0.0, 0.0, len(md)), 'magnetometer'
            ang = np.asarray(md)
            sn, cs_ = float(np.mean(np.sin(ang))), float(np.mean(np.cos(ang)))
            spread = math.sqrt(max(0.0, -2.0 * math.log(max(1e-12, math.hypot(sn, cs_)))))
            return WindowEstimate(math.atan2(sn, cs_), share, spread, len(md)), 'magnetometer'
        both = np.fromiter(chain.from_iterable(chain.from_iterable(map(_AXES, pairs))), float,
                           6 * len(pairs)).reshape(-1, 6)  # each pair's va, vb
        va, vb = both[:, :3], both[:, 3:]
        est = hinge_offset(va, vb) if self.spec.kind == 'hinge' else elbow_offset(va, vb)
        if self.mode == 'combined' and est.confidence < self.s.min_confidence:
            md = [p[3] for p in pairs if p[3] is not None]
            if pairs and len(md) >= self.s.mag_min_clean * len(pairs):
                ang = np.asarray(md)
                d = math.atan2(float(np.mean(np.sin(ang))), float(np.mean(np.cos(ang))))
                return WindowEstimate(d, len(md) / len(pairs), 0.0, len(md)), 'magnetometer'
        return est, 'constraint'

    def offset_at(self, t: float) -> float:
        """The filtered offset at stamp t: the last estimate carried on by the drift rate
        (for at most ``max_extrapolate`` s)."""
        if self.n_good == 0:
            return self.delta
        dt = max(0.0, min(t - self.t_ref, self.s.max_extrapolate))
        return wrap(self.delta + self.rate * dt)

    def offset_back(self, t: np.ndarray) -> np.ndarray:
        """The offsets at stamps t already passed, for samples held until now (the start hold):
        the estimates used so far (the constraint's where it has any) smoothed on both sides of
        each stamp as ``--smooth`` does (``smooth_offsets``); after the last of them, and with
        none, ``offset_at``."""
        t = np.asarray(t, dtype=float)
        out = np.array([self.offset_at(x) for x in t.tolist()])
        own = [e for e, src in zip(self.estimates, self.sources) if src == 'constraint']
        use = own or [e for e, src in zip(self.estimates, self.sources) if src != 'held']
        if use:
            te, de, ce = (np.array(x, dtype=float) for x in zip(*use))
            before = t <= te[-1]
            out[before] = smooth_offsets(te, de, ce, t[before], 0.5 * self.s.fit_span, 0.0)
        return out

    def _estimate(self, t: float, window: Optional[tuple] = None) -> None:
        """The window estimate at pair stamp t and its use. ``window``: (estimate, source,
        first and last pair stamp) of the window computed by the caller (``ChainCorrector``
        in bulk, from the same pairs); None: from ``pairs``."""
        s, st = self.s, self.status
        if window is None:
            est, source = self.window_estimate(self.pairs)
            t0, t1 = self.pairs[0][0], self.pairs[-1][0]
        else:
            est, source, t0, t1 = window
        tm = 0.5 * (t0 + t1)  # the window's centre
        self.estimates.append((tm, est.delta, est.confidence))
        st.confidence = est.confidence
        good = self.good
        while good and good[0][0] < tm - s.fit_span:
            good.popleft()
        # the constraint comes first: a magnetometer estimate counts only while no constraint
        # estimate is in the fit span, and a constraint estimate drops the magnetometer ones
        usable = est.confidence >= s.min_confidence and math.isfinite(est.delta) and not (
            source == 'magnetometer' and any(g[3] == 'constraint' for g in good))
        self.sources.append(source if usable else 'held')
        if usable:
            before = self.offset_at(t)
            if source == 'constraint' and any(g[3] != 'constraint' for g in good):
                self.good = good = deque(g for g in good if g[3] == 'constraint')
                self.n_run = 0  # a new start: the first constraint estimates are not rate limited
            good.append((tm, est.delta, est.confidence, source))
            t_good, d_good, c_good, _ = zip(*good)
            tg = np.array(t_good) - tm
            cg = np.array(c_good)
            dg = est.delta + _wrap(np.array(d_good) - est.delta)  # unwrapped around the newest
            c_sum = float(np.add.reduce(cg))  # cg.sum()
            if len(good) >= 3 and tg[-1] - tg[0] >= 0.25 * s.fit_span:
                # weighted straight line through the recent estimates: offset at tm and drift rate
                tw = float(cg @ tg) / c_sum
                t_off = tg - tw
                var = float(cg @ (t_off * t_off))
                slope = float(cg @ (t_off * dg)) / var if var > 0 else 0.0
                slope = max(-s.max_drift, min(s.max_drift, slope))
                level = float(cg @ dg) / c_sum - slope * tw
            else:
                slope, level = 0.0, float(cg @ dg) / c_sum
            self.delta, self.rate, self.t_ref = wrap(level), slope, tm
            if self.n_run >= s.startup:  # limit how fast the published offset moves
                lim = s.max_rate * s.period
                jump = wrap(self.offset_at(t) - before)
                if abs(jump) > lim:
                    self.delta = wrap(self.delta - jump + math.copysign(lim, jump))
            self.n_good += 1
            self.n_run += 1
            st.good, st.source = True, source
            st.message = f'{source}: confidence {est.confidence:.2f}'
            if self._low_start is not None:
                st.low_spans.append((self._low_start, t))
                self._low_start = None
        else:
            st.good = False
            if self.spec.kind == 'ball':
                st.message = ('magnetic field disturbed or not measured at a sensor (clean share '
                              f'{est.confidence:.2f} < {s.ball_min_clean}); keeping the last good offset')
            else:
                st.message = (f'too little motion to observe the heading (confidence {est.confidence:.2f} '
                              f'< {s.min_confidence}); keeping the last good offset')
            if self._low_start is None:
                self._low_start = t0 if self.n_good == 0 else t
        if not (math.isfinite(self.delta) and math.isfinite(self.rate)):  # never: the published value stays finite
            self.delta, self.rate = 0.0, 0.0
        st.delta = self.offset_at(t)

    def finish(self, t: Optional[float]) -> None:
        """Close an open low-confidence span at the end of a recording."""
        if self._low_start is not None and t is not None:
            self.status.low_spans.append((max(0.0, self._low_start), t))
            self._low_start = None


@dataclass
class Released:
    """One sample out of the corrector, in stamp order."""

    prefix: str
    stamp: float
    quat: tuple
    corrected: bool
    payload: Any
    valid: bool = True
    """the orientation rests on the gyroscope and accelerometer (VQF ran on this sample; a
    magnetometer is not needed in the chain); False: the sample is passed on as it came."""


class ChainCorrector:
    """Sensors of one or more joints: 6D in, the chain in the root's heading frame out.

    ``push(prefix, stamp, quat6, quat9, vqf_delta, mag, ok, payload)`` queues one
    sample (quat6: VQF's 6D quaternion, quat9 its 9D one, vqf_delta its heading
    offset between them, mag the sample's field; ok False: no usable gyro, the
    sample is passed on as it is); returns the samples that can go out now, in
    stamp order (ties: the order of ``prefixes``), each with its orientation:
    roots as their own (6D magfree, 9D combined), children as
    Rz(root offset + joint offsets up the chain) (x) quat6, and ``valid`` True
    (the magnetometer is not needed for it). With ``settings.startup_hold`` the samples of
    the start are held until the joints' headings are established, then released at once,
    each child turned by the offsets of that moment (``_hold``)."""

    def __init__(self, specs: Sequence[ConstraintSpec], settings: Settings = Settings(),
                 mode: str = 'magfree', rate_hz: float = 100.0, executor: Any = None) -> None:
        check_specs(specs)
        if mode not in MODES:
            raise ConstraintError(f'constraint mode {mode!r}: allowed {", ".join(MODES)}')
        self.s, self.mode = settings, mode
        self.joints = {sp.child: JointEstimator(sp, settings, mode, rate_hz, executor) for sp in specs}
        self.parent = {sp.child: sp.parent for sp in specs}
        order: list[str] = []
        for sp in specs:
            for p in (sp.parent, sp.child):
                if p not in order:
                    order.append(p)
        self.prefixes = order
        self.rank = {p: k for k, p in enumerate(order)}
        self.mag_prefixes = [p for p in order if any(sp.kind == 'ball' and p in (sp.parent, sp.child)
                                                     for sp in specs)]
        """sensors whose magnetometer a joint needs in either mode (``ball``): VQF runs 9D on them."""
        self.mag_seen: set[str] = set()
        self.mag_first: dict[str, int] = {}
        """``check_mag``'s state: ball sensors with a field sample; first stamp (ns) of the others."""
        self.queues: dict[str, deque] = {p: deque() for p in order}
        self.last_pushed: dict[str, Optional[float]] = {p: None for p in order}
        self.latest: dict[str, Optional[SensorLatest]] = {p: None for p in order}
        """each sensor's newest sample (None before its first): ``_records[p]`` once it came."""
        self._records = {p: SensorLatest() for p in order}
        self.seen: dict[str, Optional[float]] = {p: None for p in order}
        """each sensor's last stamp through ``_one`` with a gyroscope (dropouts: ``MAX_GAP``)."""
        self.mag_checks = {p: _MagCheck(settings.mag_learn_time, settings.mag_norm_tol, settings.mag_dip_tol)
                           for p in order}
        self.last_stamp: Optional[float] = None
        self._now = 0.0
        self.log_diagnostics = False
        """True: ``diagnostics_log`` gets (stamp, diagnostics) after every window estimate."""
        self.diagnostics_log: list[tuple[float, list]] = []
        self.holding = settings.startup_hold > 0
        """samples are being held at the start (``Settings.startup_hold``)."""
        self._held: list[tuple[Released, Optional[tuple], float]] = []
        self._first_stamp: Optional[float] = None
        self.hold_note = ''
        """how the start hold ended (for ``wimu process`` notes and the node's log)."""
        self.hold_logged = False
        """the live node has logged ``hold_note``."""
        self.axes_news: list[JointEstimator] = []
        """joints whose axes were refused for a span or estimated since ``axes_lines`` last ran."""
        self.stops: dict[str, tuple[float, float]] = {}
        """child -> (its parent's last stamp, the child's stamp) where a child was first paired
        with its parent's newest sample because no later one came (the parent stopped; said once)."""
        self.stop_news: list[str] = []
        """children of ``stops`` the live node has not said yet (``stop_lines``)."""
        self._stop_seen: dict[str, tuple[float, float]] = {}
        """child -> (parent's last stamp, child's stamp): paired with the parent's newest sample for
        want of a later one, not said yet: a release that could not wait (``max_queue``, a sensor
        that never came) leaves a child's last samples ahead of a parent that has not stopped; said
        (``stops``) once the child is more than ``MAX_GAP`` s past it or the parent's next sample
        comes more than that after its last, dropped when that next sample comes sooner."""
        self._final = False
        """``flush`` is releasing (the end: a child after its parent's last sample is no news)."""

    def root_of(self, p: str) -> str:
        while p in self.parent:
            p = self.parent[p]
        return p

    def offset(self, p: str) -> float:
        """Heading offset of p's 6D frame to the published frame of its root."""
        return self._joint_offset(p, self._now) + self._root_offset(p)

    def _joint_offset(self, p: str, t: float) -> float:
        """The joints' part of ``offset``: their offsets up the chain at stamp t."""
        total = 0.0
        while p in self.parent:
            total += self.joints[p].offset_at(t)
            p = self.parent[p]
        return total

    def _root_offset(self, p: str) -> float:
        """The root's part of ``offset`` (combined: its newest magnetometer heading offset)."""
        if self.mode != 'combined':
            return 0.0
        lat = self.latest[self.root_of(p)]
        return lat.mag_delta if lat is not None else 0.0

    def push(self, prefix: str, stamp: float, quat6: Sequence[float], quat9: Sequence[float],
             vqf_delta: float = 0.0, mag: Optional[Sequence[float]] = None, ok: bool = True,
             payload: Any = None, raw: Optional[tuple] = None) -> list[Released]:
        self.queues[prefix].append((stamp, self.rank[prefix], tuple(quat6), tuple(quat9), float(vqf_delta),
                                    None if mag is None else tuple(mag), ok, payload, raw))
        self.last_pushed[prefix] = stamp
        if self._stop_seen:
            for c in [c for c in self._stop_seen if self.parent[c] == prefix]:
                if stamp - self._stop_seen[c][0] > MAX_GAP:  # back after a gap: it did stop (said)
                    self.stops[c] = self._stop_seen[c]
                    self.stop_news.append(c)
                del self._stop_seen[c]  # (else the parent went on: it did not stop)
        if any(v is None for v in self.last_pushed.values()):
            if len(self.queues[prefix]) > self.s.max_queue:
                return self._release(max(q[-1][0] for q in self.queues.values() if q))
            return []
        limit = min(self.last_pushed.values())
        if max(len(q) for q in self.queues.values()) > self.s.max_queue:
            limit = max(q[-1][0] for q in self.queues.values() if q)
        return self._release(limit)

    def flush(self) -> list[Released]:
        """Everything still queued (end of a recording)."""
        qs = [q[-1][0] for q in self.queues.values() if q]
        self._final = True
        try:
            out = self._release(max(qs)) if qs else []
        finally:
            self._final = False
        if self.holding:
            out = self._hold(end=True)
        for j in self.joints.values():
            j.finish(self.last_stamp)
        return out

    def _release(self, limit: float) -> list[Released]:
        events = []
        for q in self.queues.values():
            while q and q[0][0] <= limit:
                events.append(q.popleft())
        events.sort(key=lambda e: (e[0], e[1]))
        if not self.holding:
            return [self._one(e, events, k) for k, e in enumerate(events)]
        for k, e in enumerate(events):
            r = self._one(e, events, k)
            if self._first_stamp is None:
                self._first_stamp = r.stamp
            # the 6D orientation and the root's part of the offset of this sample, to turn it again
            self._held.append((r, e[2] if r.corrected else None, self._root_offset(r.prefix)))
        return self._hold()

    def _hold(self, end: bool = False) -> list[Released]:
        """Keep released samples while the start hold lasts; once every joint has ``startup``
        good estimates (or ``startup_hold`` s have passed, or the recording ends) give them
        all out, each corrected child turned by the offsets known at that moment at its own
        stamp (``JointEstimator.offset_back``: the estimates so far smoothed about it; axes
        estimated meanwhile reach back to the start, ``JointEstimator._backfill``)."""
        if not self._held:
            return []
        last = self._held[-1][0].stamp
        ready = all(j.established(self.s.startup) for j in self.joints.values())
        timed_out = last - self._hold_from() >= self.s.startup_hold
        if not (ready or timed_out or end):
            return []
        self.holding = False
        self.hold_note = (f'start hold: {len(self._held)} samples ({last - self._first_stamp:.1f} s) held until '
                          + ('the joints\' headings were established' if ready else
                             'the hold ended without every joint established (too little motion?)'
                             if timed_out else 'the end of the recording (no heading established)'))
        released = []
        stamps = np.array([h[0].stamp for h in self._held], dtype=float)
        back: dict[str, list] = {}  # each corrected prefix's joints' offsets up the chain, at every held stamp
        for p in {h[0].prefix for h in self._held if h[1] is not None}:
            total, q = np.zeros(len(stamps)), p
            while q in self.parent:
                total = total + self.joints[q].offset_back(stamps)
                q = self.parent[q]
            back[p] = total.tolist()
        for k, (r, q6, root) in enumerate(self._held):
            if q6 is not None:
                r.quat = turn_z(q6, back[r.prefix][k] + root)
            released.append(r)
        self._held = []
        return released

    def _hold_from(self) -> float:
        """The stamp the start hold's time counts from: the first sample's, or a later one while a
        joint's axes are still to be estimated and it has not moved yet (its axis data starts at
        the first motion; a start posture held longer than the hold was released before the axes,
        in the child's own 6D heading), at most ``REST_HOLD`` s after the first sample."""
        start = self._first_stamp
        for j in self.joints.values():
            if not j.has_axes:
                moved = self._first_stamp + REST_HOLD if j.first_motion is None else j.first_motion
                start = max(start, min(moved, self._first_stamp + REST_HOLD))
        return start

    def _next_of(self, a: str, events: list, k: int) -> Optional[tuple]:
        """Sensor a's next sample after ``events[k]`` in release order: later in ``events`` (this
        release), else the first still queued (None: none has come)."""
        rank = self.rank[a]
        for e in islice(events, k + 1, None):
            if e[1] == rank:
                return e
        q = self.queues[a]
        return q[0] if q else None

    def _parent_at(self, p: str, t: float, par: SensorLatest, events: list, k: int,
                   want_raw: bool) -> tuple[Sequence[float], Optional[tuple]]:
        """The 6D orientation and (with ``want_raw``: the axis data's) (gyro, accel) of child p's
        parent at p's stamp t: slerped (the rates linearly) between its newest sample ``par``
        (stamp ``seen``) and the next one ``nxt`` where these bracket t at most ``MAX_GAP`` s
        apart (sensors at rates or on clocks of their own); its own sample where one has the
        stamp t; else the newest (a parent that stopped: said once, ``stops``; a gap, the end).
        The magnetometer parts stay the newest's. ``events[k]``: p's sample (``_next_of``)."""
        a = self.parent[p]
        t0 = self.seen[a]
        if t <= t0:  # (the parent's own sample at t: stamps alike)
            return par.q6, par.raw
        nxt = self._next_of(a, events, k)
        if nxt is None or not nxt[6] or t > nxt[0] or nxt[0] - t0 > MAX_GAP:
            if nxt is None and not self._final and p not in self.stops:
                self._stop_seen.setdefault(p, (t0, t))
            return par.q6, par.raw
        if t == nxt[0]:
            return nxt[2], par.raw if nxt[8] is None else nxt[8]
        f = (t - t0) / (nxt[0] - t0)
        raw = par.raw if not want_raw or nxt[8] is None else tuple(
            [u + f * (v - u) for u, v in zip(x, y)] for x, y in zip(par.raw, nxt[8]))
        return slerp(par.q6, nxt[2], f), raw

    def _one(self, e: tuple, events: Sequence[tuple] = (), k: int = 0) -> Released:
        """One sample through the chain, ``events[k]`` of a release in release order."""
        stamp, _, q6, q9, vd, mag, ok, payload, raw = e
        p = self.prefixes[e[1]]
        self.last_stamp = self._now = stamp
        for j in self.joints.values():  # the latest sample of a sensor had no gyroscope: ERROR
            if p in (j.spec.parent, j.spec.child) and (not ok or j.no_gyro == (p or '/')):
                j.no_gyro = '' if ok else (p or '/')
        if not ok:
            return Released(p, stamp, q9, False, payload, False)
        last, self.seen[p] = self.seen[p], stamp
        if last is not None and stamp - last > MAX_GAP:  # a dropout of p: its joints start again
            for j in self.joints.values():
                if p in (j.spec.parent, j.spec.child):
                    j.restart(last, stamp)
        check = self.mag_checks[p]
        clean = (self.mode == 'combined' or p in self.mag_prefixes) and check.clean(stamp, q6, mag)
        s = self.s
        loose = check.dev is not None and check.dev[0] <= s.ball_norm_tol and check.dev[1] <= s.ball_dip_tol
        own = mag if clean and self.mode == 'combined' else None
        self.latest[p] = self._records[p].set(q6, clean, vd, raw, check.last, loose, own)
        if p not in self.parent:
            return Released(p, stamp, q9 if self.mode == 'combined' else q6, False, payload)
        par = self.latest[self.parent[p]]
        if p in self._stop_seen and stamp - self.seen[self.parent[p]] > MAX_GAP:  # the parent stopped: said
            self.stops[p] = self._stop_seen.pop(p)
            self.stop_news.append(p)
        if par is not None and stamp - self.seen[self.parent[p]] <= MAX_GAP:  # no pair with a parent gone
            want_raw = raw is not None and par.raw is not None and not self.joints[p].has_axes
            q_a, raw_a = self._parent_at(p, stamp, par, events, k, want_raw)
            ok = (loose and par.loose) if self.joints[p].spec.kind == 'ball' else (clean and par.clean)
            md = wrap(vd - par.mag_delta) if (ok and self._fields_agree(check.last, par.field)) else None
            j = self.joints[p]
            rw = None if not want_raw else AxisRow(  # (only while collecting)
                stamp, raw_a[0], raw[0], raw_a[1], raw[1], q_a, q6,
                # both fields where clean and alike (a still parent's axis choice, ``_still_parent_axes``)
                None if md is None or par.mag is None or own is None else (par.mag, own),
                _skipped(raw_a), _skipped(raw))
            n_est, n_ref, had = len(j.estimates), j.refusals.count, j.axis_a is not None
            j.add(stamp, q_a, q6, md, rw)
            if j.refusals.count != n_ref or (not had and j.axis_a is not None):
                self.axes_news.append(j)  # (the live node says it: ``axes_lines``)
            if self.log_diagnostics and (len(j.estimates) != n_est or j.refusals.count != n_ref):
                self.diagnostics_log.append((stamp, diagnostics(self)))
        return Released(p, stamp, turn_z(q6, self.offset(p)), True, payload)

    def push_ordered(self, rows: OrderedRows, bulk: bool = True) -> list:
        """``push`` of every row of ``rows`` in their order (``OrderedRows``: rows of
        ``wimu process`` batches sorted by stamp and rank, payload (batch, row)), in bulk
        where that gives the same: what ``push`` row by row would release, as ``Released``
        (row by row) or ``ReleasedBlock`` items (in bulk), in the same order per prefix,
        and the same state after. In bulk: magnetometer-free hinge and elbow joints with
        their axes, no start hold, every row with a gyroscope, each sensor's stamps not
        going back and no sensor ``max_queue`` ahead (``_bulk_plan``); else (and with ``bulk``
        False) row by row."""
        out: list = []
        start = 0
        if bulk and any(v is None for v in self.last_pushed.values()):
            # row by row until every sensor has pushed one (then the bulk form may take over)
            firsts = [np.flatnonzero(rows.rank == r)[:1] for r, p in enumerate(self.prefixes)
                      if self.last_pushed[p] is None]
            start = len(rows) if any(not len(f) for f in firsts) else max(int(f[0]) for f in firsts) + 1
        plan = None
        for k in range(len(rows)):
            if k == start and bulk:
                plan = self._bulk_plan(rows.take(np.arange(start, len(rows))))
                if plan is not None:
                    return out + self._push_bulk(*plan)
            p = self.prefixes[int(rows.rank[k])]
            out += self.push(p, *_row_args(rows.srcs[rows.seg[k]], int(rows.row[k]), float(rows.stamp[k])))
        return out

    def _bulk_plan(self, rows: OrderedRows) -> Optional[tuple]:
        """(the rows queued before and these, in release order, and how many of them ``push``
        would release now), or None where the bulk form would not give what ``push`` gives."""
        if (self.mode != 'magfree' or self.mag_prefixes or self.holding or not len(rows)
                or any(v is None for v in self.last_pushed.values())
                or any(not j.has_axes or j.no_gyro or j._axes_job is not None or j._quick
                       for j in self.joints.values())  # (_quick: a restart's short first window, row by row)
                or any(len(q) > self.s.max_queue for q in self.queues.values())
                or min(self.s.window, self.s.hinge_window) < 0.5 / self.s.data_rate):
            return None  # (a window that short: ``add``'s clock check could fire on pairs not taken)
        queued = [e for q in self.queues.values() for e in q]
        if any(not (isinstance(e[7], tuple) and len(e[7]) == 2 and isinstance(e[7][0], dict)) or not e[6]
               for e in queued):
            return None
        before = OrderedRows.from_queue(queued)
        both = before.then(rows).sorted()
        ok = ~np.asarray(both.column('fallback'), dtype=bool)
        if not ok.all():
            return None
        # a dropout (a step of more than MAX_GAP in a sensor's stamps, a child past its parent's
        # last stamp by more) restarts joints (``_one``): row by row
        end = {}
        for r, p in enumerate(self.prefixes):
            if self.seen[p] is None:
                return None
            seq = np.concatenate([[self.seen[p]], both.stamp[both.rank == r]])
            if np.any(np.diff(seq) > MAX_GAP):
                return None
            end[p] = seq[-1]
        if any(end[c] - end[j.spec.parent] > MAX_GAP for c, j in self.joints.items()):
            return None
        lp0 = np.array([self.last_pushed[p] for p in self.prefixes], dtype=float)
        limit = float(lp0.min())
        if len(before) and (before.stamp.min() <= limit):
            return None  # what the last release left is above its limit (queued in order)
        n_q = np.array([len(self.queues[p]) for p in self.prefixes])
        # each sensor's stamps in push order must not go back (then the release order is the push order)
        last = lp0.copy()
        new_last = np.empty((len(self.prefixes), len(rows)))
        for r in range(len(self.prefixes)):
            own = rows.rank == r
            st = rows.stamp[own]
            if len(st) and (st[0] <= last[r] or np.any(np.diff(st) <= 0)):
                return None  # back or a repeated stamp: row by row
            # this sensor's last pushed stamp after each push
            idx = np.cumsum(own) - 1
            new_last[r] = np.where(idx >= 0, st[np.maximum(idx, 0)] if len(st) else last[r], last[r])
        lim = new_last.min(axis=0)  # the release limit after each push
        lim_prev = np.concatenate([[limit], lim[:-1]])
        for r in range(len(self.prefixes)):
            own = np.flatnonzero(rows.rank == r)
            if not len(own):
                continue
            mine = np.concatenate([before.stamp[before.rank == r], rows.stamp[own]])
            fed = n_q[r] + np.arange(1, len(own) + 1)
            released = np.minimum(np.searchsorted(mine, lim_prev[own], 'right'), fed - 1)
            if np.any(fed - released > self.s.max_queue):
                return None
        n_out = int(np.searchsorted(both.stamp, lim[-1], 'right'))
        return both, n_out, new_last[:, -1]

    def _push_bulk(self, both: OrderedRows, n_out: int, last: np.ndarray) -> list:
        """The bulk form of ``push`` (``push_ordered``): the first ``n_out`` rows of ``both``
        through ``_one`` in bulk (the joints' ``add`` only at the pairs they take, each child's
        turn from the offsets of that moment), the others queued."""
        for p, st in zip(self.prefixes, last.tolist()):
            self.last_pushed[p] = st
            self.queues[p].clear()
        for c in [c for c in self._stop_seen if np.any(both.rank == self.rank[self.parent[c]])]:
            del self._stop_seen[c]  # (as ``push``: the parent went on)
        rest = both.take(np.arange(n_out, len(both)))
        for k in range(len(rest)):
            p = self.prefixes[int(rest.rank[k])]
            e = _row_args(rest.srcs[rest.seg[k]], int(rest.row[k]), float(rest.stamp[k]))
            stamp, q6, q9, vd, mag, ok, payload, raw = e
            self.queues[p].append((stamp, self.rank[p], tuple(q6), tuple(q9), float(vd),
                                   None if mag is None else tuple(mag), ok, payload, raw))
        if n_out == 0:
            return []
        rows = both.take(np.arange(n_out))
        q6_all = both.column('quat6d')  # (the rows queued too: a parent's next sample may be among them)
        q6 = q6_all[:n_out]
        stamps = rows.stamp
        pos = {r: np.flatnonzero(rows.rank == r) for r in range(len(self.prefixes))}
        # each joint's adds (the pairs it takes) at once, then the window estimates of all joints
        # in stamp order (the diagnostics after each show every joint's state); each joint's
        # state after each estimate (an add without one changes none of it)
        snaps: dict[str, list] = {}
        events = []
        for c, j in self.joints.items():
            snaps[c] = [(-1, j.n_good, j.delta, j.rate, j.t_ref)]
            a = j.spec.parent
            rc, ra = pos[self.rank[c]], pos[self.rank[a]]
            # the newest parent row before each child row (-1: the one before these rows)
            par = np.searchsorted(ra, rc, 'left') - 1
            have = (par >= 0) | (self.latest[a] is not None)
            rc, par = rc[have], par[have]
            taken = j._takes(stamps[rc].tolist())
            rc, par = rc[taken], par[taken]
            q_a = q6[ra[np.maximum(par, 0)]] if len(ra) else np.zeros((len(rc), 4))
            if np.any(par < 0):
                q_a[par < 0] = self.latest[a].q6
            t0 = np.where(par >= 0, stamps[ra[np.maximum(par, 0)]] if len(ra) else 0.0, self.seen[a])
            self._parents_at_rows(q_a, stamps[rc], t0, rc, np.flatnonzero(both.rank == self.rank[a]), both.stamp,
                                  q6_all)
            events += [(int(rc[k]), c, w) for k, w in j._add_bulk(stamps[rc], q_a, q6[rc])]
        events.sort(key=itemgetter(0))
        for at, c, w in events:
            j = self.joints[c]
            self.last_stamp = self._now = float(stamps[at])
            j._estimate(self._now, w)
            if self.log_diagnostics:
                self.diagnostics_log.append((self._now, diagnostics(self)))
            snaps[c].append((at, j.n_good, j.delta, j.rate, j.t_ref))
        self.last_stamp = self._now = float(stamps[-1])
        vd = rows.column('mag_delta')
        for r, ix in pos.items():
            if len(ix):
                p, k = self.prefixes[r], int(ix[-1])
                e = _row_args(rows.srcs[rows.seg[k]], int(rows.row[k]), float(stamps[k]))
                check = self.mag_checks[p]
                loose = check.dev is not None and check.dev[0] <= self.s.ball_norm_tol \
                    and check.dev[1] <= self.s.ball_dip_tol
                self.latest[p] = self._records[p].set(tuple(e[1]), False, float(vd[k]), e[7], check.last, loose, None)
                self.seen[p] = float(stamps[k])
        quat = q6.copy()
        for c in self.joints:
            ix = pos[self.rank[c]]
            if not len(ix):
                continue
            t = stamps[ix]
            total = np.zeros(len(ix))
            p = c
            while p in self.parent:
                total = total + self._offsets_at(self.joints[p], snaps[p], ix, t)
                p = self.parent[p]
            quat[ix] = turn_z_rows(q6[ix], total + 0.0)
        return rows.blocks(self.prefixes, quat, np.ones(len(rows), bool))

    @staticmethod
    def _parents_at_rows(q_a: np.ndarray, t: np.ndarray, t0: np.ndarray, rc: np.ndarray, pa: np.ndarray,
                         st: np.ndarray, q6: np.ndarray) -> None:
        """``_parent_at`` in bulk: q_a (the parent's newest samples, stamps t0, for the child rows
        at positions rc of the bulk rows, stamps t) moved onto the children's stamps in place;
        pa: the parent's positions, st, q6: every row's stamp and 6D quaternion."""
        nx = np.searchsorted(pa, rc, 'right')  # the parent's next row after each child row
        has = nx < len(pa)
        t1 = np.where(has, st[pa[np.minimum(nx, len(pa) - 1)]] if len(pa) else 0.0, np.inf)
        use = has & (t0 < t) & (t <= t1) & (t1 - t0 <= MAX_GAP)
        if not np.any(use):
            return
        at = use & (t == t1)
        q_a[at] = q6[pa[nx[at]]]
        mid = use & ~at
        if np.any(mid):
            q_a[mid] = slerp_rows(q_a[mid], q6[pa[nx[mid]]], (t[mid] - t0[mid]) / (t1[mid] - t0[mid]))

    def _offsets_at(self, j: JointEstimator, snaps: list, ix: np.ndarray, t: np.ndarray) -> np.ndarray:
        """``j.offset_at(t)`` at rows ``ix`` (positions), from j's state after its last add at or
        before each row (``snaps``: (position, n_good, delta, rate, t_ref), the first the state before)."""
        at = np.array([s[0] for s in snaps])
        k = np.searchsorted(at, ix, 'right') - 1
        n_good, delta, rate, t_ref = (np.array([s[m] for s in snaps])[k] for m in range(1, 5))
        dt = np.maximum(0.0, np.minimum(t - t_ref, j.s.max_extrapolate))
        return np.where(n_good == 0, delta, _wrap(delta + rate * dt))

    def _fields_agree(self, a: Optional[tuple], b: Optional[tuple]) -> bool:
        """Two sensors' (norm, dip) close enough to be the same (Earth) field."""
        if a is None or b is None:
            return False
        return (abs(a[0] / b[0] - 1.0) <= self.s.mag_pair_norm_tol
                and abs(a[1] - b[1]) <= self.s.mag_pair_dip_tol)

    def statuses(self) -> list[Status]:
        return [j.status for j in self.joints.values()]


def smooth_offsets(t_est: np.ndarray, delta: np.ndarray, conf: np.ndarray, t: np.ndarray,
                   span: float, min_confidence: float) -> np.ndarray:
    """Offline: offsets at times ``t`` from window estimates (t_est, delta, conf) over the
    whole recording: at each good estimate a straight line fitted (weighted by confidence)
    to the good estimates within +-span of it, both sides (drift and ends without lag),
    then linearly interpolated (unwrapped) to ``t``; 0 with no good estimate."""
    t_est, delta, conf = (np.asarray(x, float) for x in (t_est, delta, conf))
    good = conf >= min_confidence
    if not np.any(good):
        return np.zeros(len(t))
    te, de, ce = t_est[good], np.unwrap(delta[good]), conf[good]
    lo, hi = np.searchsorted(te, te - span, 'left'), np.searchsorted(te, te + span, 'right')
    sm = np.empty(len(te))
    for i in range(len(te)):
        x, y, w = te[lo[i]:hi[i]] - te[i], de[lo[i]:hi[i]], ce[lo[i]:hi[i]]
        xm = float(w @ x) / float(w.sum())
        var = float(w @ ((x - xm) ** 2))
        slope = float(w @ ((x - xm) * y)) / var if var > 0 else 0.0
        sm[i] = float(w @ y) / float(w.sum()) - slope * xm
    return _wrap(np.interp(np.asarray(t, float), te, sm))


def _combined_smooth(j: JointEstimator, est: np.ndarray, t: np.ndarray, span: float,
                     settings: Settings) -> np.ndarray:
    """Offline combined offsets of a hinge or elbow at times t: the constraint's own good
    estimates smoothed (``smooth_offsets``) wherever one is within ``fit_span`` s (a shorter
    blind spell is bridged from both sides), elsewhere the clean magnetometers' offsets of its
    pairs (``JointEstimator.mag_pairs``, VQF's offline 9D deltas), as the causal combined mode
    uses them where the constraint has not seen the heading for ``fit_span`` s or never has
    (axes not known); no clean field either: the constraint's bridge (0 with none)."""
    src = np.array(j.sources + [''] * (len(est) - len(j.sources)))
    own = (src == 'constraint') & (est[:, 2] >= settings.min_confidence)
    out = smooth_offsets(est[own, 0], est[own, 1], est[own, 2], t, span, settings.min_confidence)
    if not j.mag_pairs:
        return out
    tm, dm = (np.array(x, dtype=float) for x in zip(*j.mag_pairs))
    mag = _wrap(np.interp(t, tm, np.unwrap(dm)))
    te = est[own, 0]
    if not len(te):
        return mag
    i = np.searchsorted(te, t)
    near = np.minimum(np.abs(t - te[np.clip(i - 1, 0, len(te) - 1)]), np.abs(t - te[np.clip(i, 0, len(te) - 1)]))
    return np.where(near <= settings.fit_span, out, mag)


def offline_orientation(c: dict, vqf_params: dict, gyro_sampling: str = 'interval',
                        use_mag: bool = False) -> None:
    """Replace ``quat6d`` (and with ``use_mag`` ``quat`` and ``mag_delta``) of one sensor's
    whole recording ``c`` (batch arrays incl. ``gyro``, ``accel``, ``mag``, ``dt``) by VQF's
    offline forward-backward estimate (``vqf.offlineVQF``), on the rows with a usable gyro,
    with the rates as ``FusedMethod`` gives them (dt / sample time; ``instant``: the mean
    of each sample and the previous usable one)."""
    import vqf

    use = ~np.asarray(c['fallback'], dtype=bool)
    if not np.any(use):
        return
    dts = np.asarray(c['dt'], float)[use]
    ts = float(dts[dts > 0][0]) if np.any(dts > 0) else 0.01
    g = np.asarray(c['gyro'], float)[use]
    if gyro_sampling == 'instant':
        g = 0.5 * (np.concatenate([g[:1], g[:-1]]) + g)
    g = np.ascontiguousarray(g * (dts / ts)[:, None])
    acc = np.asarray(c['accel'], float)[use]
    ok = np.all(np.isfinite(acc), axis=1)
    if c.get('accel_skipped') is not None:  # clipped (core.saturation): not for the tilt, as causal
        ok &= ~np.asarray(c['accel_skipped'], bool)[use]
    acc = np.ascontiguousarray(np.where(ok[:, None], acc, 0.0))
    mag = None
    if use_mag and c.get('mag') is not None:
        m = np.asarray(c['mag'], float)[use]
        mag = np.ascontiguousarray(np.where(np.all(np.isfinite(m), axis=1)[:, None], m, 0.0))
    res = vqf.offlineVQF(g, acc, mag, ts, dict(vqf_params))
    q6 = np.array(c['quat6d'], dtype=float)
    q6[use] = res['quat6D'][:, [1, 2, 3, 0]]
    c['quat6d'] = q6
    if mag is not None:
        q9, md = np.array(c['quat'], dtype=float), np.array(c['mag_delta'], dtype=float)
        q9[use], md[use] = res['quat9D'][:, [1, 2, 3, 0]], res['delta']
        c['quat'], c['mag_delta'] = q9, md


def check_gyro(corrector: ChainCorrector, prefix: str, res: dict, option: str = '--constraint') -> None:
    """ConstraintError when a batch of ``prefix`` has no gyroscope sample at all."""
    gyro = res.get('gyro')
    if len(res['stamp']) and gyro is not None and not np.any(np.all(np.isfinite(gyro), axis=1)):
        joint = next((j.spec for j in corrector.joints.values() if prefix in (j.spec.parent, j.spec.child)), None)
        raise ConstraintError(f'{option} {joint.text if joint else prefix!r}: sensor {prefix or "/"} has no '
                              'gyroscope (imu/data_raw angular_velocity_covariance[0] = -1)')


MAG_GRACE_S = 10.0
"""s: a ball joint's sensor without a magnetometer sample for this long from its first is refused."""


def check_mag(corrector: ChainCorrector, prefix: str, res: dict, option: str = '--constraint') -> None:
    """ConstraintError when a ``ball`` joint's sensor has had no magnetometer sample at all for
    ``MAG_GRACE_S`` s of its stamps (a field topic may start a little late)."""
    if prefix not in corrector.mag_prefixes or not len(res['stamp']) or prefix in corrector.mag_seen:
        return
    mag = res.get('mag')
    if mag is not None and np.any(np.all(np.isfinite(np.asarray(mag, float)), axis=1)):
        corrector.mag_seen.add(prefix)
        return
    t0 = corrector.mag_first.setdefault(prefix, int(res['stamp'][0]))
    if (int(res['stamp'][-1]) - t0) * 1e-9 >= MAG_GRACE_S:
        joint = next(j.spec for j in corrector.joints.values()
                     if j.spec.kind == 'ball' and prefix in (j.spec.parent, j.spec.child))
        raise ConstraintError(f'{option} {joint.text!r}: sensor {prefix or "/"} has no magnetometer '
                              f'(no imu/mag sample in {MAG_GRACE_S:.0f} s), which a ball joint needs '
                              'for its heading')


def _rows(res: dict) -> list[tuple]:
    """``ChainCorrector.push`` arguments after the prefix, one tuple per row of a batch
    (``FusedMethod.batch`` arrays plus ``stamp`` (ns), ``gyro``, ``accel`` and ``mag``);
    the payload of each is (res, row)."""
    n = len(res['stamp'])
    stamps = (np.asarray(res['stamp'], dtype=np.int64) * 1e-9).tolist()
    q6, q9 = np.asarray(res['quat6d']).tolist(), np.asarray(res['quat']).tolist()
    md = np.asarray(res['mag_delta']).tolist()
    fb = np.asarray(res['fallback']).tolist()
    mag = res.get('mag')
    mags = [None] * n if mag is None else [m if all(map(math.isfinite, m)) else None
                                           for m in np.asarray(mag).tolist()]
    gyro, acc, skip = res.get('gyro'), res.get('accel'), res.get('accel_skipped')
    raws = [None] * n if gyro is None or acc is None else list(zip(np.asarray(gyro).tolist(),
                                                                  np.asarray(acc).tolist())) if skip is None else \
        [raw_row(g, a, s) for g, a, s in zip(np.asarray(gyro).tolist(), np.asarray(acc).tolist(),
                                             np.asarray(skip, bool).tolist())]
    return [(stamps[k], q6[k], q9[k], md[k], mags[k], not fb[k], (res, k), raws[k]) for k in range(n)]


def _row_args(res: dict, k: int, stamp: float) -> tuple:
    """``_rows(res)[k]`` of one row (``stamp``: its stamp in s, ``res['stamp'][k] * 1e-9``)."""
    fb = bool(np.asarray(res['fallback'])[k])
    mag = res.get('mag')
    m = None if mag is None else np.asarray(mag)[k].tolist()
    gyro, acc, skip = res.get('gyro'), res.get('accel'), res.get('accel_skipped')
    raw = None if gyro is None or acc is None else raw_row(np.asarray(gyro)[k].tolist(), np.asarray(acc)[k].tolist(),
                                                           None if skip is None else bool(np.asarray(skip)[k]))
    return (stamp, np.asarray(res['quat6d'])[k].tolist(), np.asarray(res['quat'])[k].tolist(),
            float(np.asarray(res['mag_delta'])[k]), m if m is None or all(map(math.isfinite, m)) else None,
            not fb, (res, k), raw)


def stamps_s(res: dict) -> np.ndarray:
    """A batch's stamps in s, as ``ChainCorrector.push`` gets them (``_rows``)."""
    return np.asarray(res['stamp'], dtype=np.int64) * 1e-9


@dataclass
class OrderedRows:
    """Rows of sensor batches (``FusedMethod.batch`` dicts with ``stamp``), in push order:
    each row's prefix rank, stamp (s), batch (``srcs[seg]``) and row number in it."""

    rank: np.ndarray
    stamp: np.ndarray
    srcs: list
    seg: np.ndarray
    row: np.ndarray

    def __len__(self) -> int:
        return len(self.rank)

    @classmethod
    def from_queue(cls, events: Sequence[tuple]) -> OrderedRows:
        """``ChainCorrector.queues`` events whose payload is (batch, row)."""
        srcs: list = []
        seen: dict[int, int] = {}
        seg = []
        for e in events:
            res = e[7][0]
            if id(res) not in seen:
                seen[id(res)] = len(srcs)
                srcs.append(res)
            seg.append(seen[id(res)])
        return cls(np.array([e[1] for e in events], dtype=np.intp), np.array([e[0] for e in events], dtype=float),
                   srcs, np.array(seg, dtype=np.intp), np.array([e[7][1] for e in events], dtype=np.intp))

    def then(self, other: OrderedRows) -> OrderedRows:
        return OrderedRows(np.concatenate([self.rank, other.rank]), np.concatenate([self.stamp, other.stamp]),
                           self.srcs + other.srcs, np.concatenate([self.seg, other.seg + len(self.srcs)]),
                           np.concatenate([self.row, other.row]))

    def take(self, ix: np.ndarray) -> OrderedRows:
        return OrderedRows(self.rank[ix], self.stamp[ix], self.srcs, self.seg[ix], self.row[ix])

    def sorted(self) -> OrderedRows:
        """In (stamp, rank) order, ties in this order (the order ``ChainCorrector`` releases them)."""
        return self.take(np.lexsort((self.rank, self.stamp)))

    def column(self, key: str) -> np.ndarray:
        """``srcs[seg][key][row]`` of every row."""
        first = np.asarray(self.srcs[0][key]) if self.srcs else np.zeros(0)
        out = np.empty((len(self),) + first.shape[1:], dtype=first.dtype)
        for s in np.unique(self.seg).tolist():
            sel = self.seg == s
            out[sel] = np.asarray(self.srcs[s][key])[self.row[sel]]
        return out

    def blocks(self, prefixes: Sequence[str], quat: np.ndarray, valid: np.ndarray) -> list[ReleasedBlock]:
        """The rows as ``ReleasedBlock`` items with these orientations: per prefix, runs of one batch."""
        out = []
        for r, p in enumerate(prefixes):
            ix = np.flatnonzero(self.rank == r)
            if not len(ix):
                continue
            seg = self.seg[ix]
            cut = np.flatnonzero(seg[1:] != seg[:-1]) + 1
            for part in np.split(ix, cut):
                out.append(ReleasedBlock(p, self.srcs[self.seg[part[0]]], self.row[part], quat[part], valid[part]))
        return out


@dataclass
class ReleasedBlock:
    """Samples out of the corrector in bulk (``ChainCorrector.push_ordered``): rows ``rows`` of
    one batch ``res`` of ``prefix``, in stamp order, with their orientations."""

    prefix: str
    res: dict
    rows: np.ndarray
    quat: np.ndarray
    valid: np.ndarray


def push_rows(corrector: ChainCorrector, prefix: str, res: dict, option: str = '--constraint') -> list[Released]:
    """Feed one sensor's batch into ``corrector`` row by row (the node's per-sample calls).
    A sensor with no gyroscope sample at all is refused (ConstraintError naming the option)."""
    check_gyro(corrector, prefix, res, option)
    check_mag(corrector, prefix, res, option)
    out: list[Released] = []
    for args in _rows(res):
        out += corrector.push(prefix, *args)
    return out


_RECOMPUTED = frozenset(('quat', 'valid', 'pitch', 'yaw', 'roll'))
"""The keys ``released_rows`` writes anew (the released orientation and its angles)."""


def released_rows(released: Sequence) -> dict[str, dict]:
    """Released samples (``Released`` or ``ReleasedBlock`` items) grouped per prefix as
    batch-style dicts: every key of the payloads' result dicts sliced to the released rows,
    ``quat`` the released orientation, pitch/yaw/roll recomputed from it."""
    from . import frames

    groups: dict[str, list[ReleasedBlock]] = {}
    for r in released:
        blocks = groups.setdefault(r.prefix, [])
        if isinstance(r, ReleasedBlock):
            blocks.append(r)
        elif blocks and blocks[-1].res is r.payload[0] and isinstance(blocks[-1].quat, list):
            blocks[-1].rows.append(r.payload[1])
            blocks[-1].quat.append(r.quat)
            blocks[-1].valid.append(r.valid)
        else:  # a run of one batch's rows, in lists until the end
            blocks.append(ReleasedBlock(r.prefix, r.payload[0], [r.payload[1]], [r.quat], [r.valid]))
    out: dict[str, dict] = {}
    for p, blocks in groups.items():
        for b in blocks:
            if isinstance(b.quat, list):
                b.rows = np.asarray(b.rows, dtype=np.intp)
                b.quat = np.array(b.quat, dtype=float)
                b.valid = np.array(b.valid, dtype=bool)
        first = blocks[0].res
        # each block's rows as a slice where they are a run of its batch (a view, not a copy)
        sel = [slice(int(b.rows[0]), int(b.rows[-1]) + 1) if len(b.rows) and b.rows[-1] - b.rows[0] == len(b.rows) - 1
               and np.all(np.diff(b.rows) == 1) else b.rows for b in blocks]
        d: dict = {}
        for key, val in first.items():
            if key in _RECOMPUTED:
                d[key] = None  # (in its place among the keys)
            elif isinstance(val, np.ndarray) and val.ndim >= 1:  # the rows, a batch at a time
                d[key] = np.concatenate([b.res[key][k] for b, k in zip(blocks, sel)])
            elif isinstance(val, list):
                d[key] = [b.res[key][k] for b in blocks for k in b.rows.tolist()]
        d['quat'] = np.concatenate([b.quat for b in blocks])
        d['valid'] = np.concatenate([b.valid for b in blocks])
        pitch, yaw, roll = frames.angles_from_rotation(frames.quat_to_matrix(d['quat']))
        d['pitch'], d['yaw'], d['roll'] = pitch, yaw, roll
        out[p] = d
    return out


class OfflineConstraints:
    """The constraint stage of ``wimu process``: per-sensor batches in, corrected batches out.

    Causal (default): the live node's ``ChainCorrector`` fed the rows in the order the node
    gets them (``ChainCorrector.push_ordered``: in bulk where that is the same as row by
    row), so the output equals the node's. ``smooth``: every batch is kept to the end; with ``vqf`` each
    sensor's orientation is recomputed by VQF's offline forward-backward filter
    (``offline_orientation``), the window estimates of the whole recording are then
    smoothed (``smooth_offsets``, both directions) and applied to each child sample."""

    def __init__(self, texts: Sequence[str], prefixes: Sequence[str], mode: str = 'magfree',
                 rate_hz: float = 100.0, smooth: bool = False, settings: Settings = Settings(),
                 option: str = '--constraint', vqf: Optional[tuple[dict, str]] = None,
                 bulk: bool = True) -> None:
        self.option = option
        self.bulk = bulk
        """True: the causal rows through ``ChainCorrector.push_ordered`` (in bulk where that gives
        the same as row by row); False: ``push`` row by row (the live node's calls)."""
        self.vqf = vqf
        """(VQF parameters, gyro_sampling) of the sensors' fused method: with ``smooth`` the
        chain's orientations are recomputed by VQF's offline (forward-backward) filter."""
        self.specs = check_specs([parse_spec(t, option) for t in texts], prefixes, option)
        if mode not in MODES:
            raise ConstraintError(f'--constraint-mode {mode!r}: allowed {", ".join(MODES)}')
        if smooth:  # the smoothed offsets reach back to the start: nothing to hold
            settings = dataclasses.replace(settings, startup_hold=0.0)
        self.mode, self.rate_hz, self.smooth, self.settings = mode, rate_hz, smooth, settings
        self.corrector = ChainCorrector(self.specs, settings, mode, rate_hz)
        self.corrector.log_diagnostics = True
        if smooth and mode == 'combined':
            for j in self.corrector.joints.values():
                if j.spec.kind in AXIS_KINDS:
                    j.mag_pairs = []
        self.prefixes = set(self.corrector.prefixes)
        self._kept: dict[str, list[dict]] = {p: [] for p in self.corrector.prefixes}
        self._queued: dict[str, deque] = {p: deque() for p in self.corrector.prefixes}
        self.first_stamp: Optional[float] = None

    def feed(self, prefix: str, res: dict) -> dict[str, dict]:
        if len(res['stamp']) and self.first_stamp is None:
            self.first_stamp = float(res['stamp'][0]) * 1e-9
        check_gyro(self.corrector, prefix, res, self.option)
        check_mag(self.corrector, prefix, res, self.option)
        if self.smooth:
            self._kept[prefix].append(res)
            return {}
        if len(res['stamp']):
            self._queued[prefix].append([res, stamps_s(res), 0])
        if any(not q for q in self._queued.values()):
            return {}
        return released_rows(self._push_until(min(float(q[-1][1][-1]) for q in self._queued.values())))

    def _push_until(self, limit: float) -> list:
        """The queued rows up to ``limit`` into the corrector in stamp order, as a live node
        receives them (batches come a chunk per sensor at a time; fed one sensor after the
        other, the first would run ahead of the second by more than ``max_queue``): of each
        sensor the rows from the first on while their stamps are at most ``limit``, all
        sorted by (stamp, rank), ties in queue order; ``ChainCorrector.push_ordered``
        (``bulk`` False: ``push`` row by row)."""
        rank, stamp, srcs, seg, row = [], [], [], [], []
        for p, q in self._queued.items():
            r = self.corrector.rank[p]
            while q:
                res, st, start = q[0]
                above = np.flatnonzero(st[start:] > limit)
                end = start + int(above[0]) if len(above) else len(st)
                if end > start:
                    srcs.append(res)
                    rank.append(np.full(end - start, r, dtype=np.intp))
                    stamp.append(st[start:end])
                    seg.append(np.full(end - start, len(srcs) - 1, dtype=np.intp))
                    row.append(np.arange(start, end, dtype=np.intp))
                if end < len(st):
                    q[0][2] = end
                    break
                q.popleft()
        if not srcs:
            return []
        rows = OrderedRows(*(np.concatenate(x) for x in (rank, stamp)), srcs,
                           *(np.concatenate(x) for x in (seg, row))).sorted()
        return self.corrector.push_ordered(rows, self.bulk)

    def finish(self) -> dict[str, dict]:
        if not self.smooth:
            return released_rows(self._push_until(math.inf) + self.corrector.flush())
        return released_rows(self._smoothed())

    def _smoothed(self) -> list[Released]:
        cc = self.corrector
        cat: dict[str, dict] = {}
        for p, batches in self._kept.items():
            if not batches:
                continue
            keys = [k for k in ('stamp', 'quat6d', 'quat', 'mag_delta', 'fallback', 'gyro', 'accel', 'mag', 'dt',
                                'accel_skipped')
                    if all(b.get(k) is not None for b in batches)]
            cat[p] = {k: np.concatenate([np.asarray(b[k]) for b in batches]) for k in keys}
            cat[p]['src'] = [(b, k) for b in batches for k in range(len(b['stamp']))]
            if self.vqf is not None and {'gyro', 'accel', 'dt'} <= set(keys):
                offline_orientation(cat[p], *self.vqf, use_mag=self.mode == 'combined' or p in cc.mag_prefixes)
        rows = sorted((int(st), cc.rank[p], p, i) for p, c in cat.items()
                      for i, st in enumerate(c['stamp'].tolist()))
        for st, _, p, i in rows:  # the causal pass, for the window estimates
            c = cat[p]
            mag = c['mag'][i] if 'mag' in c else None
            cc.push(p, st * 1e-9, c['quat6d'][i].tolist(), c['quat'][i].tolist(), float(c['mag_delta'][i]),
                    None if mag is None or not np.all(np.isfinite(mag)) else mag.tolist(),
                    not bool(c['fallback'][i]), None,
                    raw_row(c['gyro'][i].tolist(), c['accel'][i].tolist(),
                            bool(c['accel_skipped'][i]) if 'accel_skipped' in c else None) if 'gyro' in c else None)
        cc.flush()
        order = {p: np.array([r[3] for r in rows if r[2] == p], dtype=int) for p in cat}
        span = 0.5 * self.settings.fit_span

        def joint_offset(p: str, t: np.ndarray) -> np.ndarray:
            if p not in cc.parent:
                if self.mode != 'combined' or p not in cat:
                    return np.zeros(len(t))
                o = order[p]
                return _wrap(np.interp(t, cat[p]['stamp'][o] * 1e-9, np.unwrap(cat[p]['mag_delta'][o])))
            j = cc.joints[p]
            est = np.array(j.estimates).reshape(-1, 3)
            if j.mag_pairs is None:
                own = smooth_offsets(est[:, 0], est[:, 1], est[:, 2], t, span, self.settings.min_confidence)
            else:
                own = _combined_smooth(j, est, t, span, self.settings)
            return own + joint_offset(cc.parent[p], t)

        out: list[Released] = []
        for p, c in cat.items():
            o = order[p]
            t = c['stamp'][o] * 1e-9
            q6, q9, fb = c['quat6d'][o], c['quat'][o], c['fallback'][o].astype(bool)
            if p in cc.parent:
                q = turn_z_rows(q6, joint_offset(p, t))
            else:
                q = q9 if self.mode == 'combined' else q6
            q = np.where(fb[:, None], q9, q)
            out += [Released(p, float(t[j]), tuple(q[j]), p in cc.parent and not fb[j], c['src'][o[j]], not fb[j])
                    for j in range(len(t))]
        return out

    def take_diagnostics(self) -> list[tuple[float, list]]:
        """(stamp s, [JointDiagnostic]) after each window estimate since the last call: what the
        live node's /diagnostics shows, for the output bag."""
        out, self.corrector.diagnostics_log = self.corrector.diagnostics_log, []
        return out

    def notes(self) -> list[str]:
        """Warnings of the run: spans with too little motion, axis estimation problems."""
        t0 = self.first_stamp or 0.0
        out = []
        for j in self.corrector.joints.values():
            why = ('the magnetic field disturbed (or not measured) at a sensor' if j.spec.kind == 'ball'
                   else 'too little motion to observe the heading')
            for a, b in j.status.low_spans:
                out.append(f'warning: constraint {j.spec.describe()}: {why} '
                           f'between {max(0.0, a - t0):.1f} and {max(0.0, b - t0):.1f} s '
                           '(kept the last good offset)')
            for a, b in j.restarts:
                out.append(f'warning: constraint {j.spec.describe()}: a sensor sent nothing between '
                           f'{max(0.0, a - t0):.1f} and {max(0.0, b - t0):.1f} s; the heading offset '
                           'estimated again after it')
            ref = j.refusals
            if ref.count:  # the first refused span as it was, then one summary of them all
                out.append(f'warning: constraint {j.spec.describe()}: {ref.first_line(t0)}')
            if ref.count > 1 or (ref.count and not j.has_axes):
                out.append(f'warning: constraint {j.spec.describe()}: the joint axes {ref.summary(t0)}'
                           + ('' if j.has_axes else '; none estimated by the end'))
            if not j.has_axes and not ref.count:
                out.append(f'warning: constraint {j.spec.describe()}: '
                           f'{j.axes_message or "too little data to estimate the joint axes"}')
            elif j.has_axes and j.axes_message:
                warn = 'warning: ' if STILL_PARENT_NOTE in j.axes_message else ''
                out.append(f'{warn}constraint {j.spec.describe()}: {j.axes_message}')
            if j.n_good == 0:
                out.append(f'warning: constraint {j.spec.describe()}: no usable estimate of the heading '
                           'offset; the child kept its own 6D heading')
        if self.corrector.hold_note:
            out.append(f'constraint {self.corrector.hold_note}')
        out += ['warning: ' + line for line in stop_lines(self.corrector, t0, news=False)]
        return out


def stop_lines(corrector: ChainCorrector, origin: Optional[float] = None, news: bool = True) -> list[str]:
    """What to say of parents that stopped (``ChainCorrector.stops``), once per joint: live
    (``news``) the ones not said yet, ``wimu process`` all at the end; times in s from
    ``origin`` (None: the stamps themselves)."""
    if news:
        kids, corrector.stop_news = corrector.stop_news, []
    else:
        kids = list(corrector.stops)

    def when(t: float) -> str:
        return f'stamp {t:.3f}' if origin is None else f'{t - origin:.2f} s'
    out = []
    for c in kids:
        a, (t_par, t_child) = corrector.parent[c] or '/', corrector.stops[c]
        out.append(f'constraint {corrector.joints[c].spec.describe()}: no sample of {a} after {when(t_par)} '
                   f'while {c or "/"} goes on ({when(t_child)}): {c or "/"} paired with {a}\'s newest sample '
                   f'instead of its samples on both sides, for at most {MAX_GAP:g} s; the other sensors go on')
    return out


def axes_lines(corrector: ChainCorrector, period: float = AXES_SUMMARY_PERIOD) -> list[tuple[bool, str]]:
    """Live: what to log of the joints' axis estimates since the last call, (warning, line): a
    joint's first refused span as ``wimu process`` words it, then a summary of every refusal so
    far at most once per ``period`` s of stamps (``AxesRefusals.due``), and the axes once they are
    estimated (not a warning, but for axes taken for a still parent)."""
    news, corrector.axes_news = corrector.axes_news, []
    out = []
    for j in news:
        ref, name = j.refusals, j.spec.describe()
        origin = ref.first[0] if j.t_origin is None and ref.first else (j.t_origin or 0.0)
        if j.has_axes:  # (axes taken for a still parent: a warning, as in ``wimu process``' notes)
            out.append((STILL_PARENT_NOTE in j.axes_message, f'constraint {name}: {j.axes_message}'
                        + (f' (after {ref.count} refused span{"s" if ref.count != 1 else ""})' if ref.count else '')))
        elif ref.count and ref.due(ref.t_end, period):
            line = ref.first_line(origin) if ref.count == 1 else 'the joint axes ' + ref.summary(origin)
            out.append((True, f'constraint {name}: {line}; trying again on the next {j.s.axis_time:g} s '
                              f'(summarised every {period:g} s)'))
    return out


OK, WARN, ERROR = 0, 1, 2


@dataclass(frozen=True)
class JointDiagnostic:
    """One joint's health as a diagnostic_msgs/DiagnosticStatus carries it."""

    level: int
    name: str
    message: str
    values: tuple


def diagnostics(corrector: ChainCorrector) -> list[JointDiagnostic]:
    """Per joint: OK while the heading is observed, WARN while the confidence is too low
    (or no estimate yet, or the axes are still being estimated); confidence, offset (deg,
    the last good one) and source as values. Never NaN."""
    out = []
    for j in corrector.joints.values():
        st = j.status
        level = OK if st.good else WARN
        if j.no_gyro:
            level, msg = ERROR, f'{j.no_gyro}: no gyroscope samples; the constraint cannot run'
        else:
            msg = st.message
        delta = j.offset_at(corrector._now)
        values = (('confidence', f'{st.confidence:.3f}'), ('min_confidence', f'{j.s.min_confidence:.3f}'),
                  ('heading_offset_deg', f'{math.degrees(delta if math.isfinite(delta) else 0.0):.2f}'),
                  ('source', st.source), ('kind', j.spec.kind), ('estimates', str(len(j.estimates))),
                  ('axes', 'none' if j.spec.kind == 'ball' else j.axes_source),
                  ('axes_refused_spans', str(j.refusals.count)))
        out.append(JointDiagnostic(level, f'wimu constraint {j.spec.describe()}', msg, values))
    return out


def confidence_summary(records: Sequence[tuple[float, str, int, float]]) -> dict[str, dict]:
    """Per joint name, from (stamp s, name, level, confidence) records (e.g. /diagnostics of a
    bag): count, mean, min and last confidence, the share of records at WARN or worse and
    those spans [(t0, t1)] (s, as the stamps)."""
    out: dict[str, dict] = {}
    by: dict[str, list] = {}
    for r in sorted(records):
        by.setdefault(r[1], []).append(r)
    for name, rs in by.items():
        conf = np.array([r[3] for r in rs], dtype=float)
        bad = np.array([r[2] >= WARN for r in rs])
        spans, start = [], None
        for (t, _, _, _), b in zip(rs, bad):
            if b and start is None:
                start = t
            elif not b and start is not None:
                spans.append((start, t))
                start = None
        if start is not None:
            spans.append((start, rs[-1][0]))
        out[name] = {'count': len(rs), 'mean': float(np.mean(conf)), 'min': float(np.min(conf)),
                     'last': float(conf[-1]), 'warn_share': float(np.mean(bad)), 'warn_spans': spans}
    return out
