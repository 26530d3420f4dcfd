"""SMC / ASMC laws of Section 4 against hand computations, and the per-state ControllerCore."""
from __future__ import annotations

import math

import numpy as np
import pytest

from excavator_control.core import kernel as K
from excavator_control.core import controller as loop
from excavator_control.core import soil as S
from excavator_control.core.laws import ControllerState, SlidingModeController
from excavator_control.core.model import ExcavatorModel
from excavator_control.core.params import (JOINTS, ControllerParams, MachineParams, SoilParams,
                                           TaskParams, load_preset)
from excavator_control.core.trajectory import JointTrajectoryData, plan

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


# -- improved_asmc: the law at the Kalman estimate (docs/IMPROVED_ASMC.md) ----------------------
class _SpecLaw:
    """The improved law's discrete update written from its specification, independently of
    the kernel: numpy matrices of the model, the filter gain by the plain Riccati recursion
    (test_estimator._riccati_gain), the noise transfer by iterating the Lyapunov sums."""

    def __init__(self, c: ControllerParams, dt: float) -> None:
        from test_estimator import _riccati_gain
        self.c, self.m = c, ExcavatorModel(MACHINE)
        self.K, self.ab = [], []
        F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        for j in range(3):
            Kg = _riccati_gain(dt, c.kf_q[j], c.sensor_noise_q, c.sensor_noise_qd)
            A = (np.eye(3) - Kg @ np.eye(3)[:2]) @ F
            cc = np.array([c.lambda_[j], 1.0, 0.0])
            ab = []
            for r in (np.diag([1.0, 0.0]), np.diag([0.0, 1.0])):
                P = np.zeros((3, 3))
                for _ in range(200000):
                    Pn = A @ P @ A.T + Kg @ r @ Kg.T
                    if np.allclose(Pn, P, rtol=1e-14, atol=0.0):
                        break
                    P = Pn
                ab.append(cc @ P @ cc)
            self.K.append(Kg)
            self.ab.append(ab)
        self.x = None
        self.a0 = np.zeros(3)
        self.vq = np.full(3, c.sensor_noise_q ** 2)
        self.vv = np.full(3, c.sensor_noise_qd ** 2)
        self.hq: list = []
        self.hv: list = []
        self.integral, self.ks, self.est = np.zeros(3), np.array(c.ks0, float), np.zeros(3)

    def soil(self, q, t):
        f = _F(t) if 0.0 <= t <= SOIL.duration else 0.0
        return np.array(S.paper_torque(MACHINE, q, f * math.cos(0.1), f * math.sin(0.1),
                                       math.pi / 6, 0.925))

    def step(self, t, dt, q, qd, q_d, qd_d, qdd_d):
        c, m = self.c, self.m
        self.hq = [np.array(q)] + self.hq[:3]
        self.hv = [np.array(qd)] + self.hv[:2]
        al = min(1.0, dt / c.noise_time) if dt > 0 else 0.0
        if al > 0 and len(self.hq) == 4:
            d3 = self.hq[0] - 3 * self.hq[1] + 3 * self.hq[2] - self.hq[3]
            self.vq += al * (d3 * d3 / 20 - self.vq)
        if al > 0 and len(self.hv) == 3:
            d2 = self.hv[0] - 2 * self.hv[1] + self.hv[2]
            self.vv += al * (d2 * d2 / 6 - self.vv)
        if self.x is None:
            self.x = np.array([q, qd, np.zeros(3)], float).T          # rows: joints
        else:
            for j in range(3):
                th, v, d = self.x[j]
                acc = self.a0[j] + d
                pred = np.array([th + dt * v + 0.5 * dt * dt * acc, v + dt * acc, d])
                self.x[j] = pred + self.K[j] @ (np.array([q[j], qd[j]]) - pred[:2])
        qh, vh = self.x[:, 0].copy(), self.x[:, 1].copy()
        lam = np.array(c.lambda_)
        e, ed = np.asarray(q_d) - qh, np.asarray(qd_d) - vh
        s = ed + lam * e
        D = np.array(m.inertia(qh))
        Cm = np.array(m.coriolis(qh, vh))
        G = np.array(m.gravity(qh))
        tl = self.soil(qh, t)
        tau_m = (c.nominal_d * D @ (np.asarray(qdd_d) + lam * ed)
                 + c.nominal_c * Cm @ (np.asarray(qd_d) + lam * e) + c.nominal_g * G
                 + c.nominal_soil * tl)
        d_eff = 1.0 / np.diag(np.linalg.inv(c.nominal_d * D))
        tau = np.zeros(3)
        for j in range(3):
            sig = math.sqrt(self.ab[j][0] * self.vq[j] + self.ab[j][1] * self.vv[j])
            half, ks = 0.5 * c.sigmoid_slope, self.ks[j]
            if dt > 0 and ks > 0:
                half = min(half, d_eff[j] / (c.slope_margin * dt * ks),
                           c.noise_budget[j] / (ks * sig))
            phi = math.tanh(half * s[j])
            self.integral[j] += s[j] * dt
            kdot = c.gamma[j] * s[j] * phi if abs(s[j]) > c.dead_zone[j] else 0.0
            ks = min(max(ks + dt * kdot, 0.0), c.ks_max[j])
            self.ks[j] = ks
            w = min(c.estimate_gain[j], ks * half / (c.estimate_damping * d_eff[j]))
            if half * abs(s[j]) < c.estimate_window or ks >= c.ks_max[j]:
                self.est[j] += dt * w * ks * phi
            tj = tau_m[j] + c.kp[j] * s[j] + c.ki[j] * self.integral[j] + ks * phi + self.est[j]
            tau[j] = min(max(tj, -c.torque_limit[j]), c.torque_limit[j])
        rhs = tau - c.nominal_c * Cm @ vh - c.nominal_g * G - c.nominal_soil * tl
        self.a0 = np.linalg.solve(c.nominal_d * D, rhs)
        return tau, s


