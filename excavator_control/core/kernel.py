"""The closed-loop step, written once: model, soil load, laws, RK4 plant and a whole run.

Every equation of the simulation and of the control law lives here, as plain functions
over floats, tuples and 1-D arrays that three evaluators run unchanged:

* CPython (the nodes, ``excavator offline``, ``excavator targets``): the functions as
  they are; their trigonometry is :mod:`math`'s, i.e. the C library's (libm);
* numpy (the analysis of a whole recording, :func:`vectorised`): the same code objects
  with ``cos``/``sin``/... bound to numpy's ufuncs, for arrays of states at once
  (only the branch-free functions: :data:`VECTORISED`);
* numba (the batch of ``excavator sweep``, :mod:`excavator_control.sim.compiled`): the same
  code objects compiled with ``@njit`` (no fastmath, so no reassociation and no FMA
  contraction; ``sin``/``cos``/``tanh`` call libm), bit-identical to CPython — the tests
  run whole closed loops both ways and compare every bit.

Parameters travel as flat packs (tuples of floats in CPython, rows of float64 arrays in
numba), built once per configuration by :func:`machine_pack`, :func:`soil_pack`,
:func:`law_pack` and :func:`actuator_pack`; :mod:`kernel_slots` names their slots. The tip
kinematics and soil (:mod:`kernel_soil`), the estimator (:mod:`kernel_estimator`) and the
actuator (:mod:`kernel_actuator`) are sibling modules re-exported here: one namespace, which
:func:`rebind` clones. No rclpy, no clock: time is an argument.

Notation (paper Eq. 1, Section 4): θ = (θ2, θ3, θ4) relative joint angles, z up;
``D(θ) θ̈ + C(θ, θ̇) θ̇ + G(θ) + B(θ̇) = τ − τ_L``.
"""
from __future__ import annotations

import math
import types
from math import copysign, cos, exp, floor, sin, sqrt, tanh  # noqa: F401 - for rebind

from .kernel_slots import (  # noqa: F401 - re-exported: one namespace, kernel.X
    A_DEAD, A_DTAU, A_LAG, A_LEN, A_ND, A_ON, A_TLIM, E_A0, E_CNT, E_D, E_HQ1, E_HQ2, E_HQ3, E_HV1,
    E_HV2, E_K, E_KS, E_LEN, E_NS, E_TH, E_V, E_VQ, E_VV, E_Y, H_EFF, H_INT, H_KS, H_LEN, H_Q,
    H_QD, H_S, H_SW, H_TAU, H_TM, M_A1, M_A2, M_A23, M_A24, M_A2R3, M_A3, M_A34, M_A4, M_AL2,
    M_AL3, M_AL4, M_B2, M_B3, M_B4, M_D11C, M_D12C_D33, M_D22C, M_D33, M_G, M_GBO_R2, M_GBU_A2,
    M_GBU_A3, M_GBU_R4, M_GST_A2, M_GST_R3, M_LEN, M_MBO, M_MBU, M_MST, M_R2, M_R3, M_R4, NS_PER_S,
    P_ADEL, P_ALAG, P_ASMC, P_ATB, P_BUDGET, P_CW, P_DEAD, P_EGAIN, P_EST, P_EWIN, P_GAMMA, P_HALF,
    P_ILIM, P_KB, P_KC, P_KD, P_KF, P_KFDT, P_KG, P_KI, P_KP, P_KS0, P_KSI, P_KSMAX, P_KSOIL, P_PW,
    P_LAM, P_LEAK, P_LEN, P_MARGIN, P_NA, P_NB, P_NTIME, P_TLIM, P_VQ0, P_VV0, R_DIVERGED,
    R_DIV_AT, R_E_MAX, R_E_SQ, R_KS, R_LEN, R_PEAK, R_TIP_MAX, R_TIP_MAX_LATE, R_TIP_SQ_LATE, R_TV,
    SOIL_FORMS, SOIL_JACOBIAN, SOIL_NONE, SOIL_PAPER, S_A2, S_A3, S_A4, S_C0, S_CD, S_CTB, S_DG,
    S_FORM, S_FXN, S_FXT, S_FZN, S_FZT, S_NC, S_SCALE, S_SD, S_STB, S_T0, S_T1)
