"""One stereo query through the Localizer on the KITTI sample: the per-stage table (median ms).

Map: all 51 LiDAR scans of the sample. Queries: stereo pairs of frames 0:51:5, each run
--repeats times. Describers: training-free and the default network (ResNet-34/layer2 +
NetVLAD-64, random weights with k-means centres: same speed as trained ones).
Target on 2 cores: total <= 150 ms (SGBM about 120 ms of it).

--cpu-time: one thread everywhere (OpenBLAS, OpenCV, torch) and the Localizer timed with
``time.thread_time``: the CPU work of each stage, which other jobs on a shared machine do not
inflate the way they inflate wall time (an upper bound of the uncontended 2-core wall time).
Run: .venv/bin/python bench/bench_query.py [--repeats 3] [--cpu-time]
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

import cv2
import numpy as np
import torch

from i2p_rec_core.datasets.kitti import KittiOdometry
from i2p_rec_core.localizer import Localizer, Query
from i2p_rec_core.mapping import build_map, kitti_map_scans
from i2p_rec_core.model import DescriptorNet, TrainingFreeDescriptor, save_checkpoint

STAGES = ('depth', 'cloud', 'bev', 'descriptor', 'search', 'check', 'total')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--cpu-time', action='store_true', help='single-thread CPU time per stage (see above)')
    args = parser.parse_args()
    if args.cpu_time:
        torch.set_num_threads(1)
        cv2.setNumThreads(1)
        Localizer.clock = staticmethod(time.thread_time)
    root = Path(os.environ.get('I2P_REC_KITTI_DIR', Path(__file__).resolve().parents[2] / 'shared/data/kitti_odometry'))
    if not (root / 'sequences/04').is_dir():
        print(f'bench_query: KITTI sample not found at {root}; set I2P_REC_KITTI_DIR')
        return 0
    seq = KittiOdometry(root, '04')
    cam = seq.calib.camera
    pairs = [seq.read_pair(f) for f in seq.frames[::5]]
    torch.manual_seed(0)
    net = DescriptorNet()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scans = list(kitti_map_scans(seq))
        net.init_netvlad(np.stack([s.bev for s in scans[:16]]))
        ckpt = save_checkpoint(tmp / 'net.pt', net)
        for name, describer, model in (('training-free', TrainingFreeDescriptor(), 'training-free'),
                                       ('network', net, ckpt)):
            build_map(scans, describer, tmp / name)
            loc = Localizer.from_paths(tmp / name, model, top_k=10)
            loc.localize(Query.stereo(*pairs[0], cam))  # warm-up
            times = {k: [] for k in STAGES}
            for _ in range(args.repeats):
                for left, right in pairs:
                    t = loc.localize(Query.stereo(left, right, cam)).timing_ms
                    for k in STAGES:
                        times[k].append(t[k])
            rows[name] = {k: float(np.median(v)) for k, v in times.items()}
    n = len(pairs) * args.repeats
    # Other work on the machine slows every figure: the load says how much to trust them.
    print(f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs')
    clock = 'CPU time of the one thread' if args.cpu_time else 'wall time'
    print(f'one stereo query (1226x370), map of 51 scans, median of {n} queries, {clock}, torch threads '
          f'{torch.get_num_threads()}, OPENBLAS_NUM_THREADS={os.environ.get("OPENBLAS_NUM_THREADS", "unset")} (ms):')
    print(f'  {"stage":12s}' + ''.join(f'{name:>15s}' for name in rows))
    for k in STAGES:
        print(f'  {k:12s}' + ''.join(f'{r[k]:15.1f}' for r in rows.values()))
    for name, r in rows.items():
        print(f'  {name}: total {r["total"]:.1f} ms (target <= 150: {"OK" if r["total"] <= 150 else "MISSED"})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
