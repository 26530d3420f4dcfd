"""Crash-tolerant bag writing (:class:`SplitBagWriter`: the bag as closed split files, valid
at every moment) and ``excavator bag recover`` / ``excavator bag info``; no rclpy. What a
killed recorder loses and what ``recover`` salvages: docs/ANALYSIS.md, "The bag on disk".
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import time
from contextlib import closing, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.rosbag2.storage_mcap import McapReader
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

from . import bagio
from ..core.interfaces import (COMPRESSIONS, DEFAULT_COMPRESSION, bag_compression,
                               resolved_topics)
from ..core.params import yaml_load

STAGING = '.recording'
METADATA = 'metadata.yaml'
SUFFIX = {'mcap': '.mcap', 'sqlite3': '.db3'}
STORAGE_OF_SUFFIX = {v: k for k, v in SUFFIX.items()}
_UNSET = 2**63 - 1


class BagToolError(ValueError):
    """A bag cannot be written, read or recovered; the message says which file and why."""


# -- per-file summaries and metadata.yaml ---------------------------------------
@dataclass(slots=True)
class FileSummary:
    """What metadata.yaml needs to know about one storage file."""

    path: str                                   # file name, relative to the bag
    start_ns: int                               # first log time (0 when empty)
    end_ns: int                                 # last log time (0 when empty)
    message_count: int
    topics: list[dict[str, Any]] = field(default_factory=list)  # topics_with_message_count


def _topic_entry(name: str, msgtype: str, serialization: str, qos: list[Any], digest: str,
                 count: int) -> dict[str, Any]:
    if not digest and msgtype in bagio.TYPESTORE.fielddefs:
        digest = bagio.TYPESTORE.hash_rihs01(msgtype)
    return bagio.topic_entry(name, msgtype, qos, digest, count, serialization)


def open_storage(path: Path) -> Any:
    """rosbags' reader of one storage file (.mcap or .db3), opened."""
    cls = McapReader if path.suffix == '.mcap' else Sqlite3Reader
    reader = cls(path)
    reader.open()
    return reader


def summarize_file(path: Path) -> FileSummary:
    """Summary of one complete storage file (raises ReaderError if it does not open)."""
    with closing(open_storage(path)) as reader:
        meta = reader.metadata
        count = int(meta.message_count)
        topics = [_topic_entry(c.topic, c.msgtype, c.ext.serialization_format,
                               dump_qos_v9(list(c.ext.offered_qos_profiles)), c.digest,
                               c.msgcount) for c in reader.connections]
        start = int(meta.start_time) if count else 0
        end = int(meta.end_time) - 1 if count else 0
        return FileSummary(path.name, start, end, count, topics)


def summary_from_split_metadata(meta_path: Path, file_name: str) -> FileSummary:
    """Summary of a split from the metadata.yaml its own rosbags Writer wrote."""
    doc = yaml_load(meta_path.read_text())
    info = doc['rosbag2_bagfile_information']
    count = int(info['message_count'])
    start = int(info['starting_time']['nanoseconds_since_epoch']) if count else 0
    end = start + int(info['duration']['nanoseconds']) if count else 0
    return FileSummary(file_name, start, end, count, list(info['topics_with_message_count']))


