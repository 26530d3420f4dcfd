"""The live view's cost to the loop: lockstep steps/s without and with a watched live view.

    .venv/bin/python bench/bench_live.py [--pairs 3] [--duration 4] [--in-run 30] [--window 4]
        [--no-write]

In one bench run, ``--pairs`` interleaved pairs of ``excavator run --preset paper_smc
--set loop.duration=D`` (lockstep, recorded): one without the view, one with ``--live
PORT`` watched by a Foxglove client subscribed to every channel
(test/clients/foxglove_client.py, receiving without decoding: the loop's cost, not a
Python client's) and a browser page's event stream read as it comes;
then one run of ``--in-run`` s with ``--live`` whose viewer connects and disconnects every
``--window`` s (steps/s of each window from the plant's progress lines). Steps/s of the
pairs from each run's summary.json (the plant's count, start-up excluded), and the view
process's CPU time (its last log line). Prints the medians and their ratio (target: within
5 %) and rewrites the section ``bench_live`` of docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'test' / 'clients'))
from sections import write_section  # noqa: E402
MARK = 'bench_live'


def free_port() -> int:
    while True:
        with socket.socket() as s:
            s.bind(('127.0.0.1', 0))
            port = s.getsockname()[1]
        with socket.socket() as s2:
            try:
                s2.bind(('127.0.0.1', port + 1))
                return port
            except OSError:
                continue


#: run the viewers' threads at Linux SCHED_IDLE (--viewer-idle): what the view itself costs
#: the loop, without the Python client's own CPU (a browser or the Foxglove app needs less)
VIEWER_IDLE = {'on': False}


def viewer_priority() -> None:
    if VIEWER_IDLE['on']:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))   # this thread only


def viewers(port: int, popen: subprocess.Popen, got: dict,
            stop: Any = None) -> list[threading.Thread]:
    """A Foxglove client on every channel and a page's event stream, until ``popen`` ends
    (or ``stop()`` is true)."""
    from foxglove_client import FoxgloveClient

    def ended() -> bool:
        return popen.poll() is not None or (stop is not None and stop())

    def fox() -> None:
        viewer_priority()
        try:
            c = FoxgloveClient(f'ws://127.0.0.1:{port}', timeout=60, decode=False)
            c.wait_advertised(['/joint_states', '/arm'])
            c.subscribe(sorted(c.topics()))
            while not ended() and not c.closed:
                c.pump(0.2)
            got['foxglove_messages'] = sum(len(v) for v in c.messages.values())
            c.close()
        except Exception as exc:  # noqa: BLE001 - reported in the figures
            got['foxglove_error'] = repr(exc)

    def page() -> None:
        viewer_priority()
        n = 0
        t_end = time.monotonic() + 60
        while not ended() and time.monotonic() < t_end:
            try:
                with urllib.request.urlopen(f'http://127.0.0.1:{port + 1}/events',
                                            timeout=10) as r:
                    for line in r:
                        n += line.startswith(b'event: frame')
                        if ended():
                            break
            except OSError:
                time.sleep(0.1)
        got['page_frames'] = n
    threads = [threading.Thread(target=f, daemon=True) for f in (fox, page)]
    for t in threads:
        t.start()
    return threads


def one_run(live: bool, duration: float, tmp: Path, k: int) -> dict:
    out = tmp / f'{"live" if live else "plain"}{k}'
    cmd = [sys.executable, '-m', 'excavator_control.tools.cli', 'run', '--preset', 'paper_smc',
           '--no-progress', '--out', str(out), '--set', f'loop.duration={duration}']
    port = free_port()
    if live:
        cmd += ['--live', str(port)]
    env = dict(os.environ)
    env['PYTHONPATH'] = str(ROOT) + os.pathsep + env.get('PYTHONPATH', '')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    popen = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
    got: dict = {}
    threads = viewers(port, popen, got) if live else []
    text, _ = popen.communicate(timeout=300)
    for t in threads:
        t.join(10)
    if popen.returncode != 0:
        raise RuntimeError(f'{" ".join(cmd)} failed:\n{text}')
    s = json.loads((out / 'summary.json').read_text())
    if live:       # the view's own CPU time, from its last line (live: done ..., cpu X s)
        done = [x for x in (out / 'logs' / 'live.log').read_text().splitlines()
                if x.startswith('live: done')]
        got['live_cpu_s'] = float(done[-1].split('cpu ')[-1].split()[0]) if done else None
        got['wall_s'] = s['timing']['wall_s']
    return {'steps_per_s': s['timing']['steps_per_s'], **got}


def in_run(duration: float, window: float, tmp: Path) -> dict:
    """One ``excavator run --live`` of ``duration`` s: a viewer connected and disconnected
    every ``window`` s of wall time; steps/s of each window from the plant's progress lines
    (``plant: progress k/N``, every 1 % of the run, timestamped as they appear in its log),
    the first 0.5 s of each window left out."""
    out, port = tmp / 'in_run', free_port()
    cmd = [sys.executable, '-m', 'excavator_control.tools.cli', 'run', '--preset', 'paper_smc',
           '--no-progress', '--out', str(out), '--set', f'loop.duration={duration}',
           '--live', str(port)]
    env = dict(os.environ)
    env['PYTHONPATH'] = str(ROOT) + os.pathsep + env.get('PYTHONPATH', '')
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    popen = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    samples: list[tuple[float, int]] = []

    def tail() -> None:
        pos, buf, log = 0, '', out / 'logs' / 'plant.log'
        while popen.poll() is None:
            try:
                with open(log) as fh:
                    fh.seek(pos)
                    buf += fh.read()
                    pos = fh.tell()
            except OSError:
                pass
            now = time.monotonic()
            *lines, buf = buf.split('\n')
            samples.extend((now, int(x.split()[2].split('/')[0])) for x in lines
                           if x.startswith('plant: progress '))
            time.sleep(0.02)
    reader = threading.Thread(target=tail, daemon=True)
    reader.start()
    phases: list[tuple[float, float, bool]] = []
    connected, got = False, {}
    while popen.poll() is None:
        if not samples:
            time.sleep(0.05)
            continue
        t0, flag = time.monotonic(), {'stop': False}
        threads = viewers(port, popen, got, lambda: flag['stop']) if connected else []
        while popen.poll() is None and time.monotonic() < t0 + window:
            time.sleep(0.05)
        flag['stop'] = True
        for t in threads:
            t.join(10)
        phases.append((t0, time.monotonic(), connected))
        connected = not connected
    popen.wait(60)
    reader.join(5)
    rates: dict[bool, list[float]] = {True: [], False: []}
    seq: list[tuple[bool, float]] = []
    for t0, t1, conn in phases[:-1]:          # the last one ends with the run
        inside = [(t, k) for t, k in samples if t0 + 0.5 <= t <= t1]
        if len(inside) >= 2 and inside[-1][0] > inside[0][0]:
            r = (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0])
            rates[conn].append(r)
            seq.append((conn, r))
    # each connected window against the disconnected windows beside it (the host drifts)
    ratios = [r / statistics.mean(x for c, x in seq[max(0, i - 1):i + 2] if not c)
              for i, (conn, r) in enumerate(seq)
              if conn and any(not c for c, _ in seq[max(0, i - 1):i + 2])]
    return {'connected': rates[True], 'disconnected': rates[False], 'ratios': ratios,
            'code': popen.returncode}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--pairs', type=int, default=3)
    ap.add_argument('--duration', type=float, default=4.0)
    ap.add_argument('--in-run', type=float, default=30.0, metavar='D',
                    help='the run with the viewer connected and disconnected: D s sim')
    ap.add_argument('--window', type=float, default=4.0)
    ap.add_argument('--no-write', action='store_true', help='do not touch docs/BENCHMARKS.md')
    ap.add_argument('--viewer-idle', action='store_true',
                    help="the viewers' threads at SCHED_IDLE (the view's own cost)")
    args = ap.parse_args(argv)
    VIEWER_IDLE['on'] = args.viewer_idle
    plain, live, seen = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.pairs):
            for with_view in ((False, True) if k % 2 == 0 else (True, False)):
                r = one_run(with_view, args.duration, Path(tmp), k)
                (live if with_view else plain).append(r['steps_per_s'])
                if with_view:
                    seen.append(r)
                print(f'pair {k + 1}: {"with" if with_view else "without"} the view '
                      f'{r["steps_per_s"]:.0f} steps/s {r if with_view else ""}', flush=True)
        r = in_run(args.in_run, args.window, Path(tmp))
    print(f'in one run: {r}', flush=True)
    m0, m1 = statistics.median(plain), statistics.median(live)
    # the headline: the median of each pair's ratio (the host's speed drifts between pairs)
    ratio = statistics.median(b / a for a, b in zip(plain, live))
    load = os.getloadavg()[0]
    cpu = ', '.join(str(r.get('live_cpu_s')) for r in seen)
    walls = ', '.join(f"{r['wall_s']:.1f}" for r in seen)
    text = (f'`.venv/bin/python bench/bench_live.py --pairs {args.pairs} --duration '
            f'{args.duration:g} --in-run {args.in_run:g}{" --viewer-idle" * args.viewer_idle}` on '
            f'{platform.machine()}, '
            f'{os.cpu_count()} CPUs, load average {load:.1f} at the end, '
            f'{time.strftime("%Y-%m-%d")}:\n\n'
            f'| lockstep paper_smc {args.duration:g} s, recorded | steps/s (median of '
            f'{args.pairs}) | runs |\n|---|---|---|\n'
            f'| without the view | {m0:.0f} | {", ".join(f"{x:.0f}" for x in plain)} |\n'
            f'| `--live`, a Foxglove client on every channel and a page | {m1:.0f} | '
            f'{", ".join(f"{x:.0f}" for x in live)} |\n\n'
            f'With the view: {100 * (ratio - 1):+.1f} % (the median of the pairs\' ratios; '
            f'pair by pair {", ".join(f"{100 * (b / a - 1):+.0f}" for a, b in zip(plain, live))}'
            f' %; target: within 5 %); the viewers got '
            f'{", ".join(str(r.get("foxglove_messages")) for r in seen)} Foxglove messages and '
            f'{", ".join(str(r.get("page_frames")) for r in seen)} page frames; the view\'s '
            f'process used {cpu} s of CPU in runs of {walls} s.')
    if r['connected'] and r['disconnected'] and r['ratios']:
        c0, c1 = statistics.median(r['disconnected']), statistics.median(r['connected'])
        text += (f'\n\nIn one `excavator run --live` of {args.in_run:g} s, a viewer (the same '
                 f'two) connected and disconnected every {args.window:g} s: '
                 f'{c1:.0f} steps/s connected ({", ".join(f"{x:.0f}" for x in r["connected"])})'
                 f', {c0:.0f} disconnected ({", ".join(f"{x:.0f}" for x in r["disconnected"])})'
                 f': {100 * (c1 / c0 - 1):+.1f} %; each connected window against the '
                 f'disconnected ones beside it: median '
                 f'{100 * (statistics.median(r["ratios"]) - 1):+.1f} % '
                 f'({", ".join(f"{100 * (x - 1):+.0f}" for x in r["ratios"])} %).')
    print(text)
    if not args.no_write:
        print(f'wrote {write_section(MARK, text)}')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
