"""LiDAR scans + poses -> a map directory: the map side of the data path.

Each scan becomes its BEV (:func:`i2p_rec_core.pipeline.lidar_bev`, cut to the camera's frustum by default,
like the queries), the describer turns batches of BEVs into descriptors, and :func:`i2p_rec_core.map.write_map`
writes the directory atomically. ``i2p-rec build-map`` (KITTI-format sequences) and
:func:`msg_tools.replay.build_map_from_bag` (rosbag2) both build through :func:`build_map`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bev import BevConfig, bev_image
from .calib import CameraMount
from .cloud import CropMode, cut_lidar_ground, lidar_upper_edge, lidar_view_points, transform
from .errors import ConfigError, DatabaseError
from .map import quantize_bevs, write_map
from .model.base import Describer, has_local_features
from .retrieval.search import PcaWhitening, fit_pca

__all__ = ['AUTO_PCA_DIM', 'AUTO_WHITEN_POWER', 'AUTO_WHITEN_ROWS', 'DEFAULT_VIEWS', 'MapScan', 'ScanRows', 'View',
           'auto_whitened', 'auto_whitening', 'build_map', 'describe_scans', 'kitti_map_scans', 'parse_views',
           'scan_views', 'view_points', 'view_pose', 'write_scan_rows']


@dataclass(frozen=True)
class View:
    """One view of a 360 deg map scan: the mapping camera turned ``yaw`` radians to the left about its vertical
    and moved ``left_m`` metres to its left (before the turn) — where a camera of another robot would be, e.g.
    one driving the other way in the next lane."""

    yaw: float = 0.0
    left_m: float = 0.0
    #: keep only the LiDAR points a camera at the view would see (:func:`~i2p_rec_core.cloud.visible_points`);
    #: False = every point in its cone, as maps before 2026-12-18 (spec ``YAW:LEFT:all``). The camera's own view
    #: is never culled, whatever this says.
    seen: bool = True

    def __post_init__(self) -> None:
        if self.own and not self.seen:  # one camera's own view, however it was written
            object.__setattr__(self, 'seen', True)

    @property
    def own(self) -> bool:
        """The mapping camera's own view (no turn, no move): its BEV is the scan's, nothing culled."""
        return self.yaw == 0.0 and self.left_m == 0.0

    @property
    def culled(self) -> bool:
        """Whether this view's points are cut to those a camera at the view would see."""
        return self.seen and not self.own

    def to_list(self) -> list:
        """The schema's record: ``[yaw_deg, left_m]``, and ``'seen'`` third for a culled view (a map without
        it, and every map before 2026-12-18, holds every point of its views)."""
        out = [round(float(np.degrees(self.yaw)), 6), float(self.left_m)]
        return [*out, 'seen'] if self.culled else out


@dataclass(frozen=True)
class MapScan:
    """One map scan ready to describe.

    Attributes:
        bev: float32 [rows, cols] BEV image of the scan, or [W, rows, cols] one per window of a describer of
            several (:func:`~i2p_rec_core.model.ensemble.describer_windows`; the first is the one a map stores).
        pose: float64 [4, 4] base_link -> map.
        stamp: seconds.
        frame: source frame id.
        view: for a map of several views per scan, which view of it this is; ``pose`` is then the base_link of
            a robot whose camera sits at the view's place (what an answer from this row gives).
    """

    bev: np.ndarray
    pose: np.ndarray
    stamp: float
    frame: int
    view: View = View()  # the view of the scan this BEV is (see ``View``)


