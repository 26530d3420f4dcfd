"""``excavator run`` / ``excavator demo`` end to end: real processes over real DDS.

The launcher runs in its own session; every test kills that process group at the end
(the launcher itself stops its nodes, the test checks it did). DDS stays on loopback
in this test run's ROS_DOMAIN_ID (see rosfixtures).
"""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import rosfixtures  # noqa: F401  (environment: LOCALHOST, the run's ROS_DOMAIN_ID)
from rosfixtures import EXCAVATOR, node_env
from rosfixtures import ExcavatorCli as Cli

from excavator_control.tools.launcher import recorder_available
from excavator_control.core.params import load_preset

pytestmark = pytest.mark.timeout(150)
needs_recorder = pytest.mark.skipif(not recorder_available(),
                                    reason='the recorder node is not installed')


@pytest.fixture
def cli(tmp_path):
    started: list[Cli] = []

    def start(*args: str, env: dict[str, str] | None = None) -> Cli:
        c = Cli(list(args), tmp_path, env)
        started.append(c)
        return c
    try:
        yield start
    finally:
        for c in started:
            c.close()
            try:
                c.popen.wait(5)
            except subprocess.TimeoutExpired:
                pass


def _summary(out: Path) -> dict:
    return json.loads((out / 'summary.json').read_text())


def _all_stopped(s: dict) -> None:
    codes = s['exit_codes']
    assert codes and all(c is not None for c in codes.values()), codes


@pytest.mark.dds
@pytest.mark.parametrize('spawn', ['fork', 'exec'])
def test_run_lockstep_no_record(cli, tmp_path, spawn):
    out = tmp_path / 'run'
    rc, text = cli('run', '--preset', 'paper_smc', '--no-record', '--no-progress', '--out',
                   str(out), '--set', 'loop.duration=1.0',
                   env={'EXCAVATOR_SPAWN': spawn}).wait(90)
    assert rc == 0, text
    s = _summary(out)
    assert s['spawn'] == spawn          # the nodes forked from the launcher, or python -m
    assert s['status'] == 'ok' and s['mode'] == 'lockstep' and s['bag'] is None
    t = s['timing']
    assert t['steps'] == 1000 and t['late_steps'] == 0 and t['rtf_total'] > 0
    assert s['controller']['answered'] == 1001 and s['controller']['rejected_total'] == 0
    assert s['exit_codes'] == {'planner': 0, 'controller': 0, 'plant': 0}
    cfg = load_preset('paper_smc', {'loop.duration': 1.0})
    assert (out / 'config.yaml').read_text() == cfg.to_ros_yaml()
    assert 'wait_for: [controller]' in (out / 'nodes.yaml').read_text()
    assert 'real-time factor' in text and 'steps/s' in text
    for name in ('planner', 'controller', 'plant'):
        assert (out / 'logs' / f'{name}.log').exists()


@pytest.mark.dds
def test_profiled_run_writes_each_forked_nodes_profile(cli, tmp_path):
    """EXCAVATOR_PROFILE=DIR: each forked node's main under cProfile, DIR/<node>.prof."""
    import pstats
    out, prof = tmp_path / 'run', tmp_path / 'prof'
    prof.mkdir()
    rc, text = cli('run', '--preset', 'paper_smc', '--no-record', '--no-progress', '--out',
                   str(out), '--set', 'loop.duration=0.5',
                   env={'EXCAVATOR_PROFILE': str(prof)}).wait(90)
    assert rc == 0, text
    assert _summary(out)['spawn'] == 'fork'
    for name, callback in (('planner', '_publish'), ('controller', '_on_state'),
                           ('plant', '_on_command')):
        funcs = {f for _, _, f in pstats.Stats(str(prof / f'{name}.prof')).stats}
        assert 'main' in funcs and callback in funcs, (name, sorted(funcs)[:20])


