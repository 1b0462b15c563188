"""The layers: import-linter's contracts (setup.cfg) hold on the tree, and an upward import breaks them.

``make test`` runs ``lint-imports`` on the tree itself; these tests also prove the contracts bite, by
adding one forbidden import to a copy of the packages and checking the contract it breaks.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
LINT = Path(sys.executable).parent / 'lint-imports'
PACKAGES = ('i2p_rec_core', 'msg_tools', 'i2p_rec_ros')


def _lint(root: Path) -> subprocess.CompletedProcess:
    # The copy under PYTHONPATH shadows the editable install, so the linter reads the copy's imports.
    env = {**os.environ, 'PYTHONPATH': str(root)}
    return subprocess.run([str(LINT), '--no-logo', '--no-cache'], cwd=root, env=env, capture_output=True, text=True,
                          timeout=120, check=False)


@pytest.fixture(scope='module')
def tree(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp('layers')
    for pkg in PACKAGES:
        shutil.copytree(REPO / pkg, root / pkg, ignore=shutil.ignore_patterns('__pycache__', '*.pt'))
    shutil.copy(REPO / 'setup.cfg', root / 'setup.cfg')
    return root


def test_the_tree_keeps_every_contract(tree):
    out = _lint(tree)
    assert out.returncode == 0, out.stdout + out.stderr
    assert 'Contracts: 6 kept, 0 broken.' in out.stdout


@pytest.mark.parametrize(('module', 'line', 'broken'), [
    # the runtime may not reach up into the offline jobs (or the CLI)
    ('i2p_rec_core/cloud.py', 'from .jobs import cli', 'i2p_rec_core.cloud is not allowed to import i2p_rec_core.jobs'),
    # nor into the message tools
    ('i2p_rec_core/localizer.py', 'import msg_tools.topics', 'i2p_rec_core is not allowed to import msg_tools'),
    # a lower runtime layer may not import a higher one
    ('i2p_rec_core/bev.py', 'from . import localizer',
     'i2p_rec_core.bev is not allowed to import i2p_rec_core.localizer'),
    # msg_tools may not import the node package
    ('msg_tools/frame.py', 'import i2p_rec_ros.worker', 'msg_tools is not allowed to import i2p_rec_ros'),
    # the node may not import the offline jobs
    ('i2p_rec_ros/place_node.py', 'from i2p_rec_core.jobs import evaluate',
     'i2p_rec_ros is not allowed to import i2p_rec_core.jobs'),
    # rclpy belongs to the node package
    ('msg_tools/header.py', 'import rclpy', 'msg_tools is not allowed to import rclpy'),
])
def test_an_upward_import_breaks_a_contract(tree, module, line, broken):
    file = tree / module
    original = file.read_text()
    try:
        file.write_text(original + f'\n{line}  # noqa\n')
        out = _lint(tree)
    finally:
        file.write_text(original)
    assert out.returncode != 0
    assert broken in out.stdout, out.stdout


def test_a_new_runtime_module_must_be_placed_in_a_layer(tree):
    new = tree / 'i2p_rec_core' / 'unplaced.py'
    new.write_text('"""A module nobody put into a layer."""\n')
    try:
        out = _lint(tree)
    finally:
        new.unlink()
    assert out.returncode != 0 and 'unplaced' in out.stdout, out.stdout
