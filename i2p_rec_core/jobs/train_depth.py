"""Supervised training of the monocular depth network (:mod:`i2p_rec_core.depth.learned`).

Takes KITTI-format sequences (real or synthetic) with frame ranges; gives a checkpoint directory with
``model.pt`` (the last epoch), ``best.pt`` (lowest validation AbsRel), ``train_state.pt`` (everything
``--resume`` needs) and ``metrics.jsonl`` (one JSON line per epoch).

Supervision, per frame:

* ``dense``: the sequence's ``depth_2`` ground truth (synthetic towns render it; 0 = sky / no surface).
  The validity head learns where there is no depth (0), so sky never becomes points in the BEV;
* ``lidar``: the frame's Velodyne scan projected into the left camera (sparse, as on KITTI);
  the validity head is not trained on such frames (an empty pixel there means "not measured");
* ``auto`` (default): dense where ``depth_2`` exists, LiDAR otherwise;
* ``none``: no depth targets at all (pure stereo self-supervision; needs ``photometric_weight > 0``);
* ``motion``: the frame's motion-stereo depth (:mod:`i2p_rec_core.depth.motion`) from the frames before it and
  the sequence's poses (the robot's odometry, taken as given): a mono camera that drives teaches the network
  without LiDAR, stereo or labels (sparse targets, as ``lidar``: the validity head is not trained on them).

Loss: the scale-invariant log loss (Eigen et al. 2014, with lambda = 0.85 as in BTS, which keeps 15 % of
the mean log error so the metric scale is learned) of the canonical depth at all four output scales, each
upsampled to the training resolution (as Monodepth2 does), plus a binary cross-entropy on validity.
Pixels off the road plane (walls, cars, trees: where the target differs from the depth of a flat road
``camera_height`` below the camera by more than 5 %) weigh ``structure_weight`` times a road pixel: the
road's depth follows from the row alone, what tells places apart stands on it. Measured on a synthetic
validation town, perfect road depth with the network's depth elsewhere recognises no better than the
network alone, and perfect depth off the road as well as perfect depth everywhere.

Augmentation teaches the focal-length handling and narrows the sim-to-real gap: random zoom crops
(``zoom``: a crop of 1/s of the image resized to the working size is what a camera with an s-times
longer focal length sees, and its target is rescaled to the canonical focal length), horizontal flips
(the ray planes flip with the image), and photometric jitter (brightness, contrast, saturation, gamma,
per-channel gain, noise); ``augment='heavy'`` adds :func:`heavy_augment` after it. Training crops are
``crop_width`` columns of the working resolution (the
network is fully convolutional; the ray planes tell it where the crop lies).

Optional stereo photometric self-supervision (``photometric_weight > 0``, off by default): for every
sample whose sequence has right images (``image_3``), the right image is warped into the left view with
the disparity ``fx * baseline / depth`` of the predicted depth (the sample's own calibration, ``fx`` at the
training crop's resolution, so zoom crops and flips stay consistent) and the reconstruction error
``0.85 (1 - SSIM) / 2 + 0.15 L1`` is added (:mod:`i2p_rec_core.depth.photometric`: masks for pixels
that warp outside the right image and, by default, Monodepth2's auto-mask), with an edge-aware smoothness
term (``smoothness_weight``) on the mean-normalised inverse depth. The network input is the jittered
image; the loss compares the un-jittered left crop with the crop's rows of the right image (whole width,
at the crop's scale, so matches left of the crop's window are found).

Frames are read once into a cache (``.npz`` per sequence range, keyed by everything it depends on) at
``zoom_max`` times the working resolution, so epochs never read PNGs.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import cv2
import numpy as np

from ..calib import CameraModel
from ..errors import ConfigError, DataError, ModelError
from ..io import atomic_write_bytes, read_torch, write_torch

if TYPE_CHECKING:
    import torch

__all__ = [
    'DepthFrames',
    'DepthTrainConfig',
    'degrade',
    'depth_metrics',
    'heavy_augment',
    'load_depth_frames',
    'silog_loss',
    'train_depth',
    'validate_depth',
]

_CACHE_VERSION = 1
_STATE_FORMAT = 1
SUPERVISION = ('auto', 'dense', 'lidar', 'none', 'motion')
# Settings added after the first runs, with the values those runs trained with: a resumed old run whose
# saved config lacks them compares as if it had recorded these (so --resume of old runs keeps working).
_LATER_DEFAULTS = {'photometric_weight': 0.0, 'smoothness_weight': 1e-3, 'photometric_automask': True, 'init': ''}


@dataclass(frozen=True)
class DepthTrainConfig:
    """Everything that decides a depth training run (recorded in the checkpoint)."""

    epochs: int = 20
    batch_size: int = 8
    lr: float = 5e-4
    lr_final: float = 5e-5  # cosine decay from lr to lr_final over the epochs
    seed: int = 0
    supervision: str = 'auto'
    crop_width: int = 256
    zoom_max: float = 1.35
    flip: bool = True
    jitter: float = 1.0  # 0 = no photometric augmentation, 1 = the documented ranges
    augment: str = 'default'  # 'heavy' adds heavy_augment (exposure, shadows, blur, JPEG, ...) after the jitter
    silog_lambda: float = 0.85
    structure_weight: float = 1.0  # loss weight of pixels off the road plane (walls, cars, trees) vs road ones
    camera_height: float = 1.65  # metres above the road (KITTI, and the synthetic towns): finds the road pixels
    valid_weight: float = 0.2
    samples_per_epoch: int = 0  # 0 = every training frame once per epoch
    val_frames: int = 60  # validation frames used (evenly spaced), 0 = all
    model: dict = field(default_factory=dict)  # MonoDepthConfig fields
    photometric_weight: float = 0.0  # stereo photometric loss weight; 0 = off (no right images are read)
    smoothness_weight: float = 1e-3  # edge-aware smoothness weight, only used with the photometric loss
    photometric_automask: bool = True  # score a pixel only where warping beats the unwarped right image
    init: str = ''  # mono depth checkpoint to start from (fine-tuning); '' = a fresh network

    def __post_init__(self) -> None:
        if self.augment not in AUGMENT:
            msg = f'augment must be one of {AUGMENT}, got {self.augment!r}'
            raise ConfigError(msg)
        if self.supervision not in SUPERVISION:
            msg = f'supervision must be one of {SUPERVISION}, got {self.supervision!r}'
            raise ConfigError(msg)
        for name in ('epochs', 'batch_size', 'crop_width'):
            if getattr(self, name) < 1:
                msg = f'{name} must be >= 1, got {getattr(self, name)}'
                raise ConfigError(msg)
        if self.crop_width % 32:
            msg = f'crop_width must be a multiple of 32, got {self.crop_width}'
            raise ConfigError(msg)
        if (not self.lr > 0 or not self.lr_final > 0 or self.zoom_max < 1 or not 0 <= self.silog_lambda < 1
                or not self.structure_weight > 0 or not self.camera_height > 0):
            msg = f'need lr, lr_final > 0, zoom_max >= 1 and 0 <= silog_lambda < 1, got {self}'
            raise ConfigError(msg)
        if not self.photometric_weight >= 0 or not self.smoothness_weight >= 0:
            msg = (f'photometric_weight and smoothness_weight must be >= 0, got {self.photometric_weight} '
                   f'and {self.smoothness_weight}')
            raise ConfigError(msg)
        if self.supervision == 'none' and not self.photometric_weight > 0:
            msg = 'supervision none (no depth targets) needs photometric_weight > 0: nothing would be learned'
            raise ConfigError(msg)

    def run_key(self) -> dict:
        """The fields a resumed run must share with the original: all of them, the epoch count included
        (the learning-rate schedule depends on it, and an exact resume must see the same schedule)."""
        return json.loads(json.dumps(asdict(self)))


@dataclass(frozen=True)
class DepthFrames:
    """Cached frames of one sequence range at ``zoom_max`` x the working resolution.

    Attributes:
        name: the data spec.  frames: int64 [N] frame ids.
        images: uint8 [N, h, w, 3] RGB.  depth: float16 [N, h, w] metres, 0 = none.
        dense: bool [N], True where the depth is dense ground truth (validity is supervised).
        K: float64 [3, 3] intrinsics at the cached size.
        right: uint8 [N, h, w, 3] rectified right images (same K), or None (not read / not there).
        baseline: metres between the left and right cameras (0 without right images).
        targets: False when no depth was read (``supervision='none'``: photometric loss only).
    """

    name: str
    frames: np.ndarray
    images: np.ndarray
    depth: np.ndarray
    dense: np.ndarray
    K: np.ndarray
    right: np.ndarray | None = None
    baseline: float = 0.0
    targets: bool = True

    def __len__(self) -> int:
        return len(self.frames)

    def camera(self) -> CameraModel:
        return CameraModel(self.K, self.images.shape[2], self.images.shape[1])


def _scaled_K(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing by (sx, sy), pixel centres kept (u' + 0.5 = s (u + 0.5))."""
    out = K.copy()
    out[0, 0] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def _cache_size(model_config, width: int, height: int, zoom_max: float) -> tuple[int, int]:
    from ..depth.learned import working_size

    cols, rows = working_size(model_config, width, height)
    return round(cols * zoom_max), round(rows * zoom_max)


