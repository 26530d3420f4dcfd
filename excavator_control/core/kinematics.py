"""Planar kinematics of boom, stick and bucket in the frame O1x1z1 (z up).

Joint O2 (boom pivot) is at (a1, 0); the bucket tip K is at distance a4 from O4
along the bucket's x axis, whose attitude is φ = θ2 + θ3 + θ4.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

from . import kernel as K
from .params import MachineParams


class UnreachableError(ValueError):
    """A tip point cannot be reached; the message names the point and the reachable range."""


def kernel_for(xp: Any) -> Any:
    """The kernel's functions for floats (``xp=math``) or elementwise on arrays (numpy)."""
    return K if xp is math else K.vectorised()


def joint_positions(p: MachineParams, q: Sequence[float], xp: Any = math
                    ) -> list[tuple[float, float]]:
    """Positions of O2, O3, O4 and the tip K (``xp=numpy``: of arrays of angles at once;
    K is :func:`kernel.tip`'s)."""
    q2, q3, q4 = q
    o2 = (p.a1, 0.0)
    o3 = (o2[0] + p.a2 * xp.cos(q2), p.a2 * xp.sin(q2))
    o4 = (o3[0] + p.a3 * xp.cos(q2 + q3), o3[1] + p.a3 * xp.sin(q2 + q3))
    return [o2, o3, o4, tip(p, q, xp)]


def tip(p: MachineParams, q: Sequence[float], xp: Any = math) -> tuple[float, float]:
    """Bucket tip K = (x1, z1) (:func:`kernel.tip`)."""
    return kernel_for(xp).tip(p.a1, p.a2, p.a3, p.a4, q[0], q[1], q[2])


Row3 = tuple[float, float, float]


def tip_jacobian(p: MachineParams, q: Sequence[float], xp: Any = math) -> tuple[Row3, Row3]:
    """∂(x1, z1)/∂(θ2, θ3, θ4) of the tip K (rows x, z; :func:`kernel.tip_jacobian`)."""
    j = kernel_for(xp).tip_jacobian(p.a2, p.a3, p.a4, q[0], q[1], q[2])
    return (j[0], j[1], j[2]), (j[3], j[4], j[5])


def attitude(slope: float, theta_b: float, theta_dg: float) -> float:
    """Bucket attitude φ = arctan(k) + θb + θdg - π  (Eq. 2)."""
    return math.atan(slope) + theta_b + theta_dg - math.pi


def reach_range(p: MachineParams) -> tuple[float, float]:
    """Range of distances |O2 O4| the boom and stick can span."""
    return abs(p.a2 - p.a3), p.a2 + p.a3


def inverse(p: MachineParams, x: float, z: float, phi: float) -> tuple[float, float, float]:
    """Joint angles that put the tip at (x, z) with attitude φ: Eq. (3a)-(3e).

    θ3 = -arccos(...) (the branch of the paper), α = atan2 (Eq. 3b's arctan on
    its quadrant), θ2 = α + β, θ4 = φ - θ2 - θ3. Raises :class:`UnreachableError`.
    """
    wx = x - p.a1 - p.a4 * math.cos(phi)
    wz = z - p.a4 * math.sin(phi)
    r2 = wx * wx + wz * wz
    r = math.sqrt(r2)
    lo, hi = reach_range(p)
    c3 = (r2 - p.a2 * p.a2 - p.a3 * p.a3) / (2.0 * p.a2 * p.a3)
    if not (-1.0 <= c3 <= 1.0) or r == 0.0 or not math.isfinite(c3):
        raise UnreachableError(
            f'tip point ({x:.6g}, {z:.6g}) m with attitude φ = {phi:.6g} rad is out of reach: '
            f'its wrist O4 would be {r:.6g} m from the boom pivot, reachable range is '
            f'[{lo:.6g}, {hi:.6g}] m')
    q3 = -math.acos(c3)
    alpha = math.atan2(wz, wx)
    cb = (r2 + p.a2 * p.a2 - p.a3 * p.a3) / (2.0 * p.a2 * r)
    beta = math.acos(min(1.0, max(-1.0, cb)))
    q2 = alpha + beta
    q4 = phi - q2 - q3
    return q2, q3, q4


def inverse_rates(p: MachineParams, q: Sequence[float], v: Sequence[float],
                  acc: Sequence[float]) -> tuple[tuple[float, float, float],
                                                 tuple[float, float, float]]:
    """Joint rates and accelerations for tip velocity v and acceleration acc at constant φ.

    With φ fixed, the wrist O4 moves like the tip, so (θ̇2, θ̇3) solve the 2×2
    boom-stick Jacobian and θ̇4 = -θ̇2 - θ̇3; likewise for accelerations.
    """
    q2, q3, _ = q
    s2, c2 = math.sin(q2), math.cos(q2)
    s23, c23 = math.sin(q2 + q3), math.cos(q2 + q3)
    # wrist Jacobian [[-a2 s2 - a3 s23, -a3 s23], [a2 c2 + a3 c23, a3 c23]]
    j11, j12 = -p.a2 * s2 - p.a3 * s23, -p.a3 * s23
    j21, j22 = p.a2 * c2 + p.a3 * c23, p.a3 * c23
    det = j11 * j22 - j12 * j21
    if abs(det) < 1e-12:
        raise UnreachableError(f'singular pose {tuple(q)}: boom and stick are aligned')
    w2 = (j22 * v[0] - j12 * v[1]) / det
    w3 = (-j21 * v[0] + j11 * v[1]) / det
    w23 = w2 + w3
    # J̇ w terms
    jd_x = -p.a2 * c2 * w2 * w2 - p.a3 * c23 * w23 * w23
    jd_z = -p.a2 * s2 * w2 * w2 - p.a3 * s23 * w23 * w23
    bx, bz = acc[0] - jd_x, acc[1] - jd_z
    a2_ = (j22 * bx - j12 * bz) / det
    a3_ = (-j21 * bx + j11 * bz) / det
    return (w2, w3, -w23), (a2_, a3_, -(a2_ + a3_))
