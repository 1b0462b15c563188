"""Top-K retrieval as one array function, exact (numpy GEMM) or FAISS behind it, and PCA-whitening.

FAISS indexes: ``flat`` (exact), ``ivf`` (IVF-Flat), ``ivfsq`` (IVF with 8-bit scalar-quantised codes: a
quarter of the float32 rows' memory, what a city-scale map keeps in RAM), ``hnsw`` (graph). An index
may re-rank its first ``rerank`` candidates by the exact distance to the database rows (read from a
memory-mapped array, so only the candidates' rows are touched), which gives back what quantisation costs.
:func:`write_index` / :func:`read_index` persist one (a map directory's ``index.faiss``).

``search(queries [Q, D], database [N, D], k) -> (indices int64 [Q, k], distances float32 [Q, k])``,
best first, distances are Euclidean (not squared; computed as float32 ``|q|^2 + |x|^2 - 2 q.x``, so a
distance near 0 may read up to ~1e-3). Ties are broken by the lower database index,
so a search is reproducible whatever the backend's internal order. ``k > N`` gives ``N`` columns.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import ConfigError, DatabaseError

__all__ = [
    'INDEX_KINDS', 'PcaWhitening', 'SearchIndex', 'auto_index_kind', 'build_index', 'fit_pca', 'read_index',
    'search', 'squared_distances', 'squared_norms', 'take_rows', 'write_index',
]

IndexKind = Literal['flat', 'ivf', 'ivfsq', 'hnsw']
INDEX_KINDS: tuple[str, ...] = ('flat', 'ivf', 'ivfsq', 'hnsw')

#: below this many rows ``auto`` keeps the exact numpy search (no index): at 10,000 x 256 rows it takes 0.6 ms a
#: query against FAISS flat's 2.0 ms, at 100,000 4.0 ms against IVF's 1.2 ms (bench/bench_city_map.py)
AUTO_FLAT_ROWS = 50_000

# Queries per GEMM block in the exact search: bounds the [block, N] distance matrix to ~256 MB at N = 1M.
_BLOCK_ELEMENTS = 64_000_000


def _check_matrix(x: np.ndarray, what: str, dim: int | None = None) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or (dim is not None and x.shape[1] != dim):
        want = f'[n, {dim}]' if dim is not None else '[n, D]'
        msg = f'{what} must be {want}, got shape {x.shape}'
        raise ConfigError(msg)
    if not np.issubdtype(x.dtype, np.floating):
        msg = f'{what} must be floating point, got {x.dtype}'
        raise ConfigError(msg)
    return np.ascontiguousarray(x, dtype=np.float32)


def _check_k(k: int, n: int) -> int:
    if int(k) < 1:
        msg = f'k must be >= 1, got {k}'
        raise ConfigError(msg)
    if n == 0:
        msg = 'cannot search an empty database'
        raise DatabaseError(msg)
    return min(int(k), n)


def _sort_rows(indices: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row ordered by (distance, index); -1 padding (FAISS: fewer than k found) goes last."""
    key_d = np.where(indices < 0, np.inf, d2)
    key_i = np.where(indices < 0, np.iinfo(np.int64).max, indices)
    order = np.lexsort((key_i, key_d), axis=1)
    return np.take_along_axis(indices, order, 1), np.take_along_axis(d2, order, 1)


def squared_norms(database: np.ndarray) -> np.ndarray:
    """float32 [N] squared row norms of a database, as the exact search uses them (compute once per map:
    for a 5000 x 9216 map they cost more than the search itself)."""
    return np.einsum('ij,ij->i', database, database)


def squared_distances(queries: np.ndarray, database: np.ndarray, database_sq: np.ndarray) -> np.ndarray:
    """float32 [Q, N] squared Euclidean distances of float32 [Q, D] queries to every database row (one GEMM;
    ``database_sq`` = :func:`squared_norms` of the database), clipped at 0 against rounding."""
    d2 = np.einsum('ij,ij->i', queries, queries)[:, None] + database_sq[None, :] - 2.0 * (queries @ database.T)
    return np.maximum(d2, 0.0, out=d2)