def _batches(scans: Iterable[MapScan], size: int) -> Iterator[list[MapScan]]:
    batch: list[MapScan] = []
    for s in scans:
        batch.append(s)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def build_map(
    scans: Iterable[MapScan],
    describer: Describer,
    out_dir: str | Path,
    *,
    batch_size: int = 32,
    pca_dim: int | None = None,
    whiten: bool = True,
    whiten_power: float = 0.5,
    dtype: str = 'float32',
    crop: CropMode | str = CropMode.FRUSTUM,
    source: dict | None = None,
    overwrite: bool = False,
    store_bevs: bool = True,
    store_local: bool | None = None,
    camera_mount: CameraMount | None = None,
    pca: PcaWhitening | None = None,
) -> Path:
    """Describe map scans in batches and write the map (atomically); returns its path.

    A scan whose BEV is empty (no LiDAR point in the window and frustum: an empty or all-invalid scan) is
    left out and counted in the schema's ``scans_skipped``.

    Args:
        scans: MapScan records (e.g. :func:`kitti_map_scans`); wrap in tqdm for progress.
        describer: what computes the descriptors (its identity goes into the schema).
        pca_dim: fit PCA(-whitening) on the map's descriptors down to this many dimensions (``whiten_power``: each
            axis scaled by its variance^-power, :func:`~i2p_rec_core.retrieval.search.fit_pca`).
        pca: apply this PCA-whitening instead of fitting one (another map's, so that the two can be merged).
        store_bevs: keep each scan's BEV (uint8) in the map for the BEV check
            (:mod:`i2p_rec_core.retrieval.check`).
        store_local: also keep each scan's local features (int8, 32 kB a row with the default network) for the
            re-ranking by local-feature matches (:mod:`i2p_rec_core.retrieval.rerank`): True needs ``store_bevs``
            and a network describer (a ConfigError otherwise); None (the default) = whenever those are there;
            False = never (a smaller map whose queries get no re-ranking).
        camera_mount: the mapping camera's mount, when the scans' BEVs were gravity-aligned by it (recorded
            in the schema; :func:`kitti_map_scans` uses the sequence's).
    """
    rows = describe_scans(scans, describer, batch_size=batch_size, store_bevs=store_bevs, store_local=store_local)
    return write_scan_rows([rows], describer.identity(), out_dir, pca_dim=pca_dim, whiten=whiten,
                           whiten_power=whiten_power, dtype=dtype, crop=crop, source=source, overwrite=overwrite,
                           camera_mount=camera_mount, pca=pca)


#: ``build-map --pca-dim auto`` (the default) whitens the rows of every map of at least this many rows: 7 rows a
#: dimension, as many as the fits that lost nothing on validation had (docs/design.md, "W" and "W4")
AUTO_WHITEN_ROWS = 1_792
#: ... to this many dimensions (also what keeps a large map's rows compact: 1 kB instead of 72 kB)
AUTO_PCA_DIM = 256
#: ... with each principal axis scaled by its variance to this power (partial whitening; 0.5 would be full)
AUTO_WHITEN_POWER = 0.25


def auto_whitening(rows: int, dim: int) -> int | None:
    """The dimension ``--pca-dim auto`` whitens a map of ``rows`` rows of a ``dim``-D describer to (with
    :data:`AUTO_WHITEN_POWER`), or None: the rows stay as described (fewer than :data:`AUTO_WHITEN_ROWS`, or a
    describer no wider than :data:`AUTO_PCA_DIM`)."""
    return AUTO_PCA_DIM if rows >= AUTO_WHITEN_ROWS and dim > AUTO_PCA_DIM else None


