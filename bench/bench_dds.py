"""DDS benchmarks of the closed loop: round trip, lockstep rate, whole run, realtime timing.

    .venv/bin/python bench/bench_dds.py [--repeat 3] [--no-write] [--lockstep] [--codec]

All in one run, on this machine, every process on loopback
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless set) in a ROS_DOMAIN_ID of its own:

1. bare DDS round trip of a JointState between two rclpy processes (EventsExecutor,
   raw CDR echoed back): median and p99 over 5000 round trips; the same with message
   objects (rclpy serialising and deserialising); the lockstep rate of 2. against both;
2. lockstep steps/s of planner + controller + plant (+ recorder if installed), paper_smc
   7 s at 1 ms, from the plant's own count (start-up excluded); median of ``--repeat``;
3. the whole ``excavator run --preset paper_smc --set loop.duration=6.0`` (the 6 s dig,
   recorded; process start to exit, start-up and shutdown included) as a real-time factor
   6 s / wall time; median of ``--repeat``;
4. realtime mode: fraction of steps whose command arrived in time at 500 Hz and 1 kHz
   (5 s each, recorded), and the same with ``--rt-priority 10`` (SCHED_FIFO) if allowed.
5. the floor of recording: a bare rclpy reader (raw, EventsExecutor, the recorder's QoS,
   a callback that only counts) of the six per-step messages (state, answer, reference,
   sliding surface, gains, soil force) published by another process at 80 % of the object
   round trips per second: its CPU per step, all threads (``--floor RATE``: only this).

``--lockstep`` runs only 2.; ``--codec`` only times the controller's per-step codec work (decode a
state, encode reference, sliding, gains and the answer) with ``messages.codec`` and with
rosbags' serialize_cdr/deserialize_cdr alone, the recorder's check of a message and the
``mcap`` writer's ``add_message``, in process (CPU time).

Targets: >= 2000 steps/s lockstep; whole run >= 1.5x real time; realtime >= 99.5 % on time
at 500 Hz and >= 98 % at 1 kHz. Prints every figure with the machine and the command and
rewrites the section ``bench_dds`` of docs/BENCHMARKS.md.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from sections import read_section, write_section  # noqa: E402
MARK = 'bench_dds'
N_RT = 5000


# -- 1. round trip -----------------------------------------------------------------------------
def pingpong(role: str, n: int, raw: bool = True) -> int:
    from excavator_control.nodes.common import setup_environment
    setup_environment()
    import rclpy
    from rclpy.experimental import EventsExecutor
    from sensor_msgs.msg import JointState
    from excavator_control.messages.codec import encoder
    from excavator_control.nodes.common import STREAM_QOS
    rclpy.init()
    node = rclpy.create_node(f'bench_{role}')
    ex = EventsExecutor()
    if role == 'echo':
        pub = node.create_publisher(JointState, '/bench/pong', STREAM_QOS)
        node.create_subscription(JointState, '/bench/ping', pub.publish, STREAM_QOS, raw=raw)
        ex.add_node(node)
        try:
            while rclpy.ok():
                ex.spin_once(timeout_sec=0.1)
        except Exception:  # noqa: BLE001 - SIGINT/SIGTERM end the echo
            pass
        return 0
    enc = encoder('joint_state', ('boom_joint', 'stick_joint', 'bucket_joint'), (3, 3, 3))
    pub = node.create_publisher(JointState, '/bench/ping', STREAM_QOS)
    rtt: list[float] = []
    state = {'k': 0, 't0': 0.0}

    def send() -> None:
        k = state['k']
        if raw:
            data = enc.encode(k * 1_000_000, (0.1, -0.6, -1.2), (0.0, 0.0, 0.0),
                              (0.0, 0.0, 0.0))
        else:                             # a message object, as rclpy users write it
            data = JointState(name=['boom_joint', 'stick_joint', 'bucket_joint'],
                              position=[0.1, -0.6, -1.2], velocity=[0.0] * 3,
                              effort=[0.0] * 3)
            data.header.stamp.sec, data.header.stamp.nanosec = divmod(k * 1_000_000, 10**9)
        state['t0'] = time.perf_counter()
        pub.publish(data)

    def on_pong(_data: bytes) -> None:
        rtt.append(time.perf_counter() - state['t0'])
        state['k'] += 1
        if state['k'] < n + 200:
            send()
    node.create_subscription(JointState, '/bench/pong', on_pong, STREAM_QOS, raw=raw)
    ex.add_node(node)
    t_end = time.monotonic() + 30
    while not (pub.get_subscription_count() and node.count_publishers('/bench/pong')):
        ex.spin_once(timeout_sec=0.05)
        if time.monotonic() > t_end:
            print(json.dumps({'error': 'echo not found'}))
            return 1
    time.sleep(0.5)
    send()
    t0 = time.perf_counter()
    while state['k'] < n + 200 and time.monotonic() < t_end + 60:
        ex.spin_once(timeout_sec=0.5)
    wall = time.perf_counter() - t0
    x = sorted(rtt[200:])                      # after 200 warm-up round trips
    print(json.dumps({'n': len(x), 'median_us': 1e6 * x[len(x) // 2],
                      'p99_us': 1e6 * x[int(0.99 * len(x))], 'max_us': 1e6 * x[-1],
                      'rate': len(rtt) / wall}))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def two_processes(env: dict[str, str], background: list[str], foreground: list[str]) -> dict:
    """This script with ``background`` arguments in one process and ``foreground`` in another;
    the last line the foreground printed (JSON). The background is stopped at the end."""
    me = [sys.executable, str(Path(__file__).resolve())]
    bg = subprocess.Popen(me + background, env=env, start_new_session=True,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        out = subprocess.run(me + foreground, env=env, text=True, capture_output=True,
                             timeout=120, start_new_session=True)
        return json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        import signal
        for sig in (signal.SIGINT, signal.SIGKILL):
            try:
                os.killpg(bg.pid, sig)
                bg.wait(3)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass


def round_trip(env: dict[str, str], raw: bool = True) -> dict:
    kind = [] if raw else ['--objects']
    return two_processes(env, ['--pingpong', 'echo', '0', *kind],
                         ['--pingpong', 'ping', str(N_RT), *kind])


# -- the floor of recording ------------------------------------------------------------------
#: the loop's per-step messages (name, encoder kind, sizes): the state, the answer, the
#: reference, sliding surface and gains (JointState of 3 joints) and the soil force
SINK_TOPICS = (('state', 'joint_state', (3, 3, 3)), ('command', 'answer', (3,)),
               ('reference', 'joint_state', (3, 3, 3)), ('sliding', 'joint_state', (3, 3, 3)),
               ('gains', 'joint_state', (3, 0, 3)), ('soil', 'vector3_stamped', (3,)))
SINK_WARM = 500


def sink(role: str, steps: int, rate: float) -> int:
    """``source``: publishes the six per-step messages of :data:`SINK_TOPICS` at ``rate``
    steps/s; ``sink``: a bare rclpy reader of them (raw CDR, EventsExecutor, the recorder's
    QoS, a callback that only counts), printing its process's CPU per step (all threads) over
    ``steps`` steps after :data:`SINK_WARM`."""
    from excavator_control.nodes.common import RECORDER_QOS, STREAM_QOS, setup_environment
    setup_environment()
    import rclpy
    from rclpy.experimental import EventsExecutor
    from geometry_msgs.msg import Vector3Stamped
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from excavator_control.messages.codec import encoder
    cls = {'joint_state': JointState, 'answer': Float64MultiArray,
           'vector3_stamped': Vector3Stamped}
    rclpy.init()
    node = rclpy.create_node(f'bench_{role}')
    ex = EventsExecutor()
    ex.add_node(node)
    total = 6 * (steps + SINK_WARM)
    t_end = time.monotonic() + 60
    if role == 'source':
        names = ('boom_joint', 'stick_joint', 'bucket_joint')
        out = [(node.create_publisher(cls[k], f'/bench/{n}', STREAM_QOS),
                encoder(k, names, z), k == 'joint_state') for n, k, z in SINK_TOPICS]
        while not all(p.get_subscription_count() for p, _, _ in out):
            ex.spin_once(timeout_sec=0.05)
        time.sleep(0.5)
        x = (0.1, -0.6, -1.2)
        t0 = time.perf_counter()
        for k in range(steps + SINK_WARM):
            for pub, enc, js in out:
                pub.publish(enc.encode(k * 1_000_000, x, x, x) if js else
                            enc.encode(k * 1_000_000, x))
            ahead = t0 + (k + 1) / rate - time.perf_counter()
            if ahead > 0:                 # sleeping, as the loop's nodes wait: no core spun
                time.sleep(ahead)
        time.sleep(2.0)
        return 0
    got = {'n': 0, 'cpu0': 0.0, 't0': 0.0}

    def on_message(_data: bytes) -> None:
        got['n'] += 1
        if got['n'] == 6 * SINK_WARM:
            got['cpu0'], got['t0'] = time.process_time(), time.perf_counter()
    for n, k, _ in SINK_TOPICS:
        node.create_subscription(cls[k], f'/bench/{n}', on_message, RECORDER_QOS, raw=True)
    while got['n'] < total and time.monotonic() < t_end:
        ex.spin_once(timeout_sec=0.5)
    cpu, wall = time.process_time() - got['cpu0'], time.perf_counter() - got['t0']
    print(json.dumps({'received': got['n'], 'expected': total,
                      'cpu_per_step_us': 1e6 * cpu / steps, 'rate': steps / wall}))
    return 0


def recording_floor(env: dict[str, str], rate: float, steps: int = 10000) -> dict:
    """:func:`sink` fed by its source at ``rate`` steps/s, in two processes."""
    args = [str(steps), str(rate)]
    return two_processes(env, ['--sink-role', 'source', *args], ['--sink-role', 'sink', *args])


def codec_step(n: int = 20000) -> None:
    """The controller's codec work per lockstep step: the codec's, and rosbags' alone."""
    from excavator_control.core.interfaces import answer_label
    from excavator_control.messages import checker, rosmsg
    from excavator_control.messages import codec as c
    j, v = ('boom_joint', 'stick_joint', 'bucket_joint'), (0.1, -0.6, -1.2)
    js, gn, ans = (c.encoder('joint_state', j), c.encoder('joint_state', j, (3, 0, 3)),
                   c.encoder('answer'))
    dec, state = c.JointStateDecoder(), js.encode(5_000_000, v, v, v)
    types = ('sensor_msgs/msg/JointState', 'std_msgs/msg/Float64MultiArray')

    def with_codec(k: int) -> None:
        dec.decode(state)
        js.encode(k, v, v, v), js.encode(k, v, v, v), gn.encode(k, v, v), ans.encode(k, v)

    def with_rosbags(k: int) -> None:
        rosmsg.STORE.deserialize_cdr(state, types[0])
        for msg, t in ((rosmsg.joint_state(k, j, v, v, v), 0),
                       (rosmsg.joint_state(k, j, v, v, v), 0),
                       (rosmsg.joint_state(k, j, v, None, v), 0),
                       (rosmsg.float64_array(v, answer_label(k)), 1)):
            rosmsg.STORE.serialize_cdr(msg, types[t])
    for name, f in (('messages.codec', with_codec), ('rosbags alone', with_rosbags)):
        best = math.inf
        for _ in range(5):
            t0 = time.process_time()
            for k in range(n):
                f(k)
            best = min(best, time.process_time() - t0)
        print(f'controller codec per step, {name}: {1e6 * best / n:.1f} us CPU', flush=True)
    check = checker.Checker(types[0])                 # the recorder's check of each message
    for name, f in (('layout seen', check.check), ('walked', check._walk)):
        t0 = time.process_time()
        for _ in range(n):
            f(state)
        print(f'recorder check of a JointState, {name}: '
              f'{1e6 * (time.process_time() - t0) / n:.1f} us CPU', flush=True)
    import io
    from mcap.writer import Writer
    w = Writer(io.BytesIO())                          # the recorder's MCAP writer, in memory
    w.start(profile='ros2', library='bench')
    cid = w.register_channel('/joint_states', 'cdr', w.register_schema(types[0], 'ros2msg', b''))
    t0 = time.process_time()
    for k in range(n):
        w.add_message(cid, k, state, k)
    print(f'mcap writer, add_message of a JointState: '
          f'{1e6 * (time.process_time() - t0) / n:.1f} us CPU', flush=True)


