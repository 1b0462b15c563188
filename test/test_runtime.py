"""The query describer run by onnxruntime: the torch network's answers, its identity, its members side by side;
and the query's threads (torch and BLAS held to the Localizer's)."""

from __future__ import annotations

import logging
import threading

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from i2p_rec_core.errors import ConfigError, ModelError
from i2p_rec_core.localizer import Localizer, Query
from i2p_rec_core.mapping import kitti_map_scans
from i2p_rec_core.model import runtime
from i2p_rec_core.model.checkpoint import load_describer
from i2p_rec_core.model.ensemble import EnsembleDescriber, describer_windows
from i2p_rec_core.model.runtime import OnnxNet, for_queries, runtime_text
from i2p_rec_core.model.training_free import TrainingFreeDescriptor

pytestmark = pytest.mark.usefixtures('one_torch_thread')


@pytest.fixture(scope='module')
def default():
    return load_describer()


@pytest.fixture(scope='module')
def real_bevs(kitti_seq, default):
    """float32 [6, 2, rows, cols]: six KITTI scans' BEVs in each of the default ensemble's two windows."""
    scans = kitti_map_scans(kitti_seq, range(0, len(kitti_seq), 9), describer_windows(default))
    return np.stack([s.bev for s in scans]).astype(np.float32)


def test_onnxruntime_gives_the_torch_networks_answers(default, real_bevs):
    """Each member, exported: the same descriptors (to float noise) and int8 local features (to one step, where a
    product of ~1e-6 noise crosses a rounding boundary), the same identity, so maps built with torch fit."""
    fast = for_queries(default, 'onnxruntime', parallel=False)
    assert isinstance(fast, EnsembleDescriber) and all(isinstance(m, OnnxNet) for m in fast.members)
    assert fast.identity() == default.identity()
    d0, l0 = default.describe_local(real_bevs)
    d1, l1 = fast.describe_local(real_bevs)
    assert d1.shape == d0.shape == (6, default.dim) and d1.dtype == np.float32
    assert np.abs(d1 - d0).max() < 1e-5
    assert l1.dtype == np.int8 and l1.shape == l0.shape
    assert np.abs(l1.astype(int) - l0).max() <= 1 and np.mean(l1 != l0) < 1e-3
    member = fast.members[1]
    assert np.abs(member.describe(real_bevs[:, 1]) - default.members[1].describe(real_bevs[:, 1])).max() < 1e-5


def test_members_side_by_side_give_the_same_descriptors(default, real_bevs):
    serial = for_queries(default, 'onnxruntime', parallel=False)
    side = for_queries(default, 'onnxruntime', parallel=True)
    assert side._pool is not None and serial._pool is None
    ran_on = []  # the second member must run on the pool's thread, not this one
    second = side.members[1].describe
    side.members[1].describe = lambda b: ran_on.append(threading.current_thread().name) or second(b)
    side.describe(real_bevs[:1])
    assert len(ran_on) == 1 and ran_on[0].startswith('describe') and ran_on[0] != threading.current_thread().name
    del side.members[1].describe
    assert runtime_text(side) == 'onnxruntime, 2 members side by side' and runtime_text(serial) == 'onnxruntime'
    assert runtime_text(default) == 'torch' and runtime_text(TrainingFreeDescriptor()) == 'numpy'
    np.testing.assert_array_equal(side.describe(real_bevs), serial.describe(real_bevs))
    for a, b in zip(side.describe_local(real_bevs[:1]), serial.describe_local(real_bevs[:1])):
        np.testing.assert_array_equal(a, b)


def test_runtime_choices_and_refusals(default, monkeypatch):
    assert for_queries(default, 'torch') is default
    tf = TrainingFreeDescriptor()
    assert for_queries(tf, 'onnxruntime') is tf  # no network: nothing to export
    with pytest.raises(ConfigError, match="describer runtime must be one of \\['auto', 'onnxruntime', 'torch'\\]"):
        for_queries(default, 'tensorrt')
    monkeypatch.setattr(runtime, 'runtime_available', lambda: False)
    assert for_queries(default, 'auto') is default
    with pytest.raises(ConfigError, match='needs the onnxruntime and onnx packages'):
        for_queries(default, 'onnxruntime')


def test_an_export_that_disagrees_with_torch_is_refused(default, monkeypatch, caplog):
    """The probe check is what stands between a wrong export and wrong answers: with no tolerance at all the
    float noise trips it, and the message names the network. ``auto`` then runs the network in torch."""
    monkeypatch.setattr(runtime, 'TOLERANCE', 0.0)
    with pytest.raises(ModelError, match=f'describer {default.members[0].identity()["model_hash"][:12]}: '
                                         'onnxruntime differs from torch by'):
        OnnxNet(default.members[0])
    with pytest.raises(ModelError, match='onnxruntime differs from torch'):
        for_queries(default, 'onnxruntime')
    with caplog.at_level(logging.WARNING, logger='i2p_rec_core.model.runtime'):
        assert for_queries(default, 'auto') is default  # auto: the torch network answers, slower
    assert 'onnxruntime differs from torch' in caplog.text and 'its queries run in torch' in caplog.text


