"""i2p-rec build-map: a LiDAR map (descriptor + pose per scan) from a KITTI-format sequence."""

from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path

from .common import add_kitti_arguments

HELP = 'build a map directory (one descriptor + pose per LiDAR scan) from a KITTI odometry sequence'
DESCRIPTION = """\
Reads the Velodyne scans and ground-truth poses of a KITTI-format sequence, turns each scan
into its BEV image (window + camera-frustum crop by default, like the camera queries), describes
the BEVs in batches and writes a map directory:

  OUT/schema.json      format version, count, dim, dtype, metric, describer identity
                       (kind, config, model hash, BEV config), crop, PCA, source, file checksums
  OUT/descriptors.npy  float32 [N, D] (float16 with --float16)
  OUT/poses.npy        float64 [N, 7]: x y z qx qy qz qw of base_link in map (REP-103)
  OUT/stamps.npy, OUT/frame_ids.npy
  OUT/bevs.npy         uint8 [N, 125, 125] the scans' BEVs, for the BEV check of queries
                       (about 15 kB a scan; --no-bevs leaves them out)
  OUT/local.npy        int8 [N, 16, 16, 128] the rows' local features, for the re-ranking by
                       local-feature matches of queries (32 kB a row; a network describer's, stored
                       with the BEVs; --no-local-features leaves them out)

The directory is written beside OUT under a hidden name and renamed into place when complete:
an interrupted build leaves no map. Descriptor: --model PATH (a checkpoint), or --descriptor
training-free | default (default: the shipped model i2p_rec_core/data/i2p_fused_bev.pt when it is
installed, else training-free). Prints scans/s at the end. A sequence whose calib.txt declares the
rig's camera mount (T_base_cam0) gets gravity-aligned BEVs, and the mount is recorded in the schema.

--views: the views kept of each 360 deg scan, one map row each (OUT/view_yaw.npy): the camera's cone
turned to other headings and moved sideways. The default, 0,180:3.5, keeps the camera's view and the
rear seen from the next lane to the left, so a street driven the other way is recognised and the
answer's pose is that lane's, heading the other way. A view other than the camera's own keeps only
the LiDAR points a camera at the view would see (those behind a nearer surface from there are left
out: docs/design.md, "Views that see what a camera there would see"); YAW:LEFT:all keeps every point,
as maps built before 2026-12-18. Map size and search time grow with the number of views (2x by
default); --views 1 gives the paper's map of the camera's cone alone.

--engine ray describes the scans in shards by Ray actors (one a core) and writes the same map as the
serial build (descriptors equal to 1e-5): on this machine by default (Ray started on the loopback
address with the machine's cores, stopped after), or on a cluster with --address (ray://HOST:10001 or
HOST:6379; every machine must see --kitti-root at the same path; the describer is shipped to the
workers by Ray; Ray pays from about a thousand scans on 2 cores: docs/model_and_map.md). Maps of several
drives: --sequence 70,71 (drives that declare a common frame, one Ray start for all; one whitening fitted
on all their rows), or build each (--pca-from the first when the first is whitened) and join them with
i2p-rec map-merge.

--pca-dim auto (the default): a map of 1,792 rows or more (900 scans of two views) has its rows whitened,
fitted on the map itself, to 256 dimensions (each principal axis scaled by its variance^-1/4): on validation
towns it answered more queries across drives, and its rows are 1 kB instead of 72 kB. It moves the answers'
confidence scale: calibrate place_node's min_confidence on the map (README). --pca-dim none keeps the rows.

--index: a map of 50,000 rows or more gets a persisted FAISS index (i2p-rec map-index; auto), searched
by localize, evaluate, replay and place_node; below that the exact search is the fastest and none is
stored.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ...mapping import AUTO_WHITEN_POWER, AUTO_WHITEN_ROWS

    add_kitti_arguments(p, required=False)
    p.add_argument('--bag', action='append', type=Path, default=None, metavar='BAG',
                   help='instead of --kitti-root: a rosbag2 with LiDAR scans, ground-truth poses, /tf_static and the '
                        'left CameraInfo (as kitti2bag writes, or a robot records); repeat it for one map of several '
                        "bags, whose poses must be in one map frame (each row keeps its bag)")
    which = p.add_mutually_exclusive_group()
    which.add_argument('--model', type=Path, help='descriptor checkpoint (.pt)')
    which.add_argument('--descriptor', default='default', choices=['default', 'training-free'],
                       help='named describer when --model is not given (default: %(default)s)')
    which.add_argument('--query', choices=['stereo', 'mono'], default=None,
                       help="the queries the map will answer: stereo = the default describer; mono = the shipped "
                            "describer for mono-depth queries (i2p_mono_fused_bev.pt, DEPTH_MODEL_CARD.md), to be "
                            'queried with evaluate/localize --depth mono or place_node mode mono')
    p.add_argument('--out', required=True, type=Path, help='map directory to write')
    p.add_argument('--crop', default='frustum', choices=['frustum', 'window'],
                   help='LiDAR crop (default: %(default)s; queries are camera clouds, so frustum matches them)')
    p.add_argument('--batch-size', type=int, default=32, help='BEVs described per batch (default: %(default)s)')
    p.add_argument('--workers', type=int, default=2,
                   help='threads computing scan BEVs ahead of the describer (default: %(default)s)')
    p.add_argument('--pca-dim', default='auto',
                   help='fit PCA-whitening on the map descriptors down to this dimension; auto = 256 for a map of '
                        f'{AUTO_WHITEN_ROWS:,} rows or more, each axis scaled by its variance^-{AUTO_WHITEN_POWER:g} '
                        '(partial whitening: it lifts recall on validation, and keeps a large map\'s rows compact), '
                        'none below; none = never; N = N dimensions, fully whitened unless --whiten-power '
                        '(default: %(default)s)')
    p.add_argument('--whiten-power', type=float, default=None,
                   help=f'the whitening\'s power, in (0, 0.5]: 0.5 = full (unit variance), {AUTO_WHITEN_POWER:g} = '
                        f'partial (default: {AUTO_WHITEN_POWER:g} with --pca-dim auto, 0.5 with --pca-dim N)')
    p.add_argument('--no-whiten', action='store_true', help='with --pca-dim: plain PCA, no whitening')
    p.add_argument('--index', default='auto', choices=('auto', 'none', 'flat', 'ivf', 'ivfsq', 'hnsw'),
                   help='the persisted FAISS index built after the map (as i2p-rec map-index --kind; auto = none '
                        'below 50,000 rows, ivfsq above; none = no index; default: %(default)s)')
    p.add_argument('--engine', default='serial', choices=('serial', 'ray'),
                   help='serial: this process (--workers threads project scans); ray: Ray tasks, locally or on '
                        '--address (default: %(default)s)')
    p.add_argument('--address', default=None,
                   help='--engine ray: the Ray cluster to run on (default: start Ray on this machine)')
    p.add_argument('--shards', type=int, default=None,
                   help='--engine ray: pieces the frames are cut into (default: 4 a CPU, none over 256 frames)')
    p.add_argument('--pca-from', type=Path, default=None, metavar='MAP',
                   help="apply that map's PCA-whitening instead of fitting one, so the two maps can be merged "
                        '(i2p-rec map-merge); the map must be of the same describer')
    p.add_argument('--float16', action='store_true', help='store descriptors as float16 (half the size)')
    p.add_argument('--overwrite', action='store_true',
                   help='replace an existing map at --out (only a map directory: anything else is refused)')
    p.add_argument('--no-bevs', action='store_true',
                   help='do not store the scans\' BEVs (smaller map; queries then get no BEV check)')
    local = p.add_mutually_exclusive_group()
    local.add_argument('--local-features', dest='local_features', action='store_const', const=True, default=None,
                       help='store each scan\'s local features (int8, 32 kB a row with the default network) for the '
                            're-ranking by local-feature matches of queries (--rerank-k of localize / evaluate / '
                            'replay, place_node rerank_k), and fail without the BEVs or a network describer '
                            '(default: stored whenever those are there)')
    local.add_argument('--no-local-features', dest='local_features', action='store_const', const=False,
                       help='do not store them (a smaller map, 32 kB a row less; its queries get no re-ranking)')
    p.add_argument('--views', default=None,
                   help='views of each 360 deg scan: a count (1 = the camera\'s cone only, the paper\'s map; 2 = '
                        'and the rear; 4 = every 90 deg) or YAW[:LEFT[:all]],... in degrees and metres to the '
                        'left (default: 0,180:3.5 = the camera\'s view and the rear seen from one lane to the left, '
                        'where the other direction drives in right-hand traffic; 0,180:-3.5 for left-hand '
                        'traffic). A view keeps what a camera there would see; :all keeps every LiDAR point of it')


def auto_pca_dim(spec: str | int | None, rows: int, dim: int, pca_from: bool = False) -> int | None:
    """--pca-dim: an integer, ``none``, or ``auto`` (:func:`~i2p_rec_core.mapping.auto_whitening`: 256 from 1,792
    rows on of a wider describer, else none; none when ``--pca-from`` gives the PCA)."""
    from ...errors import ConfigError
    from ...mapping import auto_whitening

    text = 'none' if spec is None else str(spec).strip().lower()
    if text == 'none':
        return None
    if text == 'auto':
        return None if pca_from else auto_whitening(rows, dim)
    if not text.isdigit() or int(text) < 1:
        msg = f'--pca-dim: a positive integer, auto or none, got {spec!r}'
        raise ConfigError(msg)
    return int(text)


def whiten_power(args: argparse.Namespace) -> float:
    """--whiten-power, or its default: partial with ``--pca-dim auto``, full with an explicit dimension."""
    from ...errors import ConfigError
    from ...mapping import AUTO_WHITEN_POWER

    if args.whiten_power is None:
        return AUTO_WHITEN_POWER if str(args.pca_dim).strip().lower() == 'auto' else 0.5
    if not 0 < args.whiten_power <= 0.5:
        msg = f'--whiten-power must be in (0, 0.5], got {args.whiten_power!r}'
        raise ConfigError(msg)
    return float(args.whiten_power)


def _poses_into_first(seqs) -> list:
    """Per sequence, the transform of its poses into the first's frame: identity for one sequence; through the
    common frame they all declare (a town's drives) for several, else DatabaseError (not one map frame)."""
    import numpy as np

    from ...errors import DatabaseError

    if len(seqs) == 1:
        return [np.eye(4)]
    frames = [s.common_frame for s in seqs]
    for s, f in zip(seqs, frames):
        if f is None or f.name != (frames[0].name if frames[0] else None):
            msg = (f'--sequence {",".join(x.sequence for x in seqs)}: {s.seq_dir} declares '
                   f'{"no common frame" if f is None else repr(f.name)}, so the sequences\' poses are not in one '
                   'map frame (build one map each; sequences of one synthetic town share theirs)')
            raise DatabaseError(msg)
    mounts = {json.dumps(None if s.mount is None else s.mount.to_dict(), sort_keys=True) for s in seqs}
    if len(mounts) > 1:
        msg = f'--sequence {",".join(x.sequence for x in seqs)}: the sequences\' camera mounts differ'
        raise DatabaseError(msg)
    return [f.into(frames[0]) for f in frames]


def _describer_spec(args: argparse.Namespace):
    """--model, --query mono (the shipped mono describer) or --descriptor."""
    if args.model is not None:
        return args.model
    if args.query == 'mono':
        from ...model.checkpoint import DEFAULT_MODEL_PATH

        return DEFAULT_MODEL_PATH.parent / 'i2p_mono_fused_bev.pt'
    return args.descriptor


def _run_bags(args: argparse.Namespace) -> int:
    """build-map --bag B [--bag B2 ...]: each bag's map (replay --build-map-from-bag's builder) into a hidden
    directory beside --out, then one bag's map renamed, or several merged (map-merge) into --out."""
    import shutil
    import time

    from msg_tools.replay import build_map_from_bag

    from ...errors import ConfigError
    from ...io import partial_dir
    from ...map import add_index, merge_maps, read_map_schema, whiten_map
    from ...mapping import DEFAULT_VIEWS
    from ...model.checkpoint import load_describer

    if args.engine != 'serial' or args.pca_from is not None or args.no_whiten:
        msg = ('--bag builds with the serial engine and fits its own whitening (--engine, --pca-from and '
               '--no-whiten are for --kitti-root)')
        raise ConfigError(msg)
    power = whiten_power(args)  # both checked before any work
    auto = str(args.pca_dim).strip().lower() == 'auto'
    dim = 'auto' if auto else auto_pca_dim(args.pca_dim, 0, 0)
    describer = load_describer(_describer_spec(args))
    views = DEFAULT_VIEWS if args.views is None else args.views
    t0 = time.perf_counter()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if len(args.bag) == 1:  # whitened as it is written
        out, _ = build_map_from_bag(args.bag[0], args.out, describer, crop=args.crop, views=views,
                                    overwrite=args.overwrite, store_local=args.local_features, pca_dim=dim,
                                    whiten_power=power)
    else:
        work = partial_dir(args.out, 'bags')
        try:
            parts = [build_map_from_bag(bag, work / f'{i:03d}', describer, crop=args.crop, views=views,
                                        store_local=args.local_features, pca_dim=None)[0]
                     for i, bag in enumerate(args.bag)]
            out = merge_maps(parts, args.out, overwrite=args.overwrite)
        finally:
            shutil.rmtree(work, ignore_errors=True)  # the bags' maps this command made
        # whitened once, the whole map (the bags' maps were merged plain, so they need no common PCA)
        if auto:
            dim = auto_pca_dim('auto', int(read_map_schema(out)['count']), describer.dim)
        if dim is not None:
            whiten_map(out, dim, power)
    index = None if args.index == 'none' else add_index(out, args.index)
    from ...map import MapDatabase

    db = MapDatabase.load(out)
    indexed = '' if index is None else f', {index.kind} index'
    print(f'built {out}: {len(db)} rows from {len(args.bag)} bag(s), {describer.kind} descriptor, dim {db.dim}'
          f'{indexed}, {time.perf_counter() - t0:.2f} s')
    return 0


def _describe_sequence(args: argparse.Namespace, s, frames: list[int], T, describer, views):
    """The described scans of one sequence's frames, posed into the first sequence's frame by ``T``."""
    from tqdm import tqdm

    from ...mapping import ScanRows, describe_scans, kitti_map_scans
    from ...model.ensemble import describer_windows

    if args.engine == 'ray':
        from ..ray_build import ray_describe

        rows = ScanRows.concat(ray_describe(
            args.kitti_root, s.sequence, frames, describer, views=views, crop=args.crop, address=args.address,
            shards=args.shards, batch_size=args.batch_size, store_bevs=not args.no_bevs,
            store_local=args.local_features))
    else:
        scans = kitti_map_scans(s, frames, describer_windows(describer), args.crop, workers=args.workers,
                                views=views)
        rows = describe_scans(tqdm(scans, total=len(frames) * len(views), desc=f'build-map {s.sequence}',
                                   unit='view', disable=None),
                              describer, batch_size=args.batch_size, store_bevs=not args.no_bevs,
                              store_local=args.local_features)
    rows.poses = T @ rows.poses
    return rows


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    import numpy as np

    from ...datasets.kitti import KittiOdometry, parse_frames
    from ...errors import ConfigError, DatabaseError
    from ...map import MapDatabase, is_map_dir
    from ...mapping import DEFAULT_VIEWS, ceiling_window, kitti_lidar_edges, parse_views, write_scan_rows
    from ...model.checkpoint import load_describer
    from ...model.ensemble import describer_windows

    if args.out.exists() and not args.overwrite:
        msg = f'{args.out}: already exists (pass --overwrite to replace it)'
        raise DatabaseError(msg)
    if args.out.exists() and not is_map_dir(args.out):  # checked before the work; write_map checks again
        msg = f'{args.out}: exists and is not a map: --overwrite replaces only a map directory'
        raise DatabaseError(msg)
    if (args.bag is None) == (args.kitti_root is None):
        msg = 'give --kitti-root (a KITTI-format sequence) or --bag (one or more rosbag2 files), not both'
        raise ConfigError(msg)
    if args.bag is not None:
        return _run_bags(args)
    names = [s.strip() for s in str(args.sequence).split(',') if s.strip()]
    if not names or len(set(names)) != len(names):
        msg = f'--sequence: one sequence or a comma-separated list of distinct ones, got {args.sequence!r}'
        raise ConfigError(msg)
    seqs = [KittiOdometry(args.kitti_root, s) for s in names]
    if len(seqs) > 1 and args.frames:
        msg = '--frames applies to one sequence: with several, each is taken whole'
        raise ConfigError(msg)
    frame_lists = [list(parse_frames(args.frames, len(s))) for s in seqs]
    to_first = _poses_into_first(seqs)
    seq = seqs[0]
    describer = load_describer(_describer_spec(args))
    views = parse_views(DEFAULT_VIEWS if args.views is None else args.views)
    total = sum(len(f) for f in frame_lists)
    records = [{'dataset': 'kitti_odometry', 'root': str(args.kitti_root), 'sequence': s.sequence,
                'frames': args.frames or ':'} for s in seqs]
    source = dict(records[0]) if len(seqs) == 1 else {'dataset': 'kitti_odometry', 'root': str(args.kitti_root),
                                                      'sequences': [s.sequence for s in seqs]}
    if seq.common_frame is not None:  # a town's drives share it: cross-drive evaluation needs it
        source['common_frame'] = seq.common_frame.to_dict()
    ceiling = ceiling_window(describer_windows(describer))
    if ceiling is not None:  # its queries' cut follows this map's LiDAR (docs/model_and_map.md, "ceiling")
        edges = [e for s, frames in zip(seqs, frame_lists) for e in kitti_lidar_edges(s, frames, ceiling)]
        if edges:
            source['lidar_edge_deg'] = round(float(np.median(edges)), 1)
    pca = None
    pca_dim = auto_pca_dim(args.pca_dim, total * len(views), describer.dim, args.pca_from is not None)
    if args.pca_from is not None:
        if pca_dim is not None:
            msg = '--pca-dim and --pca-from exclude each other (fit a PCA, or take one)'
            raise ConfigError(msg)
        other = MapDatabase.load(args.pca_from)
        other.check_describer(describer)
        if other.pca is None:
            msg = f'{args.pca_from}: has no PCA-whitening to take (--pca-from)'
            raise DatabaseError(msg)
        pca = other.pca
    if args.shards is not None and args.shards < 1:
        msg = f'--shards must be >= 1, got {args.shards}'
        raise ConfigError(msg)
    t0 = time.perf_counter()
    if args.engine == 'ray':
        from ..ray_build import ray_session

        session = ray_session(args.address)  # one Ray for all the sequences
    else:
        session = contextlib.nullcontext()
    with session:
        parts = [_describe_sequence(args, s, frames, T, describer, views)
                 for s, frames, T in zip(seqs, frame_lists, to_first)]
    sources = records if len(seqs) > 1 else None  # each row keeps its sequence
    out = write_scan_rows(parts, describer.identity(), args.out, pca_dim=pca_dim, whiten=not args.no_whiten,
                          whiten_power=whiten_power(args),
                          dtype='float16' if args.float16 else 'float32', crop=args.crop, source=source,
                          overwrite=args.overwrite, camera_mount=seq.mount, pca=pca, sources=sources)
    frames = [f for fl in frame_lists for f in fl]
    dt = time.perf_counter() - t0
    index = None
    if args.index != 'none':
        from ...map import add_index

        index = add_index(out, args.index)
    dim = pca_dim or (pca.dim_out if pca is not None else describer.dim)
    skipped = json.loads((out / 'schema.json').read_text()).get('scans_skipped') or {}
    what = 'scan view(s)' if len(views) > 1 else 'scan(s)'  # with several views, a row is one view of a scan
    for reason, n in skipped.items():
        print(f'i2p-rec build-map: warning: {n} {what} left out: {reason}', file=sys.stderr)
    frame_ids = np.load(out / 'frame_ids.npy')
    rows = f' ({len(frame_ids)} rows: {len(views)} views)' if len(views) > 1 else ''
    engine = ' (ray)' if args.engine == 'ray' else ''
    indexed = '' if index is None else f', {index.kind} index'
    print(f'built {out}{engine}: {len(frame_ids) // len(views)} scans{rows}, {describer.kind} '
          f'descriptor, dim {dim}{indexed}, {dt:.2f} s, {len(frames) / dt:.1f} scans/s')
    return 0
