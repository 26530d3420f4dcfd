"""The machine's actuator, between the command and the torque that acts on the arm (written
once for the plant, ``excavator offline`` and the compiled batch; :mod:`kernel` re-exports it).

Per joint, at each plant step of length h, in this order (``plant.actuator_*``,
docs/PARAMETERS.md):
the command enters a transport delay of nd = floor(delay / h + 1/2) steps (a queue on the
plant's clock: a delay that is not a multiple of the step acts as the nearest whole number of
steps, a half step rounded up);
the command leaving it passes the dead band b (|u| <= b gives 0, else u − b sign u) and the
torque limit, then a first-order lag of time constant T, discretised exactly for a command
held over the step (y ← u + a (y − u), a = exp(−h / T)), its change in one step bounded by
the rate limit · h. The lag's value at the end of the step acts over the step. The queue
starts full of the torque acting at the start (:func:`kernel.actuator_hold`); while those
are in flight the arm is locked at rest (:func:`kernel.machine_period`). Delay and lag
both 0: the ideal torque source, the command acts as it is (no limits, no dead band).
"""
from __future__ import annotations

from math import copysign, exp, floor

from .kernel_slots import A_DEAD, A_DTAU, A_LAG, A_LEN, A_ND, A_ON, A_TLIM

#: the pack of the ideal torque source
IDEAL = (0.0,) * A_LEN


def actuator_pack(delay: float, lag: float, rate, limit, dead, h: float) -> tuple:
    """The actuator's constants for plant steps of ``h`` [s]: ``delay``, ``lag`` [s], per joint
    ``rate`` [N m/s], ``limit`` [N m], ``dead`` [N m] (:data:`A_LEN` floats)."""
    if delay == 0.0 and lag == 0.0:
        return IDEAL
    return ((1.0, float(floor(delay / h + 0.5)), exp(-h / lag) if lag > 0.0 else 0.0)
            + tuple(float(r) * h for r in rate) + tuple(float(x) for x in limit)
            + tuple(float(x) for x in dead))


def actuator_fill(ap, buf, y0, y1, y2):
    """The delay's queue ``buf`` (>= 3 nd floats) full of the torque (y0, y1, y2)."""
    for i in range(int(ap[A_ND])):
        buf[3 * i] = y0
        buf[3 * i + 1] = y1
        buf[3 * i + 2] = y2


def actuator_joint(ap, j, u, y):
    """Joint j's torque at the end of the step from the delayed command u and the torque y at
    its start: dead band, torque limit, lag, rate limit."""
    b = ap[A_DEAD + j]
    if b > 0.0:
        u = 0.0 if abs(u) <= b else u - copysign(b, u)
    lim = ap[A_TLIM + j]
    if not (-lim <= u <= lim):
        u = copysign(lim, u)
    yn = u + ap[A_LAG] * (y - u)
    r = ap[A_DTAU + j]
    if yn > y + r:
        yn = y + r
    elif yn < y - r:
        yn = y - r
    return yn


def actuator_step(ap, buf, k, u, y):
    """The torque acting over plant step ``k`` (0, 1, ... since the queue was filled) under
    the command ``u`` received for it, from the torque ``y`` acting over the step before;
    ``buf``: the delay's queue (ring of nd commands, updated in place)."""
    if ap[A_ON] == 0.0:
        return u
    nd = int(ap[A_ND])
    d0, d1, d2 = u[0], u[1], u[2]
    if nd > 0:
        i = 3 * (k % nd)
        d0, d1, d2 = buf[i], buf[i + 1], buf[i + 2]
        buf[i] = u[0]
        buf[i + 1] = u[1]
        buf[i + 2] = u[2]
    return (actuator_joint(ap, 0, d0, y[0]), actuator_joint(ap, 1, d1, y[1]),
            actuator_joint(ap, 2, d2, y[2]))


# -- the actuator as the law is told it --------------------------------------------------------
def told_actuator(c) -> tuple:
    """(delay, lag) of the machine's actuator as the law uses them: a law with a discrete
    layer (ASMC, ``slope_margin`` > 0) uses what it is told; the others (the paper's) ignore
    it."""
    if c.law == 'asmc' and c.slope_margin > 0.0:
        return c.actuator_delay, c.actuator_lag
    return 0.0, 0.0
