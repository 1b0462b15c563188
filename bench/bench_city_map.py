"""A city-scale map: N rows written, indexed and loaded the way the product does, searched by the sample's real queries.

The map holds the real KITTI 04 sample's 51 scans (described by the fused v7 network, i2p_fused_bev.pt: the default
describer until 2026-12-22, since then the first member of the default ensemble, whose 18,432-D rows PCA makes the
same --pca-dim rows; a ready query BEV cannot be asked of the ensemble, and issue 21's figures are v7's; SGBM queries of
the same 51 frames: the same-time protocol, the query's own scan in the map) plus N - 51 distractor rows "shaped
like real descriptors": Gaussian mixtures of the real rows with their mean and covariance,
normalize(mean + sum_j g_j (r_j - mean) / sqrt(50) + s n), g_j ~ N(0, 1), plus isotropic noise n of unit
expected norm (s = --noise) for the directions 51 rows do not span; posed 5-50 km away (always a wrong answer).
The rows are made compact as a large map's are: PCA-whitening to --pca-dim, fitted as build-map --pca-dim does
on the map's own rows (the real ones and 3,000 distractors made in full 9216-D); the other distractors are made
directly in the PCA space (exact in distribution up to the cross term of the norm, of relative size
~1/sqrt(9216), drawn independently). The map is written without BEVs (a million 125 x 125 BEVs are 15.6 GB), so
queries get no BEV check here.

Steps, as the product runs them: ``write_map`` (build_s: rows -> map directory, then ``add_index`` with the
``auto`` kind: no index below 50,000 rows, IVF with 8-bit codes and an exact re-ranking of 100 above); then a fresh
process (the node's) runs ``Localizer.from_paths`` on the map (load_s: the map, its index and the default
describer it names; rss_mb: that process's peak resident memory after the indexed queries) and localizes each real query
from its BEV: query_ms_* = the Localizer's search stage through the map's index; recall@1 (10 m) through the index
and then with ``index='exact'`` on the same rows; top1/top10_as_exact: the share of queries whose indexed top-1 /
whole ranked top-10 is the exact search's; held_out_top1_as_exact: the same for 200 fresh distractor draws (the
figure the index's default nprobe was chosen on, so that the real queries are not).
Issue 21's targets at 1,000,000 rows: top-10 search <= 5 ms p50, RSS <= 1.5 GB, load <= 10 s, indexed recall@1
within 1 point of exact; this script <= 6 minutes at 1M on 2 cores.
Run: .venv/bin/python bench/bench_city_map.py [--rows 1000000] [--json out.json] [--curve curve.png]
     [--kitti-root DIR] [--work DIR]   (--curve: N = 10k, 100k, 1M, one plot of query time and RSS)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
FULL_SAMPLE = 3_000  # distractors made in full dimension for the PCA fit


def kitti_root(arg: str | None) -> Path:
    for c in ([Path(arg)] if arg else []) + [Path(os.environ.get('I2P_REC_KITTI_DIR', '/nonexistent')),
                                              REPO.parent / 'shared' / 'data' / 'kitti_odometry']:
        if (c / 'sequences' / '04' / 'calib.txt').is_file():
            return c
    sys.exit('bench_city_map: the KITTI sample was not found (--kitti-root or I2P_REC_KITTI_DIR)')


def real_rows(root: Path, work: Path) -> dict:
    """The sample's map rows (shipped default describer) and its query BEVs (SGBM), cached in ``work``."""
    cache = work / 'real.npz'
    if cache.is_file():
        return dict(np.load(cache))
    from i2p_rec_core.datasets.kitti import KittiOdometry
    from i2p_rec_core.localizer import Localizer, Query
    from i2p_rec_core.map import MapDatabase
    from i2p_rec_core.mapping import build_map, kitti_map_scans, parse_views
    from i2p_rec_core.model.checkpoint import DEFAULT_MODEL_PATH, load_describer

    seq = KittiOdometry(root, '04')
    describer = load_describer(DEFAULT_MODEL_PATH.parent / 'i2p_fused_bev.pt')
    small = build_map(kitti_map_scans(seq, views=parse_views('1')), describer, work / 'real_map', overwrite=True)
    db = MapDatabase.load(small)
    loc = Localizer(db, describer)
    bevs = np.stack([loc.localize(Query.stereo(*seq.read_pair(f), seq.calib.camera)).bev for f in seq.frames])
    out = {'desc': np.asarray(db.descriptors), 'poses': db.poses, 'stamps': db.stamps, 'frames': db.frame_ids,
           'query_bevs': bevs.astype(np.float32), 'query_pos': np.stack([f.pose[:3, 3] for f in seq.frames]),
           'identity': np.array(json.dumps(db.describer_identity))}
    np.savez(cache, **out)
    return out


