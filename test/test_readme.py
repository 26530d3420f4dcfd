"""The README is true: ≤ 250 lines, no development history, every file it links exists, and
every ``excavator`` and ``make`` command it names is accepted by the real CLI / Makefile
(parsed by the same argparse parser that runs it; a few cheap ones are run)."""
from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / 'README.md'
TEXT = README.read_text()
BIN = Path(sys.executable).parent


def _commands(tool: str) -> list[str]:
    """Every ``tool ...`` line of the README's code blocks and inline code, comments cut."""
    out = []
    for block in re.findall(r'```(?:bash|sh)?\n(.*?)```', TEXT, flags=re.S):
        for line in block.splitlines():
            line = line.split(' #')[0].strip()
            if line.startswith(tool + ' '):
                out.append(line)
    for code in re.findall(r'`([^`\n]+)`', TEXT):
        if code.startswith(tool + ' ') and '...' not in code and '|' not in code:
            out.append(code.split(' #')[0].strip())
    return sorted(set(out))


def test_short_and_without_history():
    lines = TEXT.splitlines()
    assert len(lines) <= 250, f'{len(lines)} lines'
    bad = re.findall(r'(?i)\b(session \d|this session|earlier session|used to|formerly|'
                     r'no longer|before this change)\b', TEXT)
    assert not bad, bad


def test_every_linked_file_exists():
    links = re.findall(r'\]\(([^)#]+)(?:#[^)]*)?\)', TEXT)
    assert links
    missing = [ln for ln in links if not ln.startswith('http') and not (ROOT / ln).exists()]
    assert not missing, missing


EXCAVATOR = _commands('excavator')


def test_the_readme_names_the_commands():
    assert len(EXCAVATOR) >= 8, EXCAVATOR
    assert any(c.startswith('excavator run') for c in EXCAVATOR)


@pytest.mark.parametrize('line', EXCAVATOR)
def test_every_excavator_command_parses(line):
    from excavator_control.tools.cli import build_parser
    argv = shlex.split(line)[1:]
    for cut in ('>', '|'):
        argv = argv[:argv.index(cut)] if cut in argv else argv
    try:
        build_parser(argv).parse_args(argv)
    except SystemExit as exc:
        raise AssertionError(f'the CLI refuses {line!r}') from exc


def test_every_make_target_exists():
    targets = {m.split()[1] for m in _commands('make')}
    assert {'demo', 'test'} <= targets
    rules = set(re.findall(r'^([a-z][\w-]*):', (ROOT / 'Makefile').read_text(), flags=re.M))
    assert targets <= rules, targets - rules


@pytest.mark.parametrize('line', [c for c in EXCAVATOR
                                  if c.split()[1] in ('params', 'bag', 'sweep', 'targets')
                                  and '--help' in c or c.startswith('excavator params')])
def test_cheap_commands_run(line):
    argv = [a for a in shlex.split(line) if a != '>']
    if '>' in line:
        argv = shlex.split(line.split('>')[0])
    run = subprocess.run([str(BIN / 'excavator'), *argv[1:]], capture_output=True, text=True,
                         timeout=60, cwd=ROOT)
    assert run.returncode == 0, run.stderr
