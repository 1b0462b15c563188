"""``build-map --engine ray``: the map's scans described in shards by Ray tasks, the map written as the serial
build writes it.

The frames are cut into contiguous shards (at most 256 frames, at least 4 a CPU); one Ray actor a CPU (holding
the describer and the sequence reader) reads a shard's LiDAR scans, projects their views and describes them
(:func:`~i2p_rec_core.mapping.describe_scans`, one torch thread an actor), two shards in flight an actor, the next
one handed to whichever actor finishes (a slow machine holds up no one). The driver puts the shards' rows back
in frame order and writes the map with :func:`~i2p_rec_core.mapping.write_scan_rows`, the writer of the
serial build (PCA, views, BEVs, skipped scans alike). Without ``address`` Ray starts on this machine with its
cores, on the loopback address, no dashboard; with one (``ray://HOST:10001`` or ``HOST:6379``) the tasks run on
that cluster, whose machines must see the dataset at the same path. The describer travels to the workers
in Ray's object store, so no model file need be copied.
"""

from __future__ import annotations

import math
import os
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from ..errors import ConfigError

__all__ = ['default_shards', 'ray_build_map', 'ray_describe', 'ray_session', 'shard_frames']


#: the largest shard a default cut makes (frames): small enough to keep every actor busy to the end
MAX_SHARD = 256


def default_shards(frames: int, cpus: int) -> int:
    """Shards of a default cut: 4 a CPU, more when a shard would exceed :data:`MAX_SHARD` frames."""
    return max(1, min(frames, max(4 * cpus, math.ceil(frames / MAX_SHARD))))


def shard_frames(frames: list[int], shards: int) -> list[list[int]]:
    """``frames`` cut into ``shards`` contiguous, near-equal, non-empty pieces (fewer when there are fewer frames)."""
    if shards < 1:
        msg = f'shards must be >= 1, got {shards}'
        raise ConfigError(msg)
    return [list(map(int, s)) for s in np.array_split(np.asarray(frames, dtype=np.int64), min(shards, len(frames)))
            if len(s)]


class _ShardWorker:
    """One Ray actor a core: holds the describer and the sequence reader, describes the shards it is given."""

    def __init__(self, root: str, sequence: str, describer, views, crop: str, batch_size: int,
                 store_bevs: bool, store_local: bool | None = None) -> None:
        import torch

        from ..datasets.kitti import KittiOdometry

        torch.set_num_threads(1)  # one actor a core
        self.seq = KittiOdometry(root, sequence)
        self.describer, self.views, self.crop = describer, views, crop
        self.batch_size, self.store_bevs, self.store_local = batch_size, store_bevs, store_local

    def describe(self, frames: list[int]):
        from ..mapping import describe_scans, kitti_map_scans
        from ..model.ensemble import describer_windows

        scans = kitti_map_scans(self.seq, frames, describer_windows(self.describer), self.crop, workers=1,
                                views=self.views)
        return describe_scans(scans, self.describer, batch_size=self.batch_size, store_bevs=self.store_bevs,
                              store_local=self.store_local)


def ray_build_map(
    root: str | Path, sequence: str, frames: list[int], describer, out_dir: str | Path, *, views,
    crop: str = 'frustum', address: str | None = None, shards: int | None = None, batch_size: int = 32,
    store_bevs: bool = True, store_local: bool | None = None, progress: bool = True, **write_options,
) -> Path:
    """Build a map of ``frames`` of a KITTI-format sequence with Ray; ``write_options`` go to
    :func:`~i2p_rec_core.mapping.write_scan_rows` (pca_dim, pca, dtype, source, overwrite, camera_mount, ...).

    Args:
        address: a Ray cluster to run on; None = start Ray on this machine (stopped again after).
        shards: pieces the frames are cut into (default: :func:`default_shards`); one actor a CPU describes them.
    """
    from ..mapping import write_scan_rows

    parts = ray_describe(root, sequence, frames, describer, views=views, crop=crop, address=address, shards=shards,
                         batch_size=batch_size, store_bevs=store_bevs, store_local=store_local, progress=progress)
    return write_scan_rows(parts, describer.identity(), out_dir, crop=crop, **write_options)


@contextmanager
def ray_session(address: str | None = None) -> Iterator[None]:
    """Ray for the block: joined at ``address`` (a cluster), else started on this machine with its cores, on the
    loopback address, no dashboard; stopped after only if started here. A no-op when Ray is already running, so a
    build of several sequences starts Ray once."""
    import ray

    if ray.is_initialized():
        yield
        return
    if address:
        ray.init(address=address, log_to_driver=False)
    else:
        ray.init(num_cpus=os.cpu_count() or 1, include_dashboard=False, _node_ip_address='127.0.0.1',
                 log_to_driver=False, configure_logging=False)
    try:
        yield
    finally:
        ray.shutdown()


def ray_describe(
    root: str | Path, sequence: str, frames: list[int], describer, *, views, crop: str = 'frustum',
    address: str | None = None, shards: int | None = None, batch_size: int = 32, store_bevs: bool = True,
    store_local: bool | None = None, progress: bool = True,
) -> list:
    """The described scans of ``frames`` (:class:`~i2p_rec_core.mapping.ScanRows`, one per shard, in frame
    order), computed by Ray actors (see :func:`ray_build_map`)."""
    import ray
    from tqdm import tqdm

    with ray_session(address):
        cpus = max(1, int(ray.cluster_resources().get('CPU', 1)))
        pieces = shard_frames(frames, shards or default_shards(len(frames), cpus))
        actor = ray.remote(num_cpus=1)(_ShardWorker)
        describer_ref = ray.put(describer)
        workers = [actor.remote(str(root), sequence, describer_ref, views, str(crop), batch_size, store_bevs,
                                store_local) for _ in range(min(cpus, len(pieces)))]
        todo = deque(range(len(pieces)))  # shard indices not yet handed out, in frame order
        parts: list = [None] * len(pieces)
        owner: dict = {}  # in-flight ref -> (shard, worker)

        def hand_out(w) -> None:
            i = todo.popleft()
            owner[w.describe.remote(pieces[i])] = (i, w)

        for _ in range(2):
            for w in workers:
                if todo:
                    hand_out(w)
        with tqdm(total=len(frames), desc=f'build-map {sequence} (ray)', unit='scan', disable=not progress) as bar:
            while owner:
                done, _ = ray.wait(list(owner), num_returns=1)
                i, w = owner.pop(done[0])
                parts[i] = ray.get(done[0])
                bar.update(len(pieces[i]))
                if todo:
                    hand_out(w)
    return parts
