"""place_node over real DDS on loopback: bag replay vs offline replay, bad input, a 30 Hz flood, start-up errors.

The node runs in a subprocess of the venv's python (``python -m i2p_rec_ros.place_node`` with the
package's YAML); the test side is a plain rclpy node publishing the raw CDR of a kitti2bag bag of the
shared KITTI sample. Each test has its own ROS_DOMAIN_ID (83..88) and stays on loopback.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from node_harness import (
    PARAMS_YAML,
    REPO,
    RosClient,
    Session,
    bag_frames,
    decoded_frames,
    diagnostic_values,
    publish_frame,
    publish_restamped,
    run_cli,
    stamp_ns,
    stereo_publishers,
)

#: frames of the sample replayed into the node (10 Hz: 1.5 s of input)
REPLAY_FRAMES = 15
TOP_K = 10
MONO_MODEL = REPO / 'i2p_rec_core' / 'data' / 'default_depth.pt'
#: what each mode publishes of a bag frame, in order
MODE_KEYS = {'stereo': ('left_info', 'right_info', 'left', 'right'), 'mono': ('left_info', 'left')}


# -- fixtures -----------------------------------------------------------------------------------------


@pytest.fixture(scope='module')
def kitti_map(tmp_path_factory, kitti_dir) -> Path:
    """A training-free map of all 51 LiDAR scans of the sample, from `i2p-rec build-map`."""
    out = tmp_path_factory.mktemp('node_map') / 'map'
    run_cli(['build-map', '--kitti-root', kitti_dir, '--sequence', '04', '--descriptor', 'training-free',
             '--out', out])
    return out


@pytest.fixture(scope='module')
def kitti_bag(tmp_path_factory, kitti_dir) -> Path:
    """The sample's first REPLAY_FRAMES frames as a rosbag2, from `i2p-rec kitti2bag`."""
    out = tmp_path_factory.mktemp('node_bag') / 'bag'
    run_cli(['kitti2bag', '--kitti-root', kitti_dir, '--sequence', '04', '--frames', f'0:{REPLAY_FRAMES}',
             '--out', out])
    return out


@pytest.fixture
def session_factory(tmp_path):
    sessions: list[Session] = []

    def make(domain: int, params_file: Path | None = PARAMS_YAML, **params) -> Session:
        s = Session(domain, params, tmp_path / f'node{len(sessions)}', params_file)
        sessions.append(s)
        return s

    yield make
    for s in sessions:
        if s.code is None:
            s.close()


def _outputs(client: RosClient):
    """Subscriptions to candidates, scored_candidates, best_pose, initialpose and /diagnostics."""
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
    from sensor_msgs.msg import PointCloud2

    return (client.subscribe(PoseArray, '/candidates'), client.subscribe(PointCloud2, '/scored_candidates'),
            client.subscribe(PoseWithCovarianceStamped, '/best_pose'),
            client.subscribe(PoseWithCovarianceStamped, '/initialpose'),
            client.subscribe(DiagnosticArray, '/diagnostics'))


def _distances(scored) -> np.ndarray:
    from msg_tools import scored_candidates_to_numpy

    return scored_candidates_to_numpy(scored)['distance']


def _position(pose) -> np.ndarray:
    return np.array([pose.position.x, pose.position.y, pose.position.z])


def _settled(client: RosClient, diags, received: int, timeout: float) -> dict:
    """Wait until the node's diagnostics say ``received`` frames came in and each of them was answered,
    dropped, skipped or failed (nothing waits or runs any more); give the last values."""

    def done() -> bool:
        v = diagnostic_values(diags)
        if not v or int(v['frames received']) < received:
            return False
        settled = sum(int(v[k]) for k in ('frames answered', 'frames dropped', 'frames skipped', 'frame errors'))
        settled += sum(int(n) for k, n in v.items() if k.startswith('frames refused'))
        return settled == int(v['frames received']) and v['frames waiting'] == '0'

    client.wait_for(done, timeout)
    return diagnostic_values(diags)


# -- parameters and start-up (no frames) ---------------------------------------------------------------


