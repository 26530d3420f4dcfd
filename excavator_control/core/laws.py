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
``torque_limit``, ``slope_margin``, ``estimate_gain``/``estimate_window`` (Ê),
``estimator`` (a Kalman filter the law is evaluated at), ``noise_budget``,
``estimate_damping``, ``estimate_at_bound`` (docs/IMPROVED_ASMC.md).

The law itself is :func:`excavator_control.core.kernel.law_step` (one source for the nodes,
the offline run and the compiled batch); :class:`SlidingModeController` holds its packed
parameters and its state. Like control_toolbox's ``Pid``: this class knows nothing of
ROS; the node maps messages to arrays and calls :meth:`SlidingModeController.update`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

from . import kernel as K
from .model import NominalModel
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


sign = K.sign

#: the step lengths, in periods, a realtime controller designs its estimator for ahead
#: (:meth:`SlidingModeController.prepare`): neighbours at most a factor 1.33 apart
DESIGN_GRID = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)


class SlidingModeController:
    """The SMC / ASMC law with the nominal model of Section 5 (and, with ``estimator:
    kalman``, the filter the law is evaluated at: its design is made per period, once,
    :meth:`prepare`; its state is :attr:`xk`)."""

    def __init__(self, params: ControllerParams, nominal: NominalModel,
                 soil: SoilLoad | None) -> None:
        self.params = params
        self.nominal = nominal
        self.soil = soil
        # the law's pack with the nominal model's scales (they may differ from params')
        pk = list(K.law_pack(params))
        pk[K.P_KD:K.P_KB + 1] = (float(nominal.kd), float(nominal.kc), float(nominal.kg),
                                 float(nominal.kb))
        self.pack = self._base = tuple(pk)
        self._packs: dict[float, tuple] = {}
        self._fixed = False                     # prepare(realtime=True): no design at a step
        self._near: dict[float, tuple] = {}     # realtime: a design period -> nearest design
        self._kalman = params.estimator == 'kalman'
        self._m = nominal.model.m
        self._s = soil.s if soil is not None else K.NO_SOIL
        self.state = ControllerState()
        self.xk = K.estimator_init(self.pack)
        #: the predictor law's queue of the commands in flight (:func:`kernel.predictor_law`):
        #: room for the told delay at a 0.25 ms design period (a realtime 0.5 ms loop's
        #: shortest design, :data:`DESIGN_GRID`)
        self.ub = [0.0] * (3 * int(math.floor(K.told_actuator(params)[0] / 2.5e-4 + 0.5)))
        self.reset()

    def prepare(self, period: float, realtime: bool = False) -> None:
        """Design the estimator for control steps of ``period`` now (else at the first step
        of a new design period, :func:`kernel.design_period`: ~18 ms, measured, 9 periods at
        2 ms). ``realtime``: design the periods ``period`` × :data:`DESIGN_GRID` now and
        never again at a step: a machine's stamps jitter, so its steps come in many design
        periods; a step of one not designed uses the nearest designed one (the prediction
        still integrates the step's own length)."""
        if self._kalman:
            for f in DESIGN_GRID if realtime else (1.0,):
                self._pack_for(period * f)
        self._fixed = realtime
        self._near.clear()

    def _pack_for(self, dt: float) -> tuple:
        h = K.design_period(dt)
        pk = self._packs.get(h)
        if pk is None:
            if self._fixed and self._packs:
                pk = self._near.get(h)
                if pk is None:      # looked up once per design period, then a dict hit
                    pk = self._near[h] = self._packs[
                        min(self._packs, key=lambda x: abs(math.log(x / h)))]
                return pk
            pk = self._base[:K.P_KF] + K.estimator_pack(self.params, dt)
            self._packs[h] = pk
        return pk

    def reset(self, state: ControllerState | None = None) -> None:
        """Reset ∫s to 0 and Ks to its initial value (SMC: Ks; ASMC: Ks0) and the estimator,
        or set ∫s, Ks, Ê to ``state`` (the estimator goes on)."""
        if state is not None:
            self.state = ControllerState(list(state.integral), list(state.ks),
                                         list(state.estimate))
            return
        ks = self.pack[K.P_KSI:K.P_KSI + 3]
        self.state = ControllerState([0.0, 0.0, 0.0], list(ks), [0.0, 0.0, 0.0])
        self.xk = K.estimator_init(self.pack)

    def reset_estimator(self) -> None:
        """Restart the estimator at the next measurement (θ̂ = θm, θ̂̇ = θ̇m; d̂ and the noise
        estimate kept): on leaving HOLD, where the torque applied was not the law's and
        the law was not stepped."""
        self.xk = K.estimator_restart(self.xk)

    @property
    def estimate_state(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """The estimator's (θ̂, θ̂̇, d̂) (the measured state before the first step)."""
        x = self.xk
        return x[K.E_TH:K.E_TH + 3], x[K.E_V:K.E_V + 3], x[K.E_D:K.E_D + 3]

    def update(self, t: float, dt: float, q: Sequence[float], qd: Sequence[float],
               q_d: Sequence[float], qd_d: Sequence[float], qdd_d: Sequence[float],
               adapt: bool = True) -> StepOutput:
        """One control step at time ``t`` after a period ``dt``; returns the torque and terms.

        ``adapt=False`` freezes ∫s and Ks (used in HOLD).
        """
        if self._kalman and dt > 0.0:
            self.pack = self._pack_for(dt)
        st = self.state
        tau, e, s, integral, sw, ks, tau_m, est, self.xk = K.law_step(
            self.pack, self._m, self._s, t, dt, q, qd, q_d, qd_d, qdd_d, st.integral, st.ks,
            st.estimate, self.xk, adapt, self.ub)
        st.integral = list(integral)
        st.ks = list(ks)
        st.estimate = list(est)
        return StepOutput(tau, e, s, integral, sw, ks, tau_m)
