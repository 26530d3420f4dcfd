"""One commander per machine (docs/FAULTS.md), over DDS with real processes.

Planner, controller and our plant in realtime (4 ms: a loaded 2-core host keeps it). A second
controller refuses to activate, saying who commands; the running one holds while the second
is on the graph and runs again once it is gone. A third-party commander
(test/clients/commander.py: plain rclpy, no import of the package) appearing mid-run holds
the arm with the reason; once it leaves the graph the controller runs again. And which
publishers of the graph are other commanders.
"""
from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from rosfixtures import PYTHON, joint_states, write_params

from excavator_control.core import interfaces as itf
from excavator_control.core.params import load_preset
from excavator_control.messages.codec import answer_stamp

pytestmark = pytest.mark.timeout(200)

NS = 1_000_000_000
COMMANDER = str(Path(__file__).parent / 'clients' / 'commander.py')
#: the graph is looked up every 0.5 s; discovery of a new participant on a loaded host takes
#: up to a few seconds: the wait for each reaction
REACT_S = 15.0


def _loop(procs, collector, tmp_path):
    """Planner, controller and our plant in realtime; the commands, states and /diagnostics
    the test saw."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    cfg = load_preset('paper_smc', {'loop.mode': 'realtime', 'loop.period': 0.004,
                                    'loop.duration': 60.0})
    config, extra = write_params(tmp_path, cfg, recorders=())
    cmds = collector.record(itf.COMMANDS, Float64MultiArray)
    js = collector.record(itf.JOINT_STATES, JointState)
    diags = collector.record_typed(itf.DIAGNOSTICS, DiagnosticArray)
    collector.start()
    nodes = {n: procs.node(n, cfg, config, extra) for n in ('planner', 'controller', 'plant')}
    collector.wait_until(lambda: _answers(cmds) > 200, 60.0, 'the loop to run')
    return cfg, config, extra, nodes, cmds, js, diags


def _answers(cmds) -> int:
    return sum(answer_stamp(c) is not None for c in list(cmds))


def _status(diags, node: str = 'controller') -> list[tuple[int, str, dict]]:
    """The /diagnostics of ``node`` (level, message, values) among ``diags`` (timed)."""
    out = []
    for _, arr in list(diags):
        for st in arr.status:
            if st.name == f'{node}: loop':
                level = st.level[0] if isinstance(st.level, bytes) else st.level
                out.append((level, st.message, {kv.key: kv.value for kv in st.values}))
    return out


def _timed(diags):
    """/diagnostics with the time each arrived (the collector keeps the messages only)."""
    timed: list = []
    n = 0

    def update():
        nonlocal n
        new = list(diags)[n:]
        n += len(new)
        timed.extend((time.monotonic(), a) for a in new)
        return timed
    return update


def _stop(procs, proc) -> dict:
    proc.signal_group(signal.SIGINT)
    proc.wait(10.0)
    return proc.json_line('controller: done ')


def _change_state(collector, node: str, transition_id: int, timeout: float = 10.0) -> bool:
    """lifecycle_msgs/ChangeState of ``node`` as ``ros2 lifecycle set`` calls it."""
    from lifecycle_msgs.srv import ChangeState
    client = collector.node.create_client(ChangeState, f'{node}/change_state')
    assert client.wait_for_service(timeout_sec=timeout), f'{node}/change_state not offered'
    req = ChangeState.Request()
    req.transition.id = transition_id
    future = client.call_async(req)
    collector.wait_until(future.done, timeout, f'{node}/change_state to answer')
    return future.result().success


@pytest.mark.dds
@pytest.mark.slow
def test_a_second_controller_refuses_to_activate_and_the_first_holds_until_it_is_gone(
        procs, collector, tmp_path):
    """A second controller (a second terminal: ``controller2``, inactive until armed) started
    against a running loop: armed once it knows the running one, its activation fails,
    naming it (log, /diagnostics ERROR, report: nothing answered); the running controller
    holds while the second is on the graph and runs again once it is stopped."""
    from lifecycle_msgs.msg import Transition
    from excavator_control.tools.launcher import node_command
    cfg, config, extra, nodes, cmds, js, diags = _loop(procs, collector, tmp_path)
    diag = _timed(diags)
    # the same parameters under the name controller2
    config2, extra2 = tmp_path / 'config2.yaml', tmp_path / 'nodes2.yaml'
    config2.write_text(config.read_text().replace('\n/**/controller:', '\n/**/controller2:'))
    extra2.write_text(extra.read_text().replace('\ncontroller:', '\ncontroller2:'))
    cmd = node_command('controller', cfg, config2, extra2, tmp_path)
    cmd[cmd.index('__node:=controller')] = '__node:=controller2'
    second = procs.start('controller2', cmd + ['-p', 'autostart:=false'])
    collector.wait_until(lambda: any(v.get('other_commanders') == '/controller' for lvl, msg, v
                                     in _status(diag(), 'controller2')), REACT_S + 30.0,
                         'the second controller to know the running one')
    collector.wait_until(lambda: any(v.get('supervisor') == 'hold' and lvl == 2 and v['reason']
                                     == 'another commander: /controller2'
                                     for lvl, msg, v in _status(diag())),
                         REACT_S, 'the running controller to hold')
    assert _change_state(collector, '/controller2', Transition.TRANSITION_CONFIGURE)
    assert not _change_state(collector, '/controller2', Transition.TRANSITION_ACTIVATE)
    why = 'activation refused: another commander: /controller'
    assert f'{why}: one commander per machine' in second.text(), second.text()[-3000:]
    collector.wait_until(lambda: any(v.get('activation_refused') == why and lvl == 2
                                     and msg == f'inactive: {why}' for lvl, msg, v in
                                     _status(diag(), 'controller2')), REACT_S,
                         'the refusal on /diagnostics')
    assert nodes['controller'].returncode is None
    rep2 = _stop(procs, second)
    t_gone = time.monotonic()
    assert rep2['answered'] == 0 and rep2['lifecycle'] == 'inactive', rep2
    assert rep2['activation_refused'] == why and rep2['refusals'] == 1, rep2
    assert rep2['activations'] == 0, rep2
    _runs_again(collector, diag, cmds, t_gone, 'the running controller to run again')
    rep = _stop(procs, nodes['controller'])
    assert rep['commander_holds'] == 1 and rep['resumes'] >= 1 and rep['refusals'] == 0, rep
    assert rep['hold_answered'] > 0, rep
    print(f'\nthe second controller refused; the first held '
          f'{rep["resume_events"][-1]["held_s"]:.2f} s ({rep["hold_answered"]} states answered '
          f'with the hold torque); graph lookups {rep["graph_lookups"]}, the longest '
          f'{rep["graph_lookup_max_ms"]:.3f} ms')


def _runs_again(collector, diag, cmds, t_gone: float, what: str) -> None:
    """RUN on /diagnostics after ``t_gone``, then 200 more answers of the law."""
    collector.wait_until(lambda: any(v.get('supervisor') == 'run' for t, arr in diag()
                                     if t > t_gone for v in [_values(arr)] if v),
                         REACT_S, what)
    n = _answers(cmds)
    collector.wait_until(lambda: _answers(cmds) > n + 200, 10.0, 'the law to answer again')


def _values(arr) -> dict:
    for st in arr.status:
        if st.name == 'controller: loop':
            return {kv.key: kv.value for kv in st.values}
    return {}


@pytest.mark.dds
@pytest.mark.slow
def test_a_third_party_commander_mid_run_holds_the_arm_until_it_leaves_the_graph(
        procs, collector, tmp_path):
    """A plain rclpy node with a publisher of the commands for 2 s, mid-run: the controller
    holds with the reason naming it (/diagnostics, ERROR), answers the states with the hold
    torque and the arm stays put; once the node has left the graph the law runs again."""
    cfg, config, extra, nodes, cmds, js, diags = _loop(procs, collector, tmp_path)
    diag = _timed(diags)
    rogue = procs.start('rogue', [PYTHON, COMMANDER, '--name', 'rogue', '--duration', '2'])
    collector.wait_until(lambda: any(v.get('supervisor') == 'hold' and lvl == 2
                                     and msg == 'HOLD: another commander: /rogue'
                                     and v['reason'] == 'another commander: /rogue'
                                     for lvl, msg, v in _status(diag())),
                         REACT_S, 'HOLD with the reason on /diagnostics')
    assert rogue.wait(30.0) == 0, rogue.text()[-2000:]
    t_gone = time.monotonic()
    _runs_again(collector, diag, cmds, t_gone, 'RUN again once the commander left the graph')
    rep = _stop(procs, nodes['controller'])
    assert rep['commander_holds'] == 1 and rep['holds'] >= 1 and rep['resumes'] >= 1, rep
    # entered as 'another commander: <unknown node>' when the graph knew the publisher
    # before its node's name
    hold = next(e for e in rep['hold_events'] if e['reason'].startswith('another commander: '))
    resume = next(e for e in rep['resume_events'] if e['stamp_ns'] > hold['stamp_ns'])
    assert rep['hold_answered'] > 0, rep
    # held: from 0.5 s after the HOLD began to the resume, every joint nearly at rest
    held = [s for s in joint_states(list(js))
            if hold['stamp_ns'] + NS // 2 <= s[0] < resume['stamp_ns']]
    assert len(held) > 50, (len(held), hold, resume)
    worst = max(range(len(held)), key=lambda i: max(abs(x) for x in held[i][3]))
    rate = max(abs(x) for x in held[worst][3])        # the fastest joint of the fastest state
    drift = max(abs(a - b) for s in held for a, b in zip(s[2], held[0][2]))
    print(f'\nHOLD {resume["held_s"]:.2f} s for the third-party commander: '
          f'{rep["hold_answered"]} states answered with the hold torque; over the last '
          f'{len(held)} states of it max |joint rate| {rate:.4f} rad/s, drift '
          f'{1e3 * drift:.2f} mrad')
    # the plan moves the joints at up to 0.37 rad/s; the bridge check's hold allows 20 mrad
    # (measured here: 0.017 rad/s, 3.0 mrad)
    assert rate < 0.05 and drift < 0.02, (   # the states around the fastest, if it fails
        rate, drift, len(held), len({s[0] for s in held}), hold, resume,
        [(s[0], s[2], s[3]) for s in held[max(0, worst - 3):worst + 3]])


def test_other_commanders_are_every_publisher_but_ours_a_namesake_included():
    from types import SimpleNamespace as Info
    from excavator_control.nodes.controller_io import other_commanders

    class Node:
        def __init__(self, ns: str, pubs) -> None:
            self.ns, self.pubs, self.asked = ns, pubs, None

        def get_fully_qualified_name(self) -> str:
            return f'{self.ns.rstrip("/")}/controller'

        def count_publishers(self, topic: str) -> int:
            return len(self.pubs)

        def get_publishers_info_by_topic(self, topic: str):
            self.asked = topic
            return [Info(node_name=n, node_namespace=s) for s, n in self.pubs]
    pub = Info(topic_name='/ex1/effort_controller/commands')
    node = Node('/ex1', [('/ex1', 'controller')])
    assert other_commanders(node, pub) == () and node.asked is None     # counted only
    node.pubs.append(('/ex1', 'rogue'))
    assert other_commanders(node, pub) == ('/ex1/rogue',) and node.asked == pub.topic_name
    node = Node('/ex1', [('/ex1', 'controller'), ('/ex1', 'controller'), ('/', 'rogue'),
                         ('_NODE_NAMESPACE_UNKNOWN_', '_NODE_NAME_UNKNOWN_')])
    assert other_commanders(node, pub) == (
        '/ex1/controller (another node of this name)', '/rogue', '<unknown node>')
    assert other_commanders(Node('/', [('/', 'controller')]), pub) == ()
