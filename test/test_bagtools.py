"""Split bag writing, what a kill leaves, ``excavator bag recover`` and ``bag info``."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.storage_mcap import McapReader

from excavator_control.messages import rosmsg
from excavator_control.messages import bagio
from excavator_control.core import interfaces as itf
from excavator_control.messages.bagtools import STAGING, BagToolError, SplitBagWriter, recover
from excavator_control.tools.cli import main as cli_main

JOINTS = ['boom_joint', 'stick_joint', 'bucket_joint']
#: the names the bag holds (resolved: the loop in the root namespace)
JS, CMD = itf.resolve(itf.JOINT_STATES), itf.resolve(itf.COMMANDS)
TOPICS = {JS: itf.TOPIC_TYPES[itf.JOINT_STATES], CMD: itf.TOPIC_TYPES[itf.COMMANDS]}


class FakeClock:
    """Wall clock under the test's control."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def messages(n: int, period_ns: int = 10_000_000) -> list[tuple[str, int, bytes]]:
    """n joint states (position[0] = k) and n commands, interleaved, every period."""
    out = []
    for k in range(n):
        t = k * period_ns
        js = rosmsg.joint_state(t, JOINTS, [float(k), 0.0, 0.0], [0.0] * 3, [0.0] * 3)
        out.append((JS, t,
                    bytes(bagio.TYPESTORE.serialize_cdr(js, itf.TOPIC_TYPES[itf.JOINT_STATES]))))
        cmd = rosmsg.float64_array([float(k), 1.0, 2.0])
        out.append((CMD, t,
                    bytes(bagio.TYPESTORE.serialize_cdr(cmd, itf.TOPIC_TYPES[itf.COMMANDS]))))
    return out


def read_all(bag: Path) -> list[tuple[str, int, bytes]]:
    with Reader(bag) as r:
        return [(c.topic, t, bytes(d)) for c, t, d in r.messages()]


def test_splits_by_log_time_and_reads_back(tmp_path: Path) -> None:
    msgs = messages(350)                       # 3.5 s at 100 Hz
    clock = FakeClock()
    with SplitBagWriter(tmp_path / 'bag', topics=TOPICS, split_duration=1.0,
                        wall_clock=clock) as w:
        for topic, t, data in msgs:
            w.write_raw(topic, t, data)
    files = sorted(p.name for p in (tmp_path / 'bag').glob('*.mcap'))
    assert files == [f'bag_{i}.mcap' for i in range(4)]
    assert not (tmp_path / 'bag' / STAGING).exists()
    assert read_all(tmp_path / 'bag') == msgs
    with Reader(tmp_path / 'bag') as r:
        assert r.message_count == 700
        assert r.topics[JS].msgcount == 350
        assert r.start_time == 0 and r.end_time == 349 * 10_000_000 + 1


def test_splits_by_wall_time_and_poll(tmp_path: Path) -> None:
    msgs = messages(10)
    clock = FakeClock()
    w = SplitBagWriter(tmp_path / 'bag', topics=TOPICS, split_duration=1.0, wall_clock=clock)
    for topic, t, data in msgs[:4]:
        w.write_raw(topic, t, data)
    w.poll()
    assert not w.files                          # less than 1 s of wall time: still open
    clock.now = 1.5
    w.poll()                                    # the idle split is closed...
    assert len(w.files) == 1
    assert read_all(tmp_path / 'bag') == msgs[:4]   # ...and readable while recording
    for topic, t, data in msgs[4:]:
        w.write_raw(topic, t, data)
    w.close()
    assert read_all(tmp_path / 'bag') == msgs


def test_killed_writer_keeps_all_closed_splits(tmp_path: Path) -> None:
    """A copy of the directory taken mid-recording is what a SIGKILL leaves on disk."""
    msgs = messages(250)
    clock = FakeClock()
    w = SplitBagWriter(tmp_path / 'bag', topics=TOPICS, split_duration=1.0, wall_clock=clock)
    for topic, t, data in msgs:
        w.write_raw(topic, t, data)             # splits 0, 1 closed; split 2 open (2.0-2.49 s)
    killed = tmp_path / 'killed'
    shutil.copytree(tmp_path / 'bag', killed)
    w.close()
    closed = [m for m in msgs if m[1] < 2 * 10**9]
    assert read_all(killed) == closed           # valid as it is, without recover
    with pytest.raises(BagToolError, match='recorder still running'):
        recover(killed, log=lambda s: None)    # the split was written just now
    report = recover(killed, log=lambda s: None, force=True)
    assert report['dropped'] and not (killed / STAGING).exists()
    assert read_all(killed) == closed
    assert read_all(tmp_path / 'bag') == msgs


