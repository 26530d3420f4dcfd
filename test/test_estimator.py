"""The Kalman estimator of improved_asmc (kernel.kalman_design, kernel._kf_joint) on signals
with known derivative and noise, against independent computations."""
from __future__ import annotations

import math

import numpy as np
import pytest

from excavator_control.core import kernel as K
from excavator_control.core.params import ControllerParams, load_preset


def _riccati_gain(dt: float, q: float, sq: float, sv: float) -> np.ndarray:
    """The steady-state gain by the plain Riccati recursion (REPORT's algorithm)."""
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    Q = q * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                      [dt**3 / 6, dt**2 / 2, dt]])
    H = np.eye(3)[:2]
    R = np.diag([sq * sq, sv * sv])
    P = np.diag([sq * sq, sv * sv, 1.0])
    for _ in range(400000):
        Pm = F @ P @ F.T + Q
        Kg = Pm @ H.T @ np.linalg.inv(H @ Pm @ H.T + R)
        Pn = (np.eye(3) - Kg @ H) @ Pm
        if np.allclose(Pn, P, rtol=1e-13, atol=0.0):
            break
        P = Pn
    Pm = F @ P @ F.T + Q
    return Pm @ H.T @ np.linalg.inv(H @ Pm @ H.T + R)


@pytest.mark.parametrize('dt,q', [(0.001, 1e-4), (0.001, 1.0), (0.01, 3e-3), (0.0005, 1.0)])
def test_design_gain_is_the_riccati_fixed_point(dt: float, q: float) -> None:
    k, a, b = K.kalman_design(dt, q, 5e-4, 5e-3, 5.0)
    want = _riccati_gain(dt, q, 5e-4, 5e-3)
    np.testing.assert_allclose(np.array(k).reshape(3, 2), want, rtol=1e-7)
    assert a > 0.0 and b > 0.0


def _run_filter(p, j: int, dt: float, n: int, theta, dtheta, acc, known, sq: float,
                sv: float, seed: int = 0):
    """The kernel's filter of joint j on θ = theta(t) + noise, θ̇ = dtheta(t) + noise, fed the
    acceleration ``known(t)`` as the nominal model's (a0). Returns (t, θ̂, v̂, d̂, V̂θ, V̂θ̇)."""
    rng = np.random.default_rng(seed)
    x = list(K.estimator_init(p))
    al = min(1.0, dt / p[K.P_NTIME])
    out = np.empty((n, 6))
    for k in range(n):
        t = k * dt
        qm = theta(t) + sq * rng.normal()
        vm = dtheta(t) + sv * rng.normal()
        th, v, d, vq, vv = K._kf_joint(p, j, tuple(x), dt if k else 0.0, al if k else 0.0,
                                       qm, vm)
        # what law_step keeps: the estimate, the sample history, the count, a0
        x[K.E_TH + j], x[K.E_V + j], x[K.E_D + j] = th, v, d
        x[K.E_VQ + j], x[K.E_VV + j] = vq, vv
        x[K.E_HQ3 + j], x[K.E_HQ2 + j], x[K.E_HQ1 + j] = x[K.E_HQ2 + j], x[K.E_HQ1 + j], qm
        x[K.E_HV2 + j], x[K.E_HV1 + j] = x[K.E_HV1 + j], vm
        x[K.E_CNT] = min(3.0, x[K.E_CNT] + 1.0)
        x[K.E_A0 + j] = known(t)
        out[k] = (t, th, v, d, vq, vv)
    return out


def _pack(dt: float, **kw):
    c = load_preset('improved_asmc').controller.replace(**kw)
    return K.law_pack(c, dt), c


def test_noise_of_the_estimated_s_is_its_design_value() -> None:
    """On a signal with known derivative (θ = 0.3 sin 2t, the model's acceleration exact) and
    white noise at the design level, the std of the error of ŝ = v̂ + Λθ̂ is
    sqrt(a σθ² + b σθ̇²) of the design, and the velocity error is unbiased."""
    dt, n, j = 0.001, 40000, 2                 # the bucket's filter: fast, many independent
    p, c = _pack(dt)
    lam = c.lambda_[j]
    out = _run_filter(p, j, dt, n, lambda t: 0.3 * math.sin(2 * t),
                      lambda t: 0.6 * math.cos(2 * t), None, lambda t: -1.2 * math.sin(2 * t),
                      c.sensor_noise_q, c.sensor_noise_qd, seed=4)
    t = out[1000:, 0]
    err_s = (out[1000:, 2] - 0.6 * np.cos(2 * t)) + lam * (out[1000:, 1] - 0.3 * np.sin(2 * t))
    design = math.sqrt(p[K.P_NA + j] * c.sensor_noise_q ** 2
                       + p[K.P_NB + j] * c.sensor_noise_qd ** 2)
    assert abs(err_s.std() / design - 1.0) < 0.05, (err_s.std(), design)
    err_v = out[1000:, 2] - 0.6 * np.cos(2 * t)
    # unbiased: the mean error is within 4 standard errors (samples correlated over the
    # filter's time constant, ~1/56 s: about n dt 56 independent samples)
    assert abs(err_v.mean()) < 4.0 * err_v.std() / math.sqrt(n * dt * 56.0)
    # and the filter removes most of the measured θ̇'s noise (5e-3 rad/s)
    assert err_v.std() < 0.5 * c.sensor_noise_qd


