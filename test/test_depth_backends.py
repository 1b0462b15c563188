"""Bring-your-own depth back-ends: sidecars, TorchScript and ONNX models the tests build themselves, the
ground-plane scale alignment and the factory."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from i2p_rec_core.calib import CameraModel
from i2p_rec_core.depth import (
    OnnxDepth,
    SgbmDepth,
    TorchScriptDepth,
    build_depth,
    fit_ground,
    load_spec,
    parse_depth_spec,
    road_depth,
    spec_from_dict,
)
from i2p_rec_core.depth.align import GroundAligner
from i2p_rec_core.errors import ConfigError, DepthError, ModelError

onnx = pytest.importorskip('onnx')
pytest.importorskip('onnxruntime')
from onnx import TensorProto, helper  # noqa: E402

pytestmark = pytest.mark.usefixtures('one_torch_thread')


W, H = 128, 64  # image size
NW, NH = 64, 32  # network input size


def camera(width=W, height=H, baseline=0.5, f=100.0) -> CameraModel:
    K = np.array([[f, 0.0, width / 2], [0.0, f, height / 2 - 4], [0.0, 0.0, 1.0]])
    return CameraModel(K, width, height, baseline)


def image(r=0.2, g=0.4, b=0.6, width=W, height=H) -> np.ndarray:
    img = np.zeros((height, width, 3), np.uint8)
    img[:] = np.round(np.array([r, g, b]) * 255).astype(np.uint8)
    return img


def write_sidecar(path, data: dict, fmt: str = 'yaml'):
    import yaml

    side = path.with_name(path.name + ('.yaml' if fmt == 'yaml' else '.json'))
    side.write_text(yaml.safe_dump(data) if fmt == 'yaml' else json.dumps(data))
    return side


def script(module: torch.nn.Module, path):
    torch.jit.save(torch.jit.script(module), str(path))
    return path


class FirstChannel(torch.nn.Module):
    """depth = 10 + 50 * channel 0 of the normalised input: shows colour order and normalisation."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 10.0 + 50.0 * x[:, 0:1]


class Constant(torch.nn.Module):
    def __init__(self, value: float, channels: int = 1) -> None:
        super().__init__()
        self.value = value
        self.channels = channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        return torch.full((b, self.channels, h, w), self.value)


class StereoConstant(torch.nn.Module):
    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return (left - right).mean(1, keepdim=True) * 0.0 + 8.0


