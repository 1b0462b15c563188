"""i2p-rec ensemble: join describers of different BEV windows into one (a distance ensemble)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = 'join BEV networks of different windows into one describer (the distance is their weighted sum)'
DESCRIPTION = """\
Writes an ensemble file: it names the --member checkpoints (descriptor networks, e.g. from train or
fuse-grid) and their shares of the distance. A query is projected into each member's BEV window (one
may cut the ground: train --z-min, fuse-grid --ground-cut) and described by each; the distance to a
map row is the share-weighted sum of the members' squared descriptor distances (their unit
descriptors concatenated, each scaled by the square root of its share), so maps, indexes and the
node work as with one network. The first member is the primary: its window is the BEV a map stores
for the check, the frame gate's and the result's, and its local features are the re-ranking's.

The file holds no weights: it records each member by its path relative to the file, its weights
hash and its window, so keep the files together; a member that changed is refused when loaded.
The shares must be > 0 and sum to 1. Choose them on validation data (docs/design.md, "Two
describers, two windows").

The result is a model for build-map / localize / evaluate / paper-table / place_node (--model).
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--member', action='append', required=True, metavar='FILE:SHARE',
                   help='a descriptor checkpoint and its share of the distance (repeatable, two or more; '
                        'the first is the primary)')
    p.add_argument('--out', required=True, type=Path, help='ensemble file to write')


def parse_member(text: str) -> tuple[Path, float]:
    """'a.pt:0.5' -> (Path('a.pt'), 0.5); ConfigError for anything else."""
    from ...errors import ConfigError

    file, sep, share = text.rpartition(':')
    try:
        value = float(share)
    except ValueError:
        value = None
    if not sep or not file or value is None:
        msg = f'--member must be FILE:SHARE (a checkpoint and a number), got {text!r}'
        raise ConfigError(msg)
    return Path(file), value


def run(args: argparse.Namespace) -> int:
    from ...model.ensemble import load_ensemble, save_ensemble

    members = [parse_member(m) for m in args.member]
    save_ensemble(args.out, [f for f, _ in members], [s for _, s in members])
    model = load_ensemble(args.out)
    print(f'wrote {args.out}: {model!r}, dim {model.dim}, model hash {model.identity()["model_hash"][:12]}')
    return 0
