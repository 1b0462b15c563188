"""msg_tools conversions: numpy -> msg -> CDR -> rosbag2 -> msg -> numpy, for rosbags and rclpy messages."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from i2p_rec_core.calib import CameraModel
from i2p_rec_core.errors import CalibrationError, I2PRecError
from i2p_rec_core.geometry import pose_from_position_quaternion
from msg_tools import (
    MessageError,
    RclpyTypes,
    RosbagsTypes,
    camera_image_to_numpy,
    camera_info_to_camera,
    camera_to_camera_info,
    candidates_covariance,
    candidates_to_pose_array,
    candidates_to_pose_with_covariance,
    candidates_to_scored,
    compressed_image_to_numpy,
    image_to_numpy,
    matrices_to_pose_array,
    matrix_to_pose,
    matrix_to_pose_stamped,
    matrix_to_transform_stamped,
    numpy_to_compressed_image,
    numpy_to_image,
    numpy_to_pointcloud2,
    pointcloud2_to_numpy,
    pose_array_to_matrices,
    pose_to_matrix,
    scored_candidates_to_numpy,
    stamp_to_ns,
    transform_to_matrix,
)
from msg_tools.bag import BagWriter, ReadStats, open_reader, read_messages
from msg_tools.candidates import CANDIDATE_FIELDS

RB = RosbagsTypes()
STAMP = 1_317_000_000_123_456_789
CAM = CameraModel(np.array([[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]]), 1241, 376, 0.5371)


def bag_roundtrip(tmp_path, msgs: list, storage: str = 'mcap') -> list:
    """Write (rosbags) messages to a bag, read them back (rosbags objects), in order."""
    out = tmp_path / f'rt_{storage}'
    with BagWriter(out, storage) as bag:
        for i, m in enumerate(msgs):
            bag.write(f'/t{i}', m, STAMP + i)
    reader = open_reader(out)
    try:
        got = {topic: RB.deserialize(raw, msgtype) for topic, msgtype, _, raw in read_messages(reader)}
    finally:
        reader.close()
    return [got[f'/t{i}'] for i in range(len(msgs))]


def rclpy_bag_roundtrip(tmp_path, msg) -> object:
    """An rclpy message serialised by rclpy, stored in a bag, read back as an rclpy message."""
    from rclpy.serialization import deserialize_message, serialize_message

    raw = serialize_message(msg)
    out = tmp_path / 'rclpy_rt'
    msgtype = RB.msgtype(msg)
    with BagWriter(out) as bag:
        bag.add_topic('/t', msgtype)
        bag.write_raw('/t', raw, STAMP)
    reader = open_reader(out)
    try:
        [(_, got_type, _, back)] = list(read_messages(reader))
    finally:
        reader.close()
    assert got_type == msgtype
    # The bag's CDR is readable by both families.
    RB.deserialize(back, msgtype)
    return deserialize_message(bytes(back), type(msg))


def images(rng):
    return {
        'rgb8': rng.integers(0, 256, (37, 53, 3), dtype=np.uint8),
        'bgr8': rng.integers(0, 256, (37, 53, 3), dtype=np.uint8),
        'mono8': rng.integers(0, 256, (37, 53), dtype=np.uint8),
        'mono16': rng.integers(0, 65536, (37, 53), dtype=np.uint16),
        '32FC1': rng.uniform(0, 80, (37, 53)).astype(np.float32),
    }


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_image_roundtrip_rosbags(tmp_path, storage):
    arrays = images(np.random.default_rng(0))
    msgs = [numpy_to_image(a, enc, STAMP, 'cam', RB) for enc, a in arrays.items()]
    for (enc, a), m in zip(arrays.items(), bag_roundtrip(tmp_path, msgs, storage)):
        assert m.encoding == enc and m.header.frame_id == 'cam' and stamp_to_ns(m) == STAMP
        back = image_to_numpy(m)
        assert back.dtype == a.dtype and np.array_equal(back, a)


def test_image_roundtrip_rclpy(tmp_path):
    types = RclpyTypes()
    for enc, a in images(np.random.default_rng(1)).items():
        msg = numpy_to_image(a, enc, STAMP, 'cam', types)
        assert type(msg).__module__.startswith('sensor_msgs.msg')
        assert np.array_equal(image_to_numpy(msg), a)
        back = rclpy_bag_roundtrip(tmp_path / enc, msg)
        assert stamp_to_ns(back) == STAMP and np.array_equal(image_to_numpy(back), a)


def test_image_colour_conversion_for_core():
    rgb = np.random.default_rng(2).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    bgr_msg = numpy_to_image(rgb[..., ::-1].copy(), 'bgr8', STAMP, 'cam', RB)
    assert np.array_equal(camera_image_to_numpy(bgr_msg), rgb)
    assert np.array_equal(image_to_numpy(bgr_msg, 'rgb8'), rgb)
    grey = rgb[..., 0].copy()
    assert np.array_equal(camera_image_to_numpy(numpy_to_image(grey, 'mono8', 0, 'c', RB)), grey)
    with pytest.raises(MessageError, match='expected a camera image'):
        camera_image_to_numpy(numpy_to_image(grey.astype(np.uint16), 'mono16', 0, 'c', RB))


def test_image_padding_and_big_endian():
    rng = np.random.default_rng(3)
    a = rng.integers(0, 65536, (4, 6), dtype=np.uint16)
    # A legal step with 4 padding bytes per row, big-endian pixels.
    rows = np.zeros((4, 16), np.uint8)
    rows[:, :12] = a.astype('>u2').view(np.uint8).reshape(4, 12)
    msg = numpy_to_image(a, 'mono16', STAMP, 'cam', RB)
    msg.step, msg.is_bigendian, msg.data = 16, 1, rows.reshape(-1)
    back = image_to_numpy(msg)
    assert back.dtype == np.uint16 and back.dtype.isnative and np.array_equal(back, a)


@pytest.mark.parametrize(('change', 'match'), [
    ({'encoding': 'yuv422'}, 'unsupported image encoding'),
    ({'encoding': 'rgba8'}, 'unsupported image encoding'),
    ({'step': 10}, 'step 10 is shorter than a row'),
    ({'data': np.zeros(10, np.uint8)}, 'data holds 10 bytes, expected'),
    ({'height': 5}, 'data holds 60 bytes, expected'),
    ({'width': 0}, 'no pixels'),
])
def test_image_errors(change, match):
    msg = numpy_to_image(np.zeros((4, 5, 3), np.uint8), 'rgb8', STAMP, 'cam', RB)
    for k, v in change.items():
        setattr(msg, k, v)
    with pytest.raises(MessageError, match=match):
        image_to_numpy(msg)
    assert issubclass(MessageError, I2PRecError)


def test_numpy_to_image_rejects_wrong_arrays():
    with pytest.raises(MessageError, match='rgb8 image must be uint8'):
        numpy_to_image(np.zeros((4, 5), np.uint8), 'rgb8', 0, 'c', RB)
    with pytest.raises(MessageError, match='mono16 image must be uint16'):
        numpy_to_image(np.zeros((4, 5), np.float32), 'mono16', 0, 'c', RB)
    with pytest.raises(MessageError, match='unsupported image encoding'):
        numpy_to_image(np.zeros((4, 5), np.uint8), '8UC1', 0, 'c', RB)


def check_camera(cam: CameraModel, ref: CameraModel) -> None:
    assert (cam.width, cam.height) == (ref.width, ref.height)
    assert np.allclose(cam.K, ref.K, rtol=0, atol=1e-12)
    assert cam.baseline == pytest.approx(ref.baseline, abs=1e-12)


@pytest.mark.parametrize('family', ['rosbags', 'rclpy'])
def test_camera_info_roundtrip(tmp_path, family):
    types = RB if family == 'rosbags' else RclpyTypes()
    left = camera_to_camera_info(CAM, STAMP, 'l', types)
    right = camera_to_camera_info(CAM, STAMP, 'r', types, right=True)
    check_camera(camera_info_to_camera(left, right), CAM)
    mono = camera_info_to_camera(left)
    assert mono.baseline == 0.0 and np.allclose(mono.K, CAM.K)
    if family == 'rosbags':
        left_b, right_b = bag_roundtrip(tmp_path, [left, right])
    else:
        left_b, right_b = rclpy_bag_roundtrip(tmp_path / 'l', left), rclpy_bag_roundtrip(tmp_path / 'r', right)
    # ROS convention: left Tx = 0, right Tx = -fx * B.
    assert np.asarray(left_b.p)[3] == 0 and np.asarray(right_b.p)[3] == pytest.approx(-CAM.fx * CAM.baseline)
    check_camera(camera_info_to_camera(left_b, right_b), CAM)


def test_camera_info_errors():
    left = camera_to_camera_info(CAM, STAMP, 'l', RB)
    right = camera_to_camera_info(CAM, STAMP, 'r', RB, right=True)
    with pytest.raises(CalibrationError, match='non-positive baseline'):
        camera_info_to_camera(right, left)
    small = camera_to_camera_info(CAM.with_size(600, 300), STAMP, 'r', RB, right=True)
    with pytest.raises(MessageError, match='left CameraInfo is 1241x376 but the right one is 600x300'):
        camera_info_to_camera(left, small)
    left.binning_x = 2
    with pytest.raises(MessageError, match='binning_x=2'):
        camera_info_to_camera(left)
    left.binning_x = 0
    left.roi.width, left.roi.height = 100, 100
    with pytest.raises(MessageError, match='region of interest'):
        camera_info_to_camera(left)
    with pytest.raises(CalibrationError, match='positive baseline'):
        camera_to_camera_info(CameraModel(CAM.K, 10, 10), 0, 'r', RB, right=True)


def test_pointcloud_roundtrip(tmp_path):
    rng = np.random.default_rng(4)
    pts4 = rng.normal(0, 20, (1000, 4)).astype(np.float32)
    pts3 = pts4[:, :3].copy()
    msgs = [numpy_to_pointcloud2(pts4, STAMP, 'velodyne', RB), numpy_to_pointcloud2(pts3, STAMP, 'velodyne', RB)]
    m4, m3 = bag_roundtrip(tmp_path, msgs)
    assert np.array_equal(pointcloud2_to_numpy(m4), pts4)
    assert np.array_equal(pointcloud2_to_numpy(m4, intensity=False), pts3)
    assert np.array_equal(pointcloud2_to_numpy(m3), pts3)
    with pytest.raises(MessageError, match='no intensity field'):
        pointcloud2_to_numpy(m3, intensity=True)
    msg = numpy_to_pointcloud2(pts4, STAMP, 'velodyne', RclpyTypes())
    assert np.array_equal(pointcloud2_to_numpy(rclpy_bag_roundtrip(tmp_path, msg)), pts4)


def foreign_cloud(points: np.ndarray, big: bool, row_pad: int, height: int):
    """A PointCloud2 laid out like other drivers do: intensity first, float64 xyz, padding, rows."""
    order = '>' if big else '<'
    dt = np.dtype({'names': ['intensity', 'ring', 'x', 'y', 'z'],
                   'formats': [order + 'f4', order + 'u2', order + 'f8', order + 'f8', order + 'f8'],
                   'offsets': [0, 4, 8, 16, 24], 'itemsize': 40})
    rec = np.zeros(len(points), dt)
    rec['x'], rec['y'], rec['z'], rec['intensity'] = points[:, 0], points[:, 1], points[:, 2], points[:, 3]
    width = len(points) // height
    rows = np.zeros((height, width * 40 + row_pad), np.uint8)
    rows[:, :width * 40] = rec.view(np.uint8).reshape(height, width * 40)
    F = RB.PointField
    fields = [F(name='intensity', offset=0, datatype=7, count=1), F(name='ring', offset=4, datatype=4, count=1),
              F(name='x', offset=8, datatype=8, count=1), F(name='y', offset=16, datatype=8, count=1),
              F(name='z', offset=24, datatype=8, count=1)]
    msg = numpy_to_pointcloud2(points[:1, :3], STAMP, 'lidar', RB)
    msg.fields, msg.height, msg.width, msg.point_step = fields, height, width, 40
    msg.row_step, msg.is_bigendian, msg.data, msg.is_dense = width * 40 + row_pad, big, rows.reshape(-1), False
    return msg


@pytest.mark.parametrize('big', [False, True])
def test_pointcloud_foreign_layout(tmp_path, big):
    rng = np.random.default_rng(5)
    pts = rng.normal(0, 10, (60, 4)).astype(np.float32)
    pts[7, 0] = np.nan
    pts[11, 2] = np.inf
    msg = foreign_cloud(pts.astype(np.float64), big, row_pad=8, height=3)
    [back] = bag_roundtrip(tmp_path, [msg])
    keep = np.all(np.isfinite(pts), axis=1)
    out = pointcloud2_to_numpy(back)
    assert out.dtype == np.float32 and out.shape == (58, 4)
    assert np.array_equal(out, pts[keep])


def test_pointcloud_errors():
    msg = numpy_to_pointcloud2(np.zeros((5, 3), np.float32), STAMP, 'l', RB)
    no_z = numpy_to_pointcloud2(np.zeros((5, 3), np.float32), STAMP, 'l', RB)
    no_z.fields = no_z.fields[:2]
    with pytest.raises(MessageError, match='no z field'):
        pointcloud2_to_numpy(no_z)
    msg.row_step = 10
    with pytest.raises(MessageError, match='row_step 10 is shorter'):
        pointcloud2_to_numpy(msg)
    msg.row_step, msg.data = 60, np.zeros(59, np.uint8)
    with pytest.raises(MessageError, match='data holds 59 bytes'):
        pointcloud2_to_numpy(msg)
    msg.point_step = 8
    with pytest.raises(MessageError, match="field 'z' at offset 8"):
        pointcloud2_to_numpy(msg)
    msg.point_step, msg.fields[0].datatype = 12, 99
    with pytest.raises(MessageError, match='unknown datatype 99'):
        pointcloud2_to_numpy(msg)
    with pytest.raises(MessageError, match=r'\[N, 3\] or \[N, 4\]'):
        numpy_to_pointcloud2(np.zeros((5, 2)), 0, 'l', RB)


def random_poses(rng, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return pose_from_position_quaternion(rng.uniform(-100, 100, (n, 3)), q)


@pytest.mark.parametrize('family', ['rosbags', 'rclpy'])
def test_pose_roundtrip(tmp_path, family):
    types = RB if family == 'rosbags' else RclpyTypes()
    T = random_poses(np.random.default_rng(6), 6)
    msgs = [matrix_to_pose(T[0], types), matrix_to_pose_stamped(T[1], STAMP, 'map', types),
            matrices_to_pose_array(T, STAMP, 'map', types),
            matrix_to_transform_stamped(T[2], STAMP, 'base_link', 'velodyne', types)]
    if family == 'rosbags':
        back = bag_roundtrip(tmp_path, msgs)
    else:
        back = [rclpy_bag_roundtrip(tmp_path / str(i), m) for i, m in enumerate(msgs)]
    assert np.allclose(pose_to_matrix(back[0]), T[0], atol=1e-12)
    assert np.allclose(pose_to_matrix(back[1]), T[1], atol=1e-12) and back[1].header.frame_id == 'map'
    assert np.allclose(pose_array_to_matrices(back[2]), T, atol=1e-12)
    assert back[3].child_frame_id == 'velodyne' and back[3].header.frame_id == 'base_link'
    assert np.allclose(transform_to_matrix(back[3]), T[2], atol=1e-12)
    # The batched conversion gives exactly the one-by-one values (and refuses what matrix_to_pose refuses).
    arr = matrices_to_pose_array(T, STAMP, 'map', types)
    for T_i, p in zip(T, arr.poses):
        one = matrix_to_pose(T_i, types)
        assert (p.position.x, p.position.y, p.position.z) == (one.position.x, one.position.y, one.position.z)
        assert [getattr(p.orientation, k) for k in 'xyzw'] == [getattr(one.orientation, k) for k in 'xyzw']
    assert matrices_to_pose_array(np.zeros((0, 4, 4)), STAMP, 'map', types).poses == []
    bad = T.copy()
    bad[1, 0, 3] = np.nan
    with pytest.raises(MessageError, match='finite'):
        matrices_to_pose_array(bad, STAMP, 'map', types)


@dataclass(frozen=True)
class Cand:
    pose: np.ndarray
    distance: float
    index: int = 0
    frame: int = 0
    check: float | None = None


def test_candidates_messages(tmp_path):
    rng = np.random.default_rng(7)
    T = random_poses(rng, 4)
    cands = [Cand(T[i], 0.1 * (i + 1), index=10 + i, frame=100 + i, check=None if i else 0.5) for i in range(4)]
    arr = candidates_to_pose_array(cands, STAMP, 'map', RB)
    scored = candidates_to_scored(cands, 0.25, STAMP, 'map', RB)
    best = candidates_to_pose_with_covariance(cands, STAMP, 'map', RB)
    arr_b, scored_b, best_b = bag_roundtrip(tmp_path, [arr, scored, best])
    assert np.allclose(pose_array_to_matrices(arr_b), T, atol=1e-12) and stamp_to_ns(arr_b) == STAMP
    # The stamped table: the pose, the scores and the map row of each candidate together, best first.
    table = scored_candidates_to_numpy(scored_b)
    assert stamp_to_ns(scored_b) == STAMP and scored_b.header.frame_id == 'map'
    assert list(table.dtype.names) == list(CANDIDATE_FIELDS)
    assert np.allclose(table['distance'], [0.1, 0.2, 0.3, 0.4])
    assert list(table['map_index']) == [10, 11, 12, 13] and list(table['frame']) == [100, 101, 102, 103]
    assert list(table['rank']) == [1, 2, 3, 4] and np.allclose(table['confidence'], 0.25)
    assert table['check'][0] == np.float32(0.5) and np.all(np.isnan(table['check'][1:]))
    xyzq = np.stack([table[k] for k in ('x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')], axis=1)
    assert np.allclose(pose_from_position_quaternion(xyzq[:, :3], xyzq[:, 3:]), T, atol=1e-9)
    assert scored_candidates_to_numpy(candidates_to_scored([], None, STAMP, 'map', RB)).shape == (0,)
    with pytest.raises(MessageError, match='not a scored_candidates table'):
        scored_candidates_to_numpy(numpy_to_pointcloud2(np.zeros((2, 3)), STAMP, 'map', RB))
    assert np.allclose(pose_to_matrix(best_b), T[0], atol=1e-12)
    cov = np.asarray(best_b.pose.covariance).reshape(6, 6)
    assert np.allclose(cov, candidates_covariance(T)) and np.allclose(cov, cov.T)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    rc = RclpyTypes()
    rtable = scored_candidates_to_numpy(candidates_to_scored(cands, None, STAMP, 'map', rc))
    assert np.allclose(rtable['distance'], [0.1, 0.2, 0.3, 0.4]) and np.all(np.isnan(rtable['confidence']))
    assert len(candidates_to_pose_array(cands, STAMP, 'map', rc).poses) == 4
    with pytest.raises(MessageError, match='no candidates'):
        candidates_to_pose_with_covariance([], STAMP, 'map', RB)


def test_covariance_spread():
    # Candidates 3 m apart along x, one turned 90 deg about z: variance grows in x and yaw only.
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, 0, 3], T[2, 0, 3] = 3.0, -3.0
    T[2, :3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    cov = candidates_covariance(T, min_sigma_position=0.5, min_sigma_rotation=0.1)
    assert cov[0, 0] == pytest.approx(0.25 + 6.0)
    assert cov[1, 1] == pytest.approx(0.25) and cov[2, 2] == pytest.approx(0.25)
    assert cov[5, 5] == pytest.approx(0.01 + (np.pi / 2) ** 2 / 3)
    assert cov[3, 3] == pytest.approx(0.01) and cov[4, 4] == pytest.approx(0.01)
    lone = candidates_covariance(T[:1])
    assert np.allclose(np.diag(lone), [1, 1, 1, 0.01, 0.01, 0.01])


def test_bag_writer_refuses_existing_and_leaves_nothing_on_error(tmp_path):
    from msg_tools import BagError

    (tmp_path / 'exists').mkdir()
    with pytest.raises(BagError, match='output exists already'):
        BagWriter(tmp_path / 'exists')
    msg = numpy_to_image(np.zeros((2, 2), np.uint8), 'mono8', STAMP, 'c', RB)
    with pytest.raises(RuntimeError, match='boom'), BagWriter(tmp_path / 'b') as bag:
        bag.write('/i', msg, STAMP)
        raise RuntimeError('boom')
    assert list(tmp_path.iterdir()) == [tmp_path / 'exists']
    stats = ReadStats()
    with BagWriter(tmp_path / 'ok', keep_partial=True) as bag:
        bag.write('/i', msg, STAMP)
    reader = open_reader(tmp_path / 'ok')
    assert len(list(read_messages(reader, stats=stats))) == 1 and stats.truncated == ''
    reader.close()


@pytest.mark.parametrize('types', [RB, RclpyTypes()], ids=['rosbags', 'rclpy'])
def test_compressed_images_decode_like_raw_ones(types, tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    png = numpy_to_compressed_image(rgb, STAMP, 'cam', types, fmt='png')
    assert png.format == 'rgb8; png compressed bgr8'
    assert np.array_equal(camera_image_to_numpy(png), rgb)  # PNG is lossless: the same pixels, in RGB
    grey = rgb[..., 1].copy()
    assert np.array_equal(compressed_image_to_numpy(numpy_to_compressed_image(grey, STAMP, 'cam', types, 'png')),
                          grey)
    smooth = np.repeat(np.linspace(0, 255, 64, dtype=np.uint8)[None, :, None], 32, 0).repeat(3, 2)
    jpeg = numpy_to_compressed_image(smooth, STAMP, 'cam', types)
    assert np.abs(camera_image_to_numpy(jpeg).astype(int) - smooth).max() <= 8
    if types is RB:
        (back,) = bag_roundtrip(tmp_path, [png])
        assert np.array_equal(camera_image_to_numpy(back), rgb)
    bad = types.cls('CompressedImage')(header=png.header, format='jpeg', data=types.array(b'not an image', np.uint8))
    with pytest.raises(MessageError, match='cannot decode the compressed image'):
        camera_image_to_numpy(bad)
    depth = types.cls('CompressedImage')(header=png.header, format='16UC1; compressedDepth png',
                                         data=png.data)
    with pytest.raises(MessageError, match='compressed depth image'):
        camera_image_to_numpy(depth)
