"""What the three nodes share: environment, QoS, message conversions, loop statistics,
diagnostics and the spin loop.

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
from ..core.params import ParameterError
from .rosenv import ensure_ros_env

NS = itf.NS_PER_S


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
#: History depth of the per-step streams' writers. A reader's DDS layer acknowledges what it
#: has received even while its Python thread is busy, so the writers need not hold more.
STREAM_DEPTH = 1000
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
#: /clock: reliable writer (matches reliable and best-effort readers), only the latest matters.
CLOCK_QOS = reliable_qos(1)
#: A recorder's progress (``/<name>/progress``): latched, a plant that matches late gets it.
PROGRESS_QOS = reliable_qos(1, latched=True)
#: Largest ``sync.recorder_lag`` of the plant: the per-step writers keep ``STREAM_DEPTH``
#: samples, so a recorder this far behind (plus what is in flight) loses nothing.
RECORDER_LAG_MAX = STREAM_DEPTH - 200
DIAG_QOS = reliable_qos(10)


# -- stamps and messages -----------------------------------------------------------------------
def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time -> integer ns (sec*1e9 + nanosec, exact)."""
    return stamp.sec * NS + stamp.nanosec


def time_msg(t_ns: int):
    from builtin_interfaces.msg import Time
    sec, nsec = divmod(t_ns, NS)
    return Time(sec=sec, nanosec=nsec)


def trajectory_to_msg(traj) -> Any:
    """JointTrajectoryData -> trajectory_msgs/JointTrajectory (header.stamp = start)."""
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    msg = JointTrajectory()
    msg.header.stamp = time_msg(traj.start_ns)
    msg.joint_names = list(traj.joint_names)
    points = []
    for i, t in enumerate(traj.times_ns):
        sec, nsec = divmod(int(t), NS)
        points.append(JointTrajectoryPoint(
            positions=traj.positions[i].tolist(), velocities=traj.velocities[i].tolist(),
            accelerations=traj.accelerations[i].tolist(),
            time_from_start=Duration(sec=sec, nanosec=nsec)))
    msg.points = points
    return msg


def trajectory_from_msg(msg: Any):
    """trajectory_msgs/JointTrajectory -> JointTrajectoryData (integer ns); raises ValueError."""
    import numpy as np
    from ..core.trajectory import JointTrajectoryData
    names = tuple(msg.joint_names)
    n = len(names)
    pts = msg.points
    for i, p in enumerate(pts):
        for field in ('positions', 'velocities', 'accelerations'):
            if len(getattr(p, field)) != n:
                raise ValueError(f'trajectory point {i}: {len(getattr(p, field))} {field} '
                                 f'for {n} joints')
    times = tuple(p.time_from_start.sec * NS + p.time_from_start.nanosec for p in pts)

    def arr(field: str):
        return np.array([list(getattr(p, field)) for p in pts], dtype=np.float64).reshape(
            len(pts), n)
    return JointTrajectoryData(names, stamp_ns(msg.header.stamp), times, arr('positions'),
                               arr('velocities'), arr('accelerations'))


# -- CDR fast path ------------------------------------------------------------------------------
# Converting a Python message to C and serialising it costs 10-25 us per message in rclpy,
# more than the control law. The per-step messages therefore go over the wire as CDR bytes
# (``publisher.publish(bytes)``, ``create_subscription(..., raw=True)``): encoders patch the
# stamp and the values into a message serialised once, decoders read the fields with
# ``struct``. Layout: plain CDR (XCDR1, what rmw_fastrtps uses), a 4-byte encapsulation
# header (byte 1: 1 = little endian), then the fields, each aligned to its size (8-byte
# doubles to 8) relative to the end of the encapsulation header. Every encoder checks
# itself against rclpy's deserialiser when built and the nodes fall back to ordinary
# messages if that check fails.
import struct as _struct  # noqa: E402

_U32 = {True: _struct.Struct('<I'), False: _struct.Struct('>I')}
_STAMP = {True: _struct.Struct('<iI'), False: _struct.Struct('>iI')}


class CdrError(ValueError):
    """Malformed or unsupported CDR."""


def _align(o: int, n: int) -> int:
    """Offset o (absolute, body starts at 4) rounded up to a multiple of n from the body."""
    r = (o - 4) % n
    return o + (n - r if r else 0)