@pytest.mark.parametrize('dt', [0.001, 0.01])
def test_improved_law_update_equals_its_specification(dt: float) -> None:
    """improved_asmc's discrete update (filter, noise estimate, budget, damped Ê, Ê at the
    Ks bound, nominal acceleration for the next prediction) = the specification computed
    independently, over 400 steps of noisy measurements with the soil acting."""
    c = load_preset('improved_asmc').controller.replace(
        lambda_=(5.0, 4.0, 3.0), ks_max=(5e4, 3e3, 2e3), gamma=(1.5e6, 1e6, 2e6))
    assert c.estimator == 'kalman' and c.estimate_at_bound and c.estimate_damping == 2.0
    law = loop.build_controller(MACHINE, SOIL.replace(start_time=0.0), TASK, c).law
    spec = _SpecLaw(c, dt)
    rng = np.random.default_rng(2)
    at_bound = 0
    for k in range(400):
        t = k * dt
        ref = (Q_D + 0.05 * math.sin(3 * t), QD_D + 0.15 * math.cos(3 * t), QDD_D)
        q = Q + 0.04 * math.sin(2 * t) + 5e-4 * rng.normal(size=3)
        qd = QD + 0.08 * math.cos(2 * t) + 5e-3 * rng.normal(size=3)
        out = law.update(t, dt if k else 0.0, tuple(q), tuple(qd), *map(tuple, ref))
        tau, s = spec.step(t, dt if k else 0.0, q, qd, *ref)
        _close(out.s, s, 1e-8)
        _close(out.tau, tau, 1e-8)
        _close(out.ks, spec.ks, 1e-8)
        at_bound += int(np.any(np.asarray(out.ks) >= np.asarray(c.ks_max)))
    assert at_bound > 0          # the Ê-at-the-bound branch was exercised


def test_noise_budget_sets_the_layer_when_it_binds() -> None:
    """With a tiny budget the layer's half slope is β / (Ks σ_s): the switching term is
    Ks tanh(β s / (Ks σ_s)) + Ê, σ_s from the design noise before any noise estimate."""
    c = load_preset('improved_asmc').controller.replace(
        noise_budget=(1.0, 2.0, 3.0), ks0=(1e4, 1e3, 1e3), gamma=(0.0, 0.0, 0.0))
    law = loop.build_controller(MACHINE, SOIL, TASK, c).law
    law.update(T, 0.0, tuple(Q), tuple(QD), tuple(Q_D), tuple(QD_D), tuple(QDD_D))
    out = law.update(T + 0.001, 0.001, tuple(Q), tuple(QD), tuple(Q_D), tuple(QD_D),
                     tuple(QDD_D))
    p = law.pack
    for j in range(3):
        sig = math.sqrt(p[K.P_NA + j] * c.sensor_noise_q ** 2
                        + p[K.P_NB + j] * c.sensor_noise_qd ** 2)
        want = c.ks0[j] * math.tanh(c.noise_budget[j] / (c.ks0[j] * sig) * out.s[j])
        assert out.switching[j] == pytest.approx(want + law.state.estimate[j], rel=1e-12)


def test_estimate_at_bound_opens_the_integrator_only_at_ks_max() -> None:
    """Far outside the window (|s| large), Ê integrates iff Ks = ks_max and the option is on."""
    base = load_preset('improved_asmc_v1').controller.replace(ks0=(3e4, 3e3, 3e3),
                                                              ks_max=(3e4, 3e3, 1e5))
    far = tuple(Q_D + 0.3)            # e = 0.3 rad: s far outside the window
    for on in (False, True):
        law = loop.build_controller(MACHINE, SOIL, TASK, base.replace(
            estimate_at_bound=on)).law
        law.update(T, 0.001, tuple(Q), tuple(QD), far, tuple(QD_D), tuple(QDD_D))
        moved = [x != 0.0 for x in law.state.estimate]
        assert moved == [on, on, False]


def test_resync_restarts_the_estimator() -> None:
    """ControllerCore.resync (leaving HOLD) restarts the filter: the next state's estimate
    is the measurement itself."""
    c = load_preset('improved_asmc').controller
    core = loop.build_controller(MACHINE, SOIL, TASK, c)
    core.set_trajectory(plan(MACHINE, TASK, JOINTS).trajectory)
    core.step(0, tuple(Q), tuple(QD))
    core.step(1_000_000, tuple(Q + 1e-3), tuple(QD))
    assert core.law.estimate_state[0] != tuple(Q + 1e-3)
    q2 = tuple(Q + 0.02)
    core.resync(5_000_000, q2, tuple(QD))
    core.step(5_000_000, q2, tuple(QD))
    assert core.law.estimate_state[0] == q2
