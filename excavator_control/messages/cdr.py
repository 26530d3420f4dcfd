"""The low level of the codec: a bounds-checked walk of one CDR message (:class:`Reader`),
the layout it leaves (:class:`Layout`: later messages of the same layout read with one
``struct``, many at once with numpy) and the decoder cache on it (:class:`Cached`). No rclpy.
The wire format: docs/BRIDGE.md, "CDR".
"""
from __future__ import annotations

import struct
from typing import Any, Callable, Sequence

import numpy as np

from ..core.interfaces import NS_PER_S as NS


class CdrError(ValueError):
    """The bytes are not a CDR encoding of the type; the message says where."""


#: uint32 and builtin_interfaces/Time, big and little endian (index: the encapsulation's
#: second byte)
U32 = (struct.Struct('>I'), struct.Struct('<I'))
STAMP = (struct.Struct('>iI'), struct.Struct('<iI'))


def _align(o: int, n: int) -> int:
    """XCDR1 (what rmw_fastrtps and rosbags write): offset ``o`` aligned to ``n`` relative to
    the end of the 4-byte encapsulation header."""
    return o if n == 1 else 4 + (o - 4 + n - 1) // n * n


def utf8(data: bytes, o: int, end: int) -> str:
    """The text of the string whose bytes with their NUL are ``data[o:end]``; CdrError."""
    if data[end - 1] != 0:
        raise CdrError(f'string at byte {o}: no NUL terminator')
    try:
        return bytes(data[o:end - 1]).decode('utf-8')
    except UnicodeDecodeError as exc:
        raise CdrError(f'string at byte {o}: not UTF-8 ({exc.reason})') from None


class Reader:
    """One bounds-checked walk of a message (every fault a :class:`CdrError`). It notes
    where the structure is (counts and string lengths: ``fixed``; string contents with
    their NUL: ``strings``), the stamp and the float64 runs, for :class:`Layout`."""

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
        return U32[self.le].unpack_from(self.data, o)[0]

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
        text = utf8(self.data, o, end)
        if bound and n - 1 > bound:
            raise CdrError(f'string at byte {o}: {n - 1} chars, bound {bound}')
        self.strings.append((o, end))
        self.o = end
        return text

    def stamp(self) -> tuple[int, int]:
        """A builtin_interfaces/Time: (sec, nanosec)."""
        o = self.stamp_at = self.skip(4, 2)
        return STAMP[self.le].unpack_from(self.data, o)

    def doubles(self, n: int | None = None) -> tuple[float, ...]:
        """A sequence<float64> (``n`` None) or float64[n]."""
        if n is None:
            n = self.count(what='sequence<double>')
        o = self.skip(8, n)
        self.runs.append((o, n))
        return struct.unpack_from(f'{"<" if self.le else ">"}{n}d', self.data, o) if n else ()


def merge(ranges: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Byte ranges ``[a, b)`` sorted, overlapping and touching ones joined, empty ones out."""
    out: list[list[int]] = []
    for a, b in sorted(ranges):
        if out and a <= out[-1][1]:
            out[-1][1] = max(out[-1][1], b)
        elif b > a:
            out.append([a, b])
    return [(a, b) for a, b in out]


class Layout:
    """The layout of a walked message: a message of the same length whose structure and
    strings are byte for byte the same (but for ``free`` ranges: an answer's digits) has its
    stamp and float64 runs at the same offsets. Padding bytes are not compared (Fast CDR
    leaves them unset)."""

    def __init__(self, r: Reader, free: Sequence[tuple[int, int]] = ()) -> None:
        data = r.data
        self.n = r.n
        keep = [(a, b) for a, b in r.fixed + r.strings]
        for fa, fb in free:                      # cut the free ranges out
            keep = [p for a, b in keep for p in ((a, min(b, fa)), (max(a, fb), b)) if p[1] > p[0]]
        exact = merge(keep)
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


class Cached:
    """A decoder: the walk ``walk(reader)`` for a new layout, :class:`Layout` for a message
    of the layout seen last (``fast(last result, Layout.unpack(data))`` gives what ``walk``
    gives, or None: walk it)."""

    def __init__(self, walk: Callable[[Reader], Any], fast: Callable[..., Any],
                 free: Callable[[Reader, Any], Sequence[tuple[int, int]]] = lambda r, v: ()):
        self.walk, self.fast, self.free = walk, fast, free
        self.layout: Layout | None = None
        self.last: Any = None

    def decode(self, data: bytes) -> Any:
        lay = self.layout
        if lay is not None and lay.matches(data):
            out = self.fast(self.last, lay.unpack(data))
            if out is not None:
                return out
        r = Reader(data)
        out = self.walk(r)
        self.layout, self.last = Layout(r, self.free(r, out)), out
        return out
