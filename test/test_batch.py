"""The compiled batch path (excavator_control.sim.batch) against the single-run path.

The batch runs the kernel's functions (excavator_control.core.kernel) compiled by numba; the
single run runs the same functions interpreted. The agreement is bit-identity, also for
SMC, whose sign(s) would turn any last-bit difference (an FMA contraction, another sin)
into a visible one. It is checked three ways:

* against ``offline.simulate`` of the RunConfig the scenario's ``--set`` overrides
  give (the replay path of ``excavator sweep``), noise included, every logged term;
* against the same batch run interpreted (``compiled=False``);
* against a scalar loop written here from ``loop.build_controller`` / ``build_plant``
  with the perturbed machine built independently, so the batch's own conversion of a
  scenario is checked too.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from excavator_control.core import controller as loop
import excavator_plant.plant as plant_mod
from excavator_control.sim import batch
from excavator_control.sim.batch import Scenario, simulate_batch
from excavator_control.sim import offline
from excavator_control.sim.offline import simulate
from excavator_control.core.params import ParameterError, load_preset, parse_set

PRESETS = ('paper_smc', 'paper_asmc', 'improved_asmc', 'improved_asmc_v1')
DURATION = 2.5          # s: past the 2 s of the success metric; keeps the test short

SCENARIOS = [
    Scenario(),
    Scenario(mass_scale=(1.2, 0.8, 1.25), inertia_scale=(0.75, 1.3, 0.9), soil_scale=1.7,
             soil_form='jacobian'),
    Scenario(mass_scale=(0.7, 1.1, 1.0), inertia_scale=(1.2, 0.8, 1.1), soil_scale=0.6,
             soil_form='paper', initial_position=(0.12, -0.62, -1.17)),
    Scenario(mass_scale=(1.05, 0.95, 0.8), soil_scale=1.3, soil_form='jacobian', noise_q=1e-4,
             noise_qd=1e-3, noise_seed=7),
    Scenario(soil_scale=2.0, soil_form='paper', noise_q=2e-4, noise_qd=0.0, noise_seed=11),
    Scenario(soil_form='none', inertia_scale=(1.3, 1.3, 1.3), noise_qd=5e-4, noise_seed=3),
]


def _replay_cfg(preset: str, sc: Scenario):
    sets = [a.split(' ', 1)[1] for a in sc.set_args()]
    return load_preset(preset, dict(parse_set(sets), **{'loop.duration': DURATION}))


LOGGED = ('q', 'qd', 'tau', 's', 'ks', 'integral', 'switching', 'tau_m', 'effort')


@pytest.mark.slow
@pytest.mark.parametrize('preset', PRESETS)
def test_batch_equals_offline_simulate(preset: str) -> None:
    """Compiled batch = interpreted batch = excavator offline, every logged term, bit for bit."""
    base = load_preset(preset, {'loop.duration': DURATION})
    res = simulate_batch(base, SCENARIOS, record=True)
    interp = simulate_batch(base, SCENARIOS, record=True, compiled=False)
    assert not res.diverged.any()
    for i, sc in enumerate(SCENARIOS):
        cfg = _replay_cfg(preset, sc)
        log, _ = simulate(cfg)
        assert res.records['q'].shape[1] == len(log.q)
        for name in LOGGED:
            got, want = res.records[name][i], getattr(log, name)
            assert np.array_equal(got, want), (preset, i, name, float(np.max(np.abs(got - want))))
            assert np.array_equal(interp.records[name][i], got), (preset, i, name)


#: one batch of machines with different actuators (and what the controller is told of each)
ACTUATED = [
    Scenario(actuator_delay=0.031, actuator_lag=0.047, told_delay=0.028, told_lag=0.052),
    Scenario(soil_form='jacobian', mass_scale=(1.1, 0.9, 1.2)),
    Scenario(actuator_delay=0.07, actuator_lag=0.0, told_delay=0.08, told_lag=0.0,
             noise_q=1e-4, noise_qd=1e-3, noise_seed=5),
    Scenario(actuator_delay=0.0, actuator_lag=0.09, told_delay=0.0, told_lag=0.075,
             soil_scale=1.5),
]


@pytest.mark.parametrize('preset', ('paper_smc', 'improved_asmc'))
def test_batch_of_different_actuators_equals_offline_runs(preset: str) -> None:
    """Each scenario's actuator and told actuator reach the kernel within one batch: compiled
    = interpreted = excavator offline of the replay overrides, bit for bit."""
    base = load_preset(preset, {'loop.duration': 1.0, 'loop.period': 0.002})
    res = simulate_batch(base, ACTUATED, record=True)
    interp = simulate_batch(base, ACTUATED, record=True, compiled=False)
    for i, sc in enumerate(ACTUATED):
        cfg = _replay_cfg(preset, sc).with_overrides({'loop.duration': 1.0,
                                                      'loop.period': 0.002})
        if sc.actuator_delay is not None:
            assert (cfg.plant.actuator_delay, cfg.plant.actuator_lag,
                    cfg.controller.actuator_delay, cfg.controller.actuator_lag) == (
                sc.actuator_delay, sc.actuator_lag, sc.told_delay, sc.told_lag)
        log, _ = simulate(cfg)
        for name in LOGGED:
            got = res.records[name][i]
            assert np.array_equal(got, getattr(log, name)), (preset, i, name)
            assert np.array_equal(interp.records[name][i], got), (preset, i, name)
    # the actuator acts: the same machine without one runs otherwise
    assert not np.array_equal(res.records['tau'][0], simulate_batch(
        base, [Scenario()], record=True).records['tau'][0])


def test_actuator_out_of_bounds_is_refused_by_the_batch() -> None:
    cfg = load_preset('paper_smc', {'loop.duration': 0.1})
    with pytest.raises(ParameterError, match='actuator_delay'):
        simulate_batch(cfg, [Scenario(), Scenario(actuator_delay=1.5)], compiled=False)
    with pytest.raises(ParameterError, match='actuator_lag'):
        simulate_batch(cfg, [Scenario(told_lag=-0.1)], compiled=False)


def _scalar_loop(cfg, sc: Scenario, plan_):
    """offline.simulate written out with an independently built perturbed plant."""
    m = cfg.machine
    ms, js = sc.mass_scale, sc.inertia_scale
    true = m.replace(m_boom=m.m_boom * ms[0], m_stick=m.m_stick * ms[1],
                     m_bucket=m.m_bucket * ms[2], i_boom=m.i_boom * js[0],
                     i_stick=m.i_stick * js[1], i_bucket=m.i_bucket * js[2])
    soil = cfg.soil.replace(form=sc.soil_form) if sc.soil_form else cfg.soil
    pp = cfg.plant.replace(soil_scale=sc.soil_scale if sc.soil_scale is not None
                           else cfg.plant.soil_scale,
                           initial_position=sc.initial_position or cfg.plant.initial_position)
    ctrl = loop.build_controller(m, soil, cfg.planner, cfg.controller)
    ctrl.set_trajectory(plan_.trajectory)
    plant = plant_mod.build_plant(true, soil, cfg.planner, pp)
    n = loop.n_steps(cfg) + 1
    h_ns = loop.period_ns(cfg)
    rng = np.random.default_rng(sc.noise_seed)
    nq = rng.normal(size=(n, 3)) * sc.noise_q
    nqd = rng.normal(size=(n, 3)) * sc.noise_qd
    qs, taus = [], []
    for k in range(n):
        q, qd = plant.position, plant.velocity
        a, b = nq[k].tolist(), nqd[k].tolist()
        qm = tuple(q[j] + a[j] for j in range(3))
        qdm = tuple(qd[j] + b[j] for j in range(3))
        out, _ = ctrl.step(plant.t_ns, qm, qdm)
        qs.append(qm)
        taus.append(out.tau)
        if k < n - 1:
            plant.step(out.tau, h_ns)
    return np.array(qs), np.array(taus)


@pytest.mark.parametrize('preset', PRESETS)
def test_batch_equals_scalar_loop_with_noise(preset: str) -> None:
    """Measured state and torques against a scalar loop; explicit noise hook."""
    cfg = load_preset(preset, {'loop.duration': 1.5})
    plan_ = loop.build_plan(cfg)
    scs = [SCENARIOS[1], SCENARIOS[3], SCENARIOS[4]]
    n = loop.n_steps(cfg) + 1
    # the noise hook: explicit arrays give the same result as the scenario's seeds
    noise = [batch.noise_arrays(n, s.noise_q, s.noise_qd, s.noise_seed) for s in scs]
    res = simulate_batch(cfg, scs, plan_, record=True, noise=noise)
    for i, sc in enumerate(scs):
        q, tau = _scalar_loop(cfg, sc, plan_)
        assert np.array_equal(res.records['q'][i], q), (preset, i,
                                                        np.max(np.abs(res.records['q'][i] - q)))
        assert np.array_equal(res.records['tau'][i], tau)


def test_noise_drawn_into_the_block_is_the_offline_loops() -> None:
    """The batch's noise, drawn straight into its (n, 6) block, = loop.measurement_noise bit
    for bit (the same draws in the same order), for standard deviations with and without a
    zero, over many seeds."""
    n = 257
    out = np.full((n, 6), np.nan)
    for seed in range(60):
        for std_q, std_qd in ((1e-4, 1e-3), (2e-4, 0.0), (0.0, 5e-4), (3.7, 1e-300)):
            nq, nqd = batch.noise_arrays(n, std_q, std_qd, seed)
            batch.draw_noise_into(out, std_q, std_qd, seed)
            assert np.array_equal(out[:, 0:3].view(np.int64), nq.view(np.int64)), seed
            assert np.array_equal(out[:, 3:6].view(np.int64), nqd.view(np.int64)), seed


def test_period_grouping_and_order() -> None:
    """simulate per period; results come back per scenario whatever the form order."""
    cfg = load_preset('improved_asmc', {'loop.duration': 0.6})
    scs = [Scenario(soil_form='jacobian', period=0.002), Scenario(soil_form='paper', period=0.002),
           Scenario(soil_form='jacobian', soil_scale=0.5, period=0.002)]
    res = simulate_batch(cfg, scs, record=True)
    assert res.period == 0.002 and res.n_states == 301
    for i, sc in enumerate(scs):
        log, _ = simulate(_replay_cfg('improved_asmc', sc).with_overrides(
            {'loop.duration': 0.6}))
        assert np.array_equal(res.records['q'][i], log.q)
    groups = batch.group_by_period([Scenario(period=0.001), Scenario(period=0.002),
                                    Scenario(period=0.001)], chunk=1)
    assert groups == [[0], [2], [1]]
    with pytest.raises(ValueError, match='one control period'):
        simulate_batch(cfg, [Scenario(period=0.001), Scenario(period=0.002)])


def test_metrics_match_offline_log() -> None:
    """The kernel's metrics = the same sums over the single run's log, in the same order."""
    from excavator_control.core import kernel as K
    cfg = load_preset('paper_asmc', {'loop.duration': 2.5})
    sc = SCENARIOS[2]                      # no noise: the log's state is the true state
    res = simulate_batch(cfg, [sc])
    log, _ = simulate(_replay_cfg('paper_asmc', sc))
    g = cfg.machine
    te = []
    for a, b in zip(log.q.tolist(), log.q_ref.tolist()):
        kx, kz = K.tip(g.a1, g.a2, g.a3, g.a4, *a)
        rx, rz = K.tip(g.a1, g.a2, g.a3, g.a4, *b)
        te.append(math.sqrt((kx - rx) * (kx - rx) + (kz - rz) * (kz - rz)))
    te = np.array(te)
    t = log.t
    sq = 0.0
    for v in te[t >= 1.0]:
        sq += v * v
    assert res.tip_max_settled_cm[0] == 100.0 * te[t >= 2.0].max()
    assert res.tip_rms_settled_cm[0] == 100.0 * math.sqrt(sq / int(np.sum(t >= 1.0)))
    assert res.tip_max_cm[0] == 100.0 * te.max()
    # against independent numpy sums (other summation order)
    assert res.tip_rms_settled_cm[0] == pytest.approx(
        100.0 * np.sqrt(np.mean(te[t >= 1.0] ** 2)), rel=1e-12)
    tv = np.sum(np.abs(np.diff(log.tau, axis=0)), axis=0) / (t[-1] - t[0])
    assert np.allclose(res.torque_tv_rate[0], tv, rtol=1e-9)
    assert np.array_equal(res.torque_peak[0], np.abs(log.tau).max(axis=0))
    assert np.array_equal(res.ks_final[0], log.ks[-1])
    e = log.q_ref - log.q
    assert np.array_equal(res.joint_max[0], np.abs(e).max(axis=0))
    assert np.allclose(res.joint_rms_settled[0], np.sqrt(np.mean(e[t >= 1.0] ** 2, axis=0)),
                       rtol=1e-9)


def test_divergence_is_flagged_like_the_plant() -> None:
    """A tiny max_rate makes the plant stop: the batch flags the scenario at that state."""
    from excavator_plant.plant import PlantDiverged
    cfg = load_preset('paper_smc', {'loop.duration': 0.5, 'plant.max_rate': 0.05})
    res = simulate_batch(cfg, [Scenario(), Scenario(soil_scale=0.0)])
    with pytest.raises(PlantDiverged) as exc:
        simulate(cfg)
    import re
    t_scalar = float(re.search(r't = (\d+\.\d+)', str(exc.value)).group(1))
    assert res.diverged[0]
    assert res.diverged_at[0] == pytest.approx(t_scalar, abs=1e-6)
    assert math.isnan(res.tip_max_settled_cm[0])


def test_replay_arguments_read_back_exactly() -> None:
    sc = Scenario(mass_scale=(0.7123, 1.0, 1.3), soil_scale=1e-05, period=0.0005,
                  initial_position=(0.1000001, -0.6, -1.2), noise_q=1e-4, noise_seed=2**32 - 1)
    cfg = load_preset('paper_smc', parse_set([a.split(' ', 1)[1] for a in sc.set_args()]))
    assert cfg.plant.mass_scale == sc.mass_scale
    assert cfg.plant.soil_scale == 1e-05
    assert cfg.loop.period == 0.0005
    assert cfg.plant.initial_position == sc.initial_position
    assert cfg.plant.noise_seed == 2**32 - 1
    sc = Scenario(actuator_delay=0.01234, actuator_lag=1e-05, told_delay=0.0, told_lag=0.09876)
    cfg = load_preset('improved_asmc', parse_set([a.split(' ', 1)[1] for a in sc.set_args()]))
    assert (cfg.plant.actuator_delay, cfg.plant.actuator_lag) == (0.01234, 1e-05)
    assert (cfg.controller.actuator_delay, cfg.controller.actuator_lag) == (0.0, 0.09876)
    assert batch.plant_machine(cfg.machine, sc.mass_scale, sc.inertia_scale) == \
        plant_mod.plant_machine(cfg.machine, cfg.plant)


@pytest.mark.slow
def test_compiled_functions_equal_interpreted() -> None:
    """Each compiled kernel function = the interpreted one on random arguments (no FMA
    contraction, no reassociation, libm trigonometry), for every soil form and law option."""
    from excavator_control.sim import compiled as C
    from excavator_control.core import kernel as K
    from excavator_control.core.params import MachineParams, SoilParams, TaskParams
    rng = np.random.default_rng(5)
    m = K.machine_pack(MachineParams().replace(b_boom=400.0, b_stick=150.0, b_bucket=60.0))
    for form in ('paper', 'jacobian', 'none'):
        sp = K.soil_pack(MachineParams(), SoilParams(form=form), TaskParams(), 1.3)
        for _ in range(200):
            q = tuple(rng.uniform(-2.0, 2.0, 3).tolist())
            qd = tuple(rng.uniform(-1.0, 1.0, 3).tolist())
            u = tuple(rng.uniform(-1e5, 1e5, 3).tolist())
            t = float(rng.uniform(-0.5, 6.5))
            x = q + qd
            assert C.K.soil_torque(sp, *q, t) == K.soil_torque(sp, *q, t)
            assert C.K.dynamics(t, x, u, (m, sp)) == K.dynamics(t, x, u, (m, sp))
            assert C.K.plant_period((m, sp), t, 0.002, 2, x, u) == \
                K.plant_period((m, sp), t, 0.002, 2, x, u)
    for preset in PRESETS:
        c = load_preset(preset).controller
        for opts in ({}, {'leakage': 3.0, 'integral_limit': (0.01,) * 3,
                          'torque_limit': (5e3,) * 3, 'ks0': (10.0,) * 3},
                     {'actuator_delay': 0.01, 'actuator_lag': 0.02}):
            p = K.law_pack(c.replace(**opts), 0.001)
            for _ in range(200):
                args = [tuple(rng.uniform(-1.0, 1.0, 3).tolist()) for _ in range(5)]
                state = [tuple(rng.uniform(0.0, 1e3, 3).tolist()) for _ in range(3)]
                dt = float(rng.choice([0.0, 0.001, 0.005]))
                # an estimator state with history (every branch of the filter and the noise
                # estimate), or the fresh one
                xk = tuple(rng.uniform(-1e-2, 1e-2, K.E_LEN).tolist())
                xk = (xk[:K.E_VQ] + (1e-7,) * 6 + (float(rng.choice([0.0, 2.0, 3.0])),)
                      + xk[K.E_Y:])
                nu = 3 * K.predictor_steps(p, dt)
                for x in (xk, K.estimator_init(p)):
                    for adapt in (True, False):
                        ub = rng.uniform(-1e3, 1e3, nu)
                        ubc = ub.copy()
                        want = K.law_step(p, m, sp, 2.0, dt, *args, *state, x, adapt,
                                          ub.tolist())
                        assert C.K.law_step(p, m, sp, 2.0, dt, *args, *state, x, adapt,
                                            ubc) == want


def test_interpreted_paths_do_not_load_numba() -> None:
    """The nodes and the single run evaluate the kernel interpreted: importing them (and
    running an offline simulation) loads no numba."""
    import subprocess
    import sys
    code = ('import sys; import excavator_control.nodes.controller, excavator_plant.node, '
            'excavator_control.sim.offline as o; '
            'from excavator_control.core.params import load_preset; '
            "o.simulate(load_preset('paper_smc', {'loop.duration': 0.01})); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite')))")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True, timeout=120).stdout
    assert out.strip() == '[]', out


@pytest.mark.parametrize('preset', PRESETS)
def test_single_run_on_the_compiled_kernel_is_excavator_offline(preset: str) -> None:
    """offline.simulate_log (one run, compiled) = offline.simulate (interpreted), every column."""
    cfg = _replay_cfg(preset, SCENARIOS[3])
    a, _ = simulate(cfg)
    b, _ = offline.simulate_log(cfg)
    for name in ('t_ns', 'q', 'qd', 'effort', 'tau', 'q_ref', 'qd_ref', 'qdd_ref', 's',
                 'integral', 'switching', 'ks', 'tau_m', 'soil'):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def _lockstep_run(cfg, out):
    """The nodes in lockstep over DDS, recorded; the recording as a Run (a recorder starved
    of CPU can lose samples: up to three attempts for a complete one)."""
    import shutil

    from excavator_control.analysis import load_run
    from excavator_control.tools.launcher import run_loop
    for _ in range(3):
        shutil.rmtree(out, ignore_errors=True)
        summary = run_loop(cfg, out, progress=False, print_fn=lambda *a: None)
        assert summary.get('status') == 'ok', summary
        run = load_run(out / 'bag')
        if len(run) == loop.n_steps(cfg) + 1 and run.tau is not None:
            return run
    raise AssertionError('three incomplete recordings')


@pytest.mark.dds
@pytest.mark.parametrize('preset', PRESETS)
def test_compiled_interpreted_lockstep_and_offline_agree(preset: str, tmp_path) -> None:
    """One run four ways, bit for bit: the planner, controller and plant nodes in lockstep over
    DDS (recorded bag), excavator offline, the kernel's run interpreted and compiled."""
    # the presets as they are (the plant node adds no plant.noise_*)
    cfg = load_preset(preset, {'loop.duration': 1.0})
    run = _lockstep_run(cfg, tmp_path / 'dds')
    log, _ = simulate(cfg)
    comp, _ = offline.simulate_log(cfg)
    interp = simulate_batch(cfg, [batch.plant_scenario(cfg)], record=True, compiled=False)
    assert len(run.q) == len(log.q) == interp.n_states
    for name in ('q', 'qd', 'effort', 'tau', 'q_ref', 'qd_ref', 'qdd_ref', 's', 'integral',
                 'switching', 'ks', 'tau_m', 'soil'):
        want = getattr(log, name)
        assert np.array_equal(getattr(run, name), want), ('lockstep', name)
        assert np.array_equal(getattr(comp, name), want), ('compiled', name)
        if name in batch.RECORDS:
            assert np.array_equal(interp.records[name][0], want), ('interpreted', name)


