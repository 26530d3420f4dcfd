"""Where the compiled kernel's machine code is cached, and whether it is there, without
importing numba (a single run may then choose the compiled path only when loading it costs
no compilation)."""
from __future__ import annotations

import hashlib
import os
import tempfile
from importlib import metadata
from pathlib import Path

_HERE = Path(__file__).resolve().parent
#: ``auto`` runs the compiled kernel from this many states on: importing numba and loading the
#: machine code costs a fresh process 0.66–0.94 s, the interpreted loop ~0.1 ms a state more
#: than the compiled one (bench/bench_offline.py, 2026-12-17: the 7001-state paper run whole
#: 1.84 s compiled, 1.50 s interpreted); a margin above that break-even of ~9000
AUTO_MIN_STATES = 20_000

#: the sources the machine code is compiled from
SOURCES = (*sorted((_HERE.parent / 'core').glob('kernel*.py')), _HERE / 'compiled.py')


def cache_dir() -> Path:
    """Where the machine code is cached: ``$NUMBA_CACHE_DIR`` if set, else
    ``$EXCAVATOR_CACHE_DIR/numba``, else ``$XDG_CACHE_HOME`` (or ``~/.cache``)
    ``/excavator_control/numba``; the first of these that can be written, else a directory
    in the system's temporary directory. Independent of where the package is installed (a
    venv, a colcon install tree, a CI checkout)."""
    env = os.environ.get('NUMBA_CACHE_DIR')
    cands = [Path(env)] if env else []
    if os.environ.get('EXCAVATOR_CACHE_DIR'):
        cands.append(Path(os.environ['EXCAVATOR_CACHE_DIR']) / 'numba')
    xdg = os.environ.get('XDG_CACHE_HOME') or str(Path.home() / '.cache')
    cands.append(Path(xdg) / 'excavator_control' / 'numba')
    cands.append(Path(tempfile.gettempdir()) / f'excavator_control-numba-{os.getuid()}')
    for c in cands:
        try:
            c.mkdir(parents=True, exist_ok=True)
            if os.access(c, os.W_OK):
                return c
        except OSError:
            continue
    return cands[-1]


def source_key() -> str:
    """A hash of the kernel's and the compiled module's source and of numba's version: numba
    keys a cached function on its own file only, so machine code of an older kernel.py
    would load silently otherwise."""
    h = hashlib.sha256()
    for src in SOURCES:
        h.update(src.read_bytes())
    h.update(metadata.version('numba').encode())
    return h.hexdigest()[:16]


def kernel_cache_dir() -> Path:
    """The cache of this very kernel (one subdirectory per source version)."""
    return cache_dir() / f'kernel-{source_key()}'
