"""i2p-rec map-index: build (or drop) a map's persisted FAISS index."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

HELP = "build a map's persisted FAISS index (searched by localize, evaluate, replay and place_node)"
DESCRIPTION = """\
Builds a FAISS index over the map's descriptors and stores it in the map directory (index-XXXX.faiss,
recorded in schema.json with its kind and parameters). The Localizer, the CLI (--index map, the
default) and place_node (parameter index: map) then search through it instead of over every row.

--kind auto (the default) keeps an exact index below 50,000 rows (an exact scan is a few ms there)
and above builds IVF with 8-bit scalar-quantised rows (a quarter of the float32 rows' memory) whose
first --rerank (100) candidates are re-ranked by their exact distance on the map's own rows, which
stay memory-mapped: only those rows are read. For a map of 9216-D rows, first make the rows compact
(build-map --pca-dim 256). The map is changed atomically: the schema names the new index only once it
is complete. --backend none drops the index (searches become exact again).

Prints one JSON line: rows, dim, kind, params, rerank, index_bytes, build_s.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--map', required=True, type=Path, help='map directory (build-map output)')
    p.add_argument('--backend', default='faiss', choices=('faiss', 'none'),
                   help='faiss: build and store an index; none: drop the stored one (default: %(default)s)')
    p.add_argument('--kind', default='auto', choices=('auto', 'flat', 'ivf', 'ivfsq', 'hnsw'),
                   help='FAISS index kind (default: %(default)s = flat below 50,000 rows, ivfsq above)')
    p.add_argument('--nlist', type=int, default=None, help='IVF cells (default: sqrt(rows))')
    p.add_argument('--nprobe', type=int, default=16, help='IVF cells visited per query (default: %(default)s)')
    p.add_argument('--rerank', type=int, default=None,
                   help='candidates re-ranked exactly on the map rows (default: 100 for ivfsq, 0 otherwise)')
    p.add_argument('--seed', type=int, default=0, help='k-means seed (default: %(default)s)')


def run(args: argparse.Namespace) -> int:
    from ...errors import ConfigError
    from ...map import add_index, remove_index

    if args.backend == 'none':
        dropped = remove_index(args.map)
        print(json.dumps({'map': str(args.map), 'dropped': dropped}))
        return 0
    for name in ('nlist', 'nprobe'):
        v = getattr(args, name)
        if v is not None and v < 1:
            msg = f'--{name} must be >= 1, got {v}'
            raise ConfigError(msg)
    t0 = time.perf_counter()
    index = add_index(args.map, args.kind, rerank=args.rerank, nlist=args.nlist, nprobe=args.nprobe,
                      seed=args.seed)
    print(json.dumps({'map': str(args.map), 'rows': index.count, 'dim': index.dim, 'kind': index.kind,
                      'params': index.params, 'rerank': index.rerank, 'index_bytes': index.memory_bytes(),
                      'build_s': round(time.perf_counter() - t0, 3)}))
    return 0
