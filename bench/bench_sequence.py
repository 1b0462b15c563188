"""Cost of sequence matching per query: distances to every map row + the line scores, against the plain search.

Random L2-normalised descriptors (the cost does not depend on their content) at the sizes of a KITTI-length
map and larger, for the 9216-D default (fused) and the 1024-D training-free describers; N = 10 queries per
line, the 6 default velocities. Prints ms per query (median of --repeats calls, one query per call, as the
Localizer searches), the lines in frames and in seconds (``SequenceConfig.lines``; a map of 10 rows a second, a
stream at 10 Hz) in turn, and the ratio of the two whole sequence steps.
Run: .venv/bin/python bench/bench_sequence.py [--rows 1000 5000 20000] [--repeats 20]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from i2p_rec_core.retrieval.search import search, squared_distances, squared_norms
from i2p_rec_core.retrieval.sequence import SequenceConfig, SequenceMatcher


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--rows', type=int, nargs='+', default=[1000, 5000, 20000])
    ap.add_argument('--repeats', type=int, default=20)
    ap.add_argument('--length', type=int, default=10)
    args = ap.parse_args()
    print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; sequence length {args.length}; '
          f'ms per query, median of {args.repeats}')
    print(f'  {"rows":>6} {"dim":>5} {"search top-64":>14} {"sequence":>9} {"of it: lines":>13} '
          f'{"in seconds: sequence":>21} {"lines":>6} {"ratio":>6}')
    rng = np.random.default_rng(0)
    for dim in (9216, 1024):
        for n in args.rows:
            db = rng.normal(size=(n, dim)).astype(np.float32)
            db /= np.linalg.norm(db, axis=1, keepdims=True)
            db_sq = squared_norms(db)  # kept by the map (MapDatabase.squared_norms)
            q = db[rng.integers(n)][None] + 0.01
            med = {}
            for lines in ('frames', 'seconds'):
                matcher = SequenceMatcher(SequenceConfig(length=args.length, lines=lines), rates=[10.0])
                t_search, t_seq, t_lines = [], [], []
                for r in range(args.repeats + args.length):
                    t0 = time.perf_counter()
                    search(q, db, 64, database_sq=db_sq)
                    t1 = time.perf_counter()
                    single = np.sqrt(squared_distances(q, db, db_sq)[0])  # the Localizer's
                    t2 = time.perf_counter()
                    matcher.push(single, float(r) * 0.1)
                    t3 = time.perf_counter()
                    if r >= args.length:  # a full history
                        t_search.append(t1 - t0)
                        t_seq.append(t3 - t1)
                        t_lines.append(t3 - t2)
                med[lines] = [1000 * float(np.median(t)) for t in (t_search, t_seq, t_lines)]
            f, s_ = med['frames'], med['seconds']
            print(f'  {n:>6} {dim:>5} {f[0]:>14.2f} {f[1]:>9.2f} {f[2]:>13.2f} {s_[1]:>21.2f} {s_[2]:>6.2f} '
                  f'{s_[1] / f[1]:>6.2f}')

if __name__ == '__main__':
    main()