class _Reader:
    __slots__ = ('data', 'o', 'le', 'u32')

    def __init__(self, data: bytes) -> None:
        if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
            raise CdrError('unsupported CDR encapsulation')
        self.data = data
        self.o = 4
        self.le = data[1] == 1
        self.u32 = _U32[self.le]

    def uint32(self) -> int:
        o = _align(self.o, 4)
        v = self.u32.unpack_from(self.data, o)[0]
        self.o = o + 4
        return v

    def string(self) -> str:
        n = self.uint32()
        o = self.o
        if n == 0 or o + n > len(self.data):
            raise CdrError('bad string length')
        self.o = o + n
        return bytes(self.data[o:o + n - 1]).decode('utf-8')

    def doubles(self) -> tuple[float, ...]:
        n = self.uint32()
        if n == 0:
            return ()
        o = _align(self.o, 8)
        if o + 8 * n > len(self.data):
            raise CdrError('sequence longer than the message')
        self.o = o + 8 * n
        return _struct.unpack_from(('<' if self.le else '>') + f'{n}d', self.data, o)


def decode_joint_state(data: bytes) -> tuple[int, int, list[str], tuple, tuple, tuple]:
    """sensor_msgs/JointState CDR -> (sec, nanosec, names, position, velocity, effort)."""
    try:
        r = _Reader(data)
        sec, nsec = _STAMP[r.le].unpack_from(data, 4)
        r.o = 12
        r.string()                                   # frame_id
        n = r.uint32()
        if n > 1000:
            raise CdrError('too many joint names')
        names = [r.string() for _ in range(n)]
        return sec, nsec, names, r.doubles(), r.doubles(), r.doubles()
    except (_struct.error, UnicodeDecodeError, IndexError) as exc:
        raise CdrError(f'malformed JointState: {exc}') from None


class JointStateDecoder:
    """:func:`decode_joint_state` with a fast path for the shape seen last.

    The bytes from frame_id to the end of the names are compared with those of the last
    message; if equal (and little endian, same length), one precompiled ``struct`` reads
    stamp, the three counts and all values (about 2 us instead of 12-25 us).
    """

    def __init__(self) -> None:
        self._key: bytes | None = None
        self._names: list[str] = []
        self._len = -1
        self._st: _struct.Struct | None = None
        self._sizes = (0, 0, 0)

    def _learn(self, data: bytes, names: list[str], sizes: tuple[int, int, int]) -> None:
        r = _Reader(data)
        r.o = 12
        r.string()
        r.uint32()
        for _ in names:
            r.string()
        end = r.o
        fmt = ['<4xiI', f'{end - 12}x']
        o = end
        for n in sizes:
            a = _align(o, 4)
            fmt.append(f'{a - o}xI')
            o = a + 4
            if n:
                a = _align(o, 8)
                fmt.append(f'{a - o}x{n}d')
                o = a + 8 * n
        if o != len(data):
            self._key = None
            return
        self._key = bytes(data[12:end])
        self._end = end
        self._names = names
        self._len = len(data)
        self._st = _struct.Struct(''.join(fmt))
        self._sizes = sizes

    def decode(self, data: bytes) -> tuple[int, int, list[str], tuple, tuple, tuple]:
        if (self._key is not None and len(data) == self._len and data[1] == 1
                and data[12:self._end] == self._key):
            v = self._st.unpack_from(data, 0)
            a, b, c = self._sizes
            i = 2
            if v[i] == a:
                pos = v[i + 1:i + 1 + a]
                i += 1 + a
                if v[i] == b:
                    vel = v[i + 1:i + 1 + b]
                    i += 1 + b
                    if v[i] == c:
                        return v[0], v[1], self._names, pos, vel, v[i + 1:i + 1 + c]
        out = decode_joint_state(data)
        if data[1] == 1:
            self._learn(data, out[2], (len(out[3]), len(out[4]), len(out[5])))
        return out


_F64_3 = _struct.Struct('<4xIII4x3d')


class TypedEncoder:
    """Fallback with the interface of :class:`_Encoder` that builds ordinary messages."""

    def __init__(self, kind: str, names: Sequence[str] = (),
                 sizes: tuple[int, ...] = (3, 3, 3)) -> None:
        self.kind, self.names, self.sizes = kind, list(names), sizes

    def encode(self, t_ns: int | None, *values: Sequence[float]) -> Any:
        if self.kind == 'joint_state':
            from sensor_msgs.msg import JointState
            m = JointState()
            m.header.stamp = time_msg(t_ns)
            m.name = self.names
            it = iter(values)
            m.position, m.velocity, m.effort = (list(next(it)) if n else [] for n in self.sizes)
            return m
        if self.kind == 'float64_array':
            from std_msgs.msg import Float64MultiArray
            return Float64MultiArray(data=list(values[0]))
        if self.kind == 'answer':
            from std_msgs.msg import Float64MultiArray, MultiArrayDimension
            msg = Float64MultiArray(data=list(values[0]))
            msg.layout.dim = [MultiArrayDimension(label=itf.answer_label(t_ns), size=3,
                                                  stride=3)]
            return msg
        if self.kind == 'vector3_stamped':
            from geometry_msgs.msg import Vector3Stamped
            m = Vector3Stamped()
            m.header.stamp = time_msg(t_ns)
            m.vector.x, m.vector.y, m.vector.z = values[0]
            return m
        from rosgraph_msgs.msg import Clock
        return Clock(clock=time_msg(t_ns))