@pytest.mark.slow
@pytest.mark.dds
@needs_recorder
@pytest.mark.parametrize('preset', ['paper_smc', 'paper_asmc'])
def test_run_records_bag_equal_to_offline(cli, tmp_path, preset):
    from excavator_control.sim.offline import simulate
    out = tmp_path / 'run'
    rc, text = cli('run', '--preset', preset, '--no-progress', '--out', str(out),
                   '--set', 'loop.duration=1.5').wait(90)
    assert rc == 0, text
    s = _summary(out)
    _all_stopped(s)
    assert (out / 'bag').is_dir()
    assert s['recording']['complete'], s['recording']
    assert s['spawn'] == 'fork'
    cfg = load_preset(preset, {'loop.duration': 1.5})
    log, _ = simulate(cfg)
    from excavator_control.analysis import load_run
    run = load_run(out / 'bag')
    np.testing.assert_array_equal(run.t_ns, log.t_ns)
    np.testing.assert_array_equal(run.q, log.q)                  # bit-identical
    np.testing.assert_array_equal(run.tau, log.tau)
    np.testing.assert_array_equal(run.ks, log.ks)
    assert run.tau_alignment == 'answer'
    # the configuration travelled with the loop: the controller's and the plant's topics
    assert run.config_source == '/controller/config' and run.plant_source == '/plant/config'
    assert dataclasses.replace(run.cfg, preset=cfg.preset) == cfg
    assert run.trajectory_topic == '/controller/joint_trajectory'
    assert s['metrics']['n_states'] == 1501
    # the summary's metrics, read split by split while recording, are excavator analyze's
    from excavator_control.analysis import metrics
    assert s['recording']['metrics_read'] == 'scan'
    assert s['metrics'] == json.loads(json.dumps(metrics(run), default=str))
    # how often the lockstep loop waited for the recorder (plant sync.recorder_lag)
    assert isinstance(s['timing']['recorder_waits'], int)
    assert s['timing']['recorder_waits'] == s['plant']['recorder_waits']


@pytest.mark.slow
@pytest.mark.dds
@needs_recorder
def test_run_storage_sqlite3_records_a_bag_that_analyses(cli, tmp_path):
    """``excavator run --storage sqlite3``: a bag of .db3 splits, every state, analysed by
    ``excavator analyze`` as the mcap bag would be (the same states, the configuration
    recorded)."""
    from excavator_control.analysis import metrics_for_bag
    out = tmp_path / 'sq'
    rc, text = cli('run', '--preset', 'paper_smc', '--no-progress', '--out', str(out),
                   '--storage', 'sqlite3', '--set', 'loop.duration=1.0').wait(90)
    assert rc == 0, text
    s = _summary(out)
    assert s['recording']['complete'], s['recording']
    files = sorted(p.suffix for p in (out / 'bag').iterdir() if p.name != 'metadata.yaml')
    assert files and set(files) == {'.db3'}, files
    m = metrics_for_bag(out / 'bag')
    assert m['n_states'] == 1001 and m['states']['missing'] == 0
    assert m['config_source'] == '/controller/config' and m['E_source'] == 'recorded soil force'
    assert m['tip']['max_error_cm'] is not None and not m['skipped']
    r = subprocess.run(EXCAVATOR + ['analyze', str(out / 'bag'), '--json'], capture_output=True,
                       text=True, timeout=60, env=node_env(tmp_path))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)['per_joint'] == m['per_joint']


@pytest.mark.slow
@pytest.mark.dds
@needs_recorder
def test_run_with_zstd_chunks_records_the_same_run_in_a_smaller_bag(cli, tmp_path):
    """``excavator run --compression zstd`` and ``--compression none`` of one lockstep
    configuration: the same run (states, commands, metrics, ``excavator analyze``'s report)
    in a bag of zstd chunks at least twice smaller; the summary says its size and rate."""
    from excavator_control.analysis import load_run
    runs = {}
    for c in ('zstd', 'none'):
        out = tmp_path / c
        rc, text = cli('run', '--preset', 'paper_smc', '--no-progress', '--out', str(out),
                       '--compression', c, '--set', 'loop.duration=1.0').wait(90)
        assert rc == 0, text
        s = _summary(out)
        rec = s['recording']
        assert rec['complete'] and rec['compression'] == c, rec
        assert rec['bag_bytes'] == sum(p.stat().st_size for p in (out / 'bag').iterdir())
        assert rec['bag_bytes_per_s'] == rec['bag_bytes'] / 1.0
        assert rec['recorder_cpu_s'] > 0
        assert f'kB/s, chunks {c})' in text
        r = subprocess.run(EXCAVATOR + ['analyze', str(out / 'bag'), '--json'],
                           capture_output=True, text=True, timeout=60, env=node_env(tmp_path))
        assert r.returncode == 0, r.stderr
        report = {k: v for k, v in json.loads(r.stdout).items() if k not in ('bag', 'label')}
        s['metrics'] = {k: v for k, v in s['metrics'].items() if k not in ('bag', 'label')}
        runs[c] = (s, load_run(out / 'bag'), report)
    (zs, zrun, zreport), (ns, nrun, nreport) = runs['zstd'], runs['none']
    for f in ('t_ns', 'q', 'qd', 'tau', 'q_ref', 's', 'ks', 'soil'):
        np.testing.assert_array_equal(getattr(zrun, f), getattr(nrun, f), err_msg=f)
    assert zreport == nreport and zreport['n_states'] == 1001
    assert zs['metrics'] == ns['metrics']
    assert 2 * zs['recording']['bag_bytes'] < ns['recording']['bag_bytes']


