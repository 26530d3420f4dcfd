"""``excavator targets``: the improved_asmc targets of the paper scenario, as one table.

For each control period and sensor-noise level, runs ``paper_smc`` and ``improved_asmc``
(lockstep over DDS by default, or offline — bit-identical, see the tests; with sensor noise
offline, where ``plant.noise_*`` is added to the measured state), analyses both bags with
the same analysis as ``excavator analyze`` and checks, per joint:

* RMS error after 1 s of improved_asmc ≤ that of paper_smc (with the same noise);
* torque total-variation rate ≤ 1 % of paper_smc's with perfect measurements, ≤ 10 % with
  sensor noise (:data:`TV_FRACTION`);
* torque power above 20 Hz ≤ 1 %;
* Ks bounded (its maximum stays below ``controller.ks_max`` and it stops growing: the
  growth over the last second is reported).

It also gives a lower bound no tracking controller can beat on the total variation: the
TV rate of the *ideal* torque, the true inverse dynamics (true model, true soil) along the
reference, sampled at the control period.

On machines with an actuator: with ``--lags`` / ``--delays`` the table on each machine of
their product (:func:`evaluate_machines`: ``plant.actuator_*``, the controller told the same,
which improved_asmc uses and paper_smc ignores); :func:`actuator_table` (each preset on one
machine's delay and lag) and, with ``--delay-margin``, :func:`delay_margin_table` (per preset
the largest delay it stays bounded at, at each of ``--lags``, default 0 and 50 ms).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..core.params import RunConfig, load_preset, parse_set

DEFAULT_PERIODS = (0.0005, 0.001, 0.002, 0.005, 0.01)
#: the TV target as a fraction of paper_smc's: without noise, with sensor noise
TV_FRACTION = {False: 0.01, True: 0.10}
JOINT_SHORT = ('boom', 'stick', 'bucket')


def ideal_torque_tv(cfg: RunConfig) -> np.ndarray:
    """TV rate (N·m/s per joint) of the true inverse-dynamics torque along the reference."""
    from ..core.interfaces import ns_seconds
    from excavator_plant.plant import build_plant
    from ..core.controller import build_plan, n_steps, period_ns
    from ..core.trajectory import TrajectorySampler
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


def machine_sets(lag: float, delay: float,
                 told: tuple[float, float] | None = None) -> dict[str, Any]:
    """The overrides of a machine whose actuator has ``lag``, ``delay`` [s], the controller
    told ``told`` (lag, delay) or nothing."""
    sets: dict[str, Any] = {'plant.actuator_lag': lag, 'plant.actuator_delay': delay}
    if told is not None:
        sets.update({'controller.actuator_lag': told[0], 'controller.actuator_delay': told[1]})
    return sets


def actuator_metrics(preset: str, period: float, noisy: bool, plant: tuple[float, float],
                     told: tuple[float, float] | None = None) -> dict[str, Any]:
    """``preset`` offline on a machine whose actuator has ``plant`` = (lag, delay) [s], the
    controller told ``told`` (lag, delay) or nothing, with the sweep's sensor noise if
    ``noisy``: RMS joint error 1–6 s [mrad] and the command's total-variation rate [N m/s]
    per joint, the fastest joint [rad/s] (measured state), or where the plant stopped."""
    from ..sim.offline import simulate
    from excavator_plant.plant import PlantDiverged
    sets: dict[str, Any] = {'loop.period': period, **machine_sets(*plant, told)}
    if noisy:
        sets.update({'plant.noise_q': 1e-4, 'plant.noise_qd': 1e-3})
    try:
        log, _ = simulate(load_preset(preset, sets))
    except PlantDiverged as exc:
        return {'diverged': str(exc)}
    w = (log.t >= 1.0) & (log.t <= 6.0)
    e = log.q_ref[w] - log.q[w]
    return {'rms_mrad': (1e3 * np.sqrt(np.mean(e ** 2, axis=0))).tolist(),
            'rate_max': float(np.max(np.abs(log.qd))),
            'tv_rate': (np.abs(np.diff(log.tau, axis=0)).sum(axis=0) / log.t[-1]).tolist()}


def actuator_table(plant: tuple[float, float], told: tuple[float, float] | None,
                   presets: tuple[str, ...] = ('paper_smc', 'improved_asmc'),
                   periods: tuple[float, ...] = (0.002, 0.01), show=print) -> list[dict]:
    """:func:`actuator_metrics` of each preset, period and noise (off, on), shown as lines."""
    rows = []
    for preset in presets:
        for period in periods:
            for noisy in (False, True):
                m = actuator_metrics(preset, period, noisy, plant, told)
                rows.append({'preset': preset, 'period': period, 'noisy': noisy, **m})
                if 'diverged' in m:
                    show(f'{preset} {1e3 * period:g} ms noise {noisy}: {m["diverged"]}')
                    continue
                rms = ', '.join(f'{x:.2f}' for x in m['rms_mrad'])
                tv = ', '.join(f'{x / 1e3:.1f}' for x in m['tv_rate'])
                show(f'{preset} {1e3 * period:g} ms noise {noisy}: RMS 1-6 s {rms} mrad, '
                     f'max rate {m["rate_max"]:.3f} rad/s, TV {tv} kN m/s')
    return rows


#: the presets of the delay-margin table; improved_asmc is told the machine's actuator
MARGIN_PRESETS = ('paper_smc', 'paper_asmc', 'improved_asmc')


def bounded_at(preset: str, period: float, lag: float, delay: float,
               bound: float = 1.0) -> dict[str, Any]:
    """:func:`actuator_metrics` of ``preset`` on a machine with ``lag``, ``delay`` [s] (no
    sensor noise; improved_asmc told them, the paper presets ignore what they are told)
    and ``bounded``: it ran to the end with every joint at most ``bound`` rad/s."""
    told = (lag, delay) if preset == 'improved_asmc' else None
    m = actuator_metrics(preset, period, False, (lag, delay), told)
    m['bounded'] = 'diverged' not in m and m['rate_max'] <= bound
    return m


def delay_margin(preset: str, period: float, lag: float, top: float = 0.3,
                 bound: float = 1.0) -> dict[str, Any]:
    """The delay margin of ``preset`` at ``lag`` [s] and control ``period``: the delays
    0, 1, 2 ... periods (the plant's queue holds whole periods, so these are all the delays
    the machine can have) up to ``top`` [s], until the first one that is not bounded
    (:func:`bounded_at`). Returns ``delay`` the last bounded one before it (None: unbounded
    already at 0), its metrics, ``first_unbounded`` (None: bounded up to ``top``) and the
    number of runs."""
    last, last_m, bad = None, None, None
    k = 0
    while k * period <= top + 1e-12:
        d = round(k * period, 9)
        m = bounded_at(preset, period, lag, d, bound)
        k += 1
        if not m['bounded']:
            bad = d
            break
        last, last_m = d, m
    return {'preset': preset, 'period': period, 'lag': lag, 'delay': last, 'metrics': last_m,
            'first_unbounded': bad, 'runs': k}


def margin_command(preset: str, period: float, lag: float) -> str:
    """The command that measures one row of :func:`delay_margin_table`."""
    return (f'.venv/bin/python -c "from excavator_control.tools.targets import delay_margin; '
            f"print(delay_margin('{preset}', {period:g}, {lag:g}))\"")


def delay_margin_table(presets: tuple[str, ...] = MARGIN_PRESETS,
                       periods: tuple[float, ...] = (0.002, 0.01),
                       lags: tuple[float, ...] = (0.0, 0.05), show=print) -> str:
    """:func:`delay_margin` per preset, lag and period, as a markdown table (one row each,
    with the command that measures it and the first delay that is not bounded)."""
    head = ('| preset | period | lag | largest bounded delay | RMS 1–6 s there [mrad] | '
            'fastest joint there [rad/s] | first unbounded | command |\n'
            '|---|---|---|---|---|---|---|---|\n')
    lines = []
    for preset in presets:
        for lag in lags:
            for period in periods:
                r = delay_margin(preset, period, lag)
                m = r['metrics']
                if r['delay'] is None:
                    dl, rms, rate = 'none (unbounded at 0)', '–', '–'
                else:
                    dl = f'{1e3 * r["delay"]:g} ms'
                    rms = ', '.join(f'{x:.2f}' for x in m['rms_mrad'])
                    rate = f'{m["rate_max"]:.3f}'
                fu = r['first_unbounded']
                fu = f'{1e3 * fu:g} ms' if fu is not None else 'none up to 300 ms'
                name = f'{preset}, told' if preset == 'improved_asmc' else preset
                line = (f'| {name} | {1e3 * period:g} ms | {1e3 * lag:g} ms | {dl} | {rms} | '
                        f'{rate} | {fu} | `{margin_command(preset, period, lag)}` |')
                show(line)
                lines.append(line)
    return head + '\n'.join(lines) + '\n'


def make_bag(preset: str, sets: dict[str, Any], out: Path, mode: str) -> Path:
    """Run ``preset`` with ``sets`` and return its bag."""
    out.mkdir(parents=True, exist_ok=True)
    if mode == 'offline':
        from ..sim.offline import simulate, write_bag
        cfg = load_preset(preset, sets)
        bag = out / 'bag'
        if not bag.exists():
            log, plan = simulate(cfg)
            write_bag(bag, cfg, log, plan)
        return bag
    import shutil

    from ..analysis import load_run
    from .launcher import run_loop
    from ..core.controller import n_steps
    bag = out / 'bag'
    for attempt in range(3):
        if not bag.exists():
            summary = run_loop(load_preset(preset, {**sets, 'loop.mode': mode}), out,
                               progress=False, print_fn=lambda *a: None)
            if summary.get('status') != 'ok':
                raise RuntimeError(f'{preset} {sets}: the DDS run failed: {summary.get("status")}'
                                   f' {summary.get("error", "")} (logs: {out / "logs"})')
        # a recorder starved of CPU can lose samples: only a complete recording is used
        run = load_run(bag)
        if run.tau_alignment in ('answer', 'index') and len(run) == n_steps(run.cfg) + 1:
            return bag
        print(f'{preset} {sets}: incomplete recording (attempt {attempt + 1}), running again')
        shutil.rmtree(out)
        out.mkdir(parents=True)
    raise RuntimeError(f'{preset} {sets}: three incomplete recordings; is the machine busy?')


def evaluate(periods: tuple[float, ...], out: Path, mode: str,
             extra: dict[str, Any] | None = None, show=print,
             noise: tuple[tuple[float, float], ...] = ((0.0, 0.0),)) -> list[dict[str, Any]]:
    """The rows of the table: per noise level (σθ, σθ̇), per period, per joint."""
    rows = []
    for nq, nqd in noise:
        for period in periods:
            rows += _evaluate_one(period, nq, nqd, out, mode, extra, show)
    return rows


def _evaluate_one(period: float, nq: float, nqd: float, out: Path, mode: str,
                  extra: dict[str, Any] | None, show) -> list[dict[str, Any]]:
    from ..analysis import metrics_for_bag
    rows = []
    noisy = bool(nq or nqd)
    sets = {'loop.period': period, **(extra or {})}
    tag = f'{period * 1000:g}ms'
    if noisy:
        sets.update({'plant.noise_q': nq, 'plant.noise_qd': nqd})
        tag += f'-noise{nq:g},{nqd:g}'
    frac = TV_FRACTION[noisy]
    m_smc = metrics_for_bag(make_bag('paper_smc', sets, out / f'paper_smc-{tag}', mode))
    m_imp = metrics_for_bag(make_bag('improved_asmc', sets, out / f'improved_asmc-{tag}',
                                     mode))
    cfg = load_preset('improved_asmc', sets)
    lower = ideal_torque_tv(cfg)
    for j, name in enumerate(m_imp['joints']):
        s, i = m_smc['per_joint'][name], m_imp['per_joint'][name]
        ks_max = cfg.controller.ks_max[j]
        row = {
            'period_ms': period * 1000, 'joint': name, 'noise_q': nq, 'noise_qd': nqd,
            'tv_fraction': frac,
            'rms_smc': s['rms_error_settled_rad'], 'rms_imp': i['rms_error_settled_rad'],
            'tv_smc': s['torque_tv_rate_Nm_per_s'], 'tv_imp': i['torque_tv_rate_Nm_per_s'],
            'tv_ideal': float(lower[j]),
            'hf_imp': i['torque_power_above_20hz'], 'hf_smc': s['torque_power_above_20hz'],
            'ks_max': i['ks_max_Nm'], 'ks_bound': ks_max,
        }
        row['ok_rms'] = row['rms_imp'] <= row['rms_smc']
        row['ok_tv'] = row['tv_imp'] <= frac * row['tv_smc']
        row['tv_feasible'] = row['tv_ideal'] <= frac * row['tv_smc']
        row['ok_hf'] = row['hf_imp'] <= 0.01
        row['ok_ks'] = row['ks_max'] < ks_max
        rows.append(row)
        show(f'{tag:>7} {JOINT_SHORT[j]:<6} rms {row["rms_imp"]:.3g} vs {row["rms_smc"]:.3g}'
             f'  tv {100 * row["tv_imp"] / row["tv_smc"]:.3g} % (ideal '
             f'{100 * row["tv_ideal"] / row["tv_smc"]:.3g} %)  hf {100 * row["hf_imp"]:.3g} %')
    return rows


def machine_tag(lag: float, delay: float) -> str:
    return f'lag{1e3 * lag:g}ms-delay{1e3 * delay:g}ms'


def evaluate_machines(machines: tuple[tuple[float, float], ...], periods: tuple[float, ...],
                      out: Path, mode: str, extra: dict[str, Any] | None = None, show=print,
                      noise: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
                      ) -> list[dict[str, Any]]:
    """:func:`evaluate` on each machine (lag, delay) [s] (:func:`machine_sets`, the
    controller told the truth; ``extra`` over that), in ``out / machine_tag(...)``; each row
    with its ``lag`` and ``delay``. A period where a run diverges (offline: the plant stops)
    gives one row ``{'lag', 'delay', 'period_ms', 'noise_q', 'noise_qd', 'diverged'}``."""
    from excavator_plant.plant import PlantDiverged
    rows: list[dict[str, Any]] = []
    for lag, delay in machines:
        sets = {**machine_sets(lag, delay, (lag, delay)), **(extra or {})}
        for nq, nqd in noise:
            for period in periods:
                try:
                    got = evaluate((period,), out / machine_tag(lag, delay), mode, sets, show,
                                   ((nq, nqd),))
                except PlantDiverged as exc:
                    show(f'lag {1e3 * lag:g} ms, delay {1e3 * delay:g} ms, '
                         f'{1e3 * period:g} ms: {exc}')
                    rows.append({'lag': lag, 'delay': delay, 'period_ms': 1e3 * period,
                                 'noise_q': nq, 'noise_qd': nqd, 'diverged': str(exc)})
                    continue
                rows += [{'lag': lag, 'delay': delay, **r} for r in got]
    return rows


def machines_table(rows: list[dict[str, Any]]) -> str:
    """The rows of :func:`evaluate_machines` as one :func:`table` per machine."""
    parts = []
    for lag, delay in dict.fromkeys((r['lag'], r['delay']) for r in rows):
        mine = [r for r in rows if (r['lag'], r['delay']) == (lag, delay)]
        ok = [r for r in mine if 'diverged' not in r]
        text = f'## Actuator lag {1e3 * lag:g} ms, delay {1e3 * delay:g} ms\n\n'
        text += table(ok) if ok else ''
        for r in mine:
            if 'diverged' in r:
                text += f'\n{r["period_ms"]:g} ms: diverged ({r["diverged"]}).\n'
        parts.append(text)
    return '\n'.join(parts)


def table(rows: list[dict[str, Any]]) -> str:
    def yes(b: bool) -> str:
        return 'yes' if b else '**no**'
    head = ('| period | noise σθ, σθ̇ | joint | RMS err >1 s, paper_smc [mrad] | RMS err >1 s, '
            'improved [mrad] | ≤ SMC | TV improved / SMC | ≤ target | ideal-torque TV / SMC '
            '(lower bound) | power > 20 Hz, improved | ≤ 1 % | Ks max / bound [kN·m] |\n'
            '|---|---|---|---|---|---|---|---|---|---|---|---|\n')
    lines = []
    for r in rows:
        nz = (f'{r.get("noise_q", 0.0):g} rad, {r.get("noise_qd", 0.0):g} rad/s'
              if r.get('noise_q') or r.get('noise_qd') else 'none')
        lines.append(
            f'| {r["period_ms"]:g} ms | {nz} | {r["joint"]} | {1000 * r["rms_smc"]:.3f} | '
            f'{1000 * r["rms_imp"]:.3f} | {yes(r["ok_rms"])} | '
            f'{100 * r["tv_imp"] / r["tv_smc"]:.2f} % | '
            f'{yes(r["ok_tv"])} (≤ {100 * r.get("tv_fraction", 0.01):g} %) | '
            f'{100 * r["tv_ideal"] / r["tv_smc"]:.2f} % | {100 * r["hf_imp"]:.3f} % | '
            f'{yes(r["ok_hf"])} | {r["ks_max"] / 1000:.1f} / {r["ks_bound"] / 1000:.0f} |')
    n_ok = sum(r['ok_rms'] + r['ok_tv'] + r['ok_hf'] + r['ok_ks'] for r in rows)
    return (head + '\n'.join(lines) + f'\n\n{n_ok} of {4 * len(rows)} checks met (RMS, TV, '
            'power > 20 Hz, Ks bounded; per period, noise level and joint).\n')


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(',') if x.strip())


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--mode', choices=('lockstep', 'offline'), default=None,
                   help='lockstep: real nodes over DDS (default without noise); offline: one '
                        'process (default with sensor noise; the same runs bit for bit)')
    p.add_argument('--periods', default=','.join(f'{x:g}' for x in DEFAULT_PERIODS),
                   help='control periods in s, comma separated')
    p.add_argument('--noise-q', default='0',
                   help='sensor-noise levels: std of the angle noise [rad], comma separated, '
                        'paired with --noise-qd (default 0: perfect measurements; the TV '
                        'target is 1 %% of paper_smc\'s without noise, 10 %% with)')
    p.add_argument('--noise-qd', default='0',
                   help='std of the rate noise [rad/s] per level, as many as --noise-q')
    p.add_argument('--out', type=Path, default=Path('runs/targets'))
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='extra overrides for both presets (e.g. plant.noise_seed=3)')
    p.add_argument('--lags', default=None,
                   help='actuator lag time constants [s], comma separated: the table on each '
                        'machine of --lags x --delays (plant.actuator_*, the controller told '
                        'the same; default: the ideal torque source)')
    p.add_argument('--delays', default=None,
                   help='actuator transport delays [s], comma separated (as --lags)')
    p.add_argument('--delay-margin', action='store_true',
                   help='instead: the delay-margin table (per preset, at each of --lags '
                        '(default 0,0.05) and the --periods given: the largest actuator delay '
                        'with every joint below 1 rad/s, offline, improved_asmc told the '
                        'actuator)')


def noise_levels(noise_q: str, noise_qd: str) -> tuple[tuple[float, float], ...]:
    """The (σθ, σθ̇) levels of ``--noise-q``/``--noise-qd`` (ValueError: unpaired,
    negative or not finite)."""
    a, b = _floats(noise_q), _floats(noise_qd)
    if len(a) != len(b):
        raise ValueError(f'--noise-q has {len(a)} levels but --noise-qd {len(b)}: give one '
                         'rate noise per angle noise')
    for x in a + b:
        if not (x >= 0.0 and np.isfinite(x)):
            raise ValueError(f'noise levels must be finite and >= 0, got {x}')
    return tuple(zip(a, b))


def run(args: argparse.Namespace) -> int:
    periods = tuple(float(x) for x in args.periods.split(','))
    lags = _floats(args.lags) if args.lags else None
    delays = _floats(args.delays) if args.delays else None
    for x in (lags or ()) + (delays or ()):
        if not 0.0 <= x <= 1.0:
            print(f'excavator targets: --lags / --delays must be within 0..1 s, got {x}')
            return 2
    if args.delay_margin:
        if delays is not None:
            print('excavator targets: --delay-margin scans the delays itself; give --lags only')
            return 2
        md = delay_margin_table(periods=periods, lags=lags or (0.0, 0.05))
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / 'delay_margin.md').write_text(md)
        print(f'written {args.out / "delay_margin.md"}')
        return 0
    try:
        noise = noise_levels(args.noise_q, args.noise_qd)
    except ValueError as exc:
        print(f'excavator targets: {exc}')
        return 2
    noisy = any(q or qd for q, qd in noise)
    mode = args.mode or ('offline' if noisy else 'lockstep')
    cmd = f'excavator targets --mode {mode} --periods {args.periods}'
    if noisy:
        cmd += f' --noise-q {args.noise_q} --noise-qd {args.noise_qd}'
    if lags is None and delays is None:
        rows = evaluate(periods, args.out, mode, parse_set(args.set), noise=noise)
        md = table(rows)
    else:
        machines = tuple((lag, d) for lag in lags or (0.0,) for d in delays or (0.0,))
        rows = evaluate_machines(machines, periods, args.out, mode, parse_set(args.set),
                                 noise=noise)
        md = machines_table(rows)
        cmd += (f' --lags {args.lags}' if lags else '') + \
            (f' --delays {args.delays}' if delays else '')
    args.out.mkdir(parents=True, exist_ok=True)
    cmd += ''.join(f' --set {x}' for x in args.set)
    (args.out / 'targets.md').write_text(f'Produced by `{cmd}`.\n\n{md}')
    (args.out / 'targets.json').write_text(json.dumps(rows, indent=1))
    print(md)
    print(f'written {args.out / "targets.md"}')
    return 0
