"""Controller node: joint_states -> ControllerCore.step -> effort_controller/commands.

Topic names are relative (:mod:`excavator_control.core.interfaces`): in a namespace
(``--ros-args -r __ns:=/excavator1``) every topic below moves with it.

Parameters: ``machine.*``, ``soil.*``, ``loop.*``, the task as ``planner.*`` (the
nominal soil torque acts along the task line) and the law
(:class:`~excavator_control.core.params.ControllerParams`) without prefix; plus
``sync.plant`` (the plant's node name: its command reader and state writer must be
known before the controller subscribes to joint_states; '' = any command subscriber)
and ``sync.wait_for`` (recorders that must subscribe to the commands first).

Per state on joint_states (mapped by joint *name* to the order of ``joints``; other
joints of the machine are ignored, as joint_trajectory_controller does). Rejected, in this
order, counted per reason (on /diagnostics and in the final ``controller: done {json}``
line), logged at most once a second per reason, never used: malformed CDR
(``malformed``); a stamp that is no valid Time, sec < 0 or nanosec >= 1e9 (``stamp``);
one of our joints missing or given twice (``names``); array lengths other than the names'
(``lengths``; effort may be empty); a non-finite position, velocity or effort of our joints
(``non_finite``); a stamp at or before the last answered one in RUN (``backwards``,
``duplicate``); a stamp more than ``stale_periods`` periods ahead (``stamp_jump``: never
integrated; lockstep: of the last accepted state; realtime: of the machine's clock as its
states tell it, see :class:`excavator_control.core.supervisor.StampGate`, so lost states do not
lock it out and a clock that stepped is re-anchored while holding). The
controller calls ``ControllerCore.step(t_ns, q, qd)`` with ``t_ns = stamp.sec * 1e9 +
stamp.nanosec`` and publishes, stamped with the state's stamp:

* effort_controller/commands  Float64MultiArray, τ in the order of ``joints``, with
  ``layout.dim[0].label`` = ``'answer <stamp, 19 digits>'`` (:func:`interfaces.answer_label`;
  published first: it is the loop's critical path). A lockstep plant applies only the
  answer to the state it waits for; a machine's effort controller ignores the layout;
* controller/reference  JointState θd, θ̇d, θ̈d (position, velocity, effort);
* controller/sliding    JointState s, ∫s dt, switching term;
* controller/gains      JointState Ks (position), τm (effort), no velocity;

exactly as :func:`excavator_control.sim.offline.write_bag` writes them. Each stamp is
answered at most once, so a plant can match "the first command after state k" to
state k.

Latched (reliable + transient_local, depth 1), so that ``ros2 bag record`` and our recorder
both take them whenever they start:

* controller/config  std_msgs/String: the controller's parameters as a parameter file
  (:func:`excavator_control.messages.config_topics.controller_yaml`: machine, soil, loop, planner,
  controller, in the form of ``RunConfig.to_ros_yaml``), from its declared parameters, at
  start and again after every accepted parameter change;
* controller/joint_trajectory  JointTrajectory: the plan it tracks, as placed in the states'
  clock: in lockstep the planner's plan when it arrives; in realtime once the first
  activation has placed it (``ControllerCore.start``: a plan stamped 0, or one whose start
  has passed, moved to the first state); again whenever a replacement takes over
  (``ControllerCore._switch``).

Start-up: the controller subscribes to joint_states only once it has a trajectory,
knows the plant's state writer and command reader, the nodes of ``sync.wait_for`` have
subscribed to the commands, and each of its four writers has matched every reader of its
topic that it knows of (the plant's, the recorders': a recorder subscribes to the commands
after its other topics, so by then their readers are known here); a plant waiting for the
controller's
joint_states subscription (see :mod:`excavator_plant.node`) thus knows both
directions are connected before it publishes state 0.

Runtime parameter changes rebuild the law (and nominal model/soil load) from the
new dataclasses and swap it in between two states, keeping the trajectory and the
state ∫s dt, Ks (ASMC: the adapted Ks; SMC: Ks is the new constant gain) and Ê, and a
resume blend in progress; ``stale_periods`` and the joint limits go to the supervisor.

Safety (:class:`excavator_control.core.supervisor.Supervisor`; the node only maps, see
docs/FAULTS.md). Every valid state goes to ``Supervisor.on_state``; the watchdog
(``Supervisor.check``) runs in :meth:`ControllerNode.poll` on the steady clock
(``time.monotonic``), woken exactly at the stale deadline, on the newest state available
(states already queued on joint_states are taken first; a HOLD reason names the last
rejection when states arrived but could not be used): last valid state +
``stale_periods`` · ``loop.period`` of wall time, at least ``watchdog.lockstep_min``
(default 0.05 s: sim time only moves with our answers and the lockstep plant's wall-clock
pace is not bounded) or ``watchdog.realtime_min`` (default 0.02 s: a non-realtime host's
delays; 0 = the plain deadline); ``emergency_stop``
(std_msgs/Bool, true = HOLD at once, false = released) goes to
``Supervisor.set_estop``. In HOLD the law is not stepped (∫s, Ks, Ê frozen, no dt
integrated) and the controller commands ``ControllerCore.hold_torque`` of the last
measured pose (``hold_output``: 'gravity' 0.9·G(θ), 'zero', or 'silent' = nothing):

* every state received in HOLD is answered with it (an ordinary command: in
  lockstep the plant's time goes on under the hold torque);
* when no state was answered for a period (and at once on entering HOLD from the
  watchdog or the emergency stop) it is published as *HOLD output*: the same
  Float64MultiArray with ``layout.dim[0].label == 'hold'`` (:data:`HOLD_LABEL`,
  :func:`is_hold_output`). A realtime plant (or a machine's effort controller, which
  ignores the layout) applies it like any command; the lockstep plant ignores it,
  since there exactly one command answers each state.

HOLD is entered and left by the supervisor's rules; /diagnostics reports it at once
(level ERROR, the reason, the time from the last valid state to HOLD) and the log
says it (at most once a second). Leaving HOLD (a fresh valid state inside the limits,
emergency stop released) re-synchronises the reference (``ControllerCore.resync``:
e = ė = s = 0 at the first step, dt restarts) — except in lockstep when no state was
answered during the HOLD and the state is the direct successor of the last answered
one: the plant's time did not move and the hold output did not act, so the law just
continues (a stall of the plant in wall time leaves the run bit-identical). A stamp
at or before the last answered one is rejected in RUN, but in HOLD (and in lockstep
after the run's final state) it is a restarted plant: the stamp history is reset
by the re-sync. In lockstep the watchdog is disarmed after the run's final state
(t = loop.duration: the plant exits by protocol); in realtime it stays armed.
"""
from __future__ import annotations

