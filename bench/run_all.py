"""Run every benchmark in bench/ one after the other; each rewrites its section of
docs/BENCHMARKS.md. DDS benchmarks set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST themselves.

    python bench/run_all.py            # all
    python bench/run_all.py offline    # only bench_offline.py
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = ('offline', 'batch', 'analysis', 'dds', 'recording', 'watchdog')


def main(argv: list[str]) -> int:
    wanted = argv or list(ORDER)
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    failed = []
    for name in wanted:
        script = HERE / f'bench_{name}.py'
        if not script.exists():
            print(f'no {script.name}', file=sys.stderr)
            failed.append(name)
            continue
        print(f'== {script.name}', flush=True)
        if subprocess.run([sys.executable, str(script)], env=env).returncode:
            failed.append(name)
    if failed:
        print(f'failed: {failed}', file=sys.stderr)
    return 1 if failed else 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
