"""i2p-rec evaluate: recall of image queries against a LiDAR map, the paper's metrics and plots."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import (
    add_check_arguments,
    add_gate_arguments,
    add_index_argument,
    add_kitti_arguments,
    add_lateral_argument,
    add_odometry_noise_argument,
    add_runtime_argument,
    add_sequence_lines_argument,
)

HELP = 'evaluate place recognition: image queries of a sequence against a map (recall@N, plots)'
DESCRIPTION = """\
Runs the images of a KITTI-format sequence (a frame range) through the full query path
(depth -> cloud -> BEV -> descriptor -> search, the Localizer the node uses) against a map
built with `i2p-rec build-map`, and scores the ranked map scans by ground-truth distance.

Protocols:
  same-time  the paper's: the map holds the LiDAR scans of the same sequence; a query's own
             scan is in the map (exact@1 = share of queries whose top-1 is that scan).
  revisit    a place seen again later: the map comes from another drive/pass of the same town
             (then every map row is a candidate), or from the same sequence, when map rows within
             --exclude-seconds of the query are removed from its ranking.
  cross-drive  the map is another drive of the same place (real drives, or a synthetic town's: `i2p-rec
             synth --route-seed/--reverse`): the query poses are brought into the map's frame through the
             frame both sequences declare (sequences/XX/common_frame.json {"name", "T_common_base0": the
             first frame's base_link there, 12 numbers}, or synth.json T_town_base0; recorded in the map's
             schema); every map row is a candidate.
A map row is a positive when it lies within --threshold m of the query (default 10 m).
Queries with no positive in the map are left out of the recalls (counted in the JSON).

Output (--json): recall@1, recall@1% (N = round(1 % of the map), >= 1), recall_at_n {1..25},
threshold_sweep {5..50 m: recall@1}, random_recall@1 (exact expectation of a uniform pick),
top1_error_m {median, p90}, recall@1_at_3m, exact@1 (same-time), recall@1_by_heading (the
queries split by how far their best-aligned positive is turned: 0-30/30-60/60-90/90-180 degrees;
a place seen again only from another direction shares little of the camera's view),
recall@1_by_direction {same, crossing, opposite: queries, recall@1, recall@1_at_3m} (0-45, 45-135,
135-180 degrees), top1_heading_error_deg {median, p90, within_15deg} (the answer's heading against
the query's, over the right answers),
confidence {auc, average_precision, recall_at_precision {0.95, 0.99: recall, min_confidence}}:
how well the answer's confidence (1 - its descriptor distance / the best other place's, 20 m away
or more) tells right from wrong answers, and which min_confidence (place_node) keeps that precision,
queries_refused {reason: count} (frames the Localizer refuses as carrying no place, e.g. an empty
BEV: they count as missed), timing_ms (mean per stage), queries_per_s, counts. --plot: Top-N curve,
recall@1 vs threshold, trajectory coloured by correct / wrong top-1, and precision vs answers kept
as min_confidence rises.
Without --model the describer the map was built with is used.

The BEV check (--check-k, default on when the map stores BEVs) re-ranks each query's first
candidates after the protocol's exclusions, as the node does; the JSON's "check" says whether
it ran. --check-k 0 --rerank-k 0 scores the descriptor ranking alone. Before the check, the re-ranking (--rerank-k K,
default 10) makes the top-1 the one of the first K candidates with the most local-feature matches
when it leads the descriptor's top-1 by --rerank-lead (default 25) matches (a map that stores local
features, a network describer; "check" says whether it ran as "reranked"; --rerank-k 0 = off).
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('--map', required=True, type=Path, help='map directory (from build-map)')
    add_kitti_arguments(p)
    p.add_argument('--model', default=None,
                   help="describer: checkpoint path or 'training-free' (default: the map's own)")
    p.add_argument('--depth', default='sgbm',
                   help='query depth: sgbm (stereo; sgbm-3q / sgbm-fast at 3/4 / half resolution), oracle (the '
                        'LiDAR projected into the image), mono, mono:PATH: '
                        'mono: motion stereo from the left images, the sequence\'s poses standing in for odometry '
                        '(--odometry-noise; the frames within 1 s before a query are its past), the shipped network '
                        'where no past frame is usable; mono-net: the network alone, frame by frame; '
                        'torchscript:PATH or onnx:PATH (docs/depth_backends.md); default: %(default)s')
    add_odometry_noise_argument(p)
    p.add_argument('--protocol', default='same-time', choices=['same-time', 'revisit', 'cross-drive'],
                   help='evaluation protocol (default: %(default)s)')
    p.add_argument('--threshold', type=float, default=10.0, help='positive radius in metres (default: %(default)s)')
    p.add_argument('--exclude-seconds', type=float, default=30.0,
                   help='revisit on the map\'s own sequence: ignore map rows this close in time (default: %(default)s)')
    p.add_argument('--json', default='-', help='output JSON path, or - for stdout (default: %(default)s)')
    p.add_argument('--plot', type=Path, default=None, help='output PNG with the curves and the trajectory')
    p.add_argument('--per-query', type=Path, default=None, metavar='CSV',
                   help='also write one CSV row a query: frame, refused (the reason), answerable, correct, the '
                        "top-1's map row, frame and error (m), the rank of the first positive and (same-time) of "
                        "the query's own scan in the top 25, confidence, heading error (deg)")
    p.add_argument('--sequence-length', type=int, default=1,
                   help='sequence matching over the last N queries of the frame range, in order; it restarts '
                        'where two queries are more than 2 s apart, so use a frame range with a step under 2 s '
                        '(1 = off; i2p_rec_core/retrieval/sequence.py; default: %(default)s)')
    add_sequence_lines_argument(p)
    p.add_argument('--no-mount', action='store_true',
                   help="take the queries' camera as level at base_link even when the sequence declares its mount "
                        '(calib.txt T_base_cam0): no gravity alignment of the BEVs')
    add_check_arguments(p)
    add_lateral_argument(p)
    add_index_argument(p)
    add_runtime_argument(p)
    add_gate_arguments(p)


def _same_sequence(schema: dict, root: Path, sequence: str) -> bool:
    src = schema.get('source') or {}
    try:
        same_root = Path(src.get('root', '')).resolve() == root.resolve()
    except OSError:
        same_root = False
    return same_root and str(src.get('sequence')) == sequence


def cross_drive_poses(schema: dict, seq, poses, same_seq: bool, map_dir: Path):
    """The query sequence's poses in the map's frame, through the frame both drives declare (a town's)."""
    from ...errors import DataError
    from ...map import map_common_frame
    from ..evaluate import cross_drive_transform

    if same_seq:
        msg = (f'--protocol cross-drive: {map_dir} was built from this very sequence ({seq.sequence}); '
               'use a map of another drive (or --protocol revisit)')
        raise DataError(msg)
    map_frame = map_common_frame(schema, map_dir)
    return cross_drive_transform(map_frame, seq.common_frame, f'the map {map_dir}', str(seq.seq_dir)) @ poses


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    import numpy as np
    from tqdm import tqdm

    from ...cloud import transform
    from ...datasets.kitti import KittiOdometry
    from ...depth import OracleDepth, build_depth
    from ...errors import DataError, FrameRefused
    from ...geometry import yaw
    from ...localizer import Localizer, Query
    from ...retrieval.sequence import SequenceConfig
    from ..evaluate import (
        TOP_N,
        MotionFeed,
        evaluate_retrieval,
        exclude_by_time,
        per_query_csv,
        save_evaluation_plot,
    )
    from .common import check_config, gate_config, write_json

    seq = KittiOdometry(args.kitti_root, args.sequence)
    if seq.poses is None:
        msg = f'{args.kitti_root}/poses/{seq.sequence}.txt: evaluation needs ground-truth poses'
        raise DataError(msg)
    frames = seq.select(args.frames)
    check = check_config(args)
    estimator = None if args.depth == 'oracle' else build_depth(args.depth)
    mono = estimator is not None and not estimator.needs_right
    motion = getattr(estimator, 'needs_motion', False)
    # A rig that declares its camera mount (calib.txt T_base_cam0) gets gravity-aligned BEVs and base_link
    # answers; --no-mount takes its camera as level, as a node without camera_mount would.
    mount = None if args.no_mount else seq.mount
    sequence = SequenceConfig(length=args.sequence_length, lines=args.sequence_lines)
    loc = Localizer.from_paths(args.map, args.model, index=args.index, depth=None if mono else estimator,
                               mono_depth=estimator if mono else None, verify=check,
                               sequence=sequence, gate=gate_config(args),
                               mount=mount, runtime=args.describer_runtime,
                               lateral_cells=args.lateral_cells)
    db = loc.database
    calib = seq.calib
    camera = calib.camera.with_mount(mount)
    query_times = np.array([f.time for f in frames])
    candidates = None
    same_seq = _same_sequence(db.schema, args.kitti_root, seq.sequence)
    if args.protocol == 'revisit' and same_seq:
        candidates = exclude_by_time(query_times, db.stamps, args.exclude_seconds)
    query_poses = np.stack([f.pose for f in frames])
    if args.protocol == 'cross-drive':
        query_poses = cross_drive_poses(db.schema, seq, query_poses, same_seq, args.map)
    # motion stereo: the poses as an odometry with --odometry-noise (argparse parses the default too)
    feed = MotionFeed(estimator, seq, frames, args.odometry_noise) if motion else None
    k = max(TOP_N)
    ranked = np.full((len(frames), k), -1, dtype=np.int64)
    confidence = np.full(len(frames), np.nan)
    answer_yaw = np.full(len(frames), np.nan)
    timings: list[dict] = []
    refused: dict[str, int] = {}
    reasons = [''] * len(frames)  # each query's, for --per-query
    t0 = time.perf_counter()
    for i, frame in enumerate(tqdm(frames, desc='evaluate', unit='query', disable=None)):
        if motion:
            query = Query.mono(frame.read_left(), camera, pose=feed.pose(i))
        elif mono:
            query = Query.mono(frame.read_left(), camera)
        elif args.depth == 'oracle':
            left = frame.read_left()
            points_cam = transform(calib.T_cam_velo, frame.read_scan()[:, :3].astype(np.float64))
            query = Query.from_depth(OracleDepth(points_cam).estimate(left, None, camera), camera)
        else:
            query = Query.stereo(*seq.read_pair(frame), camera)
        # The protocol's exclusions go in as the allowed rows, so the Localizer's BEV check and confidence
        # see exactly the map rows this query may be answered by, as the node would on such a map.
        try:
            res = loc.localize(query, k, stamp=frame.time, allowed=None if candidates is None else candidates[i])
        except FrameRefused as err:  # no answer: the query counts as missed (its ranking stays empty)
            refused[err.reason] = refused.get(err.reason, 0) + 1
            reasons[i] = err.reason
            continue
        idx = [c.index for c in res.candidates]
        ranked[i, : len(idx)] = idx
        confidence[i] = np.nan if res.confidence is None else res.confidence
        if res.candidates:
            answer_yaw[i] = yaw(res.candidates[0].pose[None])[0]
        timings.append(res.timing_ms)
    elapsed = time.perf_counter() - t0
    same_time = same_seq and args.protocol == 'same-time'
    query_xyz = query_poses[:, :3, 3]
    ev = evaluate_retrieval(
        ranked, query_xyz, db.positions, args.threshold, candidates=candidates,
        # exact@1 only where the query's own scan can be retrieved: same-time on the map's own sequence
        query_frames=np.array([f.index for f in frames]) if same_time else None,
        map_frames=db.frame_ids if same_time else None, extra_thresholds=(3.0,),
        query_yaw=yaw(query_poses), map_yaw=db.scan_yaw, confidence=confidence, answer_yaw=answer_yaw,
    )
    report = {
        'protocol': args.protocol, 'depth': args.depth, 'map': str(args.map),
        'describer': loc.describer.kind, 'sequence': seq.sequence, 'frames': args.frames or ':',
        'exclude_seconds': args.exclude_seconds if candidates is not None else None,
        'check': {'applied': loc.checks, 'k': check.k,
                  'radius_m': check.radius_m if np.isfinite(check.radius_m) else None,  # None: unlimited
                  'shift_m': check.shift_m, 'rerank_k': check.rerank_k, 'rerank_lead': check.rerank_lead,
                  'rerank_weight': check.rerank_weight,
                  'reranked': loc.reranks},
        'sequence_length': args.sequence_length, 'sequence_lines': args.sequence_lines,
        'lateral_cells': args.lateral_cells,
        'odometry_noise': args.odometry_noise.describe() if motion else None,
        'camera_mount': None if seq.mount is None else ('ignored' if args.no_mount else seq.mount.to_dict()),
        **ev.report,
        'queries_refused': refused,
        'timing_ms': {key: float(np.mean([t[key] for t in timings])) for key in timings[0]} if timings else {},
        'queries_per_s': len(frames) / elapsed,
    }
    write_json(report, args.json)
    if args.per_query is not None:
        from ...io import atomic_write_bytes

        table = per_query_csv(ev, np.array([f.index for f in frames]), db.frame_ids, reasons, yaw(query_poses),
                              answer_yaw, same_time)
        atomic_write_bytes(args.per_query, table.encode())
    if args.plot is not None:
        save_evaluation_plot(ev, args.plot, title=f'{loc.describer.kind}, {args.depth} depth, {args.protocol}, '
                                                  f'seq {seq.sequence}, {args.threshold:g} m')
    exact = f", exact@1 {report['exact@1']:.3f}" if 'exact@1' in report else ''
    p99 = report['confidence']['recall_at_precision']['0.99']
    gate = (f"; at 99 % precision {p99['recall']:.3f} kept (min_confidence {p99['min_confidence']:.3f})"
            if p99['min_confidence'] is not None else '')
    print(f"recall@1 {report['recall@1']:.3f} (random {report['random_recall@1']:.3f}), "
          f"recall@1% {report['recall@1%']:.3f}, recall@1 at 3 m {report['recall@1_at_3m']:.3f}{exact}{gate}; "
          f"{len(frames)} queries, {report['queries_per_s']:.1f} queries/s",
          file=sys.stderr if args.json == '-' else sys.stdout, flush=True)
    return 0
