"""i2p-rec map-verify: check every byte of a map (what a load samples)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = 'check every file of a map against its sha256 and every row (a load checks sizes and a cheap checksum)'
DESCRIPTION = """\
A map loads with a cheap check (every file's size; the whole sha256 of files up to 64 MiB and a
sampled checksum beyond; the rows' content in full up to 256 MiB of descriptors, sampled beyond), so
a million-row map starts in seconds. map-verify reads every byte: each file's sha256, every row
finite and unit-norm, every quaternion unit, the index's size. Run it after copying a map to a robot.

Prints one JSON line (map, rows, dim, files, bytes, index, ok) and exits 0, or names the first bad
file in one line and exits 2.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--map', required=True, type=Path, help='map directory')


def run(args: argparse.Namespace) -> int:
    from ...map import verify_map

    print(json.dumps(verify_map(args.map)))
    return 0
