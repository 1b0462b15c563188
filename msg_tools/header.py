"""Stamps and headers: nanoseconds <-> builtin_interfaces/Time, std_msgs/Header."""

from __future__ import annotations

from typing import Any

from .errors import MessageError
from .types import MessageTypes

__all__ = ['Stamp', 'make_header', 'make_time', 'stamp_to_ns']

#: a stamp given to a builder: integer nanoseconds, or any object with ``sec`` and ``nanosec``
Stamp = Any


def stamp_to_ns(stamp: Stamp) -> int:
    """Integer nanoseconds of a Time, a Header, a stamped message, or an int (returned as is)."""
    if isinstance(stamp, int):
        return stamp
    obj = stamp
    if hasattr(obj, 'header'):
        obj = obj.header
    if hasattr(obj, 'stamp'):
        obj = obj.stamp
    try:
        sec, nanosec = int(obj.sec), int(obj.nanosec)
    except AttributeError:
        msg = f'{type(stamp).__name__} has no stamp (expected builtin_interfaces/Time or a header)'
        raise MessageError(msg) from None
    return sec * 1_000_000_000 + nanosec


def make_time(stamp: Stamp, types: MessageTypes) -> Any:
    """builtin_interfaces/Time of ``types`` from nanoseconds or another family's Time."""
    ns = stamp_to_ns(stamp)
    if ns < 0:
        msg = f'stamp {ns} ns is negative'
        raise MessageError(msg)
    sec, nanosec = divmod(ns, 1_000_000_000)
    return types.cls('Time')(sec=sec, nanosec=nanosec)


def make_header(stamp: Stamp, frame_id: str, types: MessageTypes) -> Any:
    """std_msgs/Header of ``types``."""
    return types.cls('Header')(stamp=make_time(stamp, types), frame_id=str(frame_id))
