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
  ``plant.noise_q``, ``plant.noise_qd``, ``plant.noise_seed``;
* the actuator: transport delay U(``--delays``), first-order lag U(``--lags``) [s], 5
  decimals (default 0, 0: the ideal torque source): ``plant.actuator_delay``,
  ``plant.actuator_lag``; the controller is told each × U(1 − t, 1 + t), t = ``--told-range``
  = 0.3, 5 decimals: ``controller.actuator_delay``, ``controller.actuator_lag`` (the paper
  presets ignore them). Delay and lag both 0: no actuator overrides at all.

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
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..core.params import load_preset, parse_set
from .sweep_report import Z95, cpu_model as _cpu_model, markdown, plots, wilson  # noqa: F401

DEFAULT_CONTROLLERS = 'paper_smc,paper_asmc,improved_asmc'
DEFAULT_PERIODS = '0.0005,0.001,0.002,0.005,0.01'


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
    p.add_argument('--delays', default='0,0', metavar='LO,HI',
                   help='actuator transport delay [s] per scenario, U(lo, hi) (default 0,0: '
                   'none; e.g. 0,0.1)')
    p.add_argument('--lags', default='0,0', metavar='LO,HI',
                   help='actuator lag time constant [s] per scenario, U(lo, hi) (default 0,0)')
    p.add_argument('--told-range', type=float, default=0.3,
                   help='the controller is told delay and lag x U(1-t, 1+t) each (default 0.3)')
    p.add_argument('--delay-bands', type=int, default=4,
                   help='success rates by delay in this many equal bands of --delays '
                   '(default 4)')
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
    (dlo, dhi), (llo, lhi) = opts.get('delays', (0.0, 0.0)), opts.get('lags', (0.0, 0.0))
    delay = round(float(rng.uniform(dlo, dhi)), 5)
    lag = round(float(rng.uniform(llo, lhi)), 5)
    t = opts.get('told_range', 0.3)
    fd, fl = (float(x) for x in rng.uniform(1.0 - t, 1.0 + t, 2))
    act: dict[str, Any] = {}
    if delay or lag:
        act = dict(actuator_delay=delay, actuator_lag=lag, told_delay=round(delay * fd, 5),
                   told_lag=round(lag * fl, 5))
    return Scenario(mass_scale=ms, inertia_scale=js, soil_scale=soil, soil_form=form,
                    initial_position=pose, noise_q=opts['noise_q'], noise_qd=opts['noise_qd'],
                    noise_seed=seed_i, period=period, seed=seed_i, **act)


def delay_bands(lo: float, hi: float, n: int) -> list[tuple[float, float]]:
    """``n`` equal bands [a, b) of the delays drawn from U(lo, hi) (the last one closed; one
    band when lo = hi; the inner edges rounded to 1e-12 s)."""
    if hi <= lo or n <= 1:
        return [(lo, hi)]
    e = [lo] + [round(lo + (hi - lo) * j / n, 12) for j in range(1, n)] + [hi]
    return list(zip(e[:-1], e[1:]))


