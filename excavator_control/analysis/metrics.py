"""Metrics of a recorded run (the paper's Section 5 comparisons) as a JSON-ready dict; the
definitions and how E is computed: docs/ANALYSIS.md."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..core import interfaces as itf
from ..core.kinematics import tip
from excavator_plant.plant import plant_machine
from ..core.controller import soil_load
from ..core.model import ExcavatorModel, NominalModel, model_error as _model_error
from .coverage import cached, coverage, run_time, sample_period, time_base
from .reader import Run

HF_CUTOFF_HZ = 20.0
#: ``E_source`` values
E_RECORDED = 'recorded soil force'
E_ESTIMATE = 'model estimate'
#: how a model-based E is labelled wherever it is shown
ESTIMATE_LABEL = 'model-based estimate (no plant truth in the bag)'


# -- elementary metrics (pure functions of arrays) ---------------------------------------
def rms(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Root mean square along ``axis`` (NaN rows ignored)."""
    return np.sqrt(np.nanmean(np.square(x), axis=axis))


def max_abs(x: np.ndarray, axis: int = 0) -> np.ndarray:
    return np.nanmax(np.abs(x), axis=axis)


def total_variation_rate(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Σ|Δx| / (t[-1] − t[0]) per column (units of x per second)."""
    x = np.asarray(x, dtype=float)
    t = np.asarray(t, dtype=float)
    if len(t) < 2 or t[-1] == t[0]:
        return np.full(x.shape[1:], np.nan)
    return np.sum(np.abs(np.diff(x, axis=0)), axis=0) / (t[-1] - t[0])


def power_fraction_above(x: np.ndarray, dt: float, f_cut: float = HF_CUTOFF_HZ) -> np.ndarray:
    """Fraction of the power of ``x`` (per column, period ``dt``) above ``f_cut``: one-sided
    periodogram, linear trend removed, Hann window (docs/ANALYSIS.md); 0 without power."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        return power_fraction_above(x[:, None], dt, f_cut)[0]
    n = len(x)
    if n < 3:
        return np.zeros(x.shape[1])
    k = np.arange(n, dtype=float)
    basis = np.stack([np.ones(n), k - k.mean()], axis=1)
    coef, *_ = np.linalg.lstsq(basis, x, rcond=None)
    y = (x - basis @ coef) * np.hanning(n)[:, None]
    spec = np.fft.rfft(y, axis=0)
    p = np.abs(spec) ** 2
    w = np.full(len(p), 2.0)
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    p *= w[:, None]
    f = np.fft.rfftfreq(n, dt)
    total = p[1:].sum(axis=0)
    high = p[f > f_cut].sum(axis=0)
    with np.errstate(invalid='ignore', divide='ignore'):
        tiny = total <= 1e-24 * max(1.0, float(np.max(np.abs(x))) ** 2 * n)
        return np.where(tiny, 0.0, high / np.where(tiny, 1.0, total))


def correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pearson correlation per column (NaN if either is constant to rounding)."""
    scale_a = np.abs(a).max(axis=0)
    scale_b = np.abs(b).max(axis=0)
    a = a - a.mean(axis=0)
    b = b - b.mean(axis=0)
    flat = (np.abs(a).max(axis=0) <= 1e-12 * scale_a) | (np.abs(b).max(axis=0) <= 1e-12 * scale_b)
    den = np.sqrt((a * a).sum(axis=0) * (b * b).sum(axis=0))
    ok = (den > 0) & ~flat
    return np.where(ok, (a * b).sum(axis=0) / np.where(ok, den, 1.0), np.nan)


# -- derived signals --------------------------------------------------------------------------
def tracking_error(run: Run) -> np.ndarray:
    """e = θd − θ, (n, 3) rad."""
    return run.q_ref - run.q


def e_source(run: Run) -> str:
    """:data:`E_RECORDED` if the bag holds the plant's soil force (a run of our simulated
    plant), else :data:`E_ESTIMATE` (no plant truth in the bag)."""
    return E_RECORDED if run.soil is not None else E_ESTIMATE


def e_label(run: Run) -> str:
    """How E of ``run`` is named in the report and the figures."""
    if e_source(run) == E_RECORDED:
        return f'true model error E (recorded soil force, {itf.SOIL})'
    return f'model error E: {ESTIMATE_LABEL}'


def e_note(run: Run) -> str:
    """One sentence on what E of ``run`` is computed from."""
    plant = (f'the plant section of {run.plant_source}' if run.plant_source else
             'no plant section (the plant taken to be the configured machine)')
    if e_source(run) == E_RECORDED:
        return (f'E from the configuration ({run.config_source}; {plant}) and the soil force '
                f'recorded on {run.topic(itf.SOIL)} (a run of the simulated plant)')
    return (f'E is a {ESTIMATE_LABEL}: {run.topic(itf.SOIL)} is not recorded (a bridge or a '
            f'real machine), so E is computed from the configured plant model ({plant}) and '
            'soil schedule')


@cached
def model_error(run: Run) -> np.ndarray:
    """The model error E (paper, after Eq. 4) at each state, (n, 3) N·m; the true soil torque
    from the recorded soil force where the bag has it, else from the schedule."""
    cfg = run.cfg
    c = cfg.controller
    true_machine = plant_machine(cfg.machine, cfg.plant)
    true = ExcavatorModel(true_machine)
    nominal = NominalModel(ExcavatorModel(cfg.machine), c.nominal_d, c.nominal_c, c.nominal_g,
                           c.nominal_b)
    lam = np.asarray(c.lambda_, dtype=float)
    e = run.q_ref - run.q
    ed = run.qd_ref - run.qd
    qd_r = (run.qd_ref + lam * e).T
    qdd_r = (run.qdd_ref + lam * ed).T
    n = len(run.q)
    schedule = soil_load(cfg.machine, cfg.soil, cfg.planner)
    tl = schedule.torques(run.q.T, run_time(run)) if schedule is not None else np.zeros((3, n))
    tl_nominal = c.nominal_soil * tl
    if run.soil is None:
        tl_true = cfg.plant.soil_scale * tl
    else:
        plant_soil = soil_load(true_machine, cfg.soil, cfg.planner, cfg.plant.soil_scale)
        if plant_soil is None:          # no soil in the plant: τ_L = 0 whatever was recorded
            tl_true = np.where(np.isfinite(run.soil[:, 1]), 0.0, np.nan) * np.ones((3, 1))
        else:
            tl_true = plant_soil.torques_of_force(run.q.T, run.soil[:, 1], run.soil[:, 2])
    E = _model_error(true, nominal, run.q.T, run.qd.T, qd_r, qdd_r, tl_true, tl_nominal,
                     xp=np)
    return np.stack(E, axis=1)


@cached
def tip_positions(run: Run) -> tuple[np.ndarray, np.ndarray]:
    """Bucket tip (x, z) of θ and of θd, each (n, 2) m."""
    m = run.cfg.machine
    return (np.stack(tip(m, run.q.T, xp=np), axis=1),
            np.stack(tip(m, run.q_ref.T, xp=np), axis=1))


def tip_error(run: Run) -> np.ndarray:
    """|K(θ) − K(θd)| in m, (n,)."""
    a, d = tip_positions(run)
    return np.hypot(*(a - d).T)


def settled_mask(run: Run, settle: float) -> np.ndarray:
    """States at ``settle`` s or more after the plan's start (:func:`.coverage.time_base`)."""
    t0 = time_base(run).plan_start_ns
    return (run.t_ns - t0) >= itf.seconds_ns(settle)


