"""SMC and ASMC laws of paper Section 4 — pure, explicit state, time as an argument.

    e = θd - θ,  s = ė + Λ e,  θ̇r = θ̇d + Λ e,  θ̈r = θ̈d + Λ ė
    τm = D0 θ̈r + C0(θ, θ̇) θ̇r + G0 + B0(θ̇) + τ_L0
    SMC:  τ = τm + Kp s + Ki ∫s dt + Ks sign(s)
    ASMC: τ = τm + Kp s + Ki ∫s dt + Ks Φ(s),  K̇s = Γ s Φ(s),  Φ(s) = 2/(1+e^-s) - 1

Discretisation (the paper is silent; ours): at each step k with period dt_k
(dt_0 = 0 at the first step), ∫s ← ∫s + s_k dt_k and Ks ← Ks + dt_k K̇s(s_k),
then τ_k uses the updated values. Φ is evaluated as tanh(slope·s/2), which is
the same function without overflow for large |s|.

Options beyond the paper (all off in the paper presets): ``sigmoid_slope``,
``ks0``, ``leakage`` (K̇s -= σ (Ks - Ks0)), ``ks_max``, ``integral_limit``,
``torque_limit``.

Like control_toolbox's ``Pid``: this class knows nothing of ROS; the node maps
messages to arrays and calls :meth:`SlidingModeController.update`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

from .model import NominalModel, effective_inertia
from .params import ControllerParams
from .soil import SoilLoad


@dataclass
class ControllerState:
    """The controller's memory: ∫s dt and the switching gain Ks (explicit, resettable)."""

    integral: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    ks: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    estimate: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass(frozen=True)
class StepOutput:
    """Everything one step computes, for commanding and for recording."""

    tau: tuple[float, float, float]
    e: tuple[float, float, float]
    s: tuple[float, float, float]
    integral: tuple[float, float, float]
    switching: tuple[float, float, float]
    ks: tuple[float, float, float]
    tau_m: tuple[float, float, float]


def sign(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


class SlidingModeController:
    """The SMC / ASMC law with the nominal model of Section 5."""

    def __init__(self, params: ControllerParams, nominal: NominalModel,
                 soil: SoilLoad | None) -> None:
        self.params = params
        self.nominal = nominal
        self.soil = soil
        self.state = ControllerState()
        self.reset()

    def reset(self, state: ControllerState | None = None) -> None:
        """Reset ∫s to 0 and Ks to its initial value (SMC: Ks; ASMC: Ks0), or to ``state``."""
        p = self.params
        if state is not None:
            self.state = ControllerState(list(state.integral), list(state.ks),
                                         list(state.estimate))
            return
        ks = p.ks if p.law == 'smc' else p.ks0
        self.state = ControllerState([0.0, 0.0, 0.0], list(ks), [0.0, 0.0, 0.0])

    def update(self, t: float, dt: float, q: Sequence[float], qd: Sequence[float],
               q_d: Sequence[float], qd_d: Sequence[float], qdd_d: Sequence[float],
               adapt: bool = True) -> StepOutput:
        """One control step at time ``t`` after a period ``dt``; returns the torque and terms.

        ``adapt=False`` freezes ∫s and Ks (used in HOLD).
        """
        p = self.params
        lam = p.lambda_
        e = (q_d[0] - q[0], q_d[1] - q[1], q_d[2] - q[2])
        ed = (qd_d[0] - qd[0], qd_d[1] - qd[1], qd_d[2] - qd[2])
        s = (ed[0] + lam[0] * e[0], ed[1] + lam[1] * e[1], ed[2] + lam[2] * e[2])
        qd_r = (qd_d[0] + lam[0] * e[0], qd_d[1] + lam[1] * e[1], qd_d[2] + lam[2] * e[2])
        qdd_r = (qdd_d[0] + lam[0] * ed[0], qdd_d[1] + lam[1] * ed[1],
                 qdd_d[2] + lam[2] * ed[2])
        tau_m = self.nominal.inverse(q, qd, qd_r, qdd_r)
        if self.soil is not None and p.nominal_soil != 0.0:
            tl = self.soil.torque(q, t)
            k = p.nominal_soil
            tau_m = (tau_m[0] + k * tl[0], tau_m[1] + k * tl[1], tau_m[2] + k * tl[2])
        st = self.state
        integral = st.integral
        ks = st.ks
        est = st.estimate
        asmc = p.law == 'asmc'
        half = (0.5 * p.sigmoid_slope,) * 3
        if asmc and p.slope_margin > 0.0 and dt > 0.0:
            # discrete boundary layer: dt * Ks * slope / (2 D_eff) <= 1 / margin
            d_eff = effective_inertia(self.nominal.inertia(q))
            half = tuple(min(half[j], d_eff[j] / (p.slope_margin * dt * ks[j]))
                         if ks[j] > 0.0 else half[j] for j in range(3))
        tau = [0.0, 0.0, 0.0]
        sw = [0.0, 0.0, 0.0]
        for j in range(3):
            sj = s[j]
            phi = math.tanh(half[j] * sj) if asmc else sign(sj)
            if adapt:
                lim = p.integral_limit[j]
                ij = integral[j] + sj * dt
                integral[j] = ij if -lim <= ij <= lim else math.copysign(lim, ij)
                if asmc:
                    kdot = p.gamma[j] * sj * phi if abs(sj) > p.dead_zone[j] else 0.0
                    if p.leakage:
                        kdot -= p.leakage * (ks[j] - p.ks0[j])
                    kj = ks[j] + dt * kdot
                    ks[j] = min(max(kj, 0.0), p.ks_max[j])
                    if p.estimate_gain[j] and half[j] * abs(sj) < p.estimate_window:
                        # conditional integration: only near the layer (no wind-up in transients)
                        est[j] += dt * p.estimate_gain[j] * ks[j] * phi
            sw[j] = ks[j] * phi + est[j]
            tj = tau_m[j] + p.kp[j] * sj + p.ki[j] * integral[j] + sw[j]
            lim = p.torque_limit[j]
            tau[j] = tj if -lim <= tj <= lim else math.copysign(lim, tj)
        return StepOutput((tau[0], tau[1], tau[2]), e, s, tuple(integral),  # type: ignore
                          (sw[0], sw[1], sw[2]), (ks[0], ks[1], ks[2]), tau_m)
