"""place_node: camera images in, ranked map poses out (a thin rclpy adapter around the core's Localizer).

Parameters -> one :class:`~i2p_rec_core.localizer.Localizer` built at start. Image callbacks pair
stereo images by stamp (:class:`~i2p_rec_ros.sync.StereoSynchronizer`) and hand the newest frame
to a worker thread (:class:`~i2p_rec_ros.worker.LatestFrameWorker`), which does
msg -> numpy -> Localizer -> msg. Frames that arrive while one is processed replace each other
(counted as dropped), so the node never builds a backlog.

Subscriptions (relative, remappable): stereo ``left/image_rect``, ``left/camera_info``,
``right/image_rect``, ``right/camera_info``; mono ``image``, ``camera_info``.
Publications: ``candidates`` (PoseArray, best first), ``candidate_scores`` (Float32MultiArray of
descriptor distances, aligned with ``candidates``, published right after it), ``best_pose``
(PoseWithCovarianceStamped), ``bev`` (mono8 debug Image, optional), ``/diagnostics``.

Run: ``ros2 run i2p_rec_ros place_node --ros-args --params-file place_node.yaml -p map_dir:=MAP``
(or the pip console script ``place_node`` with the same arguments).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from i2p_rec_core.confidence import confident_enough
from i2p_rec_core.errors import ConfigError, I2PRecError
from msg_tools import (
    RclpyTypes,
    camera_image_to_numpy,
    camera_info_to_camera,
    candidates_to_pose_array,
    candidates_to_pose_with_covariance,
    candidates_to_scores,
    numpy_to_image,
    stamp_to_ns,
)

from .diagnostics import NodeStats, diagnostic_array
from .sync import StereoSynchronizer
from .worker import LatestFrameWorker

__all__ = ['PARAMETERS', 'NodeParams', 'PlaceNode', 'main']

_S, _I, _D, _B = (ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_INTEGER,
                  ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_BOOL)

#: name -> (default, type, description, constraints); config/place_node.yaml holds the same defaults.
PARAMETERS: dict[str, tuple[Any, int, str, dict]] = {
    'map_dir': ('', _S, 'Map directory written by `i2p-rec build-map` (required).', {}),
    'model_path': ('', _S, "Descriptor model file; '' = the model the map was built with.", {}),
    'mode': ('stereo', _S, "'stereo' (left/right image_rect + camera_info) or 'mono' (image + camera_info).",
             {'additional_constraints': "one of 'stereo', 'mono'"}),
    'depth_backend': ('', _S, "Depth back-end: sgbm, sgbm-fast, mono, mono:PATH, torchscript:PATH or onnx:PATH; "
                      "'' = sgbm-fast (half-resolution SGBM) in mode stereo, mono (the shipped network) in "
                      "mode mono.", {}),
    'top_k': (10, _I, 'Number of ranked candidates published per frame.',
              {'integer_range': [IntegerRange(from_value=1, to_value=1000, step=1)]}),
    'check_k': (10, _I, 'BEV check: re-rank the first check_k retrieved scans within check_radius of the top-1 '
                'by full-resolution BEV similarity (maps built with BEVs); 0 = off.',
                {'integer_range': [IntegerRange(from_value=0, to_value=1000, step=1)]}),
    'check_radius': (5.0, _D, 'BEV check radius [m]: how far the check may move the answer.',
                     {'floating_point_range': [FloatingPointRange(from_value=0.0, to_value=1000.0, step=0.0)]}),
    'sequence_length': (1, _I, 'Sequence matching: score map scans along a line through the last sequence_length '
                        'processed frames and the map drive order (SeqSLAM-style; frames must arrive in order, at '
                        'up to twice the map spacing); 1 = off, each frame alone.',
                        {'integer_range': [IntegerRange(from_value=1, to_value=100, step=1)]}),
    'frame_id': ('map', _S, 'frame_id of the published poses (the map frame).', {}),
    'qos': ('sensor_data', _S, "QoS of the input subscriptions: 'sensor_data' (best effort) or 'reliable'.",
            {'additional_constraints': "one of 'sensor_data', 'reliable'"}),
    'sync_slop': (0.01, _D, 'Largest left/right stamp difference [s] accepted as one stereo pair.',
                  {'floating_point_range': [FloatingPointRange(from_value=0.0, to_value=1.0, step=0.0)]}),
    'sync_queue_size': (5, _I, 'Unpaired stereo images kept per side while waiting for a partner.',
                        {'integer_range': [IntegerRange(from_value=1, to_value=100, step=1)]}),
    'max_rate': (0.0, _D, 'Most frames processed per second; 0 = as many as the Localizer manages.',
                 {'floating_point_range': [FloatingPointRange(from_value=0.0, to_value=1000.0, step=0.0)]}),
    'publish_best_pose': (True, _B, 'Publish best_pose (PoseWithCovarianceStamped; remap to /initialpose).', {}),
    'min_confidence': (0.0, _D, "Publish best_pose only for answers whose confidence (1 - the answer's descriptor "
                       "distance / the best other place's, 20 m or more away) is at least this; candidates are "
                       "always published. 0 = every answer. `i2p-rec evaluate` reports the value that keeps a "
                       "given precision.",
                       {'floating_point_range': [FloatingPointRange(from_value=0.0, to_value=1.0, step=0.0)]}),
    'publish_bev': (False, _B, 'Publish the query BEV as a mono8 debug image on bev.', {}),
    'diagnostics_period': (1.0, _D, 'Seconds between /diagnostics messages.',
                           {'floating_point_range': [FloatingPointRange(from_value=0.05, to_value=3600.0,
                                                                        step=0.0)]}),
    'warn_period': (5.0, _D, 'Seconds between two warnings about the same input problem.',
                    {'floating_point_range': [FloatingPointRange(from_value=0.0, to_value=3600.0, step=0.0)]}),
}


@dataclass(frozen=True)
class NodeParams:
    """The node's parameters, read once at start (see :data:`PARAMETERS`)."""

    map_dir: str
    model_path: str
    mode: str
    depth_backend: str
    top_k: int
    check_k: int
    check_radius: float
    sequence_length: int
    frame_id: str
    qos: str
    sync_slop: float
    sync_queue_size: int
    max_rate: float
    publish_best_pose: bool
    min_confidence: float
    publish_bev: bool
    diagnostics_period: float
    warn_period: float

    def __post_init__(self) -> None:
        if not self.map_dir:
            msg = 'parameter map_dir is not set (give -p map_dir:=MAP_DIR, a map from `i2p-rec build-map`)'
            raise ConfigError(msg)
        if self.mode not in ('stereo', 'mono'):
            msg = f"parameter mode must be 'stereo' or 'mono', got {self.mode!r}"
            raise ConfigError(msg)
        if self.qos not in ('sensor_data', 'reliable'):
            msg = f"parameter qos must be 'sensor_data' or 'reliable', got {self.qos!r}"
            raise ConfigError(msg)
        if not self.frame_id:
            msg = 'parameter frame_id must not be empty'
            raise ConfigError(msg)


