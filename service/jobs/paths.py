"""Confinement of every path a client names to the recordings folder.

A client names a clip relative to the recordings folder. The name is refused when it is
empty, too long, contains a NUL byte or a backslash, is absolute, or has a ``..`` part; it
is then joined to the folder, symlinks are resolved, and the resolved path must still be
inside the resolved folder (``Path.is_relative_to``), so a symlink pointing out is refused
too. The same check runs again when the job starts (the folder may have changed since).
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

from service.jobs.models import JobInputMissingError, JobPathError

MAX_NAME = 1024


def confine(root: Path, name: str) -> Path:
    """The resolved path of the clip ``name`` inside ``root``.

    Raises JobPathError (refused name, or it resolves outside ``root``),
    JobInputMissingError (no such file), JobPathError (not a regular file).
    """
    if not name or len(name) > MAX_NAME:
        raise JobPathError(f"a clip name has 1 to {MAX_NAME} characters")
    if "\x00" in name:
        raise JobPathError("a clip name may not contain NUL bytes")
    if "\\" in name:
        raise JobPathError("use '/' to separate folders in a clip name")
    pure = PurePosixPath(name)
    if pure.is_absolute():
        raise JobPathError(
            f"absolute paths are refused: name the clip relative to the recordings folder "
            f"({name!r})"
        )
    if ".." in pure.parts:
        raise JobPathError(f"'..' is refused in a clip name ({name!r})")
    try:
        base = root.resolve(strict=True)
    except OSError as exc:
        raise JobPathError(f"the recordings folder is not available: {exc}") from exc
    try:
        full = (base / pure).resolve(strict=False)
    except (OSError, RuntimeError) as exc:  # RuntimeError: a symlink loop
        raise JobPathError(f"cannot resolve {name!r}: {exc}") from exc
    if not full.is_relative_to(base):
        raise JobPathError(f"{name!r} resolves outside the recordings folder")
    if not full.exists():
        raise JobInputMissingError(f"no clip {name!r} in the recordings folder")
    if not full.is_file():
        raise JobPathError(f"{name!r} is not a regular file")
    return full


def safe_upload_name(name: str | None) -> str:
    """A display name for an uploaded file: its last path part, printable, at most 128
    characters (never used to build a path beyond its suffix)."""
    base = PurePosixPath((name or "upload").replace("\\", "/")).name
    clean = "".join(c for c in base if c.isprintable() and c != "\x00")[:128]
    return clean or "upload"


def upload_suffix(name: str) -> str:
    """The lower-case suffix of ``name`` if it is a short alphanumeric one, else ``.bin``."""
    suffix = PurePosixPath(name).suffix.lower()
    ok = 2 <= len(suffix) <= 6 and suffix[1:].isalnum()
    return suffix if ok else ".bin"
