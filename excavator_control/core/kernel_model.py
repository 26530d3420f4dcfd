"""The arm's model in the kernel (:mod:`excavator_control.core.kernel`, which re-exports it):
the machine pack, D, C, G, B of Eq. (1), the 3x3 solve, the inverse and forward dynamics and
the energy, as plain functions over floats (compiled, interpreted and vectorised alike)."""
from __future__ import annotations

from math import cos, sin

from .kernel_slots import (M_A2, M_A23, M_A24, M_A2R3, M_A3, M_A34, M_AL2,
                           M_AL3, M_AL4, M_B2, M_B3, M_B4, M_D11C, M_D12C_D33, M_D22C, M_D33,
                           M_G, M_GBO_R2, M_GBU_A2, M_GBU_A3, M_GBU_R4, M_GST_A2, M_GST_R3,
                           M_MBO, M_MBU, M_MST, M_R2, M_R3, M_R4)


# -- machine pack -------------------------------------------------------------------------------
def machine_pack(p) -> tuple:
    """The constants of D, C, G, B for machine parameters ``p`` (any object with the fields
    of :class:`~excavator_control.core.params.MachineParams`)."""
    mbo, mst, mbu = p.m_boom, p.m_stick, p.m_bucket
    a2, a3, r2, r3, r4 = p.a2, p.a3, p.r2, p.r3, p.r4
    d33 = p.i_bucket + mbu * r4 * r4
    d22c = d33 + p.i_stick + mst * r3 * r3 + mbu * a3 * a3
    d11c = d22c + p.i_boom + mbo * r2 * r2 + mst * a2 * a2 + mbu * a2 * a2
    d12c = d33 + p.i_stick + mst * r3 * r3 + mbu * a3 * a3
    g_bu, g_st, g_bo = mbu * p.g, mst * p.g, mbo * p.g
    return (float(d33), float(d22c), float(d11c), float(d12c - d33),
            float(mbu * a3 * r4), float(mbu * a2 * r4), float(mbu * a2 * a3),
            float(mst * a2 * r3),
            float(g_bu * a2), float(g_st * a2), float(g_bu * a3), float(g_bu * r4),
            float(g_st * r3), float(g_bo * r2),
            float(p.alpha2), float(p.alpha3), float(p.alpha4),
            float(p.b_boom), float(p.b_stick), float(p.b_bucket),
            float(p.a1), float(a2), float(a3), float(p.a4), float(r2), float(r3), float(r4),
            float(p.g), float(mbo), float(mst), float(mbu))


# -- model: D, C, G, B and the 3x3 solve ----------------------------------------------------------
def terms(m, q2, q3, q4):
    """D(θ) entries, the Coriolis coefficients and G(θ):
    ``(d11, d12, d13, d22, d23, d33, h, pp, q4c, g2, g3, g4)``; each sine and cosine once."""
    x3a = q3 + m[M_AL3]
    x4a = q4 + m[M_AL4]
    x34a = q3 + x4a
    c3 = cos(q3)
    s3 = sin(q3)
    c3a = cos(x3a)
    s3a = sin(x3a)
    c4a = cos(x4a)
    s4a = sin(x4a)
    c34a = cos(x34a)
    s34a = sin(x34a)
    a34 = m[M_A34]
    a24 = m[M_A24]
    a23 = m[M_A23]
    a2r3 = m[M_A2R3]
    d33 = m[M_D33]
    d22 = m[M_D22C] + 2.0 * a34 * c4a
    d11 = (m[M_D11C] + 2.0 * a34 * c4a + 2.0 * a2r3 * c3a + 2.0 * a23 * c3
           + 2.0 * a24 * c34a)
    d23 = d33 + a34 * c4a
    d13 = d23 + a24 * c34a
    # D12 = D13 + Ist + Mst(r3² + a2 r3 c3a) + Mbu(a3² + a2 a3 c3 + a3 r4 c4a)
    d12 = d13 + m[M_D12C_D33] + a2r3 * c3a + a23 * c3 + a34 * c4a
    h = a2r3 * s3a + a23 * s3 + a24 * s34a
    pp = a24 * s34a + a34 * s4a
    q4c = a34 * s4a
    q23 = q2 + q3
    c2 = cos(q2)
    c23 = cos(q23)
    g4 = m[M_GBU_R4] * cos(q23 + x4a)
    g3 = m[M_GBU_A3] * c23 + g4 + m[M_GST_R3] * cos(q2 + x3a)
    g2 = m[M_GBU_A2] * c2 + m[M_GST_A2] * c2 + g3 + m[M_GBO_R2] * cos(q2 + m[M_AL2])
    return d11, d12, d13, d22, d23, d33, h, pp, q4c, g2, g3, g4


def coriolis_times(h, pp, q4c, v2, v3, v4, w2, w3, w4):
    """C(θ, v) w, C as printed (Christoffel form: Ḋ − 2C is skew-symmetric) from the
    :func:`terms` coefficients h, pp, q4c (its zero entry C33 is left out of the sum)."""
    v23 = v2 + v3
    v234 = v23 + v4
    return ((-h * v3 - pp * v4) * w2 + (-h * v23 - pp * v4) * w3 + (-pp * v234) * w4,
            (h * v2 - q4c * v4) * w2 + (-q4c * v4) * w3 + (-q4c * v234) * w4,
            (pp * v2 + q4c * v3) * w2 + (q4c * v23) * w3)


