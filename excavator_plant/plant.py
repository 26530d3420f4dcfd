"""Simulated excavator: the true model of Eq. (1) with soil load, integrated with RK4.

The dynamics are a plain function ``f(t, x, u, params)`` (python-control style)
with x = (θ2, θ3, θ4, θ̇2, θ̇3, θ̇4) and u = τ; :class:`PlantCore` holds the
state and integrates over one control period with the torque held constant
(zero-order hold) in ``substeps`` classic RK4 steps. The soil force is
evaluated at each RK4 stage time. The expressions are in :mod:`excavator_control.kernel`
(one source with the controller and the compiled batch). No rclpy, no clock: time is the
state's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

from excavator_control import kernel as K
from excavator_control.interfaces import ns_seconds
from excavator_control.model import ExcavatorModel
from excavator_control.soil import SoilLoad


class PlantDiverged(RuntimeError):
    """The integration produced a non-finite or runaway state; the plant stops."""


@dataclass(frozen=True)
class PlantModel:
    """Parameters of :func:`dynamics`: the true model and the soil load acting on it."""

    model: ExcavatorModel
    soil: SoilLoad | None
    packs: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, 'packs', (self.model.m, self.soil.s if self.soil is not None
                                           else K.NO_SOIL))


def dynamics(t: float, x: Sequence[float], u: Sequence[float],
             params: PlantModel) -> tuple[float, float, float, float, float, float]:
    """ẋ = f(t, x, u): joint rates and D⁻¹(τ - τ_L - Cθ̇ - G - B)."""
    return K.dynamics(t, x, u, params.packs)


_RK4: dict = {}


def rk4_step(f, t: float, x: Sequence[float], u: Sequence[float], h: float,
             params) -> tuple[float, ...]:
    """One classic Runge-Kutta step of ẋ = f(t, x, u, params), size h, u held: the kernel's
    step (:func:`excavator_control.kernel.rk4_step`) with ``f`` for its dynamics."""
    step = _RK4.get(f)
    if step is None:
        step = _RK4[f] = K.rebind(('rk4_step',), {'dynamics': f}).rk4_step
    return step(t, x, u, h, params)


class PlantCore:
    """State and ZOH integration of the simulated excavator."""

    def __init__(self, model: PlantModel, initial_position: Sequence[float],
                 initial_velocity: Sequence[float], substeps: int = 1,
                 max_rate: float = math.inf, t0_ns: int = 0) -> None:
        self.model = model
        self.substeps = substeps
        self.max_rate = max_rate
        self._x0 = tuple(initial_position) + tuple(initial_velocity)
        self._t0 = t0_ns
        self.reset()

    def reset(self) -> None:
        self.x: tuple[float, ...] = self._x0
        self.t_ns: int = self._t0
        self.applied: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def position(self) -> tuple[float, float, float]:
        return self.x[0], self.x[1], self.x[2]

    @property
    def velocity(self) -> tuple[float, float, float]:
        return self.x[3], self.x[4], self.x[5]

    def step(self, tau: Sequence[float], period_ns: int) -> None:
        """Apply τ (held) from the current time over ``period_ns``; raises PlantDiverged."""
        if len(tau) != 3 or not all(math.isfinite(v) for v in tau):
            raise ValueError(f'torque must be 3 finite values, got {list(tau)}')
        u = (float(tau[0]), float(tau[1]), float(tau[2]))
        try:
            x = K.plant_period(self.model.packs, ns_seconds(self.t_ns), ns_seconds(period_ns),
                               self.substeps, self.x, u)
        except (ValueError, OverflowError, ZeroDivisionError) as exc:   # inf into sin/cos
            raise PlantDiverged(f'integration failed at t = {ns_seconds(self.t_ns):.6f} s '
                                f'under torque {list(u)}: {exc}') from exc
        if not K.finite6(x):
            raise PlantDiverged(f'state became non-finite at t = {ns_seconds(self.t_ns):.6f} s '
                                f'under torque {list(u)}: {list(x)}')
        worst = max(abs(x[3]), abs(x[4]), abs(x[5]))
        if worst > self.max_rate:
            raise PlantDiverged(f'joint rate {worst:.4g} rad/s exceeds plant.max_rate '
                                f'{self.max_rate} rad/s at t = {ns_seconds(self.t_ns):.6f} s')
        self.x = x
        self.t_ns += period_ns
        self.applied = u