# -- the metrics dict ----------------------------------------------------------------------------
def _clean(v: Any) -> Any:
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if math.isfinite(v) else None
    if isinstance(v, (np.integer,)):
        return int(v)
    return v


#: what is skipped without a configuration, and why
E_KEYS = ('E_rms_Nm', 'switching_E_corr', 'switching_E_rms_diff_Nm')
TIP_KEYS = ('max_error_cm', 'max_error_settled_cm', 'rms_error_cm')
NO_MODEL = ('no configuration (none recorded: no controller/config or run/config in the bag; '
            'none given: excavator analyze --config FILE)')


def skipped(run: Run) -> list[dict[str, Any]]:
    """The metrics that cannot be computed for ``run`` and why (empty with a configuration)."""
    if run.has_config:
        return []
    return [
        {'metrics': list(E_KEYS), 'reason': f'{NO_MODEL}: E needs the machine\'s and the '
         'nominal model\'s dynamics, the soil schedule and the gains (lambda)'},
        {'metrics': [f'tip.{k}' for k in TIP_KEYS], 'reason': f'{NO_MODEL}: the tip needs the '
         'machine\'s geometry (machine section)'},
        {'metrics': ['states.expected', 'states.missing_at_end'], 'reason': f'{NO_MODEL}: '
         'loop.period and loop.duration unknown: the states are counted with their median '
         'step, and the run is taken to end at its last analysed state'},
    ]


