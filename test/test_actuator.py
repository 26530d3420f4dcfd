"""The machine's actuator (kernel_actuator): delay, lag, rate and torque limits, dead band;
the plant behind it, and ``excavator offline`` = the compiled batch = a lockstep DDS run with
one, bit for bit."""
from __future__ import annotations

import math

import numpy as np
import pytest


from excavator_control.core import kernel as K
from excavator_control.core.params import ParameterError, PlantParams, load_preset
from excavator_control.sim import batch
from excavator_control.sim.offline import simulate, simulate_log
from excavator_plant.plant import PlantDiverged, actuator_pack, build_plant

H = 0.002
H_NS = 2_000_000
BIG = (1e9, 1e9, 1e9)
INF = (math.inf,) * 3
ZERO = (0.0, 0.0, 0.0)


def _run(ap, commands, y0=ZERO):
    """The torques acting over the steps of ``commands`` (n, 3) from a queue full of y0."""
    buf = [0.0] * (3 * int(ap[K.A_ND]))
    K.actuator_fill(ap, buf, *y0)
    y, out = tuple(y0), []
    for k, u in enumerate(commands):
        y = K.actuator_step(ap, buf, k, tuple(float(v) for v in u), y)
        out.append(y)
    return np.array(out)


def test_lag_step_response_is_the_exact_exponential():
    lag = 0.05
    ap = K.actuator_pack(0.0, lag, INF, BIG, ZERO, H)
    u = np.array([1e4, -2e3, 500.0])
    y = _run(ap, np.tile(u, (200, 1)))
    t = H * np.arange(1, 201)[:, None]
    np.testing.assert_allclose(y, u * (1.0 - np.exp(-t / lag)), rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize('delay, steps', [(0.01, 5), (0.0099, 5), (0.009, 5), (0.0089, 4),
                                          (0.04, 20)])
def test_delay_shifts_the_commands_by_the_nearest_whole_number_of_steps(delay, steps):
    """A delay that is no multiple of the step acts as the nearest whole number of steps (a
    half step rounded up); before the first command leaves the queue, the torque the queue
    started with acts."""
    ap = K.actuator_pack(delay, 0.0, INF, BIG, ZERO, H)
    assert ap[K.A_ND] == steps
    rng = np.random.default_rng(1)
    u = rng.uniform(-1e5, 1e5, (100, 3))
    y0 = (1.0, 2.0, 3.0)
    y = _run(ap, u, y0)
    np.testing.assert_array_equal(y[:steps], np.tile(y0, (steps, 1)))
    np.testing.assert_array_equal(y[steps:], u[:-steps])


def test_rate_and_torque_limits():
    rate, lim = (1e6, 1e7, 1e7), (3e3, 1e3, 4e2)
    ap = K.actuator_pack(0.0, 1e-6, rate, lim, ZERO, H)
    y = _run(ap, np.tile([1e5, -1e5, 1e5], (20, 1)))
    dy = np.diff(np.vstack([np.zeros(3), y]), axis=0)
    assert np.all(np.abs(dy) <= np.array(rate) * H * (1 + 1e-12))
    np.testing.assert_allclose(dy[0], [2e3, -1e3, 4e2])    # boom: rate; the others: limits
    np.testing.assert_allclose(y[-1], [3e3, -1e3, 4e2], rtol=1e-9)  # then at the limits
    assert np.all(np.abs(y) <= np.array(lim))


def test_dead_band_zero_inside_and_shifted_outside():
    ap = K.actuator_pack(0.0, 1e-9, INF, BIG, (100.0, 100.0, 100.0), H)
    y = _run(ap, [(50.0, -100.0, 250.0), (-300.0, 99.0, -100.5)])
    np.testing.assert_allclose(y, [(0.0, 0.0, 150.0), (-200.0, 0.0, -0.5)], atol=1e-9)


def test_ideal_actuator_passes_the_command_itself():
    ap = K.actuator_pack(0.0, 0.0, (1.0,) * 3, (1.0,) * 3, (1e3,) * 3, H)
    assert ap == K.IDEAL
    u = (1e5, -2e5, 3.5)
    assert K.actuator_step(ap, [], 0, u, ZERO) is u


def test_plant_holds_the_arm_until_the_first_command_arrives_and_publishes_what_acts():
    cfg = load_preset('paper_smc', {'soil.form': 'none', 'plant.actuator_delay': 0.02,
                                    'plant.actuator_lag': 0.03})
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    held = plant.applied
    assert held != ZERO            # G at the initial pose holds the arm
    for _ in range(10):            # commands 0 still in flight: the hold torque acts
        plant.step(ZERO, H_NS)
        assert plant.applied == held
    assert max(abs(v) for v in plant.velocity) < 1e-9
    ap = actuator_pack(cfg.plant, H_NS)
    plant.step(ZERO, H_NS)         # the first zero command leaves the queue: the lag decays
    np.testing.assert_allclose(plant.applied, np.array(held) * ap[K.A_LAG], rtol=1e-12)
    plant.reset()
    assert plant.applied == held and plant.t_ns == 0


def test_plant_is_locked_at_rest_while_its_first_commands_are_in_flight():
    """With the soil load growing, until the first command has crossed the delay the arm
    stays exactly where it is, at rest, and the torque that holds it there (G + τL at each
    step's end) acts and is published; then it moves. A plant that goes on from another
    (a restarted plant node) is not locked."""
    cfg = load_preset('paper_smc', {'plant.actuator_delay': 0.02, 'plant.actuator_lag': 0.03})
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    m, sp = plant.model.packs
    q0, held = plant.position, []
    for _ in range(10):
        plant.step(ZERO, H_NS)
        assert plant.position == q0 and plant.velocity == ZERO
        hold = K.actuator_hold(m, sp, plant.x, plant.t_ns / 1e9,
                               *cfg.plant.actuator_torque_limit)
        np.testing.assert_allclose(plant.applied, hold, rtol=1e-12)
        held.append(plant.applied)
    assert held[-1] != held[0]                  # the soil's torque grows
    plant.step(ZERO, H_NS)
    assert plant.velocity != ZERO
    fresh = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    fresh.step(ZERO, H_NS)
    resumed = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    resumed.resume(fresh)
    resumed.step(ZERO, H_NS)
    assert resumed.velocity != ZERO


def test_plant_without_actuator_applies_the_command():
    cfg = load_preset('paper_smc')
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    assert plant.applied == ZERO
    plant.step((1.0, 2.0, 3.0), H_NS)
    assert plant.applied == (1.0, 2.0, 3.0)


@pytest.mark.parametrize('name, value', [('actuator_delay', -0.01), ('actuator_delay', 1.5),
                                         ('actuator_lag', math.inf), ('actuator_lag', -1.0),
                                         ('actuator_rate_limit', (0.0, 1.0, 1.0)),
                                         ('actuator_torque_limit', (2e6, 1.0, 1.0)),
                                         ('actuator_dead_band', (-1.0, 0.0, 0.0))])
def test_actuator_parameters_are_bounded(name, value):
    with pytest.raises(ParameterError, match=name):
        PlantParams().replace(**{name: value})


ACTUATED = {'loop.duration': 1.2, 'loop.period': H, 'plant.actuator_delay': 0.01,
            'plant.actuator_lag': 0.03, 'plant.actuator_rate_limit': [2e6, 1e6, 5e5],
            'plant.actuator_dead_band': [50.0, 20.0, 10.0]}
LOGGED = ('q', 'qd', 'tau', 's', 'ks', 'integral', 'switching', 'tau_m', 'effort')


@pytest.mark.parametrize('preset, extra', [
    ('paper_smc', {}),
    ('paper_asmc', {'plant.noise_q': 1e-4, 'plant.noise_qd': 1e-3, 'plant.noise_seed': 4}),
    ('improved_asmc', {'plant.actuator_delay': 0.0, 'plant.actuator_lag': 0.02}),
    ('improved_asmc', {'controller.actuator_delay': 0.01, 'controller.actuator_lag': 0.03,
                       'plant.noise_q': 1e-4, 'plant.noise_qd': 1e-3}),
])
def test_offline_equals_compiled_batch_with_an_actuator(preset, extra):
    cfg = load_preset(preset, {**ACTUATED, **extra})
    log, plan = simulate(cfg)
    clog, _ = simulate_log(cfg, plan)
    interp = batch.simulate_batch(cfg, [batch.plant_scenario(cfg)], plan, record=True,
                                  compiled=False)
    assert not np.array_equal(log.effort[1:], log.tau[:-1])    # the actuator acts
    for name in LOGGED:
        np.testing.assert_array_equal(getattr(clog, name), getattr(log, name), err_msg=name)
        np.testing.assert_array_equal(interp.records[name][0], getattr(log, name), name)


@pytest.mark.parametrize('preset', ['paper_smc', 'paper_asmc'])
def test_the_paper_laws_ignore_the_actuator_they_are_told(preset):
    c = load_preset(preset).controller
    told = c.replace(actuator_delay=0.04, actuator_lag=0.05)
    assert K.law_pack(told, H) == K.law_pack(c, H)


def test_told_of_its_actuator_improved_asmc_stays_bounded_on_a_delayed_machine():
    """50 ms lag + 40 ms delay: told, every joint below 1 rad/s; not told, the law diverges
    (the machine of docs/IMPROVED_ASMC.md, at 10 ms; the law's figures are there)."""
    sets = {'loop.period': 0.01, 'loop.duration': 3.0, 'plant.actuator_lag': 0.05,
            'plant.actuator_delay': 0.04}
    told = {'controller.actuator_lag': 0.05, 'controller.actuator_delay': 0.04}
    log, _ = simulate(load_preset('improved_asmc', {**sets, **told}))
    assert np.max(np.abs(log.qd)) < 1.0
    with pytest.raises(PlantDiverged):
        simulate(load_preset('improved_asmc', sets))


def _metrics(plant, told, period, noisy):
    from excavator_control.tools.targets import actuator_metrics
    m = actuator_metrics('improved_asmc', period, noisy, plant, told)
    assert 'diverged' not in m, m
    return m


@pytest.mark.slow
@pytest.mark.parametrize('period', [0.002, 0.01])
@pytest.mark.parametrize('noisy', [False, True])
def test_told_improved_asmc_tracks_a_delayed_lagging_machine_within_5_mrad(period, noisy):
    """50 ms lag + 40 ms delay, told: every joint below 1 rad/s, each joint's RMS error 1–6 s
    within 5 mrad and below paper_smc's on the same machine (docs/IMPROVED_ASMC.md)."""
    from excavator_control.tools.targets import actuator_metrics
    plant = (0.05, 0.04)
    m = _metrics(plant, plant, period, noisy)
    smc = actuator_metrics('paper_smc', period, noisy, plant)
    assert m['rate_max'] < 1.0
    assert max(m['rms_mrad']) <= 5.0, m['rms_mrad']
    assert all(a <= b for a, b in zip(m['rms_mrad'], smc['rms_mrad'])), (m, smc)


@pytest.mark.slow
@pytest.mark.parametrize('period', [0.002, 0.01])
def test_told_improved_asmc_stays_bounded_on_a_machine_slower_than_told(period):
    """The machine 1.5 times slower than told (75 ms lag, 60 ms delay; told 50 + 40 ms):
    every joint below 1 rad/s, each RMS within 20 mrad; 100 ms + 100 ms told: the same."""
    m = _metrics((0.075, 0.06), (0.05, 0.04), period, True)
    assert m['rate_max'] < 1.0 and max(m['rms_mrad']) <= 20.0, m
    m = _metrics((0.1, 0.1), (0.1, 0.1), period, True)
    assert m['rate_max'] < 1.0 and max(m['rms_mrad']) <= 20.0, m


def test_the_predictor_takes_the_commands_in_flight_as_held_only_after_its_restart():
    """Told of 40 ms, the predictor law takes the commands in flight from before its
    (re)start as holding the arm (at rest); it counts its steps past any queue, so a
    realtime loop whose steps come in design periods of other queue lengths (nd 19, 20, 21
    at 2 ms ± 5 %) never takes its own commands in flight for held ones."""
    cfg = load_preset('improved_asmc', {'controller.actuator_delay': 0.04,
                                        'controller.actuator_lag': 0.05})
    packs = [K.law_pack(cfg.controller, dt) for dt in (0.0021, 0.002, 0.0019)]
    assert [K.predictor_steps(p, 0.002) for p in packs] == [19, 20, 21]
    m, sp = K.machine_pack(cfg.machine), K.NO_SOIL
    q, qd = (0.3, -1.2, -0.8), (0.0, 0.0, 0.0)
    ref = ((0.3, -1.2, -0.8), ZERO, ZERO)
    xk, st, ub = K.estimator_init(packs[0]), (ZERO, (0.0,) * 3, ZERO), [0.0] * 300
    for i in range(100):
        p = packs[i % 3]
        *_, xk = K.law_step(p, m, sp, 0.002 * i, 0.0 if i == 0 else 0.002, q, qd, *ref, *st,
                            xk, True, ub)
    assert xk[K.E_NS] == 100.0
    assert K.estimator_restart(xk)[K.E_NS] == 0.0


@pytest.mark.parametrize('told, holds', [((0.04, 0.05), True), ((0.0, 0.0), False)])
def test_told_law_estimates_the_hold_torque_acting_before_its_commands_arrive(told, holds):
    """Told of an actuator, the law's estimate of the acting torque starts at the nominal
    G + τL0 of the measured pose (what the machine's valves hold while the first commands
    are in flight), not at its own first command (it then follows the commands through
    the lag); untold, the estimator has no actuator
    state (ŷ is the command itself)."""
    cfg = load_preset('improved_asmc')
    c = cfg.controller.replace(actuator_delay=told[0], actuator_lag=told[1])
    p = K.law_pack(c, H)
    m = K.machine_pack(cfg.machine)
    sp = K.NO_SOIL
    q, qd = (0.3, -1.2, -0.8), (0.0, 0.0, 0.0)
    ref = ((0.31, -1.21, -0.82), ZERO, ZERO)
    xk, st = K.estimator_init(p), (ZERO, (0.0,) * 3, ZERO)
    tau, *_, xk = K.law_step(p, m, sp, 0.0, 0.0, q, qd, *ref, *st, xk, True, [0.0] * 60)
    g = K.terms(m, *xk[K.E_TH:K.E_TH + 3])[9:12]
    hold = tuple(p[K.P_KG] * a for a in g)
    y = xk[K.E_Y:K.E_Y + 3]
    assert y == (hold if holds else tau)
    assert hold != tau


@pytest.mark.dds
@pytest.mark.timeout(150)
@pytest.mark.parametrize('preset, extra', [
    ('paper_smc', {}),
    ('improved_asmc', {'controller.actuator_delay': 0.01, 'controller.actuator_lag': 0.03})])
def test_lockstep_with_an_actuator_equals_offline(procs, collector, preset, extra):
    """Over DDS (real node processes): states, efforts and commands bit-identical (also the
    predictor law, told of the actuator)."""
    from test_nodes_integration import (_assert_matches_offline, _clean_states, _commands,
                                        _run_lockstep)
    cfg = load_preset(preset, {**ACTUATED, **extra, 'loop.duration': 0.5})
    _, done, js, cmd, _ = _run_lockstep(cfg, procs, collector)
    assert done['status'] == 'ok'
    _assert_matches_offline(cfg, _clean_states(js), _commands(cmd))


@pytest.mark.parametrize('scale', [0.5, 2.0])
def test_told_improved_asmc_learns_the_soils_scale_on_a_delayed_machine(scale):
    """Told of its actuator (50 ms lag + 40 ms delay), the law's estimate of the soil's scale
    (``nominal_soil`` at reset) converges to the machine's (``plant.soil_scale``) within
    10 % by 3 s, from the torque its model misses (docs/IMPROVED_ASMC.md)."""
    from excavator_control.core import interfaces as itf
    from excavator_control.sim.offline import build_controller, build_plan
    cfg = load_preset('improved_asmc', {
        'loop.period': 0.01, 'loop.duration': 3.0, 'plant.soil_scale': scale,
        'plant.actuator_lag': 0.05, 'plant.actuator_delay': 0.04,
        'controller.actuator_lag': 0.05, 'controller.actuator_delay': 0.04})
    ctrl = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    ctrl.set_trajectory(build_plan(cfg).trajectory)
    assert ctrl.law.xk[K.E_KS] == cfg.controller.nominal_soil
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    for _ in range(300):
        out, _ = ctrl.step(plant.t_ns, plant.position, plant.velocity)
        plant.step(out.tau, itf.seconds_ns(0.01))
    assert ctrl.law.xk[K.E_KS] == pytest.approx(scale, rel=0.1)
    ctrl.law.reset()
    assert ctrl.law.xk[K.E_KS] == cfg.controller.nominal_soil
