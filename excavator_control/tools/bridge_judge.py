"""The judging of ``excavator bridge check``: what the probe recorded of a machine's bridge
against the contract (docs/BRIDGE.md), a pure function of the samples and the commands sent,
every time an argument; the pass/fail table and its JSON."""
from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Any, Sequence

from ..core import interfaces as itf
from ..core.identify import DELAYS, ActuatorFit, fit_actuator

NODE_NAME = 'bridge_check'
#: phase lengths [s]: hold, step, back (to the held pose, with the identified actuator), stop
HOLD_S, STEP_S, BACK_S, STOP_S = 1.0, 2.5, 1.5, 1.0
#: the identification is taken when the model explains the torque to this share of its RMS
#: variation (the effort; the motion's torque is noisier)
FIT_RESIDUAL = {'effort': 0.2, 'motion': 0.5}
#: the identification's window: from this long before the step to this long after it [s]
FIT_BEFORE_S, FIT_AFTER_S = 0.2, 1.5
#: a machine whose stamps do not advance in this time is taken to wait for a first command
NO_FLOW_S = 0.5
#: the check stops commanding when a joint leaves the pose where it began by more than this
#: [rad]; after the commands stop the arm must stay this close to where it was
MAX_MOVE = 0.05
#: ... or moves faster than this [rad/s]
MAX_RATE = 0.5
HOLD_TOL = 0.02          # the arm must stay this close to θ0 while held [rad]
RESPONSE = (0.5, 1.5)    # joint motion / step
RATE_TOL = 0.05          # relative error of the state rate
LATE_SHARE = 0.001       # share of state intervals allowed beyond the stale limit
STAMP_RATE_TOL = 0.01    # stamps must advance at 1 ± this s per s of wall time
#: stamps within this of this host's wall clock are taken to be in it (system time, or a
#: synchronised clock); further off, a clock of the machine's own (e.g. time since boot)
SAME_CLOCK_S = 3600.0
MAX_AGE = 0.05           # same clock: a state may be this old on arrival [s] ...
MAX_AHEAD = 0.02         # ... and stamped this far ahead of arrival [s]
DEAD_PERIODS = 2.0       # median state -> command applied, in periods
COMMANDED = ('hold', 'step', 'identify', 'back')    # the phases the check commands


# -- records ---------------------------------------------------------------------------------
@dataclass
class Sample:
    """One /joint_states message as it arrived."""

    mono: float                   # arrival, steady clock [s]
    wall: float                   # arrival, this host's wall clock [s]
    stamp_ns: int
    names: tuple[str, ...]
    q: tuple[float, ...] | None   # our joints in order (None: unusable, see ``problem``)
    qd: tuple[float, ...] | None
    effort: tuple[float, ...] | None   # None: no effort in the message
    problem: str = ''
    phase: str = ''


@dataclass
class Sent:
    """One test command."""

    mono: float                   # published, steady clock [s]
    answers_ns: int               # stamp of the state it answered
    tau: tuple[float, ...]
    phase: str


@dataclass
class Row:
    check: str
    ok: bool | None               # None: not run
    measured: str
    limit: str = ''
    reason: str = ''

    @property
    def result(self) -> str:
        return {True: 'pass', False: 'FAIL', None: 'skip'}[self.ok]


@dataclass
class Recording:
    """What the probe saw and did; the input of :func:`judge`."""

    joints: tuple[str, ...]
    period: float
    stale_periods: int
    step: float
    samples: list[Sample] = field(default_factory=list)
    sent: list[Sent] = field(default_factory=list)
    phases: dict[str, tuple[float, float]] = field(default_factory=dict)   # name -> [t0, t1)
    publishers: list[dict[str, Any]] = field(default_factory=list)     # of /joint_states
    command_readers: list[dict[str, Any]] = field(default_factory=list)
    command_writers: list[str] = field(default_factory=list)            # other nodes
    matched_readers: int = 0
    waits_for_command: bool = False
    commanded: str = ''           # '' = commanded; else why not
    aborted: str = ''             # why the check stopped commanding early
    hold_pose: tuple[float, ...] | None = None
    assumed: tuple[float, float] = (0.0, 0.0)   # (delay, lag) the HOLD was designed for
    actuator: ActuatorFit | None = None         # identified from the step phase
    actuator_from: str = ''                     # 'effort' or 'motion'
    actuator_problem: str = ''                  # why it was not identified


