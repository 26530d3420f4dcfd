"""What the three nodes share: environment, QoS, loop statistics, diagnostics and the spin
loop (the messages' codec: :mod:`excavator_control.messages.codec`).

Spinning: rclpy's ``EventsExecutor`` holds a 1 kHz loop across processes where the
``SingleThreadedExecutor`` cannot, but its ``spin()`` (and
``spin_until_future_complete`` without timeout) never runs callbacks here. Every
node therefore runs :func:`run_node`: ``executor.spin_once(timeout_sec)`` in a
loop, with the node's :meth:`LoopNode.poll` in between for the wall-clock work
(start-up checks, realtime ticks, the 1 Hz diagnostics), all on a steady clock
(``time.monotonic``) — never on the node's ROS clock, which follows /clock in
lockstep.
"""
from __future__ import annotations

import math
import os
import sys
import time
from typing import Any, Callable, Sequence

from ..core import interfaces as itf
from ..core.interfaces import STREAM_DEPTH
from ..core.params import ParameterError
from .rosenv import ensure_ros_env


def setup_environment() -> None:
    """Keep DDS discovery on this host unless the caller chose otherwise, with the short
    discovery announcement period of :data:`excavator_control.nodes.rosenv.FASTDDS_PROFILE`."""
    ensure_ros_env(os.environ)


setup_environment()

import rclpy  # noqa: E402
from rclpy.executors import ExternalShutdownException  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,  # noqa: E402
                       ReliabilityPolicy)

# -- QoS -------------------------------------------------------------------------------------
#: Depth of the recorder's readers: 10 000 samples = 4 s of a lockstep run at 2500 steps/s.
#: The recorder stalls while it closes a split (rosbags' metadata, ~0.12 s of CPU, more
#: under load); with 1000 (0.4 s) a stall once cost a recorded lockstep run 167 consecutive
#: states (1 of 20 runs; the reader's KEEP_LAST queue dropped its oldest). Measured: 10 000
#: on the writers too slows the lockstep loop by ~10 %.
RECORDER_DEPTH = 10_000


