"""The monocular depth network: architecture, focal-length handling, checkpoints, training on the tiny town
(a few steps, exact resume), the train-depth and depth-eval commands, and the shipped default."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from i2p_rec_core.calib import CameraModel
from i2p_rec_core.depth import build_depth
from i2p_rec_core.depth.learned import (
    DEFAULT_DEPTH_MODEL,
    LearnedMonoDepth,
    MonoDepthConfig,
    MonoDepthNet,
    depth_edges,
    load_mono_depth,
    mono_weights_hash,
    ray_planes,
    save_mono_depth,
    working_size,
)
from i2p_rec_core.errors import ConfigError, DepthError, ModelError
from i2p_rec_core.jobs.cli import main
from i2p_rec_core.jobs.train import DataSpec
from i2p_rec_core.jobs.train_depth import DepthTrainConfig, load_depth_frames, silog_loss, train_depth

pytestmark = pytest.mark.usefixtures('one_torch_thread')


#: a small network so that tests train in seconds
SMALL = {'width': 8, 'decoder': (4, 8, 8, 16, 16), 'height': 64}


def kitti_like(width=1242, height=375, f=718.0) -> CameraModel:
    return CameraModel(np.array([[f, 0, 607.0], [0, f, 185.0], [0, 0, 1]]), width, height, 0.54)


def test_network_shapes_and_working_size():
    cfg = MonoDepthConfig()
    assert working_size(cfg, 1242, 375) == (416, 128)
    assert working_size(cfg, 1226, 370) == (416, 128)
    assert working_size(cfg, 640, 480) == (160, 128)
    net = MonoDepthNet(MonoDepthConfig(**SMALL)).eval()
    with torch.no_grad():
        outs = net(torch.rand(2, 3, 64, 192), torch.zeros(2, 2, 64, 192))
    assert [tuple(o.shape) for o in outs] == [(2, 1, 64, 192), (2, 1, 32, 96), (2, 1, 16, 48), (2, 1, 8, 24),
                                              (2, 1, 64, 192)]
    d = net.to_depth(outs[0])
    assert float(d.min()) >= net.config.min_depth - 1e-4 and float(d.max()) <= net.config.max_depth + 1e-2


def test_ray_planes_are_viewing_directions():
    cam = kitti_like()
    rays = ray_planes(cam, 416, 128)
    # The pixel nearest the principal point looks (almost) straight ahead; the planes are tan(angles).
    col = round((cam.cx + 0.5) * 416 / 1242 - 0.5)
    assert abs(rays[0, 0, col]) < 1.5 / cam.fx * 1242 / 416
    np.testing.assert_allclose(rays[0, 0, -1], ((415.5) * 1242 / 416 - 0.5 - cam.cx) / cam.fx, rtol=1e-5)
    flipped = ray_planes(cam, 416, 128, flip=True)
    np.testing.assert_allclose(flipped[0], -rays[0][:, ::-1])
    np.testing.assert_allclose(flipped[1], rays[1])


def test_focal_length_is_handled_explicitly():
    """Without the ray planes, the only camera input is the canonical-focal rescaling: twice the focal
    length gives exactly twice the depth for the same image (what a 2x zoom would make the scene look like)."""
    torch.manual_seed(0)
    net = MonoDepthNet(MonoDepthConfig(**{**SMALL, 'valid_threshold': 0.0, 'out_max_depth': 1e4,
                                          'out_min_depth': 1e-3}))
    with torch.no_grad():
        net.conv1.weight[:, 3:] = 0.0
    est = LearnedMonoDepth(net)
    img = np.random.default_rng(0).integers(0, 255, (96, 320, 3), dtype=np.uint8)
    d1 = est.estimate(img, None, kitti_like(320, 96, f=180.0))
    d2 = est.estimate(img, None, kitti_like(320, 96, f=360.0))
    assert d1.shape == (96, 320) and d1.dtype == np.float32 and (d1 > 0).all()
    np.testing.assert_allclose(d2, 2 * d1, rtol=1e-4)
    with pytest.raises(DepthError, match='image is 320x96 but the camera'):
        est.estimate(img, None, kitti_like(1242, 375))


def test_edge_filter_marks_depth_jumps_only():
    d = np.full((20, 30), 10.0, np.float32)
    d[:, 15:] = 20.0  # a wall edge: 10 m in front of 20 m
    d[5:, :] *= np.linspace(1.0, 1.02, 30, dtype=np.float32)  # a gentle slope is not an edge
    edges = depth_edges(d, 0.1)
    assert edges[:, 14:16].all() and not edges[:, :14].any() and not edges[:, 16:].any()


def test_checkpoint_roundtrip_and_bad_files(tmp_path):
    net = MonoDepthNet(MonoDepthConfig(**SMALL))
    path = tmp_path / 'm.pt'
    save_mono_depth(path, net, {'note': 'x'})
    loaded, extra = load_mono_depth(path)
    assert extra == {'note': 'x'} and loaded.config == net.config and not loaded.training
    for k, v in net.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    save_mono_depth(tmp_path / 'half.pt', net, half=True)
    half, _ = load_mono_depth(tmp_path / 'half.pt')
    assert next(half.parameters()).dtype == torch.float32
    assert (tmp_path / 'half.pt').stat().st_size < 0.6 * path.stat().st_size

    (tmp_path / 'trunc.pt').write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ModelError, match='not a readable mono depth checkpoint'):
        load_mono_depth(tmp_path / 'trunc.pt')
    torch.save({'format': 'something else'}, tmp_path / 'other.pt')
    with pytest.raises(ModelError, match='not an i2p_rec mono depth checkpoint'):
        load_mono_depth(tmp_path / 'other.pt')
    blob = torch.load(path, weights_only=True)
    blob['state_dict']['conv1.weight'][0, 0, 0, 0] = float('nan')
    torch.save(blob, tmp_path / 'nan.pt')
    with pytest.raises(ModelError, match='conv1.weight holds NaN'):
        load_mono_depth(tmp_path / 'nan.pt')
    blob = torch.load(path, weights_only=True)
    blob['config']['width'] = 16
    torch.save(blob, tmp_path / 'shape.pt')
    with pytest.raises(ModelError, match='has shape'):
        load_mono_depth(tmp_path / 'shape.pt')
    with pytest.raises(ModelError, match='no such mono depth model file'):
        build_depth(f'mono:{tmp_path / "missing.pt"}')


def test_silog_loss_is_scale_aware_and_masked():
    t = torch.full((1, 1, 4, 4), 10.0)
    mask = torch.ones_like(t, dtype=torch.bool)
    assert float(silog_loss(t, t, mask, 0.85)) < 1e-3
    # A global scale error costs sqrt(1 - lambda) |log s|: small but not zero (the metric scale is learned).
    np.testing.assert_allclose(float(silog_loss(2 * t, t, mask, 0.85)), np.sqrt(0.15) * np.log(2), rtol=1e-3)
    wild = t.clone()
    wild[0, 0, 0, 0] = 1e4
    mask[0, 0, 0, 0] = False
    assert float(silog_loss(wild, t, mask, 0.85)) < 1e-3


@pytest.fixture(scope='module')
def tiny_frames(tiny_town, tmp_path_factory):
    cache = tmp_path_factory.mktemp('depth_cache')
    mc = MonoDepthConfig(**SMALL)
    dense = load_depth_frames(DataSpec(tiny_town, '00', '0:30:3'), 'auto', mc, 1.35, cache, progress=False)
    return dense, mc


def test_tiny_town_frames_dense_and_lidar(tiny_town, tiny_frames, tmp_path):
    dense, mc = tiny_frames
    assert len(dense) == 10 and dense.dense.all()
    assert dense.images.shape[1:] == (round(64 * 1.35), round(working_size(mc, 416, 128)[0] * 1.35), 3)
    assert 0.5 < (dense.depth > 0).mean() < 1.0  # sky has no depth
    lidar = load_depth_frames(DataSpec(tiny_town, '00', '0:30:3'), 'lidar', mc, 1.35, None, progress=False)
    assert not lidar.dense.any() and 0.005 < (lidar.depth > 0).mean() < 0.5
    # Where both have a value they agree: LiDAR and the rendered depth see the same surfaces.
    both = (lidar.depth > 0) & (dense.depth > 0)
    rel = np.abs(lidar.depth[both].astype(np.float32) - dense.depth[both]) / dense.depth[both]
    assert np.median(rel) < 0.05


def test_motion_supervision_targets_are_the_rendered_depth(tiny_town, tiny_frames):
    # --supervision motion: each frame's targets are its motion-stereo depth from the frames before it and the
    # sequence's poses; where it has a value it agrees with the rendered depth_2 (no LiDAR, stereo or labels used).
    dense, mc = tiny_frames
    motion = load_depth_frames(DataSpec(tiny_town, '00', '0:30:3'), 'motion', mc, 1.35, None, progress=False)
    assert not motion.dense.any() and motion.targets
    assert not motion.depth[0].any()  # the first frame has no past
    covered = (motion.depth[1:] > 0).mean()
    both = (motion.depth > 0) & (dense.depth > 0)
    rel = np.abs(motion.depth[both].astype(np.float32) - dense.depth[both]) / dense.depth[both]
    assert covered > 0.2 and np.median(rel) < 0.05, (covered, np.median(rel))


def test_a_few_steps_fit_a_batch(tiny_frames):
    from i2p_rec_core.jobs.train_depth import _batch, _loss, _sample

    dense, mc = tiny_frames
    cfg = DepthTrainConfig(crop_width=96, model=SMALL)
    rng = np.random.default_rng(0)
    batch = _batch([_sample(dense, i, cfg, mc, rng) for i in (0, 5)])
    torch.manual_seed(0)
    net = MonoDepthNet(mc)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(12):
        loss, _, _ = _loss(net, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert losses[-1] < 0.7 * losses[0]


def test_training_resumes_exactly(tiny_frames, tmp_path):
    dense, _ = tiny_frames
    cfg = DepthTrainConfig(epochs=2, batch_size=2, crop_width=96, samples_per_epoch=4, val_frames=2,
                           model=SMALL, lr=2e-3)
    quiet = {'progress': False, 'log': lambda s: None}
    train_depth([dense], [dense], tmp_path / 'a', cfg, **quiet)
    history = [json.loads(line) for line in (tmp_path / 'a' / 'metrics.jsonl').read_text().splitlines()]
    assert [h['epoch'] for h in history] == [1, 2] and all(np.isfinite(h['loss']) for h in history)
    assert {'val_absrel', 'val_rmse', 'val_delta1', 'val_sky_rejected', 'samples_per_s'} <= set(history[0])
    train_depth([dense], [dense], tmp_path / 'b', cfg, stop_after=1, **quiet)  # as if interrupted
    assert len((tmp_path / 'b' / 'metrics.jsonl').read_text().splitlines()) == 1
    train_depth([dense], [dense], tmp_path / 'b', cfg, resume=True, **quiet)
    a, _ = load_mono_depth(tmp_path / 'a' / 'model.pt')
    b, _ = load_mono_depth(tmp_path / 'b' / 'model.pt')
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    with pytest.raises(ConfigError, match='other settings'):
        train_depth([dense], [dense], tmp_path / 'b', DepthTrainConfig(**{**cfg.__dict__, 'lr': 1e-3}),
                    resume=True, **quiet)


def test_train_depth_and_depth_eval_commands(tiny_town, tmp_path, capsys):
    out = tmp_path / 'run'
    assert main(['train-depth', '--train', f'{tiny_town}:00:0:30:5', '--val', f'{tiny_town}:00:1:30:10',
                 '--out', str(out), '--epochs', '1', '--batch-size', '2', '--crop-width', '96',
                 '--width', '8', '--height', '64', '--threads', '1']) == 0
    assert (out / 'model.pt').is_file() and (out / 'best.pt').is_file() and (out / 'train_state.pt').is_file()
    capsys.readouterr()
    assert main(['depth-eval', '--kitti-root', str(tiny_town), '--sequence', '00', '--frames', '0:30:15',
                 '--depth', f'mono:{out / "model.pt"}']) == 0
    result = json.loads(capsys.readouterr().out)
    assert result['frames'] == 2 and result['depth'].startswith('mono:') and set(result['bands']) == {
        '0-10', '10-25', '25-50'}
    assert main(['depth-eval', '--kitti-root', str(tiny_town), '--sequence', '00', '--frames', '0:2',
                 '--depth', f'onnx:{tmp_path / "none.onnx"}']) == 2
    assert 'no sidecar found' in capsys.readouterr().err

    # The mono path through the Localizer: localize --mode mono and evaluate --depth mono:PATH.
    assert main(['build-map', '--kitti-root', str(tiny_town), '--sequence', '00', '--descriptor', 'training-free',
                 '--out', str(tmp_path / 'map')]) == 0
    capsys.readouterr()
    assert main(['localize', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                 '--frame', '3', '--mode', 'mono', '--depth', f'mono:{out / "model.pt"}', '--top-k', '3',
                 '--min-bev-cells', '0']) == 0  # an 8-channel network of a few steps: its BEVs are sparse
    result = json.loads(capsys.readouterr().out)
    assert len(result['candidates']) == 3 and result['timing_ms']['depth'] > 0
    assert main(['localize', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                 '--frame', '3', '--mode', 'mono', '--depth', 'sgbm']) == 2
    assert 'is stereo' in capsys.readouterr().err
    assert main(['evaluate', '--map', str(tmp_path / 'map'), '--kitti-root', str(tiny_town), '--sequence', '00',
                 '--frames', '0:30:6', '--depth', f'mono:{out / "model.pt"}', '--json', str(tmp_path / 'ev.json')]) == 0
    report = json.loads((tmp_path / 'ev.json').read_text())
    assert report['depth'].startswith('mono:') and 0.0 <= report['recall@1'] <= 1.0
    # paper-table's mono rows: query BEVs of the mono network, cached under a key that includes the model.
    spec = f'mono:{out / "model.pt"}'
    assert main(['paper-table', '--same-time', f'{tiny_town}:00:0:30:6', '--depth', spec,
                 '--cache-dir', str(tmp_path / 'cache'), '--out', str(tmp_path / 'table.md')]) == 0
    assert f'| training-free | {spec} |' in (tmp_path / 'table.md').read_text()


def test_heavy_augmentation_degrades_like_a_camera_and_leaves_default_runs_alone(tiny_town):
    """--augment heavy adds camera effects after the jitter; a default run draws exactly what it drew before."""
    from i2p_rec_core.datasets.kitti import KittiOdometry
    from i2p_rec_core.jobs.train_depth import DepthTrainConfig, _jitter, heavy_augment

    img = KittiOdometry(tiny_town, '00').read_pair(KittiOdometry(tiny_town, '00').frames[3])[0]
    rng = np.random.default_rng(4)
    a = _jitter(img, rng, 1.0)
    # heavy = the default draws, then the camera effects from the same generator
    assert np.array_equal(_jitter(img, np.random.default_rng(4), 1.0, heavy=True), heavy_augment(a, rng))
    outs = [heavy_augment(a, np.random.default_rng(k)) for k in range(6)]
    for o in outs:
        assert o.shape == a.shape and o.dtype == np.float32 and 0.0 <= o.min() and o.max() <= 1.0
        assert np.abs(o - a).mean() > 0.005  # every draw changes the image (exposure and noise at least)
    assert np.array_equal(heavy_augment(a, np.random.default_rng(2)), outs[2])  # reproducible from the seed
    assert len({round(float(o.mean()), 3) for o in outs}) == 6  # and different draw to draw
    with pytest.raises(ConfigError, match='augment'):
        DepthTrainConfig(augment='strong')


def test_depth_eval_perturb_is_reproducible_and_changes_the_input(kitti_dir, capsys):
    """depth-eval --perturb SEED degrades the left images frame by frame from the seed: the same seed gives the
    same figures, the images as they are give others."""
    args = ['depth-eval', '--kitti-root', str(kitti_dir), '--frames', '0:51:25', '--depth', 'mono-net']
    figures = []
    for extra in ([], ['--perturb', '3'], ['--perturb', '3']):
        assert main([*args, *extra]) == 0
        r = json.loads(capsys.readouterr().out)
        figures.append((r['perturb'], r['bands']['10-25']['absrel'], r['valid_fraction']))
    assert figures[0][0] is None and figures[1] == figures[2] and figures[1][0] == 3
    assert figures[0][1:] != figures[1][1:]


@pytest.mark.skipif(not DEFAULT_DEPTH_MODEL.is_file(), reason='the shipped mono depth model is not built yet')
def test_shipped_default_loads_and_runs_on_real_kitti(kitti_seq):
    assert DEFAULT_DEPTH_MODEL.stat().st_size <= 20 * 1024 * 1024
    est = build_depth('mono', require='mono')
    assert not est.needs_right
    frame = kitti_seq.frames[0]
    depth = est.estimate(frame.read_left(), None, kitti_seq.calib.camera)
    assert depth.shape == (370, 1226) and depth.dtype == np.float32
    # The road in front of the car is there, in metres (a loose sanity bound, not the accuracy figure:
    # that is measured by depth-eval and stated in DEPTH_MODEL_CARD.md).
    bottom = depth[330:, 500:700]
    assert (bottom > 0).mean() > 0.9 and 2.0 < np.median(bottom[bottom > 0]) < 15.0


# --------------------------------------------------------------------------- stereo photometric self-supervision


def _texture(h=48, w=96, seed=0):
    """float [1, 3, h, w] smooth random texture in [0, 1] (smooth, so bilinear sampling is near exact)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), 1.5)
    img = (img - img.min()) / (img.max() - img.min())
    return torch.from_numpy(img.transpose(2, 0, 1).copy())[None]


