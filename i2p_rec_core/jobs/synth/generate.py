"""Town + drive -> a KITTI odometry sequence on disk (the step behind ``i2p-rec synth``)."""

from __future__ import annotations

import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ...calib import OPTICAL_TO_FLU, CameraMount
from ...errors import ConfigError, DataError
from .drive import T_CAM0_VELO, Drive, plan_drive
from .lidar import LidarModel, scan
from .render import PinholeGrid, render_camera
from .scene import Scene
from .town import Town, make_town, parked_cars
from .writer import CAMERA_X, kitti_intrinsics, write_frame, write_sequence_meta

__all__ = [
    'DEFAULT_BLOCKS', 'DEFAULT_FRAMES', 'FORMAT_VERSION', 'TOWN_POSE_KEY', 'FrameData', 'World', 'camera_pose',
    'generate_sequence', 'make_world', 'render_frame',
]

#: bumped whenever the generator's output for given seeds changes
FORMAT_VERSION = 2
DEFAULT_BLOCKS = (5, 5)
#: a default-length drive: ~1 km, long enough for several revisits
DEFAULT_FRAMES = 1000
#: synth.json's key of the first frame's base_link in the town frame (3x4 row-major): not a parameter
TOWN_POSE_KEY = 'T_town_base0'


@dataclass(frozen=True)
class World:
    """Everything a drive's frames are rendered from."""

    town: Town
    drive: Drive
    scene: Scene  # the town's static scene plus this drive's parked cars
    K: np.ndarray
    image_size: tuple[int, int]
    lidar: LidarModel
    seeds: tuple[int, int]
    #: cam0 optical -> the rig's base_link when the cameras are mounted otherwise than KITTI's (pitched,
    #: raised); None: cam0 is the base, level, as in KITTI. The LiDAR stays on the base either way.
    T_base_cam0: np.ndarray | None = None

    def T_world_cam0(self, index: int) -> np.ndarray:
        """float64 [4, 4] cam0 optical -> world at frame ``index`` (with the mount, when there is one)."""
        level = self.drive.T_world_cam0[index]
        if self.T_base_cam0 is None:
            return level
        return level @ OPTICAL_TO_FLU.T @ self.T_base_cam0

    @property
    def T_town_base0(self) -> np.ndarray:
        """float64 [4, 4] the first frame's base_link in the town frame: the common ground truth of all drives of
        a town (the KITTI reader's poses are ``inv(T_town_base0) @ T_town_base_i``, with or without a mount)."""
        return self.drive.T_world_cam0[0] @ OPTICAL_TO_FLU.T

    def kitti_poses(self) -> np.ndarray:
        """float64 [N, 4, 4] cam0 poses in the first frame's cam0 frame (poses/XX.txt)."""
        if self.T_base_cam0 is None:
            return self.drive.kitti_poses()
        cams = np.stack([self.T_world_cam0(i) for i in range(len(self.drive.T_world_cam0))])
        return np.linalg.inv(cams[0]) @ cams

    @property
    def T_cam0_velo(self) -> np.ndarray:
        """float64 [4, 4] Velodyne -> cam0 (calib.txt Tr): the LiDAR sits on the base, the cameras on the mount."""
        if self.T_base_cam0 is None:
            return T_CAM0_VELO
        return np.linalg.inv(self.T_base_cam0) @ OPTICAL_TO_FLU @ T_CAM0_VELO


@dataclass(frozen=True)
class FrameData:
    """One rendered frame: uint8 [H, W, 3] left/right RGB, float32 [H, W] left depth, float32 [N, 4] scan."""

    left: np.ndarray
    right: np.ndarray
    depth: np.ndarray
    scan: np.ndarray


def make_world(town_seed: int, drive_seed: int, frames: int, image_size: tuple[int, int] = (1242, 375),
               blocks: tuple[int, int] = DEFAULT_BLOCKS, town: Town | None = None,
               camera_mount: CameraMount | None = None, route_seed: int | None = None,
               reverse: bool = False) -> World:
    """Town, drive and parked cars for the seeds (pass ``town`` to reuse one already made).

    ``camera_mount``: where cam0 (the rig of the four cameras) sits on the base, whose place is cam0's
    default (level, CAMERA_HEIGHT above the road); None = there (KITTI's rig). ``route_seed``, ``reverse``:
    the route driven (:func:`~.drive.plan_drive`); the parked cars are always the drive seed's."""
    width, height = (int(v) for v in image_size)
    if width < 32 or height < 16 or width > 4096 or height > 4096:
        msg = f'image size {width}x{height} is out of range (32x16 .. 4096x4096)'
        raise ConfigError(msg)
    if frames < 1:
        msg = f'frames must be >= 1, got {frames}'
        raise ConfigError(msg)
    town = town if town is not None and town.seed == town_seed else make_town(town_seed, blocks)
    drive = plan_drive(town, drive_seed, frames, route_seed, reverse)
    cars_rng = np.random.default_rng(np.random.SeedSequence([int(town_seed), int(drive_seed), 0xCA25]))
    scene = town.scene.merged(parked_cars(town, cars_rng))
    return World(town, drive, scene, kitti_intrinsics(width, height), (width, height), LidarModel(),
                 (int(town_seed), int(drive_seed)), None if camera_mount is None else camera_mount.T_base_cam)


