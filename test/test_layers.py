"""The package's layers, held by its imports: what each folder may import, no cycles, and a
pure core (no rclpy, no clock reads). Every import counts, also one inside a function."""
from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ('excavator_control', 'excavator_plant')
#: layer of a module (first matching prefix) and its rank: a module may import its own layer
#: and the layers of lower rank only
LAYERS = (('excavator_control.core', 'core', 0),
          ('excavator_control.messages', 'messages', 1),
          ('excavator_plant.plant', 'sim', 2),
          ('excavator_control.sim', 'sim', 2),
          ('excavator_control.analysis', 'analysis', 3),
          ('excavator_plant.node', 'nodes', 4),
          ('excavator_control.nodes', 'nodes', 4),
          ('excavator_control.tools', 'tools', 5))
#: layers that never import rclpy (a stand-in rclpy proves it at run time too)
NO_RCLPY = ('core', 'messages', 'sim', 'analysis')
#: layers that never read a clock: time is an argument
NO_CLOCK = ('core',)
CLOCKS = {'time', 'time_ns', 'monotonic', 'monotonic_ns', 'perf_counter', 'perf_counter_ns',
          'process_time', 'process_time_ns', 'clock_gettime', 'clock_gettime_ns'}


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob('*.py')):
            parts = list(path.relative_to(ROOT).with_suffix('').parts)
            if parts[-1] == '__init__':
                parts.pop()
            out['.'.join(parts)] = path
    return out


MODULES = _modules()


def layer(module: str) -> tuple[str, int] | None:
    for prefix, name, rank in LAYERS:
        if module == prefix or module.startswith(prefix + '.'):
            return name, rank
    return None


def imports(module: str, tree: ast.AST) -> list[tuple[str, int]]:
    """(absolute module, line) of every import in ``tree``; ``from a import b`` gives ``a.b``
    when that is a module of ours, else ``a``."""
    path = MODULES.get(module)
    is_pkg = path is not None and path.name == '__init__.py'
    base = module.split('.') if is_pkg else module.split('.')[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                up = base[:len(base) - node.level + 1]
                mod = '.'.join(up + ([node.module] if node.module else []))
            else:
                mod = node.module or ''
            for a in node.names:
                sub = f'{mod}.{a.name}'
                out.append((sub if sub in MODULES else mod, node.lineno))
    return sorted(out, key=lambda x: x[1])


def _tree(module: str) -> ast.AST:
    return ast.parse(MODULES[module].read_text(), filename=str(MODULES[module]))


def own_imports(module: str) -> list[tuple[str, int]]:
    return [(m, ln) for m, ln in imports(module, _tree(module))
            if m.split('.')[0] in PACKAGES and m in MODULES]


def test_every_module_has_a_layer() -> None:
    missing = [m for m in MODULES if layer(m) is None and m not in PACKAGES]
    assert not missing, f'modules outside every layer: {missing}'


@pytest.mark.parametrize('module', sorted(m for m in MODULES if layer(m)))
def test_imports_only_its_own_and_lower_layers(module: str) -> None:
    name, rank = layer(module)
    bad = [f'{m} ({layer(m)[0]}, line {ln})' for m, ln in own_imports(module)
           if layer(m) and layer(m)[1] > rank]
    assert not bad, f'{module} ({name}) imports a higher layer: {bad}'


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles() -> None:
    graph = {m: {i for i, _ in own_imports(m) if i != m} for m in MODULES}
    # a package's __init__ runs before each of its modules: not an edge of its own
    graph = {m: {i for i in deps if not m.startswith(i + '.')} for m, deps in graph.items()}
    assert not _cycles(graph), f'import cycles: {_cycles(graph)}'


def test_cycle_detector() -> None:
    assert _cycles({'a': {'b'}, 'b': {'c'}, 'c': {'a'}, 'd': {'a'}}) == [['a', 'b', 'c']]
    assert _cycles({'a': {'b'}, 'b': set()}) == []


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


PURE = sorted(m for m in MODULES if layer(m) and layer(m)[0] in NO_RCLPY)


@pytest.mark.parametrize('module', PURE)
def test_no_rclpy_import_statement(module: str) -> None:
    bad = [m for m, _ in imports(module, _tree(module)) if m.split('.')[0] == 'rclpy']
    assert not bad, f'{module} imports {bad}'


@pytest.mark.parametrize('module', sorted(m for m in MODULES
                                          if layer(m) and layer(m)[0] in NO_CLOCK))
def test_no_clock_reads(module: str) -> None:
    assert not _clock_uses(_tree(module)), f'{module} reads a clock: {_clock_uses(_tree(module))}'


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


def test_import_detector_resolves_relative_and_function_imports() -> None:
    src = ('import os\nfrom .kernel import terms\nfrom .. import analysis\n'
           'def f():\n    from ..sim import offline\n')
    got = [m for m, _ in imports('excavator_control.core.model', ast.parse(src))]
    assert got == ['os', 'excavator_control.core.kernel', 'excavator_control.analysis',
                   'excavator_control.sim.offline']


def _run(code: str, tmp_path: Path) -> subprocess.CompletedProcess:
    """Run code in a fresh interpreter with a stand-in rclpy first on the path: any
    ``import rclpy`` succeeds and shows in sys.modules whether or not the real one is
    installed, so the check cannot pass just because rclpy is missing."""
    fake = tmp_path / 'fake'
    (fake / 'rclpy').mkdir(parents=True, exist_ok=True)
    (fake / 'rclpy' / '__init__.py').write_text('FAKE = True\n')
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(fake), str(ROOT)] +
                                        ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    return subprocess.run([sys.executable, '-c', code], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120)


def test_pure_layers_import_without_rclpy(tmp_path: Path) -> None:
    code = ('import importlib, sys\n'
            f'for m in {PURE!r}:\n'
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
