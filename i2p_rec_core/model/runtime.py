"""Describers for queries run by onnxruntime: the same networks, exported once, in less time and without the GIL.

A query describes one BEV per member window. In torch each operator returns to Python in between, so one core
does ~40 ms of work per member and a second thread cannot take the other member (the GIL). :func:`for_queries`
exports each :class:`~.descriptor.DescriptorNet` (an ensemble's members too) to ONNX in memory and runs it with
onnxruntime, which runs the whole network in one call with the GIL released: about 0.7x the time on one core
(``bench/bench_runtime.py``), and an ensemble's members side by side on two (``parallel``).

The answers are the network's: on load each exported network describes a fixed probe BEV and must agree with torch
to 1e-4 (float noise is ~1e-6), or it is a ModelError naming the network. The identity (``model_hash``) is the
torch network's, so a map built with torch answers queries described here and the other way round. The weights
are those at the time of the call: a network trained further needs a new call.

An export takes ~2.6 s on one core (most of it importing the exporter's ``onnx``), so exported networks are kept:
per process, and on disk between processes (a node's restart, each CLI run) in the cache directory,
``$I2P_REC_CACHE_DIR/onnx`` (else ``$XDG_CACHE_HOME/i2p_rec/onnx``, else ``~/.cache/i2p_rec/onnx``;
``I2P_REC_CACHE_DIR=off`` keeps none). A file there is named by the weights hash, the BEV size and the torch
version, written atomically, and passes the same probe check as a fresh export; one that does not load or does
not pass is exported again and replaced (with a warning naming it). A cache that cannot be written is skipped.

Describers that are not DescriptorNets (the training-free one, PointNetVLAD) are returned as they are. With
``auto``, a network that cannot be exported or fails the probe check is logged (a warning) and runs in torch;
with ``onnxruntime`` that is a ModelError.
"""

from __future__ import annotations

import importlib.util
import io
import logging
import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..errors import ConfigError, ModelError
from ..io import atomic_write_bytes
from .base import Describer, check_bevs, config_hash

__all__ = ['RUNTIMES', 'OnnxNet', 'export_cache_dir', 'for_queries', 'runtime_available', 'runtime_text']

#: what runs a network's queries: ``auto`` = onnxruntime when it imports, else torch
RUNTIMES: tuple[str, ...] = ('auto', 'onnxruntime', 'torch')

#: largest difference from torch allowed on the probe BEV (descriptor entries; float noise is ~1e-6)
TOLERANCE = 1e-4

#: what an exported file is: bump when _export writes another graph for the same weights
EXPORT_FORMAT = 1

_EXPORTED: dict[str, bytes] = {}  # export key -> ONNX model, per process

_log = logging.getLogger(__name__)


