"""Stereo photometric self-supervision for the monocular depth network (training only).

Takes a rectified stereo pair at the network's working resolution and the network's disparity for the left
image; gives the photometric reconstruction loss of the right image warped into the left view, and an
edge-aware smoothness term. The formulation follows Monodepth2 (Godard et al., ICCV 2019):

* **warp**: a left pixel ``u`` with disparity ``d`` (pixels) sees the point that the right camera sees at
  ``u - d`` (the right camera sits ``baseline`` metres to the right, so everything shifts left in its
  image); ``d = fx * baseline / depth`` with ``fx`` at the working resolution. The right image is sampled
  there with bilinear interpolation (``grid_sample``, border padding). A horizontally mirrored pair swaps
  the roles (the mirrored right camera sits to the left): ``direction = -1`` samples at ``u + d``. The
  right image may be wider than the left one (training crops warp from the crop's rows of the whole right
  image): ``offset`` is then the right column of left column 0 at zero disparity.
* **error**: ``alpha (1 - SSIM) / 2 + (1 - alpha) |I - I'|``, alpha = 0.85, SSIM over 3x3 windows,
  averaged over the colour channels.
* **masks**: pixels whose sample position falls outside the right image are not scored (border padding
  would compare them with a smeared edge column); with ``automask``, a pixel counts only where the warped
  error is *strictly* lower than the error of the unwarped right image (Monodepth2's auto-masking: sky,
  far field and textureless areas, where no disparity explains the pixel better than none, teach nothing).
  The strict comparison needs no random tie-breaking noise, so a run stays reproducible.
* **smoothness**: ``mean(|dx d*| exp(-|dx I|) + |dy d*| exp(-|dy I|))`` on the mean-normalised inverse
  depth ``d* = d / mean(d)`` (normalised so the term cannot be lowered by shrinking all disparities).

Every function here works on float tensors in [0, 1] (RGB), shapes ``[B, C, H, W]``.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

__all__ = [
    'ALPHA',
    'photometric_error',
    'smoothness_loss',
    'ssim',
    'stereo_photometric_loss',
    'warp_right_to_left',
]

#: SSIM share of the photometric error (Monodepth2's value)
ALPHA = 0.85
# SSIM stabilisers for images in [0, 1]: (0.01 L)^2 and (0.03 L)^2 with L = 1 (Wang et al. 2004).
_C1 = 0.01 ** 2
_C2 = 0.03 ** 2


def _box3(x: torch.Tensor) -> torch.Tensor:
    """3x3 mean of float [B, C, H + 2, W + 2] (already padded) -> [B, C, H, W].

    The same as ``avg_pool2d(x, 3, 1)``, by shifted sums: on CPU, torch's stride-1 average pooling is the
    slowest part of the photometric loss (~16 ms per call on a batch of 8 crops of 96 x 192, measured), the
    separable sums take a fraction of that.
    """
    rows = x[:, :, :-2] + x[:, :, 1:-1] + x[:, :, 2:]
    return (rows[..., :-2] + rows[..., 1:-1] + rows[..., 2:]) / 9.0


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM of float [B, C, H, W] images over 3x3 windows (reflection padding): [B, C, H, W].

    Identical images give 1 everywhere (a constant window included: both variance terms are then 0 and the
    stabilisers make the ratio exactly 1).
    """
    x = F.pad(x, (1, 1, 1, 1), mode='reflect')
    y = F.pad(y, (1, 1, 1, 1), mode='reflect')
    mu_x = _box3(x)
    mu_y = _box3(y)
    var_x = _box3(x * x) - mu_x * mu_x
    var_y = _box3(y * y) - mu_y * mu_y
    cov = _box3(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + _C1) * (2 * cov + _C2)
    den = (mu_x * mu_x + mu_y * mu_y + _C1) * (var_x + var_y + _C2)
    return num / den


def photometric_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = ALPHA) -> torch.Tensor:
    """float [B, 1, H, W]: ``alpha (1 - SSIM) / 2 + (1 - alpha) L1``, each averaged over the channels."""
    l1 = (pred - target).abs().mean(dim=1, keepdim=True)
    dssim = ((1 - ssim(pred, target)) / 2).clamp(0, 1).mean(dim=1, keepdim=True)
    return alpha * dssim + (1 - alpha) * l1