def in_band(delay: float, band: tuple[float, float], last: bool) -> bool:
    return band[0] <= delay < band[1] or (last and delay == band[1])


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
    first = next(iter(cfgs.values()))
    for p_ in periods:      # validate like loop.period would
        first.with_overrides({'loop.period': p_})
    delays, lags = _range(args.delays, '--delays'), _range(args.lags, '--lags')
    if not 0.0 <= args.told_range < 1.0:
        raise ValueError('--told-range: expected 0 <= t < 1')
    for key, (lo, hi) in (('actuator_delay', delays), ('actuator_lag', lags)):
        # validate like the parameters would: the plant's range and what the controller is told
        first.with_overrides({f'plant.{key}': hi,
                              f'controller.{key}': hi * (1 + args.told_range)})
    opts = dict(mass_range=args.mass_range, soil_range=soil_range, forms=forms, periods=periods,
                pose_offset=args.pose_offset, base_pose=first.plant.initial_position,
                noise_q=args.noise_q, noise_qd=args.noise_qd, delays=delays, lags=lags,
                told_range=args.told_range)
    bands = delay_bands(*delays, args.delay_bands)
    if not args.scheduler:
        # the compiled kernel loaded (about a second) while the scenarios are drawn
        threading.Thread(target=batch.warm_kernel, daemon=True).start()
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

        def rate_of(m: np.ndarray) -> dict[str, Any]:
            kk, nn = int(ok[m].sum()), int(m.sum())
            return dict(n=nn, success=kk, rate=kk / nn if nn else None,
                        ci95=wilson(kk, nn) if nn else None,
                        diverged=int(d['diverged'][m].sum()))

        by_period = {p_: rate_of(np.array([s.period == p_ for s in scenarios]))
                     for p_ in periods}
        by_form = {f: rate_of(np.array([s.soil_form == f for s in scenarios])) for f in forms}
        by_delay = [dict(delay_lo_s=b[0], delay_hi_s=b[1], **rate_of(np.array(
            [in_band(s.actuator_delay or 0.0, b, j == len(bands) - 1) for s in scenarios])))
            for j, b in enumerate(bands)]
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
            by_form=by_form, by_delay=by_delay, worst=worst)
    sc_steps = total
    meta = dict(
        command='excavator sweep ' + ' '.join(shlex.quote(a) for a in _argv(args)),
        n=args.n, seed=args.seed, controllers=controllers, threshold_cm=thr,
        settle_rms_s=args.settle_rms, settle_max_s=args.settle_max,
        periods=periods, forms=forms, mass_range=args.mass_range, soil_range=soil_range,
        pose_offset_rad=args.pose_offset, noise_q=args.noise_q, noise_qd=args.noise_qd,
        delays_s=delays, lags_s=lags, told_range=args.told_range,
        duration_s=first.loop.duration, base_sets=base_sets,
        workers=None if args.scheduler else workers, scheduler=args.scheduler,
        ran_on=where_run, elapsed_s=elapsed, scenario_steps=sc_steps,
        scenario_steps_per_s=sc_steps / elapsed if elapsed > 0 else None,
        machine=dict(nproc=os.cpu_count(), cpu=_cpu_model(), python=platform.python_version(),
                     numpy=np.__version__))
    doc = dict(meta=meta, summary=summary, scenarios=[
        dict(_scenario_dict(sc), results={c: _result_row(per[c], i) for c in controllers})
        for i, sc in enumerate(scenarios)])
    # (json's C encoder, without indent: 3 times faster than the Python one for 2000 runs)
    (out / 'sweep.json').write_text(json.dumps(doc, allow_nan=False, default=_json))
    pngs = [] if args.no_plots else plots(out, controllers, per, scenarios, periods, thr, args)
    (out / 'sweep.md').write_text(markdown(meta, summary, controllers, pngs, args))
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


def _range(text: str, name: str) -> list[float]:
    r = _parse_list(text)
    if len(r) != 2 or not 0.0 <= r[0] <= r[1] or not math.isfinite(r[1]):
        raise ValueError(f'{name}: expected two numbers 0 <= lo <= hi [s]')
    return r


def _argv(args: argparse.Namespace) -> list[str]:
    out = [f'--n={args.n}', f'--seed={args.seed}', f'--controllers={args.controllers}',
           f'--out={args.out}', f'--threshold-cm={args.threshold_cm:g}',
           f'--noise-q={args.noise_q:g}', f'--noise-qd={args.noise_qd:g}',
           f'--periods={args.periods}']
    for name, default in (('mass_range', 0.3), ('soil_range', '0.5,2.0'),
                          ('forms', 'paper,jacobian'), ('pose_offset', 0.01),
                          ('duration', None), ('settle_rms', 1.0), ('settle_max', 2.0),
                          ('delays', '0,0'), ('lags', '0,0'), ('told_range', 0.3),
                          ('delay_bands', 4), ('scheduler', None)):
        v = getattr(args, name)
        if v != default:
            out.append(f'--{name.replace("_", "-")}={v}')
    out += [f'--set={s}' for s in args.set]
    return out
