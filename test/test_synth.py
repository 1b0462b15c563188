"""Synthetic towns: the KITTI reader opens them, geometry is consistent, drives revisit, output is deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from i2p_rec_core.calib import OPTICAL_TO_BEV
from i2p_rec_core.cloud import transform
from i2p_rec_core.datasets.kitti import KittiOdometry, read_depth_png
from i2p_rec_core.datasets.synth import CAMERA_HEIGHT, T_CAM0_VELO, kitti_intrinsics


def test_reader_opens_tiny_town(tiny_town):
    seq = KittiOdometry(tiny_town, '00')
    assert len(seq) == 30
    assert seq.image_size == (416, 128)
    cam = seq.calib.camera
    assert cam.baseline == pytest.approx(0.54)
    assert np.allclose(cam.K, kitti_intrinsics(416, 128))
    # Velodyne -> cam2: cam2 is 6 cm left of cam0, the Velodyne 0.27 m behind and 0.08 m above cam0.
    origin_in_cam2 = seq.calib.T_cam_velo[:3, 3]
    assert np.allclose(origin_in_cam2, [0.06, -0.08, -0.27])
    left, right = seq.read_pair(seq.frames[0])
    assert left.shape == (128, 416, 3) and left.dtype == np.uint8
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 1  # two viewpoints
    depth = read_depth_png(seq.frames[0].depth)
    assert depth.shape == (128, 416)
    assert (depth > 0).mean() > 0.5 and depth.max() < 256
    scan = seq.frames[0].read_scan()
    assert scan.shape[1] == 4 and len(scan) > 50_000
    assert scan[:, 3].min() >= 0 and scan[:, 3].max() <= 1
    # Poses: first frame at the origin, the drive moves ~1 m per frame on the ground.
    assert np.allclose(seq.poses[0], np.eye(4), atol=1e-9)
    step = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)
    assert 0.4 < step.min() and step.max() < 1.4
    assert np.abs(seq.poses[:, 2, 3]).max() < 2.0


def test_lidar_sees_the_ground_under_the_car(tiny_town):
    seq = KittiOdometry(tiny_town, '00')
    scan = seq.frames[5].read_scan()
    near = np.hypot(scan[:, 0], scan[:, 1]) < 15
    # Ground returns 1.65 + 0.08 m below the Velodyne (gentle slope: within a few cm at 15 m).
    z = np.median(scan[near & (scan[:, 2] < -1.0), 2])
    assert z == pytest.approx(-(CAMERA_HEIGHT + 0.08), abs=0.15)
    assert np.allclose(T_CAM0_VELO[:3, :3] @ [1, 0, 0], [0, 0, 1])  # Velodyne forward = optical z
    assert OPTICAL_TO_BEV.shape == (4, 4)
    pts = transform(seq.calib.T_bev_velo, scan[:, :3].astype(np.float64))
    assert np.median(pts[near & (scan[:, 2] < -1.0), 2]) == pytest.approx(-CAMERA_HEIGHT, abs=0.15)
