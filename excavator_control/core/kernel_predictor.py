"""The law on a machine whose actuator the controller is told of (:mod:`kernel`, which
re-exports it): a Smith predictor through the commands in flight, a disturbance observer and
a computed-torque PD, written once for the nodes, ``excavator offline`` and the compiled batch.
The reasoning and its measurements: docs/IMPROVED_ASMC.md, "On a machine with an actuator"."""
from __future__ import annotations

from math import exp, floor

from .kernel_model import inverse_of, solve_sym3, terms
from .kernel_slots import (E_CNT, E_D, E_K, E_KS, E_NS, E_Y, P_ADEL, P_ALAG, P_KB, P_KC, P_KD,
                           P_KFDT, P_KG, P_KSOIL, P_LAM, P_PW, P_TLIM, S_FORM, SOIL_NONE)
from .kernel_soil import soil_torque

#: the predictor law's damping ratio (of its PD in acceleration, ω² e + 2 ζ ω ė)
PREDICTOR_DAMPING = 0.7
#: the soil scale's estimate (the normalised gradient of the torque the model misses on the
#: soil's torque): its rate [1/s] while the soil torque is far above the floor [N m], its
#: bounds (0 and the maximum, × nominal), and the plan time [s] before which it is not
#: adapted (the start's transient, while the first commands are in flight, is not soil)
SOIL_RATE = 3.0
SOIL_FLOOR = 1000.0
SOIL_SCALE_MAX = 4.0
SOIL_START = 0.5
#: the steps since the (re)start counted up to this (beyond any queue: a realtime loop's nd
#: varies with its step's design period, and the commands from before the restart are gone)
NS_MAX = 1e6


def predictor_steps(p, dt):
    """The commands in flight: the told delay in whole steps of the filter's design period
    (of ``dt`` without a design), the half step rounded up, as the plant's queue holds it."""
    h = p[P_KFDT] if p[P_KFDT] > 0.0 else dt
    return int(floor(p[P_ADEL] / h + 0.5)) if h > 0.0 else 0


def _clip(x, lim):
    return x if -lim <= x <= lim else (lim if x > 0.0 else -lim)


