"""Analysis of recorded runs: metrics, the paper's figures and a report (rosbags only, no rclpy).

Python API::

    from .. import analysis
    run = analysis.load_run('runs/offline-paper_smc/bag')      # arrays, aligned by stamp
    m = analysis.metrics(run, settle=1.0)                       # JSON-ready dict
    m = analysis.metrics_for_bag('runs/offline-paper_smc/bag')
    m['states']                                                 # expected/missing states, gaps
    m['E_source']                                               # 'recorded soil force' or
                                                                # 'model estimate'
    run = analysis.load_run(bag, config='run.yaml')             # a bag without its config
    sim, cmp = analysis.against_sim(run)                        # against its simulation
    md = analysis.report(['runs/smc/bag', 'runs/asmc/bag'], 'runs/report',
                         labels=['SMC', 'ASMC'])               # PNGs + report.md

See :mod:`.reader` (alignment), :mod:`.coverage` (the run's expected states and time
base), :mod:`.metrics` (definitions), :mod:`.figures` and :mod:`.report`; docs/ANALYSIS.md.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from .against_sim import against_sim
from .coverage import coverage, time_base
from .metrics import metrics, model_error, tip_error, tracking_error
from .reader import BagError, BagScan, Run, load_run

__all__ = ['BagError', 'BagScan', 'Run', 'against_sim', 'coverage', 'load_run', 'metrics',
           'metrics_for_bag', 'model_error', 'report', 'time_base', 'tip_error', 'tracking_error']


def metrics_for_bag(bag: Path | str, settle: float = 1.0, namespace: str | None = None,
                    config: Any = None) -> dict[str, Any]:
    """``metrics(load_run(bag, config=config, namespace=namespace), settle)``."""
    return metrics(load_run(bag, config=config, namespace=namespace), settle)


def report(bags: Sequence[Path | str], out_dir: Path | str,
           labels: Sequence[str] | None = None, settle: float = 1.0, config: Any = None,
           namespace: str | None = None, against_sim: bool = False) -> Path:
    """Figures (PNG) and ``report.md`` comparing ``bags`` side by side (``against_sim``:
    each against its simulation too); returns report.md."""
    from .report import write_report
    return write_report(bags, out_dir, labels=labels, settle=settle, config=config,
                        namespace=namespace, against_sim=against_sim)
