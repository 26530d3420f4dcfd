"""Plant node: the simulated excavator (:class:`PlantCore`) on joint_states,
plant/soil_force and clock, in lockstep (the plant owns time and waits for the answer to
each state) or realtime (a steady wall-clock loop); its protocol: docs/PLANT.md.
"""
from __future__ import annotations

import json
import math
import sys
import time
from types import SimpleNamespace

from excavator_control.core import interfaces as itf
from excavator_control.core.controller import n_steps, period_ns
from excavator_control.messages.codec import CdrError, decode_answer, encoder, is_hold_output
from excavator_control.nodes.common import (CLOCK_QOS, INPUT_QOS, LATCHED_QOS, PROGRESS_QOS,
                                            RECORDER_LAG_MAX, STREAM_QOS, Counter,
                                            SIGNAL_LATENCY_S, Diagnostics, IntervalStats,
                                            LoopNode, minute_of, per_minute,
                                            run_node)
from excavator_control.core.interfaces import NS_PER_S as NS
from excavator_control.core.params import ParameterError
from excavator_control.nodes.ros_params import RosParams, declare_extra, warn_unknown_overrides

from excavator_plant.plant import PlantDiverged, build_plant, measured, noise_stream

#: default ``clock_period``: /clock at 100 Hz of plant time (gazebo_ros publishes /clock at
#: 10 Hz by default). Nothing in the loop needs it finer: the controller and the recorder
#: work on header stamps; a node's sim-time timers tick at this resolution. Measured, recorded
#: lockstep paper_smc runs of 6 s (5 interleaved pairs): /clock with every state 1806 steps/s
#: median (1616-2072), every 10 ms 2070 (1736-2097).
CLOCK_PERIOD_S = 0.01
#: lockstep: a recorder whose progress has not moved for this long while the loop waits
#: for it is no longer waited for (its progress writer may stay known for the DDS lease)
RECORDER_STALL_S = 2.0
#: realtime: sleep until this long before a tick, then poll (sleep wake-ups are ~0.1 ms late)
SPIN_AHEAD = 0.00015


def _reduce_timer_slack() -> None:
    """Linux: 1 us timer slack instead of 50 us for this process (sharper realtime ticks)."""
    try:
        import ctypes
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, 1000, 0, 0, 0)          # PR_SET_TIMERSLACK, ns
    except Exception:  # noqa: BLE001 - best effort
        pass