def coriolis_matrix(h, pp, q4c, v2, v3, v4):
    """C(θ, v) row by row: :func:`coriolis_times` of the unit vectors (its columns)."""
    c11, c21, c31 = coriolis_times(h, pp, q4c, v2, v3, v4, 1.0, 0.0, 0.0)
    c12, c22, c32 = coriolis_times(h, pp, q4c, v2, v3, v4, 0.0, 1.0, 0.0)
    c13, c23, _ = coriolis_times(h, pp, q4c, v2, v3, v4, 0.0, 0.0, 1.0)
    return c11, c12, c13, c21, c22, c23, c31, c32, 0.0


def solve_sym3(d11, d12, d13, d22, d23, d33, r1, r2, r3):
    """Solve the symmetric 3×3 system D x = r by cofactors (D positive definite)."""
    c11 = d22 * d33 - d23 * d23
    c12 = d13 * d23 - d12 * d33
    c13 = d12 * d23 - d13 * d22
    c22 = d11 * d33 - d13 * d13
    c23 = d12 * d13 - d11 * d23
    c33 = d11 * d22 - d12 * d12
    det = d11 * c11 + d12 * c12 + d13 * c13
    inv = 1.0 / det
    return ((c11 * r1 + c12 * r2 + c13 * r3) * inv,
            (c12 * r1 + c22 * r2 + c23 * r3) * inv,
            (c13 * r1 + c23 * r2 + c33 * r3) * inv)


def effective_inertia(d11, d12, d13, d22, d23, d33):
    """1 / (D⁻¹)_jj: the inertia joint j sees with the other joints free."""
    c11 = d22 * d33 - d23 * d23
    c22 = d11 * d33 - d13 * d13
    c33 = d11 * d22 - d12 * d12
    det = d11 * c11 + d12 * (d13 * d23 - d12 * d33) + d13 * (d12 * d23 - d13 * d22)
    return det / c11, det / c22, det / c33


def inverse_of(m, tt, kd, kc, kg, kb, v2, v3, v4, w2, w3, w4, a2, a3, a4):
    """kd·D a + kc·C(θ, v) w + kg·G + kb·B(v) from the :func:`terms` ``tt`` of θ
    (kd = kc = kg = kb = 1: the model's own inverse dynamics, τ_L not included)."""
    d11, d12, d13, d22, d23, d33, h, pp, q4c, g2, g3, g4 = tt
    cw2, cw3, cw4 = coriolis_times(h, pp, q4c, v2, v3, v4, w2, w3, w4)
    return (kd * (d11 * a2 + d12 * a3 + d13 * a4) + kc * cw2 + kg * g2 + kb * (m[M_B2] * v2),
            kd * (d12 * a2 + d22 * a3 + d23 * a4) + kc * cw3 + kg * g3 + kb * (m[M_B3] * v3),
            kd * (d13 * a2 + d23 * a3 + d33 * a4) + kc * cw4 + kg * g4 + kb * (m[M_B4] * v4))


def forward(m, q2, q3, q4, v2, v3, v4, u2, u3, u4, l2, l3, l4):
    """θ̈ = D⁻¹ (τ − τ_L − C θ̇ − G − B) for torque u and load torque l."""
    d11, d12, d13, d22, d23, d33, h, pp, q4c, g2, g3, g4 = terms(m, q2, q3, q4)
    cv2, cv3, cv4 = coriolis_times(h, pp, q4c, v2, v3, v4, v2, v3, v4)
    r2 = u2 - l2 - cv2 - g2 - m[M_B2] * v2
    r3 = u3 - l3 - cv3 - g3 - m[M_B3] * v3
    r4 = u4 - l4 - cv4 - g4 - m[M_B4] * v4
    return solve_sym3(d11, d12, d13, d22, d23, d33, r2, r3, r4)


def energy(m, q2, q3, q4, v2, v3, v4):
    """(kinetic, potential) energy; potential is zero at the boom pivot height."""
    d11, d12, d13, d22, d23, d33 = terms(m, q2, q3, q4)[:6]
    kin = 0.5 * (d11 * v2 * v2 + d22 * v3 * v3 + d33 * v4 * v4
                 + 2.0 * (d12 * v2 * v3 + d13 * v2 * v4 + d23 * v3 * v4))
    z_bo = m[M_R2] * sin(q2 + m[M_AL2])
    z_st = m[M_A2] * sin(q2) + m[M_R3] * sin(q2 + q3 + m[M_AL3])
    z_bu = m[M_A2] * sin(q2) + m[M_A3] * sin(q2 + q3) + m[M_R4] * sin(q2 + q3 + q4 + m[M_AL4])
    pot = m[M_G] * (m[M_MBO] * z_bo + m[M_MST] * z_st + m[M_MBU] * z_bu)
    return kin, pot
