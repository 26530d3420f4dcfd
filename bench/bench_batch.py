"""Speed of the vectorised batch path (excavator_control.batch) beside the single run.

    .venv/bin/python bench/bench_batch.py [--n 1000] [--duration 6] [--quick] [--no-write]

Scenarios are drawn like ``excavator sweep`` (masses/inertias ±30 %, soil ×0.5–2,
paper/jacobian, pose offset, sensor noise) at one control period (1 ms), so one batch
per worker. Reports scenario-steps per second (states answered × scenarios) for
1 and 2 worker processes, and the scalar ``offline.simulate`` steps per second, and
writes the section ``bench_batch`` of docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from sections import write_section  # noqa: E402

from excavator_control import batch, sweep  # noqa: E402
from excavator_control.offline import simulate  # noqa: E402
from excavator_control.params import load_preset  # noqa: E402

MARK = 'bench_batch'


def machine_info() -> str:
    try:
        load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    except OSError:
        load = '?'
    return (f'{os.cpu_count()} CPUs ({sweep._cpu_model()}), Python '
            f'{platform.python_version()}, numpy {np.__version__}; load average at start '
            f'{load}; numpy sin/cos = libm: {batch.LIBM_TRIG}, numpy tanh = libm: '
            f'{batch.LIBM_TANH}')


def scenarios(n: int, seed: int = 0) -> list:
    opts = dict(mass_range=0.3, soil_range=[0.5, 2.0], forms=['paper', 'jacobian'],
                periods=[0.001], pose_offset=0.01, base_pose=(0.1, -0.6, -1.2), noise_q=1e-4,
                noise_qd=1e-3)
    return [sweep.draw_scenario(sweep.scenario_seed(seed, i), opts) for i in range(n)]


def time_batch(preset: str, scs: list, duration: float, workers: int, tanh: str) -> dict:
    cfg = load_preset(preset, {'loop.duration': duration})
    plan_ = batch.build_plan(cfg)
    parts = [scs[i::workers] for i in range(workers)]
    t0 = time.perf_counter()
    res = batch.run_jobs([(cfg, p, plan_) for p in parts], workers=workers, tanh=tanh)
    el = time.perf_counter() - t0
    n_states = res[0].n_states
    sc_steps = len(scs) * n_states
    return dict(preset=preset, workers=workers, tanh=tanh, n=len(scs), states=n_states,
                elapsed=el, rate=sc_steps / el,
                diverged=int(sum(r.diverged.sum() for r in res)))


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--n', type=int, default=1000)
    ap.add_argument('--duration', type=float, default=6.0)
    ap.add_argument('--quick', action='store_true', help='n=200, duration 1 s, fewer cases')
    ap.add_argument('--no-write', action='store_true', help='do not touch docs/BENCHMARKS.md')
    ap.add_argument('--out', type=Path, default=ROOT / 'docs' / 'BENCHMARKS.md')
    a = ap.parse_args(argv)
    if a.quick:
        a.n, a.duration = 200, 1.0
    cmd = 'python bench/bench_batch.py' + ''.join(
        f' {x}' for x in (argv if argv is not None else sys.argv[1:]))
    info = machine_info()
    print(info)
    scs = scenarios(a.n)
    rows = []
    scalar = [time_scalar(p, a.duration) for p in ('paper_smc', 'paper_asmc', 'improved_asmc')]
    for s in scalar:
        print(f'scalar offline.simulate {s["preset"]}: {s["states"]} steps in '
              f'{s["elapsed"]:.3f} s = {s["rate"]:.3g} steps/s')
    cases = [('paper_smc', 1, 'libm'), ('paper_smc', 2, 'libm'), ('paper_asmc', 2, 'libm'),
             ('paper_asmc', 2, 'numpy'), ('improved_asmc', 2, 'libm'),
             ('improved_asmc', 2, 'numpy')]
    if a.quick:
        cases = [('paper_smc', 1, 'libm'), ('paper_smc', 2, 'libm'), ('improved_asmc', 2, 'libm')]
    for preset, w, tanh in cases:
        r = time_batch(preset, scs, a.duration, w, tanh)
        rows.append(r)
        sc = next(s for s in scalar if s['preset'] == preset)
        print(f'batch {preset:<14} workers {w} tanh {tanh:<5}: {r["n"]} x {r["states"]} '
              f'states in {r["elapsed"]:.2f} s = {r["rate"]:.3g} scenario-steps/s '
              f'({r["rate"] / sc["rate"]:.0f}x the single run)')
    lines = ['## Batch path (`bench/bench_batch.py`)', '',
             f'`{cmd.strip()}` — {a.n} scenarios × {a.duration:g} s at 1 ms '
             f'({a.n * (int(round(a.duration / 0.001)) + 1):.3g} scenario-steps per case), '
             'drawn like `excavator sweep` (masses/inertias ±30 %, soil ×0.5–2, paper/jacobian '
             'mixed, pose offset, sensor noise). Target ≥ 1e6 scenario-steps/s '
             f'({a.n} × {a.duration:g} s in ≤ {a.n * a.duration / 1000:g} s).', '',
             '| path | preset | workers | tanh | time [s] | scenario-steps/s | vs single run |',
             '|---|---|---:|---|---:|---:|---:|']
    for s in scalar:
        lines.append(f'| scalar `offline.simulate` | {s["preset"]} | 1 | libm | '
                     f'{s["elapsed"]:.3f} | {s["rate"]:.3g} | 1× |')
    for r in rows:
        sc = next(s for s in scalar if s['preset'] == r['preset'])
        lines.append(f'| batch | {r["preset"]} | {r["workers"]} | {r["tanh"]} | '
                     f'{r["elapsed"]:.2f} | {r["rate"]:.3g} | {r["rate"] / sc["rate"]:.0f}× |')
    best = max(r['rate'] for r in rows)
    lines += ['', f'Best: {best:.3g} scenario-steps/s; target 1e6: '
              f'{"met" if best >= 1e6 else "not met"}. tanh `libm` is bit-identical to the '
              'single run (default); `numpy` uses np.tanh (SVML on AVX-512, ≤ 2 ulp off), '
              'only ASMC uses tanh. The machine is shared: other jobs running at the same '
              'time slow the 2-worker figures.', '', info + f'; {time.strftime("%Y-%m-%d")}.']
    body = '\n'.join(lines)
    print()
    print(body)
    if not a.no_write:
        write_section(MARK, body, a.out)
        print(f'\nwritten to {a.out} (section {MARK})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
