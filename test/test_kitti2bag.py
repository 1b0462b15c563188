"""kitti2bag: the shared KITTI sample -> rosbag2 -> read back equals the files; raw drives; atomic output."""

from __future__ import annotations

import json
from datetime import UTC, datetime

import cv2
import numpy as np
import pytest

from i2p_rec_core.datasets.kitti import OPTICAL_TO_FLU
from i2p_rec_core.jobs.cli import main as cli_main
from msg_tools import (
    RosbagsTypes,
    camera_info_to_camera,
    image_to_numpy,
    pointcloud2_to_numpy,
    pose_to_matrix,
    stamp_to_ns,
    transform_to_matrix,
)
from msg_tools import topics as T
from msg_tools.bag import custom_data, open_reader, read_messages
from msg_tools.kitti2bag import convert_odometry
from msg_tools.kitti_raw import read_raw_timestamps

RB = RosbagsTypes()


def read_bag(path) -> tuple[dict[str, list], dict]:
    """topic -> [(receive ns, rosbags message)], and the custom_data."""
    reader = open_reader(path)
    try:
        out: dict[str, list] = {}
        for topic, msgtype, stamp, raw in read_messages(reader):
            out.setdefault(topic, []).append((stamp, RB.deserialize(raw, msgtype)))
        custom = custom_data(reader)
    finally:
        reader.close()
    return out, custom


def calib_txt(kitti_dir) -> dict[str, np.ndarray]:
    rows = {}
    for line in (kitti_dir / 'sequences/04/calib.txt').read_text().splitlines():
        if line.strip():
            k, _, v = line.partition(':')
            rows[k] = np.array(v.split(), dtype=np.float64).reshape(3, 4)
    return rows


