"""Map building speed on the KITTI sample: scans/s for BEV + descriptor, batched.

Builds a map from all 51 scans with the default network (ResNet-34/layer2 + NetVLAD-64, 8192-d;
random weights with k-means-initialised centres: the speed is the same as a trained model's)
and with the training-free describer, and prints the per-scan cost of the two stages.
Target on 2 cores: >= 30 scans/s with the default network.

--cpu-time: one thread everywhere (OpenBLAS, torch, --workers 1) and rates from the process CPU
time: the work per scan, which other jobs on a shared machine do not inflate the way they
inflate wall time.
Run: .venv/bin/python bench/bench_map.py [--repeats 3] [--batch-size 32] [--workers 2] [--cpu-time]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

if '--cpu-time' in sys.argv:
    # Before numpy loads: its OpenBLAS reads the thread count once.
    os.environ['OPENBLAS_NUM_THREADS'] = '1'
    os.environ['OMP_NUM_THREADS'] = '1'

import numpy as np
import torch

from i2p_rec_core.bev import BevConfig
from i2p_rec_core.datasets.kitti import KittiOdometry
from i2p_rec_core.mapping import build_map, kitti_map_scans
from i2p_rec_core.model import DescriptorNet, TrainingFreeDescriptor


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--batch-size', type=int, default=32)
    parser.add_argument('--workers', type=int, default=2)
    parser.add_argument('--cpu-time', action='store_true', help='single-thread CPU time (see above)')
    args = parser.parse_args()
    clock = time.perf_counter
    if args.cpu_time:
        torch.set_num_threads(1)
        args.workers = 1
        clock = time.process_time
    root = Path(os.environ.get('I2P_REC_KITTI_DIR', Path(__file__).resolve().parents[2] / 'shared/data/kitti_odometry'))
    if not (root / 'sequences/04').is_dir():
        print(f'bench_map: KITTI sample not found at {root}; set I2P_REC_KITTI_DIR')
        return 0
    seq = KittiOdometry(root, '04')
    n = len(seq)
    cfg = BevConfig()
    # Other work on the machine slows every figure: the load says how much to trust them.
    print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs')
    what = 'process CPU time' if args.cpu_time else 'wall time'
    print(f'map building, {n} scans of KITTI 04, {what}, batch {args.batch_size}, '
          f'torch threads {torch.get_num_threads()}, median of {args.repeats}')

    # Stage costs on their own.
    t0 = clock()
    bevs = np.stack([s.bev for s in kitti_map_scans(seq, config=cfg)])
    t_bev1 = (clock() - t0) / n
    t0 = clock()
    list(kitti_map_scans(seq, config=cfg, workers=args.workers))
    t_bevw = (clock() - t0) / n
    torch.manual_seed(0)
    net = DescriptorNet()
    net.init_netvlad(bevs[:16])
    net.describe(bevs[: args.batch_size])  # warm-up
    t0 = clock()
    net.describe(bevs, batch_size=args.batch_size)
    t_net = (clock() - t0) / n
    print(f'  scan -> BEV       {t_bev1 * 1000:6.1f} ms/scan (1 thread), {t_bevw * 1000:6.1f} ms/scan '
          f'({args.workers} threads)')
    print(f'  BEV -> descriptor {t_net * 1000:6.1f} ms/scan (network, dim {net.dim})')

    for name, describer in (('default network', net), ('training-free', TrainingFreeDescriptor())):
        rates = []
        for _ in range(args.repeats):
            with tempfile.TemporaryDirectory() as tmp:
                t0 = clock()
                build_map(kitti_map_scans(seq, config=cfg, workers=args.workers), describer, Path(tmp) / 'map',
                          batch_size=args.batch_size)
                rates.append(n / (clock() - t0))
        rate = float(np.median(rates))
        target = '  (target >= 30: ' + ('OK)' if rate >= 30 else 'MISSED)') if describer is net else ''
        print(f'  build-map, {name:16s} {rate:6.1f} scans/s{target}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
