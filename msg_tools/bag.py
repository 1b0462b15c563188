"""rosbag2 reading and writing on rosbags, with the project's safety rules.

* :class:`BagWriter` refuses an existing output, writes into a hidden temporary directory
  beside it and renames it into place only when the bag is complete: an interrupted job
  leaves nothing that looks like a bag. Bags are rosbag2 format version 9 (what Jazzy's
  ``ros2 bag`` writes), MCAP by default or sqlite3, with the Jazzy typestore's definitions.
* :func:`read_messages` turns rosbags' reader errors (missing metadata, truncated storage)
  into :class:`BagError` and stops a truncated bag at the last readable message, counting
  that in :class:`ReadStats` rather than hanging or failing half-way.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

from i2p_rec_core.io import partial_dir

from .errors import BagError
from .types import RosbagsTypes, msgtype_of

__all__ = ['COMMON_FRAME_KEY', 'STORAGES', 'BagWriter', 'ReadStats', 'custom_data', 'latched_qos', 'open_reader',
           'read_messages']

#: --storage choices
STORAGES = ('mcap', 'sqlite3')

#: the custom_data key of the frame a bag's drive shares with other drives of its place (JSON, kitti2bag writes it)
COMMON_FRAME_KEY = 'i2p_rec.common_frame'


def latched_qos() -> list:
    """Offered QoS of a latched topic (``/tf_static``): reliable, transient local, depth 1."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return [Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                zero, zero, QosLiveliness.AUTOMATIC, zero, False)]


class BagWriter:
    """Write a rosbag2 atomically. Use as a context manager::

        with BagWriter(out, 'mcap') as bag:
            bag.write('/topic', msg, stamp_ns)

    On an exception inside the block the temporary bag is removed and nothing appears at
    ``path``; with ``keep_partial=True`` what was written so far is closed and kept instead
    (a valid, shorter bag).
    """

    def __init__(self, path: str | Path, storage: str = 'mcap', types: RosbagsTypes | None = None,
                 keep_partial: bool = False) -> None:
        self.path = Path(path)
        if storage not in STORAGES:
            msg = f'unknown bag storage {storage!r} (choose from {", ".join(STORAGES)})'
            raise BagError(msg)
        if self.path.exists() or self.path.is_symlink():
            msg = f'{self.path}: output exists already; not overwriting it (remove it or choose another --out)'
            raise BagError(msg)
        self.storage = storage
        self.types = types or RosbagsTypes()
        self.keep_partial = keep_partial
        self.counts: dict[str, int] = {}
        self._connections: dict[str, Any] = {}
        self._writer: Any = None
        self._tmpdir: Path | None = None

    def __enter__(self) -> BagWriter:
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmpdir = partial_dir(self.path, 'partial')
        plugin = StoragePlugin.MCAP if self.storage == 'mcap' else StoragePlugin.SQLITE3
        # Inside the temporary directory the bag already has its final name, so the storage
        # file (<name>_0.mcap) matches the directory after the rename.
        self._writer = Writer(self._tmpdir / self.path.name, version=9, storage_plugin=plugin)
        self._writer.open()
        return self

    def set_custom_data(self, key: str, value: str) -> None:
        """A ``custom_data`` entry of the bag's metadata.yaml (string -> string)."""
        self._writer.set_custom_data(key, str(value))

    def add_topic(self, topic: str, msgtype: str, qos: list | None = None) -> None:
        """Declare a topic (optional: :meth:`write` declares on first use)."""
        if topic in self._connections:
            return
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self.types.typestore, offered_qos_profiles=qos or [],
        )
        self.counts[topic] = 0

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """Serialise a rosbags message and store it at receive time ``stamp_ns``."""
        msgtype = msgtype_of(msg)
        self.add_topic(topic, msgtype)
        self.write_raw(topic, self.types.typestore.serialize_cdr(msg, msgtype), stamp_ns)

    def write_raw(self, topic: str, raw: bytes | memoryview, stamp_ns: int) -> None:
        """Store already-serialised CDR bytes on a declared topic."""
        self._writer.write(self._connections[topic], int(stamp_ns), raw)
        self.counts[topic] += 1

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        assert self._tmpdir is not None
        keep = exc_type is None or (self.keep_partial and not issubclass(exc_type, KeyboardInterrupt))
        try:
            self._writer.close()
        except Exception:
            keep = False
            if exc_type is None:
                shutil.rmtree(self._tmpdir, ignore_errors=True)
                raise
        try:
            if keep:
                if self.path.exists():
                    msg = f'{self.path}: appeared while the bag was written; the new bag is discarded'
                    raise BagError(msg)
                os.rename(self._tmpdir / self.path.name, self.path)
        finally:
            shutil.rmtree(self._tmpdir, ignore_errors=True)


@dataclass
class ReadStats:
    """What :func:`read_messages` met: messages read, and why it stopped early (if it did)."""

    messages: int = 0
    truncated: str = ''
    per_topic: dict[str, int] = field(default_factory=dict)


_MCAP_MAGIC = b'\x89MCAP0\r\n'