# -- 2.-4. loops ---------------------------------------------------------------------------------
def loop_run(preset: str, overrides: dict, record: bool, rt_priority: int = 0) -> dict:
    from excavator_control.tools.launcher import run_loop
    from excavator_control.core.params import load_preset
    cfg = load_preset(preset, overrides)
    with tempfile.TemporaryDirectory(prefix='bench_dds_') as tmp:
        s = run_loop(cfg, Path(tmp) / 'run', record=record, progress=False,
                     rt_priority=rt_priority, print_fn=lambda m: None)
    if s['status'] != 'ok':
        raise RuntimeError(f'{preset} {overrides}: {s.get("error")}')
    return s


def whole_run(env: dict[str, str], record: bool = True) -> tuple[float, dict[str, float]]:
    """Wall time of the whole command, and where it went (from its summary.json): the loop,
    the plant's wait for the others, the stop, the metrics, and the rest (interpreter,
    imports, forks, building the nodes, exit)."""
    with tempfile.TemporaryDirectory(prefix='bench_dds_') as tmp:
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, '-m', 'excavator_control.tools.cli', 'run', '--preset',
                            'paper_smc', '--set', 'loop.duration=6.0', '--no-progress',
                            '--out', str(Path(tmp) / 'run')] + ([] if record else
                                                                ['--no-record']),
                           env=env, capture_output=True, text=True, timeout=300,
                           start_new_session=True)
        wall = time.perf_counter() - t0
        if r.returncode:
            raise RuntimeError(f'excavator run failed:\n{r.stdout}\n{r.stderr}')
        t = json.loads((Path(tmp) / 'run' / 'summary.json').read_text())['timing']
    parts = {'loop': t['loop_wall_s'], 'connect': t['startup_s'], 'stop': t['stop_s'],
             'metrics': t.get('metrics_s') or 0.0}
    parts['rest'] = wall - sum(parts.values())
    return wall, parts


