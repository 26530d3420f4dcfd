"""``excavator offline --kernel``: which kernel runs, that both give the same run and the same
bag, and the bag writer's bulk path against rosbags' own message-by-message writing.

The cache tests run in subprocesses with ``NUMBA_CACHE_DIR`` in ``tmp_path`` (this process
may hold the compiled kernel bound to the user's cache already).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from excavator_control.messages import bagio, rosmsg
from excavator_control.sim import kernel_cache, offline
from excavator_control.tools.cli import main
from excavator_control.core.params import load_preset

ROOT = Path(__file__).resolve().parent.parent
EXE = Path(sys.executable).parent / 'excavator'


def _env(cache: Path) -> dict[str, str]:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), MPLBACKEND='Agg')
    env.pop('EXCAVATOR_CACHE_DIR', None)
    return env


def _excavator(args: list[str], env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess:
    cmd = [str(EXE)] if EXE.exists() else [sys.executable, '-m', 'excavator_control.tools.cli']
    return subprocess.run(cmd + args, env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=900)


@pytest.fixture(scope='module')
def warm_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ``NUMBA_CACHE_DIR`` holding the compiled single run: a copy of the user's cache of
    this kernel if a warm-up filled it, else compiled there by ``excavator offline --warm``."""
    root = tmp_path_factory.mktemp('numba-warm')
    src = kernel_cache.kernel_cache_dir()
    dst = root / src.relative_to(kernel_cache.cache_dir())
    if kernel_cache.is_warm(src):
        shutil.copytree(src, dst)
    else:
        run = _excavator(['offline', '--warm'], _env(root), root)
        assert run.returncode == 0, run.stdout + run.stderr
    assert kernel_cache.is_warm(dst)
    return root


# -- which kernel -------------------------------------------------------------------------
def test_bad_kernel_names_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match=r"kernel must be one of \['auto', 'compiled', "
                       r"'interpreted'\], got 'fast'"):
        offline.resolve_kernel('fast')
    with pytest.raises(SystemExit, match='2'):
        main(['offline', '--kernel', 'fast', '--no-bag'])
    assert "invalid choice: 'fast'" in capsys.readouterr().err


