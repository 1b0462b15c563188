"""Re-ranking by local-feature matches: which of the first candidates is the place.

The global descriptor finds the right place among its first few candidates far more often than first
(the fused v7 describer, a drive the other way on validation: recall@10 0.91, recall@1 0.80). The
full-resolution BEV cosine is a poor judge between places some metres apart (docs/design.md, "A wider
BEV check"). The network's own local features are a better one: the query's backbone map (16 x 16
cells of 128 channels for a 125 x 125 BEV, each about 3.2 m square) against each candidate's, scored
by the mutual nearest neighbours between the two sets of cells that agree on one shift between the
two BEVs (the largest set of matches whose cell offsets lie within :data:`TOLERANCE_CELLS` of a common
one), as Patch-NetVLAD's spatial scoring re-ranks (Hausler et al., CVPR 2021). Counting every mutual
match wherever it lies scores a place seen elsewhere in the image nearly as well as the place itself: on
the real KITTI sample the best of the first 10 led the next by a median of 2 such matches of about 170.
The candidate with the best score becomes the top-1 when it leads the descriptor's own top-1 by at least
:data:`MIN_LEAD` matches; the others keep their order, and the BEV check then refines the position around it.

The map stores each row's local features (int8, :func:`i2p_rec_core.model.descriptor.quantize_local`),
written from the same pass as its descriptor, and the query's come from its own describe pass: a query
pays only for k small matrix products.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError

__all__ = ['MIN_LEAD', 'TOLERANCE_CELLS', 'mutual_matches', 'rerank_by_matches']

#: how far (in cells, 3.2 m each for the default network) a match's offset may lie from the common shift
TOLERANCE_CELLS = 1
#: how many more matches than the descriptor's own top-1 a candidate needs to take its place (docs/design.md,
#: "Re-ranking that needs a clear lead": chosen on validation; a smaller lead is weak evidence against the
#: fused descriptor on real BEVs, whose margins between the first candidates are a few matches)
MIN_LEAD = 25


def mutual_matches(query: np.ndarray, candidates: np.ndarray, tolerance: int | None = TOLERANCE_CELLS
                   ) -> np.ndarray:
    """int64 [M]: each candidate's mutual nearest-neighbour cells with the query that agree on one shift.

    Args:
        query: [h, w, C] local features (int8 or float; each cell a unit vector up to a common scale).
        candidates: [M, h, w, C] the candidates' local features, the same scale and grid.
        tolerance: the largest set of mutual matches whose offsets (candidate cell - query cell) lie within
            this many cells (each axis) of a common offset; None = every mutual match, wherever it lies.
    """
    q = np.asarray(query, dtype=np.float32)
    c = np.asarray(candidates, dtype=np.float32)
    if q.ndim != 3 or c.ndim != 4 or c.shape[1:] != q.shape:
        msg = f'local features {list(q.shape)} and candidates {list(c.shape)} do not fit ([h, w, C] and [M, h, w, C])'
        raise ConfigError(msg)
    h, w, ch = q.shape
    m = len(c)
    if m == 0:
        return np.zeros(0, dtype=np.int64)
    qf = q.reshape(h * w, ch)
    sim = c.reshape(m, h * w, ch) @ qf.T  # [M, candidate cell, query cell]
    best_c = sim.argmax(axis=1)  # [M, P]: each query cell's nearest candidate cell
    best_q = sim.argmax(axis=2)  # [M, P]: each candidate cell's nearest query cell
    mutual = np.take_along_axis(best_q, best_c, axis=1) == np.arange(h * w)[None]  # [M, P]
    if tolerance is None:
        return mutual.sum(axis=1).astype(np.int64)
    t = int(tolerance)
    rows, query_cells = np.nonzero(mutual)
    cand_cells = best_c[rows, query_cells]
    dy = cand_cells // w - query_cells // w + (h - 1)
    dx = cand_cells % w - query_cells % w + (w - 1)
    hist = np.zeros((m, 2 * h - 1 + 2 * t, 2 * w - 1 + 2 * t), dtype=np.int64)
    np.add.at(hist, (rows, dy + t, dx + t), 1)
    # Box sums of (2t + 1)^2 offsets around every common offset: the matches within t cells of it.
    csum = np.pad(hist.cumsum(axis=1).cumsum(axis=2), ((0, 0), (1, 0), (1, 0)))
    k = 2 * t + 1
    box = csum[:, k:, k:] - csum[:, :-k, k:] - csum[:, k:, :-k] + csum[:, :-k, :-k]
    return box.reshape(m, -1).max(axis=1)


def rerank_by_matches(ranked: np.ndarray, query_local: np.ndarray, map_local: np.ndarray, k: int,
                      tolerance: int | None = TOLERANCE_CELLS, min_lead: int = MIN_LEAD,
                      distances: np.ndarray | None = None, weight: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """One query's ranking with the best-scored of its first ``k`` rows moved to the front, when it leads.

    A row's score is its matches, less ``weight`` times its descriptor distance when ``weight`` > 0 (the
    matches a unit of distance is worth: the descriptor's evidence against the local features', docs/design.md,
    "F"); the best-scored row moves to the front when it leads the first row's score by ``min_lead``.

    Args:
        ranked: int [K] map rows best first (-1 pads at the end).
        query_local: [h, w, C] the query's local features.  map_local: [N, h, w, C] the map's (memory-mapped is
            fine).
        k: how many of the first rows compete (< 2 = no re-ranking).  tolerance: as :func:`mutual_matches`.
        min_lead: the best-scored row moves to the front only with a score at least this much above the first
            row's (0 = whenever it is higher).
        distances: float [K] the descriptor distance of each row of ``ranked`` (needed when ``weight`` > 0).
        weight: matches per unit of descriptor distance (0 = the matches alone).
    Returns:
        (int64 [K] the new ranking, int64 [min(k, valid rows)] the match counts of the competing rows, in their
        old order). Ties go to the earlier row (the descriptor's order).
    """
    if min_lead < 0:
        msg = f're-ranking lead must be >= 0 matches, got {min_lead!r}'
        raise ConfigError(msg)
    if not (np.isfinite(weight) and weight >= 0):
        msg = f're-ranking weight must be a number >= 0 (matches per unit of descriptor distance), got {weight!r}'
        raise ConfigError(msg)
    if weight > 0 and (distances is None or np.shape(distances) != np.shape(ranked)):
        msg = (f'a re-ranking weight needs one descriptor distance per ranked row, got '
               f'{None if distances is None else list(np.shape(distances))} for {list(np.shape(ranked))}')
        raise ConfigError(msg)
    out = np.array(ranked, dtype=np.int64, copy=True)
    if out.ndim != 1:
        msg = f'a ranking must be one row of map rows, got {list(out.shape)}'
        raise ConfigError(msg)
    first = out[:max(int(k), 0)]
    valid = first >= 0
    top = first[valid]
    if len(top) < 2:
        return out, np.zeros(len(top), dtype=np.int64)
    matches = mutual_matches(query_local, np.asarray(map_local[top]), tolerance)
    scores = matches.astype(np.float64)
    if weight > 0:
        scores = scores - weight * np.asarray(distances, dtype=np.float64)[:len(first)][valid]
    best = int(np.argmax(scores))  # the first of the highest
    if best and scores[best] - scores[0] >= min_lead:
        out[:best + 1] = np.r_[top[best], top[:best]]
    return out, matches
