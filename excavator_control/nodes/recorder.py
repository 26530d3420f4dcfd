"""``recorder``: records the loop's topics into a crash-tolerant rosbag2 bag.

Parameters
----------
``output`` (string, required)
    Bag directory to create (must not exist, or be empty).
``storage`` (``'mcap'`` | ``'sqlite3'``, default ``'mcap'``)
``topics`` (string array, default :data:`interfaces.RECORDED`)
    Topic names of :data:`interfaces.TOPIC_TYPES` (or ``/clock``, ``/diagnostics``),
    or ``name:pkg/msg/Type`` for any other topic.
``run_config`` (string, default ``''``)
    Path of the run's ROS YAML. Its text is written as the ``/run/config``
    std_msgs/String message at the log time of the first recorded message
    (at close if nothing arrived). ``/run/config`` is also subscribed; a
    received text identical to this file is not written twice.
``split_duration`` (double, seconds, default 1.0)
    Length of each closed split file (see :mod:`excavator_control.bagtools`);
    ``0`` writes one file, closed at the end.

Publishes ``~/progress`` (std_msgs/UInt64, reliable + transient_local, every 20 ms at most
while it changes): how many states of every per-step topic (:data:`interfaces.PER_STEP`)
it has taken, the fewest over those that have a publisher. A lockstep plant that has this
recorder in its ``sync.wait_for`` waits while it lags (the plant's ``sync.recorder_lag``).
The launcher reads the same progress from the line ``recorder: states N`` on stdout.

Subscriptions take raw CDR (``raw=True``), QoS as the publishers offer:
``/planner/joint_trajectory`` and ``/run/config`` reliable + transient_local,
depth 1 (latched); every other topic reliable, volatile, depth ``RECORDER_DEPTH`` (10 000:
nothing is dropped while the recorder closes a split).

Log time: ``header.stamp`` of messages that have a header (read from the CDR:
the int32 sec and uint32 nanosec right after the 4-byte encapsulation). A message without
one (the commands) is logged at the latest stamp the recorder has taken so far, i.e. in
the loop the stamp of the state it answers (a later state's if the recorder lags: the
analysis pairs commands with states by count, not by log time), or at the node clock's
time before any stamped message (the launcher runs the recorder with ``use_sim_time:=true``:
plant time too). The recorder used to log them at its clock's time, on the /clock the plant
then published with every state.

Start-up: rosbags and its type store (0.15-0.35 s to import) load in a thread started
when the node is built, while it subscribes and the middleware discovers the other nodes;
messages taken before the bag is open wait in memory and are written first, in order, at
the log times they got then (:meth:`Recorder.open_bag`).

Executor: ``rclpy.experimental.EventsExecutor`` driven by ``spin_once(timeout_sec)``
(its ``spin()`` never runs callbacks here). The SingleThreadedExecutor falls
behind a lockstep run on two cores (≈ 2000 steps/s, 7 topics: 14 000 messages/s)
and the publishers' history (then 1000 deep) overwrites what it has not taken;
measured: 3 894 of 7 001 states recorded, against all 7 001 with the EventsExecutor.

Lost wake-ups: when a reader's queue overflows while the recorder lags, the EventsExecutor
can be told of fewer messages than the queue holds; those stay queued, unseen, and the
tail of the run never reached the bag (measured, with 50 ms heartbeats already: 1 of 15
lockstep runs lacked the last ~290 messages of two publishers, every one acknowledged by the
recorder's reader, its count standing still for the 15 s the launcher waited).
:meth:`Recorder.sweep` therefore takes whatever is queued on every subscription directly,
every ``SWEEP_S`` and while draining: the executor's events only make it faster.

Ending: SIGINT and SIGTERM stop the loop, the recorder drains its queues
(until they are empty and no other node publishes a recorded topic any more, or 0.2 s pass
with no message; 2 s at most) and closes the bag: every message that reached it is in
the bag. A SIGKILL loses at most the open split
(``split_duration`` of log time and of wall time); ``excavator bag recover BAG``
tidies up what is left (details: :mod:`excavator_control.bagtools`).
"""
from __future__ import annotations

import importlib
import signal
import struct
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from pathlib import Path
from typing import Any, Callable

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions

from .. import interfaces as itf
# (importing .common also keeps discovery on loopback unless set: common.setup_environment)
from .common import LATCHED_QOS, PROGRESS_QOS, RECORDER_QOS

#: Types of recordable topics outside the loop's contract table.
EXTRA_TYPES: dict[str, str] = {
    itf.CLOCK: 'rosgraph_msgs/msg/Clock',
    itf.DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
}
#: Storage plugins (bagio.STORAGE, not imported before the subscriptions exist).
STORAGES = ('mcap', 'sqlite3')
#: Topics published latched (reliable + transient_local, depth 1).
LATCHED = frozenset({itf.TRAJECTORY, itf.RUN_CONFIG})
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

_LE = struct.Struct('<iI')
_BE = struct.Struct('>iI')


def _import_bag_modules() -> tuple[Any, Any]:
    """``bagio`` and ``SplitBagWriter``: rosbags and its type store (see ``open_bag``)."""
    from .. import bagio
    from ..bagtools import SplitBagWriter
    return bagio, SplitBagWriter


