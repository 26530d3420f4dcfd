"""``excavator live``: watch a running loop (or a bag) in Foxglove and in a browser.

``excavator live [--port 8765] [--host 127.0.0.1] [--namespace NS] [--rate-hz 25]`` joins
the loop in ``NS`` on this ROS domain as one more subscriber (best effort, never waited
for) and serves what it sees on a Foxglove WebSocket server (``ws://HOST:PORT``) and a page
for any browser (``http://HOST:PORT+1/``); ``--bag DIR [--rate R]`` plays a recording
through the same servers. ``excavator run --live [PORT]`` starts it beside the loop.

The node takes the newest of the controller's throttled states
(``controller/joint_states_throttle``; ``joint_states`` where no controller publishes it)
``--rate-hz`` times a second (its reader's DDS cache keeps it; nothing runs per message)
and hands one frame to :class:`live_feed.Feed`, with the reference of the latched plan and
the soil force of the simulated plant's model at the state's stamp. What it reads and why:
docs/LIVE.md.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from ..core import interfaces as itf
from .rosenv import ensure_ros_env

ensure_ros_env(os.environ)     # as every node: DDS on this host unless the caller chose

DEFAULT_PORT = 8765
DEFAULT_HOST = '127.0.0.1'
#: frames a second: smooth on a screen, and each frame's work (about ten messages to the
#: viewers) is taken from the loop's cores (docs/BENCHMARKS.md, bench_live)
DEFAULT_RATE_HZ = 25.0
#: the states' reader keeps the newest state only (the one a frame shows)
READER_DEPTH = 1
#: readers taken as CDR bytes (the package's decoders: no Python message per sample)
RAW = frozenset({'js', 'direct', 'plan'})
#: joint_states is read itself after this long with no controller's throttled states [s]
DIRECT_AFTER_S = 2.0
#: the view's niceness where the idle policy is refused (its DDS and server threads too)
NICE = 19


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ('Watch a running loop (or a bag) live: a Foxglove WebSocket server on '
                     'HOST:PORT and a page for any browser on http://HOST:PORT+1/, both on '
                     f'{DEFAULT_HOST} (this host only) unless --host says otherwise.')
    p.add_argument('--port', type=int, default=DEFAULT_PORT,
                   help=f'Foxglove WebSocket port (default {DEFAULT_PORT}); the browser page '
                   'is served on PORT+1')
    p.add_argument('--host', default=DEFAULT_HOST,
                   help=f'address to bind both servers to (default {DEFAULT_HOST}: this host '
                   'only; 0.0.0.0 serves every network the host is on)')
    p.add_argument('--namespace', default='', metavar='NS',
                   help="the loop's ROS namespace (default: none)")
    p.add_argument('--rate-hz', type=float, default=DEFAULT_RATE_HZ,
                   help=f'frames per second sent to the viewers (default {DEFAULT_RATE_HZ:g}; '
                   'each frame costs the loop a little CPU, docs/LIVE.md)')
    p.add_argument('--bag', type=Path, default=None, metavar='DIR',
                   help='play this bag (ours, or one of `ros2 bag record`; mcap or sqlite3) '
                   'instead of joining a loop')
    p.add_argument('--rate', type=float, default=1.0,
                   help='--bag: playback speed, 1 = real time (default), 2 = twice as fast')
    p.add_argument('--exit-at-end', action='store_true',
                   help='--bag: exit when the bag has been played (default: keep serving '
                   'the last frame until Ctrl-C)')


def _check(args: argparse.Namespace) -> None:
    if not 0 <= args.port <= 65534:
        raise ValueError(f'--port {args.port}: must be 0..65534 (the page uses PORT+1)')
    if not (math.isfinite(args.rate_hz) and 0.5 <= args.rate_hz <= 500.0):
        raise ValueError(f'--rate-hz {args.rate_hz}: must be 0.5..500')
    if not (math.isfinite(args.rate) and 0.01 <= args.rate <= 1000.0):
        raise ValueError(f'--rate {args.rate}: must be 0.01..1000')
    itf.normalize_namespace(args.namespace)


def idle() -> str:
    """The loop first: this process runs only on CPU time no one else wants (Linux
    SCHED_IDLE; else niceness :data:`NICE`); the policy it got."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return 'SCHED_IDLE'
    except (AttributeError, OSError):
        try:
            os.nice(NICE)
            return f'nice {NICE}'
        except OSError:
            return 'normal'


def start_outputs(host: str, port: int, print_fn: Any = print) -> tuple[Any, Any]:
    """The Foxglove server on ``port`` and the page on ``port + 1``; prints both addresses."""
    from .live_out import FoxgloveOut
    from .live_page import PageOut
    fox = FoxgloveOut(host, port)
    try:
        page = PageOut(host, fox.port + 1)
    except OSError:
        fox.close()
        raise
    print_fn(f'live: Foxglove WebSocket ws://{host}:{fox.port}  page http://{host}:'
             f'{page.port}/', flush=True)
    return fox, page


