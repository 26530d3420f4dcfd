"""The compiled kernel's cache, in one place: where numba keeps its machine code, the key of
the kernel's source, and whether a warm-up has filled it (a marker this package writes), all
without importing numba, so that a single run chooses the compiled kernel only when loading
it compiles nothing."""
from __future__ import annotations

import hashlib
import os
import sys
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


def configure_numba() -> Path:
    """Point numba's cache (``numba.config.CACHE_DIR``) at :func:`kernel_cache_dir`, before
    the compiled module defines its functions; returns that directory."""
    import numba
    where = kernel_cache_dir()
    where.mkdir(parents=True, exist_ok=True)
    numba.config.CACHE_DIR = str(where)
    return where


def warm_marker(cache: Path | None = None) -> Path:
    """The file :func:`mark_warm` writes in the cache of this kernel (``cache``, default
    :func:`kernel_cache_dir`): one per installed copy of the package (numba keeps one cache
    per source file's path) and per Python version (and one per kernel source and numba
    version, by the directory)."""
    where = kernel_cache_dir() if cache is None else Path(cache)
    pkg = hashlib.sha1(str(_HERE).encode()).hexdigest()[:16]
    tag = f'py{sys.version_info[0]}{sys.version_info[1]}{getattr(sys, "abiflags", "")}'
    return where / f'warm-{pkg}-{tag}'


def is_warm(cache: Path | None = None) -> bool:
    """True once a warm-up of this kernel has run to the end in this cache
    (:func:`mark_warm`): loading the single run's machine code then compiles nothing. Not
    checked: the CPU (a cache copied from another CPU model loads nothing, and numba
    compiles)."""
    return warm_marker(cache).is_file()


def mark_warm(cache: Path | None = None) -> bool:
    """Record that the warm-up has compiled (or loaded) the single run's machine code into
    the cache; False if the marker cannot be written (then the cache could not be either)."""
    marker = warm_marker(cache)
    tmp = marker.with_name(f'{marker.name}.{os.getpid()}.tmp')
    try:
        marker.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(f'{source_key()}\n')
        os.replace(tmp, marker)
    except OSError:
        return False
    return True


def use_compiled(states: int | None = None) -> bool:
    """``--kernel auto``'s choice: the compiled kernel if :func:`is_warm` and the run has at
    least :data:`AUTO_MIN_STATES` ``states`` (None: any length)."""
    return (states is None or states >= AUTO_MIN_STATES) and is_warm()
