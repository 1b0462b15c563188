"""An ensemble of describers, each of its own BEV window: one place, asked in several ways.

The distance of a query to a map row is the share-weighted sum of its members' squared distances: the
descriptor is the members' unit descriptors concatenated, each scaled by the square root of its share
(shares sum to 1), so it stays unit-norm and the search, the index and the confidence are those of any
describer. Each member reads the BEV of its own window (``BevConfig``: a window may cut the ground, say), so a
BEV input is ``[B, W, rows, cols]``, one image per member window in order (:attr:`EnsembleDescriber.windows`); the
first member is the primary: its window is the map's stored BEVs (the BEV check's), the frame gate's and the
result's, and its local features, if it has them, are the re-ranking's.

An ensemble file (checkpoint kind ``ensemble``, :func:`save_ensemble` / :func:`load_ensemble`) names its members'
files relative to its own directory with their weights hashes and windows, and holds no weights of its own.
Why the default is one: docs/design.md, "Two describers, two windows".
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from functools import partial
from pathlib import Path

import numpy as np

from ..bev import BevConfig
from ..errors import ConfigError, ModelError
from ..io import Checkpoint, read_checkpoint, write_checkpoint
from .base import Describer, config_hash, has_local_features

__all__ = ['EnsembleDescriber', 'describer_windows', 'load_ensemble', 'save_ensemble']

KIND = 'ensemble'


def describer_windows(describer: Describer) -> tuple[BevConfig, ...]:
    """The BEV windows a describer reads, in order: an ensemble's members', any other describer's one."""
    return tuple(getattr(describer, 'windows', None) or (describer.bev_config,))


