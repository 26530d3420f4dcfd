"""Simulated excavator: the true model of Eq. (1) with soil load, integrated with RK4.

The dynamics are a plain function ``f(t, x, u, params)`` (python-control style)
with x = (θ2, θ3, θ4, θ̇2, θ̇3, θ̇4) and u = τ; :class:`PlantCore` holds the
state and integrates over one control period with the torque held constant
(zero-order hold) in ``substeps`` classic RK4 steps. The soil force is
evaluated at each RK4 stage time. No rclpy, no clock: time is the state's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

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


def dynamics(t: float, x: Sequence[float], u: Sequence[float],
             params: PlantModel) -> tuple[float, float, float, float, float, float]:
    """ẋ = f(t, x, u): joint rates and D⁻¹(τ - τ_L - Cθ̇ - G - B)."""
    q = (x[0], x[1], x[2])
    qd = (x[3], x[4], x[5])
    tl = params.soil.torque(q, t) if params.soil is not None else (0.0, 0.0, 0.0)
    a = params.model.forward(q, qd, u, tl)
    return qd[0], qd[1], qd[2], a[0], a[1], a[2]


def rk4_step(f, t: float, x: Sequence[float], u: Sequence[float], h: float,
             params: PlantModel) -> tuple[float, ...]:
    """One classic Runge-Kutta step of size h with u held constant."""
    k1 = f(t, x, u, params)
    h2 = 0.5 * h
    x2 = [x[i] + h2 * k1[i] for i in range(6)]
    k2 = f(t + h2, x2, u, params)
    x3 = [x[i] + h2 * k2[i] for i in range(6)]
    k3 = f(t + h2, x3, u, params)
    x4 = [x[i] + h * k3[i] for i in range(6)]
    k4 = f(t + h, x4, u, params)
    h6 = h / 6.0
    return tuple(x[i] + h6 * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i]) for i in range(6))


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
        t = ns_seconds(self.t_ns)
        h = ns_seconds(period_ns) / self.substeps
        x = self.x
        u = (float(tau[0]), float(tau[1]), float(tau[2]))
        for i in range(self.substeps):
            x = rk4_step(dynamics, t + i * h, x, u, h, self.model)
        if not all(math.isfinite(v) for v in x):
            raise PlantDiverged(f'state became non-finite at t = {ns_seconds(self.t_ns):.6f} s '
                                f'under torque {list(u)}: {list(x)}')
        worst = max(abs(x[3]), abs(x[4]), abs(x[5]))
        if worst > self.max_rate:
            raise PlantDiverged(f'joint rate {worst:.4g} rad/s exceeds plant.max_rate '
                                f'{self.max_rate} rad/s at t = {ns_seconds(self.t_ns):.6f} s')
        self.x = x
        self.t_ns += period_ns
        self.applied = u
