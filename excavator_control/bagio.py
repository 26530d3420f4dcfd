"""rosbag2 writing with the ``rosbags`` library (no rclpy): messages of the loop's contract.

Bags are MCAP by default (what ``ros2 bag`` uses in Jazzy), sqlite3 optionally,
with message definitions embedded from the ROS 2 Jazzy type store, each topic's
``offered_qos_profiles`` (:func:`offered_qos`: what the loop's publishers offer, so that a
replay with the recorded QoS keeps the plan latched) and ``ros_distro: jazzy`` in
``metadata.yaml`` (rosbag2 version 9, the form ``ros2 bag`` of Jazzy writes and reads).

Topic names: the bag holds resolved names (``/joint_states``, ``/excavator1/joint_states``);
:class:`BagWriter` takes the contract's relative names and resolves them in its
``namespace`` (default ``/``), as a node there would.
"""
from __future__ import annotations

import re
import struct
import types
from collections import defaultdict
from io import BytesIO
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.metadata import (Qos, QosDurability, QosHistory, QosLiveliness,
                                      QosReliability, QosTime)
from rosbags.typesys import Stores, get_typestore

from .interfaces import (CLOCK, DIAGNOSTICS, LATCHED, LEGACY_TYPES, TOPIC_TYPES, resolve,
                         split_namespace, split_ns)

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_T = TYPESTORE.types
Time = _T['builtin_interfaces/msg/Time']
Duration = _T['builtin_interfaces/msg/Duration']
Header = _T['std_msgs/msg/Header']
JointState = _T['sensor_msgs/msg/JointState']
Float64MultiArray = _T['std_msgs/msg/Float64MultiArray']
MultiArrayLayout = _T['std_msgs/msg/MultiArrayLayout']
MultiArrayDimension = _T['std_msgs/msg/MultiArrayDimension']
JointTrajectory = _T['trajectory_msgs/msg/JointTrajectory']
JointTrajectoryPoint = _T['trajectory_msgs/msg/JointTrajectoryPoint']
Vector3Stamped = _T['geometry_msgs/msg/Vector3Stamped']
Vector3 = _T['geometry_msgs/msg/Vector3']
String = _T['std_msgs/msg/String']

STORAGE = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
_EMPTY = np.zeros(0)
#: ``ros_distro`` of the bags written here
ROS_DISTRO = 'jazzy'

# -- offered QoS --------------------------------------------------------------------------
#: topics published latched: reliable + transient_local, depth 1 (nodes.common.LATCHED_QOS)
LATCHED_TOPICS = LATCHED
#: history depth of the other publishers: the per-step streams (nodes.common.STREAM_DEPTH),
#: /clock (CLOCK_QOS) and /diagnostics (DIAG_QOS); test_bagtools checks them against the nodes
STREAM_DEPTH = 1000
OTHER_DEPTHS = {CLOCK: 1, DIAGNOSTICS: 10}
#: deadline, lifespan and liveliness lease of a default profile as Jazzy writes them
#: (RMW_DURATION_INFINITE)
INFINITE = QosTime(sec=9223372036, nsec=854775807)


def relative(topic: str) -> str:
    """The contract's relative name of a topic resolved in any namespace, else the name."""
    if topic in OTHER_DEPTHS or not topic.startswith('/'):
        return topic
    hit = split_namespace(topic, (*TOPIC_TYPES, *LEGACY_TYPES, CLOCK))
    return hit[1] if hit is not None else topic


def offered_qos(topic: str) -> list[Qos]:
    """The ``offered_qos_profiles`` of ``topic`` (relative or resolved) in a bag: the loop's
    publisher of it (one profile; reliable, transient_local depth 1 for
    :data:`LATCHED_TOPICS`, else volatile)."""
    rel = relative(topic)
    latched = rel in LATCHED_TOPICS
    return [Qos(history=QosHistory.KEEP_LAST,
                depth=1 if latched else OTHER_DEPTHS.get(rel, STREAM_DEPTH),
                reliability=QosReliability.RELIABLE,
                durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
                deadline=INFINITE, lifespan=INFINITE, liveliness=QosLiveliness.AUTOMATIC,
                liveliness_lease_duration=INFINITE, avoid_ros_namespace_conventions=False)]