def our_values(names: Sequence[str], position: Sequence[float], velocity: Sequence[float],
               effort: Sequence[float], joints: Sequence[str]) -> tuple:
    """(q, q̇, effort, problem) of ``joints`` from one JointState, mapped by name; extra
    names are ignored; problem = '' or why the state cannot be used."""
    names = list(names)
    if len(set(names)) != len(names):
        return None, None, None, 'duplicate names'
    missing = [j for j in joints if j not in names]
    if missing:
        return None, None, None, f'missing {", ".join(missing)}'
    n = len(names)
    if len(position) != n or len(velocity) != n or len(effort) not in (0, n):
        return None, None, None, (f'{n} names, {len(position)} positions, {len(velocity)} '
                                  f'velocities, {len(effort)} efforts')
    idx = [names.index(j) for j in joints]
    q = tuple(float(position[i]) for i in idx)
    qd = tuple(float(velocity[i]) for i in idx)
    eff = tuple(float(effort[i]) for i in idx) if len(effort) else None
    if not all(math.isfinite(x) for x in q + qd + (eff or ())):
        return None, None, None, 'non-finite values'
    return q, qd, eff, ''


# -- the actuator (pure) ---------------------------------------------------------------------
def motion_torque(samples: Sequence[Sample], inverse: Any) -> tuple[list, list]:
    """(arrival times, torque) the motion shows: ``inverse(θ, θ̇, θ̈)`` (the nominal model's
    D0 θ̈ + C0 θ̇ + G0 + B0) with θ̈ the rate's slope over the stamps, averaged over 5
    states (centred: no delay)."""
    import numpy as np
    s = [x for x in samples if x.q is not None]
    t = np.array([x.stamp_ns for x in s], dtype=float) / itf.NS_PER_S
    qd = np.array([x.qd for x in s])
    if len(s) < 10 or np.any(np.diff(t) <= 0.0):
        return [], []
    qdd = np.gradient(qd, t, axis=0)
    k = np.ones(5) / 5.0
    qdd = np.stack([np.convolve(qdd[:, j], k, mode='same') for j in range(3)], axis=1)
    return ([x.mono for x in s[2:-2]],
            [inverse(x.q, x.qd, tuple(a)) for x, a in zip(s[2:-2], qdd[2:-2])])


def identify(rec: Recording, inverse: Any = None) -> None:
    """Fit the actuator (:func:`..core.identify.fit_actuator`) to the commands and the
    torque of the step phase, from the effort the states report, else (``inverse`` given)
    from the motion; sets ``rec.actuator`` or ``rec.actuator_problem``."""
    t_step = rec.phases.get('step')
    if t_step is None or not rec.sent or rec.aborted:
        rec.actuator_problem = rec.aborted or 'no step phase'
        return
    t0 = t_step[0] - FIT_BEFORE_S
    t1 = min(t_step[1], t_step[0] + FIT_AFTER_S, rec.sent[-1].mono)
    if rec.sent[0].mono > t0 - DELAYS[-1]:
        rec.actuator_problem = 'the commands before the step were too short to fit'
        return
    states = [s for s in rec.samples if s.q is not None and t0 - 0.05 <= s.mono <= t1]
    if states and all(s.effort is not None for s in states):
        # when each torque was seen: its stamp on this host's steady clock (the earliest
        # arrival's offset), not its arrival, which the state's own transport delays
        off = min(s.mono - s.stamp_ns / itf.NS_PER_S for s in states)
        how, t_y, y = ('effort', [s.stamp_ns / itf.NS_PER_S + off for s in states],
                       [s.effort for s in states])
    elif inverse is not None:
        how, (t_y, y) = 'motion', motion_torque(states, inverse)
    else:
        rec.actuator_problem = 'no effort in the states'
        return
    try:
        fit = fit_actuator([c.mono for c in rec.sent], [c.tau for c in rec.sent], t_y, y,
                           t0, t1, free_gain=how == 'motion')
    except ValueError as exc:
        rec.actuator_problem = f'from the {how}: {exc}'
        return
    if fit.residual > FIT_RESIDUAL[how]:
        rec.actuator_problem = (f'from the {how}: the best delay {ms_text(fit.delay)} and lag '
                                f'{ms_text(fit.lag)} leave {100 * fit.residual:.0f} % of the '
                                'torque unexplained')
        return
    rec.actuator, rec.actuator_from = fit, how