def reliable_qos(depth: int, latched: bool = False) -> QoSProfile:
    """Every profile of the package: reliable, KEEP_LAST ``depth``; volatile, or
    transient-local if ``latched`` (late joiners get the last ``depth`` samples)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                  else DurabilityPolicy.VOLATILE))


def best_effort_qos(depth: int) -> QoSProfile:
    """Best effort, volatile, KEEP_LAST ``depth``: a reader that matches reliable and
    best-effort writers alike (what rclpy's sensor-data profile is, deeper)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


#: Per-step streams (states, commands, controller outputs, soil force): reliable, volatile.
#: The writer history is deep so that a sample a slow reader (a recorder) has not yet
#: acknowledged can still be re-sent.
STREAM_QOS = reliable_qos(STREAM_DEPTH)
#: The recorder's readers of the per-step streams.
RECORDER_QOS = reliable_qos(RECORDER_DEPTH)
#: What the controller and plant read: in lockstep one message is outstanding at a time.
INPUT_QOS = reliable_qos(100)
#: The realtime controller's /joint_states reader: best effort, so a machine's best-effort
#: publisher connects too (a reliable writer serves it as well); only the newest state counts.
SENSOR_QOS = best_effort_qos(10)
#: planner/joint_trajectory, controller/config, plant/config, controller/joint_trajectory:
#: latched (late joiners get the last one).
LATCHED_QOS = reliable_qos(1, latched=True)
#: the controller's states for the live view: the newest one only
VIEW_QOS = best_effort_qos(1)
#: /clock: reliable writer (matches reliable and best-effort readers), only the latest matters.
CLOCK_QOS = reliable_qos(1)
#: A recorder's progress (``/<name>/progress``): latched, a plant that matches late gets it.
PROGRESS_QOS = reliable_qos(1, latched=True)
#: Largest ``sync.recorder_lag`` of the plant: the per-step writers keep ``STREAM_DEPTH``
#: samples, so a recorder this far behind (plus what is in flight) loses nothing.
RECORDER_LAG_MAX = STREAM_DEPTH - 200
#: /diagnostics: reliable and latched (the last 10 of each writer): a viewer that joins gets
#: each node's current status at once; volatile readers match it as well
DIAG_QOS = reliable_qos(10, latched=True)


# -- loop statistics and diagnostics ---------------------------------------------------------
class IntervalStats:
    """Intervals between events on a steady clock, per diagnostics window and in total."""

    __slots__ = ('last', 'n', 's', 'ss', 'mx', 'total', 'window_start')

    def __init__(self) -> None:
        self.last: float | None = None
        self.total = 0
        self.window_start = time.perf_counter()
        self.reset_window()

    def reset_window(self) -> None:
        self.n = 0
        self.s = 0.0
        self.ss = 0.0
        self.mx = 0.0

    def tick(self, now: float) -> None:
        last = self.last
        self.last = now
        self.total += 1
        if last is not None:
            dt = now - last
            self.n += 1
            self.s += dt
            self.ss += dt * dt
            if dt > self.mx:
                self.mx = dt

    def window(self, now: float) -> dict[str, float]:
        """rate [1/s], mean, std and max interval [ms] of the window; starts a new window."""
        span = max(now - self.window_start, 1e-9)
        n = self.n
        mean = self.s / n if n else math.nan
        var = max(self.ss / n - mean * mean, 0.0) if n else math.nan
        out = {'rate': n / span, 'mean_ms': 1e3 * mean, 'std_ms': 1e3 * math.sqrt(var),
               'max_ms': 1e3 * self.mx}
        self.window_start = now
        self.reset_window()
        return out


def minute_ticks(period: float) -> int:
    """Ticks of ``period`` s in a minute of sim time."""
    return max(1, round(60.0 / period))


def minute_of(k: int, period: float, n: int | None = None) -> int:
    """The minute of sim time tick ``k`` counts in; ``n``: the run's steps, whose final tick
    (index n, the last state's) counts with the minute before, so that a run of whole
    minutes has as many."""
    return (min(k, n - 1) if n else k) // minute_ticks(period)


def per_minute(late: dict[int, int], ticks: int, period: float,
               n: int | None = None) -> list[float]:
    """On-time share of each minute of sim time of a realtime loop of ``ticks`` ticks of
    ``period`` s and ``n`` steps, given its late commands per minute (``{minute: count}``,
    the minutes of :func:`minute_of`); the last minute may be partial."""
    if ticks <= 0:
        return []
    per = minute_ticks(period)
    minutes = minute_of(ticks - 1, period, n) + 1
    sizes = [per] * (minutes - 1) + [ticks - (minutes - 1) * per]
    return [round(1.0 - late.get(m, 0) / size, 6) for m, size in enumerate(sizes)]


class Diagnostics:
    """/diagnostics publisher of one node, about once a second of wall time."""

    def __init__(self, node: Node, period: float = 1.0, hardware_id: str = 'excavator_sim'):
        from diagnostic_msgs.msg import DiagnosticArray
        self.node = node
        self.period = period
        self.hardware_id = hardware_id
        self.pub = node.create_publisher(DiagnosticArray, itf.DIAGNOSTICS, DIAG_QOS)
        self.next = time.monotonic() + period

    def due(self, now: float) -> bool:
        return now >= self.next

    def publish(self, now: float, message: str, values: dict[str, Any],
                level: int = 0) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        self.next = max(self.next + self.period, now + 0.5 * self.period)
        # the node's name with its namespace: two loops on one domain say which is which
        fqn = self.node.get_fully_qualified_name().lstrip('/')
        st = DiagnosticStatus(level=bytes([level]), name=f'{fqn}: loop',
                              message=message, hardware_id=self.hardware_id)
        st.values = [KeyValue(key=k, value=_fmt(v)) for k, v in values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.node.get_clock().now().to_msg()
        arr.status = [st]
        self.pub.publish(arr)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f'{v:.12g}'
    return str(v)


class Counter(dict):
    """Named counts (rejected inputs by reason), with a log throttled per reason."""

    def add(self, key: str) -> int:
        n = self.get(key, 0) + 1
        self[key] = n
        return n

    def reject(self, logger: Any, key: str, what: str, detail: str,
               every: float = 1.0) -> int:
        """Count ``key`` and log a warning, at most once per ``every`` seconds per key."""
        n = self.add(key)
        nexts = self.__dict__.setdefault('_next_log', {})
        now = time.monotonic()
        if now >= nexts.get(key, 0.0):
            nexts[key] = now + every
            logger.warning(f'{what} rejected ({key}, {n} so far): {detail}')
        return n

    @property
    def total(self) -> int:
        return sum(self.values())


# -- event records ------------------------------------------------------------------------------
class EventLog:
    """The first ``head`` and the last ``tail`` events of a run, and how many were left out
    between them: a long run of (e.g. spurious) HOLDs must neither grow the report without
    bound nor push out the events at the end, which are usually the ones asked about. Events
    that matter on their own (restarts) are also kept apart by the node."""

    def __init__(self, head: int = 100, tail: int = 100) -> None:
        from collections import deque
        self._head: list[dict] = []
        self._tail: Any = deque(maxlen=tail)
        self._head_max = head
        self.count = 0

    def append(self, event: dict) -> None:
        self.count += 1
        if len(self._head) < self._head_max:
            self._head.append(event)
        else:
            self._tail.append(event)

    def items(self) -> list[dict]:
        return self._head + list(self._tail)

    def last(self) -> dict:
        return (self._tail[-1] if self._tail else self._head[-1]) if self.count else {}

    @property
    def omitted(self) -> int:
        return self.count - len(self._head) - len(self._tail)


# -- the spin loop ------------------------------------------------------------------------------
class LoopNode(Node):
    """A node driven by :func:`run_node`: callbacks from DDS, :meth:`poll` for wall-clock work."""

    #: set to an exit status to end :func:`run_node`
    exit_code: int | None = None

    def poll(self, now: float) -> float:
        """Wall-clock work at steady time ``now``; returns seconds until the next call."""
        return 0.1

    def interrupted(self) -> int:
        """Exit status when stopped by SIGINT/SIGTERM."""
        return 0

    def finish(self) -> None:
        """Called once before the node is destroyed (final report)."""

    def unmatched(self, publishers: Sequence[Any]) -> list[str]:
        """``'topic matched/known'`` for each publisher whose writer has not yet matched
        every subscriber this node knows of (a volatile reader gets only what a writer sends
        after the *writer* has matched it: the writer's side is checked here, the reader's
        side by the node that owns the reader)."""
        out = []
        for pub in publishers:
            known = len(self.get_subscriptions_info_by_topic(pub.topic_name))
            matched = pub.get_subscription_count()
            if matched < known:
                out.append(f'{pub.topic_name} {matched}/{known}')
        return out


def _realtime_priority(name: str) -> None:
    """``EXCAVATOR_RT_PRIORITY=N``: SCHED_FIFO priority N for this process (and the DDS
    threads it starts later). Set by ``excavator run --rt-priority`` for realtime runs."""
    prio = os.environ.get('EXCAVATOR_RT_PRIORITY', '')
    if not prio or prio == '0':
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(prio)))
    except (OSError, ValueError, AttributeError) as exc:
        print(f'{name}: warning: cannot set SCHED_FIFO priority {prio}: {exc}',
              file=sys.stderr, flush=True)


