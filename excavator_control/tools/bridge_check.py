"""``excavator bridge check``: does a machine's bridge keep the contract of docs/BRIDGE.md?
The probe node listens to, holds, steps and releases the machine and records what it did;
:mod:`.bridge_judge` judges it. Also ``excavator bridge arm|disarm|estop``: the controller's
lifecycle transitions and the emergency stop without the ros2 command line. Procedure and
checks: docs/BRIDGE.md; options: ``excavator bridge --help``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any

from ..core import interfaces as itf
from ..core.controller import ASSUMED_ACTUATOR
from ..core.params import RunConfig, load_preset, parse_set
from .bridge_judge import (BACK_S, HOLD_S, MAX_MOVE, MAX_RATE, NO_FLOW_S,
                           NODE_NAME, STEP_S, STOP_S, Recording, Sample, Sent, actuator_lines,
                           format_table, identify, judge, ms_text, our_values, report_json)


# -- the probe (rclpy) -------------------------------------------------------------------------
def _qos_text(qos: Any) -> dict[str, str]:
    from rclpy.qos import DurabilityPolicy, LivelinessPolicy, ReliabilityPolicy
    return {'reliability': ReliabilityPolicy(qos.reliability).name,
            'durability': DurabilityPolicy(qos.durability).name,
            'liveliness': LivelinessPolicy(qos.liveliness).name}


def command_reader_problem(reader: Any, writer: Any) -> str:
    """Why a reader's QoS cannot match ``writer`` (the controller's command writer), or ''."""
    from rclpy.qos import DurabilityPolicy, LivelinessPolicy, ReliabilityPolicy

    def ns(d: Any) -> float:                # 0 (the default) and 2^63 - 1: infinite
        return math.inf if d.nanoseconds in (0, 2 ** 63 - 1) else d.nanoseconds
    out = []
    if reader.reliability == ReliabilityPolicy.RELIABLE and \
            writer.reliability != ReliabilityPolicy.RELIABLE:
        out.append('requests reliable')
    if reader.durability == DurabilityPolicy.TRANSIENT_LOCAL and \
            writer.durability != DurabilityPolicy.TRANSIENT_LOCAL:
        out.append('requests transient_local durability')
    if ns(reader.deadline) < ns(writer.deadline):
        out.append(f'requests a deadline of {reader.deadline.nanoseconds / 1e9:g} s')
    if reader.liveliness == LivelinessPolicy.MANUAL_BY_TOPIC and \
            writer.liveliness != LivelinessPolicy.MANUAL_BY_TOPIC:
        out.append('requests manual_by_topic liveliness')
    if ns(reader.liveliness_lease_duration) < ns(writer.liveliness_lease_duration):
        out.append('requests a liveliness lease')
    return ', '.join(out)


class _Probe:
    """The node that listens, commands and records (the phases: docs/BRIDGE.md)."""

    def __init__(self, cfg: RunConfig, joints: tuple[str, ...], step: float,
                 command: bool, namespace: str = '') -> None:
        import rclpy
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from ..nodes.common import STREAM_QOS
        told = (cfg.controller.actuator_delay, cfg.controller.actuator_lag)
        self.cfg = cfg
        self.rec = Recording(joints, cfg.loop.period, cfg.controller.stale_periods, step)
        self.rec.assumed = told if any(told) else ASSUMED_ACTUATOR
        self.core = self._hold_core(*self.rec.assumed)
        self.command = command
        self.phase = ''
        self.target: tuple | None = None
        self.writer_qos = STREAM_QOS
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(NODE_NAME, namespace=namespace, context=self.context)
        # best effort: takes reliable and best-effort publishers alike
        self.node.create_subscription(
            JointState, itf.JOINT_STATES, self._on_state,
            QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.pub = self.node.create_publisher(Float64MultiArray, itf.COMMANDS, STREAM_QOS)
        self._msg = Float64MultiArray
        from rclpy.experimental import EventsExecutor
        self.executor = EventsExecutor(context=self.context)
        self.executor.add_node(self.node)

    def _hold_core(self, delay: float, lag: float) -> Any:
        """The controller's HOLD output 'pose' for a machine behind an actuator of ``delay``
        and ``lag`` and the loop's period (an answer acts a period after its state), without
        soil and with no learned terms, on the machine's model as configured (nominal
        factors 1: the check holds with the best model it is given)."""
        from ..core.controller import build_controller
        from ..core.params import SoilParams
        c = self.cfg.controller.replace(hold_output='pose', nominal_d=1.0, nominal_c=1.0,
                                        nominal_g=1.0, actuator_lag=lag,
                                        actuator_delay=min(1.0, delay + self.rec.period))
        return build_controller(self.cfg.machine, SoilParams(form='none'), self.cfg.planner, c)

    # -- callbacks ---------------------------------------------------------------------------
    def _on_state(self, msg: Any) -> None:
        mono, wall = time.monotonic(), time.time()
        q, qd, eff, problem = our_values(msg.name, msg.position, msg.velocity, msg.effort,
                                         self.rec.joints)
        s = Sample(mono, wall, msg.header.stamp.sec * itf.NS_PER_S + msg.header.stamp.nanosec,
                   tuple(msg.name), q, qd, eff, problem, self.phase)
        self.rec.samples.append(s)
        if self.target is not None and q is not None:
            self._answer(s)

    def _answer(self, s: Sample) -> None:
        q0 = self.rec.hold_pose
        dev = max(abs(a - b) for a, b in zip(s.q, q0))
        fast = max(abs(x) for x in s.qd)
        if dev > MAX_MOVE or fast > MAX_RATE:
            self.rec.aborted = (f'stopped commanding: a joint {1e3 * dev:.1f} mrad from the '
                                f'held pose, {fast:.3f} rad/s (limits {1e3 * MAX_MOVE:g} mrad, '
                                f'{MAX_RATE:g} rad/s)')
            self.target = None
            return
        self.core.hold_pose = self.target
        tau = self.core.hold_torque(s.q, s.qd, s.stamp_ns)
        self.pub.publish(self._msg(data=list(tau)))
        self.rec.sent.append(Sent(time.monotonic(), s.stamp_ns, tau, self.phase))

    # -- phases ------------------------------------------------------------------------------
    def spin_for(self, seconds: float, until=None) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end and not (until and until()):
            self.executor.spin_once(timeout_sec=min(0.005, max(0.0, t_end - time.monotonic())))

    def _set_phase(self, name: str) -> None:
        now = time.monotonic()
        if self.phase:
            t0 = self.rec.phases[self.phase][0]
            self.rec.phases[self.phase] = (t0, now)
        self.phase = name
        if name:
            self.rec.phases[name] = (now, math.inf)

    def _graph(self) -> None:
        node, rec = self.node, self.rec
        rec.publishers = [{'node': i.node_name, **_qos_text(i.qos_profile)}
                          for i in node.get_publishers_info_by_topic(itf.JOINT_STATES)
                          if i.node_name != NODE_NAME]
        rec.command_readers = [
            {'node': i.node_name, **_qos_text(i.qos_profile),
             'problem': command_reader_problem(i.qos_profile, self.writer_qos)}
            for i in node.get_subscriptions_info_by_topic(itf.COMMANDS)
            if i.node_name != NODE_NAME]
        # the commanders but the check's own publisher (its node's name and namespace)
        writers = sorted(f'{i.node_namespace.rstrip("/")}/{i.node_name}'
                         for i in node.get_publishers_info_by_topic(self.pub.topic_name))
        me = node.get_fully_qualified_name()
        if me in writers:
            writers.remove(me)
        rec.command_writers = writers
        rec.matched_readers = self.pub.get_subscription_count()

    def run(self, duration: float, timeout: float) -> Recording:
        rec = self.rec
        self._set_phase('listen')
        self.spin_for(timeout, until=lambda: bool(rec.samples))
        if not rec.samples:
            self._graph()
            rec.commanded = f'not commanded: no state within --timeout {timeout:g} s'
            self._set_phase('')
            return rec

        def flowing() -> bool:
            return len({s.stamp_ns for s in rec.samples}) >= 3
        self.spin_for(NO_FLOW_S, until=flowing)
        rec.waits_for_command = not flowing()
        if not rec.waits_for_command:
            self.spin_for(max(0.0, duration - (time.monotonic() - rec.samples[0].mono)))
        self._graph()
        if not self.command:
            rec.commanded = '--no-command: not commanded'
        elif any(s.problem for s in rec.samples):
            rec.commanded = 'not commanded: the states cannot be used (see joint names)'
        elif rec.command_writers:
            rec.commanded = (f'not commanded: {", ".join(rec.command_writers)} also publishes '
                             f'{itf.COMMANDS}; stop it (a controller too) for the check')
        else:
            self.spin_for(2.0, until=lambda: self.pub.get_subscription_count() > 0)
            rec.matched_readers = self.pub.get_subscription_count()
            if not rec.matched_readers:
                rec.commanded = (f'not commanded: no subscriber of {itf.COMMANDS} matched the '
                                 'controller\'s writer (see qos commands)')
        if rec.commanded:
            self._set_phase('')
            return rec
        last = rec.samples[-1]
        rec.hold_pose = last.q
        self.target = last.q
        self._set_phase('hold')
        self._answer(last)                  # a machine that waits for a command starts now
        self.spin_for(HOLD_S, until=lambda: self.target is None)
        if self.target is not None:
            self._set_phase('step')
            self.target = tuple(x + rec.step for x in rec.hold_pose)
            self.spin_for(STEP_S, until=lambda: self.target is None)
        if self.target is not None:
            self._set_phase('identify')         # held at the step while the fit runs
            self._identify()
        if self.target is not None and rec.actuator is not None:
            self._set_phase('back')             # to the held pose, for the actuator found
            last = rec.samples[-1]
            core = self._hold_core(rec.actuator.delay, rec.actuator.lag)
            core.hold_pose = self.target = rec.hold_pose
            core.hold_preload(last.q, rec.sent[-1].tau)     # no torque step at the change
            self.core = core
            self.spin_for(BACK_S, until=lambda: self.target is None)
        self.target = None
        self._set_phase('stop')
        self.spin_for(STOP_S)
        self._set_phase('')
        return rec

    def _identify(self) -> None:
        """:func:`.bridge_judge.identify` in a thread while the arm is held at the step."""
        import threading
        nominal = self.core.law.nominal
        rec = self.rec

        def inverse(q, qd, qdd):
            return nominal.inverse(q, qd, qd, qdd)
        th = threading.Thread(target=identify, args=(rec, inverse), daemon=True)
        th.start()
        self.spin_for(30.0, until=lambda: not th.is_alive() or self.target is None)
        th.join()

    def close(self) -> None:
        import rclpy
        try:
            self.executor.shutdown()
            self.node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self.context)


# -- lifecycle ---------------------------------------------------------------------------------
def lifecycle(node_name: str, goal: str, timeout: float) -> tuple[bool, str]:
    """Bring the lifecycle node ``node_name`` to ``goal`` ('active' or 'inactive') with
    lifecycle_msgs services; returns (reached, text)."""
    import rclpy
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    name = '/' + node_name.strip('/')
    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('bridge_lifecycle', context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        get = node.create_client(GetState, f'{name}/get_state')
        change = node.create_client(ChangeState, f'{name}/change_state')
        t_end = time.monotonic() + timeout

        def call(client: Any, request: Any) -> Any:
            if not client.wait_for_service(timeout_sec=max(0.0, t_end - time.monotonic())):
                raise TimeoutError(f'{client.srv_name}: no such service within {timeout:g} s')
            fut = client.call_async(request)
            executor.spin_until_future_complete(fut, timeout_sec=max(
                0.0, t_end - time.monotonic()))
            if not fut.done():
                raise TimeoutError(f'{client.srv_name}: no answer within {timeout:g} s')
            return fut.result()
        steps = {'unconfigured': ('configure', Transition.TRANSITION_CONFIGURE),
                 'inactive': ('activate', Transition.TRANSITION_ACTIVATE),
                 'active': ('deactivate', Transition.TRANSITION_DEACTIVATE)}
        done = []
        for _ in range(3):
            state = call(get, GetState.Request()).current_state.label
            if state == goal:
                return True, f'{name}: {state}' + (f' ({", ".join(done)})' if done else '')
            if goal == 'active' and state not in ('unconfigured', 'inactive') or \
                    goal == 'inactive' and state not in ('active', 'unconfigured'):
                return False, f'{name}: {state}, cannot reach {goal} from there'
            label, tid = steps[state]
            ok = call(change, ChangeState.Request(transition=Transition(id=tid))).success
            if not ok:
                return False, f'{name}: {label} failed in state {state} (see its log)'
            done.append(label)
        return False, f'{name}: not {goal} after {", ".join(done)}'
    except TimeoutError as exc:
        return False, str(exc)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def emergency_stop(on: bool, timeout: float, namespace: str = '') -> tuple[bool, str]:
    """Publish ``on`` on /emergency_stop (std_msgs/Bool, reliable, volatile) once a subscriber
    has matched, and wait until every subscriber has acknowledged it."""
    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Bool
    from ..nodes.common import reliable_qos
    ctx = rclpy.Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node('bridge_estop', namespace=namespace, context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    try:
        pub = node.create_publisher(Bool, itf.ESTOP, reliable_qos(10))
        t_end = time.monotonic() + timeout
        while pub.get_subscription_count() == 0 and time.monotonic() < t_end:
            executor.spin_once(timeout_sec=0.02)
        n = pub.get_subscription_count()
        if not n:
            return False, f'{itf.ESTOP}: no subscriber within {timeout:g} s'
        pub.publish(Bool(data=on))
        acked = pub.wait_for_all_acked(Duration(seconds=max(0.1, t_end - time.monotonic())))
        what = 'true (HOLD)' if on else 'false (released: RUN on the next valid state)'
        return acked, (f'{itf.ESTOP}: {what} to {n} subscriber(s)'
                       + ('' if acked else ', not acknowledged by all'))
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


# -- command line ----------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest='action', required=True, metavar='ACTION')
    c = sub.add_parser('check', help='check a bridge against the contract (docs/BRIDGE.md)')
    c.add_argument('--params', default=None, metavar='FILE',
                   help='the run\'s parameter file (excavator params) or a preset name: '
                   'loop.period, controller.stale_periods, joints, machine, hold gains')
    c.add_argument('--set', action='append', metavar='KEY=VALUE', help='override a parameter')
    c.add_argument('--joints', default=None,
                   help='comma-separated joint names in command order (default: '
                   'controller.joints)')
    c.add_argument('--duration', type=float, default=2.0,
                   help='seconds to listen before commanding (default 2)')
    c.add_argument('--timeout', type=float, default=10.0,
                   help='seconds to wait for a /joint_states publisher and its first state')
    c.add_argument('--step', type=float, default=0.005,
                   help='step of the held pose [rad] (default 0.005, at most 0.02)')
    c.add_argument('--no-command', action='store_true',
                   help='only listen: no hold, step, latency or stop checks')
    c.add_argument('--json', action='store_true', help='print the result as JSON')
    for action, goal in (('arm', 'configure and activate'), ('disarm', 'deactivate')):
        a = sub.add_parser(action, help=f'{goal} the controller (lifecycle)')
        a.add_argument('--node', default='/controller', help='the lifecycle node')
        a.add_argument('--timeout', type=float, default=10.0)
    e = sub.add_parser('estop', help=f'{itf.ESTOP} true: the controller HOLDs (--release: '
                       'false)')
    e.add_argument('--release', action='store_true', help='publish false (release)')
    e.add_argument('--timeout', type=float, default=10.0)
    for q in (c, e):
        q.add_argument('--namespace', default='', metavar='NS',
                       help="the loop's namespace (excavator run --namespace; default: none)")


def _config(args: argparse.Namespace) -> RunConfig:
    overrides = parse_set(args.set)
    if args.params:
        return load_preset(args.params, overrides)
    return RunConfig().with_overrides(overrides)


def run(args: argparse.Namespace) -> int:
    from ..nodes.rosenv import ensure_ros_env
    ensure_ros_env(os.environ)
    if args.action in ('arm', 'disarm'):
        ok, text = lifecycle(args.node, 'active' if args.action == 'arm' else 'inactive',
                             args.timeout)
        print(text, file=sys.stdout if ok else sys.stderr)
        return 0 if ok else 1
    if args.action == 'estop':
        ok, text = emergency_stop(not args.release, args.timeout, args.namespace)
        print(text, file=sys.stdout if ok else sys.stderr)
        return 0 if ok else 1
    cfg = _config(args)
    joints = tuple(j.strip() for j in args.joints.split(',')) if args.joints else \
        tuple(cfg.controller.joints)
    if len(joints) != 3 or len(set(joints)) != 3 or not all(joints):
        raise ValueError(f'--joints: expected 3 distinct names, got {list(joints)}')
    if not 0.0 < args.step <= 0.02:
        raise ValueError(f'--step must be in (0, 0.02] rad, got {args.step}')
    if not (args.duration > 0 and args.timeout > 0):
        raise ValueError('--duration and --timeout must be > 0')
    probe = _Probe(cfg, joints, args.step, not args.no_command, namespace=args.namespace)
    try:
        rec = probe.run(args.duration, args.timeout)
    except KeyboardInterrupt:
        print('excavator bridge check: interrupted (no more commands sent)', file=sys.stderr)
        return 130
    finally:
        probe.close()
    rows = judge(rec)
    if args.json:
        print(json.dumps(report_json(rows, rec), indent=1))
    else:
        print(format_table(rows, f'excavator bridge check: {itf.JOINT_STATES} at loop.period '
                           f'{ms_text(rec.period)}, joints {", ".join(joints)}'))
        if rec.actuator is not None:
            a = rec.actuator
            print(f'actuator (identified from the {rec.actuator_from} of the step phase): '
                  f'dead time {ms_text(a.delay)}, lag {ms_text(a.lag)}; '
                  + actuator_lines(a))
    return 1 if any(r.ok is False for r in rows) else 0