def test_recover_rebuilds_missing_metadata(tmp_path: Path) -> None:
    msgs = messages(150)
    with SplitBagWriter(tmp_path / 'bag', topics=TOPICS, wall_clock=FakeClock()) as w:
        for topic, t, data in msgs:
            w.write_raw(topic, t, data)
    (tmp_path / 'bag' / 'metadata.yaml').unlink()   # e.g. killed between move and rewrite
    recover(tmp_path / 'bag', log=lambda s: None)
    assert read_all(tmp_path / 'bag') == msgs
    recover(tmp_path / 'bag', log=lambda s: None)   # idempotent on a healthy bag
    assert read_all(tmp_path / 'bag') == msgs


def test_recover_salvages_a_truncated_mcap(tmp_path: Path) -> None:
    """A killed single-file writer: every complete 1 MiB chunk is salvaged."""
    msgs = messages(12000, period_ns=1_000_000)    # ≈ 2.6 MB: two complete chunks and a tail
    bag = tmp_path / 'bag'
    with bagio.BagWriter(bag, topics=TOPICS) as w:
        for topic, t, data in msgs:
            w.write_raw(topic, t, data)
    mcap = bag / 'bag.mcap'
    size = mcap.stat().st_size
    cut = int(size * 0.9)                          # footer, summary and the last chunk cut off
    reader = McapReader(mcap)
    reader.open()
    whole = sum(sum(c.channel_count.values()) for c in reader.chunks
                if c.chunk_start_offset + c.chunk_length <= cut)
    assert 0 < whole < len(msgs)
    reader.close()
    with mcap.open('r+b') as f:
        f.truncate(cut)
    (bag / 'metadata.yaml').unlink()
    with pytest.raises(Exception):
        Reader(bag).open()
    report = recover(bag, log=lambda s: None)
    assert report['salvaged'] == [str(mcap)]
    got = read_all(bag)
    assert len(got) == whole                       # every message of every complete chunk
    assert got == msgs[:whole]                     # a prefix, nothing invented


def test_sqlite3_splits(tmp_path: Path) -> None:
    msgs = messages(220)
    with SplitBagWriter(tmp_path / 'bag', 'sqlite3', TOPICS, wall_clock=FakeClock()) as w:
        for topic, t, data in msgs:
            w.write_raw(topic, t, data)
    assert len(list((tmp_path / 'bag').glob('*.db3'))) == 3
    assert read_all(tmp_path / 'bag') == msgs


def test_empty_recording_is_a_valid_bag(tmp_path: Path) -> None:
    SplitBagWriter(tmp_path / 'bag', topics=TOPICS).close()
    with Reader(tmp_path / 'bag') as r:
        assert r.message_count == 0 and set(r.topics) == set(TOPICS)


def test_output_must_be_new(tmp_path: Path) -> None:
    (tmp_path / 'bag').mkdir()
    (tmp_path / 'bag' / 'x').write_text('')
    with pytest.raises(BagToolError, match='not an empty directory'):
        SplitBagWriter(tmp_path / 'bag')


