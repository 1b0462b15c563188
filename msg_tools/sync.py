"""Stereo pairing by stamp: left and right images in, matched pairs out (message_filters is not on PyPI).

Pure Python, no rclpy: messages are opaque payloads with an integer nanosecond stamp, so the
same class serves the node and its tests. The policy is a small approximate-time match:

* a new message is paired with the message of the other side whose stamp is nearest, if that
  distance is at most ``slop``; the pair's stamp is the left stamp;
* once a pair is emitted, everything older on both sides is discarded (stamps of a camera only
  grow, so an older message can no longer find a partner) and counted in ``dropped``;
* an unpaired message waits in a short per-side queue (``queue_size``); when it overflows the
  oldest is discarded and counted; a message older than the last emitted pair is discarded at once.

Every discard is recorded in ``last_drop`` so the node can say *why* stereo stamps do not match.
Not thread-safe: call it from one thread (the node's executor callbacks). After the stamps jump back
(:class:`StampWatch`) every new message would be 'late': :meth:`StereoSynchronizer.clear` starts over.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Any, Literal

from i2p_rec_core.errors import ConfigError

__all__ = ['Drop', 'StampWatch', 'StereoPair', 'StereoSynchronizer']

Side = Literal['left', 'right']


@dataclass(frozen=True)
class StereoPair:
    """A matched left/right pair.

    Attributes:
        stamp_ns: the left message's stamp (the pair's stamp), nanoseconds.
        left, right: the payloads as given.
        skew_ns: right stamp minus left stamp, nanoseconds.
    """

    stamp_ns: int
    left: Any
    right: Any
    skew_ns: int


@dataclass(frozen=True)
class Drop:
    """Why a message was discarded without a partner.

    Attributes:
        side: which side the discarded message came from.
        stamp_ns: its stamp.
        reason: 'superseded' (a newer pair was emitted), 'overflow' (queue full) or 'late'
            (older than the last emitted pair).
        nearest_ns: stamp of the nearest message of the other side seen at that time, or None.
    """

    side: Side
    stamp_ns: int
    reason: str
    nearest_ns: int | None

    def describe(self, slop_ns: int) -> str:
        """One line for a log: which message went, and how far the other side was."""
        text = f'{self.side} image at {self.stamp_ns / 1e9:.6f} s dropped ({self.reason})'
        if self.nearest_ns is not None:
            gap = abs(self.nearest_ns - self.stamp_ns) / 1e9
            text += (f': nearest {_other(self.side)} stamp is {gap * 1e3:.1f} ms away, '
                     f'sync_slop is {slop_ns / 1e6:.1f} ms')
        else:
            text += f': no {_other(self.side)} image seen yet'
        return text


def _other(side: Side) -> Side:
    return 'right' if side == 'left' else 'left'


class StereoSynchronizer:
    """Pairs left/right messages whose stamps are within ``slop_s`` seconds.

    Args:
        slop_s: largest accepted |left stamp - right stamp| in seconds (>= 0).
        queue_size: unpaired messages kept per side (>= 1).
    """

    def __init__(self, slop_s: float = 0.01, queue_size: int = 5) -> None:
        if not slop_s >= 0:
            msg = f'sync_slop must be >= 0 seconds, got {slop_s}'
            raise ConfigError(msg)
        if queue_size < 1:
            msg = f'sync queue size must be >= 1, got {queue_size}'
            raise ConfigError(msg)
        self.slop_ns = round(slop_s * 1e9)
        self.queue_size = int(queue_size)
        # per side: parallel sorted lists of stamps and payloads
        self._stamps: dict[Side, list[int]] = {'left': [], 'right': []}
        self._items: dict[Side, list[Any]] = {'left': [], 'right': []}
        self._last_pair_ns: int | None = None
        self._last_seen: dict[Side, int | None] = {'left': None, 'right': None}
        self.matched = 0
        self.dropped = 0
        self.last_drop: Drop | None = None

    def add_left(self, stamp_ns: int, msg: Any) -> StereoPair | None:
        """Offer a left message; gives the pair it completes, if any."""
        return self._add('left', int(stamp_ns), msg)

    def add_right(self, stamp_ns: int, msg: Any) -> StereoPair | None:
        """Offer a right message; gives the pair it completes, if any."""
        return self._add('right', int(stamp_ns), msg)

    def pending(self) -> tuple[int, int]:
        """(left, right) messages waiting for a partner."""
        return len(self._stamps['left']), len(self._stamps['right'])

    def clear(self) -> None:
        """Forget the waiting messages (not counted as drops) and the last pair (e.g. after a time jump)."""
        for side in ('left', 'right'):
            self._stamps[side].clear()
            self._items[side].clear()
        self._last_pair_ns = None
        self._last_seen = {'left': None, 'right': None}

    def _nearest(self, side: Side, stamp_ns: int) -> int | None:
        """Index in ``side``'s queue of the stamp nearest ``stamp_ns`` (earlier one on ties)."""
        stamps = self._stamps[side]
        if not stamps:
            return None
        i = bisect.bisect_left(stamps, stamp_ns)
        if i == 0:
            return 0
        if i == len(stamps):
            return i - 1
        return i - 1 if stamp_ns - stamps[i - 1] <= stamps[i] - stamp_ns else i

    def _drop(self, side: Side, stamp_ns: int, reason: str, pool: list[int] | None = None) -> None:
        """Count a discarded message; ``pool``: the other side's stamps to measure the gap to
        (default: its queue, or its last seen stamp when the queue is empty)."""
        if pool is None:
            j = self._nearest(_other(side), stamp_ns)
            nearest = self._stamps[_other(side)][j] if j is not None else self._last_seen[_other(side)]
        else:
            nearest = min(pool, key=lambda t: abs(t - stamp_ns)) if pool else None
        self.dropped += 1
        self.last_drop = Drop(side, stamp_ns, reason, nearest)

    def _discard_stale(self, left_ns: int, right_ns: int) -> None:
        """After the pair (left_ns, right_ns): drop everything not newer than it, on both sides.

        Gaps are measured against the other side's messages as they were just before the pair
        (the pair included), so a drop reports how close its best chance came.
        """
        last = max(left_ns, right_ns)
        pools = {'left': [*self._stamps['left'], left_ns], 'right': [*self._stamps['right'], right_ns]}
        for side in ('left', 'right'):
            stamps, items = self._stamps[side], self._items[side]
            n = bisect.bisect_right(stamps, last)
            for t in stamps[:n]:
                self._drop(side, t, 'superseded', pools[_other(side)])
            del stamps[:n]
            del items[:n]

    def _add(self, side: Side, stamp_ns: int, msg: Any) -> StereoPair | None:
        self._last_seen[side] = stamp_ns
        if self._last_pair_ns is not None and stamp_ns <= self._last_pair_ns:
            self._drop(side, stamp_ns, 'late')
            return None
        other = _other(side)
        j = self._nearest(other, stamp_ns)
        if j is not None and abs(self._stamps[other][j] - stamp_ns) <= self.slop_ns:
            other_ns = self._stamps[other].pop(j)
            other_msg = self._items[other].pop(j)
            left_ns, right_ns = (stamp_ns, other_ns) if side == 'left' else (other_ns, stamp_ns)
            left, right = (msg, other_msg) if side == 'left' else (other_msg, msg)
            self._last_pair_ns = max(left_ns, right_ns)
            self._discard_stale(left_ns, right_ns)
            self.matched += 1
            return StereoPair(left_ns, left, right, right_ns - left_ns)
        stamps, items = self._stamps[side], self._items[side]
        i = bisect.bisect_right(stamps, stamp_ns)
        stamps.insert(i, stamp_ns)
        items.insert(i, msg)
        if len(stamps) > self.queue_size:
            self._drop(side, stamps[0], 'overflow')
            del stamps[0]
            del items[0]
        return None


