"""The one object the CLI, the offline replay and the ROS node call: image(s) in, ranked map poses out.

Built once from a map + describer + depth estimator; each call walks the data path
``depth -> cloud -> BEV -> descriptor -> search`` and reports the time of every stage.
The stages are the functions of :mod:`i2p_rec_core.pipeline` called one by one, so the BEV a
query gets is exactly ``pipeline.depth_bev``'s.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bev import BevConfig, bev_from_xy, bev_image
from .calib import CameraModel
from .cloud import crop_window, depth_window_xy
from .confidence import CONFIDENCE_ROWS, place_confidence
from .database import MapDatabase
from .depth.base import DepthEstimator, check_depth
from .errors import ConfigError, DepthError
from .model.base import Describer
from .search import SearchIndex, squared_distances
from .sequence import SequenceConfig, SequenceMatcher
from .verify import VerifyConfig, verify_ranking

__all__ = ['Candidate', 'LocalizeResult', 'Localizer', 'make_depth']


@dataclass(frozen=True)
class Candidate:
    """One retrieved map scan.

    Attributes:
        rank: 1-based, best first.
        index: row in the map.
        frame: source frame id of that map scan.
        distance: L2 distance between the (normalised) descriptors.
        pose: float64 [4, 4] base_link -> map.
        position: float64 [3]; orientation: float64 [4] (qx, qy, qz, qw).
        check: the BEV check's cosine (:mod:`i2p_rec_core.verify`), None where the scan was not checked.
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
    (:mod:`i2p_rec_core.confidence`); None when the map holds no other row.
    """

    candidates: list[Candidate]
    timing_ms: dict[str, float]
    bev: np.ndarray
    confidence: float | None = None

    def to_dict(self) -> dict:
        """The JSON of ``i2p-rec localize``: ``{"candidates": [...], "confidence": c, "timing_ms": {...}}``."""
        return {'candidates': [c.to_dict() for c in self.candidates], 'confidence': self.confidence,
                'timing_ms': {k: round(v, 3) for k, v in self.timing_ms.items()}}


def make_depth(spec: str | DepthEstimator | None, require: str | None = 'stereo') -> DepthEstimator | None:
    """An estimator from a back-end name (see :mod:`i2p_rec_core.depth.factory`), an estimator, or None."""
    if spec is None:
        return None
    from .depth.factory import build_depth

    return build_depth(spec, require=require)


class Localizer:
    """Map + describer + depth -> ``localize_*`` calls returning :class:`LocalizeResult`.

    Args:
        database: the loaded map; it must have been built by ``describer`` (checked).
        describer: BEV -> descriptor (training-free or a DescriptorNet).
        depth: stereo depth estimator (default SGBM) for ``localize_stereo``.
        mono_depth: monocular depth estimator for ``localize_mono`` (none until Step 7).
        top_k: candidates returned by default.
        bev_config: the query BEV; default (and it must equal) the describer's.
        index: None for exact numpy search, or a FAISS :class:`SearchIndex` kind/object over the map.
        verify: the BEV check of the first candidates (default ``VerifyConfig()``: top 10 within 5 m);
            it runs when the map stores BEVs and ``verify.k > 1``.
        sequence: sequence matching over the last queries (:mod:`i2p_rec_core.sequence`; default off).
            When on, the Localizer keeps the stream's history: give each query its ``stamp``, one
            Localizer per stream, in stamp order (``reset_sequence`` starts a new stream).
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
        index: SearchIndex | str | None = None,
        torch_threads: int | None = 1,
        verify: VerifyConfig | None = None,
        sequence: SequenceConfig | None = None,
    ) -> None:
        database.check_describer(describer)
        if torch_threads is not None and 'torch' in sys.modules:
            # One query is a tiny workload: on 2 cores torch's second intra-op thread only adds
            # synchronisation, and when another process holds a core it is ruinous (measured for the
            # 8192-D network: 13 ms on 1 thread, 776 ms on 2). Process-wide, like every torch setting.
            sys.modules['torch'].set_num_threads(int(torch_threads))
        self.bev_config = bev_config or describer.bev_config
        if self.bev_config != describer.bev_config:
            msg = f'query BEV config {self.bev_config} differs from the describer\'s {describer.bev_config}'
            raise ConfigError(msg)
        if int(top_k) < 1:
            msg = f'top_k must be >= 1, got {top_k}'
            raise ConfigError(msg)
        self.database = database
        self.describer = describer
        self.depth = depth if depth is not None else make_depth('sgbm')
        self.mono_depth = mono_depth
        self.top_k = int(top_k)
        self.index = database.build_index(index) if isinstance(index, str) else index
        self.verify = verify or VerifyConfig()
        self.sequence = sequence or SequenceConfig()
        self._matcher = SequenceMatcher(self.sequence)

    @property
    def checks(self) -> bool:
        """Whether queries get the BEV check (the map stores BEVs and ``verify.k > 1``)."""
        return self.verify.enabled and self.database.bevs is not None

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
    ) -> Localizer:
        """Load a map and its describer.

        Args:
            model_path: a checkpoint, ``training-free``, or None = the describer the map names
                (training-free maps rebuild it from the schema; NetVLAD maps need the shipped default
                model or an explicit path whose weights hash matches the map's).
            depth: a back-end name (``sgbm``, ...; see :mod:`i2p_rec_core.depth.factory`) or an estimator;
                None means SGBM too.
            mono_depth: a mono back-end name (``mono``, ``mono:PATH``, ...) or estimator for ``localize_mono``.
            torch_threads: torch intra-op threads for the query networks (None leaves torch's setting).
            verify: the BEV check (see the class).
            sequence: sequence matching (see the class).
        """
        from .model.checkpoint import describer_for_map

        database = MapDatabase.load(map_dir)
        describer = describer_for_map(database.describer_identity, model_path)
        return cls(database, describer, make_depth(depth), make_depth(mono_depth, 'mono'), top_k, index=index,
                   torch_threads=torch_threads, verify=verify, sequence=sequence)

    # The stages -------------------------------------------------------------------------------------------

    def localize_stereo(
        self, left: np.ndarray, right: np.ndarray, camera: CameraModel, top_k: int | None = None,
        stamp: float | None = None,
    ) -> LocalizeResult:
        """Rectified uint8 left/right images ([H, W] or [H, W, 3]) of ``camera`` -> ranked map poses.

        ``stamp`` (seconds): the image time, used by sequence matching (every ``localize_*`` takes it).
        """
        t0 = self.clock()
        depth = self.depth.estimate(left, right, camera)
        return self._from_depth(depth, camera, top_k, t0, self.clock(), stamp)

    def localize_mono(self, image: np.ndarray, camera: CameraModel, top_k: int | None = None,
                      stamp: float | None = None) -> LocalizeResult:
        """One uint8 image -> ranked map poses, through the mono depth backend."""
        if self.mono_depth is None:
            msg = ('no mono depth backend configured: localize_mono needs a monocular depth estimator '
                   '(pass mono_depth=...); use localize_stereo with a stereo pair meanwhile')
            raise DepthError(msg)
        t0 = self.clock()
        depth = self.mono_depth.estimate(image, None, camera)
        return self._from_depth(depth, camera, top_k, t0, self.clock(), stamp)

    def localize_depth(self, depth: np.ndarray, camera: CameraModel, top_k: int | None = None,
                       stamp: float | None = None) -> LocalizeResult:
        """Any float [H, W] metric depth map of ``camera`` (0 = none), e.g. the LiDAR oracle -> ranked map poses."""
        t0 = self.clock()
        depth = check_depth(depth, (camera.height, camera.width), 'localize_depth')
        return self._from_depth(depth, camera, top_k, t0, t0, stamp)

    def localize_cloud(self, points_bev: np.ndarray, top_k: int | None = None,
                       stamp: float | None = None) -> LocalizeResult:
        """float [N, >=3] points already in the BEV frame (x right, y forward, z up) -> ranked map poses."""
        t0 = self.clock()
        pts = np.asarray(points_bev)
        if pts.ndim != 2 or pts.shape[1] < 3:
            msg = f'points must be [N, >=3] in the BEV frame, got shape {pts.shape}'
            raise ConfigError(msg)
        if not np.all(np.isfinite(pts[:, :3])):
            msg = 'points hold NaN or inf'
            raise ConfigError(msg)
        pts = crop_window(pts[:, :3], self.bev_config)
        return self._from_points(pts, top_k, {'depth': 0.0}, t0, self.clock(), stamp)

    def localize_bev(self, bev: np.ndarray, top_k: int | None = None, stamp: float | None = None) -> LocalizeResult:
        """A ready float32 [rows, cols] BEV image -> ranked map poses (describe + search only)."""
        t0 = self.clock()
        bev = np.asarray(bev, dtype=np.float32)
        return self._describe_and_search(bev, top_k, {'depth': 0.0, 'cloud': 0.0, 'bev': 0.0}, t0, stamp)

    def _from_depth(self, depth: np.ndarray, camera: CameraModel, top_k, t0: float, t1: float,
                    stamp: float | None) -> LocalizeResult:
        # pipeline.depth_bev, stage by stage
        x, y = depth_window_xy(depth, camera, self.bev_config)
        t2 = self.clock()
        bev = bev_from_xy(x, y, self.bev_config)
        t3 = self.clock()
        timing = {'depth': (t1 - t0) * 1000, 'cloud': (t2 - t1) * 1000, 'bev': (t3 - t2) * 1000}
        return self._describe_and_search(bev, top_k, timing, t0, stamp)

    def _from_points(self, pts: np.ndarray, top_k, timing: dict, t0: float, t1: float,
                     stamp: float | None) -> LocalizeResult:
        t2 = self.clock()
        bev = bev_image(pts, self.bev_config)
        t3 = self.clock()
        timing = {**timing, 'cloud': (t2 - t1) * 1000, 'bev': (t3 - t2) * 1000}
        return self._describe_and_search(bev, top_k, timing, t0, stamp)

    def reset_sequence(self) -> None:
        """Forget the query history of sequence matching (a new stream starts)."""
        self._matcher.reset()

    def _search(self, query: np.ndarray, n: int, stamp: float | None) -> tuple[np.ndarray, np.ndarray]:
        """The first ``n`` map rows and their distances: the index's, or with sequence matching the
        sequence distances of an exact search over every row."""
        db = self.database
        if not self.sequence.enabled:
            return db.search(query, n, self.index)
        single = np.sqrt(squared_distances(query, db.descriptors, db.squared_norms)[0])
        seq = self._matcher.push(single, stamp)
        n = min(n, len(seq))
        order = np.argpartition(seq, n - 1)[:n] if n < len(seq) else np.arange(len(seq))
        order = order[np.argsort(seq[order], kind='stable')]
        return order[None], seq[order][None].astype(np.float32)

    def _describe_and_search(self, bev: np.ndarray, top_k, timing: dict, t0: float,
                             stamp: float | None = None) -> LocalizeResult:
        t3 = self.clock()
        query = self.database.project_queries(self.describer.describe(bev[None]))
        t4 = self.clock()
        k = self.top_k if top_k is None else int(top_k)
        db = self.database
        idx, dist = self._search(query, max(k, self.verify.k if self.checks else 1, CONFIDENCE_ROWS), stamp)
        t5 = self.clock()
        keep = idx[0] >= 0
        idx, dist = idx[0][keep], dist[0][keep]
        check = np.full(len(idx), np.nan, dtype=np.float32)
        # The confidence looks at the first CONFIDENCE_ROWS rows of the descriptor ranking, however deep
        # the caller asked, so the node and an offline replay (which asks deeper) agree.
        conf_rows, conf_dist = idx[:CONFIDENCE_ROWS], dist[:CONFIDENCE_ROWS]
        if self.checks:
            new, check = verify_ranking(idx[None], bev[None], db.bevs, db.positions, self.verify)
            where = {int(i): j for j, i in enumerate(idx)}
            dist = dist[[where[int(i)] for i in new[0]]]
            idx, check = new[0], check[0]
        t6 = self.clock()
        confidence = None  # tens of microseconds: counted in 'total' only
        if len(idx):
            if idx[0] not in conf_rows:  # a check deeper than CONFIDENCE_ROWS moved the answer up
                conf_rows, conf_dist = np.append(conf_rows, idx[0]), np.append(conf_dist, dist[0])
            confidence = place_confidence(int(idx[0]), conf_rows, conf_dist, db.positions)
        idx, dist, check = idx[:k], dist[:k], check[:k]
        candidates = [
            Candidate(rank=r + 1, index=int(i), frame=int(db.frame_ids[i]), distance=float(d),
                      pose=db.poses[i].copy(), position=db.positions[i].copy(), orientation=db.orientations[i].copy(),
                      check=None if np.isnan(c) else float(c))
            for r, (i, d, c) in enumerate(zip(idx, dist, check))
        ]
        t7 = self.clock()
        timing = {**timing, 'descriptor': (t4 - t3) * 1000, 'search': (t5 - t4) * 1000, 'check': (t6 - t5) * 1000,
                  'total': (t7 - t0) * 1000}
        return LocalizeResult(candidates, timing, bev, confidence)