def _basis(real: np.ndarray) -> np.ndarray:
    """[R + 1, D]: the real rows' mean, then their centred rows / sqrt(R - 1) (a distractor's coefficients on it are
    [1, g_1..g_R], g ~ N(0, 1), so the distractors have the real rows' mean and covariance)."""
    mu = real.mean(axis=0)
    return np.concatenate([mu[None], (real - mu) / np.sqrt(len(real) - 1)]).astype(np.float32)


def _coefficients(r: int, n: int, rng: np.random.Generator) -> np.ndarray:
    return np.concatenate([np.ones((n, 1), np.float32), rng.standard_normal((n, r), dtype=np.float32)], axis=1)


def distractors_full(real: np.ndarray, n: int, noise: float, rng: np.random.Generator) -> np.ndarray:
    """normalize(mean + sum_j g_j (r_j - mean) / sqrt(R - 1) + s n): the real rows' first two moments, plus
    isotropic noise ``n`` of unit expected norm (``s`` = noise) for the directions the real rows do not span."""
    basis = _basis(real)
    x = _coefficients(len(real), n, rng) @ basis
    x += noise * rng.standard_normal(x.shape, dtype=np.float32) / np.sqrt(real.shape[1])
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def distractors_projected(real: np.ndarray, pca, n: int, noise: float, rng: np.random.Generator,
                          block: int = 100_000):
    """The same distribution as :func:`distractors_full` through ``pca``, made in the PCA space (blocks)."""
    d = real.shape[1]
    basis = _basis(real)
    bp = basis @ pca.projection  # [R + 1, k]
    mp = pca.mean @ pca.projection  # [k]
    gram = (basis @ basis.T).astype(np.float64)
    chol = np.linalg.cholesky((pca.projection.T @ pca.projection).astype(np.float64) / d + 1e-12 * np.eye(
        pca.dim_out)).astype(np.float32)
    for s in range(0, n, block):
        m = min(block, n - s)
        c = _coefficients(len(real), m, rng)
        signal2 = np.einsum('ij,jk,ik->i', c, gram, c)  # |coef @ basis|^2, exactly
        noise_p = (rng.standard_normal((m, pca.dim_out), dtype=np.float32) @ chol.T) * noise
        norm2 = (signal2 + noise ** 2 * rng.chisquare(d, m) / d
                 + 2 * noise * np.sqrt(signal2 / d) * rng.standard_normal(m))
        y = (c @ bp + noise_p) / np.sqrt(norm2).astype(np.float32)[:, None] - mp
        yield y / np.linalg.norm(y, axis=1, keepdims=True)


def build(rows: int, real: dict, work: Path, pca_dim: int, noise: float, whiten: bool, seed: int = 0) -> dict:
    from i2p_rec_core.map import add_index, write_map
    from i2p_rec_core.retrieval.search import fit_pca

    rng = np.random.default_rng(seed)
    desc_r = real['desc'].astype(np.float32)
    nr = len(desc_r)
    t0 = time.perf_counter()
    full = distractors_full(desc_r, min(FULL_SAMPLE, rows - nr), noise, rng)
    pca = fit_pca(np.concatenate([desc_r, full]), pca_dim, whiten)
    desc = np.empty((rows, pca_dim), np.float32)
    desc[:nr] = pca.apply(desc_r)
    desc[nr:nr + len(full)] = pca.apply(full)
    del full
    at = nr + min(FULL_SAMPLE, rows - nr)
    for part in distractors_projected(desc_r, pca, rows - at, noise, rng):
        desc[at:at + len(part)] = part
        at += len(part)
    poses = np.tile(np.eye(4), (rows, 1, 1))
    poses[:nr] = real['poses']
    r, phi = rng.uniform(5_000, 50_000, rows - nr), rng.uniform(0, 2 * np.pi, rows - nr)
    poses[nr:, 0, 3], poses[nr:, 2, 3] = r * np.cos(phi), r * np.sin(phi)
    stamps = np.concatenate([real['stamps'], np.arange(rows - nr) * 0.1 + 1e4])
    frames = np.concatenate([real['frames'], np.arange(rows - nr) + 10_000_000])
    t_data = time.perf_counter() - t0
    out = work / f'map_{rows}'
    t0 = time.perf_counter()
    write_map(out, desc, poses, stamps, frames, json.loads(str(real['identity'])), pca=pca, overwrite=True,
              source={'dataset': 'bench_city_map', 'real_rows': nr, 'distractors': rows - nr, 'noise': noise})
    del desc, poses
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    index = add_index(out, 'auto')
    t_index = time.perf_counter() - t0
    return {'map': out, 'data_s': t_data, 'write_s': t_write, 'index_s': t_index,
            'index_kind': 'exact' if index is None else index.kind}