def actuator_lines(fit: ActuatorFit) -> str:
    """What to put in the parameter file (and the --set form) for the identified actuator."""
    d, lag = f'{fit.delay:.3f}', f'{fit.lag:.3f}'
    return ('tell the controller, in the parameter file:\n'
            f'/**/controller:\n  ros__parameters:\n    actuator_delay: {d}\n'
            f'    actuator_lag: {lag}\n'
            f'or: --set controller.actuator_delay={d} --set controller.actuator_lag={lag}')


def judge_actuator(rec: Recording) -> Row:
    lim = f'fit residual <= {100 * FIT_RESIDUAL["effort"]:g} % (effort), ' \
        f'{100 * FIT_RESIDUAL["motion"]:g} % (motion)'
    if rec.commanded:
        ok = None if rec.commanded.startswith('--no-command') else False
        return Row('actuator', ok, 'not run', lim, rec.commanded)
    a = rec.actuator
    if a is None:
        return Row('actuator', False, 'not identified', lim,
                   f'the step phase did not identify the actuator: {rec.actuator_problem}')
    return Row('actuator', True, f'delay {ms_text(a.delay)}, lag {ms_text(a.lag)} (from the '
               f'{rec.actuator_from}, residual {100 * a.residual:.1f} %); hold and step for '
               f'{ms_text(rec.assumed[0])} + {ms_text(rec.assumed[1])}', lim)


# -- judging (pure) --------------------------------------------------------------------------
def ms_text(x: float) -> str:
    return f'{1e3 * x:.2f} ms'


def _pct(xs: Sequence[float], p: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(p * len(s)))]


def _timing_window(rec: Recording) -> list[Sample]:
    """States whose timing is judged: while listening, or while commanded if the machine
    waited for a first command."""
    phases = ('hold', 'step') if rec.waits_for_command else ('listen', 'hold', 'step')
    w = [s for s in rec.samples if s.phase in phases]
    if rec.waits_for_command and w:      # from the first state after the first command
        t_cmd = rec.sent[0].mono if rec.sent else math.inf
        w = [s for s in w if s.mono > t_cmd]
    return w


def judge_publishers(rec: Recording) -> list[Row]:
    pubs = rec.publishers
    names = ', '.join(p['node'] for p in pubs) or 'none'
    if not pubs:
        row = Row('publisher', False, 'none', 'exactly one',
                  f'no publisher of {itf.JOINT_STATES}')
    elif len(pubs) > 1:
        row = Row('publisher', False, f'{len(pubs)}: {names}', 'exactly one',
                  f'{len(pubs)} nodes publish {itf.JOINT_STATES} ({names}): the controller '
                  'takes every publisher for the machine')
    else:
        row = Row('publisher', True, names, 'exactly one')
    rows = [row]
    # one commander per machine (docs/FAULTS.md): nothing else publishes the commands
    others = ', '.join(rec.command_writers)
    rows.append(Row('no other commander', not others, others or 'none', 'none but the check',
                    f'{others} also publish(es) {itf.COMMANDS}: a controller refuses to '
                    'activate, or holds, while another commander is on the graph'
                    if others else ''))
    if pubs:
        q = ', '.join(f'{p["node"]}: {p["reliability"].lower()} {p["durability"].lower()}'
                      for p in pubs)
        note = ('' if all(p['reliability'] == 'RELIABLE' for p in pubs)
                else ' (best effort: realtime only, lockstep needs reliable)')
        rows.append(Row('qos /joint_states', True, q + note, 'any (realtime)'))
    readers = rec.command_readers
    problems = [f'{r["node"]}: {r["problem"]}' for r in readers if r['problem']]
    desc = ', '.join(f'{r["node"]}: {r["reliability"].lower()} {r["durability"].lower()}'
                     for r in readers) or 'none'
    if not readers:
        rows.append(Row('qos commands', False, 'no subscriber', 'reliable or best effort, '
                        'volatile', f'nobody subscribes to {itf.COMMANDS}'))
    elif problems:
        rows.append(Row('qos commands', False, desc, 'reliable or best effort, volatile',
                        'incompatible with the controller\'s writer (reliable, volatile): '
                        + '; '.join(problems) + ': it would never receive a command'))
    else:
        rows.append(Row('qos commands', True, desc, 'reliable or best effort, volatile'))
    return rows


