"""i2p-rec map-merge: one map of several, without re-encoding."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

HELP = 'merge maps built with the same describer into one (no re-encoding; each row keeps its source)'
DESCRIPTION = """\
Concatenates the rows (descriptors, poses, stamps, frames, views, BEVs) of two or more maps into a new
map directory. The maps must share the describer (kind, config and weights hash), its PCA-whitening,
the descriptor dtype, the BEV and crop settings, the camera mount, the views and whether BEVs are
kept: the first that differs is named in one line (exit 2). Each row keeps where it came from
(sources.npy and the schema's sources: each merged map's source record). The output has no index:
run i2p-rec map-index on it. Nothing is re-encoded, so merging costs a copy of the rows.

A map of PCA-whitened rows can only be merged with maps of the same PCA: build the later maps with
build-map --pca-from FIRST_MAP.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('maps', nargs='+', type=Path, metavar='MAP', help='map directories to merge (two or more)')
    p.add_argument('--out', required=True, type=Path, help='the merged map directory to write')
    p.add_argument('--overwrite', action='store_true', help='replace --out if it is a map')


def run(args: argparse.Namespace) -> int:
    from ...map import MapDatabase, merge_maps

    out = merge_maps(args.maps, args.out, overwrite=args.overwrite)
    db = MapDatabase.load(out)
    print(json.dumps({'map': str(out), 'rows': len(db), 'sources': len(db.schema['sources'])}))
    return 0
