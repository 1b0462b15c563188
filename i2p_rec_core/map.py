"""The LiDAR map: one descriptor per map scan with its pose, on disk as a small versioned directory.

Layout of a map directory (format version 1)::

    schema.json        format, version, count, dim, dtype, metric, describer identity (kind, config,
                       model hash, BEV config), crop mode, PCA, source dataset, sha256 + size of every file
    descriptors.npy    float32 [N, D] (or float16 with --float16), L2-normalised
    poses.npy          float64 [N, 7]: position x y z, quaternion qx qy qz qw of base_link in map (REP-103)
    stamps.npy         float64 [N] seconds
    frame_ids.npy      int64 [N] source frame numbers
    pca_mean.npy       float32 [D_in]     } only with PCA-whitening: descriptors are stored after it,
    pca_projection.npy float32 [D_in, D]  } queries are mapped through it before the search
    schema camera_mount  the mapping camera's mount on its base_link (``CameraMount.to_dict()``), when the rig
                       declared one (its BEVs are then gravity-aligned by it); absent or null: level at base_link
    bevs.npy           uint8 [N, rows, cols] the scans' BEVs (1/255 steps), for the BEV check
                       (:mod:`i2p_rec_core.retrieval.check`); optional (schema ``bevs``), about 15 kB a scan
    local.npy          int8 [N, h, w, channels] each row's local features (the describer network's backbone
                       map, cells unit-normalised, x 127), for the re-ranking by local-feature matches
                       (:mod:`i2p_rec_core.retrieval.rerank`); optional (schema ``local``: [h, w, channels]),
                       32 kB a row with the default network
    index-XXXX.faiss   a persisted FAISS index over the descriptors (schema ``index``: backend, kind, params,
                       rerank, file), written by :func:`add_index` (``i2p-rec map-index``); optional
    sources.npy        int32 [N] for a merged map (schema ``sources``: the merged maps' ``source`` records):
                       which of them each row came from (:func:`merge_maps`, ``i2p-rec map-merge``)
    view_yaw.npy       float64 [N] for a map of several views per scan (schema ``views``: [yaw_deg, left_m]
                       each, with 'seen' third for a view cut to what a camera there would see,
                       :class:`~i2p_rec_core.mapping.View`; ``view_yaw`` true): how far each row's view
                       is turned from its scan's camera heading (radians, to the left); the row's pose is
                       the robot's at the view. Absent: one view per scan, the camera's own (all 0)

Loading checks every file's size and a cheap checksum (the whole sha256 of files up to 64 MiB, of 16
sampled MiB beyond), and the rows' content (finite, unit norm) in full up to 256 MiB of descriptors, on a
sample beyond; :func:`verify_map` (``i2p-rec map-verify``) checks every byte. Float32 descriptors are
memory-mapped, so a map larger than RAM loads and an indexed search touches only the rows it re-ranks.

This module reads and writes that directory and nothing else; :mod:`i2p_rec_core.mapping` makes a map
from LiDAR scans. A map is written into a hidden temporary directory beside the target and renamed into
place when complete, so an interrupted build never leaves a directory that loads.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bev import BevConfig
from .calib import CameraMount
from .cloud import CropMode
from .errors import ConfigError, DatabaseError
from .geometry import pose_from_position_quaternion, pose_to_position_quaternion
from .io import partial_dir
from .model.base import Describer, identity_mismatch
from .retrieval.search import (
    PcaWhitening,
    SearchIndex,
    auto_index_kind,
    build_index,
    read_index,
    search,
    squared_norms,
    take_rows,
    write_index,
)

__all__ = [
    'MAP_FORMAT',
    'MAP_VERSION',
    'MapDatabase',
    'add_index',
    'is_map_dir',
    'map_common_frame',
    'merge_maps',
    'quantize_bevs',
    'read_map_schema',
    'remove_index',
    'verify_map',
    'whiten_map',
    'write_map',
]

MAP_FORMAT = 'i2p_rec_map'
MAP_VERSION = 1
_SCHEMA = 'schema.json'
_ARRAYS = ('descriptors', 'poses', 'stamps', 'frame_ids')
_PCA_ARRAYS = ('pca_mean', 'pca_projection')
_BEVS = 'bevs.npy'
_VIEW_YAW = 'view_yaw'
_LOCAL = 'local'
_SOURCES = 'sources'
#: files up to this size get their whole sha256 checked at every load; larger ones a sample's
_FULL_HASH_BYTES = 64 << 20
#: descriptor files up to this size get every row's content checked at every load; larger ones a sample's
_FULL_ROWS_BYTES = 256 << 20
_SAMPLE_ROWS = 8192
#: the cheap checksum's blocks: 16 of this size, evenly spread
_SAMPLE_BLOCK = 1 << 20
VerifyMode = str  # 'quick' (default) | 'full' | 'sizes'


@dataclass(frozen=True)
class MapDatabase:
    """A loaded map (see the module docstring for the files).

    Attributes:
        descriptors: float32 [N, D], L2-normalised (after PCA when the map has one).
        poses: float64 [N, 4, 4] base_link -> map.
        stamps: float64 [N].
        frame_ids: int64 [N].
        schema: the parsed ``schema.json``.
        pca: the map's PCA-whitening (queries go through it), or None.
        bevs: uint8 [N, rows, cols] the scans' BEVs (memory-mapped), or None for a map built without them.
        view_yaw: float64 [N] each row's view turn (radians; zeros for a map of one view per scan).
        local: int8 [N, h, w, channels] the rows' local features (memory-mapped), or None.
        index: the map's persisted FAISS index (schema ``index``), or None: searches are exact.
        sources: int32 [N] which merged map each row came from (schema ``sources``), or None.
        path: the directory it was loaded from (None when built in memory).
        positions: float64 [N, 3], orientations: float64 [N, 4] (qx, qy, qz, qw); derived from ``poses``
            when not given.
    """

    descriptors: np.ndarray
    poses: np.ndarray
    stamps: np.ndarray
    frame_ids: np.ndarray
    schema: dict
    pca: PcaWhitening | None = None
    path: Path | None = None
    positions: np.ndarray | None = field(default=None, repr=False)
    orientations: np.ndarray | None = field(default=None, repr=False)
    bevs: np.ndarray | None = field(default=None, repr=False)
    view_yaw: np.ndarray | None = field(default=None, repr=False)
    index: SearchIndex | None = field(default=None, repr=False)
    sources: np.ndarray | None = field(default=None, repr=False)
    local: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.positions is None or self.orientations is None:
            p, q = pose_to_position_quaternion(self.poses)
            object.__setattr__(self, 'positions', p)
            object.__setattr__(self, 'orientations', q)
        if self.view_yaw is None:
            object.__setattr__(self, 'view_yaw', np.zeros(len(self.poses)))

    @property
    def views(self) -> int:
        """Views per scan (1: the camera's own cone, as the paper's map; schema ``views`` lists them)."""
        return len(self.schema.get('views', [[0.0, 0.0]]))

    @property
    def scan_yaw(self) -> np.ndarray:
        """float64 [N] the heading of each row's scan (the mapping robot's), whatever view the row is."""
        from .geometry import yaw

        return yaw(self.poses) - self.view_yaw

    def view_lanes(self) -> list[np.ndarray]:
        """The rows of each view (one turn), in the order a drive along the mapped streets meets them: drive
        order for views facing the camera's way (within 90 deg), reverse drive order for those facing back,
        which a stream driving the other way passes (sequence matching, :mod:`~i2p_rec_core.retrieval.sequence`).
        Rows of one view are assumed stored in drive order, as :func:`~i2p_rec_core.mapping.build_map` does."""
        lanes = []
        for turn in np.unique(self.view_yaw):
            rows = np.flatnonzero(self.view_yaw == turn)
            back = abs(np.angle(np.exp(1j * turn))) > np.pi / 2
            lanes.append(rows[::-1] if back else rows)
        return lanes

    def __len__(self) -> int:
        return len(self.descriptors)

    def __repr__(self) -> str:
        return f'MapDatabase(count={len(self)}, dim={self.dim}, kind={self.kind!r}, path={self.path})'

    @property
    def dim(self) -> int:
        return int(self.descriptors.shape[1])

    @property
    def kind(self) -> str:
        return str(self.schema['descriptor']['kind'])

    @property
    def describer_identity(self) -> dict:
        return dict(self.schema['descriptor'])

    @property
    def bev_config(self) -> BevConfig:
        return BevConfig.from_dict(self.schema['bev'])

    @property
    def camera_mount(self) -> CameraMount | None:
        """The mapping camera's mount on its base_link (None: level at base_link, every map before mounts)."""
        d = self.schema.get('camera_mount')
        return None if d is None else CameraMount.from_dict(d, f'{self.path or "map"} schema camera_mount')

    @property
    def lidar_edge_deg(self) -> float | None:
        """Degrees: the upper edge of the map's LiDAR (schema ``source.lidar_edge_deg``, what build-map measures on
        its scans: :func:`i2p_rec_core.cloud.lidar_upper_edge`), or None (not measured: maps before it, maps built
        from bags or merged, maps of describers without a ceiling)."""
        v = (self.schema.get('source') or {}).get('lidar_edge_deg')
        return None if v is None else float(v)

    def check_describer(self, describer: Describer) -> None:
        """Raise DatabaseError unless ``describer`` computes the descriptors this map holds."""
        diff = identity_mismatch(self.describer_identity, describer.identity())
        if diff is not None:
            msg = f'{self.path or "map"}: built with another describer than the query model ({diff}; map vs query)'
            raise DatabaseError(msg)

    def project_queries(self, descriptors: np.ndarray) -> np.ndarray:
        """float32 [Q, dim] query descriptors in the map's space (through its PCA, when it has one)."""
        return descriptors if self.pca is None else self.pca.apply(descriptors)

    def build_index(self, kind: str = 'flat', **options) -> SearchIndex:
        """A FAISS index over the map's descriptors (see :func:`i2p_rec_core.retrieval.search.build_index`)."""
        return build_index(self.descriptors, kind, **options)

    @functools.cached_property
    def squared_norms(self) -> np.ndarray:
        """float32 [N] squared descriptor norms, computed once (the exact search's and sequence matching's)."""
        return squared_norms(self.descriptors)

    def search(self, queries: np.ndarray, k: int, index: SearchIndex | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``search(queries, self.descriptors, k, index)``; queries already in the map's space. ``index`` None is
        the exact search (the map's own index is :attr:`index`, chosen by the caller); an index re-ranks its
        candidates on the map's rows when it was built with ``rerank``."""
        if index is not None:
            return search(queries, self.descriptors, k, index)
        return search(queries, self.descriptors, k, database_sq=self.squared_norms)

    @classmethod
    def load(cls, path: str | Path, verify: VerifyMode | bool = 'quick', with_index: bool = True) -> MapDatabase:
        """Load and validate a map directory.

        Args:
            verify: ``quick`` (default): every file's size, the cheap checksum (module docstring) and the rows'
                content (in full, or a sample for large maps); ``full`` (or True): every byte's sha256 and
                every row (:func:`verify_map`); ``sizes`` (or False): sizes and the sampled rows only.
            with_index: read the map's persisted index (or connect to its Milvus collection); False leaves
                :attr:`index` None, for work on the rows alone (re-indexing, merging).

        Raises:
            DatabaseError: missing/unreadable files, another format version, truncated or corrupted
                arrays, wrong shapes/dtypes, NaN/inf, non-unit quaternions.
        """
        mode = {True: 'full', False: 'sizes'}.get(verify, verify) if isinstance(verify, bool) else verify
        if mode not in ('quick', 'full', 'sizes'):
            msg = f'map verify mode must be quick, full or sizes, got {verify!r}'
            raise ConfigError(msg)
        path = Path(path)
        schema = _read_schema(path)
        files = schema['files']
        for name, meta in files.items():
            _check_file(path / name, meta, mode)
        arrays = {name: _load_array(path / f'{name}.npy', mmap=name == 'descriptors') for name in _ARRAYS}
        n, dim = int(schema['count']), int(schema['dim'])
        want = {
            'descriptors': ((n, dim), (np.float16, np.float32)),
            'poses': ((n, 7), (np.float64,)),
            'stamps': ((n,), (np.float64,)),
            'frame_ids': ((n,), (np.int64,)),
        }
        big = mode != 'full' and files['descriptors.npy']['bytes'] > _FULL_ROWS_BYTES
        rows = np.sort(np.random.default_rng(0).choice(n, _SAMPLE_ROWS, replace=False)) if big else slice(None)
        for name, (shape, dtypes) in want.items():
            a = arrays[name]
            if a.shape != shape or a.dtype not in dtypes:
                msg = (f'{path / name}.npy: expected {"|".join(np.dtype(t).name for t in dtypes)} {list(shape)}, '
                       f'got {a.dtype} {list(a.shape)}')
                raise DatabaseError(msg)
            part = take_rows(a, rows) if name == 'descriptors' and big else a
            if part.dtype.kind == 'f' and not np.all(np.isfinite(part)):
                bad = int(np.count_nonzero(~np.isfinite(part).reshape(len(part), -1).all(axis=1)))
                msg = f'{path / name}.npy: {bad} of {len(part)} {"sampled " if big else ""}rows hold NaN or inf'
                raise DatabaseError(msg)
        if arrays['descriptors'].dtype.name != schema['dtype']:
            msg = f'{path}/descriptors.npy is {arrays["descriptors"].dtype}, schema says {schema["dtype"]}'
            raise DatabaseError(msg)
        # float32 stays memory-mapped (pages are read as searches touch them); float16 is widened in RAM.
        desc = arrays['descriptors'] if schema['dtype'] == 'float32' else arrays['descriptors'].astype(np.float32)
        norms = _row_norms(desc, rows)
        tol = 1e-2 if schema['dtype'] == 'float16' else 1e-4
        if np.any(np.abs(norms - 1.0) > tol):
            bad = int(np.count_nonzero(np.abs(norms - 1.0) > tol))
            what = 'sampled descriptors' if big else 'descriptors'
            msg = f'{path}/descriptors.npy: {bad} of {len(norms)} {what} are not L2-normalised'
            raise DatabaseError(msg)
        xyzq = arrays['poses']
        if np.any(np.abs(np.linalg.norm(xyzq[:, 3:], axis=1) - 1.0) > 1e-6):
            msg = f'{path}/poses.npy: quaternions (columns 3..6) are not unit length'
            raise DatabaseError(msg)
        pca = _load_pca(path, schema)
        bevs = _load_bevs(path, schema)
        local = _load_local(path, schema)
        view_yaw = None
        if f'{_VIEW_YAW}.npy' in files:
            view_yaw = _load_array(path / f'{_VIEW_YAW}.npy')
            if view_yaw.shape != (n,) or view_yaw.dtype != np.float64 or not np.all(np.isfinite(view_yaw)):
                msg = (f'{path / _VIEW_YAW}.npy: expected finite float64 [{n}], '
                       f'got {view_yaw.dtype} {list(view_yaw.shape)}')
                raise DatabaseError(msg)
        sources = None
        if schema.get(_SOURCES):
            sources = _load_array(path / f'{_SOURCES}.npy')
            if (sources.shape != (n,) or sources.dtype != np.int32
                    or (n and not 0 <= int(sources.min()) <= int(sources.max()) < len(schema[_SOURCES]))):
                msg = (f'{path / _SOURCES}.npy: expected int32 [{n}] in 0..{len(schema[_SOURCES]) - 1}, '
                       f'got {sources.dtype} {list(sources.shape)}')
                raise DatabaseError(msg)
        index = None
        meta = schema.get('index') if with_index else None
        if meta and meta['backend'] == 'faiss':
            index = read_index(path / meta['file'], meta['kind'], dim, n, meta.get('params'), meta.get('rerank', 0))
        elif meta:  # milvus: the rows are on the server; connecting checks that it holds this map's
            from .retrieval.milvus import MilvusIndex

            index = MilvusIndex.connect(meta['uri'], meta['collection'], dim, n, meta.get('params'))
        # Positions and quaternions are handed out exactly as stored; the 4x4 poses are rebuilt from them.
        return cls(desc, pose_from_position_quaternion(xyzq[:, :3], xyzq[:, 3:]), arrays['stamps'],
                   arrays['frame_ids'], schema, pca, path, xyzq[:, :3].copy(), xyzq[:, 3:].copy(), bevs, view_yaw,
                   index, sources, local)


def _row_norms(desc: np.ndarray, rows) -> np.ndarray:
    """float32 norms of ``desc[rows]``, in blocks (a memory-mapped map is never widened whole)."""
    if not isinstance(rows, slice):
        return np.linalg.norm(take_rows(desc, rows).astype(np.float32), axis=1)
    return np.concatenate([np.linalg.norm(np.asarray(desc[s:s + 65_536], dtype=np.float32), axis=1)
                           for s in range(0, len(desc), 65_536)]) if len(desc) else np.zeros(0, np.float32)


def _read_schema(path: Path) -> dict:
    file = path / _SCHEMA
    if not path.is_dir():
        msg = f'{path}: no such map directory'
        raise DatabaseError(msg)
    try:
        schema = json.loads(file.read_text())
    except FileNotFoundError:
        msg = f'{file}: missing (not a map directory, or an unfinished build)'
        raise DatabaseError(msg) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        msg = f'{file}: cannot read the map schema ({err})'
        raise DatabaseError(msg) from None
    if not isinstance(schema, dict) or schema.get('format') != MAP_FORMAT:
        msg = f'{file}: not an {MAP_FORMAT} schema'
        raise DatabaseError(msg)
    if schema.get('version') != MAP_VERSION:
        msg = f'{file}: map format version {schema.get("version")!r}, this code reads version {MAP_VERSION}'
        raise DatabaseError(msg)
    required = ('count', 'dim', 'dtype', 'metric', 'descriptor', 'bev', 'crop', 'files', 'pca')
    missing = [k for k in required if k not in schema]
    if missing:
        msg = f'{file}: schema lacks {", ".join(missing)}'
        raise DatabaseError(msg)
    _check_schema_types(schema, file)
    if schema['metric'] != 'l2' or schema['dtype'] not in ('float32', 'float16'):
        msg = f'{file}: unsupported metric {schema["metric"]!r} or dtype {schema["dtype"]!r}'
        raise DatabaseError(msg)
    names = {f'{a}.npy' for a in _ARRAYS} | ({f'{a}.npy' for a in _PCA_ARRAYS} if schema['pca'] else set())
    if schema.get('bevs'):
        names.add(_BEVS)
    if schema.get('view_yaw'):
        names.add(f'{_VIEW_YAW}.npy')
    if schema.get(_LOCAL):
        names.add(f'{_LOCAL}.npy')
    if schema.get(_SOURCES):
        names.add(f'{_SOURCES}.npy')
    if schema.get('index') and schema['index']['backend'] == 'faiss':
        names.add(schema['index']['file'])
    if set(schema['files']) != names:
        msg = f'{file}: file list {sorted(schema["files"])} is not the expected {sorted(names)}'
        raise DatabaseError(msg)
    return schema


def _is_view(v) -> bool:
    """A schema ``views`` record: ``[yaw_deg, left_m]``, or ``[yaw_deg, left_m, 'seen']`` for a view cut to what a
    camera there would see (:class:`~i2p_rec_core.mapping.View`)."""
    return (isinstance(v, list) and len(v) in (2, 3)
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v[:2])
            and (len(v) == 2 or v[2] == 'seen'))


def _is_int(v: object, low: int = 0) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= low


def _check_schema_types(schema: dict, file: Path) -> None:
    """Every schema value of the type it must have, so a hand-edited or foreign schema fails here, in one line
    naming the field, not later in numpy."""
    def bad(key: str, want: str) -> DatabaseError:
        return DatabaseError(f'{file}: schema field {key!r} must be {want}, got {schema.get(key)!r:.80}')

    for key in ('count', 'dim'):
        if not _is_int(schema[key], 1):
            raise bad(key, 'an integer >= 1')
    for key in ('dtype', 'metric', 'crop'):
        if not isinstance(schema[key], str):
            raise bad(key, 'a string')
    for key in ('descriptor', 'bev', 'files'):
        if not isinstance(schema[key], dict):
            raise bad(key, 'an object')
    if not isinstance(schema['descriptor'].get('kind'), str):
        msg = f'{file}: schema field \'descriptor\' must name its kind (a string), got {schema["descriptor"]!r:.80}'
        raise DatabaseError(msg)
    for name, meta in schema['files'].items():
        if not (isinstance(meta, dict) and _is_int(meta.get('bytes')) and isinstance(meta.get('sha256'), str)):
            msg = f'{file}: schema files[{name!r}] must be {{"bytes": integer, "sha256": string}}, got {meta!r:.80}'
            raise DatabaseError(msg)
    pca = schema['pca']
    power = pca.get('power', 0.5) if isinstance(pca, dict) else None
    if pca is not None and not (isinstance(pca, dict) and _is_int(pca.get('dim_in'), 1)
                                and isinstance(pca.get('whiten'), bool)
                                and isinstance(power, (int, float)) and not isinstance(power, bool)
                                and 0 <= power <= 0.5):
        raise bad('pca', 'null or {"dim_in": integer, "dim_out": integer, "whiten": bool[, "power": 0..0.5]}')
    if not isinstance(schema.get('bevs', False), bool):
        raise bad('bevs', 'true or false')
    views = schema.get('views', [[0.0, 0.0]])
    if not (isinstance(views, list) and views and all(_is_view(v) for v in views)):
        raise bad('views', "a list of [yaw_deg, left_m] or [yaw_deg, left_m, 'seen']")
    if not isinstance(schema.get('view_yaw', False), bool):
        raise bad('view_yaw', 'true or false')
    loc = schema.get(_LOCAL)
    if loc is not None and not (isinstance(loc, list) and len(loc) == 3 and all(_is_int(v, 1) for v in loc)):
        raise bad(_LOCAL, 'null or [h, w, channels] (integers >= 1)')
    if not isinstance(schema.get('source', {}), dict):
        raise bad('source', 'an object')
    edge = schema.get('source', {}).get('lidar_edge_deg')
    if edge is not None and (isinstance(edge, bool) or not isinstance(edge, (int, float)) or not -60 <= edge <= 60):
        msg = f'{file}: schema field source.lidar_edge_deg must be null or an angle of -60 to 60 degrees, got {edge!r}'
        raise DatabaseError(msg)
    if schema.get('camera_mount') is not None and not isinstance(schema['camera_mount'], dict):
        raise bad('camera_mount', 'null or an object')
    srcs = schema.get(_SOURCES)
    if srcs is not None and not (isinstance(srcs, list) and all(isinstance(s, dict) for s in srcs)):
        raise bad(_SOURCES, 'a list of source objects')
    ix = schema.get('index')
    common = isinstance(ix, dict) and isinstance(ix.get('kind'), str) and isinstance(ix.get('params', {}), dict) \
        and _is_int(ix.get('rerank', 0))
    faiss_ok = common and ix.get('backend') == 'faiss' and isinstance(ix.get('file'), str) \
        and '/' not in ix['file'] and ix['file'].endswith('.faiss')
    milvus_ok = common and ix.get('backend') == 'milvus' and isinstance(ix.get('uri'), str) \
        and isinstance(ix.get('collection'), str)
    if ix is not None and not (faiss_ok or milvus_ok):
        raise bad('index', 'null, {"backend": "faiss", "kind": string, "file": "NAME.faiss", "params": object, '
                           '"rerank": integer} or {"backend": "milvus", "kind": string, "uri": string, '
                           '"collection": string, "params": object}')


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open('rb') as f:
        for chunk in iter(lambda: f.read(1 << 22), b''):
            h.update(chunk)
    return h.hexdigest()


def _sample_sha256(f, size: int) -> str:
    """sha256 of a file's size and 16 evenly spread 1 MiB blocks (the first and the last among them): the cheap
    checksum of a large map file, read in milliseconds (``f``: a binary file object)."""
    h = hashlib.sha256(str(size).encode())
    block = _SAMPLE_BLOCK
    for off in np.linspace(0, max(size - block, 0), 16).astype(np.int64):
        f.seek(int(off))
        h.update(f.read(block))
    return h.hexdigest()


def _file_meta(data: bytes) -> dict:
    meta = {'bytes': len(data), 'sha256': hashlib.sha256(data).hexdigest()}
    if len(data) > _FULL_HASH_BYTES:
        meta['sample_sha256'] = _sample_sha256(io.BytesIO(data), len(data))
    return meta


def _file_meta_of(file: Path) -> dict:
    size = file.stat().st_size
    meta = {'bytes': size, 'sha256': _sha256(file)}
    if size > _FULL_HASH_BYTES:
        with file.open('rb') as f:
            meta['sample_sha256'] = _sample_sha256(f, size)
    return meta


def _check_file(file: Path, meta: dict, mode: str) -> None:
    try:
        size = file.stat().st_size
    except OSError:
        msg = f'{file}: missing'
        raise DatabaseError(msg) from None
    if size != meta.get('bytes'):
        msg = f'{file}: {size} bytes, the schema says {meta.get("bytes")} (truncated or replaced)'
        raise DatabaseError(msg)
    if mode == 'full' or (mode == 'quick' and size <= _FULL_HASH_BYTES):
        if _sha256(file) != meta.get('sha256'):
            msg = f'{file}: sha256 does not match the schema (corrupted)'
            raise DatabaseError(msg)
    elif mode == 'quick' and isinstance(meta.get('sample_sha256'), str):
        with file.open('rb') as f:
            if _sample_sha256(f, size) != meta['sample_sha256']:
                msg = f'{file}: sampled checksum does not match the schema (corrupted)'
                raise DatabaseError(msg)


def _load_array(file: Path, mmap: bool = False) -> np.ndarray:
    try:
        return np.load(file, mmap_mode='r' if mmap else None, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        msg = f'{file}: not a readable .npy array ({err})'
        raise DatabaseError(msg) from None


def _load_pca(path: Path, schema: dict) -> PcaWhitening | None:
    meta = schema['pca']
    if not meta:
        return None
    try:
        whiten = bool(meta['whiten'])
        pca = PcaWhitening(_load_array(path / 'pca_mean.npy'), _load_array(path / 'pca_projection.npy'), whiten,
                           float(meta.get('power', 0.5)) if whiten else 0.0)  # maps before 2026-12-24: full
    except (ConfigError, KeyError, TypeError) as err:
        msg = f'{path}: bad PCA files ({err})'
        raise DatabaseError(msg) from None
    if pca.dim_out != int(schema['dim']) or pca.dim_in != int(meta.get('dim_in', -1)):
        msg = f'{path}: PCA maps {pca.dim_in} -> {pca.dim_out}, schema says {meta.get("dim_in")} -> {schema["dim"]}'
        raise DatabaseError(msg)
    return pca


def _load_bevs(path: Path, schema: dict) -> np.ndarray | None:
    if not schema.get('bevs'):
        return None
    file = path / _BEVS
    try:
        bevs = np.load(file, mmap_mode='r', allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        msg = f'{file}: not a readable .npy array ({err})'
        raise DatabaseError(msg) from None
    want = (int(schema['count']), *BevConfig.from_dict(schema['bev']).shape)
    if bevs.dtype != np.uint8 or bevs.shape != want:
        msg = f'{file}: expected uint8 {list(want)}, got {bevs.dtype} {list(bevs.shape)}'
        raise DatabaseError(msg)
    return bevs


def _load_local(path: Path, schema: dict) -> np.ndarray | None:
    if not schema.get(_LOCAL):
        return None
    file = path / f'{_LOCAL}.npy'
    try:
        local = np.load(file, mmap_mode='r', allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        msg = f'{file}: not a readable .npy array ({err})'
        raise DatabaseError(msg) from None
    want = (int(schema['count']), *schema[_LOCAL])
    if local.dtype != np.int8 or local.shape != want:
        msg = f'{file}: expected int8 {list(want)}, got {local.dtype} {list(local.shape)}'
        raise DatabaseError(msg)
    return local


def is_map_dir(path: str | Path) -> bool:
    """Whether ``path`` is a map directory (its schema.json names the map format), loadable or not."""
    file = Path(path) / _SCHEMA
    try:
        schema = json.loads(file.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return Path(path).is_dir() and isinstance(schema, dict) and schema.get('format') == MAP_FORMAT


def quantize_bevs(bevs: np.ndarray) -> np.ndarray:
    """uint8 [N, rows, cols] of float BEVs in [0, 1] (how a map stores them: 1/255 steps)."""
    b = np.asarray(bevs, dtype=np.float32)
    return np.rint(np.clip(b, 0.0, 1.0) * 255.0).astype(np.uint8)


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def write_map(
    out_dir: str | Path,
    descriptors: np.ndarray,
    poses: np.ndarray,
    stamps: np.ndarray,
    frame_ids: np.ndarray,
    identity: dict,
    *,
    crop: CropMode | str = CropMode.FRUSTUM,
    source: dict | None = None,
    pca: PcaWhitening | None = None,
    dtype: str = 'float32',
    overwrite: bool = False,
    bevs: np.ndarray | None = None,
    camera_mount: CameraMount | None = None,
    skipped: dict[str, int] | None = None,
    view_yaw: np.ndarray | None = None,
    views: list | None = None,
    sources: tuple[list[dict], np.ndarray] | None = None,
    local: np.ndarray | None = None,
) -> Path:
    """Write a map directory atomically; returns its path.

    Args:
        descriptors: float [N, D], L2-normalised (already through ``pca`` when given).
        poses: float [N, 4, 4] base_link -> map.
        stamps: float [N] seconds; frame_ids: int [N].
        identity: the describer's ``identity()``.
        crop: how the LiDAR scans were cropped (recorded).
        source: what the scans came from (dataset, root, sequence, frames), recorded as given.
        dtype: ``float32`` or ``float16`` for the stored descriptors.
        bevs: [N, rows, cols] the scans' BEVs (float in [0, 1], or uint8 already), stored for the BEV check.
        camera_mount: the mapping camera's mount, when its BEVs were gravity-aligned by one (recorded).
        overwrite: replace ``out_dir`` if it is a map (a directory with a map schema); anything else there is
            never replaced.
        skipped: scans left out and why (``{reason: count}``), recorded as ``scans_skipped``.
        view_yaw: float [N] each row's view turn (radians) for a map of several views per scan (``poses`` are
            then the turned robots'); None = one view per scan.
        views: the distinct views, ``[[yaw_deg, left_m], ...]`` (:class:`~i2p_rec_core.mapping.View`), recorded
            as the schema's ``views`` when a row is not the camera's own view.
        sources: for a merged map, (the merged maps' source records, int [N] each row's record).
        local: int8 [N, h, w, channels] the rows' local features
            (:meth:`~i2p_rec_core.model.descriptor.DescriptorNet.describe_local`), stored for the re-ranking.
    """
    out = Path(out_dir)
    if dtype not in ('float32', 'float16'):
        msg = f'descriptor dtype must be float32 or float16, got {dtype!r}'
        raise ConfigError(msg)
    desc = np.asarray(descriptors, dtype=np.float32)
    n = len(desc)
    poses = np.asarray(poses, dtype=np.float64)
    if desc.ndim != 2 or n == 0 or poses.shape != (n, 4, 4) or np.shape(stamps) != (n,) or np.shape(frame_ids) != (n,):
        msg = (f'map arrays do not fit: descriptors {desc.shape}, poses {poses.shape}, stamps {np.shape(stamps)}, '
               f'frame_ids {np.shape(frame_ids)} (want [N, D], [N, 4, 4], [N], [N], N > 0)')
        raise DatabaseError(msg)
    if not (np.all(np.isfinite(desc)) and np.all(np.isfinite(poses)) and np.all(np.isfinite(stamps))):
        msg = 'map arrays hold NaN or inf (descriptors, poses or stamps)'
        raise DatabaseError(msg)
    if pca is not None and pca.dim_out != desc.shape[1]:
        msg = f'descriptors have {desc.shape[1]} dimensions but the PCA gives {pca.dim_out}'
        raise DatabaseError(msg)
    if out.exists() or out.is_symlink():
        if not overwrite:
            msg = f'{out}: already exists (pass overwrite to replace it)'
            raise DatabaseError(msg)
        if not is_map_dir(out):
            msg = f'{out}: exists and is not a map (no {MAP_FORMAT} {_SCHEMA}): refusing to replace it'
            raise DatabaseError(msg)
    norms = np.linalg.norm(desc, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        bad = int(np.count_nonzero(np.abs(norms - 1.0) > 1e-3))
        msg = (f'{bad} of {n} descriptors are not L2-normalised (an empty scan, or a describer fault): '
               'a map of them would not load')
        raise DatabaseError(msg)
    position, quaternion = pose_to_position_quaternion(poses)
    arrays = {
        'descriptors': desc.astype(dtype),
        'poses': np.concatenate([position, quaternion], axis=1),
        'stamps': np.asarray(stamps, dtype=np.float64),
        'frame_ids': np.asarray(frame_ids, dtype=np.int64),
    }
    if view_yaw is not None:
        vy = np.asarray(view_yaw, dtype=np.float64)
        if vy.shape != (n,) or not np.all(np.isfinite(vy)):
            msg = f'view_yaw must be finite float [{n}] (one per row), got {list(vy.shape)}'
            raise DatabaseError(msg)
        if np.any(vy != 0):
            arrays[_VIEW_YAW] = vy
    views = list(views or [])
    if not all(_is_view(v) for v in views):
        msg = f"views must be [yaw_deg, left_m] or [yaw_deg, left_m, 'seen'] each, got {views!r}"
        raise DatabaseError(msg)
    views = [[float(v[0]), float(v[1]), *v[2:]] for v in views]
    turned = _VIEW_YAW in arrays or any(v[:2] != [0.0, 0.0] for v in views)
    if pca is not None:
        arrays |= {'pca_mean': pca.mean, 'pca_projection': pca.projection}
    if sources is not None:
        records, row_source = sources
        row_source = np.asarray(row_source)
        if row_source.shape != (n,) or not (0 <= row_source.min() and row_source.max() < len(records)):
            msg = f'row sources must be [{n}] in 0..{len(records) - 1}, got {list(row_source.shape)}'
            raise DatabaseError(msg)
        arrays[_SOURCES] = row_source.astype(np.int32)
    if bevs is not None:
        shape = tuple(BevConfig.from_dict(identity.get('bev') or {}).shape)
        if np.shape(bevs) != (n, *shape):
            msg = f'map BEVs are {list(np.shape(bevs))}, want [{n}, {shape[0]}, {shape[1]}] (one per scan)'
            raise DatabaseError(msg)
        arrays['bevs'] = bevs if np.asarray(bevs).dtype == np.uint8 else quantize_bevs(bevs)
    if local is not None:
        if np.asarray(local).dtype != np.int8 or np.ndim(local) != 4 or len(local) != n or 0 in np.shape(local):
            msg = f'map local features must be int8 [{n}, h, w, channels], got {np.asarray(local).dtype} ' \
                  f'{list(np.shape(local))}'
            raise DatabaseError(msg)
        arrays[_LOCAL] = np.asarray(local)
    schema = {
        'format': MAP_FORMAT,
        'version': MAP_VERSION,
        'count': n,
        'dim': int(desc.shape[1]),
        'dtype': dtype,
        'metric': 'l2',
        'descriptor': identity,
        'bev': identity.get('bev'),
        'crop': str(CropMode(crop)),
        'pca': None if pca is None else {'dim_in': pca.dim_in, 'dim_out': pca.dim_out, 'whiten': pca.whiten,
                                         **({'power': pca.power} if pca.whiten else {})},
        'source': source or {},
        'bevs': bevs is not None,
        'files': {},
    }
    if camera_mount is not None:
        schema['camera_mount'] = camera_mount.to_dict()
    if turned:
        schema['views'] = views
        schema['view_yaw'] = _VIEW_YAW in arrays
    if skipped:
        schema['scans_skipped'] = {str(k): int(v) for k, v in skipped.items()}
    if sources is not None:
        schema[_SOURCES] = [dict(s) for s in sources[0]]
    if local is not None:
        schema[_LOCAL] = [int(v) for v in np.shape(local)[1:]]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_dir(out, 'tmp')
    try:
        for name, a in arrays.items():
            data = _npy_bytes(a)
            (tmp / f'{name}.npy').write_bytes(data)
            schema['files'][f'{name}.npy'] = _file_meta(data)
        # The schema goes last: a directory without it never loads.
        (tmp / _SCHEMA).write_text(json.dumps(schema, indent=2) + '\n')
        for f in tmp.iterdir():
            with f.open('rb') as fh:
                os.fsync(fh.fileno())
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _replace_dir(tmp: Path, out: Path) -> None:
    """Rename the finished ``tmp`` to ``out``; an old ``out`` is moved aside first and removed after."""
    old = None
    if out.exists():
        old = partial_dir(out, 'old')
        old.rmdir()
        os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        if old is not None:
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    with contextlib.suppress(OSError):
        fd = os.open(out.parent, os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)


def _write_schema(path: Path, schema: dict) -> None:
    """Replace ``path``'s schema.json atomically (a temporary beside it, fsynced, renamed over)."""
    tmp = path / f'.{_SCHEMA}.tmp'
    with tmp.open('w') as f:
        f.write(json.dumps(schema, indent=2) + '\n')
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path / _SCHEMA)


def add_index(map_dir: str | Path, kind: str = 'auto', *, rerank: int | None = None, backend: str = 'faiss',
              uri: str | None = None, collection: str | None = None, overwrite: bool = False,
              **options) -> SearchIndex | None:
    """Build a FAISS index over a map's descriptors and persist it in the map directory (schema ``index``).

    The index file gets a new name each time and the schema is replaced after it is complete, so a map
    never names a half-written index; the index it replaces (one this function wrote) is removed after.

    Args:
        kind: ``auto`` (:func:`~i2p_rec_core.retrieval.search.auto_index_kind`: below 50,000 rows no index,
            the exact search being the fastest there, and None is returned with any stored index dropped;
            IVF with 8-bit codes above), ``flat``, ``ivf``, ``ivfsq`` or ``hnsw``.
        rerank: candidates re-ranked by their exact distance on the map's rows (default: 100 for the
            quantised ``ivfsq``, 0 otherwise).
        options: :func:`~i2p_rec_core.retrieval.search.build_index`'s (``nlist``, ``nprobe``, ...).
        backend: ``faiss`` (the index file in the map) or ``milvus``: the descriptors go into a collection
            on the Milvus at ``uri`` (:mod:`~i2p_rec_core.retrieval.milvus`; ``kind`` is then its index type,
            ``auto`` = FLAT), named ``collection`` (default ``i2p_rec_`` and the first 16 hex digits of the
            descriptors' sha256), which ``overwrite`` allows to replace; the schema records the URI.
    """
    path = Path(map_dir)
    if backend not in ('faiss', 'milvus'):
        msg = f'index backend must be faiss or milvus, got {backend!r}'
        raise ConfigError(msg)
    if rerank is not None and rerank < 0:
        msg = f'rerank must be >= 0, got {rerank}'
        raise ConfigError(msg)
    if backend == 'faiss' and kind == 'auto' and auto_index_kind(int(_read_schema(path)['count'])) == 'exact':
        remove_index(path)
        return None
    db = MapDatabase.load(path, with_index=False)  # the index it had is replaced, never read
    if backend == 'milvus':
        return _add_milvus(path, db, 'FLAT' if kind == 'auto' else kind, uri, collection, overwrite)
    index = build_index(db.descriptors, kind, **options)
    index.rerank = int(rerank if rerank is not None else (100 if index.kind == 'ivfsq' else 0))
    schema = dict(db.schema)
    old = (schema.get('index') or {}).get('file')
    tmp = path / f'.index-{os.getpid()}.faiss.tmp'
    try:
        write_index(index, tmp)
        meta = _file_meta_of(tmp)
        name = f'index-{meta["sha256"][:12]}.faiss'
        with tmp.open('rb') as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path / name)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    files = {k: v for k, v in schema['files'].items() if k != old}
    files[name] = meta
    schema['files'] = files
    schema['index'] = {'backend': 'faiss', 'kind': index.kind, 'file': name, 'params': index.params,
                       'rerank': index.rerank}
    _write_schema(path, schema)
    if old and old != name:
        (path / old).unlink(missing_ok=True)
    return index


def _add_milvus(path: Path, db: MapDatabase, kind: str, uri: str | None, collection: str | None,
                overwrite: bool):
    from .retrieval.milvus import milvus_put

    if not uri:
        msg = 'a Milvus index needs the server URI (--uri: a Milvus Lite file, or http://HOST:19530)'
        raise ConfigError(msg)
    name = collection or f'i2p_rec_{db.schema["files"]["descriptors.npy"]["sha256"][:16]}'
    index = milvus_put(db.descriptors, uri, name, kind.upper(), overwrite=overwrite)
    schema = dict(db.schema)
    old = (schema.get('index') or {}).get('file')
    schema['files'] = {k: v for k, v in schema['files'].items() if k != old}
    schema['index'] = {'backend': 'milvus', 'kind': 'milvus', 'uri': uri, 'collection': name,
                       'params': index.params, 'rerank': 0}
    _write_schema(path, schema)
    if old:
        (path / old).unlink(missing_ok=True)
    return index


def remove_index(map_dir: str | Path) -> bool:
    """Drop a map's persisted index (searches become exact); False when it had none."""
    path = Path(map_dir)
    schema = _read_schema(path)
    if not schema.get('index'):
        return False
    old = schema.pop('index').get('file')  # a Milvus collection is left on its server (it may be shared)
    schema['files'] = {k: v for k, v in schema['files'].items() if k != old}
    _write_schema(path, schema)
    if old:
        (path / old).unlink(missing_ok=True)
    return True


def verify_map(map_dir: str | Path) -> dict:
    """Check every byte of a map (each file's sha256, every row's content, the index's shape): what a quick
    load samples. Returns a summary; raises DatabaseError naming the file at the first fault."""
    db = MapDatabase.load(map_dir, verify='full')
    files = db.schema['files']
    return {'map': str(db.path), 'rows': len(db), 'dim': db.dim, 'files': len(files),
            'bytes': int(sum(m['bytes'] for m in files.values())),
            'index': None if db.index is None else db.index.kind, 'ok': True}


def merge_maps(inputs: list[str | Path], out_dir: str | Path, *, overwrite: bool = False) -> Path:
    """One map of the rows of several, without re-encoding: they must share the describer, its PCA, the BEV
    and crop settings, the views and whether BEVs are kept (DatabaseError naming the first that differs).

    Each row keeps where it came from: the output's ``sources.npy`` / schema ``sources`` (a merged input's
    own sources are carried over). The output has no index (``map-index`` builds one for the whole).

    Poses: maps that declare a common frame (``source.common_frame``: the drives of one synthetic town, each
    posed from its own first frame) are brought into the first map's frame through it, and must all declare
    the same one; maps that declare none are taken as posed in one map frame already.
    """
    if len(inputs) < 2:
        msg = f'map-merge needs at least two maps, got {len(inputs)}'
        raise ConfigError(msg)
    out = Path(out_dir)
    dbs = [MapDatabase.load(p, with_index=False) for p in inputs]  # the output gets no index
    if any(db.path.resolve() == out.resolve() for db in dbs):
        msg = f'{out}: the output is one of the inputs (write the merge to a new directory)'
        raise DatabaseError(msg)
    first = dbs[0]
    for db in dbs[1:]:
        diff = identity_mismatch(first.describer_identity, db.describer_identity)
        checks = [
            ('describer', diff),
            ('descriptor dim', None if db.dim == first.dim else f'{first.dim} vs {db.dim}'),
            ('dtype', None if db.schema['dtype'] == first.schema['dtype'] else
             f'{first.schema["dtype"]} vs {db.schema["dtype"]}'),
            ('crop', None if db.schema['crop'] == first.schema['crop'] else
             f'{first.schema["crop"]} vs {db.schema["crop"]}'),
            ('BEV config', None if db.schema['bev'] == first.schema['bev'] else 'differs'),
            ('camera mount', None if db.schema.get('camera_mount') == first.schema.get('camera_mount') else 'differs'),
            ('views', None if db.schema.get('views') == first.schema.get('views') else
             f'{first.schema.get("views")} vs {db.schema.get("views")}; "seen": a view that keeps what a camera '
             'there would see, the default since 2026-12-18; rebuild one with the other\'s build-map --views, '
             'YAW:LEFT:all for every point'),
            ('BEVs kept', None if (db.bevs is None) == (first.bevs is None) else 'one keeps BEVs, the other not'),
            ('local features', None if db.schema.get(_LOCAL) == first.schema.get(_LOCAL) else
             f'{first.schema.get(_LOCAL)} vs {db.schema.get(_LOCAL)} ([h, w, channels] or none; rebuild the one '
             'without them with build-map, which stores them by default, or both with --no-local-features)'),
            ('PCA', None if _same_pca(first.pca, db.pca) else 'another PCA-whitening (fit one PCA for all)'),
        ]
        for what, why in checks:
            if why is not None:
                msg = f'{db.path}: cannot merge into {first.path}: another {what} ({why})'
                raise DatabaseError(msg)
    poses = _poses_in_first_frame(dbs)
    records, row_source = [], []
    for db in dbs:
        if db.sources is not None:
            row_source.append(db.sources.astype(np.int64) + len(records))
            records.extend(db.schema[_SOURCES])
        else:
            row_source.append(np.full(len(db), len(records)))
            records.append({**db.schema.get('source', {}), 'map': db.path.name, 'rows': len(db)})
    cat = functools.partial(np.concatenate, axis=0)
    return write_map(
        out, cat([np.asarray(db.descriptors, np.float32) for db in dbs]), cat(poses),
        cat([db.stamps for db in dbs]), cat([db.frame_ids for db in dbs]), first.describer_identity,
        crop=first.schema['crop'], pca=first.pca,
        source={'merged': [str(db.path) for db in dbs],
                **({'common_frame': first.schema['source']['common_frame']} if _frame_of(first) else {})},
        dtype=first.schema['dtype'], overwrite=overwrite,
        bevs=None if first.bevs is None else cat([db.bevs for db in dbs]), camera_mount=first.camera_mount,
        view_yaw=cat([db.view_yaw for db in dbs]), views=first.schema.get('views'),
        sources=(records, cat(row_source)), local=None if first.local is None else cat([db.local for db in dbs]),
    )


def _frame_of(db: MapDatabase):
    return map_common_frame(db.schema, db.path)


def map_common_frame(schema: dict, path: str | Path):
    """The :class:`~i2p_rec_core.datasets.kitti.CommonFrame` a map's schema records (``source.common_frame``: the
    frame its drive shares with other drives of the place), or None; DatabaseError naming ``path``'s schema.json
    when the record is bad."""
    from .datasets.kitti import checked_common_frame
    from .errors import DataError

    d = (schema.get('source') or {}).get('common_frame')
    if d is None:
        return None
    try:
        return checked_common_frame(d, f'{Path(path) / _SCHEMA} source.common_frame')
    except DataError as err:
        raise DatabaseError(str(err)) from None


def read_map_schema(path: str | Path) -> dict:
    """A map directory's schema.json, checked as :meth:`MapDatabase.load` checks it (DatabaseError naming the file),
    without loading its arrays."""
    return _read_schema(Path(path))


def _poses_in_first_frame(dbs: list[MapDatabase]) -> list[np.ndarray]:
    frames = [_frame_of(db) for db in dbs]
    if all(f is None for f in frames):
        return [db.poses for db in dbs]
    for db, f in zip(dbs, frames):
        if f is None or f.name != frames[0].name:
            what = 'declares no common frame' if f is None else f'is of "{f.name}"'
            msg = (f'{db.path}: cannot merge into {dbs[0].path} (of "{frames[0].name}"): it {what}, so the poses '
                   'are not in one frame')
            raise DatabaseError(msg)
    return [f.into(frames[0]) @ db.poses for f, db in zip(frames, dbs)]


def whiten_map(path: str | Path, dim: int, power: float = 0.5) -> Path:
    """Replace the map at ``path`` (unwhitened, unindexed) by the same map with its rows PCA-whitened to ``dim``
    dimensions, fitted on its own rows (:func:`~i2p_rec_core.retrieval.search.fit_pca`, ``power``); atomic, as
    :func:`write_map`. How ``build-map --bag`` whitens the map it merged from several bags (docs/design.md, "W4")."""
    from .retrieval.search import fit_pca

    db = MapDatabase.load(path)
    if db.pca is not None or db.index is not None:
        msg = f'{path}: already {"whitened" if db.pca is not None else "indexed"}; whiten a plain map, before indexing'
        raise DatabaseError(msg)
    desc = np.asarray(db.descriptors, np.float32)
    pca = fit_pca(desc, dim, True, power=power)
    s = db.schema
    sources = None if db.sources is None else (s[_SOURCES], db.sources)
    return write_map(path, pca.apply(desc), db.poses, db.stamps, db.frame_ids, db.describer_identity,
                     crop=s['crop'], source=s.get('source'), pca=pca, dtype=s['dtype'], overwrite=True,
                     bevs=db.bevs, camera_mount=db.camera_mount, skipped=s.get('scans_skipped'),
                     view_yaw=db.view_yaw, views=s.get('views'), sources=sources, local=db.local)


def _same_pca(a: PcaWhitening | None, b: PcaWhitening | None) -> bool:
    if a is None or b is None:
        return a is b
    return a.whiten == b.whiten and np.array_equal(a.mean, b.mean) and np.array_equal(a.projection, b.projection)