def parse_topics(items: list[str]) -> dict[str, str]:
    """``['/joint_states', '/x:std_msgs/msg/String']`` -> ``{topic: type}`` (ValueError)."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, msgtype = item.partition(':')
        name = name.strip()
        if not sep:
            msgtype = itf.TOPIC_TYPES.get(name) or EXTRA_TYPES.get(name, '')
        if not name or not msgtype:
            raise ValueError(f'topics: {item!r} is not a known topic; give it as '
                             f'name:pkg/msg/Type (known: {sorted(itf.TOPIC_TYPES)})')
        out[name] = msgtype.strip()
    return out


def message_class(msgtype: str) -> Any:
    """The rclpy message class of ``pkg/msg/Type``."""
    pkg, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def has_header(cls: Any) -> bool:
    """True if the message's first field is a std_msgs/Header."""
    fields = cls.get_fields_and_field_types()
    return bool(fields) and next(iter(fields.values())) == 'std_msgs/Header'


def header_stamp_ns(data: bytes) -> int | None:
    """``header.stamp`` in ns of a stamped message's CDR (None if too short)."""
    if len(data) < 12:
        return None
    sec, nsec = (_LE if data[1] & 1 else _BE).unpack_from(data, 4)
    return sec * itf.NS_PER_S + nsec


def qos_for(topic: str) -> QoSProfile:
    return LATCHED_QOS if topic in LATCHED else RECORDER_QOS


#: per-step topics whose publishers the recorder waits for before it subscribes to states
GATE_TOPICS = (itf.COMMANDS, itf.REFERENCE, itf.SLIDING, itf.GAINS, itf.SOIL)