def test_ssim_of_identical_images_is_one_and_their_error_zero():
    from i2p_rec_core.jobs.photometric import photometric_error, ssim

    x = _texture()
    flat = torch.full((1, 3, 16, 16), 0.3)
    for img in (x, flat):
        torch.testing.assert_close(ssim(img, img), torch.ones_like(img), rtol=0, atol=1e-5)
        assert float(photometric_error(img, img).abs().max()) < 1e-6
    other = _texture(seed=1)
    assert float(ssim(x, other).mean()) < 0.5 and float(photometric_error(x, other).mean()) > 0.05


@pytest.mark.parametrize('flip', [False, True])
def test_warp_with_the_right_depth_reconstructs_the_left_image(flip):
    """Right image = left shifted by a known disparity d = fx B / depth: the true depth gives ~0 loss on
    the scored pixels, a 20 % wrong depth a clearly larger one; the mirrored pair (direction -1) too."""
    from i2p_rec_core.jobs.photometric import stereo_photometric_loss, warp_right_to_left

    fx, baseline, depth_m = 200.0, 0.5, 25.0
    d = round(fx * baseline / depth_m)  # 4 px
    big = _texture(48, 96 + d)
    left, right = big[..., :-d], big[..., d:]  # a point at left column u is at right column u - d
    direction = torch.ones(1)
    if flip:  # mirror both images: the right camera now sits to the left (points at u + d)
        left, right, direction = left.flip(-1), right.flip(-1), -direction
    depth = torch.full((1, 1, 48, 96), depth_m)
    true, mask = stereo_photometric_loss(left, right, fx * baseline / depth, direction, automask=False)
    warped, inside = warp_right_to_left(right, fx * baseline / depth, direction)
    assert inside.float().mean() == pytest.approx(1 - d / 96, abs=1e-6)  # the d columns that leave the image
    assert torch.equal(mask, inside)
    torch.testing.assert_close(warped[inside.expand_as(warped)], left[inside.expand_as(left)], rtol=0, atol=1e-5)
    assert float(true) < 1e-3
    for wrong in (0.8, 1.25):
        loss, _ = stereo_photometric_loss(left, right, fx * baseline / (depth * wrong), direction, automask=False)
        assert float(loss) > 20 * max(float(true), 1e-3)
    # Auto-masking keeps the explained pixels (the unwarped right image does not explain this texture).
    masked, mask = stereo_photometric_loss(left, right, fx * baseline / depth, direction, automask=True)
    assert float(masked) < 1e-3 and mask.float().mean() > 0.9 * inside.float().mean()

    # A left crop (columns 40-135) against the whole right image (160 columns, padded to 170 as in a
    # batch): every pixel's match is inside, at offset 40 (mirrored: 160 - 96 - 40 = 24).
    scene = _texture(48, 160 + d, seed=2)
    left_full, right_full = scene[..., :160], scene[..., d:]
    crop, band, offset = left_full[..., 40:136], right_full, torch.tensor([40.0])
    if flip:
        crop, band, offset = crop.flip(-1), band.flip(-1), torch.tensor([24.0])
    band = torch.cat([band, torch.zeros(1, 3, 48, 10)], dim=-1)
    loss, mask = stereo_photometric_loss(crop, band, fx * baseline / depth, direction, automask=True,
                                         offset=offset, width=torch.tensor([160.0]))
    assert float(loss) < 1e-3 and mask.float().mean() > 0.9
    _, inside = warp_right_to_left(band, torch.full((1, 1, 48, 96), 30.0), direction, offset, torch.tensor([160.0]))
    # Disparity 30: a match at u - 30 + 40 (mirrored: u + 30 + 24) must lie in columns 0..159.
    u = torch.arange(96.0)
    expect = (u + 10 >= 0) & (u + 10 <= 159) if not flip else (u + 54 >= 0) & (u + 54 <= 159)
    assert torch.equal(inside[0, 0, 0], expect)


