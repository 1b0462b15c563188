"""A descriptor that needs no training: the BEV down-sampled, mean-removed and L2-normalised.

The BEV is already log-scaled (see :mod:`i2p_rec_core.bev`); area down-sampling to ``size x size``
averages each cell block, so one-cell misalignments between the stereo and the LiDAR cloud
mostly vanish. Removing the mean makes the cosine compare *where* the structure is, not how much
of it there is. Measured on the shared KITTI sample (51 frames, frustum crop, SGBM queries):
32x32 picks the exact same-time scan for 0.90 of the frames and one within 3 m for all of them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from ..bev import BevConfig
from ..errors import ConfigError
from .base import check_bevs, config_hash

__all__ = ['TrainingFreeConfig', 'TrainingFreeDescriptor', 'center_and_normalize']

#: bump when the computation changes, so maps built with the old one are refused
_VERSION = 1


def center_and_normalize(x: np.ndarray) -> np.ndarray:
    """float32 [N, D] rows, in place: mean removed, L2-normalised; an all-constant row becomes zero."""
    x -= x.mean(axis=1, keepdims=True)
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    # An empty BEV has no structure: it stays the zero vector (equally far from every map scan).
    np.divide(x, norm, out=x, where=norm > 0)
    return x


@dataclass(frozen=True)
class TrainingFreeConfig:
    """Output grid side (descriptor dimension ``size * size``)."""

    size: int = 32

    def __post_init__(self) -> None:
        if not isinstance(self.size, int) or self.size < 2:
            msg = f'training-free descriptor size must be an integer >= 2, got {self.size!r}'
            raise ConfigError(msg)


class TrainingFreeDescriptor:
    """``describe(bevs float32 [B, rows, cols]) -> float32 [B, size*size]``, deterministic, numpy + OpenCV."""

    kind = 'training-free'

    def __init__(self, config: TrainingFreeConfig | None = None, bev_config: BevConfig | None = None) -> None:
        self.config = config or TrainingFreeConfig()
        self.bev_config = bev_config or BevConfig()
        self.dim = self.config.size**2

    def __repr__(self) -> str:
        return f'TrainingFreeDescriptor(size={self.config.size}, dim={self.dim})'

    def describe(self, bevs: np.ndarray) -> np.ndarray:
        b = check_bevs(bevs, self.bev_config)
        s = self.config.size
        out = np.empty((len(b), s * s), dtype=np.float32)
        for i, img in enumerate(b):
            out[i] = cv2.resize(img, (s, s), interpolation=cv2.INTER_AREA).ravel()
        return center_and_normalize(out)

    def identity(self) -> dict:
        config = {**asdict(self.config), 'version': _VERSION}
        return {
            'kind': self.kind,
            'config': config,
            'model_hash': config_hash({'kind': self.kind, **config}),
            'bev': self.bev_config.to_dict(),
        }

    @classmethod
    def from_identity(cls, identity: dict) -> TrainingFreeDescriptor:
        """The describer a map's schema names (raises ConfigError when it is not a training-free one we know)."""
        config = dict(identity.get('config') or {})
        version = config.pop('version', None)
        if identity.get('kind') != cls.kind or version != _VERSION:
            msg = (f'describer {identity.get("kind")!r} version {version} is not the training-free '
                   f'descriptor version {_VERSION} this code computes')
            raise ConfigError(msg)
        try:
            tf = TrainingFreeConfig(**config)
        except TypeError as err:
            msg = f'bad training-free descriptor config {config}: {err}'
            raise ConfigError(msg) from None
        return cls(tf, BevConfig.from_dict(identity.get('bev') or {}))
