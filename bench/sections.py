"""docs/BENCHMARKS.md: one section per bench script, between ``<!-- mark -->`` and
``<!-- /mark -->``; the rest of the file is left as it is."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS = ROOT / 'docs' / 'BENCHMARKS.md'


def commit() -> str:
    """The checkout's commit, short ('?' outside git): what a figure was measured at."""
    return subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT,
                          capture_output=True, text=True).stdout.strip() or '?'


def markers(mark: str) -> tuple[str, str]:
    return f'<!-- {mark} -->', f'<!-- /{mark} -->'


def read_section(mark: str, path: Path = BENCHMARKS) -> str:
    """The current body of section ``mark`` ('' if there is none)."""
    start, end = markers(mark)
    text = path.read_text() if path.exists() else ''
    if start in text and end in text:
        return text[text.index(start) + len(start):text.index(end)].strip('\n')
    return ''


def write_section(mark: str, body: str, path: Path = BENCHMARKS) -> Path:
    """Replace section ``mark`` with ``body`` (or append it); written atomically."""
    start, end = markers(mark)
    text = path.read_text() if path.exists() else '# Benchmarks\n'
    block = f'{start}\n{body.rstrip()}\n{end}'
    if start in text and end in text:
        text = text[:text.index(start)] + block + text[text.index(end) + len(end):]
    else:
        text = text.rstrip() + '\n\n' + block + '\n'
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix('.md.tmp')
    tmp.write_text(text)
    os.replace(tmp, path)
    return path
