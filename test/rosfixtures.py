"""Helpers for tests that run real nodes over real DDS (no mocks).

* Environment: test/conftest.py sets it (loopback discovery, the Fast DDS profile, this
  run's ``ROS_DOMAIN_ID``) before this module is imported; :data:`DOMAIN_ID` is that id.
* :class:`Processes` (fixture ``procs``, in conftest): node processes started with
  ``start_new_session=True``; the fixture's ``finally`` SIGINTs and then SIGKILLs every
  process group, also when the test fails.
* :class:`Collector` (fixture ``collector``, in conftest): an rclpy node in the test process, named
  ``collector``, that records raw CDR of chosen topics and can publish test input;
  create its subscriptions and publishers, then :meth:`Collector.start` spins its
  EventsExecutor with ``spin_once(timeout)`` in a thread.
* :func:`write_params`: ``config.yaml`` and ``nodes.yaml`` of a run, as the launcher
  writes them.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

if 'EXCAVATOR_TEST_DOMAIN_ID' not in os.environ:
    raise ImportError('rosfixtures: the environment is set by test/conftest.py (run pytest)')
DOMAIN_ID = int(os.environ['ROS_DOMAIN_ID'])

from excavator_control.tools import launcher  # noqa: E402
from excavator_control.tools.launcher import NODE_MODULES, node_command  # noqa: E402
from excavator_control.core.params import RunConfig  # noqa: E402
from excavator_control.nodes.ros_params import extra_params_yaml  # noqa: E402

PYTHON = sys.executable


def node_env(tmp: Path | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']
    env['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
    env['PYTHONUNBUFFERED'] = '1'
    if tmp is not None:
        env['ROS_LOG_DIR'] = str(tmp / 'roslog')
    return env


def write_params(tmp: Path, cfg: RunConfig,
                 recorders: Sequence[str] = ('collector',)) -> tuple[Path, Path]:
    """config.yaml and nodes.yaml of ``cfg`` in ``tmp``; the loop starts once the
    ``recorders`` (default: the test's collector) are subscribed."""
    tmp.mkdir(parents=True, exist_ok=True)
    config, extra = tmp / 'config.yaml', tmp / 'nodes.yaml'
    config.write_text(cfg.to_ros_yaml())
    extra.write_text(extra_params_yaml(cfg, recorders=tuple(recorders)))
    return config, extra


class Proc(launcher.Proc):
    """The launcher's process record (start in a new session, signal its group), plus
    what the tests ask of it."""

    @property
    def returncode(self) -> int | None:
        return self.popen.poll()

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f'{self.name} did not finish within {timeout} s; log:\n'
                                 f'{self.text()[-3000:]}') from None

    def text(self) -> str:
        try:
            return self.log.read_text(errors='replace')
        except OSError:
            return ''

    def json_line(self, prefix: str) -> dict[str, Any]:
        """The JSON of the last line starting with ``prefix`` (e.g. 'plant: done ')."""
        for line in reversed(self.text().splitlines()):
            if line.startswith(prefix):
                return json.loads(line[len(prefix):])
        raise AssertionError(f'{self.name}: no line {prefix!r} in its log:\n'
                             f'{self.text()[-3000:]}')