@pytest.fixture(scope='module')
def tiny_stereo(tiny_town, tmp_path_factory):
    cache = tmp_path_factory.mktemp('stereo_cache')
    mc = MonoDepthConfig(**SMALL)
    fr = load_depth_frames(DataSpec(tiny_town, '00', '0:30:3'), 'auto', mc, 1.35, cache, progress=False, stereo=True)
    return fr, mc


def test_training_samples_keep_the_stereo_geometry(tiny_stereo):
    """On the tiny town's rendered pair, through the training pipeline (random zoom crops, flips): the
    rendered depth as the prediction reconstructs the left crop better than a 20 % wrong depth does, for
    every sample, flipped or not (so fx, the crop, the resize and the warp direction agree)."""
    from i2p_rec_core.jobs.photometric import stereo_photometric_loss
    from i2p_rec_core.jobs.train_depth import _batch, _sample

    fr, mc = tiny_stereo
    assert fr.right is not None and fr.right.shape == fr.images.shape and fr.baseline == pytest.approx(0.54)
    cfg = DepthTrainConfig(crop_width=96, model=SMALL, photometric_weight=1.0)
    rng = np.random.default_rng(0)
    batch = _batch([_sample(fr, i, cfg, mc, rng) for i in range(len(fr))])
    st = batch[6]
    assert st.has.all() and set(st.direction.tolist()) == {-1.0, 1.0}
    # The right images are whole-width bands at each crop's scale, wider than the left crops.
    assert st.right.shape[-1] > st.left.shape[-1] and (st.width > st.left.shape[-1]).all()
    target = batch[2]

    def loss_at(k, sl=slice(None)):
        disp = torch.where(target[sl] > 0, st.scale[sl].view(-1, 1, 1, 1) / (k * target[sl]).clamp_min(1e-3), 0.0)
        return stereo_photometric_loss(st.left[sl], st.right[sl], disp, st.direction[sl], automask=False,
                                       offset=st.offset[sl], width=st.width[sl])

    for i in range(len(fr)):
        losses = [float(loss_at(k, slice(i, i + 1))[0]) for k in (1.0, 0.8, 1.25)]
        assert losses[0] < 0.75 * min(losses[1:]), (i, losses)
    # Nearly every pixel with a rendered depth finds its match inside the band.
    assert loss_at(1.0)[1].float().mean() > 0.9 * float((target > 0).float().mean())
    # Over the batch, the depth scale that best explains the pairs is the rendered one to a few per cent
    # (measured: 0.98; a wrong fx, baseline or crop scale would move it by their error).
    ks = np.linspace(0.9, 1.1, 21)
    batch_losses = [float(loss_at(k)[0]) for k in ks]
    assert 0.96 <= ks[int(np.argmin(batch_losses))] <= 1.04, batch_losses
    # With the photometric loss off, samples carry no stereo part and consume the same random numbers.
    rng_off, rng_on = np.random.default_rng(1), np.random.default_rng(1)
    off = _sample(fr, 0, DepthTrainConfig(crop_width=96, model=SMALL), mc, rng_off)
    on = _sample(fr, 0, cfg, mc, rng_on)
    assert off[7] is None and on[7] is not None and np.array_equal(off[0], on[0])
    assert rng_off.random() == rng_on.random()