def parts_text(parts: list[dict[str, float]]) -> str:
    """Medians of :func:`whole_run`'s breakdown."""
    return ', '.join(f'{k} {statistics.median(p[k] for p in parts):.2f}' for k in parts[0])


def calibration() -> float:
    """Seconds for a plain Python loop of 3e6 additions (machine speed at the time)."""
    t0 = time.perf_counter()
    acc = 0
    for i in range(3_000_000):
        acc += i
    return time.perf_counter() - t0


def machine() -> str:
    cpu = platform.processor() or ''
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                cpu = line.split(':', 1)[1].strip()
                break
    except OSError:
        pass
    load = ', '.join(f'{x:.2f}' for x in os.getloadavg())
    return (f'{os.cpu_count()} CPUs ({cpu}), Python {platform.python_version()}, '
            f'{platform.system()} {platform.release()}; load average at start {load}; '
            f'Python loop of 3e6 additions {calibration():.2f} s')


HISTORY = '- run '


def write_benchmarks(text: str, summary: str) -> Path:
    """Rewrite our section; keep the summary lines of the last runs (the machine is shared
    and its speed varies, so one run alone says little)."""
    history = [ln for ln in read_section(MARK).splitlines() if ln.startswith(HISTORY)]
    history = (history + [f'{HISTORY}{summary}'])[-6:]
    return write_section(MARK, text.rstrip() + '\n\nLast runs (oldest first; each: lockstep '
                         'with recorder, whole run, realtime 500 Hz / 1 kHz, then the same '
                         'with SCHED_FIFO):\n\n' + '\n'.join(history))


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeat', type=int, default=3)
    ap.add_argument('--no-write', action='store_true', help='do not touch docs/BENCHMARKS.md')
    ap.add_argument('--pingpong', nargs=2, metavar=('ROLE', 'N'), help=argparse.SUPPRESS)
    ap.add_argument('--objects', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--codec', action='store_true', help='only the codec per step, in process')
    ap.add_argument('--sink-role', nargs=3, metavar=('ROLE', 'STEPS', 'RATE'),
                    help=argparse.SUPPRESS)
    ap.add_argument('--floor', type=float, default=0.0, metavar='RATE',
                    help='only the floor of recording: a bare rclpy reader of the six '
                    'per-step messages at RATE steps/s, printed; docs untouched')
    ap.add_argument('--lockstep', action='store_true',
                    help='quick: only 2. (lockstep steps/s), printed; docs untouched')
    args = ap.parse_args(argv)
    if args.pingpong:
        return pingpong(args.pingpong[0], int(args.pingpong[1]), raw=not args.objects)
    if args.sink_role:
        return sink(args.sink_role[0], int(args.sink_role[1]), float(args.sink_role[2]))
    from excavator_control.nodes.rosenv import ros_env
    from excavator_control.tools.launcher import recorder_available
    env = ros_env()                      # LOCALHOST, own ROS_DOMAIN_ID, discovery profile
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID')})
    if 'FASTRTPS_DEFAULT_PROFILES_FILE' in env:
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = env['FASTRTPS_DEFAULT_PROFILES_FILE']
    rec = recorder_available()
    info = machine()
    cmd = f'{Path(sys.executable).name} bench/bench_dds.py --repeat {args.repeat}'
    print(f'{info}\ncommand: {cmd}\nROS_DOMAIN_ID {env["ROS_DOMAIN_ID"]}, '
          f'recorder {"on" if rec else "not installed"}', flush=True)

    if args.codec:
        codec_step()
        return 0
    if args.floor:
        f = recording_floor(env, args.floor)
        print(f'5. floor of recording at {args.floor:.0f} steps/s: a bare reader of the six '
              f'per-step messages uses {f["cpu_per_step_us"]:.0f} us of CPU per step '
              f'({f["received"]} of {f["expected"]} messages, {f["rate"]:.0f} steps/s)')
        return 0
    if args.lockstep:
        for record in ([True, False] if rec else [False]):
            rates = [loop_run('paper_smc', {}, record=record)['timing']['steps_per_s']
                     for _ in range(args.repeat)]
            each = ', '.join(f'{r:.0f}' for r in rates)
            print(f'2. lockstep{"" if record else " without recorder"}: median '
                  f'{statistics.median(rates):.0f} steps/s ({each})', flush=True)
        return 0
    rt = round_trip(env)
    print(f'1. JointState round trip: median {rt["median_us"]:.0f} us, p99 {rt["p99_us"]:.0f} us'
          f' ({rt["n"]} round trips, {rt["rate"]:.0f}/s)', flush=True)
    rto = round_trip(env, raw=False)
    print(f'1. the same with message objects: median {rto["median_us"]:.0f} us '
          f'({rto["rate"]:.0f}/s)', flush=True)

    floor_rate = 0.8 * rto['rate']
    floor = recording_floor(env, floor_rate)
    print(f'5. floor of recording at {floor_rate:.0f} steps/s (80 % of the object round '
          f'trips): {floor["cpu_per_step_us"]:.0f} us CPU per step ({floor["received"]} of '
          f'{floor["expected"]} messages)', flush=True)

    lock = []
    for _ in range(args.repeat):
        s = loop_run('paper_smc', {}, record=rec)
        lock.append(s['timing']['steps_per_s'])
        print(f'2. lockstep: {lock[-1]:.0f} steps/s', flush=True)
    lock_nr = []
    if rec:
        for _ in range(args.repeat):
            s = loop_run('paper_smc', {}, record=False)
            lock_nr.append(s['timing']['steps_per_s'])
            print(f'2. lockstep without recorder: {lock_nr[-1]:.0f} steps/s', flush=True)

    walls, parts = [], []
    for _ in range(args.repeat):
        w, pt = whole_run(env, record=rec)
        walls.append(w)
        parts.append(pt)
        print(f'3. excavator run (6 s{", recorded" if rec else ""}): {w:.2f} s wall, '
              f'real-time factor {6.0 / w:.2f} ({parts_text([pt])} s)', flush=True)
    walls_nr, parts_nr = [], []
    if rec:
        for _ in range(args.repeat):
            w, pt = whole_run(env, record=False)
            walls_nr.append(w)
            parts_nr.append(pt)
            print(f'3. excavator run (6 s, --no-record): {w:.2f} s wall, real-time '
                  f'factor {6.0 / w:.2f} ({parts_text([pt])} s)', flush=True)

    rt_rows = []
    for prio in (0, 10):
        for period in (0.002, 0.001):
            s = loop_run('paper_smc', {'loop.mode': 'realtime', 'loop.period': period,
                                       'loop.duration': 5.0}, record=rec, rt_priority=prio)
            p = s['plant']
            rt_rows.append((period, prio, p))
            print(f'4. realtime {1 / period:.0f} Hz{" SCHED_FIFO" if prio else ""}: '
                  f'{p["on_time"]:.2%} on time ({p["late"]} late, {p["missed"]} missed of '
                  f'{p["steps"]}), tick lateness mean {p["tick_lateness_mean_ms"]:.3f} ms, '
                  f'max {p["tick_lateness_max_ms"]:.2f} ms', flush=True)

    med = statistics.median
    lock_m, wall_m = med(lock), med(walls)
    rtf = 6.0 / wall_m
    on500 = next(p['on_time'] for per, pr, p in rt_rows if per == 0.002 and pr == 0)
    on1k = next(p['on_time'] for per, pr, p in rt_rows if per == 0.001 and pr == 0)

    def ok(flag: bool) -> str:
        return 'met' if flag else '**not met**'
    lines = [
        '## DDS loop (`bench/bench_dds.py`)',
        '',
        f'`{cmd}` — planner, controller, plant as separate rclpy processes (EventsExecutor, '
        'per-step messages as CDR bytes), recorder '
        f'{"included" if rec else "not installed"}; loopback DDS (Fast DDS), '
        f'median of {args.repeat} where repeated.',
        '',
        '| figure | measured | target |',
        '|---|---:|---|',
        f'| JointState round trip, 2 processes (median / p99) | {rt["median_us"]:.0f} / '
        f'{rt["p99_us"]:.0f} us | |',
        f'| the same, `sensor_msgs/JointState` objects (rclpy serialises) | '
        f'{rto["median_us"]:.0f} us | |',
        f'| lockstep, paper_smc 7 s at 1 ms{", with recorder" if rec else ""} | '
        f'{lock_m:.0f} steps/s ({", ".join(f"{x:.0f}" for x in lock)}) | >= 2000: '
        f'{ok(lock_m >= 2000)} |',
        f'| lockstep{", recorded," if rec else ""} against the round trips per second | '
        f'{lock_m / rt["rate"]:.0%} of {rt["rate"]:.0f} (CDR bytes), '
        f'{lock_m / rto["rate"]:.0%} of {rto["rate"]:.0f} (objects) | >= 80 %: '
        f'{ok(lock_m >= 0.8 * rt["rate"])} (bytes), {ok(lock_m >= 0.8 * rto["rate"])} '
        '(objects) |',
    ]
    lines.append(f'| the floor of recording at {floor_rate:.0f} steps/s (80 % of the object '
                 'round trips): a bare rclpy reader of the six per-step messages (raw, '
                 'EventsExecutor, a callback that counts), its CPU per step, all threads | '
                 f'{floor["cpu_per_step_us"]:.0f} us (of the {2e6 / floor_rate:.0f} us per '
                 'step two cores give at that rate) | |')
    if lock_nr:
        lines.append(f'| lockstep, without recorder | {med(lock_nr):.0f} steps/s '
                     f'({", ".join(f"{x:.0f}" for x in lock_nr)}) | |')
    lines += [
        f'| `excavator run --preset paper_smc --set loop.duration=6.0` (process start to '
        f'exit{", recorded" if rec else ""}) | {wall_m:.2f} s wall = {rtf:.2f}x real time '
        f'({", ".join(f"{w:.2f}" for w in walls)} s; medians: {parts_text(parts)} s) | '
        f'>= 1.5x: {ok(rtf >= 1.5)} |',
    ]
    if walls_nr:
        w = med(walls_nr)
        lines.append(f'| the same with `--no-record` | {w:.2f} s wall = {6.0 / w:.2f}x real time '
                     f'({", ".join(f"{x:.2f}" for x in walls_nr)} s; medians: '
                     f'{parts_text(parts_nr)} s) | |')
    for per, prio, p in rt_rows:
        target = (0.995 if per == 0.002 else 0.98) if not prio else None
        tgt = (f'>= {target:.1%}: {ok(p["on_time"] >= target)}' if target is not None
               else '(`--rt-priority 10`)')
        lines.append(f'| realtime {1 / per:.0f} Hz{", SCHED_FIFO 10" if prio else ""}, 5 s: '
                     f'on time | {p["on_time"]:.2%} ({p["late"]} late, {p["missed"]} missed; '
                     f'tick lateness max {p["tick_lateness_max_ms"]:.2f} ms) | {tgt} |')
    lines += ['', f'{info}; {time.strftime("%Y-%m-%d")}.',
              '"On time": the command answering state k arrived before the tick of state '
              'k+1. The machine is shared: figures vary with its load (see the load average).']
    text = '\n'.join(lines)
    fifo = [p['on_time'] for per, pr, p in rt_rows if pr]
    short = (f'{time.strftime("%Y-%m-%d %H:%M")}: {lock_m:.0f} steps/s, {rtf:.2f}x, '
             f'{on500:.2%} / {on1k:.2%}, FIFO {" / ".join(f"{x:.2%}" for x in fifo)} '
             f'(load {os.getloadavg()[0]:.2f}, RTT median {rt["median_us"]:.0f} us)')
    print('\n' + text)
    if not args.no_write:
        print(f'\nwritten to {write_benchmarks(text, short)}')
    print(f'\nsummary: lockstep {lock_m:.0f} steps/s, whole run {rtf:.2f}x real time, '
          f'realtime on time {on500:.2%} at 500 Hz, {on1k:.2%} at 1 kHz')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
