"""``excavator analyze BAG…``: a metrics table on stdout, ``--json`` the metrics as JSON (an
object for one bag, a list for several), ``--out DIR`` the figures, metrics.json and report.md
(docs/ANALYSIS.md).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def add_analyze_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('bags', nargs='+', type=Path, metavar='BAG',
                   help='bag directories (or run directories holding bag/)')
    p.add_argument('--out', type=Path, default=None,
                   help='write figures, metrics.json and report.md into this directory')
    p.add_argument('--json', action='store_true', help='print the metrics as JSON on stdout')
    p.add_argument('--settle', type=float, default=1.0,
                   help='settling time [s]: "settled" metrics use t - t0 >= settle, t0 = the '
                        "plan's start (default 1)")
    p.add_argument('--labels', default=None,
                   help='comma-separated labels, one per bag (default: preset names)')
    p.add_argument('--config', type=Path, default=None, metavar='FILE',
                   help="the runs' parameter file (e.g. the run's config.yaml) in place of the "
                   'recorded configuration; without either, what needs the model is skipped')
    p.add_argument('--namespace', default=None, metavar='NS',
                   help='analyse the loop under /NS (default: the one loop of the bag)')
    p.add_argument('--against-sim', action='store_true',
                   help='compare each run with excavator offline of its configuration from '
                   'its first recorded state (differences as metrics, overlay figures)')


def _labels(text: str | None, n: int) -> list[str] | None:
    if text is None:
        return None
    labels = [x.strip() for x in text.split(',')]
    if len(labels) != n or not all(labels):
        raise ValueError(f'--labels {text!r}: expected {n} non-empty comma-separated labels')
    return labels


def table(results: list[dict]) -> str:
    from .coverage import coverage_lines
    from .report import PER_JOINT_ROWS, TIP_ROWS, _fmt, against_sim_lines, e_cell, skipped_lines
    labels = [m['label'] for m in results]
    w0 = max(len(t) for _, t, _, _ in PER_JOINT_ROWS) + 2
    w = max(12, *(len(x) + 2 for x in labels))
    out = [f'{"":<{w0}}' + ''.join(f'{x:>{w}}' for x in labels)]
    for key, title in TIP_ROWS:
        cells = [_fmt(m['tip'][key], 1, '.2f') for m in results]
        out.append(f'{title:<{w0}}' + ''.join(f'{c:>{w}}' for c in cells))
    for joint in results[0]['joints']:
        out.append(joint)
        for key, title, scale, spec in PER_JOINT_ROWS:
            out.append(f'  {title:<{w0 - 2}}' + ''.join(
                f'{_fmt(m["per_joint"][joint][key], scale, spec):>{w}}' for m in results))
    for m in results:
        out.append(f'loop ({m["label"]}): namespace {m["namespace"]}, configuration from '
                   f'{m["config_source"] or "nowhere (none recorded, none given)"}, plant '
                   f'section from {m["plant_source"] or "nowhere (the configured machine)"}')
        out += [f'states ({m["label"]}): {line}' for line in coverage_lines(m['states'])]
        out.append(f'E ({m["label"]}): {e_cell(m)}')
        out += [f'skipped ({m["label"]}): {line[len("skipped "):]}' for line in skipped_lines(m)]
        out += [f'simulation ({m["label"]}): {line}' for line in against_sim_lines(m)]
        out += [f'note ({m["label"]}): {note}' for note in m['notes']]
    return '\n'.join(out)


def run_analyze(args: argparse.Namespace) -> int:
    from .metrics import metrics
    from .report import load_runs, with_simulation, write_report
    labels = _labels(args.labels, len(args.bags))
    if args.config is not None and not args.config.is_file():
        raise FileNotFoundError(f'--config {args.config}: no such file')
    t0 = time.perf_counter()
    if args.out is not None:
        path = write_report(args.bags, args.out, labels=labels, settle=args.settle,
                            config=args.config, namespace=args.namespace,
                            against_sim=args.against_sim)
        results = json.loads((args.out / 'metrics.json').read_text())
        print(f'report written to {path} in {time.perf_counter() - t0:.2f} s', file=sys.stderr)
    else:
        runs = load_runs(args.bags, labels, args.config, args.namespace)
        results = [metrics(r, args.settle) for r in runs]
        if args.against_sim:
            with_simulation(runs, results)
    print(json.dumps(results[0] if len(results) == 1 else results, indent=2) if args.json
          else table(results))
    return 0
