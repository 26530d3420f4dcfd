"""Structural check of a message's CDR against its ROS type, before it is recorded.

:class:`CdrChecker` answers "does this byte string parse as a ``pkg/msg/Type``?" without
building a message: the encapsulation (CDR, big or little endian, XCDR1 alignment as
rmw_fastrtps and rosbags write it), every string (length, NUL terminator, UTF-8), every
sequence count (within its bound and within the message) and the total length (at most
:data:`TRAILING_MAX` bytes left over; Fast CDR buffers can end with a few padding bytes).
Numbers are not judged (any bit pattern of a float64 is a float64), nor are padding bytes
(Fast CDR leaves them unset).

Speed: the first message of a byte length is walked field by field (about 20-40 us for a
JointState of 3 joints); the walk notes where the fixed-size numbers are. A later message of
the same length whose other bytes (encapsulation, sequence counts, string lengths) are
identical parses the same way, so it is accepted after comparing those few slices and
checking each string that differs (NUL, UTF-8): about 1-2 us. The loop's topics have one
layout each (plus the controller's HOLD output on the commands).

The schema comes from the rosidl Python class of the type (``SLOT_TYPES``); no rclpy
context is needed. Types with a ``wstring`` or ``long double`` field are checked by
``rclpy.serialization.deserialize_message`` instead (slow; none of the loop's types).
"""
from __future__ import annotations

import importlib
import struct
from typing import Any

#: bytes after the last field that are not an error (Fast CDR pads; 8 zero bytes seen after
#: a JointState with an empty sequence<double>)
TRAILING_MAX = 12
#: layouts (byte lengths) remembered per checker
LAYOUTS_MAX = 8

_SIZES = {'boolean': 1, 'octet': 1, 'char': 1, 'uint8': 1, 'int8': 1,
          'uint16': 2, 'int16': 2, 'wchar': 2, 'uint32': 4, 'int32': 4, 'float': 4,
          'uint64': 8, 'int64': 8, 'double': 8}
_U32 = (struct.Struct('>I'), struct.Struct('<I'))


class CdrError(ValueError):
    """The bytes are not a CDR encoding of the type; the message says where."""


class _Unsupported(Exception):
    pass


def message_class(msgtype: str) -> Any:
    """The rosidl Python class of ``pkg/msg/Type``."""
    pkg, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def _compile(t: Any, depth: int = 0) -> tuple:
    """rosidl_parser type -> op: ('prim', size) | ('str', max) | ('seq', op, max) |
    ('arr', op, n) | ('struct', (op, ...))."""
    from rosidl_parser import definition as d
    if depth > 32:
        raise _Unsupported('nested too deep')
    if isinstance(t, d.BasicType):
        if t.typename not in _SIZES:
            raise _Unsupported(t.typename)
        return ('prim', _SIZES[t.typename])
    if isinstance(t, d.AbstractWString):
        raise _Unsupported('wstring')
    if isinstance(t, d.AbstractString):
        return ('str', t.maximum_size if isinstance(t, d.BoundedString) else None)
    if isinstance(t, d.Array):
        return ('arr', _compile(t.value_type, depth + 1), t.size)
    if isinstance(t, d.AbstractSequence):
        bound = t.maximum_size if isinstance(t, d.BoundedSequence) else None
        return ('seq', _compile(t.value_type, depth + 1), bound)
    if isinstance(t, d.NamespacedType):
        cls = message_class('/'.join([*t.namespaces, t.name]))
        return ('struct', tuple(_compile(s, depth + 1) for s in cls.SLOT_TYPES))
    raise _Unsupported(type(t).__name__)


def _align(o: int, n: int) -> int:
    """XCDR1: alignment relative to the end of the 4-byte encapsulation header."""
    return o if n == 1 else 4 + (o - 4 + n - 1) // n * n


