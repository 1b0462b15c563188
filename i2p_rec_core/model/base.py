"""What every describer (BEV image -> global descriptor) offers, and the checks they share. No torch here."""

from __future__ import annotations

import hashlib
import json
from typing import Protocol, runtime_checkable

import numpy as np

from ..bev import BevConfig
from ..errors import ConfigError

__all__ = ['Describer', 'check_bevs', 'config_hash', 'has_local_features', 'identity_mismatch']


@runtime_checkable
class Describer(Protocol):
    """BEV images -> L2-normalised global descriptors."""

    #: 'netvlad' or 'training-free'
    kind: str
    #: descriptor dimension D
    dim: int
    #: the BEV the describer expects (a map and its queries must share it)
    bev_config: BevConfig

    def describe(self, bevs: np.ndarray) -> np.ndarray:
        """float32 [B, D] descriptors of float32 [B, rows, cols] BEV images."""
        ...

    def identity(self) -> dict:
        """What a map's schema records: ``kind``, ``config``, ``model_hash``, ``bev`` (JSON-ready)."""
        ...


def has_local_features(describer: object) -> bool:
    """Whether a describer also gives local features (``describe_local``: a network's), for the re-ranking by
    local-feature matches (:mod:`i2p_rec_core.retrieval.rerank`)."""
    return callable(getattr(describer, 'describe_local', None))


def check_bevs(bevs: np.ndarray, config: BevConfig) -> np.ndarray:
    """float32 [B, rows, cols] of one BEV [rows, cols] or a stack, checked against the BEV config."""
    b = np.asarray(bevs)
    if b.ndim == 2:
        b = b[None]
    if b.ndim != 3 or b.shape[1:] != config.shape:
        msg = f'BEV images must be [B, {config.shape[0]}, {config.shape[1]}] for this describer, got {b.shape}'
        raise ConfigError(msg)
    if not np.all(np.isfinite(b)):
        msg = 'BEV images hold NaN or inf'
        raise ConfigError(msg)
    return b.astype(np.float32, copy=False)


def config_hash(obj: dict) -> str:
    """sha256 hex of a JSON-ready dict, key order independent."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def identity_mismatch(expected: dict, got: dict) -> str | None:
    """A one-line description of how two describer identities differ, or None when they match."""
    for key in ('kind', 'config', 'bev', 'model_hash'):
        a, b = expected.get(key), got.get(key)
        if a != b:
            if isinstance(a, str) and isinstance(b, str) and len(a) > 16:
                a, b = a[:12], b[:12]
            return f'{key}: {a} vs {b}'
    return None