class EnsembleDescriber:
    """Members (describers) and their shares of the distance (each > 0, summing to 1); with ``pool`` (an executor)
    the members after the first describe on its threads while the calling thread describes the first (worth it
    only for members that release the GIL: :mod:`.runtime`)."""

    kind = KIND

    def __init__(self, members: Sequence[Describer], shares: Sequence[float], pool: Executor | None = None) -> None:
        members, shares = list(members), [float(s) for s in shares]
        if len(members) < 2 or len(members) != len(shares):
            msg = f'an ensemble needs two or more members with one share each, got {len(members)} and {len(shares)}'
            raise ConfigError(msg)
        if any(not (math.isfinite(s) and s > 0) for s in shares) or abs(sum(shares) - 1.0) > 1e-6:
            msg = f'ensemble shares must be > 0 and sum to 1, got {shares}'
            raise ConfigError(msg)
        for m in members:
            if getattr(m, 'kind', None) == KIND:
                msg = 'an ensemble member cannot be an ensemble'
                raise ConfigError(msg)
        shape = members[0].bev_config.shape
        for m in members[1:]:
            if m.bev_config.shape != shape:
                msg = f'ensemble members must share the BEV image size: {shape} vs {m.bev_config.shape}'
                raise ConfigError(msg)
        self.members = members
        self.shares = shares
        self._scale = [math.sqrt(s) for s in shares]
        self._pool = pool  # runs the other members while this thread runs the primary (see _join)
        if has_local_features(members[0]):
            self.describe_local = self._describe_local

    @property
    def bev_config(self) -> BevConfig:
        """The primary member's window (the map's stored BEVs, the check's and the gate's)."""
        return self.members[0].bev_config

    @property
    def windows(self) -> tuple[BevConfig, ...]:
        return tuple(m.bev_config for m in self.members)

    @property
    def dim(self) -> int:
        return sum(m.dim for m in self.members)

    def __repr__(self) -> str:
        parts = ', '.join(f'{m.kind} {m.identity()["model_hash"][:12]} x {s:g}' for m, s in zip(self.members,
                                                                                             self.shares))
        return f'EnsembleDescriber({parts})'

    def _split(self, bevs: np.ndarray) -> np.ndarray:
        b = np.asarray(bevs)
        n = len(self.members)
        if b.ndim != 4 or b.shape[1] != n:
            msg = (f'an ensemble of {n} windows describes float32 [B, {n}, rows, cols] BEVs (one per window), '
                   f'got shape {list(b.shape)}')
            raise ConfigError(msg)
        return b

    def describe(self, bevs: np.ndarray) -> np.ndarray:
        """float32 [B, dim] of float32 [B, W, rows, cols] BEVs (W = one per member window)."""
        b = self._split(bevs)
        others = self._start_others(b)
        return self._join(self.members[0].describe(np.ascontiguousarray(b[:, 0])), others)

    def _describe_local(self, bevs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(descriptors, the primary member's local features), from one pass of each member."""
        b = self._split(bevs)
        others = self._start_others(b)
        d0, local = self.members[0].describe_local(np.ascontiguousarray(b[:, 0]))
        return self._join(d0, others), local

    def _start_others(self, b: np.ndarray) -> list[Callable[[], np.ndarray]]:
        """What gives each other member's descriptors of its window of ``b``: with a pool they are already being
        described on its threads while this one runs the primary, else each is described when asked."""
        jobs = [(m, np.ascontiguousarray(b[:, i])) for i, m in enumerate(self.members) if i > 0]
        if self._pool is None:
            return [partial(m.describe, x) for m, x in jobs]
        return [self._pool.submit(m.describe, x).result for m, x in jobs]

    def _join(self, first: np.ndarray, others: list[Callable[[], np.ndarray]]) -> np.ndarray:
        """The primary member's descriptors ``first`` and the other members', each scaled by the square root of
        its share, side by side."""
        parts = [first * self._scale[0]] + [get() * self._scale[i] for i, get in enumerate(others, start=1)]
        return np.concatenate(parts, axis=1).astype(np.float32)

    def identity(self) -> dict:
        config = {'members': [m.identity() for m in self.members], 'shares': self.shares}
        return {'kind': KIND, 'config': config, 'model_hash': config_hash(config), 'bev': self.bev_config.to_dict()}


def save_ensemble(path: str | Path, members: Sequence[str | Path], shares: Sequence[float]) -> Path:
    """Write an ensemble file (atomically) naming ``members`` (descriptor checkpoint files) and their shares.

    Each member is recorded by its path relative to the ensemble file's directory, its weights hash and its
    window, so the files travel together and a changed member is refused at load time."""
    from .checkpoint import load_checkpoint

    path = Path(path)
    loaded = [load_checkpoint(m)[0] for m in members]
    EnsembleDescriber(loaded, shares)  # the same checks as at load time, before anything is written
    base = path.resolve().parent
    records = []
    for file, model in zip(members, loaded):
        rel = Path(os.path.relpath(Path(file).resolve(), base))
        ident = model.identity()
        records.append({'file': rel.as_posix(), 'model_hash': ident['model_hash'], 'bev': ident['bev']})
    config = {'members': records, 'shares': [float(s) for s in shares]}
    return write_checkpoint(path, Checkpoint(KIND, config, {}, loaded[0].bev_config.to_dict(), {}))


def load_ensemble(path: str | Path) -> EnsembleDescriber:
    """The ensemble a file names, its members loaded from beside it and checked against their records."""
    from .checkpoint import load_checkpoint

    path = Path(path)
    ck = read_checkpoint(path, KIND)
    records, shares = ck.config.get('members'), ck.config.get('shares')
    if not isinstance(records, list) or not isinstance(shares, list) or len(records) != len(shares) or not all(
            isinstance(r, dict) and isinstance(r.get('file'), str) for r in records):
        msg = f'{path}: an ensemble file needs members [{{file, model_hash, bev}}] and one share each'
        raise ModelError(msg)
    members = []
    for r in records:
        file = path.resolve().parent / r['file']
        try:
            model, _ = load_checkpoint(file)
        except ModelError as err:
            msg = f'{path}: member {r["file"]}: {err}'
            raise ModelError(msg) from None
        ident = model.identity()
        for key in ('model_hash', 'bev'):
            if ident[key] != r.get(key):
                msg = (f'{path}: member {r["file"]} is not the file the ensemble was made of ({key} '
                       f'{str(ident[key])[:40]} vs {str(r.get(key))[:40]})')
                raise ModelError(msg)
        members.append(model)
    try:
        return EnsembleDescriber(members, shares)
    except ConfigError as err:
        msg = f'{path}: {err}'
        raise ModelError(msg) from None
