"""Sequence matching: score each map scan by the last few queries along a line through the map's drive order.

A camera gives a stream, and the map's scans are in drive order. Instead of the latest query's descriptor
distances alone, map row ``j`` gets the mean distance along a straight line through the last ``length``
queries: ``mean_t D[n-1-t, j - round(v b_t)]`` for the query ``t`` frames back, at the best of a few velocities
``v``. ``b_t`` is how many map rows back that query sits at the mapping robot's speed: its age in seconds times
the lane's map rows a second (the default, ``lines='seconds'``: ``v`` is the query robot's speed over the
mapping robot's, 0.5-2x, whatever share of the camera's frames the node processed), or ``t`` itself
(``lines='frames'``: ``v`` map rows per processed frame, the lines of before 2026-12-24, which lose the stream
when frames are dropped). This is the idea of SeqSLAM (Milford and Wyeth, 2012) on our global descriptors. Lines
that run off the start of the map average the terms that exist. The history restarts after a gap of more than
``max_gap_s`` between stamps, or when a stamp goes backwards.

It needs the distances to every map row, so it uses the exact search whatever index the map has.
Chosen on validation only (synthetic town 79, the shipped fused model v4 with the BEV check, 2026-12-13;
docs/experiments.md): through ``i2p-rec evaluate``, revisit recall@1 0.948 -> 0.971 (every frame) and 0.943 -> 0.996
(every 3rd frame) with length 10; 3 and 5 gained less. On the test towns, measured once afterwards, it was
mixed (town 09 0.914 -> 0.904, town 91 0.789 -> 0.817), and the answers kept at 99 % precision rose on both.
Lines in seconds (docs/design.md, "SL"): on 16 cross-drive validation sets of every 3rd frame against maps of
every frame, length 10 0.922 -> 0.989, length 3 0.957 -> 0.965; unchanged where the stream and the map share a
spacing. Off by default (length 1): it assumes frames arrive in order, from a drive along mapped roads. On a map
of several views per scan the lines run within each view's rows (a "lane"): a stream driving the mapped street
the other way meets the rear views in reverse drive order.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

__all__ = ['LINES', 'SequenceConfig', 'SequenceMatcher', 'lane_rates', 'sequence_distances']

#: what a line's velocity counts (:class:`SequenceConfig` ``lines``), the default first
LINES = ('seconds', 'frames')


@dataclass(frozen=True)
class SequenceConfig:
    """``length``: queries per line (1 = off); ``velocities``: the line's speeds tried; ``max_gap_s``: a larger
    gap between two stamps restarts the history; ``lines``: what a velocity counts (``seconds``, the default since
    2026-12-24: the query robot's speed over the mapping robot's, a query ``s`` seconds back sitting ``v * s *
    rate`` rows back, ``rate`` the lane's map rows a second (:func:`lane_rates`), whatever share of the camera's
    frames were processed; ``frames``: map rows per query frame, the lines of before; a stream without stamps or a
    lane without a rate keeps ``frames``; docs/design.md, "SL")."""

    length: int = 1
    velocities: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0)
    max_gap_s: float = 2.0
    lines: str = 'seconds'

    def __post_init__(self) -> None:
        if int(self.length) < 1:
            msg = f'sequence length must be >= 1, got {self.length}'
            raise ConfigError(msg)
        if not self.velocities or any(not np.isfinite(v) or v < 0 for v in self.velocities):
            msg = f'sequence velocities must be finite and >= 0, got {self.velocities}'
            raise ConfigError(msg)
        if not self.max_gap_s > 0:
            msg = f'sequence max_gap_s must be > 0, got {self.max_gap_s}'
            raise ConfigError(msg)
        if self.lines not in LINES:
            msg = f'sequence lines must be one of {", ".join(LINES)}, got {self.lines!r}'
            raise ConfigError(msg)

    @property
    def enabled(self) -> bool:
        return int(self.length) > 1


def lane_rates(stamps: np.ndarray, lanes: list[np.ndarray] | None = None) -> list[float | None]:
    """Map rows a second along each lane (None: the whole map, one lane): 1 / the median of the positive gaps
    between consecutive rows' stamps, taken as absolute values (a lane met in reverse drive order counts back); None
    for a lane without such gaps (stamps all equal, a single row)."""
    t = np.asarray(stamps, dtype=np.float64)
    out: list[float | None] = []
    for lane in ([np.arange(len(t))] if lanes is None else lanes):
        gaps = np.abs(np.diff(t[lane]))
        gaps = gaps[np.isfinite(gaps) & (gaps > 0)]
        out.append(float(1.0 / np.median(gaps)) if len(gaps) else None)
    return out


def sequence_distances(history: np.ndarray, velocities: tuple[float, ...],
                       lanes: list[np.ndarray] | None = None, ages: np.ndarray | None = None,
                       rates: list[float | None] | None = None) -> np.ndarray:
    """float64 [M]: for each map row, the smallest mean distance along a line ending there.

    Args:
        history: float [n, M] descriptor distances of the last n queries to every map row, oldest first.
        velocities: the line's speeds to try: map rows per query frame, or with ``ages`` and ``rates`` the
            query's speed over the map drive's.
        lanes: for a map of several views per scan, the rows of each view in the order a query stream meets
            them (int arrays that partition the rows; :meth:`~i2p_rec_core.map.MapDatabase.view_lanes`): lines
            run within a lane. None: one lane, every row in map order.
        ages: float [n] seconds from each query to the newest (oldest first), or None (lines in frames).
        rates: map rows a second of each lane (of the whole map when ``lanes`` is None; :func:`lane_rates`), or
            None; a lane whose rate is None has lines in frames.
    """
    h = np.asarray(history, dtype=np.float64)
    if h.ndim != 2 or len(h) == 0:
        msg = f'history must be [n >= 1, M], got shape {h.shape}'
        raise ConfigError(msg)
    if ages is not None and np.shape(ages) != (len(h),):
        msg = f'ages must be [n = {len(h)}], got shape {np.shape(ages)}'
        raise ConfigError(msg)
    if rates is not None and len(rates) != (1 if lanes is None else len(lanes)):
        msg = f'rates must hold one rate a lane ({1 if lanes is None else len(lanes)}), got {len(rates)}'
        raise ConfigError(msg)
    if lanes is not None:
        out = np.full(h.shape[1], np.inf)
        for i, lane in enumerate(lanes):
            out[lane] = sequence_distances(h[:, lane], velocities, ages=ages,
                                           rates=None if rates is None else [rates[i]])
        return out
    n, m = h.shape
    rate = None if rates is None else rates[0]
    # rows back of the query t frames before the newest, before the velocity: t, or its age in the map's rows
    back = np.arange(n, dtype=np.float64) if ages is None or rate is None else \
        np.asarray(ages, dtype=np.float64)[::-1] * rate
    rows = np.arange(m)
    best = np.full(m, np.inf)
    for v in velocities:
        total = np.zeros(m)
        count = np.zeros(m)
        for t in range(n):  # t frames back from the newest
            j = rows - int(np.round(v * back[t]))
            ok = j >= 0
            total[ok] += h[n - 1 - t, j[ok]]
            count[ok] += 1
        best = np.minimum(best, total / count)  # count >= 1: the newest query always has its term
    return best


class SequenceMatcher:
    """The history of one query stream; :meth:`push` adds the newest query and scores the map."""

    def __init__(self, config: SequenceConfig, lanes: list[np.ndarray] | None = None,
                 rates: list[float | None] | None = None) -> None:
        """``lanes``, ``rates``: see :func:`sequence_distances` (``rates`` used only with ``config.lines``
        ``seconds``)."""
        self.config = config
        self.lanes = lanes
        self.rates = rates if config.lines == 'seconds' else None
        self._history: deque[np.ndarray] = deque(maxlen=int(config.length))
        self._stamps: deque[float | None] = deque(maxlen=int(config.length))  # the history's, in order

    def __len__(self) -> int:
        return len(self._history)

    def reset(self) -> None:
        self._history.clear()
        self._stamps.clear()

    def push(self, distances: np.ndarray, stamp: float | None) -> np.ndarray:
        """Add the newest query's distances to every map row (float [M]) at ``stamp`` (seconds; None = a
        stream without stamps, never restarted by time); returns :func:`sequence_distances` of the history."""
        d = np.asarray(distances, dtype=np.float64)
        if self._history and len(self._history[-1]) != len(d):
            self.reset()  # another map
        last = self._stamps[-1] if self._stamps else None
        if stamp is not None and last is not None and not 0.0 < stamp - last <= self.config.max_gap_s:
            self.reset()
        self._history.append(d)
        self._stamps.append(stamp)
        ages = None
        if self.rates is not None and all(s is not None for s in self._stamps):
            ages = stamp - np.array(self._stamps, dtype=np.float64)
        return sequence_distances(np.stack(self._history), self.config.velocities, self.lanes, ages, self.rates)