def test_cache_dir_is_writable_wherever_the_package_is(tmp_path, monkeypatch) -> None:
    """The compiled kernel's cache: $NUMBA_CACHE_DIR, else $EXCAVATOR_CACHE_DIR/numba, else the
    user's cache directory; one that cannot be made falls through to the next."""
    from excavator_control.sim import compiled as C
    monkeypatch.setenv('NUMBA_CACHE_DIR', str(tmp_path / 'nb'))
    assert C.cache_dir() == tmp_path / 'nb'
    blocker = tmp_path / 'a-file'
    blocker.write_text('')
    monkeypatch.setenv('NUMBA_CACHE_DIR', str(blocker / 'sub'))     # cannot be made
    monkeypatch.setenv('EXCAVATOR_CACHE_DIR', str(tmp_path / 'ex'))
    assert C.cache_dir() == tmp_path / 'ex' / 'numba'
    assert (tmp_path / 'ex' / 'numba').is_dir()
    monkeypatch.delenv('NUMBA_CACHE_DIR')
    monkeypatch.delenv('EXCAVATOR_CACHE_DIR')
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'xdg'))
    assert C.cache_dir() == tmp_path / 'xdg' / 'excavator_control' / 'numba'


def test_the_compiled_cache_is_keyed_on_the_kernel_source():
    """numba keys a cached function on its own module's file: machine code compiled from an
    older kernel (kernel.py and its sibling modules kernel_*.py) must not load, so the cache
    directory carries the sources' hash."""
    import hashlib
    from pathlib import Path
    from excavator_control.core import kernel
    from excavator_control.sim import compiled as C
    sources = sorted(Path(kernel.__file__).parent.glob('kernel*.py'))
    assert [p.name for p in sources] == ['kernel.py', 'kernel_actuator.py', 'kernel_estimator.py',
                                         'kernel_model.py', 'kernel_predictor.py',
                                         'kernel_slots.py', 'kernel_soil.py']
    h = hashlib.sha256(b''.join(p.read_bytes() for p in sources) + Path(C.__file__).read_bytes()
                       + C.numba.__version__.encode()).hexdigest()[:16]
    assert C.CACHE_DIR.name == f'kernel-{h}' and C.CACHE_DIR.parent == C.cache_dir()


