"""The node's health in numbers: rates, latencies, drops and the last error, as a DiagnosticArray.

``diagnostic_updater`` is not on PyPI, so this is a small version of what it gives: a
thread-safe :class:`NodeStats` the callbacks and the worker feed, and :func:`diagnostic_array`
that turns one snapshot into a ``diagnostic_msgs/DiagnosticArray`` (the only rclpy-facing part).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ['STAGES', 'DiagnosticsSnapshot', 'NodeStats', 'RateMeter', 'SequenceGaps', 'diagnostic_array']

#: Localizer stages reported per frame (LocalizeResult.timing_ms keys).
STAGES = ('depth', 'cloud', 'bev', 'descriptor', 'search', 'check', 'total')

# diagnostic_msgs/DiagnosticStatus levels (bytes in the message).
OK, WARN, ERROR, STALE = 0, 1, 2, 3


class SequenceGaps:
    """Messages a topic's publisher sent that never reached the callback, from the publication sequence numbers
    DDS hands each message (rclpy's ``message_info``).

    A subscription's queue (KEEP_LAST) drops its oldest message without a word when the executor does not take
    messages as fast as they come, and a best-effort sample lost on the way leaves the same gap. Counted only
    while the topic has one publisher: the numbers are per publisher and the info does not say whose a message
    is. A number at or below the last starts over (a new or restarted publisher): nothing is counted for it.
    """

    def __init__(self) -> None:
        self.missed = 0
        self._last: int | None = None

    def add(self, sequence: int | None, publishers: int) -> int:
        """Note one message's publication sequence number (None or 0: the middleware gives none) while the topic
        has ``publishers`` publishers; give how many were missed just before it."""
        if not sequence or publishers > 1:
            self._last = None
            return 0
        gap = sequence - self._last - 1 if self._last is not None and sequence > self._last else 0
        self._last = sequence
        self.missed += gap
        return gap


class RateMeter:
    """Events per second over the last ``window_s`` seconds (monotonic clock)."""

    def __init__(self, window_s: float = 5.0) -> None:
        self.window_s = float(window_s)
        self._times: deque[float] = deque()

    def tick(self, t: float | None = None) -> None:
        self._times.append(time.monotonic() if t is None else t)
        self._trim(self._times[-1])

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        self._trim(now)
        if len(self._times) < 2:
            return 0.0
        span = self._times[-1] - self._times[0]
        # An input that stopped reads as 0 Hz once its events leave the window.
        return (len(self._times) - 1) / span if span > 0 else 0.0

    def _trim(self, now: float) -> None:
        while self._times and self._times[0] < now - self.window_s:
            self._times.popleft()


@dataclass(frozen=True)
class DiagnosticsSnapshot:
    """One reading of :class:`NodeStats`.

    Attributes:
        level: 0 OK, 1 WARN, 2 ERROR.
        message: one line summary.
        values: (key, value) pairs, in display order.
    """

    level: int
    message: str
    values: list[tuple[str, str]]

    def value(self, key: str) -> str:
        return dict(self.values)[key]


class NodeStats:
    """Counters and windows of the node, fed from the executor thread and the worker thread.

    Args:
        window: number of recent frames the latency/stage statistics cover.
        rate_window_s: window of the rate meters.
        error_hold_s: how long a frame error keeps the status at WARN.
    """

    def __init__(self, window: int = 100, rate_window_s: float = 5.0, error_hold_s: float = 10.0) -> None:
        self._lock = threading.Lock()
        self._input = RateMeter(rate_window_s)
        self._output = RateMeter(rate_window_s)
        self._latency: deque[float] = deque(maxlen=window)
        self._convert: deque[float] = deque(maxlen=window)
        self._publish: deque[float] = deque(maxlen=window)
        self._overhead_cpu: deque[float] = deque(maxlen=window)
        self._stages: dict[str, deque[float]] = {s: deque(maxlen=window) for s in STAGES}
        self.error_hold_s = float(error_hold_s)
        self.received = 0
        self.answered = 0
        self.skipped = 0
        self.errors = 0
        self.handed_off = 0
        self.refused: dict[str, int] = {}
        self.stamp_jumps = 0
        self._confidence: deque[float] = deque(maxlen=window)
        self.last_error = ''
        self._last_error_t: float | None = None

    def frame_in(self) -> None:
        """A complete frame (a synchronized pair, or a mono image) reached the worker."""
        with self._lock:
            self.received += 1
            self._input.tick()

    def frame_out(self, latency_ms: float, convert_ms: float, publish_ms: float, timing_ms: dict[str, float],
                  overhead_cpu_ms: float | None = None, confidence: float | None = None,
                  handed_off: bool = False) -> None:
        """A frame was answered: receive -> publish latency, the node's own work (messages -> numpy;
        building + publishing the outputs; wall clock, and the worker thread's CPU time for both) and
        the Localizer's stage times, all in ms; the answer's confidence, and whether it went out as
        initialpose (the hand-off)."""
        with self._lock:
            self.answered += 1
            self.handed_off += int(handed_off)
            if confidence is not None:
                self._confidence.append(float(confidence))
            self._output.tick()
            self._latency.append(float(latency_ms))
            self._convert.append(float(convert_ms))
            self._publish.append(float(publish_ms))
            if overhead_cpu_ms is not None:
                self._overhead_cpu.append(float(overhead_cpu_ms))
            for s in STAGES:
                if s in timing_ms:
                    self._stages[s].append(float(timing_ms[s]))

    def frame_skipped(self, reason: str) -> None:
        """A frame was refused (bad input); ``reason`` becomes the last error."""
        with self._lock:
            self.skipped += 1
            self._set_error(reason)

    def frame_refused(self, reason: str) -> None:
        """A frame carried no place (``reason``: a FrameRefused key) and was not answered."""
        with self._lock:
            self.refused[reason] = self.refused.get(reason, 0) + 1
            self._set_error(f'frame refused: {reason}')

    def stamp_jump(self) -> None:
        """The input stamps jumped (the stream started over)."""
        with self._lock:
            self.stamp_jumps += 1

    def frame_failed(self, reason: str) -> None:
        """Processing a frame raised; ``reason`` becomes the last error."""
        with self._lock:
            self.errors += 1
            self._set_error(reason)

    def _set_error(self, reason: str) -> None:
        self.last_error = reason
        self._last_error_t = time.monotonic()

    def snapshot(self, dropped: int, unmatched: int, pending: int = 0, handoff: str = 'n/a',
                 extra: list[tuple[str, str]] | None = None, warning: str | None = None) -> DiagnosticsSnapshot:
        """The current reading; ``dropped`` (worker), ``unmatched`` (stereo sync), the hand-off state and
        ``extra`` values (the inputs' publishers) come from their owners. ``warning``: an input problem that
        turns an otherwise OK status WARN (publishers but no complete frame, and why)."""
        with self._lock:
            now = time.monotonic()
            lat = np.asarray(self._latency, dtype=np.float64)
            conv = np.asarray(self._convert, dtype=np.float64)
            pub = np.asarray(self._publish, dtype=np.float64)
            ovh = conv + pub
            values = [
                ('input rate (Hz)', f'{self._input.rate(now):.2f}'),
                ('output rate (Hz)', f'{self._output.rate(now):.2f}'),
                ('frames received', str(self.received)),
                ('frames answered', str(self.answered)),
                ('frames dropped', str(dropped)),
                ('frames unmatched', str(unmatched)),
                ('frames skipped', str(self.skipped)),
                ('frame errors', str(self.errors)),
                ('frames waiting', str(pending)),
                *[(f'frames refused ({reason})', str(n)) for reason, n in sorted(self.refused.items())],
                ('initialpose', handoff),
                ('initialposes published', str(self.handed_off)),
                ('stamp jumps', str(self.stamp_jumps)),
                ('confidence p50', _pct(np.asarray(self._confidence, dtype=np.float64), 50, 3)),
                ('confidence last', f'{self._confidence[-1]:.3f}' if self._confidence else 'n/a'),
                ('latency p50 (ms)', _pct(lat, 50)),
                ('latency p95 (ms)', _pct(lat, 95)),
                ('latency last (ms)', f'{lat[-1]:.1f}' if lat.size else 'n/a'),
                ('node overhead p50 (ms)', _pct(ovh, 50)),
                ('node overhead p95 (ms)', _pct(ovh, 95)),
                ('node overhead cpu p50 (ms)', _pct(np.asarray(self._overhead_cpu, dtype=np.float64), 50)),
                ('conversion p50 (ms)', _pct(conv, 50)),
                ('publish p50 (ms)', _pct(pub, 50)),
            ]
            for s in STAGES:
                st = np.asarray(self._stages[s], dtype=np.float64)
                values.append((f'{s} mean (ms)', f'{st.mean():.1f}' if st.size else 'n/a'))
            values.extend(extra or [])
            values.append(('last error', self.last_error or 'none'))
            recent_error = self._last_error_t is not None and now - self._last_error_t < self.error_hold_s
            refused = sum(self.refused.values())
            if self.received and not self.answered and (self.errors or self.skipped or refused):
                level, message = ERROR, f'no frame answered yet: {self.last_error}'
            elif warning is not None:
                level, message = WARN, warning
            elif recent_error:
                level, message = WARN, self.last_error
            elif self.received == 0:
                level, message = OK, 'waiting for images'
            else:
                level, message = OK, f'{self.answered} frames answered'
            return DiagnosticsSnapshot(level, message, values)


def _pct(a: np.ndarray, q: float, digits: int = 1) -> str:
    return f'{np.percentile(a, q):.{digits}f}' if a.size else 'n/a'


def diagnostic_array(snapshot: DiagnosticsSnapshot, stamp, name: str, hardware_id: str):
    """A ``diagnostic_msgs/DiagnosticArray`` (rclpy) holding one status built from ``snapshot``."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus(
        level=bytes([snapshot.level]), name=name, message=snapshot.message[:500], hardware_id=hardware_id,
        values=[KeyValue(key=k, value=v) for k, v in snapshot.values],
    )
    array = DiagnosticArray(status=[status])
    array.header.stamp = stamp
    return array
