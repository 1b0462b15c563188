"""Drive a real place_node over real DDS from pytest (and bench/bench_node.py): no mocks.

* :class:`NodeProcess`: the node in a subprocess of the venv's python, logs to files, stopped
  with SIGINT (the node's clean shutdown path), killed only if it hangs.
* :class:`RosClient`: an rclpy context of its own (explicit domain id, no signal handlers) with a
  background executor; subscriptions collect (receive time, message) pairs.
* :func:`bag_frames`: a kitti2bag bag's stereo frames as raw CDR, ready for ``pub.publish(raw)``.

Everything stays on loopback: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a domain id per caller.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
PROFILE = REPO / 'config' / 'fastdds_large_messages.xml'
PARAMS_YAML = REPO / 'config' / 'place_node.yaml'
SHM = Path('/dev/shm')

#: the four input topics of a stereo node, under the names kitti2bag writes
STEREO_TOPICS = {
    'left_info': '/kitti/camera_left/camera_info',
    'right_info': '/kitti/camera_right/camera_info',
    'left': '/kitti/camera_left/image_rect',
    'right': '/kitti/camera_right/image_rect',
}


def dds_env(domain_id: int, **extra: str) -> dict[str, str]:
    """The environment of a process that talks DDS: loopback only, own domain, large-message profile."""
    env = dict(os.environ)
    env.update({
        'ROS_DOMAIN_ID': str(domain_id),
        'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
        'FASTRTPS_DEFAULT_PROFILES_FILE': str(PROFILE),
        'RCUTILS_COLORIZED_OUTPUT': '0',
        'PYTHONUNBUFFERED': '1',
        'PYTHONDONTWRITEBYTECODE': '1',
    })
    env.update(extra)
    return env


def remaps(namespace: str = '/kitti') -> list[str]:
    """``--ros-args`` remappings of the node's relative inputs onto kitti2bag's topic names."""
    return [
        '-r', f'left/image_rect:={namespace}/camera_left/image_rect',
        '-r', f'left/camera_info:={namespace}/camera_left/camera_info',
        '-r', f'right/image_rect:={namespace}/camera_right/image_rect',
        '-r', f'right/camera_info:={namespace}/camera_right/camera_info',
        '-r', f'image:={namespace}/camera_left/image_rect',
        '-r', f'camera_info:={namespace}/camera_left/camera_info',
    ]


def node_command(params: dict[str, Any], executable: list[str] | None = None,
                 params_file: Path | None = PARAMS_YAML) -> list[str]:
    """Command line of place_node (default: ``python -m i2p_rec_ros.place_node``) with parameters and remaps."""
    cmd = list(executable or [sys.executable, '-m', 'i2p_rec_ros.place_node'])
    cmd.append('--ros-args')
    if params_file is not None:
        cmd += ['--params-file', str(params_file)]
    for key, value in params.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        cmd += ['-p', f'{key}:={text}']
    return [*cmd, *remaps()]


class NodeProcess:
    """A node in a subprocess; stderr (where rcutils logs) and stdout go to files in ``log_dir``."""

    def __init__(self, cmd: list[str], env: dict[str, str], log_dir: Path, name: str = 'place_node',
                 cwd: Path = REPO) -> None:
        log_dir.mkdir(parents=True, exist_ok=True)
        self.err_path = log_dir / f'{name}.stderr'
        self.out_path = log_dir / f'{name}.stdout'
        self._err = open(self.err_path, 'wb')  # closed in stop()
        self._out = open(self.out_path, 'wb')
        self.proc = subprocess.Popen(cmd, env=env, cwd=cwd, stdout=self._out, stderr=self._err,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        self.returncode: int | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        """What the node logged so far (stderr)."""
        return self.err_path.read_text(errors='replace')

    def wait_log(self, pattern: str, timeout: float) -> re.Match | None:
        """Wait until ``pattern`` (regex) appears in the log, or the process ends, or ``timeout``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(pattern, self.log())
            if m:
                return m
            if self.proc.poll() is not None:
                return re.search(pattern, self.log())
            time.sleep(0.05)
        return None

    def wait_exit(self, timeout: float) -> int | None:
        try:
            self.returncode = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
        return self.returncode

    def rss_mb(self) -> float:
        """Resident memory of the node process (MB), from /proc."""
        text = Path(f'/proc/{self.pid}/status').read_text()
        return int(re.search(r'VmRSS:\s+(\d+) kB', text).group(1)) / 1024

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT (clean shutdown), then SIGKILL if it hangs; gives the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.returncode = self.proc.returncode
        self._err.close()
        self._out.close()
        return self.returncode


