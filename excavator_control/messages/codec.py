"""The one codec of the loop's messages: CDR bytes to values and back, and checks of any type.

Encoders are a message serialised once by rosbags' ``Typestore.serialize_cdr`` into which
stamps and values are patched (one message, or many at once with numpy); decoders walk a
message with :class:`_Reader` and read later messages of the same layout with one
precompiled ``struct`` (or numpy, for many); :class:`Checker` walks any type from its
rosbags definition. No rclpy. The wire format: docs/BRIDGE.md, "CDR".
"""
from __future__ import annotations

import struct
from typing import Any, Callable, Sequence

import numpy as np
from rosbags.typesys.store import Typestore

from . import bag_types
from ..core import interfaces as itf
from ..core.interfaces import NS_PER_S as NS

#: the loop's types (:mod:`.bag_types`: rosbags' ROS 2 Jazzy definitions of them)
STORE = Typestore(bag_types)
T = STORE.types
_FULL: list[Typestore] = []


def full_store() -> Typestore:
    """rosbags' whole ROS 2 Jazzy type store (0.1 s to import), loaded at its first use."""
    if not _FULL:
        from rosbags.typesys import Stores, get_typestore
        _FULL.append(get_typestore(Stores.ROS2_JAZZY))
    return _FULL[0]


def store_for(msgtype: str) -> Typestore:
    """:data:`STORE` if it holds ``msgtype``, else the whole Jazzy store."""
    return STORE if msgtype in STORE.fielddefs else full_store()


class CdrError(ValueError):
    """The bytes are not a CDR encoding of the type; the message says where."""


# -- walking one message ----------------------------------------------------------------
# The per-step fast path (templates, :class:`_Cached`): ``bench/bench_dds.py --codec``
# measured the controller's codec work per lockstep step at 7.4 us CPU, against 61.5 us with
# rosbags' serialize_cdr/deserialize_cdr alone: 54 us more on a controller callback that
# takes 170-190 us CPU per step in all (summary.json ``callback_cpu_us``, paper_smc lockstep,
# recorded), which bounds the lockstep rate.
_U32 = (struct.Struct('>I'), struct.Struct('<I'))
_STAMP = (struct.Struct('>iI'), struct.Struct('<iI'))


def _align(o: int, n: int) -> int:
    """XCDR1 (what rmw_fastrtps and rosbags write): offset ``o`` aligned to ``n`` relative to
    the end of the 4-byte encapsulation header."""
    return o if n == 1 else 4 + (o - 4 + n - 1) // n * n


class _Reader:
    """One bounds-checked walk of a message (every fault a :class:`CdrError`). It notes
    where the structure is (counts and string lengths: ``fixed``; string contents with
    their NUL: ``strings``), the stamp and the float64 runs, for :class:`_Layout`."""

    __slots__ = ('data', 'n', 'o', 'le', 'fixed', 'strings', 'runs', 'stamp_at')

    def __init__(self, data: bytes) -> None:
        if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
            raise CdrError('not CDR (encapsulation must be 00 00 or 00 01)')
        self.data, self.n, self.o, self.le = data, len(data), 4, data[1]
        self.fixed: list[tuple[int, int]] = [(0, 2)]
        self.strings: list[tuple[int, int]] = []
        self.runs: list[tuple[int, int]] = []
        self.stamp_at: int | None = None

    def skip(self, size: int, count: int = 1) -> int:
        """``count`` numbers of ``size`` bytes; returns their offset."""
        o = _align(self.o, min(size, 8)) if count else self.o
        end = o + size * count
        if end > self.n:
            raise CdrError(f'{count} x {size} bytes at byte {o}: message ends at byte {self.n}')
        self.o = end
        return o

    def u32(self, what: str = 'count') -> int:
        o = _align(self.o, 4)
        if o + 4 > self.n:
            raise CdrError(f'{what} at byte {o}: message ends at byte {self.n}')
        self.fixed.append((o, o + 4))
        self.o = o + 4
        return _U32[self.le].unpack_from(self.data, o)[0]

    def count(self, bound: int | None = None, what: str = 'sequence') -> int:
        n = self.u32(f'{what} count')
        if bound and n > bound:
            raise CdrError(f'{what} at byte {self.o}: {n} elements, bound {bound}')
        if n > self.n - self.o:              # every element takes one byte at least
            raise CdrError(f'{what} at byte {self.o}: {n} elements, {self.n - self.o} bytes '
                           'left')
        return n

    def string(self, bound: int | None = None) -> str:
        n = self.u32('string length')
        o, end = self.o, self.o + n
        if n == 0 or end > self.n:
            raise CdrError(f'string at byte {o}: length {n} of {self.n - o} left')
        if self.data[end - 1] != 0:
            raise CdrError(f'string at byte {o}: no NUL terminator')
        if bound and n - 1 > bound:
            raise CdrError(f'string at byte {o}: {n - 1} chars, bound {bound}')
        try:
            text = bytes(self.data[o:end - 1]).decode('utf-8')
        except UnicodeDecodeError as exc:
            raise CdrError(f'string at byte {o}: not UTF-8 ({exc.reason})') from None
        self.strings.append((o, end))
        self.o = end
        return text

    def stamp(self) -> tuple[int, int]:
        """A builtin_interfaces/Time: (sec, nanosec)."""
        o = self.stamp_at = self.skip(4, 2)
        return _STAMP[self.le].unpack_from(self.data, o)

    def doubles(self, n: int | None = None) -> tuple[float, ...]:
        """A sequence<float64> (``n`` None) or float64[n]."""
        if n is None:
            n = self.count(what='sequence<double>')
        o = self.skip(8, n)
        self.runs.append((o, n))
        return struct.unpack_from(f'{"<" if self.le else ">"}{n}d', self.data, o) if n else ()


