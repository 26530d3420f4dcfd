"""The ``excavator`` command: one entry point, one module per sub-command.

Sub-commands are looked up lazily so that ``excavator analyze`` needs no rclpy
and start-up stays short.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from ..core.params import ParameterError

#: sub-command -> (module, help). Each module has ``add_arguments(parser)`` and ``run(args)``.
COMMANDS: dict[str, tuple[str, str]] = {
    'offline': ('excavator_control.tools.offline_cli',
                'run planner+controller+plant in one process and record the run as a bag'),
    'params': ('excavator_control.tools.offline_cli', 'print the full configuration of a preset'),
    'run': ('excavator_control.tools.launcher', 'run planner, controller, plant and recorder as '
            'separate processes over DDS'),
    'demo': ('excavator_control.tools.launcher',
             'the main job: paper_smc and paper_asmc over DDS, '
             'recorded, and the comparison report'),
    'analyze': ('excavator_control.analysis.cli', 'metrics, figures and a report from bags'),
    'animate': ('excavator_control.analysis.animate', 'an animation of the arm at work from '
                'bags, side by side (GIF, MP4)'),
    'bag': ('excavator_control.messages.bagtools', 'bag utilities (recover a killed recording)'),
    'sweep': ('excavator_control.tools.sweep', 'Monte Carlo robustness sweep of the controllers'),
    'targets': ('excavator_control.tools.targets', 'improved_asmc vs paper_smc targets at several '
                'control periods, as one table'),
    'bridge': ('excavator_control.tools.bridge_check', "a machine's bridge: check it against the "
               'contract (docs/BRIDGE.md); arm, disarm, emergency stop'),
}


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='excavator', description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')
    wanted = argv[0] if argv and argv[0] in COMMANDS else None
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_)
        if name == wanted:
            mod = importlib.import_module(module)
            getattr(mod, f'add_{name}_arguments', getattr(mod, 'add_arguments', None))(p)
            p.set_defaults(_run=getattr(mod, f'run_{name}', getattr(mod, 'run', None)))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(argv).parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except (ParameterError, ValueError, FileNotFoundError) as exc:
        print(f'excavator {args.command}: error: {exc}', file=sys.stderr)
        return 2


def console() -> None:
    """The ``excavator`` console script."""
    sys.exit(main())


if __name__ == '__main__':
    console()
