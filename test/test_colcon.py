"""The ``ros2 run`` path: build the package with colcon into a workspace in tmp_path, source
its ``setup.bash`` and close a short lockstep loop with the install tree's executables
(``lib/excavator_control/<node>``: what ``ros2 run excavator_control <node>`` starts), one
process per node, configured by one ``excavator params`` file."""
from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rosfixtures import node_env

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent

pytestmark = [pytest.mark.dds, pytest.mark.slow]


def _sourced(ws: Path, command: str) -> list[str]:
    return ['bash', '-c', f'source {shlex.quote(str(ws / "install" / "setup.bash"))} && '
            f'{command}']


def test_colcon_build_then_the_nodes_of_the_install_tree_close_the_loop(procs, tmp_path):  # noqa: E501
    colcon = shutil.which('colcon', path=str(BIN))
    assert colcon, f'colcon is not installed in {BIN} (requirements-test.txt)'
    ws = tmp_path / 'ws'
    (ws / 'src').mkdir(parents=True)
    (ws / 'src' / 'excavator_control').symlink_to(ROOT)
    env = node_env(tmp_path)
    env['PATH'] = f'{BIN}:{env["PATH"]}'
    build = subprocess.run([colcon, 'build', '--base-paths', 'src'], cwd=ws, env=env,
                           capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    lib = ws / 'install' / 'excavator_control' / 'lib' / 'excavator_control'
    for exe in ('planner', 'controller', 'plant', 'recorder', 'excavator'):
        assert (lib / exe).is_file(), f'{exe} not installed in {lib}'
    share = ws / 'install' / 'excavator_control' / 'share' / 'excavator_control'
    assert (share / 'package.xml').is_file() and (share / 'config' / 'paper_smc.yaml').is_file()
    where = subprocess.run(_sourced(ws, f'{shlex.quote(sys.executable)} -c "import '
                                        'excavator_control; print(excavator_control.__file__)"'),
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert str(ws / 'install') in where.stdout, where.stdout + where.stderr
    params = tmp_path / 'params.yaml'
    made = subprocess.run(_sourced(ws, f'{lib / "excavator"} params --preset paper_smc --set '
                                       f'loop.duration=0.5 > {params}'),
                          env=env, capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    nodes = {name: procs.start(name, _sourced(ws, f'exec {lib / name} --ros-args '
                                                  f'--params-file {params}'))
             for name in ('planner', 'controller', 'plant')}
    assert nodes['plant'].wait(120) == 0, nodes['plant'].text()[-3000:]
    done = nodes['plant'].json_line('plant: done ')
    assert done['status'] == 'ok' and done['steps'] == 500 and done['mode'] == 'lockstep'
