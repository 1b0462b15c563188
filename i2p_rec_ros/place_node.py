"""place_node: camera images in, ranked map poses out (a thin rclpy adapter around the core's Localizer).

Parameters (:mod:`i2p_rec_ros.params`) -> one :class:`~i2p_rec_core.localizer.Localizer` built at start.
Image callbacks pair stereo images by stamp (:class:`~msg_tools.sync.StereoSynchronizer`) and hand each
frame to a worker (:class:`~i2p_rec_ros.worker.LatestFrameWorker`), which does msg -> numpy -> Localizer -> msg
through :mod:`msg_tools.frame`, the functions the offline replay uses too; with ``pipeline_depth`` on two
threads, the next frame's depth (:func:`~msg_tools.frame.prepare_frame`) while the current frame is described,
searched and published (:func:`~msg_tools.frame.finish_frame`), in order.
Frames that arrive while one is processed wait in a short backlog (``frame_backlog``); when it is full the
oldest is dropped (counted), so latency stays bounded. A :class:`~msg_tools.handoff.HandOff` decides when an
answer goes out on ``initialpose``.

What the node does for the robot beyond that, all reported on ``/diagnostics``:

* input QoS ``auto``: each input topic is subscribed once it has publishers, with their reliability
  (re-checked twice a second), so a reliable driver or ``ros2 bag play`` delivers full-size images without a
  Fast DDS profile;
  when publishers exist but no complete frame arrives the status turns WARN and names the likely cause;
* frames that carry no place (blank, too small, an empty BEV) are refused and counted by reason;
* a jump of the image stamps (``--loop``, a simulation reset, a driver restart) clears the stereo pairing,
  the waiting frame, the hand-off run and the sequence history, and is said once;
* no exception leaves a callback or the worker: a frame error is counted and logged, the node keeps serving.

Subscriptions (relative, remappable): stereo ``left/image_rect``, ``left/camera_info``, ``right/image_rect``,
``right/camera_info``; mono ``image``, ``camera_info`` (``<image topic>/compressed`` with
``image_transport:=compressed``). Publications: ``candidates`` (PoseArray, best first), ``scored_candidates``
(PointCloud2 table of the same candidates), ``best_pose`` (every answer), ``initialpose`` (the hand-off),
``bev`` (optional), ``/diagnostics``. Service: ``relocalize`` (std_srvs/Trigger) re-arms the hand-off.

Run: ``ros2 run i2p_rec_ros place_node --ros-args --params-file place_node.yaml -p map_dir:=MAP``
(or the pip console script ``place_node`` with the same arguments).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_policy_name_from_kind

from i2p_rec_core.calib import OPTICAL_TO_FLU, CameraMount
from i2p_rec_core.errors import ConfigError, FrameRefused, I2PRecError
from i2p_rec_core.model.base import has_local_features
from i2p_rec_core.model.runtime import runtime_text
from msg_tools import RclpyTypes, StampWatch, StereoSynchronizer, stamp_to_ns, static_transform
from msg_tools.frame import FrameInput, OutputConfig, PreparedFrame, finish_frame, observe_frame, prepare_frame
from msg_tools.handoff import HandOff, HandOffConfig
from msg_tools.odometry import OdometryBuffer

from .diagnostics import NodeStats, SequenceGaps, diagnostic_array
from .params import PARAMETERS, NodeParams, Param, usage
from .worker import LatestFrameWorker

__all__ = ['PARAMETERS', 'NodeParams', 'PlaceNode', 'declare_parameters', 'main', 'usage']

#: seconds without a complete frame, while the image topics have publishers, before /diagnostics warns
STALL_S = 5.0
#: the hint of the input warning: how to get large images through
_TRANSPORT_FIX = ("large images sent best effort lose their fragments unless the publisher sends them over shared "
                  "memory: make the publisher reliable (qos:=auto, the default, follows it), or start the publisher "
                  "with the shipped Fast DDS profile (FASTRTPS_DEFAULT_PROFILES_FILE=<share>/i2p_rec_ros/config/"
                  "fastdds_large_messages.xml); docs/place_node.md, 'Fast DDS'")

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
    epoch: int  # the stream's epoch: a stamp jump or a relocalize starts a new one


@dataclass
class _Input:
    """One input topic: its role, relative name, message type and callback, and what is known of it."""

    role: str  # 'left' | 'right' (images), 'left_info' | 'right_info'
    topic: str
    msg_type: type
    callback: Callable[[Any], None]
    subscription: Any = None
    reliability: ReliabilityPolicy | None = None
    publishers: int = 0
    matched: int = 0  # publishers DDS has matched with the subscription (0 with publishers: discovery or QoS)
    received: int = 0
    last_t: float | None = None  # time.monotonic() of the last message
    lost: int = 0  # messages DDS reports lost on the way (a best-effort publisher's large images)
    last_lost_t: float | None = None
    # sent but never taken: the queue overflowed while the node was busy, or lost on the way (one publisher)
    gaps: SequenceGaps = dataclasses.field(default_factory=SequenceGaps)


def _guarded(method):
    """An executor callback that never raises: an exception is counted and logged, and the node keeps going
    (an exception escaping a callback would end rclpy.spin and the node)."""
    @functools.wraps(method)
    def run(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except Exception as err:  # the node must survive any input
            self._on_callback_error(method.__name__, err)
            return None
    return run


class PlaceNode(Node):
    """Localizes every (newest) input frame on the map and publishes the ranked candidates."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('place_node', **kwargs)
        self.params = p = declare_parameters(self)
        self.types = RclpyTypes()
        self.stats = NodeStats()
        self._warned: dict[str, float] = {}
        self._warn_lock = threading.Lock()
        self.localizer = self._build_localizer(p)
        self.handoff = HandOff(HandOffConfig(p.initialpose_policy, p.min_confidence, p.consistency_frames,
                                             p.consistency_radius))

        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
        from std_srvs.srv import Trigger

        self.output = OutputConfig(frame_id=p.frame_id, top_k=p.top_k, best_pose=p.publish_best_pose,
                                   bev=p.publish_bev)
        out_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        # Latched (transient local) and reliable: compatible with AMCL's subscription (reliable, volatile), and a
        # late subscriber that asks for transient local still gets the last hand-off.
        handoff_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
        #: msg_tools.frame output name -> its publisher (an output that is off has none and is never built)
        self.publishers_by_output = {
            'candidates': self.create_publisher(PoseArray, 'candidates', out_qos),
            'scored_candidates': self.create_publisher(PointCloud2, 'scored_candidates', out_qos),
            'best_pose': (self.create_publisher(PoseWithCovarianceStamped, 'best_pose', out_qos)
                          if p.publish_best_pose else None),
            'initialpose': (self.create_publisher(PoseWithCovarianceStamped, 'initialpose', handoff_qos)
                            if p.initialpose_policy != 'never' else None),
            'bev': self.create_publisher(Image, 'bev', QoSProfile(depth=1)) if p.publish_bev else None,
        }
        self.pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', QoSProfile(depth=10))
        self.create_service(Trigger, 'relocalize', self._on_relocalize)

        self.sync = StereoSynchronizer(p.sync_slop, p.sync_queue_size)
        self.stamps = StampWatch()
        # camera_mount 'tf': the mount is learnt from /tf_static (latched) before the first frame is answered
        self._tf_static: list[Any] = []
        self._mount_pending = p.camera_mount.strip() == 'tf'
        if self._mount_pending:
            from tf2_msgs.msg import TFMessage

            latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.create_subscription(TFMessage, '/tf_static', self._on_tf_static, latched)
        # mode mono with motion stereo: the robot's odometry, for the camera's pose at each image's stamp
        self.odometry = OdometryBuffer()
        self._odometry_lock = threading.Lock()
        self._wants_odometry = (p.mode == 'mono' and bool(p.odom_topic.strip())
                                and getattr(self.localizer.mono_depth, 'needs_motion', False))
        # the mono frames that reached the node, so that motion stereo also sees those the worker drops
        self._passed: collections.deque[tuple[int, FrameInput]] = collections.deque(maxlen=64)
        self._passed_lock = threading.Lock()
        self._last_motion_ns: int | None = None
        if self._wants_odometry:
            from nav_msgs.msg import Odometry

            self.create_subscription(Odometry, p.odom_topic.strip(), self._on_odometry,
                                     QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT))
        self._epoch = 0  # bumped by stamp jumps and relocalize; the worker's two stages follow it
        self._prepare_epoch = self._finish_epoch = 0
        self._infos: dict[str, Any] = {}
        self._unmatched_seen = 0
        self._last_complete: float | None = None
        self._publishers_since: float | None = None
        image_type = CompressedImage if p.image_transport == 'compressed' else Image
        suffix = '/compressed' if p.image_transport == 'compressed' else ''
        if p.mode == 'stereo':
            images = {'left': 'left/image_rect', 'right': 'right/image_rect'}
            infos = {'left_info': 'left/camera_info', 'right_info': 'right/camera_info'}
        else:
            images = {'left': 'image'}
            infos = {'left_info': 'camera_info'}
        self.inputs = [_Input(role, topic + suffix, image_type, functools.partial(self._on_image, role))
                       for role, topic in images.items()]
        self.inputs += [_Input(role, topic, CameraInfo, functools.partial(self._on_info, role))
                        for role, topic in infos.items()]
        self._refresh_inputs()
        self.create_timer(0.5, self._refresh_inputs)

        self.worker: LatestFrameWorker[_Frame] = LatestFrameWorker(
            self._prepare if p.pipeline_depth else self._process, on_error=self._on_worker_error,
            min_interval_s=1.0 / p.max_rate if p.max_rate > 0 else 0.0, name='place_node_worker',
            backlog=p.frame_backlog, finish=self._finish if p.pipeline_depth else None).start()
        self.create_timer(p.diagnostics_period, self._publish_diagnostics)
        self.get_logger().info(
            f'ready: mode {p.mode}, map {p.map_dir} ({self._map_size()} places, {self._search_kind()} search), '
            f'top_k {p.top_k}, {self._rerank_text(p)}, {self._sequence_text(p)}, '
            f'describer on {runtime_text(self.localizer.describer)}, '
            f'initialpose {p.initialpose_policy}, worker {"two stages" if self.worker.stages == 2 else "one thread"}, '
            f'inputs '
            f'{", ".join(self.resolve_topic_name(i.topic) for i in self.inputs if i.role in ("left", "right"))}')

    # -- start-up ---------------------------------------------------------------------------------

    def _sequence_text(self, p: NodeParams) -> str:
        """Sequence matching as the ready line says it: off, or its length and what its lines count."""
        if p.sequence_length <= 1:
            return 'sequence matching off'
        rates = self.localizer.sequence_rates
        if rates is None:
            lines = 'lines in frames'
        elif all(r is None for r in rates):
            lines = "lines in frames (the map's stamps give no rate)"
        else:
            known = [r for r in rates if r is not None]
            low, high = f'{min(known):.1f}', f'{max(known):.1f}'
            lines = f'lines in seconds ({low if low == high else f"{low}-{high}"} map rows a second'
            lines += ')' if len(known) == len(rates) else f'; {len(rates) - len(known)} lane(s) in frames)'
        return f'sequence matching over {p.sequence_length} frames, {lines}'

    def _rerank_text(self, p: NodeParams) -> str:
        """The re-ranking as the ready line says it: on, off, or asked for on a map without local features."""
        loc = self.localizer
        if loc.reranks:
            return f're-ranking first {p.rerank_k} (lead {p.rerank_lead})'
        if p.rerank_k <= 1:
            return 're-ranking off'
        if not has_local_features(loc.describer):
            return f're-ranking off ({loc.describer.kind} describer: no local features)'
        return 're-ranking off (the map stores no local features: rebuild it with build-map to have them)'

    def _build_localizer(self, p: NodeParams):
        from i2p_rec_core.depth.factory import build_depth, default_backend
        from i2p_rec_core.localizer import FrameGate, Localizer
        from i2p_rec_core.retrieval.check import VerifyConfig
        from i2p_rec_core.retrieval.sequence import SequenceConfig

        check = VerifyConfig(p.check_k, p.check_radius, rerank_k=p.rerank_k, rerank_lead=p.rerank_lead)
        sequence = SequenceConfig(length=p.sequence_length, lines=p.sequence_lines)
        gate = FrameGate(min_bev_cells=p.min_bev_cells)
        spec = p.depth_backend or default_backend(p.mode)
        try:
            depth = build_depth(spec, require=p.mode)
        except I2PRecError as err:
            msg = f'mode {p.mode}, depth_backend {spec!r}: {err}'
            raise type(err)(msg) from None
        stereo = p.mode == 'stereo'
        mount = None if p.camera_mount.strip() in ('', 'tf') else CameraMount.parse(p.camera_mount)
        return Localizer.from_paths(p.map_dir, p.model_path or None, depth=depth if stereo else None,
                                    mono_depth=None if stereo else depth, top_k=p.top_k, verify=check,
                                    sequence=sequence, gate=gate, mount=mount, index=p.index,
                                    runtime=p.describer_runtime)

    def _search_kind(self) -> str:
        index = getattr(self.localizer, 'index', None)
        return 'exact' if index is None else f'{index.kind} index'

    def _map_size(self) -> int:
        db = getattr(self.localizer, 'database', None)
        return len(db.poses) if db is not None else -1

    # -- executor thread: inputs --------------------------------------------------------------------

    def _input_qos(self, reliability: ReliabilityPolicy) -> QoSProfile:
        return QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST, reliability=reliability,
                          durability=DurabilityPolicy.VOLATILE)

    @_guarded
    def _refresh_inputs(self) -> None:
        """Subscribe each input with the reliability its publishers call for (qos auto) or the fixed one."""
        for inp in self.inputs:
            infos = self.get_publishers_info_by_topic(self.resolve_topic_name(inp.topic))
            inp.publishers = len(infos)
            if self.params.qos == 'reliable':
                want = ReliabilityPolicy.RELIABLE
            elif self.params.qos == 'sensor_data':
                want = ReliabilityPolicy.BEST_EFFORT
            elif not infos:
                # auto, nobody publishes yet: subscribe once a publisher is known, with its reliability (as
                # rosbag2 records); a subscription made for earlier publishers stays as it is
                continue
            else:
                reliable = all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE for i in infos)
                want = ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
            if inp.subscription is not None and want == inp.reliability:
                continue
            if inp.subscription is not None:
                self.destroy_subscription(inp.subscription)
            events = SubscriptionEventCallbacks(
                incompatible_qos=functools.partial(self._on_incompatible_qos, inp.topic),
                message_lost=functools.partial(self._on_message_lost, inp),
                matched=functools.partial(self._on_matched, inp))
            inp.matched = 0
            take = functools.partial(self._on_message, inp)  # (msg, message_info): rclpy passes both
            inp.subscription = self.create_subscription(inp.msg_type, inp.topic, take, self._input_qos(want),
                                                        event_callbacks=events)
            inp.reliability = want
            if infos:
                self.get_logger().info(f'input {self.resolve_topic_name(inp.topic)}: {len(infos)} publisher(s), '
                                       f'subscribed {want.name.lower().replace("_", " ")}')
        if self._publishers_since is None and any(i.publishers for i in self.inputs if i.role in ('left', 'right')):
            self._publishers_since = time.monotonic()

    @_guarded
    def _on_message(self, inp: _Input, msg: Any, info: dict) -> None:
        if inp.role in ('left', 'right'):
            inp.gaps.add(info.get('publication_sequence_number'), max(inp.publishers, inp.matched))
        inp.callback(msg)

    @_guarded
    def _on_matched(self, inp: _Input, info: Any) -> None:
        inp.matched = int(info.current_count)

    @_guarded
    def _on_message_lost(self, inp: _Input, info: Any) -> None:
        inp.lost += int(info.total_count_change)
        inp.last_lost_t = time.monotonic()

    @_guarded
    def _on_incompatible_qos(self, topic: str, info: Any) -> None:
        policy = qos_policy_name_from_kind(info.last_policy_kind)
        self._warn(f'qos:{topic}', f'a publisher of {self.resolve_topic_name(topic)} offers a QoS this subscription '
                                   f'cannot take ({policy}); set qos:=auto or match the publisher')

    @_guarded
    def _on_info(self, role: str, msg: Any) -> None:
        self._seen(role)
        self._infos[role] = msg

    @_guarded
    def _on_image(self, role: str, msg: Any) -> None:
        self._seen(role)
        stamp = stamp_to_ns(msg)
        self._check_stamp(stamp)
        if self.params.mode == 'mono':
            self._submit(stamp, msg, None)
            return
        pair = self.sync.add_left(stamp, msg) if role == 'left' else self.sync.add_right(stamp, msg)
        if self.sync.dropped > self._unmatched_seen:
            self._unmatched_seen = self.sync.dropped
            drop = self.sync.last_drop
            self._warn('sync', f'stereo images not paired: {drop.describe(self.sync.slop_ns)}')
        if pair is not None:
            self._submit(pair.stamp_ns, pair.left, pair.right)

    def _seen(self, role: str) -> None:
        for inp in self.inputs:
            if inp.role == role:
                inp.received += 1
                inp.last_t = time.monotonic()

    def _check_stamp(self, stamp_ns: int) -> None:
        jump = self.stamps.check(stamp_ns)
        if jump is None:
            return
        # Backwards, every later pair would be 'late' and the waiting frame is from before: start over.
        if jump == 'backward':
            self.sync.clear()
            self.worker.discard_pending()
        self._epoch += 1
        self.handoff.reset()
        self.stats.stamp_jump()
        self._log(f'image stamps jumped {jump} by {abs(self.stamps.last_jump_s):.1f} s (a bag loop, a simulation '
                  f'reset or a driver restart): stereo pairing, the waiting frame, the hand-off run and the '
                  f'sequence history start over')

    def _submit(self, stamp_ns: int, left: Any, right: Any | None) -> None:
        self.stats.frame_in()
        need = ('left_info', 'right_info') if right is not None else ('left_info',)
        missing = [i.topic for i in self.inputs if i.role in need and i.role not in self._infos]
        if missing:
            names = ', '.join(self.resolve_topic_name(t) for t in missing)
            self._skip(stamp_ns, f'no CameraInfo received yet on {names}', key='no CameraInfo')
            return
        self._last_complete = time.monotonic()
        frame = FrameInput(stamp_ns, left, self._infos['left_info'], right, self._infos.get('right_info'))
        if self._wants_odometry:
            with self._passed_lock:
                self._passed.append((self._epoch, frame))
        self.worker.submit(_Frame(frame, time.perf_counter(), self._epoch))

    @_guarded
    def _on_odometry(self, msg: Any) -> None:
        with self._odometry_lock:
            self.odometry.add_message(msg)

    def _observe_passed(self, epoch: int, stamp_ns: int) -> None:
        """Show motion stereo the frames of this stream that came since the last one processed, before ``stamp_ns``
        (those the worker dropped for newer ones): its past is then the camera's, as in offline replay."""
        with self._passed_lock:
            passed = [f for e, f in self._passed if e == epoch and f.stamp_ns < stamp_ns]
            kept = [(e, f) for e, f in self._passed if e == epoch and f.stamp_ns > stamp_ns]
            self._passed.clear()
            self._passed.extend(kept)
        for f in passed:
            if self._last_motion_ns is not None and f.stamp_ns <= self._last_motion_ns:
                continue
            pose = self._camera_pose(f.stamp_ns, warn=False)
            if pose is None:
                continue
            try:
                observe_frame(self.localizer, dataclasses.replace(f, camera_pose=pose))
            except I2PRecError:
                continue  # a bad dropped frame: its own turn would have skipped it too
            self._last_motion_ns = f.stamp_ns

    def _camera_pose(self, stamp_ns: int, warn: bool = True):
        """T_odom_cam at an image's stamp (the odometry's base_frame through the camera's mount), None without."""
        with self._odometry_lock:
            T_odom_base = self.odometry.at(stamp_ns)
        if T_odom_base is None:
            if not warn:
                return None
            self._warn('no odometry', f'no odometry on {self.resolve_topic_name(self.params.odom_topic.strip())} '
                                      f'at {stamp_ns / 1e9:.6f}: the mono network answers this frame')
            return None
        mount = self.localizer.mount
        return T_odom_base @ (mount.T_base_cam if mount is not None else OPTICAL_TO_FLU)

    @_guarded
    def _on_tf_static(self, msg: Any) -> None:
        self._tf_static.append(msg)

    def _resolve_mount(self, frame: FrameInput) -> str | None:
        """camera_mount 'tf': the camera's mount from /tf_static (once); a reason to skip the frame while it
        cannot be had."""
        camera_frame = str(frame.left_info.header.frame_id)
        try:
            T = static_transform(list(self._tf_static), self.params.base_frame, camera_frame)
            mount = CameraMount(T)
        except I2PRecError as err:
            return f'camera_mount tf: no {self.params.base_frame} -> {camera_frame} on /tf_static yet ({err})'
        self.localizer.set_mount(mount)
        self._mount_pending = False
        xyz = T[:3, 3]
        self.get_logger().info(f'camera mount from /tf_static: {camera_frame} at ({xyz[0]:.3f}, {xyz[1]:.3f}, '
                               f'{xyz[2]:.3f}) m in {self.params.base_frame}')
        return None

    @_guarded
    def _on_relocalize(self, request: Any, response: Any) -> Any:
        response.message = self.handoff.rearm()
        response.success = self.params.initialpose_policy != 'never'
        self._epoch += 1  # a kidnapped robot: the sequence history is of another place
        self.get_logger().info(f'relocalize: {response.message}')
        return response

    # -- worker thread: msg -> numpy -> Localizer -> msg (msg_tools.frame, shared with the replay) ----------

    def _process(self, frame: _Frame) -> None:
        """Both stages on one thread (``pipeline_depth`` false)."""
        prepared = self._prepare(frame)
        if prepared is not None:
            self._finish(prepared)

    def _prepare(self, frame: _Frame) -> tuple[_Frame, PreparedFrame] | None:
        """The first stage: camera mount, odometry, msg -> numpy and depth; None for a frame skipped here."""
        if frame.epoch != self._prepare_epoch:
            self._prepare_epoch = frame.epoch
            self.localizer.reset_sequence(matching=False)  # motion stereo's past frames: not this stream's any more
            self._last_motion_ns = None
        if self._mount_pending:
            waiting = self._resolve_mount(frame.input)
            if waiting is not None:
                self._skip(frame.input.stamp_ns, waiting, key='camera mount')
                return None
        inp = frame.input
        if self._wants_odometry:  # resolved here, not on arrival: the odometry of the image's instant may trail it
            self._observe_passed(frame.epoch, inp.stamp_ns)
            inp = dataclasses.replace(inp, camera_pose=self._camera_pose(inp.stamp_ns))
            self._last_motion_ns = inp.stamp_ns
        try:
            return frame, prepare_frame(self.localizer, inp)
        except I2PRecError as err:
            self._skip(frame.input.stamp_ns, str(err))
            return None

    def _finish(self, prepared: tuple[_Frame, PreparedFrame]) -> None:
        """The second stage, in arrival order: describe, search, check, hand-off and publish."""
        frame, ready = prepared
        if frame.epoch != self._finish_epoch:
            self._finish_epoch = frame.epoch
            self.localizer.reset_sequence(depth=False)  # sequence matching's history: of another stream
        try:
            answer = finish_frame(self.localizer, ready, self.output, self.types, self.handoff)
        except FrameRefused as err:
            self.stats.frame_refused(err.reason)
            self._warn(f'refused:{err.reason}', f'frame {frame.input.stamp_ns / 1e9:.6f} refused: {err}')
            return
        except I2PRecError as err:
            self._skip(frame.input.stamp_ns, str(err))
            return
        if not self.context.ok():  # shutting down: the publishers are going
            return
        t0, c0 = time.perf_counter(), time.thread_time()
        for name, msg in answer.messages.items():
            self.publishers_by_output[name].publish(msg)
        t1, c1 = time.perf_counter(), time.thread_time()
        if answer.handed_off:
            best = answer.candidates[0].position
            self.get_logger().info(f'initialpose: handed off ({best[0]:.1f}, {best[1]:.1f}) in '
                                   f'{self.params.frame_id}, confidence {answer.result.confidence:.3f}')
        self.stats.frame_out((t1 - frame.received) * 1e3, answer.convert_ms, answer.messages_ms + (t1 - t0) * 1e3,
                             answer.result.timing_ms, answer.cpu_ms + (c1 - c0) * 1e3, answer.result.confidence,
                             answer.handed_off)

    def _on_worker_error(self, err: BaseException) -> None:
        # Not an I2PRecError: a bug or an unexpected input; keep serving and say what it was.
        if not self.context.ok():
            return  # a publish raced the shutdown (Ctrl-C mid-frame): nothing to report
        text = f'{type(err).__name__}: {err}'
        self.stats.frame_failed(text)
        self._warn(f'error:{type(err).__name__}', f'frame failed: {text}', error=True)

    def _on_callback_error(self, where: str, err: BaseException) -> None:
        text = f'{type(err).__name__}: {err}'
        self.stats.frame_failed(f'{where}: {text}')
        self._warn(f'callback:{where}:{type(err).__name__}', f'{where} failed: {text}', error=True)

    # -- reporting --------------------------------------------------------------------------------

    def _skip(self, stamp_ns: int, reason: str, key: str | None = None) -> None:
        self.stats.frame_skipped(reason)
        self._warn(key or reason, f'frame {stamp_ns / 1e9:.6f} skipped: {reason}')

    def _warn(self, key: str, text: str, error: bool = False) -> None:
        """A warning throttled per problem (``key``): the same problem at most once per warn_period."""
        now = time.monotonic()
        with self._warn_lock:  # the executor and the worker both warn
            last = self._warned.get(key)
            if last is not None and now - last < self.params.warn_period:
                return
            if len(self._warned) > 256:  # many distinct problems: forget old ones rather than grow
                self._warned.clear()
            self._warned[key] = now
        self._log(text, error)

    def _log(self, text: str, error: bool = False) -> None:
        # One call site per severity: rclpy refuses a call site whose severity changes between calls.
        logger = self.get_logger()
        if error:
            logger.error(text)
        else:
            logger.warning(text)

    def input_warning(self) -> str | None:
        """Why no complete frame arrives though the image topics have publishers (None: no such problem)."""
        now = time.monotonic()
        images = [i for i in self.inputs if i.role in ('left', 'right')]
        if not all(i.publishers for i in images) or self._publishers_since is None:
            return None
        if now - self._publishers_since < STALL_S:
            return None
        if self._last_complete is not None and now - self._last_complete < STALL_S:
            return None
        silent = [i for i in images if i.last_t is None or now - i.last_t >= STALL_S]
        lossy = [i for i in images if i.last_lost_t is not None and now - i.last_lost_t < STALL_S]
        if silent or lossy:
            names = ', '.join(self.resolve_topic_name(i.topic) for i in (silent or lossy))
            mode = ', '.join(sorted({i.reliability.name.lower().replace('_', ' ') for i in images if i.reliability}))
            lost = sum(i.lost for i in images)
            return (f'{names}: publishers, but no complete frame for {STALL_S:.0f} s ({lost} images lost in '
                    f'transport, subscribed {mode}): {_TRANSPORT_FIX}')
        infos = [i for i in self.inputs if i.role.endswith('_info') and i.role not in self._infos]
        if infos:
            names = ', '.join(self.resolve_topic_name(i.topic) for i in infos)
            return f'images arrive but no CameraInfo on {names}: check its remapping and its publisher'
        return (f'images arrive but no stereo pair for {STALL_S:.0f} s: left and right stamps differ by more '
                f'than sync_slop ({self.params.sync_slop} s)?')

    def diagnostics(self):
        """The current :class:`~i2p_rec_ros.diagnostics.DiagnosticsSnapshot`."""
        inputs = [(f'publishers {i.topic}', f'{i.publishers} ({i.reliability.name.lower() if i.reliability else "-"})')
                  for i in self.inputs]
        inputs += [(f'matched {i.topic}', str(i.matched)) for i in self.inputs]
        images = [i for i in self.inputs if i.role in ('left', 'right')]
        inputs += [(f'lost in transport {i.topic}', str(i.lost)) for i in images]
        inputs += [(f'images received {i.topic}', str(i.received)) for i in images]
        inputs += [(f'images missed {i.topic}', str(i.gaps.missed)) for i in images]
        return self.stats.snapshot(self.worker.dropped, self.sync.dropped, self.worker.pending,
                                   handoff=self.handoff.describe(), extra=inputs, warning=self.input_warning())

    @_guarded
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