def bad_clock(exc: BaseException) -> bool:
    """True if ``exc`` came out of rclpy's own /clock subscription (its ``TimeSource``, with
    ``use_sim_time``) on a Clock message it cannot convert, e.g. a negative time: content
    from the graph, not a fault of the node (rclpy raises it out of ``spin_once``)."""
    where = os.path.join('rclpy', 'time_source.py')
    tb = exc.__traceback__
    while tb is not None:
        if tb.tb_frame.f_code.co_filename.endswith(where):
            return True
        tb = tb.tb_next
    return False


class SpinGuard:
    """``executor.spin_once`` that survives a /clock message rclpy cannot convert (see
    :func:`bad_clock`): the message is dropped (the clock keeps its last time), counted and
    reported via ``on_reject(detail)``; any other exception propagates."""

    def __init__(self, spin_once: Callable[..., Any], on_reject: Callable[[str], None]):
        self.spin_once, self.on_reject, self.count = spin_once, on_reject, 0

    def __call__(self, timeout_sec: float) -> None:
        try:
            self.spin_once(timeout_sec=timeout_sec)
        except Exception as exc:  # noqa: BLE001 - filtered below
            if not bad_clock(exc):
                raise
            self.count += 1
            self.on_reject(f'{type(exc).__name__}: {exc}')


