"""The default describer's query through the Localizer on the KITTI sample, with each describer runtime, one run.

Map: the sample's 51 scans, built with the shipped default describer (an ensemble of two networks) and its default
views. Queries: the stereo pairs of frames 0:51:--step, each once, after two warm-up queries; the table is the
median ms per stage. Rows, for each depth back-end (``sgbm-fast``, the node's default, and ``sgbm-3q``):

- ``torch, BLAS 2``: how queries ran before 2026-12-23 (torch on one thread, numpy's and OpenCV's OpenBLAS on all
  cores, spinning after each call);
- ``torch``: BLAS held to the query's one thread as the Localizer now does (:func:`limit_query_threads`);
- ``onnxruntime``: the networks exported and run by onnxruntime, one after the other;
- ``onnxruntime, side by side``: the two members on two threads (the Localizer's default).

The answers are checked to be the first row's (the same top-1 for every query). Ratios are to the first row.
Run: .venv/bin/python bench/bench_runtime.py [--step 2] [--backends sgbm-fast sgbm-3q]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from i2p_rec_core.datasets.kitti import KittiOdometry
from i2p_rec_core.jobs.cli import main as cli
from i2p_rec_core.localizer import Localizer, Query

STAGES = ('depth', 'cloud', 'bev', 'descriptor', 'search', 'check', 'total')
ROWS = (('torch, BLAS 2', 'torch', False, 2), ('torch', 'torch', False, 1),
        ('onnxruntime', 'onnxruntime', False, 1), ('onnxruntime, side by side', 'onnxruntime', True, 1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--step', type=int, default=2, help='every STEP-th frame is a query (default 2: 26 queries)')
    ap.add_argument('--backends', nargs='+', default=['sgbm-fast', 'sgbm-3q'])
    args = ap.parse_args()
    root = Path(os.environ.get('I2P_REC_KITTI_DIR', Path(__file__).resolve().parents[2] / 'shared/data/kitti_odometry'))
    if not (root / 'sequences/04').is_dir():
        print(f'bench_runtime: KITTI sample not found at {root}; set I2P_REC_KITTI_DIR')
        return 0
    seq = KittiOdometry(root, '04')
    cam = seq.calib.camera
    pairs = [seq.read_pair(f) for f in seq.frames[::args.step]]
    with tempfile.TemporaryDirectory() as tmp:
        map_dir = Path(tmp) / 'map'
        if cli(['build-map', '--kitti-root', str(root), '--sequence', '04', '--out', str(map_dir)]) != 0:
            return 1
        print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs; {len(pairs)} queries, median ms')
        print(f'  {"back-end":<10} {"runtime":<27}' + ''.join(f'{s:>11}' for s in STAGES) + f'{"ratio":>7}')
        for backend in args.backends:
            base, first = None, None
            for label, runtime, parallel, blas in ROWS:
                loc = Localizer.from_paths(map_dir, depth=backend, runtime=runtime, parallel=parallel)
                with threadpool_limits(blas, user_api='blas'):
                    for left, right in pairs[:2]:
                        loc.localize(Query.stereo(left, right, cam))
                    results = [loc.localize(Query.stereo(left, right, cam)) for left, right in pairs]
                ms = {s: float(np.median([r.timing_ms[s] for r in results])) for s in STAGES}
                top = [r.candidates[0].index for r in results]
                first = first or top
                base = base or ms['total']
                same = '' if top == first else '  (other answers!)'
                print(f'  {backend:<10} {label:<27}' + ''.join(f'{ms[s]:>11.1f}' for s in STAGES)
                      + f'{ms["total"] / base:>7.2f}{same}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
