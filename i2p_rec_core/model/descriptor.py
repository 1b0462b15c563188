"""The descriptor network: BEV image -> ResNet-34 local features -> NetVLAD -> L2-normalised vector.

Default (the paper's authors' BEVPlace++ choice): ResNet-34 cut after layer2, 128-channel
features at stride 8 (16x16 for a 125x125 BEV), 64 NetVLAD clusters: 64 x 128 = 8192 dimensions.

Option ``coords`` (CoordConv, Liu et al. 2018): two extra input planes holding each cell's normalised
row and column (-1..1). NetVLAD sums its local features over positions, so without them a feature
says *what* is there but hardly *where*; the BEV is ego-centric (the sensor at a fixed cell, forward
up), so where structure lies relative to the vehicle is information the descriptor may use. Off by
default: a config without it is the original architecture, with the same state dict and weights hash.

Option ``grid`` (a fused descriptor): the training-free descriptor of the same BEV (the BEV area-averaged to
``grid x grid`` cells, mean removed, L2-normalised; :mod:`.training_free`) is concatenated with the NetVLAD
vector, weighted so that the cosine of two fused descriptors is ``grid_weight * cos(grids) + (1 - grid_weight)
* cos(NetVLADs)``. The grid keeps *where* structure lies (what the exact-scan metric needs and NetVLAD's
orderless pooling loses); the network, trained through the fused distance, learns what the grid misses. The
grid has no weights, so the state dict is NetVLAD's; the weights hash also covers the grid settings.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from ..bev import BevConfig
from ..errors import ModelError
from .base import check_bevs
from .netvlad import NetVLAD
from .resnet import STAGES, resnet34

__all__ = ['BACKBONES', 'LOCAL_SCALE', 'DescriptorNet', 'ModelConfig', 'area_matrix', 'coordinate_planes',
           'quantize_local', 'weights_hash']

BACKBONES: tuple[str, ...] = ('resnet34',)


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a :class:`DescriptorNet`.

    Attributes:
        backbone: ``resnet34``.
        in_channels: 1 (the BEV as is) or 3 (the BEV repeated, so RGB ImageNet weights fit conv1).
        truncate: last ResNet stage kept: ``layer2`` (default), ``layer3`` or ``layer4``.
        num_clusters: NetVLAD clusters.
        coords: append two coordinate planes (normalised row, column) to the input (CoordConv).
        grid: side of the training-free grid fused into the descriptor (0: none, the paper's network).
        grid_weight: the grid's share of the fused cosine, in (0, 1) (with ``grid`` only).
    """

    backbone: str = 'resnet34'
    in_channels: int = 1
    truncate: str = 'layer2'
    num_clusters: int = 64
    coords: bool = False
    grid: int = 0
    grid_weight: float = 0.0

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            msg = f'backbone must be one of {BACKBONES}, got {self.backbone!r}'
            raise ModelError(msg)
        if self.in_channels not in (1, 3):
            msg = f'in_channels must be 1 or 3, got {self.in_channels!r}'
            raise ModelError(msg)
        if self.truncate not in STAGES:
            msg = f'truncate must be one of {list(STAGES)}, got {self.truncate!r}'
            raise ModelError(msg)
        if not isinstance(self.num_clusters, int) or self.num_clusters < 1:
            msg = f'num_clusters must be a positive integer, got {self.num_clusters!r}'
            raise ModelError(msg)
        if not isinstance(self.coords, bool):
            msg = f'coords must be true or false, got {self.coords!r}'
            raise ModelError(msg)
        if isinstance(self.grid, bool) or not isinstance(self.grid, int) or (self.grid != 0 and self.grid < 2):
            msg = f'grid must be 0 (off) or an integer >= 2, got {self.grid!r}'
            raise ModelError(msg)
        w = self.grid_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w):
            msg = f'grid_weight must be a number, got {w!r}'
            raise ModelError(msg)
        if self.grid and not 0.0 < w < 1.0:
            msg = f'grid_weight must lie in (0, 1) with a grid, got {w!r}'
            raise ModelError(msg)
        if not self.grid and w != 0.0:
            msg = f'grid_weight {w!r} needs a grid (grid >= 2)'
            raise ModelError(msg)

    @property
    def dim(self) -> int:
        return self.num_clusters * STAGES[self.truncate] + self.grid**2

    @property
    def backbone_channels(self) -> int:
        """Input planes of the backbone's conv1: the BEV (1 or 3) plus 2 coordinate planes with ``coords``."""
        return self.in_channels + (2 if self.coords else 0)

    def to_dict(self) -> dict:
        """The config as a dict; ``coords`` and the grid only when on, so the original architecture's dict
        (recorded in old checkpoints and map schemas) is unchanged."""
        d = asdict(self)
        if not self.coords:
            del d['coords']
        if not self.grid:
            del d['grid'], d['grid_weight']
        else:
            d['grid_weight'] = float(d['grid_weight'])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        try:
            return cls(**d)
        except TypeError as err:
            msg = f'bad model config {d}: {err}'
            raise ModelError(msg) from None