def make_encoder(kind: str, names: Sequence[str] = (), sizes: tuple[int, ...] = (3, 3, 3),
                 logger: Any = None):
    """The CDR encoder of ``kind`` (joint_state, float64_array, answer, vector3_stamped,
    clock), or a :class:`TypedEncoder` if the CDR one fails its self-check."""
    try:
        if kind == 'joint_state':
            return joint_state_encoder(names, sizes)  # type: ignore[arg-type]
        if kind == 'float64_array':
            return float64_array_encoder(sizes[0])
        if kind == 'answer':
            return answer_encoder()
        if kind == 'vector3_stamped':
            return vector3_stamped_encoder()
        return clock_encoder()
    except CdrError as exc:
        if logger is not None:
            logger.warning(f'CDR fast path off for {kind}: {exc}')
        return TypedEncoder(kind, names, sizes)


def decode_float64_array(data: bytes) -> tuple[float, ...]:
    """std_msgs/Float64MultiArray CDR -> data (the layout is skipped)."""
    if len(data) == 44 and data[1] == 1:             # fast path: no dims, 3 values
        v = _F64_3.unpack_from(data, 0)
        if v[0] == 0 and v[2] == 3:
            return v[3:]
    try:
        r = _Reader(data)
        ndim = r.uint32()
        if ndim > 100:
            raise CdrError('too many dimensions')
        for _ in range(ndim):
            r.string()
            r.uint32()
            r.uint32()
        r.uint32()                                   # data_offset
        return r.doubles()
    except (_struct.error, UnicodeDecodeError, IndexError) as exc:
        raise CdrError(f'malformed Float64MultiArray: {exc}') from None


_ANSWER_HEAD = b'\x01\x00\x00\x00\x1b\x00\x00\x00' + itf.ANSWER_PREFIX.encode()
_ANSWER_3 = _struct.Struct('<19sB13xI4x3d')


def decode_answer(data: bytes) -> tuple[int | None, tuple[float, ...]]:
    """Float64MultiArray CDR -> (the stamp it answers or None, data); raises CdrError.
    Fast path for the controller's answers (3 values, 84 bytes little endian)."""
    if len(data) == 84 and data[1] == 1 and data[4:19] == _ANSWER_HEAD:
        digits, nul, n, a, b, c = _ANSWER_3.unpack_from(data, 19)
        if nul == 0 and n == 3 and digits.isdigit():
            return int(digits), (a, b, c)
    return itf.answer_stamp(data), decode_float64_array(data)


class _Writer:
    """Little-endian plain CDR with zeroed padding; records where the doubles go."""

    def __init__(self) -> None:
        self.buf = bytearray(b'\x00\x01\x00\x00')   # CDR_LE, no options

    def _pad(self, n: int) -> None:
        self.buf += bytes(_align(len(self.buf), n) - len(self.buf))

    def stamp(self) -> int:
        self._pad(4)
        at = len(self.buf)
        self.buf += bytes(8)
        return at

    def uint32(self, v: int) -> None:
        self._pad(4)
        self.buf += _U32[True].pack(v)

    def string(self, text: str) -> None:
        raw = text.encode('utf-8') + b'\x00'
        self.uint32(len(raw))
        self.buf += raw

    def doubles(self, n: int) -> tuple[int, int]:
        """A sequence<double> of n zeros; returns (offset of the values, n)."""
        self.uint32(n)
        if n == 0:
            return len(self.buf), 0
        self._pad(8)
        at = len(self.buf)
        self.buf += bytes(8 * n)
        return at, n


class _Encoder:
    """A message serialised once by :class:`_Writer`; :meth:`encode` patches stamp and values."""

    def __init__(self, w: _Writer, stamp_at: int | None, arrays: list[tuple[int, int]],
                 check: Callable[['_Encoder'], None]) -> None:
        self.buf = w.buf
        self.stamp_at = stamp_at
        self.packs = [(_struct.Struct(f'<{n}d'), o) for o, n in arrays if n]
        check(self)

    def encode(self, t_ns: int | None, *values: Sequence[float]) -> bytes:
        buf = self.buf
        if self.stamp_at is not None:
            _STAMP[True].pack_into(buf, self.stamp_at, *divmod(t_ns, NS))
        for (st, o), v in zip(self.packs, values):
            st.pack_into(buf, o, *v)
        return bytes(buf)


def _header(w: _Writer) -> int:
    at = w.stamp()
    w.string('')                                    # frame_id
    return at