def header(t_ns: int, frame_id: str = '') -> Any:
    sec, nsec = split_ns(t_ns)
    return Header(stamp=Time(sec=sec, nanosec=nsec), frame_id=frame_id)


def joint_state(t_ns: int, names: Sequence[str], position: Sequence[float] | None = None,
                velocity: Sequence[float] | None = None,
                effort: Sequence[float] | None = None) -> Any:
    def arr(v: Sequence[float] | None) -> np.ndarray:
        return _EMPTY if v is None else np.asarray(v, dtype=np.float64)
    return JointState(header=header(t_ns), name=list(names), position=arr(position),
                      velocity=arr(velocity), effort=arr(effort))


def float64_array(values: Sequence[float]) -> Any:
    return Float64MultiArray(layout=MultiArrayLayout(dim=[], data_offset=0),
                             data=np.asarray(values, dtype=np.float64))


def vector3_stamped(t_ns: int, x: float, y: float, z: float) -> Any:
    return Vector3Stamped(header=header(t_ns), vector=Vector3(x=x, y=y, z=z))


def string(text: str) -> Any:
    return String(data=text)


def joint_trajectory(traj: Any) -> Any:
    """A :class:`~excavator_control.trajectory.JointTrajectoryData` as a message."""
    points = []
    for i, t in enumerate(traj.times_ns):
        sec, nsec = split_ns(t)
        points.append(JointTrajectoryPoint(
            positions=traj.positions[i].copy(), velocities=traj.velocities[i].copy(),
            accelerations=traj.accelerations[i].copy(), effort=_EMPTY,
            time_from_start=Duration(sec=sec, nanosec=nsec)))
    return JointTrajectory(header=header(traj.start_ns), joint_names=list(traj.joint_names),
                           points=points)


class BagWriter:
    """A rosbag2 bag of the loop's topics; ``write`` serialises, ``write_raw`` takes CDR.

    ``topics`` (default: :data:`interfaces.TOPIC_TYPES`) may be relative (resolved in
    ``namespace``) or absolute; ``write``/``write_raw`` take the same names. Each topic gets
    :func:`offered_qos` unless ``qos`` gives its profiles. ``metadata.yaml`` says
    ``ros_distro: jazzy`` (rosbags writes its own name there; rewritten at close unless
    ``distro=False``: the split writer writes the bag's metadata itself)."""

    def __init__(self, path: Path | str, storage: str = 'mcap',
                 topics: dict[str, str] | None = None,
                 qos: dict[str, list[Qos]] | None = None, distro: bool = True,
                 namespace: str = '/') -> None:
        if storage not in STORAGE:
            raise ValueError(f'storage must be one of {list(STORAGE)}, got {storage!r}')
        self.path = Path(path)
        self._writer = _Writer(self.path, version=9, storage_plugin=STORAGE[storage])
        self.namespace = namespace
        given = dict(TOPIC_TYPES if topics is None else topics)
        #: the name given -> the name in the bag
        self.names = {t: resolve(t, namespace) for t in given}
        self._topics = {self.names[t]: m for t, m in given.items()}
        self._qos = {resolve(t, namespace): v for t, v in (qos or {}).items()}
        self._distro = distro
        self._conns: dict[str, Any] = {}

    def __enter__(self) -> 'BagWriter':
        self._writer.open()
        _fast_chunk_index(self._writer)
        for topic, msgtype in self._topics.items():
            self._conns[topic] = self._writer.add_connection(
                topic, msgtype, typestore=TYPESTORE,
                offered_qos_profiles=self._qos.get(topic) or offered_qos(topic))
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._writer.close()
        if self._distro:
            set_ros_distro(self.path / 'metadata.yaml')

    def write(self, topic: str, t_ns: int, msg: Any) -> None:
        name = self.names.get(topic, topic)
        data = TYPESTORE.serialize_cdr(msg, self._topics[name])
        self._writer.write(self._conns[name], t_ns, data)

    def write_raw(self, topic: str, t_ns: int, data: bytes) -> None:
        self._writer.write(self._conns[self.names.get(topic, topic)], t_ns, data)

    def write_interleaved(self, t_ns: Sequence[int],
                          streams: Sequence[tuple[str, Sequence[bytes]]]) -> None:
        """For each i, message i of every stream ``(topic, CDR messages)`` in the order given,
        stamped ``t_ns[i]``: the bag :meth:`write_raw` would write message by message, byte
        for byte (a test compares them). An MCAP bag gets its records, chunks and indexes
        built here in one pass (:func:`_mcap_bulk_write`) instead of a call of rosbags'
        writer per message."""
        conns = [self._conns[self.names.get(topic, topic)] for topic, _ in streams]
        datas = [msgs for _, msgs in streams]
        n = len(t_ns)
        if any(len(d) != n for d in datas):
            raise ValueError(f'every stream needs {n} messages, got {[len(d) for d in datas]}')
        if not _mcap_bulk_write(self._writer, t_ns, conns, datas):
            for i, t in enumerate(t_ns):
                for conn, msgs in zip(conns, datas):
                    self._writer.write(conn, t, msgs[i])


