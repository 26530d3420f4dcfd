"""Speed of the compiled batch (excavator_control.sim.batch) beside the interpreted single run.

    .venv/bin/python bench/bench_batch.py [--n 1000] [--duration 6] [--repeat 3] [--quick]
                                          [--no-write]

Scenarios are drawn like ``excavator sweep`` (masses/inertias ±30 %, soil ×0.5–2,
paper/jacobian, pose offset, sensor noise) at one control period (1 ms). Reports, in one
run: the compile time of the kernel (a fresh process with an empty cache) and its load
time from the cache (a fresh process), the interpreted single run (``offline.simulate``,
steps/s), the batch on 1 and 2 numba threads (scenario-steps/s: states answered ×
scenarios; the kernel compiled and loaded before the timing; the fastest of
``--repeat`` runs, each run's rate, CPU time per scenario-step and load average beside
it), and a small sweep on the
threads against a ``LocalCluster`` of 2 worker processes. Writes the section
``bench_batch`` of docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from sections import write_section  # noqa: E402

from excavator_control.sim import batch  # noqa: E402
from excavator_control.tools import sweep  # noqa: E402
from excavator_control.sim.offline import simulate  # noqa: E402
from excavator_control.core.params import load_preset  # noqa: E402

MARK = 'bench_batch'
TARGET = 1.5e6
WARM = ("import time; t0 = time.perf_counter(); from excavator_control.sim import batch; "
        't1 = time.perf_counter(); batch.warm_kernel(); '
        'print(t1 - t0, time.perf_counter() - t1)')


def machine_info() -> str:
    try:
        load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    except OSError:
        load = '?'
    import numba
    return (f'{os.cpu_count()} CPUs ({sweep._cpu_model()}), Python '
            f'{platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}; '
            f'load average at start {load}')


def scenarios(n: int, seed: int = 0) -> list:
    opts = dict(mass_range=0.3, soil_range=[0.5, 2.0], forms=['paper', 'jacobian'],
                periods=[0.001], pose_offset=0.01, base_pose=(0.1, -0.6, -1.2), noise_q=1e-4,
                noise_qd=1e-3)
    return [sweep.draw_scenario(sweep.scenario_seed(seed, i), opts) for i in range(n)]


def compile_times() -> dict:
    """(import, compile) in a process with an empty cache, then (import, load) from it."""
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=tmp)
        out = []
        for _ in range(2):
            r = subprocess.run([sys.executable, '-c', WARM], env=env, capture_output=True,
                               text=True, check=True, cwd=ROOT)
            out.append([float(x) for x in r.stdout.split()])
    return dict(import_s=out[0][0], compile_s=out[0][1], load_s=out[1][1])


def time_batch(preset: str, scs: list, duration: float, threads: int, repeat: int = 1) -> dict:
    """The batch ``repeat`` times: the fastest run's time and rate, every rate, and the CPU
    time of the process per scenario-step (all threads; of the fastest run)."""
    from excavator_control.sim import compiled
    cfg = load_preset(preset, {'loop.duration': duration})
    compiled.set_threads(threads)
    batch.warm_kernel()
    batch.simulate_batch(cfg, scs[:2])          # plan and reference table cached
    runs = []
    for _ in range(repeat):
        load = os.getloadavg()[0]
        c0 = time.process_time()
        t0 = time.perf_counter()
        res = batch.simulate_batch(cfg, scs)
        el = time.perf_counter() - t0
        runs.append((el, time.process_time() - c0, load))
    steps = len(scs) * res.n_states
    el, cpu, load = min(runs)
    return dict(preset=preset, threads=threads, n=len(scs), states=res.n_states, elapsed=el,
                rate=steps / el, rates=[steps / r[0] for r in runs], cpu_us=cpu / steps * 1e6,
                load=load, diverged=int(res.diverged.sum()))


def time_scalar(preset: str, duration: float, repeat: int = 3) -> dict:
    cfg = load_preset(preset, {'loop.duration': duration})
    plan_ = batch.build_plan(cfg)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        log, _ = simulate(cfg, plan_)
        times.append(time.perf_counter() - t0)
    el = statistics.median(times)
    return dict(preset=preset, states=len(log.t_ns), elapsed=el, rate=len(log.t_ns) / el)


def time_cluster(n: int) -> dict:
    """A sweep of n scenarios × 3 presets on the threads, then on a LocalCluster."""
    base = [str(Path(sys.executable).parent / 'excavator'), 'sweep', '--n', str(n), '--quiet',
            '--no-plots', '--seed', '3']
    from distributed import LocalCluster
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run(base + ['--out', f'{tmp}/threads'], check=True, stdout=subprocess.DEVNULL)
        t_threads = time.perf_counter() - t0
        t0 = time.perf_counter()
        with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, host='127.0.0.1',
                          dashboard_address=None) as c:
            t_up = time.perf_counter() - t0
            subprocess.run(base + ['--out', f'{tmp}/dask', '--scheduler', c.scheduler_address],
                           check=True, stdout=subprocess.DEVNULL)
        t_dask = time.perf_counter() - t0
        same = (Path(f'{tmp}/threads/sweep.json').read_text().split('"scenarios"')[1]
                == Path(f'{tmp}/dask/sweep.json').read_text().split('"scenarios"')[1])
    return dict(n=n, threads=t_threads, cluster=t_dask, startup=t_up, same=same)


def minimal_inputs(scs: list, duration: float) -> tuple:
    """The packs, initial states and reference table of ``scs`` for paper_smc at 1 ms, as
    the batch builds them (:func:`batch.simulate_batch`)."""
    from excavator_control.core import kernel as K
    cfg = load_preset('paper_smc', {'loop.duration': duration, 'loop.period': 0.001})
    p, mn, ref, _ = batch._prepared(cfg, None)
    geo, pp = cfg.machine, cfg.plant
    mp = np.array([batch._plant_pack(geo, sc.mass_scale, sc.inertia_scale) for sc in scs])
    sp = np.array([K.soil_pack(geo, cfg.soil, cfg.planner, sc.soil_scale, sc.soil_form)
                   for sc in scs])
    sn = np.array([K.soil_pack(geo, cfg.soil, cfg.planner, 1.0, sc.soil_form) for sc in scs])
    x0 = np.array([list(sc.initial_position or pp.initial_position) + [0.0] * 3 for sc in scs])
    return p, mn, sn, mp, sp, x0, np.ascontiguousarray(ref), 0.001


def time_vs_minimal(n: int, repeat: int) -> dict:
    """``excavator sweep --n N --controllers paper_smc --periods 0.001`` as a whole command
    (a warm cache: run once before) and the minimal kernel (:mod:`minimal_kernel`) on the
    same scenarios on 2 threads, alternately ``repeat`` times; the fastest of each, and
    improved_asmc's whole command beside them."""
    import minimal_kernel as mk
    from excavator_control.sim import compiled
    exe = str(Path(sys.executable).parent / 'excavator')
    duration = 7.0
    states = int(round(duration / 0.001)) + 1
    scs = [sweep.draw_scenario(sweep.scenario_seed(0, i), dict(
        mass_range=0.3, soil_range=[0.5, 2.0], forms=['paper', 'jacobian'], periods=[0.001],
        pose_offset=0.01, base_pose=(0.1, -0.6, -1.2), noise_q=1e-4, noise_qd=1e-3))
        for i in range(n)]
    args = minimal_inputs(scs, duration)
    compiled.set_threads(2)
    mk.warm(*args)
    out = np.zeros((n, 6))

    def whole(preset: str) -> float:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run([exe, 'sweep', '--n', str(n), '--controllers', preset, '--periods',
                            '0.001', '--quiet', '--out', tmp], check=True,
                           stdout=subprocess.DEVNULL, cwd=ROOT)
            return time.perf_counter() - t0

    cfg = load_preset('paper_smc', {'loop.duration': duration, 'loop.period': 0.001})
    batch.warm_kernel()
    batch.simulate_batch(cfg, scs[:2])      # plan and reference table cached
    import dataclasses
    quiet = [dataclasses.replace(sc, noise_q=0.0, noise_qd=0.0) for sc in scs]

    def timed(f) -> float:
        t0 = time.perf_counter()
        f()
        return time.perf_counter() - t0

    whole('paper_smc')                      # the cache warm, the files in the page cache
    runs: dict[str, list] = {k: [] for k in ('sweep', 'minimal', 'improved', 'batch',
                                             'quiet')}
    for _ in range(repeat):
        runs['sweep'].append(whole('paper_smc'))
        runs['minimal'].append(timed(lambda: mk.run_minimal(*args, out)))
        runs['batch'].append(timed(lambda: batch.simulate_batch(cfg, scs)))
        runs['quiet'].append(timed(lambda: batch.simulate_batch(cfg, quiet)))
        runs['improved'].append(whole('improved_asmc'))
    steps = n * states
    best = {k: min(v) for k, v in runs.items()}
    return dict(n=n, steps=steps, runs=runs, best=best,
                rate={k: steps / v for k, v in best.items()},
                ratio=best['minimal'] / best['sweep'],
                ratios=[m / s for m, s in zip(runs['minimal'], runs['sweep'])])


