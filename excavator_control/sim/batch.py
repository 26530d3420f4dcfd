"""Many closed-loop runs at once: the kernel's whole run, compiled, in parallel over scenarios.

:func:`simulate_batch` runs S scenarios that share one controller configuration, task and
control period: each is :func:`excavator_control.core.kernel.run_closed_loop`, the functions
``excavator offline`` and the nodes run in the same order, compiled by numba
(:mod:`excavator_control.sim.compiled`) or interpreted, bit-identical to the single run of the
scenario's configuration (tests). A :class:`Scenario` varies the plant's masses and inertias,
the soil's scale and form, the sensor noise (the offline loop's draws from its seed), the
initial pose, the actuator and what the controller is told of it, and the period; it replays
as a single run with ``--set`` (:meth:`Scenario.overrides`). A diverged scenario's metrics are
NaN. :func:`run_jobs` runs batches in this process or on a Dask cluster (docs/sweep/CLUSTER.md).
"""
from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any, Callable, Sequence

import numpy as np

from ..core import kernel as K
from ..core.interfaces import seconds_ns
from excavator_plant.plant import actuator_pack, measurement_noise, plant_actuator
from ..core.controller import build_plan
from ..core.params import MachineParams, ParameterError, RunConfig
from ..core.trajectory import Plan, TrajectorySampler

FORMS = ('paper', 'jacobian', 'none')
#: recorded histories (``record=True``): name -> first slot in a kernel history row
RECORDS = {'q': K.H_Q, 'qd': K.H_QD, 'tau': K.H_TAU, 's': K.H_S, 'ks': K.H_KS,
           'integral': K.H_INT, 'switching': K.H_SW, 'tau_m': K.H_TM, 'effort': K.H_EFF}


# -- scenarios ------------------------------------------------------------------------------------
def yaml_float(v: float) -> str:
    """repr of a float that YAML 1.1 (PyYAML) reads back as the same float."""
    s = repr(float(v))
    if 'e' in s:
        mant, _, exp = s.partition('e')
        if '.' not in mant:
            mant += '.0'
        if exp[0] not in '+-':
            exp = '+' + exp
        s = f'{mant}e{exp}'
    return s


def _yaml_list(v: Sequence[float]) -> str:
    return '[' + ','.join(yaml_float(x) for x in v) + ']'


@dataclass(frozen=True)
class Scenario:
    """What varies between the runs of a batch; all of it is expressible as RunConfig overrides.

    ``None`` means "as in the base configuration".
    """

    mass_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    inertia_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    soil_scale: float | None = None
    soil_form: str | None = None
    initial_position: tuple[float, float, float] | None = None
    initial_velocity: tuple[float, float, float] | None = None
    noise_q: float = 0.0
    noise_qd: float = 0.0
    noise_seed: int = 0
    period: float | None = None
    actuator_delay: float | None = None     # plant.actuator_delay [s]
    actuator_lag: float | None = None       # plant.actuator_lag [s]
    told_delay: float | None = None         # controller.actuator_delay [s]
    told_lag: float | None = None           # controller.actuator_lag [s]
    seed: int | None = None        # the seed this scenario was drawn from (bookkeeping only)

    def overrides(self) -> dict[str, Any]:
        """``{'section.name': value}`` that make a RunConfig run this scenario."""
        out: dict[str, Any] = {}
        if tuple(self.mass_scale) != (1.0, 1.0, 1.0):
            out['plant.mass_scale'] = list(self.mass_scale)
        if tuple(self.inertia_scale) != (1.0, 1.0, 1.0):
            out['plant.inertia_scale'] = list(self.inertia_scale)
        if self.soil_scale is not None:
            out['plant.soil_scale'] = self.soil_scale
        if self.soil_form is not None:
            out['soil.form'] = self.soil_form
        if self.initial_position is not None:
            out['plant.initial_position'] = list(self.initial_position)
        if self.initial_velocity is not None:
            out['plant.initial_velocity'] = list(self.initial_velocity)
        if self.noise_q or self.noise_qd:
            out['plant.noise_q'] = self.noise_q
            out['plant.noise_qd'] = self.noise_qd
            out['plant.noise_seed'] = self.noise_seed
        if self.period is not None:
            out['loop.period'] = self.period
        for key, v in (('plant.actuator_delay', self.actuator_delay),
                       ('plant.actuator_lag', self.actuator_lag),
                       ('controller.actuator_delay', self.told_delay),
                       ('controller.actuator_lag', self.told_lag)):
            if v is not None:
                out[key] = v
        return out

    def set_args(self) -> list[str]:
        """The overrides as ``--set key=value`` arguments (values read back exactly)."""
        args = []
        for k, v in self.overrides().items():
            if isinstance(v, list):
                s = _yaml_list(v)
            elif isinstance(v, bool) or isinstance(v, int) or isinstance(v, str):
                s = str(v)
            else:
                s = yaml_float(v)
            args.append(f'--set {k}={s}')
        return args


