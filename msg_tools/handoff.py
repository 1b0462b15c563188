"""The hand-off to a downstream localizer: when an answer becomes an ``initialpose``.

AMCL and most localizers reset their filter on every ``/initialpose`` message, so the node must not send one
per frame. :class:`HandOff` decides, frame by frame, from the answer's position, its confidence and the frame's
stamp:

* an answer counts only when its confidence is at least ``min_confidence``;
* a hand-off needs ``consistency_frames`` consecutive such answers that all lie within ``consistency_radius_m``
  of each other (a wrong answer rarely repeats itself; the radius allows for the robot's motion over the
  frames), no two more than ``max_gap_s`` apart in stamp;
* policy ``once`` (the default): hand off once, then stay silent until :meth:`HandOff.rearm` (the node's
  ``relocalize`` service: a kidnapped robot, an operator's request); ``always``: hand off on every frame that
  completes such a run; ``never``: no hand-off (``best_pose`` still carries every answer).

A backward or large forward jump of the stamps (:meth:`HandOff.reset`) clears the run of answers, not the
handed-off state. Pure Python and thread-safe: the node's worker offers answers while its service re-arms.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from i2p_rec_core.errors import ConfigError

__all__ = ['DEFAULT_CONSISTENCY_RADIUS_M', 'DEFAULT_MIN_CONFIDENCE', 'HANDOFF_POLICIES', 'HandOff', 'HandOffConfig']

HANDOFF_POLICIES: tuple[str, ...] = ('once', 'always', 'never')
#: chosen on validation town 79 (docs/place_node.md, "Hand-off to a localizer")
DEFAULT_MIN_CONFIDENCE = 0.09
#: chosen on validation town 79 (docs/place_node.md, "Hand-off to a localizer")
DEFAULT_CONSISTENCY_RADIUS_M = 20.0


@dataclass(frozen=True)
class HandOffConfig:
    """The node's ``initialpose_policy``, ``min_confidence``, ``consistency_frames`` and ``consistency_radius``."""

    policy: str = 'once'
    min_confidence: float = DEFAULT_MIN_CONFIDENCE
    consistency_frames: int = 3
    consistency_radius_m: float = DEFAULT_CONSISTENCY_RADIUS_M
    max_gap_s: float = 2.0

    def __post_init__(self) -> None:
        if self.policy not in HANDOFF_POLICIES:
            msg = f'initialpose policy must be one of {", ".join(HANDOFF_POLICIES)}, got {self.policy!r}'
            raise ConfigError(msg)
        if not 0.0 <= self.min_confidence <= 1.0:
            msg = f'min_confidence must be in [0, 1], got {self.min_confidence}'
            raise ConfigError(msg)
        if int(self.consistency_frames) < 1:
            msg = f'consistency_frames must be >= 1, got {self.consistency_frames}'
            raise ConfigError(msg)
        if not self.consistency_radius_m >= 0 or not self.max_gap_s > 0:
            msg = (f'consistency_radius must be >= 0 and the gap > 0, got {self.consistency_radius_m} m, '
                   f'{self.max_gap_s} s')
            raise ConfigError(msg)


class HandOff:
    """The hand-off state of one stream (see the module docstring)."""

    def __init__(self, config: HandOffConfig | None = None) -> None:
        self.config = config or HandOffConfig()
        self._lock = threading.Lock()
        self._run: deque[np.ndarray] = deque()
        self._last_stamp: float | None = None
        self._handed_off = False
        self.handoffs = 0

    @property
    def state(self) -> str:
        """``off`` (policy never), ``handed off`` (once, until re-armed) or ``armed``."""
        with self._lock:
            return self._state()

    def _state(self) -> str:
        if self.config.policy == 'never':
            return 'off'
        return 'handed off' if self._handed_off else 'armed'

    def describe(self) -> str:
        """One line for /diagnostics: the state and, when armed, how far the current run has come."""
        with self._lock:
            state = self._state()
            if state == 'armed':
                return f'armed ({len(self._run)} of {self.config.consistency_frames} consistent answers)'
            return state

    def offer(self, stamp_s: float, position: np.ndarray | None, confidence: float | None) -> bool:
        """The newest answer (float [3] map position, its confidence; None = no answer): True when it is to be
        handed off now."""
        c = self.config
        with self._lock:
            if c.policy == 'never' or (c.policy == 'once' and self._handed_off):
                return False
            if self._last_stamp is not None and not 0.0 < stamp_s - self._last_stamp <= c.max_gap_s:
                self._run.clear()
            self._last_stamp = stamp_s
            if position is None or confidence is None or confidence < c.min_confidence:
                self._run.clear()
                return False
            self._run.append(np.asarray(position, dtype=np.float64)[:3])
            # Keep the longest run ending now whose answers all agree within the radius.
            while len(self._run) > 1 and _spread(self._run) > c.consistency_radius_m:
                self._run.popleft()
            while len(self._run) > c.consistency_frames:
                self._run.popleft()
            if len(self._run) < c.consistency_frames:
                return False
            self.handoffs += 1
            if c.policy == 'once':
                self._handed_off = True
                self._run.clear()
            return True

    def rearm(self) -> str:
        """Arm again (the ``relocalize`` service); returns what it did, for the service's answer."""
        with self._lock:
            if self.config.policy == 'never':
                return 'initialpose_policy is never: nothing to re-arm'
            was = self._state()
            self._handed_off = False
            self._run.clear()
            return f're-armed (was {was}): the next {self.config.consistency_frames} consistent answers hand off'

    def reset(self) -> None:
        """Forget the run of answers (the stamps jumped); a hand-off already made stays made."""
        with self._lock:
            self._run.clear()
            self._last_stamp = None


def _spread(points: deque[np.ndarray]) -> float:
    p = np.stack(points)
    return float(np.max(np.linalg.norm(p[:, None] - p[None], axis=-1)))