def test_compression_with_sqlite3_is_a_clear_error(tmp_path):
    """``--compression zstd --storage sqlite3``: exit 2 and why, nothing started."""
    r = subprocess.run(EXCAVATOR + ['run', '--preset', 'paper_smc', '--storage', 'sqlite3',
                                    '--compression', 'zstd', '--out', str(tmp_path / 'x')],
                       capture_output=True, text=True, timeout=60, env=node_env(tmp_path))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "compression 'zstd' compresses MCAP chunks; storage 'sqlite3' has none" in r.stderr
    assert not (tmp_path / 'x').exists()


def test_namespaced_commands_and_parameter_files():
    """--namespace: every node gets -r __ns:=/NS -r /clock:=clock, the recorder too, and the
    parameter files' node sections are renamed to the nodes' full names (rclpy applies a
    section to the node of that name only)."""
    import yaml

    from excavator_control.tools.launcher import namespaced_params, node_command
    cfg = load_preset('paper_smc')
    for name in ('planner', 'controller', 'plant', 'recorder'):
        cmd = node_command(name, cfg, Path('c.yaml'), Path('n.yaml'), Path('out'),
                           namespace='excavator1')
        i = cmd.index('__ns:=/excavator1')
        assert cmd[i - 1] == '-r' and cmd[i + 1:i + 3] == ['-r', '/clock:=clock'], cmd
        assert '__ns:=/excavator1' not in node_command(name, cfg, Path('c.yaml'),
                                                       Path('n.yaml'), Path('out'))
    doc = yaml.safe_load(namespaced_params(cfg.to_ros_yaml(), '/excavator1/'))
    assert list(doc) == ['/**', '/**/planner', '/**/controller', '/**/plant']   # any ns
    extra = yaml.safe_load(namespaced_params('controller:\n  ros__parameters: {a: 1}\n',
                                             'excavator1'))
    assert extra == {'/excavator1/controller': {'ros__parameters': {'a': 1}}}
    assert namespaced_params('x: 1\n', '') == 'x: 1\n'
    with pytest.raises(ValueError, match='namespace .*letters, digits'):
        namespaced_params(cfg.to_ros_yaml(), '1bad')


def test_summary_says_when_the_loop_waited_for_the_recorder():
    from excavator_control.tools.launcher import format_summary
    s = {'preset': 'paper_smc', 'mode': 'lockstep', 'period': 0.001, 'duration': 6.0,
         'status': 'ok', 'out': 'runs/x',
         'timing': {'recorder_waits': 2, 'recorder_wait_s': 0.031}}
    assert 'the loop waited for the recorder 2 times (0.031 s in all' in format_summary(s)
    s['timing']['recorder_waits'] = 0
    assert 'waited' not in format_summary(s)


def test_summary_names_the_worst_minute_of_a_long_realtime_run():
    from excavator_control.tools.launcher import format_summary
    s = {'preset': 'paper_smc', 'mode': 'realtime', 'period': 0.001, 'duration': 150.0,
         'status': 'ok', 'out': 'runs/x',
         'timing': {'on_time': 0.995, 'on_time_per_minute': [0.999, 0.985, 1.0]}}
    assert 'on time 99.50% (worst minute 98.50%, minute 2 of 3)' in format_summary(s)
    s['timing']['on_time_per_minute'] = [0.995]
    assert 'worst' not in format_summary(s)


