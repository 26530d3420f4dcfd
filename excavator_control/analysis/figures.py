"""The paper's figures (Figs. 6, 9-14, Ks, the tip path) from recorded runs, one run or several
overlaid, as PNG files; in the run's time (:func:`.coverage.run_time`), lines broken where
states are missing. matplotlib's object API on the Agg canvas: no pyplot, no display.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..core import interfaces as itf
from .coverage import GAP_PERIODS, run_time, sample_period, time_base
from .metrics import (E_RECORDED, ESTIMATE_LABEL, e_label, e_source, model_error, tip_error,
                      tip_positions, tracking_error)
from .reader import Run

DPI = 130
TIME_LABEL = "time t [s] from the run's start"
ZOOM_WIDTH_S = 0.1
#: the most points a line of a time series is drawn with (:func:`envelope`): a figure
#: 1400 px wide shows no more, and a long run's lines stay small
MAX_POINTS = 20_000
_JOINTS = {'boom_joint': ('boom', 'θ₂'), 'stick_joint': ('stick', 'θ₃'),
           'bucket_joint': ('bucket', 'θ₄')}
_SWITCH = {'smc': 'Ks·sign(s)', 'asmc': 'Ks·Φ(s)'}


def joint_label(name: str) -> str:
    return ' '.join(_JOINTS.get(name, (name,)))


def _short(name: str) -> str:
    return _JOINTS.get(name, (name,))[0]


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), layout='constrained')
    FigureCanvasAgg(fig)
    return fig


def _per_joint(runs: Sequence[Run], width: float, height: float,
               cols: int = 1) -> tuple[Figure, Any]:
    """A figure of one row of panels per joint, in ``cols`` columns sharing their x axis."""
    fig = _figure(width, height)
    return fig, fig.subplots(len(runs[0].joints), cols, sharex='col')


def _save(fig: Figure, path: Path, title: str = '', time_axes: Sequence[Any] = ()) -> Path:
    """Label the time axes ``time_axes``, title the figure and write it to ``path``."""
    for ax in time_axes:
        ax.set_xlabel(TIME_LABEL)
    if title:
        fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    return path


def _note(ax: Any, text: str) -> None:
    """``text`` in grey in the middle of an empty panel."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha='center', va='center', color='0.4')


def _finish(ax: Any, missing: str = '', loc: str = 'best', **kw: Any) -> None:
    """Grid and legend of a panel; a panel without a line and with ``missing``: a note that
    its data was not recorded."""
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc=loc, fontsize=8, **kw)
    elif missing:
        _note(ax, f'{missing} not recorded')


def _color(i: int) -> str:
    return f'C{i % 10}'


def _same_reference(runs: Sequence[Run]) -> bool:
    r0 = runs[0]
    return all(len(r) == len(r0) and np.array_equal(r.t_ns, r0.t_ns)
               and np.allclose(r.q_ref, r0.q_ref, rtol=0, atol=1e-12) for r in runs[1:])


