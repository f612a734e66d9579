"""The package's error hierarchy: every error a user can cause is one of these."""

from __future__ import annotations

import errno
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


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


def describe(err: BaseException) -> str:
    """An OS error as 'No space left on device (ENOSPC)'; any other error as its text on one
    line (a YAML or torch error spans several, which a one-line message cannot show)."""
    if isinstance(err, OSError) and err.errno is not None and err.errno in errno.errorcode:
        return f'{err.strerror} ({errno.errorcode[err.errno]})'
    return ' '.join(str(err).split())


@contextmanager
def writing(path: str | Path, what: str) -> Iterator[None]:
    """Turn an OSError inside the block (a missing folder, a read-only file system, a full
    disk) into an OutputError: 'PATH: cannot write WHAT: No space left on device (ENOSPC)'."""
    try:
        yield
    except OSError as err:
        raise OutputError(f'{path}: cannot write {what}: {describe(err)}') from None
