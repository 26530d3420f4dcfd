"""Where a lockstep step's CPU goes, process by process.

    .venv/bin/python bench/bench_profile.py [--preset paper_smc] [--top 6] [--keep DIR]
        [--no-write]

One ``excavator run --preset P`` (lockstep, recorded) with ``EXCAVATOR_PROFILE=DIR``: each
forked node runs under cProfile timed by its main thread's CPU time and writes
``DIR/<node>.prof``. Per process: its CPU per step over the whole run and over the loop's
steps alone (the run less the same run stopped half-way); the main thread's CPU per step
(profiled: cProfile adds its own cost to every Python call) grouped by where the code
lives (rclpy and its C extension, the mcap writer, the package's layers, numpy, the rest),
and the functions with the most CPU of their own. Writes the section ``bench_profile`` of
docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'bench'))
import sections  # noqa: E402
from sections import write_section  # noqa: E402

MARK = 'bench_profile'
EXCAVATOR = Path(sys.executable).with_name('excavator')
#: (group, what a function's file path contains); the first that matches
GROUPS = (('rclpy (executor, take, publish; C++ within)', ('rclpy', '_rclpy')),
          ('mcap writer', ('/mcap/',)),
          ('package: messages (codec, checker, bag I/O)', ('excavator_control/messages',)),
          ('package: core (law, supervisor, model)', ('excavator_control/core',)),
          ('package: nodes (callbacks)', ('excavator_control/nodes',)),
          ('package: plant', ('excavator_plant',)),
          ('numpy', ('numpy',)),
          ('other', ('',)))


def group_of(file: str, func: str) -> str:
    where = f'{file}:{func}'
    for name, keys in GROUPS:
        if any(k in where for k in keys):
            return name
    return 'other'


def summarise(path: Path, top: int) -> dict:
    """Shares of the profiled CPU by group (a built-in's time goes to its callers' groups,
    in proportion to the time each caller spent in it) and the top functions' shares."""
    st = pstats.Stats(str(path))
    stats = st.stats                                      # type: ignore[attr-defined]
    total = st.total_tt or 1.0                            # type: ignore[attr-defined]
    groups: dict[str, float] = {}
    funcs = []
    for (file, line, func), (_, _, tottime, _, callers) in stats.items():
        g = group_of(file, func)
        if file == '~' and callers:        # a built-in: its callers' groups
            spent = sum(c[2] for c in callers.values()) or 1.0
            for (cf, _, cfn), c in callers.items():
                cg = group_of(cf, cfn)
                groups[cg] = groups.get(cg, 0.0) + tottime * c[2] / spent
        else:
            groups[g] = groups.get(g, 0.0) + tottime
        funcs.append((tottime, f'{Path(file).name}:{line}({func})' if line else func))
    funcs.sort(reverse=True)
    return {'groups': {g: t / total for g, t in sorted(groups.items(), key=lambda x: -x[1])},
            'top': [(f, t / total) for t, f in funcs[:top]]}


