"""The controller node's ROS side: joint_states to (t, θ, θ̇) with the reason of each
rejection, the HOLD output encoder, trajectories refused by their point count before they
are deserialised, the start-up wait, the HOLD/RUN log and reports, /diagnostics, and the
graph's side of "one commander per machine" (docs/FAULTS.md, docs/BRIDGE.md)."""
from __future__ import annotations

import json
import math
import time
from typing import Any, Callable, Sequence

from ..core import interfaces as itf
from ..core.liveview import Decimator
from ..core.supervisor import LOCKSTEP_MIN_S, REALTIME_MIN_S, Action, Mode, stamp_problem
from ..messages.codec import CdrError, JointStateDecoder, decode_trajectory, trajectory_points
from .common import EventLog, IntervalStats
from .ros_params import declare_extra

#: the live view's states per second of their stamps (``view.rate_hz``)
VIEW_RATE_HZ = 50.0
#: the controller node's parameters beyond its dataclasses: name, default, description
EXTRA_PARAMETERS = (
    ('sync.plant', 'plant', f'start-up: the plant node; its {itf.COMMANDS} reader (matched) '
     f'and {itf.JOINT_STATES} writer must be known before subscribing to {itf.JOINT_STATES} '
     f"('' = any {itf.COMMANDS} subscriber)"),
    ('sync.wait_for', (), f'start-up: nodes (recorders) that must be subscribed to '
     f'{itf.COMMANDS} before subscribing to {itf.JOINT_STATES}'),
    ('watchdog.lockstep_min', LOCKSTEP_MIN_S, 'lockstep: the wall-clock watchdog holds after '
     'max(stale_periods * loop.period, this) without a valid state (the lockstep plant\'s '
     'wall-clock pace is not bounded; 0 = stale_periods periods) [s]'),
    ('watchdog.realtime_min', REALTIME_MIN_S, 'realtime: the watchdog holds after '
     'max(stale_periods * loop.period, this) without a valid state (a non-realtime host '
     'delays states by up to ~10 ms under load; 0 = stale_periods periods) [s]'),
    ('view.rate_hz', VIEW_RATE_HZ, f'{itf.JOINT_STATES_THROTTLE}: the valid states read, as '
     'they came, at most this many per second of their stamps, for the live view '
     '(0 = none; <= 1000)'),
    ('autostart', True, 'configure and activate at start (false: wait for the lifecycle '
     'ChangeState service)'),
)


#: the rejection counts on /diagnostics (``rejected_<reason>``)
DIAG_REJECTS = ('names', 'lengths', 'non_finite', 'stamp', 'stamp_jump', 'backwards',
                'duplicate', 'malformed', 'error', 'trajectory', 'estop', 'clock')
#: how often the controller looks at the graph for other commanders [s]: in poll, never on a
#: state's path (and at activation)
COMMANDERS_PERIOD_S = 0.5
#: realtime: the graph is looked at (every start-up check) for this long once the start-up
#: wait is over, before the states are subscribed to: discovery of the other participants
#: takes its time (a second controller, loaded 2-CPU host: 0.5 s after it was ready) [s]
COMMANDERS_SETTLE_S = 1.0


def declare_extras(node: Any) -> dict[str, Any]:
    """Declare :data:`EXTRA_PARAMETERS` on ``node``; their values by name."""
    x = {name: declare_extra(node, name, default, doc) for name, default, doc in EXTRA_PARAMETERS}
    if not 0.0 <= x['view.rate_hz'] <= 1000.0:
        raise ValueError(f"view.rate_hz {x['view.rate_hz']}: must be 0..1000")
    return x


def view_decimator(rate_hz: float) -> Decimator | None:
    """Which states go to :data:`~itf.JOINT_STATES_THROTTLE` (by their stamps, in ns)."""
    return Decimator(itf.seconds_ns(1.0 / rate_hz)) if rate_hz > 0 else None


