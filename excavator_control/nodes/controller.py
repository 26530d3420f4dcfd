"""Controller node: /joint_states -> ControllerCore.step -> /effort_controller/commands.

Parameters: ``machine.*``, ``soil.*``, ``loop.*``, the task as ``planner.*`` (the
nominal soil torque acts along the task line) and the law
(:class:`~excavator_control.params.ControllerParams`) without prefix; plus
``sync.plant`` (the plant's node name: its command reader and state writer must be
known before the controller subscribes to /joint_states; '' = any command subscriber)
and ``sync.wait_for`` (recorders that must subscribe to the commands first).

Per state on /joint_states (mapped by joint *name* to the order of ``joints``;
missing/unknown/duplicate names, wrong array lengths, non-finite values,
backwards or repeated stamps are rejected: counted, logged at most once a
second, never used), the controller calls ``ControllerCore.step(t_ns, q, qd)``
with ``t_ns = stamp.sec * 1e9 + stamp.nanosec`` and publishes, stamped with the
state's stamp:

* /effort_controller/commands  Float64MultiArray, τ in the order of ``joints``
  (published first: it is the loop's critical path);
* /controller/reference  JointState θd, θ̇d, θ̈d (position, velocity, effort);
* /controller/sliding    JointState s, ∫s dt, switching term;
* /controller/gains      JointState Ks (position), τm (effort), no velocity;

exactly as :func:`excavator_control.offline.write_bag` writes them. Each stamp is
answered at most once, so a plant can match "the first command after state k" to
state k.

Start-up: the controller subscribes to /joint_states only once it has a trajectory,
knows the plant's state writer and command reader and has matched every known
command reader (the plant's, the recorders'); a plant waiting for the controller's
/joint_states subscription (see :mod:`excavator_plant.node`) thus knows both
directions are connected before it publishes state 0.

Runtime parameter changes rebuild the law (and nominal model/soil load) from the
new dataclasses and swap it in between two states, keeping the trajectory and the
state ∫s dt and Ks (ASMC: the adapted Ks; SMC: Ks is the new constant gain).
"""
from __future__ import annotations

import json
import math
import sys
import time

from .. import interfaces as itf
from ..control import ControllerState
from ..loop import build_controller
from ..ros_params import RosParams, declare_extra, warn_unknown_overrides
from .common import (INPUT_QOS, LATCHED_QOS, STREAM_QOS, CdrError, Counter, Diagnostics,
                     IntervalStats, JointStateDecoder, LoopNode, make_encoder, run_node,
                     trajectory_from_msg)

NS = itf.NS_PER_S


