"""`ros2 run i2p_rec_ros place_node`, proven the way ros2 run resolves it (the ros2 CLI is not on PyPI).

The package's sources are copied to a fresh workspace, built with ``colcon build`` (colcon from
PyPI, in the venv), and the node is started from ``install/i2p_rec_ros/lib/i2p_rec_ros/place_node``
(the path ``ros2 run`` computes from ``get_package_prefix``) after sourcing ``install/setup.sh``,
with the installed YAML. It must come up, answer a frame from the KITTI sample's bag on
``candidates``, publish ``/diagnostics``, and shut down cleanly on SIGINT. DDS: loopback, domain 82.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from node_harness import (
    REPO,
    NodeProcess,
    RosClient,
    bag_frames,
    clean_shm,
    dds_env,
    diagnostic_values,
    node_command,
    publish_frame,
    run_cli,
    shm_files,
    stamp_ns,
    stereo_publishers,
)

DOMAIN = 82
PACKAGE = 'i2p_rec_ros'
#: what the package consists of (everything setup.py reads)
SOURCES = ['setup.py', 'setup.cfg', 'package.xml', 'resource', 'config', 'launch',
           'i2p_rec_ros', 'i2p_rec_core', 'msg_tools']
COLCON = Path(sys.executable).with_name('colcon')

pytestmark = pytest.mark.skipif(not COLCON.exists(), reason=f'colcon is not installed in the venv ({COLCON})')


def ros2_run_path(prefix_path: Path, package: str, executable: str) -> Path:
    """The executable `ros2 run PACKAGE EXECUTABLE` starts: get_package_prefix(package)/lib/package/executable."""
    from ament_index_python.packages import get_package_prefix

    old = os.environ.get('AMENT_PREFIX_PATH')
    os.environ['AMENT_PREFIX_PATH'] = str(prefix_path)
    try:
        return Path(get_package_prefix(package)) / 'lib' / package / executable
    finally:
        if old is None:
            del os.environ['AMENT_PREFIX_PATH']
        else:
            os.environ['AMENT_PREFIX_PATH'] = old


@pytest.fixture(scope='module')
def workspace(tmp_path_factory) -> Path:
    """A colcon workspace holding a copy of the package, built."""
    ws = tmp_path_factory.mktemp('colcon_ws')
    src = ws / 'src' / PACKAGE
    src.mkdir(parents=True)
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc', '*.egg-info')
    for name in SOURCES:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, src / name, ignore=ignore)
        else:
            shutil.copy2(path, src / name)
    env = {k: v for k, v in os.environ.items() if k not in ('PYTHONPATH', 'AMENT_PREFIX_PATH')}
    proc = subprocess.run([str(COLCON), 'build', '--event-handlers', 'console_direct-'], cwd=ws, env=env,
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, f'colcon build failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}'
    return ws


@pytest.fixture(scope='module')
def kitti_inputs(tmp_path_factory, kitti_dir) -> tuple[Path, Path]:
    """(map of the whole KITTI sample, bag of its first two frames), from the project's CLI."""
    root = tmp_path_factory.mktemp('colcon_data')
    run_cli(['build-map', '--kitti-root', kitti_dir, '--sequence', '04', '--descriptor', 'training-free',
             '--out', root / 'map'])
    run_cli(['kitti2bag', '--kitti-root', kitti_dir, '--sequence', '04', '--frames', '0:2', '--out', root / 'bag'])
    return root / 'map', root / 'bag'


def test_install_layout_is_what_ros2_run_and_ament_expect(workspace):
    prefix = workspace / 'install' / PACKAGE
    share = prefix / 'share' / PACKAGE
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE).is_file()
    assert (share / 'package.xml').is_file()
    assert (share / 'config' / 'place_node.yaml').is_file()
    assert (share / 'config' / 'fastdds_large_messages.xml').is_file()
    assert (share / 'launch' / 'place_node.launch.py').is_file()
    exe = ros2_run_path(prefix, PACKAGE, 'place_node')
    assert exe == prefix / 'lib' / PACKAGE / 'place_node'
    assert exe.is_file() and os.access(exe, os.X_OK)


