"""Per-stage time of the geometric half (depth, cloud, BEV) for one 1226x370 pair of the KITTI sample.

Prints medians over repeats, for the full-resolution ``sgbm`` and the half-resolution ``sgbm-fast``
back-end (interleaved in one loop, so their ratio is fair on a noisy machine), and for the query path
(``depth_window_xy`` + ``bev_from_xy``) next to the [N, 3] points path it replaced.
Target on 2 cores: depth + cloud + BEV <= 130 ms.
Run: .venv/bin/python bench/bench_geometry.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from i2p_rec_core.bev import BevConfig, bev_from_xy, bev_image
from i2p_rec_core.cloud import crop_window, depth_to_points, depth_window_xy, lidar_points
from i2p_rec_core.datasets.kitti import KittiOdometry
from i2p_rec_core.depth import build_depth


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--repeats', type=int, default=15)
    args = parser.parse_args()
    root = Path(os.environ.get('I2P_REC_KITTI_DIR', Path(__file__).resolve().parents[2] / 'shared/data/kitti_odometry'))
    if not (root / 'sequences/04').is_dir():
        print(f'bench_geometry: KITTI sample not found at {root}; set I2P_REC_KITTI_DIR')
        return 0
    seq = KittiOdometry(root, '04')
    cam = seq.calib.camera
    cfg = BevConfig()
    estimators = {name: build_depth(name) for name in ('sgbm', 'sgbm-fast')}
    left, right = seq.read_pair(seq.frames[0])
    scan = seq.frames[0].read_scan()
    t: dict[str, list[float]] = {}

    def timed(key: str, fn):
        t0 = time.perf_counter()
        out = fn()
        t.setdefault(key, []).append((time.perf_counter() - t0) * 1000)
        return out

    for _ in range(args.repeats):
        depths = {}
        for name, est in estimators.items():
            depth = depths[name] = timed(f'{name} depth', lambda est=est: est.estimate(left, right, cam))
            xy = timed(f'{name} cloud', lambda depth=depth: depth_window_xy(depth, cam, cfg))
            timed(f'{name} bev', lambda xy=xy: bev_from_xy(*xy, cfg))
        # The old path on the same sgbm depth map as the "sgbm cloud/bev" rows it is compared with.
        pts = timed('points path: cloud', lambda d=depths['sgbm']: crop_window(depth_to_points(d, cam), cfg))
        timed('points path: bev', lambda pts=pts: bev_image(pts, cfg))
        timed('lidar bev', lambda: bev_image(lidar_points(scan, seq.calib.T_bev_velo, cfg, cam), cfg))
    med = {k: float(np.median(v)) for k, v in t.items()}
    print(f'geometry, 1226x370 pair, median of {args.repeats} (ms), load average {os.getloadavg()[0]:.1f}:')
    for k, v in med.items():
        print(f'  {k:20s} {v:7.1f}')
    for name in estimators:
        total = sum(med[f'{name} {s}'] for s in ('depth', 'cloud', 'bev'))
        print(f'  {name + " total":20s} {total:7.1f}  (depth+cloud+bev; target <= 130 ms) '
              f'{"OK" if total <= 130 else "MISSED"}')
    print(f'  sgbm-fast / sgbm depth time: {med["sgbm-fast depth"] / med["sgbm depth"]:.2f}; query path / points '
          f'path: {(med["sgbm cloud"] + med["sgbm bev"]) / (med["points path: cloud"] + med["points path: bev"]):.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