from .kernel_soil import (  # noqa: F401 - re-exported: one namespace, kernel.X
    NO_SOIL, jacobian_soil, paper_soil, soil_force, soil_pack, soil_polynomial, soil_torque,
    soil_torque_of_force, tip, tip_force, tip_jacobian)
from .kernel_estimator import (  # noqa: F401 - re-exported: one namespace, kernel.X
    _DESIGNS, _kf_joint, design_period, estimator_init, estimator_pack, estimator_restart,
    kalman_design)
from .kernel_model import (  # noqa: F401 - re-exported: one namespace, kernel.X
    coriolis_matrix, coriolis_times, effective_inertia, energy, forward, inverse_of,
    machine_pack, solve_sym3, terms)
from .kernel_predictor import (  # noqa: F401 - re-exported: one namespace, kernel.X
    NS_MAX, PREDICTOR_DAMPING, SOIL_FLOOR, SOIL_RATE, SOIL_SCALE_MAX, SOIL_START, _clip,
    predictor_law, predictor_steps)
from .kernel_actuator import (  # noqa: F401 - re-exported: one namespace, kernel.X
    IDEAL, actuator_fill, actuator_joint, actuator_pack, actuator_step, told_actuator)


# -- the laws: SMC, ASMC and its options ----------------------------------------------------------


def law_pack(c, period: float | None = None) -> tuple:
    """The law's constants from :class:`~excavator_control.core.params.ControllerParams` ``c``
    (nominal scales included; ``P_KSI``: Ks at reset, SMC's Ks or ASMC's Ks0); with
    ``estimator: kalman`` and a ``period``, the filter designed for that period
    (:func:`design_period` of it), else zeros there."""
    ksi = c.ks if c.law == 'smc' else c.ks0
    head = tuple(float(x) for x in (
        1.0 if c.law == 'asmc' else 0.0, *c.lambda_, *c.kp, *c.ki, *c.gamma, *c.estimate_gain,
        c.estimate_window, *c.ks0, 0.5 * c.sigmoid_slope, c.slope_margin, c.leakage,
        *c.dead_zone, *c.ks_max, *c.integral_limit, *c.torque_limit, c.nominal_d, c.nominal_c,
        c.nominal_g, c.nominal_b, c.nominal_soil, *ksi,
        1.0 if c.estimator == 'kalman' else 0.0, *c.noise_budget, c.estimate_damping,
        1.0 if c.estimate_at_bound else 0.0, c.noise_time, c.sensor_noise_q ** 2,
        c.sensor_noise_qd ** 2, *(told_actuator(c)), c.predictor_bandwidth))
    if c.estimator != 'kalman' or not period:
        return head + (0.0,) * (P_LEN - P_KF)
    return head + estimator_pack(c, period)


def sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def _joint(p, j, half, sj, tmj, ij, kj, ej, dt, adapt, dej):
    """One joint of the law: (τ_j, switching term, ∫s_j, Ks_j, Ê_j) after the update
    (``dej``: D_eff of the joint, used by ``estimate_damping``)."""
    asmc = p[P_ASMC] != 0.0
    phi = tanh(half * sj) if asmc else sign(sj)
    if adapt:
        lim = p[P_ILIM + j]
        ij = ij + sj * dt
        if not (-lim <= ij <= lim):
            ij = copysign(lim, ij)
        if asmc:
            kdot = p[P_GAMMA + j] * sj * phi if abs(sj) > p[P_DEAD + j] else 0.0
            if p[P_LEAK] != 0.0:
                kdot -= p[P_LEAK] * (kj - p[P_KS0 + j])
            kj = kj + dt * kdot
            if 0.0 > kj:
                kj = 0.0
            if p[P_KSMAX + j] < kj:
                kj = p[P_KSMAX + j]
            g = p[P_EGAIN + j]
            # conditional integration: only near the layer (no wind-up in transients), or
            # (estimate_at_bound) while Ks is at its bound
            if g != 0.0 and (half * abs(sj) < p[P_EWIN]
                             or (p[P_ATB] != 0.0 and kj >= p[P_KSMAX + j])):
                cw = p[P_CW]
                if cw > 0.0:
                    w = kj * half / (cw * dej)
                    if w < g:
                        g = w
                ej = ej + dt * g * kj * phi
    sw = kj * phi + ej
    tj = tmj + p[P_KP + j] * sj + p[P_KI + j] * ij + sw
    lim = p[P_TLIM + j]
    if not (-lim <= tj <= lim):
        tj = copysign(lim, tj)
    return tj, sw, ij, kj, ej


