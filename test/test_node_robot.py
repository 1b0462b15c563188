"""place_node on a robot, over real DDS on loopback: default DDS settings, the hand-off to a localizer, clock
jumps, blank frames, and callbacks that never raise.

Each test has its own ROS_DOMAIN_ID (90..97). The camera side is either the test's own rclpy client or, where
the Fast DDS profile matters, a separate process (test/publish_bag.py) started without it, as a driver would be.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from node_harness import (
    PARAMS_YAML,
    Session,
    bag_frames,
    decoded_frames,
    diagnostic_values,
    publish_bag_process,
    run_cli,
    stamp_ns,
    start_bag_publisher,
    stereo_publishers,
)


@pytest.fixture(scope='module')
def bag(tmp_path_factory, kitti_dir) -> Path:
    out = tmp_path_factory.mktemp('robot_bag') / 'bag'
    run_cli(['kitti2bag', '--kitti-root', kitti_dir, '--sequence', '04', '--out', out])
    return out


class Robot(Session):
    """A session (the node with the package's YAML, a test client) that collects the node's outputs."""

    def __init__(self, domain: int, log_dir: Path, profile: bool = True, **params) -> None:
        super().__init__(domain, {'diagnostics_period': 0.25, **params}, log_dir, PARAMS_YAML, profile)
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped

        self.cands = self.client.subscribe(PoseArray, '/candidates')
        self.best = self.client.subscribe(PoseWithCovarianceStamped, '/best_pose')
        self.initial = self.client.subscribe(PoseWithCovarianceStamped, '/initialpose')
        self.diags = self.client.subscribe(DiagnosticArray, '/diagnostics')
        assert self.node.wait_log(r'\bready\b', 120), f'node did not come up:\n{self.node.log()}'

    def values(self) -> dict:
        return diagnostic_values(self.diags)

    def wait_answers(self, n: int, timeout: float = 30.0) -> bool:
        return self.client.wait_for(lambda: len(self.cands) >= n, timeout)


@pytest.fixture
def robot(tmp_path):
    made: list[Robot] = []

    def make(domain: int, **params) -> Robot:
        r = Robot(domain, tmp_path / f'robot{len(made)}', **params)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def _publish(pubs, msgs: dict, stamp: int, keys=('left_info', 'right_info', 'left', 'right')) -> None:
    from builtin_interfaces.msg import Time

    for key in keys:
        msgs[key].header.stamp = Time(sec=stamp // 10**9, nanosec=stamp % 10**9)
        pubs[key].publish(msgs[key])


def test_default_dds_settings_answer_full_size_frames(robot, default_kitti_map, bag):
    """No Fast DDS profile anywhere and the node's defaults: a reliable driver's full-size stereo frames are
    answered (qos auto subscribes reliable); a best-effort driver that sends over shared memory is followed
    too; a best-effort driver without it loses its images, and /diagnostics says why and what to change."""
    r = robot(90, profile=False, map_dir=default_kitti_map)
    # The product's defaults end to end: the default map stores local features, so the node re-ranks.
    assert r.node.wait_log(r're-ranking first 10 \(lead 25\)', 5), r.node.log()
    # 2 Hz. Without a profile, reliable delivery of 2.8 MB frames stalls (lost UDP fragments wait for the
    # writer's heartbeat) and then bursts: the node's frame backlog answers the burst in full.
    first = publish_bag_process(bag, 90, reliability='reliable', frames=10, rate_hz=2.0)
    assert first['matched']
    r.wait_answers(10, 20)
    reliable = _settled_counts(r)
    answered_reliable = len({stamp_ns(c.msg) for c in r.cands} & set(first['sent']))
    assert reliable['received'] >= 9 and reliable['answered'] + reliable['dropped'] >= 9, (r.values(), r.node.log())
    assert answered_reliable == reliable['answered'] >= 9, (answered_reliable, reliable, r.node.log())
    assert 'subscribed reliable' in r.node.log()

    n0 = len(r.cands)
    second = publish_bag_process(bag, 90, reliability='best_effort', frames=10, rate_hz=2.0, profile=True,
                                 stamp_offset_s=10.0)
    r.wait_answers(n0 + 10, 20)
    both = _settled_counts(r)
    best_effort = {k: both[k] - reliable[k] for k in both}
    answered_best_effort = len({stamp_ns(c.msg) for c in r.cands[n0:]} & set(second['sent']))
    assert best_effort['received'] >= 9 and best_effort['answered'] + best_effort['dropped'] >= 9, (
        best_effort, r.node.log())
    assert answered_best_effort == best_effort['answered'] >= 9, (answered_best_effort, best_effort,
                                                                  r.node.log())
    assert 'subscribed best effort' in r.node.log()

    # The driver that cannot get large images through best effort: publishers, no frames -> WARN with the fix.
    # It publishes for ~20 s at most; once the node has warned, it is stopped (Ctrl-C: rclpy shuts down).
    proc = start_bag_publisher(bag, 90, reliability='best_effort', frames=51, rate_hz=2.5, stamp_offset_s=20.0)
    seen: list[str] = []

    def warned_now() -> bool:
        seen.append(_status_message(r.diags))
        return 'no complete frame' in seen[-1]

    try:
        warned = r.client.wait_for(warned_now, 25)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
    message = seen[-1]
    code = r.close()
    assert code == 0, r.node.log()
    assert warned and message.startswith('WARN') and 'lost in transport' in message, message
    assert 'make the publisher reliable' in message and 'fastdds_large_messages.xml' in message, message
    print(f'\ndefault DDS settings: reliable {reliable["received"]}/10 reached the node ({answered_reliable} '
          f'answered), best effort over shared memory {best_effort["received"]}/10 ({answered_best_effort} '
          f'answered); best effort without it: "{message[:90]}..."')


def _settled_counts(r: Robot, timeout: float = 10.0) -> dict[str, int]:
    """The node's frame counts once every received frame is accounted for (answered, dropped for a newer one,
    refused, skipped or failed; none waiting), from /diagnostics."""
    keys = ('received', 'answered', 'dropped', 'skipped')
    counts: dict[str, int] = {}

    def settled() -> bool:
        v = r.values()
        if not v:
            return False
        counts.clear()
        counts.update({k: int(v[f'frames {k}']) for k in keys})
        refused = sum(int(n) for k, n in v.items() if k.startswith('frames refused'))
        done = counts['answered'] + counts['dropped'] + counts['skipped'] + refused + int(v['frame errors'])
        return v['frames waiting'] == '0' and done >= counts['received']

    assert r.client.wait_for(settled, timeout), (counts, r.values())
    return dict(counts)


def _status_message(diags) -> str:
    """The newest place_node status line of the collected /diagnostics, with its level (OK / WARN / ERROR)."""
    for d in reversed(list(diags)):
        for status in d.msg.status:
            if 'place_node' in status.name:
                return f'{("OK", "WARN", "ERROR", "STALE")[status.level[0]]}: {status.message}'
    return ''


def test_one_initialpose_per_handoff_and_relocalize_rearms(robot, default_kitti_map, bag):
    """50 frames in order -> exactly one initialpose (policy once, the defaults); relocalize, 20 more -> one more.
    best_pose carries every answer."""
    from std_srvs.srv import Trigger

    frames = decoded_frames(bag_frames(bag, 50))
    r = robot(94, map_dir=default_kitti_map)
    pubs = stereo_publishers(r.client)
    assert r.client.wait_matched(list(pubs.values()))
    t0 = time.time_ns()
    for i, msgs in enumerate(frames):  # 5 Hz, stamps in order (0.2 s apart)
        _publish(pubs, msgs, t0 + i * 200_000_000)
        time.sleep(0.2)
    r.wait_answers(len(frames) // 2, 30)
    time.sleep(1.0)
    assert len(r.initial) == 1, (len(r.initial), r.values())
    assert r.values()['initialpose'] == 'handed off' and len(r.best) == len(r.cands)
    handed = r.initial[0].msg
    # the hand-off is a confident answer's pose, in the map frame, with the covariance of the answer
    assert handed.header.frame_id == 'map' and stamp_ns(handed) in {stamp_ns(b.msg) for b in r.best}

    client = r.client.node.create_client(Trigger, 'relocalize')
    assert client.wait_for_service(timeout_sec=10)
    future = client.call_async(Trigger.Request())
    assert r.client.wait_for(future.done, 10)
    assert future.result().success and 're-armed (was handed off)' in future.result().message
    n_cands = len(r.cands)
    t1 = time.time_ns()
    for i, msgs in enumerate(frames[:20]):
        _publish(pubs, msgs, t1 + i * 200_000_000)
        time.sleep(0.2)
    r.wait_answers(n_cands + 10, 30)
    time.sleep(1.0)
    values = r.values()
    code = r.close()
    assert code == 0, r.node.log()
    assert len(r.initial) == 2, (len(r.initial), values)
    assert values['initialposes published'] == '2' and values['initialpose'] == 'handed off', values
    assert stamp_ns(r.initial[1].msg) >= t1
    print(f'\nhand-off: {len(r.cands)} answers, {len(r.best)} best_pose, 2 initialpose '
          f'(after {sum(stamp_ns(c.msg) <= stamp_ns(handed) for c in r.cands)} answers the first time)')


def test_stamps_jumping_back_do_not_deafen_the_node(robot, default_kitti_map, bag):
    """10 frames, then 10 stamped 100 s earlier (a bag loop, a simulation reset): the second ten are answered."""
    frames = decoded_frames(bag_frames(bag, 10))
    r = robot(95, map_dir=default_kitti_map)
    pubs = stereo_publishers(r.client)
    assert r.client.wait_matched(list(pubs.values()))
    t0 = time.time_ns()
    first = [t0 + i * 300_000_000 for i in range(10)]
    second = [s - 100 * 10**9 for s in first]
    for stamp, msgs in zip(first + second, frames + frames):
        _publish(pubs, msgs, stamp)
        time.sleep(0.3)
    r.wait_answers(18, 30)
    time.sleep(0.5)
    values = r.values()
    code = r.close()
    assert code == 0, r.node.log()
    answered = {stamp_ns(c.msg) for c in r.cands}
    assert len(answered & set(second)) >= 8, (len(answered & set(second)), values)
    assert values['stamp jumps'] == '1', values
    # said once: the stamps went 102.7 s back, from the last of the first ten to the first of the second
    assert len(re.findall(r'image stamps jumped backward by 102\.7 s', r.node.log())) == 1, r.node.log()


def test_blank_frames_are_refused_and_a_real_one_answered(robot, default_kitti_map, bag):
    """5 black pairs (a lens cap, a dead camera) with a valid CameraInfo: no candidates, no best_pose, no
    initialpose, counted by reason; the real pair after them is answered."""
    frames = decoded_frames(bag_frames(bag, 1))
    r = robot(96, map_dir=default_kitti_map, initialpose_policy='always', consistency_frames=1, min_confidence=0.0)
    pubs = stereo_publishers(r.client)
    assert r.client.wait_matched(list(pubs.values()))
    msgs = frames[0]
    black = {k: v for k, v in msgs.items()}
    from sensor_msgs.msg import Image

    for key in ('left', 'right'):
        img = msgs[key]
        black[key] = Image(header=img.header, height=img.height, width=img.width, encoding=img.encoding,
                           is_bigendian=img.is_bigendian, step=img.step, data=bytes(len(img.data)))
    t0 = time.time_ns()
    # Calibration first, as from a driver running a while: with all four topics published at once, the first
    # pair can meet the node before the right CameraInfo does, and is then (rightly) skipped, not refused.
    _publish(pubs, black, t0 - 200_000_000, keys=('left_info', 'right_info'))
    time.sleep(0.5)
    for i in range(5):
        _publish(pubs, black, t0 + i * 200_000_000)
        # One at a time: on a loaded machine the first frames (a cold SGBM and describer) would otherwise queue
        # past frame_backlog, and a pushed-out frame is counted as dropped, not refused.
        assert r.client.wait_for(lambda n=str(i + 1): r.values().get('frames refused (featureless image)') == n,
                                 20), f'frame {i}: {r.values()}\n{r.node.log()[-3000:]}'  # a str: shown whole
    assert not r.cands and not r.best and not r.initial
    real = t0 + 5 * 200_000_000
    _publish(pubs, msgs, real)
    assert r.wait_answers(1, 30), r.node.log()
    time.sleep(0.5)
    code = r.close()
    assert code == 0, r.node.log()
    assert [stamp_ns(c.msg) for c in r.cands] == [real] and [stamp_ns(b.msg) for b in r.best] == [real]
    assert 'refused: frame refused (featureless image)' in r.node.log()


def test_no_exception_leaves_a_callback_and_both_severities_log(default_kitti_map):
    """In-process: an ERROR then a WARN (and the reverse) from the node's logger, and callbacks fed garbage, do
    not raise; the problems are counted and logged (rclpy refuses one call site with two severities)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from i2p_rec_ros.place_node import PlaceNode

    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    ctx = Context()
    rclpy.init(context=ctx, domain_id=97, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = PlaceNode(context=ctx, parameter_overrides=[Parameter('map_dir', value=str(default_kitti_map)),
                                                           Parameter('warn_period', value=0.0)])
        try:
            node._warn('a', 'an error first', error=True)
            node._warn('b', 'then a warning')
            node._warn('c', 'and an error again', error=True)
            node._on_image('left', object())  # not a message at all
            node._on_info('left_info', None)
            node._publish_diagnostics()
            values = dict(node.diagnostics().values)
            assert values['frame errors'] == '1' and '_on_image' in values['last error'], values
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_images_the_input_queue_drops_while_the_node_is_busy_are_counted(default_kitti_map):
    """In-process, real DDS: images published while the node's executor takes none overflow the subscription's
    queue (KEEP_LAST 5), which drops the oldest without a word; the node counts them from the publication
    sequence numbers, so every image sent is either received or missed."""
    import numpy as np
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import Image

    from i2p_rec_ros.place_node import PlaceNode

    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    ctx = Context()
    rclpy.init(context=ctx, domain_id=93, signal_handler_options=SignalHandlerOptions.NO)
    try:
        camera = rclpy.create_node('camera', context=ctx)
        # deep enough that the publisher never drops an image itself: every gap is the node's queue
        pub = camera.create_publisher(Image, '/left/image_rect', QoSProfile(depth=100,
                                                                           reliability=ReliabilityPolicy.RELIABLE))
        node = PlaceNode(context=ctx, parameter_overrides=[Parameter('map_dir', value=str(default_kitti_map))])
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        try:
            left = next(i for i in node.inputs if i.role == 'left')
            values = dict(node.diagnostics().values)
            assert values['images received left/image_rect'] == '0', values

            def spin(until, seconds: float) -> bool:
                t0 = time.monotonic()
                while time.monotonic() - t0 < seconds:
                    executor.spin_once(timeout_sec=0.05)
                    if until():
                        return True
                return until()

            assert spin(lambda: left.subscription is not None and left.matched == 1, 10)
            image = Image(height=4, width=8, encoding='mono8', step=8, data=np.zeros(32, np.uint8).tobytes())
            pub.publish(image)  # the first image taken: numbers count from it
            assert spin(lambda: left.received == 1, 10)
            for _ in range(20):  # the executor takes nothing meanwhile
                pub.publish(image)
            time.sleep(0.5)
            spin(lambda: left.received + left.gaps.missed == 21, 5)
            time.sleep(0.3)
            spin(lambda: False, 0.3)  # nothing more arrives
            values = dict(node.diagnostics().values)
        finally:
            executor.shutdown()
            node.destroy_node()
            camera.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    received, missed = int(values['images received left/image_rect']), int(values['images missed left/image_rect'])
    assert received + missed == 21 and received <= 1 + 5 and missed >= 15, values
    assert values['images missed right/image_rect'] == '0' and values['lost in transport left/image_rect'] == '0'