def shm_files() -> set[str]:
    """Names of Fast DDS shared-memory files now in /dev/shm."""
    try:
        return {p.name for p in SHM.iterdir() if 'fastrtps' in p.name}
    except OSError:
        return set()


def clean_shm(before: set[str]) -> None:
    """After our processes ended: if Fast DDS files appeared since ``before``, let Fast DDS remove
    the unused ones (``fastdds shm clean`` leaves segments of live processes alone)."""
    if shm_files() - before:
        tool = Path(sys.executable).with_name('fastdds')
        if tool.exists():
            subprocess.run([str(tool), 'shm', 'clean'], capture_output=True, timeout=30, check=False)


class Session:
    """A node subprocess plus a test client on one domain; :meth:`close` ends both and cleans the shared memory.

    ``profile``: start the node with the shipped Fast DDS profile (False: Fast DDS's defaults, as on a robot
    nobody configured)."""

    def __init__(self, domain: int, params: dict, log_dir: Path, params_file: Path | None = PARAMS_YAML,
                 profile: bool = True) -> None:
        self.before = shm_files()
        env = dds_env(domain)
        if not profile:
            env.pop('FASTRTPS_DEFAULT_PROFILES_FILE')
        self.node = NodeProcess(node_command(params, params_file=params_file), env, log_dir)
        self.client = RosClient(domain)
        self.code: int | None = None

    def close(self) -> int:
        if self.code is None:
            try:
                self.code = self.node.stop()
            finally:
                self.client.close()
                clean_shm(self.before)
        return self.code


@dataclass
class Received:
    """One message a :class:`RosClient` subscription got: wall-clock receive time and the message."""

    t: float
    msg: Any


class RosClient:
    """A test-side rclpy node on an explicit domain, spun on a background thread."""

    def __init__(self, domain_id: int, name: str = 'test_client') -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        # The test side needs the large-message profile as much as the node (images are 1.4 MB).
        os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(PROFILE)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = Context()
        # No signal handlers: pytest keeps its own Ctrl-C handling.
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=f'{name}-spin', daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # the context went down while spinning
                if self._stop.is_set() or not self.context.ok():
                    return
                raise

    def subscribe(self, msg_type: type, topic: str, qos: Any = 10) -> list[Received]:
        """A subscription whose messages are appended (with receive time) to the returned list."""
        box: list[Received] = []

        def cb(msg: Any) -> None:
            with self._lock:
                box.append(Received(time.time(), msg))

        self.node.create_subscription(msg_type, topic, cb, qos)
        return box

    def publisher(self, msg_type: type, topic: str, qos: Any = 10) -> Any:
        return self.node.create_publisher(msg_type, topic, qos)

    def wait_for(self, predicate, timeout: float, period: float = 0.02) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(period)
        return bool(predicate())

    def wait_matched(self, publishers: list[Any], timeout: float = 20.0, settle: float = 1.0) -> bool:
        """Wait until every publisher sees a subscriber, then ``settle`` s (the first reliable messages
        after a match can still be lost, see ROS2_ON_PIP.md)."""
        ok = self.wait_for(lambda: all(p.get_subscription_count() > 0 for p in publishers), timeout)
        if ok:
            time.sleep(settle)
        return ok

    def close(self) -> None:
        import rclpy

        self._stop.set()
        self._thread.join(5)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@dataclass(frozen=True)
class BagFrame:
    """One stereo frame of a bag: the left image's stamp and the raw CDR of the four messages."""

    stamp_ns: int
    raw: dict[str, bytes]  # keys of STEREO_TOPICS


def bag_frames(bag: Path, limit: int | None = None) -> list[BagFrame]:
    """The bag's stereo frames in time order (raw CDR, header stamps), the first ``limit`` ones."""
    from msg_tools import RosbagsTypes, stamp_to_ns
    from msg_tools.bag import open_reader, read_messages

    types = RosbagsTypes()
    by_topic = {v: k for k, v in STEREO_TOPICS.items()}
    frames: dict[int, dict[str, bytes]] = {}
    reader = open_reader(bag)
    try:
        for topic, msgtype, _, raw in read_messages(reader, set(STEREO_TOPICS.values())):
            stamp = stamp_to_ns(types.deserialize(raw, msgtype).header.stamp)
            frames.setdefault(stamp, {})[by_topic[topic]] = bytes(raw)
    finally:
        reader.close()
    out = [BagFrame(s, parts) for s, parts in sorted(frames.items()) if len(parts) == len(STEREO_TOPICS)]
    return out[:limit] if limit is not None else out


