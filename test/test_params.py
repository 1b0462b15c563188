"""place_node's parameters are declared once (i2p_rec_ros/params.py); the YAML and the docs table are generated.

No ROS here: the declarations are pure Python, and so is everything generated from them.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import yaml

from i2p_rec_ros.params import PARAMETERS, NodeParams, declaration_errors, parameters_table, parameters_yaml, usage

REPO = Path(__file__).resolve().parent.parent


def test_declarations_are_consistent():
    assert declaration_errors() == []
    assert [f.name for f in fields(NodeParams)] == list(PARAMETERS)


def test_yaml_file_is_the_generated_one():
    text = (REPO / 'config' / 'place_node.yaml').read_text()
    assert text == parameters_yaml(), 'regenerate: python -m i2p_rec_ros.params --yaml > config/place_node.yaml'
    params = yaml.safe_load(text)['/**']['ros__parameters']
    assert params == {name: p.default for name, p in PARAMETERS.items()}
    assert all(type(params[name]) is type(p.default) for name, p in PARAMETERS.items())


def test_docs_table_is_the_generated_one():
    docs = (REPO / 'docs' / 'place_node.md').read_text()
    section = docs[docs.index('## Parameters'):]
    rows = [ln for ln in section.splitlines() if ln.startswith('|')]
    table = rows[:len(PARAMETERS) + 2]
    assert '\n'.join(table) + '\n' == parameters_table(), 'regenerate: python -m i2p_rec_ros.params --markdown'
    for name in PARAMETERS:
        assert sum(f'| `{name}` |' in r for r in table) == 1, name


def test_help_text_and_generator_command():
    text = usage()
    for name, p in PARAMETERS.items():
        assert f'  {name} ({p.default!r}): {p.description}' in text
    out = subprocess.run([sys.executable, '-m', 'i2p_rec_ros.params', '--yaml'], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout == parameters_yaml()
    out = subprocess.run([sys.executable, '-m', 'i2p_rec_ros.params'], capture_output=True, text=True, timeout=60,
                         check=False)
    assert out.returncode == 2 and 'one of the arguments --yaml --markdown is required' in out.stderr


def test_a_ros_install_keeps_its_own_rclpy():
    """rclpy and the ROS messages from PyPI are an extra (the Makefile's venv installs it): a package built on a
    machine with ROS (colcon, apt) must not pull a second rclpy through install_requires."""
    from importlib.metadata import requires

    reqs = requires('i2p_rec_ros') or []
    plain = [r for r in reqs if 'extra ==' not in r]
    assert not [r for r in plain if r.startswith('ros-')], plain
    ros_pip = [r for r in reqs if 'extra == "ros-pip"' in r]
    assert any(r.startswith('ros-jazzy-rclpy') for r in ros_pip), reqs
    package = (REPO / 'package.xml').read_text()
    for dep in ('rclpy', 'std_srvs', 'sensor_msgs', 'geometry_msgs', 'diagnostic_msgs', 'tf2_msgs', 'python3-numpy'):
        assert f'<exec_depend>{dep}</exec_depend>' in package, dep
