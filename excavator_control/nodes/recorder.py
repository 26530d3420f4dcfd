"""``recorder``: records the loop's topics into a crash-tolerant rosbag2 bag: every message
checked against its type first (:class:`~excavator_control.messages.checker.Checker`), logged at
its own stamp where that is sound (:class:`LogTimes`), the progress on ``~/progress``.
Parameters, QoS, start-up, the log-time rule and the ending: docs/RECORDER.md.
"""
from __future__ import annotations

import importlib
import json
import signal
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from typing import Any, Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions

from ..core import interfaces as itf
from ..core.interfaces import NS_PER_S as NS
from ..messages.cdr import CdrError
from ..messages.checker import Checker
from ..messages.codec import answer_stamp, header_stamp
# (importing .common also keeps discovery on loopback unless set: common.setup_environment)
from .common import PROGRESS_QOS, RECORDER_QOS, Counter, SpinGuard, bad_clock, reliable_qos

#: Types of recordable topics outside the loop's contract table.
EXTRA_TYPES: dict[str, str] = {
    itf.CLOCK: 'rosgraph_msgs/msg/Clock',
    itf.DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
}
#: Storage plugins (bagio.STORAGE, not imported before the subscriptions exist).
STORAGES = ('mcap', 'sqlite3')
#: Topics published latched (reliable + transient_local, depth 1), relative.
LATCHED = frozenset(itf.LATCHED)
#: Topics with one message per state whatever the controller's mode (the commands: its
#: answers): the progress is the fewest taken on one of them that has a publisher.
PROGRESS_TOPICS = (itf.JOINT_STATES, itf.SOIL, itf.COMMANDS)


def is_latched(topic: str) -> bool:
    """True for a latched topic of :data:`LATCHED`, relative or resolved in any namespace."""
    if topic in LATCHED:
        return True
    hit = itf.split_namespace(topic, tuple(LATCHED))
    return hit is not None


DRAIN_IDLE_S = 0.2
DRAIN_MAX_S = 2.0
#: period of :meth:`Recorder.sweep` (taking what the executor was not told of)
SWEEP_S = 0.05
#: most messages one sweep takes from one subscription: a backlog is taken in turns, and
#: the progress goes out in between (an unbounded sweep once took 1.7 s of a lagging
#: recorder's time without a progress report while the loop ran on)
SWEEP_BATCH = 200
#: progress (stdout line for the launcher, ``~/progress``) at most this often
PROGRESS_S = 0.02
#: a header stamp later than the clock by more than this is not used as log time [s]
STAMP_AHEAD_S = 1.0
#: a header stamp earlier than the clock at the recorder's start by more than this is not
#: used as log time [s] (earlier ones only could move the bag's start; later ones are
#: held to the topic's last log time anyway)
STAMP_BEFORE_START_S = 60.0
#: the node clock is read at most this often (steady time) for the log times: one
#: ``Clock.now()`` costs ~9 us, 14 000 messages/s in a lockstep run [s]
CLOCK_READ_S = 0.001
#: a line about bad content in the log at most this often [s]
ISSUE_LOG_S = 1.0
#: reasons a message is not written as it came (see the module docstring)
SKIPPED = ('malformed', 'write_error')


def _import_bag_modules() -> tuple[Any, Any]:
    """``bagio`` and ``SplitBagWriter``: rosbags and its type store (see ``open_bag``)."""
    from ..messages import bagio
    from ..messages.bagtools import SplitBagWriter
    return bagio, SplitBagWriter


def known_type(name: str) -> str:
    """The type of a topic of the contract given relative or resolved in any namespace
    (``joint_states``, ``/joint_states``, ``/excavator1/joint_states``), else ''."""
    known = {**itf.TOPIC_TYPES, **itf.LEGACY_TYPES, **EXTRA_TYPES}
    if name in known:
        return known[name]
    hit = itf.split_namespace(name, tuple(t for t in known if not t.startswith('/')))
    return known[hit[1]] if hit is not None else ''


