"""Offline replay: a bag's camera topics through the Localizer -> a results bag with the node's topics.

For every stereo pair (paired by header stamp with the node's own
:class:`~msg_tools.sync.StereoSynchronizer`, so offline and live pair the same way) or mono
image, :func:`msg_tools.frame.answer_frame` (the node's frame path) gives the messages, and the
results bag gets exactly what ``place_node`` publishes:

* ``/candidates`` geometry_msgs/PoseArray, top-K map poses best first, frame ``map``,
  stamp = the left image's stamp;
* ``/scored_candidates`` sensor_msgs/PointCloud2, the same candidates as a stamped table (pose, descriptor
  distance, BEV check, confidence, map row, frame; see :mod:`msg_tools.candidates`);
* ``/best_pose`` geometry_msgs/PoseWithCovarianceStamped, every answer (unless ``publish_best_pose=False``);
* ``/initialpose`` the same type, when the hand-off (:mod:`msg_tools.handoff`, the node's policy) hands an
  answer off;
* ``/bev`` sensor_msgs/Image mono8 of the query BEV (only with ``publish_bev=True``).

Frames that carry no place are refused and counted by reason, as the node does; a jump of the image
stamps starts the pairing, the hand-off run and the sequence history over.

The node's ``/diagnostics`` describe a live input stream (rates, latency) and are not replayed.
Receive times in the results bag are the image stamps. When the input bag carries ground-truth
poses, each frame's pose is returned with the result (``ReplayResult.ground_truth``) for an offline
job to score (``i2p-rec replay`` prints recall against the map's poses).

Robustness: a missing input topic is an error before anything is written; a truncated bag is
read up to the cut (:func:`msg_tools.bag.read_messages`) and reported; unpairable stereo images,
frames before any CameraInfo, undecodable messages and inputs the Localizer rejects are skipped
and counted by reason. No step waits on anything, so nothing can hang. The results bag is
written atomically; if every frame was skipped it is still a valid (empty) bag.

``build_map_from_bag`` makes the map from a bag's own PointCloud2 + ground-truth pose topics,
with the LiDAR -> camera transform from ``/tf_static`` and the left CameraInfo.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from i2p_rec_core.errors import FrameRefused, I2PRecError

from . import topics as T
from .bag import COMMON_FRAME_KEY, BagWriter, ReadStats, custom_data, open_reader, read_messages
from .camera_info import camera_info_to_camera
from .errors import BagError
from .handoff import HandOff, HandOffConfig
from .header import stamp_to_ns
from .odometry import OdometryBuffer
from .pointcloud import pointcloud2_to_numpy
from .poses import pose_to_matrix, static_transform
from .types import RosbagsTypes

__all__ = [
    'FrameResult',
    'ReplayResult',
    'ReplayTopics',
    'bag_camera_mount',
    'bag_common_frame',
    'bag_frame_ids',
    'build_map_from_bag',
    'read_bag_common_frame',
    'read_camera_mount',
    'replay_bag',
]

#: a ranking this deep is kept for the metrics (recall@N curve up to 25), whatever top_k is published
EVAL_DEPTH = 25


@dataclass(frozen=True)
class ReplayTopics:
    """Input topic names (defaults: what ``kitti2bag`` writes). Mono replay uses the left ones."""

    left_image: str = T.LEFT_IMAGE_TOPIC
    left_info: str = T.LEFT_INFO_TOPIC
    right_image: str = T.RIGHT_IMAGE_TOPIC
    right_info: str = T.RIGHT_INFO_TOPIC
    ground_truth: str = T.GROUND_TRUTH_TOPIC
    cloud: str = T.VELODYNE_TOPIC
    tf_static: str = T.TF_STATIC_TOPIC
    #: mono with motion stereo: the robot's nav_msgs/Odometry (place_node's odom_topic)
    odometry: str = T.ODOM_TOPIC


@dataclass(frozen=True)
class FrameResult:
    """One localized frame.

    Attributes:
        stamp_ns: the left image's header stamp.
        frame: source frame number (the bag's ``i2p_rec.frames`` custom data), else the
            ordinal of the left image in the bag.
        candidates: the published top-K (``i2p_rec_core.localizer.Candidate``), best first.
        ranking: int64 [K'] map rows of the deeper ranking kept for the metrics (K' >= top-K).
        timing_ms: the Localizer's per-stage times.
        bev: float32 [rows, cols] query BEV, when ``keep_bevs``.
        confidence: the answer's confidence (:mod:`i2p_rec_core.retrieval.confidence`), None when it cannot be told.
        best_pose: whether ``/best_pose`` was written for it.
        initialpose: whether it was handed off (``/initialpose`` written).
    """

    stamp_ns: int
    frame: int
    candidates: list
    ranking: np.ndarray
    timing_ms: dict[str, float]
    bev: np.ndarray | None = None
    confidence: float | None = None
    best_pose: bool = False
    initialpose: bool = False


@dataclass(frozen=True)
class ReplayResult:
    """What a replay did: frames, skips, the bag's ground truth per frame, timing, the results bag.

    ``ground_truth``: float64 [Q, 4, 4], each localized frame's ground-truth pose from the bag (NaN where
    none lies within ``gt_slop_s``), None when the bag has no ground-truth topic. The recall figures against
    it are an offline job's (:func:`i2p_rec_core.jobs.evaluate.replay_metrics`, what ``i2p-rec replay`` prints).
    """

    out: Path
    frames: list[FrameResult]
    skipped: dict[str, int]
    truncated: str
    ground_truth: np.ndarray | None
    timing_ms: dict[str, float]
    messages_written: int
    seconds: float
    extra: dict = field(default_factory=dict)

    @property
    def gt_positions(self) -> np.ndarray | None:
        """float64 [Q, 3] ground-truth positions per frame (NaN where none), or None."""
        return None if self.ground_truth is None else self.ground_truth[:, :3, 3]

    def to_dict(self) -> dict:
        """JSON-ready summary plus one record per frame."""
        return {
            'out': str(self.out),
            'frames_localized': len(self.frames),
            'skipped': self.skipped,
            'truncated': self.truncated,
            'timing_ms_mean': {k: round(v, 3) for k, v in self.timing_ms.items()},
            'messages_written': self.messages_written,
            'seconds': round(self.seconds, 3),
            **self.extra,
            'frames': [
                {'stamp_ns': f.stamp_ns, 'frame': f.frame, 'candidates': [c.to_dict() for c in f.candidates],
                 'confidence': f.confidence, 'best_pose': f.best_pose, 'initialpose': f.initialpose,
                 'timing_ms': {k: round(v, 3) for k, v in f.timing_ms.items()}}
                for f in self.frames
            ],
        }


def bag_frame_ids(reader: Any) -> list[int] | None:
    """The ``i2p_rec.frames`` custom data of a kitti2bag bag (frame numbers in image order), or None."""
    raw = custom_data(reader).get('i2p_rec.frames')
    if raw is None:
        return None
    try:
        ids = [int(x) for x in json.loads(raw)]
    except (ValueError, TypeError):
        return None
    return ids


def bag_common_frame(reader: Any, where: str) -> Any:
    """The :class:`~i2p_rec_core.datasets.kitti.CommonFrame` a bag's drive declares (its ``i2p_rec.common_frame``
    custom data, JSON ``{"name", "T_common_base0": 12 numbers}``: the first ground-truth frame's base_link in a
    frame other drives of the place share), or None. ``where`` names the bag in errors (BagError)."""
    from i2p_rec_core.datasets.kitti import checked_common_frame
    from i2p_rec_core.errors import DataError

    raw = custom_data(reader).get(COMMON_FRAME_KEY)
    if raw is None:
        return None
    label = f'{where}: custom_data {COMMON_FRAME_KEY}'
    try:
        return checked_common_frame(json.loads(raw), label)
    except ValueError as err:  # not JSON
        msg = f'{label}: not JSON ({err})'
        raise BagError(msg) from None
    except DataError as err:
        raise BagError(str(err)) from None


def read_bag_common_frame(bag: str | Path) -> Any:
    """:func:`bag_common_frame` of the bag at ``bag`` (None when it declares none)."""
    reader = open_reader(bag)
    try:
        return bag_common_frame(reader, str(bag))
    finally:
        reader.close()


def _check_topics(reader: Any, needed: dict[str, str], bag: Path) -> None:
    have = {c.topic: c.msgtype for c in reader.connections}
    missing = [f'{t} ({what})' for t, what in needed.items() if t not in have]
    if missing:
        listing = ', '.join(sorted(have)) or 'none'
        msg = f'{bag}: missing topic(s) {", ".join(missing)}; the bag has: {listing}'
        raise BagError(msg)


def bag_camera_mount(tf_msgs: list[Any], info: Any, base_frame: str = T.BASE_FRAME) -> Any:
    """The camera's :class:`~i2p_rec_core.calib.CameraMount`: ``base_frame`` -> the CameraInfo ``info``'s frame,
    from a bag's /tf_static messages."""
    from i2p_rec_core.calib import CameraMount

    return CameraMount(static_transform(tf_msgs, base_frame, str(info.header.frame_id)))


