"""``excavator sweep``: Monte Carlo robustness sweep of the controllers (compiled batch path).

For N scenarios (the same N for every controller, so the comparison is paired), each
drawn from its own seed, the closed loop of every controller preset is run with
:mod:`excavator_control.sim.batch` (the kernel compiled, bit-identical to ``excavator
offline``), locally or on a Dask cluster (``--scheduler``, docs/sweep/CLUSTER.md), and the
report
gives per controller the success rate with a 95 % Wilson interval, the distributions
of the tip errors and of the chattering, and the worst cases with the command that
replays each as a single run.

What a scenario varies (drawn in this order from ``numpy.random.default_rng(seed_i)``,
``seed_i = SeedSequence([--seed, i]).generate_state(1)[0]``; values rounded so that the
replay command is short and exact):

* masses of boom, stick, bucket × U(1 − r, 1 + r) each, r = 0.3, 4 decimals (plant only):
  ``plant.mass_scale``;
* inertias × U(0.7, 1.3) each, 4 decimals (plant only): ``plant.inertia_scale``;
* soil force × log-uniform on [0.5, 2], 4 decimals (plant only): ``plant.soil_scale``;
* soil-torque form, uniform over {paper, jacobian} (plant and controller): ``soil.form``;
* control period, uniform over {0.5, 1, 2, 5, 10} ms: ``loop.period``;
* initial pose = preset pose + U(−0.01, 0.01) rad per joint, 6 decimals:
  ``plant.initial_position``;
* sensor noise: Gaussian, std 1e-4 rad and 1e-3 rad/s, seeded with ``seed_i``:
  ``plant.noise_q``, ``plant.noise_qd``, ``plant.noise_seed``.

The controller's nominal model keeps the preset's machine and soil force (× 0.95 as in
the paper); only the plant is perturbed.

Success: the plant did not diverge (no non-finite state, no joint rate above
``plant.max_rate``) and the max tip error |K(θ) − K(θd)| of the *true* state for
t ≥ 2 s is below ``--threshold-cm`` (5 cm). Also reported: the RMS tip error for
t ≥ 1 s and the chattering, the total variation rate of the torque Σ|Δτ| / T per
joint (the ``torque_tv_rate_Nm_per_s`` of ``excavator analyze``).

Note: a replayed run's printed summary uses the *recorded* (measured, noisy) state and
t ≥ 1 s, so its tip numbers differ from the sweep's (true state, t ≥ 2 s) by the noise.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.params import load_preset, parse_set

DEFAULT_CONTROLLERS = 'paper_smc,paper_asmc,improved_asmc'
DEFAULT_PERIODS = '0.0005,0.001,0.002,0.005,0.01'
Z95 = 1.959963984540054


# -- arguments ------------------------------------------------------------------------------------
def add_sweep_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--n', type=int, default=1000, help='scenarios per controller (default 1000)')
    p.add_argument('--seed', type=int, default=0, help='master seed (default 0)')
    p.add_argument('--controllers', default=DEFAULT_CONTROLLERS,
                   help=f'comma-separated presets (default {DEFAULT_CONTROLLERS})')
    p.add_argument('--out', type=Path, default=Path('runs/sweep'),
                   help='output directory (default runs/sweep)')
    p.add_argument('--threshold-cm', type=float, default=5.0,
                   help='success: max tip error after --settle-max below this (default 5 cm)')
    p.add_argument('--noise-q', type=float, default=1e-4,
                   help='std of the angle noise [rad] (default 1e-4)')
    p.add_argument('--noise-qd', type=float, default=1e-3,
                   help='std of the rate noise [rad/s] (default 1e-3)')
    p.add_argument('--periods', default=DEFAULT_PERIODS,
                   help=f'control periods [s] to draw from (default {DEFAULT_PERIODS})')
    p.add_argument('--mass-range', type=float, default=0.3,
                   help='masses and inertias x U(1-r, 1+r) (default 0.3)')
    p.add_argument('--soil-range', default='0.5,2.0',
                   help='soil force scale, log-uniform between these (default 0.5,2.0)')
    p.add_argument('--forms', default='paper,jacobian',
                   help='soil-torque forms to draw from (default paper,jacobian)')
    p.add_argument('--pose-offset', type=float, default=0.01,
                   help='initial pose offset U(-d, d) rad per joint (default 0.01)')
    p.add_argument('--duration', type=float, default=None,
                   help='loop.duration [s] (default: the preset\'s, 7 s)')
    p.add_argument('--settle-rms', type=float, default=1.0,
                   help='RMS tip error from this time on (default 1 s)')
    p.add_argument('--settle-max', type=float, default=2.0,
                   help='max tip error from this time on (default 2 s)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE', default=[],
                   help='override a parameter of every preset (repeatable)')
    p.add_argument('--workers', type=int, default=None,
                   help='local run: threads of the compiled kernel (default: number of CPUs)')
    p.add_argument('--scheduler', default=None, metavar='ADDRESS',
                   help='run the chunks on a Dask cluster (dask.distributed), e.g. '
                   'tcp://10.0.0.5:8786 (default: locally, on the threads of this process)')
    p.add_argument('--chunk', type=int, default=500,
                   help='scenarios per task (default 500; on a cluster a lost worker costs '
                   'its unfinished tasks)')
    p.add_argument('--worst', type=int, default=5, help='worst cases listed per controller')
    p.add_argument('--no-plots', action='store_true', help='write no PNGs')
    p.add_argument('--quiet', action='store_true', help='no progress output')


# -- progress -------------------------------------------------------------------------------------
class Progress:
    """Scenario-steps done: a tqdm bar when stdout is a terminal, else a line every
    ``every`` seconds (and one at the end); nothing with ``quiet``."""

    def __init__(self, total: int, desc: str, quiet: bool = False, every: float = 5.0,
                 stream: Any = None) -> None:
        import sys
        self.total, self.desc, self.every = total, desc, every
        self.stream = stream if stream is not None else sys.stdout
        self.done = 0
        self.quiet = quiet
        self.bar = None
        self.t0 = self.last = time.perf_counter()
        if not quiet and getattr(self.stream, 'isatty', lambda: False)():
            from tqdm import tqdm
            self.bar = tqdm(total=total, unit='sc-step', unit_scale=True, desc=desc,
                            smoothing=0.05, file=self.stream)

    def update(self, k: int) -> None:
        self.done += k
        if self.bar is not None:
            self.bar.update(k)
            return
        now = time.perf_counter()
        if not self.quiet and now - self.last >= self.every:
            self.last = now
            self._line(now)

    def _line(self, now: float) -> None:
        el = now - self.t0
        rate = self.done / el if el > 0 else 0.0
        print(f'{self.desc}: {self.done:.4g}/{self.total:.4g} scenario-steps '
              f'({100 * self.done / max(1, self.total):.0f} %) in {el:.0f} s, {rate:.3g}/s',
              file=self.stream, flush=True)

    def __enter__(self) -> 'Progress':
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.bar is not None:
            self.bar.close()
        elif not self.quiet and exc[0] is None:
            self._line(time.perf_counter())


# -- scenarios ------------------------------------------------------------------------------------
def scenario_seed(seed: int, i: int) -> int:
    return int(np.random.SeedSequence([seed, i]).generate_state(1)[0])


def draw_scenario(seed_i: int, opts: dict[str, Any]):
    """The scenario of seed ``seed_i`` (see the module docstring for the draws and order)."""
    from ..sim.batch import Scenario
    rng = np.random.default_rng(seed_i)
    r = opts['mass_range']
    ms = tuple(round(float(x), 4) for x in rng.uniform(1.0 - r, 1.0 + r, 3))
    js = tuple(round(float(x), 4) for x in rng.uniform(1.0 - r, 1.0 + r, 3))
    lo, hi = opts['soil_range']
    soil = round(float(math.exp(rng.uniform(math.log(lo), math.log(hi)))), 4)
    form = opts['forms'][int(rng.integers(len(opts['forms'])))]
    period = opts['periods'][int(rng.integers(len(opts['periods'])))]
    d = opts['pose_offset']
    off = rng.uniform(-d, d, 3)
    pose = tuple(round(float(b + o), 6) for b, o in zip(opts['base_pose'], off))
    return Scenario(mass_scale=ms, inertia_scale=js, soil_scale=soil, soil_form=form,
                    initial_position=pose, noise_q=opts['noise_q'], noise_qd=opts['noise_qd'],
                    noise_seed=seed_i, period=period, seed=seed_i)


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def replay_command(preset: str, sc, base_sets: Sequence[str], duration: float | None) -> str:
    parts = ['excavator', 'offline', '--preset', preset]
    for s in base_sets:
        parts += ['--set', s]
    if duration is not None:
        from ..sim.batch import yaml_float
        parts += ['--set', f'loop.duration={yaml_float(duration)}']
    for a in sc.set_args():
        parts += ['--set', a.split(' ', 1)[1]]
    parts += ['--out', f'runs/replay-{preset}-{sc.seed}']
    return ' '.join(shlex.quote(x) for x in parts)


# -- the sweep ------------------------------------------------------------------------------------
def _parse_list(text: str, kind=float) -> list:
    return [kind(x) for x in text.split(',') if x.strip()]


def run_sweep(args: argparse.Namespace) -> int:
    from ..sim import batch
    if args.n < 1:
        raise ValueError('--n must be at least 1')
    controllers = [c.strip() for c in args.controllers.split(',') if c.strip()]
    base_sets = list(args.set)
    overrides = parse_set(base_sets)
    if args.duration is not None:
        overrides['loop.duration'] = args.duration
    cfgs = {c: load_preset(c, overrides) for c in controllers}
    periods = _parse_list(args.periods)
    forms = [f.strip() for f in args.forms.split(',') if f.strip()]
    soil_range = _parse_list(args.soil_range)
    if len(soil_range) != 2 or not 0 < soil_range[0] <= soil_range[1]:
        raise ValueError('--soil-range: expected two positive numbers lo,hi')
    for f in forms:
        if f not in batch.FORMS:
            raise ValueError(f'--forms: unknown form {f!r}; known {list(batch.FORMS)}')
    for p_ in periods:      # validate like loop.period would
        next(iter(cfgs.values())).with_overrides({'loop.period': p_})
    first = next(iter(cfgs.values()))
    opts = dict(mass_range=args.mass_range, soil_range=soil_range, forms=forms, periods=periods,
                pose_offset=args.pose_offset, base_pose=first.plant.initial_position,
                noise_q=args.noise_q, noise_qd=args.noise_qd)
    seeds = [scenario_seed(args.seed, i) for i in range(args.n)]
    scenarios = [draw_scenario(s, opts) for s in seeds]
    groups = batch.group_by_period(scenarios, args.chunk)
    jobs, where = [], []
    plans: dict[tuple[str, float], Any] = {}
    for c in controllers:
        for idx in groups:
            period = scenarios[idx[0]].period
            key = (c, period)
            if key not in plans:
                plans[key] = batch.build_plan(cfgs[c].with_overrides({'loop.period': period}))
            jobs.append((cfgs[c], [scenarios[i] for i in idx], plans[key]))
            where.append((c, idx))
    workers = args.workers or batch.default_workers()
    total = sum(len(scs) * batch._n_states(cfg, scs) for cfg, scs, _ in jobs)
    where_run = f'Dask scheduler {args.scheduler}' if args.scheduler else f'{workers} threads'
    t0 = time.perf_counter()
    with Progress(total, f'sweep {len(controllers)}x{args.n}', quiet=args.quiet) as bar:
        if args.scheduler:
            results = batch.run_jobs(jobs, scheduler=args.scheduler, progress=bar.update,
                                     settle_rms=args.settle_rms, settle_max=args.settle_max)
        else:
            results = batch.run_jobs(jobs, workers=workers, progress=bar.update,
                                     settle_rms=args.settle_rms, settle_max=args.settle_max)
    elapsed = time.perf_counter() - t0

    # per controller, per scenario (input order)
    per: dict[str, dict[str, np.ndarray]] = {}
    keys = ('diverged', 'diverged_at', 'tip_max_cm', 'tip_max_settled_cm', 'tip_rms_settled_cm',
            'joint_rms_settled', 'torque_tv_rate', 'torque_peak', 'ks_final')
    for c in controllers:
        per[c] = {}
    for (c, idx), r in zip(where, results):
        for k in keys:
            v = getattr(r, k)
            if k not in per[c]:
                per[c][k] = np.full((args.n,) + v.shape[1:], np.nan if v.dtype.kind == 'f'
                                    else False, dtype=v.dtype)
            per[c][k][idx] = v
    thr = args.threshold_cm
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {}
    for c in controllers:
        d = per[c]
        ok = ~d['diverged'] & (np.nan_to_num(d['tip_max_settled_cm'], nan=np.inf) < thr)
        d['success'] = ok
        k = int(ok.sum())
        lo, hi = wilson(k, args.n)
        fin = ~d['diverged']
        tv = d['torque_tv_rate'][fin]

        def q(a: np.ndarray, p: float) -> float | None:
            a = a[np.isfinite(a)]
            return float(np.percentile(a, p)) if len(a) else None

        by_period = {}
        for p_ in periods:
            m = np.array([s.period == p_ for s in scenarios])
            kk, nn = int(ok[m].sum()), int(m.sum())
            by_period[p_] = dict(n=nn, success=kk, rate=kk / nn if nn else None,
                                 ci95=wilson(kk, nn), diverged=int(d['diverged'][m].sum()))
        by_form = {}
        for f in forms:
            m = np.array([s.soil_form == f for s in scenarios])
            kk, nn = int(ok[m].sum()), int(m.sum())
            by_form[f] = dict(n=nn, success=kk, rate=kk / nn if nn else None,
                              ci95=wilson(kk, nn), diverged=int(d['diverged'][m].sum()))
        badness = np.where(d['diverged'], np.inf, np.nan_to_num(d['tip_max_settled_cm'],
                                                                nan=np.inf))
        worst_idx = list(np.argsort(-badness, kind='stable')[:args.worst])
        worst = []
        for i in worst_idx:
            sc = scenarios[i]
            worst.append(dict(
                index=int(i), seed=sc.seed, diverged=bool(d['diverged'][i]),
                diverged_at_s=_f(d['diverged_at'][i]),
                tip_max_settled_cm=_f(d['tip_max_settled_cm'][i]),
                tip_rms_settled_cm=_f(d['tip_rms_settled_cm'][i]),
                scenario=_scenario_dict(sc),
                command=replay_command(c, sc, base_sets, args.duration)))
        summary[c] = dict(
            n=args.n, success=k, rate=k / args.n, ci95=[lo, hi],
            diverged=int(d['diverged'].sum()),
            tip_max_settled_cm=dict(median=q(d['tip_max_settled_cm'], 50),
                                    p95=q(d['tip_max_settled_cm'], 95)),
            tip_rms_settled_cm=dict(median=q(d['tip_rms_settled_cm'], 50),
                                    p95=q(d['tip_rms_settled_cm'], 95)),
            torque_tv_rate_Nm_per_s=dict(median=[q(tv[:, j], 50) for j in range(3)],
                                         p95=[q(tv[:, j], 95) for j in range(3)]),
            by_period={str(k_): v for k_, v in by_period.items()},
            by_form=by_form, worst=worst)
    sc_steps = total
    meta = dict(
        command='excavator sweep ' + ' '.join(shlex.quote(a) for a in _argv(args)),
        n=args.n, seed=args.seed, controllers=controllers, threshold_cm=thr,
        settle_rms_s=args.settle_rms, settle_max_s=args.settle_max,
        periods=periods, forms=forms, mass_range=args.mass_range, soil_range=soil_range,
        pose_offset_rad=args.pose_offset, noise_q=args.noise_q, noise_qd=args.noise_qd,
        duration_s=first.loop.duration, base_sets=base_sets,
        workers=None if args.scheduler else workers, scheduler=args.scheduler,
        ran_on=where_run, elapsed_s=elapsed, scenario_steps=sc_steps,
        scenario_steps_per_s=sc_steps / elapsed if elapsed > 0 else None,
        machine=dict(nproc=os.cpu_count(), cpu=_cpu_model(), python=platform.python_version(),
                     numpy=np.__version__))
    doc = dict(meta=meta, summary=summary, scenarios=[
        dict(_scenario_dict(sc), results={c: _result_row(per[c], i) for c in controllers})
        for i, sc in enumerate(scenarios)])
    (out / 'sweep.json').write_text(json.dumps(doc, indent=1, allow_nan=False, default=_json))
    pngs = [] if args.no_plots else _plots(out, controllers, per, scenarios, periods, thr, args)
    (out / 'sweep.md').write_text(_markdown(meta, summary, controllers, pngs, args))
    print(f'sweep: {len(controllers)} controllers x {args.n} scenarios, {sc_steps:.3g} '
          f'scenario-steps in {elapsed:.1f} s ({sc_steps / elapsed:.3g}/s, {where_run})')
    for c in controllers:
        s = summary[c]
        print(f'  {c:<16} success {s["success"]:>5}/{s["n"]} = {100 * s["rate"]:5.1f} % '
              f'(95 % CI {100 * s["ci95"][0]:.1f}-{100 * s["ci95"][1]:.1f} %), '
              f'diverged {s["diverged"]}')
    print(f'report: {out / "sweep.md"}')
    return 0


# -- helpers --------------------------------------------------------------------------------------
def _f(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _json(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _scenario_dict(sc) -> dict[str, Any]:
    d = asdict(sc)
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}


def _result_row(d: dict[str, np.ndarray], i: int) -> dict[str, Any]:
    return dict(success=bool(d['success'][i]), diverged=bool(d['diverged'][i]),
                diverged_at_s=_f(d['diverged_at'][i]),
                tip_max_cm=_f(d['tip_max_cm'][i]),
                tip_max_settled_cm=_f(d['tip_max_settled_cm'][i]),
                tip_rms_settled_cm=_f(d['tip_rms_settled_cm'][i]),
                joint_rms_settled_rad=[_f(x) for x in d['joint_rms_settled'][i]],
                torque_tv_rate_Nm_per_s=[_f(x) for x in d['torque_tv_rate'][i]],
                torque_peak_Nm=[_f(x) for x in d['torque_peak'][i]],
                ks_final_Nm=[_f(x) for x in d['ks_final'][i]])


def _argv(args: argparse.Namespace) -> list[str]:
    out = [f'--n={args.n}', f'--seed={args.seed}', f'--controllers={args.controllers}',
           f'--out={args.out}', f'--threshold-cm={args.threshold_cm:g}',
           f'--noise-q={args.noise_q:g}', f'--noise-qd={args.noise_qd:g}',
           f'--periods={args.periods}']
    for name, default in (('mass_range', 0.3), ('soil_range', '0.5,2.0'),
                          ('forms', 'paper,jacobian'), ('pose_offset', 0.01),
                          ('duration', None), ('settle_rms', 1.0), ('settle_max', 2.0),
                          ('scheduler', None)):
        v = getattr(args, name)
        if v != default:
            out.append(f'--{name.replace("_", "-")}={v}')
    out += [f'--set={s}' for s in args.set]
    return out


def _cpu_model() -> str:
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _fmt(v: float | None, spec: str = '.3g') -> str:
    return '–' if v is None else format(v, spec)


def _markdown(meta: dict, summary: dict, controllers: list[str], pngs: list[str],
              args: argparse.Namespace) -> str:
    L = ['# Monte Carlo robustness sweep', '',
         f'`{meta["command"]}`', '',
         f'{meta["n"]} scenarios per controller (the same scenarios for each), master seed '
         f'{meta["seed"]}; loop.duration {meta["duration_s"]:g} s. Per scenario: masses and '
         f'inertias of the plant × U({1 - meta["mass_range"]:g}, {1 + meta["mass_range"]:g}), '
         f'soil force × log-U({meta["soil_range"][0]:g}, {meta["soil_range"][1]:g}) (plant '
         f'only), soil-torque form from {{{", ".join(meta["forms"])}}}, control period from '
         f'{{{", ".join(f"{1000 * p:g}" for p in meta["periods"])}}} ms, initial pose offset '
         f'U(±{meta["pose_offset_rad"]:g}) rad per joint, sensor noise std '
         f'{meta["noise_q"]:g} rad / {meta["noise_qd"]:g} rad/s.', '',
         f'**Success**: no divergence and max tip error (true state) for t ≥ '
         f'{meta["settle_max_s"]:g} s below {meta["threshold_cm"]:g} cm. 95 % confidence '
         f'intervals: Wilson score.', '',
         '| controller | success | rate | 95 % CI | diverged | max tip err ≥ '
         f'{meta["settle_max_s"]:g} s, median / p95 [cm] | RMS tip err ≥ '
         f'{meta["settle_rms_s"]:g} s, median / p95 [cm] | chattering Σ|Δτ|/T median '
         '(boom, stick, bucket) [kN m/s] |',
         '|---|---:|---:|---|---:|---|---|---|']
    for c in controllers:
        s = summary[c]
        tv = s['torque_tv_rate_Nm_per_s']['median']
        tvs = ', '.join('–' if x is None else f'{x / 1000:.3g}' for x in tv)
        L.append(f'| {c} | {s["success"]}/{s["n"]} | {100 * s["rate"]:.1f} % | '
                 f'{100 * s["ci95"][0]:.1f}–{100 * s["ci95"][1]:.1f} % | {s["diverged"]} | '
                 f'{_fmt(s["tip_max_settled_cm"]["median"])} / '
                 f'{_fmt(s["tip_max_settled_cm"]["p95"])} | '
                 f'{_fmt(s["tip_rms_settled_cm"]["median"])} / '
                 f'{_fmt(s["tip_rms_settled_cm"]["p95"])} | {tvs} |')
    L += ['', '## Success rate by control period', '',
          '| controller | ' + ' | '.join(f'{1000 * p:g} ms' for p in meta['periods']) + ' |',
          '|---|' + '---:|' * len(meta['periods'])]
    for c in controllers:
        cells = []
        for p in meta['periods']:
            b = summary[c]['by_period'][str(p)]
            cells.append('–' if not b['n'] else
                         f'{100 * b["rate"]:.0f} % ({b["success"]}/{b["n"]}, '
                         f'{b["diverged"]} div.)')
        L.append(f'| {c} | ' + ' | '.join(cells) + ' |')
    L += ['', '## Success rate by soil-torque form', '',
          '| controller | ' + ' | '.join(meta['forms']) + ' |',
          '|---|' + '---:|' * len(meta['forms'])]
    for c in controllers:
        cells = []
        for f in meta['forms']:
            b = summary[c]['by_form'][f]
            cells.append('–' if not b['n'] else
                         f'{100 * b["rate"]:.0f} % ({b["success"]}/{b["n"]})')
        L.append(f'| {c} | ' + ' | '.join(cells) + ' |')
    if pngs:
        L += ['', '## Distributions', '']
        L += [f'![{p}]({p})' for p in pngs]
    L += ['', '## Worst cases', '',
          'Each replays as a single run with the command shown (bit-identical to the batch; '
          'its printed summary uses the recorded, noisy state and t ≥ 1 s).', '']
    for c in controllers:
        L += [f'### {c}', '']
        for w in summary[c]['worst']:
            what = (f'diverged at t = {w["diverged_at_s"]:.4g} s' if w['diverged'] else
                    f'max tip error ≥ {meta["settle_max_s"]:g} s: '
                    f'{_fmt(w["tip_max_settled_cm"])} cm')
            sc = w['scenario']
            L += [f'- seed {w["seed"]}: {what} — period {1000 * sc["period"]:g} ms, soil '
                  f'{sc["soil_form"]} × {sc["soil_scale"]:g}, masses × {sc["mass_scale"]}, '
                  f'inertias × {sc["inertia_scale"]}', '',
                  '  ```', f'  {w["command"]}', '  ```']
        L.append('')
    m = meta['machine']
    L += ['## Run', '',
          f'{meta["scenario_steps"]:.4g} scenario-steps in {meta["elapsed_s"]:.1f} s '
          f'({meta["scenario_steps_per_s"]:.3g}/s) on {meta["ran_on"]} (compiled kernel); '
          f'{m["nproc"]} CPUs ({m["cpu"]}), Python {m["python"]}, numpy '
          f'{m["numpy"]}.', '']
    return '\n'.join(L)


def _plots(out: Path, controllers: list[str], per: dict, scenarios: list, periods: list[float],
           thr: float, args: argparse.Namespace) -> list[str]:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    files = []
    colors = ['#1f77b4', '#ff7f0e', '#2ca02c', '#d62728', '#9467bd', '#8c564b']

    def boxes(ax, data, labels, ylabel, title, hline=None):
        pos = np.arange(1, len(data) + 1)
        clean = [d[np.isfinite(d) & (d > 0)] for d in data]
        bp = ax.boxplot([c if len(c) else [np.nan] for c in clean], positions=pos,
                        widths=0.55, whis=(5, 95), showfliers=True, patch_artist=True,
                        flierprops=dict(marker='.', markersize=3, alpha=0.4))
        for i, b in enumerate(bp['boxes']):
            b.set_facecolor(colors[i % len(colors)])
            b.set_alpha(0.45)
        ax.set_xticks(pos)
        ax.set_xticklabels(labels, fontsize=9)
        ax.set_yscale('log')
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.grid(True, which='both', axis='y', alpha=0.3)
        if hline is not None:
            ax.axhline(hline, color='k', ls='--', lw=1, label=f'threshold {hline:g} cm')
            ax.legend(loc='lower left', fontsize=8)

    def label(c: str) -> str:
        n_div = int(per[c]['diverged'].sum())
        return f'{c}\n({n_div} diverged)' if n_div else c

    labels = [label(c) for c in controllers]
    whisk = 'boxes: quartiles, whiskers: 5–95 %, dots: outliers; diverged runs excluded'
    fig, ax = plt.subplots(figsize=(7, 4.5))
    boxes(ax, [per[c]['tip_max_settled_cm'] for c in controllers], labels,
          'max tip error [cm]', f'Max tip error for t ≥ {args.settle_max:g} s '
          f'({args.n} scenarios)\n{whisk}', hline=thr)
    fig.tight_layout()
    fig.savefig(out / 'tip_max_error.png', dpi=110)
    plt.close(fig)
    files.append('tip_max_error.png')

    fig, ax = plt.subplots(figsize=(7, 4.5))
    boxes(ax, [per[c]['tip_rms_settled_cm'] for c in controllers], labels,
          'RMS tip error [cm]', f'RMS tip error for t ≥ {args.settle_rms:g} s\n{whisk}')
    fig.tight_layout()
    fig.savefig(out / 'tip_rms_error.png', dpi=110)
    plt.close(fig)
    files.append('tip_rms_error.png')

    fig, axes = plt.subplots(1, 3, figsize=(12, 4.5))
    for j, (ax, name) in enumerate(zip(axes, ('boom', 'stick', 'bucket'))):
        boxes(ax, [per[c]['torque_tv_rate'][:, j] / 1000.0 for c in controllers],
              [c for c in controllers], 'Σ|Δτ| / T [kN m/s]', f'{name} joint')
        ax.tick_params(axis='x', labelrotation=15)
    fig.suptitle('Chattering: total variation rate of the torque (diverged runs excluded)',
                 fontsize=11)
    fig.tight_layout()
    fig.savefig(out / 'chattering.png', dpi=110)
    plt.close(fig)
    files.append('chattering.png')

    fig, ax = plt.subplots(figsize=(7, 4.5))
    width = 0.8 / max(1, len(controllers))
    xs = np.arange(len(periods))
    for i, c in enumerate(controllers):
        rates, los, his = [], [], []
        for p in periods:
            m = np.array([s.period == p for s in scenarios])
            k, n = int(per[c]['success'][m].sum()), int(m.sum())
            r = k / n if n else np.nan
            lo, hi = wilson(k, n)
            rates.append(100 * r)
            los.append(max(0.0, 100 * (r - lo)) if n else 0.0)
            his.append(max(0.0, 100 * (hi - r)) if n else 0.0)
        x = xs + (i - (len(controllers) - 1) / 2) * width
        ax.bar(x, rates, width, yerr=[los, his], capsize=3, label=c,
               color=colors[i % len(colors)], alpha=0.8)
        for xi, ri, up in zip(x, rates, his):
            if np.isfinite(ri):
                ax.text(xi, ri + up + 0.8, f'{ri:.0f}', ha='center', va='bottom', fontsize=7)
    ax.set_xticks(xs)
    ax.set_xticklabels([f'{1000 * p:g} ms' for p in periods])
    ax.set_xlabel('control period')
    ax.set_ylabel('success rate [%]')
    ax.set_ylim(0, 110)
    ax.set_title(f'Success rate by control period (tip error < {thr:g} cm after '
                 f'{args.settle_max:g} s; bars: 95 % Wilson CI)', fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(True, axis='y', alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / 'success_by_period.png', dpi=110)
    plt.close(fig)
    files.append('success_by_period.png')
    return files
