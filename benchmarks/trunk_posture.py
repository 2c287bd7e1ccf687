#!/usr/bin/env python3
"""What the start posture could do for the ball joint's heading (issue 17): an experiment.

The ``ball`` joint (``core.constraint``) hangs the upper arm from a trunk sensor by the two
sensors' relative magnetometer heading, so in the simulated disturbed lab its heading is off
by the difference of the local fields at the sternum and at the upper arm. This script asks
what a held start posture could take out of that, on ``lab_accuracy``'s ``trunk_disturbed``
scenario (and ``trunk``, the clean field), mode ``6D+trunk ball+elbow true axes+mounting``
with the start hold (``constraint_hold``), through ``wimu process``:

- ``ball``: as the product runs it;
- ``ball + posture correction``: from the end of the posture window (``lab_accuracy.POSTURE_WINDOW``)
  on, the ball joint's offset minus the arm's heading error against the trunk over the
  window, i.e. what a posture with known mountings implies (here from the truth:
  ``lab_accuracy.arm_heading_error`` of the ``ball`` run);
- ``ball frozen at the posture``: the same correction, and the offset then held (no
  magnetometer after the window: the two 6D frames carry the heading alone).

The two variants are not in the product: they patch ``JointEstimator.offset_at`` for the run
(restored after). Printed: shoulder elevation / direction / rotation RMSE (deg) after
``lab_accuracy.SCORE_FROM`` s per seed, the mean, and the heading error over the window and
in motion. Deterministic (``python benchmarks/trunk_posture.py [--seeds 1 2 3]``, about 40 s of CPU).
"""
from __future__ import annotations

import argparse
import contextlib
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from wimu_ros.bag.processor import process
from wimu_ros.bag.simulated import DEFAULT_T0, write_session
from wimu_ros.core import constraint as cs

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy import lab_module  # noqa: E402 (benchmarks/lab_accuracy.py, loaded once)


@contextlib.contextmanager
def ball_offset(correction_rad: float, freeze: bool, from_s: float):
    """The ball joint's offset from stamp ``from_s`` (s after the bags' start) on: minus the
    correction, and with ``freeze`` held at its value there."""
    orig = cs.JointEstimator.offset_at
    start = DEFAULT_T0 + from_s
    held: dict[int, float] = {}

    def offset_at(self, t: float) -> float:
        if self.spec.kind != 'ball' or t < start:
            return orig(self, t)
        if not freeze:
            return cs.wrap(orig(self, t) - correction_rad)
        return cs.wrap(held.setdefault(id(self), orig(self, t)) - correction_rad)

    cs.JointEstimator.offset_at = offset_at
    try:
        yield
    finally:
        cs.JointEstimator.offset_at = orig


def run_seed(lab, scenario, seed: int) -> dict:
    import dataclasses

    mode = {m.name: m for m in lab.MODES}['6D+trunk ball+elbow true axes+mounting']
    s = lab.lab_session(scenario, lab.PROTOCOL, seed)
    out = {}
    with tempfile.TemporaryDirectory(prefix='wimu_trunk_posture_') as tmp:
        work = Path(tmp)
        write_session(work / 'in.bag', s)
        opts = dataclasses.replace(lab.options(mode, s, work), constraint_hold=600.0)
        w0, w1 = lab.POSTURE_WINDOW
        correction = 0.0
        for name, freeze in (('ball', None), ('ball + posture correction', False), ('ball frozen at the posture', True)):
            bag = work / f'out_{len(out)}.bag'
            ctx = contextlib.nullcontext() if freeze is None else ball_offset(correction, freeze, w1)
            with ctx:
                process(work / 'in.bag', bag, opts)
            t, err = lab.arm_heading_error(bag, s)
            if freeze is None:
                correction = math.radians(float(np.mean(err[(t >= w0) & (t < w1)])))
            rmse, _ = lab.score(bag, s)
            moving = err[t >= lab.SCORE_FROM]
            out[name] = {'shoulder_deg': rmse[:3], 'heading_error_rms_deg': float(np.sqrt(np.mean(moving ** 2))),
                         'window_heading_error_deg': float(np.mean(err[(t >= w0) & (t < w1)]))}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seeds', type=int, nargs='+', default=[1, 2, 3])
    ap.add_argument('--scenarios', nargs='+', default=['trunk_disturbed', 'trunk'])
    args = ap.parse_args(argv)
    lab = lab_module()
    by = {s.name: s for s in lab.SCENARIOS}
    for sc_name in args.scenarios:
        rows: dict[str, list] = {}
        for seed in args.seeds:
            for name, r in run_seed(lab, by[sc_name], seed).items():
                rows.setdefault(name, []).append(r)
                print(f'{sc_name} seed {seed} {name:28s} shoulder ' + ' / '.join(f'{v:.2f}' for v in r['shoulder_deg'])
                      + f' deg; heading error over the posture {r["window_heading_error_deg"]:.2f}, RMS after '
                      f'{lab.SCORE_FROM:g} s {r["heading_error_rms_deg"]:.2f} deg', flush=True)
        for name, rs in rows.items():
            mean = np.mean([r['shoulder_deg'] for r in rs], axis=0)
            print(f'{sc_name} mean {name:28s} shoulder ' + ' / '.join(f'{v:.2f}' for v in mean) + ' deg')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