def camera_pose(world: World, index: int, cam: int) -> np.ndarray:
    """float64 [4, 4] optical frame -> world of KITTI camera ``cam`` (0..3) at frame ``index``."""
    T = np.eye(4)
    T[0, 3] = CAMERA_X[cam]
    return world.T_world_cam0(index) @ T


_NOISE: dict[tuple, np.ndarray] = {}
_NOISE_MARGIN = 64


def _noise_tile(height: int, width: int) -> np.ndarray:
    """int16 [H + 64, W + 64, 3] sensor noise, sigma 1.5 grey levels (one fixed draw, cached)."""
    key = (height, width)
    tile = _NOISE.get(key)
    if tile is None:
        rng = np.random.default_rng(np.random.SeedSequence([height, width, 0x5E75]))
        shape = (height + _NOISE_MARGIN, width + _NOISE_MARGIN, 3)
        tile = np.round(rng.standard_normal(shape) * 1.5).astype(np.int16)
        _NOISE.clear()
        _NOISE[key] = tile
    return tile


def _sensor(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What a real camera adds to the ideal image: slight optical blur and sensor noise.

    The noise is a window at a random offset into one fixed noise field: independent between
    the two cameras and between frames as far as matching can tell, at a fraction of the cost of
    fresh normal draws per pixel.
    """
    h, w = rgb.shape[:2]
    dy, dx = (int(v) for v in rng.integers(0, _NOISE_MARGIN + 1, 2))
    noise = _noise_tile(h, w)[dy:dy + h, dx:dx + w]
    blurred = cv2.GaussianBlur(rgb, (3, 3), 0.5)
    return np.clip(blurred.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def render_frame(world: World, index: int, lidar: bool = True) -> FrameData:
    """Render frame ``index`` of the world's drive (deterministic per world and index)."""
    width, height = world.image_size
    town = world.town
    cam_rng = np.random.default_rng(np.random.SeedSequence([*world.seeds, int(index), 0xCA3E]))
    left, depth = render_camera(world.scene, town.textures, town.ground_material,
                                PinholeGrid(world.K, width, height, camera_pose(world, index, 2)))
    right, _ = render_camera(world.scene, town.textures, town.ground_material,
                             PinholeGrid(world.K, width, height, camera_pose(world, index, 3)))
    left, right = _sensor(left, cam_rng), _sensor(right, cam_rng)
    if lidar:
        rng = np.random.default_rng(np.random.SeedSequence([*world.seeds, int(index), 0x11DA]))
        pts = scan(world.scene, town.ground_material, world.drive.T_world_cam0[index] @ T_CAM0_VELO, rng,
                   world.lidar)
    else:
        pts = np.zeros((0, 4), dtype=np.float32)
    return FrameData(left, right, depth, pts)


# Worker processes inherit the world through fork (no pickling of the town).
_WORKER_WORLD: World | None = None


def _render_and_write(args: tuple[Path, int, int]) -> int:
    """Render the drive's frame ``index`` and write it as the sequence's frame ``out_index``."""
    seq_dir, out_index, index = args
    assert _WORKER_WORLD is not None
    f = render_frame(_WORKER_WORLD, index)
    write_frame(seq_dir, out_index, f.left, f.right, f.depth, f.scan)
    return len(f.scan)


def generate_sequence(
    out_root: str | Path,
    sequence: str = '00',
    town_seed: int = 0,
    drive_seed: int = 0,
    frames: int = DEFAULT_FRAMES,
    image_size: tuple[int, int] = (1242, 375),
    blocks: tuple[int, int] = DEFAULT_BLOCKS,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    town: Town | None = None,
    camera_mount: CameraMount | None = None,
    route_seed: int | None = None,
    reverse: bool = False,
    every: int = 1,
) -> Path:
    """Generate a synthetic KITTI odometry sequence and return the KITTI root (``out_root``).

    Opened with ``KittiOdometry(out_root, sequence)``. A sequence already there with the same
    parameters (its ``synth.json``) is left as it is; one with other parameters is an error unless
    ``overwrite``.

    Args:
        out_root: KITTI root to write into (``sequences/XX`` and ``poses/XX.txt``).
        sequence: two-digit sequence name.
        town_seed, drive_seed: the town and the drive through it.
        frames: number of frames (~1 m apart).
        image_size: (width, height) of the camera images.
        blocks: town size in blocks (x, y).
        workers: processes rendering frames in parallel (fork; 1 = in this process).
        town: a town made before with :func:`make_town` for ``town_seed`` (saves regenerating it).
        camera_mount: the cameras' rig (cam0) on the base (:func:`make_world`); written to calib.txt as
            ``T_base_cam0``, which :class:`~i2p_rec_core.datasets.kitti.KittiOdometry` reads.
        route_seed, reverse: drive the route of another drive seed, or backwards (:func:`~.drive.plan_drive`).
        every: write every n-th frame of the drive only (~n m apart): the sequence's frame i is the drive's frame
            i * every, byte for byte, and the drive (its route, parked cars, poses) is the one of ``frames``
            frames. For maps and tests that would only read every n-th frame; 1 = every frame.

    synth.json records the parameters and ``T_town_base0``, the first frame's base_link in the town frame,
    so drives of one town share a ground truth (:attr:`KittiOdometry.common_frame`).
    """
    root = Path(out_root)
    if not (str(sequence).isdigit() and len(str(sequence)) == 2):
        msg = f'sequence must be two digits like 00, got {sequence!r}'
        raise ConfigError(msg)
    every = int(every)
    if every < 1:
        msg = f'every must be >= 1, got {every}'
        raise ConfigError(msg)
    seq_dir = root / 'sequences' / sequence
    manifest = {
        'generator': 'i2p_rec synth', 'format_version': FORMAT_VERSION, 'town_seed': int(town_seed),
        'drive_seed': int(drive_seed), 'frames': int(frames), 'image_size': [int(v) for v in image_size],
        'blocks': [int(v) for v in blocks],
    }
    if camera_mount is not None:
        manifest['camera_mount'] = camera_mount.to_dict()
    if route_seed is not None and int(route_seed) != int(drive_seed):
        manifest['route_seed'] = int(route_seed)
    if reverse:
        manifest['reverse'] = True
    if every > 1:
        manifest['every'] = every
    mark = seq_dir / 'synth.json'
    if mark.exists() and not overwrite:
        try:
            old = json.loads(mark.read_text())
        except (OSError, ValueError):
            old = None
        if isinstance(old, dict) and {k: v for k, v in old.items() if k != TOWN_POSE_KEY} == manifest:
            if progress:
                print(f'{seq_dir}: already generated with these parameters, skipped')
            return root
        msg = f'{seq_dir}: holds a sequence made with other parameters ({mark.name}); pass overwrite to replace it'
        raise DataError(msg)
    if mark.exists():
        mark.unlink()
    t0 = time.perf_counter()
    world = make_world(town_seed, drive_seed, frames, image_size, blocks, town, camera_mount, route_seed, reverse)
    for sub in ('image_2', 'image_3', 'depth_2', 'velodyne'):
        (seq_dir / sub).mkdir(parents=True, exist_ok=True)
    t_setup = time.perf_counter() - t0
    t1 = time.perf_counter()
    indices = range(0, frames, every)
    bar = tqdm(total=len(indices), desc=f'synth {sequence}', unit='frame', disable=not progress or None)
    global _WORKER_WORLD
    _WORKER_WORLD = world
    try:
        jobs = [(seq_dir, out, i) for out, i in enumerate(indices)]
        if workers > 1:
            with ProcessPoolExecutor(max_workers=workers, mp_context=get_context('fork')) as pool:
                for _ in pool.map(_render_and_write, jobs, chunksize=4):
                    bar.update(1)
        else:
            for job in jobs:
                _render_and_write(job)
                bar.update(1)
    finally:
        _WORKER_WORLD = None
        bar.close()
    elapsed = time.perf_counter() - t1
    manifest[TOWN_POSE_KEY] = [float(v) for v in world.T_town_base0[:3].ravel()]
    write_sequence_meta(root, sequence, world.K, world.drive.times[::every], world.kitti_poses()[::every], manifest,
                        world.T_cam0_velo, world.T_base_cam0)
    if progress:
        n = len(indices)
        print(f'{seq_dir}: {n} frames in {elapsed:.1f} s ({n / max(elapsed, 1e-9):.2f} frames/s, '
              f'town and drive {t_setup:.1f} s, {workers} worker(s), pid {os.getpid()})')
    return root
