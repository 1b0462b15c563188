"""The cost of dropping depth edges (``SgbmConfig.edge_range_px``) in the node's back-end, ``sgbm-fast``.

KITTI sample, frames 0:51:5 (KITTI-size pairs): ``sgbm-fast``'s whole depth estimate with the filter off and on,
interleaved frame by frame, --repeats times each; then the filter alone on one frame's depth map, median of 50.
Prints median milliseconds and the on / off ratio of the same run (the machine is noisy: compare within a run).
Rule (docs/design.md, "E1 for sgbm-fast alone"): the filter alone at most 5 ms.

--cpu-time: one OpenCV thread, and each call timed with ``time.thread_time`` (its CPU work, which other jobs on
a shared machine do not inflate).
Run: .venv/bin/python bench/bench_depth_edges.py [--repeats 3] [--cpu-time]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import cv2
import numpy as np

from i2p_rec_core.datasets.kitti import KittiOdometry
from i2p_rec_core.depth.sgbm import SgbmConfig, SgbmDepth, drop_depth_edges
from i2p_rec_core.errors import I2PRecError
from i2p_rec_core.jobs.demo import find_kitti


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--kitti-root', help='KITTI odometry root with sequence 04 (default: $I2P_REC_KITTI_DIR, else '
                                         '../shared/data/kitti_odometry beside the repository)')
    ap.add_argument('--repeats', type=int, default=3, help='runs of each frame, each way (default 3)')
    ap.add_argument('--cpu-time', action='store_true', help='one OpenCV thread, CPU time of each call')
    args = ap.parse_args(argv)
    if args.repeats < 1:
        print('error: --repeats must be >= 1', file=sys.stderr)
        return 2
    root = args.kitti_root or find_kitti()
    if root is None:
        print('error: the KITTI sample was not found: pass --kitti-root or set I2P_REC_KITTI_DIR', file=sys.stderr)
        return 2
    try:
        seq = KittiOdometry(root, '04')
    except I2PRecError as e:
        print(f'error: KITTI sample at {root}: {e}', file=sys.stderr)
        return 2
    if args.cpu_time:
        cv2.setNumThreads(1)
    clock = time.thread_time if args.cpu_time else time.perf_counter
    cam = seq.calib.camera
    off = SgbmConfig.fast()
    on = dataclasses.replace(off, edge_range_px=1.0)
    estimators = {'off': SgbmDepth(off), 'on': SgbmDepth(on)}
    pairs = [seq.read_pair(f) for f in seq.select('0:51:5')]
    times: dict[str, list[float]] = {'off': [], 'on': []}
    for _ in range(args.repeats):
        for left, right in pairs:
            for name, est in estimators.items():
                t = clock()
                est.estimate(left, right, cam)
                times[name].append((clock() - t) * 1000)
    depth = estimators['off'].estimate(*pairs[len(pairs) // 2], cam)
    alone = []
    for _ in range(50):
        t = clock()
        drop_depth_edges(depth, cam.fx * cam.baseline, on.edge_range_px)
        alone.append((clock() - t) * 1000)
    m_off, m_on, m_alone = (float(np.median(v)) for v in (times['off'], times['on'], alone))
    kind = 'CPU' if args.cpu_time else 'wall'
    print(f'sgbm-fast depth, {len(pairs)} KITTI pairs x {args.repeats} ({kind} ms, median): filter off {m_off:.1f}, '
          f'on {m_on:.1f} (x{m_on / m_off:.2f})')
    print(f'the filter alone ({depth.shape[1]} x {depth.shape[0]}, median of 50): {m_alone:.2f} ms '
          f'({"meets" if m_alone <= 5.0 else "MISSES"} the <= 5 ms rule)')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