#: an MCAP message record's header: opcode 0x05, record length, channel id, sequence, log
#: time, publish time (what rosbags' McapWriter.write writes before the data)
_MCAP_MESSAGE = struct.Struct('<BQHIQQ')
#: an MCAP message index record's header: opcode 0x07, record length, channel id, length of
#: the (log time, offset) pairs that follow
_MCAP_INDEX = struct.Struct('<BQHI')
#: rosbags' McapWriter closes a chunk once it holds more than this many bytes
_MCAP_CHUNK = 2 ** 20


def _fast_chunk_index(writer: Writer) -> None:
    """Give rosbags' McapWriter (0.11) of ``writer`` :func:`_mcap_close_chunk` as its
    ``close_chunk``: the same bytes, the per-message index packed by numpy."""
    from rosbags.rosbag2.storage_mcap import McapWriter
    st = writer.storage
    if type(st) is McapWriter and callable(getattr(st, 'close_chunk', None)):
        st.close_chunk = types.MethodType(_mcap_close_chunk, st)


def _mcap_close_chunk(st: Any) -> None:
    """``McapWriter.close_chunk`` of rosbags 0.11: the chunk record, one message index
    record per channel, the chunk index entry kept for the summary; a test compares the
    bags byte for byte."""
    from rosbags.rosbag2.storage_mcap import (PendingChunk, write_record, write_string,
                                              write_uint16, write_uint32, write_uint64)
    chunk = st.chunk
    rec = BytesIO()
    write_uint64(rec, chunk.message_start_time)
    write_uint64(rec, chunk.message_end_time)
    write_uint64(rec, chunk.bio.tell())
    write_uint32(rec, 0)
    compressed = st.compressor(chunk.bio.getvalue())
    write_string(rec, st.compression)
    write_uint64(rec, len(compressed))
    rec.write(compressed)
    chunk_start = st.bio.tell()
    write_record(st.bio, 0x06, rec)
    chunk_end = st.bio.tell()
    offsets: list[tuple[int, int]] = []
    for cid, msgs in chunk.msgs.items():
        offsets.append((cid, st.bio.tell()))
        pairs = np.array(msgs, dtype='<u8').tobytes() if msgs else b''
        st.bio.write(_MCAP_INDEX.pack(0x07, 6 + len(pairs), cid, len(msgs) * 16) + pairs)
    rec = BytesIO()
    write_uint64(rec, chunk.message_start_time)
    write_uint64(rec, chunk.message_end_time)
    write_uint64(rec, chunk_start)
    write_uint64(rec, chunk_end - chunk_start)
    write_uint32(rec, len(offsets) * 10)
    for cid, offset in offsets:
        write_uint16(rec, cid)
        write_uint64(rec, offset)
    write_uint64(rec, st.bio.tell() - chunk_end)
    write_string(rec, st.compression)
    write_uint64(rec, len(compressed))
    write_uint64(rec, chunk.bio.tell())
    st.chunks.append(rec)
    st.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))


