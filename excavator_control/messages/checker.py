"""The structural check of a CDR message of any type (:class:`Checker`: the recorder's check
of what it records), compiled from the type's rosbags definition. No rclpy.
"""
from __future__ import annotations

from rosbags.typesys.store import Typestore

from .cdr import CdrError, Reader, merge, utf8
from .rosmsg import deserialize, store_for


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


def _check(r: Reader, op: tuple) -> None:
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
                        utf8(data, a, b)
                return
        self._walk(data)

    def _walk(self, data: bytes) -> None:
        self.slow += 1
        r = Reader(data)
        if self.schema is None:
            deserialize(data, self.msgtype)
            return
        _check(r, self.schema)
        if r.n - r.o > TRAILING_MAX:
            raise CdrError(f'{r.n - r.o} bytes after the message (at most {TRAILING_MAX})')
        if len(self.layouts) >= LAYOUTS_MAX:
            self.layouts.clear()
        self.layouts[r.n] = ([(a, b, bytes(data[a:b])) for a, b in merge(r.fixed)],
                             [(a, b, bytes(data[a:b])) for a, b in r.strings])