def test_exports_are_kept_between_processes_and_a_bad_file_is_replaced(default, real_bevs, tmp_path, monkeypatch,
                                                                      caplog):
    """The on-disk cache: a process that finds a network's export there loads it without exporting (here: an
    exporter that would fail); a truncated file, or another network's, fails to load or the probe check and is
    exported again and replaced, with a warning naming it; 'off' keeps nothing; an unwritable cache only costs
    the next process its export."""
    member, other = default.members
    monkeypatch.setenv('I2P_REC_CACHE_DIR', str(tmp_path / 'cache'))
    monkeypatch.setattr(runtime, '_EXPORTED', {})  # a new process
    assert runtime.export_cache_dir() == tmp_path / 'cache' / 'onnx'
    OnnxNet(member)
    files = sorted((tmp_path / 'cache' / 'onnx').glob('*.onnx'))
    assert len(files) == 1
    good = files[0].read_bytes()

    def no_export(net):
        raise AssertionError('exported although the cache had it')

    monkeypatch.setattr(runtime, '_EXPORTED', {})
    with monkeypatch.context() as m:
        m.setattr(runtime, '_export', no_export)
        cached = OnnxNet(member)
    want = member.describe(real_bevs[:, 0])
    assert np.abs(cached.describe(real_bevs[:, 0]) - want).max() < 1e-5
    # A half-written file, then another network's export under this one's name: exported again, replaced.
    OnnxNet(other)
    other_file = next(f for f in (tmp_path / 'cache' / 'onnx').glob('*.onnx') if f != files[0])
    for bad, why in ((good[:len(good) // 2], 'unusable'), (other_file.read_bytes(), 'differs from torch')):
        files[0].write_bytes(bad)
        monkeypatch.setattr(runtime, '_EXPORTED', {})
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger='i2p_rec_core.model.runtime'):
            again = OnnxNet(member)
        assert f'cached ONNX export {files[0]} is unusable' in caplog.text and why in caplog.text, caplog.text
        assert files[0].read_bytes() == good
        assert np.abs(again.describe(real_bevs[:, 0]) - want).max() < 1e-5
    # off: nothing written; a cache directory that cannot be made (a file in its way): answers all the same
    for value, where in (('off', tmp_path / 'off'), (str(tmp_path / 'a_file'), tmp_path / 'a_file')):
        monkeypatch.setenv('I2P_REC_CACHE_DIR', value)
        monkeypatch.setattr(runtime, '_EXPORTED', {})
        if value != 'off':
            where.write_text('not a directory')
        else:
            assert runtime.export_cache_dir() is None
        assert np.abs(OnnxNet(member).describe(real_bevs[:, 0]) - want).max() < 1e-5
        assert not (tmp_path / 'off').exists() and (value == 'off' or where.is_file())


@pytest.fixture(scope='module')
def default_map(kitti_dir, tmp_path_factory):
    """The sample's every 4th scan, mapped by build-map with the default describer (stored local features)."""
    from i2p_rec_core.jobs.cli import main

    out = tmp_path_factory.mktemp('runtime') / 'map'
    assert main(['build-map', '--kitti-root', str(kitti_dir), '--sequence', '04', '--frames', '::4',
                 '--out', str(out)]) == 0
    return out


def test_the_localizer_runs_onnxruntime_and_answers_as_torch(kitti_seq, default_map):
    """The Localizer's default runtime is onnxruntime, with BLAS held to its one thread; its answers on the
    sample's stereo pairs are torch's, re-ranking and BEV check included."""
    threadpool_limits(2, user_api='blas')  # as a process would start: the Localizer must hold BLAS to its one thread
    assert {i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'} == {2}
    fast = Localizer.from_paths(default_map, top_k=5)
    assert all(isinstance(m, OnnxNet) for m in fast.describer.members) and fast.reranks and fast.checks
    assert {i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'} == {1}
    slow = Localizer.from_paths(default_map, top_k=5, runtime='torch')
    assert not any(isinstance(m, OnnxNet) for m in slow.describer.members)
    cam = kitti_seq.calib.camera
    for f in kitti_seq.frames[2::12]:
        q = Query.stereo(*kitti_seq.read_pair(f), cam)
        a, b = fast.localize(q), slow.localize(q)
        assert [c.index for c in a.candidates] == [c.index for c in b.candidates]
        np.testing.assert_allclose([c.distance for c in a.candidates], [c.distance for c in b.candidates],
                                   atol=1e-5)


def test_the_commands_take_the_runtime(kitti_dir, default_map, tmp_path, capsys):
    """localize / evaluate / replay --describer-runtime: torch answers a frame as the default (onnxruntime) does;
    a runtime that does not exist is a usage error (exit 2)."""
    import json

    from i2p_rec_core.jobs.cli import main

    answers = {}
    for rt in ('auto', 'torch'):
        out = tmp_path / f'{rt}.json'
        assert main(['localize', '--map', str(default_map), '--kitti-root', str(kitti_dir), '--frame', '9',
                     '--describer-runtime', rt, '--json', str(out)]) == 0
        answers[rt] = [c['index'] for c in json.loads(out.read_text())['candidates']]
    assert answers['auto'] == answers['torch'] and len(answers['auto']) == 10
    for command in ('localize', 'evaluate', 'replay'):
        with pytest.raises(SystemExit) as e:
            main([command, '--describer-runtime', 'tensorrt'])
        assert e.value.code == 2 and "invalid choice: 'tensorrt'" in capsys.readouterr().err