def auto_whitened(map_desc: np.ndarray, query_desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A map's rows and its queries' descriptors as a map ``build-map`` makes by default holds and searches them:
    whitened by a PCA fitted on the rows (:func:`auto_whitening`, :data:`AUTO_WHITEN_POWER`) when the map is large
    enough, else as they are (for jobs that describe a map in memory, such as ``paper-table``)."""
    dim = auto_whitening(len(map_desc), np.shape(map_desc)[1])
    if dim is None:
        return map_desc, query_desc
    pca = fit_pca(map_desc, dim, power=AUTO_WHITEN_POWER)
    return pca.apply(map_desc), pca.apply(query_desc)


@dataclass
class ScanRows:
    """Described map scans, one row each (:func:`describe_scans`): what a map is written from; a build split in
    shards (``build-map --engine ray``) makes one per shard, in order."""

    descriptors: np.ndarray  # float32 [n, D]
    poses: np.ndarray  # float64 [n, 4, 4]
    stamps: np.ndarray  # float64 [n]
    frames: np.ndarray  # int64 [n]
    views: list  # [n] View
    bevs: np.ndarray | None  # uint8 [n, rows, cols], or None without BEVs
    skipped: dict[str, int]
    local: np.ndarray | None = None  # int8 [n, h, w, channels] local features, or None

    @classmethod
    def concat(cls, parts: Sequence[ScanRows]) -> ScanRows:
        """One ScanRows of several, in order (a sequence's shards)."""
        skipped: dict[str, int] = {}
        for p in parts:
            for k, v in p.skipped.items():
                skipped[k] = skipped.get(k, 0) + v
        return cls(np.concatenate([p.descriptors for p in parts]), np.concatenate([p.poses for p in parts]),
                   np.concatenate([p.stamps for p in parts]), np.concatenate([p.frames for p in parts]),
                   [v for p in parts for v in p.views],
                   None if parts[0].bevs is None else np.concatenate([p.bevs for p in parts]), skipped,
                   None if parts[0].local is None else np.concatenate([p.local for p in parts]))


def describe_scans(scans: Iterable[MapScan], describer: Describer, *, batch_size: int = 32,
                   store_bevs: bool = True, store_local: bool | None = None) -> ScanRows:
    """Describe map scans in batches; a scan whose BEV is empty is left out and counted (``skipped``).

    With ``store_bevs`` the rows also keep their BEVs (for the BEV check); with ``store_local`` too their local
    features (``describe_local``, a network describer's; for the re-ranking by local-feature matches,
    :mod:`i2p_rec_core.retrieval.rerank`), from the same pass as the descriptors: True requires them, None keeps
    them whenever the describer has them and the BEVs are stored, False never."""
    if batch_size < 1:
        msg = f'batch size must be >= 1, got {batch_size}'
        raise ConfigError(msg)
    desc, poses, stamps, frames, bevs, yaws, local = [], [], [], [], [], [], []
    can_local = store_bevs and has_local_features(describer)
    if store_local is None:
        store_local = can_local
    if store_local and not can_local:
        msg = (f'local features need a network describer and the BEVs stored (describer {describer.kind!r}, '
               f'BEVs {"stored" if store_bevs else "not stored"})')
        raise ConfigError(msg)
    skipped: dict[str, int] = {}

    def placed(scan: MapScan) -> bool:
        # An empty or all-invalid scan has no place to describe: it is counted, never a row that cannot load.
        if np.any(_primary(scan.bev)):
            return True
        skipped['empty BEV'] = skipped.get('empty BEV', 0) + 1
        return False

    for batch in _batches((s for s in scans if placed(s)), batch_size):
        stack = np.stack([s.bev for s in batch])
        if store_local:
            d, lf = describer.describe_local(stack)
            desc.append(d)
            local.append(lf)
        else:
            desc.append(describer.describe(stack))
        if store_bevs:
            bevs.append(quantize_bevs(_primary(stack, batch=True)))
        poses.extend(np.asarray(s.pose, dtype=np.float64) for s in batch)
        stamps.extend(float(s.stamp) for s in batch)
        frames.extend(int(s.frame) for s in batch)
        yaws.extend(s.view for s in batch)
    shape = tuple(describer.bev_config.shape)
    return ScanRows(
        np.concatenate(desc).astype(np.float32) if desc else np.zeros((0, describer.dim), np.float32),
        np.stack(poses) if poses else np.zeros((0, 4, 4)), np.array(stamps, dtype=np.float64),
        np.array(frames, dtype=np.int64), yaws,
        (np.concatenate(bevs) if bevs else np.zeros((0, *shape), np.uint8)) if store_bevs else None, skipped,
        np.concatenate(local) if local else None)


def _primary(bev: np.ndarray, batch: bool = False) -> np.ndarray:
    """The first window's image of a scan's BEV (or a batch's): the one a map stores and the check compares."""
    several = bev.ndim == (4 if batch else 3)
    return (bev[:, 0] if batch else bev[0]) if several else bev


def write_scan_rows(
    parts: Sequence[ScanRows], identity: dict, out_dir: str | Path, *, pca_dim: int | None = None,
    whiten: bool = True, whiten_power: float = 0.5, dtype: str = 'float32', crop: CropMode | str = CropMode.FRUSTUM,
    source: dict | None = None, overwrite: bool = False, camera_mount: CameraMount | None = None,
    pca: PcaWhitening | None = None, sources: list[dict] | None = None,
) -> Path:
    """Write the map of described scans (the parts in order; see :func:`build_map` for the options).

    ``sources``: one record per part (a map of several drives): each row keeps which part it came from
    (the map's ``sources``, as :func:`~i2p_rec_core.map.merge_maps` writes them)."""
    skipped: dict[str, int] = {}
    for part in parts:
        for k, v in part.skipped.items():
            skipped[k] = skipped.get(k, 0) + v
    if sources is not None and len(sources) != len(parts):
        msg = f'{len(sources)} source records for {len(parts)} parts'
        raise ConfigError(msg)
    row_source = np.concatenate([np.full(len(p.descriptors), i) for i, p in enumerate(parts)]) if parts else None
    parts = [p for p in parts if len(p.descriptors)]
    if not parts:
        why = f' ({skipped["empty BEV"]} scans with an empty BEV were left out)' if skipped else ''
        msg = f'no map scans to build a map from{why}'
        raise DatabaseError(msg)
    descriptors = np.concatenate([p.descriptors for p in parts])
    if pca is not None and pca_dim is not None:
        msg = 'give pca_dim (fit a PCA) or pca (apply one), not both'
        raise ConfigError(msg)
    if pca_dim is not None:
        pca = fit_pca(descriptors, pca_dim, whiten, power=whiten_power)
    if pca is not None:
        descriptors = pca.apply(descriptors)
    yaws = [v for p in parts for v in p.views]
    store_bevs = parts[0].bevs is not None
    with_local = all(p.local is not None for p in parts)
    return write_map(out_dir, descriptors, np.concatenate([p.poses for p in parts]),
                     np.concatenate([p.stamps for p in parts]), np.concatenate([p.frames for p in parts]),
                     identity, crop=crop, source=source, pca=pca, dtype=dtype, overwrite=overwrite,
                     bevs=np.concatenate([p.bevs for p in parts]) if store_bevs else None,
                     camera_mount=camera_mount, skipped=skipped, view_yaw=np.array([v.yaw for v in yaws]),
                     views=[v.to_list() for v in dict.fromkeys(yaws)],
                     sources=None if sources is None else (sources, row_source),
                     local=np.concatenate([p.local for p in parts]) if with_local else None)


#: the views a map keeps of each scan by default: the camera's own, and the rear seen from one lane to the
#: left, where the other direction drives in right-hand traffic (left-hand traffic: ``0,180:-3.5``). 3.5 m is
#: a lane's width (typically 3.25-3.75 m), a prior, not a fitted figure. Chosen on validation town 77 by a rule
#: written down first (mean cross-drive recall@1 of a same- and an opposite-direction drive, revisit recall
#: not below today's - 0.01): 0.573 with the camera's view alone, 0.648 with the rear from the camera's own
#: place, 0.815 with this (docs/design.md, "Views"). The rear view keeps only what a camera there would see
#: (:attr:`View.seen`, since 2026-12-18; docs/design.md, "Views that see what a camera there would see").
DEFAULT_VIEWS = '0,180:3.5'


def parse_views(spec: str | int) -> tuple[View, ...]:
    """Views from a spec: ``N`` (N evenly spaced headings from the camera's own: 1, 2 = and the rear, 4 = every
    90 deg) or comma-separated ``YAW[:LEFT[:all]]`` (degrees to the left, metres to the left), e.g. ``0,180:3.5`` =
    the camera's view and the rear view from one lane to the left (the other direction's lane in right-hand
    traffic). A view keeps only the points a camera there would see (:attr:`View.seen`); ``:all`` keeps every
    point, as maps before 2026-12-18.
    """
    text = str(spec).strip()
    if text.isdigit():
        n = int(text)
        if not 1 <= n <= 36:
            msg = f'views: a count from 1 to 36, or YAW[:LEFT],... (degrees, metres); got {spec!r}'
            raise ConfigError(msg)
        return tuple(View(2.0 * np.pi * k / n) for k in range(n))
    views = []
    for part in text.split(','):
        yaw_text, _, left_text = part.strip().partition(':')
        left_text, _, points = left_text.partition(':')
        if points not in ('', 'all'):
            msg = (f'views: bad view {part!r} in {spec!r}: the third field can only be "all" (every point), '
                   'e.g. 180:3.5:all')
            raise ConfigError(msg)
        try:
            yaw_deg, left = float(yaw_text), float(left_text) if left_text else 0.0
        except ValueError:
            msg = f'views: bad view {part!r} in {spec!r}: expected YAW[:LEFT] (degrees, metres), e.g. 180:3.5'
            raise ConfigError(msg) from None
        if not (np.isfinite(yaw_deg) and np.isfinite(left) and abs(left) <= 20):
            msg = f'views: view {part!r} must have a finite yaw and a left offset within 20 m'
            raise ConfigError(msg)
        views.append(View(float(np.radians(yaw_deg % 360.0)), left, seen=points != 'all'))
    if len(views) > 36 or len(set(views)) != len(views):
        msg = f'views: at most 36 distinct views, got {spec!r}'
        raise ConfigError(msg)
    return tuple(views)


def _turn_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def view_pose(pose: np.ndarray, view: View, mount: CameraMount | None = None) -> np.ndarray:
    """float64 [4, 4] the base_link of a robot whose camera sits at the view's place (the mapping camera moved
    ``left_m`` to its left and turned ``yaw`` about its vertical: its level frame when the rig declares a mount,
    else base_link, which is the camera's place in KITTI's rig)."""
    if view.yaw == 0.0 and view.left_m == 0.0:
        return np.asarray(pose, dtype=np.float64)
    L = np.eye(4) if mount is None else mount.T_base_level
    move = np.eye(4)
    move[1, 3] = view.left_m
    return np.asarray(pose, dtype=np.float64) @ L @ move @ _turn_z(view.yaw) @ np.linalg.inv(L)


def view_points(scan: np.ndarray, T_bev_velo: np.ndarray, config: BevConfig, camera, crop: CropMode | str,
                view: View = View()) -> np.ndarray:
    """float32 [N, 3] a LiDAR scan's points in the BEV frame of one of its views, cropped like the camera cloud;
    a culled view (:attr:`View.culled`) keeps only those a camera at the view would see."""
    return lidar_view_points(scan, T_bev_velo, config, camera, crop, view.yaw, view.left_m, view.seen)


def scan_views(
    points: np.ndarray, T_bev_velo: np.ndarray, camera, config: BevConfig | Sequence[BevConfig],
    crop: CropMode | str, pose: np.ndarray, stamp: float, frame: int, views: tuple[View, ...] = (View(),),
    mount: CameraMount | None = None,
) -> list[MapScan]:
    """The MapScans of one LiDAR scan (float [N, >=3] in its own frame, ``T_bev_velo`` into the mapping
    camera's BEV frame, ``pose`` its base_link in the map): one per view, the BEV seen from the view's place.

    ``config`` is a window, or the windows of a describer of several (``describer_windows``): each scan's BEV is
    then [W, rows, cols], and windows that differ only in their ground cut or ceiling share one projection of the
    view (a ceiling cuts depth clouds only: a LiDAR sees nothing above its upper beam)."""
    windows = (config,) if isinstance(config, BevConfig) else tuple(config)
    out = []
    for v in views:
        uncut: dict[BevConfig, np.ndarray] = {}
        images = []
        for w in windows:
            base = w.bounds
            if base not in uncut:
                uncut[base] = view_points(points, T_bev_velo, base, camera, crop, v)
            images.append(bev_image(cut_lidar_ground(uncut[base], w), w))
        bev = images[0] if len(windows) == 1 else np.stack(images)
        out.append(MapScan(bev, view_pose(pose, v, mount), float(stamp), int(frame), v))
    return out


def ceiling_window(config: BevConfig | Sequence[BevConfig]) -> BevConfig | None:
    """The first of a describer's windows (:func:`scan_views`' ``config``) with a ceiling, or None."""
    windows = (config,) if isinstance(config, BevConfig) else tuple(config)
    return next((w for w in windows if w.ceiling_deg is not None), None)


def kitti_lidar_edges(sequence, frames: Iterable[int], config: BevConfig) -> list[float]:
    """The upper edge (degrees, :func:`~i2p_rec_core.cloud.lidar_upper_edge` in ``config``) of each of a sequence's
    LiDAR scans that has points there: what a map of them records (its median, ``source.lidar_edge_deg``), so that
    a query's ceiling follows the LiDAR the map was made with (:func:`~i2p_rec_core.cloud.follow_lidar_edge`)."""
    T = sequence.calib.T_bev_velo
    edges = (lidar_upper_edge(transform(T, sequence.frames[i].read_scan()[:, :3].astype(np.float64)), config)
             for i in frames)
    return [e for e in edges if e is not None]


def kitti_map_scans(
    sequence, frames: Iterable[int] | None = None, config: BevConfig | Sequence[BevConfig] | None = None,
    crop: CropMode | str = CropMode.FRUSTUM, workers: int = 1, views: tuple[View, ...] | str | int = 1,
) -> Iterator[MapScan]:
    """MapScan records of a :class:`~i2p_rec_core.datasets.kitti.KittiOdometry` sequence's LiDAR scans, in order.

    Args:
        workers: threads reading + projecting scans ahead of the consumer (numpy and file reads
            release the GIL, so 2 threads on 2 cores keep the describer fed); at most
            ``2 * workers`` scans are in flight, whatever the sequence length.
        config: the window, or a describer's windows (:func:`scan_views`); default the paper's.
        views: views of each 360 deg scan (:class:`View`, or a :func:`parse_views` spec): one MapScan each,
            scan by scan; 1 = the camera's own view (the paper's map).

    Raises DatabaseError when the sequence has no poses (a map needs them).
    """
    if sequence.poses is None:
        msg = f'{sequence.seq_dir}: no poses file (poses/{sequence.sequence}.txt); a map needs poses'
        raise DatabaseError(msg)
    config = config or BevConfig()
    calib = sequence.calib
    crop = CropMode(crop)
    indices = list(range(len(sequence)) if frames is None else frames)

    views = views if isinstance(views, tuple) else parse_views(views)
    mount = sequence.mount

    def one(i: int) -> list[MapScan]:
        f = sequence.frames[i]
        return scan_views(f.read_scan(), calib.T_bev_velo, calib.camera, config, crop, f.pose, f.time, f.index,
                          views, mount)

    if workers <= 1:
        for i in indices:
            yield from one(i)
        return
    with ThreadPoolExecutor(workers, thread_name_prefix='map-scan') as pool:
        pending: deque = deque()
        it = iter(indices)
        for i in it:
            pending.append(pool.submit(one, i))
            if len(pending) >= 2 * workers:
                break
        while pending:
            scans = pending.popleft().result()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.submit(one, nxt))
            yield from scans
