"""A bag's topics as the analysis reads them (rosbags, no rclpy): each wanted topic's
messages in log-time order, the loop's per-step streams decoded in blocks as they are read
so that a long run's CDR is not kept; :mod:`.reader` aligns them into a run."""
from __future__ import annotations

from array import array
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core import interfaces as itf
from ..messages import codec

REQUIRED = (itf.JOINT_STATES, itf.REFERENCE)
OPTIONAL = (itf.COMMANDS, itf.SLIDING, itf.GAINS, itf.SOIL, itf.TRAJECTORY,
            itf.CONTROLLER_TRAJECTORY, itf.CONTROLLER_CONFIG, itf.PLANT_CONFIG, itf.RUN_CONFIG)
#: every topic the analysis reads (relative names)
WANTED = REQUIRED + OPTIONAL


class BagError(ValueError):
    """A bag cannot be analysed (missing topic or joint, unreadable file); names which."""


# -- decoding (messages.codec) --------------------------------------------------------------
#: the loop's per-step streams decoded in blocks of :data:`BLOCK` messages as they are read,
#: by their type's block decoder (a decoded block keeps its values, not its CDR: a long bag's
#: memory); the commands are kept as CDR (HOLD outputs and answers are told apart later)
BLOCK_DECODERS = {('sensor_msgs/msg/JointState', t): codec.joint_state_block
                  for t in (itf.JOINT_STATES, itf.REFERENCE, itf.SLIDING, itf.GAINS)}
BLOCK_DECODERS[('geometry_msgs/msg/Vector3Stamped', itf.SOIL)] = codec.decode_vector3_stampeds
BLOCK = 16384


@dataclass
class Topic:
    """One topic's messages in log-time order: the CDR bytes (``raw``), or for a stream of
    :data:`BLOCK_DECODERS` the blocks as read (``blocks``, in file order: what the decoder
    gave, or the CDR where it could not; ``order``: the log-time order of their rows, None
    if it is the file order)."""

    msgtype: str
    raw: list[bytes]
    log_ns: np.ndarray
    blocks: list[Any] | None = None
    order: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.log_ns)


class Acc:
    """One topic's messages as they are read (see :class:`Topic`)."""

    __slots__ = ('msgtype', 'raw', 'logs', 'blocks', 'decode')

    def __init__(self, msgtype: str, decode: Any = None) -> None:
        self.msgtype, self.decode = msgtype, decode
        self.raw: list[bytes] = []
        self.logs = array('q')
        self.blocks: list[Any] | None = [] if decode is not None else None

    def add(self, t: int, data: bytes) -> None:
        self.raw.append(data)
        self.logs.append(t)
        if self.blocks is not None and len(self.raw) >= BLOCK:
            self.flush()

    def flush(self) -> None:
        """The pending CDR as a block (its columns if of one layout; else kept, and any
        error is the decoder's, later, if the topic is used)."""
        if self.blocks is None or not self.raw:
            return
        try:
            block = self.decode(self.raw)
        except ValueError:
            block = None
        self.blocks.append(self.raw if block is None else block)
        self.raw = []


@dataclass
class JointStates:
    t_ns: np.ndarray
    arrays: list[np.ndarray | None]     # position, velocity, effort: (n, joints) or None


def decode(topic: str, func: Any, *args: Any) -> Any:
    """``func(*args)`` of :mod:`.codec` or :mod:`.rosmsg`, its error (CdrError, ValueError)
    a BagError."""
    try:
        return func(*args)
    except ValueError as exc:
        raise BagError(f'topic {topic}: {exc}') from None


def sorted_topics(acc: dict[str, Acc]) -> dict[str, Topic]:
    """Per topic, the messages in log-time order (stable: equal times keep file order)."""
    topics: dict[str, Topic] = {}
    for topic, a in acc.items():
        a.flush()
        if not a.logs:
            continue
        log_ns = np.asarray(a.logs, dtype=np.int64)
        order = np.argsort(log_ns, kind='stable')
        moved = bool(np.any(order != np.arange(len(order))))
        items = a.raw
        if moved:
            log_ns = log_ns[order]
            if a.blocks is None:
                items = [items[i] for i in order]
        topics[topic] = Topic(a.msgtype, items if a.blocks is None else [], log_ns, a.blocks,
                              order if moved and a.blocks is not None else None)
    return topics


def read_topics(bag: Path) -> tuple[dict[str, Topic], list[str]]:
    """The wanted topics (by resolved name) and every topic of the bag."""
    from rosbags.highlevel import AnyReader
    from ..messages import bagio
    try:
        reader = AnyReader([bag], default_typestore=bagio.TYPESTORE)
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises several unrelated types
        raise BagError(f'{bag}: cannot open bag: {exc}') from exc
    acc: dict[str, Acc] = {}
    with closing(reader):
        take(reader, acc)
        return sorted_topics(acc), sorted({c.topic for c in reader.connections})


def take(reader: Any, acc: dict[str, Acc]) -> int:
    """Add the wanted topics' messages of an open rosbags reader; returns how many."""
    conns = []
    for c in reader.connections:
        hit = itf.split_namespace(c.topic, WANTED)
        if hit is not None:
            conns.append(c)
            if c.topic not in acc:
                acc[c.topic] = Acc(c.msgtype, BLOCK_DECODERS.get((c.msgtype, hit[1])))
    n = 0
    for c, t, data in reader.messages(connections=conns) if conns else ():
        acc[c.topic].add(t, bytes(data))
        n += 1
    return n


def joint_states(name: str, tp: Topic, joints: tuple[str, ...]) -> JointStates:
    """A JointState topic's stamps and position, velocity, effort in the order of
    ``joints``, rows in log-time order (NaN in the rows of a field some blocks lack)."""
    if tp.blocks is None:
        return JointStates(*decode(name, codec.decode_joint_states, tp.raw, joints))
    stamps, parts = [], []
    for b in tp.blocks:             # decoded as read, or CDR of mixed layouts
        t_ns, arrs = decode(name, codec.block_in_joints if isinstance(b, tuple)
                            else codec.decode_joint_states, b, joints)
        stamps.append(t_ns)
        parts.append(arrs)
    t_all = np.concatenate(stamps)
    arrays: list[np.ndarray | None] = []
    for k in range(3):                    # filled block by block: C order, as one decode
        if all(p[k] is None for p in parts):
            arrays.append(None)
            continue
        out = np.full((len(t_all), len(joints)), np.nan)
        at = 0
        for t, p in zip(stamps, parts):
            if p[k] is not None:
                out[at:at + len(t)] = p[k]
            at += len(t)
        arrays.append(out)
    if tp.order is not None:
        t_all = t_all[tp.order]
        arrays = [None if a is None else a[tp.order] for a in arrays]
    return JointStates(t_all, arrays)


def vector3s(name: str, tp: Topic) -> tuple[np.ndarray, np.ndarray]:
    """A Vector3Stamped topic's stamps and (n, 3) values, rows in log-time order."""
    if tp.blocks is None:
        return decode(name, codec.decode_vector3_stampeds, tp.raw)
    parts = [b if isinstance(b, tuple) else decode(name, codec.decode_vector3_stampeds, b)
             for b in tp.blocks]
    t_ns, xyz = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    return (t_ns, xyz) if tp.order is None else (t_ns[tp.order], xyz[tp.order])