def read_camera_mount(bag: str | Path, topics: ReplayTopics = ReplayTopics(), base_frame: str = T.BASE_FRAME) -> Any:
    """The left camera's mount on ``base_frame`` from a bag's /tf_static and left CameraInfo (``replay
    --camera-mount tf``)."""
    bag = Path(bag)
    small, _ = _read_small(bag, topics, (topics.tf_static, topics.left_info))
    if not small[topics.left_info]:
        msg = f'{bag}: no readable CameraInfo on {topics.left_info}: no camera frame to find the mount of'
        raise BagError(msg)
    return bag_camera_mount(small[topics.tf_static], small[topics.left_info][0], base_frame)


def _nearest(stamps: np.ndarray, values: list, stamp: int, slop_ns: int) -> Any:
    if len(stamps) == 0:
        return None
    i = int(np.searchsorted(stamps, stamp))
    best = min((j for j in (i - 1, i) if 0 <= j < len(stamps)), key=lambda j: abs(int(stamps[j]) - stamp))
    return values[best] if abs(int(stamps[best]) - stamp) <= slop_ns else None


def _read_small(bag: Path, topics: ReplayTopics, wanted: tuple[str, ...]) -> tuple[dict[str, list], ReadStats]:
    """Messages of the small topics (tf, infos, poses), deserialised, with their stamps."""
    types = RosbagsTypes()
    reader = open_reader(bag)
    stats = ReadStats()
    out: dict[str, list] = {t: [] for t in wanted}
    try:
        for topic, msgtype, _, raw in read_messages(reader, wanted, stats):
            try:
                out[topic].append(types.deserialize(raw, msgtype))
            except Exception:  # a damaged small message is skipped; the caller sees the gap
                continue
    finally:
        reader.close()
    return out, stats


