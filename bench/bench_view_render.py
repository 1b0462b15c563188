"""Map-building cost of one view of a real LiDAR scan: the camera's own view, the rear view with every point
(``180:3.5:all``, maps before 2026-12-18) and the default rear view that keeps what a camera there would see
(``180:3.5``, :func:`i2p_rec_core.cloud.visible_points`), interleaved over the KITTI sample's scans so the machine's
noise falls on all three alike. Prints the median ms a view, the ratio to the uncut rear view, and the points kept.
The query path does not render views: this is a cost of build-map only.
Run: .venv/bin/python bench/bench_view_render.py [--repeats 5]   (KITTI sample: $I2P_REC_KITTI_DIR or ../shared)
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from i2p_rec_core.bev import BevConfig, bev_image
from i2p_rec_core.datasets.kitti import KittiOdometry
from i2p_rec_core.mapping import View, view_points


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--repeats', type=int, default=5, help='passes over the sample\'s scans (default: 5)')
    args = parser.parse_args()
    root = Path(os.environ.get('I2P_REC_KITTI_DIR', Path(__file__).resolve().parents[2] / 'shared/data/kitti_odometry'))
    if not (root / 'sequences/04').is_dir():
        print(f'bench_view_render: KITTI sample not found at {root}; set I2P_REC_KITTI_DIR')
        return 0
    seq = KittiOdometry(root, '04')
    calib, cfg = seq.calib, BevConfig()
    scans = [f.read_scan() for f in seq.frames]
    views = {'own view': View(), 'rear, every point (180:3.5:all)': View(np.pi, 3.5, seen=False),
             'rear, what a camera sees (180:3.5)': View(np.pi, 3.5)}
    ms: dict[str, list[float]] = {k: [] for k in views}
    points: dict[str, list[int]] = {k: [] for k in views}
    for _ in range(args.repeats):
        for scan in scans:
            for name, view in views.items():
                t0 = time.perf_counter()
                pts = view_points(scan, calib.T_bev_velo, cfg, calib.camera, 'frustum', view)
                bev_image(pts, cfg)
                ms[name].append((time.perf_counter() - t0) * 1000)
                points[name].append(len(pts))
    base = float(np.median(ms['rear, every point (180:3.5:all)']))
    print(f'one view of a KITTI scan, projection + BEV, median of {len(scans) * args.repeats} '
          f'(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs):')
    for name in views:
        m = float(np.median(ms[name]))
        print(f'  {name:36s} {m:6.2f} ms ({m / base:.2f}x)  {np.mean(points[name]):8.0f} points')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
