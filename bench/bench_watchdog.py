"""Does the watchdog hold only when a state really was late? N realtime runs in a row.

    .venv/bin/python bench/bench_watchdog.py [--n 10] [--period 0.002] [--duration 7]
                                             [--preset paper_smc] [--no-write]

Each run is ``excavator run --mode realtime --no-record`` (planner, controller, our plant
over loopback DDS, normal scheduling). From the controller's final report: its HOLDs caused
by staleness while the plan ran (``no valid /joint_states``; the plant stopping after the
run's last state is not one), the stale limit (``stale_periods`` periods), the largest
lateness of a valid state against the machine's clock (``state_late_max_ms``: how much later
than the earliest-arriving states it came) and the longest wait between two valid states
(``state_gap_max_ms``); from the plant's: late and missed ticks. A HOLD in a run whose
states were never late by more than the stale limit is a false alarm; the bench counts them.
Prints one line per run and writes the section ``bench_watchdog`` of docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sections import write_section

MARK = 'bench_watchdog'
EXCAVATOR = Path(sys.executable).with_name('excavator')


def _done(log: Path, prefix: str) -> dict:
    for line in reversed(log.read_text(errors='replace').splitlines()):
        if line.startswith(prefix):
            return json.loads(line[len(prefix):])
    raise RuntimeError(f'no {prefix!r} in {log}')


def one_run(preset: str, period: float, duration: float, out: Path) -> dict:
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    subprocess.run([str(EXCAVATOR), 'run', '--preset', preset, '--mode', 'realtime',
                    '--set', f'loop.period={period}', '--set', f'loop.duration={duration}',
                    '--no-record', '--no-progress', '--out', str(out)], env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)
    c = _done(out / 'logs' / 'controller.log', 'controller: done ')
    p = _done(out / 'logs' / 'plant.log', 'plant: done ')
    end_ns = round(duration * 1e9)
    stale = [e for e in c['hold_events'] if e['reason'].startswith('no valid')
             and (e['stamp_ns'] or 0) < end_ns]
    limit = c['stale_limit_ms']
    late = c['state_late_max_ms']
    return {'holds': len(stale), 'limit_ms': limit, 'late_max_ms': late,
            'gap_max_ms': c['state_gap_max_ms'], 'answered': c['answered'],
            'plant_late': p['late'], 'plant_missed': p['missed'], 'status': p['status'],
            'false_alarm': bool(stale) and late <= limit and p['status'] == 'ok'}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, default=10)
    ap.add_argument('--preset', default='paper_smc')
    ap.add_argument('--period', type=float, default=0.002)
    ap.add_argument('--duration', type=float, default=7.0)
    ap.add_argument('--no-write', action='store_true')
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.n):
            r = one_run(args.preset, args.period, args.duration, Path(tmp) / str(i))
            rows.append(r)
            print(f'run {i + 1}: {r}', flush=True)
    done = [r for r in rows if r['status'] == 'ok']
    false = sum(r['false_alarm'] for r in done)
    quiet = [r for r in done if r['late_max_ms'] <= r['limit_ms']]
    lines = [
        f'`python bench/bench_watchdog.py --n {args.n} --period {args.period} --duration '
        f'{args.duration}` ({args.preset}, realtime, no recorder), '
        f'{time.strftime("%Y-%m-%d %H:%M")} on {platform.node()} ({os.cpu_count()} CPUs, '
        f'load {os.getloadavg()[0]:.2f}):', '',
        '| run | stale HOLDs | limit [ms] | latest state [ms late] | longest gap [ms] | '
        'plant late / missed ticks | status |', '|---:|---:|---:|---:|---:|---:|---|']
    for i, r in enumerate(rows):
        lines.append(f'| {i + 1} | {r["holds"]} | {r["limit_ms"]:.1f} | {r["late_max_ms"]:.2f} | '
                     f'{r["gap_max_ms"]:.2f} | {r["plant_late"]} / {r["plant_missed"]} | '
                     f'{r["status"]} |')
    lines += ['', f'{len(done)} of {len(rows)} runs completed; {len(quiet)} of them had no '
              f'state later than the limit; HOLDs in those runs (false alarms): {false}.']
    text = '\n'.join(lines)
    print(text)
    if not args.no_write:
        write_section(MARK, text)
    return 1 if false or len(done) < len(rows) else 0


if __name__ == '__main__':
    sys.exit(main())
