"""The package's error hierarchy: every error a user can cause is one of these."""

from __future__ import annotations


class TopnetError(Exception):
    """Base of every error topnet_ros raises on purpose."""


class ConfigError(TopnetError, ValueError):
    """A configuration value, preset name or parameter is invalid; the message names it."""


class DataError(TopnetError, ValueError):
    """An input file or array is missing or malformed; the message names the file (and line)."""


class ModelError(TopnetError):
    """A model file is missing, unreadable, or does not fit the requested pipeline."""


class OutputError(TopnetError):
    """An output cannot be written (a missing folder, a read-only file system, a full disk);
    the message names it and says what of it was kept."""