import json
import math
import sys
import time
from types import SimpleNamespace

from rclpy.lifecycle import LifecycleNodeMixin, TransitionCallbackReturn

from ..core import interfaces as itf
from ..core.laws import ControllerState
from ..core.controller import build_controller, n_steps
from ..core.params import ParameterError
from .ros_params import RosParams, declare_extra, warn_unknown_overrides
from ..core.supervisor import Mode, StampGate, Supervisor, stamp_problem
from ..core.trajectory import JointTrajectoryData
from ..core.interfaces import NS_PER_S as NS
from ..messages.codec import (CdrError, JointStateDecoder, decode_trajectory, encode_trajectory,
                              encoder, trajectory_points)
from .common import (INPUT_QOS, LATCHED_QOS, SENSOR_QOS, SIGNAL_LATENCY_S, STREAM_QOS,
                     Counter, Diagnostics, EventLog, IntervalStats, LoopNode, reliable_qos,
                     run_node)

ESTOP, HOLD_LABEL = itf.ESTOP, itf.HOLD_LABEL
#: default of ``watchdog.lockstep_min`` [s]: in lockstep the plant's wall-clock intervals
#: are not bounded (2 CPUs, 7 s paper_smc run: 22 gaps > 3 ms, up to 4.3 ms; see docs/FAULTS.md)
LOCKSTEP_MIN_S = 0.05
#: default of ``watchdog.realtime_min`` [s]: on a host without realtime scheduling, states
#: arrive up to ~10 ms late under load (measured: the longest wait between two states of a
#: 500 Hz bridge 7.6-8.7 ms with the machine's 2 cores busy, docs/FAULTS.md); a HOLD on
#: each such delay would brake the arm for nothing. At the plan's top joint speed
#: (0.37 rad/s) the arm moves 7 mrad in 20 ms on the last command.
REALTIME_MIN_S = 0.02


