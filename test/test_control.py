"""SMC / ASMC laws of Section 4 against hand computations, and the per-state ControllerCore."""
from __future__ import annotations

import math

import numpy as np
import pytest

from excavator_control import loop
from excavator_control import soil as S
from excavator_control.control import ControllerState, SlidingModeController
from excavator_control.model import ExcavatorModel
from excavator_control.params import (JOINTS, ControllerParams, MachineParams, SoilParams,
                                      TaskParams)
from excavator_control.trajectory import JointTrajectoryData, plan

MACHINE = MachineParams().replace(b_boom=400.0, b_stick=150.0, b_bucket=60.0)
TASK = TaskParams()
SOIL = SoilParams()                      # form 'paper'

# per-joint different gains so that an index mix-up shows
GAINS = dict(lambda_=(5.0, 4.0, 3.0), kp=(100.0, 200.0, 300.0), ki=(10.0, 20.0, 30.0),
             ks=(20000.0, 1500.0, 1200.0), gamma=(1.5e6, 1e5, 2e5), nominal_d=0.9,
             nominal_c=0.8, nominal_g=0.85, nominal_b=0.5, nominal_soil=0.95)

Q = np.array([0.2, -0.8, -1.0])
QD = np.array([0.05, -0.1, 0.2])
Q_D = np.array([0.22, -0.83, -0.97])
QD_D = np.array([0.1, -0.2, 0.1])
QDD_D = np.array([0.01, 0.02, -0.03])
T = 2.5


def _law(**kw) -> SlidingModeController:
    params = ControllerParams(**{**GAINS, **kw})
    return loop.build_controller(MACHINE, SOIL, TASK, params).law


def _F(t: float) -> float:
    return 1000.0 * (1.2752e-2 * t**5 - 6.2159e-1 * t**4 + 7.0881 * t**3
                     - 30.5077 * t**2 + 46.3161 * t - 1.8052)


def _expected_terms(p: ControllerParams, t: float, q, qd, q_d, qd_d, qdd_d):
    """s and τm by an independent numpy computation (matrices × nominal scales + 0.95 τ_L)."""
    q, qd = np.asarray(q), np.asarray(qd)
    lam = np.array(p.lambda_)
    e = np.asarray(q_d) - q
    ed = np.asarray(qd_d) - qd
    s = ed + lam * e
    qd_r = np.asarray(qd_d) + lam * e
    qdd_r = np.asarray(qdd_d) + lam * ed
    m = ExcavatorModel(MACHINE)
    D, C, G = np.array(m.inertia(q)), np.array(m.coriolis(q, qd)), np.array(m.gravity(q))
    B = np.array([MACHINE.b_boom, MACHINE.b_stick, MACHINE.b_bucket]) * qd
    f = _F(t)
    tl = np.array(S.paper_torque(MACHINE, q, f * math.cos(0.1), f * math.sin(0.1),
                                 math.pi / 6, 0.925))
    tau_m = (p.nominal_d * D @ qdd_r + p.nominal_c * C @ qd_r + p.nominal_g * G
             + p.nominal_b * B + p.nominal_soil * tl)
    return e, s, tau_m


def _phi(s: np.ndarray, slope: float = 1.0) -> np.ndarray:
    """The printed shifted sigmoid Φ(s) = 2 / (1 + e^-s) - 1."""
    return 2.0 / (1.0 + np.exp(-slope * s)) - 1.0


def _close(a, b, rel: float = 1e-12) -> None:
    b = np.asarray(b, dtype=float)
    np.testing.assert_allclose(np.asarray(a, dtype=float), b, rtol=rel,
                               atol=rel * max(1.0, float(np.max(np.abs(b)))))


# -- SMC -------------------------------------------------------------------------------------
def test_smc_first_step_by_hand() -> None:
    law = _law(law='smc')
    out = law.update(T, 0.0, Q, QD, Q_D, QD_D, QDD_D)
    e, s, tau_m = _expected_terms(law.params, T, Q, QD, Q_D, QD_D, QDD_D)
    assert np.all(s != 0.0)
    _close(out.e, e)
    _close(out.s, s)
    _close(out.tau_m, tau_m, rel=1e-11)
    assert out.integral == (0.0, 0.0, 0.0)                  # dt = 0: ∫s stays 0
    assert out.ks == GAINS['ks']
    expected = tau_m + np.array(GAINS['kp']) * s + np.array(GAINS['ks']) * np.sign(s)
    _close(out.tau, expected, rel=1e-11)
    _close(out.switching, np.array(GAINS['ks']) * np.sign(s))