def _gapped(run: Run, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t, y) of a run's series with a NaN after each gap (:mod:`.coverage`), so that a
    line is broken where states are missing instead of bridging them; a long one as its
    :func:`envelope`."""
    t = run_time(run)
    gap = np.flatnonzero(np.diff(run.t_ns) > GAP_PERIODS * time_base(run).period_ns) + 1
    if not len(gap):
        return envelope(t, y)
    return envelope(np.insert(t, gap, np.nan),
                    np.insert(np.asarray(y, dtype=float), gap, np.nan, axis=0))


def envelope(t: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS
             ) -> tuple[np.ndarray, np.ndarray]:
    """A series of more than ``max_points`` rows as what a figure can show of it: each bin
    of k consecutive rows (k the fewest that gives at most ``max_points // 2`` bins) as two
    points, its least value at its first time and its greatest at its last (per column of
    a 2-D ``y``), and a NaN row after a bin that holds one (a gap stays a gap). Shorter
    series are returned as they are."""
    n = len(t)
    if n <= max_points:
        return t, y
    k = -(-n // (max_points // 2))
    pad = (-n) % k
    ys = np.asarray(y, dtype=float)
    flat = ys.reshape(n, -1)
    tt = np.pad(np.asarray(t, dtype=float), (0, pad), mode='edge').reshape(-1, k)
    yy = np.pad(flat, ((0, pad), (0, 0)), mode='edge').reshape(len(tt), k, flat.shape[1])
    hole = np.isnan(yy).any(axis=(1, 2)) | np.isnan(tt).any(axis=1)
    out_t = np.stack([np.fmin.reduce(tt, axis=1), np.fmax.reduce(tt, axis=1)], axis=1).ravel()
    out_y = np.stack([np.fmin.reduce(yy, axis=1), np.fmax.reduce(yy, axis=1)],
                     axis=1).reshape(2 * len(tt), flat.shape[1])
    at = 2 * (np.flatnonzero(hole) + 1)
    out_t, out_y = np.insert(out_t, at, np.nan), np.insert(out_y, at, np.nan, axis=0)
    return out_t, (out_y[:, 0] if ys.ndim == 1 else out_y.reshape((-1,) + ys.shape[1:]))


def run_name(run: Run) -> str:
    """The run's label, with its control law unless the label already says it (or is
    unknown: no configuration)."""
    if not run.has_config:
        return run.label
    law = run.cfg.controller.law.upper()
    return run.label if law in run.label.upper() else f'{run.label} ({law})'


def _law(run: Run) -> str:
    return _SWITCH.get(run.cfg.controller.law, 'switching term')


def _plan_start(run: Run) -> float:
    """The plan's start in the run's time [s]."""
    tb = time_base(run)
    return (tb.plan_start_ns - tb.origin_ns) / itf.NS_PER_S


def zoom_window(runs: Sequence[Run], width: float = ZOOM_WIDTH_S) -> tuple[float, float]:
    """A ``width`` s window in the middle of the first run's dig."""
    t = run_time(runs[0])
    dig = runs[0].cfg.planner.duration if runs[0].has_config else t[-1] - t[0]
    mid = _plan_start(runs[0]) + 0.5 * dig
    if not (t[0] <= mid <= t[-1] - width):
        mid = 0.5 * (t[0] + t[-1])
    return mid, mid + width


# -- Fig. 6 ------------------------------------------------------------------------------
def fig06_desired(runs: Sequence[Run], path: Path) -> Path:
    """Desired joint angles θd(t) and rates θ̇d(t) (the planner's trajectory)."""
    fig = _figure(8.0, 6.0)
    ax_q, ax_v = fig.subplots(2, 1, sharex=True)
    shown: list[tuple[np.ndarray, np.ndarray]] = []
    for i, run in enumerate(runs):
        tr = run.trajectory
        if tr is not None:
            t = tr.t - time_base(run).origin_ns / itf.NS_PER_S
            q, v = tr.positions, tr.velocities
        else:
            t, q, v = run_time(run), run.q_ref, run.qd_ref
        if any(len(q) == len(q0) and np.allclose(q, q0, atol=1e-12) for _, q0 in shown):
            continue
        shown.append((t, q))
        style = '-' if len(shown) == 1 else '--'
        suffix = '' if len(runs) == 1 or i == 0 and _same_reference(runs) else f' ({run.label})'
        for j, name in enumerate(run.joints):
            ax_q.plot(t, q[:, j], style, color=_color(j), label=joint_label(name) + suffix)
            if v is not None:
                ax_v.plot(t, v[:, j], style, color=_color(j), label=joint_label(name) + suffix)
    ax_q.set_ylabel('desired angle θd [rad]')
    ax_v.set_ylabel('desired rate θ̇d [rad/s]')
    _finish(ax_q)
    _finish(ax_v)
    slope = f'slope k = {runs[0].cfg.planner.slope:g}; ' if runs[0].has_config else ''
    return _save(fig, path, 'Desired joint trajectories of the straight-line dig '
                 f'({slope}cf. paper Fig. 6)', [ax_v])


