"""Analysis of recorded runs: metrics, the paper's figures and a report (rosbags, no rclpy).

``load_run(bag)`` gives a run's arrays aligned by stamp, ``metrics(run)`` a JSON-ready dict,
``against_sim(run)`` the run against its simulation, ``report(bags, out_dir)`` the PNGs and
report.md; docs/ANALYSIS.md says what each holds.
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