def _merge(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out: list[list[int]] = []
    for a, b in sorted(ranges):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        elif b > a:
            out.append([a, b])
    return [(a, b) for a, b in out]


class _Layout:
    """The layout of a walked message: a message of the same length whose structure and
    strings are byte for byte the same (but for ``free`` ranges: an answer's digits) has its
    stamp and float64 runs at the same offsets. Padding bytes are not compared (Fast CDR
    leaves them unset)."""

    def __init__(self, r: _Reader, free: Sequence[tuple[int, int]] = ()) -> None:
        data = r.data
        self.n = r.n
        keep = [(a, b) for a, b in r.fixed + r.strings]
        for fa, fb in free:                      # cut the free ranges out
            keep = [p for a, b in keep for p in ((a, min(b, fa)), (max(a, fb), b)) if p[1] > p[0]]
        exact = _merge(keep)
        self.key = [(a, b, bytes(data[a:b])) for a, b in exact]
        self.stamp_at, self.runs, self.free, self.le = r.stamp_at, list(r.runs), list(free), r.le
        # the key with the padding between its ranges: one compare where the sender zeroes
        # its padding (rosbags, our encoders), the exact key where it does not
        values = [(o, o + 8 * n) for o, n in self.runs if n] + self.free + (
            [(self.stamp_at, self.stamp_at + 8)] if self.stamp_at is not None else [])
        wide: list[list[int]] = []
        for a, b in exact:
            if wide and not any(va < a and vb > wide[-1][1] for va, vb in values):
                wide[-1][1] = b
            else:
                wide.append([a, b])
        self.wide = [(a, b, bytes(data[a:b])) for a, b in wide]
        items = ([(r.stamp_at, 'iI', 8)] if r.stamp_at is not None else []) + \
            [(o, f'{n}d', 8 * n) for o, n in r.runs if n] + \
            [(a, f'{b - a}s', b - a) for a, b in free]
        fmt, o = ['<' if r.le else '>'], 0
        for at, code, size in sorted(items):
            fmt.append(f'{at - o}x{code}')
            o = at + size
        #: the stamp (sec, nanosec), the runs' values and the free ranges, in byte order
        self.unpack = struct.Struct(''.join(fmt)).unpack_from

    def matches(self, data: bytes) -> bool:
        if len(data) != self.n:
            return False
        for a, b, want in self.wide:
            if data[a:b] != want:
                break
        else:
            return True
        for a, b, want in self.key:
            if data[a:b] != want:
                return False
        return True

    def batch(self, raw: Sequence[bytes]) -> np.ndarray | None:
        """(n, length) uint8 of messages that all have this layout, else None. (The analysis
        of the paper_smc bag, load_run + metrics: 0.25 s CPU with it, 0.86 s one by one.)"""
        if any(len(b) != self.n for b in raw):
            return None
        mat = np.frombuffer(b''.join(raw), dtype=np.uint8).reshape(len(raw), self.n)
        for a, b, want in self.key:
            if not np.all(mat[:, a:b] == np.frombuffer(want, np.uint8)):
                return None
        return mat

    def column(self, mat: np.ndarray, at: int, dtype: str, count: int) -> np.ndarray:
        size = np.dtype(dtype).itemsize
        e = '<' if self.le else '>'
        return mat[:, at:at + size * count].copy().view(e + dtype).reshape(len(mat), count)

    def stamps(self, mat: np.ndarray) -> np.ndarray:
        at = self.stamp_at
        return (self.column(mat, at, 'i4', 1)[:, 0].astype(np.int64) * NS
                + self.column(mat, at + 4, 'u4', 1)[:, 0].astype(np.int64))


class _Cached:
    """A decoder: the walk ``walk(reader)`` for a new layout, :class:`_Layout` for a message
    of the layout seen last (``fast(last result, _Layout.unpack(data))`` gives what ``walk``
    gives, or None: walk it)."""

    def __init__(self, walk: Callable[[_Reader], Any], fast: Callable[..., Any],
                 free: Callable[[_Reader, Any], Sequence[tuple[int, int]]] = lambda r, v: ()):
        self.walk, self.fast, self.free = walk, fast, free
        self.layout: _Layout | None = None
        self.last: Any = None

    def decode(self, data: bytes) -> Any:
        lay = self.layout
        if lay is not None and lay.matches(data):
            out = self.fast(self.last, lay.unpack(data))
            if out is not None:
                return out
        r = _Reader(data)
        out = self.walk(r)
        self.layout, self.last = _Layout(r, self.free(r, out)), out
        return out


# -- sensor_msgs/JointState ---------------------------------------------------------------
def _walk_joint_state(r: _Reader) -> tuple[int, int, list[str], tuple, tuple, tuple]:
    sec, nsec = r.stamp()
    r.string()                                   # frame_id
    names = [r.string() for _ in range(r.count(what='name'))]
    return sec, nsec, names, r.doubles(), r.doubles(), r.doubles()


def _js_fast(last: tuple, v: tuple) -> tuple:
    a = 2 + len(last[3])
    b = a + len(last[4])
    return v[0], v[1], last[2], v[2:a], v[a:b], v[b:]


def decode_joint_state(data: bytes) -> tuple[int, int, list[str], tuple, tuple, tuple]:
    """JointState CDR -> (sec, nanosec, names, position, velocity, effort); CdrError."""
    return _walk_joint_state(_Reader(data))


class JointStateDecoder(_Cached):
    """:func:`decode_joint_state`, 3.4 us instead of 22 us (measured here) for a message of
    the layout seen last: the controller's per-state path."""

    def __init__(self) -> None:
        super().__init__(_walk_joint_state, _js_fast)


def decode_joint_states(raw: Sequence[bytes], joints: Sequence[str]
                        ) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """Many JointState CDR: ``t_ns (n,)`` and position, velocity, effort as (n, len(joints))
    in the order of ``joints`` (found by name in each message; None for a field no message
    fills), at once (numpy) if all share the first's layout; CdrError, ValueError for a
    joint missing."""
    def index(names: list[str]) -> list[int]:
        missing = [j for j in joints if j not in names]
        if missing:
            raise ValueError(f'joint(s) {missing} missing (the messages name {names}; the run '
                             f'configuration expects {list(joints)})')
        return [names.index(j) for j in joints]
    r = _Reader(raw[0])
    names = _walk_joint_state(r)[2]
    lay = _Layout(r)
    mat = lay.batch(raw)
    if mat is not None:
        idx = index(names)
        return lay.stamps(mat), [lay.column(mat, o, 'f8', n)[:, idx] if n == len(names) and n
                                 else None for o, n in lay.runs]
    t_ns = np.empty(len(raw), dtype=np.int64)
    arrs = [np.full((len(raw), len(joints)), np.nan) for _ in range(3)]
    present = [False, False, False]
    for i, b in enumerate(raw):
        sec, nsec, names, *values = decode_joint_state(b)
        t_ns[i] = sec * NS + nsec
        idx = index(names)
        for k, v in enumerate(values):
            if len(v) == len(names) and len(v):
                arrs[k][i] = np.asarray(v, dtype=float)[idx]
                present[k] = True
    return t_ns, [a if p else None for a, p in zip(arrs, present)]


# -- std_msgs/Float64MultiArray: the commands, answers and HOLD output ---------------------
def _walk_float64_array(r: _Reader) -> tuple[list[tuple[str, int, int]], tuple[float, ...]]:
    dims = [(r.string(), r.u32('size'), r.u32('stride')) for _ in range(r.count(what='dim'))]
    r.u32('data_offset')
    return dims, r.doubles()


def _label_stamp(dims: list[tuple[str, int, int]]) -> int | None:
    label = dims[0][0] if dims else ''
    digits = label[len(itf.ANSWER_PREFIX):]
    if label.startswith(itf.ANSWER_PREFIX) and len(digits) == 19 and digits.isdigit() \
            and digits.isascii():
        return int(digits)
    return None


def _answer_walk(r: _Reader) -> tuple[int | None, tuple[float, ...]]:
    dims, values = _walk_float64_array(r)
    return _label_stamp(dims), values


def _answer_free(r: _Reader, out: tuple) -> list[tuple[int, int]]:
    if out[0] is None:
        return []
    at = r.strings[0][0] + len(itf.ANSWER_PREFIX)
    return [(at, at + 19)]


def _answer_fast(last: tuple, v: tuple) -> tuple | None:
    if last[0] is None:
        return None, v
    digits = v[0]                                    # the digits come before the values
    return (int(digits), v[1:]) if digits.isdigit() else None


def decode_float64_array(data: bytes) -> tuple[float, ...]:
    """Float64MultiArray CDR -> its data (the layout is checked and skipped); CdrError."""
    return _walk_float64_array(_Reader(data))[1]


#: ``decode_answer(data) -> (answered stamp or None, data)`` of a Float64MultiArray CDR
#: (CdrError); a message of the layout seen last (the controller's answers) in ~2 us
decode_answer = _Cached(_answer_walk, _answer_fast, _answer_free).decode


def _label(data: bytes, size: int) -> bytes | None:
    """The first ``size`` bytes (with its NUL) of ``layout.dim[0].label`` if the label has
    that length, without walking the message."""
    if len(data) < 12 + size or data[0] != 0 or data[1] not in (0, 1):
        return None
    u32 = _U32[data[1]]
    if u32.unpack_from(data, 4)[0] < 1 or u32.unpack_from(data, 8)[0] != size:
        return None
    return bytes(data[12:12 + size])


_ANSWER = itf.ANSWER_PREFIX.encode()
_HOLD = itf.HOLD_LABEL.encode() + b'\x00'


def answer_stamp(data: bytes) -> int | None:
    """The stamp a Float64MultiArray CDR answers (``interfaces.ANSWER_PREFIX``), or None."""
    label = _label(data, len(_ANSWER) + 20)
    if label is None or not label.startswith(_ANSWER) or label[-1] != 0:
        return None
    digits = label[len(_ANSWER):-1]
    return int(digits) if digits.isdigit() else None


def is_hold_output(data: bytes) -> bool:
    """True if a Float64MultiArray CDR is HOLD output (``layout.dim[0].label == 'hold'``)."""
    return _label(data, len(_HOLD)) == _HOLD


def decode_answers(raw: Sequence[bytes], width: int) -> tuple[np.ndarray, np.ndarray]:
    """Values (n, width) and answered stamps (n,; -1: no answer label) of Float64MultiArray
    CDR: at once (numpy) when all have the first's layout, else one by one; CdrError."""
    r = _Reader(raw[0])
    out = _answer_walk(r)
    lay = _Layout(r, _answer_free(r, out))
    mat = lay.batch(raw) if len(out[1]) == width else None
    if mat is not None:
        vals = lay.column(mat, lay.runs[0][0], 'f8', width)
        if not lay.free:
            return vals, np.full(len(raw), -1, dtype=np.int64)
        a = lay.free[0][0]
        cols = mat[:, a:a + 19]
        if bool(np.all((cols >= 48) & (cols <= 57))):
            stamps = np.zeros(len(raw), dtype=np.uint64)
            for c in range(19):
                stamps = stamps * np.uint64(10) + (cols[:, c] - 48).astype(np.uint64)
            return vals, stamps.astype(np.int64)
    values = np.full((len(raw), width), np.nan)
    stamps = np.full(len(raw), -1, dtype=np.int64)
    for i, b in enumerate(raw):
        s, v = _answer_walk(_Reader(b))
        if len(v) != width:
            raise CdrError(f'message {i} has {len(v)} values, expected {width} (one per joint)')
        values[i] = v
        stamps[i] = -1 if s is None else s
    return values, stamps


# -- geometry_msgs/Vector3Stamped, rosgraph_msgs/Clock, header stamps -----------------------
def _walk_vector3_stamped(r: _Reader) -> tuple[int, int, tuple[float, ...]]:
    sec, nsec = r.stamp()
    r.string()
    return sec, nsec, r.doubles(3)


def decode_vector3_stamped(data: bytes) -> tuple[int, int, tuple[float, ...]]:
    """Vector3Stamped CDR -> (sec, nanosec, (x, y, z)); CdrError."""
    return _walk_vector3_stamped(_Reader(data))


def decode_vector3_stampeds(raw: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """Many Vector3Stamped CDR: t_ns (n,) and (n, 3); at once if of one layout."""
    r = _Reader(raw[0])
    _walk_vector3_stamped(r)
    lay = _Layout(r)
    mat = lay.batch(raw)
    if mat is not None:
        return lay.stamps(mat), lay.column(mat, lay.runs[0][0], 'f8', 3)
    got = [decode_vector3_stamped(b) for b in raw]
    return (np.array([s * NS + n for s, n, _ in got], dtype=np.int64),
            np.array([v for _, _, v in got], dtype=float).reshape(len(raw), 3))


def header_stamp(data: bytes) -> tuple[int, int] | None:
    """``(sec, nanosec)`` of a stamped message's CDR as written (None if too short); sec is
    int32, nanosec uint32: neither is checked here."""
    if len(data) < 12 or data[1] not in (0, 1):
        return None
    return _STAMP[data[1]].unpack_from(data, 4)


# -- rosbags messages (bag writing, encoder templates) -------------------------------------
_EMPTY = np.zeros(0)


def header(t_ns: int, frame_id: str = '') -> Any:
    return T['std_msgs/msg/Header'](stamp=_time(t_ns), frame_id=frame_id)


def _arr(v: Sequence[float] | None) -> np.ndarray:
    return _EMPTY if v is None else np.asarray(v, dtype=np.float64)


def joint_state(t_ns: int, names: Sequence[str], position: Sequence[float] | None = None,
                velocity: Sequence[float] | None = None,
                effort: Sequence[float] | None = None) -> Any:
    return T['sensor_msgs/msg/JointState'](header=header(t_ns), name=list(names),
                                           position=_arr(position), velocity=_arr(velocity),
                                           effort=_arr(effort))


def float64_array(values: Sequence[float], label: str | None = None) -> Any:
    """Float64MultiArray; with ``label`` one dimension (size = stride = len(values))."""
    n = len(values)
    dims = [] if label is None else [T['std_msgs/msg/MultiArrayDimension'](
        label=label, size=n, stride=n)]
    return T['std_msgs/msg/Float64MultiArray'](
        layout=T['std_msgs/msg/MultiArrayLayout'](dim=dims, data_offset=0), data=_arr(values))


def vector3_stamped(t_ns: int, x: float, y: float, z: float) -> Any:
    return T['geometry_msgs/msg/Vector3Stamped'](
        header=header(t_ns), vector=T['geometry_msgs/msg/Vector3'](x=x, y=y, z=z))


def _time(t_ns: int) -> Any:
    sec, nsec = itf.split_ns(t_ns)
    return T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nsec)


def clock(t_ns: int) -> Any:
    return T['rosgraph_msgs/msg/Clock'](clock=_time(t_ns))


def string(text: str) -> Any:
    return T['std_msgs/msg/String'](data=text)


def joint_trajectory(traj: Any) -> Any:
    """A :class:`~excavator_control.core.trajectory.JointTrajectoryData` as a message."""
    points = []
    for i, t in enumerate(traj.times_ns):
        sec, nsec = itf.split_ns(int(t))
        points.append(T['trajectory_msgs/msg/JointTrajectoryPoint'](
            positions=traj.positions[i].copy(), velocities=traj.velocities[i].copy(),
            accelerations=traj.accelerations[i].copy(), effort=_EMPTY,
            time_from_start=T['builtin_interfaces/msg/Duration'](sec=sec, nanosec=nsec)))
    return T['trajectory_msgs/msg/JointTrajectory'](
        header=header(traj.start_ns), joint_names=list(traj.joint_names), points=points)


def serialize(msg: Any, msgtype: str) -> bytes:
    """rosbags' CDR (little endian) of a rosbags message."""
    return bytes(store_for(msgtype).serialize_cdr(msg, msgtype))


def deserialize(data: bytes, msgtype: str) -> Any:
    """rosbags' message of a CDR, tolerant of trailing bytes (Fast CDR buffers can end with
    some: 8 zero bytes seen after a JointState with an empty sequence<double>; rosbags
    refuses more than 3); CdrError."""
    store = store_for(msgtype)
    try:
        return store.deserialize_cdr(data, msgtype)
    except Exception as exc:  # noqa: BLE001 - SerdeError and friends
        if 'size mismatch' in str(exc) and len(data) > 4 and data[:2] in (b'\0\0', b'\0\1'):
            try:
                md = store.get_msgdef(msgtype)
                func = md.deserialize_cdr_le if data[1] else md.deserialize_cdr_be
                return func(data[4:], 0, md.cls, store)[0]
            except Exception:  # noqa: BLE001
                pass
        raise CdrError(f'cannot decode a {msgtype} message: {exc}') from None


# -- trajectory_msgs/JointTrajectory ---------------------------------------------------------
TRAJECTORY_TYPE = 'trajectory_msgs/msg/JointTrajectory'


def trajectory_points(data: bytes) -> int:
    """The number of points of a JointTrajectory CDR, read without deserialising it (an
    oversized trajectory is refused before it costs anything); CdrError."""
    r = _Reader(data)
    r.stamp()
    r.string()
    for _ in range(r.count(what='joint name')):
        r.string()
    return r.u32('points count')


def encode_trajectory(traj: Any) -> bytes:
    """CDR of a JointTrajectoryData (header.stamp = start)."""
    return serialize(joint_trajectory(traj), TRAJECTORY_TYPE)


def decode_trajectory(data: bytes) -> Any:
    """JointTrajectory CDR -> JointTrajectoryData (integer ns); CdrError, or ValueError for
    points of the wrong length (and whatever JointTrajectoryData refuses)."""
    from ..core.trajectory import JointTrajectoryData
    msg = deserialize(data, TRAJECTORY_TYPE)
    names = tuple(msg.joint_names)
    n = len(names)
    pts = msg.points
    for i, p in enumerate(pts):
        for field in ('positions', 'velocities', 'accelerations'):
            if len(getattr(p, field)) != n:
                raise ValueError(f'trajectory point {i}: {len(getattr(p, field))} {field} '
                                 f'for {n} joints')
    times = tuple(p.time_from_start.sec * NS + p.time_from_start.nanosec for p in pts)

    def arr(field: str) -> np.ndarray:
        return np.array([np.asarray(getattr(p, field), dtype=np.float64) for p in pts],
                        dtype=np.float64).reshape(len(pts), n)
    stamp = msg.header.stamp
    return JointTrajectoryData(names, stamp.sec * NS + stamp.nanosec, times, arr('positions'),
                               arr('velocities'), arr('accelerations'))


# -- encoders ----------------------------------------------------------------------------
class Encoder:
    """CDR of one message type of a fixed layout: rosbags serialises it once with sentinel
    values, whose offsets are then where ``encode(t_ns, *values)`` (one message, bytes) and
    ``encode_many(t_ns, values)`` (rows of an (n, k) array, numpy) write the values, the
    stamp and an answer label's digits. Built only if a probe encodes to exactly what rosbags
    serialises (else CdrError)."""

    _SEC, _NSEC = 0x5A3C1D2E, 0x3B2A1F0E

    def __init__(self, msgtype: str, build: Callable[[int, list[list[float]]], Any],
                 sizes: Sequence[int], stamped: bool, digits: bool = False) -> None:
        self.msgtype, self.build, self.sizes = msgtype, build, tuple(sizes)
        k = 0
        sentinels = []
        for n in self.sizes:
            sentinels.append([float(np.float64(1.0e-300) * (k + i + 3)) for i in range(n)])
            k += n
        t_sentinel = self._SEC * NS + self._NSEC
        data = serialize(build(t_sentinel, sentinels), msgtype)
        self.buf = bytearray(data)
        self.packs = []
        for vals in sentinels:
            if vals:
                at = [self._find(data, struct.pack('<d', v)) for v in vals]
                if at != list(range(at[0], at[0] + 8 * len(at), 8)):
                    raise CdrError(f'{msgtype}: values not contiguous in the template')
                self.packs.append((struct.Struct(f'<{len(vals)}d').pack_into, at[0]))
        self.stamp_at = None
        if stamped:
            self.stamp_at = self._find(data, struct.pack('<iI', self._SEC, self._NSEC))
        self.digits_at = None
        if digits:
            label = itf.answer_label(t_sentinel).encode()
            self.digits_at = self._find(data, label) + len(_ANSWER)
        probe_t = 1_234_567_890_123
        probe = [[0.5 + i + 10 * j for i in range(n)] for j, n in enumerate(self.sizes)]
        want = serialize(build(probe_t, probe), msgtype)
        if self.encode(probe_t, *[p for p in probe if p]) != want:
            raise CdrError(f'{msgtype}: the encoder does not give what rosbags serialises')

    @staticmethod
    def _find(data: bytes, needle: bytes) -> int:
        i = data.find(needle)
        if i < 0 or data.find(needle, i + 1) >= 0:
            raise CdrError('cannot locate a field in the CDR template')
        return i

    def encode(self, t_ns: int | None, *values: Sequence[float]) -> bytes:
        buf = self.buf
        if self.stamp_at is not None:
            _STAMP[1].pack_into(buf, self.stamp_at, *divmod(t_ns, NS))
        if self.digits_at is not None:
            buf[self.digits_at:self.digits_at + 19] = b'%019d' % t_ns
        for (pack, at), v in zip(self.packs, values):
            pack(buf, at, *v)
        return bytes(buf)

    def encode_many(self, t_ns: Sequence[int] | np.ndarray | None,
                    values: np.ndarray) -> list[bytes]:
        """One message per row of ``values`` (n, sum of sizes), stamped ``t_ns[i]``."""
        values = np.asarray(values, dtype=float)
        n = values.shape[0]
        buf = np.tile(np.frombuffer(bytes(self.buf), dtype=np.uint8), (n, 1))
        vals = np.ascontiguousarray(values, dtype='<f8').view(np.uint8).reshape(n, -1)
        k = 0
        for (_, at), size in zip(self.packs, [s for s in self.sizes if s]):
            buf[:, at:at + 8 * size] = vals[:, 8 * k:8 * (k + size)]
            k += size
        if t_ns is not None and (self.stamp_at is not None or self.digits_at is not None):
            t = np.asarray(t_ns, dtype=np.int64)
            if self.stamp_at is not None:
                sec, nsec = np.divmod(t, NS)
                i = self.stamp_at
                buf[:, i:i + 4] = sec.astype('<i4').view(np.uint8).reshape(n, 4)
                buf[:, i + 4:i + 8] = nsec.astype('<u4').view(np.uint8).reshape(n, 4)
            if self.digits_at is not None:
                d = np.array([b'%019d' % v for v in t.tolist()], dtype='S19')
                i = self.digits_at
                buf[:, i:i + 19] = d.view(np.uint8).reshape(n, 19)
        return [row.tobytes() for row in buf]


def encoder(kind: str, names: Sequence[str] = (), sizes: Sequence[int] = (3, 3, 3)) -> Encoder:
    """The encoder of ``kind``: 'joint_state' (``names``; position/velocity/effort of
    ``sizes``, 0 = empty), 'float64_array' (``sizes[0]`` values), 'answer' (3 values, labelled
    with the answered stamp: ``encode(t_ns, tau)``), 'hold' (3 values labelled 'hold'),
    'vector3_stamped', 'clock'."""
    if kind == 'joint_state':
        def build(t: int, v: list[list[float]]) -> Any:
            return joint_state(t, names, *[x if n else None for x, n in zip(v, sizes)])
        return Encoder('sensor_msgs/msg/JointState', build, sizes, True)
    if kind in ('float64_array', 'answer', 'hold'):
        label = {'answer': itf.answer_label(0), 'hold': itf.HOLD_LABEL}.get(kind)
        n = sizes[0] if kind == 'float64_array' else 3
        return Encoder('std_msgs/msg/Float64MultiArray',
                       lambda t, v: float64_array(v[0], label if kind != 'answer'
                                                  else itf.answer_label(t)),
                       (n,), False, digits=kind == 'answer')
    if kind == 'vector3_stamped':
        return Encoder('geometry_msgs/msg/Vector3Stamped',
                       lambda t, v: vector3_stamped(t, *v[0]), (3,), True)
    if kind == 'clock':
        return Encoder('rosgraph_msgs/msg/Clock', lambda t, v: clock(t), (), True)
    raise ValueError(f'no encoder of {kind!r}')


def encode_joint_states(t_ns: np.ndarray, names: Sequence[str], *columns: np.ndarray | None
                        ) -> list[bytes]:
    """CDR of JointState messages; ``columns`` = position, velocity, effort, each
    (n, len(names)) or None for an empty field."""
    cols = list(columns) + [None] * (3 - len(columns))
    enc = encoder('joint_state', names, [0 if c is None else len(names) for c in cols])
    return enc.encode_many(t_ns, np.hstack([np.asarray(c, dtype=float).reshape(len(t_ns), -1)
                                            for c in cols if c is not None]))


def encode_vector3_stamped(t_ns: np.ndarray, xyz: np.ndarray) -> list[bytes]:
    return encoder('vector3_stamped').encode_many(t_ns, xyz)


def encode_answers(t_ns: np.ndarray, values: np.ndarray) -> list[bytes]:
    """CDR of the controller's answers to the states ``t_ns`` (rows of ``values``)."""
    return encoder('answer').encode_many(t_ns, values)


# -- structural check of any type ----------------------------------------------------------
#: bytes after the last field that are not an error (Fast CDR pads; 8 zero bytes seen after
#: a JointState with an empty sequence<double>)
TRAILING_MAX = 12
#: layouts (byte lengths) remembered per checker
LAYOUTS_MAX = 8
_SIZES = {'bool': 1, 'byte': 1, 'char': 1, 'uint8': 1, 'int8': 1, 'uint16': 2, 'int16': 2,
          'uint32': 4, 'int32': 4, 'float32': 4, 'uint64': 8, 'int64': 8, 'float64': 8}


class _Unsupported(Exception):
    pass


def _compile(store: Typestore, desc: tuple, depth: int = 0) -> tuple:
    """rosbags field description -> op: ('prim', size) | ('str', bound) | ('seq', op, bound)
    | ('arr', op, n) | ('struct', (op, ...))."""
    kind, rest = desc
    if depth > 32:
        raise _Unsupported('nested too deep')
    if kind == 1:                                        # Nodetype.BASE
        name, bound = rest
        if name == 'string':
            return ('str', bound or None)
        if name not in _SIZES:
            raise _Unsupported(name)
        return ('prim', _SIZES[name])
    if kind == 2:                                        # Nodetype.NAME
        return ('struct', tuple(_compile(store, d, depth + 1)
                                for _, d in store.fielddefs[rest][1]))
    if kind == 3:                                        # Nodetype.ARRAY
        return ('arr', _compile(store, rest[0], depth + 1), rest[1])
    return ('seq', _compile(store, rest[0], depth + 1), rest[1] or None)


def _check(r: _Reader, op: tuple) -> None:
    kind = op[0]
    if kind == 'prim':
        r.skip(op[1])
    elif kind == 'str':
        r.string(op[1])
    elif kind == 'struct':
        for field in op[1]:
            _check(r, field)
    else:
        n = r.count(op[2]) if kind == 'seq' else op[2]
        if op[1][0] == 'prim':
            r.skip(op[1][1], n)
        else:
            for _ in range(n):
                _check(r, op[1])


class Checker:
    """``check(data)``: raises :class:`CdrError` unless ``data`` is a CDR ``msgtype``
    (encapsulation, every string: length, NUL, UTF-8, bound; every sequence count: bound,
    within the message; at most :data:`TRAILING_MAX` bytes after it). Numbers and padding
    are not judged. A message of a length seen before whose structure is the same is only
    checked where its strings differ: ``bench/bench_dds.py --codec`` measured 1.4 us instead
    of 17 us for a JointState, at 14 000 messages/s of a recorded lockstep run 0.02 instead of
    0.24 s of the recorder's CPU per second."""

    def __init__(self, msgtype: str) -> None:
        self.msgtype = msgtype
        store = store_for(msgtype)
        if msgtype not in store.fielddefs:
            raise ValueError(f'no message type {msgtype!r} in the ROS 2 Jazzy type store')
        try:
            self.schema: tuple | None = _compile(store, (2, msgtype))
        except _Unsupported:
            self.schema = None                 # checked by rosbags' deserialiser (slow)
        # byte length -> (structure slices that must be equal, string slices: each valid if
        # equal or if it still ends in NUL and is UTF-8, e.g. an answer's digits)
        self.layouts: dict[int, tuple[list, list]] = {}
        self.slow = 0                          # messages walked field by field

    def check(self, data: bytes) -> None:
        layout = self.layouts.get(len(data))
        if layout is not None:
            structure, strings = layout
            for a, b, want in structure:
                if data[a:b] != want:
                    break
            else:
                for a, b, want in strings:
                    if data[a:b] != want:
                        if data[b - 1] != 0:
                            raise CdrError(f'string at byte {a}: no NUL terminator')
                        try:
                            data[a:b - 1].decode('utf-8')
                        except UnicodeDecodeError as exc:
                            raise CdrError(f'string at byte {a}: not UTF-8 '
                                           f'({exc.reason})') from None
                return
        self._walk(data)

    def _walk(self, data: bytes) -> None:
        self.slow += 1
        r = _Reader(data)
        if self.schema is None:
            deserialize(data, self.msgtype)
            return
        _check(r, self.schema)
        if r.n - r.o > TRAILING_MAX:
            raise CdrError(f'{r.n - r.o} bytes after the message (at most {TRAILING_MAX})')
        if len(self.layouts) >= LAYOUTS_MAX:
            self.layouts.clear()
        self.layouts[r.n] = ([(a, b, bytes(data[a:b])) for a, b in _merge(r.fixed)],
                             [(a, b, bytes(data[a:b])) for a, b in r.strings])