def load_depth_frames(
    spec, supervision: str = 'auto', model_config=None, zoom_max: float = 1.35, cache_dir: Path | None = None,
    progress: bool = True, stereo: bool = False,
) -> DepthFrames:
    """Images and depth targets of a sequence range (``train.DataSpec``), from the cache or read (then cached).

    ``stereo`` also reads the right images (``image_3``) for the photometric loss; a sequence without them
    (or without a baseline) gives ``right=None``, which is an error only for ``supervision='none'``.
    ``supervision='none'`` reads no depth at all (every target 0, the frames are not dense).
    """
    from tqdm import tqdm

    from ..cloud import transform
    from ..datasets.kitti import KittiOdometry, read_depth_png
    from ..depth import sparse_depth_image
    from ..depth.learned import MonoDepthConfig

    model_config = model_config or MonoDepthConfig()
    seq = KittiOdometry(spec.root, spec.sequence)
    frames = seq.select(spec.frames)
    camera = seq.calib.camera
    w, h = _cache_size(model_config, camera.width, camera.height, zoom_max)
    has_dense = all(f.depth is not None and f.depth.is_file() for f in frames)
    if supervision == 'dense' and not has_dense:
        msg = f'{seq.seq_dir}: --supervision dense needs depth_2/ ground truth for every frame'
        raise DataError(msg)
    targets = supervision != 'none'
    dense = targets and has_dense and supervision not in ('lidar', 'motion')
    motion = supervision == 'motion'
    baseline = float(camera.baseline)
    with_right = stereo and baseline > 0 and all(f.right.is_file() for f in frames)
    if supervision == 'none' and not with_right:
        msg = (f'{seq.seq_dir}: training without depth targets needs the right images (image_3/) of every '
               f'frame and a stereo baseline in calib.txt (baseline {baseline:.3f} m)')
        raise DataError(msg)
    if stereo and not with_right:
        print(f'{seq.seq_dir}: no right images (image_3/) or no baseline; no photometric loss on this sequence')
    ids = [f.index for f in frames]
    stats = [(p.stat().st_size, int(p.stat().st_mtime)) for p in (seq.seq_dir / 'calib.txt', seq.seq_dir / 'times.txt')]
    key_fields = {'v': _CACHE_VERSION, 'root': str(Path(spec.root).resolve()), 'seq': seq.sequence, 'frames': ids,
                  'dense': dense, 'size': [w, h], 'data': stats}
    # Only added when used, so that the caches of depth-only runs keep their names.
    if with_right:
        key_fields['right'] = True
    if not targets:
        key_fields['targets'] = 'none'
    if motion:
        from ..depth import depth_fingerprint

        key_fields['targets'] = 'motion:' + depth_fingerprint('motion')
    key = hashlib.sha256(json.dumps(key_fields, sort_keys=True).encode()).hexdigest()[:20]
    path = Path(cache_dir) / f'depth_{seq.sequence}_{key}.npz' if cache_dir is not None else None
    if path is not None and path.is_file():
        try:
            with np.load(path) as z:
                right = z['right'] if with_right else None
                return DepthFrames(str(spec), z['frames'], z['images'], z['depth'], z['dense'], z['K'], right,
                                   baseline if with_right else 0.0, targets)
        except (OSError, KeyError, ValueError) as err:
            print(f'cache {path} unreadable ({err}); recomputing')
    sx, sy = w / camera.width, h / camera.height
    K = _scaled_K(camera.K, sx, sy)
    small_cam = CameraModel(K, w, h)
    images = np.zeros((len(frames), h, w, 3), np.uint8)
    depth = np.zeros((len(frames), h, w), np.float16)
    right = np.zeros((len(frames), h, w, 3), np.uint8) if with_right else None
    if motion:  # each frame's targets from the frames a live camera showed before it, the poses as odometry
        from ..depth import MotionStereoDepth
        from .evaluate import MotionFeed

        sweeper = MotionStereoDepth()
        feed = MotionFeed(sweeper, seq, frames)
    for i, frame in enumerate(tqdm(frames, desc=f'read {spec}', unit='frame', disable=not progress or None)):
        img = frame.read_left()
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        images[i] = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        if right is not None:
            img = frame.read_right()
            if img.shape[:2] != (camera.height, camera.width):
                msg = (f'{frame.right}: image is {img.shape[1]}x{img.shape[0]}, '
                       f'the left ones {camera.width}x{camera.height}')
                raise DataError(msg)
            if img.ndim == 2:
                img = np.repeat(img[:, :, None], 3, axis=2)
            right[i] = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        if not targets:
            pass  # pure self-supervision: the depth stays 0 (no target anywhere)
        elif motion:
            d = sweeper.estimate(frame.read_left(), None, camera, pose=feed.pose(i), stamp=frame.time)
            depth[i] = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)  # 0 = no target (no past, no match)
        elif dense:
            d = read_depth_png(frame.depth)
            if d.shape != (camera.height, camera.width):
                msg = f'{frame.depth}: depth is {d.shape[1]}x{d.shape[0]}, the images {camera.width}x{camera.height}'
                raise DataError(msg)
            # Nearest keeps every value a real surface depth (no blends across edges).
            depth[i] = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
        else:
            pts = transform(seq.calib.T_cam_velo, frame.read_scan()[:, :3].astype(np.float64))
            depth[i] = sparse_depth_image(pts, small_cam)
    out = DepthFrames(str(spec), np.array(ids, np.int64), images, depth, np.full(len(frames), dense), K, right,
                      baseline if with_right else 0.0, targets)
    if path is not None:
        buf = io.BytesIO()
        extra = {'right': right} if right is not None else {}
        np.savez(buf, frames=out.frames, images=images, depth=depth, dense=out.dense, K=K, **extra)
        atomic_write_bytes(path, buf.getvalue())
    return out


