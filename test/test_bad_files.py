"""Bad files and outputs end a command with one clear line and exit code 2, never a traceback; user files are
never deleted; a run after a killed one leaves no partial directory. Through the real command line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from i2p_rec_core.jobs.cli import main
from i2p_rec_core.map import MapDatabase

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope='module')
def kitti_map(tmp_path_factory, kitti_dir) -> Path:
    out = tmp_path_factory.mktemp('bad_files') / 'map'
    assert main(['build-map', '--kitti-root', str(kitti_dir), '--frames', '0:20', '--descriptor', 'training-free',
                 '--out', str(out)]) == 0
    return out


def _one_line(capsys, code: int, *expect: str) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and 'Traceback' not in err, err
    for e in expect:
        assert e in lines[0], (e, lines[0])
    return lines[0]


@pytest.mark.parametrize(('field', 'value', 'expect'), [
    ('count', 'abc', "schema field 'count' must be an integer >= 1, got 'abc'"),
    ('count', None, "schema field 'count' must be an integer >= 1, got None"),
    ('count', [1, 2], "schema field 'count' must be an integer >= 1"),
    ('descriptor', 'netvlad', "schema field 'descriptor' must be an object"),
    ('files', 7, "schema field 'files' must be an object"),
    ('bev', {'cell': 'x'}, 'bad BEV config'),
])
def test_a_map_schema_of_wrong_types_is_one_line(kitti_map, kitti_dir, tmp_path, capsys, field, value, expect):
    bad = tmp_path / 'map'
    shutil.copytree(kitti_map, bad)
    schema = json.loads((bad / 'schema.json').read_text())
    schema[field] = value
    (bad / 'schema.json').write_text(json.dumps(schema))
    for command in (['localize', '--map', str(bad), '--kitti-root', str(kitti_dir), '--frame', '3'],
                    ['evaluate', '--map', str(bad), '--kitti-root', str(kitti_dir), '--frames', '0:2']):
        _one_line(capsys, main(command), expect)


def test_bad_model_and_calibration_files_are_one_line(kitti_map, kitti_dir, tmp_path, capsys):
    empty = tmp_path / 'empty.pt'
    empty.write_bytes(b'')
    _one_line(capsys, main(['localize', '--map', str(kitti_map), '--kitti-root', str(kitti_dir), '--frame', '3',
                            '--model', str(empty)]), 'empty.pt: not a readable descriptor checkpoint')
    _one_line(capsys, main(['build-map', '--kitti-root', str(kitti_dir), '--frames', '0:3', '--model', str(empty),
                            '--out', str(tmp_path / 'm')]), 'empty.pt')
    seq = kitti_dir / 'sequences' / '04'
    calib = tmp_path / 'calib.txt'
    calib.write_bytes(bytes(range(256)) * 4)
    _one_line(capsys, main(['localize', '--map', str(kitti_map), '--left', str(seq / 'image_2' / '000000.png'),
                            '--right', str(seq / 'image_3' / '000000.png'), '--calib', str(calib)]),
              'calib.txt: not a text calibration file')


def test_an_output_that_cannot_be_written_is_one_line_naming_it(kitti_map, kitti_dir, tmp_path, capsys):
    blocker = tmp_path / 'a_file'
    blocker.write_text('not a directory')
    out = blocker / 'report.json'
    _one_line(capsys, main(['localize', '--map', str(kitti_map), '--kitti-root', str(kitti_dir), '--frame', '3',
                            '--json', str(out)]), str(blocker))
    assert blocker.read_text() == 'not a directory'


def test_overwrite_replaces_only_a_map(kitti_dir, tmp_path, capsys):
    user = tmp_path / 'my_data'
    user.mkdir()
    (user / 'notes.txt').write_text('precious')
    code = main(['build-map', '--kitti-root', str(kitti_dir), '--frames', '0:3', '--descriptor', 'training-free',
                 '--out', str(user), '--overwrite'])
    _one_line(capsys, code, 'is not a map', str(user))
    assert (user / 'notes.txt').read_text() == 'precious' and sorted(p.name for p in user.iterdir()) == ['notes.txt']
    # a map is replaced
    m = tmp_path / 'map'
    assert main(['build-map', '--kitti-root', str(kitti_dir), '--frames', '0:3', '--descriptor', 'training-free',
                 '--out', str(m)]) == 0
    assert main(['build-map', '--kitti-root', str(kitti_dir), '--frames', '0:5', '--descriptor', 'training-free',
                 '--out', str(m), '--overwrite']) == 0
    assert len(MapDatabase.load(m)) == 10  # 5 scans, 2 views each (the default)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith('.')]  # no partial or old directory left


def test_empty_and_invalid_scans_are_skipped_and_counted(kitti_dir, tmp_path, capsys):
    root = tmp_path / 'kitti'
    src = kitti_dir / 'sequences' / '04'
    dst = root / 'sequences' / '04'
    dst.mkdir(parents=True)
    for name in ('calib.txt', 'times.txt'):
        shutil.copy(src / name, dst / name)
    for sub in ('image_2', 'image_3', 'velodyne'):
        shutil.copytree(src / sub, dst / sub)
    (root / 'poses').mkdir()
    shutil.copy(kitti_dir / 'poses' / '04.txt', root / 'poses' / '04.txt')
    (dst / 'velodyne' / '000002.bin').write_bytes(b'')  # an empty scan
    far = np.full((100, 4), 500.0, np.float32)  # points, but none in the window
    (dst / 'velodyne' / '000004.bin').write_bytes(far.tobytes())
    capsys.readouterr()
    assert main(['build-map', '--kitti-root', str(root), '--frames', '0:6', '--descriptor', 'training-free',
                 '--out', str(tmp_path / 'map')]) == 0
    err = capsys.readouterr().err
    assert 'warning: 4 scan view(s) left out: empty BEV' in err  # 2 scans x 2 views
    db = MapDatabase.load(tmp_path / 'map')  # the map loads
    assert list(db.frame_ids) == [0, 0, 1, 1, 3, 3, 5, 5] and db.schema['scans_skipped'] == {'empty BEV': 4}


def test_a_run_after_a_killed_one_leaves_no_partial_directory(kitti_dir, tmp_path):
    out = tmp_path / 'bag'
    # What killed runs left: a partial bag of a process that is gone, and one of a process still running.
    dead = subprocess.run([sys.executable, '-c', 'import os; print(os.getpid())'], capture_output=True, text=True,
                          check=True).stdout.strip()
    stale = tmp_path / f'.bag.partial-{dead}-abc123'
    (stale / 'bag').mkdir(parents=True)
    (stale / 'bag' / 'bag_0.mcap').write_bytes(b'\0' * 1000)
    live = tmp_path / f'.bag.partial-{os.getpid()}-def456'
    live.mkdir()
    mine = tmp_path / '.bag.my-own-notes'
    mine.mkdir()
    assert main(['kitti2bag', '--kitti-root', str(kitti_dir), '--frames', '0:2', '--out', str(out),
                 '--no-progress']) == 0
    assert out.is_dir() and not stale.exists()
    assert live.is_dir() and mine.is_dir()  # another live run's, and a user's: untouched


def test_kitti2bag_runs_on_its_own():
    out = subprocess.run([sys.executable, '-m', 'msg_tools.kitti2bag', '--help'], capture_output=True, text=True,
                         timeout=60, check=False, cwd=REPO)
    assert out.returncode == 0 and '--kitti-root' in out.stdout and 'rosbag2' in out.stdout
    bad = subprocess.run([sys.executable, '-m', 'msg_tools.kitti2bag', '--kitti-root', '/nonexistent', '--out',
                          '/nonexistent/bag'], capture_output=True, text=True, timeout=60, check=False, cwd=REPO)
    lines = [ln for ln in bad.stderr.splitlines() if ln.strip()]
    assert bad.returncode == 2 and len(lines) == 1 and lines[0].startswith('kitti2bag: error:'), bad.stderr
