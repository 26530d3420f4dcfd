"""``report.md`` with the metrics of several bags side by side and the figures."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

from .coverage import coverage_lines
from .figures import FIGURES, all_figures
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
    seen: dict[str, int] = {}
    for r in runs:
        seen[r.label] = seen.get(r.label, 0) + 1
    for r in runs:
        if seen[r.label] > 1:
            parent = r.path.parent.name if r.path.name == 'bag' else r.path.name
            r.label = f'{r.label} ({parent})'
    counts: dict[str, int] = {}
    for r in runs:
        counts[r.label] = counts.get(r.label, 0) + 1
        if counts[r.label] > 1:
            r.label = f'{r.label} #{counts[r.label]}'


def load_runs(bags: Sequence[Path | str], labels: Sequence[str] | None = None) -> list[Run]:
    if labels is not None and len(labels) != len(bags):
        raise BagError(f'{len(labels)} label(s) {list(labels)} for {len(bags)} bag(s)')
    runs = [load_run(b, label=labels[i] if labels else '') for i, b in enumerate(bags)]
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
    return 'from the recorded soil force' if m['E_source'] == E_RECORDED else ESTIMATE_LABEL


def markdown(results: Sequence[dict[str, Any]], figures: Sequence[Path]) -> str:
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
        lines.append(f"| {_md(m['label'])} | `{m['bag']}` | {m['preset'] or '—'} | "
                     f"{m['law'].upper()} | {st['analysed_in_run']} / {st['expected']} | "
                     f"{_fmt(m['run_length_s'], 1, '.3f')} | {_fmt(m['duration_s'], 1, '.3f')} |"
                     f" {m['torque_alignment'] or '—'} | {e_cell(m)} |")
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
    lines += ['', '## Figures', '']
    for p in figures:
        title, paper = FIGURES.get(p.name, (p.stem, '—'))
        ref = f' (cf. paper {paper})' if paper != '—' else ''
        lines += [f'### {title}{ref}', '', f'![{title}]({p.name})', '']
    return '\n'.join(lines)


def write_report(bags: Sequence[Path | str], out_dir: Path | str,
                 labels: Sequence[str] | None = None, settle: float = 1.0) -> Path:
    """Figures, ``metrics.json`` and ``report.md`` for ``bags``; returns report.md's path."""
    if not bags:
        raise BagError('no bag given')
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = load_runs(bags, labels)
    results = [metrics(r, settle) for r in runs]
    figures = all_figures(runs, out, settle)
    (out / 'metrics.json').write_text(json.dumps(results, indent=2) + '\n')
    path = out / 'report.md'
    path.write_text(markdown(results, figures) + '\n')
    return path