class BagMetadata:
    """``metadata.yaml`` (rosbag2 version 9) of a bag that grows by whole storage files,
    rewritten after each one. Each file's lines are serialised once, when it is added, and
    its counts summed; what is kept per file is its text (~0.3 kB). After the 3600th split
    (an hour at 1 s) a rewrite took milliseconds, a dump of the whole document 0.27-0.37 s
    (``bench/bench_soak.py``, docs/BENCHMARKS.md). The text equals ``yaml.dump`` of the
    whole document (:func:`bagio.rosbag2_metadata` of the files and their topics)."""

    _LISTS = ('relative_file_paths', 'files')

    def __init__(self, storage: str) -> None:
        self.storage = storage
        self.n_files = 0
        self._first, self._last, self._count = 2**63 - 1, 0, 0   # of the files' messages
        self._topics: dict[tuple[str, str], dict[str, Any]] = {}
        self._text = {k: '' for k in self._LISTS}

    def add(self, f: FileSummary) -> None:
        for entry in f.topics:
            tm = entry['topic_metadata']
            topic = self._topics.setdefault((tm['name'], tm['type']),
                                            {'topic_metadata': dict(tm), 'message_count': 0})
            topic['message_count'] += int(entry['message_count'])
        if f.message_count:
            self._first, self._last = min(self._first, f.start_ns), max(self._last, f.end_ns)
            self._count += f.message_count
        self.n_files += 1
        row = (f.path, f.start_ns, f.end_ns, f.message_count)
        info = bagio.rosbag2_metadata(self.storage, [row], [])['rosbag2_bagfile_information']
        one = bagio.metadata_text({'rosbag2_bagfile_information': {
            k: info[k] for k in self._LISTS}}).splitlines(keepends=True)
        at = [one.index(f'  {k}:\n') for k in self._LISTS] + [len(one)]
        for i, k in enumerate(self._LISTS):
            self._text[k] += ''.join(one[at[i] + 1:at[i + 1]])

    def text(self) -> str:
        # the totals as one file's, the lists spliced in from the text kept per file
        total = [('', self._first, self._last, self._count)] if self._count else []
        doc = bagio.rosbag2_metadata(self.storage, total, list(self._topics.values()))
        info = doc['rosbag2_bagfile_information']
        for k in self._LISTS:
            info[k] = []
        text = bagio.metadata_text(doc)
        if not self.n_files:
            return text
        for k in self._LISTS:
            empty = f'\n  {k}: []\n'
            if text.count(empty) != 1:
                raise ValueError(f'metadata.yaml: {k} not where expected')
            text = text.replace(empty, f'\n  {k}:\n{self._text[k]}')
        return text

    def write(self, bag: Path) -> None:
        """``bag/metadata.yaml``, atomically (a temporary file, then ``os.replace``)."""
        bagio.write_metadata_text(bag / METADATA, self.text())


def write_metadata(bag: Path, files: list[FileSummary], storage: str) -> None:
    """Write ``bag/metadata.yaml`` listing ``files`` in that order, atomically."""
    meta = BagMetadata(storage)
    for f in files:
        meta.add(f)
    meta.write(bag)


