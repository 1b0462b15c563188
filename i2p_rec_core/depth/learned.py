"""Our own monocular metric-depth network: one image and its intrinsics in, metric depth out.

Architecture (:class:`MonoDepthNet`): a ResNet-18-layout encoder (BasicBlocks 2-2-2-2, narrow: ``width``
channels after the stem, doubling per stage) and a U-Net decoder in the style of Monodepth2 (upsample,
concatenate the encoder skip, 3x3 convolutions), with sigmoid inverse-depth outputs at 1, 1/2, 1/4 and 1/8
of the working resolution (the coarse ones only for the multi-scale training loss) and a validity logit
(pixels without depth in training: sky, beyond the far limit).

The camera is an input, not an assumption, in two ways:

* **canonical focal length**: the network predicts depth as a camera of focal ``f_ref`` (pixels at the
  working resolution) would see it; metric depth is ``d = d_canonical * f / f_ref`` with ``f`` the
  camera's focal length at the working resolution. An object of size S at depth d spans ``f S / d`` pixels,
  so what the image shows fixes ``d / f``, not ``d``; training with random zoom crops teaches exactly that.
* **ray channels**: two extra input planes hold ``(u - cx) / fx`` and ``(v - cy) / fy`` of every pixel, so
  the network knows each pixel's viewing direction (where the horizon is, how far down the road a row
  looks) for any principal point, crop or flip.

The working resolution is ``height`` rows (default 128) and the image's aspect ratio, rounded to a multiple
of 32 columns: 416 x 128 for a KITTI 1242 x 375 image. Depth is computed there and resized (nearest) to the
image, so a foreground edge never invents depths between the object and what lies behind it.

Checkpoints (:func:`save_mono_depth` / :func:`load_mono_depth`) are the project's checkpoint envelope
(:mod:`i2p_rec_core.io`, kind ``mono_depth``): the :class:`MonoDepthConfig`, the weights and free-form
training facts; they load with ``torch.load(weights_only=True)`` and are validated before use.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from ..calib import CameraModel
from ..errors import DepthError, ModelError
from ..io import Checkpoint, read_checkpoint, write_checkpoint
from ..model.resnet import BasicBlock
from .base import check_depth, check_pair

__all__ = [
    'DEFAULT_DEPTH_MODEL',
    'LearnedMonoDepth',
    'MonoDepthConfig',
    'MonoDepthNet',
    'depth_edges',
    'load_mono_depth',
    'mono_weights_hash',
    'ray_planes',
    'save_mono_depth',
    'working_size',
]

#: the shipped default, trained on synthetic towns only (see DEPTH_MODEL_CARD.md)
DEFAULT_DEPTH_MODEL = Path(__file__).resolve().parent.parent / 'data' / 'default_depth.pt'

# ImageNet statistics: a neutral normalisation for RGB in [0, 1] (no pretrained weights are used).
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class MonoDepthConfig:
    """Architecture and output range of :class:`MonoDepthNet`.

    Attributes:
        width: channels after the stem; the stages have width, 2x, 4x, 8x.
        decoder: decoder channels at strides 1, 2, 4, 8, 16.
        height: working rows; the width follows the image's aspect ratio (multiple of 32).
        max_width: cap on the working columns.
        min_depth, max_depth: canonical depth range of the sigmoid output (metres at focal f_ref).
        f_ref: canonical focal length in working-resolution pixels.
        out_min_depth, out_max_depth: metric depths outside this range are reported invalid (0).
        valid_threshold: pixels whose validity probability is below this are reported invalid.
        edge_filter: when > 0, pixels whose 3x3 neighbourhood spans a depth ratio above ``1 + edge_filter``
            are reported invalid: depth edges that a network smooths would otherwise become "flying"
            points between an object and what lies behind it in the BEV.
        flip_average: run the image and its mirror image (with mirrored ray planes) as a batch of two and
            average their log depths: test-time augmentation that halves independent errors, at twice the
            network time.
    """

    width: int = 32
    decoder: tuple[int, ...] = (16, 24, 48, 96, 128)
    height: int = 128
    max_width: int = 640
    min_depth: float = 0.5
    max_depth: float = 150.0
    f_ref: float = 250.0
    out_min_depth: float = 1.0
    out_max_depth: float = 80.0
    valid_threshold: float = 0.5
    edge_filter: float = 0.0
    flip_average: bool = False

    def __post_init__(self) -> None:
        if self.width < 4 or len(self.decoder) != 5 or any(int(c) < 1 for c in self.decoder):
            msg = f'mono depth config: width must be >= 4 and decoder hold 5 channel counts, got {self}'
            raise ModelError(msg)
        if self.height < 32 or self.height % 32:
            msg = f'mono depth config: height must be a multiple of 32, got {self.height}'
            raise ModelError(msg)
        if not 0 < self.min_depth < self.max_depth or not 0 < self.out_min_depth < self.out_max_depth:
            msg = f'mono depth config: depth ranges must be positive and ordered, got {self}'
            raise ModelError(msg)
        if self.f_ref <= 0:
            msg = f'mono depth config: f_ref must be positive, got {self.f_ref}'
            raise ModelError(msg)
        object.__setattr__(self, 'decoder', tuple(int(c) for c in self.decoder))

    def to_dict(self) -> dict:
        d = asdict(self)
        d['decoder'] = list(self.decoder)
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = 'mono depth config') -> MonoDepthConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            msg = f'{source}: unknown config key(s) {unknown}'
            raise ModelError(msg)
        try:
            return cls(**d)
        except TypeError as err:
            msg = f'{source}: bad config {d}: {err}'
            raise ModelError(msg) from None


def working_size(config: MonoDepthConfig, width: int, height: int) -> tuple[int, int]:
    """(cols, rows) of the working resolution for an image of ``width x height``."""
    cols = round(config.height * width / height / 32) * 32
    return int(min(max(cols, 64), config.max_width)), config.height


def ray_planes(camera: CameraModel, cols: int, rows: int, flip: bool = False) -> np.ndarray:
    """float32 [2, rows, cols]: ``(u - cx) / fx`` and ``(v - cy) / fy`` of the working-resolution pixel centres.

    ``camera`` describes the image that was resized to ``cols x rows`` (crop first, then pass the cropped
    camera); ``flip`` gives the planes of the horizontally mirrored image.
    """
    sx, sy = cols / camera.width, rows / camera.height
    u = ((np.arange(cols) + 0.5) / sx - 0.5 - camera.cx) / camera.fx
    v = ((np.arange(rows) + 0.5) / sy - 0.5 - camera.cy) / camera.fy
    if flip:
        u = -u[::-1]
    planes = np.empty((2, rows, cols), np.float32)
    planes[0] = u[None, :]
    planes[1] = v[:, None]
    return planes


def working_focal(camera: CameraModel, cols: int, rows: int) -> float:
    """Focal length at the working resolution: the geometric mean of the scaled fx, fy."""
    return float(np.sqrt(camera.fx * cols / camera.width * camera.fy * rows / camera.height))


def depth_edges(depth: np.ndarray, ratio: float) -> np.ndarray:
    """bool [H, W]: pixels whose 3x3 neighbourhood spans depths with ``max / min > 1 + ratio``."""
    kernel = np.ones((3, 3), np.uint8)
    d = depth.astype(np.float32)
    return cv2.dilate(d, kernel) > cv2.erode(d, kernel) * np.float32(1.0 + ratio)


def _conv(cin: int, cout: int) -> nn.Sequential:
    # ELU, as in Monodepth2's decoder: smooth, and it keeps gradients for negative pre-activations.
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1), nn.ELU(inplace=True))


class MonoDepthNet(nn.Module):
    """Image + ray planes -> canonical inverse depth at 4 scales and a validity logit.

    forward(image float32 [B, 3, H, W] RGB in [0, 1], rays float32 [B, 2, H, W]) ->
    list of 5 tensors: sigmoid maps [B, 1, H/2^s, W/2^s] for s = 0..3, validity logits [B, 1, H, W].
    H and W must be multiples of 32.
    """

    def __init__(self, config: MonoDepthConfig | None = None) -> None:
        super().__init__()
        self.config = c = config or MonoDepthConfig()
        w = c.width
        enc = [w, w, 2 * w, 4 * w, 8 * w]
        self.register_buffer('mean', torch.tensor(_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer('std', torch.tensor(_STD).view(1, 3, 1, 1), persistent=False)
        self.conv1 = nn.Conv2d(5, w, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(w, w), BasicBlock(w, w))
        self.layer2 = nn.Sequential(BasicBlock(w, 2 * w, 2), BasicBlock(2 * w, 2 * w))
        self.layer3 = nn.Sequential(BasicBlock(2 * w, 4 * w, 2), BasicBlock(4 * w, 4 * w))
        self.layer4 = nn.Sequential(BasicBlock(4 * w, 8 * w, 2), BasicBlock(8 * w, 8 * w))
        dec = c.decoder
        self.up0 = nn.ModuleList()  # before upsampling
        self.up1 = nn.ModuleList()  # after concatenating the skip
        for i in range(4, -1, -1):
            cin = enc[4] if i == 4 else dec[i + 1]
            self.up0.append(_conv(cin, dec[i]))
            self.up1.append(_conv(dec[i] + (enc[i - 1] if i > 0 else 0), dec[i]))
        self.heads = nn.ModuleList([nn.Conv2d(dec[s], 1, 3, 1, 1) for s in range(4)])
        self.valid_head = nn.Conv2d(dec[0], 1, 3, 1, 1)
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, image: torch.Tensor, rays: torch.Tensor) -> list[torch.Tensor]:
        x = torch.cat([(image - self.mean) / self.std, rays], dim=1)
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        skips = [f0, f1, f2, f3]
        x = f4
        outs: list[torch.Tensor] = [x, x, x, x]
        valid = x
        for k, (c0, c1) in enumerate(zip(self.up0, self.up1)):
            i = 4 - k
            x = F.interpolate(c0(x), scale_factor=2.0, mode='nearest')
            if i > 0:
                x = torch.cat([x, skips[i - 1]], dim=1)
            x = c1(x)
            if i < 4:
                outs[i] = torch.sigmoid(self.heads[i](x))
            if i == 0:
                valid = self.valid_head(x)
        return [outs[0], outs[1], outs[2], outs[3], valid]

    def to_depth(self, sigmoid: torch.Tensor) -> torch.Tensor:
        """Canonical metric depth (metres at focal f_ref) of a sigmoid output."""
        c = self.config
        lo, hi = 1.0 / c.max_depth, 1.0 / c.min_depth
        return 1.0 / (lo + (hi - lo) * sigmoid)


def save_mono_depth(path: str | Path, model: MonoDepthNet, extra: dict | None = None, half: bool = False) -> None:
    """Write a checkpoint atomically in the envelope (kind ``mono_depth``): config, weights (float16 when
    ``half``), ``extra``."""
    state = {k: (v.half() if half and v.is_floating_point() else v) for k, v in model.state_dict().items()}
    write_checkpoint(path, Checkpoint('mono_depth', model.config.to_dict(), state, None, dict(extra or {})))


def mono_weights_hash(model: MonoDepthNet) -> str:
    """sha256 hex over the state dict's names and values (what ``train-depth --init`` records as
    ``init_hash``): equal weights, equal hash."""
    digest = hashlib.sha256()
    for k, v in model.state_dict().items():
        digest.update(k.encode())
        digest.update(v.detach().cpu().numpy().tobytes())
    return digest.hexdigest()


def load_mono_depth(path: str | Path) -> tuple[MonoDepthNet, dict]:
    """(model in eval mode, extra) of a checkpoint; ModelError naming the file for anything wrong."""
    path = Path(path)
    ck = read_checkpoint(path, 'mono_depth')
    config = MonoDepthConfig.from_dict(ck.config, str(path))
    model = MonoDepthNet(config)
    own = model.state_dict()
    for k, v in ck.state_dict.items():
        if k in own and v.shape != own[k].shape:
            msg = f'{path}: weight {k} has shape {list(v.shape)}, the config {config} needs {list(own[k].shape)}'
            raise ModelError(msg)
    state = {k: v.to(own[k].dtype) if k in own else v for k, v in ck.state_dict.items()}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as err:
        lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
        msg = f'{path}: weights do not fit the architecture: {lines[-1][:300] if lines else err}'
        raise ModelError(msg) from None
    model.eval()
    return model, dict(ck.extra)


class LearnedMonoDepth:
    """:class:`DepthEstimator` around a :class:`MonoDepthNet` (mono: the right image is ignored).

    Args:
        model: the network (put in eval mode).
        device: torch device.
        threads: when given, ``torch.set_num_threads(threads)`` (process-wide; torch has no per-model setting).
        ground_height: when given (metres from the camera centre down to the road), every frame's depth is
            rescaled so that the road agrees with a flat road that far below the camera (the ground-plane
            fit of :mod:`i2p_rec_core.depth.align`, ``scale`` mode, 10 % inlier tolerance). It corrects a
            global scale error, e.g. of a network trained on one camera rig or on synthetic images and run
            on another; frames where the fit fails keep the network's own scale (counted in ``ground_failed``).
    """

    needs_right = False

    def __init__(self, model: MonoDepthNet, device: str = 'cpu', threads: int | None = None,
                 path: Path | None = None, ground_height: float | None = None) -> None:
        self.model = model.to(device).eval()
        self.config = model.config
        self.device = device
        self.path = path
        self.ground_height = ground_height
        #: frames rescaled by the ground fit / frames where it failed (network scale kept)
        self.ground_fitted = 0
        self.ground_failed = 0
        if threads is not None:
            torch.set_num_threads(int(threads))

    @classmethod
    def from_file(cls, path: str | Path | None = None, device: str = 'cpu', threads: int | None = None,
                  ground_height: float | None = None) -> LearnedMonoDepth:
        """Load a checkpoint (default: the shipped model)."""
        path = Path(path) if path is not None else DEFAULT_DEPTH_MODEL
        if path == DEFAULT_DEPTH_MODEL and not path.is_file():
            msg = (f'{path}: the shipped mono depth model is missing from this installation; '
                   'train one with i2p-rec train-depth and pass mono:PATH')
            raise ModelError(msg)
        model, _ = load_mono_depth(path)
        return cls(model, device, threads, path, ground_height)

    def _inputs(self, image: np.ndarray, camera: CameraModel) -> tuple[torch.Tensor, torch.Tensor, float]:
        cols, rows = working_size(self.config, camera.width, camera.height)
        small = cv2.resize(image, (cols, rows), interpolation=cv2.INTER_AREA)
        if small.ndim == 2:
            small = np.repeat(small[:, :, None], 3, axis=2)
        img = torch.from_numpy(np.ascontiguousarray(small.transpose(2, 0, 1))).float().div_(255.0)[None]
        rays = torch.from_numpy(ray_planes(camera, cols, rows))[None]
        if self.config.flip_average:
            img = torch.cat([img, img.flip(-1)])
            rays = torch.cat([rays, torch.from_numpy(ray_planes(camera, cols, rows, flip=True))[None]])
        return img.to(self.device), rays.to(self.device), working_focal(camera, cols, rows)

    def predict(self, image: np.ndarray, camera: CameraModel) -> tuple[np.ndarray, np.ndarray]:
        """(float32 depth [rows, cols] in metres, float32 validity probability [rows, cols]) at working size."""
        img, rays, focal = self._inputs(image, camera)
        with torch.inference_mode():
            outs = self.model(img, rays)
            depth = self.model.to_depth(outs[0])[:, 0] * (focal / self.config.f_ref)
            valid = torch.sigmoid(outs[4])[:, 0]
            if len(depth) == 2:  # flip_average: un-mirror the second, average log depth and validity
                depth = torch.exp(0.5 * (depth[0].log() + depth[1].flip(-1).log()))[None]
                valid = (0.5 * (valid[0] + valid[1].flip(-1)))[None]
        return depth[0].cpu().numpy(), valid[0].cpu().numpy()

    def estimate(self, left: np.ndarray, right: np.ndarray | None, camera: CameraModel) -> np.ndarray:
        """float32 [H, W] metric depth of the left image, 0 where invalid."""
        check_pair(left, None, camera, stereo=False)
        depth, valid = self.predict(left, camera)
        if not np.all(np.isfinite(depth)):
            msg = f'mono depth network {self.path}: output holds NaN or inf (corrupt weights?)'
            raise DepthError(msg)
        c = self.config
        if self.ground_height is not None:
            from .align import fit_ground, road_depth

            usable = np.where(valid >= c.valid_threshold, depth, 0.0)
            fit = fit_ground(usable, road_depth(camera, self.ground_height, depth.shape), 'scale', tolerance=0.1)
            if fit is not None and 0.5 <= fit.a <= 2.0:
                depth *= np.float32(fit.a)
                self.ground_fitted += 1
            else:
                self.ground_failed += 1
        bad = (valid < c.valid_threshold) | (depth < c.out_min_depth) | (depth > c.out_max_depth)
        if c.edge_filter > 0:
            bad |= depth_edges(depth, c.edge_filter)
        depth[bad] = 0.0
        full = cv2.resize(depth, (camera.width, camera.height), interpolation=cv2.INTER_NEAREST)
        return check_depth(full, (camera.height, camera.width), f'mono depth network {self.path}')
