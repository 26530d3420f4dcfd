"""The reference a sweep's speed is judged against: the paper SMC's closed loop and nothing else.

A ``prange`` over scenarios of the step the sweep runs for ``paper_smc`` (the law: nominal
inverse dynamics along the reference + the nominal soil torque + Kp s + Ki ∫s + Ks sign(s),
clipped; the plant: one RK4 step of the true model with its soil torque), on the package's
model functions compiled by numba the same way (libm trigonometry, no fastmath), with no
sensor noise, no metrics, no records, no actuator, no divergence checks: what the sweep would
cost if it did only the dynamics. Used by ``bench/bench_batch.py --vs-minimal``.
"""
from __future__ import annotations

import numba
import numpy as np
from numba import prange

from excavator_control.core import kernel as K
from excavator_control.sim.compiled import K as CK

_terms, _inverse_of, _soil_torque, _rk4 = CK.terms, CK.inverse_of, CK.soil_torque, CK.rk4_step
_LAM, _KP, _KI, _KS, _TLIM, _ILIM = K.P_LAM, K.P_KP, K.P_KI, K.P_KSI, K.P_TLIM, K.P_ILIM
_KD, _KC, _KG, _KB, _KSOIL = K.P_KD, K.P_KC, K.P_KG, K.P_KB, K.P_KSOIL


@numba.njit(inline='always', error_model='numpy')
def _smc_joint(p, j, s, tm, i):
    """τ_j and ∫s_j of the paper SMC (sign switching, integral and torque clipped)."""
    lim = p[_ILIM + j]
    if not (-lim <= i <= lim):
        i = lim if i > 0.0 else -lim
    sw = p[_KS + j] * (1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0))
    t = tm + p[_KP + j] * s + p[_KI + j] * i + sw
    lim = p[_TLIM + j]
    if not (-lim <= t <= lim):
        t = lim if t > 0.0 else -lim
    return t, i


@numba.njit(parallel=True, error_model='numpy')
def run_minimal(p, mn, sn, mp, sp, x0, ref, h, out):
    """Every scenario i (rows of mp, sp, x0) over the reference table ``ref`` (N, ≥ 9) at the
    step ``h`` [s]; ``out[i]`` the final state (so that nothing is optimised away)."""
    n = ref.shape[0]
    for i in prange(mp.shape[0]):
        x = (x0[i, 0], x0[i, 1], x0[i, 2], x0[i, 3], x0[i, 4], x0[i, 5])
        params = (mp[i], sp[i])
        i2 = i3 = i4 = 0.0
        for k in range(n):
            t = k * h
            r = ref[k]
            e2, e3, e4 = r[0] - x[0], r[1] - x[1], r[2] - x[2]
            d2, d3, d4 = r[3] - x[3], r[4] - x[4], r[5] - x[5]
            s2, s3, s4 = d2 + p[_LAM] * e2, d3 + p[_LAM + 1] * e3, d4 + p[_LAM + 2] * e4
            tt = _terms(mn, x[0], x[1], x[2])
            m2, m3, m4 = _inverse_of(mn, tt, p[_KD], p[_KC], p[_KG], p[_KB], x[3], x[4], x[5],
                                     r[3] + p[_LAM] * e2, r[4] + p[_LAM + 1] * e3,
                                     r[5] + p[_LAM + 2] * e4, r[6] + p[_LAM] * d2,
                                     r[7] + p[_LAM + 1] * d3, r[8] + p[_LAM + 2] * d4)
            l2, l3, l4 = _soil_torque(sn[i], x[0], x[1], x[2], t)
            if k > 0:
                i2, i3, i4 = i2 + s2 * h, i3 + s3 * h, i4 + s4 * h
            t2, i2 = _smc_joint(p, 0, s2, m2 + p[_KSOIL] * l2, i2)
            t3, i3 = _smc_joint(p, 1, s3, m3 + p[_KSOIL] * l3, i3)
            t4, i4 = _smc_joint(p, 2, s4, m4 + p[_KSOIL] * l4, i4)
            if k < n - 1:
                x = _rk4(t, x, (t2, t3, t4), h, params)
        for j in range(6):
            out[i, j] = x[j]


def warm(p, mn, sn, mp, sp, x0, ref, h) -> None:
    """Compile (not cached: a bench's reference) on two scenarios and two steps."""
    run_minimal(p, mn, sn[:2], mp[:2], sp[:2], x0[:2], ref[:2], h, np.zeros((2, 6)))