def _layer(half, d_eff, margin, dt, kj, beta, sig):
    """Φ's half slope limited to the discrete boundary layer dt·Ks·slope / (2 D_eff) <=
    1 / margin (``slope_margin``, if > 0) and to the noise budget Ks·slope/2 <= β / σ_s
    (``noise_budget``, where σ_s > 0), where Ks > 0."""
    if kj > 0.0:
        if margin > 0.0:
            cand = d_eff / (margin * dt * kj)
            if cand < half:
                half = cand
        if sig > 0.0:
            cand = beta / (kj * sig)
            if cand < half:
                half = cand
    return half


def _noise_of_s(p, x, j):
    """σ_s of joint j: sqrt(a V̂θ + b V̂θ̇) (0 without an estimator design)."""
    return sqrt(p[P_NA + j] * x[E_VQ + j] + p[P_NB + j] * x[E_VV + j])


def law_step(p, m, sp, t, dt, q, qd, q_d, qd_d, qdd_d, integral, ks, est, xk, adapt, ub):
    """One step of SMC / ASMC at time ``t`` after a period ``dt`` (paper Section 4)::

        e = θd − θ,  s = ė + Λ e,  θ̇r = θ̇d + Λ e,  θ̈r = θ̈d + Λ ė
        τm = D0 θ̈r + C0(θ, θ̇) θ̇r + G0 + B0(θ̇) + τ_L0
        SMC:  τ = τm + Kp s + Ki ∫s dt + Ks sign(s)
        ASMC: τ = τm + Kp s + Ki ∫s dt + Ks Φ(s) (+ Ê),  K̇s = Γ s Φ(s),  Φ = tanh(slope s / 2)

    With ``estimator: kalman`` (θ, θ̇) are first replaced by the filter's estimate
    (:func:`_kf_joint`), the layer's slope is also limited by the noise budget, and after
    the torque the nominal acceleration D0(θ̂)⁻¹ (τ − C0 θ̂̇ − G0 − B0 − τ_L0) is kept for
    the next prediction. With an actuator told (``actuator_delay`` + ``actuator_lag`` > 0,
    a law with a discrete layer, :func:`told_actuator`) and the filter, the law is
    :func:`predictor_law` at its estimate (``ub``: its queue of the commands in flight; ∫s,
    Ks, Ê kept, the switching term τ − τm); without the filter the layer is sized for a loop
    delay dt + delay + lag. ``p`` law pack, ``m`` the
    nominal model's machine pack, ``sp`` its soil pack; the state (∫s, Ks, Ê) and the
    estimator's ``xk`` (:data:`E_LEN`) come in and go out (``adapt=False`` freezes ∫s, Ks,
    Ê; the estimator runs on). Returns
    ``(tau, e, s, integral, switching, ks, tau_m, estimate, xk)``, 3-tuples but ``xk``.
    """
    kalman = p[P_EST] != 0.0
    if kalman:
        al = 0.0
        if dt > 0.0:
            al = dt / p[P_NTIME]
            if al > 1.0:
                al = 1.0
        th2, v2, dd2, vq2, vv2 = _kf_joint(p, 0, xk, dt, al, q[0], qd[0])
        th3, v3, dd3, vq3, vv3 = _kf_joint(p, 1, xk, dt, al, q[1], qd[1])
        th4, v4, dd4, vq4, vv4 = _kf_joint(p, 2, xk, dt, al, q[2], qd[2])
        cnt = xk[E_CNT] + 1.0
        if cnt > 3.0:
            cnt = 3.0
        xk = ((th2, th3, th4, v2, v3, v4, dd2, dd3, dd4, xk[E_A0], xk[E_A0 + 1], xk[E_A0 + 2],
               q[0], q[1], q[2], xk[E_HQ1], xk[E_HQ1 + 1])
              + (xk[E_HQ1 + 2], xk[E_HQ2], xk[E_HQ2 + 1], xk[E_HQ2 + 2], qd[0], qd[1], qd[2],
                 xk[E_HV1], xk[E_HV1 + 1], xk[E_HV1 + 2], vq2, vq3, vq4, vv2, vv3, vv4, cnt)
              + (xk[E_Y], xk[E_Y + 1], xk[E_Y + 2], xk[E_K], xk[E_KS], xk[E_NS]))
        q = (th2, th3, th4)
        qd = (v2, v3, v4)
    hz = p[P_ADEL] + p[P_ALAG]
    if kalman and hz > 0.0:
        tau, e, s, tau_m, xk = predictor_law(p, m, sp, t, dt, q, qd, q_d, qd_d, qdd_d, xk, ub)
        return (tau, e, s, integral, (tau[0] - tau_m[0], tau[1] - tau_m[1], tau[2] - tau_m[2]),
                ks, tau_m, est, xk)
    e2, e3, e4 = q_d[0] - q[0], q_d[1] - q[1], q_d[2] - q[2]
    ed2, ed3, ed4 = qd_d[0] - qd[0], qd_d[1] - qd[1], qd_d[2] - qd[2]
    l2, l3, l4 = p[P_LAM], p[P_LAM + 1], p[P_LAM + 2]
    s2, s3, s4 = ed2 + l2 * e2, ed3 + l3 * e3, ed4 + l4 * e4
    tt = terms(m, q[0], q[1], q[2])
    tm2, tm3, tm4 = inverse_of(m, tt, p[P_KD], p[P_KC], p[P_KG], p[P_KB], qd[0], qd[1], qd[2],
                               qd_d[0] + l2 * e2, qd_d[1] + l3 * e3, qd_d[2] + l4 * e4,
                               qdd_d[0] + l2 * ed2, qdd_d[1] + l3 * ed3, qdd_d[2] + l4 * ed4)
    k = p[P_KSOIL]
    tl2 = tl3 = tl4 = 0.0
    if sp[S_FORM] != SOIL_NONE and k != 0.0:
        tl2, tl3, tl4 = soil_torque(sp, q[0], q[1], q[2], t)
        tm2, tm3, tm4 = tm2 + k * tl2, tm3 + k * tl3, tm4 + k * tl4
    h2 = h3 = h4 = p[P_HALF]
    de2 = de3 = de4 = 1.0
    mg = p[P_MARGIN]
    if p[P_ASMC] != 0.0 and dt > 0.0 and (mg > 0.0 or kalman or p[P_CW] > 0.0):
        kd = p[P_KD]
        de2, de3, de4 = effective_inertia(kd * tt[0], kd * tt[1], kd * tt[2], kd * tt[3],
                                          kd * tt[4], kd * tt[5])
        g2 = g3 = g4 = 0.0
        if kalman:
            g2, g3, g4 = _noise_of_s(p, xk, 0), _noise_of_s(p, xk, 1), _noise_of_s(p, xk, 2)
        # the loop's delay: the step, and the actuator's delay and lag as told
        dl = dt + p[P_ADEL] + p[P_ALAG]
        h2 = _layer(h2, de2, mg, dl, ks[0], p[P_BUDGET], g2)
        h3 = _layer(h3, de3, mg, dl, ks[1], p[P_BUDGET + 1], g3)
        h4 = _layer(h4, de4, mg, dl, ks[2], p[P_BUDGET + 2], g4)
    t2, w2, i2, k2, x2 = _joint(p, 0, h2, s2, tm2, integral[0], ks[0], est[0], dt, adapt, de2)
    t3, w3, i3, k3, x3 = _joint(p, 1, h3, s3, tm3, integral[1], ks[1], est[1], dt, adapt, de3)
    t4, w4, i4, k4, x4 = _joint(p, 2, h4, s4, tm4, integral[2], ks[2], est[2], dt, adapt, de4)
    if kalman:
        # the nominal acceleration under this torque (it acts over the next step), for the
        # next prediction
        y2, y3, y4 = t2, t3, t4
        c2, c3, c4 = inverse_of(m, tt, 0.0, p[P_KC], p[P_KG], p[P_KB], qd[0], qd[1], qd[2],
                                qd[0], qd[1], qd[2], 0.0, 0.0, 0.0)
        kd = p[P_KD]
        a2, a3, a4 = solve_sym3(tt[0], tt[1], tt[2], tt[3], tt[4], tt[5],
                                y2 - c2 - k * tl2, y3 - c3 - k * tl3, y4 - c4 - k * tl4)
        xk = ((xk[0], xk[1], xk[2], xk[3], xk[4], xk[5], xk[6], xk[7], xk[8],
               a2 / kd, a3 / kd, a4 / kd, xk[12], xk[13], xk[14], xk[15], xk[16])
              + (xk[17], xk[18], xk[19], xk[20], xk[21], xk[22], xk[23], xk[24], xk[25],
                 xk[26], xk[27], xk[28], xk[29], xk[30], xk[31], xk[32], xk[33])
              + (y2, y3, y4, xk[E_K], xk[E_KS], xk[E_NS]))
    return ((t2, t3, t4), (e2, e3, e4), (s2, s3, s4), (i2, i3, i4), (w2, w3, w4),
            (k2, k3, k4), (tm2, tm3, tm4), (x2, x3, x4), xk)


