"""A mono query with motion stereo on 2 cores: the whole Localizer path of a KITTI-size frame, against the mono
network alone and against stereo (sgbm-fast), measured in one run so the ratios hold on a noisy machine.

Streams the KITTI sample (1226x370; its poses + the default odometry noise stand in for odometry) through
``Localizer.localize`` with ``mono`` (motion stereo, the default mono path), ``mono-net`` (the network, frame by
frame) and ``sgbm-fast`` (stereo) on a map of the sample's scans, and prints each path's mean stage times
(depth, cloud, BEV, describe, search, BEV check) and total, the motion-stereo depth split into its parts
(image preparation, corner tracking and motion refinement, the sweep), and the ratios.
Target (Step 11): a mono query <= 100 ms on 2 cores, motion stereo included.
Without the sample (../shared/data/kitti_odometry or $I2P_REC_KITTI_DIR) it says so and measures nothing.
Run: .venv/bin/python bench/bench_motion_stereo.py [--frames 30] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

TARGET_MS = 100.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--frames', type=int, default=30, help='frames streamed per path (default: %(default)s)')
    parser.add_argument('--threads', type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    import cv2

    cv2.setNumThreads(args.threads)
    from i2p_rec_core.datasets.kitti import KittiOdometry
    from i2p_rec_core.depth import OdometryNoise, build_depth, noisy_odometry
    from i2p_rec_core.depth import motion as motion_module
    from i2p_rec_core.jobs.cli import main as cli
    from i2p_rec_core.localizer import Localizer, Query

    root = Path(os.environ.get('I2P_REC_KITTI_DIR', Path(__file__).resolve().parents[2] / 'shared/data/kitti_odometry'))
    if not (root / 'sequences/04').is_dir():
        print(f'KITTI sample not found at {root} (set I2P_REC_KITTI_DIR): nothing to measure')
        return 0
    seq = KittiOdometry(root, '04')
    frames = seq.frames[: args.frames]
    camera = seq.calib.camera
    odometry = noisy_odometry(seq.poses @ seq.T_base_cam, OdometryNoise())
    lefts = [f.read_left() for f in frames]
    rights = [f.read_right() for f in frames]
    with tempfile.TemporaryDirectory() as tmp:
        mp = Path(tmp) / 'map'
        assert cli(['build-map', '--kitti-root', str(root), '--sequence', '04', '--out', str(mp)]) == 0
        results = {}
        for name in ('mono', 'mono-net', 'sgbm-fast'):
            est = build_depth(name)
            stereo = est.needs_right
            loc = Localizer.from_paths(mp, None, depth=est if stereo else None, mono_depth=None if stereo else est)
            parts: dict[str, float] = {}
            if name == 'mono':  # time the motion-stereo parts too
                for part in ('_prepare', '_refine', '_sweep'):
                    orig = getattr(motion_module.MotionStereoDepth, part)

                    def timed(*a, _orig=orig, _part=part, _parts=parts, **k):
                        t = time.perf_counter()
                        out = _orig(*a, **k)
                        _parts[_part] = _parts.get(_part, 0.0) + time.perf_counter() - t
                        return out

                    setattr(est, part, timed.__get__(est))
            timings = []
            for i, f in enumerate(frames):
                query = (Query.stereo(lefts[i], rights[i], camera) if stereo
                         else Query.mono(lefts[i], camera, pose=odometry[f.index]))
                res = loc.localize(query, 10, stamp=f.time)
                if i >= 2:  # the first frames warm up (and have no past for motion stereo)
                    timings.append(res.timing_ms)
            mean = {k: float(np.mean([t[k] for t in timings])) for k in timings[0]}
            results[name] = mean
            line = ', '.join(f'{k} {v:.1f}' for k, v in mean.items())
            print(f'{name:10s} ms per frame: {line}')
            if parts:
                n = len(frames) - 1
                # _sweep includes _refine (called from it)
                print(f'{"":10s} motion stereo: prepare {parts["_prepare"] / n * 1e3:.1f}, refine the motion '
                      f'{parts["_refine"] / n * 1e3:.1f}, sweep {(parts["_sweep"] - parts["_refine"]) / n * 1e3:.1f}')
    mono, net, sgbm = results['mono']['total'], results['mono-net']['total'], results['sgbm-fast']['total']
    print(f'mono (motion stereo) query {mono:.1f} ms: {mono / net:.2f}x the network\'s, {mono / sgbm:.2f}x '
          f'sgbm-fast stereo; target <= {TARGET_MS:.0f} ms: {"met" if mono <= TARGET_MS else "NOT met"}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
