"""Fault injection over real DDS: node processes, no mocks.

Each case asserts the response *and* its deadline, and prints what it measured
(``pytest test/test_faults.py -s``; the numbers are collected in docs/FAULTS.md):

* the controller driven by the test as its "plant" (exact inputs, exact timing):
  rejected inputs, joint limits, emergency stop, watchdog, restart acceptance;
* the whole loop: plant killed (SIGKILL of its process group) and restarted, in
  realtime and in lockstep; bad input into a running loop (states, commands, an
  oversized trajectory); emergency stop and bad parameter sets mid-run; SIGINT and
  SIGTERM of every node with the recorder running.

Times are ``time.monotonic`` (CLOCK_MONOTONIC, one clock for every process on the
machine), so the controller's own time stamps (its diagnostics and final report)
compare directly with the test's. Processes are reaped by the ``procs`` fixture;
the run has its own ROS_DOMAIN_ID on loopback (see rosfixtures).

Deadlines are wall-clock properties of a machine that gives the nodes CPU: the suite passes
with one CPU hog on the 2 cores (measured); with two, a starved controller can still answer
a few ms late or see a stale state 0.1 s late (measured once each in a full run).
"""
from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import pytest

from rosfixtures import (EXCAVATOR, PYTHON, Collector, joint_states, node_env,
                         reap_excavator, wait_for, write_params)

from excavator_control.messages import codec
from excavator_control.core import interfaces as itf
from excavator_control.core.laws import ControllerState
from excavator_control.tools.launcher import node_command
from excavator_control.core.controller import build_controller, build_plan, n_steps
from excavator_control.messages.cdr import CdrError
from excavator_control.messages.codec import decode_float64_array, is_hold_output
from excavator_control.nodes.controller import ESTOP
from excavator_control.sim.offline import simulate
from excavator_control.core.params import JOINTS, load_preset

pytestmark = [pytest.mark.dds, pytest.mark.timeout(120)]
NS = itf.NS_PER_S
#: allowance over a stale limit for the controller's wake-up and scheduling on a loaded 2-CPU
#: machine (measured unloaded: 0.1-0.3 ms; with a CPU hog: up to 6 ms); a missed deadline
#: wake-up would show as up to the 100 ms signal-latency poll
SLACK_S = 0.02


# -- helpers ---------------------------------------------------------------------------------
def _types():
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Bool, Float64MultiArray
    return JointState, Float64MultiArray, DiagnosticArray, Bool


class Timed(list):
    """A list of raw messages that also keeps the receive time (monotonic) of each."""

    def __init__(self) -> None:
        super().__init__()
        self.t: list[float] = []

    def append(self, data) -> None:           # the subscription callback
        self.t.append(time.monotonic())
        super().append(data)

    def items(self) -> list[tuple[float, bytes]]:
        n = min(len(self), len(self.t))
        return list(zip(self.t[:n], self[:n]))


def timed_record(col: Collector, topic: str, msg_type) -> Timed:
    """Collector.record with receive times (the collector appends to our list)."""
    store = Timed()
    col.data[topic] = store
    got = col.record(topic, msg_type)
    assert got is store
    return store


def commands(store: Timed) -> list[tuple[float, bool, tuple]]:
    """(receive time, is HOLD output, values) of recorded commands (malformed ones, the
    test's own input, skipped)."""
    out = []
    for t, d in store.items():
        try:
            out.append((t, is_hold_output(d), decode_float64_array(d)))
        except CdrError:
            pass
    return out


def states(store: Timed) -> list[tuple[float, int, tuple, tuple, tuple]]:
    """(receive time, stamp, position, velocity, effort) of recorded JointStates."""
    out = []
    for t, d in store.items():
        for s in joint_states([d]):
            out.append((t, s[0], s[2], s[3], s[4]))
    return out


def last_stamp(store: Timed) -> int:
    """Stamp of the last recorded JointState (-1 if none)."""
    for d in reversed(store[-5:]):
        s = joint_states([d])
        if s:
            return s[0][0]
    return -1


def controller_status(diags: list) -> list[tuple[int, str, dict]]:
    """(level, message, values) of every controller status received."""
    out = []
    for arr in list(diags):
        for st in arr.status:
            if st.name == 'controller: loop':
                out.append((st.level[0] if isinstance(st.level, bytes) else int(st.level),
                            st.message, {kv.key: kv.value for kv in st.values}))
    return out


def wait_status(col: Collector, diags: list, cond, timeout: float, what: str) -> tuple:
    found: list = []

    def check() -> bool:
        for s in controller_status(diags):
            if cond(*s):
                found.append(s)
                return True
        return False
    try:
        col.wait_until(check, timeout, what)
    except AssertionError as exc:
        last = controller_status(diags)[-1:] or None
        raise AssertionError(f'{exc}; last controller status: {last}') from None
    return found[0]


def core_of(cfg):
    core = build_controller(cfg.machine, cfg.soil, cfg.planner, cfg.controller)
    core.set_trajectory(build_plan(cfg).trajectory)
    return core


_HOLD_CORES: dict = {}


def hold_at(cfg, q_hold, q, qd, t_ns: int, integral=(0.0, 0.0, 0.0)) -> tuple:
    """The controller's hold torque (``hold_output`` of ``cfg``; 'pose': held at ``q_hold``,
    the pose where HOLD began, with the law's ∫s dt frozen at ``integral``; Ê = 0) at the
    measured state q, qd stamped t_ns."""
    if cfg not in _HOLD_CORES:
        _HOLD_CORES[cfg] = core_of(cfg)
    core = _HOLD_CORES[cfg]
    core.law.reset(ControllerState(list(integral), list(cfg.controller.ks), [0.0, 0.0, 0.0]))
    core.hold_pose = tuple(q_hold)
    return core.hold_torque(q, qd, t_ns)


def hold_start(cfg, ev: dict, q, qd, tau_last, integral, coast: bool = True):
    """The controller's HOLD as its report's event ``ev`` (stamp_ns, machine_ns) began it,
    after the last state q, qd answered with ``tau_last`` and the law's ∫s dt ``integral``:
    returns (a core in that state, the first HOLD output). ``coast``: the HOLD output went out
    at once (watchdog, emergency stop: ``ControllerCore.hold_coast`` at the machine time the
    controller estimated then); else (a state began the HOLD) None."""
    core = core_of(cfg)
    core.law.reset(ControllerState(list(integral), list(cfg.controller.ks), [0.0, 0.0, 0.0]))
    core.hold_begin(q, qd, tau_last, ev['stamp_ns'])
    first = None
    if coast:
        first = core.hold_coast(ev['machine_ns'])
    return core, first


def answer_to(store: 'Timed', stamp: int) -> tuple:
    """The controller's answer (not HOLD output) to the state stamped ``stamp``."""
    return next(decode_float64_array(d) for _, d in store.items()
                if codec.answer_stamp(d) == stamp)


def resumed_torque(cfg, t_ns: int, q, qd, integral, ks) -> tuple:
    """The controller's first output after HOLD, computed here: frozen ∫s and Ks, re-sync."""
    core = core_of(cfg)
    core.law.reset(ControllerState(list(integral), list(ks), [0.0, 0.0, 0.0]))
    core.resync(t_ns, q, qd)
    out, _ = core.step(t_ns, q, qd)
    return out


def matched(col: Collector, pub, topic: str, node: str) -> bool:
    """``node`` reads ``topic`` and every reader we know of matched our writer."""
    infos = col.node.get_subscriptions_info_by_topic(topic)
    return node in {i.node_name for i in infos} and pub.get_subscription_count() >= len(infos)


def js_msg(t_ns: int, q, qd, names=JOINTS, effort=()):
    from sensor_msgs.msg import JointState
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(t_ns, NS)
    m.name, m.position, m.velocity, m.effort = list(names), list(q), list(qd), list(effort)
    return m


def trajectory_cdr(n_points: int) -> bytes:
    """Little-endian CDR of a JointTrajectory with ``n_points`` equal points (3 positions,
    velocities, accelerations, no effort): one point's bytes repeated (112 bytes, a multiple
    of 8, so every copy has the same alignment)."""
    buf = bytearray(b'\x00\x01\x00\x00')

    def pad(n: int) -> None:
        buf.extend(bytes((-(len(buf) - 4)) % n))

    def u32(v: int) -> None:
        pad(4)
        buf.extend(struct.pack('<I', v))

    def string(text: str) -> None:
        raw = text.encode() + b'\x00'
        u32(len(raw))
        buf.extend(raw)

    def doubles(vals) -> None:
        u32(len(vals))
        if vals:
            pad(8)
            buf.extend(struct.pack(f'<{len(vals)}d', *vals))
    buf.extend(struct.pack('<iI', 0, 0))                   # header.stamp
    string('')                                             # header.frame_id
    u32(len(JOINTS))
    for name in JOINTS:
        string(name)
    u32(n_points)
    start = len(buf)

    def point() -> None:
        doubles((0.1, -0.6, -1.2))
        doubles((0.0, 0.0, 0.0))
        doubles((0.0, 0.0, 0.0))
        doubles(())
        pad(4)
        buf.extend(struct.pack('<iI', 0, 0))               # time_from_start
    point()
    one = bytes(buf[start:])
    point()
    assert bytes(buf[start + len(one):]) == one, 'point bytes depend on their alignment'
    return bytes(buf[:start]) + one * n_points


def print_table(title: str, rows: list[tuple[str, str]]) -> None:
    print(f'\n{title}')
    for k, v in rows:
        print(f'  {k:<58} {v}')