def test_gradient_reaches_the_network_from_the_photometric_term_alone(tiny_stereo):
    from i2p_rec_core.jobs.train_depth import _batch, _photometric, _sample

    fr, mc = tiny_stereo
    # Whole-width crops: an untrained network's depth (~1 m canonical) is a disparity of ~130 px here, so
    # only pixels ~130 px from the image's left edge find their match inside the right image.
    cfg = DepthTrainConfig(crop_width=192, model=SMALL, photometric_weight=1.0, smoothness_weight=0.0)
    rng = np.random.default_rng(0)
    batch = _batch([_sample(fr, i, cfg, mc, rng) for i in (0, 4)])
    torch.manual_seed(0)
    net = MonoDepthNet(mc)
    outs = net(batch[0], batch[1])
    photo, _, scored = _photometric(net, outs, batch[6], cfg, batch[2].shape[-2:])
    assert float(photo.detach()) > 0 and 0.05 < scored <= 1.0
    photo.backward()
    for name in ('conv1.weight', 'layer4.1.conv2.weight', 'heads.0.weight', 'heads.3.weight'):
        grad = dict(net.named_parameters())[name].grad
        assert grad is not None and float(grad.abs().sum()) > 0, name
    assert net.valid_head.weight.grad is None  # the validity head is not part of the photometric term