#: longest wait in one spin_once: a SIGINT/SIGTERM ends :func:`run_node`'s loop within this
#: time
SIGNAL_LATENCY_S = 0.1
#: at exit, longest wait for the subscribers to acknowledge what the node published last
FLUSH_S = 1.0


def _flush(node: Node, budget: float = FLUSH_S) -> bool:
    """Wait (at most ``budget`` s in all) until every reliable publisher's data is
    acknowledged: a node stopped right after a publish would otherwise take its last
    messages with it (the writer's history dies with the process)."""
    from rclpy.duration import Duration
    t_end = time.monotonic() + budget
    ok = True
    for pub in list(node.publishers):
        left = max(0.0, t_end - time.monotonic())
        try:
            ok = pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))) and ok
        except Exception:  # noqa: BLE001 - a publisher already gone
            ok = False
    return ok


def run_node(factory: Callable[[], LoopNode], name: str,
             argv: Sequence[str] | None = None) -> int:
    """Init rclpy, build the node (parameter errors: message, exit 2) and spin it.

    SIGINT/SIGTERM end the loop *between* two callbacks, with the node's ``interrupted()``
    status. rclpy's own handlers are not installed: on SIGINT they raise KeyboardInterrupt
    wherever the main thread is (inside a callback: a state answered on some topics only),
    and both shut the context down from another thread (a publish in a running callback then
    fails). Here the handler only sets ``exit_code``; the callback in progress completes, the
    node's last messages are flushed (:func:`_flush`), it reports (``finish``) and is
    destroyed."""
    import signal
    from rclpy.signals import SignalHandlerOptions
    setup_environment()
    _realtime_priority(name)
    args = list(sys.argv if argv is None else argv)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node: LoopNode | None = None
    signalled: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        signalled.append(signum)
        if node is not None and node.exit_code is None:
            node.exit_code = node.interrupted()
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        try:
            node = factory()
        except ParameterError as exc:
            rclpy.logging.get_logger(name).fatal(f'parameter error: {exc}')
            print(f'{name}: parameter error: {exc}', file=sys.stderr, flush=True)
            return 2
        if signalled and node.exit_code is None:      # a signal while it was being built
            node.exit_code = node.interrupted()
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor()
        executor.add_node(node)
        import gc
        gc.collect()
        gc.freeze()          # start-up objects out of the collector's way (shorter pauses)
        monotonic = time.monotonic
        counter = getattr(node, 'rejected', None)
        logger = node.get_logger()

        def clock_rejected(detail: str) -> None:
            if isinstance(counter, Counter):
                counter.reject(logger, 'clock', 'clock', detail)
            else:
                logger.warning(f'clock rejected: {detail}')
        spin_once = SpinGuard(executor.spin_once, clock_rejected)
        poll = node.poll
        while node.exit_code is None:
            timeout = poll(monotonic())
            if node.exit_code is not None:
                break
            spin_once(timeout_sec=min(timeout, SIGNAL_LATENCY_S) if timeout > 0.0 else 0.0)
        return node.exit_code
    except (KeyboardInterrupt, ExternalShutdownException):
        return node.interrupted() if node is not None else 130
    except Exception:  # noqa: BLE001 - report and exit non-zero
        import traceback
        traceback.print_exc()
        sys.stderr.flush()
        return 1
    finally:
        if node is not None:
            try:
                if not _flush(node):
                    print(f'{name}: warning: not every subscriber acknowledged the last '
                          f'messages within {FLUSH_S:g} s', file=sys.stderr, flush=True)
            except Exception:  # noqa: BLE001
                pass
            try:
                node.finish()
            except Exception as exc:  # noqa: BLE001
                print(f'{name}: error in final report: {exc}', file=sys.stderr, flush=True)
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        rclpy.try_shutdown()
