"""The project's error classes: one clear line for the user, never a deep traceback.

Raise them the rosbags way: build ``msg`` first, then ``raise XError(msg) from None`` when
turning an I/O or parse failure into a domain error.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

__all__ = [
    'CalibrationError',
    'ConfigError',
    'DataError',
    'DatabaseError',
    'DepthError',
    'FrameRefused',
    'I2PRecError',
    'ModelError',
    'run_command',
]


class I2PRecError(Exception):
    """Base class of every error this project raises on purpose."""


class CalibrationError(I2PRecError):
    """A calibration file or CameraInfo is missing, malformed or inconsistent."""


class DataError(I2PRecError):
    """A dataset file (image, scan, poses, times) is missing or malformed."""


class DepthError(I2PRecError):
    """A depth estimator cannot run on its input."""


class ModelError(I2PRecError):
    """A model file or model configuration is missing, malformed or mismatched."""


class DatabaseError(I2PRecError):
    """A map directory is missing, malformed or does not match the query model."""


class ConfigError(I2PRecError):
    """A parameter or option has a bad value."""


class FrameRefused(DataError):
    """A query frame carries no place to look up (too small, featureless, an empty BEV) and is not answered.

    ``reason`` is a short key for counting (``image too small``, ``featureless image``, ``empty BEV``); the
    message says what was measured against which limit.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f'frame refused ({reason}): {detail}')
        self.reason = reason


def run_command(prog: str, run: Callable[[], int | None]) -> int:
    """The command line's exit code of ``run()``: its own, or 2 with one line ``PROG: error: ...`` on stderr
    for an :class:`I2PRecError` (bad input never ends in a traceback) or an OSError (a read-only or full
    output: the path and the reason), 130 on Ctrl-C."""
    try:
        return int(run() or 0)
    except I2PRecError as err:
        print(f'{prog}: error: {err}', file=sys.stderr)
        return 2
    except OSError as err:  # a read-only or full output, a missing directory: the path and the reason
        where = f'{err.filename}: ' if err.filename else ''
        print(f'{prog}: error: {where}{err.strerror or err}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'{prog}: interrupted', file=sys.stderr)
        return 130