# --------------------------------------------------------------------------- losses and metrics


def silog_loss(pred, target, mask, lam: float, weight=None):
    """Scale-invariant log loss per image, averaged: sqrt(mean(g^2) - lam mean(g)^2), g = log pred - log target.

    pred, target: float tensors [B, 1, H, W] (target > 0 where ``mask``); mask: bool [B, 1, H, W];
    weight: optional float [B, 1, H, W] pixel weights of the means.
    """
    import torch

    g = torch.where(mask, torch.log(pred.clamp_min(1e-3)) - torch.log(target.clamp_min(1e-3)), 0.0)
    w = mask.float() if weight is None else weight * mask
    n = w.sum(dim=(1, 2, 3)).clamp_min(1e-6)
    m1 = (w * g).sum(dim=(1, 2, 3)) / n
    m2 = (w * g * g).sum(dim=(1, 2, 3)) / n
    has = mask.flatten(1).any(dim=1)
    per = torch.sqrt((m2 - lam * m1 * m1).clamp_min(1e-8))
    return (per * has).sum() / has.sum().clamp_min(1)


def depth_metrics(est: np.ndarray, truth: np.ndarray) -> dict:
    """AbsRel, median AbsRel, RMSE, delta1 of paired float [N] depths (depth-eval's metrics, one band 1-80 m)."""
    from .depth_eval import summarise

    band = summarise(est.astype(np.float64), truth.astype(np.float64), len(truth), bands=((1.0, 80.0),))
    return band['bands']['1-80']


