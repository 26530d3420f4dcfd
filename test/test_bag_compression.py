"""Compressed MCAP chunks (zstd, lz4): written by the bag writers, read by every reader of the
package (rosbags, analysis, BagScan, ``excavator bag info``/``recover``/``analyze``)."""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.storage_mcap import McapReader

from excavator_control.analysis import BagScan, load_run, metrics
from excavator_control.core import interfaces as itf
from excavator_control.core.params import load_preset
from excavator_control.messages import bagio
from excavator_control.messages.bagtools import BagToolError, SplitBagWriter, recover
from excavator_control.sim.offline import simulate, write_bag
from excavator_control.tools.cli import main as cli_main

from test_bagtools import TOPICS, messages, read_all

RUN_FIELDS = ('t_ns', 'q', 'qd', 'effort', 'tau', 'q_ref', 'qd_ref', 'qdd_ref', 's',
              'integral', 'switching', 'ks', 'tau_m', 'soil')


def chunk_compressions(bag: Path) -> set[str]:
    """The compression of every chunk of every MCAP file of ``bag`` (mcap's summary)."""
    out: set[str] = set()
    for path in sorted(bag.glob('*.mcap')):
        with path.open('rb') as f:
            out |= {c.compression for c in make_reader(f).get_summary().chunk_indexes}
    return out


def where_aside(m: dict[str, Any]) -> dict[str, Any]:
    """Metrics without what names the bag (its path, its label)."""
    return {k: v for k, v in m.items() if k not in ('bag', 'label')}


def bag_bytes(bag: Path) -> int:
    return sum(p.stat().st_size for p in bag.iterdir() if p.is_file())


def test_the_default_is_zstd_for_mcap_and_none_for_sqlite3() -> None:
    assert itf.bag_compression('mcap') == itf.DEFAULT_COMPRESSION == 'zstd'
    assert itf.bag_compression('sqlite3') == 'none'
    assert itf.bag_compression('mcap', 'lz4') == 'lz4'
    with pytest.raises(ValueError, match=r"compression must be one of \['none', 'zstd', "
                       r"'lz4'\], got 'gzip'"):
        itf.bag_compression('mcap', 'gzip')
    with pytest.raises(ValueError, match="storage 'sqlite3' has none"):
        itf.bag_compression('sqlite3', 'zstd')
    with pytest.raises(BagToolError, match="storage 'sqlite3' has none"):
        SplitBagWriter(Path('unused'), 'sqlite3', compression='lz4')


@pytest.fixture(scope='module')
def offline(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[tuple[str, int, bytes]]]:
    """A 1 s offline run's bag (uncompressed) and its messages in bag order."""
    cfg = load_preset('paper_smc', {'loop.duration': 1.0})
    log, plan = simulate(cfg)
    bag = tmp_path_factory.mktemp('offline') / 'bag'
    write_bag(bag, cfg, log, plan)
    with Reader(bag) as r:
        return bag, [(c.topic, t, bytes(d)) for c, t, d in r.messages()]


def split_bag(path: Path, msgs: list[tuple[str, int, bytes]], compression: str) -> Path:
    """``msgs`` as the recorder writes them: splits of 0.25 s of log time."""
    with SplitBagWriter(path, split_duration=0.25, wall_clock=lambda: 0.0,
                        compression=compression) as w:
        for topic, t, data in msgs:
            w.write_raw(topic, t, data)
    return path


@pytest.mark.parametrize('compression', ['zstd', 'lz4'])
def test_a_compressed_bag_reads_back_through_every_reader(
        offline: tuple[Path, Any], tmp_path: Path, compression: str,
        capsys: pytest.CaptureFixture[str]) -> None:
    """A recording of compressed chunks holds the same messages as the uncompressed one and
    analyses to the same run and metrics; metadata.yaml names no rosbag2 compression mode
    (as rosbag2's MCAP storage presets write it); the bag is at least twice smaller."""
    src, msgs = offline
    plain = split_bag(tmp_path / 'plain', msgs, 'none')
    bag = split_bag(tmp_path / 'bag', msgs, compression)
    assert chunk_compressions(bag) == {compression} and chunk_compressions(plain) == {''}
    assert len(list(bag.glob('*.mcap'))) == 5
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert (info['compression_mode'], info['compression_format']) == ('', '')
    assert info['ros_distro'] == 'jazzy' and info['message_count'] == len(msgs)
    assert read_all(bag) == msgs == read_all(plain)
    assert 2 * bag_bytes(bag) < bag_bytes(plain)
    # the analysis: load_run (excavator analyze, live --bag), BagScan (excavator run)
    ref, run, scan = load_run(src), load_run(bag), BagScan(bag)
    got = scan.load()
    for f in RUN_FIELDS:
        np.testing.assert_array_equal(getattr(run, f), getattr(ref, f), err_msg=f)
        np.testing.assert_array_equal(getattr(got, f), getattr(ref, f), err_msg=f)
    assert where_aside(metrics(run)) == where_aside(metrics(ref)) == where_aside(metrics(got))
    assert scan.messages == len(msgs)
    assert cli_main(['analyze', '--json', str(bag)]) == 0
    analysed = where_aside(json.loads(capsys.readouterr().out))
    assert cli_main(['analyze', '--json', str(src)]) == 0
    assert analysed == where_aside(json.loads(capsys.readouterr().out))
    # excavator bag info
    assert cli_main(['bag', 'info', str(bag)]) == 0
    out = capsys.readouterr().out
    assert re.search(r'/joint_states +sensor_msgs/msg/JointState  count: 1001\n', out), out
    assert f'Chunks:            {compression}' in out