def plant_machine(machine: MachineParams, mass_scale: Sequence[float],
                  inertia_scale: Sequence[float]) -> MachineParams:
    """The plant's (true) machine: masses and inertias of ``machine`` times the scales.

    The same arithmetic as ``loop.build_plant`` with ``plant.mass_scale`` /
    ``plant.inertia_scale`` (one product per parameter).
    """
    ms, js = tuple(mass_scale), tuple(inertia_scale)
    if ms == (1.0, 1.0, 1.0) and js == (1.0, 1.0, 1.0):
        return machine
    return machine.replace(
        m_boom=machine.m_boom * ms[0], m_stick=machine.m_stick * ms[1],
        m_bucket=machine.m_bucket * ms[2], i_boom=machine.i_boom * js[0],
        i_stick=machine.i_stick * js[1], i_bucket=machine.i_bucket * js[2])


def _plant_pack(machine: MachineParams, mass_scale: Sequence[float],
                inertia_scale: Sequence[float]) -> tuple:
    """machine_pack of plant_machine(...) without re-validating every parameter (fast)."""
    ms, js = tuple(mass_scale), tuple(inertia_scale)
    if ms == (1.0, 1.0, 1.0) and js == (1.0, 1.0, 1.0):
        return K.machine_pack(machine)
    d = {f: getattr(machine, f) for f in machine.__dataclass_fields__}
    d.update(m_boom=machine.m_boom * ms[0], m_stick=machine.m_stick * ms[1],
             m_bucket=machine.m_bucket * ms[2], i_boom=machine.i_boom * js[0],
             i_stick=machine.i_stick * js[1], i_bucket=machine.i_bucket * js[2])
    for k in ('m_boom', 'm_stick', 'm_bucket', 'i_boom', 'i_stick', 'i_bucket'):
        if not (d[k] > 0.0 and math.isfinite(d[k])):
            raise ParameterError(f'machine.{k}: the scaled value must be > 0, got {d[k]}')
    return K.machine_pack(SimpleNamespace(**d))


def _actuator_rows(cfg: RunConfig, scenarios: Sequence[Scenario], h_ns: int,
                   p: np.ndarray) -> tuple[np.ndarray, Callable[[Scenario], tuple]]:
    """The base actuator pack and ``row(sc)``: the scenario's (law pack, actuator pack).

    The plant's actuator is :func:`actuator_pack` of the plant with the scenario's delay and
    lag, the law's is ``p`` with the delay and lag :func:`kernel.told_actuator` takes from the
    controller told the scenario's. The bounds are checked once per batch, on the smallest
    and the largest value of each (the parameters' own validation: a clear ParameterError).
    """
    pp, c = cfg.plant, cfg.controller
    for key, field_ in (('plant.actuator_delay', 'actuator_delay'),
                        ('plant.actuator_lag', 'actuator_lag'),
                        ('controller.actuator_delay', 'told_delay'),
                        ('controller.actuator_lag', 'told_lag')):
        vals = [getattr(s, field_) for s in scenarios if getattr(s, field_) is not None]
        for v in {min(vals), max(vals)} if vals else ():
            cfg.with_overrides({key: v})
    ap0 = np.array(actuator_pack(pp, h_ns))
    _, _, rate, limit, dead = plant_actuator(pp)
    h = h_ns / K.NS_PER_S

    def row(sc: Scenario) -> tuple:
        if (sc.actuator_delay, sc.actuator_lag, sc.told_delay, sc.told_lag) == (None,) * 4:
            return p, ap0
        ap = ap0
        if sc.actuator_delay is not None or sc.actuator_lag is not None:
            ap = K.actuator_pack(pp.actuator_delay if sc.actuator_delay is None
                                 else sc.actuator_delay,
                                 pp.actuator_lag if sc.actuator_lag is None else sc.actuator_lag,
                                 rate, limit, dead, h)
        law = p
        if sc.told_delay is not None or sc.told_lag is not None:
            law = p.copy()
            law[K.P_ADEL:K.P_ALAG + 1] = K.told_actuator(SimpleNamespace(
                law=c.law, slope_margin=c.slope_margin,
                actuator_delay=c.actuator_delay if sc.told_delay is None else sc.told_delay,
                actuator_lag=c.actuator_lag if sc.told_lag is None else sc.told_lag))
        return law, ap
    return ap0, row


