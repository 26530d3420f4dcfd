"""Any recording, any namespace.

* A bag as ``ros2 bag record -a`` writes it, built with rosbags: reception times as log times
  (commands after their states, streams interleaved), ``/rosout``, ``/parameter_events`` and
  ``/diagnostics`` too, several storage files (split by size, as ``--max-bag-size``), mcap and
  sqlite3, the loop under a namespace; with the latched ``controller/config`` or without any
  configuration. Analysed without one: what needs no model, the rest named as skipped; with
  ``--config FILE`` or the recorded topic: the full metrics, equal to the offline bag's.
* A bag of two loops: the analysis says so and takes the one ``--namespace`` names.
* The configuration and the plan travel with the loop: the controller's ``controller/config``
  again after a parameter change, the plant's ``plant/config``, the plan in effect on
  ``controller/joint_trajectory`` as activation placed it (realtime).
* Over DDS (processes, loopback, one ROS_DOMAIN_ID set explicitly): two ``excavator run
  --namespace`` lockstep loops at once, each bag bit-identical to ``excavator offline``
  written in its namespace; ``--against-sim`` on such a bag: every difference 0; on a realtime
  bag of the example bridge: a report with the overlay.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

import rosfixtures
from rosfixtures import node_env, wait_for

from excavator_control.messages import codec, rosmsg
from excavator_control.messages import bagio
from excavator_control.core import interfaces as itf
from excavator_control.analysis import BagError, load_run, metrics, metrics_for_bag
from excavator_control.tools.cli import main as cli_main
from excavator_control.messages.config_topics import controller_yaml, plant_yaml
from excavator_control.sim.offline import simulate, write_bag
from excavator_control.core.params import load_preset

ROOT = Path(__file__).resolve().parent.parent
EXCAVATOR = [sys.executable, '-m', 'excavator_control.tools.cli']
NS = itf.NS_PER_S
SUFFIX = {'mcap': '.mcap', 'sqlite3': '.db3'}


# -- a bag as ros2 bag record writes it ---------------------------------------------------------
def _streams(cfg, log, plan) -> list[tuple[str, int, bytes]]:
    """(relative topic, stamp, CDR) of every message the loop's nodes publish, in the order
    they publish them (offline.write_bag's messages)."""
    names = list(log.joints)
    t = log.t_ns
    per_step = [
        (itf.JOINT_STATES, codec.encode_joint_states(t, names, log.q, log.qd, log.effort)),
        (itf.SOIL, codec.encode_vector3_stamped(t, log.soil)),
        (itf.COMMANDS, codec.encode_answers(t, log.tau)),
        (itf.REFERENCE, codec.encode_joint_states(t, names, log.q_ref, log.qd_ref, log.qdd_ref)),
        (itf.SLIDING, codec.encode_joint_states(t, names, log.s, log.integral, log.switching)),
        (itf.GAINS, codec.encode_joint_states(t, names, log.ks, None, log.tau_m)),
    ]
    traj = bytes(bagio.TYPESTORE.serialize_cdr(rosmsg.joint_trajectory(plan.trajectory),
                                               itf.TOPIC_TYPES[itf.TRAJECTORY]))
    out = [(itf.TRAJECTORY, 0, traj), (itf.CONTROLLER_TRAJECTORY, 0, traj)]
    for i, ti in enumerate(t.tolist()):
        out += [(topic, ti, msgs[i]) for topic, msgs in per_step]
    return out


#: what ros2 bag record -a takes besides the loop's topics (absolute: no node's namespace)
OTHER = {'/rosout': 'rcl_interfaces/msg/Log',
         '/parameter_events': 'rcl_interfaces/msg/ParameterEvent',
         '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}


def ros2_bag_record(path: Path, cfg, log, plan, *, storage: str = 'mcap',
                    namespace: str = '/excavator1', config: str = 'controller',
                    files: int = 3, seed: int = 5) -> Path:
    """``ros2 bag record -a`` of a loop in ``namespace``: every message logged at its
    reception time (the wall clock: 1.797e9 s on, the loop at 2.5 × real time, each
    message 20-400 us after its state, the controller's a little later), ``/rosout``,
    ``/parameter_events``, ``/diagnostics``; the latched configuration as the nodes publish
    it (``config``: 'controller' = controller/config only, as on a machine; 'both' with
    plant/config; 'none'), each at the recording's start; written by rosbags as ``files``
    storage files of equal message counts (``ros2 bag record --max-bag-size``: split
    anywhere, not at a time), listed in one metadata.yaml."""
    rng = np.random.default_rng(seed)
    T = bagio.TYPESTORE.types
    t0 = 1_797_000_000 * NS + 123_456_789
    msgs: list[tuple[str, int, bytes]] = []
    latched = [(t, d) for t, s, d in _streams(cfg, log, plan) if s == 0 and t in itf.LATCHED]
    if config in ('controller', 'both'):
        latched.append((itf.CONTROLLER_CONFIG, bytes(bagio.TYPESTORE.serialize_cdr(
            rosmsg.string(controller_yaml(cfg)), 'std_msgs/msg/String'))))
    if config == 'both':
        latched.append((itf.PLANT_CONFIG, bytes(bagio.TYPESTORE.serialize_cdr(
            rosmsg.string(plant_yaml(cfg.plant)), 'std_msgs/msg/String'))))
    for k, (topic, data) in enumerate(latched):     # latched: taken as the recording starts
        msgs.append((itf.resolve(topic, namespace), t0 + 1000 * k, data))
    controller = {itf.COMMANDS, itf.REFERENCE, itf.SLIDING, itf.GAINS}
    for topic, stamp, data in _streams(cfg, log, plan):
        if stamp == 0 and topic in itf.LATCHED:
            continue
        late = int(rng.integers(20_000, 400_000)) + (150_000 if topic in controller else 0)
        msgs.append((itf.resolve(topic, namespace), t0 + 5_000_000 + int(stamp / 2.5) + late,
                     data))
    for k in range(5):                              # the rest of the graph
        at = t0 + k * 200_000_000
        line = T['rcl_interfaces/msg/Log'](
            stamp=T['builtin_interfaces/msg/Time'](sec=at // NS, nanosec=at % NS), level=20,
            name='excavator1.controller', msg=f'line {k}', file='x.py', function='f', line=k)
        msgs.append(('/rosout', at, bytes(bagio.TYPESTORE.serialize_cdr(
            line, 'rcl_interfaces/msg/Log'))))
        msgs.append(('/diagnostics', at + 7, bytes(bagio.TYPESTORE.serialize_cdr(
            T['diagnostic_msgs/msg/DiagnosticArray'](header=rosmsg.header(at), status=[]),
            'diagnostic_msgs/msg/DiagnosticArray'))))
    msgs.append(('/parameter_events', t0 + 3, bytes(bagio.TYPESTORE.serialize_cdr(
        T['rcl_interfaces/msg/ParameterEvent'](
            stamp=T['builtin_interfaces/msg/Time'](sec=1, nanosec=0), node='/excavator1/plant',
            new_parameters=[], changed_parameters=[], deleted_parameters=[]),
        'rcl_interfaces/msg/ParameterEvent'))))
    msgs.sort(key=lambda m: m[1])                   # the order they were received
    types = {itf.resolve(t, namespace): m for t, m in itf.TOPIC_TYPES.items()}
    types.update(OTHER)
    used = {m[0] for m in msgs}
    types = {t: m for t, m in types.items() if t in used}
    path.mkdir(parents=True)
    infos, rel = [], []
    for i, chunk in enumerate(np.array_split(np.arange(len(msgs)), files)):
        split = path.parent / f'{path.name}.split{i}'
        with bagio.BagWriter(split, storage, topics=types) as w:
            for j in chunk.tolist():
                topic, t, data = msgs[j]
                w.write_raw(topic, t, data)
        name = f'{path.name}_{i}{SUFFIX[storage]}'
        (split / f'{split.name}{SUFFIX[storage]}').rename(path / name)
        infos.append(yaml.safe_load((split / 'metadata.yaml').read_text())
                     ['rosbag2_bagfile_information'])
        rel.append(name)
        shutil.rmtree(split)
    first = infos[0]
    counts: dict[str, int] = {}
    for info in infos:
        for tm in info['topics_with_message_count']:
            counts[tm['topic_metadata']['name']] = counts.get(tm['topic_metadata']['name'], 0) \
                + tm['message_count']
    start = min(i['starting_time']['nanoseconds_since_epoch'] for i in infos)
    end = max(i['starting_time']['nanoseconds_since_epoch'] + i['duration']['nanoseconds']
              for i in infos)
    meta = {'rosbag2_bagfile_information': {
        'version': 9, 'storage_identifier': storage, 'relative_file_paths': rel,
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(counts.values()),
        'topics_with_message_count': [
            {'topic_metadata': tm['topic_metadata'], 'message_count': counts[
                tm['topic_metadata']['name']]} for tm in first['topics_with_message_count']],
        'compression_format': '', 'compression_mode': '',
        'files': [{'path': n, 'starting_time': info['starting_time'],
                   'duration': info['duration'], 'message_count': info['message_count']}
                  for n, info in zip(rel, infos)],
        'custom_data': None, 'ros_distro': 'jazzy'}}
    (path / 'metadata.yaml').write_text(yaml.safe_dump(meta, sort_keys=False))
    return path


@pytest.fixture(scope='module')
def offline_run():
    cfg = load_preset('paper_asmc', {'loop.duration': 1.5})
    log, plan = simulate(cfg)
    return cfg, log, plan


MODEL_KEYS = ('E_rms_Nm', 'switching_E_corr', 'switching_E_rms_diff_Nm')


@pytest.mark.slow
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_ros2_bag_record_without_configuration_reports_what_needs_no_model(
        offline_run, tmp_path: Path, storage: str, capsys: pytest.CaptureFixture[str]) -> None:
    """A bag with no configuration at all (neither controller/config nor run/config) and
    none given: the tracking errors, torques, chattering, Ks and the states are the offline
    run's; E and the tip are skipped, each named with the reason (JSON, table, report)."""
    cfg, log, plan = offline_run
    bag = ros2_bag_record(tmp_path / 'rec', cfg, log, plan, storage=storage, config='none')
    ref = tmp_path / 'offline'
    write_bag(ref, cfg, log, plan)
    full = metrics_for_bag(ref)
    run = load_run(bag)
    assert not run.has_config and run.namespace == '/excavator1'
    assert run.joints == tuple(cfg.controller.joints)          # from controller/reference
    assert run.tau_alignment == 'answer'                       # paired by the answer label
    np.testing.assert_array_equal(run.tau, log.tau)            # despite reception log times
    np.testing.assert_array_equal(run.q, log.q)
    m = metrics(run)
    assert m['config_source'] is None and m['E_source'] is None and m['law'] is None
    for j in run.joints:
        for key in ('rms_error_rad', 'max_error_rad', 'rms_error_settled_rad', 'torque_peak_Nm',
                    'torque_tv_rate_Nm_per_s', 'torque_power_above_20hz', 'ks_final_Nm'):
            assert m['per_joint'][j][key] == full['per_joint'][j][key], (j, key)
        assert all(m['per_joint'][j][k] is None for k in MODEL_KEYS)
    assert all(v is None for v in m['tip'].values())
    skipped = {k for s in m['skipped'] for k in s['metrics']}
    assert set(MODEL_KEYS) <= skipped and 'tip.max_error_cm' in skipped
    assert all('no configuration' in s['reason'] for s in m['skipped'])
    assert m['states']['analysed'] == len(log.t_ns) and m['states']['missing'] == 0
    assert m['states']['plan_start_source'] == 'trajectory'
    assert m['states']['period_s'] == cfg.loop.period
    # the CLI says it: the table and the report
    assert cli_main(['analyze', str(bag)]) == 0
    text = capsys.readouterr().out
    assert 'skipped (rec): E_rms_Nm, switching_E_corr, switching_E_rms_diff_Nm: no ' \
        'configuration' in text
    assert 'namespace /excavator1, configuration from nowhere' in text
    if storage == 'mcap':
        # the report (its figures take most of this test's time) is made of the Run, which
        # is the same for both storages (asserted above): written once
        assert cli_main(['analyze', str(bag), '--out', str(tmp_path / 'rep')]) == 0
        md = (tmp_path / 'rep' / 'report.md').read_text()
        assert 'skipped tip.max_error_cm' in md and 'E skipped' not in md.split('## Figures')[0]
        assert (tmp_path / 'rep' / 'fig12_E_boom.png').exists()
    # --against-sim needs a configuration: a clear error
    assert cli_main(['analyze', str(bag), '--against-sim']) == 2
    assert '--against-sim needs the run\'s configuration' in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_ros2_bag_record_with_config_file_or_topic_gives_the_full_report(
        offline_run, tmp_path: Path, storage: str, capsys: pytest.CaptureFixture[str]) -> None:
    """The same bag with ``--config FILE`` (the run's config.yaml), and a bag with the
    latched controller/config and plant/config: every metric of the offline bag, E from the
    recorded soil force."""
    cfg, log, plan = offline_run
    ref = tmp_path / 'offline'
    write_bag(ref, cfg, log, plan)
    full = metrics_for_bag(ref)
    config = tmp_path / 'config.yaml'
    config.write_text(cfg.to_ros_yaml())
    bare = ros2_bag_record(tmp_path / 'bare', cfg, log, plan, storage=storage, config='none')
    topics = ros2_bag_record(tmp_path / 'topics', cfg, log, plan, storage=storage,
                             config='both')
    for bag, extra, source in ((bare, ['--config', str(config)], f'file {config}'),
                               (topics, [], '/excavator1/controller/config')):
        assert cli_main(['analyze', str(bag), '--json', *extra]) == 0
        m = json.loads(capsys.readouterr().out)
        assert m['config_source'] == source and m['skipped'] == []
        assert m['per_joint'] == full['per_joint'], bag
        assert m['tip'] == full['tip'] and m['states']['missing'] == 0
        assert m['E_source'] == 'recorded soil force' and m['namespace'] == '/excavator1'
    # the file wins over a recorded configuration, and says so
    run = load_run(topics, config=config)
    assert run.config_source == f'file {config}'
    assert any('/excavator1/controller/config is not used' in n for n in run.notes)
    # the controller's topic alone (a machine: no plant/config): the plant is the configured
    # machine, said in the notes and E's note
    machine = ros2_bag_record(tmp_path / 'machine', cfg, log, plan, storage=storage,
                              config='controller')
    m = metrics_for_bag(machine)
    assert m['plant_source'] is None and 'no plant section' in m['E_note']
    assert any('plant/config not recorded' in n for n in m['notes'])
    assert cli_main(['analyze', str(bare), '--config', str(tmp_path / 'nope.yaml')]) == 2
    assert 'no such file' in capsys.readouterr().err


@pytest.mark.slow
def test_a_bag_of_two_loops_needs_a_namespace(offline_run, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """Two loops in one bag (two namespaces): the analysis names both and takes the one
    --namespace names; a namespace without a loop is named with what the bag has."""
    from rosbags.highlevel import AnyReader
    cfg, log, plan = offline_run
    other = cfg.with_overrides({'controller.kp': [50.0, 50.0, 50.0]})
    log2, plan2 = simulate(other)
    parts = []
    for ns, c, lg, pl in (('/a', cfg, log, plan), ('/b/c', other, log2, plan2)):
        write_bag(tmp_path / ns.strip('/').replace('/', '_'), c, lg, pl, namespace=ns)
        parts.append(tmp_path / ns.strip('/').replace('/', '_'))
    both = tmp_path / 'both'
    types = {itf.resolve(t, ns): m for ns in ('/a', '/b/c') for t, m in itf.TOPIC_TYPES.items()}
    with bagio.BagWriter(both, topics=types) as w:
        for part in parts:
            with AnyReader([part]) as r:
                for conn, t, data in r.messages():
                    w.write_raw(conn.topic, t, bytes(data))
    with pytest.raises(BagError, match=r"holds 2 loops, in \['/a', '/b/c'\].*--namespace"):
        load_run(both)
    a, b = load_run(both, namespace='a'), load_run(both, namespace='/b/c')
    np.testing.assert_array_equal(a.tau, log.tau)
    np.testing.assert_array_equal(b.tau, log2.tau)
    assert b.cfg.controller.kp == (50.0, 50.0, 50.0) and b.namespace == '/b/c'
    with pytest.raises(BagError, match=r'topic /x/joint_states is missing.*loops in the bag: '
                                       r"\['/a', '/b/c'\]"):
        load_run(both, namespace='x')
    assert cli_main(['analyze', str(both), '--namespace', 'b/c', '--json']) == 0
    assert json.loads(capsys.readouterr().out)['namespace'] == '/b/c'


def test_older_bags_with_run_config_still_analyse(offline_run, tmp_path: Path) -> None:
    """A bag of an older recorder (/run/config, the whole run's YAML): the same metrics."""
    cfg, log, plan = offline_run
    new = tmp_path / 'new'
    write_bag(new, cfg, log, plan)
    old = tmp_path / 'old'
    from rosbags.highlevel import AnyReader
    with AnyReader([new]) as r, bagio.BagWriter(
            old, topics={**itf.TOPIC_TYPES, **itf.LEGACY_TYPES}) as w:
        w.write(itf.RUN_CONFIG, 0, rosmsg.string(cfg.to_ros_yaml()))
        for conn, t, data in r.messages():
            if conn.topic not in ('/controller/config', '/plant/config'):
                w.write_raw(conn.topic, t, bytes(data))
    run = load_run(old)
    assert run.config_source.startswith('run/config') and run.cfg == cfg
    assert metrics(run)['per_joint'] == metrics_for_bag(new)['per_joint']


# -- the configuration and the plan travel with the loop (nodes in process) ----------------------
@pytest.fixture
def context():
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


class Listener:
    """A node of the test that takes the latched topics, spun with the nodes under test."""

    def __init__(self, context: Any, nodes: list, topics: dict[str, Any]) -> None:
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from excavator_control.nodes.common import reliable_qos
        self.node = Node('listener', context=context)
        self.got: dict[str, list] = {t: [] for t in topics}
        for t, cls in topics.items():
            self.node.create_subscription(cls, t, self.got[t].append, reliable_qos(10, True))
        self.ex = SingleThreadedExecutor(context=context)
        for n in [self.node, *nodes]:
            self.ex.add_node(n)

    def until(self, cond, timeout: float = 10.0) -> None:
        t_end = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < t_end, {t: len(v) for t, v in self.got.items()}
            self.ex.spin_once(timeout_sec=0.02)


@pytest.mark.dds
def test_controller_config_and_plan_in_effect_travel_with_the_loop(context) -> None:
    """A controller in a namespace publishes its parameters on <ns>/controller/config (again,
    with the new value, after a change), and, in realtime, the plan on
    <ns>/controller/joint_trajectory only once activation placed it: a plan stamped 0 starts
    at the first state."""
    from rclpy.parameter import Parameter
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from excavator_control.messages.config_topics import config_from_texts
    from excavator_control.core.controller import build_plan
    from excavator_control.messages.codec import encode_trajectory, encoder
    from excavator_control.nodes.controller import ControllerNode
    cfg = load_preset('improved_asmc', {'loop.mode': 'realtime', 'loop.period': 0.002})
    over = [Parameter(f'loop.{k}', value=v) for k, v in cfg.loop.to_dict().items()]
    over += [Parameter(k, value=v) for k, v in cfg.controller.to_dict().items()]
    node = ControllerNode('controller', namespace='/ex9', context=context,
                          parameter_overrides=over)
    lis = Listener(context, [node], {'/ex9/controller/config': String,
                                     '/ex9/controller/joint_trajectory': JointTrajectory})
    try:
        conf = lis.got['/ex9/controller/config']
        plans = lis.got['/ex9/controller/joint_trajectory']
        lis.until(lambda: conf)
        got, given = config_from_texts({'c': conf[-1].data})
        assert 'plant' not in given
        assert (got.loop, got.controller, got.machine) == (cfg.loop, cfg.controller, cfg.machine)
        plan = build_plan(cfg).trajectory                     # stamped 0
        node._on_trajectory(encode_trajectory(plan))
        for _ in range(20):
            lis.ex.spin_once(timeout_sec=0.01)
        assert plans == [] and node.plans_published == 0      # not placed before activation
        t_a = 1_797_000_000 * NS
        enc = encoder('joint_state', tuple(cfg.controller.joints), (3, 3, 3))
        for k in range(3):
            node._on_state(enc.encode(t_a + k * 2_000_000, (0.1, -0.6, -1.2), (0.0,) * 3,
                                      (0.0,) * 3))
        lis.until(lambda: plans)
        assert node.answered == 3 and node.plans_published == 1
        (msg,) = plans
        assert msg.header.stamp.sec * NS + msg.header.stamp.nanosec == t_a   # placed there
        assert len(msg.points) == len(plan.times_ns)
        res = node.set_parameters([Parameter('kp', value=[50.0, 60.0, 70.0])])[0]
        assert res.successful, res.reason
        lis.until(lambda: len(conf) >= 2)
        assert config_from_texts({'c': conf[-1].data})[0].controller.kp == (50.0, 60.0, 70.0)
        assert node.configs_published == 2
    finally:
        lis.node.destroy_node()
        node.destroy_node()


@pytest.mark.dds
def test_plant_publishes_its_plant_section(context) -> None:
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from excavator_control.messages.config_topics import config_from_texts
    from excavator_plant.node import PlantNode
    node = PlantNode('plant', namespace='/ex9', context=context,
                     parameter_overrides=[Parameter('soil_scale', value=0.5)])
    lis = Listener(context, [node], {'/ex9/plant/config': String})
    try:
        got = lis.got['/ex9/plant/config']
        lis.until(lambda: got)
        cfg, given = config_from_texts({'p': got[-1].data})
        assert given == ('plant',) and cfg.plant.soil_scale == 0.5
        assert node.set_parameters([Parameter('soil_scale', value=0.7)])[0].successful
        lis.until(lambda: len(got) >= 2)
        assert config_from_texts({'p': got[-1].data})[0].plant.soil_scale == 0.7
    finally:
        lis.node.destroy_node()
        node.destroy_node()


# -- over DDS: two loops in two namespaces on one domain ----------------------------------------
def _decoded(topic: str, data: bytes) -> Any:
    """A message as plain values (rosbags; rclpy's stray trailing bytes tolerated)."""
    rel = itf.split_namespace(topic, itf.RECORDED)[1]
    msg = rosmsg.deserialize(data, itf.TOPIC_TYPES[rel])

    def plain(x: Any) -> Any:
        if dataclasses.is_dataclass(x):
            return {f.name: plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, np.ndarray):
            return x.tolist()
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        return x
    return plain(msg)


def _messages(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    from rosbags.highlevel import AnyReader
    out: dict[str, list[tuple[int, bytes]]] = {}
    with AnyReader([bag], default_typestore=bagio.TYPESTORE) as r:
        for conn, t, data in r.messages():
            out.setdefault(conn.topic, []).append((t, bytes(data)))
    return out


def _run(args: list[str], tmp: Path, env: dict[str, str]) -> subprocess.Popen:
    log = open(tmp / f'{args[args.index("--out") + 1].split("/")[-1]}.log', 'w')
    return subprocess.Popen(EXCAVATOR + args, env=env, stdout=log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)


def _reap(p: subprocess.Popen, out: Path) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(5)
    rosfixtures.kill_pid_file(out / 'logs' / 'pids.json')


LOOPS = {'/excavator1': 'paper_smc', '/excavator2': 'paper_asmc'}


@pytest.fixture(scope='module')
def two_loops(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Any]]:
    """``excavator run --namespace`` twice at once, both on this test run's ROS_DOMAIN_ID
    (set explicitly in both environments), lockstep, recorded."""
    tmp = tmp_path_factory.mktemp('loops')
    env = node_env(tmp)
    env['ROS_DOMAIN_ID'] = str(rosfixtures.DOMAIN_ID)
    runs, cfgs = {}, {}
    for ns, preset in LOOPS.items():
        out = tmp / ns.strip('/')
        cfgs[ns] = load_preset(preset, {'loop.duration': 1.5})
        runs[ns] = (_run(['run', '--preset', preset, '--namespace', ns, '--no-progress',
                          '--out', str(out), '--set', 'loop.duration=1.5'], tmp, env), out)
    try:
        for ns, (p, out) in runs.items():
            try:
                rc = p.wait(150)
            except subprocess.TimeoutExpired:
                rc = None
            log = (tmp / f'{out.name}.log').read_text()
            assert rc == 0, f'{ns}: exit {rc}\n{log[-3000:]}'
    finally:
        for p, out in runs.values():
            _reap(p, out)
    return {ns: (out, cfgs[ns]) for ns, (_, out) in runs.items()}


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(300)
def test_two_namespaced_lockstep_loops_on_one_domain_each_equal_offline(
        two_loops, tmp_path: Path) -> None:
    """Each bag holds its loop's topics under its namespace only, every message equal to
    `excavator offline`'s written in that namespace, the log times the recorder gives (per
    step: the stamps; the unstamped configuration: the clock or the latest stamp taken): the
    two loops never crossed (no foreign command, no clock of the other loop)."""
    from excavator_control.tools.launcher import bag_states
    for ns, (out, cfg) in two_loops.items():
        s = json.loads((out / 'summary.json').read_text())
        assert s['namespace'] == ns and s['ros_domain_id'] == str(rosfixtures.DOMAIN_ID)
        assert s['recording']['complete'] and s['controller']['rejected_total'] == 0, s
        assert s['plant']['rejected_total'] == 0 and s['plant']['ignored'] == 0, s['plant']
        assert bag_states(out / 'bag', ns) == 1501
        got = _messages(out / 'bag')
        log, plan = simulate(cfg)
        ref_bag = tmp_path / ns.strip('/')
        write_bag(ref_bag, cfg, log, plan, namespace=ns)
        ref = _messages(ref_bag)
        assert set(got) == set(ref) and all(t.startswith(ns + '/') for t in got), sorted(got)
        holds = 0
        for topic, want in ref.items():
            have = got[topic]
            if topic == itf.resolve(itf.COMMANDS, ns):
                # HOLD output answers no state: a lockstep controller publishes it when the
                # plant stalls (it waits for a recorder on a loaded host); it moves nothing
                holds = sum(codec.is_hold_output(d) for _, d in have)
                assert holds == s['controller']['hold_output_published'], s['controller']
                have = [(t, d) for t, d in have if not codec.is_hold_output(d)]
            assert len(have) == len(want), (topic, len(have), len(want))
            assert [_decoded(topic, d) for _, d in have] == \
                [_decoded(topic, d) for _, d in want], topic
            rel = itf.split_namespace(topic)[1]
            if rel in (itf.CONTROLLER_CONFIG, itf.PLANT_CONFIG):    # unstamped, latched
                stamps = {0} | {t for t, _ in got[itf.resolve(itf.JOINT_STATES, ns)]}
                assert all(t in stamps for t, _ in have), (topic, [t for t, _ in have])
            else:
                assert [t for t, _ in have] == [t for t, _ in want], topic
        run = load_run(out / 'bag')
        assert run.namespace == ns and run.config_source == f'{ns}/controller/config'
        assert dataclasses.replace(run.cfg, preset=cfg.preset) == cfg
        np.testing.assert_array_equal(run.tau, log.tau)
        print(f'\n{ns} ({cfg.preset}): {sum(len(v) for v in got.values())} messages on '
              f'{len(got)} topics, each equal to the offline run\'s (and {holds} HOLD outputs: '
              f'{s["controller"]["holds"]} lockstep watchdog HOLDs while the plant waited, '
              f'{s["timing"]["recorder_waits"]} times for its recorder); '
              f'{s["timing"]["steps_per_s"]:.0f} steps/s')


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(300)
def test_against_sim_on_a_lockstep_bag_is_identical(
        two_loops, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, cfg = two_loops['/excavator2']
    rep = tmp_path / 'rep'
    assert cli_main(['analyze', str(out / 'bag'), '--against-sim', '--out', str(rep),
                     '--json']) == 0
    m = json.loads(capsys.readouterr().out)
    a = m['against_sim']
    assert a['identical'] and a['states_compared'] == 1501 and a['states_interpolated'] == 0
    assert a['simulation']['initial_position'] == list(cfg.plant.initial_position)
    values = [v for j in a['per_joint'].values() for k, v in j.items() if '_diff_' in k]
    assert len(values) == 24 and all(v == 0.0 for v in values)
    assert a['tip'] == {'max_diff_cm': 0.0, 'rms_diff_cm': 0.0}
    md = (rep / 'report.md').read_text()
    assert '## Against the simulation' in md and 'identical (every difference 0)' in md
    assert (rep / 'against_sim.png').stat().st_size > 10_000
    assert (rep / 'against_sim_tip.png').stat().st_size > 10_000


# -- over DDS: a realtime run on the example bridge against its simulation ---------------------
@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(240)
def test_against_sim_on_a_realtime_bridge_bag_overlays_the_two(
        procs, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The example bridge (wall clock, its own dynamics, no plant node) in realtime at 2 ms,
    recorded by our recorder on the wall clock: --against-sim simulates from the first
    recorded state, as a realtime controller starts (the plan stamped 0 placed at
    activation, the recorded plan in effect), and the report overlays the two."""
    from rosfixtures import PYTHON, write_params
    from excavator_control.tools.launcher import recorder_states
    cfg = load_preset('improved_asmc', {'loop.mode': 'realtime', 'loop.period': 0.002,
                                        'soil.form': 'none', 'loop.duration': 30.0})
    config, extra = write_params(tmp_path, cfg, recorders=('recorder',))
    bridge = procs.start('bridge', [PYTHON, str(ROOT / 'examples' / 'minimal_bridge.py')])
    rec = procs.start('recorder', [PYTHON, '-m', 'excavator_control.nodes.recorder',
                                   '--ros-args', '-p', f'output:={tmp_path / "bag"}'])
    procs.node('planner', cfg, config, extra)
    ctrl = procs.node('controller', cfg, config, extra)

    def recorded() -> bool:
        for p in (bridge, rec, ctrl):
            assert p.returncode is None, p.text()[-3000:]
        # 5 s of states: the realtime controller starts 1 s after it is ready (it looks for
        # other commanders on the graph first), and the analysis takes the answered states
        return (recorder_states(rec.log) or 0) >= 2500
    wait_for(recorded, 90.0, 'the recorder to take 2500 states', poll=0.1)
    assert procs.stop(ctrl) == 0, ctrl.text()[-3000:]
    assert procs.stop(rec, timeout=20.0) == 0, rec.text()[-3000:]
    rep = tmp_path / 'rep'
    assert cli_main(['analyze', str(tmp_path / 'bag'), '--against-sim', '--json', '--out',
                     str(rep)]) == 0
    m = json.loads(capsys.readouterr().out)
    a = m['against_sim']
    print(f'\nrealtime bridge against its simulation: {json.dumps(a)[:1500]}')
    assert m['E_source'] == 'model estimate' and m['plant_source'] is None
    assert m['states']['plan_start_source'] == 'trajectory'
    assert m['states']['plan_topic'] == '/controller/joint_trajectory'
    assert a['simulation']['activate'] and not a['identical']
    assert a['states_compared'] >= 0.9 * m['n_states']
    for j, v in a['per_joint'].items():
        assert all(x is not None and math.isfinite(x) for x in v.values()), (j, v)
    md = (rep / 'report.md').read_text()
    assert '## Against the simulation' in md and 'started as a realtime controller' in md
    for name in ('against_sim.png', 'against_sim_tip.png'):
        assert f'({name})' in md and (rep / name).stat().st_size > 10_000
    # the longest stretch without a recorded state: a host that stops the example bridge
    # itself runs its arm blind on the torque it held (no controller can act); the arm held
    # against gravity drifts by far less than the margin in the fraction of a second a loaded
    # host takes, a wrong plan, time base or arm by more
    gap_ms = max(((r['missing'] + 1) * cfg.loop.period * 1e3
                  for r in m['states']['gaps']['ranges']), default=0.0)
    print(f'longest stretch without a recorded state: {gap_ms:.0f} ms')
    assert m['n_states'] >= 1500
    for j, v in a['per_joint'].items():
        assert v['position_max_diff_rad'] < 0.2, (j, v, gap_ms)   # the same arm and plan
