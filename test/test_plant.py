"""Simulated excavator: RK4 under a zero-order-hold torque (excavator_plant.plant)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from excavator_control.core import controller as loop
import excavator_plant.plant as plant_mod
from excavator_control.core.interfaces import ns_seconds
from excavator_control.core.model import ExcavatorModel
from excavator_control.core.soil import SoilLoad
from excavator_control.core.params import (LoopParams, MachineParams, PlantParams, RunConfig,
                                           SoilParams, TaskParams, load_preset)
from excavator_plant.plant import PlantCore, PlantDiverged, PlantModel, dynamics, rk4_step

PERIOD_NS = 1_000_000       # LoopParams().period = 1 ms


def _free_plant(pose: tuple[float, float, float], machine: MachineParams | None = None,
                **plant_kw) -> PlantCore:
    return plant_mod.build_plant(machine or MachineParams(), SoilParams(form='none'),
                                 TaskParams(), PlantParams(initial_position=pose, **plant_kw))


# -- energy ------------------------------------------------------------------------------------
def _energy_run(plant: PlantCore, seconds: float) -> tuple[float, np.ndarray, np.ndarray]:
    m = plant.model.model
    e0 = sum(m.energy(plant.position, plant.velocity))
    total, kin = [], []
    for _ in range(int(round(seconds * 1e9 / PERIOD_NS))):
        plant.step((0.0, 0.0, 0.0), PERIOD_NS)
        k, p = m.energy(plant.position, plant.velocity)
        total.append(k + p)
        kin.append(k)
    return e0, np.array(total), np.array(kin)


@pytest.mark.parametrize('pose', [(0.3, -1.0, -0.8), (0.8, -0.4, -2.0)])
def test_energy_conserved_free_fall(pose: tuple[float, float, float]) -> None:
    """τ = 0, no friction, no soil: the arm swings under gravity, kin + pot stays constant."""
    assert round(LoopParams().period * 1e9) == PERIOD_NS
    plant = _free_plant(pose)
    assert plant.substeps == PlantParams().substeps == 1
    e0, total, kin = _energy_run(plant, 10.0)
    assert np.max(kin) > 1e5                       # it really moves (tens of rad/s at times)
    scale = max(abs(e0), float(np.max(kin)))
    drift = float(np.max(np.abs(total - e0))) / scale
    assert drift <= 1e-6, drift


def test_energy_dissipated_with_friction() -> None:
    """The same check detects a non-conservative plant: friction makes the energy fall."""
    m = MachineParams().replace(b_boom=2000.0, b_stick=500.0, b_bucket=200.0)
    e0, total, kin = _energy_run(_free_plant((0.3, -1.0, -0.8), m), 2.0)
    assert total[-1] < e0 - 1e-3 * max(abs(e0), float(np.max(kin)))
    assert np.all(np.diff(total) <= 1e-6 * abs(e0))


# -- RK4 vs scipy on the closed loop -----------------------------------------------------------
def _closed_loop(cfg: RunConfig, seconds: float) -> tuple[PlantCore, list, list]:
    pl = loop.build_plan(cfg)
    ctrl = loop.build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    ctrl.set_trajectory(pl.trajectory)
    plant = plant_mod.build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    h_ns = loop.period_ns(cfg)
    xs, taus = [plant.x], []
    for _ in range(int(round(seconds * 1e9 / h_ns))):
        out, _ = ctrl.step(plant.t_ns, plant.position, plant.velocity)
        plant.step(out.tau, h_ns)
        taus.append(out.tau)
        xs.append(plant.x)
    return plant, xs, taus


def _scipy_replay(plant: PlantCore, x0: tuple, taus: list, h_ns: int) -> np.ndarray:
    x = np.array(x0, dtype=float)
    out = [x]
    for k, u in enumerate(taus):
        t0, t1 = ns_seconds(k * h_ns), ns_seconds((k + 1) * h_ns)
        sol = solve_ivp(lambda t, y: dynamics(t, y, u, plant.model), (t0, t1), x,
                        method='DOP853', rtol=1e-12, atol=1e-12)
        assert sol.success
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


@pytest.fixture(scope='module')
def asmc_cfg() -> RunConfig:
    cfg = load_preset('paper_asmc')
    assert cfg.controller.law == 'asmc' and cfg.soil.form == 'paper'
    return cfg


def test_rk4_matches_dop853_closed_loop(asmc_cfg: RunConfig) -> None:
    """1 s of the paper ASMC loop at the default substeps: |θ_RK4 - θ_DOP853| <= 1e-8 rad.

    The ZOH torques are recorded and replayed into solve_ivp period by period (the soil
    force varies inside each period, as in dynamics()); the scipy state is carried on its own.
    Measured: ~1.1e-11 rad with substeps = 1.
    """
    assert asmc_cfg.plant.substeps == 1
    plant, xs, taus = _closed_loop(asmc_cfg, 1.0)
    assert plant.t_ns == 1_000_000_000
    ref = _scipy_replay(plant, xs[0], taus, loop.period_ns(asmc_cfg))
    xs_a = np.array(xs)
    err_q = float(np.max(np.abs(xs_a[:, :3] - ref[:, :3])))
    err_qd = float(np.max(np.abs(xs_a[:, 3:] - ref[:, 3:])))
    assert err_q <= 1e-8, err_q
    assert err_qd <= 1e-6, err_qd
    # the loop did something: the arm moved and the soil force acted
    assert np.max(np.abs(xs_a[-1, :3] - xs_a[0, :3])) > 1e-2
    assert max(abs(t) for tau in taus for t in tau) > 1e3


def test_rk4_error_falls_with_substeps(asmc_cfg: RunConfig) -> None:
    """Replaying the same torques with 1 and 4 substeps: the finer one is closer to DOP853."""
    cfg = asmc_cfg.with_overrides({'plant.substeps': 1})
    plant, xs, taus = _closed_loop(cfg, 0.2)
    ref = _scipy_replay(plant, xs[0], taus, PERIOD_NS)
    fine = plant_mod.build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant.replace(substeps=4))
    fx = [fine.x]
    for u in taus:
        fine.step(u, PERIOD_NS)
        fx.append(fine.x)
    e1 = np.max(np.abs(np.array(xs) - ref))
    e4 = np.max(np.abs(np.array(fx) - ref))
    assert e4 < e1 / 20                         # fourth order: ~4⁴ = 256 in exact arithmetic


# -- dynamics and stepping ------------------------------------------------------------------
def test_dynamics_is_forward_with_soil() -> None:
    m = ExcavatorModel(MachineParams())
    soil = SoilLoad(MachineParams(), SoilParams(form='jacobian'), TaskParams())
    pm = PlantModel(m, soil)
    x = (0.2, -0.9, -0.9, 0.1, -0.2, 0.3)
    u = (1e5, 2e4, 5e3)
    f = dynamics(2.5, x, u, pm)
    assert f[:3] == x[3:]
    np.testing.assert_allclose(f[3:], m.forward(x[:3], x[3:], u, soil.torque(x[:3], 2.5)),
                               rtol=1e-15)
    expected = m.forward(x[:3], x[3:], u, (0.0, 0.0, 0.0))
    assert dynamics(2.5, x, u, PlantModel(m, None))[3:] == expected


def test_rk4_step_exact_for_cubic_in_time() -> None:
    """Classic RK4 integrates ẋ = g(t) exactly for a cubic g."""
    def f(t, x, u, params):
        return tuple(3 * t**2 + u[0] for _ in range(6))
    x = rk4_step(f, 0.5, (0.0,) * 6, (2.0, 0.0, 0.0), 0.3, None)
    assert x == pytest.approx((0.8**3 - 0.5**3 + 2.0 * 0.3,) * 6, rel=1e-14)


def test_step_advances_time_and_applied_and_reset() -> None:
    plant = _free_plant((0.3, -1.0, -0.8))
    assert plant.applied == (0.0, 0.0, 0.0) and plant.t_ns == 0
    plant.step([1.0, 2.0, 3.0], PERIOD_NS)
    plant.step(np.array([4.0, 5.0, 6.0]), 2 * PERIOD_NS)
    assert plant.t_ns == 3 * PERIOD_NS and plant.applied == (4.0, 5.0, 6.0)
    assert plant.position != (0.3, -1.0, -0.8)
    plant.reset()
    assert plant.t_ns == 0 and plant.x == (0.3, -1.0, -0.8, 0.0, 0.0, 0.0)
    assert plant.applied == (0.0, 0.0, 0.0)


def test_holding_gravity_torque_keeps_the_arm_still() -> None:
    m = ExcavatorModel(MachineParams())
    pose = (0.3, -1.0, -0.8)
    plant = _free_plant(pose)
    for _ in range(100):
        plant.step(m.gravity(pose), PERIOD_NS)
    np.testing.assert_allclose(plant.x, pose + (0.0, 0.0, 0.0), atol=1e-12)


# -- errors ------------------------------------------------------------------------------------
@pytest.mark.parametrize('tau', [(1.0, 2.0), (1.0, 2.0, 3.0, 4.0), ()])
def test_step_rejects_wrong_length_torque(tau: tuple[float, ...]) -> None:
    plant = _free_plant((0.3, -1.0, -0.8))
    with pytest.raises(ValueError, match=r'torque must be 3 finite values'):
        plant.step(tau, PERIOD_NS)
    assert plant.t_ns == 0


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_step_rejects_non_finite_torque(bad: float) -> None:
    plant = _free_plant((0.3, -1.0, -0.8))
    with pytest.raises(ValueError, match=r'torque must be 3 finite values, got \[0\.0, '):
        plant.step((0.0, bad, 0.0), PERIOD_NS)
    assert plant.t_ns == 0 and plant.x == (0.3, -1.0, -0.8, 0.0, 0.0, 0.0)


def test_diverged_on_non_finite_state() -> None:
    plant = _free_plant((0.3, -1.0, -0.8), max_rate=100.0)
    with pytest.raises(PlantDiverged, match=r'state became non-finite at t = 0\.000000 s'):
        plant.step((1e100, -1e100, 1e100), PERIOD_NS)
    assert plant.t_ns == 0 and plant.x == (0.3, -1.0, -0.8, 0.0, 0.0, 0.0)
    plant.step((0.0, 0.0, 0.0), PERIOD_NS)                 # still usable, state kept
    nan_plant = PlantCore(plant.model, (0.3, -1.0, -0.8), (math.nan, 0.0, 0.0))
    with pytest.raises(PlantDiverged, match='non-finite'):
        nan_plant.step((0.0, 0.0, 0.0), PERIOD_NS)


def test_diverged_on_overflow_to_infinite_angle() -> None:
    plant = _free_plant((0.3, -1.0, -0.8), max_rate=100.0)
    with pytest.raises(PlantDiverged, match='non-finite|integration failed'):
        plant.step((1e308, -1e308, 1e308), PERIOD_NS)      # finite torque, passes the check
    assert plant.x == (0.3, -1.0, -0.8, 0.0, 0.0, 0.0)     # the bad state was not kept


def test_diverged_on_rate_above_max_rate() -> None:
    plant = _free_plant((0.3, -1.0, -0.8), max_rate=0.05)
    with pytest.raises(PlantDiverged, match=r'joint rate [0-9.e+-]+ rad/s exceeds plant\.max_rate '
                                            r'0\.05 rad/s at t = '):
        for _ in range(1000):
            plant.step((0.0, 0.0, 0.0), PERIOD_NS)
    assert max(abs(v) for v in plant.velocity) <= 0.05      # the bad state was not kept
    assert 0 < plant.t_ns < 1000 * PERIOD_NS


def test_on_time_per_minute_counts_each_minute_of_ticks_and_a_partial_last_one():
    from excavator_control.nodes.common import minute_of, per_minute
    # 1 kHz, 150 s of ticks: minutes of 60 000, 60 000 and 30 000 ticks
    assert per_minute({0: 600, 2: 3}, 150_000, 0.001) == [0.99, 1.0, 0.9999]
    assert per_minute({}, 1001, 0.002) == [1.0]
    assert per_minute({}, 0, 0.001) == []
    # the plant's index of a late tick k is k // round(60 / period): tick 59 999 is minute 0
    assert per_minute({0: 1}, 60_000, 0.001) == [pytest.approx(1 - 1 / 60_000, abs=1e-6)]
    # a run of one minute: 60 001 ticks, the final one (the last state's) in minute 0
    assert minute_of(60_000, 0.001, n=60_000) == 0 and minute_of(60_000, 0.001) == 1
    assert per_minute({0: 1}, 60_001, 0.001, n=60_000) == [
        pytest.approx(1 - 1 / 60_001, abs=1e-6)]
    assert per_minute({1: 2}, 90_001, 0.001, n=90_000) == [1.0, pytest.approx(1 - 2 / 30_001)]


@pytest.mark.parametrize('n', [1, 4095, 4096, 10_001])
def test_the_noise_drawn_in_blocks_is_the_whole_runs_noise_row_by_row(n):
    from excavator_plant.plant import measurement_noise, noise_stream
    p = PlantParams(noise_q=1e-4, noise_qd=1e-3, noise_seed=11)
    nq, nqd = measurement_noise(p, n)
    s = noise_stream(p, n)
    order = list(range(n)) + [n - 1, 0, n // 2, n - 1]       # forwards, then anywhere
    for k in order:
        a, b = s.row(k)
        assert np.array_equal(a, nq[k]) and np.array_equal(b, nqd[k]), k
    assert noise_stream(PlantParams(), n) is None
