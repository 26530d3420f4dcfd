"""Simulated excavator: the true model of Eq. (1) with soil load, integrated with RK4.

The dynamics are a plain function ``f(t, x, u, params)`` (python-control style)
with x = (θ2, θ3, θ4, θ̇2, θ̇3, θ̇4) and u = τ; :class:`PlantCore` holds the
state and integrates over one control period with the torque held constant
(zero-order hold) in ``substeps`` classic RK4 steps. The soil force is
evaluated at each RK4 stage time. The expressions are in :mod:`excavator_control.core.kernel`
(one source with the controller and the compiled batch). No rclpy, no clock: time is the
state's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

from excavator_control.core import kernel as K
from excavator_control.core.controller import soil_load
from excavator_control.core.interfaces import ns_seconds
from excavator_control.core.model import ExcavatorModel
from excavator_control.core.params import MachineParams, PlantParams, SoilParams, TaskParams
from excavator_control.core.soil import SoilLoad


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
    step (:func:`excavator_control.core.kernel.rk4_step`) with ``f`` for its dynamics."""
    step = _RK4.get(f)
    if step is None:
        step = _RK4[f] = K.rebind(('rk4_step',), {'dynamics': f}).rk4_step
    return step(t, x, u, h, params)


class PlantCore:
    """State and ZOH integration of the simulated excavator behind its actuator.

    ``actuator``: (delay, lag, rate limits, torque limits, dead bands) of
    :func:`excavator_control.core.kernel.actuator_pack` (None: the ideal torque source);
    ``applied`` is the torque acting (over the step that ended; at reset the torque that holds
    the arm, :func:`kernel.actuator_hold`, or zero for the ideal source)."""

    def __init__(self, model: PlantModel, initial_position: Sequence[float],
                 initial_velocity: Sequence[float], substeps: int = 1,
                 max_rate: float = math.inf, t0_ns: int = 0, actuator: tuple | None = None
                 ) -> None:
        self.model = model
        self.substeps = substeps
        self.max_rate = max_rate
        self.actuator = actuator
        self._x0 = tuple(initial_position) + tuple(initial_velocity)
        self._t0 = t0_ns
        self.reset()

    def reset(self) -> None:
        self.x: tuple[float, ...] = self._x0
        self.t_ns: int = self._t0
        self.applied: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._ap, self._ap_ns, self._queue, self._k = K.IDEAL, None, [], 0
        self._lock = True           # at rest until the first command has crossed the delay
        act = self.actuator
        if act is not None and (act[0] != 0.0 or act[1] != 0.0):
            m, sp = self.model.packs
            self.applied = K.actuator_hold(m, sp, self.x, ns_seconds(self.t_ns), *act[3])

    def resume(self, old: 'PlantCore') -> None:
        """Go on from ``old``'s state: its time, pose, acting torque and, if the actuator is
        the same, the commands in its queue (else a new queue full of the acting torque)."""
        self.x, self.t_ns, self.applied, self._lock = old.x, old.t_ns, old.applied, False
        if self.actuator == old.actuator:
            self._ap, self._ap_ns, self._queue, self._k = (old._ap, old._ap_ns, old._queue,
                                                           old._k)

    def _actuator(self, period_ns: int) -> tuple:
        """The actuator's pack for steps of ``period_ns``; a new one (its queue full of the
        acting torque) when the step changes."""
        if period_ns != self._ap_ns:
            self._ap_ns = period_ns
            self._ap = K.IDEAL if self.actuator is None else K.actuator_pack(
                *self.actuator, period_ns / K.NS_PER_S)
            self._queue = [0.0] * (3 * int(self._ap[K.A_ND]))
            K.actuator_fill(self._ap, self._queue, *self.applied)
            self._k = 0
            self._lock = self._lock and self.t_ns == self._t0     # only from the start
        return self._ap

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
            x, u = K.machine_period(self.model.packs, self._actuator(period_ns), self._queue,
                                    self._k, self._lock, ns_seconds(self.t_ns),
                                    ns_seconds(period_ns), self.substeps, self.x, u,
                                    self.applied)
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
        self._k += 1


def build_plant(machine: MachineParams, soil: SoilParams, task: TaskParams,
                params: PlantParams) -> PlantCore:
    """The simulated excavator of a run (the true machine: machine × plant scales)."""
    true = plant_machine(machine, params)
    pm = PlantModel(ExcavatorModel(true), plant_soil(machine, soil, task, params))
    return PlantCore(pm, params.initial_position, params.initial_velocity, params.substeps,
                     params.max_rate, actuator=plant_actuator(params))


