"""``make demo``: the main job end to end on a built-in default, with no data given.

1. Data: the real KITTI odometry sample (sequence 04) when it is found ($I2P_REC_KITTI_DIR or
   ../shared/data/kitti_odometry), else a small synthetic town drive generated here.
2. ``kitti2bag``: the drive -> a rosbag2 (stereo images + CameraInfo, Velodyne, GT poses, /tf_static).
3. The map from the bag's own LiDAR scans + GT poses (``replay --build-map-from-bag``), with the
   default descriptor (the shipped model when installed, else the training-free one).
4. ``replay``: the bag's stereo images through the Localizer -> a results bag with the node's
   topics, recall@1 / recall@1 % against the GT, per-stage timing.
5. A figure: trajectory with top-1 matches coloured correct / wrong, and the BEV of one query
   next to the BEV of its top-1 map scan.

Outputs under ``--out`` (default demo_out/): ``bag/`` (input bag), ``map/``, ``results/``
(results bag), ``demo.png``, ``demo.json``; ``synth/`` holds a generated town (kept and reused).
A rerun replaces the bag, map and results of the previous run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ['SYNTH_DEFAULTS', 'find_kitti', 'main', 'run_demo', 'save_demo_figure']

REPO = Path(__file__).resolve().parents[2]

#: the synthetic drive used when no KITTI sample is found (about a minute to render on 2 cores)
SYNTH_DEFAULTS = {'sequence': '00', 'town_seed': 0, 'drive_seed': 0, 'frames': 60, 'image_size': (624, 188),
                  'blocks': (3, 3)}


def find_kitti() -> Path | None:
    """$I2P_REC_KITTI_DIR, else ../shared/data/kitti_odometry beside the repository."""
    env = os.environ.get('I2P_REC_KITTI_DIR')
    for c in ([Path(env)] if env else []) + [REPO.parent / 'shared' / 'data' / 'kitti_odometry']:
        if (c / 'sequences' / '04' / 'calib.txt').is_file():
            return c
    return None


def save_demo_figure(res, metrics: dict, map_db, query_bev: np.ndarray, match_bev: np.ndarray,
                     titles: tuple[str, str], path: Path, bev_extent: tuple[float, float, float, float],
                     heading: str) -> None:
    """Trajectory (map grey, queries green/red by top-1, red lines to wrong matches) + two BEVs.

    ``res``: the replay's result, ``metrics``: its :func:`~i2p_rec_core.jobs.evaluate.replay_metrics`."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from .viz import save_figure

    fig, axes = plt.subplots(1, 3, figsize=(17, 5.4), gridspec_kw={'width_ratios': [1.3, 1, 1]})
    ax = axes[0]
    mp = map_db.positions
    ax.plot(mp[:, 0], mp[:, 1], '-', color='0.7', lw=3, label=f'map scans ({len(mp)})', zorder=1)
    q = res.gt_positions
    ok = np.all(np.isfinite(q), axis=1)
    correct = np.zeros(len(q), bool)
    correct[ok] = metrics['correct_top1']
    for f, good, xyz, has in zip(res.frames, correct, q, ok):
        if has and not good:
            m = mp[f.ranking[0]]
            ax.plot([xyz[0], m[0]], [xyz[1], m[1]], '-', color='tab:red', lw=0.7, alpha=0.7, zorder=2)
    ax.scatter(q[ok & correct, 0], q[ok & correct, 1], s=14, c='tab:green', zorder=3,
               label=f'query, top-1 correct ({int((ok & correct).sum())})')
    ax.scatter(q[ok & ~correct, 0], q[ok & ~correct, 1], s=14, c='tab:red', zorder=3,
               label=f'query, top-1 wrong ({int((ok & ~correct).sum())}) -> its match')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_xlabel('map x [m]')
    ax.set_ylabel('map y [m]')
    ax.set_title(heading)
    ax.legend(loc='best', fontsize=8)
    ax.grid(alpha=0.3)
    for a, img, title in zip(axes[1:], (query_bev, match_bev), titles):
        a.imshow(img, cmap='magma', extent=bev_extent, vmin=0, vmax=1)
        a.set_title(title, fontsize=10)
        a.set_xlabel('x right [m]')
        a.set_ylabel('y forward [m]')
    save_figure(fig, path)
    plt.close(fig)