class Rejected(Exception):
    """A message that must not be used: ``reason`` (the counter's key) and ``detail``."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f'{reason}: {detail}')
        self.reason, self.detail = reason, detail


class StateReader:
    """sensor_msgs/JointState CDR -> (stamp ns, θ, θ̇) of ``joints`` (mapped by name, other
    joints of the machine ignored, as joint_trajectory_controller does), or :class:`Rejected`
    in this order: ``malformed``, ``stamp``, ``names``, ``lengths``, ``non_finite``."""

    def __init__(self, joints: Sequence[str]) -> None:
        self.joints = tuple(joints)
        self._decoder = JointStateDecoder()
        self._names: list[str] | None = None
        self._idx = (0, 1, 2)

    def _map_names(self, names: list[str]) -> None:
        missing = [j for j in self.joints if j not in names]
        twice = [j for j in self.joints if names.count(j) > 1]
        if missing or twice:
            raise Rejected('names', f'joint names {list(names)}: missing {missing}, '
                           f'given twice {twice}')
        self._idx = tuple(names.index(j) for j in self.joints)
        self._names = list(names)

    def read(self, data: bytes) -> tuple[int, tuple, tuple]:
        try:
            sec, nsec, names, pos, vel, eff = self._decoder.decode(data)
        except CdrError as exc:
            raise Rejected('malformed', str(exc)) from None
        bad = stamp_problem(sec, nsec)
        if bad:
            raise Rejected('stamp', bad)
        if names != self._names:
            self._map_names(names)
        n = len(names)
        if len(pos) != n or len(vel) != n or len(eff) not in (0, n):
            raise Rejected('lengths', f'{n} names, {len(pos)} positions, {len(vel)} '
                           f'velocities, {len(eff)} efforts')
        i0, i1, i2 = self._idx
        q = (pos[i0], pos[i1], pos[i2])
        qd = (vel[i0], vel[i1], vel[i2])
        e = (eff[i0] + eff[i1] + eff[i2]) if eff else 0.0
        if not math.isfinite(q[0] + q[1] + q[2] + qd[0] + qd[1] + qd[2] + e):
            raise Rejected('non_finite', f'position {list(q)}, velocity {list(qd)}' +
                           (f', effort {[eff[i0], eff[i1], eff[i2]]}' if eff else ''))
        return sec * itf.NS_PER_S + nsec, q, qd


class ThrottledLog:
    """HOLD/RUN messages ('error' or 'warning'): at most one a second (``force``: always),
    the skipped ones counted and said with the next."""

    def __init__(self, logger: Any) -> None:
        self.logger = logger
        self._next = 0.0
        self._skipped = 0

    def __call__(self, fn: str, now: float, text: str, force: bool = False) -> None:
        if not force:
            if now < self._next:
                self._skipped += 1
                return
            self._next = now + 1.0
        if self._skipped:
            text += f' ({self._skipped} HOLD/RUN messages skipped before this one)'
            self._skipped = 0
        if fn == 'error':             # one call site per severity (rclpy insists)
            self.logger.error(text)
        else:
            self.logger.warning(text)


def read_trajectory(data: bytes, max_points: int):
    """A JointTrajectory's CDR -> JointTrajectoryData, or ValueError (more than
    ``max_points`` points: refused from the count, before it is decoded)."""
    n = trajectory_points(data)
    if n > max_points:
        raise ValueError(f'trajectory has {n} points, more than the limit {max_points}')
    return decode_trajectory(data)


def take_queued(sub: Any, callback: Callable[[bytes], None], limit: int = 1000) -> int:
    """Run ``callback`` on the (raw) messages queued on ``sub`` now (the executor would run
    them next); returns how many there were."""
    n = 0
    while sub is not None and n < limit and sub.handle is not None:
        with sub.handle:
            got = sub.handle.take_message(sub.msg_type, True)
        if got is None:
            break
        callback(got[0])
        n += 1
    return n


def start_up_wait(node: Any, now: float, per_step: Sequence[Any]) -> str:
    """Why the controller must not subscribe to joint_states yet ('' once it may): a
    trajectory, the ``sync.wait_for`` nodes subscribed to the commands, and in lockstep the
    plant's command reader and state writer known and our ``per_step`` writers matched to
    every reader known (after 2 s: the commands by one at least), docs/BRIDGE.md."""
    if node.core.sampler is None:
        return f'waiting for a trajectory on {itf.TRAJECTORY}'
    subs = node.get_subscriptions_info_by_topic(itf.COMMANDS)
    matched = node.cmd_pub.get_subscription_count()
    missing = [n for n in node.wait_for if n not in {i.node_name for i in subs}]
    if missing:
        # a recorder must know us before the loop starts, or it misses the first states
        return f'waiting for {missing} to subscribe to {itf.COMMANDS}'
    if node.sync_plant and node.lockstep:
        # the plant's command reader and its state writer must be known here, so the
        # joint_states reader created next matches the plant's writer at once
        pubs = node.get_publishers_info_by_topic(itf.JOINT_STATES)
        plant = node.sync_plant
        if not any(i.node_name == plant for i in subs) or \
                not any(i.node_name == plant for i in pubs):
            node.plant_seen = None
            return (f'waiting for {plant} (subscriber of {itf.COMMANDS}, publisher of '
                    f'{itf.JOINT_STATES})')
        if node.plant_seen is None:
            node.plant_seen = now
        late = node.unmatched(per_step)
        if late and not (matched >= 1 and now - node.plant_seen > 2.0):
            return f'waiting for our writers to match ({", ".join(late)})'
    elif matched < 1:
        return f'waiting for a subscriber of {itf.COMMANDS}'
    return ''


class HoldRecord:
    """What the controller reports of its HOLDs and resumes: the events (the first and the
    last 100; restarts: the first 100), the torque jump at the last resume, the HOLD output
    published, the log texts."""

    def __init__(self) -> None:
        self.hold_events = EventLog()
        self.resume_events = EventLog()
        self.restart_events: list[dict] = []
        self.last_jump: tuple | None = None
        self.hold_output_published = 0

    @staticmethod
    def output_text(core: Any, sup: Any) -> str:
        """The hold torque at the last measured pose, for the log."""
        mode, q = core.law.params.hold_output, sup.q
        if mode == 'silent':
            return 'none (silent)'
        if q is None:
            return f'{mode}: none yet (no state)'
        tau = core.hold_torque(q, sup.qd)
        return f'{mode} [{", ".join(f"{x:.6g}" for x in tau)}] N m'

    def hold_text(self, d: Any, holds: int, output: str) -> str:
        self.hold_events.append(d.event)
        since = d.event['since_state_ms']
        after = f'; {since:.3f} ms after the last valid state' if since is not None else ''
        return f'HOLD {holds}: {d.event["reason"]}{after}; output: {output}'

    def resume_text(self, d: Any, tau: Sequence[float], hold_tau: Sequence[float] | None) -> str:
        """``hold_tau``: the last hold torque commanded (not counted when the law went on:
        the hold output did not act)."""
        prev = hold_tau if d.resync else None
        self.last_jump = None if prev is None else tuple(a - b for a, b in zip(tau, prev))
        event = {**d.event, 'jump': self.last_jump}
        self.resume_events.append(event)
        if d.restart and len(self.restart_events) < 100:
            self.restart_events.append(event)
        why = 'restarted plant, ' if d.restart else ''
        how = ('reference re-synchronised' if d.resync else 'law continued: no state was '
               'missed and the lockstep plant does not apply HOLD output')
        jump = ('' if self.last_jump is None else ', torque jump from the last hold output ['
                + ', '.join(f'{x:.6g}' for x in self.last_jump) + '] N m')
        return (f'RUN again at t = {itf.ns_seconds(event["stamp_ns"]):.6f} s after '
                f'{event["held_s"]:.3f} s in HOLD ({why}{how}{jump})')

    def counts(self, sup: Any) -> dict:
        """The counts of /diagnostics and of the final report."""
        return {'holds': sup.holds, 'stale_limit_ms': sup.timeout_ns / 1e6,
                'stale_latency_max_ms': sup.stale_latency_max_ns / 1e6,
                'hold_output_published': self.hold_output_published,
                'hold_answered': sup.hold_answered, 'resumes': sup.resumes,
                'restarts': sup.restarts, 'estops': sup.estops, 'guard_holds': sup.guard_holds,
                'commander_holds': sup.commander_holds, 'refusals': sup.refusals}

    def report(self, sup: Any) -> dict:
        return {'supervisor': sup.mode.value, 'reason': sup.reason,
                'hold_events': self.hold_events.items(),
                'hold_events_omitted': self.hold_events.omitted, **self.counts(sup),
                'state_gap_max_ms': sup.state_gap_max_ns / 1e6,
                'state_late_max_ms': sup.state_late_max_ns / 1e6,
                'last_resume_jump': self.last_jump,
                'resume_events': self.resume_events.items(),
                'resume_events_omitted': self.resume_events.omitted,
                'restart_events': self.restart_events}

    def diagnostics(self, sup: Any, now: float) -> dict:
        ev = self.hold_events.last()
        last = None if sup.last_state_ns is None else sup.last_state_ns / itf.NS_PER_S
        since = sup.hold_since_ns if sup.mode.value == 'hold' else None
        nan = math.nan
        return {
            'supervisor': sup.mode.value, 'reason': sup.reason, 'estop': sup.estop,
            'last_state_age_ms': 1e3 * (now - last) if last is not None else nan,
            'last_state_monotonic': last if last is not None else nan,
            'hold_for_s': now - since / itf.NS_PER_S if since is not None else 0.0,
            'last_hold_reason': ev.get('reason', ''),
            'last_hold_monotonic': ev.get('at', nan),
            'last_hold_since_state_ms': (ev['since_state_ms'] if ev.get('since_state_ms')
                                         is not None else nan), **self.counts(sup),
            'last_resume_jump': (json.dumps([round(x, 6) for x in self.last_jump])
                                 if self.last_jump is not None else '')}


class AnswerStats:
    """The answers' count, rate and cost (wall and CPU time of the state callback)."""

    def __init__(self) -> None:
        self.answered = 0
        self.busy = self.cpu = 0.0
        self.intervals = IntervalStats()
        self.first: float | None = None
        self.last: float | None = None

    def answered_one(self, t_in: float, c_in: float) -> None:
        """A state was answered; its callback began at ``t_in`` (perf_counter) and
        ``c_in`` (thread_time)."""
        now = time.perf_counter()
        self.answered += 1
        self.busy += now - t_in
        self.cpu += time.thread_time() - c_in
        self.intervals.tick(now)
        if self.first is None:
            self.first = now
        self.last = now

    def report(self) -> dict:
        wall = (self.last - self.first) if self.first is not None else 0.0
        n = max(1, self.answered)
        return {'answered': self.answered,
                'answer_rate': (self.answered - 1) / wall if wall > 0 else 0.0,
                'callback_wall_us': 1e6 * self.busy / n, 'callback_cpu_us': 1e6 * self.cpu / n}

    def diagnostics(self) -> dict:
        w = self.intervals.window(time.perf_counter())
        return {'answered': self.answered, 'rate_hz': w['rate'], 'interval_mean_ms': w['mean_ms'],
                'interval_std_ms': w['std_ms'], 'interval_max_ms': w['max_ms']}


