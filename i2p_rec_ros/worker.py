"""A worker thread that processes the newest frames and never builds more than a short backlog.

The executor's callbacks ``submit`` frames; the worker keeps at most ``backlog`` of them waiting. A frame that
arrives when that many wait pushes out the oldest, which is counted in ``dropped``: however fast frames come,
latency and memory stay bounded (``backlog`` processing times at most). Waiting frames are handled in the order
they came (their stamps keep growing, as sequence matching and the hand-off's consistency window need). A
backlog of a few frames lets a burst be answered in full, as reliable DDS delivers one after a stall
(retransmitted fragments of large images arrive together); ``backlog=1`` keeps only the newest frame.

With ``min_interval_s`` (the node's ``max_rate``) the worker waits that long between the starts of two frames
and then takes the newest waiting frame, dropping the older ones: a rate limit means "skip frames".

Pure Python, no rclpy.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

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
    """

    def __init__(
        self,
        handle: Callable[[T], None],
        on_error: Callable[[BaseException], None] | None = None,
        min_interval_s: float = 0.0,
        name: str = 'latest-frame-worker',
        backlog: int = 1,
    ) -> None:
        if int(backlog) < 1:
            msg = f'backlog must be >= 1 frame, got {backlog}'
            raise ConfigError(msg)
        self._handle = handle
        self._on_error = on_error
        self.min_interval_s = max(0.0, float(min_interval_s))
        self.backlog = int(backlog)
        self._cond = threading.Condition()
        self._waiting: deque[T] = deque()
        self._stopping = False
        self._busy = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.submitted = 0
        self.processed = 0  # handle() calls finished, failed ones included
        self.dropped = 0
        self.errors = 0
        self.last_error: BaseException | None = None

    def start(self) -> LatestFrameWorker[T]:
        self._thread.start()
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
        """True while ``handle`` runs."""
        return self._busy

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
        """Stop after the frame being handled (a waiting one is discarded, not counted); True when joined."""
        with self._cond:
            self._stopping = True
            self._waiting.clear()
            self._cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        return not self._thread.is_alive()

    def wait_idle(self, timeout: float) -> bool:
        """Block until nothing waits and nothing runs; True when that happened within ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._waiting or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def _run(self) -> None:
        last_start = -float('inf')
        while True:
            with self._cond:
                while not self._waiting and not self._stopping:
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
            try:
                self._handle(frame)
            except Exception as err:  # the worker must survive any bad frame
                self.errors += 1
                self.last_error = err
                if self._on_error is not None:
                    try:
                        self._on_error(err)
                    except Exception:  # an error reporter must not kill the worker
                        pass
            finally:
                with self._cond:
                    self._busy = False
                    self.processed += 1
                    self._cond.notify_all()