class Processes:
    """Node processes of one test; :meth:`stop_all` reaps them (also called by the fixture)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[Proc] = []

    def start(self, name: str, cmd: Sequence[str]) -> Proc:
        q = launcher.spawn(name, cmd, node_env(self.tmp), self.tmp / f'{name}.log')
        p = Proc(q.name, q.popen, q.log)
        self.procs.append(p)
        return p

    def node(self, name: str, cfg: RunConfig, config: Path, extra: Path,
             args: Iterable[str] = ()) -> Proc:
        """Start planner/controller/plant as the launcher does, plus extra ``--ros-args``."""
        return self.start(name, node_command(name, cfg, config, extra, self.tmp) + list(args))

    def loop(self, cfg: RunConfig, order: Sequence[str] = ('planner', 'controller', 'plant'),
             delays: dict[str, float] | None = None,
             recorders: Sequence[str] = ('collector',)) -> dict[str, Proc]:
        config, extra = write_params(self.tmp, cfg, recorders)
        out = {}
        for name in order:
            time.sleep((delays or {}).get(name, 0.0))
            out[name] = self.node(name, cfg, config, extra)
        return out

    def stop(self, proc: Proc, timeout: float = 5.0) -> int | None:
        if proc.popen.poll() is None:
            proc.signal_group(signal.SIGINT)
            try:
                proc.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        proc.signal_group(signal.SIGKILL)
        try:
            proc.popen.wait(5.0)
        except subprocess.TimeoutExpired:
            pass
        return proc.popen.returncode

    def stop_all(self) -> None:
        for p in self.procs:
            if p.popen.poll() is None:
                p.signal_group(signal.SIGINT)
        t_end = time.monotonic() + 5.0
        for p in self.procs:
            try:
                p.popen.wait(max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for p in self.procs:
            p.signal_group(signal.SIGKILL)
            try:
                p.popen.wait(5.0)
            except subprocess.TimeoutExpired:
                pass


def kill_pid_file(path: Path) -> None:
    """SIGKILL the process groups listed in a launcher's ``<out>/logs/pids.json`` that are
    still there (after a launcher that did not stop them itself, e.g. killed by a test
    timeout) — only processes whose command line names that run's directory, so a process
    id reused by someone else is never touched."""
    out = str(path.parent.parent)
    try:
        pids = json.loads(path.read_text())
    except (OSError, ValueError):
        return
    for pid in pids.values():
        try:
            cmdline = Path(f'/proc/{int(pid)}/cmdline').read_bytes().replace(b'\0', b' ')
        except (OSError, ValueError):
            continue                                  # gone
        if out.encode() not in cmdline:
            continue
        try:
            os.killpg(int(pid), signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


class Collector:
    """An rclpy node (own context) that records raw CDR of topics and publishes test input.

    Start-up like a recorder must do it: a reliable *volatile* reader only gets what a
    writer sends after the reader has matched it, and only the reader's process can see
    that. So the /joint_states reader (which the plant waits for before state 0) is
    created last, by the spin thread, once every other recorded topic has a matched
    publisher on our side and our graph knows the /joint_states writer (so the new reader
    matches it at once).
    """

    def __init__(self, name: str = 'collector') -> None:
        import rclpy
        from rclpy.experimental import EventsExecutor
        from rclpy.signals import SignalHandlerOptions
        self.context = rclpy.Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = EventsExecutor(context=self.context)
        self.data: dict[str, list[bytes]] = {}
        self.typed: dict[str, list[Any]] = {}
        self._stop = False
        self._thread: threading.Thread | None = None
        self._subs: dict[str, Any] = {}
        self._deferred: tuple | None = None

    def start(self) -> 'Collector':
        """Spin in a thread; create subscriptions and publishers before this."""
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()
        return self

    def _spin(self) -> None:
        while not self._stop:
            try:
                if self._deferred is not None:
                    self._arm()
                self.executor.spin_once(timeout_sec=0.01 if self._deferred else 0.05)
            except Exception:  # noqa: BLE001 - shutdown races
                if self._stop:
                    return
                raise

    def _arm(self) -> None:
        """Create the deferred /joint_states reader once everything else is connected."""
        from excavator_control.core import interfaces as itf
        me = self.node.get_name()

        def others(topic: str) -> list:
            return [i for i in self.node.get_publishers_info_by_topic(topic)
                    if i.node_name != me]
        for topic, sub in self._subs.items():
            if not others(topic) or sub.get_publisher_count() < \
                    len(self.node.get_publishers_info_by_topic(topic)):
                return
        if not others(itf.JOINT_STATES):
            return
        msg_type, cb, qos = self._deferred
        self._deferred = None
        self.node.create_subscription(msg_type, itf.JOINT_STATES, cb, qos, raw=True)

    def record(self, topic: str, msg_type: Any, depth: int = 20000,
               qos: Any = None) -> list[bytes]:
        from excavator_control.core import interfaces as itf
        from excavator_control.nodes.common import reliable_qos
        store = self.data.setdefault(topic, [])
        qos = qos or reliable_qos(depth)
        if topic == itf.JOINT_STATES:
            self._deferred = (msg_type, store.append, qos)
        else:
            self._subs[topic] = self.node.create_subscription(
                msg_type, topic, store.append, qos, raw=True)
        return store

    def record_typed(self, topic: str, msg_type: Any, qos: Any = None) -> list[Any]:
        from rclpy.qos import QoSProfile
        store = self.typed.setdefault(topic, [])
        self.node.create_subscription(msg_type, topic, store.append, qos or QoSProfile(depth=100))
        return store

    def publisher(self, msg_type: Any, topic: str):
        from excavator_control.nodes.common import reliable_qos
        return self.node.create_publisher(msg_type, topic, reliable_qos(100))

    def wait_until(self, cond, timeout: float, what: str) -> None:
        wait_for(cond, timeout, what)

    def close(self) -> None:
        import rclpy
        self._stop = True
        if self._thread is not None:
            self._thread.join(2.0)
        try:
            self.executor.shutdown()
        except Exception:  # noqa: BLE001
            pass
        try:
            self.node.destroy_node()
        finally:
            rclpy.try_shutdown(context=self.context)


def wait_for(cond: Callable[[], Any], timeout: float, what: str, poll: float = 0.01) -> Any:
    """Poll ``cond`` until it returns something true (returned) or ``timeout`` seconds have
    passed (AssertionError naming ``what``): an event wait with a deadline, instead of a
    fixed sleep that is too long on a fast host and too short on a loaded one."""
    t_end = time.monotonic() + timeout
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > t_end:
            raise AssertionError(f'timeout ({timeout} s) waiting for {what}')
        time.sleep(poll)


def joint_states(raw: list[bytes]) -> list[tuple[int, list[str], tuple, tuple, tuple]]:
    """Decode recorded /joint_states: (t_ns, names, position, velocity, effort); malformed
    messages (test input) are skipped."""
    from excavator_control.messages.cdr import CdrError
    from excavator_control.messages.codec import decode_joint_state
    out = []
    for data in raw:
        try:
            sec, nsec, names, p, v, e = decode_joint_state(data)
        except CdrError:
            continue
        out.append((sec * 1_000_000_000 + nsec, names, p, v, e))
    return out


__all__ = ['Collector', 'DOMAIN_ID', 'NODE_MODULES', 'PYTHON', 'Proc', 'Processes',
           'joint_states', 'kill_pid_file', 'node_env', 'wait_for', 'write_params']


#: the ``excavator`` command as a test runs it (this interpreter, this tree)
EXCAVATOR = [PYTHON, '-m', 'excavator_control.tools.cli']


class ExcavatorCli:
    """One ``excavator`` process in its own session, reaped in :meth:`close` (with the
    nodes it started, from its ``logs/pids.json``, should it not have stopped them)."""

    def __init__(self, args: list[str], tmp: Path, env: dict[str, str] | None = None) -> None:
        self.out = Path(args[args.index('--out') + 1]) if '--out' in args else None
        self.popen = subprocess.Popen(EXCAVATOR + args, env={**node_env(tmp), **(env or {})},
                                      text=True, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      start_new_session=True)

    def wait(self, timeout: float) -> tuple[int, str]:
        try:
            out, _ = self.popen.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.close()
            out, _ = self.popen.communicate()
            raise AssertionError(f'excavator did not finish within {timeout} s:\n{out}')
        return self.popen.returncode, out

    def interrupt(self, timeout: float = 20.0) -> tuple[int, str]:
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, signal.SIGINT)
        return self.wait(timeout)

    def close(self) -> None:
        reap_excavator(self.popen, self.out)


def reap_excavator(popen: subprocess.Popen, out: Path | None) -> None:
    """Kill an ``excavator`` process's session if it still runs, then the nodes its
    ``out/logs/pids.json`` names (and its runs', for ``demo``), should they outlive it."""
    if popen.poll() is None:
        try:
            os.killpg(popen.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            popen.wait(5)
        except subprocess.TimeoutExpired:
            pass
    if out is not None:
        for pids in [out / 'logs' / 'pids.json', *out.glob('*/logs/pids.json')]:
            kill_pid_file(pids)