def test_smc_second_step_integrates() -> None:
    law = _law(law='smc')
    out0 = law.update(T, 0.0, Q, QD, Q_D, QD_D, QDD_D)
    q1 = Q + np.array([0.001, -0.002, 0.003])
    qd1 = QD + np.array([0.01, 0.0, -0.02])
    dt = 0.001
    out1 = law.update(T + dt, dt, q1, qd1, Q_D, QD_D, QDD_D)
    _, s1, tau_m1 = _expected_terms(law.params, T + dt, q1, qd1, Q_D, QD_D, QDD_D)
    integral = np.array(out0.s) * 0.0 + s1 * dt
    _close(out1.integral, integral, rel=1e-14)
    expected = (tau_m1 + np.array(GAINS['kp']) * s1 + np.array(GAINS['ki']) * integral
                + np.array(GAINS['ks']) * np.sign(s1))
    _close(out1.tau, expected, rel=1e-11)


def test_smc_sign_of_zero_is_zero() -> None:
    law = _law(law='smc')
    out = law.update(T, 0.0, Q, QD, Q, QD, QDD_D)            # on the reference: s = 0
    assert out.s == (0.0, 0.0, 0.0) and out.switching == (0.0, 0.0, 0.0)


def test_smc_without_soil_model() -> None:
    law = _law(law='smc', nominal_soil=0.0)
    out = law.update(T, 0.0, Q, QD, Q_D, QD_D, QDD_D)
    assert law.params.nominal_soil == 0.0
    _, s, tau_m = _expected_terms(ControllerParams(**GAINS), T, Q, QD, Q_D, QD_D, QDD_D)
    f = _F(T)
    tl = np.array(S.paper_torque(MACHINE, Q, f * math.cos(0.1), f * math.sin(0.1),
                                 math.pi / 6, 0.925))
    _close(out.tau_m, tau_m - 0.95 * tl, rel=1e-11)


# -- ASMC ------------------------------------------------------------------------------------
@pytest.mark.parametrize('slope', [1.0, 2.5])
def test_asmc_gain_update_by_printed_formula(slope: float) -> None:
    ks0 = (50.0, 10.0, 5.0)
    law = _law(law='asmc', ks0=ks0, sigmoid_slope=slope)
    out0 = law.update(T, 0.0, Q, QD, Q_D, QD_D, QDD_D)
    assert out0.ks == ks0                                    # dt = 0: nothing adapts
    _, s0, tau_m0 = _expected_terms(law.params, T, Q, QD, Q_D, QD_D, QDD_D)
    _close(out0.tau, tau_m0 + np.array(GAINS['kp']) * s0 + np.array(ks0) * _phi(s0, slope),
           rel=1e-11)
    dt = 0.002
    q1 = Q + np.array([0.002, 0.001, -0.004])
    out1 = law.update(T + dt, dt, q1, QD, Q_D, QD_D, QDD_D)
    _, s1, tau_m1 = _expected_terms(law.params, T + dt, q1, QD, Q_D, QD_D, QDD_D)
    ks1 = np.array(ks0) + dt * np.array(GAINS['gamma']) * s1 * _phi(s1, slope)
    _close(out1.ks, ks1, rel=1e-12)
    assert np.all(ks1 > ks0)
    _close(out1.switching, ks1 * _phi(s1, slope), rel=1e-12)
    expected = (tau_m1 + np.array(GAINS['kp']) * s1 + np.array(GAINS['ki']) * s1 * dt
                + ks1 * _phi(s1, slope))
    _close(out1.tau, expected, rel=1e-11)


def test_asmc_phi_large_s_does_not_overflow() -> None:
    law = _law(law='asmc', ks0=(1.0, 1.0, 1.0))
    out = law.update(T, 0.0, Q, QD, Q_D + np.array([1e3, -1e3, 1e3]), QD_D, QDD_D)
    np.testing.assert_allclose(out.switching, (1.0, -1.0, 1.0), rtol=1e-15)