def test_auto_on_a_cold_cache_runs_interpreted_without_numba(tmp_path: Path) -> None:
    """An empty cache: auto runs the interpreted kernel and says so; neither auto nor
    --kernel interpreted imports numba."""
    cold = tmp_path / 'cold'
    code = ('import sys\n'
            'from excavator_control.tools.cli import main\n'
            'from excavator_control.sim import offline\n'
            'from excavator_control.sim import kernel_cache\n'
            'print("cached", kernel_cache.is_warm())\n'
            'rc = main(["offline", "--kernel", sys.argv[1], "--no-bag",\n'
            '           "--set", "loop.duration=0.5"])\n'
            'print("numba imported", "numba" in sys.modules, "rc", rc)\n')
    for kernel in ('auto', 'interpreted'):
        run = subprocess.run([sys.executable, '-c', code, kernel], env=_env(cold), cwd=tmp_path,
                             capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stdout + run.stderr
        assert 'cached False' in run.stdout
        assert 'on the interpreted kernel' in run.stdout
        assert 'numba imported False rc 0' in run.stdout


@pytest.mark.slow
def test_auto_on_a_warm_cache_loads_the_compiled_kernel_and_compiles_nothing(
        warm_cache: Path, tmp_path: Path) -> None:
    env = dict(_env(warm_cache), NUMBA_DEBUG_CACHE='1')
    code = ('import sys\n'
            'from excavator_control.tools.cli import main\n'
            'rc = main(["offline", "--no-bag", "--set", "loop.duration=0.5", "--set",\n'
            '           "loop.period=0.00002"])\n'                # 25 001 states: long enough
            'import numba.np.arraymath as am\n'
            'print("blas", am._HAVE_BLAS, "scipy.linalg" in sys.modules, "rc", rc)\n')
    run = subprocess.run([sys.executable, '-c', code], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert 'on the compiled kernel (its machine code loaded before, in' in run.stdout
    assert '[cache] data loaded from' in run.stdout
    assert '[cache] data saved' not in run.stdout, 'the single run compiled'
    try:
        import scipy.linalg.cython_blas  # noqa: F401
        has_blas = True
    except ImportError:
        has_blas = False
    # numba's BLAS check passed without running scipy.linalg's __init__
    assert f'blas {has_blas} False rc 0' in run.stdout


def test_a_long_run_on_a_cold_cache_runs_interpreted(tmp_path: Path) -> None:
    """auto takes the compiled kernel only once a warm-up marked its cache: a long run on an
    empty cache would compile for tens of seconds."""
    env = _env(tmp_path / 'cold')
    code = ('import sys\n'
            'from excavator_control.sim import offline\n'
            'print(offline.resolve_kernel("auto", 10 ** 6), offline.resolve_kernel("auto"),\n'
            '      "numba" in sys.modules)\n')
    run = subprocess.run([sys.executable, '-c', code], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.split() == ['interpreted', 'interpreted', 'False']


@pytest.mark.slow
def test_warm_fills_the_cache_auto_looks_for(warm_cache: Path, tmp_path: Path) -> None:
    """``--warm`` on a warm cache loads it, says auto will use it, exits 0."""
    run = _excavator(['offline', '--warm'], _env(warm_cache), tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    assert 'compiled kernel loaded from' in run.stdout
    assert 'excavator offline --kernel auto uses it: True' in run.stdout


def test_the_warm_marker_is_of_this_source_copy_and_python(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A cache is warm for the kernel source, the copy of the package and the Python that
    warmed it: another source is another directory, another copy or Python another marker."""
    monkeypatch.setenv('NUMBA_CACHE_DIR', str(tmp_path))
    assert not kernel_cache.is_warm()
    assert kernel_cache.mark_warm()
    assert kernel_cache.is_warm() and kernel_cache.use_compiled(kernel_cache.AUTO_MIN_STATES)
    assert not kernel_cache.use_compiled(kernel_cache.AUTO_MIN_STATES - 1)
    assert kernel_cache.warm_marker().parent == tmp_path / f'kernel-{kernel_cache.source_key()}'
    monkeypatch.setattr(kernel_cache, 'source_key', lambda: '0' * 16)
    assert not kernel_cache.is_warm()
    monkeypatch.undo()
    monkeypatch.setenv('NUMBA_CACHE_DIR', str(tmp_path))
    monkeypatch.setattr(kernel_cache, '_HERE', tmp_path / 'another' / 'copy')
    assert not kernel_cache.is_warm()
    monkeypatch.setattr(kernel_cache.sys, 'abiflags', 'x', raising=False)
    assert not kernel_cache.is_warm()


def test_a_cache_that_cannot_be_written_is_never_marked_warm(tmp_path: Path) -> None:
    blocker = tmp_path / 'file'
    blocker.write_text('')
    assert not kernel_cache.mark_warm(blocker / 'sub')
    assert not kernel_cache.is_warm(blocker / 'sub')


# -- the same run, the same bag -----------------------------------------------------------
@pytest.mark.slow
def test_both_kernels_write_the_same_bag_byte_for_byte(tmp_path: Path) -> None:
    """--kernel compiled and --kernel interpreted: the same states, the same bag (compiling
    into the user's cache if it is cold)."""
    for kernel in ('compiled', 'interpreted'):
        assert main(['offline', '--kernel', kernel, '--out', str(tmp_path / kernel)]) == 0
    a, b = (tmp_path / k / 'bag' for k in ('compiled', 'interpreted'))
    assert (a / 'bag.mcap').read_bytes() == (b / 'bag.mcap').read_bytes()
    assert (a / 'metadata.yaml').read_text() == (b / 'metadata.yaml').read_text()
    cfg = load_preset('paper_smc')
    log_c, _ = offline.run(cfg, kernel='compiled')
    log_i, _ = offline.run(cfg, kernel='interpreted')
    for f in ('t_ns', 'q', 'qd', 'effort', 'tau', 'q_ref', 'qd_ref', 'qdd_ref', 's',
              'integral', 'switching', 'ks', 'tau_m', 'soil'):
        assert np.array_equal(getattr(log_c, f), getattr(log_i, f)), f


def test_bulk_write_refuses_streams_of_other_lengths(tmp_path: Path) -> None:
    with bagio.BagWriter(tmp_path / 'bag', topics={'a': 'std_msgs/msg/String'}) as bag:
        with pytest.raises(ValueError, match=r'every stream needs 2 messages, got \[1\]'):
            bag.write_interleaved([0, 1], [('a', [b''])])


def test_sqlite3_bags_take_the_message_by_message_path(tmp_path: Path) -> None:
    from excavator_control.analysis.reader import load_run
    cfg = load_preset('paper_smc', {'loop.duration': 0.2})
    log, plan = offline.simulate(cfg)
    bag = offline.write_bag(tmp_path / 'bag', cfg, log, plan, storage='sqlite3')
    run = load_run(bag)
    for f in ('t_ns', 'q', 'qd', 'effort', 'tau', 's', 'soil'):
        np.testing.assert_array_equal(getattr(run, f), getattr(log, f), err_msg=f)


def test_the_bag_types_are_rosbags_jazzy_store() -> None:
    """excavator_control/bag_types.py is rosbags' code for the bag's types, current; the store
    made of it gives the message definitions and hashes of the whole Jazzy store."""
    path = Path(bagio.bag_types.__file__)
    assert path.read_text() == bagio.bag_types_source(), (
        f'regenerate {path.name}: python -c "from excavator_control.messages import bagio; '
        f'open({str(path)!r}, \'w\').write(bagio.bag_types_source())"')
    full = bagio.TYPESTORE
    for t in bagio.WRITE_TYPES:
        assert rosmsg.store_for(t) is bagio.WRITE_STORE
        assert bagio.WRITE_STORE.generate_msgdef(t, ros_version=2) == full.generate_msgdef(
            t, ros_version=2), t
        assert bagio.WRITE_STORE.hash_rihs01(t) == full.hash_rihs01(t), t
    assert rosmsg.store_for('geometry_msgs/msg/Pose') is full


def test_writing_a_bag_imports_no_whole_type_store(tmp_path: Path) -> None:
    code = ('import sys\n'
            'from excavator_control.tools.cli import main\n'
            'rc = main(["offline", "--kernel", "interpreted", "--out", sys.argv[1],\n'
            '           "--set", "loop.duration=0.2"])\n'
            'stores = [m for m in sys.modules if m.startswith("rosbags.typesys.stores.")]\n'
            'print("rc", rc, stores)\n')
    run = subprocess.run([sys.executable, '-c', code, str(tmp_path / 'run')], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert 'rc 0 []' in run.stdout
    from excavator_control.analysis.reader import load_run
    assert len(load_run(tmp_path / 'run' / 'bag')) == 201
