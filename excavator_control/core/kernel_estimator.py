"""The kernel's state estimator (:mod:`excavator_control.core.kernel`, which re-exports it):
the per-period Kalman design (numpy, not compiled) and the filter's state and step (plain
functions, compiled with the law)."""
from __future__ import annotations

from .kernel_slots import (E_A0, E_CNT, E_D, E_HQ1, E_HQ2, E_HQ3, E_HV1, E_HV2, E_TH, E_V,
                           E_VQ, E_VV, P_KF, P_KSOIL, P_VQ0, P_VV0)


_DESIGNS: dict = {}


def design_period(dt: float) -> float:
    """The period a filter is designed for when the law sees a step of ``dt``: ``dt`` to
    two significant digits (a realtime loop's jitter reuses one design; the lockstep,
    offline and batch periods are the period itself, e.g. 0.001, 0.0025)."""
    return float(f'{dt:.2g}')


def estimator_pack(c, dt: float) -> tuple:
    """The ``P_KF`` .. ``P_KFDT`` slots for a step of ``dt`` (cached per design period)."""
    h = design_period(dt)
    key = (h, tuple(c.kf_q), c.sensor_noise_q, c.sensor_noise_qd, tuple(c.lambda_))
    hit = _DESIGNS.get(key)
    if hit is None:
        gains, na, nb = [], [], []
        for j in range(3):
            k, a, b = kalman_design(h, c.kf_q[j], c.sensor_noise_q, c.sensor_noise_qd,
                                    c.lambda_[j])
            gains += k
            na.append(a)
            nb.append(b)
        hit = tuple(float(x) for x in (*gains, *na, *nb, h))
        if len(_DESIGNS) > 256:
            _DESIGNS.clear()
        _DESIGNS[key] = hit
    return hit


def kalman_design(dt: float, q: float, sq: float, sv: float, lam: float) -> tuple:
    """Steady-state Kalman filter of one joint for period ``dt`` (design, not per step).

    State x = (θ, v, d), d a random walk of spectral density ``q``: F = [[1, dt, dt²/2],
    [0, 1, dt], [0, 0, 1]], Q = q [[dt⁵/20, dt⁴/8, dt³/6], [dt⁴/8, dt³/3, dt²/2],
    [dt³/6, dt²/2, dt]]; measurements θ and θ̇, H = [I₂ 0], R = diag(sq², sv²). The a
    priori covariance P solves the filter's discrete Riccati equation (structure-preserving
    doubling), K = P Hᵀ (H P Hᵀ + R)⁻¹. Noise transfer: with A = (I − K H) F and
    c = (Λ, 1, 0), the variance of the noise of ŝ = v̂ + Λ θ̂ is a σθ² + b σθ̇², a = cᵀ Pθ c,
    b = cᵀ Pθ̇ c, Pθ, Pθ̇ the solutions of P = A P Aᵀ + K diag(1, 0) Kᵀ and
    P = A P Aᵀ + K diag(0, 1) Kᵀ (doubling). Returns (K row-major as 6 floats, a, b)."""
    import numpy as np
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    Q = q * np.array([[dt ** 5 / 20, dt ** 4 / 8, dt ** 3 / 6],
                      [dt ** 4 / 8, dt ** 3 / 3, dt ** 2 / 2],
                      [dt ** 3 / 6, dt ** 2 / 2, dt]])
    H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    R = np.diag([sq * sq, sv * sv])
    eye = np.eye(3)
    # SDA for X = F X Fᵀ − F X Hᵀ (R + H X Hᵀ)⁻¹ H X Fᵀ + Q (the control DARE of (Fᵀ, Hᵀ))
    Ak, Gk, Xk = F.T.copy(), H.T @ np.linalg.solve(R, H), Q.copy()
    for _ in range(200):
        W = eye + Gk @ Xk
        WA = np.linalg.solve(W, Ak)
        Xn = Xk + Ak.T @ Xk @ WA
        Gk = Gk + Ak @ np.linalg.solve(W, Gk) @ Ak.T
        Ak = Ak @ WA
        Xn = 0.5 * (Xn + Xn.T)
        done = np.allclose(Xn, Xk, rtol=1e-14, atol=0.0)
        Xk = Xn
        if done:
            break
    P = Xk
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    A = (eye - K @ H) @ F
    c = np.array([lam, 1.0, 0.0])
    out = []
    for r in (np.diag([1.0, 0.0]), np.diag([0.0, 1.0])):
        S = K @ r @ K.T
        Ap = A.copy()
        for _ in range(200):          # S = Σ Aᵏ M Aᵏᵀ by doubling
            Sn = S + Ap @ S @ Ap.T
            Ap = Ap @ Ap
            done = np.allclose(Sn, S, rtol=1e-15, atol=0.0)
            S = Sn
            if done:
                break
        out.append(float(c @ S @ c))
    return tuple(float(x) for x in K.ravel()), out[0], out[1]