def test_stop_escalates_and_the_summary_names_who_needed_it(tmp_path):
    """A process that ignores SIGINT gets SIGTERM after the first timeout; stop() says so,
    and the run's summary names it with its exit code and log."""
    from excavator_control.tools.launcher import format_summary, spawn, stop
    stubborn = spawn('planner', [sys.executable, '-c', 'import signal, time; '
                                 'signal.signal(signal.SIGINT, signal.SIG_IGN); print("up", '
                                 'flush=True); time.sleep(60)'], dict(os.environ),
                     tmp_path / 'planner.log')
    polite = spawn('controller', [sys.executable, '-c', 'import time; print("up", flush=True);'
                                  ' time.sleep(60)'], dict(os.environ), tmp_path / 'ctrl.log')
    try:
        t_end = time.monotonic() + 20
        while not all('up' in (tmp_path / f).read_text() for f in ('planner.log', 'ctrl.log')):
            assert time.monotonic() < t_end
            time.sleep(0.05)
        escalated: dict[str, str] = {}
        t0 = time.monotonic()
        codes = stop([stubborn, polite], timeouts=(0.5, 5.0), escalated=escalated)
        assert time.monotonic() - t0 < 5.0
    finally:
        for p in (stubborn, polite):
            if p.popen.poll() is None:
                p.popen.kill()
                p.popen.wait()
    assert escalated == {'planner': 'SIGTERM'}
    assert codes == {'planner': -signal.SIGTERM, 'controller': -signal.SIGINT}
    s = {'preset': 'paper_smc', 'mode': 'lockstep', 'period': 0.001, 'duration': 6.0,
         'status': 'ok', 'out': 'runs/x', 'exit_codes': codes, 'stop_escalated': escalated}
    text = format_summary(s)
    assert 'WARNING: planner did not exit within 6 s of SIGINT: SIGTERM sent (exit code -15' \
        in text and 'runs/x/logs/planner.log' in text
    assert 'controller did not' not in text


@pytest.mark.slow
def test_no_fork_once_numba_is_imported(tmp_path):
    """numba's parallel workers hold locks a forked node would inherit (a forked node hung
    before its first line after a compiled batch in the same process): a launcher that has
    imported numba execs its nodes."""
    code = ('from excavator_control.tools import launcher\n'
            'before = launcher.fork_safe()\n'
            'import numba  # noqa: F401\n'
            'print(before, launcher.fork_safe())\n')
    env = {**os.environ, 'NUMBA_CACHE_DIR': str(tmp_path)}
    env.pop('EXCAVATOR_SPAWN', None)
    res = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.split() == ['True', 'False']


@pytest.mark.dds
def test_run_realtime_reports_late_steps(cli, tmp_path):
    out = tmp_path / 'rt'
    rc, text = cli('run', '--preset', 'paper_smc', '--mode', 'realtime', '--no-record',
                   '--no-progress', '--out', str(out), '--set', 'loop.period=0.002',
                   '--set', 'loop.duration=1.0').wait(60)
    assert rc == 0, text
    t = _summary(out)['timing']
    assert t['steps'] == 500 and isinstance(t['late_steps'], int) and 0.0 <= t['on_time'] <= 1
    assert t['loop_wall_s'] == pytest.approx(1.0, abs=0.1)
    assert 'late' in text


@pytest.mark.dds
def test_run_bad_override_is_refused(cli, tmp_path):
    t0 = time.monotonic()
    rc, text = cli('run', '--preset', 'paper_smc', '--no-record', '--out',
                   str(tmp_path / 'x'), '--set', 'controller.kp=[-1, 0, 0]').wait(30)
    assert rc == 2 and 'controller.kp' in text and '>= 0' in text, text
    assert time.monotonic() - t0 < 20
    assert not (tmp_path / 'x').exists()


@pytest.mark.dds
def test_run_node_failure_stops_everything(cli, tmp_path):
    out = tmp_path / 'fail'
    rc, text = cli('run', '--preset', 'paper_smc', '--no-record', '--no-progress', '--out',
                   str(out), '--set', 'planner.start_x=40.0', '--set', 'planner.end_x=37.0'
                   ).wait(60)
    assert rc == 1 and 'planner exited with 2' in text and 'out of reach' in text, text
    s = _summary(out)
    assert s['status'] == 'error'
    _all_stopped(s)