def parse_topics(items: list[str]) -> dict[str, str]:
    """``['joint_states', '/x:std_msgs/msg/String']`` -> ``{topic: type}`` (ValueError)."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, msgtype = item.partition(':')
        name = name.strip()
        if not sep:
            msgtype = known_type(name)
        if not name or not msgtype:
            raise ValueError(f'topics: {item!r} is not a known topic; give it as '
                             f'name:pkg/msg/Type (known: {sorted(itf.TOPIC_TYPES)})')
        out[name] = msgtype.strip()
    return out


def message_class(msgtype: str) -> Any:
    """The rclpy message class of ``pkg/msg/Type`` (ValueError if there is none)."""
    try:
        pkg, kind, name = msgtype.split('/')
        return getattr(importlib.import_module(f'{pkg}.{kind}'), name)
    except (ValueError, ImportError, AttributeError) as exc:
        raise ValueError(f'topics: no message type {msgtype!r} ({exc})') from None


def has_header(cls: Any) -> bool:
    """True if the message's first field is a std_msgs/Header."""
    fields = cls.get_fields_and_field_types()
    return bool(fields) and next(iter(fields.values())) == 'std_msgs/Header'


#: the readers of the latched topics: transient_local (the last plan and config from before
#: we subscribed), 100 deep so that plans that come quickly one after the other are not
#: overwritten in our queue before we take them (the writers keep 1)
LATCHED_READER_QOS = reliable_qos(100, latched=True)


def qos_for(topic: str) -> QoSProfile:
    return LATCHED_READER_QOS if is_latched(topic) else RECORDER_QOS


class LogTimes:
    """The log time of each message (the rule of the module docstring), per topic monotonic.

    ``assign(topic, stamp, clock_ns)`` with ``stamp`` = ``(sec, nanosec)`` of a message with
    a header (or of the state an answer answers) or None, and ``clock_ns`` the node clock's
    time; returns ``(t_ns, reason)``,
    reason None when the message's own time was used as it is. No clock is read here.
    """

    def __init__(self, start_ns: int, ahead_ns: int = int(STAMP_AHEAD_S * NS),
                 before_start_ns: int = int(STAMP_BEFORE_START_S * NS)) -> None:
        self.earliest = start_ns - before_start_ns
        self.ahead = ahead_ns
        self.latest: int | None = None          # latest accepted stamp of a per-step topic
        self.last: dict[str, int] = {}          # last log time per topic
        self.stamped: set[str] = set()          # topics with an accepted stamp
        self._latched: dict[str, bool] = {}     # is_latched, per topic

    def assign(self, topic: str, stamp: tuple[int, int] | None, clock_ns: int
               ) -> tuple[int, str | None]:
        clock_ns = max(0, clock_ns)
        reason = None
        if stamp is not None:
            sec, nsec = stamp
            t = sec * NS + nsec
            if sec < 0 or nsec >= NS:
                reason = 'invalid_stamp'
            elif t > clock_ns + self.ahead:
                reason = 'stamp_ahead'
            elif t < self.earliest:
                reason = 'stamp_before_start'
            else:
                self.stamped.add(topic)
                latched = self._latched.get(topic)
                if latched is None:
                    latched = self._latched[topic] = is_latched(topic)
                if not latched and (self.latest is None or t > self.latest):
                    self.latest = t
        if stamp is None or reason is not None:     # as a message without a stamp
            if topic in self.stamped:
                t = self.last[topic]
            else:
                t = self.latest if self.latest is not None else clock_ns
        last = self.last.get(topic)
        if last is not None and t < last:
            t = last
            reason = reason or 'backwards'
        self.last[topic] = t
        return t, reason