def test_photometric_training_records_its_settings_and_resumes_exactly(tiny_stereo, tiny_town, tmp_path):
    fr, mc = tiny_stereo
    unsup = load_depth_frames(DataSpec(tiny_town, '00', '1:30:7'), 'none', mc, 1.35, None, progress=False,
                              stereo=True)
    assert not unsup.targets and not unsup.depth.any() and unsup.right is not None
    cfg = DepthTrainConfig(epochs=2, batch_size=2, crop_width=96, samples_per_epoch=4, val_frames=2, model=SMALL,
                           lr=2e-3, photometric_weight=1.0, smoothness_weight=1e-2)
    quiet = {'progress': False, 'log': lambda s: None}
    train_depth([fr, unsup], [fr], tmp_path / 'a', cfg, **quiet)
    history = [json.loads(line) for line in (tmp_path / 'a' / 'metrics.jsonl').read_text().splitlines()]
    assert all(h['photometric'] > 0 and h['smoothness'] > 0 and 0 < h['photometric_px'] <= 1 for h in history)
    _, extra = load_mono_depth(tmp_path / 'a' / 'model.pt')
    saved = extra['training']
    assert saved['config']['photometric_weight'] == 1.0 and saved['config']['smoothness_weight'] == 1e-2
    assert saved['config']['photometric_automask'] is True and saved['no_target_data'] == [unsup.name]
    assert saved['photometric_data'] == [fr.name, unsup.name]
    state = torch.load(tmp_path / 'a' / 'train_state.pt', weights_only=True)
    assert state['config']['photometric_weight'] == 1.0
    train_depth([fr, unsup], [fr], tmp_path / 'b', cfg, stop_after=1, **quiet)
    train_depth([fr, unsup], [fr], tmp_path / 'b', cfg, resume=True, **quiet)
    a, _ = load_mono_depth(tmp_path / 'a' / 'model.pt')
    b, _ = load_mono_depth(tmp_path / 'b' / 'model.pt')
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    with pytest.raises(ConfigError, match='photometric_weight'):
        train_depth([fr, unsup], [fr], tmp_path / 'b', DepthTrainConfig(**{**cfg.__dict__, 'photometric_weight': 0.5}),
                    resume=True, **quiet)
    with pytest.raises(ConfigError, match='needs photometric_weight > 0'):
        DepthTrainConfig(supervision='none')