# -- Fig. 9 / 10 ---------------------------------------------------------------------------
def fig09_tracking(runs: Sequence[Run], path: Path) -> Path:
    """θ(t) of each run against θd(t), one panel per joint."""
    fig, axes = _per_joint(runs, 8.0, 7.5)
    same = _same_reference(runs)
    for j, (ax, name) in enumerate(zip(axes, runs[0].joints)):
        for i, run in enumerate(runs):
            if i == 0 or not same:
                ax.plot(*_gapped(run, run.q_ref[:, j]), '--', color='k', lw=1.1, zorder=3,
                        label='desired θd' + ('' if same else f' ({run.label})'))
        for i, run in enumerate(runs):
            ax.plot(*_gapped(run, run.q[:, j]), color=_color(i), lw=1.5,
                    label=f'θ {run_name(run)}')
        ax.set_ylabel(f'{joint_label(name)} [rad]')
        _finish(ax)
    return _save(fig, path, 'Joint angle tracking: actual θ vs desired θd (cf. paper Fig. 9)',
                 axes[-1:])


def fig10_errors(runs: Sequence[Run], path: Path, settle: float = 1.0) -> Path:
    """e = θd − θ (left) and |e| on a log scale (right), which separates small errors."""
    fig, axes = _per_joint(runs, 11.0, 7.5, 2)
    for j, name in enumerate(runs[0].joints):
        ax_all, ax_log = axes[j]
        for i, run in enumerate(runs):
            e = tracking_error(run)[:, j] * 1e3
            ax_all.plot(*_gapped(run, e), color=_color(i), lw=1.1, label=run_name(run))
            mag = np.abs(e)
            ax_log.plot(*_gapped(run, np.where(mag > 0, mag, np.nan)), color=_color(i), lw=1.0,
                        label=run_name(run))
        ax_log.set_yscale('log')
        for ax in (ax_all, ax_log):
            ax.axvline(_plan_start(runs[0]) + settle, color='0.4', lw=0.8, ls=':')
        ax_log.grid(True, alpha=0.3)
        ax_all.axhline(0.0, color='k', lw=0.5)
        ax_all.set_ylabel(f'{_short(name)} e [mrad]')
        ax_log.set_ylabel(f'{_short(name)} |e| [mrad]')
        _finish(ax_all)
    axes[0][0].set_title(f'e = θd − θ (dotted: {settle:g} s after the plan\'s start)')
    axes[0][1].set_title('|e| on a log scale')
    return _save(fig, path, 'Joint angle tracking errors (cf. paper Fig. 10)', axes[-1])


# -- Fig. 11 ----------------------------------------------------------------------------------
def fig11_torques(runs: Sequence[Run], path: Path,
                  window: tuple[float, float] | None = None) -> Path:
    """Control torque τ: whole run (left) and a 0.1 s zoom showing chattering (right)."""
    w0, w1 = window or zoom_window(runs)
    fig, axes = _per_joint(runs, 11.0, 7.5, 2)
    for j, name in enumerate(runs[0].joints):
        ax_all, ax_zoom = axes[j]
        for i, run in enumerate(runs):
            if run.tau is None:
                continue
            tau = run.tau[:, j] / 1e3
            t = run_time(run)
            ax_all.plot(*_gapped(run, tau), color=_color(i), lw=0.8, alpha=0.85,
                        label=run_name(run))
            zm = (t >= w0) & (t <= w1)
            ax_zoom.plot(t[zm], tau[zm], color=_color(i), lw=1.0, drawstyle='steps-post',
                         marker='.', ms=2.5, label=run_name(run))
        if any(r.tau is not None for r in runs):
            ax_all.axvspan(w0, w1, color='0.5', alpha=0.25, lw=0)
        else:
            ax_all.set_xlim(min(run_time(r)[0] for r in runs),
                            max(run_time(r)[-1] for r in runs))
            ax_zoom.set_xlim(w0, w1)
        ax_all.set_ylabel(f'{_short(name)} τ [kN·m]')
        ax_zoom.grid(True, alpha=0.3)
        _finish(ax_all, itf.COMMANDS)
    axes[0][0].set_title('whole run (grey band: zoom window)')
    axes[0][1].set_title(f'zoom {w0:.2f}–{w1:.2f} s (torque held over each period)')
    return _save(fig, path, 'Control input torque (cf. paper Fig. 11)', axes[-1])