def _sourced(workspace: Path, cmd: list[str]) -> list[str]:
    """``cmd`` run after ``. install/setup.sh`` (what a user does before ``ros2 run``)."""
    setup = workspace / 'install' / 'setup.sh'
    return ['sh', '-c', f'. {shlex.quote(str(setup))} && exec {shlex.join(cmd)}']


def test_installed_node_comes_up_and_publishes(workspace, kitti_inputs, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray
    from sensor_msgs.msg import Image

    map_dir, bag = kitti_inputs
    prefix = workspace / 'install' / PACKAGE
    exe = ros2_run_path(prefix, PACKAGE, 'place_node')
    yaml = prefix / 'share' / PACKAGE / 'config' / 'place_node.yaml'
    env = dds_env(DOMAIN)
    env.pop('PYTHONPATH', None)

    # The sourced environment imports the installed copy, not the source tree.
    probe = subprocess.run(
        _sourced(workspace, [sys.executable, '-c', 'import i2p_rec_ros.place_node as m; print(m.__file__)']),
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60, check=False)
    assert probe.returncode == 0, probe.stderr
    assert Path(probe.stdout.strip().splitlines()[-1]).is_relative_to(prefix)

    frames = bag_frames(bag)
    assert len(frames) == 2
    before = shm_files()
    params = {'map_dir': map_dir, 'diagnostics_period': 0.5, 'publish_bev': True}
    node = NodeProcess(_sourced(workspace, node_command(params, executable=[str(exe)], params_file=yaml)),
                       env, tmp_path, cwd=tmp_path)
    client = RosClient(DOMAIN)
    try:
        cands = client.subscribe(PoseArray, '/candidates')
        diags = client.subscribe(DiagnosticArray, '/diagnostics')
        bevs = client.subscribe(Image, '/bev')
        pubs = stereo_publishers(client)
        assert node.wait_log(r'\bready\b', 60), f'node did not come up:\n{node.log()}'
        assert client.wait_matched(list(pubs.values())), 'the node never subscribed to the camera topics'
        # Calibration first: across topics DDS keeps no order, so a frame's own CameraInfo may come late.
        for key in ('left_info', 'right_info'):
            pubs[key].publish(frames[0].raw[key])
        time.sleep(0.3)
        t0 = time.monotonic()
        publish_frame(pubs, frames[0])
        assert client.wait_for(lambda: cands, 30), f'no candidates:\n{node.log()}'
        latency = time.monotonic() - t0
        assert stamp_ns(cands[0].msg) == frames[0].stamp_ns
        assert cands[0].msg.header.frame_id == 'map' and len(cands[0].msg.poses) == 10
        assert client.wait_for(lambda: diagnostic_values(diags).get('frames answered') == '1', 10)
        assert client.wait_for(lambda: bevs, 5)
        bev = bevs[0].msg
        assert (bev.width, bev.height, bev.encoding) == (125, 125, 'mono8') and stamp_ns(bev) == frames[0].stamp_ns
        assert bev.header.frame_id == 'camera_left_optical_frame' and max(bev.data) == 255
    finally:
        code = node.stop()
        client.close()
        clean_shm(before)
    assert code == 0, f'unclean shutdown ({code}):\n{node.log()}'
    assert 'Traceback' not in node.log()
    print(f'installed place_node answered its first frame in {latency * 1e3:.0f} ms')


def test_pip_console_script_starts_the_node(tmp_path):
    """Users without colcon: the venv's `place_node` console script is the same node (a bad map -> one line)."""
    script = Path(sys.executable).with_name('place_node')
    if not script.exists():
        pytest.skip(f'no console script at {script} (pip install -e . creates it)')
    proc = subprocess.run([str(script), '--ros-args', '-p', f'map_dir:={tmp_path / "none"}'], env=dds_env(DOMAIN),
                          cwd=tmp_path, capture_output=True, text=True, timeout=60, check=False)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert 'cannot start' in lines[0] and str(tmp_path / 'none') in lines[0]
