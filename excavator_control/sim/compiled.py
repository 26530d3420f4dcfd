"""The kernel compiled by numba: :mod:`excavator_control.core.kernel`'s functions, unchanged, as
``@njit`` machine code, and the batch of scenarios over them (``prange``, or one scenario a
call without the GIL, its noise drawn inside: :func:`run_drawn`).

Imported only by the batch (``excavator sweep``, ``bench/bench_batch.py``): the nodes and
single runs evaluate the same functions interpreted, without loading numba.

Compilation: no ``fastmath`` (IEEE semantics: no reassociation, no FMA contraction),
``error_model='numpy'`` (a division by zero gives inf/nan like the interpreted plant's
non-finite state, not an exception); ``sin``/``cos``/``tanh`` call the C library's libm,
as :mod:`math` does. The machine code is cached on disk (:mod:`.kernel_cache`): the first
use on a machine compiles (tens of seconds), later processes load it (about a second);
``batch.warm_kernel`` does either ahead of the first timed use.
"""
from __future__ import annotations

import itertools
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numba
import numpy as np

from ..core import kernel
from .kernel_cache import cache_dir, configure_numba  # noqa: F401 - cache_dir: re-exported


#: the cache of this very kernel (one subdirectory per source version), numba's from here on
CACHE_DIR = configure_numba()

_jit = numba.njit(cache=True, error_model='numpy')
#: the kernel's functions but the whole run are inlined into their callers (numba IR): the
#: run is one machine-code function, without calls that pass arrays and tuples through memory
#: (the same operations in the same order: the same bits, tests)
_jit_inline = numba.njit(cache=True, error_model='numpy', inline='always')
#: the kernel's functions compiled (same code objects, each calling the others compiled)
K = kernel.rebind(kernel.COMPILED, {}, wrap=lambda f: (
    _jit if f.__name__ == 'run_closed_loop' else _jit_inline)(f))
_run_closed_loop = K.run_closed_loop
_predictor_steps = K.predictor_steps
_R_LEN = kernel.R_LEN


@numba.njit(cache=True, nogil=True, error_model='numpy')
def _run_range(i0, i1, p, mn, sn, mp, sp, ap, x0, ref, noise, noisy, h_ns, substeps, max_rate,
               a1, a2, a3, a4, k_rms, k_max, out, rec, states):
    """Scenarios i0 .. i1 − 1, one after the other. The metrics accumulate in an array of
    this call's own and are copied to ``out[i]`` at the end of the run: the rows of ``out``
    of scenarios that run at the same time on other threads share cache lines with it (false
    sharing at every step otherwise)."""
    acc = np.zeros(_R_LEN)
    nd = 0
    for i in range(i0, i1):
        nd = max(nd, int(ap[i, kernel.A_ND]))
    abuf = np.zeros(3 * nd)       # the actuator's delay queue (the longest of these scenarios)
    nu = 0
    for i in range(i0, i1):
        nu = max(nu, _predictor_steps(p[i], h_ns / 1e9))
    ubuf = np.zeros(3 * nu)       # the law's queue of the commands in flight
    for i in range(i0, i1):
        states[i] = _run_closed_loop(p[i], mn, sn[i], mp[i], sp[i], ap[i], x0[i], ref,
                                     noise[i], noisy[i] != 0, h_ns, substeps, max_rate, a1, a2,
                                     a3, a4, k_rms, k_max, abuf, ubuf, acc, rec[i])
        for j in range(_R_LEN):
            out[i, j] = acc[j]


@numba.njit(cache=True, parallel=True, nogil=True, error_model='numpy')
def _run_batch(p, mn, sn, mp, sp, ap, x0, ref, noise, noisy, h_ns, substeps, max_rate, a1, a2,
               a3, a4, k_rms, k_max, out, rec, states):
    for i in numba.prange(x0.shape[0]):
        _run_range(i, i + 1, p, mn, sn, mp, sp, ap, x0, ref, noise, noisy, h_ns, substeps,
                   max_rate, a1, a2, a3, a4, k_rms, k_max, out, rec, states)