def _mcap_bulk_write(writer: Writer, t_ns: Sequence[int], conns: Sequence[Any],
                     datas: Sequence[Sequence[bytes]]) -> bool:
    """The messages of :meth:`BagWriter.write_interleaved` into rosbags' MCAP storage, with
    the bookkeeping ``Writer.write`` and ``McapWriter.write`` do per message (chunk index,
    time ranges, counts; a chunk closed by rosbags' own ``close_chunk`` where it would
    close it). False (nothing written) if the storage is not the McapWriter this was written
    against (rosbags 0.11) or a message is to be compressed: the caller writes them one by
    one then."""
    from rosbags.rosbag2.enums import CompressionMode
    from rosbags.rosbag2.storage_mcap import McapWriter
    st = writer.storage
    if (type(st) is not McapWriter or writer.compression_mode != CompressionMode.NONE
            or not all(hasattr(st, a) for a in ('chunk', 'channel_stats', 'close_chunk',
                                                'message_start_time', 'message_end_time'))
            or not all(c in writer.connections for c in conns)):
        return False
    if not len(t_ns):
        return True
    pack = _MCAP_MESSAGE.pack
    cids = [c.id for c in conns]
    chunk = st.chunk
    bio, index = chunk.bio, chunk.msgs
    pos = bio.tell()
    parts: list[bytes] = []
    lo, hi = chunk.message_start_time, chunk.message_end_time
    opened = False          # a chunk was closed: the next message opens the next one
    for i, t in enumerate(t_ns):
        t = int(t)
        lo, hi = min(t, lo), max(t, hi)
        for cid, msgs in zip(cids, datas):
            if opened:
                lo, hi, opened = min(t, lo), max(t, hi), False
            d = msgs[i]
            index[cid].append((t, pos))
            parts.append(pack(5, 22 + len(d), cid, 0, t, t))
            parts.append(d)
            pos += 31 + len(d)
            if pos > _MCAP_CHUNK:
                bio.write(b''.join(parts))
                parts.clear()
                chunk.message_start_time, chunk.message_end_time = lo, hi
                st.close_chunk()
                chunk = st.chunk
                bio, index = chunk.bio, chunk.msgs
                pos = bio.tell()
                lo, hi, opened = chunk.message_start_time, chunk.message_end_time, True
    bio.write(b''.join(parts))
    chunk.message_start_time, chunk.message_end_time = lo, hi
    t_lo, t_hi = int(min(t_ns)), int(max(t_ns))
    st.message_start_time = min(t_lo, st.message_start_time)
    st.message_end_time = max(t_hi, st.message_end_time)
    writer.min_timestamp = min(t_lo, writer.min_timestamp)
    writer.max_timestamp = max(t_hi, writer.max_timestamp)
    for cid in cids:
        st.channel_stats[cid] += len(t_ns)
        writer.counts[cid] += len(t_ns)
    return True


# -- metadata YAML ------------------------------------------------------------------------
#: strings ruamel's safe dumper writes plain, as they are (no quotes, no other type)
_PLAIN = re.compile(r'[A-Za-z_/][A-Za-z0-9_./-]*\Z')
_WORDS = frozenset(('y', 'yes', 'n', 'no', 'on', 'off', 'true', 'false', 'null'))
#: ruamel's line width: a plain mapping value that would end beyond it goes on a line of its own
_WIDTH = 80


class _NotPlain(Exception):
    """Data :func:`block_yaml` leaves to ruamel."""


def _scalar(v: Any) -> str:
    if v is None:
        return 'null'
    if v is True or v is False:
        return 'true' if v else 'false'
    if type(v) is int:
        return str(v)
    if type(v) is str:
        if v == '':
            return "''"
        if _PLAIN.match(v) and v.lower() not in _WORDS:
            return v
    raise _NotPlain


def _block_mapping(d: dict, ind: int, lead: str, out: list[str]) -> None:
    """``d`` at indent ``ind``; ``lead`` goes before the first key (a sequence's dash)."""
    for i, k in enumerate(sorted(d)):
        if type(k) is not str or not _PLAIN.match(k) or k.lower() in _WORDS:
            raise _NotPlain
        v = d[k]
        prefix = (lead if i == 0 else ' ' * ind) + k + ':'
        if isinstance(v, dict) and v:
            out.append(prefix)
            _block_mapping(v, ind + 2, ' ' * (ind + 2), out)
        elif isinstance(v, list) and v:
            out.append(prefix)
            _block_sequence(v, ind, out)
        elif isinstance(v, (dict, list)):
            out.append(prefix + (' {}' if isinstance(v, dict) else ' []'))
        else:
            text = _scalar(v)
            if len(prefix) + 1 + len(text) > _WIDTH:
                out += [prefix + ' ', ' ' * (ind + 2) + text]
            else:
                out.append(f'{prefix} {text}')


