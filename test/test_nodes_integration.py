"""Nodes over real DDS (separate processes, no mocks) and their ROS parameter interface.

The lockstep runs must reproduce :func:`excavator_control.sim.offline.simulate` exactly
(the states on /joint_states and the commands, bit for bit; the contract asks for
<= 1e-9 rad). Each test gets its own processes, reaped by the ``procs`` fixture even
on failure; the test run has its own ROS_DOMAIN_ID on loopback (see rosfixtures).
"""
from __future__ import annotations

import dataclasses
import math
import struct
import time

import numpy as np
import pytest

from rosfixtures import joint_states

from excavator_control.messages import codec
from excavator_control.core import interfaces as itf
from excavator_control.core.controller import n_steps
from excavator_control.sim.offline import simulate
from excavator_control.core.params import (JOINTS, SECTIONS, ControllerParams, LoopParams,
                                           load_preset)

pytestmark = pytest.mark.timeout(150)


# -- helpers -------------------------------------------------------------------------------------
def _msg_types():
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    return JointState, Float64MultiArray, DiagnosticArray


def _commands(raw: list[bytes]) -> np.ndarray:
    """The commands answering states (the controller's HOLD output, which answers none and
    the lockstep plant ignores, is left out)."""
    from excavator_control.messages.codec import decode_float64_array
    try:
        from excavator_control.messages.codec import is_hold_output
    except ImportError:
        def is_hold_output(data: bytes) -> bool:
            return False
    return np.array([decode_float64_array(d) for d in raw if not is_hold_output(d)],
                    dtype=float)


def _clean_states(raw: list[bytes]) -> list[tuple]:
    """The plant's states: well-formed, joint names of the plant, first copy of each stamp."""
    out, seen = [], set()
    for t, names, p, v, e in joint_states(raw):
        if list(names) != list(JOINTS) or len(p) != 3 or len(v) != 3 or \
                not all(math.isfinite(x) for x in p + v) or t in seen:
            continue
        seen.add(t)
        out.append((t, names, p, v, e))
    return out


def _assert_matches_offline(cfg, states: list[tuple], commands: np.ndarray) -> None:
    log, _ = simulate(cfg)
    n = n_steps(cfg) + 1
    assert len(states) == n, f'{len(states)} states recorded, expected {n}'
    t = np.array([s[0] for s in states], dtype=np.int64)
    np.testing.assert_array_equal(t, log.t_ns)
    q = np.array([s[2] for s in states])
    qd = np.array([s[3] for s in states])
    eff = np.array([s[4] for s in states])
    assert np.max(np.abs(q - log.q)) <= 1e-9
    assert np.max(np.abs(qd - log.qd)) <= 1e-9
    # in fact bit-identical: the same core calls in the same order
    np.testing.assert_array_equal(q, log.q)
    np.testing.assert_array_equal(qd, log.qd)
    np.testing.assert_array_equal(eff, log.effort)
    assert commands.shape == log.tau.shape
    np.testing.assert_array_equal(commands, log.tau)


def _diag_names(diags: list) -> set[str]:
    return {st.name for arr in diags for st in arr.status}


def _run_lockstep(cfg, procs, collector, order=('planner', 'controller', 'plant'),
                  delays=None, timeout=100.0):
    JointState, Float64MultiArray, DiagnosticArray = _msg_types()
    js = collector.record(itf.JOINT_STATES, JointState)
    cmd = collector.record(itf.COMMANDS, Float64MultiArray)
    diags = collector.record_typed(itf.DIAGNOSTICS, DiagnosticArray)
    collector.start()
    t0 = time.perf_counter()
    nodes = procs.loop(cfg, order=order, delays=delays)
    rc = nodes['plant'].wait(timeout)
    wall = time.perf_counter() - t0
    assert rc == 0, nodes['plant'].text()[-3000:]
    done = nodes['plant'].json_line('plant: done ')
    n = n_steps(cfg) + 1
    collector.wait_until(lambda: len(js) >= n and len(cmd) >= n, 10.0, 'all states')
    print(f'\n{cfg.preset} lockstep: {done["steps_per_s"]:.0f} steps/s, '
          f'{wall:.2f} s wall incl. start-up')
    return nodes, done, js, cmd, diags