class ControllerNode(LoopNode):
    def __init__(self, node_name: str = 'controller', **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory
        self.params = RosParams.for_node(self, 'controller')
        v = self.params.declare()
        self.sync_plant = declare_extra(
            self, 'sync.plant', 'plant', 'start-up: node whose subscription to '
            f'{itf.COMMANDS} must be matched before subscribing to {itf.JOINT_STATES} '
            "('' = any subscriber)")
        self.wait_for = tuple(declare_extra(
            self, 'sync.wait_for', (), f'start-up: nodes (recorders) that must be subscribed to '
            f'{itf.COMMANDS} before subscribing to {itf.JOINT_STATES}'))
        self.joints = v['controller'].joints
        self.core = build_controller(v['machine'], v['soil'], v['planner'], v['controller'])
        self.mode = v['loop'].mode

        self.cmd_pub = self.create_publisher(Float64MultiArray, itf.COMMANDS, STREAM_QOS)
        self.ref_pub = self.create_publisher(JointState, itf.REFERENCE, STREAM_QOS)
        self.sl_pub = self.create_publisher(JointState, itf.SLIDING, STREAM_QOS)
        self.gn_pub = self.create_publisher(JointState, itf.GAINS, STREAM_QOS)
        # per-step messages as CDR bytes (see common: "CDR fast path")
        log = self.get_logger()
        self._cmd_enc = make_encoder('float64_array', sizes=(3,), logger=log)
        self._js_enc = make_encoder('joint_state', self.joints, (3, 3, 3), log)
        self._gn_enc = make_encoder('joint_state', self.joints, (3, 0, 3), log)
        self._decoder = JointStateDecoder()

        self.create_subscription(JointTrajectory, itf.TRAJECTORY, self._on_trajectory,
                                 LATCHED_QOS)
        self.js_sub = None
        self._names: list[str] | None = None
        self._idx = (0, 1, 2)
        self.rejected = Counter()
        self.trajectories = 0
        self.answered = 0
        self.busy = 0.0
        self.cpu = 0.0
        self.stats = IntervalStats()
        self.diag = Diagnostics(self)
        self._next_check = 0.0
        self._plant_seen: float | None = None
        self._waiting = 'waiting for a trajectory'
        self._t_first: float | None = None
        self._t_last: float | None = None
        self.params.enable_updates(self._apply)
        warn_unknown_overrides(self)

    # -- inputs -------------------------------------------------------------------------
    def _on_trajectory(self, msg) -> None:
        try:
            traj = trajectory_from_msg(msg)
            self.core.set_trajectory(traj)
        except ValueError as exc:
            n = self.rejected.add('trajectory')
            self.get_logger().error(f'trajectory rejected ({n}): {exc}')
            return
        self.trajectories += 1
        self.get_logger().info(
            f'trajectory {self.trajectories}: {len(traj.times_ns)} points, '
            f'{itf.ns_seconds(traj.times_ns[-1]):g} s from t = '
            f'{itf.ns_seconds(traj.start_ns):g} s')

    def _reject(self, reason: str, detail: str) -> None:
        self.rejected.reject(self.get_logger(), reason, 'state', detail)

    def _map_names(self, names) -> bool:
        joints = self.joints
        if len(names) != len(set(names)):
            self._reject('names', f'duplicate joint names {list(names)}')
            return False
        missing = [j for j in joints if j not in names]
        unknown = [n for n in names if n not in joints]
        if missing or unknown:
            self._reject('names', f'joint names {list(names)}: missing {missing}, '
                         f'unknown {unknown}')
            return False
        self._idx = tuple(names.index(j) for j in joints)
        self._names = list(names)
        return True

    def _on_state(self, data: bytes) -> None:
        t_in = time.perf_counter()
        c_in = time.thread_time()
        try:
            sec, nsec, names, pos, vel, eff = self._decoder.decode(data)
        except CdrError as exc:
            self._reject('malformed', str(exc))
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
        if not math.isfinite(q[0] + q[1] + q[2] + qd[0] + qd[1] + qd[2]):
            self._reject('non_finite', f'position {list(q)}, velocity {list(qd)}')
            return
        core = self.core
        last = core.last_ns
        if last is not None and t_ns <= last:
            self._reject('backwards' if t_ns < last else 'duplicate',
                         f'stamp {t_ns} ns after {last} ns')
            return
        out, ref = core.step(t_ns, q, qd)
        self.cmd_pub.publish(self._cmd_enc.encode(None, out.tau))
        enc = self._js_enc.encode
        self.ref_pub.publish(enc(t_ns, *ref))
        self.sl_pub.publish(enc(t_ns, out.s, out.integral, out.switching))
        self.gn_pub.publish(self._gn_enc.encode(t_ns, out.ks, out.tau_m))
        self.answered += 1
        now = time.perf_counter()
        self.busy += now - t_in
        self.cpu += time.thread_time() - c_in
        self.stats.tick(now)
        if self._t_first is None:
            self._t_first = now
        self._t_last = now

    # -- parameters ---------------------------------------------------------------------
    def _apply(self, new: dict) -> None:
        vals = {**self.params.values, **new}
        p = vals['controller']
        core = build_controller(vals['machine'], vals['soil'], vals['planner'], p)
        old = self.core
        core.sampler = old.sampler
        core.last_ns = old.last_ns
        st = old.law.state
        ks = list(st.ks) if p.law == 'asmc' else list(p.ks)
        core.law.reset(ControllerState(list(st.integral), ks))
        self.core = core

    # -- start-up and diagnostics -----------------------------------------------------------
    def _check_ready(self, now: float) -> None:
        """Subscribe to /joint_states once a trajectory is there and the plant is connected."""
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
        if self.sync_plant:
            # the plant's command reader and its state writer must be known here, so the
            # /joint_states reader created below matches the plant's writer at once
            pubs = self.get_publishers_info_by_topic(itf.JOINT_STATES)
            if not any(i.node_name == self.sync_plant for i in subs) or \
                    not any(i.node_name == self.sync_plant for i in pubs):
                self._waiting = (f'waiting for {self.sync_plant} (subscriber of {itf.COMMANDS},'
                                 f' publisher of {itf.JOINT_STATES})')
                self._plant_seen = None
                return
            if self._plant_seen is None:
                self._plant_seen = now
            # every known subscriber matched (after 2 s: any, e.g. one with incompatible QoS)
            if matched < len(subs) and not (matched >= 1 and now - self._plant_seen > 2.0):
                self._waiting = f'waiting for {itf.COMMANDS} to match ({matched}/{len(subs)})'
                return
        elif matched < 1:
            self._waiting = f'waiting for a subscriber of {itf.COMMANDS}'
            return
        from sensor_msgs.msg import JointState
        self.js_sub = self.create_subscription(JointState, itf.JOINT_STATES, self._on_state,
                                               INPUT_QOS, raw=True)
        self._waiting = ''
        self.get_logger().info(f'ready: subscribed to {itf.JOINT_STATES} ({self.mode})')

    def report(self) -> dict:
        wall = (self._t_last - self._t_first) if self._t_first is not None else 0.0
        return {'answered': self.answered, 'rejected': dict(self.rejected),
                'rejected_total': self.rejected.total, 'trajectories': self.trajectories,
                'answer_rate': (self.answered - 1) / wall if wall > 0 else 0.0,
                'callback_wall_us': 1e6 * self.busy / max(1, self.answered),
                'callback_cpu_us': 1e6 * self.cpu / max(1, self.answered),
                'last_stamp_ns': self.core.last_ns}

    def poll(self, now: float) -> float:
        if self.js_sub is None and now >= self._next_check:
            self._next_check = now + 0.02
            self._check_ready(now)
        if self.diag.due(now):
            w = self.stats.window(time.perf_counter())
            values = {'state': self._waiting or 'running', 'mode': self.mode,
                      'answered': self.answered, 'rate_hz': w['rate'],
                      'interval_mean_ms': w['mean_ms'], 'interval_std_ms': w['std_ms'],
                      'interval_max_ms': w['max_ms'], 'rejected_total': self.rejected.total}
            for k in ('names', 'lengths', 'non_finite', 'backwards', 'duplicate', 'malformed',
                      'trajectory'):
                values[f'rejected_{k}'] = self.rejected.get(k, 0)
            values['law'] = self.core.law.params.law
            self.diag.publish(now, self._waiting or f'{self.answered} states answered',
                              values, level=1 if self.rejected.total else 0)
        nxt = self.diag.next
        if self.js_sub is None:
            nxt = min(nxt, self._next_check)
        return max(0.0, nxt - now)

    def finish(self) -> None:
        print('controller: done ' + json.dumps(self.report()), flush=True)


def main(argv: list[str] | None = None) -> int:
    return run_node(ControllerNode, 'controller', argv)


if __name__ == '__main__':
    sys.exit(main())