@pytest.mark.dds
def test_run_sigint_stops_the_nodes(cli, tmp_path):
    out = tmp_path / 'int'
    c = cli('run', '--preset', 'paper_smc', '--mode', 'realtime', '--no-record',
            '--no-progress', '--out', str(out), '--set', 'loop.duration=60.0')
    plant_log = out / 'logs' / 'plant.log'
    t_end = time.monotonic() + 30
    while not (plant_log.exists() and 'plant: progress' in plant_log.read_text()):
        assert time.monotonic() < t_end, 'the loop did not start'
        assert c.popen.poll() is None
        time.sleep(0.1)
    os.kill(c.popen.pid, signal.SIGINT)         # the launcher only, as Ctrl-C would
    rc, text = c.wait(30)
    assert rc == 1, text
    s = _summary(out)
    assert s['status'] == 'interrupted'
    _all_stopped(s)
    assert s['exit_codes']['plant'] in (130, -2, 0)


@pytest.mark.slow
@pytest.mark.dds
@needs_recorder
def test_demo_writes_both_runs_and_the_report(cli, tmp_path):
    out = tmp_path / 'demo'
    rc, text = cli('demo', '--no-progress', '--out', str(out), '--set',
                   'loop.duration=0.5').wait(140)
    assert rc == 0, text
    for preset in ('paper_smc', 'paper_asmc'):
        s = _summary(out / preset)
        assert s['status'] == 'ok' and s['mode'] == 'lockstep'
        assert s['spawn'] == 'fork'          # the second run too (no thread left behind)
        assert (out / preset / 'bag').is_dir()
    try:
        from excavator_control import analysis
        has_report = hasattr(analysis, 'report')
    except ImportError:
        has_report = False
    if has_report:
        assert 'report: ' in text and (out / 'report').is_dir()


# -- the loop never depends on the recorder -------------------------------------------------------
def _wait_recorded(out: Path, states: int, c, timeout: float = 60.0) -> None:
    from excavator_control.tools.launcher import recorder_states
    log = out / 'logs' / 'recorder.log'
    t_end = time.monotonic() + timeout
    while (recorder_states(log) or 0) < states:
        assert c.popen.poll() is None, c.popen.stdout.read() if c.popen.stdout else ''
        assert time.monotonic() < t_end, f'the recorder did not take {states} states'
        time.sleep(0.01)


