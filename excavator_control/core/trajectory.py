"""The straight-line task as a joint trajectory (paper Section 3, Eq. 2-3) and its sampling.

:func:`plan`: the tip's tangential profile along the line, the IK at constant attitude, a
fifth-order fit per joint, and the :class:`JointTrajectoryData` sent (points every
``point_period``, integer-ns times). :class:`TrajectorySampler`: the controller's side.
"""
from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .interfaces import NS_PER_S, ns_seconds, seconds_ns
from .kinematics import UnreachableError, attitude, inverse, inverse_rates
from .params import JOINTS, MachineParams, ParameterError, TaskParams


# -- tangential profile ------------------------------------------------------
def profile(task: TaskParams, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance along the line, speed and acceleration at times t (s from the start)."""
    length = math.hypot(task.end_x - task.start_x, task.end_z - task.start_z)
    T = task.duration
    t = np.clip(np.asarray(t, dtype=float), 0.0, T)
    if task.profile == 'quintic':
        u = t / T
        s = length * (10 * u**3 - 15 * u**4 + 6 * u**5)
        v = length / T * (30 * u**2 - 60 * u**3 + 30 * u**4)
        a = length / T**2 * (60 * u - 180 * u**2 + 120 * u**3)
        return s, v, a
    ta, td = task.accel_time, task.decel_time
    vmax = length / (T - 0.5 * ta - 0.5 * td)
    s = np.empty_like(t)
    v = np.empty_like(t)
    a = np.zeros_like(t)
    acc = t < ta
    dec = t > T - td
    cru = ~(acc | dec)
    s[acc] = 0.5 * vmax / ta * t[acc] ** 2 if ta > 0 else 0.0
    v[acc] = vmax / ta * t[acc] if ta > 0 else vmax
    a[acc] = vmax / ta if ta > 0 else 0.0
    s[cru] = 0.5 * vmax * ta + vmax * (t[cru] - ta)
    v[cru] = vmax
    r = T - t[dec]
    s[dec] = length - (0.5 * vmax / td * r**2 if td > 0 else 0.0)
    v[dec] = vmax / td * r if td > 0 else vmax
    a[dec] = -vmax / td if td > 0 else 0.0
    return s, v, a


def tip_path(task: TaskParams, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Tip position, velocity and acceleration (x, z each) at times t."""
    s, v, a = profile(task, t)
    dx, dz = task.end_x - task.start_x, task.end_z - task.start_z
    n = math.hypot(dx, dz)
    ux, uz = dx / n, dz / n
    return (task.start_x + ux * s, task.start_z + uz * s, ux * v, uz * v, ux * a, uz * a)


def ik_path(machine: MachineParams, task: TaskParams,
            t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact joint path θ, θ̇, θ̈ (shape (n, 3)) along the line; raises UnreachableError."""
    phi = attitude(task.slope, task.theta_b, task.theta_dg)
    x, z, vx, vz, ax, az = tip_path(task, t)
    n = len(x)
    q = np.empty((n, 3))
    qd = np.empty((n, 3))
    qdd = np.empty((n, 3))
    for i in range(n):
        try:
            q[i] = inverse(machine, float(x[i]), float(z[i]), phi)
        except UnreachableError as exc:
            raise UnreachableError(f'task point {i} at t = {float(t[i]):.4g} s: {exc}') from None
        qd[i], qdd[i] = inverse_rates(machine, q[i], (vx[i], vz[i]), (ax[i], az[i]))
    return q, qd, qdd


# -- the plan ------------------------------------------------------------------
@dataclass(frozen=True)
class JointTrajectoryData:
    """What trajectory_msgs/JointTrajectory carries: times in ns from ``start_ns``."""

    joint_names: tuple[str, ...]
    start_ns: int
    times_ns: tuple[int, ...]
    positions: np.ndarray        # (n, 3)
    velocities: np.ndarray       # (n, 3)
    accelerations: np.ndarray    # (n, 3)

    MAX_POINTS = 100_000

    def __post_init__(self) -> None:
        n = len(self.times_ns)
        if n == 0:
            raise ValueError('trajectory has no points')
        if n > self.MAX_POINTS:
            raise ValueError(f'trajectory has {n} points, more than the limit {self.MAX_POINTS}')
        for name in ('positions', 'velocities', 'accelerations'):
            arr = getattr(self, name)
            if arr.shape != (n, len(self.joint_names)):
                raise ValueError(f'trajectory {name} has shape {arr.shape}, expected '
                                 f'({n}, {len(self.joint_names)})')
            if not np.all(np.isfinite(arr)):
                raise ValueError(f'trajectory {name} contains non-finite values')
        if any(b <= a for a, b in zip(self.times_ns, self.times_ns[1:])):
            raise ValueError('trajectory point times are not strictly increasing')
        if self.times_ns[0] < 0:
            raise ValueError('trajectory point times must not be negative')

    def shifted(self, start_ns: int) -> 'JointTrajectoryData':
        """The same trajectory starting at ``start_ns``."""
        return dataclasses.replace(self, start_ns=start_ns)

    def reorder(self, joints: tuple[str, ...]) -> 'JointTrajectoryData':
        """The same trajectory with columns in the order of ``joints`` (mapped by name)."""
        if tuple(self.joint_names) == tuple(joints):
            return self
        missing = [j for j in joints if j not in self.joint_names]
        extra = [j for j in self.joint_names if j not in joints]
        if missing or extra or len(set(self.joint_names)) != len(self.joint_names):
            raise ValueError(f'trajectory joints {list(self.joint_names)} do not match '
                             f'{list(joints)} (missing {missing}, unknown {extra})')
        idx = [self.joint_names.index(j) for j in joints]
        return JointTrajectoryData(tuple(joints), self.start_ns, self.times_ns,
                                   self.positions[:, idx], self.velocities[:, idx],
                                   self.accelerations[:, idx])


@dataclass(frozen=True)
class Plan:
    """A planned task: the IK path, the polynomial fit and the trajectory to send."""

    task: TaskParams
    phi: float
    t: np.ndarray                 # IK sample times, s from the start
    q_ik: np.ndarray              # (n, 3)
    coeffs: np.ndarray            # (3, order+1), in powers of u = t / T, highest first
    fit_error: np.ndarray         # max |fit - IK| per joint, rad
    trajectory: JointTrajectoryData

    def fit(self, t: np.ndarray, derivative: int = 0) -> np.ndarray:
        """The fitted polynomials (or a derivative) at times t (s from the start), (n, 3)."""
        T = self.task.duration
        u = np.asarray(t, dtype=float) / T
        return np.stack([np.polyval(np.polyder(c, derivative) if derivative else c, u)
                         / T**derivative for c in self.coeffs], axis=-1)


def plan(machine: MachineParams, task: TaskParams,
         joints: tuple[str, ...] = JOINTS) -> Plan:
    """Plan the straight-line task; raises UnreachableError naming the offending point."""
    T = task.duration
    t = np.linspace(0.0, T, task.fit_samples)
    q, _, _ = ik_path(machine, task, t)
    u = t / T
    coeffs = np.stack([np.polyfit(u, q[:, j], task.fit_order) for j in range(3)])
    phi = attitude(task.slope, task.theta_b, task.theta_dg)
    period_ns = seconds_ns(task.point_period)
    duration_ns = seconds_ns(T)
    if duration_ns % period_ns:
        raise ParameterError(f'planner: duration {T} s is not a multiple of point_period '
                             f'{task.point_period} s')
    times_ns = tuple(range(0, duration_ns + 1, period_ns))
    tp = np.array([ns_seconds(x) for x in times_ns])
    pl = Plan(task, phi, t, q, coeffs, np.zeros(3), None)  # type: ignore[arg-type]
    fit_err = np.max(np.abs(pl.fit(t) - q), axis=0)
    if task.reference == 'fit':
        pos, vel, acc = pl.fit(tp), pl.fit(tp, 1), pl.fit(tp, 2)
    else:
        pos, vel, acc = ik_path(machine, task, tp)
    if task.end_blend > 0.0:
        pos, vel, acc, times_ns = _blend_to_rest(pos, vel, acc, times_ns, period_ns,
                                                 seconds_ns(task.end_blend))
    traj = JointTrajectoryData(tuple(joints), seconds_ns(task.start_time), times_ns,
                               np.ascontiguousarray(pos), np.ascontiguousarray(vel),
                               np.ascontiguousarray(acc))
    return Plan(task, phi, t, q, coeffs, fit_err, traj)


def _blend_to_rest(pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, times_ns: tuple[int, ...],
                   period_ns: int, blend_ns: int):
    """Append points of a quintic from the last (p, v, a) to rest at p + v·Tb/2 over Tb."""
    tb = ns_seconds(blend_ns)
    p0, v0, a0 = pos[-1], vel[-1], acc[-1]
    p1 = p0 + 0.5 * tb * v0
    extra = list(range(period_ns, blend_ns + 1, period_ns))
    if not extra or extra[-1] != blend_ns:
        extra.append(blend_ns)
    rows = [hermite5(p0, v0, a0, p1, np.zeros(3), np.zeros(3), tb, x / blend_ns) for x in extra]
    pe, ve, ae = (np.array([r[i] for r in rows]) for i in range(3))
    return (np.vstack([pos, pe]), np.vstack([vel, ve]), np.vstack([acc, ae]),
            times_ns + tuple(times_ns[-1] + x for x in extra))


# -- the controller's side -------------------------------------------------------------
class TrajectorySampler:
    """θd, θ̇d, θ̈d at any time from a :class:`JointTrajectoryData`: the quintic Hermite
    between points (exact for the fitted polynomials), the first point before the start, the
    last pose at rest after the end."""

    __slots__ = ('traj', '_t', '_p', '_v', '_a', '_end', '_last', '_zero')

    def __init__(self, traj: JointTrajectoryData) -> None:
        self.traj = traj
        self._t = [traj.start_ns + x for x in traj.times_ns]
        self._p = [tuple(map(float, r)) for r in traj.positions]
        self._v = [tuple(map(float, r)) for r in traj.velocities]
        self._a = [tuple(map(float, r)) for r in traj.accelerations]
        self._end = self._t[-1]
        self._last = 0
        self._zero = (0.0,) * len(traj.joint_names)

    @property
    def end_ns(self) -> int:
        return self._end

    def sample(self, t_ns: int) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """Reference at absolute time ``t_ns`` (ns)."""
        ts = self._t
        if t_ns <= ts[0] or t_ns >= self._end:          # at or outside the ends: a point
            k = 0 if t_ns <= ts[0] else -1
            if t_ns == ts[k]:
                return self._p[k], self._v[k], self._a[k]
            return self._p[k], self._zero, self._zero       # held, at rest
        i = self._last
        if not (ts[i] <= t_ns < ts[i + 1]):
            i = bisect.bisect_right(ts, t_ns) - 1
            self._last = i
        h = (ts[i + 1] - ts[i]) / NS_PER_S
        u = (t_ns - ts[i]) / (ts[i + 1] - ts[i])
        return hermite5(self._p[i], self._v[i], self._a[i], self._p[i + 1], self._v[i + 1],
                        self._a[i + 1], h, u)


def hermite5(p0, v0, a0, p1, v1, a1, h: float, u: float):
    """Quintic Hermite interpolation on [0, h] at u = t/h: (position, velocity, acceleration)."""
    pos, vel, acc = [], [], []
    hh = h * h
    for j in range(len(p0)):
        dp = p1[j] - p0[j]
        c0 = p0[j]
        c1 = v0[j] * h
        c2 = 0.5 * a0[j] * hh
        c3 = 10.0 * dp - (6.0 * v0[j] + 4.0 * v1[j]) * h - (1.5 * a0[j] - 0.5 * a1[j]) * hh
        c4 = -15.0 * dp + (8.0 * v0[j] + 7.0 * v1[j]) * h + (1.5 * a0[j] - a1[j]) * hh
        c5 = 6.0 * dp - 3.0 * (v0[j] + v1[j]) * h - 0.5 * (a0[j] - a1[j]) * hh
        pos.append(c0 + u * (c1 + u * (c2 + u * (c3 + u * (c4 + u * c5)))))
        vel.append((c1 + u * (2 * c2 + u * (3 * c3 + u * (4 * c4 + u * 5 * c5)))) / h)
        acc.append((2 * c2 + u * (6 * c3 + u * (12 * c4 + u * 20 * c5))) / hh)
    return tuple(pos), tuple(vel), tuple(acc)
