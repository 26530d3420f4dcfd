"""``excavator offline`` and ``excavator params``."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ..sim import kernel_cache
from ..core.params import load_preset, parse_set


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--preset', default='paper_smc',
                   help='preset name in config/ or a path to a YAML file (default paper_smc)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE', default=[],
                   help='override a parameter, e.g. --set controller.kp=[50,50,50] '
                   '--set loop.period=0.002 (repeatable)')


def add_offline_arguments(p: argparse.ArgumentParser) -> None:
    from ..sim.offline import KERNELS
    add_config_arguments(p)
    p.add_argument('--out', type=Path, default=None,
                   help='output directory (default runs/offline-<preset>); the bag is <out>/bag')
    p.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    p.add_argument('--no-bag', action='store_true', help='simulate only, write no bag')
    p.add_argument('--kernel', choices=KERNELS, default='auto',
                   help='the loop on the compiled kernel (numba) or interpreted, the same run '
                   'bit for bit; auto (default): compiled if --warm has filled its cache '
                   '(a single run never compiles) and the run has at least '
                   f'{kernel_cache.AUTO_MIN_STATES} states (it then repays loading numba), else '
                   'interpreted')
    p.add_argument('--warm', action='store_true',
                   help='only compile (or load) the compiled kernel into its cache, so that '
                   'later runs with --kernel auto use it; no run')


def run_offline(args: argparse.Namespace) -> int:
    from ..sim import offline
    if args.warm:
        return warm()
    cfg = load_preset(args.preset, parse_set(args.set))
    kernel = offline.resolve_kernel(args.kernel, offline.n_steps(cfg) + 1)
    out = bag = None
    if not args.no_bag:
        out = args.out or Path('runs') / f'offline-{cfg.preset}'
        bag = out / 'bag'
        if bag.exists():
            print(f'excavator offline: error: {bag} exists; choose another --out', file=sys.stderr)
            return 2
    # (loading the compiled kernel on a thread beside the plan and the bag's imports made the
    # whole command slower here, measured: the imports on both sides hold the GIL)
    cached = kernel == 'compiled' and kernel_cache.is_warm()
    load = load_compiled() if kernel == 'compiled' else 0.0
    t1 = time.perf_counter()
    plan = offline.build_plan(cfg)
    t_plan = time.perf_counter() - t1
    log, plan = offline.run(cfg, plan, kernel)
    t2 = time.perf_counter()
    err = ', '.join(f'{j} {e:.4g}' for j, e in zip(cfg.controller.joints, plan.fit_error))
    print(f'preset {cfg.preset}: fifth-order fit max approximation error [rad]: {err}')
    print(offline.summary(log, cfg))
    how = ('the interpreted kernel' if kernel == 'interpreted' else
           f'the compiled kernel (its machine code {"loaded" if cached else "compiled"} '
           f'before, in {load:.3f} s)')
    print(f'simulated {len(log.t_ns)} steps in {t2 - t1:.3f} s (plan {t_plan:.3f} s '
          f'included) on {how}')
    if bag is not None:
        t3 = time.perf_counter()
        out.mkdir(parents=True, exist_ok=True)
        (out / 'config.yaml').write_text(cfg.to_ros_yaml())
        offline.write_bag(bag, cfg, log, plan, args.storage)
        print(f'bag written to {bag} in {time.perf_counter() - t3:.3f} s')
    return 0


def load_compiled() -> float:
    """:func:`offline.load_compiled`; returns the seconds it took."""
    from ..sim import offline
    t0 = time.perf_counter()
    offline.load_compiled()
    return time.perf_counter() - t0


def warm() -> int:
    """``excavator offline --warm``: the compiled single run's machine code into the cache."""
    before = kernel_cache.is_warm()
    seconds = load_compiled()
    where = kernel_cache.kernel_cache_dir()
    if kernel_cache.is_warm():
        print(f'compiled kernel {"loaded from" if before else "compiled into"} {where} in '
              f'{seconds:.3f} s; excavator offline --kernel auto uses it: True')
        return 0
    print(f'compiled kernel compiled in {seconds:.3f} s, but its cache {where} could not be '
          'marked warm (can it be written?); excavator offline --kernel auto uses it: False',
          file=sys.stderr)
    return 1


def add_params_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)


def run_params(args: argparse.Namespace) -> int:
    print(load_preset(args.preset, parse_set(args.set)).to_ros_yaml(), end='')
    return 0
