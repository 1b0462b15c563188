"""How much to trust a top-1: the distinctiveness of the retrieved place against the best other place.

``confidence = 1 - d1 / d2``, where ``d1`` is the descriptor distance of the answer (the top-1 after the
BEV check) and ``d2`` the smallest descriptor distance among the ranked map rows that lie more than
``radius_m`` (20 m) from the answer's map position: the best *other* place. A place that matches much
better than anything elsewhere in the map gets a confidence near 1; two places that match equally well
get 0. It is a ratio test (Lowe's, for places instead of key-points), computed from the ranking the
search already made.

``d2`` is looked for among the first ``rows`` (64) allowed rows of the ranking. When none of them lies
beyond the radius, the last one's distance is used. That is a lower bound of ``d2``, so the confidence
is then understated, never overstated.

Chosen on validation only (synthetic town 79, revisit protocol, the shipped fused model with the BEV
check, v4 of 2026-12-13; docs/experiments.md): as a predictor of a correct top-1 the ratio reached an AUC of
0.951 (every frame, 689 queries) and 0.864 (every 3rd frame, 230 queries) at 20 m, against 0.708 /
0.689 for ``d1`` alone and 0.862 / 0.589 for the spread of the top 5 positions.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError

__all__ = ['CONFIDENCE_RADIUS_M', 'CONFIDENCE_ROWS', 'confident_enough', 'place_confidence']

#: [m] rows farther than this from the answer count as another place
CONFIDENCE_RADIUS_M = 20.0
#: how many ranked rows the best other place is looked for in
CONFIDENCE_ROWS = 64


def place_confidence(
    answer: int, rows: np.ndarray, distances: np.ndarray, map_xyz: np.ndarray,
    radius_m: float = CONFIDENCE_RADIUS_M,
) -> float | None:
    """The answer's confidence in [0, 1] (see the module docstring), or None when it cannot be told.

    Args:
        answer: the map row returned as the top-1.
        rows: int [M] the ranked map rows (any order; -1 pads are ignored) with ``distances`` float [M],
            their descriptor distances; the answer is among them.
        map_xyz: float [N, 3] map positions.
        radius_m: rows farther than this from the answer are other places.
    Returns:
        None when the ranking holds no row but the answer.
    """
    rows = np.asarray(rows, dtype=np.int64)
    distances = np.asarray(distances, dtype=np.float64)
    if rows.shape != distances.shape or rows.ndim != 1:
        msg = f'rows {rows.shape} and distances {distances.shape} must be one list of the same length'
        raise ConfigError(msg)
    keep = rows >= 0
    rows, distances = rows[keep], distances[keep]
    at = np.flatnonzero(rows == answer)
    if len(at) == 0:
        msg = f'the answer (map row {answer}) is not in the ranking'
        raise ConfigError(msg)
    d1 = float(distances[at[0]])
    others = rows != answer
    if not others.any():
        return None
    xyz = np.asarray(map_xyz, dtype=np.float64)
    far = others & (np.linalg.norm(xyz[rows] - xyz[answer], axis=1) > radius_m)
    d2 = float(distances[far].min()) if far.any() else float(distances[others].max())
    if d2 <= 0.0:
        return 0.0
    return float(np.clip(1.0 - d1 / d2, 0.0, 1.0))


def confident_enough(confidence: float | None, min_confidence: float) -> bool:
    """Whether an answer passes a ``min_confidence`` gate (place_node's and replay's ``best_pose``).

    A gate of 0 passes every answer, also one whose confidence cannot be told (None); any other gate
    passes only answers with a confidence of at least ``min_confidence``.
    """
    if min_confidence <= 0.0:
        return True
    return confidence is not None and confidence >= min_confidence
