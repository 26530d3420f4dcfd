"""The numeric core imports no rclpy and never reads a clock (time is always an argument)."""
from __future__ import annotations

import ast
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CORE = ('excavator_control.params', 'excavator_control.model', 'excavator_control.kinematics',
        'excavator_control.soil', 'excavator_control.trajectory', 'excavator_control.control',
        'excavator_control.loop', 'excavator_control.offline', 'excavator_control.interfaces',
        'excavator_control.bagio', 'excavator_plant.plant')
CLOCKS = {'time', 'time_ns', 'monotonic', 'monotonic_ns', 'perf_counter', 'perf_counter_ns',
          'process_time', 'process_time_ns', 'clock_gettime', 'clock_gettime_ns'}


def _path(module: str) -> Path:
    return ROOT.joinpath(*module.split('.')).with_suffix('.py')


def _run(code: str, tmp_path: Path) -> subprocess.CompletedProcess:
    """Run code in a fresh interpreter with a stand-in rclpy first on the path.

    The stand-in makes any ``import rclpy`` succeed (and show in sys.modules) whether or not
    the real one is installed, so the check below cannot pass just because rclpy is missing.
    """
    fake = tmp_path / 'fake'
    (fake / 'rclpy').mkdir(parents=True, exist_ok=True)
    (fake / 'rclpy' / '__init__.py').write_text('FAKE = True\n')
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(fake), str(ROOT)] +
                                        ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    return subprocess.run([sys.executable, '-c', code], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=60)


def test_core_files_exist() -> None:
    for m in CORE:
        assert _path(m).is_file(), m


def test_import_core_without_rclpy(tmp_path: Path) -> None:
    code = ('import importlib, sys\n'
            f'for m in {CORE!r}:\n'
            '    importlib.import_module(m)\n'
            "bad = sorted(k for k in sys.modules if k == 'rclpy' or k.startswith('rclpy.'))\n"
            'print(len(sys.modules), bad)\n'
            "sys.exit(1 if bad else 0)\n")
    r = _run(code, tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().endswith('[]')


def test_rclpy_detection_works(tmp_path: Path) -> None:
    """Positive control: importing rclpy in the same set-up does show in sys.modules."""
    r = _run("import sys, rclpy\nprint('rclpy' in sys.modules, getattr(rclpy, 'FAKE', False))",
             tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ['True', 'True']


def _imports(tree: ast.AST) -> list[str]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
    return out


def _clock_uses(tree: ast.AST) -> list[str]:
    """time.<clock> attribute uses, ``from time import <clock>`` and aliased ``import time``."""
    time_names = {'time'}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            time_names |= {a.asname for a in node.names if a.name == 'time' and a.asname}
    found = []
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and node.attr in CLOCKS
                and isinstance(node.value, ast.Name) and node.value.id in time_names):
            found.append(f'{node.value.id}.{node.attr} (line {node.lineno})')
        elif isinstance(node, ast.ImportFrom) and node.module == 'time':
            found += [f'from time import {a.name} (line {node.lineno})' for a in node.names
                      if a.name in CLOCKS or a.name == '*']
    return found


@pytest.mark.parametrize('module', CORE)
def test_no_rclpy_import_statement(module: str) -> None:
    tree = ast.parse(_path(module).read_text(), filename=str(_path(module)))
    bad = [m for m in _imports(tree) if m == 'rclpy' or m.startswith('rclpy.')]
    assert not bad, f'{module} imports {bad}'


@pytest.mark.parametrize('module', CORE)
def test_no_clock_reads(module: str) -> None:
    tree = ast.parse(_path(module).read_text(), filename=str(_path(module)))
    assert not _clock_uses(tree), f'{module} reads a clock: {_clock_uses(tree)}'


@pytest.mark.parametrize('src, n', [
    ('import time\nt = time.time()\n', 1),
    ('import time as tm\nt = tm.perf_counter()\n', 1),
    ('from time import monotonic\n', 1),
    ('import time\nclock = time.monotonic_ns\n', 1),
    ('import time\ntime.sleep(0)\n', 0),
    ("t = obj.time\n", 0),
])
def test_clock_detector(src: str, n: int) -> None:
    """The static check itself finds clock reads (and only those)."""
    assert len(_clock_uses(ast.parse(src))) == n


def test_rclpy_import_detector() -> None:
    src = 'import os\nimport rclpy.node\nfrom rclpy.qos import QoSProfile\nfrom . import x\n'
    assert _imports(ast.parse(src)) == ['os', 'rclpy.node', 'rclpy.qos']


def test_core_modules_resolve_to_this_tree() -> None:
    for m in CORE:
        spec = importlib.util.find_spec(m)
        assert spec is not None and Path(spec.origin).resolve() == _path(m), m
