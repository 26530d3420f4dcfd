"""``report.md`` with the metrics of several bags side by side and the figures."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

from .coverage import coverage_lines
from .metrics import E_RECORDED, ESTIMATE_LABEL, metrics
from .reader import BagError, Run, load_run

#: (key, header, unit scale, format) of the per-joint rows of the table.
PER_JOINT_ROWS: list[tuple[str, str, float, str]] = [
    ('rms_error_rad', 'RMS error [mrad]', 1e3, '.3f'),
    ('max_error_rad', 'max |error| [mrad]', 1e3, '.3f'),
    ('rms_error_settled_rad', 'RMS error after settling [mrad]', 1e3, '.3f'),
    ('max_error_settled_rad', 'max |error| after settling [mrad]', 1e3, '.3f'),
    ('torque_peak_Nm', 'peak |τ| [kN·m]', 1e-3, '.2f'),
    ('torque_tv_rate_Nm_per_s', 'torque variation Σ|Δτ|/T [kN·m/s]', 1e-3, '.4g'),
    ('torque_power_above_20hz', 'torque power above 20 Hz [%]', 100.0, '.2f'),
    ('E_rms_Nm', 'RMS of E [kN·m]', 1e-3, '.3f'),
    ('switching_E_corr', 'corr(switching term, E)', 1.0, '.3f'),
    ('switching_E_rms_diff_Nm', 'RMS(switching term − E) [kN·m]', 1e-3, '.3f'),
    ('ks_final_Nm', 'Ks final [kN·m]', 1e-3, '.3f'),
    ('ks_max_Nm', 'Ks max [kN·m]', 1e-3, '.3f'),
]
TIP_ROWS: list[tuple[str, str]] = [
    ('max_error_cm', 'max tip error [cm]'),
    ('max_error_settled_cm', 'max tip error after settling [cm]'),
    ('rms_error_cm', 'RMS tip error [cm]'),
]


def _fmt(v: Any, scale: float = 1.0, spec: str = '.4g') -> str:
    if v is None:
        return '—'
    return format(v * scale, spec)


def _md(text: str) -> str:
    """Escape a table cell for Markdown."""
    return text.replace('|', '\\|')


def unique_labels(runs: Sequence[Run]) -> None:
    """Make labels unique by appending the bag's run directory when they clash."""
    seen = Counter(r.label for r in runs)
    for r in runs:
        if seen[r.label] > 1:
            parent = r.path.parent.name if r.path.name == 'bag' else r.path.name
            r.label = f'{r.label} ({parent})'
    counts: dict[str, int] = {}
    for r in runs:
        counts[r.label] = counts.get(r.label, 0) + 1
        if counts[r.label] > 1:
            r.label = f'{r.label} #{counts[r.label]}'


def load_runs(bags: Sequence[Path | str], labels: Sequence[str] | None = None,
              config: Any = None, namespace: str | None = None) -> list[Run]:
    """The runs of ``bags`` (``config``, ``namespace``: for every bag, see
    :func:`.reader.load_run`)."""
    if labels is not None and len(labels) != len(bags):
        raise BagError(f'{len(labels)} label(s) {list(labels)} for {len(bags)} bag(s)')
    runs = [load_run(b, label=labels[i] if labels else '', config=config, namespace=namespace)
            for i, b in enumerate(bags)]
    if labels is None:
        unique_labels(runs)
    joints = runs[0].joints
    for r in runs[1:]:
        if r.joints != joints:
            raise BagError(f'{r.path}: joints {list(r.joints)} differ from {list(joints)} '
                           f'of {runs[0].path}; cannot compare')
    return runs


def e_cell(m: dict[str, Any]) -> str:
    """What E of a run is, for a table cell."""
    if m['E_source'] is None:
        return 'skipped (no configuration)'
    return 'from the recorded soil force' if m['E_source'] == E_RECORDED else ESTIMATE_LABEL


def skipped_lines(m: dict[str, Any]) -> list[str]:
    """What was skipped for a run and why, as sentences."""
    return [f'skipped {", ".join(x["metrics"])}: {x["reason"]}' for x in m.get('skipped', [])]


