"""Offline closed loop: planner + controller + plant in one process, recorded like a DDS run.

Uses the same core objects, in the same order, as the three nodes in lockstep:
state k at t_k = k·period is published (and recorded), the controller answers
it, the plant integrates the command over one period. States k = 0 .. N are
answered, N = loop.duration / loop.period; the plant steps N times.

``joint_states`` effort is the torque held over the period that *ended* at the
stamp (zero at the first state): the torque being applied when that state was
measured.

The bag holds what the nodes publish, with the same names (resolved in ``namespace``, default
``/``): the per-step topics, the planner's plan and the plan in effect
(``controller/joint_trajectory``, the same plan: a lockstep controller tracks the plan as it
comes), and the configuration as the controller and the plant publish it
(``controller/config``, ``plant/config``; :mod:`excavator_control.messages.config_topics`).

Two kernels run the loop, bit for bit the same run (tests): :func:`simulate` evaluates the
kernel's functions interpreted (no numba imported), ``offline.simulate_log`` runs them
compiled. :func:`resolve_kernel` chooses (``auto``: compiled only when a warm-up has filled
its cache, so that a single run never compiles, and the run is long enough to repay loading
it: :mod:`.kernel_cache`); :func:`run` runs the chosen one.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core import interfaces as itf
from . import kernel_cache
from excavator_plant.plant import build_plant, measured, noise_stream

from ..core.controller import build_controller, build_plan, n_steps, period_ns
from ..core.params import RunConfig
from ..core.trajectory import Plan

#: ``--kernel`` choices of ``excavator offline``
KERNELS = ('auto', 'compiled', 'interpreted')


@dataclass
class RunLog:
    """Arrays of one run, one row per answered state."""

    joints: tuple[str, ...]
    t_ns: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    effort: np.ndarray          # torque held up to t (what /joint_states carries)
    tau: np.ndarray             # command answering the state at t
    q_ref: np.ndarray
    qd_ref: np.ndarray
    qdd_ref: np.ndarray
    s: np.ndarray
    integral: np.ndarray
    switching: np.ndarray
    ks: np.ndarray
    tau_m: np.ndarray
    soil: np.ndarray            # F, Ft, Fn [N] at t (true force acting on the plant)

    @property
    def t(self) -> np.ndarray:
        return self.t_ns / itf.NS_PER_S


def simulate(cfg: RunConfig, plan_: Plan | None = None,
             activate: bool = False) -> tuple[RunLog, Plan]:
    """Run the closed loop of ``cfg``; returns the log and the plan.

    ``activate``: start the controller on the first state as a realtime controller starts
    on its first state after activation (``ControllerCore.start``: the reference begins at
    the measured state and blends into the plan over ``start_blend``); a lockstep controller
    (the default) tracks the plan from its first point."""
    pl = plan_ if plan_ is not None else build_plan(cfg)
    ctrl = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    ctrl.set_trajectory(pl.trajectory)
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    soil = plant.model.soil
    n = n_steps(cfg) + 1
    h_ns = period_ns(cfg)
    noise = noise_stream(cfg.plant, n)
    rows: list[tuple] = []
    for k in range(n):
        t_ns = plant.t_ns
        # the controller (and the recording) see the measured state
        q, qd = measured(plant.position, plant.velocity, noise, k)
        applied = plant.applied
        if activate and k == 0:
            ctrl.start(t_ns, q, qd, cfg.controller.start_blend)
        out, ref = ctrl.step(t_ns, q, qd)
        f = soil.components(itf.ns_seconds(t_ns)) if soil is not None else (0.0, 0.0, 0.0)
        rows.append((q, qd, applied, out.tau, ref[0], ref[1], ref[2], out.s, out.integral,
                     out.switching, out.ks, out.tau_m, f))
        if k < n - 1:
            plant.step(out.tau, h_ns)
    cols = [np.array(c, dtype=float) for c in zip(*rows)]
    t_ns = np.arange(n, dtype=np.int64) * h_ns
    return RunLog(cfg.controller.joints, t_ns, *cols), pl


# -- the compiled kernel for a single run ---------------------------------------------------------
def resolve_kernel(kernel: str = 'auto', states: int | None = None) -> str:
    """``compiled`` or ``interpreted``: ``kernel`` itself, or for ``auto`` the compiled
    kernel if its cache is warm and the run has at least ``states``
    (:func:`kernel_cache.use_compiled`), else the interpreted one."""
    if kernel not in KERNELS:
        raise ValueError(f'kernel must be one of {list(KERNELS)}, got {kernel!r}')
    if kernel == 'auto':
        return 'compiled' if kernel_cache.use_compiled(states) else 'interpreted'
    return kernel


def _preload_blas() -> None:
    """numba checks for a BLAS when its CPU target first loads (``import
    scipy.linalg.cython_blas``), which runs all of ``scipy.linalg``'s ``__init__`` for one
    extension module the kernel never calls. Load that module from its file under its own
    name, so the check finds it without the package's ``__init__``; without scipy, nothing
    to do (numba's check fails fast).

    Bound to numba's check and scipy's layout, kept for the time it saves: ``excavator
    offline --preset paper_smc --kernel compiled`` whole command 1.03 s CPU with it, 1.20 s
    without (-14 %; medians of 12 interleaved rounds, 2026-12-22; the wall times of the
    same rounds 7.1 s / 8.8 s on a machine loaded ~11), and ``python -c "import numpy;
    import scipy.linalg"`` takes 0.23 s CPU more than numpy alone (bench/bench_offline.py's
    row "what offline._preload_blas saves")."""
    name = 'scipy.linalg.cython_blas'
    if name in sys.modules or 'scipy.linalg' in sys.modules:
        return
    import importlib.util
    try:
        spec = importlib.util.find_spec('scipy')
    except (ImportError, ValueError):
        return
    if spec is None or not spec.submodule_search_locations:
        return
    linalg = Path(next(iter(spec.submodule_search_locations))) / 'linalg'
    from importlib.machinery import EXTENSION_SUFFIXES
    for suffix in EXTENSION_SUFFIXES:
        f = linalg / f'cython_blas{suffix}'
        if f.is_file():
            break
    else:
        return
    try:
        mspec = importlib.util.spec_from_file_location(name, f)
        mod = importlib.util.module_from_spec(mspec)
        sys.modules[name] = mod
        mspec.loader.exec_module(mod)
    except Exception:  # noqa: BLE001 - numba then imports it the usual way
        sys.modules.pop(name, None)


def load_compiled() -> None:
    """Import the compiled kernel and load (or compile) the single run's machine code
    (``batch.warm_kernel``), then mark its cache warm (:func:`kernel_cache.mark_warm`)."""
    if 'excavator_control.sim.compiled' not in sys.modules:
        _preload_blas()
    from .batch import warm_kernel
    warm_kernel(parallel=False)
    kernel_cache.mark_warm()


def run(cfg: RunConfig, plan_: Plan | None = None,
        kernel: str = 'interpreted') -> tuple[RunLog, Plan]:
    """The run of ``cfg`` on ``kernel`` (``compiled``/``interpreted``, or ``auto``:
    :func:`resolve_kernel`): :func:`simulate` or ``offline.simulate_log``, the same run."""
    if resolve_kernel(kernel, n_steps(cfg) + 1) == 'compiled':
        return simulate_log(cfg, plan_)
    return simulate(cfg, plan_)


def write_bag(path: Path | str, cfg: RunConfig, log: RunLog, plan_: Plan,
              storage: str = 'mcap', namespace: str = '/') -> Path:
    """Write the run with the topics and types the nodes publish (see the module doc)."""
    from ..messages import bagio, codec, rosmsg
    from ..messages.config_topics import controller_yaml, plant_yaml
    names = list(log.joints)
    with bagio.BagWriter(path, storage, namespace=namespace) as bag:
        bag.write(itf.CONTROLLER_CONFIG, 0, rosmsg.string(controller_yaml(cfg)))
        bag.write(itf.PLANT_CONFIG, 0, rosmsg.string(plant_yaml(cfg.plant)))
        traj = rosmsg.joint_trajectory(plan_.trajectory)
        bag.write(itf.TRAJECTORY, 0, traj)
        bag.write(itf.CONTROLLER_TRAJECTORY, 0, traj)
        t = log.t_ns
        streams = [
            (itf.JOINT_STATES, codec.encode_joint_states(t, names, log.q, log.qd, log.effort)),
            (itf.SOIL, codec.encode_vector3_stamped(t, log.soil)),
            (itf.REFERENCE,
             codec.encode_joint_states(t, names, log.q_ref, log.qd_ref, log.qdd_ref)),
            (itf.SLIDING,
             codec.encode_joint_states(t, names, log.s, log.integral, log.switching)),
            (itf.GAINS, codec.encode_joint_states(t, names, log.ks, None, log.tau_m)),
            (itf.COMMANDS, codec.encode_answers(t, log.tau)),
        ]
        # per state, in the order the nodes publish: state and soil, then the controller's
        bag.write_interleaved(t.tolist(), streams)
    return Path(path)


def summary(log: RunLog, cfg: RunConfig, settle: float = 1.0) -> str:
    """Short text summary of tracking errors (rad) and tip error (cm)."""
    from ..core.kinematics import tip
    e = log.q_ref - log.q
    late = log.t >= settle
    rms = np.sqrt(np.mean(e**2, axis=0))
    rms_late = (np.sqrt(np.mean(e[late] ** 2, axis=0)) if late.any()
                else np.full(e.shape[1], np.nan))          # a run shorter than ``settle``
    mx = np.max(np.abs(e), axis=0)
    xa, za = tip(cfg.machine, tuple(log.q.T), np)          # every state at once
    xr, zr = tip(cfg.machine, tuple(log.q_ref.T), np)
    tip_e = np.hypot(xa - xr, za - zr)
    lines = [f'{"joint":<14}{"rms":>10}{"max":>10}{"rms>" + str(settle) + "s":>10}  [rad]']
    for j, name in enumerate(log.joints):
        lines.append(f'{name:<14}{rms[j]:>10.4g}{mx[j]:>10.4g}{rms_late[j]:>10.4g}')
    after = (f'{100 * np.max(tip_e[late]):.3g} cm' if late.any() else
             'none: the run is shorter')
    lines.append(f'max tip error {100 * np.max(tip_e):.3g} cm (after {settle} s: {after})')
    return '\n'.join(lines)


def simulate_log(cfg: RunConfig, plan_: Plan | None = None):
    """``offline.simulate(cfg)`` on the compiled kernel: the same (RunLog, Plan), bit for bit
    (tests); raises PlantDiverged where the plant would stop."""
    from excavator_plant.plant import PlantDiverged, plant_machine

    from ..core.controller import soil_load
    from .batch import _prepared, plant_scenario, simulate_batch
    pl = plan_ if plan_ is not None else build_plan(cfg)
    res = simulate_batch(cfg, [plant_scenario(cfg)], pl, record=True, parallel=False)
    n = res.n_states
    if res.diverged[0]:
        raise PlantDiverged(f'the plant stopped after the state at t = '
                            f'{res.diverged_at[0]:.6f} s')
    ref = _prepared(cfg, pl)[2]
    h_ns = itf.seconds_ns(cfg.loop.period)
    t_ns = np.arange(n, dtype=np.int64) * h_ns
    soil = soil_load(plant_machine(cfg.machine, cfg.plant), cfg.soil, cfg.planner,
                     cfg.plant.soil_scale)
    f = (np.array([soil.components(t) for t in (t_ns / 1e9).tolist()]) if soil is not None
         else np.zeros((n, 3)))
    r = {k: np.ascontiguousarray(v[0]) for k, v in res.records.items()}
    log = RunLog(cfg.controller.joints, t_ns, r['q'], r['qd'], r['effort'], r['tau'],
                 ref[:, 0:3].copy(), ref[:, 3:6].copy(), ref[:, 6:9].copy(), r['s'],
                 r['integral'], r['switching'], r['ks'], r['tau_m'], f)
    return log, pl
