"""Per-stage time of the geometric half (depth, cloud, BEV) for one 1226x370 pair of the KITTI sample.

Prints medians over repeats. Target on 2 cores: depth + cloud + BEV <= 130 ms.
Run: .venv/bin/python bench/bench_geometry.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from i2p_rec_core.bev import BevConfig, bev_image
from i2p_rec_core.cloud import crop_window, depth_to_points, lidar_points
from i2p_rec_core.datasets.kitti import KittiOdometry
from i2p_rec_core.depth import SgbmDepth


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
    est = SgbmDepth()
    left, right = seq.read_pair(seq.frames[0])
    scan = seq.frames[0].read_scan()
    t = {'depth': [], 'cloud': [], 'bev': [], 'lidar_bev': []}
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        depth = est.estimate(left, right, cam)
        t1 = time.perf_counter()
        pts = crop_window(depth_to_points(depth, cam), cfg)
        t2 = time.perf_counter()
        bev_image(pts, cfg)
        t3 = time.perf_counter()
        bev_image(lidar_points(scan, seq.calib.T_bev_velo, cfg, cam), cfg)
        t4 = time.perf_counter()
        for k, v in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            t[k].append(v * 1000)
    med = {k: float(np.median(v)) for k, v in t.items()}
    total = med['depth'] + med['cloud'] + med['bev']
    print(f'geometry, 1226x370 pair, median of {args.repeats} (ms):')
    for k, v in med.items():
        print(f'  {k:10s} {v:7.1f}')
    print(f'  {"total":10s} {total:7.1f}  (depth+cloud+bev; target <= 130 ms) '
          f'{"OK" if total <= 130 else "MISSED"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