def plant_soil(machine: MachineParams, soil: SoilParams, task: TaskParams,
               params: PlantParams) -> SoilLoad | None:
    """The soil load the plant applies (on its true machine, times its soil scale)."""
    return soil_load(plant_machine(machine, params), soil, task, params.soil_scale)


def plant_actuator(params: PlantParams) -> tuple:
    """The actuator of ``params``: (delay, lag, rate limits, torque limits, dead bands)."""
    return (params.actuator_delay, params.actuator_lag, params.actuator_rate_limit,
            params.actuator_torque_limit, params.actuator_dead_band)


def actuator_pack(params: PlantParams, period_ns: int) -> tuple:
    """The kernel's actuator pack of ``params`` for plant steps of ``period_ns``."""
    return K.actuator_pack(*plant_actuator(params), period_ns / K.NS_PER_S)


def plant_machine(machine: MachineParams, params: PlantParams) -> MachineParams:
    """The true machine of the plant: masses and inertias scaled by the plant's factors."""
    ms, js = params.mass_scale, params.inertia_scale
    if ms == (1.0, 1.0, 1.0) and js == (1.0, 1.0, 1.0):
        return machine
    return machine.replace(m_boom=machine.m_boom * ms[0], m_stick=machine.m_stick * ms[1],
                           m_bucket=machine.m_bucket * ms[2], i_boom=machine.i_boom * js[0],
                           i_stick=machine.i_stick * js[1], i_bucket=machine.i_bucket * js[2])


def measurement_noise(params: PlantParams, n: int):
    """Noise added to the measured (q, q̇) of states 0..n-1, or None: (n, 3) arrays, drawn
    from one Generator seeded ``noise_seed``: q's n rows, then q̇'s."""
    if params.noise_q == 0.0 and params.noise_qd == 0.0:
        return None
    import numpy as np
    rng = np.random.default_rng(params.noise_seed)
    nq = rng.normal(size=(n, 3)) * params.noise_q
    nqd = rng.normal(size=(n, 3)) * params.noise_qd
    return nq, nqd


class NoiseStream:
    """Row k of :func:`measurement_noise` (bit for bit), drawn in blocks of ``block`` rows:
    a loop of hours holds two blocks, not its whole run's noise (48 bytes per step)."""

    def __init__(self, params: PlantParams, n: int, block: int = 4096) -> None:
        import numpy as np
        self.std = (params.noise_q, params.noise_qd)
        self.n, self.block = n, block
        self._seed = params.noise_seed
        self._np = np
        self._restart()

    def _restart(self) -> None:
        rng_q = self._np.random.default_rng(self._seed)
        rng_qd = self._np.random.default_rng(self._seed)
        for b in range(0, self.n, self.block):     # q̇'s rows follow q's n rows
            rng_qd.normal(size=(min(self.block, self.n - b), 3))
        self._rngs = (rng_q, rng_qd)
        self._at = -1                                # index of the block in hand
        self._rows: tuple = ()

    def row(self, k: int) -> tuple:
        """(noise on q, noise on q̇) of state k, 0 <= k < n."""
        b = k // self.block
        if b < self._at:                             # back to an earlier block: from the seed
            self._restart()
        while self._at < b:
            self._at += 1
            m = min(self.block, self.n - self._at * self.block)
            self._rows = tuple(r.normal(size=(m, 3)) * s for r, s in zip(self._rngs, self.std))
        j = k - b * self.block
        return self._rows[0][j], self._rows[1][j]


def noise_stream(params: PlantParams, n: int) -> NoiseStream | None:
    """:class:`NoiseStream` of states 0..n-1, or None when ``params`` add no noise."""
    if params.noise_q == 0.0 and params.noise_qd == 0.0:
        return None
    return NoiseStream(params, n)


def measured(q: Sequence[float], qd: Sequence[float], noise: NoiseStream | None, k: int
             ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """State k's measured (q, q̇): the true ones plus row k of ``noise`` (None: the true
    ones)."""
    if noise is None:
        return (q[0], q[1], q[2]), (qd[0], qd[1], qd[2])
    nq, nqd = noise.row(k)
    return ((q[0] + float(nq[0]), q[1] + float(nq[1]), q[2] + float(nq[2])),
            (qd[0] + float(nqd[0]), qd[1] + float(nqd[1]), qd[2] + float(nqd[2])))