def test_runs_from_before_the_photometric_settings_still_resume(tiny_frames, tmp_path):
    """A resume state written before the photometric settings existed (its config lacks them) resumes."""
    from i2p_rec_core.io import write_torch

    dense, _ = tiny_frames
    cfg = DepthTrainConfig(epochs=2, batch_size=2, crop_width=96, samples_per_epoch=2, val_frames=1, model=SMALL)
    quiet = {'progress': False, 'log': lambda s: None}
    train_depth([dense], [], tmp_path, cfg, stop_after=1, **quiet)
    state = torch.load(tmp_path / 'train_state.pt', weights_only=True)
    for k in ('photometric_weight', 'smoothness_weight', 'photometric_automask'):
        del state['config'][k]
    write_torch(tmp_path / 'train_state.pt', state)
    train_depth([dense], [], tmp_path, cfg, resume=True, **quiet)
    assert len((tmp_path / 'metrics.jsonl').read_text().splitlines()) == 2


def test_train_depth_command_photometric_flags(tiny_town, tmp_path, capsys):
    out = tmp_path / 'run'
    args = ['train-depth', '--train', f'{tiny_town}:00:0:30:10', '--train-stereo', f'{tiny_town}:00:5:30:10',
            '--out', str(out), '--epochs', '1', '--batch-size', '2', '--crop-width', '96', '--width', '8',
            '--height', '64', '--threads', '1', '--photometric-weight', '0.5', '--smoothness-weight', '0.002',
            '--no-automask']
    assert main(args) == 0
    _, extra = load_mono_depth(out / 'model.pt')
    cfg = extra['training']['config']
    assert (cfg['photometric_weight'], cfg['smoothness_weight'], cfg['photometric_automask']) == (0.5, 0.002, False)
    assert main([a for a in args if a not in ('--photometric-weight', '0.5')] + ['--out', str(tmp_path / 'x')]) == 2
    assert '--train-stereo sequences have no depth targets' in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(['train-depth', '--help'])
    assert '--photometric-weight' in capsys.readouterr().out
    # Fine-tuning from that model (--init): its architecture is the run's; the start weights are recorded.
    assert main(['train-depth', '--train', f'{tiny_town}:00:0:30:10', '--out', str(tmp_path / 'ft'), '--epochs', '1',
                 '--batch-size', '2', '--crop-width', '96', '--threads', '1', '--photometric-weight', '1',
                 '--init', str(out / 'model.pt'), '--lr', '1e-4']) == 0
    start, _ = load_mono_depth(out / 'model.pt')
    tuned, extra = load_mono_depth(tmp_path / 'ft' / 'model.pt')
    assert tuned.config == start.config and extra['training']['config']['init'] == str(out / 'model.pt')
    assert extra['training']['init_hash'] == mono_weights_hash(start) != mono_weights_hash(tuned)
    assert main(['train-depth', '--train', f'{tiny_town}:00:0:30:10', '--out', str(tmp_path / 'bad'),
                 '--init', str(out / 'model.pt'), '--width', '16']) == 2
    assert '--init model config' in capsys.readouterr().err


