"""A map's descriptors served by Milvus, so that a fleet of robots searches one map on one server.

The collection holds one entity per map row: ``row`` (INT64 primary key, the map row) and ``vec`` (FLOAT_VECTOR
of the map's dimension, L2). The robots keep the map directory (poses, BEVs, the schema) and ask the server
for the top-K rows only. ``uri`` is anything ``pymilvus.MilvusClient`` takes: a local file (Milvus Lite,
embedded in the process: tests and one-machine setups) or a server / cluster address
(``http://HOST:19530``), the same code either way.

:class:`MilvusIndex` searches like :class:`~i2p_rec_core.retrieval.search.SearchIndex` (same signature, same
ordering: distance, then the lower row). pymilvus is imported only here, only when a Milvus index is used.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError, DatabaseError

__all__ = ['MILVUS_INDEX_TYPES', 'MilvusIndex', 'milvus_put']

#: Milvus index types ``map-index --backend milvus --kind`` may ask for (the server builds them)
MILVUS_INDEX_TYPES = ('FLAT', 'IVF_FLAT', 'HNSW')
_BATCH = 5000
_MAX_K = 16384  # Milvus's largest limit per search


def _client(uri: str):
    try:
        from pymilvus import MilvusClient
    except ImportError:  # pragma: no cover - pymilvus is a dependency of the package
        msg = 'the Milvus backend needs pymilvus (pip install "pymilvus[milvus_lite]")'
        raise ConfigError(msg) from None
    try:
        return MilvusClient(uri)
    except Exception as err:  # pymilvus raises many kinds; all mean "cannot reach it"
        msg = f'Milvus at {uri}: cannot connect ({str(err).strip().splitlines()[0][:160]})'
        raise DatabaseError(msg) from None


class MilvusIndex:
    """The top-K of a map's rows from a Milvus collection (``kind`` 'milvus')."""

    kind = 'milvus'

    def __init__(self, client, uri: str, collection: str, dim: int, count: int, params: dict | None = None) -> None:
        self.client = client
        self.uri = uri
        self.collection = collection
        self.dim = dim
        self.count = count
        self.params = dict(params or {})
        self.rerank = 0

    def __repr__(self) -> str:
        return f'MilvusIndex(uri={self.uri!r}, collection={self.collection!r}, count={self.count}, dim={self.dim})'

    @classmethod
    def connect(cls, uri: str, collection: str, dim: int, count: int, params: dict | None = None) -> MilvusIndex:
        """Open the collection and check that it holds ``count`` rows of ``dim`` (DatabaseError otherwise)."""
        client = _client(uri)
        if not client.has_collection(collection):
            msg = (f'Milvus at {uri}: no collection {collection!r} '
                   '(put the map there: i2p-rec map-index --backend milvus)')
            raise DatabaseError(msg)
        fields = {f['name']: f for f in client.describe_collection(collection)['fields']}
        got_dim = int((fields.get('vec') or {}).get('params', {}).get('dim', -1))
        client.load_collection(collection)
        rows = int(client.get_collection_stats(collection).get('row_count', -1))
        if got_dim != dim or rows != count:
            msg = (f'Milvus at {uri}: collection {collection!r} holds {rows} rows of {got_dim}, '
                   f'the map has {count} of {dim}')
            raise DatabaseError(msg)
        return cls(client, uri, collection, dim, count, params)

    def search(self, queries: np.ndarray, k: int, database: np.ndarray | None = None,
               database_sq: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        from .search import _check_k, _check_matrix, _sort_rows

        q = _check_matrix(queries, 'queries', self.dim)
        k = _check_k(k, self.count)
        if k > _MAX_K:
            msg = f'a Milvus search returns at most {_MAX_K} rows, asked for {k}'
            raise ConfigError(msg)
        hits = self.client.search(self.collection, data=q.tolist(), limit=k, anns_field='vec',
                                  search_params={'metric_type': 'L2'}, output_fields=['row'])
        idx = np.full((len(q), k), -1, dtype=np.int64)
        d2 = np.full((len(q), k), np.inf, dtype=np.float32)
        for r, row in enumerate(hits):
            for j, h in enumerate(row[:k]):
                idx[r, j] = int(h['entity']['row'] if 'entity' in h else h['id'])
                d2[r, j] = float(h['distance'])  # squared L2
        idx, d2 = _sort_rows(idx, d2)
        dist = np.sqrt(np.maximum(d2, 0.0)).astype(np.float32)
        dist[idx < 0] = np.inf
        return idx, dist

    def memory_bytes(self) -> int:
        """0: the rows live on the Milvus server, not in this process."""
        return 0


def milvus_put(descriptors: np.ndarray, uri: str, collection: str, index_type: str = 'FLAT',
               overwrite: bool = False) -> MilvusIndex:
    """Put float [N, D] descriptors (row ids 0..N-1) into a new Milvus collection and index it there.

    ``overwrite`` replaces an existing collection of that name; without it an existing one is an error
    (it may be another fleet's map)."""
    from pymilvus import DataType

    if index_type not in MILVUS_INDEX_TYPES:
        msg = f'Milvus index type must be one of {", ".join(MILVUS_INDEX_TYPES)}, got {index_type!r}'
        raise ConfigError(msg)
    n, dim = np.shape(descriptors)
    client = _client(uri)
    if client.has_collection(collection):
        if not overwrite:
            msg = f'Milvus at {uri}: collection {collection!r} exists (pass overwrite to replace it)'
            raise DatabaseError(msg)
        client.drop_collection(collection)
    schema = client.create_schema(auto_id=False)
    schema.add_field('row', DataType.INT64, is_primary=True)
    schema.add_field('vec', DataType.FLOAT_VECTOR, dim=int(dim))
    index_params = client.prepare_index_params()
    index_params.add_index(field_name='vec', index_type=index_type, metric_type='L2')
    client.create_collection(collection, schema=schema, index_params=index_params)
    for s in range(0, n, _BATCH):
        block = np.asarray(descriptors[s:s + _BATCH], dtype=np.float32)
        client.insert(collection, [{'row': s + i, 'vec': v.tolist()} for i, v in enumerate(block)])
    client.flush(collection)
    return MilvusIndex.connect(uri, collection, int(dim), int(n), {'index_type': index_type})
