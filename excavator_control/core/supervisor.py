"""The controller's supervisor: RUN / HOLD, watchdog and stamp decisions, pure and clock-free.

:class:`Supervisor` is updated with time as an argument (``t_ns``: a state's stamp,
``now_ns``: a steady clock) and answers each event with a :class:`Decision`: step the law,
answer with the hold torque, publish HOLD output, resync, restart, or reject, with the
reason; its tracking guard holds when the law loses the arm, and another commander of the
machine refuses the activation or holds. Its state is explicit and resettable; the rules are
in docs/FAULTS.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Sequence

from .interfaces import NS_PER_S
from .params import GuardParams, ParameterError

#: the end of a latched guard HOLD: a stamp no machine reaches
GUARD_LATCHED_NS = 2**63 - 1
#: largest stamp of a builtin_interfaces/Time (int32 sec, nanosec < 1e9)
MAX_STAMP_NS = (2**31 - 1) * NS_PER_S + NS_PER_S - 1
#: default floor of the lockstep watchdog [s]: the lockstep plant's wall-clock pace is not
#: bounded (2 CPUs, 7 s paper_smc run: 22 gaps > 3 ms, up to 4.3 ms; docs/FAULTS.md)
LOCKSTEP_MIN_S = 0.05
#: default floor of the realtime watchdog [s]: a host without realtime scheduling delays
#: states by up to ~10 ms under load (docs/FAULTS.md); at the plan's top joint speed
#: (0.37 rad/s) the arm moves 7 mrad in 20 ms on the last command
REALTIME_MIN_S = 0.02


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

    Lockstep: at most ``max_step_ns`` after the last accepted state. Realtime: at most
    ``max_step_ns`` ahead of the machine's clock as its states tell it (the largest
    ``stamp - arrival`` of the accepted states), so lost states do not lock the controller
    out while a stamp from the future is refused. Two refused states in a row that agree
    with each other (within ``max_step_ns``) while the controller holds re-anchor the gate
    there (a stepped clock, or a stray state that had moved it; docs/FAULTS.md).
    """

    def __init__(self, max_step_ns: int, realtime: bool) -> None:
        self.max_step_ns = max_step_ns
        self.realtime = realtime
        self.reset()

    def reset(self) -> None:
        self.last_ns: int | None = None       # stamp of the last accepted state
        self.offset_ns: int | None = None     # realtime: max(stamp - arrival) of accepted
        self._refused: int | None = None      # key of the last state refused as ahead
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


class Action(str, Enum):
    NONE = 'none'                  # nothing to publish
    REJECT = 'reject'              # the state is not used: count ``reason``, log ``detail``
    STEP = 'step'                  # step the law (after start / resync when asked)
    HOLD = 'hold'                  # answer the state with the hold torque (law frozen)
    HOLD_OUTPUT = 'hold_output'    # publish HOLD output (no state to answer) at ``t_ns``
    DEACTIVATE = 'deactivate'      # the activation is refused after all: back to inactive


@dataclass(frozen=True)
class Decision:
    """What to do now. ``entered``: this event entered HOLD (report ``event``, begin the
    hold at the last pose); STEP with ``start``: realtime activation (``ControllerCore.start``
    first); with ``resync``: re-synchronise the reference first (blend after ``held_ns`` of
    HOLD); ``resumed``: HOLD (or a finished lockstep run) was left, ``event`` says how."""

    action: Action
    reason: str = ''
    detail: str = ''
    entered: bool = False
    start: bool = False
    resync: bool = False
    resumed: bool = False
    restart: bool = False
    held_ns: int = 0
    t_ns: int | None = None
    event: dict | None = None


NOTHING = Decision(Action.NONE)


def watchdog_timeout_ns(period_ns: int, stale_periods: int, floor_s: float) -> int:
    """The watchdog's deadline after the last valid state: ``stale_periods`` periods, at
    least ``floor_s`` (``watchdog.lockstep_min`` / ``watchdog.realtime_min``; 0: none)."""
    return max(stale_periods * period_ns, int(round(floor_s * NS_PER_S)))


