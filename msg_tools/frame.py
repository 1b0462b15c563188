"""The one frame path of place_node and the offline replay: input messages -> numpy -> Localizer -> output messages.

:func:`answer_frame` takes one complete input frame (the (left) image, the right image in stereo, their
CameraInfos), localizes it and builds the messages place_node publishes, in two stages that one thread each may
run (place_node's two-stage worker): :func:`prepare_frame` (msg -> numpy, depth) and :func:`finish_frame` (BEV,
descriptor, search, check, messages):

* ``candidates`` - geometry_msgs/PoseArray of the top-K map poses, best first, frame ``frame_id``,
  stamped with the (left) image's stamp;
* ``scored_candidates`` - sensor_msgs/PointCloud2, the same candidates as a stamped table of pose, descriptor
  distance, BEV-check score, the answer's confidence, map row and frame (:mod:`msg_tools.candidates`);
* ``best_pose`` - geometry_msgs/PoseWithCovarianceStamped of the top-1, every answered frame (unless
  ``best_pose`` is off): the answer stream, for monitoring;
* ``initialpose`` - the same message when the stream's :class:`~msg_tools.handoff.HandOff` hands this answer
  off to the localizer (confident, consistent with the answers before it; at most once under policy ``once``);
* ``bev`` - sensor_msgs/Image mono8 of the query BEV, with ``bev``.

The node publishes them (keeping its threads, QoS and diagnostics), the replay writes them to a bag
(keeping its bag I/O): both turn a frame into answers here, so live and offline answers cannot drift apart.
Messages are built with the given *types* (:class:`~msg_tools.types.RclpyTypes` live,
:class:`~msg_tools.types.RosbagsTypes` for bags); the inputs may be of either family.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from i2p_rec_core.errors import ConfigError, FrameRefused
from i2p_rec_core.localizer import Localizer, LocalizeResult, Query

from .camera_info import camera_info_to_camera
from .candidates import candidates_to_pose_array, candidates_to_pose_with_covariance, candidates_to_scored
from .handoff import HandOff
from .image import camera_image_to_numpy, numpy_to_image
from .types import MessageTypes

__all__ = ['OUTPUTS', 'OUTPUT_TYPES', 'FrameAnswer', 'FrameInput', 'OutputConfig', 'PreparedFrame', 'answer_frame',
           'finish_frame', 'observe_frame', 'prepare_frame']

#: the output names, in publication order
OUTPUTS: tuple[str, ...] = ('candidates', 'scored_candidates', 'best_pose', 'initialpose', 'bev')
#: output name -> its message type
OUTPUT_TYPES: dict[str, str] = {'candidates': 'geometry_msgs/msg/PoseArray',
                                'scored_candidates': 'sensor_msgs/msg/PointCloud2',
                                'best_pose': 'geometry_msgs/msg/PoseWithCovarianceStamped',
                                'initialpose': 'geometry_msgs/msg/PoseWithCovarianceStamped',
                                'bev': 'sensor_msgs/msg/Image'}


@dataclass(frozen=True)
class FrameInput:
    """One complete input frame, messages still unconverted (either message family).

    Attributes:
        stamp_ns: the frame's stamp (the left image's), nanoseconds.
        left, left_info: the (left, or mono) sensor_msgs/Image and its CameraInfo.
        right, right_info: the right Image and CameraInfo of a stereo frame; None for mono.
        camera_pose: float64 [4, 4] T_odom_cam, the (mono) camera's optical frame in the odometry frame at
            ``stamp_ns``, for motion stereo; None without odometry.
    """

    stamp_ns: int
    left: Any
    left_info: Any
    right: Any | None = None
    right_info: Any | None = None
    camera_pose: np.ndarray | None = None

    @property
    def stereo(self) -> bool:
        return self.right is not None


@dataclass(frozen=True)
class OutputConfig:
    """What a frame's answer publishes (place_node's parameters of the same names).

    Attributes:
        frame_id: frame of the published poses (the map frame).
        top_k: candidates published (None = the Localizer's top_k).
        depth: rows of the ranking kept in :attr:`FrameAnswer.result` (>= top_k; the replay keeps more
            for its recall@N curve; the published messages hold top_k).
        best_pose: publish ``best_pose`` at all.
        bev: publish the query BEV as a mono8 image.
    """

    frame_id: str = 'map'
    top_k: int | None = None
    depth: int | None = None
    best_pose: bool = True
    bev: bool = False

    def __post_init__(self) -> None:
        if not self.frame_id:
            msg = 'frame_id must not be empty'
            raise ConfigError(msg)
        if self.top_k is not None and int(self.top_k) < 1:
            msg = f'top_k must be >= 1, got {self.top_k}'
            raise ConfigError(msg)


@dataclass(frozen=True)
class FrameAnswer:
    """A frame's answer and the messages that say it.

    Attributes:
        result: the Localizer's result (its candidates ``depth`` deep).
        candidates: the published top-K candidates.
        messages: output name (:data:`OUTPUTS`) -> message, for the outputs this frame publishes, in order.
        handed_off: this answer went out as ``initialpose``.
        convert_ms, messages_ms: wall time of msg -> numpy and of building the output messages.
        cpu_ms: this thread's CPU time for those two (the node's own cost beside the Localizer's).
    """

    result: LocalizeResult
    candidates: list
    messages: dict[str, Any]
    handed_off: bool
    convert_ms: float
    messages_ms: float
    cpu_ms: float


@dataclass(frozen=True)
class PreparedFrame:
    """A frame through its first stage (:func:`prepare_frame`): its images converted and its depth estimated.

    Attributes:
        frame: the input frame.
        query: the Localizer's query of its depth (:meth:`~i2p_rec_core.localizer.Query.from_depth`, carrying
            the depth's time), or None when the frame was refused.
        refused: why the frame carries no place (a blank or too small image), or None.
        convert_ms, cpu_ms: wall time of msg -> numpy, and this stage's CPU time for it.
    """

    frame: FrameInput
    query: Query | None
    refused: FrameRefused | None
    convert_ms: float
    cpu_ms: float


def prepare_frame(localizer: Localizer, frame: FrameInput) -> PreparedFrame:
    """The first stage of :func:`answer_frame`: msg -> numpy and the depth (see the module docstring); the
    depth back-ends are used here only, so one thread may prepare the next frame while another finishes this one.

    Raises:
        I2PRecError: the frame cannot be localized (bad CameraInfo, undecodable image, sizes that do not fit,
            no mono depth back-end, ...); the caller skips the frame and says why.
    """
    t0, c0 = time.perf_counter(), time.thread_time()
    camera = camera_info_to_camera(frame.left_info, frame.right_info if frame.stereo else None)
    left = camera_image_to_numpy(frame.left)
    query = (Query.stereo(left, camera_image_to_numpy(frame.right), camera) if frame.stereo
             else Query.mono(left, camera, pose=frame.camera_pose))
    t1, c1 = time.perf_counter(), time.thread_time()
    convert_ms, cpu_ms = (t1 - t0) * 1e3, (c1 - c0) * 1e3
    try:
        of_depth = localizer.estimate_depth(query, stamp=frame.stamp_ns * 1e-9)
    except FrameRefused as err:
        return PreparedFrame(frame, None, err, convert_ms, cpu_ms)
    return PreparedFrame(frame, of_depth, None, convert_ms, cpu_ms)


def finish_frame(localizer: Localizer, prepared: PreparedFrame, config: OutputConfig, types: MessageTypes,
                 handoff: HandOff | None = None) -> FrameAnswer:
    """The second stage of :func:`answer_frame`: describe, search, check and the output messages. Frames of one
    stream are finished in order (sequence matching and the hand-off keep their history).

    Raises:
        FrameRefused: the frame carries no place (blank, too small, an empty BEV): nothing is published.
    """
    frame = prepared.frame
    k = int(config.top_k or localizer.top_k)
    try:
        if prepared.refused is not None:
            raise prepared.refused
        result = localizer.localize(prepared.query, top_k=max(k, int(config.depth or k)),
                                    stamp=frame.stamp_ns * 1e-9)
    except FrameRefused:
        if handoff is not None:  # no answer breaks a run of consistent answers
            handoff.offer(frame.stamp_ns * 1e-9, None, None)
        raise
    t2, c2 = time.perf_counter(), time.thread_time()
    stamp = frame.left.header.stamp
    cands = result.candidates[:k]
    messages = {'candidates': candidates_to_pose_array(cands, stamp, config.frame_id, types),
                'scored_candidates': candidates_to_scored(cands, result.confidence, stamp, config.frame_id, types)}
    best = candidates_to_pose_with_covariance(cands, stamp, config.frame_id, types) if cands else None
    if config.best_pose and best is not None:
        messages['best_pose'] = best
    handed_off = handoff is not None and handoff.offer(
        frame.stamp_ns * 1e-9, cands[0].position if cands else None, result.confidence)
    if handed_off and best is not None:
        messages['initialpose'] = best
    if config.bev:
        bev8 = (result.bev.clip(0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        messages['bev'] = numpy_to_image(bev8, 'mono8', stamp, frame.left.header.frame_id, types)
    t3, c3 = time.perf_counter(), time.thread_time()
    return FrameAnswer(result, cands, messages, handed_off, prepared.convert_ms, (t3 - t2) * 1e3,
                       prepared.cpu_ms + (c3 - c2) * 1e3)


def answer_frame(localizer: Localizer, frame: FrameInput, config: OutputConfig, types: MessageTypes,
                 handoff: HandOff | None = None) -> FrameAnswer:
    """Localize one frame and build its output messages (see the module docstring): :func:`prepare_frame`,
    then :func:`finish_frame`.

    ``handoff``: the stream's hand-off state (None: no ``initialpose``); a refused frame breaks its run.

    Raises:
        FrameRefused: the frame carries no place (blank, too small, an empty BEV): nothing is published.
        I2PRecError: the frame cannot be localized (bad CameraInfo, undecodable image, sizes that do not fit,
            no mono depth back-end, ...); the caller skips the frame and says why.
    """
    return finish_frame(localizer, prepare_frame(localizer, frame), config, types, handoff)


def observe_frame(localizer: Localizer, frame: FrameInput) -> bool:
    """Show the Localizer's mono depth a frame it will not answer (one the node drops for a newer one), so that
    motion stereo keeps the camera's past; True when it was taken (a motion-stereo back-end and the frame's
    ``camera_pose``), False otherwise.

    Raises:
        I2PRecError: the frame's messages cannot be read (bad CameraInfo, undecodable image).
    """
    estimator = localizer.mono_depth
    if frame.stereo or frame.camera_pose is None or not getattr(estimator, 'needs_motion', False):
        return False
    estimator.observe(camera_image_to_numpy(frame.left), camera_info_to_camera(frame.left_info), frame.camera_pose,
                      frame.stamp_ns * 1e-9)
    return True
