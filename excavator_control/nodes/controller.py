"""Controller node: joint_states -> ControllerCore.step -> effort_controller/commands.

A managed node that maps messages, timers and parameters onto
:class:`~excavator_control.core.controller.ControllerCore` (the law) and
:class:`~excavator_control.core.supervisor.Supervisor` (RUN / HOLD decisions). Topics,
start-up and lifecycle: docs/BRIDGE.md; checks, HOLD and its reports, one commander per
machine: docs/FAULTS.md.
"""
from __future__ import annotations

import json
import sys
import time
from types import SimpleNamespace

from rclpy.lifecycle import LifecycleNodeMixin, TransitionCallbackReturn

from ..core import interfaces as itf
from ..core.controller import build_controller, n_steps
from ..core.supervisor import Action, Decision, Supervisor
from ..core.trajectory import JointTrajectoryData
from ..messages.codec import encode_trajectory, encoder
from .common import (INPUT_QOS, LATCHED_QOS, SENSOR_QOS, SIGNAL_LATENCY_S, STREAM_QOS,
                     VIEW_QOS, Counter, Diagnostics, LoopNode, reliable_qos, run_node)
from .controller_io import (AnswerStats, CommanderWatch, HoldRecord, Rejected, StateReader,
                            ThrottledLog, controller_status, declare_extras, read_trajectory,
                            start_up_wait, take_queued, view_decimator)
from .ros_params import RosParams, warn_unknown_overrides

NS = itf.NS_PER_S
ESTOP, HOLD_LABEL = itf.ESTOP, itf.HOLD_LABEL