@pytest.fixture(scope='module')
def sample_bag(kitti_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp('k2b') / 'kitti04'
    assert cli_main(['kitti2bag', '--kitti-root', str(kitti_dir), '--sequence', '04', '--out', str(out),
                     '--no-progress']) == 0
    return out


def test_sample_bag_equals_the_files(kitti_dir, sample_bag):
    msgs, _ = read_bag(sample_bag)
    seq = kitti_dir / 'sequences/04'
    times = np.loadtxt(seq / 'times.txt')
    stamps = [T.ODOMETRY_EPOCH_NS + round(t * 1e9) for t in times]
    n = len(times)
    expected = {T.LEFT_IMAGE_TOPIC, T.LEFT_INFO_TOPIC, T.RIGHT_IMAGE_TOPIC, T.RIGHT_INFO_TOPIC, T.VELODYNE_TOPIC,
                T.GROUND_TRUTH_TOPIC, T.ODOM_TOPIC}
    assert set(msgs) == expected | {T.TF_STATIC_TOPIC}
    assert all(len(msgs[t]) == n for t in expected) and len(msgs[T.TF_STATIC_TOPIC]) == 1
    for i in range(n):
        for topic, folder, frame in ((T.LEFT_IMAGE_TOPIC, 'image_2', T.LEFT_FRAME),
                                     (T.RIGHT_IMAGE_TOPIC, 'image_3', T.RIGHT_FRAME)):
            recv, img = msgs[topic][i]
            assert recv == stamps[i] and stamp_to_ns(img) == stamps[i] and img.header.frame_id == frame
            png = cv2.cvtColor(cv2.imread(str(seq / folder / f'{i:06d}.png')), cv2.COLOR_BGR2RGB)
            assert img.encoding == 'rgb8' and np.array_equal(image_to_numpy(img), png)
        recv, cloud = msgs[T.VELODYNE_TOPIC][i]
        scan = np.fromfile(seq / 'velodyne' / f'{i:06d}.bin', dtype='<f4').reshape(-1, 4)
        assert recv == stamps[i] and cloud.header.frame_id == T.VELODYNE_FRAME
        assert np.array_equal(pointcloud2_to_numpy(cloud, intensity=True), scan)

    # CameraInfo reproduces calib.txt: K of P2/P3, baseline of the cam2/cam3 pair.
    P = calib_txt(kitti_dir)
    t2 = np.linalg.solve(P['P2'][:, :3], P['P2'][:, 3])
    t3 = np.linalg.solve(P['P3'][:, :3], P['P3'][:, 3])
    _, left = msgs[T.LEFT_INFO_TOPIC][0]
    _, right = msgs[T.RIGHT_INFO_TOPIC][0]
    cam = camera_info_to_camera(left, right)
    assert np.array_equal(np.asarray(left.p).reshape(3, 4)[:, :3], P['P2'][:, :3])
    assert np.array_equal(np.asarray(right.p).reshape(3, 4)[:, :3], P['P3'][:, :3])
    assert cam.baseline == pytest.approx(t2[0] - t3[0], abs=1e-12) and cam.baseline == pytest.approx(0.54, abs=0.01)
    assert (left.width, left.height) == (1226, 370) and left.header.frame_id == T.LEFT_FRAME

    # /tf_static: camera and Velodyne where calib.txt puts them relative to cam0 (base_link = cam0, FLU).
    _, tf = msgs[T.TF_STATIC_TOPIC][0]
    tfs = {t.child_frame_id: t for t in tf.transforms}
    assert {t.header.frame_id for t in tf.transforms} == {T.BASE_FRAME}
    assert np.allclose(transform_to_matrix(tfs[T.LEFT_FRAME])[:3, 3], OPTICAL_TO_FLU[:3, :3] @ -t2, atol=1e-9)
    assert np.allclose(transform_to_matrix(tfs[T.RIGHT_FRAME])[:3, 3], OPTICAL_TO_FLU[:3, :3] @ -t3, atol=1e-9)
    Tr = np.vstack([P['Tr'], [0, 0, 0, 1]])
    assert np.allclose(transform_to_matrix(tfs[T.VELODYNE_FRAME]), OPTICAL_TO_FLU @ Tr, atol=1e-6)

    # Ground truth in map (REP-103: first cam0 turned forward-left-up) equals poses/04.txt.
    rows = np.loadtxt(kitti_dir / 'poses/04.txt').reshape(-1, 3, 4)
    for i in range(n):
        recv, pose = msgs[T.GROUND_TRUTH_TOPIC][i]
        kitti = np.vstack([rows[i], [0, 0, 0, 1]])
        assert recv == stamps[i] and pose.header.frame_id == T.MAP_FRAME
        assert np.allclose(pose_to_matrix(pose), OPTICAL_TO_FLU @ kitti @ OPTICAL_TO_FLU.T, atol=1e-6)

    # /odom: base_link in odom, the ground truth from frame 0 on with the default noise per step (1.38 m steps:
    # 2 % of their length and 2 cm per axis, 0.1 deg per axis), so each step is near the truth's, never equal.
    gt = np.stack([pose_to_matrix(p) for _, p in msgs[T.GROUND_TRUTH_TOPIC]])
    odo = []
    for i in range(n):
        recv, od = msgs[T.ODOM_TOPIC][i]
        assert recv == stamps[i] and od.header.frame_id == T.ODOM_FRAME and od.child_frame_id == T.BASE_FRAME
        odo.append(pose_to_matrix(od.pose.pose))
    odo = np.stack(odo)
    assert np.allclose(odo[0], np.eye(4), atol=1e-9)
    step_gt = np.linalg.inv(gt[:-1]) @ gt[1:]
    step_odo = np.linalg.inv(odo[:-1]) @ odo[1:]
    err = np.linalg.norm(step_odo[:, :3, 3] - step_gt[:, :3, 3], axis=1)
    assert 0.01 < np.median(err) < 0.1, np.median(err)


def test_frame_range_sqlite_and_refusals(kitti_dir, tmp_path, sample_bag):
    out = tmp_path / 'sub'
    res = convert_odometry(kitti_dir, '04', out, frames='10:20:5', storage='sqlite3', progress=False)
    assert res.frames == 2 and res.messages == 1 + 2 * 7 and (out / 'metadata.yaml').is_file()  # 7 topics a frame
    assert list(out.glob('*.db3'))
    msgs, custom = read_bag(out)
    times = np.loadtxt(kitti_dir / 'sequences/04/times.txt')
    assert [s for s, _ in msgs[T.LEFT_IMAGE_TOPIC]] == [T.ODOMETRY_EPOCH_NS + round(times[i] * 1e9) for i in (10, 15)]
    assert json.loads(custom['i2p_rec.frames']) == [10, 15] and custom['i2p_rec.source'] == 'kitti_odometry:04'
    # Existing output: refused with a clear error, nothing touched.
    assert cli_main(['kitti2bag', '--kitti-root', str(kitti_dir), '--out', str(sample_bag), '--frames', '0:2']) == 2
    assert cli_main(['kitti2bag', '--kitti-root', str(kitti_dir), '--out', str(tmp_path / 'x'),
                     '--frames', '99:']) == 2
    assert not (tmp_path / 'x').exists()


def test_interrupted_conversion_leaves_nothing(kitti_dir, tmp_path, monkeypatch):
    import msg_tools.kitti2bag as k2b

    calls = []

    def flaky(path):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return np.fromfile(path, dtype='<f4').reshape(-1, 4)

    monkeypatch.setattr(k2b, 'read_velodyne', flaky)
    with pytest.raises(KeyboardInterrupt):
        convert_odometry(kitti_dir, '04', tmp_path / 'bag', frames='0:5', progress=False)
    assert list(tmp_path.iterdir()) == []


def make_raw_drive(kitti_dir, root, n: int = 4, first: int = 0, name: str = '0001'):
    """A KITTI-raw-layout drive from the sample's frames ``first`` ... ``first + n - 1`` (symlinked files, calib
    from calib.txt), its OXTS 1 m east per sample frame from longitude 8.4 at the sample's frame 0."""
    date = root / '2011_09_26'
    drive = date / f'2011_09_26_drive_{name}_sync'
    P = calib_txt(kitti_dir)
    def fmt(values):
        return ' '.join(repr(float(v)) for v in values)

    date.mkdir(parents=True, exist_ok=True)
    (date / 'calib_cam_to_cam.txt').write_text(
        'calib_time: 09-Jan-2012 13:57:47\n'
        f'S_rect_02: 1226 370\nR_rect_00: {fmt(np.eye(3).ravel())}\n'
        f'P_rect_02: {fmt(P["P2"].ravel())}\nP_rect_03: {fmt(P["P3"].ravel())}\n')
    (date / 'calib_velo_to_cam.txt').write_text(
        f'R: {fmt(P["Tr"][:, :3].ravel())}\nT: {fmt(P["Tr"][:, 3])}\n')
    (date / 'calib_imu_to_velo.txt').write_text(f'R: {fmt(np.eye(3).ravel())}\nT: 0 0 0\n')
    seq = kitti_dir / 'sequences/04'
    stamps = [f'2011-09-26 13:02:{25 + i // 10:02d}.{(i % 10) * 103_456_789 + 5:09d}' for i in range(n)]
    lat, er = 49.0, 6378137.0
    dlon = np.rad2deg(1.0 / (np.cos(np.deg2rad(lat)) * er))  # 1 m east per frame
    for sub, src, ext in (('image_02', 'image_2', '.png'), ('image_03', 'image_3', '.png'),
                          ('velodyne_points', 'velodyne', '.bin'), ('oxts', None, '.txt')):
        (drive / sub / 'data').mkdir(parents=True)
        (drive / sub / 'timestamps.txt').write_text('\n'.join(stamps) + '\n')
        for i in range(n):
            dst = drive / sub / 'data' / f'{i:010d}{ext}'
            if src is None:
                lon = repr(float(8.4 + (first + i) * dlon))
                dst.write_text(' '.join(['49.0', lon, '110.0', '0', '0', '0'] + ['0'] * 24))
            else:
                dst.symlink_to(seq / src / f'{first + i:06d}{ext}')
    return drive, stamps


def test_raw_drive(kitti_dir, tmp_path):
    drive, stamps = make_raw_drive(kitti_dir, tmp_path / 'raw')
    ns = read_raw_timestamps(drive / 'image_02' / 'timestamps.txt')
    day, frac = stamps[1].split('.')
    want = int(datetime.strptime(day, '%Y-%m-%d %H:%M:%S').replace(tzinfo=UTC).timestamp()) * 10**9 + int(frac)
    assert ns[1] == want
    out = tmp_path / 'rawbag'
    assert cli_main(['kitti2bag', '--raw-drive', str(drive), '--out', str(out), '--no-progress']) == 0
    msgs, _ = read_bag(out)
    assert [s for s, _ in msgs[T.LEFT_IMAGE_TOPIC]] == list(ns)
    assert [s for s, _ in msgs[T.VELODYNE_TOPIC]] == list(ns)
    png = cv2.cvtColor(cv2.imread(str(kitti_dir / 'sequences/04/image_3/000002.png')), cv2.COLOR_BGR2RGB)
    assert np.array_equal(image_to_numpy(msgs[T.RIGHT_IMAGE_TOPIC][2][1]), png)
    cam = camera_info_to_camera(msgs[T.LEFT_INFO_TOPIC][0][1], msgs[T.RIGHT_INFO_TOPIC][0][1])
    assert cam.baseline == pytest.approx(0.54, abs=0.01) and cam.size == (1226, 370)
    # Driving 1 m east per frame with yaw 0 (IMU x forward = east): base_link moves ~1 m forward per frame.
    xyz = np.array([pose_to_matrix(m)[:3, 3] for _, m in msgs[T.GROUND_TRUTH_TOPIC]])
    assert np.allclose(xyz[0], 0, atol=1e-9)
    assert np.allclose(xyz[:, 0], np.arange(4), atol=0.05) and np.all(np.abs(xyz[:, 1:]) < 0.05)


def test_raw_drives_of_one_place_share_a_frame(kitti_dir, tmp_path, capsys):
    """kitti2bag --raw-drive --common-latitude: two raw drives of one road (the sample's frames 0-19 and 8-19, their
    OXTS 1 m east a frame) record frames that put the second's ground truth onto the first's, and a map of the
    first's bag answers the second's across drives. Refused: a latitude the drive is far from, an odometry root."""
    from i2p_rec_core.jobs.evaluate import cross_drive_transform
    from msg_tools.replay import read_bag_common_frame

    bags = {}
    for name, first, n in (('0001', 0, 20), ('0002', 8, 12)):
        drive, _ = make_raw_drive(kitti_dir, tmp_path / 'raw', n=n, first=first, name=name)
        bags[name] = tmp_path / f'bag{name}'
        assert cli_main(['kitti2bag', '--raw-drive', str(drive), '--common-latitude', '49.0', '--out',
                         str(bags[name]), '--no-progress']) == 0
    frames = {k: read_bag_common_frame(b) for k, b in bags.items()}
    assert frames['0001'].name == frames['0002'].name == 'KITTI raw OXTS, Mercator scaled at 49.000000 deg'
    into_first = cross_drive_transform(frames['0001'], frames['0002'], 'a', 'b')
    poses = {k: np.stack([pose_to_matrix(m) for _, m in read_bag(b)[0][T.GROUND_TRUTH_TOPIC]]) for k, b in bags.items()}
    assert np.allclose(poses['0002'][:, 0, 3], np.arange(12), atol=0.05)  # posed from its own first frame
    assert np.allclose((into_first @ poses['0002'])[:, :3, 3], poses['0001'][8:, :3, 3], atol=1e-6)
    out = tmp_path / 'r.json'
    assert cli_main(['replay', '--bag', str(bags['0002']), '--map', str(tmp_path / 'map'), '--build-map-from-bag',
                     str(bags['0001']), '--protocol', 'cross-drive', '--out', str(tmp_path / 'res'), '--json',
                     str(out), '--no-progress']) == 0
    m = json.loads(out.read_text())['metrics']
    assert m['queries'] == 12 and m['recall@1'] > 0.9 and m['top1_error_m']['median'] < 1.0
    drive, _ = make_raw_drive(kitti_dir, tmp_path / 'far', n=2, name='0003')
    capsys.readouterr()
    assert cli_main(['kitti2bag', '--raw-drive', str(drive), '--common-latitude', '48.5', '--out',
                     str(tmp_path / 'x'), '--no-progress']) == 2
    assert 'more than 0.1 deg from the common latitude 48.5' in capsys.readouterr().err
    assert cli_main(['kitti2bag', '--kitti-root', str(kitti_dir), '--common-latitude', '49', '--out',
                     str(tmp_path / 'y'), '--no-progress']) == 2
    assert not (tmp_path / 'x').exists() and not (tmp_path / 'y').exists()
