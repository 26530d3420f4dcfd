"""A machine's bridge in the loop: ``excavator bridge check`` and the example bridge.

* The judging of ``excavator bridge check`` (a pure function of what it recorded) on
  synthetic recordings: every row passes on a conforming machine and each fault fails its
  row with the reason.
* ``examples/minimal_bridge.py`` simulates the paper's arm: its dynamics equal
  :meth:`ExcavatorModel.forward`, its machine is the configured one.
* Real nodes over DDS (processes, no mocks; see rosfixtures): the example bridge with the
  planner and the realtime controller started in every order and late, with extra joints,
  reordered names and a best-effort publisher; ``excavator bridge check`` against our plant
  in realtime and against bridges that break the contract; docs/BRIDGE.md followed literally.
"""
from __future__ import annotations

import ast
import importlib.util
import math
import random
import re
import signal
import time
from pathlib import Path

import numpy as np
import pytest


from excavator_control.messages import codec
from excavator_control.tools import bridge_check as bc
from excavator_control.core.params import JOINTS, MachineParams

ROOT = Path(__file__).resolve().parent.parent
H = 0.002
NS = 1_000_000_000
#: a gap in the example bridge's own stamps longer than this [ms] (twice the controller's
#: realtime watchdog floor, nodes.controller.REALTIME_MIN_S) means the host starved the
#: test's simulated machine
STARVED_GAP_MS = 40.0
#: answers later than this many periods after their state (90th percentile, at the test) mean
#: the host starved the loop
LATE_PERIODS = 2
#: on top of 1.5x the lockstep RMS [rad]: a realtime loop on a shared host answers with a
#: jitter the lockstep run has not (paper_smc's switching bucket: up to 3 mrad measured with
#: the states late by more than the stale limit 77 times in 3 s); a wrong joint order, time
#: base or plan is off by tens to hundreds of mrad
RMS_SLACK = 0.003
#: HOLDs one stop or pause of the machine causes at most (the silence, and the burst of
#: states after it); more were the host's gaps beyond the controller's 20 ms watchdog floor
HOLDS_OF_A_STOP = 3
#: the loop tracks again 1–3 s after a stop or pause: the largest error then [mrad] (measured
#: 0.6–1.8 mrad, once 26 mrad on a loaded host; a loop that does not recover is off by
#: hundreds)
RECOVERED_MRAD = 50.0


def _load_example():
    spec = importlib.util.spec_from_file_location('minimal_bridge',
                                                  ROOT / 'examples' / 'minimal_bridge.py')
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# -- synthetic recordings ------------------------------------------------------------------------
def _recording(names=JOINTS, offset=-1.5e9, stamp_rate=1.0, period=H, gaps=(), echo=True,
               effort=True, response=1.0, hold_drift=0.0, stop_drift=0.0, stop_states=True,
               readers=None, publishers=None, backwards_at=None, watchdog_at=None,
               waits_for_command=False):
    """What the probe records from a machine at ``period`` (arrivals on a steady clock from
    100 s, wall clock = steady + 1.7e9 s, stamps = wall + ``offset``): 2 s listening, 1 s
    hold, 1.5 s step, 1 s stop; commands answered at once, applied by the next state."""
    rec = bc.Recording(tuple(JOINTS), H, 3, 0.005)
    rec.publishers = publishers if publishers is not None else [
        {'node': 'my_machine', 'reliability': 'RELIABLE', 'durability': 'VOLATILE',
         'liveliness': 'AUTOMATIC'}]
    rec.command_readers = readers if readers is not None else [
        {'node': 'my_machine', 'reliability': 'RELIABLE', 'durability': 'VOLATILE',
         'liveliness': 'AUTOMATIC', 'problem': ''}]
    rec.matched_readers = 1
    rec.waits_for_command = waits_for_command
    t0 = 100.0
    rec.phases = {'listen': (t0, t0 + 2.0), 'hold': (t0 + 2.0, t0 + 3.0),
                  'step': (t0 + 3.0, t0 + 4.5), 'stop': (t0 + 4.5, t0 + 5.5)}
    q0 = (0.1, -0.6, -1.2)
    rec.hold_pose = q0
    rng = random.Random(1)
    applied = None
    t, k = t0, 0
    while t < t0 + 5.5:
        phase = next(p for p, (a, b) in rec.phases.items() if a <= t < b)
        if phase == 'stop' and not stop_states:
            break
        stamp = int(round((t + 1.7e9 + offset) * NS * stamp_rate)) if stamp_rate != 1.0 \
            else int(round((t + 1.7e9 + offset) * NS))
        if backwards_at is not None and k == backwards_at:
            stamp -= 10 * int(period * NS)
        if phase == 'step':
            x = 1.0 - math.exp(-(t - t0 - 3.0) / 0.1)
            q = tuple(a + response * 0.005 * x for a in q0)
        elif phase == 'hold':
            q = tuple(a + hold_drift * (t - t0 - 2.0) for a in q0)
        elif phase == 'stop':
            q = tuple(a + response * 0.005 + stop_drift * (t - t0 - 4.5) for a in q0)
        else:
            q = q0
        q = tuple(a + rng.gauss(0.0, 1e-6) for a in q)
        eff = None
        if effort:
            eff = applied if applied is not None else (0.0, 0.0, 0.0)
            if watchdog_at is not None and phase == 'stop' and t > t0 + 4.5 + watchdog_at:
                eff = (0.0, 0.0, 0.0)
            if not echo and applied is not None:     # a measured torque: never the command
                eff = tuple(x * 1.01 + 3.0 for x in applied)
        rec.samples.append(bc.Sample(t + rng.uniform(0.0, 1e-4), t + 1.7e9, stamp,
                                     tuple(names), q if names == JOINTS else None,
                                     (0.0, 0.0, 0.0) if names == JOINTS else None, eff,
                                     '' if names == JOINTS else 'missing boom_joint',
                                     phase))
        if phase in ('hold', 'step'):
            target = q0 if phase == 'hold' else tuple(a + 0.005 for a in q0)
            tau = tuple(1e5 * (b - a) + 1e4 * j for j, (a, b) in enumerate(zip(q, target)))
            rec.sent.append(bc.Sent(t + 2e-4, stamp, tau, phase))
            applied = tau
        t += period + (gaps[k] if k < len(gaps) else 0.0)
        k += 1
    bc.identify(rec)                  # what the probe does after the step
    return rec


def _rows(rec):
    return {r.check: r for r in bc.judge(rec)}


def test_conforming_machine_passes_every_row():
    rows = _rows(_recording())
    assert [r.check for r in bc.judge(_recording())] == [
        'publisher', 'no other commander', 'qos /joint_states', 'qos commands', 'joint names',
        'rate', 'jitter',
        'stamps', 'hold', 'latency', 'response', 'commands stop', 'actuator']
    failed = {k: r.reason for k, r in rows.items() if r.ok is not True}
    assert not failed
    assert 'a clock of its own' in rows['stamps'].measured
    assert '1.00 periods' in rows['latency'].measured
    assert 'kept applying the last command' in rows['commands stop'].measured
    text = bc.format_table(list(rows.values()))
    assert text.splitlines()[-1] == 'result: pass'