# -- fast: parameter declarations (in process) ------------------------------------------------
def test_event_log_keeps_first_and_last() -> None:
    from excavator_control.nodes.common import EventLog
    log = EventLog(head=3, tail=2)
    assert log.items() == [] and log.last() == {} and log.omitted == 0
    for i in range(10):
        log.append({'n': i})
    assert [e['n'] for e in log.items()] == [0, 1, 2, 8, 9]
    assert log.last() == {'n': 9} and log.omitted == 5 and log.count == 10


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


@pytest.mark.dds
def test_parameters_declared_from_dataclasses(context):
    from rcl_interfaces.msg import ParameterType
    from excavator_control.nodes.controller import ControllerNode
    from excavator_control.nodes.ros_params import NODE_SECTIONS
    node = ControllerNode('controller_decl', context=context)
    try:
        own = 'controller'
        for key in NODE_SECTIONS['controller']:
            prefix = '' if key == own else f'{key}.'
            klass = SECTIONS[key]
            defaults = klass()
            for f in dataclasses.fields(klass):
                name = prefix + f.name
                d = node.describe_parameter(name)
                v = node.get_parameter(name).value
                want = getattr(defaults, f.name)
                assert (tuple(v) if isinstance(want, tuple) else v) == want, name
                assert d.read_only == bool(f.metadata['read_only']), name
                assert f.metadata['doc'] in d.description, name
                if f.metadata['unit']:
                    assert f'[{f.metadata["unit"]}]' in d.description, name
                if d.type == ParameterType.PARAMETER_DOUBLE and f.metadata['lo'] is not None:
                    assert d.floating_point_range[0].from_value == f.metadata['lo'], name
                if d.type == ParameterType.PARAMETER_INTEGER and f.metadata['hi'] is not None:
                    assert d.integer_range[0].to_value == f.metadata['hi'], name
        assert node.describe_parameter('loop.period').read_only
        assert node.describe_parameter('joints').read_only
        assert not node.describe_parameter('kp').read_only
    finally:
        node.destroy_node()


@pytest.mark.dds
def test_runtime_gain_change_keeps_state(context):
    from rclpy.parameter import Parameter
    from excavator_control.core.controller import build_plan
    from excavator_control.nodes.controller import ControllerNode
    cfg = load_preset('paper_asmc')
    overrides = [Parameter(k, value=v) for k, v in cfg.controller.to_dict().items()]
    node = ControllerNode('controller_gains', context=context, parameter_overrides=overrides)
    try:
        core = node.core
        core.set_trajectory(build_plan(cfg).trajectory)
        for k in range(50):
            core.step(k * 1_000_000, (0.1, -0.6, -1.2), (0.0, 0.0, 0.0))
        integral, ks = list(core.law.state.integral), list(core.law.state.ks)
        assert any(ks)
        res = node.set_parameters([Parameter('kp', value=[50, 60, 70])])[0]   # ints: converted
        assert res.successful, res.reason
        assert node.core is not core and node.core.law.params.kp == (50.0, 60.0, 70.0)
        assert node.core.law.state.integral == integral and node.core.law.state.ks == ks
        assert node.core.sampler is core.sampler and node.core.last_ns == 49_000_000
        # all or none: one bad value refuses the whole request
        res = node.set_parameters_atomically([Parameter('kp', value=[1.0, 1.0, 1.0]),
                                              Parameter('ki', value=[-1.0, 0.0, 0.0])])
        assert not res.successful and 'ki' in res.reason
        assert node.core.law.params.kp == (50.0, 60.0, 70.0)
        assert list(node.get_parameter('kp').value) == [50.0, 60.0, 70.0]
        # SMC: Ks is the (new) constant gain
        res = node.set_parameters_atomically([Parameter('law', value='smc'),
                                              Parameter('ks', value=[1.0, 2.0, 3.0])])
        assert res.successful, res.reason
        assert node.core.law.state.ks == [1.0, 2.0, 3.0]
        assert node.core.law.state.integral == integral
    finally:
        node.destroy_node()


