"""A worker thread that always processes the latest frame and never builds a backlog.

The executor's callbacks ``submit`` frames; the worker holds one slot. A frame that arrives
while another one still waits in the slot replaces it, and the replaced one is counted in
``dropped``: however fast frames come, at most one waits, so latency and memory stay flat
under a flood. With ``min_interval_s`` (the node's ``max_rate``), the worker also waits that long
between the starts of two frames, taking whichever frame is newest when it may start again.

Pure Python, no rclpy.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

__all__ = ['LatestFrameWorker']

T = TypeVar('T')


class LatestFrameWorker(Generic[T]):
    """Runs ``handle(frame)`` on a thread of its own for the newest submitted frame.

    Args:
        handle: called on the worker thread, one frame at a time.
        on_error: called with any exception ``handle`` raises (the worker keeps running);
            default: the exception is kept in ``last_error`` only.
        min_interval_s: least time between the starts of two ``handle`` calls (0 = none).
        name: the thread's name.
    """

    def __init__(
        self,
        handle: Callable[[T], None],
        on_error: Callable[[BaseException], None] | None = None,
        min_interval_s: float = 0.0,
        name: str = 'latest-frame-worker',
    ) -> None:
        self._handle = handle
        self._on_error = on_error
        self.min_interval_s = max(0.0, float(min_interval_s))
        self._cond = threading.Condition()
        self._slot: T | None = None
        self._has_item = False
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
        """Hand a frame over; False when it replaced a frame still waiting (that one is dropped)."""
        with self._cond:
            if self._stopping:
                return False
            replaced = self._has_item
            self._slot = frame
            self._has_item = True
            self.submitted += 1
            if replaced:
                self.dropped += 1
            # notify_all: wait_idle() may wait on the same condition as the worker.
            self._cond.notify_all()
            return not replaced

    @property
    def busy(self) -> bool:
        """True while ``handle`` runs."""
        return self._busy

    @property
    def pending(self) -> int:
        """Frames waiting (0 or 1)."""
        return int(self._has_item)

    def stop(self, timeout: float | None = 5.0) -> bool:
        """Stop after the frame being handled (a waiting one is discarded, not counted); True when joined."""
        with self._cond:
            self._stopping = True
            self._slot = None
            self._has_item = False
            self._cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        return not self._thread.is_alive()

    def wait_idle(self, timeout: float) -> bool:
        """Block until nothing waits and nothing runs; True when that happened within ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._has_item or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return True

    def _run(self) -> None:
        last_start = -float('inf')
        while True:
            with self._cond:
                while not self._has_item and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                # Rate limit: sleep with the slot open, so newer frames replace the waiting one.
                while not self._stopping:
                    left = last_start + self.min_interval_s - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                if self._stopping:
                    return
                frame = self._slot
                self._slot = None
                self._has_item = False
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