def _block_sequence(seq: list, ind: int, out: list[str]) -> None:
    for v in seq:
        if isinstance(v, dict) and v:
            _block_mapping(v, ind + 2, ' ' * ind + '- ', out)
        elif isinstance(v, (dict, list)):
            raise _NotPlain
        else:
            line = ' ' * ind + '- ' + _scalar(v)
            if len(line) > _WIDTH:
                raise _NotPlain
            out.append(line)


def block_yaml(data: Any) -> str | None:
    """What ruamel's ``YAML(typ='safe')`` with ``default_flow_style = False`` dumps for
    ``data``, for the data of a bag's metadata (mappings with sorted plain keys, lists, ints,
    booleans, None, plain strings); None for anything else. A test compares it with ruamel
    on bags and on generated data."""
    if not isinstance(data, (dict, list)) or not data:
        return None
    out: list[str] = []
    try:
        if isinstance(data, dict):
            _block_mapping(data, 0, '', out)
        else:
            _block_sequence(data, 0, out)
    except _NotPlain:
        return None
    return '\n'.join(out) + '\n'


class _FastYAML:
    """What rosbags' writer uses of ruamel's ``YAML``: ``YAML(typ='safe')``,
    ``default_flow_style = False``, ``dump(data, stream)``. Writes :func:`block_yaml` of the
    data (ruamel's pure-Python emitter took 0.04 s per metadata dump here, measured), and
    leaves to ruamel whatever that does not cover."""

    def __init__(self, typ: str = 'safe', **kw: Any) -> None:
        self._typ, self._kw = typ, kw
        self.default_flow_style: Any = None

    def dump(self, data: Any, stream: Any) -> None:
        text = (block_yaml(data) if self._typ == 'safe' and not self._kw
                and self.default_flow_style is False else None)
        if text is not None:
            stream.write(text)
            return
        from ruamel.yaml import YAML
        yaml = YAML(typ=self._typ, **self._kw)
        yaml.default_flow_style = self.default_flow_style
        yaml.dump(data, stream)


def _with_fast_yaml(func: Any) -> Any:
    """rosbags' own ``func``, its ``YAML`` being :class:`_FastYAML` (the same code, the same
    output; rosbags' module is left as it is)."""
    if 'YAML' not in func.__globals__:
        return func
    f = types.FunctionType(func.__code__, dict(func.__globals__, YAML=_FastYAML),
                           func.__name__, func.__defaults__, func.__closure__)
    f.__kwdefaults__ = func.__kwdefaults__
    f.__qualname__, f.__doc__ = func.__qualname__, func.__doc__
    return f


class _Writer(Writer):
    """rosbags' Writer, its metadata dumped by :class:`_FastYAML`."""

    add_connection = _with_fast_yaml(Writer.add_connection)
    close = _with_fast_yaml(Writer.close)


def set_ros_distro(metadata: Path) -> None:
    """``ros_distro: rosbags`` -> :data:`ROS_DISTRO` in a metadata.yaml rosbags wrote."""
    try:
        text = metadata.read_text()
    except FileNotFoundError:
        return
    new = text.replace('ros_distro: rosbags', f'ros_distro: {ROS_DISTRO}', 1)
    if new != text:
        metadata.write_text(new)