class _Walk:
    """One field-by-field walk of a message (the slow path)."""

    __slots__ = ('data', 'n', 'u32', 'free', 'strings')

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.n = len(data)
        self.u32 = _U32[data[1]].unpack_from
        self.free: list[tuple[int, int]] = []        # where the fixed-size numbers are
        self.strings: list[tuple[int, int]] = []     # string contents (with the NUL)

    def align(self, o: int, n: int) -> int:
        """Aligned offset; padding bytes may hold anything (Fast CDR leaves them unset)."""
        a = _align(o, n)
        if a > o:
            self.free.append((o, a))
        return a

    def count(self, o: int, what: str) -> tuple[int, int]:
        o = self.align(o, 4)
        if o + 4 > self.n:
            raise CdrError(f'{what}: message ends at byte {self.n}')
        return self.u32(self.data, o)[0], o + 4

    def op(self, op: tuple, o: int) -> int:
        kind = op[0]
        if kind == 'prim':
            o = self.align(o, min(op[1], 8))
            end = o + op[1]
            if end > self.n:
                raise CdrError(f'number at byte {o}: message ends at byte {self.n}')
            self.free.append((o, end))
            return end
        if kind == 'str':
            length, o = self.count(o, 'string length')
            end = o + length
            if length == 0 or end > self.n:
                raise CdrError(f'string at byte {o}: length {length} of {self.n - o} left')
            if self.data[end - 1] != 0:
                raise CdrError(f'string at byte {o}: no NUL terminator')
            if op[1] is not None and length - 1 > op[1]:
                raise CdrError(f'string at byte {o}: {length - 1} chars, bound {op[1]}')
            try:
                self.data[o:end - 1].decode('utf-8')
            except UnicodeDecodeError as exc:
                raise CdrError(f'string at byte {o}: not UTF-8 ({exc.reason})') from None
            self.strings.append((o, end))
            return end
        if kind == 'seq':
            count, o = self.count(o, 'sequence count')
            if op[2] is not None and count > op[2]:
                raise CdrError(f'sequence at byte {o}: {count} elements, bound {op[2]}')
            return self.elements(op[1], count, o)
        if kind == 'arr':
            return self.elements(op[1], op[2], o)
        for field in op[1]:
            o = self.op(field, o)
        return o

    def elements(self, elem: tuple, count: int, o: int) -> int:
        if count == 0:
            return o
        if elem[0] == 'prim':
            size = elem[1]
            o = self.align(o, min(size, 8))
            end = o + count * size
            if end > self.n:
                raise CdrError(f'sequence at byte {o}: {count} x {size} bytes, '
                               f'{self.n - o} left')
            self.free.append((o, end))
            return end
        if count > self.n - o:                 # every element takes at least one byte
            raise CdrError(f'sequence at byte {o}: {count} elements, {self.n - o} bytes left')
        for _ in range(count):
            o = self.op(elem, o)
        return o


class CdrChecker:
    """``check(data)``: raises :class:`CdrError` unless ``data`` is a CDR ``msgtype``."""

    def __init__(self, msgtype: str) -> None:
        self.msgtype = msgtype
        self.cls = message_class(msgtype)
        try:
            self.schema: tuple | None = ('struct', tuple(_compile(s)
                                                         for s in self.cls.SLOT_TYPES))
        except _Unsupported:
            self.schema = None
        # byte length -> (structure, strings): the slices (start, end, bytes) that must be
        # equal for the fast path, and the string contents, each valid if equal or if it
        # still ends in NUL and is UTF-8 (e.g. the answer label, a stamp in digits)
        self.layouts: dict[int, tuple[tuple[tuple[int, int, bytes], ...],
                                      tuple[tuple[int, int, bytes], ...]]] = {}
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
        n = len(data)
        if n < 4 or data[0] != 0 or data[1] not in (0, 1):
            raise CdrError('not CDR (encapsulation must be 00 00 or 00 01)')
        if self.schema is None:
            self._deserialize(data)
            return
        walk = _Walk(data)
        try:
            end = walk.op(self.schema, 4)
        except (struct.error, IndexError) as exc:      # defensive: bounds are checked
            raise CdrError(f'malformed: {exc}') from None
        if n - end > TRAILING_MAX:
            raise CdrError(f'{n - end} bytes after the message (at most {TRAILING_MAX})')
        # the structure of this length: everything but the numbers, the padding, the
        # encapsulation options and the trailing bytes
        keep: list[tuple[int, int, bytes]] = []
        o = 0
        for a, b in sorted([*walk.free, *walk.strings, (2, 4), (end, n)]):
            if a > o:
                keep.append((o, a, data[o:a]))
            o = max(o, b)
        if len(self.layouts) >= LAYOUTS_MAX:
            self.layouts.clear()
        self.layouts[n] = (tuple(keep), tuple((a, b, data[a:b]) for a, b in walk.strings))

    def _deserialize(self, data: bytes) -> None:
        from rclpy.serialization import deserialize_message
        try:
            deserialize_message(data, self.cls)
        except Exception as exc:  # noqa: BLE001 - whatever the C layer raises
            raise CdrError(f'does not deserialize: {exc}') from None
