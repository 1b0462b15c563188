"""Shared fixtures. DDS stays on loopback, on a domain of the suite's own."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', '77')
# The suite's own cache (exported networks, i2p_rec_core.model.runtime), shared by its processes, not the user's.
_CACHE = tempfile.mkdtemp(prefix='i2p_rec_test_cache_')
os.environ['I2P_REC_CACHE_DIR'] = _CACHE


def pytest_sessionfinish(session, exitstatus):
    shutil.rmtree(_CACHE, ignore_errors=True)


# The slowest files first (about 145, 100, 92, 91, 35, 31, 22 and 17 s on 2 cores, run alone, 2026-12-23), the rest
# in their own order: `make test` hands whole files to two workers (pytest-xdist, --dist loadfile), and the files
# started last should be short ones, so that both workers finish together.
_SLOWEST_FIRST = ('test_cross_drive.py', 'test_place_node.py', 'test_train.py', 'test_node_robot.py',
                  'test_demo.py', 'test_city_map.py', 'test_motion_stereo.py', 'test_mono_depth.py')


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file keeps its tests' order

REPO = Path(__file__).resolve().parent.parent


def kitti_root() -> Path | None:
    """The shared KITTI sample: $I2P_REC_KITTI_DIR or ../shared/data/kitti_odometry."""
    env = os.environ.get('I2P_REC_KITTI_DIR')
    candidates = [Path(env)] if env else []
    candidates.append(REPO.parent / 'shared' / 'data' / 'kitti_odometry')
    for c in candidates:
        if (c / 'sequences' / '04' / 'calib.txt').is_file():
            return c
    return None


@pytest.fixture(scope='session')
def kitti_dir() -> Path:
    root = kitti_root()
    if root is None:
        pytest.skip('KITTI sample not found: set I2P_REC_KITTI_DIR or place it at ../shared/data/kitti_odometry')
    return root


@pytest.fixture(scope='session')
def kitti_seq(kitti_dir):
    from i2p_rec_core.datasets.kitti import KittiOdometry

    return KittiOdometry(kitti_dir, '04')


@pytest.fixture(scope='session')
def default_kitti_map(tmp_path_factory, kitti_dir) -> Path:
    """``build-map`` of the sample's 51 LiDAR scans with the product's defaults (the default describer and views),
    made once per session. Read it only: tests that change a map build their own."""
    from i2p_rec_core.jobs.cli import main

    out = tmp_path_factory.mktemp('default_kitti_map') / 'map'
    assert main(['build-map', '--kitti-root', str(kitti_dir), '--sequence', '04', '--out', str(out)]) == 0
    return out


@pytest.fixture(scope='session')
def tiny_town(tmp_path_factory) -> Path:
    """KITTI root of a tiny generated sequence '00' (30 frames, 416x128, town seed 0, drive seed 0).

    No revisit in so short a drive; deterministic; made once per test session.
    """
    from i2p_rec_core.jobs.synth import generate_sequence

    return generate_sequence(tmp_path_factory.mktemp('tiny_town'), '00', town_seed=0, drive_seed=0, frames=30,
                             image_size=(416, 128), blocks=(3, 3), progress=False)


@pytest.fixture(scope='module')
def one_torch_thread():
    """Tiny networks run fastest on one thread; two threads on a shared, busy machine spin at every barrier.
    Use in a module with ``pytestmark = pytest.mark.usefixtures('one_torch_thread')``."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def stereo_window(kitti_seq):
    """A function (frame index, BEV window) -> (frame, camera, SGBM depth, x, y, points) of a real frame: the
    query's fast path (``depth_window_xy``: x, y) checked equal to the cloud path (``crop_window``: points) first."""
    import numpy as np

    from i2p_rec_core.cloud import crop_window, depth_to_points, depth_window_xy
    from i2p_rec_core.depth.sgbm import SgbmDepth

    def window(index: int, config):
        f = kitti_seq.frames[index]
        cam = kitti_seq.calib.camera
        depth = SgbmDepth().estimate(*kitti_seq.read_pair(f), cam)
        x, y = depth_window_xy(depth, cam, config)
        pts = crop_window(depth_to_points(depth, cam), config)
        np.testing.assert_array_equal(x, pts[:, 0])
        np.testing.assert_array_equal(y, pts[:, 1])
        return f, cam, depth, x, y, pts

    return window