def _gt_table(msgs: list[Any]) -> tuple[np.ndarray, list[np.ndarray]]:
    pairs = sorted(((stamp_to_ns(m), pose_to_matrix(m)) for m in msgs), key=lambda p: p[0])
    return np.array([p[0] for p in pairs], dtype=np.int64), [p[1] for p in pairs]


def build_map_from_bag(
    bag: str | Path, out_map: str | Path, describer: Any, *, topics: ReplayTopics = ReplayTopics(),
    crop: str = 'frustum', pose_slop_s: float = 0.05, overwrite: bool = False, progress: bool = True,
    bev_sink: dict[int, np.ndarray] | None = None, camera_mount: Any = None, base_frame: str = T.BASE_FRAME,
    views: Any = None, store_local: bool | None = None, pca_dim: int | str | None = 'auto',
    whiten_power: float | None = None,
) -> tuple[Path, dict]:
    """A map directory from a bag's LiDAR scans and ground-truth poses; returns (path, report).

    Each PointCloud2 on ``topics.cloud`` becomes a map scan: its BEV in the left camera's BEV
    frame (``/tf_static`` gives velodyne -> camera, the left CameraInfo gives the frustum),
    posed by the ground-truth PoseStamped nearest in stamp (within ``pose_slop_s``; scans
    without one are skipped and counted). ``bev_sink``, when given, receives frame id -> the
    scan's float32 BEV (for figures). ``camera_mount``: the mapping camera's mount (a
    :class:`~i2p_rec_core.calib.CameraMount`, ``'tf'`` = ``base_frame`` -> the left CameraInfo's frame from
    the bag's /tf_static, or None = level at base_link): the BEVs are then gravity-aligned, and the mount is
    recorded in the map's schema. ``views``: the views kept of each scan (a
    :func:`~i2p_rec_core.mapping.parse_views` spec or Views; None = the default,
    :data:`~i2p_rec_core.mapping.DEFAULT_VIEWS`); ``bev_sink`` gets the camera's own view. ``store_local``: the
    rows' local features for the re-ranking, as :func:`~i2p_rec_core.mapping.build_map` (None = whenever the
    describer has them). ``pca_dim``: ``'auto'`` whitens the rows as ``build-map --pca-dim auto`` does
    (:func:`~i2p_rec_core.mapping.auto_whitening`: maps of 1,792 rows or more, variance^-1/4), an integer to that
    many dimensions (``whiten_power``, default 0.5: full), None keeps them as described; fitted while the map is
    written.
    """
    from tqdm import tqdm

    from i2p_rec_core.mapping import (
        AUTO_WHITEN_POWER,
        DEFAULT_VIEWS,
        MapScan,
        View,
        auto_whitening,
        build_map,
        parse_views,
        scan_views,
    )
    from i2p_rec_core.model.ensemble import describer_windows

    views = views if isinstance(views, tuple) else parse_views(DEFAULT_VIEWS if views is None else views)

    bag = Path(bag)
    reader = open_reader(bag)
    try:
        _check_topics(reader, {topics.cloud: 'LiDAR PointCloud2', topics.ground_truth: 'ground-truth poses',
                               topics.tf_static: 'static transforms', topics.left_info: 'left CameraInfo'}, bag)
        n_clouds = sum(c.msgcount for c in reader.connections if c.topic == topics.cloud)
        frame_ids = bag_frame_ids(reader)
        common = bag_common_frame(reader, str(bag))
    finally:
        reader.close()
    small, _ = _read_small(bag, topics, (topics.tf_static, topics.left_info, topics.ground_truth))
    if not small[topics.left_info]:
        msg = f'{bag}: no readable CameraInfo on {topics.left_info}'
        raise BagError(msg)
    info = small[topics.left_info][0]
    tf = isinstance(camera_mount, str) and camera_mount == 'tf'
    mount = bag_camera_mount(small[topics.tf_static], info, base_frame) if tf else camera_mount
    camera = camera_info_to_camera(info).with_mount(mount)
    gt_stamps, gt_poses = _gt_table(small[topics.ground_truth])
    config = describer_windows(describer)
    slop = round(pose_slop_s * 1e9)
    skipped: Counter[str] = Counter()
    stats = ReadStats()
    T_cam_velo: dict[str, np.ndarray] = {}

    def scans() -> Iterator[MapScan]:
        types = RosbagsTypes()
        reader = open_reader(bag)
        try:
            for ordinal, (_, msgtype, _, raw) in enumerate(read_messages(reader, (topics.cloud,), stats)):
                try:
                    cloud = types.deserialize(raw, msgtype)
                    points = pointcloud2_to_numpy(cloud, intensity=False)
                except Exception as err:  # counted, the map goes on without this scan
                    skipped[f'undecodable cloud: {type(err).__name__}: {err}'] += 1
                    continue
                stamp = stamp_to_ns(cloud)
                pose = _nearest(gt_stamps, gt_poses, stamp, slop)
                if pose is None:
                    skipped[f'no ground-truth pose within {pose_slop_s} s of the scan'] += 1
                    continue
                frame = str(cloud.header.frame_id)
                if frame not in T_cam_velo:
                    T_cam_velo[frame] = static_transform(small[topics.tf_static], str(info.header.frame_id), frame)
                T_bev_velo = camera.T_bev_cam @ T_cam_velo[frame]
                fid = frame_ids[ordinal] if frame_ids is not None and ordinal < len(frame_ids) else ordinal
                rows = scan_views(points, T_bev_velo, camera, config, crop, pose, stamp / 1e9, fid, views, mount)
                if bev_sink is not None:
                    own = next((r.bev for r in rows if r.view == View()), rows[0].bev)
                    bev_sink[fid] = own[0] if own.ndim == 3 else own  # the first window's, as the map stores
                yield from rows
        finally:
            reader.close()

    source = {'dataset': 'rosbag2', 'bag': str(bag), 'cloud_topic': topics.cloud,
              'pose_topic': topics.ground_truth, 'camera_frame': str(info.header.frame_id),
              # the drives of one place share it: the map answers another drive's bag across drives
              **({'common_frame': common.to_dict()} if common is not None else {})}
    t0 = time.perf_counter()
    it = tqdm(scans(), total=n_clouds * len(views), desc='map from bag', unit='view', disable=not progress,
              file=sys.stderr)
    auto = pca_dim == 'auto'
    dim = auto_whitening(n_clouds * len(views), describer.dim) if auto else pca_dim  # rows before skips, as build-map
    power = whiten_power if whiten_power is not None else (AUTO_WHITEN_POWER if auto else 0.5)
    out = build_map(it, describer, out_map, crop=crop, source=source, overwrite=overwrite, camera_mount=mount,
                    store_local=store_local, pca_dim=dim, whiten_power=power)
    report = {'map': str(out), 'scans_in_bag': n_clouds, 'skipped': dict(skipped), 'truncated': stats.truncated,
              'whitened_to': dim, 'seconds': round(time.perf_counter() - t0, 3)}
    return out, report


