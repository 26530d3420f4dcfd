"""The ``recorder`` node as a process: SIGINT/SIGTERM give a complete bag, SIGKILL loses at
most the open split (≈ 1 s), and ``excavator bag recover`` tidies up.

Every process started here runs with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and the
ROS_DOMAIN_ID of this test run (rosfixtures: reserved with a lock, so concurrent test runs
do not share it), in its own session; whatever is still running at the end of a test is
killed by process group (the ROS wheels re-exec the interpreter at start-up, so the group,
not just the pid, is signalled).
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
from rosbags.rosbag2 import Reader

import rosfixtures
from rosfixtures import node_env

from excavator_control.messages import rosmsg
from excavator_control.messages import bagio
from excavator_control.core import interfaces as itf
from excavator_control.messages.bagtools import STAGING, recover
from excavator_control.messages.config_topics import controller_yaml
from excavator_control.core.params import RunConfig

PUBLISHER = r'''
import json, sys, time
import rclpy
from excavator_control.nodes.common import LATCHED_QOS, PROGRESS_QOS, STREAM_QOS
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from excavator_control.core.interfaces import answer_label
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String, UInt64
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

cfg = json.loads(sys.argv[1])
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node('test_publisher')
latched, stream = LATCHED_QOS, STREAM_QOS      # the profiles the nodes publish with
names = ['boom_joint', 'stick_joint', 'bucket_joint']
js = node.create_publisher(JointState, 'joint_states', stream)
ref = node.create_publisher(JointState, 'controller/reference', stream)
cmd = node.create_publisher(Float64MultiArray, 'effort_controller/commands', stream)
traj = node.create_publisher(JointTrajectory, 'planner/joint_trajectory', latched)
conf = node.create_publisher(String, 'controller/config', latched)   # as the controller
progress = []             # the recorder's ~/progress: states taken (states and answers)
node.create_subscription(UInt64, 'recorder/progress', lambda m: progress.append(m.data),
                         PROGRESS_QOS)
t0 = time.monotonic()
while any(p.get_subscription_count() < 1 for p in (js, ref, cmd, traj, conf)):
    rclpy.spin_once(node, timeout_sec=0.01)
    if time.monotonic() - t0 > 60:
        sys.exit('recorder never subscribed')
m = JointTrajectory(joint_names=names, points=[JointTrajectoryPoint(positions=[0.0, 1.0, 2.0])])
m.header.stamp.sec, m.header.stamp.nanosec = divmod(time.time_ns(), 10**9)
traj.publish(m)
conf.publish(String(data=cfg['config']))
open(cfg['ready'], 'w').close()
period = 1.0 / cfg['rate']
nxt = time.monotonic()
base = time.time_ns()     # stamps in the recorder's clock (wall time), 1 ms apart
for k in range(cfg['n']):
    stamp = time.time_ns() if cfg['wall_stamps'] else base + k * 10**6
    for pub, off in ((js, 0.0), (ref, 0.5)):
        s = JointState(name=names, position=[float(k), off, 2.0], velocity=[0.1, 0.2, 0.3],
                       effort=[3.0, 4.0, 5.0])
        s.header.stamp.sec, s.header.stamp.nanosec = divmod(stamp, 10**9)
        pub.publish(s)
    answer = Float64MultiArray(data=[float(k), 7.0, 8.0])   # as the controller answers
    answer.layout.dim = [MultiArrayDimension(label=answer_label(stamp), size=3, stride=3)]
    cmd.publish(answer)
    nxt += period
    d = nxt - time.monotonic()
    if d > 0:
        time.sleep(d)
t_end = time.monotonic() + cfg['linger']
while time.monotonic() < t_end or (not progress or progress[-1] < cfg['n']) and \
        time.monotonic() < t_end + 10:
    rclpy.spin_once(node, timeout_sec=0.01)
with open(cfg['done'], 'w') as fh:
    json.dump(progress, fh)
node.destroy_node()
rclpy.try_shutdown()
'''


@pytest.fixture
def ros_env(tmp_path: Path) -> dict[str, str]:
    """Loopback-only discovery on the domain of this test run, for every process started
    (rosfixtures set it in this process's environment too)."""
    env = node_env(tmp_path)
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


class Processes:
    """Processes of one test, each in its own session; killed by group at the end."""

    def __init__(self, env: dict[str, str], logdir: Path) -> None:
        self.env, self.logdir = env, logdir
        self.procs: list[subprocess.Popen] = []

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = (self.logdir / f'{name}.log').open('w')
        p = subprocess.Popen(args, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                             start_new_session=True, cwd=self.logdir)
        self.procs.append(p)
        return p

    def signal(self, p: subprocess.Popen, sig: int) -> None:
        if p.poll() is None:
            os.killpg(p.pid, sig)

    def log(self, name: str) -> str:
        path = self.logdir / f'{name}.log'
        return path.read_text() if path.exists() else ''

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass


@pytest.fixture
def procs(ros_env: dict[str, str], tmp_path: Path) -> Iterator[Processes]:
    ps = Processes(ros_env, tmp_path)
    try:
        yield ps
    finally:
        ps.stop_all()


def _wait_file(path: Path, timeout: float, procs: Processes) -> None:
    t_end = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > t_end:
            pytest.fail(f'{path.name} did not appear in {timeout} s\nrecorder:\n'
                        f'{procs.log("recorder")}\npublisher:\n{procs.log("publisher")}')
        time.sleep(0.02)


def _start(procs: Processes, tmp_path: Path, *, n: int, storage: str = 'mcap',
           split: float = 1.0, wall_stamps: bool = False) -> tuple[subprocess.Popen,
                                                                   subprocess.Popen, Path, str]:
    cfg_text = controller_yaml(RunConfig(preset='recorder_test'))
    bag = tmp_path / 'bag'
    rec = procs.start('recorder', [
        sys.executable, '-m', 'excavator_control.nodes.recorder', '--ros-args',
        '-p', f'output:={bag}', '-p', f'storage:={storage}', '-p', f'split_duration:={split}'])
    script = tmp_path / 'publisher.py'
    script.write_text(PUBLISHER)
    args = {'n': n, 'rate': 1000.0, 'wall_stamps': wall_stamps, 'linger': 0.3,
            'config': cfg_text, 'ready': str(tmp_path / 'ready'), 'done': str(tmp_path / 'done')}
    pub = procs.start('publisher', [sys.executable, str(script), json.dumps(args)])
    return rec, pub, bag, cfg_text


def _read(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    with Reader(bag) as r:
        for c, t, data in r.messages():
            out.setdefault(c.topic, []).append((t, bytes(data)))
    return out


def _joint_states(items: list[tuple[int, bytes]]) -> list[tuple[int, int, int]]:
    """(log time, header stamp, k) of recorded JointStates."""
    res = []
    for t, data in items:
        m = bagio.TYPESTORE.deserialize_cdr(data, 'sensor_msgs/msg/JointState')
        res.append((t, m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, int(m.position[0])))
    return res


R = itf.resolve           # the names in the bag: the recorder in the root namespace


def _check_complete(bag: Path, n: int, cfg_text: str) -> None:
    got = _read(bag)
    assert {k: len(v) for k, v in got.items()} == {
        R(itf.JOINT_STATES): n, R(itf.REFERENCE): n, R(itf.COMMANDS): n, R(itf.TRAJECTORY): 1,
        R(itf.CONTROLLER_CONFIG): 1}
    js = _joint_states(got[R(itf.JOINT_STATES)])
    assert [k for _, _, k in js] == list(range(n))
    base = js[0][1]
    # valid stamps in the recorder's clock: log time = stamp
    assert all(t == stamp == base + k * 10**6 for t, stamp, k in js)
    # the configuration as the controller publishes it (latched), recorded like any topic:
    # an unstamped message, logged at the latest stamp taken (the clock before any)
    (t_cfg, data), = got[R(itf.CONTROLLER_CONFIG)]
    assert bagio.TYPESTORE.deserialize_cdr(data, 'std_msgs/msg/String').data == cfg_text
    received = [t for t, _ in got[R(itf.COMMANDS)]]
    assert t_cfg <= received[-1] and abs(t_cfg - received[0]) < 30 * 10**9
    # the answers: logged at the stamp of the state each answers (its answer label), also
    # when a stream's first messages come after the others' (at the start a reader that
    # matched its writer later gets the first tens of ms at the next heartbeat)
    assert received == [stamp for _, stamp, _ in js]
    (t_traj, data), = got[R(itf.TRAJECTORY)]
    traj = bagio.TYPESTORE.deserialize_cdr(data, 'trajectory_msgs/msg/JointTrajectory')
    assert t_traj == traj.header.stamp.sec * 10**9 + traj.header.stamp.nanosec
    cmds = [bagio.TYPESTORE.deserialize_cdr(d, 'std_msgs/msg/Float64MultiArray').data[0]
            for _, d in got[R(itf.COMMANDS)]]
    assert cmds == [float(k) for k in range(n)]
    assert not (bag / STAGING).exists()


@pytest.mark.dds
@pytest.mark.parametrize('sig,storage', [(signal.SIGINT, 'mcap'), (signal.SIGTERM, 'sqlite3')])
def test_signal_closes_a_complete_bag(procs: Processes, tmp_path: Path, sig: int,
                                      storage: str) -> None:
    n = 1500
    rec, pub, bag, cfg_text = _start(procs, tmp_path, n=n, storage=storage, split=0.5)
    assert pub.wait(timeout=60) == 0, procs.log('publisher')
    progress = json.loads((tmp_path / 'done').read_text())
    assert progress[-1] == n and progress == sorted(progress)   # ~/progress: all, in order
    time.sleep(0.2)
    procs.signal(rec, sig)
    assert rec.wait(timeout=20) == 0, procs.log('recorder')
    assert 'bag closed' in procs.log('recorder')
    _check_complete(bag, n, cfg_text)
    done = _done(procs.log('recorder'))
    assert done['issues'] == {} and done['states'] == n and done['progress'] == n
    with Reader(bag) as r:
        assert len(r.storage.storages) >= 2    # really written as several splits


@pytest.mark.dds
def test_sigkill_loses_at_most_the_open_split(procs: Processes, tmp_path: Path) -> None:
    split = 1.0
    rec, pub, bag, _ = _start(procs, tmp_path, n=4000, split=split, wall_stamps=True)
    _wait_file(tmp_path / 'ready', 60, procs)
    time.sleep(2.6)
    t_kill = time.time_ns()
    procs.signal(rec, signal.SIGKILL)
    rec.wait(timeout=10)
    procs.signal(pub, signal.SIGKILL)
    pub.wait(timeout=10)
    assert (bag / STAGING).is_dir()             # the open split was left behind
    got = _read(bag)                            # readable as it is: every closed split
    js = _joint_states(got[R(itf.JOINT_STATES)])
    ks = [k for _, _, k in js]
    assert ks == list(range(len(ks)))           # nothing missing before the loss
    last = max(stamp for _, stamp, _ in js)
    lost_s = (t_kill - last) / 1e9
    print(f'SIGKILL: {len(ks)} joint states kept, last {lost_s:.3f} s before the kill lost')
    assert lost_s <= split + 0.5, procs.log('recorder')
    assert len(got[R(itf.CONTROLLER_CONFIG)]) == 1 and len(got[R(itf.TRAJECTORY)]) == 1
    recover(bag, log=lambda s: None, force=True)
    assert not (bag / STAGING).exists()
    after = _read(bag)
    assert _joint_states(after[R(itf.JOINT_STATES)])[:len(js)] == js


def _done(log: str) -> dict:
    """The recorder's final ``recorder: done {json}`` line."""
    lines = [x for x in log.splitlines() if x.startswith('recorder: done ')]
    assert lines, log[-3000:]
    return json.loads(lines[-1][len('recorder: done '):])


@pytest.mark.dds
def test_header_stamp_and_topics(ros_env: dict[str, str]) -> None:
    """The recorder's stamp parser reads header.stamp from the CDR of stamped messages."""
    from excavator_control.messages.codec import header_stamp
    from excavator_control.nodes.recorder import STORAGES, parse_topics
    assert set(STORAGES) == set(bagio.STORAGE)       # checked before rosbags is imported
    data = bytes(bagio.TYPESTORE.serialize_cdr(
        rosmsg.joint_state(12_345_678_901, ['a'], [1.0]), 'sensor_msgs/msg/JointState'))
    assert header_stamp(data) == (12, 345_678_901)
    assert header_stamp(b'\x00\x01') is None
    data = bytearray(data)
    data[4:12] = b'\xff\xff\xff\xff\xff\xff\xff\xff'      # sec -1, nanosec 2**32 - 1
    assert header_stamp(bytes(data)) == (-1, 2**32 - 1)
    assert parse_topics(['joint_states', '/clock', '/ex1/controller/config',
                         '/x:std_msgs/msg/String']) == {
        'joint_states': 'sensor_msgs/msg/JointState', '/clock': 'rosgraph_msgs/msg/Clock',
        '/ex1/controller/config': 'std_msgs/msg/String', '/x': 'std_msgs/msg/String'}
    with pytest.raises(ValueError, match='not a known topic'):
        parse_topics(['/unknown'])


@pytest.mark.dds
def test_messages_before_the_bag_opens_are_written_in_order(
        ros_env: dict[str, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The recorder imports rosbags in a thread while discovery runs: what it takes before
    the bag is open waits, and is written first, in order, at the log times it got then."""
    import threading

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from excavator_control.nodes import recorder as Rec
    release = threading.Event()
    real_import = Rec._import_bag_modules

    def slow_import() -> tuple:
        release.wait(30)
        return real_import()

    monkeypatch.setattr(Rec, '_import_bag_modules', slow_import)
    text = controller_yaml(RunConfig(preset='pending'))
    bag = tmp_path / 'bag'
    # sim time and no /clock: the recorder's clock stands at 0, the stamps are plant time
    rclpy.init(args=['--ros-args', '-p', f'output:={bag}', '-p', 'use_sim_time:=true'],
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = Rec.Recorder()
        try:
            cb = {s.topic_name: s.callback for s in node._subs}

            def feed(k: int) -> None:
                cb[R(itf.REFERENCE)](bytes(bagio.TYPESTORE.serialize_cdr(
                    rosmsg.joint_state(k * 10**6, ['a'], [float(k)]),
                    'sensor_msgs/msg/JointState')))
                cb[R(itf.COMMANDS)](bytes(bagio.TYPESTORE.serialize_cdr(
                    rosmsg.float64_array([float(k)]), 'std_msgs/msg/Float64MultiArray')))
            cb[R(itf.CONTROLLER_CONFIG)](bytes(bagio.TYPESTORE.serialize_cdr(
                rosmsg.string(text), 'std_msgs/msg/String')))
            for k in range(5):
                feed(k)
            assert node.bag is None and len(node._pending) == 11
            assert not node.poll_bag()
            release.set()
            assert node.poll_bag(wait=30) and not node._pending
            for k in range(5, 8):
                feed(k)
            node.close()
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown()
    got = _read(bag)
    stamps = [k * 10**6 for k in range(8)]
    assert [t for t, _ in got[R(itf.REFERENCE)]] == stamps
    assert [t for t, _ in got[R(itf.COMMANDS)]] == stamps          # at the latest stamp taken
    assert [bagio.TYPESTORE.deserialize_cdr(d, 'std_msgs/msg/Float64MultiArray').data[0]
            for _, d in got[R(itf.COMMANDS)]] == list(range(8))
    # unstamped, taken before any stamp: the clock (sim time without /clock: 0)
    (t_cfg, data), = got[R(itf.CONTROLLER_CONFIG)]
    assert t_cfg == 0
    assert bagio.TYPESTORE.deserialize_cdr(data, 'std_msgs/msg/String').data == text


@pytest.mark.dds
def test_output_not_empty_is_a_clear_error(ros_env: dict[str, str], tmp_path: Path) -> None:
    """The bag opens after the subscriptions (rosbags loads in a thread): a bad ``output``
    still ends the recorder with exit code 2 and the reason, no traceback, nothing written."""
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'other.txt').write_text('x')
    r = subprocess.run([sys.executable, '-m', 'excavator_control.nodes.recorder', '--ros-args',
                        '-p', f'output:={bag}'], env=ros_env, capture_output=True, text=True,
                       timeout=60, start_new_session=True)
    assert r.returncode == 2, r.stdout + r.stderr
    assert 'exists and is not an empty directory' in r.stderr
    assert 'Traceback' not in r.stderr + r.stdout
    assert sorted(p.name for p in bag.iterdir()) == ['other.txt']


@pytest.mark.dds
@pytest.mark.parametrize('params,why', [
    (['compression:=gzip'], r"compression must be one of \['none', 'zstd', 'lz4'\], got 'gzip'"),
    (['storage:=sqlite3', 'compression:=lz4'], "storage 'sqlite3' has none")])
def test_a_compression_the_storage_cannot_hold_is_a_clear_error(
        ros_env: dict[str, str], tmp_path: Path, params: list[str], why: str) -> None:
    """A bad ``compression`` ends the recorder at once with exit code 2 and the reason."""
    bag = tmp_path / 'bag'
    r = subprocess.run([sys.executable, '-m', 'excavator_control.nodes.recorder', '--ros-args',
                        '-p', f'output:={bag}', *[a for p in params for a in ('-p', p)]],
                       env=ros_env, capture_output=True, text=True, timeout=60,
                       start_new_session=True)
    assert r.returncode == 2, r.stdout + r.stderr
    assert re.search(why, r.stderr), r.stderr
    assert 'Traceback' not in r.stderr + r.stdout and not bag.exists()


# -- content: log times and the CDR check (synthetic time, no DDS) ------------------------------
def test_log_times_from_valid_stamps_near_the_clock_monotonic_per_topic() -> None:
    from excavator_control.nodes.recorder import LogTimes
    S = 10**9
    lt = LogTimes(start_ns=100 * S)            # the clock read 100 s when the recorder started
    js, cmd = itf.JOINT_STATES, itf.COMMANDS
    assert lt.assign(cmd, None, 100 * S) == (100 * S, None)     # no stamp yet: the clock
    assert lt.assign(js, (100, 5), 100 * S) == (100 * S + 5, None)
    assert lt.assign(cmd, None, 100 * S) == (100 * S + 5, None)  # the state it answers
    # a stamp that cannot be used: logged as a message without one
    assert lt.assign(js, (-1, 0), 101 * S) == (100 * S + 5, 'invalid_stamp')
    assert lt.assign(js, (101, 4294967295), 101 * S) == (100 * S + 5, 'invalid_stamp')
    assert lt.assign(js, (2**31 - 1, 0), 101 * S) == (100 * S + 5, 'stamp_ahead')
    assert lt.assign(js, (102, 0), 101 * S) == (102 * S, None)  # within 1 s ahead: its stamp
    assert lt.assign(js, (101, 0), 102 * S) == (102 * S, 'backwards')   # never before the last
    assert lt.assign(js, (0, 7), 102 * S) == (102 * S, 'stamp_before_start')
    assert lt.assign(itf.SOIL, (40, 0), 102 * S) == (40 * S, None)   # 60 s before the start
    assert lt.assign(itf.SOIL, (39, 999_999_999), 102 * S) == (40 * S, 'stamp_before_start')
    fresh = LogTimes(start_ns=100 * S)                   # no stamp accepted yet: the clock
    assert fresh.assign(js, (-1, 0), 100 * S + 3) == (100 * S + 3, 'invalid_stamp')
    # answers (stamped) with a HOLD output (unstamped) between them on one topic: the HOLD
    # output gets the last answer's time, so the next answer is not held back
    assert fresh.assign(js, (100, 2_000_000), 100 * S) == (100 * S + 2_000_000, None)
    assert fresh.assign(cmd, (100, 1_000_000), 100 * S) == (100 * S + 1_000_000, None)
    assert fresh.assign(cmd, None, 100 * S) == (100 * S + 1_000_000, None)
    assert fresh.assign(cmd, (100, 2_000_000), 100 * S) == (100 * S + 2_000_000, None)
    # the trajectory's stamp is the plan's start: its log time, not the unstamped messages'
    assert lt.assign(itf.TRAJECTORY, (102, 500), 102 * S) == (102 * S + 500, None)
    assert lt.assign(cmd, None, 102 * S) == (102 * S, None)
    assert lt.latest == 102 * S
    # sim time before the first /clock: the clock stands at 0, plant time starts at 0
    sim = LogTimes(start_ns=0)
    assert sim.assign(js, (0, 0), 0) == (0, None)
    assert sim.assign(js, (0, 999_000_000), 0) == (999_000_000, None)
    assert sim.assign(js, (1, 1), 0) == (999_000_000, 'stamp_ahead')
    assert sim.assign(js, (0, 5), 0) == (999_000_000, 'backwards')


HOSTILE = r'''
import json, random, sys, time
import rclpy
from rclpy.serialization import serialize_message
from rclpy.signals import SignalHandlerOptions
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Vector3Stamped
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from excavator_control.core.interfaces import TOPIC_TYPES, answer_label
from excavator_control.messages.cdr import CdrError
from excavator_control.messages.checker import Checker
from excavator_control.nodes.common import reliable_qos
from excavator_control.nodes.recorder import LATCHED, has_header, message_class

cfg = json.loads(sys.argv[1])
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node('hostile')
names = ['boom_joint', 'stick_joint', 'bucket_joint']
topics = sorted(TOPIC_TYPES)
pubs = {t: node.create_publisher(message_class(TOPIC_TYPES[t]), t,
                                 reliable_qos(100, latched=t in LATCHED)) for t in topics}
t0 = time.monotonic()
while any(p.get_subscription_count() < 1 for p in pubs.values()):
    rclpy.spin_once(node, timeout_sec=0.01)
    if time.monotonic() - t0 > 60:
        sys.exit('recorder never subscribed')
rnd = random.Random(7)


def message(topic, k, stamp=None):
    """The k-th message of a topic (k in a value), stamped now unless ``stamp``."""
    sec, nsec = divmod(time.time_ns(), 10**9) if stamp is None else stamp
    kind = TOPIC_TYPES[topic]
    if kind == 'sensor_msgs/msg/JointState':
        m = JointState(name=names, position=[float(k), 0.0, 0.0], velocity=[0.0] * 3,
                       effort=[0.0] * 3)
    elif kind == 'geometry_msgs/msg/Vector3Stamped':
        m = Vector3Stamped()
        m.vector.x = float(k)
    elif kind == 'trajectory_msgs/msg/JointTrajectory':
        m = JointTrajectory(joint_names=names,
                            points=[JointTrajectoryPoint(positions=[float(k), 0.0, 0.0])])
    elif kind == 'std_msgs/msg/Float64MultiArray':
        m = Float64MultiArray(data=[float(k), 0.0, 0.0])
        m.layout.dim = [MultiArrayDimension(label=answer_label(time.time_ns()), size=3,
                                            stride=3)]
    else:
        m = String(data=f'config {k}')
    data = serialize_message(m)
    if has_header(type(m)):                    # the stamp as raw bytes: any int32/uint32
        data = data[:4] + sec.to_bytes(4, 'little', signed=True) + \
            nsec.to_bytes(4, 'little') + data[12:]
    return data


expected = {}
k = 0
for topic in topics:
    check = Checker(TOPIC_TYPES[topic])
    good = message(topic, 0)
    junk = [good[:len(good) // 2], b'\x00\x01\x00\x00']
    while len(junk) < 3:
        b = b'\x00\x01\x00\x00' + bytes(rnd.getrandbits(8) for _ in range(rnd.randrange(8, 80)))
        try:
            check.check(b)
        except CdrError:
            junk.append(b)
    bad_stamps = {'invalid_stamp': [(-1, 0), (int(time.time()), 4294967295)],
                  'stamp_ahead': [(2**31 - 1, 0)], 'stamp_before_start': [(5, 0)]}
    counts = {'malformed': len(junk)}
    seq = []
    if has_header(message_class(TOPIC_TYPES[topic])):
        for reason, stamps in bad_stamps.items():
            counts[reason] = len(stamps)
            seq += [('stamp', s) for s in stamps]
    seq += [('junk', j) for j in junk]
    pubs[topic].publish(message(topic, k))
    k += 1
    for what, x in seq:
        time.sleep(0.05)
        pubs[topic].publish(message(topic, k, x) if what == 'stamp' else x)
        k += what == 'stamp'
        time.sleep(0.05)
        pubs[topic].publish(message(topic, k))      # a good one after each bad one
        k += 1
    expected[topic] = counts
time.sleep(0.5)
with open(cfg['done'], 'w') as fh:
    json.dump(expected, fh)
node.destroy_node()
rclpy.try_shutdown()
'''


def _index(topic: str, data: bytes) -> int:
    """The k a HOSTILE message carries (rclpy's deserialiser: Fast CDR's trailing padding
    after an empty sequence is more than rosbags accepts)."""
    from rclpy.serialization import deserialize_message

    from excavator_control.nodes.recorder import message_class
    m = deserialize_message(data, message_class(itf.TOPIC_TYPES[topic]))
    if hasattr(m, 'position'):
        return int(m.position[0])
    if hasattr(m, 'vector'):
        return int(m.vector.x)
    if hasattr(m, 'points'):
        return int(m.points[0].positions[0])
    if hasattr(m, 'layout'):
        return int(m.data[0])
    return int(m.data.split()[-1])


@pytest.mark.slow
@pytest.mark.dds
def test_recorder_survives_hostile_content(procs: Processes, tmp_path: Path) -> None:
    """Negative, invalid, far-future and 1970 stamps, truncated CDR and random bytes on every
    recorded topic: the recorder records on, counts each per topic and reason, writes no
    malformed message, and the bag's log times stay in its clock and monotonic per topic."""
    bag = tmp_path / 'bag'
    t_start = time.time_ns()
    rec = procs.start('recorder', [sys.executable, '-m', 'excavator_control.nodes.recorder',
                                   '--ros-args', '-p', f'output:={bag}'])
    script = tmp_path / 'hostile.py'
    script.write_text(HOSTILE)
    pub = procs.start('hostile', [sys.executable, str(script),
                                  json.dumps({'done': str(tmp_path / 'done')})])
    assert pub.wait(timeout=90) == 0, procs.log('hostile')
    t_end = time.time_ns()
    assert rec.poll() is None, procs.log('recorder')          # still running
    time.sleep(0.3)
    procs.signal(rec, signal.SIGINT)
    assert rec.wait(timeout=20) == 0, procs.log('recorder')
    log = procs.log('recorder')
    assert 'Traceback' not in log and 'Error' not in log, log[-3000:]
    expected = json.loads((tmp_path / 'done').read_text())
    done = _done(log)
    for topic, counts in expected.items():
        name = R(topic)                 # the recorder reports the names it records
        got = dict(done['issues'].get(name, {}))
        got.pop('backwards', None)      # a good message right after a clamped one may be
        assert got == counts, (topic, done['issues'])
        # every message taken; all but the malformed ones written
        assert done['written'][name] == done['taken'][name] - counts['malformed'], topic
    warnings = [x for x in log.splitlines() if 'message(s) with bad content' in x]
    assert 1 <= len(warnings) <= (t_end - t_start) / 1e9 + 2   # at most one line a second
    got = _read(bag)
    for topic, items in got.items():
        times = [t for t, _ in items]
        assert all(t_start - 10**9 <= t <= t_end + 10**9 for t in times), topic
        ks = [_index(topic.lstrip('/'), d) for _, d in sorted(items, key=lambda x: x[0])]
        assert ks == sorted(ks), topic          # log time order = the order they came in
        assert len(items) == done['written'][topic]
    with Reader(bag) as r:
        assert r.duration < 60 * 10**9          # no 68-year bag
        print(f'\nhostile content: {done["issues_total"]} counted, bag {r.duration / 1e9:.2f} s '
              f'long, {len(warnings)} log lines in {(t_end - t_start) / 1e9:.1f} s')


# -- the recorder in a lockstep loop: no state lost, whoever starts first ----------------------
@pytest.fixture
def loop_procs(tmp_path: Path) -> Iterator[rosfixtures.Processes]:
    ps = rosfixtures.Processes(tmp_path)
    try:
        yield ps
    finally:
        ps.stop_all()


def _wait_log(proc: rosfixtures.Proc, needle: str, timeout: float) -> str:
    t_end = time.monotonic() + timeout
    while needle not in proc.text():
        assert proc.returncode is None, proc.text()[-3000:]
        assert time.monotonic() < t_end, f'{proc.name}: no {needle!r}:\n{proc.text()[-3000:]}'
        time.sleep(0.05)
    return proc.text()


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(150)
@pytest.mark.parametrize('recorder', ['first', 'last'])
def test_lockstep_bag_equals_offline_whoever_starts_first(loop_procs: rosfixtures.Processes,
                                                          tmp_path: Path, recorder: str) -> None:
    """The recorder subscribes to every topic at once; started before the other nodes (as
    the launcher does) or after them (the plant then waits for it), the bag holds every state
    and answer from state 0 on, bit-identical to the offline run."""
    from excavator_control.analysis import load_run
    from excavator_control.sim.offline import simulate
    from excavator_control.core.params import load_preset
    cfg = load_preset('paper_smc', {'loop.duration': 1.0})
    config, extra = rosfixtures.write_params(tmp_path, cfg, recorders=('recorder',))
    rec = None
    if recorder == 'first':
        rec = loop_procs.node('recorder', cfg, config, extra)
        _wait_log(rec, f'recording {len(itf.RECORDED)} topics', 30)
    nodes = {n: loop_procs.node(n, cfg, config, extra) for n in ('planner', 'controller', 'plant')}
    if rec is None:
        time.sleep(3.0)                               # the loop is up and waits for us
        assert 'connected after' not in nodes['plant'].text()
        rec = loop_procs.node('recorder', cfg, config, extra)
    assert nodes['plant'].wait(90) == 0, nodes['plant'].text()[-3000:]
    n = round(cfg.loop.duration / cfg.loop.period) + 1
    t_end = time.monotonic() + 20
    while (_states_taken(rec) or 0) < n:
        assert time.monotonic() < t_end, rec.text()[-3000:]
        time.sleep(0.05)
    assert loop_procs.stop(rec) == 0, rec.text()[-3000:]
    done = _done(rec.text())
    assert done['issues'] == {} and done['progress'] == n
    run = load_run(tmp_path / 'bag')
    log, _ = simulate(cfg)
    np.testing.assert_array_equal(run.t_ns, log.t_ns)           # state 0 on, none missing
    np.testing.assert_array_equal(run.q, log.q)
    np.testing.assert_array_equal(run.tau, log.tau)
    assert run.tau_alignment == 'answer'
    assert done['taken'][R(itf.SOIL)] == n and done['answers'] == n


def _states_taken(proc: rosfixtures.Proc) -> int | None:
    """The last `recorder: states N` of its log."""
    from excavator_control.tools.launcher import recorder_states
    return recorder_states(proc.log)