class ControllerNode(LifecycleNodeMixin, LoopNode):
    """The controller as a managed node (``rclpy.lifecycle``, as ros2_control's controllers):
    unconfigured → configure → inactive → activate → active. Only an active controller
    commands; states received while inactive are counted (``inactive_states``) and dropped.
    Activation arms it: the next valid state starts it (realtime: the plan stamped 0 starts
    there, the reference is blended from the measured state). Deactivation stops the
    commands (and the watchdog); cleanup resets the law's state. ``autostart`` (default
    true) configures and activates it when it is built, as ``excavator run`` and the
    lockstep handshake need; with ``autostart:=false`` it waits for ChangeState
    (``ros2 lifecycle set /controller configure``, then ``activate``)."""

    def __init__(self, node_name: str = 'controller', **node_kwargs) -> None:
        LoopNode.__init__(self, node_name, **node_kwargs)
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory
        self.params = RosParams.for_node(self, 'controller')
        v = self.params.declare()
        self.sync_plant = declare_extra(
            self, 'sync.plant', 'plant', f'start-up: the plant node; its {itf.COMMANDS} '
            f'reader (matched) and {itf.JOINT_STATES} writer must be known before subscribing '
            f"to {itf.JOINT_STATES} ('' = any {itf.COMMANDS} subscriber)")
        self.wait_for = tuple(declare_extra(
            self, 'sync.wait_for', (), f'start-up: nodes (recorders) that must be subscribed to '
            f'{itf.COMMANDS} before subscribing to {itf.JOINT_STATES}'))
        self.joints = v['controller'].joints
        self.core = build_controller(v['machine'], v['soil'], v['planner'], v['controller'])
        self.mode = v['loop'].mode
        self.lockstep = self.mode == 'lockstep'
        # the estimator's design, not at a step (realtime: a grid of step lengths around the
        # period, never one at a step, SlidingModeController.prepare)
        self.core.law.prepare(v['loop'].period, realtime=not self.lockstep)
        self.period = v['loop'].period
        self._h_ns = itf.seconds_ns(self.period)
        self._end_ns = n_steps(SimpleNamespace(loop=v['loop'])) * self._h_ns   # final state
        c = v['controller']
        self.lockstep_min = float(declare_extra(
            self, 'watchdog.lockstep_min', LOCKSTEP_MIN_S, 'lockstep: the wall-clock watchdog '
            'holds after max(stale_periods * loop.period, this) without a valid state (the '
            "lockstep plant's wall-clock pace is not bounded; 0 = stale_periods periods) [s]"))
        self.realtime_min = float(declare_extra(
            self, 'watchdog.realtime_min', REALTIME_MIN_S, 'realtime: the watchdog holds after '
            'max(stale_periods * loop.period, this) without a valid state (a non-realtime '
            'host delays states by up to ~10 ms under load; 0 = stale_periods periods) [s]'))
        for name, value in (('watchdog.lockstep_min', self.lockstep_min),
                            ('watchdog.realtime_min', self.realtime_min)):
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ParameterError(f'{name} must be within [0, 1] s, got {value}')
        self.sup = Supervisor(self.period, c.stale_periods, c.position_min, c.position_max)
        self.sup.timeout = self._stale_timeout(c.stale_periods)
        self._armed = False               # watchdog: from the first valid state ...
        self._ended = False               # ... until the final state (lockstep)
        self._q: tuple | None = None      # last measured pose (of a valid state)
        self._qd: tuple = (0.0, 0.0, 0.0)
        self._last_tau: tuple | None = None   # the last torque commanded (answer or hold)
        self._started = False             # realtime: the first state after activation came
        self._holds_seen = 0
        self._hold_since: float | None = None
        self._hold_answers = 0            # states answered with the hold torque in this HOLD
        self._hold_tau: tuple | None = None   # the last hold torque published
        self._next_hold_pub = 0.0
        self._next_log = 0.0
        self._log_skipped = 0
        self._next_event_diag = 0.0
        self._event_pending = False
        self.hold_events = EventLog()         # the first and the last 100
        self.resume_events = EventLog()
        self.restart_events: list[dict] = []  # resumes with a restarted plant: the first 100
        self.hold_output_published = 0
        self.hold_answered = 0
        self.resumes = 0
        self.restarts = 0
        self.estops = 0
        self.stale_latency_max = 0.0
        self.state_gap_max = 0.0          # steady s between two valid states (while armed)
        #: realtime: how late a valid state arrived at most, against the machine's clock as
        #: its earliest-arriving states tell it (StampGate.offset_ns)
        self.state_late_max_ns = 0
        self.last_jump: tuple | None = None

        self.cmd_pub = self.create_publisher(Float64MultiArray, itf.COMMANDS, STREAM_QOS)
        self.ref_pub = self.create_publisher(JointState, itf.REFERENCE, STREAM_QOS)
        self.sl_pub = self.create_publisher(JointState, itf.SLIDING, STREAM_QOS)
        self.gn_pub = self.create_publisher(JointState, itf.GAINS, STREAM_QOS)
        # latched: the configuration and the plan in effect travel with the loop
        from std_msgs.msg import String
        self.config_pub = self.create_publisher(String, itf.CONTROLLER_CONFIG, LATCHED_QOS)
        self.plan_pub = self.create_publisher(JointTrajectory, itf.CONTROLLER_TRAJECTORY,
                                              LATCHED_QOS)
        self._plan_sent = None            # the TrajectorySampler last published
        self.plans_published = 0
        self.configs_published = 0
        # per-step messages as CDR bytes (messages.codec)
        self._cmd_enc = encoder('answer')      # labelled with the stamp
        self._js_enc = encoder('joint_state', self.joints, (3, 3, 3))
        self._gn_enc = encoder('joint_state', self.joints, (3, 0, 3))
        self._decoder = JointStateDecoder()
        self._hold_enc = encoder('hold')

        # raw: the point count is checked before the message is deserialised
        self.create_subscription(JointTrajectory, itf.TRAJECTORY, self._on_trajectory,
                                 LATCHED_QOS, raw=True)
        from std_msgs.msg import Bool
        # reliable + volatile: matches volatile and transient_local publishers alike
        # raw: a malformed message is counted here, not dropped by rclpy unseen
        self.create_subscription(Bool, ESTOP, self._on_estop, reliable_qos(10), raw=True)
        self.js_sub = None
        self._names: list[str] | None = None
        self._idx = (0, 1, 2)
        self.rejected = Counter()
        self._unusable = 0                 # states rejected since the last valid one
        self._unusable_since = 0.0
        self._last_reject = ''
        self._accepted_ns: int | None = None   # stamp of the last valid state
        self.gate = StampGate(c.stale_periods * self._h_ns, realtime=not self.lockstep)
        self.trajectories = 0
        self.answered = 0
        self.busy = 0.0
        self.cpu = 0.0
        self.stats = IntervalStats()
        self.diag = Diagnostics(self)
        self._next_check = 0.0
        self._next_wait_log = time.monotonic() + 2.0
        self._plant_seen: float | None = None
        self._waiting = 'waiting for a trajectory'
        self._t_first: float | None = None
        self._t_last: float | None = None
        self.autostart = bool(declare_extra(
            self, 'autostart', True, 'configure and activate at start (false: wait for the '
            'lifecycle ChangeState service)'))
        self._active = False
        self.inactive_states = 0
        self.activations = 0
        self.params.enable_updates(self._apply)
        warn_unknown_overrides(self)
        self._publish_config(self.params.values)
        LifecycleNodeMixin.__init__(self)           # ~/change_state, ~/get_state, ...
        if self.autostart:
            self.trigger_configure()
            self.trigger_activate()

    # -- lifecycle ------------------------------------------------------------------------
    def on_configure(self, state) -> TransitionCallbackReturn:
        self.get_logger().info('configured (inactive: no commands until activated)')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        self._active = True
        self._started = False                 # the next valid state starts the controller
        self.activations += 1
        self.get_logger().info('activated: commanding from the next valid state')
        return super().on_activate(state)

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self._active = False
        self._armed = False                   # no commands, so no watchdog either
        self.get_logger().warning('deactivated: no commands are published')
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self.core.reset()
        self._started = False
        self.get_logger().info('cleaned up: the law\'s state is reset')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._active = False
        self.exit_code = 0
        return TransitionCallbackReturn.SUCCESS

    # -- inputs -------------------------------------------------------------------------
    def _on_trajectory(self, data: bytes) -> None:
        t0 = time.perf_counter()
        try:
            n = trajectory_points(data)
            if n > JointTrajectoryData.MAX_POINTS:
                raise ValueError(f'trajectory has {n} points, more than the limit '
                                 f'{JointTrajectoryData.MAX_POINTS}')
            traj = decode_trajectory(data)
            self.core.set_trajectory(traj, now_ns=self._accepted_ns)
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
        self._unusable += 1
        if self._unusable == 1:
            self._unusable_since = time.monotonic()
        self._last_reject = f'{reason}: {detail}'

    def _map_names(self, names) -> bool:
        """Map our joints to their index in ``names`` (the ros2_control way: other joints of
        the machine are ignored; one of ours missing or given twice is an error)."""
        missing = [j for j in self.joints if j not in names]
        twice = [j for j in self.joints if names.count(j) > 1]
        if missing or twice:
            self._reject('names', f'joint names {list(names)}: missing {missing}, '
                         f'given twice {twice}')
            return False
        self._idx = tuple(names.index(j) for j in self.joints)
        self._names = list(names)
        return True

    def _on_state(self, data: bytes) -> None:
        if not self._active:
            self.inactive_states += 1
            return
        t_in = time.perf_counter()
        c_in = time.thread_time()
        try:
            sec, nsec, names, pos, vel, eff = self._decoder.decode(data)
        except CdrError as exc:
            self._reject('malformed', str(exc))
            return
        bad = stamp_problem(sec, nsec)
        if bad:
            self._reject('stamp', bad)
            return
        t_ns = sec * NS + nsec
        if names != self._names and not self._map_names(names):
            return
        n = len(names)
        if len(pos) != n or len(vel) != n or len(eff) not in (0, n):
            self._reject('lengths', f'{n} names, {len(pos)} positions, {len(vel)} velocities,'
                         f' {len(eff)} efforts')
            return
        i0, i1, i2 = self._idx
        q = (pos[i0], pos[i1], pos[i2])
        qd = (vel[i0], vel[i1], vel[i2])
        e = (eff[i0] + eff[i1] + eff[i2]) if eff else 0.0
        if not math.isfinite(q[0] + q[1] + q[2] + qd[0] + qd[1] + qd[2] + e):
            self._reject('non_finite', f'position {list(q)}, velocity {list(qd)}' +
                         (f', effort {[eff[i0], eff[i1], eff[i2]]}' if eff else ''))
            return
        core = self.core
        last = core.last_ns
        restart = False
        if last is not None and t_ns <= last:
            if self.sup.mode != Mode.HOLD and not self._ended:
                self._reject('backwards' if t_ns < last else 'duplicate',
                             f'stamp {t_ns} ns after {last} ns')
                return
            restart = True          # a restarted plant: resync resets the stamp history
        now_ns = time.monotonic_ns()
        now = now_ns / NS
        gate = self.gate
        if not restart:
            bad = gate.check(t_ns, now_ns, self.sup.mode == Mode.HOLD)
            if bad:
                self._reject('stamp_jump', bad)
                return
        gate.accept(t_ns, now_ns, restart)
        if gate.offset_ns is not None and self._armed:
            late = gate.offset_ns - (t_ns - now_ns)     # after the earliest arrival seen
            if late > self.state_late_max_ns:
                self.state_late_max_ns = late
        self._accepted_ns = t_ns
        self._unusable = 0
        prev = self.sup.last_state
        if prev is not None and now - prev > self.state_gap_max and self._armed:
            self.state_gap_max = now - prev     # the longest wait between two valid states
        verdict = self.sup.on_state(now, q)
        self._q, self._qd = q, qd
        self._armed = True
        try:
            if not self._started and verdict != 'hold':
                self._started = True
                if not self.lockstep:     # the plan starts here, from the measured state
                    shift = core.start(t_ns, q, qd, core.law.params.start_blend)
                    restart = False
                    if verdict == 'resume':          # (HOLD before the first state: e-stop)
                        verdict = 'run'
                        self._hold_since = self._hold_tau = None
                    moved = (f' (moved by {itf.ns_seconds(shift):.6f} s: its start had '
                             'passed or it was stamped 0)' if shift else '')
                    self.get_logger().info(
                        f'started at t = {itf.ns_seconds(t_ns):.6f} s (machine clock): plan '
                        f'from {itf.ns_seconds(core.sampler.traj.start_ns):.6f} s{moved}, '
                        'reference blended from the measured pose')
            if verdict == 'run' and not restart:
                out, ref = core.step(t_ns, q, qd)
            else:
                if self.sup.holds != self._holds_seen:
                    self._on_hold(now, publish=False)
                if verdict == 'hold':
                    self._answer_hold(now, t_ns)
                    return
                out, ref = self._resume(now, t_ns, q, qd, restart)
        except (ValueError, ArithmeticError) as exc:     # e.g. a state far outside the model
            self._reject('error', f'control step at {t_ns} ns failed: {exc}')
            return
        self._ended = self.lockstep and t_ns >= self._end_ns
        if self._ended:
            self._armed = False     # the plant's last state: its exit is no fault
        self.cmd_pub.publish(self._cmd_enc.encode(t_ns, out.tau))
        self._last_tau = out.tau
        enc = self._js_enc.encode
        self.ref_pub.publish(enc(t_ns, *ref))
        self.sl_pub.publish(enc(t_ns, out.s, out.integral, out.switching))
        self.gn_pub.publish(self._gn_enc.encode(t_ns, out.ks, out.tau_m))
        self.answered += 1
        if core.sampler is not self._plan_sent:
            self._publish_plan()                  # placed at activation, or a replacement
        now = time.perf_counter()
        self.busy += now - t_in
        self.cpu += time.thread_time() - c_in
        self.stats.tick(now)
        if self._t_first is None:
            self._t_first = now
        self._t_last = now

    # -- HOLD -----------------------------------------------------------------------------
    def _stale_timeout(self, stale_periods: int) -> float:
        t = stale_periods * self.period
        return max(t, self.lockstep_min if self.lockstep else self.realtime_min)

    def _on_estop(self, data: bytes) -> None:
        # std_msgs/Bool CDR: the 4-byte encapsulation, then one byte 0 or 1
        if len(data) < 5 or data[0] != 0 or data[1] not in (0, 1) or data[4] > 1:
            self.rejected.reject(self.get_logger(), 'estop', 'emergency stop',
                                 f'malformed std_msgs/Bool ({len(data)} bytes)')
            return
        on = data[4] == 1
        now = time.monotonic()
        if on == self.sup.estop:
            return
        self.sup.set_estop(on)
        if on:
            self.estops += 1
            if self.sup.holds != self._holds_seen:
                self._on_hold(now, publish=True)          # the hold output goes out now
            else:                                         # already holding: say why now
                self._log('error', now, 'HOLD: emergency stop', force=True)
        else:
            self._log('warning', now, 'emergency stop released: RUN again on '
                      'the next valid state inside the limits', force=True)
            self._event_diag(now)

    def _on_hold(self, now: float, publish: bool) -> None:
        """HOLD was entered (by the watchdog, the emergency stop or a state): report it."""
        sup = self.sup
        self._holds_seen = sup.holds
        self._hold_since = now
        # 'pose' holds the arm where HOLD began, braked from the last state on the nominal
        # model's prediction while no state comes (ControllerCore.hold_coast)
        if self._q is not None:
            self.core.hold_begin(self._q, self._qd, self._last_tau, self._accepted_ns)
        self._hold_answers = 0
        since = None if sup.last_state is None else now - sup.last_state
        stale = sup.reason.startswith('no valid')
        if stale and since is not None:
            self.stale_latency_max = max(self.stale_latency_max, since)
        self.hold_events.append({
            'n': sup.holds, 'reason': sup.reason, 'at': now, 'last_state': sup.last_state,
            'since_state_ms': None if since is None else 1e3 * since,
            'stamp_ns': self.core.last_ns, 'q': self._q})
        if publish:
            self._publish_hold(now)
        else:
            self._next_hold_pub = now + self.period
        after = (f'; {1e3 * since:.3f} ms after the last valid state' if since is not None
                 else '')
        self._log('error', now,
                  f'HOLD {sup.holds}: {sup.reason}{after}; output: {self._hold_text()}',
                  force=sup.reason == 'emergency stop')
        self._event_diag(now)

    def _hold_text(self) -> str:
        mode = self.core.law.params.hold_output
        if mode == 'silent':
            return 'none (silent)'
        if self._q is None:
            return f'{mode}: none yet (no state)'
        tau = self.core.hold_torque(self._q, self._qd)
        return f'{mode} [{", ".join(f"{x:.6g}" for x in tau)}] N m'

    def _publish_hold(self, now: float) -> None:
        """HOLD output (labelled, see the module doc): the hold torque at the last pose."""
        nxt = self._next_hold_pub + self.period
        self._next_hold_pub = nxt if nxt > now else now + self.period
        if self._q is None or not self._active or self._accepted_ns is None:
            return
        # no state since the last output: the machine's time now, as its clock tells
        t_est = self._accepted_ns + max(0, int((now - self.sup.last_state) * NS))
        tau = self.core.hold_coast(t_est)
        if tau is None:
            return
        self.cmd_pub.publish(self._hold_enc.encode(None, tau))
        self._hold_tau = self._last_tau = tau
        self.hold_output_published += 1

    def _answer_hold(self, now: float, t_ns: int) -> None:
        """A state received in HOLD: answer it with the hold torque (law not stepped)."""
        self._hold_answers += 1
        self.hold_answered += 1
        self._next_hold_pub = now + self.period
        tau = self.core.hold_torque(self._q, self._qd, t_ns)
        if tau is not None:
            self.cmd_pub.publish(self._cmd_enc.encode(t_ns, tau))
            self._hold_tau = self._last_tau = tau

    def _resume(self, now: float, t_ns: int, q: tuple, qd: tuple, restart: bool):
        """Leave HOLD (or a restarted plant after the run's end) on the valid state t_ns."""
        core = self.core
        # lockstep: if no state was answered in HOLD and this one follows the last answered
        # one, the plant's time did not move and the (ignored) hold output did not act
        go_on = (self.lockstep and not restart and self._hold_answers == 0
                 and core.last_ns is not None and t_ns == core.last_ns + self._h_ns)
        held = 0.0 if self._hold_since is None else now - self._hold_since
        if not go_on:
            core.resync(t_ns, q, qd, core.resume_blend(held, self.period))
        out, ref = core.step(t_ns, q, qd)
        prev = None if go_on else self._hold_tau   # go_on: the hold output did not act
        self.last_jump = None if prev is None else tuple(a - b for a, b in zip(out.tau, prev))
        self.resumes += 1
        self.restarts += restart
        event = {'at': now, 'stamp_ns': t_ns, 'held_s': held, 'restart': restart,
                 'resynced': not go_on, 'jump': self.last_jump}
        self.resume_events.append(event)
        if restart and len(self.restart_events) < 100:
            self.restart_events.append(event)
        why = 'restarted plant, ' if restart else ''
        how = ('law continued: no state was missed and the lockstep plant does not apply '
               'HOLD output' if go_on else 'reference re-synchronised')
        jump = ('' if self.last_jump is None else ', torque jump from the last hold output ['
                + ', '.join(f'{x:.6g}' for x in self.last_jump) + '] N m')
        self._log('warning', now,
                  f'RUN again at t = {itf.ns_seconds(t_ns):.6f} s after {held:.3f} s in HOLD '
                  f'({why}{how}{jump})')
        self._hold_since = None
        self._hold_tau = None
        self._event_diag(now)
        return out, ref

    def _event_diag(self, now: float) -> None:
        """/diagnostics at once on a change of HOLD/RUN/estop, at most 10 a second (a change
        within 0.1 s of the last report goes out 0.1 s after it); the 1 Hz schedule stays."""
        if now < self._next_event_diag:
            self._event_pending = True
            return
        self._next_event_diag = now + 0.1
        self._event_pending = False
        keep = self.diag.next
        self._diagnostics(now)
        self.diag.next = keep

    def _log(self, fn: str, now: float, text: str, force: bool = False) -> None:
        """HOLD/RUN messages ('error' or 'warning'): at most one a second (``force``: always),
        skipped ones counted."""
        if not force:
            if now < self._next_log:
                self._log_skipped += 1
                return
            self._next_log = now + 1.0
        if self._log_skipped:
            text += f' ({self._log_skipped} HOLD/RUN messages skipped before this one)'
            self._log_skipped = 0
        log = self.get_logger()
        if fn == 'error':             # one call site per severity (rclpy insists)
            log.error(text)
        else:
            log.warning(text)

    # -- what travels with the loop -------------------------------------------------------
    def _publish_config(self, values: dict) -> None:
        """controller/config: the parameter file of ``values`` (the declared sections)."""
        from std_msgs.msg import String
        from ..messages.config_topics import controller_yaml
        self.config_pub.publish(String(data=controller_yaml(values)))
        self.configs_published += 1

    def _publish_plan(self) -> None:
        """controller/joint_trajectory: the plan the core tracks, once it is placed in the
        states' clock (realtime: by the first activation)."""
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
        vals = {**self.params.values, **new}
        p = vals['controller']
        core = build_controller(vals['machine'], vals['soil'], vals['planner'], p)
        old = self.core
        core.adopt(old)
        st = old.law.state
        ks = list(st.ks) if p.law == 'asmc' else list(p.ks)
        core.law.reset(ControllerState(list(st.integral), ks, list(st.estimate)))
        # the estimator designed before it is used (realtime: the grid; designs whose inputs
        # did not change come from the cache of kernel.estimator_pack)
        core.law.prepare(self.period, realtime=not self.lockstep)
        if old.law.params.estimator == p.estimator == 'kalman':
            core.law.xk = old.law.xk              # the state estimate goes on
        self.core = core
        sup = self.sup                            # the supervisor keeps its mode
        sup.timeout = self._stale_timeout(p.stale_periods)
        self.gate.max_step_ns = p.stale_periods * self._h_ns
        sup.position_min, sup.position_max = tuple(p.position_min), tuple(p.position_max)
        self._publish_config(vals)                # what is in force now

    # -- start-up and diagnostics -----------------------------------------------------------
    def _check_ready(self, now: float) -> None:
        """Subscribe to joint_states once a trajectory is there and the plant is connected."""
        if self.core.sampler is None:
            self._waiting = f'waiting for a trajectory on {itf.TRAJECTORY}'
            return
        subs = self.get_subscriptions_info_by_topic(itf.COMMANDS)
        matched = self.cmd_pub.get_subscription_count()
        missing = [n for n in self.wait_for if n not in {i.node_name for i in subs}]
        if missing:
            # a recorder must know us before the loop starts, or it misses the first states
            self._waiting = f'waiting for {missing} to subscribe to {itf.COMMANDS}'
            return
        if self.sync_plant and self.lockstep:
            # the plant's command reader and its state writer must be known here, so the
            # joint_states reader created below matches the plant's writer at once
            pubs = self.get_publishers_info_by_topic(itf.JOINT_STATES)
            if not any(i.node_name == self.sync_plant for i in subs) or \
                    not any(i.node_name == self.sync_plant for i in pubs):
                self._waiting = (f'waiting for {self.sync_plant} (subscriber of {itf.COMMANDS},'
                                 f' publisher of {itf.JOINT_STATES})')
                self._plant_seen = None
                return
            if self._plant_seen is None:
                self._plant_seen = now
            # every known subscriber of every per-step topic matched by our writer (after 2 s:
            # the commands by one at least; another reader may have incompatible QoS)
            late = self.unmatched((self.cmd_pub, self.ref_pub, self.sl_pub, self.gn_pub))
            if late and not (matched >= 1 and now - self._plant_seen > 2.0):
                self._waiting = f'waiting for our writers to match ({", ".join(late)})'
                return
        elif matched < 1:
            self._waiting = f'waiting for a subscriber of {itf.COMMANDS}'
            return
        from sensor_msgs.msg import JointState
        # lockstep: reliable (one state outstanding, none may be lost); realtime: best effort
        # (matches reliable and best-effort publishers: a machine's joint_state_broadcaster
        # or a sensor-data bridge; only the newest state matters)
        self.js_sub = self.create_subscription(JointState, itf.JOINT_STATES, self._on_state,
                                               INPUT_QOS if self.lockstep else SENSOR_QOS,
                                               raw=True)
        self._waiting = ''
        self.get_logger().info(f'ready: subscribed to {itf.JOINT_STATES} ({self.mode})')

    def report(self) -> dict:
        wall = (self._t_last - self._t_first) if self._t_first is not None else 0.0
        return {'answered': self.answered, 'rejected': dict(self.rejected),
                'plans_published': self.plans_published,
                'configs_published': self.configs_published,
                'lifecycle': 'active' if self._active else 'inactive',
                'activations': self.activations, 'inactive_states': self.inactive_states,
                'rejected_total': self.rejected.total, 'trajectories': self.trajectories,
                'answer_rate': (self.answered - 1) / wall if wall > 0 else 0.0,
                'callback_wall_us': 1e6 * self.busy / max(1, self.answered),
                'callback_cpu_us': 1e6 * self.cpu / max(1, self.answered),
                'last_stamp_ns': self.core.last_ns,
                'supervisor': self.sup.mode.value, 'reason': self.sup.reason,
                'holds': self.sup.holds, 'hold_events': self.hold_events.items(),
                'hold_events_omitted': self.hold_events.omitted,
                'stale_limit_ms': 1e3 * self.sup.timeout,
                'stale_latency_max_ms': 1e3 * self.stale_latency_max,
                'state_gap_max_ms': 1e3 * self.state_gap_max,
                'state_late_max_ms': self.state_late_max_ns / 1e6,
                'hold_output_published': self.hold_output_published,
                'hold_answered': self.hold_answered, 'resumes': self.resumes,
                'restarts': self.restarts, 'estops': self.estops,
                'last_resume_jump': self.last_jump,
                'resume_events': self.resume_events.items(),
                'resume_events_omitted': self.resume_events.omitted,
                'restart_events': self.restart_events}

    def poll(self, now: float) -> float:
        if self.js_sub is None and now >= self._next_check:
            self._next_check = now + 0.02
            self._check_ready(now)
            if self.js_sub is None and now >= self._next_wait_log:   # say why, every 5 s
                self._next_wait_log = now + 5.0
                self.get_logger().info(f'not started: {self._waiting}')
        sup = self.sup
        if sup.mode == Mode.HOLD:
            if now >= self._next_hold_pub:
                self._publish_hold(now)
        elif self._armed and now - sup.last_state > sup.timeout:     # the watchdog
            # judged on the newest state available: take what is queued first (a controller
            # that was not scheduled for a while must not hold while fresh states wait)
            if self._take_queued():
                now = time.monotonic()
            why = (f'{self._unusable} state(s) received but not usable, the last: '
                   f'{self._last_reject}' if self._unusable else '')
            sup.check(now, why)
            if sup.holds != self._holds_seen:
                self._on_hold(now, publish=True)
        elif self._unusable and self._active and not self._armed and \
                now - self._unusable_since > sup.timeout:
            # states arrive, none usable yet (wrong names, stamps, ...): say so, as an ERROR
            sup.check_unusable(now, self._unusable_since,
                               f'{self._unusable} state(s), the last: {self._last_reject}')
            if sup.holds != self._holds_seen:
                self._on_hold(now, publish=True)
        if self._event_pending and now >= self._next_event_diag:
            self._event_diag(now)
        if self.diag.due(now):
            self._diagnostics(now)
        nxt = self.diag.next
        if self.js_sub is None:
            nxt = min(nxt, self._next_check)
        if self._event_pending:
            nxt = min(nxt, self._next_event_diag)
        if sup.mode == Mode.HOLD:
            nxt = min(nxt, self._next_hold_pub)
        elif self._armed:
            nxt = min(nxt, sup.last_state + sup.timeout + 1e-6)     # wake at the deadline
        elif self._unusable:
            nxt = min(nxt, self._unusable_since + sup.timeout + 1e-6)
        return max(0.0, min(nxt - now, SIGNAL_LATENCY_S))

    def _take_queued(self, limit: int = 1000) -> int:
        """Run :meth:`_on_state` on the states queued on joint_states now (the executor
        would run them next); returns how many there were."""
        sub = self.js_sub
        n = 0
        while sub is not None and n < limit and sub.handle is not None:
            with sub.handle:
                got = sub.handle.take_message(sub.msg_type, True)
            if got is None:
                break
            self._on_state(got[0])
            n += 1
        return n

    def _diagnostics(self, now: float) -> None:
        w = self.stats.window(time.perf_counter())
        sup = self.sup
        hold = sup.mode == Mode.HOLD
        values = {'state': self._waiting or ('inactive' if not self._active else
                                             'hold' if hold else 'running'), 'mode': self.mode,
                  'lifecycle': 'active' if self._active else 'inactive',
                  'inactive_states': self.inactive_states,
                  'answered': self.answered, 'rate_hz': w['rate'],
                  'interval_mean_ms': w['mean_ms'], 'interval_std_ms': w['std_ms'],
                  'interval_max_ms': w['max_ms'], 'rejected_total': self.rejected.total}
        for k in ('names', 'lengths', 'non_finite', 'stamp', 'stamp_jump', 'backwards',
                  'duplicate', 'malformed', 'error', 'trajectory', 'estop', 'clock'):
            values[f'rejected_{k}'] = self.rejected.get(k, 0)
        values['law'] = self.core.law.params.law
        ev = self.hold_events.last()
        values.update({
            'supervisor': sup.mode.value, 'reason': sup.reason, 'estop': sup.estop,
            'holds': sup.holds, 'hold_output': self.core.law.params.hold_output,
            'stale_limit_ms': 1e3 * sup.timeout,
            'last_state_age_ms': (1e3 * (now - sup.last_state) if sup.last_state is not None
                                  else math.nan),
            'last_state_monotonic': sup.last_state if sup.last_state is not None else math.nan,
            'hold_for_s': now - self._hold_since if self._hold_since is not None else 0.0,
            'last_hold_reason': ev.get('reason', ''),
            'last_hold_monotonic': ev.get('at', math.nan),
            'last_hold_since_state_ms': (ev.get('since_state_ms') if ev.get('since_state_ms')
                                         is not None else math.nan),
            'stale_latency_max_ms': 1e3 * self.stale_latency_max,
            'hold_output_published': self.hold_output_published,
            'hold_answered': self.hold_answered, 'resumes': self.resumes,
            'restarts': self.restarts, 'estops': self.estops,
            'last_resume_jump': (json.dumps([round(x, 6) for x in self.last_jump])
                                 if self.last_jump is not None else '')})
        if hold:
            # after the run's final state (realtime) the plant stopping is expected: WARN
            done = sup.reason.startswith('no valid') and self.core.last_ns is not None and \
                self.core.last_ns >= self._end_ns
            msg, level = f'HOLD: {sup.reason}', 1 if done else 2
        else:
            msg = self._waiting or f'{self.answered} states answered'
            level = 1 if self.rejected.total else 0
        self.diag.publish(now, msg, values, level=level)

    def finish(self) -> None:
        print('controller: done ' + json.dumps(self.report()), flush=True)


def main(argv: list[str] | None = None) -> int:
    return run_node(ControllerNode, 'controller', argv)


if __name__ == '__main__':
    sys.exit(main())