# --------------------------------------------------------------------------- batches


def _jitter(img: np.ndarray, rng: np.random.Generator, strength: float, heavy: bool = False) -> np.ndarray:
    """Photometric augmentation of uint8 [h, w, 3] -> float32 [h, w, 3] in [0, 1]; ``heavy`` adds
    :func:`heavy_augment` after it (drawing from ``rng`` only then, so a default run's draws are unchanged)."""
    x = img.astype(np.float32) / 255.0
    if strength <= 0:
        return x
    s = strength
    x = x ** np.float32(np.exp(rng.uniform(-0.35, 0.35) * s))  # gamma
    grey = x.mean(axis=2, keepdims=True)
    x = grey + (x - grey) * np.float32(1 + rng.uniform(-0.5, 0.5) * s)  # saturation
    x = x * np.asarray(1 + rng.uniform(-0.1, 0.1, 3) * s, np.float32)  # white balance
    mean = x.mean()
    x = mean + (x - mean) * np.float32(1 + rng.uniform(-0.35, 0.35) * s)  # contrast
    x = x * np.float32(1 + rng.uniform(-0.35, 0.35) * s)  # brightness
    if rng.random() < 0.5 * s:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.3, 1.0)))
    x = x + rng.normal(0, 0.02 * s, x.shape).astype(np.float32)  # sensor noise
    x = np.clip(x, 0.0, 1.0)
    return heavy_augment(x, rng) if heavy else x


