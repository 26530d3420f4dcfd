"""A machine's actuator from a record of its commands and its torque: the dead time and the
first-order lag (a first-order-plus-dead-time model, per joint the same) that best explain
the torque acting after each command, by least squares. Pure (numpy); times are arguments.
``excavator bridge check`` fits it to its step phase (docs/BRIDGE.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: the delays tried [s] (0 .. 0.3 s by 1 ms) and the lags (0 and 1 ms .. 1 s, 8 % apart)
DELAYS = np.arange(0.0, 0.3005, 0.001)
LAGS = np.concatenate(([0.0], np.geomspace(0.001, 1.0, 91)))
#: the simulation step of the fit [s]
FIT_STEP = 0.001


@dataclass(frozen=True)
class ActuatorFit:
    delay: float        # [s]
    lag: float          # [s]
    residual: float     # RMS misfit / RMS variation of the torque (0: exact, 1: no fit)
    samples: int


def _cost(t_cmd, u, t_y, y, t0, t1, delays, lags, free_gain):
    """Least-squares misfit per (delay, lag): the command held from each ``t_cmd``, delayed,
    through the lag (exact discretisation on a FIT_STEP grid), against ``y`` interpolated
    onto the grid. ``free_gain``: per joint a fitted gain and offset (a torque known only up
    to scale, e.g. from the motion)."""
    grid = np.arange(t0, t1, FIT_STEP)
    ym = np.stack([np.interp(grid, t_y, y[:, j]) for j in range(y.shape[1])], axis=1)
    idx = np.searchsorted(t_cmd, grid[None, :] - delays[:, None], side='right') - 1
    ud = u[np.clip(idx, 0, None)]                         # (nd, ng, 3), held command
    a = np.where(lags > 0.0, np.exp(-FIT_STEP / np.maximum(lags, 1e-12)), 0.0)[None, :, None]
    # the lag's state at t0: the torque seen, or (known up to gain and offset) the command
    # then in effect, the arm taken at rest
    x0 = ud[:, 0, None, :] if free_gain else ym[0]
    x = np.broadcast_to(x0, (len(delays), len(lags), y.shape[1])).copy()
    n = len(grid)
    s1 = np.zeros_like(x)
    s2 = np.zeros_like(x)
    sy = np.zeros_like(x)
    err = np.zeros_like(x)
    for k in range(n):
        if k:
            uk = ud[:, k - 1, None, :]
            x = uk + a * (x - uk)
        d = x - ym[k]
        err += d * d
        if free_gain:
            s1 += x
            s2 += x * x
            sy += x * ym[k]
    if free_gain:           # residual of y ≈ g x + c, per joint
        my, mx = ym.mean(axis=0), s1 / n
        vxx = s2 / n - mx * mx
        vxy = sy / n - mx * my
        vyy = (ym * ym).mean(axis=0) - my * my
        err = n * np.maximum(0.0, vyy - np.where(vxx > 0, vxy * vxy / np.maximum(vxx, 1e-300),
                                                 0.0))
    scale = np.maximum(ym.var(axis=0), 1e-300)            # each joint weighs the same
    return err / (n * scale), n


def fit_actuator(t_cmd, u, t_y, y, t0: float, t1: float,
                 free_gain: bool = False) -> ActuatorFit:
    """The delay and lag of the model y = lag(u(t - delay)) fitted over [t0, t1).

    ``t_cmd`` (n,), increasing: when each command ``u`` (n, joints) was sent (it holds until
    the next); ``t_y``, ``y`` (m,), (m, joints): when the torque was seen and its value.
    Commands must cover [t0 - max(DELAYS), t1). A coarse grid search (10 ms, 16 %), then
    the full grid around its best. ValueError when there is nothing to fit."""
    t_cmd, u = np.asarray(t_cmd, float), np.asarray(u, float)
    t_y, y = np.asarray(t_y, float), np.asarray(y, float)
    order = np.argsort(t_y, kind='stable')
    t_y, y = t_y[order], y[order]
    if u.ndim == 1:
        u = u[:, None]
    if y.ndim == 1:
        y = y[:, None]
    if len(t_cmd) < 2 or len(t_y) < 10 or not t1 - t0 > 10 * FIT_STEP:
        raise ValueError('too few commands or torques to fit an actuator')
    if np.ptp(y[(t_y >= t0) & (t_y < t1)], axis=0).max(initial=0.0) <= 0.0:
        raise ValueError('the torque did not change: nothing to fit')
    coarse_d = DELAYS[::10]
    cost, n = _cost(t_cmd, u, t_y, y, t0, t1, coarse_d, LAGS[::2], free_gain)
    i, k = np.unravel_index(np.argmin(cost.mean(axis=2)), cost.shape[:2])
    d0, l0 = coarse_d[i], LAGS[::2][k]
    delays = DELAYS[(DELAYS >= d0 - 0.011) & (DELAYS <= d0 + 0.011)]
    lags = LAGS[(LAGS >= l0 / 1.2) & (LAGS <= l0 * 1.2)]
    if l0 == 0.0:
        lags = LAGS[:4]
    cost, n = _cost(t_cmd, u, t_y, y, t0, t1, delays, lags, free_gain)
    total = cost.mean(axis=2)
    i, k = np.unravel_index(np.argmin(total), total.shape)
    return ActuatorFit(float(delays[i]), float(lags[k]), float(np.sqrt(total[i, k])), n)
