"""i2p-rec train: cross-modal lazy-triplet training of the BEV descriptor (or the -Points baseline)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = 'train a descriptor with cross-modal lazy triplets (image BEV anchors vs LiDAR BEVs)'
DESCRIPTION = """\
Trains the I2P-Rec descriptor (ResNet-34 to layer2 + NetVLAD on 125x125 BEVs) or, with
--representation points, the PointNetVLAD "-Points" baseline, on one or more KITTI-format
sequences (real or synthetic, e.g. from `i2p-rec synth`).

Data specs: ROOT:SEQUENCE[:a:b[:s]], e.g. --train data/towns:00:0:3000 --train data/towns:01
(frames as a Python slice). Anchors are the BEVs of the left/right images through --depth
(sgbm = stereo SGBM, oracle = the frame's LiDAR projected into the image); positives are LiDAR
BEVs within --pos-radius m (and 60 deg heading), negatives beyond --neg-radius m, of the same
sequence. 2 positives, 10 negatives, lazy triplet loss with margin 0.5, random negatives for
--hard-after epochs, then hard ones mined from a descriptor cache refreshed every epoch.

Query BEVs are computed once and cached (npz) in --cache-dir. Outputs in --out:
  model.pt        last epoch's model (load it with --model in build-map / localize / evaluate)
  best.pt         best validation recall@1 (revisit recall when the validation data has revisits)
  train_state.pt  model + optimizer + RNG state for --resume (continues exactly)
  metrics.jsonl   one JSON line per epoch (loss, triplets/s, validation recall), also printed
Every file is written atomically at the end of each epoch: Ctrl-C (or SIGTERM) leaves the last
finished epoch; --resume with the same settings (a larger --epochs is fine) continues it exactly.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..train import TrainConfig

    d = TrainConfig()
    p.add_argument('--train', action='append', required=True, metavar='ROOT:SEQ[:a:b[:s]]',
                   help='training sequence and frame range (repeatable)')
    p.add_argument('--val', action='append', default=[], metavar='ROOT:SEQ[:a:b[:s]]',
                   help='validation sequence (repeatable; recall@1 reported every epoch)')
    p.add_argument('--out', required=True, type=Path, help='checkpoint directory')
    p.add_argument('--representation', default=d.representation, choices=['bev', 'points'],
                   help='bev = I2P-Rec (default), points = PointNetVLAD baseline')
    p.add_argument('--depth', default=d.depth,
                   help='depth source of the anchors: sgbm, oracle, or a mono back-end (mono: motion stereo, the '
                        'poses as odometry with evaluate\'s default noise; mono-net: the network alone; mono:PATH, '
                        'mono-net:PATH, torchscript:PATH, onnx:PATH; docs/depth_backends.md) for a mono-I2P model '
                        '(default: %(default)s)')
    p.add_argument('--epochs', type=int, default=d.epochs, help='epochs (default: %(default)s)')
    p.add_argument('--batch-size', type=int, default=d.batch_size, help='anchors per step (default: %(default)s)')
    p.add_argument('--lr', type=float, default=d.lr, help='Adam learning rate (default: %(default)s)')
    p.add_argument('--margin', type=float, default=d.margin, help='triplet margin m (default: %(default)s)')
    p.add_argument('--pos-radius', type=float, default=d.pos_radius, help='positive radius m (default: %(default)s)')
    p.add_argument('--neg-radius', type=float, default=d.neg_radius, help='negative radius m (default: %(default)s)')
    p.add_argument('--cross-drive', action='append', default=[], metavar='QUERIES,MAP',
                   help='a pair of data specs of two drives of one place (a synthetic town: synth --route-seed, '
                        '--reverse): the first drive\'s images are anchors against the second\'s LiDAR (with '
                        '--views), positives by their poses in the town frame; other parked cars, and a drive the '
                        'other way meets the rear views at every frame (repeatable)')
    p.add_argument('--views', default=d.views,
                   help="the LiDAR side's views of each scan, as build-map --views (1 = the camera's view only, "
                        "as before; 0,180:3.5 = the map's default: a later pass the other way is trained against an "
                        "earlier pass's rear view, with only what a camera there would see, as build-map renders it "
                        "(YAW:LEFT:all: every point, as v6 and v7 were trained); default: %(default)s)")
    p.add_argument('--z-min', type=float, default=d.z_min, metavar='M',
                   help='BEV model: the height of the BEV window\'s lower edge, metres in the level camera frame '
                        '(z up), on both sides (default: %(default)s, the paper\'s; -1.2 leaves out the ground, about '
                        '1.65 m below a car\'s camera). The model records its window: maps and queries of it use the '
                        'same one')
    p.add_argument('--ceiling-deg', type=float, default=None, metavar='DEG',
                   help='BEV model: the anchors (depth clouds) keep only the points at most DEG degrees above the '
                        "horizontal seen from the map LiDAR's origin, what a LiDAR whose upper beam points that far "
                        'up could see (2.5 = the HDL-64E\'s +2.0 deg and 0.5 for the depth\'s noise; default: no '
                        'ceiling). The model records it: its queries are cut the same way',
                   )
    p.add_argument('--hard-after', type=int, default=d.hard_after,
                   help='epochs of random negatives before hard mining (default: %(default)s)')
    p.add_argument('--triplets-per-epoch', type=int, default=d.triplets_per_epoch,
                   help='anchors drawn per epoch, 0 = all (default: %(default)s)')
    p.add_argument('--num-points', type=int, default=d.num_points,
                   help='points per set for the points baseline (default: %(default)s)')
    p.add_argument('--coords', action='store_true',
                   help='BEV model: append normalised row/column planes to the input (CoordConv), so the '
                        'orderless NetVLAD pooling can use where structure lies around the vehicle')
    p.add_argument('--grid', type=int, default=0, metavar='CELLS',
                   help='BEV model: fuse the training-free grid descriptor (CELLS x CELLS) into the descriptor; '
                        'the network is trained through the fused distance (default: 0, the paper\'s network)')
    p.add_argument('--grid-weight', type=float, default=0.8, metavar='W',
                   help='with --grid: the grid\'s share W of the fused cosine, 0 < W < 1 (default: %(default)s)')
    p.add_argument('--init', type=Path, default=None, metavar='CHECKPOINT',
                   help='BEV model: start from this checkpoint\'s weights (fine-tuning; with --coords the new '
                        'coordinate planes start at zero weight) instead of a fresh network')
    p.add_argument('--val-exclude-seconds', type=float, default=d.val_exclude_s,
                   help='validation revisit protocol: map rows within this many seconds of a query are left out '
                        '(also the gap that makes a training positive a revisit in the log) (default: %(default)s)')
    p.add_argument('--seed', type=int, default=d.seed, help='seed of init and sampling (default: %(default)s)')
    p.add_argument('--threads', type=int, default=0, help='torch CPU threads, 0 = torch default')
    p.add_argument('--cache-dir', type=Path, default=None, help='query-BEV cache (default: OUT/cache)')
    p.add_argument('--resume', action='store_true', help='continue from OUT/train_state.pt')


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    import signal

    import torch

    from ...errors import ConfigError
    from ..train import DataSpec, TrainConfig, cross_drive_set, load_frame_set, train

    if args.threads:
        torch.set_num_threads(args.threads)
    # `kill` (SIGTERM) stops a background run like Ctrl-C does: at once, leaving the last finished epoch.
    signal.signal(signal.SIGTERM, _raise_interrupt)
    config = TrainConfig(
        representation=args.representation, depth=args.depth, epochs=args.epochs, batch_size=args.batch_size,
        lr=args.lr, margin=args.margin, pos_radius=args.pos_radius, neg_radius=args.neg_radius,
        hard_after=args.hard_after, triplets_per_epoch=args.triplets_per_epoch, seed=args.seed,
        num_points=args.num_points, init=str(args.init) if args.init else '',
        val_exclude_s=args.val_exclude_seconds, views=str(args.views), cross_drive=';'.join(args.cross_drive),
        z_min=args.z_min, ceiling_deg=args.ceiling_deg,
    )
    model_config = {}
    if args.coords:
        model_config['coords'] = True
    if args.grid:
        model_config.update(grid=args.grid, grid_weight=args.grid_weight)
    if model_config:
        if config.representation != 'bev':
            msg = '--coords and --grid apply to the BEV model only'
            raise ConfigError(msg)
        from ...model.descriptor import ModelConfig

        ModelConfig(**model_config)  # a bad --grid / --grid-weight fails now, before the data is read
    cache = args.cache_dir or args.out / 'cache'
    bev = config.bev_config
    train_sets = [load_frame_set(DataSpec.parse(s), config.depth, bev, crop=config.crop, num_points=config.num_points,
                                 cache_dir=cache) for s in args.train]
    val_sets = [load_frame_set(DataSpec.parse(s), config.depth, bev, crop=config.crop, num_points=config.num_points,
                               cache_dir=cache) for s in args.val]
    pairs = []
    for spec in args.cross_drive:
        parts = spec.split(',')
        if len(parts) != 2:
            msg = f'--cross-drive {spec!r}: expected QUERIES,MAP (two data specs)'
            raise ConfigError(msg)
        q_spec, m_spec = DataSpec.parse(parts[0]), DataSpec.parse(parts[1])
        q, m = (load_frame_set(x, config.depth, bev, crop=config.crop, num_points=config.num_points,
                               cache_dir=cache) for x in (q_spec, m_spec))
        pairs.append((cross_drive_set(q, q_spec, m_spec), m))
    path = train(train_sets, val_sets, args.out, config, model_config=model_config or None,
                 resume=args.resume, cross_pairs=pairs)
    print(f'wrote {path}')
    return 0
