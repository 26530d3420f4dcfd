"""``excavator bridge check``: does a machine's bridge keep the contract of docs/BRIDGE.md?

``excavator bridge check [--params FILE] [--set key=value ...] [--joints a,b,c] [--duration S]
[--timeout S] [--step RAD] [--no-command] [--json]`` runs against whatever publishes
``/joint_states`` on the domain (the controller must not run: the check commands the
machine itself) and prints a pass/fail table; exit status 0 if every check passed, 1 if one
failed (each failure says why), 2 on a usage error. ``--params`` is the run's parameter file
(``excavator params`` output) or a preset: the period, ``stale_periods``, the joints, the
machine and the hold gains come from it.

What it does, in this order:

1. **listen** ``--duration`` seconds (default 2) without commanding: the publisher(s) of
   /joint_states and their QoS, the joint names, the rate, jitter and stamps. A machine that
   publishes only once and waits for a first command (our plant in realtime) is listened to
   for 0.5 s, and its timing is judged while it is commanded.
2. **hold** (1 s): the check answers every state with the controller's HOLD output
   'pose' (``ControllerCore.hold_torque``) on the pose θ0 where
   the check began: nominal gravity G0(θ) (``controller.nominal_g`` · G of ``machine``)
   plus the PD ``hold_kp`` (θ0 − θ) − ``hold_kd`` θ̇, within ``controller.torque_limit``;
   no soil compensation (the bucket must be out of the soil) and no learned terms. The arm
   must stay within 20 mrad of θ0.
3. **step** (1.5 s): the same hold around θ0 + ``--step`` (default 0.005 rad on every
   joint: a torque step of ``hold_kp`` · step = 10, 5, 1 kN m with the default gains). Each
   joint must move by 0.5-1.5 × step. The latency is measured here too: the contract's
   effort is the torque being applied, so the first state whose effort equals a command
   shows that it was applied (or, if the effort never echoes the commands, as on a machine
   that measures its torque, the first state whose effort moved by half the step).
4. **stop** (1 s): no command. The machine must go on publishing and keep the arm within
   50 mrad of where it was; the table says what it did (kept the last command, or its own
   watchdog changed the torque after so many ms).

While it commands, the check stops at once (and goes on with 4.) if a joint leaves θ0 by
more than 50 mrad or moves faster than 0.5 rad/s. It never commands when our joints are
missing from /joint_states, when another node publishes /effort_controller/commands or no
subscriber of the commands matches the controller's writer.

The judging (:func:`judge`) is a pure function of the recorded samples and the commands
sent, with every time an argument; the node (:class:`_Probe`) only records.

``excavator bridge arm|disarm [--node /controller]``: the lifecycle transitions of the
controller (configure + activate, deactivate), as ``ros2 lifecycle set`` does them;
``excavator bridge estop [--release]``: ``true`` (``false``) on /emergency_stop, as ``ros2
topic pub --once`` would; for a virtual environment without the ros2 command line.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

from ..core import interfaces as itf
from ..core.params import RunConfig, load_preset, parse_set

NODE_NAME = 'bridge_check'
#: phase lengths [s]
HOLD_S, STEP_S, STOP_S = 1.0, 1.5, 1.0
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


# -- judging (pure) --------------------------------------------------------------------------
def _ms(x: float) -> str:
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
                f'{1 / h:g} Hz ± {100 * RATE_TOL:g} % (loop.period {_ms(h)})',
                '' if ok else f'{rate:.1f} Hz, the controller runs at {1 / h:g} Hz: publish '
                'at 1 / loop.period or set loop.period to the machine\'s period')]
    dev99 = _pct([abs(x - h) for x in iv], 0.99)
    late = [x for x in iv if x > stale]
    allowed = int(LATE_SHARE * len(iv))
    ok = dev99 <= h and len(late) <= allowed
    measured = (f'interval std {_ms(statistics.pstdev(iv))}, p99 |dev| {_ms(dev99)}, '
                f'max {_ms(max(iv))}; {len(late)} beyond {_ms(stale)}')
    reason = ''
    if dev99 > h:
        reason = f'1 % of the intervals are off the period by more than {_ms(dev99)}'
    if len(late) > allowed:
        reason = (reason + '; ' if reason else '') + (
            f'{len(late)} intervals (up to {_ms(max(late))}) beyond the controller\'s stale '
            f'limit {rec.stale_periods} x {_ms(h)}: each is a HOLD')
    rows.append(Row('jitter', ok, measured, f'p99 |dev| <= {_ms(h)}, <= {allowed} beyond '
                    f'{_ms(stale)}', reason))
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
        clock = (f"this host's wall clock, offset {_ms(off)}; age on arrival median "
                 f'{_ms(statistics.median(ages))}, p99 {_ms(old)}')
        if old > MAX_AGE:
            reasons.append(f'stamps in the past: states arrive {_ms(old)} after their stamp '
                           f'(p99; limit {_ms(MAX_AGE)}): stamp when the joints are read, '
                           'with a synchronised clock')
        if ahead > MAX_AHEAD:
            reasons.append(f'stamps in the future: up to {_ms(ahead)} ahead of this host\'s '
                           'wall clock')
    else:
        clock = f'a clock of its own, offset {off:.3f} s from this host\'s wall clock'
    measured = (f'{clock}; {"monotonic" if not back else f"{back} not increasing"}, '
                f'rate {rate:.5f}')
    return Row('stamps', not reasons, measured, f'increasing; rate 1 ± {STAMP_RATE_TOL:g}; '
               f'wall clock: age <= {_ms(MAX_AGE)}', '; '.join(reasons))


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
    # hold
    held = [s for s in rec.samples if s.phase == 'hold' and s.q is not None]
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
    measured = (f'state stamp -> applied: median {_ms(med)} ({med / h:.2f} periods), p99 '
                f'{_ms(p99)}; command -> state round trip median {_ms(statistics.median(trip))}'
                f' ({how})')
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
        what = (f'torque changed {_ms(changed[0].mono - last.mono)} after the last command '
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
            + [judge_stamps(rec)] + judge_commands(rec))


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
            'rows': [{'check': r.check, 'result': r.result, 'measured': r.measured,
                      'limit': r.limit, 'reason': r.reason} for r in rows]}


# -- the probe (rclpy) -------------------------------------------------------------------------
def _qos_text(qos: Any) -> dict[str, str]:
    from rclpy.qos import DurabilityPolicy, LivelinessPolicy, ReliabilityPolicy
    return {'reliability': ReliabilityPolicy(qos.reliability).name,
            'durability': DurabilityPolicy(qos.durability).name,
            'liveliness': LivelinessPolicy(qos.liveliness).name}


def command_reader_problem(reader: Any, writer: Any) -> str:
    """Why a reader's QoS cannot match ``writer`` (the controller's command writer), or ''."""
    from rclpy.qos import DurabilityPolicy, LivelinessPolicy, ReliabilityPolicy

    def ns(d: Any) -> float:                # 0 (the default) and 2^63 - 1: infinite
        return math.inf if d.nanoseconds in (0, 2 ** 63 - 1) else d.nanoseconds
    out = []
    if reader.reliability == ReliabilityPolicy.RELIABLE and \
            writer.reliability != ReliabilityPolicy.RELIABLE:
        out.append('requests reliable')
    if reader.durability == DurabilityPolicy.TRANSIENT_LOCAL and \
            writer.durability != DurabilityPolicy.TRANSIENT_LOCAL:
        out.append('requests transient_local durability')
    if ns(reader.deadline) < ns(writer.deadline):
        out.append(f'requests a deadline of {reader.deadline.nanoseconds / 1e9:g} s')
    if reader.liveliness == LivelinessPolicy.MANUAL_BY_TOPIC and \
            writer.liveliness != LivelinessPolicy.MANUAL_BY_TOPIC:
        out.append('requests manual_by_topic liveliness')
    if ns(reader.liveliness_lease_duration) < ns(writer.liveliness_lease_duration):
        out.append('requests a liveliness lease')
    return ', '.join(out)


class _Probe:
    """The node that listens, commands and records (see the module docstring)."""

    def __init__(self, cfg: RunConfig, joints: tuple[str, ...], step: float,
                 command: bool, namespace: str = '') -> None:
        import rclpy
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from ..core.controller import build_controller
        from ..nodes.common import STREAM_QOS
        from ..core.params import SoilParams
        c = cfg.controller.replace(hold_output='pose')
        self.rec = Recording(joints, cfg.loop.period, c.stale_periods, step)
        # the controller's HOLD output 'pose', without soil and with no learned terms
        self.core = build_controller(cfg.machine, SoilParams(form='none'), cfg.planner, c)
        self.command = command
        self.phase = ''
        self.target: tuple | None = None
        self.writer_qos = STREAM_QOS
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(NODE_NAME, namespace=namespace, context=self.context)
        # best effort: takes reliable and best-effort publishers alike
        self.node.create_subscription(
            JointState, itf.JOINT_STATES, self._on_state,
            QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.pub = self.node.create_publisher(Float64MultiArray, itf.COMMANDS, STREAM_QOS)
        self._msg = Float64MultiArray
        from rclpy.experimental import EventsExecutor
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)

    # -- callbacks ---------------------------------------------------------------------------
    def _on_state(self, msg: Any) -> None:
        mono, wall = time.monotonic(), time.time()
        q, qd, eff, problem = our_values(msg.name, msg.position, msg.velocity, msg.effort,
                                         self.rec.joints)
        s = Sample(mono, wall, msg.header.stamp.sec * itf.NS_PER_S + msg.header.stamp.nanosec,
                   tuple(msg.name), q, qd, eff, problem, self.phase)
        self.rec.samples.append(s)
        if self.target is not None and q is not None:
            self._answer(s)

    def _answer(self, s: Sample) -> None:
        q0 = self.rec.hold_pose
        dev = max(abs(a - b) for a, b in zip(s.q, q0))
        fast = max(abs(x) for x in s.qd)
        if dev > MAX_MOVE or fast > MAX_RATE:
            self.rec.aborted = (f'stopped commanding: a joint {1e3 * dev:.1f} mrad from the '
                                f'held pose, {fast:.3f} rad/s (limits {1e3 * MAX_MOVE:g} mrad, '
                                f'{MAX_RATE:g} rad/s)')
            self.target = None
            return
        self.core.hold_pose = self.target
        tau = self.core.hold_torque(s.q, s.qd)
        self.pub.publish(self._msg(data=list(tau)))
        self.rec.sent.append(Sent(time.monotonic(), s.stamp_ns, tau, self.phase))

    # -- phases ------------------------------------------------------------------------------
    def spin_for(self, seconds: float, until=None) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end and not (until and until()):
            self.executor.spin_once(timeout_sec=min(0.005, max(0.0, t_end - time.monotonic())))

    def _set_phase(self, name: str) -> None:
        now = time.monotonic()
        if self.phase:
            t0 = self.rec.phases[self.phase][0]
            self.rec.phases[self.phase] = (t0, now)
        self.phase = name
        if name:
            self.rec.phases[name] = (now, math.inf)

    def _graph(self) -> None:
        node, rec = self.node, self.rec
        rec.publishers = [{'node': i.node_name, **_qos_text(i.qos_profile)}
                          for i in node.get_publishers_info_by_topic(itf.JOINT_STATES)
                          if i.node_name != NODE_NAME]
        rec.command_readers = [
            {'node': i.node_name, **_qos_text(i.qos_profile),
             'problem': command_reader_problem(i.qos_profile, self.writer_qos)}
            for i in node.get_subscriptions_info_by_topic(itf.COMMANDS)
            if i.node_name != NODE_NAME]
        rec.command_writers = sorted({i.node_name for i in node.get_publishers_info_by_topic(
            itf.COMMANDS) if i.node_name != NODE_NAME})
        rec.matched_readers = self.pub.get_subscription_count()

    def run(self, duration: float, timeout: float) -> Recording:
        rec = self.rec
        self._set_phase('listen')
        self.spin_for(timeout, until=lambda: bool(rec.samples))
        if not rec.samples:
            self._graph()
            rec.commanded = f'not commanded: no state within --timeout {timeout:g} s'
            self._set_phase('')
            return rec

        def flowing() -> bool:
            return len({s.stamp_ns for s in rec.samples}) >= 3
        self.spin_for(NO_FLOW_S, until=flowing)
        rec.waits_for_command = not flowing()
        if not rec.waits_for_command:
            self.spin_for(max(0.0, duration - (time.monotonic() - rec.samples[0].mono)))
        self._graph()
        if not self.command:
            rec.commanded = '--no-command: not commanded'
        elif any(s.problem for s in rec.samples):
            rec.commanded = 'not commanded: the states cannot be used (see joint names)'
        elif rec.command_writers:
            rec.commanded = (f'not commanded: {", ".join(rec.command_writers)} also publishes '
                             f'{itf.COMMANDS}; stop the controller for the check')
        else:
            self.spin_for(2.0, until=lambda: self.pub.get_subscription_count() > 0)
            rec.matched_readers = self.pub.get_subscription_count()
            if not rec.matched_readers:
                rec.commanded = (f'not commanded: no subscriber of {itf.COMMANDS} matched the '
                                 'controller\'s writer (see qos commands)')
        if rec.commanded:
            self._set_phase('')
            return rec
        last = rec.samples[-1]
        rec.hold_pose = last.q
        self.target = last.q
        self._set_phase('hold')
        self._answer(last)                  # a machine that waits for a command starts now
        self.spin_for(HOLD_S, until=lambda: self.target is None)
        if self.target is not None:
            self._set_phase('step')
            self.target = tuple(x + rec.step for x in rec.hold_pose)
            self.spin_for(STEP_S, until=lambda: self.target is None)
        self.target = None
        self._set_phase('stop')
        self.spin_for(STOP_S)
        self._set_phase('')
        return rec

    def close(self) -> None:
        import rclpy
        try:
            self.executor.shutdown()
            self.node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self.context)


# -- lifecycle ---------------------------------------------------------------------------------
def lifecycle(node_name: str, goal: str, timeout: float) -> tuple[bool, str]:
    """Bring the lifecycle node ``node_name`` to ``goal`` ('active' or 'inactive') with
    lifecycle_msgs services; returns (reached, text)."""
    import rclpy
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    name = '/' + node_name.strip('/')
    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('bridge_lifecycle', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        get = node.create_client(GetState, f'{name}/get_state')
        change = node.create_client(ChangeState, f'{name}/change_state')
        t_end = time.monotonic() + timeout

        def call(client: Any, request: Any) -> Any:
            if not client.wait_for_service(timeout_sec=max(0.0, t_end - time.monotonic())):
                raise TimeoutError(f'{client.srv_name}: no such service within {timeout:g} s')
            fut = client.call_async(request)
            executor.spin_until_future_complete(fut, timeout_sec=max(
                0.0, t_end - time.monotonic()))
            if not fut.done():
                raise TimeoutError(f'{client.srv_name}: no answer within {timeout:g} s')
            return fut.result()
        steps = {'unconfigured': ('configure', Transition.TRANSITION_CONFIGURE),
                 'inactive': ('activate', Transition.TRANSITION_ACTIVATE),
                 'active': ('deactivate', Transition.TRANSITION_DEACTIVATE)}
        done = []
        for _ in range(3):
            state = call(get, GetState.Request()).current_state.label
            if state == goal:
                return True, f'{name}: {state}' + (f' ({", ".join(done)})' if done else '')
            if goal == 'active' and state not in ('unconfigured', 'inactive') or \
                    goal == 'inactive' and state not in ('active', 'unconfigured'):
                return False, f'{name}: {state}, cannot reach {goal} from there'
            label, tid = steps[state]
            ok = call(change, ChangeState.Request(transition=Transition(id=tid))).success
            if not ok:
                return False, f'{name}: {label} failed in state {state} (see its log)'
            done.append(label)
        return False, f'{name}: not {goal} after {", ".join(done)}'
    except TimeoutError as exc:
        return False, str(exc)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def emergency_stop(on: bool, timeout: float, namespace: str = '') -> tuple[bool, str]:
    """Publish ``on`` on /emergency_stop (std_msgs/Bool, reliable, volatile) once a subscriber
    has matched, and wait until every subscriber has acknowledged it."""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Bool
    from ..nodes.common import reliable_qos
    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('bridge_estop', namespace=namespace, context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        pub = node.create_publisher(Bool, itf.ESTOP, reliable_qos(10))
        t_end = time.monotonic() + timeout
        while pub.get_subscription_count() == 0 and time.monotonic() < t_end:
            executor.spin_once(timeout_sec=0.02)
        n = pub.get_subscription_count()
        if not n:
            return False, f'{itf.ESTOP}: no subscriber within {timeout:g} s'
        pub.publish(Bool(data=on))
        acked = pub.wait_for_all_acked(Duration(seconds=max(0.1, t_end - time.monotonic())))
        what = 'true (HOLD)' if on else 'false (released: RUN on the next valid state)'
        return acked, (f'{itf.ESTOP}: {what} to {n} subscriber(s)'
                       + ('' if acked else ', not acknowledged by all'))
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


# -- command line ----------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest='action', required=True, metavar='ACTION')
    c = sub.add_parser('check', help='check a bridge against the contract (docs/BRIDGE.md)')
    c.add_argument('--params', default=None, metavar='FILE',
                   help='the run\'s parameter file (excavator params) or a preset name: '
                   'loop.period, controller.stale_periods, joints, machine, hold gains')
    c.add_argument('--set', action='append', metavar='KEY=VALUE', help='override a parameter')
    c.add_argument('--joints', default=None,
                   help='comma-separated joint names in command order (default: '
                   'controller.joints)')
    c.add_argument('--duration', type=float, default=2.0,
                   help='seconds to listen before commanding (default 2)')
    c.add_argument('--timeout', type=float, default=10.0,
                   help='seconds to wait for a /joint_states publisher and its first state')
    c.add_argument('--step', type=float, default=0.005,
                   help='step of the held pose [rad] (default 0.005, at most 0.02)')
    c.add_argument('--no-command', action='store_true',
                   help='only listen: no hold, step, latency or stop checks')
    c.add_argument('--json', action='store_true', help='print the result as JSON')
    for action, goal in (('arm', 'configure and activate'), ('disarm', 'deactivate')):
        a = sub.add_parser(action, help=f'{goal} the controller (lifecycle)')
        a.add_argument('--node', default='/controller', help='the lifecycle node')
        a.add_argument('--timeout', type=float, default=10.0)
    e = sub.add_parser('estop', help=f'{itf.ESTOP} true: the controller HOLDs (--release: '
                       'false)')
    e.add_argument('--release', action='store_true', help='publish false (release)')
    e.add_argument('--timeout', type=float, default=10.0)
    for q in (c, e):
        q.add_argument('--namespace', default='', metavar='NS',
                       help="the loop's namespace (excavator run --namespace; default: none)")


def _config(args: argparse.Namespace) -> RunConfig:
    overrides = parse_set(args.set)
    if args.params:
        return load_preset(args.params, overrides)
    return RunConfig().with_overrides(overrides)


def run(args: argparse.Namespace) -> int:
    from ..nodes.rosenv import ensure_ros_env
    ensure_ros_env(os.environ)
    if args.action in ('arm', 'disarm'):
        ok, text = lifecycle(args.node, 'active' if args.action == 'arm' else 'inactive',
                             args.timeout)
        print(text, file=sys.stdout if ok else sys.stderr)
        return 0 if ok else 1
    if args.action == 'estop':
        ok, text = emergency_stop(not args.release, args.timeout, args.namespace)
        print(text, file=sys.stdout if ok else sys.stderr)
        return 0 if ok else 1
    cfg = _config(args)
    joints = tuple(j.strip() for j in args.joints.split(',')) if args.joints else \
        tuple(cfg.controller.joints)
    if len(joints) != 3 or len(set(joints)) != 3 or not all(joints):
        raise ValueError(f'--joints: expected 3 distinct names, got {list(joints)}')
    if not 0.0 < args.step <= 0.02:
        raise ValueError(f'--step must be in (0, 0.02] rad, got {args.step}')
    if not (args.duration > 0 and args.timeout > 0):
        raise ValueError('--duration and --timeout must be > 0')
    probe = _Probe(cfg, joints, args.step, not args.no_command, namespace=args.namespace)
    try:
        rec = probe.run(args.duration, args.timeout)
    except KeyboardInterrupt:
        print('excavator bridge check: interrupted (no more commands sent)', file=sys.stderr)
        return 130
    finally:
        probe.close()
    rows = judge(rec)
    if args.json:
        print(json.dumps(report_json(rows, rec), indent=1))
    else:
        print(format_table(rows, f'excavator bridge check: {itf.JOINT_STATES} at loop.period '
                           f'{_ms(rec.period)}, joints {", ".join(joints)}'))
    return 1 if any(r.ok is False for r in rows) else 0