#: (key, title, unit scale, format) of the rows of the against-simulation table: the max and
#: RMS difference of θ, e [mrad], τ, E [kN·m], then the RMS of E of both
SIM_ROWS: list[tuple[str, str, float, str]] = [
    (f'{key}_{stat}_diff_{unit}', title.format(sym) + f' [{shown}]', scale, '.4g')
    for key, sym, unit, shown, scale in (('position', 'θ', 'rad', 'mrad', 1e3),
                                         ('error', 'e', 'rad', 'mrad', 1e3),
                                         ('torque', 'τ', 'Nm', 'kN·m', 1e-3),
                                         ('E', 'E', 'Nm', 'kN·m', 1e-3))
    for stat, title in (('max', 'max |Δ{}|'), ('rms', 'RMS Δ{}'))
] + [('E_rms_Nm', 'RMS of E, run [kN·m]', 1e-3, '.4g'),
     ('E_rms_Nm_sim', 'RMS of E, simulation [kN·m]', 1e-3, '.4g')]


def against_sim_lines(m: dict[str, Any]) -> list[str]:
    """The comparison with the simulation in sentences (text table)."""
    a = m.get('against_sim')
    if not a:
        return []
    sim = a['simulation']
    same = 'identical (every difference 0)' if a['identical'] else 'differs'
    how = 'started as a realtime controller' if sim['activate'] else 'lockstep'
    lines = [f'against the simulation: {a["states_compared"]} states compared '
             f'({a["states_interpolated"]} interpolated, {a["states_outside_simulation"]} '
             f'outside it); {same}; simulated {sim["states"]} states ({how}) from θ0 = '
             f'{[round(x, 6) for x in sim["initial_position"]]}',
             f'tip: max distance {_fmt(a["tip"]["max_diff_cm"], 1, ".4g")} cm, RMS '
             f'{_fmt(a["tip"]["rms_diff_cm"], 1, ".4g")} cm']
    for j, v in a['per_joint'].items():
        lines.append(f'{j}: ' + ', '.join(f'{t} {_fmt(v[k], sc, f)}' for k, t, sc, f in SIM_ROWS))
    return lines + list(a['notes'])