# -- the split writer -------------------------------------------------------------
class SplitBagWriter:
    """A rosbag2 bag written as closed split files of ``split_duration`` seconds each
    (<= 0: one file, closed at the end; docs/ANALYSIS.md, "The bag on disk").

    ``write_raw`` like :class:`bagio.BagWriter` (relative names resolved in ``namespace``;
    :attr:`counts` by resolved name); :meth:`poll` now and then closes a split whose
    wall-clock time is up, :meth:`close` at the end."""

    def __init__(self, path: Path | str, storage: str = 'mcap',
                 topics: Mapping[str, str] | None = None, split_duration: float = 1.0,
                 wall_clock: Callable[[], float] = time.monotonic, namespace: str = '/',
                 compression: str | None = 'none') -> None:
        if storage not in SUFFIX:
            raise BagToolError(f'storage must be one of {list(SUFFIX)}, got {storage!r}')
        try:
            self.compression = bag_compression(storage, compression)
        except ValueError as exc:
            raise BagToolError(str(exc)) from None
        self.path = Path(path)
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise BagToolError(f'{self.path} exists and is not an empty directory; '
                               'choose another output')
        self.storage = storage
        self._names, self.topics = resolved_topics(topics, namespace)
        self.split_ns = int(round(split_duration * 1e9)) if split_duration > 0 else 0
        self.split_s = float(split_duration)
        self._clock = wall_clock
        self.path.mkdir(parents=True, exist_ok=True)
        self.staging = self.path / STAGING
        self.files: list[FileSummary] = []        # the closed splits (without topics)
        self._meta = BagMetadata(storage)
        self.counts: dict[str, int] = {t: 0 for t in self.topics}
        self._index = 0
        self._writer: bagio.BagWriter | None = None
        self._split_dir: Path | None = None
        self._opened_at = 0.0
        self._first_ns = 0
        self._closed = False

    # the split currently open
    def _open_split(self) -> bagio.BagWriter:
        name = f'{self.path.name}_{self._index}'
        self._index += 1
        self.staging.mkdir(exist_ok=True)
        self._split_dir = self.staging / name
        writer = bagio.BagWriter(self._split_dir, self.storage, self.topics, distro=False,
                                 compression=self.compression)
        writer.__enter__()
        self._writer = writer
        self._opened_at = self._clock()
        self._first_ns = -1
        return writer

    def _close_split(self) -> None:
        writer, split_dir = self._writer, self._split_dir
        if writer is None or split_dir is None:
            return
        self._writer = self._split_dir = None
        writer.close()
        name = split_dir.name + SUFFIX[self.storage]
        os.replace(split_dir / name, self.path / name)
        summary = summary_from_split_metadata(split_dir / METADATA, name)
        self._meta.add(summary)
        self._meta.write(self.path)
        summary.topics = []
        self.files.append(summary)
        shutil.rmtree(split_dir, ignore_errors=True)

    def write_raw(self, topic: str, t_ns: int, data: bytes | memoryview) -> None:
        """Write one CDR message with log time ``t_ns``."""
        if self._closed:
            raise BagToolError(f'{self.path}: bag already closed')
        w = self._writer
        if w is not None and self.split_ns and (
                (self._first_ns >= 0 and t_ns - self._first_ns >= self.split_ns)
                or self._clock() - self._opened_at >= self.split_s):
            self._close_split()
            w = None
        if w is None:
            w = self._open_split()
        if self._first_ns < 0:
            self._first_ns = t_ns
        name = self._names.get(topic, topic)
        w.write_raw(name, t_ns, data)
        self.counts[name] += 1

    def poll(self) -> None:
        """Close the open split if its wall-clock time is up."""
        if (self._writer is not None and self.split_ns
                and self._clock() - self._opened_at >= self.split_s):
            self._close_split()

    def close(self) -> None:
        """Close the open split; a bag that got no message still gets one (empty) split."""
        if self._closed:
            return
        if self._writer is None and not self.files:
            self._open_split()
        self._close_split()
        with suppress(OSError):
            self.staging.rmdir()
        self._closed = True

    def __enter__(self) -> 'SplitBagWriter':
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- salvage and recover ------------------------------------------------------------
def _mcap_contents(path: Path) -> tuple[dict[int, str], dict[int, Channel],
                                        list[tuple[str, int, bytes]]]:
    """Schema names, channels and ``(topic, log_time, data)`` messages of an MCAP file, in
    order, up to the first record that is cut off or does not decode (a chunk's CRC checked
    when set): what a killed writer's file holds whole."""
    schemas: dict[int, str] = {}
    channels: dict[int, Channel] = {}
    msgs: list[tuple[str, int, bytes]] = []
    with suppress(Exception), path.open('rb') as f:   # the file is damaged from there on
        for r in StreamReader(f, validate_crcs=True).records:
            if isinstance(r, Message):
                if r.channel_id in channels:
                    msgs.append((channels[r.channel_id].topic, r.log_time, r.data))
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Schema):
                schemas[r.id] = r.name
    return schemas, channels, msgs


@dataclass
class Salvage:
    """Outcome of salvaging one storage file."""

    source: Path
    status: str          # 'complete', 'salvaged', 'empty'
    messages: int
    output: Path | None


def salvage_file(src: Path, dst: Path, compression: str = DEFAULT_COMPRESSION) -> Salvage:
    """A complete storage file ``dst`` made of ``src`` (docs/ANALYSIS.md, "The bag on disk");
    ``status='empty'`` and ``dst`` not written when nothing can be salvaged."""
    try:
        summarize_file(src)
    except Exception:  # noqa: BLE001
        pass
    else:
        os.replace(src, dst)
        return Salvage(src, 'complete', -1, dst)
    if src.suffix != '.mcap':
        return Salvage(src, 'empty', 0, None)
    schemas, channels, msgs = _mcap_contents(src)
    if not msgs:
        return Salvage(src, 'empty', 0, None)
    topics = {c.topic: schemas[c.schema_id] for c in channels.values()
              if schemas.get(c.schema_id) in bagio.TYPESTORE.fielddefs}
    qos = {c.topic: parse_qos(c.metadata['offered_qos_profiles']) for c in channels.values()
           if c.topic in topics and c.metadata.get('offered_qos_profiles')}
    tmp = dst.parent / f'.salvage-{dst.stem}'
    shutil.rmtree(tmp, ignore_errors=True)
    kept = [m for m in msgs if m[0] in topics]
    with bagio.BagWriter(tmp, 'mcap', topics, qos=qos, distro=False,
                         compression=compression) as out:
        for topic, t_ns, data in kept:
            out.write_raw(topic, t_ns, data)
    os.replace(tmp / f'{tmp.name}.mcap', dst)
    shutil.rmtree(tmp, ignore_errors=True)
    return Salvage(src, 'salvaged', len(kept), dst)


