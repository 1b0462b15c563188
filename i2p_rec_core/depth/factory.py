"""One place that turns a depth back-end name into an estimator: the Localizer, the CLI and the node use it.

Names (``spec``)::

    sgbm                 OpenCV semi-global matching on the stereo pair (needs the right image)
    sgbm-fast            the same at half resolution: ~5x faster, less accurate far away
    sgbm-3q              the same at 3/4 resolution: between the two
    mono                 the mono path: motion stereo over the camera's past frames and its odometry
                         (depth/motion.py; the frame's pose comes with the query); a frame with no usable past
                         frame (the first, standing still, no odometry) goes to the shipped mono network
    mono:PATH            the same, falling back to the mono network PATH (from ``i2p-rec train-depth``)
    mono-net             the shipped monocular network alone, one frame at a time (i2p_rec_core/data/default_depth.pt;
                         what ``mono`` was before 2026-12-17: on real images 25-40 % off, docs/depth_backends.md)
    mono-net:PATH        a monocular network trained with ``i2p-rec train-depth``, alone
    motion               motion stereo alone: a frame with no usable past frame gets no depth (and is refused)
    torchscript:PATH     a user's TorchScript model + its sidecar (docs/depth_backends.md)
    onnx:PATH            a user's ONNX model + its sidecar (needs onnxruntime)

Whether a back-end is mono or stereo is its ``needs_right``; ``require='mono'`` / ``'stereo'`` refuses a
back-end that does not fit the caller's mode with one clear line.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError
from .base import DepthEstimator

__all__ = ['DEPTH_SPEC_HELP', 'build_depth', 'default_backend', 'depth_fingerprint', 'describe_depth',
           'parse_depth_spec']

DEPTH_SPEC_HELP = ('depth back-end: sgbm, sgbm-3q or sgbm-fast (stereo; -3q matches at 3/4 resolution, -fast at '
                   'half), '
                   'mono (motion stereo from the camera\'s past frames and odometry, the shipped network where '
                   'there is none; real KITTI sample recall@1 0.90), mono:PATH (the same with an own network), '
                   'mono-net or mono-net:PATH (a network alone, frame by frame; the shipped one: 0.41 on that '
                   'sample), motion (motion stereo alone), '
                   'torchscript:PATH or onnx:PATH (model + sidecar, see docs/depth_backends.md)')

_KINDS = ('sgbm', 'sgbm-fast', 'sgbm-3q', 'mono', 'mono-net', 'motion', 'torchscript', 'onnx')
_SGBM = ('sgbm', 'sgbm-fast', 'sgbm-3q')


def parse_depth_spec(spec: str) -> tuple[str, Path | None]:
    """(kind, path) of a back-end name; ConfigError for anything else."""
    if not isinstance(spec, str) or not spec.strip():
        msg = f'depth back-end must be a non-empty name, got {spec!r}; {DEPTH_SPEC_HELP}'
        raise ConfigError(msg)
    kind, sep, path = spec.strip().partition(':')
    kind = kind.lower()
    if kind == 'oracle':
        msg = ('oracle depth is the frame\'s own LiDAR scan: build OracleDepth(points_cam) per frame '
               '(i2p-rec depth-eval/evaluate do so with --depth oracle)')
        raise ConfigError(msg)
    if kind not in _KINDS:
        msg = f'unknown depth back-end {spec!r}; {DEPTH_SPEC_HELP}'
        raise ConfigError(msg)
    if kind in (*_SGBM, 'motion'):
        if sep:
            msg = f'depth back-end {kind} takes no path, got {spec!r}'
            raise ConfigError(msg)
        return kind, None
    if kind in ('torchscript', 'onnx') and not path:
        msg = f'depth back-end {kind} needs a model file: {kind}:PATH'
        raise ConfigError(msg)
    return kind, (Path(path).expanduser() if path else None)


def default_backend(mode: str) -> str:
    """The back-end of ``place_node`` and ``i2p-rec replay`` when none is named: ``sgbm-fast`` in stereo mode
    (the full-resolution ``sgbm`` takes 80-110 ms per 1226x370 pair on 2 cores, about a 10 Hz camera's
    whole period; the half-resolution one ~17 ms, at a cost in recall that grew with the default describer of
    2026-12-22, see docs/design.md "The node's back-end"),
    ``mono`` (motion stereo when the frames come with odometry, else the shipped network) in mono mode."""
    if mode not in ('stereo', 'mono'):
        msg = f'mode must be stereo or mono, got {mode!r}'
        raise ConfigError(msg)
    return 'sgbm-fast' if mode == 'stereo' else 'mono'


def build_depth(
    spec: str | DepthEstimator = 'sgbm',
    *,
    require: str | None = None,
    sidecar: str | Path | dict | None = None,
    camera_height: float | None = None,
    threads: int | None = None,
    device: str = 'cpu',
) -> DepthEstimator:
    """The estimator named by ``spec`` (an estimator object passes through, checked against ``require``).

    Args:
        spec: see the module docstring.
        require: ``'mono'`` or ``'stereo'``: the mode the caller runs in (None: either).
        sidecar: sidecar path or mapping for torchscript/onnx (default: found next to the model).
        camera_height: metres from the camera down to the road: relative models' ground alignment (overrides the
            sidecar); for ``mono`` it turns on the per-frame ground-plane scale refinement.
        threads: CPU threads for onnxruntime / the mono network (None: library default).
        device: torch device for torchscript and mono.
    """
    if require not in (None, 'mono', 'stereo'):
        msg = f'require must be mono, stereo or None, got {require!r}'
        raise ConfigError(msg)
    if isinstance(spec, str):
        kind, path = parse_depth_spec(spec)
        if kind in _SGBM:
            from .sgbm import SgbmConfig, SgbmDepth

            estimator: DepthEstimator = SgbmDepth({'sgbm': SgbmConfig, 'sgbm-fast': SgbmConfig.fast,
                                                   'sgbm-3q': SgbmConfig.three_quarter}[kind]())
        elif kind in ('mono', 'mono-net', 'motion'):
            from .learned import LearnedMonoDepth
            from .motion import MotionStereoDepth

            net = None if kind == 'motion' else LearnedMonoDepth.from_file(
                path, device=device, threads=threads, ground_height=camera_height)
            estimator = net if kind == 'mono-net' else MotionStereoDepth(fallback=net)
        elif kind == 'torchscript':
            from .torchscript import TorchScriptDepth

            estimator = TorchScriptDepth(path, sidecar, device=device, camera_height=camera_height)
        else:
            from .onnx import OnnxDepth

            estimator = OnnxDepth(path, sidecar, threads=threads or 0, camera_height=camera_height)
        name = spec
    elif isinstance(spec, DepthEstimator):
        estimator, name = spec, type(spec).__name__
    else:
        msg = f'depth back-end must be a name or a DepthEstimator, got {type(spec).__name__}; {DEPTH_SPEC_HELP}'
        raise ConfigError(msg)
    if require == 'mono' and estimator.needs_right:
        msg = f'depth back-end {name} is stereo (it needs the right image) but the mode is mono'
        raise ConfigError(msg)
    # require='stereo' accepts a mono back-end on purpose: it runs on the left image and ignores the right.
    return estimator


def describe_depth(estimator: DepthEstimator) -> str:
    """A short human-readable name of an estimator (for logs and JSON outputs)."""
    path = getattr(estimator, 'path', None)
    return f'{type(estimator).__name__}({path})' if path else type(estimator).__name__


#: source files each back-end's output depends on (relative to i2p_rec_core/depth/)
_CODE = {
    'sgbm': ('base.py', 'sgbm.py'),
    'sgbm-fast': ('base.py', 'sgbm.py'),
    'sgbm-3q': ('base.py', 'sgbm.py'),
    'oracle': ('base.py', 'oracle.py'),
    'mono': ('base.py', 'motion.py', 'learned.py', 'align.py'),
    'mono-net': ('base.py', 'learned.py', 'align.py'),
    'motion': ('base.py', 'motion.py'),
    'torchscript': ('base.py', 'external.py', 'sidecar.py', 'align.py', 'torchscript.py'),
    'onnx': ('base.py', 'external.py', 'sidecar.py', 'align.py', 'onnx.py'),
}


def depth_fingerprint(spec: str, sidecar: str | Path | None = None) -> str:
    """sha256 of everything the depth of back-end ``spec`` depends on: its source files, and for learned
    back-ends the model file (and its sidecar). Caches of depth-derived data key on it, so a retrained
    model or an edited sidecar recomputes them."""
    import hashlib

    from .sidecar import find_sidecar

    kind = 'oracle' if isinstance(spec, str) and spec.strip().lower() == 'oracle' else parse_depth_spec(spec)[0]
    path = None if kind in ('oracle', 'motion', *_SGBM) else parse_depth_spec(spec)[1]
    here = Path(__file__).resolve().parent
    h = hashlib.sha256(kind.encode())  # sgbm and sgbm-fast share their code, not their output
    for name in _CODE[kind]:
        h.update(name.encode())
        h.update((here / name).read_bytes())
    files = []
    if kind in ('mono', 'mono-net'):
        from .learned import DEFAULT_DEPTH_MODEL

        files.append(path or DEFAULT_DEPTH_MODEL)
    elif kind in ('torchscript', 'onnx'):
        files.append(path)
        side = Path(sidecar) if sidecar is not None else find_sidecar(path)
        if side is not None:
            files.append(side)
    for f in files:
        try:
            h.update(Path(f).read_bytes())
        except OSError as err:
            msg = f'{f}: cannot read depth model file ({err.strerror or err})'
            raise ConfigError(msg) from None
    return h.hexdigest()