@pytest.mark.dds
def test_controller_maps_joint_states_by_name(context):
    """The same state with the joints in another order gives the same control step."""
    from excavator_control.core.controller import build_plan
    from excavator_control.messages.codec import encoder
    from excavator_control.nodes.controller import ControllerNode
    cfg = load_preset('paper_smc')
    traj = build_plan(cfg).trajectory
    nodes = [ControllerNode(f'controller_map{i}', context=context) for i in range(2)]
    try:
        order = (2, 0, 1)
        enc_a = encoder('joint_state', JOINTS, (3, 3, 3))
        enc_b = encoder('joint_state', tuple(JOINTS[i] for i in order), (3, 3, 3))
        for n in nodes:
            n.core.set_trajectory(traj)
        for k in range(5):
            q = (0.1 + 0.01 * k, -0.6, -1.2 + 0.002 * k)
            qd = (0.01, -0.02 * k, 0.03)
            nodes[0]._on_state(enc_a.encode(k * 1_000_000, q, qd, (0.0,) * 3))
            nodes[1]._on_state(enc_b.encode(k * 1_000_000, [q[i] for i in order],
                                            [qd[i] for i in order], (0.0,) * 3))
        assert nodes[0].answered == nodes[1].answered == 5
        assert nodes[0].core.law.state == nodes[1].core.law.state
        assert any(nodes[0].core.law.state.integral)
    finally:
        for n in nodes:
            n.destroy_node()


# -- real processes over DDS ------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.dds
def test_lockstep_paper_smc_equals_offline(procs, collector):
    """Full 7 s paper_smc run: states and commands bit-identical to the offline run."""
    from sensor_msgs.msg import JointState

    from excavator_control.nodes.common import best_effort_qos
    cfg = load_preset('paper_smc')
    view = collector.record(itf.JOINT_STATES_THROTTLE, JointState, qos=best_effort_qos(1000))
    nodes, done, js, cmd, diags = _run_lockstep(cfg, procs, collector)
    assert done['status'] == 'ok' and done['steps'] == n_steps(cfg)
    assert done['rejected_total'] == 0 and done['ignored'] == 0
    _assert_matches_offline(cfg, _clean_states(js), _commands(cmd))
    # the live view's states: the states themselves, as they came, one per 20 ms of stamps
    by_stamp = {bytes(d[4:12]): bytes(d) for d in js}
    assert len(view) >= 0.9 * n_steps(cfg) / 20 and all(
        by_stamp[bytes(d[4:12])] == bytes(d) for d in view)
    stamps = [int.from_bytes(d[4:8], 'little') * 10**9 + int.from_bytes(d[8:12], 'little')
              for d in view]
    assert all(b > a and (b - a) % 20_000_000 == 0 for a, b in zip(stamps, stamps[1:]))
    collector.wait_until(lambda: {'planner: loop', 'controller: loop', 'plant: loop'}
                         <= _diag_names(diags), 5.0, 'diagnostics of every node')


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.parametrize('preset', ['paper_smc', 'improved_asmc'])
def test_lockstep_with_measurement_noise_equals_offline(preset, procs, collector):
    """plant.noise_*: the plant node publishes the noisy measurement offline adds, state for
    state (the true state integrated); states and commands bit-identical to the offline run."""
    cfg = load_preset(preset, {'loop.duration': 1.0, 'plant.noise_q': 5e-4,
                               'plant.noise_qd': 5e-3, 'plant.noise_seed': 3})
    nodes, done, js, cmd, _ = _run_lockstep(cfg, procs, collector)
    assert done['status'] == 'ok' and done['steps'] == n_steps(cfg)
    states = _clean_states(js)
    _assert_matches_offline(cfg, states, _commands(cmd))
    clean, _ = simulate(cfg.with_overrides({'plant.noise_q': 0.0, 'plant.noise_qd': 0.0}))
    q = np.array([st[2] for st in states])
    assert 2e-4 < np.std(q[:50] - clean.q[:50]) < 1e-3      # the noise is in the states


