"""``excavator run`` and ``excavator demo``: the nodes as separate processes over DDS.

A run writes the parameter files the nodes read (``config.yaml``, ``nodes.yaml``), starts
planner, controller, plant and recorder (:mod:`.processes`), follows the plant until it has
finished and the recorder has every state, stops the nodes, and writes ``summary.json``
(:mod:`.run_report`). Usage: ``excavator run --help``, README.md.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

from ..core.interfaces import (COMPRESSIONS, DEFAULT_COMPRESSION, LIVE_READY, bag_compression,
                               normalize_namespace)
from ..core.params import ParameterError, RunConfig, load_preset, parse_set, yaml_load
from ..nodes.rosenv import ros_env
# fork_safe, bag_states: for the tests, with the rest of what a run is made of
from .processes import (NODE_MODULES, PlantReader, Proc, fork_node, fork_safe,  # noqa: F401
                        prefork, spawn, stop, tail, wait_ready, wait_recorder)
from .run_report import (RUN_EXIT_STATUS, Progress, RecordingScan, bag_states,  # noqa: F401
                         controller_report, exit_status, format_summary, import_analysis,
                         recorder_states, recording_summary, run_metrics)

#: Nodes on the plant's /clock in lockstep (the recorder: in both modes). Not the planner:
#: it has no time-dependent behaviour (the trajectory's stamp is planner.start_time), and
#: on sim time it would wake up for every /clock message for nothing; measured on the
#: 2-CPU test machine, that costs ~20 % of the lockstep rate (1600 -> 1950 steps/s).
SIM_TIME_NODES = ('controller', 'recorder')
#: the live view's start (its imports, servers and readers) before the loop's: not in its time
LIVE_START_S = 30.0


def recorder_available() -> bool:
    import importlib.util
    try:
        return importlib.util.find_spec(NODE_MODULES['recorder']) is not None
    except (ImportError, ValueError):
        return False


def namespace_args(namespace: str = '') -> list[str]:
    """``--ros-args`` that move a node into ``namespace`` ('' or '/': none): ``-r __ns:=/NS``
    and ``-r /clock:=clock``, so that rclpy's sim-time clock follows the loop's own
    ``/NS/clock`` (the plant publishes ``clock``, relative)."""
    ns = normalize_namespace(namespace)
    return [] if ns == '/' else ['-r', f'__ns:={ns}', '-r', '/clock:=clock']


def namespaced_params(text: str, namespace: str) -> str:
    """A ROS 2 parameter file with its node sections renamed to the nodes' full names in
    ``namespace`` (``controller:`` -> ``/NS/controller:``; ``/**`` and ``/**/controller``
    stay, they match in any namespace): rclpy applies a section only to a node its name
    matches."""
    import yaml
    ns = normalize_namespace(namespace)
    if ns == '/':
        return text
    doc = yaml_load(text) or {}
    # '/**' and '/**/<node>' (what excavator params writes) match in every namespace already
    out = {(k if str(k) == '/**' or str(k).startswith('/**/') else
            f'{ns}/{str(k).lstrip("/")}'): v for k, v in doc.items()}
    return (f'# excavator_control: the run\'s parameters for the nodes in {ns} (config.yaml '
            'with the node sections under their full names)\n'
            + yaml.safe_dump(out, sort_keys=False, default_flow_style=None))


def node_command(name: str, cfg: RunConfig, config: Path, extra: Path, out: Path,
                 python: str = sys.executable, storage: str = 'mcap',
                 namespace: str = '', compression: str | None = None) -> list[str]:
    """The command line of one node process (``config``, ``extra``: the parameter files the
    node reads, namespaced when ``namespace`` is given: :func:`namespaced_params`;
    ``compression``: the recorder's, None = its default for ``storage``)."""
    lockstep = cfg.loop.mode == 'lockstep'
    cmd = [python, '-m', NODE_MODULES[name], '--ros-args']
    ns = namespace_args(namespace)
    if name == 'recorder':
        # sim time in both modes: the recorder logs unstamped messages (the commands) at the
        # latest header stamp it has taken, before any at its clock's time: plant time too
        return cmd + ['-r', '__node:=recorder', *ns, '-p', f'output:={out / "bag"}', '-p',
                      f'storage:={storage}', '-p', 'use_sim_time:=true',
                      *(['-p', f'compression:={compression}'] if compression else [])]
    cmd += ['--params-file', str(config), '--params-file', str(extra), '-r', f'__node:={name}',
            *ns]
    if lockstep and name in SIM_TIME_NODES:
        cmd += ['-p', 'use_sim_time:=true']
    return cmd


# -- one run -------------------------------------------------------------------------------------
class RunFailed(RuntimeError):
    pass


def _raise_on_sigterm() -> Any:
    """SIGTERM ends a run like Ctrl-C (the nodes are stopped); returns the old handler."""
    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt
    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:        # not the main thread
        return None


def run_loop(cfg: RunConfig, out: Path, record: bool = True, progress: bool = True,
             timeout: float | None = None, rt_priority: int = 0,
             env: dict[str, str] | None = None, python: str = sys.executable,
             print_fn: Callable[[str], None] = print, storage: str = 'mcap',
             namespace: str = '', live: int | None = None,
             compression: str | None = None) -> dict[str, Any]:
    """Run ``cfg`` as four processes (in ``namespace``, '' = none); returns the summary
    (also written to out/summary.json). ``compression``: of the bag's MCAP chunks (None:
    the default for ``storage``, :func:`~..core.interfaces.bag_compression`)."""
    from ..nodes.ros_params import extra_params_yaml
    ns = normalize_namespace(namespace)
    compression = bag_compression(storage, compression)
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    logs = out / 'logs'
    logs.mkdir(exist_ok=True)
    if record and not recorder_available():
        print_fn('warning: the recorder (excavator_control.nodes.recorder) is not installed; '
                 'running without recording')
        record = False
    if record and (out / 'bag').exists():
        raise ParameterError(f'{out / "bag"} exists; choose another --out')
    config = out / 'config.yaml'
    config.write_text(cfg.to_ros_yaml())
    extra = out / 'nodes.yaml'
    extra.write_text(namespaced_params(
        extra_params_yaml(cfg, recorders=('recorder',) if record else ()), ns))
    node_config = config
    if ns != '/':                     # what the nodes read: their sections by full name
        node_config = out / 'node_config.yaml'
        node_config.write_text(namespaced_params(config.read_text(), ns))
    env = ros_env(env, logs / 'ros')
    rt_env = dict(env)
    if rt_priority:
        if cfg.loop.mode == 'realtime':
            rt_env['EXCAVATOR_RT_PRIORITY'] = str(rt_priority)
        else:
            print_fn('warning: --rt-priority applies to realtime runs only (in lockstep the '
                     'loop never sleeps and would starve the recorder); ignored')
    duration = cfg.loop.duration
    if timeout is None:
        timeout = 60.0 + 30.0 * duration
    names = (['recorder'] if record else []) + ['planner', 'controller']
    procs: list[Proc] = []
    bar = None
    summary: dict[str, Any] = {
        'preset': cfg.preset, 'mode': cfg.loop.mode, 'period': cfg.loop.period,
        'duration': duration, 'out': str(out), 'config': str(config),
        'bag': str(out / 'bag') if record else None, 'namespace': ns,
        'ros_domain_id': env['ROS_DOMAIN_ID']}
    status = 'error'
    error = ''
    old_term = _raise_on_sigterm()
    reader: PlantReader | None = None
    recorder_died: dict[str, Any] | None = None     # the recorder exited while the loop ran
    escalated: dict[str, str] = {}        # processes that outlived SIGINT: the last signal
    # lockstep only: a realtime run lasts its duration anyway, and reading splits during it
    # took ~1 % of the steps' deadlines at 1 kHz (96.3 % on time instead of 97.4 %, 3 pairs)
    scan = (RecordingScan(out / 'bag', ns) if record and cfg.loop.mode == 'lockstep'
            else None)
    try:
        # The fork path (processes.fork_node: os.fork without exec, gc.freeze, types preloaded)
        # is kept for the time it saves: `excavator run --preset paper_smc --no-record` whole
        # command, median of interleaved rounds, forked vs EXCAVATOR_SPAWN=exec: 5.05 s vs
        # 7.17 s wall (7 rounds, load 3-5), 4.32 s vs 5.26 s CPU (9 rounds, load 12-16; wall
        # 16.6 s vs 17.3 s there); 2026-12-22
        def record_pids() -> None:    # for whoever cleans up after a killed launcher (tests)
            (logs / 'pids.json').write_text(json.dumps({p.name: p.pid for p in procs}) + '\n')
        forked = python == sys.executable and prefork()
        start = fork_node if forked else spawn
        summary['spawn'] = 'fork' if forked else 'exec'
        if live is not None:     # the live view (nodes/live.py) on 127.0.0.1:live and live+1,
            # first: it sees the controller's activation, and its start is not in the loop's
            procs.append(start('live', [python, '-m', NODE_MODULES['live'], '--port', str(live),
                                        '--ros-args', *namespace_args(ns)], env,
                               logs / 'live.log'))
            print_fn(f'live: Foxglove ws://127.0.0.1:{live}  page http://127.0.0.1:{live + 1}/')
            record_pids()
            wait_ready(procs[-1], LIVE_READY, LIVE_START_S, print_fn)
        for name in names:
            e = rt_env if name == 'controller' else env
            procs.append(start(name, node_command(name, cfg, node_config, extra, out, python,
                                                  storage, ns, compression), e,
                               logs / f'{name}.log'))
        plant = start('plant', node_command('plant', cfg, node_config, extra, out, python,
                                            namespace=ns), rt_env,
                      logs / 'plant.log', capture=True)
        procs.append(plant)
        record_pids()
        if progress:
            bar = Progress(duration, f'{cfg.preset} {cfg.loop.mode}', print_fn)

        def on_progress(t: float) -> None:
            if bar is not None:
                bar.update(t)
        reader = PlantReader(plant, on_progress)
        reader.start()
        t_end = time.monotonic() + timeout
        while plant.popen.poll() is None:
            if scan is not None and reader.running:
                scan.poll(time.monotonic())
            dead = [p for p in procs if p is not plant and p.popen.poll() is not None
                    and not (p.name == 'recorder' and recorder_died is not None)]
            if dead:
                p = dead[0]
                if p.name == 'recorder' and reader.running:
                    # the loop never depends on its recorder: it goes on without one
                    recorder_died = {'exit_code': p.popen.returncode,
                                     'states_taken': recorder_states(p.log),
                                     'wall_s': time.perf_counter() - t0}
                    print_fn(f'warning: the recorder exited with {p.popen.returncode} during '
                             f'the run, after {recorder_died["states_taken"]} states; the loop '
                             f'goes on without it (log {p.log})')
                    continue
                raise RunFailed(f'{p.name} exited with {p.popen.returncode} before the plant '
                                f'finished; its log ({p.log}):\n{tail(p.log)}')
            if time.monotonic() > t_end:
                raise RunFailed(f'timeout: the plant did not finish within {timeout:.0f} s; '
                                f'plant log:\n{tail(plant.log)}')
            if reader.is_alive():
                reader.join(0.05)      # returns when the plant's stdout closes: its exit
            else:
                time.sleep(0.002)
        t_plant = time.perf_counter()
        if scan is not None:
            scan.at_plant_end = scan.messages
        if record:      # the metrics' imports (~0.2 s) while the nodes stop
            threading.Thread(target=import_analysis, daemon=True).start()
        reader.join(2.0)
        if bar is not None and plant.popen.returncode == 0:
            bar.update(duration)
        done = reader.done or {}
        summary['plant'] = done
        if plant.popen.returncode != 0:
            raise RunFailed(f'plant exited with {plant.popen.returncode} '
                            f'({done.get("status", "?")}); log ({plant.log}):\n'
                            f'{tail(plant.log)}')
        if record and recorder_died is None:
            wait_recorder(procs, int(done.get('states', 0)))
        status = 'ok'
    except RunFailed as exc:
        error = str(exc)
        t_plant = time.perf_counter()
    except KeyboardInterrupt:
        error = 'interrupted'
        t_plant = time.perf_counter()
        status = 'interrupted'
    finally:
        if bar is not None:
            bar.close()
        try:                  # a second Ctrl-C must not interrupt the clean-up
            old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        except ValueError:    # not the main thread
            old = None
        try:
            # while the nodes exit: read the splits the recorder has closed since the last poll
            codes = stop(procs, while_stopping=None if scan is None or status != 'ok'
                         else scan.poll, escalated=escalated)
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
            if old_term is not None:
                signal.signal(signal.SIGTERM, old_term)
    t_stopped = time.perf_counter()
    summary['status'] = status
    if error:
        summary['error'] = error
    summary['exit_codes'] = codes
    summary['stop_escalated'] = escalated
    summary['controller'] = controller_report(logs / 'controller.log')
    if not summary.get('plant') and reader is not None:
        reader.join(2.0)                  # an interrupted plant still reports on stdout
        summary['plant'] = reader.done or {}
    plant_done = summary.get('plant') or {}
    summary['timing'] = {
        'wall_s': t_stopped - t0,
        'wall_to_plant_done_s': t_plant - t0,
        'stop_s': t_stopped - t_plant,
        'startup_s': plant_done.get('wait_s'),
        'loop_wall_s': plant_done.get('loop_wall_s'),
        'steps': plant_done.get('steps'),
        'steps_per_s': plant_done.get('steps_per_s'),
        'rtf_loop': plant_done.get('rtf'),
        'rtf_total': duration / (t_stopped - t0) if status == 'ok' else None,
        'late_steps': plant_done.get('late'),
        'missed_steps': plant_done.get('missed'),
        'on_time': plant_done.get('on_time'),
        'on_time_per_minute': plant_done.get('on_time_per_minute'),
        'recorder_waits': plant_done.get('recorder_waits'),
        'recorder_wait_s': plant_done.get('recorder_wait_s'),
    }
    if status == 'ok' and record:
        m = summary['metrics'] = run_metrics(out / 'bag', print_fn, scan, ns)
        summary['timing']['metrics_s'] = time.perf_counter() - t_stopped
        rec = next((p for p in procs if p.name == 'recorder'), None)
        summary['recording'] = recording_summary(
            out / 'bag', rec, codes.get('recorder'), plant_done.get('states'), recorder_died,
            m, scan, ns, compression, duration)
    (out / 'summary.json').write_text(json.dumps(summary, indent=2, default=str) + '\n')
    return summary


# -- CLI ------------------------------------------------------------------------------------------
def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument('--timeout', type=float, default=None,
                   help='wall-clock limit of one run in s (default 60 + 30 x loop.duration)')
    p.add_argument('--no-progress', action='store_true',
                   help='no progress (a bar on a terminal, else a line every 5 s)')


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    from .offline_cli import add_config_arguments
    add_config_arguments(p)
    p.add_argument('--mode', choices=('lockstep', 'realtime'), default=None,
                   help="loop.mode: 'lockstep' (plant steps when the command arrives, sim "
                   "time) or 'realtime' (steady wall-clock ticks); default: the preset's")
    p.add_argument('--out', type=Path, default=None,
                   help='output directory (default runs/<preset>-<mode>-<time>)')
    p.add_argument('--no-record', action='store_true', help='do not start the recorder')
    p.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                   help="the bag's storage plugin (default mcap)")
    p.add_argument('--compression', choices=COMPRESSIONS, default=None,
                   help="compression of the MCAP bag's chunks (default "
                   f"{DEFAULT_COMPRESSION}; none with --storage sqlite3)")
    p.add_argument('--namespace', default='', metavar='NS',
                   help='run the whole loop in the ROS namespace NS (topics /NS/joint_states, '
                   '..., its own /NS/clock): several loops on one ROS_DOMAIN_ID side by side')
    p.add_argument('--rt-priority', type=int, default=0, metavar='N',
                   help='realtime mode: run plant and controller with SCHED_FIFO priority N '
                   '(needs the privilege; default 0 = normal scheduling)')
    p.add_argument('--live', type=int, nargs='?', const=8765, default=None, metavar='PORT',
                   help='watch the run live: a Foxglove WebSocket server on 127.0.0.1:PORT '
                   '(default 8765) and a page on http://127.0.0.1:PORT+1/ (excavator live)')
    _add_common(p)
    p.epilog = RUN_EXIT_STATUS
    p.formatter_class = argparse.RawDescriptionHelpFormatter