def other_commanders(node: Any, pub: Any) -> tuple[str, ...]:
    """The publishers of ``pub``'s topic (resolved: in the node's namespace) that the graph
    knows, but ``pub``, by their node's full name: ours is the one of this node's name and
    namespace; a second node of the same full name is another commander too (the names are
    looked up only when the graph counts more publishers than ours)."""
    if node.count_publishers(pub.topic_name) <= 1:
        return ()          # ours alone: counted (median 0.04 ms; the names: 0.5 ms)
    me = node.get_fully_qualified_name()
    names = sorted('<unknown node>' if i.node_name == '_NODE_NAME_UNKNOWN_' else
                   f'{i.node_namespace.rstrip("/")}/{i.node_name}'
                   for i in node.get_publishers_info_by_topic(pub.topic_name))
    if me in names:
        names.remove(me)
    return tuple(f'{n} (another node of this name)' if n == me else n for n in names)


class CommanderWatch:
    """The graph's side of "one commander per machine" (docs/FAULTS.md): the other publishers
    of the commands, looked up every :data:`COMMANDERS_PERIOD_S` (from ``poll``) and at
    activation, handed to the supervisor; its decisions carried out on the node."""

    def __init__(self, node: Any, period_s: float = COMMANDERS_PERIOD_S) -> None:
        self.node, self.period_s = node, period_s
        self._next = 0.0
        self._ready: float | None = None    # when the start-up wait was first over
        self.lookups = 0
        self.lookup_max_s = 0.0       # the longest graph lookup (wall time)

    def others(self) -> tuple[str, ...]:
        t0 = time.perf_counter()
        out = other_commanders(self.node, self.node.cmd_pub)
        self.lookups += 1
        self.lookup_max_s = max(self.lookup_max_s, time.perf_counter() - t0)
        return out

    def activate(self) -> bool:
        """The supervisor's activation with the graph of now; False: refused (logged)."""
        node = self.node
        why = node.sup.activate(self.others())
        if why:
            node.get_logger().error(f'{why}: one commander per machine; activate again once '
                                    'it is gone (docs/FAULTS.md, "One commander per machine")')
        elif node.sup.others:
            self._noted(node.sup.others)
        return not why

    def _noted(self, others: tuple[str, ...]) -> None:
        self.node.get_logger().warning(
            f'another commander: {", ".join(others)} (lockstep: noted only; the plant takes only '
            'the answer labelled with its state\'s stamp)' if self.node.lockstep else
            f'another commander: {", ".join(others)} (inactive: an activation is refused)')

    def settle(self, now: float) -> str:
        """Realtime, once the start-up wait is over: why the states are not subscribed to
        yet ('' once the graph was looked at for :data:`COMMANDERS_SETTLE_S`); another
        commander found meanwhile refuses the activation before any state."""
        if self.node.lockstep:
            return ''
        if self._ready is None:
            self._ready = now
        self.watch(now, force=True)
        if now - self._ready < COMMANDERS_SETTLE_S:
            return 'looking for other commanders of the machine on the graph'
        return ''

    def watch(self, now: float, force: bool = False) -> None:
        """Every ``period_s`` (``force``: now): the other commanders to the supervisor."""
        if not force and now < self._next:
            return
        self._next = now + self.period_s
        node, sup = self.node, self.node.sup
        holding = sup.mode == Mode.HOLD and sup.reason.startswith('another commander')
        d = sup.on_commanders(time.monotonic_ns(), self.others())
        if not d.reason:
            return
        if d.action == Action.DEACTIVATE:     # nothing commanded since the activation
            node.get_logger().error(f'{d.reason}: deactivating; activate again once it is '
                                    'gone (docs/FAULTS.md, "One commander per machine")')
            node.trigger_deactivate()
        elif d.entered:
            node._on_hold(d)                  # HOLD output now, the reason logged
        elif not sup.others:
            node._log('warning', now, 'no other commander' + (
                ': RUN again on the next valid state' if holding else ''), force=True)
        elif sup.mode == Mode.HOLD and sup.active and not node.lockstep:
            node._log('error', now, f'HOLD: {d.reason}', force=True)
        else:
            self._noted(sup.others)
        node._event_diag(now)

    def report(self) -> dict:
        sup = self.node.sup
        return {'other_commanders': list(sup.others), 'activation_refused': sup.refused,
                'graph_lookups': self.lookups,
                'graph_lookup_max_ms': 1e3 * self.lookup_max_s}


