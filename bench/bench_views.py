"""Query time and map size per view count, at the same number of map scans.

A map of --scans scans stores 1, 2 (the default, 0,180:3.5) or 4 views of each: rows = scans x views. The map here
has random L2-normalised 9216-D descriptors (the default describer's size; search cost does not depend on their
content) and random uint8 BEVs for the BEV check. Each query goes through ``Localizer.localize`` from a BEV (the
default describer with random weights: the same speed as the trained one) with the exact search and the check, so
the table is describe + search + check; the stereo depth step in front of it (about 100 ms for SGBM,
docs/design.md) does not depend on the map. The last column adds that figure to compare whole queries.
Issue 19's targets: query time <= 1.5x the one-view map's at the same scan count; rows <= 4x. The last rows
time the re-ranking by local-feature matches (``--rerank-k``, random int8 local features in the map; counted in
the check column) on the default two-view map: ``2+r10`` is the default query since 2026-12-18 (its lead test
adds nothing to the cost: every one of the first k is scored either way); the rows without ``+r`` are maps
without local features.
Run: .venv/bin/python bench/bench_views.py [--scans 4541] [--repeats 15] [--depth-ms 100]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from i2p_rec_core.bev import BevConfig
from i2p_rec_core.localizer import Localizer, Query
from i2p_rec_core.map import MapDatabase
from i2p_rec_core.model.checkpoint import load_describer
from i2p_rec_core.retrieval.check import VerifyConfig


def random_map(scans: int, views: int, describer, rng: np.random.Generator, local: bool = False) -> MapDatabase:
    n = scans * views
    desc = rng.normal(size=(n, describer.dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, 0, 3] = np.repeat(np.arange(scans) * 1.0, views)
    bevs = (rng.random((n, *BevConfig().shape)) ** 8 * 255).astype(np.uint8)
    return MapDatabase(desc, poses, np.repeat(np.arange(scans) * 0.1, views), np.repeat(np.arange(scans), views),
                       {'descriptor': describer.identity(), 'views': [[360.0 * k / views, 0.0] for k in range(views)]},
                       bevs=bevs, view_yaw=np.tile(np.arange(views) * 2 * np.pi / views, scans),
                       local=rng.integers(-127, 128, size=(n, 16, 16, 128), dtype=np.int8) if local else None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--scans', type=int, default=4541, help='map scans (default: KITTI 00\'s 4,541)')
    ap.add_argument('--repeats', type=int, default=15)
    ap.add_argument('--depth-ms', type=float, default=100.0, help='stereo depth time added in the last column')
    args = ap.parse_args()
    describer = load_describer('default')
    rng = np.random.default_rng(0)
    bev = (rng.random(BevConfig().shape) ** 8).astype(np.float32)
    print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; {args.scans} scans; '
          f'ms per query, median of {args.repeats}')
    print(f'  {"views":>5} {"rows":>7} {"MB":>6} {"describe":>9} {"search":>7} {"check":>6} {"total":>6} '
          f'{"ratio":>6} {"with depth":>11} {"ratio":>6}')
    base = None
    for views, rerank in ((1, 0), (2, 0), (4, 0), (2, 10), (2, 20)):
        db = random_map(args.scans, views, describer, rng, local=rerank > 0)
        loc = Localizer(db, describer, top_k=10, verify=VerifyConfig(rerank_k=rerank))
        stages: dict[str, list[float]] = {}
        for r in range(args.repeats + 2):
            t = time.perf_counter()
            res = loc.localize(Query.from_bev(bev))
            total = 1e3 * (time.perf_counter() - t)
            if r >= 2:  # warm-up
                for k in ('descriptor', 'search', 'check'):
                    stages.setdefault(k, []).append(res.timing_ms.get(k, 0.0))
                stages.setdefault('total', []).append(total)
        med = {k: float(np.median(v)) for k, v in stages.items()}
        base = base or med['total']
        mb = (db.descriptors.nbytes + db.bevs.nbytes + (0 if db.local is None else db.local.nbytes)) / 2**20
        with_depth = med['total'] + args.depth_ms
        label = f'{views}' if not rerank else f'{views}+r{rerank}'
        print(f'  {label:>5} {len(db):>7} {mb:>6.0f} {med["descriptor"]:>9.1f} {med["search"]:>7.1f} '
              f'{med["check"]:>6.1f} {med["total"]:>6.1f} {med["total"] / base:>6.2f} {with_depth:>11.1f} '
              f'{with_depth / (base + args.depth_ms):>6.2f}', flush=True)


if __name__ == '__main__':
    main()