# -- the controller alone, the test as its plant --------------------------------------------
def test_controller_input_faults_limits_estop_watchdog(procs, collector, tmp_path):
    """Exact inputs to a controller process: what is rejected, held, resumed, and when."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from excavator_control.nodes.common import LATCHED_QOS
    from trajectory_msgs.msg import JointTrajectory
    from excavator_control.messages.codec import encode_trajectory
    JointState, Float64MultiArray, DiagnosticArray, Bool = _types()
    period = 0.002
    cfg = load_preset('paper_smc', {
        'loop.mode': 'realtime', 'loop.period': period,
        'controller.stale_periods': 10000,                     # watchdog off for now
        'controller.position_max': [0.8, 2.0, 2.0]})
    config, extra = write_params(tmp_path, cfg)
    cmd = timed_record(collector, itf.COMMANDS, Float64MultiArray)
    sliding = timed_record(collector, itf.SLIDING, JointState)
    diags = collector.record_typed(itf.DIAGNOSTICS, DiagnosticArray)
    js_pub = collector.publisher(JointState, itf.JOINT_STATES)
    estop = collector.publisher(Bool, ESTOP)
    traj_pub = collector.node.create_publisher(JointTrajectory, itf.TRAJECTORY, LATCHED_QOS)
    traj_pub.publish(encode_trajectory(build_plan(cfg).trajectory))
    client = AsyncParameterClient(collector.node, 'controller')
    collector.start()
    # the plain deadline of stale_periods periods (watchdog.realtime_min 0): measured here
    ctrl = procs.node('controller', cfg, config, extra,
                      ['-p', 'controller:sync.plant:=collector',
                       '-p', 'controller:watchdog.realtime_min:=0.0'])
    try:
        collector.wait_until(lambda: matched(collector, js_pub, itf.JOINT_STATES, 'controller')
                             and matched(collector, estop, ESTOP, 'controller'), 20.0,
                             f'the controller to subscribe to {itf.JOINT_STATES}')
    except AssertionError as exc:
        raise AssertionError(f'{exc}: {controller_status(diags)[-1:]}\n{ctrl.text()}') from None
    time.sleep(0.1)
    q0, qd0 = (0.1, -0.6, -1.2), (0.0, 0.0, 0.0)

    def answers(n: int, what: str, timeout: float = 5.0) -> list:
        collector.wait_until(lambda: len(cmd) >= n, timeout, what)
        return commands(cmd)

    def stamps() -> list[int]:
        return [s[1] for s in states(sliding)]

    # 1. a valid state is answered
    js_pub.publish(js_msg(0, q0, qd0))
    answers(1, 'the answer to state 0')
    # 2. rejected: counted, never answered, never used
    ms = 1_000_000
    bad = [js_msg(ms, (math.nan, -0.6, -1.2), qd0), js_msg(ms, q0, (0.0, math.inf, 0.0)),
           js_msg(ms, q0, qd0, effort=(0.0, math.nan, 0.0)),              # NaN effort
           js_msg(ms, q0, qd0, names=('a', 'b', 'c')), js_msg(ms, q0[:2], qd0[:2], JOINTS[:2]),
           js_msg(ms, q0, qd0, names=(JOINTS[0], JOINTS[0], JOINTS[2])),
           js_msg(ms, q0[:2], qd0), js_msg(ms, q0, qd0, effort=(1.0,)),
           joint_state_cdr(-1, 0, q0), joint_state_cdr(0, 2 ** 32 - 1, q0),  # no valid Time
           js_msg(1000 * NS, q0, qd0),                                    # 1000 s ahead
           js_msg(0, q0, qd0)]                                           # duplicate stamp
    # realtime: the reader keeps the newest 10 states (a late state is worth nothing), so the
    # test's states are spaced to reach the controller one by one
    for m in bad + [js_msg(ms, q0 + (0.0,), qd0 + (0.0,), JOINTS + ('swing_joint',)),
                    b'\x00\x01\x00\x00 not a JointState', js_msg(2 * ms, q0, qd0),
                    js_msg(1 * ms, q0, qd0), js_msg(3 * ms, q0, qd0)]:   # 1 ms: backwards
        js_pub.publish(m)
        time.sleep(0.005)
    # an extra joint of the machine is ignored (ros2_control's way), not a rejection
    answers(4, 'the answers to states 0, 1, 2, 3 ms')
    collector.wait_until(lambda: len(sliding) >= 4, 2.0, 'the sliding variables')
    time.sleep(0.1)
    assert stamps() == [0, ms, 2 * ms, 3 * ms] and len(cmd) == 4
    want = {'non_finite': 3, 'names': 3, 'lengths': 2, 'stamp': 2, 'stamp_jump': 1,
            'malformed': 1, 'duplicate': 1, 'backwards': 1}
    wait_status(collector, diags, lambda lvl, msg, v: all(
        v.get(f'rejected_{k}') == str(n) for k, n in want.items()), 3.0, 'rejection counts')
    assert not any(c[1] for c in commands(cmd)), 'no HOLD output for rejected input'

    # 3. joint limit: the very answer to the state outside the limits is the hold torque
    q_out = (0.9, -0.6, -1.2)
    t_pub = time.monotonic()
    js_pub.publish(js_msg(4 * ms, q_out, qd0))
    got = answers(5, 'the answer to the state outside the limits')
    t_rx, tagged, tau = got[4]
    # hold_output 'pose': held where HOLD began, this very state
    tau_out = hold_at(cfg, q_out, q_out, qd0, 4 * ms, states(sliding)[3][3])
    assert not tagged and tau == pytest.approx(tau_out, rel=1e-12)
    lvl, msg, v = wait_status(collector, diags, lambda lvl, msg, v: v.get('supervisor') ==
                              'hold', 2.0, 'HOLD on /diagnostics')
    assert lvl == 2 and 'outside its limits' in msg and 'joint 0' in msg
    # with no state, HOLD output every period
    collector.wait_until(lambda: sum(c[1] for c in commands(cmd)) >= 50, 2.0, 'HOLD output')
    hold_out = [c for c in commands(cmd) if c[1]]
    # no state since: the hold acts on the nominal model's prediction from that state at the
    # machine time the controller estimates (ControllerCore.hold_coast; the nominal soil
    # torque goes on with time): within torque_limit, and smooth (per output < 1 % of it)
    lim = np.array(cfg.controller.torque_limit)
    taus = np.array([tau_out] + [c[2] for c in hold_out])
    assert np.all(np.abs(taus) <= lim) and np.all(np.abs(np.diff(taus, axis=0)) < 0.01 * lim), \
        (tau_out, hold_out[:3])
    gaps = np.diff([c[0] for c in hold_out])
    limit_rows = [('joint limit: state -> hold answer received', f'{1e3 * (t_rx - t_pub):.2f} ms'),
                  ('HOLD output interval mean / max (period 2 ms)',
                   f'{1e3 * gaps.mean():.2f} / {1e3 * gaps.max():.2f} ms')]
    # (received times: a starved receiver gets them in bursts, hence 50 outputs and 50 %)
    assert 1e3 * gaps.mean() == pytest.approx(1e3 * period, rel=0.5)
    # 4. back inside the limits: RUN again, reference re-synchronised (s = 0, no Ks jump)
    js_pub.publish(js_msg(5 * ms, q0, qd0))
    collector.wait_until(lambda: len(sliding) >= 5, 2.0, 'the resumed step')
    t5, stamp5, s5, integral5, sw5 = states(sliding)[4]
    assert stamp5 == 5 * ms and s5 == (0.0, 0.0, 0.0) and sw5 == (0.0, 0.0, 0.0)

    # 5. emergency stop: HOLD output at once, states answered with the hold torque
    n0 = len(cmd)
    t_on = time.monotonic()
    estop.publish(Bool(data=True))
    collector.wait_until(lambda: any(c[1] for c in commands(cmd)[n0:]), 1.0, 'estop HOLD')
    t_hold = next(c[0] for c in commands(cmd)[n0:] if c[1])
    js_pub.publish(js_msg(6 * ms, q0, qd0))
    collector.wait_until(lambda: any(not c[1] for c in commands(cmd)[n0:]), 1.0,
                         'the answer in HOLD')
    ans = next(c for c in commands(cmd)[n0:] if not c[1])
    tau_estop = next(c for c in commands(cmd)[n0:] if c[1])[2]
    assert len(sliding) == 5                                     # the law was not stepped
    estop.publish(Bool(data=False))
    time.sleep(0.05)
    assert len(sliding) == 5                                     # released: no state yet
    t_rel = time.monotonic()
    js_pub.publish(js_msg(7 * ms, q0, qd0))
    collector.wait_until(lambda: len(sliding) >= 6, 1.0, 'RUN after the release')
    t7, stamp7, s7, _, _ = states(sliding)[5]
    assert stamp7 == 7 * ms and s7 == (0.0, 0.0, 0.0)
    estop_rows = [('estop true -> first HOLD output received', f'{1e3 * (t_hold - t_on):.2f} ms'),
                  ('estop released, state -> law step received', f'{1e3 * (t7 - t_rel):.2f} ms')]

    # 6. watchdog: stale_periods 3 (a valid runtime change), then states stop
    fut = client.set_parameters([Parameter('stale_periods', value=3)])
    collector.wait_until(fut.done, 10.0, 'set stale_periods')
    assert fut.result().results[0].successful, fut.result().results[0].reason
    wait_status(collector, diags, lambda lvl, msg, v: v.get('stale_limit_ms') == '6', 3.0,
                'stale limit 6 ms')
    k = 8
    next_t = time.monotonic()
    while k < 108:                                  # 0.2 s of states every period
        js_pub.publish(js_msg(k * 2 * ms, q0, qd0))
        t_last = time.monotonic()
        k += 1
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    n_last = len(cmd)
    collector.wait_until(lambda: any(c[1] and c[0] > t_last for c in commands(cmd)[n_last - 5:]),
                         1.0, 'HOLD output after the states stopped')
    t_first_hold = next(c[0] for c in commands(cmd)[n_last - 5:] if c[1] and c[0] > t_last)
    lvl, msg, v = wait_status(
        collector, diags, lambda lvl, msg, v: v.get('supervisor') == 'hold' and
        'no valid' in msg and float(v['last_hold_monotonic']) > t_last - 0.05, 2.0,
        'stale HOLD on /diagnostics')
    since = float(v['last_hold_since_state_ms'])
    assert lvl == 2
    assert 6.0 < since <= 6.0 + 1e3 * SLACK_S, \
        f'HOLD {since:.2f} ms after the last state (limit 6 ms)'
    assert t_first_hold - t_last <= 0.2
    # 7. a restarted plant: stamps from 0 again are accepted in HOLD (not rejected)
    rejected = int(v['rejected_total'])
    js_pub.publish(js_msg(0, q0, qd0))
    js_pub.publish(js_msg(0, q0, qd0))              # in RUN again: a duplicate is rejected
    collector.wait_until(lambda: stamps()[-1:] == [0], 1.0, 'the restart answered')
    assert states(sliding)[-1][2] == (0.0, 0.0, 0.0)
    wait_status(collector, diags, lambda lvl, msg, v: v.get('restarts') == '1' and
                int(v['rejected_total']) == rejected + 1, 3.0,
                'restart counted, duplicate rejected')
    assert procs.stop(ctrl) == 0
    report = ctrl.json_line('controller: done ')
    assert report['restarts'] == 1 and report['estops'] == 1 and report['holds'] >= 3
    # the emergency stop's HOLD output and the answer in HOLD, from the HOLD as the report
    # says it began (after the 5 ms state, answered by the law)
    ev = next(e for e in report['hold_events'] if e['reason'] == 'emergency stop')
    assert ev['stamp_ns'] == 5 * ms
    hold, first = hold_start(cfg, ev, q0, qd0, answer_to(cmd, 5 * ms), integral5)
    assert tau_estop == pytest.approx(first, rel=1e-12), (tau_estop, first)
    assert ans[2] == pytest.approx(hold.hold_torque(q0, qd0, 6 * ms), rel=1e-12)
    print_table('controller alone (realtime, period 2 ms, test as plant):', limit_rows
                + estop_rows + [
                    ('stale: last valid state -> HOLD (controller, limit 6 ms)',
                     f'{since:.2f} ms'),
                    ('stale: last state sent -> first HOLD output received',
                     f'{1e3 * (t_first_hold - t_last):.2f} ms')])


# -- the whole loop: plant killed and restarted -------------------------------------------------
#: the controller's HOLD decision after the SIGKILL (includes states still queued for it)
HOLD_AFTER_KILL_S = 0.2
#: HOLD output seen by the test after the SIGKILL: usually within milliseconds, but Fast DDS
#: 2.14 may hold back delivery to the *other* readers of a writer for about a second after one
#: of its readers was SIGKILLed (eProsima/Fast-DDS#5469; measured once in 8 runs: 1.0 s, while
#: the controller had published HOLD output from 2.8 ms on). See docs/FAULTS.md.
OBSERVED_S = 3.0


@pytest.mark.slow
@pytest.mark.parametrize('mode', ['realtime', 'lockstep'])
def test_plant_killed_and_restarted(procs, collector, tmp_path, mode):
    """SIGKILL of the plant: HOLD within stale_periods periods (+ slack), gravity-compensation
    output within 0.2 s; a fresh plant (t = 0, initial pose): RUN again from its first state,
    with the first torque exactly the re-synchronised law's (s = 0: no Kp s, Ks sign(s) jump)."""
    JointState, Float64MultiArray, DiagnosticArray, _ = _types()
    if mode == 'realtime':
        period = 0.004
        cfg = load_preset('paper_asmc', {'loop.mode': 'realtime', 'loop.period': period,
                                         'loop.duration': 2.0})
        kill_ns = 800_000_000
        # the plain deadline of stale_periods periods (not watchdog.realtime_min)
        args = ['-p', 'controller:watchdog.realtime_min:=0.0']
    else:
        period = 0.001
        # 3 s: the plant must still run when the test has seen t = 1 s (the collector may get
        # the states late on a loaded machine; lockstep runs at ~2 s of plant time a second)
        cfg = load_preset('paper_smc', {'loop.duration': 3.0})
        # the plain deadline of 3 periods (not watchdog.lockstep_min): spurious HOLDs in wall
        # time must leave the lockstep run exact
        args = ['-p', 'controller:watchdog.lockstep_min:=0.0']
        kill_ns = 1_000_000_000
    limit = cfg.controller.stale_periods * period
    n = n_steps(cfg)
    config, extra = write_params(tmp_path, cfg)
    cmd = timed_record(collector, itf.COMMANDS, Float64MultiArray)
    sl = timed_record(collector, itf.SLIDING, JointState)
    gn = timed_record(collector, itf.GAINS, JointState)
    js = timed_record(collector, itf.JOINT_STATES, JointState)
    diags = collector.record_typed(itf.DIAGNOSTICS, DiagnosticArray)
    collector.start()
    procs.node('planner', cfg, config, extra)
    ctrl = procs.node('controller', cfg, config, extra, args)
    plant = procs.node('plant', cfg, config, extra)
    collector.wait_until(lambda: last_stamp(js) >= kill_ns, 30.0,
                         f'the plant to reach t = {kill_ns / NS} s')
    t_kill = time.monotonic()
    plant.signal_group(signal.SIGKILL)
    assert plant.wait(5.0) == -signal.SIGKILL
    collector.wait_until(lambda: any(c[1] and c[0] > t_kill for c in commands(cmd)), OBSERVED_S,
                         'HOLD output after the kill')
    t_obs, _, tau_hold = next(c for c in commands(cmd) if c[1] and c[0] > t_kill)
    assert t_obs - t_kill <= OBSERVED_S
    # the HOLD the kill caused: decided at the earliest a stale limit before the kill (an
    # earlier, spurious one that ended before the kill does not count)
    lvl, msg, v = wait_status(collector, diags, lambda lvl, msg, v: v.get('supervisor') ==
                              'hold' and 'no valid' in msg and
                              float(v['last_hold_monotonic']) >= t_kill - limit - SLACK_S,
                              3.0, 'HOLD on /diagnostics')
    assert lvl == 2
    time.sleep(0.3)                                             # hold a while
    out = [c[0] for c in commands(cmd) if c[1] and c[0] > t_kill]
    hold_dt = np.diff(out)
    # a fresh plant: t = 0 from the initial pose
    t_restart = time.monotonic()
    plant2 = procs.start('plant2', node_command('plant', cfg, config, extra, tmp_path))
    assert plant2.wait(30.0) == 0, plant2.text()[-3000:]
    done = plant2.json_line('plant: done ')
    first_command = done['first_command_s']
    assert done['status'] == 'ok' and done['steps'] == n          # tracked to the end

    def law_steps() -> int:
        return len([s for s in states(sl) if s[0] > t_restart])
    # lockstep: every state of the new plant is answered by the law. Realtime: as many as the
    # host's timing lets the watchdog leave to the law (a late tick is a HOLD, not a fault):
    # the restart itself (RUN again from state 0) is what is judged there
    want_steps = n + 1 if mode == 'lockstep' else 1
    try:
        collector.wait_until(lambda: law_steps() >= want_steps, 5.0,
                             'the states of the new plant answered by the law')
    except AssertionError as exc:
        raise AssertionError(f'{exc}: {law_steps()} of {n + 1}, plant {done}') from None
    assert procs.stop(ctrl) == 0
    report = ctrl.json_line('controller: done ')
    # the HOLD output is the hold torque of the last state the controller measured ('pose':
    # held there, ∫s of the law step on it frozen): that state from the controller's report,
    # its velocity as the collector got it (by now: a reader of a killed writer may get its
    # last samples late, Fast DDS, docs/FAULTS.md)
    # (/diagnostics gives floats to 12 significant digits)
    at = float(v['last_hold_monotonic'])
    hold_ev = min((e for e in report['hold_events'] if abs(e['at'] - at) < 0.01),
                  key=lambda e: abs(e['at'] - at), default=None)
    # the report keeps the first and last 100 HOLD events: wall-clock HOLDs of the new plant
    # (lockstep's plain 3-period deadline on a loaded host) can push the kill's out
    assert hold_ev is not None or report['hold_events_omitted'], (
        'the kill\'s HOLD is not among the reported events', v['last_hold_monotonic'],
        [e['at'] for e in report['hold_events']])
    rel = 1e-12
    if hold_ev is None:
        # then from /diagnostics (12 significant digits: the coasting time to ~10 ns) and the
        # last law step before the kill (the last state the controller measured)
        since = float(v['last_hold_since_state_ms']) / 1e3
        stamp = [s for s in states(sl) if s[0] < t_kill + HOLD_AFTER_KILL_S][-1][1]
        hold_ev = {'stamp_ns': stamp, 'at': at, 'last_state': at - since, 'q': None,
                   'machine_ns': stamp + round(since * 1e9)}
        rel = 1e-6
        print(f"\nthe kill's HOLD is among the {report['hold_events_omitted']} events the "
              'report left out: recomputed from /diagnostics')
    last = next((s for s in states(js) if s[1] == hold_ev['stamp_ns'] and s[0] < t_restart),
                None)
    if last is None:
        # the collector never got that state: a reader of a killed writer may lose its last
        # samples (Fast DDS, docs/FAULTS.md); its velocity is then unknown here
        print(f"\nthe state the HOLD began from ({hold_ev['stamp_ns']} ns) never reached the "
              'test: the HOLD torque is not recomputed')
    else:
        law_before = [s for s in states(sl) if s[1] <= hold_ev['stamp_ns'] and s[0] < t_restart]
        assert hold_ev['q'] is None or tuple(hold_ev['q']) == last[2]
        # no state after it: the nominal model's prediction from it (ControllerCore.hold_coast)
        _, tau_want = hold_start(cfg, hold_ev, last[2], last[3], answer_to(cmd, last[1]),
                                 law_before[-1][3])
        # the HOLD's first output: the first HOLD output received after the kill, unless the
        # output of a HOLD a wall-clock gap began just before the kill came first (a loaded
        # host, lockstep's plain 3-period deadline): then one of those that follow
        outs = [c[2] for c in commands(cmd) if c[1] and t_kill < c[0] < t_restart]
        assert any(o == pytest.approx(tau_want, rel=rel) for o in outs), \
            (tau_hold, tau_want, hold_ev, len(outs))

    # HOLD: when, controller side (the HOLD that was on after the kill, from /diagnostics: a
    # slow machine's spurious HOLDs can push it out of the report's first/last 100 events)
    ev = {'reason': v['last_hold_reason'], 'at': float(v['last_hold_monotonic']),
          'since_state_ms': float(v['last_hold_since_state_ms'])}
    assert ev['reason'].startswith('no valid')
    assert ev['since_state_ms'] <= 1e3 * (limit + SLACK_S), ev
    assert ev['at'] - t_kill <= HOLD_AFTER_KILL_S, ev
    last_rx = [s for s in states(js) if s[0] <= t_kill][-1][0]
    # RUN again: the first law output after the restart
    new = [s for s in states(js) if s[0] > t_restart]
    assert new[0][1] == 0 and new[0][2] == pytest.approx(cfg.plant.initial_position)
    law = [c for c in commands(cmd) if c[0] > t_restart and not c[1]]
    t_first, _, tau_first = law[0]
    tau_last_hold = [c for c in commands(cmd) if c[1] and c[0] < t_first][-1][2]
    old_sl = [s for s in states(sl) if s[0] < t_restart][-1]
    old_gn = [s for s in states(gn) if s[0] < t_restart][-1]
    first_sl = [s for s in states(sl) if s[0] > t_restart][0]
    assert first_sl[1] == 0 and first_sl[2] == (0.0, 0.0, 0.0)        # s = 0 exactly
    want = resumed_torque(cfg, 0, new[0][2], new[0][3], old_sl[3], old_gn[2])
    assert tau_first == pytest.approx(want.tau, rel=1e-12, abs=1e-9)
    jump = np.subtract(tau_first, tau_last_hold)
    # Fast DDS may not deliver the controller's first answers to the new plant for ~2 s
    # (docs/FAULTS.md): the plant then publishes state 0 again and the controller, in HOLD
    # by then, takes it as a restart again; the first restart is the one measured here
    resumed = report['restart_events']
    assert resumed[0]['resynced'] and resumed[0]['stamp_ns'] == 0
    assert resumed[0]['jump'] == pytest.approx(list(jump), rel=1e-9)
    assert report['restarts'] == 1 + done['republished']
    # the jump is the nominal model's step from G0(θ_hold) to τm(θ, θ̇, θ̈d) plus the frozen
    # Ki ∫s (and Ks Φ(0) = 0): the bound of docs/FAULTS.md, here with equality
    bound = (np.abs(np.subtract(want.tau_m, tau_last_hold))
             + np.abs(np.multiply(cfg.controller.ki, old_sl[3])))
    assert np.all(np.abs(jump) <= bound + 1e-6), (jump, bound)
    if mode == 'lockstep':
        # exactly one answer per state also across HOLD and restart: state k+1 of the new
        # plant holds the torque the controller answered to state k
        # exactly one answer per state also across HOLD and restart: state k+1 of the new
        # plant holds the torque the controller answered to state k; an answer lost by the
        # middleware (then state k is published again) is the only law output skipped
        seen_t: set[int] = set()
        eff = [s[4] for s in new if s[1] > 0 and not (s[1] in seen_t or seen_t.add(s[1]))]
        assert len(eff) == n
        i = skipped = 0
        for e in eff:
            while law[i][2] != e:
                i += 1
                skipped += 1
            i += 1
        assert skipped == done['republished'] and done['ignored'] == 0
        # spurious HOLDs in wall time before the kill left the run exact: the first
        # plant's states are the offline run's
        log, _ = simulate(cfg)
        first = [s for s in states(js) if s[0] < t_kill]
        seen: set[int] = set()
        q1 = []
        for s in first:
            if s[1] not in seen:
                seen.add(s[1])
                q1.append(s[2])
        np.testing.assert_array_equal(np.array(q1), log.q[:len(q1)])
    spurious = [e for e in report['hold_events'] if e['at'] < t_kill - 0.001]
    n_spurious = f'{len(spurious)}' + (f' (+{report["hold_events_omitted"]} not listed)'
                                       if report['hold_events_omitted'] else '')
    # tracking after the restart: |s| over the last quarter of the new run against a fresh
    # run of the same configuration (offline, same arithmetic); the restarted law keeps the
    # Ks it had adapted (ASMC) and runs on a shared host's clock, a fresh one starts at Ks0:
    # within 3x (measured up to 2.07x on the stick, realtime, 99 % on time), a loop that
    # does not track is off by orders of magnitude
    s_end = np.abs([s[2] for s in states(sl) if s[0] > t_restart][-n // 4:]).max(axis=0)
    fresh, _ = simulate(cfg)
    s_fresh = np.abs(fresh.s[-n // 4:]).max(axis=0)
    tracks = bool(np.all(s_end <= 3.0 * s_fresh + 0.01))
    if mode == 'lockstep':
        # realtime tracking is the host's figure (a realtime loop whose commands come late
        # does not track, restart or not: measured with two CPU hogs, once 10 rad/s on the
        # bucket), printed below; lockstep's does not depend on the host
        assert tracks, (s_end, s_fresh, done['on_time'])
    print_table(f'plant killed and restarted ({mode}, period {1e3 * period:g} ms, '
                f'{cfg.controller.law}, stale limit {1e3 * limit:g} ms):', [
                    ('controller: last valid state -> HOLD',
                     f'{ev["since_state_ms"]:.2f} ms'),
                    ('SIGKILL -> HOLD (controller)', f'{1e3 * (ev["at"] - t_kill):.2f} ms'),
                    ('SIGKILL -> first HOLD output received',
                     f'{1e3 * (t_obs - t_kill):.2f} ms'),
                    ('last state received -> first HOLD output received',
                     f'{1e3 * (t_obs - last_rx):.2f} ms'),
                    ('HOLD output interval mean / max',
                     f'{1e3 * hold_dt.mean():.2f} / {1e3 * hold_dt.max():.2f} ms'
                     if len(hold_dt) else
                     # Fast DDS #5469: delivery held back after the SIGKILL (see OBSERVED_S)
                     f'n/a ({len(out)} received in the 0.3 s held)'),
                    ('HOLDs before the kill (wall-clock gaps > limit)', n_spurious),
                    ('restart: plant start -> first law output received',
                     f'{t_first - t_restart:.2f} s'),
                    ('restart: states 0 published again (lost answers)',
                     f'{done["republished"]}'),
                    ('restart: state 0 -> first command at the plant (realtime)',
                     'lockstep: n/a' if first_command is None else f'{first_command:.3f} s'),
                    ('torque jump last HOLD -> first law output [N m]',
                     '[' + ', '.join(f'{x:.1f}' for x in jump) + ']'),
                    ('  bound |tau_m - G0(q_hold)| + Ki |int s| [N m]',
                     '[' + ', '.join(f'{x:.1f}' for x in bound) + ']'),
                    ('max |s| over the last quarter of the new run [rad/s]',
                     '[' + ', '.join(f'{x:.3g}' for x in s_end) + ']'),
                    ('  the same for a fresh run (offline) [rad/s]',
                     '[' + ', '.join(f'{x:.3g}' for x in s_fresh) + ']'),
                    ('  within 3x of it (asserted in lockstep)', str(tracks)),
                    ('restart: states of the new plant answered by the law',
                     f'{law_steps()} of {n + 1} ({100 * done["on_time"]:.1f} % on time)')])


# -- the whole loop: bad input while it runs ----------------------------------------------------
def _offline_match(cfg, js: Timed, cmd: Timed) -> None:
    """The plant's states and the controller's answers are the offline run's, bit for bit."""
    log, _ = simulate(cfg)
    seen: set[int] = set()
    q = []
    for _, t, p, v, e in states(js):
        if t in seen or len(p) != 3 or not all(math.isfinite(x) for x in p + v) or \
                t > log.t_ns[-1]:
            continue
        seen.add(t)
        q.append(p)
    np.testing.assert_array_equal(np.array(q), log.q)
    tau = [c[2] for c in commands(cmd) if not c[1] and len(c[2]) == 3
           and all(math.isfinite(x) for x in c[2])]
    np.testing.assert_array_equal(np.array(tau), log.tau)


@pytest.mark.slow
def test_bad_input_into_running_loop(procs, collector):
    """States, commands and trajectories that must be refused, into a running lockstep loop:
    all counted, none used, the loop not blocked (a 10^6-point trajectory, 104 MB, is
    refused from its point count before being deserialised) and the run exact."""
    from excavator_control.nodes.common import LATCHED_QOS, PROGRESS_QOS
    from std_msgs.msg import UInt64
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    JointState, Float64MultiArray, DiagnosticArray, _ = _types()
    cfg = load_preset('paper_smc', {'loop.duration': 3.0})
    js = timed_record(collector, itf.JOINT_STATES, JointState)
    cmd = timed_record(collector, itf.COMMANDS, Float64MultiArray)
    diags = collector.record_typed(itf.DIAGNOSTICS, DiagnosticArray)
    js_pub = collector.publisher(JointState, itf.JOINT_STATES)
    cmd_pub = collector.publisher(Float64MultiArray, itf.COMMANDS)
    traj_pub = collector.node.create_publisher(JointTrajectory, itf.TRAJECTORY, LATCHED_QOS)
    huge = trajectory_cdr(1_000_000)
    # the collector's progress holds the loop at state 300 until the test's publishers have
    # matched, then lets it run to the end (a 3 s run, not one long enough for the slowest
    # host); the input goes 100 states after the release (the wait's wall-clock HOLD over)
    progress = collector.node.create_publisher(UInt64, itf.progress_topic('collector'),
                                               PROGRESS_QOS)
    progress.publish(UInt64(data=0))
    collector.start()
    config, extra = write_params(procs.tmp, cfg)
    nodes = {name: procs.node(name, cfg, config, extra,
                              ['-p', 'plant:sync.recorder_lag:=300'] if name == 'plant' else [])
             for name in ('planner', 'controller', 'plant')}
    collector.wait_until(lambda: len(js) >= 301, 30.0, 'the loop to run')
    collector.wait_until(lambda: matched(collector, js_pub, itf.JOINT_STATES, 'controller')
                         and matched(collector, cmd_pub, itf.COMMANDS, 'plant')
                         and matched(collector, traj_pub, itf.TRAJECTORY, 'controller'), 10.0,
                         'test publishers to match')
    progress.publish(UInt64(data=n_steps(cfg) + 1))           # run on, to the end
    collector.wait_until(lambda: len(js) >= 401, 30.0, 'the loop to run on')
    assert nodes['plant'].returncode is None, 'the loop ended before the test input'
    future = 60 * NS
    for m in (js_msg(future, (math.nan, -0.6, -1.2), (0.0,) * 3),
              js_msg(future, (0.1, -0.6, -1.2), (math.inf, 0.0, 0.0)),
              js_msg(future, (0.0,) * 3, (0.0,) * 3, names=('a', 'b', 'c')),
              js_msg(future, (0.0,) * 4, (0.0,) * 4, names=JOINTS + ('swing_joint',)),
              js_msg(future, (0.0,) * 2, (0.0,) * 3),
              js_msg(0, (0.1, -0.6, -1.2), (0.0,) * 3)):                  # backwards
        js_pub.publish(m)
    js_pub.publish(b'\x00\x01\x00\x00 not a JointState')
    for data in ([math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [1.0, 2.0], [1.0, 2.0, 3.0, 4.0]):
        cmd_pub.publish(Float64MultiArray(data=data))
    cmd_pub.publish(b'\x00\x01\x00\x00\x07')                               # malformed
    t_huge = time.monotonic()
    traj_pub.publish(huge)
    t_sent = time.monotonic()
    lvl, msg, v = wait_status(collector, diags, lambda lvl, msg, v: v.get(
        'rejected_trajectory') == '1', 10.0, 'the oversized trajectory refused')
    bad = JointTrajectory(joint_names=list(JOINTS), points=[JointTrajectoryPoint(
        positions=[math.nan, 0.0, 0.0], velocities=[0.0] * 3, accelerations=[0.0] * 3)])
    traj_pub.publish(bad)
    assert nodes['plant'].wait(60) == 0, nodes['plant'].text()[-3000:]
    plant = nodes['plant'].json_line('plant: done ')
    assert plant['status'] == 'ok' and plant['steps'] == n_steps(cfg)
    assert plant['rejected'] == {'non_finite': 2, 'lengths': 2, 'malformed': 1}
    # the 4-joint state (an extra joint is ignored) 60 s ahead: a stamp jump
    want = {'non_finite': 2, 'names': 1, 'stamp_jump': 1, 'lengths': 1, 'backwards': 1,
            'malformed': 1, 'trajectory': 2}
    wait_status(collector, diags, lambda lvl, msg, v: all(
        v.get(f'rejected_{k}') == str(n) for k, n in want.items()), 5.0, 'rejection counts')
    assert procs.stop(nodes['controller']) == 0
    text = nodes['controller'].text()
    report = nodes['controller'].json_line('controller: done ')
    # a state left unanswered for sync.republish (2 s: the 104 MB message can stall a loaded
    # machine that long) is sent again; the controller refuses a copy it already answered
    rejected = dict(report['rejected'])
    assert rejected.pop('duplicate', 0) <= plant['republished'], (report, plant)
    assert rejected == want and report['trajectories'] == 1
    assert 'more than the limit 100000' in text     # (the second: same key, log throttled)
    refused_ms = float(text.split('more than the limit 100000 (')[1].split('refused in ')[1]
                       .split(' ms')[0])
    _offline_match(cfg, js, cmd)
    stalls = [round(e['since_state_ms'], 1) for e in report['hold_events']]
    print_table('bad input into a running lockstep loop (paper_smc):', [
        ('10^6-point trajectory (104 MB): refused in (controller)', f'{refused_ms:.3f} ms'),
        ('  publish call in the test process', f'{1e3 * (t_sent - t_huge):.1f} ms'),
        ('  plant: longest wait for an answer in the run',
         f'{plant["answer_latency_max_ms"]:.1f} ms'),
        ('  controller HOLDs (lockstep_min 50 ms): ms after last state', f'{stalls}'),
        ('rejected by the controller', str(report['rejected'])),
        ('rejected by the plant', str(plant['rejected'])),
        ('plant: states published again (unanswered 2 s)', str(plant['republished'])),
        ('run', 'completed, states and commands bit-identical to offline')])


# -- the whole loop: emergency stop and bad parameters mid-run -----------------------------------
def test_estop_and_bad_parameters_mid_run(procs, collector):
    """Realtime loop: /emergency_stop true -> HOLD output at once and every state answered
    with the hold torque (law frozen); bad parameter sets refused with reasons meanwhile;
    false -> RUN on the next state, re-synchronised (s = 0)."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    JointState, Float64MultiArray, DiagnosticArray, Bool = _types()
    period = 0.004
    # no soil: the simulated soil force is a function of time along the planned line, so it
    # keeps pushing a held arm (gravity HOLD does not resist it: measured offline, the bucket
    # spins up to the plant's 50 rad/s limit 0.7 s into a HOLD at t = 0.6 s; docs/FAULTS.md)
    cfg = load_preset('paper_smc', {'loop.mode': 'realtime', 'loop.period': period,
                                    'loop.duration': 3.0, 'soil.form': 'none'})
    js = timed_record(collector, itf.JOINT_STATES, JointState)
    cmd = timed_record(collector, itf.COMMANDS, Float64MultiArray)
    sl = timed_record(collector, itf.SLIDING, JointState)
    gn = timed_record(collector, itf.GAINS, JointState)
    diags = collector.record_typed(itf.DIAGNOSTICS, DiagnosticArray)
    estop = collector.publisher(Bool, ESTOP)
    client = AsyncParameterClient(collector.node, 'controller')
    collector.start()
    nodes = procs.loop(cfg)
    collector.wait_until(lambda: last_stamp(js) >= 600_000_000, 30.0, 'the loop to run')
    collector.wait_until(lambda: matched(collector, estop, ESTOP, 'controller'), 5.0, 'estop')
    assert client.wait_for_services(timeout_sec=10.0)
    t_on = time.monotonic()
    estop.publish(Bool(data=True))
    collector.wait_until(lambda: any(c[1] and c[0] > t_on for c in commands(cmd)), 1.0,
                         'HOLD output after the emergency stop')
    t_hold, _, tau_hold = next(c for c in commands(cmd) if c[1] and c[0] > t_on)
    lvl, msg, v = wait_status(collector, diags, lambda lvl, msg, v: v.get('estop') == 'True',
                              2.0, 'estop on /diagnostics')
    assert lvl == 2 and msg == 'HOLD: emergency stop' and v['supervisor'] == 'hold'

    # meanwhile: bad parameter sets are refused, with the reason
    def result(fut):
        collector.wait_until(fut.done, 10.0, 'the parameter service')
        return fut.result()

    def set_one(name, value):
        return result(client.set_parameters([Parameter(name, value=value)])).results[0]
    refused = []
    for name, value, needle in (
            ('kp', [-1.0, 100.0, 100.0], 'controller.kp[0]: must be >= 0.0'),
            ('ks', 'abc', 'type'),
            ('lambda_', [1.0, 2.0], 'expected 3 values'),
            ('stale_periods', 0, 'out of range. min: 1'),
            ('hold_output', 'brake', "must be one of ['pose', 'gravity', 'zero', 'silent']"),
            ('loop.period', 0.002, 'read-only'),
            ('kq', [1.0, 1.0, 1.0], 'undeclared parameter')):
        r = set_one(name, value)
        assert not r.successful and needle.lower() in r.reason.lower(), (name, r.reason)
        refused.append((name, r.reason))
    r = result(client.set_parameters_atomically([
        Parameter('position_min', value=[1.0, 1.0, 1.0]),
        Parameter('position_max', value=[0.5, 0.5, 0.5])])).result
    assert not r.successful and 'position_min must be below position_max' in r.reason
    r = result(client.set_parameters_atomically([Parameter('kp', value=[1.0, 1.0, 1.0]),
                                                 Parameter('ki', value=[-1.0, 0.0, 0.0])]))
    assert not r.result.successful and 'controller.ki' in r.result.reason
    got = result(client.get_parameters(['kp'])).values[0].double_array_value
    assert list(got) == list(cfg.controller.kp)                     # all or none
    assert set_one('kp', [50, 50, 50]).successful                   # integers: converted
    t_end = time.monotonic()
    # in HOLD: every state answered with the hold torque of its pose, the law not stepped
    during = [c for c in commands(cmd) if t_hold + 0.01 < c[0] < t_end and not c[1]]
    in_hold = [s for s in states(js) if t_on - 0.02 < s[0] < t_end]
    assert len(during) > 0.5 * (t_end - t_hold) / period
    assert not [s for s in states(sl) if t_hold + 0.01 < s[0] < t_end]
    t_off = time.monotonic()
    estop.publish(Bool(data=False))
    collector.wait_until(lambda: any(s[0] > t_off for s in states(sl)), 1.0, 'RUN again')
    t_run, stamp, s_res, _, _ = next(s for s in states(sl) if s[0] > t_off)
    assert s_res == (0.0, 0.0, 0.0)                                  # re-synchronised
    assert t_run - t_off <= 0.1
    assert nodes['plant'].wait(30) == 0, nodes['plant'].text()[-3000:]
    done = nodes['plant'].json_line('plant: done ')
    assert done['status'] == 'ok'
    assert procs.stop(nodes['controller']) == 0
    report = nodes['controller'].json_line('controller: done ')
    # the HOLD output at the stop: the nominal model's prediction from the last state (as the
    # report names it) under its answer, held there ('pose', ∫s frozen); every state in HOLD
    # answered with the hold torque at that state
    ev = next(e for e in report['hold_events'] if e['reason'] == 'emergency stop')
    last = next(s for s in states(js) if s[1] == ev['stamp_ns'])
    integral = [s for s in states(sl) if s[1] <= ev['stamp_ns']][-1][3]
    hold, first = hold_start(cfg, ev, last[2], last[3], answer_to(cmd, last[1]), integral)
    assert tau_hold == pytest.approx(first, rel=1e-12), (tau_hold, first, ev)
    poses = [hold.hold_torque(s[2], s[3], s[1]) for s in in_hold]
    for c in during:
        assert any(c[2] == pytest.approx(h, rel=1e-12) for h in poses), c
    # the first law output after the release, computed here from the frozen ∫s and Ks
    cfg2 = cfg.with_overrides({'controller.kp': [50.0, 50.0, 50.0]})
    q, qd = next((s[2], s[3]) for s in states(js) if s[1] == stamp)
    old_sl = [s for s in states(sl) if s[0] < t_hold][-1]          # the last law step
    old_gn = [s for s in states(gn) if s[0] < t_hold][-1]
    want = resumed_torque(cfg2, stamp, q, qd, old_sl[3], old_gn[2])
    after = [c for c in commands(cmd) if c[0] > t_off and not c[1]]
    i = next(i for i, c in enumerate(after) if c[2] == pytest.approx(want.tau, rel=1e-12))
    before = [c for c in commands(cmd) if c[0] <= after[i][0]][:-1]
    jump = np.subtract(after[i][2], report_hold := before[-1][2])
    # the release's resume (not necessarily the last: a slow machine may HOLD again later)
    resume = next(e for e in report['resume_events'] if e['stamp_ns'] == stamp)
    assert resume['resynced'] and not resume['restart']
    assert resume['jump'] == pytest.approx(list(jump), rel=1e-9)
    bound = (np.abs(np.subtract(want.tau_m, report_hold))
             + np.abs(np.multiply(cfg.controller.ki, old_sl[3])))
    assert np.all(np.abs(jump) <= bound + 1e-6)
    title = f'emergency stop mid-run (realtime, period {1e3 * period:g} ms, paper_smc, no soil):'
    print_table(title, [
        ('estop true -> first HOLD output received', f'{1e3 * (t_hold - t_on):.2f} ms'),
        ('states answered with the hold torque in HOLD', f'{len(during)}'),
        ('estop false -> first law step received (s = 0)', f'{1e3 * (t_run - t_off):.2f} ms'),
        ('torque jump last hold torque -> first law output [N m]',
         '[' + ', '.join(f'{x:.1f}' for x in jump) + ']'),
        ('  bound |tau_m - G0(q_hold)| + Ki |int s| [N m]',
         '[' + ', '.join(f'{x:.1f}' for x in bound) + ']'),
        ('parameter sets refused (reasons)', f'{len(refused) + 2}')]
        + [(f'  {name}', reason[:70]) for name, reason in refused])


# -- the whole loop: SIGINT / SIGTERM of each node, with the recorder ---------------------------
#: exit status of each node when stopped by SIGINT/SIGTERM mid-run (plant: 130 = interrupted
#: before its last state; 0 once the run is complete)
STOP_CODES = {'planner': 0, 'controller': 0, 'plant': 130, 'recorder': 0}


def _bag_counts(bag: Path) -> tuple[dict[str, int], int]:
    """Messages per topic and the number of HOLD outputs among the commands."""
    from rosbags.highlevel import AnyReader
    from excavator_control.messages import bagio
    counts: dict[str, int] = {}
    hold = 0
    with AnyReader([bag], default_typestore=bagio.TYPESTORE) as reader:
        for conn, _, data in reader.messages():
            counts[topic_key(conn.topic)] = counts.get(topic_key(conn.topic), 0) + 1
            if topic_key(conn.topic) == topic_key(itf.COMMANDS) and is_hold_output(bytes(data)):
                hold += 1
    return counts, hold


@pytest.mark.slow
@pytest.mark.parametrize('sig, order, mode', [
    (signal.SIGINT, ('controller', 'plant', 'planner', 'recorder'), 'lockstep'),
    (signal.SIGTERM, ('plant', 'controller', 'planner', 'recorder'), 'realtime')],
    ids=['SIGINT-lockstep', 'SIGTERM-realtime'])
def test_signals_clean_exit_bag_readable(procs, tmp_path, sig, order, mode):
    """Each node stopped mid-run by a signal exits with its documented code, printing its
    report; the recorder closes a readable bag with everything published up to then, and
    every answered state has all four controller messages (nothing half-published)."""
    from excavator_control.analysis import load_run
    over = {} if mode == 'lockstep' else {'loop.mode': 'realtime', 'loop.period': 0.004}
    cfg = load_preset('paper_smc', over)
    config, extra = write_params(tmp_path, cfg, recorders=('recorder',))
    # the recorder first, as the launcher does (its readers must match before the loop starts)
    nodes = {'recorder': procs.start('recorder', node_command('recorder', cfg, config, extra,
                                                              tmp_path))}
    for name in ('planner', 'controller', 'plant'):
        nodes[name] = procs.node(name, cfg, config, extra)

    def progress() -> int:
        lines = [x for x in nodes['plant'].text().splitlines() if x.startswith('plant: progress')]
        return int(lines[-1].split()[2].split('/')[0]) if lines else 0

    def mid_run() -> bool:
        assert nodes['plant'].returncode is None, nodes['plant'].text()[-2000:]
        return progress() >= n_steps(cfg) // 5
    wait_for(mid_run, 30.0, 'the plant a fifth into the run', poll=0.02)
    exits = []
    for name in order:
        t0 = time.monotonic()
        nodes[name].signal_group(sig)
        rc = nodes[name].wait(10.0)
        exits.append((name, rc, time.monotonic() - t0))
        assert rc == STOP_CODES[name], (name, rc, nodes[name].text()[-2000:])
        time.sleep(0.3)
    plant = nodes['plant'].json_line('plant: done ')
    ctrl = nodes['controller'].json_line('controller: done ')
    assert plant['status'] == 'interrupted'
    assert 'Traceback' not in ''.join(p.text() for p in nodes.values())
    counts, hold = _bag_counts(tmp_path / 'bag')
    answered = ctrl['answered']
    assert counts[topic_key(itf.JOINT_STATES)] == plant['states']    # everything up to the fault
    assert counts[topic_key(itf.SOIL)] == plant['states']
    for topic in (itf.REFERENCE, itf.SLIDING, itf.GAINS):          # nothing half-published
        assert counts[topic] == answered, topic
    assert counts[topic_key(itf.COMMANDS)] - hold == answered + ctrl['hold_answered']
    assert hold == ctrl['hold_output_published']
    run = load_run(tmp_path / 'bag')
    assert len(run) == answered and np.all(np.isfinite(run.q))
    print_table(f'{signal.Signals(sig).name} of each node ({mode}), in this order:',
                [(f'{name}: exit {rc}', f'{1e3 * dt:.0f} ms') for name, rc, dt in exits] + [
                    ('bag: states / answered / HOLD outputs',
                     f'{counts[topic_key(itf.JOINT_STATES)]} / {answered} / {hold}'),
                    ('load_run: rows', f'{len(run)}')])


# -- one hostile message into a running `excavator run` ---------------------------------------
#: the runs of this section: paper_smc, lockstep unless said otherwise, 3 s of plant time
#: (``loop.duration``), injected at t ≈ 2 s of plant time (read from /clock)
DURATION = 3.0
REPLAY = Path(__file__).parent / 'clients' / 'replay.py'


class ExcavatorRun:
    """One ``excavator run`` in its own session (stdout in ``<tmp>/excavator.out``); closed by
    the ``excavator`` fixture: its process group and the nodes in its ``logs/pids.json``."""

    def __init__(self, tmp: Path, args: list[str], name: str = 'run') -> None:
        self.out = tmp / name
        self.stdout = tmp / f'{name}.out'
        with open(self.stdout, 'w') as fh:
            self.popen = subprocess.Popen(
                EXCAVATOR + ['run', *args, '--no-progress', '--out', str(self.out)],
                env=node_env(tmp), stdout=fh, stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL, start_new_session=True)

    def text(self) -> str:
        try:
            return self.stdout.read_text(errors='replace')
        except OSError:
            return ''

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f'excavator run did not finish within {timeout} s:\n'
                                 f'{self.text()[-3000:]}') from None

    def alive(self) -> None:
        assert self.popen.poll() is None, f'excavator run ended early:\n{self.text()[-3000:]}'

    def summary(self) -> dict:
        return json.loads((self.out / 'summary.json').read_text())

    def logs(self) -> dict[str, str]:
        return {p.stem: p.read_text(errors='replace')
                for p in sorted((self.out / 'logs').glob('*.log'))}

    def pids(self) -> dict[str, int]:
        return json.loads((self.out / 'logs' / 'pids.json').read_text())

    def close(self) -> None:
        reap_excavator(self.popen, self.out)


@pytest.fixture
def excavator(tmp_path):
    started: list[ExcavatorRun] = []

    def start(*args: str, name: str = 'run') -> ExcavatorRun:
        r = ExcavatorRun(tmp_path, list(args), name)
        started.append(r)
        return r
    try:
        yield start
    finally:
        for r in started:
            r.close()


def run_args(mode: str = 'lockstep', duration: float = DURATION, *sets: str) -> list[str]:
    out = ['--preset', 'paper_smc', '--mode', mode, '--set', f'loop.duration={duration}']
    for s in sets:
        out += ['--set', s]
    return out


class SimClock:
    """The plant's time as the test's collector receives it on /clock."""

    def __init__(self, col: Collector) -> None:
        from rosgraph_msgs.msg import Clock
        self.col = col
        self.msgs = col.record_typed(itf.CLOCK, Clock)

    def now_ns(self) -> int:
        if not self.msgs:
            return -1
        c = self.msgs[-1].clock
        return c.sec * NS + c.nanosec

    def wait(self, t_s: float, run: ExcavatorRun, timeout: float = 60.0) -> int:
        """Wait until the plant's time is >= t_s; returns it (ns)."""
        def reached() -> bool:
            run.alive()
            return self.now_ns() >= t_s * NS
        wait_for(reached, timeout, f'plant time {t_s} s', poll=0.002)
        return self.now_ns()


def wait_matched(col: Collector, pub, topic: str, nodes: Sequence[str], run: ExcavatorRun,
                 timeout: float = 30.0) -> None:
    def subscribed() -> bool:
        run.alive()
        return all(matched(col, pub, topic, n) for n in nodes)
    wait_for(subscribed, timeout, f'{nodes} to subscribe to {topic}')


def cdr(msg) -> bytes:
    """CDR of a message. rclpy's serialize_message leaves padding (and the 4-12 bytes it adds at
    the end) uninitialised: two calls may differ, so an injected message is serialised once
    and those bytes are published and looked for."""
    from rclpy.serialization import serialize_message
    return bytes(serialize_message(msg))


def joint_state_cdr(sec: int, nanosec: int, q=(0.1, -0.6, -1.2), qd=(0.0, 0.0, 0.0),
                    names=JOINTS, effort=()) -> bytes:
    """A JointState as CDR with any (sec, nanosec), also outside builtin_interfaces/Time's
    range (rclpy refuses to build one with sec < 0: the bytes are patched)."""
    from sensor_msgs.msg import JointState
    m = JointState(name=list(names), position=list(q), velocity=list(qd), effort=list(effort))
    data = bytearray(cdr(m))
    struct.pack_into('<iI', data, 4, sec, nanosec)
    return bytes(data)


def vector3_stamped_cdr(sec: int, nanosec: int) -> bytes:
    from geometry_msgs.msg import Vector3Stamped
    data = bytearray(cdr(Vector3Stamped()))
    struct.pack_into('<iI', data, 4, sec, nanosec)
    return bytes(data)


def header_ns(data: bytes) -> int:
    sec, nsec = struct.unpack_from('<iI', data, 4)
    return sec * NS + nsec


def topic_key(topic: str) -> str:
    """A topic name without its leading '/' (the bag holds the resolved names, the interface
    table may hold relative ones)."""
    return topic.lstrip('/')


def bag_messages(bag: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Every message of a bag: topic (:func:`topic_key`) -> [(log time, CDR)] in the
    reader's order."""
    from rosbags.highlevel import AnyReader
    from excavator_control.messages import bagio
    out: dict[str, list[tuple[int, bytes]]] = {}
    with AnyReader([bag], default_typestore=bagio.TYPESTORE) as reader:
        for conn, t, data in reader.messages():
            out.setdefault(topic_key(conn.topic), []).append((t, bytes(data)))
    return out


def _order_key(topic: str):
    if topic == topic_key(itf.COMMANDS):
        return lambda d: codec.answer_stamp(d)
    stamped = (itf.JOINT_STATES, itf.REFERENCE, itf.SLIDING, itf.GAINS, itf.SOIL)
    if topic in {topic_key(t) for t in stamped}:
        return header_ns
    return None


def offline_bag(tmp: Path, cfg_sets: Sequence[str]) -> Path:
    """``excavator offline`` of the same preset and overrides; its bag."""
    from excavator_control.tools.cli import main
    args = ['offline', '--preset', 'paper_smc', '--out', str(tmp / 'offline')]
    for s in cfg_sets:
        args += ['--set', s]
    assert main(args) == 0
    return tmp / 'offline' / 'bag'


def _string_text(data: bytes) -> str:
    n = struct.unpack_from('<I', data, 4)[0]
    return bytes(data[8:8 + n - 1]).decode()


def assert_bag_is_offline(bag: Path, offline: Path, injected: dict[str, list[bytes]],
                          until_ns: int | None = None, extra_plans: int = 0) -> dict[str, int]:
    """The recorded bag holds, per topic, exactly the CDR of the offline run's bag, once the
    test's injected messages are taken out (each one, if the recorder wrote it) — and, for
    commands, the controller's HOLD output (counted, returned). ``until_ns``: compare the
    per-step topics only up to this stamp (exclusive)."""
    got, want = bag_messages(bag), bag_messages(offline)
    assert set(got) == set(want), (sorted(got), sorted(want))
    injected = {topic_key(t): v for t, v in injected.items()}
    extra = {'hold_output': 0, 'injected_in_bag': 0}
    for topic, rows in want.items():
        g = [d for _, d in got[topic]]
        for data in injected.get(topic, ()):
            if data in g:
                g.remove(data)
                extra['injected_in_bag'] += 1
        if topic == topic_key(itf.COMMANDS):
            extra['hold_output'] += sum(is_hold_output(d) for d in g)
            g = [d for d in g if not is_hold_output(d)]
        w = [d for _, d in rows]
        if topic == topic_key(itf.CONTROLLER_TRAJECTORY) and extra_plans:
            assert len(g) == len(w) + extra_plans, (topic, len(g), len(w))
            g = g[:len(w)]                    # the plans in effect before the injected ones
        if topic in (topic_key(itf.CONTROLLER_CONFIG), topic_key(itf.PLANT_CONFIG)):
            # a std_msgs/String: rclpy's serialiser leaves the bytes after the text as they
            # happen to be, rosbags' writes zeros; the text must be the same
            g, w = [_string_text(d) for d in g], [_string_text(d) for d in w]
        key = _order_key(topic)
        if key is not None:
            g.sort(key=key)
            w.sort(key=key)
            if until_ns is not None:
                g = [d for d in g if key(d) < until_ns]
                w = [d for d in w if key(d) < until_ns]
        assert len(g) == len(w), (topic, len(g), len(w))
        bad = [i for i, (a, b) in enumerate(zip(g, w)) if a != b]
        assert not bad, f'{topic}: {len(bad)} of {len(w)} messages differ, first at {bad[0]}'
    return extra


def assert_no_traceback(run: ExcavatorRun) -> None:
    for name, text in run.logs().items():
        assert 'Traceback' not in text, f'{name}.log:\n{text[-3000:]}'
    assert 'Traceback' not in run.text(), run.text()[-3000:]


def assert_run_ok(run: ExcavatorRun, timeout: float = 120.0) -> dict:
    """The run completed: exit 0, status ok, every node exited 0, the plant ran every step
    (not diverged), no traceback in any log. Returns the summary."""
    rc = run.wait(timeout)
    s = run.summary()
    assert rc == 0 and s['status'] == 'ok', (rc, s.get('error'), run.text()[-3000:])
    assert all(c == 0 for c in s['exit_codes'].values()), s['exit_codes']
    plant = s['plant']
    assert plant['status'] == 'ok' and plant['steps'] == round(s['duration'] / s['period']), \
        plant
    assert_no_traceback(run)
    return s


def log_times_monotonic(bag: Path) -> dict[str, tuple[int, int]]:
    """Per stamped per-step topic: the log times in the order of the plant's stamps are
    non-decreasing (the recorder logs at receive time); returns (first, last) log time."""
    span = {}
    for topic, rows in bag_messages(bag).items():
        key = _order_key(topic)
        if key is None:
            continue
        ordered = sorted((key(d), t) for t, d in rows if (key(d) or -1) >= 0)
        times = [t for _, t in ordered]
        assert all(b >= a for a, b in zip(times, times[1:])), topic
        span[topic] = (times[0], times[-1])
    return span


@pytest.mark.slow
def test_negative_stamps_rejected_by_the_controller_recorded_by_the_recorder(
        collector, excavator, tmp_path):
    """a JointState with stamp.sec = -1 on /joint_states, and sec = -1 on the other
    stamped topics the recorder records (soil force, reference): the controller rejects the
    state ('stamp'), the recorder records on, the run completes with the bag of the offline
    run (bit for bit, the injected messages aside), log times monotonic per topic."""
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState
    clock = SimClock(collector)
    js_pub = collector.publisher(JointState, itf.JOINT_STATES)
    soil_pub = collector.publisher(Vector3Stamped, itf.SOIL)
    ref_pub = collector.publisher(JointState, itf.REFERENCE)
    collector.start()
    run = excavator(*run_args())
    wait_matched(collector, js_pub, itf.JOINT_STATES, ('controller', 'recorder'), run)
    wait_matched(collector, soil_pub, itf.SOIL, ('recorder',), run)
    wait_matched(collector, ref_pub, itf.REFERENCE, ('recorder',), run)
    at = clock.wait(2.0, run)
    bad_js = joint_state_cdr(-1, 0)
    bad_soil = vector3_stamped_cdr(-1, 5)
    bad_ref = joint_state_cdr(-2 ** 31, 999_999_999)
    js_pub.publish(bad_js)
    soil_pub.publish(bad_soil)
    ref_pub.publish(bad_ref)
    s = assert_run_ok(run)
    ctrl = s['controller']
    assert ctrl['rejected'] == {'stamp': 1}, ctrl['rejected']
    assert s['recording']['complete'], s['recording']
    extra = assert_bag_is_offline(
        run.out / 'bag', offline_bag(tmp_path, [f'loop.duration={DURATION}']),
        {itf.JOINT_STATES: [bad_js], itf.SOIL: [bad_soil], itf.REFERENCE: [bad_ref]})
    span = log_times_monotonic(run.out / 'bag')
    first = min(a for a, _ in span.values())
    last = max(b for _, b in span.values())
    # the bag's time axis is the run's, not a stamp's: 3 s of plant time (sim time in
    # lockstep) or the run's wall time
    assert 0 <= last - first <= (s['timing']['wall_s'] + 1.0) * NS, (first, last)
    print_table('negative stamps at t = 2 s (lockstep, paper_smc 3 s):', [
        ('injected at plant time', f'{at / NS:.3f} s'),
        ('controller rejected', str(ctrl['rejected'])),
        ('injected messages written to the bag', f'{extra["injected_in_bag"]} of 3'),
        ('HOLD outputs in the bag', str(extra['hold_output'])),
        ('bag time axis (first..last log time of the per-step topics)',
         f'{(last - first) / NS:.3f} s'),
        ('run', 'ok, bag = offline bag (bit for bit)')])


def test_future_stamps_rejected_lockstep_run_exact(collector, excavator, tmp_path):
    """Lockstep: valid JointStates stamped 1 s, 100 s and 68 years ahead are rejected
    as 'stamp_jump' (never integrated), nanosec = 2^32 - 1 as 'stamp'; the run is the offline
    run, bit for bit."""
    from sensor_msgs.msg import JointState
    clock = SimClock(collector)
    js_pub = collector.publisher(JointState, itf.JOINT_STATES)
    collector.start()
    run = excavator(*run_args())
    wait_matched(collector, js_pub, itf.JOINT_STATES, ('controller', 'recorder'), run)
    at = clock.wait(2.0, run)
    sec = at // NS
    injected = [joint_state_cdr(sec + 1, 0), joint_state_cdr(sec + 100, 0),
                joint_state_cdr(2 ** 31 - 1, 999_999_999), joint_state_cdr(sec, 2 ** 32 - 1)]
    for data in injected:
        js_pub.publish(data)
    s = assert_run_ok(run)
    ctrl = s['controller']
    assert ctrl['rejected'] == {'stamp_jump': 3, 'stamp': 1}, ctrl['rejected']
    assert s['recording']['complete'], s['recording']
    extra = assert_bag_is_offline(run.out / 'bag',
                                  offline_bag(tmp_path, [f'loop.duration={DURATION}']),
                                  {itf.JOINT_STATES: injected})
    print_table('far-future stamps at t = 2 s (lockstep, paper_smc 3 s):', [
        ('injected at plant time', f'{at / NS:.3f} s'),
        ('controller rejected', str(ctrl['rejected'])),
        ('injected messages written to the bag', f'{extra["injected_in_bag"]} of 4'),
        ('run', 'ok, bag = offline bag (bit for bit)')])


def _max_abs_command(bag: Path) -> np.ndarray:
    from excavator_control.messages.codec import decode_float64_array
    tau = [decode_float64_array(d) for _, d in bag_messages(bag)[topic_key(itf.COMMANDS)]]
    return np.abs(np.array(tau)).max(axis=0)


def test_future_stamps_rejected_realtime_torque_bounded(collector, excavator):
    """Realtime, 4 ms: a valid JointState stamped 1 s and 100 s ahead of the plant is
    rejected as 'stamp_jump' (beyond the wall time since the last state + stale_periods
    periods), nanosec = 2^32 - 1 as 'stamp'; the plant does not diverge and no command of the
    run exceeds torque_limit."""
    from sensor_msgs.msg import JointState
    clock = SimClock(collector)
    js_pub = collector.publisher(JointState, itf.JOINT_STATES)
    collector.start()
    run = excavator(*run_args('realtime', DURATION, 'loop.period=0.004'))
    wait_matched(collector, js_pub, itf.JOINT_STATES, ('controller',), run)
    at = clock.wait(1.5, run)
    sec = at // NS
    injected = [joint_state_cdr(sec + 1, 0), joint_state_cdr(sec + 100, 0),
                joint_state_cdr(sec, 2 ** 32 - 1)]
    for data in injected:
        js_pub.publish(data)
    s = assert_run_ok(run)
    rej = s['controller']['rejected']
    assert rej.get('stamp_jump') == 2 and rej.get('stamp') == 1, rej
    limit = np.array(load_preset('paper_smc').controller.torque_limit)
    tau_max = _max_abs_command(run.out / 'bag')
    assert np.all(tau_max <= limit), (tau_max, limit)
    print_table('far-future stamps (realtime 4 ms, paper_smc 3 s):', [
        ('injected at plant time', f'{at / NS:.3f} s'),
        ('controller rejected', str(rej)),
        ('max |tau| of the run [N m]', '[' + ', '.join(f'{x:.0f}' for x in tau_max) + ']'),
        ('plant', f'{s["plant"]["status"]}, {s["plant"]["steps"]} steps')])


@pytest.mark.slow
def test_bad_trajectories_refused_a_valid_one_takes_effect_from_its_stamp(
        collector, excavator, tmp_path):
    """at t ≈ 1 s a 2-point plan to 100 rad, a plan too fast for velocity_max and a
    plan stamped in the past are refused ('trajectory'); a valid plan stamped 2.0 s (sent at
    ≈ 1 s) takes effect from its stamp: until 2.0 s the run is the offline run bit for bit,
    from 2.0 s on the reference is the new plan's."""
    from builtin_interfaces.msg import Duration
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    from excavator_control.messages.codec import decode_joint_state, decode_trajectory
    from excavator_control.nodes.common import LATCHED_QOS
    from excavator_control.core.trajectory import TrajectorySampler
    cfg = load_preset('paper_smc', {'loop.duration': DURATION})
    old = TrajectorySampler(build_plan(cfg).trajectory)
    t_new = 2 * NS

    def plan(stamp_ns: int, points) -> JointTrajectory:
        m = JointTrajectory(joint_names=list(JOINTS))
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, NS)
        for t, p, v, a in points:
            m.points.append(JointTrajectoryPoint(
                positions=list(p), velocities=list(v), accelerations=list(a),
                time_from_start=Duration(sec=t // NS, nanosec=t % NS)))
        return m
    p0, v0, a0 = old.sample(t_new)
    zero = (0.0, 0.0, 0.0)
    target = tuple(x + 0.05 for x in p0)
    new = plan(t_new, [(0, p0, v0, a0), (NS, target, zero, zero)])
    refused = [plan(t_new, [(0, p0, zero, zero), (NS, (100.0,) * 3, zero, zero)]),   # limits
               plan(t_new, [(0, p0, zero, zero), (NS // 2, p0, (5.0,) * 3, zero)]),  # speed
               plan(NS // 2, [(0, p0, zero, zero), (NS, target, zero, zero)])]      # past
    clock = SimClock(collector)
    traj_pub = collector.node.create_publisher(JointTrajectory, itf.TRAJECTORY, LATCHED_QOS)
    collector.start()
    run = excavator(*run_args())
    wait_matched(collector, traj_pub, itf.TRAJECTORY, ('controller', 'recorder'), run)
    at = clock.wait(1.0, run)
    # serialised once: rclpy's serialize_message leaves padding bytes uninitialised
    sent = [cdr(m) for m in refused + [new]]
    for data in sent:
        traj_pub.publish(data)
        time.sleep(0.02)              # depth 1: each one delivered before the next
    t_sent = clock.now_ns()
    assert t_sent < t_new, f'the valid plan was sent at {t_sent / NS} s'
    s = assert_run_ok(run)
    ctrl = s['controller']
    assert ctrl['rejected'] == {'trajectory': 3}, ctrl['rejected']
    assert ctrl['trajectories'] == 2, ctrl
    offline = offline_bag(tmp_path, [f'loop.duration={DURATION}'])
    assert_bag_is_offline(run.out / 'bag', offline,
                          {itf.TRAJECTORY: sent}, until_ns=t_new, extra_plans=1)
    # the plan in effect, as the controller says: the new one, from its stamp
    from rclpy.serialization import deserialize_message
    in_effect = [deserialize_message(d, JointTrajectory) for _, d in
                 bag_messages(run.out / 'bag')[topic_key(itf.CONTROLLER_TRAJECTORY)]]
    last = in_effect[-1]
    assert (last.header.stamp.sec * NS + last.header.stamp.nanosec, len(last.points)) == \
        (t_new, 2) and list(last.points[1].positions) == pytest.approx(target, abs=1e-15)
    sampler = TrajectorySampler(decode_trajectory(cdr(new)))
    rows = sorted((header_ns(d), d)
                  for _, d in bag_messages(run.out / 'bag')[topic_key(itf.REFERENCE)])
    after = [(t, decode_joint_state(d)) for t, d in rows if t >= t_new]
    assert len(after) == round((DURATION - 2.0) / cfg.loop.period) + 1
    for t, (_, _, _, p, v, a) in after:
        want = sampler.sample(t)
        assert p == pytest.approx(want[0], abs=1e-12) and v == pytest.approx(want[1], abs=1e-12)
    base = [decode_joint_state(d)[3] for t, d in rows if t == t_new + NS // 2]
    print_table('plans at t = 1 s (lockstep, paper_smc 3 s):', [
        ('sent at plant time', f'{at / NS:.3f} s (valid plan: {t_sent / NS:.3f} s)'),
        ('controller rejected', str(ctrl['rejected'])),
        ('trajectories accepted', str(ctrl['trajectories'])),
        ('run until 2.0 s', 'bit-identical to offline'),
        ('reference at 2.5 s (new plan)', str([round(x, 4) for x in base[0]]) if base else '-'),
        ('reference from 2.0 s', 'the new plan, to 1e-12')])


def test_long_hold_in_a_recorded_lockstep_run_ends_ok(collector, excavator):
    """/emergency_stop true at t ≈ 0.6 s, false at t ≈ 1.6 s (about 1000 states in
    HOLD, more than the plant's sync.recorder_lag of 500): the recorded lockstep run ends as
    an unrecorded one does, status ok, every state recorded."""
    from std_msgs.msg import Bool
    clock = SimClock(collector)
    estop = collector.publisher(Bool, ESTOP)
    collector.start()
    run = excavator(*run_args())
    wait_matched(collector, estop, ESTOP, ('controller',), run)
    t_on = clock.wait(0.6, run)
    estop.publish(Bool(data=True))
    t_off = clock.wait(t_on / NS + 1.0, run)
    estop.publish(Bool(data=False))
    t0 = time.monotonic()
    s = assert_run_ok(run, timeout=60.0)
    ctrl = s['controller']
    assert ctrl['estops'] == 1 and ctrl['holds'] >= 1, ctrl
    assert ctrl['hold_answered'] >= 500, ctrl['hold_answered']
    assert ctrl['rejected_total'] == 0, ctrl['rejected']
    assert s['recording']['complete'], s['recording']
    print_table('HOLD of 1 s in a recorded lockstep run (paper_smc 3 s):', [
        ('estop true / false at plant time', f'{t_on / NS:.3f} / {t_off / NS:.3f} s'),
        ('states answered in HOLD', str(ctrl['hold_answered'])),
        ('plant: waits for the recorder', f'{s["plant"].get("recorder_waits")}'),
        ('release -> run finished (wall)', f'{time.monotonic() - t0:.2f} s'),
        ('recording', f'{s["recording"]["states_in_bag"]} of '
                      f'{s["recording"]["states_published"]} states')])


@pytest.mark.slow
def test_foreign_command_counted_run_exact(collector, excavator, tmp_path):
    """one valid Float64MultiArray [0, 0, 0] from another process on the commands at
    t ≈ 2 s: the lockstep plant applies only the controller's answers, counts it ('foreign');
    the bag is the offline run's, bit for bit."""
    from std_msgs.msg import Float64MultiArray
    clock = SimClock(collector)
    cmd_pub = collector.publisher(Float64MultiArray, itf.COMMANDS)
    collector.start()
    run = excavator(*run_args())
    wait_matched(collector, cmd_pub, itf.COMMANDS, ('plant', 'recorder'), run)
    at = clock.wait(2.0, run)
    foreign = cdr(Float64MultiArray(data=[0.0, 0.0, 0.0]))
    cmd_pub.publish(foreign)
    s = assert_run_ok(run)
    plant = s['plant']
    assert plant['rejected'] == {'foreign': 1}, plant['rejected']
    assert s['controller']['rejected_total'] == 0, s['controller']['rejected']
    assert s['recording']['complete'], s['recording']
    extra = assert_bag_is_offline(run.out / 'bag',
                                  offline_bag(tmp_path, [f'loop.duration={DURATION}']),
                                  {itf.COMMANDS: [foreign]})
    assert extra['injected_in_bag'] == 1          # recorded as it came
    print_table('one foreign command at t = 2 s (lockstep, paper_smc 3 s):', [
        ('injected at plant time', f'{at / NS:.3f} s'),
        ('plant rejected', str(plant['rejected'])),
        ('HOLD outputs in the bag', str(extra['hold_output'])),
        ('run', 'ok, bag = offline bag (bit for bit) + the foreign command')])


@pytest.mark.slow
def test_recorder_sigkill_run_completes_bag_recovers(collector, excavator, tmp_path):
    """the recorder SIGKILLed at t ≈ 1.5 s: the run completes (the loop does not
    depend on its recorder), the summary says how much was recorded; after ``excavator bag
    recover`` the bag opens and holds every state up to the lost split, bit for bit."""
    from excavator_control.tools.cli import main
    from excavator_control.messages.codec import decode_joint_state
    clock = SimClock(collector)
    collector.start()
    run = excavator(*run_args())
    at = clock.wait(1.5, run)
    os.killpg(run.pids()['recorder'], signal.SIGKILL)
    t_kill = time.monotonic()
    rc = run.wait(120)
    s = run.summary()
    plant = s['plant']
    assert plant['status'] == 'ok' and plant['steps'] == n_steps(load_preset(
        'paper_smc', {'loop.duration': DURATION})), (rc, s.get('error'), plant)
    assert s['exit_codes']['recorder'] == -signal.SIGKILL, s['exit_codes']
    assert all(c == 0 for n, c in s['exit_codes'].items() if n != 'recorder'), s['exit_codes']
    # exit 3: the loop ran to the end, the recording is incomplete (RUN_EXIT_STATUS)
    assert rc == 3 and s['status'] == 'ok', (rc, s['status'], s.get('error'))
    rec = s['recording']
    assert not rec['complete'] and rec['recorder_died']['exit_code'] == -signal.SIGKILL, rec
    assert rec['states_published'] == plant['states'], rec
    assert_no_traceback(run)
    assert main(['bag', 'recover', str(run.out / 'bag')]) == 0
    states = sorted(header_ns(d)
                    for _, d in bag_messages(run.out / 'bag')[topic_key(itf.JOINT_STATES)])
    period = round(load_preset('paper_smc').loop.period * NS)
    assert states == [k * period for k in range(len(states))], 'not every state up to the split'
    # the splits closed before the kill (split_duration 1 s of log time = plant time)
    assert len(states) >= (at / NS - 1.0) * NS / period, (len(states), at)
    # recover only adds; the recorder's last printed count (at most 20 ms old when it was
    # killed) bounds neither way what its complete chunks hold
    assert rec['states_in_bag'] <= len(states) <= rec['states_published'], rec
    assert rec['recorder_died']['states_taken'] > 0, rec
    log, _ = simulate(load_preset('paper_smc', {'loop.duration': DURATION}))
    got = bag_messages(run.out / 'bag')
    q = [p for _, _, _, p, _, _ in sorted((decode_joint_state(d) for _, d in
                                           got[topic_key(itf.JOINT_STATES)]), key=lambda r: r[:2])]
    np.testing.assert_array_equal(np.array(q), log.q[:len(q)])
    print_table('recorder SIGKILLed at t = 1.5 s (lockstep, paper_smc 3 s):', [
        ('killed at plant time', f'{at / NS:.3f} s'),
        ('excavator run', f'exit {rc}, status {s["status"]}, plant {plant["status"]} '
                          f'{plant["steps"]} steps'),
        ('kill -> run finished (wall)', f'{time.monotonic() - t_kill:.2f} s'),
        ('  of which the plant waited for the dead recorder',
         f'{plant.get("recorder_wait_s", 0):.2f} s ({plant.get("recorder_waits")} waits)'),
        ('summary: recording', f"{rec['states_in_bag']} of {rec['states_published']} states "
                               f"in the bag, recorder took {rec['recorder_died']['states_taken']}"
                               f", exit {rec['recorder_died']['exit_code']}"),
        ('recovered bag: states (contiguous from 0, = offline)', str(len(states)))])


def test_unbounded_parameters_refused_naming_the_bound(collector, excavator):
    """over SetParameters, ks = [1e300]*3 (and kp, gamma, torque_limit beyond their
    bounds) are refused with the bound as the reason; torque_limit is finite by default; a
    non-atomic SetParameters applies in part as the README says; the run completes (lockstep,
    the preset's 7 s: long enough for the parameter calls)."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    clock = SimClock(collector)
    client = AsyncParameterClient(collector.node, 'controller')
    collector.start()
    run = excavator(*run_args('lockstep', 7.0), '--no-record')
    assert client.wait_for_services(timeout_sec=20.0)
    clock.wait(0.3, run)

    def result(fut):
        collector.wait_until(fut.done, 10.0, 'the parameter service')
        return fut.result()
    reasons = {}
    for name, value in (('ks', [1e300] * 3), ('kp', [1e300] * 3), ('gamma', [1e300] * 3),
                        ('torque_limit', [math.inf] * 3), ('torque_limit', [1e300] * 3)):
        r = result(client.set_parameters([Parameter(name, value=value)])).results[0]
        assert not r.successful and ('must be <=' in r.reason or 'must be finite' in r.reason), \
            (name, r.reason)
        reasons[f'{name} = {value[0]:g}'] = r.reason
    got = result(client.get_parameters(['ks', 'torque_limit'])).values
    cfg = load_preset('paper_smc')
    assert list(got[0].double_array_value) == list(cfg.controller.ks)
    limit = list(got[1].double_array_value)
    assert all(math.isfinite(x) for x in limit) and limit == list(cfg.controller.torque_limit)
    # SetParameters is not atomic (README, "Parameters and presets"): each parameter is
    # validated against the values in force, those before it in the request included
    rs = result(client.set_parameters([Parameter('position_min', value=[-1.5, -2.0, -2.5]),
                                       Parameter('position_max', value=[-2.0, -2.0, -2.0])]))
    assert [r.successful for r in rs.results] == [True, False], rs.results
    assert 'position_min must be below position_max' in rs.results[1].reason
    got = result(client.get_parameters(['position_min', 'position_max'])).values
    assert list(got[0].double_array_value) == [-1.5, -2.0, -2.5]
    assert list(got[1].double_array_value) == list(cfg.controller.position_max)
    s = assert_run_ok(run)
    print_table('unbounded parameters over SetParameters (lockstep 7 s):',
                [(k, v[:70]) for k, v in reasons.items()] +
                [('torque_limit (default)', str(limit)),
                 ('SetParameters [position_min, position_max (invalid)]',
                  'position_min applied, position_max refused'),
                 ('run', f'ok, {s["plant"]["steps"]} steps')])


def test_realtime_stamp_gap_does_not_lock_the_controller_out(
        procs, collector, tmp_path):
    """A realtime controller (4 ms, stale limit 3 periods) that gets a state 5 periods after the
    last one it accepted — states lost on the way (best-effort reader) or skipped while the
    controller was starved — rejects it ('stamp_jump'), but the states that follow at the
    plant's pace are answered again: at the latest once the watchdog's HOLD and a re-sync
    have passed (the loop must not be locked out for good)."""
    from trajectory_msgs.msg import JointTrajectory
    from excavator_control.messages.codec import encode_trajectory
    from excavator_control.nodes.common import LATCHED_QOS
    JointState, Float64MultiArray, DiagnosticArray, _ = _types()
    period = 0.004
    h = round(period * NS)
    cfg = load_preset('paper_smc', {'loop.mode': 'realtime', 'loop.period': period})
    config, extra = write_params(tmp_path, cfg)
    cmd = timed_record(collector, itf.COMMANDS, Float64MultiArray)
    js_pub = collector.publisher(JointState, itf.JOINT_STATES)
    traj_pub = collector.node.create_publisher(JointTrajectory, itf.TRAJECTORY, LATCHED_QOS)
    traj_pub.publish(encode_trajectory(build_plan(cfg).trajectory))
    collector.start()
    ctrl = procs.node('controller', cfg, config, extra, ['-p', 'controller:sync.plant:=collector'])
    collector.wait_until(lambda: matched(collector, js_pub, itf.JOINT_STATES, 'controller'),
                         20.0, 'the controller to subscribe')
    time.sleep(0.1)
    q0, qd0 = cfg.plant.initial_position, (0.0, 0.0, 0.0)

    def pace(ks) -> None:
        t_next = time.monotonic()
        for k in ks:
            js_pub.publish(js_msg(k * h, q0, qd0))
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
    pace(range(0, 50))
    t_gap = time.monotonic()
    pace(range(54, 300))                                   # states 50..53 lost: a 5-period step
    time.sleep(0.1)
    answered = sorted({codec.answer_stamp(d) for t, d in cmd.items() if t > t_gap} - {None})
    assert procs.stop(ctrl) == 0
    report = ctrl.json_line('controller: done ')
    later = [t for t in answered if t >= 100 * h]
    assert later, f'no state after the gap answered; rejected {report["rejected"]}'
    assert len(later) >= 190, (len(later), report['rejected'])
    print_table('realtime (4 ms): a 5-period stamp step, then states at the plant pace:', [
        ('rejected', str(report['rejected'])),
        ('answered after the step (of 246)', str(len(answered))),
        ('first answered stamp after the step', f'{answered[0] / NS:.3f} s' if answered
         else '-')])


def test_malformed_emergency_stop_counted(procs, collector, tmp_path):
    """Bytes on /emergency_stop that are no std_msgs/Bool (too short, a wrong encapsulation)
    are rejected and counted like any bad input (the node does not die and does not drop them
    silently); a valid Bool after them still stops."""
    from std_msgs.msg import Bool
    cfg = load_preset('paper_smc', {'loop.mode': 'realtime', 'loop.period': 0.004})
    config, extra = write_params(tmp_path, cfg)
    estop = collector.publisher(Bool, ESTOP)
    collector.start()
    ctrl = procs.node('controller', cfg, config, extra, ['-p', 'controller:sync.plant:=collector'])
    collector.wait_until(lambda: matched(collector, estop, ESTOP, 'controller'), 20.0,
                         'the controller to subscribe to the emergency stop')
    for data in (b'\x00\x01\x00\x00', b'\x07\x07\x00\x00\x01'):
        estop.publish(data)
    estop.publish(cdr(Bool(data=True)))
    time.sleep(0.5)
    assert procs.stop(ctrl) == 0
    report = ctrl.json_line('controller: done ')
    assert 'Traceback' not in ctrl.text()
    assert report['estops'] == 1, report
    assert report['rejected_total'] == 2, report['rejected']
    print_table('malformed /emergency_stop (controller alone):', [
        ('rejected', str(report['rejected'])), ('estops', str(report['estops']))])


def test_replayed_bag_delivers_the_plan_to_a_late_controller(procs, excavator, tmp_path):
    """A recorded run replayed by a standalone rosbags reader (test/clients/replay.py) with the
    QoS recorded in metadata.yaml (``offered_qos_profiles``): a controller started after the
    replayer published everything still gets the plan (reliable + transient_local)."""
    from rosbags.rosbag2 import Reader
    plan_topic = topic_key(itf.TRAJECTORY)
    run = excavator(*run_args('lockstep', 1.0))
    s = assert_run_ok(run)
    bag = run.out / 'bag'
    with Reader(bag) as reader:
        distro = reader.ros_distro
        assert distro == 'jazzy', distro
        qos = {topic_key(c.topic): c.ext.offered_qos_profiles for c in reader.connections}
        plans = [d for c, _, d in reader.messages() if topic_key(c.topic) == plan_topic]
    assert all(qos.values()), {t: q for t, q in qos.items() if not q}
    assert qos[plan_topic][0].durability.name == 'TRANSIENT_LOCAL', qos[plan_topic]
    assert qos[plan_topic][0].reliability.name == 'RELIABLE', qos[plan_topic]
    assert len(plans) == 1
    replay = procs.start('replay', [PYTHON, str(REPLAY), str(bag)])

    def published() -> bool:
        assert replay.returncode is None, replay.text()[-3000:]
        return 'replay: published ' in replay.text()
    wait_for(published, 30.0, 'the replayer to publish the bag', poll=0.05)
    report = replay.json_line('replay: published ')
    assert report['default_qos'] == [], report
    replayed = {topic_key(t): r for t, r in report['topics'].items()}
    assert replayed[plan_topic]['qos']['durability'] == 'transient_local'
    cfg = load_preset('paper_smc', {'loop.duration': 1.0})
    config, extra = write_params(tmp_path / 'late', cfg, recorders=())
    t0 = time.monotonic()
    ctrl = procs.node('controller', cfg, config, extra)
    n_points = len(trajectory_from_cdr(bytes(plans[0])).times_ns)
    want = f'trajectory 1: {n_points} points'

    def got_plan() -> bool:
        assert ctrl.returncode is None, ctrl.text()[-3000:]
        return want in ctrl.text()
    wait_for(got_plan, 20.0, 'the late controller to get the plan', poll=0.05)
    t_plan = time.monotonic() - t0
    assert procs.stop(ctrl) == 0
    assert procs.stop(replay) == 0, replay.text()[-3000:]
    assert 'replay: done' in replay.text()
    print_table('a recorded bag replayed into a late controller:', [
        ('metadata', f'ros_distro {distro}, QoS for {len(qos)} topics'),
        ('replayed', ', '.join(f"{t} {r['messages']}" for t, r in report['topics'].items())),
        ('plan QoS', str(replayed[plan_topic]['qos'])),
        ('controller start -> plan received', f'{t_plan:.2f} s ({n_points} points)'),
        ('run recorded', f"{s['recording']['states_in_bag']} states")])


def trajectory_from_cdr(data: bytes):
    from excavator_control.messages.codec import decode_trajectory
    return decode_trajectory(data)


def test_hold_output_goes_on_after_a_parameter_change(procs, collector, tmp_path):
    """HOLD with no states (the machine silent): the HOLD output goes out every period, also
    after a valid runtime parameter change (the law is rebuilt between two outputs)."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from trajectory_msgs.msg import JointTrajectory
    from excavator_control.messages.codec import encode_trajectory
    from excavator_control.nodes.common import LATCHED_QOS
    JointState, Float64MultiArray, _, _ = _types()
    period = 0.004
    h = round(period * NS)
    cfg = load_preset('paper_smc', {'loop.mode': 'realtime', 'loop.period': period})
    config, extra = write_params(tmp_path, cfg)
    cmd = timed_record(collector, itf.COMMANDS, Float64MultiArray)
    js_pub = collector.publisher(JointState, itf.JOINT_STATES)
    traj_pub = collector.node.create_publisher(JointTrajectory, itf.TRAJECTORY, LATCHED_QOS)
    traj_pub.publish(encode_trajectory(build_plan(cfg).trajectory))
    client = AsyncParameterClient(collector.node, 'controller')
    collector.start()
    ctrl = procs.node('controller', cfg, config, extra, ['-p', 'controller:sync.plant:=collector'])
    collector.wait_until(lambda: matched(collector, js_pub, itf.JOINT_STATES, 'controller'),
                         20.0, 'the controller to subscribe')
    assert client.wait_for_services(timeout_sec=10.0)
    q0, qd0 = cfg.plant.initial_position, (0.0, 0.0, 0.0)
    t_next = time.monotonic()
    for k in range(50):
        js_pub.publish(js_msg(k * h, q0, qd0))
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(0.3)                                            # HOLD: no state any more

    def outputs(t0: float, t1: float) -> int:
        return sum(1 for t, d in cmd.items() if t0 < t < t1 and is_hold_output(d))
    t_set = time.monotonic()
    fut = client.set_parameters([Parameter('kp', value=[50.0, 50.0, 50.0])])
    collector.wait_until(fut.done, 10.0, 'the parameter service')
    assert fut.result().results[0].successful
    time.sleep(0.4)
    t_end = time.monotonic()
    before, after = outputs(t_set - 0.2, t_set), outputs(t_set + 0.05, t_end)
    assert procs.stop(ctrl) == 0
    assert before >= 0.5 * 0.2 / period, before
    assert after >= 0.5 * (t_end - t_set - 0.05) / period, (before, after)
    print_table('HOLD output around a parameter change (realtime 4 ms, no states):', [
        ('HOLD outputs in the 0.2 s before the change', str(before)),
        ('HOLD outputs from 50 ms after it on', f'{after} in {t_end - t_set - 0.05:.2f} s')])


def test_old_state_in_hold_does_not_lock_the_lockstep_loop(
        procs, collector, tmp_path):
    """Lockstep, the test as the plant: states 0..99 answered; emergency stop; one valid state
    with an older stamp (another publisher's: in HOLD an older stamp is taken for a restarted
    plant); release; the plant's next states 100, 101, ... must be answered again — the
    loop must not stand for good on one message."""
    from std_msgs.msg import Bool
    from trajectory_msgs.msg import JointTrajectory
    from excavator_control.messages.codec import encode_trajectory
    from excavator_control.nodes.common import LATCHED_QOS
    JointState, Float64MultiArray, _, _ = _types()
    cfg = load_preset('paper_smc')
    h = round(cfg.loop.period * NS)
    config, extra = write_params(tmp_path, cfg)
    cmd = timed_record(collector, itf.COMMANDS, Float64MultiArray)
    js_pub = collector.publisher(JointState, itf.JOINT_STATES)
    estop = collector.publisher(Bool, ESTOP)
    traj_pub = collector.node.create_publisher(JointTrajectory, itf.TRAJECTORY, LATCHED_QOS)
    traj_pub.publish(encode_trajectory(build_plan(cfg).trajectory))
    collector.start()
    ctrl = procs.node('controller', cfg, config, extra, ['-p', 'controller:sync.plant:=collector'])
    collector.wait_until(lambda: matched(collector, js_pub, itf.JOINT_STATES, 'controller')
                         and matched(collector, estop, ESTOP, 'controller'), 20.0,
                         'the controller to subscribe')
    q0, qd0 = cfg.plant.initial_position, (0.0, 0.0, 0.0)

    def answered() -> set:
        return {codec.answer_stamp(d) for _, d in cmd.items()} - {None}

    def state(k: int, wait: bool = True) -> None:
        js_pub.publish(js_msg(k * h, q0, qd0))
        if wait:
            collector.wait_until(lambda: k * h in answered(), 5.0, f'the answer to state {k}')
    for k in range(100):
        state(k)
    estop.publish(Bool(data=True))
    time.sleep(0.1)
    js_pub.publish(js_msg(50 * h + 123, q0, qd0))      # an older, valid stamp (not the plant's)
    time.sleep(0.1)
    estop.publish(Bool(data=False))
    time.sleep(0.1)
    for k in range(100, 110):
        state(k, wait=False)
        time.sleep(0.01)
    try:
        collector.wait_until(lambda: 109 * h in answered(), 5.0, 'the answer to state 109')
    except AssertionError:
        pass                                # judged below, with the controller's report
    got = sorted(t // h for t in answered() if t >= 100 * h and t % h == 0)
    assert procs.stop(ctrl) == 0
    report = ctrl.json_line('controller: done ')
    assert got, f'none of the states 100..109 answered; rejected {report["rejected"]}'
    assert got[-1] == 109, (got, report['rejected'])
    print_table('lockstep: an older valid state during an emergency stop:', [
        ('answered of states 100..109', str(got)), ('rejected', str(report['rejected'])),
        ('restarts', str(report['restarts']))])


@pytest.mark.slow
@pytest.mark.parametrize('mode,period', [('lockstep', 0.001), ('realtime', 0.002)])
def test_estop_while_digging_holds_the_pose(collector, excavator, mode, period):
    """The emergency stop: paper_smc digging with the soil load on;
    /emergency_stop true at plant time 3.0 s for 0.5 s, then false. While held, the arm
    (the plant's states in the bag) stays within 10 mrad of the pose where HOLD began; at the
    release the torque steps by no more than the bound of docs/FAULTS.md. (The 100 ms
    silence of a machine, which no node of ours can make our plant do, is test_hold.py's
    run_silence on the same core.)"""
    from std_msgs.msg import Bool
    from test_hold import HOLD_DEVIATION_MAX, RELEASE_STEP_MAX
    clock = SimClock(collector)
    estop = collector.publisher(Bool, ESTOP)
    collector.start()
    run = excavator(*run_args(mode, 4.5, f'loop.period={period}'))
    wait_matched(collector, estop, ESTOP, ('controller',), run)
    clock.wait(3.0, run)
    estop.publish(Bool(data=True))
    if mode == 'lockstep':
        clock.wait(3.5, run)
    else:
        time.sleep(0.5)                  # realtime: the plant's time runs with the wall clock
    estop.publish(Bool(data=False))
    s = assert_run_ok(run)
    ctrl = s['controller']
    assert ctrl['estops'] == 1, ctrl
    ev = [e for e in ctrl['hold_events'] if e['reason'] == 'emergency stop']
    assert len(ev) == 1, ctrl['hold_events']
    t_hold = ev[0]['stamp_ns']                     # the last state answered before HOLD
    resumes = [r for r in ctrl['resume_events'] if r['stamp_ns'] > t_hold]
    assert resumes, ctrl['resume_events']
    t_release = resumes[0]['stamp_ns']
    from excavator_control.messages.codec import decode_joint_state
    states = sorted((sec * NS + nsec, pos) for sec, nsec, _, pos, _, _ in
                    (decode_joint_state(d) for _, d in
                     bag_messages(run.out / 'bag')[topic_key(itf.JOINT_STATES)]))
    q_hold = next(q for t, q in states if t >= t_hold)
    held = [q for t, q in states if t_hold <= t < t_release]
    dev = max(max(abs(a - b) for a, b in zip(q, q_hold)) for q in held)
    jump = resumes[0]['jump']
    print_table(f'estop while digging ({mode}, {period * 1e3:g} ms):', [
        ('HOLD from / released at plant time', f'{t_hold / NS:.3f} / {t_release / NS:.3f} s'),
        ('largest deviation in HOLD', f'{1e3 * dev:.2f} mrad'),
        ('torque step at release [N m]', str([round(x) for x in jump]))])
    assert t_release - t_hold >= 0.3 * NS
    assert dev <= HOLD_DEVIATION_MAX, f'{1e3 * dev:.2f} mrad from the pose where HOLD began'
    assert all(abs(d) <= b for d, b in zip(jump, RELEASE_STEP_MAX)), jump
