"""Re-ranking by local-feature matches: which of the first candidates is the place.

The global descriptor finds the right place among its first few candidates far more often than first
(the fused v7 describer, a drive the other way on validation: recall@10 0.91, recall@1 0.80). The
full-resolution BEV cosine is a poor judge between places some metres apart (docs/design.md, "A wider
BEV check"). The network's own local features are a better one: the query's backbone map (16 x 16
cells of 128 channels for a 125 x 125 BEV, each about 3.2 m square) against each candidate's, scored
by the number of mutual nearest neighbours between the two sets of cells, as Patch-NetVLAD re-ranks
(Hausler et al., CVPR 2021). The candidate with the most mutual matches becomes the top-1; the others
keep their order, and the BEV check then refines the position around the new top-1.

The map stores each row's local features (int8, :func:`i2p_rec_core.model.descriptor.quantize_local`),
written from the same pass as its descriptor, and the query's come from its own describe pass: a query
pays only for k small matrix products.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError

__all__ = ['mutual_matches', 'rerank_by_matches']


def mutual_matches(query: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """int64 [M]: how many cells of the query and of each candidate are each other's nearest neighbour.

    Args:
        query: [P, C] local features (int8 or float; each cell a unit vector up to a common scale).
        candidates: [M, P', C] the candidates' local features, the same scale.
    """
    q = np.asarray(query, dtype=np.float32)
    c = np.asarray(candidates, dtype=np.float32)
    if q.ndim != 2 or c.ndim != 3 or c.shape[2] != q.shape[1]:
        msg = f'local features {list(q.shape)} and candidates {list(c.shape)} do not fit ([P, C] and [M, P, C])'
        raise ConfigError(msg)
    if len(c) == 0 or len(q) == 0:
        return np.zeros(len(c), dtype=np.int64)
    sim = c @ q.T  # [M, P', P]: candidate cell x query cell
    best_c = sim.argmax(axis=1)  # [M, P]: each query cell's nearest candidate cell
    best_q = sim.argmax(axis=2)  # [M, P']: each candidate cell's nearest query cell
    back = np.take_along_axis(best_q, best_c, axis=1)  # [M, P]
    return (back == np.arange(len(q))[None]).sum(axis=1).astype(np.int64)


def rerank_by_matches(ranked: np.ndarray, query_local: np.ndarray, map_local: np.ndarray, k: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """One query's ranking with the best-matched of its first ``k`` rows moved to the front.

    Args:
        ranked: int [K] map rows best first (-1 pads at the end).
        query_local: [P, C] the query's local features.  map_local: [N, P, C] the map's (memory-mapped is fine).
        k: how many of the first rows compete (< 2 = no re-ranking).
    Returns:
        (int64 [K] the new ranking, int64 [min(k, valid rows)] the mutual matches of the competing rows, in
        their old order). Ties go to the earlier row (the descriptor's order).
    """
    out = np.array(ranked, dtype=np.int64, copy=True)
    if out.ndim != 1:
        msg = f'a ranking must be one row of map rows, got {list(out.shape)}'
        raise ConfigError(msg)
    top = out[:max(int(k), 0)]
    top = top[top >= 0]
    if len(top) < 2:
        return out, np.zeros(len(top), dtype=np.int64)
    scores = mutual_matches(query_local, np.asarray(map_local[top]))
    best = int(np.argmax(scores))  # the first of the highest
    if best:
        out[:best + 1] = np.r_[top[best], top[:best]]
    return out, scores
