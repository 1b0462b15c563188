"""Depth accuracy against LiDAR: estimated depth vs Velodyne points projected into the left camera.

Metrics per range band (standard monocular-depth metrics): median and mean absolute relative
error, RMSE, and the fraction with ``max(d/g, g/d) < 1.25`` (delta1).
"""

from __future__ import annotations

import numpy as np

__all__ = ['BANDS', 'depth_errors', 'summarise']

BANDS: tuple[tuple[float, float], ...] = ((0.0, 10.0), (10.0, 25.0), (25.0, 50.0))


def depth_errors(
    estimate: np.ndarray, u: np.ndarray, v: np.ndarray, truth: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, int]:
    """(estimates, truths) at the pixels where the estimate is valid, and the count of truth pixels."""
    est = estimate[v, u]
    ok = est > 0
    return est[ok].astype(np.float64), truth[ok].astype(np.float64), len(truth)


def summarise(est: np.ndarray, truth: np.ndarray, n_truth: int, bands=BANDS) -> dict:
    """Per-band metrics of paired float [N] estimates and ground truths."""
    out: dict = {'valid_fraction': float(len(est) / n_truth) if n_truth else 0.0, 'bands': {}}
    for lo, hi in bands:
        sel = (truth >= lo) & (truth < hi)
        e, g = est[sel], truth[sel]
        key = f'{lo:g}-{hi:g}'
        if len(g) == 0:
            out['bands'][key] = {'n': 0, 'median_absrel': None, 'absrel': None, 'rmse': None, 'delta1': None}
            continue
        rel = np.abs(e - g) / g
        ratio = np.maximum(e / g, g / e)
        out['bands'][key] = {
            'n': len(g),
            'median_absrel': float(np.median(rel)),
            'absrel': float(np.mean(rel)),
            'rmse': float(np.sqrt(np.mean((e - g) ** 2))),
            'delta1': float(np.mean(ratio < 1.25)),
        }
    return out