def test_fine_tuning_starts_from_the_init_weights_and_resumes_without_the_file(tiny_frames, tmp_path):
    dense, mc = tiny_frames
    torch.manual_seed(5)
    start = MonoDepthNet(mc)
    save_mono_depth(tmp_path / 'start.pt', start)
    cfg = DepthTrainConfig(epochs=2, batch_size=2, crop_width=96, samples_per_epoch=2, model=SMALL, lr=1e-12,
                           lr_final=1e-12, init=str(tmp_path / 'start.pt'))
    quiet = {'progress': False, 'log': lambda s: None}
    train_depth([dense], [], tmp_path / 'run', cfg, stop_after=1, **quiet)
    tuned, extra = load_mono_depth(tmp_path / 'run' / 'model.pt')
    # A vanishing learning rate: the weights are the start's, not a fresh seed-0 network's.
    assert torch.allclose(tuned.conv1.weight, start.conv1.weight, atol=1e-6)
    assert not torch.allclose(MonoDepthNet(mc).conv1.weight, start.conv1.weight, atol=1e-3)
    first_hash = extra['training']['init_hash']
    assert first_hash == mono_weights_hash(start)
    (tmp_path / 'start.pt').unlink()  # the resume state holds everything, the start's hash included
    train_depth([dense], [], tmp_path / 'run', cfg, resume=True, **quiet)
    _, extra = load_mono_depth(tmp_path / 'run' / 'model.pt')
    assert extra['training']['epoch'] == 2 and extra['training']['init_hash'] == first_hash
    save_mono_depth(tmp_path / 'wide.pt', MonoDepthNet(MonoDepthConfig(**{**SMALL, 'width': 16})))
    wide = DepthTrainConfig(**{**cfg.__dict__, 'init': str(tmp_path / 'wide.pt')})
    with pytest.raises(ConfigError, match='--init model config'):
        train_depth([dense], [], tmp_path / 'x', wide, **quiet)