def run_batch(p, mn, sn, mp, sp, ap, x0, ref, noise, noisy, h_ns, substeps, max_rate, a1, a2,
              a3, a4, k_rms, k_max, out, rec, states):
    """:func:`kernel.run_closed_loop` of every scenario i (rows ``p[i]``, ``sn[i]``,
    ``mp[i]``, ``sp[i]``, ``ap[i]``, ``x0[i]``, ``noise[i]``, ``noisy[i]``, ``out[i]``,
    ``rec[i]``) in parallel; ``states[i]``: the states it answered. The scenarios are handed
    to the threads one at a time as each becomes free (chunks of 1: a thread that the
    machine's other work slows, or that gets the longer runs, does not hold the others up at
    the end)."""
    prev = numba.set_parallel_chunksize(1)
    try:
        _run_batch(p, mn, sn, mp, sp, ap, x0, ref, noise, noisy, h_ns, substeps, max_rate, a1,
                   a2, a3, a4, k_rms, k_max, out, rec, states)
    finally:
        numba.set_parallel_chunksize(prev)


@numba.njit(cache=True, nogil=True, error_model='numpy')
def run_drawn(gen, std_q, std_qd, nz, p, mn, sn, mp, sp, ap, x0, ref, h_ns, substeps, max_rate,
              a1, a2, a3, a4, k_rms, k_max, out):
    """One scenario (the rows of :func:`run_batch`'s arrays), its sensor noise drawn here
    from ``gen`` (its seed's ``numpy.random.Generator``) into the scratch ``nz`` (n, 6):
    the draws of :func:`batch.draw_noise_into`, in its order and bit for bit (numba's
    Generator is numpy's); ``out``: its metrics (copied at the end). Returns the states it
    answered. Without the GIL: threads of the caller run scenarios side by side."""
    noisy = std_q != 0.0 or std_qd != 0.0
    if noisy:
        n = nz.shape[0]
        for k in range(n):
            for j in range(3):
                nz[k, j] = (gen.standard_normal() + 0.0) * std_q
        for k in range(n):
            for j in range(3):
                nz[k, 3 + j] = (gen.standard_normal() + 0.0) * std_qd
    acc = np.zeros(_R_LEN)
    abuf = np.zeros(3 * int(ap[kernel.A_ND]))
    ubuf = np.zeros(3 * _predictor_steps(p, h_ns / 1e9))
    rec = np.zeros((0, kernel.H_LEN))
    k = _run_closed_loop(p, mn, sn, mp, sp, ap, x0, ref, nz, noisy, h_ns, substeps, max_rate,
                         a1, a2, a3, a4, k_rms, k_max, abuf, ubuf, acc, rec)
    for j in range(_R_LEN):
        out[j] = acc[j]
    return k


def set_threads(n: int | None) -> int:
    """Use ``n`` threads (None: all) for :func:`run_batch`; returns the number in use."""
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS if n is None else
                          max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    return numba.get_num_threads()


@numba.njit(cache=True, nogil=True, error_model='numpy')
def run_batch_serial(p, mn, sn, mp, sp, ap, x0, ref, noise, noisy, h_ns, substeps, max_rate,
                     a1, a2, a3, a4, k_rms, k_max, out, rec, states):
    """:func:`run_batch` on the calling thread, without the GIL (for a Dask worker's threads:
    numba's parallel pool must not be entered from several threads at once)."""
    _run_range(0, x0.shape[0], p, mn, sn, mp, sp, ap, x0, ref, noise, noisy, h_ns, substeps,
               max_rate, a1, a2, a3, a4, k_rms, k_max, out, rec, states)


def run_drawn_all(scenarios: list, rows: tuple, args: tuple, out: np.ndarray,
                  states: np.ndarray, n: int, progress: Callable[[int], None] | None) -> None:
    """:func:`run_drawn` of every scenario on as many threads as numba's (the
    scenarios handed out one at a time as a thread becomes free); ``rows``: (law packs,
    nominal soil packs, plant packs, soil packs, actuator packs, initial states), a row per
    scenario; ``progress`` called after each scenario."""
    pb, sn, mp, sp, ab, x0 = rows
    mn, ref = args[0], args[1]
    rest = args[2:]
    take = itertools.count()            # next() on it is atomic under the GIL
    lock = threading.Lock()

    def work() -> None:
        nz = np.empty((n, 6))
        while True:
            i = next(take)
            if i >= len(scenarios):
                return
            sc = scenarios[i]
            gen = np.random.default_rng(sc.noise_seed)
            states[i] = run_drawn(gen, float(sc.noise_q), float(sc.noise_qd), nz, pb[i], mn,
                                  sn[i], mp[i], sp[i], ab[i], x0[i], ref, *rest, out[i])
            if progress is not None:
                with lock:
                    progress(n)

    threads = max(1, min(numba.get_num_threads(), len(scenarios)))
    with ThreadPoolExecutor(threads) as pool:
        for f in [pool.submit(work) for _ in range(threads)]:
            f.result()
