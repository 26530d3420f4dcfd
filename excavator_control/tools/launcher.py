"""``excavator run`` and ``excavator demo``: the nodes as separate processes over DDS.

``excavator run --preset NAME [--mode lockstep|realtime] [--set key=value ...] [--out DIR]
[--no-record] [--storage mcap|sqlite3] [--namespace NS]``

1. loads the preset and the overrides and writes ``DIR/config.yaml``
   (:meth:`RunConfig.to_ros_yaml`, the run's single source of truth) and
   ``DIR/nodes.yaml`` (what some nodes need from other sections: the task for the
   controller and the plant, the start-up sync of the plant; derived from the same
   configuration by :func:`excavator_control.nodes.ros_params.extra_params_yaml`);
2. starts planner, controller, plant and (unless ``--no-record``) the recorder, each
   ``[python, -m, module, --ros-args, --params-file DIR/config.yaml, --params-file
   DIR/nodes.yaml, -r, __node:=NAME]`` in its own session (process group) — by default
   as a fork of the launcher that has imported the node modules once and calls the
   module's ``main`` with those arguments (:func:`fork_node`; ``EXCAVATOR_SPAWN=exec``, or
   a launcher that has other threads or an initialised rclpy, runs the command line as
   it is; ``summary.json`` says which: ``spawn``) — with
   ``use_sim_time:=true`` in lockstep for the controller (the plant publishes ``clock``; see
   :data:`SIM_TIME_NODES` for why not the planner); the recorder gets ``-p output:=DIR/bag
   -p storage:=mcap (``--storage sqlite3``: sqlite3) -p use_sim_time:=true`` (the
   configuration reaches the bag on the controller's and the plant's latched
   ``controller/config`` and ``plant/config``);
   ``--namespace NS`` starts every node with ``-r __ns:=/NS -r /clock:=clock`` (the whole loop
   under ``/NS``, rclpy's sim-time clock on the loop's own ``/NS/clock``), and the nodes read
   ``DIR/node_config.yaml`` (``config.yaml`` with its node sections under ``/NS/planner``,
   ... :func:`namespaced_params`) and a namespaced ``nodes.yaml``: a parameter file's node
   names must be the nodes' full names;
3. shows a progress bar on the plant's simulated time (read from the plant's stdout),
   waits for the plant to finish and the recorder to have every state, stops every
   process (SIGINT to all, then SIGTERM, then SIGKILL, each after a timeout; the recorder
   drains until the others are gone and is escalated last, see :func:`stop`);
4. writes ``DIR/summary.json`` (status, timing: wall time, real-time factor, steps/s,
   late/missed steps; metrics of the recorded bag if the analysis package is there;
   ``recording``: states published and in the bag, the recorder's exit and the bad content
   it counted) and prints a short summary. Node logs are in ``DIR/logs``.

The loop never depends on the recorder: a recorder that exits once the loop runs (killed,
crashed) is reported at once (a warning line), in the summary (``recording.recorder_died``:
its exit code, the states it had taken) and in the exit status (:data:`RUN_EXIT_STATUS`: 3),
and the run goes on to the end without it (a lockstep plant stops waiting for a recorder
whose progress writer is gone). The bag keeps every closed split; ``excavator bag recover``
salvages the rest. A recorder that exits before the loop started ends the run (the plant
waits for it).

DDS stays on this host: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the caller
set it, and a ``ROS_DOMAIN_ID`` of its own (101..200 from the process id) unless the
caller set one (two runs with ``--namespace`` and the same ``ROS_DOMAIN_ID`` share one
domain: two loops side by side); a Fast DDS profile with a short discovery announcement period
(:data:`FASTDDS_PROFILE`) unless the caller set a profile.

``excavator demo --out DIR``: paper_smc and paper_asmc in lockstep into ``DIR/paper_smc``
and ``DIR/paper_asmc``, then the comparison report in ``DIR/report``.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from ..core.interfaces import JOINT_STATES, TOPIC_TYPES, normalize_namespace, resolve
from ..core.params import ParameterError, RunConfig, load_preset, parse_set, yaml_load
from ..nodes.rosenv import ensure_ros_env, rclpy_initialised, ros_env  # noqa: F401

NODE_MODULES = {
    'planner': 'excavator_control.nodes.planner',
    'controller': 'excavator_control.nodes.controller',
    'plant': 'excavator_plant.node',
    'recorder': 'excavator_control.nodes.recorder',
    'live': 'excavator_control.nodes.live',
}
#: Nodes on the plant's /clock in lockstep (the recorder: in both modes). Not the planner:
#: it has no time-dependent behaviour (the trajectory's stamp is planner.start_time), and
#: on sim time it would wake up for every /clock message for nothing; measured on the
#: 2-CPU test machine, that costs ~20 % of the lockstep rate (1600 -> 1950 steps/s).
SIM_TIME_NODES = ('controller', 'recorder')
STOP_TIMEOUTS = (6.0, 3.0)   # SIGINT -> SIGTERM -> SIGKILL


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
                 namespace: str = '') -> list[str]:
    """The command line of one node process (``config``, ``extra``: the parameter files the
    node reads, namespaced when ``namespace`` is given: :func:`namespaced_params`)."""
    lockstep = cfg.loop.mode == 'lockstep'
    cmd = [python, '-m', NODE_MODULES[name], '--ros-args']
    ns = namespace_args(namespace)
    if name == 'recorder':
        # sim time in both modes: the recorder logs unstamped messages (the commands) at the
        # latest header stamp it has taken, before any at its clock's time: plant time too
        return cmd + ['-r', '__node:=recorder', *ns, '-p', f'output:={out / "bag"}', '-p',
                      f'storage:={storage}', '-p', 'use_sim_time:=true']
    cmd += ['--params-file', str(config), '--params-file', str(extra), '-r', f'__node:={name}',
            *ns]
    if lockstep and name in SIM_TIME_NODES:
        cmd += ['-p', 'use_sim_time:=true']
    return cmd


# -- processes ---------------------------------------------------------------------------------
@dataclass
class Proc:
    name: str
    popen: subprocess.Popen
    log: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def signal_group(self, sig: int) -> None:
        """Signal the process group of a process we started (each runs in its own session),
        never one whose leader was reaped: its id could belong to someone else by now."""
        if self.popen.poll() is not None:
            return
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


class ForkedProcess:
    """What the launcher uses of :class:`subprocess.Popen`, for a child made by ``os.fork``."""

    def __init__(self, pid: int, stdout: Any = None) -> None:
        self.pid = pid
        self.stdout = stdout
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        t_end = None if timeout is None else time.monotonic() + timeout
        delay = 0.001
        while self.poll() is None:
            if t_end is not None and time.monotonic() >= t_end:
                raise subprocess.TimeoutExpired(str(self.pid), timeout or 0.0)
            time.sleep(delay)
            delay = min(0.02, 2 * delay)
        return self.returncode   # type: ignore[return-value]


def numba_threads_started() -> bool:
    """True once numba's parallel workers run in this process (they register no fork
    handler: a child forked then hung before its first line, seen in the test process after
    a compiled batch)."""
    par = sys.modules.get('numba.np.ufunc.parallel')
    return bool(getattr(par, '_is_initialized', False))


def fork_safe() -> bool:
    """True if this process may fork nodes: no other Python thread, numba's workers not
    started, rclpy not initialised, and ``EXCAVATOR_SPAWN`` is not ``exec``."""
    if os.environ.get('EXCAVATOR_SPAWN', 'fork') == 'exec' or not hasattr(os, 'fork'):
        return False
    return (threading.active_count() == 1 and not numba_threads_started()
            and not rclpy_initialised())


def fork_node(name: str, cmd: Sequence[str], env: dict[str, str], log: Path,
              capture: bool = False) -> Proc:
    """Start node ``name`` as a fork of this process that calls its module's ``main``
    with ``cmd``'s ROS arguments, in a new session, with ``env`` as its whole environment,
    stdout+stderr to ``log`` (or a pipe if ``capture``). What every node imports was
    imported here once (:func:`prefork`), and the node's module is imported here before the
    fork, except the recorder's (:data:`IMPORT_IN_CHILD`), so the child starts at
    ``rclpy.init``: measured, four node processes started like this connect ~1 s sooner than
    four ``python -m`` (each importing rclpy, numpy and the package, ~0.45 s of CPU, on two
    cores). Only when :func:`fork_safe`."""
    import importlib
    module = NODE_MODULES[name]
    if name not in IMPORT_IN_CHILD:
        importlib.import_module(module)
    argv = [module, *cmd[3:]]                      # [python, -m, module, args...]
    log.parent.mkdir(parents=True, exist_ok=True)
    if capture:
        r, w = os.pipe()
    else:
        w = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    # the launcher's objects out of the child's collections (Python's advice for fork without
    # exec): its start-up gc.collect() then skips them instead of writing to every page of the
    # inherited heap (copy-on-write); measured, 65-85 ms less per node before it spins
    gc.freeze()
    try:
        pid = os.fork()
    except OSError:
        gc.unfreeze()
        raise
    if pid == 0:                                   # the node
        code = 1
        try:
            os.setsid()
            if capture:
                os.close(r)
            os.dup2(w, 1)
            os.dup2(w, 2)
            os.close(w)
            null = os.open(os.devnull, os.O_RDONLY)
            os.dup2(null, 0)
            os.close(null)
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, signal.SIG_DFL)
            os.environ.clear()
            os.environ.update(env)
            sys.stdout = open(1, 'w', buffering=1, closefd=False)
            sys.stderr = open(2, 'w', buffering=1, closefd=False)
            sys.argv = list(argv)
            code = importlib.import_module(module).main(list(argv))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        except BaseException:  # noqa: BLE001 - report, never return into the launcher
            import traceback
            traceback.print_exc()
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code if isinstance(code, int) and 0 <= code < 256 else 1)
    gc.unfreeze()
    os.close(w)
    stdout = os.fdopen(r, 'r', buffering=1) if capture else None
    return Proc(name, ForkedProcess(pid, stdout), log)   # type: ignore[arg-type]


#: Message and service types whose Python modules and C type support rclpy loads while a
#: node is built (its topics, parameter services, /rosout, /parameter_events, the type
#: description service): ~100-150 modules per node, lark and empy among them (pulled in by
#: rosidl_generator_py). :func:`prefork` loads them once; measured, building a node then
#: takes 0.05-0.09 s instead of 0.15-0.2 s (per node, four at once on two cores).
PRELOAD_TYPES = (*sorted(set(TOPIC_TYPES.values())), 'std_msgs/msg/Bool', 'std_msgs/msg/UInt64',
                 'rosgraph_msgs/msg/Clock', 'diagnostic_msgs/msg/DiagnosticArray',
                 'rcl_interfaces/msg/ParameterEvent', 'rcl_interfaces/msg/Log',
                 'lifecycle_msgs/msg/TransitionEvent',
                 *(f'lifecycle_msgs/srv/{s}' for s in (
                     'ChangeState', 'GetState', 'GetAvailableStates',
                     'GetAvailableTransitions')),
                 *(f'rcl_interfaces/srv/{s}' for s in (
                     'DescribeParameters', 'GetParameters', 'GetParameterTypes',
                     'ListParameters', 'SetParameters', 'SetParametersAtomically')),
                 'type_description_interfaces/srv/GetTypeDescription')


def preload_types(types: Sequence[str] = PRELOAD_TYPES) -> int:
    """Import ``pkg/msg|srv/Name`` types and their type support; returns how many loaded
    (one that does not load is skipped: it only costs the node the time to load it)."""
    import importlib
    from rclpy.type_support import check_for_type_support
    n = 0
    for t in types:
        pkg, kind, name = t.split('/')
        try:
            check_for_type_support(getattr(importlib.import_module(f'{pkg}.{kind}'), name))
        except Exception:  # noqa: BLE001
            continue
        n += 1
    return n


#: What every node imports: imported once by :func:`prefork`.
FORK_COMMON = ('numpy', 'rclpy', 'rclpy.experimental', 'rclpy.serialization',
               'excavator_control.nodes.common')
#: Nodes whose module the child imports itself: the recorder, forked first, then loads
#: rosbags and its type store (0.15-0.35 s) in a thread while it subscribes, while the
#: launcher imports and forks the other nodes and while discovery runs (``Recorder.open_bag``).
IMPORT_IN_CHILD = frozenset({'recorder'})


def prefork() -> bool:
    """Import :data:`FORK_COMMON` and the types the nodes use (:data:`PRELOAD_TYPES`) for
    :func:`fork_node`; False if that fails or forking is not safe here (then the nodes are
    started with :func:`spawn`)."""
    if not fork_safe():
        return False
    import importlib
    try:
        for module in FORK_COMMON:
            importlib.import_module(module)
    except Exception:  # noqa: BLE001 - exec them instead
        return False
    preload_types()
    return fork_safe()


def spawn(name: str, cmd: Sequence[str], env: dict[str, str], log: Path,
          capture: bool = False) -> Proc:
    """Start ``cmd`` in a new session; stdout+stderr to ``log`` (or a pipe if ``capture``)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    if capture:
        popen = subprocess.Popen(list(cmd), env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 start_new_session=True, text=True, bufsize=1)
    else:
        with open(log, 'w') as fh:
            popen = subprocess.Popen(list(cmd), env=env, stdout=fh, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
    return Proc(name, popen, log)


def stop(procs: Sequence[Proc], timeouts: tuple[float, float] = STOP_TIMEOUTS,
         while_stopping: Callable[[], None] | None = None,
         escalated: dict[str, str] | None = None) -> dict[str, int]:
    """SIGINT every process group, then SIGTERM, then SIGKILL; returns the exit codes.

    SIGINT goes to all at once: the other nodes flush what they published last (their
    subscribers' acknowledgements, ``nodes.common.FLUSH_S``) before they exit, and the
    recorder, interrupted, keeps draining until no other node publishes what it records (or
    nothing has come for ``DRAIN_IDLE_S``), so it is still there to take it. The escalation
    to SIGTERM and SIGKILL, if needed, takes the recorder last. ``while_stopping`` is called
    once the SIGINTs are sent; ``escalated`` gets the last signal each process that outlived
    its SIGINT was sent."""
    for p in procs:
        if p.popen.poll() is None:
            p.signal_group(signal.SIGINT)
    if while_stopping is not None:
        while_stopping()
    first = [p for p in procs if p.name != 'recorder']
    for group in (first, [p for p in procs if p.name == 'recorder']):
        for sig, timeout in ((None, timeouts[0]), (signal.SIGTERM, timeouts[1]),
                             (signal.SIGKILL, 5.0)):
            alive = [p for p in group if p.popen.poll() is None]
            if not alive:
                break
            for p in alive if sig is not None else ():
                p.signal_group(sig)
                if escalated is not None:
                    escalated[p.name] = signal.Signals(sig).name
            t_end = time.monotonic() + timeout
            for p in alive:
                try:
                    p.popen.wait(max(0.0, t_end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
    for p in procs:
        try:
            p.popen.wait(2.0)
        except subprocess.TimeoutExpired:
            pass
    return {p.name: p.popen.returncode for p in procs}


def tail(path: Path, n: int = 15) -> str:
    try:
        return '\n'.join(path.read_text(errors='replace').splitlines()[-n:])
    except OSError:
        return ''


class PlantReader(threading.Thread):
    """Reads the plant's stdout: progress lines, the final ``plant: done {json}``; tees a log."""

    def __init__(self, proc: Proc, on_progress: Callable[[float], None]) -> None:
        super().__init__(daemon=True)
        self.proc = proc
        self.on_progress = on_progress
        self.done: dict[str, Any] | None = None
        self.running = False           # the plant has reported progress: the loop runs

    def run(self) -> None:
        with open(self.proc.log, 'w') as fh, self.proc.popen.stdout as pipe:  # type: ignore
            for line in pipe:
                fh.write(line)
                fh.flush()
                if line.startswith('plant: progress '):
                    self.running = True
                    try:
                        self.on_progress(float(line.rsplit('t=', 1)[1]))
                    except (IndexError, ValueError):
                        pass
                elif line.startswith('plant: done '):
                    try:
                        self.done = json.loads(line[len('plant: done '):])
                    except json.JSONDecodeError:
                        pass


def wait_recorder(procs: Sequence[Proc], states: int, timeout: float = 15.0) -> int:
    """Wait until the recorder says it has every published state (``recorder: states N``
    on its log), so that stopping the publishers loses nothing still in flight."""
    rec = next((p for p in procs if p.name == 'recorder'), None)
    got = -1
    if rec is None:
        return got
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and rec.popen.poll() is None:
        try:
            lines = [x for x in rec.log.read_text(errors='replace').splitlines()
                     if x.startswith('recorder: states ')]
        except OSError:
            lines = []
        if lines:
            got = int(lines[-1].split()[-1])
            if got >= states:
                break
        time.sleep(0.01)
    return got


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


class Progress:
    """The run's progress in sim seconds: a tqdm bar on a terminal (stderr), otherwise (logs,
    CI, a pipe) a plain line at most every ``every`` s of wall time and at the end."""

    def __init__(self, total: float, desc: str, print_fn: Callable[[str], None] = print,
                 every: float = 5.0, tty: bool | None = None) -> None:
        self.total, self.desc, self.print_fn, self.every = round(total, 6), desc, print_fn, every
        self.bar: Any = None
        self.t0 = time.monotonic()
        self._next = self.t0 + every
        self._last = -1.0
        if sys.stderr.isatty() if tty is None else tty:
            try:
                from tqdm import tqdm
                tqdm.monitor_interval = 0      # no monitor thread: the next run may fork
                self.bar = tqdm(total=self.total, unit='s sim', desc=desc,
                                bar_format='{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/'
                                '{total:.2f} s sim [{elapsed}<{remaining}]', leave=True)
            except ImportError:  # pragma: no cover
                self.bar = None

    def update(self, t: float) -> None:
        t = min(t, self.total)
        if self.bar is not None:
            self.bar.n = t
            self.bar.refresh()
            return
        now = time.monotonic()
        if (now >= self._next or t >= self.total) and t != self._last:
            self._next = now + self.every
            self._last = t
            pct = 100.0 * t / self.total if self.total else 100.0
            self.print_fn(f'{self.desc}: {t:.2f}/{self.total:.2f} s sim ({pct:.0f} %), '
                          f'{now - self.t0:.1f} s')

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_loop(cfg: RunConfig, out: Path, record: bool = True, progress: bool = True,
             timeout: float | None = None, rt_priority: int = 0,
             env: dict[str, str] | None = None, python: str = sys.executable,
             print_fn: Callable[[str], None] = print, storage: str = 'mcap',
             namespace: str = '', live: int | None = None) -> dict[str, Any]:
    """Run ``cfg`` as four processes (in ``namespace``, '' = none); returns the summary
    (also written to out/summary.json)."""
    from ..nodes.ros_params import extra_params_yaml
    ns = normalize_namespace(namespace)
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
        forked = python == sys.executable and prefork()
        start = fork_node if forked else spawn
        summary['spawn'] = 'fork' if forked else 'exec'
        for name in names:
            e = rt_env if name == 'controller' else env
            procs.append(start(name, node_command(name, cfg, node_config, extra, out, python,
                                                  storage, ns), e,
                               logs / f'{name}.log'))
        if live is not None:     # the live view (nodes/live.py) on 127.0.0.1:live and live+1
            procs.append(start('live', [python, '-m', NODE_MODULES['live'], '--port', str(live),
                                        '--ros-args', *namespace_args(ns)], env,
                               logs / 'live.log'))
            print_fn(f'live: Foxglove ws://127.0.0.1:{live}  page http://127.0.0.1:{live + 1}/')
        plant = start('plant', node_command('plant', cfg, node_config, extra, out, python,
                                            namespace=ns), rt_env,
                      logs / 'plant.log', capture=True)
        procs.append(plant)
        # for whoever has to clean up after a launcher that was killed (the tests do)
        (logs / 'pids.json').write_text(json.dumps({p.name: p.pid for p in procs}) + '\n')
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
            threading.Thread(target=_import_analysis, daemon=True).start()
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
    summary['controller'] = _controller_report(logs / 'controller.log')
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
        'recorder_waits': plant_done.get('recorder_waits'),
        'recorder_wait_s': plant_done.get('recorder_wait_s'),
    }
    if status == 'ok' and record:
        m = summary['metrics'] = _metrics(out / 'bag', print_fn, scan, ns)
        summary['timing']['metrics_s'] = time.perf_counter() - t_stopped
        rec = next((p for p in procs if p.name == 'recorder'), None)
        summary['recording'] = recording_summary(
            out / 'bag', rec, codes.get('recorder'), plant_done.get('states'), recorder_died,
            m, scan, ns)
    (out / 'summary.json').write_text(json.dumps(summary, indent=2, default=str) + '\n')
    return summary


def recorder_states(log: Path) -> int | None:
    """The last ``recorder: states N`` of a recorder's log (None if there is none)."""
    try:
        lines = log.read_text(errors='replace').splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith('recorder: states '):
            try:
                return int(line.split()[-1])
            except ValueError:
                return None
    return None


def bag_states(bag: Path, namespace: str = '') -> int | None:
    """joint_states messages (of the loop in ``namespace``) in the bag's closed splits (its
    metadata.yaml; None if none)."""
    topic = resolve(JOINT_STATES, namespace or '/')
    try:
        info = yaml_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
        return sum(int(t['message_count']) for t in info['topics_with_message_count']
                   if t['topic_metadata']['name'] == topic)
    except (OSError, KeyError, TypeError, ValueError):
        return None


def recording_summary(bag: Path, rec: Proc | None, exit_code: int | None,
                      published: int | None, died: dict[str, Any] | None,
                      m: dict[str, Any] | None, scan: 'RecordingScan | None',
                      namespace: str = '') -> dict[str, Any]:
    """``summary.json``'s ``recording``: how much the bag holds, whether the recorder
    lived to the end, and the bad content it counted (its ``recorder: done`` line)."""
    done: dict[str, Any] = {}
    if rec is not None:
        try:
            for line in reversed(rec.log.read_text(errors='replace').splitlines()):
                if line.startswith('recorder: done '):
                    done = json.loads(line[len('recorder: done '):])
                    break
        except (OSError, json.JSONDecodeError):
            pass
    in_bag = bag_states(bag, namespace)
    out: dict[str, Any] = {
        'states_published': published, 'states_in_bag': in_bag,
        'states_analysed': m.get('n_states') if m else None,
        'complete': (died is None and exit_code == 0 and in_bag is not None
                     and published is not None and in_bag >= published),
        'recorder_exit_code': exit_code, 'recorder_died': died,
        'bad_content': done.get('issues_total'), 'bad_content_by_topic': done.get('issues'),
        'metrics_read': 'scan' if scan is not None and scan.used else 'bag',
        'messages_read_during_run': scan.at_plant_end if scan is not None else 0}
    if died is not None:
        out['recover'] = f'excavator bag recover {bag}'
    return out


def _controller_report(log: Path) -> dict[str, Any] | None:
    try:
        for line in reversed(log.read_text(errors='replace').splitlines()):
            if line.startswith('controller: done '):
                return json.loads(line[len('controller: done '):])
    except (OSError, json.JSONDecodeError):
        pass
    return None


def _import_analysis() -> None:
    try:
        from .. import analysis  # noqa: F401
    except ImportError:
        pass


class RecordingScan:
    """Reads the bag's closed splits while a lockstep loop runs (:class:`analysis.BagScan`,
    at most every 0.2 s) and while the nodes stop, so that the metrics at the end only read
    what is left: measured on a 6 s run, the summary's metrics took 0.26 s instead of 0.38 s
    (median of 4 interleaved pairs; before E was computed on all states at once). Any error:
    given up, and the metrics read the whole bag as ``excavator analyze`` does."""

    def __init__(self, bag: Path, namespace: str = '', every: float = 0.2) -> None:
        self.bag = bag
        self.namespace = namespace
        self.every = every
        self.scan: Any = None
        self.failed = False
        self.used = False              # load() gave the Run
        self.at_plant_end = 0          # messages read by the time the plant finished
        self._next = 0.0

    @property
    def messages(self) -> int:
        return self.scan.messages if self.scan is not None else 0

    def poll(self, now: float | None = None) -> None:
        """Read the newly closed splits; with ``now``, at most every ``every`` seconds."""
        if self.failed or (now is not None and now < self._next):
            return
        self._next = (time.monotonic() if now is None else now) + self.every
        try:
            if self.scan is None:
                from ..analysis import BagScan
                self.scan = BagScan(self.bag, namespace=self.namespace or None)
            self.scan.poll()
        except Exception:  # noqa: BLE001 - the metrics fall back to reading the bag
            self.failed = True
            self.scan = None

    def load(self) -> Any:
        """The Run of the finished bag, or None if scanning failed (read it whole then)."""
        if self.failed or self.scan is None:
            return None
        try:
            run = self.scan.load()
        except Exception:  # noqa: BLE001
            self.failed = True
            return None
        self.used = True
        return run


def _metrics(bag: Path, print_fn: Callable[[str], None],
             scan: RecordingScan | None = None, namespace: str = '') -> dict[str, Any] | None:
    try:
        from .. import analysis
        fn = getattr(analysis, 'metrics_for_bag')
    except (ImportError, AttributeError):
        return None
    try:
        run = scan.load() if scan is not None else None
        if run is not None:
            return analysis.metrics(run)
        return fn(bag, namespace=namespace or None)
    except Exception as exc:  # noqa: BLE001 - metrics are a bonus; the run itself is done
        print_fn(f'warning: metrics of {bag} failed: {exc}')
        return {'error': str(exc)}


def format_summary(s: dict[str, Any]) -> str:
    t = s.get('timing', {})
    where = f' in {s["namespace"]}' if s.get('namespace', '/') != '/' else ''
    lines = [f'{s["preset"]} ({s["mode"]}, period {s["period"]:g} s, {s["duration"]:g} s)'
             f'{where}: {s["status"]}']
    if s.get('error'):
        lines.append(s['error'])

    def f(v: Any, spec: str) -> str:
        return '-' if v is None else format(v, spec)
    lines.append(f'  wall {f(t.get("wall_s"), ".2f")} s (until connected '
                 f'{f(t.get("startup_s"), ".2f")} s after the plant started, loop '
                 f'{f(t.get("loop_wall_s"), ".2f")} s, stop {f(t.get("stop_s"), ".2f")} s), '
                 f'real-time factor {f(t.get("rtf_total"), ".2f")} whole run / '
                 f'{f(t.get("rtf_loop"), ".2f")} loop, {f(t.get("steps_per_s"), ".0f")} steps/s')
    lines.append(f'  steps {t.get("steps")}, late {t.get("late_steps")}, missed '
                 f'{t.get("missed_steps")}, on time {f(t.get("on_time"), ".2%")}')
    if t.get('recorder_waits'):
        n = t['recorder_waits']
        lines.append(f'  the loop waited for the recorder {n} time{"s" if n != 1 else ""} '
                     f'({f(t.get("recorder_wait_s"), ".3f")} s in all; plant '
                     'sync.recorder_lag)')
    c = s.get('controller') or {}
    if c:
        lines.append(f'  controller: {c.get("answered")} states answered, rejected '
                     f'{c.get("rejected_total")} {c.get("rejected") or ""}')
    m = s.get('metrics')
    if m and 'per_joint' in m:
        for j, v in m['per_joint'].items():
            lines.append(f'  {j:<14} rms error {v.get("rms_error_rad", 0):.4g} rad, max '
                         f'{v.get("max_error_rad", 0):.4g} rad')
        tip = m.get('tip', {})
        if tip.get('max_error_cm') is not None:
            lines.append(f'  tip max error {tip["max_error_cm"]:.3g} cm')
    for name, sig in (s.get('stop_escalated') or {}).items():
        lines.append(f'  WARNING: {name} did not exit within {STOP_TIMEOUTS[0]:g} s of SIGINT: '
                     f'{sig} sent (exit code {(s.get("exit_codes") or {}).get(name)}; its log: '
                     f'{Path(s["out"]) / "logs" / (name + ".log")})')
    rec = s.get('recording')
    if rec and rec.get('recorder_died'):
        d = rec['recorder_died']
        lines.append(f'  WARNING: the recorder exited with {d.get("exit_code")} during the run '
                     f'(after {d.get("states_taken")} states); the loop went on; the bag holds '
                     f'{rec.get("states_in_bag")} of the {rec.get("states_published")} published '
                     f'states (its closed splits); `{rec.get("recover")}` salvages the rest')
    elif rec and not rec.get('complete'):
        lines.append(f'  WARNING: the bag holds {rec.get("states_in_bag")} of the '
                     f'{rec.get("states_published")} published states (the recorder fell '
                     f'behind or exited with {rec.get("recorder_exit_code")})')
    if rec and rec.get('bad_content'):
        lines.append(f'  recorder: {rec["bad_content"]} message(s) with bad content, by topic '
                     f'and reason: {rec.get("bad_content_by_topic")}')
    if s.get('bag'):
        lines.append(f'  bag: {s["bag"]}')
    lines.append(f'  summary: {Path(s["out"]) / "summary.json"}')
    return '\n'.join(lines)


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
                 namespace=ns, live=args.live)
    print(format_summary(s))
    return exit_status(s)


#: ``excavator run``'s exit status (also in its ``--help``)
RUN_EXIT_STATUS = '''exit status:
  0  the loop ran to the end (and, recorded, the bag holds every published state)
  1  the run failed (a node exited, the plant diverged, timeout) or was interrupted
  2  bad arguments or parameters (nothing was started)
  3  the loop ran to the end but the recording is incomplete: the recorder exited during
     the run (the loop goes on without it) or missed states; summary.json "recording"
     says how many states the bag holds (`excavator bag recover DIR/bag` after a kill)'''


def exit_status(s: dict[str, Any]) -> int:
    """:data:`RUN_EXIT_STATUS` of a run's summary."""
    if s['status'] != 'ok':
        return 1
    rec = s.get('recording')
    return 3 if rec is not None and not rec.get('complete') else 0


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
