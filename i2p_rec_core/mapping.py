"""LiDAR scans + poses -> a map directory: the map side of the data path.

Each scan becomes its BEV (:func:`i2p_rec_core.pipeline.lidar_bev`, cut to the camera's frustum by default,
like the queries), the describer turns batches of BEVs into descriptors, and :func:`i2p_rec_core.map.write_map`
writes the directory atomically. ``i2p-rec build-map`` (KITTI-format sequences) and
:func:`msg_tools.replay.build_map_from_bag` (rosbag2) both build through :func:`build_map`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bev import BevConfig
from .calib import CameraMount
from .cloud import CropMode
from .errors import ConfigError, DatabaseError
from .map import quantize_bevs, write_map
from .model.base import Describer
from .pipeline import lidar_bev
from .retrieval.search import fit_pca

__all__ = ['MapScan', 'build_map', 'kitti_map_scans']


@dataclass(frozen=True)
class MapScan:
    """One map scan ready to describe.

    Attributes:
        bev: float32 [rows, cols] BEV image of the scan.
        pose: float64 [4, 4] base_link -> map.
        stamp: seconds.
        frame: source frame id.
    """

    bev: np.ndarray
    pose: np.ndarray
    stamp: float
    frame: int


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
    dtype: str = 'float32',
    crop: CropMode | str = CropMode.FRUSTUM,
    source: dict | None = None,
    overwrite: bool = False,
    store_bevs: bool = True,
    camera_mount: CameraMount | None = None,
) -> Path:
    """Describe map scans in batches and write the map (atomically); returns its path.

    A scan whose BEV is empty (no LiDAR point in the window and frustum: an empty or all-invalid scan) is
    left out and counted in the schema's ``scans_skipped``.

    Args:
        scans: MapScan records (e.g. :func:`kitti_map_scans`); wrap in tqdm for progress.
        describer: what computes the descriptors (its identity goes into the schema).
        pca_dim: fit PCA(-whitening) on the map's descriptors down to this many dimensions.
        store_bevs: keep each scan's BEV (uint8) in the map for the BEV check
            (:mod:`i2p_rec_core.retrieval.check`).
        camera_mount: the mapping camera's mount, when the scans' BEVs were gravity-aligned by it (recorded
            in the schema; :func:`kitti_map_scans` uses the sequence's).
    """
    if batch_size < 1:
        msg = f'batch size must be >= 1, got {batch_size}'
        raise ConfigError(msg)
    desc, poses, stamps, frames, bevs = [], [], [], [], []
    skipped: dict[str, int] = {}

    def placed(scan: MapScan) -> bool:
        # An empty or all-invalid scan has no place to describe: it is counted, never a row that cannot load.
        if np.any(scan.bev):
            return True
        skipped['empty BEV'] = skipped.get('empty BEV', 0) + 1
        return False

    for batch in _batches((s for s in scans if placed(s)), batch_size):
        stack = np.stack([s.bev for s in batch])
        desc.append(describer.describe(stack))
        if store_bevs:
            bevs.append(quantize_bevs(stack))
        poses.extend(np.asarray(s.pose, dtype=np.float64) for s in batch)
        stamps.extend(float(s.stamp) for s in batch)
        frames.extend(int(s.frame) for s in batch)
    if not desc:
        why = f' ({skipped["empty BEV"]} scans with an empty BEV were left out)' if skipped else ''
        msg = f'no map scans to build a map from{why}'
        raise DatabaseError(msg)
    descriptors = np.concatenate(desc)
    pca = None
    if pca_dim is not None:
        pca = fit_pca(descriptors, pca_dim, whiten)
        descriptors = pca.apply(descriptors)
    return write_map(out_dir, descriptors, np.stack(poses), np.array(stamps), np.array(frames),
                     describer.identity(), crop=crop, source=source, pca=pca, dtype=dtype, overwrite=overwrite,
                     bevs=np.concatenate(bevs) if store_bevs else None, camera_mount=camera_mount,
                     skipped=skipped)


def kitti_map_scans(
    sequence, frames: Iterable[int] | None = None, config: BevConfig | None = None,
    crop: CropMode | str = CropMode.FRUSTUM, workers: int = 1,
) -> Iterator[MapScan]:
    """MapScan records of a :class:`~i2p_rec_core.datasets.kitti.KittiOdometry` sequence's LiDAR scans, in order.

    Args:
        workers: threads reading + projecting scans ahead of the consumer (numpy and file reads
            release the GIL, so 2 threads on 2 cores keep the describer fed); at most
            ``2 * workers`` scans are in flight, whatever the sequence length.

    Raises DatabaseError when the sequence has no poses (a map needs them).
    """
    if sequence.poses is None:
        msg = f'{sequence.seq_dir}: no poses file (poses/{sequence.sequence}.txt); a map needs poses'
        raise DatabaseError(msg)
    config = config or BevConfig()
    calib = sequence.calib
    crop = CropMode(crop)
    indices = list(range(len(sequence)) if frames is None else frames)

    def one(i: int) -> MapScan:
        f = sequence.frames[i]
        return MapScan(lidar_bev(f.read_scan(), calib, config, crop), f.pose, f.time, f.index)

    if workers <= 1:
        yield from map(one, indices)
        return
    with ThreadPoolExecutor(workers, thread_name_prefix='map-scan') as pool:
        pending: deque = deque()
        it = iter(indices)
        for i in it:
            pending.append(pool.submit(one, i))
            if len(pending) >= 2 * workers:
                break
        while pending:
            scan = pending.popleft().result()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.submit(one, nxt))
            yield scan