NODE = r'''
import json, sys, time
import numpy as np
from i2p_rec_core.localizer import Localizer, Query
args = json.loads(sys.argv[1])
t0 = time.perf_counter()
loc = Localizer.from_paths(args['map'], top_k=10)
load_s = time.perf_counter() - t0
bevs, pos = np.load(args['bevs']), np.load(args['pos'])
def run(loc):
    ms, ok, top = [], [], []
    for i, bev in enumerate(bevs):
        res = loc.localize(Query.from_bev(bev))
        ms.append(res.timing_ms['search'])
        ok.append(np.linalg.norm(res.candidates[0].position - pos[i]) <= 10.0)
        top.append([c.index for c in res.candidates])
    return ms, float(np.mean(ok)), top
run_warm = loc.localize(Query.from_bev(bevs[0]))
ms, rec_index, top_index = run(loc)
# VmHWM: this process's peak resident memory (ru_maxrss would carry the parent's over the exec)
rss_mb = next(int(ln.split()[1]) for ln in open('/proc/self/status') if ln.startswith('VmHWM')) / 1024
exact = Localizer(loc.database, loc.describer, top_k=10, index='exact')
ms_exact, rec_exact, top_exact = run(exact)
same10 = float(np.mean([a == b for a, b in zip(top_index, top_exact)]))
same1 = float(np.mean([a[0] == b[0] for a, b in zip(top_index, top_exact)]))
print(json.dumps({'load_s': load_s, 'rss_mb': rss_mb, 'query_ms_p50': float(np.percentile(ms, 50)),
                  'query_ms_p95': float(np.percentile(ms, 95)), 'exact_ms_p50': float(np.percentile(ms_exact, 50)),
                  'recall@1_indexed': rec_index, 'recall@1_exact': rec_exact,
                  'top1_as_exact': same1, 'top10_as_exact': same10,
                  'index': None if loc.index is None else loc.index.kind}))
'''


def node_run(map_dir: Path, work: Path, real: dict) -> dict:
    np.save(work / 'query_bevs.npy', real['query_bevs'])
    np.save(work / 'query_pos.npy', real['query_pos'])
    arg = json.dumps({'map': str(map_dir), 'bevs': str(work / 'query_bevs.npy'), 'pos': str(work / 'query_pos.npy')})
    r = subprocess.run([sys.executable, '-c', NODE, arg], capture_output=True, text=True, check=False)
    if r.returncode != 0:
        sys.exit(f'bench_city_map: the node process failed:\n{r.stderr[-2000:]}')
    return json.loads(r.stdout.strip().splitlines()[-1])


def held_out_agreement(map_dir: Path, real: dict, noise: float, queries: int = 200) -> float:
    """Share of fresh distractor draws (not in the map, not the real queries) whose indexed top-1 is the exact
    search's: the validation figure the IVF default ``nprobe`` was chosen on."""
    from i2p_rec_core.map import MapDatabase

    db = MapDatabase.load(map_dir)
    if db.index is None:
        return 1.0
    qs = next(distractors_projected(real['desc'].astype(np.float32), db.pca, queries, noise,
                                    np.random.default_rng(123)))
    return float(np.mean(db.search(qs, 10, db.index)[0][:, 0] == db.search(qs, 10)[0][:, 0]))