class PlantNode(LoopNode):
    def __init__(self, node_name: str = 'plant', **node_kwargs) -> None:
        super().__init__(node_name, **node_kwargs)
        from geometry_msgs.msg import Vector3Stamped
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        self.t_created = time.perf_counter()
        self.params = RosParams.for_node(self, 'plant')
        v = self.params.declare()
        self.wait_for = tuple(declare_extra(
            self, 'sync.wait_for', ('controller',),
            f'start-up: nodes that must be subscribed to {itf.JOINT_STATES} before state 0'))
        self.settle = float(declare_extra(
            self, 'sync.settle', 0.2, 'start-up: seconds the connections must hold before '
            'state 0 [s]'))
        self.republish = float(declare_extra(
            self, 'sync.republish', 2.0, 'lockstep: publish an unanswered state again after '
            'this many seconds; realtime: state 0 while no command came (0 = never) [s]'))
        self.recorder_lag = declare_extra(
            self, 'sync.recorder_lag', 500, 'lockstep: states a recorder of sync.wait_for '
            f'that reports on <name>/{itf.PROGRESS} may lag before the plant waits for it '
            f'(0 = never wait; at most {RECORDER_LAG_MAX})')
        if not (isinstance(self.recorder_lag, int) and
                0 <= self.recorder_lag <= RECORDER_LAG_MAX):
            raise ParameterError(
                f'sync.recorder_lag must be an integer in [0, {RECORDER_LAG_MAX}] (the '
                f'per-step writers keep {STREAM_QOS.depth} samples for a lagging reader), got '
                f'{self.recorder_lag!r}')
        self.clock_period = float(declare_extra(
            self, 'clock_period', CLOCK_PERIOD_S, f'sim seconds between {itf.CLOCK} messages '
            '(with the state at or after each multiple, and the first and last state; 0 = '
            'with every state) [s]'))
        if not (math.isfinite(self.clock_period) and self.clock_period >= 0.0):
            raise ParameterError(f'clock_period must be a finite number >= 0 s, got '
                                 f'{self.clock_period}')
        self._clock_ns = int(round(self.clock_period * NS))
        self._next_clock_ns = 0
        if not all(isinstance(n, str) and n for n in self.wait_for):
            raise ParameterError(f'sync.wait_for: expected node names, got {self.wait_for}')
        loop = v['loop']
        self.loop = loop
        self.mode = loop.mode
        self.lockstep = loop.mode == 'lockstep'
        cfg = SimpleNamespace(loop=loop)
        self.h_ns = period_ns(cfg)
        self.n = n_steps(cfg)
        self.period = self.h_ns / NS
        self.core = build_plant(v['machine'], v['soil'], v['planner'], v['plant'])
        # plant.noise_*: what states 0..N measure, as excavator_control.sim.offline adds it
        self._noise = noise_stream(v['plant'], self.n + 1)
        self.joints = v['plant'].joints
        if not self.lockstep:
            _reduce_timer_slack()

        self.js_pub = self.create_publisher(JointState, itf.JOINT_STATES, STREAM_QOS)
        self.soil_pub = self.create_publisher(Vector3Stamped, itf.SOIL, STREAM_QOS)
        self.clock_pub = self.create_publisher(Clock, itf.CLOCK, CLOCK_QOS)
        from std_msgs.msg import String
        self.config_pub = self.create_publisher(String, itf.PLANT_CONFIG, LATCHED_QOS)
        self.cmd_sub = self.create_subscription(Float64MultiArray, itf.COMMANDS,
                                                self._on_command, INPUT_QOS, raw=True)
        # lockstep: recorders that report their progress hold the loop when they lag
        self._recorded: dict[str, int] = {}     # recorder -> states it has written
        self._progress_at: dict[str, float] = {}   # when each one's progress last moved
        self._dropped: list[str] = []           # recorders no longer waited for
        self._recorded_min = 0
        self._progress_subs: list = []
        if self.lockstep and self.recorder_lag:
            from std_msgs.msg import UInt64
            self._progress_subs = [self.create_subscription(
                UInt64, itf.progress_topic(name),
                lambda msg, name=name: self._on_progress(name, msg.data), PROGRESS_QOS)
                for name in self.wait_for]
        self._held: tuple[float, float, float] | None = None   # answer waiting for them
        self._held_since = 0.0
        self._drain_code: int | None = None     # finished, waiting for the recorders
        self.recorder_waits = 0
        self.recorder_wait_s = 0.0
        # per-step messages as CDR bytes (excavator_control.messages.codec)
        self._js_enc = encoder('joint_state', self.joints, (3, 3, 3))
        self._soil_enc = encoder('vector3_stamped')
        self._clock_enc = encoder('clock')

        self.k = 0                        # index of the last published state
        self.outstanding: int | None = None
        self.started = False
        self.finished = False
        self.status = 'waiting'
        self.rejected = Counter()
        self.ignored = 0
        self.hold_commands = 0            # HOLD output of the controller (see _on_command)
        self.republished = 0
        self.late = 0
        self.late_minutes: dict[int, int] = {}   # late commands per minute of sim time
        self.missed = 0
        self.received = 0
        self.busy = 0.0
        self.cpu = 0.0
        self.latest = (0.0, 0.0, 0.0)
        self.fresh = False
        self.stats = IntervalStats()
        self.lateness_sum = 0.0
        self.lateness_max = 0.0
        self.latency: list[float] = []
        self._t_pub = 0.0
        self._t_start = 0.0
        self._t_end = 0.0
        self._next_tick = 0.0
        self._sync_since: float | None = None
        self._sync_grace: float | None = None
        self._waiting = 'starting'
        self._next_check = 0.0
        self._progress_every = max(1, self.n // 100)
        self.diag = Diagnostics(self)
        self.params.enable_updates(self._apply)
        warn_unknown_overrides(self)
        self._publish_config(v['plant'])
        self.get_logger().info(
            f'{self.mode}: {self.n} steps of {self.h_ns} ns; waiting for '
            f'{list(self.wait_for)} on {itf.JOINT_STATES}')

    # -- states -------------------------------------------------------------------------
    def _publish_state(self) -> None:
        core = self.core
        t_ns = core.t_ns
        x = core.x
        q, qd = (x[0:3], x[3:6]) if self._noise is None else \
            measured(x[0:3], x[3:6], self._noise, min(self.k, self.n))
        data = self._js_enc.encode(t_ns, q, qd, core.applied)
        self._t_pub = time.perf_counter()
        self.js_pub.publish(data)
        # clock after the state: the controller answers the state before it spends a callback
        # on its clock (it controls on header stamps); measured, lockstep without recorder
        # 2660 -> 3250 steps/s (3 interleaved pairs)
        if t_ns >= self._next_clock_ns or self.k >= self.n:
            self.clock_pub.publish(self._clock_enc.encode(t_ns))
            if self._clock_ns:
                self._next_clock_ns = (t_ns // self._clock_ns + 1) * self._clock_ns
        soil = core.model.soil
        f = soil.components(itf.ns_seconds(t_ns)) if soil is not None else (0.0, 0.0, 0.0)
        self.soil_pub.publish(self._soil_enc.encode(t_ns, f))
        k = self.k
        if k % self._progress_every == 0 or k == self.n:
            print(f'plant: progress {k}/{self.n} t={itf.ns_seconds(t_ns):.6f}', flush=True)

    def _start(self, now: float) -> None:
        self.started = True
        self.status = 'running'
        self._waiting = ''
        self.wait_s = time.perf_counter() - self.t_created
        self.get_logger().info(f'connected after {self.wait_s:.2f} s: publishing state 0')
        self._t_start = time.perf_counter()
        self.stats.tick(self._t_start)
        self._publish_state()
        if self.lockstep:
            self.outstanding = 0
        else:
            self._next_tick = math.inf          # the clock starts with the first command

    def _step(self, tau) -> bool:
        try:
            self.core.step(tau, self.h_ns)
        except PlantDiverged as exc:
            self.get_logger().error(f'plant diverged: {exc}')
            self._finish('diverged', 3)
            return False
        self.k += 1
        self.stats.tick(time.perf_counter())
        self._publish_state()
        return True

    def _finish(self, status: str, code: int) -> None:
        self.finished = True
        self.outstanding = None
        self.status = status
        self._t_end = time.perf_counter()
        print('plant: done ' + json.dumps(self.report()), flush=True)
        if status == 'ok' and self._recorded and self._recorded_min < self.k + 1:
            # lockstep: exit once every recorder waited for has taken every state (the
            # writers' histories die with this process), or is dropped (_check_recorders)
            self._drain_code = code
            now = time.perf_counter()       # a recorder may stall RECORDER_STALL_S from now
            self._progress_at.update({name: now for name in self._recorded})
            return
        self.exit_code = code

    # -- commands ---------------------------------------------------------------------------
    def _on_command(self, raw: bytes) -> None:
        if len(raw) != 84 and is_hold_output(raw):
            # the controller's HOLD output answers no state: in lockstep only an answer
            # moves time; in realtime it is applied like any command (checked below)
            self.hold_commands += 1
            if self.lockstep:
                return
        try:
            stamp, data = decode_answer(raw)
        except CdrError as exc:
            self.rejected.reject(self.get_logger(), 'malformed', 'command', str(exc))
            return
        if len(data) != 3:
            self.rejected.reject(self.get_logger(), 'lengths', 'command',
                                 f'{len(data)} values, expected 3')
            return
        a, b, c = data
        if not math.isfinite(a + b + c):
            self.rejected.reject(self.get_logger(), 'non_finite', 'command', str(list(data)))
            return
        if self.lockstep and self.outstanding is not None and stamp != self.core.t_ns:
            # only the answer to the state we wait for moves time (interfaces.ANSWER_PREFIX)
            if stamp is None:
                self.rejected.reject(self.get_logger(), 'foreign', 'command',
                                     f'{list(data)} answers no state (not the controller\'s '
                                     f'answer to state {self.outstanding})')
            else:
                self.rejected.reject(self.get_logger(), 'stale', 'command',
                                     f'answers the state stamped {stamp} ns, waiting for '
                                     f'{self.core.t_ns} ns')
            return
        self.received += 1
        if not self.lockstep:
            self.latest = (a, b, c)
            self.fresh = True
            if self._next_tick == math.inf and self.started and not self.finished:
                # first command after state 0: both directions carry data, start the clock
                self._next_tick = time.monotonic() + self.period
                self.first_command_s = time.perf_counter() - self._t_start
                self._t_start = time.perf_counter()
            return
        k = self.outstanding
        if k is None:
            self.ignored += 1
            return
        t_in = time.perf_counter()
        self.latency.append(t_in - self._t_pub)
        if k >= self.n:
            self._finish('ok', 0)
            return
        if self._recorded and k + 1 - self._recorded_min > self.recorder_lag:
            self._held = (a, b, c)            # answered; state k+1 waits for the recorder
            self._held_since = t_in
            self.outstanding = None
            self.recorder_waits += 1
            return
        self._answer((a, b, c), t_in)

    def _answer(self, tau: tuple[float, float, float], t_in: float) -> None:
        """lockstep: step with the answer to the outstanding state, publish the next."""
        c_in = time.thread_time()
        self._step(tau)
        if not self.finished:
            self.outstanding = self.k
        self.busy += time.perf_counter() - t_in
        self.cpu += time.thread_time() - c_in

    def _on_progress(self, name: str, states: int) -> None:
        if name in self._dropped:
            return
        if states != self._recorded.get(name):
            self._progress_at[name] = time.perf_counter()
        self._recorded[name] = states
        self._recorded_min = min(self._recorded.values())
        self._release_held()
        self._end_drain()

    def _end_drain(self) -> None:
        if self._drain_code is not None and (not self._recorded
                                             or self._recorded_min >= self.k + 1):
            self.exit_code = self._drain_code

    def _release_held(self) -> None:
        if self._held is not None and not self.finished and (
                not self._recorded or self.k + 1 - self._recorded_min <= self.recorder_lag):
            tau, self._held = self._held, None
            t_in = time.perf_counter()
            self.recorder_wait_s += t_in - self._held_since
            self._answer(tau, t_in)

    def _check_recorders(self) -> None:
        """While the loop waits for a recorder: forget one whose progress writer is gone, or
        whose progress has not moved for ``RECORDER_STALL_S`` (a killed recorder's writer
        stays known until its DDS lease ends, 10 s): the loop never depends on its
        recorder. Said in the log and on /diagnostics (``recorders_dropped``)."""
        now = time.perf_counter()
        for name in list(self._recorded):
            gone = self.count_publishers(itf.progress_topic(name)) == 0
            stalled = now - self._progress_at.get(name, now) > RECORDER_STALL_S
            if gone or stalled:
                del self._recorded[name]
                self._dropped.append(name)
                why = ('no longer reports on' if gone else
                       f'has not moved for {RECORDER_STALL_S:g} s on')
                self.get_logger().warning(
                    f'{name} {why} {itf.progress_topic(name)}: not waiting for it any more '
                    '(the loop goes on without it)')
        self._recorded_min = min(self._recorded.values(), default=0)
        self._release_held()
        self._end_drain()

    # -- realtime ticks -------------------------------------------------------------------
    def _tick(self, now: float) -> None:
        lateness = now - self._next_tick
        self.lateness_sum += lateness
        if lateness > self.lateness_max:
            self.lateness_max = lateness
        if lateness >= self.period:
            self.missed += 1
        if not self.fresh:
            self.late += 1
            m = minute_of(self.k, self.period, self.n)
            self.late_minutes[m] = self.late_minutes.get(m, 0) + 1
        self.fresh = False
        if self.k >= self.n:
            self._finish('ok', 0)
            return
        self._next_tick += self.period
        self._step(self.latest)

    # -- parameters ---------------------------------------------------------------------
    def _apply(self, new: dict) -> None:
        vals = {**self.params.values, **new}
        core = build_plant(vals['machine'], vals['soil'], vals['planner'], vals['plant'])
        old = self.core
        core.resume(old)
        self.core = core
        if 'plant' in new:
            self._noise = noise_stream(vals['plant'], self.n + 1)
            self._publish_config(vals['plant'])

    def _publish_config(self, plant) -> None:
        """plant/config: the plant section as a parameter file."""
        from std_msgs.msg import String
        from excavator_control.messages.config_topics import plant_yaml
        self.config_pub.publish(String(data=plant_yaml(plant)))

    # -- start-up sync, watchdog, diagnostics -------------------------------------------------
    def _check_sync(self, now: float) -> None:
        """State 0 waits until both directions of the loop (and the recorder) are connected."""
        subs = self.get_subscriptions_info_by_topic(itf.JOINT_STATES)
        missing = [n for n in self.wait_for if n not in {i.node_name for i in subs}]
        pubs = self.get_publishers_info_by_topic(itf.COMMANDS)
        # a matched writer alone is not enough: a volatile reader skips what was sent before
        # it matched the writer. So every endpoint we know of must be matched on our side
        # (our writers, our command reader), and the controller only subscribes once it knows
        # our writer (see the controller).
        late = self.unmatched((self.js_pub, self.soil_pub, self.clock_pub))
        cmd_matched = self.cmd_sub.get_publisher_count()
        if cmd_matched < len(pubs):
            late.append(f'{itf.COMMANDS} reader {cmd_matched}/{len(pubs)}')
        for sub in self._progress_subs:             # a recorder's progress writer
            known = self.count_publishers(sub.topic_name)
            if sub.get_publisher_count() < known:
                late.append(f'{sub.topic_name} reader {sub.get_publisher_count()}/{known}')
        if missing:
            self._waiting = f'waiting for {missing} to subscribe to {itf.JOINT_STATES}'
        elif not any(i.node_name in self.wait_for for i in pubs):
            self._waiting = f'waiting for {list(self.wait_for)} to publish {itf.COMMANDS}'
        elif late and not (self._sync_grace is not None and now - self._sync_grace > 2.0):
            if self._sync_grace is None:     # after 2 s: an endpoint with incompatible QoS?
                self._sync_grace = now
            self._waiting = f'waiting for endpoints to match ({", ".join(late)})'
        else:
            if self._sync_since is None:
                self._sync_since = now
            if now - self._sync_since >= self.settle:
                self._start(now)
            return
        self._sync_since = None

    def report(self) -> dict:
        end = self._t_end or time.perf_counter()
        wall = end - self._t_start if self.started else 0.0
        steps = self.k
        out = {'status': self.status, 'mode': self.mode, 'period': self.period,
               'steps': steps, 'n_steps': self.n, 'states': steps + 1 if self.started else 0,
               'sim_time': itf.ns_seconds(self.core.t_ns),
               'wait_s': getattr(self, 'wait_s', None), 'loop_wall_s': wall,
               'steps_per_s': steps / wall if wall > 0 else 0.0,
               'rtf': itf.ns_seconds(self.core.t_ns) / wall if wall > 0 else 0.0,
               'commands': self.received, 'rejected': dict(self.rejected),
               'rejected_total': self.rejected.total, 'ignored': self.ignored,
               'hold_commands': self.hold_commands,
               'republished': self.republished,
               'first_command_s': getattr(self, 'first_command_s', None),
               'late': self.late, 'missed': self.missed,
               'recorder_waits': self.recorder_waits, 'recorder_wait_s': self.recorder_wait_s,
               'callback_wall_us': 1e6 * self.busy / max(1, steps),
               'callback_cpu_us': 1e6 * self.cpu / max(1, steps)}
        if self.lockstep:
            lat = sorted(self.latency)
            if lat:
                out['answer_latency_median_ms'] = 1e3 * lat[len(lat) // 2]
                out['answer_latency_p99_ms'] = 1e3 * lat[min(len(lat) - 1, int(0.99 * len(lat)))]
                out['answer_latency_max_ms'] = 1e3 * lat[-1]
            out['on_time'] = 1.0
        else:
            ticks = steps + (1 if self.finished else 0)
            out['on_time'] = 1.0 - self.late / ticks if ticks else 0.0
            out['on_time_per_minute'] = per_minute(self.late_minutes, ticks, self.period, self.n)
            out['tick_lateness_mean_ms'] = 1e3 * self.lateness_sum / ticks if ticks else 0.0
            out['tick_lateness_max_ms'] = 1e3 * self.lateness_max
        return out

    def poll(self, now: float) -> float:
        if not self.started:
            if now >= self._next_check:
                self._next_check = now + 0.01
                self._check_sync(now)
            wake = self._next_check
        elif not self.lockstep and not self.finished:
            if self._next_tick == math.inf and \
                    time.perf_counter() - self._t_pub > self.republish > 0.0:
                self.republished += 1               # no command yet: state 0 again
                self.get_logger().warning(
                    f'no command {time.perf_counter() - self._t_pub:.1f} s after state 0: '
                    'publishing it again')
                self._publish_state()
            while now >= self._next_tick and not self.finished:
                self._tick(now)
                now = time.monotonic()
            wake = self._next_tick
            if wake - now < min(SPIN_AHEAD, 0.25 * self.period):   # the last stretch: poll
                return 0.0
        else:
            wake = now + 0.5
            if (self._held is not None and time.perf_counter() - self._held_since > 1.0
                    or self._drain_code is not None):
                self._check_recorders()
            if self.outstanding is not None and \
                    time.perf_counter() - self._t_pub > self.republish > 0.0:
                # lost state or command (should not happen with reliable QoS once connected):
                # the controller answers each stamp at most once, so sending the same state
                # again is answered only if it never got it; it cannot produce a stale answer
                self.republished += 1
                self.get_logger().warning(
                    f'state {self.outstanding} unanswered for '
                    f'{time.perf_counter() - self._t_pub:.1f} s: publishing it again')
                self._publish_state()
        if self.diag.due(now):
            self._diagnostics(now)
        return max(0.0, min(wake - now, self.diag.next - now, SIGNAL_LATENCY_S))

    def _diagnostics(self, now: float) -> None:
        w = self.stats.window(time.perf_counter())
        values = {'state': self._waiting or self.status, 'mode': self.mode, 'step': self.k,
                  'sim_time_s': itf.ns_seconds(self.core.t_ns), 'rate_hz': w['rate'],
                  'period_mean_ms': w['mean_ms'], 'period_jitter_std_ms': w['std_ms'],
                  'period_max_ms': w['max_ms'], 'late_commands': self.late,
                  'missed_steps': self.missed, 'rejected_total': self.rejected.total,
                  'rejected_lengths': self.rejected.get('lengths', 0),
                  'rejected_non_finite': self.rejected.get('non_finite', 0),
                  'rejected_malformed': self.rejected.get('malformed', 0),
                  'rejected_foreign': self.rejected.get('foreign', 0),
                  'rejected_stale': self.rejected.get('stale', 0),
                  'command_publishers': self.count_publishers(itf.COMMANDS),
                  'ignored_commands': self.ignored, 'hold_commands': self.hold_commands,
                  'recorder_waits': self.recorder_waits,
                  'recorders_dropped': ' '.join(self._dropped),
                  'waiting_for_recorder': self._held is not None}
        level = 1 if (self.late or self.missed or self.rejected.total) else 0
        message = self._waiting or f'{self.status}: step {self.k}/{self.n}'
        if self._held is not None:        # a slow recorder: not an error, but say so
            behind = sorted(n for n, v in self._recorded.items()
                            if self.k + 1 - v > self.recorder_lag)
            message += (f'; waiting for {behind} to record (more than '
                        f'{self.recorder_lag} states behind)')
        self.diag.publish(now, message, values, level)

    def interrupted(self) -> int:
        return 0 if self.finished else 130

    def finish(self) -> None:
        if not self.finished:
            self.status = 'interrupted' if self.started else 'not started'
            print('plant: done ' + json.dumps(self.report()), flush=True)


def main(argv: list[str] | None = None) -> int:
    # SIGINT/SIGTERM between two callbacks only: a state goes out on joint_states, clock
    # and plant/soil_force or not at all
    return run_node(PlantNode, 'plant', argv)


if __name__ == '__main__':
    sys.exit(main())