@pytest.mark.slow
@pytest.mark.dds
def test_lockstep_paper_asmc_controller_started_last(procs, collector):
    """A 3 s paper_asmc run (its adaptive Ks at work; the whole 7 s dig is
    test_lockstep_paper_smc_equals_offline's), controller started 1.5 s after plant and
    planner."""
    cfg = load_preset('paper_asmc', {'loop.duration': 3.0})
    nodes, done, js, cmd, _ = _run_lockstep(cfg, procs, collector,
                                            order=('plant', 'planner', 'controller'),
                                            delays={'controller': 1.5})
    assert done['wait_s'] > 1.0            # the plant did wait for the controller
    _assert_matches_offline(cfg, _clean_states(js), _commands(cmd))


@pytest.mark.slow
@pytest.mark.dds
def test_lockstep_planner_started_last(procs, collector):
    """1 s run with the planner started 1 s after controller and plant."""
    from rosgraph_msgs.msg import Clock
    cfg = load_preset('paper_smc', {'loop.duration': 1.0})
    clock = collector.record(itf.CLOCK, Clock)
    _, done, js, cmd, _ = _run_lockstep(cfg, procs, collector,
                                        order=('controller', 'plant', 'planner'),
                                        delays={'planner': 1.0})
    assert done['wait_s'] > 0.8
    _assert_matches_offline(cfg, _clean_states(js), _commands(cmd))
    # /clock every clock_period (10 ms) of plant time, not with each of the 1001 states; its
    # writer keeps only the latest, so a lagging reader may miss some, never the last
    collector.wait_until(lambda: clock and _clock_ns(clock[-1]) == 10**9, 5.0, 'the last /clock')
    stamps = [_clock_ns(c) for c in clock]
    assert all(t % 10_000_000 == 0 for t in stamps), stamps
    assert stamps == sorted(set(stamps)) and len(stamps) <= 101


@pytest.mark.slow
@pytest.mark.dds
def test_lockstep_waits_for_a_lagging_recorder(procs, collector):
    """A recorder of sync.wait_for that reports progress P on /<name>/progress holds the
    lockstep loop at state P + sync.recorder_lag; the loop goes on when P moves, and
    without waiting once the progress writer is gone; the states stay exact."""
    from std_msgs.msg import UInt64

    from excavator_control.nodes.common import PROGRESS_QOS
    from rosfixtures import write_params
    cfg = load_preset('paper_smc', {'loop.duration': 1.0})
    JointState, Float64MultiArray, DiagnosticArray = _msg_types()
    js = collector.record(itf.JOINT_STATES, JointState)
    cmd = collector.record(itf.COMMANDS, Float64MultiArray)
    diags = collector.record_typed(itf.DIAGNOSTICS, DiagnosticArray)
    progress = collector.node.create_publisher(UInt64, itf.progress_topic('collector'),
                                               PROGRESS_QOS)
    progress.publish(UInt64(data=0))            # latched: the plant gets it when it matches
    collector.start()
    config, extra = write_params(procs.tmp, cfg)
    nodes = {name: procs.node(name, cfg, config, extra,
                              ['-p', 'plant:sync.recorder_lag:=50'] if name == 'plant' else [])
             for name in ('planner', 'controller', 'plant')}
    for progress_now, states in ((0, 51), (500, 551)):
        if progress_now:
            progress.publish(UInt64(data=progress_now))
        collector.wait_until(lambda: len(js) >= states, 30.0, f'{states} states')
        time.sleep(0.5)                         # the loop stands while the progress does
        assert len(js) == states, nodes['plant'].text()[-2000:]
    # while it waits, the plant says so on /diagnostics (every second)
    collector.wait_until(lambda: any(
        "waiting for ['collector'] to record" in st.message
        for arr in list(diags) for st in arr.status if st.name == 'plant: loop'), 3.0,
        'the diagnostics of the wait')
    assert len(js) == 551
    collector.node.destroy_publisher(progress)  # a recorder gone: not waited for any more
    assert nodes['plant'].wait(30) == 0, nodes['plant'].text()[-3000:]
    done = nodes['plant'].json_line('plant: done ')
    assert done['status'] == 'ok' and done['recorder_waits'] == 2
    assert done['recorder_wait_s'] > 1.0
    assert 'no longer reports' in nodes['plant'].text()
    collector.wait_until(lambda: len(js) >= n_steps(cfg) + 1, 10.0, 'all states')
    _assert_matches_offline(cfg, _clean_states(js), _commands(cmd))


