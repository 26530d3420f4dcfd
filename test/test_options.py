"""Options beyond the paper: each one does what its documentation says, and is off by default."""
from __future__ import annotations

import math

import numpy as np
import pytest

from excavator_control.core.interfaces import ns_seconds
from excavator_control.core.controller import build_controller, build_plan
from excavator_plant.plant import build_plant, measurement_noise, plant_machine
from excavator_control.core.model import ExcavatorModel
from excavator_control.sim.offline import simulate
from excavator_control.core.params import ControllerParams, MachineParams, PlantParams, load_preset

Q = (0.15, -0.62, -1.22)
QD = (0.01, -0.02, 0.03)


def law(**kw: object):
    cfg = load_preset('paper_asmc', {f'controller.{k}': v for k, v in kw.items()})
    return build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller).law


def test_paper_presets_leave_every_option_off() -> None:
    for name in ('paper_smc', 'paper_asmc'):
        c = load_preset(name).controller
        assert c.sigmoid_slope == 1.0 and c.slope_margin == 0.0 and c.leakage == 0.0
        assert c.estimate_gain == (0.0,) * 3 and c.dead_zone == (0.0,) * 3
        assert c.ks_max == (math.inf,) * 3 and c.torque_limit == (500e3, 250e3, 150e3)
        assert load_preset(name).planner.end_blend == 0.0
        p = load_preset(name).plant
        assert p.mass_scale == (1.0,) * 3 and p.noise_q == 0.0 and p.noise_qd == 0.0


def test_end_blend_brings_the_reference_to_rest_smoothly() -> None:
    cfg = load_preset('improved_asmc')
    tr = build_plan(cfg).trajectory
    end = cfg.planner.duration
    assert ns_seconds(tr.times_ns[-1]) == pytest.approx(end + cfg.planner.end_blend)
    assert np.abs(tr.velocities[-1]).max() < 1e-12 and np.abs(tr.accelerations[-1]).max() < 1e-9
    # continuous across the end of the line: the first blend point continues the fit
    k = tr.times_ns.index(int(round(end * 1e9)))
    d = np.abs(np.diff(tr.velocities[k - 2:k + 3], axis=0)).max()
    assert d < 0.01, d
    plain = build_plan(load_preset('paper_asmc')).trajectory
    assert np.any(plain.velocities[-1] != 0.0)     # without the blend the hold is a jump


def test_slope_margin_bounds_the_discrete_loop_gain() -> None:
    margin, dt = 2.0, 0.01
    lw = law(sigmoid_slope=1e6, slope_margin=margin, ks0=[5000.0, 5000.0, 5000.0],
             gamma=[0.0, 0.0, 0.0])
    lw.reset()
    out = lw.update(0.0, dt, Q, QD, (Q[0] + 1e-4, Q[1], Q[2]), QD, (0.0, 0.0, 0.0))
    d0 = 0.9 * np.array(ExcavatorModel(MachineParams()).inertia(Q))
    d_eff = 1.0 / np.diag(np.linalg.inv(d0))
    s = np.array(out.s)
    ks = np.array(out.ks)
    half = np.minimum(0.5e6, d_eff / (margin * dt * ks))
    expected = ks * np.tanh(half * s)
    assert np.allclose(out.switching, expected, rtol=1e-12, atol=1e-9)
    assert np.all(dt * ks * half / d_eff <= 1 / margin * (1 + 1e-12))


def test_dead_zone_stops_adaptation() -> None:
    lw = law(dead_zone=[1.0, 1.0, 1.0], ks0=[10.0, 10.0, 10.0])
    lw.update(0.0, 0.001, Q, QD, Q, (QD[0] + 0.5, QD[1], QD[2]), (0.0, 0.0, 0.0))
    assert lw.state.ks == [10.0, 10.0, 10.0]            # |s| = 0.5 < 1: frozen
    lw.update(0.001, 0.001, Q, QD, Q, (QD[0] + 2.0, QD[1], QD[2]), (0.0, 0.0, 0.0))
    assert lw.state.ks[0] > 10.0 and lw.state.ks[1:] == [10.0, 10.0]


def test_estimate_integrates_the_switching_term_inside_its_window() -> None:
    lw = law(estimate_gain=[20.0, 20.0, 20.0], sigmoid_slope=10.0, ks0=[100.0, 100.0, 100.0],
             gamma=[0.0, 0.0, 0.0], estimate_window=4.0)
    dt = 0.001
    e_small = 0.01          # slope*|s|/2 = 10*0.05/2 = 0.25 < 4: integrates
    out = lw.update(0.0, dt, Q, QD, (Q[0] + e_small, Q[1], Q[2]), QD, (0.0, 0.0, 0.0))
    phi = math.tanh(5.0 * out.s[0])
    assert lw.state.estimate[0] == pytest.approx(dt * 20.0 * 100.0 * phi, rel=1e-12)
    assert out.switching[0] == pytest.approx(100.0 * phi + lw.state.estimate[0], rel=1e-12)
    before = lw.state.estimate[0]
    lw.update(dt, dt, Q, QD, (Q[0] + 1.0, Q[1], Q[2]), QD, (0.0, 0.0, 0.0))  # far outside
    assert lw.state.estimate[0] == before
    lw.reset()
    assert lw.state.estimate == [0.0, 0.0, 0.0]


def test_plant_scales_change_the_truth_not_the_nominal_model() -> None:
    m = MachineParams()
    p = PlantParams(mass_scale=(1.3, 1.0, 0.7), inertia_scale=(1.0, 1.2, 1.0))
    true = plant_machine(m, p)
    assert true.m_boom == pytest.approx(1.3 * m.m_boom) and true.m_bucket == pytest.approx(
        0.7 * m.m_bucket) and true.i_stick == pytest.approx(1.2 * m.i_stick)
    cfg = load_preset('paper_smc', {'plant.mass_scale': [1.3, 1.0, 0.7]})
    plant = build_plant(cfg.machine, cfg.soil, cfg.planner, cfg.plant)
    ctrl = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    assert plant.model.model.p.m_boom == pytest.approx(1.3 * m.m_boom)
    assert ctrl.law.nominal.model.p.m_boom == m.m_boom


def test_measurement_noise_is_seeded_and_seen_by_the_controller() -> None:
    p = PlantParams(noise_q=1e-3, noise_qd=1e-2, noise_seed=7)
    a, b = measurement_noise(p, 10), measurement_noise(p, 10)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert measurement_noise(PlantParams(), 10) is None
    sets = {'loop.duration': 0.05, 'plant.noise_q': 1e-3, 'plant.noise_seed': 3}
    clean, _ = simulate(load_preset('paper_asmc', {'loop.duration': 0.05}))
    noisy, _ = simulate(load_preset('paper_asmc', sets))
    nq, _ = measurement_noise(load_preset('paper_asmc', sets).plant, len(noisy.t_ns))
    # the first state is the same true state; what is recorded is what the controller saw
    assert np.allclose(noisy.q[0] - clean.q[0], nq[0], rtol=0, atol=1e-15)


@pytest.mark.parametrize('field', ['slope_margin', 'estimate_window'])
def test_option_ranges_are_checked(field: str) -> None:
    with pytest.raises(ValueError, match=f'controller.{field}'):
        ControllerParams(**{field: -1.0})