def one(rows: int, real: dict, work: Path, args) -> dict:
    t0 = time.perf_counter()
    b = build(rows, real, work, args.pca_dim, args.noise, args.whiten)
    val = held_out_agreement(b['map'], real, args.noise)
    n = node_run(b['map'], work, real)
    disk = sum(f.stat().st_size for f in b['map'].iterdir())
    res = {'rows': rows, 'dim': args.pca_dim, 'bytes_on_disk': disk,
           'build_s': round(b['write_s'] + b['index_s'], 2), 'write_s': round(b['write_s'], 2),
           'index_s': round(b['index_s'], 2), 'index': b['index_kind'], 'load_s': round(n['load_s'], 2),
           'rss_mb': round(n['rss_mb'], 1), 'query_ms_p50': round(n['query_ms_p50'], 3),
           'query_ms_p95': round(n['query_ms_p95'], 3), 'exact_query_ms_p50': round(n['exact_ms_p50'], 3),
           'recall@1_exact': round(n['recall@1_exact'], 4), 'recall@1_indexed': round(n['recall@1_indexed'], 4),
           'top1_as_exact': round(n['top1_as_exact'], 4), 'top10_as_exact': round(n['top10_as_exact'], 4),
           'held_out_top1_as_exact': round(val, 4),
           'queries': len(real['query_bevs']), 'distractor_data_s': round(b['data_s'], 2),
           'total_s': round(time.perf_counter() - t0, 1)}
    shutil.rmtree(b['map'], ignore_errors=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--rows', type=int, default=1_000_000, help='map rows N (default: %(default)s)')
    ap.add_argument('--pca-dim', type=int, default=256, help='compact row size (default: %(default)s)')
    ap.add_argument('--noise', type=float, default=0.5,
                    help='distractor noise s (default: %(default)s: the distractors are then as similar to the real '
                         'rows as real places over 30 m apart are to each other, mean cosine 0.67 vs 0.66)')
    ap.add_argument('--whiten', action='store_true',
                    help='PCA-whitening instead of plain PCA (ill-posed here: 51 real rows span 50 directions, '
                         'whitening blows the others up to unit variance)')
    ap.add_argument('--json', type=Path, help='write the figures here')
    ap.add_argument('--curve', type=Path, help='run N = 10k, 100k, 1M and plot query time and RSS here (PNG)')
    ap.add_argument('--kitti-root', help='KITTI sample root (default: I2P_REC_KITTI_DIR or ../shared/data)')
    ap.add_argument('--work', type=Path, help='scratch directory (default: a temporary one, removed after)')
    args = ap.parse_args()
    if args.rows < 1000:
        ap.error('--rows must be at least 1000')
    t_all = time.perf_counter()
    work = args.work or Path(tempfile.mkdtemp(prefix='bench_city_map_'))
    work.mkdir(parents=True, exist_ok=True)
    try:
        print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs')
        real = real_rows(kitti_root(args.kitti_root), work)
        sizes = [10_000, 100_000, 1_000_000] if args.curve else [args.rows]
        results = []
        for rows in sizes:
            r = one(rows, real, work, args)
            results.append(r)
            print(json.dumps(r))
        if args.curve:
            import matplotlib

            matplotlib.use('Agg')
            import matplotlib.pyplot as plt

            fig, ax = plt.subplots(figsize=(6, 4))
            x = [r['rows'] for r in results]
            ax.plot(x, [r['query_ms_p50'] for r in results], 'o-', label='indexed search p50 [ms]')
            ax.plot(x, [r['exact_query_ms_p50'] for r in results], 's--', label='exact search p50 [ms]')
            ax.set_xscale('log')
            ax.set_yscale('log')
            ax.set_xlabel('map rows')
            ax.set_ylabel('ms per query')
            ax2 = ax.twinx()
            ax2.plot(x, [r['rss_mb'] for r in results], 'r^:', label='node RSS [MB]')
            ax2.set_ylabel('node process RSS [MB]')
            fig.legend(loc='upper left', bbox_to_anchor=(0.12, 0.88), fontsize=8)
            ax.set_title(f'City map: {results[0]["dim"]}-D rows, {results[-1]["index"]} index')
            fig.tight_layout()
            fig.savefig(args.curve, dpi=120)
        if args.json:
            args.json.write_text(json.dumps(results if args.curve else results[0], indent=2) + '\n')
        print(f'total {time.perf_counter() - t_all:.0f} s')
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == '__main__':
    main()
