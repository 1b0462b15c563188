"""`make demo`'s job end to end: KITTI (or a generated town) -> rosbag2 -> map -> replay -> summary + figure."""

from __future__ import annotations

import json

import numpy as np

from i2p_rec_core.jobs.demo import _confidence_summary, main, run_demo


def _check_outputs(s: dict, out) -> None:
    for path in s['outputs'].values():
        assert (out / path.split('/')[-1]).exists(), path
    assert (out / 'demo.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert json.loads((out / 'demo.json').read_text())['recall@1'] == s['recall@1']
    assert s['skipped'] == {} and s['frames_localized'] == s['frames']


def test_demo_on_a_generated_town(tmp_path):
    # The fallback of a machine without the KITTI sample (`make demo` picks it when the sample is absent).
    s = run_demo(tmp_path, None, True, 30, False)
    assert s['source'].startswith('synthetic town') and s['map_scans'] == 30 and s['descriptor'] == 'ensemble'
    assert s['recall@1'] >= 0.9 and s['recall@1'] > s['random_recall@1']
    assert 0.0 <= s['confidence']['right_median'] <= 1.0
    _check_outputs(s, tmp_path)


def test_demo_on_kitti_prints_the_summary(kitti_dir, tmp_path, capsys):
    # What `make demo` runs on this checkout: the shared KITTI sample, the default describer.
    assert main(['--kitti-root', str(kitti_dir), '--out', str(tmp_path), '--no-progress']) == 0
    printed = capsys.readouterr().out
    s = json.loads((tmp_path / 'demo.json').read_text())
    assert s['map_scans'] == 51 and s['recall@1'] == 1.0 and s['exact@1'] >= 0.9  # measured 1.000 / 0.980
    for line in ('recall@1   1.000', f'exact@1    {s["exact@1"]:.3f}', 'confidence', 'per frame'):
        assert line in printed, line
    _check_outputs(s, tmp_path)


def test_confidence_summary():
    out = _confidence_summary([0.5, None, 0.1, 0.3], np.array([True, True, False, True]))
    assert out == {'right_median': 0.4, 'wrong_median': 0.1}  # the unknown confidence is left out
    assert _confidence_summary([0.2], np.array([True]))['wrong_median'] is None
