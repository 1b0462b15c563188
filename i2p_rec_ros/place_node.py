"""place_node: camera images in, ranked map poses out (a thin rclpy adapter around the core's Localizer).

Parameters -> one :class:`~i2p_rec_core.localizer.Localizer` built at start. Image callbacks pair
stereo images by stamp (:class:`~msg_tools.sync.StereoSynchronizer`) and hand the newest frame
to a worker thread (:class:`~i2p_rec_ros.worker.LatestFrameWorker`), which does
msg -> numpy -> Localizer -> msg through :func:`msg_tools.frame.answer_frame`, the function the offline
replay uses too. Frames that arrive while one is processed replace each other (counted as dropped), so
the node never builds a backlog.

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

from i2p_rec_core.errors import ConfigError, I2PRecError
from msg_tools import RclpyTypes, StereoSynchronizer, stamp_to_ns
from msg_tools.frame import FrameInput, OutputConfig, answer_frame

from .diagnostics import NodeStats, diagnostic_array
from .params import PARAMETERS, NodeParams, Param, usage
from .worker import LatestFrameWorker

__all__ = ['PARAMETERS', 'NodeParams', 'PlaceNode', 'declare_parameters', 'main', 'usage']

_TYPE = {'string': ParameterType.PARAMETER_STRING, 'integer': ParameterType.PARAMETER_INTEGER,
         'double': ParameterType.PARAMETER_DOUBLE, 'bool': ParameterType.PARAMETER_BOOL}


def _descriptor(name: str, p: Param) -> ParameterDescriptor:
    """The rclpy declaration of one :data:`~i2p_rec_ros.params.PARAMETERS` entry: typed, described, read-only,
    with its range (rcl refuses a value outside it) or its choices (stated; NodeParams checks them)."""
    limits = {}
    if p.range is not None and p.type == 'integer':
        limits['integer_range'] = [IntegerRange(from_value=int(p.range[0]), to_value=int(p.range[1]), step=1)]
    elif p.range is not None:
        limits['floating_point_range'] = [FloatingPointRange(from_value=float(p.range[0]),
                                                             to_value=float(p.range[1]), step=0.0)]
    elif p.choices is not None:
        limits['additional_constraints'] = 'one of ' + ', '.join(repr(c) for c in p.choices)
    return ParameterDescriptor(name=name, type=_TYPE[p.type], description=p.description, read_only=True, **limits)


def declare_parameters(node: Node) -> NodeParams:
    """Declare every parameter (typed, described, read-only) and read them; bad values -> ConfigError."""
    values = {}
    for name, p in PARAMETERS.items():
        try:
            values[name] = node.declare_parameter(name, p.default, _descriptor(name, p)).value
        except ParameterException as err:
            msg = f'parameter {name}: {err}'
            raise ConfigError(msg) from None
    return NodeParams(**values)


@dataclass(frozen=True)
class _Frame:
    """One complete input frame as it waits for the worker (messages still unconverted)."""

    input: FrameInput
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

        self.output = OutputConfig(frame_id=p.frame_id, top_k=p.top_k, best_pose=p.publish_best_pose,
                                   min_confidence=p.min_confidence, bev=p.publish_bev)
        out_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_candidates = self.create_publisher(PoseArray, 'candidates', out_qos)
        self.pub_scores = self.create_publisher(Float32MultiArray, 'candidate_scores', out_qos)
        self.pub_best = self.create_publisher(PoseWithCovarianceStamped, 'best_pose', out_qos) \
            if p.publish_best_pose else None
        self.pub_bev = self.create_publisher(Image, 'bev', QoSProfile(depth=1)) if p.publish_bev else None
        #: msg_tools.frame output name -> its publisher (an output that is off has none and is never built)
        self.publishers_by_output = {'candidates': self.pub_candidates, 'candidate_scores': self.pub_scores,
                                     'best_pose': self.pub_best, 'bev': self.pub_bev}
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
        from i2p_rec_core.retrieval.check import VerifyConfig
        from i2p_rec_core.retrieval.sequence import SequenceConfig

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
        self.worker.submit(_Frame(FrameInput(stamp_ns, left, self._infos['left'], right, self._infos.get('right')),
                                  received))

    # -- worker thread: msg -> numpy -> Localizer -> msg (msg_tools.frame, shared with the replay) ----------

    def _process(self, frame: _Frame) -> None:
        try:
            answer = answer_frame(self.localizer, frame.input, self.output, self.types)
        except I2PRecError as err:
            self._skip(frame.input.stamp_ns, str(err))
            return
        if not self.context.ok():  # shutting down: the publishers are going
            return
        t0, c0 = time.perf_counter(), time.thread_time()
        for name, msg in answer.messages.items():
            self.publishers_by_output[name].publish(msg)
        t1, c1 = time.perf_counter(), time.thread_time()
        self.stats.frame_out((t1 - frame.received) * 1e3, answer.convert_ms, answer.messages_ms + (t1 - t0) * 1e3,
                             answer.result.timing_ms, answer.cpu_ms + (c1 - c0) * 1e3, answer.result.confidence,
                             answer.withheld)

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
