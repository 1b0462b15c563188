"""i2p-rec depth-eval: depth accuracy of a depth source against projected Velodyne points."""

from __future__ import annotations

import argparse

from .common import add_kitti_arguments, write_json

HELP = 'measure depth accuracy against LiDAR points projected into the left camera'
DESCRIPTION = """\
Runs a depth source on the left/right images of KITTI-format frames and compares it with the
frame's Velodyne points projected into the left camera (KITTI cam2).

Output JSON:
  {"frames": n, "depth": "sgbm", "valid_fraction": f,
   "bands": {"0-10": {"median_absrel": x, "absrel": x, "rmse": x, "delta1": x, "n": k},
             "10-25": {...}, "25-50": {...}}}
valid_fraction is the share of projected LiDAR points where the source gave a depth.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_kitti_arguments(p, frames_default='0:51:10')
    p.add_argument('--depth', default='sgbm', choices=['sgbm', 'oracle'],
                   help='depth source (default: %(default)s; oracle is LiDAR itself, a sanity check)')
    p.add_argument('--json', default='-', help="output path, or - for stdout (default: %(default)s)")


def run(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from ..cloud import transform
    from ..datasets.kitti import KittiOdometry
    from ..depth import OracleDepth, SgbmDepth, project_points
    from ..depth_eval import depth_errors, summarise

    seq = KittiOdometry(args.kitti_root, args.sequence)
    calib = seq.calib
    camera = calib.camera
    frames = seq.select(args.frames)
    sgbm = SgbmDepth() if args.depth == 'sgbm' else None
    ests, truths, n_truth = [], [], 0
    for frame in tqdm(frames, desc='depth-eval', unit='frame', disable=None):
        left, right = seq.read_pair(frame)
        points_cam = transform(calib.T_cam_velo, frame.read_scan()[:, :3].astype(np.float64))
        estimator = sgbm or OracleDepth(points_cam)
        depth = estimator.estimate(left, right, camera)
        u, v, z = project_points(points_cam, camera)
        e, g, n = depth_errors(depth, u, v, z)
        ests.append(e)
        truths.append(g)
        n_truth += n
    result = {'frames': len(frames), 'depth': args.depth,
              **summarise(np.concatenate(ests), np.concatenate(truths), n_truth)}
    write_json(result, args.json)
    return 0
