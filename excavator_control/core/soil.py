"""Soil load of Section 5: the force F(t), the printed polynomial [kN] on the dig (zero outside;
Ft = F cos δ along the surface against the motion, Fn = F sin δ along its normal out of the
soil), and the load torque τ_L of Eq. (1) in the form ``soil.form``: ``paper`` as printed,
``jacobian`` −J(θ)ᵀ f of the force on the tip, ``none`` 0 (docs/PAPER.md, finding 2). The
expressions are in :mod:`.kernel`; :class:`SoilLoad` holds the packed constants.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from . import kernel as K
from .kinematics import kernel_for
from .params import MachineParams, SoilParams, TaskParams


class SoilLoad:
    """F(t) and τ_L(θ, t) for a soil description and a digging task."""

    __slots__ = ('machine', 'params', 'scale', 'form', 's')

    def __init__(self, machine: MachineParams, soil: SoilParams, task: TaskParams,
                 scale: float = 1.0) -> None:
        self.machine, self.params, self.scale = machine, soil, scale
        self.form = soil.form
        self.s = K.soil_pack(machine, soil, task, scale)

    def force(self, t: float) -> float:
        """F(t) in N (times ``scale``); zero outside the dig."""
        return K.soil_force(self.s, t)

    def components(self, t: float) -> tuple[float, float, float]:
        """(F, Ft, Fn) in N."""
        f = K.soil_force(self.s, t)
        return f, f * self.s[K.S_CD], f * self.s[K.S_SD]

    def tip_force(self, t: float) -> tuple[float, float]:
        """Soil force on the bucket tip in (x1, z1), N."""
        _, ft, fn = self.components(t)
        return self.tip_force_of(ft, fn)

    def tip_force_of(self, ft: Any, fn: Any) -> tuple[Any, Any]:
        """The force on the tip in (x1, z1) of components ``ft``, ``fn`` [N] (floats, or
        arrays: e.g. a recorded soil force), along this load's directions."""
        return K.tip_force(self.s, ft, fn)

    def torque(self, q: Sequence[float], t: float) -> tuple[float, float, float]:
        """τ_L(θ, t) in the selected form."""
        return K.soil_torque(self.s, q[0], q[1], q[2], t)

    def torques_of_force(self, q: np.ndarray, ft: np.ndarray, fn: np.ndarray) -> np.ndarray:
        """τ_L (3, n) of n states ``q`` (3, n) under force components ``ft``, ``fn`` (n,)
        (e.g. a recorded soil force), in this load's form and geometry."""
        n = np.shape(ft)[0]
        if self.form == 'none':
            return np.zeros((3, n))
        q = np.asarray(q, dtype=float)
        tl = K.vectorised().soil_torque_of_force(self.s, q[0], q[1], q[2],
                                                 np.asarray(ft, dtype=float),
                                                 np.asarray(fn, dtype=float))
        return np.array([np.broadcast_to(x, (n,)) for x in tl], dtype=float)

    def torques(self, q: np.ndarray, t: np.ndarray) -> np.ndarray:
        """:meth:`torque` of n states at once: ``q`` (3, n), ``t`` (n,) -> (3, n), the same
        expressions elementwise (the analysis's E of a whole recording)."""
        t = np.asarray(t, dtype=float)
        out = np.zeros((3, len(t)))
        on = (t >= self.s[K.S_T0]) & (t <= self.s[K.S_T1])
        if self.form == 'none' or not on.any():
            return out
        f = self.s[K.S_SCALE] * K.vectorised().soil_polynomial(self.s, t[on] - self.s[K.S_T0])
        qo = np.asarray(q, dtype=float)[:, on]
        out[:, on] = self.torques_of_force(qo, f * self.s[K.S_CD], f * self.s[K.S_SD])
        return out


def paper_torque(p: MachineParams, q: Sequence[float], ft: float, fn: float, theta_dg: float,
                 theta_b: float, xp: Any = math) -> tuple[float, float, float]:
    """τ_L of Eq. (1) as printed (``xp=numpy``: of arrays of states at once)."""
    return kernel_for(xp).paper_soil(p.a2, p.a3, p.a4, theta_dg, math.sin(theta_b),
                                     math.cos(theta_b), q[0], q[1], ft, fn)


def jacobian_torque(p: MachineParams, q: Sequence[float], fx: float,
                    fz: float, xp: Any = math) -> tuple[float, float, float]:
    """τ_L = -Jᵀ f for a force f = (fx, fz) on the tip."""
    return kernel_for(xp).jacobian_soil(p.a2, p.a3, p.a4, q[0], q[1], q[2], fx, fz)
