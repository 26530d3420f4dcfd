"""The kernel's tip kinematics and soil load (:mod:`excavator_control.core.kernel`, which
re-exports them): plain functions over floats and packs, run interpreted, on numpy arrays and
compiled like the rest of the kernel."""
from __future__ import annotations

import math
from math import cos, sin

from .kernel_slots import (S_A2, S_A3, S_A4, S_C0, S_CD, S_CTB, S_DG, S_FORM, S_FXN, S_FXT,
                           S_FZN, S_FZT, S_NC, S_SCALE, S_SD, S_STB, S_T0, S_T1, SOIL_FORMS,
                           SOIL_NONE, SOIL_PAPER)


# -- kinematics of the tip ------------------------------------------------------------------------
def tip(a1, a2, a3, a4, q2, q3, q4):
    """Bucket tip K = (x1, z1): O2 = (a1, 0), then the boom, stick and bucket."""
    q23 = q2 + q3
    phi = q23 + q4
    return (a1 + a2 * cos(q2) + a3 * cos(q23) + a4 * cos(phi),
            a2 * sin(q2) + a3 * sin(q23) + a4 * sin(phi))


def tip_jacobian(a2, a3, a4, q2, q3, q4):
    """∂(x1, z1)/∂(θ2, θ3, θ4) of the tip: ``(jx2, jx3, jx4, jz2, jz3, jz4)``."""
    q23 = q2 + q3
    q234 = q23 + q4
    j4x, j4z = -a4 * sin(q234), a4 * cos(q234)
    j3x, j3z = j4x - a3 * sin(q23), j4z + a3 * cos(q23)
    j2x, j2z = j3x - a2 * sin(q2), j3z + a2 * cos(q2)
    return j2x, j3x, j4x, j2z, j3z, j4z


# -- soil load ------------------------------------------------------------------------------------
def soil_pack(machine, soil, task, scale: float = 1.0, form: str | None = None) -> tuple:
    """F(t) and the geometry of τ_L for a soil description (``form`` overrides its form):
    Ft = F cos δ against the tip motion along the task line, Fn = F sin δ along the
    surface normal, out of the soil; F in N (the coefficients are in kN) times ``scale``."""
    dx, dz = task.end_x - task.start_x, task.end_z - task.start_z
    n = math.hypot(dx, dz)
    psi = math.atan(task.slope)
    coeffs = tuple(1000.0 * c for c in soil.coeffs_kn)
    return (SOIL_FORMS[soil.form if form is None else form], float(scale),
            float(soil.start_time), float(soil.start_time + soil.duration),
            math.cos(soil.delta), math.sin(soil.delta),
            -(dx / n), -(dz / n), -math.sin(psi), math.cos(psi),
            float(task.theta_dg), math.sin(task.theta_b), math.cos(task.theta_b),
            float(machine.a2), float(machine.a3), float(machine.a4),
            float(len(coeffs))) + coeffs


#: a soil pack of the form 'none' (no soil load)
NO_SOIL = (SOIL_NONE,) + (0.0,) * (S_C0 - 1)


def soil_polynomial(sp, tau):
    """The polynomial of F at ``tau`` = t − start (N, without the scale)."""
    acc = 0.0
    for i in range(int(sp[S_NC])):
        acc = acc * tau + sp[S_C0 + i]
    return acc


def soil_force(sp, t):
    """F(t) in N (times the pack's scale); zero outside the dig."""
    if t < sp[S_T0] or t > sp[S_T1]:
        return 0.0
    return sp[S_SCALE] * soil_polynomial(sp, t - sp[S_T0])


def tip_force(sp, ft, fn):
    """The soil force on the bucket tip in (x1, z1) from its components Ft, Fn."""
    return ft * sp[S_FXT] + fn * sp[S_FXN], ft * sp[S_FZT] + fn * sp[S_FZN]


def paper_soil(a2, a3, a4, dg, stb, ctb, q2, q3, ft, fn):
    """τ_L of Eq. (1) as printed: each joint sees the force with its own link's lever arm,
    at angles θ2 − θdg, θ23 − θdg and θb (sin θb, cos θb given)."""
    a = q2 - dg
    b = q2 + q3 - dg
    return (a2 * (ft * sin(a) + fn * cos(a)),
            a3 * (ft * sin(b) + fn * cos(b)),
            -a4 * (ft * stb + fn * ctb))


def jacobian_soil(a2, a3, a4, q2, q3, q4, fx, fz):
    """τ_L = −Jᵀ f for a force f = (fx, fz) on the tip."""
    jx2, jx3, jx4, jz2, jz3, jz4 = tip_jacobian(a2, a3, a4, q2, q3, q4)
    return -(jx2 * fx + jz2 * fz), -(jx3 * fx + jz3 * fz), -(jx4 * fx + jz4 * fz)


def soil_torque_of_force(sp, q2, q3, q4, ft, fn):
    """τ_L of force components Ft, Fn in the pack's form (paper or jacobian)."""
    if sp[S_FORM] == SOIL_PAPER:
        return paper_soil(sp[S_A2], sp[S_A3], sp[S_A4], sp[S_DG], sp[S_STB], sp[S_CTB],
                          q2, q3, ft, fn)
    fx, fz = tip_force(sp, ft, fn)
    return jacobian_soil(sp[S_A2], sp[S_A3], sp[S_A4], q2, q3, q4, fx, fz)


def soil_torque(sp, q2, q3, q4, t):
    """τ_L(θ, t) in the pack's form; zero for 'none' and outside the dig."""
    if sp[S_FORM] == SOIL_NONE or t < sp[S_T0] or t > sp[S_T1]:
        return 0.0, 0.0, 0.0
    f = sp[S_SCALE] * soil_polynomial(sp, t - sp[S_T0])
    return soil_torque_of_force(sp, q2, q3, q4, f * sp[S_CD], f * sp[S_SD])