class StampWatch:
    """Notices the input stamps jumping: a bag played with ``--loop``, a simulation reset, a driver restart.

    :meth:`check` sees every image stamp of the stream (left and right alike) and says ``backward`` when one is
    more than ``backward_s`` older than the newest seen (images of two cameras arrive a little out of order,
    so a small step back is no jump), ``forward`` when one is more than ``forward_s`` newer, else None. After a
    jump the new stamp is the reference. Pure Python; call it from one thread.
    """

    def __init__(self, backward_s: float = 1.0, forward_s: float = 5.0) -> None:
        if not (backward_s >= 0 and forward_s > 0):
            msg = f'stamp jump limits must be >= 0 and > 0 seconds, got {backward_s}, {forward_s}'
            raise ConfigError(msg)
        self.backward_ns = round(backward_s * 1e9)
        self.forward_ns = round(forward_s * 1e9)
        self._newest: int | None = None
        self.jumps = 0
        self.last_jump_s = 0.0  # signed size of the last jump, seconds

    def check(self, stamp_ns: int) -> str | None:
        stamp_ns = int(stamp_ns)
        newest = self._newest
        if newest is None or stamp_ns > newest:
            self._newest = stamp_ns
        if newest is None:
            return None
        step = stamp_ns - newest
        if -step > self.backward_ns or step > self.forward_ns:
            self._newest = stamp_ns
            self.jumps += 1
            self.last_jump_s = step / 1e9
            return 'backward' if step < 0 else 'forward'
        return None

    def reset(self) -> None:
        self._newest = None
