"""A worker thread (or a pipeline of two) that processes the newest frames and never builds more than a short
backlog.

The executor's callbacks ``submit`` frames; the worker keeps at most ``backlog`` of them waiting. A frame that
arrives when that many wait pushes out the oldest, which is counted in ``dropped``: however fast frames come,
latency and memory stay bounded (``backlog`` processing times at most). Waiting frames are handled in the order
they came (their stamps keep growing, as sequence matching and the hand-off's consistency window need). A
backlog of a few frames lets a burst be answered in full, as reliable DDS delivers one after a stall
(retransmitted fragments of large images arrive together); ``backlog=1`` keeps only the newest frame.

With ``min_interval_s`` (the node's ``max_rate``) the worker waits that long between the starts of two frames
and then takes the newest waiting frame, dropping the older ones: a rate limit means "skip frames".

With a second stage (``finish``) the work of a frame is split across two threads, a pipeline: ``handle(frame)``
returns what ``finish`` needs (None: nothing more to do for this frame), and ``finish`` runs it on a thread of its
own while ``handle`` already works on the next frame (the node: the next frame's depth while this one is described
and searched). Frames still finish in the order they came. At most two frames are in flight, one in each stage or
one finished by ``handle`` and waiting for ``finish``: ``handle`` takes the next waiting frame only once the one
before it has been handed on, so the frame it takes is as new as it can be.

Pure Python, no rclpy.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Generic, TypeVar

from i2p_rec_core.errors import ConfigError

__all__ = ['LatestFrameWorker']

T = TypeVar('T')


class LatestFrameWorker(Generic[T]):
    """Runs ``handle(frame)`` on a thread of its own for the newest submitted frames (see the module).

    Args:
        handle: called on the worker thread, one frame at a time.
        on_error: called with any exception ``handle`` raises (the worker keeps running);
            default: the exception is kept in ``last_error`` only.
        min_interval_s: least time between the starts of two ``handle`` calls (0 = none); the newest
            waiting frame is taken when the next may start.
        name: the thread's name.
        backlog: most frames waiting (>= 1); a frame arriving when that many wait pushes out the oldest.
        finish: the second stage (see the module), or None for one stage: called on a thread of its own
            with each value ``handle`` returns that is not None, in order; its exceptions go to ``on_error``
            as ``handle``'s do.
    """

    def __init__(
        self,
        handle: Callable[[T], Any],
        on_error: Callable[[BaseException], None] | None = None,
        min_interval_s: float = 0.0,
        name: str = 'latest-frame-worker',
        backlog: int = 1,
        finish: Callable[[Any], None] | None = None,
    ) -> None:
        if int(backlog) < 1:
            msg = f'backlog must be >= 1 frame, got {backlog}'
            raise ConfigError(msg)
        self._handle = handle
        self._finish = finish
        self._on_error = on_error
        self.min_interval_s = max(0.0, float(min_interval_s))
        self.backlog = int(backlog)
        self._cond = threading.Condition()
        self._waiting: deque[T] = deque()
        self._stopping = False
        self._busy = False  # handle() runs
        self._handed: deque[Any] = deque()  # handle()'s value waiting for finish() (at most one)
        self._finishing = False  # finish() runs
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._finish_thread = (None if finish is None else
                               threading.Thread(target=self._run_finish, name=f'{name}-finish', daemon=True))
        self.submitted = 0
        self.processed = 0  # frames whose work is over (the last stage returned or raised)
        self.dropped = 0
        self.errors = 0
        self.last_error: BaseException | None = None

    def start(self) -> LatestFrameWorker[T]:
        self._thread.start()
        if self._finish_thread is not None:
            self._finish_thread.start()
        return self

    def submit(self, frame: T) -> bool:
        """Hand a frame over; False when it pushed out the oldest waiting frame (that one is dropped)."""
        with self._cond:
            if self._stopping:
                return False
            replaced = len(self._waiting) >= self.backlog
            if replaced:
                self._waiting.popleft()
                self.dropped += 1
            self._waiting.append(frame)
            self.submitted += 1
            # notify_all: wait_idle() may wait on the same condition as the worker.
            self._cond.notify_all()
            return not replaced

    @property
    def busy(self) -> bool:
        """True while a frame is in flight: ``handle`` or ``finish`` runs, or a value waits between them."""
        return self._busy or self._finishing or bool(self._handed)

    @property
    def stages(self) -> int:
        """1, or 2 with a ``finish`` stage."""
        return 1 if self._finish is None else 2

    @property
    def pending(self) -> int:
        """Frames waiting (0 to ``backlog``)."""
        return len(self._waiting)

    def discard_pending(self) -> int:
        """Forget the waiting frames (not counted as dropped: the stream started over); how many there were."""
        with self._cond:
            had = len(self._waiting)
            self._waiting.clear()
            self._cond.notify_all()
            return had

    def stop(self, timeout: float | None = 5.0) -> bool:
        """Stop after the frames being worked on (waiting ones, and a value waiting for ``finish``, are
        discarded, not counted); True when the threads are joined."""
        with self._cond:
            self._stopping = True
            self._waiting.clear()
            self._handed.clear()
            self._cond.notify_all()
        threads = [t for t in (self._thread, self._finish_thread) if t is not None]
        for t in threads:
            if t.is_alive() and threading.current_thread() is not t:
                t.join(timeout)
        return not any(t.is_alive() for t in threads)

    def wait_idle(self, timeout: float) -> bool:
        """Block until nothing waits and nothing runs; True when that happened within ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._waiting or self.busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def _run(self) -> None:
        last_start = -float('inf')
        while True:
            with self._cond:
                # With a second stage, the next frame is taken once the one before it has been handed on.
                while not self._stopping and (not self._waiting or self._handed):
                    self._cond.wait()
                if self._stopping:
                    return
                if self.min_interval_s > 0:
                    # Rate limit: sleep with the queue open, then take the newest frame and drop the older ones.
                    while not self._stopping:
                        left = last_start + self.min_interval_s - time.monotonic()
                        if left <= 0:
                            break
                        self._cond.wait(left)
                    if self._stopping:
                        return
                    self.dropped += len(self._waiting) - 1
                    frame = self._waiting.pop()
                    self._waiting.clear()
                else:
                    frame = self._waiting.popleft()
                self._busy = True
            last_start = time.monotonic()
            value = self._call(self._handle, frame)
            with self._cond:
                self._busy = False
                if self._finish is not None and value is not None and not self._stopping:
                    self._handed.append(value)
                else:
                    self.processed += 1
                self._cond.notify_all()

    def _run_finish(self) -> None:
        while True:
            with self._cond:
                while not self._handed and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                value = self._handed.popleft()
                self._finishing = True
                self._cond.notify_all()  # the first stage may take its next frame
            self._call(self._finish, value)
            with self._cond:
                self._finishing = False
                self.processed += 1
                self._cond.notify_all()

    def _call(self, stage: Callable[[Any], Any], arg: Any) -> Any:
        """``stage(arg)``, or None when it raised (counted and reported: the worker must survive any bad frame)."""
        try:
            return stage(arg)
        except Exception as err:
            with self._cond:  # two stages may fail at once
                self.errors += 1
                self.last_error = err
            if self._on_error is not None:
                try:
                    self._on_error(err)
                except Exception:  # an error reporter must not kill the worker
                    pass
            return None