class Recorder(Node):
    """Subscribes to the topics (raw CDR) and writes them to a :class:`SplitBagWriter`."""

    def __init__(self) -> None:
        super().__init__('recorder')
        output = self.declare_parameter('output', '').value
        storage = self.declare_parameter('storage', 'mcap').value
        topics = self.declare_parameter('topics', list(itf.RECORDED)).value
        run_config = self.declare_parameter('run_config', '').value
        split = self.declare_parameter('split_duration', 1.0).value
        if not output:
            raise ValueError('parameter output (bag directory) is required, e.g. '
                             '--ros-args -p output:=runs/x/bag')
        if storage not in STORAGES:
            raise ValueError(f'storage must be one of {list(STORAGES)}, got {storage!r}')
        if split < 0:
            raise ValueError(f'split_duration must be >= 0, got {split}')
        self.topics = parse_topics(list(topics))
        self.config_text: str | None = None
        self._config_cdr = b''
        if run_config:
            self.config_text = Path(run_config).read_text()
            self.topics.setdefault(itf.RUN_CONFIG, itf.TOPIC_TYPES[itf.RUN_CONFIG])
        # the bag: rosbags is imported in a thread while discovery runs; what arrives
        # before the bag is open waits in _pending (see open_bag)
        self.bag: Any = None
        self._bag_args = (output, storage, float(split))
        self._pending: list[tuple[str, int, bytes]] = []
        self.bag_error: Exception | None = None
        self.received = 0
        # progress first: a lockstep plant that knows of our readers knows of this writer
        from std_msgs.msg import UInt64
        self._progress_msg = UInt64()
        self.progress_pub = self.create_publisher(UInt64, f'~/{itf.PROGRESS}', PROGRESS_QOS)
        self.progress_pub.publish(self._progress_msg)
        self.counts = {t: 0 for t in self.topics}   # messages taken per topic
        self._step_subs: list[Any] = []        # subscriptions of per-step topics
        self.last_stamp_ns: int | None = None   # log time of unstamped messages
        self._config_written = self.config_text is None
        self._subs: list[Any] = []
        self.swept = 0
        # /effort_controller/commands last but one: the controller waits for our command
        # reader, then checks that its writers matched every reader it knows of, and our
        # other readers are known to it by then (discovery data of one participant's readers
        # arrive in the order they were created)
        for topic in sorted(self.topics, key=lambda t: t == itf.COMMANDS):
            if topic != itf.JOINT_STATES:
                self._subscribe(topic)
        # /joint_states last: the plant publishes state 0 once we are subscribed to it, so
        # first let the other readers match their publishers (as far as we can see them)
        self._gate = None
        if itf.JOINT_STATES in self.topics:
            self._gate_start = time.monotonic()
            # a steady clock: in lockstep the ROS clock (sim time) stands until state 0
            self._gate = self.create_timer(0.02, self._open_gate,
                                           clock=Clock(clock_type=ClockType.STEADY_TIME))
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
        output, storage, split = self._bag_args
        if self.config_text is not None:
            self._config_cdr = bytes(bagio.TYPESTORE.serialize_cdr(
                bagio.string(self.config_text), itf.TOPIC_TYPES[itf.RUN_CONFIG]))
        self.bag = split_writer(output, storage, self.topics, split)
        self.get_logger().info(
            f'recording {len(self.topics)} topics to {output} ({storage}, splits of '
            f'{split:g} s)')
        pending, self._pending = self._pending, []
        for topic, t_ns, data in pending:
            self._write(topic, t_ns, data)

    @property
    def states(self) -> int:
        """States (/joint_states messages) taken."""
        return self.counts.get(itf.JOINT_STATES, 0)

    def steps_written(self) -> int:
        """States of which every per-step topic with a publisher is written: the fewest
        messages taken on one of them (per-step topics nobody publishes do not count)."""
        counts = self.counts
        return min((counts[sub.topic_name] for sub in self._step_subs
                    if sub.get_publisher_count() > 0), default=self.states)

    def report_progress(self, now: float, force: bool = False) -> None:
        """Every ``PROGRESS_S`` at most (or now if ``force``), if it changed: ``recorder:
        states N`` on stdout (N states taken) and :meth:`steps_written` on ``~/progress``."""
        if now < self._next_report and not force:
            return
        self._next_report = now + PROGRESS_S
        if self.received == self._reported:
            return
        self._reported = self.received
        print(f'recorder: states {self.states}', flush=True)
        self._progress_msg.data = self.steps_written()
        self.progress_pub.publish(self._progress_msg)

    def _subscribe(self, topic: str) -> None:
        cls = message_class(self.topics[topic])
        cb = self._callback(topic, has_header(cls))
        sub = self.create_subscription(cls, topic, cb, qos_for(topic), raw=True)
        self._subs.append(sub)
        if topic in itf.PER_STEP:
            self._step_subs.append(sub)

    def sweep(self, limit: int | None = None) -> int:
        """Take the messages still queued on each subscription (level-triggered, unlike the
        executor's events), at most ``limit`` from each (then :attr:`more` is True);
        returns how many there were."""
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
        return any(i.node_name != me for t in self.topics if t not in LATCHED
                   for i in self.get_publishers_info_by_topic(t))

    def _open_gate(self) -> None:
        """Subscribe to /joint_states once every per-step publisher we know of is matched
        (or after 5 s, so a recorder of a partial system still records)."""
        waiting = [t for t in self.topics if t in GATE_TOPICS and self.count_publishers(t) == 0]
        matched = all(sub.get_publisher_count() >= self.count_publishers(sub.topic_name)
                      for sub in self._subs if hasattr(sub, 'get_publisher_count'))
        if (waiting or not matched) and time.monotonic() - self._gate_start < 5.0:
            return
        self._gate.cancel()
        self._subscribe(itf.JOINT_STATES)

    def _callback(self, topic: str, stamped: bool) -> Callable[[bytes], None]:
        clock = self.get_clock()
        counts = self.counts

        def on_message(data: bytes) -> None:
            t_ns = header_stamp_ns(data) if stamped else None
            if t_ns is not None:
                if self.last_stamp_ns is None or t_ns > self.last_stamp_ns:
                    self.last_stamp_ns = t_ns
            elif self.last_stamp_ns is not None:
                t_ns = self.last_stamp_ns
            else:
                t_ns = clock.now().nanoseconds
            self.received += 1
            counts[topic] += 1
            if self.bag is None:
                self._pending.append((topic, t_ns, data))
            else:
                self._write(topic, t_ns, data)
        return on_message

    def _write(self, topic: str, t_ns: int, data: bytes) -> None:
        if not self._config_written:
            self.bag.write_raw(itf.RUN_CONFIG, t_ns, self._config_cdr)
            self._config_written = True
        if topic == itf.RUN_CONFIG and self._same_config(data):
            return
        self.bag.write_raw(topic, t_ns, data)

    def _same_config(self, data: bytes) -> bool:
        """True if a received /run/config carries the text of the run_config file."""
        if self.config_text is None:
            return False
        from .. import bagio
        try:
            msg = bagio.TYPESTORE.deserialize_cdr(bytes(data), itf.TOPIC_TYPES[itf.RUN_CONFIG])
        except Exception:  # noqa: BLE001 - not ours to judge: record it
            return False
        return msg.data == self.config_text

    def close(self) -> None:
        """Write the run config if nothing arrived, close the open split and the bag."""
        if self.bag_error is not None:        # reported where it happened; nothing written
            return
        if not self.poll_bag(wait=30.0):
            raise RuntimeError('recorder: rosbags could not be imported in 30 s; '
                               f'{len(self._pending)} messages not written')
        if not self._config_written:
            self.bag.write_raw(itf.RUN_CONFIG, self.get_clock().now().nanoseconds,
                               self._config_cdr)
            self._config_written = True
        self.bag.close()
        counts = ', '.join(f'{t} {n}' for t, n in self.bag.counts.items())
        self.get_logger().info(f'bag closed: {self.bag.path} ({len(self.bag.files)} files; '
                               f'{counts}; {self.swept} taken by the sweep; process CPU '
                               f'{time.process_time():.2f} s)')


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
        next_sweep = time.monotonic() + SWEEP_S
        while not stop and rclpy.ok():
            executor.spin_once(timeout_sec=0.0 if node.more else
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
            executor.spin_once(timeout_sec=0.02)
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