def metrics(run: Run, settle: float = 1.0) -> dict[str, Any]:
    """All metrics of one run as a JSON-ready dict (docs/ANALYSIS.md)."""
    t = run.t
    e = tracking_error(run)
    late = settled_mask(run, settle)
    per: dict[str, dict[str, Any]] = {j: {} for j in run.joints}
    model = run.has_config

    def put(key: str, values: np.ndarray | None) -> None:
        for i, j in enumerate(run.joints):
            per[j][key] = None if values is None else _clean(values[i])

    put('rms_error_rad', rms(e))
    put('max_error_rad', max_abs(e))
    put('rms_error_settled_rad', rms(e[late]) if late.any() else None)
    put('max_error_settled_rad', max_abs(e[late]) if late.any() else None)
    tau = run.tau
    if tau is not None:
        ok = np.all(np.isfinite(tau), axis=1)
        tau_ok, t_ok = tau[ok], t[ok]
        put('torque_peak_Nm', max_abs(tau_ok) if len(tau_ok) else None)
        put('torque_tv_rate_Nm_per_s', total_variation_rate(tau_ok, t_ok))
        put('torque_power_above_20hz', power_fraction_above(tau_ok, sample_period(t_ok)))
    else:
        for k in ('torque_peak_Nm', 'torque_tv_rate_Nm_per_s', 'torque_power_above_20hz'):
            put(k, None)
    E = model_error(run) if model else np.full((len(run), len(run.joints)), np.nan)
    known = np.all(np.isfinite(E), axis=1)
    put('E_rms_Nm', rms(E[known]) if known.any() else None)
    sw = run.switching
    both = known & np.all(np.isfinite(sw), axis=1) if sw is not None and model else known & False
    put('switching_E_corr', correlation(sw[both], E[both]) if both.any() else None)
    put('switching_E_rms_diff_Nm', rms(sw[both] - E[both]) if both.any() else None)
    put('ks_final_Nm', None if run.ks is None else run.ks[-1])
    put('ks_max_Nm', None if run.ks is None else np.nanmax(run.ks, axis=0))
    cov = coverage(run)
    notes = list(run.notes)
    if model and not known.all():
        notes.append(f'E unknown at {int((~known).sum())} state(s) (no usable '
                     f'{run.topic(itf.SOIL)} message): left out of the E metrics')
    if model:
        te = tip_error(run) * 100.0
        tip_m = {'max_error_cm': _clean(np.max(te)),
                 'max_error_settled_cm': _clean(np.max(te[late])) if late.any() else None,
                 'rms_error_cm': _clean(np.sqrt(np.mean(te ** 2)))}
    else:
        tip_m = {k: None for k in TIP_KEYS}
    return {
        'bag': str(run.path),
        'label': run.label,
        'namespace': run.namespace,
        'config_source': run.config_source or None,
        'plant_source': run.plant_source or None,
        'preset': run.cfg.preset,
        'law': run.cfg.controller.law if model else None,
        'joints': list(run.joints),
        'n_states': int(len(run)),
        'duration_s': _clean(t[-1] - t[0]),
        'run_length_s': float(run.cfg.loop.duration),
        'settle_s': float(settle),
        'settle_from_s': cov['plan_start_s'],
        'states': cov,
        'E_source': e_source(run) if model else None,
        'E_note': e_note(run) if model else 'E skipped: ' + NO_MODEL,
        'torque_alignment': run.tau_alignment or None,
        'per_joint': per,
        'tip': tip_m,
        'skipped': skipped(run),
        'notes': notes,
    }
