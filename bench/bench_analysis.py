"""Benchmark: analysis of one paper run (``load_run`` + ``metrics``) must take <= 2 s.

Writes the paper_smc run (1 kHz, loop.duration 7 s by default: the 6 s dig and the
1 s hold, 7001 states, 42 008 messages) as an MCAP bag into a temporary directory,
then times the analysis (best and median of ``--repeat`` runs, each from the bag
on disk, fresh process state apart from imports) and, once, the figures + report.
Prints the result and writes it into docs/BENCHMARKS.md between the markers
``<!-- bench_analysis -->`` and ``<!-- /bench_analysis -->`` (the rest of the file
is left as it is; the file is created if needed).

    python bench/bench_analysis.py [--duration 7.0] [--repeat 5] [--no-write] [--one-by-one]
    python bench/bench_analysis.py --long 1800 [--no-write]

``--long D``: a run of D s (paper_smc, 1 kHz) analysed as a user does, ``excavator analyze
BAG --json`` in a process of its own: its wall time and peak resident memory (section
``bench_analysis_long``).

``--one-by-one`` decodes every message on its own (the codec's numpy path for messages of one
layout off), to show what that path saves.

Exit status 1 if the best analysis time exceeds the 2 s budget.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import sections  # noqa: E402
from sections import write_section  # noqa: E402

os.environ.setdefault('MPLBACKEND', 'Agg')

BUDGET_S = 2.0
MARK = 'bench_analysis'


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=7.0, help='loop.duration [s] (default 7)')
    ap.add_argument('--repeat', type=int, default=5)
    ap.add_argument('--no-write', action='store_true', help='do not update docs/BENCHMARKS.md')
    ap.add_argument('--one-by-one', action='store_true',
                    help='no batch decoding (compare; implies --no-write)')
    ap.add_argument('--long', type=float, default=None, metavar='D',
                    help='the whole `excavator analyze` of a D s run: time and peak memory')
    args = ap.parse_args(argv)
    if args.long is not None:
        return long_run(args.long, args.no_write)
    if args.one_by_one:
        from excavator_control.messages import cdr
        cdr.Layout.batch = lambda self, raw: None
        args.no_write = True

    from excavator_control.analysis import load_run, metrics, report
    from excavator_control.sim.offline import simulate, write_bag
    from excavator_control.core.params import load_preset

    cfg = load_preset('paper_smc', {'loop.duration': args.duration})
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / 'bag'
        log, plan = simulate(cfg)
        write_bag(bag, cfg, log, plan)
        size_mb = sum(p.stat().st_size for p in bag.iterdir()) / 1e6
        times, t_load, t_metrics = [], [], []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            run = load_run(bag)
            t1 = time.perf_counter()
            metrics(run)
            t2 = time.perf_counter()
            times.append(t2 - t0)
            t_load.append(t1 - t0)
            t_metrics.append(t2 - t1)
        t0 = time.perf_counter()
        report([bag], Path(tmp) / 'report')
        t_report = time.perf_counter() - t0
    best = min(times)
    i = times.index(best)
    ok = best <= BUDGET_S
    text = (
        '## Analysis of one run (`bench/bench_analysis.py`)\n\n'
        f'paper_smc, 1 kHz, loop.duration {args.duration:g} s: {len(log.t_ns)} states, '
        f'{6 * len(log.t_ns) + 2} messages, {size_mb:.1f} MB MCAP.\n\n'
        '| step | time [s] |\n|---|---:|\n'
        f'| `load_run` (read + decode + align) | {t_load[i]:.3f} |\n'
        f'| `metrics` (incl. model error E per state) | {t_metrics[i]:.3f} |\n'
        f'| **analysis total** (best of {args.repeat}; median '
        f'{statistics.median(times):.3f}) | **{best:.3f}** |\n'
        f'| figures + report.md (once, not in the budget) | {t_report:.2f} |\n\n'
        f'Budget {BUDGET_S:g} s: {"met" if ok else "EXCEEDED"}. '
        f'Python {platform.python_version()}, {platform.machine()}, '
        f'{os.cpu_count()} CPU(s); {time.strftime("%Y-%m-%d")}.\n')
    print(text)
    if not args.no_write:
        write_section(MARK, text)
        print(f'written to {ROOT / "docs" / "BENCHMARKS.md"}')
    return 0 if ok else 1


def long_run(duration: float, no_write: bool) -> int:
    import subprocess
    commit = sections.commit()
    exe = str(Path(sys.executable).with_name('excavator'))
    with tempfile.TemporaryDirectory() as tmp:
        # the bag written by another process: a child's peak memory starts from its parent's
        subprocess.run([exe, 'offline', '--preset', 'paper_smc', '--set',
                        f'loop.duration={duration}', '--out', tmp], check=True,
                       stdout=subprocess.DEVNULL)
        bag = Path(tmp) / 'bag'
        n = int(round(duration * 1000)) + 1
        size_mb = sum(p.stat().st_size for p in bag.iterdir()) / 1e6
        cmd = [exe, 'analyze', str(bag), '--json', '--out', str(Path(tmp) / 'report')]
        t0 = time.perf_counter()
        popen = subprocess.Popen(cmd, stdout=subprocess.DEVNULL)
        _, status, usage = os.wait4(popen.pid, 0)      # this process's own peak, no other's
        popen.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        if popen.returncode:
            raise RuntimeError(f'{cmd} exited with {popen.returncode}')
        rss_mb = usage.ru_maxrss / 1024
    text = (
        '## Analysis of a long run (`bench/bench_analysis.py --long`)\n\n'
        f'`python bench/bench_analysis.py --long {duration:g}` at {commit}: paper_smc at 1 kHz '
        f'for {duration:g} s ({n} states, {6 * n + 2} messages, {size_mb:.0f} MB MCAP), '
        f'`excavator analyze BAG --json` as a whole command: {wall:.1f} s, peak resident '
        f'memory {rss_mb:.0f} MB. Python {platform.python_version()}, {platform.machine()}, '
        f'{os.cpu_count()} CPU(s); {time.strftime("%Y-%m-%d %H:%M")}.\n')
    print(text)
    if not no_write:
        write_section('bench_analysis_long', text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
