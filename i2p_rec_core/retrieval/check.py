"""The BEV check: re-rank the retrieved scans around the top-1 by full-resolution BEV similarity.

The global descriptors find the *place*; among map scans a metre apart they often pick a neighbour
of the right one, because nothing in them is finer than a few cells. The check compares the query
BEV with each candidate's stored LiDAR BEV at full resolution (0.4 m cells): both images
mean-removed and L2-normalised, score = their cosine. Only candidates among the first ``k`` that lie
within ``radius_m`` of the top-1's map position are re-ordered, so the answer moves by at most
``radius_m``: the check refines the place the retrieval found, it does not pick another one.

Chosen on dense validation only (synthetic towns 79 and 77, every frame, about 1.1 m between map
scans; see MODEL_CARD.md): with the shipped fused model, same-time exact-scan recall@1 went from
0.756 to 0.870 (town 79) and 0.887 to 0.947 (town 77), revisit recall@1 from 0.949 to 0.948.
Blurred, masked, shifted, binary and square-root variants all did worse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..model.training_free import center_and_normalize
from .rerank import MIN_LEAD

__all__ = ['VerifyConfig', 'bev_features', 'shifted_cosines', 'verify_ranking']


@dataclass(frozen=True)
class VerifyConfig:
    """``k``: how many of the retrieved scans are checked (0 or 1 = no check); ``radius_m``: only those
    within this distance of the top-1's map position can take its place; ``rerank_k``: the re-ranking by
    local-feature matches that runs before the check."""

    k: int = 10
    radius_m: float = 5.0
    #: also try the query BEV shifted by up to this many metres in x and y (0 = aligned only): the score is
    #: the best cosine over the shifts, found by FFT cross-correlation
    shift_m: float = 0.0
    #: before the check, the top-1 is chosen among the first ``rerank_k`` by local-feature matches
    #: (:mod:`i2p_rec_core.retrieval.rerank`; 0 or 1 = off; it runs only on maps that store local features)
    rerank_k: int = 10
    #: the re-ranking moves the top-1 only to a candidate with at least this many more matches than it
    rerank_lead: int = MIN_LEAD
    #: the re-ranking scores a candidate by its matches less this many times its descriptor distance (0 = the
    #: matches alone; :func:`~i2p_rec_core.retrieval.rerank.rerank_by_matches`)
    rerank_weight: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.k, int) or isinstance(self.k, bool) or self.k < 0:
            msg = f'BEV check k must be an integer >= 0, got {self.k!r}'
            raise ConfigError(msg)
        if not (self.radius_m >= 0):  # inf: every checked candidate may take the top-1's place
            msg = f'BEV check radius must be a number of metres >= 0 (inf allowed), got {self.radius_m!r}'
            raise ConfigError(msg)
        if not isinstance(self.rerank_k, int) or isinstance(self.rerank_k, bool) or not 0 <= self.rerank_k <= 100:
            msg = f're-ranking k must be an integer 0 to 100, got {self.rerank_k!r}'
            raise ConfigError(msg)
        if not isinstance(self.rerank_lead, int) or isinstance(self.rerank_lead, bool) or self.rerank_lead < 0:
            msg = f're-ranking lead must be an integer >= 0 matches, got {self.rerank_lead!r}'
            raise ConfigError(msg)
        if isinstance(self.rerank_weight, bool) or not (np.isfinite(self.rerank_weight) and self.rerank_weight >= 0):
            msg = (f're-ranking weight must be a number >= 0 (matches per unit of descriptor distance), '
                   f'got {self.rerank_weight!r}')
            raise ConfigError(msg)
        if not np.isfinite(self.shift_m) or not 0 <= self.shift_m <= 20:
            msg = f'BEV check shift must be 0 to 20 m, got {self.shift_m!r}'
            raise ConfigError(msg)

    @property
    def enabled(self) -> bool:
        return self.k > 1


def bev_features(bevs: np.ndarray) -> np.ndarray:
    """float32 [N, rows*cols]: each BEV flattened, mean-removed, L2-normalised (an empty one stays zero).

    Scale-free, so float BEVs in [0, 1] and their uint8 copies give the same cosines up to rounding.
    """
    b = np.asarray(bevs)
    return center_and_normalize(b.reshape(len(b), -1).astype(np.float32))


def shifted_cosines(query: np.ndarray, candidates: np.ndarray, shift_cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Best cosine of each candidate BEV with the query BEV shifted by up to ``shift_cells`` cells each way.

    Both are mean-removed and L2-normalised over the whole image (as :func:`bev_features`), so the aligned
    cosine (shift 0) is :func:`bev_features`'s; shifted ones count the overlap only. Linear (not circular)
    correlation by zero-padded FFTs.

    Args:
        query: [rows, cols] BEV.  candidates: [M, rows, cols] BEVs.
    Returns:
        (float32 [M] best cosines, int [M, 2] the (row, col) shift of the query that gives them).
    """
    rows, cols = np.shape(query)
    q = bev_features(np.asarray(query)[None])[0].reshape(rows, cols)
    c = bev_features(candidates).reshape(len(candidates), rows, cols)
    if shift_cells <= 0:
        return (c.reshape(len(c), -1) @ q.ravel()).astype(np.float32), np.zeros((len(c), 2), dtype=np.int64)
    size = (rows + shift_cells, cols + shift_cells)
    fq = np.fft.rfft2(q, size)
    fc = np.fft.rfft2(c, size)
    corr = np.fft.irfft2(np.conj(fc) * fq[None], size)  # corr[d] = sum_x c[x] q[x + d], circular over size
    r = np.r_[0:shift_cells + 1, -shift_cells:0] % size[0]
    k = np.r_[0:shift_cells + 1, -shift_cells:0] % size[1]
    window = corr[:, r][:, :, k].reshape(len(c), -1)
    best = np.argmax(window, axis=1)
    shifts = np.stack([np.r_[0:shift_cells + 1, -shift_cells:0][best // len(k)],
                       np.r_[0:shift_cells + 1, -shift_cells:0][best % len(k)]], axis=1)
    return window[np.arange(len(c)), best].astype(np.float32), shifts


def verify_ranking(
    ranked: np.ndarray,
    query_bevs: np.ndarray,
    map_bevs: np.ndarray,
    map_xyz: np.ndarray,
    config: VerifyConfig | None = None,
    cell_m: float = 0.4,
) -> tuple[np.ndarray, np.ndarray]:
    """Re-order each query's first candidates by the BEV check.

    Args:
        ranked: int [Q, K] map rows best first (-1 pads at the end, as :func:`rank_with_mask` gives).
        query_bevs: [Q, rows, cols] query BEVs.  map_bevs: [N, rows, cols] map BEVs (uint8 or float).
        map_xyz: float [N, 3] map positions.
    Returns:
        (int64 [Q, K] the new ranking, float32 [Q, K] the check's cosine of each row, NaN where not checked).
    """
    config = config or VerifyConfig()
    out = np.array(ranked, dtype=np.int64, copy=True)
    if out.ndim != 2 or len(out) != len(query_bevs):
        msg = f'ranking {out.shape} does not fit {len(query_bevs)} query BEVs'
        raise ConfigError(msg)
    if np.shape(query_bevs)[1:] != np.shape(map_bevs)[1:]:
        msg = f'query BEVs {np.shape(query_bevs)[1:]} and map BEVs {np.shape(map_bevs)[1:]} differ in shape'
        raise ConfigError(msg)
    scores = np.full(out.shape, np.nan, dtype=np.float32)
    if not config.enabled or out.shape[1] < 2:
        return out, scores
    xyz = np.asarray(map_xyz, dtype=np.float64)
    k = min(config.k, out.shape[1])
    q = bev_features(query_bevs)
    shift_cells = round(config.shift_m / cell_m) if config.shift_m > 0 else 0
    for i in range(len(out)):
        top = out[i, :k]
        top = top[top >= 0]
        if len(top) == 0:
            continue
        near = np.linalg.norm(xyz[top] - xyz[top[0]], axis=1) <= config.radius_m
        cand = top[near]
        if shift_cells:
            s, _ = shifted_cosines(np.asarray(query_bevs[i]), np.asarray(map_bevs[cand]), shift_cells)
        else:
            s = bev_features(map_bevs[cand]) @ q[i]
        order = np.argsort(-s, kind='stable')
        # Candidates outside the radius keep their places; the checked ones fill the others, best first.
        slots = np.flatnonzero(near)
        out[i, slots] = cand[order]
        scores[i, slots] = s[order]
    return out, scores