def run_run(args: argparse.Namespace) -> int:
    overrides = parse_set(args.set)
    if args.mode:
        overrides['loop.mode'] = args.mode
    cfg = load_preset(args.preset, overrides)
    ns = normalize_namespace(args.namespace)
    stamp = time.strftime('%Y%m%d-%H%M%S')
    tag = '' if ns == '/' else '-' + ns.strip('/').replace('/', '-')
    out = args.out or Path('runs') / f'{cfg.preset}-{cfg.loop.mode}{tag}-{stamp}'
    s = run_loop(cfg, out, record=not args.no_record, progress=not args.no_progress,
                 timeout=args.timeout, rt_priority=args.rt_priority, storage=args.storage,
                 namespace=ns, live=args.live, compression=args.compression)
    print(format_summary(s))
    return exit_status(s)


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--out', type=Path, default=Path('runs/demo'),
                   help='output directory (default runs/demo)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE', default=[],
                   help='override a parameter of both runs (repeatable)')
    _add_common(p)


DEMO_PRESETS = (('paper_smc', 'SMC'), ('paper_asmc', 'ASMC'), ('improved_asmc', 'improved ASMC'))


def run_demo(args: argparse.Namespace) -> int:
    overrides = parse_set(args.set)
    overrides['loop.mode'] = 'lockstep'
    out = Path(args.out)
    bags, labels, code = [], [], 0
    for preset, label in DEMO_PRESETS:
        cfg = load_preset(preset, overrides)
        run_out = out / preset
        if (run_out / 'bag').exists():
            raise ParameterError(f'{run_out / "bag"} exists; choose another --out')
        s = run_loop(cfg, run_out, record=True, progress=not args.no_progress,
                     timeout=args.timeout)
        print(format_summary(s))
        if s['status'] != 'ok':
            code = 1
            continue
        if s.get('bag'):
            bags.append(s['bag'])
            labels.append(label)
    if len(bags) == len(DEMO_PRESETS):
        try:
            from .. import analysis
            report = getattr(analysis, 'report')
        except (ImportError, AttributeError):
            report = None
        if report is None:
            print('analysis.report is not available: no report written')
        else:
            path = report(bags, out / 'report', labels=labels)
            print(f'report: {path}')
    elif code == 0:
        print('no bags recorded (recorder missing): no report')
    return code
