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
    """One classic Runge-Kutta step of size h with u held constant (unrolled: hot path)."""
    x0, x1, x2, x3, x4, x5 = x
    h2 = 0.5 * h
    a0, a1, a2, a3, a4, a5 = f(t, x, u, params)
    b0, b1, b2, b3, b4, b5 = f(t + h2, (x0 + h2 * a0, x1 + h2 * a1, x2 + h2 * a2,
                                        x3 + h2 * a3, x4 + h2 * a4, x5 + h2 * a5), u, params)
    c0, c1, c2, c3, c4, c5 = f(t + h2, (x0 + h2 * b0, x1 + h2 * b1, x2 + h2 * b2,
                                        x3 + h2 * b3, x4 + h2 * b4, x5 + h2 * b5), u, params)
    d0, d1, d2, d3, d4, d5 = f(t + h, (x0 + h * c0, x1 + h * c1, x2 + h * c2,
                                       x3 + h * c3, x4 + h * c4, x5 + h * c5), u, params)
    h6 = h / 6.0
    return (x0 + h6 * (a0 + 2.0 * (b0 + c0) + d0), x1 + h6 * (a1 + 2.0 * (b1 + c1) + d1),
            x2 + h6 * (a2 + 2.0 * (b2 + c2) + d2), x3 + h6 * (a3 + 2.0 * (b3 + c3) + d3),
            x4 + h6 * (a4 + 2.0 * (b4 + c4) + d4), x5 + h6 * (a5 + 2.0 * (b5 + c5) + d5))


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
        try:
            for i in range(self.substeps):
                x = rk4_step(dynamics, t + i * h, x, u, h, self.model)
        except (ValueError, OverflowError, ZeroDivisionError) as exc:   # inf into sin/cos
            raise PlantDiverged(f'integration failed at t = {ns_seconds(self.t_ns):.6f} s '
                                f'under torque {list(u)}: {exc}') from exc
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
