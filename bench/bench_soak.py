"""A long realtime run: on time in every minute, every node's memory, the bag, its compression.

    .venv/bin/python bench/bench_soak.py [--minutes 30] [--period 0.001]
        [--preset improved_asmc] [--compression zstd] [--rt-priority N] [--keep DIR]
        [--no-write]

One ``excavator run --mode realtime`` of ``--minutes`` minutes at ``--period``, recorded
(chunks compressed with ``--compression``), with the sweep's sensor noise (0.1 mrad, 1 mrad/s)
on the plant. Every 5 s of wall time the bench reads the resident memory (VmRSS) of each
process of the run from /proc. At the end it reads summary.json: the share of commands on
time over the run and per minute of sim time (the plant's count), whether the bag holds
every published state. It then writes the same messages again with uncompressed chunks
(the recorder's ``SplitBagWriter``, 1 s splits), compares the bytes and analyses both bags
(``analysis.metrics_for_bag``): the figures must be equal.

Targets (issue: runs that last hours): >= 99 % on time over the run and in every minute;
each node's RSS within 5 MB of its value at minute 1; the bag complete; compressed >= 3x
smaller, the same report. Writes the section ``bench_soak`` of docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from sections import write_section  # noqa: E402

MARK = 'bench_soak'
EXCAVATOR = Path(sys.executable).with_name('excavator')
SAMPLE_S = 5.0


def children(pid: int) -> list[int]:
    """Every descendant of ``pid`` (from /proc/<pid>/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for task in Path(f'/proc/{p}/task').glob('*'):
            try:
                kids = [int(c) for c in (task / 'children').read_text().split()]
            except OSError:
                continue
            out += kids
            todo += kids
    return out


def proc_name(pid: int) -> str | None:
    """The node a process of the run is: ``__node:=`` of a spawned one, else the name a
    forked one gives itself (/proc/<pid>/comm)."""
    try:
        argv = Path(f'/proc/{pid}/cmdline').read_bytes().split(b'\0')
        for a in argv:
            if a.startswith(b'__node:='):
                return a[8:].decode()
        return Path(f'/proc/{pid}/comm').read_text().strip()
    except OSError:
        return None


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def rewrite(bag: Path, out: Path, compression: str) -> None:
    """The bag's messages, in order, written again as the recorder writes them (streamed)."""
    from rosbags.highlevel import AnyReader
    from bench_compression import write_as_recorder
    from excavator_control.messages import bagio
    with AnyReader([bag], default_typestore=bagio.TYPESTORE) as r:
        write_as_recorder(out, {c.topic: c.msgtype for c in r.connections},
                          ((c.topic, t, bytes(d)) for c, t, d in r.messages()), compression)


def metadata_cost(counts: tuple[int, ...] = (60, 1800, 3600)) -> list[tuple[int, float, float]]:
    """The recorder's rewrite of metadata.yaml after its n-th split (1 s each: a minute, half
    an hour, an hour): ``(n, ms as BagMetadata writes it, ms dumping the whole document)``,
    with ten topics per split as the loop records."""
    from excavator_control.messages import bagio
    from excavator_control.messages.bagtools import BagMetadata, FileSummary
    topics = [bagio.topic_entry(f'/topic_{i}', 'sensor_msgs/msg/JointState', [], '', 1000,
                                'cdr') for i in range(10)]
    out = []
    with tempfile.TemporaryDirectory() as d:
        for n in counts:
            meta = BagMetadata('mcap')
            rows = [(f'bag_{i}.mcap', i * 10**9, i * 10**9 + 999_000_000, 6000)
                    for i in range(n)]
            for r in rows:
                meta.add(FileSummary(*r, topics))
            t0 = time.perf_counter()
            meta.write(Path(d))
            t1 = time.perf_counter()
            whole = [dict(e, message_count=1000 * n) for e in topics]
            bagio.write_metadata_doc(Path(d) / 'whole.yaml',
                                     bagio.rosbag2_metadata('mcap', rows, whole))
            out.append((n, 1e3 * (t1 - t0), 1e3 * (time.perf_counter() - t1)))
    return out


def same_report(a: dict, b: dict) -> bool:
    """The two bags' metrics equal, but for the bag's path and label."""
    def text(m: dict) -> str:
        return json.dumps({k: v for k, v in m.items() if k not in ('bag', 'label')},
                          sort_keys=True, default=str)
    return text(a) == text(b)


def du(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob('*') if p.is_file())


def soak(a: argparse.Namespace, out: Path) -> dict:
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    duration = 60.0 * a.minutes
    cmd = [str(EXCAVATOR), 'run', '--preset', a.preset, '--mode', 'realtime',
           '--set', f'loop.period={a.period}', '--set', f'loop.duration={duration}',
           '--set', 'plant.noise_q=1e-4', '--set', 'plant.noise_qd=1e-3',
           '--compression', a.compression, '--no-progress', '--out', str(out),
           *(['--rt-priority', str(a.rt_priority)] if a.rt_priority else [])]
    print(' '.join(cmd[1:]), flush=True)
    samples: list[tuple[float, dict[str, int]]] = []
    log = open(out.parent / 'soak.log', 'w')
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        nxt = t0
        while p.poll() is None:
            now = time.monotonic()
            if now >= nxt:
                nxt += SAMPLE_S
                row = {'launcher': rss_kb(p.pid) or 0}
                for c in children(p.pid):
                    name, r = proc_name(c), rss_kb(c)
                    if name and r:
                        row[name] = r
                samples.append((now - t0, row))
                if len(samples) % 12 == 0:
                    print(f'{(now - t0) / 60:5.1f} min  ' + '  '.join(
                        f'{k} {v / 1024:.1f} MB' for k, v in sorted(row.items())), flush=True)
            time.sleep(min(0.5, max(0.0, nxt - time.monotonic())))
    finally:
        if p.poll() is None:
            p.terminate()
            p.wait(30)
        log.close()
    wall = time.monotonic() - t0
    summary = json.loads((out / 'summary.json').read_text())
    return {'cmd': ' '.join(cmd[1:]), 'code': p.returncode, 'wall_s': wall,
            'samples': samples, 'summary': summary}


def rss_drift(samples: list[tuple[float, dict[str, int]]], start: float, end: float
              ) -> dict[str, tuple[float, float, float]]:
    """Per process: (RSS at minute 1 of the loop, largest departure from it up to the loop's
    end, RSS at that end), MB. After the loop the launcher reads the bag for its summary."""
    out = {}
    names = sorted({k for _, row in samples for k in row})
    for n in names:
        series = [(t, row[n]) for t, row in samples
                  if n in row and start + 60.0 <= t <= end]
        if not series:
            continue
        ref = series[0][1]
        drift = max(abs(v - ref) for _, v in series)
        out[n] = (ref / 1024, drift / 1024, series[-1][1] / 1024)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--minutes', type=float, default=30.0)
    ap.add_argument('--period', type=float, default=0.001)
    ap.add_argument('--preset', default='improved_asmc')
    ap.add_argument('--compression', default='zstd', choices=('zstd', 'lz4'))
    ap.add_argument('--rt-priority', type=int, default=0,
                    help="excavator run's: plant and controller with SCHED_FIFO priority N")
    ap.add_argument('--keep', type=Path, default=None, help='keep the run in this directory')
    ap.add_argument('--no-write', action='store_true', help='do not touch docs/BENCHMARKS.md')
    a = ap.parse_args(argv)

    def stop(signum: int, frame: object) -> None:   # the run is stopped (finally), then exit
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)     # also when started in the background (SIGINT ignored)
    meta = metadata_cost()
    print('metadata.yaml rewrite: ' + ', '.join(
        f'{n} splits {new:.1f} ms (whole dump {old:.0f} ms)' for n, new, old in meta), flush=True)
    tmp = Path(tempfile.mkdtemp(prefix='soak-'))
    try:
        base = a.keep or tmp
        base.mkdir(parents=True, exist_ok=True)
        r = soak(a, base / 'run')
        s = r['summary']
        timing, rec = s.get('timing') or {}, s.get('recording') or {}
        per_min = timing.get('on_time_per_minute') or []
        start = timing.get('wall_to_plant_done_s', 0.0) - (timing.get('loop_wall_s') or 0.0)
        drift = rss_drift(r['samples'], start, start + (timing.get('loop_wall_s') or 0.0))
        bag = base / 'run' / 'bag'
        plain = tmp / 'plain'
        t1 = time.monotonic()
        rewrite(bag, plain, 'none')
        rewrite_s = time.monotonic() - t1
        from excavator_control import analysis
        t1 = time.monotonic()
        m_c = analysis.metrics_for_bag(bag)
        analyse_s = time.monotonic() - t1
        m_p = analysis.metrics_for_bag(plain)
        same = same_report(m_c, m_p)
        b_c, b_p = du(bag), du(plain)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    on_time = timing.get('on_time') or 0.0
    worst = min(per_min) if per_min else math.nan
    nodes = {k: v for k, v in drift.items() if k != 'launcher'}
    node_ok = all(d <= 5.0 for _, d, _ in nodes.values())
    ok = dict(on_time=on_time >= 0.99 and worst >= 0.99, rss=node_ok,
              complete=bool(rec.get('complete')), ratio=b_p >= 3 * b_c, same=same)

    def yes(f: bool) -> str:
        return 'met' if f else '**not met**'
    dur = 60.0 * a.minutes
    rows = '\n'.join(f'| {n} | {ref:.1f} | {d:.2f} | {last:.1f} |'
                     for n, (ref, d, last) in sorted(drift.items()))
    lines = [
        '## A long realtime run (`bench/bench_soak.py`)', '',
        f'`.venv/bin/python bench/bench_soak.py --minutes {a.minutes:g} --period {a.period:g} '
        f'--preset {a.preset} --compression {a.compression}'
        f'{f" --rt-priority {a.rt_priority}" if a.rt_priority else ""}` — `excavator {r["cmd"]}`; '
        f'{time.strftime("%Y-%m-%d %H:%M")}, {platform.machine()}, {os.cpu_count()} CPUs, '
        f'load average {os.getloadavg()[0]:.2f} at the end.', '',
        '| figure | measured | target |', '|---|---|---|',
        f'| exit status | {r["code"]} ({s.get("status")}) | 0 |',
        f'| commands on time, whole run | {on_time:.3%} ({timing.get("late_steps")} late, '
        f'{timing.get("missed_steps")} missed of {timing.get("steps")}) | >= 99 %: '
        f'{yes(on_time >= 0.99)} |',
        f'| on time, worst minute of {len(per_min)} | {worst:.3%} (minute '
        f'{per_min.index(worst) + 1 if per_min else "-"}; median '
        f'{sorted(per_min)[len(per_min) // 2] if per_min else math.nan:.3%}) | >= 99 %: '
        f'{yes(worst >= 0.99)} |',
        f'| largest RSS departure from minute 1, any node | '
        f'{max((d for _, d, _ in nodes.values()), default=math.nan):.2f} MB | <= 5 MB: '
        f'{yes(node_ok)} |',
        f'| bag holds every published state | {rec.get("states_in_bag")} of '
        f'{rec.get("states_published")} | {yes(ok["complete"])} |',
        f'| bag, {a.compression} chunks | {b_c / 1e6:.1f} MB, {b_c / dur / 1e3:.1f} kB/s | |',
        f'| the same messages, uncompressed chunks | {b_p / 1e6:.1f} MB, '
        f'{b_p / dur / 1e3:.1f} kB/s: {b_p / b_c:.2f}x | >= 3x: {yes(ok["ratio"])} |',
        f'| both bags analysed (`metrics_for_bag`) | '
        f'{"equal" if same else "**different**"} ({analyse_s:.0f} s each; rewrite '
        f'{rewrite_s:.0f} s) | equal |', '',
        'Resident memory per process (from /proc every 5 s; minute 1 = 60 s after the loop '
        'started):', '',
        '| process | RSS at minute 1 [MB] | largest departure [MB] | at the end [MB] |',
        '|---|---:|---:|---:|', rows, '',
        'On time per minute: ' + ', '.join(f'{x:.2%}' for x in per_min) + '.', '',
        "The recorder's rewrite of metadata.yaml after a split (`bagtools.BagMetadata`), "
        'against a dump of the whole document, ten topics per split: ' + ', '.join(
            f'after {n} splits {new:.1f} ms ({old:.0f} ms)' for n, new, old in meta) + '.', '']
    body = '\n'.join(lines)
    print('\n' + body)
    if not a.no_write:
        print(f'written to {write_section(MARK, body)} (section {MARK})')
    return 0 if all(ok.values()) and r['code'] == 0 else 1


if __name__ == '__main__':
    sys.exit(main())
