"""replay: the shared sample's bag through the Localizer equals `i2p-rec localize`; map from the bag; bad bags."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from i2p_rec_core.datasets.kitti import KittiOdometry
from i2p_rec_core.jobs.cli import main as cli_main
from i2p_rec_core.localizer import Localizer, Query
from i2p_rec_core.map import MapDatabase
from i2p_rec_core.retrieval.search import fit_pca
from i2p_rec_core.retrieval.sequence import SequenceConfig
from msg_tools import RosbagsTypes, pose_array_to_matrices, pose_to_matrix, scored_candidates_to_numpy, stamp_to_ns
from msg_tools import topics as T
from msg_tools.bag import BagWriter, open_reader, read_messages
from msg_tools.handoff import HandOff
from msg_tools.poses import static_transform

RB = RosbagsTypes()
FRAMES = '0:51:5'  # 11 query frames keep SGBM time small


def read_bag(path) -> dict[str, list]:
    reader = open_reader(path)
    try:
        types = {c.topic: c.msgtype for c in reader.connections}
        out: dict[str, list] = {t: [] for t in types}
        for topic, msgtype, stamp, raw in read_messages(reader):
            out[topic].append((stamp, RB.deserialize(raw, msgtype)))
    finally:
        reader.close()
    return out, types


@pytest.fixture(scope='module')
def sample(kitti_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp('replay')
    bag, kitti_map = root / 'kitti04', root / 'map_kitti'
    assert cli_main(['kitti2bag', '--kitti-root', str(kitti_dir), '--frames', FRAMES, '--out', str(bag),
                     '--no-progress']) == 0
    assert cli_main(['build-map', '--kitti-root', str(kitti_dir), '--frames', FRAMES, '--descriptor',
                     'training-free', '--out', str(kitti_map)]) == 0
    return root, bag, kitti_map


def test_replay_equals_localize(kitti_dir, sample):
    root, bag, kitti_map = sample
    out, js = root / 'results', root / 'results.json'
    # sgbm named: replay's own default is the node's (sgbm-fast), localize's is sgbm.
    assert cli_main(['replay', '--bag', str(bag), '--map', str(kitti_map), '--out', str(out), '--json', str(js),
                     '--top-k', '5', '--no-progress', '--depth-backend', 'sgbm']) == 0
    report = json.loads(js.read_text())
    seq = KittiOdometry(kitti_dir, '04')
    frames = seq.select(FRAMES)
    assert report['frames_localized'] == len(frames) and report['skipped'] == {}
    assert [f['frame'] for f in report['frames']] == [f.index for f in frames]

    # Same candidates as the Localizer on the PNG pair with the KITTI calibration, every frame ...
    loc = Localizer.from_paths(kitti_map, top_k=5)
    for rec, f in zip(report['frames'], frames):
        result = loc.localize(Query.stereo(*seq.read_pair(f), seq.calib.camera))
        want = result.candidates
        assert rec['confidence'] == pytest.approx(result.confidence, abs=1e-6) and rec['best_pose']
        got = rec['candidates']
        assert [c['index'] for c in got] == [c.index for c in want]
        assert [c['frame'] for c in got] == [c.frame for c in want]
        assert np.allclose([c['distance'] for c in got], [c.distance for c in want], rtol=0, atol=1e-5)
    # ... and as `i2p-rec localize` itself on a few of them.
    for i in (0, 5, 10):
        lj = root / f'localize_{i}.json'
        assert cli_main(['localize', '--map', str(kitti_map), '--kitti-root', str(kitti_dir), '--frame',
                         str(frames[i].index), '--top-k', '5', '--json', str(lj)]) == 0
        ref_json = json.loads(lj.read_text())
        ref = ref_json['candidates']
        assert ref_json['confidence'] == pytest.approx(report['frames'][i]['confidence'], abs=1e-6)
        got = report['frames'][i]['candidates']
        assert [c['index'] for c in got] == [c['index'] for c in ref]
        assert np.allclose([c['position'] for c in got], [c['position'] for c in ref], atol=1e-12)

    # The results bag: exactly the node's topics and types, one message each per frame, image stamps.
    msgs, types = read_bag(out)
    assert types == {T.CANDIDATES_TOPIC: 'geometry_msgs/msg/PoseArray',
                     T.SCORED_TOPIC: 'sensor_msgs/msg/PointCloud2',
                     T.BEST_POSE_TOPIC: 'geometry_msgs/msg/PoseWithCovarianceStamped',
                     T.INITIALPOSE_TOPIC: 'geometry_msgs/msg/PoseWithCovarianceStamped'}
    stamps = [T.ODOMETRY_EPOCH_NS + round(f.time * 1e9) for f in frames]
    db = MapDatabase.load(kitti_map)
    for i, rec in enumerate(report['frames']):
        (r1, arr), (r2, scored), (r3, best) = (msgs[t][i] for t in (T.CANDIDATES_TOPIC, T.SCORED_TOPIC,
                                                                    T.BEST_POSE_TOPIC))
        assert r1 == r2 == r3 == stamps[i] and stamp_to_ns(arr) == stamp_to_ns(scored) == stamp_to_ns(best) == stamps[i]
        assert arr.header.frame_id == best.header.frame_id == T.MAP_FRAME
        idx = [c['index'] for c in rec['candidates']]
        assert np.allclose(pose_array_to_matrices(arr), db.poses[idx], atol=1e-9)
        table = scored_candidates_to_numpy(scored)
        assert np.allclose(table['distance'], [c['distance'] for c in rec['candidates']], atol=1e-6)
        assert list(table['map_index']) == idx and np.allclose(table['confidence'], rec['confidence'], atol=1e-6)
        assert np.allclose(pose_to_matrix(best), db.poses[idx[0]], atol=1e-9)
    # Ground truth was in the bag: metrics against the map.
    m = report['metrics']
    assert m['queries'] == len(frames) and 0.0 <= m['recall@1'] <= 1.0 and 'recall@1%' in m
    assert m['recall@1'] >= m['random_recall@1']
    # the ground-truth headings reach the report: the sample drives one way, so every query is in 0-30 degrees
    assert m['recall@1_by_heading']['0-30']['queries'] == m['queries'] - m['queries_without_positive']
    assert set(m['confidence']) == {'auc', 'average_precision', 'recall_at_precision'}

    # The default hand-off (once): /initialpose exactly where the node's HandOff puts it, one message.
    hand = HandOff()
    expect = [hand.offer(f['stamp_ns'] * 1e-9, np.array(f['candidates'][0]['position']), f['confidence'])
              for f in report['frames']]
    assert sum(expect) == 1 and [f['initialpose'] for f in report['frames']] == expect
    assert [r for r, _ in msgs[T.INITIALPOSE_TOPIC]] == [st for st, ok in zip(stamps, expect) if ok]

    # --min-confidence with policy always and runs of 1: /initialpose for exactly the answers at least that
    # confident; best_pose and the candidates for every frame.
    conf = sorted(f['confidence'] for f in report['frames'])
    gate = (conf[5] + conf[6]) / 2  # between two measured values: 5 frames pass
    out2, js2 = root / 'results_gated', root / 'results_gated.json'
    assert cli_main(['replay', '--bag', str(bag), '--map', str(kitti_map), '--out', str(out2), '--json', str(js2),
                     '--top-k', '5', '--no-progress', '--depth-backend', 'sgbm', '--min-confidence', str(gate),
                     '--initialpose-policy', 'always', '--consistency-frames', '1']) == 0
    gated = json.loads(js2.read_text())['frames']
    passed = [f['confidence'] >= gate for f in report['frames']]
    assert sum(passed) == 5 and [f['initialpose'] for f in gated] == passed and all(f['best_pose'] for f in gated)
    msgs2, _ = read_bag(out2)
    assert len(msgs2[T.CANDIDATES_TOPIC]) == len(msgs2[T.BEST_POSE_TOPIC]) == len(frames)
    assert [r for r, _ in msgs2[T.INITIALPOSE_TOPIC]] == [st for st, ok in zip(stamps, passed) if ok]
    assert cli_main(['replay', '--bag', str(bag), '--map', str(kitti_map), '--out', str(root / 'bad'),
                     '--min-confidence', '1.5', '--no-progress']) == 2


def test_replay_with_sequence_matching_equals_the_localizer(kitti_dir, sample):
    root, bag, kitti_map = sample
    out, js = root / 'results_seq', root / 'results_seq.json'
    assert cli_main(['replay', '--bag', str(bag), '--map', str(kitti_map), '--out', str(out), '--json', str(js),
                     '--top-k', '5', '--no-progress', '--depth-backend', 'sgbm', '--sequence-length', '5']) == 0
    report = json.loads(js.read_text())
    seq = KittiOdometry(kitti_dir, '04')
    # The same stream, in order, with the bag's image stamps (the sample's frames are 0.5 s apart here).
    loc = Localizer.from_paths(kitti_map, top_k=5, sequence=SequenceConfig(length=5))
    for rec, f in zip(report['frames'], seq.select(FRAMES), strict=True):
        want = loc.localize(Query.stereo(*seq.read_pair(f), seq.calib.camera), stamp=rec['stamp_ns'] * 1e-9)
        assert [c['index'] for c in rec['candidates']] == [c.index for c in want.candidates]
        assert np.allclose([c['distance'] for c in rec['candidates']], [c.distance for c in want.candidates],
                           atol=1e-5)
    assert report['metrics']['recall@1'] == 1.0
    assert cli_main(['replay', '--bag', str(bag), '--map', str(kitti_map), '--out', str(root / 'bad_seq'),
                     '--sequence-length', '0', '--no-progress']) == 2


def test_map_from_bag_equals_map_from_kitti(sample):
    root, bag, kitti_map = sample
    bag_map = root / 'map_bag'
    out = root / 'results_bagmap'
    assert cli_main(['replay', '--bag', str(bag), '--map', str(bag_map), '--build-map-from-bag', '--model',
                     'training-free', '--out', str(out), '--top-k', '3', '--no-progress']) == 0
    a, b = MapDatabase.load(kitti_map), MapDatabase.load(bag_map)
    assert np.array_equal(a.frame_ids, b.frame_ids) and len(a) == 22  # 11 scans x 2 views
    assert np.allclose(a.poses, b.poses, atol=1e-6)
    # The Velodyne -> camera transform went through /tf_static quaternions: the BEVs match to the cell.
    assert np.allclose(a.descriptors, b.descriptors, atol=1e-3)
    assert b.schema['source']['dataset'] == 'rosbag2'
    # Building again onto the existing map is refused before any work.
    assert cli_main(['replay', '--bag', str(bag), '--map', str(bag_map), '--build-map-from-bag', '--out',
                     str(root / 'x'), '--no-progress']) == 2
    assert not (root / 'x').exists()


def rewrite_bag(src, dst, keep=lambda topic: True, shift=None):
    """Copy a bag's messages, dropping topics and shifting right-image header stamps (ns)."""
    reader = open_reader(src)
    try:
        with BagWriter(dst) as bag:
            for topic, msgtype, recv, raw in read_messages(reader):
                if not keep(topic):
                    continue
                msg = RB.deserialize(raw, msgtype)
                if shift and topic == T.RIGHT_IMAGE_TOPIC:
                    ns = stamp_to_ns(msg) + shift
                    msg.header.stamp = RB.Time(sec=ns // 10**9, nanosec=ns % 10**9)
                bag.write(topic, msg, recv)
    finally:
        reader.close()


def test_bad_bags(sample, capsys):
    root, bag, kitti_map = sample
    # Missing topic: one clear error before anything is written.
    nocam = root / 'no_right'
    rewrite_bag(bag, nocam, keep=lambda t: t != T.RIGHT_INFO_TOPIC)
    assert cli_main(['replay', '--bag', str(nocam), '--map', str(kitti_map), '--out', str(root / 'o1'),
                     '--no-progress']) == 2
    assert 'missing topic(s) /kitti/camera_right/camera_info (right CameraInfo)' in capsys.readouterr().err
    assert not (root / 'o1').exists()

    # Unsynchronisable stereo (right stamps 0.3 s late): every pair skipped and counted, a valid empty bag.
    skewed = root / 'skewed'
    rewrite_bag(bag, skewed, shift=300_000_000)
    js = root / 'skewed.json'
    assert cli_main(['replay', '--bag', str(skewed), '--map', str(kitti_map), '--out', str(root / 'o2'),
                     '--json', str(js), '--no-progress']) == 0
    rep = json.loads(js.read_text())
    assert rep['frames_localized'] == 0 and rep['metrics'] is None
    [(reason, n)] = rep['skipped'].items()
    assert reason.startswith('unpaired stereo images') and 'sync_slop is 10.0 ms' in reason and n == 22
    msgs, _ = read_bag(root / 'o2')
    assert all(not v for v in msgs.values())

    # Truncated bag: read up to the cut, reported; the results bag is valid and holds those frames.
    cut = root / 'cut'
    shutil.copytree(bag, cut)
    [mcap] = cut.glob('*.mcap')
    data = mcap.read_bytes()
    mcap.write_bytes(data[:len(data) // 2])
    js = root / 'cut.json'
    assert cli_main(['replay', '--bag', str(cut), '--map', str(kitti_map), '--out', str(root / 'o3'),
                     '--json', str(js), '--no-progress']) == 0
    rep = json.loads(js.read_text())
    assert 'cut off' in rep['truncated'] and 3 <= rep['frames_localized'] < 11
    msgs, _ = read_bag(root / 'o3')
    assert len(msgs[T.CANDIDATES_TOPIC]) == rep['frames_localized']


def test_static_transform_chain():
    types = RB
    from msg_tools import matrix_to_transform_stamped

    a = np.eye(4)
    a[:3, 3] = [1, 2, 3]
    b = np.eye(4)
    b[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    tf = types.TFMessage(transforms=[matrix_to_transform_stamped(a, 0, 'base_link', 'cam', types),
                                     matrix_to_transform_stamped(b, 0, 'base_link', 'velo', types)])
    assert np.allclose(static_transform([tf], 'cam', 'velo'), np.linalg.inv(a) @ b)
    with pytest.raises(Exception, match='does not connect'):
        static_transform([tf], 'cam', 'lidar')


def test_build_map_from_several_bags(sample, tmp_path):
    """build-map --bag B --bag B2: one map of two bags (here the same drive twice, as two recordings in one map
    frame), each row keeping its bag; the one-bag map equals replay --build-map-from-bag's."""
    root, bag, kitti_map = sample
    one, two = tmp_path / 'one', tmp_path / 'two'
    assert cli_main(['build-map', '--bag', str(bag), '--descriptor', 'training-free', '--out', str(one)]) == 0
    assert cli_main(['build-map', '--bag', str(bag), '--bag', str(bag), '--descriptor', 'training-free',
                     '--out', str(two)]) == 0
    a, m, k = MapDatabase.load(one), MapDatabase.load(two), MapDatabase.load(kitti_map)
    assert np.allclose(a.descriptors, k.descriptors, atol=1e-3) and np.allclose(a.poses, k.poses, atol=1e-6)
    assert len(m) == 2 * len(a) and m.sources.tolist() == [0] * len(a) + [1] * len(a)
    assert np.array_equal(m.descriptors, np.concatenate([a.descriptors, a.descriptors]))
    assert [s['dataset'] for s in m.schema['sources']] == ['rosbag2', 'rosbag2']
    assert sorted(p.name for p in tmp_path.iterdir()) == ['one', 'two']  # no partial maps left behind
    assert cli_main(['build-map', '--bag', str(bag), '--kitti-root', str(root), '--out', str(tmp_path / 'x')]) == 2
    # Whitened once, after the merge: --pca-dim N fits one PCA on the two bags' rows (partly whitened: --whiten-power)
    white = tmp_path / 'white'
    assert cli_main(['build-map', '--bag', str(bag), '--bag', str(bag), '--descriptor', 'training-free', '--pca-dim',
                     '16', '--whiten-power', '0.25', '--out', str(white)]) == 0
    w = MapDatabase.load(white)
    assert w.dim == 16 and w.pca.power == 0.25 and w.sources.tolist() == m.sources.tolist()
    assert np.allclose(w.descriptors, fit_pca(np.asarray(m.descriptors), 16, power=0.25).apply(m.descriptors),
                       atol=1e-5)
    single = tmp_path / 'single'  # one bag: whitened as it is written, the same fit on its rows
    assert cli_main(['build-map', '--bag', str(bag), '--descriptor', 'training-free', '--pca-dim', '16',
                     '--whiten-power', '0.25', '--out', str(single)]) == 0
    w1 = MapDatabase.load(single)
    assert w1.dim == 16 and w1.pca.power == 0.25
    assert np.allclose(w1.descriptors, fit_pca(np.asarray(a.descriptors), 16, power=0.25).apply(a.descriptors),
                       atol=1e-5)
    for bad in (['--whiten-power', '0.7'], ['--pca-dim', 'many'], ['--no-whiten']):
        assert cli_main(['build-map', '--bag', str(bag), '--descriptor', 'training-free', *bad, '--out',
                         str(tmp_path / 'y')]) == 2
    assert not (tmp_path / 'y').exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ['one', 'single', 'two', 'white']