class ControllerNode(LifecycleNodeMixin, LoopNode):
    """The controller as a managed node (``rclpy.lifecycle``, as ros2_control's controllers):
    only an active controller commands; ``autostart`` (default true) configures and
    activates it when it is built (docs/BRIDGE.md, "Start, arm, stop")."""

    def __init__(self, node_name: str = 'controller', **node_kwargs) -> None:
        LoopNode.__init__(self, node_name, **node_kwargs)
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Float64MultiArray, String
        from trajectory_msgs.msg import JointTrajectory
        self.params = RosParams.for_node(self, 'controller')
        v = self.params.declare()
        x = declare_extras(self)
        self.sync_plant, self.wait_for = x['sync.plant'], tuple(x['sync.wait_for'])
        self.autostart = bool(x['autostart'])
        c, self.mode, self.period = v['controller'], v['loop'].mode, v['loop'].period
        self.joints, self.lockstep = c.joints, self.mode == 'lockstep'
        self.core = self._build(v)
        h_ns = itf.seconds_ns(self.period)
        self.sup = Supervisor(
            h_ns, c.stale_periods, c.position_min, c.position_max, self.lockstep,
            end_ns=n_steps(SimpleNamespace(loop=v['loop'])) * h_ns,   # the final state
            lockstep_min=x['watchdog.lockstep_min'], realtime_min=x['watchdog.realtime_min'],
            guard=v['guard'], velocity_max=c.velocity_max)
        self._last_tau: tuple | None = None   # the last torque commanded (answer or hold)
        self._hold_tau: tuple | None = None   # the last hold torque published, this HOLD
        self.holds = HoldRecord()
        self._next_event_diag, self._event_pending = 0.0, False
        self._log = ThrottledLog(self.get_logger())

        self.cmd_pub = self.create_publisher(Float64MultiArray, itf.COMMANDS, STREAM_QOS)
        self.commanders = CommanderWatch(self)    # the other publishers of the commands
        self.ref_pub = self.create_publisher(JointState, itf.REFERENCE, STREAM_QOS)
        self.sl_pub = self.create_publisher(JointState, itf.SLIDING, STREAM_QOS)
        self.gn_pub = self.create_publisher(JointState, itf.GAINS, STREAM_QOS)
        self.view_pub = self.create_publisher(JointState, itf.JOINT_STATES_THROTTLE, VIEW_QOS)
        self._view = view_decimator(x['view.rate_hz'])
        # latched: the configuration and the plan in effect travel with the loop
        self.config_pub = self.create_publisher(String, itf.CONTROLLER_CONFIG, LATCHED_QOS)
        self.plan_pub = self.create_publisher(JointTrajectory, itf.CONTROLLER_TRAJECTORY,
                                              LATCHED_QOS)
        self._plan_sent = None            # the TrajectorySampler last published
        self.plans_published = self.configs_published = 0
        # per-step messages as CDR bytes (see common: "CDR fast path")
        self._cmd_enc = encoder('answer')      # labelled with the stamp
        self._js_enc = encoder('joint_state', self.joints, (3, 3, 3))
        self._gn_enc = encoder('joint_state', self.joints, (3, 0, 3))
        self._reader = StateReader(self.joints)
        self._hold_enc = encoder('hold')
        # raw: the point count is checked before the message is deserialised
        self.create_subscription(JointTrajectory, itf.TRAJECTORY, self._on_trajectory,
                                 LATCHED_QOS, raw=True)
        # reliable + volatile: matches volatile and transient_local publishers alike;
        # raw: a malformed message is counted here, not dropped by rclpy unseen
        self.create_subscription(Bool, ESTOP, self._on_estop, reliable_qos(10), raw=True)
        self.js_sub = None
        self.rejected = Counter()
        self.trajectories = self.inactive_states = self.activations = 0
        self.stats = AnswerStats()
        self.diag = Diagnostics(self)
        self._next_check, self._next_wait_log = 0.0, time.monotonic() + 2.0
        self.plant_seen: float | None = None
        self._waiting = 'waiting for a trajectory'
        self.params.enable_updates(self._apply)
        warn_unknown_overrides(self)
        self._publish_config(self.params.values)
        LifecycleNodeMixin.__init__(self)           # ~/change_state, ~/get_state, ...
        if self.autostart:
            self.trigger_configure()
            self.trigger_activate()

    def _build(self, v: dict):
        core = build_controller(v['machine'], v['soil'], v['planner'], v['controller'])
        # the estimator's design, not at a step (realtime: a grid of step lengths around the
        # period, never one at a step, SlidingModeController.prepare)
        core.law.prepare(self.period, realtime=not self.lockstep)
        return core

    answered = property(lambda self: self.stats.answered)

    # -- lifecycle ------------------------------------------------------------------------
    def on_configure(self, state) -> TransitionCallbackReturn:
        self.get_logger().info('configured (inactive: no commands until activated)')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        if not self.commanders.activate():    # another commander (realtime): refused
            return TransitionCallbackReturn.FAILURE
        self.activations += 1                 # the next valid state starts the controller
        self.get_logger().info('activated: commanding from the next valid state')
        return super().on_activate(state)

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self.sup.deactivate()                 # no commands, so no watchdog either
        self.get_logger().warning('deactivated: no commands are published')
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self.core.reset()
        self.sup.cleanup()
        self.get_logger().info('cleaned up: the law\'s state is reset')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self.sup.deactivate()
        self.exit_code = 0
        return TransitionCallbackReturn.SUCCESS

    # -- inputs -------------------------------------------------------------------------
    def _on_trajectory(self, data: bytes) -> None:
        t0 = time.perf_counter()
        try:
            traj = read_trajectory(data, JointTrajectoryData.MAX_POINTS)
            self.core.set_trajectory(traj, now_ns=self.sup.accepted_ns)
        except ValueError as exc:
            self.rejected.reject(self.get_logger(), 'trajectory', 'trajectory',
                                 f'{exc} ({len(data)} bytes, refused in '
                                 f'{1e3 * (time.perf_counter() - t0):.3f} ms)')
            return
        self.trajectories += 1
        self._publish_plan()
        self.get_logger().info(
            f'trajectory {self.trajectories}: {len(traj.times_ns)} points, '
            f'{itf.ns_seconds(traj.times_ns[-1]):g} s from t = '
            f'{itf.ns_seconds(traj.start_ns):g} s')

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected.reject(self.get_logger(), reason, 'state', detail)
        self.sup.reject(time.monotonic_ns(), reason, detail)

    def _on_state(self, data: bytes) -> None:
        t_in, c_in = time.perf_counter(), time.thread_time()
        try:
            t_ns, q, qd = self._reader.read(data)
        except Rejected as exc:
            if not self.sup.active:
                self.inactive_states += 1
            else:
                self._reject(exc.reason, exc.detail)
            return
        if self._view is not None and self._view.due(t_ns):
            self.view_pub.publish(data)           # the live view's (docs/LIVE.md)
        if not self.sup.active:
            self.inactive_states += 1
            return
        now_ns = time.monotonic_ns()
        d = self.sup.on_state(t_ns, now_ns, q, qd)
        if d.action == Action.REJECT:
            self.rejected.reject(self.get_logger(), d.reason, 'state', d.detail)
            return
        core = self.core
        try:
            if d.entered:
                self._on_hold(d)
            if d.action == Action.HOLD:       # answered with the hold torque, law frozen
                return self._answer_hold(t_ns, q, qd)
            if d.start:                       # realtime: the plan starts here
                self._start(t_ns, q, qd)
            if d.resync:
                core.resync(t_ns, q, qd, core.resume_blend(d.held_ns / NS, self.period))
            out, ref = core.step(t_ns, q, qd)
            if d.resumed:
                self._on_resume(d, out.tau)
            g = self.sup.track(t_ns, now_ns, out.e, qd)    # the tracking guard
            if g.entered:                     # this state too: answered with the hold torque
                core.guard_held()
                self._on_hold(g)
                return self._answer_hold(t_ns, q, qd)
        except (ValueError, ArithmeticError) as exc:     # e.g. a state far outside the model
            self._reject('error', f'control step at {t_ns} ns failed: {exc}')
            return
        self.cmd_pub.publish(self._cmd_enc.encode(t_ns, out.tau))
        self._last_tau = out.tau
        enc = self._js_enc.encode
        self.ref_pub.publish(enc(t_ns, *ref))
        self.sl_pub.publish(enc(t_ns, out.s, out.integral, out.switching))
        self.gn_pub.publish(self._gn_enc.encode(t_ns, out.ks, out.tau_m))
        if core.sampler is not self._plan_sent:
            self._publish_plan()                  # placed at activation, or a replacement
        self.stats.answered_one(t_in, c_in)

    def _answer_hold(self, t_ns: int, q: tuple, qd: tuple) -> None:
        tau = self.core.hold_torque(q, qd, t_ns)
        if tau is not None:
            self.cmd_pub.publish(self._cmd_enc.encode(t_ns, tau))
            self._hold_tau = self._last_tau = tau

    def _start(self, t_ns: int, q: tuple, qd: tuple) -> None:
        core, self._hold_tau = self.core, None
        shift = itf.ns_seconds(core.start(t_ns, q, qd, core.law.params.start_blend))
        moved = f' (moved by {shift:.6f} s: its start had passed or it was stamped 0)'
        self.get_logger().info(
            f'started at t = {itf.ns_seconds(t_ns):.6f} s (machine clock): plan from '
            f'{itf.ns_seconds(core.sampler.traj.start_ns):.6f} s{moved if shift else ""}, '
            'reference blended from the measured pose')

    def _on_estop(self, data: bytes) -> None:
        # std_msgs/Bool CDR: the 4-byte encapsulation, then one byte 0 or 1
        if len(data) < 5 or data[0] != 0 or data[1] not in (0, 1) or data[4] > 1:
            self.rejected.reject(self.get_logger(), 'estop', 'emergency stop',
                                 f'malformed std_msgs/Bool ({len(data)} bytes)')
            return
        d = self.sup.set_estop(data[4] == 1, time.monotonic_ns())
        now = time.monotonic()
        if d.entered:
            self._on_hold(d)                      # the hold output goes out now
        elif d.reason == 'emergency stop':        # already holding: say why now
            self._log('error', now, 'HOLD: emergency stop', force=True)
        elif d.reason:
            self._log('warning', now, 'emergency stop released: RUN again on the next valid '
                      'state inside the limits', force=True)
            self._event_diag(now)

    # -- HOLD -----------------------------------------------------------------------------
    def _on_hold(self, d: Decision) -> None:
        """HOLD was entered (watchdog, emergency stop or a state): begin it, report it."""
        sup = self.sup
        # 'pose' holds the arm where HOLD began, braked from the last state on the nominal
        # model's prediction while no state comes (ControllerCore.hold_coast)
        if sup.q is not None:
            self.core.hold_begin(sup.q, sup.qd, self._last_tau, sup.accepted_ns)
        self._publish_hold(d)
        self._log('error', d.event['at'], self.holds.hold_text(
            d, sup.holds, HoldRecord.output_text(self.core, sup)),
                  force=sup.reason == 'emergency stop')
        self._event_diag(d.event['at'])

    def _publish_hold(self, d: Decision) -> None:
        """HOLD output (labelled ``hold``): the hold torque coasted to the machine's time."""
        if d.action != Action.HOLD_OUTPUT:
            return
        tau = self.core.hold_coast(d.t_ns)
        if tau is not None:
            self.cmd_pub.publish(self._hold_enc.encode(None, tau))
            self._hold_tau = self._last_tau = tau
            self.holds.hold_output_published += 1

    def _on_resume(self, d: Decision, tau: tuple) -> None:
        """HOLD (or a finished lockstep run) was left: report it."""
        self._log('warning', d.event['at'], self.holds.resume_text(d, tau, self._hold_tau))
        self._hold_tau = None
        self._event_diag(d.event['at'])

    def _event_diag(self, now: float) -> None:
        """/diagnostics at once on a change of HOLD/RUN/estop, at most 10 a second."""
        if now < self._next_event_diag:
            self._event_pending = True
            return
        self._next_event_diag = now + 0.1
        self._event_pending = False
        keep = self.diag.next
        self._diagnostics(now)
        self.diag.next = keep

    # -- what travels with the loop -------------------------------------------------------
    def _publish_config(self, values: dict) -> None:
        """controller/config: the parameter file of ``values`` (the declared sections)."""
        from std_msgs.msg import String
        from ..messages.config_topics import controller_yaml
        self.config_pub.publish(String(data=controller_yaml(values)))
        self.configs_published += 1

    def _publish_plan(self) -> None:
        """controller/joint_trajectory: the plan tracked, once placed in the states' clock."""
        sampler = self.core.sampler
        if sampler is None or sampler is self._plan_sent:
            return
        if not self.lockstep and not self.core.placed:
            return                                # placed by ControllerCore.start
        self._plan_sent = sampler
        self.plan_pub.publish(encode_trajectory(sampler.traj))
        self.plans_published += 1

    # -- parameters ---------------------------------------------------------------------
    def _apply(self, new: dict) -> None:
        """A parameter change: the law rebuilt and swapped in between two states."""
        vals = {**self.params.values, **new}
        p, core = vals['controller'], self._build(vals)
        core.adopt(self.core)
        self.core = core
        self.sup.configure(p.stale_periods, p.position_min, p.position_max, vals['guard'],
                           p.velocity_max)
        self._publish_config(vals)                # what is in force now

    # -- start-up and diagnostics -----------------------------------------------------------
    def _check_ready(self, now: float) -> None:
        """Subscribe to joint_states once a trajectory is there and the plant is connected."""
        self._waiting = start_up_wait(self, now, (self.cmd_pub, self.ref_pub, self.sl_pub,
                                                  self.gn_pub)) or self.commanders.settle(now)
        if self._waiting:
            return
        from sensor_msgs.msg import JointState
        # lockstep: reliable (one state outstanding, none may be lost); realtime: best effort
        # (matches reliable and best-effort publishers; only the newest state matters)
        self.js_sub = self.create_subscription(JointState, itf.JOINT_STATES, self._on_state,
                                               INPUT_QOS if self.lockstep else SENSOR_QOS,
                                               raw=True)
        self.get_logger().info(f'ready: subscribed to {itf.JOINT_STATES} ({self.mode})')

    def report(self) -> dict:
        return {**self.stats.report(), 'rejected': dict(self.rejected),
                'plans_published': self.plans_published,
                'configs_published': self.configs_published,
                'lifecycle': 'active' if self.sup.active else 'inactive',
                'activations': self.activations, 'inactive_states': self.inactive_states,
                'rejected_total': self.rejected.total, 'trajectories': self.trajectories,
                'last_stamp_ns': self.core.last_ns, **self.holds.report(self.sup),
                **self.commanders.report()}

    def poll(self, now: float) -> float:
        if self.js_sub is None and now >= self._next_check:
            self._next_check = now + 0.02
            self._check_ready(now)
            if self.js_sub is None and now >= self._next_wait_log:   # say why, every 5 s
                self._next_wait_log = now + 5.0
                self.get_logger().info(f'not started: {self._waiting}')
        sup = self.sup
        self.commanders.watch(now)            # every 0.5 s: other commanders on the graph
        wake = sup.wake_ns()
        now_ns = time.monotonic_ns()
        if wake is not None and now_ns >= wake:
            # the watchdog is judged on the newest state available: take what is queued
            # first (a controller not scheduled for a while must not hold while states wait)
            if sup.stale(now_ns) and take_queued(self.js_sub, self._on_state):
                now_ns = time.monotonic_ns()
            d = sup.check(now_ns)
            if d.entered:
                self._on_hold(d)
            else:
                self._publish_hold(d)
            now = now_ns / NS
        if self._event_pending and now >= self._next_event_diag:
            self._event_diag(now)
        if self.diag.due(now):
            self._diagnostics(now)
        nxt = self.diag.next
        if self.js_sub is None:
            nxt = min(nxt, self._next_check)
        if self._event_pending:
            nxt = min(nxt, self._next_event_diag)
        wake = sup.wake_ns()
        if wake is not None:
            nxt = min(nxt, wake / NS)
        return max(0.0, min(nxt - now, SIGNAL_LATENCY_S))

    def _diagnostics(self, now: float) -> None:
        msg, values, level = controller_status(self, now)
        self.diag.publish(now, msg, values, level=level)

    def finish(self) -> None:
        print('controller: done ' + json.dumps(self.report()), flush=True)


def main(argv: list[str] | None = None) -> int:
    return run_node(ControllerNode, 'controller', argv)


if __name__ == '__main__':
    sys.exit(main())
