"""Errors of the message adapters."""

from __future__ import annotations


class MessageError(ValueError):
    """A ROS message is malformed or cannot be converted; the message names the problem."""
