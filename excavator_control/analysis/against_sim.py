"""A recorded run against its simulation (``excavator analyze BAG --against-sim``): the run's
configuration simulated from its first analysed state, in the bag's time, and the differences
run − simulation as metrics (docs/ANALYSIS.md, "A run against its simulation").
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from ..core import interfaces as itf
from .coverage import time_base
from .metrics import _clean, e_source, model_error, rms, tip_positions, tracking_error
from .reader import BagError, Run, Trajectory

#: what :func:`compare` compares per joint (θ, e = θd − θ, τ, E) and the unit of its keys
SIGNALS = (('position', 'rad'), ('error', 'rad'), ('torque', 'Nm'), ('E', 'Nm'))


def sim_config(run: Run) -> tuple[Any, int, bool, list[str]]:
    """``(cfg, shift_ns, activate, notes)`` of the simulation of ``run``: t = 0 at its first
    analysed state (``shift_ns``), the plan starting where it started in the run, from the
    recorded state unless the plant adds noise; ``activate`` for a realtime run."""
    if not run.has_config:
        raise BagError(f'{run.path}: --against-sim needs the run\'s configuration: none is '
                       'recorded (controller/config, run/config); give it with --config FILE')
    cfg = run.cfg
    notes: list[str] = []
    h = itf.seconds_ns(cfg.loop.period)
    shift = int(run.t_ns[0])
    tb = time_base(run)
    plant = cfg.plant
    if plant.noise_q or plant.noise_qd:
        notes.append('the plant adds measurement noise: the simulation starts from the '
                     'configured initial state, not the recorded (noisy) one')
    else:
        plant = plant.replace(initial_position=tuple(float(x) for x in run.q[0]),
                              initial_velocity=tuple(float(x) for x in run.qd[0]))
    start_ns = tb.plan_start_ns - shift
    if start_ns < 0:
        notes.append(f'the plan started {-start_ns / 1e9:.6g} s before the first analysed state: '
                     'the simulation starts it at its first state')
        start_ns = 0
    task = cfg.planner
    if itf.seconds_ns(task.start_time) != start_ns:
        task = task.replace(start_time=start_ns / itf.NS_PER_S)
    first_run_t = (shift - tb.origin_ns) / itf.NS_PER_S
    if abs(first_run_t) > 0.5 * cfg.loop.period:
        notes.append(f'the first analysed state is at t = {first_run_t:.6g} s of the run: the '
                     'simulation starts there (its t = 0) from that state')
    n = int(math.ceil((int(run.t_ns[-1]) - shift) / h))
    loop = cfg.loop
    if 0 < n < int(round(loop.duration / loop.period)):
        loop = loop.replace(duration=n * loop.period)
    sim = dataclasses.replace(cfg, plant=plant, planner=task, loop=loop)
    activate = cfg.loop.mode == 'realtime'
    return sim, shift, activate, notes


def simulate_run(run: Run) -> tuple[Run, dict[str, Any]]:
    """The simulation of ``run`` as a :class:`Run` in the simulation's own time (t = 0 at
    the run's first analysed state) and what it was run with."""
    from ..core.controller import build_plan
    from ..sim.offline import simulate
    cfg, shift, activate, notes = sim_config(run)
    plan = build_plan(cfg)
    log, plan = simulate(cfg, plan, activate=activate)
    tr = plan.trajectory
    t_pts = np.array([tr.start_ns + x for x in tr.times_ns], dtype=np.int64)
    traj = Trajectory(t_pts / itf.NS_PER_S, np.asarray(tr.positions, dtype=float),
                      np.asarray(tr.velocities, dtype=float), int(t_pts[0]))
    arrays = ('t_ns', 'q', 'qd', 'effort', 'tau', 'q_ref', 'qd_ref', 'qdd_ref', 's', 'integral',
              'switching', 'ks', 'tau_m', 'soil')
    sim = Run(path=run.path, cfg=cfg, config_text='', joints=tuple(log.joints),
              **{k: getattr(log, k) for k in arrays}, trajectory=traj, tau_alignment='answer',
              recorded_t_ns=log.t_ns, answered_t_ns=log.t_ns, label=f'{run.label} (simulation)',
              config_source='simulation', plant_source='simulation', namespace=run.namespace,
              trajectory_topic='the simulation\'s plan')
    info = {'shift_ns': shift, 'activate': activate, 'states': int(len(log.t_ns)),
            'duration_s': float(cfg.loop.duration),
            'initial_position': list(cfg.plant.initial_position),
            'initial_velocity': list(cfg.plant.initial_velocity),
            'planner_start_time_s': float(cfg.planner.start_time), 'notes': notes}
    return sim, info