def predictor_law(p, m, sp, t, dt, q, qd, q_d, qd_d, qdd_d, xk, ub):
    """One step at the estimate (θ̂, θ̂̇) = (``q``, ``qd``) and d̂ (``xk``), after a period
    ``dt``, with the told delay of nd steps (:func:`predictor_steps`) and lag T::

        ŷ ← u + r (ŷ − u) for each command u in flight (oldest first), r = exp(−dt / T)
        θ̈ = D0(θ̂)⁻¹ (ŷ − C0 θ̂̇ − G0 − B0 − τL0(t')) + d̂,  θ, θ̇ → θp, θ̇p at t + nd dt
        e = θd − θp, ė = θ̇d − θ̇p  (the plan nd dt ahead),  a = ω² e + 2 ζ ω ė − d̂
        τ = τ0(plan nd dt + T ahead) + D0(θp) a   (τ0: D0 θ̈d + C0 θ̇d + G0 + B0 + τL0)

    The queue ``ub`` (≥ 3 nd floats, else nd is cut to it; the position of its oldest command
    ``xk[E_K]``) holds the law's last nd commands; at the (re)start (the filter's first
    sample) it is filled with the nominal hold torque G0 + τL0, as ŷ, and the command is the
    law at the estimate (no prediction: nd is not used, so that every evaluator, whatever
    period its pack was designed for, takes the same first step). Returns
    ``(tau, e, s, tau_m, xk)``: ``s`` = ė + Λ e, ``tau_m`` the feedforward τ0;
    ``xk`` with ŷ of the step that begins (the next prediction's torque) and its nominal
    acceleration."""
    k = xk[E_KS]
    soil = sp[S_FORM] != SOIL_NONE and p[P_KSOIL] != 0.0
    kd = p[P_KD]
    nd = predictor_steps(p, dt)
    if 3 * nd > len(ub):
        nd = len(ub) // 3
    h = dt if dt > 0.0 else (p[P_KFDT] if p[P_KFDT] > 0.0 else 0.0)
    lag = p[P_ALAG]
    r = exp(-h / lag) if lag > 0.0 else 0.0
    tt = terms(m, q[0], q[1], q[2])
    l2 = l3 = l4 = 0.0
    n2 = n3 = n4 = 0.0
    f2 = f3 = f4 = 0.0                  # the soil's shape: its torque at scale 1
    if soil:
        f2, f3, f4 = soil_torque(sp, q[0], q[1], q[2], t)
        n2, n3, n4 = soil_torque(sp, q[0], q[1], q[2], t + nd * h)
        l2, l3, l4 = k * f2, k * f3, k * f4
        n2, n3, n4 = k * n2 - l2, k * n3 - l3, k * n4 - l4
    b2, b3, b4 = inverse_of(m, tt, 0.0, p[P_KC], p[P_KG], p[P_KB], qd[0], qd[1], qd[2],
                            qd[0], qd[1], qd[2], 0.0, 0.0, 0.0)
    b2, b3, b4 = b2 + l2, b3 + l3, b4 + l4
    first = xk[E_CNT] <= 1.0
    if first:
        # the (re)start: the queue full of the nominal hold torque, no prediction yet (the
        # first command is computed at the estimate, and goes into the queue's first place)
        y2, y3, y4 = p[P_KG] * tt[9] + l2, p[P_KG] * tt[10] + l3, p[P_KG] * tt[11] + l4
        for i in range(len(ub) // 3):
            ub[3 * i] = y2
            ub[3 * i + 1] = y3
            ub[3 * i + 2] = y4
        pos = 0
        nd = 0
        ns = 0.0
    else:
        y2, y3, y4 = xk[E_Y], xk[E_Y + 1], xk[E_Y + 2]
        pos = int(xk[E_K]) % nd if nd > 0 else 0
        ns = xk[E_NS]
    # the commands in flight from before the (re)start hold the arm where it is (a machine
    # starting from rest: its closed valves; a resume: HOLD's commands): the oldest nh
    nh = nd - int(ns) if ns < nd else 0
    d2, d3, d4 = xk[E_D], xk[E_D + 1], xk[E_D + 2]
    q2, q3, q4, v2, v3, v4 = q[0], q[1], q[2], qd[0], qd[1], qd[2]
    w2, w3, w4 = y2, y3, y4             # the torque acting over the step that begins
    hh = 0.5 * h * h
    for i in range(nd):
        f = (i + 0.5) / nd
        if i < nh:
            # held: at rest, under the torque that holds it
            y2, y3, y4 = b2 + f * n2, b3 + f * n3, b4 + f * n4
        else:
            j = 3 * ((pos + i) % nd)
            y2 = ub[j] + r * (y2 - ub[j])
            y3 = ub[j + 1] + r * (y3 - ub[j + 1])
            y4 = ub[j + 2] + r * (y4 - ub[j + 2])
        if i == 0:
            w2, w3, w4 = y2, y3, y4
        if i < nh:
            v2 = v3 = v4 = 0.0
            continue
        a2, a3, a4 = solve_sym3(tt[0], tt[1], tt[2], tt[3], tt[4], tt[5], y2 - b2 - f * n2,
                                y3 - b3 - f * n3, y4 - b4 - f * n4)
        a2, a3, a4 = a2 / kd + d2, a3 / kd + d3, a4 / kd + d4
        q2, q3, q4 = q2 + h * v2 + hh * a2, q3 + h * v3 + hh * a3, q4 + h * v4 + hh * a4
        v2, v3, v4 = v2 + h * a2, v3 + h * a3, v4 + h * a4
    c = nd * h
    c2 = 0.5 * c * c
    e2 = q_d[0] + c * qd_d[0] + c2 * qdd_d[0] - q2
    e3 = q_d[1] + c * qd_d[1] + c2 * qdd_d[1] - q3
    e4 = q_d[2] + c * qd_d[2] + c2 * qdd_d[2] - q4
    ed2 = qd_d[0] + c * qdd_d[0] - v2
    ed3 = qd_d[1] + c * qdd_d[1] - v3
    ed4 = qd_d[2] + c * qdd_d[2] - v4
    # the feedforward of the plan where the command's torque has risen through the lag
    cf = c + lag
    cf2 = 0.5 * cf * cf
    fq2, fq3, fq4 = (q_d[0] + cf * qd_d[0] + cf2 * qdd_d[0], q_d[1] + cf * qd_d[1]
                     + cf2 * qdd_d[1], q_d[2] + cf * qd_d[2] + cf2 * qdd_d[2])
    fv2, fv3, fv4 = qd_d[0] + cf * qdd_d[0], qd_d[1] + cf * qdd_d[1], qd_d[2] + cf * qdd_d[2]
    tf = terms(m, fq2, fq3, fq4)
    m2, m3, m4 = inverse_of(m, tf, kd, p[P_KC], p[P_KG], p[P_KB], fv2, fv3, fv4, fv2, fv3, fv4,
                            qdd_d[0], qdd_d[1], qdd_d[2])
    if soil:
        s2, s3, s4 = soil_torque(sp, fq2, fq3, fq4, t + cf)
        m2, m3, m4 = m2 + k * s2, m3 + k * s3, m4 + k * s4
    w = p[P_PW]
    g1, g2 = w * w, 2.0 * PREDICTOR_DAMPING * w
    a2, a3, a4 = g1 * e2 + g2 * ed2 - d2, g1 * e3 + g2 * ed3 - d3, g1 * e4 + g2 * ed4 - d4
    tp = terms(m, q2, q3, q4)
    t2 = _clip(m2 + kd * (tp[0] * a2 + tp[1] * a3 + tp[2] * a4), p[P_TLIM])
    t3 = _clip(m3 + kd * (tp[1] * a2 + tp[3] * a3 + tp[4] * a4), p[P_TLIM + 1])
    t4 = _clip(m4 + kd * (tp[2] * a2 + tp[4] * a3 + tp[5] * a4), p[P_TLIM + 2])
    if first:
        if len(ub) >= 3:
            ub[0] = t2
            ub[1] = t3
            ub[2] = t4
        pos = 1
    elif nd > 0:
        j = 3 * pos
        ub[j] = t2
        ub[j + 1] = t3
        ub[j + 2] = t4
        pos = (pos + 1) % nd
    else:
        w2, w3, w4 = t2 + r * (w2 - t2), t3 + r * (w3 - t3), t4 + r * (w4 - t4)
    if soil and not first and h > 0.0 and t > SOIL_START:
        # the soil's scale: the torque the model misses, D0 d̂, against the soil's shape on
        # the stick and the bucket (the boom's is mostly its own mass and gravity errors:
        # with it the bucket's RMS on 50 + 40 ms is 6.8 mrad, without 2.5)
        m3_ = kd * (tt[1] * d2 + tt[3] * d3 + tt[4] * d4)
        m4_ = kd * (tt[2] * d2 + tt[4] * d3 + tt[5] * d4)
        num = m3_ * f3 + m4_ * f4
        den = f3 * f3 + f4 * f4 + SOIL_FLOOR * SOIL_FLOOR
        k = k - SOIL_RATE * h * num / den
        if k < 0.0:
            k = 0.0
        elif k > SOIL_SCALE_MAX:
            k = SOIL_SCALE_MAX
    # the nominal acceleration under that torque, for the estimator's next prediction
    a2, a3, a4 = solve_sym3(tt[0], tt[1], tt[2], tt[3], tt[4], tt[5], w2 - b2, w3 - b3, w4 - b4)
    xk = ((xk[0], xk[1], xk[2], xk[3], xk[4], xk[5], xk[6], xk[7], xk[8],
           a2 / kd, a3 / kd, a4 / kd, xk[12], xk[13], xk[14], xk[15], xk[16])
          + (xk[17], xk[18], xk[19], xk[20], xk[21], xk[22], xk[23], xk[24], xk[25],
             xk[26], xk[27], xk[28], xk[29], xk[30], xk[31], xk[32], xk[33])
          + (w2, w3, w4, float(pos), k, ns + 1.0 if ns < NS_MAX else ns))
    s = (ed2 + p[P_LAM] * e2, ed3 + p[P_LAM + 1] * e3, ed4 + p[P_LAM + 2] * e4)
    return (t2, t3, t4), (e2, e3, e4), s, (m2, m3, m4), xk