@pytest.mark.parametrize('preset', ['paper_smc', 'improved_asmc'])
def test_the_noise_the_kernel_draws_is_the_offline_noise_bit_for_bit(preset: str) -> None:
    """A sweep's batch (compiled, parallel, its noise drawn inside the kernel per scenario)
    gives the metrics of the same scenarios with the offline loop's noise arrays given (the
    block path) and of the serial kernel, bit for bit; with actuators and without noise too."""
    from excavator_control.tools import sweep
    opts = dict(mass_range=0.3, soil_range=[0.5, 2.0], forms=['paper', 'jacobian'],
                periods=[0.002], pose_offset=0.01, base_pose=(0.1, -0.6, -1.2), noise_q=1e-4,
                noise_qd=1e-3, delays=(0.0, 0.1), lags=(0.0, 0.1), told_range=0.3)
    scs = [sweep.draw_scenario(sweep.scenario_seed(0, i), opts) for i in range(12)]
    scs.append(Scenario(period=0.002, noise_q=0.0, noise_qd=0.0))
    cfg = load_preset(preset, {'loop.duration': 1.0})
    drawn = simulate_batch(cfg, scs)
    given = simulate_batch(cfg, scs, noise=[
        batch.noise_arrays(drawn.n_states, s.noise_q, s.noise_qd, s.noise_seed)
        if s.noise_q or s.noise_qd else None for s in scs])
    serial = simulate_batch(cfg, scs, parallel=False)
    for k in ('tip_max_cm', 'tip_rms_settled_cm', 'joint_rms_settled', 'torque_tv_rate',
              'torque_peak', 'ks_final', 'diverged'):
        for other in (given, serial):
            assert np.array_equal(getattr(drawn, k), getattr(other, k), equal_nan=True), k