def controller_status(node: Any, now: float) -> tuple[str, dict, int]:
    """The controller's /diagnostics: message, values, level."""
    sup, active = node.sup, 'active' if node.sup.active else 'inactive'
    hold = sup.mode == Mode.HOLD
    values = {'state': node._waiting or ('inactive' if not sup.active else
                                         'hold' if hold else 'running'),
              'mode': node.mode, 'lifecycle': active, 'inactive_states': node.inactive_states,
              **node.stats.diagnostics(), 'rejected_total': node.rejected.total,
              **{f'rejected_{k}': node.rejected.get(k, 0) for k in DIAG_REJECTS},
              'law': node.core.law.params.law, 'hold_output': node.core.law.params.hold_output,
              **node.holds.diagnostics(sup, now), 'other_commanders': ', '.join(sup.others),
              'activation_refused': sup.refused}
    if hold:
        # after the run's final state (realtime) the plant stopping is expected: WARN
        last = node.core.last_ns
        done = sup.reason.startswith('no valid') and last is not None and last >= sup.end_ns
        return f'HOLD: {sup.reason}', values, 1 if done else 2
    if sup.refused and not sup.active:
        return f'inactive: {sup.refused}', values, 2
    msg = node._waiting or f'{node.stats.answered} states answered'
    level = 1 if node.rejected.total else 0
    if sup.others:
        msg, level = f'another commander: {", ".join(sup.others)}; {msg}', 1
    return msg, values, level
