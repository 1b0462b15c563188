"""The paper's "-Points" baseline: PointNetVLAD (PointNet + NetVLAD) on a fixed number of sampled points.

Same job as :class:`~i2p_rec_core.model.descriptor.DescriptorNet`, but on point sets instead of BEV
images: float32 [B, P, 3] BEV-frame points (x right, y forward, z up; metres) -> [B, D] L2-normalised.
Both modalities give it the same kind of input (a recovered camera cloud or a LiDAR scan, window- and
frustum-cropped, thinned on a 0.4 m voxel grid and sampled to P points, see
:func:`i2p_rec_core.jobs.train.sample_points`).

Layout after Uy & Lee (PointNetVLAD, CVPR 2018): a shared per-point MLP (1x1 convolutions with
batch norm and ReLU) gives local features, the project's NetVLAD layer pools them. Differences, for a
2-core CPU: no input/feature transform nets (T-Net), a narrower MLP (64-64-128-128 instead of
64-64-64-128-1024) and no final fully-connected compression, so the descriptor has the BEV model's
dimension (64 clusters x 128 = 8192) and both are searched alike.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..bev import BevConfig
from ..errors import ModelError
from ..io import Checkpoint, read_checkpoint, write_checkpoint
from .netvlad import NetVLAD

__all__ = ['PointNetVLAD', 'PointNetVLADConfig', 'load_pointnetvlad', 'save_pointnetvlad']

_KIND = 'pointnetvlad'


@dataclass(frozen=True)
class PointNetVLADConfig:
    """Per-point MLP widths, NetVLAD clusters and the point count the model is trained with."""

    mlp: tuple[int, ...] = (64, 64, 128, 128)
    num_clusters: int = 64
    num_points: int = 2048

    def __post_init__(self) -> None:
        object.__setattr__(self, 'mlp', tuple(int(c) for c in self.mlp))
        if not self.mlp or min(self.mlp) < 1 or self.num_clusters < 1 or self.num_points < 1:
            msg = f'bad PointNetVLAD config {self}'
            raise ModelError(msg)


class PointNetVLAD(nn.Module):
    """float32 [B, P, 3] points -> float32 [B, num_clusters * mlp[-1]] L2-normalised descriptors."""

    kind = _KIND

    def __init__(self, config: PointNetVLADConfig | None = None, bev_config: BevConfig | None = None) -> None:
        super().__init__()
        self.config = config or PointNetVLADConfig()
        self.bev_config = bev_config or BevConfig()
        layers: list[nn.Module] = []
        cin = 3
        for c in self.config.mlp:
            layers += [nn.Conv1d(cin, c, 1, bias=False), nn.BatchNorm1d(c), nn.ReLU(inplace=True)]
            cin = c
        self.mlp = nn.Sequential(*layers)
        self.netvlad = NetVLAD(num_clusters=self.config.num_clusters, dim=cin)
        self.dim = self.config.num_clusters * cin
        b = self.bev_config
        # Window centre and half-size: inputs scaled to about [-1, 1] on each axis.
        self.register_buffer('centre', torch.tensor([(b.x_min + b.x_max) / 2, (b.y_min + b.y_max) / 2,
                                                     (b.z_min + b.z_max) / 2], dtype=torch.float32))
        self.register_buffer('scale', torch.tensor([(b.x_max - b.x_min) / 2, (b.y_max - b.y_min) / 2,
                                                    (b.z_max - b.z_min) / 2], dtype=torch.float32))

    def local_features(self, points: torch.Tensor) -> torch.Tensor:
        """float32 [B, C, P, 1] per-point features (NetVLAD's [B, C, H, W] layout)."""
        if points.ndim != 3 or points.shape[-1] != 3:
            msg = f'PointNetVLAD takes [B, P, 3] points, got {tuple(points.shape)}'
            raise ModelError(msg)
        x = ((points - self.centre) / self.scale).transpose(1, 2)  # [B, 3, P]
        return self.mlp(x).unsqueeze(-1)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.netvlad(self.local_features(points))

    @torch.no_grad()
    def init_netvlad(self, sample_points: np.ndarray, max_features: int = 20000, seed: int = 0) -> None:
        """NetVLAD centres by k-means over the local features of float [B, P, 3] sample point sets."""
        was = self.training
        self.eval()
        f = self.local_features(torch.as_tensor(np.asarray(sample_points, dtype=np.float32)))
        f = f.squeeze(-1).permute(0, 2, 1).reshape(-1, f.shape[1]).numpy()
        rng = np.random.default_rng(seed)
        if len(f) > max_features:
            f = f[rng.choice(len(f), max_features, replace=False)]
        self.netvlad.init_centroids(f)
        self.train(was)

    @torch.no_grad()
    def describe_points(self, points: np.ndarray, batch: int = 64) -> np.ndarray:
        """float32 [B, D] descriptors of float [B, P, 3] point sets (eval mode)."""
        was = self.training
        self.eval()
        out = [self(torch.as_tensor(np.asarray(points[i:i + batch], dtype=np.float32))).numpy()
               for i in range(0, len(points), batch)]
        self.train(was)
        return np.concatenate(out) if out else np.zeros((0, self.dim), np.float32)


def save_pointnetvlad(path: str | Path, model: PointNetVLAD, extra: dict | None = None) -> None:
    """One file in the checkpoint envelope (kind ``pointnetvlad``): model and BEV config, weights, ``extra``."""
    write_checkpoint(path, Checkpoint(_KIND, asdict(model.config), model.state_dict(), model.bev_config.to_dict(),
                                      dict(extra or {})))


def load_pointnetvlad(path: str | Path) -> tuple[PointNetVLAD, dict]:
    """(model in eval mode, extra) from a file of :func:`save_pointnetvlad`; every field checked."""
    path = Path(path)
    ck = read_checkpoint(path, _KIND)
    try:
        config = PointNetVLADConfig(**ck.config)
        model = PointNetVLAD(config, BevConfig.from_dict(ck.bev))
        model.load_state_dict(ck.state_dict, strict=True)
    except (KeyError, TypeError, RuntimeError) as err:
        msg = f'{path}: PointNetVLAD weights do not fit the stored config ({str(err)[:200]})'
        raise ModelError(msg) from None
    model.eval()
    return model, dict(ck.extra)
