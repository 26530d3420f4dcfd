"""``excavator offline`` and ``excavator params``."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .params import load_preset, parse_set


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--preset', default='paper_smc',
                   help='preset name in config/ or a path to a YAML file (default paper_smc)')
    p.add_argument('--set', action='append', metavar='KEY=VALUE', default=[],
                   help='override a parameter, e.g. --set controller.kp=[50,50,50] '
                   '--set loop.period=0.002 (repeatable)')


def add_offline_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument('--out', type=Path, default=None,
                   help='output directory (default runs/offline-<preset>); the bag is <out>/bag')
    p.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap')
    p.add_argument('--no-bag', action='store_true', help='simulate only, write no bag')


def run_offline(args: argparse.Namespace) -> int:
    from .offline import simulate, summary, write_bag
    cfg = load_preset(args.preset, parse_set(args.set))
    t0 = time.perf_counter()
    log, plan = simulate(cfg)
    t1 = time.perf_counter()
    err = ', '.join(f'{j} {e:.4g}' for j, e in zip(cfg.controller.joints, plan.fit_error))
    print(f'preset {cfg.preset}: fifth-order fit max approximation error [rad]: {err}')
    print(summary(log, cfg))
    print(f'simulated {len(log.t_ns)} steps in {t1 - t0:.3f} s')
    if not args.no_bag:
        out = args.out or Path('runs') / f'offline-{cfg.preset}'
        out.mkdir(parents=True, exist_ok=True)
        bag = out / 'bag'
        if bag.exists():
            print(f'excavator offline: error: {bag} exists; choose another --out', file=sys.stderr)
            return 2
        (out / 'config.yaml').write_text(cfg.to_ros_yaml())
        write_bag(bag, cfg, log, plan, args.storage)
        print(f'bag written to {bag} in {time.perf_counter() - t1:.3f} s')
    return 0


def add_params_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)


def run_params(args: argparse.Namespace) -> int:
    print(load_preset(args.preset, parse_set(args.set)).to_ros_yaml(), end='')
    return 0