def warp_right_to_left(
    right: torch.Tensor, disparity: torch.Tensor, direction: torch.Tensor | None = None,
    offset: torch.Tensor | None = None, width: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The right image seen from the left camera, and where that is defined.

    right: float [B, C, H, Wr]; disparity: float [B, 1, H, W] in pixels of this resolution (>= 0), W <= Wr;
    direction: float [B], +1 (default) for a pair as recorded, -1 for a mirrored pair;
    offset: float [B], the right column of left column 0 at zero disparity (default 0: the same window;
    training crops sample a wider band of the right image, see ``train_depth``); width: float [B], the
    columns of each right image that hold data (default Wr; the rest is batch padding).
    Returns (warped float [B, C, H, W], inside bool [B, 1, H, W]: the sample position lies in the image).
    """
    b, _, h, w = disparity.shape
    wr = right.shape[-1]
    dtype, device = disparity.dtype, disparity.device
    u = torch.arange(w, dtype=dtype, device=device).view(1, 1, 1, w)
    sign = torch.ones(b, dtype=dtype, device=device) if direction is None else direction.to(dtype)
    x_src = u - sign.view(b, 1, 1, 1) * disparity  # [B, 1, H, W], pixel units
    if offset is not None:
        x_src = x_src + offset.to(dtype).view(b, 1, 1, 1)
    v = torch.arange(h, dtype=dtype, device=device).view(1, 1, h, 1).expand_as(x_src)
    # Normalised coordinates of pixel centres (align_corners=False: pixel i spans [i, i + 1), its centre at
    # i + 0.5 maps to (2 i + 1) / W - 1).
    grid = torch.stack([(2 * x_src + 1) / wr - 1, (2 * v + 1) / right.shape[-2] - 1], dim=-1)[:, 0]  # [B, H, W, 2]
    warped = F.grid_sample(right, grid, mode='bilinear', padding_mode='border', align_corners=False)
    last = (width.to(dtype).view(b, 1, 1, 1) if width is not None else torch.tensor(float(wr), dtype=dtype)) - 1
    inside = (x_src >= 0) & (x_src <= last)
    return warped, inside


def smoothness_loss(disparity: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of float [B, 1, H, W] inverse depth (or disparity) guided by float [B, C, H, W]
    ``image`` at the same size: a scalar. The map is divided by its per-image mean first."""
    d = disparity / disparity.mean(dim=(2, 3), keepdim=True).clamp_min(1e-7)
    dx = (d[:, :, :, 1:] - d[:, :, :, :-1]).abs()
    dy = (d[:, :, 1:, :] - d[:, :, :-1, :]).abs()
    ix = (image[:, :, :, 1:] - image[:, :, :, :-1]).abs().mean(dim=1, keepdim=True)
    iy = (image[:, :, 1:, :] - image[:, :, :-1, :]).abs().mean(dim=1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def stereo_photometric_loss(
    left: torch.Tensor, right: torch.Tensor, disparity: torch.Tensor, direction: torch.Tensor | None = None,
    automask: bool = True, alpha: float = ALPHA, sample_mask: torch.Tensor | None = None,
    identity: torch.Tensor | None = None, offset: torch.Tensor | None = None, width: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean photometric error of the warped right image over the scored pixels, and those pixels.

    left, right: float [B, C, H, W]; disparity: float [B, 1, H, W] (pixels); direction: float [B] (see
    :func:`warp_right_to_left`); sample_mask: bool [B], False for samples without a right image;
    identity: float [B, 1, H, W] ``photometric_error(right, left)`` when already computed (it does not depend
    on the disparity: a caller scoring several disparity maps of one pair computes it once);
    offset, width: see :func:`warp_right_to_left` (right may then be wider than left).
    Returns (scalar loss, bool [B, 1, H, W] scored pixels); the loss is 0 when no pixel is scored.
    """
    warped, mask = warp_right_to_left(right, disparity, direction, offset, width)
    err = photometric_error(warped, left, alpha)
    if automask:
        if identity is None:  # the right image at the same pixels, unwarped (disparity 0)
            unwarped = warp_right_to_left(right, torch.zeros_like(disparity), direction, offset, width)[0]
            identity = photometric_error(unwarped, left, alpha)
        mask = mask & (err < identity.detach())
    if sample_mask is not None:
        mask = mask & sample_mask.view(-1, 1, 1, 1)
    n = mask.sum()
    loss = torch.where(mask, err, 0.0).sum() / n.clamp_min(1)
    return loss, mask