def test_bias_on_a_known_trajectory_without_noise_is_small() -> None:
    """Without noise and with the model's acceleration (at mid-step) given, the estimate
    follows the trajectory: only the constant-acceleration prediction's error remains
    (< 1e-7 rad, 1e-6 rad/s over 3 s of 0.3 sin 2t)."""
    dt, n = 0.001, 3000
    p, _ = _pack(dt)
    for j in range(3):
        out = _run_filter(p, j, dt, n, lambda t: 0.3 * math.sin(2 * t),
                          lambda t: 0.6 * math.cos(2 * t), None,
                          lambda t: -1.2 * math.sin(2 * t + dt), 0.0, 0.0)
        t = out[:, 0]
        assert np.max(np.abs(out[:, 1] - 0.3 * np.sin(2 * t))) < 1e-7
        assert np.max(np.abs(out[:, 2] - 0.6 * np.cos(2 * t))) < 1e-6


@pytest.mark.parametrize('j', [0, 1, 2])
def test_an_unexplained_constant_acceleration_is_learnt(j: int) -> None:
    """The model explains all but a constant 0.5 rad/s²: d̂ converges to it and the
    velocity and position estimates become unbiased (d is a state of the filter)."""
    dt, n = 0.001, 60000 if j == 0 else 20000
    p, _ = _pack(dt)
    out = _run_filter(p, j, dt, n, lambda t: 0.25 * t * t, lambda t: 0.5 * t, None,
                      lambda t: 0.5 - 0.5, 0.0, 0.0)
    t = out[-1, 0]
    assert abs(out[-1, 3] - 0.5) < 1e-3
    assert abs(out[-1, 2] - 0.5 * t) < 1e-4
    assert abs(out[-1, 1] - 0.25 * t * t) < 1e-5


def test_sensor_noise_estimate_on_white_noise_and_on_a_polynomial() -> None:
    """V̂θ from Δ³θ²/20 and V̂θ̇ from Δ²θ̇²/6: the noise's variance on white noise (any
    signal of degree ≤ 2 underneath), ~0 on the polynomial alone."""
    dt = 0.001
    p, _ = _pack(dt, noise_time=5.0)
    out = _run_filter(p, 1, dt, 40000, lambda t: 0.1 + 0.2 * t - 0.3 * t * t,
                      lambda t: 0.2 - 0.6 * t, None, lambda t: -0.6, 2e-4, 3e-3, seed=9)
    assert abs(math.sqrt(out[-1, 4]) / 2e-4 - 1.0) < 0.05
    assert abs(math.sqrt(out[-1, 5]) / 3e-3 - 1.0) < 0.05
    p, _ = _pack(dt, noise_time=1e-4)            # α = 1: the last difference alone
    out = _run_filter(p, 1, dt, 50, lambda t: 0.1 + 0.2 * t - 0.3 * t * t,
                      lambda t: 0.2 - 0.6 * t, None, lambda t: -0.6, 0.0, 0.0)
    assert out[-1, 4] < 1e-28 and out[-1, 5] < 1e-28
    assert out[2, 4] == p[K.P_VQ0]            # fewer than 4 samples: no update yet


def test_restart_takes_the_next_measurement_and_keeps_d_and_the_noise() -> None:
    x = tuple(float(i) for i in range(K.E_LEN))
    r = K.estimator_restart(x)
    assert r[K.E_D:K.E_D + 3] == x[K.E_D:K.E_D + 3]
    assert r[K.E_VQ:K.E_VV + 3] == x[K.E_VQ:K.E_VV + 3]
    assert r[K.E_CNT] == 0.0 and len(r) == K.E_LEN
    p, _ = _pack(0.001)
    th, v, d, _, _ = K._kf_joint(p, 1, r, 0.001, 0.002, 0.7, -0.2)
    assert (th, v, d) == (0.7, -0.2, x[K.E_D + 1])


def test_the_design_follows_the_period_to_two_digits() -> None:
    c = ControllerParams(estimator='kalman')
    assert K.design_period(0.001) == 0.001 and K.design_period(0.00104) == 0.001
    assert K.estimator_pack(c, 0.00104) == K.estimator_pack(c, 0.001)
    assert K.estimator_pack(c, 0.002) != K.estimator_pack(c, 0.001)
    assert K.law_pack(c)[K.P_KF:] == (0.0,) * (K.P_LEN - K.P_KF)   # no period, no design


@pytest.mark.parametrize('realtime', [False, True])
def test_a_realtime_law_never_designs_at_a_step(realtime: bool) -> None:
    """prepare(realtime=True) designs the grid of step lengths around the period; a step of
    another length then uses the nearest design (no ~18 ms design inside a control step);
    without it (lockstep, offline) every new design period is designed exactly."""
    from excavator_control.core.laws import DESIGN_GRID
    from excavator_control.core.controller import build_controller
    cfg = load_preset('improved_asmc')
    law = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller).law
    law.prepare(0.002, realtime=realtime)
    designed = {K.design_period(0.002 * f) for f in (DESIGN_GRID if realtime else (1.0,))}
    assert set(law._packs) == designed
    q, qd = cfg.plant.initial_position, (0.0, 0.0, 0.0)
    law.update(0.0, 0.0, q, qd, q, qd, qd)
    law.update(0.00237, 0.00237, q, qd, q, qd, qd)          # design period 0.0024
    if realtime:
        assert set(law._packs) == designed and law.pack == law._packs[0.0025]
        law.update(0.1, 0.09763, q, qd, q, qd, qd)           # beyond the grid: its end
        assert law.pack == law._packs[0.016]
    else:
        assert set(law._packs) == designed | {0.0024}
        assert law.pack == law._base[:K.P_KF] + K.estimator_pack(cfg.controller, 0.0024)