def sample(sim: Run, rel_ns: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``y`` of the simulation at the run's times ``rel_ns`` (ns since the simulation's t = 0):
    the value itself where a time is a simulated state's, else linear between the two around
    it (NaN outside); and a mask of the exact ones."""
    t = sim.t_ns
    k = np.searchsorted(t, rel_ns)
    kc = np.minimum(k, len(t) - 1)
    exact = t[kc] == rel_ns
    out = np.full((len(rel_ns),) + y.shape[1:], np.nan)
    out[exact] = y[kc[exact]]
    mid = ~exact & (k > 0) & (k < len(t))
    if mid.any():
        a, b = k[mid] - 1, k[mid]
        w = ((rel_ns[mid] - t[a]) / (t[b] - t[a]))[:, None]
        out[mid] = y[a] + w * (y[b] - y[a])
    return out, exact


def compare(run: Run, sim: Run, info: dict[str, Any]) -> dict[str, Any]:
    """The differences run − simulation at the run's states, as JSON-ready metrics."""
    rel = run.t_ns - info['shift_ns']
    series = {'position': (run.q, sim.q), 'error': (tracking_error(run), tracking_error(sim)),
              'torque': (run.tau, sim.tau), 'E': (model_error(run), model_error(sim)),
              'tip': (tip_positions(run)[0], tip_positions(sim)[0])}
    pairs = {k: (a, sample(sim, rel, b)[0]) for k, (a, b) in series.items()
             if a is not None and b is not None}
    exact = sample(sim, rel, sim.q)[1]
    inside = np.all(np.isfinite(pairs['position'][1]), axis=1)
    per: dict[str, dict[str, Any]] = {j: {} for j in run.joints}
    identical = bool(exact.all())
    for key, unit in SIGNALS:
        d = np.subtract(*pairs[key]) if key in pairs else None
        ok = inside & False if d is None else np.all(np.isfinite(d), axis=1) & inside
        if d is not None:
            identical = identical and bool(np.all(d[ok] == 0.0)) and bool(ok[inside].all())
        for i, j in enumerate(run.joints):
            x = d[ok, i] if ok.any() else None
            per[j][f'{key}_max_diff_{unit}'] = None if x is None else _clean(np.max(np.abs(x)))
            per[j][f'{key}_rms_diff_{unit}'] = None if x is None else _clean(rms(x))
    a, s = pairs['E']                      # E is always known: both runs have the model
    for i, j in enumerate(run.joints):
        ka, ks = np.isfinite(a[:, i]) & inside, np.isfinite(s[:, i]) & inside
        per[j]['E_rms_Nm'] = _clean(rms(a[ka, i])) if ka.any() else None
        per[j]['E_rms_Nm_sim'] = _clean(rms(s[ks, i])) if ks.any() else None
    a, s = pairs['tip']
    dist = np.hypot(*(a - s).T) * 100.0
    ok = np.isfinite(dist) & inside
    identical = identical and bool(np.all(dist[ok] == 0.0))
    return {
        'states_compared': int(ok.sum()),
        'states_outside_simulation': int((~inside).sum()),
        'states_interpolated': int((inside & ~exact).sum()),
        'identical': identical,
        'E_source': e_source(run),
        'simulation': {k: v for k, v in info.items() if k != 'notes'},
        'per_joint': per,
        'tip': {'max_diff_cm': _clean(np.max(dist[ok])) if ok.any() else None,
                'rms_diff_cm': _clean(rms(dist[ok])) if ok.any() else None},
        'notes': list(info['notes']),
    }


def against_sim(run: Run) -> tuple[Run, dict[str, Any]]:
    """Simulate ``run`` and compare: ``(simulation, metrics)``."""
    sim, info = simulate_run(run)
    return sim, compare(run, sim, info)


# -- the overlay ----------------------------------------------------------------------------
def figure(run: Run, sim: Run, info: dict[str, Any], path: Any) -> Any:
    """θ, e, τ and E of the run and its simulation, one row per joint (the run's time)."""
    from .figures import _figure, _gapped, _save, _short, run_name
    rel0 = (info['shift_ns'] - time_base(run).origin_ns) / itf.NS_PER_S
    t_sim = sim.t_ns / itf.NS_PER_S + rel0
    series = [('position', 'θ [rad]', run.q, sim.q, 1.0),
              ('error', 'e [mrad]', tracking_error(run), tracking_error(sim), 1e3),
              ('torque', 'τ [kN·m]', run.tau, sim.tau, 1e-3),
              ('E', 'E [kN·m]', model_error(run), model_error(sim), 1e-3)]
    joints = run.joints
    est = 'recorded soil force' if run.soil is not None else 'model-based estimate'
    title = {'position': 'angle θ', 'error': 'tracking error e', 'torque': 'torque τ',
             'E': f'model error E (run: {est})'}
    fig = _figure(15.0, 7.5)
    axes = fig.subplots(len(joints), len(series), sharex=True, squeeze=False)
    for c, (key, unit, a, s, scale) in enumerate(series):
        for j, name in enumerate(joints):
            ax = axes[j][c]
            if a is not None:
                ax.plot(*_gapped(run, a[:, j] * scale), color='C0', lw=1.1, label=run_name(run))
            if s is not None:
                ax.plot(t_sim, s[:, j] * scale, '--', color='C3', lw=1.0, label='simulation')
            ax.set_ylabel(f'{_short(name)} {unit}', fontsize=8)
            ax.grid(True, alpha=0.3)
            if j == 0:
                ax.set_title(title[key], fontsize=9)
            if j == 0 and c == 0:
                ax.legend(loc='best', fontsize=7)
    return _save(fig, path, f'{run.label} against its simulation (same configuration and '
                 'initial state)', axes[-1])


def figure_tip(run: Run, sim: Run, path: Any) -> Any:
    """The tip path of the run and of its simulation in the x–z plane."""
    from .figures import _figure, _save, run_name, tip_axes
    fig = _figure(8.0, 5.0)
    ax = fig.subplots(1, 1)
    actual, desired = tip_positions(run)
    simulated, _ = tip_positions(sim)
    ax.plot(desired[:, 0], desired[:, 1], ':', color='k', lw=1.0, label='desired (θd)')
    ax.plot(actual[:, 0], actual[:, 1], color='C0', lw=1.3, label=run_name(run))
    ax.plot(simulated[:, 0], simulated[:, 1], '--', color='C3', lw=1.1, label='simulation')
    tip_axes(ax)
    return _save(fig, path, f'Bucket tip: {run.label} against its simulation')