class Supervisor:
    """RUN / HOLD of one controller, from the states, the steady clock and the emergency stop.

    ``period_ns``: the control period; ``lockstep``: the plant waits for each answer (stamps
    follow period by period; the watchdog is disarmed after the final state ``end_ns``);
    ``lockstep_min`` / ``realtime_min``: the watchdog's floor in each mode [s, within
    [0, 1]]. The node calls :meth:`on_state` for every state that passed the message checks
    (:meth:`reject` for those that did not), :meth:`check` at :meth:`wake_ns`,
    :meth:`set_estop`, :meth:`on_commanders` with the other publishers of the commands, and
    the lifecycle methods; after each law step :meth:`track` with its tracking error (the
    tracking guard: ``guard`` with ``velocity_max``, the plan's limits)."""

    def __init__(self, period_ns: int, stale_periods: int, position_min: Sequence[float],
                 position_max: Sequence[float], lockstep: bool, end_ns: int | None = None,
                 lockstep_min: float = LOCKSTEP_MIN_S, realtime_min: float = REALTIME_MIN_S,
                 guard: GuardParams | None = None,
                 velocity_max: Sequence[float] | None = None) -> None:
        for name, value in (('watchdog.lockstep_min', lockstep_min),
                            ('watchdog.realtime_min', realtime_min)):
            if not (isinstance(value, (int, float)) and math.isfinite(value)
                    and 0.0 <= value <= 1.0):
                raise ParameterError(f'{name} must be within [0, 1] s, got {value}')
        self.period_ns = period_ns
        self.lockstep = lockstep
        self.end_ns = end_ns
        self.floor_s = float(lockstep_min if lockstep else realtime_min)
        self.gate = StampGate(stale_periods * period_ns, realtime=not lockstep)
        self.configure(stale_periods, position_min, position_max, guard, velocity_max)
        self.reset()

    def configure(self, stale_periods: int, position_min: Sequence[float],
                  position_max: Sequence[float], guard: GuardParams | None = None,
                  velocity_max: Sequence[float] | None = None) -> None:
        """The parameters that may change at run time (the mode is kept; ``guard`` None or
        not enabled: no tracking guard; else ``velocity_max``, the plan's, is needed)."""
        self.timeout_ns = watchdog_timeout_ns(self.period_ns, stale_periods, self.floor_s)
        self.gate.max_step_ns = stale_periods * self.period_ns
        self.position_min = tuple(position_min)
        self.position_max = tuple(position_max)
        self.guard = guard if guard is not None and guard.enabled else None
        if self.guard is not None and velocity_max is None:
            raise ValueError('the tracking guard needs the plan\'s velocity_max')
        self.rate_max = (tuple(self.guard.velocity_factor * v for v in velocity_max)
                         if self.guard is not None else ())

    def reset(self) -> None:
        """Back to the state of a new supervisor (counters included)."""
        self.gate.reset()
        self.mode = Mode.WAITING
        self.reason = 'no state yet'
        self.estop = False
        self.active = False                 # lifecycle: commands only once activated
        self.armed = False                  # watchdog: from the first valid state ...
        self.ended = False                  # ... until the final state (lockstep)
        self.started = False                # the first state after activation came
        self.last_state_ns: int | None = None   # steady time of the last valid state
        self.accepted_ns: int | None = None     # stamp of the last valid state
        self.last_ns: int | None = None         # stamp of the last state the law answered
        self.q: tuple | None = None             # pose of the last valid state
        self.qd: tuple = (0.0, 0.0, 0.0)
        self.unusable = 0                   # states rejected since the last valid one
        self.unusable_since_ns = 0
        self.last_reject = ''
        self.hold_since_ns: int | None = None
        self.hold_answers = 0               # states answered with the hold torque, this HOLD
        self.next_hold_ns = 0               # when HOLD output is next due
        self.holds = self.hold_answered = self.resumes = self.restarts = self.estops = 0
        self.stale_latency_max_ns = 0       # last valid state -> watchdog HOLD, at most
        self.state_gap_max_ns = 0           # steady time between two valid states, at most
        self.state_late_max_ns = 0          # realtime: a valid state late against the gate
        self.error_over = [0, 0, 0]         # guard: consecutive law steps beyond error_max
        self.rate_over = [0, 0, 0]          # ... and beyond velocity_factor * velocity_max
        self.guard_until_ns: int | None = None   # the guard's HOLD lasts until this stamp
        self.guard_reason = ''
        self.guard_holds = 0
        self.guard_trips = 0                # guard HOLDs since activation (max_holds: latched)
        self.others: tuple[str, ...] = ()   # the other commanders of the machine, by name
        self.commander_holds = self.refusals = 0
        self.refused = ''                   # why the last activation was refused ('' none)

    # -- lifecycle ----------------------------------------------------------------------
    def activate(self, others: Sequence[str] = ()) -> str:
        """The next valid state starts the controller (realtime: the plan there); ``others``:
        the other commanders of the machine now. Returns why the activation is refused ('':
        active): realtime, another commander is there (lockstep: reported only, the plant
        takes only the answer labelled with its state's stamp)."""
        self.others = tuple(others)
        if self.others and not self.lockstep:
            self.refusals += 1
            self.refused = f'activation refused: {self._commander_reason()}'
            return self.refused
        self.active = True
        self.started = False
        self.refused = ''
        self.guard_until_ns = None          # the operator decided: a latched guard HOLD ends
        self.guard_trips = 0
        return ''

    def deactivate(self) -> None:
        """No commands, so no watchdog either."""
        self.active = False
        self.armed = False

    def cleanup(self) -> None:
        """The law's state was reset: no stamp history, started anew."""
        self.last_ns = None
        self.started = False

    # -- events ---------------------------------------------------------------------------
    def reject(self, now_ns: int, reason: str, detail: str) -> Decision:
        """A state that cannot be used (``reason``: the counter's key)."""
        self.unusable += 1
        if self.unusable == 1:
            self.unusable_since_ns = now_ns
        self.last_reject = f'{reason}: {detail}'
        return Decision(Action.REJECT, reason, detail)

    def on_commanders(self, now_ns: int, others: Sequence[str]) -> Decision:
        """``others``: the other publishers of the commands (node names; empty: none), polled
        at a low rate. Realtime and active: one appearing before the first state since the
        activation (nothing commanded yet) refuses the activation after all (DEACTIVATE); one
        appearing later holds (HOLD output now, states answered with the hold torque) until
        none is left (RUN again on the next valid state). Lockstep or inactive: only noted.
        ``reason`` says the change (empty: none)."""
        others = tuple(others)
        if others == self.others:
            return NOTHING
        self.others = others
        if not others:
            return Decision(Action.NONE, 'no other commander')
        why = self._commander_reason()
        if self.lockstep or not self.active:
            return Decision(Action.NONE, why)
        if not self.started:
            self.refusals += 1
            self.refused = f'activation refused: {why}'
            return Decision(Action.DEACTIVATE, self.refused)
        if self._hold(why, now_ns):
            self.commander_holds += 1
            return self._hold_output(now_ns, entered=True)
        return Decision(Action.NONE, why)                  # already holding: the reason now

    def _commander_reason(self) -> str:
        return 'another commander: ' + ', '.join(self.others)

    def limit_violation(self, q: Sequence[float]) -> str | None:
        for j, (lo, x, hi) in enumerate(zip(self.position_min, q, self.position_max)):
            if not lo <= x <= hi:
                return f'joint {j} at {x:.4g} rad outside its limits [{lo:.4g}, {hi:.4g}]'
        return None

    def on_state(self, t_ns: int, now_ns: int, q: Sequence[float],
                 qd: Sequence[float]) -> Decision:
        """A state stamped ``t_ns`` arrived at ``now_ns`` (steady) and passed the message
        checks: reject it (stamps), answer it with the hold torque, or step the law."""
        holding = self.mode == Mode.HOLD
        last = self.last_ns
        restart = False
        if last is not None and t_ns <= last:
            if not holding and not self.ended:
                return self.reject(now_ns, 'backwards' if t_ns < last else 'duplicate',
                                   f'stamp {t_ns} ns after {last} ns')
            restart = True          # a restarted plant: the resync resets the stamp history
        if not restart:
            why = self.gate.check(t_ns, now_ns, holding)
            if why:
                return self.reject(now_ns, 'stamp_jump', why)
        gate = self.gate
        gate.accept(t_ns, now_ns, restart)
        if self.armed:
            if gate.offset_ns is not None:
                self.state_late_max_ns = max(self.state_late_max_ns,
                                             gate.offset_ns - (t_ns - now_ns))
            if self.last_state_ns is not None:
                self.state_gap_max_ns = max(self.state_gap_max_ns, now_ns - self.last_state_ns)
        self.accepted_ns = t_ns
        self.unusable = 0
        self.last_state_ns = now_ns
        self.q, self.qd = tuple(q), tuple(qd)
        self.armed = True
        if restart:
            self.guard_until_ns = None      # a new machine: the guard's HOLD is over
        bad = ('emergency stop' if self.estop else self._commander_reason()
               if self.others and not self.lockstep else self.limit_violation(q))
        if not bad and self.guard_until_ns is not None:
            if holding and t_ns < self.guard_until_ns:
                bad = self.guard_reason     # the guard's HOLD goes on: braking the arm
            else:
                self.guard_until_ns = None
        if bad:
            entered = self._hold(bad, now_ns)
            self.hold_answers += 1
            self.hold_answered += 1
            self.next_hold_ns = now_ns + self.period_ns
            return Decision(Action.HOLD, bad, entered=entered,
                            event=self._hold_event(now_ns) if entered else None)
        self.mode, self.reason = Mode.RUN, 'resumed' if holding else 'tracking'
        if not self.started:
            self.started = True
            if not self.lockstep:       # the plan starts here, from the measured state
                self.hold_since_ns = None
                return self._step(t_ns, Decision(Action.STEP, start=True))
        if not (holding or restart):
            return self._step(t_ns, Decision(Action.STEP))
        # lockstep: no state answered in HOLD and this one follows the last answered one:
        # the plant's time did not move and the (ignored) HOLD output did not act
        go_on = (self.lockstep and not restart and self.hold_answers == 0
                 and last is not None and t_ns == last + self.period_ns)
        held = 0 if self.hold_since_ns is None else now_ns - self.hold_since_ns
        self.hold_since_ns = None
        self.resumes += 1
        self.restarts += restart
        event = {'at': now_ns / NS_PER_S, 'stamp_ns': t_ns, 'held_s': held / NS_PER_S,
                 'restart': restart, 'resynced': not go_on}
        return self._step(t_ns, Decision(Action.STEP, 'resumed', resync=not go_on,
                                         resumed=True, restart=restart, held_ns=held,
                                         event=event))

    def track(self, t_ns: int, now_ns: int, e: Sequence[float],
              qd: Sequence[float]) -> Decision:
        """The tracking guard after a law step on the state ``t_ns`` (tracking error ``e``,
        measured rate ``qd``): HOLD (the state answered with the hold torque instead) when a
        joint was beyond ``error_max`` or ``velocity_factor * velocity_max`` for ``periods``
        consecutive steps; the HOLD lasts ``hold_s`` of the machine's time at least, the
        ``max_holds``-th since activation until the next activation."""
        g = self.guard
        if g is None or self.mode != Mode.RUN:
            return NOTHING
        why = None
        for j in range(3):
            self.error_over[j] = self.error_over[j] + 1 if abs(e[j]) > g.error_max[j] else 0
            self.rate_over[j] = self.rate_over[j] + 1 if abs(qd[j]) > self.rate_max[j] else 0
            if why is None and self.error_over[j] >= g.periods:
                why = (f'tracking guard: joint {j} tracking error {e[j]:.4g} rad beyond '
                       f'{g.error_max[j]:.4g} rad for {g.periods} periods')
            elif why is None and self.rate_over[j] >= g.periods:
                why = (f'tracking guard: joint {j} at {qd[j]:.4g} rad/s, beyond '
                       f'{g.velocity_factor:g} x velocity_max = {self.rate_max[j]:.4g} rad/s '
                       f'for {g.periods} periods')
        if why is None:
            return NOTHING
        self.guard_holds += 1
        self.guard_trips += 1
        until = t_ns + int(round(g.hold_s * NS_PER_S))
        if self.guard_trips >= g.max_holds:
            # the law lost the arm again: it will not track this machine
            until = GUARD_LATCHED_NS
            why += f'; held until deactivated (guard HOLD {self.guard_trips} since activation)'
        self._hold(why, now_ns)
        self.guard_until_ns = until
        self.guard_reason = why
        self.hold_answers += 1
        self.hold_answered += 1
        return Decision(Action.HOLD, why, entered=True, event=self._hold_event(now_ns))

    def _step(self, t_ns: int, d: Decision) -> Decision:
        self.last_ns = t_ns
        if self.lockstep and self.end_ns is not None and t_ns >= self.end_ns:
            self.ended = True
            self.armed = False      # the plant's last state: its exit is no fault
        else:
            self.ended = False
        return d

    def stale(self, now_ns: int) -> bool:
        """The watchdog's deadline has passed (the node takes queued states, then
        :meth:`check`s)."""
        return (self.mode != Mode.HOLD and self.armed
                and now_ns - self.last_state_ns > self.timeout_ns)

    def wake_ns(self) -> int | None:
        """When :meth:`check` must run next (None: no deadline)."""
        if self.mode == Mode.HOLD:
            return self.next_hold_ns
        if self.armed:
            return self.last_state_ns + self.timeout_ns + 1000
        if self.unusable and self.active:
            return self.unusable_since_ns + self.timeout_ns + 1000
        return None

    def check(self, now_ns: int) -> Decision:
        """The watchdog and the HOLD output's cadence at ``now_ns``: HOLD when no valid state
        came for the deadline (or states come and none was ever usable: nothing is commanded
        without a pose, the reason says why); in HOLD, HOLD output when no state was answered
        for a period."""
        if self.mode == Mode.HOLD:
            return self._hold_output(now_ns) if now_ns >= self.next_hold_ns else NOTHING
        why = (f'{self.unusable} state(s) received but not usable, the last: '
               f'{self.last_reject}' if self.unusable else '')
        if self.stale(now_ns):
            since = now_ns - self.last_state_ns
            self.stale_latency_max_ns = max(self.stale_latency_max_ns, since)
            self._hold(f'no valid /joint_states for {since / NS_PER_S:.3f} s (limit '
                       f'{self.timeout_ns / NS_PER_S:.3f} s)' + (f'; {why}' if why else ''),
                       now_ns)
            return self._hold_output(now_ns, entered=True)
        if self.unusable and self.active and not self.armed and \
                now_ns - self.unusable_since_ns > self.timeout_ns:
            self._hold(f'no usable /joint_states for '
                       f'{(now_ns - self.unusable_since_ns) / NS_PER_S:.3f} s (limit '
                       f'{self.timeout_ns / NS_PER_S:.3f} s): {self.unusable} state(s), the '
                       f'last: {self.last_reject}', now_ns)
            return self._hold_output(now_ns, entered=True)
        return NOTHING

    def set_estop(self, on: bool, now_ns: int) -> Decision:
        """``/emergency_stop``: true holds at once (HOLD output now); false releases (RUN
        again on the next valid state). ``reason`` is empty when nothing changed."""
        if on == self.estop:
            return NOTHING
        self.estop = on
        if not on:
            return Decision(Action.NONE, 'emergency stop released')
        self.estops += 1
        if self._hold('emergency stop', now_ns):
            return self._hold_output(now_ns, entered=True)
        return Decision(Action.NONE, 'emergency stop')        # already holding

    # -- HOLD -------------------------------------------------------------------------------
    def _hold(self, reason: str, now_ns: int) -> bool:
        """Enter (or stay in) HOLD; True if it was entered now."""
        self.reason = reason
        if self.mode == Mode.HOLD:
            return False
        self.mode = Mode.HOLD
        self.holds += 1
        self.hold_since_ns = now_ns
        self.hold_answers = 0
        self.next_hold_ns = now_ns + self.period_ns
        self.error_over, self.rate_over = [0, 0, 0], [0, 0, 0]
        return True

    def _machine_ns(self, now_ns: int) -> int | None:
        """The machine's time at ``now_ns`` as the controller estimates it: the last valid
        state's stamp plus the steady time since it arrived."""
        if self.accepted_ns is None:
            return None
        return self.accepted_ns + max(0, now_ns - self.last_state_ns)

    def _hold_event(self, now_ns: int) -> dict:
        """The report of a HOLD entered at ``now_ns`` (steady s, like ``last_state``)."""
        since = None if self.last_state_ns is None else now_ns - self.last_state_ns
        return {'n': self.holds, 'reason': self.reason, 'at': now_ns / NS_PER_S,
                'last_state': (None if self.last_state_ns is None
                               else self.last_state_ns / NS_PER_S),
                'since_state_ms': None if since is None else since / 1e6,
                'stamp_ns': self.last_ns, 'machine_ns': self._machine_ns(now_ns), 'q': self.q}

    def _hold_output(self, now_ns: int, entered: bool = False) -> Decision:
        """HOLD output is due (or HOLD was just entered): at the machine time estimated from
        the last valid state; nothing to publish without a pose or while inactive."""
        if not entered:
            nxt = self.next_hold_ns + self.period_ns
            self.next_hold_ns = nxt if nxt > now_ns else now_ns + self.period_ns
        event = self._hold_event(now_ns) if entered else None
        if self.q is None or not self.active or self.accepted_ns is None:
            return Decision(Action.NONE, self.reason, entered=entered, event=event)
        return Decision(Action.HOLD_OUTPUT, self.reason, entered=entered,
                        t_ns=self._machine_ns(now_ns), event=event)
