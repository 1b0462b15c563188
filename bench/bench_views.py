"""Query time and map size per view count, at the same number of map scans, and per describer.

A map of --scans scans stores 1, 2 (the default, 0,180:3.5) or 4 views of each: rows = scans x views. The map here
has random L2-normalised descriptors of the describer's size (search cost does not depend on their content) and
random uint8 BEVs for the BEV check. Each query goes through ``Localizer.localize`` from a ready depth map (a
KITTI-sized camera looking down a street: ground 1.65 m below, walls 8 m to each side) with the exact search and
the check, so the table is cloud + BEV + describe + search + check; the stereo depth step in front of it (about
100 ms for SGBM, docs/design.md) does not depend on the map or the describer. The last column adds that figure to
compare whole queries. Every ratio is to the first row: the fused v7 network (i2p_fused_bev.pt) on a map of one
view, the query of before issue 19. Issue 19's targets: query time <= 1.5x that at the same scan count; rows <=
4x. The rows ``2+r10`` / ``2+r20`` time the re-ranking by local-feature matches (``--rerank-k``, random int8 local
features in the map; counted in the check column) on the two-view map; ``2+r10`` is the default query since
2026-12-18 (its lead test adds nothing to the cost: every one of the first k is scored either way). The last row
is the same query with --model (default: the shipped default describer; an ensemble projects the query into each
of its windows and describes it with each member, docs/design.md, "Two describers, two windows"), handed the depth as
`sgbm` hands it since 2026-12-24: its leftmost ``band_columns`` (96) left out of the BEV check's query BEV
(docs/design.md, "Q"). Below it, when the map is large enough for build-map to whiten it (1,792 rows or more,
docs/design.md, "W4"), the same query on that map: rows of 256 dimensions, the query through the map's PCA.
The rows are timed in turn, a round at a time, so a machine that slows down slows every row alike. The stereo depth
added in the "with depth" columns is timed in the same rounds on the KITTI sample (found as the demo finds it; one
of five pairs a round, the two estimators in turn): `sgbm` as it was before issue 19 (the band masked) for the
rows of v7, `sgbm` as it is (the band matched) for the default's row, so the last ratio is the whole query of today
against the whole query of before on this machine. Without the sample, or with --depth-ms, a fixed figure is added
to every row.
Run: .venv/bin/python bench/bench_views.py [--scans 4541] [--repeats 15] [--depth-ms MS] [--model FILE]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from i2p_rec_core.bev import BevConfig
from i2p_rec_core.calib import CameraModel
from i2p_rec_core.depth import SgbmConfig, SgbmDepth
from i2p_rec_core.jobs.demo import find_kitti
from i2p_rec_core.localizer import Localizer, Query
from i2p_rec_core.map import MapDatabase
from i2p_rec_core.mapping import AUTO_WHITEN_POWER, auto_whitening
from i2p_rec_core.model.checkpoint import DEFAULT_MODEL_PATH, load_describer
from i2p_rec_core.retrieval.check import VerifyConfig
from i2p_rec_core.retrieval.search import PcaWhitening


def street_depth(rng: np.random.Generator) -> tuple[np.ndarray, CameraModel]:
    """A depth map of a KITTI-sized camera (1241 x 376, f 718.9 px) looking down a street, 1 % noise."""
    K = np.array([[718.856, 0.0, 607.19], [0.0, 718.856, 185.22], [0.0, 0.0, 1.0]])
    camera = CameraModel(K, 1241, 376, 0.54)
    v, u = np.mgrid[0:376, 0:1241]
    rx, ry = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    with np.errstate(divide='ignore'):
        ground = np.where(ry > 0, 1.65 / ry, np.inf)
        wall = np.where(rx != 0, 8.0 / np.abs(rx), np.inf)
    depth = np.minimum(np.minimum(ground, wall), 80.0)
    return (depth * (1 + 0.01 * rng.normal(size=depth.shape))).astype(np.float32), camera


def random_map(scans: int, views: int, describer, rng: np.random.Generator, local: bool = False,
               pca_dim: int | None = None) -> MapDatabase:
    """A map of random rows (``pca_dim``: rows of that size behind a random PCA of the describer's, as a whitened
    map's; the search and the projection cost what they cost whatever their content)."""
    n = scans * views
    pca = None
    if pca_dim is not None:
        pca = PcaWhitening(rng.normal(size=describer.dim).astype(np.float32) * 1e-3,
                           rng.normal(size=(describer.dim, pca_dim)).astype(np.float32), True, AUTO_WHITEN_POWER)
    desc = rng.normal(size=(n, pca_dim or describer.dim)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    poses[:, 0, 3] = np.repeat(np.arange(scans) * 1.0, views)
    bevs = (rng.random((n, *BevConfig().shape)) ** 8 * 255).astype(np.uint8)
    return MapDatabase(desc, poses, np.repeat(np.arange(scans) * 0.1, views), np.repeat(np.arange(scans), views),
                       {'descriptor': describer.identity(), 'views': [[360.0 * k / views, 0.0] for k in range(views)]},
                       pca=pca, bevs=bevs, view_yaw=np.tile(np.arange(views) * 2 * np.pi / views, scans),
                       local=rng.integers(-127, 128, size=(n, 16, 16, 128), dtype=np.int8) if local else None)


def sgbm_pairs():
    """(the estimators of `sgbm` with the band masked, as before issue 19, and as shipped; the camera; five KITTI
    sample pairs), or None without the sample."""
    from i2p_rec_core.datasets.kitti import KittiOdometry

    root = find_kitti()
    if root is None:
        return None
    seq = KittiOdometry(root, '04')
    pairs = [seq.read_pair(f) for f in seq.select('0:50:10')]
    return (SgbmDepth(SgbmConfig(pad_left=False)), SgbmDepth()), seq.calib.camera, pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--scans', type=int, default=4541, help='map scans (default: KITTI 00\'s 4,541)')
    ap.add_argument('--repeats', type=int, default=15)
    ap.add_argument('--depth-ms', type=float, default=None,
                    help='stereo depth time added in the last columns (default: `sgbm` timed on the KITTI sample, '
                         'else 100)')
    ap.add_argument('--model', default='default', help='the describer of the last row (default: the shipped one)')
    args = ap.parse_args()
    v7 = load_describer(DEFAULT_MODEL_PATH.parent / 'i2p_fused_bev.pt')
    model = load_describer(args.model)
    rng = np.random.default_rng(0)
    depth, camera = street_depth(rng)
    stereo = None if args.depth_ms is not None else sgbm_pairs()
    print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; {args.scans} scans; '
          f'ms per query, median of {args.repeats}, the rows in turn')
    band = SgbmDepth().band_columns  # the default query's: what `sgbm` hands the Localizer
    white = auto_whitening(args.scans * 2, model.dim)  # the default map's rows, whitened from 1,792 rows on
    specs = [(v7, 1, 0, '', 0, None), (v7, 2, 0, '', 0, None), (v7, 4, 0, '', 0, None), (v7, 2, 10, '', 0, None),
             (v7, 2, 20, '', 0, None), (model, 2, 10, f' {model.kind}', band, None)]
    if white is not None:
        specs.append((model, 2, 10, f' {model.kind} w{white}', band, white))
    rows = []
    for describer, views, rerank, name, band_columns, pca_dim in specs:
        db = random_map(args.scans, views, describer, rng, local=rerank > 0, pca_dim=pca_dim)
        loc = Localizer(db, describer, top_k=10, verify=VerifyConfig(rerank_k=rerank))
        label = (f'{views}' if not rerank else f'{views}+r{rerank}') + name
        rows.append((label, db, loc, band_columns, {}))
    depth_ms: tuple[list[float], list[float]] = ([], [])  # sgbm before issue 19 (band masked), as shipped
    for r in range(args.repeats + 2):
        for i in range(len(rows)):  # every row once a round, the first one turning, so no row always runs first
            label, db, loc, band_columns, stages = rows[(i + r) % len(rows)]
            t = time.perf_counter()
            res = loc.localize(Query.from_depth(depth, camera, band_columns=band_columns))
            total = 1e3 * (time.perf_counter() - t)
            if r >= 2:  # warm-up
                for k in ('descriptor', 'search', 'check'):
                    stages.setdefault(k, []).append(res.timing_ms.get(k, 0.0))
                stages.setdefault('cloud+bev', []).append(res.timing_ms['cloud'] + res.timing_ms['bev'])
                stages.setdefault('total', []).append(total)
        if stereo is not None and r >= 2:
            estimators, cam, pairs = stereo
            left, right = pairs[r % len(pairs)]
            for k in ((0, 1) if r % 2 == 0 else (1, 0)):
                t = time.perf_counter()
                estimators[k].estimate(left, right, cam)
                depth_ms[k].append(1e3 * (time.perf_counter() - t))
    if stereo is None:
        before_ms = now_ms = 100.0 if args.depth_ms is None else args.depth_ms
        print(f'stereo depth: {before_ms:.1f} ms added to every row (not timed)')
    else:
        before_ms, now_ms = float(np.median(depth_ms[0])), float(np.median(depth_ms[1]))
        print(f'stereo depth, `sgbm` on the KITTI sample in the same rounds: {before_ms:.1f} ms with the band '
              f'masked (before issue 19, the v7 rows), {now_ms:.1f} ms as shipped (the last row)')
    print(f'  {"views":>5} {"rows":>7} {"MB":>6} {"cloud+bev":>9} {"describe":>9} {"search":>7} {"check":>6} '
          f'{"total":>6} {"ratio":>6} {"with depth":>11} {"ratio":>6}')
    base = None
    for label, db, _, band_columns, stages in rows:
        med = {k: float(np.median(v)) for k, v in stages.items()}
        base = base or med['total']
        mb = (db.descriptors.nbytes + db.bevs.nbytes + (0 if db.local is None else db.local.nbytes)) / 2**20
        with_depth = med['total'] + (now_ms if band_columns else before_ms)
        print(f'  {label:>5} {len(db):>7} {mb:>6.0f} {med["cloud+bev"]:>9.1f} {med["descriptor"]:>9.1f} '
              f'{med["search"]:>7.1f} '
              f'{med["check"]:>6.1f} {med["total"]:>6.1f} {med["total"] / base:>6.2f} {with_depth:>11.1f} '
              f'{with_depth / (base + before_ms):>6.2f}', flush=True)


if __name__ == '__main__':
    main()