@pytest.mark.dds
def test_lockstep_plant_exits_once_the_recorder_has_every_state(procs, collector):
    """After the last answer the plant stays until a recorder it waits for has taken every
    state (a writer's history dies with its process), and exits 0 when it has."""
    from std_msgs.msg import UInt64

    from excavator_control.nodes.common import PROGRESS_QOS
    from rosfixtures import write_params
    cfg = load_preset('paper_smc', {'loop.duration': 0.3})
    n = n_steps(cfg)
    JointState, Float64MultiArray, _ = _msg_types()
    js = collector.record(itf.JOINT_STATES, JointState)
    collector.record(itf.COMMANDS, Float64MultiArray)   # the loop waits for its recorders
    progress = collector.node.create_publisher(UInt64, itf.progress_topic('collector'),
                                               PROGRESS_QOS)
    progress.publish(UInt64(data=0))       # within sync.recorder_lag (500) all run long
    collector.start()
    config, extra = write_params(procs.tmp, cfg)
    nodes = {name: procs.node(name, cfg, config, extra) for name in
             ('planner', 'controller', 'plant')}
    plant = nodes['plant']
    collector.wait_until(lambda: 'plant: done ' in plant.text(), 30.0, 'the last answer')
    progress.publish(UInt64(data=1))
    time.sleep(0.5)
    assert plant.popen.poll() is None, plant.text()[-2000:]    # waits for the recorder
    progress.publish(UInt64(data=n))        # one state short
    time.sleep(0.5)
    assert plant.popen.poll() is None, plant.text()[-2000:]
    progress.publish(UInt64(data=n + 1))
    assert plant.wait(5.0) == 0, plant.text()[-3000:]
    done = plant.json_line('plant: done ')
    assert done['status'] == 'ok' and done['states'] == n + 1
    assert 'not waiting for it any more' not in plant.text()
    collector.wait_until(lambda: len(js) >= n + 1, 5.0, 'all states')


def _clock_ns(data: bytes) -> int:
    sec, nsec = struct.unpack_from('<iI', data, 4)
    return sec * 10**9 + nsec