def degrade(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """uint8 [h, w, 3] -> uint8: the image as a heavy-augmentation training sample sees it (the default jitter, then
    :func:`heavy_augment`); ``depth-eval --perturb``."""
    return (_jitter(img, rng, 1.0, heavy=True) * 255 + 0.5).astype(np.uint8)


#: the kinds of ``DepthTrainConfig.augment``
AUGMENT = ('default', 'heavy')


def heavy_augment(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What a real camera does to an image and the renderer does not, on float32 [h, w, 3] in [0, 1]: exposure
    (a stop either way), colour temperature, vignetting, a cast shadow (a dark soft-edged band across the lower
    image), motion blur, signal-dependent noise and JPEG compression, each drawn from ``rng``."""
    h, w = x.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    x = x * np.float32(2.0 ** rng.uniform(-1.0, 1.0))  # exposure
    t = rng.uniform(-0.15, 0.15)
    x = x * np.asarray([1 + t, 1.0, 1 - t], np.float32)  # colour temperature (RGB)
    if rng.random() < 0.5:  # vignetting
        r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        x = x * (1 - np.float32(rng.uniform(0.1, 0.4)) * r2 / 2)[..., None]
    if rng.random() < 0.5:  # a cast shadow: the band between two random lines across the lower half
        top = rng.uniform(0.4, 1.0, 2) * h  # the upper edge's rows at the left and right borders
        bottom = top + rng.uniform(0.05, 0.3, 2) * h
        inside = (yy >= top[0] + (top[1] - top[0]) * xx / w) & (yy <= bottom[0] + (bottom[1] - bottom[0]) * xx / w)
        shade = cv2.GaussianBlur(inside.astype(np.float32), (0, 0), float(rng.uniform(1.0, 4.0)))
        x = x * (1 - np.float32(rng.uniform(0.3, 0.6)) * shade)[..., None]
    if rng.random() < 0.3:  # motion blur along a random direction
        n = int(rng.integers(3, 8))
        k = np.zeros((n, n), np.float32)
        k[n // 2] = 1.0 / n
        rot = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), float(rng.uniform(0, 180)), 1.0)
        k = cv2.warpAffine(k, rot, (n, n))
        x = cv2.filter2D(x, -1, k / max(float(k.sum()), 1e-6))
    x = np.clip(x, 0.0, 1.0)
    x = x + np.sqrt(x * np.float32(rng.uniform(0.0, 0.004)) + 1e-6) * rng.standard_normal(x.shape).astype(np.float32)
    x = np.clip(x, 0.0, 1.0)
    if rng.random() < 0.5:  # JPEG (OpenCV's codec takes BGR)
        bgr = cv2.cvtColor((x * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
        buf = cv2.imencode('.jpg', bgr, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(20, 90))])[1]
        x = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    return x


def _sample(fr: DepthFrames, i: int, config: DepthTrainConfig, model_config, rng: np.random.Generator | None):
    """One training (or, with rng None, validation) sample: image [3,H,W], rays [2,H,W], canonical target
    [1,H,W] (0 = none), validity target [1,H,W], dense flag, focal length, loss weights [1,H,W], and the
    stereo part or None: (un-jittered left [3,H,W], right band [3,H,Wr] float32 in [0, 1], disparity scale
    ``fx * baseline * f_ref / focal`` (disparity in pixels = scale / canonical depth), warp direction
    +1 / -1 (mirrored pair), column offset of the left crop in the band). The stereo part exists for
    training samples of frames with a right image when the photometric loss is on; it consumes no random
    numbers, so turning it on leaves the sequence of crops and augmentations unchanged."""
    from ..depth.align import road_depth
    from ..depth.learned import ray_planes, working_focal, working_size

    h_c, w_c = fr.images.shape[1:3]
    cols, rows = working_size(model_config, round(w_c / config.zoom_max), round(h_c / config.zoom_max))
    K = fr.K
    if rng is None:
        # Validation: the whole image at the working size, no augmentation.
        x0 = y0 = 0
        cw, ch = w_c, h_c
        out_w = cols
        flip = False
    else:
        s = rng.uniform(1.0, config.zoom_max)  # zoom: the crop covers 1/s of the cached field of view
        scale = s / config.zoom_max  # cached pixels -> training pixels
        out_w = min(config.crop_width, cols)
        cw, ch = min(w_c, round(out_w / scale)), min(h_c, round(rows / scale))
        x0 = int(rng.integers(0, w_c - cw + 1))
        y0 = int(rng.integers(0, h_c - ch + 1))
        flip = config.flip and rng.random() < 0.5
    img = fr.images[i, y0:y0 + ch, x0:x0 + cw]
    dep = fr.depth[i, y0:y0 + ch, x0:x0 + cw].astype(np.float32)
    Kc = K.copy()
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    crop_cam = CameraModel(Kc, cw, ch)
    stereo_on = rng is not None and fr.right is not None and config.photometric_weight > 0
    if stereo_on:
        # The crop's rows of the right image over its whole width, resized by exactly the crop's scale
        # (cv2.resize with fx/fy and no dsize maps pixel centres by those factors): a left pixel's match
        # lies left of the crop's window (by its disparity), and is then still in the band. Rectified pairs
        # share K, so rows stay epipolar lines and disparities scale by the horizontal factor only.
        sx = out_w / cw
        right = cv2.resize(fr.right[i, y0:y0 + ch], None, fx=sx, fy=rows / ch, interpolation=cv2.INTER_AREA)
        if right.shape[0] != rows:  # ch * (rows / ch) rounds to rows; a guard, not an expected case
            msg = f'{fr.name}: right band resized to {right.shape[0]} rows, expected {rows}'
            raise DataError(msg)
        offset = x0 * sx  # left crop column u' <-> band column u' + offset (pixel centres, same scale)
    img = cv2.resize(img, (out_w, rows), interpolation=cv2.INTER_AREA)
    dep = cv2.resize(dep, (out_w, rows), interpolation=cv2.INTER_NEAREST)
    x = (_jitter(img, rng, config.jitter, config.augment == 'heavy') if rng is not None
         else img.astype(np.float32) / 255.0)
    rays = ray_planes(crop_cam, out_w, rows, flip=flip)
    weight = np.ones((1, rows, out_w), np.float32)
    if config.structure_weight != 1.0:
        # Road pixels are many and easy (their depth follows from the row); what places differ by stands on it.
        road = road_depth(crop_cam, config.camera_height, (rows, out_w))
        on_road = (road > 0) & (np.abs(dep - road) < 0.05 * road)
        weight[0, (dep > 0) & ~on_road] = config.structure_weight
    focal = working_focal(crop_cam, out_w, rows)
    stereo = None
    if stereo_on:
        clean = img.astype(np.float32) / 255.0
        right = right.astype(np.float32) / 255.0
        if flip:
            # Mirrored crop column m = out_w - 1 - u', mirrored band column Wr - 1 - (u' + offset).
            clean, right = clean[:, ::-1], right[:, ::-1]
            offset = right.shape[1] - out_w - offset
        fx = crop_cam.fx * out_w / cw  # fx of the crop after its resize to the training size
        stereo = (np.ascontiguousarray(clean.transpose(2, 0, 1)), np.ascontiguousarray(right.transpose(2, 0, 1)),
                  float(fx * fr.baseline * model_config.f_ref / focal), -1.0 if flip else 1.0, float(offset))
    if flip:
        x = x[:, ::-1]
        dep = dep[:, ::-1]
        weight = weight[:, :, ::-1]
    canon = dep * np.float32(model_config.f_ref / focal)
    return (np.ascontiguousarray(x.transpose(2, 0, 1)), rays, np.ascontiguousarray(canon[None]),
            np.ascontiguousarray((dep > 0)[None]), bool(fr.dense[i]), focal, np.ascontiguousarray(weight), stereo)


class _Stereo(NamedTuple):
    """The stereo part of a batch: left float [B, 3, H, W] (un-jittered), right float [B, 3, H, Wmax]
    (bands, zero-padded on the right to the widest), and per sample float [B] disparity scale, warp
    direction, band offset, band width, and bool [B] has_right."""

    left: torch.Tensor
    right: torch.Tensor
    scale: torch.Tensor
    direction: torch.Tensor
    offset: torch.Tensor
    width: torch.Tensor
    has: torch.Tensor


def _batch(items):
    """Tensors of a list of samples: (image, rays, target, valid, dense, weight) and, when any sample has a
    stereo part, a 7th item, a :class:`_Stereo`."""
    import torch

    xs, rays, tg, valid, dense, _, weight, stereo = zip(*items)
    out = (torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(rays)), torch.from_numpy(np.stack(tg)),
           torch.from_numpy(np.stack(valid)), torch.tensor(dense), torch.from_numpy(np.stack(weight)))
    if all(s is None for s in stereo):
        return out
    blank = np.zeros_like(xs[0])
    left = np.stack([s[0] if s is not None else blank for s in stereo])
    wmax = max(s[1].shape[2] for s in stereo if s is not None)
    right = np.zeros((len(items), 3, left.shape[2], wmax), np.float32)
    for k, s in enumerate(stereo):
        if s is not None:
            right[k, :, :, :s[1].shape[2]] = s[1]
    scale, direction, offset, width = (torch.tensor(
        [(s[2], s[3], s[4], s[1].shape[2]) if s is not None else (0.0, 1.0, 0.0, wmax) for s in stereo],
        dtype=torch.float32).T)
    has = torch.tensor([s is not None for s in stereo])
    return (*out, _Stereo(torch.from_numpy(left), torch.from_numpy(right), scale, direction, offset, width, has))


def _photometric(model, outs, stereo, config: DepthTrainConfig, size):
    """(photometric loss, smoothness loss, share of the stereo samples' pixels scored) of a batch.

    The photometric error is taken at all four output scales, each upsampled to the training resolution
    (as Monodepth2 does, and as the SILog term here): scoring coarse maps against full-resolution images
    keeps every scale's gradient tied to the same pixels, where comparing downsampled images would let the
    coarse scales fit texture-less blurs ("holes" in low-texture areas). The smoothness term is taken at each
    output's own resolution against the image downsampled to it, weighted 1 / 2^s (Monodepth2's weights).
    """
    import torch
    from torch.nn import functional as F

    from .photometric import photometric_error, smoothness_loss, stereo_photometric_loss, warp_right_to_left

    left, right, scale, direction, offset, width, has = stereo
    photo = smooth = 0.0
    scored = 0.0
    identity = None
    if config.photometric_automask:  # the unwarped right image (disparity 0) is the same at every scale
        zero = torch.zeros_like(left[:, :1])
        identity = photometric_error(warp_right_to_left(right, zero, direction, offset, width)[0], left)
    for s in range(4):
        sig = outs[s] if s == 0 else F.interpolate(outs[s], size=size, mode='bilinear', align_corners=False)
        disparity = scale.view(-1, 1, 1, 1) / model.to_depth(sig)
        loss, mask = stereo_photometric_loss(left, right, disparity, direction, config.photometric_automask,
                                             sample_mask=has, identity=identity, offset=offset, width=width)
        photo = photo + loss / 4
        scored += float(mask.float().sum()) / max(int(has.sum()) * size[0] * size[1], 1) / 4
        inv = 1.0 / model.to_depth(outs[s][has])
        img = left[has] if s == 0 else F.interpolate(left[has], size=outs[s].shape[-2:], mode='area')
        smooth = smooth + smoothness_loss(inv, img) / (2 ** s) / 4
    return photo, smooth, scored


def _loss(model, batch, config: DepthTrainConfig, stats: dict | None = None):
    """(total loss tensor, SILog value, validity BCE value) of a batch; with ``stats``, the photometric
    terms' values are stored there (``photometric``, ``smoothness``, ``photometric_px``)."""
    import torch
    from torch.nn import functional as F

    x, rays, target, valid, dense, weight = batch[:6]
    outs = model(x, rays)
    mc = model.config
    mask = (target >= mc.min_depth) & (target <= mc.max_depth)
    size = target.shape[-2:]
    total = 0.0
    for s in range(4):
        sig = outs[s] if s == 0 else F.interpolate(outs[s], size=size, mode='bilinear', align_corners=False)
        total = total + silog_loss(model.to_depth(sig), target, mask, config.silog_lambda, weight) / 4
    silog = total
    if dense.any() and config.valid_weight > 0:
        logits = outs[4][dense]
        bce = F.binary_cross_entropy_with_logits(logits, valid[dense].float())
        total = total + config.valid_weight * bce
    else:
        bce = torch.zeros(())
    stereo = batch[6] if len(batch) > 6 else None
    if stereo is not None and config.photometric_weight > 0 and bool(stereo.has.any()):
        photo, smooth, scored = _photometric(model, outs, stereo, config, size)
        total = total + config.photometric_weight * photo + config.smoothness_weight * smooth
        if stats is not None:
            stats.update(photometric=float(photo.detach()), smoothness=float(smooth.detach()),
                         photometric_px=scored)
    return total, float(silog.detach()), float(bce.detach())


def validate_depth(model, sets: Sequence[DepthFrames], config: DepthTrainConfig) -> dict:
    """AbsRel / RMSE / delta1 of metric depth at the working size, on ground truth in [1, 80] m; and the
    share of true-sky (no depth) pixels the validity head rejects, on dense frames."""
    import torch

    model.eval()
    mc = model.config
    est_all, gt_all, sky_hits, sky_n = [], [], 0, 0
    with torch.inference_mode():
        for fr in sets:
            idx = np.arange(len(fr))
            if config.val_frames and len(idx) > config.val_frames:
                idx = idx[np.linspace(0, len(idx) - 1, config.val_frames).round().astype(np.int64)]
            for i in idx:
                x, rays, canon, valid, dense, focal, _, _ = _sample(fr, int(i), config, mc, None)
                outs = model(torch.from_numpy(x)[None], torch.from_numpy(rays)[None])
                d = (model.to_depth(outs[0])[0, 0] * (focal / mc.f_ref)).numpy()
                gt = canon[0] * (focal / mc.f_ref)
                sel = (gt >= 1.0) & (gt <= 80.0)
                est_all.append(d[sel])
                gt_all.append(gt[sel])
                if dense:
                    sky = ~valid[0]
                    sky_n += int(sky.sum())
                    sky_hits += int((torch.sigmoid(outs[4])[0, 0].numpy()[sky] < mc.valid_threshold).sum())
    model.train()
    out = depth_metrics(np.concatenate(est_all) if est_all else np.zeros(0),
                        np.concatenate(gt_all) if gt_all else np.zeros(0))
    out = {k: (float('nan') if v is None else v) for k, v in out.items()}
    out['sky_rejected'] = sky_hits / sky_n if sky_n else float('nan')
    return out


# --------------------------------------------------------------------------- checkpoints and the loop


def _load_state(path: Path) -> dict:
    state = read_torch(path, 'depth training state')
    if not isinstance(state, dict) or state.get('format') != _STATE_FORMAT or state.get('kind') != 'mono_depth':
        msg = f'{path}: not a depth training state of format {_STATE_FORMAT}'
        raise ModelError(msg)
    return state


def _lr(config: DepthTrainConfig, epoch: int) -> float:
    t = epoch / max(config.epochs - 1, 1)
    return config.lr_final + 0.5 * (config.lr - config.lr_final) * (1 + math.cos(math.pi * t))


def train_depth(
    train_sets: Sequence[DepthFrames],
    val_sets: Sequence[DepthFrames],
    out_dir: str | Path,
    config: DepthTrainConfig,
    resume: bool = False,
    log: Callable[[str], None] = print,
    progress: bool = True,
    max_steps: int | None = None,
    stop_after: int | None = None,
) -> Path:
    """Train, checkpointing every epoch; returns the path of ``model.pt``.

    ``resume`` continues from ``out_dir/train_state.pt`` exactly (model, optimizer, RNG states, history).
    ``max_steps`` stops every epoch after that many batches (smoke tests); ``stop_after`` ends this call
    after that many epochs, as an interruption would (the run resumes from there).
    """
    import torch
    from tqdm import tqdm

    from ..depth.learned import MonoDepthConfig, MonoDepthNet, load_mono_depth, mono_weights_hash, save_mono_depth

    if not train_sets or not sum(len(s) for s in train_sets):
        msg = 'no training frames'
        raise DataError(msg)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state_path = out_dir / 'train_state.pt'
    mc = MonoDepthConfig(**config.model) if config.model else MonoDepthConfig()
    rng = np.random.default_rng(config.seed)
    history: list[dict] = []
    best = math.inf
    start_epoch = 0
    init_hash = ''
    if resume:
        if not state_path.is_file():
            msg = f'{state_path}: nothing to resume (no training state in {out_dir})'
            raise ModelError(msg)
        st = _load_state(state_path)
        saved, now = {**_LATER_DEFAULTS, **st['config']}, config.run_key()
        if saved != now:
            diff = {k: (saved.get(k), v) for k, v in now.items() if saved.get(k) != v}
            msg = f'{state_path}: the run was started with other settings (saved vs now): {diff}'
            raise ConfigError(msg)
        model = MonoDepthNet(MonoDepthConfig.from_dict(st['model_config'], str(state_path)))
        model.load_state_dict(st['model_state'])
        rng.bit_generator.state = st['np_rng']
        torch.set_rng_state(st['torch_rng'])
        history, best, start_epoch = list(st['history']), float(st['best']), int(st['epoch'])
        init_hash = str(st.get('init_hash', ''))
        opt = torch.optim.Adam(model.parameters(), lr=config.lr)
        opt.load_state_dict(st['optimizer'])
        log(f'resumed {out_dir} after epoch {start_epoch}')
    else:
        torch.manual_seed(config.seed)
        model = MonoDepthNet(mc)
        if config.init:
            start, _ = load_mono_depth(config.init)
            if start.config != mc:
                msg = f'{config.init}: --init model config {start.config} differs from the run\'s {mc}'
                raise ConfigError(msg)
            model.load_state_dict(start.state_dict())
            # Which weights the run started from (the file may change or go after the run).
            init_hash = mono_weights_hash(start)
        opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    if start_epoch >= config.epochs:
        log(f'{out_dir}: already trained for {start_epoch} epochs (asked {config.epochs}); nothing to do')
        return out_dir / 'model.pt'
    index = [(s, i) for s, fr in enumerate(train_sets) for i in range(len(fr))]
    per_epoch = min(config.samples_per_epoch or len(index), len(index))
    photometric = config.photometric_weight > 0
    if photometric and not any(fr.right is not None for fr in train_sets):
        msg = 'photometric_weight > 0 but no training sequence has right images (load them with stereo=True)'
        raise DataError(msg)
    stereo_note = (f', {sum(len(fr) for fr in train_sets if fr.right is not None)} with right images '
                   f'(photometric weight {config.photometric_weight:g})' if photometric else '')
    log(f'training mono depth network, {sum(p.numel() for p in model.parameters())} parameters; '
        f'{len(index)} frames ({sum(int(fr.dense.sum()) for fr in train_sets)} dense{stereo_note}), '
        f'{per_epoch} samples/epoch, {torch.get_num_threads()} thread(s)')
    model.train()
    last = config.epochs if stop_after is None else min(config.epochs, start_epoch + stop_after)
    for epoch in range(start_epoch, last):
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g['lr'] = _lr(config, epoch)
        order = rng.permutation(len(index))[:per_epoch]
        losses, silogs, bces, seen = [], [], [], 0
        photo_stats: dict[str, list[float]] = {'photometric': [], 'smoothness': [], 'photometric_px': []}
        steps = range(0, per_epoch, config.batch_size)
        if max_steps is not None:
            steps = steps[:max_steps]
        bar = tqdm(steps, desc=f'epoch {epoch + 1}/{config.epochs}', unit='batch', disable=not progress or None,
                   leave=False)
        for b in bar:
            items = [_sample(train_sets[index[j][0]], index[j][1], config, mc, rng)
                     for j in order[b:b + config.batch_size]]
            stats: dict = {}
            loss, silog, bce = _loss(model, _batch(items), config, stats)
            for k, v in stats.items():
                photo_stats[k].append(v)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            silogs.append(silog)
            bces.append(bce)
            seen += len(items)
            bar.set_postfix(loss=f'{np.mean(losses):.4f}')
        bar.close()
        t_train = time.perf_counter() - t0
        val = validate_depth(model, val_sets, config) if val_sets else {}
        score = val.get('absrel', float('nan'))
        record = {'epoch': epoch + 1, 'loss': float(np.mean(losses)), 'silog': float(np.mean(silogs)),
                  'valid_bce': float(np.mean(bces)), 'lr': _lr(config, epoch), 'samples': seen,
                  'samples_per_s': seen / max(t_train, 1e-9), 'epoch_s': time.perf_counter() - t0,
                  **{f'val_{k}': v for k, v in val.items()}}
        if photometric:  # only then, so that depth-only runs log exactly what they always did
            record.update({k: float(np.mean(v)) if v else None for k, v in photo_stats.items()})
        record = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in record.items()}
        history.append(record)
        extra = {'training': {'config': asdict(config), 'epoch': epoch + 1,
                              'data': [fr.name for fr in train_sets], 'val_data': [fr.name for fr in val_sets],
                              'val': val}}
        if config.init:
            extra['training']['init_hash'] = init_hash
        if photometric:
            extra['training']['photometric_data'] = [fr.name for fr in train_sets if fr.right is not None]
            extra['training']['no_target_data'] = [fr.name for fr in train_sets if not fr.targets]
        is_best = not math.isnan(score) and score < best
        if is_best:
            best = score
        # Model files first, the resume state last: a crash between them resumes the previous epoch.
        save_mono_depth(out_dir / 'model.pt', model, extra)
        if is_best or not val_sets:
            save_mono_depth(out_dir / 'best.pt', model, extra)
        atomic_write_bytes(out_dir / 'metrics.jsonl', ''.join(json.dumps(h) + '\n' for h in history).encode())
        write_torch(state_path, {
            'format': _STATE_FORMAT, 'kind': 'mono_depth', 'config': config.run_key(),
            'model_config': model.config.to_dict(), 'model_state': model.state_dict(),
            'optimizer': opt.state_dict(), 'epoch': epoch + 1, 'np_rng': rng.bit_generator.state,
            'torch_rng': torch.get_rng_state(), 'history': history, 'best': best, 'init_hash': init_hash,
        })
        log(json.dumps(record))
    return out_dir / 'model.pt'