def runtime_available() -> bool:
    """Whether onnxruntime imports here and onnx (the exporter needs it) is installed (found, not imported: the
    import takes ~1.7 s and a cached export does without it)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return importlib.util.find_spec('onnx') is not None


def export_cache_dir() -> Path | None:
    """Where exported networks are kept between processes (see the module); None: nowhere."""
    root = os.environ.get('I2P_REC_CACHE_DIR')
    if root is not None:
        return None if root.strip().lower() in ('', 'off') else Path(root) / 'onnx'
    xdg = os.environ.get('XDG_CACHE_HOME')
    return (Path(xdg) if xdg else Path.home() / '.cache') / 'i2p_rec' / 'onnx'


def _export_key(identity: dict, bev_shape: tuple[int, int]) -> str:
    """What an exported graph depends on: the weights, the BEV size, the exporter (torch's version) and ours."""
    import torch

    return config_hash({'model_hash': identity['model_hash'], 'bev': list(bev_shape), 'torch': torch.__version__,
                        'format': EXPORT_FORMAT})[:32]


def _read_cached(path: Path | None) -> bytes | None:
    if path is None or not path.is_file():
        return None
    try:
        return path.read_bytes()
    except OSError as err:
        _log.warning('cannot read the cached ONNX export %s (%s); exporting again', path, err)
        return None


def _write_cached(path: Path | None, data: bytes) -> None:
    if path is None:
        return
    try:
        atomic_write_bytes(path, data)
    except OSError as err:  # a read-only home, a full disk: the next process exports again
        _log.info('cannot keep the ONNX export in %s (%s)', path.parent, err)


def _probe(bev_shape: tuple[int, int], batch: int = 2) -> np.ndarray:
    """float32 [batch, 1, rows, cols]: sparse log-like densities, seeded (the same probe every time)."""
    rng = np.random.default_rng(19)
    b = rng.random((batch, 1, *bev_shape)) * (rng.random((batch, 1, *bev_shape)) < 0.15)
    return b.astype(np.float32)


def _export(net) -> bytes:
    """ONNX bytes of ``net``: BEV [B, 1, rows, cols] -> (descriptor [B, dim], backbone features [B, C, h, w])."""
    import torch

    class _Both(torch.nn.Module):
        def __init__(self, net) -> None:
            super().__init__()
            self.net = net

        def forward(self, x):
            f = self.net.local_features(x)
            return self.net._describe(x, f), f

    was_training = net.training
    net.eval()
    buf = io.BytesIO()
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter('ignore')  # the tracer's notes on the shape checks and the exporter's deprecation
            torch.onnx.export(_Both(net), torch.from_numpy(_probe(net.bev_config.shape, 1)), buf,
                              input_names=['bev'], output_names=['descriptor', 'local'], dynamo=False,
                              dynamic_axes={'bev': {0: 'batch'}, 'descriptor': {0: 'batch'}, 'local': {0: 'batch'}})
    finally:
        net.train(was_training)
    return buf.getvalue()


class OnnxNet:
    """A DescriptorNet's queries run by onnxruntime (see the module); a Describer with ``describe_local``.

    Args:
        net: the DescriptorNet (its weights now are the ones exported).
        threads: onnxruntime's intra-op threads (1: one core; the Localizer's choice, as for torch).
    """

    kind = 'netvlad'

    def __init__(self, net, threads: int = 1) -> None:
        import onnxruntime as ort
        import torch

        from .descriptor import quantize_local

        self._quantize = lambda f: quantize_local(torch.from_numpy(f))
        self.config = net.config
        self.bev_config = net.bev_config
        self.dim = net.dim
        self._identity = net.identity()
        name = f'describer {self._identity["model_hash"][:12]}'
        key = _export_key(self._identity, self.bev_config.shape)
        cache = export_cache_dir()
        path = None if cache is None else cache / f'{key}.onnx'
        so = ort.SessionOptions()
        so.intra_op_num_threads = max(1, int(threads))
        so.inter_op_num_threads = 1
        # no busy-waiting between runs: another thread (depth, DDS) needs the core
        so.add_session_config_entry('session.intra_op.allow_spinning', '0')
        probe = _probe(self.bev_config.shape)
        want = net.describe(probe[:, 0])
        known = _EXPORTED.get(key)
        if known is not None:  # exported or loaded earlier in this process
            self._load(known, so, probe, want, name)
            return
        cached = _read_cached(path)
        if cached is not None:
            try:
                self._load(cached, so, probe, want, name)
            except Exception as err:  # ours: a half-copied or stale file is exported again
                _log.warning('cached ONNX export %s is unusable (%s); exporting again', path, err)
            else:
                _EXPORTED[key] = cached
                return
        try:
            data = _export(net)
        except Exception as err:  # the exporter raises many kinds; one clear line
            msg = f'{name}: cannot export it to ONNX for onnxruntime ({type(err).__name__}: {err}); ' \
                  'run it with the torch runtime'
            raise ModelError(msg) from err
        self._load(data, so, probe, want, name)
        _EXPORTED[key] = data
        _write_cached(path, data)

    def _load(self, data: bytes, so, probe: np.ndarray, want: np.ndarray, name: str) -> None:
        """A session of ``data`` that describes ``probe`` as torch did (``want``), or a ModelError."""
        import onnxruntime as ort

        self._session = ort.InferenceSession(data, so, providers=['CPUExecutionProvider'])
        got = self._run(probe)[0]
        diff = float(np.abs(got - want).max()) if got.shape == want.shape else float('inf')
        if not diff <= TOLERANCE:
            msg = f'{name}: onnxruntime differs from torch by {diff:.2e} on the probe BEV (> {TOLERANCE:g})'
            raise ModelError(msg)

    def _run(self, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d, f = self._session.run(None, {'bev': np.ascontiguousarray(b, dtype=np.float32)})
        return d.astype(np.float32, copy=False), f

    def describe(self, bevs: np.ndarray) -> np.ndarray:
        """float32 [B, dim] of float32 [B, rows, cols] BEVs, as DescriptorNet.describe."""
        return self._run(check_bevs(bevs, self.bev_config)[:, None])[0]

    def describe_local(self, bevs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(descriptors, int8 local features), as DescriptorNet.describe_local."""
        d, f = self._run(check_bevs(bevs, self.bev_config)[:, None])
        return d, self._quantize(f)

    def identity(self) -> dict:
        return self._identity

    def __repr__(self) -> str:
        return f'OnnxNet({self._identity["model_hash"][:12]})'


def for_queries(describer: Describer, runtime: str = 'auto', threads: int = 1, parallel: bool = False) -> Describer:
    """The describer a query path runs: ``describer`` itself (``torch``, or a describer that is no network), or its
    networks run by onnxruntime (``onnxruntime``; ``auto`` when it imports). ``parallel``: an ensemble's members
    describe side by side on threads of their own (onnxruntime only)."""
    if runtime not in RUNTIMES:
        msg = f'describer runtime must be one of {list(RUNTIMES)}, got {runtime!r}'
        raise ConfigError(msg)
    if runtime == 'torch' or (runtime == 'auto' and not runtime_available()):
        return describer
    if runtime == 'onnxruntime' and not runtime_available():
        msg = 'describer runtime onnxruntime needs the onnxruntime and onnx packages (pip install onnxruntime onnx)'
        raise ConfigError(msg)
    from .descriptor import DescriptorNet
    from .ensemble import EnsembleDescriber

    try:
        if isinstance(describer, DescriptorNet):
            return OnnxNet(describer, threads)
        if isinstance(describer, EnsembleDescriber):
            members = [OnnxNet(m, threads) if isinstance(m, DescriptorNet) else m for m in describer.members]
            pool = ThreadPoolExecutor(len(members), thread_name_prefix='describe') if parallel else None
            return EnsembleDescriber(members, describer.shares, pool=pool)
    except ModelError as err:
        if runtime == 'onnxruntime':
            raise
        # auto: the network is still right in torch, only slower
        logging.getLogger(__name__).warning('%s; its queries run in torch', err)
    return describer


def runtime_text(describer: Describer) -> str:
    """What runs a describer's queries, in words (a node's ready line): ``onnxruntime`` (``, N members side by
    side``), ``torch``, or ``numpy`` (no network)."""
    members = list(getattr(describer, 'members', None) or [describer])
    if any(isinstance(m, OnnxNet) for m in members):
        side = getattr(describer, '_pool', None) is not None
        return f'onnxruntime, {len(members)} members side by side' if side else 'onnxruntime'
    from .descriptor import DescriptorNet

    return 'torch' if any(isinstance(m, DescriptorNet) for m in members) else 'numpy'
