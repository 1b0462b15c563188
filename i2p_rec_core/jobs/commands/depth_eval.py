"""i2p-rec depth-eval: depth accuracy of a depth source against projected Velodyne points."""

from __future__ import annotations

import argparse

from .common import add_kitti_arguments, add_odometry_noise_argument, write_json

HELP = 'measure depth accuracy against LiDAR points projected into the left camera'
DESCRIPTION = """\
Runs a depth source on the left/right images of KITTI-format frames and compares it with the
frame's Velodyne points projected into the left camera (KITTI cam2).

--depth takes every back-end of the depth factory: sgbm (stereo), mono (motion stereo: the
sequence's poses stand in for odometry, with --odometry-noise, and the frames within 1 s before
each measured frame are its past; the shipped network where none is usable), mono-net (the
network alone), mono:PATH / mono-net:PATH (a network from `i2p-rec train-depth`), motion,
torchscript:PATH / onnx:PATH (a model of your own with its sidecar, docs/depth_backends.md), or
oracle (the LiDAR itself, a sanity check).

Output JSON:
  {"frames": n, "depth": "sgbm", "depth_ms": t, "valid_fraction": f, "sources": {...}, "perturb": null,
   "bands": {"0-10": {"median_absrel": x, "absrel": x, "rmse": x, "delta1": x, "n": k},
             "10-25": {...}, "25-50": {...}}}
perturb is --perturb's seed (null: the images as they are); valid_fraction is the share of
projected LiDAR points where the source gave a depth; depth_ms
the median time of one estimate; sources (mono, motion) how many frames each way got their depth
(motion, fallback, none).
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_kitti_arguments(p, frames_default='0:51:10')
    from ...depth.factory import DEPTH_SPEC_HELP

    p.add_argument('--depth', default='sgbm',
                   help=f'{DEPTH_SPEC_HELP}, or oracle (LiDAR itself, a sanity check); default: %(default)s')
    p.add_argument('--camera-height', type=float, default=None,
                   help='metres above the road, for relative models with ground alignment (default: the sidecar\'s)')
    p.add_argument('--perturb', type=int, default=None, metavar='SEED',
                   help='degrade each left image as train-depth --augment heavy does (drawn from SEED and the '
                        'frame index, so runs compare): how a depth source holds up under camera effects the '
                        'renderer lacks (default: the images as they are)')
    add_odometry_noise_argument(p)
    p.add_argument('--json', default='-', help="output path, or - for stdout (default: %(default)s)")


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np
    from tqdm import tqdm

    from ...cloud import transform
    from ...datasets.kitti import KittiOdometry
    from ...depth import OracleDepth, build_depth, project_points
    from ..depth_eval import depth_errors, summarise
    from ..evaluate import MotionFeed
    from ..train_depth import degrade

    seq = KittiOdometry(args.kitti_root, args.sequence)
    calib = seq.calib
    camera = calib.camera
    frames = seq.select(args.frames)
    # Built before reading any frame: a bad back-end name or model file fails at once.
    built = None if args.depth == 'oracle' else build_depth(args.depth, camera_height=args.camera_height)
    motion = getattr(built, 'needs_motion', False)
    feed = MotionFeed(built, seq, frames, args.odometry_noise) if motion else None  # a live camera's stream
    ests, truths, n_truth, times, sources = [], [], 0, [], {}
    for i, frame in enumerate(tqdm(frames, desc='depth-eval', unit='frame', disable=None)):
        left, right = seq.read_pair(frame)
        if args.perturb is not None:
            rng = np.random.default_rng([args.perturb, frame.index])
            left = degrade(left, rng)
        points_cam = transform(calib.T_cam_velo, frame.read_scan()[:, :3].astype(np.float64))
        estimator = built or OracleDepth(points_cam)
        pose = feed.pose(i) if motion else None
        t0 = time.perf_counter()
        if motion:
            depth = built.estimate(left, None, camera, pose=pose, stamp=frame.time)
            sources[built.last_source] = sources.get(built.last_source, 0) + 1
        else:
            depth = estimator.estimate(left, right, camera)
        times.append(time.perf_counter() - t0)
        u, v, z = project_points(points_cam, camera)
        e, g, n = depth_errors(depth, u, v, z)
        ests.append(e)
        truths.append(g)
        n_truth += n
    result = {'frames': len(frames), 'depth': args.depth, 'depth_ms': float(np.median(times) * 1000),
              'sources': sources or None, 'perturb': args.perturb,
              'odometry_noise': args.odometry_noise.describe() if motion else None,
              **summarise(np.concatenate(ests), np.concatenate(truths), n_truth)}
    write_json(result, args.json)
    return 0
