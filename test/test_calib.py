from __future__ import annotations

import numpy as np
import pytest

from i2p_rec_core.calib import camera_from_camera_info, read_kitti_odometry_calib, read_kitti_raw_calib
from i2p_rec_core.errors import CalibrationError, I2PRecError


def test_kitti_odometry_calib_matches_file(kitti_seq):
    calib = kitti_seq.calib
    text = (kitti_seq.seq_dir / 'calib.txt').read_text().splitlines()
    values = {line.split(':')[0]: np.array(line.split(':')[1].split(), float) for line in text if line}
    assert np.array_equal(calib.P2, values['P2'].reshape(3, 4))
    assert np.array_equal(calib.P3, values['P3'].reshape(3, 4))
    assert np.array_equal(calib.camera.K, values['P2'].reshape(3, 4)[:, :3])
    assert calib.camera.baseline == pytest.approx(0.54, abs=0.005)
    assert calib.camera.size == (1226, 370)
    # Velodyne -> cam2 is Tr followed by cam2's offset from cam0.
    Tr = np.vstack([values['Tr'].reshape(3, 4), [0, 0, 0, 1]])
    offset = np.linalg.solve(calib.P2[:, :3], calib.P2[:, 3])
    assert np.allclose(calib.T_cam_velo[:3, 3], Tr[:3, 3] + offset)
    assert np.allclose(calib.T_cam_velo[:3, :3], Tr[:3, :3])


def _write_raw(tmp_path, kitti_seq):
    c = kitti_seq.calib
    cc = tmp_path / 'calib_cam_to_cam.txt'
    vc = tmp_path / 'calib_velo_to_cam.txt'
    fmt = lambda a: ' '.join(f'{x:.12e}' for x in np.asarray(a).ravel())  # noqa: E731
    cc.write_text(
        'calib_time: 09-Jan-2012 13:57:47\n'
        f'R_rect_00: {fmt(np.eye(3))}\nS_rect_02: 1.226000e+03 3.700000e+02\n'
        f'P_rect_02: {fmt(c.P2)}\nP_rect_03: {fmt(c.P3)}\n')
    Tr = c.T_cam0_cam @ c.T_cam_velo
    vc.write_text(f'calib_time: x\nR: {fmt(Tr[:3, :3])}\nT: {fmt(Tr[:3, 3])}\n')
    return cc, vc


def test_kitti_raw_calib_equals_odometry(tmp_path, kitti_seq):
    cc, vc = _write_raw(tmp_path, kitti_seq)
    raw = read_kitti_raw_calib(cc, vc)
    odo = kitti_seq.calib
    assert raw.camera.size == odo.camera.size
    assert raw.camera.baseline == pytest.approx(odo.camera.baseline, abs=1e-9)
    assert np.allclose(raw.T_cam_velo, odo.T_cam_velo, atol=1e-9)


def test_camera_info_numbers():
    fx, B = 707.0912, 0.54
    p_left = [fx, 0, 601.9, 0, 0, fx, 183.1, 0, 0, 0, 1, 0]
    p_right = [fx, 0, 601.9, -fx * B, 0, fx, 183.1, 0, 0, 0, 1, 0]
    cam = camera_from_camera_info([fx, 0, 601.9, 0, fx, 183.1, 0, 0, 1], p_left, 1226, 370, p_right)
    assert cam.baseline == pytest.approx(B)
    assert cam.fx == fx and cam.cx == 601.9 and cam.size == (1226, 370)
    with pytest.raises(CalibrationError, match='baseline'):
        camera_from_camera_info(None, p_left, 1226, 370, p_left)


@pytest.mark.parametrize('content, match', [
    (None, 'cannot read'),
    ('P0: 1 2 3\n', 'missing P2'),
    ('P2: 1 2 3\nP3: 1 2\nTr: 1\n', 'P2 must hold 12'),
    ('garbage line without colon\n', 'expected "KEY: numbers"'),
])
def test_bad_calib_file(tmp_path, content, match):
    path = tmp_path / 'calib.txt'
    if content is not None:
        path.write_text(content)
    with pytest.raises(CalibrationError, match=match) as info:
        read_kitti_odometry_calib(path, (100, 100))
    assert str(path) in str(info.value)
    assert isinstance(info.value, I2PRecError)