class Downsampled(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.avg_pool2d(x[:, :1], 2) + 5.0


class NaNs(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = x[:, :1] * 0.0 + 10.0
        d[:, :, :3, :3] = float('nan')
        return d


class Buffer(torch.nn.Module):
    """Outputs a fixed map (e.g. a relative depth of a known scene), whatever the image."""

    def __init__(self, value: np.ndarray) -> None:
        super().__init__()
        self.register_buffer('value', torch.from_numpy(value.astype(np.float32))[None, None])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.value + 0.0 * x[:, :1]


class DictOut(torch.nn.Module):
    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {'predicted_depth': x[:, 0] * 0.0 + 12.0, 'other': x}


MONO = {'task': 'mono', 'input': {'width': NW, 'height': NH}, 'output': {'kind': 'depth'}}


# -- sidecars ---------------------------------------------------------------------------------------------

def test_sidecar_yaml_and_json_found_next_to_model(tmp_path):
    model = tmp_path / 'net.onnx'
    model.write_bytes(b'')
    write_sidecar(model, {'task': 'mono', 'input': {'colour': 'bgr', 'mean': 0.5, 'std': [0.25, 0.5, 1.0]},
                          'output': {'kind': 'inverse_depth', 'scale': 2.0}})
    spec = load_spec(model)
    assert spec.input.colour == 'bgr' and spec.input.mean == (0.5, 0.5, 0.5) and spec.input.std == (0.25, 0.5, 1.0)
    assert spec.output.kind == 'inverse_depth' and spec.output.scale == 2.0 and not spec.needs_right
    other = tmp_path / 'stereo.pt'
    other.write_bytes(b'')
    (tmp_path / 'stereo.json').write_text(json.dumps({'task': 'stereo', 'output': {'kind': 'disparity'}}))
    assert load_spec(other).needs_right


@pytest.mark.parametrize(('data', 'match'), [
    ({'task': 'mono', 'output': {'kind': 'depth', 'sclae': 2}}, 'unknown key.*sclae'),
    ({'task': 'mono', 'output': {}}, 'output.kind is required'),
    ({'task': 'mono', 'output': {'kind': 'depth', 'units': 'relative'}}, 'no alignment'),
    ({'task': 'stereo', 'output': {'kind': 'depth'}}, 'stereo model must output disparity'),
    ({'task': 'mono', 'output': {'kind': 'disparity'}}, 'needs output.baseline'),
    ({'task': 'mono', 'input': {'width': 64}, 'output': {'kind': 'depth'}}, 'both input.width and input.height'),
    ({'task': 'mono', 'input': {'colour': 'yuv'}, 'output': {'kind': 'depth'}}, 'input.colour must be one of'),
    ({'task': 'mono', 'output': {'kind': 'depth', 'min_depth': 50, 'max_depth': 10}}, 'must exceed'),
    ({'task': 'mono', 'input': {'std': [1, 0, 1]}, 'output': {'kind': 'depth'}}, 'std must not hold zeros'),
    ({'task': 'mono', 'output': {'kind': 'depth', 'units': 'relative'},
      'alignment': {'method': 'ground', 'fit': 'scale_shift'}}, 'scale_shift is for inverse depth'),
    ({'mode': 'mono', 'output': {'kind': 'depth'}}, 'unknown key.*mode'),
])
def test_sidecar_errors_name_the_problem(data, match):
    with pytest.raises(ModelError, match=match):
        spec_from_dict(data, 'side.yaml')


def test_missing_or_broken_sidecar(tmp_path):
    model = tmp_path / 'net.pt'
    model.write_bytes(b'')
    with pytest.raises(ModelError, match='no sidecar found'):
        load_spec(model)
    (tmp_path / 'net.pt.yaml').write_text('task: [unclosed\n')
    with pytest.raises(ModelError, match='not valid YAML'):
        load_spec(model)


# -- TorchScript ------------------------------------------------------------------------------------------

def test_torchscript_mono_follows_colour_order_and_normalisation(tmp_path):
    path = script(FirstChannel(), tmp_path / 'first.pt')
    write_sidecar(path, {**MONO, 'input': {'width': NW, 'height': NH, 'colour': 'bgr', 'scale': 255.0,
                                           'mean': 0.1, 'std': 0.5}})
    est = TorchScriptDepth(path)
    depth = est.estimate(image(b=0.6), None, camera())
    assert depth.shape == (H, W) and depth.dtype == np.float32
    # channel 0 after BGR is blue: (0.6 - 0.1) / 0.5 = 1.0 -> 10 + 50 = 60 m
    np.testing.assert_allclose(depth, 60.0, rtol=1e-3)
    write_sidecar(path, {**MONO, 'input': {'width': NW, 'height': NH, 'colour': 'rgb', 'scale': 255.0,
                                           'mean': 0.1, 'std': 0.5}})
    # now channel 0 is red: (0.2 - 0.1) / 0.5 = 0.2 -> 20 m
    np.testing.assert_allclose(TorchScriptDepth(path).estimate(image(r=0.2), None, camera()), 20.0, rtol=1e-3)


def test_torchscript_inverse_depth_focal_and_range(tmp_path):
    path = script(Constant(0.05), tmp_path / 'inv.pt')
    write_sidecar(path, {**MONO, 'output': {'kind': 'inverse_depth'}})
    np.testing.assert_allclose(TorchScriptDepth(path).estimate(image(), None, camera()), 20.0, rtol=1e-5)
    # A metric model trained at focal 25 px (network pixels): our camera has 100 * 64 / 128 = 50 -> x2.
    write_sidecar(path, {**MONO, 'output': {'kind': 'inverse_depth', 'focal': 25.0}})
    np.testing.assert_allclose(TorchScriptDepth(path).estimate(image(), None, camera()), 40.0, rtol=1e-5)
    # Outside [min_depth, max_depth] -> invalid.
    write_sidecar(path, {**MONO, 'output': {'kind': 'inverse_depth', 'max_depth': 15.0}})
    assert not TorchScriptDepth(path).estimate(image(), None, camera()).any()


def test_torchscript_dict_output_and_native_size(tmp_path):
    path = script(DictOut(), tmp_path / 'dict.pt')
    write_sidecar(path, {'task': 'mono', 'input': {'multiple_of': 32}, 'output': {'kind': 'depth'}})
    with pytest.raises(DepthError, match='set output.key'):
        TorchScriptDepth(path).estimate(image(), None, camera())
    write_sidecar(path, {'task': 'mono', 'input': {'multiple_of': 32},
                         'output': {'kind': 'depth', 'key': 'predicted_depth'}})
    np.testing.assert_allclose(TorchScriptDepth(path).estimate(image(), None, camera()), 12.0)


def test_torchscript_stereo_disparity_uses_baseline_and_network_width(tmp_path):
    path = script(StereoConstant(), tmp_path / 'stereo.pt')
    write_sidecar(path, {'task': 'stereo', 'input': {'width': NW, 'height': NH}, 'output': {'kind': 'disparity'}})
    est = build_depth(f'torchscript:{path}', require='stereo')
    assert est.needs_right
    depth = est.estimate(image(), image(), camera(baseline=0.5))
    # 8 px at half width = 16 px in the image: 100 * 0.5 / 16
    np.testing.assert_allclose(depth, 100 * 0.5 / 16, rtol=1e-3)
    with pytest.raises(DepthError, match='needs a right image'):
        est.estimate(image(), None, camera())
    with pytest.raises(ConfigError, match='is stereo'):
        build_depth(f'torchscript:{path}', require='mono')


@pytest.mark.parametrize(('module', 'match'), [
    (Constant(3.0, channels=2), r'output has shape \(1, 2, 32, 64\)'),
    (Downsampled(), r'output has shape \(1, 1, 16, 32\)'),
    (NaNs(), 'NaN or inf in 9 of 2048 pixels'),
])
def test_torchscript_bad_outputs_are_clear_depth_errors(tmp_path, module, match):
    path = script(module, tmp_path / 'bad.pt')
    write_sidecar(path, MONO)
    with pytest.raises(DepthError, match=match):
        TorchScriptDepth(path).estimate(image(), None, camera())


def test_torch_export_program(tmp_path):
    program = torch.export.export(FirstChannel(), (torch.zeros(1, 3, NH, NW),))
    path = tmp_path / 'first.pt2'
    torch.export.save(program, str(path))
    write_sidecar(path, MONO)
    est = build_depth(f'torchscript:{path}')
    np.testing.assert_allclose(est.estimate(image(r=0.2), None, camera()), 20.0, rtol=1e-3)
    # The program was exported for 64x32 inputs; another sidecar size fails with the file named.
    write_sidecar(path, {**MONO, 'input': {'width': 32, 'height': 32}})
    with pytest.raises(DepthError, match='first.pt2: the model failed on input'):
        build_depth(f'torchscript:{path}').estimate(image(), None, camera())


def test_torchscript_unloadable_file(tmp_path):
    path = tmp_path / 'garbage.pt'
    path.write_bytes(b'not a zip archive')
    write_sidecar(path, MONO)
    with pytest.raises(ModelError, match='not a loadable TorchScript file'):
        TorchScriptDepth(path)


# -- ONNX -------------------------------------------------------------------------------------------------

def onnx_model(path, nodes, inputs, output_shape, initializers=()):
    graph = helper.make_graph(
        nodes, 'depth',
        [helper.make_tensor_value_info(name, TensorProto.FLOAT, shape) for name, shape in inputs],
        [helper.make_tensor_value_info('depth', TensorProto.FLOAT, output_shape)],
        initializer=list(initializers),
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid('', 18)])
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def const(name, value):
    return helper.make_tensor(name, TensorProto.FLOAT, [], [value])


def test_onnx_mono_and_stereo(tmp_path):
    # depth = 40 * mean over channels of the normalised image
    mono = onnx_model(
        tmp_path / 'mono.onnx',
        [helper.make_node('ReduceMean', ['image', 'axes'], ['m'], keepdims=1),
         helper.make_node('Mul', ['m', 'k'], ['depth'])],
        [('image', [1, 3, NH, NW])], [1, 1, NH, NW],
        [helper.make_tensor('axes', TensorProto.INT64, [1], [1]), const('k', 40.0)],
    )
    write_sidecar(mono, MONO)
    est = build_depth(f'onnx:{mono}', require='mono', threads=1)
    assert isinstance(est, OnnxDepth)
    np.testing.assert_allclose(est.estimate(image(0.2, 0.4, 0.6), None, camera()), 16.0, rtol=1e-3)

    stereo = onnx_model(
        tmp_path / 'stereo.onnx',
        [helper.make_node('Sub', ['left', 'right'], ['d']),
         helper.make_node('ReduceMean', ['d', 'axes'], ['m'], keepdims=1),
         helper.make_node('Add', ['m', 'eight'], ['depth'])],
        [('left', [1, 3, NH, NW]), ('right', [1, 3, NH, NW])], [1, 1, NH, NW],
        [helper.make_tensor('axes', TensorProto.INT64, [1], [1]), const('eight', 8.0)],
    )
    write_sidecar(stereo, {'task': 'stereo', 'input': {'width': NW, 'height': NH}, 'output': {'kind': 'disparity'}})
    est = build_depth(f'onnx:{stereo}')
    np.testing.assert_allclose(est.estimate(image(), image(), camera(baseline=0.5)), 100 * 0.5 / 16, rtol=1e-3)


def test_onnx_wrong_shape_nan_and_mismatched_graph(tmp_path):
    small = onnx_model(
        tmp_path / 'small.onnx',
        [helper.make_node('AveragePool', ['image'], ['depth'], kernel_shape=[2, 2], strides=[2, 2])],
        [('image', [1, 3, NH, NW])], [1, 3, NH // 2, NW // 2],
    )
    write_sidecar(small, MONO)
    with pytest.raises(DepthError, match=r'output has shape \(1, 3, 16, 32\)'):
        OnnxDepth(small).estimate(image(), None, camera())

    nan = onnx_model(
        tmp_path / 'nan.onnx',
        [helper.make_node('ReduceMean', ['image', 'axes'], ['m'], keepdims=1),
         helper.make_node('Mul', ['m', 'zero'], ['z']),
         helper.make_node('Div', ['z', 'z'], ['depth'])],
        [('image', [1, 3, NH, NW])], [1, 1, NH, NW],
        [helper.make_tensor('axes', TensorProto.INT64, [1], [1]), const('zero', 0.0)],
    )
    write_sidecar(nan, MONO)
    with pytest.raises(DepthError, match='NaN or inf in 2048 of 2048 pixels'):
        OnnxDepth(nan).estimate(image(), None, camera())

    # The graph takes 48x24 but the sidecar says 64x32: refused when loading, not at the first frame.
    write_sidecar(nan, {**MONO, 'input': {'width': 48, 'height': 24}})
    with pytest.raises(ModelError, match='has shape'):
        OnnxDepth(nan)
    write_sidecar(nan, {'task': 'stereo', 'input': {'width': NW, 'height': NH}, 'output': {'kind': 'disparity'}})
    with pytest.raises(ModelError, match='needs 2'):
        OnnxDepth(nan)
    garbage = tmp_path / 'garbage.onnx'
    garbage.write_bytes(b'\x00\x01garbage')
    write_sidecar(garbage, MONO)
    with pytest.raises(ModelError, match='not a loadable ONNX model'):
        OnnxDepth(garbage)


# -- ground-plane scale alignment -------------------------------------------------------------------------

def scene(cam: CameraModel, height: float = 1.65) -> np.ndarray:
    """True depth of a flat road, a far wall at 40 m and a box 8 m ahead in some columns."""
    road = road_depth(cam, height)
    depth = np.where((road > 0) & (road < 40.0), road, 40.0)
    box = depth[:, 40:70]
    box[box > 8.0] = 8.0
    return depth


def test_road_depth_matches_geometry():
    cam = camera()
    road = road_depth(cam, 1.65)
    # Row v below the horizon (cy) meets the road at fy * h / (v - cy).
    v = 50
    np.testing.assert_allclose(road[v], cam.fy * 1.65 / (v - cam.cy))
    assert not road[: int(cam.cy) + 1].any()  # at and above the horizon: never


def test_fit_ground_scale_and_scale_shift():
    cam = camera(width=256, height=96, f=120.0)
    truth = scene(cam)
    road = road_depth(cam, 1.65)
    fit = fit_ground(truth / 7.3, road, 'scale')
    assert fit is not None and abs(fit.a - 7.3) / 7.3 < 0.01
    x = (1.0 / truth - 0.01) * 3.0  # affine-invariant inverse depth: 1/z = x/3 + 0.01
    fit = fit_ground(x, road, 'scale_shift')
    assert fit is not None and abs(fit.a - 1 / 3) < 1e-3 and abs(fit.b - 0.01) < 1e-3
    # No road visible (everything is a wall at 5 m): no fit, and a fresh aligner says why.
    assert fit_ground(np.full_like(truth, 1.0), road, 'scale') is None
    with pytest.raises(DepthError, match='ground-plane scale alignment failed'):
        GroundAligner(1.65, 'scale', inverse=False)(np.full_like(truth, 1.0), cam)


def test_relative_torchscript_model_is_made_metric_by_the_road(tmp_path):
    cam = camera(width=256, height=96, f=120.0)
    truth = scene(cam)
    x = (1.0 / truth - 0.01) * 3.0
    path = script(Buffer(x), tmp_path / 'relative.pt')
    write_sidecar(path, {'task': 'mono', 'output': {'kind': 'inverse_depth', 'units': 'relative', 'max_depth': 100},
                         'alignment': {'method': 'ground', 'camera_height': 1.65}})
    est = build_depth(f'torchscript:{path}')
    depth = est.estimate(image(width=256, height=96), None, cam)
    np.testing.assert_allclose(depth, truth, rtol=2e-3)
    # A wrong camera height scales everything by the same factor (that is what the height fixes).
    est = build_depth(f'torchscript:{path}', camera_height=3.3)
    np.testing.assert_allclose(est.estimate(image(width=256, height=96), None, cam), 2 * truth, rtol=2e-3)


# -- the factory ------------------------------------------------------------------------------------------

def test_depth_fingerprint_follows_model_and_sidecar(tmp_path):
    from i2p_rec_core.depth import depth_fingerprint

    path = script(Constant(0.05), tmp_path / 'inv.pt')
    write_sidecar(path, {**MONO, 'output': {'kind': 'inverse_depth'}})
    first = depth_fingerprint(f'torchscript:{path}')
    assert depth_fingerprint(f'torchscript:{path}') == first
    write_sidecar(path, {**MONO, 'output': {'kind': 'inverse_depth', 'max_depth': 60.0}})
    assert depth_fingerprint(f'torchscript:{path}') != first
    assert depth_fingerprint('sgbm') != depth_fingerprint('oracle')
    with pytest.raises(ConfigError, match='cannot read depth model file'):
        depth_fingerprint(f'onnx:{tmp_path / "missing.onnx"}')


def test_factory_names_and_errors(tmp_path):
    assert isinstance(build_depth('sgbm'), SgbmDepth)
    est = SgbmDepth()
    assert build_depth(est, require='stereo') is est
    with pytest.raises(ConfigError, match='is stereo'):
        build_depth(est, require='mono')
    assert parse_depth_spec('onnx:/a/b.onnx')[0] == 'onnx'
    assert parse_depth_spec('mono') == ('mono', None)
    for bad, match in [('sgbmx', 'unknown depth back-end'), ('onnx', 'needs a model file'),
                       ('torchscript:', 'needs a model file'), ('oracle', 'LiDAR scan'), ('', 'non-empty'),
                       ('sgbm:x', 'takes no path')]:
        with pytest.raises(ConfigError, match=match):
            build_depth(bad)
    with pytest.raises(ModelError, match='no sidecar'):
        build_depth(f'onnx:{tmp_path / "missing.onnx"}')