def judge_names(rec: Recording) -> Row:
    lim = f'{", ".join(rec.joints)} once each'
    if not rec.samples:
        return Row('joint names', False, 'no state', lim, f'no state on {itf.JOINT_STATES}')
    problems: dict[str, int] = {}
    for s in rec.samples:
        if s.problem:
            problems[s.problem] = problems.get(s.problem, 0) + 1
    extras = sorted({n for s in rec.samples for n in s.names} - set(rec.joints))
    published = ', '.join(rec.samples[-1].names) or '(none)'
    measured = f'[{published}]' + (f'; extra, ignored: {", ".join(extras)}'
                                   if extras and not problems else '')
    if problems:
        n = sum(problems.values())
        return Row('joint names', False, measured, lim,
                   f'{n} of {len(rec.samples)} states unusable: '
                   + '; '.join(f'{k} ({v})' for k, v in problems.items()))
    return Row('joint names', True, measured, lim)


def judge_timing(rec: Recording) -> list[Row]:
    w = _timing_window(rec)
    h = rec.period
    stale = rec.stale_periods * h
    if len(w) < 10:
        why = f'only {len(w)} states to judge'
        return [Row('rate', False, why, f'{1 / h:g} Hz ± {100 * RATE_TOL:g} %', why),
                Row('jitter', False, why, '', why)]
    t = [s.mono for s in w]
    iv = [b - a for a, b in zip(t, t[1:])]
    rate = len(iv) / (t[-1] - t[0])
    ok = abs(rate * h - 1.0) <= RATE_TOL
    rows = [Row('rate', ok, f'{rate:.1f} Hz ({len(w)} states)',
                f'{1 / h:g} Hz ± {100 * RATE_TOL:g} % (loop.period {ms_text(h)})',
                '' if ok else f'{rate:.1f} Hz, the controller runs at {1 / h:g} Hz: publish '
                'at 1 / loop.period or set loop.period to the machine\'s period')]
    dev99 = _pct([abs(x - h) for x in iv], 0.99)
    late = [x for x in iv if x > stale]
    allowed = int(LATE_SHARE * len(iv))
    ok = dev99 <= h and len(late) <= allowed
    measured = (f'interval std {ms_text(statistics.pstdev(iv))}, p99 |dev| {ms_text(dev99)}, '
                f'max {ms_text(max(iv))}; {len(late)} beyond {ms_text(stale)}')
    reason = ''
    if dev99 > h:
        reason = f'1 % of the intervals are off the period by more than {ms_text(dev99)}'
    if len(late) > allowed:
        reason = (reason + '; ' if reason else '') + (
            f'{len(late)} intervals (up to {ms_text(max(late))}) beyond the controller\'s stale '
            f'limit {rec.stale_periods} x {ms_text(h)}: each is a HOLD')
    rows.append(Row('jitter', ok, measured, f'p99 |dev| <= {ms_text(h)}, <= {allowed} beyond '
                    f'{ms_text(stale)}', reason))
    return rows


