"""The test run's environment, fixtures and markers (pytest loads this before any test module).

* Environment, set before anything imports rclpy: DDS discovery on loopback
  (``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless the caller set it), the launcher's
  fast-discovery Fast DDS profile, and a ``ROS_DOMAIN_ID`` of this run (1..100, from the
  pytest process id, skipping ids another of our runs holds by its lock file; one per
  pytest-xdist worker); every node a test spawns inherits it.
* Fixtures ``procs`` (node processes, reaped also when the test fails) and ``collector``
  (an rclpy node of the test); their classes and the other helpers are in rosfixtures.
* Markers (registered in setup.cfg): ``dds`` (starts nodes, uses DDS, spawns rclpy
  processes) and ``slow`` (more than ~5 s). ``make test-fast`` runs neither; a test that
  uses a DDS fixture without the ``dds`` marker is a collection error, and the summary
  names tests that took over twice that without ``slow`` (a note, as a loaded host slows
  everything).
* A DDS test that leaves a process of this run behind errors, naming it (the process is
  killed).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

from excavator_control.nodes.rosenv import ensure_ros_env, reserve_domain_id

ensure_ros_env(os.environ)        # LOCALHOST unless set; the fast discovery profile
# a domain of this run, unless the caller chose one; each pytest-xdist worker its own
if 'EXCAVATOR_TEST_DOMAIN_ID' not in os.environ or (
        os.environ.get('PYTEST_XDIST_WORKER') and os.environ.get('_EXCAVATOR_TEST_DOMAIN_AUTO')):
    os.environ['EXCAVATOR_TEST_DOMAIN_ID'] = str(reserve_domain_id(1, 100))
    os.environ['_EXCAVATOR_TEST_DOMAIN_AUTO'] = '1'
os.environ['ROS_DOMAIN_ID'] = os.environ['EXCAVATOR_TEST_DOMAIN_ID']

import rosfixtures  # noqa: E402  (reads the environment set above)

#: fixtures that start nodes or an rclpy context: a test using one must be marked ``dds``
DDS_FIXTURES = frozenset({'procs', 'collector', 'context', 'ros_env', 'loop_procs',
                          'excavator', 'two_loops'})


@pytest.fixture
def procs(tmp_path: Path):
    """Node processes of one test (:class:`rosfixtures.Processes`): SIGINT, then SIGKILL of
    every process group at the end, also when the test fails."""
    p = rosfixtures.Processes(tmp_path)
    try:
        yield p
    finally:
        p.stop_all()


@pytest.fixture
def collector():
    """An rclpy node of the test (:class:`rosfixtures.Collector`), closed at the end."""
    c = rosfixtures.Collector()
    try:
        yield c
    finally:
        c.close()


#: a test that took longer than this [s] without the ``slow`` marker is named in the summary
UNMARKED_SLOW_S = 10.0
_unmarked_slow: list[tuple[float, str]] = []


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    if report.when == 'call' and report.duration > UNMARKED_SLOW_S and \
            'slow' not in report.keywords:
        _unmarked_slow.append((report.duration, report.nodeid))


def pytest_terminal_summary(terminalreporter: Any) -> None:
    if _unmarked_slow:
        terminalreporter.section(f'over {UNMARKED_SLOW_S:g} s without the slow marker')
        for d, nodeid in sorted(_unmarked_slow, reverse=True):
            terminalreporter.write_line(f'{d:7.2f}s {nodeid}')


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    unmarked = [item.nodeid for item in items
                if DDS_FIXTURES.intersection(getattr(item, 'fixturenames', ()))
                and item.get_closest_marker('dds') is None]
    if unmarked:
        raise pytest.UsageError('tests that use a DDS fixture but are not marked dds:\n  '
                                + '\n  '.join(unmarked))


#: how long a process a DDS test started may take to exit after the test's own clean-up [s]
LEFT_GRACE_S = 5.0


def processes_of_this_run() -> dict[int, str]:
    """Processes on DDS (rclpy's libraries mapped) other than this one, started with this
    run's test domain in their environment (by a test of this pytest process, directly or
    through a node or the launcher): pid -> command line. (Helpers such as
    multiprocessing's resource tracker live as long as this process and join no graph.)"""
    key = f'EXCAVATOR_TEST_DOMAIN_ID={os.environ["EXCAVATOR_TEST_DOMAIN_ID"]}'.encode()
    found = {}
    for d in os.listdir('/proc'):
        if not d.isdigit() or int(d) == os.getpid():
            continue
        try:
            env = (Path('/proc') / d / 'environ').read_bytes().split(b'\0')
            cmd = (Path('/proc') / d / 'cmdline').read_bytes()
            on_dds = key in env and b'librcl' in (Path('/proc') / d / 'maps').read_bytes()
        except OSError:                   # gone, or not ours to read
            continue
        if on_dds and cmd:                # (a zombie has no command line)
            found[int(d)] = cmd.replace(b'\0', b' ').decode(errors='replace')[:200]
    return found


@pytest.fixture(autouse=True)
def _no_process_left(request: pytest.FixtureRequest):
    """A DDS test leaves no process behind: one still running after the test's clean-up
    (and :data:`LEFT_GRACE_S`) would publish into the next test's graph. It is killed (it
    carries this run's domain: ours) and the test errors naming it."""
    yield
    if request.node.get_closest_marker('dds') is None:
        return
    import signal
    import time
    t_end = time.monotonic() + LEFT_GRACE_S
    while (left := processes_of_this_run()) and time.monotonic() < t_end:
        time.sleep(0.1)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
    assert not left, f'processes left running by the test (killed): {left}'