def stereo_publishers(client: RosClient, qos: Any = 10) -> dict[str, Any]:
    """Publishers of the four kitti2bag input topics on ``client``."""
    from sensor_msgs.msg import CameraInfo, Image

    return {key: client.publisher(CameraInfo if key.endswith('info') else Image, topic, qos)
            for key, topic in STEREO_TOPICS.items()}


def publish_frame(pubs: dict[str, Any], frame: BagFrame,
                  keys: tuple[str, ...] = ('left_info', 'right_info', 'left', 'right')) -> None:
    """The frame's CameraInfos first, then the images (``keys``: which of the four, in order)."""
    for key in keys:
        pubs[key].publish(frame.raw[key])


def decoded_frames(frames: list[BagFrame]) -> list[dict[str, Any]]:
    """The frames' raw CDR as rclpy messages (CameraInfo / Image), so they can be re-stamped before sending."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo, Image

    return [{k: deserialize_message(raw, CameraInfo if k.endswith('info') else Image) for k, raw in f.raw.items()}
            for f in frames]


def publish_restamped(pubs: dict[str, Any], msgs: dict[str, Any],
                      keys: tuple[str, ...] = ('left_info', 'right_info', 'left', 'right')) -> int:
    """Stamp the decoded frame ``msgs`` with the wall clock now, publish ``keys`` in order; returns that stamp (ns)."""
    from builtin_interfaces.msg import Time

    now = time.time_ns()
    stamp = Time(sec=now // 10**9, nanosec=now % 10**9)
    for key in keys:
        msgs[key].header.stamp = stamp
        pubs[key].publish(msgs[key])
    return now


def stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def diagnostic_values(received: list[Received], name_contains: str = 'place_node') -> dict[str, str]:
    """Key/values of the newest place_node status in the collected /diagnostics messages ({} if none)."""
    for r in reversed(list(received)):
        for status in r.msg.status:
            if name_contains in status.name:
                return {kv.key: kv.value for kv in status.values}
    return {}


def run_cli(args: list[str], timeout: float = 300.0) -> subprocess.CompletedProcess:
    """``i2p-rec ARGS`` with the venv's python; fails the caller with its stderr when it fails."""
    proc = subprocess.run([sys.executable, '-m', 'i2p_rec_core.jobs.cli', *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout, check=False)
    if proc.returncode != 0:
        msg = f'i2p-rec {" ".join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr[-3000:]}'
        raise AssertionError(msg)
    return proc


def start_bag_publisher(bag: Path, domain_id: int, *, reliability: str = 'reliable', rate_hz: float = 5.0,
                        frames: int = 10, profile: bool = False, stamp_offset_s: float = 0.0) -> subprocess.Popen:
    """Start test/publish_bag.py: a bag's stereo frames from a process of its own, with default QoS of the given
    reliability and, unless ``profile``, no Fast DDS profile (a camera driver the node did not configure)."""
    env = dds_env(domain_id)
    if not profile:
        env.pop('FASTRTPS_DEFAULT_PROFILES_FILE')
    cmd = [sys.executable, str(REPO / 'test' / 'publish_bag.py'), '--bag', str(bag), '--domain', str(domain_id),
           '--reliability', reliability, '--rate', str(rate_hz), '--frames', str(frames),
           '--stamp-offset', str(stamp_offset_s)]
    return subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def publish_bag_process(bag: Path, domain_id: int, *, timeout: float = 120.0, **kw) -> dict:
    """:func:`start_bag_publisher` (same keywords), to its end; its report: ``{'matched': bool, 'sent': [stamp_ns,
    ...]}``."""
    import json

    proc = start_bag_publisher(bag, domain_id, **kw)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    if proc.returncode != 0:
        msg = f'publish_bag.py failed ({proc.returncode}):\n{err[-3000:]}'
        raise AssertionError(msg)
    lines = [ln for ln in out.splitlines() if ln.startswith('{')]  # Fast DDS may print to stdout too
    return json.loads(lines[-1])