def judge_stamps(rec: Recording) -> Row:
    w = _timing_window(rec)
    if len(w) < 10:
        return Row('stamps', False, f'only {len(w)} states', '', f'only {len(w)} states to judge')
    st = [s.stamp_ns for s in w]
    back = sum(1 for a, b in zip(st, st[1:]) if b <= a)
    rate = (st[-1] - st[0]) / itf.NS_PER_S / (w[-1].mono - w[0].mono)
    offsets = [s.stamp_ns / itf.NS_PER_S - s.wall for s in w]
    off = statistics.median(offsets)
    reasons = []
    if back:
        reasons.append(f'{back} stamps at or before the previous one (the controller rejects '
                       'them)')
    if abs(rate - 1.0) > STAMP_RATE_TOL:
        reasons.append(f'the stamps advance {rate:.4f} s per s of wall time')
    if abs(off) < SAME_CLOCK_S:
        ages = [-o for o in offsets]
        old, ahead = _pct(ages, 0.99), -min(ages)
        clock = (f"this host's wall clock, offset {ms_text(off)}; age on arrival median "
                 f'{ms_text(statistics.median(ages))}, p99 {ms_text(old)}')
        if old > MAX_AGE:
            reasons.append(f'stamps in the past: states arrive {ms_text(old)} after their stamp '
                           f'(p99; limit {ms_text(MAX_AGE)}): stamp when the joints are read, '
                           'with a synchronised clock')
        if ahead > MAX_AHEAD:
            reasons.append(f'stamps in the future: up to {ms_text(ahead)} ahead of this host\'s '
                           'wall clock')
    else:
        clock = f'a clock of its own, offset {off:.3f} s from this host\'s wall clock'
    measured = (f'{clock}; {"monotonic" if not back else f"{back} not increasing"}, '
                f'rate {rate:.5f}')
    return Row('stamps', not reasons, measured, f'increasing; rate 1 ± {STAMP_RATE_TOL:g}; '
               f'wall clock: age <= {ms_text(MAX_AGE)}', '; '.join(reasons))


def _mean_q(samples: Sequence[Sample], t0: float, t1: float) -> tuple | None:
    qs = [s.q for s in samples if s.q is not None and t0 <= s.mono < t1]
    if not qs:
        return None
    return tuple(sum(q[j] for q in qs) / len(qs) for j in range(3))


def judge_commands(rec: Recording) -> list[Row]:
    """hold, latency, response, stop."""
    names = ('hold', 'latency', 'response', 'commands stop')
    if rec.commanded:
        ok = None if rec.commanded.startswith('--no-command') else False
        return [Row(n, ok, 'not run', '', rec.commanded) for n in names]
    rows = []
    q0 = rec.hold_pose
    # hold: every phase the check commanded (the step's and the way back are within the step)
    held = [s for s in rec.samples if s.phase in COMMANDED and s.q is not None]
    if not held or q0 is None:
        rows.append(Row('hold', False, 'no state while held', f'<= {1e3 * HOLD_TOL:g} mrad',
                        'no state arrived while the check held the arm'))
    else:
        dev = max(abs(s.q[j] - q0[j]) for s in held for j in range(3))
        ok = dev <= HOLD_TOL and not rec.aborted
        reason = rec.aborted or ('' if ok else f'the arm left the held pose by {1e3 * dev:.1f} '
                                 'mrad: is the command applied to the right joints, in the '
                                 'order of joints, in N m?')
        rows.append(Row('hold', ok, f'max |θ - θ0| {1e3 * dev:.2f} mrad over {len(held)} states',
                        f'<= {1e3 * HOLD_TOL:g} mrad', reason))
    rows.append(_judge_latency(rec))
    # response to the step
    t_hold, t_step = rec.phases.get('hold'), rec.phases.get('step')
    before = _mean_q(rec.samples, t_hold[1] - 0.3, t_hold[1]) if t_hold else None
    after = _mean_q(rec.samples, t_step[1] - 0.3, t_step[1]) if t_step else None
    lim = f'{RESPONSE[0]:g}-{RESPONSE[1]:g} x {1e3 * rec.step:g} mrad'
    if before is None or after is None or rec.aborted:
        rows.append(Row('response', False, 'not measured', lim,
                        rec.aborted or 'no state at the end of the hold or of the step'))
    else:
        ratio = [(a - b) / rec.step for a, b in zip(after, before)]
        bad = [f'{j}: {r:.2f}' for j, r in zip(rec.joints, ratio)
               if not RESPONSE[0] <= r <= RESPONSE[1]]
        rows.append(Row('response', not bad, 'moved ' + ', '.join(
            f'{r:.2f}' for r in ratio) + ' x step', lim,
            '' if not bad else 'the joints did not follow a step of the held pose as '
            'expected (' + ', '.join(bad) + ')'))
    rows.append(_judge_stop(rec))
    return rows