@pytest.mark.parametrize('compression', ['zstd', 'lz4'])
def test_recover_salvages_every_complete_chunk_of_a_truncated_compressed_bag(
        tmp_path: Path, compression: str) -> None:
    """A killed single-file writer of compressed chunks: recover writes the messages of
    every complete chunk (a prefix of what was written), in chunks of the compression asked
    for, and rebuilds metadata.yaml."""
    msgs = messages(12000, period_ns=1_000_000)    # ≈ 2.6 MB of CDR: two chunks and a tail
    bag = tmp_path / 'bag'
    with bagio.BagWriter(bag, topics=TOPICS, compression=compression) as w:
        for topic, t, data in msgs:
            w.write_raw(topic, t, data)
    mcap = bag / 'bag.mcap'
    reader = McapReader(mcap)
    reader.open()
    chunks = list(reader.chunks)
    reader.close()
    assert len(chunks) >= 3 and {c.compression for c in chunks} == {compression}
    cut = chunks[-1].chunk_start_offset + chunks[-1].chunk_length // 2   # inside the last
    whole = sum(sum(c.channel_count.values()) for c in chunks[:-1])
    assert 0 < whole < len(msgs)
    with mcap.open('r+b') as f:
        f.truncate(cut)
    (bag / 'metadata.yaml').unlink()
    with pytest.raises(Exception, match='metadata'):
        Reader(bag).open()
    report = recover(bag, log=lambda s: None, compression=compression)
    assert report['salvaged'] == [str(mcap)] and report['message_count'] == whole
    assert read_all(bag) == msgs[:whole]
    assert chunk_compressions(bag) == {compression}


def test_the_lz4_writer_writes_what_rosbags_writes(tmp_path: Path) -> None:
    """The bag of the mcap library's writer (lz4 chunks) and rosbags' (none) differ in the
    chunks' compression only: the same connections (type, message definition, offered QoS),
    messages and metadata.yaml, but the file names."""
    msgs = messages(300)
    bags = {}
    for c in ('none', 'lz4'):
        with bagio.BagWriter(tmp_path / c, topics=TOPICS, compression=c) as w:
            for topic, t, data in msgs:
                w.write_raw(topic, t, data)
        bags[c] = tmp_path / c
    with Reader(bags['none']) as a, Reader(bags['lz4']) as b:
        for x, y in zip(a.connections, b.connections, strict=True):
            assert (x.topic, x.msgtype, x.msgdef, x.digest, x.ext) == \
                (y.topic, y.msgtype, y.msgdef, y.digest, y.ext)
        assert [(c.topic, t, bytes(d)) for c, t, d in b.messages()] == msgs
    docs = [yaml.safe_load((bags[c] / 'metadata.yaml').read_text().replace(f'{c}.mcap', 'X'))
            for c in ('none', 'lz4')]
    assert docs[0] == docs[1]
    with (bags['lz4'] / 'lz4.mcap').open('rb') as f:
        reader = make_reader(f)
        assert reader.get_header().profile == 'ros2'
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert yaml.safe_load(meta['rosbag2']['serialized_metadata']) == \
        docs[1]['rosbag2_bagfile_information'] | {'relative_file_paths': ['lz4.mcap'],
                                                  'files': meta_files(docs[1], 'lz4.mcap')}
    with pytest.raises(ValueError, match='exists already'):
        bagio.BagWriter(bags['lz4'], topics=TOPICS, compression='lz4')


def meta_files(doc: dict[str, Any], name: str) -> list[dict[str, Any]]:
    return [dict(f, path=name) for f in doc['rosbag2_bagfile_information']['files']]