def declare_parameters(node: Node) -> NodeParams:
    """Declare every parameter (typed, described, read-only) and read them; bad values -> ConfigError."""
    values = {}
    for name, (default, ptype, description, constraints) in PARAMETERS.items():
        descriptor = ParameterDescriptor(name=name, type=ptype, description=description, read_only=True,
                                         **constraints)
        try:
            values[name] = node.declare_parameter(name, default, descriptor).value
        except ParameterException as err:
            msg = f'parameter {name}: {err}'
            raise ConfigError(msg) from None
    return NodeParams(**values)


@dataclass(frozen=True)
class _Frame:
    """One complete input frame as it waits for the worker (messages still unconverted)."""

    stamp_ns: int
    header: Any
    left: Any
    right: Any | None
    left_info: Any
    right_info: Any | None
    received: float  # time.perf_counter() when the frame was complete


class PlaceNode(Node):
    """Localizes every (newest) input frame on the map and publishes the ranked candidates."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('place_node', **kwargs)
        self.params = p = declare_parameters(self)
        self.types = RclpyTypes()
        self.stats = NodeStats()
        self._warned: dict[str, float] = {}
        self.localizer = self._build_localizer(p)

        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import Float32MultiArray

        out_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_candidates = self.create_publisher(PoseArray, 'candidates', out_qos)
        self.pub_scores = self.create_publisher(Float32MultiArray, 'candidate_scores', out_qos)
        self.pub_best = self.create_publisher(PoseWithCovarianceStamped, 'best_pose', out_qos) \
            if p.publish_best_pose else None
        self.pub_bev = self.create_publisher(Image, 'bev', QoSProfile(depth=1)) if p.publish_bev else None
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', QoSProfile(depth=10))

        in_qos = qos_profile_sensor_data if p.qos == 'sensor_data' else QoSProfile(
            depth=5, reliability=ReliabilityPolicy.RELIABLE)
        self.sync = StereoSynchronizer(p.sync_slop, p.sync_queue_size)
        self._infos: dict[str, Any] = {}
        self._unmatched_seen = 0
        if p.mode == 'stereo':
            self.image_topics = {'left': 'left/image_rect', 'right': 'right/image_rect'}
            self.info_topics = {'left': 'left/camera_info', 'right': 'right/camera_info'}
            self.create_subscription(Image, 'left/image_rect', lambda m: self._on_stereo('left', m), in_qos)
            self.create_subscription(Image, 'right/image_rect', lambda m: self._on_stereo('right', m), in_qos)
        else:
            self.image_topics = {'left': 'image'}
            self.info_topics = {'left': 'camera_info'}
            self.create_subscription(Image, 'image', self._on_mono, in_qos)
        for side, topic in self.info_topics.items():
            self.create_subscription(CameraInfo, topic, lambda m, s=side: self._infos.__setitem__(s, m), in_qos)

        self.worker: LatestFrameWorker[_Frame] = LatestFrameWorker(
            self._process, on_error=self._on_worker_error,
            min_interval_s=1.0 / p.max_rate if p.max_rate > 0 else 0.0, name='place_node_worker').start()
        self.create_timer(p.diagnostics_period, self._publish_diagnostics)
        self.get_logger().info(
            f'ready: mode {p.mode}, map {p.map_dir} ({self._map_size()} places), top_k {p.top_k}, '
            f'inputs {", ".join(self.resolve_topic_name(t) for t in self.image_topics.values())}')

    # -- start-up ---------------------------------------------------------------------------------

    def _build_localizer(self, p: NodeParams):
        from i2p_rec_core.depth.factory import build_depth, default_backend
        from i2p_rec_core.localizer import Localizer
        from i2p_rec_core.sequence import SequenceConfig
        from i2p_rec_core.verify import VerifyConfig

        check = VerifyConfig(p.check_k, p.check_radius)
        sequence = SequenceConfig(length=p.sequence_length)
        spec = p.depth_backend or default_backend(p.mode)
        try:
            depth = build_depth(spec, require=p.mode)
        except I2PRecError as err:
            msg = f'mode {p.mode}, depth_backend {spec!r}: {err}'
            raise type(err)(msg) from None
        if p.mode == 'stereo':
            return Localizer.from_paths(p.map_dir, p.model_path or None, depth=depth, top_k=p.top_k, verify=check,
                                        sequence=sequence)
        return Localizer.from_paths(p.map_dir, p.model_path or None, mono_depth=depth, top_k=p.top_k,
                                    verify=check, sequence=sequence)

    def _map_size(self) -> int:
        db = getattr(self.localizer, 'database', None)
        return len(db.poses) if db is not None else -1

    # -- executor thread: callbacks ---------------------------------------------------------------

    def _on_stereo(self, side: str, msg: Any) -> None:
        stamp = stamp_to_ns(msg)
        pair = self.sync.add_left(stamp, msg) if side == 'left' else self.sync.add_right(stamp, msg)
        if self.sync.dropped > self._unmatched_seen:
            self._unmatched_seen = self.sync.dropped
            drop = self.sync.last_drop
            self._warn('sync', f'stereo images not paired: {drop.describe(self.sync.slop_ns)}')
        if pair is not None:
            self._submit(pair.stamp_ns, pair.left, pair.right, time.perf_counter())

    def _on_mono(self, msg: Any) -> None:
        self._submit(stamp_to_ns(msg), msg, None, time.perf_counter())

    def _submit(self, stamp_ns: int, left: Any, right: Any | None, received: float) -> None:
        self.stats.frame_in()
        missing = [self.info_topics[s] for s in self.info_topics if s not in self._infos]
        if missing:
            names = ', '.join(self.resolve_topic_name(t) for t in missing)
            self._skip(stamp_ns, f'no CameraInfo received yet on {names}')
            return
        self.worker.submit(_Frame(stamp_ns, left.header, left, right, self._infos['left'],
                                  self._infos.get('right'), received))

    # -- worker thread: msg -> numpy -> Localizer -> msg ------------------------------------------

    def _process(self, frame: _Frame) -> None:
        # Wall clock for latency; the thread's CPU time too, as the node's own cost on a loaded machine.
        t0, c0 = time.perf_counter(), time.thread_time()
        stereo = frame.right is not None
        try:
            camera = camera_info_to_camera(frame.left_info, frame.right_info)
            left = camera_image_to_numpy(frame.left)
            if stereo:
                right = camera_image_to_numpy(frame.right)
            t1, c1 = time.perf_counter(), time.thread_time()
            if stereo:
                result = self.localizer.localize_stereo(left, right, camera, top_k=self.params.top_k,
                                                        stamp=frame.stamp_ns * 1e-9)
            else:
                result = self.localizer.localize_mono(left, camera, top_k=self.params.top_k,
                                                      stamp=frame.stamp_ns * 1e-9)
        except I2PRecError as err:
            self._skip(frame.stamp_ns, str(err))
            return
        t2, c2 = time.perf_counter(), time.thread_time()
        if not self.context.ok():  # shutting down: the publishers are going
            return
        stamp = frame.header.stamp
        cands = result.candidates
        self.pub_candidates.publish(candidates_to_pose_array(cands, stamp, self.params.frame_id, self.types))
        self.pub_scores.publish(candidates_to_scores(cands, self.types))
        withheld = not confident_enough(result.confidence, self.params.min_confidence)
        if self.pub_best is not None and cands and not withheld:
            self.pub_best.publish(candidates_to_pose_with_covariance(cands, stamp, self.params.frame_id, self.types))
        if self.pub_bev is not None:
            bev = (result.bev.clip(0.0, 1.0) * 255.0 + 0.5).astype('uint8')
            self.pub_bev.publish(numpy_to_image(bev, 'mono8', stamp, frame.header.frame_id, self.types))
        t3, c3 = time.perf_counter(), time.thread_time()
        self.stats.frame_out((t3 - frame.received) * 1e3, (t1 - t0) * 1e3, (t3 - t2) * 1e3, result.timing_ms,
                             ((c1 - c0) + (c3 - c2)) * 1e3, result.confidence, withheld and self.pub_best is not None)

    def _on_worker_error(self, err: BaseException) -> None:
        # Not an I2PRecError: a bug or an unexpected input; keep serving and say what it was.
        if not self.context.ok():
            return  # a publish raced the shutdown (Ctrl-C mid-frame): nothing to report
        text = f'{type(err).__name__}: {err}'
        self.stats.frame_failed(text)
        self._warn(f'error:{type(err).__name__}', f'frame failed: {text}', error=True)

    # -- reporting --------------------------------------------------------------------------------

    def _skip(self, stamp_ns: int, reason: str) -> None:
        self.stats.frame_skipped(reason)
        self._warn(reason, f'frame {stamp_ns / 1e9:.6f} skipped: {reason}')

    def _warn(self, key: str, text: str, error: bool = False) -> None:
        """A warning throttled per problem (``key``): the same problem at most once per warn_period."""
        now = time.monotonic()
        last = self._warned.get(key)
        if last is not None and now - last < self.params.warn_period:
            return
        if len(self._warned) > 256:  # many distinct problems: forget old ones rather than grow
            self._warned.clear()
        self._warned[key] = now
        (self.get_logger().error if error else self.get_logger().warning)(text)

    def diagnostics(self):
        """The current :class:`~i2p_rec_ros.diagnostics.DiagnosticsSnapshot`."""
        return self.stats.snapshot(self.worker.dropped, self.sync.dropped, self.worker.pending)

    def _publish_diagnostics(self) -> None:
        self.pub_diag.publish(diagnostic_array(self.diagnostics(), self.get_clock().now().to_msg(),
                                               f'{self.get_name()}: localization', 'i2p_rec'))

    def destroy_node(self) -> None:
        # The worker publishes: stop it before the publishers go.
        self.worker.stop()
        super().destroy_node()


_USAGE = """\
place_node: where am I on the LiDAR map? Camera images + CameraInfo in, the top-K map poses out.