@pytest.mark.slow
@pytest.mark.dds
def test_realtime_500hz(procs, collector):
    cfg = load_preset('paper_smc', {'loop.mode': 'realtime', 'loop.period': 0.002,
                                    'loop.duration': 2.0})
    JointState, Float64MultiArray, _ = _msg_types()
    js = collector.record(itf.JOINT_STATES, JointState)
    collector.record(itf.COMMANDS, Float64MultiArray)   # the controller waits for this
    collector.start()
    nodes = procs.loop(cfg)
    t0 = time.monotonic()
    assert nodes['plant'].wait(30) == 0, nodes['plant'].text()[-3000:]
    done = nodes['plant'].json_line('plant: done ')
    assert done['status'] == 'ok' and done['mode'] == 'realtime' and done['steps'] == 1000
    for key in ('late', 'missed', 'on_time', 'tick_lateness_max_ms'):
        assert key in done
    assert done['loop_wall_s'] == pytest.approx(2.0, abs=0.1)
    assert time.monotonic() - t0 < 20
    collector.wait_until(lambda: len(js) >= 1001, 5.0, 'all states')
    t = [s[0] for s in joint_states(js)]
    assert t == [k * 2_000_000 for k in range(1001)]
    print(f'\nrealtime 500 Hz: {done["on_time"]:.2%} on time, {done["late"]} late, '
          f'{done["missed"]} missed, tick lateness max {done["tick_lateness_max_ms"]:.2f} ms')
    # the share on time is the host's figure (bench/bench_dds.py, docs/BENCHMARKS.md: 99.96 %
    # at 500 Hz): here its accounting, and that the controller's answers reached the plant
    ticks = done['steps'] + 1
    assert 0 <= done['late'] <= ticks and 0 <= done['missed'] <= ticks
    assert done['on_time'] == pytest.approx(1.0 - done['late'] / ticks)
    assert done['on_time_per_minute'] == [pytest.approx(done['on_time'], abs=1e-6)]
    assert 0 < done['commands'] and done['late'] < ticks, done


