"""The one frame path (msg_tools.frame): messages -> numpy -> Localizer -> messages, for the node and the replay.

Real KITTI frames as real messages of both families (rosbags for bags, rclpy for the live node).
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from i2p_rec_core.errors import DepthError, FrameRefused, I2PRecError
from i2p_rec_core.localizer import Localizer, Query
from i2p_rec_core.mapping import build_map, kitti_map_scans
from i2p_rec_core.model import TrainingFreeDescriptor
from msg_tools import (
    RclpyTypes,
    RosbagsTypes,
    camera_to_camera_info,
    image_to_numpy,
    numpy_to_image,
    pose_array_to_matrices,
    scored_candidates_to_numpy,
    stamp_to_ns,
)
from msg_tools.frame import (
    OUTPUT_TYPES,
    OUTPUTS,
    FrameInput,
    OutputConfig,
    answer_frame,
    finish_frame,
    prepare_frame,
)
from msg_tools.handoff import HandOff, HandOffConfig

REPO = Path(__file__).resolve().parent.parent
STAMP = 1_317_000_000_123_456_789


@pytest.fixture(scope='module')
def localizer(kitti_seq, tmp_path_factory):
    out = tmp_path_factory.mktemp('frame') / 'map'
    build_map(kitti_map_scans(kitti_seq, frames=range(0, 51, 2)), TrainingFreeDescriptor(), out)
    return Localizer.from_paths(out, top_k=5)


def frame_input(kitti_seq, index: int, types, stereo: bool = True) -> FrameInput:
    f = kitti_seq.frames[index]
    left, right = kitti_seq.read_pair(f)
    cam = kitti_seq.calib.camera
    return FrameInput(STAMP, numpy_to_image(left, 'rgb8', STAMP, 'cam_left', types),
                      camera_to_camera_info(cam, STAMP, 'cam_left', types),
                      numpy_to_image(right, 'rgb8', STAMP, 'cam_right', types) if stereo else None,
                      camera_to_camera_info(cam, STAMP, 'cam_right', types, right=True) if stereo else None)


@pytest.mark.parametrize('types', [RosbagsTypes(), RclpyTypes()], ids=['rosbags', 'rclpy'])
def test_answer_is_the_localizers_and_the_messages_say_it(kitti_seq, localizer, types):
    frame = frame_input(kitti_seq, 20, types)
    answer = answer_frame(localizer, frame, OutputConfig(top_k=3, depth=8, bev=True), types)
    want = localizer.localize(Query.stereo(*kitti_seq.read_pair(kitti_seq.frames[20]), kitti_seq.calib.camera), 8,
                              stamp=STAMP * 1e-9)
    assert [c.index for c in answer.result.candidates] == [c.index for c in want.candidates]
    assert answer.result.confidence == want.confidence and len(answer.result.candidates) == 8
    assert [c.index for c in answer.candidates] == [c.index for c in want.candidates[:3]]
    assert list(answer.messages) == ['candidates', 'scored_candidates', 'best_pose', 'bev']
    assert not answer.handed_off  # no hand-off state given: no initialpose
    poses = answer.messages['candidates']
    assert poses.header.frame_id == 'map' and (poses.header.stamp.sec, poses.header.stamp.nanosec) == \
        divmod(STAMP, 1_000_000_000)
    assert np.allclose(pose_array_to_matrices(poses), np.stack([c.pose for c in want.candidates[:3]]), atol=1e-9)
    table = scored_candidates_to_numpy(answer.messages['scored_candidates'])
    assert np.allclose(table['distance'], [c.distance for c in want.candidates[:3]], atol=1e-6)
    assert list(table['map_index']) == [c.index for c in want.candidates[:3]]
    assert np.allclose(table['confidence'], want.confidence) and stamp_to_ns(answer.messages['scored_candidates']) \
        == STAMP
    best = answer.messages['best_pose']
    assert best.header.frame_id == 'map' and np.isclose(best.pose.pose.position.x, want.candidates[0].position[0])
    bev = image_to_numpy(answer.messages['bev'])
    assert bev.shape == (125, 125) and bev.dtype == np.uint8 and answer.messages['bev'].header.frame_id == 'cam_left'
    assert np.array_equal(bev, (want.bev.clip(0, 1) * 255 + 0.5).astype(np.uint8))
    assert answer.convert_ms > 0 and answer.messages_ms > 0 and answer.cpu_ms > 0


def test_hand_off_and_switches(kitti_seq, localizer):
    types = RosbagsTypes()
    frames = [frame_input(kitti_seq, i, types) for i in (10, 11, 12, 13)]
    frames = [FrameInput(STAMP + i * 100_000_000, f.left, f.left_info, f.right, f.right_info)
              for i, f in enumerate(frames)]  # 0.1 s apart, like a 10 Hz camera
    once = HandOff(HandOffConfig('once', min_confidence=0.0, consistency_frames=3, consistency_radius_m=20.0))
    answers = [answer_frame(localizer, f, OutputConfig(), types, once) for f in frames]
    # the third consistent answer goes out on initialpose, once; best_pose carries every answer
    assert [a.handed_off for a in answers] == [False, False, True, False]
    assert ['initialpose' in a.messages for a in answers] == [False, False, True, False]
    assert all('best_pose' in a.messages for a in answers) and once.state == 'handed off'
    assert answers[2].messages['initialpose'] is answers[2].messages['best_pose']
    once.rearm()
    assert once.state == 'armed'
    strict = HandOff(HandOffConfig('always', min_confidence=1.0))
    assert not any(answer_frame(localizer, f, OutputConfig(), types, strict).handed_off for f in frames)
    off = answer_frame(localizer, frames[0], OutputConfig(best_pose=False), types)
    assert list(off.messages) == ['candidates', 'scored_candidates']
    default = answer_frame(localizer, frames[0], OutputConfig(), types)
    assert len(default.candidates) == localizer.top_k and 'bev' not in default.messages
    assert set(OUTPUT_TYPES) == set(OUTPUTS)
    with pytest.raises(I2PRecError, match='initialpose policy must be one of'):
        HandOffConfig('sometimes')


def test_two_stages_answer_as_one(kitti_seq, localizer):
    """prepare_frame of the next frame may run before finish_frame of this one (place_node's two-stage worker):
    the answers, the hand-off and a refusal's place in the run are those of answer_frame."""
    types = RosbagsTypes()
    frames = [frame_input(kitti_seq, i, types) for i in (10, 11, 12)]
    frames = [FrameInput(STAMP + i * 100_000_000, f.left, f.left_info, f.right, f.right_info)
              for i, f in enumerate(frames)]
    blank = numpy_to_image(np.zeros(kitti_seq.read_pair(kitti_seq.frames[0])[0].shape, np.uint8), 'rgb8', STAMP,
                           'cam_left', types)
    frames.insert(2, FrameInput(STAMP + 250_000_000, blank, frames[0].left_info, blank, frames[0].right_info))
    config = HandOffConfig('always', min_confidence=0.0, consistency_frames=2, consistency_radius_m=20.0)
    one, two = HandOff(config), HandOff(config)

    def answer_or_refusal(stage, arg, handoff):
        try:
            return stage(localizer, arg, OutputConfig(), types, handoff)
        except FrameRefused as err:
            return err.reason

    want = [answer_or_refusal(answer_frame, f, one) for f in frames]
    prepared = [prepare_frame(localizer, f) for f in frames]  # every depth first, then the rest in order
    assert prepared[2].query is None and prepared[2].refused.reason == 'featureless image'
    assert all(p.query.kind == 'depth' and p.query.depth_ms > 0 for i, p in enumerate(prepared) if i != 2)
    got = [answer_or_refusal(finish_frame, p, two) for p in prepared]
    assert got[2] == want[2] == 'featureless image'
    for g, w in ((g, w) for i, (g, w) in enumerate(zip(got, want)) if i != 2):
        assert [c.index for c in g.result.candidates] == [c.index for c in w.result.candidates]
        assert g.result.confidence == w.result.confidence and g.handed_off == w.handed_off
    assert [g.handed_off for i, g in enumerate(got) if i != 2] == [False, True, False]  # the refusal broke the run


def test_frames_that_cannot_be_answered_raise_project_errors(kitti_seq, localizer):
    types = RosbagsTypes()
    with pytest.raises(DepthError, match='no mono depth backend configured'):
        answer_frame(localizer, frame_input(kitti_seq, 0, types, stereo=False), OutputConfig(), types)
    good = frame_input(kitti_seq, 0, types)
    small = numpy_to_image(np.zeros((100, 200, 3), np.uint8), 'rgb8', STAMP, 'cam_left', types)
    with pytest.raises(I2PRecError):
        answer_frame(localizer, FrameInput(STAMP, small, good.left_info, good.right, good.right_info), OutputConfig(),
                     types)
    # Blank, tiny and noise pairs carry no place: refused by reason, and a refusal breaks a hand-off run.
    shape = kitti_seq.read_pair(kitti_seq.frames[0])[0].shape
    rng = np.random.default_rng(0)
    hand = HandOff(HandOffConfig('always', min_confidence=0.0, consistency_frames=2))
    answer_frame(localizer, good, OutputConfig(), types, hand)
    for pixels, reason in [(np.zeros(shape, np.uint8), 'featureless image'),
                           (np.full(shape, 255, np.uint8), 'featureless image'),
                           (rng.integers(0, 256, shape, dtype=np.uint8), 'empty BEV')]:
        img = numpy_to_image(pixels, 'rgb8', STAMP, 'cam_left', types)
        with pytest.raises(FrameRefused) as refused:
            answer_frame(localizer, FrameInput(STAMP, img, good.left_info, img, good.right_info), OutputConfig(),
                         types, hand)
        assert refused.value.reason == reason
    assert hand.describe().startswith('armed (0 of 2')
    tiny = numpy_to_image(np.full((8, 8, 3), 90, np.uint8), 'rgb8', STAMP, 'cam_left', types)
    cam8 = kitti_seq.calib.camera.with_size(8, 8)
    infos8 = [camera_to_camera_info(cam8, STAMP, 'cam', types, right=r) for r in (False, True)]
    with pytest.raises(FrameRefused, match=r'image too small\): 8x8 image, the least is 64x32'):
        answer_frame(localizer, FrameInput(STAMP, tiny, infos8[0], tiny, infos8[1]), OutputConfig(), types)


def _calls(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            names.add(f.attr if isinstance(f, ast.Attribute) else getattr(f, 'id', ''))
    return names


def test_one_implementation_of_the_frame_path():
    """The node and the replay turn frames into answers through msg_tools.frame (the node through its two stages,
    prepare_frame and finish_frame; the replay through answer_frame, the two in one), and nothing else in the
    adapters builds the answer messages or calls the Localizer."""
    builders = {'candidates_to_pose_array', 'candidates_to_scored', 'candidates_to_pose_with_covariance',
                'localize', 'estimate_depth', 'camera_info_to_camera'}
    users = {}
    for pkg in ('msg_tools', 'i2p_rec_ros'):
        for path in (REPO / pkg).glob('*.py'):
            for name in _calls(path) & builders:
                users.setdefault(name, set()).add(f'{pkg}/{path.name}')
    assert users['localize'] == users['estimate_depth'] == {'msg_tools/frame.py'}
    for name in ('candidates_to_pose_array', 'candidates_to_scored', 'candidates_to_pose_with_covariance'):
        assert users[name] == {'msg_tools/frame.py'}, name
    # the map builder of the replay reads a CameraInfo too (for the LiDAR crop); frames only through answer_frame
    assert users['camera_info_to_camera'] == {'msg_tools/frame.py', 'msg_tools/replay.py'}
    assert {'prepare_frame', 'finish_frame'} <= _calls(REPO / 'i2p_rec_ros' / 'place_node.py')
    assert 'answer_frame' in _calls(REPO / 'msg_tools' / 'replay.py')