def test_yaml_defaults_are_the_declared_parameters():
    from i2p_rec_ros.place_node import PARAMETERS

    data = yaml.safe_load(PARAMS_YAML.read_text())
    params = data['/**']['ros__parameters']
    assert set(params) == set(PARAMETERS)
    for name, (default, _, description, _) in PARAMETERS.items():
        assert params[name] == default and type(params[name]) is type(default), name
        assert description


def test_help_lists_parameters_and_topics_without_starting_ros():
    import subprocess
    import sys

    from i2p_rec_ros.place_node import PARAMETERS

    out = subprocess.run([sys.executable, '-m', 'i2p_rec_ros.place_node', '--help'], capture_output=True, text=True,
                         timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    for name in (*PARAMETERS, 'left/image_rect', 'camera_info', 'candidates', 'best_pose', '/diagnostics'):
        assert name in out.stdout, name
    assert 'cannot start' not in out.stdout + out.stderr


def test_node_params_refuse_bad_values():
    from i2p_rec_core.errors import ConfigError
    from i2p_rec_ros.place_node import PARAMETERS, NodeParams

    good = {name: default for name, (default, *_) in PARAMETERS.items()} | {'map_dir': '/m'}
    NodeParams(**good)
    for bad, match in [({'map_dir': ''}, 'map_dir is not set'), ({'mode': 'lidar'}, "mode must be 'stereo'"),
                       ({'qos': 'fast'}, 'qos must be'), ({'frame_id': ''}, 'frame_id')]:
        with pytest.raises(ConfigError, match=match):
            NodeParams(**(good | bad))


def _start_failure(session: Session, timeout: float = 60) -> tuple[int | None, str]:
    code = session.node.wait_exit(timeout)
    return code, session.node.log()


def test_bad_map_fails_at_start_with_one_clear_line(session_factory, tmp_path):
    missing = tmp_path / 'no_such_map'
    s = session_factory(86, map_dir=missing)
    code, log = _start_failure(s)
    s.close()
    assert code == 2, log
    lines = [line for line in log.splitlines() if line.strip()]
    assert len(lines) == 1 and 'cannot start' in lines[0] and str(missing) in lines[0], log


@pytest.mark.parametrize(('value', 'params_file', 'match'), [
    (0, PARAMS_YAML, 'top_k'),  # out of its declared range 1..1000
    ('many', None, "top_k.*'many'.*expecting type 'INTEGER'"),  # wrong type (see docs: only without a YAML)
])
def test_bad_parameter_fails_at_start_with_one_clear_line(session_factory, kitti_map, value, params_file, match):
    s = session_factory(86, params_file=params_file, map_dir=kitti_map, top_k=value)
    code, log = _start_failure(s)
    s.close()
    lines = [line for line in log.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and re.search(match, lines[0]), log


def test_mono_mode_without_mono_depth_is_a_clear_start_error(session_factory, kitti_map):
    if MONO_MODEL.exists():
        pytest.skip('the shipped mono depth model exists: mono mode runs (see the mono replay test)')
    s = session_factory(87, map_dir=kitti_map, mode='mono')
    code, log = _start_failure(s)
    s.close()
    lines = [line for line in log.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1, log
    assert 'cannot start: mode mono' in lines[0] and 'mono depth' in lines[0], log


# -- replay: live node vs offline `i2p-rec replay` -----------------------------------------------------


@pytest.fixture(scope='module')
def offline(kitti_bag, kitti_map, tmp_path_factory):
    """`i2p-rec replay --mode MODE` on the same bag and map: mode -> {image stamp (ns) -> JSON record}."""
    cache: dict[str, dict[int, dict]] = {}

    def get(mode: str) -> dict[int, dict]:
        if mode not in cache:
            out = tmp_path_factory.mktemp(f'offline_{mode}')
            # mono: motion stereo on the bag's /odom (the node below gets it too, and shows motion stereo the frames
            # it drops, so its answers are still these)
            run_cli(['replay', '--bag', kitti_bag, '--map', kitti_map, '--mode', mode, '--top-k', TOP_K,
                     '--out', out / 'results', '--json', out / 'replay.json', '--no-progress'])
            data = json.loads((out / 'replay.json').read_text())
            cache[mode] = {int(f['stamp_ns']): f for f in data['frames']}
        return cache[mode]

    return get


def _bag_odometry(bag: Path) -> list[bytes]:
    """The raw CDR of the bag's /odom messages, in order (one per frame, kitti2bag)."""
    from msg_tools import topics as T
    from msg_tools.bag import open_reader, read_messages

    reader = open_reader(bag)
    try:
        return [bytes(raw) for _, _, _, raw in read_messages(reader, {T.ODOM_TOPIC})]
    finally:
        reader.close()


def _replay(session: Session, frames, rate_hz: float, keys: tuple[str, ...], odometry: list[bytes] | None = None):
    """Publish the frames' raw CDR at ``rate_hz`` (each frame's odometry first, when given); gives (candidates,
    scored, best, initialpose, diagnostics)."""
    from nav_msgs.msg import Odometry

    cands, scores, best, initial, diags = _outputs(session.client)
    pubs = {k: p for k, p in stereo_publishers(session.client).items() if k in keys}
    odom_pub = session.client.publisher(Odometry, '/odom') if odometry is not None else None
    assert session.node.wait_log(r'\bready\b', 120), f'node did not come up:\n{session.node.log()}'
    assert session.client.wait_matched(list(pubs.values()) + ([odom_pub] if odom_pub else [])), \
        'the node never subscribed to its inputs'
    # Calibration first, as a camera driver that has been running a while would have sent it.
    for key in keys:
        if key.endswith('info'):
            pubs[key].publish(frames[0].raw[key])
    time.sleep(0.3)
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    for i, frame in enumerate(frames):
        time.sleep(max(0.0, t0 + i * period - time.monotonic()))
        if odom_pub is not None:
            odom_pub.publish(odometry[i])
        publish_frame(pubs, frame, keys)
    return cands, scores, best, initial, diags


@pytest.mark.parametrize(('mode', 'domain'), [
    ('stereo', 83),
    pytest.param('mono', 88, marks=pytest.mark.skipif(
        not MONO_MODEL.exists(), reason=f'no shipped mono depth model ({MONO_MODEL.name}) in this checkout')),
])
def test_replayed_bag_gives_offline_replay_top1(session_factory, kitti_bag, kitti_map, offline, mode, domain):
    frames = bag_frames(kitti_bag)
    assert len(frames) == REPLAY_FRAMES
    reference = offline(mode)
    # min_confidence between two of the offline answers' confidences, hand-off runs of one answer, policy always:
    # initialpose only for the frames above it; best_pose for every answer.
    conf = sorted(r['confidence'] for r in reference.values())
    gate = (conf[len(conf) // 2 - 1] + conf[len(conf) // 2]) / 2
    s = session_factory(domain, map_dir=kitti_map, mode=mode, top_k=TOP_K, diagnostics_period=0.25,
                        min_confidence=gate, initialpose_policy='always', consistency_frames=1)
    odometry = _bag_odometry(kitti_bag) if mode == 'mono' else None
    cands, scores, best, initial, diags = _replay(s, frames, 10.0, MODE_KEYS[mode], odometry)
    sent = {f.stamp_ns for f in frames}
    values = _settled(s.client, diags, len(frames), 60)
    answered = int(values.get('frames answered', -1))
    s.client.wait_for(lambda: len(cands) >= answered and len(scores) >= answered and len(best) >= answered, 10)
    time.sleep(0.5)  # nothing more may come
    values = diagnostic_values(diags)
    code = s.close()
    assert code == 0, s.node.log()

    # Every frame reached the node; each was answered or dropped in favour of a newer one (counted).
    assert values['frames received'] == str(len(frames)), values
    dropped, skipped = int(values['frames dropped']), int(values['frames skipped'])
    assert values['frames unmatched'] == '0' and skipped == 0, values
    assert answered == len(frames) - dropped == len(cands) == len(scores), (values, len(cands))
    assert answered >= 2, values  # at least the first frame and one taken over from the stream
    stamps = [stamp_ns(c.msg) for c in cands]
    assert stamps == sorted(stamps) and set(stamps) <= sent
    assert stamp_ns(cands[0].msg) == frames[0].stamp_ns  # the first frame always finds the worker idle
    for c, sc in zip(cands, scores):
        assert c.msg.header.frame_id == sc.msg.header.frame_id == 'map' and len(c.msg.poses) == TOP_K
        assert stamp_ns(sc.msg) == stamp_ns(c.msg)  # stamped: nothing is matched by arrival order
        d = _distances(sc.msg)
        # Aligned with the poses; not monotone, since the BEV check re-orders the first candidates.
        assert d.shape == (TOP_K,) and np.all(d >= 0)
    best_by_stamp = {stamp_ns(b.msg): b.msg for b in best}
    assert set(best_by_stamp) == set(stamps)
    initial_by_stamp = {stamp_ns(b.msg): b.msg for b in initial}
    confident = {st for st in stamps if reference[st]['confidence'] >= gate}
    assert set(initial_by_stamp) == confident
    assert values['initialposes published'] == str(len(confident)), values
    last = reference[stamps[-1]]['confidence']
    assert float(values['confidence last']) == pytest.approx(last, abs=1e-3), values
    scores_by_stamp = {stamp_ns(sc.msg): _distances(sc.msg) for sc in scores}
    for c in cands:
        ref = reference[stamp_ns(c.msg)]['candidates']
        top1 = ref[0]
        np.testing.assert_allclose(_position(c.msg.poses[0]), top1['position'], atol=1e-6)
        np.testing.assert_allclose(scores_by_stamp[stamp_ns(c.msg)], [r['distance'] for r in ref], atol=1e-5)
        np.testing.assert_allclose(_position(best_by_stamp[stamp_ns(c.msg)].pose.pose), top1['position'], atol=1e-6)
        if stamp_ns(c.msg) in initial_by_stamp:
            np.testing.assert_allclose(_position(initial_by_stamp[stamp_ns(c.msg)].pose.pose), top1['position'],
                                       atol=1e-6)
    print(f'\n{mode} replay at 10 Hz: {answered}/{len(frames)} answered, {len(confident)} confident enough for '
          f'initialpose (min_confidence {gate:.3f}), {dropped} dropped (newer frame took '
          f'over); latency p50 {values["latency p50 (ms)"]} ms, p95 {values["latency p95 (ms)"]} ms, '
          f'total per frame {values["total mean (ms)"]} ms')


def test_sequence_matching_in_the_node_equals_offline_replay(session_factory, kitti_bag, kitti_map, tmp_path):
    # sequence_length 5 reaches the node's Localizer: its scores are then sequence distances, which a node
    # scoring each frame alone would not match. At 3 Hz no frame is dropped, so the node's stream is the bag's,
    # and its answers must be offline replay's with the same option.
    ref_dir = tmp_path / 'offline_seq'
    run_cli(['replay', '--bag', kitti_bag, '--map', kitti_map, '--top-k', TOP_K, '--sequence-length', 5,
             '--out', ref_dir / 'results', '--json', ref_dir / 'replay.json', '--no-progress'])
    reference = {int(f['stamp_ns']): f for f in json.loads((ref_dir / 'replay.json').read_text())['frames']}
    frames = bag_frames(kitti_bag)
    # The two-stage worker: sequence matching's history lives in its second stage, in order.
    s = session_factory(89, map_dir=kitti_map, top_k=TOP_K, diagnostics_period=0.25, sequence_length=5,
                        pipeline_depth=True)
    cands, scores, _, _, diags = _replay(s, frames, 3.0, MODE_KEYS['stereo'])
    values = _settled(s.client, diags, len(frames), 60)
    s.client.wait_for(lambda: len(scores) >= len(frames), 10)
    assert 'worker two stages' in s.node.log()
    # the ready line says how the lines run: in seconds, at the KITTI map's rate (its times.txt, about 9.6 Hz)
    assert re.search(r'sequence matching over 5 frames, lines in seconds \(9\.\d map rows a second\)',
                     s.node.log()), s.node.log()
    assert s.close() == 0, s.node.log()
    assert values['frames answered'] == str(len(frames)) and values['frames dropped'] == '0', values
    for c, sc in zip(cands, scores, strict=True):
        ref = reference[stamp_ns(c.msg)]['candidates']
        np.testing.assert_allclose(_position(c.msg.poses[0]), ref[0]['position'], atol=1e-6)
        np.testing.assert_allclose(_distances(sc.msg), [r['distance'] for r in ref], atol=1e-5)


@pytest.mark.skipif(not MONO_MODEL.exists(), reason=f'no shipped mono depth model ({MONO_MODEL.name}) in this checkout')
def test_mono_node_dropping_frames_still_matches_against_them(session_factory, kitti_bag, kitti_map, offline):
    # max_rate 3 Hz against a 10 Hz camera: the worker drops most frames for newer ones, yet motion stereo is shown
    # them (with their odometry), so every answer is offline replay's, which saw every frame.
    reference = offline('mono')
    frames = bag_frames(kitti_bag)
    # The two-stage worker: motion stereo's past frames live in its first stage, in order.
    s = session_factory(99, map_dir=kitti_map, mode='mono', top_k=TOP_K, diagnostics_period=0.25, max_rate=3.0,
                        pipeline_depth=True)
    cands, scores, _, _, diags = _replay(s, frames, 10.0, MODE_KEYS['mono'], _bag_odometry(kitti_bag))
    values = _settled(s.client, diags, len(frames), 60)
    answered = int(values['frames answered'])
    s.client.wait_for(lambda: len(scores) >= answered, 10)
    log = s.node.log()
    assert s.close() == 0, log
    assert 'worker two stages' in log
    assert int(values['frames dropped']) >= 3 and answered + int(values['frames dropped']) == len(frames), values
    assert 'no odometry' not in log, log
    for c, sc in zip(cands, scores, strict=True):
        ref = reference[stamp_ns(c.msg)]['candidates']
        np.testing.assert_allclose(_position(c.msg.poses[0]), ref[0]['position'], atol=1e-6)
        np.testing.assert_allclose(_distances(sc.msg), [r['distance'] for r in ref], atol=1e-5)


@pytest.mark.skipif(not MONO_MODEL.exists(), reason=f'no shipped mono depth model ({MONO_MODEL.name}) in this checkout')
def test_mono_node_takes_odometry_for_motion_stereo_as_offline_replay(session_factory, kitti_bag, kitti_map,
                                                                      tmp_path):
    # The bag's /odom (kitti2bag: the ground truth with the documented noise) reaches the node on odom_topic; its
    # mono depth is then motion stereo over the frames before, as in offline replay. At 3 Hz nothing is dropped,
    # so the node's stream is the bag's and its answers must be offline replay's.
    from nav_msgs.msg import Odometry

    from msg_tools import topics as T
    from msg_tools.bag import open_reader, read_messages

    def offline(*extra):
        out = tmp_path / f'offline{len(extra)}'
        run_cli(['replay', '--bag', kitti_bag, '--map', kitti_map, '--mode', 'mono', '--top-k', TOP_K,
                 '--out', out / 'results', '--json', out / 'replay.json', '--no-progress', *extra])
        data = json.loads((out / 'replay.json').read_text())
        return data, {int(f['stamp_ns']): f for f in data['frames']}

    data, reference = offline()
    assert not any('odometry' in why for why in data['skipped']), data['skipped']
    _, network = offline('--odom-topic', '/no_odom')
    # the odometry matters: motion stereo answers differ from the network's
    assert sum(reference[st]['candidates'][0]['position'] != network[st]['candidates'][0]['position']
               for st in reference) >= 3
    frames = bag_frames(kitti_bag)
    reader = open_reader(kitti_bag)
    try:
        odom = [bytes(raw) for _, _, _, raw in read_messages(reader, {T.ODOM_TOPIC})]
    finally:
        reader.close()
    assert len(odom) == len(frames)
    s = session_factory(98, map_dir=kitti_map, mode='mono', top_k=TOP_K, diagnostics_period=0.25, warn_period=0.0)
    cands, scores, _, _, diags = _outputs(s.client)
    pubs = {k: p for k, p in stereo_publishers(s.client).items() if k in MODE_KEYS['mono']}
    odom_pub = s.client.publisher(Odometry, T.ODOM_TOPIC)
    assert s.node.wait_log(r'\bready\b', 120), s.node.log()
    assert s.client.wait_matched([*pubs.values(), odom_pub]), 'the node never subscribed to its inputs'
    pubs['left_info'].publish(frames[0].raw['left_info'])
    time.sleep(0.3)
    t0 = time.monotonic()
    for i, frame in enumerate(frames):
        time.sleep(max(0.0, t0 + i / 3.0 - time.monotonic()))
        odom_pub.publish(odom[i])
        publish_frame(pubs, frame, MODE_KEYS['mono'])
    values = _settled(s.client, diags, len(frames), 60)
    s.client.wait_for(lambda: len(scores) >= len(frames), 10)
    log = s.node.log()
    assert s.close() == 0, log
    assert values['frames answered'] == str(len(frames)) and values['frames dropped'] == '0', values
    assert 'no odometry' not in log, log
    for c, sc in zip(cands, scores, strict=True):
        ref = reference[stamp_ns(c.msg)]['candidates']
        np.testing.assert_allclose(_position(c.msg.poses[0]), ref[0]['position'], atol=1e-6)
        np.testing.assert_allclose(_distances(sc.msg), [r['distance'] for r in ref], atol=1e-5)


# -- bad input ------------------------------------------------------------------------------------------


def test_bad_input_is_skipped_with_warnings_and_the_next_good_frame_answered(session_factory, kitti_map, kitti_seq):
    from msg_tools import RclpyTypes, camera_to_camera_info, numpy_to_image
    from msg_tools import topics as T

    types = RclpyTypes()
    camera = kitti_seq.calib.camera
    left, right = kitti_seq.read_pair(kitti_seq.frames[0])
    s = session_factory(84, map_dir=kitti_map, warn_period=0.0, diagnostics_period=0.25)
    cands, _, _, _, diags = _outputs(s.client)
    pubs = stereo_publishers(s.client)
    node = s.node
    assert node.wait_log(r'\bready\b', 60), node.log()
    assert s.client.wait_matched(list(pubs.values()))
    base = 1_700_000_000 * 10**9

    def images(stamp, lft, rgt, encoding='rgb8'):
        pubs['left'].publish(numpy_to_image(lft, encoding, stamp, T.LEFT_FRAME, types))
        pubs['right'].publish(numpy_to_image(rgt, encoding, stamp, T.RIGHT_FRAME, types))

    def infos(stamp):
        pubs['left_info'].publish(camera_to_camera_info(camera, stamp, T.LEFT_FRAME, types))
        pubs['right_info'].publish(camera_to_camera_info(camera, stamp, T.RIGHT_FRAME, types, right=True))

    def expect(pattern):
        assert node.wait_log(pattern, 30), f'no warning matching {pattern!r}:\n{node.log()}'

    # 1. images before any CameraInfo
    images(base, left, right)
    expect(r'WARN.*skipped: no CameraInfo received yet on /kitti/camera_left/camera_info')
    infos(base)
    time.sleep(0.5)
    # 2. a depth image where a camera image belongs
    mono16 = (left[..., 0].astype(np.uint16) * 256).astype(np.uint16)
    images(base + 1 * 10**8, mono16, mono16, 'mono16')
    expect(r"WARN.*skipped: expected a camera image .*got encoding 'mono16'")
    # 3. left/right size mismatch
    images(base + 2 * 10**8, left, np.ascontiguousarray(right[:300, :600]))
    expect(r'WARN.*skipped: .*size mismatch')
    # 4. images of another size than their CameraInfo
    images(base + 3 * 10**8, np.ascontiguousarray(left[:300, :600]), np.ascontiguousarray(right[:300, :600]))
    expect(r'WARN.*skipped: image is 600x300 but the camera calibration is 1226x370')
    # 5. an 8x8 pair with a matching CameraInfo: refused (too small), never handed to OpenCV; then a warning of
    #    another kind (5b) must still be logged: the node survives both (one logger call site per severity)
    tiny_cam = camera.with_size(8, 8)
    pubs['left_info'].publish(camera_to_camera_info(tiny_cam, base, T.LEFT_FRAME, types))
    pubs['right_info'].publish(camera_to_camera_info(tiny_cam, base, T.RIGHT_FRAME, types, right=True))
    time.sleep(0.3)
    tiny = np.full((8, 8, 3), 100, np.uint8)
    images(base + 35 * 10**7, tiny, tiny)
    expect(r'WARN.*refused: frame refused \(image too small\): 8x8 image')
    infos(base)
    time.sleep(0.3)
    # 5b. stereo stamps 50 ms apart never pair (reported once a later pair supersedes them)
    pubs['left'].publish(numpy_to_image(left, 'rgb8', base + 4 * 10**8, T.LEFT_FRAME, types))
    pubs['right'].publish(numpy_to_image(right, 'rgb8', base + 4 * 10**8 + 5 * 10**7, T.RIGHT_FRAME, types))
    time.sleep(0.3)
    # 6. a good frame: answered
    good = base + 5 * 10**8
    images(good, left, right)
    expect(r'WARN.*stereo images not paired: .* 50\.0 ms away, sync_slop is 10\.0 ms')
    assert s.client.wait_for(lambda: any(stamp_ns(c.msg) == good for c in cands), 30), node.log()
    values = _settled(s.client, diags, 6, 30)
    alive = node.proc.poll() is None
    code = s.close()
    assert alive and code == 0, node.log()
    assert [stamp_ns(c.msg) for c in cands] == [good]
    assert values['frames skipped'] == '4' and values['frames unmatched'] == '2', values
    assert values['frames refused (image too small)'] == '1', values
    assert values['frames answered'] == '1' and values['frame errors'] == '0', values
    assert 'Traceback' not in node.log()


# -- flood: 30 Hz for a few seconds -------------------------------------------------------------------


def test_flood_at_30hz_keeps_latency_flat_and_reports_drops(session_factory, kitti_map, kitti_bag):
    msgs = decoded_frames(bag_frames(kitti_bag, 6))
    # Full-resolution SGBM (~110 ms a frame) keeps the node slower than the 30 Hz input even on a quiet
    # machine, so it really is a flood; the default sgbm-fast may keep up with it.
    backlog = 4  # the default, named: the bounds below follow from it
    in_flight = 1  # one stage (pipeline_depth false, the default)
    s = session_factory(85, map_dir=kitti_map, diagnostics_period=0.25, depth_backend='sgbm', frame_backlog=backlog)
    cands, _, _, _, diags = _outputs(s.client)
    pubs = stereo_publishers(s.client)
    assert s.node.wait_log(r'\bready\b', 60), s.node.log()
    assert s.client.wait_matched(list(pubs.values()))

    def publish(i: int) -> int:
        return publish_restamped(pubs, msgs[i % len(msgs)])

    for key in ('left_info', 'right_info'):  # calibration first, as from a driver running a while
        pubs[key].publish(msgs[0][key])
    time.sleep(0.3)
    publish(0)  # warm-up frame, answered before the flood starts
    assert s.client.wait_for(lambda: len(cands) == 1, 30), s.node.log()
    rss_before = s.node.rss_mb()
    n0 = len(cands)
    rate, seconds = 30.0, 4.0
    sent: list[int] = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        time.sleep(max(0.0, t0 + len(sent) / rate - time.monotonic()))
        sent.append(publish(len(sent) + 1))
    t_end, t_end_wall = time.monotonic(), time.time()
    topics = ('left/image_rect', 'right/image_rect')

    def taken_or_missed() -> bool:  # each image sent reached the node, or the node counted it missed
        v = diagnostic_values(diags)
        return bool(v) and all(int(v[f'images received {t}']) + int(v[f'images missed {t}']) == len(sent) + 1
                               for t in topics)

    s.client.wait_for(taken_or_missed, 30)
    values = _settled(s.client, diags, int(diagnostic_values(diags).get('frames received', len(sent) + 1)), 30)
    s.client.wait_for(lambda: len(cands) >= int(values.get('frames answered', 0)), 10)
    time.sleep(0.5)
    values = diagnostic_values(diags)
    rss_after = s.node.rss_mb()
    code = s.close()
    assert code == 0, s.node.log()

    flood = cands[n0:]
    lat = np.array([c.t - stamp_ns(c.msg) / 1e9 for c in flood])
    answered, dropped = int(values['frames answered']) - 1, int(values['frames dropped'])
    achieved = len(sent) / (t_end - t0)
    per_frame_ms = float(values['total mean (ms)']) + float(values['node overhead p50 (ms)'])
    # The input really was a flood, and every frame is accounted for: answered, or dropped (counted), or it never
    # became a pair because the input queue (KEEP_LAST 5) overflowed while the busy node took no image (the node
    # counts those from DDS's sequence numbers; on a quiet machine there are none).
    assert achieved > 25.0, f'publisher managed only {achieved:.1f} Hz'
    missed = [int(values[f'images missed {t}']) for t in topics]
    for t, m in zip(topics, missed):
        assert int(values[f'images received {t}']) + m == len(sent) + 1, sorted(values.items())
    received = int(values['frames received'])
    unpaired = len(sent) + 1 - received
    assert max(missed) <= unpaired <= sum(missed), sorted(values.items())
    # an image whose partner was missed waits unpaired and is dropped (the last one may still wait)
    assert 2 * unpaired - sum(missed) - 2 <= int(values['frames unmatched']) <= 2 * unpaired - sum(missed), values
    assert answered == len(flood) and answered + dropped == received - 1, (values, len(flood))
    assert dropped > 0 and values['frames skipped'] == '0', values
    # Answers keep pace with the node's own processing rate (never idle while frames wait).
    out_rate = answered / (t_end - t0)
    assert out_rate >= 0.7 * 1000.0 / per_frame_ms, (out_rate, per_frame_ms)
    # No growing backlog. While the flood lasts, the frame taken next is the oldest of the last `backlog`
    # arrivals (older ones are pushed out), so latency is flat: about one processing time plus transport.
    # When it ends, the frames left waiting are answered in order, the last after up to backlog + 1 processing
    # times (the node's documented bound, frame_backlog: with two stages the frames ahead of it leave at the
    # slower stage's pace), and no more than those frames come after the end.
    during = np.array([c.t <= t_end_wall for c in flood])
    lat_during, lat_after = lat[during], lat[~during]
    third = max(1, len(lat_during) // 3)
    first, last = np.median(lat_during[:third]), np.median(lat_during[-third:])
    assert last <= 1.5 * first + 0.1, (first, last)
    assert lat_during.max() <= 3.0 * per_frame_ms / 1000.0 + 0.2, (lat_during.max(), per_frame_ms)
    # + in_flight: the frame being processed at the end, + 1: an answer already sent but not yet received
    assert len(lat_after) <= backlog + in_flight + 1, (len(lat_after), backlog)
    assert lat.max() <= (backlog + 1) * per_frame_ms / 1000.0 + 0.2, (lat.max(), per_frame_ms)
    assert rss_after - rss_before < 100.0, (rss_before, rss_after)
    print(f'\nflood {achieved:.1f} Hz x {t_end - t0:.1f} s: {answered} answered ({out_rate:.1f} Hz), '
          f'{dropped} dropped, {unpaired} unpaired ({sum(missed)} images missed); '
          f'stamp->candidates latency median {np.median(lat) * 1e3:.0f} ms '
          f'(flood first third {first * 1e3:.0f}, last third {last * 1e3:.0f}; {len(lat_after)} answered after it, '
          f'max {lat.max() * 1e3:.0f}); per frame {per_frame_ms:.0f} ms; RSS {rss_before:.0f} -> {rss_after:.0f} MB')
