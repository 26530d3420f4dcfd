"""Does the recorder get every message? N recorded lockstep runs in a row.

    .venv/bin/python bench/bench_recording.py [--n 20] [--preset paper_smc] [--no-write]

Each run is ``excavator run --preset PRESET --out TMP/i`` (four processes over loopback DDS,
a ROS_DOMAIN_ID of the launcher's own); its ``summary.json`` says whether the bag holds every
state the plant published (``recording.complete``), and the recorder's log line ``bag
closed: …`` gives the count per topic; the plant's report how often (and how long) the
lockstep loop waited for a lagging recorder (``sync.recorder_lag``), and the summary's
timing how long the launcher took from the plant's end to the exit of every node. Prints one
line per run and writes the section ``bench_recording`` of docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sections import write_section

ROOT = Path(__file__).resolve().parent.parent
MARK = 'bench_recording'
EXCAVATOR = Path(sys.executable).with_name('excavator')


def one_run(preset: str, out: Path) -> dict:
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    subprocess.run([str(EXCAVATOR), 'run', '--preset', preset, '--out', str(out)], env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)
    summary = json.loads((out / 'summary.json').read_text())
    log = (out / 'logs' / 'recorder.log').read_text(errors='replace')
    counts = {t: int(n) for t, n in re.findall(r'(/[\w/]+) (\d+)', log.split('bag closed:')[-1])}
    rec = summary.get('recording') or {}
    plant = summary.get('plant') or {}
    timing = summary.get('timing') or {}
    return dict(complete=bool(rec.get('complete')), states=rec.get('states_in_bag'),
                published=rec.get('states_published'), messages=sum(counts.values()),
                min_topic=min(counts.values()) if counts else 0,
                steps_per_s=timing.get('steps_per_s') or 0.0,
                waits=plant.get('recorder_waits', 0), wait_s=plant.get('recorder_wait_s', 0.0),
                stop_s=timing.get('stop_s') or 0.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, default=20)
    ap.add_argument('--preset', default='paper_smc')
    ap.add_argument('--no-write', action='store_true', help='do not touch docs/BENCHMARKS.md')
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(a.n):
            r = one_run(a.preset, Path(tmp) / str(i))
            rows.append(r)
            print(f'run {i + 1}/{a.n}: states {r["states"]}/{r["published"]}, '
                  f'{r["messages"]} messages, {r["steps_per_s"]:.0f} steps/s, '
                  f'{r["waits"]} waits for the recorder ({r["wait_s"]:.3f} s), '
                  f'stop {r["stop_s"]:.2f} s'
                  + ('' if r['complete'] else '  INCOMPLETE'), flush=True)
    ok = sum(r['complete'] for r in rows)
    rates = [r['steps_per_s'] for r in rows]
    stops = [r['stop_s'] for r in rows]
    body = (f'## Recording completeness (`bench/bench_recording.py`)\n\n'
            f'`python bench/bench_recording.py --n {a.n} --preset {a.preset}` — '
            f'`excavator run` (lockstep, recorded) {a.n} times in a row; '
            f'{time.strftime("%Y-%m-%d")}, Python {platform.python_version()}, '
            f'{os.cpu_count()} CPUs.\n\n'
            f'| runs | complete (every state in the bag) | messages per run | steps/s median '
            f'| loop waits for the recorder (runs with any; most in one run) '
            f'| plant end → all stopped [s] (median, max) |\n'
            f'|---:|---:|---|---:|---|---|\n'
            f'| {a.n} | **{ok}** | {min(r["messages"] for r in rows)}–'
            f'{max(r["messages"] for r in rows)} | {statistics.median(rates):.0f} '
            f'| {sum(r["waits"] > 0 for r in rows)}; {max(r["waits"] for r in rows)} waits, '
            f'{max(r["wait_s"] for r in rows):.3f} s '
            f'| {statistics.median(stops):.2f}, {max(stops):.2f} |\n')
    print(f'\n{ok} of {a.n} runs complete')
    if not a.no_write:
        print(f'written to {write_section(MARK, body)} (section {MARK})')
    return 0 if ok == a.n else 1


if __name__ == '__main__':
    sys.exit(main())
