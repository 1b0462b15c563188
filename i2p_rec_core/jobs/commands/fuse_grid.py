"""i2p-rec fuse-grid: fuse a trained BEV network with the training-free grid, the weight chosen on validation."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = 'fuse a trained BEV network with the training-free grid descriptor (weight chosen on validation data)'
DESCRIPTION = """\
Writes a fused checkpoint: the network of --model (its weights unchanged) with the training-free
grid descriptor (the BEV area-averaged to --grid x --grid cells, mean removed, unit norm) fused
in, so that the fused cosine is W cos(grids) + (1 - W) cos(networks) (docs/training.md, --grid).

Every weight of --weights is scored on the --val data with the training loop's own validation
(train.validate: anchors through --depth, LiDAR map of the same sequence; revisit recall@1 with
map rows within --val-exclude-seconds of a query left out, or same-time recall@1 when no query
has a revisit). The best weight is kept; ties go to the higher validation exact-scan recall@1
(same-time: the top-1 is the query's own LiDAR scan, mean over the --val sets), then to the smaller
W (more of the network). The scores of all of them go into the checkpoint's extra.fuse and are
printed as JSON lines.
Choose the validation data as you would for training: never the data you will test on.

--z-min, --ground-cut and --ceiling-deg give the fused model another BEV window than the network was
trained in (the heights, the ground cut and the depth clouds' ceiling only; validation then uses that
window): e.g. a network trained with train --z-min -1.2 on flat synthetic ground, declared with
--z-min -5 --ground-cut 0.45 to cut the ground 0.45 m above a plane fitted to each cloud instead
(docs/design.md, "The same, with the ground cut relative to a plane").

The result is a normal checkpoint for build-map / localize / evaluate / place_node (--model).
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..train import TrainConfig

    d = TrainConfig()
    p.add_argument('--model', required=True, type=Path, help='trained BEV checkpoint (its network is kept as is)')
    p.add_argument('--val', action='append', required=True, metavar='ROOT:SEQ[:a:b[:s]]',
                   help='validation sequence and frame range (repeatable)')
    p.add_argument('--out', required=True, type=Path, help='fused checkpoint to write')
    p.add_argument('--grid', type=int, default=32, metavar='CELLS', help='grid side (default: %(default)s)')
    p.add_argument('--weights', default='0.2,0.3,0.4,0.5,0.6,0.7,0.8', metavar='W,W,...',
                   help='grid weights to try, each in (0, 1) (default: %(default)s)')
    p.add_argument('--depth', default=d.depth,
                   help='depth source of the validation anchors, as in train (default: %(default)s)')
    p.add_argument('--val-exclude-seconds', type=float, default=d.val_exclude_s,
                   help='validation revisit protocol gap in seconds (default: %(default)s)')
    p.add_argument('--z-min', type=float, default=None, metavar='M',
                   help="the fused model's window starts M metres below the camera (default: the network's)")
    p.add_argument('--ground-cut', type=float, default=None, metavar='M',
                   help="the fused model's window keeps only points more than M metres above a ground plane "
                        'fitted to each cloud (default: no cut)')
    p.add_argument('--ceiling-deg', type=float, default=None, metavar='DEG',
                   help="the fused model's window cuts depth clouds to DEG degrees above the horizontal seen from "
                        "the map LiDAR's origin, as train --ceiling-deg (default: the network's)")
    p.add_argument('--threads', type=int, default=0, help='torch CPU threads, 0 = torch default')
    p.add_argument('--cache-dir', type=Path, default=None,
                   help='query-BEV cache shared with train (default: next to --out, fuse_cache/)')


def parse_weights(text: str) -> list[float]:
    """'0.2,0.5' -> [0.2, 0.5]; ConfigError for anything outside (0, 1) or not a number."""
    from ...errors import ConfigError

    try:
        weights = [float(w) for w in text.split(',') if w.strip()]
    except ValueError:
        msg = f'--weights must be comma-separated numbers, got {text!r}'
        raise ConfigError(msg) from None
    if not weights or not all(0.0 < w < 1.0 for w in weights):
        msg = f'--weights must hold numbers in (0, 1), got {text!r}'
        raise ConfigError(msg)
    return sorted(set(weights))


def choose(scores: list[dict]) -> dict:
    """The best of ``scores`` (dicts with score, exact@1, grid_weight): highest score, then highest
    exact@1 (NaN counts as lowest), then the smallest grid_weight."""
    import math

    def exact(s: dict) -> float:
        e = s.get('exact@1')
        return -1.0 if e is None or math.isnan(e) else e

    return max(scores, key=lambda s: (s['score'], exact(s), -s['grid_weight']))


def run(args: argparse.Namespace) -> int:
    import json
    import math
    from dataclasses import replace

    import numpy as np
    import torch

    from ...errors import ConfigError
    from ...model.checkpoint import load_checkpoint, save_checkpoint
    from ...model.descriptor import DescriptorNet, ModelConfig, weights_hash
    from ..train import DataSpec, TrainConfig, load_frame_set, validate

    if args.threads:
        torch.set_num_threads(args.threads)
    weights = parse_weights(args.weights)
    ModelConfig(grid=args.grid, grid_weight=weights[0])  # a bad --grid fails before any data is read
    base, extra = load_checkpoint(args.model)
    if base.config.grid:
        msg = f'{args.model}: already a fused model (grid {base.config.grid}); give the plain network'
        raise ConfigError(msg)
    window = replace(base.bev_config, ground_cut=args.ground_cut,
                     z_min=base.bev_config.z_min if args.z_min is None else args.z_min,
                     ceiling_deg=base.bev_config.ceiling_deg if args.ceiling_deg is None else args.ceiling_deg)
    config = TrainConfig(depth=args.depth, val_exclude_s=args.val_exclude_seconds)
    cache = args.cache_dir or args.out.parent / 'fuse_cache'
    sets = [load_frame_set(DataSpec.parse(s), config.depth, window, crop=config.crop, cache_dir=cache)
            for s in args.val]
    scores, models = [], {}
    for w in weights:
        fused = models[w] = DescriptorNet(
            ModelConfig(**{**base.config.to_dict(), 'grid': args.grid, 'grid_weight': w}), window)
        fused.load_from(base)
        v = validate(fused, sets, config)
        score = v['recall@1'] if math.isnan(v['revisit_recall@1']) else v['revisit_recall@1']
        exacts = [s['exact@1'] for s in v['sets'].values() if s.get('exact@1') is not None]
        scores.append({'grid_weight': w, 'score': score, 'recall@1': v['recall@1'],
                       'revisit_recall@1': v['revisit_recall@1'],
                       'exact@1': float(np.mean(exacts)) if exacts else float('nan'), 'sets': v['sets']})
        print(json.dumps({k: scores[-1][k]
                          for k in ('grid_weight', 'score', 'recall@1', 'revisit_recall@1', 'exact@1')}), flush=True)
    best = choose(scores)
    fused = models[best['grid_weight']]
    fuse = {'from': str(args.model), 'from_hash': weights_hash(base), 'val': list(args.val), 'depth': args.depth,
            'val_exclude_s': args.val_exclude_seconds, 'grid': args.grid, 'scores': scores,
            'chosen': best['grid_weight'], 'bev': window.to_dict()}
    # through JSON: plain floats / lists / dicts only, what the checkpoint's safe loader accepts
    save_checkpoint(args.out, fused, extra={**extra, 'fuse': json.loads(json.dumps(fuse))})
    print(f'wrote {args.out} (grid {args.grid}, weight {best["grid_weight"]}, validation {best["score"]:.3f})')
    return 0