# -- the plant: dynamics and RK4 ------------------------------------------------------------------
def dynamics(t, x, u, params):
    """ẋ = f(t, x, u) with x = (θ, θ̇), params = (machine pack, soil pack): the true model
    with the soil torque at time t."""
    m, sp = params
    l2, l3, l4 = soil_torque(sp, x[0], x[1], x[2], t)
    a2, a3, a4 = forward(m, x[0], x[1], x[2], x[3], x[4], x[5], u[0], u[1], u[2], l2, l3, l4)
    return x[3], x[4], x[5], a2, a3, a4


def rk4_step(t, x, u, h, params):
    """One classic Runge-Kutta step of ẋ = dynamics(t, x, u, params), size h, u held
    (unrolled; another ẋ = f: :func:`rebind` with ``{'dynamics': f}``)."""
    x0, x1, x2, x3, x4, x5 = x
    h2 = 0.5 * h
    a0, a1, a2, a3, a4, a5 = dynamics(t, x, u, params)
    b0, b1, b2, b3, b4, b5 = dynamics(t + h2, (x0 + h2 * a0, x1 + h2 * a1, x2 + h2 * a2,
                                               x3 + h2 * a3, x4 + h2 * a4, x5 + h2 * a5),
                                      u, params)
    c0, c1, c2, c3, c4, c5 = dynamics(t + h2, (x0 + h2 * b0, x1 + h2 * b1, x2 + h2 * b2,
                                               x3 + h2 * b3, x4 + h2 * b4, x5 + h2 * b5),
                                      u, params)
    d0, d1, d2, d3, d4, d5 = dynamics(t + h, (x0 + h * c0, x1 + h * c1, x2 + h * c2,
                                              x3 + h * c3, x4 + h * c4, x5 + h * c5),
                                      u, params)
    h6 = h / 6.0
    return (x0 + h6 * (a0 + 2.0 * (b0 + c0) + d0), x1 + h6 * (a1 + 2.0 * (b1 + c1) + d1),
            x2 + h6 * (a2 + 2.0 * (b2 + c2) + d2), x3 + h6 * (a3 + 2.0 * (b3 + c3) + d3),
            x4 + h6 * (a4 + 2.0 * (b4 + c4) + d4), x5 + h6 * (a5 + 2.0 * (b5 + c5) + d5))