usage: place_node [--help] --ros-args -p map_dir:=MAP [--params-file place_node.yaml]
                  [-p NAME:=VALUE ...] [-r FROM:=TO ...]
       (or: ros2 run i2p_rec_ros place_node --ros-args ...)

subscribes (relative names, remap with -r): stereo mode  left/image_rect, left/camera_info,
    right/image_rect, right/camera_info (pairs matched by stamp); mono mode  image, camera_info
publishes: candidates (geometry_msgs/PoseArray in frame_id, best first, image stamp),
    candidate_scores (std_msgs/Float32MultiArray, descriptor distances aligned with candidates),
    best_pose (geometry_msgs/PoseWithCovarianceStamped; remap to /initialpose for AMCL-style localizers),
    bev (sensor_msgs/Image mono8, when publish_bev), /diagnostics (rates, latency, drops, last error)
Only the newest frame is processed; frames that arrive meanwhile are dropped (counted), so there is no backlog.

parameters (name (default): meaning):
"""


def usage() -> str:
    """The ``--help`` text: what the node does, how to run it, its topics and parameters (with defaults)."""
    lines = [f'  {name} ({default!r}): {description}' for name, (default, _, description, _) in PARAMETERS.items()]
    return (_USAGE + '\n'.join(lines) + '\n\nA bad map, model or parameter stops the node at start with one line '
            '(exit code 2); a bad frame is\nskipped with a throttled warning and counted in /diagnostics. '
            'See docs/place_node.md.')


def main(args: list[str] | None = None) -> int:
    """Entry point of ``place_node`` (``ros2 run i2p_rec_ros place_node``); returns the exit code."""
    argv = list(sys.argv[1:] if args is None else args)
    own = argv[:argv.index('--ros-args')] if '--ros-args' in argv else argv
    if '-h' in own or '--help' in own:
        print(usage())
        return 0
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = PlaceNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except I2PRecError as err:
        # One clear line, no traceback: a bad map, model or parameter.
        rclpy.logging.get_logger('place_node').fatal(f'cannot start: {err}')
        code = 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
