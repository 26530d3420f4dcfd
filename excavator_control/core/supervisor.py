"""The controller's supervisor: RUN / HOLD decisions, pure and clock-free.

The node calls :meth:`Supervisor.on_state` for every *valid* state (after the
message checks), :meth:`Supervisor.check` from its wall-clock watchdog timer, and
:meth:`Supervisor.set_estop` from ``/emergency_stop``. ``now`` is always an
argument (seconds of a steady clock), so tests step synthetic time.

HOLD is entered at once on an emergency stop or a joint outside its limits, and
when no valid state came for ``stale_periods`` control periods. In HOLD the
controller commands the safe output (``ControllerParams.hold_output``) and
freezes ∫s, Ks and Ê. HOLD is left only on a fresh valid state inside the
limits with the emergency stop released; the controller then re-synchronises
the reference (see :meth:`excavator_control.core.controller.ControllerCore.resync`).
"""
from __future__ import annotations

from enum import Enum
from typing import Sequence

from .interfaces import NS_PER_S

#: largest stamp of a builtin_interfaces/Time (int32 sec, nanosec < 1e9)
MAX_STAMP_NS = (2**31 - 1) * NS_PER_S + NS_PER_S - 1


def stamp_problem(sec: int, nanosec: int) -> str | None:
    """Why (sec, nanosec) is not a valid ROS time (None if it is): a negative sec, or a
    nanosec of a second or more, is no point in time any clock of the loop can have."""
    if sec < 0:
        return f'negative stamp (sec = {sec})'
    if nanosec >= NS_PER_S:
        return f'nanosec = {nanosec} is not below 1e9'
    return None


def step_problem(t_ns: int, last_ns: int | None, max_step_ns: int) -> str | None:
    """Why a state stamped ``t_ns`` is too far ahead of the last accepted one (None if it is
    not): the controller integrates its law over the step, so a step beyond the watchdog's
    limit is a stamp error (a valid state that late would have met a HOLD first)."""
    if last_ns is not None and t_ns - last_ns > max_step_ns:
        return (f'stamp {t_ns} ns is {(t_ns - last_ns) / NS_PER_S:.6g} s after the last '
                f'accepted state (at most {max_step_ns / NS_PER_S:.6g} s)')
    return None


class StampGate:
    """Which stamps may be integrated: a state too far ahead is refused, never integrated.

    Lockstep: at most ``max_step_ns`` after the last accepted state (the plant's states
    follow each other period by period). Realtime: at most ``max_step_ns`` ahead of the
    machine's clock as its states tell it — the largest ``stamp - arrival`` (steady
    clock, ns) of the accepted states — so states lost on the way (a gap in the stamps that
    the wall clock also saw) do not lock the controller out, while a stamp from the future
    is refused however many states came before it. Two refused states in a row that agree
    with each other (within ``max_step_ns``; lockstep: their stamps, realtime: their
    ``stamp - arrival``) while the controller holds are accepted and the gate re-anchored
    there: the machine's clock stepped, or one stray state (an old stamp taken for a
    restarted machine) had moved the gate off the machine's time; the machine's own states
    agree with each other, so the loop goes on after two of them. The price: two agreeing
    states from elsewhere can move it too, while it holds (the blends then bound how fast
    the reference moves, and the machine's next state takes it back the same way).
    """

    def __init__(self, max_step_ns: int, realtime: bool) -> None:
        self.max_step_ns = max_step_ns
        self.realtime = realtime
        self.last_ns: int | None = None       # stamp of the last accepted state
        self.offset_ns: int | None = None     # realtime: max(stamp - arrival) of accepted
        self._refused: int | None = None      # offset of the last state refused as ahead
        self._reanchor = False

    def check(self, t_ns: int, now_ns: int, holding: bool) -> str | None:
        """Why the state stamped ``t_ns``, arrived at ``now_ns``, must not be used (None:
        it may)."""
        if self.last_ns is None:
            return None
        if not self.realtime:
            why = step_problem(t_ns, self.last_ns, self.max_step_ns)
            key = t_ns
        else:
            key = t_ns - now_ns
            ahead = key - self.offset_ns
            why = None if ahead <= self.max_step_ns else (
                f'stamp {t_ns} ns is {ahead / NS_PER_S:.6g} s ahead of the machine\'s clock '
                f'as its states tell (at most {self.max_step_ns / NS_PER_S:.6g} s)')
        if why is None:
            self._refused = None
            return None
        prev, self._refused = self._refused, key
        if holding and prev is not None and abs(key - prev) <= self.max_step_ns:
            self._reanchor = True                  # the clock stepped, or a stray state
            return None                            # set it back: re-anchored
        return why

    def accept(self, t_ns: int, now_ns: int, restart: bool = False) -> None:
        """The state was used (``restart``: a restarted machine, its clock anew)."""
        self.last_ns = t_ns
        if self.realtime:
            off = t_ns - now_ns
            if self.offset_ns is None or restart or self._reanchor:
                self.offset_ns = off
            elif off > self.offset_ns:
                self.offset_ns = off
        self._reanchor = False
        self._refused = None


