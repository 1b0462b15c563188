"""Monocular depth inference time on 2 cores for one KITTI-size image (1242x375, or the sample's 1226x370).

Times :meth:`LearnedMonoDepth.estimate` end to end (resize to the working resolution, 320x96 for the shipped
model; the network, on the image and its mirror image with the shipped flip average; validity mask, edge
filter, nearest resize back to the image) and the network alone, as medians over repeats, with the shipped
model (an untrained network of the default architecture when it is not built yet).
Target: <= 100 ms per image on 2 cores.
Run: .venv/bin/python bench/bench_mono.py [--repeats 30] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

from i2p_rec_core.calib import CameraModel
from i2p_rec_core.depth.learned import DEFAULT_DEPTH_MODEL, LearnedMonoDepth, MonoDepthNet, working_size

TARGET_MS = 100.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--repeats', type=int, default=30)
    parser.add_argument('--threads', type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    root = Path(os.environ.get('I2P_REC_KITTI_DIR', Path(__file__).resolve().parents[2] / 'shared/data/kitti_odometry'))
    if (root / 'sequences/04').is_dir():
        from i2p_rec_core.datasets.kitti import KittiOdometry

        seq = KittiOdometry(root, '04')
        image, camera, source = seq.frames[0].read_left(), seq.calib.camera, 'KITTI 04 frame 0'
    else:
        rng = np.random.default_rng(0)
        image = rng.integers(0, 255, (375, 1242, 3), dtype=np.uint8)
        camera = CameraModel(np.array([[718.0, 0, 607.0], [0, 718.0, 185.0], [0, 0, 1]]), 1242, 375)
        source = 'random 1242x375 image'
    if DEFAULT_DEPTH_MODEL.is_file():
        est, which = LearnedMonoDepth.from_file(), str(DEFAULT_DEPTH_MODEL.name)
    else:
        est, which = LearnedMonoDepth(MonoDepthNet()), 'untrained default architecture'
    cols, rows = working_size(est.config, camera.width, camera.height)
    img, rays, _ = est._inputs(image, camera)
    for _ in range(5):
        est.estimate(image, None, camera)
    total, net = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        est.estimate(image, None, camera)
        total.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        with torch.inference_mode():
            est.model(img, rays)
        net.append(time.perf_counter() - t0)
    t_total, t_net = np.median(total) * 1000, np.median(net) * 1000
    params = sum(p.numel() for p in est.model.parameters())
    print(f'mono depth ({which}, {params / 1e6:.2f} M parameters) on {source} {camera.width}x{camera.height}, '
          f'working size {cols}x{rows}, {args.threads} thread(s), median of {args.repeats}:')
    print(f'  network        {t_net:7.1f} ms')
    print(f'  estimate total {t_total:7.1f} ms   (p90 {np.percentile(total, 90) * 1000:.1f} ms)   '
          f'target <= {TARGET_MS:.0f} ms: {"met" if t_total <= TARGET_MS else "MISSED"}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