def test_bag_cli_info_and_recover(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    msgs = messages(150)
    w = SplitBagWriter(tmp_path / 'bag', topics=TOPICS, wall_clock=FakeClock())
    for topic, t, data in msgs:
        w.write_raw(topic, t, data)
    killed = tmp_path / 'killed'
    shutil.copytree(tmp_path / 'bag', killed)
    w.close()
    assert cli_main(['bag', 'info', str(tmp_path / 'bag')]) == 0
    out = capsys.readouterr().out
    assert '/joint_states' in out and 'count: 150' in out
    assert cli_main(['bag', 'info', str(killed)]) == 1
    assert 'excavator bag recover' in capsys.readouterr().out
    assert cli_main(['bag', 'recover', str(killed)]) == 2
    assert 'still running' in capsys.readouterr().err
    assert cli_main(['bag', 'recover', '--force', str(killed)]) == 0
    assert 'count: 100' in capsys.readouterr().out
    assert cli_main(['bag', 'info', str(killed)]) == 0
    capsys.readouterr()
    assert cli_main(['bag', 'recover', str(tmp_path / 'nope')]) == 2
    assert 'no such bag' in capsys.readouterr().err


def test_split_file_stats(tmp_path: Path) -> None:
    """metadata.yaml per-file entries are consistent with the storage files."""
    import yaml
    msgs = messages(230)
    with SplitBagWriter(tmp_path / 'bag', topics=TOPICS, wall_clock=FakeClock()) as w:
        for topic, t, data in msgs:
            w.write_raw(topic, t, data)
    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    info = info['rosbag2_bagfile_information']
    counts = [f['message_count'] for f in info['files']]
    assert counts == [200, 200, 60] and info['message_count'] == 460
    starts = np.array([f['starting_time']['nanoseconds_since_epoch'] for f in info['files']])
    np.testing.assert_array_equal(starts, [0, 10**9, 2 * 10**9])


# -- offered QoS, ros_distro, file order ------------------------------------------------------
def _metadata(bag: Path) -> dict:
    import yaml
    return yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']


def _check_qos_and_distro(bag: Path, topics: dict[str, str]) -> None:
    """metadata.yaml as ``ros2 bag`` of Jazzy writes it (version 9): per topic a sequence
    of profiles with the policies by name; the latched topics transient_local depth 1."""
    info = _metadata(bag)
    assert info['version'] == 9 and info['ros_distro'] == 'jazzy'
    seen = {}
    for entry in info['topics_with_message_count']:
        tm = entry['topic_metadata']
        seen[tm['name']] = tm['offered_qos_profiles']
    assert set(seen) == set(topics)
    infinite = {'sec': 9223372036, 'nsec': 854775807}
    for topic, profiles in seen.items():
        latched = itf.split_namespace(topic, itf.LATCHED) is not None
        assert profiles == [{
            'history': 'keep_last', 'depth': 1 if latched else 1000, 'reliability': 'reliable',
            'durability': 'transient_local' if latched else 'volatile', 'deadline': infinite,
            'lifespan': infinite, 'liveliness': 'automatic',
            'liveliness_lease_duration': infinite, 'avoid_ros_namespace_conventions': False}], \
            topic
    with Reader(bag) as r:                     # and rosbags reads them back
        for c in r.connections:
            (qos,), = [c.ext.offered_qos_profiles]
            assert qos.durability.name == ('TRANSIENT_LOCAL' if itf.split_namespace(
                c.topic, itf.LATCHED) is not None else 'VOLATILE')
            assert qos.reliability.name == 'RELIABLE'


def test_bags_offer_the_loops_qos_and_say_jazzy(tmp_path: Path) -> None:
    # the recorder's split writer, a killed copy of it after recover, and a single-file bag
    # (the offline run's writer)
    w = SplitBagWriter(tmp_path / 'bag', topics=dict(itf.TOPIC_TYPES), wall_clock=FakeClock())
    for topic, t, data in messages(150):
        w.write_raw(topic, t, data)
    killed = tmp_path / 'killed'
    shutil.copytree(tmp_path / 'bag', killed)
    w.close()
    resolved = {itf.resolve(t): m for t, m in itf.TOPIC_TYPES.items()}
    _check_qos_and_distro(tmp_path / 'bag', resolved)
    recover(killed, log=lambda s: None, force=True)
    _check_qos_and_distro(killed, resolved)
    with bagio.BagWriter(tmp_path / 'single') as b:
        b.write(itf.CONTROLLER_CONFIG, 0, rosmsg.string('config'))
    _check_qos_and_distro(tmp_path / 'single', resolved)
    # in a namespace: the names under it, the same profiles
    with bagio.BagWriter(tmp_path / 'ns', namespace='excavator1') as b:
        b.write(itf.PLANT_CONFIG, 0, rosmsg.string('config'))
    _check_qos_and_distro(tmp_path / 'ns', {itf.resolve(t, '/excavator1'): m
                                            for t, m in itf.TOPIC_TYPES.items()})
    # a truncated single file: its salvaged copy keeps the profiles
    msgs = messages(12000, period_ns=1_000_000)
    bag = tmp_path / 'cut'
    with bagio.BagWriter(bag, topics=TOPICS) as b:
        for topic, t, data in msgs:
            b.write_raw(topic, t, data)
    mcap = bag / 'cut.mcap'
    with mcap.open('r+b') as f:
        f.truncate(int(mcap.stat().st_size * 0.9))
    (bag / 'metadata.yaml').unlink()
    assert recover(bag, log=lambda s: None)['salvaged'] == [str(mcap)]
    _check_qos_and_distro(bag, TOPICS)


def test_qos_in_bags_is_what_the_nodes_offer() -> None:
    """bagio's table of offered QoS (no rclpy there) agrees with the nodes' profiles."""
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from excavator_control.nodes import common
    from excavator_control.nodes.recorder import LATCHED
    assert set(bagio.LATCHED_TOPICS) == LATCHED
    for topic, profile in ((itf.TRAJECTORY, common.LATCHED_QOS),
                           (itf.CONTROLLER_TRAJECTORY, common.LATCHED_QOS),
                           (itf.CONTROLLER_CONFIG, common.LATCHED_QOS),
                           (itf.PLANT_CONFIG, common.LATCHED_QOS),
                           ('/excavator1/' + itf.PLANT_CONFIG, common.LATCHED_QOS),
                           ('/excavator1/' + itf.JOINT_STATES, common.STREAM_QOS),
                           ('/excavator1/' + itf.CLOCK, common.CLOCK_QOS),
                           (itf.JOINT_STATES, common.STREAM_QOS),
                           (itf.COMMANDS, common.STREAM_QOS),
                           (itf.CLOCK, common.CLOCK_QOS), (itf.DIAGNOSTICS, common.DIAG_QOS)):
        (qos,) = bagio.offered_qos(topic)
        assert qos.depth == profile.depth, topic
        assert (qos.durability.name == 'TRANSIENT_LOCAL') == \
            (profile.durability == DurabilityPolicy.TRANSIENT_LOCAL), topic
        assert profile.reliability == ReliabilityPolicy.RELIABLE


def test_recover_orders_files_by_their_split_index(tmp_path: Path) -> None:
    """13 splits whose first log times run backwards (a bag of bad stamps): recover lists
    them in the order they were recorded, not by name (bag_10 after bag_1) or by time."""
    clock = FakeClock()
    w = SplitBagWriter(tmp_path / 'bag', topics=TOPICS, split_duration=1.0, wall_clock=clock)
    msgs = messages(13)
    order = []
    for i in range(13):
        topic, _, data = msgs[2 * i]
        t = (13 - i) * 10**9                   # each split earlier in log time than the last
        w.write_raw(topic, t, data)
        order.append(t)
        clock.now += 1.5                       # the next message opens a new split
    w.close()
    names = [f'bag_{i}.mcap' for i in range(13)]
    assert _metadata(tmp_path / 'bag')['relative_file_paths'] == names
    for meta_lost in (False, True):
        if meta_lost:
            (tmp_path / 'bag' / 'metadata.yaml').unlink()
        report = recover(tmp_path / 'bag', log=lambda s: None)
        assert report['files'] == names
        assert _metadata(tmp_path / 'bag')['relative_file_paths'] == names
    from excavator_control.messages.bagtools import open_storage, split_index
    got = []                                   # the files in the listed order: as recorded
    for name in names:
        reader = open_storage(tmp_path / 'bag' / name)
        got += [t for _, t, _ in reader.messages(list(reader.connections))]
        reader.close()
    assert got == order
    assert [split_index(n) for n in ('bag_0.mcap', 'x_12.db3', 'bag.mcap')] == [0, 12, None]


def test_salvage_of_a_file_cut_anywhere_is_the_prefix_of_its_whole_chunks(
        tmp_path: Path) -> None:
    """Cut inside the magic, the header, the channel records, a chunk, right after a chunk,
    inside the summary: the salvaged file holds exactly the messages of the chunks that end
    before the cut, in order; a cut before the first whole chunk gives nothing."""
    from excavator_control.messages.bagtools import open_storage, salvage_file
    msgs = messages(12000, period_ns=1_000_000)
    bag = tmp_path / 'bag'
    with bagio.BagWriter(bag, topics=TOPICS) as w:
        for topic, t, data in msgs:
            w.write_raw(topic, t, data)
    full = (bag / 'bag.mcap').read_bytes()
    reader = McapReader(bag / 'bag.mcap')
    reader.open()
    ends = [(c.chunk_start_offset + c.chunk_length, sum(c.channel_count.values()))
            for c in reader.chunks]
    reader.close()
    assert len(ends) >= 3
    first = ends[0][0]
    cuts = [3, 12, 40, first - 1, first, first + 1, ends[1][0] + 7, ends[-1][0] - 1,
            ends[-1][0], len(full) - 1]
    for cut in cuts:
        src, dst = tmp_path / f'cut{cut}.mcap', tmp_path / f'out{cut}.mcap'
        src.write_bytes(full[:cut])
        whole = sum(n for end, n in ends if end <= cut)
        res = salvage_file(src, dst)
        if not whole:
            assert (res.status, res.output, dst.exists()) == ('empty', None, False), cut
            continue
        assert (res.status, res.messages) == ('salvaged', whole), cut
        out = open_storage(dst)
        got = [(c.topic, t, bytes(d)) for c, t, d in out.messages(list(out.connections))]
        out.close()
        assert got == msgs[:whole], cut


def test_salvage_reads_zstd_chunks(tmp_path: Path) -> None:
    """A truncated MCAP of zstd-compressed chunks (``ros2 bag record --compression-mode
    storage``, here rosbags' writer): the messages of its whole chunks are salvaged."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
    from excavator_control.messages.bagtools import salvage_file
    msgs = messages(12000, period_ns=1_000_000)
    w = Writer(tmp_path / 'z', version=9, storage_plugin=StoragePlugin.MCAP)
    w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        conns = {t: w.add_connection(t, m, typestore=bagio.TYPESTORE) for t, m in TOPICS.items()}
        for topic, t, data in msgs:
            w.write(conns[topic], t, data)
    src = tmp_path / 'z' / 'z.mcap'
    reader = McapReader(src)
    reader.open()
    assert {c.compression for c in reader.chunks} == {'zstd'}
    cut = reader.chunks[-1].chunk_start_offset + 10
    whole = sum(sum(c.channel_count.values()) for c in reader.chunks[:-1])
    reader.close()
    with src.open('r+b') as f:
        f.truncate(cut)
    res = salvage_file(src, tmp_path / 'out.mcap')
    assert (res.status, res.messages) == ('salvaged', whole) and whole > 0


def test_salvage_ends_at_a_chunk_whose_crc_does_not_match(tmp_path: Path) -> None:
    """An MCAP with chunk CRCs (mcap's writer, as ``ros2 bag record``) cut after its third
    chunk, a byte of its second chunk flipped: only the first chunk's messages are salvaged."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    from excavator_control.messages.bagtools import open_storage, salvage_file
    msgs = [(topic, i, data) for i, (topic, _, data) in enumerate(messages(600))]
    src = tmp_path / 'crc.mcap'
    with src.open('wb') as f:
        w = Writer(f, chunk_size=8192, compression=CompressionType.NONE)
        w.start('ros2', 'test')
        ids = {t: w.register_channel(t, 'cdr', w.register_schema(m, 'ros2msg', b''))
               for t, m in TOPICS.items()}
        for topic, t, data in msgs:
            w.add_message(ids[topic], t, data, t)
        w.finish()
    with src.open('rb') as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 4 and all(c.compression == '' for c in chunks)
    raw = bytearray(src.read_bytes()[:chunks[2].chunk_start_offset + chunks[2].chunk_length])
    raw[chunks[1].chunk_start_offset + chunks[1].chunk_length - 3] ^= 0xFF
    src.write_bytes(bytes(raw))
    res = salvage_file(src, tmp_path / 'out.mcap')
    whole = sum(1 for _, t, _ in msgs if t <= chunks[0].message_end_time)
    assert (res.status, res.messages) == ('salvaged', whole) and 0 < whole < len(msgs)
    out = open_storage(tmp_path / 'out.mcap')
    got = [(c.topic, t, bytes(d)) for c, t, d in out.messages(list(out.connections))]
    out.close()
    assert got == msgs[:whole]


def whole_metadata(files) -> dict:
    """The metadata of ``files`` as one document: their rows, their topics summed."""
    topics: dict = {}
    for f in files:
        for e in f.topics:
            tm = e['topic_metadata']
            t = topics.setdefault(tm['name'], {'topic_metadata': tm, 'message_count': 0})
            t['message_count'] += e['message_count']
    return bagio.rosbag2_metadata('mcap', [(f.path, f.start_ns, f.end_ns, f.message_count)
                                           for f in files], list(topics.values()))


def test_metadata_of_a_growing_bag_is_the_whole_documents_dump(tmp_path: Path) -> None:
    import yaml
    from excavator_control.messages.bagtools import BagMetadata, FileSummary, summarize_file
    with SplitBagWriter(tmp_path / 'bag', topics=TOPICS, split_duration=0.5,
                        wall_clock=FakeClock()) as w:
        for topic, t, data in messages(120):              # 1.2 s: three splits
            w.write_raw(topic, t, data)
    files = [summarize_file(tmp_path / 'bag' / f.path) for f in w.files]
    assert len(files) == 3
    # the split writer's own metadata.yaml: these files, their topics summed
    written = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    assert written == whole_metadata(files)
    # after each file, empty ones among them, the text is yaml's dump of the whole document
    empty = FileSummary('bag_x.mcap', 0, 0, 0, [])
    for order in ([empty] + files, files[:1] + [empty] + files[1:]):
        meta = BagMetadata('mcap')
        assert meta.text() == bagio.metadata_text(whole_metadata([]))
        for i, f in enumerate(order):
            meta.add(f)
            assert meta.text() == bagio.metadata_text(whole_metadata(order[:i + 1]))
    info = yaml.safe_load(meta.text())['rosbag2_bagfile_information']
    assert info['relative_file_paths'][1] == 'bag_x.mcap'
    assert info['message_count'] == 240 and len(info['files']) == 4