def test_asmc_ks_never_decreases() -> None:
    law = _law(law='asmc')
    rng = np.random.default_rng(41)
    prev = np.array(law.state.ks)
    grew = False
    for k in range(300):
        q = Q + rng.normal(scale=0.05, size=3)
        qd = QD + rng.normal(scale=0.2, size=3)
        out = law.update(T + 1e-3 * k, 1e-3, q, qd, Q_D, QD_D, QDD_D)
        ks = np.array(out.ks)
        assert np.all(ks >= prev)
        grew |= bool(np.any(ks > prev))
        prev = ks
    assert grew


def test_asmc_leakage_falls_toward_ks0() -> None:
    ks0, sigma, dt = (100.0, 20.0, 5.0), 2.0, 0.01
    law = _law(law='asmc', ks0=ks0, leakage=sigma)
    law.reset(ControllerState([0.0, 0.0, 0.0], [5000.0, 800.0, 300.0]))
    ks = np.array([5000.0, 800.0, 300.0])
    for _ in range(100):
        out = law.update(T, dt, Q, QD, Q, QD, QDD_D)          # s = 0: only the leakage acts
        ks = ks - dt * sigma * (ks - np.array(ks0))
        _close(out.ks, ks, rel=1e-12)
    assert np.all(ks > ks0) and np.all(ks < [5000.0 * 0.2, 800.0 * 0.2, 300.0 * 0.2])
    # closed form (1 - σ dt)^n
    _close(out.ks, np.array(ks0) + (np.array([5000.0, 800.0, 300.0]) - ks0) * 0.98**100,
           rel=1e-10)


def test_asmc_ks_max_clips() -> None:
    law = _law(law='asmc', ks_max=(10.0, 20.0, math.inf))
    q_far = Q_D + np.array([-0.5, 0.5, -0.5])
    for _ in range(50):
        out = law.update(T, 1e-3, q_far, QD, Q_D, QD_D, QDD_D)
    assert out.ks[0] == 10.0 and out.ks[1] == 20.0 and out.ks[2] > 20.0


def test_integral_limit_clips() -> None:
    lim = (1e-3, 2e-3, math.inf)
    law = _law(law='smc', integral_limit=lim)
    _, s, _ = _expected_terms(law.params, T, Q, QD, Q_D, QD_D, QDD_D)
    for _ in range(100):
        out = law.update(T, 1e-3, Q, QD, Q_D, QD_D, QDD_D)
    assert out.integral[0] == math.copysign(1e-3, s[0])
    assert out.integral[1] == math.copysign(2e-3, s[1])
    assert out.integral[2] == pytest.approx(100 * 1e-3 * s[2], rel=1e-12)


def test_torque_limit_clips() -> None:
    law = _law(law='smc', torque_limit=(1000.0, 50.0, 1e6))
    out = law.update(T, 0.0, Q, QD, Q_D, QD_D, QDD_D)
    free = _law(law='smc').update(T, 0.0, Q, QD, Q_D, QD_D, QDD_D).tau
    assert abs(free[0]) > 1000.0 and abs(free[1]) > 50.0
    assert out.tau[0] == math.copysign(1000.0, free[0])
    assert out.tau[1] == math.copysign(50.0, free[1])
    assert out.tau[2] == free[2]


# -- reset / adapt ---------------------------------------------------------------------------
@pytest.mark.parametrize('law_name, initial', [('smc', GAINS['ks']), ('asmc', (7.0, 8.0, 9.0))])
def test_reset_restores_initial_state(law_name: str, initial: tuple[float, ...]) -> None:
    law = _law(law=law_name, ks0=(7.0, 8.0, 9.0))
    assert law.state.ks == list(initial) and law.state.integral == [0.0, 0.0, 0.0]
    for k in range(20):
        law.update(T, 1e-3, Q, QD, Q_D, QD_D, QDD_D)
    assert law.state.integral != [0.0, 0.0, 0.0]
    if law_name == 'asmc':
        assert law.state.ks != list(initial)
    law.reset()
    assert law.state.integral == [0.0, 0.0, 0.0]
    assert law.state.ks == list(initial)


