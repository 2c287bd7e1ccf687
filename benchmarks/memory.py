#!/usr/bin/env python3
"""Peak memory: ``wimu process`` on a simulated session and each live node.

``wimu process`` runs as a child process on a simulated 2-sensor 20 Hz bag
(``--minutes``, default 60; written once into a temporary folder with the
package's own bag writer, ``bag.simulated.write_session``); its peak RSS is
the kernel's ``ru_maxrss`` of that child (``os.wait4``), its time the wall
clock. The child is started by a small launcher process (``LAUNCHER``), not
by this one: on Linux a child's ru_maxrss starts from the RSS of the process
it was forked from (exec keeps the old image's high-water mark), so a child
of this script, which holds the simulated session, would report this
script's size instead of its own. The nodes' figures (VmRSS when ready and
after the live run, VmHWM) come from ``benchmarks/live.py`` (``summary``
merges both into one table).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

SENSORS, RATE = 2, 20.0


def simulated_bag(folder: Path, minutes: float, gyro: bool = False) -> Path:
    """A 2-sensor 20 Hz simulated session bag in ``folder`` (written once); returns its path."""
    from wimu_ros.bag.simulated import write_session
    from wimu_ros.core.simulate import simulate_session

    path = folder / f'session_{minutes:g}min'
    if path.exists():
        return path
    session = simulate_session('free', minutes * 60.0, RATE, SENSORS, gyro=gyro, seed=11)
    write_session(path, session)
    return path


LAUNCHER = """
import json, os, subprocess, sys, time
t0 = time.perf_counter()
p = subprocess.Popen(sys.argv[2:], stdout=subprocess.DEVNULL)
_, status, usage = os.wait4(p.pid, 0)
with open(sys.argv[1], 'w') as f:
    json.dump({'seconds': time.perf_counter() - t0, 'peak_rss_kib': usage.ru_maxrss,
               'cpu_seconds': usage.ru_utime + usage.ru_stime,
               'returncode': os.waitstatus_to_exitcode(status)}, f)
"""
"""Runs argv[2:] and writes its wall time and rusage to argv[1]: a process of a few MiB,
so the child's ru_maxrss is its own peak, not the size of whoever started the benchmark."""


def measured_run(cmd: list[str], env: Optional[dict] = None, cwd: Optional[Path] = None,
                 tail_chars: int = 2000) -> dict:
    """Run ``cmd`` (through ``LAUNCHER``, in ``cwd``); wall seconds, peak RSS (KiB) of that child,
    CPU seconds, exit status, the last ``tail_chars`` of its stderr."""
    with tempfile.TemporaryDirectory(prefix='wimu-bench-run-') as tmp, \
            tempfile.TemporaryFile() as err:
        result = Path(tmp) / 'rusage.json'
        p = subprocess.run([sys.executable, '-I', '-c', LAUNCHER, str(result), *cmd], env=env, cwd=cwd,
                           stdout=subprocess.DEVNULL, stderr=err, check=False)
        err.seek(0)
        tail = err.read().decode(errors='replace')[-tail_chars:]
        if not result.exists():
            return {'seconds': 0.0, 'peak_rss_kib': 0, 'cpu_seconds': 0.0,
                    'returncode': p.returncode, 'stderr': tail + '\nlauncher failed'}
        res = json.loads(result.read_text())
    res['stderr'] = tail
    return res


def wimu_process(bag: Path, workdir: Path, extra: tuple[str, ...] = (), env: Optional[dict] = None) -> dict:
    """``wimu process BAG OUT`` as a child process (the ``wimu`` entry point's module), in
    ``env`` (default: this process's environment)."""
    out = workdir / f'processed_{bag.name}'
    if out.exists():
        shutil.rmtree(out)
    env = dict(os.environ if env is None else env)
    env['PYTHONPATH'] = str(REPO) + os.pathsep + env.get('PYTHONPATH', '')
    res = measured_run([sys.executable, '-m', 'wimu_ros.cli', 'process', str(bag), str(out), *extra], env)
    shutil.rmtree(out, ignore_errors=True)
    return res


def bag_size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob('*') if f.is_file())


def run(quick: bool = False, minutes: Optional[float] = None, workdir: Optional[Path] = None) -> dict:
    """Peak RSS and time of ``wimu process`` on a session of ``minutes`` (60; quick 2)."""
    minutes = minutes or (2.0 if quick else 60.0)
    with tempfile.TemporaryDirectory(prefix='wimu-bench-mem-') as tmp:
        folder = Path(workdir or tmp)
        t0 = time.perf_counter()
        bag = simulated_bag(folder, minutes)
        made = time.perf_counter() - t0
        res = wimu_process(bag, folder)
        return {'minutes': minutes, 'sensors': SENSORS, 'rate_hz': RATE, 'bag_bytes': bag_size(bag),
                'bag_write_seconds': made, 'wimu_process': res}


def summary(live: Optional[dict], process: Optional[dict]) -> dict:
    """Nodes' RSS from a live result and ``wimu process``'s peak, in MiB."""
    nodes = {}
    for r in (live or {}).get('runs', []):
        if 'memory_kib' not in r:
            continue
        cfg = f"{r['sensors']}x{r['rate_hz']:g}"
        nodes[cfg] = {n: {k: v / 1024 for k, v in m.items()} for n, m in r['memory_kib'].items()}
        nodes[cfg]['window_s'] = r['window_s']
    proc = None
    if process is not None:
        p = process['wimu_process']
        proc = {'minutes': process['minutes'], 'peak_rss_mib': p['peak_rss_kib'] / 1024,
                'returncode': p['returncode']}
    return {'nodes_mib': nodes, 'wimu_process': proc}


def table(mem: dict) -> str:
    lines = ['Memory (MiB)']
    p = mem.get('wimu_process')
    if p is not None:
        state = '' if p['returncode'] == 0 else f"  (FAILED, exit {p['returncode']})"
        lines.append(f"  wimu process, {p['minutes']:g} min 2-sensor 20 Hz session: peak RSS "
                     f"{p['peak_rss_mib']:.0f}{state}")
    for cfg, nodes in mem.get('nodes_mib', {}).items():
        parts = [f"{n} {m['rss_start']:.0f} -> {m['rss_end']:.0f} (peak {m['peak']:.0f})"
                 for n, m in nodes.items() if n != 'window_s']
        lines.append(f"  live {cfg} ({nodes['window_s']:.0f} s): RSS ready -> after: " + '; '.join(parts))
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--quick', action='store_true', help='a 2-minute session')
    p.add_argument('--minutes', type=float, help='session length (default 60)')
    p.add_argument('--json', metavar='FILE', help='also write the result as JSON')
    args = p.parse_args(argv)
    res = run(args.quick, args.minutes)
    print(table(summary(None, res)))
    w = res['wimu_process']
    print(f"  wimu process took {w['seconds']:.1f} s (exit {w['returncode']})")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + '\n')
    return 0 if w['returncode'] == 0 else 1


if __name__ == '__main__':
    raise SystemExit(main())
