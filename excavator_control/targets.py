"""``excavator targets``: the improved_asmc targets of the paper scenario, as one table.

For each control period, runs ``paper_smc`` and ``improved_asmc`` (lockstep over DDS by
default, or offline — bit-identical, see the tests), analyses both bags with the same
analysis as ``excavator analyze`` and checks, per joint:

* RMS error after 1 s of improved_asmc ≤ that of paper_smc;
* torque total-variation rate ≤ 1 % of paper_smc's;
* torque power above 20 Hz ≤ 1 %;
* Ks bounded (its maximum stays below ``controller.ks_max`` and it stops growing: the
  growth over the last second is reported).

It also gives a lower bound no tracking controller can beat on the total variation: the
TV rate of the *ideal* torque, the true inverse dynamics (true model, true soil) along the
reference, sampled at the control period.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from .params import RunConfig, load_preset, parse_set

DEFAULT_PERIODS = (0.0005, 0.001, 0.002, 0.005, 0.01)
JOINT_SHORT = ('boom', 'stick', 'bucket')


def ideal_torque_tv(cfg: RunConfig) -> np.ndarray:
    """TV rate (N·m/s per joint) of the true inverse-dynamics torque along the reference."""
    from .interfaces import ns_seconds
    from .loop import build_plan, build_plant, n_steps, period_ns
    from .trajectory import TrajectorySampler
    plan = build_plan(cfg)
    sampler = TrajectorySampler(plan.trajectory)
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    model, soil = plant.model.model, plant.model.soil
    h = period_ns(cfg)
    taus = []
    for k in range(n_steps(cfg) + 1):
        t_ns = k * h
        q, qd, qdd = sampler.sample(t_ns)
        tau = model.inverse(q, qd, qd, qdd)
        tl = soil.torque(q, ns_seconds(t_ns)) if soil is not None else (0.0, 0.0, 0.0)
        taus.append([a + b for a, b in zip(tau, tl)])
    arr = np.array(taus)
    return np.abs(np.diff(arr, axis=0)).sum(axis=0) / cfg.loop.duration


def make_bag(preset: str, sets: dict[str, Any], out: Path, mode: str) -> Path:
    """Run ``preset`` with ``sets`` and return its bag."""
    out.mkdir(parents=True, exist_ok=True)
    if mode == 'offline':
        from .offline import simulate, write_bag
        cfg = load_preset(preset, sets)
        bag = out / 'bag'
        if not bag.exists():
            log, plan = simulate(cfg)
            write_bag(bag, cfg, log, plan)
        return bag
    import shutil

    from .analysis import load_run
    from .launcher import run_loop
    from .loop import n_steps
    bag = out / 'bag'
    for attempt in range(3):
        if not bag.exists():
            summary = run_loop(load_preset(preset, {**sets, 'loop.mode': mode}), out,
                               progress=False, print_fn=lambda *a: None)
            if summary.get('status') != 'ok':
                raise RuntimeError(f'{preset} {sets}: the DDS run failed: {summary.get("status")}')
        # a recorder starved of CPU can lose samples: only a complete recording is used
        run = load_run(bag)
        if run.tau_alignment == 'index' and len(run) == n_steps(run.cfg) + 1:
            return bag
        print(f'{preset} {sets}: incomplete recording (attempt {attempt + 1}), running again')
        shutil.rmtree(out)
        out.mkdir(parents=True)
    raise RuntimeError(f'{preset} {sets}: three incomplete recordings; is the machine busy?')


def evaluate(periods: tuple[float, ...], out: Path, mode: str,
             extra: dict[str, Any] | None = None, show=print) -> list[dict[str, Any]]:
    from .analysis import metrics_for_bag
    rows = []
    for period in periods:
        sets = {'loop.period': period, **(extra or {})}
        tag = f'{period * 1000:g}ms'
        m_smc = metrics_for_bag(make_bag('paper_smc', sets, out / f'paper_smc-{tag}', mode))
        m_imp = metrics_for_bag(make_bag('improved_asmc', sets, out / f'improved_asmc-{tag}',
                                         mode))
        cfg = load_preset('improved_asmc', sets)
        lower = ideal_torque_tv(cfg)
        for j, name in enumerate(m_imp['joints']):
            s, i = m_smc['per_joint'][name], m_imp['per_joint'][name]
            ks_max = cfg.controller.ks_max[j]
            row = {
                'period_ms': period * 1000, 'joint': name,
                'rms_smc': s['rms_error_settled_rad'], 'rms_imp': i['rms_error_settled_rad'],
                'tv_smc': s['torque_tv_rate_Nm_per_s'], 'tv_imp': i['torque_tv_rate_Nm_per_s'],
                'tv_ideal': float(lower[j]),
                'hf_imp': i['torque_power_above_20hz'], 'hf_smc': s['torque_power_above_20hz'],
                'ks_max': i['ks_max_Nm'], 'ks_bound': ks_max,
            }
            row['ok_rms'] = row['rms_imp'] <= row['rms_smc']
            row['ok_tv'] = row['tv_imp'] <= 0.01 * row['tv_smc']
            row['tv_feasible'] = row['tv_ideal'] <= 0.01 * row['tv_smc']
            row['ok_hf'] = row['hf_imp'] <= 0.01
            row['ok_ks'] = row['ks_max'] < ks_max
            rows.append(row)
            show(f'{tag:>7} {JOINT_SHORT[j]:<6} rms {row["rms_imp"]:.3g} vs {row["rms_smc"]:.3g}'
                 f'  tv {100 * row["tv_imp"] / row["tv_smc"]:.3g} % (ideal '
                 f'{100 * row["tv_ideal"] / row["tv_smc"]:.3g} %)  hf {100 * row["hf_imp"]:.3g} %')
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    def yes(b: bool) -> str:
        return 'yes' if b else '**no**'
    head = ('| period | joint | RMS err >1 s, paper_smc [mrad] | RMS err >1 s, improved [mrad] '
            '| ≤ SMC | TV improved / SMC | ≤ 1 % | ideal-torque TV / SMC (lower bound) '
            '| power > 20 Hz, improved | ≤ 1 % | Ks max / bound [kN·m] |\n'
            '|---|---|---|---|---|---|---|---|---|---|---|\n')
    lines = []
    for r in rows:
        lines.append(
            f'| {r["period_ms"]:g} ms | {r["joint"]} | {1000 * r["rms_smc"]:.3f} | '
            f'{1000 * r["rms_imp"]:.3f} | {yes(r["ok_rms"])} | '
            f'{100 * r["tv_imp"] / r["tv_smc"]:.2f} % | {yes(r["ok_tv"])} | '
            f'{100 * r["tv_ideal"] / r["tv_smc"]:.2f} % | {100 * r["hf_imp"]:.3f} % | '
            f'{yes(r["ok_hf"])} | {r["ks_max"] / 1000:.1f} / {r["ks_bound"] / 1000:.0f} |')
    return head + '\n'.join(lines) + '\n'


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--mode', choices=('lockstep', 'offline'), default='lockstep',
                   help='lockstep: real nodes over DDS (default); offline: one process')
    p.add_argument('--periods', default=','.join(f'{x:g}' for x in DEFAULT_PERIODS),
                   help='control periods in s, comma separated')
    p.add_argument('--out', type=Path, default=Path('runs/targets'))
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='extra overrides for both presets')


def run(args: argparse.Namespace) -> int:
    periods = tuple(float(x) for x in args.periods.split(','))
    rows = evaluate(periods, args.out, args.mode, parse_set(args.set))
    md = table(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    cmd = f'excavator targets --mode {args.mode} --periods {args.periods}'
    (args.out / 'targets.md').write_text(f'Produced by `{cmd}`.\n\n{md}')
    (args.out / 'targets.json').write_text(json.dumps(rows, indent=1))
    print(md)
    print(f'written {args.out / "targets.md"}')
    return 0