# -- bulk encoding of fixed-layout messages ----------------------------------------------
class _Template:
    """CDR of one message type whose layout is fixed (same names, same array lengths).

    The layout is taken from rosbags' own serializer: one message is serialised with
    sentinel values and the byte offsets of those values are located, then N messages
    are produced by writing the values into copies of that template with numpy. A test
    checks the result equals ``TYPESTORE.serialize_cdr`` message for message.
    """

    _SEC, _NSEC = 0x5A3C1D2E, 0x3B2A1F0E

    def __init__(self, msgtype: str, build: Any, n_doubles: int, stamped: bool) -> None:
        sentinels = [float(np.float64(1.0e-300) * (i + 3)) for i in range(n_doubles)]
        if stamped:
            msg = build(self._SEC * NS + self._NSEC, sentinels)
        else:
            msg = build(None, sentinels)
        data = bytes(TYPESTORE.serialize_cdr(msg, msgtype))
        self.template = np.frombuffer(data, dtype=np.uint8)
        self.offsets = [self._find(data, np.float64(v).tobytes()) for v in sentinels]
        self.stamp = ((self._find(data, np.int32(self._SEC).tobytes()),
                       self._find(data, np.uint32(self._NSEC).tobytes())) if stamped else None)

    @staticmethod
    def _find(data: bytes, needle: bytes) -> int:
        i = data.find(needle)
        if i < 0 or data.find(needle, i + 1) >= 0:
            raise RuntimeError('cannot locate a field in the CDR template')
        return i

    def encode(self, t_ns: np.ndarray | None, values: np.ndarray) -> list[bytes]:
        n = values.shape[0]
        buf = np.tile(self.template, (n, 1))
        vals = np.ascontiguousarray(values, dtype='<f8').view(np.uint8).reshape(n, -1, 8)
        for i, off in enumerate(self.offsets):
            buf[:, off:off + 8] = vals[:, i]
        if self.stamp is not None and t_ns is not None:
            sec, nsec = np.divmod(np.asarray(t_ns, dtype=np.int64), NS)
            i, j = self.stamp
            buf[:, i:i + 4] = sec.astype('<i4').view(np.uint8).reshape(n, 4)
            buf[:, j:j + 4] = nsec.astype('<u4').view(np.uint8).reshape(n, 4)
        return [row.tobytes() for row in buf]


NS = 1_000_000_000


def encode_joint_states(t_ns: np.ndarray, names: Sequence[str], *columns: np.ndarray | None
                        ) -> list[bytes]:
    """CDR of JointState messages; ``columns`` = position, velocity, effort, each (n, len(names))
    or None for an empty field."""
    k = len(names)
    present = [c is not None for c in columns] + [False] * (3 - len(columns))

    def build(t: int | None, v: list[float]) -> Any:
        it = iter(v)
        cols = [[next(it) for _ in range(k)] if p else None for p in present]
        return joint_state(t or 0, names, *cols)
    tpl = _Template('sensor_msgs/msg/JointState', build, k * sum(present), True)
    vals = np.hstack([np.asarray(c, dtype=float) for c in columns if c is not None])
    return tpl.encode(t_ns, vals)


def encode_vector3_stamped(t_ns: np.ndarray, xyz: np.ndarray) -> list[bytes]:
    tpl = _Template('geometry_msgs/msg/Vector3Stamped',
                    lambda t, v: vector3_stamped(t or 0, *v), 3, True)
    return tpl.encode(t_ns, np.asarray(xyz, dtype=float))


def encode_answers(t_ns: np.ndarray, values: np.ndarray) -> list[bytes]:
    """CDR of the controller's answers: Float64MultiArray of each row of ``values`` with
    ``layout.dim[0].label = interfaces.answer_label(t)`` (size = stride = 3)."""
    from . import interfaces as itf
    values = np.asarray(values, dtype=float)

    def build(_t: int | None, v: list[float]) -> Any:
        n = len(v)
        dim = _T['std_msgs/msg/MultiArrayDimension'](label=itf.answer_label(0), size=n, stride=n)
        return _T['std_msgs/msg/Float64MultiArray'](
            layout=_T['std_msgs/msg/MultiArrayLayout'](dim=[dim], data_offset=0),
            data=np.asarray(v, dtype=np.float64))
    tpl = _Template('std_msgs/msg/Float64MultiArray', build, values.shape[1], False)
    rows = tpl.encode(None, values)
    at = bytes(tpl.template).find(itf.answer_label(0).encode()) + len(itf.ANSWER_PREFIX)
    return [row[:at] + b'%019d' % t + row[at + 19:] for row, t in zip(rows, t_ns.tolist())]