class Recorder(Node):
    """Subscribes to the topics (raw CDR) and writes them to a :class:`SplitBagWriter`."""

    def __init__(self) -> None:
        super().__init__('recorder')
        output = self.declare_parameter('output', '').value
        storage = self.declare_parameter('storage', 'mcap').value
        topics = self.declare_parameter('topics', list(itf.RECORDED)).value
        split = self.declare_parameter('split_duration', 1.0).value
        # '': the default of the storage (interfaces.bag_compression)
        compression = self.declare_parameter('compression', '').value
        from .ros_params import warn_unknown_overrides
        warn_unknown_overrides(self)
        if not output:
            raise ValueError('parameter output (bag directory) is required, e.g. '
                             '--ros-args -p output:=runs/x/bag')
        if storage not in STORAGES:
            raise ValueError(f'storage must be one of {list(STORAGES)}, got {storage!r}')
        if split < 0:
            raise ValueError(f'split_duration must be >= 0, got {split}')
        compression = itf.bag_compression(storage, compression or None)
        # resolved in our namespace: the bag holds the names the nodes publish on
        self.topics = {self.resolve_topic_name(t): m for t, m in
                       parse_topics(list(topics)).items()}
        self.js_topic = self.resolve_topic_name(itf.JOINT_STATES)
        self.cmd_topic = self.resolve_topic_name(itf.COMMANDS)
        self.clock_topic = self.resolve_topic_name(itf.CLOCK)
        self.progress_topics = {self.resolve_topic_name(t) for t in PROGRESS_TOPICS}
        classes = {t: message_class(m) for t, m in self.topics.items()}
        checkers = {t: Checker(m) for t, m in self.topics.items()}
        # the bag: rosbags is imported in a thread while discovery runs; what arrives
        # before the bag is open waits in _pending (see open_bag)
        self.bag: Any = None
        self.spin_guard: Any = None            # main(): the /clock messages rclpy refused
        self._bag_args = (output, storage, float(split), compression)
        self._pending: list[tuple[str, int, bytes]] = []
        self.bag_error: Exception | None = None
        self.received = 0
        # progress first: a lockstep plant that knows of our readers knows of this writer
        from std_msgs.msg import UInt64
        self._progress_msg = UInt64()
        self.progress_pub = self.create_publisher(UInt64, f'~/{itf.PROGRESS}', PROGRESS_QOS)
        self.progress_pub.publish(self._progress_msg)
        self.counts = {t: 0 for t in self.topics}   # messages taken per topic
        self.answers = 0                             # the controller's answers taken
        self.issues: dict[str, dict[str, int]] = {}  # topic -> reason -> messages
        self._issue_last: dict[tuple[str, str], str] = {}
        self._issues_total = 0
        self._issues_logged = 0
        self._issues_at_log: dict[tuple[str, str], int] = {}
        self._next_issue_log = 0.0
        clock = self.get_clock()
        self._clock = clock
        self._clock_ns = clock.now().nanoseconds
        self._clock_next = 0.0
        self.log_times = LogTimes(self._clock_ns)
        self._subs: list[Any] = []
        self._progress_subs: list[Any] = []
        self.swept = 0
        # every topic at once; effort_controller/commands last but one and joint_states
        # last (the controller waits for our command reader, the plant for our state
        # reader; both know our other readers by then: see the module docstring)
        order = sorted(self.topics, key=lambda t: (t == self.js_topic, t == self.cmd_topic))
        for topic in order:
            self._subscribe(topic, classes[topic], checkers[topic])
        # the node clock's clock subscription (use_sim_time): taken first by the sweep
        self._clock_subs = [sub for sub in self.subscriptions
                            if sub.topic_name == self.clock_topic and sub not in self._subs]
        # progress for the launcher, which waits until every published state is recorded,
        # and for a lockstep plant (see report_progress)
        self.more = False                    # the last sweep left messages queued
        self._reported = -1                  # messages taken at the last report
        self._next_report = 0.0
        # last: while it runs, the import holds the GIL most of the time
        pool = ThreadPoolExecutor(1, thread_name_prefix='recorder-import')
        self._bag_import = pool.submit(_import_bag_modules)
        pool.shutdown(wait=False)          # its thread ends with the import

    def poll_bag(self, wait: float = 0.0) -> bool:
        """Open the bag once rosbags is imported (waiting up to ``wait`` s); True if open.
        An error opening it (e.g. ``output`` not empty) is raised once and remembered."""
        if self.bag is None and self.bag_error is None and wait > 0:
            futures_wait([self._bag_import], timeout=wait)
        if self.bag is None and self.bag_error is None and self._bag_import.done():
            try:
                self.open_bag()
            except Exception as exc:
                self.bag_error = exc
                raise
        return self.bag is not None

    def open_bag(self) -> None:
        """Open the bag and write what arrived before (in arrival order, at the log times
        it got then). Importing rosbags and its type store takes 0.1-0.35 s; the node starts
        that import in a thread when it is built, after its subscriptions, so that it runs
        while the middleware discovers the other nodes and the plant waits for them."""
        bagio, split_writer = self._bag_import.result()
        output, storage, split, compression = self._bag_args
        self.bag = split_writer(output, storage, self.topics, split, compression=compression)
        self.get_logger().info(
            f'recording {len(self.topics)} topics to {output} ({storage}, chunks '
            f'{compression}, splits of {split:g} s)')
        pending, self._pending = self._pending, []
        for topic, t_ns, data in pending:
            self._write(topic, t_ns, data)

    @property
    def states(self) -> int:
        """States (joint_states messages) taken."""
        return self.counts.get(self.js_topic, 0)

    def steps_written(self) -> int:
        """States taken whatever the controller's mode: the fewest messages taken on one of
        :data:`PROGRESS_TOPICS` that has a publisher (on the commands: the answers)."""
        counts = self.counts
        return min((self.answers if sub.topic_name == self.cmd_topic else counts[sub.topic_name]
                    for sub in self._progress_subs if sub.get_publisher_count() > 0),
                   default=self.states)

    def report_progress(self, now: float, force: bool = False) -> None:
        """Every ``PROGRESS_S`` at most (or now if ``force``), if it changed: ``recorder:
        states N`` on stdout (N states taken) and :meth:`steps_written` on ``~/progress``;
        and the bad content since the last such line, every ``ISSUE_LOG_S`` at most."""
        if now < self._next_report and not force:
            return
        self._next_report = now + PROGRESS_S
        if self._issues_total != self._issues_logged and (force or now >= self._next_issue_log):
            self._log_issues(now)
        if self.received == self._reported:
            return
        self._reported = self.received
        print(f'recorder: states {self.states}', flush=True)
        self._progress_msg.data = self.steps_written()
        self.progress_pub.publish(self._progress_msg)

    # -- bad content ----------------------------------------------------------------------
    def _issue(self, topic: str, reason: str, detail: str) -> None:
        per = self.issues.setdefault(topic, {})
        per[reason] = per.get(reason, 0) + 1
        self._issue_last[(topic, reason)] = detail
        self._issues_total += 1

    def _log_issues(self, now: float) -> None:
        new = self._issues_total - self._issues_logged
        self._issues_logged = self._issues_total
        self._next_issue_log = now + ISSUE_LOG_S
        parts = []
        for t, per in self.issues.items():
            for r, n in per.items():
                d = n - self._issues_at_log.get((t, r), 0)
                if d:
                    parts.append(f'{t} {r} {d} (last: {self._issue_last[(t, r)]})')
                self._issues_at_log[(t, r)] = n
        self.get_logger().warning(
            f'{new} message(s) with bad content ({self._issues_total} in all): '
            + '; '.join(parts) + ' (malformed: not written; the others: written at the '
            'log time of the clock or of the topic\'s last message)')

    def _now_ns(self) -> int:
        """The node clock, read at most every ``CLOCK_READ_S`` of steady time."""
        now = time.monotonic()
        if now >= self._clock_next:
            self._clock_ns = self._clock.now().nanoseconds
            self._clock_next = now + CLOCK_READ_S
        return self._clock_ns

    # -- subscriptions --------------------------------------------------------------------
    def _subscribe(self, topic: str, cls: Any, checker: Checker) -> None:
        cb = self._callback(topic, has_header(cls), checker)
        # the ROS way to change a reader's QoS per topic: e.g. a machine's best-effort
        # joint_states, -p qos_overrides./joint_states.subscription.reliability:=best_effort
        from rclpy.qos_overriding_options import QoSOverridingOptions
        sub = self.create_subscription(
            cls, topic, cb, qos_for(topic), raw=True,
            qos_overriding_options=QoSOverridingOptions.with_default_policies())
        self._subs.append(sub)
        if topic in self.progress_topics:
            self._progress_subs.append(sub)

    def sweep(self, limit: int | None = None) -> int:
        """Take the messages still queued on each subscription (level-triggered, unlike the
        executor's events), at most ``limit`` from each (then :attr:`more` is True);
        returns how many there were. The node clock's clock subscription first."""
        for sub in self._clock_subs:
            with sub.handle:
                got = sub.handle.take_message(sub.msg_type, sub.raw)
            while got is not None:
                try:
                    sub.callback(got[0])
                except Exception as exc:  # noqa: BLE001 - filtered: a clock rclpy refuses
                    if not bad_clock(exc) or self.spin_guard is None:
                        raise
                    self.spin_guard.count += 1
                    self.spin_guard.on_reject(f'{type(exc).__name__}: {exc}')
                with sub.handle:
                    got = sub.handle.take_message(sub.msg_type, sub.raw)
            self._clock_next = 0.0
        n = 0
        more = False
        for sub in self._subs:
            handle, cb = sub.handle, sub.callback
            left = -1 if limit is None else limit
            while left:
                with handle:
                    got = handle.take_message(sub.msg_type, True)
                if got is None:
                    break
                cb(got[0])
                n += 1
                left -= 1
            else:
                more = True
        self.more = more
        self.swept += n
        return n

    def publishers_left(self) -> bool:
        """True while a node other than us publishes a recorded per-step topic (at the end
        of a run the launcher interrupts every node: once the others are gone and our queues
        are empty, nothing more can come)."""
        me = self.get_name()
        return any(i.node_name != me for t in self.topics if not is_latched(t)
                   for i in self.get_publishers_info_by_topic(t))

    def _callback(self, topic: str, stamped: bool, checker: Checker
                  ) -> Callable[[bytes], None]:
        counts = self.counts
        check = checker.check
        assign = self.log_times.assign
        is_commands = topic == self.cmd_topic

        def on_message(data: bytes) -> None:
            self.received += 1
            counts[topic] += 1
            try:
                check(data)
            except CdrError as exc:
                self._issue(topic, 'malformed', str(exc))
                return
            except Exception as exc:  # noqa: BLE001 - never die of content
                self._issue(topic, 'malformed', f'{type(exc).__name__}: {exc}')
                return
            if stamped:
                stamp = header_stamp(data)
            elif is_commands and (answered := answer_stamp(data)) is not None:
                self.answers += 1               # an answer: the stamp of the state it answers
                stamp = divmod(answered, NS)
            else:
                stamp = None
            t_ns, reason = assign(topic, stamp, self._now_ns())
            if reason is not None:
                self._issue(topic, reason, 'no stamp' if stamp is None else
                            f'stamp sec {stamp[0]} nanosec {stamp[1]}, logged at {t_ns} ns')
            if self.bag is None:
                self._pending.append((topic, t_ns, data))
            else:
                self._write(topic, t_ns, data)
        return on_message

    def _write(self, topic: str, t_ns: int, data: bytes) -> None:
        try:
            self.bag.write_raw(topic, t_ns, data)
        except (ValueError, TypeError, OverflowError, KeyError) as exc:
            self._issue(topic, 'write_error', f'{type(exc).__name__}: {exc}')

    def report(self) -> dict[str, Any]:
        """What ``recorder: done`` says: per topic taken and written, the bad content."""
        written = dict(self.bag.counts) if self.bag is not None else {}
        return {'bag': str(self.bag.path) if self.bag is not None else self._bag_args[0],
                'states': self.states, 'progress': self.steps_written(),
                'answers': self.answers, 'taken': dict(self.counts), 'written': written,
                'files': len(self.bag.files) if self.bag is not None else 0,
                'issues': self.issues, 'issues_total': self._issues_total,
                'clock_rejected': self.spin_guard.count if self.spin_guard else 0,
                'swept': self.swept, 'compression': self._bag_args[3],
                'cpu_s': time.process_time()}

    def close(self) -> None:
        """Close the open split and the bag."""
        if self.bag_error is not None:        # reported where it happened; nothing written
            return
        if not self.poll_bag(wait=30.0):
            raise RuntimeError('recorder: rosbags could not be imported in 30 s; '
                               f'{len(self._pending)} messages not written')
        self.bag.close()
        counts = ', '.join(f'{t} {n}' for t, n in self.bag.counts.items())
        bad = (f'; bad content: {self._issues_total} ({self.issues})' if self._issues_total
               else '')
        self.get_logger().info(f'bag closed: {self.bag.path} ({len(self.bag.files)} files; '
                               f'{counts}; {self.swept} taken by the sweep{bad}; process CPU '
                               f'{time.process_time():.2f} s)')
        print('recorder: done ' + json.dumps(self.report()), flush=True)


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        stop.append(signum)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node: Recorder | None = None
    code = 0
    try:
        node = Recorder()
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor()
        executor.add_node(node)
        bad_clocks = Counter()
        spin_once = node.spin_guard = SpinGuard(
            executor.spin_once, lambda detail: bad_clocks.reject(
                node.get_logger(), 'clock', '/clock message', detail))
        next_sweep = time.monotonic() + SWEEP_S
        while not stop and rclpy.ok():
            spin_once(timeout_sec=0.0 if node.more else
                      PROGRESS_S if node.bag is not None else 0.01)
            if node.poll_bag():
                node.bag.poll()
            now = time.monotonic()
            if node.more or now >= next_sweep:
                node.sweep(SWEEP_BATCH)
                now = time.monotonic()
                next_sweep = now + SWEEP_S
            node.report_progress(now)
        # drain what the middleware already holds
        t_end = time.monotonic() + DRAIN_MAX_S
        idle = time.monotonic()
        while rclpy.ok() and time.monotonic() < t_end:
            n = node.received
            spin_once(timeout_sec=0.02)
            node.sweep()
            now = time.monotonic()
            node.report_progress(now)
            if node.received != n:
                idle = now
            elif now - idle > DRAIN_IDLE_S or not node.publishers_left():
                break
        node.report_progress(time.monotonic(), force=True)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError) as exc:
        print(f'recorder: error: {exc}', file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            try:
                node.close()
            finally:
                node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
