"""The one object the CLI, the offline replay, the evaluation and the ROS node call: a frame in, ranked map poses out.

Built once from a map + describer + depth estimator; :meth:`Localizer.localize` walks the data path
``depth -> cloud -> BEV -> descriptor -> search -> BEV check -> confidence`` for one :class:`Query` and
reports the time of every stage. The geometric stages are those of :mod:`i2p_rec_core.pipeline` called one
by one, so the BEV a query gets is exactly ``pipeline.depth_bev``'s.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .bev import BevConfig, bev_counts, bev_from_counts, bev_from_xy, bev_image
from .calib import CameraModel, CameraMount
from .cloud import crop_window, cut_depth, depth_window_xyz, follow_lidar_edge
from .depth.base import DepthEstimator, check_depth
from .errors import ConfigError, DepthError, FrameRefused
from .geometry import pose_to_position_quaternion
from .map import MapDatabase
from .model.base import Describer, has_local_features
from .model.ensemble import describer_windows
from .pipeline import depth_bev
from .retrieval.check import VerifyConfig, verify_ranking
from .retrieval.confidence import CONFIDENCE_ROWS, place_confidence
from .retrieval.rerank import rerank_by_matches
from .retrieval.search import SearchIndex, squared_distances
from .retrieval.sequence import SequenceConfig, SequenceMatcher, lane_rates

__all__ = ['DEFAULT_MIN_BEV_CELLS', 'INDEX_CHOICES', 'Candidate', 'FrameGate', 'LocalizeResult', 'Localizer', 'Query',
           'QueryKind', 'lateral_average', 'lateral_shifts', 'limit_query_threads', 'make_depth']

QueryKind = Literal['stereo', 'mono', 'depth', 'cloud', 'bev']

#: FrameGate.min_bev_cells: chosen on validation town 79 (docs/place_node.md, "Frames that carry no place")
DEFAULT_MIN_BEV_CELLS = 400


@dataclass(frozen=True)
class Query:
    """One frame to localize; make it with a constructor, which says what the frame gives:

    * :meth:`stereo` - rectified uint8 left/right images ([H, W] or [H, W, 3]) of ``camera``;
    * :meth:`mono` - one uint8 image (through the mono depth back-end), with the camera's odometry pose
      ``T_odom_cam`` (float [4, 4], optical frame -> a fixed odometry frame) for motion stereo;
    * :meth:`from_depth` - a float [H, W] metric depth map of ``camera`` (0 = none), e.g. the LiDAR oracle, or
      :meth:`Localizer.estimate_depth`'s (its ``depth_ms``: the time the depth took, reported as the depth stage;
      its ``band_columns``: the leftmost columns the BEV check leaves out, as the back-end's ``band_columns``);
    * :meth:`from_cloud` - float [N, >=3] points already in the BEV frame (x right, y forward, z up);
    * :meth:`from_bev` - a ready float32 [rows, cols] BEV image (describe + search only).
    """

    kind: QueryKind
    camera: CameraModel | None = None
    left: np.ndarray | None = None
    right: np.ndarray | None = None
    depth: np.ndarray | None = None
    points: np.ndarray | None = None
    bev: np.ndarray | None = None
    pose: np.ndarray | None = None
    depth_ms: float = 0.0
    band_columns: int = 0

    @classmethod
    def stereo(cls, left: np.ndarray, right: np.ndarray, camera: CameraModel) -> Query:
        return cls('stereo', camera, left=left, right=right)

    @classmethod
    def mono(cls, image: np.ndarray, camera: CameraModel, pose: np.ndarray | None = None) -> Query:
        return cls('mono', camera, left=image, pose=None if pose is None else np.asarray(pose, dtype=np.float64))

    @classmethod
    def from_depth(cls, depth: np.ndarray, camera: CameraModel, depth_ms: float = 0.0, band_columns: int = 0
                   ) -> Query:
        if not isinstance(band_columns, int) or isinstance(band_columns, bool) or band_columns < 0:
            msg = f'band_columns must be an integer >= 0, got {band_columns!r}'
            raise ConfigError(msg)
        return cls('depth', camera, depth=depth, depth_ms=float(depth_ms), band_columns=band_columns)

    @classmethod
    def from_cloud(cls, points_bev: np.ndarray) -> Query:
        pts = np.asarray(points_bev)
        if pts.ndim != 2 or pts.shape[1] < 3:
            msg = f'points must be [N, >=3] in the BEV frame, got shape {pts.shape}'
            raise ConfigError(msg)
        if not np.all(np.isfinite(pts[:, :3])):
            msg = 'points hold NaN or inf'
            raise ConfigError(msg)
        return cls('cloud', points=pts)

    @classmethod
    def from_bev(cls, bev: np.ndarray) -> Query:
        return cls('bev', bev=np.asarray(bev, dtype=np.float32))


@dataclass(frozen=True)
class FrameGate:
    """When a frame is refused (:class:`~i2p_rec_core.errors.FrameRefused`) instead of answered: it carries no
    place to look up, and an answer would only be a guess with a pose attached.

    Attributes:
        min_width, min_height: smallest image [px] (a depth back-end needs room for its disparities and its
            windows; an 8 x 8 image is a broken driver, not a view).
        min_image_std: least standard deviation of the grey levels (sampled every 4th pixel): a lens cap, a
            night, a dead or saturated camera give blank frames.
        min_bev_cells: least number of occupied cells of the query BEV (out of 125 x 125): depth found almost
            no surface in the window (noise, fog, a wall in front of the lens). Chosen on validation
            (docs/place_node.md, "Frames that carry no place").
    """

    min_width: int = 64
    min_height: int = 32
    min_image_std: float = 1.0
    min_bev_cells: int = DEFAULT_MIN_BEV_CELLS

    def __post_init__(self) -> None:
        for name in ('min_width', 'min_height', 'min_bev_cells'):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                msg = f'frame gate {name} must be an integer >= 0, got {value!r}'
                raise ConfigError(msg)
        if not np.isfinite(self.min_image_std) or self.min_image_std < 0:
            msg = f'frame gate min_image_std must be a finite number >= 0, got {self.min_image_std!r}'
            raise ConfigError(msg)

    def check_images(self, *images: np.ndarray | None) -> None:
        """Refuse images too small or featureless (cheap: before any depth is computed)."""
        for img in images:
            if img is None:
                continue
            a = np.asarray(img)
            if a.ndim < 2 or a.shape[1] < self.min_width or a.shape[0] < self.min_height:
                shape = 'x'.join(str(n) for n in a.shape[1::-1]) if a.ndim >= 2 else str(a.shape)
                detail = f'{shape} image, the least is {self.min_width}x{self.min_height}'
                raise FrameRefused('image too small', detail)
            std = float(a[::4, ::4].std())
            if std < self.min_image_std:
                detail = f'grey-level spread {std:.2f} < {self.min_image_std:g} (a blank, dark or saturated image)'
                raise FrameRefused('featureless image', detail)

    def check_bev(self, bev: np.ndarray) -> None:
        """Refuse a (nearly) empty BEV."""
        cells = int(np.count_nonzero(bev))
        if cells < self.min_bev_cells:
            detail = f'{cells} occupied BEV cells < {self.min_bev_cells} (depth found almost no surface in the window)'
            raise FrameRefused('empty BEV', detail)


@dataclass(frozen=True)
class Candidate:
    """One retrieved map scan.

    Attributes:
        rank: 1-based, best first.
        index: row in the map.
        frame: source frame id of that map scan.
        distance: L2 distance between the (normalised) descriptors.
        pose: float64 [4, 4] base_link -> map: the map scan's, or with a camera mount the query robot's.
        position: float64 [3]; orientation: float64 [4] (qx, qy, qz, qw).
        check: the BEV check's cosine (:mod:`i2p_rec_core.retrieval.check`), None where the scan was not checked.
    """

    rank: int
    index: int
    frame: int
    distance: float
    pose: np.ndarray
    position: np.ndarray
    orientation: np.ndarray
    check: float | None = None

    def to_dict(self) -> dict:
        """JSON-ready: rank, index, frame, distance, check, position, orientation."""
        return {'rank': self.rank, 'index': self.index, 'frame': self.frame, 'distance': self.distance,
                'check': self.check, 'position': self.position.tolist(), 'orientation': self.orientation.tolist()}


@dataclass(frozen=True)
class LocalizeResult:
    """Ranked candidates (best first), per-stage times in ms and the query BEV (float32 [rows, cols]).

    ``confidence``: how distinct the top-1's place is from the best other place in the map, in [0, 1]
    (:mod:`i2p_rec_core.retrieval.confidence`); None when the map holds no other (allowed) row.
    """

    candidates: list[Candidate]
    timing_ms: dict[str, float]
    bev: np.ndarray
    confidence: float | None = None

    def to_dict(self) -> dict:
        """The JSON of ``i2p-rec localize``: ``{"candidates": [...], "confidence": c, "timing_ms": {...}}``."""
        return {'candidates': [c.to_dict() for c in self.candidates], 'confidence': self.confidence,
                'timing_ms': {k: round(v, 3) for k, v in self.timing_ms.items()}}


def lateral_shifts(bev: np.ndarray, cells: int) -> np.ndarray:
    """float32 [3, ...] a query's BEV (or its windows, [W, rows, cols]) as it is and shifted ``cells`` columns to
    each side (x, across the camera's view), the columns that come in at the edge empty."""
    b = np.asarray(bev, dtype=np.float32)
    out = np.zeros((3, *b.shape), dtype=np.float32)
    out[0] = b
    out[1][..., cells:] = b[..., :-cells]
    out[2][..., :-cells] = b[..., cells:]
    return out


def lateral_average(descriptors: np.ndarray) -> np.ndarray:
    """float32 [1, D]: the mean of :func:`lateral_shifts`' descriptors, scaled to the unshifted one's norm."""
    d = np.asarray(descriptors, dtype=np.float32)
    mean = d.mean(axis=0, keepdims=True)
    norm = float(np.linalg.norm(mean))
    return mean * (float(np.linalg.norm(d[0])) / norm) if norm > 0 else d[:1]


def _follow(rows: np.ndarray, values: np.ndarray, reordered: np.ndarray) -> np.ndarray:
    """``values`` (one per row of ``rows``) in the order of ``reordered``, a permutation of ``rows``."""
    where = {int(i): j for j, i in enumerate(rows)}
    return values[[where[int(i)] for i in reordered]]


def make_depth(spec: str | DepthEstimator | None, require: str | None = 'stereo') -> DepthEstimator | None:
    """An estimator from a back-end name (see :mod:`i2p_rec_core.depth.factory`), an estimator, or None."""
    if spec is None:
        return None
    from .depth.factory import build_depth

    return build_depth(spec, require=require)


#: what ``index`` may name besides a FAISS kind
INDEX_CHOICES = ('map', 'exact', 'faiss', 'milvus')


def _resolve_index(database: MapDatabase, index: SearchIndex | str | None) -> SearchIndex | None:
    if index is None or index == 'map':
        return database.index
    if not isinstance(index, str):
        return index
    if index == 'exact':
        return None
    if index in ('faiss', 'milvus'):
        have = None if database.index is None else ('milvus' if database.index.kind == 'milvus' else 'faiss')
        if have != index:
            msg = (f'{database.path or "map"}: has no persisted {index} index (build one: i2p-rec map-index '
                   f'--map MAP --backend {index}{" --uri URI" if index == "milvus" else ""})')
            raise ConfigError(msg)
        return database.index
    return database.build_index(index)


def limit_query_threads(threads: int) -> None:
    """Run torch's intra-op work and numpy's BLAS (every BLAS library loaded by now: numpy's, OpenCV's) on
    ``threads`` threads, process-wide (neither library has a per-call setting).

    One query is a tiny workload. On 2 cores torch's second intra-op thread only adds synchronisation, and when
    another process holds a core it is ruinous (measured for the 8192-D network: 13 ms on 1 thread, 776 ms on 2).
    OpenBLAS's threads spin for a while after each call (the search's, the re-ranking's), holding the core that
    the stereo matcher and the other ensemble member need next: on the KITTI sample with ``sgbm-3q`` and the
    members side by side, limiting BLAS to one thread took the depth from 53 to 38 ms and the descriptor from 56
    to 29 ms a query (docs/design.md, "The query's threads").
    """
    if 'torch' in sys.modules:
        sys.modules['torch'].set_num_threads(threads)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # a ROS install without it: BLAS keeps its threads
        return
    # One product on BLAS's own threads first: an OpenBLAS held to one thread before its threads ever ran does
    # its products ~2.5x slower for the life of the process (the re-ranking's 10 x 256 x 256 similarities: 15.6 ms
    # cold, 6.2 ms after this; the node's check stage 15-17 ms before it was added).
    warm = np.ones((256, 256), dtype=np.float32)
    warm @ warm
    threadpool_limits(threads, user_api='blas')


class Localizer:
    """Map + describer + depth -> :meth:`localize` of one :class:`Query` -> :class:`LocalizeResult`.

    Args:
        database: the loaded map; it must have been built by ``describer`` (checked).
        describer: BEV -> descriptor (training-free, a DescriptorNet, or an ensemble of several windows: each
            query is then projected into every window, and the first is the BEV the gate, the check and the
            result see).
        depth: stereo depth estimator (default SGBM) for stereo queries.
        mono_depth: monocular depth estimator for mono queries (None: mono queries are refused).
        top_k: candidates returned by default.
        bev_config: the query BEV; default (and it must equal) the describer's.
        index: how the map is searched: None = the map's own persisted index (``i2p-rec map-index``) when it
            has one, else exact; ``exact`` = exact numpy search; ``faiss`` / ``milvus`` = the map's persisted
            index of that backend (a ConfigError when it has none); another FAISS kind (``flat``, ``ivf``,
            ``ivfsq``, ``hnsw``) = that index built in memory now; or a :class:`SearchIndex` (or
            :class:`~i2p_rec_core.retrieval.milvus.MilvusIndex`) over the map.
        verify: the BEV check of the first candidates (default ``VerifyConfig()``: top 10 within 5 m);
            it runs when the map stores BEVs and ``verify.k > 1``. Before it, with ``verify.rerank_k > 1`` (the
            default 10), the re-ranking by local-feature matches makes top-1 the best-matched of the first
            ``rerank_k`` when it leads the descriptor's by ``verify.rerank_lead`` matches
            (:mod:`i2p_rec_core.retrieval.rerank`), when the map stores local features and the describer has
            them (a network); the two count as the ``check`` stage of ``timing_ms``. The check scores the query
            BEV without the depth back-end's ``band_columns`` (``sgbm``'s leftmost 96 columns, matched with less
            than the full search range: docs/design.md, "The band SGBM leaves out"); the descriptor sees them.
        sequence: sequence matching over the last queries (:mod:`i2p_rec_core.retrieval.sequence`; default
            off).
            When on, the Localizer keeps the stream's history: give each query its ``stamp``, one
            Localizer per stream, in stamp order (``reset_sequence`` starts a new stream). With the default lines
            in seconds the stamps also place each query on the lines, at the map's rows a second (its stamps).
        gate: which frames are refused instead of answered (:class:`FrameGate`; default ``FrameGate()``).
        mount: where the query camera sits on its robot (:class:`~i2p_rec_core.calib.CameraMount`): its BEVs are
            then gravity-aligned, and the candidates' poses are this robot's base_link (the map's rig mount is
            in its schema). None: the camera is taken to sit as the mapping camera did (level at base_link),
            and the poses are the map scans'.
        lateral_cells: the query's BEV windows are also described shifted this many cells left and right (the
            columns that come in empty), and its descriptor is the mean of the three, scaled to the unshifted one's
            norm (:func:`lateral_average`): a second drive keeps to its lane but not to the mapping vehicle's line
            in it (docs/design.md, "J"). The re-ranking's local features and the BEV check use the unshifted BEV.
            0 = off.
    """

    #: the timer behind ``timing_ms`` (wall clock; a benchmark may set ``time.thread_time`` for CPU time)
    clock = staticmethod(time.perf_counter)

    def __init__(
        self,
        database: MapDatabase,
        describer: Describer,
        depth: DepthEstimator | None = None,
        mono_depth: DepthEstimator | None = None,
        top_k: int = 10,
        bev_config: BevConfig | None = None,
        index: SearchIndex | str | None = None,  # or a MilvusIndex
        torch_threads: int | None = 1,
        verify: VerifyConfig | None = None,
        sequence: SequenceConfig | None = None,
        gate: FrameGate | None = None,
        mount: CameraMount | None = None,
        runtime: str = 'auto',
        parallel: bool = True,
        lateral_cells: int = 0,
    ) -> None:
        database.check_describer(describer)
        if not isinstance(lateral_cells, int) or isinstance(lateral_cells, bool) or not 0 <= lateral_cells <= 5:
            msg = f'lateral_cells must be an integer 0 to 5 BEV cells, got {lateral_cells!r}'
            raise ConfigError(msg)
        self.lateral_cells = lateral_cells
        if torch_threads is not None:
            limit_query_threads(int(torch_threads))
        self.bev_config = bev_config or describer.bev_config
        if self.bev_config != describer.bev_config:
            msg = f'query BEV config {self.bev_config} differs from the describer\'s {describer.bev_config}'
            raise ConfigError(msg)
        if int(top_k) < 1:
            msg = f'top_k must be >= 1, got {top_k}'
            raise ConfigError(msg)
        from .model.runtime import for_queries

        self.database = database
        self.describer = for_queries(describer, runtime, threads=int(torch_threads or 1), parallel=parallel)
        # a window with a ceiling cuts the query at the same margin above the map's own LiDAR edge, when it has one
        edge = database.lidar_edge_deg
        self.bev_config = follow_lidar_edge(self.bev_config, edge)
        self.windows = tuple(follow_lidar_edge(w, edge) for w in describer_windows(describer))
        self.depth = depth if depth is not None else make_depth('sgbm')
        self.mono_depth = mono_depth
        self.top_k = int(top_k)
        self.index = _resolve_index(database, index)
        self.verify = verify or VerifyConfig()
        self.sequence = sequence or SequenceConfig()
        lanes = database.view_lanes() if database.views > 1 else None
        on = self.sequence.enabled and self.sequence.lines == 'seconds'
        rates = lane_rates(database.stamps, lanes) if on else None
        self._matcher = SequenceMatcher(self.sequence, lanes, rates)
        self.gate = gate or FrameGate()
        self.set_mount(mount)

    @property
    def sequence_rates(self) -> list[float | None] | None:
        """Each sequence lane's map rows a second, as the lines in seconds use them (None: lines in frames, or
        sequence matching off; a lane's None: that lane's stamps give no rate, so its lines are in frames)."""
        return self._matcher.rates

    @property
    def checks(self) -> bool:
        """Whether queries get the BEV check (the map stores BEVs and ``verify.k > 1``)."""
        return self.verify.enabled and self.database.bevs is not None

    @property
    def reranks(self) -> bool:
        """Whether queries get the re-ranking by local-feature matches (``verify.rerank_k > 1``, the map stores
        local features and the describer computes them)."""
        return (self.verify.rerank_k > 1 and self.database.local is not None
                and has_local_features(self.describer))

    def __repr__(self) -> str:
        return (f'Localizer(map={self.database!r}, describer={self.describer!r}, '
                f'depth={type(self.depth).__name__}, top_k={self.top_k})')

    @classmethod
    def from_paths(
        cls,
        map_dir: str | Path,
        model_path: str | Path | None = None,
        depth: str | DepthEstimator | None = 'sgbm',
        mono_depth: str | DepthEstimator | None = None,
        top_k: int = 10,
        index: str | None = None,
        torch_threads: int | None = 1,
        verify: VerifyConfig | None = None,
        sequence: SequenceConfig | None = None,
        gate: FrameGate | None = None,
        mount: CameraMount | None = None,
        runtime: str = 'auto',
        parallel: bool = True,
        lateral_cells: int = 0,
    ) -> Localizer:
        """Load a map and its describer.

        Args:
            model_path: a checkpoint, ``training-free``, or None = the describer the map names
                (training-free maps rebuild it from the schema; NetVLAD maps need the shipped default
                model or an explicit path whose weights hash matches the map's).
            depth: a back-end name (``sgbm``, ...; see :mod:`i2p_rec_core.depth.factory`) or an estimator;
                None means SGBM too.
            mono_depth: a mono back-end name (``mono``, ``mono:PATH``, ...) or estimator for mono queries.
            torch_threads: threads of torch's and BLAS's work for queries (:func:`limit_query_threads`, process-wide;
            None leaves both as they are).
            verify: the BEV check (see the class).
            sequence: sequence matching (see the class).
            gate: the refusal of frames that carry no place (see the class).
            mount: the query camera's mount on its robot (see the class).
            runtime, parallel: what runs the describer's networks (see the class).
            lateral_cells: the query also described shifted sideways (see the class).
        """
        from .model.checkpoint import describer_for_map

        database = MapDatabase.load(map_dir)
        describer = describer_for_map(database.describer_identity, model_path)
        return cls(database, describer, make_depth(depth), make_depth(mono_depth, 'mono'), top_k, index=index,
                   torch_threads=torch_threads, verify=verify, sequence=sequence, gate=gate, mount=mount,
                   runtime=runtime, parallel=parallel, lateral_cells=lateral_cells)

    # The one entry point -----------------------------------------------------------------------------

    def localize(self, query: Query, top_k: int | None = None, stamp: float | None = None,
                 allowed: np.ndarray | None = None) -> LocalizeResult:
        """One frame -> ranked map poses: ``depth -> cloud -> BEV -> descriptor -> search -> check``.

        Args:
            query: what the frame gives (:class:`Query`: a stereo pair, a mono image, or a depth map,
                cloud or BEV computed elsewhere); the stages it already holds are skipped (timed as 0; a depth
                from :meth:`estimate_depth` as it took there).
            top_k: candidates returned (default: the Localizer's).
            stamp: the frame's time in seconds, for sequence matching (one Localizer per stream, in order).
            allowed: bool [N], the map rows this query may be answered by (an evaluation protocol's
                exclusions, e.g. the query's own pass in a revisit test); None = every row. The ranking,
                the BEV check and the confidence all see the allowed rows only.

        Raises:
            FrameRefused: the frame carries no place (:class:`FrameGate`): nothing is answered.
        """
        t0 = self.clock()
        allowed = self._check_allowed(allowed)
        kind = query.kind
        if kind == 'bev':
            if len(self.windows) > 1:
                msg = (f'a ready BEV cannot be described by an ensemble of {len(self.windows)} windows: send the '
                       'frame, its depth or its cloud')
                raise ConfigError(msg)
            bev = np.asarray(query.bev, dtype=np.float32)
            self.gate.check_bev(bev)
            return self._describe_and_search(bev, top_k, {'depth': 0.0, 'cloud': 0.0, 'bev': 0.0}, t0, stamp,
                                             allowed)
        if kind == 'cloud':
            pts = crop_window(query.points[:, :3], self.bev_config)
            t2 = self.clock()
            bev = bev_image(pts, self.bev_config)
            self.gate.check_bev(bev)
            windows = self._other_windows(lambda w: bev_image(crop_window(query.points[:, :3], w), w), bev)
            t3 = self.clock()
            timing = {'depth': 0.0, 'cloud': (t2 - t0) * 1000, 'bev': (t3 - t2) * 1000}
            return self._describe_and_search(bev, top_k, timing, t0, stamp, allowed, windows)
        camera = query.camera if self.mount is None else query.camera.with_mount(self.mount)
        if kind == 'depth':
            depth = check_depth(query.depth, (camera.height, camera.width), 'localize')
            # 'total' counts a depth estimated beforehand (estimate_depth) as if it had run here
            depth_ms, t1, start = query.depth_ms, t0, t0 - query.depth_ms / 1000
            band = query.band_columns
        else:
            depth = self._estimate(query, camera, stamp)
            t1, start = self.clock(), t0
            depth_ms = (t1 - t0) * 1000
            band = self._band_columns(query)
        # pipeline.depth_bev, stage by stage; the windows that differ only in their ground cut or ceiling share one
        # projection
        xyz = depth_window_xyz(depth, camera, self.bev_config)
        x, y = cut_depth(*xyz, self.bev_config)
        t2 = self.clock()
        counts = bev_counts(x, y, self.bev_config)
        bev = bev_from_counts(counts)
        self.gate.check_bev(bev)
        check_bev = self._check_bev(depth, camera, band, counts) if band and self.checks else None
        uncut = {self.bev_config.bounds: xyz}

        def project(w: BevConfig) -> np.ndarray:
            base = w.bounds
            if base not in uncut:
                uncut[base] = depth_window_xyz(depth, camera, w)
            return bev_from_xy(*cut_depth(*uncut[base], w), w)

        windows = self._other_windows(project, bev)
        t3 = self.clock()
        timing = {'depth': depth_ms, 'cloud': (t2 - t1) * 1000, 'bev': (t3 - t2) * 1000}
        return self._describe_and_search(bev, top_k, timing, start, stamp, allowed, windows, check_bev)

    def estimate_depth(self, query: Query, stamp: float | None = None) -> Query:
        """The depth stage of :meth:`localize` alone: a stereo or mono query -> :meth:`Query.from_depth` of its
        depth map, with the stage's time in ``depth_ms``; any other query as it is. ``localize`` of the result
        answers as ``localize`` of ``query`` would, its timing the same stages. For a caller that estimates the
        next frame's depth while this one is described and searched (place_node's two-stage worker): the depth
        back-ends are used by this call only, the rest by ``localize``, so one thread may run each, in order.

        Raises:
            FrameRefused: a blank or too small image (:class:`FrameGate`).
            DepthError: a mono query and no mono depth back-end.
        """
        if query.kind not in ('stereo', 'mono'):
            return query
        t0 = self.clock()
        camera = query.camera if self.mount is None else query.camera.with_mount(self.mount)
        depth = self._estimate(query, camera, stamp)
        return Query.from_depth(depth, query.camera, depth_ms=(self.clock() - t0) * 1000,
                                band_columns=self._band_columns(query))

    def _band_columns(self, query: Query) -> int:
        """The leftmost depth columns the BEV check leaves out for a stereo or mono query: its back-end's
        ``band_columns`` (SGBM's band matched with less than the full search range, whose depths are the image's
        least accurate on a real rig: docs/design.md, "The band SGBM leaves out"), else 0."""
        band = getattr(self._estimator(query), 'band_columns', 0)
        return band if isinstance(band, int) and not isinstance(band, bool) and band > 0 else 0

    def _check_bev(self, depth: np.ndarray, camera: CameraModel, band: int, counts: np.ndarray) -> np.ndarray:
        """The query BEV the check scores: the depth's without its leftmost ``band`` columns. With no ground cut
        it is ``counts`` less the band's own (the same image as projecting the depth with the band blanked; a
        ceiling keeps or drops each point alone, so it subtracts as well)."""
        cfg = self.bev_config
        if cfg.ground_cut is None:
            bx, by = cut_depth(*depth_window_xyz(depth, camera, cfg, columns=band), cfg)
            return bev_from_counts(counts - bev_counts(bx, by, cfg))
        blank = np.array(depth, dtype=np.float32)
        blank[:, :band] = 0
        return depth_bev(blank, camera, cfg)

    def _estimator(self, query: Query) -> DepthEstimator | None:
        """The depth back-end of a stereo or mono query."""
        return self.depth if query.kind == 'stereo' else self.mono_depth

    def _estimate(self, query: Query, camera: CameraModel, stamp: float | None) -> np.ndarray:
        """A stereo or mono query's depth map (its images checked by the gate first)."""
        self.gate.check_images(query.left, query.right)
        estimator = self._estimator(query)
        if estimator is None:
            msg = ('no mono depth backend configured: a mono query needs a monocular depth estimator '
                   '(pass mono_depth=...); localize a stereo pair meanwhile')
            raise DepthError(msg)
        if getattr(estimator, 'needs_motion', False):  # motion stereo: the frame's pose and time too
            return estimator.estimate(query.left, None, camera, pose=query.pose, stamp=stamp)
        return estimator.estimate(query.left, query.right, camera)

    def _other_windows(self, project, bev: np.ndarray) -> np.ndarray | None:
        """float32 [W, rows, cols]: ``bev`` (the first window's) and the query projected into each other window
        of an ensemble describer; None for a describer of one window."""
        if len(self.windows) == 1:
            return None
        return np.stack([bev, *(project(w) for w in self.windows[1:])])

    def _check_allowed(self, allowed: np.ndarray | None) -> np.ndarray | None:
        if allowed is None:
            return None
        a = np.asarray(allowed)
        if a.shape != (len(self.database),) or a.dtype != bool:
            msg = f'allowed must be bool [{len(self.database)}] (one flag per map row), got {a.dtype} {list(a.shape)}'
            raise ConfigError(msg)
        return a

    def set_mount(self, mount: CameraMount | None) -> None:
        """The query camera's mount (see the class); a node that learns it from /tf_static sets it late."""
        # With a mount an answer (a map scan's base_link) becomes this robot's base_link:
        # T_map_base = T_map_scan @ T_scan_level @ T_level_base, the two rigs' level frames (the same view) brought
        # together in what a BEV tells: x, y and heading. Its height is the map scan's base (a BEV is a ground
        # plan: it cannot tell how high a camera is). Without a mount, the answer is the map scan's pose.
        fix = None
        if mount is not None:
            mapping = self.database.camera_mount
            fix = (mapping.T_base_level if mapping is not None else np.eye(4)) @ np.linalg.inv(mount.T_base_level)
            fix[2, 3] = 0.0  # level frames differ by a heading only: the fix is planar
        self.mount, self._pose_fix = mount, fix

    def _candidate(self, r: int, i: int, distance: float, check: float) -> Candidate:
        db = self.database
        if self._pose_fix is None:
            pose, position, orientation = db.poses[i].copy(), db.positions[i].copy(), db.orientations[i].copy()
        else:
            pose = db.poses[i] @ self._pose_fix
            position, orientation = pose_to_position_quaternion(pose[None])
            position, orientation = position[0], orientation[0]
        return Candidate(rank=r + 1, index=i, frame=int(db.frame_ids[i]), distance=distance, pose=pose,
                         position=position, orientation=orientation, check=None if np.isnan(check) else float(check))

    def reset_sequence(self, matching: bool = True, depth: bool = True) -> None:
        """A new stream starts: forget the query history of sequence matching (``matching``), and the past frames
        of a mono depth back-end that keeps them (motion stereo; ``depth``). A two-stage caller resets each from
        the thread that uses it (:meth:`estimate_depth`)."""
        if matching:
            self._matcher.reset()
        reset = getattr(self.mono_depth, 'reset', None)
        if depth and reset is not None:
            reset()

    def _search(self, query: np.ndarray, n: int, stamp: float | None,
                allowed: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The first ``n`` allowed map rows and their distances (int64 [n'], float32 [n'], best first): the
        index's, or with sequence matching the sequence distances of an exact search over every row."""
        db = self.database
        if self.sequence.enabled:
            single = np.sqrt(squared_distances(query, db.descriptors, db.squared_norms)[0])
            seq = self._matcher.push(single, stamp)  # the history holds every row; the mask only picks answers
            if allowed is not None:
                seq = np.where(allowed, seq, np.inf)
            n = min(n, len(seq) if allowed is None else int(allowed.sum()))
            if n <= 0:
                return np.zeros(0, np.int64), np.zeros(0, np.float32)
            order = np.argpartition(seq, n - 1)[:n] if n < len(seq) else np.arange(len(seq))
            order = order[np.argsort(seq[order], kind='stable')]
            return order, seq[order].astype(np.float32)
        # Enough rows that the first n allowed ones are among them (exact search).
        excluded = 0 if allowed is None else len(allowed) - int(allowed.sum())
        idx, dist = db.search(query, min(len(db), n + excluded), self.index)
        idx, dist = idx[0], dist[0]
        keep = idx >= 0
        if allowed is not None:
            keep &= allowed[np.clip(idx, 0, None)]
        return idx[keep][:n], dist[keep][:n]

    def _describe_and_search(self, bev: np.ndarray, top_k, timing: dict, t0: float, stamp: float | None,
                             allowed: np.ndarray | None, windows: np.ndarray | None = None,
                             check_bev: np.ndarray | None = None) -> LocalizeResult:
        t3 = self.clock()
        local = None
        described = (bev if windows is None else windows)[None]
        if self.lateral_cells:
            described = lateral_shifts(described[0], self.lateral_cells)
        if self.reranks:
            desc, local = self.describer.describe_local(described)
            local = local[:1]
        else:
            desc = self.describer.describe(described)
        if self.lateral_cells:
            desc = lateral_average(desc)
        query = self.database.project_queries(desc)
        t4 = self.clock()
        k = self.top_k if top_k is None else int(top_k)
        db = self.database
        n = max(k, self.verify.k if self.checks else 1, self.verify.rerank_k if local is not None else 1,
                CONFIDENCE_ROWS)
        idx, dist = self._search(query, n, stamp, allowed)
        t5 = self.clock()
        check = np.full(len(idx), np.nan, dtype=np.float32)
        # The confidence looks at the first CONFIDENCE_ROWS (allowed) rows of the descriptor ranking, however
        # deep the caller asked, so the node and an offline replay (which asks deeper) agree.
        conf_rows, conf_dist = idx[:CONFIDENCE_ROWS], dist[:CONFIDENCE_ROWS]
        t6 = t5  # a check that does not run takes no time
        if local is not None:
            new, _ = rerank_by_matches(idx, local[0], db.local, self.verify.rerank_k,
                                       min_lead=self.verify.rerank_lead, distances=dist,
                                       weight=self.verify.rerank_weight)
            idx, dist = new, _follow(idx, dist, new)
            t6 = self.clock()
        if self.checks:
            scored = bev if check_bev is None else check_bev
            new, check = verify_ranking(idx[None], scored[None], db.bevs, db.positions, self.verify,
                                        self.bev_config.cell)
            idx, dist, check = new[0], _follow(idx, dist, new[0]), check[0]
            t6 = self.clock()
        confidence = None  # tens of microseconds: counted in 'total' only
        if len(idx):
            if idx[0] not in conf_rows:  # a check deeper than CONFIDENCE_ROWS moved the answer up
                conf_rows, conf_dist = np.append(conf_rows, idx[0]), np.append(conf_dist, dist[0])
            confidence = place_confidence(int(idx[0]), conf_rows, conf_dist, db.positions)
        idx, dist, check = idx[:k], dist[:k], check[:k]
        candidates = [self._candidate(r, int(i), float(d), c) for r, (i, d, c) in enumerate(zip(idx, dist, check))]
        t7 = self.clock()
        timing = {**timing, 'descriptor': (t4 - t3) * 1000, 'search': (t5 - t4) * 1000, 'check': (t6 - t5) * 1000,
                  'total': (t7 - t0) * 1000}
        return LocalizeResult(candidates, timing, bev, confidence)