def test_reset_to_given_state_copies() -> None:
    law = _law(law='asmc')
    st = ControllerState([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    law.reset(st)
    law.update(T, 1e-3, Q, QD, Q_D, QD_D, QDD_D)
    assert st.integral == [1.0, 2.0, 3.0] and st.ks == [4.0, 5.0, 6.0]   # not aliased


@pytest.mark.parametrize('law_name', ['smc', 'asmc'])
def test_adapt_false_freezes(law_name: str) -> None:
    law = _law(law=law_name)
    for _ in range(5):
        law.update(T, 1e-3, Q, QD, Q_D, QD_D, QDD_D)
    integral, ks = list(law.state.integral), list(law.state.ks)
    out = law.update(T, 1e-3, Q, QD, Q_D, QD_D, QDD_D, adapt=False)
    assert law.state.integral == integral and law.state.ks == ks
    assert list(out.integral) == integral and list(out.ks) == ks
    _, s, tau_m = _expected_terms(law.params, T, Q, QD, Q_D, QD_D, QDD_D)
    sw = np.sign(s) if law_name == 'smc' else _phi(s)
    _close(out.tau, tau_m + np.array(GAINS['kp']) * s + np.array(GAINS['ki']) * integral
           + np.array(ks) * sw, rel=1e-11)


# -- ControllerCore ----------------------------------------------------------------------------
@pytest.fixture(scope='module')
def trajectory() -> JointTrajectoryData:
    return plan(MACHINE, TASK).trajectory


def _core(trajectory: JointTrajectoryData, **kw) -> loop.ControllerCore:
    core = loop.build_controller(MACHINE, SOIL, TASK, ControllerParams(**{**GAINS, **kw}))
    core.set_trajectory(trajectory)
    return core


def test_core_without_trajectory_raises() -> None:
    core = loop.build_controller(MACHINE, SOIL, TASK, ControllerParams())
    with pytest.raises(RuntimeError, match='no trajectory yet'):
        core.step(0, Q, QD)


def test_core_rejects_backwards_stamps(trajectory: JointTrajectoryData) -> None:
    core = _core(trajectory)
    core.step(1_000_000_000, Q, QD)
    core.step(1_000_000_000, Q, QD)                         # same stamp: dt = 0, allowed
    with pytest.raises(ValueError,
                       match=r'state stamp went backwards: 999999999 ns after 1000000000 ns'):
        core.step(999_999_999, Q, QD)


def test_core_dt_from_integer_nanoseconds(trajectory: JointTrajectoryData) -> None:
    core = _core(trajectory, law='asmc')
    a, b = 100_000_000, 300_000_000                          # 0.1 s and 0.3 s
    assert 0.3 - 0.1 != 0.2                                  # float subtraction would be wrong
    out0, _ = core.step(a, Q, QD)
    assert out0.integral == (0.0, 0.0, 0.0)
    out1, ref = core.step(b, Q, QD)
    assert out1.integral == tuple(sj * 0.2 for sj in out1.s)
    # the law saw t = 0.3 s and the reference of 0.3 s
    np.testing.assert_allclose(ref[0], plan(MACHINE, TASK).fit(np.array([0.3]))[0], atol=1e-12)
    direct = _law(law='asmc')
    direct.update(0.1, 0.0, Q, QD, *core.sampler.sample(a))
    expected = direct.update(0.3, 0.2, Q, QD, *ref)
    assert out1 == expected


def test_core_maps_trajectory_joints_by_name(trajectory: JointTrajectoryData) -> None:
    perm = (1, 2, 0)
    shuffled = JointTrajectoryData(tuple(JOINTS[i] for i in perm), trajectory.start_ns,
                                   trajectory.times_ns, trajectory.positions[:, perm],
                                   trajectory.velocities[:, perm],
                                   trajectory.accelerations[:, perm])
    a, b = _core(trajectory), _core(shuffled)
    for t_ns in (0, 1_234_567_891, 3_000_000_000):
        assert a.step(t_ns, Q, QD) == b.step(t_ns, Q, QD)


def test_core_reset(trajectory: JointTrajectoryData) -> None:
    core = _core(trajectory, law='asmc')
    core.step(0, Q, QD)
    core.step(1_000_000, Q, QD)
    core.reset()
    assert core.last_ns is None and core.law.state.integral == [0.0, 0.0, 0.0]
    out, _ = core.step(0, Q, QD)                            # earlier stamp fine after reset
    assert out.integral == (0.0, 0.0, 0.0)