# -- the estimator: state and one step ------------------------------------------------------------
def estimator_init(p):
    """The estimator's state at reset: all zero, V̂ the design variances, no samples."""
    vq, vv = p[P_VQ0], p[P_VV0]
    z = 0.0
    # (two displays of at most 30 items: CPython builds longer ones through a list, which
    # numba does not compile)
    return ((z, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z)
            + (z, z, z, z, z, z, z, z, z, z, vq, vq, vq, vv, vv, vv, z)
            + (z, z, z, z, p[P_KSOIL], z))


def estimator_restart(x):
    """The state after a restart (resync, HOLD): d̂ and V̂ kept, the next measurement
    becomes θ̂, θ̂̇ (no sample history, no actuator state)."""
    z = 0.0
    return ((x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8], z, z, z, z, z, z, z, z)
            + (z, z, z, z, z, z, z, z, z, z, x[27], x[28], x[29], x[30], x[31], x[32], z)
            + (z, z, z, z, x[38], z))


def _kf_joint(p, j, x, dt, al, qj, qdj):
    """One joint of the estimator at one step: (θ̂, v̂, d̂, V̂θ, V̂θ̇)::

        V̂θ += α (Δ³θm² / 20 − V̂θ),  V̂θ̇ += α (Δ²θ̇m² / 6 − V̂θ̇)   (α = min(1, dt / T_σ))
        predict  a = a0 + d̂,  θ̂ += dt v̂ + dt² a / 2,  v̂ += dt a
        correct  (θ̂, v̂, d̂) += K (θm − θ̂, θ̇m − v̂)

    (white noise: E(Δ³n)² = 20σ², E(Δ²n)² = 6σ²; at the first sample θ̂ = θm, v̂ = θ̇m)."""
    cnt = x[E_CNT]
    vq = x[E_VQ + j]
    vv = x[E_VV + j]
    if al > 0.0 and cnt >= 3.0:
        d3 = qj - 3.0 * x[E_HQ1 + j] + 3.0 * x[E_HQ2 + j] - x[E_HQ3 + j]
        vq = vq + al * (d3 * d3 / 20.0 - vq)
    if al > 0.0 and cnt >= 2.0:
        d2 = qdj - 2.0 * x[E_HV1 + j] + x[E_HV2 + j]
        vv = vv + al * (d2 * d2 / 6.0 - vv)
    d = x[E_D + j]
    if cnt == 0.0:
        return qj, qdj, d, vq, vv
    acc = x[E_A0 + j] + d
    th = x[E_TH + j] + dt * x[E_V + j] + 0.5 * dt * dt * acc
    v = x[E_V + j] + dt * acc
    r0 = qj - th
    r1 = qdj - v
    g = P_KF + 6 * j
    return (th + p[g] * r0 + p[g + 1] * r1, v + p[g + 2] * r0 + p[g + 3] * r1,
            d + p[g + 4] * r0 + p[g + 5] * r1, vq, vv)
