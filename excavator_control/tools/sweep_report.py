"""The report of ``excavator sweep``: the markdown (``sweep.md``) and the figures (PNGs) from
the summary :func:`excavator_control.tools.sweep.run_sweep` computes."""
from __future__ import annotations

import argparse
import math
import platform
from pathlib import Path

import numpy as np

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def cpu_model() -> str:
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _fmt(v: float | None, spec: str = '.3g') -> str:
    return '–' if v is None else format(v, spec)


def _actuator_text(meta: dict) -> str:
    (dlo, dhi), (llo, lhi) = meta['delays_s'], meta['lags_s']
    if not (dhi or lhi):
        return ''
    t = meta['told_range']
    return (f'; actuator transport delay U({1e3 * dlo:g}, {1e3 * dhi:g}) ms and lag '
            f'U({1e3 * llo:g}, {1e3 * lhi:g}) ms (plant), the controller told each × '
            f'U({1 - t:g}, {1 + t:g})')


def _actuator_of(sc: dict) -> str:
    if sc.get('actuator_delay') is None:
        return ''
    return (f', actuator delay {1e3 * sc["actuator_delay"]:g} ms, lag '
            f'{1e3 * sc["actuator_lag"]:g} ms (told {1e3 * sc["told_delay"]:g}, '
            f'{1e3 * sc["told_lag"]:g} ms)')


def _delay_table(summary: dict, controllers: list[str]) -> list[str]:
    """Success by band of the plant's actuator delay, with the Wilson 95 % interval."""
    bands = summary[controllers[0]]['by_delay']
    L = ['', '## Success rate by actuator delay (plant)', '',
         '| controller | ' + ' | '.join(
             f'{1e3 * b["delay_lo_s"]:g}–{1e3 * b["delay_hi_s"]:g} ms' for b in bands) + ' |',
         '|---|' + '---:|' * len(bands)]
    for c in controllers:
        cells = []
        for b in summary[c]['by_delay']:
            cells.append('–' if not b['n'] else
                         f'{100 * b["rate"]:.0f} % ({b["success"]}/{b["n"]}, 95 % CI '
                         f'{100 * b["ci95"][0]:.0f}–{100 * b["ci95"][1]:.0f} %, '
                         f'{b["diverged"]} div.)')
        L.append(f'| {c} | ' + ' | '.join(cells) + ' |')
    return L


def markdown(meta: dict, summary: dict, controllers: list[str], pngs: list[str],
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
         f'{meta["noise_q"]:g} rad / {meta["noise_qd"]:g} rad/s{_actuator_text(meta)}.', '',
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
    if len(summary[controllers[0]]['by_delay']) > 1:
        L += _delay_table(summary, controllers)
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
                  f'inertias × {sc["inertia_scale"]}{_actuator_of(sc)}', '',
                  '  ```', f'  {w["command"]}', '  ```']
        L.append('')
    m = meta['machine']
    L += ['## Run', '',
          f'{meta["scenario_steps"]:.4g} scenario-steps in {meta["elapsed_s"]:.1f} s '
          f'({meta["scenario_steps_per_s"]:.3g}/s) on {meta["ran_on"]} (compiled kernel); '
          f'{m["nproc"]} CPUs ({m["cpu"]}), Python {m["python"]}, numpy '
          f'{m["numpy"]}.', '']
    return '\n'.join(L)


#: the figures' margins (fixed: tight_layout's measuring of every label costs 0.1 s a figure)
MARGINS = dict(left=0.11, right=0.97, bottom=0.14, top=0.88)
WIDE = dict(left=0.06, right=0.96, bottom=0.18, top=0.85, wspace=0.3)


def plots(out: Path, controllers: list[str], per: dict, scenarios: list, periods: list[float],
          thr: float, args: argparse.Namespace) -> list[str]:
    # the object-oriented API without pyplot (its import alone is 0.4 s here), the figures
    # drawn by Agg when saved
    from matplotlib.figure import Figure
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
    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    boxes(ax, [per[c]['tip_max_settled_cm'] for c in controllers], labels,
          'max tip error [cm]', f'Max tip error for t ≥ {args.settle_max:g} s '
          f'({args.n} scenarios)\n{whisk}', hline=thr)
    fig.subplots_adjust(**MARGINS)
    fig.savefig(out / 'tip_max_error.png', dpi=110)
    files.append('tip_max_error.png')

    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
    boxes(ax, [per[c]['tip_rms_settled_cm'] for c in controllers], labels,
          'RMS tip error [cm]', f'RMS tip error for t ≥ {args.settle_rms:g} s\n{whisk}')
    fig.subplots_adjust(**MARGINS)
    fig.savefig(out / 'tip_rms_error.png', dpi=110)
    files.append('tip_rms_error.png')

    fig = Figure(figsize=(12, 4.5))
    axes = fig.subplots(1, 3)
    for j, (ax, name) in enumerate(zip(axes, ('boom', 'stick', 'bucket'))):
        boxes(ax, [per[c]['torque_tv_rate'][:, j] / 1000.0 for c in controllers],
              [c for c in controllers], 'Σ|Δτ| / T [kN m/s]', f'{name} joint')
        ax.tick_params(axis='x', labelrotation=15)
    fig.suptitle('Chattering: total variation rate of the torque (diverged runs excluded)',
                 fontsize=11)
    fig.subplots_adjust(**WIDE)
    fig.savefig(out / 'chattering.png', dpi=110)
    files.append('chattering.png')

    fig = Figure(figsize=(7, 4.5))
    ax = fig.subplots()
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
    fig.subplots_adjust(**MARGINS)
    fig.savefig(out / 'success_by_period.png', dpi=110)
    files.append('success_by_period.png')
    return files