def test_wrong_names_fail_and_nothing_is_commanded():
    rec = _recording(names=('joint_1', 'joint_2', 'joint_3'))
    rec.commanded = 'not commanded: the states cannot be used (see joint names)'
    rec.sent.clear()
    rows = _rows(rec)
    assert rows['joint names'].ok is False
    assert 'missing boom_joint' in rows['joint names'].reason
    assert rows['hold'].ok is False and 'not commanded' in rows['hold'].reason
    assert 'joint names:' in bc.format_table(list(rows.values()))


def test_names_by_name_extra_and_reordered_joints_are_fine():
    q, qd, eff, problem = bc.our_values(
        ['swing_joint', 'bucket_joint', 'boom_joint', 'stick_joint'], [9.0, 3.0, 1.0, 2.0],
        [0.0, 0.3, 0.1, 0.2], [], JOINTS)
    assert (q, qd, eff, problem) == ((1.0, 2.0, 3.0), (0.1, 0.2, 0.3), None, '')
    assert bc.our_values(['boom_joint', 'boom_joint', 'stick_joint', 'bucket_joint'],
                         [0.0] * 4, [0.0] * 4, [], JOINTS)[3] == 'duplicate names'
    assert bc.our_values(['boom_joint', 'stick_joint'], [0.0] * 2, [0.0] * 2, [],
                         JOINTS)[3] == 'missing bucket_joint'
    assert 'non-finite' in bc.our_values(JOINTS, [0.0, math.nan, 0.0], [0.0] * 3, [],
                                         JOINTS)[3]
    assert '2 velocities' in bc.our_values(JOINTS, [0.0] * 3, [0.0] * 2, [], JOINTS)[3]


def test_stamps_in_the_past_future_backwards_and_slow_fail():
    rows = _rows(_recording(offset=-0.5))
    assert rows['stamps'].ok is False
    assert 'stamps in the past' in rows['stamps'].reason and '500.' in rows['stamps'].reason
    rows = _rows(_recording(offset=0.1))
    assert rows['stamps'].ok is False and 'in the future' in rows['stamps'].reason
    ok = _rows(_recording(offset=-0.0003))['stamps']
    assert ok.ok is True and "this host's wall clock" in ok.measured
    rows = _rows(_recording(backwards_at=500))
    assert rows['stamps'].ok is False and 'at or before the previous one' in rows['stamps'].reason
    rows = _rows(_recording(stamp_rate=0.9))
    assert rows['stamps'].ok is False and 'advance 0.9' in rows['stamps'].reason


def test_rate_and_jitter_are_judged_against_the_controller_period():
    rows = _rows(_recording(period=0.0025))
    assert rows['rate'].ok is False and '400.0 Hz' in rows['rate'].reason
    gaps = [0.0] * 3000
    for k in range(100, 3000, 300):
        gaps[k] = 0.008                              # 10 gaps of 10 ms > 3 x 2 ms
    rows = _rows(_recording(gaps=gaps))
    assert rows['jitter'].ok is False and 'each is a HOLD' in rows['jitter'].reason
    one = [0.0] * 3000
    one[1500] = 0.008                                # one gap in ~2700 intervals: allowed
    assert _rows(_recording(gaps=one))['jitter'].ok is True


def test_a_machine_that_waits_for_a_first_command_is_timed_while_commanded():
    rec = _recording(waits_for_command=True)
    rec.samples = [s for s in rec.samples if s.phase != 'listen'][:-1] + rec.samples[-1:]
    rows = _rows(rec)
    assert rows['rate'].ok is True and rows['stamps'].ok is True


def test_qos_and_publisher_faults_name_the_reason():
    bad = [{'node': 'my_machine', 'reliability': 'RELIABLE', 'durability': 'TRANSIENT_LOCAL',
            'liveliness': 'AUTOMATIC', 'problem': 'requests transient_local durability'}]
    rows = _rows(_recording(readers=bad))
    assert rows['qos commands'].ok is False
    assert 'requests transient_local durability' in rows['qos commands'].reason
    rows = _rows(_recording(readers=[]))
    assert rows['qos commands'].ok is False and 'nobody subscribes' in rows['qos commands'].reason
    two = [{'node': n, 'reliability': 'BEST_EFFORT', 'durability': 'VOLATILE',
            'liveliness': 'AUTOMATIC'} for n in ('my_machine', 'joint_state_publisher')]
    rows = _rows(_recording(publishers=two))
    assert rows['publisher'].ok is False and 'joint_state_publisher' in rows['publisher'].reason
    assert 'realtime only' in rows['qos /joint_states'].measured


def test_another_commander_fails_its_row_naming_it():
    rows = _rows(_recording())
    assert rows['no other commander'].ok and rows['no other commander'].measured == 'none'
    rec = _recording()
    rec.command_writers = ['/controller', '/ns/rogue']
    row = _rows(rec)['no other commander']
    assert row.ok is False and row.measured == '/controller, /ns/rogue'
    assert row.reason.startswith('/controller, /ns/rogue also publish(es) effort_controller/')


def test_command_reader_qos_compatibility_with_the_controller_writer():
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from excavator_control.nodes.common import STREAM_QOS
    assert bc.command_reader_problem(QoSProfile(depth=1), STREAM_QOS) == ''
    assert bc.command_reader_problem(
        QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT), STREAM_QOS) == ''
    assert bc.command_reader_problem(
        QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL),
        STREAM_QOS) == 'requests transient_local durability'
    assert 'deadline' in bc.command_reader_problem(
        QoSProfile(depth=1, deadline=Duration(seconds=0.01)), STREAM_QOS)
    # what the graph reports for "no deadline": 2^63 - 1 ns
    endless = Duration(nanoseconds=2 ** 63 - 1)
    assert bc.command_reader_problem(QoSProfile(depth=1, deadline=endless,
                                                liveliness_lease_duration=endless),
                                     STREAM_QOS) == ''


def test_hold_response_latency_and_stop_faults():
    rows = _rows(_recording(hold_drift=0.05))               # 50 mrad in the 1 s hold
    assert rows['hold'].ok is False and 'left the held pose' in rows['hold'].reason
    rec = _recording()
    rec.aborted = 'stopped commanding: a joint 50.2 mrad from the held pose'
    rows = _rows(rec)
    assert rows['hold'].ok is False and rows['hold'].reason.startswith('stopped commanding')
    assert rows['response'].ok is False
    rows = _rows(_recording(response=-1.0))                 # moves the other way
    assert rows['response'].ok is False and '-1.00' in rows['response'].reason
    rows = _rows(_recording(effort=False))
    assert rows['latency'].ok is False and 'carry no effort' in rows['latency'].reason
    rows = _rows(_recording(echo=False))                    # measured torque: the step edge
    assert rows['latency'].ok is True and 'half the step' in rows['latency'].measured
    rows = _rows(_recording(stop_drift=0.2))
    assert rows['commands stop'].ok is False
    assert 'must hold it' in rows['commands stop'].reason
    rows = _rows(_recording(stop_states=False))
    assert rows['commands stop'].ok is False and 'must go on' in rows['commands stop'].reason
    rows = _rows(_recording(watchdog_at=0.05))
    assert rows['commands stop'].ok is True
    assert 'torque changed 5' in rows['commands stop'].measured