def coordinate_planes(batch: int, rows: int, cols: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """[batch, 2, rows, cols]: plane 0 the row, plane 1 the column of each cell, both scaled to -1..1."""
    r = torch.linspace(-1.0, 1.0, rows, dtype=dtype)[:, None].expand(rows, cols)
    c = torch.linspace(-1.0, 1.0, cols, dtype=dtype)[None, :].expand(rows, cols)
    return torch.stack([r, c])[None].expand(batch, 2, rows, cols)


def area_matrix(size_in: int, size_out: int) -> np.ndarray:
    """float64 [size_out, size_in]: each output cell the area-weighted mean of the input cells it covers
    (``cv2.resize(..., INTER_AREA)`` when shrinking, as one linear map per axis)."""
    if size_out > size_in:
        msg = f'the grid ({size_out}) must not be finer than the BEV ({size_in})'
        raise ModelError(msg)
    scale = size_in / size_out
    a = np.zeros((size_out, size_in))
    for i in range(size_out):
        lo, hi = i * scale, (i + 1) * scale
        for j in range(math.floor(lo), min(size_in, math.ceil(hi))):
            a[i, j] = (min(hi, j + 1) - max(lo, j)) / scale
    return a


def weights_hash(model: nn.Module) -> str:
    """sha256 hex over the state dict (names, dtypes, shapes, values): equal weights, equal hash.

    A fused model (``grid``) also hashes its grid settings, so it never shares a hash with the plain
    network whose weights it holds."""
    h = hashlib.sha256()
    config = getattr(model, 'config', None)
    if getattr(config, 'grid', 0):
        h.update(f'grid|{config.grid}|{float(config.grid_weight)!r}|'.encode())
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f'{name}|{t.dtype}|{tuple(t.shape)}|'.encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


#: int8 steps of a unit-normalised local feature (:func:`quantize_local`)
LOCAL_SCALE = 127


def quantize_local(features: torch.Tensor) -> np.ndarray:
    """int8 [B, rows, cols, C] of a backbone map [B, C, rows, cols]: each cell unit-normalised, times
    :data:`LOCAL_SCALE`, rounded (a cosine of two stored cells is off by about 1e-3 at most)."""
    f = torch.nn.functional.normalize(features.float(), dim=1).permute(0, 2, 3, 1)
    return torch.round(f * LOCAL_SCALE).clamp_(-LOCAL_SCALE, LOCAL_SCALE).to(torch.int8).numpy()


class DescriptorNet(nn.Module):
    """forward: float32 [B, 1, H, W] BEV -> float32 [B, dim] L2-normalised (``dim = num_clusters * C``).

    Also a :class:`~i2p_rec_core.model.base.Describer`: ``describe(numpy [B, H, W]) -> numpy [B, dim]``.
    """

    kind = 'netvlad'

    def __init__(self, config: ModelConfig | None = None, bev_config: BevConfig | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        self.bev_config = bev_config or BevConfig()
        self.backbone = resnet34(self.config.backbone_channels, self.config.truncate)
        self.netvlad = NetVLAD(self.config.num_clusters, self.backbone.out_channels)
        if self.config.grid:
            g = self.config.grid
            # not persistent: the state dict (and so old checkpoints' loading) is the network's alone
            self.register_buffer('grid_rows', torch.from_numpy(area_matrix(self.bev_config.shape[0], g)).float(),
                                 persistent=False)
            self.register_buffer('grid_cols', torch.from_numpy(area_matrix(self.bev_config.shape[1], g)).float(),
                                 persistent=False)

    @property
    def dim(self) -> int:
        return self.netvlad.out_dim + self.config.grid**2

    def grid_descriptor(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 1, H, W] BEV -> [B, grid**2]: the training-free descriptor (area mean, mean removed, unit norm;
        an empty BEV gives the zero vector)."""
        g = (self.grid_rows @ x[:, 0] @ self.grid_cols.T).flatten(1)
        g = g - g.mean(dim=1, keepdim=True)
        return g / g.norm(dim=1, keepdim=True).clamp_min(1e-12)  # a zero grid stays zero

    def local_features(self, x: torch.Tensor) -> torch.Tensor:
        """[B, 1, H, W] -> [B, C, H/s, W/s] backbone features."""
        if x.ndim != 4 or x.shape[1] != 1:
            msg = f'DescriptorNet expects [B, 1, H, W] BEV tensors, got {tuple(x.shape)}'
            raise ModelError(msg)
        if self.config.in_channels == 3:
            x = x.expand(-1, 3, -1, -1)
        if self.config.coords:
            x = torch.cat([x, coordinate_planes(x.shape[0], x.shape[2], x.shape[3], x.dtype)], dim=1)
        return self.backbone(x)

    @torch.no_grad()
    def load_from(self, other: DescriptorNet) -> None:
        """Start from another DescriptorNet's weights (fine-tuning), which may lack ``coords`` (and may have
        other grid settings: the grid has no weights).

        Every tensor is copied; a conv1 with fewer input planes fills the first ones and the coordinate
        planes get zero weights, so the new network computes exactly what ``other`` does until training
        moves them. Anything else that differs (stage, clusters, channels) is a ModelError.
        """
        a, b = self.config, other.config
        if (a.backbone, a.in_channels, a.truncate, a.num_clusters) != (b.backbone, b.in_channels, b.truncate,
                                                                      b.num_clusters) or (b.coords and not a.coords):
            msg = f'cannot start a {a} network from a {b} one'
            raise ModelError(msg)
        own = self.state_dict()
        src = other.state_dict()
        w = src['backbone.conv1.weight']
        if w.shape != own['backbone.conv1.weight'].shape:
            full = torch.zeros_like(own['backbone.conv1.weight'])
            full[:, : w.shape[1]] = w
            src = {**src, 'backbone.conv1.weight': full}
        self.load_state_dict(src, strict=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._describe(x, self.local_features(x))

    def _describe(self, x: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        v = self.netvlad(features)
        if not self.config.grid:
            return v
        w = self.config.grid_weight
        return torch.cat([self.grid_descriptor(x) * math.sqrt(w), v * math.sqrt(1.0 - w)], dim=1)

    @torch.no_grad()
    def init_netvlad(
        self, bevs: np.ndarray | torch.Tensor, per_image: int = 100, batch_size: int = 32, seed: int = 0,
    ) -> None:
        """k-means (FAISS) the NetVLAD centres over local features of sample BEVs (float32 [B, H, W]).

        ``per_image`` feature vectors are drawn (seeded) from each image's map.
        """
        b = torch.as_tensor(check_bevs(np.asarray(bevs), self.bev_config))
        was_training = self.training
        self.eval()
        rng = np.random.default_rng(seed)
        samples = []
        try:
            for s in range(0, len(b), batch_size):
                f = self.local_features(b[s:s + batch_size, None]).flatten(2).transpose(1, 2).numpy()
                for img in f:
                    take = rng.choice(len(img), min(per_image, len(img)), replace=False)
                    samples.append(img[np.sort(take)])
        finally:
            self.train(was_training)
        self.netvlad.init_centroids(np.concatenate(samples), seed=seed)

    def describe(self, bevs: np.ndarray, batch_size: int = 64) -> np.ndarray:
        """float32 [B, dim] of float32 [B, rows, cols] BEVs (eval mode; the train/eval state is restored)."""
        return self._batches(bevs, batch_size, with_local=False)[0]

    def describe_local(self, bevs: np.ndarray, batch_size: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """(float32 [B, dim] descriptors, int8 [B, h, w, channels] local features) of float32 [B, rows, cols]
        BEVs, from one pass: the descriptors equal :meth:`describe`'s; the local features are the backbone's
        map (h x w cells, 16 x 16 for a 125 x 125 BEV), each cell unit-normalised and stored as ``round(127 x)``
        (:func:`quantize_local`), for the re-ranking by local-feature matches
        (:mod:`i2p_rec_core.retrieval.rerank`)."""
        return self._batches(bevs, batch_size, with_local=True)

    @torch.inference_mode()
    def _batches(self, bevs: np.ndarray, batch_size: int, with_local: bool) -> tuple[np.ndarray, np.ndarray | None]:
        b = torch.from_numpy(np.ascontiguousarray(check_bevs(bevs, self.bev_config)))
        was_training = self.training
        self.eval()
        desc, local = [], []
        try:
            for s in range(0, len(b), batch_size):
                x = b[s:s + batch_size, None]
                f = self.local_features(x)
                desc.append(self._describe(x, f))
                if with_local:
                    local.append(quantize_local(f))
        finally:
            self.train(was_training)
        return torch.cat(desc).numpy().astype(np.float32, copy=False), np.concatenate(local) if with_local else None

    def identity(self) -> dict:
        return {
            'kind': self.kind,
            'config': self.config.to_dict(),
            'model_hash': weights_hash(self),
            'bev': self.bev_config.to_dict(),
        }