@pytest.mark.slow
@pytest.mark.dds
def test_bad_input_rejected_and_counted(procs, collector):
    """Malformed states/commands are rejected and counted; the loop stays exact."""
    from std_msgs.msg import UInt64

    from excavator_control.nodes.common import PROGRESS_QOS
    from rosfixtures import write_params
    cfg = load_preset('paper_smc', {'loop.duration': 3.0})
    JointState, Float64MultiArray, DiagnosticArray = _msg_types()
    js = collector.record(itf.JOINT_STATES, JointState)
    cmd = collector.record(itf.COMMANDS, Float64MultiArray)
    diags = collector.record_typed(itf.DIAGNOSTICS, DiagnosticArray)
    js_pub = collector.publisher(JointState, itf.JOINT_STATES)
    cmd_pub = collector.publisher(Float64MultiArray, itf.COMMANDS)
    # the collector's progress holds the loop at state 300 until the test's publishers have
    # matched (however long the host takes), then lets it run to the end: the input reaches
    # a running loop without a run long enough for the slowest host (sent 100 states after
    # the release: the wait's wall-clock HOLD is over by then, and in HOLD an older stamp
    # would be taken for a restarted plant)
    progress = collector.node.create_publisher(UInt64, itf.progress_topic('collector'),
                                               PROGRESS_QOS)
    progress.publish(UInt64(data=0))
    collector.start()
    config, extra = write_params(procs.tmp, cfg)
    nodes = {name: procs.node(name, cfg, config, extra,
                              ['-p', 'plant:sync.recorder_lag:=300'] if name == 'plant' else [])
             for name in ('planner', 'controller', 'plant')}
    collector.wait_until(lambda: len(js) >= 301, 30.0, 'the loop to run')

    def matched(pub, topic: str, node: str) -> bool:
        # our graph knows the node's reader and every known reader matched our writer (a
        # volatile reader that matches later skips what was sent before)
        infos = collector.node.get_subscriptions_info_by_topic(topic)
        return node in {i.node_name for i in infos} and pub.get_subscription_count() >= len(infos)
    try:
        collector.wait_until(lambda: matched(js_pub, itf.JOINT_STATES, 'controller')
                             and matched(cmd_pub, itf.COMMANDS, 'plant'), 10.0,
                             'test publishers to match')
    except AssertionError as exc:
        g = collector.node.get_subscriptions_info_by_topic
        raise AssertionError(
            f'{exc}: {itf.JOINT_STATES} {[i.node_name for i in g(itf.JOINT_STATES)]} '
            f'matched {js_pub.get_subscription_count()}, {itf.COMMANDS} '
            f'{[i.node_name for i in g(itf.COMMANDS)]} matched {cmd_pub.get_subscription_count()}'
            ) from None
    progress.publish(UInt64(data=n_steps(cfg) + 1))           # run on, to the end
    collector.wait_until(lambda: len(js) >= 401, 30.0, 'the loop to run on')
    assert nodes['plant'].returncode is None, 'the loop ended before the test input'

    def state(names, pos, vel, t_ns):
        m = JointState()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(t_ns, 1_000_000_000)
        m.name, m.position, m.velocity = list(names), list(pos), list(vel)
        return m
    future = 60_000_000_000
    bad_states = [
        ('non_finite', state(JOINTS, [math.nan, 0.0, 0.0], [0.0] * 3, future)),
        ('names', state(['a', 'b', 'c'], [0.0] * 3, [0.0] * 3, future)),
        ('names', state(JOINTS[:2], [0.0] * 2, [0.0] * 2, future)),
        # a fourth joint is ignored (the ros2_control way): this state is refused for its
        # stamp, 60 s after the last one (never integrated)
        ('stamp_jump', state(list(JOINTS) + ['swing_joint'], [0.0] * 4, [0.0] * 4, future)),
        ('lengths', state(JOINTS, [0.0] * 2, [0.0] * 3, future)),
        ('backwards', state(JOINTS, [0.1, -0.6, -1.2], [0.0] * 3, 0)),
        ('stamp', state(JOINTS, [0.1, -0.6, -1.2], [0.0] * 3, -1_000_000_000)),
    ]
    nan_effort = state(JOINTS, [0.1, -0.6, -1.2], [0.0] * 3, future)
    nan_effort.effort = [0.0, math.nan, 0.0]
    bad_states.append(('non_finite', nan_effort))
    bad_nsec = state(JOINTS, [0.1, -0.6, -1.2], [0.0] * 3, future)
    bad_nsec.header.stamp.nanosec = 4294967295
    bad_states.append(('stamp', bad_nsec))
    for _, m in bad_states:
        js_pub.publish(m)
    js_pub.publish(b'\x00\x01\x00\x00 not a JointState')             # malformed CDR
    cmd_pub.publish(Float64MultiArray(data=[math.nan, 0.0, 0.0]))
    cmd_pub.publish(Float64MultiArray(data=[1.0, 2.0]))
    cmd_pub.publish(Float64MultiArray(data=[0.0, 0.0, 0.0]))      # valid, but not an answer
    assert nodes['plant'].wait(60) == 0, nodes['plant'].text()[-3000:]
    plant = nodes['plant'].json_line('plant: done ')
    assert plant['status'] == 'ok' and plant['steps'] == n_steps(cfg)
    assert plant['rejected'] == {'non_finite': 1, 'lengths': 1, 'foreign': 1}
    # the controller's counts: on /diagnostics and in its final report
    want: dict[str, int] = {'malformed': 1}
    for reason, _ in bad_states:
        want[reason] = want.get(reason, 0) + 1

    last: dict[str, str] = {}

    def counted() -> bool:
        for arr in list(diags):
            for st in arr.status:
                if st.name == 'controller: loop':
                    last.update({kv.key: kv.value for kv in st.values})
                    if all(last.get(f'rejected_{k}') == str(n) for k, n in want.items()):
                        return True
        return False
    try:
        collector.wait_until(counted, 8.0, 'controller diagnostics with the rejected counts')
    except AssertionError as exc:
        raise AssertionError(f'{exc}; last controller diagnostics: {last}') from None
    assert procs.stop(nodes['controller']) == 0
    report = nodes['controller'].json_line('controller: done ')
    assert report['rejected'] == want
    assert 'state rejected (names' in nodes['controller'].text()
    n = n_steps(cfg) + 1
    collector.wait_until(lambda: len(cmd) >= n + 2, 5.0, 'all commands')
    end_ns = n_steps(cfg) * itf.seconds_ns(cfg.loop.period)
    states = [st for st in _clean_states(js) if 0 <= st[0] <= end_ns]     # the plant's
    cmds = _commands([c for c in cmd if codec.answer_stamp(c) is not None])   # the answers
    _assert_matches_offline(cfg, states, cmds)