def plant_period(params, t, period, substeps, x, u):
    """The plant over one control period from time ``t`` under the torque u held (ZOH):
    ``substeps`` RK4 steps of period / substeps."""
    h = period / substeps
    for i in range(substeps):
        x = rk4_step(t + i * h, x, u, h, params)
    return x


def actuator_hold(m, sp, x, t, lim2, lim3, lim4):
    """The torque that holds the arm at rest at pose x and time t, G + τ_L of the model
    (within the limits): what acts before the first command has crossed the actuator's
    delay, while a hydraulic machine's closed valves lock the arm (:func:`machine_period`)."""
    g = terms(m, x[0], x[1], x[2])
    l2, l3, l4 = soil_torque(sp, x[0], x[1], x[2], t)
    return (min(lim2, max(-lim2, g[9] + l2)), min(lim3, max(-lim3, g[10] + l3)),
            min(lim4, max(-lim4, g[11] + l4)))


def machine_period(params, ap, abuf, k, lock, t, period, substeps, x, u, y):
    """Plant step ``k`` behind the actuator ``ap`` from time ``t``: (the state at its end, the
    torque that acted over it) under the command ``u``, ``y`` the torque acting over the
    step before. While the machine's first commands are still in its delay (``lock``, steps
    k < nd since the queue was filled at rest) its valves are closed: the oil in the
    cylinders holds the arm where it is, at rest, and the torque that holds it there acts
    (:func:`actuator_hold` at the step's end, where the first command's lag begins)."""
    eff = actuator_step(ap, abuf, k, u, y)
    if lock and ap[A_ON] != 0.0 and k < ap[A_ND]:
        eff = actuator_hold(params[0], params[1], x, t + period, ap[A_TLIM], ap[A_TLIM + 1],
                            ap[A_TLIM + 2])
        return (x[0], x[1], x[2], 0.0, 0.0, 0.0), eff
    return plant_period(params, t, period, substeps, x, eff), eff