def vs_minimal_section(r: dict, cmd: str, info: str) -> str:
    rows = ['## A sweep against the minimal kernel (`bench/bench_batch.py --vs-minimal`)', '',
            f'`{cmd}` — `excavator sweep --n {r["n"]} --controllers paper_smc --periods 0.001'
            ' --quiet` as a whole command (process start, plan, compiled kernel loaded from a '
            'warm cache, noise, metrics, report and plots) against `bench/minimal_kernel.py` '
            '(the paper SMC and one RK4 step per scenario-step, nothing else, 2 threads) on '
            f'the same {r["n"]} scenarios × 7001 states, run alternately; the fastest of each '
            '(every run in the last column). Target: the sweep ≥ 75 % of the minimal kernel.',
            '', '| what | time [s] | scenario-steps/s | all runs [s] |', '|---|---:|---:|---|']
    names = {'sweep': '`excavator sweep`, paper_smc', 'minimal': 'minimal kernel',
             'improved': '`excavator sweep`, improved_asmc',
             'batch': 'in this process: `batch.simulate_batch` (the sweep\'s batch)',
             'quiet': 'in this process: the same scenarios without sensor noise'}
    for k in ('sweep', 'batch', 'quiet', 'minimal', 'improved'):
        rows.append(f'| {names[k]} | {r["best"][k]:.2f} | {r["rate"][k]:.3g} | '
                    f'{", ".join(f"{x:.2f}" for x in r["runs"][k])} |')
    met = 'met' if r['ratio'] >= 0.75 else 'not met'
    b = r['best']
    rows += ['', f'The sweep at {100 * r["ratio"]:.0f} % of the minimal kernel ({met}; run by '
             f'run {", ".join(f"{100 * x:.0f}" for x in r["ratios"])} %). Where the sweep\'s '
             f'time goes (fastest runs): the kernel with its metrics and checks '
             f'{b["quiet"]:.2f} s against the minimal kernel\'s {b["minimal"]:.2f} s; the '
             f'sensor noise (drawn in the kernel\'s threads by numba\'s numpy Generator, and '
             f'read) {b["batch"] - b["quiet"]:+.2f} s; the process around the batch '
             f'(start-up, imports, the compiled kernel loaded, the report and its figures)'
             f' {b["sweep"] - b["batch"]:+.2f} s. {info}; '
             f'{time.strftime("%Y-%m-%d %H:%M")}.']
    return '\n'.join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, default=1000)
    ap.add_argument('--duration', type=float, default=6.0)
    ap.add_argument('--cluster-n', type=int, default=150,
                    help='scenarios of the threads-vs-LocalCluster sweep (0: skip it)')
    ap.add_argument('--repeat', type=int, default=3,
                    help='timed batches per case (the fastest is reported, with all of them)')
    ap.add_argument('--quick', action='store_true', help='n=200, duration 1 s, no cluster')
    ap.add_argument('--no-write', action='store_true', help='do not touch docs/BENCHMARKS.md')
    ap.add_argument('--out', type=Path, default=ROOT / 'docs' / 'BENCHMARKS.md')
    ap.add_argument('--vs-minimal', type=int, default=0, metavar='N',
                    help='instead: excavator sweep --n N (paper_smc, 1 ms) as a whole command '
                    'against bench/minimal_kernel.py on the same scenarios (section '
                    'bench_vs_minimal)')
    a = ap.parse_args(argv)
    cmd = 'python bench/bench_batch.py' + ''.join(
        f' {x}' for x in (argv if argv is not None else sys.argv[1:]))
    if a.vs_minimal:
        info = machine_info()
        print(info)
        r = time_vs_minimal(a.vs_minimal, a.repeat)
        body = vs_minimal_section(r, cmd.strip(), info)
        print(body)
        if not a.no_write:
            write_section('bench_vs_minimal', body, a.out)
        return 0
    if a.quick:
        a.n, a.duration, a.cluster_n = 200, 1.0, 0
    info = machine_info()
    print(info)
    ct = compile_times()
    print(f'compile (empty cache, fresh process) {ct["compile_s"]:.1f} s; load from the cache '
          f'{ct["load_s"]:.2f} s; import compiled {ct["import_s"]:.2f} s')
    scs = scenarios(a.n)
    scalar = [time_scalar(p, a.duration) for p in ('paper_smc', 'improved_asmc')]
    for s in scalar:
        print(f'interpreted offline.simulate {s["preset"]}: {s["states"]} steps in '
              f'{s["elapsed"]:.3f} s = {s["rate"]:.3g} steps/s')
    rows = []
    for preset in ('paper_smc', 'improved_asmc'):
        for th in (1, 2):
            r = time_batch(preset, scs, a.duration, th, a.repeat)
            rows.append(r)
            sc = next(s for s in scalar if s['preset'] == preset)
            print(f'batch {preset:<14} threads {th}: {r["n"]} x {r["states"]} states in '
                  f'{r["elapsed"]:.2f} s = {r["rate"]:.3g} scenario-steps/s '
                  f'({r["rate"] / sc["rate"]:.0f}x the interpreted single run; all runs '
                  f'{", ".join(f"{x:.3g}" for x in r["rates"])}; CPU {r["cpu_us"]:.2f} us per '
                  f'scenario-step; load {r["load"]:.2f})')
    cl = time_cluster(a.cluster_n) if a.cluster_n else None
    if cl:
        print(f'sweep of {cl["n"]} x 3 presets: threads {cl["threads"]:.1f} s, LocalCluster '
              f'(2 processes) {cl["cluster"]:.1f} s incl. start-up {cl["startup"]:.1f} s; '
              f'same results {cl["same"]}')
    after = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    lines = ['## Batch path (`bench/bench_batch.py`)', '',
             f'`{cmd.strip()}` — {a.n} scenarios × {a.duration:g} s at 1 ms '
             f'({a.n * (int(round(a.duration / 0.001)) + 1):.3g} scenario-steps per case), '
             'drawn like `excavator sweep` (masses/inertias ±30 %, soil ×0.5–2, paper/jacobian '
             'mixed, pose offset, sensor noise); the compiled kernel '
             '(`excavator_control/sim/compiled.py`), loaded before the timing. Target ≥ '
             f'{TARGET:.2g} scenario-steps/s. Batch rows: the fastest of {a.repeat} runs (all '
             'of them in the last column); CPU: the process\'s CPU time per scenario-step, all '
             'threads, the sensor-noise draws included (2 free cores give at most 2 / CPU); '
             'load: the 1-minute load average before that run.', '',
             '| path | preset | threads | time [s] | steps/s | vs interpreted single run | '
             'CPU [us/step] | load | all runs [steps/s] |',
             '|---|---|---:|---:|---:|---:|---:|---:|---|']
    for s in scalar:
        lines.append(f'| interpreted `offline.simulate` (single run) | {s["preset"]} | 1 | '
                     f'{s["elapsed"]:.3f} | {s["rate"]:.3g} | 1× | | | |')
    for r in rows:
        sc = next(s for s in scalar if s['preset'] == r['preset'])
        ok = '' if r['threads'] < 2 else (' (met)' if r['rate'] >= TARGET else ' (not met)')
        lines.append(f'| compiled batch | {r["preset"]} | {r["threads"]} | {r["elapsed"]:.2f} | '
                     f'{r["rate"]:.3g}{ok} | {r["rate"] / sc["rate"]:.0f}× | '
                     f'{r["cpu_us"]:.2f} | {r["load"]:.2f} | '
                     f'{", ".join(f"{x:.3g}" for x in r["rates"])} |')
    lines += ['', f'Compilation, in a fresh process with an empty cache: {ct["compile_s"]:.1f} s; '
              f'loading the compiled kernel from the cache in a fresh process: '
              f'{ct["load_s"]:.2f} s (importing numba and the module: {ct["import_s"]:.2f} s).']
    if cl:
        lines += ['', f'Local sweep of {cl["n"]} scenarios × 3 presets (`excavator sweep --n '
                  f'{cl["n"]} --seed 3`): on the threads of the process {cl["threads"]:.1f} s, '
                  f'on a LocalCluster of 2 worker processes {cl["cluster"]:.1f} s (start-up '
                  f'{cl["startup"]:.1f} s included); identical results: {cl["same"]}.']
    lines += ['', info + f', at the end {after}; {time.strftime("%Y-%m-%d %H:%M")}. The machine '
              'is shared: other jobs running at the same time lower every figure (see the load '
              'averages).']
    body = '\n'.join(lines)
    print()
    print(body)
    if not a.no_write:
        write_section(MARK, body, a.out)
        print(f'\nwritten to {a.out} (section {MARK})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
