"""i2p-rec train-depth: supervised training of the monocular metric-depth network."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = 'train the monocular depth network on dense (synthetic) or LiDAR depth'
DESCRIPTION = """\
Trains the project's monocular metric-depth network (ResNet-18-layout encoder, U-Net decoder,
canonical-focal inverse-depth outputs at 4 scales + a validity head; see
i2p_rec_core/depth/learned.py) on one or more KITTI-format sequences.

Data specs: ROOT:SEQUENCE[:a:b[:s]], e.g. --train towns:00 --train towns:01:0:300 --val towns:02.
Supervision (--supervision): dense = the sequence's depth_2/ ground truth (synthetic towns from
`i2p-rec synth`), lidar = the Velodyne scan projected into the left camera (KITTI), auto (default)
= dense where depth_2/ exists, else LiDAR, motion = motion stereo from each frame's past frames and the
sequence's poses (poses/SEQ.txt: your robot's odometry; no LiDAR, stereo or labels needed: the recipe to
adapt the network to your own mono camera, docs/depth_backends.md). Loss: scale-invariant log loss (lambda 0.85) at all
scales, pixels off the road plane weighted by --structure-weight, + validity BCE; augmentation:
random zoom crops (focal-length change), flips, photometric jitter, and with --augment heavy the
effects of a real camera the renderer lacks (exposure, colour temperature, vignetting, cast shadows,
motion blur, noise, JPEG; measured: DEPTH_MODEL_CARD.md). Frames are read once into --cache-dir (npz).