def run_demo(out: Path, kitti_root: Path | None, synthetic: bool, frames: int | None, progress: bool) -> dict:
    """Run the demo into ``out``; returns the summary (also written to out/demo.json)."""
    from msg_tools.kitti2bag import convert_odometry
    from msg_tools.replay import build_map_from_bag, replay_bag

    from ..errors import DataError
    from ..localizer import Localizer
    from ..model.checkpoint import load_describer
    from .commands.common import write_json
    from .evaluate import replay_metrics

    out.mkdir(parents=True, exist_ok=True)
    for sub in ('bag', 'map', 'results'):
        # The demo's own outputs of an earlier run; kitti2bag/replay refuse to overwrite by design.
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
    stages: dict[str, float] = {}
    t0 = time.perf_counter()
    root = None if synthetic else (kitti_root or find_kitti())
    if root is not None:
        sequence, frame_spec = '04', None if frames is None else f'0:{frames}'
        source = f'KITTI odometry sequence 04 sample at {root}'
    else:
        from .synth import generate_sequence

        conf = {**SYNTH_DEFAULTS, **({'frames': frames} if frames else {})}
        print(f'no KITTI sample found (or --synthetic): generating a synthetic town drive of {conf["frames"]} '
              f'frames, {conf["image_size"][0]}x{conf["image_size"][1]} ...', flush=True)
        root = generate_sequence(out / 'synth', conf['sequence'], town_seed=conf['town_seed'],
                                 drive_seed=conf['drive_seed'], frames=conf['frames'],
                                 image_size=conf['image_size'], blocks=conf['blocks'],
                                 workers=min(2, os.cpu_count() or 1), progress=progress)
        sequence, frame_spec = conf['sequence'], None
        source = f'synthetic town (town seed {conf["town_seed"]}, drive seed {conf["drive_seed"]})'
    stages['data'] = time.perf_counter() - t0
    print(f'data: {source}', flush=True)

    t = time.perf_counter()
    conv = convert_odometry(root, sequence, out / 'bag', frame_spec, progress=progress)
    stages['kitti2bag'] = time.perf_counter() - t
    print(f'bag: {conv.path} ({conv.frames} frames, {conv.messages} messages, {conv.bytes / 1e6:.0f} MB, '
          f'{conv.messages_per_second:.0f} msgs/s)', flush=True)

    t = time.perf_counter()
    describer = load_describer('default')
    bevs: dict[int, np.ndarray] = {}
    map_dir, map_report = build_map_from_bag(conv.path, out / 'map', describer, progress=progress, bev_sink=bevs)
    stages['map_from_bag'] = time.perf_counter() - t
    print(f'map: {map_dir} ({map_report["scans_in_bag"]} LiDAR scans from the bag, {describer.kind} descriptor)',
          flush=True)

    t = time.perf_counter()
    localizer = Localizer.from_paths(map_dir, top_k=10)
    res = replay_bag(conv.path, localizer, out / 'results', keep_bevs=True, progress=progress)
    m = replay_metrics(res, localizer.database)
    stages['replay'] = time.perf_counter() - t
    if not res.frames or m is None:
        msg = f'replay localized {len(res.frames)} frames (skipped: {res.skipped}); no recall to report'
        raise DataError(msg)

    t = time.perf_counter()
    db = localizer.database
    ok = np.all(np.isfinite(res.gt_positions), axis=1)
    correct = np.zeros(len(res.frames), bool)
    correct[ok] = m['correct_top1']
    # Show a correctly matched query from the middle of the drive (else the middle one).
    order = sorted(range(len(res.frames)), key=lambda i: abs(i - len(res.frames) // 2))
    pick = next((i for i in order if correct[i]), order[0])
    fq = res.frames[pick]
    best = fq.candidates[0]
    cfg = describer.bev_config
    extent = (cfg.x_min, cfg.x_max, cfg.y_min, cfg.y_max)
    verdict = 'correct' if correct[pick] else 'wrong'
    save_demo_figure(
        res, m, db, fq.bev, bevs.get(best.frame, np.zeros_like(fq.bev)),
        (f'query: stereo BEV of frame {fq.frame}', f'top-1 map scan: LiDAR BEV of frame {best.frame} '
                                                    f'(distance {best.distance:.3f}, {verdict})'),
        out / 'demo.png', extent,
        f'{source.split(" at ")[0]}: recall@1 {m["recall@1"]:.2f} ({m["threshold_m"]:g} m)')
    stages['figure'] = time.perf_counter() - t
    stages['total'] = time.perf_counter() - t0

    summary = {
        'source': source,
        'frames': conv.frames,
        'map_scans': len(np.unique(db.frame_ids)),
        'map_rows': len(db),  # map_scans x views
        'descriptor': describer.kind,
        'recall@1': m['recall@1'],
        'recall@1%': m['recall@1%'],
        'recall@1%_n': m['recall@1%_n'],
        'threshold_m': m['threshold_m'],
        'exact@1': m.get('exact@1'),
        'confidence': _confidence_summary([f.confidence for f in res.frames], correct),
        'random_recall@1': m['random_recall@1'],
        'top1_error_m': m['top1_error_m'],
        'frames_localized': len(res.frames),
        'skipped': res.skipped,
        'per_frame_ms': {k: round(v, 2) for k, v in res.timing_ms.items()},
        'stage_seconds': {k: round(v, 2) for k, v in stages.items()},
        'outputs': {'input_bag': str(conv.path), 'map': str(map_dir), 'results_bag': str(res.out),
                    'figure': str(out / 'demo.png')},
    }
    write_json(summary, out / 'demo.json')
    return summary


def _confidence_summary(confidence: list, correct: np.ndarray) -> dict:
    """Median confidence of the right and of the wrong top-1 answers (None where there are none)."""
    conf = np.array([np.nan if c is None else c for c in confidence], dtype=np.float64)

    def median(sel: np.ndarray) -> float | None:
        v = conf[sel & np.isfinite(conf)]
        return float(np.median(v)) if v.size else None

    return {'right_median': median(correct), 'wrong_median': median(~correct)}


def main(argv: list[str] | None = None) -> int:
    from ..errors import I2PRecError

    parser = argparse.ArgumentParser(prog='python -m i2p_rec_core.jobs.demo', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--out', type=Path, default=Path('demo_out'), help='output directory (default: demo_out)')
    parser.add_argument('--kitti-root', type=Path, default=None,
                        help='KITTI odometry root with sequence 04 (default: found automatically)')
    parser.add_argument('--synthetic', action='store_true', help='use a generated town even when KITTI is found')
    parser.add_argument('--frames', type=int, default=None,
                        help='frames to use (KITTI: the first N; synthetic: N generated; default: all / 60)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bars')
    args = parser.parse_args(argv)
    try:
        s = run_demo(args.out, args.kitti_root, args.synthetic, args.frames, not args.no_progress)
    except I2PRecError as err:
        print(f'demo: error: {err}', file=sys.stderr)
        return 2
    ms = s['per_frame_ms']
    print()
    print(f'== i2p_rec demo: {s["source"]}')
    print(f'   {s["frames_localized"]} stereo queries on a {s["map_scans"]}-scan LiDAR map built from the bag, '
          f'{s["descriptor"]} descriptor')
    print(f'   recall@1   {s["recall@1"]:.3f}  (top-1 within {s["threshold_m"]:g} m of the query; '
          f'random guess {s["random_recall@1"]:.3f})')
    print(f'   recall@1%  {s["recall@1%"]:.3f}  (top-{s["recall@1%_n"]})')
    if s['exact@1'] is not None:
        print(f'   exact@1    {s["exact@1"]:.3f}  (top-1 is the query\'s own frame)')
    c = s['confidence']
    if c['right_median'] is not None:
        wrong = (f', wrong ones {c["wrong_median"]:.3f}' if c['wrong_median'] is not None
                 else ' (no wrong answer to compare)')
        print(f'   confidence {c["right_median"]:.3f}  (median of the right answers{wrong}; place_node\'s '
              f'min_confidence gates the hand-off to initialpose on it)')
    print('   per frame  ' + ', '.join(f'{k} {v:.1f} ms' for k, v in ms.items()))
    print('   stages     ' + ', '.join(f'{k} {v:.1f} s' for k, v in s['stage_seconds'].items()))
    if s['skipped']:
        print(f'   skipped    {s["skipped"]}')
    print('   wrote      ' + ', '.join(s['outputs'].values()) + f', {args.out / "demo.json"}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