_SPLIT_RE = re.compile(r'_(\d+)$')


def split_index(name: str) -> int | None:
    """The position of a storage file in the recording: ``<bag>_<i>.mcap`` -> i."""
    m = _SPLIT_RE.search(Path(name).stem)
    return int(m.group(1)) if m else None


def _order_key(s: FileSummary) -> tuple[int, int, int, str]:
    """Files in the order they were recorded: by split index (``bag_10`` after ``bag_9``;
    first log times may come from bad stamps), then files without one, by first log time."""
    i = split_index(s.path)
    if i is not None:
        return (0, i, 0, s.path)
    return (1, 0, s.start_ns if s.message_count else _UNSET, s.path)


def storage_files(bag: Path) -> list[Path]:
    return sorted(p for p in bag.iterdir() if p.is_file() and p.suffix in STORAGE_OF_SUFFIX)


ACTIVE_S = 5.0


def recover(bag: Path | str, log: Callable[[str], None] = print,
            force: bool = False, compression: str = DEFAULT_COMPRESSION) -> dict[str, Any]:
    """Salvage what a killed recording left (into MCAP chunks of ``compression``) and
    rebuild ``metadata.yaml``; BagToolError if the unfinished split was written in the last
    ``ACTIVE_S`` s (a recorder probably still running) unless ``force``."""
    bag = Path(bag)
    if not bag.is_dir():
        raise FileNotFoundError(f'{bag}: no such bag directory')
    report: dict[str, Any] = {'salvaged': [], 'dropped': [], 'files': []}
    staging = bag / STAGING
    if staging.is_dir() and not force:
        newest = max((p.stat().st_mtime for p in staging.rglob('*')), default=0.0)
        if time.time() - newest < ACTIVE_S:
            raise BagToolError(f'{bag}: {STAGING}/ was written {time.time() - newest:.1f} s '
                               'ago; is the recorder still running? (--force to recover '
                               'anyway)')
    if staging.is_dir():
        for split in sorted(p for p in staging.iterdir() if p.is_dir()):
            for src in sorted(p for p in split.iterdir() if p.suffix in STORAGE_OF_SUFFIX):
                res = salvage_file(src, bag / src.name, compression)
                _log_salvage(res, log)
                report['salvaged' if res.output else 'dropped'].append(str(src))
        shutil.rmtree(staging)
    summaries: list[FileSummary] = []
    for path in storage_files(bag):
        try:
            summaries.append(summarize_file(path))
            continue
        except Exception:  # noqa: BLE001 - unreadable: salvage in place
            pass
        tmp = path.with_name(path.name + '.salvage')
        res = salvage_file(path, tmp, compression)
        _log_salvage(res, log)
        if res.output is None:
            path.unlink()
            report['dropped'].append(str(path))
            continue
        os.replace(tmp, path)
        report['salvaged'].append(str(path))
        summaries.append(summarize_file(path))
    if not summaries:
        raise BagToolError(f'{bag}: no readable storage file; nothing to recover')
    storages = {STORAGE_OF_SUFFIX[Path(s.path).suffix] for s in summaries}
    if len(storages) > 1:
        raise BagToolError(f'{bag}: mixed storage formats {sorted(storages)}')
    summaries.sort(key=_order_key)
    write_metadata(bag, summaries, storages.pop())
    report['files'] = [s.path for s in summaries]
    report['message_count'] = sum(s.message_count for s in summaries)
    log(f'{bag}: metadata.yaml rebuilt: {len(summaries)} file(s), '
        f'{report["message_count"]} messages')
    return report


def _log_salvage(res: Salvage, log: Callable[[str], None]) -> None:
    if res.status == 'complete':
        log(f'{res.source}: complete file, kept as {res.output.name if res.output else "-"}')
    elif res.status == 'salvaged':
        log(f'{res.source}: truncated; salvaged {res.messages} messages of its complete '
            f'chunks into {res.output.name if res.output else "-"}')
    else:
        log(f'{res.source}: truncated with no complete chunk; nothing salvaged, dropped')


