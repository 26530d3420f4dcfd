"""What the live view shows of the arm, computed from joint angles: the URDF's joint
transforms, the links from the side, the tip's trace and the planned line; and the
decimation of a fast stream to what a screen needs.

Pure: no clock (times are arguments), no I/O; the geometry is :mod:`kinematics`'.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Sequence

import numpy as np

from . import kinematics
from .params import MachineParams

#: The URDF's revolute joints (urdf/excavator_arm.urdf), parent and child link, in order.
URDF_CHAIN = (('boom_joint', 'base_link', 'boom'), ('stick_joint', 'boom', 'stick'),
              ('bucket_joint', 'stick', 'bucket'))
FIXED_FRAME = 'base_link'

Transform = tuple[str, str, tuple[float, float, float], tuple[float, float, float, float]]


def about_minus_y(angle: float) -> tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) of a turn by ``angle`` about -y (the URDF joints' axis)."""
    return (0.0, -math.sin(0.5 * angle), 0.0, math.cos(0.5 * angle))


def frame_transforms(p: MachineParams, q: Sequence[float]) -> list[Transform]:
    """(parent, child, translation, rotation) of each URDF joint at angles ``q`` (boom,
    stick, bucket) and of the fixed tip joint: the joint origins are a1, a2, a3, a4 along
    the parent's x axis."""
    offsets = (p.a1, p.a2, p.a3)
    out: list[Transform] = [(parent, child, (off, 0.0, 0.0), about_minus_y(float(a)))
                            for (_, parent, child), off, a in zip(URDF_CHAIN, offsets, q)]
    out.append(('bucket', 'bucket_tip', (p.a4, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
    return out


def arm_points(p: MachineParams, q: Sequence[float]) -> list[tuple[float, float]]:
    """The arm from the side: O1, O2, O3, O4 and the tip K as (x1, z1) in m."""
    return [(0.0, 0.0)] + [(float(x), float(z)) for x, z in kinematics.joint_positions(p, q)]


def plan_line(p: MachineParams, positions: np.ndarray, max_points: int = 300
              ) -> list[tuple[float, float]]:
    """The tip's planned line: the tip of each planned joint position (rows of
    ``positions``, boom/stick/bucket), thinned to at most ``max_points`` (the last kept)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(pos) == 0:
        return []
    step = max(1, math.ceil(len(pos) / max_points))
    idx = list(range(0, len(pos), step))
    if idx[-1] != len(pos) - 1:
        idx.append(len(pos) - 1)
    sel = pos[idx]
    x, z = kinematics.tip(p, (sel[:, 0], sel[:, 1], sel[:, 2]), xp=np)
    return [(float(a), float(b)) for a, b in zip(np.atleast_1d(x), np.atleast_1d(z))]


class Decimator:
    """Passes at most one sample per ``period`` of the time it is given (wall or sim,
    seconds): :meth:`due` is True for the first sample and then once ``period`` has gone
    by since the last one that passed; time going backwards starts it afresh."""

    def __init__(self, period: float) -> None:
        if not period > 0.0:
            raise ValueError(f'decimation period {period!r} s must be > 0')
        self.period = period
        self.last: float | None = None

    def due(self, now: float) -> bool:
        if self.last is None or now < self.last or now - self.last >= self.period:
            self.last = now
            return True
        return False

    def reset(self) -> None:
        self.last = None


class Trace:
    """The tip's trace: the last ``maxlen`` points at least ``min_step`` m apart, in the order
    of their stamps; a stamp before the last one (a new run, a restarted plant) clears it."""

    def __init__(self, maxlen: int = 2000, min_step: float = 0.005) -> None:
        self.points: deque[tuple[float, float]] = deque(maxlen=maxlen)
        self.min_step = min_step
        self.last_ns: int | None = None
        self.added = self.clears = 0    # points appended and clears, ever (for a view that
        # encodes each point once: live_out.TraceText)

    def add(self, t_ns: int, point: tuple[float, float]) -> bool:
        """Add ``point`` taken at ``t_ns``; True if the trace was cleared first."""
        cleared = self.last_ns is not None and t_ns < self.last_ns
        if cleared:
            self.points.clear()
            self.clears += 1
        self.last_ns = t_ns
        if self.points:
            x, z = self.points[-1]
            if math.hypot(point[0] - x, point[1] - z) < self.min_step:
                return cleared
        self.points.append(point)
        self.added += 1
        return cleared
