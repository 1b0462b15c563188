"""NetVLAD pooling (Arandjelovic et al., CVPR 2016): local features -> one L2-normalised global vector.

Each local feature ``x`` (L2-normalised over channels) is softly assigned to cluster ``k`` with
``softmax_k(-alpha * |x - c_k|^2)`` = ``softmax_k(2 alpha c_k.x - alpha |c_k|^2)``, a 1x1 convolution.
The assignment-weighted residuals ``sum a_k(x) (x - c_k)`` are normalised per cluster (intra-
normalisation), flattened (``K * C``) and L2-normalised. Sums run over positions, so the result
does not depend on their order.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import ModelError

__all__ = ['NetVLAD']


class NetVLAD(nn.Module):
    """forward: float32 [B, dim, H, W] local features -> [B, num_clusters * dim], L2-normalised."""

    def __init__(self, num_clusters: int = 64, dim: int = 128, alpha: float = 100.0) -> None:
        super().__init__()
        if num_clusters < 1 or dim < 1:
            msg = f'NetVLAD needs num_clusters >= 1 and dim >= 1, got {num_clusters}, {dim}'
            raise ModelError(msg)
        self.num_clusters = num_clusters
        self.dim = dim
        self.conv = nn.Conv2d(dim, num_clusters, kernel_size=1, bias=True)
        self.centroids = nn.Parameter(torch.rand(num_clusters, dim))
        self._set_assignment(alpha)

    @property
    def out_dim(self) -> int:
        return self.num_clusters * self.dim

    def _set_assignment(self, alpha: float) -> None:
        """Assignment conv from the centres: weight 2 alpha c_k, bias -alpha |c_k|^2 (then trained freely)."""
        with torch.no_grad():
            c = self.centroids.detach()
            self.conv.weight.copy_((2.0 * alpha * c)[:, :, None, None])
            self.conv.bias.copy_(-alpha * (c * c).sum(dim=1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c = x.shape[:2]
        if c != self.dim:
            msg = f'NetVLAD expects {self.dim} feature channels, got {c}'
            raise ModelError(msg)
        x = F.normalize(x, p=2, dim=1)
        assign = F.softmax(self.conv(x).flatten(2), dim=1)  # [B, K, N]
        feats = x.flatten(2)  # [B, C, N]
        vlad = torch.bmm(assign, feats.transpose(1, 2)) - assign.sum(dim=2).unsqueeze(2) * self.centroids
        vlad = F.normalize(vlad, p=2, dim=2)  # intra-normalisation
        return F.normalize(vlad.reshape(b, -1), p=2, dim=1)

    def init_centroids(self, local_features: np.ndarray | torch.Tensor, seed: int = 0, niter: int = 25) -> None:
        """Set the centres by FAISS k-means over local features, and the assignment sharpness from them.

        Args:
            local_features: float [M, dim] samples (or [B, dim, H, W] feature maps), M >= num_clusters;
                they are L2-normalised first, as in ``forward``.

        ``alpha`` is chosen so that, on average over the samples, the second-nearest centre gets
        1 % of the nearest one's assignment weight: ``alpha = ln(100) / mean(d2_second - d2_first)``.
        """
        import faiss

        f = local_features.detach().cpu().numpy() if isinstance(local_features, torch.Tensor) else local_features
        f = np.asarray(f, dtype=np.float32)
        if f.ndim == 4:
            f = f.transpose(0, 2, 3, 1).reshape(-1, f.shape[1])
        if f.ndim != 2 or f.shape[1] != self.dim:
            msg = f'local features must be [M, {self.dim}] or [B, {self.dim}, H, W], got {f.shape}'
            raise ModelError(msg)
        if len(f) < self.num_clusters:
            msg = f'k-means needs at least {self.num_clusters} local features, got {len(f)}'
            raise ModelError(msg)
        f = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
        f = np.ascontiguousarray(f)
        # FAISS warns below 39 points a cluster; a small sample still makes a usable init.
        km = faiss.Kmeans(self.dim, self.num_clusters, niter=niter, seed=seed, verbose=False,
                          min_points_per_centroid=1)
        km.train(f)
        centres = km.centroids.astype(np.float32)
        index = faiss.IndexFlatL2(self.dim)
        index.add(centres)
        d2, _ = index.search(f, min(2, self.num_clusters))
        gap = float(np.mean(d2[:, 1] - d2[:, 0])) if self.num_clusters > 1 else 0.0
        alpha = math.log(100.0) / gap if gap > 1e-12 else 100.0
        with torch.no_grad():
            self.centroids.copy_(torch.from_numpy(centres))
        self._set_assignment(alpha)
