"""Dynamic model of boom, stick and bucket, paper Eq. (1): D(θ) θ̈ + C(θ, θ̇) θ̇ + G(θ) + B(θ̇) =
τ − τ_L, θ the relative joint angles θ2, θ3, θ4, z up. The expressions are in :mod:`.kernel`
(one source for every path); these classes hold a machine's packed constants and give the
model as 3-tuples and 3×3 tuples.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

from . import kernel as K
from .kinematics import kernel_for as _k
from .params import MachineParams

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]


class ExcavatorModel:
    """D, C, G, B of Eq. (1) for one set of machine parameters.

    ``xp`` of the methods: :mod:`math` for floats, :mod:`numpy` to evaluate the same
    expressions elementwise on arrays (e.g. every state of a recording at once)."""

    __slots__ = ('p', 'm')

    def __init__(self, p: MachineParams) -> None:
        self.p = p
        self.m = K.machine_pack(p)

    def inertia(self, q: Sequence[float], xp: Any = math) -> Mat3:
        """D(θ), symmetric positive definite."""
        d11, d12, d13, d22, d23, d33 = _k(xp).terms(self.m, q[0], q[1], q[2])[:6]
        return ((d11, d12, d13), (d12, d22, d23), (d13, d23, d33))

    def coriolis(self, q: Sequence[float], qd: Sequence[float], xp: Any = math) -> Mat3:
        """C(θ, θ̇) as printed (Christoffel form: Ḋ - 2C is skew-symmetric)."""
        k = _k(xp)
        h, pp, q4c = k.terms(self.m, q[0], q[1], q[2])[6:9]
        c = k.coriolis_matrix(h, pp, q4c, qd[0], qd[1], qd[2])
        return (c[0:3], c[3:6], c[6:9])  # type: ignore[return-value]

    def gravity(self, q: Sequence[float], xp: Any = math) -> Vec3:
        """G(θ) with z up."""
        return _k(xp).terms(self.m, q[0], q[1], q[2])[9:12]  # type: ignore[return-value]

    def friction(self, qd: Sequence[float]) -> Vec3:
        """B(θ̇): viscous friction."""
        m = self.m
        return m[K.M_B2] * qd[0], m[K.M_B3] * qd[1], m[K.M_B4] * qd[2]

    def inverse(self, q: Sequence[float], qd: Sequence[float], w: Sequence[float],
                a: Sequence[float], xp: Any = math) -> Vec3:
        """D(θ) a + C(θ, θ̇) w + G(θ) + B(θ̇)  (τ_L not included)."""
        k = _k(xp)
        return k.inverse_of(self.m, k.terms(self.m, q[0], q[1], q[2]), 1.0, 1.0, 1.0, 1.0,
                            qd[0], qd[1], qd[2], w[0], w[1], w[2], a[0], a[1], a[2])

    def forward(self, q: Sequence[float], qd: Sequence[float], tau: Sequence[float],
                tau_load: Sequence[float]) -> Vec3:
        """θ̈ = D⁻¹ (τ - τ_L - C θ̇ - G - B)."""
        return K.forward(self.m, q[0], q[1], q[2], qd[0], qd[1], qd[2], tau[0], tau[1], tau[2],
                         tau_load[0], tau_load[1], tau_load[2])

    def energy(self, q: Sequence[float], qd: Sequence[float]) -> tuple[float, float]:
        """(kinetic, potential) energy; potential is zero at the boom pivot height."""
        return K.energy(self.m, q[0], q[1], q[2], qd[0], qd[1], qd[2])


solve_sym3 = K.solve_sym3


class NominalModel:
    """The controller's model of Section 5: D0 = kD·D, C0 = kC·C, G0 = kG·G, B0 = kB·B."""

    __slots__ = ('model', 'kd', 'kc', 'kg', 'kb')

    def __init__(self, model: ExcavatorModel, kd: float, kc: float, kg: float,
                 kb: float) -> None:
        self.model, self.kd, self.kc, self.kg, self.kb = model, kd, kc, kg, kb

    def inertia(self, q: Sequence[float]) -> Mat3:
        """D0(θ)."""
        k = self.kd
        return tuple(tuple(k * x for x in row) for row in self.model.inertia(q))  # type: ignore

    def inverse(self, q: Sequence[float], qd: Sequence[float], w: Sequence[float],
                a: Sequence[float], xp: Any = math) -> Vec3:
        """D0 a + C0(θ, θ̇) w + G0 + B0(θ̇)."""
        k, m = _k(xp), self.model.m
        return k.inverse_of(m, k.terms(m, q[0], q[1], q[2]), self.kd, self.kc, self.kg, self.kb,
                            qd[0], qd[1], qd[2], w[0], w[1], w[2], a[0], a[1], a[2])


def model_error(true: ExcavatorModel, nominal: NominalModel, q: Sequence[float],
                qd: Sequence[float], qd_r: Sequence[float], qdd_r: Sequence[float],
                tau_load_true: Sequence[float], tau_load_nominal: Sequence[float],
                xp: Any = math) -> Vec3:
    """E = (D-D0)θ̈r + (C-C0)θ̇r + (G-G0) + (B-B0) + (τ_L-τ_L0)   (paper, after Eq. 4)."""
    t = true.inverse(q, qd, qd_r, qdd_r, xp)
    n = nominal.inverse(q, qd, qd_r, qdd_r, xp)
    return (t[0] - n[0] + tau_load_true[0] - tau_load_nominal[0],
            t[1] - n[1] + tau_load_true[1] - tau_load_nominal[1],
            t[2] - n[2] + tau_load_true[2] - tau_load_nominal[2])
