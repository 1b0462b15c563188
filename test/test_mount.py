"""Camera mounts: a pitched, raised, yawed or rear-facing camera on its robot gives a gravity-aligned BEV and
the robot's base_link pose (i2p_rec_core.calib.CameraMount, the Localizer's pose fix, synth --camera-mount)."""

from __future__ import annotations

import numpy as np
import pytest

from i2p_rec_core.calib import OPTICAL_TO_BEV, OPTICAL_TO_FLU, CameraMount
from i2p_rec_core.datasets.kitti import KittiOdometry
from i2p_rec_core.errors import CalibrationError
from i2p_rec_core.geometry import yaw
from i2p_rec_core.localizer import Localizer, Query
from i2p_rec_core.mapping import build_map, kitti_map_scans
from i2p_rec_core.model import TrainingFreeDescriptor

PITCH = np.radians(8.0)


def test_mount_math_by_hand():
    level = CameraMount.from_xyz_rpy([0, 0, 0], [0, 0, 0])
    assert np.allclose(level.T_base_cam, OPTICAL_TO_FLU) and np.allclose(level.T_bev_cam, OPTICAL_TO_BEV)
    assert np.allclose(level.T_base_level, np.eye(4))
    # pitched 8 deg down (REP-103: positive pitch turns the nose down), 1.2 m forward, 0.5 m up
    m = CameraMount.from_xyz_rpy([1.2, 0, 0.5], [0, PITCH, 0])
    ahead = m.T_bev_cam @ [0, 0, 10.0, 1]  # 10 m along the optical axis
    assert np.allclose(ahead[:3], [0, 10 * np.cos(PITCH), -10 * np.sin(PITCH)])
    assert np.allclose(m.T_base_level[:3, :3], np.eye(3)) and np.allclose(m.T_base_level[:3, 3], [1.2, 0, 0.5])
    # a camera looking back: its level frame faces -x; rolled and pitched, its BEV still has z up
    back = CameraMount.from_xyz_rpy([-0.5, 0, 1.0], [0.1, 0.2, np.pi])
    assert np.allclose(back.T_base_level[:3, 0], [-1, 0, 0]) and np.allclose(back.T_base_level[:3, 2], [0, 0, 1])
    up_in_optical = np.linalg.inv(back.T_base_cam)[:3, :3] @ [0, 0, 1]
    assert np.allclose(back.T_bev_cam[:3, :3] @ up_in_optical, [0, 0, 1])
    assert np.allclose(CameraMount.parse('1.2, 0, 0.5, 0, 0.13962634, 0').T_base_cam, m.T_base_cam, atol=1e-8)
    assert np.allclose(CameraMount.from_dict(m.to_dict()).T_base_cam, m.T_base_cam)
    with pytest.raises(CalibrationError, match='six numbers'):
        CameraMount.parse('1 2 3')
    with pytest.raises(CalibrationError, match='straight up or down'):
        CameraMount.from_xyz_rpy([0, 0, 0], [0, np.pi / 2, 0])


@pytest.fixture(scope='module')
def rigs(tmp_path_factory, tiny_town):
    """The tiny town's drive rendered again with its cameras pitched 8 deg and raised 0.5 m (the LiDAR stays
    on the base), and a map of the level drive's LiDAR."""
    from i2p_rec_core.jobs.synth import generate_sequence

    root = tmp_path_factory.mktemp('mounted')
    mount = CameraMount.from_xyz_rpy([0, 0, 0.5], [0, PITCH, 0])
    generate_sequence(root, '00', town_seed=0, drive_seed=0, frames=30, image_size=(416, 128), blocks=(3, 3),
                      progress=False, camera_mount=mount)
    level, pitched = KittiOdometry(tiny_town, '00'), KittiOdometry(root, '00')
    map_dir = build_map(kitti_map_scans(level), TrainingFreeDescriptor(), root / 'map')
    return level, pitched, map_dir


def test_a_declared_mount_reaches_poses_calib_and_answers(rigs):
    level, pitched, map_dir = rigs
    assert level.mount is None and pitched.mount is not None
    # base_link is the robot's, not the pitched camera's: the two drives share their base poses
    assert np.allclose(pitched.poses, level.poses, atol=1e-6)
    # the LiDAR -> BEV transform is level in both (the mounted camera's BEV is gravity-aligned), 0.5 m lower
    lv, pv = level.calib.T_bev_velo, pitched.calib.T_bev_velo
    assert np.allclose(lv[:3, :3], pv[:3, :3], atol=1e-9) and np.isclose(pv[2, 3] - lv[2, 3], -0.5, atol=1e-6)

    with_mount = Localizer.from_paths(map_dir, top_k=3, mount=pitched.mount)
    without = Localizer.from_paths(map_dir, top_k=3)
    cam = pitched.calib.camera
    errors, headings, recall_mount, recall_plain = [], [], [], []
    for f in pitched.frames[::3]:
        pair = pitched.read_pair(f)
        a = with_mount.localize(Query.stereo(*pair, cam)).candidates[0]
        b = without.localize(Query.stereo(*pair, cam.with_mount(None))).candidates[0]
        truth = f.pose[:3, 3]
        recall_mount.append(np.linalg.norm(a.position - truth) <= 10)
        recall_plain.append(np.linalg.norm(b.position - truth) <= 10)
        # the published pose is the robot's base_link: the map scan's, moved by the 6 cm of the left camera
        errors.append(np.linalg.norm(a.pose[:2, 3] - level.poses[a.index][:2, 3]))
        headings.append(abs(np.degrees(np.angle(np.exp(1j * (yaw(a.pose) - yaw(f.pose)))))))
    assert np.mean(recall_mount) >= np.mean(recall_plain) - 0.03 and np.mean(recall_mount) >= 0.8
    assert max(errors) < 0.1 and np.median(headings) < 5.0


def test_a_camera_turned_on_its_robot_gives_the_robots_heading(rigs):
    level, _, map_dir = rigs
    # The level drive's own images, declared to come from a camera turned 90 deg left on its robot: the answer
    # (the map scan that saw this view) means the robot faces 90 deg right of the scan's heading.
    turned = CameraMount.from_xyz_rpy([0, 0, 0], [0, 0, np.pi / 2])
    loc = Localizer.from_paths(map_dir, top_k=1, mount=turned)
    f = level.frames[12]
    c = loc.localize(Query.stereo(*level.read_pair(f), level.calib.camera)).candidates[0]
    scan = level.poses[c.index]
    turn = np.degrees(np.angle(np.exp(1j * (yaw(c.pose) - yaw(scan)))))
    # (to a few thousandths of a degree: the scan's own slight tilt enters the composed heading)
    assert np.isclose(turn, -90.0, atol=0.05) and np.allclose(c.pose[:3, 3], scan[:3, 3])
