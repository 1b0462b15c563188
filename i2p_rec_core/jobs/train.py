"""Cross-modal lazy-triplet training of a descriptor: query-image BEVs (anchors) against LiDAR BEVs.

Takes one or more KITTI-format sequences (real or synthetic) with frame ranges; gives a checkpoint
directory with ``model.pt`` (the last epoch), ``best.pt`` (best validation recall@1),
``train_state.pt`` (everything ``--resume`` needs) and ``metrics.jsonl`` (one line per epoch).

The paper's recipe (I2P-Rec, after PointNetVLAD):

* anchor = BEV of the query *image* (depth -> cloud -> BEV) through the depth source the model will
  be used with; positives / negatives = *LiDAR* BEVs of the same sequence chosen by ground truth;
* 2 positives, 10 negatives, lazy triplet loss ``max_j [m + d_pos - d_neg_j]_+`` with m = 0.5,
  ``d`` the squared L2 distance between normalised descriptors (NetVLAD's and PointNetVLAD's) and
  ``d_pos`` that of the closest positive;
* random negatives for the first ``hard_after`` (10) epochs, then the hardest ones: the negatives
  with the smallest descriptor distance, from a descriptor cache refreshed at every epoch's start;
* Adam, a seed, a batch size.

Default radii (metres, ground-truth positions): positives within 3 m *and* heading within 60 deg,
negatives beyond 20 m. 3 m is the finest evaluation threshold (KITTI frames lie 1-1.4 m apart, so
2-5 scans qualify, the same-time scan always among them); the heading check is needed because the
frustum-cropped BEV of a place passed the other way sees other ground. 20 m is twice the default
10 m evaluation threshold, where two forward views share less than half of their 50 m window.

Query BEVs (and the sampled point sets of the "-Points" baseline) are cached per sequence in an
``.npz`` keyed by everything they depend on, so epochs (and later runs) never recompute depth.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..bev import BevConfig, bev_image
from ..errors import ConfigError, DataError, ModelError
from ..geometry import yaw as pose_yaw
from ..io import atomic_write_bytes, read_torch, write_torch

__all__ = [
    'REPRESENTATIONS',
    'DataSpec',
    'FrameSet',
    'MapViews',
    'TrainConfig',
    'build_model',
    'cross_drive_set',
    'describe_frames',
    'lazy_triplet_loss',
    'load_frame_set',
    'map_views',
    'sample_points',
    'train',
    'triplet_candidates',
    'validate',
]

REPRESENTATIONS = ('bev', 'points')
#: bump when what the cache holds changes
_CACHE_VERSION = 1
_STATE_FORMAT = 1
#: voxel side (m) the point sets are thinned with before sampling (the BEV cell size)
_VOXEL = 0.4


@dataclass(frozen=True)
class DataSpec:
    """One KITTI-format sequence and frame range: ``ROOT:SEQUENCE[:a:b[:s]]``."""

    root: Path
    sequence: str
    frames: str | None = None

    @classmethod
    def parse(cls, spec: str) -> DataSpec:
        parts = spec.split(':', 2)
        if len(parts) < 2 or not parts[0] or not parts[1]:
            msg = f'bad data spec {spec!r}: expected ROOT:SEQUENCE or ROOT:SEQUENCE:a:b[:s]'
            raise ConfigError(msg)
        return cls(Path(parts[0]), parts[1], parts[2] if len(parts) == 3 and parts[2] else None)

    def __str__(self) -> str:
        return f'{self.root}:{self.sequence}' + (f':{self.frames}' if self.frames else '')


@dataclass(frozen=True)
class FrameSet:
    """Cached training/validation data of one sequence range.

    Attributes:
        name: the spec it came from.
        frames: int64 [N] source frame ids.  times: float64 [N] seconds.  poses: float64 [N, 4, 4] base->map.
        anchor_bev, lidar_bev: float32 [N, rows, cols] query-image BEVs / LiDAR BEVs (frame-aligned).
        anchor_points, lidar_points: float32 [N, P, 3] sampled BEV-frame points of the same clouds.
        check_bev: float32 [N, rows, cols] the query BEVs the BEV check scores, where the depth back-end has a
            band it leaves out (``band_columns``, as the Localizer does); None = ``anchor_bev``.
    """

    name: str
    frames: np.ndarray
    times: np.ndarray
    poses: np.ndarray
    anchor_bev: np.ndarray
    lidar_bev: np.ndarray
    anchor_points: np.ndarray
    lidar_points: np.ndarray
    check_bev: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def checked_bev(self) -> np.ndarray:
        """float32 [N, rows, cols]: the query BEVs the BEV check scores (the Localizer's, band left out)."""
        return self.anchor_bev if self.check_bev is None else self.check_bev

    def anchors(self, representation: str) -> np.ndarray:
        return self.anchor_bev if representation == 'bev' else self.anchor_points

    def lidar(self, representation: str) -> np.ndarray:
        return self.lidar_bev if representation == 'bev' else self.lidar_points

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (recorded in the checkpoint; see the module docstring)."""

    representation: str = 'bev'
    depth: str = 'sgbm'
    epochs: int = 30
    batch_size: int = 16
    lr: float = 1e-4
    margin: float = 0.5
    positives: int = 2
    negatives: int = 10
    pos_radius: float = 3.0
    pos_max_yaw_deg: float = 60.0
    neg_radius: float = 20.0
    hard_after: int = 10
    triplets_per_epoch: int = 0  # 0 = every anchor once per epoch
    shared_negatives: bool = True
    seed: int = 0
    crop: str = 'frustum'
    num_points: int = 2048
    val_threshold: float = 10.0
    val_exclude_s: float = 30.0
    init: str = ''  # checkpoint to start from (fine-tuning) instead of a fresh network; '' = fresh
    #: the LiDAR side's views of each scan (:func:`~i2p_rec_core.mapping.parse_views`), as the map keeps them:
    #: with a rear view, a later pass the other way finds its positive in an earlier pass's rear view
    views: str = '1'
    #: cross-drive pairs (:func:`cross_drive_set`), recorded as ``QUERIES,MAP`` specs joined by ``;``
    cross_drive: str = ''
    #: the BEV window's lower edge, metres in the level camera frame, on both sides (the paper's -5; about -1.2
    #: leaves the ground out, which lies some 1.65 m below a car's camera); the model records its window
    z_min: float = BevConfig().z_min
    #: None, or the anchors' (depth clouds') ceiling in degrees (``BevConfig.ceiling_deg``): they keep only what the
    #: map's LiDAR could see; the model records its window, so its maps and queries cut the same way
    ceiling_deg: float | None = None

    def __post_init__(self) -> None:
        if self.representation not in REPRESENTATIONS:
            msg = f'representation must be one of {REPRESENTATIONS}, got {self.representation!r}'
            raise ConfigError(msg)
        if self.depth != 'oracle':
            from ..depth.factory import parse_depth_spec

            parse_depth_spec(self.depth)  # sgbm, mono[:PATH], torchscript:PATH, onnx:PATH; else ConfigError
        for name in ('epochs', 'batch_size', 'positives', 'negatives', 'num_points'):
            if getattr(self, name) < 1:
                msg = f'{name} must be >= 1, got {getattr(self, name)}'
                raise ConfigError(msg)
        if not 0 < self.pos_radius < self.neg_radius:
            msg = f'need 0 < pos_radius < neg_radius, got {self.pos_radius} and {self.neg_radius}'
            raise ConfigError(msg)
        if self.lr <= 0 or self.margin <= 0:
            msg = f'lr and margin must be positive, got {self.lr} and {self.margin}'
            raise ConfigError(msg)
        from ..mapping import parse_views

        parse_views(self.views)  # ConfigError for a bad spec
        if self.representation != 'bev' and self.z_min != BevConfig().z_min:
            msg = f'z_min applies to the BEV model only (the points baseline keeps the paper window), got {self.z_min}'
            raise ConfigError(msg)
        if self.representation != 'bev' and self.ceiling_deg is not None:
            msg = f'ceiling_deg applies to the BEV model only, got {self.ceiling_deg}'
            raise ConfigError(msg)
        self.bev_config  # noqa: B018 - a window that is empty (z_min >= z_max) fails here

    @property
    def bev_config(self) -> BevConfig:
        """The BEV window and cells both modalities are projected into (the default, but for ``z_min`` and
        ``ceiling_deg``)."""
        return BevConfig(z_min=float(self.z_min),
                         ceiling_deg=None if self.ceiling_deg is None else float(self.ceiling_deg))

    def run_key(self) -> dict:
        """The fields a resumed run must share with the original (all but the epoch count)."""
        return {k: v for k, v in asdict(self).items() if k != 'epochs'}


# --------------------------------------------------------------------------- data


def sample_points(points: np.ndarray, n: int, rng: np.random.Generator, voxel: float = _VOXEL) -> np.ndarray:
    """float32 [n, 3]: one point per ``voxel``-metre cell, then ``n`` of them drawn at random
    (with repetition when fewer). Thinning first makes the dense near field of a stereo cloud and the
    sparse rings of a LiDAR scan count alike, as PointNetVLAD's voxel-grid preprocessing does."""
    p = np.asarray(points, dtype=np.float32)[:, :3]
    if len(p) == 0:
        return np.zeros((n, 3), dtype=np.float32)
    v = np.floor(p / voxel).astype(np.int64)
    v -= v.min(axis=0)
    span = v.max(axis=0) + 1
    # One int64 key per voxel (a bijection of the 3 indices): 1-D unique is ~10x faster than axis=0.
    keys = (v[:, 0] * span[1] + v[:, 1]) * span[2] + v[:, 2]
    _, first = np.unique(keys, return_index=True)
    p = p[np.sort(first)]
    idx = rng.choice(len(p), size=n, replace=len(p) < n)
    return p[idx]


#: the modules whose code decides what a cached frame holds (the depth source's own module is added)
_CACHE_CODE = ('bev.py', 'cloud.py', 'calib.py', 'datasets/kitti.py', 'depth/base.py')


def _code_fingerprint(depth: str) -> str:
    """sha256 of the source of the modules a cached frame depends on, so a code change recomputes it."""
    pkg = Path(__file__).resolve().parent.parent  # i2p_rec_core: the runtime modules named below
    h = hashlib.sha256()
    learned = depth not in ('sgbm', 'oracle')
    for name in (*_CACHE_CODE, *(() if learned else (f'depth/{depth}.py',))):
        h.update(name.encode())
        h.update((pkg / name).read_bytes())
    if learned:
        # mono / torchscript / onnx: their code and the model file (and sidecar) decide the anchors.
        from ..depth.factory import depth_fingerprint

        h.update(depth_fingerprint(depth).encode())
    return h.hexdigest()


def _cache_key(spec: DataSpec, frames: list[int], depth: str, bev: BevConfig, crop: str, num_points: int,
               fingerprint: str) -> str:
    key = {'v': _CACHE_VERSION, 'root': str(spec.root.resolve()), 'seq': spec.sequence, 'frames': frames,
           'depth': depth, 'bev': bev.to_dict(), 'crop': crop, 'points': num_points, 'data': fingerprint,
           'code': _code_fingerprint(depth)}
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


def load_frame_set(
    spec: DataSpec, depth: str = 'sgbm', bev_config: BevConfig | None = None, crop: str = 'frustum',
    num_points: int = 2048, cache_dir: Path | None = None, progress: bool = True,
) -> FrameSet:
    """Anchor and LiDAR BEVs / point sets of a sequence range, from the cache or computed (then cached).

    The cache key holds the resolved root, sequence, frames, depth source, BEV config, crop, point count,
    the size/mtime of the sequence's poses and calib files (a regenerated sequence is recomputed) and a hash
    of the geometry and depth code (a changed projection is recomputed).
    """
    from tqdm import tqdm

    from ..cloud import crop_window, depth_to_points, lidar_points, transform
    from ..datasets.kitti import KittiOdometry
    from ..depth import OracleDepth, build_depth

    bev_config = bev_config or BevConfig()
    seq = KittiOdometry(spec.root, spec.sequence)
    if seq.poses is None:
        msg = f'{spec.root}/poses/{seq.sequence}.txt: training needs ground-truth poses'
        raise DataError(msg)
    frames = seq.select(spec.frames)
    ids = [f.index for f in frames]
    stats = [(p.stat().st_size, int(p.stat().st_mtime)) for p in
             (spec.root / 'poses' / f'{seq.sequence}.txt', seq.seq_dir / 'calib.txt')]
    key = _cache_key(spec, ids, depth, bev_config, crop, num_points, json.dumps(stats))
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f'frames_{seq.sequence}_{key}.npz'
        if path.is_file():
            try:
                with np.load(path) as z:
                    arrays = {k: z[k] for k in z.files}
                return FrameSet(name=str(spec), frames=arrays['frames'], times=arrays['times'],
                                poses=arrays['poses'], anchor_bev=arrays['anchor_bev'],
                                lidar_bev=arrays['lidar_bev'],
                                anchor_points=arrays['anchor_points'].astype(np.float32),
                                lidar_points=arrays['lidar_points'].astype(np.float32),
                                check_bev=arrays.get('check_bev'))
            except (OSError, KeyError, ValueError) as err:
                print(f'cache {path} unreadable ({err}); recomputing')
    calib = seq.calib
    camera = calib.camera
    built = None if depth == 'oracle' else build_depth(depth)  # sgbm, or a mono back-end (left image only)
    motion = getattr(built, 'needs_motion', False)
    band = getattr(built, 'band_columns', 0)  # the leftmost columns the Localizer's BEV check leaves out
    if motion:  # mono motion stereo: the poses as odometry with evaluate's default noise, the frames before as past
        from ..depth import OdometryNoise
        from .evaluate import MotionFeed

        feed = MotionFeed(built, seq, frames, OdometryNoise())
    n, (rows, cols) = len(frames), bev_config.shape
    anchor_bev = np.zeros((n, rows, cols), np.float32)
    lidar = np.zeros((n, rows, cols), np.float32)
    anchor_pts = np.zeros((n, num_points, 3), np.float16)
    lidar_pts = np.zeros((n, num_points, 3), np.float16)
    check = np.zeros((n, rows, cols), np.float32) if band else None
    for i, frame in enumerate(tqdm(frames, desc=f'cache {spec}', unit='frame', disable=not progress or None)):
        scan = frame.read_scan()
        left, right = seq.read_pair(frame)
        estimator = built or OracleDepth(transform(calib.T_cam_velo, scan[:, :3].astype(np.float64)))
        # The clouds of pipeline.depth_bev / pipeline.lidar_bev, computed once for the BEV and the point set.
        if motion:
            depth_image = built.estimate(left, None, camera, pose=feed.pose(i), stamp=frame.time)
        else:
            depth_image = estimator.estimate(left, right, camera)
        cam_pts = crop_window(depth_to_points(depth_image, camera), bev_config)
        lid_pts = lidar_points(scan, calib.T_bev_velo, bev_config, camera, crop)
        anchor_bev[i] = bev_image(cam_pts, bev_config)
        if check is not None:
            blank = np.array(depth_image, dtype=np.float32)
            blank[:, :band] = 0
            check[i] = bev_image(crop_window(depth_to_points(blank, camera), bev_config), bev_config)
        lidar[i] = bev_image(lid_pts, bev_config)
        # Point sets: a per-frame seed so the cache is the same whichever frames are selected.
        rng = np.random.default_rng(frame.index)
        anchor_pts[i] = sample_points(cam_pts, num_points, rng)
        lidar_pts[i] = sample_points(lid_pts, num_points, rng)
    fs = FrameSet(name=str(spec), frames=np.array(ids, np.int64), times=seq.times[ids].astype(np.float64),
                  poses=seq.poses[ids].astype(np.float64), anchor_bev=anchor_bev, lidar_bev=lidar,
                  anchor_points=anchor_pts.astype(np.float32), lidar_points=lidar_pts.astype(np.float32),
                  check_bev=check)
    if path is not None:
        buf = io.BytesIO()
        extra = {} if check is None else {'check_bev': check}
        np.savez_compressed(buf, frames=fs.frames, times=fs.times, poses=fs.poses, anchor_bev=anchor_bev,
                            lidar_bev=lidar, anchor_points=anchor_pts, lidar_points=lidar_pts, **extra)
        atomic_write_bytes(path, buf.getvalue())
    return fs


@dataclass(frozen=True)
class MapViews:
    """The map side of a frame set with several views per scan (:func:`~i2p_rec_core.mapping.parse_views`):
    row ``i * V + k`` is scan ``i``'s view ``k``, as ``build-map --views`` stores them.

    Attributes: frames, times [N*V]; poses [N*V, 4, 4] the robot at each view (its answer); view_yaw [N*V];
    lidar_bev [N*V, rows, cols]; lidar_points [N*V, P, 3].
    """

    frames: np.ndarray
    times: np.ndarray
    poses: np.ndarray
    view_yaw: np.ndarray
    lidar_bev: np.ndarray
    lidar_points: np.ndarray

    def lidar(self, representation: str) -> np.ndarray:
        return self.lidar_bev if representation == 'bev' else self.lidar_points

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    @property
    def scan_yaw(self) -> np.ndarray:
        return pose_yaw(self.poses) - self.view_yaw


def map_views(fs: FrameSet, spec: DataSpec, views, bev_config: BevConfig | None = None, crop: str = 'frustum',
              num_points: int = 2048, progress: bool = True) -> MapViews:
    """:class:`MapViews` of a frame set's LiDAR scans: the camera's own view from ``fs`` (cached), the others
    projected from the scans (``views``: Views or a parse_views spec); point sets sampled as load_frame_set's."""
    from tqdm import tqdm

    from ..datasets.kitti import KittiOdometry
    from ..mapping import View, parse_views, view_points, view_pose

    views = views if isinstance(views, tuple) else parse_views(views)
    bev_config = bev_config or BevConfig()
    seq = KittiOdometry(spec.root, spec.sequence)
    calib, mount = seq.calib, seq.mount
    n, nv = len(fs), len(views)
    bevs = np.zeros((n * nv, *bev_config.shape), np.float32)
    pts = np.zeros((n * nv, fs.lidar_points.shape[1] if n else num_points, 3), np.float32)
    poses = np.zeros((n * nv, 4, 4))
    for i, frame_id in enumerate(tqdm(fs.frames, desc=f'views {spec}', unit='scan', disable=not progress or None)):
        scan = None
        for k, v in enumerate(views):
            r = i * nv + k
            poses[r] = view_pose(fs.poses[i], v, mount)
            if v == View():
                bevs[r], pts[r] = fs.lidar_bev[i], fs.lidar_points[i]
                continue
            scan = seq.frames[int(frame_id)].read_scan() if scan is None else scan
            cloud = view_points(scan, calib.T_bev_velo, bev_config, calib.camera, crop, v)
            bevs[r] = bev_image(cloud, bev_config)
            pts[r] = sample_points(cloud, pts.shape[1], np.random.default_rng([int(frame_id), k]))
    return MapViews(np.repeat(fs.frames, nv), np.repeat(fs.times, nv), poses,
                    np.tile([v.yaw for v in views], n).astype(np.float64), bevs, pts)


def triplet_candidates(fs: FrameSet, config: TrainConfig, lidar: MapViews | None = None,
                       ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per anchor (row of ``fs``): the LiDAR rows that are positives and those that are negatives.

    ``lidar``: the LiDAR side as views of each scan (:func:`map_views`; rows = its rows, each at its view's
    pose); None = ``fs``'s own LiDAR, one row per frame."""
    from .evaluate import distance_matrix

    poses = fs.poses if lidar is None else lidar.poses
    d = distance_matrix(fs.positions, poses[:, :3, 3])
    dyaw = np.abs(np.angle(np.exp(1j * (pose_yaw(fs.poses)[:, None] - pose_yaw(poses)[None, :]))))
    pos = (d <= config.pos_radius) & (dyaw <= math.radians(config.pos_max_yaw_deg))
    neg = d > config.neg_radius
    return [np.flatnonzero(r) for r in pos], [np.flatnonzero(r) for r in neg]


# --------------------------------------------------------------------------- model


def build_model(representation: str, model_config: dict | None = None, bev_config: BevConfig | None = None):
    """A fresh model of the representation: DescriptorNet (BEV, in ``bev_config``'s window) or PointNetVLAD
    (points)."""
    if representation == 'bev':
        from ..model.descriptor import DescriptorNet, ModelConfig

        return DescriptorNet(ModelConfig(**(model_config or {})), bev_config)
    from ..model.pointnetvlad import PointNetVLAD, PointNetVLADConfig

    return PointNetVLAD(PointNetVLADConfig(**(model_config or {})))


def _model_config_dict(model) -> dict:
    return asdict(model.config)


def _as_input(x: np.ndarray, representation: str):
    import torch

    t = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    return t[:, None] if representation == 'bev' else t


def describe_frames(model, data: np.ndarray, representation: str, batch: int = 64) -> np.ndarray:
    """float32 [N, D] descriptors of anchors or LiDAR items (eval mode, no gradients)."""
    import torch

    was = model.training
    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(data), batch):
            out.append(model(_as_input(data[i:i + batch], representation)).numpy())
    model.train(was)
    return np.concatenate(out) if out else np.zeros((0, model.dim), np.float32)


def lazy_triplet_loss(anchor, positives, negatives, margin: float):
    """Lazy triplet loss, mean over the batch.

    Args:
        anchor: [B, D]; positives: [B, P, D]; negatives: [B, M, D] (normalised descriptors).
    Returns:
        scalar ``mean_b max_j [m + min_p d(a, p) - d(a, n_j)]_+`` with d the squared L2 distance.
    """
    import torch

    d_pos = ((positives - anchor[:, None]) ** 2).sum(-1).min(dim=1).values  # [B]
    d_neg = ((negatives - anchor[:, None]) ** 2).sum(-1)  # [B, M]
    return torch.relu(margin + d_pos[:, None] - d_neg).max(dim=1).values.mean()


# --------------------------------------------------------------------------- validation


def validate(model, sets: Sequence[FrameSet], config: TrainConfig) -> dict:
    """Validation recall of each set: same-time (map = the set's LiDAR) and revisit (map rows more than
    ``val_exclude_s`` seconds from the query); the mean over sets in ``recall@1`` / ``revisit_recall@1``."""
    from .evaluate import evaluate_retrieval, exclude_by_time, rank_with_mask

    rep = config.representation
    out: dict = {'sets': {}}
    r1, rv = [], []
    for fs in sets:
        a = describe_frames(model, fs.anchors(rep), rep)
        m = describe_frames(model, fs.lidar(rep), rep)
        order = np.argsort(-(a @ m.T), axis=1, kind='stable')
        k = min(25, len(fs))
        same = evaluate_retrieval(order[:, :k], fs.positions, fs.positions, config.val_threshold,
                                  query_frames=fs.frames, map_frames=fs.frames, extra_thresholds=(3,)).report
        cand = exclude_by_time(fs.times, fs.times, config.val_exclude_s)
        rev = evaluate_retrieval(rank_with_mask(order, cand, k), fs.positions, fs.positions,
                                 config.val_threshold, candidates=cand).report
        out['sets'][fs.name] = {'recall@1': same['recall@1'], 'recall@1_at_3m': same['recall@1_at_3m'],
                                'exact@1': same.get('exact@1'), 'revisit_recall@1': rev['recall@1'],
                                'revisit_queries': rev['queries'] - rev['queries_without_positive']}
        r1.append(same['recall@1'])
        if not math.isnan(rev['recall@1']):
            rv.append(rev['recall@1'])
    out['recall@1'] = float(np.mean(r1)) if r1 else float('nan')
    out['revisit_recall@1'] = float(np.mean(rv)) if rv else float('nan')
    return out


# --------------------------------------------------------------------------- checkpoints


def _save_model(path: Path, model, representation: str, extra: dict) -> None:
    if representation == 'bev':
        from ..model.checkpoint import save_checkpoint

        save_checkpoint(path, model, extra=extra)
    else:
        from ..model.pointnetvlad import save_pointnetvlad

        save_pointnetvlad(path, model, extra=extra)


def _every_point(spec: str) -> str:
    """A views spec of a run started before 2026-12-18, when a view held every point, as it reads now."""
    from ..mapping import parse_views

    views = parse_views(spec)
    if not any(v.culled for v in views):
        return spec
    return ','.join(f'{np.degrees(v.yaw):g}' + ('' if v.own else f':{v.left_m:g}:all') for v in views)


def _load_state(path: Path) -> dict:
    state = read_torch(path, 'training state')
    if not isinstance(state, dict) or state.get('format') != _STATE_FORMAT:
        got = state.get('format') if isinstance(state, dict) else type(state).__name__
        msg = f'{path}: training state format {got}, this code reads format {_STATE_FORMAT}'
        raise ModelError(msg)
    return state


# --------------------------------------------------------------------------- the loop


@dataclass
class _Pool:
    """All training sets concatenated: anchors and LiDAR rows share one global index."""

    anchors: np.ndarray
    lidar: np.ndarray
    positives: list[np.ndarray] = field(default_factory=list)
    negatives: list[np.ndarray] = field(default_factory=list)
    #: anchors with a positive from another pass (more than ``val_exclude_s`` seconds away): revisits
    revisit_anchors: int = 0


def _pool(sets: Sequence[FrameSet], config: TrainConfig,
          pairs: Sequence[tuple[FrameSet, FrameSet]] = ()) -> _Pool:
    """The triplet pool: each set's anchors against its own LiDAR (views), then each cross-drive pair's query
    anchors against its map drive's LiDAR views (anchors without a positive there are left out). A map drive
    named by several sources (its own set and its pairs) is one block of LiDAR rows, not a copy each: the
    hard-negative mining describes each row once, and a batch's shared negatives hold no duplicates."""
    rep = config.representation
    anchors, lidar, pos_all, neg_all, a_offset, offset, revisits = [], [], [], [], 0, 0, 0
    sources = [(fs, fs) for fs in sets] + list(pairs)
    sides: dict[str, MapViews] = {}  # each map drive's views projected once, however many pairs it is in
    blocks: dict[tuple[str, bool], int] = {}  # and held once in the pool: its rows' offset there
    for q, m in sources:
        own = q is m
        side = None
        if not own or config.views != '1':
            if m.name not in sides:
                sides[m.name] = map_views(m, DataSpec.parse(m.name), config.views, config.bev_config,
                                          crop=config.crop, num_points=config.num_points)
            side = sides[m.name]
        times = m.times if side is None else side.times
        pos, neg = triplet_candidates(q, config, side)
        key = (m.name, side is None)
        fresh = key not in blocks
        if fresh:
            blocks[key] = offset
        base = blocks[key]
        for i, (p, n) in enumerate(zip(pos, neg)):
            if len(n) < config.negatives or not len(p):
                continue  # too few far frames to form this anchor's triplet, or (another drive) no positive
            # a positive from another pass: a revisit, or any positive of another drive
            revisits += bool(not own or np.any(np.abs(times[p] - q.times[i]) > config.val_exclude_s))
            anchors.append(a_offset + i)
            pos_all.append(base + p)
            neg_all.append(base + n)
        if fresh:
            lidar.append(m.lidar(rep) if side is None else side.lidar(rep))
            offset += len(lidar[-1])
        a_offset += len(q)
    if not anchors:
        msg = (f'no anchor has {config.negatives} negatives beyond {config.neg_radius} m: '
               'the training sequences are too short')
        raise DataError(msg)
    all_anchor_data = np.concatenate([q.anchors(rep) for q, _ in sources])
    idx = np.array(anchors)
    return _Pool(anchors=all_anchor_data[idx], lidar=np.concatenate(lidar), positives=pos_all, negatives=neg_all,
                 revisit_anchors=revisits)


def cross_drive_set(queries: FrameSet, query_spec: DataSpec, map_spec: DataSpec) -> FrameSet:
    """``queries`` (a frame set of ``query_spec``) with its poses in the frame of the drive ``map_spec``, through
    the common frame both sequences declare (a synthetic town's); ConfigError when they declare none or
    different ones."""
    from ..datasets.kitti import KittiOdometry

    a, b = KittiOdometry(query_spec.root, query_spec.sequence), KittiOdometry(map_spec.root, map_spec.sequence)
    fa, fb = a.common_frame, b.common_frame
    if fa is None or fb is None or fa.name != fb.name:
        names = (None if fa is None else fa.name, None if fb is None else fb.name)
        msg = (f'--cross-drive {query_spec},{map_spec}: the two drives share no common frame (theirs: {names[0]!r}, '
               f'{names[1]!r}); pairs need two drives of one place (common_frame.json, or synth --route-seed)')
        raise ConfigError(msg)
    return replace(queries, poses=fa.into(fb) @ queries.poses)


def _batch_negatives(idx: np.ndarray, pos: list[np.ndarray], pool: _Pool, config: TrainConfig,
                     rng: np.random.Generator, dist: dict[int, np.ndarray] | None) -> list[np.ndarray]:
    """Each anchor's ``config.negatives`` negative LiDAR rows for one batch.

    With ``shared_negatives`` (default) the anchors of a batch draw their negatives from one shared set
    of LiDAR rows: the batch's positives plus ``2 x negatives`` random rows (random phase) or each
    anchor's 3 hardest negatives (hard phase). Every anchor still gets its own 10 negatives, all
    beyond its negative radius, chosen at random (random phase) or by smallest cached descriptor distance
    (hard phase); the network then computes ~50 LiDAR BEVs for a batch of 16 instead of ~190, which is
    what makes an epoch of 1,000 triplets fit in minutes on 2 CPU cores. Rows missing after the shared set
    (an anchor with few valid ones) are topped up from the anchor's own negatives.
    """
    m = config.negatives

    def own(i: int, exclude: np.ndarray) -> np.ndarray:
        cand = pool.negatives[i][~np.isin(pool.negatives[i], exclude)]
        if dist is None:
            return rng.permutation(cand)
        return cand[np.argsort(dist[i][cand], kind='stable')]

    if not config.shared_negatives:
        return [own(int(i), np.zeros(0, np.int64))[:m] for i in idx]
    if dist is None:
        shared = rng.choice(len(pool.lidar), min(2 * m, len(pool.lidar)), replace=False)
    else:
        shared = np.concatenate([own(int(i), np.zeros(0, np.int64))[:3] for i in idx])
    shared = np.unique(np.concatenate([shared, *pos]))
    out = []
    for i in idx:
        i = int(i)
        valid = shared[np.isin(shared, pool.negatives[i])]
        valid = rng.permutation(valid) if dist is None else valid[np.argsort(dist[i][valid], kind='stable')]
        chosen = valid[:m]
        if len(chosen) < m:
            chosen = np.concatenate([chosen, own(i, chosen)[: m - len(chosen)]])
        out.append(chosen)
    return out


def _init_model(model, pool: _Pool, config: TrainConfig, rng: np.random.Generator) -> None:
    """NetVLAD centres by k-means over local features of sample anchors and LiDAR items."""
    n = min(64, len(pool.anchors))
    sample = np.concatenate([pool.anchors[rng.choice(len(pool.anchors), n, replace=False)],
                             pool.lidar[rng.choice(len(pool.lidar), min(n, len(pool.lidar)), replace=False)]])
    model.init_netvlad(sample)


def _load_init(model, config: TrainConfig) -> None:
    """Fine-tuning: the weights of checkpoint ``config.init`` (a BEV DescriptorNet; it may lack ``coords``,
    whose new input planes then start at zero weight) instead of a fresh network and k-means centres."""
    if config.representation != 'bev':
        msg = f'--init starts a BEV model from a checkpoint; not supported for {config.representation!r}'
        raise ConfigError(msg)
    from ..model.checkpoint import load_checkpoint

    start, _ = load_checkpoint(config.init)
    a, b = model.bev_config, start.bev_config
    if replace(b, z_min=a.z_min, z_max=a.z_max, ceiling_deg=a.ceiling_deg, ceiling_origin=a.ceiling_origin) != a:
        msg = (f'{config.init}: its BEV window {b} differs from this run\'s {a} in more than its heights and ceiling; '
               'a network is fine-tuned into another z window (--z-min) or ceiling (--ceiling-deg) only')
        raise ConfigError(msg)
    model.load_from(start)
    model.train()


def train(
    train_sets: Sequence[FrameSet],
    val_sets: Sequence[FrameSet],
    out_dir: str | Path,
    config: TrainConfig,
    model_config: dict | None = None,
    resume: bool = False,
    log: Callable[[str], None] = print,
    progress: bool = True,
    cross_pairs: Sequence[tuple[FrameSet, FrameSet]] = (),
) -> Path:
    """Train, checkpointing every epoch; returns the path of ``model.pt``.

    ``cross_pairs``: (queries, map) frame sets of two drives of one place, the queries posed in the map drive's
    frame (:func:`cross_drive_set`): the queries' images are anchors against the map drive's LiDAR views.
    ``resume`` continues from ``out_dir/train_state.pt`` exactly (model, optimizer, RNG states, history):
    a run of E epochs and a run of k epochs resumed to E give the same weights.
    """
    import torch
    from tqdm import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state_path = out_dir / 'train_state.pt'
    rep = config.representation
    pool = _pool(train_sets, config, cross_pairs)
    rng = np.random.default_rng(config.seed)
    history: list[dict] = []
    best = -1.0
    start_epoch = 0
    if resume:
        if not state_path.is_file():
            msg = f'{state_path}: nothing to resume (no training state in {out_dir})'
            raise ModelError(msg)
        st = _load_state(state_path)
        saved = {'views': '1', 'cross_drive': '', 'z_min': BevConfig().z_min, 'ceiling_deg': None,
                 **st['config']}  # runs before them
        if not st.get('views_seen'):  # started before views kept only what a camera there sees: every point
            saved['views'] = _every_point(saved['views'])
        if saved != config.run_key():
            diff = {k: (saved.get(k), v) for k, v in config.run_key().items() if saved.get(k) != v}
            msg = f'{state_path}: the run was started with other settings (saved vs now): {diff}'
            raise ConfigError(msg)
        model = build_model(rep, st['model_config'], config.bev_config)
        model.load_state_dict(st['model_state'])
        rng.bit_generator.state = st['np_rng']
        torch.set_rng_state(st['torch_rng'])
        history, best, start_epoch = list(st['history']), float(st['best']), int(st['epoch'])
        opt = torch.optim.Adam(model.parameters(), lr=config.lr)
        opt.load_state_dict(st['optimizer'])
        log(f'resumed {out_dir} after epoch {start_epoch}')
    else:
        torch.manual_seed(config.seed)
        model = build_model(rep, model_config, config.bev_config)
        if config.init:
            _load_init(model, config)
        else:
            _init_model(model, pool, config, rng)
        opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    # which weights the run started from; a resumed run reads it from its state (the file may be gone)
    init_hash = str(st.get('init_hash', '')) if resume else ''
    if config.init and not init_hash:
        from ..model.checkpoint import load_checkpoint
        from ..model.descriptor import weights_hash

        init_hash = weights_hash(load_checkpoint(config.init)[0])
    n_anchor = len(pool.anchors)
    per_epoch = min(config.triplets_per_epoch or n_anchor, n_anchor)
    if start_epoch >= config.epochs:
        log(f'{out_dir}: already trained for {start_epoch} epochs (asked {config.epochs}); nothing to do')
        return out_dir / 'model.pt'
    log(f'training {rep} model, {sum(p.numel() for p in model.parameters())} parameters, dim {model.dim}; '
        f'{n_anchor} anchors ({pool.revisit_anchors} with a positive from another pass, '
        f'> {config.val_exclude_s:g} s away), {len(pool.lidar)} LiDAR items, {per_epoch} triplets/epoch')
    def _epoch(epoch: int) -> None:
        nonlocal best
        t0 = time.perf_counter()
        hard = epoch >= config.hard_after
        order = rng.permutation(n_anchor)[:per_epoch]
        dist = None
        if hard:
            # Refresh the descriptor cache with the current weights: squared distances anchor x LiDAR.
            a_desc = describe_frames(model, pool.anchors[order], rep)
            l_desc = describe_frames(model, pool.lidar, rep)
            dist = dict(zip(order.tolist(), np.maximum(
                2.0 - 2.0 * a_desc @ l_desc.T, 0.0)))  # unit vectors: |a - l|^2 = 2 - 2 a.l
        t_mine = time.perf_counter() - t0
        model.train()
        losses, active = [], []
        bar = tqdm(range(0, per_epoch, config.batch_size), desc=f'epoch {epoch + 1}/{config.epochs}',
                   unit='batch', disable=not progress or None, leave=False)
        for b in bar:
            idx = order[b:b + config.batch_size]
            pos = [rng.choice(pool.positives[i], config.positives, replace=len(pool.positives[i]) < config.positives)
                   for i in idx]
            neg = _batch_negatives(idx, pos, pool, config, rng, dist)
            rows = np.unique(np.concatenate(pos + neg))  # each LiDAR item through the network once
            where = {r: j for j, r in enumerate(rows.tolist())}
            x = np.concatenate([pool.anchors[idx], pool.lidar[rows]])
            desc = model(_as_input(x, rep))
            a, lid = desc[: len(idx)], desc[len(idx):]
            p_t = lid[torch.as_tensor([[where[r] for r in p] for p in pos])]
            n_t = lid[torch.as_tensor([[where[r] for r in n] for n in neg])]
            loss = lazy_triplet_loss(a, p_t, n_t, config.margin)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            active.append(losses[-1] > 0)
            bar.set_postfix(loss=f'{np.mean(losses):.3f}')
        bar.close()
        t_train = time.perf_counter() - t0 - t_mine
        val = validate(model, val_sets, config) if val_sets else {'recall@1': float('nan'),
                                                                   'revisit_recall@1': float('nan')}
        score = val['revisit_recall@1'] if not math.isnan(val['revisit_recall@1']) else val['recall@1']
        record = {
            'epoch': epoch + 1, 'loss': float(np.mean(losses)), 'active_batches': float(np.mean(active)),
            'hard_negatives': hard, 'triplets': per_epoch, 'triplets_per_s': per_epoch / max(t_train, 1e-9),
            'epoch_s': time.perf_counter() - t0, 'mine_s': t_mine,
            'val_recall@1': val['recall@1'], 'val_revisit_recall@1': val['revisit_recall@1'],
            'val': val.get('sets', {}),
        }
        history.append(record)
        extra = {'training': {'config': asdict(config), 'epoch': epoch + 1, 'data': [fs.name for fs in train_sets],
                              'cross_drive': [[q.name, m.name] for q, m in cross_pairs],
                              'val': record['val_recall@1'], 'val_revisit': record['val_revisit_recall@1'],
                              'init_hash': init_hash}}
        is_best = not math.isnan(score) and score > best
        if is_best or not val_sets:
            best = score if not math.isnan(score) else best
        # Model files first, the resume state last: a crash between them resumes the previous epoch.
        _save_model(out_dir / 'model.pt', model, rep, extra)
        if is_best or not val_sets:
            _save_model(out_dir / 'best.pt', model, rep, extra)
        lines = ''.join(json.dumps(h) + '\n' for h in history)
        atomic_write_bytes(out_dir / 'metrics.jsonl', lines.encode())
        write_torch(state_path, {
            'format': _STATE_FORMAT, 'config': config.run_key(), 'model_config': _model_config_dict(model),
            'model_state': model.state_dict(), 'optimizer': opt.state_dict(), 'epoch': epoch + 1,
            'np_rng': rng.bit_generator.state, 'torch_rng': torch.get_rng_state(), 'history': history,
            'best': best, 'init_hash': init_hash, 'views_seen': True,
        })
        log(json.dumps({k: v for k, v in record.items() if k != 'val'}))

    try:
        for epoch in range(start_epoch, config.epochs):
            _epoch(epoch)
    except KeyboardInterrupt:
        # Every file is replaced atomically at an epoch's end: what is on disk is the last finished epoch.
        log(f'interrupted: {out_dir} holds epoch {len(history)}, its last finished one (continue with --resume)')
        raise
    return out_dir / 'model.pt'