def _exact(queries: np.ndarray, database: np.ndarray, k: int,
           db_sq: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    n = len(database)
    if db_sq is None:
        db_sq = squared_norms(database)
    out_i = np.empty((len(queries), k), dtype=np.int64)
    out_d = np.empty((len(queries), k), dtype=np.float32)
    block = max(1, _BLOCK_ELEMENTS // max(n, 1))
    for s in range(0, len(queries), block):
        q = queries[s:s + block]
        d2 = squared_distances(q, database, db_sq)
        for r in range(len(q)):
            row = d2[r]
            if k < n:
                kth = row[np.argpartition(row, k - 1)[k - 1]]
                # Everything tied with the k-th value competes, so the index tie-break is exact.
                cand = np.flatnonzero(row <= kth)
            else:
                cand = np.arange(n)
            order = np.lexsort((cand, row[cand]))[:k]
            out_i[s + r] = cand[order]
            out_d[s + r] = row[cand[order]]
    return out_i, np.sqrt(out_d)


class SearchIndex:
    """A FAISS index over a fixed database (``flat`` exact, ``ivf`` / ``ivfsq`` inverted lists, ``hnsw`` graph).

    ``params``: how it was built (recorded in a map's schema). ``rerank``: with a ``database`` given to
    :meth:`search`, the first ``max(k, rerank)`` candidates are re-ranked by their exact distances (0 = off).
    """

    def __init__(self, kind: str, index, dim: int, count: int, params: dict | None = None, rerank: int = 0) -> None:
        self.kind = kind
        self.index = index
        self.dim = dim
        self.count = count
        self.params = dict(params or {})
        self.rerank = int(rerank)

    def __repr__(self) -> str:
        return f'SearchIndex(kind={self.kind!r}, count={self.count}, dim={self.dim}, rerank={self.rerank})'

    def search(self, queries: np.ndarray, k: int, database: np.ndarray | None = None,
               database_sq: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        q = _check_matrix(queries, 'queries', self.dim)
        k = _check_k(k, self.count)
        rerank = database is not None and self.rerank > 0
        d2, idx = self.index.search(q, min(self.count, max(k, self.rerank)) if rerank else k)
        idx = idx.astype(np.int64)
        if rerank:  # the candidates' exact distances
            d2 = _exact_rows(q, database, idx, database_sq)
        idx, d2 = _sort_rows(idx, d2)
        idx, d2 = idx[:, :k], d2[:, :k]
        dist = np.sqrt(np.maximum(d2, 0.0)).astype(np.float32)
        dist[idx < 0] = np.inf
        return idx, dist

    def memory_bytes(self) -> int:
        """Bytes of the serialised index (what it holds in memory, give or take bookkeeping)."""
        import faiss

        return int(faiss.serialize_index(self.index).nbytes)


def take_rows(database: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``database[rows]`` (rows sorted); a memory-mapped .npy is read with ``pread`` instead of through the
    mapping, so a long-running process does not accumulate the file's pages (and the kernel's readahead around
    each) in its resident memory."""
    rows = np.asarray(rows, dtype=np.int64)
    if not (isinstance(database, np.memmap) and database.ndim == 2 and database.flags.c_contiguous
            and isinstance(getattr(database, 'filename', None), (str, Path)) and database.base is not None
            and database.offset is not None):
        return np.asarray(database[rows])
    width = database.shape[1] * database.itemsize
    out = np.empty((len(rows), database.shape[1]), dtype=database.dtype)
    fd = os.open(database.filename, os.O_RDONLY)
    try:
        for j, r in enumerate(rows):
            out[j] = np.frombuffer(os.pread(fd, width, database.offset + int(r) * width), dtype=database.dtype)
    finally:
        os.close(fd)
    return out


def _exact_rows(q: np.ndarray, database: np.ndarray, idx: np.ndarray,
                database_sq: np.ndarray | None) -> np.ndarray:
    """float32 [Q, C] exact squared distances of each query to its candidate rows ``idx`` (-1: inf); only
    those rows of ``database`` are read (it may be memory-mapped, float16 or float32)."""
    d2 = np.full(idx.shape, np.inf, dtype=np.float32)
    for r in range(len(q)):
        ok = idx[r] >= 0
        rows = np.unique(idx[r][ok])  # sorted
        x = take_rows(database, rows).astype(np.float32, copy=False)
        xsq = np.einsum('ij,ij->i', x, x) if database_sq is None else database_sq[rows]
        dr = np.maximum(float(q[r] @ q[r]) + xsq - 2.0 * (x @ q[r]), 0.0)
        d2[r, ok] = dr[np.searchsorted(rows, idx[r][ok])]
    return d2


def auto_index_kind(n: int) -> str:
    """The index ``map-index --kind auto`` builds for ``n`` rows: none (``exact``: the numpy search is the
    fastest) below :data:`AUTO_FLAT_ROWS`, IVF with 8-bit codes (and an exact re-ranking) above."""
    return 'exact' if n < AUTO_FLAT_ROWS else 'ivfsq'


def write_index(index: SearchIndex, path: str | Path) -> None:
    """Write the FAISS index to ``path`` (the caller renames it into place: this writes the file as given)."""
    import faiss

    faiss.write_index(index.index, str(path))


def read_index(path: str | Path, kind: str, dim: int, count: int, params: dict | None = None,
               rerank: int = 0) -> SearchIndex:
    """A :class:`SearchIndex` read from a FAISS file; DatabaseError naming the file when it is not one, or not
    an index of ``count`` x ``dim`` rows."""
    import faiss

    try:
        index = faiss.read_index(str(path))
    except RuntimeError as err:
        msg = f'{path}: not a readable FAISS index ({str(err).strip().splitlines()[-1][:120]})'
        raise DatabaseError(msg) from None
    if index.d != dim or index.ntotal != count:
        msg = f'{path}: a FAISS index of {index.ntotal} x {index.d} rows, the map has {count} x {dim}'
        raise DatabaseError(msg)
    params = dict(params or {})
    if 'nprobe' in params and hasattr(index, 'nprobe'):
        index.nprobe = int(params['nprobe'])
    if 'ef_search' in params and hasattr(index, 'hnsw'):
        index.hnsw.efSearch = int(params['ef_search'])
    return SearchIndex(kind, index, dim, count, params, rerank)


def build_index(
    database: np.ndarray,
    kind: IndexKind | str = 'flat',
    *,
    nlist: int | None = None,
    nprobe: int | None = None,
    hnsw_m: int = 32,
    ef_search: int = 64,
    train_size: int | None = None,
    seed: int = 0,
    rerank: int = 0,
) -> SearchIndex:
    """A FAISS L2 index over float [N, D] descriptors.

    Args:
        kind: ``flat`` (exact), ``ivf`` (IVF-Flat: k-means cells, ``nprobe`` visited per query), ``ivfsq``
            (the same cells holding 8-bit scalar-quantised rows), ``hnsw`` (graph with ``hnsw_m`` links per
            node, ``ef_search`` candidates per query) or ``auto`` (:func:`auto_index_kind`).
        rerank: candidates :meth:`SearchIndex.search` re-ranks exactly when given the database (0 = none).
        nlist: IVF cells; default ``sqrt(N)`` rounded, at most ``N // 39`` (FAISS wants 39 training points a cell).
        nprobe: IVF cells visited per query; default ``max(16, nlist // 16)`` (at 1,000,000 x 256 rows, 62 of
            1,000 cells: the fewest whose top-1 was the exact search's for >= 99 % of held-out queries,
            ``bench/bench_city_map.py``; docs/model_and_map.md, "Large maps").
        train_size: vectors the IVF k-means is trained on (a seeded sample); default ``64 * nlist``.
    """
    import faiss

    n, dim = np.shape(database) if np.ndim(database) == 2 else (0, 0)
    if n == 0:
        msg = 'cannot index an empty database' if np.ndim(database) == 2 else 'the database must be [N, D]'
        raise DatabaseError(msg)
    if kind == 'auto':
        kind = auto_index_kind(n)
        kind = 'flat' if kind == 'exact' else kind  # an index was asked for: the exact one
    params: dict = {}
    if kind == 'flat':
        index = faiss.IndexFlatL2(dim)
    elif kind in ('ivf', 'ivfsq'):
        nlist = nlist or max(1, min(round(np.sqrt(n)), n // 39))
        quantizer = faiss.IndexFlatL2(dim)
        if kind == 'ivf':
            index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_L2)
        else:
            index = faiss.IndexIVFScalarQuantizer(quantizer, dim, nlist, faiss.ScalarQuantizer.QT_8bit,
                                                  faiss.METRIC_L2)
        index.cp.seed = seed
        take = min(n, train_size or 64 * nlist)
        rows = np.arange(n) if take == n else np.sort(np.random.default_rng(seed).choice(n, take, replace=False))
        index.train(_check_matrix(database[rows], 'database'))
        index.nprobe = min(nprobe or max(16, nlist // 16), nlist)
        params = {'nlist': int(nlist), 'nprobe': int(index.nprobe), 'train_size': int(take), 'seed': int(seed)}
    elif kind == 'hnsw':
        index = faiss.IndexHNSWFlat(dim, hnsw_m, faiss.METRIC_L2)
        index.hnsw.efSearch = ef_search
        params = {'hnsw_m': int(hnsw_m), 'ef_search': int(ef_search)}
    else:
        msg = f'unknown index kind {kind!r}: expected auto or one of {INDEX_KINDS}'
        raise ConfigError(msg)
    for s in range(0, n, 65_536):  # in blocks: a memory-mapped database is never copied whole
        index.add(_check_matrix(database[s:s + 65_536], 'database'))
    return SearchIndex(kind, index, dim, n, params, rerank)


def search(
    queries: np.ndarray, database: np.ndarray | None, k: int, index: SearchIndex | None = None,
    database_sq: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest database rows of each query: (int64 [Q, k'], float32 [Q, k']), ``k' = min(k, N)``.

    Args:
        queries: float [Q, D] (or one [D] vector).
        database: float [N, D]; may be None when ``index`` is given.
        index: a :class:`SearchIndex` built over ``database``; None = exact numpy search.
        database_sq: :func:`squared_norms` of ``database``, when the caller keeps them (exact search only).

    FAISS IVF/HNSW may find fewer than ``k``: those slots hold index -1 and distance inf.
    """
    if index is not None:
        return index.search(queries, k, database, database_sq)
    if database is None:
        msg = 'search needs the database array or an index'
        raise ConfigError(msg)
    db = _check_matrix(database, 'database')
    q = _check_matrix(queries, 'queries', db.shape[1])
    if database_sq is not None and np.shape(database_sq) != (len(db),):
        msg = f'database_sq must be [{len(db)}], got shape {np.shape(database_sq)}'
        raise ConfigError(msg)
    return _exact(q, db, _check_k(k, len(db)), database_sq)


@dataclass(frozen=True)
class PcaWhitening:
    """Descriptor -> smaller descriptor: ``normalize((x - mean) @ projection)``.

    Attributes:
        mean: float32 [D] of the descriptors it was fitted on.
        projection: float32 [D, d], principal axes (scaled by eigenvalue^-power when whitening).
        whiten: whether the axes were scaled.
        power: the scaling's power (0.5 = full whitening, 0.25 = partial; recorded, the projection holds it).
    """

    mean: np.ndarray
    projection: np.ndarray
    whiten: bool = True
    power: float = 0.5

    def __post_init__(self) -> None:
        m = np.asarray(self.mean, dtype=np.float32)
        p = np.asarray(self.projection, dtype=np.float32)
        if m.ndim != 1 or p.ndim != 2 or p.shape[0] != m.shape[0] or p.shape[1] < 1:
            msg = f'PCA mean {m.shape} and projection {p.shape} do not fit ([D] and [D, d])'
            raise ConfigError(msg)
        if not (np.all(np.isfinite(m)) and np.all(np.isfinite(p))):
            msg = 'PCA mean/projection hold NaN or inf'
            raise ConfigError(msg)
        object.__setattr__(self, 'mean', m)
        object.__setattr__(self, 'projection', p)

    @property
    def dim_in(self) -> int:
        return int(self.projection.shape[0])

    @property
    def dim_out(self) -> int:
        return int(self.projection.shape[1])

    def apply(self, x: np.ndarray) -> np.ndarray:
        """float32 [B, d] L2-normalised of float [B, D]."""
        y = (_check_matrix(x, 'descriptors', self.dim_in) - self.mean) @ self.projection
        norm = np.linalg.norm(y, axis=1, keepdims=True)
        np.divide(y, norm, out=y, where=norm > 0)
        return y


#: fit_pca's row blocks hold this many float64 values (256 MB)
_PCA_BLOCK_VALUES = 2**25


def fit_pca(descriptors: np.ndarray, dim: int, whiten: bool = True, eps: float = 1e-6,
            power: float = 0.5) -> PcaWhitening:
    """PCA(-whitening) to ``dim`` dimensions fitted on float [N, D] descriptors (N > dim needed).

    ``power``: with ``whiten``, each axis is scaled by its variance^-power: 0.5 whitens fully (unit variance), 0.25
    partly (the least-variance axes, the least reliably estimated, amplified less; docs/design.md, "W4")."""
    if whiten and not 0 < power <= 0.5:
        msg = f'whitening power must be in (0, 0.5], got {power!r}'
        raise ConfigError(msg)
    x = _check_matrix(descriptors, 'descriptors')
    n, d = x.shape
    if not 1 <= dim <= min(d, n - 1):
        msg = f'PCA to {dim} dimensions needs 1 <= dim <= min(D={d}, N-1={n - 1})'
        raise ConfigError(msg)
    mean = x.mean(axis=0, dtype=np.float64)
    if n > d:
        # Many descriptors: eigen-decompose the D x D covariance (cost independent of N beyond one GEMM), summed
        # over blocks of rows, so memory is the covariance and one block, not the rows twice over in float64
        # (50,000 rows of 18,432-D would be 15 GB).
        cov = np.zeros((d, d))
        step = max(1, _PCA_BLOCK_VALUES // d)
        for s0 in range(0, n, step):
            xb = x[s0:s0 + step].astype(np.float64) - mean
            cov += xb.T @ xb
        var_all, vecs = np.linalg.eigh(cov / (n - 1))
        var, axes = var_all[::-1][:dim], vecs[:, ::-1][:, :dim]
    else:
        # Few descriptors: SVD of the centred data; right singular vectors are the axes, s^2/(n-1) the variances.
        _, s, vt = np.linalg.svd(x.astype(np.float64) - mean, full_matrices=False)
        var, axes = s[:dim] ** 2 / (n - 1), vt[:dim].T
    # Fix each axis's sign (largest component positive) so a refit on the same data gives the same map.
    signs = np.sign(axes[np.argmax(np.abs(axes), axis=0), np.arange(dim)])
    axes = axes * np.where(signs == 0, 1.0, signs)
    if whiten:
        axes = axes / (np.maximum(var, 0.0) + eps) ** power
    return PcaWhitening(mean.astype(np.float32), axes.astype(np.float32), whiten, float(power) if whiten else 0.0)