def _judge_latency(rec: Recording) -> Row:
    h = rec.period
    lim = f'median <= {DEAD_PERIODS:g} periods, p99 <= {rec.stale_periods}'
    states = [s for s in rec.samples if s.q is not None]
    if not rec.sent:
        return Row('latency', False, 'no command sent', lim, 'no command was sent')
    if all(s.effort is None for s in states):
        return Row('latency', False, 'no effort in /joint_states', lim,
                   'the states carry no effort: the contract asks for the torque being '
                   'applied, the latency cannot be seen')
    first: dict[tuple, int] = {}
    for i, c in enumerate(rec.sent):
        first.setdefault(c.tau, i)
    seen: dict[int, Sample] = {}
    for s in states:                       # the first state showing each command
        i = first.get(s.effort) if s.effort is not None else None
        if i is not None and i not in seen and s.mono > rec.sent[i].mono:
            seen[i] = s
    if len(seen) >= 0.5 * len(first):
        dead = [(seen[i].stamp_ns - rec.sent[i].answers_ns) / itf.NS_PER_S for i in seen]
        trip = [seen[i].mono - rec.sent[i].mono for i in seen]
        how = f'effort echoes {len(seen)} of {len(first)} commands'
    elif rec.actuator is not None and rec.actuator_from == 'effort':
        # an actuator between the command and the torque (the machine's, the controller is
        # told of it): its dead time is the latency, found by the fit
        a = rec.actuator
        return Row('latency', True, f'the effort follows the commands through an actuator: '
                   f'dead time {ms_text(a.delay)} ({a.delay / h:.1f} periods), lag '
                   f'{ms_text(a.lag)} (see actuator: tell the controller)', lim)
    else:                                  # measured torque: the step's edges
        dead, trip = [], []
        t_step = rec.phases.get('step')
        on = [c for c in rec.sent if c.phase == 'step']
        if t_step and on:
            c0 = on[0]
            prev = [s for s in states if s.mono <= c0.mono and s.effort is not None]
            base = prev[-1].effort if prev else None
            jump = [abs(a - b) for a, b in zip(c0.tau, rec.sent[rec.sent.index(c0) - 1].tau)]
            for s in states:
                if base is not None and s.mono > c0.mono and s.effort is not None and all(
                        abs(e - b) >= 0.5 * d for e, b, d in zip(s.effort, base, jump) if d):
                    dead.append((s.stamp_ns - c0.answers_ns) / itf.NS_PER_S)
                    trip.append(s.mono - c0.mono)
                    break
        how = 'effort moved by half the step'
        if not dead:
            return Row('latency', False, 'effort does not follow the commands', lim,
                       'no state\'s effort showed a command applied (echoed or half the '
                       'step): is the effort the torque being applied?')
    med, p99 = statistics.median(dead), _pct(dead, 0.99)
    ok = med <= DEAD_PERIODS * h + 1e-9 and p99 <= rec.stale_periods * h + 1e-9
    measured = (f'state stamp -> applied: median {ms_text(med)} ({med / h:.2f} periods), p99 '
                f'{ms_text(p99)}; command -> state round trip median '
                f'{ms_text(statistics.median(trip))} ({how})')
    return Row('latency', ok, measured, lim, '' if ok else
               f'a command is applied {med / h:.2f} periods (median) after the state it '
               f'answers, {p99 / h:.2f} (p99)')


