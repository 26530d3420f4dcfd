"""Does the recorder get every message? N recorded lockstep runs in a row.

    .venv/bin/python bench/bench_recording.py [--n 20] [--preset paper_smc] [--no-write]

Each run is ``excavator run --preset PRESET --out TMP/i`` (four processes over loopback DDS,
a ROS_DOMAIN_ID of the launcher's own); its ``summary.json`` says whether the bag holds every
state the plant published (``recording.complete``), and the recorder's log line ``bag
closed: …`` gives the count per topic. Prints one line per run and writes the section
``bench_recording`` of docs/BENCHMARKS.md.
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
    return dict(complete=bool(rec.get('complete')), states=rec.get('states_in_bag'),
                published=rec.get('states_published'), messages=sum(counts.values()),
                min_topic=min(counts.values()) if counts else 0,
                steps_per_s=(summary.get('timing') or {}).get('steps_per_s') or 0.0)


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
                  f'{r["messages"]} messages, {r["steps_per_s"]:.0f} steps/s'
                  + ('' if r['complete'] else '  INCOMPLETE'), flush=True)
    ok = sum(r['complete'] for r in rows)
    rates = [r['steps_per_s'] for r in rows]
    body = (f'## Recording completeness (`bench/bench_recording.py`)\n\n'
            f'`python bench/bench_recording.py --n {a.n} --preset {a.preset}` — '
            f'`excavator run` (lockstep, recorded) {a.n} times in a row; '
            f'{time.strftime("%Y-%m-%d")}, Python {platform.python_version()}, '
            f'{os.cpu_count()} CPUs.\n\n'
            f'| runs | complete (every state in the bag) | messages per run | steps/s median |\n'
            f'|---:|---:|---|---:|\n'
            f'| {a.n} | **{ok}** | {min(r["messages"] for r in rows)}–'
            f'{max(r["messages"] for r in rows)} | {statistics.median(rates):.0f} |\n')
    print(f'\n{ok} of {a.n} runs complete')
    if not a.no_write:
        print(f'written to {write_section(MARK, body)} (section {MARK})')
    return 0 if ok == a.n else 1


if __name__ == '__main__':
    sys.exit(main())