def scenario_config(cfg: RunConfig, sc: Scenario) -> RunConfig:
    """``cfg`` with the scenario's overrides (needs the plant fields of the core)."""
    return cfg.with_overrides(sc.overrides())


def noise_arrays(n: int, std_q: float, std_qd: float,
                 seed: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The offline loop's sensor noise (loop.measurement_noise): (n, 3) for θ, then for θ̇."""
    return measurement_noise(SimpleNamespace(noise_q=std_q, noise_qd=std_qd,  # type: ignore
                                             noise_seed=seed), n)


def draw_noise_into(out: np.ndarray, std_q: float, std_qd: float, seed: int,
                    buf: np.ndarray | None = None) -> None:
    """:func:`noise_arrays` written into ``out`` (n, 6): θ's noise in columns 0..2, θ̇'s in
    3..5, bit for bit (tests). The same draws in the same order from the same generator:
    ``normal(size)`` is ``0.0 + 1.0 · z`` of the standard normal z, i.e. ``z + 0.0``
    (``1.0 · z`` is z; the sum is the same either way round), then times the standard
    deviation; without the temporary arrays (``buf``: (n, 3) scratch)."""
    n = len(out)
    if buf is None:
        buf = np.empty((n, 3))
    rng = np.random.default_rng(seed)
    for std, cols in ((std_q, slice(0, 3)), (std_qd, slice(3, 6))):
        rng.standard_normal(out=buf)
        np.add(buf, 0.0, out=buf)
        np.multiply(buf, std, out=out[:, cols])


# -- result ---------------------------------------------------------------------------------------
@dataclass
class BatchResult:
    """Per-scenario results of :func:`simulate_batch`, in the caller's scenario order.

    Tip errors are |K(θ) − K(θd)| of the *true* state (cm); joint errors e = θd − θ (rad).
    ``settle_rms`` and ``settle_max`` (s) are the start times of the RMS and max windows.
    ``records`` (``record=True``): name -> (S, n, 3), the measured θ, θ̇ and the law's
    terms of every state (as ``excavator offline`` logs them; NaN after a divergence).
    """

    scenarios: list[Scenario]
    period: float
    n_states: int
    diverged: np.ndarray              # (S,) bool
    diverged_at: np.ndarray           # (S,) time [s] of the state after which the plant stopped
    tip_max_cm: np.ndarray            # (S,) over the whole run
    tip_max_settled_cm: np.ndarray    # (S,) t >= settle_max
    tip_rms_settled_cm: np.ndarray    # (S,) t >= settle_rms
    joint_rms_settled: np.ndarray     # (S, 3) rad, t >= settle_rms
    joint_max: np.ndarray             # (S, 3) rad, whole run
    torque_tv_rate: np.ndarray        # (S, 3) N m / s: Σ|Δτ| / (t_last − t_first)
    torque_peak: np.ndarray           # (S, 3) N m
    ks_final: np.ndarray              # (S, 3)
    settle_rms: float
    settle_max: float
    elapsed: float = 0.0
    records: dict[str, np.ndarray] = field(default_factory=dict)   # name -> (S, n, 3)

    def __len__(self) -> int:
        return len(self.scenarios)


def finish_metrics(out: np.ndarray, n: int, period: float, k_rms: int,
                   k_max: int) -> dict[str, np.ndarray]:
    """The per-scenario metrics from the kernel's accumulators ``out`` (S, R_LEN)."""
    div = out[:, K.R_DIVERGED] != 0.0
    span = (n - 1) * period
    n_late = n - k_rms
    nan = np.full(len(out), np.nan)
    with np.errstate(invalid='ignore', divide='ignore'):
        tv = out[:, K.R_TV:K.R_TV + 3] / span if span > 0 else np.full((len(out), 3), np.nan)
        tip_rms = np.sqrt(out[:, K.R_TIP_SQ_LATE] / n_late) if n_late > 0 else nan.copy()
        e_rms = (np.sqrt(out[:, K.R_E_SQ:K.R_E_SQ + 3] / n_late) if n_late > 0
                 else np.full((len(out), 3), np.nan))
    late_max = out[:, K.R_TIP_MAX_LATE].copy() if n > k_max else nan.copy()
    m = dict(diverged=div, diverged_at=np.where(div, out[:, K.R_DIV_AT], np.nan),
             tip_max_cm=100.0 * out[:, K.R_TIP_MAX], tip_max_settled_cm=100.0 * late_max,
             tip_rms_settled_cm=100.0 * tip_rms, joint_rms_settled=e_rms,
             joint_max=out[:, K.R_E_MAX:K.R_E_MAX + 3].copy(), torque_tv_rate=tv,
             torque_peak=out[:, K.R_PEAK:K.R_PEAK + 3].copy(),
             ks_final=out[:, K.R_KS:K.R_KS + 3].copy())
    for k, v in m.items():
        if k not in ('diverged', 'diverged_at'):
            v[div] = np.nan
    return m


# -- the batch ------------------------------------------------------------------------------------
def reference_table(plan_: Plan, joints: tuple[str, ...], h_ns: int, n: int,
                    machine: MachineParams) -> np.ndarray:
    """(n, 11): θd, θ̇d, θ̈d at the state times k·h by the controller's sampler, and the tip
    K(θd) (x, z)."""
    sampler = TrajectorySampler(plan_.trajectory.reorder(joints))
    ref = np.empty((n, 11))
    a1, a2, a3, a4 = machine.a1, machine.a2, machine.a3, machine.a4
    for k in range(n):
        p, v, a = sampler.sample(k * h_ns)
        ref[k, 0:3], ref[k, 3:6], ref[k, 6:9] = p, v, a
        ref[k, 9:11] = K.tip(a1, a2, a3, a4, p[0], p[1], p[2])
    return ref


_PREPARED: dict[Any, tuple] = {}


def _prepared(cfg: RunConfig, plan_: Plan | None) -> tuple:
    """(law pack, nominal machine pack, reference table) of a configuration (cached)."""
    key = (cfg, id(plan_) if plan_ is not None else None)
    hit = _PREPARED.get(key)
    if hit is not None and (plan_ is None or hit[3] is plan_):
        return hit
    pl = plan_ if plan_ is not None else build_plan(cfg)
    h_ns = seconds_ns(cfg.loop.period)
    n = int(round(cfg.loop.duration / cfg.loop.period)) + 1
    val = (np.array(K.law_pack(cfg.controller, cfg.loop.period)),
           np.array(K.machine_pack(cfg.machine)),
           reference_table(pl, cfg.controller.joints, h_ns, n, cfg.machine), pl)
    if len(_PREPARED) > 64:
        _PREPARED.clear()
    _PREPARED[key] = val
    return val


def simulate_batch(cfg: RunConfig, scenarios: Sequence[Scenario], plan_: Plan | None = None, *,
                   noise: Sequence[tuple[np.ndarray, np.ndarray] | None] | None = None,
                   record: bool = False, settle_rms: float = 1.0, settle_max: float = 2.0,
                   progress: Callable[[int], None] | None = None, compiled: bool = True,
                   parallel: bool = True, block: int = 64, warm: bool = True) -> BatchResult:
    """Run the scenarios of one control period.

    ``noise``: per scenario ``None`` or (nq, nqd), each (N+1, 3), added to the state the
    controller sees (default: drawn from each scenario's ``noise_seed`` like the offline
    loop, :func:`noise_arrays`). ``record=True`` keeps every state's history
    (:data:`RECORDS`). ``compiled=False`` runs the kernel interpreted (the same functions;
    slow: tests), ``parallel=False`` compiled on this thread only. Compiled, parallel,
    without ``noise`` or ``record`` (a sweep), each scenario's noise is drawn by the kernel
    on as many threads as numba's (:func:`compiled.run_drawn_all`); else scenarios go
    to the kernel ``block`` at a time (the first block a quarter of that; the noise of a
    block is drawn while the kernel runs the one before);
    ``progress(k)`` is called after each block (drawn in the kernel: each scenario) with its
    scenario-steps (scenarios × states).
    """
    t_start = time.perf_counter()
    scenarios = list(scenarios)
    S = len(scenarios)
    if S == 0:
        raise ValueError('no scenarios')
    periods = {sc.period for sc in scenarios}
    if len(periods) != 1:
        raise ValueError(f'one batch runs one control period, got {sorted(map(str, periods))}')
    period = periods.pop()
    if period is not None:
        cfg = cfg.with_overrides({'loop.period': period})
    for sc in scenarios:
        f = sc.soil_form or cfg.soil.form
        if f not in FORMS:
            raise ParameterError(f'soil.form: must be one of {list(FORMS)}, got {f!r}')
    p, mn, ref, _ = _prepared(cfg, plan_)
    period = cfg.loop.period
    h_ns = seconds_ns(period)
    n = len(ref)
    k_rms = int(math.ceil(settle_rms / period - 1e-9))
    k_max = int(math.ceil(settle_max / period - 1e-9))
    geo = cfg.machine
    pp = cfg.plant
    ap0, law_row = _actuator_rows(cfg, scenarios, h_ns, p)
    run = None
    if compiled:
        from . import compiled as C
        if warm:
            warm_kernel(parallel)
        run = C.run_batch if parallel else C.run_batch_serial
    out = np.zeros((S, K.R_LEN))
    rec_all = np.full((S, n, K.H_LEN), np.nan) if record else None
    states = np.zeros(S, dtype=np.int64)

    def inputs(b0: int, b1: int, draw: bool = True) -> tuple:
        """The packs, initial states and noise of the block of scenarios b0 .. b1 − 1
        (``draw=False``: no noise arrays; the kernel draws them)."""
        scs = scenarios[b0:b1]
        B = len(scs)
        pb = np.empty((B, len(p)))
        ab = np.empty((B, len(ap0)))
        mp = np.empty((B, K.M_LEN))
        sp = np.empty((B, K.S_C0 + len(cfg.soil.coeffs_kn)))
        sn = np.empty_like(sp)
        x0 = np.empty((B, 6))
        noisy = np.zeros(B)
        draws = []
        for i, sc in enumerate(scs):
            form = sc.soil_form or cfg.soil.form
            pb[i], ab[i] = law_row(sc)
            mp[i] = _plant_pack(geo, sc.mass_scale, sc.inertia_scale)
            scale = pp.soil_scale if sc.soil_scale is None else sc.soil_scale
            sp[i] = K.soil_pack(geo, cfg.soil, cfg.planner, scale, form)
            sn[i] = K.soil_pack(geo, cfg.soil, cfg.planner, 1.0, form)
            x0[i, 0:3] = pp.initial_position if sc.initial_position is None \
                else sc.initial_position
            x0[i, 3:6] = pp.initial_velocity if sc.initial_velocity is None \
                else sc.initial_velocity
            if noise is None:
                noisy[i] = sc.noise_q != 0.0 or sc.noise_qd != 0.0
                draws.append(None)
            else:
                draws.append(noise[b0 + i])
                noisy[i] = draws[-1] is not None
        # (the rows of scenarios without noise are not read)
        nzs = np.empty((B, n if noisy.any() and draw else 0, 6))
        if not draw:
            return B, pb, ab, mp, sp, sn, x0, noisy, nzs
        buf = np.empty((n, 3))
        for i, nz in enumerate(draws):
            if nz is not None:
                nzs[i, :, 0:3] = nz[0][:n]
                nzs[i, :, 3:6] = nz[1][:n]
            elif noisy[i]:
                sc = scs[i]
                draw_noise_into(nzs[i], sc.noise_q, sc.noise_qd, sc.noise_seed, buf)
        return B, pb, ab, mp, sp, sn, x0, noisy, nzs

    if run is not None and parallel and noise is None and not record:
        # the sweep's case: each scenario's noise drawn by the kernel, on threads of ours
        _, pb, ab, mp, sp, sn, x0, _, _ = inputs(0, S, draw=False)
        args = (mn, ref, h_ns, pp.substeps, pp.max_rate, geo.a1, geo.a2, geo.a3, geo.a4,
                k_rms, k_max)
        C.run_drawn_all(scenarios, (pb, sn, mp, sp, ab, x0), args, out, states, n, progress)
        m = finish_metrics(out, n, period, k_rms, k_max)
        return BatchResult(scenarios=scenarios, period=period, n_states=n,
                           settle_rms=settle_rms, settle_max=settle_max,
                           elapsed=time.perf_counter() - t_start, **m)
    # the next block's inputs (numpy's normal draws release the GIL) are made while the
    # kernel runs this one (the compiled kernel releases the GIL too); the first block is a
    # quarter of the others, so that the kernel starts sooner
    from concurrent.futures import ThreadPoolExecutor
    first = max(1, block // 4) if S > block else S
    bounds = [0] + list(range(first, S, block)) + [S]
    with ThreadPoolExecutor(1) as pool:
        nxt = pool.submit(inputs, 0, bounds[1])
        for bi, b0 in enumerate(bounds[:-1]):
            B, pb, ab, mp, sp, sn, x0, noisy, nzs = nxt.result()
            if bounds[bi + 1] < S:
                nxt = pool.submit(inputs, bounds[bi + 1], bounds[bi + 2])
            rec = rec_all[b0:b0 + B] if record else np.zeros((B, 0, K.H_LEN))
            o = out[b0:b0 + B]
            args = (pb, mn, sn, mp, sp, ab, x0, ref, nzs, noisy, h_ns, pp.substeps, pp.max_rate,
                    geo.a1, geo.a2, geo.a3, geo.a4, k_rms, k_max)
            if run is not None:
                run(*args, o, rec, states[b0:b0 + B])
            else:
                _run_interpreted(args, o, rec, states[b0:b0 + B])
            if progress is not None:
                progress(B * n)
    m = finish_metrics(out, n, period, k_rms, k_max)
    res = BatchResult(scenarios=scenarios, period=period, n_states=n, settle_rms=settle_rms,
                      settle_max=settle_max, elapsed=time.perf_counter() - t_start, **m)
    if record:
        for name, j in RECORDS.items():
            res.records[name] = rec_all[:, :, j:j + 3]
    return res


def _run_interpreted(args: tuple, out: np.ndarray, rec: np.ndarray, states: np.ndarray) -> None:
    """compiled.run_batch_serial, interpreted: the kernel's functions over floats."""
    p, mn, sn, mp, sp, ap, x0, ref, nzs, noisy = args[:10]
    tup = lambda a: tuple(a.tolist())     # noqa: E731
    ref_l = ref.tolist()
    for i in range(len(x0)):
        abuf = [0.0] * (3 * int(ap[i, K.A_ND]))
        ubuf = [0.0] * (3 * K.predictor_steps(tup(p[i]), args[10] / K.NS_PER_S))
        states[i] = K.run_closed_loop(tup(p[i]), tup(mn), tup(sn[i]), tup(mp[i]), tup(sp[i]),
                                      tup(ap[i]), tup(x0[i]), ref_l, nzs[i].tolist(),
                                      bool(noisy[i]), *args[10:], abuf, ubuf, out[i], rec[i])


# -- where the batches run ----------------------------------------------------------------------
def _n_states(cfg: RunConfig, scs: Sequence[Scenario]) -> int:
    period = scs[0].period if scs and scs[0].period is not None else cfg.loop.period
    return int(round(cfg.loop.duration / period)) + 1


def group_by_period(scenarios: Sequence[Scenario], chunk: int = 500) -> list[list[int]]:
    """Indices of ``scenarios`` grouped by control period, in chunks of at most ``chunk``."""
    groups: dict[Any, list[int]] = {}
    for i, sc in enumerate(scenarios):
        groups.setdefault(sc.period, []).append(i)
    out = []
    for _, idx in sorted(groups.items(), key=lambda kv: (kv[0] is None, kv[0] or 0.0)):
        out += [idx[c:c + chunk] for c in range(0, len(idx), chunk)]
    return out


def default_workers() -> int:
    return max(1, os.cpu_count() or 1)


def run_jobs(jobs: Sequence[tuple[RunConfig, Sequence[Scenario], Plan | None]], *,
             workers: int | None = None, progress: Callable[[int], None] | None = None,
             scheduler: Any = None, **kw: Any) -> list[BatchResult]:
    """Run batches ``(cfg, scenarios, plan)``; results in the order of ``jobs``.

    ``scheduler``: None runs them here, one after the other, each on ``workers`` numba
    threads (default: all CPUs); else the address of a Dask scheduler (``tcp://host:8786``)
    or a :class:`distributed.Client`: one task per job (:func:`run_jobs_dask`).
    ``progress(n)`` receives scenario-steps (states × scenarios) as they are done.
    """
    jobs = list(jobs)
    if scheduler is not None:
        return run_jobs_dask(jobs, scheduler, progress=progress, **kw)
    from . import compiled as C
    C.set_threads(workers)
    warm_kernel()
    return [simulate_batch(cfg, scs, plan_, progress=progress, **kw)
            for cfg, scs, plan_ in jobs]


def _dask_task(cfg: RunConfig, scs: list[Scenario], kw: dict) -> BatchResult:
    """One job on a Dask worker: compiled, on the calling worker thread (run_batch_serial)."""
    return simulate_batch(cfg, scs, None, parallel=False, **kw)


def run_jobs_dask(jobs: Sequence[tuple[RunConfig, Sequence[Scenario], Plan | None]],
                  scheduler: Any, *, progress: Callable[[int], None] | None = None,
                  **kw: Any) -> list[BatchResult]:
    """The jobs as tasks of a Dask cluster (``scheduler``: an address or a Client).

    Each task builds its plan and noise itself from the configuration (so a task is a few
    kB), runs the compiled kernel on its worker thread and returns its chunk's metrics; the
    results are gathered as they complete (a worker lost afterwards costs nothing; one lost
    while running a task costs that task, which the scheduler runs again elsewhere). The
    result of a task does not depend on the worker that ran it.
    """
    from distributed import Client, as_completed
    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    try:
        futures = {}
        for i, (cfg, scs, _) in enumerate(jobs):
            fut = client.submit(_dask_task, cfg, list(scs), dict(kw), pure=False,
                                key=f'excavator-batch-{i}-{os.getpid()}-{time.time_ns()}')
            futures[fut] = i
        results: list[Any] = [None] * len(jobs)
        for fut in as_completed(list(futures)):
            i = futures[fut]
            results[i] = fut.result()
            fut.release()
            if progress is not None:
                cfg, scs, _ = jobs[i]
                progress(len(scs) * _n_states(cfg, scs))
        return results
    finally:
        if own:
            client.close()


# -- a single run on the compiled kernel ----------------------------------------------------------
def plant_scenario(cfg: RunConfig) -> Scenario:
    """The Scenario of ``cfg``'s own plant section (masses, inertias, noise)."""
    pp = cfg.plant
    return Scenario(mass_scale=pp.mass_scale, inertia_scale=pp.inertia_scale,
                    noise_q=pp.noise_q, noise_qd=pp.noise_qd, noise_seed=pp.noise_seed)


_WARM: dict[bool, float] = {}
_LOCK = threading.Lock()


def warm_kernel(parallel: bool = True) -> float:
    """Compile (or load from the cache) :func:`run_batch_serial` and, with ``parallel``,
    :func:`run_batch`, for the arrays the batch passes; returns the seconds it took in this
    process (0 once done)."""
    with _LOCK:
        todo = [p for p in ((False, True) if parallel else (False,)) if p not in _WARM]
        if not todo:
            return 0.0
        t0 = time.perf_counter()
        cfg = RunConfig().with_overrides({'loop.duration': 0.002})
        for par in todo:
            t1 = time.perf_counter()
            for record in (True, False):
                simulate_batch(cfg, [Scenario(noise_q=1e-6, noise_seed=1)], record=record,
                               parallel=par, warm=False)
            _WARM[par] = time.perf_counter() - t1
        return time.perf_counter() - t0