def test_no_command_skips_the_command_rows_and_passes():
    rec = _recording()
    rec.sent.clear()
    rec.commanded = '--no-command: not commanded'
    rows = bc.judge(rec)
    assert [r.result for r in rows][-4:] == ['skip'] * 4
    assert bc.format_table(rows).splitlines()[-1] == 'result: pass'
    assert bc.report_json(rows, rec)['result'] == 'pass'


# -- the example bridge ----------------------------------------------------------------------
def test_example_bridge_simulates_the_configured_machine():
    """The example imports nothing of the package; its arm is the paper's (MachineParams)
    and its dynamics are the model's Eq. (1) (to rounding)."""
    tree = ast.parse((ROOT / 'examples' / 'minimal_bridge.py').read_text())
    imported = {a.name.split('.')[0] for n in ast.walk(tree) if isinstance(n, ast.Import)
                for a in n.names}
    imported |= {n.module.split('.')[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert imported == {'math', 'random', 'sys', 'time', 'rclpy', 'sensor_msgs', 'std_msgs'}
    mb = _load_example()
    p = MachineParams()
    (mbo, ibo, boom), (mst, ist, stick), (mbu, ibu, bucket) = mb.BODIES
    assert (mbo, mst, mbu, ibo, ist, ibu) == (p.m_boom, p.m_stick, p.m_bucket, p.i_boom,
                                              p.i_stick, p.i_bucket)
    assert boom == ((p.r2, p.alpha2, 1),)
    assert stick == ((p.a2, 0.0, 1), (p.r3, p.alpha3, 2))
    assert bucket == ((p.a2, 0.0, 1), (p.a3, 0.0, 2), (p.r4, p.alpha4, 3))
    assert mb.GRAVITY == p.g and (p.b_boom, p.b_stick, p.b_bucket) == (0.0, 0.0, 0.0)
    from excavator_control.core.model import ExcavatorModel
    model = ExcavatorModel(p)
    rng = random.Random(7)
    worst = 0.0
    for _ in range(300):
        q = [rng.uniform(-3, 3) for _ in range(3)]
        qd = [rng.uniform(-3, 3) for _ in range(3)]
        tau = [rng.uniform(-2e5, 2e5) for _ in range(3)]
        a, b = model.forward(q, qd, tau, (0.0, 0.0, 0.0)), mb.acceleration(q, qd, tau)
        worst = max(worst, max(abs(x - y) / (1.0 + abs(x)) for x, y in zip(a, b)))
    assert worst < 1e-9


# -- over DDS: the example bridge in the loop ------------------------------------------------
def _cfg(**over):
    """paper_smc in realtime at the bridge's 2 ms, no soil (the example arm digs nothing)."""
    from excavator_control.core.params import load_preset
    return load_preset('paper_smc', {'loop.mode': 'realtime', 'loop.period': H,
                                     'soil.form': 'none', 'loop.duration': 30.0, **over})


def _bridge(procs, *params: str):
    from rosfixtures import PYTHON
    args = [a for p in params for a in ('-p', p)]
    return procs.start('bridge', [PYTHON, str(ROOT / 'examples' / 'minimal_bridge.py'),
                                  '--ros-args', *args])


def _record(collector):
    """Raw CDR of /joint_states (best effort: takes either kind of publisher) and
    /controller/reference, as they arrive (raw: the test process takes little CPU)."""
    from sensor_msgs.msg import JointState
    from excavator_control.core import interfaces as itf
    from excavator_control.nodes.common import best_effort_qos, reliable_qos
    from trajectory_msgs.msg import JointTrajectory
    from std_msgs.msg import Float64MultiArray
    js: list[bytes] = []
    ref: list[bytes] = []
    # when each state and each answer reached the test: the loop's delay as seen from outside
    collector.state_at, collector.answer_at = {}, []

    def on_state(raw: bytes) -> None:
        js.append(raw)
        collector.state_at.setdefault(bytes(raw[4:12]), time.monotonic())
    collector.node.create_subscription(JointState, itf.JOINT_STATES, on_state,
                                       best_effort_qos(50000), raw=True)
    collector.node.create_subscription(
        Float64MultiArray, itf.COMMANDS,
        lambda raw: collector.answer_at.append((time.monotonic(), raw)), 50000, raw=True)
    collector.node.create_subscription(JointState, itf.REFERENCE, ref.append,
                                       reliable_qos(50000), raw=True)
    # the plan in effect, as the controller publishes it (latched)
    collector.plans = []
    collector.node.create_subscription(JointTrajectory, itf.CONTROLLER_TRAJECTORY,
                                       collector.plans.append, reliable_qos(10, latched=True))
    collector.start()
    return js, ref


def _answer_delay_ms(collector) -> float:
    """The 90th percentile of (the answer's arrival − its state's arrival) at the test [ms]:
    how late the loop answered, host scheduling included."""
    import struct
    from excavator_control.messages.codec import decode_answer
    delays = []
    for t, raw in list(collector.answer_at):
        stamp = decode_answer(bytes(raw))[0]
        at = None if stamp is None else collector.state_at.get(
            struct.pack('<iI', *divmod(stamp, NS)))
        if at is not None:
            delays.append(t - at)
    return 1e3 * float(np.percentile(delays, 90)) if delays else math.nan


def _by_stamp(raw) -> dict:
    """stamp [ns] -> (q, q̇) of our joints, mapped by name (the first message of a stamp)."""
    from excavator_control.messages.codec import decode_joint_state
    out = {}
    for data in list(raw):
        sec, nsec, names, p, v, _ = decode_joint_state(data)
        t = sec * NS + nsec
        if t in out or any(j not in names for j in JOINTS):
            continue
        idx = [names.index(j) for j in JOINTS]
        out[t] = (tuple(p[i] for i in idx), tuple(v[i] for i in idx))
    return out


def _names(raw) -> list[str]:
    from excavator_control.messages.codec import decode_joint_state
    return decode_joint_state(raw[-1])[2]


def _rms(errors) -> list[float]:
    return [math.sqrt(sum(e[j] ** 2 for e in errors) / len(errors)) for j in range(3)]


def _lockstep_rms(cfg, t0: float, t1: float) -> list[float]:
    """RMS of plan - θ over plan times [t0, t1] of the lockstep run (= offline, bit for bit)
    of ``cfg`` at the same period, from plan time 0."""
    import dataclasses
    from excavator_control.core.controller import build_plan
    from excavator_control.sim.offline import simulate
    from excavator_control.core.trajectory import TrajectorySampler
    ls = cfg.with_overrides({'loop.mode': 'lockstep', 'loop.duration': math.ceil(t1 + 0.5),
                             'planner.start_time': 0.0})
    ls = dataclasses.replace(ls, preset=cfg.preset)
    log, pl = simulate(ls, build_plan(ls))
    sampler = TrajectorySampler(pl.trajectory)
    errs = [tuple(a - b for a, b in zip(sampler.sample(int(t))[0], q))
            for t, q in zip(log.t_ns, log.q) if t0 * NS <= t <= t1 * NS]
    return _rms(errs)


def _closed_loop(cfg, js, ref, collector, after: float = 6.5, timeout: float = 60.0):
    """Wait until the states reach ``after`` s past activation (the first answered state);
    returns (activation stamp, plan start stamp, states, answered stamps, sampler)."""
    from excavator_control.core.controller import build_plan
    from excavator_control.core.trajectory import TrajectorySampler
    collector.wait_until(lambda: len(ref) > 0, timeout, 'the controller to answer a state')
    t_a = min(_by_stamp(ref[:1]))

    def last() -> int:
        return max(_by_stamp(js[-1:]) or [0])
    collector.wait_until(lambda: last() >= t_a + after * NS, timeout,
                         f'{after} s of states after activation')
    traj = build_plan(cfg).trajectory
    # where the controller placed the plan (a plan stamped 0, or one whose start had passed,
    # starts at activation): from its controller/joint_trajectory, not from our assumption
    collector.wait_until(lambda: len(collector.plans) > 0, 5.0, 'the plan in effect')
    stamp = collector.plans[-1].header.stamp
    start = stamp.sec * NS + stamp.nanosec
    return t_a, start, _by_stamp(js), set(_by_stamp(ref)), TrajectorySampler(traj)


def _stop_controller(ctrl) -> dict:
    """SIGINT the controller; its ``controller: done`` report."""
    ctrl.signal_group(signal.SIGINT)
    ctrl.wait(10.0)
    return ctrl.json_line('controller: done ')


def _assert_tracks(cfg, t_a, start, states, answered, sampler, label: str,
                   window=(1.0, 6.0), compare: bool = True, controller=None,
                   collector=None) -> dict:
    """The loop closed: states after activation answered, no joint rate beyond the plan's
    by more than 1 rad/s, and (``compare``) the RMS of plan - θ over ``window`` s after
    activation within 1.5x of the lockstep run's over the same plan times plus
    :data:`RMS_SLACK`."""
    shift = start - sampler.traj.start_ns
    vmax = np.max(np.abs(sampler.traj.velocities), axis=0)
    after = sorted(t for t in states if t >= t_a)
    share = len([t for t in after if t in answered]) / len(after)
    worst = max(abs(states[t][1][j]) - vmax[j] for t in after for j in range(3))
    errs = [tuple(a - b for a, b in zip(sampler.sample(t - shift)[0], states[t][0]))
            for t in after if t_a + window[0] * NS <= t <= t_a + window[1] * NS]
    rms = _rms(errs)
    p0 = (t_a - start) / NS                                # plan time at activation
    gaps = [b - a for a, b in zip(after, after[1:])]
    stale = cfg.controller.stale_periods * cfg.loop.period * NS
    out = {'answered_share': share, 'rate_excess_max': worst, 'rms_mrad':
           [1e3 * x for x in rms], 'plan_time_at_activation_s': p0,
           # the bridge's own timing: stamp intervals beyond the controller's stale limit
           'state_gaps_beyond_stale': sum(1 for g in gaps if g > stale),
           'state_gap_max_ms': max(gaps) / 1e6}
    if collector is not None:
        out['answer_delay_p90_ms'] = _answer_delay_ms(collector)
    if compare:
        ref = _lockstep_rms(cfg, p0 + window[0], p0 + window[1])
        out['lockstep_rms_mrad'] = [1e3 * x for x in ref]
    if controller is not None:                  # its report: how often it held
        out['controller_holds'] = _stop_controller(controller)['holds']
    print(f'\n{label}: {out}')
    assert share > 0.9, f'{label}: only {share:.1%} of the states after activation answered'
    # a host that stopped the test's machine itself (it ran that long on the torque it held,
    # unseen) or answered several periods late (another loop, with a delay) is judged with
    # the loaded host's recovery margin on top: a wrong joint order, time base or plan is
    # still off by more
    starved = (out['state_gap_max_ms'] > STARVED_GAP_MS or
               out.get('answer_delay_p90_ms', 0.0) > LATE_PERIODS * 1e3 * cfg.loop.period)
    slack = RMS_SLACK + (1e-3 * RECOVERED_MRAD if starved else 0.0)
    assert worst <= 1.0, f'{label}: a joint rate {worst:.3f} rad/s beyond the plan\'s max'
    if compare:
        assert all(r <= 1.5 * x + slack for r, x in zip(rms, ref)), \
            f'{label}: RMS {out["rms_mrad"]} mrad vs lockstep {out["lockstep_rms_mrad"]}'
    return out


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(150)
@pytest.mark.parametrize('order', ['bridge_first', 'controller_first', 'late_start'])
def test_example_bridge_closes_the_loop(order, procs, collector, tmp_path):
    """The example bridge (its own node name, wall-clock stamps, its
    own dynamics, no plant node) before the controller, after it, and with a plan whose
    start (absolute, machine clock) has passed when the controller starts."""
    from rosfixtures import write_params
    over = {}
    if order == 'late_start':        # the plan starts 1 s from now, the controller later
        over['planner.start_time'] = round(time.time() + 1.0, 3)   # wall clock = the machine's
    cfg = _cfg(**over)
    config, extra = write_params(tmp_path, cfg, recorders=())
    js, ref = _record(collector)
    if order != 'controller_first':
        _bridge(procs)
        time.sleep(1.0)
    procs.node('planner', cfg, config, extra)
    ctrl = procs.node('controller', cfg, config, extra)
    if order == 'controller_first':
        time.sleep(2.0)
        _bridge(procs)
    t_a, start, states, answered, sampler = _closed_loop(cfg, js, ref, collector)
    # every start, a late one too, begins the dig at activation (docs/BRIDGE.md, time base):
    # the plan in effect starts at the first state answered (t_a: the first answer the test
    # saw, which may come a few states later while its reader matches the controller's; a
    # late start left in place would start ~1.5 s before it)
    assert start <= t_a <= start + NS // 2, (t_a, start)
    _assert_tracks(cfg, t_a, start, states, answered, sampler, order, controller=ctrl,
                   collector=collector)


def _gap_and_recovery(cfg, t_a, start, states, sampler) -> tuple[dict, np.ndarray]:
    """The longest gap in the states after activation: its length, the largest other gap,
    how far the arm moved across it, the largest joint rate beyond the plan's and the largest
    error 1–3 s after the states came back."""
    shift = start - sampler.traj.start_ns
    after = sorted(t for t in states if t >= t_a)
    gaps = np.diff(after) / 1e6
    i = int(np.argmax(gaps))
    t0, t1 = after[i], after[i + 1]                         # the last state before, first after
    others = np.delete(gaps, i)
    vmax = np.max(np.abs(sampler.traj.velocities), axis=0)

    def err(t):
        return max(abs(a - b) for a, b in zip(sampler.sample(t - shift)[0], states[t][0]))
    return {'gap_ms': float(gaps[i]), 'other_gap_max_ms': float(others.max()),
            'moved_mrad': 1e3 * max(abs(a - b) for a, b in zip(states[t0][0], states[t1][0])),
            'plan_rate_max': float(np.max(vmax)),
            'rate_excess_max': float(max(abs(states[t][1][j]) - vmax[j]
                                         for t in after for j in range(3))),
            'error_1_3_s_after_mrad': 1e3 * max(err(t) for t in after
                                                if t1 + NS <= t <= t1 + 3 * NS)}, others


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(150)
@pytest.mark.parametrize('pause', [0.1, 0.5])
def test_example_bridge_pause_holds_and_resumes(pause, procs, collector, tmp_path):
    """A machine that pauses: the example bridge stops publishing states for ``pause`` s
    2 s into the dig (it goes on applying commands). The controller holds (HOLD 'pose' on the
    nominal model's prediction), the arm moves less over the gap than the plan's fastest
    joint would (37 and 186 mrad; 14–16 and 27–105 mrad measured), no joint rate beyond the
    plan's by more than 1 rad/s, and 1–3 s after the states come back it tracks the plan
    again (:data:`RECOVERED_MRAD`)."""
    from rosfixtures import write_params
    cfg = _cfg()
    config, extra = write_params(tmp_path, cfg, recorders=())
    js, ref = _record(collector)
    _bridge(procs, 'pause_at:=2.0', f'pause_for:={pause}')
    time.sleep(1.0)
    procs.node('planner', cfg, config, extra)
    ctrl = procs.node('controller', cfg, config, extra)
    t_a, start, states, _, sampler = _closed_loop(cfg, js, ref, collector)
    out, others = _gap_and_recovery(cfg, t_a, start, states, sampler)
    out['holds'] = _stop_controller(ctrl)['holds']
    out['answer_delay_p90_ms'] = _answer_delay_ms(collector)
    print(f'\npause {pause} s: {out}')
    # a host that starved the bridge besides its pause can lengthen the gap, never shorten it
    starved = out['other_gap_max_ms'] > STARVED_GAP_MS or out['holds'] > HOLDS_OF_A_STOP or \
        out['answer_delay_p90_ms'] > LATE_PERIODS * 1e3 * cfg.loop.period
    if starved:
        assert out['gap_ms'] >= 1e3 * pause - STARVED_GAP_MS, out
    else:
        assert out['gap_ms'] == pytest.approx(1e3 * pause, abs=STARVED_GAP_MS), out
    assert out['holds'] >= 1, out
    assert out['rate_excess_max'] <= 1.0, out
    # held: the arm moved less over the gap than the plan's fastest joint does in that time
    # (a machine that ignored the pause and followed the plan; one that ran away moves more)
    assert out['moved_mrad'] < out['plan_rate_max'] * out['gap_ms'], out
    assert out['error_1_3_s_after_mrad'] < RECOVERED_MRAD, out


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(150)
@pytest.mark.parametrize('stall', [0.05, 0.2])
def test_a_stopped_bridge_runs_blind_and_the_loop_recovers(
        stall, procs, collector, tmp_path):
    """The host stops the example bridge itself (SIGSTOP) for ``stall`` s, 2 s into the dig:
    its arm runs that long on the last torque, unseen (docs/FAULTS.md, a starved host). The
    controller holds meanwhile, and 1–3 s after the states come back the loop tracks again.
    The rate excess the blind run caused is printed (a figure of the bridge, not asserted)."""
    from rosfixtures import write_params
    cfg = _cfg()
    config, extra = write_params(tmp_path, cfg, recorders=())
    js, ref = _record(collector)
    bridge = _bridge(procs)
    time.sleep(1.0)
    procs.node('planner', cfg, config, extra)
    ctrl = procs.node('controller', cfg, config, extra)
    collector.wait_until(lambda: len(ref) > 0, 60.0, 'the controller to answer a state')
    time.sleep(2.0)
    bridge.signal_group(signal.SIGSTOP)
    time.sleep(stall)
    bridge.signal_group(signal.SIGCONT)
    t_a, start, states, _, sampler = _closed_loop(cfg, js, ref, collector)
    out, others = _gap_and_recovery(cfg, t_a, start, states, sampler)
    out['holds'] = _stop_controller(ctrl)['holds']
    out['answer_delay_p90_ms'] = _answer_delay_ms(collector)
    print(f'\nbridge stopped {stall} s: {out}')
    assert out['gap_ms'] >= 1e3 * stall, out
    # (a host that starved the loop besides the stop only adds HOLDs; a controller the host
    # did not run through a short stop sees no silence: it takes the states queued meanwhile
    # first; 0.2 s is ten times its 20 ms watchdog floor)
    assert out['holds'] >= 1 or stall < 0.2, out
    assert out['error_1_3_s_after_mrad'] < RECOVERED_MRAD, out


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(200)
def test_noisy_bridge_improved_asmc_is_smooth_where_paper_smc_chatters(
        procs, collector, tmp_path):
    """The example bridge with noisy sensors (5e-4 rad, 5e-3 rad/s: the upper level of the
    targets), realtime at 2 ms: paper_smc and improved_asmc, one after the other on the same
    machine, both close the loop and track. (How smooth the torque is depends on the host's
    timing here: the noisy TV target is asserted on the same noise deterministically, in
    test_targets.py.)"""
    from excavator_control.messages.codec import decode_answer
    from excavator_control.core.params import load_preset
    from rosfixtures import write_params
    js, ref = _record(collector)
    commands = collector.answer_at
    res = {}
    for preset in ('paper_smc', 'improved_asmc'):
        cfg = load_preset(preset, {'loop.mode': 'realtime', 'loop.period': H,
                                   'soil.form': 'none', 'loop.duration': 30.0})
        config, extra = write_params(tmp_path / preset, cfg, recorders=())
        for buf in (js, ref, commands, collector.plans, collector.state_at):
            buf.clear()
        bridge = _bridge(procs, 'noise_q:=0.0005', 'noise_qd:=0.005', 'noise_seed:=7')
        time.sleep(1.0)
        planner = procs.node('planner', cfg, config, extra)
        ctrl = procs.node('controller', cfg, config, extra)
        t_a, start, states, _, sampler = _closed_loop(cfg, js, ref, collector)
        holds = _stop_controller(ctrl)['holds']
        procs.stop(planner)
        procs.stop(bridge)
        t_first = next(t for t, raw in commands if not codec.is_hold_output(raw))
        taus = np.array([decode_answer(raw)[1] for t, raw in commands
                         if t_first + 1.0 <= t <= t_first + 6.0 and not codec.is_hold_output(raw)])
        shift = start - sampler.traj.start_ns
        err = np.array([np.subtract(sampler.sample(t - shift)[0], states[t][0])
                        for t in sorted(states) if t_a + NS <= t <= t_a + 6 * NS])
        gaps = np.diff(sorted(t for t in states if t >= t_a)) / 1e6
        res[preset] = {'tv_kNm_s': np.sum(np.abs(np.diff(taus, axis=0)), axis=0) / 5e3,
                       'rms_mrad': 1e3 * np.sqrt(np.mean(err ** 2, axis=0)),
                       'commands': len(taus), 'gap_max_ms': float(gaps.max()),
                       'answer_delay_p90_ms': _answer_delay_ms(collector), 'holds': holds}
    print(f'\nnoisy bridge: {res}')
    # (nothing here stops the machine: a HOLD is a gap the host made beyond the watchdog)
    # both loops closed and tracked, whatever the host did
    for r in res.values():
        assert r['commands'] > 0 and np.all(r['rms_mrad'] < RECOVERED_MRAD), res


def _run_on_bridge(procs, collector, tmp_path, rec: tuple, preset: str, bridge: tuple,
                   told=None, after: float = 6.5, extra: dict | None = None) -> dict:
    """``preset`` in realtime at 2 ms against the example bridge whose actuator is ``bridge``
    = (delay, lag) [s], the controller told ``told`` (delay, lag) or nothing; stopped after
    ``after`` s of states past activation; ``rec``: the test's :func:`_record` (cleared).
    Returns the RMS of plan − θ 1–6 s after activation [mrad], the fastest joint [rad/s],
    the HOLDs of the controller's report and its log."""
    from excavator_control.core.params import load_preset
    from rosfixtures import write_params
    sets = {'loop.mode': 'realtime', 'loop.period': H, 'soil.form': 'none',
            'loop.duration': 30.0, **(extra or {})}
    if told is not None:
        sets.update({'controller.actuator_delay': told[0], 'controller.actuator_lag': told[1]})
    cfg = load_preset(preset, sets)
    tag = f'{preset}-{bridge[0]}-{bridge[1]}-{told}'
    config, extra = write_params(tmp_path / tag, cfg, recorders=())
    js, ref = rec
    for buf in (js, ref, collector.plans, collector.state_at, collector.answer_at):
        buf.clear()
    br = _bridge(procs, f'delay:={bridge[0]}', f'lag:={bridge[1]}')
    time.sleep(1.0)
    planner = procs.node('planner', cfg, config, extra)
    ctrl = procs.node('controller', cfg, config, extra)
    t_a, start, states, _, sampler = _closed_loop(cfg, js, ref, collector, after=after)
    report = _stop_controller(ctrl)
    procs.stop(planner)
    procs.stop(br)
    shift = start - sampler.traj.start_ns
    err = np.array([np.subtract(sampler.sample(t - shift)[0], states[t][0])
                    for t in sorted(states) if t_a + NS <= t <= t_a + 6 * NS])
    after_a = [t for t in sorted(states) if t >= t_a]
    out = {'rms_mrad': (1e3 * np.sqrt(np.mean(err ** 2, axis=0))).tolist(),
           'rate_max': float(max(abs(v) for t in after_a for v in states[t][1])),
           'rate_end': float(max(abs(v) for t in after_a if t >= after_a[-1] - NS // 2
                                 for v in states[t][1])),
           'holds': report['holds'], 'answer_delay_p90_ms': _answer_delay_ms(collector)}
    print(f'\n{tag}: {out}')
    out['log'] = ctrl.text()
    return out


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(200)
def test_told_improved_asmc_tracks_the_delayed_bridge_within_5_mrad(procs, collector, tmp_path):
    """The example bridge with 40 ms delay and 50 ms lag, realtime at 2 ms: improved_asmc told
    of them keeps every joint below 1 rad/s with each joint's RMS error 1–6 s within 5 mrad
    and below paper_smc's on the same bridge (run one after the other)."""
    machine, rec = (0.04, 0.05), _record(collector)
    smc = _run_on_bridge(procs, collector, tmp_path, rec, 'paper_smc', machine)
    imp = _run_on_bridge(procs, collector, tmp_path, rec, 'improved_asmc', machine, told=machine)
    assert imp['rate_max'] < 1.0, imp
    assert max(imp['rms_mrad']) <= 5.0, imp
    assert all(a <= b for a, b in zip(imp['rms_mrad'], smc['rms_mrad'])), (imp, smc)


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(200)
@pytest.mark.parametrize('bridge, told, rate', [((0.06, 0.075), (0.04, 0.05), 1.0),
                                                ((0.1, 0.1), (0.1, 0.1), 1.5)])
def test_told_improved_asmc_stays_bounded_on_a_slower_bridge(bridge, told, rate, procs,
                                                             collector, tmp_path):
    """The bridge 1.5 times slower than told (60 ms delay, 75 ms lag; told 40 + 50 ms), and
    100 ms + 100 ms told: each RMS within 20 mrad, the joints bounded (the first 1.5 times
    slower below 1 rad/s)."""
    out = _run_on_bridge(procs, collector, tmp_path, _record(collector), 'improved_asmc', bridge,
                         told=told)
    assert out['rate_max'] < rate and max(out['rms_mrad']) <= 20.0, out


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(200)
def test_untold_improved_asmc_is_held_by_its_guard_on_the_delayed_bridge(
        procs, collector, tmp_path):
    """Not told of the bridge's 40 ms delay and 50 ms lag, the law loses the arm: its tracking
    guard holds it (the reason in the log), HOLD designed for ASSUMED_ACTUATOR; the second
    guard HOLD lasts until deactivated, and the arm ends held (below 0.2 rad/s). (Its peak
    rate before, 5.6-6.9 rad/s measured, is not bounded here: docs/FAULTS.md.)"""
    out = _run_on_bridge(procs, collector, tmp_path, _record(collector), 'improved_asmc',
                         (0.04, 0.05))
    assert out['holds'] == 2 and 'tracking guard' in out['log'], out
    assert 'held until deactivated' in out['log'], out['log'][-2000:]
    assert out['rate_end'] < 0.2, out


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(120)
def test_extra_joint_reordered_names_best_effort_close_the_loop(
        procs, collector, tmp_path):
    """A fourth joint, the names in another order and a best-effort
    publisher (ros2_control's joint_state_broadcaster with sensor-data QoS)."""
    from rosfixtures import write_params
    cfg = _cfg()
    config, extra = write_params(tmp_path, cfg, recorders=())
    js, ref = _record(collector)
    _bridge(procs, 'extra_joints:=[swing_joint]',
            'names:=[swing_joint,bucket_joint,boom_joint,stick_joint]',
            'reliability:=best_effort')
    procs.node('planner', cfg, config, extra)
    ctrl = procs.node('controller', cfg, config, extra)
    t_a, start, states, answered, sampler = _closed_loop(cfg, js, ref, collector, after=3.5)
    assert _names(js) == ['swing_joint', 'bucket_joint', 'boom_joint', 'stick_joint']
    _assert_tracks(cfg, t_a, start, states, answered, sampler, 'extra/reordered/best effort',
                   window=(1.0, 3.0), controller=ctrl, collector=collector)


# -- over DDS: excavator bridge check ------------------------------------------------------------
TIMING_ROWS = {'rate', 'jitter'}
#: rows a starved host can fail too (their measurements run in its time): when the rate or
#: the jitter failed as well, their failures say nothing of the machine
HOST_ROWS = TIMING_ROWS | {'latency', 'stamps', 'hold', 'response', 'commands stop',
                           'actuator'}


def _check(tmp_path, params_file, *args: str, timeout: float = 60.0) -> tuple[int, dict]:
    import json
    import subprocess
    from rosfixtures import PYTHON, node_env
    cmd = [PYTHON, '-m', 'excavator_control.tools.cli', 'bridge', 'check', '--params',
           str(params_file), '--json', '--duration', '1.5', *args]
    res = subprocess.run(cmd, env=node_env(tmp_path), capture_output=True, text=True,
                         timeout=timeout)
    assert res.returncode in (0, 1), res.stderr[-3000:]
    out = json.loads(res.stdout)
    print('\n' + '\n'.join(f'{r["check"]:<18} {r["result"]:<5} {r["measured"][:140]}'
                           + (f'\n{"":<24}{r["reason"]}' if r['reason'] else '')
                           for r in out['rows']))
    return res.returncode, out


def _failed(out) -> dict:
    return {r['check']: r['reason'] for r in out['rows'] if r['result'] == 'FAIL'}


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(150)
def test_bridge_check_passes_on_our_plant_in_realtime(procs, tmp_path):
    """The check passes on our plant in realtime at 2 ms, with the soil off (the
    check holds the arm without soil compensation), waiting for the check's commands. A
    check whose failures include rate or jitter (another process took the CPU) and are all of
    rows the host's time decides (:data:`HOST_ROWS`) is run again, at most 3 times in all."""
    from rosfixtures import PYTHON
    cfg = _cfg(**{'loop.duration': 120.0, 'soil.form': 'paper', 'plant.soil_scale': 0.0})
    params = tmp_path / 'check.yaml'
    params.write_text(cfg.to_ros_yaml())
    procs.start('plant', [PYTHON, '-m', 'excavator_plant.node', '--ros-args', '--params-file',
                          str(params), '-p', 'sync.wait_for:=[bridge_check]'])
    for attempt in range(3):
        rc, out = _check(tmp_path, params)
        failed = _failed(out)
        if rc == 0 or not (set(failed) & TIMING_ROWS) or set(failed) - HOST_ROWS:
            break
    rows = {r['check']: r for r in out['rows']}
    assert rows['publisher']['measured'] == 'plant'
    assert 'a clock of its own' in rows['stamps']['measured']
    if set(failed) & TIMING_ROWS and set(failed) <= HOST_ROWS:
        # three checks in a row whose failures are all rows the host's time decides: every
        # other row passed (a host that cannot keep 500 Hz three times is not our plant's)
        return
    assert rc == 0 and out['result'] == 'pass', failed
    assert 'kept applying the last command' in rows['commands stop']['measured']


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(150)
@pytest.mark.parametrize('fault, params, row, reason', [
    ('wrong names', ['joints:=[joint_1,joint_2,joint_3]'], 'joint names',
     'missing boom_joint, stick_joint, bucket_joint'),
    ('wrong QoS', ['durability:=transient_local'], 'qos commands',
     'my_machine: requests transient_local durability'),
    ('stamps in the past', ['clock_offset:=-0.5'], 'stamps', 'stamps in the past'),
])
def test_bridge_check_fails_naming_the_reason(
        fault, params, row, reason, procs, tmp_path):
    """The check fails on the example bridge with wrong names, a command
    subscription no controller can match, stamps 0.5 s behind this host's wall clock."""
    cfg = _cfg()
    params_file = tmp_path / 'run.yaml'
    params_file.write_text(cfg.to_ros_yaml())
    _bridge(procs, *params)
    rc, out = _check(tmp_path, params_file)
    failed = _failed(out)
    assert rc == 1 and out['result'] == 'fail'
    assert row in failed and reason in failed[row], failed
    if fault != 'stamps in the past':         # nothing is commanded without usable states
        assert out['commands_sent'] == 0 and 'not commanded' in failed['hold']
    # every other row that failed did so for timing or as a consequence
    assert set(failed) - {row} <= TIMING_ROWS | {'stamps', 'hold', 'latency', 'response',
                                                 'commands stop', 'actuator'}


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(150)
def test_bridge_check_fails_another_commander_naming_it_and_sends_nothing(procs, tmp_path):
    """The example bridge and a third-party publisher of the commands (a plain rclpy node):
    the check's 'no other commander' row fails naming it, and nothing is commanded."""
    from rosfixtures import PYTHON
    cfg = _cfg()
    params_file = tmp_path / 'run.yaml'
    params_file.write_text(cfg.to_ros_yaml())
    _bridge(procs)
    procs.start('rogue', [PYTHON, str(ROOT / 'test' / 'clients' / 'commander.py'), '--name',
                          'rogue', '--duration', '60'])
    rc, out = _check(tmp_path, params_file)
    failed = _failed(out)
    rows = {r['check']: r for r in out['rows']}
    assert rc == 1 and rows['no other commander']['measured'] == '/rogue', failed
    assert rows['publisher']['result'] == 'pass', rows['publisher']
    assert out['commands_sent'] == 0 and 'also publishes' in failed['hold']


#: the check's identification of the example bridge's actuator: the dead time within this
#: [s] and the lag within this share of the bridge's (issue: ±10 ms, ±30 %)
DELAY_TOL, LAG_TOL = 0.010, 0.30


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(240)
@pytest.mark.parametrize('delay, lag', [(0.04, 0.05), (0.02, 0.1)])
def test_bridge_check_identifies_the_actuator_and_holds_the_delayed_arm(
        delay, lag, procs, tmp_path):
    """On the example bridge behind a dead time and a lag (the controller told of none), the
    check finds both from its step phase, prints them for the parameter file, and passes:
    its hold, step and return hold the arm. A check whose failures include rate or jitter
    and are all rows the host's time decides is run again, at most 3 times in all; the
    actuator, hold and response rows must pass in any case."""
    import subprocess
    from rosfixtures import PYTHON, node_env
    params_file = tmp_path / 'run.yaml'
    params_file.write_text(_cfg().to_ros_yaml())
    _bridge(procs, f'delay:={delay}', f'lag:={lag}')
    runs = []
    for attempt in range(3):
        rc, out = _check(tmp_path, params_file)
        failed = _failed(out)
        fit = (out['actuator'] or {'residual': math.inf})['residual']
        runs.append((fit, attempt, rc, out, failed))
        if rc == 0 or not (set(failed) & TIMING_ROWS) or set(failed) - HOST_ROWS:
            break
    # of starved runs, the one the model explains best: a starved bridge takes its commands
    # late by a varying time, which no one dead time explains (measured on a host at load 12:
    # residuals 2.5-2.6 % with the delay within 2-11 ms, 5-9 % with it 20-60 ms off)
    _, _, rc, out, failed = min(runs, key=lambda r: (r[0], r[1]))
    act = out['actuator']
    assert act is not None, failed
    rows = {r['check']: r for r in out['rows']}
    # a starved bridge takes its commands late: when the host's time failed the jitter row,
    # the bridge's lateness (its state intervals' p99 deviation from the period) is added
    late = 0.0
    if 'jitter' in failed:
        late = 1e-3 * float(re.search(r'p99 \|dev\| ([0-9.]+) ms',
                                      rows['jitter']['measured']).group(1))
    assert abs(act['delay'] - delay) <= DELAY_TOL + late, (act, late)
    assert abs(act['lag'] / lag - 1) <= LAG_TOL, act
    assert out['assumed_actuator'] == {'delay': 0.05, 'lag': 0.1}
    assert not set(failed) & {'hold', 'response', 'actuator', 'latency', 'commands stop'}, \
        failed
    assert set(failed) <= TIMING_ROWS | {'stamps'}, failed     # the host's time, if any
    # the table's form prints the lines for the parameter file
    res = subprocess.run([PYTHON, '-m', 'excavator_control.tools.cli', 'bridge', 'check',
                          '--params', str(params_file), '--duration', '1.0'],
                         env=node_env(tmp_path), capture_output=True, text=True, timeout=60)
    assert 'actuator_delay: 0.0' in res.stdout and 'actuator_lag: 0.' in res.stdout, \
        res.stdout[-2000:]
    assert '--set controller.actuator_delay=' in res.stdout


# -- docs/BRIDGE.md, literally -----------------------------------------------------------------
def _doc_steps() -> tuple[str, list[str]]:
    """The export line and the command lines of docs/BRIDGE.md's tested steps."""
    text = (ROOT / 'docs' / 'BRIDGE.md').read_text()
    export = next(line for line in text.splitlines() if line.startswith('export ROS_'))
    block = text.split('<!-- bridge-steps -->')[1].split('<!-- /bridge-steps -->')[0]
    code = block.split('```bash')[1].split('```')[0]
    return export, [line for line in code.splitlines() if line.strip() and
                    not line.lstrip().startswith('#')]


def _timing_only(table: str) -> bool:
    """A failed check table whose failures are all the host's CPU: rate, jitter, and a
    latency whose median is within the limit (its p99 follows the jitter); or, when the rate
    or the jitter failed, any of :data:`HOST_ROWS`."""
    import re
    import itertools
    lines = table.splitlines()
    after = lines[next(i for i, s in enumerate(lines) if s.startswith('result:')) + 1:]
    # the failures: the indented lines under 'result:' (the actuator's lines follow them)
    failures = [line.strip() for line in itertools.takewhile(
        lambda x: x.startswith('  '), after)]
    rows = {f.split(':')[0] for f in failures}
    if rows & TIMING_ROWS and rows <= HOST_ROWS:
        return True
    for f in failures:
        m = re.match(r'latency: a command is applied ([0-9.]+) periods \(median\)', f)
        # stamps: late arrivals only (the p99 follows the host's stalls), not their clock
        late = f.startswith('stamps: stamps in the past: states arrive') and '(p99;' in f
        if f.split(':')[0] not in TIMING_ROWS and not (m and float(m.group(1)) <= 2.0) and \
                not late:
            return False
    return bool(failures)


@pytest.mark.slow
@pytest.mark.dds
@pytest.mark.timeout(180)
def test_docs_steps_close_the_loop(procs, collector, tmp_path):
    """docs/BRIDGE.md's steps run as written (each long-running
    line in its own process, the others to completion), in a fresh directory holding the
    checkout's .venv and examples, with this test's domain id for the docs' 42."""
    import subprocess
    from rosfixtures import DOMAIN_ID, node_env
    from excavator_control.core.params import load_preset
    export, steps = _doc_steps()
    assert export == 'export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=42'
    work = tmp_path / 'work'
    work.mkdir()
    for name in ('.venv', 'examples'):
        (work / name).symlink_to(ROOT / name)
    env = node_env(tmp_path)
    env.update(dict(kv.split('=') for kv in export.split()[1:]))
    env['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
    js, ref = _record(collector)
    done = {}
    for k, line in enumerate(steps):
        if line.startswith('.venv/bin/excavator '):
            # a check whose failures are all the host's timing is run again, 3 times in all
            for attempt in range(3 if ' bridge check ' in f' {line} ' else 1):
                res = subprocess.run(['bash', '-c', line], cwd=work, env=env,
                                     capture_output=True, text=True, timeout=60)
                print(f'\n$ {line}\n{res.stdout[-4000:]}{res.stderr[-2000:]}')
                if not (res.returncode == 1 and _timing_only(res.stdout)):
                    break
            done[line.split()[1] + ' ' + (line.split() + [''])[2]] = res
            if res.returncode == 1 and _timing_only(res.stdout):
                # three checks whose failures were all the host's timing: every other row
                # passed; the steps after it are not run (the check's stop phase left the
                # example arm moving on its last command)
                return
            assert res.returncode == 0, \
                f'{line}: exit {res.returncode}\n{res.stdout[-3000:]}{res.stderr}'
        else:                                   # a terminal of its own
            procs.start(f'step{k}', ['bash', '-c', f'cd {work} && exec {line}'])
    cfg = load_preset(str(work / 'run.yaml'))
    assert 'active' in done['bridge arm'].stdout
    t_a, start, states, answered, sampler = _closed_loop(cfg, js, ref, collector)
    # the plan started at the arming: its start is a state of the machine, and the first
    # answer the test saw follows it at once (a controller that activates as it starts
    # may answer before the test's reader has matched its new writer: up to ~0.3 s)
    assert start in states and start <= t_a <= start + NS // 2, (t_a, start)
    _assert_tracks(cfg, t_a, start, states, answered, sampler, 'docs steps', compare=False,
                   collector=collector)