# -- joining a loop ----------------------------------------------------------------------------
def _diag_json(msg: Any) -> dict[str, Any]:
    from .live_out import ros_time
    return {'header': {'stamp': ros_time(msg.header.stamp.sec * itf.NS_PER_S
                                         + msg.header.stamp.nanosec), 'frame_id': ''},
            'status': [{'level': int.from_bytes(bytes(s.level), 'little') if isinstance(
                s.level, (bytes, bytearray)) else int(s.level), 'name': s.name,
                'message': s.message, 'hardware_id': s.hardware_id,
                'values': [{'key': kv.key, 'value': kv.value} for kv in s.values]}
                for s in msg.status]}


def make_node(args: argparse.Namespace, fox: Any, page: Any) -> Any:
    """The live node (rclpy initialised by :func:`common.run_node`)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from lifecycle_msgs.msg import TransitionEvent
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from excavator_plant.plant import plant_soil

    from ..core.trajectory import TrajectorySampler
    from ..messages.codec import JointStateDecoder, decode_trajectory
    from ..messages.config_topics import config_from_texts
    from .common import (DIAG_QOS, LATCHED_QOS, Counter, LoopNode, best_effort_qos,
                         reliable_qos)
    from .live_feed import Feed

    class LiveNode(LoopNode):
        def __init__(self) -> None:
            super().__init__('live')
            ns = self.get_namespace()
            # the readers live on a node no executor spins: DDS fills their caches, and only
            # the take in poll() (rate_hz times a second) costs this process anything. One
            # reader at the loop's rate (each one costs the loop: docs/LIVE.md)
            self.tap = rclpy.create_node('live_tap', namespace=ns)
            topics = {
                'js': (JointState, itf.JOINT_STATES_THROTTLE, best_effort_qos(READER_DEPTH)),
                'plan': (JointTrajectory, itf.CONTROLLER_TRAJECTORY, LATCHED_QOS),
                'config': (String, itf.CONTROLLER_CONFIG, LATCHED_QOS),
                'plant_config': (String, itf.PLANT_CONFIG, LATCHED_QOS),
                'diag': (DiagnosticArray, itf.DIAGNOSTICS, DIAG_QOS),    # the last ones too
                'life': (TransitionEvent, 'controller/transition_event', reliable_qos(10))}
            self.subs = {k: self.tap.create_subscription(t, name, lambda m: None, qos)
                         for k, (t, name, qos) in topics.items()}
            self.next_graph, self.unthrottled_since = 0.0, None
            fqn = f'{ns.rstrip("/")}/controller'.lstrip('/')
            self.diag_name = f'{fqn}: loop'
            self.feed = Feed(fox, page)
            self.rejected = Counter()
            self.period = 1.0 / args.rate_hz
            self.next = 0.0
            self.state: tuple | None = None          # (t_ns, names, q, qd, effort)
            self.sampler: TrajectorySampler | None = None
            self.texts: dict[str, str] = {}            # the latched configurations
            self.soil_model: Any = None
            self.shown_ns = -1
            self.mode, self.reason, self.lifecycle = 'WAITING', '', ''
            self.js_dec = JointStateDecoder()
            print(itf.LIVE_READY, flush=True)

        def watch_graph(self, now: float) -> None:
            """Once a second: with a ``joint_states`` publisher but no controller publishing
            its throttled states for :data:`DIRECT_AFTER_S`, read ``joint_states`` itself
            (one more reader at the loop's rate), until a controller does."""
            if now < self.next_graph:
                return
            self.next_graph = now + 1.0
            tap, log = self.tap, self.get_logger()
            throttled = tap.count_publishers(self.subs['js'].topic_name) > 0
            if throttled or not tap.count_publishers(itf.JOINT_STATES):
                self.unthrottled_since = None
            elif self.unthrottled_since is None:
                self.unthrottled_since = now
            direct = self.subs.get('direct')      # joint_states itself
            if direct is None and self.unthrottled_since is not None and (
                    now - self.unthrottled_since >= DIRECT_AFTER_S):
                self.subs['direct'] = tap.create_subscription(
                    JointState, itf.JOINT_STATES, lambda m: None, best_effort_qos(READER_DEPTH))
                log.warning(f'no {itf.JOINT_STATES_THROTTLE} publisher: reading '
                            f'{itf.JOINT_STATES} (a reader at the loop\'s rate)')
            elif direct is not None and throttled:
                tap.destroy_subscription(self.subs.pop('direct'))
                log.info(f'reading {itf.JOINT_STATES_THROTTLE}')

        def take(self, key: str) -> list[Any]:
            sub, out = self.subs[key], []
            raw = key in RAW
            while len(out) < 10_000:
                with sub.handle:
                    got = sub.handle.take_message(sub.msg_type, raw)
                if got is None:
                    break
                out.append(got[0])
            return out

        def poll(self, now: float) -> float:
            if now < self.next:
                return self.next - now
            self.next = max(self.next + self.period, now)
            self.watch_graph(now)
            for key, handler in (('config', self.on_config),
                                 ('plant_config', self.on_plant_config),
                                 ('plan', self.on_plan), ('diag', self.on_diag),
                                 ('life', self.on_life), ('js', self.on_state),
                                 ('direct', self.on_state)):
                if key not in self.subs:
                    continue
                label = 'js' if key == 'direct' else key      # counted as one stream
                for msg in self.take(key):
                    try:
                        handler(msg)
                    except Exception as exc:  # noqa: BLE001 - counted, never used
                        self.rejected.reject(self.get_logger(), label, label, str(exc))
            try:
                self.show(now)
            except Exception as exc:  # noqa: BLE001 - counted; the next frame is tried
                self.rejected.reject(self.get_logger(), 'frame', 'frame', str(exc))
            if fox is not None:
                fox.resend_latched()      # to a client that subscribed since, frames or not
            return max(0.0, self.next - time.monotonic())

        def on_config(self, msg: Any) -> None:
            self.texts[itf.CONTROLLER_CONFIG] = msg.data
            self.configure()

        def on_plant_config(self, msg: Any) -> None:
            self.texts[itf.PLANT_CONFIG] = msg.data
            self.configure()

        def configure(self) -> None:
            """The machine (controller/config) and, with the simulated plant's section
            (plant/config), its soil model: the force the plant applies at a stamp."""
            if itf.CONTROLLER_CONFIG not in self.texts:
                return
            self.soil_model = None
            cfg, given = config_from_texts(self.texts)
            self.feed.set_machine(cfg.machine)
            if 'plant' in given:
                self.soil_model = plant_soil(cfg.machine, cfg.soil, cfg.planner, cfg.plant)

        def on_plan(self, msg: Any) -> None:
            traj = decode_trajectory(msg)
            self.sampler = TrajectorySampler(traj)
            self.feed.set_plan(traj.positions, traj.start_ns)

        def on_diag(self, msg: Any) -> None:
            st = next((s for s in msg.status if s.name == self.diag_name), None)
            if st is None:
                return
            values = {kv.key: kv.value for kv in st.values}
            sup = values.get('supervisor', '').upper()
            if sup:
                self.mode = sup
                self.reason = values.get('reason', '') if sup == 'HOLD' else ''
            self.lifecycle = values.get('lifecycle', self.lifecycle)
            self.feed.diagnostics(_diag_json(msg), msg.header.stamp.sec * itf.NS_PER_S
                                  + msg.header.stamp.nanosec)

        def on_life(self, msg: Any) -> None:
            self.lifecycle = msg.goal_state.label

        def on_state(self, data: bytes) -> None:
            sec, nsec, names, q, qd, effort = self.js_dec.decode(data)
            if len(q) != 3 or len(names) != 3 or not all(map(math.isfinite, q)):
                raise ValueError(f'a state of {len(names)} names and positions {q}: '
                                 'three finite positions of named joints expected')
            self.state = (sec * itf.NS_PER_S + nsec, list(names), q, qd, effort)

        def show(self, now: float) -> None:
            """The newest state, once, with the plan's reference and the soil force at its
            stamp and the torque it reports (its effort)."""
            if self.state is None:
                return
            t_ns, names, q, qd, effort = self.state
            self.feed.status(t_ns, self.mode, self.reason, self.lifecycle)
            if t_ns == self.shown_ns:
                return
            self.shown_ns = t_ns
            ref = self.sampler.sample(t_ns) if self.sampler is not None else None
            soil = (self.soil_model.components(itf.ns_seconds(t_ns))
                    if self.soil_model is not None else None)
            self.feed.frame(now, t_ns, names, q, qd, ref[0] if ref else None,
                            ref[1] if ref else None,
                            effort if len(effort) == len(q) else None, soil)

        def finish(self) -> None:
            print(f'live: done, {self.feed.frames} frames shown, rejected '
                  f'{self.rejected.total} {dict(self.rejected)}, cpu '
                  f'{time.process_time():.2f} s', flush=True)
            self.tap.destroy_node()

    return LiveNode()


# -- playing a bag -----------------------------------------------------------------------------
def play_bag(args: argparse.Namespace, fox: Any, page: Any, clock: Any = time.monotonic,
             sleep: Any = time.sleep, out: Any = sys.stderr) -> int:
    """Play ``args.bag`` at ``args.rate`` through ``fox`` and ``page``; a progress line."""
    import numpy as np

    from ..analysis.reader import load_run
    from .live_feed import Feed
    run = load_run(args.bag, namespace=args.namespace or None)
    if not len(run):
        raise ValueError(f'{args.bag}: no joint states of the loop')
    from ..core.trajectory import TrajectorySampler
    feed = Feed(fox, page, run.cfg.machine)
    plan = run.trajectory.plan if run.trajectory is not None else None
    sampler = TrajectorySampler(plan) if plan is not None else None
    if run.trajectory is not None:
        feed.set_plan(run.trajectory.positions)
    else:
        feed.set_plan(run.q_ref[np.all(np.isfinite(run.q_ref), axis=1)])
    answered = set(run.answered_t_ns.tolist())
    t_ns = run.t_ns
    t0_bag, dur = int(t_ns[0]), (int(t_ns[-1]) - int(t_ns[0])) / itf.NS_PER_S
    tty = hasattr(out, 'isatty') and out.isatty()
    t0, period, last, next_line = clock(), 1.0 / args.rate_hz, -1, 0.0
    while True:
        now = clock()
        k = int(np.searchsorted(t_ns, t0_bag + (now - t0) * args.rate * itf.NS_PER_S,
                                side='right')) - 1
        k = min(max(k, 0), len(t_ns) - 1)
        if k != last and np.all(np.isfinite(run.q[k])):
            last = k
            t = int(t_ns[k])
            hold = bool(answered) and t not in answered
            feed.status(t, 'HOLD' if hold else 'RUN',
                        'the bag holds no answer to this state' if hold else '', '')

            def row(a: Any) -> Any:
                return None if a is None or not np.all(np.isfinite(a[k])) else a[k].tolist()
            # as the live node shows a loop: the plan's reference, the torque the state reports
            ref = (sampler.sample(t)[:2] if sampler is not None
                   else (row(run.q_ref), row(run.qd_ref)))
            feed.frame(now, t, run.joints, run.q[k].tolist(), run.qd[k].tolist(), *ref,
                       row(run.effort), row(run.soil))
        done = k == len(t_ns) - 1
        if done or now >= next_line:
            next_line = now + (0.2 if tty else 2.0)
            pos = (int(t_ns[k]) - t0_bag) / itf.NS_PER_S
            line = (f'live --bag: {pos:.2f}/{dur:.2f} s ({100 * pos / dur if dur else 100:.0f}'
                    f' %) at {args.rate:g}x')
            print(('\r' + line) if tty else line, end='' if tty and not done else '\n',
                  file=out, flush=True)
        if done:
            break
        sleep(period)
    if args.exit_at_end:
        return 0
    print('live --bag: the end of the bag; serving its last frame, Ctrl-C to stop', file=out,
          flush=True)
    try:
        while True:
            sleep(1.0)
            fox.resend_latched(force=False)
    except KeyboardInterrupt:
        return 0


# -- entry points ------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    """``excavator live``."""
    _check(args)
    ros_args = ['--ros-args', '-r', '__node:=live']
    ns = itf.normalize_namespace(args.namespace)
    if ns != '/' and args.bag is None:
        ros_args += ['-r', f'__ns:={ns}']
    return serve(args, ros_args)


def serve(args: argparse.Namespace, ros_args: Sequence[str]) -> int:
    if args.bag is not None:
        fox, page = start_outputs(args.host, args.port)
        try:
            return play_bag(args, fox, page)
        except KeyboardInterrupt:
            return 0
        finally:
            page.close()
            fox.close()
    from .common import run_node
    idle()                    # before any thread starts: its threads inherit it
    fox, page = start_outputs(args.host, args.port)
    try:
        return run_node(lambda: make_node(args, fox, page), 'live', ['live', *ros_args])
    finally:
        page.close()
        fox.close()


def main(argv: list[str] | None = None) -> int:
    """The process ``excavator run --live`` starts: ``[--port P ...] --ros-args ...``."""
    argv = list(sys.argv if argv is None else argv)[1:]
    cut = argv.index('--ros-args') if '--ros-args' in argv else len(argv)
    p = argparse.ArgumentParser(prog='live', description=__doc__.splitlines()[0])
    add_arguments(p)
    args = p.parse_args(argv[:cut])
    try:
        _check(args)
        return serve(args, argv[cut:])
    except (OSError, ValueError) as exc:
        print(f'live: error: {exc}', file=sys.stderr, flush=True)
        return 2


if __name__ == '__main__':
    sys.exit(main())
