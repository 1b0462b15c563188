"""Training throughput (triplets/s) of the default network, and hard-negative cache refresh time.

Uses the 51 frames of the shared KITTI sample as data (SGBM anchors, cached under a temporary
directory), one epoch of --triplets triplets with random negatives and one with hard negatives.
Target on 2 cores (issue 6): one epoch over 1,000 triplets <= 10 minutes with the default network,
i.e. >= 1.67 triplets/s. The bench measures throughput only; it trains no model worth keeping.
Run: .venv/bin/python bench/bench_train.py [--triplets 64] [--threads 2] [--coords]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import torch

from i2p_rec_core.jobs.train import DataSpec, TrainConfig, load_frame_set, train


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--triplets', type=int, default=64)
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--representation', default='bev', choices=['bev', 'points'])
    parser.add_argument('--coords', action='store_true', help='the BEV network with CoordConv input planes')
    args = parser.parse_args()
    root = Path(os.environ.get('I2P_REC_KITTI_DIR', Path(__file__).resolve().parents[2] / 'shared/data/kitti_odometry'))
    if not (root / 'sequences/04').is_dir():
        print(f'bench_train: KITTI sample not found at {root}; set I2P_REC_KITTI_DIR')
        return 0
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        fs = load_frame_set(DataSpec(root, '04'), 'sgbm', cache_dir=Path(tmp) / 'cache', progress=False)
        config = TrainConfig(representation=args.representation, epochs=2, hard_after=1,
                             triplets_per_epoch=min(args.triplets, len(fs)))
        records: list[dict] = []
        train([fs], [], Path(tmp) / 'run', config, model_config={'coords': True} if args.coords else None,
              log=lambda s: records.append(json.loads(s)) if s[0] == '{' else None, progress=False)
    for r in records:
        kind = 'hard' if r['hard_negatives'] else 'random'
        print(f"epoch {r['epoch']} ({kind} negatives): {r['triplets']} triplets, {r['triplets_per_s']:.2f} triplets/s, "
              f"cache refresh {r['mine_s']:.1f} s, 1,000 triplets would take {1000 / r['triplets_per_s'] / 60:.1f} min")
    worst = min(r['triplets_per_s'] for r in records)
    ok = 1000 / worst <= 600
    name = args.representation + (' + coords' if args.coords else '')
    print(f'{name}, {args.threads} threads: {worst:.2f} triplets/s at worst -> '
          f'{"meets" if ok else "MISSES"} the <= 10 min per 1,000 triplets target')
    return 0


if __name__ == '__main__':
    sys.exit(main())