# -- Figs. 12-14 ----------------------------------------------------------------------------------
def smooth(x: np.ndarray, n: int) -> np.ndarray:
    """Centred Hann-window average over ``n`` samples (renormalised at the ends)."""
    if n <= 2:
        return np.asarray(x, dtype=float).copy()
    w = np.hanning(n + 2)[1:-1]
    num = np.convolve(x, w, mode='same')
    den = np.convolve(np.ones(len(x)), w, mode='same')
    return num / den


AVERAGE_S = 0.05


def fig_compensation(runs: Sequence[Run], joint: int, path: Path, paper_fig: int) -> Path:
    """Model error E vs the switching term that compensates it, one panel per run; E named
    for what it is computed from (:func:`.metrics.e_label`); a chattering (SMC) term drawn
    light under its 50 ms Hann average, the equivalent control it applies."""
    name = runs[0].joints[joint]
    fig = _figure(9.0, 2.0 + 2.6 * len(runs))
    axes = fig.subplots(len(runs), 1, sharex=True, squeeze=False)[:, 0]
    for i, (ax, run) in enumerate(zip(axes, runs)):
        if not run.has_config:
            _note(ax, 'E skipped: no configuration (none recorded, none given)')
            ax.set_title(run_name(run), fontsize=10, loc='left')
            continue
        E = model_error(run)[:, joint] / 1e3
        if run.switching is not None:
            sw = run.switching[:, joint] / 1e3
            chatter = run.cfg.controller.law == 'smc'
            ax.plot(*_gapped(run, sw), color=_color(i), lw=0.6, alpha=0.35 if chatter else 0.9,
                    label=f'switching term {_law(run)}')
            if chatter and len(run) > 2:
                n = max(1, int(round(AVERAGE_S / sample_period(run_time(run)))))
                ax.plot(*_gapped(run, smooth(sw, n)), color=_color(i), lw=1.4,
                        label=f'{_law(run)} averaged over {AVERAGE_S * 1e3:g} ms (Hann)')
        ax.plot(*_gapped(run, E), color='k', lw=1.4, label=e_label(run))
        ax.set_ylabel(f'{_short(name)} [kN·m]')
        estimate = '' if e_source(run) == E_RECORDED else f' — E: {ESTIMATE_LABEL}'
        ax.set_title(run_name(run) + estimate, fontsize=10, loc='left')
        _finish(ax, loc='upper right', framealpha=0.9)
    recorded = [e_source(r) == E_RECORDED for r in runs if r.has_config]
    title = f'in the {_short(name)} (cf. paper Fig. {paper_fig})'
    if recorded and all(recorded):
        title = f'Compensation of the actual error E {title}'
    else:
        where = '' if not any(recorded) else ' where marked'
        title = f'Compensation of the model error E {title}\nE: {ESTIMATE_LABEL}{where}'
    return _save(fig, path, title, axes[-1:])


# -- Ks, tip ------------------------------------------------------------------------------------
def fig_ks(runs: Sequence[Run], path: Path) -> Path:
    """Switching gain Ks(t) per joint (constant for SMC, adapted for ASMC)."""
    fig, axes = _per_joint(runs, 8.0, 7.0)
    for j, (ax, name) in enumerate(zip(axes, runs[0].joints)):
        for i, run in enumerate(runs):
            if run.ks is not None:
                ax.plot(*_gapped(run, run.ks[:, j] / 1e3), color=_color(i), lw=1.3,
                        label=run_name(run))
        ax.set_ylabel(f'{_short(name)} Ks [kN·m]')
        _finish(ax, itf.GAINS)
        ax.set_ylim(bottom=0)
    return _save(fig, path, 'Switching gain Ks (ASMC: dKs/dt = Γ s Φ(s))', axes[-1:])