@pytest.mark.slow
@pytest.mark.dds
@needs_recorder
def test_run_completes_when_the_recorder_is_killed(cli, tmp_path):
    """SIGKILL of the recorder mid-run: the loop goes on to the end, the summary and the
    exit status (3) say so and how much the bag holds; after `excavator bag recover` the
    bag opens and holds every state up to the lost split, bit-identical to offline."""
    from excavator_control.analysis import load_run
    from excavator_control.sim.offline import simulate
    out = tmp_path / 'kill'
    c = cli('run', '--preset', 'paper_smc', '--no-progress', '--out', str(out),
            '--set', 'loop.duration=4.0')
    _wait_recorded(out, 1500, c)
    pid = json.loads((out / 'logs' / 'pids.json').read_text())['recorder']
    os.killpg(pid, signal.SIGKILL)
    t_kill = time.monotonic()
    rc, text = c.wait(120)
    print(f'\nkilled: the run ended {time.monotonic() - t_kill:.1f} s after the kill')
    assert rc == 3, text
    s = _summary(out)
    assert s['status'] == 'ok' and s['plant']['status'] == 'ok', s
    assert s['plant']['states'] == 4001
    rec = s['recording']
    assert rec['recorder_died']['exit_code'] == -signal.SIGKILL
    assert rec['recorder_died']['states_taken'] >= 1500 and not rec['complete']
    assert 0 < rec['states_in_bag'] < 4001 and rec['states_published'] == 4001
    assert 'WARNING: the recorder exited with -9 during the run' in text
    assert f'excavator bag recover {out / "bag"}' in text
    print(f'recorder killed after {rec["recorder_died"]["states_taken"]} states; closed '
          f'splits: {rec["states_in_bag"]} states; the plant waited '
          f'{s["timing"]["recorder_wait_s"]:.2f} s for it ({s["timing"]["recorder_waits"]})')
    r = subprocess.run(EXCAVATOR + ['bag', 'recover', '--force', str(out / 'bag')],
                       env=node_env(tmp_path), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    run = load_run(out / 'bag')
    log, _ = simulate(load_preset('paper_smc', {'loop.duration': 4.0}))
    from excavator_control.tools.launcher import bag_states
    n = bag_states(out / 'bag')
    assert rec['states_in_bag'] <= n < 4001              # closed splits (+ salvaged chunks)
    from rosbags.highlevel import AnyReader
    with AnyReader([out / 'bag']) as reader:             # every state up to the lost split
        conns = [c for c in reader.connections if c.topic == '/joint_states']
        stamps = sorted(reader.deserialize(d, c.msgtype).header.stamp.nanosec +
                        10**9 * reader.deserialize(d, c.msgtype).header.stamp.sec
                        for c, _, d in reader.messages(connections=conns))
    np.testing.assert_array_equal(stamps, log.t_ns[:n])
    k = len(run.t_ns)       # analysed: also answered and in the bag (the streams' ends differ)
    print(f'after `excavator bag recover`: states 0..{n - 1}, {k} analysed')
    assert n - 250 <= k <= n
    np.testing.assert_array_equal(run.t_ns, log.t_ns[:k])   # from state 0, none missing
    np.testing.assert_array_equal(run.q, log.q[:k])
    have = ~np.isnan(run.tau).any(axis=1)       # the last answers may be in the lost split
    assert have[:k - 200].all() and have.sum() >= k - 200
    np.testing.assert_array_equal(run.tau[have], log.tau[:k][have])


ESTOP = r'''
import json, sys, time
import rclpy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Bool
from excavator_control.nodes.common import reliable_qos

cfg = json.loads(sys.argv[1])
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node('estop_test')
pub = node.create_publisher(Bool, '/emergency_stop', reliable_qos(10))
clock = []
node.create_subscription(Clock, '/clock', lambda m: clock.append(
    m.clock.sec + m.clock.nanosec * 1e-9), reliable_qos(100))
t_end = time.monotonic() + 120
while pub.get_subscription_count() < 1 and time.monotonic() < t_end:
    rclpy.spin_once(node, timeout_sec=0.01)
out = {}
while 'off' not in out and time.monotonic() < t_end:
    rclpy.spin_once(node, timeout_sec=0.005)
    now = clock[-1] if clock else 0.0
    if 'on' not in out and now >= cfg['on']:
        pub.publish(Bool(data=True))
        out['on'] = now
    elif 'on' in out and now >= cfg['off']:
        pub.publish(Bool(data=False))
        out['off'] = now
pub.wait_for_all_acked(rclpy.duration.Duration(seconds=2))
with open(cfg['done'], 'w') as fh:
    json.dump(out, fh)
'''


@pytest.mark.slow
@pytest.mark.dds
@needs_recorder
def test_recorded_lockstep_run_with_a_long_estop_hold_ends(cli, tmp_path):
    """/emergency_stop for ~800 states (more than sync.recorder_lag = 500) in a recorded
    lockstep run: the controller answers the states in HOLD with commands only, the
    recorder's progress counts those answers, the plant never waits on it, the run ends."""
    script = tmp_path / 'estop.py'
    script.write_text(ESTOP)
    done = tmp_path / 'estop.json'
    inject = subprocess.Popen([sys.executable, str(script),
                               json.dumps({'on': 0.6, 'off': 1.4, 'done': str(done)})],
                              env=node_env(tmp_path), start_new_session=True)
    try:
        out = tmp_path / 'hold'
        rc, text = cli('run', '--preset', 'paper_smc', '--no-progress', '--out', str(out),
                       '--set', 'loop.duration=2.5').wait(120)
        assert inject.wait(30) == 0
    finally:
        if inject.poll() is None:
            os.killpg(inject.pid, signal.SIGKILL)
            inject.wait(5)
    t = json.loads(done.read_text())
    assert t['off'] - t['on'] >= 0.75            # the HOLD spans > 500 states of 1 ms
    assert rc == 0, text
    s = _summary(out)
    assert s['status'] == 'ok' and s['plant']['states'] == 2501
    ctl = s['controller']
    assert ctl['estops'] >= 1 and ctl['hold_answered'] > 600, ctl
    rec = s['recording']
    assert rec['complete'] and rec['states_in_bag'] == 2501, rec
    assert rec['states_analysed'] < 2501         # the HOLD answers have no reference
    print(f'\nHOLD: {ctl["hold_answered"]} states answered in HOLD; the plant waited '
          f'{s["timing"]["recorder_waits"]} times ({s["timing"]["recorder_wait_s"]:.3f} s) '
          f'for the recorder; wall {s["timing"]["wall_s"]:.2f} s')
