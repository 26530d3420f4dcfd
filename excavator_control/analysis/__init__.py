"""Analysis of recorded runs: metrics, the paper's figures and a report (rosbags, no rclpy).

``load_run(bag)`` gives a run's arrays aligned by stamp, ``metrics(run)`` a JSON-ready dict,
``against_sim(run)`` the run against its simulation, ``report(bags, out_dir)`` the PNGs and
report.md; docs/ANALYSIS.md says what each holds.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from .against_sim import against_sim
from .coverage import coverage, time_base
from .metrics import metrics, model_error, tip_error, tracking_error
from .reader import BagError, BagScan, Run, load_run
# the function ``report(bags, out_dir, labels=None, settle=1.0, config=None, namespace=None,
# against_sim=False)`` -> report.md's path; bound after the import of the submodule, which
# binds the module under this name (it imports matplotlib only when it draws)
from .report import write_report as report

__all__ = ['BagError', 'BagScan', 'Run', 'against_sim', 'coverage', 'load_run', 'metrics',
           'metrics_for_bag', 'model_error', 'report', 'time_base', 'tip_error', 'tracking_error']


def metrics_for_bag(bag: Path | str, settle: float = 1.0, namespace: str | None = None,
                    config: Any = None) -> dict[str, Any]:
    """``metrics(load_run(bag, config=config, namespace=namespace), settle)``."""
    return metrics(load_run(bag, config=config, namespace=namespace), settle)