def _partial_mcap(path: Path) -> Any:
    """A rosbags MCAP storage reader over the complete records of a cut-off file (no summary/footer).

    rosbags reads an MCAP from its footer and summary; a recording that was killed has neither.
    The data section is a plain sequence of ``opcode u8, length u64, content`` records, so the
    complete ones before the cut are found by walking their lengths, and rosbags' own scanning
    reader (used for summary-less files) reads just that prefix.
    """
    import struct

    from rosbags.rosbag2.errors import ReaderError
    from rosbags.rosbag2.storage_mcap import McapReader

    class PartialMcapReader(McapReader):
        cut_at = 0
        size = 0

        def _open(self) -> None:
            bio = self.bio
            assert bio is not None
            self.size = bio.seek(0, 2)
            bio.seek(0)
            if bio.read(8) != _MCAP_MAGIC or bio.read(1) != b'\x01':
                msg = 'not an MCAP file (bad magic or header)'
                raise ReaderError(msg)
            (n,) = struct.unpack('<Q', bio.read(8))
            pos = self.data_start = 17 + n
            while pos + 9 <= self.size:
                bio.seek(pos)
                op = bio.read(1)[0]
                (n,) = struct.unpack('<Q', bio.read(8))
                if op == 0x0F or pos + 9 + n > self.size:  # DataEnd, or the record the cut went through
                    break
                pos += 9 + n
            self.data_end = self.cut_at = pos
            self.meta_scan()
            stats = self.statistics
            assert stats is not None
            self.connections = [c._replace(msgcount=stats.channel_message_counts.get(c.id, 0))
                                for c in self.connections]
            self.metadata = self.metadata._replace(
                duration=stats.end_time - stats.start_time + 1 if stats.message_count else 0,
                start_time=stats.start_time, end_time=stats.end_time + 1, message_count=stats.message_count)

    storage = PartialMcapReader(path)
    storage.open()
    return storage


class _PartialBag:
    """Reader-like view (``connections``, ``messages``, ``close``) of a truncated single-file MCAP bag."""

    def __init__(self, bag: Path) -> None:
        files = [bag] if bag.is_file() else sorted(bag.glob('*.mcap'))
        if len(files) != 1:
            msg = f'{bag}: cannot recover a truncated bag of {len(files)} MCAP files'
            raise BagError(msg)
        self.storage = _partial_mcap(files[0])
        self.connections = self.storage.connections
        custom: dict[str, str] = {}
        meta = bag / 'metadata.yaml'
        if meta.is_file():
            import yaml

            with contextlib.suppress(Exception):
                info = yaml.safe_load(meta.read_text())['rosbag2_bagfile_information']
                custom = dict(info.get('custom_data') or {})
        self.storage.metadata = self.storage.metadata._replace(custom=custom)
        self.truncated = (f'{files[0]}: file is cut off (no MCAP footer); read the '
                          f'{self.storage.metadata.message_count} complete messages in its first '
                          f'{self.storage.cut_at} of {self.storage.size} bytes')

    def messages(self, connections: Collection[Any] = ()) -> Iterator[tuple[Any, int, bytes]]:
        return self.storage.messages(connections or self.connections)

    def close(self) -> None:
        self.storage.close()


def open_reader(path: str | Path) -> Any:
    """An open rosbags ``Reader`` of a bag directory (or a single .mcap / .db3 file).

    A single-file MCAP bag that was cut off (recorder killed, copy interrupted) opens as the
    messages before the cut; the reader then has a ``truncated`` attribute saying so, which
    :func:`read_messages` passes on to its :class:`ReadStats`.
    """
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    path = Path(path)
    if not path.exists():
        msg = f'{path}: no such bag'
        raise BagError(msg)
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, OSError, ValueError, KeyError) as err:
        if 'end magic' in str(err) or 'footer' in str(err).lower():
            try:
                return _PartialBag(path)
            except (ReaderError, OSError, ValueError, KeyError, IndexError) as err2:
                msg = f'{path}: bag is truncated and cannot be recovered ({err2})'
                raise BagError(msg) from None
        msg = f'{path}: cannot open bag ({err})'
        raise BagError(msg) from None
    return reader


def custom_data(reader: Any) -> dict[str, str]:
    """The ``custom_data`` of an open reader's metadata.yaml ({} for a bare storage file or none)."""
    meta = getattr(getattr(reader, 'storage', None), 'metadata', None)
    return dict(getattr(meta, 'custom', None) or {})


def read_messages(
    reader: Any, topics: Collection[str] | None = None, stats: ReadStats | None = None,
) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, receive time ns, raw CDR) of a bag's messages in time order.

    A storage error part-way (a truncated MCAP chunk, a damaged sqlite page) ends the
    iteration; the reason is written to ``stats.truncated`` so callers can report it.
    """
    stats = stats if stats is not None else ReadStats()
    stats.truncated = getattr(reader, 'truncated', '')
    conns = [c for c in reader.connections if topics is None or c.topic in topics]
    if not conns:
        return
    it = reader.messages(connections=conns)
    while True:
        try:
            conn, stamp, raw = next(it)
        except StopIteration:
            return
        except Exception as err:  # any storage failure means the rest is unreadable
            stats.truncated = '; '.join(filter(None, [stats.truncated, f'{type(err).__name__}: {err}']))
            return
        stats.messages += 1
        stats.per_topic[conn.topic] = stats.per_topic.get(conn.topic, 0) + 1
        yield conn.topic, conn.msgtype, stamp, raw
