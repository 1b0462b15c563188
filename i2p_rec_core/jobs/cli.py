"""``i2p-rec``: one command line with a subcommand per job.

Each subcommand lives in its own module with ``HELP`` (one line), ``DESCRIPTION``,
``add_arguments(parser)`` and ``run(args) -> int`` (``kitti2bag``'s is :mod:`msg_tools.kitti2bag`, which
also runs on its own as ``python -m msg_tools.kitti2bag``); heavy imports (torch, rosbags) happen
inside ``run`` so ``--help`` stays fast. Errors the project raises on purpose
(:class:`I2PRecError`) end the command with one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import run_command

__all__ = ['COMMANDS', 'build_parser', 'main']

#: subcommand -> module implementing it
COMMANDS: dict[str, str] = {
    'depth-eval': 'i2p_rec_core.jobs.commands.depth_eval',
    'bev': 'i2p_rec_core.jobs.commands.bev_view',
    'synth': 'i2p_rec_core.jobs.commands.synth',
    'build-map': 'i2p_rec_core.jobs.commands.build_map',
    'map-index': 'i2p_rec_core.jobs.commands.map_index',
    'map-merge': 'i2p_rec_core.jobs.commands.map_merge',
    'map-verify': 'i2p_rec_core.jobs.commands.map_verify',
    'localize': 'i2p_rec_core.jobs.commands.localize',
    'kitti2bag': 'msg_tools.kitti2bag',
    'replay': 'i2p_rec_core.jobs.commands.replay',
    'train': 'i2p_rec_core.jobs.commands.train',
    'fuse-grid': 'i2p_rec_core.jobs.commands.fuse_grid',
    'ensemble': 'i2p_rec_core.jobs.commands.ensemble',
    'evaluate': 'i2p_rec_core.jobs.commands.evaluate',
    'paper-table': 'i2p_rec_core.jobs.commands.paper_table',
    'compare': 'i2p_rec_core.jobs.commands.compare',
    'train-depth': 'i2p_rec_core.jobs.commands.train_depth',
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='i2p-rec',
        description='I2P-Rec: recognise camera images on LiDAR point-cloud maps through BEV projections.',
    )
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(
            name, help=module.HELP, description=module.DESCRIPTION,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return run_command(f'i2p-rec {args.command}', lambda: args._run(args))


if __name__ == '__main__':
    sys.exit(main())