def run_cpu(cmd: list[str], env: dict[str, str], out: Path) -> dict[str, float]:
    """Run ``cmd``; each node's CPU time (user + system, all threads) from /proc, read every
    20 ms (the last reading before it exits)."""
    from bench_soak import children, proc_name
    tick = os.sysconf('SC_CLK_TCK')
    cpu: dict[str, float] = {}
    popen = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL)
    while popen.poll() is None:
        for pid in children(popen.pid):
            name = proc_name(pid)
            try:
                f = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
            except OSError:
                continue
            if name:
                cpu[name] = (int(f[11]) + int(f[12])) / tick
        time.sleep(0.02)
    if popen.returncode:
        raise RuntimeError(f'{cmd} exited with {popen.returncode}')
    return cpu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--preset', default='paper_smc')
    ap.add_argument('--top', type=int, default=6)
    ap.add_argument('--keep', type=Path, default=None, help='keep the run and profiles here')
    ap.add_argument('--no-write', action='store_true', help='do not touch docs/BENCHMARKS.md')
    args = ap.parse_args(argv)
    out = args.keep or Path(tempfile.mkdtemp(prefix='bench_profile_'))
    prof = out / 'profiles'
    prof.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, EXCAVATOR_PROFILE=str(prof))
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    cmd = [str(EXCAVATOR), 'run', '--preset', args.preset, '--no-progress', '--out',
           str(out / 'run')]
    load = os.getloadavg()
    plain_env = {k: v for k, v in env.items() if k != 'EXCAVATOR_PROFILE'}
    cpu = run_cpu(cmd[:-1] + [str(out / 'plain')], plain_env, out)
    summary = json.loads((out / 'plain' / 'summary.json').read_text())
    plain = summary['timing']
    steps = int(plain['steps'])
    # the same run stopped half-way: the difference is the CPU of the loop's steps alone
    # (start-up, connection and exit cancel out)
    half = cmd[:-1] + [str(out / 'half'), '--set', f'loop.duration={summary["duration"] / 2:g}']
    cpu_half = run_cpu(half, plain_env, out)
    steps_half = int(json.loads((out / 'half' / 'summary.json').read_text())['timing']['steps'])
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    rate = json.loads((out / 'run' / 'summary.json').read_text())['timing']['steps_per_s']
    rows, blocks = [], []
    for node in ('planner', 'controller', 'plant', 'recorder'):
        p = prof / f'{node}.prof'
        if not p.exists():
            continue
        s = summarise(p, args.top)
        whole = cpu.get(node, math.nan)
        marginal = (whole - cpu_half.get(node, math.nan)) / (steps - steps_half)
        shares = '; '.join(f'{g} {100 * v:.0f} %' for g, v in s['groups'].items() if v >= 0.01)
        rows.append(f'| {node} | {1e6 * whole / steps:.0f} | {1e6 * marginal:.0f} | {shares} |')
        blocks.append(f'- {node}: ' + '; '.join(f'`{f}` {100 * v:.0f} %' for f, v in s['top']))
    stamp = time.strftime('%Y-%m-%d %H:%M')
    commit = sections.commit()
    body = '\n'.join([
        "## Where a lockstep step's CPU goes (`bench/bench_profile.py`)", '',
        f'`.venv/bin/python bench/bench_profile.py --preset {args.preset}` at {commit}, '
        f'{stamp}, {platform.machine()}, {os.cpu_count()} CPUs, load average at start '
        f'{load[0]:.2f}. CPU per step: one `excavator run --preset {args.preset}` (lockstep, '
        f'recorded, {steps} steps, {plain["steps_per_s"]:.0f} steps/s), each process\'s '
        'CPU time (all threads, start-up and exit included, /proc every 20 ms) over the '
        f'steps. The loop\'s steps alone: the CPU of that run less the CPU of the same run '
        f'stopped half-way ({steps_half} steps), over the steps between (the CPU of a step '
        'grows as the loop slows: more wake-ups per message). Shares: a second run with '
        '`EXCAVATOR_PROFILE=DIR`, each node under cProfile '
        f'timed by its main thread\'s CPU (the loop ran at {rate:.0f} steps/s under it: the '
        'profiler adds to every Python call, so many small calls weigh more than they do '
        'without it), by where the code lives; a built-in\'s time counts with its callers; '
        'the C++ work inside rclpy\'s calls (DDS take and write, the wait set) counts as '
        'rclpy; DDS\'s own threads are not in the shares.', '',
        '| process | CPU per step [us] | the loop\'s steps alone [us] | main thread, by where '
        'the code lives |',
        '|---|---:|---:|---|', *rows, '',
        'The functions with the most CPU of their own (share of the main thread\'s):', '',
        *blocks])
    print(body)
    if not args.no_write:
        print('wrote', write_section(MARK, body))
    return 0


if __name__ == '__main__':
    sys.exit(main())