def fig_tip(runs: Sequence[Run], path: Path) -> Path:
    """Bucket-tip path in the x–z plane (left) and tip position error over time (right)."""
    fig = _figure(12.0, 5.0)
    ax_p, ax_e = fig.subplots(1, 2, width_ratios=[1.5, 1.0])
    same = _same_reference(runs)
    for i, run in enumerate(runs):
        if not run.has_config:               # the tip needs the machine's geometry
            ax_e.plot([], [], color=_color(i), label=f'{run_name(run)}: tip skipped (no '
                      'configuration)')
            continue
        actual, desired = tip_positions(run)
        desired = _thinned(desired)
        if i == 0 or not same:
            ax_p.plot(desired[:, 0], desired[:, 1], '--', color='k', lw=1.2,
                      label='desired (θd)' + ('' if same else f' {run.label}'))
        path_pts = _thinned(actual)
        ax_p.plot(path_pts[:, 0], path_pts[:, 1], color=_color(i), lw=1.3, label=run_name(run))
        ax_p.plot(actual[0, 0], actual[0, 1], 'o', mfc='none', mec=_color(i), ms=6 + 3 * i)
        ax_e.plot(*_gapped(run, tip_error(run) * 100.0), color=_color(i), lw=1.2,
                  label=run_name(run))
    task = runs[0].cfg.planner
    if any(r.has_config for r in runs):
        ax_p.plot([task.start_x, task.end_x], [task.start_z, task.end_z], color='0.6', lw=4,
                  alpha=0.4, solid_capstyle='round', label='task line')
    ax_p.set_title('tip path (circle: start; axes not to scale)')
    tip_axes(ax_p)
    ax_e.set_ylabel('tip error |K(θ) − K(θd)| [cm]')
    ax_e.set_title('tip position error')
    _finish(ax_e)
    return _save(fig, path, 'Bucket tip K in the x₁–z₁ plane', [ax_e])


def _thinned(points: np.ndarray) -> np.ndarray:
    """A path of more than :data:`MAX_POINTS` points as every k-th one and the last."""
    step = -(-len(points) // MAX_POINTS)
    return np.vstack([points[::step], points[-1:]]) if step > 1 else points


def tip_axes(ax: Any) -> None:
    """Labels, grid and (where anything is drawn) the legend of a tip path panel (x–z)."""
    ax.set_xlabel('x₁ [m]')
    ax.set_ylabel('z₁ [m] (up)')
    _finish(ax)


#: file name -> (title for the report, paper figure)
FIGURES: dict[str, tuple[str, str]] = {
    'fig06_desired.png': ('Desired joint trajectories', 'Fig. 6'),
    'fig09_tracking.png': ('Tracking θ vs θd', 'Fig. 9'),
    'fig10_errors.png': ('Tracking errors', 'Fig. 10'),
    'fig11_torques.png': ('Control torques (with chattering zoom)', 'Fig. 11'),
    'fig12_E_boom.png': ('E vs switching term, boom', 'Fig. 12'),
    'fig13_E_stick.png': ('E vs switching term, stick', 'Fig. 13'),
    'fig14_E_bucket.png': ('E vs switching term, bucket', 'Fig. 14'),
    'ks.png': ('Switching gain Ks', '—'),
    'tip_path.png': ('Bucket-tip path and tip error', '—'),
}


def all_figures(runs: Sequence[Run], out_dir: Path | str, settle: float = 1.0) -> list[Path]:
    """Every figure of :data:`FIGURES` into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    compensation = ['fig12_E_boom.png', 'fig13_E_stick.png', 'fig14_E_bucket.png']
    return [fig06_desired(runs, out / 'fig06_desired.png'),
            fig09_tracking(runs, out / 'fig09_tracking.png'),
            fig10_errors(runs, out / 'fig10_errors.png', settle),
            fig11_torques(runs, out / 'fig11_torques.png'),
            *(fig_compensation(runs, j, out / compensation[j], 12 + j)
              for j in range(min(3, len(runs[0].joints)))),
            fig_ks(runs, out / 'ks.png'),
            fig_tip(runs, out / 'tip_path.png')]