def _judge_stop(rec: Recording) -> Row:
    h = rec.period
    t = rec.phases.get('stop')
    lim = f'states go on; arm within {1e3 * MAX_MOVE:g} mrad'
    if t is None or not rec.sent:
        return Row('commands stop', False, 'not run', lim, 'the stop phase did not run')
    w = [s for s in rec.samples if s.phase == 'stop']
    last = rec.sent[-1]
    start = [s for s in rec.samples if s.q is not None and s.mono <= t[0]]
    rate = len(w) / (t[1] - t[0])
    if len(w) < 0.5 * (t[1] - t[0]) / h:
        return Row('commands stop', False, f'{rate:.1f} Hz after the last command', lim,
                   f'the machine published {len(w)} states in the {t[1] - t[0]:g} s after the '
                   'commands stopped: it must go on (the controller answers states)')
    q1 = start[-1].q if start else None
    qs = [s for s in w if s.q is not None]
    move = max((abs(s.q[j] - q1[j]) for s in qs for j in range(3)), default=0.0) if q1 else 0.0
    speed = max((abs(x) for s in qs for x in s.qd), default=0.0)
    shown = [i for i, s in enumerate(qs) if s.effort == last.tau]
    changed = [s for s in qs[shown[0]:] if s.effort != last.tau] if shown else []
    if not any(s.effort is not None for s in qs):
        what = 'no effort published'
    elif not shown:
        what = 'the effort never showed the last command'
    elif not changed:
        what = 'kept applying the last command'
    else:
        what = (f'torque changed {ms_text(changed[0].mono - last.mono)} after the last command '
                f'(its own watchdog?) to [{", ".join(f"{x:.4g}" for x in changed[-1].effort)}] '
                'N m')
    ok = move <= MAX_MOVE
    return Row('commands stop', ok, f'{what}; moved {1e3 * move:.2f} mrad, up to {speed:.3f} '
               f'rad/s in {t[1] - t[0]:g} s; {rate:.0f} Hz', lim,
               '' if ok else f'the arm moved {1e3 * move:.1f} mrad after the commands stopped: '
               'the machine must hold it when its commands stop (brake or close the valves)')


def judge(rec: Recording) -> list[Row]:
    """Every row of the table, in order."""
    return (judge_publishers(rec) + [judge_names(rec)] + judge_timing(rec)
            + [judge_stamps(rec)] + judge_commands(rec) + [judge_actuator(rec)])


def format_table(rows: Sequence[Row], head: str = '') -> str:
    w = max(len(r.check) for r in rows)
    lines = [head] if head else []
    lines.append(f'{"check":<{w}}  result  measured  [limit]')
    for r in rows:
        lines.append(f'{r.check:<{w}}  {r.result:<6}  {r.measured}'
                     + (f'  [{r.limit}]' if r.limit else ''))
    failed = [r for r in rows if r.ok is False]
    lines.append(f'result: {"FAIL" if failed else "pass"}'
                 + (f' ({len(failed)} of {len(rows)} checks failed)' if failed else ''))
    for r in failed:
        lines.append(f'  {r.check}: {r.reason}')
    return '\n'.join(lines)


def report_json(rows: Sequence[Row], rec: Recording) -> dict[str, Any]:
    return {'result': 'fail' if any(r.ok is False for r in rows) else 'pass',
            'period': rec.period, 'joints': list(rec.joints),
            'publishers': rec.publishers, 'command_readers': rec.command_readers,
            'waits_for_command': rec.waits_for_command, 'states': len(rec.samples),
            'commands_sent': len(rec.sent),
            'actuator': None if rec.actuator is None else {
                'delay': rec.actuator.delay, 'lag': rec.actuator.lag,
                'from': rec.actuator_from, 'residual': rec.actuator.residual},
            'assumed_actuator': {'delay': rec.assumed[0], 'lag': rec.assumed[1]},
            'rows': [{'check': r.check, 'result': r.result, 'measured': r.measured,
                      'limit': r.limit, 'reason': r.reason} for r in rows]}