def finite6(x):
    """All six values finite."""
    return (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])
            and math.isfinite(x[3]) and math.isfinite(x[4]) and math.isfinite(x[5]))


# -- a whole run (the batch's scenario; the same order as excavator offline) --------------------


def run_closed_loop(p, mn, sn, mp, spp, ap, x0, ref, noise, noisy, h_ns, substeps, max_rate,
                    a1, a2, a3, a4, k_rms, k_max, abuf, ubuf, out, rec):
    """One closed-loop run, state k = 0 .. n−1 answered (n = len(ref)) and the plant stepped
    n − 1 times, in the order of ``excavator offline``.

    ``p`` law pack, ``mn``/``sn`` the controller's machine and soil packs, ``mp``/``spp`` the
    plant's, ``ap`` its actuator's (:func:`actuator_pack`; ``abuf`` its queue, >= 3 nd
    floats; ``ubuf`` the law's, >= 3 :func:`predictor_steps` floats), ``x0`` the initial
    (θ, θ̇), ``ref`` (n, 11) per state θd, θ̇d, θ̈d and the
    reference tip (x, z), ``noise`` (n, 6) added to the measured θ, θ̇ where ``noisy``
    (else unused, e.g. an empty (0, 6) array). Metrics of the true state into ``out``
    (:data:`R_LEN`): the accumulators
    of the tip error |K(θ) − K(θd)| (max; max for k >= ``k_max``; Σ² for k >= ``k_rms``),
    of the joint errors (Σ² for k >= ``k_rms``, max), Σ|Δτ|, max |τ|, the final Ks;
    ``R_DIVERGED`` = 1 where the plant stopped (non-finite torque or state, a joint rate
    above ``max_rate``) after the state at ``R_DIV_AT`` s. ``rec`` (n, :data:`H_LEN`) or
    an empty array: every state, measured θ and θ̇, τ, s, Ks, ∫s, switching, τm, effort (the
    torque acting over the period that ended).
    Returns the number of states answered. Sequences and arrays alike (``len``, ``[k]``):
    the interpreted run may pass lists of floats.
    """
    n = len(ref)
    has_noise = noisy and len(noise) >= n
    do_rec = len(rec) > 0
    period = h_ns / NS_PER_S
    x = (x0[0], x0[1], x0[2], x0[3], x0[4], x0[5])
    params = (mp, spp)
    integral = (0.0, 0.0, 0.0)
    ks = (p[P_KSI], p[P_KSI + 1], p[P_KSI + 2])
    est = (0.0, 0.0, 0.0)
    xk = estimator_init(p)
    prev = (0.0, 0.0, 0.0)
    eff = prev
    if ap[A_ON] != 0.0:
        eff = actuator_hold(mp, spp, x, 0.0, ap[A_TLIM], ap[A_TLIM + 1], ap[A_TLIM + 2])
        actuator_fill(ap, abuf, eff[0], eff[1], eff[2])
    for i in range(R_LEN):
        out[i] = 0.0
    for k in range(n):
        t = (k * h_ns) / NS_PER_S
        dt = 0.0 if k == 0 else period
        q = (x[0], x[1], x[2])
        qd = (x[3], x[4], x[5])
        if has_noise:
            nk = noise[k]
            q = (x[0] + nk[0], x[1] + nk[1], x[2] + nk[2])
            qd = (x[3] + nk[3], x[4] + nk[4], x[5] + nk[5])
        r = ref[k]
        tau, e, s, integral, sw, ks, tau_m, est, xk = law_step(
            p, mn, sn, t, dt, q, qd, (r[0], r[1], r[2]), (r[3], r[4], r[5]),
            (r[6], r[7], r[8]), integral, ks, est, xk, True, ubuf)
        # metrics of the true state
        kx, kz = tip(a1, a2, a3, a4, x[0], x[1], x[2])
        dx = kx - r[9]
        dz = kz - r[10]
        te = sqrt(dx * dx + dz * dz)
        if te > out[R_TIP_MAX]:
            out[R_TIP_MAX] = te
        if k >= k_max and te > out[R_TIP_MAX_LATE]:
            out[R_TIP_MAX_LATE] = te
        if k >= k_rms:
            out[R_TIP_SQ_LATE] += te * te
        for j in range(3):
            ej = r[j] - x[j]
            if abs(ej) > out[R_E_MAX + j]:
                out[R_E_MAX + j] = abs(ej)
            if k >= k_rms:
                out[R_E_SQ + j] += ej * ej
            if k > 0:
                out[R_TV + j] += abs(tau[j] - prev[j])
            if abs(tau[j]) > out[R_PEAK + j]:
                out[R_PEAK + j] = abs(tau[j])
            out[R_KS + j] = ks[j]
        if do_rec:
            for j in range(3):
                rec[k, H_Q + j] = q[j]
                rec[k, H_QD + j] = qd[j]
                rec[k, H_TAU + j] = tau[j]
                rec[k, H_S + j] = s[j]
                rec[k, H_KS + j] = ks[j]
                rec[k, H_INT + j] = integral[j]
                rec[k, H_SW + j] = sw[j]
                rec[k, H_TM + j] = tau_m[j]
                rec[k, H_EFF + j] = eff[j]
        prev = tau
        if k == n - 1:
            return n
        ok = math.isfinite(tau[0]) and math.isfinite(tau[1]) and math.isfinite(tau[2])
        if ok:
            x, eff = machine_period(params, ap, abuf, k, True, t, period, substeps, x, tau,
                                    eff)
            ok = finite6(x) and max(abs(x[3]), abs(x[4]), abs(x[5])) <= max_rate
        if not ok:
            out[R_DIVERGED] = 1.0
            out[R_DIV_AT] = t
            return k + 1
    return n


