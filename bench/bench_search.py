"""Search on a synthetic 1,000,000 x 256 database (the size of a large map after PCA): FAISS vs exact.

The database is not uniform noise (on which no index beats brute force) but shaped like place
descriptors: points along random-walk "routes" in a 32-d latent space, mapped to 256-d by a
fixed random matrix, plus noise, L2-normalised; queries are database rows re-observed with noise.
Prints, per index: build time, memory, top-10 ms per query (one query per call, as the Localizer
searches) and recall@10 against exact numpy search.
Target on 2 cores: top-10 <= 5 ms per query with the FAISS index.
Run: .venv/bin/python bench/bench_search.py [--n 1000000] [--queries 200] [--hnsw]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from i2p_rec_core.retrieval.search import build_index, search


def synthetic(n: int, dim: int, queries: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    latent_dim, route_len = 32, 5000
    mix = rng.normal(size=(latent_dim, dim)).astype(np.float32) / np.sqrt(latent_dim)
    db = np.empty((n, dim), np.float32)
    for s in range(0, n, route_len):
        m = min(route_len, n - s)
        start = rng.normal(size=latent_dim) * 3
        walk = start + np.cumsum(rng.normal(size=(m, latent_dim)) * 0.05, axis=0)
        db[s:s + m] = (walk @ mix).astype(np.float32) + 0.05 * rng.normal(size=(m, dim)).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    pick = rng.choice(n, queries, replace=False)
    q = db[pick] + 0.02 * rng.normal(size=(queries, dim)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return db, q.astype(np.float32)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--n', type=int, default=1_000_000)
    parser.add_argument('--dim', type=int, default=256)
    parser.add_argument('--queries', type=int, default=200)
    parser.add_argument('--nprobe', type=int, default=16)
    parser.add_argument('--hnsw', action='store_true', help='also build HNSW (several minutes at 1M on 2 cores)')
    args = parser.parse_args()
    t0 = time.perf_counter()
    db, q = synthetic(args.n, args.dim, args.queries)
    # Other work on the machine slows every figure: the load says how much to trust them.
    print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs')
    print(f'search, synthetic {args.n} x {args.dim} float32 ({db.nbytes / 2**20:.0f} MiB), {args.queries} queries, '
          f'top-10 (data {time.perf_counter() - t0:.1f} s)')
    t0 = time.perf_counter()
    exact_i, _ = search(q, db, 10)
    t_exact = (time.perf_counter() - t0) / len(q) * 1000
    print(f'  {"exact numpy":22s} {"":>10s} {db.nbytes / 2**20:9.0f} MiB {t_exact:8.2f} ms/query (batched)  '
          'recall@10 1.000')
    kinds = [('flat', {}), ('ivf', {'nprobe': args.nprobe})] + ([('hnsw', {'ef_search': 64})] if args.hnsw else [])
    for kind, opts in kinds:
        t0 = time.perf_counter()
        index = build_index(db, kind, **opts)
        t_build = time.perf_counter() - t0
        index.search(q[:5], 10)  # warm-up
        lat = []
        found = np.empty_like(exact_i)
        for i in range(len(q)):
            t0 = time.perf_counter()
            found[i] = index.search(q[i:i + 1], 10)[0][0]
            lat.append((time.perf_counter() - t0) * 1000)
        recall = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(exact_i, found)])
        ms = float(np.median(lat))
        label = f'faiss {kind}' + (f' nlist {index.index.nlist} nprobe {index.index.nprobe}' if kind == 'ivf' else '')
        target = '' if kind == 'flat' else f'  (target <= 5 ms: {"OK" if ms <= 5 else "MISSED"})'
        print(f'  {label:22s} {t_build:8.1f} s {index.memory_bytes() / 2**20:9.0f} MiB {ms:8.2f} ms/query '
              f'(p90 {np.percentile(lat, 90):.2f})  recall@10 {recall:.3f}{target}')
        del index
    return 0


if __name__ == '__main__':
    sys.exit(main())
