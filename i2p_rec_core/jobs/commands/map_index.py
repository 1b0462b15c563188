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

--kind auto (the default) stores no index below 50,000 rows (the exact numpy search is the fastest
there: 0.6 ms at 10,000 x 256 rows) and above builds IVF with 8-bit scalar-quantised rows (a quarter of
the float32 rows' memory), visiting nlist / 16 of its sqrt(rows) cells, whose first --rerank (100)
candidates are re-ranked by their exact distance on the map's own rows, read from disk: only those rows
are read. For a map of 9216-D rows, first make the rows compact (build-map --pca-dim 256). The map is
changed atomically: the schema names the new index only once it is complete. --backend none drops the
index (searches become exact again).

--backend milvus --uri URI puts the map's descriptors (row ids = map rows) into a Milvus collection
and records URI and collection in the map: every robot holding the map directory (poses, BEVs, schema)
then asks that one server for its top rows (place_node index: map or milvus). URI is a Milvus Lite
file (embedded; one machine) or a Milvus server or cluster (http://HOST:19530), the same code.

Prints one JSON line: rows, dim, kind, params, rerank, index_bytes, build_s.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--map', required=True, type=Path, help='map directory (build-map output)')
    p.add_argument('--backend', default='faiss', choices=('faiss', 'milvus', 'none'),
                   help='faiss: build and store an index in the map; milvus: put the descriptors into a Milvus '
                        'collection at --uri; none: drop the stored index (default: %(default)s)')
    p.add_argument('--kind', default='auto', choices=('auto', 'flat', 'ivf', 'ivfsq', 'hnsw', 'ivf_flat'),
                   help='FAISS index kind (default: %(default)s = none below 50,000 rows, ivfsq above); with '
                        '--backend milvus the server\'s index type: flat (auto), ivf_flat or hnsw')
    p.add_argument('--uri', default=None,
                   help='--backend milvus: the Milvus to put the map on, a Milvus Lite file (one machine) or a '
                        'server / cluster URI such as http://HOST:19530 (a fleet); recorded in the map')
    p.add_argument('--collection', default=None,
                   help='--backend milvus: collection name (default: i2p_rec_ + 16 hex digits of the descriptors\' '
                        'sha256)')
    p.add_argument('--overwrite', action='store_true', help='--backend milvus: replace an existing collection')
    p.add_argument('--nlist', type=int, default=None, help='IVF cells (default: sqrt(rows))')
    p.add_argument('--nprobe', type=int, default=None,
                   help='IVF cells visited per query (default: max(16, nlist / 16), 62 at a million rows)')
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
    if args.backend == 'milvus':
        index = add_index(args.map, args.kind, backend='milvus', uri=args.uri, collection=args.collection,
                          overwrite=args.overwrite)
        print(json.dumps({'map': str(args.map), 'rows': index.count, 'dim': index.dim, 'kind': 'milvus',
                          'uri': index.uri, 'collection': index.collection, 'params': index.params,
                          'build_s': round(time.perf_counter() - t0, 3)}))
        return 0
    if args.kind == 'ivf_flat':
        msg = '--kind ivf_flat is a Milvus index type: with --backend faiss, ivf'
        raise ConfigError(msg)
    index = add_index(args.map, args.kind, rerank=args.rerank, nlist=args.nlist, nprobe=args.nprobe,
                      seed=args.seed)
    if index is None:
        print(json.dumps({'map': str(args.map), 'kind': 'exact', 'index_bytes': 0,
                          'note': 'fewer than 50,000 rows: the exact search is the fastest, no index is stored'}))
        return 0
    print(json.dumps({'map': str(args.map), 'rows': index.count, 'dim': index.dim, 'kind': index.kind,
                      'params': index.params, 'rerank': index.rerank, 'index_bytes': index.memory_bytes(),
                      'build_s': round(time.perf_counter() - t0, 3)}))
    return 0
