"""The codec of the loop's messages: CDR bytes to values (decoders) and values to CDR bytes
(encoders). Encoders are a message serialised once by rosbags into which stamps and values are
patched (one message, or many at once with numpy); decoders walk a message with
:class:`~.cdr.Reader` and read later messages of the same layout with one precompiled
``struct`` (or numpy, for many). The check of any type: :mod:`.checker`; rosbags' message
objects: :mod:`.rosmsg`. No rclpy. The wire format: docs/BRIDGE.md, "CDR".
"""
from __future__ import annotations

import struct
from typing import Any, Callable, Sequence

import numpy as np

from .cdr import STAMP, U32, Cached, CdrError, Layout, Reader
from .rosmsg import (clock, deserialize, float64_array, joint_state, joint_trajectory,
                     serialize, vector3_stamped)
from ..core import interfaces as itf
from ..core.interfaces import NS_PER_S as NS

# The per-step fast path (templates, :class:`~.cdr.Cached`): ``bench/bench_dds.py --codec``
# measured the controller's codec work per lockstep step at 7.4 us CPU, against 61.5 us with
# rosbags' serialize_cdr/deserialize_cdr alone: 54 us more on a controller callback that
# takes 170-190 us CPU per step in all (summary.json ``callback_cpu_us``, paper_smc lockstep,
# recorded), which bounds the lockstep rate.


# -- sensor_msgs/JointState ---------------------------------------------------------------
def _walk_joint_state(r: Reader) -> tuple[int, int, list[str], tuple, tuple, tuple]:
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
    return _walk_joint_state(Reader(data))


class JointStateDecoder(Cached):
    """:func:`decode_joint_state`, 3.4 us instead of 22 us (measured here) for a message of
    the layout seen last: the controller's per-state path."""

    def __init__(self) -> None:
        super().__init__(_walk_joint_state, _js_fast)


def joint_order(names: Sequence[str], joints: Sequence[str]) -> list[int]:
    """The index in ``names`` of each of ``joints``; ValueError naming any missing."""
    missing = [j for j in joints if j not in names]
    if missing:
        raise ValueError(f'joint(s) {missing} missing (the messages name {list(names)}; the '
                         f'run configuration expects {list(joints)})')
    return [list(names).index(j) for j in joints]


def joint_state_block(raw: Sequence[bytes]
                      ) -> tuple[list[str], np.ndarray, list[np.ndarray | None]] | None:
    """Many JointState CDR of the first's layout at once (numpy): its names, ``t_ns (n,)``
    and position, velocity, effort as (n, len(names)) in the messages' order (None for a
    field that does not hold one value per name); None if a message has another layout;
    CdrError."""
    r = Reader(raw[0])
    names = _walk_joint_state(r)[2]
    lay = Layout(r)
    mat = lay.batch(raw)
    if mat is None:
        return None
    return names, lay.stamps(mat), [lay.column(mat, o, 'f8', n) if n == len(names) and n
                                    else None for o, n in lay.runs]


def block_in_joints(block: tuple[list[str], np.ndarray, list[np.ndarray | None]],
                    joints: Sequence[str]) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """A :func:`joint_state_block`'s ``t_ns`` and columns in the order of ``joints``;
    ValueError for a joint missing."""
    names, t_ns, cols = block
    idx = joint_order(names, joints)
    return t_ns, [None if c is None else c[:, idx] for c in cols]


def decode_joint_states(raw: Sequence[bytes], joints: Sequence[str]
                        ) -> tuple[np.ndarray, list[np.ndarray | None]]:
    """Many JointState CDR: ``t_ns (n,)`` and position, velocity, effort as (n, len(joints))
    in the order of ``joints`` (found by name in each message; None for a field no message
    fills), at once (:func:`joint_state_block`) if all share the first's layout; CdrError,
    ValueError for a joint missing."""
    block = joint_state_block(raw)
    if block is not None:
        return block_in_joints(block, joints)
    t_ns = np.empty(len(raw), dtype=np.int64)
    arrs = [np.full((len(raw), len(joints)), np.nan) for _ in range(3)]
    present = [False, False, False]
    for i, b in enumerate(raw):
        sec, nsec, names, *values = decode_joint_state(b)
        t_ns[i] = sec * NS + nsec
        idx = joint_order(names, joints)
        for k, v in enumerate(values):
            if len(v) == len(names) and len(v):
                arrs[k][i] = np.asarray(v, dtype=float)[idx]
                present[k] = True
    return t_ns, [a if p else None for a, p in zip(arrs, present)]


# -- std_msgs/Float64MultiArray: the commands, answers and HOLD output ---------------------
def _walk_float64_array(r: Reader) -> tuple[list[tuple[str, int, int]], tuple[float, ...]]:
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


def _answer_walk(r: Reader) -> tuple[int | None, tuple[float, ...]]:
    dims, values = _walk_float64_array(r)
    return _label_stamp(dims), values


def _answer_free(r: Reader, out: tuple) -> list[tuple[int, int]]:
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
    return _walk_float64_array(Reader(data))[1]


#: ``decode_answer(data) -> (answered stamp or None, data)`` of a Float64MultiArray CDR
#: (CdrError); a message of the layout seen last (the controller's answers) in ~2 us
decode_answer = Cached(_answer_walk, _answer_fast, _answer_free).decode


def _label(data: bytes, size: int) -> bytes | None:
    """The first ``size`` bytes (with its NUL) of ``layout.dim[0].label`` if the label has
    that length, without walking the message."""
    if len(data) < 12 + size or data[0] != 0 or data[1] not in (0, 1):
        return None
    u32 = U32[data[1]]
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
    r = Reader(raw[0])
    out = _answer_walk(r)
    lay = Layout(r, _answer_free(r, out))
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
        s, v = _answer_walk(Reader(b))
        if len(v) != width:
            raise CdrError(f'message {i} has {len(v)} values, expected {width} (one per joint)')
        values[i] = v
        stamps[i] = -1 if s is None else s
    return values, stamps


# -- geometry_msgs/Vector3Stamped, rosgraph_msgs/Clock, header stamps -----------------------
def _walk_vector3_stamped(r: Reader) -> tuple[int, int, tuple[float, ...]]:
    sec, nsec = r.stamp()
    r.string()
    return sec, nsec, r.doubles(3)


def decode_vector3_stamped(data: bytes) -> tuple[int, int, tuple[float, ...]]:
    """Vector3Stamped CDR -> (sec, nanosec, (x, y, z)); CdrError."""
    return _walk_vector3_stamped(Reader(data))


def decode_vector3_stampeds(raw: Sequence[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """Many Vector3Stamped CDR: t_ns (n,) and (n, 3); at once if of one layout."""
    r = Reader(raw[0])
    _walk_vector3_stamped(r)
    lay = Layout(r)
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
    return STAMP[data[1]].unpack_from(data, 4)


# -- trajectory_msgs/JointTrajectory ---------------------------------------------------------
TRAJECTORY_TYPE = 'trajectory_msgs/msg/JointTrajectory'


def trajectory_points(data: bytes) -> int:
    """The number of points of a JointTrajectory CDR, read without deserialising it (an
    oversized trajectory is refused before it costs anything); CdrError."""
    r = Reader(data)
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
            STAMP[1].pack_into(buf, self.stamp_at, *divmod(t_ns, NS))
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
