"""Errors of the message tools: subclasses of the core's :class:`~i2p_rec_core.errors.DataError`."""

from __future__ import annotations

from i2p_rec_core.errors import DataError

__all__ = ['BagError', 'MessageError']


class MessageError(DataError):
    """A ROS message cannot be converted: unsupported encoding, inconsistent sizes, missing fields."""


class BagError(DataError):
    """A rosbag2 cannot be read or written: missing, truncated, missing topics, output exists."""
