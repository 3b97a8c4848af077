"""File helpers shared by the service's stores (no package of its own needs more)."""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)


def write_atomic(path: Path, payload: bytes) -> None:
    """Replace ``path`` by ``payload`` atomically: a temporary file in the same directory,
    fsync, ``os.replace``, fsync of the directory. A crash leaves the old or the new
    content, never a torn file. Not thread-safe per path: callers serialise their saves."""
    directory = path.parent
    directory.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(directory)


def _fsync_dir(directory: Path) -> None:
    try:
        dir_fd = os.open(directory, os.O_RDONLY)
    except OSError:  # not supported on this platform/filesystem
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        log.debug("fsync of %s not supported", directory)
    finally:
        os.close(dir_fd)
