"""Mono motion stereo (i2p_rec_core/depth/motion.py): plane-sweep depth from a moving camera and its odometry, on
rendered planes of known depth and on the real KITTI sample; the odometry noise model; the node's odometry buffer;
the depth factory's mono names."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from i2p_rec_core.calib import CameraModel
from i2p_rec_core.depth import (
    MotionStereoConfig,
    MotionStereoDepth,
    OdometryNoise,
    build_depth,
    depth_fingerprint,
    noisy_odometry,
)
from i2p_rec_core.depth.learned import LearnedMonoDepth
from i2p_rec_core.errors import ConfigError, DepthError
from i2p_rec_core.jobs.cli import main
from i2p_rec_core.jobs.evaluate import motion_history
from msg_tools.odometry import OdometryBuffer

W, H, F = 480, 160, 300.0
CAMERA = CameraModel(np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]]), W, H)
TEXTURE = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 256, (4 * H, 4 * W)).astype(np.uint8), (0, 0), 1.2)


def plane_view(distance: float, x: float = 0.0) -> np.ndarray:
    """The image of a textured wall ``distance`` m ahead, the camera ``x`` m to the right of its start (the texture
    has 1/30 m pixels, centred on the start's optical axis)."""
    a = F / 30.0 / distance  # image pixels per texture pixel
    A = np.array([[a, 0, CAMERA.cx - a * 2 * W - F * x / distance], [0, a, CAMERA.cy - a * 2 * H]])
    return cv2.warpAffine(TEXTURE, A, (W, H), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REFLECT)


def pose(x: float = 0.0, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[0, 3], T[2, 3] = x, z
    return T


def test_sideways_motion_gives_the_walls_depth():
    est = MotionStereoDepth(MotionStereoConfig(near_m=2.0, far_m=40.0, refine=False))
    d = 10.0
    assert not est.estimate(plane_view(d), None, CAMERA, pose=pose(0.0), stamp=0.0).any()
    assert est.last_source == 'none'  # no past frame, no fallback: empty
    est.observe(plane_view(d, 0.4), CAMERA, pose(0.4), 0.1)
    depth = est.estimate(plane_view(d, 0.8), None, CAMERA, pose=pose(0.8), stamp=0.2)
    assert est.last_source == 'motion' and est.last_baselines_m == pytest.approx((0.4, 0.8))
    valid = depth > 0
    assert valid.mean() > 0.5
    assert np.median(depth[valid]) == pytest.approx(d, rel=0.02)
    assert np.mean(np.abs(depth[valid] - d) / d < 0.05) > 0.9


def test_forward_motion_leaves_the_focus_of_expansion_empty():
    # Driving at a wall 20 m ahead: the sweep hardly moves pixels near the image centre, so they stay empty.
    est = MotionStereoDepth(MotionStereoConfig(near_m=2.0, far_m=60.0, refine=False, min_sweep_px=6.0))
    for i, z in enumerate((0.0, 1.0, 2.0)):
        depth = est.estimate(plane_view(20.0 - z), None, CAMERA, pose=pose(z=z), stamp=0.1 * i)
    valid = depth > 0
    assert not valid[H // 2 - 5:H // 2 + 5, W // 2 - 5:W // 2 + 5].any()
    assert valid.mean() > 0.3
    assert np.median(depth[valid]) == pytest.approx(18.0, rel=0.05)


def test_stream_rules_fallback_standstill_and_clock_jumps():
    calls = []

    class Net:
        needs_right = False

        def estimate(self, left, right, camera):
            calls.append(1)
            return np.full((camera.height, camera.width), 7.0, np.float32)

    est = MotionStereoDepth(fallback=Net())
    img = plane_view(10.0)
    assert est.estimate(img, None, CAMERA).max() == 7.0 and est.last_source == 'fallback'  # no pose
    est.estimate(img, None, CAMERA, pose=pose(), stamp=1.0)
    assert est.last_source == 'fallback'  # first frame
    est.estimate(img, None, CAMERA, pose=pose(0.05), stamp=1.1)
    assert est.last_source == 'fallback'  # 5 cm: standing still
    est.estimate(plane_view(10.0, 0.5), None, CAMERA, pose=pose(0.5), stamp=1.2)
    assert est.last_source == 'motion'
    est.estimate(img, None, CAMERA, pose=pose(1.0), stamp=0.5)  # the clock went back: the past is dropped
    assert est.last_source == 'fallback'
    est.estimate(img, None, CAMERA, pose=pose(1.5), stamp=5.0)  # 4.5 s later: too old to match against
    assert est.last_source == 'fallback'
    assert len(calls) == 5
    with pytest.raises(DepthError, match='not a rigid transform'):
        est.estimate(img, None, CAMERA, pose=np.full((4, 4), 2.0), stamp=6.0)
    with pytest.raises(ConfigError, match='near_m < far_m'):
        MotionStereoConfig(near_m=50.0, far_m=10.0)
    with pytest.raises(ConfigError, match='single-image mono'):
        MotionStereoDepth(fallback=build_depth('sgbm'))


def test_noisy_odometry_follows_its_model():
    steps = np.tile(np.eye(4), (2001, 1, 1))
    steps[:, 0, 3] = np.arange(2001) * 1.0  # 1 m steps along x
    assert np.allclose(noisy_odometry(steps, OdometryNoise.parse('none')), steps)
    noise = OdometryNoise.parse('scale=0.02,translation_m=0,rotation_deg=0.1,seed=3')
    odo = noisy_odometry(steps, noise)
    rel = np.linalg.inv(odo[:-1]) @ odo[1:]
    lengths = np.linalg.norm(rel[:, :3, 3], axis=1)
    assert np.std(lengths - 1.0) == pytest.approx(0.02, rel=0.1)
    angles = np.degrees(np.arccos(np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert np.sqrt(np.mean(angles ** 2)) == pytest.approx(0.1 * np.sqrt(3), rel=0.1)  # 3 axes of 0.1 deg
    assert OdometryNoise.parse('default') == OdometryNoise()
    for bad in ('scale=-1', 'wobble=2', 'scale=x'):
        with pytest.raises(ConfigError, match='odometry noise'):
            OdometryNoise.parse(bad)


def test_motion_history_gives_each_query_the_frames_before_it():
    class Fr:
        def __init__(self, i):
            self.index, self.time = i, 0.1 * i

    frames = [Fr(i) for i in range(30)]
    past = motion_history(frames[0:30:3], frames, 0.35)
    assert [f.index for f in past[0]] == []
    assert [f.index for f in past[1]] == [1, 2]
    assert [f.index for f in past[4]] == [10, 11]  # 9 was the previous query: already seen


def test_depth_factory_mono_names():
    mono = build_depth('mono', require='mono')
    assert isinstance(mono, MotionStereoDepth) and isinstance(mono.fallback, LearnedMonoDepth)
    assert isinstance(build_depth('mono-net'), LearnedMonoDepth)
    alone = build_depth('motion')
    assert isinstance(alone, MotionStereoDepth) and alone.fallback is None
    assert len({depth_fingerprint(n) for n in ('mono', 'mono-net', 'motion')}) == 3
    with pytest.raises(ConfigError, match='takes no path'):
        build_depth('motion:x.pt')


def test_odometry_buffer_interpolates_and_resets():
    buf = OdometryBuffer(max_gap_s=0.25)
    for i in range(5):
        T = np.eye(4)
        T[0, 3] = float(i)
        c, s = np.cos(0.1 * i), np.sin(0.1 * i)
        T[:2, :2] = [[c, -s], [s, c]]
        buf.add(i * 10**8, T)
    mid = buf.at(15 * 10**7)
    assert mid[0, 3] == pytest.approx(1.5)
    assert np.arctan2(mid[1, 0], mid[0, 0]) == pytest.approx(0.15)
    assert buf.at(4 * 10**8 + 10**7) is not None  # 10 ms past the last: held
    assert buf.at(5 * 10**8) is None  # 100 ms past: unknown
    buf.add(10 * 10**8, np.eye(4))  # a gap of 0.6 s
    assert buf.at(7 * 10**8) is None
    buf.add(10**8, np.eye(4))  # back in time: a new run
    assert len(buf) == 1


def test_kitti_sample_mono_is_motion_stereo_with_noisy_odometry(kitti_dir, tmp_path):
    # The real sample, the shipped mono describer's map and the default mono path with the documented noise.
    # Measured 2026-12-17: recall@1 0.902 = 46/51 (the network alone 0.412, random 0.257), at 3 m 0.824; Step 11's
    # targets are 0.90 and 0.75, both met, 0.90 by no margin. The floors below guard that level two queries down
    # (the targets and the figures are in docs/depth_backends.md, "Motion stereo").
    mp = tmp_path / 'map'
    assert main(['build-map', '--kitti-root', str(kitti_dir), '--sequence', '04', '--query', 'mono',
                 '--out', str(mp)]) == 0
    out = tmp_path / 'eval.json'
    assert main(['evaluate', '--map', str(mp), '--kitti-root', str(kitti_dir), '--sequence', '04',
                 '--depth', 'mono', '--json', str(out)]) == 0
    report = json.loads(out.read_text())
    assert report['odometry_noise'] == OdometryNoise().describe()
    assert report['recall@1'] >= 0.86 and report['recall@1_at_3m'] >= 0.75, report['recall@1']
    depth = tmp_path / 'depth.json'
    assert main(['depth-eval', '--kitti-root', str(kitti_dir), '--frames', '0:51:5', '--depth', 'mono',
                 '--json', str(depth)]) == 0
    d = json.loads(depth.read_text())
    assert d['sources'] == {'fallback': 1, 'motion': 10}  # frame 0 has no past
    # Step 11's depth target, AbsRel <= 0.10 at 0-25 m against the Velodyne (measured: 0.066 / 0.070)
    assert d['bands']['0-10']['absrel'] <= 0.10 and d['bands']['10-25']['absrel'] <= 0.10, d['bands']


def test_training_and_paper_table_frames_use_motion_stereo(tiny_town):
    # train --depth mono / paper-table --depth mono: each frame's anchor BEV from motion stereo over the frames
    # before it; the first frame has none, so the network (mono-net) gives it, as in evaluate.
    from i2p_rec_core.jobs.train import DataSpec, load_frame_set

    spec = DataSpec(tiny_town, '00', '0:30:3')
    motion, net = load_frame_set(spec, 'mono', progress=False), load_frame_set(spec, 'mono-net', progress=False)
    assert np.array_equal(motion.anchor_bev[0], net.anchor_bev[0])
    assert all(not np.array_equal(motion.anchor_bev[i], net.anchor_bev[i]) for i in range(1, len(motion.frames)))
    assert np.array_equal(motion.lidar_bev, net.lidar_bev)