@pytest.mark.dds
def test_parameter_services_refuse_bad_values(procs, collector, tmp_path):
    """Set parameters of a running controller through its services."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rosfixtures import write_params
    cfg = load_preset('paper_smc')
    config, extra = write_params(tmp_path, cfg)
    ctrl = procs.node('controller', cfg, config, extra)
    client = AsyncParameterClient(collector.node, 'controller')
    collector.start()
    assert client.wait_for_services(timeout_sec=20.0), ctrl.text()

    def result(fut, timeout=10.0):
        collector.wait_until(fut.done, timeout, 'the parameter service')
        return fut.result()

    def set_one(name, value):
        return result(client.set_parameters([Parameter(name, value=value)])).results[0]

    r = set_one('kp', [-1.0, 100.0, 100.0])
    assert not r.successful and 'controller.kp' in r.reason and '>= 0' in r.reason
    r = set_one('kp', 'abc')
    assert not r.successful and 'type' in r.reason.lower()
    r = set_one('kp', [1.0, 2.0])
    assert not r.successful and '3 values' in r.reason
    r = set_one('law', 'pid')
    assert not r.successful and 'smc' in r.reason
    r = set_one('loop.period', 0.002)
    assert not r.successful and 'read-only' in r.reason
    r = set_one('lambda_', [0.0, 5.0, 5.0])
    assert not r.successful and '> 0' in r.reason
    r = result(client.set_parameters_atomically([Parameter('kp', value=[1.0, 1.0, 1.0]),
                                                 Parameter('ks', value=[-5.0, 0.0, 0.0])]))
    assert not r.result.successful and 'controller.ks' in r.result.reason
    got = result(client.get_parameters(['kp'])).values[0].double_array_value
    assert list(got) == [100.0, 100.0, 100.0]
    r = set_one('kp', [50, 50, 50])                                   # integers: accepted
    assert r.successful, r.reason
    got = result(client.get_parameters(['kp'])).values[0].double_array_value
    assert list(got) == [50.0, 50.0, 50.0]
    assert ctrl.returncode is None
    assert 'parameter change refused' in ctrl.text()


@pytest.mark.dds
@pytest.mark.parametrize('node, args, needle', [       # node-specific -p beats the file
    ('controller', ['-p', 'controller:kp:=[-1.0, 1.0, 1.0]'], 'controller.kp'),
    ('controller', ['-p', 'controller:law:=pid'], 'controller.law'),
    ('plant', ['-p', 'plant:loop.period:=0.0'], 'loop.period'),
    ('plant', ['-p', 'plant:clock_period:=-0.01'], 'clock_period'),
    ('plant', ['-p', 'plant:sync.recorder_lag:=5000'], 'sync.recorder_lag'),
    ('planner', ['-p', 'planner:start_x:=40.0', '-p', 'planner:end_x:=37.0'], 'out of reach'),
])
def test_bad_startup_parameters_exit_nonzero(procs, tmp_path, node, args, needle):
    from rosfixtures import write_params
    cfg = load_preset('paper_smc')
    config, extra = write_params(tmp_path, cfg)
    p = procs.node(node, cfg, config, extra, args)
    assert p.wait(30) == 2, p.text()
    assert 'parameter error' in p.text() and needle in p.text()


def test_loop_params_are_read_only():
    assert all(f.metadata['read_only'] for f in dataclasses.fields(LoopParams))
    assert next(f for f in dataclasses.fields(ControllerParams)
                if f.name == 'joints').metadata['read_only']
