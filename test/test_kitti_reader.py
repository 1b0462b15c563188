from __future__ import annotations

import shutil

import numpy as np
import pytest

from i2p_rec_core.datasets.kitti import OPTICAL_TO_FLU, KittiOdometry, parse_frames, read_velodyne
from i2p_rec_core.errors import DataError


def test_parse_frames():
    assert parse_frames('0:51:10', 51) == [0, 10, 20, 30, 40, 50]
    assert parse_frames('5', 51) == [5]
    assert parse_frames(None, 3) == [0, 1, 2]
    assert parse_frames('-2:', 5) == [3, 4]
    for bad in ('a:b', '0:10:0', '1:2:3:4', '60', '10:5'):
        with pytest.raises(DataError):
            parse_frames(bad, 51)


def test_sequence_frames_and_poses(kitti_seq):
    assert len(kitti_seq) == 51
    f = kitti_seq.frames[10]
    assert f.left.name == '000010.png' and f.velodyne.exists()
    assert f.time == pytest.approx(kitti_seq.times[10])
    # REP-103 map frame: the car drives forward along +x, z stays near 0.
    pos = kitti_seq.poses[:, :3, 3]
    assert np.allclose(kitti_seq.poses[0], np.eye(4), atol=1e-6)
    assert pos[-1, 0] > 60 and abs(pos[-1, 1]) < 5 and abs(pos[-1, 2]) < 5
    # Same motion as the raw KITTI line, in other axes.
    raw = np.array((kitti_seq.root / 'poses/04.txt').read_text().split()[12:24], float).reshape(3, 4)
    assert np.allclose(OPTICAL_TO_FLU[:3, :3] @ raw[:, 3], pos[1])
    assert len(kitti_seq.select('0:51:10')) == 6


def test_velodyne_size_check(tmp_path, kitti_seq):
    scan = read_velodyne(kitti_seq.frames[0].velodyne)
    assert scan.dtype == np.float32 and scan.shape[1] == 4 and len(scan) > 100_000
    bad = tmp_path / 'bad.bin'
    bad.write_bytes(kitti_seq.frames[0].velodyne.read_bytes()[:-3])
    with pytest.raises(DataError, match='not a multiple of 16') as info:
        read_velodyne(bad)
    assert 'bad.bin' in str(info.value)


def _copy_seq(src, dst, n=2):
    seq = dst / 'sequences' / '04'
    for sub in ('image_2', 'image_3', 'velodyne'):
        (seq / sub).mkdir(parents=True)
    shutil.copy(src.seq_dir / 'calib.txt', seq / 'calib.txt')
    (seq / 'times.txt').write_text('\n'.join(f'{t:.6e}' for t in src.times[:n]) + '\n')
    for i in range(n):
        for sub, ext in (('image_2', 'png'), ('image_3', 'png'), ('velodyne', 'bin')):
            shutil.copy(src.seq_dir / sub / f'{i:06d}.{ext}', seq / sub / f'{i:06d}.{ext}')
    return seq


def test_unreadable_and_mismatched_images(tmp_path, kitti_seq):
    import cv2

    seq_dir = _copy_seq(kitti_seq, tmp_path)
    (seq_dir / 'image_2' / '000001.png').write_bytes(b'not a png')
    img = cv2.imread(str(seq_dir / 'image_3' / '000000.png'))
    cv2.imwrite(str(seq_dir / 'image_3' / '000000.png'), img[:-10])
    seq = KittiOdometry(tmp_path, '04')
    with pytest.raises(DataError, match='size mismatch|right image is') as info:
        seq.read_pair(seq.frames[0])
    assert '000000.png' in str(info.value)
    with pytest.raises(DataError, match='cannot read image') as info:
        seq.read_pair(seq.frames[1])
    assert 'image_2/000001.png' in str(info.value)


def test_missing_or_bad_tables(tmp_path, kitti_seq):
    seq_dir = _copy_seq(kitti_seq, tmp_path)
    (tmp_path / 'poses').mkdir()
    (tmp_path / 'poses' / '04.txt').write_text('1 0 0\n')
    with pytest.raises(DataError, match='expected 12 numbers'):
        KittiOdometry(tmp_path, '04')
    (seq_dir / 'times.txt').unlink()
    with pytest.raises(DataError, match='times.txt'):
        KittiOdometry(tmp_path, '04')
    with pytest.raises(DataError, match='no such KITTI sequence'):
        KittiOdometry(tmp_path, '07')