Stereo photometric self-supervision (off by default): --photometric-weight W > 0 also reads the
right images (image_3/, KITTI layout) of every training sequence that has them, warps the right
image (the crop's rows, full width, at the crop's scale) into the left crop with the disparity fx *
baseline / depth of the predicted depth (calib.txt's baseline, fx of the training crop) and adds W x
the reconstruction error 0.85 (1 - SSIM) / 2 + 0.15 L1 (Monodepth2's), at all 4 scales, on pixels
that stay inside the right image and, unless --no-automask, where the warp beats the unwarped right
image; plus --smoothness-weight x an edge-aware smoothness term. Sequences without right images
train on depth only. Sequences given with --train-stereo (or all of them with --supervision none)
have no depth targets at all: pure self-supervision (they need image_3/ and a baseline). The
settings go into every checkpoint and the resume state; metrics.jsonl gains photometric, smoothness
and photometric_px (share of the pixels scored). --init fine-tunes a checkpoint (e.g. the shipped
model) instead of a fresh network.

Outputs in --out:
  model.pt        last epoch's network (use it as --depth mono:OUT/model.pt)
  best.pt         lowest validation AbsRel (every epoch's model when there is no --val)
  train_state.pt  model + optimizer + RNG state for --resume (continues exactly)
  metrics.jsonl   one JSON line per epoch (loss, samples/s, validation AbsRel/RMSE/delta1), also printed
Every file is written atomically at the end of each epoch: Ctrl-C leaves the last good epoch.
On 2 cores budget about 8 samples/s per thread at the default 256x128 crops.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..train_depth import SUPERVISION, DepthTrainConfig

    d = DepthTrainConfig()
    p.add_argument('--train', action='append', default=[], metavar='ROOT:SEQ[:a:b[:s]]',
                   help='training sequence and frame range (repeatable; --supervision picks its targets)')
    p.add_argument('--train-stereo', action='append', default=[], metavar='ROOT:SEQ[:a:b[:s]]',
                   help='training sequence used without depth targets, by the stereo photometric loss only '
                        '(repeatable; needs image_3/ and --photometric-weight > 0)')
    p.add_argument('--val', action='append', default=[], metavar='ROOT:SEQ[:a:b[:s]]',
                   help='validation sequence (repeatable; AbsRel/RMSE/delta1 reported every epoch)')
    p.add_argument('--out', required=True, type=Path, help='checkpoint directory')
    p.add_argument('--supervision', default=d.supervision, choices=SUPERVISION,
                   help='depth targets (default: %(default)s)')
    p.add_argument('--epochs', type=int, default=d.epochs, help='epochs (default: %(default)s)')
    p.add_argument('--batch-size', type=int, default=d.batch_size, help='crops per step (default: %(default)s)')
    p.add_argument('--lr', type=float, default=d.lr, help='initial Adam learning rate (default: %(default)s)')
    p.add_argument('--lr-final', type=float, default=d.lr_final,
                   help='learning rate of the last epoch, cosine decay (default: %(default)s)')
    p.add_argument('--crop-width', type=int, default=d.crop_width,
                   help='training crop width at the working resolution, multiple of 32 (default: %(default)s)')
    p.add_argument('--zoom-max', type=float, default=d.zoom_max,
                   help='largest random zoom (focal-length augmentation; default: %(default)s)')
    p.add_argument('--jitter', type=float, default=d.jitter,
                   help='photometric augmentation strength, 0 = off (default: %(default)s)')
    p.add_argument('--augment', default=d.augment, choices=('default', 'heavy'),
                   help='heavy: after the jitter, what real cameras do and the renderer does not (exposure, colour '
                        'temperature, vignetting, cast shadows, motion blur, signal-dependent noise, JPEG), for a '
                        'network meant for real images (default: %(default)s)')
    p.add_argument('--no-flip', action='store_true', help='no horizontal flips')
    p.add_argument('--structure-weight', type=float, default=d.structure_weight,
                   help='loss weight of pixels off the road plane (walls, cars, trees; default: %(default)s)')
    p.add_argument('--camera-height', type=float, default=d.camera_height,
                   help='camera height above the road in metres, to tell road pixels (default: %(default)s)')
    p.add_argument('--samples-per-epoch', type=int, default=d.samples_per_epoch,
                   help='frames drawn per epoch, 0 = all (default: %(default)s)')
    p.add_argument('--val-frames', type=int, default=d.val_frames,
                   help='validation frames per epoch (evenly spaced), 0 = all (default: %(default)s)')
    p.add_argument('--photometric-weight', type=float, default=d.photometric_weight,
                   help='weight of the stereo photometric loss on sequences with right images, 0 = off '
                        '(default: %(default)s)')
    p.add_argument('--smoothness-weight', type=float, default=d.smoothness_weight,
                   help='weight of the edge-aware smoothness term, used only with the photometric loss '
                        '(default: %(default)s)')
    p.add_argument('--no-automask', action='store_true',
                   help='score every in-image pixel in the photometric loss, also where the unwarped right '
                        'image matches better (default: auto-masking on)')
    p.add_argument('--init', type=Path, default=None, metavar='CHECKPOINT',
                   help='fine-tune: start from this mono depth checkpoint (e.g. the shipped '
                        'i2p_rec_core/data/default_depth.pt); its architecture and inference settings are '
                        'the run\'s (--width/--height must agree or be left out)')
    p.add_argument('--width', type=int, default=None, help='network width (channels after the stem; default 32)')
    p.add_argument('--height', type=int, default=None, help='working rows, multiple of 32 (default 128)')
    p.add_argument('--flip-average', action='store_true',
                   help='inference setting stored with the model: average the image and its mirror image')
    p.add_argument('--edge-filter', type=float, default=None,
                   help='inference setting stored with the model: drop pixels whose 3x3 depth ratio exceeds '
                        '1 + this (default 0 = off)')
    p.add_argument('--seed', type=int, default=d.seed, help='seed of init, sampling and augmentation '
                   '(default: %(default)s)')
    p.add_argument('--threads', type=int, default=0, help='torch CPU threads, 0 = torch default')
    p.add_argument('--cache-dir', type=Path, default=None, help='frame cache (default: OUT/cache)')
    p.add_argument('--resume', action='store_true', help='continue from OUT/train_state.pt')


def run(args: argparse.Namespace) -> int:
    import torch

    from ...depth.learned import MonoDepthConfig
    from ...errors import ConfigError
    from ..train import DataSpec
    from ..train_depth import DepthTrainConfig, load_depth_frames, train_depth

    if not args.train and not args.train_stereo:
        msg = 'train-depth needs at least one --train or --train-stereo sequence'
        raise ConfigError(msg)
    if args.train_stereo and not args.photometric_weight > 0:
        msg = '--train-stereo sequences have no depth targets: they need --photometric-weight > 0'
        raise ConfigError(msg)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = {}
    if args.init is not None:
        from ...depth.learned import load_mono_depth

        model = load_mono_depth(args.init)[0].config.to_dict()
    if args.width is not None:
        model['width'] = args.width
    if args.height is not None:
        model['height'] = args.height
    # Inference settings: stored in the checkpoint's config, they do not change training.
    if args.flip_average:
        model['flip_average'] = True
    if args.edge_filter is not None:
        model['edge_filter'] = args.edge_filter
    config = DepthTrainConfig(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, lr_final=args.lr_final, seed=args.seed,
        supervision=args.supervision, crop_width=args.crop_width, zoom_max=args.zoom_max, flip=not args.no_flip,
        jitter=args.jitter, augment=args.augment, samples_per_epoch=args.samples_per_epoch,
        val_frames=args.val_frames, model=model,
        structure_weight=args.structure_weight, camera_height=args.camera_height,
        photometric_weight=args.photometric_weight, smoothness_weight=args.smoothness_weight,
        photometric_automask=not args.no_automask, init=str(args.init) if args.init is not None else '',
    )
    mc = MonoDepthConfig(**model)
    cache = args.cache_dir or args.out / 'cache'
    stereo = config.photometric_weight > 0
    load = [load_depth_frames(DataSpec.parse(s), config.supervision, mc, config.zoom_max, cache, stereo=stereo)
            for s in args.train]
    load += [load_depth_frames(DataSpec.parse(s), 'none', mc, config.zoom_max, cache, stereo=True)
             for s in args.train_stereo]
    val = [load_depth_frames(DataSpec.parse(s), 'auto', mc, config.zoom_max, cache) for s in args.val]
    path = train_depth(load, val, args.out, config, resume=args.resume)
    print(f'wrote {path}')
    return 0