def joint_state_encoder(names: Sequence[str], sizes: tuple[int, int, int]) -> _Encoder:
    """Encoder of JointState(names, position/velocity/effort of ``sizes``), frame_id ''."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    w = _Writer()
    at = _header(w)
    w.uint32(len(names))
    for name in names:
        w.string(name)
    arrays = [w.doubles(n) for n in sizes]

    def check(enc: _Encoder) -> None:
        vals = [[0.5 + i + 10 * j for i in range(n)] for j, n in enumerate(sizes)]
        got = deserialize_message(enc.encode(1_234_567_890_123, *[v for v in vals if v]),
                                  JointState)
        if (got.header.stamp.sec, got.header.stamp.nanosec) != (1234, 567_890_123) or \
                got.header.frame_id or list(got.name) != list(names) or \
                [list(got.position), list(got.velocity), list(got.effort)] != vals:
            raise CdrError('JointState encoder does not round-trip')
    return _Encoder(w, at, arrays, check)


def float64_array_encoder(n: int) -> _Encoder:
    """Encoder of Float64MultiArray(data of n values, empty layout)."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray
    w = _Writer()
    w.uint32(0)                                     # layout.dim: empty
    w.uint32(0)                                     # layout.data_offset
    arrays = [w.doubles(n)]

    def check(enc: _Encoder) -> None:
        vals = [1.5 + i for i in range(n)]
        got = deserialize_message(enc.encode(None, vals), Float64MultiArray)
        if list(got.data) != vals or list(got.layout.dim) or got.layout.data_offset:
            raise CdrError('Float64MultiArray encoder does not round-trip')
    return _Encoder(w, None, arrays, check)


class _AnswerEncoder(_Encoder):
    """:meth:`encode` ``(t_ns, tau)`` also writes the answered stamp into the label."""

    def __init__(self, w: _Writer, digits_at: int, arrays: list[tuple[int, int]],
                 check: Callable[['_Encoder'], None]) -> None:
        self.digits_at = digits_at
        super().__init__(w, None, arrays, check)

    def encode(self, t_ns: int | None, *values: Sequence[float]) -> bytes:
        at = self.digits_at
        self.buf[at:at + 19] = b'%019d' % t_ns
        return super().encode(None, *values)


def answer_encoder() -> _Encoder:
    """Encoder of the controller's answer to a state: Float64MultiArray of 3 values with
    ``layout.dim[0].label`` = :func:`excavator_control.core.interfaces.answer_label` (stamp)."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray
    w = _Writer()
    w.uint32(1)                                     # layout.dim: one dimension
    w.string(itf.answer_label(0))
    digits_at = len(w.buf) - 20
    w.uint32(3)                                     # size
    w.uint32(3)                                     # stride
    w.uint32(0)                                     # layout.data_offset
    arrays = [w.doubles(3)]

    def check(enc: _Encoder) -> None:
        data = enc.encode(1_234_567_890_123, (1.5, -2.5, 3.5))
        got = deserialize_message(data, Float64MultiArray)
        dim = list(got.layout.dim)
        if list(got.data) != [1.5, -2.5, 3.5] or len(dim) != 1 or \
                dim[0].label != itf.answer_label(1_234_567_890_123) or \
                (dim[0].size, dim[0].stride) != (3, 3) or \
                itf.answer_stamp(data) != 1_234_567_890_123:
            raise CdrError('answer encoder does not round-trip')
    return _AnswerEncoder(w, digits_at, arrays, check)


def vector3_stamped_encoder() -> _Encoder:
    """Encoder of Vector3Stamped (frame_id '')."""
    from geometry_msgs.msg import Vector3Stamped
    from rclpy.serialization import deserialize_message
    w = _Writer()
    at = _header(w)
    w._pad(8)
    start = len(w.buf)
    w.buf += bytes(24)

    def check(enc: _Encoder) -> None:
        got = deserialize_message(enc.encode(7_000_000_001, (1.5, -2.5, 3.5)), Vector3Stamped)
        if (got.header.stamp.sec, got.header.stamp.nanosec, got.vector.x, got.vector.y,
                got.vector.z) != (7, 1, 1.5, -2.5, 3.5):
            raise CdrError('Vector3Stamped encoder does not round-trip')
    return _Encoder(w, at, [(start, 3)], check)


def clock_encoder() -> _Encoder:
    """Encoder of rosgraph_msgs/Clock."""
    from rclpy.serialization import deserialize_message
    from rosgraph_msgs.msg import Clock
    w = _Writer()
    at = w.stamp()

    def check(enc: _Encoder) -> None:
        got = deserialize_message(enc.encode(3_000_000_002), Clock)
        if (got.clock.sec, got.clock.nanosec) != (3, 2):
            raise CdrError('Clock encoder does not round-trip')
    return _Encoder(w, at, [], check)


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