def markdown(results: Sequence[dict[str, Any]], figures: Sequence[Path]) -> str:
    from .figures import FIGURES          # matplotlib only where a figure is drawn
    labels = [m['label'] for m in results]
    head = '| | ' + ' | '.join(_md(x) for x in labels) + ' |'
    sep = '|---|' + '---:|' * len(labels)
    estimates = [m['label'] for m in results if m['E_source'] != E_RECORDED]
    e_text = ('E = the true model error of the paper (after Eq. 4) computed from the recorded '
              'states, the recorded configuration and the recorded soil force')
    if estimates:
        e_text = ('E = the model error of the paper (after Eq. 4) computed from the recorded '
                  'states and configuration, with the recorded soil force where the bag has '
                  f'it; for {", ".join(_md(x) for x in estimates)} E is a {ESTIMATE_LABEL}: '
                  'computed from the configured model and soil schedule')
    lines = ['# Run comparison', '',
             'Metrics of each bag side by side (definitions: `excavator_control/analysis/'
             f'metrics.py`); e = θd − θ, {e_text}.', '',
             '## Runs', '', '| label | bag | preset | law | states analysed / expected | '
             'run length [s] | analysed span [s] | torque alignment | E |',
             '|---|---|---|---|---:|---:|---:|---|---|']
    for m in results:
        st = m['states']
        law = m['law'].upper() if m['law'] else '—'
        lines.append(f"| {_md(m['label'])} | `{m['bag']}` | {m['preset'] or '—'} | "
                     f"{law} | {st['analysed_in_run']} / {st['expected']} | "
                     f"{_fmt(m['run_length_s'], 1, '.3f')} | {_fmt(m['duration_s'], 1, '.3f')} |"
                     f" {m['torque_alignment'] or '—'} | {e_cell(m)} |")
    lines += ['', '## Configuration', '']
    for m in results:
        plant = m['plant_source'] or 'none: the plant taken to be the configured machine'
        lines.append(f"- {_md(m['label'])}: loop in namespace `{m['namespace']}`; configuration "
                     f"from {_md(m['config_source'] or 'nowhere (none recorded, none given)')}; "
                     f'plant section from {_md(plant)}')
        lines += [f"- {_md(m['label'])}: {_md(x)}" for x in skipped_lines(m)]
    lines += ['', '## Recorded states', '']
    for m in results:
        lines += [f"- {_md(m['label'])}: {_md(x)}" for x in coverage_lines(m['states'])]
    notes = [(m['label'], n) for m in results for n in m['notes']]
    if notes:
        lines += [''] + [f'- {_md(lab)}: {_md(n)}' for lab, n in notes]
    lines += ['', f"## Metrics (settling time {results[0]['settle_s']:g} s after the plan's "
              'start)', '', head, sep]
    for key, title in TIP_ROWS:
        cells = [_fmt(m['tip'][key], 1, '.2f') for m in results]
        lines.append(f'| {_md(title)} | ' + ' | '.join(cells) + ' |')
    for joint in results[0]['joints']:
        lines.append(f'| **{joint}** |' + ' |' * len(labels))
        for key, title, scale, spec in PER_JOINT_ROWS:
            lines.append(f'| {_md(title)} | ' + ' | '.join(
                _fmt(m['per_joint'][joint][key], scale, spec) for m in results) + ' |')
    if estimates:
        lines += ['', f'E of {", ".join(_md(x) for x in estimates)}: {ESTIMATE_LABEL}.']
    sims = [m for m in results if m.get('against_sim')]
    if sims:
        lines += ['', '## Against the simulation', '',
                  'Each run against `excavator offline` with its configuration and its first '
                  'analysed state as the initial state (`excavator_control/analysis/'
                  'against_sim.py`); differences run − simulation at the same times.', '']
        for m in sims:
            a = m['against_sim']
            lines += [f"### {_md(m['label'])}", '']
            lines += [f'- {_md(x)}' for x in against_sim_lines(m)[:2] + a['notes']]
            lines += ['', '| | ' + ' | '.join(a['per_joint']) + ' |',
                      '|---|' + '---:|' * len(a['per_joint'])]
            for key, title, scale, spec in SIM_ROWS:
                lines.append(f'| {_md(title)} | ' + ' | '.join(
                    _fmt(v[key], scale, spec) for v in a['per_joint'].values()) + ' |')
            lines.append('')
    lines += ['', '## Figures', '']
    for p in figures:
        title, paper = FIGURES.get(p.name, (p.stem, '—'))
        ref = f' (cf. paper {paper})' if paper != '—' else ''
        lines += [f'### {title}{ref}', '', f'![{title}]({p.name})', '']
    return '\n'.join(lines)


def with_simulation(runs: Sequence[Run], results: list[dict[str, Any]],
                    out: Path | None = None) -> list[Path]:
    """``results[i]['against_sim']`` for each run (:mod:`.against_sim`); with ``out``, the
    overlay figures too (their paths)."""
    from .against_sim import against_sim, figure, figure_tip
    paths: list[Path] = []
    for i, (run, m) in enumerate(zip(runs, results)):
        sim, cmp = against_sim(run)
        m['against_sim'] = cmp
        if out is not None:
            suffix = '' if len(runs) == 1 else f'_{i + 1}'
            info = {'shift_ns': cmp['simulation']['shift_ns']}
            paths.append(figure(run, sim, info, out / f'against_sim{suffix}.png'))
            paths.append(figure_tip(run, sim, out / f'against_sim_tip{suffix}.png'))
    return paths


def write_report(bags: Sequence[Path | str], out_dir: Path | str,
                 labels: Sequence[str] | None = None, settle: float = 1.0,
                 config: Any = None, namespace: str | None = None,
                 against_sim: bool = False) -> Path:
    """Figures, ``metrics.json`` and ``report.md`` for ``bags`` (``against_sim``: each
    against its simulation too); returns report.md's path."""
    from .figures import all_figures
    if not bags:
        raise BagError('no bag given')
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = load_runs(bags, labels, config, namespace)
    results = [metrics(r, settle) for r in runs]
    figures = all_figures(runs, out, settle)
    if against_sim:
        figures += with_simulation(runs, results, out)
    (out / 'metrics.json').write_text(json.dumps(results, indent=2) + '\n')
    path = out / 'report.md'
    path.write_text(markdown(results, figures) + '\n')
    return path