@dataclass
class _Pending:
    stamp_ns: int
    frame: int
    left: Any
    right: Any | None
    ready_at: int  # receive time [ns] after which the pair is processed (CameraInfo of its stamp has arrived)


def _camera_in_base(localizer: Any) -> np.ndarray:
    """T_base_cam of the replayed camera, as place_node takes it: the Localizer's mount (camera_mount), else the
    camera at base_link (optical axes to forward-left-up)."""
    from i2p_rec_core.calib import OPTICAL_TO_FLU

    mount = getattr(localizer, 'mount', None)
    return OPTICAL_TO_FLU.copy() if mount is None else mount.T_base_cam


def replay_bag(
    bag: str | Path, localizer: Any, out: str | Path, *, mode: str = 'stereo', top_k: int | None = None,
    topics: ReplayTopics = ReplayTopics(), sync_slop_s: float = 0.01, sync_queue_size: int = 5,
    gt_slop_s: float = 0.05, storage: str = 'mcap', frame_id: str = T.MAP_FRAME,
    publish_best_pose: bool = True, publish_bev: bool = False, keep_bevs: bool = False, progress: bool = True,
    handoff: HandOffConfig | None = None,
) -> ReplayResult:
    """Localize every frame of ``bag`` and write the node's topics to the results bag ``out``.

    Args:
        localizer: an :class:`i2p_rec_core.localizer.Localizer` (stereo needs its depth, mono its mono_depth).
        mode: ``stereo`` (left + right images and CameraInfos) or ``mono`` (left ones only).
        top_k: candidates published per frame (default: the Localizer's).
        sync_slop_s, sync_queue_size: the stereo pairing, as the node's parameters.
        gt_slop_s: a ground-truth pose counts for a frame within this many seconds of its stamp.
        handoff: when an answer is written to ``/initialpose`` (place_node's initialpose_policy,
            min_confidence, consistency_frames, consistency_radius; default: the node's defaults).
    """
    from tqdm import tqdm

    from .frame import OUTPUT_TYPES, OUTPUTS, FrameInput, OutputConfig, answer_frame
    from .sync import StampWatch, StereoSynchronizer

    if mode not in ('stereo', 'mono'):
        msg = f'replay mode must be stereo or mono, got {mode!r}'
        raise I2PRecError(msg)
    if mode == 'mono' and getattr(localizer, 'mono_depth', None) is None:
        msg = 'mono replay needs a Localizer with a mono depth backend (none configured)'
        raise I2PRecError(msg)
    bag, out = Path(bag), Path(out)
    k = int(top_k or localizer.top_k)
    map_size = len(localizer.database)
    output = OutputConfig(frame_id=frame_id, top_k=k, depth=min(max(k, EVAL_DEPTH), map_size),
                          best_pose=publish_best_pose, bev=publish_bev)
    hand = HandOff(handoff or HandOffConfig())
    watch = StampWatch()
    stereo = mode == 'stereo'
    needed = {topics.left_image: 'left image', topics.left_info: 'left CameraInfo'}
    if stereo:
        needed |= {topics.right_image: 'right image', topics.right_info: 'right CameraInfo'}
    reader = open_reader(bag)
    try:
        _check_topics(reader, needed, bag)
        have = {c.topic for c in reader.connections}
        n_left = sum(c.msgcount for c in reader.connections if c.topic == topics.left_image)
        frame_ids = bag_frame_ids(reader)
    except BaseException:
        reader.close()
        raise
    has_gt = topics.ground_truth in have
    # mono motion stereo takes the camera's pose from the bag's odometry, as the node from odom_topic
    motion = not stereo and getattr(localizer.mono_depth, 'needs_motion', False) and topics.odometry in have
    wanted = [*needed, *([topics.ground_truth] if has_gt else []), *([topics.odometry] if motion else [])]
    odometry = OdometryBuffer()
    if motion:
        localizer.mono_depth.reset()  # the bag is a stream of its own
    types = RosbagsTypes()
    sync = StereoSynchronizer(sync_slop_s, sync_queue_size)
    defer_ns = max(round(sync_slop_s * 1e9), 1)
    infos: dict[str, Any] = {}
    gt_msgs: list[Any] = []
    skipped: Counter[str] = Counter()
    stats = ReadStats()
    frames: list[FrameResult] = []
    pending: deque[_Pending] = deque()
    left_ordinal = 0
    t_start = time.perf_counter()

    def process(p: _Pending, writer: BagWriter) -> None:
        need = ['left'] + (['right'] if stereo else [])
        missing = [s for s in need if s not in infos]
        if missing:
            skipped[f'no CameraInfo yet on {", ".join(getattr(topics, s + "_info") for s in missing)}'] += 1
            return
        frame = FrameInput(p.stamp_ns, p.left, infos['left'], p.right, infos.get('right') if stereo else None)
        if motion:
            T_odom_base = odometry.at(p.stamp_ns)
            if T_odom_base is None:
                skipped['no odometry at the image (the mono network answered)'] += 1
            else:
                frame = dataclasses.replace(frame, camera_pose=T_odom_base @ _camera_in_base(localizer))
        try:
            answer = answer_frame(localizer, frame, output, types, hand)
        except FrameRefused as err:  # counted by reason: the message holds this frame's numbers
            skipped[f'refused: {err.reason}'] += 1
            return
        except I2PRecError as err:
            skipped[f'{type(err).__name__}: {err}'] += 1
            return
        for name, message in answer.messages.items():
            writer.write(T.OUTPUT_TOPICS[name], message, p.stamp_ns)
        result = answer.result
        ranking = np.array([c.index for c in result.candidates], dtype=np.int64)
        frames.append(FrameResult(p.stamp_ns, p.frame, answer.candidates, ranking, result.timing_ms,
                                  result.bev if keep_bevs else None, result.confidence,
                                  'best_pose' in answer.messages, answer.handed_off))

    def restart(jump: str | None) -> None:
        """A stamp jump starts the stream over, as in the node: pairing (backwards), hand-off run, sequence."""
        if jump == 'backward':
            sync.clear()
        if jump is not None:
            hand.reset()
            localizer.reset_sequence()

    with BagWriter(out, storage, types) as writer:
        off = {'best_pose': not publish_best_pose, 'initialpose': hand.config.policy == 'never',
               'bev': not publish_bev}
        for name in OUTPUTS:
            if not off.get(name, False):
                writer.add_topic(T.OUTPUT_TOPICS[name], OUTPUT_TYPES[name])
        bar = tqdm(total=n_left, desc=f'replay {bag.name}', unit='frame', disable=not progress, file=sys.stderr)
        try:
            for topic, msgtype, recv, raw in read_messages(reader, wanted, stats):
                while pending and pending[0].ready_at < recv:
                    process(pending.popleft(), writer)
                try:
                    msg = types.deserialize(raw, msgtype)
                except Exception as err:  # a damaged message is a counted skip
                    skipped[f'undecodable {topic}: {type(err).__name__}'] += 1
                    if topic == topics.left_image:
                        left_ordinal += 1
                    continue
                if topic == topics.left_info:
                    infos['left'] = msg
                elif topic == topics.right_info:
                    infos['right'] = msg
                elif topic == topics.ground_truth:
                    gt_msgs.append(msg)
                elif motion and topic == topics.odometry:
                    try:
                        odometry.add_message(msg)
                    except I2PRecError as err:
                        skipped[f'bad odometry message: {err}'] += 1
                    continue
                if topic in (topics.left_image, topics.right_image):
                    restart(watch.check(stamp_to_ns(msg)))
                if topic == topics.left_image:
                    fid = frame_ids[left_ordinal] if frame_ids and left_ordinal < len(frame_ids) else left_ordinal
                    left_ordinal += 1
                    bar.update()
                    if stereo:
                        pair = sync.add_left(stamp_to_ns(msg), (fid, msg))
                    else:
                        pending.append(_Pending(stamp_to_ns(msg), fid, msg, None, recv + defer_ns))
                        continue
                    if pair is not None:
                        pending.append(_Pending(pair.stamp_ns, pair.left[0], pair.left[1], pair.right,
                                                recv + defer_ns))
                elif topic == topics.right_image and stereo:
                    pair = sync.add_right(stamp_to_ns(msg), msg)
                    if pair is not None:
                        pending.append(_Pending(pair.stamp_ns, pair.left[0], pair.left[1], pair.right,
                                                recv + defer_ns))
            while pending:
                process(pending.popleft(), writer)
        finally:
            bar.close()
            reader.close()
        if stereo:
            unpaired = sync.dropped + sum(sync.pending())
            if unpaired:
                why = sync.last_drop.describe(sync.slop_ns) if sync.last_drop is not None else 'no partner'
                skipped[f'unpaired stereo images (e.g. {why})'] += unpaired
        messages_written = writer.message_count
    seconds = time.perf_counter() - t_start

    ground_truth = None
    if has_gt and frames:
        stamps, poses = _gt_table(gt_msgs)
        ground_truth = np.full((len(frames), 4, 4), np.nan)
        for i, f in enumerate(frames):
            pose = _nearest(stamps, poses, f.stamp_ns, round(gt_slop_s * 1e9))
            if pose is not None:
                ground_truth[i] = pose
    timing: dict[str, float] = {}
    if frames:
        for key in frames[0].timing_ms:
            timing[key] = float(np.mean([f.timing_ms.get(key, 0.0) for f in frames]))
    return ReplayResult(out, frames, dict(skipped), stats.truncated, ground_truth, timing, messages_written,
                        seconds, {'mode': mode, 'top_k': k, 'map_size': map_size, 'bag': str(bag),
                                  'stamp_jumps': watch.jumps, 'initialposes': sum(f.initialpose for f in frames)})
