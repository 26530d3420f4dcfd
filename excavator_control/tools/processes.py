"""Starting, watching and stopping the node processes of a run: each in its own session,
forked from the launcher or exec'd, SIGINT then SIGTERM then SIGKILL."""
from __future__ import annotations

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

from ..core.interfaces import TOPIC_TYPES
from ..nodes.rosenv import rclpy_initialised

NODE_MODULES = {
    'planner': 'excavator_control.nodes.planner',
    'controller': 'excavator_control.nodes.controller',
    'plant': 'excavator_plant.node',
    'recorder': 'excavator_control.nodes.recorder',
    'live': 'excavator_control.nodes.live',
}
STOP_TIMEOUTS = (6.0, 3.0)   # SIGINT -> SIGTERM -> SIGKILL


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


def fork_safe() -> bool:
    """True if this process may fork nodes: no other Python thread, numba not imported (its
    parallel workers, once started, hold locks a forked child inherits: a child forked then
    hung before its first line, seen in the test process after a compiled batch), rclpy not
    initialised, and ``EXCAVATOR_SPAWN`` is not ``exec``."""
    if os.environ.get('EXCAVATOR_SPAWN', 'fork') == 'exec' or not hasattr(os, 'fork'):
        return False
    return (threading.active_count() == 1 and 'numba' not in sys.modules
            and not rclpy_initialised())


#: a directory: each forked node runs under cProfile (timed by its main thread's CPU time)
#: and writes ``DIR/<node>.prof`` at its exit (bench/bench_profile.py)
PROFILE_ENV = 'EXCAVATOR_PROFILE'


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
            try:                            # ps, top: the node's name, not 'excavator'
                with open('/proc/self/comm', 'w') as f:
                    f.write(name[:15])
            except OSError:
                pass
            os.environ.clear()
            os.environ.update(env)
            sys.stdout = open(1, 'w', buffering=1, closefd=False)
            sys.stderr = open(2, 'w', buffering=1, closefd=False)
            sys.argv = list(argv)
            main = importlib.import_module(module).main
            if env.get(PROFILE_ENV):        # where each process's CPU goes (cProfile)
                import cProfile
                import time
                prof = cProfile.Profile(time.thread_time)    # the main thread's CPU time
                try:
                    code = prof.runcall(main, list(argv))
                finally:
                    prof.dump_stats(os.path.join(env[PROFILE_ENV], f'{name}.prof'))
            else:
                code = main(list(argv))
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


def wait_ready(proc: Proc, line: str, timeout: float,
               print_fn: Callable[[str], None] = print) -> bool:
    """Wait until ``proc``'s log holds ``line`` (True), it exits or ``timeout`` s pass (a
    warning; False)."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and proc.popen.poll() is None:
        try:
            if line in proc.log.read_text(errors='replace'):
                return True
        except OSError:
            pass
        time.sleep(0.05)
    print_fn(f'warning: {proc.name} not ready ({proc.popen.returncode=}) after '
             f'{timeout:.0f} s; going on (log {proc.log})')
    return False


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