# -- info ------------------------------------------------------------------------
def chunks_line(paths: list[Path]) -> str:
    """``Chunks: zstd (N chunks, X MB of Y MB)`` of MCAP files (their summaries), '' if
    there is none."""
    from mcap.reader import make_reader
    kinds: set[str] = set()
    n = packed = size = 0
    for path in (p for p in paths if p.suffix == '.mcap'):
        with suppress(Exception), path.open('rb') as f:
            for c in make_reader(f).get_summary().chunk_indexes:
                kinds.add(c.compression or 'none')
                n, packed, size = n + 1, packed + c.compressed_size, size + c.uncompressed_size
    if not n:
        return ''
    return (f'Chunks:            {", ".join(sorted(kinds))} ({n} chunks, {packed / 1e6:.2f} MB '
            f'of {size / 1e6:.2f} MB)')


def info(bag: Path | str) -> str:
    """A ``ros2 bag info``-like text, with any trace of an unfinished recording."""
    from rosbags.rosbag2 import Reader
    bag = Path(bag)
    if not bag.exists():
        raise FileNotFoundError(f'{bag}: no such bag')
    lines: list[str] = []
    problems: list[str] = []
    if bag.is_dir() and (bag / STAGING).is_dir() and any((bag / STAGING).iterdir()):
        problems.append(f'{STAGING}/ holds an unfinished split (recorder killed or running)')
    try:
        reader = Reader(bag)
        reader.open()
    except Exception as exc:  # noqa: BLE001
        problems.append(f'not readable: {exc}')
        reader = None
    if reader is not None:
        with closing(reader):
            files, storage = [bag.name], bag.suffix
            if bag.is_dir():
                doc = yaml_load((bag / METADATA).read_text())['rosbag2_bagfile_information']
                files = [Path(p).name for p in doc['relative_file_paths']]
                storage = str(doc.get('storage_identifier', '?'))
                extra = [p.name for p in storage_files(bag) if p.name not in files]
                if extra:
                    problems.append(f'storage file(s) not in metadata.yaml: {extra}')
            dur = reader.duration / 1e9 if reader.message_count else 0.0
            start = reader.start_time / 1e9 if reader.message_count else 0.0
            shown = files if len(files) <= 4 else files[:2] + ['...'] + files[-1:]
            chunks = chunks_line([bag / f for f in files] if bag.is_dir() else [bag])
            lines += [f'Files:             {len(files)} ({", ".join(shown)})',
                      f'Storage:           {storage}', *([chunks] if chunks else []),
                      f'Duration:          {dur:.9f} s',
                      f'Start:             {start:.9f} s',
                      f'Messages:          {reader.message_count}',
                      'Topics:']
            width = max((len(t) for t in reader.topics), default=0)
            for topic, ti in sorted(reader.topics.items()):
                lines.append(f'  {topic:<{width}}  {ti.msgtype}  count: {ti.msgcount}')
    if problems:
        lines.append('Problems (run `excavator bag recover BAG`):')
        lines += [f'  - {p}' for p in problems]
    return '\n'.join(lines)


# -- CLI ------------------------------------------------------------------------------
def add_bag_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest='bag_command', required=True, metavar='ACTION')
    r = sub.add_parser('recover', help='salvage a killed recording and rebuild metadata.yaml',
                       description='Salvage what a killed recording left (the unfinished '
                       'split, truncated MCAP files: every complete chunk) and rebuild '
                       'metadata.yaml from the storage files.')
    r.add_argument('bag', type=Path, help='bag directory')
    r.add_argument('--force', action='store_true',
                   help='recover even if the recording looks active (written < 5 s ago)')
    r.add_argument('--compression', choices=COMPRESSIONS, default=DEFAULT_COMPRESSION,
                   help='chunk compression of the salvaged MCAP files (default '
                   f'{DEFAULT_COMPRESSION}; the complete files are kept as they are)')
    i = sub.add_parser('info', help='topics, counts, duration, and traces of a killed recording')
    i.add_argument('bag', type=Path, help='bag directory (or a .mcap/.db3 file)')


def run_bag(args: argparse.Namespace) -> int:
    """``recover`` (then the info of the recovered bag) or ``info`` (exit status 1 when the
    bag shows problems)."""
    if args.bag_command == 'recover':
        recover(args.bag, log=lambda s: print(s, file=sys.stderr), force=args.force,
                compression=args.compression)
    text = info(args.bag)
    print(text)
    return 1 if args.bag_command == 'info' and 'Problems' in text else 0