def test_build_map_query_mono_makes_a_mono_map(kitti_dir, tmp_path):
    """build-map --query mono: one flag for a map the mono path answers (the shipped mono describer); evaluate
    --depth mono then finds its describer from the map alone."""
    from i2p_rec_core.map import MapDatabase
    from i2p_rec_core.model.checkpoint import DEFAULT_MODEL_PATH, load_describer

    mono = DEFAULT_MODEL_PATH.parent / 'i2p_mono_fused_bev.pt'
    if not mono.is_file():
        pytest.skip(f'{mono} is not shipped in this checkout')
    out = tmp_path / 'mono_map'
    assert main(['build-map', '--kitti-root', str(kitti_dir), '--frames', '0:51:10', '--query', 'mono',
                 '--views', '1', '--out', str(out)]) == 0
    assert MapDatabase.load(out).describer_identity == load_describer(mono).identity()
    js = tmp_path / 'ev.json'
    assert main(['evaluate', '--map', str(out), '--kitti-root', str(kitti_dir), '--frames', '0:51:10',
                 '--depth', 'mono', '--json', str(js)]) == 0
    assert json.loads(js.read_text())['queries'] == 6
    with pytest.raises(SystemExit) as e:  # argparse: --query and --descriptor/--model exclude each other
        main(['build-map', '--kitti-root', str(kitti_dir), '--query', 'mono', '--descriptor', 'training-free',
              '--out', str(tmp_path / 'x')])
    assert e.value.code == 2 and not (tmp_path / 'x').exists()