class Mode(str, Enum):
    WAITING = 'waiting'     # no state yet (or no trajectory): nothing is commanded
    RUN = 'run'
    HOLD = 'hold'


class Supervisor:
    """Decides RUN or HOLD from state arrivals, limits and the emergency stop."""

    def __init__(self, period: float, stale_periods: int, position_min: Sequence[float],
                 position_max: Sequence[float]) -> None:
        self.timeout = period * stale_periods
        self.position_min = tuple(position_min)
        self.position_max = tuple(position_max)
        self.mode = Mode.WAITING
        self.reason = 'no state yet'
        self.estop = False
        self.last_state: float | None = None
        self.holds = 0

    def _hold(self, reason: str) -> None:
        if self.mode != Mode.HOLD:
            self.holds += 1
        self.mode = Mode.HOLD
        self.reason = reason

    def limit_violation(self, q: Sequence[float]) -> str | None:
        for j, (lo, x, hi) in enumerate(zip(self.position_min, q, self.position_max)):
            if not lo <= x <= hi:
                return f'joint {j} at {x:.4g} rad outside its limits [{lo:.4g}, {hi:.4g}]'
        return None

    def set_estop(self, on: bool) -> None:
        self.estop = on
        if on:
            self._hold('emergency stop')

    def on_state(self, now: float, q: Sequence[float]) -> str:
        """A valid state arrived: 'run', 'resume' (leaving HOLD: re-sync first) or 'hold'."""
        self.last_state = now
        if self.estop:
            self._hold('emergency stop')
            return 'hold'
        bad = self.limit_violation(q)
        if bad:
            self._hold(bad)
            return 'hold'
        if self.mode == Mode.HOLD:
            self.mode, self.reason = Mode.RUN, 'resumed'
            return 'resume'
        self.mode, self.reason = Mode.RUN, 'tracking'
        return 'run'

    def check_unusable(self, now: float, since: float, why: str) -> Mode:
        """States arrive but none could be used since ``since`` (steady s) and none was valid
        before: HOLD (nothing is commanded without a pose) with ``why`` as the reason, so the
        node says so instead of waiting silently; returns the mode."""
        if now - since > self.timeout:
            self._hold(f'no usable /joint_states for {now - since:.3f} s (limit '
                       f'{self.timeout:.3f} s): {why}')
        return self.mode

    def check(self, now: float, why: str = '') -> Mode:
        """Watchdog: HOLD if the state is stale; returns the mode. ``why``: what the node
        knows of the states it could not use (e.g. the last rejection), added to the reason."""
        if self.last_state is not None and now - self.last_state > self.timeout:
            self._hold(f'no valid /joint_states for {now - self.last_state:.3f} s '
                       f'(limit {self.timeout:.3f} s)' + (f'; {why}' if why else ''))
        return self.mode
