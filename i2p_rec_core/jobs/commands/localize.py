"""i2p-rec localize: one stereo pair -> the top-K map scans (rank, index, frame, distance, pose) as JSON."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import (
    add_check_arguments,
    add_gate_arguments,
    add_index_argument,
    add_lateral_argument,
    add_runtime_argument,
)

HELP = 'localize one stereo pair (or, with --mode mono, one image) on a map: top-K map poses as JSON'
DESCRIPTION = """\
Input, either a KITTI-format frame (--kitti-root DIR --sequence 04 --frame i) or explicit files
(--left L.png --right R.png --calib calib.txt, a KITTI odometry calib with P2, P3, Tr).
The pair goes through stereo depth (SGBM), back-projection, the BEV image and the map's describer
(or --model), and the map is searched for the --top-k nearest scans. With --mode mono only the
left image is used (--right is not needed), through a monocular depth back-end (default: `mono`;
one image has no past frames to match against, so `mono` answers it with the shipped network:
motion stereo needs a stream with odometry, as in evaluate, replay and place_node).

Output JSON (--json PATH, or - for stdout):
  {"candidates": [{"rank": 1, "index": i, "frame": f, "distance": d, "check": c,
                   "position": [x, y, z], "orientation": [qx, qy, qz, qw]}, ...],
   "timing_ms": {"depth": .., "cloud": .., "bev": .., "descriptor": .., "search": .., "check": .., "total": ..}}
Poses are base_link in the map frame (REP-103); distance is L2 between normalised descriptors.
When the map stores BEVs, the first --check-k candidates within --check-radius of the top-1 are
re-ranked by full-resolution BEV similarity (the BEV check; "check" is its cosine, null where a
candidate was not checked).
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--map', required=True, type=Path, help='map directory (from i2p-rec build-map)')
    p.add_argument('--model', type=Path, default=None,
                   help="descriptor checkpoint (default: the describer the map's schema names)")
    p.add_argument('--kitti-root', type=Path, help='KITTI odometry root (with --sequence, --frame)')
    p.add_argument('--sequence', default='04', help='sequence (default: %(default)s)')
    p.add_argument('--frame', type=int, help='frame index in the sequence')
    p.add_argument('--left', type=Path, help='left rectified image (instead of --kitti-root)')
    p.add_argument('--right', type=Path, help='right rectified image')
    p.add_argument('--calib', type=Path, help='KITTI odometry calib.txt of the pair')
    p.add_argument('--top-k', type=int, default=10, help='candidates to return (default: %(default)s)')
    p.add_argument('--mode', default='stereo', choices=['stereo', 'mono'],
                   help='stereo pair or single left image (default: %(default)s)')
    p.add_argument('--depth', default=None,
                   help='depth back-end: sgbm, or mono / mono:PATH / mono-net / mono-net:PATH / torchscript:PATH / '
                        'onnx:PATH (see docs/depth_backends.md; default: sgbm in stereo mode, mono in mono mode)')
    p.add_argument('--json', default='-', help='output path, or - for stdout (default: %(default)s)')
    add_check_arguments(p)
    add_lateral_argument(p)
    add_index_argument(p)
    add_runtime_argument(p)
    add_gate_arguments(p)


def run(args: argparse.Namespace) -> int:
    import sys

    from ...calib import CameraMount, read_kitti_odometry_calib, read_kitti_rig_mount
    from ...datasets.kitti import KittiOdometry, parse_frames, read_image
    from ...errors import ConfigError, DataError
    from ...localizer import Localizer, Query
    from .common import check_config, gate_config, write_json

    mono = args.mode == 'mono'
    explicit = (args.left, args.calib) if mono else (args.left, args.right, args.calib)
    if args.kitti_root is not None:
        if any(x is not None for x in explicit) or args.frame is None:
            msg = 'give either --kitti-root with --frame, or --left, --right and --calib (no --right with --mode mono)'
            raise ConfigError(msg)
        seq = KittiOdometry(args.kitti_root, args.sequence)
        frame = seq.frames[parse_frames(str(args.frame), len(seq))[0]]
        left, right = (frame.read_left(), None) if mono else seq.read_pair(frame)
        camera, mount = seq.calib.camera, seq.mount
    elif all(x is not None for x in explicit):
        left, right = read_image(args.left), (None if mono else read_image(args.right))
        if right is not None and left.shape != right.shape:
            msg = f'{args.right}: {right.shape[1]}x{right.shape[0]}, left image is {left.shape[1]}x{left.shape[0]}'
            raise DataError(msg)
        calib = read_kitti_odometry_calib(args.calib, (left.shape[1], left.shape[0]))
        rig = read_kitti_rig_mount(args.calib)
        camera, mount = calib.camera, None if rig is None else CameraMount(rig @ calib.T_cam0_cam)
    else:
        msg = 'give either --kitti-root with --frame, or --left, --right and --calib (no --right with --mode mono)'
        raise ConfigError(msg)
    check, gate = check_config(args), gate_config(args)
    # A calib.txt that declares the rig's mount (T_base_cam0): gravity-aligned BEV, the robot's base_link pose.
    if mono:
        localizer = Localizer.from_paths(args.map, args.model, index=args.index, mono_depth=args.depth or 'mono',
                                         top_k=args.top_k, verify=check, gate=gate, mount=mount,
                                         runtime=args.describer_runtime, lateral_cells=args.lateral_cells)
        result = localizer.localize(Query.mono(left, camera))
    else:
        localizer = Localizer.from_paths(args.map, args.model, index=args.index, depth=args.depth or 'sgbm',
                                         top_k=args.top_k, verify=check, gate=gate, mount=mount,
                                         runtime=args.describer_runtime, lateral_cells=args.lateral_cells)
        result = localizer.localize(Query.stereo(left, right, camera))
    write_json(result.to_dict(), args.json)
    if str(args.json) != '-':
        best = result.candidates[0]
        stages = ', '.join(f'{k} {v:.1f}' for k, v in result.timing_ms.items())
        print(f'best: map index {best.index} (frame {best.frame}), distance {best.distance:.4f}; '
              f'ms: {stages}; wrote {args.json}', file=sys.stdout)
    return 0