# -- other evaluators -----------------------------------------------------------------------------
#: the functions :func:`numba_kernel` compiles (callees before callers)
COMPILED = ('terms', 'coriolis_times', 'coriolis_matrix', 'solve_sym3', 'effective_inertia',
            'inverse_of', 'forward', 'tip', 'tip_jacobian', 'soil_polynomial', 'soil_force',
            'tip_force', 'paper_soil', 'jacobian_soil', 'soil_torque_of_force', 'soil_torque',
            'sign', 'estimator_init', 'estimator_restart', '_kf_joint', '_joint', '_layer',
            '_noise_of_s', 'predictor_steps', '_clip', 'predictor_law', 'law_step',
            'dynamics', 'rk4_step', 'plant_period',
            'actuator_fill', 'actuator_joint', 'actuator_step', 'actuator_hold',
            'machine_period', 'finite6', 'run_closed_loop')
#: the branch-free functions :func:`vectorised` evaluates on arrays
VECTORISED = ('terms', 'coriolis_times', 'coriolis_matrix', 'inverse_of', 'tip',
              'tip_jacobian', 'soil_polynomial', 'tip_force', 'paper_soil', 'jacobian_soil',
              'soil_torque_of_force', 'energy')


def rebind(names, bindings: dict, wrap=None) -> types.SimpleNamespace:
    """The functions ``names`` of this module as new function objects of the *same code*,
    their globals this module's with ``bindings`` on top; ``wrap`` (e.g. ``numba.njit``)
    is applied to each, and each sees the others' wrapped versions."""
    g = dict(globals())
    g.update(bindings)
    ns = types.SimpleNamespace()
    for name in names:
        f = globals()[name]
        clone = types.FunctionType(f.__code__, g, name, f.__defaults__, f.__closure__)
        clone.__qualname__ = f.__qualname__
        clone.__doc__ = f.__doc__
        clone.__module__ = f.__module__
        g[name] = wrap(clone) if wrap is not None else clone
        setattr(ns, name, g[name])
    return ns


_VECTORISED: types.SimpleNamespace | None = None


def vectorised() -> types.SimpleNamespace:
    """:data:`VECTORISED` with numpy's ``cos``/``sin``: the same expressions elementwise on
    arrays (every state of a recording at once)."""
    global _VECTORISED
    if _VECTORISED is None:
        import numpy as np
        _VECTORISED = rebind(VECTORISED, dict(cos=np.cos, sin=np.sin, sqrt=np.sqrt))
    return _VECTORISED
